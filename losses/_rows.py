"""Row selection and the token-count reduction shared by the plain and the fused losses.

Reduction contract (every loss in ``losses``): loss = (sum over valid positions n of w_n * the
per-token loss) / D, with w_n = ``weights`` at n (1 when ``weights`` is None) and D = ``num_tokens``
when given (the caller's global count of valid tokens over all micro-batches and ranks, so
gradients add up across micro-batches) and otherwise the number of valid positions in this call
(TRL's per-micro-batch mean). With no valid position and no ``num_tokens`` the loss is an exact 0
with zero gradients, never 0/0.

The paper's per-sequence average, (1 / |batch|) sum_b (1 / |y_b|) sum_n l_bn, is this contract with
``weights = sequence_weights(mask)`` (1 / |y_b| on row b's valid positions) and D = the number of
sequences (over all micro-batches and ranks, for a result that does not depend on the split).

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


def sequence_weights(mask: torch.Tensor, dtype: torch.dtype = torch.float32) -> torch.Tensor:
    """(B, T) bool -> (B, T) ``dtype``: 1 / (valid positions of row b) on row b's valid positions,
    0 elsewhere (a row with none is all 0). Each row's weights sum to 1 (or 0)."""
    if not isinstance(mask, torch.Tensor) or mask.dtype != torch.bool or mask.dim() != 2:
        raise ValueError(f"mask: expected a (B, T) bool tensor, got {getattr(mask, 'dtype', type(mask))} "
                         f"of shape {tuple(getattr(mask, 'shape', ()))}")
    counts = mask.sum(-1, keepdim=True).clamp_min(1).to(dtype)  # (B, 1)
    return mask.to(dtype) / counts


def valid_weights(weights: torch.Tensor | None, mask: torch.Tensor | None) -> torch.Tensor | None:
    """(...) -> (R,) weights at valid positions, or None."""
    if weights is None:
        return None
    return weights.reshape(-1) if mask is None else weights[mask]


def denominator(valid_count: int, num_tokens):
    """D of the reduction contract; a Python number or the caller's 0-dim tensor."""
    if num_tokens is not None:
        return num_tokens
    return max(valid_count, 1)
