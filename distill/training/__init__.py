"""Training: ``config`` (typed RunConfig, overrides), ``presets``, ``methods`` (the method table),
``data`` (chat rendering, answer-only labels, collation), ``batcher`` (the step plan), ``distributed``
(FSDP2), ``checkpoint`` / ``safe_dcp`` (HF directories and resume state), ``run_dir``,
``run_setup``, ``teacher_prompts``, ``dryrun`` and ``trainer`` (the loop). It imports ``distill.qwen3``."""
