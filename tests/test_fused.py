"""fused_linear_jsd / fused_linear_advantage == the plain losses on hidden @ weight.T (L1 tolerances)."""
import pytest
import torch
from torch.utils._python_dispatch import TorchDispatchMode

import loss_reference as ref
from losses import (
    fused_linear_advantage,
    fused_linear_jsd,
    generalized_jsd,
    sampled_token_advantage,
    token_metrics,
)

B, T, H, K, V = 3, 6, 8, 12, 23  # teacher hidden K != student hidden H
LENGTHS = [6, 2, 3]


def _inputs(seed=0, dtype=torch.float32, three_d=True):
    """(hs, ws, ht, wt, y, mask) of this file's shapes; (B * T,) leading dims where not three_d."""
    return ref.random_linear_inputs((B, T), H, V, LENGTHS, teacher_hidden=K, seed=seed, dtype=dtype,
                                    flat=not three_d)


def _grads(loss, *xs):
    return torch.autograd.grad(loss, xs)


def _check_case(fused, plain, naive, dtype_inputs, chunk_size):
    hs, ws, ht, wt, y, mask = dtype_inputs
    hs64, ws64 = hs.double().requires_grad_(True), ws.double().requires_grad_(True)
    expected = naive(hs.double() @ ws.double().T, ht.double() @ wt.double().T)
    g64 = _grads(plain(hs64 @ ws64.T, ht.double() @ wt.double().T), hs64, ws64)
    h, w = hs.clone().requires_grad_(True), ws.clone().requires_grad_(True)
    loss = fused(h, w, chunk_size)
    assert loss.dtype == torch.float32 and loss.dim() == 0
    assert abs(loss.item() - expected) <= 1e-6 * abs(expected)  # L1
    gh, gw = _grads(loss, h, w)
    assert gh.dtype == hs.dtype and gw.dtype == ws.dtype and gh.shape == hs.shape
    assert (gh - g64[0]).abs().max() <= 1e-5 and (gw - g64[1]).abs().max() <= 1e-5  # L1
    assert gw.abs().max() > 1e-3
    return gh


@pytest.mark.parametrize("beta", [0.0, 0.1, 0.5, 0.9, 1.0])
@pytest.mark.parametrize("tau", [1.0, 2.0])
@pytest.mark.parametrize("chunk_size", [1, 7, 64, None])
@pytest.mark.parametrize("three_d", [True, False])
def test_fused_jsd_equals_plain(beta, tau, chunk_size, three_d):
    hs, ws, ht, wt, y, mask = inputs = _inputs(seed=1, three_d=three_d)
    gh = _check_case(
        lambda h, w, c: fused_linear_jsd(h, w, ht, wt, mask, beta=beta, temperature=tau, chunk_size=c),
        lambda zs, zt: generalized_jsd(zs, zt, mask, beta=beta, temperature=tau),
        lambda zs, zt: ref.jsd(zs, zt, mask, beta, tau),
        inputs, chunk_size,
    )
    assert (gh[~mask] == 0).all()


@pytest.mark.parametrize("tau", [1.0, 0.7, 2.0])
@pytest.mark.parametrize("chunk_size", [1, 7, 64, None])
@pytest.mark.parametrize("three_d", [True, False])
def test_fused_advantage_equals_plain(tau, chunk_size, three_d):
    hs, ws, ht, wt, y, mask = inputs = _inputs(seed=2, three_d=three_d)
    _check_case(
        lambda h, w, c: fused_linear_advantage(h, w, ht, wt, y, mask, temperature=tau, chunk_size=c),
        lambda zs, zt: sampled_token_advantage(zs, zt, y, mask, temperature=tau),
        lambda zs, zt: ref.advantage(zs, zt, y, mask, tau),
        inputs, chunk_size,
    )


@pytest.mark.parametrize("which", ["jsd", "advantage"])
def test_bf16_inputs(which):
    hs, ws, ht, wt, y, mask = _inputs(seed=3)

    def run(dtype, chunk):
        h, w = hs.to(dtype).requires_grad_(True), ws.to(dtype).requires_grad_(True)
        a, b = ht.to(dtype), wt.to(dtype)
        if which == "jsd":
            loss = fused_linear_jsd(h, w, a, b, mask, chunk_size=chunk)
        else:
            loss = fused_linear_advantage(h, w, a, b, y, mask, temperature=0.7, chunk_size=chunk)
        return (loss, *_grads(loss, h, w))

    loss16, gh16, gw16 = run(torch.bfloat16, 5)
    loss32, gh32, gw32 = run(torch.float32, 5)
    assert loss16.dtype == torch.float32 and gh16.dtype == gw16.dtype == torch.bfloat16
    torch.testing.assert_close(loss16, loss32, rtol=2e-2, atol=1e-3)
    for g16, g32 in ((gh16, gh32), (gw16, gw32)):  # bf16 logits carry ~3 significant digits
        assert (g16.float() - g32).abs().max() <= 3e-2 * g32.abs().max()
    # the plain path on bf16 logits (bf16 matmul, fp32 softmax) agrees closer still
    zs, zt = hs.bfloat16() @ ws.bfloat16().T, ht.bfloat16() @ wt.bfloat16().T
    if which == "jsd":
        plain = generalized_jsd(zs, zt, mask)
    else:
        plain = sampled_token_advantage(zs, zt, y, mask, temperature=0.7)
    torch.testing.assert_close(loss16, plain, rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("beta", [0.0, 0.5, 1.0])
def test_gradcheck_fused_jsd(beta):
    hs, ws, ht, wt, y, mask = _inputs(seed=4, dtype=torch.float64)
    h, w = hs[:2, :4].clone().requires_grad_(True), ws[:9].clone().requires_grad_(True)
    def fn(a, b):
        return fused_linear_jsd(a, b, ht[:2, :4], wt[:9], mask[:2, :4], beta=beta, temperature=2.0, chunk_size=3)

    assert torch.autograd.gradcheck(fn, (h, w))


def test_advantage_gradient_matches_plain_in_float64():
    # gradcheck does not apply to the stop-gradient loss (test_advantage.py checks the plain one
    # against frozen-advantage finite differences); the fused one must equal the plain one.
    hs, ws, ht, wt, y, mask = _inputs(seed=5, dtype=torch.float64)
    h, w = hs.clone().requires_grad_(True), ws.clone().requires_grad_(True)
    fused = _grads(fused_linear_advantage(h, w, ht, wt, y, mask, chunk_size=4), h, w)
    plain = _grads(sampled_token_advantage(h @ w.T, ht @ wt.T, y, mask), h, w)
    for a, b in zip(fused, plain):
        torch.testing.assert_close(a, b, rtol=1e-12, atol=1e-14)


def test_masked_rows_skipped_all_masked_and_micro_batches():
    hs, ws, ht, wt, y, mask = _inputs(seed=6)
    garbage = hs.clone()
    garbage[~mask] = float("nan")
    y = torch.where(mask, y, torch.full_like(y, -100))
    h, w = garbage.clone().requires_grad_(True), ws.clone().requires_grad_(True)
    loss = fused_linear_jsd(h, w, ht, wt, mask, chunk_size=4)
    loss.backward()
    assert torch.isfinite(loss) and torch.isfinite(h.grad).all() and (h.grad[~mask] == 0).all()
    h2, w2 = garbage.clone().requires_grad_(True), ws.clone().requires_grad_(True)
    n = int(mask.sum())
    for rows in (slice(0, 1), slice(1, 3)):
        fused_linear_advantage(h2[rows], w2, ht[rows], wt, y[rows], mask[rows], num_tokens=n, chunk_size=3).backward()
    h3, w3 = garbage.clone().requires_grad_(True), ws.clone().requires_grad_(True)
    fused_linear_advantage(h3, w3, ht, wt, y, mask).backward()
    torch.testing.assert_close(h2.grad, h3.grad, rtol=1e-6, atol=1e-7)
    torch.testing.assert_close(w2.grad, w3.grad, rtol=1e-6, atol=1e-7)
    h4, w4 = hs.clone().requires_grad_(True), ws.clone().requires_grad_(True)
    none = fused_linear_jsd(h4, w4, ht, wt, torch.zeros_like(mask))
    none.backward()
    assert none.item() == 0.0 and (h4.grad == 0).all() and (w4.grad == 0).all()


def test_backward_scales_by_incoming_gradient_teacher_gets_none_and_no_grad_mode():
    hs, ws, ht, wt, y, mask = _inputs(seed=7)
    h, w = hs.clone().requires_grad_(True), ws.clone().requires_grad_(True)
    a, b = ht.clone().requires_grad_(True), wt.clone().requires_grad_(True)
    loss = fused_linear_jsd(h, w, a, b, mask, beta=0.3)
    g1 = _grads(loss, h, w)
    (3.0 * fused_linear_jsd(h, w, a, b, mask, beta=0.3)).backward()
    torch.testing.assert_close(h.grad, 3 * g1[0])
    torch.testing.assert_close(w.grad, 3 * g1[1])
    assert a.grad is None and b.grad is None
    with torch.no_grad():
        again = fused_linear_jsd(h, w, a, b, mask, beta=0.3)
    assert not again.requires_grad and again.item() == pytest.approx(loss.item(), rel=1e-6)


@pytest.mark.parametrize("tau", [1.0, 0.7])
def test_metrics_on_the_fly_match_token_metrics(tau):
    hs, ws, ht, wt, y, mask = _inputs(seed=8)
    expected = token_metrics(hs @ ws.T, ht @ wt.T, y, mask, temperature=tau)
    _, m_adv = fused_linear_advantage(hs, ws, ht, wt, y, mask, temperature=tau, chunk_size=4, return_metrics=True)
    _, m_jsd = fused_linear_jsd(hs, ws, ht, wt, mask, temperature=tau, chunk_size=5, tokens=y, return_metrics=True)
    for m in (m_adv, m_jsd):
        assert set(m) == {"kl_estimate", "student_entropy"}
        for key in m:
            torch.testing.assert_close(m[key], expected[key], rtol=1e-5, atol=1e-6)
    _, m_plain = fused_linear_jsd(hs, ws, ht, wt, mask, return_metrics=True)
    assert set(m_plain) == {"student_entropy"}


class _LargestOutput(TorchDispatchMode):
    def __init__(self):
        super().__init__()
        self.largest = 0

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        out = func(*args, **(kwargs or {}))
        for x in out if isinstance(out, (tuple, list)) else (out,):
            if isinstance(x, torch.Tensor):
                self.largest = max(self.largest, x.numel())
        return out


@pytest.mark.parametrize("which", ["jsd", "advantage"])
def test_never_materialises_full_logits(which):
    g = torch.Generator().manual_seed(9)
    n, v, c = 200, 50, 8
    h, w = torch.randn(n, 4, generator=g).requires_grad_(True), torch.randn(v, 4, generator=g).requires_grad_(True)
    a, b = torch.randn(n, 5, generator=g), torch.randn(v, 5, generator=g)
    y = torch.randint(0, v, (n,), generator=g)
    with _LargestOutput() as mode:
        if which == "jsd":
            loss = fused_linear_jsd(h, w, a, b, chunk_size=c)
        else:
            loss = fused_linear_advantage(h, w, a, b, y, chunk_size=c)
        loss.backward()
    assert mode.largest <= max(c * v, n * 5)  # a chunk's logits or an input-sized gradient, never (n, v)
    assert mode.largest < n * v


@pytest.mark.parametrize(
    "change, name",
    [
        ({"wt": torch.zeros(V + 1, K)}, "teacher_weight"),
        ({"ws": torch.zeros(V, H + 1)}, "student_weight"),
        ({"ht": torch.zeros(B, T + 1, K)}, "teacher_hidden"),
        ({"hs": torch.zeros(1, B, T, H)}, "student_hidden"),
        ({"chunk_size": 0}, "chunk_size"),
        ({"chunk_size": 2.5}, "chunk_size"),
        ({"beta": 1.01}, "beta"),
        ({"temperature": -2.0}, "temperature"),
        ({"mask": torch.ones(B, T + 1, dtype=torch.bool)}, "mask"),
        ({"y": torch.full((B, T), V)}, "tokens"),
    ],
)
def test_bad_input_names_the_argument(change, name):
    args = dict(zip(["hs", "ws", "ht", "wt", "y", "mask"], _inputs()))
    kw = {k: change.pop(k) for k in ("chunk_size", "beta", "temperature") if k in change}
    args.update(change)
    with pytest.raises(ValueError, match=name):
        if "beta" in kw or name != "tokens":
            fused_linear_jsd(args["hs"], args["ws"], args["ht"], args["wt"], args["mask"], **kw)
        else:
            fused_linear_advantage(args["hs"], args["ws"], args["ht"], args["wt"], args["y"], args["mask"], **kw)
    if "beta" not in kw:
        with pytest.raises(ValueError, match=name):
            fused_linear_advantage(args["hs"], args["ws"], args["ht"], args["wt"], args["y"], args["mask"], **kw)


@pytest.mark.gpu
@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16])
def test_cuda_matches_cpu(dtype):
    hs, ws, ht, wt, y, mask = _inputs(seed=10)
    out = {}
    for device in ("cpu", "cuda"):
        h, w = hs.to(device, dtype).requires_grad_(True), ws.to(device, dtype).requires_grad_(True)
        loss = fused_linear_jsd(h, w, ht.to(device, dtype), wt.to(device, dtype), mask.to(device), tokens=y.to(device))
        out[device] = [x.float().cpu() for x in (loss, *_grads(loss, h, w))]
    tol = 1e-5 if dtype == torch.float32 else 3e-2
    for a, b in zip(out["cpu"], out["cuda"]):
        assert (a - b).abs().max() <= tol * max(b.abs().max().item(), 1.0)
