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


# ---- train.cache_teacher_prompts: one prompt forward per example, kept for the run -------------------
def shared_rows(shared: int, seed=0):
    """``rows`` with the same ``shared`` ids in front of every prompt (a system prompt)."""
    prompts, completions = rows(seed)
    head = torch.randint(1, VOCAB, (shared,), generator=torch.Generator().manual_seed(seed + 100)).tolist()
    return [head + p for p in prompts], completions


def test_common_prefix():
    assert teacher_prompts.common_prefix([[1, 2, 3, 4], [1, 2, 3, 5, 6], [1, 2, 3, 4, 7]]) == (1, 2, 3)
    assert teacher_prompts.common_prefix([[1, 2, 3], [1, 2, 3, 4]]) == (1, 2)  # the shortest keeps a token
    assert teacher_prompts.common_prefix([[4, 5]]) == (4,)
    assert teacher_prompts.common_prefix([[1, 2], [3, 2]]) == () == teacher_prompts.common_prefix([])


@pytest.mark.parametrize("kv,shared", [(1, 0), (2, 0), (2, 24)])
def test_the_cached_prompts_then_completions_equal_the_full_forward_where_a_loss_reads(kv, shared):
    teacher = CausalLM(tiny_qwen3_config(VOCAB, kv=kv), seed=3).eval()
    prompts, completions = shared_rows(shared)
    tokens, attn, comp = collate(prompts, completions, 0)
    read = comp[:, 1:]  # the positions a teacher's loss reads: the last prompt token's and the completion's but last
    prefix = teacher_prompts.common_prefix(prompts)
    assert len(prefix) >= shared
    cache = teacher_prompts.PromptCache(teacher, 0, prefix)
    with torch.no_grad():
        ref = teacher.hidden_states(tokens, attn)[:, :-1]  # (B, T-1, K)
        scored = cache.scores([10, 11, 12, 13], prompts, max(map(len, completions)))
        got = teacher_prompts.hidden_states(teacher, scored, tokens, attn)[:, :-1]
    assert len(cache) == 4
    assert cache.nbytes() == teacher_prompts.cache_bytes(teacher, map(len, prompts), len(prefix))
    torch.testing.assert_close(got[read], ref[read], atol=1e-5, rtol=0)
    assert got[read].abs().max() > 0.1
    assert not got[~attn[:, :-1]].any()  # pad positions are zeros


@pytest.mark.parametrize("shared", [0, 24])
def test_a_fill_is_deterministic_and_scores_compute_only_what_is_missing(shared, monkeypatch):
    teacher = CausalLM(tiny_qwen3_config(VOCAB), seed=3).eval()
    prompts, _ = shared_rows(shared)
    prefix = teacher_prompts.common_prefix(prompts)
    first, again, alone = (teacher_prompts.PromptCache(teacher, 0, prefix) for _ in range(3))
    for cache in (first, again):
        cache.fill(range(4), prompts)
    alone.fill(range(4), prompts, batch_size=1)
    for e in range(4):
        assert all(torch.equal(x, y) for x, y in zip(first._entries[e][1:], again._entries[e][1:]))
        for x, y in zip(first._entries[e][1:], alone._entries[e][1:]):  # a group's padding: rounding only
            torch.testing.assert_close(x, y, atol=1e-5, rtol=0)
    groups = []
    compute = teacher_prompts.PromptCache._compute
    monkeypatch.setattr(teacher_prompts.PromptCache, "_compute",
                        lambda self, g: groups.append([e for e, _ in g]) or compute(self, g))
    scored = first.scores([3, 1], [prompts[3], prompts[1]], 4)  # all there: nothing computed
    assert groups == [] and len(first) == 4
    n3 = len(prompts[3]) - len(prefix)
    assert torch.equal(scored.cache.k[:, 0, :, -4 - n3:-4], first._entries[3][1])
    assert torch.equal(scored.hidden[0, -1], first._entries[3][3])
    fresh = teacher_prompts.PromptCache(teacher, 0, prefix)
    fresh.scores([2, 0, 2], [prompts[2], prompts[0], prompts[2]], 4)  # the missing ones, once each, as one group
    assert groups == [[2, 0]] and len(fresh) == 2


def test_the_cache_refuses_an_example_that_comes_with_another_prompt():
    teacher = CausalLM(tiny_qwen3_config(VOCAB), seed=3).eval()
    prompts, _ = rows()
    cache = teacher_prompts.PromptCache(teacher, 0)
    cache.scores([5], [prompts[0]], 4)
    with pytest.raises(RuntimeError, match="example 5 came with another prompt than the one cached for it"):
        cache.scores([5], [prompts[1]], 4)
    with pytest.raises(ValueError, match="need as many examples as prompts"):
        cache.scores([1, 2], [prompts[0]], 4)
    prefixed = teacher_prompts.PromptCache(teacher, 0, prompts[0][:3])
    with pytest.raises(RuntimeError, match=r"the prompt of example 1 \(5 tokens\) does not begin with the cache's "
                                           "3-token prefix"):
        prefixed.scores([1], [prompts[1]], 4)


@pytest.mark.parametrize("method", ["gkd", "rl"])
def test_training_with_the_prompt_cache_matches_training_without_it(method, fixture_data_dir, sft_teacher_dir,
                                                                    tmp_path, monkeypatch):
    from distill.training.trainer import train

    groups, scored = [], []
    compute, scores = teacher_prompts.PromptCache._compute, teacher_prompts.PromptCache.scores
    monkeypatch.setattr(teacher_prompts.PromptCache, "_compute",
                        lambda self, g: groups.append([e for e, _ in g]) or compute(self, g))
    monkeypatch.setattr(teacher_prompts.PromptCache, "scores",
                        lambda self, e, p, room: scored.append(len(e)) or scores(self, e, p, room))
    history = {}
    for cached in (False, True):
        cfg = tiny_cfg(method, fixture_data_dir, str(tmp_path / f"{method}_{cached}"), teacher=sft_teacher_dir,
                       steps=4, cache_teacher_prompts=cached)
        history[cached] = train(cfg)
    assert groups == [list(range(16))]  # every training prompt once, when the run starts, in the file's order
    assert sum(scored) == 4 * cfg.train.batch_size  # every row of every step scored through the cache
    for a, b in zip(history[False], history[True]):
        assert math.isfinite(a["loss"])
        assert a["valid_tokens"] == b["valid_tokens"]  # the same rollouts
        assert abs(a["loss"] - b["loss"]) <= 1e-5 * abs(a["loss"]) + 1e-7, (a["loss"], b["loss"])


def test_the_prompt_cache_is_refused_with_a_sharded_teacher_and_beside_the_overlap(fixture_data_dir, sft_teacher_dir,
                                                                                   tmp_path, monkeypatch):
    from distill.training import distributed as dd
    from distill.training.trainer import setup

    cfg = tiny_cfg("gkd", fixture_data_dir, str(tmp_path / "run"), teacher=sft_teacher_dir,
                   cache_teacher_prompts=True)
    monkeypatch.setattr(dd, "setup", lambda *a, **k: dd.Dist(world_size=2))
    with pytest.raises(ValueError, match=r"cache_teacher_prompts=true needs an unsharded teacher: its teacher is "
                                         r"FSDP-sharded \(model.teacher_fsdp\)"):
        setup(dataclasses.replace(cfg, model=dataclasses.replace(cfg.model, teacher_fsdp=True)))
    both = dataclasses.replace(cfg, train=dataclasses.replace(cfg.train, overlap_teacher_prompts=True))
    with pytest.raises(ValueError, match="cache_teacher_prompts and train.overlap_teacher_prompts are both true"):
        setup(both)
    assert not (tmp_path / "run").exists()
