"""The pipeline's report: ``report.json``, ``report.md`` and the PNG figures of a run directory.

``report.json`` = ``{"recipe": {...}, "rows": [row, ...], "stage_seconds": {...}, "sweeps": {...},
"figures": [...], "findings": [...]}`` where each row is ``{"name", "title", "params", "checkpoint",
"n_frames", "n_parsed", "format_errors", "format_error_rate", "l2_per_step" (6 floats, m),
"collision_per_step" ({method: 6 floats, %}), "stp3", "uniad"}`` for the names of
``distill.pipeline.ROW_NAMES`` (teacher, gkd, rl, sft_student, student_init, constant_velocity).

The findings are sentences computed from the numbers (which model is better by how much), so
the report says what this run shows and nothing else. Figures need matplotlib (the ``plot``
extra); without it they are skipped and the report says so.
"""
from __future__ import annotations

import dataclasses
import json
from pathlib import Path

from planning_eval.files import atomic_path, atomic_write_text

__all__ = ["write_report", "findings"]

_TITLES = {"teacher": "Teacher", "gkd": "GKD student", "rl": "RL student", "sft_student": "SFT student",
           "student_init": "Student before distillation", "constant_velocity": "Constant velocity"}
_KEYS = ("params", "checkpoint", "n_frames", "n_parsed", "format_errors", "format_error_rate", "l2_per_step",
         "collision_per_step", "stp3", "uniad")


def _num(v, digits: int = 3) -> str:
    return "-" if v is None else f"{v:.{digits}f}"


def _l2(row: dict) -> float | None:
    return (row.get("stp3", {}).get("l2") or {}).get("avg")


def findings(rows: dict) -> list[str]:
    """Plain statements comparing the rows (ST-P3 average L2 on parsed frames, format errors)."""
    out = []

    def desc(name):
        r = rows[name]
        l2 = _l2(r)
        fe = f"{100 * r['format_error_rate']:.1f}% format errors" if r.get("format_error_rate") is not None else ""
        return f"{_TITLES[name]} {_num(l2)} m ({fe}, N={r['n_frames']})"

    l2 = {k: _l2(v) for k, v in rows.items()}
    if l2.get("teacher") is not None and l2.get("constant_velocity") is not None:
        t, cv = l2["teacher"], l2["constant_velocity"]
        verdict = "beats" if t < cv else "does not beat"
        rel = f"{100 * abs(cv - t) / cv:.0f}% {'lower' if t < cv else 'higher'}"
        out.append(f"The teacher {verdict} the constant-velocity baseline on ST-P3 average L2: {t:.3f} m vs "
                   f"{cv:.3f} m ({rel} than the baseline).")
        tu = (rows["teacher"].get("uniad", {}).get("l2") or {}).get("avg")
        cu = (rows["constant_velocity"].get("uniad", {}).get("l2") or {}).get("avg")
        if tu is not None and cu is not None:
            t3, c3 = rows["teacher"]["l2_per_step"][5], rows["constant_velocity"]["l2_per_step"][5]
            out.append(f"On the UniAD average (exact 1/2/3 s) the teacher {'beats' if tu < cu else 'does not beat'} "
                       f"it: {tu:.3f} m vs {cu:.3f} m; at 3 s {t3:.3f} m vs {c3:.3f} m.")
    if l2.get("gkd") is not None and l2.get("rl") is not None:
        g, r = l2["gkd"], l2["rl"]
        better = "GKD" if g < r else "RL" if r < g else "neither"
        out.append(f"GKD vs RL: {desc('gkd')} vs {desc('rl')}; {better} is better on L2"
                   + (f" (RL / GKD = {r / g:.2f}x)." if g > 0 else "."))
    if l2.get("gkd") is not None and l2.get("teacher") is not None:
        out.append(f"Gap to the teacher: GKD {100 * (l2['gkd'] - l2['teacher']) / l2['teacher']:+.0f}% L2"
                   + (f", RL {100 * (l2['rl'] - l2['teacher']) / l2['teacher']:+.0f}%"
                      if l2.get("rl") is not None else "")
                   + (f", SFT student {100 * (l2['sft_student'] - l2['teacher']) / l2['teacher']:+.0f}%"
                      if l2.get("sft_student") is not None else "") + ".")
    if l2.get("student_init") is not None:
        moved = [f"{_TITLES[k]} {v:.3f} m" for k, v in l2.items()
                 if k in ("gkd", "rl", "sft_student") and v is not None]
        out.append(f"Starting point: {desc('student_init')}; after training: " + ", ".join(moved) + ".")
    elif "student_init" in rows:
        out.append(f"Starting point: {desc('student_init')} (no frame parsed).")
    return out


def _load_curve(run_dir: Path) -> list[dict]:
    path = run_dir / "metrics.jsonl"
    if not path.is_file():
        return []
    with open(path) as f:
        return [json.loads(line) for line in f if line.strip()]


def _figures(out: Path, sweeps: dict) -> tuple[list[str], str | None]:
    try:
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.figure import Figure
    except ImportError:
        return [], "matplotlib is not installed (pip install -e '.[plot]'): figures skipped"
    from planning_eval import layout, load_info, load_messages
    from planning_eval.figures import pick_frame, plot_frame
    from planning_eval.loaders import load_predictions

    made = []
    # 1. qualitative: a hard turn of the test split, every model's plan
    records = load_info(layout.info_file(out / "data"))
    tokens = [r["token"] for r in load_messages(layout.split_file(out / "data", "test"))]
    preds = {}
    for name in ("teacher", "gkd", "rl", "sft_student"):
        path = out / "eval" / "test" / name / "pred.pkl"
        if path.is_file():
            preds[_TITLES[name]] = load_predictions(path)  # the restricted unpickler
    usable = {k: v for k, v in preds.items() if v}
    try:
        token = pick_frame(records, "turn", tokens=tokens, predictions=usable)
    except ValueError:  # no frame parsed by every model: the hardest turn, models that parsed it
        token = pick_frame(records, "turn", tokens=tokens)
    plot_frame(records[token], {k: v.get(token) for k, v in preds.items()}, out / "qualitative.png",
               title=f"test frame {token[:8]}: ground truth vs each model")
    made.append("qualitative.png")

    # 2. training curves: loss and KL estimate per step
    fig = Figure(figsize=(11, 4), dpi=120)
    FigureCanvasAgg(fig)
    ax_loss, ax_kl = fig.add_subplot(1, 2, 1), fig.add_subplot(1, 2, 2)
    for name in ("teacher", "student_init", "gkd", "rl", "sft_student"):
        curve = _load_curve(out / name)
        if not curve:
            continue
        steps = [c["step"] for c in curve]
        ax_loss.plot(steps, [c["loss"] for c in curve], label=_TITLES.get(name, name), linewidth=1)
        if name in ("gkd", "rl"):
            ax_kl.plot(steps, [c["kl_estimate"] for c in curve], label=_TITLES[name], linewidth=1)
    ax_loss.set(xlabel="optimizer step", ylabel="training loss", title="loss per step (each run's own objective)")
    ax_loss.set_yscale("symlog", linthresh=1e-2)  # the RL objective is negative
    ax_kl.set(xlabel="optimizer step", ylabel="mean log pS(y) - log pT(y)", title="KL estimate on trained tokens")
    for ax in (ax_loss, ax_kl):
        ax.grid(True, linewidth=0.3)
        _legend(ax)
    _save(fig, out / "training_curves.png")
    made.append("training_curves.png")

    # 3. the checkpoint sweep on val
    fig = Figure(figsize=(6, 4), dpi=120)
    FigureCanvasAgg(fig)
    ax = fig.add_subplot(1, 1, 1)
    for name, sweep in sweeps.items():
        pts = [(i + 1, r["stp3_l2_avg"]) for i, r in enumerate(sweep["rows"]) if r["stp3_l2_avg"] is not None]
        if pts:
            ax.plot(*zip(*pts), "-o", label=_TITLES[name], markersize=3)
    ax.set(xlabel="checkpoint (epoch)", ylabel="val ST-P3 avg L2 (m)", title="checkpoint sweep on val")
    ax.grid(True, linewidth=0.3)
    _legend(ax)  # a smoke run's checkpoints may parse no frame: nothing drawn, no legend
    _save(fig, out / "checkpoint_sweep.png")
    made.append("checkpoint_sweep.png")
    return made, None


def _legend(ax) -> None:
    if ax.get_legend_handles_labels()[0]:
        ax.legend(fontsize=8)


def _save(fig, path: Path) -> None:
    with atomic_path(path) as tmp:
        fig.savefig(tmp, bbox_inches="tight", format="png")


def write_report(out: Path, recipe, stages: dict, rows: dict, best: dict) -> dict:
    """Write report.json / report.md / figures for a finished pipeline run; returns the report dict."""
    from planning_eval.loaders import write_json
    from planning_eval.metrics import format_table

    out = Path(out)
    sweeps = {k[: -len("_sweep")]: v for k, v in stages.items() if k.endswith("_sweep")}
    figures, note = _figures(out, sweeps)
    facts = findings(rows)
    report = {
        "recipe": dataclasses.asdict(recipe),
        "rows": [{"name": name, "title": _TITLES[name], **{k: rows[name].get(k) for k in _KEYS}} for name in rows],
        "stage_seconds": {k: round(v["seconds"], 1) for k, v in stages.items()},
        "sweeps": {k: v["rows"] for k, v in sweeps.items()},
        "figures": figures,
        "findings": facts,
    }
    write_json(out / "report.json", report, indent=1)

    total = sum(v["seconds"] for v in stages.values())
    lines = [
        f"# drive-distill pipeline report: recipe `{recipe.name}`",
        "",
        f"Synthetic GPT-Driver scenes: {recipe.num_train} train / {recipe.num_val} val / {recipe.num_test} test "
        f"frames (seed {recipe.data_seed}). Teacher `{recipe.teacher_model}` "
        f"({rows['teacher']['params']:,} parameters), students `{recipe.student_model}` "
        f"({rows['student_init']['params']:,} parameters, "
        f"{rows['teacher']['params'] / max(rows['student_init']['params'], 1):.1f}x smaller). Best checkpoints "
        "chosen on val, scored here on the held-out test split; greedy decoding, "
        f"{recipe.max_new_tokens} new tokens. Tokenizer: a {stages.get('tokenizer', {}).get('size', '?')}-token BPE, "
        f"numbers cut as `{recipe.tokenizer_numbers}` (distill.tokenizer). Chat template "
        f"`{recipe.chat_template}` (distill.chat); GKD and RL losses normalised `{recipe.distill_loss_norm}` "
        "(train.loss_norm), the SFT stages `global`.",
        "",
        format_table([(_TITLES[n], rows[n]) for n in rows]),
        "## What this run shows",
        "",
        *[f"- {s}" for s in facts],
        "",
        "## Checkpoints",
        "",
        "| Model | chosen | val ST-P3 avg L2 per checkpoint |",
        "|---|---|---|",
        *[f"| {_TITLES[k]} | {Path(best[k]).name} | "
          + ", ".join(f"{r['name']}: {_num(r['stp3_l2_avg'])}" for r in v["rows"]) + " |"
          for k, v in sweeps.items()],
        f"| {_TITLES['student_init']} | {Path(best['student_init']).name} | (not swept: the common start) |",
        "",
        "## Wall time per stage",
        "",
        "| stage | seconds |",
        "|---|---|",
        *[f"| {k} | {v['seconds']:.0f} |" for k, v in stages.items()],
        f"| total | {total:.0f} |",
        "",
        "## Figures",
        "",
        *([f"![{f}]({f})" for f in figures] or [note or "none"]),
        "",
    ]
    atomic_write_text(out / "report.md", "\n".join(lines))
    return report
