"""Run setup: resolve the tokenizer, the student and the teacher of a ``RunConfig``.

Rules:
  1. A teacher (of a method that ``needs_teacher``) must be an HF model directory (config.json +
     safetensors) carrying its tokenizer and chat template; its tokenizer is the run's, and so is
     its saved template, which must be of the kind ``data.chat_template`` names. A student
     directory's template must equal it, unless ``model.adopt_teacher_template`` (``distill.qwen3.chat``
     rule 2).
  1b. A run without a teacher renders with ``data.chat_template``, set on its tokenizer
      (``distill.qwen3.chat`` rule 1).
  2. The student is a model preset name (``distill.training.presets.MODEL_PRESETS``; vocabulary = the
     teacher's, or for SFT a BPE trained on the training data by ``distill.qwen3.tokenizer``) or a model
     directory with its own tokenizer, which must equal the teacher's.
  3. Teacher and student vocabulary sizes must match; the tokenizer must fit in the vocabulary.
  4. On ``--resume`` the student weights and tokenizer come from the checkpoint directory.
Errors are ValueError / FileNotFoundError naming the path or field.
"""
from __future__ import annotations

import os

import torch

from distill.qwen3.chat import check_student_template, set_chat_template, template_kind
from distill.qwen3.model import CausalLM
from distill.qwen3.tokenizer import check_same_tokenizer, load_tokenizer, model_vocab_size, train_tokenizer
from distill.training import methods
from distill.training.config import RunConfig
from distill.training.data import read_messages
from distill.training.presets import MODEL_PRESETS, model_preset

__all__ = ["is_model_dir", "is_model_preset", "resolve_tokenizer", "build_student", "load_teacher", "compute_dtype"]


def is_model_dir(path: str) -> bool:
    return os.path.isdir(path) and os.path.isfile(os.path.join(path, "config.json"))


def is_model_preset(name: str) -> bool:
    """A model preset name (a fresh model built from ``distill.training.presets``), not a directory."""
    return name in MODEL_PRESETS


def compute_dtype(cfg: RunConfig, device: torch.device) -> torch.dtype:
    """bf16 for mixed precision on CUDA (precision auto/bf16), else fp32."""
    if cfg.model.precision == "bf16" or (cfg.model.precision == "auto" and device.type == "cuda"):
        if device.type != "cuda":
            raise ValueError("model.precision='bf16' needs a CUDA device (CPU training runs in fp32)")
        return torch.bfloat16
    return torch.float32


def _check_teacher_path(path: str | None) -> str:
    if not path:
        raise ValueError(f"model.teacher is empty: {' and '.join(methods.names(lambda m: m.needs_teacher))} need "
                         "--teacher CKPT (an HF model directory)")
    if not is_model_dir(path):
        raise ValueError(f"teacher path {path!r} is not a model directory (no config.json); pass a checkpoint "
                         "such as RUN/epoch_<k> written by an SFT run")
    return path


def resolve_tokenizer(cfg: RunConfig, student_source: str, log=print):
    """The run's tokenizer (rules 1-2); ``student_source`` is the preset name or a directory."""
    student_is_dir = student_source not in MODEL_PRESETS
    if student_is_dir and not is_model_dir(student_source):
        raise ValueError(f"model {student_source!r} is neither a model preset {list(MODEL_PRESETS)} nor a model "
                         "directory with a config.json")
    if methods.method(cfg.method).needs_teacher:
        teacher_dir = _check_teacher_path(cfg.model.teacher)
        tok = load_tokenizer(teacher_dir)
        kind = template_kind(tok)
        if kind != cfg.data.chat_template:
            raise ValueError(f"teacher {teacher_dir}: its saved chat template is {kind or 'of no known kind'}, but "
                             f"data.chat_template is {cfg.data.chat_template!r}; distillation renders with the "
                             "teacher's template" + (f": pass --data.chat_template={kind}" if kind else ""))
        if student_is_dir:
            student_tok = load_tokenizer(student_source)
            check_same_tokenizer(tok, student_tok)
            check_student_template(student_tok, tok, adopt=cfg.model.adopt_teacher_template,
                                   student=student_source, teacher=teacher_dir, log=log)
        return tok
    if student_is_dir:
        return set_chat_template(load_tokenizer(student_source), cfg.data.chat_template)
    texts = [m["content"] for rec in read_messages(os.path.join(cfg.data.path, cfg.data.train_file))
             for m in rec["messages"]]
    return train_tokenizer(texts, cfg.data.tokenizer_vocab_size, numbers=cfg.data.tokenizer_numbers,
                           chat_template=cfg.data.chat_template)


def build_student(cfg: RunConfig, student_source: str, tokenizer, teacher_vocab: int | None) -> CausalLM:
    """fp32 student on CPU (the caller moves / shards it)."""
    if student_source in MODEL_PRESETS:
        vocab = teacher_vocab or model_vocab_size(tokenizer)
        model = CausalLM(model_preset(student_source, vocab), seed=cfg.model.init_seed)
    else:
        model = CausalLM.from_pretrained(student_source, dtype=torch.float32)
    if teacher_vocab is not None and model.config.vocab_size != teacher_vocab:
        raise ValueError(f"teacher and student vocabularies differ: teacher vocab_size={teacher_vocab}, "
                         f"student ({student_source}) vocab_size={model.config.vocab_size}")
    if len(tokenizer) > model.config.vocab_size:
        raise ValueError(f"tokenizer has {len(tokenizer)} tokens but the student's vocab_size is "
                         f"{model.config.vocab_size}")
    model.gradient_checkpointing = cfg.model.gradient_checkpointing
    return model


def load_teacher(cfg: RunConfig, device: torch.device, dtype: torch.dtype) -> CausalLM:
    """Frozen teacher in eval mode on ``device`` (bf16 under mixed precision; the trainer loads it
    on the CPU when it shards it with FSDP, which then moves each rank's shards to the GPU)."""
    path = _check_teacher_path(cfg.model.teacher)
    teacher = CausalLM.from_pretrained(path, dtype=dtype, device=device)
    teacher.eval().requires_grad_(False)
    return teacher
