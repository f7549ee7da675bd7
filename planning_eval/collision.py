"""Collision checks, vectorised over frames (docs/data_format.md, "Collision on the occupancy grid"
and "Collision by box overlap").

Shape letters: N frames, S future steps (6), M objects per step, K footprint cells (32).

1. Occupancy grid (the published protocol): the axis-aligned 1.85 x 4.084 m ego box, centre
   shifted +0.5 m forward, rasterised once at the grid centre (rows 97-104, columns 98-101). At a
   waypoint (x, y) the cells move to ``row = int(r0 + y/0.5)``, ``col = int(c0 - x/0.5)`` (numpy
   ``astype(int32)`` truncation, then clip to [0,199]); a step collides if any cell is occupied.
   Grids are bit-packed (``loaders.GroundTruth``).
2. Box overlap: the ego box, oriented along the local heading of the trajectory, against each
   object's box at that step, with shapely polygons (interiors must intersect; touching edges do
   not count). Deliberate choices: the heading at step t is the direction of p_t - p_{t-1}
   (p_0 = origin), kept from the previous step when that displacement is under 0.2 m (start:
   facing +y); the box centre sits 0.5 m ahead of the waypoint along the heading, as in 1.
3. ``rectangles_overlap``: an exact separating-axis test in numpy, used by the synthetic generator
   (and checked against shapely in the tests).
"""
from __future__ import annotations

import numpy as np

EGO_WIDTH = 1.85
EGO_LENGTH = 4.084
EGO_FORWARD_SHIFT = 0.5
RESOLUTION = 0.5
GRID = 200
_START = -50.0 + RESOLUTION / 2  # centre of cell 0 (the original's bx)
HEADING_MIN_STEP = 0.2


def ego_footprint() -> tuple[np.ndarray, np.ndarray]:
    """(K,) rows and (K,) columns of the ego box rasterised at the grid centre (pixel centres inside)."""
    r_lo = (-EGO_LENGTH / 2 + EGO_FORWARD_SHIFT - _START) / RESOLUTION
    r_hi = (EGO_LENGTH / 2 + EGO_FORWARD_SHIFT - _START) / RESOLUTION
    c_lo = (-EGO_WIDTH / 2 - _START) / RESOLUTION
    c_hi = (EGO_WIDTH / 2 - _START) / RESOLUTION
    rows = np.arange(int(np.ceil(r_lo)), int(np.floor(r_hi)) + 1)
    cols = np.arange(int(np.ceil(c_lo)), int(np.floor(c_hi)) + 1)
    rr, cc = np.meshgrid(rows, cols, indexing="ij")
    return rr.ravel(), cc.ravel()


_FOOT_R, _FOOT_C = ego_footprint()


def footprint_cells(traj: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(N,S,2) waypoints -> (N,S,K) rows and columns, truncated and clipped as the original does."""
    traj = np.asarray(traj, np.float64)
    r = (traj[..., 1:2] / RESOLUTION + _FOOT_R).astype(np.int32)  # (N, S, K)
    c = (-traj[..., 0:1] / RESOLUTION + _FOOT_C).astype(np.int32)  # (N, S, K)
    return np.clip(r, 0, GRID - 1), np.clip(c, 0, GRID - 1)


def occupancy_collisions(traj: np.ndarray, seg_bits: np.ndarray) -> np.ndarray:
    """(N,S,2) waypoints against (N,S,200,25) packed occupancy -> (N,S) bool."""
    n, s = traj.shape[:2]
    if seg_bits.shape != (n, s, GRID, GRID // 8):
        raise ValueError(f"seg_bits must be ({n},{s},{GRID},{GRID // 8}), got {seg_bits.shape}")
    r, c = footprint_cells(traj)
    ni = np.arange(n)[:, None, None]
    si = np.arange(s)[None, :, None]
    byte = seg_bits[ni, si, r, c >> 3]  # (N, S, K)
    bit = (byte >> (7 - (c & 7)).astype(np.uint8)) & 1
    return bit.any(axis=-1)


def trajectory_headings(traj: np.ndarray) -> np.ndarray:
    """(N,S,2) -> (N,S) yaw, with the length axis along (-sin yaw, cos yaw) (0 = facing +y)."""
    traj = np.asarray(traj, np.float64)
    prev = np.concatenate([np.zeros_like(traj[:, :1]), traj[:, :-1]], axis=1)
    d = traj - prev  # (N, S, 2)
    yaw = np.arctan2(-d[..., 0], d[..., 1])
    moving = np.hypot(d[..., 0], d[..., 1]) >= HEADING_MIN_STEP
    out = np.zeros(traj.shape[:2])
    last = np.zeros(traj.shape[0])
    for t in range(traj.shape[1]):  # carry the last reliable heading forward
        last = np.where(moving[:, t], yaw[:, t], last)
        out[:, t] = last
    return out


def ego_boxes(traj: np.ndarray) -> np.ndarray:
    """(N,S,2) waypoints -> (N,S,5) oriented ego boxes ``x, y, w, l, yaw``."""
    traj = np.asarray(traj, np.float64)
    yaw = trajectory_headings(traj)
    cx = traj[..., 0] - np.sin(yaw) * EGO_FORWARD_SHIFT
    cy = traj[..., 1] + np.cos(yaw) * EGO_FORWARD_SHIFT
    w = np.full_like(cx, EGO_WIDTH)
    length = np.full_like(cx, EGO_LENGTH)
    return np.stack([cx, cy, w, length, yaw], axis=-1)


def box_corners(boxes: np.ndarray) -> np.ndarray:
    """(...,5) ``x, y, w, l, yaw`` -> (...,4,2) corners, counter-clockwise."""
    boxes = np.asarray(boxes, np.float64)
    c, s = np.cos(boxes[..., 4]), np.sin(boxes[..., 4])
    ax_w = np.stack([c, s], axis=-1) * (boxes[..., 2:3] / 2)  # width axis (+x at yaw 0)
    ax_l = np.stack([-s, c], axis=-1) * (boxes[..., 3:4] / 2)  # length axis (+y at yaw 0)
    ctr = boxes[..., :2]
    return np.stack([ctr - ax_w - ax_l, ctr + ax_w - ax_l, ctr + ax_w + ax_l, ctr - ax_w + ax_l], axis=-2)


def rectangles_overlap(a: np.ndarray, b: np.ndarray, margin: float = 0.0) -> np.ndarray:
    """Separating-axis test of oriented rectangles (...,5) vs (...,5), broadcast -> (...) bool.

    True when the interiors overlap after growing both half-extents by ``margin`` (m). Pairs whose
    circumcircles are apart are settled without the axis tests.
    """
    a = np.asarray(a, np.float64)
    b = np.asarray(b, np.float64)
    shape = np.broadcast_shapes(a.shape, b.shape)[:-1]
    a = np.broadcast_to(a, shape + (5,)).reshape(-1, 5)
    b = np.broadcast_to(b, shape + (5,)).reshape(-1, 5)
    out = np.zeros(a.shape[0], bool)
    ra = np.hypot(a[:, 2], a[:, 3]) / 2 + margin * 1.5
    rb = np.hypot(b[:, 2], b[:, 3]) / 2 + margin * 1.5
    near = np.nonzero(np.hypot(b[:, 0] - a[:, 0], b[:, 1] - a[:, 1]) < ra + rb)[0]
    a, b = a[near], b[near]
    dx, dy = b[:, 0] - a[:, 0], b[:, 1] - a[:, 1]
    ca, sa, cb, sb = np.cos(a[:, 4]), np.sin(a[:, 4]), np.cos(b[:, 4]), np.sin(b[:, 4])
    # unit axes: width (c, s) and length (-s, c) of each box
    axes = ((ca, sa), (-sa, ca), (cb, sb), (-sb, cb))
    wa, la = a[:, 2] / 2 + margin, a[:, 3] / 2 + margin
    wb, lb = b[:, 2] / 2 + margin, b[:, 3] / 2 + margin
    separated = np.zeros(near.size, bool)
    for ux, uy in axes:
        ext_a = wa * np.abs(ca * ux + sa * uy) + la * np.abs(-sa * ux + ca * uy)
        ext_b = wb * np.abs(cb * ux + sb * uy) + lb * np.abs(-sb * ux + cb * uy)
        separated |= np.abs(dx * ux + dy * uy) >= ext_a + ext_b
    out[near] = ~separated
    return out.reshape(shape)


def box_collisions(ego: np.ndarray, objects: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """Shapely overlap of (N,S,5) ego boxes with (N,S,M,5) object boxes where (N,S,M) valid -> (N,S)."""
    import shapely

    n, s = ego.shape[:2]
    if objects.shape[:2] != (n, s) or valid.shape != objects.shape[:3]:
        raise ValueError(f"objects must be ({n},{s},M,5) with valid ({n},{s},M); got {objects.shape} / {valid.shape}")
    out = np.zeros((n, s), bool)
    if objects.shape[2] == 0:
        return out
    ego = np.asarray(ego, np.float64)
    obj = np.asarray(objects, np.float64)
    # circumradius pre-filter: only near pairs become polygons
    r_ego = np.hypot(ego[..., 2], ego[..., 3]) / 2  # (N, S)
    r_obj = np.hypot(obj[..., 2], obj[..., 3]) / 2  # (N, S, M)
    dist = np.hypot(obj[..., 0] - ego[..., None, 0], obj[..., 1] - ego[..., None, 1])  # (N, S, M)
    ni, si, mi = np.nonzero(valid & (dist < r_ego[..., None] + r_obj))
    if ni.size == 0:
        return out
    pa = shapely.polygons(box_corners(ego[ni, si]))
    pb = shapely.polygons(box_corners(obj[ni, si, mi]))
    hit = shapely.intersects(pa, pb) & ~shapely.touches(pa, pb)
    np.logical_or.at(out, (ni[hit], si[hit]), True)
    return out
