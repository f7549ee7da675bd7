"""The main job end to end: the paper in miniature, from synthetic scenes to its Table 1, with seeds.

``python -m distill.experiment --recipe mini --out runs/mini`` (the README's ``make mini``) runs each
stage once (a second invocation reuses every finished stage that ran with the same values of the
recipe fields it depends on, ``STAGE_FIELDS``, and on the same results of the stages it depends on,
whose digests its marker records; it refuses a folder whose stages disagree on the fields, and runs
a stage again whose dependencies' results changed, e.g. ``test_controls`` once a control row is
added; a killed training stage resumes from its latest checkpoint, and its reported time is the sum
of its attempts).
Stages are named ``<base>.<seed>`` (``gkd.s1``: the GKD student of student seed 1; ``teacher.t0``):

  1. ``data``: synthetic GPT-Driver scenes (``planning_eval.synthetic``): train / val / test.
  2. ``tokenizer``: a Qwen-style byte-level BPE trained on the training split (``distill.qwen3.tokenizer``),
     numbers cut into their integer digits and a two-decimal fraction token (``.07``;
     ``tokenizer_numbers``): models trained from scratch on a CPU learn a waypoint's fraction as one
     token, where Qwen's one-token-per-digit split left the tenths unlearnt (BENCHMARKS.md, teacher probe).
  3. ``teacher.t<k>``: a randomly initialised teacher in the Qwen3 architecture (model presets), then
     its SFT (cross-entropy on the answers), a checkpoint per epoch, in batches of similar length
     (``teacher_group_by_length``). One per teacher seed; the first teacher seed's teacher teaches
     every student.
  4. ``teacher_sweep.t<k>``: every teacher checkpoint evaluated on val (greedy); the best is the teacher.
  5. ``student_init.s<k>``: a randomly initialised ~5x smaller student and its short SFT warm-up on
     the ground-truth answers (``student_init_steps``), the stand-in for the pretrained Qwen3-1.7B of
     the paper, which already writes text but has not learnt the task. Every student of seed k starts
     from this checkpoint.
  6. ``gkd.s<k>``, ``rl.s<k>``, ``sft_student.s<k>``: GKD (JSD beta 0.5, lambda 0.5 coin, T = 0.9),
     the RL baseline (sampled-token advantage, T = 0.7) and continued SFT (the natural extra
     baseline), the same number of epochs and the same learning rate (the paper's protocol), a
     checkpoint per epoch.
  7. ``*_sweep.s<k>``: every checkpoint on val; the best checkpoint per run (the paper's protocol).
  8. ``test.t<k>``, ``test.s<k>``: the best checkpoints and the student before distillation scored
     on the held-out test split (the constant-velocity baseline is scored by the report).
  9. ``closed_loop.s<k>``, ``closed_loop_reference``: the same checkpoints (and the teacher, constant
     velocity and the expert replay) driving ``closed_loop_episodes`` synthetic episodes closed loop
     (``planning_eval.closed_loop``), with the open-loop L2 of their first frames beside it.
 10. Controls, where the recipe asks for them (``capacity_control``, ``lr_sweep``): the student
     trained on the ground truth for as long as the teacher (``sft_long.s<k>``: the teacher's
     examples, epochs and learning rate, from the same random student), GKD for as long
     (``gkd_long.s<k>``: the teacher's examples and epochs at the students' learning rate, from the
     seed's warm-up), and each method at the
     other learning rates of ``lr_sweep`` (``<method>_lr.s<k>.lr<value>``), chosen on val.
 11. ``report``: ``report.md``, ``report.json``, figures (``distill.experiment.report``): every row as mean,
     standard deviation and range over the seeds, per-seed rows, the paper's three findings computed.

What a seed covers: student seed k sets the student's random initialisation (weights seed
``2 + 1000 k``), the order of the training data and every rollout's sampling (``RunConfig.seed`` =
``seed + k``) of its warm-up and its three runs; the data, the tokenizer and the teacher are shared.
A teacher seed k sets the teacher's initialisation (``1 + 1000 k``) and its data order.

Why a ``Recipe`` beside ``RunConfig``: a recipe describes one experiment, many training runs and
their evaluations over one synthetic dataset, so it holds what those runs share (data sizes, the
models, batch sizes, the template, the students' learning rate and epochs, the seeds) and what no
single run has (which stages exist, the evaluation split sizes, the checkpoint sweep, the closed
loop). Each training stage builds its ``RunConfig`` from the ``tiny`` run preset and the recipe's
values (``_train_config``), so every run of a pipeline is an ordinary ``train.py`` run whose
``run_config.json`` says how it ran.

Workers: ``--workers N`` runs up to N stages at once, each in a child process
(``python -m distill.experiment --only STAGE``) with ``threads // N`` torch threads (and
``OMP_WAIT_POLICY=PASSIVE`` unless set): on a small CPU the tiny models scale poorly with threads,
so two one-thread stages finish sooner than one two-thread stage after another. The first
teacher is the exception (``Node.solo``): it is the critical path (every distilled student waits for
it), and its larger model does scale, so it trains alone with all ``threads``. On 2 cores its 1,500
steps ran at ~1.5 it/s on one thread beside a student stage, and alone on two in 7 min 20 s
(3.4 it/s, quiet machine). A stage's numbers depend on its thread count (float reductions take other
paths), so the stage records it.

Checkpoint selection: the lowest ST-P3 average L2 on val among the checkpoints whose format
error rate is within 2 points of the best rate (a checkpoint that parses few frames cannot win
on the few it parses). Geometry is computed on parsed frames and the tables print N.

Recipes: ``mini`` (the real miniature experiment, sized for a 2-core CPU) and ``smoke`` (the same
stages at toy size, for CI: it checks that everything runs and the report has every row).
"""
from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import os
import subprocess
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import torch

__all__ = ["Recipe", "RECIPES", "STAGES", "STAGE_FIELDS", "run_pipeline", "main", "ROW_NAMES", "STUDENT_ROWS",
           "stage_graph", "Node"]

ROW_NAMES = ("teacher", "gkd", "rl", "sft_student", "student_init", "constant_velocity")
STUDENT_ROWS = ("gkd", "rl", "sft_student", "student_init")  # the rows with one value per student seed
METHODS = {"gkd": "gkd", "rl": "rl", "sft_student": "sft"}  # student run -> train.py method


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
    # how the BPE cuts numbers (distill.qwen3.tokenizer): "decimal" gives each two-decimal fraction one token. With
    # Qwen's one-digit pieces the tiny teacher never learnt the tenths of a waypoint (BENCHMARKS.md, teacher probe)
    tokenizer_numbers: str = "decimal"
    chat_template: str = "qwen3_nothink"  # the paper's (distill.qwen3.chat); every stage renders with it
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
    student_seeds: tuple[int, ...] = (0,)  # module docstring: what a seed covers
    teacher_seeds: tuple[int, ...] = (0,)  # the first one's teacher teaches every student
    closed_loop_episodes: int = 16  # 0: no closed-loop stages
    closed_loop_duration: float = 8.0
    closed_loop_replan_every: float = 1.0
    closed_loop_seed: int = 1
    capacity_control: bool = False  # sft_long, gkd_long: the student trained for as long as the teacher
    lr_sweep: tuple[float, ...] = ()  # each method also at these learning rates (first student seed)

    def __post_init__(self):
        for name in ("student_seeds", "teacher_seeds"):
            seeds = getattr(self, name)
            if not seeds or len(set(seeds)) != len(seeds) or any(not isinstance(s, int) or s < 0 for s in seeds):
                raise ValueError(f"Recipe.{name} must be distinct integers >= 0, got {seeds!r}")
        if any(lr <= 0 or lr == self.student_lr for lr in self.lr_sweep):
            raise ValueError(f"Recipe.lr_sweep: learning rates > 0 other than student_lr, got {self.lr_sweep!r}")

    @property
    def primary_teacher_seed(self) -> int:
        return self.teacher_seeds[0]


RECIPES = {
    "mini": Recipe(name="mini", num_train=2000, num_val=128, num_test=256, max_objects=12,
                   teacher_epochs=6, student_init_steps=400, student_epochs=4, student_train_examples=500,
                   student_seeds=(0, 1, 2)),
    "smoke": Recipe(name="smoke", num_train=32, num_val=8, num_test=8, max_objects=4, tokenizer_vocab=512,
                    batch_size=4, micro_batch_size=2, teacher_epochs=2, student_init_steps=2, student_epochs=2,
                    student_train_examples=8, max_new_tokens=24, eval_batch_size=8, student_seeds=(0, 1),
                    closed_loop_episodes=2, closed_loop_duration=2.0, capacity_control=True, lr_sweep=(3e-3,)),
}


# ---- stage bookkeeping -------------------------------------------------------------------------
def _write_json(path: Path, obj) -> None:
    from planning_eval.loaders import write_json

    write_json(path, obj, indent=1)


# The recipe fields each stage's result depends on (by the stage's base name, before the first "."): a
# finished stage is reused only by a recipe that agrees on them (another recipe's folder, or a changed
# setting, is an error naming the fields). The seed of a stage is in its name.
_DATA = ("num_train", "num_val", "num_test", "data_seed", "max_objects")
_TOKENIZER = _DATA + ("tokenizer_vocab", "tokenizer_numbers", "chat_template")
_TRAINING = ("batch_size", "micro_batch_size", "seed", "max_new_tokens")
_EVAL = ("max_new_tokens", "eval_batch_size", "val_limit")
_TEACHER = _TOKENIZER + _TRAINING + ("teacher_model", "teacher_group_by_length", "teacher_epochs", "teacher_lr")
_STUDENT_INIT = _TOKENIZER + _TRAINING + ("student_model", "student_init_steps", "student_init_lr")
_SFT_STUDENT = _STUDENT_INIT + ("student_epochs", "student_lr", "student_train_examples")
_DISTILLED = _TEACHER + _EVAL + _SFT_STUDENT + ("distill_loss_norm", "primary_teacher_seed")
_CLOSED = ("closed_loop_episodes", "closed_loop_duration", "closed_loop_replan_every", "closed_loop_seed")
_SFT_LONG = _TEACHER + ("student_model",)
STAGE_FIELDS = {
    "data": _DATA, "tokenizer": _TOKENIZER, "teacher": _TEACHER, "teacher_sweep": _TEACHER + _EVAL,
    "student_init": _STUDENT_INIT, "gkd": _DISTILLED, "gkd_sweep": _DISTILLED, "rl": _DISTILLED,
    "rl_sweep": _DISTILLED, "sft_student": _SFT_STUDENT, "sft_student_sweep": _SFT_STUDENT + _EVAL,
    "test": _DISTILLED, "closed_loop": _DISTILLED + _CLOSED, "closed_loop_reference": _TEACHER + _EVAL + _CLOSED,
    "sft_long": _SFT_LONG, "sft_long_sweep": _SFT_LONG + _EVAL, "gkd_long": _DISTILLED, "gkd_long_sweep": _DISTILLED,
    "gkd_lr": _DISTILLED, "gkd_lr_sweep": _DISTILLED,
    "rl_lr": _DISTILLED, "rl_lr_sweep": _DISTILLED, "sft_student_lr": _SFT_STUDENT,
    "sft_student_lr_sweep": _SFT_STUDENT + _EVAL,
    "test_controls": _DISTILLED + _SFT_LONG,  # which controls it scores: its dependencies (their digests)
}
STAGES = ("data", "tokenizer", "teacher", "teacher_sweep", "student_init", "gkd", "gkd_sweep", "rl", "rl_sweep",
          "sft_student", "sft_student_sweep", "test", "closed_loop", "closed_loop_reference", "sft_long",
          "sft_long_sweep", "gkd_long", "gkd_long_sweep", "gkd_lr", "gkd_lr_sweep", "rl_lr", "rl_lr_sweep",
          "sft_student_lr", "sft_student_lr_sweep", "test_controls", "report")  # base names, in order
HEARTBEAT_SECONDS = 5.0  # how often a running stage records its time so far (a killed attempt still counts)


def _base(stage: str) -> str:
    return stage.split(".", 1)[0]


def _recipe_fields(recipe: Recipe, stage: str) -> dict:
    names = STAGE_FIELDS.get(_base(stage)) or tuple(f.name for f in dataclasses.fields(recipe) if f.name != "name")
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


_NOT_OUTPUT = ("seconds", "attempts", "threads", "recipe", "fields", "deps")  # a result's bookkeeping


def _digest(result: dict) -> str:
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
    now, then = {d: _digest(r) for d, r in deps.items()}, result["deps"]
    parts = [f"{label}: {', '.join(names)}" for label, names in (
        ("new", sorted(now.keys() - then.keys())), ("dropped", sorted(then.keys() - now.keys())),
        ("changed", sorted(d for d in now.keys() & then.keys() if now[d] != then[d]))) if names]
    return "; ".join(parts) or None


def _finished(out: Path, name: str, recipe: Recipe, deps: dict | None = None) -> dict | None:
    """The stored result of stage ``name``, or None if it has not finished or, given ``deps`` (the
    results of its dependencies by name), ran on other results of them (``_changed_deps``)."""
    marker = out / "stages" / f"{name}.json"
    if not marker.is_file():
        return None
    with open(marker) as f:
        result = json.load(f)
    _check_reuse(marker, result, recipe, name)
    return None if _changed_deps(result, deps) else result


def _stage(out: Path, name: str, fn, log, recipe: Recipe, deps: dict | None = None) -> dict:
    """Run ``fn`` once: its result is stored in ``out/stages/<name>.json`` with the recipe fields it
    ran with (``STAGE_FIELDS``), the digests of its dependencies' results (``deps``, name -> result),
    its torch thread count and its wall time, summed over attempts: a running stage records its time
    so far in ``<name>.attempt.json`` every few seconds, which the next attempt adds to. A finished
    stage is reused while its dependencies' results are those it ran on; otherwise it runs again
    (e.g. ``test_controls`` once a control row is added), and so, if its result changes, do the
    stages that depend on it. A training stage that runs again resumes from its run's checkpoints."""
    import threading

    marker = out / "stages" / f"{name}.json"
    result = _finished(out, name, recipe)
    if result is not None:
        why = _changed_deps(result, deps)
        if why is None:
            log(f"[{name}] done before ({result['seconds']:.0f} s), reused")
            return result
        log(f"[{name}] its dependencies changed since it ran ({why}): running it again")
        marker.unlink()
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
                  fields=_recipe_fields(recipe, name), threads=torch.get_num_threads(),
                  deps={d: _digest(r) for d, r in (deps or {}).items()})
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


def _rel(out: Path, path) -> str:
    """``path`` relative to the run directory (report.json and the markers hold no machine's paths)."""
    return os.path.relpath(Path(path), out)


# ---- stages ------------------------------------------------------------------------------------
def _train_config(recipe: Recipe, method: str, *, data: Path, out: Path, student: str, teacher: str | None,
                  epochs: int, lr: float, max_steps: int | None, max_examples: int | None,
                  group_by_length: bool = False, seed: int = 0):
    from distill.training import methods
    from distill.training.presets import tiny

    cfg = tiny(method, student=student, teacher=teacher)
    distilled = methods.method(method).needs_teacher
    return dataclasses.replace(
        cfg, seed=recipe.seed + seed, out=str(out),
        data=dataclasses.replace(cfg.data, path=str(data), max_prompt_tokens=2048, max_answer_tokens=256,
                                 max_examples=max_examples, group_by_length=group_by_length,
                                 chat_template=recipe.chat_template),
        train=dataclasses.replace(cfg.train, lr=lr, epochs=epochs, max_steps=max_steps, batch_size=recipe.batch_size,
                                  micro_batch_size=recipe.micro_batch_size, warmup_steps=0,
                                  loss_norm=recipe.distill_loss_norm if distilled else "global"),
        sampling=dataclasses.replace(cfg.sampling, max_new_tokens=recipe.max_new_tokens),
        log=dataclasses.replace(cfg.log, every_steps=10),
    )


def _train(cfg) -> None:
    from distill.training.checkpoint import latest_checkpoint
    from distill.training.trainer import train

    resume = cfg.out if latest_checkpoint(cfg.out) else None
    # an unfinished stage without a checkpoint left nothing worth keeping: start it over (logged)
    train(cfg, resume=resume, overwrite=resume is None)


def _sweep(recipe: Recipe, out: Path, data: Path, name: str, run_dir: Path, log) -> dict:
    """Every checkpoint of ``run_dir`` on val; returns the table and the chosen one (paths relative to ``out``)."""
    from distill.evaluation.evaluate import evaluate_checkpoint

    rows = []
    for ckpt in _checkpoints(run_dir):
        dest = out / "eval" / "val" / name / ckpt.name
        if (dest / "metrics.json").is_file():
            with open(dest / "metrics.json") as f:
                m = json.load(f)
        else:
            m = evaluate_checkpoint(ckpt, data, "val", dest, max_new_tokens=recipe.max_new_tokens,
                                    batch_size=recipe.eval_batch_size, limit=recipe.val_limit, progress=False)
        l2 = (m["stp3"]["l2"] or {}).get("avg")
        rows.append({"checkpoint": _rel(out, ckpt), "name": ckpt.name, "stp3_l2_avg": l2,
                     "format_error_rate": m["format_error_rate"]})
        log(f"  {name} {ckpt.name}: ST-P3 avg L2 {l2 if l2 is None else round(l2, 3)}, "
            f"format errors {100 * m['format_error_rate']:.1f}%")
    if not rows:
        raise RuntimeError(f"{run_dir}: no checkpoint to sweep")
    return {"rows": rows, **_choose(rows)}


def _choose(rows: list[dict]) -> dict:
    """The sweep's rule (module docstring): the lowest val L2 among the checkpoints whose format error
    rate is within 2 points of the best rate; the last checkpoint when none parsed a frame."""
    best_rate = min(r["format_error_rate"] for r in rows)
    eligible = [r for r in rows if r["format_error_rate"] <= best_rate + 0.02 and r["stp3_l2_avg"] is not None]
    best = min(eligible, key=lambda r: r["stp3_l2_avg"]) if eligible else rows[-1]
    return {"best": best["checkpoint"], "best_name": best["name"], "best_stp3_l2_avg": best["stp3_l2_avg"],
            "best_format_error_rate": best["format_error_rate"]}


def _num_params(ckpt) -> int:
    from distill.qwen3.model import CausalLM, Qwen3Config

    with torch.device("meta"):
        return CausalLM(Qwen3Config.from_json(ckpt)).num_parameters()


@dataclass(frozen=True)
class Node:
    """One stage: ``fn(results)`` gets the results of the finished stages by name."""

    name: str
    deps: tuple[str, ...]
    fn: Callable[[dict], dict]
    solo: bool = False  # under --workers: runs alone, with every thread (the critical path; module docstring)


def stage_graph(recipe: Recipe, out: Path, log=print) -> list[Node]:
    """The recipe's stages in an order that respects their dependencies (module docstring)."""
    from planning_eval import layout, load_messages, synthetic

    out = Path(out)
    data = out / "data"
    nodes: list[Node] = []

    def add(name, deps, fn, solo=False):
        nodes.append(Node(name, tuple(deps), fn, solo))

    add("data", (), lambda r: {"counts": synthetic.write_dataset(
        data, recipe.num_train, recipe.num_val, recipe.data_seed, num_test=recipe.num_test,
        max_objects=recipe.max_objects)})

    def make_tokenizer(r):
        from distill.qwen3.tokenizer import save_tokenizer, train_tokenizer

        texts = [m["content"] for row in load_messages(layout.split_file(data, "train")) for m in row["messages"]]
        tok = train_tokenizer(texts, recipe.tokenizer_vocab, numbers=recipe.tokenizer_numbers,
                              chat_template=recipe.chat_template)
        save_tokenizer(tok, out / "tokenizer")
        return {"size": len(tok), "numbers": recipe.tokenizer_numbers, "chat_template": recipe.chat_template}
    add("tokenizer", ("data",), make_tokenizer)

    def random_init(role: str, preset: str, weights_seed: int, tag: str) -> str:
        """A randomly initialised model directory (deterministic: rewritten identically on a retry)."""
        from distill.qwen3.model import CausalLM
        from distill.qwen3.tokenizer import load_tokenizer, model_vocab_size
        from distill.training.checkpoint import save_checkpoint
        from distill.training.presets import model_preset

        path = out / "init" / f"{role}.{tag}"
        if not (path / "model.safetensors").is_file():
            tok = load_tokenizer(out / "tokenizer")
            model = CausalLM(model_preset(preset, model_vocab_size(tok)), seed=weights_seed)
            save_checkpoint(path, model_state=model.state_dict(), model_config=model.config, tokenizer=tok,
                            run_config=None)
        return str(path)

    def train_run(method, run: str, student: str, teacher: str | None, epochs, lr, *, seed: int, max_steps=None,
                  max_examples=None, group_by_length=False) -> dict:
        cfg = _train_config(recipe, method, data=data, out=out / run, student=student, teacher=teacher,
                            epochs=epochs, lr=lr, max_steps=max_steps, max_examples=max_examples,
                            group_by_length=group_by_length, seed=seed)
        _train(cfg)
        return {"run": run, "checkpoints": [_rel(out, p) for p in _checkpoints(out / run)]}

    def sweep(name: str, run: str):
        return lambda r: _sweep(recipe, out, data, name, out / run, log)

    def best_of(results, name) -> str:
        return str(out / results[name]["best"])

    # teachers
    for t in recipe.teacher_seeds:
        def teacher(r, t=t):
            init = random_init("teacher", recipe.teacher_model, 1 + 1000 * t, f"t{t}")
            return train_run("sft", f"teacher/t{t}", init, None, recipe.teacher_epochs, recipe.teacher_lr, seed=t,
                             group_by_length=recipe.teacher_group_by_length)
        # every distilled student waits for the first teacher: it trains alone, on all threads, under --workers
        add(f"teacher.t{t}", ("tokenizer",), teacher, solo=t == recipe.primary_teacher_seed)
        add(f"teacher_sweep.t{t}", (f"teacher.t{t}",), sweep(f"teacher.t{t}", f"teacher/t{t}"))
    teacher_sweep = f"teacher_sweep.t{recipe.primary_teacher_seed}"

    # students, one set per seed
    for s in recipe.student_seeds:
        def student_init(r, s=s):
            init = random_init("student", recipe.student_model, 2 + 1000 * s, f"s{s}")
            return train_run("sft", f"student_init/s{s}", init, None, 1, recipe.student_init_lr, seed=s,
                             max_steps=recipe.student_init_steps)
        add(f"student_init.s{s}", ("tokenizer",), student_init)
        for name, method in METHODS.items():
            deps = (f"student_init.s{s}",) + ((teacher_sweep,) if method != "sft" else ())

            def student(r, s=s, name=name, method=method):
                teacher = best_of(r, teacher_sweep) if method != "sft" else None
                return train_run(method, f"{name}/s{s}", str(out / r[f"student_init.s{s}"]["checkpoints"][-1]),
                                 teacher, recipe.student_epochs, recipe.student_lr, seed=s,
                                 max_examples=recipe.student_train_examples)
            add(f"{name}.s{s}", deps, student)
            add(f"{name}_sweep.s{s}", (f"{name}.s{s}",), sweep(f"{name}.s{s}", f"{name}/s{s}"))

    # test split: the teachers, then each seed's students
    def test_rows(r, names: dict[str, str]) -> dict:
        from distill.evaluation.evaluate import evaluate_checkpoint

        rows = {}
        for row, ckpt in names.items():
            m = evaluate_checkpoint(ckpt, data, "test", out / "eval" / "test" / row, progress=False,
                                    max_new_tokens=recipe.max_new_tokens, batch_size=recipe.eval_batch_size)
            m["checkpoint"] = _rel(out, ckpt)
            rows[row] = {"params": _num_params(ckpt), **m}
        return {"rows": rows}

    for t in recipe.teacher_seeds:
        add(f"test.t{t}", (f"teacher_sweep.t{t}",),
            lambda r, t=t: test_rows(r, {f"teacher.t{t}": best_of(r, f"teacher_sweep.t{t}")}))

    def student_checkpoints(r, s) -> dict[str, str]:
        names = {f"{n}.s{s}": best_of(r, f"{n}_sweep.s{s}") for n in METHODS}
        names[f"student_init.s{s}"] = str(out / r[f"student_init.s{s}"]["checkpoints"][-1])
        return names

    for s in recipe.student_seeds:
        deps = (f"student_init.s{s}",) + tuple(f"{n}_sweep.s{s}" for n in METHODS)
        add(f"test.s{s}", deps, lambda r, s=s: test_rows(r, student_checkpoints(r, s)))

    # closed loop
    if recipe.closed_loop_episodes:
        def drive(planners: dict) -> dict:
            from distill.evaluation.closed_loop import ModelPlanner
            from planning_eval import closed_loop as sim

            episodes = synthetic.generate_episodes(recipe.closed_loop_episodes, recipe.closed_loop_seed,
                                                   duration=recipe.closed_loop_duration,
                                                   max_objects=recipe.max_objects)
            rows = {}
            for row, planner in planners.items():
                if isinstance(planner, str) and planner in sim.PLANNERS:
                    p = sim.PLANNERS[planner]()
                else:
                    p = ModelPlanner(planner, max_new_tokens=recipe.max_new_tokens,
                                     batch_size=recipe.eval_batch_size)
                run = sim.run_closed_loop(p, episodes, replan_every=recipe.closed_loop_replan_every)
                res = sim.evaluate(run)
                rows[row] = {"checkpoint": None if planner in sim.PLANNERS else _rel(out, planner),
                             "aggregate": res["aggregate"], "open_loop": res["open_loop"], "timing": res["timing"],
                             "config": res["config"], "episodes": res["episodes"],
                             "paths": run.xy[:4].round(3).tolist()}  # the figure: 4 episodes
                log(f"  closed loop {row}: collision rate {res['aggregate']['collision_rate']}, "
                    f"progress {res['aggregate']['progress']}, parse failures {res['aggregate']['parse_failures']}")
            return {"rows": rows}

        add("closed_loop_reference", (teacher_sweep,), lambda r: drive({
            f"teacher.t{recipe.primary_teacher_seed}": best_of(r, teacher_sweep),
            "constant_velocity": "constant_velocity", "expert": "expert"}))
        for s in recipe.student_seeds:
            deps = (f"student_init.s{s}",) + tuple(f"{n}_sweep.s{s}" for n in METHODS)
            add(f"closed_loop.s{s}", deps, lambda r, s=s: drive(student_checkpoints(r, s)))

    # controls (first student seed)
    s0 = recipe.student_seeds[0]
    control_tests: dict[str, Callable] = {}
    control_deps: list[str] = []
    if recipe.capacity_control:
        def sft_long(r):
            init = random_init("student", recipe.student_model, 2 + 1000 * s0, f"s{s0}")
            return train_run("sft", f"sft_long/s{s0}", init, None, recipe.teacher_epochs, recipe.teacher_lr,
                             seed=s0, group_by_length=recipe.teacher_group_by_length)
        add(f"sft_long.s{s0}", ("tokenizer",), sft_long)
        add(f"sft_long_sweep.s{s0}", (f"sft_long.s{s0}",), sweep(f"sft_long.s{s0}", f"sft_long/s{s0}"))
        control_deps.append(f"sft_long_sweep.s{s0}")
        control_tests[f"sft_long.s{s0}"] = lambda r: best_of(r, f"sft_long_sweep.s{s0}")

        def gkd_long(r):
            """GKD for the teacher's budget: its epochs over every training example, from the warm-up."""
            return train_run("gkd", f"gkd_long/s{s0}", str(out / r[f"student_init.s{s0}"]["checkpoints"][-1]),
                             best_of(r, teacher_sweep), recipe.teacher_epochs, recipe.student_lr, seed=s0)
        add(f"gkd_long.s{s0}", (f"student_init.s{s0}", teacher_sweep), gkd_long)
        add(f"gkd_long_sweep.s{s0}", (f"gkd_long.s{s0}",), sweep(f"gkd_long.s{s0}", f"gkd_long/s{s0}"))
        control_deps.append(f"gkd_long_sweep.s{s0}")
        control_tests[f"gkd_long.s{s0}"] = lambda r: best_of(r, f"gkd_long_sweep.s{s0}")
    for lr in recipe.lr_sweep:
        for name, method in METHODS.items():
            tag = f"{name}_lr.s{s0}.lr{lr:g}"
            deps = (f"student_init.s{s0}",) + ((teacher_sweep,) if method != "sft" else ())

            def at_lr(r, name=name, method=method, lr=lr):
                teacher = best_of(r, teacher_sweep) if method != "sft" else None
                return train_run(method, f"{name}/s{s0}_lr{lr:g}",
                                 str(out / r[f"student_init.s{s0}"]["checkpoints"][-1]), teacher,
                                 recipe.student_epochs, lr, seed=s0, max_examples=recipe.student_train_examples)
            add(tag, deps, at_lr)
            sweep_tag = f"{name}_lr_sweep.s{s0}.lr{lr:g}"
            add(sweep_tag, (tag,), sweep(tag, f"{name}/s{s0}_lr{lr:g}"))
            control_deps.append(sweep_tag)
    if recipe.lr_sweep:
        def lr_candidates(r, name):
            """(learning rate, its val sweep's result) for each rate the method ran at, the shared
            rate first (it wins a tie)."""
            cands = [(recipe.student_lr, r[f"{name}_sweep.s{s0}"])]
            return cands + [(lr, r[f"{name}_lr_sweep.s{s0}.lr{lr:g}"]) for lr in recipe.lr_sweep]

        def best_lr_checkpoint(r, name):
            """The method's best learning rate on val (its chosen checkpoint's val L2), test checkpoint."""
            lr, res = best_learning_rate(lr_candidates(r, name))
            return lr, str(out / res["best"])
        for name in METHODS:
            control_deps.append(f"{name}_sweep.s{s0}")
            control_tests[f"{name}_best_lr.s{s0}"] = lambda r, name=name: best_lr_checkpoint(r, name)[1]

    if control_tests:
        def test_controls(r):
            res = test_rows(r, {row: fn(r) for row, fn in control_tests.items()})
            if recipe.lr_sweep:
                res["best_lr"] = {name: best_lr_checkpoint(r, name)[0] for name in METHODS}
                res["val_per_lr"] = {name: [{"lr": lr, "shared": lr == recipe.student_lr,
                                             "stp3_l2_avg": c["best_stp3_l2_avg"],
                                             "format_error_rate": c["best_format_error_rate"]}
                                            for lr, c in sorted(lr_candidates(r, name), key=lambda c: c[0])]
                                    for name in METHODS}
            return res
        add("test_controls", tuple(dict.fromkeys(control_deps)), test_controls)
    return nodes


def best_learning_rate(candidates: list[tuple[float, dict]]) -> tuple[float, dict]:
    """The (learning rate, val sweep result) of the lowest val ST-P3 L2 (``best_stp3_l2_avg``) among
    ``candidates``, a rate whose chosen checkpoint fails the format more often than not
    (``best_format_error_rate`` > 0.5) or has no L2 ranked last; on a tie the earlier candidate wins
    (the pipeline lists the shared rate first)."""
    def key(c):
        res = c[1]
        l2 = res["best_stp3_l2_avg"]
        return res["best_format_error_rate"] > 0.5, l2 if l2 is not None else float("inf")
    return min(candidates, key=key)


# ---- running the graph -------------------------------------------------------------------------
class _StopAfter(Exception):
    pass


def _select(nodes: list[Node], stop_after: str | None) -> list[Node]:
    """Every node, or (``stop_after``: a base name) the nodes of that base and what they depend on."""
    if stop_after is None:
        return nodes
    by_name = {n.name: n for n in nodes}
    keep, todo = set(), [n.name for n in nodes if _base(n.name) == stop_after]
    while todo:
        name = todo.pop()
        if name not in keep:
            keep.add(name)
            todo.extend(by_name[name].deps)
    return [n for n in nodes if n.name in keep]


def run_pipeline(recipe: Recipe, out: str | os.PathLike, *, log=print, stop_after: str | None = None,
                 workers: int = 1, threads: int | None = None) -> dict:
    """Run (or finish) every stage of ``recipe`` in ``out``; returns the report dict (or, with
    ``stop_after``, a base stage name, the finished results of that stage's nodes and what they need).
    ``workers`` > 1 runs independent stages in child processes (module docstring)."""
    if stop_after is not None and stop_after not in STAGES:
        raise ValueError(f"stop_after must be one of {STAGES}, got {stop_after!r}")
    if workers < 1:
        raise ValueError(f"workers (--workers) must be >= 1, got {workers}")
    from planning_eval.files import DirectoryLock

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    with DirectoryLock(out, "the pipeline folder"):  # one pipeline per folder; its workers run under this one
        return _run_pipeline_locked(recipe, out, log, stop_after, workers, threads)


def _check_folder_reuse(out: Path, recipe: Recipe, nodes: list[Node]) -> None:
    """Every finished stage among ``nodes`` agrees with ``recipe`` (``_check_reuse``), checked before
    anything is written: a folder of another recipe is refused with nothing in it changed."""
    for node in nodes:
        marker = out / "stages" / f"{node.name}.json"
        if marker.is_file():
            with open(marker) as f:
                _check_reuse(marker, json.load(f), recipe, node.name)


def _run_pipeline_locked(recipe: Recipe, out: Path, log, stop_after: str | None, workers: int,
                         threads: int | None) -> dict:
    t0 = time.perf_counter()
    nodes = stage_graph(recipe, out, log)
    chosen = _select(nodes, None if stop_after == "report" else stop_after)
    _check_folder_reuse(out, recipe, chosen)  # the stages this call runs or reuses; the others it leaves alone
    _write_json(out / "stages" / "recipe.json", dataclasses.asdict(recipe))  # what a worker (--only) runs
    if workers == 1:
        results = {}
        for node in chosen:
            results[node.name] = _stage(out, node.name, lambda node=node: node.fn(results), log, recipe,
                                        {d: results[d] for d in node.deps})
    else:
        results = _run_parallel(recipe, out, chosen, log, workers, threads or torch.get_num_threads())
    wall = _add_wall(out, time.perf_counter() - t0)
    if stop_after is not None and stop_after != "report":
        return results
    from distill.experiment.report import write_report

    report = write_report(out, recipe, results, wall_seconds=wall)
    log(f"report: {out / 'report.md'}")
    return report


def _add_wall(out: Path, seconds: float) -> float:
    """The pipeline's wall time, summed over its invocations (``stages/wall.json``)."""
    path = out / "stages" / "wall.json"
    before = json.loads(path.read_text())["seconds"] if path.is_file() else 0.0
    _write_json(path, {"seconds": before + seconds})
    return before + seconds


def _run_parallel(recipe: Recipe, out: Path, nodes: list[Node], log, workers: int, threads: int) -> dict:
    """Each node in a child process once its dependencies are done, at most ``workers`` at a time."""
    child_threads = max(1, threads // workers)
    by_name = {n.name: n for n in nodes}
    results = {}
    for n in nodes:  # in graph order: a stage counts as done once what it ran on is done and unchanged
        if all(d in results for d in n.deps):
            r = _finished(out, n.name, recipe, {d: results[d] for d in n.deps})
            if r is not None:
                results[n.name] = r
    for name, r in results.items():
        log(f"[{name}] done before ({r['seconds']:.0f} s), reused")
    pending = [n for n in nodes if n.name not in results]
    running: dict[str, tuple[subprocess.Popen, Path]] = {}
    failed = []
    env = dict(os.environ)
    env.setdefault("OMP_WAIT_POLICY", "PASSIVE")
    root = str(Path(__file__).resolve().parents[1])  # the children import this checkout, wherever they start
    env["PYTHONPATH"] = os.pathsep.join(p for p in (root, env.get("PYTHONPATH")) if p)
    (out / "logs").mkdir(exist_ok=True)
    try:
        while pending or running:
            ready = [n for n in pending if all(d in results for d in n.deps)]
            # in graph order; a solo node waits for the running ones to end, and nothing starts beside it
            while ready and not failed and not any(by_name[r].solo for r in running):
                node = ready[0]
                if (running and node.solo) or len(running) >= workers:
                    break
                ready.pop(0)
                pending.remove(node)
                n_threads = threads if node.solo else child_threads
                log_path = out / "logs" / f"{node.name}.log"
                cmd = [sys.executable, "-m", "distill.experiment", "--out", str(out), "--only", node.name,
                       "--threads", str(n_threads)]
                with open(log_path, "a") as f:
                    running[node.name] = (subprocess.Popen(cmd, stdout=f, stderr=subprocess.STDOUT,
                                                           env=dict(env, OMP_NUM_THREADS=str(n_threads))), log_path)
                log(f"[{node.name}] started ({n_threads} thread(s), log {log_path})")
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
                results[name] = _finished(out, name, recipe, {d: results[d] for d in by_name[name].deps})
                log(f"[{name}] finished in {results[name]['seconds']:.0f} s")
    finally:
        for proc, _ in running.values():
            proc.terminate()
    if failed:
        name, rc, log_path = failed[0]
        tail = "\n".join(log_path.read_text().splitlines()[-15:])
        raise RuntimeError(f"stage {name!r} failed (exit {rc}); its log {log_path} ends:\n{tail}")
    return results


def _run_one(out: Path, name: str, log) -> dict:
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
        results[dep] = _finished(out, dep, recipe)
        if results[dep] is None:
            raise RuntimeError(f"--only {name!r}: stage {dep!r} has not finished")
    return _stage(out, name, lambda: nodes[name].fn(results), log, recipe, results)


def main(argv=None) -> dict:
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
    args = p.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    if args.only:
        return _run_one(Path(args.out), args.only, print)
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

