"""The generic stage runner: runs a list of ``Node`` s once each in a pipeline folder, records each
result in ``stages/<name>.json`` and reuses it on the next invocation.

Contract: a stage's marker holds its result (a JSON dict), the recipe fields it ran with
(``STAGE_FIELDS``), the digests of its dependencies' results, its torch threads, attempts and wall
time. A marker is reused while its fields agree with the recipe (else a ValueError naming them) and
its dependencies' digests are unchanged (else it runs again). ``run_parallel`` runs stages in child
processes (``python -m distill.experiment --only NAME``); ``folder_lock`` keeps one pipeline per
folder. Reuse, attempts and workers: docs/experiment.md.
"""
from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import torch

from distill.experiment.recipes import STAGE_FIELDS, STAGE_RECORDS, Recipe, split_name
from planning_eval.files import DirectoryLock
from planning_eval.loaders import write_json as _write_json

__all__ = ["Node", "HEARTBEAT_SECONDS", "write_json", "digest", "finished", "run_stage", "select", "check_folder",
           "run_serial", "to_start", "run_parallel", "add_wall", "folder_lock"]

HEARTBEAT_SECONDS = 5.0  # how often a running stage records its time so far (a killed attempt still counts)
_NOT_OUTPUT = ("seconds", "attempts", "threads", "recipe", "fields", "deps")  # a result's bookkeeping
_ROOT = Path(__file__).resolve().parents[2]  # the checkout the worker processes import


@dataclass(frozen=True)
class Node:
    """One stage: ``fn(results)`` gets the results of the finished stages by name."""

    name: str
    deps: tuple[str, ...]
    fn: Callable[[dict], dict]
    solo: bool = False  # under --workers: runs alone, with every thread (the critical path)


def write_json(path: Path, obj) -> None:
    _write_json(path, obj, indent=1)


def folder_lock(out: Path) -> DirectoryLock:
    """One pipeline per folder; its workers run under this one's hold."""
    return DirectoryLock(out, "the pipeline folder")


def _recipe_fields(recipe: Recipe, stage: str) -> dict:
    names = STAGE_FIELDS.get(split_name(stage)[0]) or tuple(
        f.name for f in dataclasses.fields(recipe) if f.name != "name")
    return json.loads(json.dumps({n: getattr(recipe, n) for n in dict.fromkeys(names)}))


def _check_reuse(marker: Path, result: dict, recipe: Recipe, stage: str) -> None:
    """A finished stage is reused only when it ran with this recipe's values of its fields and its
    result holds what the pipeline reads of it (``STAGE_RECORDS``)."""
    missing = [k for k in ("fields", *STAGE_RECORDS.get(split_name(stage)[0], ())) if k not in result]
    if missing:
        what = "its recipe" if "fields" in missing else ", ".join(missing)
        raise ValueError(f"{marker}: this stage was written by an older version of the pipeline, which did not record "
                         f"{what}; run recipe {recipe.name!r} in another --out")
    now = _recipe_fields(recipe, stage)
    differ = {k: (result["fields"].get(k), v) for k, v in now.items() if result["fields"].get(k) != v}
    if differ:
        shown = ", ".join(f"{k}: {a!r} there, {b!r} now" for k, (a, b) in list(differ.items())[:6])
        raise ValueError(f"{marker}: stage {stage!r} in this folder ran with recipe {result.get('recipe')!r}, whose "
                         f"settings differ from those of recipe {recipe.name!r} ({shown}); use another --out for it")


def digest(result: dict) -> str:
    """What a stage records of a dependency's result: a hash of what that stage produced (its
    bookkeeping, such as its time, left out), so that a rerun with the same output changes nothing."""
    body = json.loads(json.dumps({k: v for k, v in result.items() if k not in _NOT_OUTPUT}))  # as on disk
    return hashlib.sha256(json.dumps(body, sort_keys=True).encode()).hexdigest()[:16]


def _changed_deps(result: dict, deps: dict | None) -> str | None:
    """Why a finished stage must run again: its dependencies (``deps``, name -> result) are not the
    ones it ran on (its marker's ``deps``: other names, or results with another digest); None when
    they are, when ``deps`` is not given, or for a marker written before markers recorded them."""
    if deps is None or "deps" not in result:
        return None
    now, then = {d: digest(r) for d, r in deps.items()}, result["deps"]
    parts = [f"{label}: {', '.join(names)}" for label, names in (
        ("new", sorted(now.keys() - then.keys())), ("dropped", sorted(then.keys() - now.keys())),
        ("changed", sorted(d for d in now.keys() & then.keys() if now[d] != then[d]))) if names]
    return "; ".join(parts) or None


def finished(out: Path, name: str, recipe: Recipe, deps: dict | None = None) -> dict | None:
    """The stored result of stage ``name``, or None if it has not finished or, given ``deps`` (the
    results of its dependencies by name), ran on other results of them."""
    marker = out / "stages" / f"{name}.json"
    if not marker.is_file():
        return None
    with open(marker) as f:
        result = json.load(f)
    _check_reuse(marker, result, recipe, name)
    return None if _changed_deps(result, deps) else result


def _reusable(out: Path, name: str, log, recipe: Recipe, deps: dict | None) -> dict | None:
    """The finished result of ``name`` if it ran on ``deps``; otherwise its marker is removed."""
    result = finished(out, name, recipe)
    if result is None:
        return None
    why = _changed_deps(result, deps)
    if why is None:
        log(f"[{name}] done before ({result['seconds']:.0f} s), reused")
        return result
    log(f"[{name}] its dependencies changed since it ran ({why}): running it again")
    (out / "stages" / f"{name}.json").unlink()
    return None


def run_stage(out: Path, name: str, fn, log, recipe: Recipe, deps: dict | None = None) -> dict:
    """Run ``fn`` once and store its result in ``out/stages/<name>.json`` with its bookkeeping (module
    docstring); its wall time is summed over attempts: a running stage records its time so far in
    ``<name>.attempt.json`` every ``HEARTBEAT_SECONDS``, which the next attempt adds to."""
    result = _reusable(out, name, log, recipe, deps)
    if result is not None:
        return result
    attempt = out / "stages" / f"{name}.attempt.json"
    before, attempts = 0.0, 1
    if attempt.is_file():
        with open(attempt) as f:
            earlier = json.load(f)
        before, attempts = earlier["seconds"], earlier["attempts"] + 1
        log(f"[{name}] attempt {attempts} (earlier attempts: {before:.0f} s) ...")
    else:
        log(f"[{name}] ...")
    t0 = time.perf_counter()
    done = threading.Event()

    def heartbeat():
        while not done.wait(HEARTBEAT_SECONDS):
            write_json(attempt, {"seconds": before + time.perf_counter() - t0, "attempts": attempts})

    write_json(attempt, {"seconds": before, "attempts": attempts})
    beat = threading.Thread(target=heartbeat, daemon=True)
    beat.start()
    try:
        result = dict(fn() or {})
    finally:
        done.set()
        beat.join()
    result.update(seconds=before + time.perf_counter() - t0, attempts=attempts, recipe=recipe.name,
                  fields=_recipe_fields(recipe, name), threads=torch.get_num_threads(),
                  deps={d: digest(r) for d, r in (deps or {}).items()})
    write_json(out / "stages" / f"{name}.json", result)
    attempt.unlink()
    log(f"[{name}] finished in {result['seconds']:.0f} s")
    return result


def select(nodes: list[Node], stop_after: str | None) -> list[Node]:
    """Every node, or (``stop_after``: a base name) the nodes of that base and what they depend on."""
    if stop_after is None:
        return nodes
    by_name = {n.name: n for n in nodes}
    keep, todo = set(), [n.name for n in nodes if split_name(n.name)[0] == stop_after]
    while todo:
        name = todo.pop()
        if name not in keep:
            keep.add(name)
            todo.extend(by_name[name].deps)
    return [n for n in nodes if n.name in keep]


def check_folder(out: Path, recipe: Recipe, nodes: list[Node]) -> None:
    """Every finished stage among ``nodes`` agrees with ``recipe``, checked before anything is
    written: a folder of another recipe is refused with nothing in it changed."""
    for node in nodes:
        marker = out / "stages" / f"{node.name}.json"
        if marker.is_file():
            with open(marker) as f:
                _check_reuse(marker, json.load(f), recipe, node.name)


def run_serial(recipe: Recipe, out: Path, nodes: list[Node], log) -> dict:
    """Each node in this process, in order; returns the results by name."""
    results = {}
    for node in nodes:
        results[node.name] = run_stage(out, node.name, lambda node=node: node.fn(results), log, recipe,
                                       {d: results[d] for d in node.deps})
    return results


def add_wall(out: Path, seconds: float) -> float:
    """The pipeline's wall time, summed over its invocations (``stages/wall.json``)."""
    path = out / "stages" / "wall.json"
    before = json.loads(path.read_text())["seconds"] if path.is_file() else 0.0
    write_json(path, {"seconds": before + seconds})
    return before + seconds


def _worker_env() -> dict:
    env = dict(os.environ)
    env.setdefault("OMP_WAIT_POLICY", "PASSIVE")
    env["PYTHONPATH"] = os.pathsep.join(p for p in (str(_ROOT), env.get("PYTHONPATH")) if p)
    return env


def _start(out: Path, node: Node, n_threads: int, env: dict, log) -> tuple[subprocess.Popen, Path]:
    log_path = out / "logs" / f"{node.name}.log"
    cmd = [sys.executable, "-m", "distill.experiment", "--out", str(out), "--only", node.name,
           "--threads", str(n_threads)]
    with open(log_path, "a") as f:
        proc = subprocess.Popen(cmd, stdout=f, stderr=subprocess.STDOUT, env=dict(env, OMP_NUM_THREADS=str(n_threads)))
    log(f"[{node.name}] started ({n_threads} thread(s), log {log_path})")
    return proc, log_path


def _reused(out: Path, recipe: Recipe, nodes: list[Node], log) -> dict:
    """The nodes already done, in graph order: done once what they ran on is done and unchanged."""
    results = {}
    for n in nodes:
        if all(d in results for d in n.deps):
            r = finished(out, n.name, recipe, {d: results[d] for d in n.deps})
            if r is not None:
                results[n.name] = r
    for name, r in results.items():
        log(f"[{name}] done before ({r['seconds']:.0f} s), reused")
    return results


def to_start(pending: list[Node], done, running: list[Node], workers: int) -> list[Node]:
    """The nodes of ``pending`` (graph order) that ``run_parallel`` starts now, beside ``running``:
    those whose dependencies are all in ``done``, in graph order, up to ``workers`` running at once; a
    solo node starts only when nothing runs, and nothing starts beside it."""
    if any(n.solo for n in running):
        return []
    chosen, busy = [], len(running)
    for node in (n for n in pending if all(d in done for d in n.deps)):
        if (busy and node.solo) or busy >= workers:
            break
        chosen.append(node)
        busy += 1
        if node.solo:
            break
    return chosen


def run_parallel(recipe: Recipe, out: Path, nodes: list[Node], log, workers: int, threads: int) -> dict:
    """Each node in a child process once its dependencies are done, at most ``workers`` at a time,
    with ``threads // workers`` threads each; a solo node runs alone with all ``threads``."""
    by_name = {n.name: n for n in nodes}
    results = _reused(out, recipe, nodes, log)
    pending = [n for n in nodes if n.name not in results]
    running: dict[str, tuple[subprocess.Popen, Path]] = {}
    failed = []
    env = _worker_env()
    (out / "logs").mkdir(exist_ok=True)
    try:
        while pending or running:
            for node in ([] if failed else to_start(pending, results, [by_name[r] for r in running], workers)):
                pending.remove(node)
                running[node.name] = _start(out, node, threads if node.solo else max(1, threads // workers), env, log)
            if not running:
                if failed:
                    break
                raise RuntimeError(f"stages {[n.name for n in pending]} wait for stages that are not in this run")
            time.sleep(0.5)
            for name, (proc, log_path) in list(running.items()):
                if proc.poll() is None:
                    continue
                del running[name]
                if proc.returncode != 0:
                    failed.append((name, proc.returncode, log_path))
                    continue
                results[name] = finished(out, name, recipe, {d: results[d] for d in by_name[name].deps})
                log(f"[{name}] finished in {results[name]['seconds']:.0f} s")
    finally:
        for proc, _ in running.values():
            proc.terminate()
    if failed:
        name, rc, log_path = failed[0]
        tail = "\n".join(log_path.read_text().splitlines()[-15:])
        raise RuntimeError(f"stage {name!r} failed (exit {rc}); its log {log_path} ends:\n{tail}")
    return results
