"""GPU acceptance check: what the first hour on a GPU machine must learn, in one command (docs/benchmarks.md G1-G3).

    python bench/gpu_check.py --out runs/gpu_check             # make gpu-check; ~5-8 min on one H100 / H200
    python bench/gpu_check.py --out /tmp/gc --quick            # CPU: the code paths at toy sizes, seconds
    python bench/gpu_check.py --out DIR --sections G1,G2       # a subset (rerun one section)

Sections, in order; each ends as status "ok", "skipped: <why>" or "failed: <error>" and a short table:
  gpu_tests  ``python -m pytest -q -m gpu tests`` in a subprocess: its summary line and exit code (the
             full output in DIR/gpu_tests.log). Skipped without CUDA (every gpu test would skip).
  G1         the sampler at the Qwen3-1.7B shape (``distill.presets.model_preset("qwen3-1.7b")``, random
             weights, bf16): batch 8, ~600-token ragged prompts, 256 new greedy tokens, through
             ``rollout.generate`` with ``cuda_graph=True`` and ``False``: tokens/s, the decode step ((full -
             prefill-only) / 255) and its memory bandwidth (weight bytes + KV bytes read per step / step
             time) against the device's peak (``KNOWN_PEAKS`` by ``torch.cuda.get_device_name()``; unknown:
             bytes/s only). Next to HF ``generate`` (sdpa) on the same weights, loaded from a saved checkpoint
             directory as bench/eval_generate.py loads it. Without CUDA: the same measurement at the
             tiny-student shape on the CPU for a few tokens (code path only; the GPU figures skipped).
  G2         peak extra memory (``torch.cuda.max_memory_allocated`` over one forward + backward, minus the
             inputs) of ``losses.fused_linear_jsd`` against ``losses.generalized_jsd`` on ``hidden @
             weight.T`` at V = 151,936, bf16, student hidden 2,048, teacher hidden 4,096: at a few hundred
             tokens (both variants, their losses compared) and at G2's own shape, 8 x 1,536 tokens (the fused
             loss against its 3 GB target; the plain one attempted, an out-of-memory recorded as such).
             Without CUDA: skipped, and a tiny fp32 check that the two losses and their gradients agree.
  G3         one GKD step at the paper's shapes on one GPU, random weights: student ``qwen3-1.7b`` (the model
             preset), teacher ``qwen3-8b`` bf16 written as an HF checkpoint directory (with a BPE trained on
             synthetic scenes), synthetic data whose prompts are padded to ~1,024 tokens, 512 new tokens, the
             ``paper_gkd`` config (batch 8 = micro-batch 2 x accumulation 4 on one GPU, every row on-policy
             by default: ``--g3-lmbda``), ``--g3-steps`` steps of the trainer's own phases
             (``distill.trainer.setup`` / ``train_step`` / ``log_step``: ``train`` without its final
             checkpoint). Figures: the phase times each step logs in metrics.jsonl (t_rollout, t_teacher,
             t_student, t_optim, t_step) and the peak memory next to ``distill.dryrun.estimate`` for one
             GPU. Checks the device's memory against that estimate (and the disk) first and skips with the
             reason when the teacher cannot fit. Without CUDA: 1 step at the tiny presets' shapes (so the
             path is tested), the paper-shape figures skipped.
  smoke      ``distill.pipeline.run_pipeline(RECIPES["smoke"], DIR/smoke)`` on the available device (a
             fresh folder each time; ~30 s on a 2-core CPU). Skipped with ``--quick``.

Writes DIR/gpu_check.json (one object: the device, then every section's status and figures) and
DIR/gpu_check.md (a table per section); prints the tables and, last, the JSON on one line.
A section that fails does not stop the others; the exit code is 1 when any section failed.
"""
from __future__ import annotations

import argparse
import dataclasses
import gc
import json
import os
import platform
import re
import shutil
import subprocess
import sys
import time
import traceback

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
# the repository root first: this folder's losses.py would otherwise shadow the ``losses`` package the
# trainer imports; this folder stays on the path for ``_common`` and ``sampler``
sys.path[:] = [ROOT, HERE] + [x for x in sys.path if os.path.abspath(x or ".") not in (ROOT, HERE)]

import torch  # noqa: E402
from _common import print_figures, save_tiny_teacher, sync, synthetic_data_and_tokenizer  # noqa: E402
from sampler import best_times, hf_generate, ragged_prompts  # noqa: E402

SECTIONS = ("gpu_tests", "G1", "G2", "G3", "smoke")
CUDA_ONLY = ("gpu_tests", "G1", "G2", "G3")  # on a CPU these end "skipped: ..." (their stand-ins run)
# Peak memory bandwidth, TB/s, by substrings of torch.cuda.get_device_name() (all must occur):
# H100 SXM is "NVIDIA H100 80GB HBM3" (the PCIe / NVL cards differ and are not listed).
KNOWN_PEAKS = ((("H200",), 4.8), (("H100", "HBM3"), 3.35), (("H100", "SXM"), 3.35), (("A100", "80GB"), 2.0))
GIB = 1024 ** 3


def peak_tbps(name: str):
    return next((peak for keys, peak in KNOWN_PEAKS if all(k in name for k in keys)), None)


def free_cuda() -> None:
    gc.collect()
    if torch.cuda.is_available():
        torch.cuda.synchronize()
        torch.cuda.empty_cache()


def random_model(preset: str, vocab, device, dtype, seed: int):
    """``CausalLM(model_preset(preset, vocab))`` randomly initialised directly on ``device`` in
    ``dtype`` (no fp32 copy of an 8B model on the way)."""
    from distill.model import CausalLM
    from distill.presets import model_preset

    prev = torch.get_default_dtype()
    torch.set_default_dtype(dtype)
    try:
        with torch.device(device):
            model = CausalLM(model_preset(preset, vocab), seed=seed)
    finally:
        torch.set_default_dtype(prev)
    return model.eval().requires_grad_(False)


def fmt(x, spec=".2f", none="-"):
    return none if x is None else format(x, spec)


# ---- gpu_tests ---------------------------------------------------------------------------------
_SUMMARY = re.compile(r"\d+ (passed|failed|skipped|deselected|error|errors|xfailed|xpassed)\b")


def pytest_summary(output: str) -> str:
    """The last line of pytest's output that reports counts ("4 passed, 312 deselected in 9.1s")."""
    lines = [ln.strip().strip("=").strip() for ln in output.splitlines()]
    return next((ln for ln in reversed(lines) if _SUMMARY.search(ln)), lines[-1] if lines else "")


def section_gpu_tests(args, ctx) -> dict:
    if not ctx["cuda"]:
        return {"status": "skipped: no CUDA (torch.cuda.is_available() is False; every gpu-marked test skips)"}
    cmd = [sys.executable, "-m", "pytest", "-q", "-m", "gpu", "tests"]
    log = os.path.join(args.out, "gpu_tests.log")
    try:
        p = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=args.gpu_tests_timeout)
        output, rc = p.stdout + p.stderr, p.returncode
    except subprocess.TimeoutExpired as e:
        output = (e.stdout or b"").decode() if isinstance(e.stdout, bytes) else (e.stdout or "")
        output, rc = output + f"\n(timed out after {args.gpu_tests_timeout} s)", None
    with open(log, "w") as f:
        f.write(output)
    summary = pytest_summary(output)
    res = {"command": " ".join(cmd[1:]), "exit_code": rc, "summary": summary, "log": log,
           "rows": [("pytest -q -m gpu tests", summary, "all pass"), ("exit code", str(rc), "0")]}
    res["status"] = "ok" if rc == 0 else (f"failed: timed out after {args.gpu_tests_timeout} s" if rc is None
                                          else f"failed: exit code {rc}: {summary}")
    return res


# ---- G1: the sampler at the Qwen3-1.7B shape ----------------------------------------------------
def section_g1(args, ctx) -> dict:
    from transformers import AutoModelForCausalLM
    from transformers.utils import logging as hf_logging

    import rollout.sampler as rollout_sampler
    from rollout import generate

    hf_logging.disable_progress_bar()
    cuda = ctx["cuda"]
    if cuda:
        preset, vocab, dtype, B, P, new, repeats = "qwen3-1.7b", None, torch.bfloat16, 8, 600, 256, args.repeats
    else:  # the code path at the tiny-student shape, a few tokens
        preset, vocab, dtype, B, P, new, repeats = "tiny-student", 8192, torch.float32, 8, \
            (96 if args.quick else 600), (6 if args.quick else 16), 1
    device = ctx["device"]
    model = random_model(preset, vocab, device, dtype, seed=0)
    cfg = model.config
    prompts = ragged_prompts(B, P - P // 15, P + P // 15, cfg.vocab_size, seed=0)
    ckpt = os.path.join(args.out, "g1_checkpoint")
    t0 = time.perf_counter()
    model.save_pretrained(ckpt)
    hf = AutoModelForCausalLM.from_pretrained(ckpt, dtype=dtype, attn_implementation="sdpa").to(device).eval()
    t_ckpt = time.perf_counter() - t0
    shutil.rmtree(ckpt, ignore_errors=True)

    outs = {}

    def keep(name, fn):
        def run():
            outs[name] = fn()
        return run

    def ours(n, graph):
        return generate(model, prompts, max_new_tokens=n, temperature=0, cuda_graph=graph)

    fns = {"eager": keep("eager", lambda: ours(new, False)), "prefill": lambda: ours(1, False),
           "hf_sdpa": keep("hf_sdpa", lambda: hf_generate(hf, prompts, new, device))}
    if cuda:
        fns["graph"] = keep("graph", lambda: ours(new, True))
    t = best_times(fns, device, repeats)

    elt = torch.finfo(dtype).bits // 8
    weight_bytes = model.num_parameters() * elt
    if model.lm_head is not None:
        weight_bytes -= model.embed_tokens.weight.numel() * elt  # an untied embedding is gathered, not read
    kv_per_token = 2 * cfg.num_hidden_layers * cfg.num_key_value_heads * cfg.head_dim * elt
    P_pad = max(map(len, prompts))
    step_bytes = weight_bytes + kv_per_token * B * (P_pad + new / 2)  # the cache read at the mean context
    peak = ctx["peak_tbps"]
    res = {"preset": preset, "dtype": str(dtype).replace("torch.", ""), "batch": B, "new_tokens": new,
           "prompt_tokens_min": min(map(len, prompts)), "prompt_tokens_max": P_pad, "vocab": cfg.vocab_size,
           "params": model.num_parameters(), "repeats": repeats, "checkpoint_roundtrip_s": t_ckpt,
           "weight_bytes": weight_bytes, "kv_bytes_per_token": kv_per_token, "prefill_s": t["prefill"],
           "peak_tbps": peak}
    rows = [("model", f"{preset}, {res['params'] / 1e6:,.1f} M params, {res['dtype']}, random weights", ""),
            ("batch x prompt tokens (min-max) x new", f"{B} x {res['prompt_tokens_min']}-{P_pad} x {new}", ""),
            ("prefill alone (1 new token)", f"{1e3 * t['prefill']:.1f} ms", "(info)")]
    variants = (["graph"] if cuda else []) + ["eager"]
    for v in variants:
        step = max(t[v] - t["prefill"], 1e-9) / max(new - 1, 1)
        bw = step_bytes / step
        res[f"{v}_tok_s"], res[f"{v}_step_ms"], res[f"{v}_bytes_per_s"] = B * new / t[v], 1e3 * step, bw
        util = ""
        if peak:
            res[f"{v}_bw_util"] = bw / (peak * 1e12)
            util = f", {100 * res[f'{v}_bw_util']:.0f}% of {peak} TB/s"
        name = f"ours cuda_graph={v == 'graph'}"
        rows.append((f"{name}: tok/s", f"{res[f'{v}_tok_s']:.0f}", ""))
        rows.append((f"{name}: decode step, bandwidth", f"{1e3 * step:.2f} ms, {bw / 1e9:.0f} GB/s{util}",
                     ">= 50% of peak (G1)" if v == "graph" else "(info)"))
    res["hf_sdpa_tok_s"] = B * new / t["hf_sdpa"]
    best = variants[0]
    res["speedup_vs_hf_sdpa"] = res[f"{best}_tok_s"] / res["hf_sdpa_tok_s"]
    rows.append(("HF generate (sdpa): tok/s", f"{res['hf_sdpa_tok_s']:.0f}", ""))
    rows.append((f"speed-up ours ({best}) / HF sdpa", f"{res['speedup_vs_hf_sdpa']:.2f}x",
                 "(info; S2's >= 3x on a GPU is vs HF eager)"))
    pool = getattr(rollout_sampler, "GraphPool", None)  # graphs kept across calls: the timed runs replay them
    if cuda and pool is not None:
        res["graph_captures"] = pool.for_model(model).captures
    ref = outs["hf_sdpa"]
    mine = outs[best].tokens
    res["rows_identical_to_hf"] = int((mine == ref).all(dim=1).sum()) if mine.shape == ref.shape else 0
    rows.append(("greedy rows identical to HF (all new tokens)", f"{res['rows_identical_to_hf']}/{B}",
                 "(info: bf16 rows may part)" if cuda else f"{B}/{B}"))
    if cuda:
        res["status"] = "ok"
    else:
        res["status"] = "skipped: no CUDA: GPU figures not measured; ran the tiny-student CPU stand-in " \
                        f"(fp32, batch {B}, {new} new tokens, cuda_graph=False only)"
        res["standin"] = "ok"
    if not peak and cuda:
        rows.append(("peak bandwidth", f"unknown device {ctx['device_name']!r}: bytes/s only", ""))
    res["rows"] = rows
    return res


# ---- G2: fused-loss memory ----------------------------------------------------------------------
def _loss_inputs(n, v, hs_dim, ht_dim, device, dtype, seed=0):
    g = torch.Generator(device=device).manual_seed(seed)

    def randn(*shape, scale):
        return (torch.randn(*shape, generator=g, device=device) * scale).to(dtype)

    hs = randn(n, hs_dim, scale=hs_dim ** -0.5).requires_grad_(True)
    ws = randn(v, hs_dim, scale=2.0).requires_grad_(True)
    ht, wt = randn(n, ht_dim, scale=ht_dim ** -0.5), randn(v, ht_dim, scale=2.0)
    return hs, ws, ht, wt


def _loss_step(variant, hs, ws, ht, wt, chunk):
    """One forward + backward of the fused or the plain JSD (bench/losses.py's two variants)."""
    from losses import fused_linear_jsd, generalized_jsd

    hs.grad = ws.grad = None
    if variant == "fused":
        loss = fused_linear_jsd(hs, ws, ht, wt, chunk_size=chunk)
    else:
        zs = hs @ ws.T  # (N, V)
        with torch.no_grad():
            zt = ht @ wt.T  # (N, V)
        loss = generalized_jsd(zs, zt)
        del zs, zt
    loss.backward()
    return float(loss.detach())


def _cuda_peak(variant, n, v, hs_dim, ht_dim, dtype, chunk, reps):
    """(peak extra bytes over the inputs, loss, best seconds) of one fwd+bwd; raises OutOfMemoryError."""
    device = torch.device("cuda")
    warm = _loss_inputs(64, 4096, hs_dim, ht_dim, device, dtype)
    _loss_step(variant, *warm, chunk)  # cuBLAS handles and workspaces before the measurement
    del warm
    inputs = _loss_inputs(n, v, hs_dim, ht_dim, device, dtype)
    try:
        free_cuda()
        base = torch.cuda.memory_allocated()
        torch.cuda.reset_peak_memory_stats()
        loss = _loss_step(variant, *inputs, chunk)
        torch.cuda.synchronize()
        peak = torch.cuda.max_memory_allocated() - base
        best = float("inf")
        for _ in range(reps):
            t0 = time.perf_counter()
            _loss_step(variant, *inputs, chunk)
            torch.cuda.synchronize()
            best = min(best, time.perf_counter() - t0)
        return peak, loss, best
    finally:
        del inputs
        free_cuda()


def section_g2(args, ctx) -> dict:
    from losses import default_chunk_size

    V, Hs, Ht = 151936, 2048, 4096
    if not ctx["cuda"]:  # the two losses agree (fp32, tiny shape); memory needs the CUDA allocator
        hs, ws, ht, wt = _loss_inputs(64, 2048, 64, 128, torch.device("cpu"), torch.float32)
        lf = _loss_step("fused", hs, ws, ht, wt, 16)
        gf = hs.grad.clone(), ws.grad.clone()
        lp = _loss_step("plain", hs, ws, ht, wt, 16)
        rel = abs(lf - lp) / abs(lp)
        gerr = max((a - b).abs().max().item() for a, b in zip(gf, (hs.grad, ws.grad)))
        ok = rel <= 1e-5 and gerr <= 1e-5
        return {"status": "skipped: no CUDA (peak memory is torch.cuda.max_memory_allocated; bench/losses.py "
                          "measures the CPU peak); ran the tiny fp32 agreement check",
                "standin": "ok" if ok else f"failed: fused vs plain loss rel diff {rel:.1e}, grad diff {gerr:.1e}",
                "standin_loss_rel_diff": rel, "standin_grad_max_abs_diff": gerr,
                "rows": [("CPU stand-in: 64 tokens, V 2,048, fp32: loss rel diff", f"{rel:.1e}", "<= 1e-5"),
                         ("CPU stand-in: max |grad fused - grad plain|", f"{gerr:.1e}", "<= 1e-5")]}
    dtype, chunk = torch.bfloat16, default_chunk_size(V, "cuda")
    n_small, n_full = args.g2_tokens, 8 * 1536
    res = {"vocab": V, "student_hidden": Hs, "teacher_hidden": Ht, "dtype": "bfloat16", "chunk_size": chunk}
    rows = []
    for case, n in (("small", n_small), ("G2", n_full)):
        fig = {"tokens": n}
        for variant in ("plain", "fused"):
            try:
                peak, loss, secs = _cuda_peak(variant, n, V, Hs, Ht, dtype, chunk, reps=3)
                fig[f"{variant}_peak_extra_gib"], fig[f"{variant}_loss"], fig[f"{variant}_s"] = peak / GIB, loss, secs
            except torch.cuda.OutOfMemoryError as e:
                fig[f"{variant}_oom"] = str(e).splitlines()[0][:200]
                free_cuda()
        if "plain_loss" in fig and "fused_loss" in fig:
            fig["mem_ratio"] = fig["fused_peak_extra_gib"] / fig["plain_peak_extra_gib"]
            fig["time_ratio"] = fig["fused_s"] / fig["plain_s"]
            fig["loss_rel_diff"] = abs(fig["fused_loss"] - fig["plain_loss"]) / abs(fig["plain_loss"])
        res[case] = fig
        plain = (f"{fig['plain_peak_extra_gib']:.2f} GiB, {1e3 * fig['plain_s']:.1f} ms" if "plain_loss" in fig
                 else "out of memory")
        fused = (f"{fig['fused_peak_extra_gib']:.2f} GiB, {1e3 * fig['fused_s']:.1f} ms" if "fused_loss" in fig
                 else "out of memory")
        label = f"{n:,} tokens" + (" (G2: 8 x 1,536)" if case == "G2" else "")
        rows.append((f"{label}: plain peak extra, fwd+bwd time", plain, "(>= 40 GB at G2)" if case == "G2" else ""))
        rows.append((f"{label}: fused peak extra, fwd+bwd time", fused, "<= 3 GB (G2)" if case == "G2" else ""))
        if "mem_ratio" in fig:
            rows.append((f"{label}: fused / plain memory; time; loss rel diff",
                         f"{fig['mem_ratio']:.3f}; {fig['time_ratio']:.2f}; {fig['loss_rel_diff']:.1e}", "(info)"))
    res["G2_fused_peak_ok"] = res["G2"].get("fused_peak_extra_gib", float("inf")) * GIB <= 3e9
    res["status"] = "ok" if "fused_loss" in res["G2"] else "failed: the fused loss ran out of memory at G2's shape"
    res["rows"] = rows
    return res


# ---- G3: one GKD step at the paper's shapes -----------------------------------------------------
def pad_prompts(data: str, tokenizer, target: int) -> list[int]:
    """Lengthen each training record's user message (with text of the other records) until its
    rendered prompt has about ``target`` tokens (never more); returns the prompt lengths."""
    from distill.data import render
    from planning_eval import load_messages
    from planning_eval.layout import split_file
    from planning_eval.loaders import write_jsonl

    fn = split_file(data, "train")
    records = load_messages(fn)
    pool = "\n".join(r["messages"][1]["content"] for r in records)

    def length(msgs):
        return len(tokenizer(render(tokenizer, msgs)[0], add_special_tokens=False)["input_ids"])

    lengths = []
    for i, r in enumerate(records):
        msgs = [dict(m) for m in r["messages"]]
        user = msgs[1]["content"]
        deficit = target - length(msgs)
        hi = 6 * max(deficit, 0) + 256  # characters: more than the deficit's tokens can take
        start = pool[len(pool) * i // len(records):] + "\n"  # each record its own filler
        filler = (start + pool) * (1 + hi // len(start + pool))

        def with_filler(k):
            return [msgs[0], {**msgs[1], "content": user + "\nNotes:\n" + filler[:k]}, *msgs[2:]]

        lo = 0
        if deficit > 0:
            while lo < hi:  # the longest filler whose prompt stays within the target
                mid = (lo + hi + 1) // 2
                lo, hi = (mid, hi) if length(with_filler(mid)) <= target else (lo, mid - 1)
            msgs = with_filler(lo)
        r["messages"] = msgs
        lengths.append(length(msgs))
    write_jsonl(fn, records)
    return lengths


def save_random_teacher(path: str, preset: str, tokenizer, device, dtype, seed: int = 1) -> int:
    """A random ``preset`` built on ``device`` in ``dtype``, saved as an HF checkpoint directory with
    ``tokenizer`` (what ``_common.save_tiny_teacher`` does for the tiny teacher); returns its parameters."""
    from distill.checkpoint import save_checkpoint

    model = random_model(preset, None, device, dtype, seed)
    state = {k: v.cpu() for k, v in model.state_dict().items()}
    n, config = model.num_parameters(), model.config
    del model
    free_cuda()
    save_checkpoint(path, model_state=state, model_config=config, tokenizer=tokenizer, run_config=None)
    return n


def section_g3(args, ctx) -> dict:
    from tqdm import tqdm

    from distill import trainer
    from distill.dryrun import estimate
    from distill.presets import paper_gkd

    cuda = ctx["cuda"]
    if cuda:
        teacher_preset, student_preset, target, new, steps = "qwen3-8b", "qwen3-1.7b", 1024, 512, args.g3_steps
    else:
        teacher_preset, student_preset, steps = "tiny-teacher", "tiny-student", 1
        target, new = (512, 16) if args.quick else (1024, 64)
    work = os.path.join(args.out, "g3")
    shutil.rmtree(work, ignore_errors=True)
    os.makedirs(work)
    data, teacher_dir = os.path.join(work, "data"), os.path.join(work, "teacher")
    base = paper_gkd(student_preset, teacher_preset)
    cfg = dataclasses.replace(
        base, out=os.path.join(work, "run"),
        data=dataclasses.replace(base.data, path=data, max_prompt_tokens=max(base.data.max_prompt_tokens, target)),
        train=dataclasses.replace(base.train, max_steps=steps),
        gkd=dataclasses.replace(base.gkd, lmbda=args.g3_lmbda),
        sampling=dataclasses.replace(base.sampling, max_new_tokens=new),
        checkpoint=dataclasses.replace(base.checkpoint, each_epoch=False, save_state=False),
        log=dataclasses.replace(base.log, tqdm=False))
    est = estimate(cfg, world_size=1, prompt_tokens=target)  # by the presets: before anything is written
    res = {"student": student_preset, "teacher": teacher_preset, "prompt_tokens_target": target,
           "new_tokens": new, "steps": steps, "lmbda": args.g3_lmbda, "batch_size": cfg.train.batch_size,
           "micro_batch": est["micro_batch"], "grad_accum": est["grad_accum"],
           "dryrun_total_gib": est["total_gib"], "dryrun_memory_gib": est["memory_gib"]}
    rows = [("student / teacher", f"{student_preset} / {teacher_preset} (random weights)", ""),
            ("batch = micro x accumulation; new tokens; lambda",
             f"{cfg.train.batch_size} = {est['micro_batch']} x {est['grad_accum']}; {new}; {args.g3_lmbda}", "")]
    if cuda:
        total = ctx["total_memory_gib"]
        if est["total_gib"] + 2.0 > total:
            return {**res, "rows": rows, "status": f"skipped: the run cannot fit: dry-run estimate "
                    f"{est['total_gib']:.1f} GiB + ~2 GiB context > the device's {total:.1f} GiB"}
        need = 2 * est["teacher_params"] + GIB
        free = shutil.disk_usage(work).free
        if free < need:
            return {**res, "rows": rows, "status": f"skipped: the teacher checkpoint needs {need / GIB:.1f} GiB of "
                    f"disk, {free / GIB:.1f} GiB free at {work}"}

    t0 = time.perf_counter()
    n_train = cfg.train.batch_size * steps
    tok = synthetic_data_and_tokenizer(data, n_train, 2, vocab_size=1024, max_objects=4 if args.quick else 32)
    lengths = pad_prompts(data, tok, target)
    if cuda:
        res["teacher_params"] = save_random_teacher(teacher_dir, teacher_preset, tok, ctx["device"], torch.bfloat16)
    else:
        save_tiny_teacher(teacher_dir, tok, cfg)
    res["setup_s"] = time.perf_counter() - t0
    res.update(prompt_tokens_min=min(lengths), prompt_tokens_mean=sum(lengths) / len(lengths),
               prompt_tokens_max=max(lengths))
    cfg = dataclasses.replace(cfg, model=dataclasses.replace(cfg.model, teacher=teacher_dir))
    free_cuda()
    if cuda:
        torch.cuda.reset_peak_memory_stats()
    est = estimate(cfg, world_size=1, prompt_tokens=round(res["prompt_tokens_mean"]))  # the written checkpoints
    res.update(dryrun_total_gib=est["total_gib"], dryrun_memory_gib=est["memory_gib"],
               student_params=est["student_params"], teacher_params=est["teacher_params"])
    t0 = time.perf_counter()
    run = trainer.setup(cfg)
    res["trainer_setup_s"] = time.perf_counter() - t0
    bar, t_run = tqdm(total=run.total, disable=True), time.perf_counter()
    for step in range(run.start, run.total):  # ``trainer.train`` minus its final checkpoint
        trainer.log_step(run, trainer.train_step(run, step), bar, t_run)
    if cuda:
        torch.cuda.synchronize()
        res["peak_allocated_gib"] = torch.cuda.max_memory_allocated() / GIB
        res["peak_reserved_gib"] = torch.cuda.max_memory_reserved() / GIB
    res["precision"] = str(run.dtype).replace("torch.", "")
    res["sampling_cuda_graph"] = getattr(cfg.sampling, "cuda_graph", None)  # None: on for CUDA
    del run
    free_cuda()
    with open(cfg.out + "/metrics.jsonl") as f:
        history = [json.loads(line) for line in f if line.strip()]
    phases = ("t_rollout", "t_teacher", "t_student", "t_optim", "t_step")
    res["steps_logged"] = [{k: r[k] for k in ("step", "loss", "on_policy", "tokens", "tokens_per_s", *phases)}
                           for r in history]
    rows.append(("prompt tokens (min / mean / max)",
                 f"{res['prompt_tokens_min']} / {res['prompt_tokens_mean']:.0f} / {res['prompt_tokens_max']}", ""))
    for r in history:
        rows.append((f"step {r['step']}{' (warm-up)' if r['step'] == 1 and len(history) > 1 else ''}: "
                     "rollout / teacher / student / optim / step s",
                     " / ".join(f"{r[k]:.2f}" for k in phases) + f" (rollout {r['t_rollout'] / r['t_step']:.0%})",
                     "(8 x H200 G3: step <= 1.0 s)" if cuda else ""))
    if cuda:
        rows.append(("peak memory allocated (reserved) vs dry-run estimate, 1 GPU",
                     f"{res['peak_allocated_gib']:.1f} ({res['peak_reserved_gib']:.1f}) GiB vs "
                     f"{est['total_gib']:.1f} GiB", "(info)"))
    else:
        rows.append(("dry-run estimate at these shapes, 1 GPU", f"{est['total_gib']:.3f} GiB", "(info)"))
    if not args.keep_checkpoints:
        shutil.rmtree(teacher_dir, ignore_errors=True)
    res["rows"] = rows
    if cuda:
        res["status"] = "ok"
    else:
        res["status"] = "skipped: no CUDA: paper-shape figures not measured; ran 1 GKD step at the tiny presets' " \
                        "shapes (fp32)"
        res["standin"] = "ok"
    return res


# ---- smoke ---------------------------------------------------------------------------------------
def section_smoke(args, ctx) -> dict:
    if args.quick:
        return {"status": "skipped: --quick"}
    from distill.pipeline import RECIPES, run_pipeline

    out = os.path.join(args.out, "smoke")
    shutil.rmtree(out, ignore_errors=True)  # a fresh run: the pipeline would reuse finished stages
    report = run_pipeline(RECIPES["smoke"], out)
    rows, res = [], {"out": out, "stage_seconds": report.get("stage_seconds", {})}
    for r in report.get("rows", []):
        avg = ((r.get("stp3") or {}).get("l2") or {}).get("avg")  # None: no frame parsed (smoke models are toys)
        name = r["name"] + ("" if r.get("seed") is None else f" (seed {r['seed']})")
        res.setdefault("rows_l2", {})[name] = avg
        rows.append((f"{name}: test ST-P3 avg L2; format errors", f"{fmt(avg, '.3f')}; "
                     f"{fmt(r.get('format_error_rate'), '.0%')}", "(runs; not a result)"))
    rows.append(("stages (total s)", f"{len(res['stage_seconds'])} ({sum(res['stage_seconds'].values()):.0f} s)",
                 "every stage"))
    res["report"] = os.path.join(out, "report.md")
    res["status"] = "ok" if os.path.isfile(res["report"]) else "failed: no report.md"
    res["rows"] = rows
    return res


# ---- driver --------------------------------------------------------------------------------------
RUNNERS = {"gpu_tests": section_gpu_tests, "G1": section_g1, "G2": section_g2, "G3": section_g3,
           "smoke": section_smoke}


def device_info() -> dict:
    cuda = torch.cuda.is_available()
    info = {"cuda": cuda, "torch": torch.__version__, "python": platform.python_version(),
            "threads": torch.get_num_threads(), "cpu": platform.processor() or platform.machine()}
    if cuda:
        props = torch.cuda.get_device_properties(0)
        info.update(device_name=torch.cuda.get_device_name(0), total_memory_gib=props.total_memory / GIB,
                    cuda_version=torch.version.cuda, device_count=torch.cuda.device_count())
    else:
        info["device_name"] = "cpu"
    return info


def write_markdown(path: str, result: dict) -> None:
    d = result["device"]
    lines = [f"# GPU check: {d['device_name']}", "",
             f"{result['date']}, torch {d['torch']}"
             + (f", CUDA {d['cuda_version']}, {d['total_memory_gib']:.0f} GiB" if d["cuda"] else ", no CUDA")
             + f", peak memory bandwidth {fmt(d.get('peak_tbps'), 'g', 'unknown')}"
             + (" TB/s; " if d.get("peak_tbps") else "; ")
             + f"{result['seconds']:.0f} s in all{' (--quick)' if result['quick'] else ''}.", ""]
    for name, sec in result["sections"].items():
        lines += [f"## {name}: {sec['status']} ({sec.get('seconds', 0):.1f} s)", ""]
        if sec.get("rows"):
            lines += ["| figure | value | target |", "|---|---|---|"]
            lines += [f"| {a} | {b} | {c} |" for a, b, c in sec["rows"]]
            lines.append("")
    with open(path, "w") as f:
        f.write("\n".join(lines))


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--out", default="runs/gpu_check")
    p.add_argument("--quick", action="store_true", help="toy CPU stand-ins and no smoke pipeline (the test)")
    p.add_argument("--sections", default=",".join(SECTIONS), help=f"comma list of {', '.join(SECTIONS)}")
    p.add_argument("--repeats", type=int, default=3, help="G1 timed rounds on a GPU (best reported)")
    p.add_argument("--g2-tokens", type=int, default=512, help="G2 tokens of the plain-vs-fused comparison")
    p.add_argument("--g3-steps", type=int, default=2, help="G3 GKD steps on a GPU (the first warms up)")
    p.add_argument("--g3-lmbda", type=float, default=1.0, help="G3 on-policy share (1: every row sampled)")
    p.add_argument("--gpu-tests-timeout", type=int, default=180)
    p.add_argument("--peak-tbps", type=float, default=None, help="peak memory bandwidth of an unlisted device")
    p.add_argument("--keep-checkpoints", action="store_true", help="keep G3's teacher checkpoint directory")
    p.add_argument("--budget-s", type=float, default=480.0,
                   help="skip the sections not yet started once this many seconds are spent")
    args = p.parse_args(argv)
    wanted = [s.strip() for s in args.sections.split(",") if s.strip()]
    unknown = sorted(set(wanted) - set(SECTIONS))
    if unknown:
        p.error(f"unknown sections {unknown} (known: {list(SECTIONS)})")
    args.out = os.path.abspath(args.out)
    os.makedirs(args.out, exist_ok=True)

    info = device_info()
    info["peak_tbps"] = args.peak_tbps or (peak_tbps(info["device_name"]) if info["cuda"] else None)
    ctx = {"cuda": info["cuda"], "device": torch.device("cuda" if info["cuda"] else "cpu"),
           "device_name": info["device_name"], "total_memory_gib": info.get("total_memory_gib"),
           "peak_tbps": info["peak_tbps"]}
    result = {"bench": "gpu_check", "date": time.strftime("%Y-%m-%d %H:%M:%S"), "quick": args.quick,
              "out": args.out, "device": info, "sections": {}}
    t_start = time.perf_counter()
    for name in SECTIONS:
        if name not in wanted:
            sec = {"status": "skipped: not in --sections"}
        elif time.perf_counter() - t_start > args.budget_s:
            sec = {"status": f"skipped: the time budget (--budget-s {args.budget_s:.0f}) is spent"}
        else:
            print(f"\n=== gpu_check: {name} ===", flush=True)
            t0 = time.perf_counter()
            try:
                sec = RUNNERS[name](args, ctx)
            except Exception as e:  # one failing section must not hide the others' figures
                sec = {"status": f"failed: {type(e).__name__}: {str(e).splitlines()[0] if str(e) else ''}"[:500],
                       "traceback": traceback.format_exc()[-4000:]}
            sec["seconds"] = time.perf_counter() - t0
            free_cuda()
        result["sections"][name] = sec
    sync(ctx["device"])
    result["seconds"] = time.perf_counter() - t_start
    result["ok"] = not any(s["status"].startswith("failed") or s.get("standin", "ok") != "ok"
                           for s in result["sections"].values())

    with open(os.path.join(args.out, "gpu_check.json"), "w") as f:
        json.dump(result, f, indent=1, default=str)
        f.write("\n")
    write_markdown(os.path.join(args.out, "gpu_check.md"), result)
    print(f"\ngpu check: {info['device_name']}, torch {info['torch']}, {result['seconds']:.0f} s; "
          f"{args.out}/gpu_check.md")
    for name, sec in result["sections"].items():
        print()
        title = f"{name}: {sec['status']} ({sec.get('seconds', 0):.1f} s)"
        if sec.get("rows"):
            print_figures(title, sec["rows"], 44)
        else:
            print(title)
    print(json.dumps(result, default=str))
    return result


if __name__ == "__main__":
    sys.exit(0 if main()["ok"] else 1)
