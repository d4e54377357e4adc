"""Reference 7's own result as a method: the teeth its saved five-photo fit reconstructed, replayed.

Chen et al. (IEEE TVCG 2024, reference 7 of the seed paper) fit a parametric teeth model to five
intra-oral photos at once and save, per photo, the camera they estimated and, per tooth, the
reconstructed surface (``UPPER_PRED``/``LOWER_PRED``: 1500 points in the sjtu-teeth SSM's
correspondence; `synth.photos.read_fit_teeth`). Method ``ref7-saved-fit`` (option ``fit = PATH``,
'{shared}' standing for the shared data folder)
writes that reconstruction of the sample's tooth, meshed with the SSM's own triangulation of those
points, in the camera frame of the photo: the points go from the arch frame into the camera with
that photo's *fitted* extrinsics (its own estimate, not the sample's ground-truth pose), so the
score measures the published method's output on real photos exactly as every other method's.

Which of the fit's photos the sample is comes from the sample's intrinsics: a real sample's
camera.json carries the fit's intrinsics scaled to the photo (`synth.photos`), and each photo's
differ. A sample whose intrinsics match none of the fit's photos is an error (a render, say).
The method uses all five photos (it is a multi-view method); the single-view methods here see one.
"""

from __future__ import annotations

import time
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import trimesh

from recon.method_registry import MethodError, MethodResult, SampleInputs, register_method
from recon.methods_builtin import sjtu_ssm_dir
from synth.core.camera import Camera
from synth.core.errors import InputError
from synth.core.io import atomic_path
from synth.core.paths import shared_root
from synth.photos import read_fit, read_fit_teeth
from synth.teeth.ssm import load_real_ssm

__all__ = ["SavedFitMethod"]


def _fit_path(value: Any) -> Path:
    return Path(str(value).replace("{shared}", str(shared_root()))).expanduser()


@register_method("ref7-saved-fit")
class SavedFitMethod:
    """Reference 7's saved reconstruction of the sample's tooth (module docstring)."""

    name = "ref7-saved-fit"
    oracle_files: tuple[str, ...] = ()

    def check_options(self, options: Mapping[str, Any], *, tooth: int | None = None) -> None:
        """Raises InputError unless the options are exactly ``fit = PATH`` naming a file."""
        unknown = sorted(set(options) - {"fit"})
        if unknown:
            raise InputError(f"ref7-saved-fit: unknown option(s) {unknown}; "
                             "it takes fit = PATH (the saved fit)")
        if "fit" not in options:
            raise InputError("ref7-saved-fit needs fit = PATH: the saved fit (.h5) of the photos")
        if not _fit_path(options["fit"]).is_file():
            raise InputError(f"ref7-saved-fit: fit {options['fit']!r} is not a file")

    def __call__(self, inputs: SampleInputs, out: Path, *, options: Mapping[str, Any]) -> MethodResult:
        self.check_options(options, tooth=inputs.tooth)
        t0 = time.perf_counter()
        if inputs.tooth is None:
            raise InputError("ref7-saved-fit needs the tooth's FDI number")
        path = _fit_path(options["fit"])
        camera = Camera.load(inputs.camera)
        fits = read_fit(path)
        size = (camera.width, camera.height)
        matches = []
        for index, fit in enumerate(fits):
            try:
                K = fit.K(size)
            except InputError:
                continue
            if np.allclose(K, camera.K, rtol=1e-9, atol=1e-9):
                matches.append(index)
        if len(matches) != 1:
            raise MethodError(f"the sample's intrinsics match {len(matches)} of the {len(fits)} photos of "
                              f"{path}; expected exactly one (a real sample imported with this fit)")
        teeth = read_fit_teeth(path)
        if inputs.tooth not in teeth:
            raise MethodError(f"{path} reconstructed no tooth {inputs.tooth}; it has {sorted(teeth)}")
        fit = fits[matches[0]]
        points = teeth[inputs.tooth] @ fit.T_cam_arch()[:3, :3].T + fit.T_cam_arch()[:3, 3]
        faces = load_real_ssm(sjtu_ssm_dir(), inputs.tooth, subdivisions=0).faces
        if len(points) != int(faces.max()) + 1:
            raise MethodError(f"{path}: tooth {inputs.tooth} has {len(points)} points, the SSM's "
                              f"triangulation {int(faces.max()) + 1}")
        mesh = trimesh.Trimesh(points, faces, process=False)
        with atomic_path(out) as tmp:
            mesh.export(tmp, file_type="ply")
        return MethodResult(timings={"replay": time.perf_counter() - t0},
                            info={"photo": matches[0], "fit": str(path), "n_points": len(points)})
