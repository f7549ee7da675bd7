"""Turn a real GPT-Driver download into the project's data layout (docs/data_format.md, "Preparing real data").

``python -m planning_eval.prepare --gpt-driver DIR --out DIR [--gt DIR] [--messages FILE] [--copy]``

Input ``DIR``: ``cached_nuscenes_info.pkl``, ``split.json`` and the ``eval_share`` ground truth
(``gt_traj.pkl``, ``gt_traj_mask.pkl``, ``planing_gt_segmentation_val``, ``vad_gt_seg.pkl``), either in
``DIR/gt/`` or at the top level of ``DIR``, or in the folder ``--gt`` names.

Output ``OUT``, the layout ``planning_eval.synthetic`` writes:

1. ``cached_nuscenes_info.pkl``, ``split.json`` and ``gt/{the four eval_share files}``: hard links to
   the inputs (a copy where linking fails, or with ``copy=True``), never rewritten.
2. ``train.json``, ``val.json``: JSONL, one ``{"token", "messages": [system, user, assistant]}`` per
   frame in split order, the messages RENDERED from the records (``prompt.render_messages``).
3. ``gt/object_boxes.pkl``: per-step object boxes of every val frame from its record
   (``loaders.boxes_from_record``), for the box-overlap collision check.

Checks. Fatal (``DataFormatError`` naming the file, token and field; ``FileNotFoundError`` naming a
missing input file): a malformed record (``loaders.validate_record``; every record of the info pickle is
checked), a token of split.json missing from the info pickle, a split listing a token twice, a record the renderer
cannot render (the undefined meta action), a val token missing from a ground-truth file or stored
with a bad shape or a NaN / inf (``loaders.load_ground_truth``), a pickle that refers to anything but
numpy arrays and builtin containers (``loaders.UnsafePickleError``: every pickle is read with the
restricted ``loaders.load_pickle``, nothing in it runs); ``OUT`` equal to ``DIR`` (``ValueError``: GPT-Driver's
own fine-tuning file is also called train.json). Reported, not fatal ("format problems"): a
rendered answer the strict parser does not read back to the record's future within the printed
rounding, a val frame whose ``gt_traj.pkl`` future differs from its record's by more than 1 mm or
whose ``gt_traj_mask.pkl`` masks a step, split counts other than GPT-Driver's (23,388 train, 5,119 val,
6,019 val_all: a loud warning).
With ``messages=FILE`` (GPT-Driver's own fine-tuning JSONL) its lines are compared with the rendered
messages and the differences counted, the first one shown (never fatal).

Deliberate choices:

1. Only ``train`` and ``val`` get a JSONL: they are what training and ``eval.py`` read (``val_all``
   frames without a full 3 s future are not scored by the published protocol).
2. A ``messages`` file is matched by its ``"token"`` field when every line has one; otherwise by
   position against the split whose length it has (train, then val), else against train.
3. Every output file is written atomically (temp file in the target folder, then ``os.replace``),
   links included, so a rerun over an existing output never leaves a half-written file.
"""
from __future__ import annotations

import argparse
import collections
import os
import shutil
import sys
from pathlib import Path

import numpy as np

from . import layout
from .files import atomic_path, umask_mode
from .layout import INFO_FILE, SPLITS_FILE
from .loaders import (
    DataFormatError,
    boxes_from_record,
    load_ground_truth,
    load_messages,
    load_pickle,
    load_split,
    validate_record,
    write_jsonl,
    write_pickle,
)
from .parser import parse_trajectory
from .prompt import render_messages

__all__ = ["EXPECTED_COUNTS", "GT_FILES", "prepare", "find_gt_dir", "compare_messages", "format_summary", "main"]

EXPECTED_COUNTS = {"train": 23388, "val": 5119, "val_all": 6019}
GT_FILES = ("gt_traj.pkl", "gt_traj_mask.pkl", "planing_gt_segmentation_val", "vad_gt_seg.pkl")
JSONL_SPLITS = ("train", "val")
ROUNDING = 0.005 + 1e-6  # ``:.2f`` printing error bound (m)
GT_TOLERANCE = 1e-3  # m, gt_traj.pkl vs the record's future
_NOTABLE = " - Notable Objects from Perception: "


# ----------------------------------------------------------------------------- files
def find_gt_dir(gpt_driver_dir, gt_dir=None) -> Path:
    """The folder holding the four eval_share files: ``gt_dir``, else ``DIR/gt``, else ``DIR``.

    Raises ``FileNotFoundError`` naming the first missing file.
    """
    root = Path(gpt_driver_dir)
    if gt_dir is not None:
        candidates = [Path(gt_dir)]
    else:
        candidates = [layout.gt_dir(root, layout.VAL_SPLIT), root]
    for cand in candidates:
        if (cand / GT_FILES[0]).is_file():
            missing = [n for n in GT_FILES if not (cand / n).is_file()]
            if missing:
                raise FileNotFoundError(f"{cand / missing[0]}: no such file (eval_share ground truth)")
            return cand
    where = " or ".join(str(c / GT_FILES[0]) for c in candidates)
    raise FileNotFoundError(f"{where}: no such file (eval_share ground truth; pass --gt DIR)")


def _link_or_copy(src: Path, dst: Path, copy: bool) -> str:
    """Place ``src`` at ``dst`` atomically as a hard link (or a copy); returns "link", "copy" or "same"."""
    dst.parent.mkdir(parents=True, exist_ok=True)
    if dst.exists() and os.path.samefile(src, dst):
        return "same"
    how = "copy" if copy else "link"
    with atomic_path(dst, chmod=False) as tmp:  # a hard link shares its source's inode: its mode stays
        os.unlink(tmp)
        if how == "link":
            try:
                os.link(src, tmp)
            except OSError:  # another file system, or links not supported
                how = "copy"
        if how == "copy":
            shutil.copyfile(src, tmp)
            os.chmod(tmp, umask_mode())
    return how


def _require(path: Path) -> Path:
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such file")
    return path


# ----------------------------------------------------------------------------- messages comparison
def _first_difference(want: list, got: list) -> str:
    """A one-line description of where two message lists first differ."""
    if len(want) != len(got):
        return f"{len(got)} messages instead of {len(want)}"
    for k, (w, g) in enumerate(zip(want, got)):
        if w.get("role") != g.get("role"):
            return f"messages[{k}] role {g.get('role')!r} instead of {w.get('role')!r}"
        a, b = w["content"], g["content"]
        if a != b:
            i = next((j for j in range(min(len(a), len(b))) if a[j] != b[j]), min(len(a), len(b)))
            lo = max(0, i - 30)
            return (f"messages[{k}] ({w['role']}) char {i}: rendered {a[lo:i + 40]!r} vs file {b[lo:i + 40]!r}")
    return ""


def compare_messages(path, rendered: dict, split: dict) -> dict:
    """Compare a GPT-Driver fine-tuning JSONL with the rendered messages.

    Args:
        path: the JSONL (``loaders.load_messages`` format, "token" optional).
        rendered: ``{token: [system, user, assistant]}`` for the train and val frames.
        split: the loaded split.json (gives the positional order when the file has no tokens).
    Returns ``{"file", "lines", "matched_by", "compared", "differ", "unmatched", "first_difference"}``.
    """
    rows = load_messages(path)
    if rows and all(r["token"] is not None for r in rows):
        by = "token"
        pairs = [(i, r["token"], r) for i, r in enumerate(rows)]
    else:
        by = next((name for name in JSONL_SPLITS if len(split[name]) == len(rows)), "train")
        order = split[by]
        pairs = [(i, order[i] if i < len(order) else None, r) for i, r in enumerate(rows)]
        by = f"position in split {by!r}"
    differ, unmatched, first = 0, 0, None
    for i, tok, row in pairs:
        want = rendered.get(tok)
        if want is None:
            unmatched += 1
            if first is None:
                first = f"line {i + 1}: token {tok} is not a rendered train/val frame"
            continue
        diff = _first_difference(want, row["messages"])
        if diff:
            differ += 1
            if first is None:
                first = f"line {i + 1} (token {tok}): {diff}"
    return {"file": str(path), "lines": len(rows), "matched_by": by, "compared": len(rows) - unmatched,
            "differ": differ, "unmatched": unmatched, "first_difference": first}


# ----------------------------------------------------------------------------- main entry
def prepare(gpt_driver_dir, out_dir, *, gt_dir=None, messages=None, copy: bool = False,
            check_segmentation: bool = True, expected: dict | None = None, verbose: bool = True) -> dict:
    """Build ``out_dir`` from a GPT-Driver download (module docstring); returns the summary dict.

    Args:
        gpt_driver_dir: folder with cached_nuscenes_info.pkl and split.json (and gt/ or the gt files).
        out_dir: output folder (created; a file already in place is replaced atomically).
        gt_dir: explicit eval_share folder (default: ``find_gt_dir``).
        messages: optional GPT-Driver fine-tuning JSONL to compare with the rendered messages.
        copy: copy the pickles instead of hard-linking them.
        check_segmentation: also load the two occupancy files to check every val token and shape
            (several GB for the full val set; False checks only gt_traj / gt_traj_mask).
        expected: split -> expected count (default ``EXPECTED_COUNTS``); a difference is warned about.
        verbose: print the summary table (and warnings to stderr).
    Returns: ``{"frames", "expected", "warnings", "objects", "meta_actions", "format_problems",
    "messages", "files", "out_dir"}`` (``format_summary`` renders it).
    """
    root, out = Path(gpt_driver_dir), Path(out_dir)
    expected = EXPECTED_COUNTS if expected is None else expected
    info_path, split_path = _require(root / INFO_FILE), _require(root / SPLITS_FILE)
    gt_src = find_gt_dir(root, gt_dir)
    if messages is not None:
        _require(Path(messages))
    if out.resolve() == root.resolve():
        raise ValueError(f"out_dir {out} is the GPT-Driver folder itself: its own train.json would be overwritten")

    # ---- records and split -------------------------------------------------------------------
    info = load_pickle(info_path)
    if not isinstance(info, dict):
        raise DataFormatError(f"{info_path}: expected a dict token -> record, got {type(info).__name__}")
    records = {tok: validate_record(rec, token=tok, source=str(info_path)) for tok, rec in info.items()}
    split = load_split(split_path)
    for name, tokens in split.items():
        seen = set()
        for tok in tokens:
            if tok in seen:
                raise DataFormatError(f"{split_path}: field {name!r} lists token {tok} twice")
            seen.add(tok)
            if tok not in records:
                raise DataFormatError(f"{split_path}: token {tok} of field {name!r} is missing from {info_path}")

    # ---- render (fatal on an unrenderable record) and the non-fatal answer round trip ----------
    problems = collections.Counter()
    examples: dict[str, str] = {}

    def problem(kind: str, text: str) -> None:
        problems[kind] += 1
        examples.setdefault(kind, text)

    rendered, actions, objects = {}, collections.Counter(), collections.Counter()
    for name in JSONL_SPLITS:
        for tok in split[name]:
            if tok in rendered:
                continue
            rec = records[tok]
            try:
                msgs = render_messages(rec)
            except ValueError as e:
                raise DataFormatError(f"{info_path}: token {tok}: cannot render the messages ({e})") from e
            # counts read back from the rendered text (rendering them again would double the cost)
            user, answer = msgs[1]["content"], msgs[2]["content"]
            objects["in_prompt"] += user.split("\nEgo-States:")[0].count("\n - ")
            objects["notable"] += answer.count(_NOTABLE) - answer.count(_NOTABLE + "None")
            actions[answer.split("\nMeta Action: ", 1)[1].split("\n", 1)[0]] += 1
            objects["total"] += len(rec["gt_names"])
            rendered[tok] = msgs
            plan = parse_trajectory(msgs[2]["content"])
            fut = np.asarray(rec["gt_ego_fut_trajs"], np.float64)[1:]
            if plan is None:
                problem("answer_unparseable", f"token {tok}: the strict parser rejects the rendered answer")
            elif np.abs(plan - fut).max() > ROUNDING:
                problem("answer_vs_record", f"token {tok}: parsed answer differs from field 'gt_ego_fut_trajs' "
                        f"by {np.abs(plan - fut).max():.3f} m")

    compared = compare_messages(messages, rendered, split) if messages is not None else None
    out.mkdir(parents=True, exist_ok=True)
    for name in JSONL_SPLITS:
        write_jsonl(layout.split_file(out, name), ({"token": t, "messages": rendered[t]} for t in split[name]))

    # ---- files: links (or copies), then the ground truth check on the output -------------------
    files = {INFO_FILE: _link_or_copy(info_path, out / INFO_FILE, copy),
             SPLITS_FILE: _link_or_copy(split_path, out / SPLITS_FILE, copy)}
    gt_out = layout.gt_dir(out, layout.VAL_SPLIT)
    for name in GT_FILES:
        files[f"{gt_out.name}/{name}"] = _link_or_copy(gt_src / name, gt_out / name, copy)
    val = split["val"]
    boxes = {}
    for tok in val:
        b, v = boxes_from_record(records[tok])
        boxes[tok] = {"boxes": b, "valid": v}
    write_pickle(gt_out / "object_boxes.pkl", boxes)
    files[f"{gt_out.name}/object_boxes.pkl"] = "written"
    gt = load_ground_truth(gt_out, tokens=val, segmentation=check_segmentation)
    for i, tok in enumerate(val):
        fut = np.asarray(records[tok]["gt_ego_fut_trajs"], np.float64)[1:]
        d = np.abs((gt.traj[i] - fut) * (gt.mask[i] > 0)).max()
        if d > GT_TOLERANCE:
            problem("gt_traj_vs_record", f"token {tok}: {gt_src / 'gt_traj.pkl'} differs from field "
                    f"'gt_ego_fut_trajs' by {d:.3f} m")
        if not np.all(gt.mask[i] > 0):
            problem("gt_traj_mask_incomplete", f"token {tok}: {gt_src / 'gt_traj_mask.pkl'} masks a future step")

    # ---- summary --------------------------------------------------------------------------------
    frames = {name: len(tokens) for name, tokens in split.items()}
    warnings = [f"split {name!r} has {frames.get(name, 0)} frames, GPT-Driver's has {n}"
                for name, n in expected.items() if frames.get(name, 0) != n]
    n_frames = len(rendered)
    summary = {
        "frames": frames,
        "expected": dict(expected),
        "warnings": warnings,
        "records_in_info": len(records),
        "objects": {"total": objects["total"], "in_prompt": objects["in_prompt"], "notable": objects["notable"],
                    "per_frame": objects["total"] / max(n_frames, 1)},
        "meta_actions": [[a, c] for a, c in actions.most_common(10)],
        "distinct_meta_actions": len(actions),
        "format_problems": {k: problems.get(k, 0) for k in
                            ("answer_unparseable", "answer_vs_record", "gt_traj_vs_record", "gt_traj_mask_incomplete")},
        "format_problem_examples": examples,
        "messages": compared,
        "segmentation_checked": check_segmentation,
        "files": files,
        "gt_source": str(gt_src),
        "out_dir": str(out),
    }
    if verbose:
        print(format_summary(summary))
        if warnings:
            print("WARNING: the split counts differ from GPT-Driver's (" + "; ".join(warnings) + "): this is not "
                  "the full download, and scores on it are not comparable to published tables", file=sys.stderr)
    return summary


def format_summary(s: dict) -> str:
    """The summary dict of ``prepare`` as a short plain-text table."""
    lines = [f"prepared {s['out_dir']} (ground truth from {s['gt_source']})",
             f"{'split':<10} {'frames':>7} {'expected':>9}"]
    for name, n in s["frames"].items():
        exp = s["expected"].get(name)
        flag = "" if exp is None or exp == n else "  <-- differs"
        lines.append(f"{name:<10} {n:>7} {'' if exp is None else exp:>9}{flag}")
    o = s["objects"]
    lines.append(f"objects (train+val records): {o['total']} ({o['per_frame']:.1f}/frame), in prompts "
                 f"{o['in_prompt']}, notable {o['notable']}")
    lines.append(f"meta actions: {s['distinct_meta_actions']} distinct; top 10:")
    n = sum(s["frames"].get(k, 0) for k in JSONL_SPLITS) or 1
    lines += [f"  {c:>7} {100 * c / n:5.1f}%  {a}" for a, c in s["meta_actions"]]
    lines.append("format problems: " + ", ".join(f"{k} {v}" for k, v in s["format_problems"].items()))
    for k, text in s["format_problem_examples"].items():
        lines.append(f"  first {k}: {text}")
    m = s["messages"]
    if m is not None:
        lines.append(f"messages file {m['file']}: {m['lines']} lines matched by {m['matched_by']}; "
                     f"{m['differ']} of {m['compared']} differ from the rendered messages, {m['unmatched']} unmatched")
        if m["first_difference"]:
            lines.append(f"  first difference: {m['first_difference']}")
    lines.append("files: " + ", ".join(f"{k} ({v})" for k, v in s["files"].items()))
    for w in s["warnings"]:
        lines.append(f"WARNING: {w}")
    return "\n".join(lines)


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(prog="python -m planning_eval.prepare", description=__doc__.split("\n")[0])
    p.add_argument("--gpt-driver", required=True, help="folder with cached_nuscenes_info.pkl, split.json, gt/")
    p.add_argument("--out", required=True)
    p.add_argument("--gt", default=None, help="eval_share folder (default: DIR/gt, else DIR itself)")
    p.add_argument("--messages", default=None, help="GPT-Driver's fine-tuning JSONL to compare against")
    p.add_argument("--copy", action="store_true", help="copy the pickles instead of hard-linking them")
    p.add_argument("--skip-segmentation-check", action="store_true",
                   help="do not load the two occupancy files (several GB) to check them")
    a = p.parse_args(argv)
    return prepare(a.gpt_driver, a.out, gt_dir=a.gt, messages=a.messages, copy=a.copy,
                   check_segmentation=not a.skip_segmentation_check)


if __name__ == "__main__":
    main()
