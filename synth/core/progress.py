"""Progress bars and notes on stderr, governed by the command line's -q / -v (logging levels).

The command line sets the level of the ``toothbench`` logger: INFO by default (warnings and short
notes such as "12 samples written"), -q ERROR (errors only: no progress bars, warnings or notes),
-v DEBUG (what each step does, with timings). Library use leaves the logger alone: bars and
warnings show, notes do not (Python's default WARNING level).
"""

from __future__ import annotations

import logging
import sys
from typing import Any

from tqdm import tqdm

__all__ = ["LOGGER", "logger", "bars_enabled", "progress_bar"]

#: The project's root logger; modules log to children of it (`logger(__name__)`).
LOGGER = logging.getLogger("toothbench")


def logger(module: str) -> logging.Logger:
    """The logger of a module (``logger(__name__)`` -> ``toothbench.synth.generation``)."""
    return LOGGER.getChild(module)


def bars_enabled() -> bool:
    """Whether progress bars show: the ``toothbench`` logger lets warnings through (not -q)."""
    return LOGGER.isEnabledFor(logging.WARNING)


def progress_bar(iterable: Any = None, **options: Any) -> tqdm:
    """A tqdm bar on stderr (hidden under -q); `options` are tqdm's (total, desc, unit, ...)."""
    options.setdefault("file", sys.stderr)
    options.setdefault("dynamic_ncols", True)
    options.setdefault("disable", not bars_enabled())
    return tqdm(iterable, **options)
