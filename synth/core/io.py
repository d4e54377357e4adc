"""Writing files so that a reader never sees half of one: a temporary sibling ``.<name>.tmp``,
renamed into place in one `os.replace`; appended lines flushed to disk before the call returns; and
whole folders built in a hidden sibling and renamed into place (`staged_folder`).
"""

from __future__ import annotations

import contextlib
import os
import shutil
import tempfile
from collections.abc import Callable, Iterator
from pathlib import Path

from synth.core.errors import InputError

__all__ = ["TMP_SUFFIX", "temporary_name", "atomic_write", "atomic_path", "append_line", "staged_folder"]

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


@contextlib.contextmanager
def staged_folder(out: str | os.PathLike, *, tag: str, taken: Callable[[OSError], str]) -> Iterator[Path]:
    """A new hidden sibling of `out` (``.<name>.<random>.<tag>``) to build a folder in: renamed onto
    `out` (missing, or still empty) when the block succeeds, removed when it raises (Ctrl-C
    included). A process killed outright leaves the sibling, never a half-built `out`.

    Parameters
    ----------
    out : path
        The folder to make; its parent is created.
    tag : str
        The sibling's last suffix (what is being built: ``export-partial``, ``merging``).
    taken : callable(OSError) -> str
        The message when the rename fails (something wrote into `out` meanwhile).

    Raises
    ------
    InputError
        With `taken`'s message, if `out` cannot be replaced.
    """
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.", suffix=f".{tag}", dir=out.parent))
    try:
        umask = os.umask(0)
        os.umask(umask)
        tmp.chmod(0o777 & ~umask)  # mkdtemp's 0700 would outlive the rename
        yield tmp
        try:
            os.replace(tmp, out)  # onto a missing or still-empty folder
        except OSError as error:
            raise InputError(taken(error)) from None
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
