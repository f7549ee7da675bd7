"""The per-sequence average (``train.loss_norm=sequence``, the paper's equations): per-position
weights 1 / |y_b| in every loss, plain and fused, against a float64 reference written from the
definition (1 / |batch|) sum_b (1 / |y_b|) sum_n l_bn."""
import pytest
import torch

import loss_reference as ref
from losses import (
    fused_linear_advantage,
    fused_linear_cross_entropy,
    fused_linear_jsd,
    generalized_jsd,
    sampled_token_advantage,
    sequence_weights,
)

B, T, H, K, V = 3, 7, 8, 12, 19
LENGTHS = [7, 2, 4]


def _inputs(seed=0):
    """(hs, ws, ht, wt, y, mask) of this file's shapes, float64."""
    return ref.random_linear_inputs((B, T), H, V, LENGTHS, teacher_hidden=K, seed=seed)


def _token_losses(kind, zs, zt, y, b, beta=0.5, tau=1.0):
    """Python float64 per-token losses of row b's valid positions (loss_reference, one token at a time)."""
    out = []
    for n in range(LENGTHS[b]):
        s_row, t_row = zs[b, n].tolist(), zt[b, n].tolist()
        if kind == "jsd":
            out.append(ref.jsd_token(s_row, t_row, beta, tau))
        elif kind == "advantage":
            s, t = ref.log_softmax_list(s_row, tau), ref.log_softmax_list(t_row, tau)
            out.append(-(t[y[b, n]] - s[y[b, n]]) * s[y[b, n]])
        else:
            out.append(-ref.log_softmax_list(s_row)[y[b, n]])
    return out


def _sequence_reference(kind, zs, zt, y, **kw):
    means = [sum(ls) / len(ls) for ls in (_token_losses(kind, zs, zt, y, b, **kw) for b in range(B))]
    return sum(means) / B


def _fused(kind, h, w, ht, wt, y, mask, **kw):
    if kind == "jsd":
        return fused_linear_jsd(h, w, ht, wt, mask, chunk_size=3, **kw)
    if kind == "advantage":
        return fused_linear_advantage(h, w, ht, wt, y, mask, chunk_size=3, **kw)
    return fused_linear_cross_entropy(h, w, y, mask, chunk_size=3, **kw)


def _plain(kind, zs, zt, y, mask, **kw):
    if kind == "jsd":
        return generalized_jsd(zs, zt, mask, **kw)
    if kind == "advantage":
        return sampled_token_advantage(zs, zt, y, mask, **kw)
    z = torch.log_softmax(zs, -1).gather(-1, y[..., None]).squeeze(-1)  # (B, T)
    w = kw.get("weights")
    return -(z[mask] * (1.0 if w is None else w[mask])).sum() / kw["num_tokens"]


def test_sequence_weights():
    w = sequence_weights(ref.ragged_mask([3, 1, 0], 4))
    assert torch.allclose(w, torch.tensor([[1 / 3] * 3 + [0.0], [1.0, 0, 0, 0], [0.0] * 4]))
    assert w.dtype == torch.float32
    with pytest.raises(ValueError, match="mask: expected a .B, T. bool tensor"):
        sequence_weights(torch.ones(2, 3))


@pytest.mark.parametrize("kind", ["jsd", "advantage", "ce"])
def test_plain_and_fused_equal_the_float64_reference(kind):
    hs, ws, ht, wt, y, mask = _inputs()
    zs, zt = hs @ ws.T, ht @ wt.T
    expected = _sequence_reference(kind, zs, zt, y)
    kw = dict(weights=sequence_weights(mask, torch.float64), num_tokens=B)
    zs_ = zs.clone().requires_grad_(True)
    plain = _plain(kind, zs_, zt, y, mask, **kw)
    assert abs(plain.item() - expected) <= 1e-12 * abs(expected)
    h, w = hs.clone().requires_grad_(True), ws.clone().requires_grad_(True)
    fused = _fused(kind, h, w, ht, wt, y, mask, **kw)
    assert abs(fused.item() - expected) <= 1e-12 * abs(expected)
    # the fused gradients equal autograd through the plain loss (float64)
    h64, w64 = hs.clone().requires_grad_(True), ws.clone().requires_grad_(True)
    g_ref = torch.autograd.grad(_plain(kind, h64 @ w64.T, zt, y, mask, **kw), (h64, w64))
    for a, b in zip(torch.autograd.grad(fused, (h, w)), g_ref):
        assert (a - b).abs().max() <= 1e-12


@pytest.mark.parametrize("kind", ["jsd", "advantage", "ce"])
def test_a_short_and_a_long_sequence_weigh_as_expected(kind):
    """global = sum of the 2 + 7 token losses / 9; sequence = (mean of the 2 + mean of the 7) / 2."""
    hs, ws, ht, wt, y, _ = _inputs(seed=1)
    hs, ht, y = hs[:2].flip(0), ht[:2].flip(0), y[:2].flip(0)  # rows of 2 and 7 valid positions
    global LENGTHS
    saved, LENGTHS = LENGTHS, [2, 7]
    try:
        mask = ref.ragged_mask(LENGTHS, T)
        zs, zt = hs @ ws.T, ht @ wt.T
        short, long = (_token_losses(kind, zs, zt, y, b) for b in range(2))
        glob = _fused(kind, hs, ws, ht, wt, y, mask, num_tokens=9)
        seq = _fused(kind, hs, ws, ht, wt, y, mask, weights=sequence_weights(mask, torch.float64), num_tokens=2)
        assert abs(glob.item() - (sum(short) + sum(long)) / 9) <= 1e-12
        assert abs(seq.item() - (sum(short) / 2 + sum(long) / 7) / 2) <= 1e-12
        # the same token losses, weighted 1/9 each against 1/4 (short) and 1/14 (long)
        assert abs(seq.item() - (sum(short) / 4 + sum(long) / 14)) <= 1e-12
        assert abs(seq.item() - glob.item()) > 1e-3
    finally:
        LENGTHS = saved


@pytest.mark.parametrize("kind", ["jsd", "advantage", "ce"])
def test_micro_batches_add_up_to_the_batch(kind):
    """Each micro-batch's weights from its own rows, D = the batch's sequence count: the losses and
    gradients of any split add up to the whole batch's (what makes the run split-invariant)."""
    hs, ws, ht, wt, y, mask = _inputs(seed=2)
    w_all = sequence_weights(mask, torch.float64)
    h, w = hs.clone().requires_grad_(True), ws.clone().requires_grad_(True)
    whole = _fused(kind, h, w, ht, wt, y, mask, weights=w_all, num_tokens=B)
    g_whole = torch.autograd.grad(whole, (h, w))
    total, grads = 0.0, [torch.zeros_like(hs), torch.zeros_like(ws)]
    for rows in ([0], [1, 2]):
        h, w = hs[rows].clone().requires_grad_(True), ws.clone().requires_grad_(True)
        part = _fused(kind, h, w, ht[rows], wt, y[rows], mask[rows],
                      weights=sequence_weights(mask[rows], torch.float64), num_tokens=B)
        gh, gw = torch.autograd.grad(part, (h, w))
        total += part.item()
        grads[0][rows] += gh
        grads[1] += gw
    assert abs(total - whole.item()) <= 1e-12
    assert (grads[0] - g_whole[0]).abs().max() <= 1e-12 and (grads[1] - g_whole[1]).abs().max() <= 1e-12


def test_gradcheck_with_weights():
    hs, ws, ht, wt, y, mask = _inputs(seed=3)
    weights = sequence_weights(mask, torch.float64)
    h, w = hs.clone().requires_grad_(True), ws.clone().requires_grad_(True)
    assert torch.autograd.gradcheck(lambda a, b: fused_linear_jsd(a, b, ht, wt, mask, weights=weights, num_tokens=B,
                                                                  chunk_size=4), (h, w))


def test_bad_weights_name_the_argument():
    hs, ws, ht, wt, y, mask = _inputs()
    with pytest.raises(ValueError, match="weights: expected shape"):
        fused_linear_jsd(hs, ws, ht, wt, mask, weights=torch.ones(B, T + 1, dtype=torch.float64))
    with pytest.raises(ValueError, match="weights: expected a floating-point tensor"):
        generalized_jsd(hs @ ws.T, ht @ wt.T, mask, weights=mask)
