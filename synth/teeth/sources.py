"""Naming teeth sources: turn a spec string ('procedural', 'ssm:PATH', 'ios:PATH') into a source."""

from __future__ import annotations

from pathlib import Path

from synth.errors import InputError
from synth.teeth.base import TeethSource

__all__ = ["SOURCE_KINDS", "source_from_spec"]

SOURCE_KINDS = {
    "procedural": "our anatomical generator (no data needed)",
    "ssm:PATH": "samples of a real-population SSM folder in the sjtu-teeth layout "
                "(e.g. ../shared/data/sjtu-teeth/ssm)",
    "ios:PATH": "intraoral-scan files: one tooth mesh (STL/OBJ/PLY), a folder of them, or a "
                "labelled jaw scan (Teeth3DS OBJ + JSON, or VTK .vtp)",
}


def source_from_spec(spec: str) -> TeethSource:
    """The teeth source a spec names.

    Parameters
    ----------
    spec : str
        'procedural', 'ssm:PATH' or 'ios:PATH'.

    Returns
    -------
    TeethSource

    Raises
    ------
    InputError
        If the spec has another form, or its PATH does not exist.
    """
    kind, _, rest = spec.partition(":")
    if kind == "procedural" and not rest:
        from synth.teeth.procedural import ProceduralSource

        return ProceduralSource()
    if kind in ("ssm", "ios"):
        if not rest:
            raise InputError(f"teeth source {spec!r} needs a path: '{kind}:PATH'")
        path = Path(rest).expanduser()
        if not path.exists():
            raise InputError(f"teeth source {spec!r}: {path} does not exist")
        if kind == "ssm":
            from synth.teeth.ssm import SSMSource

            return SSMSource(path)
        from synth.teeth.files import IOSSource

        return IOSSource(path)
    choices = "; ".join(f"'{k}' ({v})" for k, v in SOURCE_KINDS.items())
    raise InputError(f"teeth source {spec!r} not understood; expected one of: {choices}")
