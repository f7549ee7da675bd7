"""Dry run: build a run's models on the meta device and plan its per-GPU memory, without weights or
a GPU, so a user can check a run before booking a node (``train.py ... --dry-run``).

What it prints (and returns as a dict):
  1. Parameter counts of the student and the teacher (from a model preset or a checkpoint's
     config.json; no tensor is read).
  2. The planned FSDP2 layout: one unit per decoder block plus the root unit (embedding, final
     norm and, tied or not, the LM head), with each unit's parameters and per-rank shard.
  3. A memory plan per GPU: every tensor the run holds (distill/training/trainer.py's setup and phases), one
     named line each, with the phases of the run it is live in. A phase's total is the sum of its
     lines; the plan's total is the largest phase, the peak (``train`` unless noted).

Precision regimes (``distill.training.run_setup.compute_dtype``; e = the compute dtype's bytes): ``bf16`` =
several GPUs, FSDP2 with bf16 parameters (``param_dtype``) over fp32 shards; ``autocast`` = one
GPU, fp32 weights under torch.autocast(bf16); ``fp32`` = the CPU. Keys named ``*_bf16`` hold e
bytes per element (fp32 on the CPU). N = parameters, W = world size, L / H / I / V = the
student's layers / hidden / MLP size / vocabulary, K = the teacher's hidden size, P =
``prompt_tokens``, M = new tokens (``sampling.max_new_tokens``; SFT ``data.max_answer_tokens``; GKD
the larger), T = P + M rounded up to a multiple of 64 (``distill.training.data.collate``), micro = the
per-rank micro-batch, rows = the per-rank batch (all of a rank's on-policy rows in ONE generate).

Phases: setup ``load_teacher``, ``load_student``; per step ``gather`` (the inference copy's
all-gather), ``gather_teacher``, ``generate``, ``generate_teacher``, ``train`` (a micro-batch's
forward and loss), ``backward``, ``optimizer``. Lines:
  * ``student_master_adam``: fp32 master weights + AdamW's two moments, 12 N / W; every step phase.
  * ``student_grads_fp32``: 4 N / W; ``optimizer`` (zero_grad(set_to_none) frees them after each
    step; FSDP2 creates the shards at the last micro-batch's reduce-scatter), and ``train`` /
    ``backward`` on one process with accumulation (the earlier micro-batches' .grad).
  * ``student_accumulated_grads_fp32``: W > 1 with accumulation, 4 N: FSDP2 keeps the UNSHARDED
    gradients (fp32, the reduce dtype) between micro-batches when ``dd.set_grad_sync`` defers the
    reduce-scatter to the last one (checked on CPU/gloo: 4 N bytes per rank after a no-sync backward).
  * ``student_gathered_units_bf16``: W > 1, e x (root + the two largest blocks): FSDP2 does not
    reshard the root after forward, plus the block computing and the one prefetched.
  * ``student_autocast_weights_bf16``: one GPU, 2 x (block linear weights + V H): autocast's bf16
    weight casts, saved for backward, and the trainer's bf16 LM-head copy.
  * ``activations``: saved for backward by one micro-batch, (A_block x L + A_out) x micro x T x H
    bytes, A = ``ACTIVATION_BYTES`` (measured, below). ``model.gradient_checkpointing``: the saved
    block inputs, (e_res x L + A_out) x micro x T x H (e_res 2 bf16, else 4: autocast's residual
    stream is fp32), and in ``backward`` ``activations_recomputed_block``, A_block x micro x T x H.
  * ``fused_loss`` (losses/fused.py, at a chunk kernel's peak; ``train``): ``FUSED_KERNEL_BUFFERS``
    fp32 (C, V) buffers, C = min(``train.chunk_size`` or ``default_chunk_size(V, device)``, the
    supervised rows R of a micro-batch), plus the fp32 (V, H) weight-gradient accumulator (6 V H
    when it is cast to bf16, if larger), plus the gathered valid rows R x (2 H + K) x e.
    ``loss_gradients`` (``backward``): the loss's saved gradients of the hidden states and the LM
    head and backward's scaled copies, 2 (micro T H + V H) e.
  * Methods that sample: ``rollout_inference_copy_bf16`` (W > 1 or bf16), e N, built in setup; every
    step phase. ``rollout_gather_unsharded_bf16`` (W > 1; ``gather``): 2 e N, every unit's all-gather
    output and unsharded parameters (CPU/gloo: 1.8-1.9 e N). ``rollout_kv_cache``: rows x S x
    (L x 2 x kv_heads x head_dim x e + 1 validity byte); eagerly S = P + M and ``generate`` only;
    under CUDA graphs (``sampling.cuda_graph``, on by default on CUDA) S = ``rollout.cache_bucket(P + M)``
    and the cache stays allocated in the model's ``rollout.GraphPool`` from the first rollout on
    (every step phase; one entry planned: a run whose (rows, bucket) varies keeps up to the pool's
    4 entries). ``rollout_prefill_activations`` (``generate``): one prefill layer's MLP
    intermediates, 4 x rows x P x I x e. ``rollout_cpu_weight_copies`` (CPU; ``generate``): the
    transposed weights of the cached CPU decode (distill/qwen3/model.py deviation 3), 4 x (block linear
    weights + V H).
  * ``teacher_bf16``: e N_T replicated, / W with ``model.teacher_fsdp``; every phase. With
    teacher_fsdp the teacher is loaded on the CPU and sharded onto the device unit by unit:
    ``teacher_load_unit_bf16`` (``load_teacher``), e x its largest unit; and
    ``teacher_root_unit_gathered_bf16``, e x its root unit, which no backward reshards after its
    no-grad forwards (checked on CPU/gloo); every step phase. ``teacher_hidden_states``, micro x T x
    K x e; ``train``, ``backward``.
  * ``gkd.seq_kd``: ``teacher_kv_cache`` and ``teacher_prefill_activations`` (``generate_teacher``,
    or every step phase for a graph-pooled cache), and with teacher_fsdp the gathered
    ``teacher_seq_kd_inference_copy_bf16`` (e N_T, every step phase) and
    ``teacher_gather_unsharded_bf16`` (2 e N_T; ``gather_teacher``).
  * ``student_load_fp32`` (``load_student``, with the teacher): W > 1, the fp32 shards plus one
    unit's full fp32 weights (fully_shard moves a unit onto the device as it shards it),
    4 (N / W + largest unit); one process, the whole fp32 student, 4 N.
  * ``optimizer_temporaries`` (``optimizer``): AdamW's foreach step on a GPU, one fp32 temporary of
    the parameters (the second moment's sqrt), 4 N / W; its per-parameter loop on the CPU, two of
    the largest parameter.
  * ``cuda_context``: ``CUDA_CONTEXT_GIB`` on a GPU (CUDA context, cuBLAS workspace and NCCL
    buffers, ~0.5-1 GiB by nvidia-smi on an H100: a documented constant, not measured here, and not
    part of torch.cuda.max_memory_allocated); 0 on the CPU; every phase.
Not counted: allocator fragmentation (leave ~5-10 % headroom); temporaries smaller than these
lines (one chunk of the log-prob-gap metric, a backward op's gradient buffers, FSDP2's
reduce-scatter buffers of one block, a graph's private pool of decode activations).

Measured (tests/test_memory_plan.py measures the constants afresh and the plan against a step):
  * ``ACTIVATION_BYTES``: bytes saved for backward per token per hidden unit, per decoder block
    and once outside the blocks (embedding output, final norm, RoPE tables): the distinct storages
    ``torch.autograd.graph.saved_tensors_hooks`` sees in one training forward of tiny-student
    (Qwen3-1.7B's shape ratios: q heads x head_dim = H, kv = H / 2, I = 3 H), parameters and
    autocast's weight casts left out, 2 x 256 tokens (1 x 64 gives the same):
        python -c "from distill.training.dryrun import measure_activations as m; \\
                   print([m('tiny-student', r) for r in ('bf16', 'autocast', 'fp32')])"
    -> bf16 55.44 + 8.19, autocast 65.44 + 12.19, fp32 96.44 + 12.19 (autocast on the CPU's op
    lists). Qwen3-8B's ratios (kv = H / 4) measure 52.84 in bf16: its lines are 5 % conservative.
    The classic 34 x tokens x hidden leaves out the fp32 upcasts that the bf16 RMSNorms (both block
    norms, q_norm, k_norm) save and Qwen3's 3 H SwiGLU (four saved 3 H tensors).
  * ``FUSED_KERNEL_BUFFERS``: (C, V) fp32 buffers live at a chunk kernel's peak with the metrics
    the trainer asks for (profiler CPU allocator events): cross-entropy 3, sampled-token
    advantage 5, generalized JSD 9 (0 < beta < 1; the KL endpoints hold fewer), for fp32 and bf16
    inputs alike.
  * One CPU step of the tiny models (fp32, one process) against this plan: activations exact,
    fused loss within 0.3 %, KV cache exact, the step's peak within 1.1 % (sft, gkd, rl, and
    sft / gkd with gradient checkpointing within 4 %).
"""
from __future__ import annotations

import contextlib
import inspect
import json
import os

import torch

from distill.qwen3.model import CausalLM, Qwen3Config
from distill.training.config import RunConfig
from distill.training.data import collate
from distill.training.methods import method
from distill.training.presets import MODEL_PRESETS, model_preset
from distill.training.run_setup import compute_dtype
from losses.fused import default_chunk_size
from rollout import cache_bucket, resolve_cuda_graph

__all__ = ["model_config", "fsdp_layout", "estimate", "dry_run", "measure_activations", "weight_cast", "PHASES",
           "ACTIVATION_BYTES", "FUSED_KERNEL_BUFFERS", "CUDA_CONTEXT_GIB"]

GIB = 1024 ** 3

# Bytes per token per hidden unit saved for backward: (per decoder block, once outside the
# blocks), by precision regime; measured with ``measure_activations`` (module docstring).
ACTIVATION_BYTES = {"bf16": (55.4375, 8.1875), "autocast": (65.4375, 12.1875), "fp32": (96.4375, 12.1875)}
# (C, V) fp32 buffers at the peak of a fused-loss chunk kernel (with metrics), by method.
FUSED_KERNEL_BUFFERS = {"sft": 3, "gkd": 9, "rl": 5}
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


def estimate(cfg: RunConfig, *, world_size: int = 8, prompt_tokens: int = 1024, device: str = "cuda",
             vocab_size: int | None = None) -> dict:
    """The memory plan of the module docstring for ``world_size`` processes on ``device``
    ("cuda": the GPU plan; "cpu": the same run on CPUs, fp32), as GiB figures per line and phase.
    ``vocab_size``: a preset student's vocabulary when no teacher sets it (an SFT run's own BPE;
    default: Qwen3's)."""
    if world_size < 1:
        raise ValueError(f"world_size must be >= 1, got {world_size}")
    dev = torch.device(device)
    m = method(cfg.method)
    samples = m.on_policy != "never"
    teacher_cfg = model_config(cfg.model.teacher) if m.needs_teacher and cfg.model.teacher else None
    student_cfg = model_config(cfg.model.student, teacher_cfg.vocab_size if teacher_cfg is not None else vocab_size)
    regime = _regime(cfg, world_size, dev)
    e = 4 if regime == "fp32" else 2  # compute dtype: gathered units, inference copies, teacher, KV cache
    W, fsdp = world_size, world_size > 1
    micro, accum = cfg.train.layout(world_size)
    per_rank = micro * accum
    new_tokens = {"never": cfg.data.max_answer_tokens, "always": cfg.sampling.max_new_tokens,
                  "mixed": max(cfg.sampling.max_new_tokens, cfg.data.max_answer_tokens)}[m.on_policy]
    seq = prompt_tokens + new_tokens  # a training row
    multiple = inspect.signature(collate).parameters["multiple"].default
    seq_train = -(-seq // multiple) * multiple  # distill.training.data.collate pads a micro-batch to a multiple of 64
    tokens = micro * seq_train
    supervised = micro * (new_tokens if cfg.train.completion_only_loss else seq - 1)

    units = fsdp_layout(student_cfg)
    n_student = sum(n for _, n in units)
    blocks = sorted((n for _, n in units[:-1]), reverse=True)
    root = units[-1][1]
    h, L, V = student_cfg.hidden_size, student_cfg.num_hidden_layers, student_cfg.vocab_size
    lines: list[tuple[str, float, tuple[str, ...]]] = []

    def add(key: str, nbytes: float, phases) -> None:
        if nbytes:
            lines.append((key, float(nbytes), tuple(phases)))

    # ---- the student and its optimizer
    add("student_master_adam", 12 * n_student / W, _STEP)
    add("student_grads_fp32", 4 * n_student / W,
        ("optimizer",) + _FB if (not fsdp and accum > 1) else ("optimizer",))
    if fsdp and accum > 1:
        add("student_accumulated_grads_fp32", 4 * n_student, _FB)
    if fsdp:
        add("student_gathered_units_bf16", e * (root + sum(blocks[:2])), _FB)
    if regime == "autocast":
        add("student_autocast_weights_bf16", 2 * _linear_weights(student_cfg), _FB)
    a_block, a_out = ACTIVATION_BYTES[regime]
    if cfg.model.gradient_checkpointing:  # the saved block inputs; backward recomputes one block at a time
        add("activations", ((2 if regime == "bf16" else 4) * L + a_out) * tokens * h, _FB)
        add("activations_recomputed_block", a_block * tokens * h, ("backward",))
    else:
        add("activations", (a_block * L + a_out) * tokens * h, _FB)
    chunk = min(cfg.train.chunk_size or default_chunk_size(V, dev), supervised)
    k_teacher = teacher_cfg.hidden_size if teacher_cfg is not None else 0
    head_grad = max(FUSED_KERNEL_BUFFERS[cfg.method] * chunk * V * 4 + 4 * V * h, (4 + e) * V * h if e != 4 else 0)
    add("fused_loss", head_grad + supervised * (2 * h + k_teacher) * e, ("train",))
    # the loss's saved gradients (hidden states, LM head) and backward's scaled copies of them
    add("loss_gradients", 2 * (micro * seq_train * h + V * h) * e, ("backward",))
    # setup: fully_shard moves each unit onto the device as it shards it (one unit's full fp32
    # weights at a time); one process moves the whole student
    add("student_load_fp32", 4 * (n_student / W + max(root, blocks[0] if blocks else 0)) if fsdp else 4 * n_student,
        ("load_student",))
    largest_param = max(p.numel() for p in _meta_model(student_cfg).parameters())
    add("optimizer_temporaries", 4 * n_student / W if dev.type == "cuda" else 2 * 4 * largest_param, ("optimizer",))

    # ---- the rollout: under CUDA graphs (rollout.GraphPool) the cache of cache_bucket(P + M) slots
    # and its graph stay allocated from the first rollout on; eager, one cache per generate call
    graphs = resolve_cuda_graph(cfg.sampling.cuda_graph, dev)
    sampled = prompt_tokens + cfg.sampling.max_new_tokens  # P + M slots of a generate call
    slots, kv_phases = (cache_bucket(sampled), _STEP) if graphs else (sampled, ("generate",))
    if samples:
        if fsdp or e != 4:
            add("rollout_inference_copy_bf16", e * n_student, _STEP)
        if fsdp:
            add("rollout_gather_unsharded_bf16", 2 * e * n_student, ("gather",))
        add("rollout_kv_cache", _kv_bytes(student_cfg, per_rank, slots, e), kv_phases)
        add("rollout_prefill_activations", 4 * per_rank * prompt_tokens * student_cfg.intermediate_size * e,
            ("generate",))
        if dev.type == "cpu":
            add("rollout_cpu_weight_copies", 4 * _linear_weights(student_cfg), ("generate",))

    # ---- the teacher
    n_teacher = None
    if teacher_cfg is not None:
        t_units = fsdp_layout(teacher_cfg)
        n_teacher = sum(n for _, n in t_units)
        t_fsdp = cfg.model.teacher_fsdp and fsdp
        add("teacher_bf16", e * n_teacher / (W if t_fsdp else 1), ("load_teacher", "load_student") + _STEP)
        if t_fsdp:  # loaded on the CPU, sharded onto the device one unit at a time
            add("teacher_load_unit_bf16", e * max(n for _, n in t_units), ("load_teacher",))
            add("teacher_root_unit_gathered_bf16", e * t_units[-1][1], _STEP)
        add("teacher_hidden_states", tokens * teacher_cfg.hidden_size * e, _FB)
        if cfg.method == "gkd" and cfg.gkd.seq_kd:
            if t_fsdp:
                add("teacher_seq_kd_inference_copy_bf16", e * n_teacher, _STEP)
                add("teacher_gather_unsharded_bf16", 2 * e * n_teacher, ("gather_teacher",))
            add("teacher_kv_cache", _kv_bytes(teacher_cfg, per_rank, slots, e),
                _STEP if graphs else ("generate_teacher",))
            add("teacher_prefill_activations", 4 * per_rank * prompt_tokens * teacher_cfg.intermediate_size * e,
                ("generate_teacher",))
            if dev.type == "cpu":
                add("teacher_cpu_weight_copies", 4 * _linear_weights(teacher_cfg), ("generate_teacher",))
    if dev.type == "cuda":
        add("cuda_context", CUDA_CONTEXT_GIB * GIB, PHASES)

    # ---- phases: each phase's lines; a phase whose lines are all live in another one is left out
    live = {p: {k for k, _, ps in lines if p in ps} for p in PHASES}
    kept = [p for i, p in enumerate(PHASES) if live[p] and not any(
        live[p] < live[q] or (live[p] == live[q] and j < i) for j, q in enumerate(PHASES) if q != p)]
    phase_gib = {p: sum(b for k, b, _ in lines if k in live[p]) / GIB for p in kept}
    peak = max(phase_gib, key=phase_gib.get)
    return {
        "method": cfg.method, "world_size": world_size, "device": dev.type, "precision": regime,
        "micro_batch": micro, "grad_accum": accum, "tokens_per_micro_batch": tokens, "supervised_rows": supervised,
        "chunk_rows": chunk, "student_params": n_student, "teacher_params": n_teacher, "fsdp_units": len(units),
        "memory_gib": {k: b / GIB for k, b, _ in lines}, "phases": {k: list(ps) for k, _, ps in lines},
        "phase_gib": phase_gib, "peak_phase": peak, "total_gib": phase_gib[peak], "layout": units,
    }


def dry_run(cfg: RunConfig, *, world_size: int = 8, prompt_tokens: int = 1024, print_fn=print) -> dict:
    """Print the parameter counts, FSDP layout and memory plan of ``cfg``; return the dict."""
    est = estimate(cfg, world_size=world_size, prompt_tokens=prompt_tokens)
    p = print_fn
    p(f"dry run: method {est['method']}, {world_size} GPU(s) ({est['precision']}), micro-batch {est['micro_batch']} x "
      f"accumulation {est['grad_accum']} per rank, {est['tokens_per_micro_batch']} tokens per micro-batch "
      f"({prompt_tokens}-token prompts)")
    p(f"student {cfg.model.student}: {est['student_params'] / 1e6:,.1f} M parameters")
    if est["teacher_params"] is not None:
        where = "sharded" if cfg.model.teacher_fsdp and world_size > 1 else "replicated"
        p(f"teacher {cfg.model.teacher}: {est['teacher_params'] / 1e6:,.1f} M parameters ({where}, bf16, frozen)")
    p("FSDP2 units of the student (fully_shard per block, then the root):")
    units = est["layout"]
    shown = units if len(units) <= 6 else units[:2] + [("...", None)] + units[-2:]
    for name, n in shown:
        p(f"  {name:<44s}" + ("" if n is None else f" {n / 1e6:10.2f} M  ({n / world_size / 1e6:.2f} M per rank)"))
    p("per-GPU memory plan (GiB; each line with the phases it is live in, distill/training/dryrun.py):")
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
