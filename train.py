"""Train a planner: ``python train.py --method {sft,gkd,rl} --config PRESET --data DIR --model PRESET_OR_CKPT
[--teacher CKPT] --out RUN [--resume DIR] [--section.field=value ...]`` (also under torchrun).

Outputs: ``RUN/epoch_<k>/`` (and ``RUN/step_<n>/``) HF model directories with the tokenizer,
``run_config.json`` and the resume state; ``RUN/metrics.jsonl``. See distill/trainer.py.
"""
import argparse
import dataclasses
import sys


def parse_args(argv=None):
    from distill.config import METHODS, apply_overrides
    from distill.presets import RUN_PRESETS, build_preset

    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                epilog="Any --section.field=value overrides a config field (see distill/config.py).")
    p.add_argument("--method", required=True, help=f"one of {list(METHODS)}")
    p.add_argument("--config", default="tiny", help=f"run preset: {list(RUN_PRESETS)}")
    p.add_argument("--data", required=True, help="directory with train.json (planning_eval.synthetic layout)")
    p.add_argument("--model", required=True, help="student: model preset name or HF model directory")
    p.add_argument("--teacher", default=None, help="teacher checkpoint directory (gkd, rl)")
    p.add_argument("--out", required=True, help="run directory")
    p.add_argument("--resume", default=None, help="checkpoint (or run) directory to continue")
    args, overrides = p.parse_known_args(argv)
    if args.method not in METHODS:
        p.error(f"unknown method {args.method!r}: expected one of {list(METHODS)}")
    try:
        cfg = build_preset(args.config, args.method, student=args.model, teacher=args.teacher)
        cfg = dataclasses.replace(cfg, out=args.out, data=dataclasses.replace(cfg.data, path=args.data))
        cfg = apply_overrides(cfg, overrides)
    except ValueError as e:
        p.error(str(e))
    return cfg, args.resume


def main(argv=None):
    from distill.trainer import main_entry

    cfg, resume = parse_args(argv)
    main_entry(cfg, resume=resume)


if __name__ == "__main__":
    main(sys.argv[1:])
