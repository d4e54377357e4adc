"""Procedural crowns, stage 3: one seeded individual in the tooth's local frame, and the source."""

from __future__ import annotations

import numbers

import numpy as np
import trimesh

from synth.core import fdi as _fdi
from synth.core.errors import InputError
from synth.teeth.base import Tooth, tooth_centroid
from synth.teeth.procedural.anatomy import SUPPORTED_TEETH, anatomy_for, sample_params
from synth.teeth.procedural.surface import crown_mesh

__all__ = ["ProceduralSource", "procedural_crown", "sample_crown_params"]

_FIXED_KEYS = ("generator", "type")


def sample_crown_params(fdi: int, *, seed: int) -> dict:
    """The parameters `procedural_crown(fdi, seed=seed)` uses before overrides.

    Parameters
    ----------
    fdi : int
        A supported FDI number (`ProceduralSource().available()`).
    seed : int
        The individual; drawn from `numpy.random.default_rng([fdi, seed])`.

    Returns
    -------
    dict
        JSON-serialisable shape parameters (see `anatomy.sample_params`).

    Raises
    ------
    InputError
        If `fdi` is not supported or `seed` is not a non-negative integer.
    """
    if isinstance(seed, bool) or not isinstance(seed, numbers.Integral) or seed < 0:
        raise InputError(f"seed is {seed!r}; expected a non-negative integer")
    value = _fdi.validate_fdi(fdi)
    anatomy_for(value)
    return sample_params(value, np.random.default_rng([value, int(seed)]))


def _apply_overrides(params: dict, overrides: dict) -> dict:
    out = dict(params)
    for key, value in overrides.items():
        if key not in params or key in _FIXED_KEYS:
            raise InputError(
                f"unknown procedural crown parameter {key!r} for a {params['type']}; expected one "
                f"of {sorted(k for k in params if k not in _FIXED_KEYS)}")
        old = params[key]
        if key == "cusps":
            if not isinstance(value, dict) or set(value) != set(old):
                raise InputError(f"override 'cusps' must be a dict with the cusps {sorted(old)}; "
                                 f"got {value!r}")
            for name, cusp in value.items():
                if not isinstance(cusp, dict) or set(cusp) != set(old[name]):
                    raise InputError(f"override cusps[{name!r}] must be a dict with the keys "
                                     f"{sorted(old[name])}; got {cusp!r}")
            out[key] = {n: {k: float(v) for k, v in c.items()} for n, c in value.items()}
        elif isinstance(old, bool):
            if not isinstance(value, (bool, np.bool_)):
                raise InputError(f"override {key!r} is {value!r}; expected True or False")
            out[key] = bool(value)
        else:
            if isinstance(value, bool) or not isinstance(value, numbers.Real) \
                    or not np.isfinite(value):
                raise InputError(f"override {key!r} is {value!r}; expected a finite number like "
                                 f"the sampled {old!r}")
            out[key] = float(value)
    for key in ("mesiodistal_mm", "buccolingual_mm", "crown_length_mm", "cervical_mesiodistal_mm",
                "cervical_buccolingual_mm", "fissure_width_mm", "shoulder_mm",
                "valley_softness_mm", "outline_n"):
        if out[key] <= 0:
            raise InputError(f"crown parameter {key!r} is {out[key]!r}; expected a positive value")
    for key in ("fissure_depth_mm", "pit_depth_mm", "wear_mm", "cut_mm"):
        if out[key] < 0:
            raise InputError(f"crown parameter {key!r} is {out[key]!r}; expected >= 0")
    if out["cut_mm"] >= 0.6 * out["crown_length_mm"]:
        raise InputError(f"crown parameter 'cut_mm' is {out['cut_mm']!r}; expected below 60% of "
                         f"crown_length_mm ({out['crown_length_mm']!r})")
    return out


def procedural_crown(fdi: int, *, seed: int, resolution_mm: float = 0.08, **overrides) -> Tooth:
    """One anatomical procedural crown of tooth `fdi`, individual `seed`.

    Parameters
    ----------
    fdi : int
        A premolar or first/second molar (`ProceduralSource().available()`); left and right teeth
        are mirror images of one another in X.
    seed : int
        The individual (non-negative). The same seed gives the same mesh, byte for byte.
    resolution_mm : float
        Marching-cubes voxel size, mm; about the vertex spacing (0.08 resolves the fissures at
        render resolution, ~0.05 mm per pixel at 35 mm).
    **overrides
        Replace sampled parameters by name (see `sample_crown_params`), e.g. ``carabelli=True``,
        ``wear_mm=0.0``, ``fissure_depth_mm=0.8``.

    Returns
    -------
    Tooth
        `mesh`: a closed, outward-oriented crown in the tooth's local frame, mm: origin at the
        centroid of the enclosed volume (`synth.teeth.base.tooth_centroid`), +Z occlusal (cusps on
        top, the flat-ish cervical cap at the bottom), mesial = +Y, buccal = +X * `buccal_sign(fdi)`.
        `params`: every parameter used, plus 'seed', 'fdi', 'resolution_mm' and
        'centroid_offset_mm' (where the canonical-frame centroid was). `source` is 'procedural'.

    Raises
    ------
    InputError
        If `fdi` is not supported, `seed` is not a non-negative integer, an override is unknown or
        out of range, or `resolution_mm` is outside [0.02, 0.5].

    References
    ----------
    See `synth.teeth.procedural.anatomy` (Wheeler's Dental Anatomy; Ash & Nelson).
    """
    value = _fdi.validate_fdi(fdi)
    params = _apply_overrides(sample_crown_params(value, seed=seed), overrides)
    mesh = crown_mesh(params, resolution_mm=float(resolution_mm))
    sign = _fdi.buccal_sign(value)
    vertices = np.array(mesh.vertices)
    faces = np.array(mesh.faces)
    if sign < 0:
        vertices[:, 0] *= -1.0
        faces = faces[:, ::-1]
    mesh = trimesh.Trimesh(vertices, faces, process=False)
    centroid = tooth_centroid(mesh)
    mesh.vertices = vertices - centroid
    record = dict(params)
    record.update(fdi=value, seed=int(seed), resolution_mm=float(resolution_mm),
                  centroid_offset_mm=[float(c) for c in centroid])
    return Tooth(mesh=mesh, fdi=value, seed=int(seed), source="procedural", params=record)


class ProceduralSource:
    """Teeth source 'procedural': anatomical crowns made from Wheeler's tables, seeded.

    Examples
    --------
    >>> tooth = ProceduralSource().sample(26, seed=3)      # doctest: +SKIP
    """

    spec = "procedural"

    def __init__(self, *, resolution_mm: float = 0.08) -> None:
        self.resolution_mm = float(resolution_mm)

    def available(self) -> tuple[int, ...]:
        """FDI numbers this source makes: premolars and first/second molars of all quadrants."""
        return SUPPORTED_TEETH

    def sample(self, fdi: int, seed: int) -> Tooth:
        """The individual `seed` of tooth `fdi` (see `procedural_crown`).

        Raises
        ------
        InputError
            If `fdi` is not a tooth this source has.
        """
        return procedural_crown(fdi, seed=seed, resolution_mm=self.resolution_mm)
