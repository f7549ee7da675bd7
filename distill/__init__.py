"""drive-distill: SFT, GKD and the dense-feedback RL baseline for Qwen3 planners.

Four sub-packages, each importing only those below it (docs/interfaces.md; tests/test_imports.py):

- ``distill.qwen3``: the Qwen3 model family: model, ``config.json`` fields, tokenizer, chat
  templates, Hugging Face directory I/O;
- ``distill.training``: the run config and presets, the method table, data, batcher, FSDP,
  checkpoints, run directory, dry run and the training loop;
- ``distill.evaluation``: greedy evaluation, the closed-loop model planner, digit losses;
- ``distill.experiment``: the miniature (``python -m distill.experiment``).

Import-light on purpose: no sub-package is imported here.
"""
