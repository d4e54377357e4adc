"""Choosing a Mitsuba variant that works on this machine, before Mitsuba is first imported.

Dr.Jit's LLVM backend needs libLLVM 16 or newer; with Debian's LLVM 15 it aborts the whole process
("Cannot select ... fminimum"); Debian 12's `libllvm19` works (`DRJIT_LIBLLVM_PATH` pointing at
``/usr/lib/x86_64-linux-gnu/libLLVM-19.so``). So the LLVM library is chosen here, explicitly, and
the `llvm_*` variants are used only when a known-good one is found; otherwise rendering falls back
to `scalar_rgb` (2-3x slower) with one warning.
"""

from __future__ import annotations

import functools
import os
import warnings
from pathlib import Path

__all__ = ["LLVM_CANDIDATES", "find_llvm", "cuda_usable", "choose_variant"]

LLVM_CANDIDATES: tuple[str, ...] = tuple(
    f"/usr/lib/{arch}-linux-gnu/libLLVM-{v}.so" for v in (19, 18, 17, 16) for arch in ("x86_64", "aarch64")
) + tuple(f"/usr/lib/llvm-{v}/lib/libLLVM.so" for v in (19, 18, 17, 16))


def find_llvm() -> Path | None:
    """The libLLVM (16 or newer) Dr.Jit should load: `DRJIT_LIBLLVM_PATH` if set, else a known path."""
    configured = os.environ.get("DRJIT_LIBLLVM_PATH")
    if configured:
        return Path(configured) if Path(configured).exists() else None
    for candidate in LLVM_CANDIDATES:
        if Path(candidate).exists():
            return Path(candidate)
    return None


def cuda_usable() -> bool:
    """True when an NVIDIA driver is loadable (libcuda) and reports at least one device.

    Checked with ctypes (cuInit, cuDeviceGetCount), so a machine without a GPU never imports
    Mitsuba's CUDA variant (which would fail only at first use).
    """
    import ctypes

    try:
        cuda = ctypes.CDLL("libcuda.so.1")
    except OSError:
        return False
    count = ctypes.c_int(0)
    try:
        if cuda.cuInit(0) != 0 or cuda.cuDeviceGetCount(ctypes.byref(count)) != 0:
            return False
    except AttributeError:
        return False
    return count.value > 0


@functools.cache
def choose_variant(preferred: str = "llvm_ad_rgb") -> str:
    """Set the Mitsuba variant and return its name.

    `preferred` is used when its backend is usable (for `llvm_*`: a libLLVM >= 16 was found, and
    `DRJIT_LIBLLVM_PATH` is pointed at it); otherwise `scalar_rgb`, with a warning that says how to
    get the fast backend. `preferred="auto"`: `cuda_ad_rgb` where `cuda_usable()`, else as
    `llvm_ad_rgb`.
    """
    if preferred == "auto":
        preferred = "cuda_ad_rgb" if cuda_usable() else "llvm_ad_rgb"
    variant = preferred
    if preferred.startswith("llvm_"):
        llvm = find_llvm()
        if llvm is None:
            warnings.warn("no libLLVM 16+ found (Dr.Jit's LLVM backend crashes with LLVM 15): "
                          "rendering with scalar_rgb, 2-3x slower. Install Debian's libllvm19 "
                          "(apt-get install libllvm19) or set DRJIT_LIBLLVM_PATH.", stacklevel=2)
            variant = "scalar_rgb"
        else:
            os.environ["DRJIT_LIBLLVM_PATH"] = str(llvm)
    import mitsuba as mi

    mi.set_variant(variant)
    return variant
