"""The miniature experiment end to end: the paper in miniature, from synthetic scenes to its Table 1.

``run_pipeline(recipe, out)`` builds the recipe's stage graph (``distill.experiment.graph``), runs
or reuses every stage in ``out`` under the folder's lock (``distill.experiment.runner``) and writes
the report (``distill.experiment.report``); ``main`` is ``python -m distill.experiment``. The
stages, reuse, seeds and workers: docs/experiment.md.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import os
import time
from pathlib import Path

import torch

from distill.experiment import runner
from distill.experiment.graph import stage_graph
from distill.experiment.recipes import RECIPES, STAGES, Recipe
from distill.experiment.report import write_report

__all__ = ["run_pipeline", "run_one", "main"]


def run_pipeline(recipe: Recipe, out: str | os.PathLike, *, log=print, stop_after: str | None = None,
                 workers: int = 1, threads: int | None = None) -> dict:
    """Run (or finish) every stage of ``recipe`` in ``out``; returns the report dict (or, with
    ``stop_after``, a base stage name, the finished results of that stage's nodes and what they need).
    ``workers`` > 1 runs independent stages in child processes."""
    if stop_after is not None and stop_after not in STAGES:
        raise ValueError(f"stop_after must be one of {STAGES}, got {stop_after!r}")
    if workers < 1:
        raise ValueError(f"workers (--workers) must be >= 1, got {workers}")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    with runner.folder_lock(out):
        t0 = time.perf_counter()
        chosen = runner.select(stage_graph(recipe, out, log), None if stop_after == "report" else stop_after)
        runner.check_folder(out, recipe, chosen)  # the stages this call runs or reuses; the others it leaves alone
        runner.write_json(out / "stages" / "recipe.json", dataclasses.asdict(recipe))  # what a worker (--only) runs
        if workers == 1:
            results = runner.run_serial(recipe, out, chosen, log)
        else:
            results = runner.run_parallel(recipe, out, chosen, log, workers, threads or torch.get_num_threads())
        wall = runner.add_wall(out, time.perf_counter() - t0)
        if stop_after is not None and stop_after != "report":
            return results
        report = write_report(out, recipe, results, wall_seconds=wall)
        log(f"report: {out / 'report.md'}")
        return report


def run_one(out: Path, name: str, log) -> dict:
    """A worker: run the stage ``name`` of the recipe recorded in ``out`` (its dependencies are done)."""
    path = out / "stages" / "recipe.json"
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no recipe recorded; --only runs a stage of a pipeline folder")
    raw = json.loads(path.read_text())
    recipe = Recipe(**{k: tuple(v) if isinstance(v, list) else v for k, v in raw.items()})
    nodes = {n.name: n for n in stage_graph(recipe, out, log)}
    if name not in nodes:
        raise ValueError(f"--only {name!r}: no such stage in recipe {recipe.name!r} (stages: {list(nodes)})")
    results = {}
    for dep in nodes[name].deps:
        results[dep] = runner.finished(out, dep, recipe)
        if results[dep] is None:
            raise RuntimeError(f"--only {name!r}: stage {dep!r} has not finished")
    return runner.run_stage(out, name, lambda: nodes[name].fn(results), log, recipe, results)


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m distill.experiment", description=__doc__.split("\n")[0])
    p.add_argument("--recipe", choices=sorted(RECIPES), default="mini")
    p.add_argument("--out", required=True)
    p.add_argument("--stop-after", choices=STAGES, default=None,
                   help="stop once the stages of this base name (and what they need) are done")
    p.add_argument("--threads", type=int, default=None, help="torch CPU threads (default: torch's choice)")
    p.add_argument("--workers", type=int, default=1, help="stages run at once, each in a child process")
    p.add_argument("--distill-loss-norm", choices=("global", "sequence", "legacy"), default=None,
                   help="train.loss_norm of the gkd and rl stages (default: the recipe's)")
    p.add_argument("--controls", action="store_true",
                   help="also the capacity controls (sft_long, gkd_long) and the learning-rate sweep "
                        "(lr_sweep 3e-4, 3e-3)")
    p.add_argument("--teacher-seeds", default=None, metavar="0,1,2",
                   help="teacher seeds (the first teaches every student; the others give the teacher row its "
                        "spread, a teacher's SFT each); default: the recipe's")
    p.add_argument("--only", default=None, help=argparse.SUPPRESS)  # a worker of --workers
    return p


def main(argv=None) -> dict:
    p = _parser()
    args = p.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    if args.only:
        return run_one(Path(args.out), args.only, print)
    recipe = RECIPES[args.recipe]
    if args.distill_loss_norm:
        recipe = dataclasses.replace(recipe, distill_loss_norm=args.distill_loss_norm)
    if args.teacher_seeds:
        try:
            seeds = tuple(int(x) for x in args.teacher_seeds.split(","))
        except ValueError:
            p.error(f"--teacher-seeds: comma-separated integers, got {args.teacher_seeds!r}")
        recipe = dataclasses.replace(recipe, teacher_seeds=seeds)
    if args.controls:
        recipe = dataclasses.replace(recipe, capacity_control=True,
                                     lr_sweep=recipe.lr_sweep or tuple(lr for lr in (3e-4, 3e-3)
                                                                       if lr != recipe.student_lr))
    return run_pipeline(recipe, args.out, stop_after=args.stop_after, workers=args.workers, threads=args.threads)
