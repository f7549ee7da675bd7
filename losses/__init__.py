"""Distillation and SFT losses as pure tensor functions (torch only, no side effects at import).

Plain-logit losses (``jsd``, ``advantage``), their fused chunked LM-head versions (``fused``),
and no-grad diagnostics (``metrics``). Every loss is (sum over valid tokens of weight * loss) /
num_tokens; ``sequence_weights`` gives the per-sequence average (``_rows``).

Shape letters (the project's legend, docs/interfaces.md "Shape letters", used in every module): B
batch, T time, N = B * T rows, R valid rows, C chunk rows, V vocabulary, H student hidden, K
teacher hidden.
"""
from ._rows import sequence_weights
from .advantage import sampled_token_advantage
from .fused import default_chunk_size, fused_linear_advantage, fused_linear_cross_entropy, fused_linear_jsd
from .jsd import generalized_jsd
from .metrics import entropy, kl_estimate, token_logprobs, token_metrics

__all__ = [
    "generalized_jsd",
    "sampled_token_advantage",
    "fused_linear_jsd",
    "fused_linear_advantage",
    "fused_linear_cross_entropy",
    "default_chunk_size",
    "sequence_weights",
    "kl_estimate",
    "entropy",
    "token_metrics",
    "token_logprobs",
]
