"""Atomic file writes: the one helper every module that writes a result uses.

A result file (checkpoint, metrics, predictions, index cache, HDF5 sequence) is
written to a temporary sibling ``.<name>.tmp<pid>`` and moved over the target
with :func:`os.replace`, so a reader sees either the old file or the new one,
never half of one.  A process killed mid-write (SIGKILL, power loss) leaves its
temporary behind; :func:`remove_stale_temporaries` deletes those whose writing
process is gone, and :func:`atomic_path` calls it before every write.
"""

from __future__ import annotations

import contextlib
import os
import re
from pathlib import Path
from typing import Iterator, Union

__all__ = ["atomic_path", "atomic_write_text", "atomic_write_bytes", "remove_stale_temporaries"]

PathLike = Union[str, os.PathLike]


def _tmp_name(path: Path, pid: int) -> Path:
    return path.with_name(f".{path.name}.tmp{pid}")


def _pid_alive(pid: int) -> bool:
    if pid == os.getpid():
        return True
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # exists, owned by someone else
        return True
    except OSError:
        return False
    return True


def remove_stale_temporaries(path: PathLike) -> int:
    """Delete ``.<name>.tmp<pid>`` siblings of ``path`` left by dead processes; returns how many."""
    path = Path(path)
    pattern = re.compile(re.escape(f".{path.name}.tmp") + r"(\d+)$")
    removed = 0
    try:
        siblings = list(path.parent.iterdir())
    except OSError:
        return 0
    for p in siblings:
        m = pattern.match(p.name)
        if m and not _pid_alive(int(m.group(1))):
            with contextlib.suppress(OSError):
                p.unlink()
                removed += 1
    return removed


@contextlib.contextmanager
def atomic_path(path: PathLike) -> Iterator[Path]:
    """``with atomic_path(p) as tmp: write(tmp)`` -- ``tmp`` replaces ``p`` only if the block succeeds.

    The parent folder is created if needed.  On an exception the temporary is
    removed and ``p`` is left as it was.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    remove_stale_temporaries(path)
    tmp = _tmp_name(path, os.getpid())
    try:
        yield tmp
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            with contextlib.suppress(OSError):
                tmp.unlink()


def atomic_write_bytes(path: PathLike, data: bytes) -> Path:
    """Write ``data`` to ``path`` atomically (flushed and fsynced before the rename)."""
    path = Path(path)
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
    return path


def atomic_write_text(path: PathLike, text: str) -> Path:
    """Write ``text`` (UTF-8) to ``path`` atomically."""
    return atomic_write_bytes(path, text.encode("utf-8"))
