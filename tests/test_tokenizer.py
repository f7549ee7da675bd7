"""distill.qwen3.tokenizer: a Qwen-style byte-level BPE that transformers.AutoTokenizer loads."""
import os

import pytest

from distill.qwen3.tokenizer import (
    check_same_tokenizer,
    eos_token_ids,
    load_tokenizer,
    pad_token_id,
    save_tokenizer,
    train_tokenizer,
)
from distill_helpers import HAND_WRITTEN

TEXTS = [m["content"] for r in HAND_WRITTEN for m in r["messages"]] * 5


@pytest.fixture(scope="module")
def saved(tmp_path_factory):
    path = str(tmp_path_factory.mktemp("tok"))
    save_tokenizer(train_tokenizer(TEXTS, 400), path)
    return path


def test_autotokenizer_loads_it(saved):
    from transformers import AutoTokenizer

    tok = AutoTokenizer.from_pretrained(saved)
    assert len(tok) <= 400
    text = "Trajectory:\n[(0.01,-12.74), (3.58,1.58)] café 🚗"
    ids = tok(text, add_special_tokens=False)["input_ids"]
    assert tok.decode(ids) == text  # byte-level: lossless on any text
    pieces = tok.convert_ids_to_tokens(tok("12.74", add_special_tokens=False)["input_ids"])
    assert pieces == ["1", "2", ".", "7", "4"]  # one token per digit


def test_decimal_numbers_give_a_fraction_its_own_token():
    tok = train_tokenizer(TEXTS + ["[(0.74,-12.58), (3.01,21.74)]"] * 20, 400, numbers="decimal")
    text = "Trajectory:\n[(0.01,-12.74), (3.58,1.58)] at 5 m"
    ids = tok(text, add_special_tokens=False)["input_ids"]
    assert tok.decode(ids) == text
    pieces = [tok.decode([i]) for i in ids]
    assert ".74" in pieces and ".58" in pieces  # frequent fractions are merged into one token
    assert all(not (p[0].isdigit() and "." in p) for p in pieces)  # never across the decimal point
    assert all(not any(c.isdigit() for c in p) or p.lstrip(".").isdigit() for p in pieces)  # digits stay apart
    assert tok.decode(tok("12.74", add_special_tokens=False)["input_ids"][-1:]) == ".74"
    with pytest.raises(ValueError, match="numbers must be one of"):
        train_tokenizer(TEXTS, 400, numbers="words")


def test_special_tokens_and_ids(saved):
    tok = load_tokenizer(saved)
    for t in ("<|im_start|>", "<|im_end|>", "<|endoftext|>", "<think>", "</think>"):
        assert tok(t, add_special_tokens=False)["input_ids"] == [tok.convert_tokens_to_ids(t)]
    assert eos_token_ids(tok) == (tok.convert_tokens_to_ids("<|im_end|>"), tok.convert_tokens_to_ids("<|endoftext|>"))
    assert pad_token_id(tok) == tok.convert_tokens_to_ids("<|endoftext|>")
    assert tok.eos_token == "<|im_end|>" and tok.pad_token == "<|endoftext|>"


def test_chat_templates(saved):
    msgs = [{"role": "system", "content": "S"}, {"role": "user", "content": "U"}, {"role": "assistant", "content": "A"}]
    head = "<|im_start|>system\nS<|im_end|>\n<|im_start|>user\nU<|im_end|>\n<|im_start|>assistant\n"
    # the default, the paper's qwen3_nothink: plain ChatML, no think block anywhere
    tok = load_tokenizer(saved)
    full = tok.apply_chat_template(msgs, tokenize=False, enable_thinking=False)
    prompt = tok.apply_chat_template(msgs[:2], tokenize=False, add_generation_prompt=True, enable_thinking=False)
    assert prompt == head and full == head + "A<|im_end|>\n"
    # qwen3: the stock template with thinking disabled
    tok = train_tokenizer(TEXTS, 400, chat_template="qwen3")
    full = tok.apply_chat_template(msgs, tokenize=False, enable_thinking=False)
    prompt = tok.apply_chat_template(msgs[:2], tokenize=False, add_generation_prompt=True, enable_thinking=False)
    assert prompt == head + "<think>\n\n</think>\n\n"
    assert full == prompt + "A<|im_end|>\n"
    # a multi-turn chat renders the think block only on the final answer (as Qwen3 does)
    two = msgs + [{"role": "user", "content": "V"}, {"role": "assistant", "content": "B"}]
    text = tok.apply_chat_template(two, tokenize=False, enable_thinking=False)
    assert text.count("<think>") == 1 and "<|im_start|>assistant\nA<|im_end|>" in text
    with pytest.raises(ValueError, match="chat_template must be one of"):
        train_tokenizer(TEXTS, 400, chat_template="chatml")


def test_errors(tmp_path, saved):
    with pytest.raises(ValueError, match="vocab_size"):
        train_tokenizer(TEXTS, 100)
    with pytest.raises(FileNotFoundError):
        load_tokenizer(str(tmp_path / "missing"))
    os.makedirs(tmp_path / "empty")
    with pytest.raises(ValueError, match="no loadable tokenizer"):
        load_tokenizer(str(tmp_path / "empty"))
    other = train_tokenizer(TEXTS[:3], 300)
    with pytest.raises(ValueError, match="tokenizers differ"):
        check_same_tokenizer(load_tokenizer(saved), other)
    check_same_tokenizer(load_tokenizer(saved), load_tokenizer(saved))


def test_a_preset_run_trains_the_configured_number_split(fixture_data_dir):
    import dataclasses

    from distill.training.presets import tiny
    from distill.training.run_setup import resolve_tokenizer

    cfg = tiny("sft")
    for numbers, piece in (("digits", "7"), ("decimal", ".74")):
        data = dataclasses.replace(cfg.data, path=fixture_data_dir, tokenizer_numbers=numbers, tokenizer_vocab_size=700)
        run = dataclasses.replace(cfg, data=data)
        tok = resolve_tokenizer(run, "tiny-teacher")
        pieces = [tok.decode([i]) for i in tok("(0.74,1.74) (2.74,3.74)", add_special_tokens=False)["input_ids"]]
        assert piece in pieces and (numbers == "decimal") == (".74" in pieces), (numbers, pieces)
