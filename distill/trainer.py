"""The training loop for ``sft``, ``gkd`` and ``rl``: one function, one block per phase.

Per optimizer step (method.md sections 1-5):
  1. Plan (``distill.batcher``): the global batch, its on-policy rows (coin / fraction / always /
     never) and this rank's micro-batches; every row's rollout seed = f(seed, step, example).
  2. Rollout: gather the student's full weights once into an inference copy (FSDP: one
     all-gather per unit; a bf16 copy under mixed precision; the student itself on fp32 CPU),
     then sample each on-policy row from its prompt in eval/inference mode with the explicit
     sampling config. ``seq_kd`` samples the teacher for the off-policy rows.
  3. Counts of the whole step, all micro-batches and ranks: N = valid (supervised) tokens, and the
     number of sequences (for ``train.loss_norm=sequence``).
  4. Per micro-batch: teacher scoring (frozen, eval, no grad, the same token ids), student
     forward, fused loss on (hidden states, LM-head weight) with row i predicting token i+1:
     sft = cross-entropy on the answer; gkd = generalized JSD (beta, tau); rl = sampled-token
     advantage at the sampling temperature (``rl.logprob_temperature``). Each loss is a sum over
     the micro-batch's valid tokens divided by N (``global``), or a sum of each sequence's token
     mean divided by the step's sequence count (``sequence``, the paper's equations); backward
     with gradient sync only on the last.
  5. Optimizer: global grad-norm clipping, AdamW, linear schedule (optional warmup).
  6. Logging (rank 0): a line per step, ``RUN/metrics.jsonl``, a tqdm bar; checkpoints per epoch
     and every ``checkpoint.every_steps``.

Deliberate deviations:
  1. Normalisation by the global token count by default (so results do not depend on how the batch
     is split or on the world size; ``sequence`` shares that property); ``train.loss_norm=legacy``
     restores TRL's per-micro-batch mean divided by the accumulation steps.
  2. FSDP2 averages gradients over ranks, so each rank's loss is multiplied by the world size.
  3. With ``sampling.per_example_seed`` (default) a rank's on-policy rows are sampled in one
     batched ``rollout.generate`` call with one seed per row, f(seed, step, example): each row's
     tokens are those of the row sampled alone, so they do not depend on the world size or on
     micro-batching. Off, one seed per (step, rank) call: faster on GPU, not rank-invariant.
  4. Training batches are right-padded (``distill.data.collate``): every row a valid prefix, so the
     model runs unmasked causal attention, ~7x faster on CPU than an explicit padding mask.
"""
from __future__ import annotations

import contextlib
import json
import math
import os
import time

import torch

import losses
import rollout
from distill import distributed as dd
from distill.batcher import Batcher, derive_seed
from distill.checkpoint import (STATE_FILE, atomic_write_text, latest_checkpoint, load_run_config,
                                load_trainer_state, read_generation_config, rng_state, save_checkpoint,
                                set_rng_state, write_run_config)
from distill.config import RunConfig, config_diff, format_config
from distill.data import collate, load_examples
from distill.model import CausalLM
from distill.run_dir import check_data_fingerprint, data_fingerprint, kept_metrics_lines, prepare_run_dir
from distill.run_setup import build_student, compute_dtype, load_teacher, resolve_tokenizer
from distill.tokenizer import eos_token_ids, load_tokenizer, pad_token_id, save_tokenizer

__all__ = ["train", "linear_schedule", "token_logprobs", "NonFiniteError"]


def linear_schedule(step: int, total: int, warmup: int) -> float:
    """HF ``get_linear_schedule_with_warmup`` factor."""
    if step < warmup:
        return step / max(1, warmup)
    return max(0.0, (total - step) / max(1, total - warmup))


@torch.no_grad()
def token_logprobs(hidden, weight, tokens, temperature: float = 1.0, chunk: int = 1024) -> torch.Tensor:
    """log softmax(hidden @ weight.T / temperature)[tokens] in fp32, chunked over rows.
    hidden (R, H), weight (V, H), tokens (R,) -> (R,)."""
    out = []
    for i in range(0, hidden.shape[0], chunk):
        z = (hidden[i:i + chunk] @ weight.T).float() / temperature  # (C, V)
        out.append(z.gather(-1, tokens[i:i + chunk, None]).squeeze(-1) - torch.logsumexp(z, -1))
    return torch.cat(out) if out else hidden.new_zeros(0, dtype=torch.float32)


class NonFiniteError(RuntimeError):
    """A training step produced a loss or gradient norm that is not finite; the run stopped before
    its optimizer step, so nothing of that step was applied or saved."""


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


def _sync(device) -> float:
    if device.type == "cuda":
        torch.cuda.synchronize(device)
    return time.perf_counter()


def _log(msg: str, d, bar) -> None:
    """Rank 0 only; through tqdm's writer while the bar is shown."""
    if d.is_main:
        if bar.disable:
            print(msg, flush=True)
        else:
            bar.write(msg)


def train(cfg: RunConfig, *, resume: str | None = None, overwrite: bool = False,
          allow_data_change: bool = False) -> list[dict]:
    """Run training; returns the per-step metrics (on every rank, reduced over ranks).

    ``resume``: a checkpoint, or a run directory (its latest checkpoint). ``overwrite``: start over
    in an ``out`` that holds a run, removing its checkpoints and metrics (logged; distill.run_dir).
    ``allow_data_change``: resume although the training file's fingerprint changed."""
    from tqdm import tqdm

    cfg.validate_for_training()
    d = dd.setup(None if cfg.model.device == "auto" else cfg.model.device)
    dtype = compute_dtype(cfg, d.device)
    torch.manual_seed(cfg.seed)
    ckpt = None
    if resume:
        ckpt = resume if os.path.isfile(os.path.join(resume, STATE_FILE)) else latest_checkpoint(resume)
        if ckpt is None:
            raise FileNotFoundError(f"--resume {resume}: no checkpoint with {STATE_FILE} found")
        diff = config_diff(load_run_config(ckpt), cfg)
        if diff:
            raise ValueError(f"--resume {ckpt} was written by another config (fields {diff} differ)")

    # ---- setup: run directory, tokenizer, models, data, optimizer ------------------------------
    log = print if d.is_main else (lambda *_: None)
    if d.is_main:
        prepare_run_dir(cfg.out, resume=ckpt is not None, overwrite=overwrite, log=log)
    if d.enabled:
        torch.distributed.barrier()
    source = ckpt or cfg.model.student
    if cfg.method == "sft" and not os.path.isdir(source):  # a BPE trained once, on rank 0
        tok_dir = os.path.join(cfg.out, "tokenizer")
        if d.is_main:
            save_tokenizer(resolve_tokenizer(cfg, source), tok_dir)
        if d.enabled:
            torch.distributed.barrier()
        tokenizer = load_tokenizer(tok_dir)
    else:
        tokenizer = resolve_tokenizer(cfg, source, log=log)
    teacher = None
    if cfg.method in ("gkd", "rl"):
        teacher = load_teacher(cfg, d.device, dtype)
        if cfg.model.teacher_fsdp and d.enabled:
            dd.shard_model(teacher)
    student = build_student(cfg, source, tokenizer, teacher.config.vocab_size if teacher else None).to(d.device)
    if d.enabled:
        dd.shard_model(student, param_dtype=dtype if dtype != torch.float32 else None)
    use_autocast = dtype != torch.float32 and not d.enabled
    infer = _inference_copy(student, d.device, dtype) if (d.enabled or dtype != torch.float32) else None
    teacher_infer = (_inference_copy(teacher, d.device, dtype) if teacher is not None and cfg.gkd.seq_kd
                     and cfg.model.teacher_fsdp and d.enabled else teacher)
    eos, pad = eos_token_ids(tokenizer), pad_token_id(tokenizer)
    base_generation = read_generation_config(source) if os.path.isdir(source) else None

    train_file = os.path.join(cfg.data.path, cfg.data.train_file)
    examples = load_examples(train_file, tokenizer, max_prompt_tokens=cfg.data.max_prompt_tokens,
                             max_answer_tokens=cfg.data.max_answer_tokens, max_examples=cfg.data.max_examples)
    fingerprint = data_fingerprint(train_file, len(examples))
    micro, accum = cfg.train.layout(d.world_size)
    batcher = Batcher(len(examples), batch_size=cfg.train.batch_size, group_size=cfg.train.micro_batch_size,
                      seed=cfg.seed, method=cfg.method, lmbda=cfg.gkd.lmbda, mixing=cfg.gkd.mixing,
                      shuffle=cfg.data.shuffle, world_size=d.world_size, rank=d.rank, micro_batch_size=micro,
                      lengths=([len(e.prompt_ids) + len(e.answer_ids) for e in examples]
                               if cfg.data.group_by_length else None))
    total = cfg.train.max_steps or cfg.train.epochs * batcher.steps_per_epoch
    optim = torch.optim.AdamW(student.parameters(), lr=cfg.train.lr, betas=cfg.train.betas, eps=cfg.train.eps,
                              weight_decay=cfg.train.weight_decay)
    sched = torch.optim.lr_scheduler.LambdaLR(optim, lambda s: linear_schedule(s, total, cfg.train.warmup_steps))
    start = 0
    if ckpt:
        state = load_trainer_state(ckpt)
        check_data_fingerprint(state.get("data_fingerprint"), fingerprint, allow_change=allow_data_change,
                               checkpoint=ckpt, log=log)
        dd.load_optim_state_dict(student, optim, state["optimizer"], d)
        sched.load_state_dict(state["scheduler"])
        set_rng_state(state["rng"])
        start = int(state["step"])

    metrics_path = os.path.join(cfg.out, "metrics.jsonl")
    if d.is_main:
        print(f"resolved config (world size {d.world_size}, micro-batch {micro} x {accum} accumulation, "
              f"{dtype}, {total} steps):\n{format_config(cfg)}", flush=True)
        write_run_config(os.path.join(cfg.out, "run_config.json"), cfg)
        kept = kept_metrics_lines(metrics_path, start, log) if ckpt else []  # lines past the resumed step go
        atomic_write_text(metrics_path, "".join(kept))
    bar = tqdm(total=total, initial=start, disable=not (d.is_main and cfg.log.tqdm), desc=cfg.method,
               dynamic_ncols=True)
    history, t_run = [], time.perf_counter()
    last_saved = ckpt
    samp = cfg.sampling
    for step in range(start, total):
        t0 = _sync(d.device)
        mbs = batcher.rank_micro_batches(step)

        # ---- rollout ------------------------------------------------------------------------
        sampled: dict[int, tuple[list[int], list[float]]] = {}  # row position -> (ids, sampler logprobs)
        on_rows = [r for mb in mbs for r in mb if r.on_policy]
        kd_rows = [r for mb in mbs for r in mb if not r.on_policy] if cfg.method == "gkd" and cfg.gkd.seq_kd else []
        # every rank takes part in the weight gather when ANY rank has rows to sample
        all_flags = batcher.on_policy(step)
        need_kd = cfg.method == "gkd" and cfg.gkd.seq_kd and not all(all_flags)
        if any(all_flags) or need_kd:
            gen = student
            if infer is not None and any(all_flags):
                if d.enabled:
                    dd.gather_for_inference(student, infer)
                else:
                    with torch.no_grad():
                        for p, q in zip(infer.parameters(), student.parameters()):
                            p.copy_(q)
                gen = infer
            was_training = student.training
            gen.eval()
            jobs = [(gen, on_rows, 0), (teacher_infer, kd_rows, 0x7EAC)]
            if teacher_infer is not teacher and need_kd:
                dd.gather_for_inference(teacher, teacher_infer)
            with torch.inference_mode():
                for model, rows, salt in jobs:
                    if not rows:
                        continue
                    # one batched call; per-row seeds make each row's tokens those of the row alone
                    seed = ([derive_seed(r.seed, salt) for r in rows] if samp.per_example_seed
                            else derive_seed(cfg.seed, 0xB47C, step, d.rank, salt))
                    ro = rollout.generate(model, [list(examples[r.example].prompt_ids) for r in rows],
                                          max_new_tokens=samp.max_new_tokens, temperature=samp.temperature,
                                          top_p=samp.top_p, top_k=samp.top_k, eos_token_ids=eos,
                                          pad_token_id=pad, seed=seed)
                    for b, r in enumerate(rows):
                        m = ro.completion_mask[b]
                        sampled[r.position] = (ro.tokens[b][m].tolist(), ro.logprobs[b][m].tolist())
            student.train(was_training)
        t_rollout = _sync(d.device) - t0

        # ---- token count of the whole optimizer step ---------------------------------------
        batches = []
        for mb in mbs:
            comps = [sampled[r.position][0] if r.position in sampled else list(examples[r.example].answer_ids)
                     for r in mb]
            tokens, attn, comp = collate([list(examples[r.example].prompt_ids) for r in mb], comps, pad)
            lp = torch.zeros(comp.shape, dtype=torch.float32)  # sampler logprobs at their token positions
            on = torch.tensor([r.on_policy for r in mb])
            for b, r in enumerate(mb):
                if r.on_policy:
                    lp[b, comp[b]] = torch.tensor(sampled[r.position][1], dtype=torch.float32)
            supervised = comp if cfg.train.completion_only_loss else attn  # attn: every token after the first
            batches.append({k: v.to(d.device) for k, v in dict(tokens=tokens, attn=attn, mask=supervised[:, 1:],
                                                               lp=lp[:, 1:], on=on).items()})
        counts = torch.tensor([sum(int(b["mask"].sum()) for b in batches), sum(int(b["attn"].sum()) for b in batches),
                               sum(int(b["mask"].any(-1).sum()) for b in batches)], dtype=torch.float64, device=d.device)
        n_valid, n_tokens, n_seqs = (int(x) for x in dd.all_reduce_sum(counts, d).tolist())
        if cfg.train.loss_norm == "global":  # sum over the step's valid tokens / their count
            num_tokens, scale = max(n_valid, 1), float(d.world_size)
        elif cfg.train.loss_norm == "sequence":  # each sequence's token mean / the step's sequence count
            num_tokens, scale = max(n_seqs, 1), float(d.world_size)
        else:  # legacy: TRL's per-micro-batch token mean / accumulation steps
            num_tokens, scale = None, 1.0 / accum

        # ---- per micro-batch: teacher scoring -> loss -> backward ---------------------------
        t_teacher = t_student = 0.0
        acc = torch.zeros(6, dtype=torch.float64, device=d.device)  # loss, kl*n, ent*n, n, gap sum, gap n
        gap_max = torch.zeros((), dtype=torch.float64, device=d.device)
        for i, b in enumerate(batches):
            dd.set_grad_sync(student, i == len(batches) - 1)
            targets, mask = b["tokens"][:, 1:], b["mask"]
            ts = _sync(d.device)
            h_t = w_t = None
            if teacher is not None:
                with torch.no_grad():
                    h_t = teacher.hidden_states(b["tokens"], b["attn"])[:, :-1]  # (B, T-1, K)
                    w_t = teacher.lm_head_weight  # (V, K)
            tt = _sync(d.device)
            t_teacher += tt - ts
            ctx = torch.autocast(d.device.type, dtype=dtype) if use_autocast else contextlib.nullcontext()
            with ctx:
                h_s = student.hidden_states(b["tokens"], b["attn"])[:, :-1]  # (B, T-1, H)
            if use_autocast:  # the final norm returns fp32 under autocast; the loss upcasts its logits itself
                h_s = h_s.to(dtype)
            w_s = student.lm_head_weight.to(h_s.dtype)  # (V, H)
            weights = losses.sequence_weights(mask) if cfg.train.loss_norm == "sequence" else None
            common = dict(num_tokens=num_tokens, chunk_size=cfg.train.chunk_size, weights=weights,
                          return_metrics=True)
            if cfg.method == "sft":
                loss, met = losses.fused_linear_cross_entropy(h_s, w_s, targets, mask, **common)
                kl, ent = 0.0, met["entropy"]
            elif cfg.method == "gkd":
                loss, met = losses.fused_linear_jsd(h_s, w_s, h_t, w_t, mask, beta=cfg.gkd.beta,
                                                    temperature=cfg.gkd.temperature, tokens=targets, **common)
                kl, ent = met["kl_estimate"], met["student_entropy"]
            else:
                loss, met = losses.fused_linear_advantage(
                    h_s, w_s, h_t, w_t, targets, mask, temperature=cfg.rl.logprob_temperature or samp.temperature,
                    **common)
                kl, ent = met["kl_estimate"], met["student_entropy"]
            # before backward: FSDP frees the unsharded weights after it
            on_mask = mask & b["on"][:, None]
            if cfg.log.token_metrics and bool(on_mask.any()):
                trainer_lp = token_logprobs(h_s.detach()[on_mask], w_s.detach(), targets[on_mask],
                                            samp.temperature, cfg.train.chunk_size)
                gap = (trainer_lp.double() - b["lp"][on_mask].double()).abs()
                acc[4] += gap.sum()
                acc[5] += gap.numel()
                gap_max = torch.maximum(gap_max, gap.max())
            (loss * scale).backward()
            n_mb = float(mask.sum())
            acc[:4] += torch.tensor([float(loss.detach()) * (scale / d.world_size if num_tokens is None else 1.0),
                                     float(kl) * n_mb, float(ent) * n_mb, n_mb], dtype=torch.float64,
                                    device=d.device)
            t_student += _sync(d.device) - tt

        # ---- optimizer step: only with a finite loss and gradient norm (the same on every rank) ---
        acc = dd.all_reduce_sum(acc, d)
        if d.enabled:
            torch.distributed.all_reduce(gap_max, op=torch.distributed.ReduceOp.MAX)
        check_finite(step + 1, "loss and backward", "loss", acc[0].item(), cfg.out, last_saved)
        to = _sync(d.device)
        grad_norm = dd.clip_grad_norm(list(student.parameters()), cfg.train.grad_clip, d)
        check_finite(step + 1, "optimizer", "grad_norm", grad_norm, cfg.out, last_saved)
        lr = sched.get_last_lr()[0]
        optim.step()
        sched.step()
        optim.zero_grad(set_to_none=True)
        t_optim = _sync(d.device) - to

        # ---- logging and checkpoints --------------------------------------------------------
        t_step = _sync(d.device) - t0
        done = step + 1
        n = max(acc[3].item(), 1.0)
        rec = {"step": done, "epoch": done / batcher.steps_per_epoch, "loss": acc[0].item(),
               "kl_estimate": acc[1].item() / n, "entropy": acc[2].item() / n,
               "on_policy": sum(batcher.on_policy(step)) / cfg.train.batch_size, "valid_tokens": n_valid,
               "tokens": n_tokens, "tokens_per_s": n_tokens / t_step, "lr": lr, "grad_norm": grad_norm,
               "t_rollout": t_rollout, "t_teacher": t_teacher, "t_student": t_student, "t_optim": t_optim,
               "t_step": t_step,
               "logprob_gap_mean": acc[4].item() / acc[5].item() if acc[5].item() else None,
               "logprob_gap_max": gap_max.item() if acc[5].item() else None}
        history.append(rec)
        bar.update(1)
        if d.is_main:
            with open(metrics_path, "a") as f:
                f.write(json.dumps(rec) + "\n")
            if done % cfg.log.every_steps == 0 or done == total:
                eta = (time.perf_counter() - t_run) / (done - start) * (total - done)
                gap = f" | lp-gap {rec['logprob_gap_mean']:.2e}" if rec["logprob_gap_mean"] is not None else ""
                _log(f"step {done}/{total} | loss {rec['loss']:.4f} | kl {rec['kl_estimate']:.4f} | on-policy "
                     f"{rec['on_policy']:.2f} | tok/s {rec['tokens_per_s']:.0f} | rollout {t_rollout:.2f}s "
                     f"({t_rollout / t_step:.0%}) teacher "
                     f"{t_teacher:.2f}s student {t_student:.2f}s optim {t_optim:.2f}s{gap} | eta "
                     f"{int(eta // 60)}:{int(eta % 60):02d}", d, bar)
        names = []
        if cfg.checkpoint.each_epoch and done % batcher.steps_per_epoch == 0:
            names.append(f"epoch_{done // batcher.steps_per_epoch}")
        if cfg.checkpoint.every_steps and done % cfg.checkpoint.every_steps == 0:
            names.append(f"step_{done}")
        if done == total and not names:
            names.append(f"step_{done}")  # a run that ends mid-epoch still leaves its final state
        if names:
            msd = dd.model_state_dict(student, d)
            osd = dd.optim_state_dict(student, optim, d) if cfg.checkpoint.save_state else None
            if d.is_main:
                tstate = None if osd is None else {"step": done, "epoch": done / batcher.steps_per_epoch,
                                                   "optimizer": osd, "scheduler": sched.state_dict(),
                                                   "rng": rng_state(), "world_size": d.world_size,
                                                   "data_fingerprint": fingerprint}
                for name in names:
                    save_checkpoint(os.path.join(cfg.out, name), model_state=msd, model_config=student.config,
                                    tokenizer=tokenizer, run_config=cfg, trainer_state=tstate,
                                    base_generation=base_generation)
                    _log(f"saved {os.path.join(cfg.out, name)}", d, bar)
            last_saved = os.path.join(cfg.out, names[-1])
            if d.enabled:
                torch.distributed.barrier()
    bar.close()
    return history


def main_entry(cfg: RunConfig, resume: str | None = None, **options) -> list[dict]:
    """``train`` then tear the process group down (what train.py calls)."""
    try:
        return train(cfg, resume=resume, **options)
    finally:
        dd.teardown()

