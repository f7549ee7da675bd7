"""Planning metrics and the results table (spec: gpt_driver_format.md section 5).

1. L2 (5.1): ``L2_t = sqrt(sum_xy mask_t * (pred - gt)^2)`` per frame and step, mean over frames.
2. Collision (5.2, 5.3): per step, count(pred collides and the GT trajectory does not) / frames, in %,
   not cumulative; methods ``occupancy_vehicle`` (UniAD-style vehicle grid),
   ``occupancy_vehicle_pedestrian`` (ST-P3/VAD-style grid) and ``box_overlap`` (shapely boxes).
3. Summaries: UniAD = exact horizon (steps 2, 4, 6), ST-P3 = cumulative mean over steps 1..2k;
   both "avg" values are the mean of the three horizons.
4. Format errors (5.4): a missing token, None, or an array that is not 6 finite (x,y) pairs. They
   are counted and reported as a rate; geometry metrics use the parsed frames only (as the seed
   paper does), and N is printed.

Undefined values (no parsed frame) are ``None`` so that the dict stays strict JSON.
"""
from __future__ import annotations

from typing import Mapping

import numpy as np

from .collision import box_collisions, ego_boxes, occupancy_collisions
from .loaders import GroundTruth
from .parser import parse_answers

HORIZONS = ("1s", "2s", "3s")
OCCUPANCY_METHODS = {"occupancy_vehicle": "seg_vehicle", "occupancy_vehicle_pedestrian": "seg_vehicle_pedestrian"}


def l2_per_step(pred: np.ndarray, gt: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """(N,6,2) x3 -> (N,6) per-frame per-step L2 (masked coordinates add 0)."""
    return np.sqrt((mask * (np.asarray(pred, np.float64) - gt) ** 2).sum(-1))


def uniad_summary(per_step) -> dict:
    """Exact horizons: 1s/2s/3s = steps 2/4/6; avg of the three."""
    v = [float(per_step[i]) for i in (1, 3, 5)]
    return dict(zip(HORIZONS, v), avg=float(np.mean(v)))


def stp3_summary(per_step) -> dict:
    """Cumulative: the k-second value is the mean over steps 1..2k; avg of the three."""
    v = [float(np.mean(per_step[: 2 * k])) for k in (1, 2, 3)]
    return dict(zip(HORIZONS, v), avg=float(np.mean(v)))


def _valid_prediction(p) -> np.ndarray | None:
    if p is None:
        return None
    a = np.asarray(p, np.float64)
    if a.size == 14:
        a = a.reshape(7, 2)[1:]
    if a.size != 12:
        return None
    a = a.reshape(6, 2)
    return a if np.all(np.isfinite(a)) else None


def score(predictions: Mapping, gt: GroundTruth, *, tokens=None) -> dict:
    """Score ``{token: (6,2) array | None}`` against ``gt`` (a ``loaders.GroundTruth``).

    Args:
        predictions: token -> waypoints; a missing token or None is a format error.
        gt: ground truth; occupancy methods need its grids, ``box_overlap`` its boxes (each is
            reported only when available).
        tokens: frames to score (default: all of ``gt.tokens``), each must be in ``gt``.
    Returns:
        A JSON-able dict: n_frames, n_parsed, format_errors, format_error_rate, l2_per_step,
        collision_per_step {method: [6] in %}, gt_collision_steps {method: [6] counts}, stp3 and
        uniad {"l2": {1s,2s,3s,avg}, "collision": {method: {...}}}.
    """
    index = gt.index()
    tokens = list(gt.tokens) if tokens is None else list(tokens)
    missing = [t for t in tokens if t not in index]
    if missing:
        raise ValueError(f"tokens: {len(missing)} not in the ground truth, e.g. {missing[0]}")
    rows, preds = [], []
    for t in tokens:
        p = _valid_prediction(predictions.get(t))
        if p is not None:
            rows.append(index[t])
            preds.append(p)
    n, k = len(tokens), len(rows)
    out = {
        "n_frames": n,
        "n_parsed": k,
        "format_errors": n - k,
        "format_error_rate": (n - k) / n if n else None,
        "l2_per_step": None,
        "collision_per_step": {},
        "gt_collision_steps": {},
        "stp3": {"l2": None, "collision": {}},
        "uniad": {"l2": None, "collision": {}},
    }
    if k == 0:
        return out
    rows = np.asarray(rows)
    pred = np.stack(preds)  # (K, 6, 2)
    gtraj, gmask = gt.traj[rows], gt.mask[rows]
    l2 = l2_per_step(pred, gtraj, gmask).mean(0)
    out["l2_per_step"] = [float(v) for v in l2]
    out["stp3"]["l2"], out["uniad"]["l2"] = stp3_summary(l2), uniad_summary(l2)

    checks = {}
    for method, attr in OCCUPANCY_METHODS.items():
        seg = getattr(gt, attr)
        if seg is not None:
            seg = seg[rows]
            checks[method] = (occupancy_collisions(pred, seg), occupancy_collisions(gtraj, seg))
    if gt.boxes is not None:
        boxes, valid = gt.boxes[rows], gt.box_valid[rows]
        checks["box_overlap"] = (box_collisions(ego_boxes(pred), boxes, valid), box_collisions(ego_boxes(gtraj), boxes, valid))
    for method, (pc, gc) in checks.items():
        rate = 100.0 * (pc & ~gc).sum(0) / k  # (6,)
        out["collision_per_step"][method] = [float(v) for v in rate]
        out["gt_collision_steps"][method] = [int(v) for v in gc.sum(0)]
        out["stp3"]["collision"][method] = stp3_summary(rate)
        out["uniad"]["collision"][method] = uniad_summary(rate)
    return out


def score_answers(answers: Mapping[str, str], gt: GroundTruth, *, tokens=None) -> dict:
    """Score raw answer texts: strict parse (the headline numbers) plus a separate lenient block.

    Returns ``score(strict)`` with ``"lenient"`` = ``score(lenient)`` (a strict failure that the
    lenient parser recovers is counted there only).
    """
    parsed = parse_answers(answers)
    out = score(parsed["strict"], gt, tokens=tokens)
    out["lenient"] = score(parsed["lenient"], gt, tokens=tokens)
    return out


def _fmt(v, digits):
    return "-" if v is None else f"{v:.{digits}f}"


def format_table(metrics, *, collision_method: str | None = None, digits: int = 3) -> str:
    """Markdown tables laid out like the seed paper's Table 1.

    Args:
        metrics: one ``score`` dict, or ``{name: dict}``, or a list of ``(name, dict)``.
        collision_method: which collision to show (default: ``box_overlap`` when any row has it,
            else ``occupancy_vehicle_pedestrian``, else ``occupancy_vehicle``).
    """
    if isinstance(metrics, Mapping) and "n_frames" in metrics:
        rows = [("model", metrics)]
    elif isinstance(metrics, Mapping):
        rows = list(metrics.items())
    else:
        rows = list(metrics)
    if not rows:
        raise ValueError("metrics: no rows to format")
    if collision_method is None:
        for cand in ("box_overlap", "occupancy_vehicle_pedestrian", "occupancy_vehicle"):
            if any(cand in m["collision_per_step"] for _, m in rows):
                collision_method = cand
                break
    lines = [
        "L2 (m); 1s/2s/3s and ST-P3 Avg are cumulative (ST-P3 convention), UniAD Avg is the exact-horizon mean; "
        "geometry on the N parsed frames",
        "",
        "| Method | N | L2 1s | L2 2s | L2 3s | ST-P3 Avg L2 | UniAD Avg L2 |",
        "|---|---|---|---|---|---|---|",
    ]
    for name, m in rows:
        s, u = m["stp3"]["l2"] or {}, m["uniad"]["l2"] or {}
        lines.append(
            f"| {name} | {m['n_parsed']}/{m['n_frames']} | "
            + " | ".join(_fmt(s.get(h), digits) for h in HORIZONS)
            + f" | {_fmt(s.get('avg'), digits)} | {_fmt(u.get('avg'), digits)} |"
        )
    lines += [
        "",
        f"Collision (%), method {collision_method or 'none available'}, ST-P3 convention (cumulative); "
        "GT-colliding steps excluded",
        "",
        "| Method | Col. 1s | Col. 2s | Col. 3s | ST-P3 Avg Col. | UniAD Avg Col. | Fmt. Err. |",
        "|---|---|---|---|---|---|---|",
    ]
    for name, m in rows:
        s = m["stp3"]["collision"].get(collision_method) or {}
        u = m["uniad"]["collision"].get(collision_method) or {}
        rate = m["format_error_rate"]
        fe = "-" if rate is None else f"{100 * rate:.2f}% ({m['format_errors']})"
        lines.append(
            f"| {name} | " + " | ".join(_fmt(s.get(h), digits) for h in HORIZONS)
            + f" | {_fmt(s.get('avg'), digits)} | {_fmt(u.get('avg'), digits)} | {fe} |"
        )
    return "\n".join(lines) + "\n"
