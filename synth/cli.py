"""The `toothbench` command line: one entry point for synth, recon and eval.

Each package contributes its subcommands through a `register(subparsers)` function; this module owns
only the top-level parser, version reporting and the error policy (an `InputError` is printed as one
line and exits with status 2; anything else is a bug and keeps its traceback).
"""

from __future__ import annotations

import argparse
import contextlib
import importlib
import logging
import math
import os
import signal
import sys
import threading
import warnings
from collections.abc import Sequence

from synth import __version__
from synth.core.errors import InputError
from synth.core.progress import LOGGER

__all__ = ["main", "build_parser", "positive_int", "nonnegative_int", "positive_float", "percentile",
           "Terminated"]

# Modules that add subcommands, in the order they appear in --help; each must import (a missing one is
# an error, not a command left out).
_COMMAND_MODULES = ("synth.commands", "synth.render_commands", "synth.photo_commands", "recon.commands",
                    "eval.commands", "eval.highlight_commands", "synth.export_commands")


def _int_at_least(text: str, minimum: int, words: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from None
    if value < minimum:
        raise argparse.ArgumentTypeError(f"{text} should be {words}")
    return value


def _float_where(text: str, ok, words: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not ok(value):
        raise argparse.ArgumentTypeError(f"{text} should be {words}")
    return value


def positive_float(text: str) -> float:
    """argparse type: a finite number above 0."""
    return _float_where(text, lambda v: math.isfinite(v) and v > 0, "a finite number above 0")


def percentile(text: str) -> float:
    """argparse type: a percentile in [0, 100)."""
    return _float_where(text, lambda v: 0 <= v < 100, "a percentile in [0, 100)")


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


class _Parser(argparse.ArgumentParser):
    """Usage errors as one line that names the option and points at --help (exit status 2)."""

    def error(self, message: str) -> None:  # type: ignore[override]
        self.exit(2, f"{self.prog}: error: {message} (see '{self.prog} --help')\n")


def _add_verbosity(parser: argparse.ArgumentParser, *, top: bool) -> None:
    """-q / -v on `parser` and, below the top level, on every subcommand (so both
    ``toothbench -q generate ...`` and ``toothbench generate -q ...`` work)."""
    group = parser.add_argument_group("output")
    default = {} if top else {"default": argparse.SUPPRESS}  # a subcommand's absence keeps the top's
    group.add_argument("-q", "--quiet", action="store_true", **default,
                       help="errors only: no progress bars, warnings or notes on stderr")
    group.add_argument("-v", "--verbose", action="count", **({"default": 0} if top else default),
                       help="also say what each step does, with its timings, on stderr")
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for sub in dict.fromkeys(action.choices.values()):
                _add_verbosity(sub, top=False)


class _StderrFormatter(logging.Formatter):
    def __init__(self, command: str):
        super().__init__()
        self.command = command

    def format(self, record: logging.LogRecord) -> str:
        level = {"WARNING": "warning", "ERROR": "error", "CRITICAL": "error", "INFO": "note",
                 "DEBUG": "debug"}[record.levelname]
        return f"toothbench {self.command}: {level}: {record.getMessage()}"


@contextlib.contextmanager
def _logging_for(command: str, *, quiet: bool, verbose: int):
    """The ``toothbench`` logger's level and stderr handler for one run of `main` (restored after, so
    that `main` can be called again, as the tests do)."""
    level = logging.ERROR if quiet else logging.INFO if not verbose else logging.DEBUG
    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(_StderrFormatter(command))
    previous = (LOGGER.level, LOGGER.propagate)
    LOGGER.setLevel(level)
    LOGGER.propagate = False
    LOGGER.addHandler(handler)
    try:
        yield
    finally:
        LOGGER.removeHandler(handler)
        LOGGER.setLevel(previous[0])
        LOGGER.propagate = previous[1]


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(
        prog="toothbench",
        description="Synthetic ground truth and validation for single-view reconstruction of a "
                    "tooth's occlusal surface.",
        epilog="Run 'toothbench COMMAND --help' for the options of a command.",
        formatter_class=_Formatter,
    )
    parser.add_argument("--version", action="version", version=f"toothbench {__version__}")
    subparsers = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for name in _COMMAND_MODULES:
        importlib.import_module(name).register(subparsers, formatter_class=_Formatter)
    _add_verbosity(parser, top=True)
    return parser


class Terminated(KeyboardInterrupt):
    """SIGTERM, raised in the main thread: a KeyboardInterrupt, so every clean-up that an
    interruption runs (partial samples removed, pools closed) runs for it too."""


def _on_sigterm(signum: int, frame: object) -> None:
    raise Terminated()


# the signal mask of each thread that is forking while `_on_sigterm` is installed, by thread id (a
# forked child keeps its forking thread's id)
_MASK_BEFORE_FORK: dict[int, set] = {}


def _block_sigterm_before_fork() -> None:
    """While `_on_sigterm` is installed, SIGTERM is blocked across a fork: the child is born with it
    blocked and pending, so the handler cannot run in the child before `_default_sigterm_in_child`."""
    if signal.getsignal(signal.SIGTERM) is _on_sigterm:
        _MASK_BEFORE_FORK[threading.get_ident()] = signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGTERM})


def _restore_mask_after_fork() -> None:
    """The parent's side: the forking thread's mask as it was (a SIGTERM that came meanwhile is
    delivered now, to the handler)."""
    previous = _MASK_BEFORE_FORK.pop(threading.get_ident(), None)
    if previous is not None:
        signal.pthread_sigmask(signal.SIG_SETMASK, previous)


def _default_sigterm_in_child() -> None:
    """A forked child (a multiprocessing fork pool's worker) must die on SIGTERM, as Pool.terminate
    expects, not run this handler: a Python-level handler can miss a signal that arrives just before
    the worker blocks on its queue, and the pool then waits for it forever. SIGTERM was blocked across
    the fork (`_block_sigterm_before_fork`): a Pool.terminate that came while the child ran the
    at-fork handlers registered before this one (threading's) stayed pending instead of reaching the
    handler there, where the exception it raises is printed and dropped and the worker lived on. The
    default action is set first, then the mask restored, so a pending SIGTERM ends the child."""
    try:
        if signal.getsignal(signal.SIGTERM) is _on_sigterm:
            signal.signal(signal.SIGTERM, signal.SIG_DFL)
    except ValueError:  # not the main thread: nothing was installed here
        pass
    _restore_mask_after_fork()


os.register_at_fork(before=_block_sigterm_before_fork, after_in_parent=_restore_mask_after_fork,
                    after_in_child=_default_sigterm_in_child)


def main(argv: Sequence[str] | None = None) -> int:
    """Run the command line; returns the exit status (0 ok, 1 a check failed, 2 bad input, 130
    interrupted, 141 its output pipe was closed, 143 terminated)."""
    parser = build_parser()
    args = parser.parse_args(argv)
    command = args.command

    log = LOGGER.getChild("cli")

    def show(message, category, filename, lineno, file=None, line=None) -> None:
        log.warning("%s", message)

    in_main_thread = threading.current_thread() is threading.main_thread()
    previous = signal.signal(signal.SIGTERM, _on_sigterm) if in_main_thread else None
    try:
        with warnings.catch_warnings(), _logging_for(command, quiet=bool(getattr(args, "quiet", False)),
                                                     verbose=int(getattr(args, "verbose", 0) or 0)):
            warnings.showwarning = show
            status = int(args.func(args) or 0)
            sys.stdout.flush()  # a closed pipe shows here, inside the error policy
            return status
    except BrokenPipeError:
        # the reader of our output went away (`toothbench ... | head`): stop quietly, as `cat` does;
        # what is left in the buffer must not raise again when the interpreter exits
        with contextlib.suppress(OSError, ValueError):
            os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 141
    except InputError as error:
        # one line, whatever a file name or value in the message holds
        text = str(error).strip().replace("\r", "\\r").replace("\n", "\\n")
        print(f"toothbench {command}: error: {text}", file=sys.stderr)
        return 2
    except Terminated:
        print(f"toothbench {command}: terminated (SIGTERM); what was complete is kept, rerun with "
              "--resume where the command has it", file=sys.stderr)
        return 143
    except KeyboardInterrupt:
        print(f"toothbench {command}: interrupted; what was complete is kept, rerun with --resume "
              "where the command has it", file=sys.stderr)
        return 130
    finally:
        if in_main_thread:
            signal.signal(signal.SIGTERM, signal.SIG_DFL if previous is None else previous)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
