"""Synthetic nuScenes-like planning frames, written in the files a GPT-Driver user has.

``python -m planning_eval.synthetic --out DIR --num-train N --num-val M [--num-test K] --seed S``

The generative model (all frames independent; vectorised over frames; deterministic for a seed):

1. Ego. A manoeuvre is drawn per frame (standing 14%, braking to a stop 8%, cruising 52%, lane
   change left/right 4% each, turn left/right 9% each; 15% of turns brake to a stop mid-turn).
   Speed is piecewise linear in time: history acceleration a_h on t in [-2,0], future acceleration
   a_f on (0,3], clipped to [0, 20] m/s (so a negative a_f can brake to a stop, and a standing car
   may pull away). In 12% of frames a_f is drawn wide (-4..3 m/s^2) whatever the manoeuvre, so every
   speed x behaviour combination occurs. The path has a curvature profile in arc length: a small
   constant (straight), a circular arc of radius 7-25 m over 50-100 degrees (turns, possibly begun
   in the history), or a sine curvature pulse giving a 2.6-3.8 m lateral shift (lane change).
   Heading and position are integrated on a 0.05 s grid, in the ego frame of t = 0 (origin, facing
   +y; +x right, positive heading = left). History, velocity ((lateral, longitudinal) at t = 0,
   m/s, plus 0.01-0.02 m/s noise), CAN bus (longitudinal, lateral acceleration, m/s^2), yaw rate,
   speed and curvature all come from that one motion, and ``*_diff`` are the float32 differences
   of the stored float32 positions. The mission goal is derived from the future endpoint
   (x >= 2 RIGHT, <= -2 LEFT, else FORWARD).
2. Objects, on a straight road along y (same-direction lanes at x = -3.5, 0, 3.5, oncoming at
   x = -7, -10.5, kerbs at |x| ~ 5.5, pavements at |x| 7.5-12): a lead vehicle in the ego lane (55% of
   frames, at a speed-dependent headway, copying the ego's speed profile so that it queues and brakes
   with it), lane traffic, oncoming traffic, parked vehicles, walking and crossing pedestrians,
   cyclists and static objects (barriers, cones, debris, ...), with nuScenes-like sizes and class
   names (mapped ones short, unmapped ones with their nuScenes category path). Count per frame
   ~ Poisson(6 | 14 | 26) capped at ``max_objects``. Motion is constant velocity along the heading
   (the lead follows the ego's speed profile). 5% of objects lose the tail of their future and 2% all
   of it (masked steps have offset 0 and mask 0).
3. Ground truth without collision. Any object whose box (at t = 0 or any future step) overlaps, by a
   0.1 m margin, the ego's oriented box or the occupancy footprint (the truncated 32-cell box of
   ``collision.py``, as cell squares) along the GT future, or overlaps an earlier object at t = 0, is
   removed. Occupancy grids (current + 6 steps, 200 x 200 x 0.5 m) mark cells whose centre lies in a
   valid box: vehicles (incl. motorcycles, bicycles, emergency vehicles) in the UniAD grid, vehicles and
   pedestrians in the ST-P3/VAD grid; static objects only in the box check.

Files: cached_nuscenes_info.pkl, split.json {train, val, val_all (= val), test?}, train.json,
val.json, test.json (JSONL with "token" and "messages"), gt/ and gt_test/ (eval_share layout, RAW
flips of ``loaders.py``, plus object_boxes.pkl).
"""
from __future__ import annotations

import argparse
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .collision import _START, GRID, RESOLUTION, ego_boxes, footprint_cells, rectangles_overlap
from .layout import gt_dir, info_file, split_file, splits_file
from .loaders import GroundTruth, write_json, write_jsonl, write_pickle
from .prompt import render_messages

DT = 0.05
_T = np.arange(-40, 61) * DT  # (101,) time grid, t = 0 at index 40
_I0 = 40
_HIS_IDX = np.arange(0, 41, 10)  # t = -2 ... 0
_FUT_IDX = np.arange(40, 101, 10)  # t = 0 ... 3

MANOEUVRES = ("stand", "stop", "cruise", "lane_left", "lane_right", "turn_left", "turn_right")
_MANOEUVRE_P = (0.14, 0.08, 0.52, 0.04, 0.04, 0.09, 0.09)

# class -> (printed-name source, (w, l, h) mean, std, grid: 0 none, 1 vehicle, 2 pedestrian)
CLASSES = {
    "car": ("car", (1.95, 4.62, 1.73), (0.15, 0.40, 0.20), 1),
    "truck": ("truck", (2.50, 6.90, 2.90), (0.30, 1.50, 0.50), 1),
    "bus": ("bus", (2.95, 11.2, 3.50), (0.15, 1.20, 0.30), 1),
    "trailer": ("trailer", (2.90, 12.3, 3.90), (0.20, 1.50, 0.30), 1),
    "construction_vehicle": ("construction_vehicle", (2.80, 6.40, 3.20), (0.40, 1.20, 0.50), 1),
    "police": ("vehicle.emergency.police", (2.00, 5.00, 1.80), (0.10, 0.30, 0.20), 1),
    "ambulance": ("vehicle.emergency.ambulance", (2.30, 6.20, 2.60), (0.10, 0.40, 0.20), 1),
    "motorcycle": ("motorcycle", (0.77, 2.11, 1.47), (0.10, 0.20, 0.10), 1),
    "bicycle": ("bicycle", (0.60, 1.70, 1.28), (0.10, 0.15, 0.10), 1),
    "pedestrian": ("pedestrian", (0.67, 0.73, 1.77), (0.10, 0.10, 0.10), 2),
    "stroller": ("human.pedestrian.stroller", (0.60, 0.95, 1.10), (0.05, 0.10, 0.10), 2),
    "wheelchair": ("human.pedestrian.wheelchair", (0.70, 1.10, 1.30), (0.05, 0.10, 0.10), 2),
    "personal_mobility": ("human.pedestrian.personal_mobility", (0.60, 1.20, 1.70), (0.05, 0.10, 0.10), 2),
    "animal": ("animal", (0.35, 0.80, 0.50), (0.10, 0.20, 0.10), 0),
    "barrier": ("barrier", (2.50, 0.50, 0.98), (0.40, 0.10, 0.10), 0),
    "traffic_cone": ("traffic_cone", (0.41, 0.41, 1.07), (0.05, 0.05, 0.10), 0),
    "debris": ("movable_object.debris", (0.90, 0.90, 0.40), (0.30, 0.30, 0.10), 0),
    "pushable_pullable": ("movable_object.pushable_pullable", (0.60, 0.70, 1.00), (0.10, 0.10, 0.10), 0),
    "bicycle_rack": ("static_object.bicycle_rack", (2.50, 1.00, 1.10), (0.50, 0.20, 0.10), 0),
}
_CLASS_NAMES = list(CLASSES)
ROLES = ("lead", "lane", "oncoming", "parked", "walk", "cross", "cyclist", "static")
_ROLE_P = (0.0, 0.22, 0.14, 0.16, 0.18, 0.05, 0.05, 0.20)
_ROLE_CLASSES = {
    "lead": {"car": 0.80, "truck": 0.10, "bus": 0.04, "construction_vehicle": 0.02, "motorcycle": 0.03, "police": 0.01},
    "lane": {"car": 0.76, "truck": 0.10, "bus": 0.04, "trailer": 0.02, "construction_vehicle": 0.02,
             "motorcycle": 0.04, "police": 0.01, "ambulance": 0.01},
    "oncoming": {"car": 0.80, "truck": 0.10, "bus": 0.05, "trailer": 0.02, "motorcycle": 0.03},
    "parked": {"car": 0.85, "truck": 0.10, "trailer": 0.05},
    "walk": {"pedestrian": 0.93, "stroller": 0.02, "wheelchair": 0.01, "personal_mobility": 0.02, "animal": 0.02},
    "cross": {"pedestrian": 0.97, "stroller": 0.01, "personal_mobility": 0.02},
    "cyclist": {"bicycle": 0.7, "motorcycle": 0.3},
    "static": {"barrier": 0.45, "traffic_cone": 0.40, "debris": 0.05, "pushable_pullable": 0.06, "bicycle_rack": 0.04},
}


@dataclass
class Frames:
    """In-memory synthetic frames (before the files are written)."""

    tokens: list
    records: dict  # token -> record (cached_nuscenes_info.pkl fields)
    fut: np.ndarray  # (F, 6, 2) float32 GT future
    boxes: np.ndarray  # (F, 7, M, 5) float32 object boxes at t = 0 ... 3 s
    valid: np.ndarray  # (F, 7, M) bool
    grid_class: np.ndarray  # (F, M) int8: 0 none, 1 vehicle, 2 pedestrian


def _cumtrapz(y: np.ndarray, i0: int = _I0) -> np.ndarray:
    """Cumulative trapezoid along the last axis, zero at t = 0 (index ``i0``)."""
    c = np.concatenate([np.zeros(y.shape[:-1] + (1,)), np.cumsum(0.5 * (y[..., 1:] + y[..., :-1]) * DT, -1)], -1)
    return c - c[..., i0 : i0 + 1]


def _ego(rng, f: int, grid: np.ndarray = _T, i0: int = _I0):
    """Ego motion on the time grid ``grid`` (step DT, t = 0 at ``i0``); the draws do not depend on the grid."""
    kind = rng.choice(len(MANOEUVRES), size=f, p=_MANOEUVRE_P)
    is_ = {m: kind == i for i, m in enumerate(MANOEUVRES)}
    v0 = rng.uniform(1.5, 16.0, f)
    v0 = np.where(is_["stop"], rng.uniform(2.0, 9.0, f), v0)
    v0 = np.where(is_["turn_left"] | is_["turn_right"], rng.uniform(1.5, 8.0, f), v0)
    v0 = np.where(is_["lane_left"] | is_["lane_right"], rng.uniform(4.0, 14.0, f), v0)
    a_h = rng.normal(0.0, 0.5, f)
    a_f = rng.normal(0.0, 0.7, f)
    a_f = np.where(is_["stop"], -v0 / rng.uniform(1.2, 3.4, f), a_f)
    a_h = np.where(is_["stop"], rng.normal(-0.5, 0.5, f), a_h)
    pull_away = is_["stand"] & (rng.random(f) < 0.25)
    v0 = np.where(is_["stand"], np.where(pull_away, rng.uniform(0.0, 0.3, f), 0.0), v0)
    a_h = np.where(is_["stand"], 0.0, a_h)
    a_f = np.where(is_["stand"], np.where(pull_away, rng.uniform(0.5, 2.5, f), 0.0), a_f)
    wide = rng.random(f) < 0.12
    a_f = np.where(wide, rng.uniform(-4.0, 3.0, f), a_f)
    t = grid[None]
    v = np.where(t <= 0, v0[:, None] + a_h[:, None] * t, v0[:, None] + a_f[:, None] * t)
    v = np.clip(v, 0.0, 20.0)  # (F, 101)
    s = _cumtrapz(v, i0)  # arc length, 0 at t = 0

    kappa = rng.normal(0.0, 0.0015, f)[:, None] + 0 * s  # (F, 101)
    turn = is_["turn_left"] | is_["turn_right"]
    sign = np.where(is_["turn_left"] | is_["lane_left"], 1.0, -1.0)[:, None]
    radius = rng.uniform(7.0, 25.0, f)[:, None]
    arc = rng.uniform(0.9, 1.75, f)[:, None] * radius
    s_turn = rng.uniform(-0.5, 0.4, f)[:, None] * arc + rng.uniform(0.0, 6.0, f)[:, None]
    # 15% of turns brake to a stop mid-turn (yielding): tight radius, turn already under way
    yield_stop = turn & (rng.random(f) < 0.15)
    v_stop = np.where(yield_stop, v0, 0.0)[:, None]
    radius = np.where(yield_stop[:, None], rng.uniform(6.0, 10.0, f)[:, None], radius)
    s_turn = np.where(yield_stop[:, None], rng.uniform(-4.0, 0.0, f)[:, None], s_turn)
    stop_rate = v_stop / rng.uniform(1.5, 2.9, f)[:, None]
    v = np.where(yield_stop[:, None] & (t > 0), np.clip(v0[:, None] - stop_rate * t, 0.0, 20.0), v)
    a_f = np.where(yield_stop, -stop_rate[:, 0], a_f)
    s = _cumtrapz(v, i0)
    in_turn = turn[:, None] & (s >= s_turn) & (s < s_turn + arc)
    kappa = np.where(in_turn, sign / radius, kappa)
    lane = is_["lane_left"] | is_["lane_right"]
    shift = rng.uniform(2.6, 3.8, f)[:, None]
    length = np.clip(v0 * rng.uniform(2.5, 4.5, f), 12.0, 60.0)[:, None]
    s_lane = rng.uniform(-0.3, 0.2, f)[:, None] * length
    u = (s - s_lane) / length
    pulse = sign * 2 * np.pi * shift / length**2 * np.sin(2 * np.pi * u)
    kappa = np.where(lane[:, None] & (u >= 0) & (u < 1), pulse, kappa)

    theta = _cumtrapz(kappa * v, i0)  # heading, 0 at t = 0, positive = left
    x = _cumtrapz(-np.sin(theta) * v, i0)
    y = _cumtrapz(np.cos(theta) * v, i0)
    pos = np.stack([x, y], -1)  # (F, len(grid), 2)
    return pos, v, s, kappa, a_f, a_h


def _objects(rng, f: int, m: int, v0, s_ego, times=None, *, return_role: bool = False):
    """Object slots (F, M): class, role, box at t = 0 and true (unmasked) positions at ``times``.

    ``times`` defaults to t = 0, 0.5, ..., 3 s; ``s_ego`` is the ego's arc length at those times (the
    lead copies it). The draws do not depend on ``times``.
    """
    density = rng.choice([6.0, 14.0, 26.0], size=f, p=[0.3, 0.45, 0.25])
    count = np.minimum(rng.poisson(density), m)
    active = np.arange(m)[None] < count[:, None]
    role = rng.choice(len(ROLES), size=(f, m), p=_ROLE_P)
    role[:, 0] = np.where(rng.random(f) < 0.55, 0, role[:, 0])
    cls = np.zeros((f, m), int)
    for r, name in enumerate(ROLES):
        names = list(_ROLE_CLASSES[name])
        pick = rng.choice(len(names), size=(f, m), p=list(_ROLE_CLASSES[name].values()))
        idx = np.array([_CLASS_NAMES.index(n) for n in names])[pick]
        cls = np.where(role == r, idx, cls)
    mean = np.array([CLASSES[c][1] for c in _CLASS_NAMES])[cls]  # (F, M, 3)
    std = np.array([CLASSES[c][2] for c in _CLASS_NAMES])[cls]
    wlh = np.maximum(mean + std * rng.normal(size=(f, m, 3)), 0.3 * mean)

    R = {name: role == i for i, name in enumerate(ROLES)}
    def uni(lo, hi):
        return rng.uniform(lo, hi, (f, m))

    side = np.where(rng.random((f, m)) < 0.65, 1.0, -1.0)
    x = np.zeros((f, m))
    y = uni(-30.0, 42.0)
    yaw = rng.normal(0.0, 0.03, (f, m))
    speed = np.zeros((f, m))
    lane_x = rng.choice([-3.5, 0.0, 3.5], size=(f, m), p=[0.4, 0.3, 0.3])
    x = np.where(R["lane"], lane_x + rng.normal(0, 0.25, (f, m)), x)
    speed = np.where(R["lane"], np.maximum(0.0, v0[:, None] + rng.normal(0, 2.5, (f, m))), speed)
    x = np.where(R["oncoming"], rng.choice([-7.0, -10.5], size=(f, m)) + rng.normal(0, 0.25, (f, m)), x)
    yaw = np.where(R["oncoming"], np.pi + yaw, yaw)
    speed = np.where(R["oncoming"], uni(0.0, 14.0) * (rng.random((f, m)) < 0.85), speed)
    x = np.where(R["parked"], side * uni(5.6, 6.6), x)
    yaw = np.where(R["parked"] & (rng.random((f, m)) < 0.3), np.pi + yaw, yaw)
    x = np.where(R["walk"], side * uni(7.5, 12.0), x)
    yaw = np.where(R["walk"] & (rng.random((f, m)) < 0.5), np.pi + yaw, yaw)
    speed = np.where(R["walk"], uni(0.8, 1.7) * (rng.random((f, m)) < 0.8), speed)
    x = np.where(R["cross"], uni(-9.0, 9.0), x)
    y = np.where(R["cross"], uni(3.0, 35.0), y)
    yaw = np.where(R["cross"], np.where(rng.random((f, m)) < 0.5, np.pi / 2, -np.pi / 2) + yaw, yaw)
    speed = np.where(R["cross"], uni(0.9, 1.6), speed)
    x = np.where(R["cyclist"], uni(4.2, 5.2), x)
    speed = np.where(R["cyclist"], uni(2.5, 6.0), speed)
    x = np.where(R["static"], np.where(rng.random((f, m)) < 0.7, side * uni(5.3, 6.8), uni(2.0, 5.0)), x)
    y = np.where(R["static"], uni(-20.0, 40.0), y)
    yaw = np.where(R["static"], np.where(cls == _CLASS_NAMES.index("barrier"), np.pi / 2 + yaw, uni(0, np.pi)), yaw)
    # lead: ego lane, speed-dependent headway; copies the ego's travelled distance
    lead = R["lead"]
    x = np.where(lead, rng.normal(0.0, 0.3, (f, m)), x)
    y = np.where(lead, 2.04 + wlh[..., 1] / 2 + 2.0 + v0[:, None] * uni(0.6, 2.0) + uni(0.0, 1.5), y)
    yaw = np.where(lead, rng.normal(0.0, 0.02, (f, m)), yaw)

    t = np.arange(7) * 0.5 if times is None else np.asarray(times, np.float64)  # (7,) by default
    dist = speed[..., None] * t  # (F, M, 7) distance along the heading
    dist = np.where(lead[..., None], s_ego[:, None, :] * uni(0.85, 1.15)[..., None], dist)
    heading = np.stack([-np.sin(yaw), np.cos(yaw)], -1)  # (F, M, 2)
    pos = np.stack([x, y], -1)[:, :, None] + dist[..., None] * heading[:, :, None]  # (F, M, T, 2)
    return (active, cls, wlh, yaw, pos, role) if return_role else (active, cls, wlh, yaw, pos)


def generate_frames(num: int, seed: int, *, max_objects: int = 32) -> Frames:
    """Draw ``num`` frames (module docstring) without writing files."""
    if num < 0 or max_objects < 1:
        raise ValueError(f"num must be >= 0 and max_objects >= 1, got {num}, {max_objects}")
    rng = np.random.default_rng([seed, 2026])
    f, m = num, max_objects
    raw = rng.bytes(16 * f).hex()
    tokens = [raw[32 * i : 32 * (i + 1)] for i in range(f)]
    if len(set(tokens)) != f:
        raise RuntimeError("token collision")  # 128-bit tokens: cannot happen in practice
    pos, v, s, kappa, a_f, a_h = _ego(rng, f)
    his = pos[:, _HIS_IDX].astype(np.float32)  # (F, 5, 2)
    fut = pos[:, _FUT_IDX].astype(np.float32)  # (F, 7, 2)
    # a plan leaving the 2 m corridor but ending at exactly x = 0 has no meta action: nudge it
    bad = np.any(np.abs(fut[:, :, 0]) >= 2.0, 1) & (fut[:, -1, 0] == 0)
    fut[bad, -1, 0] = np.float32(0.01)
    v0 = v[:, _I0]
    active, cls, wlh, yaw, opos = _objects(rng, f, m, v0, s[:, _FUT_IDX])

    # ---- remove objects that would collide with the GT ego (box and occupancy) or overlap others
    ego_t = np.concatenate([np.zeros((f, 1, 2)), fut[:, 1:].astype(np.float64)], 1)  # (F, 7, 2)
    eb = np.concatenate([ego_boxes(np.zeros((f, 1, 2))), ego_boxes(fut[:, 1:])], 1)  # (F, 7, 5)
    r, c = footprint_cells(ego_t)  # (F, 7, 32)
    # the footprint's cells as one axis-aligned rectangle of cell squares
    y_lo, y_hi = r.min(-1) * RESOLUTION + _START - 0.25, r.max(-1) * RESOLUTION + _START + 0.25
    nx_lo, nx_hi = c.min(-1) * RESOLUTION + _START - 0.25, c.max(-1) * RESOLUTION + _START + 0.25
    foot = np.stack([-(nx_lo + nx_hi) / 2, (y_lo + y_hi) / 2, nx_hi - nx_lo, y_hi - y_lo, 0 * y_lo], -1)
    sizes = np.broadcast_to(wlh[:, :, None, :2], (f, m, 7, 2))
    obox = np.concatenate([opos, sizes, np.broadcast_to(yaw[:, :, None, None], (f, m, 7, 1))], -1)  # (F, M, 7, 5)
    fa, ma = np.nonzero(active)  # only the drawn objects are tested
    hit = rectangles_overlap(obox[fa, ma], eb[fa], 0.1) | rectangles_overlap(obox[fa, ma], foot[fa], 0.1)  # (K, 7)
    keep = np.zeros((f, m), bool)
    keep[fa, ma] = ~hit.any(-1)
    ii, jj = np.tril_indices(m, -1)  # pairs j < i
    pf, pp = np.nonzero(keep[:, ii] & keep[:, jj])
    clash = rectangles_overlap(obox[pf, ii[pp], 0], obox[pf, jj[pp], 0], 0.05)
    keep[pf[clash], ii[pp][clash]] = False  # the later object of an overlapping pair goes

    # ---- masks: 5% lose a tail, 2% the whole future
    u = rng.random((f, m))
    start = np.where(u < 0.02, 0, np.where(u < 0.07, rng.integers(1, 6, (f, m)), 6))
    fmask = np.arange(6)[None, None] < start[..., None]  # (F, M, 6)
    offsets = np.diff(opos, axis=2) * fmask[..., None]  # (F, M, 6, 2)

    lcf = np.zeros((f, 9))
    noise = rng.normal(0.0, 1.0, (f, 4)) * np.array([0.02, 0.02, 0.05, 0.05]) * np.where(v0 > 0, 1.0, 0.5)[:, None]
    lcf[:, 0] = noise[:, 0]
    lcf[:, 1] = v0 + noise[:, 1]
    lcf[:, 2] = np.where((v0 > 0) | (a_f > 0), a_f, 0.0) + noise[:, 2]
    lcf[:, 3] = v0**2 * kappa[:, _I0] + noise[:, 3]
    lcf[:, 4] = v0 * kappa[:, _I0]
    lcf[:, 5], lcf[:, 6], lcf[:, 7], lcf[:, 8] = 4.084, 1.85, v0, kappa[:, _I0]
    final_x = fut[:, -1, 0]
    cmd = np.zeros((f, 3), np.float32)
    cmd[np.arange(f), np.where(final_x >= 2.0, 0, np.where(final_x <= -2.0, 1, 2))] = 1

    z = rng.normal(-0.9, 0.3, (f, m))
    records = {}
    out_boxes = np.zeros((f, 7, m, 5), np.float32)
    out_valid = np.zeros((f, 7, m), bool)
    out_class = np.zeros((f, m), np.int8)
    grid_of = np.array([CLASSES[cn][3] for cn in _CLASS_NAMES])
    for i, tok in enumerate(tokens):
        k = np.nonzero(keep[i])[0]
        n = k.size
        gt_boxes = np.zeros((n, 7), np.float32)
        gt_boxes[:, :2] = opos[i, k, 0]
        gt_boxes[:, 2] = z[i, k] + wlh[i, k, 2] / 2
        gt_boxes[:, 3:6] = wlh[i, k]
        gt_boxes[:, 6] = yaw[i, k]
        records[tok] = {
            "gt_boxes": gt_boxes,
            "gt_names": np.array([CLASSES[_CLASS_NAMES[j]][0] for j in cls[i, k]], dtype="<U40"),
            "gt_agent_fut_trajs": offsets[i, k].reshape(n, 12).astype(np.float32),
            "gt_agent_fut_masks": fmask[i, k].astype(np.float32),
            "gt_ego_his_trajs": his[i],
            "gt_ego_his_diff": np.diff(his[i], axis=0),
            "gt_ego_fut_trajs": fut[i],
            "gt_ego_fut_diff": np.diff(fut[i], axis=0),
            "gt_ego_fut_cmd": cmd[i],
            "gt_ego_lcf_feat": lcf[i].astype(np.float32),
        }
        out_boxes[i, :, :n] = obox[i, k].transpose(1, 0, 2)
        out_valid[i, 0, :n] = True
        out_valid[i, 1:, :n] = fmask[i, k].T
        out_class[i, :n] = grid_of[cls[i, k]]
    return Frames(tokens, records, fut[:, 1:].copy(), out_boxes, out_valid, out_class)


EPISODE_DT = 0.1  # s, the time step of an episode's arrays (and of the closed-loop simulation)
EPISODE_HALF = 5  # EPISODE_DT steps per 0.5 s (the waypoint spacing; closed_loop uses it too)
ANNOTATION_RANGE = 51.2  # m: a frame record holds the objects centred within +-51.2 m of the ego (x and y);
# its prompt prints those of them within prompt.PERCEPTION_RANGE (20 m) and not behind
ROAD_TILE = 72.0  # m of road per draw of the object model (its window, y in -30 ... 42 m)
EPISODE_MAX_SPEED = 20.0  # m/s, the ego's speed cap (``_ego``): sizes how far the road is populated
_EP_I0 = 20  # index of t = 0 (the arrays start at t = -2 s)


@dataclass
class Episode:
    """One closed-loop episode in a global frame: the ego frame of t = 0 (x right, y forward, yaw 0 =
    facing +y, positive yaw = left, the heading vector is (-sin yaw, cos yaw)).

    Arrays are sampled every ``dt`` (0.1 s) on ``t`` = -2 s ... duration + 3 s; index ``i0`` is t = 0.
    Objects are non-reactive: they replay their motion whatever the ego does.
    """

    token: str
    manoeuvre: str
    duration: float  # s simulated (the arrays cover 3 s more, for the last prompt's future)
    t: np.ndarray  # (S,) times
    ego_xy: np.ndarray  # (S, 2) expert positions
    ego_yaw: np.ndarray  # (S,) expert heading
    ego_speed: np.ndarray  # (S,) expert speed, m/s
    names: np.ndarray  # (M,) nuScenes class names as the records print them
    obj_wlh: np.ndarray  # (M, 3) box size
    obj_z: np.ndarray  # (M,) box centre height
    obj_yaw: np.ndarray  # (M,) heading (constant: objects move along it)
    obj_xy: np.ndarray  # (M, S, 2) box centres
    obj_valid: np.ndarray  # (M, S) bool: the object is annotated at that step
    obj_tile: np.ndarray | None = None  # (M,) int: 0 drawn around the ego at t = 0, j: the road tile j
    dt: float = EPISODE_DT
    i0: int = _EP_I0

    @property
    def num_steps(self) -> int:
        """Simulated steps after t = 0 (the simulation covers indices i0 ... i0 + num_steps)."""
        return int(round(self.duration / self.dt))


def generate_episodes(num: int, seed: int, *, duration: float = 8.0, max_objects: int = 32,
                      margin: float = 0.25, road_tiles: bool = True) -> list[Episode]:
    """``num`` closed-loop episodes of ``duration`` s from the frames' generative model.

    The ego's manoeuvre mix, speed and curvature model and the objects' placement and motion are
    those of ``generate_frames`` (module docstring), drawn over t = -2 ... duration + 3 s on the same
    0.05 s integration grid, then sampled every 0.1 s. A separate random stream (``seed``) is used, so
    the frame datasets are unaffected. Objects whose box overlaps (by ``margin`` m) the expert's
    oriented ego box (centre 0.5 m ahead of the position) at any step of [0, duration], or an earlier
    object at t = 0, are removed, so the expert never collides. 5% of the objects stop being
    annotated at a random time and 2% within the first second (validity is a prefix in time).

    ``road_tiles``: the t = 0 draw covers the frame model's window (about -30 ... 42 m along the road);
    the ego drives out of it in seconds. With road tiles the rest of the road is populated too, as a
    log's would be: more independent draws of the same object model (roles, classes, placement,
    speeds), ``ROAD_TILE`` (72 m) of road each, laid along the expert route (one behind, and ahead as
    far as the ego can drive in ``duration`` at 20 m/s plus ``ANNOTATION_RANGE``), all at t = 0 and
    moving from there; none holds a second lead vehicle, none lies within ``ANNOTATION_RANGE`` of the ego
    at t = 0. So agents enter the frame records later (parked cars and pedestrians ahead, traffic that
    overtakes from behind, oncoming traffic, crossers) and leave them. They are drawn after everything
    else, so the objects at t = 0, and the first frames, are those of ``road_tiles=False``
    (``Episode.obj_tile`` is 0 for them).
    """
    if num < 0 or max_objects < 1 or duration <= 0:
        raise ValueError(f"num >= 0, max_objects >= 1 and duration > 0 required, got {num}, {max_objects}, {duration}")
    if abs(duration / EPISODE_DT - round(duration / EPISODE_DT)) > 1e-9:
        raise ValueError(f"duration must be a multiple of {EPISODE_DT} s, got {duration}")
    rng = np.random.default_rng([seed, 2026, 8])
    f, m = num, max_objects
    raw = rng.bytes(16 * f).hex()
    tokens = [raw[32 * i : 32 * (i + 1)] for i in range(f)]
    n_after = 2 * int(round((duration + 3.0) / EPISODE_DT))  # 0.05 s steps after t = 0
    grid = np.arange(-_I0, n_after + 1) * DT
    pos, v, s, kappa, a_f, a_h = _ego(rng, f, grid, _I0)
    kind = _manoeuvre_of(kappa, v, a_f)
    theta = _cumtrapz(kappa * v, _I0)
    sub = np.arange(0, grid.size, 2)  # every 0.1 s; t = 0 at index 20
    t = grid[sub]
    xy, yaw_e, speed = pos[:, sub], theta[:, sub], v[:, sub]
    active, cls, wlh, yaw, opos = _objects(rng, f, m, v[:, _I0], s[:, sub], t)  # opos (F, M, S, 2)

    n_sim = int(round(duration / EPISODE_DT))
    steps = np.arange(_EP_I0, _EP_I0 + n_sim + 1)
    heading = np.stack([-np.sin(yaw_e[:, steps]), np.cos(yaw_e[:, steps])], -1)  # (F, K, 2)
    ctr = xy[:, steps] + 0.5 * heading
    eb = np.concatenate([ctr, np.full(ctr.shape[:2] + (1,), 1.85), np.full(ctr.shape[:2] + (1,), 4.084),
                         yaw_e[:, steps, None]], -1)  # (F, K, 5)
    sizes = np.broadcast_to(wlh[:, :, None, :2], (f, m, steps.size, 2))
    obox = np.concatenate([opos[:, :, steps], sizes, np.broadcast_to(yaw[:, :, None, None], (f, m, steps.size, 1))], -1)
    fa, ma = np.nonzero(active)
    hit = rectangles_overlap(obox[fa, ma], eb[fa], margin)  # (K_active, steps)
    keep = np.zeros((f, m), bool)
    keep[fa, ma] = ~hit.any(-1)
    ii, jj = np.tril_indices(m, -1)
    pf, pp = np.nonzero(keep[:, ii] & keep[:, jj])
    clash = rectangles_overlap(obox[pf, ii[pp], 0], obox[pf, jj[pp], 0], 0.05)
    keep[pf[clash], ii[pp][clash]] = False

    u = rng.random((f, m))
    t_end = np.where(u < 0.02, rng.uniform(0.0, 1.0, (f, m)),
                     np.where(u < 0.07, rng.uniform(0.0, duration + 3.0, (f, m)), np.inf))
    valid = t[None, None, :] <= t_end[..., None] + 1e-9  # (F, M, S)
    z = rng.normal(-0.9, 0.3, (f, m))
    tile = np.zeros((f, m), np.int64)
    if road_tiles:  # drawn after everything above, so the objects of t = 0 are those of road_tiles=False
        cls, wlh, yaw, opos, keep, valid, z, tile = _road_tiles(
            rng, (cls, wlh, yaw, opos, keep, valid, z, tile), v[:, _I0], t, xy, yaw_e, s[:, sub], eb, steps,
            duration=duration, margin=margin)
    out = []
    for i, tok in enumerate(tokens):
        k = np.nonzero(keep[i])[0]
        out.append(Episode(
            token=tok, manoeuvre=MANOEUVRES[kind[i]], duration=float(duration), t=t.copy(),
            ego_xy=xy[i].copy(), ego_yaw=yaw_e[i].copy(), ego_speed=speed[i].copy(),
            names=np.array([CLASSES[_CLASS_NAMES[j]][0] for j in cls[i, k]], dtype="<U40"),
            obj_wlh=wlh[i, k].copy(), obj_z=z[i, k] + wlh[i, k, 2] / 2, obj_yaw=yaw[i, k].copy(),
            obj_xy=opos[i, k].copy(), obj_valid=valid[i, k].copy(), obj_tile=tile[i, k].copy()))
    return out


def _route_pose(xy: np.ndarray, yaw: np.ndarray, s: np.ndarray, target: np.ndarray):
    """Pose (F, 2), (F,) at arc length ``target`` (F,) along the route sampled as xy (F, S, 2), yaw (F, S),
    arc length s (F, S, non-decreasing); beyond either end, straight on along the end's heading."""
    f, n = s.shape
    rows = np.arange(f)
    k = np.clip((s < target[:, None]).sum(-1), 1, n - 1)  # s[k-1] < target <= s[k] inside the route
    ds = s[rows, k] - s[rows, k - 1]
    with np.errstate(divide="ignore", invalid="ignore"):
        w = np.clip(np.where(ds > 0, (target - s[rows, k - 1]) / ds, 0.0), 0.0, 1.0)
    p = xy[rows, k - 1] + w[:, None] * (xy[rows, k] - xy[rows, k - 1])
    th = yaw[rows, k - 1] + w * (yaw[rows, k] - yaw[rows, k - 1])
    for end, beyond in ((0, target < s[:, 0]), (n - 1, target > s[:, -1])):
        th = np.where(beyond, yaw[:, end], th)
        head = np.stack([-np.sin(yaw[:, end]), np.cos(yaw[:, end])], -1)
        p = np.where(beyond[:, None], xy[:, end] + (target - s[:, end])[:, None] * head, p)
    return p, th


def _road_tiles(rng, base, v0, t, xy, yaw_e, s_route, eb, steps, *, duration, margin):
    """More objects along the road: ``base`` (the t = 0 draw: cls, wlh, yaw, pos, keep, valid, z, tile)
    extended by independent draws of ``_objects`` (the same role, class, placement and motion model,
    same ego speed v0) in the frames of the expert route at arc length ``ROAD_TILE`` x j, j = -1 and
    1 ... J (straight on past the route's ends), placed at t = 0 and moving from there. No tile has a
    lead vehicle (the episode's lead is the t = 0 draw's). A tile object is dropped when it lies within
    ``ANNOTATION_RANGE`` of the ego at t = 0 (the t = 0 draw stands for the world there), overlaps the
    expert's box at a simulated step (by ``margin``), or overlaps at t = 0 an earlier object (the t = 0
    draw's first, then the tiles' in order); annotation drop-outs as in the t = 0 draw."""
    f, m = base[4].shape
    n_ahead = int(np.ceil((EPISODE_MAX_SPEED * duration + ANNOTATION_RANGE) / ROAD_TILE))
    parts = [base]
    for j in [-1, *range(1, n_ahead + 1)]:
        active, cls, wlh, yaw, opos, role = _objects(rng, f, m, v0, np.zeros((f, t.size)), t, return_role=True)
        u = rng.random((f, m))
        t_end = np.where(u < 0.02, rng.uniform(0.0, 1.0, (f, m)),
                         np.where(u < 0.07, rng.uniform(0.0, duration + 3.0, (f, m)), np.inf))
        z = rng.normal(-0.9, 0.3, (f, m))
        origin, rot = _route_pose(xy, yaw_e, s_route, np.full(f, ROAD_TILE * j))
        c, sn = np.cos(rot)[:, None, None], np.sin(rot)[:, None, None]
        gpos = np.stack([opos[..., 0] * c - opos[..., 1] * sn, opos[..., 0] * sn + opos[..., 1] * c], -1)
        gpos = gpos + origin[:, None, None]
        keep = active & (role != ROLES.index("lead")) & (np.abs(gpos[:, :, _EP_I0]).max(-1) > ANNOTATION_RANGE)
        parts.append((cls, wlh, yaw + rot[:, None], gpos, keep, t[None, None, :] <= t_end[..., None] + 1e-9, z,
                      np.full((f, m), j)))
    cls, wlh, yaw, pos, keep, valid, z, tile = (np.concatenate(x, 1) for x in zip(*parts))
    box0 = np.concatenate([pos[:, :, _EP_I0], wlh[..., :2], yaw[..., None]], -1)  # (F, M', 5) at t = 0
    fa, ma = np.nonzero(keep & (tile != 0))
    if fa.size:
        ob = np.concatenate([pos[fa, ma][:, steps], np.broadcast_to(wlh[fa, ma, None, :2], (fa.size, steps.size, 2)),
                             np.broadcast_to(yaw[fa, ma, None, None], (fa.size, steps.size, 1))], -1)
        hit = rectangles_overlap(ob, eb[fa], margin).any(-1)
        keep[fa[hit], ma[hit]] = False
    radius = np.hypot(wlh[..., 0], wlh[..., 1]) / 2
    for e in range(f):  # pairs (later tile object, any earlier kept object) closer than their circumradii
        k = np.nonzero(keep[e])[0]
        later = k[tile[e, k] != 0]
        if later.size == 0:
            continue
        b = box0[e]
        d = np.hypot(*(b[later][:, None, :2] - b[k][None, :, :2]).transpose(2, 0, 1))  # (later, kept)
        near = d < radius[e][later][:, None] + radius[e][k][None] + 2 * 1.5 * 0.05  # both grown by the margin
        li, ki = np.nonzero(near & (k[None] < later[:, None]))
        if li.size:
            clash = rectangles_overlap(b[later[li]], b[k[ki]], 0.05)
            keep[e, later[li][clash]] = False
    return cls, wlh, yaw, pos, keep, valid, z, tile


def _manoeuvre_of(kappa, v, a_f) -> np.ndarray:
    """A coarse label of the drawn motion (for reports): index into MANOEUVRES."""
    turn = np.abs(kappa).max(-1) > 1 / 30
    left = (kappa * v).sum(-1) > 0
    lane = (np.abs(kappa).max(-1) > 0.004) & ~turn
    standing = v.max(-1) < 0.5
    stop = (v[:, -1] < 0.05) & ~standing
    k = np.full(kappa.shape[0], MANOEUVRES.index("cruise"))
    k = np.where(lane, np.where(left, 3, 4), k)
    k = np.where(turn, np.where(left, 5, 6), k)
    k = np.where(stop & ~turn & ~lane, 1, k)
    return np.where(standing, 0, k)


def episode_first_frame(ep: Episode) -> dict:
    """The open-loop frame record of the episode at t = 0 (cached_nuscenes_info layout, float32).

    Built directly from the arrays (the global frame is the ego frame of t = 0), with the state
    rules of ``planning_eval.closed_loop`` (velocity (0, v) along the heading; CAN bus =
    (longitudinal acceleration, v * yaw rate); yaw rate and acceleration as backward differences over
    one step; curvature = yaw rate / v, 0 below 0.1 m/s) and no sensor noise.
    """
    i0, h = ep.i0, EPISODE_HALF
    his = ep.ego_xy[i0 - 4 * h : i0 + 1 : h].astype(np.float32)
    fut = ep.ego_xy[i0 : i0 + 6 * h + 1 : h].astype(np.float32)
    yaw_rate = (ep.ego_yaw[i0] - ep.ego_yaw[i0 - 1]) / ep.dt
    acc = (ep.ego_speed[i0] - ep.ego_speed[i0 - 1]) / ep.dt
    return episode_record(ep, i0, his, fut, ep.ego_speed[i0], yaw_rate, acc, lambda p: p, 0.0)


def episode_record(ep: Episode, i: int, his, fut, v, yaw_rate, acc, to_frame, yaw_offset) -> dict:
    """The frame record of step ``i`` (cached_nuscenes_info layout, float32) from the ego's history
    and future (float32, already in the frame: his (5, 2), fut (7, 2), fut[0] the origin), its speed,
    yaw rate and acceleration, and the objects annotated at ``i`` whose centre is then within
    ``ANNOTATION_RANGE`` of the ego in x and y, mapped into the frame by ``to_frame`` (global (..., 2)
    points -> frame points) with headings less ``yaw_offset``. Shared by
    ``episode_first_frame`` and ``planning_eval.closed_loop.frame_record``."""
    h = EPISODE_HALF
    if np.any(np.abs(fut[:, 0]) >= 2.0) and fut[-1, 0] == 0:
        fut[-1, 0] = np.float32(0.01)  # the meta action is undefined there (prompt.py)
    kappa = yaw_rate / v if v > 0.1 else 0.0
    lcf = np.array([0.0, v, acc, v * yaw_rate, yaw_rate, 4.084, 1.85, v, kappa], np.float32)
    cmd = np.zeros(3, np.float32)
    cmd[0 if fut[-1, 0] >= 2.0 else 1 if fut[-1, 0] <= -2.0 else 2] = 1
    k = np.nonzero(ep.obj_valid[:, i])[0]
    pts = to_frame(ep.obj_xy[k, i : i + 6 * h + 1 : h])  # (n, 7, 2)
    seen = np.abs(pts[:, 0]).max(-1) <= ANNOTATION_RANGE  # annotated now: within range of the ego
    k, pts = k[seen], pts[seen]
    n = k.size
    mask = ep.obj_valid[k, i + h : i + 6 * h + 1 : h]  # (n, 6)
    boxes = np.zeros((n, 7), np.float32)
    boxes[:, :2] = pts[:, 0]
    boxes[:, 2] = ep.obj_z[k]
    boxes[:, 3:6] = ep.obj_wlh[k]
    boxes[:, 6] = ep.obj_yaw[k] - yaw_offset
    return {
        "gt_boxes": boxes,
        "gt_names": ep.names[k],
        "gt_agent_fut_trajs": (np.diff(pts, axis=1) * mask[..., None]).reshape(n, 12).astype(np.float32),
        "gt_agent_fut_masks": mask.astype(np.float32),
        "gt_ego_his_trajs": his,
        "gt_ego_his_diff": np.diff(his, axis=0),
        "gt_ego_fut_trajs": fut,
        "gt_ego_fut_diff": np.diff(fut, axis=0),
        "gt_ego_fut_cmd": cmd,
        "gt_ego_lcf_feat": lcf,
    }


_WINDOWS = np.array([3, 5, 7, 9, 13, 17, 25, 35, 51, 75])  # odd window sizes (cells) a box is tested on


def rasterize(frames: Frames, rows=None) -> tuple[np.ndarray, np.ndarray]:
    """Packed internal-layout grids (F,7,200,25) uint8: (vehicle, vehicle + pedestrian).

    A cell is occupied when its centre lies in a valid box (boundary included). Each box is tested
    on the cells of a window around it (odd sizes from a short list, so boxes group into few array
    shapes). The test is a monotone function of the column along a row (exact float64 expressions,
    each rounding monotone), so a box's occupied cells in a row form one run: the runs are written
    a byte at a time (first/last byte masked) instead of a bit at a time.
    """
    rows = np.arange(len(frames.tokens)) if rows is None else np.asarray(rows, dtype=np.intp)
    f = rows.size
    packed = np.zeros((2, f, 7, GRID, GRID // 8), np.uint8)
    boxes, valid, gcls = frames.boxes[rows], frames.valid[rows], frames.grid_class[rows]
    fi, si, mi = np.nonzero(valid & (gcls[:, None, :] > 0))
    b = boxes[fi, si, mi].astype(np.float64)  # (B, 5)
    veh = gcls[fi, mi] == 1
    grid_row0 = (fi * 7 + si) * GRID  # flat index of the box's (frame, step) grid's row 0
    cs, sn = np.abs(np.cos(b[:, 4])), np.abs(np.sin(b[:, 4]))
    n = len(_WINDOWS)
    need_r = 2 * np.ceil((b[:, 2] * sn + b[:, 3] * cs) / 2 / RESOLUTION).astype(int) + 3  # rows: along y
    need_c = 2 * np.ceil((b[:, 2] * cs + b[:, 3] * sn) / 2 / RESOLUTION).astype(int) + 3  # cols: along x
    key = np.searchsorted(_WINDOWS, need_r) * n + np.searchsorted(_WINDOWS, need_c)
    runs = []  # per window shape: (flat grid row, first column, run length, is vehicle)
    for kk in np.unique(key):
        sel = np.nonzero(key == kk)[0]
        kr, kc = _WINDOWS[kk // n], _WINDOWS[kk % n]
        bb = b[sel]
        rc = np.rint((bb[:, 1] - _START) / RESOLUTION).astype(int)
        cc = np.rint((-bb[:, 0] - _START) / RESOLUTION).astype(int)
        rr = rc[:, None, None] + (np.arange(kr) - kr // 2)[None, :, None]  # (B, Kr, 1)
        cl = cc[:, None, None] + (np.arange(kc) - kc // 2)[None, None, :]  # (B, 1, Kc)
        py = rr * RESOLUTION + _START - bb[:, 1, None, None]
        px = -(cl * RESOLUTION + _START) - bb[:, 0, None, None]
        c4, s4 = np.cos(bb[:, 4])[:, None, None], np.sin(bb[:, 4])[:, None, None]
        inside = np.abs(px * c4 + py * s4) <= bb[:, 2, None, None] / 2  # (B, Kr, Kc)
        inside &= np.abs(-px * s4 + py * c4) <= bb[:, 3, None, None] / 2
        inside &= (cl >= 0) & (cl < GRID)
        length = inside.sum(-1)  # (B, Kr)
        ok = (length > 0) & (rr[..., 0] >= 0) & (rr[..., 0] < GRID)
        j, a = np.nonzero(ok)
        first = inside[j, a].argmax(-1) + cc[j] - kc // 2
        runs.append((grid_row0[sel][j] + rr[j, a, 0], first, length[j, a], veh[sel][j]))
    if runs:
        flat_row, first, length, is_veh = (np.concatenate(x) for x in zip(*runs))
        last = first + length - 1
        b0, b1 = first >> 3, last >> 3
        nbytes = b1 - b0 + 1
        run = np.repeat(np.arange(flat_row.size), nbytes)
        byte = np.arange(run.size) - np.repeat(np.cumsum(nbytes) - nbytes, nbytes) + b0[run]  # (R,)
        lo = np.maximum(first[run] - 8 * byte, 0)  # first bit of the run in this byte (0 = MSB)
        hi = np.minimum(last[run] - 8 * byte, 7)
        bits = ((0xFF >> lo) & (0xFF << (7 - hi)) & 0xFF).astype(np.uint8)
        index = flat_row[run] * (GRID // 8) + byte
        np.bitwise_or.at(packed[1].reshape(-1), index, bits)
        v = is_veh[run]
        np.bitwise_or.at(packed[0].reshape(-1), index[v], bits[v])
    return packed[0], packed[1]


def ground_truth(frames: Frames, *, segmentation: bool = True, chunk: int = 256) -> GroundTruth:
    """The frames' evaluation ground truth in the internal layout (no files)."""
    f = len(frames.tokens)
    gt = GroundTruth(tokens=list(frames.tokens), traj=frames.fut.astype(np.float64), mask=np.ones((f, 6, 2)),
                     boxes=frames.boxes[:, 1:].copy(), box_valid=frames.valid[:, 1:].copy())
    if segmentation:
        gt.seg_vehicle = np.zeros((f, 6, GRID, GRID // 8), np.uint8)
        gt.seg_vehicle_pedestrian = np.zeros_like(gt.seg_vehicle)
        for a in range(0, f, chunk):
            veh, vp = rasterize(frames, np.arange(a, min(f, a + chunk)))
            gt.seg_vehicle[a : a + chunk], gt.seg_vehicle_pedestrian[a : a + chunk] = veh[:, 1:], vp[:, 1:]
    return gt


def _write_gt(out: Path, frames: Frames, rows: np.ndarray, chunk: int = 128) -> None:
    toks = [frames.tokens[i] for i in rows]
    write_pickle(out / "gt_traj.pkl", {t: frames.fut[i][None].copy() for t, i in zip(toks, rows)})
    write_pickle(out / "gt_traj_mask.pkl", {t: np.ones((1, 6, 2), np.float32) for t in toks})
    uniad, vad = {}, {}
    for a in range(0, rows.size, chunk):
        part = rows[a : a + chunk]
        veh, vp = rasterize(frames, part)
        veh = np.unpackbits(veh, axis=-1).astype(np.uint8)
        vp = np.unpackbits(vp, axis=-1).astype(np.uint8)
        for j, i in enumerate(part):  # RAW layouts: the loader's flips undo these
            uniad[frames.tokens[i]] = np.ascontiguousarray(np.flip(veh[j], -1))[None]
            vad[frames.tokens[i]] = np.ascontiguousarray(np.flip(vp[j], (-1, -2)))[None]
    write_pickle(out / "planing_gt_segmentation_val", uniad)
    write_pickle(out / "vad_gt_seg.pkl", vad)
    write_pickle(out / "object_boxes.pkl", {
        frames.tokens[i]: {"boxes": frames.boxes[i, 1:].copy(), "valid": frames.valid[i, 1:].copy()} for i in rows})


def write_dataset(out_dir, num_train: int, num_val: int, seed: int, num_test: int = 0, **options) -> dict:
    """Write the GPT-Driver files for a synthetic dataset; returns {split: count}.

    Options are passed to ``generate_frames`` (``max_objects``).
    """
    if min(num_train, num_val, num_test) < 0:
        raise ValueError("num_train, num_val and num_test must be >= 0")
    out = Path(out_dir)
    frames = generate_frames(num_train + num_val + num_test, seed, **options)
    toks = frames.tokens
    split = {"train": toks[:num_train], "val": toks[num_train : num_train + num_val]}
    split["val_all"] = list(split["val"])
    if num_test:
        split["test"] = toks[num_train + num_val :]
    write_pickle(info_file(out), frames.records)
    write_json(splits_file(out), split)
    for name in ("train", "val", "test"):
        if name in split:
            write_jsonl(split_file(out, name),
                        ({"token": t, "messages": render_messages(frames.records[t])} for t in split[name]))
    _write_gt(gt_dir(out, "val"), frames, np.arange(num_train, num_train + num_val))
    if num_test:
        _write_gt(gt_dir(out, "test"), frames, np.arange(num_train + num_val, len(toks)))
    return {k: len(v) for k, v in split.items()}


def main(argv=None) -> None:
    p = argparse.ArgumentParser(prog="python -m planning_eval.synthetic", description=__doc__.split("\n")[0])
    p.add_argument("--out", required=True)
    p.add_argument("--num-train", type=int, required=True)
    p.add_argument("--num-val", type=int, required=True)
    p.add_argument("--num-test", type=int, default=0)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--max-objects", type=int, default=32)
    a = p.parse_args(argv)
    counts = write_dataset(a.out, a.num_train, a.num_val, a.seed, num_test=a.num_test, max_objects=a.max_objects)
    print(f"wrote {a.out}: " + ", ".join(f"{k} {v}" for k, v in counts.items()))


if __name__ == "__main__":
    main()
