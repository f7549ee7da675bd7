"""The pipeline's report: ``report.json``, ``report.md`` and the figures of a pipeline folder, from
the stage results alone.

Contract: ``write_report(out, recipe, results)`` takes the results by stage name and writes
``report.json`` with ``recipe``, ``seeds``, ``rows`` (one per model and seed, ``distill.experiment.rows``),
``aggregate``, ``closed_loop`` (rows and aggregate, the expert replay a row), ``controls``, ``sweeps``
(every val sweep), ``findings`` (``distill.experiment.findings``), ``stage_seconds``,
``wall_seconds``, ``figures`` and ``machine`` (``machine_info``: on the CPU a model's floats depend
on the machine's kernels). Every path in it is relative to the pipeline folder. What each field
holds: docs/experiment.md.
"""
from __future__ import annotations

import dataclasses
import os
import platform
from pathlib import Path

import torch

from distill.experiment.figures import figures, training_curves
from distill.experiment.findings import findings, grad_norm_finding
from distill.experiment.recipes import split_name
from distill.experiment.rows import (
    CLOSED_METRICS,
    DRAFT_METRICS,
    KEYS,
    METRICS,
    ROW_ORDER,
    aggregate,
    aggregate_table,
    get,
    num,
    ordered,
    stage_rows,
)
from distill.experiment.steps import CHECKPOINT_RULE
from planning_eval.files import atomic_write_text
from planning_eval.loaders import write_json
from planning_eval.metrics import format_table

__all__ = ["write_report", "machine_info"]

_COVERS = ("a student seed: the student's random initialisation, its data order and its rollouts' sampling (warm-up "
           "and the three runs); a teacher seed: the teacher's initialisation and data order; the data, tokenizer "
           "and the teacher of the students are shared")
_COVERS_BASES = ("a student seed: the student's data order and its rollouts' sampling (warm-up and the three runs); a "
                 "teacher seed: the teacher's data order; the data, tokenizer, the two base models and the teacher "
                 "of the students are shared")


def covers(recipe) -> str:
    """What a seed covers in ``recipe``'s runs."""
    return _COVERS_BASES if recipe.base_steps else _COVERS


def _start_line(recipe, results: dict) -> str:
    """Where the models start and how long each trains."""
    budget = (f"The teacher trains {recipe.teacher_epochs} epochs over the {recipe.num_train} training frames, and "
              f"each student run {recipe.student_budget} epochs over "
              + (f"the first {recipe.student_train_examples}" if recipe.student_train_examples else "the same")
              + f" frames, after an SFT warm-up of {recipe.student_init_steps} steps.")
    bases = results.get("bases")
    if not recipe.base_steps or not bases:
        return "Teacher and students start from random weights. " + budget
    m = bases["models"]
    where = f"copied from the committed `{recipe.base_dir}`" if bases.get("reused") else "trained in this run"
    return (f"Teacher and students start from base models pretrained on a generic numeracy corpus "
            f"(distill.experiment.bases; no driving text): {recipe.base_steps} steps of {recipe.base_batch_size} x "
            f"{recipe.base_seq_len} tokens, final loss {m['teacher']['final_loss']:.3f} (teacher) and "
            f"{m['student']['final_loss']:.3f} (student) nats per token; {where}. " + budget)


def machine_info() -> dict:
    """What the report records of the machine writing it: OS, architecture, CPU (its model name and,
    on Linux x86, family and model numbers from /proc/cpuinfo), cores, torch's CPU capability (the
    vector kernels it runs: AVX2, AVX512, ...), Python, torch, and the GPU if one is visible."""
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


def _closed(results: dict) -> dict | None:
    crow = ordered(stage_rows(results, ("closed_loop", "closed_loop_reference")))
    if not crow:
        return None
    for r in crow:
        r.pop("paths", None)
    return {"rows": crow, "aggregate": aggregate(crow, CLOSED_METRICS)}


def _controls(results: dict) -> dict | None:
    if "test_controls" not in results:
        return None
    res = results["test_controls"]
    return {"rows": stage_rows({"test_controls": res}, ("test_controls",), KEYS),
            **{k: res.get(k) for k in ("best_lr", "val_per_lr")}}


def _drafts(results: dict) -> dict | None:
    rows = ordered(stage_rows(results, ("drafts",)))
    return {"rows": rows, "aggregate": aggregate(rows, DRAFT_METRICS)} if rows else None


def _draft_lines(recipe, drafts: dict | None) -> list[str]:
    if not drafts:
        return []
    differing = sum(r.get("answers_differing") or 0 for r in drafts["rows"])
    return [
        f"## Each student as the teacher's draft (speculative decoding, the first {recipe.draft_test_limit} test "
        "prompts, greedy)",
        "",
        f"The student proposes k tokens (k of {list(recipe.draft_ks)}, the fastest on the first "
        f"{recipe.draft_val_limit} val prompts), the teacher checks them in one forward "
        "(rollout.speculative_generate). "
        "Acceptance rate: accepted / proposed draft tokens; tokens per teacher pass: completion tokens per teacher "
        "forward; wall ratio: the teacher alone over the teacher with the draft, on this machine. Answers that "
        f"differ from the teacher's own: {differing} (speculative decoding keeps them).",
        "",
        *aggregate_table(drafts["aggregate"], DRAFT_METRICS, ROW_ORDER),
        "",
    ]


def _report(out: Path, recipe, results: dict, wall_seconds: float | None) -> dict:
    rows = ordered(stage_rows(results, ("test", "baselines"), KEYS))
    agg = aggregate(rows, METRICS)
    sweeps = {k: v for k, v in results.items() if split_name(k)[0].endswith("_sweep")}
    closed, controls, drafts = _closed(results), _controls(results), _drafts(results)
    primary = next((r for r in rows if r["name"] == "teacher" and r["seed"] == recipe.primary_teacher_seed), None)
    facts = findings(agg, rows, sweeps, closed, controls,
                     {"stp3_l2_avg": get(primary, METRICS["stp3_l2_avg"][0])} if primary else None, drafts)
    curves = training_curves(out, recipe, results)
    grad = grad_norm_finding(curves)
    if grad:
        facts.append(grad)
    made, note = figures(out, recipe, sweeps, results, curves)
    return {
        "recipe": dataclasses.asdict(recipe),
        "seeds": {"students": list(recipe.student_seeds), "teachers": list(recipe.teacher_seeds),
                  "teacher_of_the_students": recipe.primary_teacher_seed, "covers": covers(recipe)},
        "rows": rows, "aggregate": agg, "closed_loop": closed, "controls": controls, "drafts": drafts,
        "sweeps": sweeps, "findings": facts, "stage_seconds": {k: round(v["seconds"], 1) for k, v in results.items()},
        "wall_seconds": None if wall_seconds is None else round(wall_seconds, 1), "figures": made,
        "machine": machine_info(), "figures_note": note,
    }


def _baselines_note(recipe) -> list[str]:
    floor = (f" The learnable floor: the prompt's physics plus the mean residual of the {recipe.floor_k} frames, of "
             f"{recipe.floor_draws:,} fresh draws of the generator, whose printed ego state is nearest "
             "(planning_eval.floor): an estimate from above of the best any planner can do from the prompt."
             if recipe.floor_draws else "")
    return ["Prompt physics reads the printed speed, CAN-bus acceleration and yaw rate and integrates them "
            "(planning_eval.baselines.prompt_physics): a planner that learns nothing." + floor, ""]


def _head(recipe, results: dict, report: dict) -> list[str]:
    rows = report["rows"]
    primary = next((r for r in rows if r["name"] == "teacher" and r["seed"] == recipe.primary_teacher_seed), None)
    teacher_params = primary["params"] if primary else 0
    student_params = next((r["params"] for r in rows if r["name"] == "student_init"), 0)
    n_s, n_t = len(recipe.student_seeds), len(recipe.teacher_seeds)
    return [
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
        _start_line(recipe, results),
        "",
        f"Seeds: {n_s} student seed(s) {list(recipe.student_seeds)}, {n_t} teacher seed(s) "
        f"{list(recipe.teacher_seeds)}" + (" (the teacher row is a single seed)" if n_t == 1 else "")
        + f". {covers(recipe)[0].upper() + covers(recipe)[1:]}. Cells: mean ± sample standard deviation over the "
        "seeds.",
        "",
        _machine_line(report["machine"]),
        "",
        "## Open loop (test split), mean ± sd over seeds",
        "",
        *aggregate_table(report["aggregate"], METRICS, ROW_ORDER),
        "",
        *_baselines_note(recipe),
        "## What this run shows",
        "",
        *[f"- {f['text']}" for f in report["findings"]],
        "",
    ]


def _closed_lines(recipe, closed: dict | None) -> list[str]:
    if not closed:
        return []
    cfg = closed["rows"][0]["config"]
    return [
        f"## Closed loop: {recipe.closed_loop_episodes} synthetic episodes of {recipe.closed_loop_duration:g} s, "
        f"re-planning every {recipe.closed_loop_replan_every:g} s (planning_eval.closed_loop)",
        "",
        f"Tracker `{cfg['tracker']}`, fallback `{cfg['fallback']}`; non-reactive agents. Collision rate, "
        "comfortable and parse failures are fractions of episodes (parse failures: of planner calls); "
        "displacements from the expert's path in m; the last column is the open-loop ST-P3 L2 of the same "
        "model on the episodes' first frames.",
        "",
        *aggregate_table(closed["aggregate"], CLOSED_METRICS, ROW_ORDER),
        "",
    ]


def _tail(results: dict, report: dict, wall_seconds: float | None, note: str | None) -> list[str]:
    return [
        "## Every seed (test split)",
        "",
        format_table([(r["title"] + (f" (seed {r['seed']})" if r["seed"] is not None else ""), r)
                      for r in report["rows"]]),
        "## Checkpoints (val ST-P3 avg L2 per checkpoint on its parsed frames; chosen)",
        "",
        f"Every row's checkpoint is chosen by one rule: {CHECKPOINT_RULE}.",
        "",
        "| Run | chosen | per checkpoint |",
        "|---|---|---|",
        *[f"| {k.replace('_sweep', '')} | {v['best_name']} | "
          + ", ".join(f"{r['name']}: {num(r['stp3_l2_avg'])}" for r in v["rows"]) + " |"
          for k, v in report["sweeps"].items()],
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
        *([f"![{f}]({f})" for f in report["figures"]] or [note or "none"]),
        "",
    ]


def write_report(out: Path, recipe, results: dict, *, wall_seconds: float | None = None) -> dict:
    """Write report.json / report.md / figures for a finished pipeline run; returns the report dict."""
    out = Path(out)
    report = _report(out, recipe, results, wall_seconds)
    note = report.pop("figures_note")
    write_json(out / "report.json", report, indent=1)
    lines = (_head(recipe, results, report) + _closed_lines(recipe, report["closed_loop"])
             + _draft_lines(recipe, report["drafts"]))
    if report["controls"]:
        lines += ["## Controls (first student seed)", "",
                  format_table([(r["title"], r) for r in report["controls"]["rows"]]), ""]
    atomic_write_text(out / "report.md", "\n".join(lines + _tail(results, report, wall_seconds, note)))
    return report
