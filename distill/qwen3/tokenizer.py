"""A small Qwen-style byte-level BPE for models built from a preset, and tokenizer loading.

``train_tokenizer(texts, vocab_size)`` trains, with the ``tokenizers`` library:
  1. NFC normalisation and Qwen2/3's pre-tokenizer regex (letters, single digits ``\\p{N}``, punctuation runs,
     newlines), so every digit is its own token (``numbers="digits"``), or the same regex with a number cut into its
     integer digits and its point with two decimals (``numbers="decimal"``: ``12`` ``.48``, each of which BPE
     can merge into one token; the miniature's choice, see distill/experiment/pipeline.py), then byte-level mapping (no
     unknown characters);
  2. BPE merges on the training texts up to ``vocab_size`` (the 256 bytes always included);
  3. the special tokens ``<|endoftext|>`` (pad), ``<|im_start|>``, ``<|im_end|>`` (EOS), ``<think>``,
     ``</think>``, and a chat template of ``distill.qwen3.chat`` (``qwen3_nothink``, the paper's plain ChatML,
     by default; or ``qwen3``, Qwen3's stock form with an empty think block).
``save_tokenizer`` writes it so ``transformers.AutoTokenizer.from_pretrained(dir)`` loads it
(tokenizer.json; the chat template both in tokenizer_config.json, where real Qwen3 checkpoints keep
it, and in chat_template.jinja, which transformers 5 writes and reads first); a checkpoint
directory carries it.
Real checkpoints bring their own tokenizer and template; ``load_tokenizer`` reads either.
"""
from __future__ import annotations

import json
import os
import shutil
import tempfile
from typing import Iterable

from tokenizers import Regex, Tokenizer, decoders, models, normalizers, pre_tokenizers, trainers

from distill.qwen3.chat import CHAT_TEMPLATES, ChatTemplateError, set_chat_template, template_kind
from distill.qwen3.config import read_config_json, read_json_object, refuse_auto_map

__all__ = ["SPECIAL_TOKENS", "train_tokenizer", "save_tokenizer", "load_tokenizer",
           "model_vocab_size",
           "eos_token_ids", "pad_token_id", "check_same_tokenizer"]

SPECIAL_TOKENS = ("<|endoftext|>", "<|im_start|>", "<|im_end|>", "<think>", "</think>")

# Qwen2/Qwen3 pre-tokenization (one digit per piece).
_QWEN_SPLIT = (r"(?i:'s|'t|'re|'ve|'m|'ll|'d)|[^\r\n\p{L}\p{N}]?\p{L}+|\p{N}| ?[^\s\p{L}\p{N}]+[\r\n]*"
               r"|\s*[\r\n]+|\s+(?!\S)|\s+")
# The same with numbers in two pieces: the integer digits, and the decimal point with up to two digits.
_DECIMAL_SPLIT = (r"(?i:'s|'t|'re|'ve|'m|'ll|'d)|[^\r\n\p{L}\p{N}]?\p{L}+|\.\p{N}{1,2}|\p{N}+"
                  r"| ?[^\s\p{L}\p{N}]+[\r\n]*|\s*[\r\n]+|\s+(?!\S)|\s+")
NUMBER_SPLITS = {"digits": _QWEN_SPLIT, "decimal": _DECIMAL_SPLIT}

def train_tokenizer(texts: Iterable[str], vocab_size: int = 1024, numbers: str = "digits",
                    chat_template: str = "qwen3_nothink"):
    """Train the BPE on ``texts``; returns a ``transformers.PreTrainedTokenizerFast`` with the chat
    template ``chat_template`` (``distill.qwen3.chat.CHAT_TEMPLATES``), EOS ``<|im_end|>`` and pad ``<|endoftext|>``.

    ``numbers``: ``"digits"`` (Qwen's rule, every digit its own piece) or ``"decimal"`` (a number's
    integer digits are one piece and its decimal point with the next two digits another, so BPE can give
    ``.07`` a token of its own)."""
    from transformers import PreTrainedTokenizerFast  # optional heavy import, only when a BPE is trained

    if chat_template not in CHAT_TEMPLATES:
        raise ValueError(f"chat_template must be one of {sorted(CHAT_TEMPLATES)}, got {chat_template!r}")
    if numbers not in NUMBER_SPLITS:
        raise ValueError(f"numbers must be one of {sorted(NUMBER_SPLITS)}, got {numbers!r}")
    min_size = 256 + len(SPECIAL_TOKENS)
    if vocab_size < min_size:
        raise ValueError(f"vocab_size must be >= {min_size} (bytes + special tokens), got {vocab_size}")
    tok = Tokenizer(models.BPE())
    tok.normalizer = normalizers.NFC()  # as Qwen's tokenizer.json
    tok.pre_tokenizer = pre_tokenizers.Sequence([
        pre_tokenizers.Split(Regex(NUMBER_SPLITS[numbers]), behavior="isolated"),
        pre_tokenizers.ByteLevel(add_prefix_space=False, use_regex=False),
    ])
    tok.decoder = decoders.ByteLevel()
    trainer = trainers.BpeTrainer(vocab_size=vocab_size, special_tokens=list(SPECIAL_TOKENS),
                                  initial_alphabet=pre_tokenizers.ByteLevel.alphabet(), show_progress=False)
    tok.train_from_iterator(texts, trainer=trainer)
    fast = PreTrainedTokenizerFast(tokenizer_object=tok, eos_token="<|im_end|>", pad_token="<|endoftext|>",
                                   clean_up_tokenization_spaces=False)
    return set_chat_template(fast, chat_template)


def model_vocab_size(tokenizer, multiple: int = 64) -> int:
    """Embedding rows of a model built for ``tokenizer``: its size rounded up to ``multiple``."""
    return -(-len(tokenizer) // multiple) * multiple


def save_tokenizer(tokenizer, path: str | os.PathLike) -> None:
    """Write the tokenizer files into directory ``path`` (created); each file moved into place
    atomically, so a reader never sees a half-written tokenizer.json."""
    path = os.fspath(path)
    os.makedirs(path, exist_ok=True)
    tmp = tempfile.mkdtemp(dir=path, prefix=".tokenizer.")
    try:
        tokenizer.save_pretrained(tmp)
        _template_into_config(tokenizer, tmp)
        for name in sorted(os.listdir(tmp)):
            os.replace(os.path.join(tmp, name), os.path.join(path, name))
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def _template_into_config(tokenizer, path: str) -> None:
    """Also write the chat template into tokenizer_config.json, where real Qwen3 checkpoints keep it
    (transformers 5 writes it to chat_template.jinja only)."""
    template = getattr(tokenizer, "chat_template", None)
    config = os.path.join(path, "tokenizer_config.json")
    if not isinstance(template, str) or not os.path.isfile(config):
        return
    with open(config) as f:
        d = json.load(f)
    d["chat_template"] = template
    with open(config, "w") as f:
        json.dump(d, f, indent=2, ensure_ascii=False)
        f.write("\n")


def load_tokenizer(path: str | os.PathLike):
    """``AutoTokenizer`` from a model directory; raises ValueError when it has no chat template.

    Before transformers opens the folder, its config.json (when there is one) must be a Qwen3 one
    and neither it nor tokenizer_config.json may carry an ``auto_map`` (``distill.qwen3.config.
    refuse_auto_map``), and transformers is told ``trust_remote_code=False``, so no code shipped in
    the folder runs and no prompt asks whether to run it. The chat template must finish rendering
    the probe chats (``distill.qwen3.chat.template_kind``; a ValueError naming the folder otherwise)."""
    from transformers import AutoTokenizer  # optional heavy import, only when a tokenizer loads

    path = os.fspath(path)
    if not os.path.isdir(path):
        raise FileNotFoundError(f"tokenizer directory not found: {path}")
    _check_tokenizer_dir(path)
    try:
        tok = AutoTokenizer.from_pretrained(path, trust_remote_code=False)
    except Exception as e:  # transformers raises many types for a dir without tokenizer files
        raise ValueError(f"{path} holds no loadable tokenizer: {e}") from None
    if not getattr(tok, "chat_template", None):
        raise ValueError(f"tokenizer in {path} has no chat template")
    try:
        template_kind(tok)
    except ChatTemplateError as e:
        raise ValueError(f"tokenizer in {path}: {e}") from None
    return tok


def _check_tokenizer_dir(path: str) -> None:
    """The checks on a folder's JSON files that come before transformers reads any of them."""
    if os.path.isfile(os.path.join(path, "config.json")):
        read_config_json(path)  # model_type qwen3, no auto_map
    config = os.path.join(path, "tokenizer_config.json")
    if os.path.isfile(config):
        refuse_auto_map(read_json_object(config), config)


def _token_id(tokenizer, token: str) -> int | None:
    tid = tokenizer.convert_tokens_to_ids(token)
    return None if tid is None or tid == tokenizer.unk_token_id else int(tid)


def eos_token_ids(tokenizer) -> tuple[int, ...]:
    """The EOS set the sampler stops on: ``<|im_end|>`` and ``<|endoftext|>`` (Qwen3: 151645, 151643)."""
    ids = [_token_id(tokenizer, t) for t in ("<|im_end|>", "<|endoftext|>")]
    if ids[0] is None:
        raise ValueError("tokenizer has no <|im_end|> token (not a Qwen-style chat tokenizer)")
    return tuple(i for i in ids if i is not None)


def pad_token_id(tokenizer) -> int:
    """``<|endoftext|>`` (Qwen3: 151643), else the tokenizer's own pad token."""
    tid = _token_id(tokenizer, "<|endoftext|>")
    if tid is None:
        tid = tokenizer.pad_token_id
    if tid is None:
        raise ValueError("tokenizer has neither <|endoftext|> nor a pad token")
    return int(tid)


def check_same_tokenizer(a, b, names=("teacher", "student")) -> None:
    """Raise ValueError when two tokenizers map text to different ids (vocab or special tokens)."""
    va, vb = a.get_vocab(), b.get_vocab()
    if va != vb:
        only_a = len(set(va.items()) - set(vb.items()))
        raise ValueError(f"{names[0]} and {names[1]} tokenizers differ ({len(va)} vs {len(vb)} tokens, "
                         f"{only_a} entries of the {names[0]}'s vocabulary differ)")
    if eos_token_ids(a) != eos_token_ids(b):
        raise ValueError(f"{names[0]} and {names[1]} tokenizers have different EOS ids")
