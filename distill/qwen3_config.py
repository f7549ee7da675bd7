"""The Qwen3 model configuration: ``Qwen3Config``, HF ``config.json`` in and out.

One place for the config type, so the model (``distill.model``) and its checkpoint I/O
(``distill.checkpoint_io``) both depend on it and not on each other:
``distill.model`` -> ``distill.checkpoint_io`` -> ``distill.qwen3_config``. ``distill.model``
re-exports ``Qwen3Config`` (``from distill.model import Qwen3Config`` is the usual spelling).

Contract:
  * Fields carry their HF names; ``__post_init__`` refuses a shape or an option whose math the
    model does not implement (sliding window, non-SiLU activations, attention dropout) with a
    ``ValueError`` naming the field, instead of approximating it.
  * ``Qwen3Config.from_hf_dict(d)`` reads transformers 4.5x (``rope_theta`` / ``rope_scaling``)
    and 5.x (``rope_parameters``) config dicts; other architectures, quantized checkpoints and
    rope scaling are ``ValueError``s. ``Qwen3Config.from_json(path)`` reads a ``config.json`` or a
    directory holding one (``FileNotFoundError`` / ``ValueError`` naming the file).
  * ``config.to_hf_dict()`` is a ``config.json`` that ``transformers`` (4.51+ and 5.x) loads as a
    ``Qwen3ForCausalLM``.
Imports the standard library only.
"""
from __future__ import annotations

import dataclasses
import json
import os
from typing import Any

__all__ = ["Qwen3Config"]

# Fields that are informational in an HF config.json and carry no math we must honour.
_IGNORED_HF_KEYS = {
    "architectures", "model_type", "transformers_version", "use_cache", "torch_dtype", "dtype",
    "layer_types", "rope_scaling", "rope_parameters", "sliding_window", "auto_map",
    "output_attentions", "output_hidden_states", "return_dict", "tokenizer_class", "_name_or_path",
    "id2label", "label2id", "problem_type", "chunk_size_feed_forward", "is_encoder_decoder",
}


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
    def from_hf_dict(cls, d: dict[str, Any]) -> "Qwen3Config":
        """Build from an HF Qwen3 config dict (transformers 4.5x ``rope_theta``/``rope_scaling`` or
        5.x ``rope_parameters`` style). Raises ValueError for other architectures or options whose
        math this implementation does not have."""
        if not isinstance(d, dict):
            raise ValueError(f"config must be a dict, got {type(d).__name__}")
        model_type = d.get("model_type")
        if model_type != "qwen3":
            raise ValueError(f"config model_type must be 'qwen3', got {model_type!r}")
        archs = d.get("architectures")
        if archs is not None and "Qwen3ForCausalLM" not in archs:
            raise ValueError(f"config architectures must include 'Qwen3ForCausalLM', got {archs!r}")
        if d.get("quantization_config") is not None:
            raise ValueError("config quantization_config is set: quantized checkpoints are not supported")
        rope_theta = d.get("rope_theta")
        rope_params = d.get("rope_parameters")
        if rope_params is not None:
            rope_type = rope_params.get("rope_type", rope_params.get("type", "default"))
            if rope_type != "default":
                raise ValueError(f"config rope_parameters.rope_type={rope_type!r} is not supported (only 'default')")
            rope_theta = rope_params.get("rope_theta", rope_theta)
        if d.get("rope_scaling") is not None:
            raise ValueError(f"config rope_scaling={d['rope_scaling']!r} is not supported (must be null)")
        layer_types = d.get("layer_types")
        if layer_types is not None and any(t != "full_attention" for t in layer_types):
            raise ValueError(f"config layer_types must all be 'full_attention', got {sorted(set(layer_types))}")
        fields = {f.name for f in dataclasses.fields(cls)}
        kwargs = {k: v for k, v in d.items() if k in fields}
        if rope_theta is not None:
            kwargs["rope_theta"] = float(rope_theta)
        if kwargs.get("head_dim") is None:
            kwargs["head_dim"] = d["hidden_size"] // d["num_attention_heads"]
        if kwargs.get("num_key_value_heads") is None:
            kwargs["num_key_value_heads"] = d["num_attention_heads"]
        dtype = d.get("dtype") or d.get("torch_dtype") or "float32"
        kwargs["torch_dtype"] = str(dtype).replace("torch.", "")
        if kwargs.get("max_window_layers") is None:
            kwargs.pop("max_window_layers", None)
        return cls(**kwargs)

    @classmethod
    def from_json(cls, path: str | os.PathLike) -> "Qwen3Config":
        """Read a config.json (or a directory holding one)."""
        path = os.fspath(path)
        if os.path.isdir(path):
            path = os.path.join(path, "config.json")
        if not os.path.isfile(path):
            raise FileNotFoundError(f"config file not found: {path}")
        with open(path) as f:
            try:
                d = json.load(f)
            except json.JSONDecodeError as e:
                raise ValueError(f"{path} is not valid JSON: {e}") from None
        return cls.from_hf_dict(d)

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
