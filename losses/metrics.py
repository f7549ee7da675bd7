"""Per-token diagnostics, computed without gradient (docs/method.md, "Sampled-token advantage (the RL
baseline)": the KL estimate it logs).

1. kl_estimate = mean over valid n of (log p_S(y_n) - log p_T(y_n)): the single-sample estimate of
   KL(p_S || p_T) at the student's own samples (unbiased when y ~ p_S at the same temperature).
2. entropy = mean over valid n of -sum_v S log S of the (tempered) distribution.
3. token_metrics bundles both from plain logits. The fused losses compute the same quantities on
   the fly (``return_metrics=True``), so no full logits are needed.

Means are over the valid positions of this call (not ``num_tokens``): they are diagnostics, not
losses. With no valid position every metric is 0.

Shape letters: R valid rows, V vocabulary; ``...`` the caller's leading shape.
"""
from __future__ import annotations

import torch

from ._checks import (
    check_logit_pair,
    check_mask,
    check_temperature,
    check_tensor,
    check_token_ids,
    check_token_range,
    compute_dtype,
)
from ._rows import valid_ids, valid_rows
from .jsd import scaled_log_softmax


def _masked_mean(values: torch.Tensor, mask: torch.Tensor | None) -> torch.Tensor:
    rows = values.reshape(-1) if mask is None else values[mask]  # (R,)
    return rows.sum() / max(rows.numel(), 1)


@torch.no_grad()
def kl_estimate(
    student_logprobs: torch.Tensor, teacher_logprobs: torch.Tensor, mask: torch.Tensor | None = None
) -> torch.Tensor:
    """mean over valid of (student_logprobs - teacher_logprobs); both (...) at the sampled tokens."""
    check_tensor(student_logprobs, "student_logprobs", floating=True)
    check_tensor(teacher_logprobs, "teacher_logprobs", floating=True)
    if teacher_logprobs.shape != student_logprobs.shape:
        raise ValueError(
            f"teacher_logprobs: shape {tuple(teacher_logprobs.shape)} differs from student_logprobs "
            f"{tuple(student_logprobs.shape)}"
        )
    check_mask(mask, student_logprobs.shape)
    dtype = compute_dtype(student_logprobs.dtype, teacher_logprobs.dtype)
    return _masked_mean(student_logprobs.to(dtype) - teacher_logprobs.to(dtype), mask)


@torch.no_grad()
def entropy(logits: torch.Tensor, mask: torch.Tensor | None = None, *, temperature: float = 1.0) -> torch.Tensor:
    """mean over valid positions of the entropy of softmax(logits / tau); logits (..., V)."""
    check_tensor(logits, "logits", floating=True, min_dim=1)
    check_mask(mask, logits.shape[:-1])
    temperature = check_temperature(temperature)
    s = scaled_log_softmax(valid_rows(logits, mask), temperature, compute_dtype(logits.dtype))  # (R, V)
    return (-(s.exp() * s).sum(-1)).sum() / max(s.shape[0], 1)


@torch.no_grad()
def token_metrics(
    student_logits: torch.Tensor,
    teacher_logits: torch.Tensor,
    tokens: torch.Tensor,
    mask: torch.Tensor | None = None,
    *,
    temperature: float = 1.0,
) -> dict[str, torch.Tensor]:
    """{"kl_estimate", "student_entropy"} (0-dim tensors) from plain logits (..., V) and tokens (...)."""
    check_logit_pair(student_logits, teacher_logits)
    check_mask(mask, student_logits.shape[:-1])
    check_token_ids(tokens, student_logits.shape[:-1], "tokens")
    temperature = check_temperature(temperature)
    dtype = compute_dtype(student_logits.dtype, teacher_logits.dtype)
    y = valid_ids(tokens, mask)[:, None]  # (R, 1)
    check_token_range(y, student_logits.shape[-1], "tokens")
    s = scaled_log_softmax(valid_rows(student_logits, mask), temperature, dtype)  # (R, V)
    t_y = scaled_log_softmax(valid_rows(teacher_logits, mask), temperature, dtype).gather(1, y)  # (R, 1)
    count = max(y.shape[0], 1)
    return {
        "kl_estimate": (s.gather(1, y) - t_y).sum() / count,
        "student_entropy": (-(s.exp() * s).sum(-1)).sum() / count,
    }


@torch.no_grad()
def token_logprobs(hidden: torch.Tensor, weight: torch.Tensor, tokens: torch.Tensor, temperature: float = 1.0,
                   chunk: int = 1024) -> torch.Tensor:
    """log_softmax(hidden @ weight.T / temperature)[tokens] in fp32, chunked over rows (no full logits).
    hidden (R, H), weight (V, H), tokens (R,) -> (R,). The trainer compares these with the sampler's
    log-probs of the same tokens (the log-prob gap metric)."""
    out = []
    for i in range(0, hidden.shape[0], chunk):
        z = (hidden[i:i + chunk] @ weight.T).float() / temperature  # (C, V)
        out.append(z.gather(-1, tokens[i:i + chunk, None]).squeeze(-1) - torch.logsumexp(z, -1))
    return torch.cat(out) if out else hidden.new_zeros(0, dtype=torch.float32)
