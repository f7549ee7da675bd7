"""Train a planner: ``python train.py --method METHOD --config PRESET --data DIR --model PRESET_OR_CKPT
[--teacher CKPT] --out RUN [--resume DIR] [--section.field=value ...]`` (also under torchrun).

``--dry-run [--world-size N | --nnodes N --nproc-per-node P]`` builds the configured models on the meta
device and prints parameter counts, the FSDP layout (with ``--dist.replicate``: hybrid sharding) and a
per-GPU memory estimate (docs/memory_plan.md), without weights or a GPU. Launching: docs/launch.md.

Outputs: ``RUN/epoch_<k>/`` (and ``RUN/step_<n>/``) HF model directories with the tokenizer,
``run_config.json`` and the resume state; ``RUN/metrics.jsonl``. See docs/training.md.
"""
import argparse
import dataclasses
import sys

from distill.training import methods
from distill.training.config import apply_overrides, describe
from distill.training.distributed import check_replicate
from distill.training.dryrun import dry_run, launch_layout
from distill.training.presets import RUN_PRESETS, build_preset
from distill.training.trainer import main_entry


def parse_args(argv=None):
    if argv is not None and "--help-config" in argv or argv is None and "--help-config" in sys.argv[1:]:
        print(describe())
        raise SystemExit(0)

    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                epilog="Any --section.field=value overrides a config field; --help-config lists "
                                       "them all with their defaults and meaning (distill/training/config.py).")
    p.add_argument("--method", required=True, help="; ".join(f"{m.name}: {m.doc}" for m in methods.METHODS.values()))
    p.add_argument("--config", default="tiny", help=f"run preset: {list(RUN_PRESETS)}")
    p.add_argument("--data", default=None, help="directory with train.json (planning_eval.synthetic layout)")
    p.add_argument("--model", required=True, help="student: model preset name or HF model directory")
    p.add_argument("--teacher", default=None,
                   help=f"teacher checkpoint directory ({', '.join(methods.names(lambda m: m.needs_teacher))})")
    p.add_argument("--out", default=None, help="run directory")
    p.add_argument("--resume", default=None, help="checkpoint (or run) directory to continue")
    p.add_argument("--overwrite", action="store_true",
                   help="start over in an --out that holds a run: its checkpoints and metrics are removed (logged)")
    p.add_argument("--allow-data-change", action="store_true",
                   help="--resume although the training file changed since the checkpoint was written")
    p.add_argument("--dry-run", action="store_true", help="print parameters, FSDP layout and memory; train nothing")
    p.add_argument("--world-size", type=int, default=None, help="GPUs the dry run plans for (default 8: one node)")
    p.add_argument("--nnodes", type=int, default=1, help="nodes the dry run plans for (world: nnodes x nproc-per-node)")
    p.add_argument("--nproc-per-node", "--nproc_per_node", type=int, default=None,
                   help="GPUs per node the dry run plans for (default 8, or --world-size / --nnodes)")
    args, overrides = p.parse_known_args(argv)
    if args.method not in methods.METHODS:
        p.error(f"unknown method {args.method!r}: expected one of {methods.names()}")
    if not args.dry_run and (args.data is None or args.out is None):
        p.error("--data and --out are required (except with --dry-run)")
    try:
        cfg = build_preset(args.config, args.method, student=args.model, teacher=args.teacher)
        cfg = dataclasses.replace(cfg, out=args.out or "", data=dataclasses.replace(cfg.data, path=args.data or ""))
        cfg = apply_overrides(cfg, overrides)
        if args.dry_run:
            args.world_size, args.nnodes = launch_layout(args.world_size, args.nnodes, args.nproc_per_node)
            check_replicate(cfg.dist.replicate, args.world_size)
    except ValueError as e:
        p.error(str(e))
    return cfg, args


def main(argv=None):
    cfg, args = parse_args(argv)
    if args.dry_run:
        try:
            return dry_run(cfg, world_size=args.world_size, nnodes=args.nnodes)
        except ValueError as e:  # a layout the config refuses (e.g. a batch that does not split over the ranks)
            raise SystemExit(f"train.py --dry-run: {e}") from None
    return main_entry(cfg, resume=args.resume, overwrite=args.overwrite, allow_data_change=args.allow_data_change)


if __name__ == "__main__":
    main(sys.argv[1:])
