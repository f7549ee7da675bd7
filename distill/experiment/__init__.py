"""The miniature experiment (``python -m distill.experiment --recipe mini --out runs/mini``): its
recipes, stages and report (modules and contracts: docs/experiment.md). It imports
``distill.evaluation``, ``distill.training`` and ``distill.qwen3``; nothing imports it."""
