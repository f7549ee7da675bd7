"""Fused, chunked LM-head losses (docs/method.md, "Fused, chunked losses"): JSD, sampled-token advantage,
cross-entropy.

The losses take hidden states and LM-head weights instead of logits, so the full (N, V) logits
never exist. One ``torch.autograd.Function`` serves all three:

1. Forward: gather the valid rows first (masked rows never reach a matmul), then loop over chunks
   of C rows: logits z_S = h_S W_S^T (and z_T = h_T W_T^T for a teacher) in the input dtype,
   upcast to fp32 (fp64 stays fp64), then a per-loss *chunk kernel* returns the per-row loss and
   the closed-form gradient g = dloss_row/dz_S (jsd.py eq. 5, advantage.py eq. 4,
   cross_entropy.py eq. 3). Then dL/dh_S = g W_S and dL/dW_S += g^T h_S (accumulated in fp32);
   the chunk is freed. Only the two gradients are kept.
2. Reduction: loss = sum of w_r * row loss / D, gradients w_r * g / D (``_rows``: D = num_tokens
   or the valid count; w = the per-position ``weights``, gathered with the valid rows, 1 when None).
3. Backward only scales the saved gradients by the incoming gradient. Teacher hidden states and
   weights get no gradient; teacher hidden size may differ from the student's.
4. Gradients are returned in the input dtypes. With ``return_metrics=True`` the kernels also
   produce per-token diagnostics (``metrics.py``) on the fly, as means over the valid rows.

Deviation: the gradient is computed in the forward even if ``backward`` is never called (when
grad mode is on and a student input requires grad); under ``torch.no_grad`` only the loss is
computed. Backward briefly holds the saved gradients and their scaled copies.

Chunk size: ``chunk_size=None`` picks C = max(1, DEFAULT_CHUNK_ELEMENTS // V) on the CPU, i.e.
about 4 M fp32 logits (16 MB) per (C, V) buffer: 128 rows at V = 32,768, 27 rows at V = 151,936
(the fastest setting measured on a 2-core CPU, bench/losses.py). Up to ~8 such buffers live at
once inside a kernel. On a GPU the default is 8x larger (GPU_CHUNK_ELEMENTS: 220 rows at
V = 151,936, ~1 GB of chunk buffers), so the weight is re-read less often; memory grows
linearly with C, on top of the fp32 (V, H) weight-gradient accumulator.

Shape letters: N rows (B * T), R valid rows, C chunk rows, V vocabulary, H student hidden,
K teacher hidden; B, T batch and time when inputs are 3-D.
"""
from __future__ import annotations

import functools

import torch

from ._checks import (
    check_beta,
    check_chunk_size,
    check_linear_pair,
    check_mask,
    check_num_tokens,
    check_teacher_linear,
    check_temperature,
    check_token_ids,
    check_token_range,
    check_weights,
    compute_dtype,
)
from ._rows import denominator
from .advantage import advantage_chunk_kernel
from .cross_entropy import cross_entropy_chunk_kernel
from .jsd import jsd_chunk_kernel

DEFAULT_CHUNK_ELEMENTS = 2**22  # CPU: measured best at 64-256 rows for V = 32,768, H = 256
GPU_CHUNK_ELEMENTS = 2**25  # accelerators: larger matmuls; not yet measured on a GPU


def default_chunk_size(vocab_size: int, device: torch.device | str = "cpu") -> int:
    """Rows per chunk for ``chunk_size=None``: about DEFAULT_CHUNK_ELEMENTS logits per chunk on
    the CPU, GPU_CHUNK_ELEMENTS elsewhere."""
    elements = DEFAULT_CHUNK_ELEMENTS if torch.device(device).type == "cpu" else GPU_CHUNK_ELEMENTS
    return max(1, elements // vocab_size)


def _chunked_forward(kernel, hs, ws, ht, wt, targets, mask, weights, num_tokens, chunk_size, need_h, need_w,
                     metrics_out):
    """Equations 1-2. Returns (loss 0-dim, grad of hs or None, grad of ws or None)."""
    lead, H = hs.shape[:-1], hs.shape[-1]
    dtype = compute_dtype(hs.dtype, ws.dtype, *(() if ht is None else (ht.dtype, wt.dtype)))
    hs_v = hs.reshape(-1, H)  # (N, H)
    ht_v = None if ht is None else ht.reshape(-1, ht.shape[-1])  # (N, K)
    y_v = None if targets is None else targets.reshape(-1).long()  # (N,)
    w_v = None if weights is None else weights.reshape(-1).to(dtype)  # (N,)
    rows = None
    if mask is not None:
        rows = mask.reshape(-1).nonzero().squeeze(1)  # (R,)
        hs_v = hs_v.index_select(0, rows)  # (R, H)
        ht_v = None if ht_v is None else ht_v.index_select(0, rows)  # (R, K)
        y_v = None if y_v is None else y_v.index_select(0, rows)  # (R,)
        w_v = None if w_v is None else w_v.index_select(0, rows)  # (R,)
    if y_v is not None:
        check_token_range(y_v, ws.shape[0], "tokens" if ht is not None else "targets")
    R = hs_v.shape[0]
    C = chunk_size or default_chunk_size(ws.shape[0], ws.device)

    loss = torch.zeros((), dtype=dtype, device=hs.device)
    grad_hv = torch.empty_like(hs_v) if need_h else None  # (R, H)
    grad_w = torch.zeros(ws.shape, dtype=compute_dtype(ws.dtype), device=ws.device) if need_w else None  # (V, H)
    sums: dict[str, torch.Tensor] = {}
    for start in range(0, R, C):
        h_c = hs_v[start : start + C]  # (C, H)
        loss_rows, g, m = kernel(
            torch.mm(h_c, ws.t()).to(dtype),  # (C, V)
            None if ht_v is None else torch.mm(ht_v[start : start + C], wt.t()).to(dtype),  # (C, V)
            None if y_v is None else y_v[start : start + C],
            need_grad=need_h or need_w,
            need_metrics=metrics_out is not None,
        )
        if w_v is not None:
            w_c = w_v[start : start + C]  # (C,)
            loss_rows = loss_rows * w_c
            if g is not None:
                g.mul_(w_c[:, None].to(g.dtype))
        loss += loss_rows.sum()
        for key, value in m.items():
            sums[key] = sums[key] + value.sum() if key in sums else value.sum()
        if need_h:
            grad_hv[start : start + C] = torch.mm(g.to(ws.dtype), ws)  # (C, H)
        if need_w:
            grad_w.addmm_(g.t(), h_c.to(grad_w.dtype))  # (V, H) in fp32
        del g

    D = denominator(R, num_tokens)
    loss = loss / D
    grad_h = None
    if need_h:
        grad_hv.div_(D)
        if rows is None:
            grad_h = grad_hv.view(*lead, H)  # (..., H)
        else:
            grad_h = hs.new_zeros(hs.shape[:-1].numel(), H).index_copy_(0, rows, grad_hv).view(*lead, H)
    if need_w:
        grad_w = grad_w.div_(D).to(ws.dtype)
    if metrics_out is not None:
        for key, value in sums.items():
            metrics_out[key] = (value / max(R, 1)).detach()
    return loss, grad_h, grad_w


class _FusedLinearLoss(torch.autograd.Function):
    """Forward computes loss and student gradients chunk by chunk; backward scales them."""

    @staticmethod
    def forward(ctx, student_hidden, student_weight, teacher_hidden, teacher_weight, plan):
        loss, grad_h, grad_w = _chunked_forward(
            plan["kernel"], student_hidden, student_weight, teacher_hidden, teacher_weight, plan["targets"],
            plan["mask"], plan["weights"], plan["num_tokens"], plan["chunk_size"], plan["need_h"], plan["need_w"],
            plan["metrics"],
        )
        ctx.save_for_backward(grad_h, grad_w)
        return loss

    @staticmethod
    def backward(ctx, grad_loss):
        # Out of place, so retain_graph / repeated backward (gradcheck) stay correct; the fresh
        # product is adopted as .grad without a further copy.
        return tuple(None if g is None else g * grad_loss.to(g.dtype) for g in ctx.saved_tensors) + (None,) * 3


def _run(kernel, hs, ws, ht, wt, targets, mask, weights, num_tokens, chunk_size, return_metrics):
    grad_on = torch.is_grad_enabled()
    plan = {
        "kernel": kernel, "targets": targets, "mask": mask, "weights": weights, "num_tokens": num_tokens,
        "chunk_size": chunk_size,
        "need_h": grad_on and hs.requires_grad, "need_w": grad_on and ws.requires_grad,
        "metrics": {} if return_metrics else None,
    }
    loss = _FusedLinearLoss.apply(hs, ws, ht, wt, plan)
    return (loss, plan["metrics"]) if return_metrics else loss


def _check_common(hidden, mask, weights, num_tokens, chunk_size):
    check_mask(mask, hidden.shape[:-1])
    check_weights(weights, hidden.shape[:-1])
    check_num_tokens(num_tokens)
    check_chunk_size(chunk_size)


def fused_linear_jsd(
    student_hidden, student_weight, teacher_hidden, teacher_weight, mask=None, *,
    beta: float = 0.5, temperature: float = 1.0, num_tokens=None, chunk_size: int | None = None,
    tokens=None, weights=None, return_metrics: bool = False,
):
    """generalized_jsd(student_hidden @ student_weight.T, teacher_hidden @ teacher_weight.T, ...), chunked.

    Args:
        student_hidden: (N, H) or (B, T, H) float; student_weight: (V, H).
        teacher_hidden: (N, K) or (B, T, K); teacher_weight: (V, K). No gradient.
        mask: leading-shape bool valid positions, None = all. beta, temperature, num_tokens: as in
            ``generalized_jsd``. chunk_size: rows per chunk, None = ``default_chunk_size(V)``.
        tokens: optional sampled ids (leading shape), only for the ``kl_estimate`` metric.
        weights: optional float per-position loss weights (leading shape; ``losses.sequence_weights``
            for the per-sequence average); the metrics stay plain means over the valid rows.
        return_metrics: also return {"student_entropy", "kl_estimate" (if tokens)} 0-dim tensors.
    Returns:
        0-dim loss (fp32; fp64 for fp64 inputs), or (loss, metrics) with ``return_metrics``.
    """
    check_teacher_linear(student_hidden, student_weight, teacher_hidden, teacher_weight)
    _check_common(student_hidden, mask, weights, num_tokens, chunk_size)
    if tokens is not None:
        check_token_ids(tokens, student_hidden.shape[:-1], "tokens")
    kernel = functools.partial(jsd_chunk_kernel, beta=check_beta(beta), temperature=check_temperature(temperature))
    return _run(kernel, student_hidden, student_weight, teacher_hidden, teacher_weight, tokens, mask, weights,
                num_tokens, chunk_size, return_metrics)


def fused_linear_advantage(
    student_hidden, student_weight, teacher_hidden, teacher_weight, tokens, mask=None, *,
    temperature: float = 1.0, num_tokens=None, chunk_size: int | None = None, weights=None,
    return_metrics: bool = False,
):
    """sampled_token_advantage on hidden @ weight.T, chunked (shapes and ``weights`` as in ``fused_linear_jsd``).

    ``tokens`` (leading shape) integer sampled ids; row i predicts tokens[i]. With
    ``return_metrics`` returns (loss, {"kl_estimate", "student_entropy"}).
    """
    check_teacher_linear(student_hidden, student_weight, teacher_hidden, teacher_weight)
    _check_common(student_hidden, mask, weights, num_tokens, chunk_size)
    check_token_ids(tokens, student_hidden.shape[:-1], "tokens")
    kernel = functools.partial(advantage_chunk_kernel, temperature=check_temperature(temperature))
    return _run(kernel, student_hidden, student_weight, teacher_hidden, teacher_weight, tokens, mask, weights,
                num_tokens, chunk_size, return_metrics)


def fused_linear_cross_entropy(
    hidden, weight, targets, mask=None, *, num_tokens=None, chunk_size: int | None = None, weights=None,
    return_metrics: bool = False,
):
    """SFT loss: sum over valid rows of -log softmax(hidden @ weight.T)[target] / D, chunked.

    Args:
        hidden: (N, H) or (B, T, H); weight: (V, H); targets: leading-shape integer ids (masked
            positions may hold anything, e.g. -100); mask, num_tokens, chunk_size, weights as above.
        return_metrics: also return {"entropy", "accuracy"} (means over valid rows).
    """
    check_linear_pair(hidden, weight, "hidden", "weight")
    _check_common(hidden, mask, weights, num_tokens, chunk_size)
    check_token_ids(targets, hidden.shape[:-1], "targets")
    return _run(cross_entropy_chunk_kernel, hidden, weight, None, None, targets, mask, weights,
                num_tokens, chunk_size, return_metrics)
