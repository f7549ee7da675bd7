"""Student sampling for on-policy distillation: a batched KV-cache sampler (docs/method.md, "Sampling").

``rollout.generate(model, prompts, *, max_new_tokens, ...) -> rollout.Rollout``. The forward
contract a model must implement is documented in ``rollout/sampler.py``; ``rollout.KVCache`` is
the cache it is handed. This package imports torch only (never ``distill``).
"""
from rollout.kv_cache import KVCache
from rollout.sampler import Rollout, generate
from rollout.sampling import sampling_logprobs, select_tokens

__all__ = ["KVCache", "Rollout", "generate", "sampling_logprobs", "select_tokens"]
