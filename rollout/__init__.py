"""Student sampling for on-policy distillation: a batched KV-cache sampler (docs/method.md, "Sampling").

``rollout.generate(model, prompts, *, max_new_tokens, ...) -> rollout.Rollout``. The forward
contract a model must implement is documented in ``rollout/sampler.py``; ``rollout.KVCache`` is
the cache it is handed; ``rollout.GraphPool`` keeps CUDA graphs of the decode step across calls
(``cuda_graph=True``). ``rollout.speculative_generate(target, draft, prompts, *, k, ...)`` decodes
with a draft model proposing k tokens per target forward (``rollout/speculative.py``). This package
imports torch only (never ``distill``).
"""
from rollout.kv_cache import KVCache
from rollout.sampler import (
    GraphPool,
    Rollout,
    cache_bucket,
    generate,
    left_pad,
    resolve_cuda_graph,
    shared_prefix_length,
)
from rollout.sampling import sampling_logprobs, select_tokens
from rollout.speculative import SpeculativeRollout, speculative_generate

__all__ = ["GraphPool", "KVCache", "Rollout", "SpeculativeRollout", "cache_bucket", "generate", "left_pad",
           "resolve_cuda_graph", "sampling_logprobs", "select_tokens", "shared_prefix_length",
           "speculative_generate"]
