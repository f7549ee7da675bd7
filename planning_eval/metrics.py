"""Planning metrics and the results table (docs/data_format.md, "Metrics").

1. L2: ``L2_t = sqrt(sum_xy mask_t * (pred - gt)^2)`` per frame and step, mean over frames.
2. Collision: per step, count(pred collides and the GT trajectory does not) / parsed frames, in %,
   not cumulative; methods ``occupancy_vehicle`` (UniAD-style vehicle grid),
   ``occupancy_vehicle_pedestrian`` (ST-P3/VAD-style grid) and ``box_overlap`` (shapely boxes).
3. Summaries: UniAD = exact horizon (steps 2, 4, 6), ST-P3 = cumulative mean over steps 1..2k;
   both "avg" values are the mean of the three horizons.
4. Format errors: a frame without a prediction (a missing token or None), or a prediction
   with a NaN or inf among its 12 numbers (or one so far off, near 1e308, that its L2 is beyond
   float64). They are counted and reported as a rate; geometry metrics use the parsed frames only
   (as the seed paper does), and N is printed.

Input errors (``DataFormatError`` naming the first few keys or tokens, with a count), never scored:
a prediction that is not a (6,2) array of numbers (the shape is checked, never inferred from the
size: a transposed (2,6) is refused; the file layouts are normalised by ``loaders.load_predictions``),
a prediction key that matches no ground-truth frame, a ground-truth trajectory with a NaN or inf or
a mask outside [0, 1], a scored token missing from the ground truth.

The returned dict is strict JSON: undefined values (no parsed frame) are ``None``, never NaN, and
every number is finite (an L2 whose squares overflow float64 is computed without squaring; the
numbers are the same as ``np.mean`` / ``np.sqrt`` give for every input that does not overflow).
"""
from __future__ import annotations

from typing import Mapping

import numpy as np

from .collision import box_collisions, ego_boxes, occupancy_collisions
from .loaders import DataFormatError, GroundTruth, examples, nonfinite_path, trajectory_problems
from .parser import parse_answers

HORIZONS = ("1s", "2s", "3s")
OCCUPANCY_METHODS = {"occupancy_vehicle": "seg_vehicle", "occupancy_vehicle_pedestrian": "seg_vehicle_pedestrian"}


def l2_per_step(pred: np.ndarray, gt: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """(N,6,2) x3 -> (N,6) per-frame per-step L2 (masked coordinates add 0)."""
    d = np.asarray(pred, np.float64) - gt
    with np.errstate(over="ignore"):
        out = np.sqrt((mask * d ** 2).sum(-1))
    over = np.isinf(out) & np.isfinite(d).all(-1)
    if over.any():  # squares beyond float64 (|d| > 1e154): the same norm without squaring
        s = np.sqrt(np.broadcast_to(mask, d.shape)[over]) * d[over]
        with np.errstate(over="ignore"):  # inf only for a norm beyond float64 (|d| > 1.2e308)
            out[over] = np.hypot(s[:, 0], s[:, 1])
    return out


def _mean(values, axis=None):
    """``np.mean`` that does not overflow on huge finite values (the same result otherwise)."""
    a = np.asarray(values, np.float64)
    with np.errstate(over="ignore"):
        m = a.mean(axis)
    if np.all(np.isfinite(m)) or not np.all(np.isfinite(a)):
        return m
    return (a / (a.size if axis is None else a.shape[axis])).sum(axis)


def uniad_summary(per_step) -> dict:
    """Exact horizons: 1s/2s/3s = steps 2/4/6; avg of the three."""
    v = [float(per_step[i]) for i in (1, 3, 5)]
    return dict(zip(HORIZONS, v), avg=float(_mean(v)))


def stp3_summary(per_step) -> dict:
    """Cumulative: the k-second value is the mean over steps 1..2k; avg of the three."""
    v = [float(_mean(per_step[: 2 * k])) for k in (1, 2, 3)]
    return dict(zip(HORIZONS, v), avg=float(_mean(v)))


def _prediction(p) -> np.ndarray | None:
    """(6,2) float64 of a prediction, None for a format error (None, NaN / inf); raises ValueError
    (caught by ``score``) for anything that is not a (6,2) array of numbers."""
    if p is None:
        return None
    a = np.asarray(p)
    if a.shape != (6, 2) or a.dtype == bool or a.dtype.kind not in "iuf":
        raise ValueError("not a (6,2) array of numbers")
    a = a.astype(np.float64)
    return a if np.all(np.isfinite(a)) else None


def _shape(p) -> str:
    try:
        a = np.asarray(p)
    except Exception:  # ragged nested lists and the like
        return type(p).__name__
    return f"shape {a.shape}" if a.dtype.kind in "iuf" else f"{type(p).__name__}, dtype {a.dtype}, shape {a.shape}"


def score(predictions: Mapping, gt: GroundTruth, *, tokens=None, source: str = "predictions") -> dict:
    """Score ``{token: (6,2) array | None}`` against ``gt`` (a ``loaders.GroundTruth``).

    Args:
        predictions: token -> waypoints; a missing token, None or a NaN / inf is a format error.
            Every key must be a frame of ``gt``, every array (6,2) numbers (module docstring).
        gt: ground truth; occupancy methods need its grids, ``box_overlap`` its boxes (each is
            reported only when available).
        tokens: frames to score (default: all of ``gt.tokens``), each must be in ``gt``.
        source: what ``predictions`` came from (a file path), named in the errors.
    Returns:
        A strict-JSON dict: n_frames, n_parsed, format_errors, format_error_rate, l2_per_step,
        collision_per_step {method: [6] in %}, gt_collision_steps {method: [6] counts}, stp3 and
        uniad {"l2": {1s,2s,3s,avg}, "collision": {method: {...}}}.
    Raises:
        DataFormatError (a ValueError) for the input errors of the module docstring.
    """
    index = gt.index()
    tokens = list(gt.tokens) if tokens is None else list(tokens)
    missing = [t for t in tokens if t not in index]
    if missing:
        raise DataFormatError(f"tokens: {len(missing)} not in the ground truth: {examples(missing)}")
    unknown = [k for k in predictions if k not in index]
    if unknown:
        raise DataFormatError(f"{source}: {len(unknown)} key(s) match no ground-truth frame: "
                              f"{examples(repr(k) for k in unknown)}")
    scored = np.asarray([index[t] for t in tokens], dtype=np.int64)
    bad_traj, bad_mask = trajectory_problems(gt.traj[scored], gt.mask[scored], tokens)
    if bad_traj or bad_mask:
        which = "NaN or inf in the trajectory" if bad_traj else "mask not finite in [0, 1]"
        bad = bad_traj or bad_mask
        raise DataFormatError(f"ground truth: {which} of {len(bad)} token(s): {examples(bad)}")
    rows, preds, wrong = [], [], []
    for t in tokens:
        value = predictions.get(t)
        try:
            p = _prediction(value)
        except (TypeError, ValueError):
            wrong.append(f"{t!r} ({_shape(value)})")
            continue
        if p is not None:
            rows.append(index[t])
            preds.append(p)
    if wrong:
        raise DataFormatError(f"{source}: {len(wrong)} prediction(s) not a (6,2) array of numbers: {examples(wrong)}")
    rows = np.asarray(rows, dtype=np.int64)
    pred = np.stack(preds) if preds else np.zeros((0, 6, 2))  # (K, 6, 2)
    per_frame = l2_per_step(pred, gt.traj[rows], gt.mask[rows])  # (K, 6)
    finite = np.isfinite(per_frame).all(1)  # an L2 beyond float64 (a coordinate near 1e308): as non-finite
    rows, pred, per_frame = rows[finite], pred[finite], per_frame[finite]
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
    gtraj = gt.traj[rows]
    l2 = _mean(per_frame, 0)
    out["l2_per_step"] = [float(v) for v in l2]
    out["stp3"]["l2"], out["uniad"]["l2"] = stp3_summary(l2), uniad_summary(l2)

    checks = {}
    # a far-off finite coordinate (beyond int32 cells, or whose step overflows) is off the grid and
    # near no object: the collision checks settle it without the numpy warnings
    with np.errstate(over="ignore", invalid="ignore"):
        for method, attr in OCCUPANCY_METHODS.items():
            seg = getattr(gt, attr)
            if seg is not None:
                seg = seg[rows]
                checks[method] = (occupancy_collisions(pred, seg), occupancy_collisions(gtraj, seg))
        if gt.boxes is not None:
            boxes, valid = gt.boxes[rows], gt.box_valid[rows]
            checks["box_overlap"] = (box_collisions(ego_boxes(pred), boxes, valid),
                                     box_collisions(ego_boxes(gtraj), boxes, valid))
    for method, (pc, gc) in checks.items():
        rate = 100.0 * (pc & ~gc).sum(0) / k  # (6,)
        out["collision_per_step"][method] = [float(v) for v in rate]
        out["gt_collision_steps"][method] = [int(v) for v in gc.sum(0)]
        out["stp3"]["collision"][method] = stp3_summary(rate)
        out["uniad"]["collision"][method] = uniad_summary(rate)
    bad = nonfinite_path(out)
    if bad is not None:  # the checks above leave nothing that gets here
        raise AssertionError(f"{source}: metric {bad} is not finite")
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
