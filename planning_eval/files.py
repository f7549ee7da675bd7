"""Atomic file writes: the one helper every writer of the project uses (standard library only).

``with atomic_path(dest) as tmp:`` yields a temporary path beside ``dest`` (``.NAME.tmp-XXXX``, in
the same folder, so the final move is a rename on one file system); the caller writes ``tmp`` by
any means (``open``, ``safetensors.save_file``, ``fig.savefig``, a hard link). On success the file
gets the mode a plain ``open`` would give under the process's umask (temporary files are created
owner-only) and is moved into place with ``os.replace``: a reader sees the old file or the new
one, never half of one. On failure the temporary file is removed, ``dest`` is untouched, and a
full disk (ENOSPC, EDQUOT) is restated to name what was being written.

``atomic_write_text`` and ``atomic_write_bytes`` are the two common cases. It lives in
``planning_eval`` (the lowest package that writes files) so that ``distill`` can use it too
without an import pointing upwards; ``distill.training.run_dir`` removes ``.NAME.tmp-*`` leftovers of a
killed process.
"""
from __future__ import annotations

import contextlib
import errno
import os
import tempfile
from pathlib import Path

__all__ = ["atomic_path", "atomic_write_text", "atomic_write_bytes", "umask_mode", "disk_full", "DirectoryLock",
           "writable_directory"]

_FULL = {errno.ENOSPC, getattr(errno, "EDQUOT", errno.ENOSPC)}


def umask_mode(directory: bool = False) -> int:
    """The mode a plain ``open`` / ``mkdir`` gives under the process's umask."""
    mask = os.umask(0)
    os.umask(mask)
    return (0o777 if directory else 0o666) & ~mask


def disk_full(e: BaseException, path) -> BaseException:
    """An ``OSError`` of a full disk restated to name ``path`` (an outer writer's path replaces an
    inner one: a checkpoint is named rather than its temporary file); any other exception unchanged."""
    if isinstance(e, OSError) and e.errno in _FULL:
        return OSError(e.errno, f"no space left on the device while writing {path}; nothing there was replaced "
                                "(what was written before is intact); free space and run again")
    return e


@contextlib.contextmanager
def atomic_path(dest, *, chmod: bool = True):
    """Yield a temporary path beside ``dest``; move it to ``dest`` when the block succeeds.
    ``chmod=False`` keeps the temporary's mode (a hard link placed there shares its source's)."""
    dest = Path(dest)
    dest.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=dest.parent, prefix=f".{dest.name}.tmp-")
    os.close(fd)
    try:
        yield tmp
        if chmod:
            os.chmod(tmp, umask_mode())
        os.replace(tmp, dest)
    except BaseException as e:
        if os.path.lexists(tmp):
            os.unlink(tmp)
        err = disk_full(e, dest)
        if err is e:
            raise
        raise err from None


def atomic_write_text(dest, text: str) -> None:
    """``dest`` holds ``text`` (UTF-8), written atomically."""
    with atomic_path(dest) as tmp, open(tmp, "w", encoding="utf-8") as f:
        f.write(text)


def atomic_write_bytes(dest, data: bytes) -> None:
    """``dest`` holds ``data``, written atomically."""
    with atomic_path(dest) as tmp, open(tmp, "wb") as f:
        f.write(data)


class DirectoryLock:
    """An exclusive hold on a directory for one process: ``flock`` on ``DIR/.lock``, which records
    the holder's pid. The kernel releases it when the process ends, however it ends (a killed run
    leaves no stale lock); ``release`` ends it earlier. The file itself is left in place: removing it
    would let a third process lock a new file while a second still waits on the old one."""

    NAME = ".lock"

    def __init__(self, directory, what: str = "directory"):
        import fcntl

        self.path = os.path.join(os.fspath(directory), self.NAME)
        self._fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(self._fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = os.pread(self._fd, 64, 0).decode(errors="replace").strip()
            os.close(self._fd)
            self._fd = None
            who = f"pid {holder}" if holder.isdigit() else "another process"
            raise RuntimeError(f"{what} {directory} is in use by {who} (it holds {self.path}); wait for it to "
                               "end, or use another directory") from None
        except OSError as e:
            os.close(self._fd)
            self._fd = None
            raise OSError(e.errno, f"cannot lock {self.path}: {e.strerror} (a file system without flock?)") from None
        os.ftruncate(self._fd, 0)
        os.pwrite(self._fd, f"{os.getpid()}\n".encode(), 0)

    @property
    def held(self) -> bool:
        return self._fd is not None

    def release(self) -> None:
        if self._fd is not None:
            os.close(self._fd)  # closing the descriptor drops the flock
            self._fd = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.release()

    def __del__(self):
        self.release()


def writable_directory(path, flag: str = "--out") -> Path:
    """``path`` as a directory this process can write into, created if missing; checked before any
    work so that a result is never computed only to fail at its write. Raises naming ``flag``."""
    p = Path(path)
    if p.exists() and not p.is_dir():
        raise NotADirectoryError(f"{flag} {p}: exists and is not a directory")
    try:
        p.mkdir(parents=True, exist_ok=True)
        fd, probe = tempfile.mkstemp(dir=p, prefix=".write-probe-")
        os.close(fd)
        os.unlink(probe)
    except OSError as e:
        raise PermissionError(f"{flag} {p}: cannot write there ({e.strerror or e}); choose a writable folder") from None
    return p
