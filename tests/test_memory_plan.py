"""The memory plan of the dry run (distill/training/dryrun.py) against a measurement of the real training step.

One process (world size 1), the plan made for the same config and the same prompt length, one
steady-state step (the second: AdamW's moments exist) of ``distill.training.trainer.train_step``:
  * data: identical records, so every prompt has P tokens; ``sampling.max_new_tokens`` and
    ``data.max_answer_tokens`` equal the answer's length A, and the run's EOS ids are cleared, so
    every row (sampled or the dataset's) has exactly A completion tokens: the plan's shapes are
    the step's shapes.
  * the peak (CPU): the bytes held before the step (student parameters, AdamW state, teacher,
    inference copy: exact, from the tensors) plus the largest rise of the CPU allocator's live
    bytes during the step, from torch.profiler's memory events (``total_allocated`` after every
    allocation and free made while profiling). On a GPU: torch.cuda.max_memory_allocated.
  * activations: the distinct storages saved for backward during each micro-batch's student
    forward (``saved_tensors_hooks``), parameters excluded; the largest micro-batch.
  * the fused loss: the rise of live bytes inside the method's loss call (a ``record_function``
    range of the same profile; on a GPU the peak-memory counter around the call).
  * the KV cache: the buffers of every rollout.KVCache the step builds (k, v, key_valid), exactly.
Each is compared with its line of the plan, and the peak with the plan's total (less the CUDA
context, which torch does not count), within 15 %. The plan's constants are also compared with a
fresh measurement (``measure_activations``, the profiler's count of the fused kernels' buffers).
"""
from __future__ import annotations

import dataclasses
import json
import os

import pytest
import torch

from distill_helpers import HAND_WRITTEN, tiny_cfg, write_jsonl

TOL = 0.15
GIB = 1024 ** 3


# ---- measuring -----------------------------------------------------------------------------------
def _alloc_events(prof):
    """[(time ns, live bytes after, bytes allocated (< 0: freed))] of the CPU allocator, in order, and
    the profile's user ranges {name: [(start ns, end ns)]}."""
    from torch._C._profiler import _EventType

    events, ranges = [], {}
    stack = list(prof.profiler.kineto_results.experimental_event_tree())
    while stack:
        node = stack.pop()
        if node.tag == _EventType.Allocation and str(node.extra_fields.device) == "cpu":
            f = node.extra_fields
            events.append((node.start_time_ns, f.total_allocated, f.alloc_size))
        elif node.name.startswith("plan::"):
            ranges.setdefault(node.name, []).append((node.start_time_ns, node.end_time_ns))
        stack.extend(node.children)
    events.sort()
    return events, ranges


def _rise(events, start=None, end=None) -> int:
    """The largest rise of live bytes inside [start, end] over the level at start."""
    inside = [e for e in events if (start is None or e[0] >= start) and (end is None or e[0] <= end)]
    if not inside:
        return 0
    level = inside[0][1] - inside[0][2]
    return max(t for _, t, _ in inside) - level


def _storage_bytes(tensors) -> int:
    seen = {}
    for t in tensors:
        if t is not None and isinstance(t, torch.Tensor):
            s = t.untyped_storage()
            seen[(s.device, s.data_ptr())] = s.nbytes()
    return sum(seen.values())


def _held_bytes(run) -> dict:
    """Bytes of the tensors the run holds between steps, exactly."""
    opt = [t for st in run.optim.state.values() for t in st.values() if isinstance(t, torch.Tensor)]
    held = {"student": _storage_bytes(run.student.parameters()), "optimizer": _storage_bytes(opt)}
    if run.teacher is not None:
        held["teacher"] = _storage_bytes(run.teacher.parameters())
    if run.infer is not None:
        held["infer"] = _storage_bytes(run.infer.parameters())
    return held


class _Probe:
    """Wraps the step's parts (the student's forward, the method's loss, rollout.generate and its
    KVCache) to measure them; ``cuda``: peak counters instead of profiler ranges."""

    def __init__(self, run, monkeypatch, cuda: bool):
        from torch.profiler import record_function

        import rollout
        import rollout.sampler as sampler
        from distill.training.dryrun import weight_cast

        self.activations, self.loss_rise, self.kv = [], [], []
        params = {p.untyped_storage().data_ptr() for p in run.student.parameters()}
        student_forward = run.student.hidden_states
        probe = self

        def hidden_states(*args, **kwargs):
            saved = {}

            def pack(t):
                s = t.untyped_storage()
                if s.data_ptr() not in params and not weight_cast(t):  # autocast's casts: their own line
                    saved[s.data_ptr()] = s.nbytes()
                return t

            with torch.autograd.graph.saved_tensors_hooks(pack, lambda t: t):
                out = student_forward(*args, **kwargs)
            if torch.is_grad_enabled():
                probe.activations.append(sum(saved.values()))
            return out

        method_loss = run.method.loss

        def loss(x, cfg):
            if not cuda:
                with record_function("plan::loss"):
                    return method_loss(x, cfg)
            torch.cuda.synchronize()
            probe.gpu_peak = max(probe.gpu_peak, torch.cuda.max_memory_allocated())
            start = torch.cuda.memory_allocated()
            torch.cuda.reset_peak_memory_stats()
            out = method_loss(x, cfg)
            torch.cuda.synchronize()
            probe.loss_rise.append(torch.cuda.max_memory_allocated() - start)
            return out

        generate = rollout.generate

        def generate_ranged(*args, **kwargs):
            with record_function("plan::generate"):
                return generate(*args, **kwargs)

        class RecordedKVCache(sampler.KVCache):
            def __init__(self, *args, **kwargs):
                super().__init__(*args, **kwargs)
                probe.kv.append(self.k.nbytes + self.v.nbytes + self.key_valid.nbytes)

        self.gpu_peak = 0
        monkeypatch.setattr(run.student, "hidden_states", hidden_states)
        monkeypatch.setattr(run, "method", dataclasses.replace(run.method, loss=loss))
        monkeypatch.setattr(rollout, "generate", generate_ranged)
        monkeypatch.setattr(sampler, "KVCache", RecordedKVCache)


def _uniform_data(tmp_path, n: int = 8) -> str:
    """``n`` copies of one GPT-Driver record (distinct tokens): every prompt and answer of equal length."""
    rec = HAND_WRITTEN[0]
    data = tmp_path / "data"
    data.mkdir()
    recs = [dict(rec, token=f"{i:032x}") for i in range(n)]
    write_jsonl(str(data / "train.json"), recs)
    write_jsonl(str(data / "val.json"), recs[:2])
    return str(data)


def _config(method: str, data: str, out: str, teacher, device: str, student: str | None = None):
    from distill.qwen3.tokenizer import load_tokenizer
    from distill.training.data import load_examples

    cfg = tiny_cfg(method, data, out, teacher=teacher, model=student, steps=2)
    cfg = dataclasses.replace(cfg, model=dataclasses.replace(cfg.model, device=device,
                                                             precision="bf16" if device == "cuda" else "fp32"),
                              gkd=dataclasses.replace(cfg.gkd, lmbda=1.0))  # gkd: every row sampled
    if teacher is None:
        return cfg
    ex = load_examples(os.path.join(data, "train.json"), load_tokenizer(teacher), max_prompt_tokens=2048,
                       max_answer_tokens=2048)
    answer = len(ex[0].answer_ids)
    return dataclasses.replace(cfg, data=dataclasses.replace(cfg.data, max_answer_tokens=answer),
                               sampling=dataclasses.replace(cfg.sampling, max_new_tokens=answer))


def _measure_step(cfg, monkeypatch, cuda: bool = False):
    """setup, one step, then the measured step: (measurement dict, run)."""
    from torch.profiler import ProfilerActivity, profile

    from distill.training import trainer

    run = trainer.setup(cfg)
    run.eos = ()  # every rollout row runs to max_new_tokens = the answer length
    trainer.train_step(run, 0)
    held = _held_bytes(run)
    probe = _Probe(run, monkeypatch, cuda)
    if cuda:
        torch.cuda.synchronize()
        torch.cuda.reset_peak_memory_stats()
        trainer.train_step(run, 1)
        torch.cuda.synchronize()
        peak = max(probe.gpu_peak, torch.cuda.max_memory_allocated())
        return {"held": held, "peak": peak, "activations": max(probe.activations), "loss": max(probe.loss_rise),
                "kv": probe.kv}, run
    with profile(activities=[ProfilerActivity.CPU], profile_memory=True) as prof:
        trainer.train_step(run, 1)
    events, ranges = _alloc_events(prof)
    loss = max(_rise(events, s, e) for s, e in ranges["plan::loss"])
    generate = max((_rise(events, s, e) for s, e in ranges.get("plan::generate", [])), default=0)
    return {"held": held, "peak": sum(held.values()) + _rise(events), "activations": max(probe.activations),
            "loss": loss, "generate": generate, "kv": probe.kv}, run


def _prompt_tokens(run) -> int:
    lengths = {len(e.prompt_ids) for e in run.examples}
    assert len(lengths) == 1, lengths
    return lengths.pop()


def _close(measured: float, planned: float, what: str, tol: float = TOL) -> None:
    assert abs(planned - measured) <= tol * measured, (
        f"{what}: planned {planned / 2**20:.3f} MiB, measured {measured / 2**20:.3f} MiB "
        f"({planned / measured - 1:+.1%})")


# ---- the constants -------------------------------------------------------------------------------
@pytest.mark.parametrize("precision", ["fp32", "bf16", "autocast"])
def test_activation_constants_are_a_measurement(precision):
    from distill.training.dryrun import ACTIVATION_BYTES, measure_activations

    per_block, outside = measure_activations("tiny-student", precision)
    assert per_block == pytest.approx(ACTIVATION_BYTES[precision][0], rel=0.01)
    assert outside == pytest.approx(ACTIVATION_BYTES[precision][1], rel=0.05)
    assert measure_activations("tiny-student", precision, batch=1, seq=64)[0] == pytest.approx(per_block, rel=0.01)


@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16])
def test_fused_kernel_buffers_are_a_measurement(dtype):
    """The (C, V) fp32 buffers at a fused loss's peak, over its fixed working set (the valid rows,
    their gradient, the fp32 weight-gradient accumulator)."""
    from torch.profiler import ProfilerActivity, profile

    from distill.training.methods import METHODS, LossInputs
    from distill.training.presets import tiny

    V, H, K, N, C = 2048, 32, 48, 256, 128
    g = torch.Generator().manual_seed(0)
    hs, ws = (torch.randn(N, H, generator=g).to(dtype).requires_grad_(True),
              torch.randn(V, H, generator=g).to(dtype).requires_grad_(True))
    ht, wt = torch.randn(N, K, generator=g).to(dtype), torch.randn(V, K, generator=g).to(dtype)
    y, mask = torch.randint(0, V, (N,), generator=g), torch.ones(N, dtype=torch.bool)
    for name, m in METHODS.items():  # each entry's loss, as the trainer calls it
        k = K if m.needs_teacher else 0
        inputs = LossInputs(hs, ws, ht if k else None, wt if k else None, y, mask, None, None, C)
        with profile(activities=[ProfilerActivity.CPU], profile_memory=True) as prof:
            m.loss(inputs, tiny(name))
        rise = _rise(_alloc_events(prof)[0])
        fixed = 4 * V * H + N * (2 * H + k) * hs.element_size() + 16 * N  # + row indices and targets (int64)
        assert (rise - fixed) / (C * V * 4) == pytest.approx(m.loss_buffers, abs=0.05), name


# ---- the plan against the step -------------------------------------------------------------------
@pytest.mark.parametrize("method, checkpointing", [("sft", False), ("gkd", False), ("rl", False), ("sft", True)])
def test_plan_matches_a_measured_cpu_step(method, checkpointing, tmp_path, sft_teacher_dir, monkeypatch):
    from distill.training.dryrun import estimate

    data = _uniform_data(tmp_path)
    teacher = None if method == "sft" else sft_teacher_dir
    cfg = _config(method, data, str(tmp_path / "run"), teacher, "cpu",
                     student="tiny-student" if method == "sft" else None)
    cfg = dataclasses.replace(cfg, model=dataclasses.replace(cfg.model, gradient_checkpointing=checkpointing))
    if method == "sft":  # the answer length of the run's own tokenizer (trained in setup)
        from distill.training import trainer

        probe_run = trainer.setup(dataclasses.replace(cfg, out=str(tmp_path / "probe")))
        answer = len(probe_run.examples[0].answer_ids)
        cfg = dataclasses.replace(cfg, data=dataclasses.replace(cfg.data, max_answer_tokens=answer))
    measured, run = _measure_step(cfg, monkeypatch)
    plan = estimate(cfg, world_size=1, prompt_tokens=_prompt_tokens(run), device="cpu",
                    vocab_size=run.student.config.vocab_size)
    lines = {k: v * GIB for k, v in plan["memory_gib"].items()}
    assert plan["precision"] == "fp32" and "cuda_context" not in lines
    assert plan["peak_phase"] == ("backward" if checkpointing else "train")  # ckpt: the recomputed block

    # what the run holds between steps, exactly
    held = measured["held"]
    _close(held["student"] + held["optimizer"], lines["student_master_adam"], "student weights + AdamW", 0.01)
    if teacher is not None:
        _close(held["teacher"], lines["teacher_bf16"], "teacher", 0.001)
    assert "infer" not in held and "rollout_inference_copy_bf16" not in lines  # fp32 on one process: none
    # components (with checkpointing the forward saves the block inputs only: the "activations" line)
    _close(measured["activations"], lines["activations"], "activations (one micro-batch)")
    _close(measured["loss"], lines["fused_loss"], "fused loss working set")
    if method != "sft":
        assert measured["kv"] and max(measured["kv"]) == pytest.approx(lines["rollout_kv_cache"], rel=1e-9)
        _close(sum(held.values()) + measured["generate"], plan["phase_gib"]["generate"] * GIB, "generate phase")
    else:
        assert not measured["kv"] and "rollout_kv_cache" not in lines
    # the peak
    _close(measured["peak"], plan["total_gib"] * GIB, "peak of the step")


def _small_student_dir(tmp_path, teacher_dir: str) -> str:
    """A ~100 M parameter student with the Qwen3-1.7B shape ratios and the teacher's tokenizer."""
    from distill.qwen3.model import CausalLM, Qwen3Config
    from distill.qwen3.tokenizer import load_tokenizer, save_tokenizer

    teacher_cfg = json.loads(open(os.path.join(teacher_dir, "config.json")).read())
    config = Qwen3Config(vocab_size=teacher_cfg["vocab_size"], hidden_size=1024, intermediate_size=3072,
                         num_hidden_layers=8, num_attention_heads=8, num_key_value_heads=4, head_dim=128,
                         tie_word_embeddings=True, max_window_layers=8, max_position_embeddings=4096)
    out = str(tmp_path / "student")
    CausalLM(config, seed=0).save_pretrained(out)
    save_tokenizer(load_tokenizer(teacher_dir), out)
    return out


@pytest.mark.gpu
@pytest.mark.parametrize("method", ["gkd", "rl"])
def test_plan_matches_max_memory_allocated_on_a_gpu(method, tmp_path, sft_teacher_dir, monkeypatch):
    """One GPU (autocast regime): the plan less the CUDA context against torch.cuda.max_memory_allocated."""
    import rollout
    from distill.training.dryrun import estimate

    data = _uniform_data(tmp_path)
    student = _small_student_dir(tmp_path, sft_teacher_dir)
    cfg = _config(method, data, str(tmp_path / "run"), sft_teacher_dir, "cuda", student=student)
    measured, run = _measure_step(cfg, monkeypatch, cuda=True)
    plan = estimate(cfg, world_size=1, prompt_tokens=_prompt_tokens(run), device="cuda")
    lines = {k: v * GIB for k, v in plan["memory_gib"].items()}
    assert plan["precision"] == "autocast"
    held = measured["held"]
    _close(held["student"] + held["optimizer"], lines["student_master_adam"], "student weights + AdamW", 0.01)
    _close(held["infer"], lines["rollout_inference_copy_bf16"], "inference copy", 0.01)
    _close(measured["activations"], lines["activations"], "activations (one micro-batch)")
    _close(measured["loss"], lines["fused_loss"], "fused loss working set")
    # CUDA graphs: the rollout's cache lives in the inference copy's GraphPool across steps
    pool = rollout.GraphPool.for_model(run.infer)
    kv = [c.k.nbytes + c.v.nbytes + c.key_valid.nbytes for c in (e.cache for e in pool.entries.values())]
    assert kv and max(kv) == pytest.approx(lines["rollout_kv_cache"], rel=1e-9)
    _close(measured["peak"], plan["total_gib"] * GIB - lines["cuda_context"], "peak of the step")
