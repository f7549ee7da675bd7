"""Argument validation shared by every loss in ``losses``.

Every check raises ``ValueError`` (``TypeError`` for a non-tensor) whose message starts with the
name of the offending argument, so a caller sees at once which input is wrong. The checks are
cheap: shapes, dtypes and Python scalars, plus one range check of the valid token ids (a single
device sync), because an out-of-range id would otherwise fail deep inside ``gather`` (or as a
CUDA device-side assert).

Shape letters: N valid-or-all rows, V vocabulary, H hidden size; ``...`` any leading shape.
"""
from __future__ import annotations

import math

import torch


def check_tensor(x, name: str, *, floating: bool = False, min_dim: int = 0) -> None:
    if not isinstance(x, torch.Tensor):
        raise TypeError(f"{name}: expected a torch.Tensor, got {type(x).__name__}")
    if floating and not x.is_floating_point():
        raise ValueError(f"{name}: expected a floating-point tensor, got dtype {x.dtype}")
    if x.dim() < min_dim:
        raise ValueError(f"{name}: expected at least {min_dim} dimension(s), got shape {tuple(x.shape)}")


def check_beta(beta) -> float:
    if isinstance(beta, bool) or not isinstance(beta, (int, float)) or not 0.0 <= float(beta) <= 1.0:
        raise ValueError(f"beta: must be a number in [0, 1], got {beta!r}")
    return float(beta)


def check_temperature(temperature) -> float:
    ok = isinstance(temperature, (int, float)) and not isinstance(temperature, bool)
    if not ok or not math.isfinite(temperature) or temperature <= 0:
        raise ValueError(f"temperature: must be a finite number > 0, got {temperature!r}")
    return float(temperature)


def check_chunk_size(chunk_size) -> None:
    if chunk_size is None:
        return
    if isinstance(chunk_size, bool) or not isinstance(chunk_size, int) or chunk_size < 1:
        raise ValueError(f"chunk_size: must be an int >= 1 (or None for the default), got {chunk_size!r}")


def check_num_tokens(num_tokens) -> None:
    """``num_tokens``: None, a positive Python number, or a tensor (not inspected: no device sync)."""
    if num_tokens is None or isinstance(num_tokens, torch.Tensor):
        if isinstance(num_tokens, torch.Tensor) and num_tokens.numel() != 1:
            raise ValueError(f"num_tokens: a tensor count must have one element, got shape {tuple(num_tokens.shape)}")
        return
    if isinstance(num_tokens, bool) or not isinstance(num_tokens, (int, float)) or not num_tokens > 0:
        raise ValueError(f"num_tokens: must be a positive number (the global valid-token count), got {num_tokens!r}")


def check_mask(mask, lead_shape: torch.Size, name: str = "mask") -> None:
    if mask is None:
        return
    check_tensor(mask, name)
    if mask.dtype != torch.bool:
        raise ValueError(f"{name}: expected a bool tensor, got dtype {mask.dtype}")
    if mask.shape != lead_shape:
        raise ValueError(f"{name}: expected shape {tuple(lead_shape)} (the logits' leading shape), "
                         f"got {tuple(mask.shape)}")


def check_weights(weights, lead_shape: torch.Size, name: str = "weights") -> None:
    """``weights``: None or a floating tensor of the leading shape (per-position loss weights)."""
    if weights is None:
        return
    check_tensor(weights, name, floating=True)
    if weights.shape != lead_shape:
        raise ValueError(f"{name}: expected shape {tuple(lead_shape)} (the leading shape), got {tuple(weights.shape)}")


def check_logit_pair(student_logits, teacher_logits) -> None:
    check_tensor(student_logits, "student_logits", floating=True, min_dim=1)
    check_tensor(teacher_logits, "teacher_logits", floating=True, min_dim=1)
    if teacher_logits.shape[-1] != student_logits.shape[-1]:
        raise ValueError(
            f"teacher_logits: vocabulary size {teacher_logits.shape[-1]} differs from the student's "
            f"{student_logits.shape[-1]}"
        )
    if teacher_logits.shape != student_logits.shape:
        raise ValueError(
            f"teacher_logits: shape {tuple(teacher_logits.shape)} differs from student_logits "
            f"{tuple(student_logits.shape)}"
        )


def check_token_ids(tokens, lead_shape: torch.Size, name: str) -> None:
    check_tensor(tokens, name)
    if tokens.dtype not in (torch.int64, torch.int32, torch.int16, torch.uint8, torch.int8):
        raise ValueError(f"{name}: expected an integer tensor, got dtype {tokens.dtype}")
    if tokens.shape != lead_shape:
        raise ValueError(f"{name}: expected shape {tuple(lead_shape)}, got {tuple(tokens.shape)}")


def check_token_range(valid_tokens: torch.Tensor, vocab_size: int, name: str) -> None:
    """Range check of the tokens at valid positions only (masked ones may hold e.g. -100)."""
    if valid_tokens.numel() == 0:
        return
    lo, hi = torch.aminmax(valid_tokens)
    if int(lo) < 0 or int(hi) >= vocab_size:
        raise ValueError(f"{name}: ids at valid positions must lie in [0, {vocab_size}), got [{int(lo)}, {int(hi)}]")


def check_linear_pair(hidden, weight, hidden_name: str, weight_name: str) -> None:
    check_tensor(hidden, hidden_name, floating=True)
    check_tensor(weight, weight_name, floating=True)
    if hidden.dim() not in (2, 3):
        raise ValueError(f"{hidden_name}: expected shape (N, H) or (B, T, H), got {tuple(hidden.shape)}")
    if weight.dim() != 2:
        raise ValueError(f"{weight_name}: expected an LM-head weight of shape (V, H), got {tuple(weight.shape)}")
    if weight.shape[1] != hidden.shape[-1]:
        raise ValueError(
            f"{weight_name}: hidden size {weight.shape[1]} does not match {hidden_name}'s {hidden.shape[-1]}"
        )
    if weight.dtype != hidden.dtype:
        raise ValueError(f"{weight_name}: dtype {weight.dtype} differs from {hidden_name}'s {hidden.dtype}")
    if weight.device != hidden.device:
        raise ValueError(f"{weight_name}: on {weight.device}, but {hidden_name} is on {hidden.device}")


def check_teacher_linear(student_hidden, student_weight, teacher_hidden, teacher_weight) -> None:
    check_linear_pair(student_hidden, student_weight, "student_hidden", "student_weight")
    check_linear_pair(teacher_hidden, teacher_weight, "teacher_hidden", "teacher_weight")
    if teacher_weight.shape[0] != student_weight.shape[0]:
        raise ValueError(
            f"teacher_weight: vocabulary size {teacher_weight.shape[0]} differs from the student's "
            f"{student_weight.shape[0]}"
        )
    if teacher_hidden.shape[:-1] != student_hidden.shape[:-1]:
        raise ValueError(
            f"teacher_hidden: leading shape {tuple(teacher_hidden.shape[:-1])} differs from student_hidden's "
            f"{tuple(student_hidden.shape[:-1])}"
        )


def compute_dtype(*dtypes: torch.dtype) -> torch.dtype:
    """fp32 for half/bf16/fp32 inputs; fp64 stays fp64 (so float64 gradchecks test the real code)."""
    out = torch.float32
    for d in dtypes:
        out = torch.promote_types(out, d)
    return out
