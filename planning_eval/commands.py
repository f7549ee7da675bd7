"""The ``eval.py`` subcommands that need only ``planning_eval``: score, compare, figure.

Each takes the parsed ``argparse.Namespace`` that ``eval.py`` builds (the argument names are
listed in each function) and returns the metrics dict it wrote or printed. ``generate`` lives in
``distill.evaluate`` (it needs a model).

Inputs are checked before anything is scored (``loaders`` and ``metrics`` docstrings): every pickle
is read by the restricted unpickler (numpy arrays and builtin containers only; anything else is an
``UnsafePickleError`` naming the file and the global); a prediction pickle with a wrongly shaped
array, a frame under both spellings or a key matching no ground-truth frame, and a ground truth with
a NaN, inf or bad shape, are ``DataFormatError``s naming the file and the first few keys. The JSON
written with ``--out`` is strict (no NaN / inf; undefined values are null).
"""
from __future__ import annotations

import json
from pathlib import Path

from . import baselines
from .figures import pick_frame, plot_frame
from .loaders import boxes_from_record, load_ground_truth, load_info, load_predictions, load_split, stack_boxes, write_json
from .metrics import format_table, score


def _gt_dir(args) -> Path:
    if getattr(args, "gt", None):
        return Path(args.gt)
    if getattr(args, "data", None):
        return Path(args.data) / "gt"
    raise ValueError("--gt DIR (or --data DIR, whose gt/ is used) is required")


def _named_preds(items) -> list[tuple[str, str]]:
    out = []
    for item in items or []:
        name, sep, path = item.partition("=")
        if not sep or not name or not path:
            raise ValueError(f"--pred expects NAME=PATH, got {item!r}")
        out.append((name, path))
    return out


def _predictions(args, tokens) -> tuple[str, dict, str]:
    """(row name, predictions, source named in errors) of --baseline or --pred."""
    if args.baseline:
        if not args.data:
            raise ValueError("--baseline needs --data DIR (for cached_nuscenes_info.pkl)")
        records = load_info(Path(args.data) / "cached_nuscenes_info.pkl")
        preds = baselines.predict(args.baseline, records, [t for t in tokens if t in records])
        return args.baseline, preds, f"--baseline {args.baseline}"
    if not args.pred:
        raise ValueError("one of --pred PRED.pkl or --baseline NAME is required")
    return Path(args.pred).stem, load_predictions(args.pred), str(args.pred)


def _ground_truth(args):
    """The gt folder; without object_boxes.pkl, boxes come from the records of --data when given."""
    gt = load_ground_truth(_gt_dir(args))
    source = "object_boxes.pkl" if gt.boxes is not None else None
    info = Path(args.data) / "cached_nuscenes_info.pkl" if getattr(args, "data", None) else None
    if gt.boxes is None and info is not None and info.is_file():
        records = load_info(info)
        if all(t in records for t in gt.tokens):
            gt.boxes, gt.box_valid = stack_boxes([boxes_from_record(records[t]) for t in gt.tokens])
            source = "records (current box + agent futures, yaw held fixed)"
    return gt, source


def score_command(args) -> dict:
    """args: pred | baseline (+ data), gt or data, out, name, collision_method."""
    gt, box_source = _ground_truth(args)
    name, preds, source = _predictions(args, gt.tokens)
    metrics = score(preds, gt, source=source)
    metrics["box_source"] = box_source
    metrics["name"] = args.name or name
    metrics["source"] = str(args.pred or f"baseline:{args.baseline}")
    if args.out:
        write_json(args.out, metrics, indent=2)
    print(format_table({metrics["name"]: metrics}, collision_method=args.collision_method))
    return metrics


def compare_command(args) -> dict:
    """args: pred (list of NAME=PATH), gt or data, out, collision_method. Same frames for every row."""
    gt, _ = _ground_truth(args)
    rows = {name: score(load_predictions(path), gt, source=path) for name, path in _named_preds(args.pred)}
    if not rows:
        raise ValueError("--pred NAME=PATH is required at least once")
    if args.out:
        write_json(args.out, rows, indent=2)
    print(format_table(rows, collision_method=args.collision_method))
    return rows


def figure_command(args) -> dict:
    """args: data, token | auto, pred (list of NAME=PATH), split, out."""
    records = load_info(Path(args.data) / "cached_nuscenes_info.pkl")
    preds = {name: load_predictions(path) for name, path in _named_preds(args.pred)}
    token = args.token
    if token is None:
        if not args.auto:
            raise ValueError("one of --token TOKEN or --auto KIND is required")
        split = load_split(Path(args.data) / "split.json")
        if args.split not in split:
            raise ValueError(f"--split {args.split!r} not in split.json ({sorted(split)})")
        token = pick_frame(records, args.auto, split[args.split], preds)
    if token not in records:
        raise ValueError(f"--token {token} not in {Path(args.data) / 'cached_nuscenes_info.pkl'}")
    scores = plot_frame(records[token], {n: p.get(token) for n, p in preds.items()}, args.out, title=f"token {token}")
    result = {"token": token, "ade": scores, "out": str(args.out)}
    print(json.dumps(result))
    return result
