"""The table of training methods: one ``Method`` entry per objective, read by the config, the
presets, the trainer, the batcher, the dry run and ``train.py``, so that adding an objective is one
loss function in ``losses`` plus one entry here; no other code names a method.

An entry's fields (documented under each) say whether the run loads a teacher, which rows the
student samples, which loss it trains (on the micro-batch's hidden states and LM-head weights, row i
predicting token i+1; it returns the loss and the step's ``METRICS``: ``entropy`` of the student on
the supervised tokens, ``kl_estimate`` = mean log p_S - log p_T there, 0 without a teacher), what the
dry run plans for it, and the presets' defaults. The losses and their reductions are in
docs/method.md ("Generalized JSD (the GKD loss)", "Sampled-token advantage (the RL baseline)",
"Normalisation"); the table's place in the loop in docs/training.md ("The methods").
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Literal

import torch

import losses

__all__ = ["Method", "METHODS", "METRICS", "LossInputs", "method", "names"]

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
    """One objective: its name (``--method``) and every per-method choice of a run."""

    name: str
    """The value of ``--method`` / ``RunConfig.method``."""
    needs_teacher: bool
    """The run loads a teacher (``model.teacher``) and scores every micro-batch with it."""
    on_policy: Literal["never", "mixed", "always"]
    """Which rows of a global batch the student samples: never (every row keeps its dataset answer),
    mixed (the ``gkd.lmbda`` share, by ``gkd.mixing``; distill.training.batcher) or always."""
    loss: Callable[[LossInputs, object], tuple[torch.Tensor, dict]]
    """(``LossInputs``, the run's config) -> (the loss, the ``METRICS``)."""
    doc: str
    """One line for ``train.py --help``."""
    loss_buffers: int = 9
    """(C, V) fp32 buffers live at the peak of the loss's chunk kernel, with metrics (the dry run's
    ``fused_loss`` line; measured by tests/test_memory_plan.py)."""
    teacher_answers: bool = False
    """With ``gkd.seq_kd``, the off-policy rows take answers the teacher samples."""
    prompt_loss: bool = False
    """``train.completion_only_loss=false`` may also train on the prompt's tokens (dataset rows only)."""
    tiny_lr: float = 1e-3
    """The tiny preset's learning rate."""
    sampling_temperature: float = 0.9
    """The presets' sampling temperature."""
    paper: str | None = None
    """The run preset of the paper's setting of this method (distill.training.presets.RUN_PRESETS)."""

    @property
    def samples(self) -> bool:
        """Whether the student samples any row (the run keeps an inference copy and a KV cache)."""
        return self.on_policy != "never"

    def teacher_samples(self, cfg) -> bool:
        """Whether the teacher samples the off-policy rows of a run with config ``cfg``."""
        return self.teacher_answers and cfg.gkd.seq_kd


METHODS: dict[str, Method] = {m.name: m for m in (
    Method("sft", needs_teacher=False, on_policy="never", loss=_sft_loss, loss_buffers=3, prompt_loss=True,
           tiny_lr=3e-3, paper="paper_teacher_sft",
           doc="cross-entropy on the dataset answers (the teacher's fine-tuning, or an SFT student)"),
    Method("gkd", needs_teacher=True, on_policy="mixed", loss=_gkd_loss, loss_buffers=9, teacher_answers=True,
           paper="paper_gkd",
           doc="generalized JSD against the teacher's distributions, on sampled and dataset rows"),
    Method("rl", needs_teacher=True, on_policy="always", loss=_rl_loss, loss_buffers=5, sampling_temperature=0.7,
           paper="paper_rl",
           doc="sampled-token advantage log p_T - log p_S of the student's own samples (dense-feedback RL)"),
)}


def method(name: str) -> Method:
    """The table entry of ``name``; a ValueError naming the known methods otherwise."""
    if name not in METHODS:
        raise ValueError(f"unknown method {name!r} (known: {list(METHODS)})")
    return METHODS[name]


def names(where=lambda m: True) -> list[str]:
    """The names of the table's methods, in order, for which ``where(method)`` holds."""
    return [m.name for m in METHODS.values() if where(m)]
