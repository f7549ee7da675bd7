"""The teacher's prompts scored while the student samples (``train.overlap_teacher_prompts``).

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
"""
from __future__ import annotations

import dataclasses
from concurrent.futures import Future, ThreadPoolExecutor

import torch

from rollout import KVCache, left_pad

__all__ = ["PromptScores", "start", "score_prompts", "hidden_states"]


@dataclasses.dataclass
class PromptScores:
    """One micro-batch's prompts after the teacher's cached forward."""

    prompts: list[list[int]]  # the rows' prompt ids, in row order
    cache: KVCache  # their K/V, left-padded to a common end, with room for the completions
    hidden: torch.Tensor  # (B, P, K) final-norm hidden states, left-padded like the cache


def score_prompts(teacher, prompts: list[list[int]], room: int, pad_token_id: int) -> PromptScores:
    """The teacher's cached forward over ``prompts`` (B lists, any lengths), leaving ``room`` cache
    slots for what follows them. Call under ``torch.no_grad()``."""
    param = next(teacher.parameters())
    ids, valid = (t.to(param.device) for t in left_pad(prompts, pad_token_id))  # (B, P)
    B, P = ids.shape
    num_layers, num_kv, head_dim = teacher.kv_layout()
    cache = KVCache(num_layers, B, P + room, num_kv, head_dim, dtype=param.dtype, device=param.device)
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
