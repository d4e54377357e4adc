"""External highlight-removal programs: a command template, image in, image out.

``remove_highlights(image, mask, method="command", template="python my.py {in} {out}")`` writes the
image (and the mask) as PNG files into a temporary folder, runs the command, and reads the output
PNG back. Placeholders: ``{in}`` the input image (RGB PNG, the dataset's sRGB), ``{out}`` where the
program must write its (H, W, 3) result PNG, ``{mask}`` the tooth mask (uint8 0/255), ``{python}``
this interpreter. The command line is split like a shell would (`shlex`), but no shell runs it.
On the command line of ``toothbench highlight``, ``--method "command:python my.py {in} {out}"`` is the
same.
"""

from __future__ import annotations

import shlex
import subprocess
import sys
import tempfile
from pathlib import Path

import cv2
import numpy as np

from recon.highlight import HighlightResult, _check, register_highlight_method
from synth.core.errors import InputError

__all__ = ["command", "PLACEHOLDERS"]

PLACEHOLDERS = ("in", "out", "mask", "python")


@register_highlight_method("command")
def command(image: np.ndarray, mask: np.ndarray | None = None, *, template: str = "",
            timeout_s: float = 600.0) -> HighlightResult:
    """Run an external program on `image` (module docstring).

    Parameters
    ----------
    image : (H, W, 3) uint8
    mask : (H, W) bool, optional
    template : str
        The command line, with placeholders ``{in}`` and ``{out}`` (required), ``{mask}``, ``{python}``.
    timeout_s : float

    Returns
    -------
    HighlightResult
        `detected` is all False (the program reports no detections).

    Raises
    ------
    InputError
        If the template lacks ``{in}``/``{out}`` or names an unknown placeholder, the program fails
        or times out, or its output is missing or of the wrong size.
    """
    image, mask = _check(image, mask)
    if "{in}" not in template or "{out}" not in template:
        raise InputError(f"highlight method 'command': template {template!r} must contain {{in}} and "
                         "{out}, e.g. 'python my_method.py {in} {out}'")
    with tempfile.TemporaryDirectory(prefix="toothbench-hl-") as folder:
        folder = Path(folder)
        paths = {"in": folder / "image.png", "out": folder / "out.png", "mask": folder / "mask.png",
                 "python": sys.executable}
        cv2.imwrite(str(paths["in"]), image[..., ::-1])
        cv2.imwrite(str(paths["mask"]), mask.astype(np.uint8) * 255)
        try:
            argv = [part.format(**{k: str(v) for k, v in paths.items()})
                    for part in shlex.split(template)]
        except (KeyError, IndexError, ValueError) as error:
            raise InputError(f"highlight method 'command': template {template!r}: bad placeholder "
                             f"{error}; known: {', '.join('{' + p + '}' for p in PLACEHOLDERS)}") from None
        try:
            done = subprocess.run(argv, capture_output=True, text=True, timeout=timeout_s)
        except FileNotFoundError:
            raise InputError(f"highlight method 'command': program {argv[0]!r} not found") from None
        except subprocess.TimeoutExpired:
            raise InputError(f"highlight method 'command': {template!r} ran past timeout_s="
                             f"{timeout_s}") from None
        if done.returncode != 0:
            raise InputError(f"highlight method 'command': {template!r} exited with status "
                             f"{done.returncode}: {done.stderr.strip()[-500:]}")
        out = cv2.imread(str(paths["out"]), cv2.IMREAD_COLOR)
        if out is None:
            raise InputError(f"highlight method 'command': {template!r} wrote no readable image at "
                             "{out}; it must write an RGB PNG there")
        out = np.ascontiguousarray(out[..., ::-1])
        if out.shape != image.shape:
            raise InputError(f"highlight method 'command': output is {out.shape}, expected "
                             f"{image.shape} (the input's size)")
    return HighlightResult(out, np.zeros(mask.shape, bool), "command", {"template": template,
                                                                      "timeout_s": timeout_s})
