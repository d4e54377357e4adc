"""Teeth sources: procedural crowns, samples of a real-population SSM, and teeth from IOS files.

Every source yields `Tooth` objects (a mesh in the tooth's local frame, mm, plus the parameters that
made it) for an FDI number and a seed; `source_from_spec` turns 'procedural', 'ssm:PATH' or
'ios:PATH' into a source. `normalize` holds the seed paper's "Template construction" steps.

The heavier modules are imported on first use, so `import synth.teeth` stays cheap.
"""

from __future__ import annotations

import importlib
from typing import Any

from synth.teeth.base import TeethSource, Tooth
from synth.teeth.sources import SOURCE_KINDS, source_from_spec

__all__ = ["Tooth", "TeethSource", "SOURCE_KINDS", "source_from_spec",
           "ProceduralSource", "SSMSource", "IOSSource"]

_LAZY = {"ProceduralSource": "synth.teeth.procedural", "SSMSource": "synth.teeth.ssm",
         "IOSSource": "synth.teeth.files"}


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'synth.teeth' has no attribute {name!r}")
