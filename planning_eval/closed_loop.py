"""Closed-loop simulation of GPT-Driver planners on synthetic episodes (non-reactive agents).

``simulate(planner, episodes, replan_every=1.0)`` drives every episode (``synthetic.Episode``, from
``synthetic.generate_episodes``) in lockstep and returns a strict-JSON dict of metrics.

1. Ticks. Every ``replan_every`` s (a multiple of 0.1 s) each episode's frame record is built from
   the SIMULATED ego state (``frame_record``): the objects annotated at that time whose centre is
   within ``synthetic.ANNOTATION_RANGE`` (51.2 m in x and y) of the ego, and their positions 0.5 ... 3 s
   later (the "moving to" endpoints) in the current ego frame, masked where the object is no longer
   annotated; the executed ego positions of the last 2 s as history; the state quantities below; the
   expert's positions 0.5 ... 3 s later, in the current ego frame, as the record's future, and the
   mission goal from its final lateral offset (>= 2 m RIGHT, <= -2 m LEFT, else FORWARD). The road is
   populated beyond the t = 0 window (``synthetic.generate_episodes``, road tiles), so objects enter
   and leave the range as the ego drives and as they move; the prompt prints those the GPT-Driver
   filters keep (``prompt.PERCEPTION_RANGE``, 20 m, not behind). The messages are ``[system, user]``
   rendered by ``planning_eval.prompt``; at t = 0 the record equals ``synthetic.episode_first_frame``
   (the open-loop frame), so the prompt is byte-identical.
2. State rules (executed motion, 0.1 s steps): velocity (0, v) in the ego frame (v along the
   heading); CAN bus (longitudinal acceleration, v * yaw rate); yaw rate and longitudinal
   acceleration are backward differences over one step; curvature yaw rate / v (0 below 0.1 m/s).
3. The planner is called once per tick for all episodes: ``planner(messages) -> answers`` (a list of
   ``[system, user]`` message lists -> a list of strings). A planner with ``wants_context = True`` is
   called ``planner(messages, contexts)`` with one ``TickContext`` per episode (the record and the
   expert's float64 future): the oracle baselines use it; a model planner does not need it.
4. Tracker (waypoint following, ``track``): a piecewise-cubic Hermite curve in time per global
   coordinate through 8 knots, the executed position 0.5 s ago, the current position and the 6
   planned waypoints (t = -0.5, 0, 0.5, ..., 3 s), with monotone Fritsch-Carlson slopes
   (``pchip_slopes``): at the current position the executed velocity (the velocity is continuous
   across a re-plan), at the waypoints the mean of the neighbouring secants (exact on
   constant-acceleration motion), each 0 where its secants differ in sign or one is 0 and capped at 3x
   the smaller secant (so a plan never makes the ego overshoot and reverse), the last knot's slope its
   secant. The ego passes every waypoint exactly at its time; heading = direction of the curve's
   tangent (kept while the speed is below 0.2 m/s), speed = the tangent's length. The ego follows the
   plan for ``replan_every`` s. (Harmonic-mean PCHIP slopes, used before, made the speed dip or
   overshoot by up to 0.1 m/s at every knot and jump at every re-plan: +-0.5 m/s^2 swings that the
   comfort metrics read as the planner's.)
5. Fallback: an answer the strict parser rejects is counted; the ego then follows the previous
   plan's remainder (its curve evaluated at the new waypoint times; past the previous plan's end,
   constant velocity along its last slope), or with no previous plan constant velocity along the
   current heading. The fallback counts as the previous plan of the next tick. Never a crash.
6. Metrics per episode (``evaluate``): collisions of the ego box (1.85 x 4.084 m, centre 0.5 m
   ahead of the position, along the heading) with every annotated object box (in range or not) at
   every 0.1 s step, by shapely (``collision.box_collisions``), with the first collision time;
   progress: the arc length of the final position's projection on the expert path over the arc length
   the expert covered (null when the expert covers under 1 m); displacement from the expert at the end
   and its mean over the ticks (t = r, 2r, ..., and the end); the maximum distance to the expert path
   (lateral deviation); comfort (``comfort``, ``COMFORT_BOUNDS``); parse failures. Plus the open-loop
   metrics (``metrics.score``, box-overlap collisions against the first frame's objects) of the tick-0
   answers, which are the open-loop predictions on the episodes' first frames.
7. Comfort: nuPlan's bounds with nuPlan's / NAVSIM's estimators (``comfort``): Savitzky-Golay
   derivatives, 5 samples for the acceleration, yaw rate and yaw acceleration, 15 for both jerks, over
   t = 0 ... duration (the window reaches into the 2 s of history). With a 5-sample jerk window (used
   before) the expert's own motion failed longitudinal jerk in 19% of episodes: the generator's speed
   is piecewise linear, and a step in acceleration read through a 0.4 s window is a jerk of several
   m/s^3. Measured on ``generate_episodes(1000, seed=0)`` (8 s): the expert's own motion is
   comfortable in 92.8% of episodes, replayed closed loop (1 s re-planning) in 88.9% (before these
   estimators and slopes: 79.8% on the first 400). What fails is the generator's motion, outside
   nuPlan's bounds as drawn: turns (25% of left and 31% of right turns fail; the curvature steps
   from 0 to 1/R at a turn's entry, so yaw acceleration exceeds 1.93 rad/s^2 in 4.7% of episodes,
   median excess 0.65, worst 4.4; tight arcs at speed exceed 4.89 m/s^2 lateral in 2.9%, median
   excess 1.6, worst 10.3), hard stops (deceleration below
   -4.05 m/s^2 in 1.3%, worst -6.0; longitudinal jerk above 4.13 m/s^3 in 1.2%, where the stop ends)
   and wide accelerations (above 2.4 m/s^2 in 1.0%). The tracker adds 3.9 points, mostly yaw
   acceleration on turns (4.7% -> 8.0%): 0.5 s waypoints cannot carry a heading profile that sharp.
"""
from __future__ import annotations

import json
import time
from dataclasses import dataclass

import numpy as np

from . import baselines
from .collision import EGO_FORWARD_SHIFT, EGO_LENGTH, EGO_WIDTH, box_collisions
from .loaders import GroundTruth
from .metrics import score
from .parser import parse_trajectory
from .prompt import SYSTEM_MESSAGE, render_assistant_message, render_user_message
from .synthetic import ANNOTATION_RANGE, EPISODE_HALF, Episode, episode_record

KNOT_DT = 0.5
HEADING_MIN_SPEED = 0.2  # m/s: below it the heading is kept
MIN_EXPERT_PROGRESS = 1.0  # m: below it the progress ratio is undefined (null)

# nuPlan's comfort bounds (nuplan-devkit ego_is_comfortable): m/s^2, m/s^3, rad/s, rad/s^2.
COMFORT_BOUNDS = {
    "min_lon_accel": -4.05, "max_lon_accel": 2.40, "max_abs_lat_accel": 4.89, "max_abs_yaw_rate": 0.95,
    "max_abs_yaw_accel": 1.93, "max_abs_lon_jerk": 4.13, "max_abs_jerk": 8.37,
}
# Savitzky-Golay windows (samples at 0.1 s) of the comfort estimators, nuPlan / NAVSIM PDM defaults
ACCEL_WINDOW, YAW_WINDOW, JERK_WINDOW = 5, 5, 15


@dataclass
class TickContext:
    """What an oracle planner may see at a tick (a model planner sees the messages only)."""

    record: dict  # the frame record the prompt was rendered from
    expert_future: np.ndarray  # (6, 2) float64: the expert at t + 0.5 ... 3 s in the current ego frame
    episode: int
    time: float


# ---------------------------------------------------------------- frames

def to_local(p, origin, yaw):
    """Global points (..., 2) into the ego frame at ``origin`` (2,) with heading ``yaw``."""
    d = np.asarray(p, np.float64) - origin
    c, s = np.cos(yaw), np.sin(yaw)
    return np.stack([d[..., 0] * c + d[..., 1] * s, -d[..., 0] * s + d[..., 1] * c], -1)


def to_global(q, origin, yaw):
    q = np.asarray(q, np.float64)
    c, s = np.cos(yaw), np.sin(yaw)
    return np.stack([q[..., 0] * c - q[..., 1] * s + origin[..., 0],
                     q[..., 0] * s + q[..., 1] * c + origin[..., 1]], -1)


def _wrap(a):
    """Angle into [-pi, pi], exact for angles already inside."""
    a = np.asarray(a, np.float64)
    return np.where(a > np.pi, a - 2 * np.pi, np.where(a < -np.pi, a + 2 * np.pi, a))


def frame_record(ep: Episode, xy: np.ndarray, yaw: np.ndarray, speed: np.ndarray, i: int) -> tuple[dict, np.ndarray]:
    """The frame record at step ``i`` from the executed state (module docstring, 1-2), and the
    expert's (6, 2) float64 future in the current ego frame."""
    o, th = xy[i], yaw[i]
    his = to_local(xy[i - 4 * EPISODE_HALF : i + 1 : EPISODE_HALF], o, th).astype(np.float32)
    expert = to_local(ep.ego_xy[i + EPISODE_HALF : i + 6 * EPISODE_HALF + 1 : EPISODE_HALF], o, th)
    fut = np.concatenate([np.zeros((1, 2)), expert]).astype(np.float32)
    yaw_rate = _wrap(yaw[i] - yaw[i - 1]) / ep.dt
    acc = (speed[i] - speed[i - 1]) / ep.dt
    record = episode_record(ep, i, his, fut, speed[i], yaw_rate, acc, lambda p: to_local(p, o, th), th)
    return record, expert


def prompt_messages(record: dict) -> list[dict]:
    """``[system, user]`` of a frame (what a planner is given)."""
    return [{"role": "system", "content": SYSTEM_MESSAGE}, {"role": "user", "content": render_user_message(record)}]


# ---------------------------------------------------------------- planners

def format_answer(traj, precise: bool = True) -> str:
    """An answer the strict parser reads: ``Trajectory:`` and the 6 points (``repr`` floats when
    ``precise``, so the parse is exact; else ``:.2f`` as in GPT-Driver's targets)."""
    traj = np.asarray(traj, np.float64)
    fmt = (lambda v: repr(float(v))) if precise else (lambda v: f"{v:.2f}")
    return "Trajectory:\n[" + ", ".join(f"({fmt(x)},{fmt(y)})" for x, y in traj) + "]"


class ExpertPlanner:
    """Replays the expert: its future in the current ego frame, at full precision (``precise``) or
    as GPT-Driver's rendered target (``render_assistant_message``, ``:.2f``)."""

    wants_context = True

    def __init__(self, precise: bool = True):
        self.precise = precise

    def __call__(self, messages, contexts):
        if self.precise:
            return [format_answer(c.expert_future) for c in contexts]
        return [render_assistant_message(c.record) for c in contexts]


class BaselinePlanner:
    """A ``planning_eval.baselines`` extrapolation of the record's history (e.g. constant velocity)."""

    wants_context = True

    def __init__(self, name: str = "constant_velocity"):
        if name not in baselines.BASELINES:
            raise ValueError(f"baseline must be one of {sorted(baselines.BASELINES)}, got {name!r}")
        self.fn = baselines.BASELINES[name]

    def __call__(self, messages, contexts):
        return [format_answer(self.fn(c.record)) for c in contexts]


def _call_planner(planner, messages, contexts) -> list:
    answers = planner(messages, contexts) if getattr(planner, "wants_context", False) else planner(messages)
    answers = list(answers)
    if len(answers) != len(messages):
        raise ValueError(f"the planner returned {len(answers)} answers for {len(messages)} prompts")
    return answers


# ---------------------------------------------------------------- tracker

def pchip_slopes(knots: np.ndarray, v0: np.ndarray | None = None) -> np.ndarray:
    """(E, K, 2) knots 0.5 s apart -> (E, K, 2) monotone (Fritsch-Carlson) slopes in m/s.

    Interior knots start from the mean of the neighbouring secants (exact on constant-acceleration
    motion) and knot 1 (the plan's t = 0) from the executed velocity ``v0`` (E, 2) when given (so the
    velocity is continuous across a re-plan), else the secant mean too; then, per coordinate, a slope is
    0 where its secants differ in sign or one is 0 (knot 1: where ``v0`` and the next secant do) and is
    capped at 3 x the smaller neighbouring secant, which keeps every piece monotone: a plan never makes
    the ego overshoot and reverse. The last knot's slope is its secant; the first knot's (never
    evaluated: the curve is used from knot 1 on) its secant too.
    """
    d = np.diff(knots, axis=1) / KNOT_DT  # (E, K-1, 2) secants
    a, b = d[:, :-1].copy(), d[:, 1:]
    m = 0.5 * (a + b)
    if v0 is not None:  # knot 1: only its right-hand piece is ever evaluated
        m[:, 0] = a[:, 0] = np.asarray(v0, np.float64)
    same = (a * b > 0) & (m * b > 0)
    cap = 3.0 * np.minimum(np.abs(a), np.abs(b))
    m = np.where(same, np.sign(m) * np.minimum(np.abs(m), cap), 0.0)
    return np.concatenate([d[:, :1], m, d[:, -1:]], axis=1)


def hermite(knots: np.ndarray, slopes: np.ndarray, q: np.ndarray, dt: float):
    """Evaluate at integer steps ``q`` (E,) of ``dt`` after knot 1 (the plan's t = 0).

    Returns positions and derivatives (E, 2). Past the last knot: constant velocity along its slope.
    """
    q = np.asarray(q, np.int64)
    e = np.arange(knots.shape[0])
    last = knots.shape[1] - 1
    span = (last - 1) * EPISODE_HALF
    j = np.minimum(q // EPISODE_HALF, last - 2) + 1  # interval start knot
    u = ((q - (j - 1) * EPISODE_HALF) / EPISODE_HALF)[:, None]
    p0, p1, m0, m1 = knots[e, j], knots[e, j + 1], slopes[e, j], slopes[e, j + 1]
    h = KNOT_DT
    pos = (2 * u**3 - 3 * u**2 + 1) * p0 + (u**3 - 2 * u**2 + u) * h * m0 + (-2 * u**3 + 3 * u**2) * p1 \
        + (u**3 - u**2) * h * m1
    vel = (6 * u**2 - 6 * u) / h * p0 + (3 * u**2 - 4 * u + 1) * m0 + (6 * u - 6 * u**2) / h * p1 \
        + (3 * u**2 - 2 * u) * m1
    beyond = (q > span)[:, None]
    pos = np.where(beyond, knots[:, last] + slopes[:, last] * ((q - span) * dt)[:, None], pos)
    vel = np.where(beyond, slopes[:, last], vel)
    return pos, vel


def track(knots, slopes, n: int, yaw0: np.ndarray, dt: float):
    """Follow the curves for ``n`` steps: (E, n, 2) positions, (E, n) heading and speed."""
    e = knots.shape[0]
    xy, yaw, speed = np.zeros((e, n, 2)), np.zeros((e, n)), np.zeros((e, n))
    last = yaw0
    for k in range(n):
        p, v = hermite(knots, slopes, np.full(e, k + 1), dt)
        sp = np.hypot(v[:, 0], v[:, 1])
        last = np.where(sp >= HEADING_MIN_SPEED, np.arctan2(-v[:, 0], v[:, 1]), last)
        xy[:, k], yaw[:, k], speed[:, k] = p, last, sp
    return xy, yaw, speed


# ---------------------------------------------------------------- the simulation

@dataclass
class ClosedLoopRun:
    """The executed motion and the planner's bookkeeping (arrays over E episodes, S steps)."""

    episodes: list
    replan_every: float
    xy: np.ndarray  # (E, S, 2) executed positions (t < 0: the expert's history)
    yaw: np.ndarray  # (E, S)
    speed: np.ndarray  # (E, S)
    tick_steps: list  # step indices of the ticks
    parse_failures: np.ndarray  # (E,) int
    first_answers: list  # tick-0 answers (the open-loop predictions)
    first_records: list  # tick-0 records (the open-loop frames)
    prompts: list  # prompts[k][e]: messages of tick k (kept only with keep_prompts)
    planner_s: float
    total_s: float


def run_closed_loop(planner, episodes, *, replan_every: float = 1.0, keep_prompts: bool = False) -> ClosedLoopRun:
    """Simulate the episodes in lockstep (module docstring); see ``simulate`` for the metrics."""
    t_start = time.perf_counter()
    episodes = list(episodes)
    if not episodes:
        raise ValueError("no episodes")
    dt, i0, n = episodes[0].dt, episodes[0].i0, episodes[0].num_steps
    if any((ep.dt, ep.i0, ep.num_steps) != (dt, i0, n) for ep in episodes):
        raise ValueError("episodes simulated together must share dt, i0 and duration")
    r = int(round(replan_every / dt))
    if r < 1 or abs(r * dt - replan_every) > 1e-9 or r > 6 * EPISODE_HALF:
        raise ValueError(f"replan_every must be a multiple of {dt} s in (0, 3], got {replan_every}")
    e_n, s_n = len(episodes), i0 + n + 1
    xy, yaw, speed = np.zeros((e_n, s_n, 2)), np.zeros((e_n, s_n)), np.zeros((e_n, s_n))
    for e, ep in enumerate(episodes):
        xy[e, : i0 + 1], yaw[e, : i0 + 1] = ep.ego_xy[: i0 + 1], ep.ego_yaw[: i0 + 1]
        speed[e, : i0 + 1] = ep.ego_speed[: i0 + 1]
    prev_knots = prev_slopes = None
    prev_start = 0
    failures = np.zeros(e_n, np.int64)
    ticks, prompts, first_answers, first_records = [], [], [], []
    planner_s = 0.0
    ee = np.arange(e_n)
    for i in range(i0, i0 + n, r):
        records, contexts, messages = [], [], []
        for e, ep in enumerate(episodes):
            rec, expert = frame_record(ep, xy[e], yaw[e], speed[e], i)
            records.append(rec)
            contexts.append(TickContext(rec, expert, e, float(ep.t[i])))
            messages.append(prompt_messages(rec))
        t0 = time.perf_counter()
        answers = _call_planner(planner, messages, contexts)
        planner_s += time.perf_counter() - t0
        if i == i0:
            first_answers, first_records = list(answers), records
        if keep_prompts:
            prompts.append(messages)
        ticks.append(i)
        way = np.zeros((e_n, 6, 2))  # global waypoints
        for e, a in enumerate(answers):
            plan = parse_trajectory(a) if isinstance(a, str) else None
            if plan is not None:
                way[e] = to_global(plan, xy[e, i], yaw[e, i])
                continue
            failures[e] += 1
            if prev_knots is not None:  # the previous plan's remainder (then its constant velocity)
                steps = i - prev_start + EPISODE_HALF * np.arange(1, 7)
                way[e] = hermite(np.repeat(prev_knots[e : e + 1], 6, 0), np.repeat(prev_slopes[e : e + 1], 6, 0),
                                 steps, dt)[0]
            else:  # constant velocity along the heading
                head = np.array([-np.sin(yaw[e, i]), np.cos(yaw[e, i])])
                way[e] = xy[e, i] + speed[e, i] * KNOT_DT * np.arange(1, 7)[:, None] * head
        knots = np.concatenate([xy[:, i - EPISODE_HALF][:, None], xy[:, i][:, None], way], 1)  # (E, 8, 2)
        v_now = speed[:, i, None] * np.stack([-np.sin(yaw[:, i]), np.cos(yaw[:, i])], -1)  # executed velocity
        slopes = pchip_slopes(knots, v_now)
        m = min(r, i0 + n - i)
        pxy, pyaw, psp = track(knots, slopes, m, yaw[ee, i], dt)
        xy[:, i + 1 : i + 1 + m], yaw[:, i + 1 : i + 1 + m], speed[:, i + 1 : i + 1 + m] = pxy, pyaw, psp
        prev_knots, prev_slopes, prev_start = knots, slopes, i
    return ClosedLoopRun(episodes, replan_every, xy, yaw, speed, ticks, failures, first_answers, first_records,
                         prompts, planner_s, time.perf_counter() - t_start)


# ---------------------------------------------------------------- metrics

def _num(x):
    """A strict-JSON number: float, or None when undefined / not finite."""
    if x is None:
        return None
    x = float(x)
    return x if np.isfinite(x) else None


def project(path: np.ndarray, p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Points (P, 2) onto the polyline (K, 2): arc length of the closest point and the distance."""
    a, b = path[:-1], path[1:]
    seg = b - a
    ln2 = (seg**2).sum(-1)
    w = p[:, None] - a[None]  # (P, K-1, 2)
    with np.errstate(divide="ignore", invalid="ignore"):
        u = np.where(ln2 > 0, (w * seg).sum(-1) / ln2, 0.0)
    u = np.clip(u, 0.0, 1.0)
    closest = a[None] + u[..., None] * seg[None]
    dist = np.hypot(*(p[:, None] - closest).transpose(2, 0, 1))  # (P, K-1)
    k = dist.argmin(-1)
    cum = np.concatenate([[0.0], np.cumsum(np.sqrt(ln2))])
    rows = np.arange(p.shape[0])
    return cum[k] + u[rows, k] * np.sqrt(ln2[k]), dist[rows, k]


def savgol(y: np.ndarray, window: int, poly: int, deriv: int, dt: float) -> np.ndarray:
    """Savitzky-Golay filter along the last axis: the ``deriv``-th derivative of the order-``poly``
    least-squares polynomial over ``window`` samples (odd), as ``scipy.signal.savgol_filter(y, window,
    poly, deriv, delta=dt)`` computes it with its default ``mode='interp'`` (the first and last
    ``window // 2`` points take the polynomial fitted to the first / last ``window`` samples)."""
    y = np.asarray(y, np.float64)
    n = y.shape[-1]
    if window % 2 != 1 or poly >= window or window > n:
        raise ValueError(f"savgol: need an odd window > poly and <= {n} samples, got window {window}, poly {poly}")
    h = window // 2
    k = np.arange(window, dtype=np.float64)
    vander = (k[:, None] - h) ** np.arange(poly + 1)  # (W, P+1) about the window's centre
    fit = np.linalg.pinv(vander)  # (P+1, W): polynomial coefficients from the window's samples
    powers = np.arange(poly + 1)
    fact = np.array([np.prod(np.arange(j - deriv + 1, j + 1)) if j >= deriv else 0.0 for j in powers])

    def weights(pos):  # (len(pos), W): the deriv-th derivative at offsets ``pos`` from the centre
        pos = np.asarray(pos, np.float64)[:, None]
        basis = np.where(powers >= deriv, fact * pos ** np.maximum(powers - deriv, 0), 0.0)  # (Q, P+1)
        return basis @ fit / dt**deriv

    centre = weights([0.0])[0]
    out = np.empty_like(y)
    win = np.lib.stride_tricks.sliding_window_view(y, window, axis=-1)  # (..., n - W + 1, W)
    out[..., h : n - h] = win @ centre
    edge = weights(np.arange(-h, 0))  # the first h points, from the first window
    out[..., :h] = y[..., :window] @ edge.T
    out[..., n - h :] = y[..., n - window :] @ weights(np.arange(1, h + 1)).T
    return out


def comfort(speed: np.ndarray, yaw: np.ndarray, dt: float, start: int) -> dict:
    """nuPlan-like comfort of executed (E, S) speed and heading, over steps ``start`` on.

    The estimators of nuPlan's / NAVSIM's comfort metrics (PDM ``ego_is_comfortable``), at our 0.1 s
    step: yaw rate and yaw acceleration are the first (order 2) and second (order 3) Savitzky-Golay
    derivatives of the unwrapped heading over 5 samples; the longitudinal acceleration is the
    derivative of the speed over 5 samples (our state has no acceleration of its own: nuPlan smooths
    the state's acceleration over 8 samples); the lateral acceleration is speed x yaw rate; both jerks
    are derivatives over ``JERK_WINDOW`` (15) samples, of the longitudinal acceleration and of the
    acceleration's magnitude. A shorter jerk window turns the generator's acceleration steps into
    jerks several times nuPlan's bound (module docstring, 7)."""
    a_lon = savgol(speed, ACCEL_WINDOW, 2, 1, dt)
    head = np.unwrap(yaw, axis=-1)
    yaw_rate = savgol(head, YAW_WINDOW, 2, 1, dt)
    yaw_acc = savgol(head, YAW_WINDOW, 3, 2, dt)
    a_lat = speed * yaw_rate
    j_lon = savgol(a_lon, JERK_WINDOW, 2, 1, dt)
    j_mag = savgol(np.hypot(a_lon, a_lat), JERK_WINDOW, 2, 1, dt)
    s = slice(start, None)
    q = {
        "min_lon_accel": a_lon[:, s].min(-1), "max_lon_accel": a_lon[:, s].max(-1),
        "max_abs_lat_accel": np.abs(a_lat[:, s]).max(-1), "max_abs_yaw_rate": np.abs(yaw_rate[:, s]).max(-1),
        "max_abs_yaw_accel": np.abs(yaw_acc[:, s]).max(-1), "max_abs_lon_jerk": np.abs(j_lon[:, s]).max(-1),
        "max_abs_jerk": np.abs(j_mag[:, s]).max(-1),
    }
    ok = q["min_lon_accel"] >= COMFORT_BOUNDS["min_lon_accel"]
    for name, v in q.items():
        if name != "min_lon_accel":
            ok &= v <= COMFORT_BOUNDS[name]
    q["comfortable"] = ok
    return q


def near_drive_view(ep: Episode, *paths) -> Episode:
    """A copy of ``ep`` whose objects are valid only where they come within ``ANNOTATION_RANGE`` (as a
    distance) of the expert or of a driven path (S, 2) at some simulated step: what a bird's-eye figure
    should draw (the road tiles populate far more road than a drive passes)."""
    from dataclasses import replace

    sl = slice(ep.i0, ep.i0 + ep.num_steps + 1)
    near = np.zeros(len(ep.names), bool)
    for p in (ep.ego_xy, *paths):
        d = np.hypot(*(ep.obj_xy[:, sl] - np.asarray(p, np.float64)[None, sl]).transpose(2, 0, 1))  # (M, K)
        near |= ((d <= ANNOTATION_RANGE) & ep.obj_valid[:, sl]).any(1)
    return replace(ep, obj_valid=ep.obj_valid & near[:, None])


def _collisions(run: ClosedLoopRun) -> np.ndarray:
    """(E, K) ego-box vs object-box overlap at every simulated step t = 0 ... duration."""
    eps, i0 = run.episodes, run.episodes[0].i0
    sl = slice(i0, run.xy.shape[1])
    head = np.stack([-np.sin(run.yaw[:, sl]), np.cos(run.yaw[:, sl])], -1)
    ctr = run.xy[:, sl] + EGO_FORWARD_SHIFT * head
    k = ctr.shape[1]
    ego = np.concatenate([ctr, np.full((len(eps), k, 1), EGO_WIDTH), np.full((len(eps), k, 1), EGO_LENGTH),
                          run.yaw[:, sl, None]], -1)
    m = max(1, max(len(ep.names) for ep in eps))
    obj = np.zeros((len(eps), k, m, 5))
    valid = np.zeros((len(eps), k, m), bool)
    for e, ep in enumerate(eps):
        n = len(ep.names)
        obj[e, :, :n, :2] = ep.obj_xy[:, sl].transpose(1, 0, 2)
        obj[e, :, :n, 2:4] = ep.obj_wlh[:, :2]
        obj[e, :, :n, 4] = ep.obj_yaw
        valid[e, :, :n] = ep.obj_valid[:, sl].T
    return box_collisions(ego, obj, valid)


def _open_loop(run: ClosedLoopRun) -> dict:
    """``metrics.score`` of the tick-0 answers against the first frames (box-overlap collisions)."""
    eps = run.episodes
    tokens = [ep.token for ep in eps]
    traj = np.stack([r["gt_ego_fut_trajs"][1:].astype(np.float64) for r in run.first_records])
    m = max(1, max(len(ep.names) for ep in eps))
    boxes = np.zeros((len(eps), 6, m, 5), np.float32)
    valid = np.zeros((len(eps), 6, m), bool)
    i0 = eps[0].i0
    for e, ep in enumerate(eps):
        n = len(ep.names)
        idx = i0 + EPISODE_HALF * np.arange(1, 7)
        boxes[e, :, :n, :2] = ep.obj_xy[:, idx].transpose(1, 0, 2)  # the global frame is the t = 0 ego frame
        boxes[e, :, :n, 2:4] = ep.obj_wlh[:, :2]
        boxes[e, :, :n, 4] = ep.obj_yaw
        seen = ep.obj_valid[:, i0] & (np.abs(ep.obj_xy[:, i0]).max(-1) <= ANNOTATION_RANGE)  # the first frame's
        valid[e, :, :n] = ep.obj_valid[:, idx].T & seen
    gt = GroundTruth(tokens=tokens, traj=traj, mask=np.ones_like(traj), boxes=boxes, box_valid=valid)
    preds = {t: parse_trajectory(a) if isinstance(a, str) else None for t, a in zip(tokens, run.first_answers)}
    return score(preds, gt)


def evaluate(run: ClosedLoopRun) -> dict:
    """Per-episode and aggregated metrics of a run (module docstring, 6), strict JSON."""
    eps = run.episodes
    ep0 = eps[0]
    i0, dt, n = ep0.i0, ep0.dt, ep0.num_steps
    r = int(round(run.replan_every / dt))
    hit = _collisions(run)  # (E, n + 1)
    cmf = comfort(run.speed, run.yaw, dt, i0)
    tick_ends = sorted({min(k, n) for k in range(r, n + r, r)})
    rows = []
    for e, ep in enumerate(eps):
        route = ep.ego_xy[i0:]
        expert_prog = float(np.sum(np.hypot(*np.diff(route[: n + 1], axis=0).T)))
        ego_path = run.xy[e, i0:]
        s_end, _ = project(route, ego_path[-1:])
        _, lat = project(route, ego_path)
        disp = np.hypot(*(run.xy[e, i0:] - ep.ego_xy[i0 : i0 + n + 1]).T)  # (n + 1,)
        first = int(np.argmax(hit[e])) if hit[e].any() else None
        rows.append({
            "token": ep.token, "manoeuvre": ep.manoeuvre,
            "collision": bool(hit[e].any()), "first_collision_s": None if first is None else _num(first * dt),
            "progress": _num(s_end[0] / expert_prog) if expert_prog >= MIN_EXPERT_PROGRESS else None,
            "expert_progress_m": _num(expert_prog), "final_displacement_m": _num(disp[-1]),
            "mean_tick_displacement_m": _num(disp[tick_ends].mean()), "max_lateral_deviation_m": _num(lat.max()),
            "comfort": {k: (bool(v[e]) if k == "comfortable" else _num(v[e])) for k, v in cmf.items()},
            "parse_failures": int(run.parse_failures[e]),
        })

    def mean(key, sub=None):
        vals = [(row[key] if sub is None else row[key][sub]) for row in rows]
        vals = [float(v) for v in vals if v is not None]
        return _num(np.mean(vals)) if vals else None

    n_calls = len(eps) * len(run.tick_steps)
    agg = {
        "n_episodes": len(eps), "n_ticks": len(run.tick_steps),
        "collision_rate": mean("collision"), "mean_first_collision_s": mean("first_collision_s"),
        "progress": mean("progress"), "n_progress": sum(row["progress"] is not None for row in rows),
        "final_displacement_m": mean("final_displacement_m"),
        "mean_tick_displacement_m": mean("mean_tick_displacement_m"),
        "max_lateral_deviation_m": mean("max_lateral_deviation_m"),
        "comfortable_rate": mean("comfort", "comfortable"),
        "comfort": {k: mean("comfort", k) for k in COMFORT_BOUNDS},
        "parse_failures": int(run.parse_failures.sum()),
        "parse_failure_rate": _num(run.parse_failures.sum() / n_calls),
    }
    sim_s = run.total_s - run.planner_s
    return {
        "config": {"replan_every_s": run.replan_every, "duration_s": ep0.duration, "dt_s": dt,
                   "tracker": "pchip_waypoint_following", "fallback": "previous_plan_then_constant_velocity",
                   "comfort_bounds": dict(COMFORT_BOUNDS),
                   "comfort_windows": {"accel": ACCEL_WINDOW, "yaw": YAW_WINDOW, "jerk": JERK_WINDOW},
                   "annotation_range_m": ANNOTATION_RANGE},
        "aggregate": agg, "episodes": rows, "open_loop": _open_loop(run),
        "timing": {"total_s": _num(run.total_s), "planner_s": _num(run.planner_s), "simulator_s": _num(sim_s),
                   "episodes_per_s": _num(len(eps) / run.total_s) if run.total_s > 0 else None},
    }


def simulate(planner, episodes, *, replan_every: float = 1.0) -> dict:
    """Run ``planner`` closed loop on ``episodes`` and return the metrics dict (strict JSON)."""
    out = evaluate(run_closed_loop(planner, episodes, replan_every=replan_every))
    json.dumps(out, allow_nan=False)  # the contract: strict JSON
    return out


PLANNERS = {"expert": ExpertPlanner, "constant_velocity": lambda: BaselinePlanner("constant_velocity"),
            "constant_acceleration": lambda: BaselinePlanner("constant_acceleration")}
