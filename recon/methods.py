"""The method registry: reconstruction methods by name, and external-command methods, for suites.

A method reads ONE sample through the dataset contract (DESIGN.md, "A dataset") and writes its
prediction as a PLY in the CAMERA frame of that sample (OpenCV axes, mm):

    method(inputs, out, *, options) -> MethodResult

`inputs` (`SampleInputs`) names `image.png`, `camera.json` and `mask.png` and nothing else: the suite
runner hands every method a staging folder that holds only those files (hard links; copies for
external programs, which then cannot write into the dataset), so a method cannot read the ground
truth (`tooth.ply`, `depth.exr`, `diffuse.png`, ...) by accident. A method that
is explicitly an oracle (an ablation with the true highlight map, say) lists the extra files it may
read in `oracle_files`; they are then staged too, and the case's `oracle_files` column records it.

`options` is the dict of the case's ablation switches (`segmenter = "oracle"`, `no_gating = true`,
...). A method raises `InputError` for a switch it does not know; a method that can tell before
running has ``check_options(options, *, tooth)``, which a suite calls for every case before any
rendering, so a misspelt switch stops the suite at once instead of failing every case.

The evaluation (see `eval.suite`) maps the prediction from the camera frame into the ground truth's
tooth (world) frame with the inverse of camera.json's `T_cam_world` before scoring. With alignment on
this mapping is hidden by the similarity ICP; with alignment off (the calibrated-camera case) it is
what makes the scores mean anything.

Registered methods are added by their modules with `@register_method("name")` and imported here in
`_BUILTIN_MODULES` (`recon.methods_builtin`: the seed paper's method and its baselines). External methods
are command templates (`CommandMethod`), e.g. ``"{python} my_method.py {image} {camera} {out}"``.
"""

from __future__ import annotations

import importlib
import json
import os
import shlex
import subprocess
import sys
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol, runtime_checkable

from synth.core.errors import InputError

__all__ = ["SampleInputs", "MethodResult", "Method", "MethodError", "register_method", "get_method",
           "available_methods", "CommandMethod", "PLACEHOLDERS", "CONTRACT_FILES"]

#: The files every method may read: what a real endoscope setup also has (the mask stands in for a
#: segmenter's output; the built-in segmenters may ignore it).
CONTRACT_FILES: tuple[str, ...] = ("image.png", "camera.json", "mask.png")

#: Placeholders of a command template.
PLACEHOLDERS: dict[str, str] = {
    "image": "path of image.png", "camera": "path of camera.json", "mask": "path of mask.png",
    "sample": "the staged sample folder (the contract files, plus any oracle_files)",
    "out": "path of the PLY to write (camera frame, mm)",
    "options": "the case's ablation switches as one JSON object",
    "python": "the Python interpreter running toothbench",
    "tooth": "the FDI number of the tooth being treated",
}

# Modules that register methods when imported. Modules not written yet are skipped.
_BUILTIN_MODULES: tuple[str, ...] = ("recon.methods_builtin",)


@dataclass(frozen=True)
class SampleInputs:
    """The files a method may read for one sample.

    Attributes
    ----------
    sample : Path
        The staged sample folder holding exactly these files (and any `oracle` ones).
    image, camera, mask : Path
        image.png (what the camera delivers), camera.json (intrinsics, distortion, T_cam_world),
        mask.png (uint8 0/255, the target tooth's visible pixels).
    oracle : dict of str to Path
        Extra ground-truth files the method asked for in its `oracle_files`, by file name.
    tooth : int or None
        The FDI number of the tooth being treated (the surgeon knows it; it picks the SSM).
    """

    sample: Path
    image: Path
    camera: Path
    mask: Path
    oracle: Mapping[str, Path] = field(default_factory=dict)
    tooth: int | None = None

    @classmethod
    def from_folder(cls, folder: str | os.PathLike, *, tooth: int | None = None) -> SampleInputs:
        folder = Path(folder)
        oracle = {p.name: p for p in folder.iterdir() if p.name not in CONTRACT_FILES}
        return cls(folder, folder / "image.png", folder / "camera.json", folder / "mask.png", oracle,
                   tooth)


@dataclass
class MethodResult:
    """What a method reports besides its PLY.

    Attributes
    ----------
    timings : dict of str to float
        Seconds per stage (the suite adds them as `method_<stage>_s` columns).
    info : dict
        Anything JSON-serialisable (pose, shape coefficients, ...), kept in the run's cases.jsonl.
    """

    timings: dict[str, float] = field(default_factory=dict)
    info: dict[str, Any] = field(default_factory=dict)


class MethodError(RuntimeError):
    """A method ran and failed (non-zero exit, timeout, no output): the case gets status 'error'."""


@runtime_checkable
class Method(Protocol):
    """A reconstruction method, as the suite runner calls it.

    Attributes
    ----------
    name : str
    oracle_files : tuple of str
        Ground-truth files beyond `CONTRACT_FILES` the method reads (empty for a fair method).
    """

    name: str
    oracle_files: tuple[str, ...]

    def __call__(self, inputs: SampleInputs, out: Path, *, options: Mapping[str, Any]) -> MethodResult:
        """Reconstruct the sample in `inputs` and write the PLY `out` (camera frame, mm).

        Raises
        ------
        InputError
            For an unknown option or bad input.
        MethodError
            When the reconstruction fails.
        """
        ...


_REGISTRY: dict[str, Callable[[], Method]] = {}
_LOADED = False


def register_method(name: str) -> Callable:
    """Class or factory decorator: ``@register_method("proposed")`` makes `get_method("proposed")`
    return ``factory()``.

    Raises
    ------
    InputError
        If `name` is empty, has whitespace, or is already registered.
    """
    if not name or any(c.isspace() for c in name):
        raise InputError(f"method name {name!r}: expected a non-empty name without whitespace")

    def decorate(factory: Callable[[], Method]) -> Callable[[], Method]:
        if name in _REGISTRY and _REGISTRY[name] is not factory:
            raise InputError(f"method {name!r} is registered twice; pick another name")
        _REGISTRY[name] = factory
        return factory

    return decorate


def _load_builtins() -> None:
    global _LOADED
    if _LOADED:
        return
    for module in _BUILTIN_MODULES:
        try:
            importlib.import_module(module)
        except ModuleNotFoundError as error:
            if error.name != module:
                raise
    _LOADED = True


def available_methods() -> list[str]:
    """Names of the registered methods, sorted."""
    _load_builtins()
    return sorted(_REGISTRY)


def get_method(name: str) -> Method:
    """A new instance of the registered method `name`.

    Raises
    ------
    InputError
        If no method of that name is registered.
    """
    _load_builtins()
    if name not in _REGISTRY:
        known = ", ".join(sorted(_REGISTRY)) or "none"
        raise InputError(f"unknown method {name!r}; registered methods: {known}; or give the method a "
                         "'command' template to run an external program")
    method = _REGISTRY[name]()
    if not hasattr(method, "oracle_files"):
        method.oracle_files = ()
    return method


def _tail(text: str, limit: int = 2000) -> str:
    text = text.strip()
    return text if len(text) <= limit else "..." + text[-limit:]


@dataclass
class CommandMethod:
    """An external program as a method: a command template run once per sample.

    The template is split like a shell line (`shlex.split`) BEFORE the placeholders are filled, so
    paths with spaces stay one argument and no shell is involved. Placeholders: `PLACEHOLDERS`. The
    ablation switches also reach the program as the JSON environment variable TOOTHBENCH_OPTIONS.

    Attributes
    ----------
    name : str
    command : str
        E.g. ``"{python} my_method.py {image} {camera} {out}"``.
    cwd : Path, optional
        Working folder (the suite file's folder, so relative script paths work).
    timeout_s : float
        Seconds before the program is killed (status 'error').
    env : dict of str to str
        Extra environment variables.
    oracle_files : tuple of str
        Ground-truth files staged for the program (see the module docstring).

    Raises
    ------
    InputError
        If the template is empty, unbalanced or names an unknown placeholder.
    """

    name: str
    command: str
    cwd: Path | None = None
    timeout_s: float = 600.0
    env: dict[str, str] = field(default_factory=dict)
    oracle_files: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        import string

        try:
            self._args = shlex.split(self.command)
        except ValueError as error:
            raise InputError(f"method {self.name!r}: command {self.command!r} cannot be split into "
                             f"arguments: {error}") from None
        if not self._args:
            raise InputError(f"method {self.name!r}: the command is empty")
        for arg in self._args:
            try:
                names = {f for _, f, _, _ in string.Formatter().parse(arg) if f is not None}
            except ValueError as error:
                raise InputError(f"method {self.name!r}: bad placeholder in {arg!r}: {error}; "
                                 "write a literal brace as {{ or }}") from None
            unknown = sorted(names - set(PLACEHOLDERS))
            if unknown:
                raise InputError(f"method {self.name!r}: unknown placeholder(s) {unknown} in command "
                                 f"{self.command!r}; known: {', '.join(sorted(PLACEHOLDERS))}")

    def argv(self, inputs: SampleInputs, out: Path, options: Mapping[str, Any]) -> list[str]:
        """The program's argument list for one sample."""
        values = {"image": inputs.image, "camera": inputs.camera, "mask": inputs.mask,
                  "sample": inputs.sample, "out": out, "python": sys.executable, "tooth": inputs.tooth,
                  "options": json.dumps(dict(options), sort_keys=True)}
        return [arg.format(**{k: str(v) for k, v in values.items()}) for arg in self._args]

    def __call__(self, inputs: SampleInputs, out: Path, *, options: Mapping[str, Any]) -> MethodResult:
        """Run the program on one sample.

        Raises
        ------
        MethodError
            On a non-zero exit (with the tail of its stderr), a timeout, a program that cannot be
            started, or no file at `out` afterwards.
        """
        argv = self.argv(inputs, out, options)
        env = {**os.environ, **self.env, "TOOTHBENCH_OPTIONS": json.dumps(dict(options), sort_keys=True)}
        t0 = time.perf_counter()
        try:
            done = subprocess.run(argv, cwd=self.cwd, env=env, capture_output=True, text=True,
                                  timeout=self.timeout_s)
        except subprocess.TimeoutExpired as error:
            stderr = error.stderr.decode(errors="replace") if isinstance(error.stderr, bytes) else (
                error.stderr or "")
            raise MethodError(f"timed out after {self.timeout_s:g} s"
                              + (f"; stderr: {_tail(stderr)}" if stderr.strip() else "")
                              + f"; command: {shlex.join(argv)}") from None
        except OSError as error:
            raise MethodError(f"could not start {argv[0]!r}: {error}") from None
        elapsed = time.perf_counter() - t0
        if done.returncode != 0:
            raise MethodError(f"exit status {done.returncode}; stderr: {_tail(done.stderr) or '(empty)'}; "
                              f"command: {shlex.join(argv)}")
        if not out.is_file():
            raise MethodError(f"the command exited 0 but wrote no prediction at {out} (the {{out}} "
                              f"placeholder): {shlex.join(argv)}")
        return MethodResult(timings={"command": elapsed},
                            info={"stdout": _tail(done.stdout, 500)} if done.stdout.strip() else {})
