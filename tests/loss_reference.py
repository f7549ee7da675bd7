"""Naive references for the loss tests: Python float64 sums over the vocabulary, one token at a time.

Written from the definitions in docs/method.md ("Generalized JSD (the GKD loss)" and "Sampled-token
advantage (the RL baseline)") with ``math`` only, independent of the tensor code under test (no
torch.log_softmax, no F.kl_div). Slow by design: tiny shapes only.
Also a plain float64 torch cross-entropy used as an autograd gradient reference, and the seeded
random inputs of the loss tests (``random_logits``, ``random_linear_inputs``, ``ragged_mask``).
"""
from __future__ import annotations

import math

import torch


def log_softmax_list(z, tau: float = 1.0) -> list[float]:
    zz = [float(v) / tau for v in z]
    m = max(zz)
    lse = m + math.log(sum(math.exp(v - m) for v in zz))
    return [v - lse for v in zz]


def kl_list(p_log: list[float], q_log: list[float]) -> float:
    """KL(P || Q) = sum_v P_v (log P_v - log Q_v)."""
    return sum(math.exp(a) * (a - b) for a, b in zip(p_log, q_log))


def jsd_token(zs, zt, beta: float, tau: float = 1.0) -> float:
    s, t = log_softmax_list(zs, tau), log_softmax_list(zt, tau)
    if beta == 0.0:
        return kl_list(t, s)
    if beta == 1.0:
        return kl_list(s, t)
    log_m = [math.log(beta * math.exp(b) + (1.0 - beta) * math.exp(a)) for a, b in zip(s, t)]
    return beta * kl_list(t, log_m) + (1.0 - beta) * kl_list(s, log_m)


def _positions(logits: torch.Tensor, mask):
    V = logits.shape[-1]
    flat_mask = [True] * (logits.numel() // V) if mask is None else mask.reshape(-1).tolist()
    return flat_mask


def _reduce(total: float, count: int, num_tokens) -> float:
    return total / (num_tokens if num_tokens is not None else max(count, 1))


def jsd(student_logits, teacher_logits, mask=None, beta=0.5, tau=1.0, num_tokens=None) -> float:
    V = student_logits.shape[-1]
    zs = student_logits.detach().double().reshape(-1, V).tolist()
    zt = teacher_logits.detach().double().reshape(-1, V).tolist()
    valid = _positions(student_logits, mask)
    total = sum(jsd_token(a, b, beta, tau) for a, b, ok in zip(zs, zt, valid) if ok)
    return _reduce(total, sum(valid), num_tokens)


def advantage(student_logits, teacher_logits, tokens, mask=None, tau=1.0, num_tokens=None) -> float:
    """-(1/D) sum_n (t[y] - s[y]) * s[y]."""
    V = student_logits.shape[-1]
    zs = student_logits.detach().double().reshape(-1, V).tolist()
    zt = teacher_logits.detach().double().reshape(-1, V).tolist()
    ys = tokens.reshape(-1).tolist()
    valid = _positions(student_logits, mask)
    total = 0.0
    for a, b, y, ok in zip(zs, zt, ys, valid):
        if ok:
            s_y, t_y = log_softmax_list(a, tau)[y], log_softmax_list(b, tau)[y]
            total += -(t_y - s_y) * s_y
    return _reduce(total, sum(valid), num_tokens)


def cross_entropy(logits, targets, mask=None, num_tokens=None) -> float:
    V = logits.shape[-1]
    z = logits.detach().double().reshape(-1, V).tolist()
    ys = targets.reshape(-1).tolist()
    valid = _positions(logits, mask)
    total = sum(-log_softmax_list(a)[y] for a, y, ok in zip(z, ys, valid) if ok)
    return _reduce(total, sum(valid), num_tokens)


def entropy_mean(logits, mask=None, tau=1.0) -> float:
    V = logits.shape[-1]
    z = logits.detach().double().reshape(-1, V).tolist()
    valid = _positions(logits, mask)
    ents = [-sum(math.exp(v) * v for v in log_softmax_list(a, tau)) for a, ok in zip(z, valid) if ok]
    return sum(ents) / max(len(ents), 1)


def kl_estimate_mean(student_logits, teacher_logits, tokens, mask=None, tau=1.0) -> float:
    V = student_logits.shape[-1]
    zs = student_logits.detach().double().reshape(-1, V).tolist()
    zt = teacher_logits.detach().double().reshape(-1, V).tolist()
    ys = tokens.reshape(-1).tolist()
    valid = _positions(student_logits, mask)
    d = [log_softmax_list(a, tau)[y] - log_softmax_list(b, tau)[y] for a, b, y, ok in zip(zs, zt, ys, valid) if ok]
    return sum(d) / max(len(d), 1)


def torch_cross_entropy(logits: torch.Tensor, targets: torch.Tensor, mask=None, num_tokens=None) -> torch.Tensor:
    """Plain differentiable CE on full logits (..., V): the gradient reference for the fused CE."""
    V = logits.shape[-1]
    z, y = logits.reshape(-1, V), targets.reshape(-1)
    if mask is not None:
        z, y = z[mask.reshape(-1)], y[mask.reshape(-1)]
    logp = torch.log_softmax(z.double() if logits.dtype == torch.float64 else z.float(), dim=-1)
    total = -logp.gather(1, y.long()[:, None]).sum()
    return total / (num_tokens if num_tokens is not None else max(y.numel(), 1))


def ragged_mask(lengths, T: int) -> torch.Tensor:
    """(B, T) bool with lengths[b] leading valid positions per row."""
    return torch.arange(T)[None, :] < torch.tensor(lengths)[:, None]


def random_logits(shape, vocab: int, seed: int | torch.Generator = 0, dtype=torch.float64, *,
                  scale: float = 2.0) -> torch.Tensor:
    """(*shape, vocab) logits: float64 standard normals times ``scale``, then cast to ``dtype``.
    ``seed``: an int (a fresh generator seeded with it) or a ``torch.Generator`` to draw on from."""
    g = seed if isinstance(seed, torch.Generator) else torch.Generator().manual_seed(seed)
    return (torch.randn(*shape, vocab, generator=g, dtype=torch.float64) * scale).to(dtype)


def random_linear_inputs(shape, hidden: int, vocab: int, lengths, *, teacher_hidden: int | None = None,
                         seed: int = 0, dtype=torch.float64, flat: bool = False, weight_scale: float = 0.7):
    """Inputs of the fused (hidden @ weight.T) losses from one generator seeded with ``seed``, drawn
    in this order, all float64 and then cast to ``dtype``: student hidden states (*shape, hidden),
    student weight (vocab, hidden) * weight_scale, with ``teacher_hidden`` the teacher's hidden states
    (*shape, teacher_hidden) and weight (vocab, teacher_hidden) * weight_scale, then tokens (*shape,)
    in [0, vocab). ``shape`` is (B, T); the mask is ``ragged_mask(lengths, T)``; ``flat`` draws and
    returns (B * T,) leading dims instead.
    Returns (hs, ws, ht, wt, tokens, mask) with a teacher, (hs, ws, tokens, mask) without."""
    B, T = shape
    g = torch.Generator().manual_seed(seed)
    lead = (B * T,) if flat else (B, T)
    hs = torch.randn(*lead, hidden, generator=g, dtype=torch.float64)
    ws = torch.randn(vocab, hidden, generator=g, dtype=torch.float64) * weight_scale
    weights = [hs, ws]
    if teacher_hidden is not None:
        ht = torch.randn(*lead, teacher_hidden, generator=g, dtype=torch.float64)
        wt = torch.randn(vocab, teacher_hidden, generator=g, dtype=torch.float64) * weight_scale
        weights += [ht, wt]
    tokens = torch.randint(0, vocab, lead, generator=g)
    mask = ragged_mask(lengths, T)
    return (*(x.to(dtype) for x in weights), tokens, mask.reshape(-1) if flat else mask)
