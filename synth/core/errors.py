"""Error types shared by every toothbench stage."""

from __future__ import annotations

__all__ = ["InputError"]


class InputError(ValueError):
    """Bad user input: a file, field or value that is not what was expected.

    The message names the offending file, field or value, what was expected, and how to fix it.
    The command-line front end prints it without a traceback and exits with status 2.
    """
