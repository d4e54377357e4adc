"""Writing files so that a reader never sees half of one: a temporary sibling ``.<name>.tmp``,
renamed into place in one `os.replace`; appended lines flushed to disk before the call returns.
"""

from __future__ import annotations

import contextlib
import os
from collections.abc import Iterator
from pathlib import Path

__all__ = ["TMP_SUFFIX", "temporary_name", "atomic_write", "atomic_path", "append_line"]

TMP_SUFFIX = ".tmp"


def temporary_name(path: str | os.PathLike) -> Path:
    """The temporary sibling an atomic write of `path` uses: ``.<name>.tmp`` beside it."""
    path = Path(path)
    return path.with_name(f".{path.name}{TMP_SUFFIX}")


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike) -> Iterator[Path]:
    """A temporary path to write `path`'s content to; renamed onto `path` when the block ends
    without an exception, removed when it raises."""
    tmp = temporary_name(path)
    try:
        yield tmp
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def atomic_write(path: str | os.PathLike, data: bytes | str) -> Path:
    """Write `data` (str as UTF-8) to `path` atomically; returns `path`."""
    with atomic_path(path) as tmp:
        tmp.write_bytes(data.encode("utf-8") if isinstance(data, str) else data)
    return Path(path)


def append_line(path: str | os.PathLike, line: str) -> None:
    """Append one line (a newline is added) in a single write, flushed to disk: an interrupted
    append can only tear the file's last line."""
    fd = os.open(path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
    try:
        os.write(fd, (line + "\n").encode("utf-8"))
        os.fsync(fd)
    finally:
        os.close(fd)
