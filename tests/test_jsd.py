"""generalized_jsd on plain logits: naive reference, identities, masking, reduction, gradients."""
import math

import pytest
import torch

import loss_reference as ref
from losses import generalized_jsd

BETAS = [0.0, 0.1, 0.5, 0.9, 1.0]
V = 7


def _pair(B=3, T=5, seed=0, dtype=torch.float64):
    """Student and teacher logits (B, T, V), each from its own generator (seeds seed and seed + 100)."""
    return ref.random_logits((B, T), V, seed, dtype), ref.random_logits((B, T), V, seed + 100, dtype)


MASK = ref.ragged_mask([5, 2, 1], 5)  # unequal valid counts per row


@pytest.mark.parametrize("beta", BETAS)
@pytest.mark.parametrize("tau", [1.0, 2.0])
@pytest.mark.parametrize("masked", [False, True])
def test_matches_naive_reference(beta, tau, masked):
    zs, zt = _pair()
    mask = MASK if masked else None
    expected = ref.jsd(zs, zt, mask, beta, tau)
    got64 = generalized_jsd(zs, zt, mask, beta=beta, temperature=tau)
    assert got64.dtype == torch.float64
    assert abs(got64.item() - expected) <= 1e-12 * abs(expected)
    got32 = generalized_jsd(zs.float(), zt.float(), mask, beta=beta, temperature=tau)
    assert got32.dtype == torch.float32
    assert abs(got32.item() - expected) <= 1e-6 * abs(expected)


@pytest.mark.parametrize("beta", BETAS)
def test_equal_distributions_give_zero(beta):
    zs, _ = _pair(dtype=torch.float32)
    assert abs(generalized_jsd(zs, zs.clone(), beta=beta).item()) < 1e-6
    # a shift of the logits leaves the distribution unchanged
    assert abs(generalized_jsd(zs, zs + 3.0, beta=beta, temperature=2.0).item()) < 1e-6


@pytest.mark.parametrize("beta", [0.1, 0.3, 0.5, 0.9])
def test_swap_symmetry(beta):
    zs, zt = _pair()
    a = generalized_jsd(zs, zt, MASK, beta=beta)
    b = generalized_jsd(zt, zs, MASK, beta=1.0 - beta)
    torch.testing.assert_close(a, b, rtol=1e-12, atol=0)


def test_half_beta_symmetric_and_bounded_by_ln2():
    zs, zt = ref.random_logits((4, 6), V, 3, scale=30.0), ref.random_logits((4, 6), V, 4, scale=30.0)  # near-disjoint
    per_token = [
        generalized_jsd(zs[i : i + 1, j : j + 1], zt[i : i + 1, j : j + 1], beta=0.5).item()
        for i in range(4) for j in range(6)
    ]
    assert max(per_token) <= math.log(2) + 1e-12
    assert max(per_token) > 0.6  # the bound is nearly attained, so the check has teeth
    torch.testing.assert_close(generalized_jsd(zs, zt, beta=0.5), generalized_jsd(zt, zs, beta=0.5), rtol=1e-12, atol=0)


def test_endpoints_are_the_kl_special_cases():
    zs, zt = _pair()
    fwd = sum(ref.kl_list(ref.log_softmax_list(b), ref.log_softmax_list(a))
              for a, b in zip(zs.reshape(-1, V).tolist(), zt.reshape(-1, V).tolist())) / 15
    rev = sum(ref.kl_list(ref.log_softmax_list(a), ref.log_softmax_list(b))
              for a, b in zip(zs.reshape(-1, V).tolist(), zt.reshape(-1, V).tolist())) / 15
    assert generalized_jsd(zs, zt, beta=0.0).item() == pytest.approx(fwd, rel=1e-12)
    assert generalized_jsd(zs, zt, beta=1.0).item() == pytest.approx(rev, rel=1e-12)
    # TRL's deliberate discontinuity: the general formula tends to 0 near the ends
    assert generalized_jsd(zs, zt, beta=1e-6).item() < 1e-4 * fwd
    assert generalized_jsd(zs, zt, beta=1 - 1e-6).item() < 1e-4 * rev


@pytest.mark.parametrize("beta", [0.0, 0.5, 1.0])
def test_temperature_divides_logits(beta):
    zs, zt = _pair()
    a = generalized_jsd(zs, zt, MASK, beta=beta, temperature=2.5)
    b = generalized_jsd(zs / 2.5, zt / 2.5, MASK, beta=beta, temperature=1.0)
    torch.testing.assert_close(a, b, rtol=1e-12, atol=0)
    assert abs(a.item() - generalized_jsd(zs, zt, MASK, beta=beta).item()) > 1e-3  # no tau^2, but tau matters


@pytest.mark.parametrize("beta", [0.0, 0.5, 1.0])
def test_masked_positions_give_zero_loss_and_gradient(beta):
    zs, zt = _pair()
    garbage_s, garbage_t = zs.clone(), zt.clone()
    garbage_s[~MASK] = float("nan")
    garbage_t[~MASK] = float("inf")
    garbage_s.requires_grad_(True)
    loss = generalized_jsd(garbage_s, garbage_t, MASK, beta=beta)
    torch.testing.assert_close(loss, generalized_jsd(zs, zt, MASK, beta=beta), rtol=1e-14, atol=0)
    loss.backward()
    assert torch.isfinite(garbage_s.grad).all()
    assert (garbage_s.grad[~MASK] == 0).all()
    assert (garbage_s.grad[MASK].abs().sum(-1) > 0).all()


@pytest.mark.parametrize("beta", [0.0, 0.5, 1.0])
def test_micro_batch_gradients_sum_to_full_batch(beta):
    zs, zt = _pair(B=6, T=5, seed=7)
    mask = ref.ragged_mask([5, 1, 3, 0, 4, 2], 5)
    n = int(mask.sum())
    full = zs.clone().requires_grad_(True)
    generalized_jsd(full, zt, mask, beta=beta).backward()
    split = zs.clone().requires_grad_(True)
    total = 0.0
    for rows in (slice(0, 1), slice(1, 4), slice(4, 6)):
        part = generalized_jsd(split[rows], zt[rows], mask[rows], beta=beta, num_tokens=n)
        part.backward()
        total += part.item()
    assert total == pytest.approx(generalized_jsd(zs, zt, mask, beta=beta).item(), rel=1e-12)
    torch.testing.assert_close(split.grad, full.grad, rtol=1e-12, atol=1e-15)
    # without the global count each micro-batch would be its own mean: a different gradient
    legacy = generalized_jsd(zs[:1], zt[:1], mask[:1], beta=beta)
    counted = generalized_jsd(zs[:1], zt[:1], mask[:1], beta=beta, num_tokens=n)
    assert abs(legacy.item() * 5 / n - counted.item()) < 1e-12


@pytest.mark.parametrize("num_tokens", [None, 4])
def test_all_masked_gives_zero_and_finite_zero_gradient(num_tokens):
    zs, zt = _pair(dtype=torch.float32)
    zs.requires_grad_(True)
    loss = generalized_jsd(zs, zt, torch.zeros(3, 5, dtype=torch.bool), num_tokens=num_tokens)
    assert loss.item() == 0.0
    loss.backward()
    assert (zs.grad == 0).all()


@pytest.mark.parametrize("beta", [0.0, 0.3, 1.0])
@pytest.mark.parametrize("tau", [1.0, 2.0])
def test_gradcheck(beta, tau):
    zs, zt = ref.random_logits((2, 3), 5, 1), ref.random_logits((2, 3), 5, 2)
    mask = ref.ragged_mask([3, 2], 3)
    zs.requires_grad_(True)
    assert torch.autograd.gradcheck(lambda z: generalized_jsd(z, zt, mask, beta=beta, temperature=tau), (zs,))


@pytest.mark.parametrize("beta", [0.0, 0.3, 0.5, 1.0])
@pytest.mark.parametrize("tau", [1.0, 2.0])
@pytest.mark.parametrize("num_tokens", [None, 20])
def test_closed_form_student_gradient(beta, tau, num_tokens):
    """dL/dz = (1 / (D tau)) * S * (r - sum_v S r) at valid positions (S - T for beta = 0), 0 elsewhere."""
    zs, zt = _pair(seed=5)
    z = zs.clone().requires_grad_(True)
    generalized_jsd(z, zt, MASK, beta=beta, temperature=tau, num_tokens=num_tokens).backward()
    s, t = torch.log_softmax(zs / tau, -1), torch.log_softmax(zt / tau, -1)
    S, T = s.exp(), t.exp()
    if beta == 0.0:
        per_token = S - T
    else:
        if beta == 1.0:
            r = s - t
        else:
            r = (1 - beta) * (s - torch.log(beta * T + (1 - beta) * S))
        per_token = S * (r - (S * r).sum(-1, keepdim=True))
    D = num_tokens if num_tokens is not None else int(MASK.sum())
    expected = torch.where(MASK[..., None], per_token / (D * tau), torch.zeros(()))
    torch.testing.assert_close(z.grad, expected, rtol=1e-10, atol=1e-14)


def test_teacher_gets_no_gradient_and_bf16_runs_in_fp32():
    zs, zt = _pair(dtype=torch.float32)
    zs.requires_grad_(True)
    zt.requires_grad_(True)
    generalized_jsd(zs, zt).backward()
    assert zt.grad is None and zs.grad is not None
    bs, bt = zs.detach().bfloat16(), zt.detach().bfloat16()
    out = generalized_jsd(bs, bt, MASK)
    assert out.dtype == torch.float32
    torch.testing.assert_close(out, generalized_jsd(bs.float(), bt.float(), MASK), rtol=0, atol=0)


@pytest.mark.parametrize(
    "kwargs, teacher_shape, mask, name",
    [
        ({}, (3, 5, V + 1), None, "teacher_logits"),
        ({}, (3, 4, V), None, "teacher_logits"),
        ({"beta": -0.1}, (3, 5, V), None, "beta"),
        ({"beta": 1.5}, (3, 5, V), None, "beta"),
        ({"temperature": 0.0}, (3, 5, V), None, "temperature"),
        ({"temperature": -1.0}, (3, 5, V), None, "temperature"),
        ({"num_tokens": 0}, (3, 5, V), None, "num_tokens"),
        ({}, (3, 5, V), torch.ones(3, 4, dtype=torch.bool), "mask"),
        ({}, (3, 5, V), torch.ones(3, 5), "mask"),
    ],
)
def test_bad_input_names_the_argument(kwargs, teacher_shape, mask, name):
    with pytest.raises(ValueError, match=name):
        generalized_jsd(torch.zeros(3, 5, V), torch.zeros(teacher_shape), mask, **kwargs)
