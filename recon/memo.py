"""A small per-process memo of pure, costly results keyed by a digest of their inputs.

The reconstruction's template alignment (`recon.align.align_template`) and silhouette fit
(`recon.reconstruction.fit_shape`) are pure functions of arrays (the SSM, the mask, K, a pose) and
options, and the costliest steps that methods share: the paper's method and both of its baselines
align the same SSM mean to the same mask, and `proposed` and `contour-ssm` fit the same modes to
it. A suite runs a sample's methods one after the other in one process (`eval.suite`), so keeping
the last few results there makes each sample pay for them once. A key is a digest of every input's
bytes, dtype and shape (`digest`); callers hand out copies, so no caller sees another's changes.
"""

from __future__ import annotations

import hashlib
import threading
from collections import OrderedDict
from typing import Any

import numpy as np

__all__ = ["digest", "Memo", "clear_memos"]

#: Every `Memo` made in this process (`clear_memos`).
_ALL: list[Memo] = []


def digest(*arrays: Any, options: tuple = ()) -> str:
    """A digest of the arrays (each as dtype, shape and bytes; None allowed) and the options' repr."""
    h = hashlib.blake2b(digest_size=20)
    for a in arrays:
        if a is None:
            h.update(b"none;")
            continue
        a = np.ascontiguousarray(a)
        h.update(f"{a.dtype.str}{a.shape};".encode())
        h.update(a.tobytes())
    h.update(repr(options).encode())
    return h.hexdigest()


class Memo:
    """The last `size` results by key, the least recently used dropped first (safe to share
    between threads; two threads that miss the same key both compute it)."""

    def __init__(self, size: int):
        self.size = int(size)
        self._items: OrderedDict[str, Any] = OrderedDict()
        self._lock = threading.Lock()
        _ALL.append(self)

    def __len__(self) -> int:
        with self._lock:       # a put holds size + 1 items until it has dropped the oldest
            return len(self._items)

    def get(self, key: str) -> Any | None:
        with self._lock:
            value = self._items.get(key)
            if value is not None:
                self._items.move_to_end(key)
            return value

    def put(self, key: str, value: Any) -> None:
        with self._lock:
            self._items[key] = value
            self._items.move_to_end(key)
            while len(self._items) > self.size:
                self._items.popitem(last=False)

    def clear(self) -> None:
        with self._lock:
            self._items.clear()


def clear_memos() -> None:
    """Empty every memo of this process: a timing of a step (bench/recon.py) must not time a recall."""
    for memo in _ALL:
        memo.clear()
