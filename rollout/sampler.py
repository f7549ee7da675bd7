"""Batched autoregressive sampling with a preallocated KV cache: ``generate`` -> ``Rollout``.

Shape letters (the project's legend, docs/interfaces.md "Shape letters"): B batch rows, P longest
prompt, M max_new_tokens, G <= M the longest completion generated, T = P + G total columns, V
vocabulary, S = P + M cache slots (S_g = cache_bucket(S) >= S under CUDA graphs).

Algorithm (docs/method.md, "Sampling"):
  1. Left-pad the prompts to P; positions are cumsum(prompt_mask) - 1 per row, so a row's first
     real token has position 0 whatever its padding.
  2. Prefill: one cached forward over the (B, P) prompt block; logits of the last column only.
     With ``share_prefix`` (the default) and Lp = ``shared_prefix_length(prompts)`` > 0 (the tokens
     every prompt starts with, e.g. GPT-Driver's system message, capped one short of the shortest
     prompt, at least 16), the cache is laid out as [shared prefix | left-padded suffixes | decode]:
     the prefix is one forward at batch 1 (``KVCache.open_shared``: its K/V written into slots
     [0, Lp) of every row, plain causal attention), then the rows' own suffixes one (B, Ps) block
     at positions Lp + cumsum - 1 that attends over prefix and suffix slots with the padding mask.
     Positions and the keys each real token sees are the same as in the plain layout (pad slots in
     between are masked), so the tokens are the same; the floats differ by reduction order only
     (batch-1 prefix matmuls, other flash-kernel blocks: log-probs within ~1e-6, tests/test_rollout.py).
     ``Rollout.tokens`` keeps the plain left-padded layout. The saving is (B - 1) Lp tokens of
     prefill and a causal block without a mask.
  3. Decode: sample in fp32 (``rollout.sampling``), force finished rows to ``pad_token_id`` with
     log-prob 0, record, then one cached forward of the (B, 1) new tokens at per-row positions.
     A row finishes at its first token in ``eos_token_ids``; that EOS is part of the completion
     (completion_mask covers it), nothing after it is. Rows that never stop run to M tokens.
  4. "All rows done?" is read on the host only every ``stop_check_interval`` steps, so the decode
     loop does not synchronise with the device every token.

The forward contract a model must satisfy ("any model" works if it has these):
  * ``model.kv_layout() -> (num_layers, num_kv_heads, head_dim)``; dtype and device are those of
    ``next(model.parameters())``; the cache is allocated once for S = P + M slots (S_g under CUDA graphs).
  * ``model.forward_cached(input_ids (B, t) long, position_ids (B, t) long, cache: KVCache,
    last_only: bool) -> logits (B, t, V)`` (or (B, 1, V) when ``last_only``), any float dtype.
    Each attention layer i calls ``keys, values, mask = cache.update(i, k, v)`` once per call with
    its post-RoPE k, v (B, Hkv, t, D) and attends q (B, Hq, t, D) over keys/values (B, Hkv, S', D)
    with the bool mask (B, 1, t, S') (True = attend; pad keys and future slots are False). The
    model keeps no state between calls; per-rollout derived data may go in ``cache.scratch``
    (a dict cleared with the cache, i.e. valid for one ``generate`` call). A shared-prefix forward
    (step 2) is a forward at batch 1: k, v (1, Hkv, t, D) and a (1, 1, t, t) mask. A model may
    also ask ``cache.sdpa_mask(dtype)`` for the same mask in SDPA's fastest form (None +
    ``is_causal``, or the additive float mask built once per forward). For ``cuda_graph=True`` the
    forward must also be capturable: no host synchronisation, and read the cache only through
    ``cache.update``.
    ``distill.qwen3.model.CausalLM`` implements this (``forward_cached`` goes through ``model(...)``).
Finished rows keep being computed (static batch) but their tokens are forced to pad and their
outputs ignored; every decode slot is a valid key, which no real token of that row ever sees
after its EOS anyway.

Threads (``num_threads``, CPU only): the whole call, prefill and decode, runs under
``torch.set_num_threads(num_threads)`` and the caller's count comes back on return, also when it
raises. Its tokens and log-probs are then those of a process at that many threads, whatever the
caller's count. At a small model's size a decode op is a few microseconds of work, less than waking
a second OpenMP thread costs under ``OMP_WAIT_POLICY=PASSIVE`` (the project's setting), so one
thread decodes up to 1.4x faster than two (the tiny student at batch 1-8); at hidden size 256 and
batch 8, or at batch 16, two threads are as fast or faster (BENCHMARKS.md, "Threads"). The floats
can differ from those at the caller's count (a matmul over 6 rows splits its work differently over
two threads than over one), so it is off unless asked for: the trainer passes
``sampling.rollout_threads`` (1 in the tiny preset).

CUDA graphs (``cuda_graph=True``, CUDA only; ``None`` = on when the device is CUDA): the decode
step runs as a captured torch.cuda.CUDAGraph, replayed per token with the token and position
written into static input buffers; the prefill and the sampling stay eager (so per-row seeds and
every sampling option work unchanged). This removes per-kernel launch overhead (what dominates
small-batch GPU decoding). Each step then attends over all S_g slots of its cache (masked), so it
trades a little bandwidth for launch overhead. Results equal the eager path up to floating-point
reduction order.
  * Graphs persist across calls in a ``GraphPool`` (``graph_pool=``, default the model's own pool,
    ``GraphPool.for_model(model)``, held weakly by the model): one entry per (B, cache bucket)
    owns a static ``KVCache`` of ``cache_bucket(P + M)`` slots and the graph captured over it; a
    later call with the same key resets the cache in place (``KVCache.reset``) and replays the same
    graph, so a run captures a handful of graphs, not one per call.
  * ``cache_bucket(n)`` rounds the P + M slots a call needs up to a multiple of
    g = max(256, 2**(ceil(log2 n) - 4)): multiples of 256 up to 4096 slots, then 8 per doubling.
    A static step reads all S_g slots every token, so padding costs bandwidth on every step:
    powers of two would waste up to half of it (and of the cache memory); a fixed 256 would give
    one bucket per 256 slots at long contexts. This rule keeps the padding under 256 slots or
    1/8 of the need, and the number of buckets small (the range of P + M over a run divided by g:
    a run with M fixed and prompts within a few hundred tokens touches 2-4 buckets). Multiples of
    256 also keep the attention mask's last dimension aligned for the fused SDPA kernels.
  * Graphs read the storage of the model's parameters and buffers: update weights IN PLACE
    (``p.copy_(new)``, optimizer steps), which keeps the addresses, and the graphs stay valid
    (the trainer copies the student's new weights into the same inference-copy parameters).
    A pool compares (address, dtype, shape, stride) of every parameter and buffer at each call
    and drops all its graphs when any changed (``model.to(...)``, ``load_state_dict(assign=True)``,
    a new ``nn.Parameter``), so replaced weights are recaptured, never read stale. The model must be
    a plain module (no FSDP hooks in the forward); a pool serves one ``generate`` call at a time.
  * Memory: each entry holds its cache (``KVCache.nbytes()``: 2 L B Hkv S_g D elements) plus the
    graph's small private pool of activations; ``GraphPool(max_entries=4)`` evicts the least
    recently used entry beyond that. Capture uses ``capture_error_mode="thread_local"`` and never
    empties the CUDA cache (``torch.cuda.graph``'s context manager does on entry; ``_GraphStep``
    captures without it).

Deliberate choices:
  1. ``Rollout.logprobs`` holds log q(token) of the distribution sampled from (after temperature,
     top-k, top-p); for greedy (temperature 0) it holds log_softmax(raw logits) at the argmax.
  2. ``tokens`` is trimmed to P + G columns (G = longest completion); all-pad trailing columns
     (from the periodic stop check) are dropped.
  3. Per-row seeds: ``seed`` may be a sequence of B ints; row b then draws its race noise from its
     own torch.Generator seeded with ``seed[b]`` (``rollout.sampling.race_noise``), V exponentials
     per step, the same draws ``generate(model, [prompts[b]], seed=seed[b])`` makes alone. So a
     row's tokens depend only on its prompt and its seed, not on the batch it was decoded in (the
     trainer seeds rollouts per example, independent of ranks and micro-batching); they equal the
     alone run's up to the logits' floating-point batch invariance (``test_batch_invariance``).
     Every row draws once at every step, finished or not: a row's draws before its EOS are
     those of the alone run, and draws after it only feed forced pads. The forward stays batched;
     only the noise draw is per row. An int ``seed`` keeps one generator for the whole batch.
     With ``seed`` given (the generators are this call's own) and CPU generators, the noise is
     drawn K steps at a time (``rollout.sampling.NoiseBlocks``: B generator calls per K steps, not
     per step); a CPU generator fills a (K, V) block serially, bit-identical to K (V,) draws, so
     the tokens are those of drawing every step. Generators passed in (``generator=``) keep
     per-step draws: a block would leave them advanced past the rollout's last step.
"""
from __future__ import annotations

import contextlib
import dataclasses
import operator
import os
import weakref
from collections import OrderedDict
from collections.abc import Sequence

import torch

from rollout.kv_cache import KVCache
from rollout.sampling import NoiseBlocks, check_sampling_args, select_tokens

__all__ = ["Rollout", "generate", "GraphPool", "cache_bucket", "left_pad", "resolve_cuda_graph"]


@dataclasses.dataclass(frozen=True)
class Rollout:
    """One batch of sampled completions (all tensors on the model's device).

    tokens:          (B, T) long, left-padded prompt followed by the completion (pad after EOS).
    prompt_mask:     (B, T) bool, True on real prompt tokens.
    completion_mask: (B, T) bool, True on sampled tokens up to and including the first EOS.
    logprobs:        (B, T) float32, log-prob of each sampled completion token under the sampling
                     distribution (see module docstring), 0 where completion_mask is False.
    completions:     list of B token-id lists (EOS included where produced).
    finished:        (B,) bool, True where the row produced an EOS (False: hit max_new_tokens).
    """

    tokens: torch.Tensor
    prompt_mask: torch.Tensor
    completion_mask: torch.Tensor
    logprobs: torch.Tensor
    completions: list[list[int]]
    finished: torch.Tensor | None = None

    @property
    def completion_lengths(self) -> torch.Tensor:
        """(B,) long: tokens sampled per row (EOS included)."""
        return self.completion_mask.sum(dim=1)

    @property
    def attention_mask(self) -> torch.Tensor:
        """(B, T) bool: prompt or completion (what a teacher-forced forward should see)."""
        return self.prompt_mask | self.completion_mask


def left_pad(prompts: Sequence[Sequence[int]], pad_token_id: int):
    """(ids (B, P) long, valid (B, P) bool): the prompts left-padded to the longest, P; the layout of
    the prefill (step 1 of the module docstring), whose positions are ``valid.cumsum(-1) - 1``."""
    if not isinstance(prompts, (list, tuple)) or not prompts:
        raise ValueError("prompts must be a non-empty list of token-id lists")
    lens = []
    for i, p in enumerate(prompts):
        if len(p) == 0:
            raise ValueError(f"prompts[{i}] is empty; every prompt needs at least one token")
        lens.append(len(p))
    P = max(lens)
    ids = torch.full((len(prompts), P), pad_token_id, dtype=torch.long)
    mask = torch.zeros(len(prompts), P, dtype=torch.bool)
    for i, p in enumerate(prompts):
        ids[i, P - lens[i]:] = torch.as_tensor(list(p), dtype=torch.long)
        mask[i, P - lens[i]:] = True
    return ids, mask


def _generators(seed, generator, batch: int, device: torch.device):
    """The generator argument for ``select_tokens``: None, one torch.Generator, or ``batch`` of them."""
    if seed is None:
        if generator is None or isinstance(generator, torch.Generator):
            return generator
        gens = list(generator)
        if len(gens) != batch or not all(isinstance(g, torch.Generator) for g in gens):
            raise ValueError(f"generator must be one torch.Generator or {batch} of them (one per prompt), "
                             f"got {len(gens)} items")
        return gens
    ndim = getattr(seed, "ndim", None)  # tensors / arrays: 0-dim is one seed, 1-dim one per row
    if ndim == 0 or (ndim is None and not isinstance(seed, Sequence)):
        try:
            return torch.Generator(device=device).manual_seed(operator.index(seed))
        except TypeError:
            raise ValueError(f"seed must be an int or a sequence of ints (one per prompt), got {seed!r}") from None
    if isinstance(seed, (str, bytes)):
        raise ValueError(f"seed must be an int or a sequence of ints (one per prompt), got {seed!r}")
    seeds = list(seed)
    if len(seeds) != batch:
        raise ValueError(f"seed: got {len(seeds)} seeds for {batch} prompts; pass one int or one seed per prompt")
    gens = []
    for i, s in enumerate(seeds):
        try:
            gens.append(torch.Generator(device=device).manual_seed(operator.index(s)))
        except TypeError:
            raise ValueError(f"seed[{i}] must be an int, got {s!r}") from None
    return gens


CACHE_BUCKET_MIN = 256  # slots: the finest bucket step (module docstring, "CUDA graphs")


def cache_bucket(needed: int) -> int:
    """Cache slots a CUDA-graph rollout allocates for ``needed`` = P + M slots: ``needed`` rounded
    up to a multiple of max(256, 2**(ceil(log2 needed) - 4)) (the rule and its reasons: module
    docstring, "CUDA graphs")."""
    if isinstance(needed, bool) or not isinstance(needed, int) or needed < 1:
        raise ValueError(f"cache_bucket: needed must be an int >= 1, got {needed!r}")
    step = max(CACHE_BUCKET_MIN, 1 << max(0, (needed - 1).bit_length() - 4))
    return -(-needed // step) * step


def resolve_cuda_graph(cuda_graph: bool | None, device: torch.device | str) -> bool:
    """The ``cuda_graph`` setting for ``device``: None means on exactly when it is a CUDA device."""
    if cuda_graph is None:
        return torch.device(device).type == "cuda"
    return bool(cuda_graph)


@torch.inference_mode()
def generate(model, prompts: Sequence[Sequence[int]], *, max_new_tokens: int, temperature: float = 1.0,
             top_p: float = 1.0, top_k: int = 0, eos_token_ids: Sequence[int] = (), pad_token_id: int = 0,
             seed: int | Sequence[int] | None = None,
             generator: torch.Generator | Sequence[torch.Generator] | None = None,
             device: torch.device | str | None = None, cuda_graph: bool | None = False,
             stop_check_interval: int = 8, graph_pool: GraphPool | None = None,
             share_prefix: bool = True, num_threads: int | None = None) -> Rollout:
    """Sample completions for ``prompts`` (list of token-id lists, any lengths) from ``model``.

    temperature 0 = greedy. ``seed``: an int seeds one private torch.Generator for the batch
    (reproducible rollouts); a sequence of ints, one per prompt, gives row b its own generator
    seeded with ``seed[b]``, so row b samples exactly what it would sample alone with that seed
    (deliberate choice 3). ``generator`` passes one generator, or one per prompt, explicitly
    (``seed`` wins if both). ``device`` defaults to the model's. ``cuda_graph``: replay the decode
    step as a CUDA graph (True, CUDA only; None: on when ``device`` is CUDA), from ``graph_pool``
    (default: the model's own ``GraphPool.for_model(model)``); see the module docstring.
    ``num_threads``: on a CPU device, the call runs at that many intra-op threads and the caller's
    count comes back on return (module docstring, "Threads"); None: the caller's.
    Returns a ``Rollout`` (shapes in its docstring)."""
    if not isinstance(max_new_tokens, int) or max_new_tokens < 1:
        raise ValueError(f"max_new_tokens must be an int >= 1, got {max_new_tokens!r}")
    check_sampling_args(temperature, top_k, top_p)
    if stop_check_interval < 1:
        raise ValueError(f"stop_check_interval must be >= 1, got {stop_check_interval}")
    if num_threads is not None and (type(num_threads) is not int or num_threads < 1):
        raise ValueError(f"num_threads must be None or an int >= 1, got {num_threads!r}")
    param = next(model.parameters())
    device = torch.device(device) if device is not None else param.device
    with _intra_op_threads(num_threads if device.type == "cpu" else None):
        use_graph = resolve_cuda_graph(cuda_graph, device)
        if use_graph and device.type not in _GraphStep.device_types:
            raise ValueError(f"cuda_graph=True needs a CUDA device, got {device}")
        prompt_ids, prompt_valid = left_pad(prompts, pad_token_id)  # (B, P)
        B, P = prompt_ids.shape
        own_generators = seed is not None  # generators made here: nobody sees their state afterwards
        generator = _generators(seed, generator, B, device)
        M = max_new_tokens
        Lp = shared_prefix_length(prompts) if share_prefix else 0  # the shared block (step 2 of the docstring)
        if Lp:
            suffix_ids, suffix_valid = left_pad([p[Lp:] for p in prompts], pad_token_id)  # (B, Ps)
            suffix_ids, suffix_valid = suffix_ids.to(device), suffix_valid.to(device)
        slots = Lp + (suffix_ids.shape[1] if Lp else P) + M
        prompt_ids, prompt_valid = prompt_ids.to(device), prompt_valid.to(device)
        entry = None
        if use_graph and M > 1:  # a pooled static cache (cache_bucket(slots) slots) and its graph
            pool = graph_pool if graph_pool is not None else GraphPool.for_model(model)
            entry = pool.acquire(model, B, slots, dtype=param.dtype, device=device)
            cache = entry.cache
        else:
            num_layers, num_kv, head_dim = model.kv_layout()
            cache = KVCache(num_layers, B, slots, num_kv, head_dim, dtype=param.dtype, device=device)

        # ---- prefill --------------------------------------------------------------------------
        if Lp:
            cache.open_shared(Lp)  # the common prefix once, at batch 1, into every row's slots [0, Lp)
            model.forward_cached(torch.as_tensor([list(prompts[0][:Lp])], dtype=torch.long, device=device),
                                 torch.arange(Lp, device=device)[None], cache, last_only=True)  # (1, Lp)
            positions = Lp + (suffix_valid.long().cumsum(-1) - 1).clamp(min=0)  # (B, Ps)
            cache.open(suffix_valid)
            logits = model.forward_cached(suffix_ids, positions, cache, last_only=True)[:, -1]  # (B, V)
        else:
            positions = (prompt_valid.long().cumsum(-1) - 1).clamp(min=0)  # (B, P)
            cache.open(prompt_valid)
            logits = model.forward_cached(prompt_ids, positions, cache, last_only=True)[:, -1]  # (B, V)
        next_pos = positions[:, -1:] + 1  # (B, 1)

        step = None
        if entry is not None:
            cache.make_static()  # the graph's write slot = the prompt block's end, in place
            step = entry.step
        V = logits.shape[-1]
        is_eos = torch.zeros(V, dtype=torch.bool, device=device)  # (V,) a lookup: one kernel per step
        eos = [int(e) for e in eos_token_ids if 0 <= int(e) < V]
        if eos:
            is_eos[torch.tensor(eos, dtype=torch.long, device=device)] = True
        noise = (NoiseBlocks(generator, B, V, M, device) if temperature != 0 and own_generators
                 and NoiseBlocks.supported(generator) else None)
        out = torch.full((B, M), pad_token_id, dtype=torch.long, device=device)  # (B, M)
        out_lp = torch.zeros(B, M, dtype=torch.float32, device=device)  # (B, M)
        done = torch.zeros(B, dtype=torch.bool, device=device)  # (B,)
        done_at = torch.zeros(B, M, dtype=torch.bool, device=device)  # (B, M): done before step i

        # ---- decode ---------------------------------------------------------------------------
        for i in range(M):
            tok, lp = select_tokens(logits, temperature=temperature, top_k=top_k, top_p=top_p, generator=generator,
                                    log_noise=None if noise is None else noise.next())
            done_at[:, i] = done
            tok.masked_fill_(done, pad_token_id)
            out[:, i] = tok
            out_lp[:, i] = lp
            if eos:
                done |= is_eos[tok]
            if i + 1 == M or ((i + 1) % stop_check_interval == 0 and bool(done.all())):
                break
            if step is not None:
                logits = step(tok, next_pos)
            else:
                cache.open_decode()
                logits = model.forward_cached(tok[:, None], next_pos, cache)[:, -1]  # (B, V)
            next_pos = next_pos + 1

        # ---- assemble -------------------------------------------------------------------------
        out_mask = ~done_at  # (B, M): a row's tokens up to and including its first EOS
        out_mask[:, i + 1:] = False
        out_lp.masked_fill_(~out_mask, 0.0)
        lengths = out_mask.sum(dim=1)  # (B,)
        G = int(lengths.max())
        tokens = torch.cat([prompt_ids, out[:, :G]], dim=1)  # (B, P + G)
        zeros = torch.zeros(B, P, dtype=torch.bool, device=device)
        completion_mask = torch.cat([zeros, out_mask[:, :G]], dim=1)
        prompt_mask = torch.cat([prompt_valid, torch.zeros(B, G, dtype=torch.bool, device=device)], dim=1)
        logprobs = torch.cat([torch.zeros(B, P, dtype=torch.float32, device=device), out_lp[:, :G]], dim=1)
        out_cpu, lengths_cpu = out[:, :G].cpu(), lengths.cpu()
        completions = [out_cpu[b, : int(lengths_cpu[b])].tolist() for b in range(B)]
        return Rollout(tokens=tokens, prompt_mask=prompt_mask, completion_mask=completion_mask,
                       logprobs=logprobs, completions=completions, finished=done.clone())


@contextlib.contextmanager
def _intra_op_threads(n: int | None):
    """``torch.set_num_threads(n)`` inside the block, the previous count restored after it (None: no change)."""
    before = torch.get_num_threads()
    if n is None or n == before:
        yield
        return
    torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(before)


SHARED_PREFIX_MIN = 16  # tokens: a shorter common prefix is not worth its own forward


def shared_prefix_length(prompts: Sequence[Sequence[int]], minimum: int = SHARED_PREFIX_MIN) -> int:
    """Tokens that every prompt starts with, capped one short of the shortest prompt (every row
    keeps a token of its own for the batched part of the prefill); 0 when fewer than ``minimum``
    or a single prompt (nothing to share)."""
    if len(prompts) < 2:
        return 0
    lists = [[int(t) for t in p] for p in prompts]
    n = min(len(os.path.commonprefix(lists)), min(map(len, lists)) - 1)
    return n if n >= minimum else 0


class _GraphStep:
    """One decode forward captured as a CUDA graph over a static cache (module docstring).

    Captured once, at construction, over a cache in its reset state; ``KVCache.make_static`` sets
    the write slot before each rollout's replays. Holds no reference to the model (a pool lives in
    a weak-keyed dictionary of models): the graph reads the parameters' storage directly."""

    device_types = ("cuda",)  # where it can capture (tests substitute an eager fake)

    def __init__(self, model, cache: KVCache, batch_size: int, device: torch.device) -> None:
        self.cache = cache
        self.tok = torch.zeros(batch_size, 1, dtype=torch.long, device=device)
        self.pos = torch.zeros(batch_size, 1, dtype=torch.long, device=device)
        cache.make_static()
        saved_valid, saved_slot = cache.key_valid.clone(), cache._slot.clone()
        stream = torch.cuda.Stream(device)
        stream.wait_stream(torch.cuda.current_stream(device))
        with torch.cuda.stream(stream):
            for _ in range(2):  # warm-up (allocations, lazy init) outside the graph
                self._body(model)
        torch.cuda.current_stream(device).wait_stream(stream)
        cache.key_valid.copy_(saved_valid)
        cache._slot.copy_(saved_slot)
        # What ``torch.cuda.graph(g, capture_error_mode="thread_local")`` does, minus the
        # ``torch.cuda.empty_cache()`` its __enter__ runs: emptying the allocator at every capture
        # would hand the trainer's cached blocks back to the driver (and cudaMalloc them again).
        torch.cuda.synchronize(device)
        self.graph = torch.cuda.CUDAGraph()
        with torch.cuda.stream(stream):
            self.graph.capture_begin(capture_error_mode="thread_local")  # a private memory pool
            try:
                self.logits = self._body(model)  # (B, V) static output buffer
            finally:
                self.graph.capture_end()

    def _body(self, model) -> torch.Tensor:
        self.cache.static_begin()
        logits = model.forward_cached(self.tok, self.pos, self.cache)[:, -1].float()  # (B, V)
        self.cache.static_end()
        return logits

    def __call__(self, tok: torch.Tensor, pos: torch.Tensor) -> torch.Tensor:
        self.tok.copy_(tok[:, None])
        self.pos.copy_(pos)
        self.graph.replay()
        return self.logits


@dataclasses.dataclass
class _PoolEntry:
    """A static cache and the decode step captured over it (``step(tok (B,), pos (B, 1)) -> (B, V)``)."""

    cache: KVCache
    step: object


_MODEL_POOLS: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()  # model -> its GraphPool


def _weights_signature(model, device) -> tuple:
    """What a captured graph depends on: the device and every parameter's and buffer's (address,
    dtype, shape, stride). In-place updates keep it; replacing a tensor changes it."""
    tensors = list(model.parameters())
    buffers = getattr(model, "buffers", None)
    if buffers is not None:
        tensors += list(buffers())
    return (str(device),) + tuple((t.data_ptr(), t.dtype, tuple(t.shape), t.stride()) for t in tensors)


class GraphPool:
    """CUDA graphs of the decode step that persist across ``generate`` calls (module docstring,
    "CUDA graphs"): entries keyed by (batch size, ``cache_bucket(P + M)``), least recently used
    evicted beyond ``max_entries``, all dropped when the model's weights are replaced (not when
    they are updated in place). ``captures`` counts the graphs captured so far. One model per
    pool; ``GraphPool.for_model(model)`` is the model's default pool."""

    captures: int = 0  # graphs this pool has captured (set per instance)

    def __init__(self, max_entries: int = 4) -> None:
        if isinstance(max_entries, bool) or not isinstance(max_entries, int) or max_entries < 1:
            raise ValueError(f"GraphPool max_entries must be an int >= 1, got {max_entries!r}")
        self.max_entries = max_entries
        self.entries: OrderedDict[tuple[int, int], _PoolEntry] = OrderedDict()
        self.captures = 0
        self._signature: tuple | None = None

    @staticmethod
    def for_model(model) -> "GraphPool":
        """The pool ``generate`` uses for ``model`` by default (created on first use, dropped with the model)."""
        pool = _MODEL_POOLS.get(model)
        if pool is None:
            pool = _MODEL_POOLS[model] = GraphPool()
        return pool

    def __len__(self) -> int:
        return len(self.entries)

    def clear(self) -> None:
        """Drop every entry (its cache and graph)."""
        self.entries.clear()

    def nbytes(self) -> int:
        """Bytes of K/V held by the pooled caches."""
        return sum(e.cache.nbytes() for e in self.entries.values())

    @torch.inference_mode()  # the buffers are inference tensors, as in ``generate``
    def acquire(self, model, batch_size: int, needed: int, *, dtype: torch.dtype,
                device: torch.device | str) -> _PoolEntry:
        """The entry for (``batch_size``, ``cache_bucket(needed)``), its cache reset (empty, dynamic
        mode): reused when present and the weights are the same tensors, else captured anew."""
        device = torch.device(device)
        signature = _weights_signature(model, device)
        if signature != self._signature:  # weights replaced (or first use): every graph is stale
            self.clear()
            self._signature = signature
        key = (int(batch_size), cache_bucket(needed))
        entry = self.entries.get(key)
        if entry is not None:
            self.entries.move_to_end(key)
            entry.cache.reset()
            return entry
        while len(self.entries) >= self.max_entries:  # free the oldest before allocating
            self.entries.popitem(last=False)
        num_layers, num_kv, head_dim = model.kv_layout()
        cache = KVCache(num_layers, key[0], key[1], num_kv, head_dim, dtype=dtype, device=device)
        step = _GraphStep(model, cache, key[0], device)
        cache.reset()
        self.captures += 1
        entry = self.entries[key] = _PoolEntry(cache, step)
        return entry
