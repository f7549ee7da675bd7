"""GPT-Driver-style chat examples -> token ids with answer-only labels, and micro-batch collation.

Contract:
  * ``load_examples(path, tokenizer, max_prompt_tokens, max_answer_tokens)`` reads JSONL lines
    ``{"token": ..., "messages": [system, user, assistant]}`` (``token`` optional in real files),
    renders each with the tokenizer's chat template (``distill.qwen3.chat``; thinking disabled) and
    returns ``Example``s: ``prompt_ids`` = the tokens of the prompt with the generation prompt,
    ``apply_chat_template(messages[:-1], add_generation_prompt=True, enable_thinking=False)``; under
    ``qwen3_nothink`` that is
    ``<|im_start|>system\\n{S}<|im_end|>\\n<|im_start|>user\\n{U}<|im_end|>\\n<|im_start|>assistant\\n``
    (``qwen3`` adds ``<think>\\n\\n</think>\\n\\n``). ``answer_ids`` = every token the template writes
    after it for the assistant turn, ``{A}<|im_end|>\\n``: all of it supervised, the ``\\n`` after the
    stop token included, as LLaMA-Factory and TRL label it (``distill.qwen3.chat`` says why a sampled row,
    which stops at ``<|im_end|>``, has no such ``\\n``).
  * A prompt or answer over its limit raises ValueError naming the example; nothing is truncated.
  * ``collate(prompts, completions, pad_id)`` builds the training layout: each row is its prompt
    followed by its completion from column 0, right-padded, with attention and completion masks.
    (Right padding makes every row a valid prefix, so the model runs the fast causal attention
    kernel with positions 0..L-1, exactly the positions the rollout used; an explicit
    left-padding mask is several times slower on CPU.)

Deliberate deviation: the prompt's tokens must be a prefix of the full conversation's tokens; a
template or BPE merge that breaks this is an error rather than a silently shifted label span.
"""
from __future__ import annotations

import os
from dataclasses import dataclass

import torch

from planning_eval import DataFormatError, load_messages

__all__ = ["Example", "read_messages", "render", "load_examples", "collate", "ROLES", "CONTROL_TOKENS"]

ROLES = ("system", "user", "assistant")
# written by the chat template; inside a message's text they would forge turn boundaries
CONTROL_TOKENS = ("<|im_start|>", "<|im_end|>", "<|endoftext|>")


@dataclass(frozen=True)
class Example:
    index: int  # position in the file: the example's identity for seeding and sharding
    token: str
    prompt_ids: tuple[int, ...]
    answer_ids: tuple[int, ...]  # the template's assistant turn: answer + <|im_end|> + "\n"; all supervised
    messages: tuple[dict, ...] = ()


def read_messages(path: str | os.PathLike) -> list[dict]:
    """``planning_eval.load_messages`` plus the training checks: at least two messages with the
    assistant's answer last, roles among ``ROLES``, a non-empty answer, no chat control token in any
    text; a missing "token" becomes the record's index in the file. Raises ValueError
    (``DataFormatError``) naming the file and line or record."""
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise FileNotFoundError(f"data file not found: {path}")
    records = load_messages(path)
    if not records:
        raise DataFormatError(f"{path}: no examples")
    for i, rec in enumerate(records):
        msgs = rec["messages"]
        named = f"{path}: record {i}" + (f" (token {rec['token']})" if rec["token"] is not None else "")
        if len(msgs) < 2 or msgs[-1]["role"] != "assistant":
            raise DataFormatError(f"{named}: field 'messages' must hold the prompt messages followed by the "
                                  "assistant answer")
        for j, m in enumerate(msgs):
            if m["role"] not in ROLES:
                raise DataFormatError(f"{named}: message {j} has role {m['role']!r}; expected one of {list(ROLES)}")
            found = [t for t in CONTROL_TOKENS if t in m["content"]]
            if found:
                raise DataFormatError(f"{named}: message {j} ({m['role']}) contains the chat control token "
                                      f"{found[0]} in its text; the template writes those, a message may not")
        if not msgs[-1]["content"].strip():
            raise DataFormatError(f"{named}: the assistant answer is empty")
        if rec["token"] is None:
            rec["token"] = str(i)
    return records


def render(tokenizer, messages: list[dict]) -> tuple[str, str]:
    """(prompt text with the generation prompt, full text) by the tokenizer's chat template,
    thinking disabled (``distill.qwen3.chat``)."""
    prompt = tokenizer.apply_chat_template(messages[:-1], tokenize=False, add_generation_prompt=True,
                                           enable_thinking=False)
    full = tokenizer.apply_chat_template(messages, tokenize=False, enable_thinking=False)
    return prompt, full


def load_examples(path: str | os.PathLike, tokenizer, *, max_prompt_tokens: int, max_answer_tokens: int,
                  max_examples: int | None = None) -> list[Example]:
    """Tokenised examples of a JSONL file (see the module docstring)."""
    path = os.fspath(path)
    records = read_messages(path)
    if max_examples is not None:
        records = records[:max_examples]
    im_end = tokenizer.convert_tokens_to_ids("<|im_end|>")
    if im_end is None or im_end == tokenizer.unk_token_id:
        raise ValueError("tokenizer has no <|im_end|> token (not a Qwen-style chat tokenizer)")
    texts = [render(tokenizer, r["messages"]) for r in records]
    prompt_ids = tokenizer([p for p, _ in texts], add_special_tokens=False)["input_ids"]
    full_ids = tokenizer([f for _, f in texts], add_special_tokens=False)["input_ids"]
    out = []
    for i, (rec, p, f) in enumerate(zip(records, prompt_ids, full_ids)):
        where = f"{path}: example {i} (token {rec['token']})"
        if list(f[:len(p)]) != list(p):
            raise ValueError(f"{where}: the prompt's tokens are not a prefix of the full conversation's "
                             "tokens (chat template or tokenizer merges across the answer boundary)")
        answer = list(f[len(p):])  # the assistant turn as the template writes it
        if im_end not in answer:
            raise ValueError(f"{where}: the rendered answer has no closing <|im_end|>")
        if len(p) > max_prompt_tokens:
            raise ValueError(f"{where}: prompt has {len(p)} tokens, over data.max_prompt_tokens="
                             f"{max_prompt_tokens} (answers are never truncated; raise the limit)")
        if len(answer) > max_answer_tokens:
            raise ValueError(f"{where}: answer has {len(answer)} tokens, over data.max_answer_tokens="
                             f"{max_answer_tokens}")
        out.append(Example(i, rec["token"], tuple(p), tuple(answer), tuple(rec["messages"])))
    return out


def collate(prompts: list[list[int]], completions: list[list[int]], pad_id: int, *, multiple: int = 64):
    """Prompt + completion per row from column 0, right-padded (see the module docstring).

    Returns tokens (B, L) long, attention_mask (B, L) bool, completion_mask (B, L) bool, where L is
    the longest prompt + completion (at least one completion column) rounded up to ``multiple``.
    The rounding is for reproducibility: the CPU attention kernel's block sizes follow the
    sequence length, so a row's values change in the last bits with the padded length unless it
    is a multiple of 64; with it, a row computes the same bits in any micro-batch, which is what
    makes a run independent of how its batch is split (D1).
    """
    if multiple < 1:
        raise ValueError(f"collate: multiple must be >= 1, got {multiple}")
    if len(prompts) != len(completions) or not prompts:
        raise ValueError(f"collate: need as many prompts as completions (> 0), got {len(prompts)} and "
                         f"{len(completions)}")
    L = max(len(p) + max(len(c), 1) for p, c in zip(prompts, completions))
    L = -(-L // multiple) * multiple
    B = len(prompts)
    tokens = torch.full((B, L), pad_id, dtype=torch.long)
    attn = torch.zeros((B, L), dtype=torch.bool)
    comp = torch.zeros((B, L), dtype=torch.bool)
    for b, (p, c) in enumerate(zip(prompts, completions)):
        if not p:
            raise ValueError(f"collate: prompt {b} is empty")
        n = len(p) + len(c)
        tokens[b, :n] = torch.tensor(list(p) + list(c), dtype=torch.long)
        attn[b, :n] = True
        comp[b, len(p):n] = True
    return tokens, attn, comp  # (B, L) each
