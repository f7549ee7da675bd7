"""The Qwen3 model configuration: ``Qwen3Config``, HF ``config.json`` in and out.

One place for the config type, so the model (``distill.qwen3.model``, which re-exports it) and its
checkpoint I/O (``distill.qwen3.hf_io``) both depend on it and not on each other.

Contract:
  * Fields carry their HF names; ``__post_init__`` refuses a shape or an option whose math the
    model does not implement, with a ``ValueError`` naming the field.
  * ``Qwen3Config.from_hf_dict(d, source)`` reads a config dict as transformers' Qwen3Config reads
    it: the shape fields (``HF_REQUIRED``) must be present, every other field we use takes
    transformers' default when absent (``HF_DEFAULTS``); other architectures, ``auto_map``,
    quantized checkpoints and other RoPE types are ``ValueError``s naming ``source`` and the field.
  * ``Qwen3Config.from_json(path)`` reads a ``config.json`` (or a directory holding one);
    ``read_config_json(path)`` is its first step alone, the check to make before transformers
    opens a folder. ``config.to_hf_dict()`` is a ``config.json`` transformers loads as a
    ``Qwen3ForCausalLM``.
The details are in docs/training.md ("The model config"). Imports the standard library only.
"""
from __future__ import annotations

import dataclasses
import json
import os
from typing import Any

__all__ = ["Qwen3Config", "HF_REQUIRED", "HF_DEFAULTS", "MODEL_TYPES", "read_config_json", "read_json_object",
           "refuse_auto_map"]

MODEL_TYPES = ("qwen3",)  # the HF model_type values whose math distill.qwen3.model implements

# The shape fields a config.json must give: transformers' Qwen3Config defaults for them (hidden 4096,
# MLP 22016, 32 layers, 32 heads, 32 KV heads, head_dim 128, vocab 151936) are an 8B-like shape no
# published Qwen3 has, and this dataclass's defaults differ from them (MLP 12288, 36 layers, 8 KV
# heads), so a missing one is an error rather than a guess either side could make differently.
HF_REQUIRED = ("vocab_size", "hidden_size", "intermediate_size", "num_hidden_layers", "num_attention_heads",
               "num_key_value_heads", "head_dim")

# What transformers' Qwen3Config (5.x; the same values in 4.51+) takes for each other field we read
# when config.json lacks it; "rope_theta" is its RoPE base when neither rope_theta nor the RoPE dict
# gives one (``default_theta``).
HF_DEFAULTS: dict[str, Any] = {
    "hidden_act": "silu", "max_position_embeddings": 32768, "initializer_range": 0.02, "rms_norm_eps": 1e-6,
    "rope_theta": 10_000.0, "tie_word_embeddings": False, "attention_bias": False, "attention_dropout": 0.0,
    "use_sliding_window": False, "max_window_layers": 28, "bos_token_id": None, "eos_token_id": None,
    "pad_token_id": None,
}
# Fields that may be null in config.json (transformers reads null as "none" or "derive it").
_NULLABLE = {"bos_token_id", "eos_token_id", "pad_token_id", "max_window_layers", "num_key_value_heads"}


@dataclasses.dataclass
class Qwen3Config:
    """Qwen3 hyper-parameters under their HF field names (defaults: Qwen3-8B-like)."""

    vocab_size: int = 151936
    hidden_size: int = 4096
    intermediate_size: int = 12288
    num_hidden_layers: int = 36
    num_attention_heads: int = 32
    num_key_value_heads: int = 8
    head_dim: int = 128
    hidden_act: str = "silu"
    max_position_embeddings: int = 40960
    initializer_range: float = 0.02
    rms_norm_eps: float = 1e-6
    rope_theta: float = 1_000_000.0
    tie_word_embeddings: bool = False
    attention_bias: bool = False
    attention_dropout: float = 0.0
    use_sliding_window: bool = False
    max_window_layers: int = 36
    bos_token_id: int | None = None
    eos_token_id: int | list[int] | None = None
    pad_token_id: int | None = None
    torch_dtype: str = "float32"

    def __post_init__(self) -> None:
        for name in ("vocab_size", "hidden_size", "intermediate_size", "num_hidden_layers",
                     "num_attention_heads", "num_key_value_heads", "head_dim"):
            value = getattr(self, name)
            if not isinstance(value, int) or isinstance(value, bool) or value <= 0:
                raise ValueError(f"Qwen3Config.{name} must be a positive int, got {value!r}")
        if self.num_attention_heads % self.num_key_value_heads:
            raise ValueError(
                f"Qwen3Config.num_attention_heads ({self.num_attention_heads}) must be a multiple of "
                f"num_key_value_heads ({self.num_key_value_heads})")
        if self.head_dim % 2:
            raise ValueError(f"Qwen3Config.head_dim must be even for RoPE, got {self.head_dim}")
        if self.hidden_act != "silu":
            raise ValueError(f"Qwen3Config.hidden_act={self.hidden_act!r} is not supported (only 'silu')")
        if self.use_sliding_window:
            raise ValueError("Qwen3Config.use_sliding_window=True is not supported (full attention only)")
        if self.attention_dropout:
            raise ValueError(f"Qwen3Config.attention_dropout={self.attention_dropout} is not supported (only 0)")
        if not self.rope_theta > 0:
            raise ValueError(f"Qwen3Config.rope_theta must be > 0, got {self.rope_theta}")

    # ---- HF config.json <-> dataclass ---------------------------------------------------------
    @classmethod
    def from_hf_dict(cls, d: dict[str, Any], source: str = "config") -> "Qwen3Config":
        """Build from an HF Qwen3 config dict as transformers' Qwen3Config reads it (module
        docstring); ``source`` (the file) starts every error message. Raises ValueError for other
        architectures, missing shape fields, and options whose math this implementation lacks."""
        if not isinstance(d, dict):
            raise ValueError(f"{source}: config must be a JSON object, got {type(d).__name__}")
        _check_model_type(d, source)
        refuse_auto_map(d, source)
        archs = d.get("architectures")
        if archs is not None and "Qwen3ForCausalLM" not in archs:
            raise ValueError(f"{source}: architectures must include 'Qwen3ForCausalLM', got {archs!r}")
        if d.get("quantization_config") is not None:
            raise ValueError(f"{source}: quantization_config is set: quantized checkpoints are not supported")
        missing = [k for k in HF_REQUIRED if k not in d]
        if missing:
            raise ValueError(f"{source}: required field(s) {missing} missing (the model's shape is not guessed)")
        for k in HF_REQUIRED:
            if d[k] is None and k not in _NULLABLE:
                raise ValueError(f"{source}: field {k!r} is null (a positive int is required)")
        layer_types = d.get("layer_types")
        if layer_types is not None and any(t != "full_attention" for t in layer_types):
            raise ValueError(f"{source}: layer_types must all be 'full_attention', got {sorted(set(layer_types))}")
        fields = {f.name for f in dataclasses.fields(cls)}
        kwargs = {k: v for k, v in HF_DEFAULTS.items() if k in fields}
        for k, v in d.items():
            if k not in fields or k in ("torch_dtype", "rope_theta"):
                continue
            if v is None and k not in _NULLABLE:
                raise ValueError(f"{source}: field {k!r} is null")
            kwargs[k] = v
        if kwargs.get("num_key_value_heads") is None:  # null: one KV head per query head, as transformers
            kwargs["num_key_value_heads"] = d["num_attention_heads"]
        if kwargs.get("max_window_layers") is None:  # null: unused (no sliding window), transformers' default
            kwargs["max_window_layers"] = HF_DEFAULTS["max_window_layers"]
        kwargs["rope_theta"] = _rope_theta(d, source)
        for k in ("rms_norm_eps", "initializer_range"):
            v = kwargs[k]
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not v > 0:
                raise ValueError(f"{source}: field {k!r} must be a positive number, got {v!r}")
        for k in ("tie_word_embeddings", "attention_bias", "use_sliding_window"):
            if not isinstance(kwargs[k], bool):
                raise ValueError(f"{source}: field {k!r} must be true or false, got {kwargs[k]!r}")
        dtype = d.get("dtype") or d.get("torch_dtype") or "float32"
        kwargs["torch_dtype"] = str(dtype).replace("torch.", "")
        try:
            return cls(**kwargs)
        except ValueError as e:
            raise ValueError(f"{source}: {e}") from None

    @classmethod
    def from_json(cls, path: str | os.PathLike) -> "Qwen3Config":
        """Read a config.json (or a directory holding one); errors name the file."""
        path = _config_path(path)
        return cls.from_hf_dict(read_config_json(path), source=path)

    def to_hf_dict(self) -> dict[str, Any]:
        """The config.json that ``transformers`` (4.51+ and 5.x) loads as a Qwen3ForCausalLM."""
        d = dataclasses.asdict(self)
        d.update({
            "architectures": ["Qwen3ForCausalLM"],
            "model_type": "qwen3",
            "dtype": self.torch_dtype,
            "rope_scaling": None,
            "rope_parameters": {"rope_type": "default", "rope_theta": self.rope_theta},
            "sliding_window": None,
            "layer_types": ["full_attention"] * self.num_hidden_layers,
            "use_cache": True,
        })
        return dict(sorted(d.items()))


def read_json_object(fn: str | os.PathLike) -> dict:
    """The JSON object in the file ``fn``; ValueError naming the file when it is not valid JSON
    (or not text) or holds something other than an object."""
    try:
        with open(fn) as f:
            d = json.load(f)
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise ValueError(f"{fn} is not valid JSON: {e}") from None
    if not isinstance(d, dict):
        raise ValueError(f"{fn} must hold a JSON object, got {type(d).__name__}")
    return d


def _config_path(path: str | os.PathLike) -> str:
    path = os.fspath(path)
    return os.path.join(path, "config.json") if os.path.isdir(path) else path


def _check_model_type(d: dict[str, Any], source: str) -> None:
    model_type = d.get("model_type")
    if model_type not in MODEL_TYPES:
        raise ValueError(f"{source}: model_type must be 'qwen3', got {model_type!r} (only Qwen3 checkpoints "
                         "are supported)")


def refuse_auto_map(d: dict[str, Any], source: str) -> None:
    """Raise ValueError when a config dict (config.json, tokenizer_config.json) carries an ``auto_map``:
    it names Python code in the model folder that transformers would import (after asking on a
    terminal). The project runs no code from a model folder, and ignoring the entry would load our
    class where the folder's author declared another, so the folder is refused; delete the entry to
    load it with the project's Qwen3 classes."""
    if d.get("auto_map") is not None:
        raise ValueError(f"{source}: auto_map={d['auto_map']!r} asks to run code shipped with the model; "
                         "this project never runs it (trust_remote_code=False) and refuses the folder. Remove "
                         "'auto_map' to load it as a plain Qwen3 checkpoint")


def read_config_json(path: str | os.PathLike) -> dict[str, Any]:
    """The dict of a config.json (or a directory holding one) after the checks to make before
    transformers opens its folder: valid JSON, model_type qwen3, no ``auto_map``. Raises
    FileNotFoundError / ValueError naming the file and the field."""
    path = _config_path(path)
    if not os.path.isfile(path):
        raise FileNotFoundError(f"config file not found: {path}")
    d = read_json_object(path)
    _check_model_type(d, path)
    refuse_auto_map(d, path)
    return d


def _rope_theta(d: dict[str, Any], source: str) -> float:
    """The RoPE base transformers 5's Qwen3Config reads from ``d``: ``rope_scaling``, when set,
    replaces ``rope_parameters``; that dict (or its ``full_attention`` entry when it is given per
    layer type) gives ``rope_type`` (else its legacy ``type``, else ``default``) and ``rope_theta``,
    else the top-level ``rope_theta``, else 10,000. Only the ``default`` RoPE is implemented: any
    other type is refused by name, as is a base that is not a positive number."""
    field = "rope_scaling" if d.get("rope_scaling") else "rope_parameters"
    rope = d.get(field) or {}
    if not isinstance(rope, dict):
        raise ValueError(f"{source}: {field} must be an object or null, got {rope!r}")
    if isinstance(rope.get("full_attention"), dict):
        others = sorted(k for k, v in rope.items() if k != "full_attention" and isinstance(v, dict))
        if others:
            raise ValueError(f"{source}: {field} has RoPE parameters for layer types {others}; only "
                             "'full_attention' layers are supported")
        field, rope = f"{field}.full_attention", rope["full_attention"]
    rope_type = rope.get("rope_type", rope.get("type", "default"))
    if rope_type != "default":
        raise ValueError(f"{source}: {field} rope_type={rope_type!r} is not supported (only 'default' RoPE is "
                         f"implemented; {field}={rope!r})")
    if "rope_theta" in rope:
        theta, where = rope["rope_theta"], f"{field}.rope_theta"
    else:
        theta, where = d.get("rope_theta", HF_DEFAULTS["rope_theta"]), "rope_theta"
    if isinstance(theta, bool) or not isinstance(theta, (int, float)) or not theta > 0:
        raise ValueError(f"{source}: {where} must be a positive number, got {theta!r}")
    return float(theta)
