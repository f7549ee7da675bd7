"""Loaders (and atomic writers) for the GPT-Driver files (spec: gpt_driver_format.md sections 2, 5.2).

Every malformed input raises ``DataFormatError`` (a ``ValueError``) naming the file, the line or
token, and the field.

The internal ground-truth layout (``GroundTruth``), one for both segmentation styles:

- ``traj`` (N,6,2) float64 in the prompt frame (+x right, +y forward); ``mask`` (N,6,2) 0/1.
- ``seg_vehicle`` / ``seg_vehicle_pedestrian``: (N,6,200,25) uint8, the (N,6,200,200) occupancy
  bit-packed along the last axis (``np.packbits``; 1.2 GB dense for 5,119 frames, 150 MB packed).
  Row r covers y = 0.5 r - 50 ... 0.5 r - 49.5 (rows run along +y); column c covers
  -x = 0.5 c - 50 ... (columns run along the negated x). This is the layout the original evaluator
  indexes after its load-time flips, which are applied here and only here: the UniAD file is flipped
  along its last axis, the VAD/ST-P3 file along both last axes. The evaluator's x negation is part
  of the index formula in ``collision.py`` (trajectories stay in the prompt frame).
- ``boxes`` (N,6,M,5) float32 ``x, y, w, l, yaw`` per future step and ``box_valid`` (N,6,M) bool,
  when ``object_boxes.pkl`` (synthetic scenes) is present. Yaw convention: the length axis points
  along (-sin yaw, cos yaw), i.e. yaw 0 = facing +y, positive yaw turns left.
"""
from __future__ import annotations

import json
import os
import pickle
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

GRID = 200
PACKED = GRID // 8


class DataFormatError(ValueError):
    """Malformed input file; the message names the file, the line or token, and the field."""


# ----------------------------------------------------------------------------- atomic writers
def _atomic(path, write, mode: str) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, mode, **({} if "b" in mode else {"encoding": "utf-8"})) as f:
            write(f)
        os.chmod(tmp, 0o644)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def write_pickle(path, obj) -> None:
    _atomic(path, lambda f: pickle.dump(obj, f, protocol=pickle.HIGHEST_PROTOCOL), "wb")


def write_json(path, obj, indent=None) -> None:
    _atomic(path, lambda f: json.dump(obj, f, indent=indent), "w")


def write_jsonl(path, rows) -> None:
    _atomic(path, lambda f: f.writelines(json.dumps(r, ensure_ascii=False) + "\n" for r in rows), "w")


def _load_pickle(path):
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such file")
    try:
        with open(path, "rb") as f:
            return pickle.load(f)
    except Exception as e:  # a truncated or foreign file
        raise DataFormatError(f"{path}: not a readable pickle ({type(e).__name__}: {e})") from e


# ----------------------------------------------------------------------------- records
# field -> expected shape; "N" is the object count of the record
RECORD_FIELDS = {
    "gt_boxes": ("N", 7),
    "gt_names": ("N",),
    "gt_agent_fut_trajs": ("N", 12),
    "gt_agent_fut_masks": ("N", 6),
    "gt_ego_his_trajs": (5, 2),
    "gt_ego_his_diff": (4, 2),
    "gt_ego_fut_trajs": (7, 2),
    "gt_ego_fut_diff": (6, 2),
    "gt_ego_fut_cmd": (3,),
    "gt_ego_lcf_feat": (9,),
}


def validate_record(record, *, token: str = "?", source: str = "record") -> dict:
    """Check a frame record's fields and shapes; returns the record with numpy-array fields.

    ``gt_boxes`` may have 7 or 9 columns. Numeric fields must be finite.
    """
    where = f"{source}: token {token}"
    if not isinstance(record, dict):
        raise DataFormatError(f"{where}: record must be a dict, got {type(record).__name__}")
    out = dict(record)
    n = None
    for key, shape in RECORD_FIELDS.items():
        if key not in record:
            raise DataFormatError(f"{where}: missing field {key!r}")
        a = np.asarray(record[key])
        if key == "gt_names":
            if a.ndim != 1 or not all(isinstance(x, (str, np.str_)) for x in a.tolist()):
                raise DataFormatError(f"{where}: field 'gt_names' must be a 1-D array of strings")
        elif not np.issubdtype(a.dtype, np.number) or not np.all(np.isfinite(a)):
            raise DataFormatError(f"{where}: field {key!r} must be finite numbers")
        ok = a.ndim == len(shape)
        if ok and shape[0] == "N":
            n = a.shape[0] if n is None else n
            ok = a.shape[0] == n and (
                a.shape[1:] == tuple(shape[1:]) or (key == "gt_boxes" and a.shape[1:] == (9,))
            )
        elif ok:
            ok = a.shape == shape
        if not ok:
            want = "(" + ",".join(str(s) for s in shape) + ")" + (" or (N,9)" if key == "gt_boxes" else "")
            raise DataFormatError(f"{where}: field {key!r} has shape {a.shape}, expected {want} (N = {n})")
        out[key] = a
    return out


def load_info(path) -> dict:
    """``cached_nuscenes_info.pkl`` -> ``{token: record}``, every record validated."""
    data = _load_pickle(path)
    if not isinstance(data, dict):
        raise DataFormatError(f"{path}: expected a dict token -> record, got {type(data).__name__}")
    return {tok: validate_record(rec, token=tok, source=str(path)) for tok, rec in data.items()}


def load_split(path) -> dict:
    """``split.json`` -> ``{"train": [...], "val": [...], "val_all": [...], ...}`` (lists of str)."""
    path = Path(path)
    try:
        data = json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise DataFormatError(f"{path}: invalid JSON ({e})") from e
    if not isinstance(data, dict):
        raise DataFormatError(f"{path}: expected an object of token lists")
    for key in ("train", "val"):
        if key not in data:
            raise DataFormatError(f"{path}: missing field {key!r}")
    for key, tokens in data.items():
        if not isinstance(tokens, list) or not all(isinstance(t, str) for t in tokens):
            raise DataFormatError(f"{path}: field {key!r} must be a list of token strings")
    if set(data["train"]) & set(data["val"]):
        raise DataFormatError(f"{path}: fields 'train' and 'val' share tokens")
    if "val_all" in data and not set(data["val"]) <= set(data["val_all"]):
        raise DataFormatError(f"{path}: field 'val' is not a subset of 'val_all'")
    return data


def load_messages(path) -> list[dict]:
    """A GPT-Driver fine-tuning JSONL -> ``[{"token": str|None, "messages": [...]}, ...]``.

    Each line is ``{"messages": [{"role": ..., "content": ...}, ...]}``, optionally with "token".
    Blank lines are skipped.
    """
    path = Path(path)
    rows = []
    with open(path, encoding="utf-8") as f:
        for lineno, line in enumerate(f, 1):
            if not line.strip():
                continue
            where = f"{path}: line {lineno}"
            try:
                obj = json.loads(line)
            except json.JSONDecodeError as e:
                raise DataFormatError(f"{where}: invalid JSON ({e.msg})") from e
            if not isinstance(obj, dict) or "messages" not in obj:
                raise DataFormatError(f"{where}: missing field 'messages'")
            msgs = obj["messages"]
            if not isinstance(msgs, list) or not msgs:
                raise DataFormatError(f"{where}: field 'messages' must be a non-empty list")
            for k, m in enumerate(msgs):
                if not isinstance(m, dict) or not isinstance(m.get("role"), str) or not isinstance(m.get("content"), str):
                    raise DataFormatError(f"{where}: field 'messages[{k}]' needs string 'role' and 'content'")
            token = obj.get("token")
            if token is not None and not isinstance(token, str):
                raise DataFormatError(f"{where}: field 'token' must be a string")
            rows.append({"token": token, "messages": msgs})
    return rows


# ----------------------------------------------------------------------------- predictions
def as_trajectory(value, *, where: str = "prediction") -> np.ndarray | None:
    """(6,2), (1,6,2), (7,2) with t=0 first, (1,7,2) or (12,) -> (6,2) float64; None stays None."""
    if value is None:
        return None
    try:
        a = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as e:
        raise DataFormatError(f"{where}: not a numeric array ({e})") from e
    if a.size == 12:
        a = a.reshape(6, 2)
    elif a.size == 14:
        a = a.reshape(7, 2)[1:]
    else:
        raise DataFormatError(f"{where}: expected 6 (or 7 with t=0) waypoints, got shape {a.shape}")
    return a


def load_predictions(path) -> dict:
    """A prediction pickle ``{token or token + "_trajectory": array}`` -> ``{token: (6,2) | None}``.

    A non-finite prediction is kept as given (it is scored as a format error by ``metrics.score``).
    """
    data = _load_pickle(path)
    if not isinstance(data, dict):
        raise DataFormatError(f"{path}: expected a dict token -> (6,2) array")
    out = {}
    for key, value in data.items():
        token = key[: -len("_trajectory")] if isinstance(key, str) and key.endswith("_trajectory") else key
        out[token] = as_trajectory(value, where=f"{path}: token {token}")
    return out


def write_predictions(path, predictions) -> None:
    """Write ``{token: (6,2)}`` as a GPT-Driver prediction pickle; None (format errors) is left out."""
    write_pickle(path, {t: np.asarray(p, np.float64).reshape(6, 2) for t, p in predictions.items() if p is not None})


# ----------------------------------------------------------------------------- ground truth
@dataclass
class GroundTruth:
    """Evaluation ground truth in the internal layout (module docstring)."""

    tokens: list
    traj: np.ndarray  # (N, 6, 2) float64
    mask: np.ndarray  # (N, 6, 2) float64
    seg_vehicle: np.ndarray | None = None  # (N, 6, 200, 25) uint8, packed bits
    seg_vehicle_pedestrian: np.ndarray | None = None  # (N, 6, 200, 25) uint8
    boxes: np.ndarray | None = None  # (N, 6, M, 5) float32
    box_valid: np.ndarray | None = None  # (N, 6, M) bool

    def __post_init__(self):
        n = len(self.tokens)
        if self.traj.shape != (n, 6, 2) or self.mask.shape != (n, 6, 2):
            raise ValueError(f"traj/mask must be ({n},6,2), got {self.traj.shape} / {self.mask.shape}")
        for name in ("seg_vehicle", "seg_vehicle_pedestrian"):
            seg = getattr(self, name)
            if seg is not None and seg.shape != (n, 6, GRID, PACKED):
                raise ValueError(f"{name} must be ({n},6,{GRID},{PACKED}) packed bits, got {seg.shape}")
        if (self.boxes is None) != (self.box_valid is None):
            raise ValueError("boxes and box_valid go together")
        if self.boxes is not None and (self.boxes.shape[:2] != (n, 6) or self.box_valid.shape != self.boxes.shape[:3]):
            raise ValueError(f"boxes must be ({n},6,M,5) with box_valid ({n},6,M)")

    def index(self) -> dict:
        return {t: i for i, t in enumerate(self.tokens)}


def _steps6(a: np.ndarray, where: str, tail: tuple) -> np.ndarray:
    """(1,6|7,...) or (6|7,...) -> (6,...), dropping the t=0 entry when 7 are stored."""
    if a.ndim == len(tail) + 2 and a.shape[0] == 1:
        a = a[0]
    if a.ndim != len(tail) + 1 or a.shape[1:] != tail or a.shape[0] not in (6, 7):
        raise DataFormatError(f"{where}: shape {a.shape}, expected (1,6,{','.join(map(str, tail))}) or (1,7,...)")
    return a[1:] if a.shape[0] == 7 else a


def pack_grid(dense: np.ndarray) -> np.ndarray:
    """(..., 200, 200) bool -> (..., 200, 25) uint8."""
    return np.packbits(np.asarray(dense, dtype=bool), axis=-1)


def load_ground_truth(gt_dir, tokens=None, *, segmentation: bool = True) -> GroundTruth:
    """Read an ``eval_share`` ``gt/`` folder into the internal layout.

    Args:
        gt_dir: folder with gt_traj.pkl, gt_traj_mask.pkl, planing_gt_segmentation_val, vad_gt_seg.pkl
            (and optionally object_boxes.pkl).
        tokens: the frames to keep, in order (default: gt_traj.pkl's order). A token missing from a
            file is an error naming the file and token.
        segmentation: False skips the two (large) occupancy files.
    """
    gt_dir = Path(gt_dir)
    trajs = _load_pickle(gt_dir / "gt_traj.pkl")
    masks = _load_pickle(gt_dir / "gt_traj_mask.pkl")
    tokens = list(trajs.keys()) if tokens is None else list(tokens)

    def get(table, name, tok):
        if tok not in table:
            raise DataFormatError(f"{gt_dir / name}: token {tok} missing")
        return np.asarray(table[tok])

    def stack(table, name):
        rows = [_steps6(get(table, name, t).astype(np.float64), f"{gt_dir / name}: token {t}", (2,)) for t in tokens]
        return np.stack(rows) if rows else np.zeros((0, 6, 2))

    traj, mask = stack(trajs, "gt_traj.pkl"), stack(masks, "gt_traj_mask.pkl")
    gt = GroundTruth(tokens=tokens, traj=traj, mask=mask)
    if segmentation:
        for attr, name, axes in (("seg_vehicle", "planing_gt_segmentation_val", (-1,)),
                                 ("seg_vehicle_pedestrian", "vad_gt_seg.pkl", (-1, -2))):
            table = _load_pickle(gt_dir / name)
            out = np.zeros((len(tokens), 6, GRID, PACKED), np.uint8)
            for i, t in enumerate(tokens):
                raw = _steps6(get(table, name, t), f"{gt_dir / name}: token {t}", (GRID, GRID))
                out[i] = pack_grid(np.flip(raw, axis=axes) > 0)
            setattr(gt, attr, out)
            del table
    boxes_path = gt_dir / "object_boxes.pkl"
    if boxes_path.is_file():
        table = _load_pickle(boxes_path)
        gt.boxes, gt.box_valid = stack_boxes([_box_entry(table, boxes_path, t) for t in tokens])
    return gt


def _box_entry(table: dict, path, tok):
    if tok not in table:
        raise DataFormatError(f"{path}: token {tok} missing")
    e = table[tok]
    boxes, valid = np.asarray(e.get("boxes")), np.asarray(e.get("valid"))
    if boxes.ndim != 3 or boxes.shape[0] != 6 or boxes.shape[2] != 5 or valid.shape != boxes.shape[:2]:
        raise DataFormatError(f"{path}: token {tok}: field 'boxes' must be (6,M,5) with 'valid' (6,M), got {boxes.shape} / {valid.shape}")
    return boxes, valid


def stack_boxes(entries) -> tuple[np.ndarray, np.ndarray]:
    """[(boxes (6,M_i,5), valid (6,M_i))] -> padded (N,6,M,5) float32, (N,6,M) bool."""
    m = max([b.shape[1] for b, _ in entries] + [1])
    boxes = np.zeros((len(entries), 6, m, 5), np.float32)
    valid = np.zeros((len(entries), 6, m), bool)
    for i, (b, v) in enumerate(entries):
        boxes[i, :, : b.shape[1]] = b
        valid[i, :, : b.shape[1]] = v
    return boxes, valid


def boxes_from_record(record: dict) -> tuple[np.ndarray, np.ndarray]:
    """Per-step object boxes of a real record: centre + cumulative agent offsets, yaw held fixed.

    The record's yaw is used as stored; only valid (unmasked) steps are kept. Returns
    (6,N,5) float32 ``x, y, w, l, yaw`` and (6,N) bool.
    """
    b = np.asarray(record["gt_boxes"], np.float64)
    n = b.shape[0]
    offsets = np.asarray(record["gt_agent_fut_trajs"], np.float64).reshape(n, 6, 2)
    pos = b[None, :, :2] + np.cumsum(offsets, axis=1).transpose(1, 0, 2)  # (6, N, 2)
    out = np.concatenate([pos, np.broadcast_to(b[None, :, [3, 4, 6]], (6, n, 3))], axis=-1)
    return out.astype(np.float32), (np.asarray(record["gt_agent_fut_masks"]).reshape(n, 6).T > 0)
