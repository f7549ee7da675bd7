"""Live curves (``train.tensorboard``): the numbers of each ``metrics.jsonl`` record as TensorBoard
scalars in ``RUN/tb/``, written on rank 0; ``metrics.jsonl`` stays the record of the run.

Contract:
  1. Every field of a record whose value is a number (not a bool, not None) becomes the scalar of
     the same name at global step ``record["step"]``; ``step`` itself is the axis.
  2. ``torch.utils.tensorboard`` is imported when the writer opens, and only then: without the
     optional ``tensorboard`` package (``pip install 'drive-distill[tensorboard]'``) ``open_curves``
     logs one line and returns None, and the run goes on.
  3. A run that starts at step ``start`` (0, or a resumed step) hides the events of steps past it
     that an earlier run left in ``RUN/tb/`` (SummaryWriter's ``purge_step``), so the curves show
     the steps that ``metrics.jsonl`` keeps.
"""
from __future__ import annotations

import os

__all__ = ["Curves", "open_curves", "TB_DIR"]

TB_DIR = "tb"


class Curves:
    """A ``SummaryWriter`` fed one metrics record per step."""

    def __init__(self, writer):
        self.writer = writer

    def add(self, rec: dict) -> None:
        step = int(rec["step"])
        for name, value in rec.items():
            if name != "step" and isinstance(value, (int, float)) and not isinstance(value, bool):
                self.writer.add_scalar(name, value, step)

    def close(self) -> None:
        self.writer.close()


def open_curves(out: str, start: int, log=print) -> Curves | None:
    """The writer of ``out/tb`` for a run whose first step is ``start + 1``, or None (logged)
    when the tensorboard package is missing."""
    try:
        # imported here: the package is an optional extra, and importing it costs about a second
        from torch.utils import tensorboard as tb
    except ImportError as e:
        log(f"train.tensorboard=true, but TensorBoard is not available ({e}): no curves are written, the run "
            "goes on (pip install 'drive-distill[tensorboard]'); metrics.jsonl has every step")
        return None
    return Curves(tb.SummaryWriter(log_dir=os.path.join(out, TB_DIR), purge_step=start + 1, flush_secs=10))
