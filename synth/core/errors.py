"""Error types shared by every toothbench stage, and the one way a config's validation errors are told."""

from __future__ import annotations

from collections.abc import Callable, Iterable, Sequence
from typing import Any

__all__ = ["InputError", "validation_message"]


class InputError(ValueError):
    """Bad user input: a file, field or value that is not what was expected.

    The message names the offending file, field or value, what was expected, and how to fix it.
    The command-line front end prints it without a traceback and exits with status 2.
    """


def validation_message(errors: Iterable[dict[str, Any]], source: str, *,
                       keep: Callable[[Any], bool] = lambda part: True,
                       unknown_hint: Callable[[Sequence[Any]], str] = lambda loc: "",
                       limit: int = 6) -> str:
    """One line naming every bad field of a config, from pydantic's ``ValidationError.errors()``.

    Each item becomes ``path.to.field: what is wrong (got VALUE)``, or for a key the model does
    not have ``path.to.name: unknown key 'name'`` plus `unknown_hint(loc)` (e.g. the allowed keys).
    Repeats are dropped; after `limit` items the rest are counted.

    Parameters
    ----------
    errors : iterable of dict
        Pydantic's error items (``loc``, ``msg``, ``type``, ``input``).
    source : str
        What was validated (a file name), the message's prefix.
    keep : callable(part) -> bool
        Which parts of a ``loc`` name fields (pydantic adds union and validator tags to it; those
        with brackets are always left out).
    unknown_hint : callable(loc) -> str
        Text after an unknown key's name, given the key's cleaned ``loc``.
    """
    lines = []
    for item in errors:
        # pydantic names union members and validators in the path too ('function-after[...]',
        # 'literal[1,2]', 'union[...]'); a field or table key never holds brackets
        loc = tuple(p for p in item["loc"] if keep(p) and not (isinstance(p, str) and ("[" in p or "(" in p)))
        path = ".".join(str(p) for p in loc) or "(top level)"
        if item["type"] == "extra_forbidden" and loc:
            lines.append(f"{path}: unknown key {loc[-1]!r}{unknown_hint(loc)}")
            continue
        msg = item["msg"].removeprefix("Value error, ")
        lines.append(f"{path}: {msg} (got {item.get('input')!r})")
    unique = list(dict.fromkeys(lines))
    more = f"; and {len(unique) - limit} more" if len(unique) > limit else ""
    return f"{source}: " + "; ".join(unique[:limit]) + more
