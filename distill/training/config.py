"""Typed run configuration: one frozen dataclass per component, composed into ``RunConfig``.

Contract (docs/interfaces.md):
  * Presets (``distill.training.presets``) are plain functions returning a ``RunConfig``; variants are made
    with ``dataclasses.replace``.
  * ``apply_overrides(cfg, ["--train.lr=5e-5", ...])`` parses each value against the field's type
    (bool, int, float, str, Literal[...] choices, tuple[...], Optional[...]); an unknown section/field
    or a value of the wrong type raises ``ValueError`` naming the field. Every field has a one-line
    docstring under it; ``describe()`` lists them (``train.py --help-config``).
  * ``to_dict`` / ``from_dict`` round-trip a config through JSON (``run_config.json`` in every
    checkpoint); ``format_config`` is what ``train.py`` prints at start.

Batch semantics: ``train.batch_size`` is the GLOBAL batch (sequences per optimizer step, all ranks
and micro-batches). ``train.micro_batch_size`` is the largest per-rank micro-batch; the per-rank
micro-batch and the accumulation follow from the world size (``TrainConfig.layout``). The TRL coin
of ``gkd.mixing="coin"`` is flipped per group of ``micro_batch_size`` consecutive rows of the global
batch (TRL's micro-batch on one device), so the coins do not depend on the number of ranks.
"""
from __future__ import annotations

import ast
import dataclasses
import inspect
import json
import math
import textwrap
import types
import typing
from dataclasses import dataclass, field
from typing import Any, Literal, Optional

from distill.training import methods
from distill.training.preemption import signal_number

__all__ = [
    "ModelConfig", "DataConfig", "TrainConfig", "GKDConfig", "RLConfig", "SamplingConfig",
    "CheckpointConfig", "LogConfig", "DistConfig", "RunConfig",
    "apply_overrides", "to_dict", "from_dict", "format_config", "config_diff", "field_docs", "describe",
]

def _check_choice(section: str, name: str, value: Any, choices: tuple) -> None:
    if value not in choices:
        raise ValueError(f"{section}.{name} must be one of {choices}, got {value!r}")


def _check_positive(section: str, name: str, value: Any, allow_zero: bool = False) -> None:
    if value is None:
        return
    if isinstance(value, float) and not math.isfinite(value):
        raise ValueError(f"{section}.{name} must be a finite number, got {value!r}")
    if (value < 0) if allow_zero else (value <= 0):
        raise ValueError(f"{section}.{name} must be {'>= 0' if allow_zero else '> 0'}, got {value!r}")


def _check_literals(section: str, obj) -> None:
    """Every ``Literal[...]`` field of ``obj`` holds one of its choices (validated from the type)."""
    hints = typing.get_type_hints(type(obj))
    for f in dataclasses.fields(obj):
        tp = hints[f.name]
        if typing.get_origin(tp) is Literal:
            _check_choice(section, f.name, getattr(obj, f.name), typing.get_args(tp))


@dataclass(frozen=True)
class ModelConfig:
    """Which models to train / distil from. ``student`` and ``teacher`` are an HF model directory
    or a model preset name (``distill.training.presets.MODEL_PRESETS``); the teacher must be a directory."""

    student: str = "tiny-student"
    """The model trained: a model preset name (a fresh model) or an HF model directory."""
    teacher: Optional[str] = None
    """A method with a teacher: the teacher's HF model directory (its tokenizer and chat template are the run's)."""
    precision: Literal["auto", "bf16", "fp32"] = "auto"
    """auto: bf16 mixed precision with fp32 master weights on CUDA, fp32 on the CPU."""
    device: Literal["auto", "cpu", "cuda"] = "auto"
    """auto: CUDA when available."""
    gradient_checkpointing: bool = False
    """Recompute each decoder block's activations in the backward (less memory, more compute)."""
    teacher_fsdp: bool = False
    """Shard the teacher with FSDP2 too (default: a full bf16 copy on every rank)."""
    init_seed: int = 0
    """Seed of a preset model's random initialisation."""
    adopt_teacher_template: bool = False
    """With a teacher: a student directory whose chat template differs from the teacher's renders with the
    teacher's (logged) instead of failing; the paper copies the teacher's template to the student."""

    def __post_init__(self) -> None:
        _check_literals("model", self)


@dataclass(frozen=True)
class DataConfig:
    """GPT-Driver-style JSONL messages (``path/train_file``; docs/data_format.md)."""

    path: str = ""
    """The data folder (``python -m planning_eval.synthetic`` or ``planning_eval.prepare`` layout)."""
    train_file: str = "train.json"
    """The training split's JSONL file inside ``path``."""
    max_prompt_tokens: int = 2048
    """A longer prompt is an error naming the example (nothing is truncated)."""
    max_answer_tokens: int = 512
    """A longer answer (with its closing tokens) is an error naming the example."""
    max_examples: Optional[int] = None
    """Keep the first N training examples (None: all)."""
    shuffle: bool = True
    """Visit each epoch's examples in a seeded permutation (else in file order)."""
    group_by_length: bool = False
    """Batches of similar prompt + answer length (distill/training/batcher.py rule 7; HF's option of that name)."""
    tokenizer_vocab_size: int = 1024
    """Vocabulary of the BPE trained for a preset model (real checkpoints bring their tokenizer)."""
    tokenizer_numbers: Literal["digits", "decimal"] = "digits"
    """How that BPE cuts numbers: digits (Qwen's, one per digit) or decimal (``12`` ``.48``; qwen3.tokenizer)."""
    chat_template: Literal["qwen3_nothink", "qwen3"] = "qwen3_nothink"
    """qwen3_nothink: the paper's plain ChatML; qwen3: Qwen3's stock template, thinking off (distill/qwen3/chat.py)."""

    def __post_init__(self) -> None:
        _check_literals("data", self)
        for name in ("max_prompt_tokens", "max_answer_tokens", "max_examples", "tokenizer_vocab_size"):
            _check_positive("data", name, getattr(self, name))


@dataclass(frozen=True)
class TrainConfig:
    """Optimisation. HF/TRL defaults: AdamW (0.9, 0.999, 1e-8, wd 0), linear decay, clip 1.0."""

    lr: float = 5e-5
    """Peak learning rate of AdamW."""
    betas: tuple[float, float] = (0.9, 0.999)
    """AdamW's betas, each in [0, 1)."""
    eps: float = 1e-8
    """AdamW's epsilon (> 0)."""
    weight_decay: float = 0.0
    """AdamW's decoupled weight decay (>= 0)."""
    warmup_steps: int = 0
    """Linear warm-up steps before the linear decay to 0."""
    epochs: int = 1
    """Passes over the training examples (a checkpoint after each with checkpoint.each_epoch)."""
    max_steps: Optional[int] = None
    """Stop (and end the schedule) after this many optimizer steps."""
    batch_size: int = 8
    """Global sequences per optimizer step, over all ranks and micro-batches."""
    micro_batch_size: int = 2
    """The largest per-rank micro-batch; the accumulation follows from the world size."""
    grad_clip: Optional[float] = 1.0
    """Clip the global gradient norm to this (None: no clipping)."""
    loss_norm: Literal["global", "sequence", "legacy"] = "global"
    """global: token mean over the step; sequence: mean of each sequence's token mean (the paper's
    equations); legacy: TRL's per-micro-batch token mean (docs/method.md, "Normalisation")."""
    completion_only_loss: bool = True
    """Methods with ``prompt_loss`` only (sft; TRL's name): False also trains on the prompt's tokens (a
    language-model warm-up)."""
    chunk_size: int = 1024
    """Rows per chunk of the fused losses."""
    overlap_teacher_prompts: bool = False
    """With a teacher, on the CPU: the teacher's forward over the step's prompts runs in a second thread during the
    rollout, and afterwards only the completions go through it (distill/training/teacher_prompts.py). The teacher's
    floats change by reduction order (~1e-6), hence off by default; needs an unsharded teacher."""
    cache_teacher_prompts: bool = False
    """With a teacher: every training example's prompt goes through the teacher once, when the run starts, its K/V
    kept for the run, and every step runs only the completions against them (distill/training/teacher_prompts.py,
    ``PromptCache``). Memory: K/V of every training prompt's tokens (the log states the size); floats change by
    reduction order, hence off by default; needs an unsharded teacher."""
    share_prefix: bool = False
    """The teacher's and the student's training forwards compute the tokens that every row of a micro-batch
    begins with (the system prompt) once, and each row's valid rest, packed with the others' and no pad token,
    against their keys (``CausalLM.hidden_states``): P + the rests' tokens instead of B * T. The floats change
    by reduction order (~1e-6); off by default as the per-row masked attention it needs is unmeasured on GPUs
    (the miniature turns it on: docs/mini/README.md)."""
    preempt_signals: tuple[str, ...] = ("SIGTERM", "SIGUSR1")
    """Signals that end the run after the step in flight, with a resumable checkpoint and exit status 75
    (distill/training/preemption.py; what schedulers send before a kill); empty: their default actions."""
    tensorboard: bool = False
    """Rank 0 also writes the numbers of metrics.jsonl as TensorBoard scalars to RUN/tb/ (the optional
    tensorboard extra; without it the run logs so once and goes on; distill/training/curves.py)."""

    def __post_init__(self) -> None:
        _check_literals("train", self)
        _check_positive("train", "lr", self.lr)
        _check_positive("train", "eps", self.eps)
        _check_positive("train", "weight_decay", self.weight_decay, allow_zero=True)
        _check_positive("train", "warmup_steps", self.warmup_steps, allow_zero=True)
        for name in ("epochs", "max_steps", "batch_size", "micro_batch_size", "chunk_size", "grad_clip"):
            _check_positive("train", name, getattr(self, name))
        if len(self.betas) != 2 or not all(math.isfinite(b) and 0.0 <= b < 1.0 for b in self.betas):
            raise ValueError(f"train.betas must be two numbers in [0, 1), got {self.betas!r}")
        for name in self.preempt_signals:
            try:
                signal_number(name)
            except ValueError as e:
                raise ValueError(f"train.preempt_signals: {e}") from None

    def layout(self, world_size: int) -> tuple[int, int]:
        """(per-rank micro-batch, accumulation steps) for ``world_size`` ranks."""
        if self.batch_size % world_size:
            raise ValueError(f"train.batch_size={self.batch_size} is not divisible by the world size {world_size}")
        per_rank = self.batch_size // world_size
        micro = min(self.micro_batch_size, per_rank)
        if per_rank % micro:
            raise ValueError(f"train.micro_batch_size={self.micro_batch_size} does not divide the per-rank "
                             f"batch {per_rank} (train.batch_size={self.batch_size}, world size {world_size})")
        return micro, per_rank // micro


@dataclass(frozen=True)
class GKDConfig:
    """Generalized JSD (docs/method.md, "Generalized JSD (the GKD loss)" and "On-policy and ground-truth
    rows (lambda)"). beta 0 = forward KL(T||S), 1 = reverse KL(S||T)."""

    beta: float = 0.5
    """Interpolation of the JSD in [0, 1]; the endpoints are TRL's KL special cases."""
    lmbda: float = 0.5
    """Share of on-policy (student-sampled) rows, in [0, 1]."""
    mixing: Literal["coin", "fraction"] = "coin"
    """coin: TRL's flip per micro-batch group; fraction: a fixed share of every batch's rows."""
    seq_kd: bool = False
    """Off-policy rows take teacher-sampled answers instead of the dataset's."""
    temperature: float = 1.0
    """Loss temperature tau dividing both logits (TRL's training path uses 1)."""

    def __post_init__(self) -> None:
        _check_literals("gkd", self)
        if not 0.0 <= self.beta <= 1.0:
            raise ValueError(f"gkd.beta must be in [0, 1], got {self.beta}")
        if not 0.0 <= self.lmbda <= 1.0:
            raise ValueError(f"gkd.lmbda must be in [0, 1], got {self.lmbda}")
        _check_positive("gkd", "temperature", self.temperature)


@dataclass(frozen=True)
class RLConfig:
    """Sampled-token advantage (docs/method.md, "Sampled-token advantage (the RL baseline)"); always on-policy."""

    logprob_temperature: Optional[float] = None
    """Temperature of both log-probs of the advantage (None: the sampling temperature, as the OPSD code)."""

    def __post_init__(self) -> None:
        _check_positive("rl", "logprob_temperature", self.logprob_temperature)


@dataclass(frozen=True)
class SamplingConfig:
    """Student (and seq_kd teacher) sampling; TRL's GKD defaults made explicit."""

    temperature: float = 0.9
    """Sampling temperature of the rollouts (> 0)."""
    top_k: int = 0
    """Keep the k most likely tokens (0: off)."""
    top_p: float = 1.0
    """Nucleus sampling mass in (0, 1] (1: off)."""
    max_new_tokens: int = 512
    """Tokens a rollout may add; a row that reaches it is supervised whole."""
    per_example_seed: bool = True
    """Seed each row's rollout from (seed, step, example): tokens independent of batching and ranks."""
    cuda_graph: Optional[bool] = None
    """Replay the rollouts' decode step as CUDA graphs (rollout.GraphPool); None: on when the device is CUDA."""
    share_prefix: bool = True
    """Prefill the prompts' common prefix (the system message) once per rollout and share its K/V across rows."""
    rollout_threads: Optional[int] = None
    """Intra-op CPU threads of each rollout call (rollout.generate's num_threads; None: the process's).
    The tiny preset sets 1: at its size a decode op is a few microseconds of work, less than waking a
    second OpenMP thread costs under OMP_WAIT_POLICY=PASSIVE (BENCHMARKS.md, "Threads"). Ignored off the CPU."""

    def __post_init__(self) -> None:
        _check_positive("sampling", "temperature", self.temperature)
        _check_positive("sampling", "top_k", self.top_k, allow_zero=True)
        _check_positive("sampling", "max_new_tokens", self.max_new_tokens)
        _check_positive("sampling", "rollout_threads", self.rollout_threads)
        if not 0.0 < self.top_p <= 1.0:
            raise ValueError(f"sampling.top_p must be in (0, 1], got {self.top_p}")


@dataclass(frozen=True)
class CheckpointConfig:
    """What the run writes into ``out`` (distill/training/checkpoint.py)."""

    every_steps: int = 0
    """Also write RUN/step_<n>/ every N steps (0: off)."""
    each_epoch: bool = True
    """Write RUN/epoch_<k>/ after each epoch."""
    save_state: bool = True
    """Save the resume state (sharded fp32 weights, optimizer, scheduler, per-rank RNG, step) for --resume."""
    dtype: Literal["source", "float32", "bfloat16"] = "source"
    """dtype of each checkpoint's HF model.safetensors: "source" = the dtype the student's source
    declares (its config.json torch_dtype: bfloat16 for the Qwen3 releases; float32 for the model
    presets), or float32 / bfloat16. The resume state always keeps the fp32 master weights."""

    def __post_init__(self) -> None:
        _check_positive("checkpoint", "every_steps", self.every_steps, allow_zero=True)
        _check_literals("checkpoint", self)


@dataclass(frozen=True)
class DistConfig:
    """The process group under torchrun (distill/training/distributed.py)."""

    timeout_minutes: float = 60.0
    """Timeout of the process group's collectives (init_process_group), the waits around a checkpoint
    write included: rank 0 writes the consolidated safetensors while the other ranks wait."""
    replicate: int = 1
    """Hybrid sharding (HSDP): the student (and a sharded teacher) is FSDP-sharded inside groups of
    world / replicate ranks and replicated across the groups; 1 = one flat FSDP over every rank.
    Must divide the world size; the number of nodes keeps the all-gathers inside a node (docs/launch.md)."""

    def __post_init__(self) -> None:
        _check_positive("dist", "timeout_minutes", self.timeout_minutes)
        _check_positive("dist", "replicate", self.replicate)


@dataclass(frozen=True)
class LogConfig:
    """The per-step log line, ``RUN/metrics.jsonl`` and the progress bar."""

    every_steps: int = 1
    """Print the log line every N steps (metrics.jsonl gets every step)."""
    tqdm: bool = True
    """Show a progress bar on rank 0."""
    token_metrics: bool = True
    """Log the sampler/trainer log-prob gap of on-policy tokens (one extra no-grad pass)."""

    def __post_init__(self) -> None:
        _check_positive("log", "every_steps", self.every_steps)


@dataclass(frozen=True)
class RunConfig:
    """One training run: the method, its seed and output folder, and one section per component."""

    method: str = "sft"
    """A name of the method table (distill/training/methods.py; ``train.py --help`` lists them)."""
    seed: int = 42
    """Seeds the data order, the coins and every rollout (with the step and the example)."""
    out: str = ""
    """The run directory (checkpoints, metrics.jsonl, run_config.json)."""
    model: ModelConfig = field(default_factory=ModelConfig)
    data: DataConfig = field(default_factory=DataConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    gkd: GKDConfig = field(default_factory=GKDConfig)
    rl: RLConfig = field(default_factory=RLConfig)
    sampling: SamplingConfig = field(default_factory=SamplingConfig)
    checkpoint: CheckpointConfig = field(default_factory=CheckpointConfig)
    log: LogConfig = field(default_factory=LogConfig)
    dist: DistConfig = field(default_factory=DistConfig)

    def __post_init__(self) -> None:
        _check_choice("run", "method", self.method, tuple(methods.METHODS))

    def validate_for_training(self) -> None:
        """Cross-field checks that only matter once a run starts."""
        m = methods.method(self.method)
        if not self.data.path:
            raise ValueError("data.path is empty: pass --data DIR")
        if not self.out:
            raise ValueError("out is empty: pass --out RUN")
        if m.needs_teacher and not self.model.teacher:
            raise ValueError(f"method {self.method!r} needs a teacher: pass --teacher CKPT")
        if not self.train.completion_only_loss and not m.prompt_loss:
            which = " / ".join(methods.names(lambda x: x.prompt_loss))
            raise ValueError(f"train.completion_only_loss=false is an {which} option; method {self.method!r} "
                             "trains on its completions only")
        if self.train.cache_teacher_prompts and self.train.overlap_teacher_prompts:
            raise ValueError("train.cache_teacher_prompts and train.overlap_teacher_prompts are both true: choose one "
                             "(with the cache the teacher scores each prompt once, so there is nothing to overlap)")


def field_docs(cls) -> dict[str, str]:
    """The one-line docstrings written under the fields of a config dataclass (read from its source)."""
    body = ast.parse(textwrap.dedent(inspect.getsource(cls))).body[0].body
    docs = {}
    for prev, node in zip(body, body[1:]):
        if (isinstance(prev, ast.AnnAssign) and isinstance(prev.target, ast.Name) and isinstance(node, ast.Expr)
                and isinstance(node.value, ast.Constant) and isinstance(node.value.value, str)):
            docs[prev.target.id] = " ".join(node.value.value.split())
    return docs


def describe() -> str:
    """Every config field with its type, default and docstring (``train.py --help-config``)."""
    lines = []
    root = RunConfig()
    for f in dataclasses.fields(RunConfig):
        value = getattr(root, f.name)
        if dataclasses.is_dataclass(value):
            lines.append(f"[{f.name}] {' '.join((type(value).__doc__ or '').split())}")
            hints, docs = typing.get_type_hints(type(value)), field_docs(type(value))
            for g in dataclasses.fields(value):
                tp = hints[g.name]
                tp = tp.__name__ if isinstance(tp, type) else str(tp).replace("typing.", "")
                lines.append(f"  --{f.name}.{g.name}={getattr(value, g.name)!r}  ({tp}) {docs.get(g.name, '')}")
        else:
            lines.append(f"--{f.name}={value!r}  {field_docs(RunConfig).get(f.name, '')}")
    return "\n".join(lines)


# ---- (de)serialisation and overrides ---------------------------------------------------------
def to_dict(cfg: Any) -> dict:
    """Nested plain dict (tuples become lists in JSON)."""
    return dataclasses.asdict(cfg)


def _convert(value: Any, tp: Any, where: str) -> Any:
    """Convert a JSON value or a CLI string to type ``tp`` (strict)."""
    origin = typing.get_origin(tp)
    if origin is Literal:
        choices = typing.get_args(tp)
        if value not in choices:
            raise ValueError(f"{where} must be one of {choices}, got {value!r}")
        return value
    if origin in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        if value is None or (isinstance(value, str) and value.lower() in ("none", "null")):
            return None
        return _convert(value, args[0], where)
    if origin is tuple:
        args = typing.get_args(tp)
        if isinstance(value, str):
            value = [v for v in value.strip("()[] ").split(",") if v.strip()]
        if not isinstance(value, (list, tuple)):
            raise ValueError(f"{where}: expected a tuple, got {value!r}")
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_convert(v, args[0], where) for v in value)
        if len(value) != len(args):
            raise ValueError(f"{where}: expected {len(args)} values, got {value!r}")
        return tuple(_convert(v, a, where) for v, a in zip(value, args))
    if tp is bool:
        if isinstance(value, bool):
            return value
        if isinstance(value, str) and value.lower() in ("true", "1", "yes", "on"):
            return True
        if isinstance(value, str) and value.lower() in ("false", "0", "no", "off"):
            return False
        raise ValueError(f"{where}: expected a bool (true/false), got {value!r}")
    if tp is int:
        if isinstance(value, bool):
            raise ValueError(f"{where}: expected an int, got {value!r}")
        if isinstance(value, int):
            return value
        try:
            return int(str(value))
        except ValueError:
            raise ValueError(f"{where}: expected an int, got {value!r}") from None
    if tp is float:
        if isinstance(value, bool):
            raise ValueError(f"{where}: expected a float, got {value!r}")
        try:
            return float(value)
        except (TypeError, ValueError):
            raise ValueError(f"{where}: expected a float, got {value!r}") from None
    if tp is str:
        if not isinstance(value, str):
            raise ValueError(f"{where}: expected a string, got {value!r}")
        return value
    raise ValueError(f"{where}: unsupported field type {tp!r}")


def _hints(cls) -> dict:
    return typing.get_type_hints(cls)


def from_dict(d: dict, cls=RunConfig) -> Any:
    """Inverse of ``to_dict``; unknown keys raise ValueError naming them."""
    if not isinstance(d, dict):
        raise ValueError(f"{cls.__name__}: expected a dict, got {type(d).__name__}")
    hints = _hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(d) - names)
    if unknown:
        raise ValueError(f"{cls.__name__}: unknown fields {unknown}")
    kwargs = {}
    for k, v in d.items():
        tp = hints[k]
        if dataclasses.is_dataclass(tp):
            kwargs[k] = from_dict(v, tp)
        else:
            kwargs[k] = _convert(v, tp, f"{cls.__name__}.{k}")
    return cls(**kwargs)


def apply_overrides(cfg: RunConfig, overrides: list[str]) -> RunConfig:
    """Apply ``--section.field=value`` (or ``--field=value`` for top-level fields) overrides."""
    for item in overrides:
        if not item.startswith("--") or "=" not in item:
            raise ValueError(f"override {item!r} must look like --section.field=value")
        key, value = item[2:].split("=", 1)
        parts = key.split(".")
        if len(parts) == 1:
            hints = _hints(RunConfig)
            if parts[0] not in hints or dataclasses.is_dataclass(hints[parts[0]]):
                raise ValueError(f"unknown config field {key!r}")
            cfg = dataclasses.replace(cfg, **{parts[0]: _convert(value, hints[parts[0]], key)})
        elif len(parts) == 2:
            section, name = parts
            hints = _hints(RunConfig)
            if section not in hints or not dataclasses.is_dataclass(hints[section]):
                raise ValueError(f"unknown config section {section!r} in override {item!r}")
            sub = getattr(cfg, section)
            sub_hints = _hints(type(sub))
            if name not in sub_hints:
                raise ValueError(f"unknown config field {key!r} (fields of {section}: {sorted(sub_hints)})")
            sub = dataclasses.replace(sub, **{name: _convert(value, sub_hints[name], key)})
            cfg = dataclasses.replace(cfg, **{section: sub})
        else:
            raise ValueError(f"unknown config field {key!r}")
    return cfg


def format_config(cfg: RunConfig) -> str:
    """Human-readable resolved config (``section.field = value`` lines)."""
    lines = []
    for k, v in to_dict(cfg).items():
        if isinstance(v, dict):
            lines += [f"{k}.{kk} = {vv!r}" for kk, vv in v.items()]
        else:
            lines.append(f"{k} = {v!r}")
    return "\n".join(lines)


# Fields that may differ between a run and its resumption.
_RESUME_FREE = {"out", "log.every_steps", "log.tqdm", "log.token_metrics", "sampling.cuda_graph",
                "sampling.share_prefix", "sampling.rollout_threads", "train.overlap_teacher_prompts",
                "train.preempt_signals", "train.tensorboard",
                "checkpoint.dtype", "dist.timeout_minutes", "dist.replicate"}


def config_diff(a: RunConfig, b: RunConfig, ignore=_RESUME_FREE) -> list[str]:
    """Dotted names of fields that differ (JSON-normalised), minus ``ignore``."""
    da, db = json.loads(json.dumps(to_dict(a))), json.loads(json.dumps(to_dict(b)))
    out = []
    for k in da:
        if isinstance(da[k], dict):
            out += [f"{k}.{kk}" for kk in da[k] if da[k][kk] != db[k].get(kk)]
        elif da[k] != db[k]:
            out.append(k)
    return [k for k in out if k not in ignore]
