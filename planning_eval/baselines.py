"""Calibration baselines: extrapolations of the ego history, and the ground truth itself.

1. ``constant_velocity``: every future step repeats the last history displacement his_diff[-1].
2. ``constant_acceleration``: step k (1..6) moves v + k a, with v = his_diff[-1] and
   a = his_diff[-1] - his_diff[-2] (per 0.5 s). Deliberate deviation from pure extrapolation: a step
   whose displacement would point backwards (a braking car reversing) is set to zero, and so are the
   steps after it (the car has stopped).
3. ``ground_truth``: gt_ego_fut_trajs[1:], which scores 0 L2 and 0 % collision.
4. ``prompt_physics``: the motion the prompt's printed ego state implies, read from the rendered
   user message (so at the printed precision): speed v = Heading Speed / 0.5 s, longitudinal
   acceleration a = the first Can Bus value (m/s^2, the speed clipped to [0, 20] m/s), and a
   constant curvature kappa = v_yaw / v (Steering below 0.1 m/s), integrated on a 0.05 s grid in the
   ego frame (facing +y, +x right, positive heading = left). A strong planner that learns nothing:
   what reading and combining the prompt's numbers is worth.
"""
from __future__ import annotations

import re

import numpy as np

from .prompt import render_user_message


def constant_velocity(record: dict) -> np.ndarray:
    v = np.asarray(record["gt_ego_his_diff"], np.float64)[-1]
    return np.arange(1, 7)[:, None] * v  # (6, 2)


def constant_acceleration(record: dict) -> np.ndarray:
    d = np.asarray(record["gt_ego_his_diff"], np.float64)
    v, a = d[-1], d[-1] - d[-2]
    steps = v + np.arange(1, 7)[:, None] * a  # (6, 2)
    forward = (steps @ v) > 0 if np.linalg.norm(v) > 0 else np.ones(6, bool)
    steps[np.cumprod(forward) == 0] = 0.0
    return np.cumsum(steps, axis=0)


_PRINTED = {name: re.compile(pattern) for name, pattern in (
    ("v_yaw", r"Heading Angular Velocity \(v_yaw\): \((-?[0-9.]+)\)"),
    ("can", r"Can Bus: \((-?[0-9.]+),(-?[0-9.]+)\)"),
    ("speed", r"Heading Speed: \((-?[0-9.]+)\)"),
    ("steering", r"Steering: \((-?[0-9.]+)\)"))}
_DT = 0.05  # s: the integration step of ``prompt_physics``


def printed_ego_state(message: str) -> dict:
    """The ego quantities ``prompt_physics`` reads from a user message, as printed."""
    found = {}
    for name, pattern in _PRINTED.items():
        m = pattern.search(message)
        if m is None:
            raise ValueError(f"prompt_physics: the user message has no {name!r} line ({pattern.pattern})")
        found[name] = tuple(float(g) for g in m.groups())
    return {"v": found["speed"][0] / 0.5, "a": found["can"][0], "v_yaw": found["v_yaw"][0],
            "steering": found["steering"][0]}


def physics(v: np.ndarray, a: np.ndarray, v_yaw: np.ndarray, steering: np.ndarray) -> np.ndarray:
    """(F, 6, 2) positions at t = 0.5 .. 3 s of the motion ``prompt_physics`` reads (module
    docstring), for (F,) arrays of the printed speed (m/s), acceleration, yaw rate and steering."""
    v0 = np.maximum(np.asarray(v, np.float64), 0.0)[:, None]
    moving = v0 > 0.1
    kappa = np.where(moving, np.asarray(v_yaw, np.float64)[:, None] / np.where(moving, v0, 1.0),
                     np.asarray(steering, np.float64)[:, None])  # (F, 1)
    t = np.arange(0, 3.0 + _DT / 2, _DT)[None]  # (1, 61)
    speed = np.clip(v0 + np.asarray(a, np.float64)[:, None] * t, 0.0, 20.0)
    ds = 0.5 * (speed[:, 1:] + speed[:, :-1]) * _DT  # (F, 60) arc length per step
    theta = np.concatenate([np.zeros_like(ds[:, :1]), np.cumsum(kappa * ds, 1)], 1)  # heading along the arc
    mid = 0.5 * (theta[:, 1:] + theta[:, :-1])
    steps = np.stack([-np.sin(mid), np.cos(mid)], -1) * ds[..., None]  # (F, 60, 2)
    return np.cumsum(steps, 1)[:, 9::10]  # (F, 6, 2)


def prompt_physics(record: dict) -> np.ndarray:
    s = printed_ego_state(render_user_message(record))
    return physics(*(np.array([s[k]]) for k in ("v", "a", "v_yaw", "steering")))[0]


def ground_truth(record: dict) -> np.ndarray:
    return np.asarray(record["gt_ego_fut_trajs"], np.float64)[1:7].copy()


BASELINES = {"constant_velocity": constant_velocity, "constant_acceleration": constant_acceleration,
             "prompt_physics": prompt_physics, "ground_truth": ground_truth}


def predict(name: str, records: dict, tokens=None) -> dict:
    """``{token: (6,2)}`` of baseline ``name`` over ``tokens`` (default: all records)."""
    if name not in BASELINES:
        raise ValueError(f"baseline must be one of {sorted(BASELINES)}, got {name!r}")
    fn = BASELINES[name]
    tokens = list(records) if tokens is None else tokens
    missing = [t for t in tokens if t not in records]
    if missing:
        raise ValueError(f"tokens: {len(missing)} not in the records, e.g. {missing[0]}")
    return {t: fn(records[t]) for t in tokens}
