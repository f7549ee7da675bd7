"""drive-distill training: SFT, GKD and the dense-feedback RL baseline for Qwen3 planners.

Import-light on purpose (no submodule is imported here). The pieces, one concept per file:
``config`` (typed RunConfig, overrides), ``presets`` (run and model presets), ``tokenizer`` (a
Qwen-style BPE for preset models), ``data`` (chat rendering, answer-only labels, collation),
``batcher`` (the step plan: coins, sharding, seeds), ``distributed`` (FSDP2 helpers),
``checkpoint`` (HF directories + resume state), ``run_setup`` (tokenizer / student / teacher),
``trainer`` (the loop), ``model`` / ``checkpoint_io`` / ``qwen3_config`` (the Qwen3 model, its HF
I/O and its config; ``model`` -> ``checkpoint_io`` -> ``qwen3_config``, never back).
"""
