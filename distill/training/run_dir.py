"""The run directory: what a training run may find in ``--out`` and what it does about it.

Rules (``distill.training.trainer.train`` applies them on rank 0 before anything is written):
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
  4. The training data's fingerprint (file, size, SHA-256, example count) is stored in each checkpoint;
     resuming on data that changed is refused unless ``--allow-data-change``.
  5. One process owns a run directory: rank 0 takes ``RUN/.lock`` (``planning_eval.files.DirectoryLock``)
     before anything in it is removed or written and holds it for the run; a second run on the same
     ``--out`` is refused with "in use by pid N" (its leftovers-removal would otherwise delete the
     first run's checkpoint in flight).
  6. ``--out`` is never a checkpoint or model directory (``run_config.json`` there would be replaced
     and the checkpoint could no longer resume), and a checkpoint resumes into its own run
     (``--resume RA/step_4 --out RA``) or into a directory that holds no run, which then starts as a
     branch of it (the metrics up to the step are carried over); into another run's directory it is
     refused (``check_out_dir``).
"""
from __future__ import annotations

import hashlib
import json
import os
import re
import shutil

from planning_eval.files import DirectoryLock

__all__ = ["existing_run", "prepare_run_dir", "remove_stale_temporaries", "kept_metrics_lines",
           "data_fingerprint", "check_data_fingerprint", "check_out_dir", "lock_run_dir", "metrics_source"]

_CHECKPOINT = re.compile(r"^(epoch|step)_\d+$")
_TEMPORARY = re.compile(r"^\..+\.(tmp|old)-[^/]*$|^\..+\.tmp$")
# what makes a directory a checkpoint or a model directory (never a run's --out)
_MODEL_DIR_FILES = ("checkpoint.json", "trainer_state.pt", "model.safetensors", "model.safetensors.index.json",
                    "pytorch_model.bin")


def _model_dir_marker(path: str) -> str | None:
    return next((n for n in _MODEL_DIR_FILES if os.path.isfile(os.path.join(path, n))), None)


def _same(a: str, b: str) -> bool:
    return os.path.realpath(a) == os.path.realpath(b)


def check_out_dir(out: str, checkpoint: str | None = None) -> None:
    """Rule 6, read-only (before anything is created in ``out``): ``out`` and the folders above it
    are not checkpoint or model directories; with ``checkpoint`` (the one that resumes), ``out`` is
    that checkpoint's run or holds no run."""
    probe = os.path.realpath(out)
    while True:
        marker = _model_dir_marker(probe) if os.path.isdir(probe) else None
        if marker is not None:
            where = "is" if _same(probe, out) else f"lies inside {probe}, which is"
            raise ValueError(f"--out {out} {where} a checkpoint or model directory (it holds {marker}): a run would "
                             "replace its run_config.json and files; give the run its own directory (e.g. the "
                             "checkpoint's parent folder to continue its run)")
        parent = os.path.dirname(probe)
        if parent == probe:
            break
        probe = parent
    if checkpoint is None:
        return
    home = os.path.dirname(os.path.realpath(checkpoint))
    if _same(home, out):
        return
    found = existing_run(out)
    if found:
        shown = ", ".join(found[:6]) + (f" and {len(found) - 6} more" if len(found) > 6 else "")
        raise ValueError(f"--resume {checkpoint} belongs to the run {home}, but --out {out} holds another run "
                         f"({shown}): resuming there would mix the two runs' checkpoints and metrics. Pass --out "
                         f"{home} to continue {os.path.basename(checkpoint)}'s run, or an empty --out to branch "
                         "from it")


def metrics_source(out: str, checkpoint: str | None) -> str:
    """The ``metrics.jsonl`` whose lines up to the resumed step the run keeps: its own, or, when the
    run branches from another run's checkpoint into an empty ``out`` (rule 6), that run's."""
    own = os.path.join(out, "metrics.jsonl")
    if checkpoint is None:
        return own
    home = os.path.dirname(os.path.realpath(checkpoint))
    return own if _same(home, out) else os.path.join(home, "metrics.jsonl")


def lock_run_dir(out: str):
    """Rule 5: ``out`` (created if missing) locked for this process until it ends or the lock is
    released; RuntimeError naming the holder's pid when another process has it."""
    os.makedirs(out, exist_ok=True)
    return DirectoryLock(out, "the run directory")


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
        if os.path.islink(path):  # the link goes, what it points at is another folder's and stays
            target = os.path.realpath(path)
            os.remove(path)
            log(f"--overwrite: removed {path}, a symbolic link to {target} (the target is kept)")
            continue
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
