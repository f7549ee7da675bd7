"""rollout.speculative_generate: greedy output equal to the target's own greedy output (random,
close and identical drafts, k 1..8, ragged rows, stop tokens inside a block, cache compaction),
sampled tokens distributed as the target's (chi-square on a Markov fake), seeding, and the
KVCache rewind / compact it relies on."""
import math

import pytest
import torch
from test_rollout import VOCAB, ragged_prompts, tiny_model

from rollout import KVCache, generate, speculative_generate
from rollout.sampling import sampling_logprobs

EOS = tuple(range(100, 112))  # 12 of 384 ids: rows stop at different points, often inside a block


def close_draft(target, scale=0.03, seed=5):
    """The target with its weights perturbed: agrees with it on most tokens, not all."""
    draft = tiny_model(seed=0)
    draft.load_state_dict(target.state_dict())
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in draft.parameters():
            p.add_(torch.randn(p.shape, generator=g) * scale * p.std().clamp(min=1e-3))
    return draft


@pytest.fixture(scope="module")
def models():
    target = tiny_model(seed=0)
    return target, tiny_model(seed=1), close_draft(target)


@pytest.mark.parametrize("k", range(1, 9))
def test_greedy_equals_the_targets_greedy_output(models, k):
    target, random_draft, near = models
    prompts = ragged_prompts(6, 8, 40)
    ref = generate(target, prompts, max_new_tokens=24, temperature=0, eos_token_ids=EOS, pad_token_id=3)
    for draft in (random_draft, near, target):
        r = speculative_generate(target, draft, prompts, k=k, max_new_tokens=24, eos_token_ids=EOS, pad_token_id=3)
        assert r.completions == ref.completions
        assert torch.equal(r.tokens, ref.tokens) and torch.equal(r.completion_mask, ref.completion_mask)
        assert torch.equal(r.prompt_mask, ref.prompt_mask) and torch.equal(r.finished, ref.finished)
        torch.testing.assert_close(r.logprobs, ref.logprobs, atol=1e-4, rtol=0)
        assert (r.accepted <= r.proposed).all() and (r.target_passes >= 1).all()
        # every pass adds one token of the target's, except a last one that ends on a draft token
        tokens = r.completion_lengths
        assert ((tokens - r.accepted - r.target_passes) >= -1).all() and (tokens <= r.accepted + r.target_passes).all()
    alone = speculative_generate(target, target, prompts, k=k, max_new_tokens=24, eos_token_ids=EOS)
    assert alone.acceptance_rate == 1.0
    near_run = speculative_generate(target, near, prompts, k=k, max_new_tokens=24, eos_token_ids=EOS)
    assert 0.0 < near_run.acceptance_rate < 1.0


def test_compaction_keeps_the_output(models, monkeypatch):
    target, _, near = models
    calls = []
    real = KVCache.compact
    monkeypatch.setattr(KVCache, "compact", lambda self: (calls.append(self.length), real(self))[1])
    prompts = ragged_prompts(8, 4, 24, seed=3)
    ref = generate(target, prompts, max_new_tokens=64, temperature=0)
    r = speculative_generate(target, near, prompts, k=8, max_new_tokens=64)
    assert calls, "the rows did not diverge enough to compact the caches"
    assert r.completions == ref.completions


class Markov(torch.nn.Module):
    """Fake model: the logits of the next token depend on the current token only (a table)."""

    def __init__(self, table):
        super().__init__()
        self.register_buffer("table", torch.as_tensor(table, dtype=torch.float32))
        self.dummy = torch.nn.Parameter(torch.zeros(()))

    def kv_layout(self):
        return 1, 1, 1

    def forward_cached(self, input_ids, position_ids, cache, last_only=False):
        ids = input_ids[:, -1:] if last_only else input_ids
        return self.table[ids]  # (B, t, V)


TARGET = [[2.0, 1.5, 0.3, -0.2, 1.0, -1.5], [0.1, 2.2, -0.5, 1.1, 0.0, 0.4], [1.0, -1.0, 2.0, 0.5, 0.0, 0.0],
          [-0.3, 0.2, 0.9, 1.8, -1.2, 0.7], [0.5, 0.5, 0.5, 0.5, 2.5, -0.5], [1.2, 0.0, -0.8, 0.3, 0.9, 1.9]]
DRAFT = [[0.0, 2.0, 1.0, 0.5, -1.0, 0.0], [1.5, 0.0, 0.5, 0.0, 1.0, -0.5], [0.0, 0.5, 0.5, 2.0, -1.0, 1.0],
         [1.0, 1.0, 0.0, 0.0, 0.5, 0.5], [2.0, -0.5, 0.0, 1.0, 0.0, 0.5], [0.0, 1.5, 1.0, -1.0, 0.5, 0.0]]


def _chi2_critical(df, z=3.09):
    """Wilson-Hilferty approximation of the chi-square quantile at z standard deviations (~0.999)."""
    return df * (1 - 2 / (9 * df) + z * math.sqrt(2 / (9 * df))) ** 3


@pytest.mark.parametrize("temperature,top_k,top_p,k", [(1.0, 0, 1.0, 2), (0.7, 0, 1.0, 3), (1.0, 3, 1.0, 2),
                                                       (1.3, 0, 0.8, 4)])
def test_sampled_tokens_follow_the_targets_distribution(temperature, top_k, top_p, k):
    rows = 6000
    r = speculative_generate(Markov(TARGET), Markov(DRAFT), [[0]] * rows, k=k, max_new_tokens=3,
                             temperature=temperature, top_k=top_k, top_p=top_p, seed=11)
    assert 0.0 < r.acceptance_rate < 1.0
    cond = sampling_logprobs(torch.tensor(TARGET), temperature, top_k, top_p).double().exp()  # (V, V) p(next | cur)
    first = cond[0]
    second = first @ cond
    expected = (second[:, None] * cond).reshape(-1)  # P(x2, x3)
    pairs = r.tokens[:, 2] * 6 + r.tokens[:, 3]
    counts = torch.bincount(pairs, minlength=36).double()
    support = expected > 0
    assert (counts[~support] == 0).all(), "sampled a pair outside the target's support"
    chi2 = (((counts - rows * expected) ** 2)[support] / (rows * expected[support])).sum().item()
    assert chi2 < _chi2_critical(int(support.sum()) - 1), chi2
    first_counts = torch.bincount(r.tokens[:, 1], minlength=6).double()
    s1 = first > 0
    chi1 = (((first_counts - rows * first) ** 2)[s1] / (rows * first[s1])).sum().item()
    assert chi1 < _chi2_critical(int(s1.sum()) - 1), chi1
    lp = sampling_logprobs(torch.tensor(TARGET), temperature, top_k, top_p)  # recorded: the target's log-probs
    torch.testing.assert_close(r.logprobs[:, 2], lp[r.tokens[:, 1], r.tokens[:, 2]], atol=1e-5, rtol=0)


def test_a_rule_that_skips_the_rejection_would_fail_the_check():
    """The check above has power: tokens drawn from the draft's chain are far outside its bound."""
    rows = 6000
    r = generate(Markov(DRAFT), [[0]] * rows, max_new_tokens=3, temperature=1.0, seed=11)
    cond = sampling_logprobs(torch.tensor(TARGET), 1.0, 0, 1.0).double().exp()
    expected = ((cond[0] @ cond)[:, None] * cond).reshape(-1)
    counts = torch.bincount(r.tokens[:, 2] * 6 + r.tokens[:, 3], minlength=36).double()
    chi2 = (((counts - rows * expected) ** 2) / (rows * expected)).sum().item()
    assert chi2 > 10 * _chi2_critical(35)


def test_same_seed_same_output_and_per_row_seeds(models):
    target, _, near = models
    prompts = ragged_prompts(5, 8, 30, seed=2)
    kw = dict(k=3, max_new_tokens=20, temperature=0.9, top_k=40, eos_token_ids=EOS)
    a = speculative_generate(target, near, prompts, seed=4, **kw)
    b = speculative_generate(target, near, prompts, seed=4, **kw)
    c = speculative_generate(target, near, prompts, seed=5, **kw)
    assert a.completions == b.completions and torch.equal(a.accepted, b.accepted)
    assert a.completions != c.completions
    rows = speculative_generate(target, near, prompts, seed=[7, 8, 9, 10, 11], **kw)
    again = speculative_generate(target, near, prompts, seed=[7, 8, 9, 10, 11], **kw)
    assert rows.completions == again.completions


def test_bad_arguments(models):
    target, draft, _ = models
    with pytest.raises(ValueError, match="k .* must be an int >= 1"):
        speculative_generate(target, draft, [[1, 2]], k=0, max_new_tokens=4)
    with pytest.raises(ValueError, match="max_new_tokens"):
        speculative_generate(target, draft, [[1, 2]], k=2, max_new_tokens=0)
    with pytest.raises(ValueError, match="temperature"):
        speculative_generate(target, draft, [[1, 2]], k=2, max_new_tokens=4, temperature=-1)
    other = Markov(TARGET)
    with pytest.raises(ValueError, match=r"the draft's vocabulary \(6 logits\) is not the target's \(384\)"):
        speculative_generate(target, other, [[1, 2]], k=2, max_new_tokens=4)


def test_kv_cache_rewind_and_compact_keep_what_queries_see():
    model = tiny_model(seed=3, kv=1)
    layout = model.kv_layout()
    g = torch.Generator().manual_seed(0)
    ids = torch.randint(0, VOCAB, (2, 10), generator=g)
    pos = torch.arange(10)[None].expand(2, -1)
    with torch.no_grad():
        plain = KVCache(layout[0], 2, 16, *layout[1:], dtype=torch.float32, device="cpu")
        plain.open(torch.ones(2, 6, dtype=torch.bool))
        model.forward_cached(ids[:, :6], pos[:, :6], plain)
        plain.open(torch.ones(2, 1, dtype=torch.bool))
        want = model.forward_cached(ids[:, 6:7], pos[:, 6:7], plain)
        # the same 6 tokens, with junk written after slot 3 that row 0 takes back and row 1 keeps partly
        spec = KVCache(layout[0], 2, 16, *layout[1:], dtype=torch.float32, device="cpu")
        spec.open(torch.ones(2, 4, dtype=torch.bool))
        model.forward_cached(ids[:, :4], pos[:, :4], spec)
        junk = torch.randint(0, VOCAB, (2, 3), generator=g)
        spec.open(torch.ones(2, 3, dtype=torch.bool))
        model.forward_cached(junk, pos[:, 4:7], spec)
        spec.rewind(4, torch.tensor([[False, False], [False, False]]))
        assert spec.length == 6 and not spec.key_valid[:, 4:].any()
        spec.open(torch.ones(2, 2, dtype=torch.bool))
        model.forward_cached(ids[:, 4:6], pos[:, 4:6], spec)
        spec.open(torch.ones(2, 1, dtype=torch.bool))
        got = model.forward_cached(ids[:, 6:7], pos[:, 6:7], spec)
        torch.testing.assert_close(got, want, atol=1e-5, rtol=0)
        spec.rewind(spec.length - 1, torch.zeros(2, 1, dtype=torch.bool))  # take the last token back
        spec.compact()
        assert spec.length == 6 and spec.key_valid[:, :6].all()
        spec.open(torch.ones(2, 1, dtype=torch.bool))
        torch.testing.assert_close(model.forward_cached(ids[:, 6:7], pos[:, 6:7], spec), want, atol=1e-5, rtol=0)
    with pytest.raises(ValueError, match="KVCache.rewind"):
        spec.rewind(5, torch.ones(2, 9, dtype=torch.bool))


def test_a_shared_prompt_prefix_is_prefilled_once_and_changes_nothing(models, monkeypatch):
    target, _, near = models
    common = torch.randint(0, VOCAB, (24,), generator=torch.Generator().manual_seed(9)).tolist()
    prompts = [common + p for p in ragged_prompts(5, 4, 20, seed=4)]
    shared = []
    real = KVCache.open_shared
    monkeypatch.setattr(KVCache, "open_shared", lambda self, t: (shared.append(t), real(self, t))[1])
    ref = generate(target, prompts, max_new_tokens=20, temperature=0, eos_token_ids=EOS, share_prefix=False)
    r = speculative_generate(target, near, prompts, k=3, max_new_tokens=20, eos_token_ids=EOS)
    assert shared == [24, 24]  # the target's and the draft's prefill
    assert r.completions == ref.completions and torch.equal(r.tokens, ref.tokens)
