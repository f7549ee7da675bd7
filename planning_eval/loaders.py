"""Loaders (and atomic writers) for the GPT-Driver files (docs/data_format.md, "The frame record" and
"Evaluation ground truth").

Every malformed input raises ``DataFormatError`` (a ``ValueError``) naming the file, the line or
token, and the field.

Pickles (GPT-Driver's formats: ``cached_nuscenes_info.pkl``, the eval_share ``gt/`` files, prediction
pickles, ``object_boxes.pkl``) are read by ONE restricted unpickler, ``load_pickle``: it admits only
the globals that numpy arrays, dtypes and scalars and the builtin containers and scalars need
(``SAFE_PICKLE_GLOBALS``). Any other global (``os.system``, ``builtins.eval``, a class of some
package...) raises ``UnsafePickleError`` (a ``DataFormatError``) naming the file and the global,
before anything it refers to is imported or called.

Writers: every file is written atomically (temp file in the target folder, then ``os.replace``);
``write_json`` / ``write_jsonl`` write strict JSON (``allow_nan=False``) and refuse a NaN or inf,
naming the file and where in the object it sits (undefined values are ``None``).

Prediction pickles (``load_predictions``): ``{token or token + "_trajectory": array | None}``, each
array one of the layouts in ``PREDICTION_SHAPES``. A wrongly shaped or non-numeric array, or one
frame under both spellings, is an error naming the first few keys (with a count); a non-finite
array is kept (``metrics.score`` counts it as a format error).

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
  when ``object_boxes.pkl`` (synthetic scenes, ``prepare``) is present. Yaw convention: the length
  axis points along (-sin yaw, cos yaw), i.e. yaw 0 = facing +y, positive yaw turns left.

``load_ground_truth`` accepts per token ``gt_traj.pkl`` (1,6,2), or (1,7,2) with t=0 first (the
leading 1 may be absent), ``gt_traj_mask.pkl`` the same layouts (the eval_share files store (1,6,2)),
the grids (1,6|7,200,200). Any other shape (a transposed (1,2,6) included), a non-numeric array, a
NaN or inf in a trajectory (or in a valid object box), a mask outside [0, 1], a token missing from a
file: ``DataFormatError`` naming the file and the token(s).
"""
from __future__ import annotations

import _compat_pickle
import importlib
import io
import json
import math
import pickle
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .files import atomic_path

GRID = 200
PACKED = GRID // 8


class DataFormatError(ValueError):
    """Malformed input file; the message names the file, the line or token, and the field."""


class UnsafePickleError(DataFormatError):
    """A pickle refers to a global outside ``SAFE_PICKLE_GLOBALS``; nothing of it was imported or run."""


def examples(items, k: int = 5) -> str:
    """The first ``k`` items, comma separated, with the count when there are more."""
    items = list(items)
    head = ", ".join(str(x) for x in items[:k])
    return head if len(items) <= k else f"{head}, ... ({len(items)} in all)"


# ----------------------------------------------------------------------------- atomic writers
def _atomic(path, write, mode: str) -> None:
    """``write(f)`` into ``path`` atomically (``planning_eval.files``), ``f`` opened with ``mode``."""
    with atomic_path(path) as tmp, open(tmp, mode, **({} if "b" in mode else {"encoding": "utf-8"})) as f:
        write(f)


def write_pickle(path, obj) -> None:
    _atomic(path, lambda f: pickle.dump(obj, f, protocol=pickle.HIGHEST_PROTOCOL), "wb")


def nonfinite_path(obj, where: str = "") -> str | None:
    """Where the first NaN / inf float of a JSON-able object sits (``"stp3.l2.avg"``, ``"[3]"``), else None."""
    if isinstance(obj, float):
        return None if math.isfinite(obj) else (where or "the top level")
    if isinstance(obj, np.ndarray) or isinstance(obj, np.floating):
        return None if np.all(np.isfinite(obj)) else (where or "the top level")
    if isinstance(obj, dict):
        items = ((f"{where}.{k}" if where else str(k), v) for k, v in obj.items())
    elif isinstance(obj, (list, tuple)):
        items = ((f"{where}[{i}]", v) for i, v in enumerate(obj))
    else:
        return None
    for sub, v in items:
        found = nonfinite_path(v, sub)
        if found is not None:
            return found
    return None


def _dumps(path, obj, what: str = "", **kw) -> str:
    """``json.dumps(allow_nan=False)``; a NaN or inf is refused naming the file and where it sits."""
    try:
        return json.dumps(obj, allow_nan=False, **kw)
    except ValueError as e:
        bad = nonfinite_path(obj)
        if bad is None:
            raise
        raise ValueError(f"{path}: refuses to write a NaN or inf float at {what}{bad} (strict JSON; "
                         "an undefined value is None)") from e


def write_json(path, obj, indent=None) -> None:
    """Strict JSON (``allow_nan=False``), written atomically; a NaN or inf is refused by name."""
    text = _dumps(path, obj, indent=indent)
    _atomic(path, lambda f: f.write(text), "w")


def write_jsonl(path, rows) -> None:
    """One strict JSON object per line, written atomically; a NaN or inf is refused by line and name."""
    def write(f):
        for i, r in enumerate(rows, 1):
            f.write(_dumps(path, r, f"line {i}: ", ensure_ascii=False) + "\n")
    _atomic(path, write, "w")


# ----------------------------------------------------------------------------- restricted unpickling
# (module, name) pairs a GPT-Driver pickle may refer to. numpy 1.x writes numpy.core.*, numpy 2.x
# numpy._core.*; pickle protocols 0-2 store bytes as _codecs.encode(str, "latin1") (and Python 2 names,
# __builtin__ for builtins, which are mapped as pickle itself maps them); protocol 5 stores
# non-contiguous arrays through _frombuffer.
SAFE_PICKLE_GLOBALS = frozenset(
    [(f"{core}.multiarray", name) for core in ("numpy.core", "numpy._core") for name in ("_reconstruct", "scalar")]
    + [(f"{core}.numeric", "_frombuffer") for core in ("numpy.core", "numpy._core")]
    + [("numpy", "ndarray"), ("numpy", "dtype")]
    + [("builtins", name) for name in ("dict", "list", "tuple", "set", "frozenset", "str", "int", "float", "bool",
                                       "bytes", "bytearray", "complex")]
    + [("collections", "OrderedDict"), ("_codecs", "encode")]
)


class _RestrictedUnpickler(pickle.Unpickler):
    """``pickle.Unpickler`` that resolves only ``SAFE_PICKLE_GLOBALS`` (see the module docstring).

    The check is made on the name that would be imported (after pickle's Python 2 name mapping), and
    only an admitted name is imported: a refused one is never imported, let alone called.
    """

    def __init__(self, file, source):
        super().__init__(file)
        self._source = source

    def find_class(self, module, name):
        module, name = _compat_pickle.NAME_MAPPING.get(
            (module, name), (_compat_pickle.IMPORT_MAPPING.get(module, module), name))
        if (module, name) not in SAFE_PICKLE_GLOBALS:
            raise UnsafePickleError(f"{self._source}: refuses to unpickle {module}.{name} "
                                    "(only numpy arrays and builtin containers are allowed)")
        sys.audit("pickle.find_class", module, name)
        return getattr(importlib.import_module(module), name)


def _unpickle(f, source):
    try:
        return _RestrictedUnpickler(f, source).load()
    except UnsafePickleError:
        raise
    except Exception as e:  # a truncated or foreign file
        raise DataFormatError(f"{source}: not a readable pickle ({type(e).__name__}: {e})") from e


def loads_pickle(data: bytes, source: str = "<bytes>"):
    """``load_pickle`` of bytes in memory; ``source`` names them in errors."""
    return _unpickle(io.BytesIO(data), source)


def load_pickle(path):
    """Read a pickle file with the restricted unpickler (numpy arrays and builtin containers only).

    Raises ``FileNotFoundError``, ``UnsafePickleError`` naming the file and the refused global, or
    ``DataFormatError`` for a file that is not a readable pickle.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such file")
    with open(path, "rb") as f:
        return _unpickle(f, path)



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
    data = load_pickle(path)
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
    Blank lines are skipped. A line that is not UTF-8 or not a JSON object of that shape is a
    ``DataFormatError`` naming the file and line.
    """
    path = Path(path)
    rows = []
    with open(path, "rb") as f:
        for lineno, raw in enumerate(f, 1):
            where = f"{path}: line {lineno}"
            try:
                line = raw.decode("utf-8")
            except UnicodeDecodeError as e:
                raise DataFormatError(
                    f"{where}: not UTF-8 text (byte {e.start}: {raw[e.start:e.start + 1]!r})") from None
            if not line.strip():
                continue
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
                if (not isinstance(m, dict) or not isinstance(m.get("role"), str)
                        or not isinstance(m.get("content"), str)):
                    raise DataFormatError(f"{where}: field 'messages[{k}]' needs string 'role' and 'content'")
            token = obj.get("token")
            if token is not None and not isinstance(token, str):
                raise DataFormatError(f"{where}: field 'token' must be a string")
            rows.append({"token": token, "messages": msgs})
    return rows


# ----------------------------------------------------------------------------- predictions
# the layouts a prediction may be stored in; (7,2) and (1,7,2) carry t=0 first, which is dropped
PREDICTION_SHAPES = ((6, 2), (1, 6, 2), (12,), (7, 2), (1, 7, 2))
_LAYOUTS = "(6,2), (1,6,2), (12,), or (7,2) / (1,7,2) with t=0 first"
_SUFFIX = "_trajectory"


def _is_numeric(a: np.ndarray) -> bool:
    return a.dtype != bool and (np.issubdtype(a.dtype, np.integer) or np.issubdtype(a.dtype, np.floating))


def _describe(value) -> str:
    """What a rejected prediction is: ``shape (2, 6)``, ``list, shape (5, 2)``, ``dtype <U3, shape (12,)``, ``str``."""
    if not isinstance(value, (np.ndarray, list, tuple)):
        return type(value).__name__
    try:
        a = np.asarray(value)
    except Exception:  # ragged nested lists and the like
        return f"ragged {type(value).__name__}"
    kind = "" if isinstance(value, np.ndarray) else f"{type(value).__name__}, "
    return f"{kind}{'' if _is_numeric(a) else f'dtype {a.dtype}, '}shape {a.shape}"


def as_trajectory(value, *, where: str = "prediction") -> np.ndarray | None:
    """One of ``PREDICTION_SHAPES`` (int or float numbers) -> (6,2) float64; None stays None.

    The shape is checked, never inferred from the size: a transposed (2,6) array is refused.
    """
    if value is None:
        return None
    try:
        a = np.asarray(value)
    except Exception as e:  # ragged nested lists and the like
        raise DataFormatError(f"{where}: not a numeric array ({e})") from e
    if not _is_numeric(a):
        raise DataFormatError(f"{where}: not an array of int or float numbers ({_describe(value)})")
    if a.shape not in PREDICTION_SHAPES:
        raise DataFormatError(f"{where}: shape {a.shape}, expected {_LAYOUTS}")
    a = a.astype(np.float64).reshape(-1, 2)
    return a[1:] if len(a) == 7 else a


def load_predictions(path) -> dict:
    """A prediction pickle ``{token or token + "_trajectory": array | None}`` -> ``{token: (6,2) | None}``.

    Refused (``DataFormatError`` naming the file and the first few keys, with a count): a frame under
    both spellings (``TOKEN`` and ``TOKEN_trajectory``), an array that is not one of
    ``PREDICTION_SHAPES`` of numbers. A non-finite prediction is kept as given (it is scored as a
    format error by ``metrics.score``); keys matching no ground-truth frame are refused there.
    """
    data = load_pickle(path)
    if not isinstance(data, dict):
        raise DataFormatError(f"{path}: expected a dict token -> (6,2) array, got {type(data).__name__}")
    out, key_of, twice, bad = {}, {}, [], []
    for key, value in data.items():
        token = key[: -len(_SUFFIX)] if isinstance(key, str) and key.endswith(_SUFFIX) else key
        if token in key_of:
            twice.append(f"{key_of[token]!r} and {key!r}")
            continue
        key_of[token] = key
        try:
            out[token] = as_trajectory(value, where=f"{path}: key {key!r}")
        except DataFormatError:
            bad.append(f"{key!r} ({_describe(value)})")
    if twice:
        raise DataFormatError(f"{path}: {len(twice)} frame(s) predicted twice (TOKEN and TOKEN{_SUFFIX} name the "
                              f"same frame): keys {examples(twice)}")
    if bad:
        raise DataFormatError(f"{path}: wrong prediction shape for {len(bad)} key(s) (accepted: {_LAYOUTS}): "
                              f"{examples(bad)}")
    return out


def write_predictions(path, predictions) -> None:
    """Write ``{token: (6,2)}`` as a GPT-Driver prediction pickle; None (format errors) is left out.

    Each array must be one of ``PREDICTION_SHAPES`` (``as_trajectory``); it is written as (6,2) float64.
    """
    write_pickle(path, {t: as_trajectory(p, where=f"{path}: token {t}")
                        for t, p in predictions.items() if p is not None})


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
    if a.dtype.kind not in "biuf":
        raise DataFormatError(f"{where}: not an array of numbers (dtype {a.dtype}, shape {a.shape})")
    if a.ndim == len(tail) + 2 and a.shape[0] == 1:
        a = a[0]
    if a.ndim != len(tail) + 1 or a.shape[1:] != tail or a.shape[0] not in (6, 7):
        t = ",".join(map(str, tail))
        raise DataFormatError(f"{where}: shape {a.shape}, expected (1,6,{t}) or (1,7,{t}) with t=0 first")
    return a[1:] if a.shape[0] == 7 else a


def trajectory_problems(traj: np.ndarray, mask: np.ndarray, tokens) -> tuple[list, list]:
    """Tokens whose (6,2) trajectory holds a NaN / inf, and tokens whose mask is not finite in [0, 1]."""
    bad_traj = ~np.isfinite(traj).all(axis=(1, 2))
    with np.errstate(invalid="ignore"):
        bad_mask = ~(np.isfinite(mask) & (mask >= 0) & (mask <= 1)).all(axis=(1, 2))
    return [t for t, b in zip(tokens, bad_traj) if b], [t for t, b in zip(tokens, bad_mask) if b]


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

    def table_of(name):
        table = load_pickle(gt_dir / name)
        if not isinstance(table, dict):
            raise DataFormatError(f"{gt_dir / name}: expected a dict token -> array, got {type(table).__name__}")
        return table

    trajs = table_of("gt_traj.pkl")
    masks = table_of("gt_traj_mask.pkl")
    tokens = list(trajs.keys()) if tokens is None else list(tokens)

    def get(table, name, tok):
        if tok not in table:
            raise DataFormatError(f"{gt_dir / name}: token {tok} missing")
        return np.asarray(table[tok])

    def stack(table, name):
        rows = [_steps6(get(table, name, t), f"{gt_dir / name}: token {t}", (2,)).astype(np.float64) for t in tokens]
        return np.stack(rows) if rows else np.zeros((0, 6, 2))

    traj, mask = stack(trajs, "gt_traj.pkl"), stack(masks, "gt_traj_mask.pkl")
    bad_traj, bad_mask = trajectory_problems(traj, mask, tokens)
    if bad_traj:
        raise DataFormatError(f"{gt_dir / 'gt_traj.pkl'}: NaN or inf in the trajectory of {len(bad_traj)} "
                              f"token(s): {examples(bad_traj)}")
    if bad_mask:
        raise DataFormatError(f"{gt_dir / 'gt_traj_mask.pkl'}: mask not finite in [0, 1] for {len(bad_mask)} "
                              f"token(s): {examples(bad_mask)}")
    gt = GroundTruth(tokens=tokens, traj=traj, mask=mask)
    if segmentation:
        for attr, name, axes in (("seg_vehicle", "planing_gt_segmentation_val", (-1,)),
                                 ("seg_vehicle_pedestrian", "vad_gt_seg.pkl", (-1, -2))):
            table = table_of(name)
            out = np.zeros((len(tokens), 6, GRID, PACKED), np.uint8)
            for i, t in enumerate(tokens):
                raw = _steps6(get(table, name, t), f"{gt_dir / name}: token {t}", (GRID, GRID))
                out[i] = pack_grid(np.flip(raw, axis=axes) > 0)
            setattr(gt, attr, out)
            del table
    boxes_path = gt_dir / "object_boxes.pkl"
    if boxes_path.is_file():
        table = load_pickle(boxes_path)
        if not isinstance(table, dict):
            raise DataFormatError(
                f"{boxes_path}: expected a dict token -> {{'boxes', 'valid'}}, got {type(table).__name__}")
        gt.boxes, gt.box_valid = stack_boxes([_box_entry(table, boxes_path, t) for t in tokens])
    return gt


def _box_entry(table: dict, path, tok):
    if tok not in table:
        raise DataFormatError(f"{path}: token {tok} missing")
    e = table[tok]
    if not isinstance(e, dict):
        raise DataFormatError(f"{path}: token {tok}: expected a dict with 'boxes' and 'valid', got {type(e).__name__}")
    boxes, valid = np.asarray(e.get("boxes")), np.asarray(e.get("valid"))
    if boxes.ndim != 3 or boxes.shape[0] != 6 or boxes.shape[2] != 5 or valid.shape != boxes.shape[:2]:
        raise DataFormatError(f"{path}: token {tok}: field 'boxes' must be (6,M,5) with 'valid' (6,M), "
                              f"got {boxes.shape} / {valid.shape}")
    if boxes.dtype.kind not in "iuf" or valid.dtype.kind not in "biu":
        raise DataFormatError(f"{path}: token {tok}: fields 'boxes' / 'valid' must be numbers, "
                              f"got dtype {boxes.dtype} / {valid.dtype}")
    if not np.isfinite(boxes[valid.astype(bool)]).all():
        raise DataFormatError(f"{path}: token {tok}: field 'boxes' holds a NaN or inf on a valid step")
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
