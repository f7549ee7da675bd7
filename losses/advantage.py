"""Sampled-token advantage, the dense-feedback RL baseline, on plain logits (docs/method.md, "Sampled-token
advantage (the RL baseline)").

With s = log_softmax(z_S / tau), t = log_softmax(z_T / tau) and y_n the student's sampled token:

1. A_n = stopgrad(t[y_n] - s[y_n]) (teacher-minus-student log-prob of the sampled token).
2. Loss = -(1 / D) * sum over valid n of w_n * A_n * s[y_n]; D = ``num_tokens`` or the valid count,
   w_n = ``weights`` (default 1: per token; ``sequence_weights`` gives the paper's per-sequence
   average; see ``_rows``). No KL penalty, clipping, ratio or baseline.
3. Both log-probs use logits / tau; the OPSD code uses the sampling temperature. Default tau = 1.
4. Per-row gradient w.r.t. the raw student logits (used by the fused loss):
   d(-A s[y])/dz_S = (A / tau) * (S - onehot(y)).
5. In expectation over y ~ S it equals the reverse-KL gradient: E_y[-A(y) grad s[y]] = grad KL(S||T)
   (the log-prob identity sum_y S(y) grad s[y] = 0 removes the term from differentiating A).

Shape letters: R valid rows, V vocabulary; ``...`` the caller's leading shape (e.g. B, T).
"""
from __future__ import annotations

import torch

from ._checks import (
    check_logit_pair,
    check_mask,
    check_num_tokens,
    check_temperature,
    check_token_ids,
    check_token_range,
    check_weights,
    compute_dtype,
)
from ._rows import denominator, valid_ids, valid_rows, valid_weights
from .jsd import scaled_log_softmax


def sampled_token_advantage(
    student_logits: torch.Tensor,
    teacher_logits: torch.Tensor,
    tokens: torch.Tensor,
    mask: torch.Tensor | None = None,
    *,
    temperature: float = 1.0,
    num_tokens=None,
    weights: torch.Tensor | None = None,
) -> torch.Tensor:
    """RL-baseline loss on plain logits; differentiable w.r.t. ``student_logits`` only.

    Args:
        student_logits: (..., V) float.
        teacher_logits: (..., V), same shape; detached.
        tokens: (...) integer sampled token ids; row i of the logits predicts tokens[i] (alignment
            is the caller's job). Masked positions may hold any value (e.g. -100).
        mask: (...) bool valid positions; None means all valid.
        temperature: tau > 0 dividing both logits.
        num_tokens: the reduction's D; None -> valid count here.
        weights: (...) float per-position weights w_n; None -> 1.
    Returns:
        0-dim fp32 (fp64 for fp64 input) tensor, equation 2.
    """
    check_logit_pair(student_logits, teacher_logits)
    lead = student_logits.shape[:-1]
    check_mask(mask, lead)
    check_token_ids(tokens, lead, "tokens")
    temperature = check_temperature(temperature)
    check_num_tokens(num_tokens)
    check_weights(weights, lead)
    dtype = compute_dtype(student_logits.dtype, teacher_logits.dtype)
    y = valid_ids(tokens, mask)[:, None]  # (R, 1)
    check_token_range(y, student_logits.shape[-1], "tokens")
    s_y = scaled_log_softmax(valid_rows(student_logits, mask), temperature, dtype).gather(1, y)  # (R, 1)
    with torch.no_grad():
        t_y = scaled_log_softmax(valid_rows(teacher_logits, mask), temperature, dtype).gather(1, y)
        advantage = t_y - s_y
    w = valid_weights(weights, mask)
    if w is not None:
        advantage = advantage * w.to(dtype)[:, None]
    return -(advantage * s_y).sum() / denominator(y.shape[0], num_tokens)


def advantage_chunk_kernel(
    student_logits: torch.Tensor,
    teacher_logits: torch.Tensor,
    targets: torch.Tensor,
    *,
    temperature: float,
    need_grad: bool,
    need_metrics: bool,
):
    """One chunk of the fused advantage loss: per-row loss, gradient (equation 4), metrics.

    Args:
        student_logits, teacher_logits: (R, V) compute dtype; reused in place.
        targets: (R,) int64 sampled tokens.
    Returns:
        (loss_rows (R,), grad (R, V) or None, metric sums dict of (R,)).
    """
    idx = targets[:, None]  # (R, 1)
    with torch.no_grad():
        t_y = scaled_log_softmax(teacher_logits, temperature, teacher_logits.dtype).gather(1, idx).squeeze(1)
    del teacher_logits
    s = scaled_log_softmax(student_logits, temperature, student_logits.dtype)  # (R, V)
    del student_logits
    s_y = s.gather(1, idx).squeeze(1)  # (R,)
    advantage = t_y - s_y
    metrics = {}
    if need_metrics:
        metrics["kl_estimate"] = s_y - t_y
        metrics["student_entropy"] = -(s.exp() * s).sum(-1)
    grad = None
    if need_grad:
        grad = s.exp_()  # S, in place of s
        grad.scatter_add_(1, idx, torch.full_like(idx, -1.0, dtype=grad.dtype))
        grad.mul_((advantage / temperature)[:, None])  # (R, V)
    return -advantage * s_y, grad, metrics
