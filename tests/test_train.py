"""train.py / distill.training.trainer end to end on the tiny preset (CPU, seconds).

Golden losses: tests/golden/{sft,gkd,rl}_tiny.txt hold the first steps' losses (``step value``).
Regenerate them after an intended change of the numerics with
    OMP_NUM_THREADS=1 python tests/test_train.py --regenerate-golden
"""
import dataclasses
import math
import os
import sys
import tempfile

import pytest
import torch

from distill_helpers import (
    reference_nll,
    sft_teacher_path,
    tiny_cfg,
    tiny_run_cfg,
    train_sft_teacher,
    train_tiny_run,
    write_fixture_data,
)

GOLDEN = os.path.join(os.path.dirname(os.path.abspath(__file__)), "golden")


@pytest.fixture(scope="module")
def run(tmp_path_factory, fixture_data_dir, sft_run_result, sft_teacher_dir):
    """``run(method, steps=4, model=None)``: a tiny run of ``steps`` steps with a checkpoint every 2
    steps (``distill_helpers.train_tiny_run``), a ``TinyRun`` (history, run dir), each distinct run
    trained once in this module; the 4-step sft run of tiny-teacher is the session's ``sft_run_result``."""
    runs = {("sft", 4, None): sft_run_result}

    def get(method: str, steps: int = 4, model: str | None = None):
        if (method, steps, model) not in runs:
            out = str(tmp_path_factory.mktemp(f"dd_{method}_"))
            runs[method, steps, model] = train_tiny_run(method, fixture_data_dir, out, steps=steps, model=model,
                                                        teacher=None if method == "sft" else sft_teacher_dir)
        return runs[method, steps, model]

    return get


def read_golden(name):
    with open(os.path.join(GOLDEN, name)) as f:
        return {int(s): float(v) for s, v in (line.split() for line in f if line.strip())}


@pytest.mark.parametrize("method", ["sft", "gkd", "rl"])
def test_golden_losses(run, method):
    history, _ = run(method)
    golden = read_golden(f"{method}_tiny.txt")
    assert sorted(golden) == [1, 2, 3, 4]
    for rec in history:
        assert math.isclose(rec["loss"], golden[rec["step"]], rel_tol=1e-4, abs_tol=1e-6), (rec["step"], rec["loss"])


def test_sft_loss_falls_and_metrics_are_logged(run):
    history, out = run("sft", steps=8, model="tiny-student")
    losses = [r["loss"] for r in history]
    assert losses[-1] < losses[0] - 1.0, losses
    lines = open(os.path.join(out, "metrics.jsonl")).read().splitlines()
    assert len(lines) == 8
    for key in ("loss", "kl_estimate", "on_policy", "tokens_per_s", "t_rollout", "t_teacher", "t_student",
                "t_optim", "lr", "grad_norm"):
        assert key in history[0]
    assert os.path.isfile(os.path.join(out, "epoch_2", "run_config.json"))  # 4 steps per epoch


def val_jsd(student_dir, teacher_dir, data):
    """Mean per-token JSD(beta=0.5) of student vs teacher on ``data``'s held-out answers."""
    import losses
    from distill.qwen3.model import CausalLM
    from distill.qwen3.tokenizer import load_tokenizer
    from distill.training.data import collate, load_examples

    tok = load_tokenizer(teacher_dir)
    exs = load_examples(os.path.join(data, "val.json"), tok, max_prompt_tokens=2048, max_answer_tokens=512)
    tokens, attn, comp = collate([list(e.prompt_ids) for e in exs], [list(e.answer_ids) for e in exs], 0)
    s, t = CausalLM.from_pretrained(student_dir), CausalLM.from_pretrained(teacher_dir)
    with torch.no_grad():
        return float(losses.fused_linear_jsd(s.hidden_states(tokens, attn)[:, :-1], s.lm_head_weight,
                                             t.hidden_states(tokens, attn)[:, :-1], t.lm_head_weight, comp[:, 1:]))


def test_gkd_lowers_held_out_jsd_and_logs_on_policy_quantities(run, fixture_data_dir, sft_teacher_dir):
    from distill.qwen3.model import CausalLM
    from distill.qwen3.tokenizer import load_tokenizer
    from distill.training.checkpoint import save_checkpoint
    from distill.training.config import RunConfig
    from distill.training.presets import model_preset

    history, out = run("gkd", steps=8)
    teacher = sft_teacher_dir
    init = os.path.join(out, "init")  # the same init the run started from
    vocab = CausalLM.from_pretrained(teacher).config.vocab_size
    student0 = CausalLM(model_preset("tiny-student", vocab), seed=0)
    save_checkpoint(init, model_state=student0.state_dict(), model_config=student0.config,
                    tokenizer=load_tokenizer(teacher), run_config=RunConfig())
    before = val_jsd(init, teacher, fixture_data_dir)
    after = val_jsd(os.path.join(out, "epoch_2"), teacher, fixture_data_dir)
    assert after < 0.8 * before, (before, after)
    on = [r for r in history if r["on_policy"] > 0]
    assert on and all(r["logprob_gap_mean"] < 1e-4 for r in on)  # sampler == trainer (fp32)
    assert all(0.0 <= r["on_policy"] <= 1.0 for r in history)


def test_checkpoint_loads_in_transformers_with_equal_logits(sft_teacher_dir):
    from transformers import AutoModelForCausalLM, AutoTokenizer

    from distill.qwen3.model import CausalLM

    path = sft_teacher_dir
    hf = AutoModelForCausalLM.from_pretrained(path, dtype=torch.float32).eval()
    ours = CausalLM.from_pretrained(path)
    tok = AutoTokenizer.from_pretrained(path)
    ids = tok("Trajectory:\n[(0.01,0.74), (0.03,1.58)]", return_tensors="pt")["input_ids"]
    with torch.no_grad():
        diff = (hf(ids).logits - ours(ids)).abs().max().item()
    assert diff < 1e-5, diff
    assert tok.apply_chat_template([{"role": "user", "content": "x"}], tokenize=False, add_generation_prompt=True) \
        == "<|im_start|>user\nx<|im_end|>\n<|im_start|>assistant\n"  # the tiny preset's qwen3_nothink


def test_resume_equals_uninterrupted(run, fixture_data_dir, sft_teacher_dir, tmp_path):
    from distill.training.trainer import train

    full, out = run("gkd")
    cfg = tiny_run_cfg("gkd", fixture_data_dir, str(tmp_path / "resume"), teacher=sft_teacher_dir, steps=4)
    resumed = train(cfg, resume=os.path.join(out, "step_2"))
    assert [r["step"] for r in resumed] == [3, 4]
    for a, b in zip(full[2:], resumed):
        assert a["loss"] == pytest.approx(b["loss"], rel=1e-6, abs=1e-9)
    from safetensors.torch import load_file
    pa, pb = (load_file(os.path.join(d, "epoch_1", "model.safetensors")) for d in (out, cfg.out))
    assert max((pa[k] - pb[k]).abs().max().item() for k in pa) < 1e-6
    assert train(cfg, resume=cfg.out) == []  # a run directory resumes from its latest checkpoint: step 4, done
    bad = dataclasses.replace(cfg, train=dataclasses.replace(cfg.train, lr=0.5))
    with pytest.raises(ValueError, match=r"another config \(fields \['train.lr'\]"):
        train(bad, resume=os.path.join(out, "step_2"))


def test_clear_errors(tmp_path, capsys, fixture_data_dir, sft_teacher_dir):
    from distill.training.trainer import train

    data = fixture_data_dir
    with pytest.raises(ValueError, match="not a model directory"):
        train(tiny_cfg("gkd", data, str(tmp_path / "a"), teacher=str(tmp_path)))
    with pytest.raises(ValueError, match="needs a teacher"):
        train(tiny_cfg("rl", data, str(tmp_path / "b")))
    # a student whose tokenizer differs from the teacher's
    other = str(tmp_path / "other")
    other_cfg = tiny_cfg("sft", data, other, model="tiny-student", steps=1)
    train(dataclasses.replace(other_cfg, data=dataclasses.replace(other_cfg.data, tokenizer_vocab_size=300)))
    with pytest.raises(ValueError, match="tokenizers differ"):
        train(tiny_cfg("gkd", data, str(tmp_path / "c"), model=os.path.join(other, "step_1"),
                       teacher=sft_teacher_dir))
    # same tokenizer, different vocab_size
    from distill.qwen3.model import CausalLM
    from distill.qwen3.tokenizer import load_tokenizer
    from distill.training.checkpoint import save_checkpoint
    from distill.training.config import RunConfig
    from distill.training.presets import model_preset

    vocab = CausalLM.from_pretrained(sft_teacher_dir).config.vocab_size
    wide = CausalLM(model_preset("tiny-student", vocab + 64), seed=0)
    save_checkpoint(str(tmp_path / "wide"), model_state=wide.state_dict(), model_config=wide.config,
                    tokenizer=load_tokenizer(sft_teacher_dir), run_config=RunConfig())
    with pytest.raises(ValueError, match="vocabularies differ"):
        train(tiny_cfg("rl", data, str(tmp_path / "f"), model=str(tmp_path / "wide"), teacher=sft_teacher_dir))

    import train as train_script

    for argv, match in [(["--method", "dpo"], "unknown method 'dpo'"),
                        (["--method", "sft", "--train.lrr=1"], "train.lrr"),
                        (["--method", "sft", "--config", "huge"], "unknown config preset")]:
        with pytest.raises(SystemExit):
            train_script.parse_args(argv + ["--data", data, "--model", "tiny-student", "--out", str(tmp_path / "d")])
        assert match in capsys.readouterr().err


def _params(path):
    from safetensors.torch import load_file
    return load_file(os.path.join(path, "model.safetensors"))


def test_global_token_normalisation_does_not_depend_on_the_split(fixture_data_dir, tmp_path):
    """Same global batch, micro-batch 1 x 4 vs 2 x 2: equal under global normalisation, not under legacy."""
    from distill.training.trainer import train

    outs = {}
    for norm in ("global", "legacy"):
        for micro in (1, 2):
            out = str(tmp_path / f"split_{norm}{micro}")
            # eps 1e-6: see tests/test_distributed.py (Adam amplifies summation-order rounding at eps 1e-8)
            train(tiny_cfg("sft", fixture_data_dir, out, model="tiny-student", steps=2, micro_batch_size=micro,
                           lr=5e-4, loss_norm=norm, eps=1e-6))
            outs[norm, micro] = _params(os.path.join(out, "step_2"))
    diff = {n: max((outs[n, 1][k] - outs[n, 2][k]).abs().max().item() for k in outs[n, 1])
            for n in ("global", "legacy")}
    assert diff["global"] < 1e-6 and diff["legacy"] > 1e-5, diff


def test_seq_kd_and_fraction_mixing_run(fixture_data_dir, sft_teacher_dir, tmp_path):
    from distill.training.trainer import train

    cfg = tiny_cfg("gkd", fixture_data_dir, str(tmp_path / "seqkd"), teacher=sft_teacher_dir, steps=2)
    cfg = dataclasses.replace(cfg, gkd=dataclasses.replace(cfg.gkd, seq_kd=True, mixing="fraction", lmbda=0.25,
                                                           beta=1.0))
    history = train(cfg)
    assert [r["on_policy"] for r in history] == [0.25, 0.25]
    # off-policy rows are teacher samples of at most max_new_tokens: far fewer tokens than the answers
    assert all(r["valid_tokens"] <= 4 * 12 for r in history)
    assert all(math.isfinite(r["loss"]) and r["loss"] >= 0 for r in history)


@pytest.mark.gpu
def test_bf16_mixed_precision_gkd_step_on_gpu(run, fixture_data_dir, sft_teacher_dir, tmp_path):
    from distill.training.trainer import train

    out = str(tmp_path / "gpu")
    cfg = tiny_cfg("gkd", fixture_data_dir, out, teacher=sft_teacher_dir, steps=2)
    cfg = dataclasses.replace(cfg, model=dataclasses.replace(cfg.model, precision="auto", device="cuda"))
    history = train(cfg)
    cpu, _ = run("gkd")
    for a, b in zip(history, cpu):
        assert math.isfinite(a["loss"]) and abs(a["loss"] - b["loss"]) < 0.5 * abs(b["loss"]) + 0.01
    p = _params(os.path.join(out, "step_2"))
    assert all(v.dtype == torch.float32 for v in p.values())  # fp32 master weights


@pytest.mark.parametrize("completion_only,norm", [(True, "global"), (False, "global"), (True, "sequence")])
def test_sft_loss_is_the_mean_over_the_supervised_tokens(completion_only, norm, fixture_data_dir, sft_teacher_dir,
                                                         tmp_path):
    """The first step's logged loss against a float64 reference from the starting weights: the
    answer's tokens (completion_only_loss, the default) or every token after the first (False);
    their mean over the batch (loss_norm=global) or each sequence's mean, averaged (sequence)."""
    from distill.qwen3.model import CausalLM
    from distill.qwen3.tokenizer import load_tokenizer
    from distill.training.data import load_examples
    from distill.training.trainer import train

    start, data = sft_teacher_dir, fixture_data_dir
    cfg = tiny_cfg("sft", data, str(tmp_path / "lm"), model=start, steps=1, completion_only_loss=completion_only,
                   loss_norm=norm)
    cfg = dataclasses.replace(cfg, data=dataclasses.replace(cfg.data, shuffle=False))
    logged = train(cfg)[0]["loss"]

    model = CausalLM.from_pretrained(start).double()
    tok = load_tokenizer(start)
    examples = load_examples(os.path.join(data, "train.json"), tok, max_prompt_tokens=2048, max_answer_tokens=512)
    total, count, seq_means = 0.0, 0, []
    for ex in examples[:cfg.train.batch_size]:  # unshuffled: step 0 is the first batch
        nll = reference_nll(model, ex)
        first = len(ex.prompt_ids) - 1 if completion_only else 0  # position predicting the first supervised token
        total += float(nll[first:].sum())
        count += nll[first:].numel()
        seq_means.append(float(nll[first:].mean()))
    expected = total / count if norm == "global" else sum(seq_means) / len(seq_means)
    assert math.isclose(logged, expected, rel_tol=1e-5), (logged, expected)


def test_completion_only_loss_false_is_an_sft_option(tmp_path, fixture_data_dir, sft_teacher_dir):
    from distill.training.trainer import train

    cfg = tiny_cfg("gkd", fixture_data_dir, str(tmp_path / "a"), teacher=sft_teacher_dir, completion_only_loss=False)
    with pytest.raises(ValueError, match="completion_only_loss=false is an sft option"):
        train(cfg)



def test_rollouts_pass_the_resolved_cuda_graph_setting(monkeypatch, fixture_data_dir, sft_teacher_dir, tmp_path):
    """sampling.cuda_graph (None: on for CUDA) reaches every rollout.generate call of the trainer,
    resolved for the run's device: off on the CPU, so CPU runs are unchanged."""
    import rollout
    from distill.training.config import SamplingConfig
    from distill.training.trainer import train

    assert SamplingConfig().cuda_graph is None
    real, calls = rollout.generate, []

    def recording(model, prompts, **kw):
        calls.append(kw["cuda_graph"])
        return real(model, prompts, **{**kw, "cuda_graph": False})

    monkeypatch.setattr(rollout, "generate", recording)
    cfg = tiny_cfg("gkd", fixture_data_dir, str(tmp_path / "a"), teacher=sft_teacher_dir, steps=1)
    cfg = dataclasses.replace(cfg, gkd=dataclasses.replace(cfg.gkd, seq_kd=True, mixing="fraction"))
    train(cfg)
    assert len(calls) == 2 and all(c is False for c in calls)  # the student's and the teacher's (seq_kd)
    calls.clear()
    monkeypatch.setattr(rollout, "resolve_cuda_graph", lambda flag, device: ("resolved", flag, device.type))
    train(dataclasses.replace(cfg, out=str(tmp_path / "b"), sampling=dataclasses.replace(cfg.sampling,
                                                                                        cuda_graph=False)))
    assert calls == [("resolved", False, "cpu")] * 2
    bad = dataclasses.replace(cfg, out=str(tmp_path / "c"), sampling=dataclasses.replace(cfg.sampling, cuda_graph=True))
    with pytest.raises(ValueError, match="sampling.cuda_graph=true needs a CUDA device"):
        train(bad)


def test_inference_copy_only_when_the_method_samples(monkeypatch, fixture_data_dir, sft_teacher_dir, tmp_path):
    """The student's bf16 / FSDP inference copy is built for gkd and rl, never for sft (mixed
    precision is faked on the CPU: setup only, no step runs)."""
    from distill.training import trainer

    monkeypatch.setattr(trainer, "compute_dtype", lambda cfg, device: torch.bfloat16)
    for method, sampled in (("sft", False), ("gkd", True), ("rl", True)):
        cfg = tiny_cfg(method, fixture_data_dir, str(tmp_path / method), teacher=sft_teacher_dir)
        run = trainer.setup(cfg)
        assert (run.infer is not None) == sampled, method
        if sampled:
            assert next(run.infer.parameters()).dtype == torch.bfloat16 and not run.infer.training
        assert next(run.student.parameters()).dtype == torch.float32


def test_setup_seeds_the_global_rngs(fixture_data_dir, tmp_path):
    """Python's and numpy's global RNGs start from the run's seed, as torch's does (what rng_<rank>.pt then
    saves); setup draws from neither."""
    import random

    import numpy as np

    from distill.training import trainer

    cfg = dataclasses.replace(tiny_cfg("sft", fixture_data_dir, str(tmp_path / "r")), seed=12345)
    run = trainer.setup(cfg)
    try:
        assert random.random() == random.Random(12345).random()
        assert np.random.rand() == np.random.RandomState(12345).rand()
    finally:
        if run.lock is not None:
            run.lock.release()


def test_evaluate_passes_cuda_graph(monkeypatch, sft_teacher_dir, synthetic_data_dir, tmp_path):
    """distill.evaluation.evaluate: generate_answers resolves cuda_graph (None: on for a CUDA model) for
    rollout.generate; evaluate_checkpoint and main hand theirs down unchanged."""
    import rollout
    from distill.evaluation import evaluate
    from distill.qwen3.model import CausalLM
    from distill.qwen3.tokenizer import load_tokenizer

    real, calls = rollout.generate, []

    def recording(model, prompts, **kw):
        calls.append(kw["cuda_graph"])
        return real(model, prompts, **{**kw, "cuda_graph": False})

    monkeypatch.setattr(rollout, "generate", recording)
    model, tok = CausalLM.from_pretrained(sft_teacher_dir).eval(), load_tokenizer(sft_teacher_dir)
    prompts = ["a short prompt", "another prompt, a little longer", "third"]
    answers = evaluate.generate_answers(model, tok, prompts, max_new_tokens=3, batch_size=2, progress=False)
    assert len(answers) == 3 and calls == [False, False]  # None on the CPU: off, for every batch
    calls.clear()
    monkeypatch.setattr(rollout, "resolve_cuda_graph", lambda flag, device: ("resolved", flag, device.type))
    evaluate.generate_answers(model, tok, prompts[:1], max_new_tokens=2, progress=False, cuda_graph=True)
    assert calls == [("resolved", True, "cpu")]

    seen = []

    def fake_answers(model, tokenizer, prompts, **kw):
        seen.append(kw["cuda_graph"])
        return ["no trajectory"] * len(prompts)

    monkeypatch.setattr(evaluate, "generate_answers", fake_answers)
    flag = object()
    evaluate.main(checkpoint=sft_teacher_dir, data=synthetic_data_dir, out=str(tmp_path / "e1"), limit=2,
                  cuda_graph=flag)
    evaluate.evaluate_checkpoint(sft_teacher_dir, synthetic_data_dir, "val", tmp_path / "e2", limit=2,
                                 progress=False)
    assert seen[0] is flag and seen[1] is None


class _EagerGraphStep:
    """The capturing class of rollout.sampler, run eagerly on the CPU (as tests/test_rollout.py's EagerStep)."""

    device_types = ("cpu",)

    def __init__(self, model, cache, batch_size, device):
        import weakref

        self.model, self.cache = weakref.ref(model), cache

    def __call__(self, tok, pos):
        self.cache.static_begin()
        logits = self.model().forward_cached(tok[:, None], pos, self.cache)[:, -1].float()  # (B, V)
        self.cache.static_end()
        return logits


def _graph_keys(run, steps):
    """The (batch size, cache bucket) of each step's student rollout on this rank."""
    import rollout

    keys = set()
    for step in range(steps):
        rows = [r for mb in run.batcher.rank_micro_batches(step) for r in mb if r.on_policy]
        longest = max(len(run.examples[r.example].prompt_ids) for r in rows)
        keys.add((len(rows), rollout.cache_bucket(longest + run.cfg.sampling.max_new_tokens)))
    return keys


def test_rollout_graphs_persist_across_steps_with_in_place_weight_copies(monkeypatch, fixture_data_dir,
                                                                        sft_teacher_dir, tmp_path):
    """The trainer's pooled rollouts on the CPU (mixed precision and the capture faked): each step
    copies the new weights INTO the inference copy, so its pool keeps every graph; each (batch,
    bucket) is captured once over 3 steps."""
    import rollout
    import rollout.sampler
    from distill.training import trainer

    monkeypatch.setattr(rollout.sampler, "_GraphStep", _EagerGraphStep)
    monkeypatch.setattr(rollout, "resolve_cuda_graph", lambda flag, device: True)
    monkeypatch.setattr(trainer, "compute_dtype", lambda cfg, device: torch.bfloat16)
    run = trainer.setup(tiny_cfg("rl", fixture_data_dir, str(tmp_path / "g"), teacher=sft_teacher_dir, steps=3))
    ptrs = [p.data_ptr() for p in run.infer.parameters()]
    keys = _graph_keys(run, 3)
    records = [trainer.train_step(run, step) for step in range(3)]
    pool = rollout.GraphPool.for_model(run.infer)
    assert pool.captures == len(keys) < 3 and set(pool.entries) == keys, (pool.captures, keys)
    assert [p.data_ptr() for p in run.infer.parameters()] == ptrs
    assert all(math.isfinite(r["loss"]) for r in records)

@pytest.mark.gpu
def test_gpu_rollouts_keep_their_graphs_across_steps(fixture_data_dir, sft_teacher_dir, tmp_path):
    """On CUDA (sampling.cuda_graph unset: on) the bf16 inference copy's graphs survive the weight
    copies of later steps: each (batch, bucket) is captured once, the copy's storage never moves."""
    import rollout
    from distill.training import trainer

    cfg = tiny_cfg("rl", fixture_data_dir, str(tmp_path / "g"), teacher=sft_teacher_dir, steps=3)
    cfg = dataclasses.replace(cfg, model=dataclasses.replace(cfg.model, precision="auto", device="cuda"))
    run = trainer.setup(cfg)
    assert run.infer is not None and next(run.infer.parameters()).dtype == torch.bfloat16
    ptrs = [p.data_ptr() for p in run.infer.parameters()]
    keys = _graph_keys(run, 3)
    records = [trainer.train_step(run, step) for step in range(3)]
    pool = rollout.GraphPool.for_model(run.infer)
    assert pool.captures == len(keys) and set(pool.entries) == keys, (pool.captures, list(pool.entries), keys)
    assert [p.data_ptr() for p in run.infer.parameters()] == ptrs
    assert all(math.isfinite(r["loss"]) for r in records)

def regenerate_golden():
    """The runs of ``test_golden_losses`` outside pytest: the same data (``write_fixture_data``), the same
    4-step SFT teacher run (the sft golden) and the GKD / RL runs from its epoch_1 checkpoint."""
    base = tempfile.mkdtemp(prefix="dd_golden_")
    data = write_fixture_data(os.path.join(base, "data"))
    runs = {"sft": train_sft_teacher(data, os.path.join(base, "sft"))}
    teacher = sft_teacher_path(runs["sft"].out)
    for method in ("gkd", "rl"):
        runs[method] = train_tiny_run(method, data, os.path.join(base, method), teacher=teacher)
    os.makedirs(GOLDEN, exist_ok=True)
    for method in ("sft", "gkd", "rl"):
        history = runs[method].history
        with open(os.path.join(GOLDEN, f"{method}_tiny.txt"), "w") as f:
            f.writelines(f"{r['step']} {r['loss']:.8g}\n" for r in history)
        print(method, [round(r["loss"], 6) for r in history])


if __name__ == "__main__":
    if sys.argv[1:] == ["--regenerate-golden"]:
        regenerate_golden()
    else:
        raise SystemExit(__doc__)
