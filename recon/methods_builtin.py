"""The seed paper's method and its baselines as registered methods: ``proposed``, ``contour-ssm`` and
``mean-shape`` (see `recon.reconstruction`).

Every method takes, besides the reconstruction switches (`recon.reconstruction.parse_options`), the
option ``ssm``: the shape model to use, either a path to an SSM file (``toothbench ssm build``), in
which ``{tooth}`` is replaced by the case's FDI number, or ``"sjtu"`` (the default) for the real
sjtu-teeth SSM of the tooth found under ``$TOOTHBENCH_SHARED/data/sjtu-teeth/ssm`` or
``../shared/data/sjtu-teeth/ssm`` beside the checkout. Scored on the sjtu patient0 crowns, results
with the sjtu SSM are optimistic (those crowns are probably in its training set).

The benchmark prompt is the mask's centroid (`recon.segmentation.mask_centroid_prompt`): the methods read
mask.png for the prompt point and, with ``segmenter = "oracle"``, as the segmentation. With
``segmenter = "sam"`` the options ``sam_encoder`` and ``sam_decoder`` name SAM's ONNX files
(`recon.sam`), and ``sam_tau`` its mask threshold.
"""

from __future__ import annotations

import functools
import json
import os
import time
import warnings
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from recon.method_registry import MethodResult, SampleInputs, register_method
from recon.reconstruction import METHODS, parse_options, reconstruct
from recon.ssm.model import SSM, load_ssm, ssm_from_real
from synth.core.camera import Camera
from synth.core.dataset import decode
from synth.core.errors import InputError
from synth.core.paths import shared_root

__all__ = ["sjtu_ssm_dir", "resolve_ssm", "occlusal_patch_note", "PaperMethod"]

#: Built SSMs cut above this height percentile lack the crown's widest outline (see
#: `occlusal_patch_note`).
PATCH_PERCENTILE = 30.0


def occlusal_patch_note(ssm: SSM) -> str | None:
    """Why a built SSM may not serve a silhouette fit, or None.

    ``toothbench ssm build`` keeps, by default, the heights above the 70th percentile (the seed
    paper's occlusal cut, Z_th): an open patch of the crown's top, narrower than its widest
    outline, which lies lower. Fitted to a silhouette, such a template is inflated and tilted to
    fill the mask. Measured on the nightly suite (tooth 26, 6 cases per method, bench/ssm_purpose.py):
    mean RMSD with the default-cut SSM 1.40 / 1.34 / 0.62 mm (proposed / contour-ssm /
    mean-shape) against 0.29 / 0.30 / 0.29 mm for the same members built with
    ``--z-percentile 20``.
    """
    options = ssm.provenance.get("options", {}) if isinstance(ssm.provenance, dict) else {}
    if options.get("z_method", "percentile") != "percentile" or "percentile" not in options:
        return None
    percentile = float(options["percentile"])
    if percentile <= PATCH_PERCENTILE:
        return None
    return (f"the SSM of tooth {ssm.fdi} was built with --z-percentile {percentile:g}: an occlusal "
            "patch narrower than the crown's outline, which a silhouette fit inflates (nightly "
            "suite: RMSD 1.40 mm against 0.29 with --z-percentile 20); for reconstruction build it "
            "with 'toothbench ssm build ... --z-percentile 20'")


def sjtu_ssm_dir() -> Path:
    """The sjtu-teeth SSM folder: $TOOTHBENCH_SHARED/data/..., else ../shared/data/... by the repo."""
    return shared_root() / "data" / "sjtu-teeth" / "ssm"


@functools.lru_cache(maxsize=8)
def _load(spec: str, tooth: int | None) -> SSM:
    if spec == "sjtu":
        if tooth is None:
            raise InputError("the sjtu SSM needs the tooth's FDI number; pass --tooth")
        folder = sjtu_ssm_dir()
        if not folder.exists():
            raise InputError(f"ssm='sjtu' needs the sjtu-teeth SSM at {folder}; set TOOTHBENCH_SHARED, or "
                             "build a model with 'toothbench ssm build' and pass its path as ssm")
        return ssm_from_real(folder, tooth)
    path = Path(spec.replace("{tooth}", str(tooth)) if "{tooth}" in spec else spec).expanduser()
    if "{tooth}" in spec and tooth is None:
        raise InputError(f"ssm {spec!r} names {{tooth}}, but the tooth is not known; pass --tooth")
    ssm = load_ssm(path)
    note = occlusal_patch_note(ssm)
    if note:  # once per file and process (this function is cached)
        warnings.warn(f"{path}: {note}", stacklevel=3)
    return ssm


def resolve_ssm(spec: str, tooth: int | None) -> SSM:
    """The SSM an ``ssm`` option names (see the module docstring).

    Raises
    ------
    InputError
        If the file or folder is missing, or its tooth type differs from `tooth`.
    """
    ssm = _load(str(spec), tooth)
    if tooth is not None and int(ssm.fdi) != int(tooth):
        raise InputError(f"the SSM {spec!r} models tooth {ssm.fdi}, but the case is tooth {tooth}")
    return ssm


class PaperMethod:
    """One of `recon.reconstruction.METHODS`, as the suite runner calls it."""

    oracle_files: tuple[str, ...] = ()

    def __init__(self, name: str):
        self.name = name

    def check_options(self, options: Mapping[str, Any], *, tooth: int | None = None) -> None:
        """Refuse a switch this method does not know, a value out of range, or an SSM that cannot
        be found, before any work (a suite checks every case's switches up front).

        Raises
        ------
        InputError
            Naming the switch or the SSM.
        """
        opts = dict(options)
        resolve_ssm(opts.pop("ssm", "sjtu"), tooth)
        parse_options(self.name, opts)

    def __call__(self, inputs: SampleInputs, out: Path, *, options: Mapping[str, Any]) -> MethodResult:
        opts = dict(options)
        spec = opts.pop("ssm", "sjtu")
        t0 = time.perf_counter()
        ssm = resolve_ssm(spec, inputs.tooth)
        camera = Camera.load(inputs.camera)
        image = decode(inputs.image)
        mask = decode(inputs.mask) > 0
        load_s = time.perf_counter() - t0
        result = reconstruct(image, camera, ssm, method=self.name, options=opts, oracle_mask=mask)
        data = result.mesh.export(file_type="ply", encoding="binary")
        tmp = out.with_name(f".{out.name}.tmp")
        tmp.write_bytes(data)
        os.replace(tmp, out)
        info = result.info()
        info["ssm"] = str(spec)
        json.dumps(info)  # must be JSON-serialisable for the run's cases.jsonl
        return MethodResult(timings={"load": load_s, **result.timings}, info=info)


for _name in METHODS:
    register_method(_name)(functools.partial(PaperMethod, _name))
