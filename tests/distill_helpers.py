"""Shared fixtures of the distill / train.py tests: GPT-Driver-style data directories, a briefly
SFT-trained tiny teacher, and tiny run configs. Cached per test session (tempdirs)."""
from __future__ import annotations

import dataclasses
import functools
import json
import os
import tempfile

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


@functools.lru_cache(maxsize=None)
def fixture_data(num_train: int = 16, num_val: int = 8, seed: int = 0) -> str:
    """train.json / val.json of GPT-Driver-style records from a seeded generator of this file, so the
    training tests (and the golden losses) do not move when planning_eval.synthetic changes."""
    import numpy as np

    rng = np.random.default_rng(seed)
    out = tempfile.mkdtemp(prefix="dd_data_")
    recs = [_record(rng, i) for i in range(num_train + num_val)]
    write_jsonl(os.path.join(out, "train.json"), recs[:num_train])
    write_jsonl(os.path.join(out, "val.json"), recs[num_train:])
    return out


@functools.lru_cache(maxsize=None)
def synthetic_data(num_train: int = 16, num_val: int = 8, seed: int = 0) -> str:
    """A planning_eval.synthetic directory (the real generator; at most one object per scene)."""
    from planning_eval.synthetic import write_dataset

    out = tempfile.mkdtemp(prefix="dd_syn_")
    write_dataset(out, num_train, num_val, seed, max_objects=1)
    return out


def tiny_cfg(method: str, data: str, out: str, *, model: str | None = None, teacher: str | None = None,
             steps: int = 3, **train_overrides):
    """The tiny preset, shortened for tests (3 steps, 12 new tokens, no tqdm)."""
    from distill.presets import build_preset

    cfg = build_preset("tiny", method, student=model or ("tiny-teacher" if method == "sft" else "tiny-student"),
                       teacher=teacher)
    return dataclasses.replace(
        cfg, out=out, data=dataclasses.replace(cfg.data, path=data),
        model=dataclasses.replace(cfg.model, device="cpu"),  # CPU numerics even where a GPU exists
        train=dataclasses.replace(cfg.train, max_steps=steps, **train_overrides),
        sampling=dataclasses.replace(cfg.sampling, max_new_tokens=12),
        log=dataclasses.replace(cfg.log, tqdm=False))


@functools.lru_cache(maxsize=None)
def sft_run():
    """tiny-teacher trained for 4 SFT steps (one epoch) on ``fixture_data()``: (history, run dir)."""
    from distill.trainer import train

    out = tempfile.mkdtemp(prefix="dd_teacher_")
    cfg = tiny_cfg("sft", fixture_data(), out, steps=4)
    cfg = dataclasses.replace(cfg, checkpoint=dataclasses.replace(cfg.checkpoint, every_steps=2))
    return train(cfg), out


def sft_teacher() -> str:
    """The GKD / RL teacher of the tests: ``sft_run()``'s epoch_1 checkpoint."""
    return os.path.join(sft_run()[1], "epoch_1")


def reference_nll(model, example):
    """Float64 next-token NLL of ``example`` scored alone (prompt + answer ids): (T-1,), entry i
    predicts token i+1, so ``[len(example.prompt_ids) - 1:]`` is the answer's span."""
    import torch

    ids = torch.tensor([list(example.prompt_ids) + list(example.answer_ids)])
    with torch.no_grad():
        logp = torch.log_softmax(model(ids)[0, :-1].double(), -1)
    return -logp.gather(-1, ids[0, 1:, None])[:, 0]
