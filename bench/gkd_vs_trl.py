"""GKD step vs TRL's ``GKDTrainer`` (optional: TRL is a peer here, never a dependency of the library).

    OMP_WAIT_POLICY=PASSIVE python bench/gkd_vs_trl.py [--steps 5] [--rounds 2] [--threads 2] [--overlap]

T1's setting: the same tiny teacher and student directories (random ``tiny-teacher`` /
``tiny-student`` at the synthetic data's tokenizer, saved once with ``distill.training.checkpoint.save_checkpoint``),
64 synthetic examples, lambda 1 (every micro-batch on-policy), beta 0.5, temperature 0.9, 128 new
tokens, global batch 4 = 2 x 2 micro-batches, fp32, ``--threads`` threads. Each run is a fresh
process (``--child ours|trl``), the two alternated for ``--rounds`` rounds; a run's figure is its
mean wall time per optimizer step after the first (warm-up). Ours: ``distill.training.trainer.train``'s
``t_step``; TRL: the time between consecutive ``on_step_end`` callbacks (HF Trainer generates before
``on_step_begin``, so that is the interval that holds the whole step), with gradient checkpointing
off like ours (TRL's config defaults it on, and with it ``generate`` runs without a KV cache:
~14.5 s per 128-token micro-batch here instead of ~2.7 s). Both see the examples in
file order (no shuffle; TRL through a sequential sampler) and the same pre-tokenised rows (our
``distill.training.data.load_examples``: prompt ids, answer ids). A last pair of runs at lambda 0 (the
dataset's answers, no sampling) checks that the first step's losses agree. ``--overlap`` adds a third
run per round, ours with ``train.overlap_teacher_prompts=true`` (off by default: it changes the
teacher's floats by reduction order; distill/training/teacher_prompts.py).

Without TRL (``import trl`` fails) it prints a SKIP line for the TRL side and times ours alone.
Prints a table, then one JSON line.
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time

import _common  # also puts the repository root on sys.path

STEPS, NEW_TOKENS, BETA, TEMPERATURE, LR = 5, 128, 0.5, 0.9, 1e-3


def trl_available() -> bool:
    try:
        import trl  # noqa: F401
        from trl.experimental.gkd import GKDConfig, GKDTrainer  # noqa: F401
    except Exception:  # ImportError, or a TRL without GKDTrainer
        return False
    return True


def build(work: str, num_train: int) -> None:
    """Synthetic data, tokenizer, and the teacher and student directories, under ``work``."""
    from distill.qwen3.model import CausalLM
    from distill.qwen3.tokenizer import model_vocab_size
    from distill.training.checkpoint import save_checkpoint
    from distill.training.presets import model_preset, tiny

    data = os.path.join(work, "data")
    tok = _common.synthetic_data_and_tokenizer(data, num_train, 4)
    cfg = tiny("gkd")
    _common.save_tiny_teacher(os.path.join(work, "teacher"), tok, cfg, seed=1)
    student = CausalLM(model_preset("tiny-student", model_vocab_size(tok)), seed=2)
    save_checkpoint(os.path.join(work, "student"), model_state=student.state_dict(), model_config=student.config,
                    tokenizer=tok, run_config=cfg)


def examples(work: str):
    from distill.qwen3.tokenizer import load_tokenizer
    from distill.training.data import load_examples
    from distill.training.presets import tiny

    cfg = tiny("gkd")
    tok = load_tokenizer(os.path.join(work, "student"))
    return load_examples(os.path.join(work, "data", cfg.data.train_file), tok,
                         max_prompt_tokens=cfg.data.max_prompt_tokens, max_answer_tokens=cfg.data.max_answer_tokens)


def child_ours(work: str, lmbda: float, steps: int, overlap: bool = False) -> dict:
    import dataclasses

    from distill.training.presets import tiny
    from distill.training.trainer import train

    cfg = tiny("gkd", student=os.path.join(work, "student"), teacher=os.path.join(work, "teacher"))
    cfg = dataclasses.replace(
        cfg, out=os.path.join(work, f"ours_{os.getpid()}"),
        data=dataclasses.replace(cfg.data, path=os.path.join(work, "data"), shuffle=False),
        train=dataclasses.replace(cfg.train, batch_size=4, micro_batch_size=2, max_steps=steps, lr=LR,
                                  overlap_teacher_prompts=overlap),
        gkd=dataclasses.replace(cfg.gkd, lmbda=lmbda, beta=BETA),
        sampling=dataclasses.replace(cfg.sampling, temperature=TEMPERATURE, max_new_tokens=NEW_TOKENS),
        checkpoint=dataclasses.replace(cfg.checkpoint, each_epoch=False, save_state=False),
        log=dataclasses.replace(cfg.log, tqdm=False, every_steps=10**6))
    hist = train(cfg)
    return {"step_s": [r["t_step"] for r in hist], "rollout_s": [r["t_rollout"] for r in hist],
            "first_loss": hist[0]["loss"]}


def child_trl(work: str, lmbda: float, steps: int) -> dict:
    import datasets
    import torch
    from torch.utils.data import SequentialSampler
    from transformers import AutoModelForCausalLM, TrainerCallback
    from transformers.utils import logging as hf_logging
    from trl.experimental.gkd import GKDConfig, GKDTrainer

    from distill.qwen3.tokenizer import load_tokenizer

    hf_logging.set_verbosity_error()
    tok = load_tokenizer(os.path.join(work, "student"))
    rows = [{"input_ids": list(e.prompt_ids) + list(e.answer_ids),
             "completion_mask": [0] * len(e.prompt_ids) + [1] * len(e.answer_ids), "prompt": "-"}
            for e in examples(work)]
    student = AutoModelForCausalLM.from_pretrained(os.path.join(work, "student"), dtype=torch.float32,
                                                   trust_remote_code=False)
    teacher = AutoModelForCausalLM.from_pretrained(os.path.join(work, "teacher"), dtype=torch.float32,
                                                   trust_remote_code=False)
    args = GKDConfig(output_dir=os.path.join(work, f"trl_{os.getpid()}"), per_device_train_batch_size=2,
                     gradient_accumulation_steps=2, learning_rate=LR, lr_scheduler_type="linear", warmup_steps=0,
                     weight_decay=0.0, max_grad_norm=1.0, max_steps=steps, lmbda=lmbda, beta=BETA,
                     temperature=TEMPERATURE, max_new_tokens=NEW_TOKENS, max_length=4096, logging_steps=1,
                     save_strategy="no", report_to="none", use_cpu=True, seed=42, data_seed=42,
                     dataloader_num_workers=0, disable_tqdm=True, bf16=False, fp16=False,
                     gradient_checkpointing=False)  # TRL's default (True) also turns the KV cache off in generate

    class Sequential(GKDTrainer):
        def _get_train_sampler(self, *args, **kwargs):
            return SequentialSampler(self.train_dataset)

    marks = []

    class Timer(TrainerCallback):
        def on_train_begin(self, *a, **k):
            marks.append(time.perf_counter())

        def on_step_end(self, *a, **k):
            marks.append(time.perf_counter())

    trainer = Sequential(model=student, teacher_model=teacher, args=args,
                         train_dataset=datasets.Dataset.from_list(rows), processing_class=tok, callbacks=[Timer()])
    trainer.train()
    losses = [r["loss"] for r in trainer.state.log_history if "loss" in r]
    return {"step_s": [b - a for a, b in zip(marks, marks[1:])], "first_loss": losses[0]}


def run_child(kind: str, work: str, lmbda: float, steps: int, threads: int) -> dict:
    env = dict(os.environ, OMP_NUM_THREADS=str(threads), MKL_NUM_THREADS=str(threads),
               OMP_WAIT_POLICY=os.environ.get("OMP_WAIT_POLICY", "PASSIVE"), TRL_EXPERIMENTAL_SILENCE="1",
               TOKENIZERS_PARALLELISM="false")
    cmd = [sys.executable, os.path.abspath(__file__), "--child", kind, "--work", work, "--lmbda", str(lmbda),
           "--steps", str(steps), "--threads", str(threads)]
    out = subprocess.run(cmd, env=env, capture_output=True, text=True)
    if out.returncode != 0:
        raise RuntimeError(f"{kind} run failed:\n{out.stdout[-3000:]}\n{out.stderr[-3000:]}")
    return json.loads(out.stdout.strip().splitlines()[-1])


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--steps", type=int, default=STEPS, help="optimizer steps per run (the first is a warm-up)")
    ap.add_argument("--rounds", type=int, default=2, help="alternated (ours, TRL) pairs")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--num-train", type=int, default=64)
    ap.add_argument("--work", default=None, help="reuse a built folder (default: a new temporary one)")
    ap.add_argument("--overlap", action="store_true", help="also time ours with train.overlap_teacher_prompts")
    ap.add_argument("--child", choices=["ours", "ours+overlap", "trl"], help=argparse.SUPPRESS)
    ap.add_argument("--lmbda", type=float, default=1.0, help=argparse.SUPPRESS)
    args = ap.parse_args()

    if args.child:
        import torch

        torch.set_num_threads(args.threads)
        if args.child == "trl":
            out = child_trl(args.work, args.lmbda, args.steps)
        else:
            out = child_ours(args.work, args.lmbda, args.steps, overlap=args.child == "ours+overlap")
        print(json.dumps(out))
        return

    work = args.work or tempfile.mkdtemp(prefix="bench_gkd_trl_")
    if not os.path.isdir(os.path.join(work, "student")):
        build(work, args.num_train)
    has_trl = trl_available()
    if not has_trl:
        print("SKIP TRL: `import trl` (trl.experimental.gkd.GKDTrainer) failed; timing ours alone. "
              "Install the peer with `pip install trl` to compare.")
    kinds = ["ours"] + (["ours+overlap"] if args.overlap else []) + (["trl"] if has_trl else [])
    runs = {k: [] for k in kinds}
    for _ in range(args.rounds):
        for k in kinds:
            r = run_child(k, work, 1.0, args.steps, args.threads)
            runs[k].append(statistics.mean(r["step_s"][1:]))
            if k != "trl":
                runs.setdefault(f"{k}_rollout", []).append(statistics.mean(r["rollout_s"][1:]))
    res = {"bench": "gkd_vs_trl", "threads": args.threads, "steps": args.steps, "rounds": args.rounds,
           "omp_wait_policy": os.environ.get("OMP_WAIT_POLICY", "PASSIVE"), "trl": has_trl,
           "ours_step_s": runs["ours"], "ours_rollout_s": runs["ours_rollout"]}
    rows = [("ours: s/step per run (rollout)", ", ".join(f"{a:.3f} ({b:.3f})" for a, b in
                                                         zip(runs["ours"], runs["ours_rollout"])), "")]
    if args.overlap:
        res["overlap_step_s"], res["overlap_rollout_s"] = runs["ours+overlap"], runs["ours+overlap_rollout"]
        rows.append(("ours+overlap: s/step per run (rollout)", ", ".join(
            f"{a:.3f} ({b:.3f})" for a, b in zip(runs["ours+overlap"], runs["ours+overlap_rollout"])), ""))
    if has_trl:
        import trl

        res["trl_version"], res["trl_step_s"] = trl.__version__, runs["trl"]
        res["ratios"] = [t / o for o, t in zip(runs["ours"], runs["trl"])]
        rows.append((f"TRL {trl.__version__}: s/step per run", ", ".join(f"{t:.3f}" for t in runs["trl"]), ""))
        rows.append(("TRL / ours per round", ", ".join(f"{x:.2f}x" for x in res["ratios"]), ">= 5x"))
        if args.overlap:
            res["overlap_ratios"] = [t / o for o, t in zip(runs["ours+overlap"], runs["trl"])]
            rows.append(("TRL / ours+overlap per round", ", ".join(f"{x:.2f}x" for x in res["overlap_ratios"]),
                         ">= 5x"))
        a, b = run_child("ours", work, 0.0, 1, args.threads), run_child("trl", work, 0.0, 1, args.threads)
        res["lambda0_first_loss_ours"], res["lambda0_first_loss_trl"] = a["first_loss"], b["first_loss"]
        res["lambda0_abs_diff"] = abs(a["first_loss"] - b["first_loss"])
        rows.append(("lambda 0: first-step loss ours / TRL", f"{a['first_loss']:.8f} / {b['first_loss']:.8f} "
                     f"(|diff| {res['lambda0_abs_diff']:.1e})", "agree"))
    _common.print_figures(f"GKD step vs TRL GKDTrainer: tiny-student from tiny-teacher, {args.num_train} examples, "
                          f"lambda 1, beta {BETA}, T {TEMPERATURE}, {NEW_TOKENS} new tokens, batch 4 = 2 x 2, fp32, "
                          f"{args.threads} threads, {args.steps} steps per run", rows, 44)
    print(json.dumps({k: ([round(x, 4) for x in v] if isinstance(v, list) else v) for k, v in res.items()}))


if __name__ == "__main__":
    main()
