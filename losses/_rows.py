"""Row selection and the token-count reduction shared by the plain and the fused losses.

Reduction contract (every loss in ``losses``): loss = (sum over valid positions of the per-token
loss) / D, with D = ``num_tokens`` when given (the caller's global count of valid tokens over all
micro-batches and ranks, so gradients add up across micro-batches) and otherwise the number of
valid positions in this call (TRL's per-micro-batch mean). With no valid position and no
``num_tokens`` the loss is an exact 0 with zero gradients, never 0/0.

Shape letters: R valid rows, V vocabulary, H hidden size; ``...`` the caller's leading shape.
"""
from __future__ import annotations

import torch


def valid_rows(x: torch.Tensor, mask: torch.Tensor | None) -> torch.Tensor:
    """(..., F) -> (R, F): the rows at valid positions (all rows when ``mask`` is None).

    Selecting before any arithmetic means garbage at masked positions (inf, NaN) never enters
    the loss or its gradient.
    """
    if mask is None:
        return x.reshape(-1, x.shape[-1])  # (R, F)
    return x[mask]  # (R, F)


def valid_ids(ids: torch.Tensor, mask: torch.Tensor | None) -> torch.Tensor:
    """(...) -> (R,) int64 ids at valid positions."""
    flat = ids.reshape(-1) if mask is None else ids[mask]
    return flat.long()  # (R,)


def denominator(valid_count: int, num_tokens):
    """D of the reduction contract; a Python number or the caller's 0-dim tensor."""
    if num_tokens is not None:
        return num_tokens
    return max(valid_count, 1)
