"""The data folder's layout: one place that names its files (no I/O beyond an existence check).

A data folder ``DATA`` (written by ``planning_eval.synthetic`` or ``planning_eval.prepare``) holds:

  * ``DATA/cached_nuscenes_info.pkl`` (``INFO_FILE``, ``info_file(DATA)``): token -> record;
  * ``DATA/split.json`` (``SPLITS_FILE``, ``splits_file(DATA)``): split name -> tokens;
  * ``DATA/<split>.json`` (``split_file(DATA, split)``): the split's fine-tuning JSONL, one
    ``{"token", "messages"}`` per line;
  * the eval_share ground truth of a split (``gt_dir(DATA, split)``), by one rule: ``DATA/gt`` for
    ``val`` (GPT-Driver's own name for it) and ``DATA/gt_<split>`` for any other split
    (``planning_eval.synthetic`` writes ``gt_test`` for ``test``).

Every reader and writer of the folder (planning_eval, distill, bench) builds its paths here.
A split name must be a plain name (no path separator, not ``.`` / ``..``): anything else is a
``ValueError``. Imports the standard library only.
"""
from __future__ import annotations

import os
from pathlib import Path

__all__ = ["INFO_FILE", "SPLITS_FILE", "VAL_SPLIT", "info_file", "splits_file", "split_file", "gt_dir"]

INFO_FILE = "cached_nuscenes_info.pkl"
SPLITS_FILE = "split.json"
VAL_SPLIT = "val"  # the split whose ground truth is ``gt/``


def _check_split(split) -> str:
    if (not isinstance(split, str) or not split or split in (".", "..") or "/" in split
            or (os.sep != "/" and os.sep in split)):
        raise ValueError(f"split must be a plain name such as 'val' or 'test', got {split!r}")
    return split


def info_file(data_dir: str | os.PathLike) -> Path:
    """``DATA/cached_nuscenes_info.pkl``."""
    return Path(data_dir) / INFO_FILE


def splits_file(data_dir: str | os.PathLike) -> Path:
    """``DATA/split.json``."""
    return Path(data_dir) / SPLITS_FILE


def split_file(data_dir: str | os.PathLike, split: str) -> Path:
    """``DATA/<split>.json``: the split's messages (JSONL)."""
    return Path(data_dir) / f"{_check_split(split)}.json"


def gt_dir(data_dir: str | os.PathLike, split: str = VAL_SPLIT, *, must_exist: bool = False) -> Path:
    """The eval_share ground-truth folder of ``split``: ``DATA/gt`` for val, ``DATA/gt_<split>``
    otherwise. With ``must_exist``, a missing folder is a ``FileNotFoundError`` naming the split
    and the path."""
    split = _check_split(split)
    path = Path(data_dir) / ("gt" if split == VAL_SPLIT else f"gt_{split}")
    if must_exist and not path.is_dir():
        raise FileNotFoundError(f"no ground truth for split {split!r}: {path} does not exist")
    return path
