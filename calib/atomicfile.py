"""Atomic text-file writes: a temp file in the target's directory, fsync, ``os.replace``,
fsync of the directory. A failure (or an exception in the ``with`` body) leaves the previous
file untouched and no temp file behind; a crash at any moment leaves either the old or the
new file, never a torn one."""

from __future__ import annotations

import contextlib
import os
import tempfile
from typing import Iterator, TextIO

__all__ = ["atomic_text_writer", "same_file", "temp_file_pattern"]


def temp_file_pattern(path: str | os.PathLike) -> str:
    """The glob (in the target's directory) of the temp files :func:`atomic_text_writer`
    makes for ``path``: what a killed write leaves behind."""
    return f".{os.path.basename(os.fspath(path))}.*.tmp"


def same_file(a: str | os.PathLike, b: str | os.PathLike) -> bool:
    """``a`` and ``b`` name the same file (the same inode when both exist, else the same
    resolved path): writing one would overwrite the other."""
    try:
        return os.path.samefile(a, b)
    except OSError:
        return os.path.realpath(a) == os.path.realpath(b)


@contextlib.contextmanager
def atomic_text_writer(path: str | os.PathLike, newline: str | None = None) -> Iterator[TextIO]:
    """``with atomic_text_writer(p) as f: f.write(...)``; the file appears at ``p`` on exit.

    Raises OSError (with ``filename`` set where the OS gives it) when it cannot write.
    """
    path = os.fspath(path)
    directory = os.path.dirname(os.path.abspath(path))
    # named as temp_file_pattern() says
    fd, tmp = tempfile.mkstemp(dir=directory, prefix="." + os.path.basename(path) + ".", suffix=".tmp")
    try:
        with os.fdopen(fd, "w", newline=newline, encoding="utf-8") as f:
            os.fchmod(f.fileno(), 0o644)
            yield f
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
        tmp = None
        dfd = os.open(directory, os.O_RDONLY)
        try:
            os.fsync(dfd)
        finally:
            os.close(dfd)
    finally:
        if tmp is not None:
            try:
                os.unlink(tmp)
            except OSError:
                pass
