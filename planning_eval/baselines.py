"""Calibration baselines: extrapolations of the ego history, and the ground truth itself.

1. ``constant_velocity``: every future step repeats the last history displacement his_diff[-1].
2. ``constant_acceleration``: step k (1..6) moves v + k a, with v = his_diff[-1] and
   a = his_diff[-1] - his_diff[-2] (per 0.5 s). Deliberate deviation from pure extrapolation: a step
   whose displacement would point backwards (a braking car reversing) is set to zero, and so are the
   steps after it (the car has stopped).
3. ``ground_truth``: gt_ego_fut_trajs[1:], which scores 0 L2 and 0 % collision.
"""
from __future__ import annotations

import numpy as np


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


def ground_truth(record: dict) -> np.ndarray:
    return np.asarray(record["gt_ego_fut_trajs"], np.float64)[1:7].copy()


BASELINES = {"constant_velocity": constant_velocity, "constant_acceleration": constant_acceleration,
             "ground_truth": ground_truth}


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
