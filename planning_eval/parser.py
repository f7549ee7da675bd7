"""Parsing a model's answer into a (6,2) trajectory (docs/data_format.md, "Parsing a model's answer").

1. ``parse_trajectory`` (strict, the project's rule): the answer's last ``Trajectory:`` header must be
   followed (whitespace only) by one bracketed list of exactly 6 ``(x,y)`` pairs of finite decimal
   numbers, and nothing but whitespace may follow the list. Anything else is a format error.
2. ``parse_trajectory_lenient`` (reported separately, never mixed into the strict numbers): the
   original GPT-Driver rule (``ast.literal_eval`` of the last non-empty line), else the last
   bracketed list of exactly 6 finite pairs anywhere in the text.
"""
from __future__ import annotations

import ast
import re
from typing import Mapping

import numpy as np

_NUM = r"[-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?"
_PAIR = rf"\(\s*({_NUM})\s*,\s*({_NUM})\s*\)"
_LIST = rf"\[\s*{_PAIR}(?:\s*,\s*{_PAIR})*\s*\]"
_PAIR_RE = re.compile(_PAIR)
_LIST_RE = re.compile(_LIST)
_STRICT_RE = re.compile(rf"Trajectory:[ \t]*\r?\n?\s*({_LIST})\s*\Z")


def _points(list_text: str) -> np.ndarray | None:
    pairs = _PAIR_RE.findall(list_text)
    if len(pairs) != 6:
        return None
    out = np.array([[float(x), float(y)] for x, y in pairs], dtype=np.float64)  # (6, 2)
    return out if np.all(np.isfinite(out)) else None


def parse_trajectory(text: str) -> np.ndarray | None:
    """Strict parse: a (6,2) float64 array, or None for a format error."""
    if not isinstance(text, str):
        raise TypeError(f"text must be a str, got {type(text).__name__}")
    start = text.rfind("Trajectory:")
    if start < 0:
        return None
    m = _STRICT_RE.match(text, start)
    return _points(m.group(1)) if m else None


def _literal_points(line: str) -> np.ndarray | None:
    try:
        value = ast.literal_eval(line)
    except (ValueError, SyntaxError, TypeError, MemoryError, RecursionError):
        return None
    try:
        out = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        return None
    if out.shape != (6, 2) or not np.all(np.isfinite(out)):
        return None
    return out


def parse_trajectory_lenient(text: str) -> np.ndarray | None:
    """Lenient parse: last line by ``ast.literal_eval``, else the last bracketed 6-pair list."""
    if not isinstance(text, str):
        raise TypeError(f"text must be a str, got {type(text).__name__}")
    lines = [ln.strip() for ln in text.splitlines() if ln.strip()]
    if lines:
        out = _literal_points(lines[-1])
        if out is not None:
            return out
    for m in reversed(list(_LIST_RE.finditer(text))):
        out = _points(m.group(0))
        if out is not None:
            return out
    return None


def parse_answers(answers: Mapping[str, str]) -> dict:
    """Parse ``{token: answer text}`` both ways.

    Returns ``{"strict": {token: array|None}, "lenient": {token: array|None}, "n": int,
    "strict_errors": int, "lenient_errors": int}``.
    """
    strict = {k: parse_trajectory(v) for k, v in answers.items()}
    lenient = {k: (strict[k] if strict[k] is not None else parse_trajectory_lenient(v)) for k, v in answers.items()}
    return {
        "strict": strict,
        "lenient": lenient,
        "n": len(answers),
        "strict_errors": sum(v is None for v in strict.values()),
        "lenient_errors": sum(v is None for v in lenient.values()),
    }
