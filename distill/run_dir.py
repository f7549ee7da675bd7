"""The run directory: what a training run may find in ``--out`` and what it does about it.

Rules (``distill.trainer.train`` applies them on rank 0 before anything is written):
  1. A directory that already holds a run (``epoch_*`` / ``step_*`` checkpoints, a non-empty
     ``metrics.jsonl``) is refused without ``--resume``; the message names what is there and the two
     ways on (``--resume RUN``, another ``--out``). ``--overwrite`` removes that run's checkpoints and
     metrics first, naming each removal in the log; nothing is ever deleted silently.
  2. Leftovers of an interrupted atomic write (``.NAME.tmp-*``, ``.NAME.old-*``; a checkpoint's
     temporary holds every rank's resume shards) are removed when a run starts in the directory,
     and each removal is logged; an older checkpoint that was moved aside for a replacement that
     never landed is put back first. Nothing else is touched.
  3. On resume, ``metrics.jsonl`` keeps the lines up to the resumed step. A torn last line (a write
     cut short by a kill) is dropped with a warning; a malformed line before it is an error.
  4. The training data's fingerprint (file, size, SHA-256, example count) is stored in each
     checkpoint's ``checkpoint.json`` (``trainer_state.pt`` in the old layout); resuming on data that
     changed is refused unless ``--allow-data-change``.
"""
from __future__ import annotations

import hashlib
import json
import os
import re
import shutil

__all__ = ["existing_run", "prepare_run_dir", "remove_stale_temporaries", "kept_metrics_lines",
           "data_fingerprint", "check_data_fingerprint"]

_CHECKPOINT = re.compile(r"^(epoch|step)_\d+$")
_TEMPORARY = re.compile(r"^\..+\.(tmp|old)-[^/]*$|^\..+\.tmp$")


def existing_run(out: str) -> list[str]:
    """Names of what in ``out`` belongs to an earlier run: checkpoint directories and a non-empty
    metrics.jsonl (a directory with only run_config.json or a tokenizer holds no run yet)."""
    if not os.path.isdir(out):
        return []
    found = sorted(n for n in os.listdir(out) if _CHECKPOINT.match(n) and os.path.isdir(os.path.join(out, n)))
    metrics = os.path.join(out, "metrics.jsonl")
    if os.path.isfile(metrics) and os.path.getsize(metrics) > 0:
        found.append("metrics.jsonl")
    return found


def remove_stale_temporaries(out: str, log=print) -> list[str]:
    """Rule 2: remove the leftovers of interrupted atomic writes directly in ``out``; returns their names."""
    if not os.path.isdir(out):
        return []
    removed = []
    for name in sorted(os.listdir(out)):
        if not _TEMPORARY.match(name):
            continue
        path = os.path.join(out, name)
        target = os.path.join(out, name[1:].split(".old-")[0])
        if ".old-" in name and os.path.isdir(os.path.join(path, "x")) and not os.path.exists(target):
            # the process died between moving an older checkpoint aside and moving its successor in
            os.replace(os.path.join(path, "x"), target)
            log(f"restored {target} from {path}: a replacement of it was interrupted")
        if os.path.isdir(path) and not os.path.islink(path):
            shutil.rmtree(path)
        else:
            os.remove(path)
        removed.append(name)
        log(f"removed {path}: left over from an interrupted write")
    return removed


def prepare_run_dir(out: str, *, resume: bool, overwrite: bool, log=print) -> None:
    """Rules 1-2 for a run that starts (``resume`` False) or continues in ``out``."""
    os.makedirs(out, exist_ok=True)
    remove_stale_temporaries(out, log)
    if resume:
        return
    found = existing_run(out)
    if not found:
        return
    if not overwrite:
        shown = ", ".join(found[:6]) + (f" and {len(found) - 6} more" if len(found) > 6 else "")
        raise FileExistsError(f"--out {out} already holds a run ({shown}): pass --resume {out} to continue it, or "
                              "choose another --out (--overwrite removes that run first)")
    for name in found:
        path = os.path.join(out, name)
        if os.path.isdir(path):
            shutil.rmtree(path)
        else:
            os.remove(path)
        log(f"--overwrite: removed {path}")


def kept_metrics_lines(path: str, step: int, log=print) -> list[str]:
    """Rule 3: the lines of ``metrics.jsonl`` with ``"step" <= step`` (each ending in a newline)."""
    if not os.path.isfile(path):
        return []
    with open(path, encoding="utf-8", errors="replace") as f:
        lines = f.read().split("\n")
    while lines and not lines[-1].strip():
        lines.pop()
    kept = []
    for i, line in enumerate(lines):
        if not line.strip():
            continue
        try:
            rec = json.loads(line)
            rec_step = int(rec["step"])
        except (json.JSONDecodeError, KeyError, TypeError, ValueError):
            if i == len(lines) - 1:
                log(f"warning: {path}: dropped a torn last line (line {i + 1}), left by an interrupted run")
                break
            raise ValueError(f"{path}: line {i + 1} is not a metrics record: {line[:80]!r}") from None
        if rec_step <= step:
            kept.append(line + "\n")
    return kept


def data_fingerprint(path: str, num_examples: int) -> dict:
    """Rule 4: what identifies the training data of a run."""
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    return {"file": os.path.abspath(path), "bytes": os.path.getsize(path), "sha256": digest.hexdigest(),
            "examples": int(num_examples)}


def check_data_fingerprint(saved: dict | None, current: dict, *, allow_change: bool, checkpoint: str,
                           log=print) -> None:
    """Rule 4 on resume: ``saved`` (from the checkpoint's state; None in older states) against ``current``."""
    if saved is None:
        log(f"warning: {checkpoint} records no data fingerprint; the training data cannot be checked")
        return
    if saved.get("sha256") == current["sha256"] and saved.get("examples") == current["examples"]:
        return
    what = (f"{saved.get('file')} ({saved.get('bytes')} bytes, {saved.get('examples')} examples) then, "
            f"{current['file']} ({current['bytes']} bytes, {current['examples']} examples) now")
    if not allow_change:
        raise ValueError(f"--resume {checkpoint}: the training data changed since it was written ({what}); "
                         "the batches would not continue the run. Pass --allow-data-change to resume anyway")
    log(f"warning: resuming {checkpoint} on changed training data ({what}; --allow-data-change)")
