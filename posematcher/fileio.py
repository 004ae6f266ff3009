"""Atomic file writes, the package's one home for them (checkpoints, run configs and logs, BOP JSONs, weights).

Imports nothing of posematcher, so every layer (``data``, ``train``, ``eval``, ...) may use it.  A file is written
to a hidden temporary file in the same directory, flushed and fsync'ed, then renamed over its final name with
:func:`os.replace` (atomic on POSIX): readers see the old content or the complete new one, never a torn file; a
crash leaves at worst a stray ``.NAME.tmp-*`` file.

Example:
    >>> import tempfile, pathlib
    >>> p = pathlib.Path(tempfile.mkdtemp()) / "a.json"
    >>> atomic_write_text(p, "{}"); p.read_text()
    '{}'
"""
from __future__ import annotations

import os
import uuid
from pathlib import Path
from typing import Callable

__all__ = ["atomic_write", "atomic_write_bytes", "atomic_write_text"]


def _fsync_dir(d: Path) -> None:
    try:
        fd = os.open(d, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def atomic_write(path: str | Path, write: Callable[[Path], object]) -> None:
    """Runs ``write(tmp_path)`` then fsyncs and renames ``tmp_path`` onto ``path`` (parents are created); the
    temp file is removed on any error, so ``path`` is either its old content or the complete new one."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}-{uuid.uuid4().hex[:8]}")
    try:
        write(tmp)
        with open(tmp, "rb+") as fh:
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        try:
            tmp.unlink()
        except FileNotFoundError:
            pass
        raise
    _fsync_dir(path.parent)


def atomic_write_bytes(path: str | Path, data: bytes) -> None:
    """Writes ``data`` to ``path`` atomically (:func:`atomic_write`)."""
    atomic_write(path, lambda p: p.write_bytes(data))


def atomic_write_text(path: str | Path, text: str) -> None:
    """Writes ``text`` (UTF-8) to ``path`` atomically (:func:`atomic_write`)."""
    atomic_write_bytes(path, text.encode())
