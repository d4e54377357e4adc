"""The method contract and registry: what a reconstruction method reads, returns and raises.

A method reads ONE sample through the dataset contract (README, "Datasets") and writes its
prediction as a PLY in the CAMERA frame of that sample (OpenCV axes, mm):

    method(inputs, out, *, options) -> MethodResult

`inputs` (`SampleInputs`) names `image.png`, `camera.json` and `mask.png` and nothing else: the suite
runner hands every method a staging folder that holds only those files (hard links; copies for
external programs, which then cannot write into the dataset), so a method cannot read the ground
truth (`tooth.ply`, `depth.exr`, `diffuse.png`, ...) by accident. A method that
is explicitly an oracle (an ablation with the true highlight map, say) lists the extra files it may
read in `oracle_files`; they are then staged too, and the case's `oracle_files` column records it.

A method that reads several views of one tooth sets ``sibling_views = True``: the suite runner then
also stages the contract files (never ground truth, whatever `oracle_files` says) of the same sample
(scene, tooth, seed, index) in each other view's dataset into ``<staging>/views/<view>/``
(`SIBLINGS_DIR`), and `SampleInputs.others` lists them (each with its `view`). Such a method reads
each view's camera.json only for the relative camera motion between the views (what the robot that
moved the endoscope knows), not for where the tooth is.

`options` is the dict of the case's ablation switches (`segmenter = "oracle"`, `no_gating = true`,
...). A method raises `InputError` for a switch it does not know; a method that can tell before
running has ``check_options(options, *, tooth)``, which a suite calls for every case before any
rendering, so a misspelt switch stops the suite at once instead of failing every case.

The evaluation (see `eval.suite`) maps the prediction from the camera frame into the ground truth's
tooth (world) frame with the inverse of camera.json's `T_cam_world` before scoring. With alignment on
this mapping is hidden by the similarity ICP; with alignment off (the calibrated-camera case) it is
what makes the scores mean anything.

Methods register by name with `@register_method("name")` (`recon.methods_builtin`: the seed paper's
method and its baselines); `recon.methods` looks them up and adds external programs as methods.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol, runtime_checkable

from synth.core.dataset import SampleFile
from synth.core.errors import InputError

__all__ = ["CONTRACT_FILES", "SIBLINGS_DIR", "SampleInputs", "MethodResult", "Method", "MethodError",
           "METHOD_FACTORIES", "register_method", "wants_sibling_views"]

#: The files every method may read: what a real endoscope setup also has (the mask stands in for a
#: segmenter's output; the built-in segmenters may ignore it).
CONTRACT_FILES: tuple[str, ...] = (SampleFile.IMAGE, SampleFile.CAMERA, SampleFile.MASK)
#: The folder of a staging folder that holds the other views of the sample, one subfolder per view.
SIBLINGS_DIR = "views"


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
    view : int or None
        The paper view of this sample's image, where known (set for the `others`).
    others : tuple of SampleInputs
        The same tooth seen from the other views (`SIBLINGS_DIR`), by increasing view; empty unless
        the method set ``sibling_views = True``. Their own `oracle` is always empty.
    """

    sample: Path
    image: Path
    camera: Path
    mask: Path
    oracle: Mapping[str, Path] = field(default_factory=dict)
    tooth: int | None = None
    view: int | None = None
    others: tuple[SampleInputs, ...] = ()

    @classmethod
    def from_folder(cls, folder: str | os.PathLike, *, tooth: int | None = None,
                    view: int | None = None) -> SampleInputs:
        """The inputs staged in `folder`: its contract files, any other file as an oracle file, and
        each ``views/<view>/`` subfolder as one of `others`.

        Raises
        ------
        InputError
            If a subfolder of ``views/`` is not named by a view number.
        """
        folder = Path(folder)
        oracle = {p.name: p for p in folder.iterdir()
                  if p.name not in CONTRACT_FILES and p.name != SIBLINGS_DIR}
        others = []
        siblings = folder / SIBLINGS_DIR
        if siblings.is_dir():
            for sub in siblings.iterdir():
                if not sub.is_dir() or not sub.name.isdigit():
                    raise InputError(f"{sub}: expected only folders named by a view number in {siblings}")
                others.append(cls(sub, sub / SampleFile.IMAGE, sub / SampleFile.CAMERA, sub / SampleFile.MASK,
                                  {}, tooth, int(sub.name)))
        others.sort(key=lambda o: o.view)
        return cls(folder, folder / SampleFile.IMAGE, folder / SampleFile.CAMERA, folder / SampleFile.MASK,
                   oracle, tooth, view, tuple(others))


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
    sibling_views : bool
        Optional (False when absent): the method reads the sample's other views (`SampleInputs.others`).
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


#: The registered methods: name -> factory of a new instance.
METHOD_FACTORIES: dict[str, Callable[[], Method]] = {}


def register_method(name: str) -> Callable:
    """Class or factory decorator: ``@register_method("proposed")`` makes
    ``recon.methods.get_method("proposed")`` return ``factory()``.

    Raises
    ------
    InputError
        If `name` is empty, has whitespace, or is already registered.
    """
    if not name or any(c.isspace() for c in name):
        raise InputError(f"method name {name!r}: expected a non-empty name without whitespace")

    def decorate(factory: Callable[[], Method]) -> Callable[[], Method]:
        if name in METHOD_FACTORIES and METHOD_FACTORIES[name] is not factory:
            raise InputError(f"method {name!r} is registered twice; pick another name")
        METHOD_FACTORIES[name] = factory
        return factory

    return decorate


def wants_sibling_views(method: Any) -> bool:
    """Whether `method` reads the sample's other views (its ``sibling_views``, False when absent)."""
    return bool(getattr(method, "sibling_views", False))
