"""FL: the learnable floor of the synthetic world on the miniature's test split.

Constant velocity, the prompt's physics (``planning_eval.baselines.prompt_physics``) and the
floor's estimate (``planning_eval.floor.knn_floor``: the physics plus the mean residual of the k
nearest of N fresh generator frames, by what the prompt prints of the ego) for several N and k,
scored with ``planning_eval.metrics.score`` (ST-P3 and UniAD average L2). The estimate is an upper
bound of the floor that falls with N; the miniature's report states the estimate of its recipe
(``floor_draws``, ``floor_k``).
"""
from __future__ import annotations

import argparse
import json
import tempfile
import time

import _common  # noqa: F401  (puts the repository root on sys.path)

from planning_eval import baselines, layout, load_ground_truth, load_info, load_messages, synthetic
from planning_eval.floor import knn_floor
from planning_eval.metrics import score


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--draws", default="50000,200000,1000000")
    ap.add_argument("--ks", default="8,32,128")
    ap.add_argument("--num-train", type=int, default=2000, help="the mini recipe's split sizes and seed")
    ap.add_argument("--num-val", type=int, default=128)
    ap.add_argument("--num-test", type=int, default=256)
    ap.add_argument("--max-objects", type=int, default=12)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as d:
        synthetic.write_dataset(d, args.num_train, args.num_val, args.seed, num_test=args.num_test,
                                max_objects=args.max_objects)
        tokens = [r["token"] for r in load_messages(layout.split_file(d, "test"))]
        records = load_info(layout.info_file(d))
        gt = load_ground_truth(layout.gt_dir(d, "test", must_exist=True), tokens=tokens)
    rows = []

    def add(name, preds, seconds, **extra):
        m = score(preds, gt, tokens=tokens)
        rows.append({"planner": name, "stp3_l2_avg": m["stp3"]["l2"]["avg"], "uniad_l2_avg": m["uniad"]["l2"]["avg"],
                     "seconds": seconds, **extra})

    for name in ("constant_velocity", "prompt_physics"):
        t0 = time.perf_counter()
        add(name, baselines.predict(name, records, tokens), time.perf_counter() - t0)
    for draws in (int(x) for x in args.draws.split(",")):
        for k in (int(x) for x in args.ks.split(",")):
            t0 = time.perf_counter()
            add(f"floor N={draws:,} k={k}", knn_floor(records, tokens, draws=draws, k=k), time.perf_counter() - t0,
                draws=draws, k=k)
    print(f"FL: the learnable floor on the test split ({len(tokens)} frames, seed {args.seed})")
    print(f"{'planner':<28} {'ST-P3 L2':>9} {'UniAD L2':>9} {'seconds':>8}")
    for r in rows:
        print(f"{r['planner']:<28} {r['stp3_l2_avg']:>9.4f} {r['uniad_l2_avg']:>9.4f} {r['seconds']:>8.1f}")
    print(json.dumps({"bench": "floor", "rows": [{k: (round(v, 4) if isinstance(v, float) else v)
                                                 for k, v in r.items()} for r in rows]}))


if __name__ == "__main__":
    main()
