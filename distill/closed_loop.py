"""Closed-loop evaluation of checkpoints: the model planner and ``eval.py closed-loop``.

``ModelPlanner(checkpoint)`` is a ``planning_eval.closed_loop`` planner: it renders each episode's
``[system, user]`` messages with the checkpoint's own chat template (the template it was trained
with, ``distill.chat``) and answers all episodes of a tick with one batched greedy decode
(``distill.evaluate.generate_answers``, ``rollout.generate``), so an episode's answers do not
depend on the other episodes of the batch (the sampler is batch invariant on CPU fp32).

``closed_loop(...)`` runs one planner (a checkpoint, a baseline or the expert replay) on
``planning_eval.synthetic.generate_episodes(num, seed, duration=...)`` and writes
``OUT/closed_loop.json`` (the metrics of ``planning_eval.closed_loop.simulate`` plus what ran) and
``OUT/closed_loop.png`` (the first episodes' driven paths against the expert's, over the boxes of
the objects the drive came near: ``planning_eval.closed_loop.near_drive_view``).
"""
from __future__ import annotations

import json
from pathlib import Path

import torch

from planning_eval import closed_loop as sim
from planning_eval.files import atomic_write_text
from planning_eval.synthetic import generate_episodes

__all__ = ["ModelPlanner", "closed_loop"]


class ModelPlanner:
    """messages -> greedy answers of a checkpoint (a ``planning_eval.closed_loop`` planner)."""

    def __init__(self, checkpoint, *, max_new_tokens: int = 512, batch_size: int = 16, device: str | None = None):
        from distill.model import CausalLM
        from distill.tokenizer import load_tokenizer

        self.device = torch.device(device or ("cuda" if torch.cuda.is_available() else "cpu"))
        dtype = torch.bfloat16 if self.device.type == "cuda" else torch.float32
        self.tokenizer = load_tokenizer(checkpoint)
        self.model = CausalLM.from_pretrained(checkpoint, dtype=dtype, device=self.device).eval()
        self.max_new_tokens, self.batch_size = max_new_tokens, batch_size
        if max_new_tokens < 1 or batch_size < 1:
            raise ValueError(f"max_new_tokens and batch_size must be >= 1, got {max_new_tokens}, {batch_size}")

    def __call__(self, messages: list[list[dict]]) -> list[str]:
        from distill.evaluate import generate_answers

        prompts = [self.tokenizer.apply_chat_template(m, tokenize=False, add_generation_prompt=True,
                                                      enable_thinking=False) for m in messages]
        with torch.inference_mode():
            return generate_answers(self.model, self.tokenizer, prompts, max_new_tokens=self.max_new_tokens,
                                    batch_size=self.batch_size, progress=False)


def closed_loop(*, out, checkpoint=None, baseline=None, episodes: int = 32, seed: int = 0, duration: float = 8.0,
                replan_every: float = 1.0, max_new_tokens: int = 512, batch_size: int = 16, device=None,
                figure_episodes: int = 4) -> dict:
    """Run one planner closed loop (``checkpoint`` or ``baseline``: a name of
    ``planning_eval.closed_loop.PLANNERS``, e.g. ``expert``) and write the JSON and the figure."""
    if (checkpoint is None) == (baseline is None):
        raise ValueError("pass exactly one of checkpoint and baseline")
    if episodes < 1:
        raise ValueError(f"episodes (--episodes) must be >= 1, got {episodes}")
    if baseline is not None and baseline not in sim.PLANNERS:
        raise ValueError(f"unknown baseline {baseline!r} (known: {sorted(sim.PLANNERS)})")
    planner = sim.PLANNERS[baseline]() if baseline else ModelPlanner(
        checkpoint, max_new_tokens=max_new_tokens, batch_size=batch_size, device=device)
    eps = generate_episodes(episodes, seed, duration=duration)
    run = sim.run_closed_loop(planner, eps, replan_every=replan_every)
    result = sim.evaluate(run)
    result["planner"] = {"checkpoint": None if checkpoint is None else str(checkpoint), "baseline": baseline}
    result["episodes_source"] = {"generator": "planning_eval.synthetic.generate_episodes", "num": episodes,
                                 "seed": seed, "duration_s": duration}
    out = Path(out)
    atomic_write_text(out / "closed_loop.json", json.dumps(result, indent=1, allow_nan=False) + "\n")
    name = Path(checkpoint).name if checkpoint else baseline
    from planning_eval.figures import plot_closed_loop

    shown = [sim.near_drive_view(ep, run.xy[e]) for e, ep in enumerate(eps[:figure_episodes])]
    plot_closed_loop(shown, {name: run.xy[:figure_episodes]}, out / "closed_loop.png")
    return result
