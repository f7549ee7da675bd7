"""A miniature stage's training, timed in this tree and in a baseline tree (before / after a change).

    OMP_NUM_THREADS=1 OMP_WAIT_POLICY=PASSIVE python bench/stage_time.py \\
        --run-config runs/mini/gkd/s0/run_config.json [--run-config runs/mini/rl/s0/run_config.json] \\
        [--baseline /tmp/before] [--rounds 1] [--parallel] [--work DIR] [--train.max_steps=60 ...]

Each ``run_config.json`` is one the pipeline wrote for a training stage (its method, its student,
teacher and data, every section). For each tree, ``train.py`` of that tree runs it as a fresh process
with the same settings as ``--section.field=value`` overrides; keys the tree's config does not have
(a baseline older than a field) are dropped and listed. The baseline is another checkout of the
repository, e.g. ``git archive <commit> | tar -x -C /tmp/before``. Within a round the order
alternates per stage (this tree first, then the baseline first for the next stage), so drift in the
machine's speed falls on both; ``--parallel`` runs the two at the same time instead (one core each,
for a VM whose speed drifts with its host's load). Extra ``--section.field=value`` arguments go to
every run (e.g. fewer steps). A stage is named after its config's last two folders (``gkd/s0``), with
more of them where two configs would otherwise share a name. Reported per run: the wall seconds of
the process (start-up, data, checkpoints included), the mean logged step time, and the last logged
loss, which must agree between the trees where the change is meant to leave results as they were.
Prints a table and last one JSON line.
"""
import argparse
import functools
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import _common  # also puts the repository root on sys.path

HERE = Path(_common.__file__).resolve().parent.parent


@functools.lru_cache(maxsize=None)
def _tree_fields(tree: Path) -> dict[str, set[str] | None]:
    """``{section: field names}`` of the tree's RunConfig (None for a top-level field), read in a child."""
    code = ("import dataclasses, json, typing; from distill.training.config import RunConfig; "
            "h = typing.get_type_hints(RunConfig); "
            "print(json.dumps({f.name: ([g.name for g in dataclasses.fields(h[f.name])] "
            "if dataclasses.is_dataclass(h[f.name]) else None) for f in dataclasses.fields(RunConfig)}))")
    out = subprocess.run([sys.executable, "-c", code], cwd=tree, env={**os.environ, "PYTHONPATH": str(tree)},
                         capture_output=True, text=True, check=True).stdout
    return {k: (set(v) if v is not None else None) for k, v in json.loads(out).items()}


def _value(v) -> str:
    if v is None:
        return "none"
    if isinstance(v, (list, tuple)):
        return ",".join(str(x) for x in v)
    return str(v)


def command(tree: Path, cfg: dict, out: Path, extra: list[str]) -> tuple[list[str], list[str]]:
    """The train.py command of ``tree`` for the stage ``cfg`` and the keys it had to drop."""
    fields = _tree_fields(tree)
    args, dropped = [], []
    for sec, val in cfg.items():
        if sec in ("method", "out"):
            continue
        if sec not in fields:
            dropped.append(sec)
        elif not isinstance(val, dict):
            args.append(f"--{sec}={_value(val)}")
        else:
            for k, v in val.items():
                if (sec, k) in (("model", "student"), ("model", "teacher"), ("data", "path")):
                    continue
                if fields[sec] is None or k not in fields[sec]:
                    dropped.append(f"{sec}.{k}")
                else:
                    args.append(f"--{sec}.{k}={_value(v)}")
    cmd = [sys.executable, str(tree / "train.py"), "--method", cfg["method"], "--data", cfg["data"]["path"],
           "--model", cfg["model"]["student"], "--out", str(out), "--overwrite"]
    if cfg["model"].get("teacher"):
        cmd += ["--teacher", cfg["model"]["teacher"]]
    return cmd + args + extra, dropped


def start(tree: Path, cfg: dict, out: Path, extra: list[str]) -> tuple:
    cmd, dropped = command(tree, cfg, out, extra)
    log = open(Path(f"{out}.stderr"), "w")
    proc = subprocess.Popen(cmd, cwd=tree, env={**os.environ, "PYTHONPATH": str(tree)},
                            stdout=subprocess.DEVNULL, stderr=log, text=True)
    return proc, log, time.perf_counter(), dropped


def wait_all(started: dict) -> dict:
    """``{name: end time}`` of started runs, each taken when that process exits (not when it is waited for)."""
    ends = {}
    while len(ends) < len(started):
        for name, (proc, *_rest) in started.items():
            if name not in ends and proc.poll() is not None:
                ends[name] = time.perf_counter()
        time.sleep(0.05)
    return ends


def finish(tree: Path, out: Path, started: tuple, end: float) -> dict:
    proc, log, t0, dropped = started
    code = proc.wait()
    seconds = end - t0
    log.close()
    if code:
        tail = Path(f"{out}.stderr").read_text()[-3000:]
        raise SystemExit(f"{tree}: train.py failed ({code}):\n{tail}")
    with open(out / "metrics.jsonl") as f:
        steps = [row for row in map(json.loads, f) if "t_step" in row]
    steps_s = sum(s["t_step"] for s in steps)
    return {"seconds": seconds, "steps": len(steps), "step_s": steps_s / max(len(steps), 1), "steps_s": steps_s,
            "rollout_s": sum(s.get("t_rollout") or 0.0 for s in steps),
            "last_loss": steps[-1]["loss"] if steps else None, "dropped": dropped}


def stage_names(paths: list[str]) -> list[str]:
    """A name per run config: its last two folders (``gkd/s0`` for ``runs/mini/gkd/s0/run_config.json``),
    with as many more of its folders as it takes to tell configs apart; the same file twice is refused."""
    folders, seen = [Path(p).resolve().parent.parts for p in paths], {}
    for path, folder in zip(paths, folders):
        if folder in seen:
            raise SystemExit(f"--run-config {seen[folder]} and {path} are the same run config")
        seen[folder] = path
    depth = 2
    while True:
        names = ["/".join(f[-depth:]) for f in folders]
        if len(set(names)) == len(names):
            return names
        depth += 1


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--run-config", action="append", required=True, help="a stage's run_config.json (repeatable)")
    p.add_argument("--baseline", default=None, help="another checkout of the repository to compare with")
    p.add_argument("--rounds", type=int, default=1)
    p.add_argument("--work", default=None, help="where the runs write (default: a temporary folder)")
    p.add_argument("--parallel", action="store_true",
                   help="run the two trees at the same time (one core each): on a VM whose speed drifts "
                        "(steal time), both then see the same machine")
    args, extra = p.parse_known_args(argv)
    bad = [a for a in extra if not (a.startswith("--") and "=" in a)]
    if bad:
        p.error(f"unrecognised arguments {bad}: extra arguments must look like --section.field=value")
    work = Path(args.work or tempfile.mkdtemp(prefix="bench_stage_time_"))
    trees = {"this tree": HERE}
    if args.baseline:
        trees["baseline"] = Path(args.baseline).resolve()
        if not (trees["baseline"] / "train.py").is_file():
            p.error(f"--baseline {args.baseline}: no train.py there (a checkout of the repository?)")
    results = {}
    flip = False
    names = stage_names(args.run_config)
    for rnd in range(args.rounds):
        for path, stage in zip(args.run_config, names):
            cfg = json.loads(Path(path).read_text())
            order = list(trees.items())[::-1] if flip else list(trees.items())
            flip = not flip
            outs = {name: work / f"{stage.replace('/', '.')}.{name.replace(' ', '_')}.r{rnd}" for name in trees}
            for o in outs.values():
                o.parent.mkdir(parents=True, exist_ok=True)
            done = {}
            if args.parallel:
                started = {name: start(tree, cfg, outs[name], extra) for name, tree in order}
                ends = wait_all(started)
                done = {name: finish(tree, outs[name], started[name], ends[name]) for name, tree in order}
            else:
                for name, tree in order:
                    one = {name: start(tree, cfg, outs[name], extra)}
                    done[name] = finish(tree, outs[name], one[name], wait_all(one)[name])
            for name, res in done.items():
                results.setdefault(stage, {}).setdefault(name, []).append(res)
                print(f"[{stage}] {name} round {rnd}: {res['seconds']:.1f} s, {res['step_s']:.3f} s/step "
                      f"(steps {res['steps_s']:.1f} s, of which rollouts {res['rollout_s']:.1f} s), "
                      f"last loss {res['last_loss']}" + (f", dropped {res['dropped']}" if res["dropped"] else ""),
                      flush=True)
    print(f"\n{platform.processor() or platform.machine()}, {os.cpu_count()} cores, "
          f"OMP_NUM_THREADS={os.environ.get('OMP_NUM_THREADS')}, OMP_WAIT_POLICY={os.environ.get('OMP_WAIT_POLICY')}")
    print("| stage | tree | wall s (each round) | steps s | rollouts s | last loss | wall speed-up | steps speed-up |")
    print("|---|---|---|---|---|---|---|---|")
    summary = {}
    for stage, by_tree in results.items():
        mean = {n: sum(r["seconds"] for r in rs) / len(rs) for n, rs in by_tree.items()}
        steps = {n: sum(r["steps_s"] for r in rs) / len(rs) for n, rs in by_tree.items()}
        for name, rs in by_tree.items():
            up = mean["baseline"] / mean[name] if "baseline" in mean else None
            up_steps = steps["baseline"] / steps[name] if "baseline" in steps else None
            walls = " / ".join(f"{r['seconds']:.1f}" for r in rs)
            print(f"| {stage} | {name} | {walls} | {steps[name]:.1f} | "
                  f"{sum(r['rollout_s'] for r in rs) / len(rs):.1f} | {rs[-1]['last_loss']:.9g} | "
                  + (f"{up:.2f}x" if up else "-") + " | " + (f"{up_steps:.2f}x" if up_steps else "-") + " |")
        same = len({r["last_loss"] for rs in by_tree.values() for r in rs}) == 1
        summary[stage] = {"seconds": {n: [round(r["seconds"], 1) for r in rs] for n, rs in by_tree.items()},
                          "speedup": (mean["baseline"] / mean["this tree"]) if "baseline" in mean else None,
                          "steps_speedup": (steps["baseline"] / steps["this tree"]) if "baseline" in steps else None,
                          "same_last_loss": same}
    print(json.dumps({"bench": "stage_time", "stages": summary, "parallel": args.parallel, "extra": extra}))
    return summary


if __name__ == "__main__":
    main()
