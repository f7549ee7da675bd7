"""Qualitative figure like the seed paper's: one frame, GT vs each model's plan.

The ego box (1.85 x 4.084 m, black) sits at the origin facing +y; the surrounding objects'
current boxes are drawn from the record (grey), the GT trajectory in black, each model in its own
colour, and the legend gives each model's ADE (mean L2 over the 6 waypoints, m). matplotlib is
imported inside the functions (an optional dependency), through the object API (no pyplot state).
"""
from __future__ import annotations

from pathlib import Path
from typing import Mapping

import numpy as np

from .collision import EGO_LENGTH, EGO_WIDTH, box_corners
from .files import atomic_path

FRAME_KINDS = ("turn", "left", "right", "stop", "lane_change", "worst", "disagree")
_COLOURS = ("tab:blue", "tab:green", "tab:red", "tab:orange", "tab:purple", "tab:brown", "tab:pink", "tab:cyan")


def ade(pred: np.ndarray, gt: np.ndarray) -> float:
    """Mean L2 over the waypoints (m)."""
    return float(np.linalg.norm(np.asarray(pred, np.float64) - gt, axis=-1).mean())


def pick_frame(records: Mapping, kind: str, tokens=None, predictions: Mapping | None = None) -> str:
    """A hard frame of ``kind`` among ``tokens`` (default: all records with every prediction).

    turn/left/right: largest |final lateral offset| (of that sign); stop: largest drop from the
    history speed to a standstill; lane_change: final |x| in 2-4 m with the largest peak |x|;
    worst: largest ADE of the first prediction; disagree: largest spread between predictions.
    """
    if kind not in FRAME_KINDS:
        raise ValueError(f"kind must be one of {FRAME_KINDS}, got {kind!r}")
    predictions = predictions or {}
    tokens = list(records) if tokens is None else list(tokens)
    tokens = [t for t in tokens if t in records and all(p.get(t) is not None for p in predictions.values())]
    if not tokens:
        raise ValueError("no frame has a record and every prediction")
    fut = np.stack([np.asarray(records[t]["gt_ego_fut_trajs"], np.float64)[1:] for t in tokens])  # (N, 6, 2)
    fx = fut[:, -1, 0]
    if kind == "turn":
        score = np.abs(fx)
    elif kind == "left":
        score = -fx
    elif kind == "right":
        score = fx
    elif kind == "stop":
        cur = np.array([np.linalg.norm(np.asarray(records[t]["gt_ego_his_diff"])[-1]) for t in tokens])
        end = np.linalg.norm(fut[:, -1] - fut[:, -2], axis=-1)
        score = np.where(end < 0.5, cur, -np.inf)
    elif kind == "lane_change":
        score = np.where((np.abs(fx) >= 2) & (np.abs(fx) <= 4), np.abs(fut[:, :, 0]).max(1), -np.inf)
    else:
        if not predictions:
            raise ValueError(f"kind {kind!r} needs predictions")
        preds = np.stack([[np.asarray(p[t], np.float64) for t in tokens] for p in predictions.values()])  # (P, N, 6, 2)
        if kind == "worst":
            score = np.linalg.norm(preds[0] - fut, axis=-1).mean(-1)
        else:
            score = np.linalg.norm(preds - preds.mean(0), axis=-1).mean((0, 2))
    return tokens[int(np.argmax(score))]


def plot_frame(record: dict, predictions: Mapping[str, np.ndarray], out_path, *, title: str | None = None,
               view: float | None = None) -> dict:
    """Draw one frame and save it to ``out_path`` (PNG/PDF by extension). Returns {name: ADE}."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure
    from matplotlib.patches import Polygon

    gt = np.asarray(record["gt_ego_fut_trajs"], np.float64)  # (7, 2), t = 0 first
    fig = Figure(figsize=(6, 7), dpi=150)
    FigureCanvasAgg(fig)
    ax = fig.add_subplot(1, 1, 1)
    boxes = np.asarray(record["gt_boxes"], np.float64)
    if len(boxes):
        b5 = boxes[:, [0, 1, 3, 4, 6]]
        for corners in box_corners(b5):
            ax.add_patch(Polygon(corners, closed=True, fill=False, edgecolor="0.35", linewidth=0.8))
    ego = box_corners(np.array([0.0, 0.0, EGO_WIDTH, EGO_LENGTH, 0.0]))
    ax.add_patch(Polygon(ego, closed=True, facecolor="black", edgecolor="black", alpha=0.85))
    ax.plot(gt[:, 0], gt[:, 1], "-o", color="black", markersize=3, linewidth=2, label="Ground truth")
    scores = {}
    pts = [gt]
    for k, (name, pred) in enumerate(predictions.items()):
        if pred is None:
            continue
        p = np.concatenate([np.zeros((1, 2)), np.asarray(pred, np.float64).reshape(6, 2)])
        scores[name] = ade(p[1:], gt[1:])
        ax.plot(p[:, 0], p[:, 1], "-o", color=_COLOURS[k % len(_COLOURS)], markersize=3, linewidth=1.5,
                label=f"{name} (ADE {scores[name]:.2f} m)")
        pts.append(p)
    allp = np.concatenate(pts)
    r = view if view is not None else max(12.0, float(np.abs(allp).max()) + 6.0)
    cy = 0.5 * (allp[:, 1].min() + allp[:, 1].max())
    ax.set_xlim(-r, r)
    ax.set_ylim(cy - r, cy + r)
    ax.set_aspect("equal")
    ax.set_xlabel("x (m, right)")
    ax.set_ylabel("y (m, forward)")
    ax.grid(True, linewidth=0.3)
    ax.legend(loc="lower right", fontsize=8)
    if title:
        ax.set_title(title, fontsize=9)
    out_path = Path(out_path)
    out_path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(out_path) as tmp:
        fig.savefig(tmp, bbox_inches="tight", format=(out_path.suffix[1:] or "png"))
    return scores


def plot_closed_loop(episodes, paths: Mapping, out_path, *, max_episodes: int = 4) -> None:
    """Bird's-eye view of closed-loop episodes: the expert's path (black) and each planner's driven
    path (``paths[name]``: (E, S, 2) global positions from ``closed_loop.run_closed_loop``), the
    objects' boxes at t = 0 (grey), one panel per episode; metres, x right, y forward at t = 0."""
    from matplotlib.figure import Figure

    episodes = list(episodes)[:max_episodes]
    if not episodes:
        raise ValueError("no episode to plot")
    fig = Figure(figsize=(4 * len(episodes), 5))
    for k, ep in enumerate(episodes):
        ax = fig.add_subplot(1, len(episodes), k + 1)
        i0 = ep.i0
        for m in range(len(ep.names)):
            if ep.obj_valid[m, i0]:
                (x, y), (w, length) = ep.obj_xy[m, i0], ep.obj_wlh[m, :2]
                corners = box_corners(np.array([x, y, w, length, float(ep.obj_yaw[m])]))  # (4, 2)
                ax.fill(corners[:, 0], corners[:, 1], color="0.8", zorder=1)
        ax.plot(*ep.ego_xy[i0:].T, color="black", linewidth=2, label="expert", zorder=2)
        for j, (name, xy) in enumerate(paths.items()):
            ax.plot(*np.asarray(xy)[k, i0:].T, color=_COLOURS[j % len(_COLOURS)], linewidth=1.5, label=name, zorder=3)
        ax.set_aspect("equal")
        ax.set_title(f"{ep.manoeuvre} ({ep.duration:g} s)", fontsize=9)
        ax.set_xlabel("x (m, right)")
        ax.grid(True, linewidth=0.3)
        if k == 0:
            ax.set_ylabel("y (m, forward)")
            ax.legend(loc="lower right", fontsize=8)
    out_path = Path(out_path)
    with atomic_path(out_path) as tmp:
        fig.savefig(tmp, bbox_inches="tight", format="png")
