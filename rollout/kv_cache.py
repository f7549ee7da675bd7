"""A preallocated key/value cache for batched, left-padded decoding (no transformers cache objects).

Shape letters (docs/interfaces.md, "Shape letters"): L layers, B batch rows, S cache slots
(prompt_len + max_new_tokens), t tokens in the current forward, Hkv key/value heads, D head_dim.

Slots are shared by all rows and filled left to right: slot s holds every row's token at step s
of the (left-padded) batch, and ``key_valid[b, s]`` says whether row b's slot s is a real token.
Positions (RoPE) are the model's business: the sampler passes per-row position ids.

Two modes:
  * dynamic (prefill and CPU/eager decode): ``open(valid)`` reserves t slots and builds the
    attention mask once for all layers; ``update`` writes K/V into those slots and returns views of
    the filled prefix ``[:length]`` (nothing beyond it is read, so step cost grows with context).
  * static (CUDA-graph decode, one token per step): ``make_static()`` freezes shapes; the write slot
    is a device tensor, ``update`` writes with ``index_copy_`` and returns the full buffers with a
    mask over all S slots (unfilled slots are invalid), so one captured graph serves every step.
    ``reset()`` empties the cache for another rollout while keeping every buffer (and so every
    address a captured graph reads): ``rollout.GraphPool`` reuses one cache and its graph across
    ``generate`` calls this way.

Mask rule: query i (at slot start+i) may attend key slot j iff j <= start+i and key_valid[b, j];
additionally a query always sees its own slot, so a pure-padding query gets finite output, not NaN.

A shared block (``open_shared(t)``, on an empty cache): slots [0, t) hold the same tokens in every
row (a common prompt prefix); its forward runs at batch 1 and ``update`` broadcasts its K/V into
every row. ``sdpa_mask(dtype)`` gives the open block's mask as SDPA takes it fastest: ``is_causal``
for a block that starts the cache without padding, else the additive float mask, built once per
``open`` (a decode step's is a view of a per-slot row, no allocation). ``rewind`` and ``compact``
take back rejected speculative tokens (``rollout.speculative``).
"""
from __future__ import annotations

import torch

__all__ = ["KVCache"]


class KVCache:
    """Per-layer K/V buffers (L, B, Hkv, S, D) plus key validity (B, S)."""

    def __init__(self, num_layers: int, batch_size: int, max_len: int, num_kv_heads: int, head_dim: int, *,
                 dtype: torch.dtype, device: torch.device | str) -> None:
        for name, val in (("num_layers", num_layers), ("batch_size", batch_size), ("max_len", max_len),
                          ("num_kv_heads", num_kv_heads), ("head_dim", head_dim)):
            if int(val) <= 0:
                raise ValueError(f"KVCache {name} must be positive, got {val}")
        shape = (num_layers, batch_size, num_kv_heads, max_len, head_dim)
        self.k = torch.zeros(shape, dtype=dtype, device=device)  # (L, B, Hkv, S, D)
        self.v = torch.zeros(shape, dtype=dtype, device=device)  # (L, B, Hkv, S, D)
        self.key_valid = torch.zeros(batch_size, max_len, dtype=torch.bool, device=device)  # (B, S)
        self.max_len = max_len
        self.length = 0  # slots filled (host-side; dynamic mode)
        self.static = False
        self._start = 0
        self._mask: torch.Tensor | None = None
        self._slot: torch.Tensor | None = None
        self._ones = torch.ones(batch_size, 1, dtype=torch.bool, device=device)
        self._shared = False  # the open slots hold one token sequence for every row (``open_shared``)
        self._causal = False  # the open block is plain causal attention over itself (no pad, from slot 0)
        self._bias: torch.Tensor | None = None  # the open block's additive mask (``sdpa_mask``), memoised
        self._bias_keys: torch.Tensor | None = None  # (B, S) 0 / -inf per key slot, kept in step with key_valid
        self._ones_open = False  # the open block is one real token per row (``open_decode``)
        # Per-rollout workspace for the model (e.g. re-laid-out weights); weights cannot change
        # while one cache is in use, so anything derived from them may be kept here.
        self.scratch: dict = {}

    def open_decode(self) -> None:
        """``open`` for one real token per row (the decode step), without extra allocations."""
        self.open(self._ones)

    @property
    def num_layers(self) -> int:
        return self.k.shape[0]

    def nbytes(self, length: int | None = None) -> int:
        """Bytes of K and V held in the first ``length`` slots (all slots by default)."""
        length = self.max_len if length is None else length
        return 2 * self.k[:, :, :, :length].numel() * self.k.element_size()

    # ---- dynamic mode -------------------------------------------------------------------------
    def open(self, valid: torch.Tensor) -> None:
        """Reserve the next t slots for one forward; ``valid`` (B, t) bool marks real tokens."""
        if self.static:
            raise RuntimeError("KVCache.open: the cache is in static (CUDA-graph) mode")
        B, t = valid.shape
        if B != self.k.shape[1]:
            raise ValueError(f"KVCache.open: valid has {B} rows, cache has {self.k.shape[1]}")
        start, end = self.length, self.length + t
        if end > self.max_len:
            raise ValueError(f"KVCache overflow: {end} slots needed, {self.max_len} allocated")
        self.key_valid[:, start:end] = valid
        if self._bias_keys is not None:
            if valid is self._ones:
                self._bias_keys[:, start:end] = 0.0
            else:
                self._bias_keys[:, start:end] = torch.where(valid, 0.0, float("-inf"))
        self._shared, self._bias, self._ones_open = False, None, t == 1 and valid is self._ones
        self._causal = start == 0 and bool(valid.all())
        keys = self.key_valid[:, :end]  # (B, S')
        if t == 1 and valid is self._ones:
            mask = keys[:, None, :]  # (B, 1, S'): the new slot is valid, no self-slot fix-up needed
        elif t == 1:
            mask = keys[:, None, :].clone()  # (B, 1, S')
            mask[:, :, start] = True
        else:
            q_slot = torch.arange(start, end, device=valid.device)  # (t,)
            k_slot = torch.arange(end, device=valid.device)  # (S',)
            causal = k_slot[None, :] <= q_slot[:, None]  # (t, S')
            mask = (causal & keys[:, None, :]) | (k_slot[None, :] == q_slot[:, None])  # (B, t, S')
        self._mask = mask[:, None]  # (B, 1, t, S')
        self._start, self.length = start, end

    def update(self, layer_idx: int, k: torch.Tensor, v: torch.Tensor):
        """Write this forward's k, v (B, Hkv, t, D) for ``layer_idx``; return (keys, values, mask):
        keys/values (B, Hkv, S', D) and the bool attention mask (B, 1, t, S'), True = attend."""
        if self.static:
            self.k[layer_idx].index_copy_(2, self._slot, k)
            self.v[layer_idx].index_copy_(2, self._slot, v)
            return self.k[layer_idx], self.v[layer_idx], self._mask
        start, end = self._start, self.length
        if k.shape[2] != end - start:
            raise ValueError(f"KVCache.update: got {k.shape[2]} tokens, open() reserved {end - start}")
        self.k[layer_idx, :, :, start:end] = k  # a shared block: (1, ...) broadcast to every row
        self.v[layer_idx, :, :, start:end] = v
        rows = 1 if self._shared else self.k.shape[1]
        return self.k[layer_idx, :rows, :, :end], self.v[layer_idx, :rows, :, :end], self._mask

    def open_shared(self, t: int) -> None:
        """Reserve the first t slots for a token block that every row shares (a common prompt
        prefix): the forward runs at batch 1, ``update`` takes k, v (1, Hkv, t, D), writes them
        into every row and returns row 0's keys, values and the causal mask (1, 1, t, t). Only on
        an empty cache (slot 0 on), so that every row's keys are the same."""
        if self.static:
            raise RuntimeError("KVCache.open_shared: the cache is in static (CUDA-graph) mode")
        if self.length != 0:
            raise RuntimeError(f"KVCache.open_shared: the cache holds {self.length} slots; a shared block starts it")
        self.open(torch.ones(1, t, dtype=torch.bool, device=self.key_valid.device).expand(self.k.shape[1], t))
        self._shared = True
        self._mask = self._mask[:1]  # (1, 1, t, t): causal

    def sdpa_mask(self, dtype: torch.dtype) -> tuple[torch.Tensor | None, bool]:
        """The open block's mask in the form SDPA runs fastest, equal to ``update``'s bool mask:
        (None, True) when it is plain causal attention over the block itself (slot 0 on, no pad:
        ``is_causal``), else (the additive mask, False): 0 where the bool mask is True, -inf
        elsewhere, in ``dtype`` (what SDPA turns a bool mask into, once per layer), built once per
        ``open``. A decode step's is a view of a (B, S) per-slot row kept in step with
        ``key_valid``: no allocation per token. Static (CUDA-graph) mode: the bool mask."""
        if self.static:
            return self._mask, False
        if self._causal:
            return None, True
        if self._bias is None or self._bias.dtype != dtype:
            if self._ones_open:
                if self._bias_keys is None or self._bias_keys.dtype != dtype:
                    self._bias_keys = torch.zeros(self.key_valid.shape, dtype=dtype,
                                                  device=self.key_valid.device).masked_fill_(~self.key_valid,
                                                                                             float("-inf"))
                self._bias = self._bias_keys[:, None, None, :self.length]  # (B, 1, 1, S')
            else:
                m = self._mask  # (B, 1, t, S')
                self._bias = torch.zeros(m.shape, dtype=dtype, device=m.device).masked_fill_(~m, float("-inf"))
        return self._bias, False

    def rewind(self, start: int, keep: torch.Tensor) -> None:
        """Take back part of what the forwards since slot ``start`` wrote (speculative decoding):
        slots from ``start + t`` on are dropped (``length`` = start + t) and slot ``start + j`` of
        row b stays a key only where ``keep[b, j]`` (B, t) bool is True; the others become holes
        that no later query sees. Dynamic mode only."""
        if self.static:
            raise RuntimeError("KVCache.rewind: the cache is in static (CUDA-graph) mode")
        t = keep.shape[1]
        if start < 0 or start + t > self.length or keep.shape[0] != self.k.shape[1]:
            raise ValueError(f"KVCache.rewind: slots [{start}, {start + t}) for {keep.shape[0]} rows, the cache "
                             f"holds {self.length} slots of {self.k.shape[1]} rows")
        self.key_valid[:, start + t:self.length] = False
        self.key_valid[:, start:start + t] &= keep
        self.length = start + t
        self._mask = self._bias = self._bias_keys = None  # rebuilt from key_valid by the next open

    def compact(self) -> None:
        """Squeeze out the holes ``rewind`` left: each row's valid slots move to the front, in
        order, K/V with them; ``length`` becomes the most valid slots of any row. Positions are the
        caller's (explicit position ids), so what every later query attends to is unchanged."""
        if self.static:
            raise RuntimeError("KVCache.compact: the cache is in static (CUDA-graph) mode")
        n = self.length
        valid = self.key_valid[:, :n]  # (B, S')
        order = torch.sort((~valid).to(torch.int8), dim=1, stable=True).indices  # (B, S') valid slots first
        keep = int(valid.sum(dim=1).max()) if n else 0
        idx = order[:, :keep]  # (B, S'')
        L, B, H, _, D = self.k.shape
        gather = idx[None, :, None, :, None].expand(L, B, H, keep, D)
        self.k[:, :, :, :keep] = self.k[:, :, :, :n].gather(3, gather)
        self.v[:, :, :, :keep] = self.v[:, :, :, :n].gather(3, gather)
        self.key_valid[:, :keep] = valid.gather(1, idx)
        self.key_valid[:, keep:] = False
        self.length = keep
        self._mask = self._bias = self._bias_keys = None

    def reset(self) -> None:
        """Empty the cache (no valid key, length 0, dynamic mode, K/V zeroed, scratch cleared) in
        place: the buffers, the static write slot included, keep their storage, so a CUDA graph
        captured over this cache stays valid (``rollout.GraphPool``). The state equals a fresh
        cache's."""
        self.k.zero_()
        self.v.zero_()
        self.key_valid.zero_()
        self.length, self._start, self.static, self._mask = 0, 0, False, None
        self._shared = self._causal = self._ones_open = False
        self._bias = self._bias_keys = None
        self.scratch.clear()

    # ---- static mode (one decode token per step, fixed shapes) ---------------------------------
    def make_static(self) -> None:
        """Switch to static decoding from the current length on (after a dynamic prefill). The
        write slot tensor is created once and later set in place (a captured graph reads it)."""
        self.static = True
        if self._slot is None:
            self._slot = torch.tensor([self.length], dtype=torch.long, device=self.k.device)  # (1,)
        else:
            self._slot.fill_(self.length)
        self._mask = self.key_valid[:, None, None, :]  # (B, 1, 1, S): a view, updated in place

    def static_begin(self) -> None:
        """Mark the write slot valid for every row (graph-capturable)."""
        self.key_valid.index_fill_(1, self._slot, True)

    def static_end(self) -> None:
        """Advance the write slot (graph-capturable)."""
        self._slot.add_(1)
