"""D4: time GKD steps of the tiny preset and print the phase breakdown (docs/benchmarks.md D4).

    OMP_NUM_THREADS=2 python bench/train_step.py [--steps 3] [--max-new-tokens 160] [--lmbda 1.0] [--batched-rollout]
                                                 [--rollout-threads N | none] [--overlap-teacher-prompts]

Builds synthetic data (planning_eval.synthetic), a tiny-teacher checkpoint (random init, with the
tokenizer trained on the data) and runs ``distill.training.trainer.train`` for ``--steps`` GKD steps of the
tiny preset (tiny-student, batch 4 = 2 x 2, T=0.9), on-policy share ``--lmbda`` (1.0: every micro-batch
is sampled, the step that D4 times), the rollouts at ``--rollout-threads`` intra-op threads (default:
the preset's ``sampling.rollout_threads``, 1; ``none``: the process's), with
``--overlap-teacher-prompts`` the teacher's prompts scored during the rollout
(``train.overlap_teacher_prompts``). Prints a table of the mean seconds per phase (rollout, teacher
scoring, student forward+backward, optimizer) over the steps after the first (warm-up), their
shares of the step, and last one JSON line with the figures.
"""
import argparse
import dataclasses
import json
import os
import platform
import statistics
import tempfile

import _common  # also puts the repository root on sys.path


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--steps", type=int, default=3)
    p.add_argument("--max-new-tokens", type=int, default=160)
    p.add_argument("--lmbda", type=float, default=1.0)
    p.add_argument("--num-train", type=int, default=32)
    p.add_argument("--batched-rollout", action="store_true",
                   help="one seed per (step, rank) call (sampling.per_example_seed=false) instead of one per row")
    p.add_argument("--rollout-threads", default=None,
                   help="sampling.rollout_threads: an int, or none for the process's (default: the preset's)")
    p.add_argument("--overlap-teacher-prompts", action="store_true", help="train.overlap_teacher_prompts=true")
    args = p.parse_args(argv)

    import torch

    from distill.training.presets import tiny
    from distill.training.trainer import train

    work = tempfile.mkdtemp(prefix="bench_train_step_")
    data = os.path.join(work, "data")
    tok = _common.synthetic_data_and_tokenizer(data, args.num_train, 4)
    cfg = tiny("gkd")
    rollout_threads = (cfg.sampling.rollout_threads if args.rollout_threads is None
                       else None if args.rollout_threads == "none" else int(args.rollout_threads))
    _common.save_tiny_teacher(os.path.join(work, "teacher"), tok, cfg)
    cfg = dataclasses.replace(
        cfg, out=os.path.join(work, "run"),
        model=dataclasses.replace(cfg.model, teacher=os.path.join(work, "teacher")),
        data=dataclasses.replace(cfg.data, path=data),
        train=dataclasses.replace(cfg.train, max_steps=args.steps + 1,
                                  overlap_teacher_prompts=args.overlap_teacher_prompts),
        gkd=dataclasses.replace(cfg.gkd, lmbda=args.lmbda),
        sampling=dataclasses.replace(cfg.sampling, max_new_tokens=args.max_new_tokens,
                                     per_example_seed=not args.batched_rollout, rollout_threads=rollout_threads),
        checkpoint=dataclasses.replace(cfg.checkpoint, each_epoch=False, save_state=False),
        log=dataclasses.replace(cfg.log, tqdm=False))
    history = train(cfg)[1:]  # the first step warms up

    phases = [("rollout", "t_rollout"), ("teacher", "t_teacher"), ("student fwd+bwd", "t_student"),
              ("optimizer", "t_optim")]
    step = statistics.mean(r["t_step"] for r in history)
    means = {k: statistics.mean(r[k] for r in history) for _, k in phases}
    device = "cuda" if torch.cuda.is_available() else f"cpu ({platform.processor() or platform.machine()}, " \
             f"{torch.get_num_threads()} threads, rollouts at {rollout_threads or 'the same'})"
    print(f"\nD4: tiny GKD step (batch {cfg.train.batch_size} = {cfg.train.micro_batch_size} x "
          f"{cfg.train.batch_size // cfg.train.micro_batch_size}, lambda {args.lmbda}, {args.max_new_tokens} new "
          f"tokens, {'one-seed' if args.batched_rollout else 'per-row seeded'} rollouts), mean of {len(history)} steps "
          f"on {device}")
    print("| phase | s/step | share |\n|---|---|---|")
    for name, k in phases:
        print(f"| {name} | {means[k]:.3f} | {means[k] / step:.1%} |")
    print(f"| step | {step:.3f} | 100% |")
    print(json.dumps({"bench": "train_step", "device": device, "steps": len(history),
                      "rollout_mode": "one_seed" if args.batched_rollout else "per_row_seeds",
                      "rollout_threads": rollout_threads, "overlap_teacher_prompts": args.overlap_teacher_prompts,
                      "omp_wait_policy": os.environ.get("OMP_WAIT_POLICY", "unset"),
                      "t_step": round(step, 4),
                      **{k: round(v, 4) for k, v in means.items()},
                      "rollout_share": round(means["t_rollout"] / step, 4),
                      "on_policy": statistics.mean(r["on_policy"] for r in history),
                      "tokens_per_s": round(statistics.mean(r["tokens_per_s"] for r in history), 1)}))


if __name__ == "__main__":
    main()
