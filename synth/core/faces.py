"""Package faces: the public names of a package, imported on first use (PEP 562).

``import synth`` runs for every command line start; importing the whole pipeline (Mitsuba, Open3D,
VTK) there would cost seconds. A face maps each public name to the module that defines it and imports
that module only when the name is first read; ``dir()`` and ``__all__`` list every name, and
`typing.TYPE_CHECKING` imports in the package keep static checkers informed.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable, Mapping
from typing import Any

__all__ = ["lazy_face"]


def lazy_face(package: str, names: Mapping[str, str],
              namespace: dict[str, Any]) -> tuple[Callable[[str], Any], Callable[[], list[str]]]:
    """The ``__getattr__`` and ``__dir__`` of a package whose public `names` live in submodules.

    Parameters
    ----------
    package : str
        The package's ``__name__`` (for the error message).
    names : mapping of str to str
        Public name -> the module that defines it (``"Dataset": "synth.core.reader"``).
    namespace : dict
        The package's ``globals()``: a name read once is stored there, so later reads are plain
        attribute lookups.

    Returns
    -------
    (getattr, dir)
        Assign them to the package's ``__getattr__`` and ``__dir__``.
    """

    def __getattr__(name: str) -> Any:
        if name not in names:
            raise AttributeError(f"module {package!r} has no attribute {name!r}")
        value = getattr(importlib.import_module(names[name]), name)
        namespace[name] = value
        return value

    def __dir__() -> list[str]:
        return sorted({*namespace, *names})

    return __getattr__, __dir__
