"""Closed-loop benchmark: episodes per second of ``planning_eval.closed_loop``
for a tiny checkpoint and for the baselines, and the share of the time spent in the simulator.

    python bench/closed_loop.py                                   # CPU: 16 episodes of 8 s, re-plan every 1 s
    python bench/closed_loop.py --episodes 32 --max-new-tokens 512 --device cuda

Setup (in a temporary folder): 256 synthetic frames (``planning_eval.synthetic``) to train a byte-level BPE
on (``distill.qwen3.tokenizer.train_tokenizer``, the miniature's ``decimal`` number split), and a randomly
initialised ``--model`` preset (``tiny-teacher``, the miniature's teacher, ~0.9 M parameters) at its
vocabulary, saved with the tokenizer; ``distill.evaluation.closed_loop.ModelPlanner`` loads it as ``eval.py
closed-loop --checkpoint`` does (greedy, one batched ``rollout.generate`` per tick for all episodes).
A random model rarely writes a parsable trajectory, so it decodes the full ``--max-new-tokens`` at every
tick (the fallback then drives): the cost of a planner that writes answers that long.

Planners: the checkpoint, constant velocity (``planning_eval.baselines``) and the expert's replay, on
the same ``generate_episodes(--episodes, --seed)``. Per planner: episodes/s of the whole evaluation
(simulation + metrics), and its split: the planner calls (``ClosedLoopRun.planner_s``), the simulator
(the rest of ``run_closed_loop``: frame records, prompt rendering, tracking, fallback) and the metrics
(``evaluate``: collisions, progress, comfort, open-loop scores). Best of ``--repeats`` (the checkpoint:
one run, after a one-tick warm-up). Prints a table, then one JSON line.
"""
from __future__ import annotations

import argparse
import json
import os
import tempfile
import time

import torch
from _common import print_figures, tokenizer_for  # also puts the repository root on sys.path

from distill.evaluation.closed_loop import ModelPlanner
from distill.qwen3.model import CausalLM
from distill.qwen3.tokenizer import model_vocab_size, save_tokenizer
from distill.training.presets import model_preset
from planning_eval import closed_loop as sim
from planning_eval.synthetic import generate_episodes, write_dataset


def build_checkpoint(root: str, model: str, seed: int) -> str:
    data, ckpt = os.path.join(root, "data"), os.path.join(root, "ckpt")
    write_dataset(data, 256, 16, seed)
    tok = tokenizer_for(data, 1024, numbers="decimal")
    CausalLM(model_preset(model, model_vocab_size(tok)), seed=seed).save_pretrained(ckpt)
    save_tokenizer(tok, ckpt)
    return ckpt


def timed(planner, episodes, replan_every: float) -> dict:
    t0 = time.perf_counter()
    run = sim.run_closed_loop(planner, episodes, replan_every=replan_every)
    t1 = time.perf_counter()
    out = sim.evaluate(run)
    total = time.perf_counter() - t0
    return {"total_s": total, "planner_s": run.planner_s, "simulator_s": (t1 - t0) - run.planner_s,
            "metrics_s": total - (t1 - t0), "episodes_per_s": len(episodes) / total, "ticks": len(run.tick_steps),
            "parse_failure_rate": out["aggregate"]["parse_failure_rate"]}


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--episodes", type=int, default=16)
    ap.add_argument("--duration", type=float, default=8.0)
    ap.add_argument("--replan-every", type=float, default=1.0)
    ap.add_argument("--max-new-tokens", type=int, default=160, help="the miniature's answers are 100-170 tokens")
    ap.add_argument("--batch-size", type=int, default=16)
    ap.add_argument("--model", default="tiny-teacher", help="a model preset (distill.training.presets), random weights")
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--repeats", type=int, default=3, help="runs of each baseline (best kept)")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()

    t0 = time.perf_counter()
    episodes = generate_episodes(args.episodes, args.seed, duration=args.duration)
    gen_s = time.perf_counter() - t0
    res = {"bench": "closed_loop", "device": torch.cuda.get_device_name(0) if args.device == "cuda" else "cpu",
           "threads": torch.get_num_threads(), "episodes": args.episodes, "duration_s": args.duration,
           "replan_every_s": args.replan_every, "max_new_tokens": args.max_new_tokens, "model": args.model,
           "generate_episodes_s": gen_s, "objects_per_episode": sum(len(e.names) for e in episodes) / len(episodes)}
    results = {}
    for name in ("constant_velocity", "expert"):
        planner = sim.PLANNERS[name]()
        results[name] = min((timed(planner, episodes, args.replan_every) for _ in range(args.repeats)),
                            key=lambda r: r["total_s"])
    with tempfile.TemporaryDirectory(prefix="bench_closed_loop_") as root:
        ckpt = build_checkpoint(root, args.model, args.seed)
        planner = ModelPlanner(ckpt, max_new_tokens=args.max_new_tokens, batch_size=args.batch_size,
                               device=args.device)
        res["model_parameters"] = planner.model.num_parameters()
        planner([sim.prompt_messages(sim.frame_record(ep, ep.ego_xy, ep.ego_yaw, ep.ego_speed, ep.i0)[0])
                 for ep in episodes[: args.batch_size]])  # warm-up
        results["checkpoint"] = timed(planner, episodes, args.replan_every)
    rows = [("episodes x ticks (objects / episode)", f"{args.episodes} x {results['expert']['ticks']} "
             f"({res['objects_per_episode']:.0f})", ""),
            ("generate_episodes", f"{gen_s:.2f} s", "")]
    for name, r in results.items():
        for k, v in r.items():
            res[f"{name}_{k}"] = v
        share = r["simulator_s"] / r["total_s"]
        res[f"{name}_simulator_share"] = share
        res[f"{name}_planner_share"] = r["planner_s"] / r["total_s"]
        rows.append((f"{name}: episodes/s", f"{r['episodes_per_s']:.2f} ({r['total_s']:.2f} s)", ""))
        rows.append(("  planner / simulator / metrics s", f"{r['planner_s']:.2f} / {r['simulator_s']:.2f} / "
                     f"{r['metrics_s']:.2f}", ""))
        rows.append(("  simulator share", f"{100 * share:.1f}%", "small for a model" if name == "checkpoint"
                     else "(planner is free)"))
    res["simulator_ms_per_episode_tick"] = 1000 * results["constant_velocity"]["simulator_s"] / (
        args.episodes * results["constant_velocity"]["ticks"])
    rows.append(("simulator ms per episode-tick (constant velocity)", f"{res['simulator_ms_per_episode_tick']:.2f}",
                 ""))
    print_figures(f"closed-loop benchmark: {res['device']}, threads {res['threads']}, {args.episodes} episodes of "
                  f"{args.duration:g} s, re-plan {args.replan_every:g} s, {args.model} "
                  f"({res['model_parameters']:,} parameters), {args.max_new_tokens} new tokens", rows, 26)
    print(json.dumps({k: (round(v, 4) if isinstance(v, float) else v) for k, v in res.items()}))


if __name__ == "__main__":
    main()
