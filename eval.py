"""Evaluation entry point (GPT-Driver nuScenes planning protocol).

  python eval.py score    --pred PRED.pkl --gt DIR/gt --out metrics.json
  python eval.py score    --baseline constant_velocity --data DIR --out metrics.json
  python eval.py compare  --pred teacher=T.pkl --pred gkd=G.pkl --gt DIR/gt [--out rows.json]
  python eval.py generate --checkpoint CKPT --data DIR --split val --out DIR [--max-new-tokens 512]
  python eval.py figure   --data DIR (--token TOKEN | --auto turn) --pred NAME=PRED.pkl ... --out fig.png
  python eval.py closed-loop (--checkpoint CKPT | --baseline NAME) --episodes N --out DIR

Every pickle (predictions, cached_nuscenes_info.pkl, the gt/ files) is read by a restricted unpickler
that admits only numpy arrays and builtin containers: a pickle referring to anything else (a function,
a class of some package) is refused, naming the file and the global, and nothing in it runs.
"""
from __future__ import annotations

import argparse
import json

from planning_eval.baselines import BASELINES
from planning_eval.closed_loop import PLANNERS
from planning_eval.commands import compare_command, figure_command, score_command
from planning_eval.figures import FRAME_KINDS


def _generate(args):
    # the model side (torch) lives in distill, imported only here: score / compare / figure stay numpy-only
    from distill.evaluation.evaluate import main as evaluate_main

    return evaluate_main(checkpoint=args.checkpoint, data=args.data, split=args.split, out=args.out,
                         max_new_tokens=args.max_new_tokens, batch_size=args.batch_size, limit=args.limit,
                         device=args.device, cuda_graph=args.cuda_graph, draft=args.draft, draft_k=args.draft_k)


def _score(args):
    return score_command(pred=args.pred, baseline=args.baseline, data=args.data, gt=args.gt, out=args.out,
                         name=args.name, collision_method=args.collision_method)


def _compare(args):
    return compare_command(pred=args.pred, data=args.data, gt=args.gt, out=args.out,
                           collision_method=args.collision_method)


def _closed_loop(args):
    from distill.evaluation.closed_loop import closed_loop  # the model planner (torch), as in _generate

    result = closed_loop(out=args.out, checkpoint=args.checkpoint, baseline=args.baseline, episodes=args.episodes,
                         seed=args.seed, duration=args.duration, replan_every=args.replan_every,
                         max_new_tokens=args.max_new_tokens, batch_size=args.batch_size, device=args.device,
                         draft=args.draft, draft_k=args.draft_k)
    agg = result["aggregate"]
    keys = ("collision_rate", "progress", "final_displacement_m", "max_lateral_deviation_m", "comfortable_rate",
            "parse_failure_rate")
    print("| " + " | ".join(keys) + " |\n|" + "---|" * len(keys))
    print("| " + " | ".join("-" if agg[k] is None else f"{agg[k]:.3f}" for k in keys) + " |")
    print(json.dumps({k: agg[k] for k in keys}))
    return result


def _figure(args):
    return figure_command(data=args.data, out=args.out, token=args.token, auto=args.auto, pred=args.pred,
                          split=args.split)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="eval.py", description=__doc__.split("\n")[0])
    sub = p.add_subparsers(dest="command", required=True)
    methods = ("box_overlap", "occupancy_vehicle", "occupancy_vehicle_pedestrian")

    s = sub.add_parser("score", help="score a prediction pickle (or a baseline) against eval_share ground truth")
    src = s.add_mutually_exclusive_group(required=True)
    src.add_argument("--pred", help="prediction pickle {token or token_trajectory: (6,2) array; also (1,6,2), "
                     "(12,), or (7,2) / (1,7,2) with t=0 first}; read with a restricted unpickler that admits "
                     "only numpy arrays and builtin containers (anything else is refused and nothing in the "
                     "file runs); a key matching no ground-truth frame, a frame under both spellings or an "
                     "array of another shape is an error")
    src.add_argument("--baseline", choices=sorted(BASELINES))
    s.add_argument("--data", help="dataset folder (records for --baseline; DIR/gt when --gt is absent)")
    s.add_argument("--gt", help="eval_share gt/ folder")
    s.add_argument("--out", help="metrics JSON to write")
    s.add_argument("--name", help="row name in the table")
    s.add_argument("--collision-method", choices=methods)
    s.set_defaults(handler="score")

    c = sub.add_parser("compare", help="score several prediction pickles on the same frames")
    c.add_argument("--pred", action="append", required=True, metavar="NAME=PRED.pkl",
                   help="prediction pickle (as for score: numpy arrays and builtin containers only)")
    c.add_argument("--data")
    c.add_argument("--gt")
    c.add_argument("--out")
    c.add_argument("--collision-method", choices=methods)
    c.set_defaults(handler="compare")

    g = sub.add_parser("generate", help="greedy answers of a checkpoint on a split (distill.evaluation.evaluate)")
    g.add_argument("--checkpoint", required=True)
    g.add_argument("--data", required=True)
    g.add_argument("--split", default="val")
    g.add_argument("--out", required=True)
    g.add_argument("--max-new-tokens", type=int, default=512)
    g.add_argument("--batch-size", type=int, default=16)
    g.add_argument("--limit", type=int, default=None)
    g.add_argument("--device", default=None, help="cuda / cpu (default: cuda when available)")
    g.add_argument("--cuda-graph", action=argparse.BooleanOptionalAction, default=None,
                   help="replay the decode step as CUDA graphs (default: on when the device is CUDA)")
    g.add_argument("--draft", default=None, metavar="CKPT",
                   help="a checkpoint of the same tokenizer that drafts tokens for --checkpoint to check "
                        "(speculative decoding: the same answers, with the acceptance figures)")
    g.add_argument("--draft-k", type=int, default=4, help="draft tokens per target forward (with --draft)")
    g.set_defaults(handler="generate")

    f = sub.add_parser("figure", help="qualitative plot of one frame: GT vs each model")
    f.add_argument("--data", required=True)
    which = f.add_mutually_exclusive_group(required=True)
    which.add_argument("--token")
    which.add_argument("--auto", choices=FRAME_KINDS, help="pick a hard frame of this kind")
    f.add_argument("--split", default="val", help="split searched by --auto")
    f.add_argument("--pred", action="append", default=[], metavar="NAME=PRED.pkl",
                   help="prediction pickle (as for score: numpy arrays and builtin containers only)")
    f.add_argument("--out", required=True)
    f.set_defaults(handler="figure")

    cl = sub.add_parser("closed-loop", help="drive synthetic episodes with a checkpoint or a baseline "
                                            "(planning_eval.closed_loop): collisions, progress, drift, comfort")
    who = cl.add_mutually_exclusive_group(required=True)
    who.add_argument("--checkpoint")
    who.add_argument("--baseline", choices=sorted(PLANNERS), help="expert is the expert's replay")
    cl.add_argument("--episodes", type=int, default=32)
    cl.add_argument("--seed", type=int, default=0, help="seed of planning_eval.synthetic.generate_episodes")
    cl.add_argument("--duration", type=float, default=8.0, help="seconds driven per episode")
    cl.add_argument("--replan-every", type=float, default=1.0, help="seconds between planner calls (x 0.1 s)")
    cl.add_argument("--max-new-tokens", type=int, default=512)
    cl.add_argument("--batch-size", type=int, default=16)
    cl.add_argument("--device", default=None, help="cuda / cpu (default: cuda when available)")
    cl.add_argument("--draft", default=None, metavar="CKPT",
                    help="with --checkpoint: a checkpoint of the same tokenizer drafting for it (the same plans)")
    cl.add_argument("--draft-k", type=int, default=4, help="draft tokens per target forward (with --draft)")
    cl.add_argument("--out", required=True, help="folder for closed_loop.json and closed_loop.png")
    cl.set_defaults(handler="closed_loop")
    return p


def main(argv=None):
    """Parse ``argv`` and run the subcommand; the packages take its options as keyword arguments."""
    args = build_parser().parse_args(argv)
    handlers = {"generate": _generate, "score": _score, "compare": _compare, "figure": _figure,
                "closed_loop": _closed_loop}
    return handlers[args.handler](args)


if __name__ == "__main__":
    main()
