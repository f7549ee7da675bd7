"""sampled_token_advantage on plain logits, and the no-grad metrics in losses.metrics."""
import pytest
import torch

import loss_reference as ref
from losses import entropy, generalized_jsd, kl_estimate, sampled_token_advantage, token_metrics

V = 7
MASK = ref.ragged_mask([5, 2, 1], 5)


def _inputs(B=3, T=5, seed=0, dtype=torch.float64):
    """Student logits, teacher logits (B, T, V) and sampled tokens (B, T), in turn from one generator."""
    g = torch.Generator().manual_seed(seed)
    zs = ref.random_logits((B, T), V, g, dtype)
    zt = ref.random_logits((B, T), V, g, dtype)
    y = torch.randint(0, V, (B, T), generator=g)
    return zs, zt, y


@pytest.mark.parametrize("tau", [1.0, 0.7, 2.0])
@pytest.mark.parametrize("masked", [False, True])
def test_matches_naive_reference(tau, masked):
    zs, zt, y = _inputs()
    mask = MASK if masked else None
    expected = ref.advantage(zs, zt, y, mask, tau)
    assert sampled_token_advantage(zs, zt, y, mask, temperature=tau).item() == pytest.approx(expected, rel=1e-12)
    got32 = sampled_token_advantage(zs.float(), zt.float(), y, mask, temperature=tau)
    assert got32.dtype == torch.float32
    assert abs(got32.item() - expected) <= 1e-6 * abs(expected)


@pytest.mark.parametrize("tau", [1.0, 0.7])
def test_expected_gradient_is_reverse_kl_gradient(tau):
    """Exact enumeration: sum_y pS(y) grad[-A(y) log pS(y)] = grad KL(pS || pT) at one position."""
    zs, zt, _ = _inputs(B=1, T=1, seed=3)
    p_s = torch.softmax(zs / tau, -1).reshape(-1)
    expected_grad = torch.zeros_like(zs)
    for y in range(V):
        z = zs.clone().requires_grad_(True)
        sampled_token_advantage(z, zt, torch.full((1, 1), y), temperature=tau).backward()
        expected_grad += p_s[y] * z.grad
    z = zs.clone().requires_grad_(True)
    generalized_jsd(z, zt, beta=1.0, temperature=tau).backward()
    torch.testing.assert_close(expected_grad, z.grad, rtol=1e-10, atol=1e-13)
    assert z.grad.abs().max() > 1e-3


def test_advantage_carries_no_gradient():
    zs, zt, y = _inputs(seed=4)
    z = zs.clone().requires_grad_(True)
    sampled_token_advantage(z, zt, y, MASK).backward()
    n = int(MASK.sum())

    def manual(detach):
        w = zs.clone().requires_grad_(True)
        s_y = torch.log_softmax(w, -1).gather(-1, y[..., None]).squeeze(-1)[MASK]
        t_y = torch.log_softmax(zt, -1).gather(-1, y[..., None]).squeeze(-1)[MASK]
        a = t_y - s_y
        (-((a.detach() if detach else a) * s_y).sum() / n).backward()
        return w.grad

    torch.testing.assert_close(z.grad, manual(True), rtol=1e-12, atol=1e-15)
    assert (z.grad - manual(False)).abs().max() > 1e-3


def test_per_token_weighting():
    """A 1-token and a 9-token sequence weigh 1:9 (a token mean, not a sequence mean)."""
    zs, zt, y = _inputs(B=2, T=9, seed=5)
    mask = ref.ragged_mask([1, 9], 9)
    short = sampled_token_advantage(zs[:1], zt[:1], y[:1], mask[:1])
    long = sampled_token_advantage(zs[1:], zt[1:], y[1:], mask[1:])
    both = sampled_token_advantage(zs, zt, y, mask)
    assert both.item() == pytest.approx((1 * short.item() + 9 * long.item()) / 10, rel=1e-12)
    assert abs(both.item() - (short.item() + long.item()) / 2) > 1e-3


def test_gradient_against_finite_differences_and_teacher_no_grad():
    """gradcheck proper cannot apply (the stop-gradient makes the gradient differ from the value's
    derivative); central differences of the naive loss with A frozen at the base point instead."""
    zs, zt, y = _inputs(B=2, T=3, seed=6)
    mask = ref.ragged_mask([3, 1], 3)
    tau, n, eps = 0.7, 4, 1e-6
    z = zs.clone().requires_grad_(True)
    zt_req = zt.clone().requires_grad_(True)
    sampled_token_advantage(z, zt_req, y, mask, temperature=tau).backward()
    assert zt_req.grad is None
    rows_s, rows_t = zs.reshape(-1, V).tolist(), zt.reshape(-1, V).tolist()
    ys, valid = y.reshape(-1).tolist(), mask.reshape(-1).tolist()
    frozen = [ref.log_softmax_list(b, tau)[k] - ref.log_softmax_list(a, tau)[k] for a, b, k in zip(rows_s, rows_t, ys)]
    numeric = torch.zeros(len(rows_s), V, dtype=torch.float64)
    for i, (row, k, ok) in enumerate(zip(rows_s, ys, valid)):
        if not ok:
            continue
        for v in range(V):
            hi, lo = list(row), list(row)
            hi[v] += eps
            lo[v] -= eps
            d = ref.log_softmax_list(hi, tau)[k] - ref.log_softmax_list(lo, tau)[k]
            numeric[i, v] = -frozen[i] * d / (2 * eps) / n
    torch.testing.assert_close(z.grad.reshape(-1, V), numeric, rtol=1e-6, atol=1e-9)


def test_masking_micro_batches_and_all_masked():
    zs, zt, y = _inputs(B=4, T=5, seed=8)
    mask = ref.ragged_mask([5, 0, 2, 3], 5)
    y = torch.where(mask, y, torch.full_like(y, -100))  # masked ids are never read
    garbage = zs.clone()
    garbage[~mask] = float("nan")
    full = garbage.clone().requires_grad_(True)
    loss = sampled_token_advantage(full, zt, y, mask)
    assert loss.item() == pytest.approx(ref.advantage(zs, zt, y.clamp(min=0), mask), rel=1e-12)
    loss.backward()
    assert (full.grad[~mask] == 0).all() and torch.isfinite(full.grad).all()
    n = int(mask.sum())
    split = garbage.clone().requires_grad_(True)
    for rows in (slice(0, 2), slice(2, 4)):
        sampled_token_advantage(split[rows], zt[rows], y[rows], mask[rows], num_tokens=n).backward()
    torch.testing.assert_close(split.grad, full.grad, rtol=1e-12, atol=1e-15)
    z = zs.clone().requires_grad_(True)
    none = sampled_token_advantage(z, zt, y, torch.zeros_like(mask))
    none.backward()
    assert none.item() == 0.0 and (z.grad == 0).all()


@pytest.mark.parametrize("tau", [1.0, 0.7])
def test_metrics_match_naive_reference(tau):
    zs, zt, y = _inputs(seed=9)
    m = token_metrics(zs, zt, y, MASK, temperature=tau)
    assert m["kl_estimate"].item() == pytest.approx(ref.kl_estimate_mean(zs, zt, y, MASK, tau), rel=1e-12)
    assert m["student_entropy"].item() == pytest.approx(ref.entropy_mean(zs, MASK, tau), rel=1e-12)
    assert entropy(zs, MASK, temperature=tau).item() == pytest.approx(ref.entropy_mean(zs, MASK, tau), rel=1e-12)
    s_y = torch.log_softmax(zs / tau, -1).gather(-1, y[..., None]).squeeze(-1)
    t_y = torch.log_softmax(zt / tau, -1).gather(-1, y[..., None]).squeeze(-1)
    assert kl_estimate(s_y, t_y, MASK).item() == pytest.approx(ref.kl_estimate_mean(zs, zt, y, MASK, tau), rel=1e-12)
    assert kl_estimate(s_y, t_y, torch.zeros_like(MASK)).item() == 0.0
    z = zs.clone().requires_grad_(True)
    assert not token_metrics(z, zt, y, MASK)["kl_estimate"].requires_grad


@pytest.mark.parametrize(
    "tokens, kwargs, name",
    [
        (torch.zeros(3, 4, dtype=torch.long), {}, "tokens"),
        (torch.zeros(3, 5), {}, "tokens"),
        (torch.full((3, 5), V), {}, "tokens"),
        (torch.full((3, 5), -1), {}, "tokens"),
        (torch.zeros(3, 5, dtype=torch.long), {"temperature": 0.0}, "temperature"),
        (torch.zeros(3, 5, dtype=torch.long), {"num_tokens": -3}, "num_tokens"),
    ],
)
def test_bad_input_names_the_argument(tokens, kwargs, name):
    with pytest.raises(ValueError, match=name):
        sampled_token_advantage(torch.zeros(3, 5, V), torch.zeros(3, 5, V), tokens, **kwargs)
    with pytest.raises(ValueError, match="teacher_logits"):
        sampled_token_advantage(torch.zeros(3, 5, V), torch.zeros(3, 5, V + 2), torch.zeros(3, 5, dtype=torch.long))
