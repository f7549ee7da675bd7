"""A from-scratch Qwen3 decoder (``Qwen3ForCausalLM``-compatible) for training and cached decoding.

Contracts (docs/interfaces.md):
  * ``model(input_ids, attention_mask=None, position_ids=None) -> logits (B, T, V)`` in the model
    dtype; with an attention_mask and no position_ids, positions are cumsum(mask) - 1 (left padding).
  * ``model.hidden_states(...) -> (B, T, H)`` after the final norm; ``model.lm_head_weight -> (V, H)``.
  * ``model.forward_cached(input_ids, position_ids, cache, last_only=False)`` implements the cached
    decoding contract of ``rollout/sampler.py``; ``model.kv_layout()`` sizes the cache.
  * ``model.layers`` holds the decoder blocks (the FSDP units); ``model.gradient_checkpointing = True``
    recomputes each block in backward.
The architecture's equations and the deliberate deviations from HF (self-attention of pure padding,
refused options, the CPU decode's fused and transposed weights, RMSNorm, the prefill's SDPA) are
in docs/training.md ("The Qwen3 model"). Checkpoint I/O lives in ``distill.qwen3.hf_io``, the config
type in ``distill.qwen3.config`` (re-exported here); imports point model -> hf_io -> config.
"""
from __future__ import annotations

import dataclasses
import os

import torch
import torch.nn.functional as F
from torch import nn
from torch.utils.checkpoint import checkpoint

from distill.qwen3.config import Qwen3Config
from distill.qwen3.hf_io import check_state_dict, load_hf_checkpoint, save_hf_checkpoint

__all__ = ["Qwen3Config", "CausalLM", "RMSNorm"]

class RMSNorm(nn.Module):
    """w * x / sqrt(mean(x^2) + eps) over the last dim; normalised in fp32 like HF."""

    def __init__(self, dim: int, eps: float) -> None:
        super().__init__()
        self.weight = nn.Parameter(torch.ones(dim))
        self.eps = eps

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if x.dtype == torch.float32 and self.weight.dtype == torch.float32:
            return F.rms_norm(x, self.weight.shape, self.weight, self.eps)  # fused; same math in fp32
        return self.weight * F.rms_norm(x.float(), self.weight.shape, None, self.eps).to(x.dtype)


def _rotate_half(x: torch.Tensor) -> torch.Tensor:
    x1, x2 = x.chunk(2, dim=-1)
    return torch.cat((-x2, x1), dim=-1)


def _decode_linear(lin: nn.Linear, x: torch.Tensor, scratch: dict | None) -> torch.Tensor:
    """``lin(x)`` on the cached (decoding) path. On CPU, x is multiplied by a contiguous
    transposed copy of the weight, x @ W_t: MKL runs x @ W^T with a few rows ~1.7x slower (whole
    tiny model at batch 8: 2.0 vs 1.2 ms per step). The copy lives in the rollout cache's
    ``scratch`` dict, i.e. for one rollout, during which the weights cannot change; the next
    rollout (after an optimizer step) builds fresh copies."""
    w = lin.weight
    if scratch is None or w.device.type != "cpu" or torch.is_grad_enabled():
        return lin(x)
    w_t = scratch.get(id(lin))
    if w_t is None:
        w_t = scratch[id(lin)] = w.detach().t().contiguous()  # (in, out)
    y = x @ w_t
    return y if lin.bias is None else y + lin.bias


FUSED_CPU_DECODE = True  # the fused fp32 CPU cached path (tests switch it off to compare with the plain one)


def _fast_cached(x: torch.Tensor, scratch: dict | None, cache=None) -> bool:
    """Whether a cached forward takes the fused CPU path: fp32 on the CPU, no autograd, a rollout
    cache in dynamic mode (its scratch holds the fused weights for one rollout)."""
    return (FUSED_CPU_DECODE and scratch is not None and x.device.type == "cpu" and x.dtype == torch.float32
            and not torch.is_grad_enabled() and not getattr(cache, "static", False))


class Attention(nn.Module):
    """Grouped-query self-attention with per-head q/k RMSNorm and RoPE."""

    def __init__(self, cfg: Qwen3Config, layer_idx: int) -> None:
        super().__init__()
        self.layer_idx = layer_idx
        self.n_heads, self.n_kv, self.head_dim = cfg.num_attention_heads, cfg.num_key_value_heads, cfg.head_dim
        bias = cfg.attention_bias
        self.q_proj = nn.Linear(cfg.hidden_size, self.n_heads * self.head_dim, bias=bias)
        self.k_proj = nn.Linear(cfg.hidden_size, self.n_kv * self.head_dim, bias=bias)
        self.v_proj = nn.Linear(cfg.hidden_size, self.n_kv * self.head_dim, bias=bias)
        self.o_proj = nn.Linear(self.n_heads * self.head_dim, cfg.hidden_size, bias=bias)
        self.q_norm = RMSNorm(self.head_dim, cfg.rms_norm_eps)
        self.k_norm = RMSNorm(self.head_dim, cfg.rms_norm_eps)

    def project(self, x, cos, sin, scratch=None):
        """x (B, T, H) -> rotated q (B, Hq, T, D), rotated k and v (B, Hkv, T, D)."""
        B, T, _ = x.shape
        q, k, v = (_decode_linear(self.q_proj, x, scratch), _decode_linear(self.k_proj, x, scratch),
                   _decode_linear(self.v_proj, x, scratch))
        q = self.q_norm(q.view(B, T, self.n_heads, self.head_dim)).transpose(1, 2)  # (B, Hq, T, D)
        k = self.k_norm(k.view(B, T, self.n_kv, self.head_dim)).transpose(1, 2)  # (B, Hkv, T, D)
        v = v.reshape(B, T, self.n_kv, self.head_dim).transpose(1, 2)  # (B, Hkv, T, D)
        return q * cos + _rotate_half(q) * sin, k * cos + _rotate_half(k) * sin, v

    def forward(self, x, cos, sin, mask, cache=None):
        T = x.shape[1]
        scratch = getattr(cache, "scratch", None)
        q, k, v = self.project(x, cos, sin, scratch)
        if cache is not None:
            k, v, mask = cache.update(self.layer_idx, k, v)  # (B, Hkv, S, D), mask (B, 1, T, S)
        return _decode_linear(self.o_proj, self._attend(q, k, v, mask, mask is None, T), scratch)

    def forward_shared(self, xp, xs, rope_p, rope_s, mask_s, lens):
        """Attention of a shared prefix xp (1, P, H) and the rows' packed rests xs (1, N, H), row b's
        ``lens[b]`` tokens after row b - 1's (N = sum(lens)): the prefix attends causally to itself,
        each row's rest to the whole prefix (its keys computed once) and causally to itself
        (``mask_s`` (S, P + S) for S >= max(lens): the whole prefix, then causal; row b reads its
        top-left (lens[b], P + lens[b]) block). Returns both outputs, (1, P, H) and (1, N, H)."""
        qp, kp, vp = self.project(xp, *rope_p)
        qs, ks, vs = self.project(xs, *rope_s)
        yp = self._attend(qp, kp, vp, None, True, xp.shape[1])  # (1, P, Hq * D)
        group = self.n_heads // self.n_kv
        if group > 1:  # the rows' calls on expanded heads: the same outputs (the K/V gradients summed in another
            # order), and the CPU kernel's GQA backward of one row is ~3x slower at 2 threads (BENCHMARKS.md, PF)
            kp, vp, ks, vs = (t.repeat_interleave(group, dim=1) for t in (kp, vp, ks, vs))
        P, ys, off = xp.shape[1], [], 0
        for n in lens:
            if n:
                rest = slice(off, off + n)
                k = torch.cat([kp, ks[:, :, rest]], dim=2)  # (1, Hq, P + n, D)
                v = torch.cat([vp, vs[:, :, rest]], dim=2)
                y = F.scaled_dot_product_attention(qs[:, :, rest], k, v, attn_mask=mask_s[None, None, :n, :P + n])
                ys.append(y.transpose(1, 2).reshape(1, n, self.n_heads * self.head_dim))
                off += n
        return self.o_proj(yp), self.o_proj(torch.cat(ys, dim=1))

    def _attend(self, q, k, v, mask, is_causal: bool, T: int) -> torch.Tensor:
        """SDPA of q (B, Hq, T, D) over k, v (B, Hkv, S, D) -> (B, T, Hq * D)."""
        B = q.shape[0]
        gqa = self.n_heads != self.n_kv
        if T == 1 and gqa and mask is not None:
            # Decoding: fold each KV head's query group into the query-length axis, so K/V are
            # read once per KV head with no repeat (query head h uses KV head h // group).
            qg = q.reshape(B, self.n_kv, self.n_heads // self.n_kv, self.head_dim)  # (B, Hkv, G, D)
            y = F.scaled_dot_product_attention(qg, k, v, attn_mask=mask)  # (B, Hkv, G, D)
            return y.reshape(B, 1, self.n_heads * self.head_dim)
        if gqa and mask is not None and q.device.type != "cpu":
            # A padding mask with unequal head counts: flash rejects it and the memory-efficient
            # kernel rejects GQA, which leaves the math kernel; equal heads let the fused kernels
            # run. On the CPU the flash kernel takes GQA with a mask as it is (bit-identical to
            # expanded heads, and no faster expanded: BENCHMARKS.md, E2).
            group = self.n_heads // self.n_kv
            k, v = k.repeat_interleave(group, dim=1), v.repeat_interleave(group, dim=1)  # (B, Hq, S, D)
            gqa = False
        y = F.scaled_dot_product_attention(q, k, v, attn_mask=mask, is_causal=is_causal, enable_gqa=gqa)
        return y.transpose(1, 2).reshape(B, T, self.n_heads * self.head_dim)  # (B, T, Hq * D)


class MLP(nn.Module):
    def __init__(self, cfg: Qwen3Config) -> None:
        super().__init__()
        self.gate_proj = nn.Linear(cfg.hidden_size, cfg.intermediate_size, bias=False)
        self.up_proj = nn.Linear(cfg.hidden_size, cfg.intermediate_size, bias=False)
        self.down_proj = nn.Linear(cfg.intermediate_size, cfg.hidden_size, bias=False)

    def forward(self, x: torch.Tensor, scratch: dict | None = None) -> torch.Tensor:
        h = F.silu(_decode_linear(self.gate_proj, x, scratch)) * _decode_linear(self.up_proj, x, scratch)
        return _decode_linear(self.down_proj, h, scratch)


class DecoderLayer(nn.Module):
    """One pre-norm decoder block (the FSDP / activation-checkpointing unit)."""

    def __init__(self, cfg: Qwen3Config, layer_idx: int) -> None:
        super().__init__()
        self.self_attn = Attention(cfg, layer_idx)
        self.mlp = MLP(cfg)
        self.input_layernorm = RMSNorm(cfg.hidden_size, cfg.rms_norm_eps)
        self.post_attention_layernorm = RMSNorm(cfg.hidden_size, cfg.rms_norm_eps)

    def forward(self, x, cos, sin, mask, cache=None, prefix=None):
        """x (B, T, H) at rotary cos/sin; ``prefix``: (xp, cos_p, sin_p, lens) of a prefix that every
        row follows, x then the rows' packed rests (1, sum(lens), H) and ``mask`` the (S, P + S) mask of
        ``Attention.forward_shared``: returns the prefix's and the rests' outputs."""
        if prefix is not None:
            return self._forward_shared(prefix[0], x, prefix[1:3], (cos, sin), mask, prefix[3])
        scratch = getattr(cache, "scratch", None)
        if _fast_cached(x, scratch, cache):
            return self._forward_cached_cpu(x, cos, sin, cache, scratch)
        x = x + self.self_attn(self.input_layernorm(x), cos, sin, mask, cache)
        return x + self.mlp(self.post_attention_layernorm(x), scratch)

    def _forward_shared(self, xp, xs, rope_p, rope_s, mask_s, lens):
        """The block over a shared prefix xp (1, P, H) and the rows' packed rests xs (1, sum(lens), H)."""
        yp, ys = self.self_attn.forward_shared(self.input_layernorm(xp), self.input_layernorm(xs), rope_p, rope_s,
                                               mask_s, lens)
        xp, xs = xp + yp, xs + ys
        return xp + self.mlp(self.post_attention_layernorm(xp)), xs + self.mlp(self.post_attention_layernorm(xs))

    def _fused_weights(self) -> tuple:
        """The fused path's weights, derived once per rollout (kept in the cache's scratch): q, k, v
        as one transposed (H, (Hq + 2 Hkv) D) weight and its bias, the q and k norm weights as one
        (Hq + Hkv, D) block, o_proj transposed and its bias, gate and up as one transposed (H, 2 I)
        weight, down_proj transposed. Concatenated weights give bit-identical columns."""
        a, mlp = self.self_attn, self.mlp
        qkv_w = torch.cat([a.q_proj.weight, a.k_proj.weight, a.v_proj.weight]).detach()
        qkv_b = (None if a.q_proj.bias is None else
                 torch.cat([a.q_proj.bias, a.k_proj.bias, a.v_proj.bias]).detach())
        norm_w = torch.cat([a.q_norm.weight.detach().expand(a.n_heads, a.head_dim),
                            a.k_norm.weight.detach().expand(a.n_kv, a.head_dim)])  # (Hq + Hkv, D)
        o_b = None if a.o_proj.bias is None else a.o_proj.bias.detach()
        gate_up = torch.cat([mlp.gate_proj.weight, mlp.up_proj.weight]).detach()
        return (qkv_w.t().contiguous(), qkv_b, norm_w, a.o_proj.weight.detach().t().contiguous(), o_b,
                gate_up.t().contiguous(), mlp.down_proj.weight.detach().t().contiguous())

    def _forward_cached_cpu(self, x, cos, sin, cache, scratch: dict) -> torch.Tensor:
        """The block's cached forward on a fp32 CPU model in inference: the module path's math and
        float results (tests/test_rollout.py) in fewer kernels and one Python frame: one matmul for
        q, k and v and one for gate and up against transposed concatenated weights, q and k
        normalised and rotated as one block of heads, the mask in SDPA's additive form built once
        per forward for every layer (``KVCache.sdpa_mask``), and no sub-module calls (their Python
        overhead is most of a small model's decode step). The norm weights are read from the
        modules at each call (under FSDP they exist unsharded only inside this forward)."""
        a = self.self_attn
        B, T, _ = x.shape
        Hq, Hkv, D = a.n_heads, a.n_kv, a.head_dim
        w = scratch.get(self)
        if w is None:
            w = scratch[self] = self._fused_weights()
        qkv_t, qkv_b, norm_w, o_t, o_b, gate_up_t, down_t = w
        n1, n2 = self.input_layernorm, self.post_attention_layernorm
        qkv = F.rms_norm(x, n1.weight.shape, n1.weight, n1.eps) @ qkv_t  # (B, T, (Hq + 2 Hkv) D)
        if qkv_b is not None:
            qkv = qkv + qkv_b
        qkv = qkv.view(B, T, Hq + 2 * Hkv, D)
        qk = F.rms_norm(qkv[:, :, :Hq + Hkv], (D,), None, a.q_norm.eps) * norm_w  # (B, T, Hq + Hkv, D)
        cos, sin = cos.transpose(1, 2), sin.transpose(1, 2)  # (B, T, 1, D)
        qk = qk * cos + _rotate_half(qk) * sin
        q = qk[:, :, :Hq].transpose(1, 2)  # (B, Hq, T, D)
        k, v, mask = cache.update(a.layer_idx, qk[:, :, Hq:].transpose(1, 2),
                                  qkv[:, :, Hq + Hkv:].transpose(1, 2))  # (B, Hkv, S, D)
        mask, is_causal = cache.sdpa_mask(q.dtype) if hasattr(cache, "sdpa_mask") else (mask, False)
        y = a._attend(q, k, v, mask, is_causal, T) @ o_t  # (B, T, H)
        x = x + (y if o_b is None else y + o_b)
        gate, up = (F.rms_norm(x, n2.weight.shape, n2.weight, n2.eps) @ gate_up_t).chunk(2, dim=-1)
        return x + (F.silu(gate) * up) @ down_t


class CausalLM(nn.Module):
    """Qwen3 causal LM. ``CausalLM(config, seed=None)`` builds a randomly initialised model
    (Linear/Embedding weights ~ N(0, initializer_range), biases 0, norms 1); ``seed`` makes the
    init reproducible without touching the global RNG."""

    def __init__(self, config: Qwen3Config, *, seed: int | None = None) -> None:
        super().__init__()
        if not isinstance(config, Qwen3Config):
            raise ValueError(f"config must be a Qwen3Config, got {type(config).__name__}")
        self.config = config
        self.embed_tokens = nn.Embedding(config.vocab_size, config.hidden_size)
        self.layers = nn.ModuleList(DecoderLayer(config, i) for i in range(config.num_hidden_layers))
        self.norm = RMSNorm(config.hidden_size, config.rms_norm_eps)
        self.lm_head = (None if config.tie_word_embeddings
                        else nn.Linear(config.hidden_size, config.vocab_size, bias=False))
        self.gradient_checkpointing = False
        self.register_buffer("inv_freq", self._inv_freq(), persistent=False)
        if self.embed_tokens.weight.device.type != "meta":
            self.init_weights(seed)

    # ---- construction / I/O -------------------------------------------------------------------
    def _inv_freq(self, device=None) -> torch.Tensor:
        d = self.config.head_dim
        exponent = torch.arange(0, d, 2, dtype=torch.int64, device=device).float() / d
        return 1.0 / (self.config.rope_theta ** exponent)  # (D/2,)

    def _apply(self, fn, *args, **kwargs):
        # .to(bf16) / .to_empty() would cast or wipe the RoPE frequencies; keep them exact fp32.
        out = super()._apply(fn, *args, **kwargs)
        if self.inv_freq.device.type != "meta":
            self.inv_freq = self._inv_freq(self.inv_freq.device)
        return out

    @torch.no_grad()
    def init_weights(self, seed: int | None = None) -> None:
        gen = None
        if seed is not None:
            gen = torch.Generator(device=self.embed_tokens.weight.device).manual_seed(seed)
        std = self.config.initializer_range
        for mod in self.modules():
            if isinstance(mod, (nn.Linear, nn.Embedding)):
                mod.weight.normal_(0.0, std, generator=gen)
                if getattr(mod, "bias", None) is not None:
                    mod.bias.zero_()
            elif isinstance(mod, RMSNorm):
                mod.weight.fill_(1.0)
        self.inv_freq = self._inv_freq(self.embed_tokens.weight.device)

    @classmethod
    def from_pretrained(cls, path: str | os.PathLike, dtype: torch.dtype = torch.float32,
                        device: torch.device | str | None = None) -> "CausalLM":
        """Load an HF Qwen3 directory (config.json + model.safetensors or sharded safetensors with
        model.safetensors.index.json) without instantiating transformers classes, so no code in the
        folder runs (an ``auto_map`` in config.json is refused). config.json is read as transformers'
        Qwen3Config reads it (``distill.qwen3.config``); tensors that do not fit it are refused naming
        the config fields that decide them."""
        config, state = load_hf_checkpoint(path)
        with torch.device("meta"):
            model = cls(config)
        expected = {k: v.shape for k, v in model.state_dict().items()}
        check_state_dict(state, expected, tied=config.tie_word_embeddings, source=os.fspath(path),
                         config_file=os.path.join(os.fspath(path), "config.json"))
        device = torch.device(device) if device is not None else torch.device("cpu")
        state = {k: state[k].to(device=device, dtype=dtype) for k in expected}
        model.load_state_dict(state, strict=True, assign=True)
        model.inv_freq = model._inv_freq(device)
        model.config = dataclasses.replace(config, torch_dtype=str(dtype).replace("torch.", ""))
        return model

    def save_pretrained(self, path: str | os.PathLike) -> None:
        """Write config.json + model.safetensors (HF names; no lm_head.weight when tied), atomically."""
        dtype = str(self.embed_tokens.weight.dtype).replace("torch.", "")
        save_hf_checkpoint(path, dataclasses.replace(self.config, torch_dtype=dtype).to_hf_dict(), self.state_dict())

    def num_parameters(self) -> int:
        """Number of distinct parameters (a tied head counts once)."""
        return sum(p.numel() for p in self.parameters())

    def kv_layout(self) -> tuple[int, int, int]:
        """(num_layers, num_kv_heads, head_dim): what a rollout KV cache must hold."""
        c = self.config
        return c.num_hidden_layers, c.num_key_value_heads, c.head_dim

    @property
    def lm_head_weight(self) -> torch.Tensor:
        return self.embed_tokens.weight if self.lm_head is None else self.lm_head.weight  # (V, H)

    # ---- forward ------------------------------------------------------------------------------
    def _rope(self, position_ids: torch.Tensor, dtype: torch.dtype):
        freqs = position_ids[..., None].float() * self.inv_freq  # (B, T, D/2)
        emb = torch.cat((freqs, freqs), dim=-1)[:, None]  # (B, 1, T, D): broadcast over heads
        return emb.cos().to(dtype), emb.sin().to(dtype)

    def _check_ids(self, input_ids: torch.Tensor) -> None:
        if input_ids.dim() != 2 or input_ids.dtype not in (torch.long, torch.int32):
            raise ValueError(f"input_ids must be an integer (B, T) tensor, got {input_ids.dtype} "
                             f"{tuple(input_ids.shape)}")

    def _run_layers(self, x, cos, sin, mask, cache=None):
        for layer in self.layers:
            if self.gradient_checkpointing and self.training and torch.is_grad_enabled():
                x = checkpoint(layer, x, cos, sin, mask, use_reentrant=False)
            else:
                x = layer(x, cos, sin, mask, cache)
        return self.norm(x)

    def _run_shared(self, input_ids: torch.Tensor, position_ids: torch.Tensor, valid: torch.Tensor,
                    P: int) -> torch.Tensor:
        """The layers over right-padded rows whose first P tokens agree: the prefix once, and each row's
        valid rest packed with the others' into one sequence (no pad token is computed), attending to
        the prefix's keys and causally to itself. The same outputs at valid positions as the rows in
        full (float rounding aside), in P + (valid tokens after the prefix) tokens; pad positions are 0."""
        B, T = input_ids.shape
        rest = valid.clone()
        rest[:, :P] = False  # (B, T): the tokens each row adds to the prefix, row-major when packed
        lens = tuple(int(n) for n in rest.sum(1).tolist())
        where = rest.nonzero(as_tuple=True)
        xp, xs = self.embed_tokens(input_ids[:1, :P]), self.embed_tokens(input_ids[where][None])  # (1, P, H), (1, N, H)
        cos_p, sin_p = self._rope(position_ids[:1, :P], xp.dtype)
        cos_s, sin_s = self._rope(position_ids[where][None], xs.dtype)
        S = max(lens)
        idx = torch.arange(S, device=input_ids.device)
        mask = torch.cat([torch.ones(S, P, dtype=torch.bool, device=input_ids.device), idx[None, :] <= idx[:, None]],
                         dim=1)  # (S, P + S): the whole prefix, then causal
        for layer in self.layers:
            if self.gradient_checkpointing and self.training and torch.is_grad_enabled():
                xp, xs = checkpoint(layer, xs, cos_s, sin_s, mask, None, (xp, cos_p, sin_p, lens), use_reentrant=False)
            else:
                xp, xs = layer(xs, cos_s, sin_s, mask, None, (xp, cos_p, sin_p, lens))
        hs = self.norm(xs)[0]  # (N, H)
        out = hs.new_zeros(B, T, hs.shape[-1]).index_put(where, hs)  # (B, T, H), 0 at the prefix and the pads
        return torch.cat([self.norm(xp).expand(B, -1, -1), out[:, P:]], dim=1)

    def hidden_states(self, input_ids: torch.Tensor, attention_mask: torch.Tensor | None = None,
                      position_ids: torch.Tensor | None = None, *, share_prefix: bool = False) -> torch.Tensor:
        """Final-norm hidden states (B, T, H) for input_ids (B, T); see the module docstring.
        ``share_prefix``: rows right-padded (or not padded) whose first tokens agree (a shared system
        prompt) compute that prefix once and skip their pad tokens (``_run_shared``; pad positions are
        then 0); positions must be the mask's."""
        self._check_ids(input_ids)
        B, T = input_ids.shape
        mask, positions_given = None, position_ids is not None
        if attention_mask is not None:
            if attention_mask.shape != (B, T):
                raise ValueError(f"attention_mask must have shape {(B, T)}, got {tuple(attention_mask.shape)}")
            valid = attention_mask.bool()
            if position_ids is None:
                position_ids = (valid.long().cumsum(-1) - 1).clamp(min=0)
            right_padded = not bool((valid[:, 1:] & ~valid[:, :-1]).any())
            if right_padded and share_prefix and not positions_given and B > 1:
                same = ((input_ids == input_ids[:1]).all(0) & valid.all(0)).long().cumprod(0)  # (T,)
                P = min(int(same.sum()), T - 1)
                if P > 0 and bool(valid[:, P:].any()):
                    return self._run_shared(input_ids, position_ids, valid, P)
            if right_padded:
                # Every row is a valid prefix (right padding or none): causal attention alone never
                # lets a valid query see a pad key, so the fast is_causal kernel gives the same
                # outputs at valid positions (pad positions are unspecified either way). An explicit
                # (B, 1, T, T) mask is ~7x slower on CPU for training-length sequences.
                x = self.embed_tokens(input_ids)  # (B, T, H)
                cos, sin = self._rope(position_ids, x.dtype)
                return self._run_layers(x, cos, sin, None)
            idx = torch.arange(T, device=input_ids.device)
            causal = idx[None, :] <= idx[:, None]  # (T, T)
            mask = (causal & valid[:, None, :]) | torch.eye(T, dtype=torch.bool, device=input_ids.device)
            mask = mask[:, None]  # (B, 1, T, T)
        elif position_ids is None:
            position_ids = torch.arange(T, device=input_ids.device).expand(B, T)
        if position_ids.shape != (B, T):
            raise ValueError(f"position_ids must have shape {(B, T)}, got {tuple(position_ids.shape)}")
        x = self.embed_tokens(input_ids)  # (B, T, H)
        cos, sin = self._rope(position_ids, x.dtype)
        return self._run_layers(x, cos, sin, mask)

    def forward(self, input_ids: torch.Tensor, attention_mask: torch.Tensor | None = None,
                position_ids: torch.Tensor | None = None, *, cache=None, last_only: bool = False,
                return_hidden: bool = False) -> torch.Tensor:
        """Logits (B, T, V) in the model dtype, or the final-norm hidden states (B, T, H) with
        ``return_hidden``. With ``cache`` (a rollout KVCache; position_ids required, attention_mask
        unused: the cache holds key validity) this is the cached decoding step, and ``last_only``
        keeps the last position only. Going through ``model(...)`` (not the helper methods) lets
        module hooks such as FSDP2's unshard/reshard fire on the root module too."""
        if cache is None:
            h = self.hidden_states(input_ids, attention_mask, position_ids)
            return h if return_hidden else F.linear(h, self.lm_head_weight)
        if position_ids is None or position_ids.shape != input_ids.shape:
            raise ValueError("cached forward needs position_ids with the shape of input_ids")
        x = self.embed_tokens(input_ids)  # (B, t, H)
        cos, sin = self._rope(position_ids, x.dtype)
        for layer in self.layers:
            x = layer(x, cos, sin, None, cache)
        if last_only:
            x = x[:, -1:]  # (B, 1, H)
        x = self.norm(x)
        if return_hidden:
            return x
        if self.lm_head is not None:
            return _decode_linear(self.lm_head, x, getattr(cache, "scratch", None))  # (B, t, V)
        scratch, w = getattr(cache, "scratch", None), self.embed_tokens.weight
        if scratch is None or w.device.type != "cpu" or torch.is_grad_enabled():
            return F.linear(x, w)  # (B, t, V)
        if "tied_head_t" not in scratch:
            scratch["tied_head_t"] = w.detach().t().contiguous()  # (H, V); see _decode_linear
        return x @ scratch["tied_head_t"]  # (B, t, V)

    def forward_cached(self, input_ids: torch.Tensor, position_ids: torch.Tensor, cache,
                       last_only: bool = False) -> torch.Tensor:
        """The rollout decoding contract (rollout/sampler.py): input_ids (B, t) at position_ids
        (B, t) against ``cache``; logits (B, t, V), or (B, 1, V) when ``last_only``."""
        return self(input_ids, position_ids=position_ids, cache=cache, last_only=last_only)
