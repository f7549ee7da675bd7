"""The report's PNG figures, drawn from the stage results: a qualitative test frame, the training
curves, the val checkpoint sweep and the closed-loop drives of the first episodes.

Contract: ``training_curves`` reads each training stage's ``metrics.jsonl`` from the run directory
its result records; ``figures`` returns the file names it wrote in ``out`` and, when matplotlib (the
``plot`` extra) is missing, none and a note saying so. Nothing here changes a number of the report.
"""
from __future__ import annotations

import json
from pathlib import Path
from types import SimpleNamespace

import numpy as np

from distill.experiment.recipes import STUDENT_RUNS, needs_teacher, split_name
from distill.experiment.rows import TITLES
from planning_eval import layout, load_info, load_messages
from planning_eval.figures import pick_frame, plot_closed_loop, plot_frame  # matplotlib inside them
from planning_eval.files import atomic_path
from planning_eval.loaders import load_predictions

__all__ = ["CURVE_ROWS", "training_curves", "figures"]

CURVE_ROWS = ("teacher", "student_init", "gkd", "rl", "sft_student")  # the rows with a training run per seed
_COLOURS = {"teacher": "tab:blue", "gkd": "tab:green", "rl": "tab:red", "sft_student": "tab:orange",
            "student_init": "tab:grey", "constant_velocity": "tab:purple", "expert": "black"}


def _load_curve(path: Path) -> list[dict]:
    if not path.is_file():
        return []
    with open(path) as f:
        return [json.loads(line) for line in f if line.strip()]


def training_curves(out: Path, recipe, results: dict) -> dict[str, list[dict]]:
    """Row -> per seed at the shared learning rate ``{"stage", "run", "grad_clip", "curve"}`` (``curve``:
    the run's metrics.jsonl rows), read once for the findings and the figures."""
    stages = {"teacher": [f"teacher.t{t}" for t in recipe.teacher_seeds]}
    stages.update({row: [f"{row}.s{s}" for s in recipe.student_seeds] for row in CURVE_ROWS if row != "teacher"})
    return {row: [{"stage": st, "run": results[st]["run"], "grad_clip": results[st]["grad_clip"],
                   "curve": _load_curve(out / results[st]["run"] / "metrics.jsonl")}
                  for st in names if st in results] for row, names in stages.items()}


def _legend(ax) -> None:
    if ax.get_legend_handles_labels()[0]:
        ax.legend(fontsize=8)


def _save(fig, path: Path) -> None:
    with atomic_path(path) as tmp:
        fig.savefig(tmp, bbox_inches="tight", format="png")


def _new_figure(size):
    from matplotlib.backends.backend_agg import FigureCanvasAgg  # optional: the plot extra
    from matplotlib.figure import Figure

    fig = Figure(figsize=size, dpi=120)
    FigureCanvasAgg(fig)
    return fig


def _qualitative(out: Path, recipe, results: dict) -> str:
    """A hard turn of the test split, every model's plan (first seeds)."""
    s0, t0 = recipe.student_seeds[0], recipe.primary_teacher_seed
    data = out / results["data"]["dir"]
    records = load_info(layout.info_file(data))
    tokens = [r["token"] for r in load_messages(layout.split_file(data, "test"))]
    saved = {row: path for stage, res in results.items() if split_name(stage)[0] == "test"
             for row, path in res["predictions"].items()}
    preds = {TITLES[name]: load_predictions(out / saved[row])  # the restricted unpickler
             for name, row in (("teacher", f"teacher.t{t0}"), ("gkd", f"gkd.s{s0}"), ("rl", f"rl.s{s0}"),
                               ("sft_student", f"sft_student.s{s0}")) if row in saved}
    usable = {k: v for k, v in preds.items() if v}
    try:
        token = pick_frame(records, "turn", tokens=tokens, predictions=usable)
    except ValueError:  # no frame parsed by every model: the hardest turn, models that parsed it
        token = pick_frame(records, "turn", tokens=tokens)
    plot_frame(records[token], {k: v.get(token) for k, v in preds.items()}, out / "qualitative.png",
               title=f"test frame {token[:8]}: ground truth vs each model (seed {s0})")
    return "qualitative.png"


def _curves_figure(out: Path, curves: dict) -> str:
    """Loss and KL estimate per step, one line per seed."""
    fig = _new_figure((11, 4))
    ax_loss, ax_kl = fig.add_subplot(1, 2, 1), fig.add_subplot(1, 2, 2)
    for name in CURVE_ROWS:
        for k, run in enumerate(curves[name]):
            curve = run["curve"]
            if not curve:
                continue
            steps = [c["step"] for c in curve]
            label = TITLES[name] if k == 0 else None
            ax_loss.plot(steps, [c["loss"] for c in curve], label=label, linewidth=0.8, color=_COLOURS[name])
            if name in STUDENT_RUNS and needs_teacher(name):
                ax_kl.plot(steps, [c["kl_estimate"] for c in curve], label=label, linewidth=0.8, color=_COLOURS[name])
    ax_loss.set(xlabel="optimizer step", ylabel="training loss", title="loss per step (each run's own objective)")
    ax_loss.set_yscale("symlog", linthresh=1e-2)  # the RL objective is negative
    ax_kl.set(xlabel="optimizer step", ylabel="mean log pS(y) - log pT(y)", title="KL estimate on trained tokens")
    for ax in (ax_loss, ax_kl):
        ax.grid(True, linewidth=0.3)
        _legend(ax)
    _save(fig, out / "training_curves.png")
    return "training_curves.png"


def _sweep_figure(out: Path, sweeps: dict) -> str:
    """The checkpoint sweep on val: every seed thin, the mean thick."""
    fig = _new_figure((6, 4))
    ax = fig.add_subplot(1, 1, 1)
    for name in ("teacher", *STUDENT_RUNS):
        series = [[r["stp3_l2_avg"] for r in v["rows"]] for k, v in sweeps.items()
                  if split_name(k)[0] == f"{name}_sweep"]
        for vals in series:
            pts = [(i + 1, v) for i, v in enumerate(vals) if v is not None]
            if pts:
                ax.plot(*zip(*pts), "-", color=_COLOURS[name], linewidth=0.5, alpha=0.5)
        n = max((len(v) for v in series), default=0)
        means = [(i + 1, sum(c) / len(c)) for i in range(n)
                 if (c := [v[i] for v in series if i < len(v) and v[i] is not None])]
        if means:
            ax.plot(*zip(*means), "-o", label=TITLES[name], color=_COLOURS[name], markersize=3)
    ax.set(xlabel="checkpoint (epoch)", ylabel="val ST-P3 avg L2 (m)",
           title="checkpoint sweep on val (thin: each seed; thick: mean)")
    ax.grid(True, linewidth=0.3)
    _legend(ax)  # a smoke run's checkpoints may parse no frame: nothing drawn, no legend
    _save(fig, out / "checkpoint_sweep.png")
    return "checkpoint_sweep.png"


def _episode(views: list[dict], rows: list[str]) -> SimpleNamespace:
    """One shown episode, what ``planning_eval.figures.plot_closed_loop`` reads of it, from the views
    of it the closed-loop stages recorded (``shown``): the boxes that came near a drive of ``rows``."""
    v, i0 = views[0], views[0]["i0"]
    boxes = {b[0]: b[1:] for view in views for b in view["boxes"]}
    near = sorted({m for view in views for row in rows for m in view["near"].get(row, ())})
    box = np.asarray([boxes[m] for m in near], np.float64).reshape(-1, 5)
    obj_xy = np.zeros((len(box), i0 + 1, 2))
    obj_xy[:, i0] = box[:, :2]
    ego_xy = np.zeros((i0 + len(v["expert"]), 2))
    ego_xy[i0:] = v["expert"]
    return SimpleNamespace(names=np.array([""] * len(box)), obj_valid=np.ones((len(box), i0 + 1), bool), obj_xy=obj_xy,
                           obj_wlh=box[:, 2:4], obj_yaw=box[:, 4], ego_xy=ego_xy, i0=i0, manoeuvre=v["manoeuvre"],
                           duration=v["duration"])


def _closed_loop_figure(out: Path, recipe, results: dict) -> str | None:
    """The first seed's models and the references on the first episodes."""

    s0, t0 = recipe.student_seeds[0], recipe.primary_teacher_seed
    stages = [results[st] for st in ("closed_loop_reference", f"closed_loop.s{s0}") if st in results]
    rows = {k: v for res in stages for k, v in res["rows"].items()}
    drawn = {row: TITLES[name] for name, row in (
        ("teacher", f"teacher.t{t0}"), ("gkd", f"gkd.s{s0}"), ("rl", f"rl.s{s0}"),
        ("sft_student", f"sft_student.s{s0}"), ("constant_velocity", "constant_velocity")) if row in rows}
    if not drawn:
        return None
    paths = {title: np.asarray(rows[row]["paths"]) for row, title in drawn.items()}
    n = len(next(iter(paths.values())))
    shown = [_episode([res["shown"][e] for res in stages], list(drawn)) for e in range(n)]
    plot_closed_loop(shown, paths, out / "closed_loop.png")
    return "closed_loop.png"


def figures(out: Path, recipe, sweeps: dict, results: dict, curves: dict) -> tuple[list[str], str | None]:
    """Draw every figure in ``out``; (their file names, a note when none could be drawn)."""
    try:
        import matplotlib  # noqa: F401  optional: the plot extra
    except ImportError:
        return [], "matplotlib is not installed (pip install -e '.[plot]'): figures skipped"
    made = [_qualitative(out, recipe, results), _curves_figure(out, curves), _sweep_figure(out, sweeps),
            _closed_loop_figure(out, recipe, results)]
    return [m for m in made if m], None
