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
without an import pointing upwards; ``distill.run_dir`` removes ``.NAME.tmp-*`` leftovers of a
killed process.
"""
from __future__ import annotations

import contextlib
import errno
import os
import tempfile
from pathlib import Path

__all__ = ["atomic_path", "atomic_write_text", "atomic_write_bytes", "umask_mode", "disk_full"]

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
