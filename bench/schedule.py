"""The miniature's schedule under ``--workers``, replayed on a finished run's stage seconds.

    python bench/schedule.py --report docs/mini/report.json [--workers 2] [--teacher-threads 1]
        [--teacher-scaling 1.09] [--speedup gkd=1.2 --speedup rl=1.1 ...]

``distill.experiment.runner.run_parallel`` starts stages in graph order as their dependencies
finish, at most ``workers`` at a time, a solo stage alone (``runner.to_start``). This replays that rule on the recipe's
stage graph with each stage taking the seconds the report records (``stage_seconds``), no start-up
or polling, for the first teacher alone on every thread (``Recipe.teacher_solo``) and on one thread
beside the others. The report's teacher seconds are taken as measured at the thread count it ran
with (``--teacher-threads``: 1, or ``workers`` for a report of a solo teacher); the other count's are
them times or divided by ``--teacher-scaling`` (its forward + backward's speed-up from one thread to
two, BENCHMARKS.md, PF). ``--speedup BASE=X`` divides the seconds of every stage of that base name
(``gkd``: gkd.s0, gkd.s1, ...) by X first: what the run would take with those stages X times faster
(e.g. a speed-up that ``bench/stage_time.py`` measured, on a report written before it). Prints a
table and one JSON line.
"""
import argparse
import dataclasses
import json
import tempfile
from pathlib import Path

import _common  # noqa: F401  (puts the repository root on sys.path)

from distill.experiment.graph import stage_graph
from distill.experiment.recipes import RECIPES
from distill.experiment.runner import to_start


def replay(nodes, seconds: dict[str, float], workers: int) -> float:
    """The wall seconds of ``nodes`` (graph order) under the runner's rule (``runner.to_start``)."""
    t, done, running, pending = 0.0, set(), {}, list(nodes)
    by_name = {n.name: n for n in nodes}
    while pending or running:
        for node in to_start(pending, done, [by_name[r] for r in running], workers):
            pending.remove(node)
            running[node.name] = t + seconds.get(node.name, 0.0)
        if not running:
            raise RuntimeError(f"stages {[n.name for n in pending]} wait for stages that are not in the report")
        name = min(running, key=running.get)
        t = running.pop(name)
        done.add(name)
    return t


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--report", default="docs/mini/report.json")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--teacher-threads", type=int, default=1, help="threads the report's first teacher ran on")
    ap.add_argument("--teacher-scaling", type=float, default=1.09)
    ap.add_argument("--speedup", action="append", default=[], metavar="BASE=X",
                    help="divide the seconds of the stages of this base name by X (repeatable)")
    args = ap.parse_args()
    report = json.loads(Path(args.report).read_text())
    recipe = RECIPES[report["recipe"]["name"]]
    seconds = {k: float(v) for k, v in dict(report["stage_seconds"]).items()}
    speedups = {}
    for item in args.speedup:
        base, _, x = item.partition("=")
        try:
            speedups[base] = float(x)
        except ValueError:
            raise SystemExit(f"--speedup {item!r}: expected BASE=FACTOR, e.g. gkd=1.2") from None
        if speedups[base] <= 0 or not any(k.split(".", 1)[0] == base for k in seconds):
            raise SystemExit(f"--speedup {item!r}: a factor > 0 for a stage base name of the report "
                             f"({sorted({k.split('.', 1)[0] for k in seconds})})")
    seconds = {k: v / speedups.get(k.split(".", 1)[0], 1.0) for k, v in seconds.items()}
    teacher = f"teacher.t{recipe.primary_teacher_seed}"
    measured = seconds[teacher]
    at = ({1: measured, args.workers: measured / args.teacher_scaling} if args.teacher_threads == 1
          else {1: measured * args.teacher_scaling, args.workers: measured})
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for solo in (True, False):
            nodes = stage_graph(dataclasses.replace(recipe, teacher_solo=solo), Path(tmp), log=lambda *a: None)
            nodes = [n for n in nodes if n.name in seconds]
            secs = dict(seconds, **{teacher: at[args.workers if solo else 1]})
            rows.append((solo, secs[teacher], replay(nodes, secs, args.workers)))
    print(f"{args.report}: {len(seconds)} stages, {args.workers} workers, the run's wall time "
          f"{report.get('wall_seconds', float('nan')):.0f} s" + (f"; speed-ups {speedups}" if speedups else ""))
    print("| first teacher | its seconds | replayed wall s |\n|---|---|---|")
    for solo, ts, wall in rows:
        print(f"| {'alone on every thread' if solo else 'one thread, beside the others'} | {ts:.0f} | {wall:.0f} |")
    print(json.dumps({"bench": "schedule", "report": args.report, "workers": args.workers,
                      "teacher_scaling": args.teacher_scaling, "speedups": speedups,
                      "wall": {"solo": rows[0][2], "beside": rows[1][2]}, "measured_wall": report.get("wall_seconds")}))


if __name__ == "__main__":
    main()
