"""The main job end to end: the paper in miniature, from synthetic scenes to its Table 1.

``python -m distill.pipeline --recipe mini --out runs/mini`` (the README's ``make mini``) runs, in
order, each stage once (a second invocation reuses every finished stage that ran with the same values
of the recipe fields it depends on, ``STAGE_FIELDS``, and refuses a folder whose stages disagree; a
killed training stage resumes from its latest checkpoint, and its reported time is the sum of its
attempts):

  1. ``data``: synthetic GPT-Driver scenes (``planning_eval.synthetic``): train / val / test.
  2. ``tokenizer``: a Qwen-style byte-level BPE trained on the training split (``distill.tokenizer``),
     numbers cut into their integer digits and a two-decimal fraction token (``.07``;
     ``tokenizer_numbers``): models trained from scratch on a CPU learn a waypoint's fraction as one
     token, where Qwen's one-token-per-digit split left the tenths unlearnt (BENCHMARKS.md, teacher probe).
  3. ``init``: a teacher and a ~5x smaller student in the Qwen3 architecture (model presets),
     randomly initialised, saved as HF model directories carrying the tokenizer.
  4. ``teacher``: teacher SFT (cross-entropy on the answers), a checkpoint per epoch, in batches of
     similar length (``data.group_by_length``; ``teacher_group_by_length``).
  5. ``teacher_sweep``: every teacher checkpoint evaluated on val (greedy); the best is the
     teacher of every student.
  6. ``student_init``: the students' common starting point, documented here: a short SFT
     warm-up of the random student on the ground-truth answers (``student_init_steps`` steps),
     the stand-in for the pretrained Qwen3-1.7B of the paper, which already writes text but
     has not learnt the task. Every student starts from this one checkpoint.
  7. ``gkd``, ``rl``, ``sft_student``: GKD (JSD beta 0.5, lambda 0.5 coin, T = 0.9), the RL
     baseline (sampled-token advantage, T = 0.7) and continued SFT (the natural extra baseline),
     the same number of epochs and the same learning rate, a checkpoint per epoch.
  8. ``*_sweep``: every checkpoint on val; the best checkpoint per model (the paper's protocol).
  9. ``test``: the best checkpoints, the student before distillation and the constant-velocity
     baseline, scored on the held-out test split.
 10. ``report``: ``report.md``, ``report.json``, ``qualitative.png`` (a hard turn, every model's
     plan), ``training_curves.png`` (loss and KL per step per run), ``checkpoint_sweep.png``.

Why a ``Recipe`` beside ``RunConfig``: a recipe describes one experiment, five training runs and
their evaluations over one synthetic dataset, so it holds what those runs share (data sizes, the
models, batch sizes, the template, the students' learning rate and epochs) and what no single run
has (which stages exist, the evaluation split sizes, the checkpoint sweep). Each training stage
builds its ``RunConfig`` from the ``tiny`` run preset and the recipe's values (``_train_config``),
so every run of a pipeline is an ordinary ``train.py`` run whose ``run_config.json`` says how it ran.

Checkpoint selection: the lowest ST-P3 average L2 on val among the checkpoints whose format
error rate is within 2 points of the best rate (a checkpoint that parses few frames cannot win
on the few it parses). Geometry is computed on parsed frames and the tables print N.

Recipes: ``mini`` (the real miniature experiment, sized for a 2-core CPU) and ``smoke`` (the same
stages at toy size, for CI: it checks that everything runs and the report has every row).
"""
from __future__ import annotations

import argparse
import dataclasses
import functools
import json
import os
import time
from dataclasses import dataclass
from pathlib import Path

import torch

__all__ = ["Recipe", "RECIPES", "STAGES", "STAGE_FIELDS", "run_pipeline", "main", "ROW_NAMES"]

ROW_NAMES = ("teacher", "gkd", "rl", "sft_student", "student_init", "constant_velocity")


@dataclass(frozen=True)
class Recipe:
    """Sizes of one pipeline run. Learning rates and batch sizes follow the tiny models' needs;
    the distillation settings (beta, lambda, temperatures) are the paper's."""

    name: str
    num_train: int
    num_val: int
    num_test: int
    data_seed: int = 0
    max_objects: int = 32
    tokenizer_vocab: int = 1024
    # how the BPE cuts numbers (distill.tokenizer): "decimal" gives each two-decimal fraction one token. With
    # Qwen's one-digit pieces the tiny teacher never learnt the tenths of a waypoint (BENCHMARKS.md, teacher probe)
    tokenizer_numbers: str = "decimal"
    chat_template: str = "qwen3_nothink"  # the paper's (distill.chat); every stage renders with it
    # normalisation of the gkd and rl losses (train.loss_norm; the SFT stages keep "global")
    distill_loss_norm: str = "global"
    teacher_model: str = "tiny-teacher"
    student_model: str = "tiny-student"
    batch_size: int = 8
    micro_batch_size: int = 8
    # teacher SFT in batches of similar length (less padding, faster steps); the short student runs keep
    # shuffled batches: with grouped batches every student of one mini run was worse
    teacher_group_by_length: bool = True
    teacher_epochs: int = 6
    teacher_lr: float = 3e-3
    student_init_steps: int = 400
    student_init_lr: float = 3e-3
    student_epochs: int = 2
    student_lr: float = 1e-3
    student_train_examples: int | None = None  # a student epoch passes over the first N (None: all)
    max_new_tokens: int = 192  # rollouts and evaluation (answers are ~100-170 tokens)
    eval_batch_size: int = 32
    val_limit: int | None = None
    seed: int = 42


RECIPES = {
    "mini": Recipe(name="mini", num_train=2000, num_val=128, num_test=256, max_objects=12,
                   teacher_epochs=6, student_init_steps=400, student_epochs=2, student_train_examples=1000),
    "smoke": Recipe(name="smoke", num_train=32, num_val=8, num_test=8, max_objects=4, tokenizer_vocab=512,
                    batch_size=4, micro_batch_size=2, teacher_epochs=2, student_init_steps=2, student_epochs=2,
                    student_train_examples=8, max_new_tokens=24, eval_batch_size=8),
}


# ---- stage bookkeeping -------------------------------------------------------------------------
def _write_json(path: Path, obj) -> None:
    from planning_eval.loaders import write_json

    write_json(path, obj, indent=1)


# The recipe fields each stage's result depends on: a finished stage is reused only by a recipe that
# agrees on them (another recipe's folder, or a changed setting, is an error naming the fields).
_DATA = ("num_train", "num_val", "num_test", "data_seed", "max_objects")
_INIT = _DATA + ("tokenizer_vocab", "tokenizer_numbers", "chat_template", "teacher_model", "student_model")
_TRAINING = ("batch_size", "micro_batch_size", "seed", "max_new_tokens")
_EVAL = ("max_new_tokens", "eval_batch_size", "val_limit")
_TEACHER = _INIT + _TRAINING + ("teacher_group_by_length", "teacher_epochs", "teacher_lr")
_STUDENT_INIT = _INIT + _TRAINING + ("student_init_steps", "student_init_lr")
_SFT_STUDENT = _STUDENT_INIT + ("student_epochs", "student_lr", "student_train_examples")
_DISTILLED = _TEACHER + _EVAL + _SFT_STUDENT + ("distill_loss_norm",)
STAGE_FIELDS = {
    "data": _DATA, "tokenizer": _DATA + ("tokenizer_vocab", "tokenizer_numbers", "chat_template"), "init": _INIT,
    "teacher": _TEACHER, "teacher_sweep": _TEACHER + _EVAL, "student_init": _STUDENT_INIT,
    "gkd": _DISTILLED, "gkd_sweep": _DISTILLED, "rl": _DISTILLED, "rl_sweep": _DISTILLED,
    "sft_student": _SFT_STUDENT, "sft_student_sweep": _SFT_STUDENT + _EVAL,
}
HEARTBEAT_SECONDS = 5.0  # how often a running stage records its time so far (a killed attempt still counts)


def _recipe_fields(recipe: Recipe, stage: str) -> dict:
    names = STAGE_FIELDS.get(stage) or tuple(f.name for f in dataclasses.fields(recipe) if f.name != "name")
    return json.loads(json.dumps({n: getattr(recipe, n) for n in dict.fromkeys(names)}))


def _check_reuse(marker: Path, result: dict, recipe: Recipe, stage: str) -> None:
    """A finished stage is reused only when it ran with this recipe's values of its fields."""
    if "fields" not in result:
        raise ValueError(f"{marker}: this stage was written by an older version of the pipeline, which did not record "
                         f"its recipe; run recipe {recipe.name!r} in another --out")
    now = _recipe_fields(recipe, stage)
    differ = {k: (result["fields"].get(k), v) for k, v in now.items() if result["fields"].get(k) != v}
    if differ:
        shown = ", ".join(f"{k}: {a!r} there, {b!r} now" for k, (a, b) in list(differ.items())[:6])
        raise ValueError(f"{marker}: stage {stage!r} in this folder ran with recipe {result.get('recipe')!r}, whose "
                         f"settings differ from those of recipe {recipe.name!r} ({shown}); use another --out for it")


def _stage(out: Path, name: str, fn, log, recipe: Recipe) -> dict:
    """Run ``fn`` once: its result is stored in ``out/stages/<name>.json`` with the recipe fields it
    ran with (``STAGE_FIELDS``) and its wall time, summed over attempts: a running stage records its
    time so far in ``<name>.attempt.json`` every few seconds, which the next attempt adds to."""
    import threading

    marker = out / "stages" / f"{name}.json"
    if marker.is_file():
        with open(marker) as f:
            result = json.load(f)
        _check_reuse(marker, result, recipe, name)
        log(f"[{name}] done before ({result['seconds']:.0f} s), reused")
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
            _write_json(attempt, {"seconds": before + time.perf_counter() - t0, "attempts": attempts})

    _write_json(attempt, {"seconds": before, "attempts": attempts})
    beat = threading.Thread(target=heartbeat, daemon=True)
    beat.start()
    try:
        result = dict(fn() or {})
    finally:
        done.set()
        beat.join()
    result.update(seconds=before + time.perf_counter() - t0, attempts=attempts, recipe=recipe.name,
                  fields=_recipe_fields(recipe, name))
    _write_json(marker, result)
    attempt.unlink()
    log(f"[{name}] finished in {result['seconds']:.0f} s")
    return result


def _checkpoints(run_dir: Path) -> list[Path]:
    """epoch_<k> (and a final step_<n>) model directories, in training order."""
    def key(p: Path):
        kind, n = p.name.split("_", 1)
        return (int(n), kind == "step")
    dirs = [p for p in run_dir.iterdir() if p.is_dir() and (p / "config.json").is_file()
            and p.name.split("_", 1)[0] in ("epoch", "step") and p.name.split("_", 1)[1].isdigit()]
    return sorted(dirs, key=key)


# ---- stages ------------------------------------------------------------------------------------
def _train_config(recipe: Recipe, method: str, *, data: Path, out: Path, student: str, teacher: str | None,
                  epochs: int, lr: float, max_steps: int | None, max_examples: int | None,
                  group_by_length: bool = False):
    from distill.presets import tiny

    cfg = tiny(method, student=student, teacher=teacher)
    return dataclasses.replace(
        cfg, seed=recipe.seed, out=str(out),
        data=dataclasses.replace(cfg.data, path=str(data), max_prompt_tokens=2048, max_answer_tokens=256,
                                 max_examples=max_examples, group_by_length=group_by_length,
                                 chat_template=recipe.chat_template),
        train=dataclasses.replace(cfg.train, lr=lr, epochs=epochs, max_steps=max_steps, batch_size=recipe.batch_size,
                                  micro_batch_size=recipe.micro_batch_size, warmup_steps=0,
                                  loss_norm=recipe.distill_loss_norm if method in ("gkd", "rl") else "global"),
        sampling=dataclasses.replace(cfg.sampling, max_new_tokens=recipe.max_new_tokens),
        log=dataclasses.replace(cfg.log, every_steps=10),
    )


def _train(cfg) -> None:
    from distill.checkpoint import latest_checkpoint
    from distill.trainer import train

    resume = cfg.out if latest_checkpoint(cfg.out) else None
    # an unfinished stage without a checkpoint left nothing worth keeping: start it over (logged)
    train(cfg, resume=resume, overwrite=resume is None)


def _sweep(recipe: Recipe, out: Path, data: Path, name: str, run_dir: Path, log) -> dict:
    """Every checkpoint of ``run_dir`` on val; returns the table and the chosen one."""
    from distill.evaluate import evaluate_checkpoint

    rows = []
    for ckpt in _checkpoints(run_dir):
        dest = out / "eval" / name / ckpt.name
        if (dest / "metrics.json").is_file():
            with open(dest / "metrics.json") as f:
                m = json.load(f)
        else:
            m = evaluate_checkpoint(ckpt, data, "val", dest, max_new_tokens=recipe.max_new_tokens,
                                    batch_size=recipe.eval_batch_size, limit=recipe.val_limit)
        l2 = (m["stp3"]["l2"] or {}).get("avg")
        rows.append({"checkpoint": str(ckpt), "name": ckpt.name, "stp3_l2_avg": l2,
                     "format_error_rate": m["format_error_rate"]})
        log(f"  {name} {ckpt.name}: ST-P3 avg L2 {l2 if l2 is None else round(l2, 3)}, "
            f"format errors {100 * m['format_error_rate']:.1f}%")
    if not rows:
        raise RuntimeError(f"{run_dir}: no checkpoint to sweep")
    best_rate = min(r["format_error_rate"] for r in rows)
    eligible = [r for r in rows if r["format_error_rate"] <= best_rate + 0.02 and r["stp3_l2_avg"] is not None]
    best = min(eligible, key=lambda r: r["stp3_l2_avg"]) if eligible else rows[-1]
    return {"rows": rows, "best": best["checkpoint"], "best_name": best["name"]}


def constant_velocity_metrics(data: Path, split: str) -> dict:
    """``planning_eval.metrics.score`` of the constant-velocity baseline on every frame of ``split``."""
    from planning_eval import baselines, layout, load_ground_truth, load_info, load_messages
    from planning_eval.metrics import score

    tokens = [r["token"] for r in load_messages(layout.split_file(data, split))]
    records = load_info(layout.info_file(data))
    return score(baselines.predict("constant_velocity", records, tokens),
                 load_ground_truth(layout.gt_dir(data, split, must_exist=True), tokens=tokens), tokens=tokens)


def _num_params(ckpt: str) -> int:
    from distill.model import CausalLM, Qwen3Config

    with torch.device("meta"):
        return CausalLM(Qwen3Config.from_json(ckpt)).num_parameters()


class _StopAfter(Exception):
    pass


STAGES = ("data", "tokenizer", "init", "teacher", "teacher_sweep", "student_init", "gkd", "gkd_sweep", "rl",
          "rl_sweep", "sft_student", "sft_student_sweep", "test", "report")


def run_pipeline(recipe: Recipe, out: str | os.PathLike, *, log=print, stop_after: str | None = None) -> dict:
    """Run (or finish) every stage of ``recipe`` in ``out``; returns the report dict (or, with
    ``stop_after``, the finished stages' results once that stage is done)."""
    if stop_after is not None and stop_after not in STAGES:
        raise ValueError(f"stop_after must be one of {STAGES}, got {stop_after!r}")
    try:
        return _run(recipe, Path(out), log, stop_after)
    except _StopAfter as stop:
        return stop.args[0]


def _run(recipe: Recipe, out: Path, log, stop_after: str | None) -> dict:
    from distill.checkpoint import save_checkpoint
    from distill.model import CausalLM
    from distill.presets import model_preset
    from distill.tokenizer import load_tokenizer, model_vocab_size, save_tokenizer, train_tokenizer
    from planning_eval import layout, load_messages, synthetic

    out.mkdir(parents=True, exist_ok=True)
    data = out / "data"
    stages: dict[str, dict] = {}

    def stage(name, fn):
        stages[name] = _stage(out, name, fn, log, recipe)
        if name == stop_after:
            raise _StopAfter(stages)
        return stages[name]

    stage("data", lambda: {"counts": synthetic.write_dataset(
        data, recipe.num_train, recipe.num_val, recipe.data_seed, num_test=recipe.num_test,
        max_objects=recipe.max_objects)})

    def make_tokenizer():
        texts = [m["content"] for r in load_messages(layout.split_file(data, "train")) for m in r["messages"]]
        tok = train_tokenizer(texts, recipe.tokenizer_vocab, numbers=recipe.tokenizer_numbers,
                              chat_template=recipe.chat_template)
        save_tokenizer(tok, out / "tokenizer")
        return {"size": len(tok), "numbers": recipe.tokenizer_numbers, "chat_template": recipe.chat_template}
    stage("tokenizer", make_tokenizer)

    def make_init():
        tok = load_tokenizer(out / "tokenizer")
        vocab = model_vocab_size(tok)
        result = {}
        for role, preset, seed in (("teacher", recipe.teacher_model, 1), ("student", recipe.student_model, 2)):
            model = CausalLM(model_preset(preset, vocab), seed=seed)
            path = out / "init" / role
            save_checkpoint(path, model_state=model.state_dict(), model_config=model.config, tokenizer=tok,
                            run_config=None)
            result[role] = {"path": str(path), "preset": preset, "params": model.num_parameters()}
        return result
    init = stage("init", make_init)

    def train_stage(method, run, student, teacher, epochs, lr, max_steps=None, max_examples=None,
                    group_by_length=False):
        cfg = _train_config(recipe, method, data=data, out=out / run, student=student, teacher=teacher,
                            epochs=epochs, lr=lr, max_steps=max_steps, max_examples=max_examples,
                            group_by_length=group_by_length)
        _train(cfg)
        return {"run": str(out / run), "checkpoints": [str(p) for p in _checkpoints(out / run)]}

    stage("teacher", lambda: train_stage("sft", "teacher", init["teacher"]["path"], None, recipe.teacher_epochs,
                                          recipe.teacher_lr, group_by_length=recipe.teacher_group_by_length))
    teacher_best = stage("teacher_sweep", lambda: _sweep(recipe, out, data, "teacher", out / "teacher", log))["best"]
    student_init = stage("student_init", lambda: train_stage(
        "sft", "student_init", init["student"]["path"], None, 1, recipe.student_init_lr,
        max_steps=recipe.student_init_steps))["checkpoints"][-1]

    best = {"teacher": teacher_best, "student_init": student_init}
    for name, method, teacher in (("gkd", "gkd", teacher_best), ("rl", "rl", teacher_best),
                                  ("sft_student", "sft", None)):
        stage(name, functools.partial(train_stage, method, name, student_init, teacher, recipe.student_epochs,
                                      recipe.student_lr, max_examples=recipe.student_train_examples))
        best[name] = stage(f"{name}_sweep", functools.partial(_sweep, recipe, out, data, name, out / name, log))["best"]

    def test_stage():
        from distill.evaluate import evaluate_checkpoint

        rows = {}
        for name in ROW_NAMES[:-1]:
            m = evaluate_checkpoint(best[name], data, "test", out / "eval" / "test" / name,
                                    max_new_tokens=recipe.max_new_tokens, batch_size=recipe.eval_batch_size)
            rows[name] = {"checkpoint": best[name], "params": _num_params(best[name]), **m}
        rows["constant_velocity"] = {"checkpoint": None, "params": 0, **constant_velocity_metrics(data, "test")}
        return {"rows": rows}
    test = stage("test", test_stage)

    from distill.report import write_report

    report = write_report(out, recipe, stages, test["rows"], best)
    log(f"report: {out / 'report.md'}")
    return report


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(prog="python -m distill.pipeline", description=__doc__.split("\n")[0])
    p.add_argument("--recipe", choices=sorted(RECIPES), default="mini")
    p.add_argument("--out", required=True)
    p.add_argument("--stop-after", choices=STAGES, default=None, help="stop once this stage is done")
    p.add_argument("--threads", type=int, default=None, help="torch CPU threads (default: torch's choice)")
    p.add_argument("--distill-loss-norm", choices=("global", "sequence", "legacy"), default=None,
                   help="train.loss_norm of the gkd and rl stages (default: the recipe's)")
    args = p.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    recipe = RECIPES[args.recipe]
    if args.distill_loss_norm:
        recipe = dataclasses.replace(recipe, distill_loss_norm=args.distill_loss_norm)
    return run_pipeline(recipe, args.out, stop_after=args.stop_after)


if __name__ == "__main__":
    main()
