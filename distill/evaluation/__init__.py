"""Evaluation of a checkpoint: ``evaluate`` (greedy answers and their metrics), ``closed_loop`` (the
model as a closed-loop planner), ``digits`` (per-digit losses). It imports ``distill.training`` and
``distill.qwen3``."""
