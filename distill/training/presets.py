"""Run presets (functions returning a ``RunConfig``) and model presets (``Qwen3Config`` shapes).

Run presets:
  * ``tiny(method)``: CPU-sized runs that take seconds (tiny-teacher / tiny-student models,
    short sampling); the unit tests and the golden losses use it.
  * ``paper_teacher_sft(model_path)``, ``paper_gkd(student_path, teacher_path)``,
    ``paper_rl(student_path, teacher_path)``: the paper's three settings (docs/method.md,
    "The paper's settings"): effective batch 8 with per-device micro-batches 4 / 2 / 1, lr 1e-4 /
    5e-5 / 5e-5, 5 epochs, a checkpoint per epoch, sampling temperature 0.9 (GKD) / 0.7 (RL), 512
    new tokens, the ``qwen3_nothink`` chat template. Normalisation: the teacher's SFT ``global``
    (LLaMA-Factory trains through the HF Trainer, whose loss is the token mean over the
    accumulation window); GKD and RL ``sequence``, the paper's equations (1 / |y| inside, then the
    mean over the batch). The students adopt the teacher's saved template, as the paper copies it
    into the student directories (``model.adopt_teacher_template``).
  * ``mini`` / ``smoke`` sized variants are ``dataclasses.replace`` of these (distill.experiment.pipeline).

Model presets (``model_preset(name, vocab_size)``): ``tiny-teacher`` and ``tiny-student`` (about
5:1 in parameters at the tiny tokenizer's vocabulary), ``qwen3-8b`` and ``qwen3-1.7b`` (the real
shapes, for meta-device dry runs; vocab 151,936 unless a vocab_size is given).
"""
from __future__ import annotations

import dataclasses

from distill.qwen3.config import Qwen3Config
from distill.training import methods
from distill.training.config import (
    CheckpointConfig,
    DataConfig,
    GKDConfig,
    LogConfig,
    ModelConfig,
    RLConfig,
    RunConfig,
    SamplingConfig,
    TrainConfig,
)

__all__ = ["tiny", "paper_teacher_sft", "paper_gkd", "paper_rl", "build_preset", "RUN_PRESETS",
           "MODEL_PRESETS", "model_preset"]


# ---- model presets ----------------------------------------------------------------------------
_MODEL_SHAPES = {
    # hidden, layers, q heads, kv heads, head_dim, mlp, tied
    "tiny-teacher": dict(hidden_size=128, num_hidden_layers=4, num_attention_heads=4, num_key_value_heads=2,
                         head_dim=32, intermediate_size=384, tie_word_embeddings=True),
    "tiny-student": dict(hidden_size=64, num_hidden_layers=3, num_attention_heads=2, num_key_value_heads=1,
                         head_dim=32, intermediate_size=192, tie_word_embeddings=True),
    "qwen3-8b": dict(hidden_size=4096, num_hidden_layers=36, num_attention_heads=32, num_key_value_heads=8,
                     head_dim=128, intermediate_size=12288, tie_word_embeddings=False),
    "qwen3-1.7b": dict(hidden_size=2048, num_hidden_layers=28, num_attention_heads=16, num_key_value_heads=8,
                       head_dim=128, intermediate_size=6144, tie_word_embeddings=True),
}
MODEL_PRESETS = tuple(_MODEL_SHAPES)


def model_preset(name: str, vocab_size: int | None = None):
    """``distill.qwen3.model.Qwen3Config`` for a model preset; ``vocab_size`` defaults to Qwen3's 151,936."""
    if name not in _MODEL_SHAPES:
        raise ValueError(f"unknown model preset {name!r} (known: {list(MODEL_PRESETS)})")
    shape = dict(_MODEL_SHAPES[name])
    return Qwen3Config(vocab_size=vocab_size or 151936, rope_theta=1_000_000.0, rms_norm_eps=1e-6,
                       max_position_embeddings=40960 if name.startswith("qwen3") else 4096,
                       max_window_layers=shape["num_hidden_layers"], **shape)


# ---- run presets ------------------------------------------------------------------------------
def tiny(method: str = "sft", student: str = "tiny-student", teacher: str | None = None) -> RunConfig:
    """CPU preset: seconds per run, at the method's ``tiny_lr`` (SFT 3e-3, as a tiny model needs it;
    GKD / RL 1e-3) and ``sampling_temperature`` (distill.training.methods)."""
    m = methods.method(method)
    return RunConfig(
        method=method, seed=42,
        model=ModelConfig(student=student, teacher=teacher, precision="fp32"),
        data=DataConfig(max_prompt_tokens=2048, max_answer_tokens=256, tokenizer_vocab_size=1024),
        train=TrainConfig(lr=m.tiny_lr, epochs=1, batch_size=4, micro_batch_size=2, warmup_steps=0, chunk_size=256),
        gkd=GKDConfig(), rl=RLConfig(),
        sampling=SamplingConfig(temperature=m.sampling_temperature, max_new_tokens=160, rollout_threads=1),
        checkpoint=CheckpointConfig(), log=LogConfig(),
    )


def paper_teacher_sft(model_path: str) -> RunConfig:
    """Teacher SFT: Qwen3-8B, lr 1e-4, micro-batch 4 x accumulation 2, 5 epochs."""
    return RunConfig(
        method="sft", seed=42, model=ModelConfig(student=model_path),
        data=DataConfig(max_prompt_tokens=2048, max_answer_tokens=512, chat_template="qwen3_nothink"),
        train=TrainConfig(lr=1e-4, epochs=5, batch_size=8, micro_batch_size=4, loss_norm="global"),
    )


def paper_gkd(student_path: str, teacher_path: str) -> RunConfig:
    """GKD student: Qwen3-1.7B, lr 5e-5, 2 x 4, JSD beta 0.5, lambda 0.5 (coin), T=0.9, 512 new tokens,
    per-sequence average."""
    return RunConfig(
        method="gkd", seed=42,
        model=ModelConfig(student=student_path, teacher=teacher_path, adopt_teacher_template=True),
        data=DataConfig(max_prompt_tokens=2048, max_answer_tokens=512, chat_template="qwen3_nothink"),
        train=TrainConfig(lr=5e-5, epochs=5, batch_size=8, micro_batch_size=2, loss_norm="sequence"),
        gkd=GKDConfig(beta=0.5, lmbda=0.5, mixing="coin", temperature=1.0),
        sampling=SamplingConfig(temperature=0.9, top_k=0, top_p=1.0, max_new_tokens=512),
    )


def paper_rl(student_path: str, teacher_path: str) -> RunConfig:
    """RL student: Qwen3-1.7B, lr 5e-5, 1 x 8, sampled-token advantage, T=0.7, 512 new tokens,
    per-sequence average."""
    return RunConfig(
        method="rl", seed=42,
        model=ModelConfig(student=student_path, teacher=teacher_path, adopt_teacher_template=True),
        data=DataConfig(max_prompt_tokens=2048, max_answer_tokens=512, chat_template="qwen3_nothink"),
        train=TrainConfig(lr=5e-5, epochs=5, batch_size=8, micro_batch_size=1, loss_norm="sequence"),
        sampling=SamplingConfig(temperature=0.7, top_k=0, top_p=1.0, max_new_tokens=512),
    )


_PAPER_SETTINGS = {
    "paper_teacher_sft": lambda student, teacher: paper_teacher_sft(student),
    "paper_gkd": paper_gkd,
    "paper_rl": paper_rl,
}


def _paper(method: str, student: str, teacher: str) -> RunConfig:
    """The paper's setting of ``method`` (its ``Method.paper`` run preset)."""
    name = methods.method(method).paper
    if name is None:
        raise ValueError(f"method {method!r} has no paper setting (those of {methods.names(lambda m: m.paper)})")
    return _PAPER_SETTINGS[name](student, teacher)


def _only(preset: str):
    """``--config preset``: the paper's setting of the one method whose ``Method.paper`` it is."""
    def build(method: str, student: str, teacher: str) -> RunConfig:
        owner = next((m for m in methods.METHODS.values() if m.paper == preset), None)
        if owner is None or method != owner.name:
            raise ValueError(f"--config {preset} is for method {owner.name if owner else None!r}, not {method!r}")
        return _PAPER_SETTINGS[preset](student, teacher)
    return build


# The registry of run presets: name -> (method, student, teacher) -> RunConfig.
RUN_PRESETS = {"tiny": lambda method, student, teacher: tiny(method), "paper": _paper,
               **{name: _only(name) for name in _PAPER_SETTINGS}}


def build_preset(name: str, method: str, student: str | None = None, teacher: str | None = None) -> RunConfig:
    """The CLI's ``--config NAME`` for ``--method`` (``RUN_PRESETS``); ``student`` / ``teacher`` fill
    the model fields."""
    if name not in RUN_PRESETS:
        raise ValueError(f"unknown config preset {name!r} (known: {list(RUN_PRESETS)})")
    if method not in methods.METHODS:
        raise ValueError(f"unknown method {method!r} (expected one of {methods.names()})")
    cfg = RUN_PRESETS[name](method, student or "", teacher or "")
    model = cfg.model
    if student is not None:
        model = dataclasses.replace(model, student=student)
    if teacher is not None:
        model = dataclasses.replace(model, teacher=teacher)
    return dataclasses.replace(cfg, model=model)
