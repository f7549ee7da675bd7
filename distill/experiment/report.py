"""The pipeline's report: ``report.json``, ``report.md`` and the PNG figures of a run directory.

``report.json``:
  * ``recipe``, ``seeds`` (the student and teacher seeds and what a seed covers);
  * ``rows``: one per model and seed, ``{"name", "seed", "title", "params", "checkpoint", "n_frames",
    "n_parsed", "format_errors", "format_error_rate", "l2_per_step" (6 floats, m),
    "collision_per_step" ({method: 6 floats, %}), "stp3", "uniad"}`` for the names of
    ``distill.experiment.pipeline.ROW_NAMES`` (the constant-velocity row has ``seed`` null);
  * ``aggregate``: per name, each of ``METRICS`` as ``{"mean", "sd", "min", "max", "n", "values"}``
    over the seeds whose value exists (``n_missing``: seeds with no parsed frame);
  * ``closed_loop``: the same two levels for the closed-loop metrics (``CLOSED_METRICS``), with the
    expert replay as a row;
  * ``controls``: the capacity control and the learning-rate sweep, where the recipe ran them;
  * ``sweeps``: the val sweep of every training run; ``findings``: ``[{"id", "holds", "text"}]``;
  * ``stage_seconds``, ``wall_seconds``, ``figures``;
  * ``machine``: the machine that wrote the report (``machine_info``). On the CPU a model's floats
    depend on the machine's kernels, so a rerun elsewhere can give other digits for the same seeds.
Every path in it is relative to the run directory, so a script re-derives every figure from it.

The findings are computed from the numbers (the paper's three: ordering, closeness, dynamics, and
every row that failed), so the report says what this run shows and nothing else. ``sd`` is the
sample standard deviation (n - 1); a single seed has none. Figures need matplotlib (the ``plot``
extra); without it they are skipped and the report says so.
"""
from __future__ import annotations

import dataclasses
import json
import math
import os
import platform
from pathlib import Path

from planning_eval.files import atomic_path, atomic_write_text

__all__ = ["write_report", "constant_velocity_metrics", "machine_info", "findings", "aggregate", "METRICS",
           "CLOSED_METRICS", "COLLAPSE_RATE"]

_TITLES = {"teacher": "Teacher", "gkd": "GKD student", "rl": "RL student", "sft_student": "SFT student",
           "student_init": "Student before distillation", "constant_velocity": "Constant velocity",
           "expert": "Expert replay", "sft_long": "SFT student, teacher's budget",
           "gkd_long": "GKD student, teacher's budget",
           "gkd_best_lr": "GKD student, its best lr", "rl_best_lr": "RL student, its best lr",
           "sft_student_best_lr": "SFT student, its best lr"}
_KEYS = ("params", "checkpoint", "n_frames", "n_parsed", "format_errors", "format_error_rate", "l2_per_step",
         "collision_per_step", "stp3", "uniad")
_COLLISION = "box_overlap"
METRICS = {  # name -> (path into a metrics dict, label)
    "stp3_l2_1s": (("stp3", "l2", "1s"), "L2 1s"), "stp3_l2_2s": (("stp3", "l2", "2s"), "L2 2s"),
    "stp3_l2_3s": (("stp3", "l2", "3s"), "L2 3s"), "stp3_l2_avg": (("stp3", "l2", "avg"), "ST-P3 Avg L2"),
    "uniad_l2_avg": (("uniad", "l2", "avg"), "UniAD Avg L2"),
    "stp3_col_avg": (("stp3", "collision", _COLLISION, "avg"), "ST-P3 Avg Col. (%)"),
    "uniad_col_avg": (("uniad", "collision", _COLLISION, "avg"), "UniAD Avg Col. (%)"),
    "format_error_rate": (("format_error_rate",), "Fmt. Err."),
}
CLOSED_METRICS = {
    "collision_rate": (("aggregate", "collision_rate"), "collision rate"),
    "progress": (("aggregate", "progress"), "progress / expert"),
    "final_displacement_m": (("aggregate", "final_displacement_m"), "final displ. (m)"),
    "mean_tick_displacement_m": (("aggregate", "mean_tick_displacement_m"), "mean displ. (m)"),
    "max_lateral_deviation_m": (("aggregate", "max_lateral_deviation_m"), "max lat. dev. (m)"),
    "comfortable_rate": (("aggregate", "comfortable_rate"), "comfortable"),
    "parse_failure_rate": (("aggregate", "parse_failure_rate"), "parse failures"),
    "open_loop_stp3_l2_avg": (("open_loop", "stp3", "l2", "avg"), "open-loop ST-P3 L2, first frames"),
}
COLLAPSE_RATE = 0.5  # a run whose test answers fail to parse at least this often has collapsed
_ROW_ORDER = ("teacher", "gkd", "rl", "sft_student", "student_init", "constant_velocity", "expert")


def _get(d, path):
    for k in path:
        if not isinstance(d, dict) or d.get(k) is None:
            return None
        d = d[k]
    return d


def _num(v, digits: int = 3) -> str:
    return "-" if v is None else f"{v:.{digits}f}"


def _stat(values: list) -> dict:
    vals = [float(v) for v in values if v is not None]
    n = len(vals)
    mean = sum(vals) / n if n else None
    sd = math.sqrt(sum((v - mean) ** 2 for v in vals) / (n - 1)) if n > 1 else None
    return {"mean": mean, "sd": sd, "min": min(vals) if vals else None, "max": max(vals) if vals else None,
            "n": n, "n_missing": len(values) - n, "values": list(values)}


def aggregate(rows: list[dict], metrics: dict) -> dict:
    """``{name: {metric: _stat}}`` over the rows of each name (one per seed)."""
    names = list(dict.fromkeys(r["name"] for r in rows))
    return {name: {"n_seeds": sum(r["name"] == name for r in rows),
                   **{m: _stat([_get(r, path) for r in rows if r["name"] == name]) for m, (path, _) in metrics.items()}}
            for name in names}


def _pm(st: dict, digits: int = 3, pct: bool = False) -> str:
    """``mean ± sd`` (a percentage with ``pct``), ``-`` when no seed has a value."""
    if st is None or st["mean"] is None:
        return "-"
    f = 100.0 if pct else 1.0
    s = f"{f * st['mean']:.{digits}f}"
    if st["sd"] is not None:
        s += f" ± {f * st['sd']:.{digits}f}"
    return s + ("%" if pct else "")


def _seed_range(st: dict, digits: int = 3) -> str:
    return "" if st["n"] < 2 else f" ({st['min']:.{digits}f}-{st['max']:.{digits}f})"


# ---- findings ----------------------------------------------------------------------------------
def findings(agg: dict, rows: list[dict], sweeps: dict, closed: dict | None = None, controls: dict | None = None,
             primary_teacher: dict | None = None) -> list[dict]:
    """The paper's findings computed from the aggregate (module docstring); each ``{"id", "holds", "text"}``."""
    out = []

    def mean(name, metric):
        return (agg.get(name, {}).get(metric) or {}).get("mean")

    def desc(name, metric="stp3_l2_avg"):
        st = agg[name][metric]
        return f"{_TITLES[name]} {_pm(st)}{_seed_range(st)} m"

    # the teacher against constant velocity
    t, cv = mean("teacher", "stp3_l2_avg"), mean("constant_velocity", "stp3_l2_avg")
    if t is not None and cv is not None:
        out.append({"id": "teacher_vs_constant_velocity", "holds": t < cv,
                    "text": f"The teacher {'beats' if t < cv else 'does not beat'} the constant-velocity baseline on "
                            f"ST-P3 average L2: {desc('teacher')} vs {cv:.3f} m ({100 * (cv - t) / cv:+.0f}% of the "
                            f"baseline), teacher seeds: {agg['teacher']['n_seeds']}."})

    # 1. ordering teacher >= GKD >> RL
    parts, holds = [], []
    for metric, label in (("stp3_l2_avg", "ST-P3 L2"), ("uniad_l2_avg", "UniAD L2"),
                          ("stp3_col_avg", "ST-P3 collision")):
        t, g, r = (mean(n, metric) for n in ("teacher", "gkd", "rl"))
        if None in (t, g, r):
            parts.append(f"{label}: not computable (a row has no parsed frame)")
            holds.append(False)
            continue
        ok = t <= g < r
        holds.append(ok)
        sep = _separated(agg["gkd"][metric], agg["rl"][metric])
        parts.append(f"{label} {'holds' if ok else 'does not hold'} (teacher {_pm(agg['teacher'][metric])}, GKD "
                     f"{_pm(agg['gkd'][metric])}, RL {_pm(agg['rl'][metric])}"
                     + (f"; RL / GKD = {r / g:.2f}x" if g > 0 else "") + (f"; GKD and RL {sep}" if sep else "") + ")")
    if parts:
        out.append({"id": "ordering", "holds": all(holds),
                    "text": "Finding 1, ordering teacher >= GKD >> RL (means over seeds): " + "; ".join(parts) + "."})

    # 2. closeness: GKD's gap to the teacher, the share of the start-to-teacher gap each method closes
    teacher_l2 = (primary_teacher or {}).get("stp3_l2_avg", mean("teacher", "stp3_l2_avg"))
    per_seed = {}
    for r in rows:
        if r["seed"] is not None and r["name"] in ("gkd", "rl", "sft_student", "student_init"):
            per_seed.setdefault(r["seed"], {})[r["name"]] = _get(r, METRICS["stp3_l2_avg"][0])
    if teacher_l2 is not None and per_seed:
        gaps = _stat([(v["gkd"] - teacher_l2) / teacher_l2 if v.get("gkd") is not None else None
                      for v in per_seed.values()])
        shares = {}
        for m in ("gkd", "rl", "sft_student"):
            shares[m] = _stat([(v["student_init"] - v[m]) / (v["student_init"] - teacher_l2)
                               if None not in (v.get(m), v.get("student_init")) and v["student_init"] != teacher_l2
                               else None for v in per_seed.values()])
        text = (f"Finding 2, closeness: GKD is {_pm(gaps, 1, pct=True)} above its teacher on ST-P3 L2 (the paper: 5%; "
                f"target here: within 15%, {'met' if gaps['mean'] is not None and gaps['mean'] <= 0.15 else 'not met'})"
                "; share of the gap from the student's start to the teacher closed: "
                + ", ".join(f"{_TITLES[m]} {_pm(s, 2)}" for m, s in shares.items()) + ".")
        out.append({"id": "closeness", "holds": gaps["mean"] is not None and gaps["mean"] <= 0.15, "text": text,
                    "gkd_gap": gaps, "gap_share_closed": shares})

    # 3. dynamics: the best checkpoint's epoch and whether each run improves at every checkpoint
    dyn, facts = {}, []
    for m in ("gkd", "rl", "sft_student"):
        runs = {k: v for k, v in sweeps.items() if k.split(".")[0] == f"{m}_sweep" and len(k.split(".")) == 2}
        if not runs:
            continue
        best_epochs, steady = [], 0
        for sweep in runs.values():
            l2 = [r["stp3_l2_avg"] for r in sweep["rows"]]
            best_epochs.append(sweep["best_name"])
            steady += all(a is not None and b is not None and b <= a for a, b in zip(l2, l2[1:]))
        counts = {e: best_epochs.count(e) for e in dict.fromkeys(best_epochs)}
        n_ckpt = len(next(iter(runs.values()))["rows"])
        dyn[m] = {"best": counts, "steady": steady, "n": len(runs), "checkpoints": n_ckpt}
        facts.append(f"{_TITLES[m]}: best checkpoint " + ", ".join(f"{e} in {c}/{len(runs)}" for e, c in counts.items())
                     + f"; val L2 improves at every one of its {n_ckpt} checkpoints in {steady}/{len(runs)} seeds")
    if dyn:
        paper = None
        if "gkd" in dyn and "rl" in dyn:
            last = f"epoch_{dyn['gkd']['checkpoints']}"
            gkd_late = dyn["gkd"]["best"].get(last, 0) * 2 > dyn["gkd"]["n"]
            rl_early = sum(c for e, c in dyn["rl"]["best"].items() if e != f"epoch_{dyn['rl']['checkpoints']}") * 2 \
                > dyn["rl"]["n"]
            paper = gkd_late and rl_early
            facts.append(f"the paper's dynamics (RL peaks early, GKD improves to its last epoch) "
                         f"{'hold' if paper else 'do not hold'} in the majority of seeds")
        out.append({"id": "dynamics", "holds": paper, "text": "Finding 3, dynamics: " + "; ".join(facts) + ".",
                    "runs": dyn})

    # every row that failed: format-error collapse
    for m in ("gkd", "rl", "sft_student", "student_init"):
        mine = [r for r in rows if r["name"] == m]
        bad = [r for r in mine if (r.get("format_error_rate") or 0) >= COLLAPSE_RATE]
        if not mine:
            continue
        if bad:
            when = []
            for r in bad:
                sweep = sweeps.get(f"{m}_sweep.s{r['seed']}")
                first = next((c["name"] for c in (sweep or {}).get("rows", [])
                              if c["format_error_rate"] >= COLLAPSE_RATE), None)
                when.append(f"seed {r['seed']}: {100 * r['format_error_rate']:.0f}% on test"
                            + (f", from {first} on val" if first else ""))
            out.append({"id": f"collapse_{m}", "holds": True,
                        "text": f"{_TITLES[m]} collapsed (at least {100 * COLLAPSE_RATE:.0f}% format errors) in "
                                f"{len(bad)} of {len(mine)} seeds: " + "; ".join(when) + "; its L2 is over the "
                                "frames it parsed, the seeds without a parsed frame left out of the mean."})
    if not any(f["id"].startswith("collapse_") for f in out):
        out.append({"id": "collapse", "holds": False,
                    "text": f"No student run collapsed: every seed of every row parses at least "
                            f"{100 * (1 - COLLAPSE_RATE):.0f}% of the test frames."})

    # controls
    for f in _control_findings(agg, controls, teacher_l2):
        out.append(f)
    # closed loop
    if closed:
        f = _closed_finding(closed)
        if f:
            out.append(f)
    return out


def _separated(a: dict, b: dict) -> str:
    """Whether two seed spreads overlap (mean ± sd), for the ordering's text."""
    if a["sd"] is None or b["sd"] is None:
        return ""
    apart = a["mean"] + a["sd"] < b["mean"] - b["sd"] or b["mean"] + b["sd"] < a["mean"] - a["sd"]
    return "separated by more than their spread" if apart else "within each other's spread"


def _control_findings(agg: dict, controls: dict | None, teacher_l2) -> list[dict]:
    if not controls:
        return []
    out = []
    long_row = next((r for r in controls.get("rows", []) if r["name"] == "sft_long"), None)
    if long_row is not None and teacher_l2:
        l2 = _get(long_row, METRICS["stp3_l2_avg"][0])
        sft = (agg.get("sft_student", {}).get("stp3_l2_avg") or {}).get("mean")
        if l2 is not None:
            gap = (l2 - teacher_l2) / teacher_l2
            gkd_row = next((r for r in controls.get("rows", []) if r["name"] == "gkd_long"), None)
            gkd_l2 = _get(gkd_row, METRICS["stp3_l2_avg"][0]) if gkd_row else None
            gkd_gap = (gkd_l2 - teacher_l2) / teacher_l2 if gkd_l2 is not None else None
            gkd_short = (agg.get("gkd", {}).get("stp3_l2_avg") or {}).get("values", [None])[0]
            gkd_text = ""
            if gkd_row is not None:
                gkd_text = (f"; GKD for as long (the teacher's examples and epochs, from the warm-up) reaches "
                            f"{_num(gkd_l2)} m" + (f", {100 * gkd_gap:+.0f}%" if gkd_gap is not None else "")
                            + (f" (the short GKD run of the same seed: {gkd_short:.3f} m)" if gkd_short else ""))
            best_gap = min(g for g in (gap, gkd_gap) if g is not None)
            limit = best_gap > 0.15
            out.append({"id": "capacity", "holds": not limit, "capacity_gap": gap, "gkd_long_gap": gkd_gap,
                        "text": f"Capacity control: the student trained on the ground truth for as long as the "
                                f"teacher (the same examples and steps) reaches {l2:.3f} m, {100 * gap:+.0f}% against "
                                f"the teacher's {teacher_l2:.3f} m"
                                + (f" (the short SFT student: {sft:.3f} m)" if sft is not None else "") + gkd_text
                                + (": with the teacher's whole budget no run of this student comes within 15% of the "
                                   "teacher (the closest: " + f"{100 * best_gap:+.0f}%)." if limit else
                                   ": at this size a student can get within 15% of the teacher; what the methods "
                                   "lose is their training budget or their signal.")})
    best = controls.get("best_lr")
    if best:
        parts, at_best, val = [], {}, {}
        for m, lr in best.items():
            row = next((r for r in controls["rows"] if r["name"] == f"{m}_best_lr"), None)
            l2 = at_best[m] = _get(row, METRICS["stp3_l2_avg"][0]) if row else None
            paper = (agg.get(m, {}).get("stp3_l2_avg") or {}).get("values", [None])[0]
            val[m] = _lr_val((controls.get("val_per_lr") or {}).get(m, []))
            tried = ", ".join(val[m])
            parts.append(f"{_TITLES[m]} lr {lr:g}: {_num(l2)} m (at the shared lr: {_num(paper)} m"
                         + (f"; val per lr: {tried}" if tried else "") + ")")
        ratio = ""
        if at_best.get("gkd") and at_best.get("rl"):
            ratio = f" At each method's best lr, RL / GKD = {at_best['rl'] / at_best['gkd']:.2f}x."
        out.append({"id": "lr_sweep", "holds": None, "best_lr": best, "val_per_lr": val,
                    "text": "Learning-rate sweep (first student seed, chosen on val, scored on test): "
                            + "; ".join(parts) + "." + ratio})
    return out


def _lr_val(per_lr: list[dict]) -> list[str]:
    """``["3e-4: 1.832", "1e-3 (shared): 2.143", "3e-3: collapsed (100% format errors)"]`` for one
    method, from ``test_controls``' ``val_per_lr`` (each rate's best checkpoint on val)."""
    out = []
    for c in per_lr:
        name = f"{c['lr']:g}" + (" (shared)" if c["shared"] else "")
        fmt, l2 = c["format_error_rate"], c["stp3_l2_avg"]
        if l2 is None or (fmt is not None and fmt >= COLLAPSE_RATE):
            out.append(f"{name}: collapsed ({100 * (fmt or 1.0):.0f}% format errors at its best checkpoint)")
        else:
            out.append(f"{name}: {l2:.3f}")
    return out


def _grad_norm_finding(curves: dict) -> dict | None:
    """The students' gradient norms before clipping, from their runs' ``metrics.jsonl`` (``curves``:
    ``_training_curves``).

    Per method, over the logged steps of every seed's run at the shared learning rate: the median
    norm and the share of steps above the run's clip (``train.grad_clip`` of its run_config.json).
    A method clipped at every step takes steps of a fixed length whatever its gradient says, which
    is what the learning-rate sweep then tests.
    """
    stats = {}
    for name in ("gkd", "rl", "sft_student"):
        norms, clipped = [], 0
        for run, curve in curves.get(name, []):
            if not (run / "run_config.json").is_file():
                continue
            clip = json.loads((run / "run_config.json").read_text())["train"].get("grad_clip")
            for row in curve:
                g = row.get("grad_norm")
                if g is not None:
                    norms.append(float(g))
                    clipped += clip is not None and g > clip
        if norms:
            norms.sort()
            stats[name] = {"median": norms[len(norms) // 2], "max": norms[-1], "clipped_share": clipped / len(norms),
                           "logged_steps": len(norms)}
    if not stats:
        return None
    parts = [f"{_TITLES[n]} median {st['median']:.2f} (max {st['max']:.2f}), above the clip in "
             f"{100 * st['clipped_share']:.0f}% of {st['logged_steps']} logged steps" for n, st in stats.items()]
    return {"id": "grad_norm", "holds": None, "grad_norm": stats,
            "text": "Gradient norms before clipping (every seed's run at the shared lr): " + "; ".join(parts) + "."}


def _closed_finding(closed: dict) -> dict | None:
    agg = closed["aggregate"]
    need = ("gkd", "rl", "sft_student")
    if not all(n in agg for n in need):
        return None

    def m(name, metric):
        return agg[name][metric]["mean"]

    parts = []
    for name in ("gkd", "rl"):
        ol_s, ol_m = m("sft_student", "open_loop_stp3_l2_avg"), m(name, "open_loop_stp3_l2_avg")
        cl_s, cl_m = m("sft_student", "mean_tick_displacement_m"), m(name, "mean_tick_displacement_m")
        if None in (ol_s, ol_m, cl_s, cl_m) or ol_m == 0 or cl_m == 0:
            parts.append(f"{_TITLES[name]}: not computable")
            continue
        parts.append(f"{_TITLES[name]} vs SFT student: open loop (first frames) SFT / {name.upper()} = "
                     f"{ol_s / ol_m:.2f}x, closed loop (mean displacement from the expert) {cl_s / cl_m:.2f}x, "
                     f"collision rate {_pm(agg[name]['collision_rate'], 2)} vs "
                     f"{_pm(agg['sft_student']['collision_rate'], 2)}")
    g = agg["gkd"]
    widen, apart = None, ""
    ol = (m("sft_student", "open_loop_stp3_l2_avg"), m("gkd", "open_loop_stp3_l2_avg"))
    cl = (m("sft_student", "mean_tick_displacement_m"), m("gkd", "mean_tick_displacement_m"))
    if None not in ol + cl and ol[1] and cl[1]:
        widen = cl[0] / cl[1] > ol[0] / ol[1]
        apart = _separated(agg["gkd"]["mean_tick_displacement_m"], agg["sft_student"]["mean_tick_displacement_m"])
    spread = ""
    if apart:
        spread = (f"; in closed loop GKD's and the SFT student's mean displacements are {apart} "
                  f"({_pm(agg['gkd']['mean_tick_displacement_m'], 2)} vs "
                  f"{_pm(agg['sft_student']['mean_tick_displacement_m'], 2)} m)")
    # the finding holds only where the widening is larger than the seeds' spread
    holds = None if widen is None else bool(widen and apart.startswith("separated"))
    return {"id": "closed_loop", "holds": holds, "widens": widen,
            "text": "Closed loop: " + "; ".join(parts) + ". The closed loop "
                    + ("widens" if widen else "does not widen" if widen is not None else "leaves undetermined")
                    + " the gap between GKD and the SFT student (a ratio above 1 favours the on-policy student; "
                    f"GKD seeds: {g['n_seeds']}){spread}."}


# ---- figures -----------------------------------------------------------------------------------
def _seed_runs(out: Path, name: str) -> list[Path]:
    """The run folders of row ``name`` at the shared learning rate, one per seed (``s0``, ``t1``, ...)."""
    runs = sorted((out / name).glob("[st][0-9]*")) if (out / name).is_dir() else []
    return [r for r in runs if "_lr" not in r.name]


def _load_curve(run_dir: Path) -> list[dict]:
    path = run_dir / "metrics.jsonl"
    if not path.is_file():
        return []
    with open(path) as f:
        return [json.loads(line) for line in f if line.strip()]


CURVE_ROWS = ("teacher", "student_init", "gkd", "rl", "sft_student")  # the rows with a training run per seed


def _training_curves(out: Path) -> dict[str, list[tuple[Path, list[dict]]]]:
    """Row name -> [(run folder, its metrics.jsonl rows)] per seed at the shared learning rate, read
    once for the findings and the figures."""
    return {name: [(run, _load_curve(run)) for run in _seed_runs(out, name)] for name in CURVE_ROWS}


_COLOURS = {"teacher": "tab:blue", "gkd": "tab:green", "rl": "tab:red", "sft_student": "tab:orange",
            "student_init": "tab:grey", "constant_velocity": "tab:purple", "expert": "black"}


def _figures(out: Path, recipe, sweeps: dict, results: dict, curves: dict) -> tuple[list[str], str | None]:
    try:
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.figure import Figure
    except ImportError:
        return [], "matplotlib is not installed (pip install -e '.[plot]'): figures skipped"
    import numpy as np

    from planning_eval import layout, load_info, load_messages
    from planning_eval.figures import pick_frame, plot_closed_loop, plot_frame
    from planning_eval.loaders import load_predictions

    made = []
    s0, t0 = recipe.student_seeds[0], recipe.primary_teacher_seed
    # 1. qualitative: a hard turn of the test split, every model's plan (first seeds)
    records = load_info(layout.info_file(out / "data"))
    tokens = [r["token"] for r in load_messages(layout.split_file(out / "data", "test"))]
    preds = {}
    for name, stage in (("teacher", f"teacher.t{t0}"), ("gkd", f"gkd.s{s0}"), ("rl", f"rl.s{s0}"),
                        ("sft_student", f"sft_student.s{s0}")):
        path = out / "eval" / "test" / stage / "pred.pkl"
        if path.is_file():
            preds[_TITLES[name]] = load_predictions(path)  # the restricted unpickler
    usable = {k: v for k, v in preds.items() if v}
    try:
        token = pick_frame(records, "turn", tokens=tokens, predictions=usable)
    except ValueError:  # no frame parsed by every model: the hardest turn, models that parsed it
        token = pick_frame(records, "turn", tokens=tokens)
    plot_frame(records[token], {k: v.get(token) for k, v in preds.items()}, out / "qualitative.png",
               title=f"test frame {token[:8]}: ground truth vs each model (seed {s0})")
    made.append("qualitative.png")

    # 2. training curves: loss and KL estimate per step, one line per seed
    fig = Figure(figsize=(11, 4), dpi=120)
    FigureCanvasAgg(fig)
    ax_loss, ax_kl = fig.add_subplot(1, 2, 1), fig.add_subplot(1, 2, 2)
    for name in CURVE_ROWS:
        for k, (_, curve) in enumerate(curves[name]):
            if not curve:
                continue
            steps = [c["step"] for c in curve]
            label = _TITLES[name] if k == 0 else None
            ax_loss.plot(steps, [c["loss"] for c in curve], label=label, linewidth=0.8, color=_COLOURS[name])
            if name in ("gkd", "rl"):
                ax_kl.plot(steps, [c["kl_estimate"] for c in curve], label=label, linewidth=0.8, color=_COLOURS[name])
    ax_loss.set(xlabel="optimizer step", ylabel="training loss", title="loss per step (each run's own objective)")
    ax_loss.set_yscale("symlog", linthresh=1e-2)  # the RL objective is negative
    ax_kl.set(xlabel="optimizer step", ylabel="mean log pS(y) - log pT(y)", title="KL estimate on trained tokens")
    for ax in (ax_loss, ax_kl):
        ax.grid(True, linewidth=0.3)
        _legend(ax)
    _save(fig, out / "training_curves.png")
    made.append("training_curves.png")

    # 3. the checkpoint sweep on val: every seed thin, the mean thick
    fig = Figure(figsize=(6, 4), dpi=120)
    FigureCanvasAgg(fig)
    ax = fig.add_subplot(1, 1, 1)
    for name in ("teacher", "gkd", "rl", "sft_student"):
        runs = [v for k, v in sweeps.items() if k.split(".")[0] == f"{name}_sweep" and len(k.split(".")) == 2]
        series = [[r["stp3_l2_avg"] for r in v["rows"]] for v in runs]
        for k, vals in enumerate(series):
            pts = [(i + 1, v) for i, v in enumerate(vals) if v is not None]
            if pts:
                ax.plot(*zip(*pts), "-", color=_COLOURS[name], linewidth=0.5, alpha=0.5)
        n = max((len(v) for v in series), default=0)
        means = [(i + 1, sum(c) / len(c)) for i in range(n)
                 if (c := [v[i] for v in series if i < len(v) and v[i] is not None])]
        if means:
            ax.plot(*zip(*means), "-o", label=_TITLES[name], color=_COLOURS[name], markersize=3)
    ax.set(xlabel="checkpoint (epoch)", ylabel="val ST-P3 avg L2 (m)",
           title="checkpoint sweep on val (thin: each seed; thick: mean)")
    ax.grid(True, linewidth=0.3)
    _legend(ax)  # a smoke run's checkpoints may parse no frame: nothing drawn, no legend
    _save(fig, out / "checkpoint_sweep.png")
    made.append("checkpoint_sweep.png")

    # 4. closed loop: the first seed's models and the references on the first episodes
    paths = {}
    ref = results.get("closed_loop_reference", {}).get("rows", {})
    mine = results.get(f"closed_loop.s{s0}", {}).get("rows", {})
    for title, row in ((_TITLES["teacher"], ref.get(f"teacher.t{t0}")), (_TITLES["gkd"], mine.get(f"gkd.s{s0}")),
                       (_TITLES["rl"], mine.get(f"rl.s{s0}")), (_TITLES["sft_student"], mine.get(f"sft_student.s{s0}")),
                       (_TITLES["constant_velocity"], ref.get("constant_velocity"))):
        if row is not None:
            paths[title] = np.asarray(row["paths"])
    if paths:
        from planning_eval import closed_loop as sim
        from planning_eval import synthetic

        episodes = synthetic.generate_episodes(recipe.closed_loop_episodes, recipe.closed_loop_seed,
                                               duration=recipe.closed_loop_duration, max_objects=recipe.max_objects)
        # the objects each drive came near (the episodes' road holds many more)
        shown = [sim.near_drive_view(ep, *(p[e] for p in paths.values()))
                 for e, ep in enumerate(episodes[: len(next(iter(paths.values())))])]
        plot_closed_loop(shown, paths, out / "closed_loop.png")
        made.append("closed_loop.png")
    return made, None


def _legend(ax) -> None:
    if ax.get_legend_handles_labels()[0]:
        ax.legend(fontsize=8)


def _save(fig, path: Path) -> None:
    with atomic_path(path) as tmp:
        fig.savefig(tmp, bbox_inches="tight", format="png")


# ---- the report ----------------------------------------------------------------------------------
def _split(stage_row: str) -> tuple[str, int | None]:
    """``gkd.s1`` -> (``gkd``, 1); ``teacher.t0`` -> (``teacher``, 0)."""
    base, _, tag = stage_row.partition(".")
    return base, int(tag[1:]) if tag else None


def _rows(results: dict, prefix: str) -> list[dict]:
    rows = []
    for stage, res in results.items():
        if stage.split(".")[0] != prefix:
            continue
        for key, m in res["rows"].items():
            name, seed = _split(key)
            rows.append({"name": name, "seed": seed, "title": _TITLES.get(name, name),
                         **({k: m.get(k) for k in _KEYS} if prefix == "test" else m)})
    return rows


def _ordered(rows: list[dict]) -> list[dict]:
    order = {n: i for i, n in enumerate(_ROW_ORDER)}
    return sorted(rows, key=lambda r: (order.get(r["name"], len(order)), r["seed"] if r["seed"] is not None else -1))


def _aggregate_table(agg: dict, metrics: dict, names) -> list[str]:
    cols = list(metrics)
    head = "| Method | seeds | " + " | ".join(metrics[c][1] for c in cols) + " |"
    lines = [head, "|" + "---|" * (len(cols) + 2)]
    for name in names:
        if name not in agg:
            continue
        a = agg[name]
        cells = []
        for c in cols:
            pct = c in ("format_error_rate", "collision_rate", "comfortable_rate", "parse_failure_rate")
            cell = _pm(a[c], 1 if pct else 3, pct=pct)
            if a[c]["n"] == 0:
                cell = "n/a (no frame parsed)"
            elif a[c]["n_missing"]:
                cell += f" ({a[c]['n_missing']} of {a[c]['n'] + a[c]['n_missing']} seeds n/a)"
            cells.append(cell)
        lines.append(f"| {_TITLES.get(name, name)} | {a['n_seeds']} | " + " | ".join(cells) + " |")
    return lines


def machine_info() -> dict:
    """What the report records of the machine writing it: OS, architecture, CPU (its model name and,
    on Linux x86, family and model numbers from /proc/cpuinfo), cores, torch's CPU capability (the
    vector kernels it runs: AVX2, AVX512, ...), Python, torch, and the GPU if one is visible."""
    import torch

    cpu = platform.processor() or None
    try:
        with open("/proc/cpuinfo") as f:
            info = dict(line.split(":", 1) for line in f.read().split("\n\n")[0].splitlines() if ":" in line)
        info = {k.strip(): v.strip() for k, v in info.items()}
        if "model name" in info:
            cpu = info["model name"] + (f" (family {info['cpu family']}, model {info['model']})"
                                        if "cpu family" in info and "model" in info else "")
    except OSError:
        pass
    return {"system": platform.system(), "arch": platform.machine(), "cpu": cpu, "cores": os.cpu_count(),
            "cpu_capability": torch.backends.cpu.get_cpu_capability(), "python": platform.python_version(),
            "torch": torch.__version__,
            "gpu": torch.cuda.get_device_name(0) if torch.cuda.is_available() else None}


def _machine_line(m: dict) -> str:
    parts = [f"{m['system']} {m['arch']}", m["cpu"] or "CPU unknown", f"{m['cores']} cores",
             f"torch CPU capability {m['cpu_capability']}", f"Python {m['python']}", f"torch {m['torch']}"]
    if m["gpu"]:
        parts.append(f"GPU {m['gpu']}")
    return ("Written on: " + ", ".join(parts) + ". Stages reused from an earlier invocation ran where it ran. "
            "On the CPU these models' floats depend on the machine's kernels, so another machine can give "
            "other digits for the same seeds.")


def constant_velocity_metrics(data: Path, split: str) -> dict:
    """``planning_eval.metrics.score`` of the constant-velocity baseline on every frame of ``split``."""
    from planning_eval import baselines, layout, load_ground_truth, load_info, load_messages
    from planning_eval.metrics import score

    tokens = [r["token"] for r in load_messages(layout.split_file(data, split))]
    records = load_info(layout.info_file(data))
    return score(baselines.predict("constant_velocity", records, tokens),
                 load_ground_truth(layout.gt_dir(data, split, must_exist=True), tokens=tokens), tokens=tokens)


def write_report(out: Path, recipe, results: dict, *, wall_seconds: float | None = None) -> dict:
    """Write report.json / report.md / figures for a finished pipeline run; returns the report dict."""
    from planning_eval.loaders import write_json
    from planning_eval.metrics import format_table

    out = Path(out)
    rows = _rows(results, "test")
    cv = constant_velocity_metrics(out / "data", "test")
    rows.append({"name": "constant_velocity", "seed": None, "title": _TITLES["constant_velocity"], "params": 0,
                 **{k: cv.get(k) for k in _KEYS if k != "params"}, "checkpoint": None})
    rows = _ordered(rows)
    agg = aggregate(rows, METRICS)
    sweeps = {k: v for k, v in results.items() if "_sweep" in k.split(".")[0]}
    closed = None
    if any(k.split(".")[0] in ("closed_loop", "closed_loop_reference") for k in results):
        crow = _ordered(_rows(results, "closed_loop") + _rows(results, "closed_loop_reference"))
        for r in crow:
            r.pop("paths", None)
        closed = {"rows": crow, "aggregate": aggregate(crow, CLOSED_METRICS)}
    controls = None
    if "test_controls" in results:
        crows = [{"name": _split(k)[0], "seed": _split(k)[1], "title": _TITLES.get(_split(k)[0], k),
                  **{f: m.get(f) for f in _KEYS}} for k, m in results["test_controls"]["rows"].items()]
        controls = {"rows": crows, **{k: results["test_controls"].get(k) for k in ("best_lr", "val_per_lr")}}
    primary = next((r for r in rows if r["name"] == "teacher" and r["seed"] == recipe.primary_teacher_seed), None)
    facts = findings(agg, rows, sweeps, closed, controls,
                     {"stp3_l2_avg": _get(primary, METRICS["stp3_l2_avg"][0])} if primary else None)
    curves = _training_curves(out)
    grad = _grad_norm_finding(curves)
    if grad:
        facts.append(grad)
    figures, note = _figures(out, recipe, sweeps, results, curves)
    stage_seconds = {k: round(v["seconds"], 1) for k, v in results.items()}
    report = {
        "recipe": dataclasses.asdict(recipe),
        "seeds": {"students": list(recipe.student_seeds), "teachers": list(recipe.teacher_seeds),
                  "teacher_of_the_students": recipe.primary_teacher_seed,
                  "covers": "a student seed: the student's random initialisation, its data order and its rollouts' "
                            "sampling (warm-up and the three runs); a teacher seed: the teacher's initialisation and "
                            "data order; the data, tokenizer and the teacher of the students are shared"},
        "rows": rows, "aggregate": agg, "closed_loop": closed, "controls": controls,
        "sweeps": sweeps, "findings": facts, "stage_seconds": stage_seconds,
        "wall_seconds": None if wall_seconds is None else round(wall_seconds, 1), "figures": figures,
        "machine": machine_info(),
    }
    write_json(out / "report.json", report, indent=1)

    teacher_params = primary["params"] if primary else 0
    student_params = next((r["params"] for r in rows if r["name"] == "student_init"), 0)
    n_s, n_t = len(recipe.student_seeds), len(recipe.teacher_seeds)
    lines = [
        f"# drive-distill pipeline report: recipe `{recipe.name}`",
        "",
        f"Synthetic GPT-Driver scenes: {recipe.num_train} train / {recipe.num_val} val / {recipe.num_test} test "
        f"frames (seed {recipe.data_seed}). Teacher `{recipe.teacher_model}` ({teacher_params:,} parameters), "
        f"students `{recipe.student_model}` ({student_params:,} parameters, "
        f"{teacher_params / max(student_params, 1):.1f}x smaller). Best checkpoints chosen on val, scored here on "
        f"the held-out test split; greedy decoding, {recipe.max_new_tokens} new tokens. Tokenizer: a "
        f"{results.get('tokenizer', {}).get('size', '?')}-token BPE, numbers cut as `{recipe.tokenizer_numbers}` "
        f"(distill.qwen3.tokenizer). Chat template `{recipe.chat_template}` (distill.qwen3.chat); GKD and RL losses "
        f"normalised `{recipe.distill_loss_norm}` (train.loss_norm), the SFT stages `global`.",
        "",
        f"Seeds: {n_s} student seed(s) {list(recipe.student_seeds)}, {n_t} teacher seed(s) "
        f"{list(recipe.teacher_seeds)}" + (" (the teacher row is a single seed)" if n_t == 1 else "")
        + f". {report['seeds']['covers'][0].upper() + report['seeds']['covers'][1:]}. Cells: mean ± sample "
        "standard deviation over the seeds.",
        "",
        _machine_line(report["machine"]),
        "",
        "## Open loop (test split), mean ± sd over seeds",
        "",
        *_aggregate_table(agg, METRICS, _ROW_ORDER),
        "",
        "## What this run shows",
        "",
        *[f"- {f['text']}" for f in facts],
        "",
    ]
    if closed:
        cfg = closed["rows"][0]["config"]
        lines += [
            f"## Closed loop: {recipe.closed_loop_episodes} synthetic episodes of {recipe.closed_loop_duration:g} s, "
            f"re-planning every {recipe.closed_loop_replan_every:g} s (planning_eval.closed_loop)",
            "",
            f"Tracker `{cfg['tracker']}`, fallback `{cfg['fallback']}`; non-reactive agents. Collision rate, "
            "comfortable and parse failures are fractions of episodes (parse failures: of planner calls); "
            "displacements from the expert's path in m; the last column is the open-loop ST-P3 L2 of the same "
            "model on the episodes' first frames.",
            "",
            *_aggregate_table(closed["aggregate"], CLOSED_METRICS, _ROW_ORDER),
            "",
        ]
    if controls:
        lines += ["## Controls (first student seed)", "",
                  format_table([(r["title"], r) for r in controls["rows"]]), ""]
    lines += [
        "## Every seed (test split)",
        "",
        format_table([(r["title"] + (f" (seed {r['seed']})" if r["seed"] is not None else ""), r) for r in rows]),
        "## Checkpoints (val ST-P3 avg L2 per checkpoint; chosen)",
        "",
        "| Run | chosen | per checkpoint |",
        "|---|---|---|",
        *[f"| {k.replace('_sweep', '')} | {v['best_name']} | "
          + ", ".join(f"{r['name']}: {_num(r['stp3_l2_avg'])}" for r in v["rows"]) + " |" for k, v in sweeps.items()],
        "",
        "## Wall time per stage",
        "",
        "| stage | seconds | threads |",
        "|---|---|---|",
        *[f"| {k} | {v['seconds']:.0f} | {v.get('threads', '-')} |" for k, v in results.items()],
        f"| sum of stages | {sum(v['seconds'] for v in results.values()):.0f} | |",
        *([f"| wall time of the pipeline (summed over its invocations) | {wall_seconds:.0f} | |"]
          if wall_seconds is not None else []),
        "",
        "## Figures",
        "",
        *([f"![{f}]({f})" for f in figures] or [note or "none"]),
        "",
    ]
    atomic_write_text(out / "report.md", "\n".join(lines))
    return report
