"""Token cross-entropy, the SFT loss, as a chunk kernel for ``fused_linear_cross_entropy``.

1. Per row: CE = logsumexp(z) - z[y] = -log softmax(z)[y] (no temperature, no label smoothing).
2. Loss = sum over valid rows / D (``num_tokens`` or the valid count; see ``_rows``).
3. Per-row gradient w.r.t. the logits: softmax(z) - onehot(y).

The plain reference (log_softmax + gather on full logits) lives in ``tests/loss_reference.py``;
on plain logits ``torch.nn.functional.cross_entropy(..., reduction="sum") / D`` is the same loss.

Shape letters: R valid rows, V vocabulary.
"""
from __future__ import annotations

import torch


def cross_entropy_chunk_kernel(
    student_logits: torch.Tensor,
    teacher_logits: None,
    targets: torch.Tensor,
    *,
    need_grad: bool,
    need_metrics: bool,
):
    """One chunk of the fused CE: (loss_rows (R,), grad (R, V) or None, metric sums dict of (R,)).

    ``student_logits`` (R, V) in the compute dtype is reused in place; ``teacher_logits`` is unused.
    """
    idx = targets[:, None]  # (R, 1)
    s = torch.log_softmax(student_logits, dim=-1)  # (R, V)
    del student_logits
    loss = -s.gather(1, idx).squeeze(1)  # (R,)
    metrics = {}
    if need_metrics:
        metrics["entropy"] = -(s.exp() * s).sum(-1)
        metrics["accuracy"] = (s.argmax(-1) == targets).to(s.dtype)
    grad = None
    if need_grad:
        grad = s.exp_()
        grad.scatter_add_(1, idx, torch.full_like(idx, -1.0, dtype=grad.dtype))  # (R, V)
    return loss, grad, metrics
