"""Batched autoregressive sampling with a preallocated KV cache: ``generate`` -> ``Rollout``.

Shape letters (the project's legend, docs/interfaces.md "Shape letters"): B batch rows, P longest
prompt, M max_new_tokens, G <= M the longest completion generated, T = P + G total columns, V
vocabulary, S = P + M cache slots.

Algorithm (docs/method.md, "Sampling"):
  1. Left-pad the prompts to P; positions are cumsum(prompt_mask) - 1 per row, so a row's first
     real token has position 0 whatever its padding.
  2. Prefill: one cached forward over the (B, P) prompt block; logits of the last column only.
  3. Decode: sample in fp32 (``rollout.sampling``), force finished rows to ``pad_token_id`` with
     log-prob 0, record, then one cached forward of the (B, 1) new tokens at per-row positions.
     A row finishes at its first token in ``eos_token_ids``; that EOS is part of the completion
     (completion_mask covers it), nothing after it is. Rows that never stop run to M tokens.
  4. "All rows done?" is read on the host only every ``stop_check_interval`` steps, so the decode
     loop does not synchronise with the device every token.

The forward contract a model must satisfy ("any model" works if it has these):
  * ``model.kv_layout() -> (num_layers, num_kv_heads, head_dim)``; dtype and device are those of
    ``next(model.parameters())``; the cache is allocated once for S = P + M slots.
  * ``model.forward_cached(input_ids (B, t) long, position_ids (B, t) long, cache: KVCache,
    last_only: bool) -> logits (B, t, V)`` (or (B, 1, V) when ``last_only``), any float dtype.
    Each attention layer i calls ``keys, values, mask = cache.update(i, k, v)`` once per call with
    its post-RoPE k, v (B, Hkv, t, D) and attends q (B, Hq, t, D) over keys/values (B, Hkv, S', D)
    with the bool mask (B, 1, t, S') (True = attend; pad keys and future slots are False). The
    model keeps no state between calls; per-rollout derived data may go in ``cache.scratch``
    (a dict living as long as the cache, i.e. one ``generate`` call). For ``cuda_graph=True`` the forward must
    also be capturable: no host synchronisation, and read the cache only through ``cache.update``.
    ``distill.model.CausalLM`` implements this (``forward_cached`` goes through ``model(...)``).
Finished rows keep being computed (static batch) but their tokens are forced to pad and their
outputs ignored; every decode slot is a valid key, which no real token of that row ever sees
after its EOS anyway.

CUDA graphs (``cuda_graph=True``, CUDA only): after the eager prefill the cache switches to its
static mode and one decode forward is captured in a torch.cuda.CUDAGraph, then replayed per token
with the token and position written into static input buffers; sampling stays eager. This removes
per-kernel launch overhead (what dominates small-batch GPU decoding). Each step then attends over
all S slots (masked), so it trades a little bandwidth for launch overhead. Results equal the eager
path up to floating-point reduction order.

Deliberate choices:
  1. ``Rollout.logprobs`` holds log q(token) of the distribution sampled from (after temperature,
     top-k, top-p); for greedy (temperature 0) it holds log_softmax(raw logits) at the argmax.
  2. ``tokens`` is trimmed to P + G columns (G = longest completion); all-pad trailing columns
     (from the periodic stop check) are dropped.
  3. Per-row seeds: ``seed`` may be a sequence of B ints; row b then draws its race noise from its
     own torch.Generator seeded with ``seed[b]`` (``rollout.sampling.race_noise``), V exponentials
     per step, the same draws ``generate(model, [prompts[b]], seed=seed[b])`` makes alone. So a
     row's tokens depend only on its prompt and its seed, not on the batch it was decoded in (the
     trainer seeds rollouts per example, independent of ranks and micro-batching); they equal the
     alone run's up to the logits' floating-point batch invariance (``test_batch_invariance``).
     Every row draws once at every step, finished or not: a row's draws before its EOS are
     those of the alone run, and draws after it only feed forced pads. The forward stays batched;
     only the noise draw is per row (B small generator calls per step). An int ``seed`` keeps one
     generator for the whole batch.
"""
from __future__ import annotations

import dataclasses
import operator
from collections.abc import Sequence

import torch

from rollout.kv_cache import KVCache
from rollout.sampling import check_sampling_args, select_tokens

__all__ = ["Rollout", "generate"]


@dataclasses.dataclass(frozen=True)
class Rollout:
    """One batch of sampled completions (all tensors on the model's device).

    tokens:          (B, T) long, left-padded prompt followed by the completion (pad after EOS).
    prompt_mask:     (B, T) bool, True on real prompt tokens.
    completion_mask: (B, T) bool, True on sampled tokens up to and including the first EOS.
    logprobs:        (B, T) float32, log-prob of each sampled completion token under the sampling
                     distribution (see module docstring), 0 where completion_mask is False.
    completions:     list of B token-id lists (EOS included where produced).
    finished:        (B,) bool, True where the row produced an EOS (False: hit max_new_tokens).
    """

    tokens: torch.Tensor
    prompt_mask: torch.Tensor
    completion_mask: torch.Tensor
    logprobs: torch.Tensor
    completions: list[list[int]]
    finished: torch.Tensor | None = None

    @property
    def completion_lengths(self) -> torch.Tensor:
        """(B,) long: tokens sampled per row (EOS included)."""
        return self.completion_mask.sum(dim=1)

    @property
    def attention_mask(self) -> torch.Tensor:
        """(B, T) bool: prompt or completion (what a teacher-forced forward should see)."""
        return self.prompt_mask | self.completion_mask


def _left_pad(prompts: Sequence[Sequence[int]], pad_token_id: int):
    if not isinstance(prompts, (list, tuple)) or not prompts:
        raise ValueError("prompts must be a non-empty list of token-id lists")
    lens = []
    for i, p in enumerate(prompts):
        if len(p) == 0:
            raise ValueError(f"prompts[{i}] is empty; every prompt needs at least one token")
        lens.append(len(p))
    P = max(lens)
    ids = torch.full((len(prompts), P), pad_token_id, dtype=torch.long)
    mask = torch.zeros(len(prompts), P, dtype=torch.bool)
    for i, p in enumerate(prompts):
        ids[i, P - lens[i]:] = torch.as_tensor(list(p), dtype=torch.long)
        mask[i, P - lens[i]:] = True
    return ids, mask


def _generators(seed, generator, batch: int, device: torch.device):
    """The generator argument for ``select_tokens``: None, one torch.Generator, or ``batch`` of them."""
    if seed is None:
        if generator is None or isinstance(generator, torch.Generator):
            return generator
        gens = list(generator)
        if len(gens) != batch or not all(isinstance(g, torch.Generator) for g in gens):
            raise ValueError(f"generator must be one torch.Generator or {batch} of them (one per prompt), "
                             f"got {len(gens)} items")
        return gens
    ndim = getattr(seed, "ndim", None)  # tensors / arrays: 0-dim is one seed, 1-dim one per row
    if ndim == 0 or (ndim is None and not isinstance(seed, Sequence)):
        try:
            return torch.Generator(device=device).manual_seed(operator.index(seed))
        except TypeError:
            raise ValueError(f"seed must be an int or a sequence of ints (one per prompt), got {seed!r}") from None
    if isinstance(seed, (str, bytes)):
        raise ValueError(f"seed must be an int or a sequence of ints (one per prompt), got {seed!r}")
    seeds = list(seed)
    if len(seeds) != batch:
        raise ValueError(f"seed: got {len(seeds)} seeds for {batch} prompts; pass one int or one seed per prompt")
    gens = []
    for i, s in enumerate(seeds):
        try:
            gens.append(torch.Generator(device=device).manual_seed(operator.index(s)))
        except TypeError:
            raise ValueError(f"seed[{i}] must be an int, got {s!r}") from None
    return gens


@torch.inference_mode()
def generate(model, prompts: Sequence[Sequence[int]], *, max_new_tokens: int, temperature: float = 1.0,
             top_p: float = 1.0, top_k: int = 0, eos_token_ids: Sequence[int] = (), pad_token_id: int = 0,
             seed: int | Sequence[int] | None = None,
             generator: torch.Generator | Sequence[torch.Generator] | None = None,
             device: torch.device | str | None = None, cuda_graph: bool = False,
             stop_check_interval: int = 8) -> Rollout:
    """Sample completions for ``prompts`` (list of token-id lists, any lengths) from ``model``.

    temperature 0 = greedy. ``seed``: an int seeds one private torch.Generator for the batch
    (reproducible rollouts); a sequence of ints, one per prompt, gives row b its own generator
    seeded with ``seed[b]``, so row b samples exactly what it would sample alone with that seed
    (deliberate choice 3). ``generator`` passes one generator, or one per prompt, explicitly
    (``seed`` wins if both). ``device`` defaults to the model's.
    Returns a ``Rollout`` (shapes in its docstring)."""
    if not isinstance(max_new_tokens, int) or max_new_tokens < 1:
        raise ValueError(f"max_new_tokens must be an int >= 1, got {max_new_tokens!r}")
    check_sampling_args(temperature, top_k, top_p)
    if stop_check_interval < 1:
        raise ValueError(f"stop_check_interval must be >= 1, got {stop_check_interval}")
    param = next(model.parameters())
    device = torch.device(device) if device is not None else param.device
    if cuda_graph and device.type != "cuda":
        raise ValueError(f"cuda_graph=True needs a CUDA device, got {device}")
    prompt_ids, prompt_valid = _left_pad(prompts, pad_token_id)  # (B, P)
    B, P = prompt_ids.shape
    generator = _generators(seed, generator, B, device)
    M = max_new_tokens
    prompt_ids, prompt_valid = prompt_ids.to(device), prompt_valid.to(device)
    num_layers, num_kv, head_dim = model.kv_layout()
    cache = KVCache(num_layers, B, P + M, num_kv, head_dim, dtype=param.dtype, device=device)
    eos = torch.tensor(sorted(set(int(e) for e in eos_token_ids)), dtype=torch.long, device=device)

    # ---- prefill --------------------------------------------------------------------------
    positions = (prompt_valid.long().cumsum(-1) - 1).clamp(min=0)  # (B, P)
    cache.open(prompt_valid)
    logits = model.forward_cached(prompt_ids, positions, cache, last_only=True)[:, -1]  # (B, V)
    next_pos = positions[:, -1:] + 1  # (B, 1)

    step = _GraphStep(model, cache, B, device) if cuda_graph and M > 1 else None
    out = torch.full((B, M), pad_token_id, dtype=torch.long, device=device)  # (B, M)
    out_lp = torch.zeros(B, M, dtype=torch.float32, device=device)  # (B, M)
    out_mask = torch.zeros(B, M, dtype=torch.bool, device=device)  # (B, M)
    done = torch.zeros(B, dtype=torch.bool, device=device)  # (B,)
    pad = torch.full((B,), pad_token_id, dtype=torch.long, device=device)

    # ---- decode ---------------------------------------------------------------------------
    for i in range(M):
        tok, lp = select_tokens(logits, temperature=temperature, top_k=top_k, top_p=top_p, generator=generator)
        active = ~done
        tok = torch.where(active, tok, pad)
        out[:, i] = tok
        out_lp[:, i] = lp.masked_fill(done, 0.0)
        out_mask[:, i] = active
        if eos.numel():
            done = done | torch.isin(tok, eos)
        if i + 1 == M or ((i + 1) % stop_check_interval == 0 and bool(done.all())):
            break
        if step is not None:
            logits = step(tok, next_pos)
        else:
            cache.open_decode()
            logits = model.forward_cached(tok[:, None], next_pos, cache)[:, -1]  # (B, V)
        next_pos = next_pos + 1

    # ---- assemble -------------------------------------------------------------------------
    lengths = out_mask.sum(dim=1)  # (B,)
    G = int(lengths.max())
    tokens = torch.cat([prompt_ids, out[:, :G]], dim=1)  # (B, P + G)
    zeros = torch.zeros(B, P, dtype=torch.bool, device=device)
    completion_mask = torch.cat([zeros, out_mask[:, :G]], dim=1)
    prompt_mask = torch.cat([prompt_valid, torch.zeros(B, G, dtype=torch.bool, device=device)], dim=1)
    logprobs = torch.cat([torch.zeros(B, P, dtype=torch.float32, device=device), out_lp[:, :G]], dim=1)
    out_cpu, lengths_cpu = out[:, :G].cpu(), lengths.cpu()
    completions = [out_cpu[b, : int(lengths_cpu[b])].tolist() for b in range(B)]
    return Rollout(tokens=tokens, prompt_mask=prompt_mask, completion_mask=completion_mask,
                   logprobs=logprobs, completions=completions, finished=done.clone())


class _GraphStep:
    """One decode forward captured as a CUDA graph over static buffers (see module docstring)."""

    def __init__(self, model, cache: KVCache, batch_size: int, device: torch.device) -> None:
        self.model, self.cache = model, cache
        self.tok = torch.zeros(batch_size, 1, dtype=torch.long, device=device)
        self.pos = torch.zeros(batch_size, 1, dtype=torch.long, device=device)
        cache.make_static()
        saved_valid, saved_slot = cache.key_valid.clone(), cache._slot.clone()
        stream = torch.cuda.Stream(device)
        stream.wait_stream(torch.cuda.current_stream(device))
        with torch.cuda.stream(stream):
            for _ in range(2):  # warm-up (allocations, lazy init) outside the graph
                self._body()
        torch.cuda.current_stream(device).wait_stream(stream)
        cache.key_valid.copy_(saved_valid)
        cache._slot.copy_(saved_slot)
        self.graph = torch.cuda.CUDAGraph()
        with torch.cuda.graph(self.graph):
            self.logits = self._body()  # (B, V) static output buffer

    def _body(self) -> torch.Tensor:
        self.cache.static_begin()
        logits = self.model.forward_cached(self.tok, self.pos, self.cache)[:, -1].float()  # (B, V)
        self.cache.static_end()
        return logits

    def __call__(self, tok: torch.Tensor, pos: torch.Tensor) -> torch.Tensor:
        self.tok.copy_(tok[:, None])
        self.pos.copy_(pos)
        self.graph.replay()
        return self.logits
