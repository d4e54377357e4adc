"""External highlight-removal programs: a command template, image in, image out.

``remove_highlights(image, mask, method="command", template="python my.py {in} {out}")`` writes the
image (and the mask) as PNG files into a temporary folder, runs the command, and reads the output
PNG back. Placeholders: ``{in}`` the input image (RGB PNG, the dataset's sRGB), ``{out}`` where the
program must write its (H, W, 3) result PNG, ``{mask}`` the tooth mask (uint8 0/255), ``{python}``
this interpreter. The command line is split like a shell would, but no shell runs it
(`recon.command_runner`, which also runs the external reconstruction methods).
On the command line of ``toothbench highlight``, ``--method "command:python my.py {in} {out}"`` is the
same; there, like every other method, the program is given the tooth's crop (``--frame full``: the
whole frame) and its mask, 8-bit sRGB (`eval.highlight`, "Fair scoring").
"""

from __future__ import annotations

import sys
import tempfile
from pathlib import Path

import cv2
import numpy as np

from recon.command_runner import CommandError, fill_template, parse_template, run_command
from recon.highlight_methods.registry import HighlightResult, check_image_mask, register_highlight_method
from synth.core.dataset import SampleFile
from synth.core.errors import InputError

__all__ = ["command", "PLACEHOLDERS"]

PLACEHOLDERS = ("in", "out", "mask", "python")

_WHAT = "highlight method 'command'"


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
        If the template lacks ``{in}``/``{out}`` or names an unknown placeholder
        (`recon.command_runner.parse_template`), the program fails, cannot be started or times out
        (`recon.command_runner.CommandError`, in the message), or its output is missing or of the
        wrong size.
    """
    image, mask = check_image_mask(image, mask)
    if "{in}" not in template or "{out}" not in template:
        raise InputError(f"{_WHAT}: template {template!r} must contain {{in}} and "
                         "{out}, e.g. 'python my_method.py {in} {out}'")
    args = parse_template(template, PLACEHOLDERS, what=_WHAT)
    with tempfile.TemporaryDirectory(prefix="toothbench-hl-") as folder:
        folder = Path(folder)
        paths = {"in": folder / SampleFile.IMAGE, "out": folder / "out.png", "mask": folder / SampleFile.MASK,
                 "python": sys.executable}
        cv2.imwrite(str(paths["in"]), image[..., ::-1])
        cv2.imwrite(str(paths["mask"]), mask.astype(np.uint8) * 255)
        try:
            run_command(fill_template(args, paths), timeout_s=timeout_s)
        except CommandError as error:
            raise InputError(f"{_WHAT}: {error}") from None
        out = cv2.imread(str(paths["out"]), cv2.IMREAD_COLOR)
        if out is None:
            raise InputError(f"{_WHAT}: {template!r} wrote no readable image at "
                             "{out}; it must write an RGB PNG there")
        out = np.ascontiguousarray(out[..., ::-1])
        if out.shape != image.shape:
            raise InputError(f"{_WHAT}: output is {out.shape}, expected "
                             f"{image.shape} (the input's size)")
    return HighlightResult(out, np.zeros(mask.shape, bool), "command", {"template": template,
                                                                      "timeout_s": timeout_s})
