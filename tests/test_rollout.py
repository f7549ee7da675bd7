"""rollout.generate: HF greedy parity (S1), batch invariance (S4), teacher-forced logprobs (S6),
EOS/masks, seeding, and the sampling distributions (exact enumeration + chi-square on fakes)."""
import ast
import dataclasses
import math
import pathlib

import pytest
import torch

import rollout
from distill.qwen3.model import CausalLM
from distill_helpers import tiny_qwen3_config
from rollout import KVCache, generate

VOCAB = 384


def tiny_model(seed=0, tied=True, kv=2):
    cfg = tiny_qwen3_config(VOCAB, tied=tied, kv=kv, intermediate_size=96, initializer_range=0.2)
    return CausalLM(cfg, seed=seed).eval()


def ragged_prompts(n=8, lo=16, hi=96, seed=0, vocab=VOCAB):
    g = torch.Generator().manual_seed(seed)
    lens = torch.randint(lo, hi + 1, (n,), generator=g).tolist()
    lens[0], lens[-1] = lo, hi
    return [torch.randint(0, vocab, (n_,), generator=g).tolist() for n_ in lens]


def teacher_forced_logits(model, r):
    with torch.no_grad():
        logits = model(r.tokens, attention_mask=r.attention_mask).float()  # (B, T, V)
    return logits[:, :-1], r.tokens[:, 1:], r.completion_mask[:, 1:]  # row t predicts token t+1


def test_greedy_matches_hf_generate(tmp_path):
    transformers = pytest.importorskip("transformers")
    model = tiny_model(seed=1, tied=False)
    model.save_pretrained(tmp_path)
    hf = transformers.AutoModelForCausalLM.from_pretrained(tmp_path, dtype=torch.float32,
                                                           attn_implementation="eager").eval()
    prompts = ragged_prompts(seed=1)
    r = generate(model, prompts, max_new_tokens=64, temperature=0, pad_token_id=0)
    P = max(map(len, prompts))
    ids = torch.zeros(len(prompts), P, dtype=torch.long)
    mask = torch.zeros_like(ids)
    for i, p in enumerate(prompts):
        ids[i, P - len(p):], mask[i, P - len(p):] = torch.tensor(p), 1
    with torch.no_grad():
        ref = hf.generate(ids, attention_mask=mask, max_new_tokens=64, min_new_tokens=64, do_sample=False,
                          eos_token_id=None, pad_token_id=0, top_k=None, top_p=None, temperature=None)
    assert r.tokens.shape == ref.shape == (8, P + 64)
    assert torch.equal(r.tokens, ref)
    assert torch.equal(r.prompt_mask[:, :P], mask.bool()) and not r.prompt_mask[:, P:].any()
    assert r.completion_mask[:, P:].all() and not r.completion_mask[:, :P].any()
    assert [len(c) for c in r.completions] == [64] * 8 and not r.finished.any()


@pytest.mark.parametrize("kv", [1, 2, 4])
def test_batch_invariance(kv):
    model = tiny_model(seed=2, kv=kv)
    prompts = ragged_prompts(n=4, lo=5, hi=40, seed=2)
    batch = generate(model, prompts, max_new_tokens=24, temperature=0)
    for b, p in enumerate(prompts):
        alone = generate(model, [p], max_new_tokens=24, temperature=0)
        assert batch.completions[b] == alone.completions[0]
        torch.testing.assert_close(batch.logprobs[b, -24:], alone.logprobs[0, -24:], atol=1e-4, rtol=0)


@pytest.mark.parametrize("temperature,top_k,top_p", [(1.0, 0, 1.0), (0.7, 0, 1.0), (1.3, 20, 0.9), (0.0, 0, 1.0)])
def test_logprobs_match_teacher_forced(temperature, top_k, top_p):
    model = tiny_model(seed=3)
    r = generate(model, ragged_prompts(n=5, lo=3, hi=30, seed=3), max_new_tokens=20, temperature=temperature,
                 top_k=top_k, top_p=top_p, eos_token_ids=(7, 11), seed=0)
    logits, targets, cmask = teacher_forced_logits(model, r)
    if temperature == 0:
        ref_logp = torch.log_softmax(logits.double(), -1)
        assert torch.equal(logits.argmax(-1)[cmask], targets[cmask])  # greedy = argmax everywhere
    elif top_k == 0 and top_p == 1.0:
        ref_logp = torch.log_softmax(logits.double() / temperature, -1)  # independent reference
    else:
        ref_logp = rollout.sampling_logprobs(logits.reshape(-1, VOCAB), temperature, top_k, top_p).view_as(logits)
    ref = ref_logp.gather(-1, targets[..., None])[..., 0].float()
    got = r.logprobs[:, 1:]
    torch.testing.assert_close(got[cmask], ref[cmask], atol=1e-4, rtol=0)
    assert torch.isfinite(got).all() and (got[~cmask] == 0).all()


class CounterModel(torch.nn.Module):
    """Fake model honouring the forward contract: the next token is (last token + 1) % V with
    fixed logits (margin 4), so every completion is predictable."""

    def __init__(self, vocab=16):
        super().__init__()
        self.vocab = vocab
        self.dummy = torch.nn.Parameter(torch.zeros(()))

    def kv_layout(self):
        return 1, 1, 1

    def forward_cached(self, input_ids, position_ids, cache, last_only=False):
        B, t = input_ids.shape
        kv = torch.zeros(B, 1, t, 1)
        keys, _, mask = cache.update(0, kv, kv)
        assert mask.shape == (B, 1, t, keys.shape[2]) and mask.dtype == torch.bool
        if last_only:
            input_ids = input_ids[:, -1:]
        return 4.0 * torch.nn.functional.one_hot((input_ids + 1) % self.vocab, self.vocab).float()


def test_eos_masks_and_lengths():
    model = CounterModel(16)
    prompts = [[1, 2], [8], [3, 4, 5, 12], [14]]
    r = generate(model, prompts, max_new_tokens=6, temperature=0, eos_token_ids=(5, 9, 15), pad_token_id=0,
                 stop_check_interval=1)
    # row 0: 3,4,5(EOS); row 1: 9(EOS); row 2: 13,14,15(EOS); row 3: 15(EOS) -> longest 3, trimmed
    assert r.completions == [[3, 4, 5], [9], [13, 14, 15], [15]]
    assert r.tokens.shape == (4, 4 + 3)
    assert r.tokens[1].tolist() == [0, 0, 0, 8, 9, 0, 0]
    assert r.completion_mask.tolist()[1] == [False] * 4 + [True, False, False]
    assert r.prompt_mask.sum(1).tolist() == [2, 1, 4, 1]
    assert r.completion_lengths.tolist() == [3, 1, 3, 1] and r.finished.all()
    expected_lp = math.log(math.exp(4) / (math.exp(4) + 15))
    torch.testing.assert_close(r.logprobs[r.completion_mask], torch.full((8,), expected_lp))
    assert (r.logprobs[~r.completion_mask] == 0).all()
    assert not (r.prompt_mask & r.completion_mask).any()


def test_rows_that_never_stop_and_periodic_check():
    model = CounterModel(16)
    r = generate(model, [[1], [6]], max_new_tokens=10, temperature=0, eos_token_ids=(3,), stop_check_interval=4)
    assert r.completions[0] == [2, 3]  # stops at its EOS
    assert r.completions[1] == [7, 8, 9, 10, 11, 12, 13, 14, 15, 0]  # max_new_tokens, fully supervised
    assert r.finished.tolist() == [True, False] and r.tokens.shape == (2, 11)
    assert r.tokens[0, 3:].eq(0).all() and not r.completion_mask[0, 3:].any()
    # all rows stop early: the loop exits at the next check and trailing pad columns are trimmed
    r2 = generate(model, [[1], [2]], max_new_tokens=50, temperature=0, eos_token_ids=(3, 4), stop_check_interval=4)
    assert r2.completions == [[2, 3], [3]] and r2.tokens.shape == (2, 3)


def test_seed_reproduces_and_differs():
    model = tiny_model(seed=4)
    prompts = ragged_prompts(n=3, lo=4, hi=12, seed=4)
    a = generate(model, prompts, max_new_tokens=16, seed=123)
    b = generate(model, prompts, max_new_tokens=16, seed=123)
    c = generate(model, prompts, max_new_tokens=16, seed=124)
    assert torch.equal(a.tokens, b.tokens) and torch.equal(a.logprobs, b.logprobs)
    assert not torch.equal(a.tokens, c.tokens)


class FixedLogits(torch.nn.Module):
    """Fake model: the same logits at every position, whatever the context."""

    def __init__(self, logits):
        super().__init__()
        self.register_buffer("logits", torch.as_tensor(logits, dtype=torch.float32))
        self.dummy = torch.nn.Parameter(torch.zeros(()))

    def kv_layout(self):
        return 1, 1, 1

    def forward_cached(self, input_ids, position_ids, cache, last_only=False):
        B, t = input_ids.shape
        return self.logits.expand(B, 1 if last_only else t, -1)


LOGITS = [2.0, 1.5, 0.3, -0.2, 1.0, -1.5]


def _expected(temperature, top_k, top_p):
    """Hand enumeration of the sampling distribution for LOGITS (plain Python, float64)."""
    x = [v / temperature for v in LOGITS]
    order = sorted(range(len(x)), key=lambda i: -x[i])
    keep = set(order[:top_k]) if top_k else set(order)
    z = sum(math.exp(x[i]) for i in keep)
    p = {i: math.exp(x[i]) / z for i in keep}
    nucleus, mass = set(), 0.0
    for i in [j for j in order if j in keep]:
        if mass >= top_p:
            break
        nucleus.add(i)
        mass += p[i]
    z2 = sum(p[i] for i in nucleus)
    return [p[i] / z2 if i in nucleus else 0.0 for i in range(len(x))]


@pytest.mark.parametrize("temperature,top_k,top_p", [(1.0, 0, 1.0), (0.5, 0, 1.0), (2.0, 0, 1.0),
                                                     (1.0, 3, 1.0), (1.0, 0, 0.7), (1.5, 4, 0.8)])
def test_sampling_distribution(temperature, top_k, top_p):
    expected = torch.tensor(_expected(temperature, top_k, top_p), dtype=torch.float64)
    rows = 3000
    r = generate(FixedLogits(LOGITS), [[0]] * rows, max_new_tokens=2, temperature=temperature, top_k=top_k,
                 top_p=top_p, seed=7)
    toks = r.tokens[:, 1:].reshape(-1)
    counts = torch.bincount(toks, minlength=len(LOGITS)).double()
    n = counts.sum()
    support = expected > 0
    assert (counts[~support] == 0).all(), "sampled a token outside the top-k/top-p support"
    chi2 = (((counts - n * expected) ** 2)[support] / (n * expected[support])).sum().item()
    df = int(support.sum()) - 1
    assert chi2 < {1: 10.8, 2: 13.8, 3: 16.3, 4: 18.5, 5: 20.5}.get(df, 0.0) or df == 0, (chi2, df)
    # recorded log-probs are log q exactly
    torch.testing.assert_close(r.logprobs[:, 1:].reshape(-1).double(), expected.log()[toks], atol=1e-5, rtol=0)


def test_kv_cache_mask_rule():
    cache = KVCache(1, 2, 6, 1, 2, dtype=torch.float32, device="cpu")
    valid = torch.tensor([[False, True, True], [True, True, True]])
    cache.open(valid)
    m = cache._mask[:, 0]
    assert m.shape == (2, 3, 3)
    ref = torch.tensor([[[1, 0, 0], [0, 1, 0], [0, 1, 1]], [[1, 0, 0], [1, 1, 0], [1, 1, 1]]], dtype=torch.bool)
    assert torch.equal(m, ref)
    k = torch.randn(2, 1, 3, 2)
    keys, _, _ = cache.update(0, k, k)
    assert torch.equal(keys, k)
    cache.open(torch.ones(2, 1, dtype=torch.bool))
    assert cache._mask.shape == (2, 1, 1, 4) and cache._mask[0, 0, 0].tolist() == [False, True, True, True]
    with pytest.raises(ValueError, match="overflow"):
        cache.open(torch.ones(2, 3, dtype=torch.bool))


def test_bad_arguments():
    model = CounterModel()
    with pytest.raises(ValueError, match="prompts\\[1\\] is empty"):
        generate(model, [[1], []], max_new_tokens=2)
    with pytest.raises(ValueError, match="max_new_tokens"):
        generate(model, [[1]], max_new_tokens=0)
    with pytest.raises(ValueError, match="temperature"):
        generate(model, [[1]], max_new_tokens=2, temperature=-1)
    with pytest.raises(ValueError, match="top_p"):
        generate(model, [[1]], max_new_tokens=2, top_p=0)
    with pytest.raises(ValueError, match="cuda_graph"):
        generate(model, [[1]], max_new_tokens=2, cuda_graph=True, device="cpu")


def test_rollout_is_frozen_and_does_not_import_distill():
    r = generate(CounterModel(), [[1]], max_new_tokens=2, temperature=0)
    with pytest.raises(Exception):
        r.tokens = None
    assert r.tokens.dtype == torch.long and r.logprobs.dtype == torch.float32
    for path in pathlib.Path(rollout.__file__).parent.glob("*.py"):  # imports point one way
        for node in ast.walk(ast.parse(path.read_text())):
            names = ([a.name for a in node.names] if isinstance(node, ast.Import)
                     else [node.module or ""] if isinstance(node, ast.ImportFrom) else [])
            assert not any(n.split(".")[0] in ("distill", "planning_eval", "transformers") for n in names), path


@pytest.mark.gpu
@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16])
def test_cuda_graph_decode_matches_eager(dtype):
    """Greedy graph decoding equals eager decoding, for whichever SDPA kernel the node picks. fp32 runs on the
    efficient or math kernel (flash and cuDNN take no fp32): the same tokens, log-probs within 1e-4. In bf16 the
    eager step attends over the filled slots and the graph step over all its static slots (the rest masked to
    zero weight); a kernel (flash, efficient, cuDNN, math) may split the key axis differently at the two lengths,
    so the logits differ by bf16 rounding, far inside 5e-2. Greedy tokens can then part only where two tokens
    tie within that rounding: each row must agree up to its first differing token, and there the two chosen
    tokens' log-probs (each the maximum of its own run) must be within the tolerance; most tokens agree."""
    model = tiny_model(seed=5).to(device="cuda", dtype=dtype)
    prompts = ragged_prompts(n=4, lo=5, hi=40, seed=5)
    eager = generate(model, prompts, max_new_tokens=32, temperature=0)
    graph = generate(model, prompts, max_new_tokens=32, temperature=0, cuda_graph=True)
    atol = 1e-4 if dtype == torch.float32 else 5e-2
    if dtype == torch.float32:
        assert eager.completions == graph.completions
        torch.testing.assert_close(eager.logprobs, graph.logprobs, atol=atol, rtol=0)
    else:
        agreed = 0
        for b in range(len(prompts)):
            e, g = eager.completions[b], graph.completions[b]
            n = next((i for i, (x, y) in enumerate(zip(e, g)) if x != y), min(len(e), len(g)))
            k = min(n + 1, len(e), len(g))  # the agreeing prefix and the first differing step
            lp_e = eager.logprobs[b][eager.completion_mask[b]].float()[:k]
            lp_g = graph.logprobs[b][graph.completion_mask[b]].float()[:k]
            torch.testing.assert_close(lp_e, lp_g, atol=atol, rtol=0)
            agreed += n
        assert agreed >= sum(map(len, eager.completions)) // 2, agreed
    s1 = generate(model, prompts, max_new_tokens=32, seed=0, cuda_graph=True)
    s2 = generate(model, prompts, max_new_tokens=32, seed=0, cuda_graph=True)
    assert torch.equal(s1.tokens, s2.tokens)


def test_cached_head_copy_follows_weight_updates():
    """The CPU decode path keeps transposed weight copies; in-place updates (optimizer steps,
    copy_ into an inference copy) must be seen by the next rollout."""
    model = tiny_model(seed=6, tied=True)
    prompts = ragged_prompts(n=2, lo=4, hi=9, seed=6)
    before = generate(model, prompts, max_new_tokens=6, temperature=0)
    with torch.no_grad():
        model.embed_tokens.weight.mul_(-1.0).add_(0.01)  # in place: same storage, new version
        model.layers[1].mlp.down_proj.weight.mul_(3.0)
        model.layers[0].self_attn.q_proj.weight.copy_(torch.randn_like(model.layers[0].self_attn.q_proj.weight))
    after = generate(model, prompts, max_new_tokens=6, temperature=0)
    logits, targets, cmask = teacher_forced_logits(model, after)
    ref = torch.log_softmax(logits, -1).gather(-1, targets[..., None])[..., 0]
    torch.testing.assert_close(after.logprobs[:, 1:][cmask], ref[cmask], atol=1e-4, rtol=0)
    assert before.completions != after.completions


def test_cached_forward_matches_full_forward_in_chunks():
    model = tiny_model(seed=7, kv=1)
    ids = torch.randint(0, VOCAB, (2, 12), generator=torch.Generator().manual_seed(7))
    valid = torch.ones(2, 12, dtype=torch.bool)
    valid[1, :3] = False
    pos = (valid.long().cumsum(-1) - 1).clamp(min=0)
    cache = KVCache(*model.kv_layout()[:1], 2, 12, *model.kv_layout()[1:], dtype=torch.float32, device="cpu")
    chunks = []
    with torch.no_grad():
        for a, b in ((0, 5), (5, 6), (6, 12)):
            cache.open(valid[:, a:b])
            chunks.append(model.forward_cached(ids[:, a:b], pos[:, a:b], cache))
        full = model(ids, attention_mask=valid)
        hidden = model(ids, attention_mask=valid, return_hidden=True)
    torch.testing.assert_close(torch.cat(chunks, 1)[valid], full[valid], atol=1e-5, rtol=0)
    torch.testing.assert_close(hidden, model.hidden_states(ids, attention_mask=valid))


# ---- per-row seeds (sampler deliberate choice 3) --------------------------------------------------
ROW_EOS = tuple(range(100, 112))  # 12 of 384 ids: some rows stop early, some run to the end


@pytest.mark.parametrize("temperature,top_k,top_p", [(0.9, 0, 1.0), (0.9, 40, 0.85)])
def test_per_row_seeds_match_each_prompt_alone(temperature, top_k, top_p):
    model = tiny_model(seed=8)
    prompts = ragged_prompts(n=6, lo=3, hi=40, seed=8)
    seeds = [11, 5, 11, 2**40 + 3, 0, 977]  # a repeated seed too: rows stay independent of each other
    kw = dict(max_new_tokens=24, temperature=temperature, top_k=top_k, top_p=top_p, eos_token_ids=ROW_EOS,
              pad_token_id=0)
    batch = generate(model, prompts, seed=seeds, **kw)
    lengths = [len(c) for c in batch.completions]
    assert min(lengths) < 12 and max(lengths) == 24, lengths  # finished rows keep drawing alongside live ones
    for b, p in enumerate(prompts):
        alone = generate(model, [p], seed=seeds[b], **kw)
        assert batch.completions[b] == alone.completions[0], b
        n = len(alone.completions[0])
        got = batch.logprobs[b, batch.completion_mask[b]]
        assert got.numel() == n
        torch.testing.assert_close(got, alone.logprobs[0, alone.completion_mask[0]], atol=1e-4, rtol=0)
    # the same (prompt, seed) pairs in another order and batch composition give the same rows
    order = [4, 1, 5, 0]
    sub = generate(model, [prompts[i] for i in order], seed=[seeds[i] for i in order], **kw)
    assert sub.completions == [batch.completions[i] for i in order]
    # int seed: one generator for the batch, different from per-row seeding
    one = generate(model, prompts, seed=seeds[0], **kw)
    assert one.completions != batch.completions


def _race_reference(logits, steps, generators, shared):
    """Plain re-implementation of the exponential race over fixed logits (float64 log q)."""
    logq = torch.log_softmax(torch.as_tensor(logits, dtype=torch.float64), -1)
    rows = []
    for _ in range(steps):
        if shared:
            e = torch.empty(len(generators[0]), len(logits)).exponential_(generator=generators[0][0])
        else:
            e = torch.stack([torch.empty(1, len(logits)).exponential_(generator=g)[0] for g in generators])
        rows.append((logq.float() - e.clamp_min(1e-30).log()).argmax(-1))
    return torch.stack(rows, 1)  # (B, steps)


def test_seed_int_and_list_draw_as_documented():
    """An int seed draws (B, V) noise per step from one generator; a list
    draws (V,) per row from each row's own generator."""
    model, B, steps = FixedLogits(LOGITS), 5, 4
    one = generate(model, [[0]] * B, max_new_tokens=steps, seed=3)
    ref = _race_reference(LOGITS, steps, [[torch.Generator().manual_seed(3)] * B], shared=True)
    assert torch.equal(one.tokens[:, 1:], ref)
    seeds = [3, 9, 3, 40, 1]
    per_row = generate(model, [[0]] * B, max_new_tokens=steps, seed=seeds)
    ref = _race_reference(LOGITS, steps, [torch.Generator().manual_seed(s) for s in seeds], shared=False)
    assert torch.equal(per_row.tokens[:, 1:], ref)
    assert torch.equal(per_row.tokens[0], per_row.tokens[2])  # same seed, same row
    assert torch.equal(per_row.tokens[0], generate(model, [[0]], max_new_tokens=steps, seed=3).tokens[0])
    # explicit generators, one per row, and tensors of seeds behave like the list of ints
    gens = [torch.Generator().manual_seed(s) for s in seeds]
    assert torch.equal(generate(model, [[0]] * B, max_new_tokens=steps, generator=gens).tokens, per_row.tokens)
    assert torch.equal(generate(model, [[0]] * B, max_new_tokens=steps, seed=torch.tensor(seeds)).tokens,
                       per_row.tokens)


def test_per_row_seeds_sampling_distribution_and_greedy():
    expected = torch.tensor(_expected(1.5, 4, 0.8), dtype=torch.float64)
    rows = 2000
    r = generate(FixedLogits(LOGITS), [[0]] * rows, max_new_tokens=1, temperature=1.5, top_k=4, top_p=0.8,
                 seed=list(range(rows)))
    counts = torch.bincount(r.tokens[:, 1], minlength=len(LOGITS)).double()
    support = expected > 0
    assert (counts[~support] == 0).all()
    chi2 = (((counts - rows * expected) ** 2)[support] / (rows * expected[support])).sum().item()
    assert chi2 < {1: 10.8, 2: 13.8, 3: 16.3}[int(support.sum()) - 1], chi2
    torch.testing.assert_close(r.logprobs[:, 1].double(), expected.log()[r.tokens[:, 1]], atol=1e-5, rtol=0)
    model = tiny_model(seed=9)
    prompts = ragged_prompts(n=3, lo=4, hi=12, seed=9)
    greedy = generate(model, prompts, max_new_tokens=8, temperature=0, seed=[1, 2, 3])
    assert greedy.completions == generate(model, prompts, max_new_tokens=8, temperature=0).completions


def test_per_row_seed_bad_arguments():
    model = CounterModel()
    with pytest.raises(ValueError, match="seed: got 3 seeds for 2 prompts"):
        generate(model, [[1], [2]], max_new_tokens=2, seed=[1, 2, 3])
    with pytest.raises(ValueError, match="seed: got 1 seeds for 2 prompts"):
        generate(model, [[1], [2]], max_new_tokens=2, seed=torch.tensor([1]))
    with pytest.raises(ValueError, match="seed\\[1\\] must be an int"):
        generate(model, [[1], [2]], max_new_tokens=2, seed=[1, 2.5])
    with pytest.raises(ValueError, match="seed must be an int"):
        generate(model, [[1], [2]], max_new_tokens=2, seed="12")
    with pytest.raises(ValueError, match="seed must be an int"):
        generate(model, [[1], [2]], max_new_tokens=2, seed=1.5)
    with pytest.raises(ValueError, match="generator must be one torch.Generator or 2"):
        generate(model, [[1], [2]], max_new_tokens=2, generator=[torch.Generator()])


@pytest.mark.gpu
def test_per_row_seeds_cuda_graph_match_alone():
    model = tiny_model(seed=10).cuda()
    prompts = ragged_prompts(n=6, lo=3, hi=40, seed=10)
    seeds = [7, 8, 9, 7, 100, 3]
    kw = dict(max_new_tokens=24, temperature=0.9, top_k=40, top_p=0.9, eos_token_ids=ROW_EOS)
    for graph in (False, True):
        batch = generate(model, prompts, seed=seeds, cuda_graph=graph, **kw)
        for b, p in enumerate(prompts):
            assert batch.completions[b] == generate(model, [p], seed=seeds[b], cuda_graph=graph, **kw).completions[0]


# ---- CUDA graphs that persist across calls (rollout.GraphPool, rollout.cache_bucket) -------------
def test_cache_bucket_rule():
    from rollout import cache_bucket

    buckets = [cache_bucket(n) for n in range(1, 16385)]
    for n, b in enumerate(buckets, 1):
        assert b >= n and b % 256 == 0
        assert b - n < max(256, n / 8)  # padding: under 256 slots or an eighth of the need
    assert buckets == sorted(buckets)
    assert [cache_bucket(n) for n in (1, 256, 257, 4096, 4097, 8192, 8193)] == [256, 256, 512, 4096, 4608, 8192,
                                                                                 9216]
    assert len(set(buckets)) == 16 + 8 + 8  # multiples of 256 to 4096, then 8 per doubling
    # a run: max_new_tokens fixed, prompts from 700 to 1500 tokens -> a handful of graphs
    assert sorted({cache_bucket(p + 512) for p in range(700, 1501)}) == [1280, 1536, 1792, 2048]
    assert sorted({cache_bucket(p + 160) for p in range(40, 400)}) == [256, 512, 768]
    for bad in (0, -3, 1.5, True):
        with pytest.raises(ValueError, match="cache_bucket"):
            cache_bucket(bad)


class EagerStep:
    """Stands in for the capturing class (``rollout.sampler._GraphStep``) on the CPU: the same
    construction signature and static-cache decode step, run eagerly instead of replayed. Like the
    real one it holds no strong reference to the model."""

    device_types = ("cpu", "cuda")
    made: list = []

    def __init__(self, model, cache, batch_size, device):
        self.model, self.cache, self.calls = __import__("weakref").ref(model), cache, 0
        assert cache.length == 0 and not cache.key_valid.any()  # captured over a reset cache
        cache.make_static()
        EagerStep.made.append(self)

    def __call__(self, tok, pos):
        self.calls += 1
        self.cache.static_begin()
        logits = self.model().forward_cached(tok[:, None], pos, self.cache)[:, -1].float()  # (B, V)
        self.cache.static_end()
        return logits


@pytest.fixture
def eager_graphs(monkeypatch):
    import rollout.sampler

    EagerStep.made = []
    monkeypatch.setattr(rollout.sampler, "_GraphStep", EagerStep)
    return EagerStep.made


def _same(a, b, atol=1e-4):
    assert a.completions == b.completions
    torch.testing.assert_close(a.logprobs, b.logprobs, atol=atol, rtol=0)


def test_graph_pool_keys_reuse_and_reset(eager_graphs):
    from rollout import GraphPool

    model = tiny_model(seed=11)
    pool = GraphPool()
    kw = dict(max_new_tokens=10, temperature=0)
    p1 = ragged_prompts(n=3, lo=5, hi=30, seed=11)
    p2 = ragged_prompts(n=3, lo=3, hi=60, seed=12)  # same batch size and bucket, other prompts
    r1 = generate(model, p1, cuda_graph=True, graph_pool=pool, **kw)
    _same(r1, generate(model, p1, **kw))  # the static path (all 256 slots, masked) equals eager
    assert pool.captures == 1 and list(pool.entries) == [(3, 256)]
    entry = pool.entries[3, 256]
    r2 = generate(model, p2, cuda_graph=True, graph_pool=pool, **kw)
    assert pool.captures == 1 and pool.entries[3, 256] is entry and len(eager_graphs) == 1  # reused
    _same(r2, generate(model, p2, **kw))  # nothing of p1's rollout is visible: the cache was reset
    assert entry.step.calls == 2 * (kw["max_new_tokens"] - 1)
    # acquire resets the cache in place: empty, dynamic, zeroed, the same buffers
    k_ptr = entry.cache.k.data_ptr()
    assert entry.cache.key_valid.any() and entry.cache.static
    got = pool.acquire(model, 3, 100, dtype=torch.float32, device="cpu")
    assert got is entry and got.cache.k.data_ptr() == k_ptr and pool.captures == 1
    assert got.cache.length == 0 and not got.cache.static and not got.cache.key_valid.any()
    assert not got.cache.k.any() and not got.cache.v.any() and got.cache.scratch == {}
    # a new batch size or a new bucket is a new entry
    generate(model, p1[:2], cuda_graph=True, graph_pool=pool, **kw)
    long = [list(range(1, 300))] + p1[1:]
    _same(generate(model, long, cuda_graph=True, graph_pool=pool, **kw), generate(model, long, **kw))
    assert pool.captures == 3 and set(pool.entries) == {(3, 256), (2, 256), (3, 512)}
    assert pool.nbytes() == sum(e.cache.nbytes() for e in pool.entries.values())
    # max_new_tokens=1 decodes nothing after the prefill: no graph
    generate(model, p1, max_new_tokens=1, cuda_graph=True, graph_pool=pool)
    assert pool.captures == 3


def test_graph_pool_lru_and_weight_replacement(eager_graphs):
    from rollout import GraphPool

    model = tiny_model(seed=13)
    pool = GraphPool(max_entries=2)
    for b in (1, 2, 3):  # three keys, room for two: the least recently used goes
        pool.acquire(model, b, 20, dtype=torch.float32, device="cpu")
    assert list(pool.entries) == [(2, 256), (3, 256)]
    pool.acquire(model, 2, 20, dtype=torch.float32, device="cpu")
    pool.acquire(model, 1, 20, dtype=torch.float32, device="cpu")
    assert list(pool.entries) == [(2, 256), (1, 256)] and pool.captures == 4
    # in-place updates (optimizer steps, copy_ into an inference copy) keep the graphs
    prompts = ragged_prompts(n=2, lo=4, hi=20, seed=13)
    kw = dict(max_new_tokens=8, temperature=0)
    before = generate(model, prompts, cuda_graph=True, graph_pool=pool, **kw)
    entry = pool.entries[2, 256]
    with torch.no_grad():
        model.layers[0].mlp.down_proj.weight.mul_(-2.0)
    after = generate(model, prompts, cuda_graph=True, graph_pool=pool, **kw)
    assert pool.entries[2, 256] is entry and after.completions != before.completions
    _same(after, generate(model, prompts, **kw))
    # a replaced tensor drops every graph (they would read the old storage)
    model.norm.weight = torch.nn.Parameter(model.norm.weight.detach() * 1.5)
    replaced = generate(model, prompts, cuda_graph=True, graph_pool=pool, **kw)
    assert pool.captures == 5 and list(pool.entries) == [(2, 256)] and pool.entries[2, 256] is not entry
    _same(replaced, generate(model, prompts, **kw))
    with pytest.raises(ValueError, match="max_entries"):
        GraphPool(max_entries=0)


def test_graph_pool_default_per_model_and_per_row_seeds(eager_graphs):
    import gc

    from rollout import GraphPool
    from rollout.sampler import _MODEL_POOLS

    model = tiny_model(seed=14)
    prompts = ragged_prompts(n=4, lo=3, hi=40, seed=14)
    seeds = [5, 9, 5, 2**33]
    kw = dict(max_new_tokens=16, temperature=0.9, top_k=30, top_p=0.9, eos_token_ids=ROW_EOS)
    graph = generate(model, prompts, seed=seeds, cuda_graph=True, **kw)  # sampling stays outside the step
    _same(graph, generate(model, prompts, seed=seeds, **kw))
    pool = GraphPool.for_model(model)
    assert pool is GraphPool.for_model(model) and pool.captures == 1
    generate(model, prompts, seed=[1, 2, 3, 4], cuda_graph=True, **kw)
    assert pool.captures == 1
    n = len(_MODEL_POOLS)
    del model, graph
    gc.collect()
    assert len(_MODEL_POOLS) == n - 1  # the pool goes with its model (nothing in it holds the model)
    # None resolves per device: off on the CPU (the eager path, no pool)
    model = tiny_model(seed=14)
    generate(model, prompts, cuda_graph=None, **kw)
    assert model not in _MODEL_POOLS and len(eager_graphs) == 1


def test_resolve_cuda_graph():
    from rollout import resolve_cuda_graph

    assert resolve_cuda_graph(None, "cpu") is False and resolve_cuda_graph(None, torch.device("cuda", 0)) is True
    assert resolve_cuda_graph(False, "cuda") is False and resolve_cuda_graph(True, "cuda:1") is True


def test_capture_path_never_empties_the_cuda_cache():
    """torch.cuda.graph's context manager calls torch.cuda.empty_cache() on entry; the sampler
    captures with capture_begin / capture_end instead and never empties the allocator itself."""
    import rollout.sampler

    tree = ast.parse(pathlib.Path(rollout.sampler.__file__).read_text())
    attrs = [n for n in ast.walk(tree) if isinstance(n, ast.Attribute)]
    names = {n.attr for n in attrs}
    assert "empty_cache" not in names and {"capture_begin", "capture_end"} <= names
    assert not [n for n in attrs if n.attr == "graph" and isinstance(n.value, ast.Attribute) and n.value.attr == "cuda"]


@pytest.mark.gpu
@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16])
def test_cuda_graph_pool_greedy_and_seeded_equal_eager_with_one_capture(dtype, monkeypatch):
    from rollout import GraphPool

    def no_empty_cache():
        raise AssertionError("torch.cuda.empty_cache() called during a rollout")

    monkeypatch.setattr(torch.cuda, "empty_cache", no_empty_cache)
    # Graph against eager: exact tokens in fp32 (the efficient or math SDPA kernel on any node). In bf16 the two
    # paths' logits differ by rounding that depends on the SDPA kernel the node picks (test_cuda_graph_decode_
    # matches_eager's docstring), so there the pool's own replays are compared: the same graph, the same
    # kernels, the same inputs give the same tokens whatever the kernel; graph against eager in bf16 is that
    # test's business.
    model = tiny_model(seed=15).to(device="cuda", dtype=dtype)
    prompts = ragged_prompts(n=5, lo=3, hi=70, seed=15)
    exact = dtype == torch.float32
    pool = GraphPool()
    eager = generate(model, prompts, max_new_tokens=40, temperature=0)
    graph = generate(model, prompts, max_new_tokens=40, temperature=0, cuda_graph=True, graph_pool=pool)
    if exact:
        assert graph.completions == eager.completions
        torch.testing.assert_close(graph.logprobs, eager.logprobs, atol=1e-4, rtol=0)
    seeds = [3, 1, 4, 1, 5]
    kw = dict(max_new_tokens=40, temperature=0.9, top_k=40, top_p=0.9, eos_token_ids=ROW_EOS, seed=seeds)
    eager_s = generate(model, prompts, **kw)
    graph_s = generate(model, prompts, cuda_graph=True, graph_pool=pool, **kw)  # the same (B, bucket)
    if exact:
        assert graph_s.completions == eager_s.completions
        torch.testing.assert_close(graph_s.logprobs, eager_s.logprobs, atol=1e-4, rtol=0)
    assert pool.captures == 1 and len(pool) == 1
    # the default pool: two consecutive calls, one capture
    a = generate(model, prompts, max_new_tokens=40, temperature=0, cuda_graph=True)
    b = generate(model, prompts[::-1], max_new_tokens=40, temperature=0, cuda_graph=None)  # None: on for CUDA
    assert GraphPool.for_model(model).captures == 1
    assert a.completions == (eager if exact else graph).completions  # bf16: the replay equals the pool's run
    if exact:
        assert b.completions == generate(model, prompts[::-1], max_new_tokens=40, temperature=0).completions
    else:
        assert b.completions == generate(model, prompts[::-1], max_new_tokens=40, temperature=0,
                                         cuda_graph=True).completions
        assert generate(model, prompts, cuda_graph=True, **kw).completions == graph_s.completions


# ---- the shared prompt prefix, the fused CPU path, the noise blocks -------------------------------
def prefixed_prompts(n=6, prefix_len=40, lo=1, hi=30, seed=20, vocab=VOCAB):
    """``n`` prompts = one common prefix + ragged suffixes (one of a single token)."""
    g = torch.Generator().manual_seed(seed)
    prefix = torch.randint(0, vocab, (prefix_len,), generator=g).tolist()
    lens = torch.randint(lo, hi + 1, (n,), generator=g).tolist()
    lens[0], lens[-1] = lo, hi
    return [prefix + torch.randint(0, vocab, (k,), generator=g).tolist() for k in lens]


def test_shared_prefix_length_rule():
    from rollout.sampler import shared_prefix_length

    p = list(range(50))
    assert shared_prefix_length([p + [1, 2], p + [3]]) == 50
    assert shared_prefix_length([p, p, p]) == 49  # every row keeps one token of its own
    assert shared_prefix_length([p[:20] + [7] + p, p]) == 20
    assert shared_prefix_length([p[:15] + [99], p]) == 0  # under SHARED_PREFIX_MIN: not worth a forward
    assert shared_prefix_length([p[:15] + [99], p], minimum=4) == 15
    assert shared_prefix_length([p]) == 0 and shared_prefix_length([[1] + p, p]) == 0
    assert shared_prefix_length([torch.tensor(p + [1]), p + [2]]) == 50  # tensors of ids too


@pytest.mark.parametrize("kv", [1, 2])
def test_shared_prefix_greedy_and_seeded_equal_unshared(kv):
    model = tiny_model(seed=21, kv=kv)
    prompts = prefixed_prompts(seed=21)
    for kw in (dict(temperature=0), dict(temperature=0.9, seed=[4, 8, 15, 16, 23, 42]),
               dict(temperature=0.9, top_k=40, top_p=0.9, seed=7)):
        kw.update(max_new_tokens=24, eos_token_ids=ROW_EOS)
        shared = generate(model, prompts, **kw)
        plain = generate(model, prompts, share_prefix=False, **kw)
        assert torch.equal(shared.tokens, plain.tokens), kw
        assert torch.equal(shared.completion_mask, plain.completion_mask)
        assert torch.equal(shared.prompt_mask, plain.prompt_mask)
        torch.testing.assert_close(shared.logprobs, plain.logprobs, atol=1e-5, rtol=0)
    seeds = [4, 8, 15, 16, 23, 42]
    kw = dict(max_new_tokens=24, temperature=0.9, eos_token_ids=ROW_EOS)
    batch = generate(model, prompts, seed=seeds, **kw)
    assert len({len(c) for c in batch.completions}) > 1  # rows stop at different steps
    for b, p in enumerate(prompts):  # a row alone (nothing to share) samples the same tokens
        assert batch.completions[b] == generate(model, [p], seed=seeds[b], **kw).completions[0], b
    # teacher forcing over the returned (left-padded) layout reproduces the shared rollout's log-probs
    r = generate(model, prompts, max_new_tokens=16, temperature=0.7, seed=seeds)
    logits, targets, cmask = teacher_forced_logits(model, r)
    ref = torch.log_softmax(logits.double() / 0.7, -1).gather(-1, targets[..., None])[..., 0].float()
    torch.testing.assert_close(r.logprobs[:, 1:][cmask], ref[cmask], atol=1e-4, rtol=0)


def test_shared_prefix_mixed_rows_and_fake_model():
    model = tiny_model(seed=22)
    prompts = prefixed_prompts(n=4, seed=22)
    mixed = prompts + [ragged_prompts(n=1, lo=50, hi=50, seed=23)[0]]  # one row without the prefix: no sharing
    a = generate(model, mixed, max_new_tokens=12, temperature=0)
    b = generate(model, mixed, max_new_tokens=12, temperature=0, share_prefix=False)
    assert torch.equal(a.tokens, b.tokens) and torch.equal(a.logprobs, b.logprobs)  # the same computation
    # identical prompts: all but the last token shared
    same = generate(model, [prompts[2]] * 3, max_new_tokens=10, temperature=0)
    assert same.completions == [generate(model, [prompts[2]], max_new_tokens=10, temperature=0).completions[0]] * 3
    # a model written against the plain contract (bool masks, cache.update only) works with a shared prefix
    counter = CounterModel(16)
    p = [1, 2, 3, 4, 5] * 4
    r = generate(counter, [p + [6], p + [9, 10]], max_new_tokens=3, temperature=0)
    assert r.completions == [[7, 8, 9], [11, 12, 13]]


def test_kv_cache_shared_block_and_sdpa_mask():
    cache = KVCache(1, 3, 10, 1, 2, dtype=torch.float32, device="cpu")
    cache.open_shared(4)
    assert cache._mask.shape == (1, 1, 4, 4) and cache.sdpa_mask(torch.float32) == (None, True)
    k = torch.randn(1, 1, 4, 2)
    keys, values, mask = cache.update(0, k, k)
    assert keys.shape == (1, 1, 4, 2) and torch.equal(keys, k)
    assert torch.equal(cache.k[0, :, :, :4], k.expand(3, 1, 4, 2)) and cache.key_valid[:, :4].all()
    with pytest.raises(RuntimeError, match="shared block starts it"):
        cache.open_shared(2)
    valid = torch.tensor([[False, True], [True, True], [False, False]])
    cache.open(valid)
    bias, causal = cache.sdpa_mask(torch.float32)
    assert not causal and torch.equal(bias == 0, cache._mask.expand_as(bias))
    assert torch.isinf(bias[~cache._mask.expand_as(bias)]).all()
    for _ in range(2):  # decode: a view of the per-slot row, in step with key_valid
        cache.open_decode()
        bias, _ = cache.sdpa_mask(torch.float32)
        assert bias.shape == (3, 1, 1, cache.length)
        assert torch.equal(bias[:, 0, 0] == 0, cache.key_valid[:, :cache.length])
    cache.open(torch.tensor([[True], [False], [True]]))  # a pad query still sees its own slot
    bias, _ = cache.sdpa_mask(torch.float32)
    assert torch.equal(bias == 0, cache._mask) and bias[1, 0, 0, cache.length - 1] == 0
    cache.reset()
    assert cache._bias_keys is None and cache.length == 0


def test_fused_cpu_path_is_bit_identical_to_the_module_path(monkeypatch):
    """The fp32 CPU cached forward (fused q/k/v and gate/up matmuls, the additive mask) gives the
    same floats as the plain module path (``distill.qwen3.model.FUSED_CPU_DECODE`` off)."""
    import distill.qwen3.model

    for tied, kv, bias in ((True, 2, False), (False, 1, False), (True, 4, False), (True, 2, True)):
        model = tiny_model(seed=24, tied=tied, kv=kv)
        if bias:  # attention biases (Qwen3's attention_bias), random so that they count
            model = CausalLM(dataclasses.replace(model.config, attention_bias=True), seed=24).eval()
            with torch.no_grad():
                for name, prm in model.named_parameters():
                    if name.endswith("bias"):
                        prm.normal_(0.0, 0.5, generator=torch.Generator().manual_seed(len(name)))
        ids = torch.randint(0, VOCAB, (3, 20), generator=torch.Generator().manual_seed(24))
        valid = torch.ones(3, 20, dtype=torch.bool)
        valid[1, :5], valid[2, :11] = False, False
        pos = (valid.long().cumsum(-1) - 1).clamp(min=0)
        outs = []
        for fused in (True, False):
            cache = KVCache(*model.kv_layout()[:1], 3, 24, *model.kv_layout()[1:], dtype=torch.float32, device="cpu")
            monkeypatch.setattr(distill.qwen3.model, "FUSED_CPU_DECODE", fused)
            with torch.inference_mode():
                cache.open(valid)
                steps = [model.forward_cached(ids, pos, cache)]
                tok, p = ids[:, -1:], pos[:, -1:]
                for _ in range(3):
                    cache.open_decode()
                    p = p + 1
                    steps.append(model.forward_cached(tok, p, cache))
                    tok = steps[-1][:, -1].argmax(-1, keepdim=True)
            outs.append(steps)
        for a, b in zip(*outs):
            assert torch.equal(a[valid] if a.shape[1] == 20 else a, b[valid] if b.shape[1] == 20 else b)


@pytest.mark.parametrize("shared", [False, True])
def test_noise_blocks_equal_per_step_draws(shared):
    from rollout.sampling import NoiseBlocks, race_noise

    B, V, steps = 3, 50, 11
    like = torch.empty(B, V)
    gens = (lambda: torch.Generator().manual_seed(9)) if shared else \
        (lambda: [torch.Generator().manual_seed(s) for s in (9, 2, 9)])
    ref_gen, blk_gen = gens(), gens()
    blocks = NoiseBlocks(blk_gen, B, V, steps, "cpu", max_elements=4 * B * V)  # blocks of 4, 4, 3 steps
    assert blocks.k == 4 and NoiseBlocks.supported(blk_gen)
    for _ in range(steps):
        assert torch.equal(blocks.next(), race_noise(like, ref_gen).log())
    assert not NoiseBlocks.supported(None)


class ThreadsSeen(CounterModel):
    """CounterModel that records torch.get_num_threads() at every forward; ``fail_at`` raises."""

    def __init__(self, vocab=16, fail_at=None):
        super().__init__(vocab)
        self.seen, self.fail_at = [], fail_at

    def forward_cached(self, input_ids, position_ids, cache, last_only=False):
        self.seen.append(torch.get_num_threads())
        if len(self.seen) == self.fail_at:
            raise RuntimeError("forward failed")
        return super().forward_cached(input_ids, position_ids, cache, last_only)


def test_num_threads_runs_the_whole_call_at_that_count():
    """``num_threads`` (the sampler docstring, "Threads"): every forward of the call, prefill and
    decode, runs at that count, so the rollout is bit for bit the one made at that count; the
    caller's count comes back after the call, also when a forward raises."""
    before = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        model = tiny_model(seed=31)
        prompts = prefixed_prompts(seed=31)
        for kw in (dict(temperature=0), dict(temperature=0.9, seed=[3, 1, 4, 1, 5, 9]),
                   dict(temperature=0.9, top_p=0.9, seed=2)):
            kw.update(max_new_tokens=20, eos_token_ids=ROW_EOS)
            two = generate(model, prompts, **kw)
            one = generate(model, prompts, num_threads=1, **kw)
            assert torch.get_num_threads() == 2
            torch.set_num_threads(1)
            ref = generate(model, prompts, **kw)
            torch.set_num_threads(2)
            assert torch.equal(one.tokens, ref.tokens) and torch.equal(one.logprobs, ref.logprobs), kw
            assert torch.equal(one.tokens, two.tokens), kw  # the tokens of the caller's count here
            torch.testing.assert_close(one.logprobs, two.logprobs, atol=1e-5, rtol=0)
        seen = ThreadsSeen(16)
        p = [1, 2, 3, 4, 5] * 4
        generate(seen, [p + [6], p + [9, 10]], max_new_tokens=4, temperature=0, num_threads=1)
        assert seen.seen == [1] * 5  # the shared prefix, the suffixes, 3 decode steps
        assert torch.get_num_threads() == 2
        with pytest.raises(RuntimeError, match="forward failed"):
            generate(ThreadsSeen(16, fail_at=4), [p + [6], p + [9, 10]], max_new_tokens=4, temperature=0,
                     num_threads=1)
        assert torch.get_num_threads() == 2
        for bad in (0, -1, 1.5, "1", True):
            with pytest.raises(ValueError, match="num_threads"):
                generate(seen, [p], max_new_tokens=2, num_threads=bad)
    finally:
        torch.set_num_threads(before)
