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

Per-row generators (``generator`` a sequence, one per row): row b's noise E[b] (V,) is drawn from
generator b alone, V exponentials per call exactly as a (1, V) batch would draw them, so a row's
token depends only on its logits and its own generator's state, never on its batch neighbours.
The noise is drawn row by row (B small generator calls); the filter, the race and the gather stay
vectorised over the batch.

Returned log-probability: log q(token), the log-prob under the distribution actually sampled from.
Greedy (temperature == 0): argmax of the raw logits, with log_softmax(raw logits) at the argmax.
"""
from __future__ import annotations

from collections.abc import Sequence

import torch

__all__ = ["sampling_logprobs", "select_tokens", "race_noise", "check_sampling_args", "NoiseBlocks"]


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


def race_noise(like: torch.Tensor, generator: torch.Generator | Sequence[torch.Generator] | None) -> torch.Tensor:
    """Exp(1) noise shaped like ``like`` (B, V), clamped away from 0: from one generator for the
    whole batch, or, for a sequence of B generators, row b from generator b (module docstring)."""
    e = torch.empty_like(like, dtype=torch.float32)  # (B, V)
    if generator is None or isinstance(generator, torch.Generator):
        e.exponential_(generator=generator)
    else:
        if len(generator) != like.shape[0]:
            raise ValueError(f"generator: got {len(generator)} generators for {like.shape[0]} rows")
        for row, g in zip(e, generator):
            row.exponential_(generator=g)  # (V,) contiguous view: same draws as a (1, V) tensor
    return e.clamp_min_(1e-30)


def select_tokens(logits: torch.Tensor, *, temperature: float, top_k: int, top_p: float,
                  generator: torch.Generator | Sequence[torch.Generator] | None = None,
                  log_noise: torch.Tensor | None = None):
    """Pick one token per row of ``logits`` (B, V). ``generator``: None (global RNG), one
    torch.Generator for the batch, or a sequence of B generators (row b draws from generator b
    only). ``log_noise`` (B, V): log E drawn beforehand (``NoiseBlocks``), used instead of drawing.
    Returns (tokens (B,) long, logprobs (B,) fp32); see module docstring."""
    if temperature == 0:
        x = logits.float()
        tokens = x.max(dim=-1).indices  # (B,) first maximal index, like argmax (faster on CPU)
        logp = torch.log_softmax(x, dim=-1)  # (B, V)
    else:
        logp = sampling_logprobs(logits, temperature, top_k, top_p)  # (B, V)
        if log_noise is None:
            log_noise = race_noise(logp, generator).log()
        tokens = (logp - log_noise).argmax(dim=-1)  # (B,)
    return tokens, logp.gather(-1, tokens[:, None]).squeeze(-1)


class NoiseBlocks:
    """The race noise log E of ``steps`` sampling steps, drawn K steps at a time: row b's block
    (K, V) in one ``exponential_`` call on its generator (one (K, B, V) call for one shared
    generator), then clamped and logged at once. A CPU generator fills a tensor serially, so a
    (K, V) draw is bit-identical to K successive (V,) draws: the tokens are those of drawing
    every step (``race_noise``), with B generator calls per K steps instead of per step. Only for
    generators the caller does not see again (``generate`` owns the ones it seeds): a block may
    draw past the step where the rollout stops. ``K`` is capped so that a block holds about
    ``max_elements`` floats."""

    def __init__(self, generator, batch: int, vocab: int, steps: int, device, max_elements: int = 1 << 22) -> None:
        self.generator, self.batch, self.vocab, self.device = generator, batch, vocab, device
        self.k = max(1, min(steps, max_elements // max(1, batch * vocab)))
        self.left = steps
        self.block: torch.Tensor | None = None
        self.i = self.k

    @staticmethod
    def supported(generator) -> bool:
        gens = [generator] if isinstance(generator, torch.Generator) else list(generator or [])
        return bool(gens) and all(g.device.type == "cpu" for g in gens)

    def next(self) -> torch.Tensor:
        """log E (B, V) for the next step."""
        if self.i == self.k:
            k = min(self.k, self.left)
            if isinstance(self.generator, torch.Generator):  # (K, B, V) in draw order: step-major
                e = torch.empty(k, self.batch, self.vocab, dtype=torch.float32, device=self.device)
                e.exponential_(generator=self.generator)
                e = e.transpose(0, 1)  # (B, K, V)
            else:
                e = torch.empty(self.batch, k, self.vocab, dtype=torch.float32, device=self.device)  # (B, K, V)
                for row, g in zip(e, self.generator):
                    row.exponential_(generator=g)  # (K, V) contiguous: K steps of this row's draws
            self.block = e.clamp_min_(1e-30).log_()
            self.i, self.left = 0, self.left - k
        self.i += 1
        return self.block[:, self.i - 1]  # (B, V)
