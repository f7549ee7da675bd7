"""The table of training methods: one entry per objective, read by the trainer, the batcher, the
config and the dry run, so that adding an objective is one loss function in ``losses`` plus one
entry here.

Each ``Method`` says:
  * ``needs_teacher``: whether the run loads a teacher (and scores every micro-batch with it);
  * ``on_policy``: which rows of a global batch the student samples itself: ``"never"`` (every row
    keeps its dataset answer), ``"mixed"`` (the ``gkd.lmbda`` share, by ``gkd.mixing``: TRL's coin or a
    fixed fraction; distill.training.batcher) or ``"always"``;
  * ``loss``: the fused loss on (hidden states, LM-head weights) of the step's micro-batch, with
    row i predicting token i+1; it returns the loss and the step's diagnostics under one set of
    names, ``METRICS``: ``entropy`` (the student's mean entropy on the supervised tokens) and
    ``kl_estimate`` (mean log p_S - log p_T of the supervised tokens; 0 without a teacher);
  * ``doc``: one line for ``--help`` and the docs.

The losses and their reductions are in docs/method.md ("Generalized JSD (the GKD loss)",
"Sampled-token advantage (the RL baseline)", "Normalisation").
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Literal

import torch

import losses

__all__ = ["Method", "METHODS", "METRICS", "LossInputs", "method"]

METRICS = ("entropy", "kl_estimate")


@dataclass(frozen=True)
class LossInputs:
    """One micro-batch's inputs of a method's loss. Shapes: B rows, T - 1 positions (row i predicts
    token i + 1), H / K student / teacher hidden, V vocabulary."""

    student_hidden: torch.Tensor  # (B, T-1, H)
    student_weight: torch.Tensor  # (V, H)
    teacher_hidden: torch.Tensor | None  # (B, T-1, K)
    teacher_weight: torch.Tensor | None  # (V, K)
    targets: torch.Tensor  # (B, T-1) the next tokens
    mask: torch.Tensor  # (B, T-1) bool, supervised positions
    weights: torch.Tensor | None  # (B, T-1) per-position weights (train.loss_norm=sequence) or None
    num_tokens: float | None  # the reduction's denominator (None: the micro-batch's valid count)
    chunk_size: int


def _common(x: LossInputs) -> dict:
    return dict(num_tokens=x.num_tokens, chunk_size=x.chunk_size, weights=x.weights, return_metrics=True)


def _sft_loss(x: LossInputs, cfg) -> tuple[torch.Tensor, dict]:
    loss, met = losses.fused_linear_cross_entropy(x.student_hidden, x.student_weight, x.targets, x.mask,
                                                  **_common(x))
    return loss, {"entropy": met["entropy"], "kl_estimate": 0.0}


def _gkd_loss(x: LossInputs, cfg) -> tuple[torch.Tensor, dict]:
    loss, met = losses.fused_linear_jsd(x.student_hidden, x.student_weight, x.teacher_hidden, x.teacher_weight,
                                        x.mask, beta=cfg.gkd.beta, temperature=cfg.gkd.temperature,
                                        tokens=x.targets, **_common(x))
    return loss, {"entropy": met["student_entropy"], "kl_estimate": met["kl_estimate"]}


def _rl_loss(x: LossInputs, cfg) -> tuple[torch.Tensor, dict]:
    temperature = cfg.rl.logprob_temperature or cfg.sampling.temperature  # the OPSD code: the sampling T
    loss, met = losses.fused_linear_advantage(x.student_hidden, x.student_weight, x.teacher_hidden,
                                              x.teacher_weight, x.targets, x.mask, temperature=temperature,
                                              **_common(x))
    return loss, {"entropy": met["student_entropy"], "kl_estimate": met["kl_estimate"]}


@dataclass(frozen=True)
class Method:
    name: str
    needs_teacher: bool
    on_policy: Literal["never", "mixed", "always"]
    loss: Callable[[LossInputs, object], tuple[torch.Tensor, dict]]
    doc: str


METHODS: dict[str, Method] = {m.name: m for m in (
    Method("sft", needs_teacher=False, on_policy="never", loss=_sft_loss,
           doc="cross-entropy on the dataset answers (the teacher's fine-tuning, or an SFT student)"),
    Method("gkd", needs_teacher=True, on_policy="mixed", loss=_gkd_loss,
           doc="generalized JSD against the teacher's distributions, on sampled and dataset rows"),
    Method("rl", needs_teacher=True, on_policy="always", loss=_rl_loss,
           doc="sampled-token advantage log p_T - log p_S of the student's own samples (dense-feedback RL)"),
)}


def method(name: str) -> Method:
    """The table entry of ``name``; a ValueError naming the known methods otherwise."""
    if name not in METHODS:
        raise ValueError(f"unknown method {name!r} (known: {list(METHODS)})")
    return METHODS[name]
