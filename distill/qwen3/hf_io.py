"""HF-directory checkpoint I/O for ``distill.qwen3.model.CausalLM`` (safetensors; no transformers classes).

Layout read: ``config.json`` plus either ``model.safetensors`` or shards listed in
``model.safetensors.index.json`` (``{"weight_map": {tensor name: shard file}}``).
Layout written: ``config.json`` + one ``model.safetensors`` with HF Qwen3 tensor names
(``model.embed_tokens.weight``, ``model.layers.{i}.self_attn.q_proj.weight``, ..., ``model.norm.weight``,
and ``lm_head.weight`` only when the head is untied: a tied Qwen3 checkpoint has no lm_head tensor).
Every file is written to a temp file in the target directory and moved into place with os.replace;
config.json is written last, so a directory with a config.json holds complete weights.

Our module names differ from HF's only by the ``model.`` prefix on everything except ``lm_head``.
Depends on the config type (``distill.qwen3.config``), never on ``distill.qwen3.model``: the model imports
this module for ``CausalLM.from_pretrained`` / ``save_pretrained``, not the reverse.
"""
from __future__ import annotations

import json
import os
from typing import Any

import torch
from safetensors import safe_open
from safetensors.torch import save_file

from distill.qwen3.config import Qwen3Config
from planning_eval.files import atomic_path

__all__ = ["load_hf_checkpoint", "save_hf_checkpoint", "check_state_dict", "hf_name", "our_name"]

_INDEX = "model.safetensors.index.json"
_SINGLE = "model.safetensors"


def hf_name(name: str) -> str:
    """Our state-dict key -> the HF Qwen3ForCausalLM key."""
    return name if name.startswith("lm_head.") else "model." + name


def our_name(name: str) -> str:
    """HF key -> our key (inverse of ``hf_name``)."""
    return name[len("model."):] if name.startswith("model.") else name


def load_hf_checkpoint(path: str | os.PathLike):
    """Read (Qwen3Config, {our name: tensor}) from an HF directory; raises FileNotFoundError /
    ValueError naming the missing file or the bad field."""
    path = os.fspath(path)
    if not os.path.isdir(path):
        raise FileNotFoundError(f"checkpoint directory not found: {path}")
    config = Qwen3Config.from_json(os.path.join(path, "config.json"))
    single, index = os.path.join(path, _SINGLE), os.path.join(path, _INDEX)
    if os.path.isfile(single):
        files = [single]
    elif os.path.isfile(index):
        with open(index) as f:
            try:
                weight_map = json.load(f)["weight_map"]
            except (json.JSONDecodeError, KeyError, TypeError) as e:
                raise ValueError(f"{index} has no valid 'weight_map': {e}") from None
        files = [os.path.join(path, s) for s in sorted(set(weight_map.values()))]
        for fn in files:
            if not os.path.isfile(fn):
                raise FileNotFoundError(f"shard listed in {index} not found: {fn}")
    else:
        raise FileNotFoundError(f"no {_SINGLE} or {_INDEX} in {path} (only safetensors checkpoints are supported)")
    state: dict[str, torch.Tensor] = {}
    for fn in files:
        try:
            with safe_open(fn, framework="pt") as f:
                for key in f.keys():
                    if key in state:
                        raise ValueError(f"tensor {key!r} appears in more than one shard ({fn})")
                    state[our_name(key)] = f.get_tensor(key)
        except ValueError:
            raise
        except Exception as e:  # safetensors raises its own error types for a truncated or corrupt file
            raise ValueError(f"{fn} is not a readable safetensors file (truncated or corrupt?): "
                             f"{type(e).__name__}: {e}") from None
    return config, state


def _deciding_fields(names: list[str]) -> list[str]:
    """The config.json fields that decide whether the tensors ``names`` exist."""
    fields = []
    if any(n.endswith("_proj.bias") and ".self_attn." in n for n in names):
        fields.append("attention_bias")
    if "lm_head.weight" in names:
        fields.append("tie_word_embeddings")
    return fields


def check_state_dict(state: dict[str, torch.Tensor], expected: dict[str, torch.Size], *, tied: bool,
                     source: str, config_file: str | None = None) -> None:
    """Raise ValueError naming missing / unexpected tensors and shape mismatches (HF names), and
    the fields of ``config_file`` that decide them (a field missing there takes transformers'
    default, which may not be what the weights were saved with). A tied model silently drops a
    redundant ``lm_head.weight`` (as transformers does)."""
    if tied:
        state.pop("lm_head.weight", None)
    missing = sorted(hf_name(k) for k in expected if k not in state)
    unexpected = sorted(hf_name(k) for k in state if k not in expected)
    if missing or unexpected:
        parts = []
        if missing:
            parts.append(f"missing tensors {missing[:8]}{' ...' if len(missing) > 8 else ''}")
        if unexpected:
            parts.append(f"unexpected tensors {unexpected[:8]}{' ...' if len(unexpected) > 8 else ''}")
        fields = _deciding_fields(missing + unexpected)
        hint = f" (decided by {config_file} field(s) {fields})" if config_file and fields else ""
        raise ValueError(f"checkpoint {source}: " + "; ".join(parts) + hint)
    for k, shape in expected.items():
        if tuple(state[k].shape) != tuple(shape):
            hint = f" (from the shape fields of {config_file})" if config_file else ""
            raise ValueError(f"checkpoint {source}: tensor {hf_name(k)!r} has shape {tuple(state[k].shape)}, "
                             f"expected {tuple(shape)}{hint}")


def _atomic_write(path: str, write) -> None:
    """``write(tmp)`` then move ``tmp`` to ``path`` (``planning_eval.files.atomic_path``)."""
    with atomic_path(path) as tmp:
        write(tmp)


def save_hf_checkpoint(path: str | os.PathLike, config_dict: dict[str, Any],
                       state: dict[str, torch.Tensor]) -> None:
    """Write ``state`` (our names) as model.safetensors and ``config_dict`` as config.json in ``path``."""
    path = os.fspath(path)
    os.makedirs(path, exist_ok=True)
    tensors = {}
    seen: dict[int, str] = {}
    for k, t in state.items():
        if k == "inv_freq" or k.endswith(".inv_freq"):
            continue
        if config_dict.get("tie_word_embeddings") and k == "lm_head.weight":
            continue
        t = t.detach()
        if t.device.type != "cpu":
            t = t.cpu()
        ptr = t.data_ptr()
        # safetensors refuses shared storage; a clone keeps both names valid if it ever happens.
        tensors[hf_name(k)] = t.clone().contiguous() if ptr in seen else t.contiguous()
        seen[ptr] = k
    _atomic_write(os.path.join(path, _SINGLE), lambda tmp: save_file(tensors, tmp, metadata={"format": "pt"}))
    stale = os.path.join(path, _INDEX)
    if os.path.exists(stale):  # a previous sharded save would shadow nothing but confuse readers
        os.remove(stale)

    def write_json(tmp: str) -> None:
        with open(tmp, "w") as f:
            json.dump(config_dict, f, indent=2)
            f.write("\n")

    _atomic_write(os.path.join(path, "config.json"), write_json)
