"""The report's rows and their aggregation over seeds.

Contract: a row is one model (or baseline) and seed, ``{"name", "seed", "title", ...metrics}``, read
from the ``rows`` of the stage results (keyed ``<name>.<seed tag>``, read by
``distill.experiment.recipes.split_name``); ``aggregate`` gives per name, each metric as
``{"mean", "sd", "min", "max", "n", "n_missing", "values"}`` over the seeds whose value exists
(``sd``: the sample standard deviation, n - 1; a single seed has none).
"""
from __future__ import annotations

import math

from distill.experiment.recipes import split_name

__all__ = ["TITLES", "KEYS", "METRICS", "CLOSED_METRICS", "DRAFT_METRICS", "ROW_ORDER", "get", "num", "stat",
           "aggregate", "pm",
           "seed_range", "stage_rows", "ordered", "aggregate_table"]

TITLES = {"teacher": "Teacher", "gkd": "GKD student", "rl": "RL student", "sft_student": "SFT student",
          "student_init": "Student before distillation", "constant_velocity": "Constant velocity",
          "prompt_physics": "Prompt physics (learns nothing)", "floor": "Learnable floor (estimate)",
          "expert": "Expert replay", "sft_long": "SFT student, teacher's budget",
          "gkd_long": "GKD student, teacher's budget",
          "gkd_best_lr": "GKD student, its best lr", "rl_best_lr": "RL student, its best lr",
          "sft_student_best_lr": "SFT student, its best lr"}
KEYS = ("params", "checkpoint", "n_frames", "n_parsed", "format_errors", "format_error_rate", "l2_per_step",
        "collision_per_step", "stp3", "uniad")  # what a test row keeps of its stage's metrics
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
DRAFT_METRICS = {  # each student as the teacher's draft (the drafts stage)
    "acceptance_rate": (("acceptance_rate",), "acceptance rate"),
    "tokens_per_pass": (("tokens_per_pass",), "tokens per teacher pass"),
    "wall_ratio": (("wall_ratio",), "teacher alone / with the draft (wall time)"),
    "k": (("k",), "k (chosen on val)"),
}
ROW_ORDER = ("teacher", "gkd", "rl", "sft_student", "student_init", "constant_velocity", "prompt_physics", "floor",
             "expert")
_PERCENT = ("format_error_rate", "collision_rate", "comfortable_rate", "parse_failure_rate")


def get(d, path):
    for k in path:
        if not isinstance(d, dict) or d.get(k) is None:
            return None
        d = d[k]
    return d


def num(v, digits: int = 3) -> str:
    return "-" if v is None else f"{v:.{digits}f}"


def stat(values: list) -> dict:
    vals = [float(v) for v in values if v is not None]
    n = len(vals)
    mean = sum(vals) / n if n else None
    sd = math.sqrt(sum((v - mean) ** 2 for v in vals) / (n - 1)) if n > 1 else None
    return {"mean": mean, "sd": sd, "min": min(vals) if vals else None, "max": max(vals) if vals else None,
            "n": n, "n_missing": len(values) - n, "values": list(values)}


def aggregate(rows: list[dict], metrics: dict) -> dict:
    """``{name: {metric: stat}}`` over the rows of each name (one per seed)."""
    names = list(dict.fromkeys(r["name"] for r in rows))
    return {name: {"n_seeds": sum(r["name"] == name for r in rows),
                   **{m: stat([get(r, path) for r in rows if r["name"] == name]) for m, (path, _) in metrics.items()}}
            for name in names}


def pm(st: dict, digits: int = 3, pct: bool = False) -> str:
    """``mean ± sd`` (a percentage with ``pct``), ``-`` when no seed has a value."""
    if st is None or st["mean"] is None:
        return "-"
    f = 100.0 if pct else 1.0
    s = f"{f * st['mean']:.{digits}f}"
    if st["sd"] is not None:
        s += f" ± {f * st['sd']:.{digits}f}"
    return s + ("%" if pct else "")


def seed_range(st: dict, digits: int = 3) -> str:
    return "" if st["n"] < 2 else f" ({st['min']:.{digits}f}-{st['max']:.{digits}f})"


def stage_rows(results: dict, families: tuple[str, ...], keys: tuple[str, ...] | None = None) -> list[dict]:
    """The rows of every stage result whose base name is in ``families``, each with its name, seed and
    title (``keys``: the metrics kept; None: all of them)."""
    rows = []
    for stage, res in results.items():
        if split_name(stage)[0] not in families:
            continue
        for key, m in res["rows"].items():
            name, seed = split_name(key)
            rows.append({"name": name, "seed": seed, "title": TITLES.get(name, name),
                         **({k: m.get(k) for k in keys} if keys is not None else m)})
    return rows


def ordered(rows: list[dict]) -> list[dict]:
    order = {n: i for i, n in enumerate(ROW_ORDER)}
    return sorted(rows, key=lambda r: (order.get(r["name"], len(order)), r["seed"] if r["seed"] is not None else -1))


def aggregate_table(agg: dict, metrics: dict, names) -> list[str]:
    """A markdown table: a line per name of ``names`` in ``agg``, a column per metric."""
    cols = list(metrics)
    head = "| Method | seeds | " + " | ".join(metrics[c][1] for c in cols) + " |"
    lines = [head, "|" + "---|" * (len(cols) + 2)]
    for name in names:
        if name not in agg:
            continue
        a = agg[name]
        cells = []
        for c in cols:
            pct = c in _PERCENT
            cell = pm(a[c], 1 if pct else 3, pct=pct)
            if a[c]["n"] == 0:
                cell = "n/a (no frame parsed)"
            elif a[c]["n_missing"]:
                cell += f" ({a[c]['n_missing']} of {a[c]['n'] + a[c]['n_missing']} seeds n/a)"
            cells.append(cell)
        lines.append(f"| {TITLES.get(name, name)} | {a['n_seeds']} | " + " | ".join(cells) + " |")
    return lines
