"""distill.training.data: rendering by the chat template, answer-only labels, limits, collation."""
import copy
import json

import pytest
import torch

from distill.qwen3.tokenizer import train_tokenizer
from distill.training.data import collate, load_examples, read_messages
from distill_helpers import HAND_WRITTEN, write_jsonl


@pytest.fixture(scope="module")
def tok():
    return train_tokenizer([m["content"] for r in HAND_WRITTEN for m in r["messages"]] * 5, 400)


@pytest.mark.parametrize("template,generation_prompt", [("qwen3_nothink", "<|im_start|>assistant\n"),
                                                        ("qwen3", "<|im_start|>assistant\n<think>\n\n</think>\n\n")])
def test_labels_cover_the_assistant_turn(tmp_path, tok, template, generation_prompt):
    from distill.qwen3.chat import set_chat_template

    tok = set_chat_template(copy.deepcopy(tok), template)
    path = write_jsonl(str(tmp_path / "train.json"), HAND_WRITTEN)
    exs = load_examples(path, tok, max_prompt_tokens=1000, max_answer_tokens=1000)
    assert [e.token for e in exs] == ["a" * 32, "b" * 32] and [e.index for e in exs] == [0, 1]
    im_end, newline = tok.convert_tokens_to_ids("<|im_end|>"), tok("\n", add_special_tokens=False)["input_ids"]
    for e, rec in zip(exs, HAND_WRITTEN):
        sys_, user, ans = (m["content"] for m in rec["messages"])
        assert tok.decode(e.prompt_ids) == (f"<|im_start|>system\n{sys_}<|im_end|>\n<|im_start|>user\n{user}"
                                            "<|im_end|>\n" + generation_prompt)
        # the whole assistant turn is supervised: the answer, the stop token and the newline after it
        assert tok.decode(e.answer_ids) == ans + "<|im_end|>\n"
        assert list(e.answer_ids[-2:]) == [im_end] + newline


def test_synthetic_files_load(tok, synthetic_data_dir):
    exs = load_examples(f"{synthetic_data_dir}/train.json", tok, max_prompt_tokens=4096, max_answer_tokens=512)
    assert len(exs) == 16 and all(tok.decode(e.answer_ids).startswith("Thoughts:") for e in exs)
    assert all("Trajectory:\n[(" in tok.decode(e.answer_ids) for e in exs)


def test_limits_are_errors_naming_the_example(tmp_path, tok):
    path = write_jsonl(str(tmp_path / "train.json"), HAND_WRITTEN)
    with pytest.raises(ValueError, match=r"example 0 \(token a{32}\): prompt has \d+ tokens"):
        load_examples(path, tok, max_prompt_tokens=10, max_answer_tokens=1000)
    with pytest.raises(ValueError, match="answer has"):
        load_examples(path, tok, max_prompt_tokens=1000, max_answer_tokens=5)


def test_malformed_files(tmp_path):
    p = tmp_path / "bad.json"
    p.write_text('{"messages": [{"role": "user", "content": "x"}, {"role": "assistant", "content": "y"}]}\n{oops\n')
    with pytest.raises(ValueError, match="bad.json: line 2"):
        read_messages(str(p))
    p.write_text(json.dumps({"messages": [{"role": "user", "content": "x"}]}) + "\n")
    with pytest.raises(ValueError, match="record 0: field 'messages' must hold"):
        read_messages(str(p))
    p.write_text("\n")
    with pytest.raises(ValueError, match="no examples"):
        read_messages(str(p))
    p.write_text(json.dumps({"messages": [{"role": "user", "content": "x"}, {"role": "assistant", "content": "y"}]})
                 + "\n\n" + json.dumps({"token": "t1", "messages": [{"role": "user", "content": "x"},
                                                                     {"role": "assistant", "content": "y"}]}) + "\n")
    assert [r["token"] for r in read_messages(str(p))] == ["0", "t1"]  # a missing token: the record's index
    with pytest.raises(FileNotFoundError):
        read_messages(str(tmp_path / "none.json"))


def test_collate_packs_rows_from_column_zero_right_padded():
    tokens, attn, comp = collate([[5, 6, 7], [8]], [[1, 2], [3, 4, 9]], pad_id=0, multiple=1)
    assert tokens.tolist() == [[5, 6, 7, 1, 2], [8, 3, 4, 9, 0]]
    assert attn.tolist() == [[1, 1, 1, 1, 1], [1, 1, 1, 1, 0]]
    assert comp.tolist() == [[0, 0, 0, 1, 1], [0, 1, 1, 1, 0]]
    assert tokens.dtype == torch.long and attn.dtype == torch.bool
    tokens, attn, comp = collate([[5, 6, 7], [8]], [[1, 2], [3, 4, 9]], pad_id=0)  # length rounded up to 64
    assert tokens.shape == (2, 64) and not attn[:, 5:].any() and tokens[0, :5].tolist() == [5, 6, 7, 1, 2]
    with pytest.raises(ValueError, match="as many"):
        collate([[1]], [], 0)
