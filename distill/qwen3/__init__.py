"""The Qwen3 model family: ``model`` (the decoder), ``config`` (``config.json`` fields),
``tokenizer`` (a Qwen-style BPE for preset models; loading), ``chat`` (templates), ``hf_io``
(Hugging Face directory I/O). It imports nothing else of ``distill``."""
