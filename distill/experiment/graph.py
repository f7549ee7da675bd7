"""The stage graph of a recipe: one builder per stage family, ``stage_graph`` assembles them.

Contract: ``stage_graph(recipe, out, log)`` returns the recipe's ``Node`` s in an order that
respects their dependencies; a node's function gets the finished results by name and returns its
own result (``distill.experiment.steps``). The stages and their order: docs/experiment.md.
"""
from __future__ import annotations

from dataclasses import dataclass
from functools import partial
from pathlib import Path

from distill.experiment import bases, drafts, steps
from distill.experiment.recipes import STUDENT_RUNS, Recipe, needs_teacher, split_name
from distill.experiment.runner import Node

__all__ = ["stage_graph", "Context"]


@dataclass(frozen=True)
class Context:
    """What every stage of one graph shares: the recipe, the pipeline folder, the log."""

    recipe: Recipe
    out: Path
    log: object = print

    @property
    def teacher_sweep(self) -> str:
        """The sweep whose best checkpoint teaches every student."""
        return f"teacher_sweep.t{self.recipe.primary_teacher_seed}"

    def best(self, r: dict, sweep: str) -> str:
        return str(self.out / r[sweep]["best"])

    def warm_start(self, r: dict, s: int) -> str:
        """The last checkpoint of seed ``s``'s warm-up: where every student run of that seed starts."""
        return str(self.out / r[f"student_init.s{s}"]["checkpoints"][-1])


def _sweep_node(c: Context, train_stage: str, sweep_stage: str) -> Node:
    return Node(sweep_stage, (train_stage,), lambda r: steps.sweep(c.recipe, c.out, train_stage,
                                                                   r[train_stage]["run"], c.log))


# ---- data, tokenizer and the models' starting points ------------------------------------------------
def _data_stages(c: Context) -> list[Node]:
    nodes = [Node("data", (), lambda r: steps.make_data(c.recipe, c.out)),
             Node("tokenizer", ("data",), lambda r: bases.make_tokenizer(c.recipe, c.out, c.log))]
    if c.recipe.base_steps:
        nodes.append(Node("bases", ("tokenizer",), lambda r: bases.make_bases(c.recipe, c.out, c.log)))
    return nodes


def _init_deps(c: Context) -> tuple[str, ...]:
    return ("bases",) if c.recipe.base_steps else ("tokenizer",)


def _init(c: Context, role: str, seed: int) -> str:
    """Where a ``role`` (teacher / student) run of ``seed`` starts: the recipe's base model (every seed
    alike), or with ``base_steps`` 0 the seed's random initialisation."""
    rc = c.recipe
    if rc.base_steps:
        return str(c.out / "bases" / role)
    preset, weights_seed = (rc.teacher_model, 1 + 1000 * seed) if role == "teacher" else (rc.student_model,
                                                                                          2 + 1000 * seed)
    return steps.random_init(c.out, role, preset, weights_seed, f"{role[0]}{seed}")


# ---- teachers ----------------------------------------------------------------------------------
def _teacher(c: Context, t: int, r: dict) -> dict:
    rc = c.recipe
    return steps.train_run(rc, c.out, "sft", f"teacher/t{t}", _init(c, "teacher", t), None, rc.teacher_epochs,
                           rc.teacher_lr, seed=t,
                           group_by_length=rc.teacher_group_by_length)


def _teacher_stages(c: Context) -> list[Node]:
    nodes = []
    for t in c.recipe.teacher_seeds:
        # every distilled student waits for the first teacher: with teacher_solo it trains alone, on all threads
        nodes.append(Node(f"teacher.t{t}", _init_deps(c), partial(_teacher, c, t),
                          solo=c.recipe.teacher_solo and t == c.recipe.primary_teacher_seed))
        nodes.append(_sweep_node(c, f"teacher.t{t}", f"teacher_sweep.t{t}"))
    return nodes


# ---- students ----------------------------------------------------------------------------------
def _student_init(c: Context, s: int, r: dict) -> dict:
    rc = c.recipe
    return steps.train_run(rc, c.out, "sft", f"student_init/s{s}", _init(c, "student", s), None, 1,
                           rc.student_init_lr, seed=s,
                           max_steps=rc.student_init_steps)


def _student(c: Context, row: str, s: int, lr: float, run: str, r: dict) -> dict:
    """The student run of ``row`` for seed ``s`` at learning rate ``lr``, from the seed's warm-up."""
    rc = c.recipe
    teacher = c.best(r, c.teacher_sweep) if needs_teacher(row) else None
    return steps.train_run(rc, c.out, STUDENT_RUNS[row], run, c.warm_start(r, s), teacher, rc.student_budget, lr,
                           seed=s, max_examples=rc.student_train_examples)


def _student_deps(c: Context, row: str, s: int) -> tuple[str, ...]:
    return (f"student_init.s{s}",) + ((c.teacher_sweep,) if needs_teacher(row) else ())


def _student_stages(c: Context) -> list[Node]:
    nodes = []
    for s in c.recipe.student_seeds:
        nodes.append(Node(f"student_init.s{s}", _init_deps(c), partial(_student_init, c, s)))
        for row in STUDENT_RUNS:
            train = partial(_student, c, row, s, c.recipe.student_lr, f"{row}/s{s}")
            nodes.append(Node(f"{row}.s{s}", _student_deps(c, row, s), train))
            nodes.append(_sweep_node(c, f"{row}.s{s}", f"{row}_sweep.s{s}"))
    return nodes


# ---- the test split ----------------------------------------------------------------------------
def _student_checkpoints(c: Context, s: int, r: dict) -> dict[str, str]:
    """Row -> checkpoint of seed ``s``: each run's best on val, and the warm-up it started from."""
    names = {f"{row}.s{s}": c.best(r, f"{row}_sweep.s{s}") for row in STUDENT_RUNS}
    names[f"student_init.s{s}"] = c.warm_start(r, s)
    return names


def _scored_deps(s: int) -> tuple[str, ...]:
    return (f"student_init.s{s}",) + tuple(f"{row}_sweep.s{s}" for row in STUDENT_RUNS)


def _test_stages(c: Context) -> list[Node]:
    rc = c.recipe
    nodes = [Node("baselines", ("data",), lambda r: steps.baseline_rows(c.recipe, c.out))]
    for t in rc.teacher_seeds:
        nodes.append(Node(f"test.t{t}", (f"teacher_sweep.t{t}",), lambda r, t=t: steps.test_rows(
            rc, c.out, {f"teacher.t{t}": c.best(r, f"teacher_sweep.t{t}")})))
    for s in rc.student_seeds:
        nodes.append(Node(f"test.s{s}", _scored_deps(s),
                          lambda r, s=s: steps.test_rows(rc, c.out, _student_checkpoints(c, s, r))))
    return nodes


# ---- the closed loop ---------------------------------------------------------------------------
def _closed_loop_stages(c: Context) -> list[Node]:
    rc = c.recipe
    if not rc.closed_loop_episodes:
        return []
    nodes = [Node("closed_loop_reference", (c.teacher_sweep,), lambda r: steps.drive_rows(rc, c.out, {
        f"teacher.t{rc.primary_teacher_seed}": c.best(r, c.teacher_sweep),
        "constant_velocity": "constant_velocity", "expert": "expert"}, c.log))]
    for s in rc.student_seeds:
        nodes.append(Node(f"closed_loop.s{s}", _scored_deps(s),
                          lambda r, s=s: steps.drive_rows(rc, c.out, _student_checkpoints(c, s, r), c.log)))
    return nodes


# ---- each student as the teacher's draft ---------------------------------------------------------
def _draft_stages(c: Context) -> list[Node]:
    rc = c.recipe
    if not rc.draft_ks:
        return []
    return [Node(f"drafts.s{s}", (c.teacher_sweep,) + _scored_deps(s), lambda r, s=s: drafts.draft_rows(
        rc, c.out, c.best(r, c.teacher_sweep), _student_checkpoints(c, s, r))) for s in rc.student_seeds]


# ---- controls (first student seed) -------------------------------------------------------------
def _sft_long(c: Context, s: int, r: dict) -> dict:
    """SFT for the teacher's budget: its examples, epochs and learning rate, from the student's start."""
    rc = c.recipe
    return steps.train_run(rc, c.out, "sft", f"sft_long/s{s}", _init(c, "student", s), None, rc.teacher_epochs,
                           rc.teacher_lr,
                           seed=s, group_by_length=rc.teacher_group_by_length)


def _gkd_long(c: Context, s: int, r: dict) -> dict:
    """GKD for the teacher's budget: its epochs over every training example, from the warm-up."""
    rc = c.recipe
    return steps.train_run(rc, c.out, "gkd", f"gkd_long/s{s}", c.warm_start(r, s), c.best(r, c.teacher_sweep),
                           rc.teacher_epochs, rc.student_lr, seed=s)


def _capacity_stages(c: Context, s: int) -> list[Node]:
    return [Node(f"sft_long.s{s}", _init_deps(c), partial(_sft_long, c, s)),
            _sweep_node(c, f"sft_long.s{s}", f"sft_long_sweep.s{s}"),
            Node(f"gkd_long.s{s}", (f"student_init.s{s}", c.teacher_sweep), partial(_gkd_long, c, s)),
            _sweep_node(c, f"gkd_long.s{s}", f"gkd_long_sweep.s{s}")]


def _lr_stages(c: Context, s: int) -> list[Node]:
    nodes = []
    for lr in c.recipe.lr_sweep:
        for row in STUDENT_RUNS:
            tag = f"{row}_lr.s{s}.lr{lr:g}"
            nodes.append(Node(tag, _student_deps(c, row, s), partial(_student, c, row, s, lr, f"{row}/s{s}_lr{lr:g}")))
            nodes.append(_sweep_node(c, tag, f"{row}_lr_sweep.s{s}.lr{lr:g}"))
    return nodes


def _lr_candidates(c: Context, s: int, row: str, r: dict) -> list[tuple[float, dict]]:
    """(learning rate, its val sweep's result) for each rate ``row`` ran at, the shared rate first
    (it wins a tie)."""
    cands = [(c.recipe.student_lr, r[f"{row}_sweep.s{s}"])]
    return cands + [(lr, r[f"{row}_lr_sweep.s{s}.lr{lr:g}"]) for lr in c.recipe.lr_sweep]


def _test_controls(c: Context, s: int, r: dict) -> dict:
    """The control runs' best checkpoints on test, and each method's best learning rate on val."""
    rc = c.recipe
    names = {}
    if rc.capacity_control:
        names = {f"{run}.s{s}": c.best(r, f"{run}_sweep.s{s}") for run in ("sft_long", "gkd_long")}
    best = {row: steps.best_learning_rate(_lr_candidates(c, s, row, r)) for row in STUDENT_RUNS} if rc.lr_sweep else {}
    names.update({f"{row}_best_lr.s{s}": str(c.out / res["best"]) for row, (_, res) in best.items()})
    res = {"rows": steps.test_rows(rc, c.out, names)["rows"]}
    if rc.lr_sweep:
        res["best_lr"] = {row: lr for row, (lr, _) in best.items()}
        res["val_per_lr"] = {row: [{"lr": lr, "shared": lr == rc.student_lr, "stp3_l2_avg": v["best_stp3_l2_avg"],
                                    "format_error_rate": v["best_format_error_rate"]}
                                   for lr, v in sorted(_lr_candidates(c, s, row, r), key=lambda x: x[0])]
                             for row in STUDENT_RUNS}
    return res


def _control_stages(c: Context) -> list[Node]:
    rc = c.recipe
    s = rc.student_seeds[0]
    nodes = (_capacity_stages(c, s) if rc.capacity_control else []) + _lr_stages(c, s)
    deps = [n.name for n in nodes if split_name(n.name)[0].endswith("_sweep")]
    if rc.lr_sweep:
        deps += [f"{row}_sweep.s{s}" for row in STUDENT_RUNS]
    if deps:
        nodes.append(Node("test_controls", tuple(dict.fromkeys(deps)), partial(_test_controls, c, s)))
    return nodes


def stage_graph(recipe: Recipe, out: Path, log=print) -> list[Node]:
    """The recipe's stages in an order that respects their dependencies."""
    c = Context(recipe, Path(out), log)
    return (_data_stages(c) + _teacher_stages(c) + _student_stages(c) + _test_stages(c) + _closed_loop_stages(c)
            + _control_stages(c) + _draft_stages(c))
