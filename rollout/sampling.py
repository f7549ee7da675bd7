"""Next-token selection from fp32 logits: temperature, top-k, top-p (nucleus), greedy.

Shape legend: B batch rows, V vocabulary.

The sampling distribution is q = softmax(filter(logits / temperature)), where filter sets to -inf
  * top-k (k > 0): every logit below the k-th largest (ties with the k-th are kept, as in HF);
  * top-p (p < 1): every token outside the smallest prefix of the descending order whose mass
    reaches p (the most likely token is always kept). Applied after top-k, on the renormalised
    distribution, as HF's warper order does.
A token is drawn with the exponential-race trick, argmax(log q - log E) with E ~ Exp(1) i.i.d.,
which equals sampling from q and needs no host synchronisation (unlike torch.multinomial on some
backends) while drawing from an explicit, seedable torch.Generator.

Returned log-probability: log q(token), the log-prob under the distribution actually sampled from.
Greedy (temperature == 0): argmax of the raw logits, with log_softmax(raw logits) at the argmax.
"""
from __future__ import annotations

import torch

__all__ = ["sampling_logprobs", "select_tokens", "check_sampling_args"]


def check_sampling_args(temperature: float, top_k: int, top_p: float) -> None:
    if not temperature >= 0:
        raise ValueError(f"temperature must be >= 0, got {temperature}")
    if not isinstance(top_k, int) or top_k < 0:
        raise ValueError(f"top_k must be an int >= 0 (0 = off), got {top_k!r}")
    if not 0.0 < top_p <= 1.0:
        raise ValueError(f"top_p must be in (0, 1], got {top_p}")


def sampling_logprobs(logits: torch.Tensor, temperature: float = 1.0, top_k: int = 0,
                      top_p: float = 1.0) -> torch.Tensor:
    """log q (B, V) fp32 for logits (B, V) (temperature > 0); -inf outside the support."""
    x = logits.float()
    if temperature != 1.0:
        x = x / temperature
    V = x.shape[-1]
    if 0 < top_k < V:
        kth = torch.topk(x, top_k, dim=-1).values[..., -1:]  # (B, 1)
        x = x.masked_fill(x < kth, float("-inf"))
    if top_p < 1.0:
        sorted_x, order = torch.sort(x, dim=-1, descending=True)  # (B, V)
        probs = torch.softmax(sorted_x, dim=-1)
        mass_before = torch.cumsum(probs, dim=-1) - probs  # (B, V)
        drop_sorted = mass_before >= top_p
        drop_sorted[..., 0] = False
        drop = torch.zeros_like(drop_sorted).scatter_(-1, order, drop_sorted)
        x = x.masked_fill(drop, float("-inf"))
    return torch.log_softmax(x, dim=-1)


def select_tokens(logits: torch.Tensor, *, temperature: float, top_k: int, top_p: float,
                  generator: torch.Generator | None = None):
    """Pick one token per row. Returns (tokens (B,) long, logprobs (B,) fp32); see module docstring."""
    if temperature == 0:
        x = logits.float()
        tokens = x.max(dim=-1).indices  # (B,) first maximal index, like argmax (faster on CPU)
        logp = torch.log_softmax(x, dim=-1)  # (B, V)
    else:
        logp = sampling_logprobs(logits, temperature, top_k, top_p)  # (B, V)
        e = torch.empty_like(logp).exponential_(generator=generator).clamp_min_(1e-30)
        tokens = (logp - e.log()).argmax(dim=-1)  # (B,)
    return tokens, logp.gather(-1, tokens[:, None]).squeeze(-1)
