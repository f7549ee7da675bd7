"""Dry run: build a run's models on the meta device and estimate its per-GPU memory, without
weights or a GPU, so a user can check a run before booking a node (``train.py ... --dry-run``).

What it prints (and returns as a dict):
  1. Parameter counts of the student and the teacher (from a model preset or a checkpoint's
     config.json; no tensor is read).
  2. The planned FSDP2 layout: one unit per decoder block plus the root unit (embedding, final
     norm and, tied or not, the LM head), with each unit's parameters and per-rank shard.
  3. A per-GPU memory estimate, in GiB, for bf16 mixed precision on ``world_size`` GPUs:
     - student fp32 master weights, fp32 gradients and AdamW's two fp32 moments, all sharded:
       16 bytes / parameter / world_size;
     - the bf16 all-gathered working copy of the two largest FSDP units (the one computing and
       the one prefetched);
     - on-policy methods: the bf16 inference copy the rollout gathers once (2 bytes / parameter)
       and the rollout's KV cache: micro_batch x (prompt + max_new_tokens) x layers x 2 (K, V)
       x kv_heads x head_dim x 2 bytes;
     - the teacher, bf16, frozen: replicated (2 bytes / parameter) or sharded (/ world_size)
       plus its KV cache when ``gkd.seq_kd`` samples from it;
     - activations of one micro-batch, the standard estimate for a pre-norm block with fused
       (flash) attention: 34 x tokens x hidden bytes per block without activation
       checkpointing, 2 x tokens x hidden per block (the saved block inputs) plus one block's
       34 x tokens x hidden with it;
     - the fused loss: one chunk of fp32 logits and its gradient for the student (and the
       teacher's chunk), 3 x chunk x V x 4 bytes, plus the fp32 LM-head gradient buffer.
   Allocator fragmentation and CUDA/NCCL context (~1-2 GiB) are not included: leave headroom.

Token counts: ``prompt_tokens`` (default 1,024: GPT-Driver prompts with the Qwen3 tokenizer are
about 0.8-1.1k tokens) plus ``data.max_answer_tokens`` (SFT) or ``sampling.max_new_tokens``.
"""
from __future__ import annotations

import json
import os

import torch

from distill.config import RunConfig
from distill.methods import method
from distill.model import CausalLM, Qwen3Config
from distill.presets import MODEL_PRESETS, model_preset

__all__ = ["model_config", "fsdp_layout", "estimate", "dry_run"]

GIB = 1024 ** 3


def model_config(source: str, vocab_size: int | None = None) -> Qwen3Config:
    """The Qwen3Config of a preset name or of a model directory's config.json."""
    if source in MODEL_PRESETS:
        return model_preset(source, vocab_size)
    if os.path.isdir(source) or source.endswith(".json"):
        return Qwen3Config.from_json(source)
    raise ValueError(f"model {source!r} is neither a model preset {list(MODEL_PRESETS)} nor a directory "
                     "with a config.json")


def fsdp_layout(config: Qwen3Config) -> list[tuple[str, int]]:
    """[(unit name, parameter count)] as ``distill.distributed`` shards the model: one unit per
    decoder block, then the root (embedding + final norm + LM head)."""
    with torch.device("meta"):
        model = CausalLM(config)
    units = [(f"layers.{i}", sum(p.numel() for p in block.parameters())) for i, block in enumerate(model.layers)]
    in_blocks = sum(n for _, n in units)
    units.append(("root (embed_tokens, norm, lm_head" + (" tied" if config.tie_word_embeddings else "") + ")",
                  model.num_parameters() - in_blocks))
    return units


def _kv_bytes(config: Qwen3Config, rows: int, tokens: int, elem: int = 2) -> int:
    return rows * tokens * config.num_hidden_layers * 2 * config.num_key_value_heads * config.head_dim * elem


def estimate(cfg: RunConfig, *, world_size: int = 8, prompt_tokens: int = 1024) -> dict:
    """The per-GPU memory estimate of the module docstring, as a dict of GiB figures."""
    if world_size < 1:
        raise ValueError(f"world_size must be >= 1, got {world_size}")
    on_policy = method(cfg.method).on_policy != "never"
    teacher_cfg = model_config(cfg.model.teacher) if on_policy and cfg.model.teacher else None
    vocab = teacher_cfg.vocab_size if teacher_cfg is not None else None
    student_cfg = model_config(cfg.model.student, vocab)
    micro, accum = cfg.train.layout(world_size)
    new_tokens = cfg.sampling.max_new_tokens if on_policy else cfg.data.max_answer_tokens
    tokens = micro * (prompt_tokens + new_tokens)

    units = fsdp_layout(student_cfg)
    n_student = sum(n for _, n in units)
    largest = sorted((n for _, n in units), reverse=True)[:2]
    h, L, V = student_cfg.hidden_size, student_cfg.num_hidden_layers, student_cfg.vocab_size
    block_act = 34 * tokens * h
    act = (2 * tokens * h * L + block_act) if cfg.model.gradient_checkpointing else block_act * L
    chunk = min(cfg.train.chunk_size, tokens)
    mem = {
        "student_master_grads_adam": 16 * n_student / world_size,
        "student_gathered_units_bf16": 2 * sum(largest),
        "activations": act,
        "fused_loss": 3 * chunk * V * 4 + 4 * V * h,
    }
    if on_policy:
        mem["rollout_inference_copy_bf16"] = 2 * n_student
        mem["rollout_kv_cache"] = _kv_bytes(student_cfg, micro, prompt_tokens + new_tokens)
    n_teacher = None
    if teacher_cfg is not None:
        n_teacher = sum(n for _, n in fsdp_layout(teacher_cfg))
        mem["teacher_bf16"] = 2 * n_teacher / (world_size if cfg.model.teacher_fsdp else 1)
        if cfg.method == "gkd" and cfg.gkd.seq_kd:
            mem["teacher_kv_cache"] = _kv_bytes(teacher_cfg, micro, prompt_tokens + new_tokens)
    gib = {k: v / GIB for k, v in mem.items()}
    return {
        "method": cfg.method, "world_size": world_size, "micro_batch": micro, "grad_accum": accum,
        "tokens_per_micro_batch": tokens, "student_params": n_student, "teacher_params": n_teacher,
        "fsdp_units": len(units), "memory_gib": gib, "total_gib": sum(gib.values()),
        "layout": units,
    }


def dry_run(cfg: RunConfig, *, world_size: int = 8, prompt_tokens: int = 1024, print_fn=print) -> dict:
    """Print the parameter counts, FSDP layout and memory estimate of ``cfg``; return the dict."""
    est = estimate(cfg, world_size=world_size, prompt_tokens=prompt_tokens)
    p = print_fn
    p(f"dry run: method {est['method']}, {world_size} GPU(s), micro-batch {est['micro_batch']} x accumulation "
      f"{est['grad_accum']} per rank, {est['tokens_per_micro_batch']} tokens per micro-batch")
    p(f"student {cfg.model.student}: {est['student_params'] / 1e6:,.1f} M parameters")
    if est["teacher_params"] is not None:
        where = "sharded" if cfg.model.teacher_fsdp else "replicated"
        p(f"teacher {cfg.model.teacher}: {est['teacher_params'] / 1e6:,.1f} M parameters ({where}, bf16, frozen)")
    p("FSDP2 units of the student (fully_shard per block, then the root):")
    units = est["layout"]
    shown = units if len(units) <= 6 else units[:2] + [("...", None)] + units[-2:]
    for name, n in shown:
        p(f"  {name:<44s}" + ("" if n is None else f" {n / 1e6:10.2f} M  ({n / world_size / 1e6:.2f} M per rank)"))
    p("per-GPU memory estimate (GiB):")
    for k, v in est["memory_gib"].items():
        p(f"  {k:<32s} {v:8.2f}")
    p(f"  {'total':<32s} {est['total_gib']:8.2f}   (+ CUDA/NCCL context and fragmentation, ~1-2 GiB)")
    p(json.dumps({k: v for k, v in est.items() if k != "layout"}))
    return est
