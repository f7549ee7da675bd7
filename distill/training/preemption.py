"""Preemption: the signals a scheduler sends before it kills a job end the run at a step boundary.

Contract (the trainer's side is in docs/training.md, "Preemption"):
  1. ``PreemptionWatch(signals)`` installs, for each signal named in ``train.preempt_signals``, a
     handler that only records it, so whatever runs (a rollout, a collective, a checkpoint write)
     finishes; ``close`` puts the previous handlers back.
  2. ``agreed(d)`` at a step boundary: one all-reduce of each rank's flag, so that every rank stops
     after the same step, whether the signal reached one rank, all, or each at another time.
  3. The trainer then writes a resumable checkpoint (the normal atomic path) and raises
     ``Preempted``: a ``SystemExit`` whose status is ``EXIT_PREEMPTED``, after logging
     ``resume_line``.
"""
from __future__ import annotations

import signal
import threading

import torch

from distill.training import distributed as dd

__all__ = ["EXIT_PREEMPTED", "Preempted", "PreemptionWatch", "signal_number", "resume_line", "ignore_signals"]

EXIT_PREEMPTED = 75  # sysexits.h EX_TEMPFAIL: a temporary failure, the same command may run again
_UNCATCHABLE = ("SIGKILL", "SIGSTOP")


def signal_number(name: str) -> signal.Signals:
    """The signal called ``name`` (``"SIGTERM"``); ValueError for a name that is none, or one no
    handler can catch (SIGKILL, SIGSTOP)."""
    sig = getattr(signal.Signals, name, None) if isinstance(name, str) and name.startswith("SIG") else None
    if sig is None or name in _UNCATCHABLE:
        raise ValueError(f"{name!r} is not a signal that a handler can catch (e.g. SIGTERM, SIGUSR1)")
    return sig


class Preempted(SystemExit):
    """The run stopped for a preemption signal after ``step`` with ``checkpoint`` written; the
    process exits with ``EXIT_PREEMPTED`` when nothing catches it."""

    def __init__(self, signal_name: str, step: int, checkpoint: str):
        super().__init__(EXIT_PREEMPTED)
        self.signal_name, self.step, self.checkpoint = signal_name, step, checkpoint


def resume_line(signal_name: str, step: int, total: int, checkpoint: str, out: str) -> str:
    """What rank 0 logs as the run stops for a preemption signal."""
    return (f"preempted by {signal_name}: stopped after step {step} of {total} with the resumable checkpoint "
            f"{checkpoint}; resume with the same command plus --resume {out} (exit status {EXIT_PREEMPTED})")


def ignore_signals(signals) -> None:
    """Ignore ``signals`` (names) from now on: for a process that exits after ``Preempted``, whose
    state is on disk. torchrun, once a first rank has exited, sends SIGTERM to the others; ignored,
    it lets each of them exit with ``EXIT_PREEMPTED`` too instead of dying in its teardown."""
    if threading.current_thread() is threading.main_thread():
        for name in signals:
            signal.signal(signal_number(name), signal.SIG_IGN)


def _ranks(ranks: list[int]) -> str:
    """``[3]`` -> "rank 3", ``[0, 1, 2, 5]`` -> "ranks 0-2, 5"."""
    runs, start = [], ranks[0]
    for i, r in enumerate(ranks):
        if i + 1 == len(ranks) or ranks[i + 1] != r + 1:  # the end of a run of consecutive ranks
            runs.append(f"{start}-{r}" if r > start else str(r))
            start = ranks[i + 1] if i + 1 < len(ranks) else None
    return ("rank " if len(ranks) == 1 else "ranks ") + ", ".join(runs)


class PreemptionWatch:
    """Records the first of ``signals`` (names) that arrives, from installation to ``close``.
    Outside the main thread (where Python cannot install handlers) it installs nothing and says
    so through ``log``."""

    def __init__(self, signals, log=print):
        self.received: str | None = None
        self._previous: dict[signal.Signals, object] = {}
        sigs = [signal_number(n) for n in signals]
        if sigs and threading.current_thread() is not threading.main_thread():
            log("train.preempt_signals: no handlers installed (the run is not in the main thread); a "
                "preemption signal takes its default action")
            return
        for sig in sigs:
            self._previous[sig] = signal.signal(sig, self._handler)

    def _handler(self, signum, frame) -> None:
        if self.received is None:
            self.received = signal.Signals(signum).name

    def agreed(self, d) -> str | None:
        """Collective (every rank, at the same step boundary): None when no rank received a signal,
        else what was received ("SIGTERM"; with ranks "SIGTERM on every rank", "SIGTERM on rank 1, SIGUSR1
        on ranks 0, 2-3")."""
        if not self._previous:
            return None
        mine = int(signal.Signals[self.received]) if self.received else 0
        if not d.enabled:
            return self.received
        got = torch.zeros(d.world_size, dtype=torch.int64, device=d.device)
        got[d.rank] = mine
        got = dd.all_reduce_sum(got, d).tolist()
        if not any(got):
            return None
        if len(set(got)) == 1:
            return f"{signal.Signals(got[0]).name} on every rank"
        return ", ".join(f"{signal.Signals(n).name} on {_ranks([r for r, m in enumerate(got) if m == n])}"
                         for n in sorted(set(got) - {0}))

    def close(self) -> None:
        for sig, old in self._previous.items():
            signal.signal(sig, old)
        self._previous.clear()

    def __enter__(self) -> "PreemptionWatch":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
