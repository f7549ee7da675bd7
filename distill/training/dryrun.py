"""Dry run: build a run's models on the meta device and plan its per-GPU memory, without weights or
a GPU, so a user can check a run before booking a node (``train.py ... --dry-run``).

``estimate(cfg, world_size=..., device=...)`` returns the plan: parameter counts, the FSDP2 layout
(one unit per decoder block, then the root) and one named line per tensor the run holds, in bytes
and with the phases it is live in; a phase's total is the sum of its lines, the peak the largest.
Sharded states divide by the shard group (world / ``dist.replicate``), not the world.
What a method contributes comes from its ``distill.training.methods`` entry. ``dry_run`` prints it.
The lines, their formulas and the measured constants (``ACTIVATION_BYTES``, each method's
``loss_buffers``; ``measure_activations``) are in docs/memory_plan.md.
"""
from __future__ import annotations

import contextlib
import inspect
import json
import os
from dataclasses import dataclass, field

import torch

from distill.qwen3.model import CausalLM, Qwen3Config
from distill.training.config import RunConfig
from distill.training.data import collate
from distill.training.distributed import check_replicate
from distill.training.methods import Method, method
from distill.training.presets import MODEL_PRESETS, model_preset
from distill.training.run_setup import compute_dtype
from losses.fused import default_chunk_size
from rollout import cache_bucket, resolve_cuda_graph

__all__ = ["model_config", "fsdp_layout", "launch_layout", "estimate", "dry_run", "measure_activations",
           "weight_cast", "PHASES", "ACTIVATION_BYTES", "CUDA_CONTEXT_GIB"]

GIB = 1024 ** 3

# Bytes per token per hidden unit saved for backward: (per decoder block, once outside the
# blocks), by precision regime; measured with ``measure_activations`` (docs/memory_plan.md).
ACTIVATION_BYTES = {"bf16": (55.4375, 8.1875), "autocast": (65.4375, 12.1875), "fp32": (96.4375, 12.1875)}
# CUDA context + cuBLAS workspace + NCCL buffers per GPU (documented assumption, not measured).
CUDA_CONTEXT_GIB = 0.75

PHASES = ("load_teacher", "load_student", "gather", "gather_teacher", "generate", "generate_teacher", "train",
          "backward", "optimizer")
_FB = ("train", "backward")  # a micro-batch's forward + loss, then its backward
_STEP = PHASES[2:]  # every phase of a training step (after setup)


def model_config(source: str, vocab_size: int | None = None) -> Qwen3Config:
    """The Qwen3Config of a preset name or of a model directory's config.json."""
    if source in MODEL_PRESETS:
        return model_preset(source, vocab_size)
    if os.path.isdir(source) or source.endswith(".json"):
        return Qwen3Config.from_json(source)
    raise ValueError(f"model {source!r} is neither a model preset {list(MODEL_PRESETS)} nor a directory "
                     "with a config.json")


def _meta_model(config: Qwen3Config) -> CausalLM:
    with torch.device("meta"):
        return CausalLM(config)


def fsdp_layout(config: Qwen3Config) -> list[tuple[str, int]]:
    """[(unit name, parameter count)] as ``distill.training.distributed`` shards the model: one unit per
    decoder block, then the root (embedding + final norm + LM head)."""
    model = _meta_model(config)
    units = [(f"layers.{i}", sum(p.numel() for p in block.parameters())) for i, block in enumerate(model.layers)]
    in_blocks = sum(n for _, n in units)
    units.append(("root (embed_tokens, norm, lm_head" + (" tied" if config.tie_word_embeddings else "") + ")",
                  model.num_parameters() - in_blocks))
    return units


def _linear_weights(config: Qwen3Config) -> int:
    """Elements of the decoder blocks' linear weights plus one (V, H) head: what autocast casts
    and the CPU decode transposes."""
    model = _meta_model(config)
    blocks = sum(m.weight.numel() for m in model.layers.modules() if isinstance(m, torch.nn.Linear))
    return blocks + config.vocab_size * config.hidden_size


def _kv_bytes(config: Qwen3Config, rows: int, tokens: int, elem: int) -> int:
    """rollout.KVCache: K and V (L, rows, kv_heads, tokens, head_dim) plus the (rows, tokens) bool validity."""
    return rows * tokens * (config.num_hidden_layers * 2 * config.num_key_value_heads * config.head_dim * elem + 1)


def _regime(cfg: RunConfig, world_size: int, device: torch.device) -> str:
    dtype = compute_dtype(cfg, device)
    if dtype == torch.float32:
        return "fp32"
    return "bf16" if world_size > 1 else "autocast"


@dataclass
class _Plan:
    """The quantities of one run's memory plan (the symbols of docs/memory_plan.md) and its lines
    (key, bytes, the phases it is live in), in the order they print."""

    cfg: RunConfig
    m: Method
    dev: torch.device
    regime: str
    e: int  # bytes of the compute dtype: gathered units, inference copies, teacher, KV cache
    W: int
    S: int  # the shard group: W / dist.replicate ranks hold one copy of the sharded states
    micro: int
    accum: int
    prompt_tokens: int
    seq_train: int  # a training row, padded as distill.training.data.collate pads it
    tokens: int  # of a micro-batch
    supervised: int  # supervised rows of a micro-batch
    student_cfg: Qwen3Config
    teacher_cfg: Qwen3Config | None
    units: list[tuple[str, int]]
    slots: int  # KV-cache slots of a generate call
    kv_phases: tuple[str, ...]
    lines: list[tuple[str, float, tuple[str, ...]]] = field(default_factory=list)

    @property
    def fsdp(self) -> bool:
        return self.W > 1

    @property
    def per_rank(self) -> int:
        return self.micro * self.accum

    @property
    def n_student(self) -> int:
        return sum(n for _, n in self.units)

    def add(self, key: str, nbytes: float, phases) -> None:
        if nbytes:
            self.lines.append((key, float(nbytes), tuple(phases)))


def _plan(cfg: RunConfig, world_size: int, prompt_tokens: int, dev: torch.device, vocab_size: int | None) -> _Plan:
    shard = check_replicate(cfg.dist.replicate, world_size)
    m = method(cfg.method)
    teacher_cfg = model_config(cfg.model.teacher) if m.needs_teacher and cfg.model.teacher else None
    student_cfg = model_config(cfg.model.student, teacher_cfg.vocab_size if teacher_cfg is not None else vocab_size)
    regime = _regime(cfg, world_size, dev)
    micro, accum = cfg.train.layout(world_size)
    new_tokens = {"never": cfg.data.max_answer_tokens, "always": cfg.sampling.max_new_tokens,
                  "mixed": max(cfg.sampling.max_new_tokens, cfg.data.max_answer_tokens)}[m.on_policy]
    seq = prompt_tokens + new_tokens  # a training row
    multiple = inspect.signature(collate).parameters["multiple"].default
    seq_train = -(-seq // multiple) * multiple  # distill.training.data.collate pads a micro-batch to a multiple of 64
    # the rollout: under CUDA graphs (rollout.GraphPool) the cache of cache_bucket(P + M) slots and
    # its graph stay allocated from the first rollout on; eager, one cache per generate call
    sampled = prompt_tokens + cfg.sampling.max_new_tokens  # P + M slots of a generate call
    graphs = resolve_cuda_graph(cfg.sampling.cuda_graph, dev)
    slots, kv_phases = (cache_bucket(sampled), _STEP) if graphs else (sampled, ("generate",))
    return _Plan(cfg=cfg, m=m, dev=dev, regime=regime, e=4 if regime == "fp32" else 2, W=world_size, S=shard,
                 micro=micro, accum=accum, prompt_tokens=prompt_tokens, seq_train=seq_train, tokens=micro * seq_train,
                 supervised=micro * (new_tokens if cfg.train.completion_only_loss else seq - 1),
                 student_cfg=student_cfg, teacher_cfg=teacher_cfg, units=fsdp_layout(student_cfg), slots=slots,
                 kv_phases=kv_phases)


def _student_lines(p: _Plan) -> int:
    """The student, its optimizer, activations and loss; returns the loss's chunk rows."""
    cfg, e, S, fsdp, n_student = p.cfg, p.e, p.S, p.fsdp, p.n_student
    blocks = sorted((n for _, n in p.units[:-1]), reverse=True)
    root = p.units[-1][1]
    h, L, V = p.student_cfg.hidden_size, p.student_cfg.num_hidden_layers, p.student_cfg.vocab_size
    p.add("student_master_adam", 12 * n_student / S, _STEP)
    p.add("student_grads_fp32", 4 * n_student / S,
          ("optimizer",) + _FB if (not fsdp and p.accum > 1) else ("optimizer",))
    if fsdp and p.accum > 1:
        p.add("student_accumulated_grads_fp32", 4 * n_student, _FB)
    if fsdp:
        p.add("student_gathered_units_bf16", e * (root + sum(blocks[:2])), _FB)
    if p.regime == "autocast":
        p.add("student_autocast_weights_bf16", 2 * _linear_weights(p.student_cfg), _FB)
    a_block, a_out = ACTIVATION_BYTES[p.regime]
    if cfg.model.gradient_checkpointing:  # the saved block inputs; backward recomputes one block at a time
        p.add("activations", ((2 if p.regime == "bf16" else 4) * L + a_out) * p.tokens * h, _FB)
        p.add("activations_recomputed_block", a_block * p.tokens * h, ("backward",))
    else:
        p.add("activations", (a_block * L + a_out) * p.tokens * h, _FB)
    chunk = min(cfg.train.chunk_size or default_chunk_size(V, p.dev), p.supervised)
    k_teacher = p.teacher_cfg.hidden_size if p.teacher_cfg is not None else 0
    head_grad = max(p.m.loss_buffers * chunk * V * 4 + 4 * V * h, (4 + e) * V * h if e != 4 else 0)
    p.add("fused_loss", head_grad + p.supervised * (2 * h + k_teacher) * e, ("train",))
    # the loss's saved gradients (hidden states, LM head) and backward's scaled copies of them
    p.add("loss_gradients", 2 * (p.micro * p.seq_train * h + V * h) * e, ("backward",))
    # setup: fully_shard moves each unit onto the device as it shards it (one unit's full fp32
    # weights at a time); one process moves the whole student
    p.add("student_load_fp32", 4 * (n_student / S + max(root, blocks[0] if blocks else 0)) if fsdp else 4 * n_student,
          ("load_student",))
    largest_param = max(q.numel() for q in _meta_model(p.student_cfg).parameters())
    p.add("optimizer_temporaries", 4 * n_student / S if p.dev.type == "cuda" else 2 * 4 * largest_param,
          ("optimizer",))
    return chunk


def _rollout_lines(p: _Plan) -> None:
    """The student's rollouts, for a method that samples."""
    if not p.m.samples:
        return
    e, n_student = p.e, p.n_student
    if p.fsdp or e != 4:
        p.add("rollout_inference_copy_bf16", e * n_student, _STEP)
    if p.fsdp:
        p.add("rollout_gather_unsharded_bf16", 2 * e * n_student, ("gather",))
    p.add("rollout_kv_cache", _kv_bytes(p.student_cfg, p.per_rank, p.slots, e), p.kv_phases)
    p.add("rollout_prefill_activations", 4 * p.per_rank * p.prompt_tokens * p.student_cfg.intermediate_size * e,
          ("generate",))
    if p.dev.type == "cpu":
        p.add("rollout_cpu_weight_copies", 4 * _linear_weights(p.student_cfg), ("generate",))


def _teacher_lines(p: _Plan) -> int | None:
    """The teacher and, when it samples (``Method.teacher_samples``), its rollouts; returns its
    parameter count (None without a teacher)."""
    t, e = p.teacher_cfg, p.e
    if t is None:
        return None
    t_units = fsdp_layout(t)
    n_teacher = sum(n for _, n in t_units)
    t_fsdp = p.cfg.model.teacher_fsdp and p.fsdp
    p.add("teacher_bf16", e * n_teacher / (p.S if t_fsdp else 1), ("load_teacher", "load_student") + _STEP)
    if t_fsdp:  # loaded on the CPU, sharded onto the device one unit at a time
        p.add("teacher_load_unit_bf16", e * max(n for _, n in t_units), ("load_teacher",))
        p.add("teacher_root_unit_gathered_bf16", e * t_units[-1][1], _STEP)
    p.add("teacher_hidden_states", p.tokens * t.hidden_size * e, _FB)
    if p.m.teacher_samples(p.cfg):
        if t_fsdp:
            p.add("teacher_seq_kd_inference_copy_bf16", e * n_teacher, _STEP)
            p.add("teacher_gather_unsharded_bf16", 2 * e * n_teacher, ("gather_teacher",))
        p.add("teacher_kv_cache", _kv_bytes(t, p.per_rank, p.slots, e),
              _STEP if p.kv_phases == _STEP else ("generate_teacher",))
        p.add("teacher_prefill_activations", 4 * p.per_rank * p.prompt_tokens * t.intermediate_size * e,
              ("generate_teacher",))
        if p.dev.type == "cpu":
            p.add("teacher_cpu_weight_copies", 4 * _linear_weights(t), ("generate_teacher",))
    return n_teacher


def _phase_totals(lines: list[tuple[str, float, tuple[str, ...]]]) -> dict[str, float]:
    """GiB per phase: each phase's lines; a phase whose lines are all live in another one is left out."""
    live = {p: {k for k, _, ps in lines if p in ps} for p in PHASES}
    kept = [p for i, p in enumerate(PHASES) if live[p] and not any(
        live[p] < live[q] or (live[p] == live[q] and j < i) for j, q in enumerate(PHASES) if q != p)]
    return {p: sum(b for k, b, _ in lines if k in live[p]) / GIB for p in kept}


def launch_layout(world_size: int | None = None, nnodes: int = 1, nproc_per_node: int | None = None) -> tuple[int, int]:
    """(world size, nodes) of ``train.py --dry-run``'s flags: ``--world-size`` alone is one node of
    that many GPUs; ``--nnodes N --nproc-per-node P`` is N x P (P default 8); both must agree."""
    if nnodes < 1 or (nproc_per_node is not None and nproc_per_node < 1) or (world_size is not None and world_size < 1):
        raise ValueError(f"--world-size, --nnodes and --nproc-per-node must be >= 1, got {world_size}, {nnodes}, "
                         f"{nproc_per_node}")
    if world_size is None:
        return nnodes * (nproc_per_node or 8), nnodes
    if world_size % nnodes or (nproc_per_node is not None and world_size != nnodes * nproc_per_node):
        raise ValueError(f"--world-size {world_size} is not --nnodes {nnodes} x --nproc-per-node "
                         f"{nproc_per_node or 'P'}")
    return world_size, nnodes


def estimate(cfg: RunConfig, *, world_size: int = 8, prompt_tokens: int = 1024, device: str = "cuda",
             vocab_size: int | None = None) -> dict:
    """The memory plan (docs/memory_plan.md) for ``world_size`` processes on ``device`` ("cuda": the
    GPU plan; "cpu": the same run on CPUs, fp32), as GiB figures per line and phase, the sharded
    states over world / ``cfg.dist.replicate`` ranks (a ValueError when it does not divide).
    ``vocab_size``: a preset student's vocabulary when no teacher sets it (an SFT run's own BPE;
    default: Qwen3's)."""
    if world_size < 1:
        raise ValueError(f"world_size must be >= 1, got {world_size}")
    p = _plan(cfg, world_size, prompt_tokens, torch.device(device), vocab_size)
    chunk = _student_lines(p)
    _rollout_lines(p)
    n_teacher = _teacher_lines(p)
    if p.dev.type == "cuda":
        p.add("cuda_context", CUDA_CONTEXT_GIB * GIB, PHASES)
    phase_gib = _phase_totals(p.lines)
    peak = max(phase_gib, key=phase_gib.get)
    return {
        "method": cfg.method, "world_size": world_size, "replicate": cfg.dist.replicate, "shard_group": p.S,
        "device": p.dev.type, "precision": p.regime,
        "micro_batch": p.micro, "grad_accum": p.accum, "tokens_per_micro_batch": p.tokens,
        "supervised_rows": p.supervised, "chunk_rows": chunk, "student_params": p.n_student,
        "teacher_params": n_teacher, "fsdp_units": len(p.units),
        "memory_gib": {k: b / GIB for k, b, _ in p.lines}, "phases": {k: list(ps) for k, _, ps in p.lines},
        "phase_gib": phase_gib, "peak_phase": peak, "total_gib": phase_gib[peak], "layout": p.units,
    }


def _sharding_line(world_size: int, nnodes: int, replicate: int) -> str:
    """Where the shard groups (consecutive ranks: one node's under torchrun) lie."""
    shard, per_node = world_size // replicate, world_size // nnodes
    if world_size == 1:
        return "sharding: none (one process)"
    kind = (f"flat FSDP over all {world_size} ranks" if replicate == 1 else
            f"hybrid: {replicate} replicas x shard groups of {shard} rank(s) (dist.replicate={replicate})")
    if nnodes == 1:
        return f"sharding: {kind}"
    if per_node % shard == 0:
        return f"sharding: {kind}; each shard group inside one node, the gradient all-reduce across nodes"
    return (f"sharding: {kind}; a shard group spans {-(-shard // per_node)} nodes, so the per-layer all-gathers "
            f"cross the inter-node links (dist.replicate={nnodes} keeps them inside a node)")


def dry_run(cfg: RunConfig, *, world_size: int = 8, nnodes: int = 1, prompt_tokens: int = 1024,
            print_fn=print) -> dict:
    """Print the parameter counts, FSDP layout and memory plan of ``cfg`` on ``world_size`` GPUs over
    ``nnodes`` nodes (``dist.replicate`` sets the shard group); return the dict."""
    est = estimate(cfg, world_size=world_size, prompt_tokens=prompt_tokens)
    shard, p = est["shard_group"], print_fn
    gpus = f"{nnodes} node(s) x {world_size // nnodes} = {world_size} GPU(s)" if nnodes > 1 else f"{world_size} GPU(s)"
    p(f"dry run: method {est['method']}, {gpus} ({est['precision']}), micro-batch {est['micro_batch']} x "
      f"accumulation {est['grad_accum']} per rank, {est['tokens_per_micro_batch']} tokens per micro-batch "
      f"({prompt_tokens}-token prompts)")
    p(_sharding_line(world_size, nnodes, cfg.dist.replicate))
    p(f"student {cfg.model.student}: {est['student_params'] / 1e6:,.1f} M parameters")
    if est["teacher_params"] is not None:
        where = f"sharded over {shard} rank(s)" if cfg.model.teacher_fsdp and world_size > 1 else "replicated"
        p(f"teacher {cfg.model.teacher}: {est['teacher_params'] / 1e6:,.1f} M parameters ({where}, bf16, frozen)")
    p("FSDP2 units of the student (fully_shard per block, then the root):")
    units = est["layout"]
    shown = units if len(units) <= 6 else units[:2] + [("...", None)] + units[-2:]
    for name, n in shown:
        p(f"  {name:<44s}" + ("" if n is None else f" {n / 1e6:10.2f} M  ({n / shard / 1e6:.2f} M per rank)"))
    p("per-GPU memory plan (GiB; each line with the phases it is live in, docs/memory_plan.md):")
    for k, v in est["memory_gib"].items():
        phases = est["phases"][k]
        where = ("every step phase" if tuple(phases) == _STEP else "every phase" if tuple(phases) == PHASES
                 else ", ".join(phases))
        p(f"  {k:<38s} {v:8.2f}   {where}")
    p("phase totals (GiB): " + ", ".join(f"{k} {v:.2f}" for k, v in est["phase_gib"].items()))
    p(f"  {'total (peak: ' + est['peak_phase'] + ')':<38s} {est['total_gib']:8.2f}   (+ allocator fragmentation)")
    p(json.dumps({k: v for k, v in est.items() if k != "layout"}))
    return est


def weight_cast(t: torch.Tensor) -> bool:
    """Whether ``t`` is autocast's cast of a parameter (or a view of one): its autograd history is
    a copy (through views) of a leaf that accumulates a gradient."""
    fn = t.grad_fn
    for _ in range(4):
        if fn is None:
            return False
        nxt = [f for f, _ in fn.next_functions if f is not None]
        if type(fn).__name__ == "ToCopyBackward0":
            return any(type(f).__name__ == "AccumulateGrad" for f in nxt)
        if len(nxt) != 1:
            return False
        fn = nxt[0]
    return False


def measure_activations(model: str | Qwen3Config = "tiny-student", precision: str = "fp32", *, batch: int = 2,
                        seq: int = 256) -> tuple[float, float]:
    """Bytes saved for backward per token per hidden unit: (per decoder block, outside the blocks)
    of one training forward (``hidden_states``) on the CPU, counted as the distinct storages that
    ``saved_tensors_hooks`` sees; parameters and autocast's weight casts are left out. precision:
    "fp32"; "bf16" (bf16 parameters, as FSDP2's param_dtype); "autocast" (fp32 weights under
    torch.autocast(bf16)). A storage is charged to the block that first saves it; the per-block
    figure is the mean over blocks 1.. (block 0 also saves the shared RoPE tables)."""
    config = model_config(model, 1024) if isinstance(model, str) else model
    if config.num_hidden_layers < 2:
        raise ValueError("measure_activations needs a model with at least 2 layers")
    net = CausalLM(config, seed=0).train()
    if precision == "bf16":
        net = net.to(torch.bfloat16)
    elif precision not in ("fp32", "autocast"):
        raise ValueError(f"precision must be fp32, bf16 or autocast, got {precision!r}")
    params = {p.untyped_storage().data_ptr() for p in net.parameters()}
    seen: dict[int, tuple[object, int]] = {}
    where = ["outside"]

    def pack(t: torch.Tensor) -> torch.Tensor:
        s = t.untyped_storage()
        if s.data_ptr() not in params and s.data_ptr() not in seen and not weight_cast(t):
            seen[s.data_ptr()] = (where[0], s.nbytes())
        return t

    hooks = []
    for i, block in enumerate(net.layers):
        hooks.append(block.register_forward_pre_hook(lambda mod, args, i=i: where.__setitem__(0, i)))
        hooks.append(block.register_forward_hook(lambda mod, args, out: where.__setitem__(0, "outside")))
    ids = torch.randint(0, config.vocab_size, (batch, seq), generator=torch.Generator().manual_seed(0))
    ctx = torch.autocast("cpu", dtype=torch.bfloat16) if precision == "autocast" else contextlib.nullcontext()
    try:
        with torch.autograd.graph.saved_tensors_hooks(pack, lambda t: t), ctx:
            net.hidden_states(ids)
    finally:
        for hk in hooks:
            hk.remove()
    L, norm = config.num_hidden_layers, batch * seq * config.hidden_size
    per_block = sum(n for w, n in seen.values() if isinstance(w, int) and w >= 1) / (L - 1) / norm
    total = sum(n for _, n in seen.values()) / norm
    return per_block, total - per_block * L
