"""The ``eval.py`` subcommands that need only ``planning_eval``: score, compare, figure.

Each takes keyword arguments named after ``eval.py``'s options (``--collision-method`` is
``collision_method``; only ``eval.py`` parses the command line) and returns the metrics dict it
wrote or printed. ``generate`` lives in ``distill.evaluation.evaluate`` (it needs a model). Data folder paths
come from ``planning_eval.layout`` (``--data DIR`` scores against ``DIR/gt``, the val ground truth).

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

from . import baselines, layout
from .figures import pick_frame, plot_frame
from .loaders import (
    boxes_from_record,
    load_ground_truth,
    load_info,
    load_predictions,
    load_split,
    stack_boxes,
    write_json,
)
from .metrics import format_table, score

__all__ = ["score_command", "compare_command", "figure_command"]


def _gt_dir(gt, data) -> Path:
    if gt:
        return Path(gt)
    if data:
        return layout.gt_dir(data, layout.VAL_SPLIT)
    raise ValueError("--gt DIR (or --data DIR, whose gt/ is used) is required")


def _named_preds(items) -> list[tuple[str, str]]:
    out = []
    for item in items or []:
        name, sep, path = item.partition("=")
        if not sep or not name or not path:
            raise ValueError(f"--pred expects NAME=PATH, got {item!r}")
        out.append((name, path))
    return out


def _predictions(pred, baseline, data, tokens) -> tuple[str, dict, str]:
    """(row name, predictions, source named in errors) of --baseline or --pred."""
    if baseline:
        if not data:
            raise ValueError(f"--baseline needs --data DIR (for {layout.INFO_FILE})")
        records = load_info(layout.info_file(data))
        preds = baselines.predict(baseline, records, [t for t in tokens if t in records])
        return baseline, preds, f"--baseline {baseline}"
    if not pred:
        raise ValueError("one of --pred PRED.pkl or --baseline NAME is required")
    return Path(pred).stem, load_predictions(pred), str(pred)


def _ground_truth(gt_path, data):
    """The gt folder; without object_boxes.pkl, boxes come from the records of --data when given."""
    gt = load_ground_truth(_gt_dir(gt_path, data))
    source = "object_boxes.pkl" if gt.boxes is not None else None
    info = layout.info_file(data) if data else None
    if gt.boxes is None and info is not None and info.is_file():
        records = load_info(info)
        if all(t in records for t in gt.tokens):
            gt.boxes, gt.box_valid = stack_boxes([boxes_from_record(records[t]) for t in gt.tokens])
            source = "records (current box + agent futures, yaw held fixed)"
    return gt, source


def score_command(*, pred=None, baseline=None, data=None, gt=None, out=None, name=None,
                  collision_method=None) -> dict:
    """``eval.py score``: one of ``pred`` (a prediction pickle) or ``baseline`` (a name of
    ``planning_eval.baselines.BASELINES``, with ``data``); ground truth from ``gt``, else
    ``data``'s val folder; ``out``: metrics JSON to write; ``name``: the table row."""
    truth, box_source = _ground_truth(gt, data)
    row, preds, source = _predictions(pred, baseline, data, truth.tokens)
    metrics = score(preds, truth, source=source)
    metrics["box_source"] = box_source
    metrics["name"] = name or row
    metrics["source"] = str(pred or f"baseline:{baseline}")
    if out:
        write_json(out, metrics, indent=2)
    print(format_table({metrics["name"]: metrics}, collision_method=collision_method))
    return metrics


def compare_command(*, pred, data=None, gt=None, out=None, collision_method=None) -> dict:
    """``eval.py compare``: ``pred`` a list of ``NAME=PATH`` prediction pickles, scored on the same
    frames of ``gt`` (else ``data``'s val folder); ``out``: the rows as JSON."""
    truth, _ = _ground_truth(gt, data)
    rows = {row: score(load_predictions(path), truth, source=path) for row, path in _named_preds(pred)}
    if not rows:
        raise ValueError("--pred NAME=PATH is required at least once")
    if out:
        write_json(out, rows, indent=2)
    print(format_table(rows, collision_method=collision_method))
    return rows


def figure_command(*, data, out, token=None, auto=None, pred=(), split=layout.VAL_SPLIT) -> dict:
    """``eval.py figure``: one frame of ``data`` (``token``, or the hardest frame of kind ``auto``
    among ``split``'s tokens) with every ``NAME=PATH`` of ``pred``, drawn to ``out``."""
    info = layout.info_file(data)
    records = load_info(info)
    preds = {row: load_predictions(path) for row, path in _named_preds(pred)}
    if token is None:
        if not auto:
            raise ValueError("one of --token TOKEN or --auto KIND is required")
        splits = load_split(layout.splits_file(data))
        if split not in splits:
            raise ValueError(f"--split {split!r} not in {layout.SPLITS_FILE} ({sorted(splits)})")
        token = pick_frame(records, auto, splits[split], preds)
    if token not in records:
        raise ValueError(f"--token {token} not in {info}")
    scores = plot_frame(records[token], {n: p.get(token) for n, p in preds.items()}, out, title=f"token {token}")
    result = {"token": token, "ade": scores, "out": str(out)}
    print(json.dumps(result))
    return result
