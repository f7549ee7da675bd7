"""The miniature experiment (``python -m distill.experiment --recipe mini --out runs/mini``): its
recipes, stages and report. It imports ``distill.evaluation``, ``distill.training`` and
``distill.qwen3``; nothing imports it."""
