"""Switches given on a command line as KEY=VALUE: the one rule for reading their values."""

from __future__ import annotations

import json
from typing import Any

__all__ = ["option_value"]


def option_value(text: str) -> Any:
    """The value of a ``KEY=VALUE`` switch: JSON where it parses (``3``, ``0.5``, ``true``,
    ``[1, 2]``, ``"x"``), else the text itself (``layout=nhwc``)."""
    try:
        return json.loads(text)
    except json.JSONDecodeError:
        return text
