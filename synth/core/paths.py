"""Confinement of paths built from user data: safe names, and resolved paths that stay in their root.

Every folder or file name that toothbench builds from something a user wrote (a scene, suite or
method name, a manifest's sample id or file key) is checked against `SAFE_NAME` when it is read, and
every path joined from such names is resolved and checked to lie inside its root before it is read,
written or deleted (`confined`). A name like ``../../elsewhere`` or ``/etc`` is refused with an
`InputError` naming the field and the rule.
"""

from __future__ import annotations

import os
import re
from pathlib import Path

from synth.core.errors import InputError

__all__ = ["SAFE_NAME", "SAFE_NAME_RULE", "is_safe_name", "safe_name", "confined", "read_toml", "shared_root",
           "output_file", "is_file", "is_dir"]

#: A plain file or folder name: starts with a letter or digit, then letters, digits, '.', '_', '-';
#: at most 128 characters. No separators, no '..', no hidden names, no spaces.
SAFE_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]{0,127}")
SAFE_NAME_RULE = ("a plain name: a letter or digit, then letters, digits, '.', '_' or '-' "
                  "(at most 128 characters, no '/' and no '..')")


def is_safe_name(value: object) -> bool:
    """Whether `value` is a str that `SAFE_NAME` matches in full."""
    return isinstance(value, str) and SAFE_NAME.fullmatch(value) is not None and ".." not in value


def safe_name(value: object, *, what: str) -> str:
    """`value` if it is a safe plain name (`SAFE_NAME`), else an error naming `what`.

    Parameters
    ----------
    value : object
        The name as read (a str is expected).
    what : str
        Where it came from, for the message (``"scene name"``, ``"manifest.jsonl line 3: id"``).

    Returns
    -------
    str

    Raises
    ------
    InputError
        If `value` is not a str or not a plain name.
    """
    if not is_safe_name(value):
        raise InputError(f"{what} {value!r} is not {SAFE_NAME_RULE}")
    return value  # type: ignore[return-value]


def confined(root: str | os.PathLike, *parts: str, what: str = "path") -> Path:
    """``root / parts...``, refused unless it resolves (symlinks followed) to a path inside `root`.

    Parameters
    ----------
    root : path
        The folder the result must stay inside.
    *parts : str
        Components joined onto `root`.
    what : str
        What the path is, for the message.

    Returns
    -------
    Path
        The joined path (not resolved: messages show what the user wrote).

    Raises
    ------
    InputError
        If the resolved path is not `root` itself or inside it.
    """
    root = Path(root)
    path = root.joinpath(*parts)
    real_root = root.resolve()
    real = path.resolve()
    if real != real_root and real_root not in real.parents:
        raise InputError(f"{what} {path} resolves to {real}, outside {real_root}; names from user "
                         f"data must be {SAFE_NAME_RULE}")
    return path


def is_file(path: str | os.PathLike) -> bool:
    """`Path.is_file`, but False for a name the file system refuses (too long, say) instead of an
    OSError: a user's path that cannot exist is simply not there."""
    try:
        return Path(path).is_file()
    except (OSError, ValueError):  # ENAMETOOLONG; an embedded NUL
        return False


def is_dir(path: str | os.PathLike) -> bool:
    """`Path.is_dir`, False for a name the file system refuses (as `is_file`)."""
    try:
        return Path(path).is_dir()
    except (OSError, ValueError):
        return False


def read_toml(path: str | os.PathLike, *, what: str = "file") -> dict:
    """A TOML file a user wrote (scene, suite, tolerances, sweep), parsed.

    Raises
    ------
    InputError
        If it is missing, not a regular file, not UTF-8 text, or not valid TOML.
    """
    import tomllib

    path = Path(path)
    if not path.is_file():
        raise InputError(f"{what} {path} does not exist or is not a file")
    try:
        return tomllib.loads(path.read_bytes().decode("utf-8"))
    except UnicodeDecodeError as error:
        raise InputError(f"{path} is not UTF-8 text (byte {error.start}); expected a TOML {what}") from None
    except tomllib.TOMLDecodeError as error:
        raise InputError(f"{path} is not valid TOML: {error}") from None


def shared_root() -> Path:
    """The shared data folder: $TOOTHBENCH_SHARED, else ../shared beside the repository."""
    root = os.environ.get("TOOTHBENCH_SHARED")
    return Path(root) if root else Path(__file__).resolve().parents[3] / "shared"


def output_file(path: str | os.PathLike, *, suffixes: tuple[str, ...], what: str = "--out") -> Path:
    """An output file's path, its folder created as every command creates its output folders.

    Parameters
    ----------
    path : path
        Where the command will write.
    suffixes : tuple of str
        Accepted endings, lower case with the dot (``(".npz",)``).
    what : str
        The option or field it came from, for the message.

    Returns
    -------
    Path
        `path`; its parent folders exist.

    Raises
    ------
    InputError
        If `path` is a folder, has another suffix, or a part of its folder is a file.
    """
    path = Path(path)
    if path.is_dir():
        raise InputError(f"{what} {path} is a folder; give a file path ending in {' or '.join(suffixes)}")
    if path.suffix.lower() not in suffixes:
        raise InputError(f"{what} {path} should end in {' or '.join(suffixes)}")
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
    except (FileExistsError, NotADirectoryError):
        raise InputError(f"{what} {path}: {path.parent} cannot be a folder, a part of it is a file") from None
    return path
