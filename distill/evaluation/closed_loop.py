"""Closed-loop evaluation of checkpoints: the model planner and ``eval.py closed-loop``.

``ModelPlanner(checkpoint)`` is a ``planning_eval.closed_loop`` planner: it renders each episode's
``[system, user]`` messages with the checkpoint's own chat template (the template it was trained
with, ``distill.qwen3.chat``) and answers all episodes of a tick with one batched greedy decode
(``distill.evaluation.evaluate.generate_answers``, ``rollout.generate``), so an episode's answers do not
depend on the other episodes of the batch (the sampler is batch invariant on CPU fp32).

``drive(episodes, ...)`` runs one planner (a checkpoint, a baseline or the expert replay) on given
episodes and returns its metrics and the run; ``closed_loop(...)`` drives it on
``planning_eval.synthetic.generate_episodes(num, seed, duration=...)`` and writes
``OUT/closed_loop.json`` (the metrics of ``planning_eval.closed_loop.simulate`` plus what ran) and
``OUT/closed_loop.png`` (the first episodes' driven paths against the expert's, over the boxes of
the objects the drive came near: ``planning_eval.closed_loop.near_drive_view``).
"""
from __future__ import annotations

import json
from pathlib import Path

import torch

from distill.evaluation.evaluate import check_context_length, draft_summary, generate_answers, load_draft
from distill.qwen3.config import Qwen3Config
from distill.qwen3.model import CausalLM
from distill.qwen3.tokenizer import load_tokenizer
from planning_eval import closed_loop as sim
from planning_eval.figures import plot_closed_loop
from planning_eval.files import atomic_write_text, writable_directory
from planning_eval.synthetic import generate_episodes

__all__ = ["ModelPlanner", "closed_loop", "drive", "EPISODE_BYTES", "check_episode_memory"]

# Host memory one synthetic 8 s episode costs the closed loop, with a margin: the marginal peak RSS
# of ``eval.py closed-loop --baseline constant_velocity`` was ~0.75 MB per episode (8 vs 64 episodes);
# a longer ``duration`` scales it.
EPISODE_BYTES = 2 * 1024 ** 2


def _available_memory() -> int | None:
    """MemAvailable of /proc/meminfo in bytes (None where there is none)."""
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        return None
    return None


def check_episode_memory(episodes: int, duration: float, available: int | None = None) -> None:
    """Refuse an ``--episodes`` whose estimated memory (``EPISODE_BYTES`` per 8 s episode) exceeds
    the available host memory, before any episode is generated."""
    available = _available_memory() if available is None else available
    need = episodes * EPISODE_BYTES * max(duration, 8.0) / 8.0
    if available is not None and need > available:
        raise MemoryError(f"--episodes {episodes} of {duration:g} s need about {need / 1024 ** 3:.1f} GiB of host "
                          f"memory (~{EPISODE_BYTES * max(duration, 8.0) / 8.0 / 1024 ** 2:.0f} MiB each), more than "
                          f"the {available / 1024 ** 3:.1f} GiB available; run fewer episodes per call")


class ModelPlanner:
    """messages -> greedy answers of a checkpoint (a ``planning_eval.closed_loop`` planner)."""

    def __init__(self, checkpoint, *, max_new_tokens: int = 512, batch_size: int = 16, device: str | None = None,
                 first_messages: list[list[dict]] | None = None, draft=None, draft_k: int = 4):
        """``first_messages``: the first tick's messages, checked against the model's positions before
        the weights load (every tick's prompts are checked again before they are decoded). ``draft``:
        a checkpoint of the same tokenizer proposing ``draft_k`` tokens per forward (speculative
        decoding: the same answers; ``draft_stats`` sums its counts over the ticks)."""
        if max_new_tokens < 1 or batch_size < 1:
            raise ValueError(f"max_new_tokens and batch_size must be >= 1, got {max_new_tokens}, {batch_size}")
        self.device = torch.device(device or ("cuda" if torch.cuda.is_available() else "cpu"))
        dtype = torch.bfloat16 if self.device.type == "cuda" else torch.float32
        self.tokenizer = load_tokenizer(checkpoint)
        self.max_new_tokens, self.batch_size = max_new_tokens, batch_size
        if first_messages:
            lengths = [len(x) for x in self.tokenizer(self._prompts(first_messages), add_special_tokens=False)[
                "input_ids"]]
            check_context_length(lengths, max_new_tokens, Qwen3Config.from_json(checkpoint).max_position_embeddings,
                                 str(Path(checkpoint) / "config.json"),
                                 names=[f"episode {e}'s first prompt" for e in range(len(lengths))])
        self.draft = None if draft is None else load_draft(draft, self.tokenizer, checkpoint, dtype=dtype,
                                                           device=self.device)
        self.draft_k, self.draft_stats = draft_k, {}
        self.model = CausalLM.from_pretrained(checkpoint, dtype=dtype, device=self.device).eval()

    def _prompts(self, messages: list[list[dict]]) -> list[str]:
        return [self.tokenizer.apply_chat_template(m, tokenize=False, add_generation_prompt=True,
                                                   enable_thinking=False) for m in messages]

    def __call__(self, messages: list[list[dict]]) -> list[str]:
        prompts = self._prompts(messages)
        with torch.inference_mode():
            return generate_answers(self.model, self.tokenizer, prompts, max_new_tokens=self.max_new_tokens,
                                    batch_size=self.batch_size, progress=False, draft=self.draft,
                                    draft_k=self.draft_k, draft_stats=self.draft_stats)


def _check_planner(checkpoint, baseline) -> None:
    if (checkpoint is None) == (baseline is None):
        raise ValueError("pass exactly one of checkpoint and baseline")
    if baseline is not None and baseline not in sim.PLANNERS:
        raise ValueError(f"unknown baseline {baseline!r} (known: {sorted(sim.PLANNERS)})")


def drive(episodes: list, *, checkpoint=None, baseline=None, replan_every: float = 1.0, max_new_tokens: int = 512,
          batch_size: int = 16, device=None, draft=None, draft_k: int = 4) -> tuple[dict, sim.ClosedLoopRun]:
    """One planner (``checkpoint`` or ``baseline``: a name of ``planning_eval.closed_loop.PLANNERS``)
    closed loop on ``episodes``: the metrics of ``planning_eval.closed_loop.evaluate`` and the run.
    ``draft`` (with ``checkpoint``): speculative decoding, the same plans; the metrics then hold
    ``"draft"`` (``distill.evaluation.evaluate.draft_summary``)."""
    if draft is not None and checkpoint is None:
        raise ValueError("a draft (--draft) drafts for a checkpoint, not for a baseline")
    _check_planner(checkpoint, baseline)
    if baseline is not None:
        planner = sim.PLANNERS[baseline]()
    else:
        first = [sim.prompt_messages(sim.frame_record(ep, ep.ego_xy, ep.ego_yaw, ep.ego_speed, ep.i0)[0])
                 for ep in episodes]
        planner = ModelPlanner(checkpoint, max_new_tokens=max_new_tokens, batch_size=batch_size, device=device,
                               first_messages=first, draft=draft, draft_k=draft_k)
    run = sim.run_closed_loop(planner, episodes, replan_every=replan_every)
    metrics = sim.evaluate(run)
    if draft is not None:
        metrics["draft"] = draft_summary(draft, draft_k, planner.draft_stats)
    return metrics, run


def closed_loop(*, out, checkpoint=None, baseline=None, episodes: int = 32, seed: int = 0, duration: float = 8.0,
                replan_every: float = 1.0, max_new_tokens: int = 512, batch_size: int = 16, device=None,
                figure_episodes: int = 4, draft=None, draft_k: int = 4) -> dict:
    """Run one planner closed loop (``checkpoint`` or ``baseline``: a name of
    ``planning_eval.closed_loop.PLANNERS``, e.g. ``expert``) and write the JSON and the figure."""
    _check_planner(checkpoint, baseline)
    if episodes < 1:
        raise ValueError(f"episodes (--episodes) must be >= 1, got {episodes}")
    out = writable_directory(out, "--out")  # before the simulation: its results are never lost at the write
    check_episode_memory(episodes, duration)
    eps = generate_episodes(episodes, seed, duration=duration)
    result, run = drive(eps, checkpoint=checkpoint, baseline=baseline, replan_every=replan_every,
                        max_new_tokens=max_new_tokens, batch_size=batch_size, device=device, draft=draft,
                        draft_k=draft_k)
    result["planner"] = {"checkpoint": None if checkpoint is None else str(checkpoint), "baseline": baseline}
    result["episodes_source"] = {"generator": "planning_eval.synthetic.generate_episodes", "num": episodes,
                                 "seed": seed, "duration_s": duration}
    atomic_write_text(out / "closed_loop.json", json.dumps(result, indent=1, allow_nan=False) + "\n")
    name = Path(checkpoint).name if checkpoint else baseline
    shown = [sim.near_drive_view(ep, run.xy[e]) for e, ep in enumerate(eps[:figure_episodes])]
    plot_closed_loop(shown, {name: run.xy[:figure_episodes]}, out / "closed_loop.png")
    return result
