"""Training checkpoints: an HF model directory plus the state to resume exactly.

Layout of ``RUN/epoch_<k>/`` and ``RUN/step_<n>/`` (style.md 11):
  * ``config.json``, ``model.safetensors`` (``distill.checkpoint_io``: HF names, loads in
    ``transformers.AutoModelForCausalLM``), the tokenizer files and chat template;
  * ``run_config.json``: the resolved ``RunConfig``;
  * ``trainer_state.pt`` (if ``checkpoint.save_state``): step, epoch, optimizer (full, FQN-keyed),
    scheduler, RNG states (torch, CUDA, python, numpy) and the data position (= the global step:
    the batch plan of ``distill.batcher`` is a pure function of the step).
The directory is written under a temporary name next to its destination and moved into place
with ``os.replace``, so a killed run never leaves a half-written checkpoint under a final name.
"""
from __future__ import annotations

import json
import os
import random
import shutil
import tempfile

import numpy as np
import torch

from distill.config import RunConfig, from_dict, to_dict

__all__ = ["save_checkpoint", "write_run_config", "atomic_write_text", "load_trainer_state", "load_run_config", "rng_state", "set_rng_state",
           "latest_checkpoint", "STATE_FILE", "RUN_CONFIG_FILE"]

STATE_FILE = "trainer_state.pt"
RUN_CONFIG_FILE = "run_config.json"


def rng_state() -> dict:
    return {"torch": torch.get_rng_state(), "python": random.getstate(), "numpy": np.random.get_state(),
            "cuda": torch.cuda.get_rng_state_all() if torch.cuda.is_available() else None}


def set_rng_state(state: dict) -> None:
    torch.set_rng_state(state["torch"])
    random.setstate(state["python"])
    np.random.set_state(state["numpy"])
    if state.get("cuda") is not None and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])


def atomic_write_text(path: str, text: str) -> None:
    """Write ``text`` to a temp file beside ``path``, then os.replace it into place."""
    fd, tmp = tempfile.mkstemp(dir=os.path.dirname(os.path.abspath(path)), prefix="." + os.path.basename(path))
    try:
        with os.fdopen(fd, "w") as f:
            f.write(text)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.remove(tmp)
        raise


def write_run_config(path: str, cfg: RunConfig) -> None:
    atomic_write_text(path, json.dumps(to_dict(cfg), indent=2) + "\n")


def save_checkpoint(path: str | os.PathLike, *, model_state: dict, model_config, tokenizer, run_config: RunConfig,
                    trainer_state: dict | None = None) -> None:
    """Write one checkpoint directory atomically (call on rank 0 only).

    Args:
        model_state: full state dict, our parameter names (``distill.model.CausalLM``), any device.
        model_config: ``distill.model.Qwen3Config`` of the student.
        tokenizer: a ``transformers`` tokenizer (saved with its chat template).
        trainer_state: the resume state, or None to write a model-only checkpoint.
    """
    import dataclasses

    from distill.checkpoint_io import save_hf_checkpoint
    from distill.tokenizer import save_tokenizer

    path = os.path.abspath(os.fspath(path))
    parent = os.path.dirname(path)
    os.makedirs(parent, exist_ok=True)
    tmp = tempfile.mkdtemp(dir=parent, prefix="." + os.path.basename(path) + ".tmp-")
    try:
        dtype = str(next(iter(model_state.values())).dtype).replace("torch.", "")
        save_hf_checkpoint(tmp, dataclasses.replace(model_config, torch_dtype=dtype).to_hf_dict(), model_state)
        save_tokenizer(tokenizer, tmp)
        write_run_config(os.path.join(tmp, RUN_CONFIG_FILE), run_config)
        if trainer_state is not None:
            torch.save(trainer_state, os.path.join(tmp, STATE_FILE))
        if os.path.exists(path):  # replacing an older checkpoint of the same name
            old = tempfile.mkdtemp(dir=parent, prefix="." + os.path.basename(path) + ".old-")
            os.replace(path, os.path.join(old, "x"))
            os.replace(tmp, path)
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.replace(tmp, path)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def load_run_config(path: str | os.PathLike) -> RunConfig:
    fn = os.path.join(os.fspath(path), RUN_CONFIG_FILE)
    if not os.path.isfile(fn):
        raise FileNotFoundError(f"{path} is not a training checkpoint: no {RUN_CONFIG_FILE}")
    with open(fn) as f:
        try:
            return from_dict(json.load(f))
        except json.JSONDecodeError as e:
            raise ValueError(f"{fn} is not valid JSON: {e}") from None


def load_trainer_state(path: str | os.PathLike) -> dict:
    fn = os.path.join(os.fspath(path), STATE_FILE)
    if not os.path.isfile(fn):
        raise FileNotFoundError(f"{path} has no {STATE_FILE} (written with checkpoint.save_state=false?)")
    state = torch.load(fn, map_location="cpu", weights_only=False)
    for key in ("step", "optimizer", "scheduler", "rng"):
        if key not in state:
            raise ValueError(f"{fn} lacks the field {key!r}")
    return state


def latest_checkpoint(run_dir: str | os.PathLike) -> str | None:
    """The resumable checkpoint of ``run_dir`` with the highest step, or None."""
    best, best_step = None, -1
    run_dir = os.fspath(run_dir)
    if not os.path.isdir(run_dir):
        return None
    for name in os.listdir(run_dir):
        p = os.path.join(run_dir, name)
        if (name.startswith("epoch_") or name.startswith("step_")) and os.path.isfile(os.path.join(p, STATE_FILE)):
            step = torch.load(os.path.join(p, STATE_FILE), map_location="cpu", weights_only=False)["step"]
            if step > best_step:
                best, best_step = p, step
    return best
