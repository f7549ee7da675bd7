"""Speculative decoding: a small draft model proposes ``k`` tokens, the target checks them in one
forward, and the output is the target's own (docs/method.md, "Speculative decoding").

``speculative_generate(target, draft, prompts, *, k, max_new_tokens, ...) -> SpeculativeRollout``,
with ``generate``'s conventions: left-padded prompts (their shared prefix prefilled once), per-row
positions, stop tokens (the EOS is part of the completion), ``pad_token_id`` after it, ``seed`` an
int or one per row. Both models
follow the forward contract of ``rollout/sampler.py`` and share the vocabulary.

One round, for every row at once: the draft decodes the pending token and k proposals y_1..y_k
(k + 1 single-token forwards); the target runs one forward over [pending, y_1..y_k], giving its
distribution p_j for each y_j and p_{k+1} after the last. Row b accepts the first n_b proposals:
  * greedy (temperature 0): while y_j is the target's argmax; then the target's argmax after them;
  * sampling: y_j with probability min(1, p_j(y_j) / q_j(y_j)) (q_j: the draft's distribution,
    after the same temperature / top-k / top-p); at the first rejection a token from the residual
    max(0, p_j - q_j), renormalised; after k acceptances one from p_{k+1}. Each token is then
    distributed exactly as the target's sampling distribution (Leviathan et al. 2023).
Both caches then take back the rejected slots (``KVCache.rewind``: no recomputation of the
accepted prefix); rows that accepted fewer leave holes, squeezed out by ``KVCache.compact`` when
the cache would overflow. Decoding is eager on every device (a captured graph cannot rewind).
Greedy output equals ``generate(target, ...)``'s up to the floats of a (k + 1)-token forward
against k + 1 one-token ones (reduction order, ~1e-6).
"""
from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import torch

from rollout.kv_cache import KVCache
from rollout.sampler import Rollout, _generators, _intra_op_threads, left_pad, shared_prefix_length
from rollout.sampling import check_sampling_args, race_noise, sampling_logprobs

__all__ = ["SpeculativeRollout", "speculative_generate"]


@dataclasses.dataclass(frozen=True)
class SpeculativeRollout(Rollout):
    """A ``Rollout`` with what the draft did for each row (all (B,) long, counted while the row ran):

    accepted:      draft tokens that entered the completion;
    proposed:      draft tokens the target judged: k per round, fewer in the round where the row
                   ends (proposals past its EOS or max_new_tokens are never judged);
    target_passes: target forwards (the prefill and one per round).
    """

    accepted: torch.Tensor | None = None
    proposed: torch.Tensor | None = None
    target_passes: torch.Tensor | None = None

    @property
    def acceptance_rate(self) -> float:
        """Accepted over proposed draft tokens, over all rows (0 when nothing was proposed)."""
        proposed = int(self.proposed.sum())
        return int(self.accepted.sum()) / proposed if proposed else 0.0

    @property
    def tokens_per_pass(self) -> float:
        """Completion tokens per target forward, over all rows."""
        return int(self.completion_lengths.sum()) / max(1, int(self.target_passes.sum()))


def _cache(model, batch: int, slots: int, device) -> KVCache:
    num_layers, num_kv, head_dim = model.kv_layout()
    return KVCache(num_layers, batch, slots, num_kv, head_dim, dtype=next(model.parameters()).dtype, device=device)


def _rand(gens, shape, device) -> torch.Tensor:
    """Uniforms of ``shape`` (B, ...) in (0, 1]: row b from its own generator when there is one per row."""
    if gens is None or isinstance(gens, torch.Generator):
        return 1.0 - torch.rand(shape, device=device, generator=gens)
    return 1.0 - torch.stack([torch.rand(shape[1:], device=device, generator=g) for g in gens])


def _draw(logp: torch.Tensor, gens) -> torch.Tensor:
    """One token per row of log-probabilities ``logp`` (B, V) (-inf outside the support)."""
    return (logp - race_noise(logp, gens).log()).argmax(dim=-1)


class _Speculation:
    """The state of one ``speculative_generate`` call: caches, per-row outputs and counters."""

    def __init__(self, target, draft, prompts, k, max_new_tokens, sampling, eos_token_ids, pad_token_id, gens,
                 device):
        self.target, self.draft, self.k, self.M = target, draft, k, max_new_tokens
        self.sampling, self.pad, self.gens, self.device = sampling, pad_token_id, gens, device
        self.ids, self.valid = (t.to(device) for t in left_pad(prompts, pad_token_id))  # (B, P)
        B, P = self.ids.shape
        self.slots = P + max_new_tokens + 2 * (k + 1)
        self.tc, self.dc = _cache(target, B, self.slots, device), _cache(draft, B, self.slots, device)
        self.out = torch.full((B, max_new_tokens), pad_token_id, dtype=torch.long, device=device)  # (B, M)
        self.out_lp = torch.zeros(B, max_new_tokens, dtype=torch.float32, device=device)  # (B, M)
        self.n_out = torch.zeros(B, dtype=torch.long, device=device)  # completion tokens so far
        self.done = torch.zeros(B, dtype=torch.bool, device=device)
        self.finished = torch.zeros(B, dtype=torch.bool, device=device)  # ended by an EOS
        self.accepted, self.proposed, self.passes = (torch.zeros(B, dtype=torch.long, device=device)
                                                     for _ in range(3))
        self.eos = [int(e) for e in eos_token_ids]

    def target_logp(self, logits: torch.Tensor) -> torch.Tensor:
        """The target's distribution the output follows: (..., V) fp32 log-probs."""
        if self.sampling is None:
            return torch.log_softmax(logits.float(), dim=-1)
        return sampling_logprobs(logits.reshape(-1, logits.shape[-1]), *self.sampling).view(logits.shape)

    def _prefill_one(self, model, cache: KVCache, prompts) -> torch.Tensor:
        """One model's prompt forwards, as ``generate`` lays them out (the shared prefix once at
        batch 1, then the rows' suffixes); the logits after each prompt (B, V)."""
        Lp = shared_prefix_length(prompts)
        if not Lp:
            positions = (self.valid.long().cumsum(-1) - 1).clamp(min=0)  # (B, P)
            cache.open(self.valid)
            return model.forward_cached(self.ids, positions, cache, last_only=True)[:, -1], positions[:, -1:] + 1
        suffix_ids, suffix_valid = (t.to(self.device) for t in left_pad([p[Lp:] for p in prompts], self.pad))
        cache.open_shared(Lp)
        model.forward_cached(torch.as_tensor([list(prompts[0][:Lp])], dtype=torch.long, device=self.device),
                             torch.arange(Lp, device=self.device)[None], cache, last_only=True)  # (1, Lp)
        positions = Lp + (suffix_valid.long().cumsum(-1) - 1).clamp(min=0)  # (B, Ps)
        cache.open(suffix_valid)
        return model.forward_cached(suffix_ids, positions, cache, last_only=True)[:, -1], positions[:, -1:] + 1

    def prefill(self, prompts) -> torch.Tensor:
        """Both prompts' forwards; the first token, from the target alone. Returns it (B,)."""
        logits, self.next_pos = self._prefill_one(self.target, self.tc, prompts)  # (B, V), (B, 1)
        draft_logits, _ = self._prefill_one(self.draft, self.dc, prompts)
        if draft_logits.shape[-1] != logits.shape[-1]:
            raise ValueError(f"the draft's vocabulary ({draft_logits.shape[-1]} logits) is not the target's "
                             f"({logits.shape[-1]}): a draft must share the target's tokenizer and vocabulary")
        logp = self.target_logp(logits)  # (B, V)
        tok = logp.argmax(-1) if self.sampling is None else _draw(logp, self.gens)
        self.passes += 1
        self.commit(tok[:, None], logp.gather(-1, tok[:, None]), torch.zeros_like(self.n_out), judged=False)
        return tok

    def propose(self, pending: torch.Tensor):
        """The draft's k proposals after ``pending`` (B,): tokens (B, k) and, when sampling, the
        draft's log-probs (B, k, V); its cache holds pending, y_1..y_k after it."""
        tokens, logps, x = [], [], pending
        for j in range(self.k + 1):
            self.dc.open_decode()
            logits = self.draft.forward_cached(x[:, None], self.next_pos + j, self.dc)[:, -1]  # (B, V)
            if j == self.k:
                break
            if self.sampling is None:
                x = logits.float().argmax(-1)
            else:
                logp = sampling_logprobs(logits, *self.sampling)  # (B, V)
                x = _draw(logp, self.gens)
                logps.append(logp)
            tokens.append(x)
        return torch.stack(tokens, 1), (torch.stack(logps, 1) if logps else None)

    def verify(self, pending: torch.Tensor, props: torch.Tensor, draft_logp):
        """The target's forward over [pending, y_1..y_k] and the acceptance rule (module
        docstring). Returns (accepted n (B,), the token after them (B,), target log-probs (B, k+1, V))."""
        block = torch.cat([pending[:, None], props], 1)  # (B, k+1)
        steps = torch.arange(self.k + 1, device=self.device)[None]  # (1, k+1)
        self.tc.open(torch.ones_like(block, dtype=torch.bool))
        logp = self.target_logp(self.target.forward_cached(block, self.next_pos + steps, self.tc))  # (B, k+1, V)
        if self.sampling is None:
            best = logp.argmax(-1)  # (B, k+1)
            n = (props == best[:, :-1]).long().cumprod(1).sum(1)  # (B,)
            return n, best.gather(1, n[:, None])[:, 0], logp
        p_y = logp[:, :-1].gather(-1, props[..., None])[..., 0]  # (B, k)
        q_y = draft_logp.gather(-1, props[..., None])[..., 0]
        accept = _rand(self.gens, (props.shape[0], self.k), self.device).log() <= (p_y - q_y).clamp(max=0)
        n = accept.long().cumprod(1).sum(1)  # (B,)
        at = n[:, None, None].expand(-1, 1, logp.shape[-1])
        p_n = logp.gather(1, at)[:, 0]  # (B, V): the target's distribution at the first rejection
        q_n = torch.cat([draft_logp, torch.full_like(draft_logp[:, :1], float("-inf"))], 1).gather(1, at)[:, 0]
        residual = (p_n.exp() - q_n.exp()).clamp(min=0)  # after k acceptances q_n = 0: residual = p_{k+1}
        mass = residual.sum(-1, keepdim=True)
        residual = torch.where(mass > 0, residual / mass.clamp(min=1e-30), p_n.exp())  # p == q: any draw is p's
        return n, _draw(residual.log(), self.gens), logp

    def commit(self, tokens: torch.Tensor, logps: torch.Tensor, drafted: torch.Tensor, judged: bool = True) -> None:
        """Append row b's first ``drafted[b] + 1`` tokens of ``tokens`` (B, t) (their target
        log-probs (B, t)): the accepted draft tokens and the target's own, cut at the first EOS and
        at max_new_tokens; rows already done take nothing. The draft tokens the target judged
        before the row's end count as proposed (``judged``: this round's proposals were judged; the
        prefill's token is the target's alone), those it accepted as accepted."""
        for b in torch.nonzero(~self.done).flatten().tolist():
            row, start = tokens[b, :int(drafted[b]) + 1].tolist(), int(self.n_out[b])
            take = min(len(row), self.M - start)
            for j in range(take):
                if row[j] in self.eos:
                    take = j + 1
                    self.finished[b] = True
                    break
            self.out[b, start:start + take] = tokens[b, :take]
            self.out_lp[b, start:start + take] = logps[b, :take]
            self.n_out[b] += take
            self.accepted[b] += min(int(drafted[b]), take)
            self.proposed[b] += min(self.k, take) if judged else 0
            self.done[b] = bool(self.finished[b]) or int(self.n_out[b]) == self.M

    def round(self, pending: torch.Tensor) -> torch.Tensor:
        """One propose / verify / commit round; returns the next pending token (B,)."""
        if self.tc.length + self.k + 1 > self.slots:
            self.tc.compact()
            self.dc.compact()
        start, active = self.tc.length, ~self.done
        props, draft_logp = self.propose(pending)
        n, nxt, logp = self.verify(pending, props, draft_logp)
        self.passes += active.long()
        committed = torch.cat([props, nxt[:, None]], 1)  # (B, k+1): y_1..y_k with the next token at n
        committed.scatter_(1, n[:, None], nxt[:, None])
        # logp[:, j] is the target's distribution of the token at j (y_{j+1}, or the next token at n)
        self.commit(committed, logp.gather(-1, committed[..., None])[..., 0], n)
        kept = int(n[active].max()) + 1 if bool(active.any()) else 1
        # (B, kept): pending, y_1..y_n stay keys of a running row; a row that was done keeps nothing
        keep = (torch.arange(kept, device=self.device)[None] <= n[:, None]) & active[:, None]
        self.tc.rewind(start, keep)
        self.dc.rewind(start, keep)
        self.next_pos = self.next_pos + ((n + 1) * active)[:, None]
        return nxt

    def result(self) -> SpeculativeRollout:
        B, P = self.ids.shape
        G = int(self.n_out.max())
        steps = torch.arange(G, device=self.device)[None]
        out_mask = steps < self.n_out[:, None]  # (B, G)
        out = self.out[:, :G].masked_fill(~out_mask, self.pad)
        zeros = torch.zeros(B, P, dtype=torch.bool, device=self.device)
        lengths = self.n_out.cpu().tolist()
        return SpeculativeRollout(
            tokens=torch.cat([self.ids, out], 1), prompt_mask=torch.cat([self.valid, torch.zeros_like(out_mask)], 1),
            completion_mask=torch.cat([zeros, out_mask], 1),
            logprobs=torch.cat([zeros.float(), self.out_lp[:, :G].masked_fill(~out_mask, 0.0)], 1),
            completions=[out[b, :lengths[b]].cpu().tolist() for b in range(B)], finished=self.finished.clone(),
            accepted=self.accepted, proposed=self.proposed, target_passes=self.passes)


@torch.inference_mode()
def speculative_generate(target, draft, prompts: Sequence[Sequence[int]], *, k: int, max_new_tokens: int,
                         temperature: float = 0.0, top_p: float = 1.0, top_k: int = 0,
                         eos_token_ids: Sequence[int] = (), pad_token_id: int = 0,
                         seed: int | Sequence[int] | None = None, device: torch.device | str | None = None,
                         num_threads: int | None = None) -> SpeculativeRollout:
    """Decode ``prompts`` with ``target``, ``draft`` proposing ``k`` tokens per target forward
    (module docstring). temperature 0 = greedy: the target's greedy completions; otherwise each
    token is distributed as the target's sampling distribution (temperature, top-k, top-p applied
    to both models). ``seed``, ``eos_token_ids``, ``pad_token_id``, ``num_threads``: as in
    ``generate``. ``Rollout.logprobs`` holds the target's log-probs of the output tokens (greedy:
    log_softmax of its logits). Returns a ``SpeculativeRollout``."""
    if isinstance(k, bool) or not isinstance(k, int) or k < 1:
        raise ValueError(f"k (draft tokens per target forward) must be an int >= 1, got {k!r}")
    if not isinstance(max_new_tokens, int) or max_new_tokens < 1:
        raise ValueError(f"max_new_tokens must be an int >= 1, got {max_new_tokens!r}")
    check_sampling_args(temperature, top_k, top_p)
    if num_threads is not None and (type(num_threads) is not int or num_threads < 1):
        raise ValueError(f"num_threads must be None or an int >= 1, got {num_threads!r}")
    device = torch.device(device) if device is not None else next(target.parameters()).device
    if next(draft.parameters()).device != device:
        raise ValueError(f"the draft is on {next(draft.parameters()).device}, the target on {device}")
    with _intra_op_threads(num_threads if device.type == "cpu" else None):
        gens = _generators(seed, None, len(prompts) if isinstance(prompts, (list, tuple)) else 0, device)
        spec = _Speculation(target, draft, prompts, k, max_new_tokens,
                            None if temperature == 0 else (temperature, top_k, top_p), eos_token_ids, pad_token_id,
                            gens, device)
        pending = spec.prefill(prompts)
        while not bool(spec.done.all()):
            pending = spec.round(pending)
        return spec.result()
