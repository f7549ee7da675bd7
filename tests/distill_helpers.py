"""Shared helpers of the distill / train.py tests: GPT-Driver-style data directories, a briefly
SFT-trained tiny teacher, tiny run configs and tiny Qwen3 model configs.

Plain functions that build into a given directory (``write_fixture_data``, ``write_synthetic_data``,
``train_sft_teacher``), so that code outside pytest (the subprocess workers of test_distributed.py and
test_reliability.py, ``test_train.py --regenerate-golden``) builds the same bytes as the tests.
tests/conftest.py wraps them in session-scoped fixtures (``fixture_data_dir``, ``synthetic_data_dir``,
``sft_run_result``, ``sft_teacher_dir``): built once per test session, in pytest's temporary directory."""
from __future__ import annotations

import dataclasses
import json
import os
from typing import NamedTuple

HAND_WRITTEN = [  # GPT-Driver-style records (docs/data_format.md, "Rendering the prompt and the answer")
    {"token": "a" * 32, "messages": [
        {"role": "system", "content": "\n**Autonomous Driving Planner**\nPlan a safe route.\n"},
        {"role": "user", "content": "\nPerception and Prediction:\n - car at (-14.26,8.85), moving to (-14.22,8.84).\n"
                                    "Ego-States:\n - Velocity (vx,vy): (-0.01,0.92)\nMission Goal: FORWARD\n"},
        {"role": "assistant", "content": "Thoughts:\n - Notable Objects from Perception: None\n"
                                         "   Potential Effects from Prediction: None\n"
                                         "Meta Action: MOVE FORWARD WITH A CONSTANT SPEED\nTrajectory:\n"
                                         "[(0.01,0.74), (0.03,1.58), (0.04,2.50), "
                                         "(0.06,3.54), (0.08,4.91), (0.10,6.31)]"}]},
    {"token": "b" * 32, "messages": [
        {"role": "system", "content": "\n**Autonomous Driving Planner**\nPlan a safe route.\n"},
        {"role": "user", "content": "\nPerception and Prediction:\nEgo-States:\n - Velocity (vx,vy): (0.00,0.00)\n"
                                    "Mission Goal: LEFT\n"},
        {"role": "assistant", "content": "Thoughts:\n - Notable Objects from Perception: None\n"
                                         "   Potential Effects from Prediction: None\nMeta Action: STOP\nTrajectory:\n"
                                         "[(0.00,0.00), (0.00,0.00), (0.00,0.00), "
                                         "(0.00,0.00), (0.00,0.00), (-0.00,0.00)]"}]},
]


SHORT_SYSTEM = "\n**Autonomous Driving Planner**\nPlan a safe 3-second route of 6 waypoints.\n"


def write_jsonl(path: str, records) -> str:
    with open(path, "w") as f:
        for r in records:
            f.write(json.dumps(r) + "\n")
    return path


def _record(rng, i: int) -> dict:
    """One GPT-Driver-style frame (the message layout of docs/data_format.md, random plausible numbers)."""
    def f(x):
        return f"{x:.2f}"

    names = ["car", "truck", "pedestrian", "bicycle", "barrier"]
    objs = []
    for _ in range(int(rng.integers(0, 3))):
        x, y = rng.uniform(-15, 15), rng.uniform(-5, 18)
        objs.append(f" - {names[int(rng.integers(len(names)))]} at ({f(x)},{f(y)}), moving to "
                    f"({f(x + rng.normal(0, 1))},{f(y + rng.normal(0, 3))}).\n")
    v, a, kx = rng.uniform(0, 3), rng.normal(0, 0.3), rng.normal(0, 0.05)
    goal = "LEFT" if kx < -0.03 else "RIGHT" if kx > 0.03 else "FORWARD"
    user = ("\nPerception and Prediction:\n" + "".join(objs) + "Ego-States:\n"
            f" - Velocity (vx,vy): ({f(rng.normal(0, 0.02))},{f(v)})\n"
            f" - Heading Angular Velocity (v_yaw): ({f(rng.normal(0, 0.01))})\n"
            f" - Acceleration (ax,ay): ({f(rng.normal(0, 0.02))},{f(a)})\n"
            f" - Can Bus: ({f(rng.normal(0, 0.5))},{f(rng.normal(0, 0.5))})\n"
            f" - Heading Speed: ({f(v)})\n - Steering: ({f(rng.normal(0, 0.05))})\n"
            "Historical Trajectory (last 2 seconds): ["
            + ", ".join(f"({f(0.0)},{f(-v * k)})" for k in (4, 3, 2, 1)) + "]\n"
            f"Mission Goal: {goal}\n")
    pts, y = [], 0.0
    for t in range(1, 7):
        y += max(v + a * t, 0.0)
        pts.append(f"({f(kx * t * t)},{f(y)})")
    action = {"LEFT": "TURN LEFT", "RIGHT": "TURN RIGHT", "FORWARD": "MOVE FORWARD"}[goal]
    answer = ("Thoughts:\n - Notable Objects from Perception: None\n   Potential Effects from Prediction: None\n"
              f"Meta Action: {action} WITH A CONSTANT SPEED\nTrajectory:\n[" + ", ".join(pts) + "]")
    return {"token": f"{i:032x}", "messages": [{"role": "system", "content": SHORT_SYSTEM},
                                               {"role": "user", "content": user},
                                               {"role": "assistant", "content": answer}]}


def write_fixture_data(out_dir: str | os.PathLike, num_train: int = 16, num_val: int = 8, seed: int = 0) -> str:
    """Write train.json / val.json of GPT-Driver-style records from a seeded generator of this file into
    ``out_dir`` (created if missing) and return it, so the training tests (and the golden losses) do not
    move when planning_eval.synthetic changes. The fixture ``fixture_data_dir`` holds the defaults."""
    import numpy as np

    out = os.fspath(out_dir)
    os.makedirs(out, exist_ok=True)
    rng = np.random.default_rng(seed)
    recs = [_record(rng, i) for i in range(num_train + num_val)]
    write_jsonl(os.path.join(out, "train.json"), recs[:num_train])
    write_jsonl(os.path.join(out, "val.json"), recs[num_train:])
    return out


def write_synthetic_data(out_dir: str | os.PathLike, num_train: int = 16, num_val: int = 8, seed: int = 0) -> str:
    """A planning_eval.synthetic directory (the real generator; at most one object per scene) written
    into ``out_dir``; returns it. The fixture ``synthetic_data_dir`` holds the defaults."""
    from planning_eval.synthetic import write_dataset

    out = os.fspath(out_dir)
    os.makedirs(out, exist_ok=True)
    write_dataset(out, num_train, num_val, seed, max_objects=1)
    return out


def tiny_cfg(method: str, data: str, out: str, *, model: str | None = None, teacher: str | None = None,
             steps: int = 3, **train_overrides):
    """The tiny preset, shortened for tests (3 steps, 12 new tokens, no tqdm)."""
    from distill.training.presets import build_preset

    cfg = build_preset("tiny", method, student=model or ("tiny-teacher" if method == "sft" else "tiny-student"),
                       teacher=teacher)
    return dataclasses.replace(
        cfg, out=out, data=dataclasses.replace(cfg.data, path=data),
        model=dataclasses.replace(cfg.model, device="cpu"),  # CPU numerics even where a GPU exists
        train=dataclasses.replace(cfg.train, max_steps=steps, **train_overrides),
        sampling=dataclasses.replace(cfg.sampling, max_new_tokens=12),
        log=dataclasses.replace(cfg.log, tqdm=False))


class TinyRun(NamedTuple):
    """What a tiny training run leaves: its per-step history and its run directory."""

    history: list
    out: str


def tiny_run_cfg(method: str, data: str, out: str, *, teacher: str | None = None, steps: int = 4,
                 model: str | None = None):
    """``tiny_cfg`` with a checkpoint every 2 steps: the runs of the golden losses and the SFT teacher."""
    cfg = tiny_cfg(method, data, out, model=model, teacher=teacher, steps=steps)
    return dataclasses.replace(cfg, checkpoint=dataclasses.replace(cfg.checkpoint, every_steps=2))


def train_tiny_run(method: str, data: str, out: str, *, teacher: str | None = None, steps: int = 4,
                   model: str | None = None) -> TinyRun:
    """Train ``tiny_run_cfg(...)`` into ``out``."""
    from distill.training.trainer import train

    return TinyRun(train(tiny_run_cfg(method, data, out, teacher=teacher, steps=steps, model=model)), out)


def train_sft_teacher(data: str, out: str) -> TinyRun:
    """tiny-teacher trained for 4 SFT steps (one epoch of ``write_fixture_data``'s 16 examples) into
    ``out``. The fixture ``sft_run_result`` holds it for the session."""
    return train_tiny_run("sft", data, out, steps=4)


def sft_teacher_path(run_dir: str) -> str:
    """The GKD / RL teacher of the tests in a ``train_sft_teacher`` run: its epoch_1 checkpoint."""
    return os.path.join(run_dir, "epoch_1")


def tiny_qwen3_config(vocab_size: int = 96, *, tied: bool = True, heads: int = 4, kv: int = 2, **overrides):
    """A ``distill.qwen3.model.Qwen3Config`` of a two-layer model small enough for exact parity tests on a
    CPU: hidden 64, MLP 80, head_dim 16, RoPE theta 1e4, init std 0.1; ``overrides`` are further
    Qwen3Config fields (max_window_layers follows num_hidden_layers unless given)."""
    from distill.qwen3.model import Qwen3Config

    fields = dict(vocab_size=vocab_size, hidden_size=64, intermediate_size=80, num_hidden_layers=2,
                  num_attention_heads=heads, num_key_value_heads=kv, head_dim=16, rope_theta=10000.0,
                  tie_word_embeddings=tied, initializer_range=0.1)
    fields.update(overrides)
    fields.setdefault("max_window_layers", fields["num_hidden_layers"])
    return Qwen3Config(**fields)


def reference_nll(model, example):
    """Float64 next-token NLL of ``example`` scored alone (prompt + answer ids): (T-1,), entry i
    predicts token i+1, so ``[len(example.prompt_ids) - 1:]`` is the answer's span."""
    import torch

    ids = torch.tensor([list(example.prompt_ids) + list(example.answer_ids)])
    with torch.no_grad():
        logp = torch.log_softmax(model(ids)[0, :-1].double(), -1)
    return -logp.gather(-1, ids[0, 1:, None])[:, 0]
