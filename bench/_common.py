"""Pieces the bench scripts share: device sync, the figure table, and the synthetic setup
(data + tokenizer + a random tiny-teacher checkpoint) that the training benches start from.
The scripts run as ``python bench/NAME.py``, so this directory is on ``sys.path`` and they
``import _common``; it puts the repository root there too."""
from __future__ import annotations

import os
import sys

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


def sync(device) -> None:
    import torch

    if device.type == "cuda":
        torch.cuda.synchronize(device)


def print_figures(title: str, rows, value_width: int) -> None:
    """``title``, then one ``figure  value  target`` line per (name, value, target) row."""
    w = max(len(r[0]) for r in rows)
    print(title)
    print(f"{'figure':<{w}}  {'value':<{value_width}}  target")
    for name, val, target in rows:
        print(f"{name:<{w}}  {val:<{value_width}}  {target}")


def synthetic_data_and_tokenizer(data: str, num_train: int, num_val: int, *, seed: int = 0, vocab_size: int = 1024,
                                 splits=("train",), **options):
    """``planning_eval.synthetic`` scenes written to ``data`` and a BPE trained on the messages of
    ``splits``; ``options`` go to ``write_dataset`` (e.g. ``max_objects``). Returns the tokenizer."""
    from planning_eval.synthetic import write_dataset

    write_dataset(data, num_train, num_val, seed, **options)
    return tokenizer_for(data, vocab_size, splits=splits)


def tokenizer_for(data: str, vocab_size: int, *, splits=("train",), numbers: str = "digits"):
    """A BPE (``distill.qwen3.tokenizer.train_tokenizer``) trained on the messages of ``data``'s ``splits``."""
    from distill.qwen3.tokenizer import train_tokenizer
    from planning_eval import load_messages
    from planning_eval.layout import split_file

    texts = [m["content"] for name in splits for r in load_messages(split_file(data, name))
             for m in r["messages"]]
    return train_tokenizer(texts, vocab_size, numbers=numbers)


def save_tiny_teacher(path: str, tokenizer, run_config, seed: int = 1) -> str:
    """A random ``tiny-teacher`` at the tokenizer's vocabulary (rounded up to 64), saved as a
    training checkpoint at ``path``; returns ``path``."""
    from distill.qwen3.model import CausalLM
    from distill.qwen3.tokenizer import model_vocab_size
    from distill.training.checkpoint import save_checkpoint
    from distill.training.presets import model_preset

    model = CausalLM(model_preset("tiny-teacher", model_vocab_size(tokenizer)), seed=seed)
    save_checkpoint(path, model_state=model.state_dict(), model_config=model.config, tokenizer=tokenizer,
                    run_config=run_config)
    return path
