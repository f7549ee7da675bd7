"""Training checkpoints: an HF model directory plus the state to resume exactly.

Layout of ``RUN/epoch_<k>/`` and ``RUN/step_<n>/``:
  * ``config.json``, ``model.safetensors`` (``distill.checkpoint_io``: HF names, loads in
    ``transformers.AutoModelForCausalLM``), the tokenizer files and chat template;
  * the stop tokens where ``transformers`` generation reads them, so a checkpoint generates
    correctly outside the project: ``config.json`` has ``eos_token_id`` ``<|im_end|>`` and
    ``pad_token_id`` ``<|endoftext|>`` (ids a loaded real Qwen3 config already had are kept), and
    ``generation_config.json`` has the stop set (``<|im_end|>``, ``<|endoftext|>``), the pad id and
    the run's sampling settings (do_sample, temperature, top_k, top_p, max_new_tokens), over the
    fields of the source model's own generation_config.json (``base_generation``);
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

__all__ = ["save_checkpoint", "with_stop_ids", "generation_config", "read_generation_config", "write_run_config",
           "atomic_write_text", "load_trainer_state", "load_run_config", "rng_state", "set_rng_state",
           "latest_checkpoint", "STATE_FILE", "RUN_CONFIG_FILE", "GENERATION_CONFIG_FILE"]

STATE_FILE = "trainer_state.pt"
RUN_CONFIG_FILE = "run_config.json"
GENERATION_CONFIG_FILE = "generation_config.json"


def with_stop_ids(model_config, tokenizer):
    """``model_config`` with ``eos_token_id`` = ``<|im_end|>`` and ``pad_token_id`` = ``<|endoftext|>``
    where they are unset (a real Qwen3 chat config already has its own, which are kept)."""
    import dataclasses

    from distill.tokenizer import eos_token_ids, pad_token_id

    eos = model_config.eos_token_id if model_config.eos_token_id is not None else eos_token_ids(tokenizer)[0]
    pad = model_config.pad_token_id if model_config.pad_token_id is not None else pad_token_id(tokenizer)
    return dataclasses.replace(model_config, eos_token_id=eos, pad_token_id=pad)


def generation_config(tokenizer, sampling=None, base: dict | None = None) -> dict:
    """The ``generation_config.json`` of a checkpoint: ``base`` (the source model's), then the stop
    set (ours first, any further ids of ``base`` kept), the pad id and, with a
    ``distill.config.SamplingConfig``, its sampling settings."""
    from distill.tokenizer import eos_token_ids, pad_token_id

    gen = dict(base or {})
    old = gen.get("eos_token_id")
    old = [] if old is None else [old] if isinstance(old, int) else list(old)
    eos = list(eos_token_ids(tokenizer))
    eos += [i for i in old if i not in eos]
    gen.update(eos_token_id=eos if len(eos) > 1 else eos[0], pad_token_id=pad_token_id(tokenizer))
    if sampling is not None:
        gen.update(do_sample=True, temperature=sampling.temperature, top_k=sampling.top_k, top_p=sampling.top_p,
                   max_new_tokens=sampling.max_new_tokens)
    return dict(sorted(gen.items()))


def read_generation_config(model_dir: str | os.PathLike) -> dict | None:
    """A model directory's generation_config.json as a dict (None when it has none)."""
    fn = os.path.join(os.fspath(model_dir), GENERATION_CONFIG_FILE)
    if not os.path.isfile(fn):
        return None
    with open(fn) as f:
        try:
            d = json.load(f)
        except json.JSONDecodeError as e:
            raise ValueError(f"{fn} is not valid JSON: {e}") from None
    if not isinstance(d, dict):
        raise ValueError(f"{fn} must hold a JSON object, got {type(d).__name__}")
    return d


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


def save_checkpoint(path: str | os.PathLike, *, model_state: dict, model_config, tokenizer,
                    run_config: RunConfig | None, trainer_state: dict | None = None,
                    base_generation: dict | None = None) -> None:
    """Write one checkpoint directory atomically (call on rank 0 only).

    Args:
        model_state: full state dict, our parameter names (``distill.model.CausalLM``), any device.
        model_config: ``distill.model.Qwen3Config`` of the student.
        tokenizer: a ``transformers`` tokenizer (saved with its chat template).
        run_config: written as run_config.json, its sampling settings into generation_config.json;
            None for a model directory that no run wrote (no run_config.json, stop ids only).
        trainer_state: the resume state, or None to write a model-only checkpoint.
        base_generation: the source model's generation_config.json fields, kept where ours are silent.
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
        config = dataclasses.replace(with_stop_ids(model_config, tokenizer), torch_dtype=dtype)
        save_hf_checkpoint(tmp, config.to_hf_dict(), model_state)
        save_tokenizer(tokenizer, tmp)
        gen = generation_config(tokenizer, None if run_config is None else run_config.sampling, base_generation)
        atomic_write_text(os.path.join(tmp, GENERATION_CONFIG_FILE), json.dumps(gen, indent=2) + "\n")
        if run_config is not None:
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
