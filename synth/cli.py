"""The `toothbench` command line: one entry point for synth, recon and eval.

Each package contributes its subcommands through a `register(subparsers)` function; this module owns
only the top-level parser, version reporting and the error policy (an `InputError` is printed as one
line and exits with status 2; anything else is a bug and keeps its traceback).
"""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Sequence

from synth import __version__
from synth.errors import InputError

__all__ = ["main", "build_parser", "positive_int", "nonnegative_int"]

# Modules that add subcommands, in the order they appear in --help. A module that is not there yet (a
# package still to be written) is skipped.
_COMMAND_MODULES = ("synth.commands", "synth.render_commands", "recon.commands", "eval.commands",
                    "eval.highlight_commands")


def _int_at_least(text: str, minimum: int, words: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from None
    if value < minimum:
        raise argparse.ArgumentTypeError(f"{text} should be {words}")
    return value


def positive_int(text: str) -> int:
    """argparse type: an integer of at least 1 (argparse reports the error against the option)."""
    return _int_at_least(text, 1, "at least 1")


def nonnegative_int(text: str) -> int:
    """argparse type: an integer of at least 0."""
    return _int_at_least(text, 0, "0 or more")


class _Formatter(argparse.RawDescriptionHelpFormatter):
    """Keep the hand-made line breaks of descriptions and epilogs; show defaults that mean something."""

    def _get_help_string(self, action: argparse.Action) -> str:
        text = action.help or ""
        if (action.default is not None and action.default is not False
                and action.default is not argparse.SUPPRESS and "%(default)" not in text
                and action.option_strings and action.nargs != 0):
            text += " (default: %(default)s)"
        return text


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="toothbench",
        description="Synthetic ground truth and validation for single-view reconstruction of a "
                    "tooth's occlusal surface.",
        epilog="Run 'toothbench COMMAND --help' for the options of a command.",
        formatter_class=_Formatter,
    )
    parser.add_argument("--version", action="version", version=f"toothbench {__version__}")
    subparsers = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for name in _COMMAND_MODULES:
        try:
            module = importlib.import_module(name)
        except ModuleNotFoundError as error:
            if error.name != name:
                raise
            continue
        module.register(subparsers, formatter_class=_Formatter)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Run the command line; returns the exit status."""
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except InputError as error:
        print(f"toothbench {args.command}: error: {error}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
