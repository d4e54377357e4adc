"""The scene file reference: every field of `SceneConfig`, generated from the model itself.

Each row gives the field's dotted path, what it accepts (type, range, choices), the model's default
and its description: the field's own ``description``, else the comment beside the key in
scenes/default.toml. ``python -m synth.scene_reference > scenes/REFERENCE.md`` writes the file that
the README points at; a test checks that the file is current and that every field is described.
"""

from __future__ import annotations

import re
import sys
import types
import typing
from pathlib import Path
from typing import Any, Literal, Union

import annotated_types
from pydantic import BaseModel
from pydantic.fields import FieldInfo

from synth.scene_config import SCENES_DIR, Choice, Gingiva, Normal, SceneConfig, Uniform, WetEnamel

__all__ = ["Field", "scene_fields", "scene_file_keys", "scene_reference"]

#: The model behind each kind of `[materials.NAME]` table (its `type`).
_MATERIALS = {"wet_enamel": WetEnamel, "gingiva": Gingiva}
_DISTRIBUTIONS = (Uniform, Normal, Choice)


class Field(typing.NamedTuple):
    path: str           # dotted, as written in a scene file ("render.spp", "materials.<wet_enamel>.ior")
    accepts: str
    default: str
    description: str


def _range(metadata: list[Any]) -> str:
    lo = hi = None
    for item in metadata:
        allowed = getattr(getattr(item, "func", None), "allowed_range", None)
        if allowed is not None:
            return f" in [{'-inf' if allowed[0] is None else allowed[0]}, {'inf' if allowed[1] is None else allowed[1]}]"
        for kind, bound in ((annotated_types.Ge, "ge"), (annotated_types.Gt, "gt"),
                            (annotated_types.Le, "le"), (annotated_types.Lt, "lt")):
            if isinstance(item, kind):
                value = getattr(item, bound)
                if bound in ("ge", "gt"):
                    lo = f"{'[' if bound == 'ge' else '('}{value}"
                else:
                    hi = f"{value}{']' if bound == 'le' else ')'}"
    if lo is None and hi is None:
        return ""
    return f" in {lo or '(-inf'}, {hi or 'inf)'}"


def _accepts(annotation: Any, metadata: list[Any]) -> str:
    origin, args = typing.get_origin(annotation), typing.get_args(annotation)
    if origin is typing.Annotated:
        return _accepts(args[0], [*args[1:], *metadata])
    if origin in (Union, types.UnionType):
        members = [a for a in args if a is not type(None)]
        if any(a in _DISTRIBUTIONS for a in members) and float in members:
            return "number or distribution" + _range(metadata)
        text = " | ".join(_accepts(a, []) for a in members if a not in _DISTRIBUTIONS or a is Choice)
        text = text.replace("Choice", "{choice = [...]}")
        return (text + _range(metadata)) + (" | unset" if type(None) in args else "")
    if origin is Literal:
        return " | ".join(repr(a) if isinstance(a, str) else str(a) for a in args)
    if origin is tuple:
        parts = [_accepts(a, []) for a in args]
        return f"[{parts[0]}] x {len(parts)}" if len(set(parts)) == 1 else "[" + ", ".join(parts) + "]"
    if origin is list:
        return f"list of {_accepts(args[0], [])}" if args else "list"
    if annotation is Choice:
        return "{choice = [...]}"
    names = {bool: "true | false", int: "integer", float: "number", str: "string", Path: "path"}
    return names.get(annotation, getattr(annotation, "__name__", str(annotation))) + _range(metadata)


def _default(info: FieldInfo) -> str:
    if info.default_factory is not None:
        return "(see below)"
    value = info.default
    if isinstance(value, BaseModel):
        return "(see below)"
    if value is None:
        return "unset"
    if isinstance(value, bool):
        return str(value).lower()
    if isinstance(value, tuple):
        return "[" + ", ".join(str(v) for v in value) + "]"
    return repr(value) if isinstance(value, str) else str(value)


def _walk(model: type[BaseModel], prefix: str):
    for name, info in model.model_fields.items():
        path = f"{prefix}{name}"
        if isinstance(info.annotation, type) and issubclass(info.annotation, BaseModel):
            yield from _walk(info.annotation, path + ".")
        elif path == "materials":
            for kind, material in _MATERIALS.items():
                yield from _walk(material, f"materials.<{kind}>.")
        else:
            yield path, info


def scene_file_keys(path: str | Path | None = None) -> dict[str, str]:
    """Every key of a scene file (default: scenes/default.toml), set or commented out, by dotted
    path, with the comment beside it and on the comment lines right below it ('' when none); a
    table ``[materials.enamel]`` is read as ``materials.<wet_enamel>`` from its `type`."""
    lines = Path(path or SCENES_DIR / "default.toml").read_text(encoding="utf-8").splitlines()
    comments: dict[str, str] = {}
    section, last = "", None
    material_tables: dict[str, str] = {}
    for line in lines:
        header = re.match(r"\s*\[([\w.]+)\]", line)
        if header:
            section, last = header.group(1), None
            continue
        # a key, or a key commented out (an option the default scene leaves unset)
        key = re.match(r"\s*(?:#\s*)?(\w+)\s*=\s*(.*?)(?:\s+#\s*(.*))?$", line)
        if key:
            name, value, comment = key.group(1), key.group(2), key.group(3)
            if section.startswith("materials.") and name == "type":
                material_tables[section] = value.strip('"\'')
            table = section
            if section in material_tables:
                table = f"materials.<{material_tables[section]}>"
            last = f"{table}.{name}" if table else name
            comments.setdefault(last, "")
            if comment:
                comments[last] = (comments[last] + " " + comment.strip()).strip()
            continue
        more = re.match(r"\s+#\s*(.*)", line)
        if more and last in comments and comments[last]:
            comments[last] += " " + more.group(1).strip()
        elif not line.strip():
            last = None
    return comments


def scene_fields() -> list[Field]:
    """Every leaf field of a scene file, in the model's order."""
    comments = scene_file_keys()
    out = []
    for path, info in _walk(SceneConfig, ""):
        described = info.description or comments.get(path, "")
        out.append(Field(path, _accepts(info.annotation, list(info.metadata)), _default(info),
                         " ".join(described.split())))
    return out


def scene_reference() -> str:
    """The Markdown reference (scenes/REFERENCE.md)."""
    rows = ["# Scene file reference", "",
            "Generated from `synth.scene_config.SceneConfig` by `python -m synth.scene_reference`; do not "
            "edit by hand. Every number marked *number or distribution* may be a constant or "
            "`{uniform = [low, high]}`, `{normal = [mean, sd], clip = [low, high]}` (a range other than "
            "(-inf, inf) needs `clip` inside it) or `{choice = [v1, v2, ...]}`, drawn per sample. "
            "*Default* is the model's: a scene file sets only what it changes (scenes/default.toml, "
            "the default scene, sets many). Units: mm, degrees; colours are linear RGB in [0, 1]. "
            "`materials.NAME` tables take the fields of their `type` (`<wet_enamel>` or `<gingiva>`).",
            ""]
    section = None
    for field in scene_fields():
        head = field.path.rsplit(".", 1)[0] if "." in field.path else "(top level)"
        if head != section:
            section = head
            rows += ["", f"## {head}", "", "| field | accepts | default | description |", "|---|---|---|---|"]
        cell = lambda text: text.replace("|", "\\|")  # noqa: E731
        rows.append(f"| `{field.path.rsplit('.', 1)[-1]}` | {cell(field.accepts)} | `{cell(field.default)}` | "
                    f"{cell(field.description)} |")
    return "\n".join(rows).replace("\n\n\n", "\n\n") + "\n"


if __name__ == "__main__":  # pragma: no cover
    sys.stdout.write(scene_reference())
