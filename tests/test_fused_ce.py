"""fused_linear_cross_entropy (SFT loss) == plain CE on hidden @ weight.T."""
import pytest
import torch
import torch.nn.functional as F

import loss_reference as ref
from losses import fused_linear_cross_entropy

B, T, H, V = 3, 6, 8, 23
LENGTHS = [6, 2, 3]


def _inputs(seed=0, dtype=torch.float32, three_d=True):
    """(hidden, weight, targets, mask) of this file's shapes; (B * T,) leading dims where not three_d."""
    return ref.random_linear_inputs((B, T), H, V, LENGTHS, seed=seed, dtype=dtype, flat=not three_d)


@pytest.mark.parametrize("chunk_size", [1, 7, 64, None])
@pytest.mark.parametrize("three_d", [True, False])
@pytest.mark.parametrize("masked", [True, False])
def test_fused_ce_equals_plain(chunk_size, three_d, masked):
    hidden, weight, targets, mask = _inputs(seed=1, three_d=three_d)
    mask = mask if masked else None
    expected = ref.cross_entropy(hidden.double() @ weight.double().T, targets, mask)
    h64, w64 = hidden.double().requires_grad_(True), weight.double().requires_grad_(True)
    g64 = torch.autograd.grad(ref.torch_cross_entropy(h64 @ w64.T, targets, mask), (h64, w64))
    h, w = hidden.clone().requires_grad_(True), weight.clone().requires_grad_(True)
    loss = fused_linear_cross_entropy(h, w, targets, mask, chunk_size=chunk_size)
    assert abs(loss.item() - expected) <= 1e-6 * expected
    gh, gw = torch.autograd.grad(loss, (h, w))
    assert (gh - g64[0]).abs().max() <= 1e-5 and (gw - g64[1]).abs().max() <= 1e-5
    flat_mask = None if mask is None else mask.reshape(-1)
    z = (hidden @ weight.T).reshape(-1, V)
    plain = F.cross_entropy(z if flat_mask is None else z[flat_mask], targets.reshape(-1) if flat_mask is None
                            else targets.reshape(-1)[flat_mask])
    torch.testing.assert_close(loss, plain, rtol=1e-6, atol=0)


def test_gradcheck():
    hidden, weight, targets, mask = _inputs(seed=2, dtype=torch.float64)
    h, w = hidden[:2, :4].clone().requires_grad_(True), weight[:9].clone().requires_grad_(True)
    def fn(a, b):
        return fused_linear_cross_entropy(a, b, targets[:2, :4] % 9, mask[:2, :4], chunk_size=3)

    assert torch.autograd.gradcheck(fn, (h, w))


def test_bf16_inputs():
    hidden, weight, targets, mask = _inputs(seed=3)
    out = {}
    for dtype in (torch.bfloat16, torch.float32):
        h, w = hidden.to(dtype).requires_grad_(True), weight.to(dtype).requires_grad_(True)
        loss = fused_linear_cross_entropy(h, w, targets, mask, chunk_size=4)
        out[dtype] = (loss, *torch.autograd.grad(loss, (h, w)))
    (l16, gh16, gw16), (l32, gh32, gw32) = out[torch.bfloat16], out[torch.float32]
    assert l16.dtype == torch.float32 and gh16.dtype == gw16.dtype == torch.bfloat16
    torch.testing.assert_close(l16, l32, rtol=2e-2, atol=1e-3)
    for g16, g32 in ((gh16, gh32), (gw16, gw32)):
        assert (g16.float() - g32).abs().max() <= 3e-2 * g32.abs().max()


def test_masked_targets_ignored_all_masked_micro_batches_and_metrics():
    hidden, weight, targets, mask = _inputs(seed=4)
    targets = torch.where(mask, targets, torch.full_like(targets, -100))
    garbage = hidden.clone()
    garbage[~mask] = float("inf")
    h, w = garbage.clone().requires_grad_(True), weight.clone().requires_grad_(True)
    loss, metrics = fused_linear_cross_entropy(h, w, targets, mask, return_metrics=True)
    loss.backward()
    assert torch.isfinite(h.grad).all() and (h.grad[~mask] == 0).all()
    z = (hidden @ weight.T)[mask]
    assert metrics["entropy"].item() == pytest.approx(ref.entropy_mean(z), rel=1e-5)
    assert metrics["accuracy"].item() == pytest.approx((z.argmax(-1) == targets[mask]).double().mean().item())
    n = int(mask.sum())
    h2, w2 = garbage.clone().requires_grad_(True), weight.clone().requires_grad_(True)
    for rows in (slice(0, 2), slice(2, 3)):
        fused_linear_cross_entropy(h2[rows], w2, targets[rows], mask[rows], num_tokens=n, chunk_size=2).backward()
    torch.testing.assert_close(h2.grad, h.grad, rtol=1e-6, atol=1e-7)
    torch.testing.assert_close(w2.grad, w.grad, rtol=1e-6, atol=1e-7)
    h3, w3 = hidden.clone().requires_grad_(True), weight.clone().requires_grad_(True)
    none = fused_linear_cross_entropy(h3, w3, targets, torch.zeros_like(mask))
    none.backward()
    assert none.item() == 0.0 and (h3.grad == 0).all() and (w3.grad == 0).all()


@pytest.mark.parametrize(
    "change, name",
    [
        ({"weight": torch.zeros(V, H + 1)}, "weight"),
        ({"weight": torch.zeros(V, H, dtype=torch.float64)}, "weight"),
        ({"hidden": torch.zeros(H)}, "hidden"),
        ({"targets": torch.zeros(B, T + 1, dtype=torch.long)}, "targets"),
        ({"targets": torch.zeros(B, T)}, "targets"),
        ({"targets": torch.full((B, T), V)}, "targets"),
        ({"mask": torch.ones(B, T)}, "mask"),
        ({"chunk_size": -1}, "chunk_size"),
        ({"num_tokens": 0.0}, "num_tokens"),
    ],
)
def test_bad_input_names_the_argument(change, name):
    args = dict(zip(["hidden", "weight", "targets", "mask"], _inputs()))
    kw = {k: change.pop(k) for k in ("chunk_size", "num_tokens") if k in change}
    args.update(change)
    with pytest.raises(ValueError, match=name):
        fused_linear_cross_entropy(args["hidden"], args["weight"], args["targets"], args["mask"], **kw)
