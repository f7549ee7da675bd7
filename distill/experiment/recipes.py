"""What one miniature experiment is: its ``Recipe`` (sizes, models, seeds, which stages exist), the
presets ``RECIPES``, the rows of its tables, and the names of its stages.

Contract: a stage is named ``<base>.<tag>`` (``gkd.s1``: the GKD student of student seed 1;
``teacher.t0``; ``gkd_lr.s0.lr0.003``) or just ``<base>`` (``data``); ``split_name`` is the one
reader of such a name. ``STAGE_FIELDS[base]`` lists the recipe fields a stage's result depends on
(a finished stage is reused only by a recipe that agrees on them), ``STAGE_RECORDS[base]`` what its
result must hold. The stages, what a seed covers and why a recipe sits beside ``RunConfig``:
docs/experiment.md.
"""
from __future__ import annotations

from dataclasses import dataclass

from distill.training.methods import method

__all__ = ["Recipe", "RECIPES", "ROW_NAMES", "STUDENT_ROWS", "STUDENT_RUNS", "STAGE_FIELDS", "STAGE_RECORDS", "STAGES",
           "split_name", "needs_teacher"]

ROW_NAMES = ("teacher", "gkd", "rl", "sft_student", "student_init", "constant_velocity", "prompt_physics", "floor")
STUDENT_ROWS = ("gkd", "rl", "sft_student", "student_init")  # the rows with one value per student seed
STUDENT_RUNS = {"gkd": "gkd", "rl": "rl", "sft_student": "sft"}  # a seed's student runs: row -> training method


def needs_teacher(row: str) -> bool:
    """Whether the student run of ``row`` (a key of ``STUDENT_RUNS``) learns from the teacher."""
    return method(STUDENT_RUNS[row]).needs_teacher


def split_name(name: str) -> tuple[str, int | None]:
    """A stage or row name's base and seed: ``gkd.s1`` -> (``gkd``, 1), ``teacher.t0`` -> (``teacher``, 0),
    ``gkd_lr.s0.lr0.003`` -> (``gkd_lr``, 0), ``data`` -> (``data``, None)."""
    base, _, tag = name.partition(".")
    return base, int(tag.split(".", 1)[0][1:]) if tag else None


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
    tokenizer_corpus: int = 0  # numeracy exercises (distill.experiment.numeracy) in the tokenizer's text, beside train
    chat_template: str = "qwen3_nothink"  # the paper's (distill.qwen3.chat); every stage renders with it
    # normalisation of the gkd and rl losses (train.loss_norm; the SFT stages keep "global")
    distill_loss_norm: str = "global"
    # the base models (distill.experiment.bases): base_steps of the numeracy corpus; 0: random initialisations
    base_steps: int = 0
    base_batch_size: int = 8
    base_seq_len: int = 512
    base_lr: float = 3e-3
    base_corpus_seed: int = 0
    base_dir: str | None = None  # committed bases, copied when their record agrees with the run
    teacher_model: str = "tiny-teacher"
    student_model: str = "tiny-student"
    batch_size: int = 8
    micro_batch_size: int = 8
    share_prefix: bool = True  # train.share_prefix: each micro-batch's system prompt computed once
    cache_teacher_prompts: bool = True  # train.cache_teacher_prompts: each prompt through the teacher once a run
    # teacher SFT in batches of similar length (less padding, faster steps); the short student runs keep
    # shuffled batches: with grouped batches every student of one mini run was worse
    teacher_group_by_length: bool = True
    # under --workers: the first teacher trains alone on every thread (Node.solo) instead of on one thread
    # beside the stages that do not wait for it (docs/experiment.md, "Workers")
    teacher_solo: bool = False
    teacher_epochs: int = 6
    teacher_lr: float = 3e-3
    student_init_steps: int = 400
    student_init_lr: float = 3e-3
    student_epochs: int | None = None  # None: the teacher's (the paper trains teacher and students alike)
    student_lr: float = 1e-3
    student_train_examples: int | None = None  # a student epoch passes over the first N (None: all)
    max_new_tokens: int = 192  # rollouts and evaluation (answers are ~100-170 tokens)
    eval_batch_size: int = 32
    val_limit: int | None = None
    seed: int = 42
    student_seeds: tuple[int, ...] = (0,)  # what a seed covers: docs/experiment.md
    teacher_seeds: tuple[int, ...] = (0,)  # the first one's teacher teaches every student
    closed_loop_episodes: int = 16  # 0: no closed-loop stages
    closed_loop_duration: float = 8.0
    closed_loop_replan_every: float = 1.0
    closed_loop_seed: int = 1
    capacity_control: bool = False  # sft_long, gkd_long: the student trained for as long as the teacher
    lr_sweep: tuple[float, ...] = ()  # each method also at these learning rates (first student seed)
    draft_ks: tuple[int, ...] = (2, 4, 6)  # each student as the teacher's draft, k chosen on val (): no drafts stage
    draft_val_limit: int = 32  # the val prompts that choose k
    draft_test_limit: int = 64  # the test prompts the drafts are measured on
    floor_draws: int = 200_000  # fresh frames of the learnable floor's estimate (planning_eval.floor); 0: none
    floor_k: int = 32  # nearest frames averaged per test frame

    def __post_init__(self):
        for name in ("student_seeds", "teacher_seeds"):
            seeds = getattr(self, name)
            if not seeds or len(set(seeds)) != len(seeds) or any(not isinstance(s, int) or s < 0 for s in seeds):
                raise ValueError(f"Recipe.{name} must be distinct integers >= 0, got {seeds!r}")
        if any(isinstance(k, bool) or not isinstance(k, int) or k < 1 for k in self.draft_ks):
            raise ValueError(f"Recipe.draft_ks: integers >= 1 (draft tokens per teacher pass), got {self.draft_ks!r}")
        if any(lr <= 0 or lr == self.student_lr for lr in self.lr_sweep):
            raise ValueError(f"Recipe.lr_sweep: learning rates > 0 other than student_lr, got {self.lr_sweep!r}")

    @property
    def student_budget(self) -> int:
        """The epochs of each student run (``student_epochs``, by default the teacher's)."""
        return self.teacher_epochs if self.student_epochs is None else self.student_epochs

    @property
    def primary_teacher_seed(self) -> int:
        return self.teacher_seeds[0]


RECIPES = {
    "mini": Recipe(name="mini", num_train=2000, num_val=128, num_test=256, max_objects=12, tokenizer_corpus=20_000,
                   base_steps=3000, base_dir="docs/mini/bases",
                   teacher_epochs=3, teacher_lr=1e-3, student_init_steps=400,
                   student_seeds=(0, 1, 2)),
    "smoke": Recipe(name="smoke", num_train=32, num_val=8, num_test=8, max_objects=4, tokenizer_vocab=512,
                    tokenizer_corpus=200, base_steps=3, base_batch_size=2, base_seq_len=64,
                    batch_size=4, micro_batch_size=2, teacher_epochs=2, student_init_steps=2, student_epochs=2,
                    student_train_examples=8, max_new_tokens=24, eval_batch_size=8, student_seeds=(0, 1),
                    closed_loop_episodes=2, closed_loop_duration=2.0, capacity_control=True, lr_sweep=(3e-3,),
                    draft_ks=(2, 3), draft_val_limit=4, draft_test_limit=8, floor_draws=2000, floor_k=8),
}

# The recipe fields each stage's result depends on, by the stage's base name; the seed is in its name.
_DATA = ("num_train", "num_val", "num_test", "data_seed", "max_objects")
_TOKENIZER = _DATA + ("tokenizer_vocab", "tokenizer_numbers", "tokenizer_corpus", "base_corpus_seed", "chat_template")
_BASE_BUDGET = ("base_steps", "base_batch_size", "base_seq_len", "base_lr")
_BASES = _TOKENIZER + ("teacher_model", "student_model") + _BASE_BUDGET
_TRAINING = ("batch_size", "micro_batch_size", "share_prefix", "seed", "max_new_tokens") + _BASE_BUDGET
_EVAL = ("max_new_tokens", "eval_batch_size", "val_limit")
_TEACHER = _TOKENIZER + _TRAINING + ("teacher_model", "teacher_group_by_length", "teacher_epochs", "teacher_lr")
_STUDENT_INIT = _TOKENIZER + _TRAINING + ("student_model", "student_init_steps", "student_init_lr")
_SFT_STUDENT = _STUDENT_INIT + ("student_epochs", "teacher_epochs", "student_lr", "student_train_examples")
_DISTILLED = _TEACHER + _EVAL + _SFT_STUDENT + ("distill_loss_norm", "cache_teacher_prompts", "primary_teacher_seed")
_CLOSED = ("closed_loop_episodes", "closed_loop_duration", "closed_loop_replan_every", "closed_loop_seed")
_SFT_LONG = _TEACHER + ("student_model",)
STAGE_FIELDS = {
    "data": _DATA, "tokenizer": _TOKENIZER, "bases": _BASES, "teacher": _TEACHER, "teacher_sweep": _TEACHER + _EVAL,
    "student_init": _STUDENT_INIT, "gkd": _DISTILLED, "gkd_sweep": _DISTILLED, "rl": _DISTILLED,
    "rl_sweep": _DISTILLED, "sft_student": _SFT_STUDENT, "sft_student_sweep": _SFT_STUDENT + _EVAL,
    "baselines": _DATA + ("floor_draws", "floor_k"), "test": _DISTILLED, "closed_loop": _DISTILLED + _CLOSED,
    "closed_loop_reference": _TEACHER + _EVAL + _CLOSED,
    "sft_long": _SFT_LONG, "sft_long_sweep": _SFT_LONG + _EVAL, "gkd_long": _DISTILLED, "gkd_long_sweep": _DISTILLED,
    "gkd_lr": _DISTILLED, "gkd_lr_sweep": _DISTILLED,
    "rl_lr": _DISTILLED, "rl_lr_sweep": _DISTILLED, "sft_student_lr": _SFT_STUDENT,
    "sft_student_lr_sweep": _SFT_STUDENT + _EVAL,
    "test_controls": _DISTILLED + _SFT_LONG,  # which controls it scores: its dependencies (their digests)
    "drafts": _DISTILLED + ("draft_ks", "draft_val_limit", "draft_test_limit"),
}
# What the report and the later stages read of each stage family's result (a marker without them is refused)
_TRAINED = ("run", "checkpoints", "method", "grad_clip")
STAGE_RECORDS = {"data": ("dir",), "tokenizer": ("dir",), "bases": ("dir", "models"), "test": ("rows", "predictions"),
                 "drafts": ("rows",),
                 "closed_loop": ("rows", "shown"), "closed_loop_reference": ("rows", "shown"),
                 **{base: _TRAINED for base in ("teacher", "student_init", "gkd", "rl", "sft_student", "sft_long",
                                                "gkd_long", "gkd_lr", "rl_lr", "sft_student_lr")}}
STAGES = ("data", "tokenizer", "bases", "teacher", "teacher_sweep", "student_init", "gkd", "gkd_sweep", "rl",
          "rl_sweep",
          "sft_student", "sft_student_sweep", "baselines", "test", "closed_loop", "closed_loop_reference",
          "sft_long", "sft_long_sweep", "gkd_long", "gkd_long_sweep", "gkd_lr", "gkd_lr_sweep", "rl_lr", "rl_lr_sweep",
          "sft_student_lr", "sft_student_lr_sweep", "test_controls", "drafts", "report")  # base names, in order
