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
The directory is written under a temporary name next to its destination (``.NAME.tmp-*``) and
moved into place with ``os.replace``, so a killed run never leaves a half-written checkpoint under a
final name; an older checkpoint of the same name is first moved aside (``.NAME.old-*``), and put
back by ``distill.run_dir`` if the process died before the new one was in place. Loading a resume
state admits tensors and plain containers only (``torch.load(weights_only=True)``).
"""
from __future__ import annotations

import json
import os
import pickle
import random
import shutil
import tempfile

import numpy as np
import torch

from distill.config import RunConfig, from_dict, to_dict
from planning_eval.files import atomic_write_text, disk_full, umask_mode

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
    """Every RNG's state in tensors and plain containers (what ``torch.load(weights_only=True)`` reads)."""
    kind, keys, pos, has_gauss, cached = np.random.get_state()
    return {"torch": torch.get_rng_state(), "python": random.getstate(),
            "numpy": {"kind": str(kind), "keys": torch.from_numpy(keys.astype(np.int64)), "pos": int(pos),
                      "has_gauss": int(has_gauss), "cached_gaussian": float(cached)},
            "cuda": torch.cuda.get_rng_state_all() if torch.cuda.is_available() else None}


def set_rng_state(state: dict) -> None:
    torch.set_rng_state(state["torch"])
    random.setstate(state["python"])
    n = state["numpy"]
    np.random.set_state((n["kind"], n["keys"].numpy().astype(np.uint32), n["pos"], n["has_gauss"],
                         n["cached_gaussian"]))
    if state.get("cuda") is not None and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])


def write_run_config(path: str, cfg: RunConfig) -> None:
    atomic_write_text(path, json.dumps(to_dict(cfg), indent=2) + "\n")


FAULT_ENV = "DRIVE_DISTILL_FAULT"


def _fault_point(path: str, point: str) -> None:
    """Fault injection for the tests: with ``DRIVE_DISTILL_FAULT=<checkpoint name>:<point>`` the
    process dies (as ``kill -9`` would) at that point of writing that checkpoint. Points: ``weights``
    (weights written, the rest not), ``state`` (all files written, not yet moved into place), ``swap``
    (an older checkpoint of the same name moved aside, the new one not yet in place)."""
    if os.environ.get(FAULT_ENV) == f"{os.path.basename(path)}:{point}":
        os._exit(137)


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
        os.chmod(tmp, umask_mode(directory=True))  # mkdtemp makes it owner-only
        dtype = str(next(iter(model_state.values())).dtype).replace("torch.", "")
        config = dataclasses.replace(with_stop_ids(model_config, tokenizer), torch_dtype=dtype)
        save_hf_checkpoint(tmp, config.to_hf_dict(), model_state)
        _fault_point(path, "weights")
        save_tokenizer(tokenizer, tmp)
        gen = generation_config(tokenizer, None if run_config is None else run_config.sampling, base_generation)
        atomic_write_text(os.path.join(tmp, GENERATION_CONFIG_FILE), json.dumps(gen, indent=2) + "\n")
        if run_config is not None:
            write_run_config(os.path.join(tmp, RUN_CONFIG_FILE), run_config)
        if trainer_state is not None:
            torch.save(trainer_state, os.path.join(tmp, STATE_FILE))
        _fault_point(path, "state")
        if os.path.exists(path):  # replacing an older checkpoint of the same name
            old = tempfile.mkdtemp(dir=parent, prefix="." + os.path.basename(path) + ".old-")
            os.replace(path, os.path.join(old, "x"))
            _fault_point(path, "swap")
            os.replace(tmp, path)
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.replace(tmp, path)
    except BaseException as e:
        shutil.rmtree(tmp, ignore_errors=True)
        err = disk_full(e, path)
        if err is e:
            raise
        raise err from None


def load_run_config(path: str | os.PathLike) -> RunConfig:
    fn = os.path.join(os.fspath(path), RUN_CONFIG_FILE)
    if not os.path.isfile(fn):
        raise FileNotFoundError(f"{path} is not a training checkpoint: no {RUN_CONFIG_FILE}")
    with open(fn) as f:
        try:
            return from_dict(json.load(f))
        except json.JSONDecodeError as e:
            raise ValueError(f"{fn} is not valid JSON: {e}") from None


def _load_state(fn: str) -> dict:
    """``torch.load`` with ``weights_only=True``: tensors and plain containers only, so a state file
    placed in a run folder cannot run code when it is read."""
    try:
        state = torch.load(fn, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as e:
        raise ValueError(f"{fn}: refused to load: it holds objects other than tensors and plain containers "
                         f"(a resume state this project did not write, or one from an older version): "
                         f"{str(e).splitlines()[0]}") from None
    except (RuntimeError, EOFError, OSError) as e:
        raise ValueError(f"{fn} is not a readable resume state (truncated or corrupt?): {e}") from None
    if not isinstance(state, dict):
        raise ValueError(f"{fn}: a resume state must be a dict, got {type(state).__name__}")
    return state


def load_trainer_state(path: str | os.PathLike) -> dict:
    fn = os.path.join(os.fspath(path), STATE_FILE)
    if not os.path.isfile(fn):
        raise FileNotFoundError(f"{path} has no {STATE_FILE} (written with checkpoint.save_state=false?)")
    state = _load_state(fn)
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
            step = _load_state(os.path.join(p, STATE_FILE))["step"]
            if step > best_step:
                best, best_step = p, step
    return best
