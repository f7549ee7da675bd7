"""The teacher's prompts scored apart from the completions: while the student samples
(``train.overlap_teacher_prompts``), or once per training example for the whole run
(``train.cache_teacher_prompts``).

A step knows its rows' prompts before its rollout, and the teacher's forward over a prompt does
not depend on the completion that follows it. ``start`` runs, in one background thread at one
intra-op thread, a cached forward of each micro-batch's prompts through the teacher: the prompts
left-padded to a common end, their K/V kept in a ``rollout.KVCache`` with room for the longest
completion, and their final-norm hidden states kept. On a 2-core CPU whose rollouts run at one
thread (``sampling.rollout_threads=1``), that thread has the other core to itself for the length
of the rollout. After the rollout, ``hidden_states`` runs only the micro-batch's completions
against the kept cache, at the positions they take after each row's prompt, and lays the result
out as ``teacher.hidden_states(tokens, attn)`` does: (B, T, K), row b = [prompt | completion | pad].

The keys each real token attends to and the positions are those of the full forward, so the
hidden states are the same up to float reduction order: the prompt is one matmul and one
attention call, the completion another, against one over the whole row (1.2-1.4e-6 at most on
hidden states of magnitude ~3.5 in fp32, tiny models; ``tests/test_teacher_prompts.py`` checks
1e-5). That changes the loss in its last digits, which is why the option is off by default. It
needs a teacher whose forward runs no collectives (not FSDP-sharded) on the CPU, where a second
thread has a core of its own to run on.

``PromptCache`` (``train.cache_teacher_prompts``) keeps each training example's prompt K/V for the
run, computed when it starts, so that every step runs only the completions through the teacher; its
class docstring says what it holds and costs.
"""
from __future__ import annotations

import dataclasses
from concurrent.futures import Future, ThreadPoolExecutor

import torch

from rollout import KVCache, left_pad, shared_prefix_length

__all__ = ["PromptScores", "start", "score_prompts", "hidden_states", "PromptCache", "common_prefix", "cache_bytes",
           "from_cache"]


@dataclasses.dataclass
class PromptScores:
    """One micro-batch's prompts after the teacher's cached forward."""

    prompts: list[list[int]]  # the rows' prompt ids, in row order
    cache: KVCache  # their K/V, left-padded to a common end, with room for the completions
    hidden: torch.Tensor  # (B, P, K) final-norm hidden states, left-padded like the cache


def _kv_cache(teacher, batch: int, length: int) -> KVCache:
    """An empty ``rollout.KVCache`` for ``teacher``: ``batch`` rows of ``length`` slots, its dtype and device."""
    param = next(teacher.parameters())
    num_layers, num_kv, head_dim = teacher.kv_layout()
    return KVCache(num_layers, batch, length, num_kv, head_dim, dtype=param.dtype, device=param.device)


def score_prompts(teacher, prompts: list[list[int]], room: int, pad_token_id: int) -> PromptScores:
    """The teacher's cached forward over ``prompts`` (B lists, any lengths), leaving ``room`` cache
    slots for what follows them. Call under ``torch.no_grad()``."""
    param = next(teacher.parameters())
    ids, valid = (t.to(param.device) for t in left_pad(prompts, pad_token_id))  # (B, P)
    B, P = ids.shape
    cache = _kv_cache(teacher, B, P + room)
    cache.open(valid)
    positions = (valid.long().cumsum(-1) - 1).clamp(min=0)  # (B, P): 0 at each row's first real token
    hidden = teacher(ids, position_ids=positions, cache=cache, return_hidden=True)  # (B, P, K)
    return PromptScores(prompts=[list(p) for p in prompts], cache=cache, hidden=hidden)


def _score_all(teacher, batches, rooms, pad_token_id) -> list[PromptScores]:
    torch.set_num_threads(1)  # this thread's own count: the rollout keeps the caller's core
    with torch.no_grad():
        return [score_prompts(teacher, p, room, pad_token_id) for p, room in zip(batches, rooms)]


def start(teacher, batches: list[list[list[int]]], rooms: list[int], pad_token_id: int) -> Future:
    """``score_prompts`` of every micro-batch (its prompts, its room) in a background thread; the
    future's ``result()`` is the list of ``PromptScores`` in order, or raises what the thread raised."""
    pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="teacher-prompts")
    try:
        return pool.submit(_score_all, teacher, batches, rooms, pad_token_id)
    finally:
        pool.shutdown(wait=False)  # the thread ends with its one job


def hidden_states(teacher, scores: PromptScores, tokens: torch.Tensor, attn: torch.Tensor) -> torch.Tensor:
    """(B, T, K) teacher hidden states of ``tokens`` (B, T), row b = its prompt from ``scores``, then
    its completion, then padding (``attn`` (B, T) marks the real tokens): the completions go through
    the teacher against the prompts' kept cache. Zeros at pad positions. Call under no_grad."""
    B, T = tokens.shape
    lengths = [len(p) for p in scores.prompts]
    real = attn.sum(dim=1).tolist()
    completions = []
    for b, (p, n) in enumerate(zip(scores.prompts, real)):
        if n < len(p) or tokens[b, :len(p)].tolist() != p:
            raise RuntimeError(f"teacher prompt scores: row {b} of the micro-batch does not start with the prompt "
                               "that was scored for it")
        completions.append(tokens[b, len(p):int(n)])
    P = scores.hidden.shape[1]
    out = scores.hidden.new_zeros(B, T, scores.hidden.shape[-1])
    for b, n in enumerate(lengths):
        out[b, :n] = scores.hidden[b, P - n:]
    C = max(len(c) for c in completions)
    if C == 0:
        return out
    ids = torch.zeros(B, C, dtype=torch.long, device=tokens.device)
    valid = torch.zeros(B, C, dtype=torch.bool, device=tokens.device)
    for b, c in enumerate(completions):
        ids[b, :len(c)] = c
        valid[b, :len(c)] = True
    positions = torch.as_tensor(lengths, device=tokens.device)[:, None] + torch.arange(C, device=tokens.device)
    scores.cache.open(valid)  # pad slots at a row's end: no real token attends to them
    h = teacher(ids, position_ids=positions, cache=scores.cache, return_hidden=True)  # (B, C, K)
    for b, (n, c) in enumerate(zip(lengths, completions)):
        out[b, n:n + len(c)] = h[b, :len(c)]
    return out


def common_prefix(prompts) -> tuple[int, ...]:
    """The longest run of ids that every prompt begins with, one id shorter than the shortest prompt
    at most (so that each prompt keeps a token of its own, whose hidden state predicts its completion)."""
    prompts = [tuple(p) for p in prompts]
    if not prompts:
        return ()
    n = shared_prefix_length(prompts, minimum=1) if len(prompts) > 1 else len(prompts[0]) - 1
    return prompts[0][:max(n, 0)]


def cache_bytes(teacher, prompt_lengths, prefix: int = 0) -> int:
    """Bytes a ``PromptCache`` of ``teacher`` holds once it has met prompts of these lengths, all
    beginning with a common prefix of ``prefix`` tokens (kept once): K and V of every layer and kept
    token, and one hidden state per prompt, in the teacher's dtype."""
    num_layers, num_kv, head_dim = teacher.kv_layout()
    param = next(teacher.parameters())
    per_token, hidden = 2 * num_layers * num_kv * head_dim, teacher.config.hidden_size
    return (per_token * prefix + sum(per_token * (n - prefix) + hidden for n in prompt_lengths)) * param.element_size()


class PromptCache:
    """The teacher's prompt K/V and last prompt hidden state per training example.

    It keeps, for each training example, the K/V of its prompt through the frozen teacher and the
    final-norm hidden state of the prompt's last token (the one that predicts the first completion
    token; the methods with a teacher supervise completions only). ``fill`` computes the entries, a
    group of prompts at a time: their tokens after ``prefix``, right-padded, against the prefix's
    keys; the trainer fills every training example's when the run starts, in the order of the
    training file, so that an entry's bits do not depend on the steps or a resumption. Every step
    then runs only its rows' completions (``scores`` then ``hidden_states``). What it saves is the
    prompt's forward: on the miniature's prompts (~440 tokens, 274 of them the shared system prompt)
    against ~85-token answers, most of the teacher's work. It holds the entries for the run
    (``cache_bytes`` estimates them: 2 KB per prompt token of the tiny teacher in fp32, 0.34 MB per
    miniature prompt once the system prompt is kept once; 150 KB per token for Qwen3-8B in bf16), so
    it is for datasets whose prompts fit in memory beside the models. Its floats differ from the
    full forward's by reduction order, as the overlap's do (module docstring), and the completions'
    shapes follow the micro-batch (its longest prompt and completion), so unlike the full forward a
    row's bits may change with the rows beside it; hence off by default. It needs an unsharded
    teacher: its cached forwards are not FSDP's.

    ``prefix``: ids that every prompt the cache will meet begins with (``common_prefix`` of the
    training prompts, e.g. the system prompt): their K/V are computed once and kept once, and each
    example's own tokens go through the teacher against them. ``teacher`` must stay frozen for the
    cache's life."""

    def __init__(self, teacher, pad_token_id: int, prefix=()):
        self.teacher, self.pad, self.prefix = teacher, pad_token_id, tuple(prefix)
        self._prefix_kv: tuple[torch.Tensor, torch.Tensor] | None = None  # k, v (L, Hkv, S, D)
        # example -> (its prompt ids, k and v of its tokens after the prefix (L, Hkv, P - S, D),
        # the last prompt token's hidden state (K,))
        self._entries: dict[int, tuple[tuple[int, ...], torch.Tensor, torch.Tensor, torch.Tensor]] = {}

    def __len__(self) -> int:
        return len(self._entries)

    def nbytes(self) -> int:
        """Bytes of the prefix and the entries held."""
        held = sum(k.nbytes + v.nbytes + h.nbytes for _, k, v, h in self._entries.values())
        return held + (sum(t.nbytes for t in self._prefix_kv) if self._prefix_kv is not None else 0)

    def _check(self, example: int, prompt: tuple[int, ...]) -> bool:
        """Whether ``example`` has an entry, which must be of ``prompt``."""
        entry = self._entries.get(example)
        if entry is not None and entry[0] != prompt:
            raise RuntimeError(f"teacher prompt cache: example {example} came with another prompt than the one "
                               "cached for it (the training examples changed during the run)")
        S = len(self.prefix)
        if entry is None and (len(prompt) <= S or prompt[:S] != self.prefix):
            raise RuntimeError(f"teacher prompt cache: the prompt of example {example} ({len(prompt)} tokens) does "
                               f"not begin with the cache's {S}-token prefix and go on past it")
        return entry is not None

    @torch.no_grad()
    def fill(self, examples, prompts, batch_size: int = 16) -> None:
        """Compute the entries that ``examples`` (their ``prompts``) lack, ``batch_size`` at a time in the
        order given: each group's tokens after the prefix, right-padded to the group's longest, in one
        forward against the prefix's keys (computed once, at batch 1)."""
        todo, seen = [], set()
        for e, p in zip(examples, prompts):
            p = tuple(p)
            if not self._check(e, p) and e not in seen:
                todo.append((e, p))
                seen.add(e)
        for i in range(0, len(todo), batch_size):
            self._compute(todo[i:i + batch_size])

    def _compute(self, group: list[tuple[int, tuple[int, ...]]]) -> None:
        param, S = next(self.teacher.parameters()), len(self.prefix)
        if S and self._prefix_kv is None:
            scored = score_prompts(self.teacher, [list(self.prefix)], 0, self.pad)
            self._prefix_kv = (scored.cache.k[:, 0], scored.cache.v[:, 0])  # (L, Hkv, S, D)
        rests = [p[S:] for _, p in group]
        B, t = len(group), max(len(r) for r in rests)
        cache = _kv_cache(self.teacher, B, S + t)
        if S:
            cache.open(torch.ones(B, S, dtype=torch.bool, device=param.device))
            cache.k[:, :, :, :S], cache.v[:, :, :, :S] = (x[:, None] for x in self._prefix_kv)
        ids = torch.full((B, t), self.pad, dtype=torch.long, device=param.device)
        valid = torch.zeros(B, t, dtype=torch.bool, device=param.device)
        for b, r in enumerate(rests):
            ids[b, :len(r)] = torch.tensor(r, dtype=torch.long)
            valid[b, :len(r)] = True
        cache.open(valid)  # right padding: no real token attends to a pad slot
        positions = (S + torch.arange(t, device=param.device))[None].expand(B, t)
        hidden = self.teacher(ids, position_ids=positions, cache=cache, return_hidden=True)  # (B, t, K)
        for b, ((e, p), r) in enumerate(zip(group, rests)):
            n = len(r)
            self._entries[e] = (p, cache.k[:, b, :, S:S + n].clone(), cache.v[:, b, :, S:S + n].clone(),
                                hidden[b, n - 1].clone())

    @torch.no_grad()
    def scores(self, examples: list[int], prompts: list[list[int]], room: int) -> PromptScores:
        """One micro-batch's ``PromptScores`` (``examples`` its rows' example indices, ``prompts`` their
        prompt ids), from the cache, computing the entries it lacks; ``room`` cache slots after the
        longest prompt for the completions. Only the last prompt token's hidden state of each row is
        kept; the other prompt positions are zeros (no loss with a teacher reads them)."""
        if len(examples) != len(prompts) or not examples:
            raise ValueError(f"PromptCache.scores: need as many examples as prompts (> 0), got {len(examples)} "
                             f"and {len(prompts)}")
        self.fill(examples, prompts)
        entries = [self._entries[e] for e in examples]
        param, S = next(self.teacher.parameters()), len(self.prefix)
        B, P = len(entries), max(len(p) for p in prompts)
        cache = _kv_cache(self.teacher, B, P + max(room, 1))
        valid = torch.zeros(B, P, dtype=torch.bool, device=param.device)
        hidden = torch.zeros(B, P, self.teacher.config.hidden_size, dtype=param.dtype, device=param.device)
        for b, (ids, _, _, h) in enumerate(entries):
            valid[b, P - len(ids):] = True
            hidden[b, P - 1] = h
        cache.open(valid)  # the prompts' slots, left-padded to a common end as ``score_prompts`` lays them
        for b, (ids, k, v, _) in enumerate(entries):
            start = P - len(ids)
            if S:
                cache.k[:, b, :, start:start + S], cache.v[:, b, :, start:start + S] = self._prefix_kv
            cache.k[:, b, :, start + S:P], cache.v[:, b, :, start + S:P] = k, v
        return PromptScores(prompts=[list(p) for p in prompts], cache=cache, hidden=hidden)


class _FromCache:
    """``from_cache``'s answer: ``result()`` as a future's, computed when first asked for."""

    def __init__(self, cache: PromptCache, batches, rooms):
        self._cache, self._batches, self._rooms, self._result = cache, batches, rooms, None

    def result(self) -> list[PromptScores]:
        if self._result is None:
            self._result = [self._cache.scores([e for e, _ in mb], [p for _, p in mb], room)
                            for mb, room in zip(self._batches, self._rooms)]
        return self._result


def from_cache(cache: PromptCache, batches: list[list[tuple[int, list[int]]]], rooms: list[int]):
    """What ``start`` returns, from ``cache``: an object whose ``result()`` is the list of
    ``PromptScores`` of the micro-batches (each a list of (example index, prompt ids)), computed in
    the caller's thread when it is first asked for (after the rollout, so that the teacher's time is
    counted as the teacher's)."""
    return _FromCache(cache, batches, rooms)
