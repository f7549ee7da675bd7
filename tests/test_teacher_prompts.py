"""distill.training.teacher_prompts (``train.overlap_teacher_prompts``): the teacher's prompts scored in a
background thread, then only the completions, against a full teacher forward over the same rows."""
import dataclasses
import math

import pytest
import torch

from distill.qwen3.model import CausalLM
from distill.training import teacher_prompts
from distill.training.data import collate
from distill_helpers import tiny_cfg, tiny_qwen3_config

VOCAB = 96


def rows(seed=0):
    g = torch.Generator().manual_seed(seed)
    prompt_lens, completion_lens = [37, 5, 60, 21], [9, 14, 0, 1]  # one row without a completion
    prompts = [torch.randint(1, VOCAB, (n,), generator=g).tolist() for n in prompt_lens]
    completions = [torch.randint(1, VOCAB, (n,), generator=g).tolist() for n in completion_lens]
    return prompts, completions


@pytest.mark.parametrize("kv", [1, 2])
def test_prompts_then_completions_equal_the_full_forward(kv):
    teacher = CausalLM(tiny_qwen3_config(VOCAB, kv=kv), seed=3).eval()
    prompts, completions = rows()
    tokens, attn, _ = collate(prompts, completions, 0)
    with torch.no_grad():
        ref = teacher.hidden_states(tokens, attn)  # (B, T, K)
        scored = teacher_prompts.start(teacher, [prompts], [max(map(len, completions))], 0).result()[0]
        got = teacher_prompts.hidden_states(teacher, scored, tokens, attn)
    assert got.shape == ref.shape
    torch.testing.assert_close(got[attn], ref[attn], atol=1e-5, rtol=0)
    assert not got[~attn].any()  # pad positions are zeros
    assert got[attn].abs().max() > 0.1


def test_a_row_that_does_not_start_with_its_prompt_and_errors_in_the_thread():
    teacher = CausalLM(tiny_qwen3_config(VOCAB), seed=3).eval()
    prompts, completions = rows()
    tokens, attn, _ = collate(prompts, completions, 0)
    with torch.no_grad():
        scored = teacher_prompts.score_prompts(teacher, prompts, 16, 0)
        tokens[1, 2] = (tokens[1, 2] + 1) % VOCAB
        with pytest.raises(RuntimeError, match="row 1 of the micro-batch does not start with the prompt"):
            teacher_prompts.hidden_states(teacher, scored, tokens, attn)
    future = teacher_prompts.start(teacher, [[[VOCAB + 5] * 4]], [4], 0)  # an id outside the vocabulary
    with pytest.raises(IndexError, match="index out of range"):  # the thread's error, raised by result()
        future.result()


@pytest.mark.parametrize("method", ["gkd", "rl"])
def test_training_with_the_overlap_matches_training_without_it(method, fixture_data_dir, sft_teacher_dir, tmp_path,
                                                               monkeypatch):
    from distill.training.trainer import train

    calls = []
    scored = teacher_prompts.hidden_states
    monkeypatch.setattr(teacher_prompts, "hidden_states", lambda *a: calls.append(1) or scored(*a))
    before = torch.get_num_threads()
    history = {}
    for overlap in (False, True):
        cfg = tiny_cfg(method, fixture_data_dir, str(tmp_path / f"{method}_{overlap}"), teacher=sft_teacher_dir,
                       steps=2, overlap_teacher_prompts=overlap)
        if method == "gkd":
            cfg = dataclasses.replace(cfg, gkd=dataclasses.replace(cfg.gkd, lmbda=1.0))
        history[overlap] = train(cfg)
        assert len(calls) == (4 if overlap else 0)  # 2 steps x 2 micro-batches scored through the kept prompts
    assert torch.get_num_threads() == before
    for a, b in zip(history[False], history[True]):
        assert math.isfinite(a["loss"]) and a["on_policy"] == 1.0
        assert a["valid_tokens"] == b["valid_tokens"]  # the same rollouts
        assert abs(a["loss"] - b["loss"]) <= 1e-5 * abs(a["loss"]) + 1e-7, (a["loss"], b["loss"])


def test_the_overlap_is_refused_off_the_cpu_and_with_a_sharded_teacher(fixture_data_dir, sft_teacher_dir, tmp_path,
                                                                       monkeypatch):
    from distill.training import distributed as dd
    from distill.training.trainer import setup

    cfg = tiny_cfg("gkd", fixture_data_dir, str(tmp_path / "run"), teacher=sft_teacher_dir,
                   overlap_teacher_prompts=True)
    for dist, why in ((dd.Dist(device=torch.device("cuda")), "the run's device is cuda"),
                      (dd.Dist(world_size=2), r"its teacher is FSDP-sharded \(model.teacher_fsdp\)")):
        monkeypatch.setattr(dd, "setup", lambda *a, dist=dist, **k: dist)
        with pytest.raises(ValueError, match="overlap_teacher_prompts=true needs a CPU run with an unsharded "
                                             f"teacher: {why}"):
            setup(dataclasses.replace(cfg, model=dataclasses.replace(cfg.model, teacher_fsdp=True)))
    assert not (tmp_path / "run").exists()  # refused before the run directory is made
