"""The teeth-source interface: what every source of tooth meshes yields, and how sources are named."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Protocol, runtime_checkable

import numpy as np
import trimesh

from synth.core.errors import InputError

__all__ = ["Tooth", "TeethSource", "require_watertight", "tooth_centroid", "volume_and_centroid"]


def volume_and_centroid(mesh: trimesh.Trimesh) -> tuple[float, np.ndarray]:
    """Signed enclosed volume and its centroid, from signed tetrahedra about the bounds' centre
    (precise far from the origin); what trimesh's mass properties give for a closed mesh, without
    the inertia they also integrate. The volume is negative for an inward-wound mesh.

    Returns
    -------
    volume : float
        mm^3.
    centroid : (3,) float64
        The bounds' centre when the volume is 0.
    """
    ref = np.asarray(mesh.bounds, dtype=np.float64).mean(axis=0)
    v = np.asarray(mesh.vertices, dtype=np.float64) - ref
    f = np.asarray(mesh.faces)
    a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    six_volume = np.einsum("ij,ij->i", a, np.cross(b, c))
    total = float(six_volume.sum())
    if total == 0:
        return 0.0, ref
    return total / 6.0, ref + (six_volume[:, None] * (a + b + c)).sum(axis=0) / (4.0 * total)


def tooth_centroid(mesh: trimesh.Trimesh) -> np.ndarray:
    """The origin of a tooth's local frame: the centroid of the enclosed volume for a watertight mesh,
    else the area-weighted centroid of the surface. Every teeth source uses this one definition.

    Returns
    -------
    (3,) float64
    """
    if mesh.is_watertight:
        volume, centroid = volume_and_centroid(mesh)
        if volume > 0:
            return centroid
    return np.asarray(mesh.centroid, dtype=np.float64)


def require_watertight(mesh: trimesh.Trimesh, *, what: str, why: str) -> None:
    """Refuse an open crown where a closed one is needed.

    Parameters
    ----------
    mesh : trimesh.Trimesh
    what : str
        What the mesh is, for the message: its file, or its source and seed.
    why : str
        What needs it closed (e.g. "the sss preset fills the enamel with a medium").

    Raises
    ------
    InputError
        If `mesh` is not watertight, with the number of open edges and how to fix it.
    """
    if mesh.is_watertight:
        return
    open_edges = int(len(trimesh.grouping.group_rows(mesh.edges_sorted, require_count=1)))
    raise InputError(f"{what} is not watertight ({open_edges} open edges); {why}. Close it first "
                     "(an ios: source caps the cervical opening unless cap=False; a mesh from "
                     "elsewhere needs its holes filled), or use a source that makes closed crowns "
                     "('procedural', 'ssm:PATH')")


@dataclass
class Tooth:
    """One individual tooth crown.

    Attributes
    ----------
    mesh : trimesh.Trimesh
        The crown surface in the tooth's local frame (origin at `tooth_centroid`, +Z occlusal; see
        `synth.core.fdi`), mm. Watertight where the source allows (`watertight` says).
    fdi : int
        FDI number.
    seed : int or None
        The seed that produced this individual; None for a tooth read from a file.
    source : str
        The source spec that produced it ('procedural', 'ssm:PATH', 'ios:PATH').
    params : dict
        Every parameter that was sampled or read, JSON-serialisable.
    neighbours : dict[int, trimesh.Trimesh]
        Neighbouring teeth in the same local frame, when the source has them (jaw scans).
    gingiva : trimesh.Trimesh or None
        The gingiva in the same local frame, when the source has it.
    """

    mesh: trimesh.Trimesh
    fdi: int
    seed: int | None
    source: str
    params: dict[str, Any] = field(default_factory=dict)
    neighbours: dict[int, trimesh.Trimesh] = field(default_factory=dict)
    gingiva: trimesh.Trimesh | None = None

    @property
    def watertight(self) -> bool:
        return bool(self.mesh.is_watertight)

    @property
    def extents_mm(self) -> np.ndarray:
        """(3,) float64 AABB side lengths in the local frame, mm."""
        return np.asarray(self.mesh.extents, dtype=np.float64)


@runtime_checkable
class TeethSource(Protocol):
    """Anything that yields one `Tooth` per (FDI number, seed); the same seed gives the same mesh."""

    spec: str

    def available(self) -> tuple[int, ...]:
        """FDI numbers this source can produce."""

    def sample(self, fdi: int, seed: int) -> Tooth:
        """The individual `seed` of tooth `fdi`.

        Raises
        ------
        InputError
            If `fdi` is not a tooth this source has.
        """
