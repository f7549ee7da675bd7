"""The training loop of every method of the table in ``distill.training.methods``, one function per phase.

``train(cfg)`` builds a ``Run`` (``setup``: run directory, tokenizer, models, data, optimizer, the
resumed state), then runs each optimizer step as ``train_step``: plan the batch (its on-policy rows
by the method's rule) -> ``rollout_phase`` -> ``micro_batches`` and ``normalisation`` ->
``loss_and_backward`` (teacher scoring, student forward, the method's fused loss, backward) ->
``optimizer_step`` (finite loss and gradient norm, else ``NonFiniteError`` before anything is
applied) -> ``log_step`` and ``save_checkpoints``; a preemption signal ends the run at the next step
boundary, with a resumable checkpoint (``Preempted``, distill.training.preemption). Results do not
depend on the world size or the micro-batching (the global token normalisation, per-row rollout
seeds). The phases and the deliberate deviations from TRL are in docs/training.md; the losses in
docs/method.md.
"""
from __future__ import annotations

import contextlib
import json
import math
import os
import random
import time
import traceback
from dataclasses import dataclass

import numpy as np
import torch

import losses
import rollout
from distill.qwen3.config import Qwen3Config
from distill.qwen3.model import CausalLM
from distill.qwen3.tokenizer import eos_token_ids, load_tokenizer, pad_token_id, save_tokenizer
from distill.training import distributed as dd
from distill.training import teacher_prompts
from distill.training.batcher import Batcher, Row, derive_seed
from distill.training.checkpoint import (
    atomic_write_text,
    checkpoint_defect,
    export_dtype,
    latest_checkpoint,
    load_resume_state,
    load_run_config,
    read_checkpoint_info,
    read_generation_config,
    resumable,
    save_training_checkpoint,
    write_run_config,
)
from distill.training.config import RunConfig, config_diff, format_config
from distill.training.curves import open_curves
from distill.training.data import Example, collate, load_examples
from distill.training.methods import LossInputs, Method, method
from distill.training.preemption import Preempted, PreemptionWatch, ignore_signals, resume_line
from distill.training.presets import model_preset
from distill.training.run_dir import (
    check_data_fingerprint,
    check_out_dir,
    data_fingerprint,
    kept_metrics_lines,
    lock_run_dir,
    metrics_source,
    prepare_run_dir,
)
from distill.training.run_setup import build_student, compute_dtype, is_model_preset, load_teacher, resolve_tokenizer

__all__ = ["train", "main_entry", "linear_schedule", "NonFiniteError", "Run", "MicroBatch", "StepTotals"]

# Salts of the rollout seeds: derive_seed(row seed, salt). Distinct salts give the student's and the
# teacher's samples of the same row independent noise.
STUDENT_ROLLOUT_SALT = 0
TEACHER_ROLLOUT_SALT = 0x7EAC  # gkd.seq_kd: the teacher's answers of off-policy rows
SHARED_SEED_SALT = 0xB47C  # sampling.per_example_seed=false: one seed per (step, rank, model)


class NonFiniteError(RuntimeError):
    """A training step produced a loss or gradient norm that is not finite; the run stopped before
    its optimizer step, so nothing of that step was applied or saved."""


def linear_schedule(step: int, total: int, warmup: int) -> float:
    """HF ``get_linear_schedule_with_warmup`` factor."""
    if step < warmup:
        return step / max(1, warmup)
    return max(0.0, (total - step) / max(1, total - warmup))


@dataclass
class MicroBatch:
    """One micro-batch in the training layout (B rows, T columns, row i predicting token i + 1)."""

    tokens: torch.Tensor  # (B, T) prompt + completion from column 0, right-padded
    attn: torch.Tensor  # (B, T) bool, real tokens
    mask: torch.Tensor  # (B, T-1) bool, positions whose next token is supervised
    sampler_logprobs: torch.Tensor  # (B, T-1) the sampler's log-prob of each sampled next token (0 elsewhere)
    on_policy: torch.Tensor  # (B,) bool, rows sampled by the student


@dataclass
class StepTotals:
    """The step's sums over micro-batches (then over ranks): the logged loss, the metric sums
    weighted by supervised tokens, and the sampler/trainer log-prob gap of on-policy tokens."""

    loss: float = 0.0
    kl_sum: float = 0.0
    entropy_sum: float = 0.0
    supervised: float = 0.0
    gap_sum: float = 0.0
    gap_count: float = 0.0
    gap_max: float = 0.0

    def all_reduce(self, d) -> "StepTotals":
        """Sums over ranks (the maximum for ``gap_max``)."""
        sums = torch.tensor([self.loss, self.kl_sum, self.entropy_sum, self.supervised, self.gap_sum,
                             self.gap_count], dtype=torch.float64, device=d.device)
        sums = dd.all_reduce_sum(sums, d).tolist()
        gap_max = torch.tensor(self.gap_max, dtype=torch.float64, device=d.device)
        if d.enabled:
            torch.distributed.all_reduce(gap_max, op=torch.distributed.ReduceOp.MAX)
        return StepTotals(*sums, gap_max=gap_max.item())


@dataclass
class Run:
    """Everything the steps of one run share, built once by ``setup``."""

    cfg: RunConfig
    d: dd.Dist
    method: Method
    dtype: torch.dtype
    tokenizer: object
    student: CausalLM
    teacher: CausalLM | None
    infer: CausalLM | None  # the student's inference copy (FSDP or bf16; only if the method samples), None: the student
    teacher_infer: CausalLM | None  # the teacher's (gathered under teacher_fsdp + seq_kd)
    use_autocast: bool
    eos: tuple[int, ...]
    pad: int
    examples: list[Example]
    batcher: Batcher
    micro: int
    accum: int
    total: int
    optim: torch.optim.Optimizer
    sched: torch.optim.lr_scheduler.LambdaLR
    start: int
    fingerprint: dict
    base_generation: dict | None
    metrics_path: str
    last_saved: str | None
    log: object
    save_dtype: torch.dtype  # of the checkpoints' model.safetensors (checkpoint.dtype)
    lock: object = None  # rank 0: the run directory's DirectoryLock (run_dir), held until ``train`` ends
    curves: object = None  # rank 0 with train.tensorboard: the TensorBoard writer (distill.training.curves)
    prompt_cache: object = None  # with train.cache_teacher_prompts: the teacher_prompts.PromptCache


def _sync(device) -> float:
    if device.type == "cuda":
        torch.cuda.synchronize(device)
    return time.perf_counter()


def check_finite(step: int, phase: str, name: str, value: float, out: str, last_saved: str | None) -> None:
    """Raise ``NonFiniteError`` naming the step, the phase and the value when ``value`` is NaN or inf."""
    if math.isfinite(value):
        return
    where = (f"the last checkpoint {last_saved} is intact: resume with --resume {out} (after lowering "
             "train.lr, say)" if last_saved else "no checkpoint of this run was written")
    raise NonFiniteError(f"step {step} ({phase}): {name} is {value}; the run stops without applying or saving this "
                         f"step; {where}")


def _inference_copy(model: CausalLM, device, dtype) -> CausalLM:
    with torch.device("meta"):
        copy = CausalLM(model.config)
    copy = copy.to_empty(device=device).to(dtype).eval().requires_grad_(False)
    copy.inv_freq = copy._inv_freq(device)
    return copy


# ---- setup ---------------------------------------------------------------------------------------
def _resume_checkpoint(cfg: RunConfig, resume: str | None) -> str | None:
    """The checkpoint that ``--resume`` names: ``resume`` itself when it is a checkpoint (one whose
    resume state is damaged is an error naming the damage), else the newest intact checkpoint of
    the run directory ``resume``; rank 0 logs each newer one passed over and why (distill.training.checkpoint:
    ``latest_checkpoint``, ``checkpoint_defect``)."""
    if not resume:
        return None
    if not os.path.isdir(resume):
        raise FileNotFoundError(f"--resume {resume}: no such directory")
    ckpt, passed = resume, []
    if not resumable(resume):
        info = read_checkpoint_info(resume)
        if info is not None and info["resume"] is not None:  # a checkpoint with a resume state, damaged
            raise FileNotFoundError(f"--resume {resume}: this checkpoint cannot resume: {checkpoint_defect(resume)}")
        ckpt = latest_checkpoint(resume, passed)
    if ckpt is None:
        why = "".join(f"; passed over {p} (step {step}): {reason}" for p, step, reason in passed)
        raise FileNotFoundError(f"--resume {resume}: neither a checkpoint with a resume state nor a run directory "
                                "holding one (checkpoints written with checkpoint.save_state=false do not resume)"
                                + why)
    if passed and (not torch.distributed.is_initialized() or torch.distributed.get_rank() == 0):
        for p, step, reason in passed:
            print(f"--resume {resume}: passed over {p} (step {step}): {reason}", flush=True)
        print(f"--resume {resume}: resuming {ckpt}, the newest checkpoint that resumes; the run writes "
              f"{', '.join(os.path.basename(p) for p, _, _ in passed)} anew in place of the passed-over one(s) when "
              "it reaches their step (move them away first to keep them)", flush=True)
    diff = config_diff(load_run_config(ckpt), cfg)
    if diff:
        raise ValueError(f"--resume {ckpt} was written by another config (fields {diff} differ)")
    return ckpt


def _max_positions(source: str) -> tuple[int, str]:
    """(max_position_embeddings, where it was read) of a model preset or an HF model directory."""
    if is_model_preset(source):
        return model_preset(source).max_position_embeddings, f"model preset {source!r}"
    return Qwen3Config.from_json(source).max_position_embeddings, os.path.join(source, "config.json")


def check_context_length(cfg: RunConfig, student_source: str, m: Method) -> None:
    """Refuse, before any model loads, a run whose longest row exceeds a model's positions: a
    prompt of up to ``data.max_prompt_tokens`` (longer ones are refused when the data loads)
    followed by a dataset answer (``data.max_answer_tokens``) or, when the method samples, a
    completion of up to ``sampling.max_new_tokens``; the teacher scores the same rows."""
    longest = cfg.data.max_answer_tokens
    parts = f"data.max_prompt_tokens={cfg.data.max_prompt_tokens} + data.max_answer_tokens={longest}"
    if m.samples and cfg.sampling.max_new_tokens > longest:
        longest = cfg.sampling.max_new_tokens
        parts = f"data.max_prompt_tokens={cfg.data.max_prompt_tokens} + sampling.max_new_tokens={longest}"
    need = cfg.data.max_prompt_tokens + longest
    models = [("student", student_source)] + ([("teacher", cfg.model.teacher)] if m.needs_teacher and
                                              cfg.model.teacher and os.path.isdir(cfg.model.teacher) else [])
    for role, source in models:
        if not (is_model_preset(source) or os.path.isfile(os.path.join(source, "config.json"))):
            continue  # the model's load names what is missing
        limit, where = _max_positions(source)
        if need > limit:
            raise ValueError(f"a training row may be {need} tokens long ({parts}), more than the {role}'s "
                             f"max_position_embeddings={limit} ({where}); lower those limits")


def _shard(model: CausalLM, d: dd.Dist, **options) -> CausalLM:
    """FSDP2-shard a model built or loaded on the CPU: fully_shard moves each unit's states to the
    mesh's device (the rank's GPU under nccl) as it shards them, so the GPU holds the rank's shards
    plus one unit's full weights at a time, never the whole model (``.to(device)`` before sharding
    would). The RoPE frequencies are then computed on the device, as ``.to(device)`` does."""
    dd.shard_model(model, device=d.device, mesh=d.mesh, **options)
    model.inv_freq = model._inv_freq(d.device)
    return model


def setup(cfg: RunConfig, *, resume: str | None = None, overwrite: bool = False,
          allow_data_change: bool = False) -> Run:
    """The run directory, tokenizer, models, data, optimizer and (with ``resume``) the restored state."""
    cfg.validate_for_training()
    m = method(cfg.method)
    d = dd.setup(None if cfg.model.device == "auto" else cfg.model.device, timeout_minutes=cfg.dist.timeout_minutes,
                 replicate=cfg.dist.replicate)
    dtype = compute_dtype(cfg, d.device)
    if cfg.train.overlap_teacher_prompts and m.needs_teacher:
        why = ([f"the run's device is {d.device}"] if d.device.type != "cpu" else []) + (
            ["its teacher is FSDP-sharded (model.teacher_fsdp)"] if cfg.model.teacher_fsdp and d.enabled else [])
        if why:
            raise ValueError("train.overlap_teacher_prompts=true needs a CPU run with an unsharded teacher: "
                             + " and ".join(why))
    if cfg.train.cache_teacher_prompts and m.needs_teacher and cfg.model.teacher_fsdp and d.enabled:
        raise ValueError("train.cache_teacher_prompts=true needs an unsharded teacher: its teacher is FSDP-sharded "
                         "(model.teacher_fsdp), and the cache's forwards are not FSDP's")
    if cfg.sampling.cuda_graph and d.device.type != "cuda":
        raise ValueError(f"sampling.cuda_graph=true needs a CUDA device, the run's device is {d.device} "
                         "(leave it unset: CUDA graphs are on exactly when the device is CUDA)")
    # The run's own draws come from generators seeded per purpose (distill.training.batcher); the global
    # RNGs are seeded too, so that code added to a run draws the same numbers each time (rng_<rank>.pt).
    torch.manual_seed(cfg.seed)
    random.seed(cfg.seed)
    np.random.seed(cfg.seed % 2**32)
    ckpt = _resume_checkpoint(cfg, resume)
    check_context_length(cfg, ckpt or cfg.model.student, m)
    log = print if d.is_main else (lambda *_: None)
    lock = None
    if d.is_main:  # read-only checks, then the lock, then the first removal or write (distill.training.run_dir)
        check_out_dir(cfg.out)
        lock = lock_run_dir(cfg.out)
    try:
        return _setup_locked(cfg, d, m, dtype, ckpt, log, lock, overwrite=overwrite,
                             allow_data_change=allow_data_change)
    except BaseException:
        if lock is not None:
            lock.release()
        raise


def _prompt_cache(cfg: RunConfig, teacher: CausalLM | None, tokenizer, examples: list[Example], log):
    """With ``train.cache_teacher_prompts`` and a teacher: the run's ``teacher_prompts.PromptCache``, filled
    with every training example's prompt in the order of the file."""
    if not (cfg.train.cache_teacher_prompts and teacher is not None):
        return None
    prefix = teacher_prompts.common_prefix(e.prompt_ids for e in examples)
    cache, t0 = teacher_prompts.PromptCache(teacher, pad_token_id(tokenizer), prefix), time.perf_counter()
    cache.fill(range(len(examples)), [e.prompt_ids for e in examples])  # keys: positions in the example list
    log(f"train.cache_teacher_prompts: the teacher scored the {len(examples)} training prompts in "
        f"{time.perf_counter() - t0:.1f} s; their cache holds {cache.nbytes() / 2**30:.2f} GiB (a common prefix of "
        f"{len(prefix)} tokens kept once)")
    return cache


def _setup_locked(cfg: RunConfig, d: dd.Dist, m: Method, dtype: torch.dtype, ckpt: str | None, log, lock, *,
                  overwrite: bool, allow_data_change: bool) -> Run:
    """``setup`` once rank 0 holds the run directory's lock."""
    if d.is_main:
        check_out_dir(cfg.out, ckpt)
        prepare_run_dir(cfg.out, resume=ckpt is not None, overwrite=overwrite, log=log)
    if d.enabled:
        torch.distributed.barrier()

    source = ckpt or cfg.model.student
    if not m.needs_teacher and is_model_preset(source):  # a fresh model: a BPE trained once, on rank 0
        tok_dir = os.path.join(cfg.out, "tokenizer")
        if d.is_main:
            save_tokenizer(resolve_tokenizer(cfg, source), tok_dir)
        if d.enabled:
            torch.distributed.barrier()
        tokenizer = load_tokenizer(tok_dir)
    else:
        tokenizer = resolve_tokenizer(cfg, source, log=log)
    teacher = None
    if m.needs_teacher:
        shard_teacher = cfg.model.teacher_fsdp and d.enabled
        teacher = load_teacher(cfg, torch.device("cpu") if shard_teacher else d.device, dtype)
        if shard_teacher:
            _shard(teacher, d)
    student = build_student(cfg, source, tokenizer, teacher.config.vocab_size if teacher else None)
    if d.enabled:
        _shard(student, d, param_dtype=dtype if dtype != torch.float32 else None)
    else:
        student = student.to(d.device)
    # The student's inference copy (FSDP: gathered weights; bf16: a bf16 copy) exists only when the
    # method samples; the teacher's only when it samples under teacher_fsdp (gkd.seq_kd).
    infer = (_inference_copy(student, d.device, dtype) if m.samples and (d.enabled or dtype != torch.float32)
             else None)
    teacher_infer = (_inference_copy(teacher, d.device, dtype) if teacher is not None and m.teacher_samples(cfg)
                     and cfg.model.teacher_fsdp and d.enabled else teacher)

    train_file = os.path.join(cfg.data.path, cfg.data.train_file)
    examples = load_examples(train_file, tokenizer, max_prompt_tokens=cfg.data.max_prompt_tokens,
                             max_answer_tokens=cfg.data.max_answer_tokens, max_examples=cfg.data.max_examples)
    fingerprint = data_fingerprint(train_file, len(examples))
    micro, accum = cfg.train.layout(d.world_size)
    batcher = Batcher(len(examples), batch_size=cfg.train.batch_size, group_size=cfg.train.micro_batch_size,
                      seed=cfg.seed, on_policy=m.on_policy, lmbda=cfg.gkd.lmbda, mixing=cfg.gkd.mixing,
                      shuffle=cfg.data.shuffle, world_size=d.world_size, rank=d.rank, micro_batch_size=micro,
                      lengths=([len(e.prompt_ids) + len(e.answer_ids) for e in examples]
                               if cfg.data.group_by_length else None))
    total = cfg.train.max_steps or cfg.train.epochs * batcher.steps_per_epoch
    optim = torch.optim.AdamW(student.parameters(), lr=cfg.train.lr, betas=cfg.train.betas, eps=cfg.train.eps,
                              weight_decay=cfg.train.weight_decay)
    sched = torch.optim.lr_scheduler.LambdaLR(optim, lambda s: linear_schedule(s, total, cfg.train.warmup_steps))
    start = 0
    save_dtype = export_dtype(cfg.checkpoint.dtype, cfg.model.student)
    if ckpt:  # every rank its own shards and RNG; checkpoint.json checked against them and total (checkpoint)
        state = load_resume_state(ckpt, model=student, optim=optim, sched=sched, d=d, log=log, total=total)
        check_data_fingerprint(state["data_fingerprint"], fingerprint, allow_change=allow_data_change,
                               checkpoint=ckpt, log=log)
        if state["world_size"] not in (None, d.world_size):
            log(f"resuming {ckpt}, written on {state['world_size']} ranks, on {d.world_size}")
        start = state["step"]
        if start == total:
            log(f"--resume {ckpt}: the run is already complete (step {start} of {total}): there is nothing to train")
        else:
            log(f"resuming {ckpt} at step {start} of {total}")

    metrics_path = os.path.join(cfg.out, "metrics.jsonl")
    if d.is_main:
        print(f"resolved config (world size {d.world_size}, micro-batch {micro} x {accum} accumulation, "
              f"{dtype}, {total} steps):\n{format_config(cfg)}", flush=True)
        write_run_config(os.path.join(cfg.out, "run_config.json"), cfg)
        # lines past the resumed step go; a branch from another run's checkpoint starts with that run's
        kept = kept_metrics_lines(metrics_source(cfg.out, ckpt), start, log) if ckpt else []
        atomic_write_text(metrics_path, "".join(kept))
    return Run(cfg=cfg, d=d, method=m, dtype=dtype, tokenizer=tokenizer, student=student, teacher=teacher,
               infer=infer, teacher_infer=teacher_infer, use_autocast=dtype != torch.float32 and not d.enabled,
               eos=eos_token_ids(tokenizer), pad=pad_token_id(tokenizer), examples=examples, batcher=batcher,
               micro=micro, accum=accum, total=total, optim=optim, sched=sched, start=start, fingerprint=fingerprint,
               base_generation=read_generation_config(source) if os.path.isdir(source) else None,
               metrics_path=metrics_path, last_saved=ckpt, log=log, save_dtype=save_dtype, lock=lock,
               prompt_cache=_prompt_cache(cfg, teacher, tokenizer, examples, log))


# ---- the phases of a step ------------------------------------------------------------------------
def rollout_phase(run: Run, step: int, mbs: list[list[Row]]) -> dict[int, tuple[list[int], list[float]]]:
    """Sample the on-policy rows (and, with ``gkd.seq_kd``, the teacher's answers of the others):
    row position -> (completion ids, the sampler's log-probs)."""
    cfg, d, samp = run.cfg, run.d, run.cfg.sampling
    seq_kd = run.method.teacher_samples(cfg)
    on_rows = [r for mb in mbs for r in mb if r.on_policy]
    kd_rows = [r for mb in mbs for r in mb if not r.on_policy] if seq_kd else []
    all_flags = run.batcher.on_policy(step)  # every rank joins the weight gather when ANY rank samples
    need_kd = seq_kd and not all(all_flags)
    sampled: dict[int, tuple[list[int], list[float]]] = {}
    if not (any(all_flags) or need_kd):
        return sampled
    gen = run.student
    if run.infer is not None and any(all_flags):
        if d.enabled:
            dd.gather_for_inference(run.student, run.infer)
        else:
            with torch.no_grad():
                for p, q in zip(run.infer.parameters(), run.student.parameters()):
                    p.copy_(q)
        gen = run.infer
    was_training = run.student.training
    gen.eval()
    if run.teacher_infer is not run.teacher and need_kd:
        dd.gather_for_inference(run.teacher, run.teacher_infer)
    cuda_graph = rollout.resolve_cuda_graph(samp.cuda_graph, d.device)  # None: on for CUDA
    with torch.inference_mode():
        for model, rows, salt in ((gen, on_rows, STUDENT_ROLLOUT_SALT), (run.teacher_infer, kd_rows,
                                                                         TEACHER_ROLLOUT_SALT)):
            if not rows:
                continue
            # one batched call; per-row seeds make each row's tokens those of the row alone
            seed = ([derive_seed(r.seed, salt) for r in rows] if samp.per_example_seed
                    else derive_seed(cfg.seed, SHARED_SEED_SALT, step, d.rank, salt))
            ro = rollout.generate(model, [list(run.examples[r.example].prompt_ids) for r in rows],
                                  max_new_tokens=samp.max_new_tokens, temperature=samp.temperature, top_p=samp.top_p,
                                  top_k=samp.top_k, eos_token_ids=run.eos, pad_token_id=run.pad, seed=seed,
                                  cuda_graph=cuda_graph, share_prefix=samp.share_prefix,
                                  num_threads=samp.rollout_threads)
            for b, r in enumerate(rows):
                keep = ro.completion_mask[b]
                sampled[r.position] = (ro.tokens[b][keep].tolist(), ro.logprobs[b][keep].tolist())
    run.student.train(was_training)
    return sampled


def micro_batches(run: Run, mbs: list[list[Row]], sampled: dict) -> list[MicroBatch]:
    """The training layout of this rank's micro-batches (sampled completions where a row has one)."""
    out = []
    for mb in mbs:
        comps = [sampled[r.position][0] if r.position in sampled else list(run.examples[r.example].answer_ids)
                 for r in mb]
        tokens, attn, comp = collate([list(run.examples[r.example].prompt_ids) for r in mb], comps, run.pad)
        lp = torch.zeros(comp.shape, dtype=torch.float32)  # sampler logprobs at their token positions
        for b, r in enumerate(mb):
            if r.on_policy:
                lp[b, comp[b]] = torch.tensor(sampled[r.position][1], dtype=torch.float32)
        supervised = comp if run.cfg.train.completion_only_loss else attn  # attn: every token after the first
        dev = run.d.device
        out.append(MicroBatch(tokens=tokens.to(dev), attn=attn.to(dev), mask=supervised[:, 1:].to(dev),
                              sampler_logprobs=lp[:, 1:].to(dev),
                              on_policy=torch.tensor([r.on_policy for r in mb]).to(dev)))
    return out


def normalisation(run: Run, batches: list[MicroBatch]) -> tuple[float | None, float, int, int]:
    """(the losses' num_tokens, the scale of each rank's loss, supervised tokens, tokens) of the
    whole step, all micro-batches and ranks (``train.loss_norm``; docs/method.md, "Normalisation")."""
    counts = torch.tensor([sum(int(b.mask.sum()) for b in batches), sum(int(b.attn.sum()) for b in batches),
                           sum(int(b.mask.any(-1).sum()) for b in batches)], dtype=torch.float64, device=run.d.device)
    n_valid, n_tokens, n_seqs = (int(x) for x in dd.all_reduce_sum(counts, run.d).tolist())
    norm, world = run.cfg.train.loss_norm, float(run.d.world_size)
    if norm == "global":  # sum over the step's valid tokens / their count
        return max(n_valid, 1), world, n_valid, n_tokens
    if norm == "sequence":  # each sequence's token mean / the step's sequence count
        return max(n_seqs, 1), world, n_valid, n_tokens
    return None, 1.0 / run.accum, n_valid, n_tokens  # legacy: TRL's per-micro-batch mean / accumulation


def start_teacher_prompts(run: Run, mbs: list[list[Row]]):
    """With ``train.overlap_teacher_prompts`` and a step that samples: the teacher's forward over each
    micro-batch's prompts, started in a background thread (distill/training/teacher_prompts.py); with
    ``train.cache_teacher_prompts``: the same from the run's prompt cache, computed when asked for; else None."""
    cfg = run.cfg
    overlap = (cfg.train.overlap_teacher_prompts and run.teacher is not None
               and any(r.on_policy for mb in mbs for r in mb))
    if run.prompt_cache is None and not overlap:
        return None
    prompts = [[list(run.examples[r.example].prompt_ids) for r in mb] for mb in mbs]
    rooms = [max(max(cfg.sampling.max_new_tokens, len(run.examples[r.example].answer_ids)) for r in mb)
             for mb in mbs]
    if run.prompt_cache is not None:
        batches = [list(zip((r.example for r in mb), ps)) for mb, ps in zip(mbs, prompts)]
        return teacher_prompts.from_cache(run.prompt_cache, batches, rooms)
    return teacher_prompts.start(run.teacher, prompts, rooms, run.pad)


def loss_and_backward(run: Run, batches: list[MicroBatch], num_tokens, scale: float, prompts=None):
    """Teacher scoring, student forward, the method's loss and backward per micro-batch: returns the
    step's (``StepTotals`` of this rank, teacher seconds, student seconds). ``prompts``: the future
    of ``start_teacher_prompts`` (the teacher then scores only the completions), or None."""
    cfg, d, student, teacher = run.cfg, run.d, run.student, run.teacher
    totals, t_teacher, t_student = StepTotals(), 0.0, 0.0
    ts = _sync(d.device)
    scored = prompts.result() if prompts is not None else None  # waits for the thread, re-raises its error
    t_teacher += _sync(d.device) - ts
    for i, b in enumerate(batches):
        dd.set_grad_sync(student, i == len(batches) - 1)
        targets = b.tokens[:, 1:]
        ts = _sync(d.device)
        h_t = w_t = None
        if teacher is not None:
            with torch.no_grad():
                h_t = (teacher.hidden_states(b.tokens, b.attn, share_prefix=cfg.train.share_prefix) if scored is None
                       else teacher_prompts.hidden_states(teacher, scored[i], b.tokens, b.attn))[:, :-1]  # (B, T-1, K)
                w_t = teacher.lm_head_weight  # (V, K)
        tt = _sync(d.device)
        t_teacher += tt - ts
        ctx = torch.autocast(d.device.type, dtype=run.dtype) if run.use_autocast else contextlib.nullcontext()
        with ctx:
            h_s = student.hidden_states(b.tokens, b.attn, share_prefix=cfg.train.share_prefix)[:, :-1]  # (B, T-1, H)
        if run.use_autocast:  # the final norm returns fp32 under autocast; the loss upcasts its logits itself
            h_s = h_s.to(run.dtype)
        w_s = student.lm_head_weight.to(h_s.dtype)  # (V, H)
        weights = losses.sequence_weights(b.mask) if cfg.train.loss_norm == "sequence" else None
        loss, met = run.method.loss(LossInputs(h_s, w_s, h_t, w_t, targets, b.mask, weights, num_tokens,
                                               cfg.train.chunk_size), cfg)
        on_mask = b.mask & b.on_policy[:, None]
        if cfg.log.token_metrics and bool(on_mask.any()):  # before backward: FSDP frees the unsharded weights
            trainer_lp = losses.token_logprobs(h_s.detach()[on_mask], w_s.detach(), targets[on_mask],
                                               cfg.sampling.temperature, cfg.train.chunk_size)
            gap = (trainer_lp.double() - b.sampler_logprobs[on_mask].double()).abs()
            totals.gap_sum += gap.sum().item()
            totals.gap_count += gap.numel()
            totals.gap_max = max(totals.gap_max, gap.max().item())
        (loss * scale).backward()
        n_mb = float(b.mask.sum())
        totals.loss += float(loss.detach()) * (scale / d.world_size if num_tokens is None else 1.0)
        totals.kl_sum += float(met["kl_estimate"]) * n_mb
        totals.entropy_sum += float(met["entropy"]) * n_mb
        totals.supervised += n_mb
        t_student += _sync(d.device) - tt
    return totals, t_teacher, t_student


def optimizer_step(run: Run, step: int, totals: StepTotals) -> tuple[float, float]:
    """Check the step (finite loss, finite gradient norm: the same on every rank), clip, step the
    optimizer and the schedule. Returns (gradient norm, the step's learning rate)."""
    check_finite(step + 1, "loss and backward", "loss", totals.loss, run.cfg.out, run.last_saved)
    grad_norm = dd.clip_grad_norm(list(run.student.parameters()), run.cfg.train.grad_clip, run.d)
    check_finite(step + 1, "optimizer", "grad_norm", grad_norm, run.cfg.out, run.last_saved)
    lr = run.sched.get_last_lr()[0]
    run.optim.step()
    run.sched.step()
    run.optim.zero_grad(set_to_none=True)
    return grad_norm, lr


def log_step(run: Run, rec: dict, bar, t_run: float) -> None:
    """rank 0: the metrics.jsonl line of every step, the log line every ``log.every_steps``."""
    if not run.d.is_main:
        return
    with open(run.metrics_path, "a") as f:
        f.write(json.dumps(rec) + "\n")
    if run.curves is not None:
        run.curves.add(rec)
    done = rec["step"]
    if done % run.cfg.log.every_steps and done != run.total:
        return
    eta = (time.perf_counter() - t_run) / (done - run.start) * (run.total - done)
    gap = f" | lp-gap {rec['logprob_gap_mean']:.2e}" if rec["logprob_gap_mean"] is not None else ""
    msg = (f"step {done}/{run.total} | loss {rec['loss']:.4f} | kl {rec['kl_estimate']:.4f} | on-policy "
           f"{rec['on_policy']:.2f} | tok/s {rec['tokens_per_s']:.0f} | rollout {rec['t_rollout']:.2f}s "
           f"({rec['t_rollout'] / rec['t_step']:.0%}) teacher {rec['t_teacher']:.2f}s student {rec['t_student']:.2f}s "
           f"optim {rec['t_optim']:.2f}s{gap} | eta {int(eta // 60)}:{int(eta % 60):02d}")
    if bar.disable:
        print(msg, flush=True)
    else:
        bar.write(msg)


def save_checkpoints(run: Run, done: int, log, preempted: bool = False) -> list[str]:
    """``epoch_<k>`` at an epoch's end, ``step_<n>`` every ``checkpoint.every_steps`` and at the end
    (every rank: each writes its own shards; the model is written once, a second name of the same
    step is hard links to the first; distill.training.checkpoint). ``preempted``: the names of this
    step, ``step_<n>`` if it has none, always with the resume state. Returns the paths written."""
    cfg, d, per_epoch = run.cfg, run.d, run.batcher.steps_per_epoch
    names = []
    if cfg.checkpoint.each_epoch and done % per_epoch == 0:
        names.append(f"epoch_{done // per_epoch}")
    if cfg.checkpoint.every_steps and done % cfg.checkpoint.every_steps == 0:
        names.append(f"step_{done}")
    if (done == run.total or preempted) and not names:
        names.append(f"step_{done}")  # a run that ends mid-epoch still leaves its final state
    if not names:
        return []
    paths = [os.path.join(cfg.out, name) for name in names]
    save_training_checkpoint(paths, model=run.student, optim=run.optim, sched=run.sched, d=d,
                             model_config=run.student.config, tokenizer=run.tokenizer, run_config=cfg, step=done,
                             epoch=done / per_epoch, dtype=run.save_dtype,
                             save_state=cfg.checkpoint.save_state or preempted,
                             data_fingerprint=run.fingerprint, base_generation=run.base_generation)
    for p in paths:
        log(f"saved {p}" + (f" (hard links to {paths[0]})" if p != paths[0] else ""))
    run.last_saved = paths[-1]
    return paths


def train_step(run: Run, step: int) -> dict:
    """One optimizer step (phases 1-5); returns its metrics record (reduced over ranks)."""
    d = run.d
    t0 = _sync(d.device)
    mbs = run.batcher.rank_micro_batches(step)
    prompts = start_teacher_prompts(run, mbs)
    sampled = rollout_phase(run, step, mbs)
    t_rollout = _sync(d.device) - t0
    batches = micro_batches(run, mbs, sampled)
    num_tokens, scale, n_valid, n_tokens = normalisation(run, batches)
    totals, t_teacher, t_student = loss_and_backward(run, batches, num_tokens, scale, prompts)
    totals = totals.all_reduce(d)
    to = _sync(d.device)
    grad_norm, lr = optimizer_step(run, step, totals)
    t_optim = _sync(d.device) - to
    t_step = _sync(d.device) - t0
    done, n, gaps = step + 1, max(totals.supervised, 1.0), totals.gap_count
    return {"step": done, "epoch": done / run.batcher.steps_per_epoch, "loss": totals.loss,
            "kl_estimate": totals.kl_sum / n, "entropy": totals.entropy_sum / n,
            "on_policy": sum(run.batcher.on_policy(step)) / run.cfg.train.batch_size, "valid_tokens": n_valid,
            "tokens": n_tokens, "tokens_per_s": n_tokens / t_step, "lr": lr, "grad_norm": grad_norm,
            "t_rollout": t_rollout, "t_teacher": t_teacher, "t_student": t_student, "t_optim": t_optim,
            "t_step": t_step, "logprob_gap_mean": totals.gap_sum / gaps if gaps else None,
            "logprob_gap_max": totals.gap_max if gaps else None}


# ---- the loop ------------------------------------------------------------------------------------
def train(cfg: RunConfig, *, resume: str | None = None, overwrite: bool = False,
          allow_data_change: bool = False) -> list[dict]:
    """Run training; returns the per-step metrics (on every rank, reduced over ranks).

    ``resume``: a checkpoint, or a run directory (its latest checkpoint). ``overwrite``: start over
    in an ``out`` that holds a run, removing its checkpoints and metrics (logged; distill.training.run_dir).
    ``allow_data_change``: resume although the training file's fingerprint changed. A signal of
    ``train.preempt_signals`` raises ``distill.training.preemption.Preempted`` (a SystemExit, status 75)
    after the step in flight and its resumable checkpoint."""
    run = setup(cfg, resume=resume, overwrite=overwrite, allow_data_change=allow_data_change)
    try:
        return _train_loop(run)
    finally:
        if run.lock is not None:
            run.lock.release()


def _train_loop(run: Run) -> list[dict]:
    from tqdm import tqdm  # optional heavy import, only when a run trains

    cfg = run.cfg
    bar = tqdm(total=run.total, initial=run.start, disable=not (run.d.is_main and cfg.log.tqdm), desc=cfg.method,
               dynamic_ncols=True)
    log = (bar.write if not bar.disable else print) if run.d.is_main else (lambda *_: None)
    history, t_run = [], time.perf_counter()
    run.curves = open_curves(cfg.out, run.start, log) if cfg.train.tensorboard and run.d.is_main else None
    try:
        with PreemptionWatch(cfg.train.preempt_signals, log) as watch:
            for step in range(run.start, run.total):
                rec = train_step(run, step)
                history.append(rec)
                bar.update(1)
                log_step(run, rec, bar, t_run)
                saved = save_checkpoints(run, rec["step"], log)
                # a signal during the step or its checkpoint write: every rank stops here, after the same step
                signal_name = watch.agreed(run.d) if rec["step"] < run.total else None
                if signal_name is not None:
                    _stop_preempted(run, rec["step"], signal_name, saved if cfg.checkpoint.save_state else [], log)
            if watch.received:
                log(f"{watch.received} arrived during the last step: the run is complete")
    finally:
        bar.close()
        if run.curves is not None:
            run.curves.close()
    return history


def _stop_preempted(run: Run, done: int, signal_name: str, saved: list[str], log) -> None:
    """Raise ``Preempted`` after step ``done``; first a resumable checkpoint of it unless ``saved``
    (the checkpoints this step wrote with their resume state) holds one."""
    if not saved:
        saved = save_checkpoints(run, done, log, preempted=True)
    log(resume_line(signal_name, done, run.total, saved[-1], run.cfg.out))
    raise Preempted(signal_name, done, saved[-1])


def main_entry(cfg: RunConfig, resume: str | None = None, **options) -> list[dict]:
    """``train`` then tear the process group down (what train.py calls). On an error the run's
    frames are cleared first, so that ``teardown`` can free its FSDP modules before the group.
    After ``Preempted`` (exit status ``EXIT_PREEMPTED``) the preemption signals are ignored while
    the process ends."""
    try:
        return train(cfg, resume=resume, **options)
    except BaseException as e:
        if isinstance(e, Preempted):  # exits with EXIT_PREEMPTED; a further signal must not kill the teardown
            ignore_signals(cfg.train.preempt_signals)
        traceback.clear_frames(e.__traceback__)
        raise
    finally:
        dd.teardown()
