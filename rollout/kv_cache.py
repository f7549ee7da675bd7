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
        self.k[layer_idx, :, :, start:end] = k
        self.v[layer_idx, :, :, start:end] = v
        return self.k[layer_idx, :, :, :end], self.v[layer_idx, :, :, :end], self._mask

    def reset(self) -> None:
        """Empty the cache (no valid key, length 0, dynamic mode, K/V zeroed, scratch cleared) in
        place: the buffers, the static write slot included, keep their storage, so a CUDA graph
        captured over this cache stays valid (``rollout.GraphPool``). The state equals a fresh
        cache's."""
        self.k.zero_()
        self.v.zero_()
        self.key_valid.zero_()
        self.length, self._start, self.static, self._mask = 0, 0, False, None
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
