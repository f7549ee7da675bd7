"""The learnable floor of the synthetic world: how close any planner could come from the prompt alone.

``knn_floor(records, tokens, draws=..., k=...)`` estimates, for each frame, the expected future
given what its prompt prints of the ego (speed, velocity, acceleration, CAN bus, yaw rate,
steering, the history, the mission goal; at the printed two decimals): the prompt's physics
(``baselines.physics``) plus the mean residual (ground truth minus physics) of the k frames,
among ``draws`` fresh frames of the same generator, whose printed ego quantities are nearest
(Euclidean, each quantity scaled by its spread over the draws; the mission goal must agree). The
objects are left out: the generator removes those that would collide with the ego, so they say
little about its motion. Its L2 estimates the floor from above (a finite sample and k smooth the
conditional mean); with more draws and a smaller k it comes closer.
"""
from __future__ import annotations

import numpy as np

from .baselines import physics
from .prompt import ego_state
from .synthetic import generate_frames

__all__ = ["printed_features", "knn_floor", "DRAW_SEED"]

DRAW_SEED = 1_000_003  # the fresh draws' generator seed (chunk c draws with DRAW_SEED + c): no split's seed
_STATE = ("heading_speed", "vx", "vy", "ax", "ay", "can_x", "can_y", "v_yaw", "steering")


def printed_features(records: dict, tokens) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(features (F, D), mission goal (F,) int, physics (F, 6, 2)) of the frames ``tokens``, from
    what their prompts print (rounded to the two decimals of the prompt)."""
    states = [ego_state(records[t]) for t in tokens]
    state = np.round(np.array([[s[k] for k in _STATE] for s in states], np.float64), 2)  # (F, 9)
    his = np.round(np.stack([np.asarray(records[t]["gt_ego_his_trajs"], np.float64)[:4] for t in tokens]), 2)
    goal = np.stack([np.asarray(records[t]["gt_ego_fut_cmd"]) for t in tokens]).argmax(1)
    phys = physics(state[:, 0] / 0.5, state[:, 5], state[:, 7], state[:, 8])
    return np.concatenate([state, his.reshape(len(tokens), -1)], 1), goal, phys


def _future(records: dict, tokens) -> np.ndarray:
    return np.stack([np.asarray(records[t]["gt_ego_fut_trajs"], np.float64)[1:7] for t in tokens])  # (F, 6, 2)


def knn_floor(records: dict, tokens, *, draws: int = 1_000_000, k: int = 32, chunk: int = 50_000,
              seed: int = DRAW_SEED) -> dict:
    """``{token: (6, 2)}``: the floor estimate of each frame (module docstring)."""
    if draws < k or k < 1 or chunk < 1:
        raise ValueError(f"knn_floor: need draws >= k >= 1 and chunk >= 1, got draws={draws}, k={k}, chunk={chunk}")
    feats, goal, phys = printed_features(records, tokens)
    n = len(tokens)
    best_d = np.full((n, k), np.inf)
    best_r = np.zeros((n, k, 6, 2))
    scale = None
    for c, start in enumerate(range(0, draws, chunk)):
        frames = generate_frames(min(chunk, draws - start), seed + c, max_objects=1)
        f_feats, f_goal, f_phys = printed_features(frames.records, frames.tokens)
        residual = _future(frames.records, frames.tokens) - f_phys  # (C, 6, 2)
        if scale is None:
            scale = np.maximum(f_feats.std(0), 1e-6)
        a, b = feats / scale, f_feats / scale
        d = (a * a).sum(1)[:, None] + (b * b).sum(1)[None] - 2 * a @ b.T  # (n, C) squared distances
        d[goal[:, None] != f_goal[None]] = np.inf
        take = min(k, d.shape[1])
        idx = np.argpartition(d, take - 1, axis=1)[:, :take]  # (n, take)
        cand_d = np.concatenate([best_d, np.take_along_axis(d, idx, 1)], 1)
        cand_r = np.concatenate([best_r, residual[idx]], 1)
        keep = np.argsort(cand_d, axis=1, kind="stable")[:, :k]
        best_d, best_r = np.take_along_axis(cand_d, keep, 1), cand_r[np.arange(n)[:, None], keep]
    found = np.isfinite(best_d)  # (n, k): a goal never drawn leaves the physics alone
    mean = (best_r * found[..., None, None]).sum(1) / np.maximum(found.sum(1), 1)[:, None, None]
    return {t: phys[i] + mean[i] for i, t in enumerate(tokens)}
