"""E1: scoring 5,119 synthetic frames (L2, occupancy collision in both grids, box overlap) on the
CPU, target < 5 s; plus the synthetic generator's throughput (frames/s, with and without the
occupancy grids). Prints a short table and, last, one JSON line.

  python bench/metrics.py [--frames 5119] [--seed 0] [--repeats 3]
"""
from __future__ import annotations

import argparse
import json
import platform
import time

from planning_eval import baselines, synthetic
from planning_eval.metrics import format_table, score


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--frames", type=int, default=5119)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--repeats", type=int, default=3)
    a = p.parse_args()

    t0 = time.perf_counter()
    frames = synthetic.generate_frames(a.frames, a.seed)
    t_gen = time.perf_counter() - t0
    t0 = time.perf_counter()
    gt = synthetic.ground_truth(frames)
    t_grid = time.perf_counter() - t0
    preds = baselines.predict("constant_velocity", frames.records, gt.tokens)

    times = []
    for _ in range(a.repeats):
        t0 = time.perf_counter()
        metrics = score(preds, gt)
        times.append(time.perf_counter() - t0)
    t_score = min(times)
    print(format_table({"constant_velocity": metrics}))
    print("| E1 | value |")
    print("|---|---|")
    print(f"| frames | {a.frames} |")
    print(f"| score() time, best of {a.repeats} (L2 + 2 occupancy grids + box overlap) "
          f"| {t_score:.3f} s (target < 5 s) |")
    print(f"| generator: records + boxes | {a.frames / t_gen:,.0f} frames/s |")
    print(f"| generator: occupancy grids (7 steps x 2 styles) | {a.frames / t_grid:,.0f} frames/s |")
    print(f"| generator: total | {a.frames / (t_gen + t_grid):,.0f} frames/s |")
    print(json.dumps({
        "bench": "E1", "frames": a.frames, "score_s": round(t_score, 4), "target_s": 5.0, "pass": t_score < 5.0,
        "gen_records_fps": round(a.frames / t_gen, 1), "gen_grids_fps": round(a.frames / t_grid, 1),
        "gen_total_fps": round(a.frames / (t_gen + t_grid), 1),
        "cv_stp3_l2_avg": round(metrics["stp3"]["l2"]["avg"], 4),
        "cv_stp3_col_box_avg": round(metrics["stp3"]["collision"]["box_overlap"]["avg"], 4),
        "machine": platform.processor() or platform.machine(),
    }))


if __name__ == "__main__":
    main()
