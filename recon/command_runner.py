"""External programs from command templates: placeholders filled per argument, run without a shell.

A template such as ``"{python} my_method.py {image} {out}"`` is split like a shell line
(`shlex.split`) BEFORE its placeholders are filled, so a path with spaces stays one argument and no
shell is involved. The caller names the placeholders it offers (the reconstruction methods of
`recon.methods` and the external highlight-removal method of `recon.highlight_methods.command` offer
different ones) and maps them to values for each run; `run_command` then runs the argument list with
a timeout and raises one `CommandError` for every way the program can fail.
"""

from __future__ import annotations

import os
import shlex
import string
import subprocess
from collections.abc import Iterable, Mapping, Sequence

from synth.core.errors import InputError

__all__ = ["CommandError", "parse_template", "fill_template", "run_command", "text_tail"]


class CommandError(RuntimeError):
    """An external program failed: it could not be started, ran past its timeout or exited non-zero.

    Attributes
    ----------
    argv : list of str
        The argument list that was run.
    returncode : int or None
        The exit status (None when the program did not start or was killed at the timeout).
    stderr : str
        The tail of the program's standard error (`text_tail`), "" when there is none.
    """

    def __init__(self, message: str, *, argv: Sequence[str], returncode: int | None = None,
                 stderr: str = ""):
        super().__init__(message)
        self.argv, self.returncode, self.stderr = list(argv), returncode, stderr


def text_tail(text: str, limit: int = 2000) -> str:
    """`text` stripped, cut to its last `limit` characters (marked by a leading "...")."""
    text = text.strip()
    return text if len(text) <= limit else "..." + text[-limit:]


def parse_template(template: str, placeholders: Iterable[str], *, what: str) -> list[str]:
    """Split a command template into its arguments and check its placeholders.

    Parameters
    ----------
    template : str
        E.g. ``"{python} my_method.py {image} {out}"``; a literal brace is written ``{{`` or ``}}``.
    placeholders : iterable of str
        The placeholder names the caller fills.
    what : str
        What the template belongs to, the start of every error message (e.g. ``"method 'm'"``).

    Returns
    -------
    list of str
        The arguments, placeholders not yet filled (`fill_template`).

    Raises
    ------
    InputError
        If the template cannot be split (unbalanced quotes), is empty, has a malformed placeholder or
        names one not in `placeholders`.
    """
    try:
        args = shlex.split(template)
    except ValueError as error:
        raise InputError(f"{what}: command {template!r} cannot be split into arguments: {error}") from None
    if not args:
        raise InputError(f"{what}: the command is empty")
    known = set(placeholders)
    for arg in args:
        try:
            names = {f for _, f, _, _ in string.Formatter().parse(arg) if f is not None}
        except ValueError as error:
            raise InputError(f"{what}: bad placeholder in {arg!r}: {error}; "
                             "write a literal brace as {{ or }}") from None
        unknown = sorted(names - known)
        if unknown:
            raise InputError(f"{what}: unknown placeholder(s) {unknown} in command {template!r}; "
                             f"known: {', '.join(sorted(known))}")
    return args


def fill_template(args: Sequence[str], values: Mapping[str, object]) -> list[str]:
    """The arguments of `parse_template` with every placeholder replaced by ``str(values[name])``."""
    return [arg.format(**{k: str(v) for k, v in values.items()}) for arg in args]


def run_command(argv: Sequence[str], *, timeout_s: float, cwd: str | os.PathLike | None = None,
                env: Mapping[str, str] | None = None) -> subprocess.CompletedProcess:
    """Run `argv` (no shell), capturing its output as text.

    Parameters
    ----------
    argv : sequence of str
    timeout_s : float
        Seconds before the program is killed.
    cwd : path, optional
        Working folder (default the current one).
    env : mapping, optional
        The program's whole environment (default this process's).

    Returns
    -------
    subprocess.CompletedProcess
        Of a program that exited 0.

    Raises
    ------
    CommandError
        If the program cannot be started, runs past `timeout_s` or exits non-zero; the message holds
        the exit status, the tail of its stderr and the command line.
    """
    argv = list(argv)
    try:
        done = subprocess.run(argv, cwd=cwd, env=dict(env) if env is not None else None, capture_output=True,
                              text=True, timeout=timeout_s)
    except subprocess.TimeoutExpired as error:
        stderr = error.stderr.decode(errors="replace") if isinstance(error.stderr, bytes) else (
            error.stderr or "")
        tail = text_tail(stderr)
        raise CommandError(f"timed out after {timeout_s:g} s" + (f"; stderr: {tail}" if tail else "")
                           + f"; command: {shlex.join(argv)}", argv=argv, stderr=tail) from None
    except OSError as error:
        raise CommandError(f"could not start {argv[0]!r}: {error}", argv=argv) from None
    if done.returncode != 0:
        tail = text_tail(done.stderr)
        raise CommandError(f"exit status {done.returncode}; stderr: {tail or '(empty)'}; "
                           f"command: {shlex.join(argv)}", argv=argv, returncode=done.returncode,
                           stderr=tail)
    return done
