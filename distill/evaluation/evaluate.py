"""Greedy evaluation of a checkpoint on a data split: answers -> parsed plans -> metrics.

Contract (``python eval.py generate ...`` calls ``main`` with its options as keyword arguments; the
pipeline calls ``evaluate_checkpoint``):
  1. The prompts are the split's JSONL messages without the assistant answer, rendered with the
     checkpoint's own chat template in the Qwen3 no-think form (``distill.training.data.render``): exactly
     the prompts the models were trained on.
  2. Decoding is greedy (``rollout.generate``, temperature 0), ``max_new_tokens`` 512 by default,
     stopping at ``<|im_end|>`` / ``<|endoftext|>``. Prompts are sorted by length and batched so
     rows of a batch need little padding; the sampler is batch invariant, so the answers do not
     depend on the batch size. ``cuda_graph`` (None: on for a CUDA model) replays the decode step
     as CUDA graphs, kept across the batches in the model's ``rollout.GraphPool`` (one graph per
     batch size and cache bucket: sorted prompts visit each bucket once). With ``draft``, a model
     of the same tokenizer proposes tokens for the target to check (speculative decoding): the
     same answers, and the acceptance figures in ``metrics.json``.
  3. Each answer is parsed by the strict parser (``planning_eval.parse_trajectory``); a frame that
     fails is a format error (counted, never dropped). The lenient parse is recorded beside it and
     scored separately (``metrics_lenient.json``; docs/data_format.md).
  4. Outputs in ``out_dir`` (each written atomically): ``answers.jsonl`` (token, prompt, answer,
     parsed), ``pred.pkl`` (token -> (6, 2) float array, strict parses only: the GPT-Driver
     prediction format ``eval.py score`` reads), ``metrics.json`` and ``metrics_lenient.json``.

Data folder paths come from ``planning_eval.layout``: the prompts are ``DATA/<split>.json``, the
ground truth ``DATA/gt`` for the ``val`` split and ``DATA/gt_<split>`` for any other split
(``planning_eval.synthetic`` writes ``gt_test`` for ``test``).
"""
from __future__ import annotations

import json
import os
import time
from pathlib import Path

import torch

import planning_eval
import rollout
from distill.qwen3.config import Qwen3Config
from distill.qwen3.model import CausalLM
from distill.qwen3.tokenizer import eos_token_ids, load_tokenizer, pad_token_id
from distill.training.data import render
from planning_eval import layout
from planning_eval.files import writable_directory
from planning_eval.loaders import write_json, write_jsonl, write_pickle
from planning_eval.metrics import format_table, score

__all__ = ["generate_answers", "evaluate_checkpoint", "main", "check_context_length", "load_draft", "draft_summary"]


def check_context_length(prompt_lengths: list[int], max_new_tokens: int, max_positions: int, where: str,
                         names=None) -> None:
    """Refuse prompts that, with ``max_new_tokens`` new tokens, would run past ``max_positions``
    (the model's ``max_position_embeddings``, read from ``where``); the error names the longest
    prompt (``names[i]`` when given, else its index)."""
    if not prompt_lengths:
        return
    i = max(range(len(prompt_lengths)), key=prompt_lengths.__getitem__)
    if prompt_lengths[i] + max_new_tokens > max_positions:
        name = names[i] if names is not None else f"prompt {i}"
        raise ValueError(f"{name} has {prompt_lengths[i]} tokens: with max_new_tokens={max_new_tokens} (--max-new-"
                         f"tokens) it needs {prompt_lengths[i] + max_new_tokens} positions, more than the model's "
                         f"max_position_embeddings={max_positions} ({where}); lower --max-new-tokens")


def generate_answers(model, tokenizer, prompts: list[str], *, max_new_tokens: int = 512,
                     batch_size: int = 16, progress: bool = True, desc: str = "generate",
                     cuda_graph: bool | None = None, draft=None, draft_k: int = 4,
                     draft_stats: dict | None = None) -> list[str]:
    """Greedy answers (decoded, EOS stripped) for prompt texts, in the input order. ``cuda_graph``:
    ``rollout.generate``'s, None = on when the model is on a CUDA device. ``draft``: a model
    sharing the tokenizer that proposes ``draft_k`` tokens per forward of ``model``
    (``rollout.speculative_generate``: the same greedy answers); its counts (accepted, proposed,
    target_passes, tokens) are added into ``draft_stats`` when given."""
    from tqdm.auto import tqdm  # optional heavy import, only when answers are generated

    ids = tokenizer(prompts, add_special_tokens=False)["input_ids"]
    limit = getattr(getattr(model, "config", None), "max_position_embeddings", None)
    if limit is not None:
        check_context_length([len(x) for x in ids], max_new_tokens, limit, "its config")
    order = sorted(range(len(ids)), key=lambda i: len(ids[i]))
    eos, pad = eos_token_ids(tokenizer), pad_token_id(tokenizer)
    cuda_graph = rollout.resolve_cuda_graph(cuda_graph, next(model.parameters()).device)
    answers: list[str | None] = [None] * len(ids)
    bar = tqdm(total=len(ids), desc=desc, disable=not progress, leave=False)
    for start in range(0, len(order), batch_size):
        rows = order[start:start + batch_size]
        batch = [ids[i] for i in rows]
        if draft is None:
            out = rollout.generate(model, batch, max_new_tokens=max_new_tokens, temperature=0.0,
                                   eos_token_ids=eos, pad_token_id=pad, cuda_graph=cuda_graph)
        else:
            out = rollout.speculative_generate(model, draft, batch, k=draft_k, max_new_tokens=max_new_tokens,
                                               eos_token_ids=eos, pad_token_id=pad)
            if draft_stats is not None:
                for key, value in (("accepted", out.accepted), ("proposed", out.proposed),
                                   ("target_passes", out.target_passes), ("tokens", out.completion_lengths)):
                    draft_stats[key] = draft_stats.get(key, 0) + int(value.sum())
        for i, completion in zip(rows, out.completions):
            if completion and completion[-1] in eos:
                completion = completion[:-1]
            answers[i] = tokenizer.decode(completion, skip_special_tokens=False)
        bar.update(len(rows))
    bar.close()
    return answers


def load_draft(draft: str | os.PathLike, tokenizer, checkpoint, *, dtype, device) -> CausalLM:
    """The draft checkpoint for ``checkpoint``'s model: refused unless its tokenizer has the same
    vocabulary and its config the same ``vocab_size`` (a draft proposes the target's token ids)."""
    mine, theirs = Qwen3Config.from_json(checkpoint), Qwen3Config.from_json(draft)
    if theirs.vocab_size != mine.vocab_size or load_tokenizer(draft).get_vocab() != tokenizer.get_vocab():
        raise ValueError(f"--draft {draft}: its tokenizer or vocabulary ({theirs.vocab_size} ids) is not that of "
                         f"{checkpoint} ({mine.vocab_size} ids); a draft must share its target's tokenizer")
    return CausalLM.from_pretrained(draft, dtype=dtype, device=device).eval()


def draft_summary(draft, k: int, stats: dict) -> dict:
    """What ``metrics.json`` records of a draft: the checkpoint, k, the counts, the acceptance rate
    (accepted / proposed) and the tokens per target forward."""
    return {"checkpoint": str(draft), "k": k, **stats,
            "acceptance_rate": stats.get("accepted", 0) / max(1, stats.get("proposed", 0)),
            "tokens_per_pass": stats.get("tokens", 0) / max(1, stats.get("target_passes", 0))}


def evaluate_checkpoint(checkpoint: str | os.PathLike, data_dir: str | os.PathLike, split: str,
                        out_dir: str | os.PathLike, *, max_new_tokens: int = 512, batch_size: int = 16,
                        limit: int | None = None, device: str | None = None, progress: bool = True,
                        cuda_graph: bool | None = None, draft: str | os.PathLike | None = None,
                        draft_k: int = 4) -> dict:
    """Generate, parse and score one checkpoint on ``DATA/<split>.json``; returns the metrics dict
    (with ``"checkpoint"``, ``"split"`` and ``"generate_seconds"`` added). ``cuda_graph``: None =
    CUDA graphs on when ``device`` is CUDA (``generate_answers``). ``draft``: a checkpoint that
    drafts for this one (speculative decoding, the same answers); the metrics then hold
    ``"draft"`` (``draft_summary``)."""
    data_dir = Path(data_dir)
    for name, value in (("limit", limit), ("batch_size", batch_size), ("max_new_tokens", max_new_tokens),
                        ("draft_k", draft_k)):
        if value is not None and (isinstance(value, bool) or not isinstance(value, int) or value < 1):
            raise ValueError(f"{name} (--{name.replace('_', '-')}) must be an integer >= 1, got {value!r}")
    out_dir = writable_directory(out_dir, "--out")  # before any work: nothing computed is lost at the write
    messages = layout.split_file(data_dir, split)
    records = planning_eval.load_messages(messages)
    if limit is not None:
        records = records[:limit]
    for r in records:
        if r.get("token") is None:
            raise ValueError(f"{messages}: every line needs a 'token' to be scored")
    gt = planning_eval.load_ground_truth(layout.gt_dir(data_dir, split, must_exist=True),
                                         tokens=[r["token"] for r in records])

    device = torch.device(device or ("cuda" if torch.cuda.is_available() else "cpu"))
    dtype = torch.bfloat16 if device.type == "cuda" else torch.float32
    tokenizer = load_tokenizer(checkpoint)
    prompts = [render(tokenizer, r["messages"])[0] for r in records]
    lengths = [len(x) for x in tokenizer(prompts, add_special_tokens=False)["input_ids"]]
    check_context_length(lengths, max_new_tokens, Qwen3Config.from_json(checkpoint).max_position_embeddings,
                         os.path.join(checkpoint, "config.json"),
                         names=[f"{messages}: frame {r['token']}" for r in records])  # before the model loads
    drafter = None if draft is None else load_draft(draft, tokenizer, checkpoint, dtype=dtype, device=device)
    model = CausalLM.from_pretrained(checkpoint, dtype=dtype, device=device).eval()

    t0, stats = time.perf_counter(), {}
    answers = generate_answers(model, tokenizer, prompts, max_new_tokens=max_new_tokens,
                               batch_size=batch_size, progress=progress, desc=f"eval {Path(checkpoint).name}",
                               cuda_graph=cuda_graph, draft=drafter, draft_k=draft_k, draft_stats=stats)
    seconds = time.perf_counter() - t0

    strict = {r["token"]: planning_eval.parse_trajectory(a) for r, a in zip(records, answers)}
    lenient = {r["token"]: planning_eval.parse_trajectory_lenient(a) for r, a in zip(records, answers)}
    tokens = [r["token"] for r in records]
    metrics = score(strict, gt, tokens=tokens)
    metrics_lenient = score(lenient, gt, tokens=tokens)
    for m in (metrics, metrics_lenient):
        m.update(checkpoint=str(checkpoint), split=split, generate_seconds=seconds)
        if draft is not None:
            m["draft"] = draft_summary(draft, draft_k, stats)
    metrics_lenient["parser"] = "lenient"

    write_jsonl(out_dir / "answers.jsonl",
                [{"token": t, "prompt": p, "answer": a, "parsed": strict[t] is not None}
                 for t, p, a in zip(tokens, prompts, answers)])
    write_pickle(out_dir / "pred.pkl", {t: v for t, v in strict.items() if v is not None})
    write_json(out_dir / "metrics.json", metrics, indent=1)
    write_json(out_dir / "metrics_lenient.json", metrics_lenient, indent=1)
    return metrics


def main(*, checkpoint: str | os.PathLike, data: str | os.PathLike, out: str | os.PathLike, split: str = "val",
         max_new_tokens: int = 512, batch_size: int = 16, limit: int | None = None,
         device: str | None = None, cuda_graph: bool | None = None, draft: str | os.PathLike | None = None,
         draft_k: int = 4) -> dict:
    """``eval.py generate``: ``evaluate_checkpoint`` with ``eval.py``'s options as keyword
    arguments (``cuda_graph``: None = on for CUDA; ``draft``, ``draft_k``: ``--draft``,
    ``--draft-k``), then the metrics table and one JSON line (n_frames, format_errors,
    l2_per_step, and the draft's figures with a draft)."""
    metrics = evaluate_checkpoint(checkpoint, data, split, out, max_new_tokens=max_new_tokens,
                                  batch_size=batch_size, limit=limit, device=device, cuda_graph=cuda_graph,
                                  draft=draft, draft_k=draft_k)
    print(format_table({Path(checkpoint).name: metrics}))
    line = {k: metrics[k] for k in ("n_frames", "format_errors", "l2_per_step")}
    if draft is not None:
        d = metrics["draft"]
        print(f"draft {draft}: k {draft_k}, acceptance {d['acceptance_rate']:.3f}, {d['tokens_per_pass']:.2f} tokens "
              f"per target forward, {metrics['generate_seconds']:.1f} s")
        line["draft"] = {k: d[k] for k in ("k", "acceptance_rate", "tokens_per_pass")}
    print(json.dumps(line))
    return metrics


if __name__ == "__main__":  # pragma: no cover - use eval.py
    raise SystemExit("use: python eval.py generate --checkpoint CKPT --data DIR --split val --out DIR")
