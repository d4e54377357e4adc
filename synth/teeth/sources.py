"""Naming teeth sources: turn a spec string ('procedural', 'ssm:PATH', 'ios:PATH') into a source."""

from __future__ import annotations

from pathlib import Path

from synth.core.errors import InputError
from synth.core.paths import shared_root
from synth.teeth.base import TeethSource
from synth.teeth.files import IOSSource
from synth.teeth.procedural import ProceduralSource
from synth.teeth.ssm import SSMSource

__all__ = ["SOURCE_KINDS", "IOS_OPTIONS", "ios_options", "source_from_spec"]

#: Options of 'ios:PATH?key=value&...' (passed to `synth.teeth.files.IOSSource`).
#: A jaw scan also takes its label map (`synth.teeth.jaw.LABEL_MAPS`), label array and jaw.
IOS_OPTIONS = ("up", "anterior", "frame", "units", "cap", "label_map", "label_array", "jaw")


SOURCE_KINDS = {
    "procedural": "our anatomical generator (no data needed)",
    "ssm:PATH": "samples of a real-population SSM folder in the sjtu-teeth layout "
                "(e.g. ../shared/data/sjtu-teeth/ssm); 'ssm:PATH?remesh_mm=0.1' re-meshes each "
                "sample (marching cubes), so it shares no triangulation with the SSM",
    "ios:PATH": "intraoral-scan files: one tooth mesh (STL/OBJ/PLY), a folder of them, or a "
                "labelled jaw scan (Teeth3DS OBJ + JSON, or VTK .vtp); options as "
                "'ios:PATH?frame=arch' or '?up=-y&anterior=+z&units=mm', for a jaw scan "
                "'?label_map=mesh-labeler-lower'",
}


def ios_options(text: str, *, spec: str | None = None) -> tuple[str, dict[str, object]]:
    """Split 'PATH?key=value&...' (the part of an 'ios:' spec after the colon) into PATH and options.

    Parameters
    ----------
    text : str
        'PATH' or 'PATH?key=value&...' with keys `IOS_OPTIONS`.
    spec : str, keyword-only
        The whole spec, for messages (default 'ios:' + `text`).

    Returns
    -------
    path : str
        PATH as written.
    options : dict
        Keyword arguments of `synth.teeth.files.IOSSource` ('cap' as a bool, the rest as strings).

    Raises
    ------
    InputError
        If an option is not KEY=VALUE with a known KEY.
    """
    spec = f"ios:{text}" if spec is None else spec
    path, _, query = text.partition("?")
    options: dict[str, object] = {}
    for item in filter(None, query.split("&")):
        key, eq, value = item.partition("=")
        if key not in IOS_OPTIONS or not eq or not value:
            raise InputError(f"teeth source {spec!r}: option {item!r} not understood; expected "
                             f"KEY=VALUE with KEY one of {list(IOS_OPTIONS)}")
        options[key] = value if key != "cap" else value.lower() in ("1", "true", "yes")
    return path, options


def _ssm_options(text: str, spec: str) -> tuple[str, dict[str, object]]:
    """Split 'PATH?remesh_mm=X' (an 'ssm:' spec after the colon) into PATH and SSMSource options."""
    path, _, query = text.partition("?")
    options: dict[str, object] = {}
    for item in filter(None, query.split("&")):
        key, eq, value = item.partition("=")
        if key != "remesh_mm" or not eq:
            raise InputError(f"teeth source {spec!r}: option {item!r} not understood; expected "
                             "remesh_mm=PITCH")
        try:
            options[key] = float(value)
        except ValueError:
            raise InputError(f"teeth source {spec!r}: remesh_mm={value!r}; expected a pitch in mm") from None
    return path, options


def source_from_spec(spec: str) -> TeethSource:
    """The teeth source a spec names.

    Parameters
    ----------
    spec : str
        'procedural', 'ssm:PATH' (optionally 'ssm:PATH?remesh_mm=X') or 'ios:PATH' (optionally
        'ios:PATH?key=value&...' with keys `IOS_OPTIONS`). '{shared}' in PATH stands for `shared_root()`.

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
        return ProceduralSource()
    if kind in ("ssm", "ios"):
        if not rest:
            raise InputError(f"teeth source {spec!r} needs a path: '{kind}:PATH'")
        options: dict[str, object] = {}
        if kind == "ios":
            rest, options = ios_options(rest, spec=spec)
        else:
            rest, options = _ssm_options(rest, spec)
        path = Path(rest.replace("{shared}", str(shared_root()))).expanduser()
        if not path.exists():
            raise InputError(f"teeth source {spec!r}: {path} does not exist")
        if kind == "ssm":
            return SSMSource(path, **options)
        return IOSSource(path, **options)
    choices = "; ".join(f"'{k}' ({v})" for k, v in SOURCE_KINDS.items())
    raise InputError(f"teeth source {spec!r} not understood; expected one of: {choices}")
