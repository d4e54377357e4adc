"""Reconstruction methods by name, for suites: the registered ones, and external programs as methods.

A method follows the contract of `recon.method_registry` (what it reads, writes and raises) and is
looked up here by name (`get_method`): registered methods are added by their modules with
`@register_method("name")`; the built-in ones (`recon.methods_builtin`: the seed paper's method and
its baselines) are imported here. External methods are command templates (`CommandMethod`), e.g.
``"{python} my_method.py {image} {camera} {out}"``, run by `recon.command_runner`.
"""

from __future__ import annotations

import json
import os
import shlex
import sys
import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import recon.learned_prior  # noqa: F401  (registers learned-prior, beyond the paper)
import recon.methods_builtin  # noqa: F401  (registers the seed paper's method and its baselines)
import recon.relief  # noqa: F401  (registers shading-relief, beyond the paper)
import recon.saved_fit  # noqa: F401  (registers reference 7's saved result, ref7-saved-fit)
import recon.two_view  # noqa: F401  (registers two-view, beyond the paper)
from recon.command_runner import CommandError, fill_template, parse_template, run_command, text_tail
from recon.method_registry import METHOD_FACTORIES, Method, MethodError, MethodResult, SampleInputs
from synth.core.errors import InputError

__all__ = ["get_method", "available_methods", "CommandMethod", "PLACEHOLDERS"]

#: Placeholders of a command template.
PLACEHOLDERS: dict[str, str] = {
    "image": "path of image.png", "camera": "path of camera.json", "mask": "path of mask.png",
    "sample": "the staged sample folder (the contract files, plus any oracle_files)",
    "out": "path of the PLY to write (camera frame, mm)",
    "options": "the case's ablation switches as one JSON object",
    "python": "the Python interpreter running toothbench",
    "tooth": "the FDI number of the tooth being treated",
}


def available_methods() -> list[str]:
    """Names of the registered methods, sorted."""
    return sorted(METHOD_FACTORIES)


def get_method(name: str) -> Method:
    """A new instance of the registered method `name`.

    Raises
    ------
    InputError
        If no method of that name is registered.
    """
    if name not in METHOD_FACTORIES:
        known = ", ".join(sorted(METHOD_FACTORIES)) or "none"
        raise InputError(f"unknown method {name!r}; registered methods: {known}; or give the method a "
                         "'command' template to run an external program")
    method = METHOD_FACTORIES[name]()
    if not hasattr(method, "oracle_files"):
        method.oracle_files = ()
    return method


@dataclass
class CommandMethod:
    """An external program as a method: a command template run once per sample.

    The template is split like a shell line BEFORE the placeholders are filled, so paths with spaces
    stay one argument and no shell is involved (`recon.command_runner`). Placeholders:
    `PLACEHOLDERS`. The ablation switches also reach the program as the JSON environment variable
    TOOTHBENCH_OPTIONS.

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
        Ground-truth files staged for the program (see `recon.method_registry`).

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
        self._args = parse_template(self.command, PLACEHOLDERS, what=f"method {self.name!r}")

    def argv(self, inputs: SampleInputs, out: Path, options: Mapping[str, Any]) -> list[str]:
        """The program's argument list for one sample."""
        values = {"image": inputs.image, "camera": inputs.camera, "mask": inputs.mask,
                  "sample": inputs.sample, "out": out, "python": sys.executable, "tooth": inputs.tooth,
                  "options": json.dumps(dict(options), sort_keys=True)}
        return fill_template(self._args, values)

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
            done = run_command(argv, timeout_s=self.timeout_s, cwd=self.cwd, env=env)
        except CommandError as error:
            raise MethodError(str(error)) from None
        elapsed = time.perf_counter() - t0
        if not out.is_file():
            raise MethodError(f"the command exited 0 but wrote no prediction at {out} (the {{out}} "
                              f"placeholder): {shlex.join(argv)}")
        return MethodResult(timings={"command": elapsed},
                            info={"stdout": text_tail(done.stdout, 500)} if done.stdout.strip() else {})
