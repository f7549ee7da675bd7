"""The drafts stage: each student of a seed as its teacher's draft (speculative decoding,
``rollout.speculative_generate``), greedy, on the first test prompts.

Contract: ``draft_rows`` returns ``{"rows": {row: record}}``, a record per student row: the k chosen
on the first val prompts (the fastest of ``Recipe.draft_ks``; a tie goes to the smaller k), the
acceptance rate (accepted / proposed draft tokens), the completion tokens per teacher forward, and
the wall time of the teacher alone and with the draft on the same test prompts and batches, and
how many answers differ from the teacher's own (none in exact arithmetic; a float near-tie between
a (k + 1)-token and a one-token forward could flip one, and the record says so).
"""
from __future__ import annotations

import time
from pathlib import Path

import torch

from distill.evaluation.evaluate import draft_summary, generate_answers, load_draft
from distill.experiment.recipes import Recipe
from distill.qwen3.model import CausalLM
from distill.qwen3.tokenizer import load_tokenizer
from distill.training.data import render
from planning_eval import layout, load_messages

__all__ = ["draft_rows"]


def _prompts(tokenizer, data: Path, split: str, limit: int) -> list[str]:
    return [render(tokenizer, r["messages"])[0] for r in load_messages(layout.split_file(data, split))[:limit]]


def _timed(model, tokenizer, prompts, recipe: Recipe, draft=None, k: int = 1):
    """(seconds, answers, the draft's counts) of one greedy pass over ``prompts``."""
    stats: dict = {}
    t0 = time.perf_counter()
    answers = generate_answers(model, tokenizer, prompts, max_new_tokens=recipe.max_new_tokens,
                               batch_size=recipe.eval_batch_size, progress=False, draft=draft, draft_k=k,
                               draft_stats=stats)
    return time.perf_counter() - t0, answers, stats


def _choose_k(model, tokenizer, draft, prompts, recipe: Recipe) -> tuple[int, dict]:
    """The fastest k of ``recipe.draft_ks`` on ``prompts`` (val), and every k's seconds."""
    seconds = {k: _timed(model, tokenizer, prompts, recipe, draft, k)[0] for k in recipe.draft_ks}
    return min(recipe.draft_ks, key=lambda k: (seconds[k], k)), {str(k): s for k, s in seconds.items()}


def draft_rows(recipe: Recipe, out: Path, teacher: str, names: dict[str, str]) -> dict:
    """Each checkpoint of ``names`` (row -> checkpoint path) drafting for ``teacher`` (module docstring)."""
    device = torch.device("cuda" if torch.cuda.is_available() else "cpu")  # fp32 on either: exact greedy ties
    tokenizer = load_tokenizer(teacher)
    model = CausalLM.from_pretrained(teacher, device=device).eval()
    data = Path(out) / "data"
    val = _prompts(tokenizer, data, "val", recipe.draft_val_limit)
    test = _prompts(tokenizer, data, "test", recipe.draft_test_limit)
    with torch.inference_mode():
        alone_s, alone, _ = _timed(model, tokenizer, test, recipe)
        rows = {}
        for row, ckpt in names.items():
            draft = load_draft(ckpt, tokenizer, teacher, dtype=torch.float32, device=device)
            k, val_seconds = _choose_k(model, tokenizer, draft, val, recipe)
            seconds, answers, stats = _timed(model, tokenizer, test, recipe, draft, k)
            summary = draft_summary(Path(ckpt).relative_to(out), k, stats)
            rows[row] = {**summary, "val_seconds": val_seconds, "seconds": seconds, "teacher_seconds": alone_s,
                         "wall_ratio": alone_s / seconds if seconds > 0 else None, "prompts": len(test),
                         "answers_differing": sum(a != b for a, b in zip(answers, alone))}
    return {"rows": rows}
