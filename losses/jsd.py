"""Generalized Jensen-Shannon divergence, the GKD loss, on plain logits (docs/method.md, "Generalized JSD
(the GKD loss)").

With s = log_softmax(z_S / tau), t = log_softmax(z_T / tau) over the vocabulary, S = e^s, T = e^t:

1. Mixture M = beta * T + (1 - beta) * S, in log space: log M = logaddexp(t + log beta, s + log(1 - beta)).
2. Per token JSD_beta = beta * KL(T || M) + (1 - beta) * KL(S || M), summed over V.
3. Endpoints are TRL's special cases, not limits: beta = 0 -> KL(T || S) (forward),
   beta = 1 -> KL(S || T) (reverse). (The general formula tends to 0 at both ends.)
4. Temperature divides the logits; no tau^2 factor. TRL's GKD training path uses tau = 1.
5. Closed-form gradient per token w.r.t. the *raw* student logits z_S (used by the fused loss):
   dJSD/dz_S = (1 / tau) * S * (r - sum_v S r), r = (1 - beta)(s - log M) for 0 < beta < 1,
   r = s - t for beta = 1; and (1 / tau) * (S - T) for beta = 0. The loss gradient is this
   divided by the reduction's D (see ``_rows``). The teacher gets no gradient.
6. Reduction: sum over valid positions of w_n * JSD_n / D (``weights``, default 1; ``num_tokens``
   or the valid count; ``_rows``).

Deliberate deviations from TRL: the normalisation is explicit (``num_tokens``) rather than always
the micro-batch mean; compute is fp32 for half/bf16 inputs and fp64 for fp64 inputs (TRL computes
in the input dtype).

Shape letters: R valid rows, V vocabulary; ``...`` the caller's leading shape (e.g. B, T).
"""
from __future__ import annotations

import math

import torch

from ._checks import (
    check_beta,
    check_logit_pair,
    check_mask,
    check_num_tokens,
    check_temperature,
    check_weights,
    compute_dtype,
)
from ._rows import denominator, valid_rows, valid_weights


def scaled_log_softmax(logits: torch.Tensor, temperature: float, dtype: torch.dtype) -> torch.Tensor:
    """log_softmax(logits / tau) over the last dim, computed in ``dtype``."""
    z = logits.to(dtype)
    if temperature != 1.0:
        z = z / temperature
    return torch.log_softmax(z, dim=-1)


def jsd_per_token(s: torch.Tensor, t: torch.Tensor, beta: float) -> torch.Tensor:
    """Per-token generalized JSD (equations 1-3) from log-probs s, t (R, V) -> (R,)."""
    if beta == 0.0:
        return (t.exp() * (t - s)).sum(-1)
    if beta == 1.0:
        return (s.exp() * (s - t)).sum(-1)
    log_m = torch.logaddexp(t + math.log(beta), s + math.log1p(-beta))  # (R, V)
    return beta * (t.exp() * (t - log_m)).sum(-1) + (1.0 - beta) * (s.exp() * (s - log_m)).sum(-1)


def generalized_jsd(
    student_logits: torch.Tensor,
    teacher_logits: torch.Tensor,
    mask: torch.Tensor | None = None,
    *,
    beta: float = 0.5,
    temperature: float = 1.0,
    num_tokens=None,
    weights: torch.Tensor | None = None,
) -> torch.Tensor:
    """GKD loss on plain logits; differentiable w.r.t. ``student_logits`` only.

    Args:
        student_logits: (..., V) float, any float dtype.
        teacher_logits: (..., V), same shape; detached (no gradient).
        mask: (...) bool, True at valid (completion) positions; None means all valid.
        beta: in [0, 1]; 0 -> KL(T||S), 1 -> KL(S||T), else the generalized JSD.
        temperature: tau > 0 dividing both logits.
        num_tokens: the reduction's D (global valid-token count); None -> valid count here.
        weights: (...) float per-position weights w_n (``sequence_weights`` for the per-sequence
            average); None -> 1.
    Returns:
        0-dim fp32 (fp64 for fp64 input) tensor: sum over valid positions of w_n * JSD_beta / D.
    """
    check_logit_pair(student_logits, teacher_logits)
    check_mask(mask, student_logits.shape[:-1])
    beta = check_beta(beta)
    temperature = check_temperature(temperature)
    check_num_tokens(num_tokens)
    check_weights(weights, student_logits.shape[:-1])
    dtype = compute_dtype(student_logits.dtype, teacher_logits.dtype)
    zs = valid_rows(student_logits, mask)  # (R, V)
    zt = valid_rows(teacher_logits.detach(), mask)  # (R, V)
    s = scaled_log_softmax(zs, temperature, dtype)
    t = scaled_log_softmax(zt, temperature, dtype)
    per_token = jsd_per_token(s, t, beta)  # (R,)
    w = valid_weights(weights, mask)
    if w is not None:
        per_token = per_token * w.to(dtype)
    return per_token.sum() / denominator(zs.shape[0], num_tokens)


def jsd_chunk_kernel(
    student_logits: torch.Tensor,
    teacher_logits: torch.Tensor,
    targets: torch.Tensor | None,
    *,
    beta: float,
    temperature: float,
    need_grad: bool,
    need_metrics: bool,
):
    """One chunk of the fused JSD: per-row loss, closed-form gradient (equation 5), metrics.

    Args:
        student_logits, teacher_logits: (R, V) in the compute dtype; this function holds the only
            references, so it reuses their memory.
        targets: (R,) int64 sampled tokens, only for the ``kl_estimate`` metric, or None.
    Returns:
        (loss_rows (R,), grad (R, V) = dJSD/dz_S per row or None, metric sums dict of (R,)).
    """
    s = scaled_log_softmax(student_logits, temperature, student_logits.dtype)  # (R, V)
    del student_logits
    t = scaled_log_softmax(teacher_logits, temperature, teacher_logits.dtype)  # (R, V)
    del teacher_logits
    S = s.exp()
    metrics = {}
    if need_metrics:
        metrics["student_entropy"] = -(S * s).sum(-1)
        if targets is not None:
            idx = targets[:, None]
            metrics["kl_estimate"] = (s.gather(1, idx) - t.gather(1, idx)).squeeze(1)
    grad = None
    if beta == 0.0:
        T = t.exp()
        loss = (T * (t - s)).sum(-1)
        if need_grad:
            grad = S.sub_(T).div_(temperature)
        return loss, grad, metrics
    if beta == 1.0:
        d_s, scale = s.sub_(t), 1.0 / temperature  # r = s - t
        del t
    else:
        log_m = torch.logaddexp(t + math.log(beta), s + math.log1p(-beta))  # (R, V)
        kl_t = (t.exp() * (t - log_m)).sum(-1)  # (R,) KL(T || M)
        del t
        d_s, scale = s.sub_(log_m), (1.0 - beta) / temperature  # r = (1 - beta)(s - log M)
        del log_m
    sd = (S * d_s).sum(-1)  # (R,) = sum_v S (s - log M), i.e. KL(S||M) (or KL(S||T) at beta = 1)
    loss = sd if beta == 1.0 else beta * kl_t + (1.0 - beta) * sd
    if need_grad:
        grad = d_s.sub_(sd[:, None]).mul_(S).mul_(scale)  # (R, V)
    return loss, grad, metrics
