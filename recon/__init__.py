"""recon: single-view occlusal-surface reconstruction (the seed paper's method), baselines, ablations.

The public names below are imported on first use (`synth.core.faces`)::

    from recon import reconstruct, resolve_ssm

    rec = reconstruct(sample.image, sample.camera, resolve_ssm("sjtu", 26), oracle_mask=sample.mask)
    rec.mesh                               # the surface in the camera frame, mm
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from synth.core.faces import lazy_face

_FACE = {
    "recon.reconstruction": ("METHODS", "ReconOptions", "Reconstruction", "parse_options", "reconstruct"),
    "recon.ssm": ("BuildOptions", "SSM", "build_ssm", "load_library", "load_ssm", "save_ssm",
        "ssm_from_real"),
    "recon.methods_builtin": ("resolve_ssm",),
    "recon.methods": ("CommandMethod", "available_methods", "get_method"),
    "recon.method_registry": ("MethodError", "MethodResult", "SampleInputs", "register_method"),
    "recon.segmentation": ("segment",),
    "recon.highlight": ("remove_highlights",),
    "recon.heightfield": ("height_field",),
}

_MODULE_OF = {name: module for module, names in _FACE.items() for name in names}
__all__ = ["METHODS", "ReconOptions", "Reconstruction", "parse_options", "reconstruct", "BuildOptions",
           "SSM", "build_ssm", "load_library", "load_ssm", "save_ssm", "ssm_from_real", "resolve_ssm",
           "CommandMethod", "available_methods", "get_method", "MethodError", "MethodResult",
           "SampleInputs", "register_method", "segment", "remove_highlights", "height_field"]
__getattr__, __dir__ = lazy_face(__name__, _MODULE_OF, globals())

if TYPE_CHECKING:  # pragma: no cover
    from recon.heightfield import height_field
    from recon.highlight import remove_highlights
    from recon.method_registry import MethodError, MethodResult, SampleInputs, register_method
    from recon.methods import CommandMethod, available_methods, get_method
    from recon.methods_builtin import resolve_ssm
    from recon.reconstruction import METHODS, ReconOptions, Reconstruction, parse_options, reconstruct
    from recon.segmentation import segment
    from recon.ssm import SSM, BuildOptions, build_ssm, load_library, load_ssm, save_ssm, ssm_from_real
