"""synth: tooth sources, scenes and Mitsuba rendering of ground-truth image-mesh datasets.

The public names below are imported on first use (`synth.core.faces`), so ``import synth`` stays
cheap::

    from synth import Dataset, generate, load_scene

    generate(load_scene("test_small"), "data26", n=2, seed=0)
    sample = Dataset("data26")[0]          # image, mask, depth, normals, camera, tooth, ...
"""

from __future__ import annotations

from typing import TYPE_CHECKING

__version__ = "0.1.0"

from synth.core.faces import lazy_face  # noqa: E402  (after __version__, which synth.core reads)

_FACE = {
    "synth.core.reader": ("Dataset", "Sample"),
    "synth.core.camera": ("Camera",),
    "synth.core.errors": ("InputError",),
    "synth.core.dataset": ("SampleFile", "VerifyReport", "verify"),
    "synth.scene_config": ("SceneConfig", "builtin_scenes", "load_scene", "scene_from_dict"),
    "synth.scene": ("SampledScene", "sample_scene"),
    "synth.generation": ("GenerateResult", "generate"),
}

_MODULE_OF = {name: module for module, names in _FACE.items() for name in names}
__all__ = ["__version__", "Dataset", "Sample", "Camera", "InputError", "SampleFile", "VerifyReport",
           "verify", "SceneConfig", "builtin_scenes", "load_scene", "scene_from_dict", "SampledScene",
           "sample_scene", "GenerateResult", "generate"]
__getattr__, __dir__ = lazy_face(__name__, _MODULE_OF, globals())

if TYPE_CHECKING:  # pragma: no cover
    from synth.core.camera import Camera
    from synth.core.dataset import SampleFile, VerifyReport, verify
    from synth.core.errors import InputError
    from synth.core.reader import Dataset, Sample
    from synth.generation import GenerateResult, generate
    from synth.scene import SampledScene, sample_scene
    from synth.scene_config import SceneConfig, builtin_scenes, load_scene, scene_from_dict
