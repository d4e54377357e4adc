"""Jaw scan geometry: a labelled jaw scan (`JawScan`), its arch frame, and one tooth extracted into its
local frame. Reading a scan from its files is `synth.teeth.jaw.load_jaw_scan`.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import trimesh

from synth.core import fdi as _fdi
from synth.core.errors import InputError
from synth.teeth.base import Tooth, tooth_centroid
from synth.teeth.cap import cap_boundaries, largest_component

__all__ = ["JawScan", "tooth_centroids", "arch_frame", "extract_tooth"]


# --------------------------------------------------------------------------------------------------
# the scan


@dataclass
class JawScan:
    """One labelled jaw scan.

    Attributes
    ----------
    mesh : trimesh.Trimesh
        The whole surface (teeth and gingiva) in the scan's frame, mm; faces in file order.
    face_fdi : (n_faces,) int64
        FDI number of each face, 0 for gingiva.
    jaw : str
        'upper' or 'lower'.
    path : Path
        The mesh file.
    labels_path : Path or None
        The Teeth3DS JSON, None for a .vtp.
    format : str
        'vtp' or 'teeth3ds'.
    label_map : str
        The label map's name, or 'custom' for a dict.
    units : str
        The units given ('auto' resolved to 'mm').
    scale_to_mm : float
        Factor applied to the file's coordinates.
    id_patient : str or None
        Teeth3DS "id_patient".
    """

    mesh: trimesh.Trimesh
    face_fdi: np.ndarray
    jaw: str
    path: Path
    labels_path: Path | None = None
    format: str = "vtp"
    label_map: str = "mesh-labeler"
    units: str = "mm"
    scale_to_mm: float = 1.0
    id_patient: str | None = None

    @property
    def teeth(self) -> tuple[int, ...]:
        """FDI numbers present, sorted."""
        return tuple(int(t) for t in np.unique(self.face_fdi) if t != 0)

    def face_mask(self, fdi: int) -> np.ndarray:
        """(n_faces,) bool: the faces of tooth `fdi` (0: the gingiva)."""
        return self.face_fdi == int(fdi)

    def submesh(self, fdi: int) -> trimesh.Trimesh:
        """The faces of tooth `fdi` (0: the gingiva) as a mesh in the scan frame (may be empty)."""
        part = trimesh.Trimesh(self.mesh.vertices, self.mesh.faces[self.face_mask(fdi)],
                               process=False)
        part.remove_unreferenced_vertices()
        return part

    def require_tooth(self, fdi: int) -> int:
        """`fdi` validated and present.

        Raises
        ------
        InputError
            If `fdi` is not a permanent tooth or is not in the scan.
        """
        fdi = _fdi.validate_fdi(fdi)
        if fdi not in self.teeth:
            raise InputError(f"{self.path}: tooth {fdi} is not in this scan; the teeth present are "
                             f"{', '.join(map(str, self.teeth)) or 'none'}")
        return fdi


# --------------------------------------------------------------------------------------------------
# arch frame


def _area_centroid(mesh: trimesh.Trimesh) -> np.ndarray:
    tri = mesh.triangles
    area = mesh.area_faces
    if area.sum() <= 0:
        return tri.reshape(-1, 3).mean(axis=0)
    return (tri.mean(axis=1) * area[:, None]).sum(axis=0) / area.sum()


def tooth_centroids(scan: JawScan) -> dict[int, np.ndarray]:
    """Area-weighted centroid of each tooth's largest connected piece, scan frame, mm.

    Returns
    -------
    dict[int, (3,) float64]
        FDI number -> centroid.
    """
    return {t: _area_centroid(largest_component(scan.submesh(t))[0]) for t in scan.teeth}


def _occlusal_votes(scan: JawScan, teeth: list[int], centroids: dict[int, np.ndarray]) -> np.ndarray:
    """(k, 3) unit vectors, per tooth, from its cervical line (where it meets the gingiva, else its
    open boundary) to its centroid: the crown lies occlusal of its cervical line."""
    faces = scan.mesh.faces
    gum_vertices = np.zeros(len(scan.mesh.vertices), dtype=bool)
    gum_vertices[faces[scan.face_fdi == 0].ravel()] = True
    votes = []
    for t in teeth:
        tooth_v = np.unique(faces[scan.face_fdi == t].ravel())
        cervical = tooth_v[gum_vertices[tooth_v]]
        if len(cervical) < 3:
            sub = scan.submesh(t)
            edges = sub.edges_sorted
            _, inv, cnt = np.unique(edges, axis=0, return_inverse=True, return_counts=True)
            boundary = np.unique(edges[cnt[inv.ravel()] == 1].ravel())
            points = sub.vertices[boundary]
        else:
            points = scan.mesh.vertices[cervical]
        if len(points) < 3:
            continue
        v = centroids[t] - points.mean(axis=0)
        if np.linalg.norm(v) > 1e-9:
            votes.append(v / np.linalg.norm(v))
    return np.array(votes).reshape(-1, 3)


def arch_frame(scan: JawScan) -> np.ndarray:
    """The arch frame of a jaw scan: the seed paper's template frame with +Z occlusal.

    Origin O: the mean of the tooth centroids (`tooth_centroids`), third molars excluded.
    +Z: the normal of the least-squares plane through those centroids, signed occlusally (from each
    tooth's cervical line towards its crown: down for an upper jaw). +Y: anterior, from O towards the
    midpoint of the central incisors' centroids (11/21 or 31/41), projected into the plane; without
    both central incisors, from the midpoint of the rearmost left-right pair of the same tooth type
    to that of the frontmost pair. +X = Y x Z (the patient's left in an upper jaw).

    The paper ("Template construction", after its reference 7) names these axes differently: its
    +Z is our +Y (O towards the incisor midpoint A); its horizontal plane (helped by the second
    molars' centroids) is our XY plane, so its X/Y are our X/Z up to sign. We follow the frames of
    `synth.core.fdi`: +Z occlusal, +Y anterior.

    Parameters
    ----------
    scan : JawScan

    Returns
    -------
    (4, 4) float64
        T_arch_from_scan: homogeneous transform taking scan coordinates to arch coordinates (mm).

    Raises
    ------
    InputError
        If there are fewer than three teeth (third molars aside), their centroids are collinear,
        the occlusal side cannot be told, or neither both central incisors nor two left-right
        pairs are present to give the anterior direction.

    References
    ----------
    Seed paper, section "Template construction" (coordinate system after its reference 7).
    """
    centroids = tooth_centroids(scan)
    teeth = [t for t in centroids if t % 10 != 8]
    present = ", ".join(map(str, scan.teeth))
    if len(teeth) < 3:
        raise InputError(f"{scan.path}: needs at least three teeth (third molars aside) for the arch "
                         f"frame; it has {present}. Load the tooth as a single-tooth file instead "
                         "(IOSSource with up=/anterior=)")
    points = np.array([centroids[t] for t in teeth])
    origin = points.mean(axis=0)
    _, s, vt = np.linalg.svd(points - origin)
    if s[1] < 0.05 * s[0]:
        raise InputError(f"{scan.path}: the centroids of teeth {present} lie on a line, so the "
                         "occlusal plane is undetermined; needs teeth from both sides or along a "
                         "curve of the arch")
    z = vt[2]
    votes = _occlusal_votes(scan, teeth, centroids)
    score = float((votes @ z).sum()) if len(votes) else 0.0
    if abs(score) < 0.25 * max(len(votes), 1):
        gum = scan.submesh(0)
        if len(gum.faces) == 0:
            raise InputError(f"{scan.path}: cannot tell the occlusal side (the teeth have no "
                             "cervical boundary and there is no gingiva)")
        score = float((origin - _area_centroid(gum)) @ z)
    if score < 0:
        z = -z

    quadrants = (1, 2) if scan.jaw == "upper" else (4, 3)
    pairs = sorted(p for p in range(1, 8) if all(q * 10 + p in centroids for q in quadrants))
    incisors = [q * 10 + 1 for q in quadrants]
    if all(t in centroids for t in incisors):
        y = (centroids[incisors[0]] + centroids[incisors[1]]) / 2 - origin
    elif len(pairs) >= 2:
        def mid(p):
            return (centroids[quadrants[0] * 10 + p] + centroids[quadrants[1] * 10 + p]) / 2
        y = mid(pairs[0]) - mid(pairs[-1])
    else:
        raise InputError(f"{scan.path}: cannot tell the anterior direction: needs both central "
                         f"incisors ({incisors[0]} and {incisors[1]}) or two left-right pairs of "
                         f"the same tooth types; it has {present}")
    y = y - z * float(y @ z)
    if np.linalg.norm(y) < 1e-6:
        raise InputError(f"{scan.path}: the anterior direction is along the occlusal normal; the "
                         "tooth labels or geometry look inconsistent")
    y /= np.linalg.norm(y)
    x = np.cross(y, z)
    rotation = np.stack([x, y, z])
    transform = np.eye(4)
    transform[:3, :3] = rotation
    transform[:3, 3] = -rotation @ origin
    return transform


# --------------------------------------------------------------------------------------------------
# extraction


def extract_tooth(scan: JawScan, fdi: int, *, cap: bool = True, neighbours: bool = True,
                  gingiva: bool = True, frame: np.ndarray | None = None) -> Tooth:
    """One tooth of a jaw scan in its local frame (arch axes, origin at its centroid).

    The tooth's labelled faces are reduced to their largest edge-connected piece (stray islands of
    the label are dropped and counted in ``params``), then, with `cap`, every open boundary (the
    cervical opening where it met the gum, and any small holes) is closed by `cap_boundaries`; the
    cap faces are the last ``params['n_cap_faces']`` faces of the mesh.
    The origin is `tooth_centroid` of that final mesh (the volume centroid once it is capped). Neighbours and gingiva are the
    scan's faces with those labels, uncapped, in the same frame.

    Parameters
    ----------
    scan : JawScan
    fdi : int
        The tooth.
    cap : bool
        Close the open boundaries so the crown is watertight where its surface allows.
    neighbours : bool
        Fill ``Tooth.neighbours`` with those of `synth.core.fdi.neighbours(fdi)` present in the scan.
    gingiva : bool
        Fill ``Tooth.gingiva`` with the gingiva faces (label 0).
    frame : (4, 4) float64, optional
        T_arch_from_scan, when already computed; default `arch_frame(scan)`.

    Returns
    -------
    Tooth
        ``seed`` None, ``source`` 'ios:PATH'; ``params`` hold the file, FDI, jaw, label map, units,
        face counts, components dropped, whether capped and watertight, the arch frame and
        T_local_from_scan.

    Raises
    ------
    InputError
        If `fdi` is not a permanent tooth or not in the scan (the message lists those present), or
        the arch frame cannot be built (see `arch_frame`).
    """
    fdi = scan.require_tooth(fdi)
    frame = arch_frame(scan) if frame is None else np.asarray(frame, dtype=np.float64)
    raw = scan.submesh(fdi)
    mesh, n_dropped, n_faces_dropped = largest_component(raw)
    n_loops, methods, n_cap, n_removed = 0, [], 0, 0
    if cap:
        result = cap_boundaries(mesh)
        mesh, n_loops, methods = result.mesh, result.n_loops, result.methods
        n_cap, n_removed = result.n_cap_faces, result.n_faces_removed
    rotation = frame[:3, :3]
    centre = tooth_centroid(mesh)
    local = np.eye(4)
    local[:3, :3] = rotation
    local[:3, 3] = -rotation @ centre
    mesh.apply_transform(local)

    near = {}
    if neighbours:
        for n in _fdi.neighbours(fdi):
            if n in scan.teeth:
                near[n] = scan.submesh(n).apply_transform(local)
    gum = None
    if gingiva and scan.face_mask(0).any():
        gum = scan.submesh(0).apply_transform(local)
    params = {
        "file": str(scan.path),
        "labels_file": None if scan.labels_path is None else str(scan.labels_path),
        "format": scan.format, "fdi": fdi, "jaw": scan.jaw, "label_map": scan.label_map,
        "units": scan.units, "scale_to_mm": scan.scale_to_mm, "id_patient": scan.id_patient,
        "n_faces_label": int(len(raw.faces)), "n_faces": int(len(mesh.faces)),
        "n_components_dropped": n_dropped, "n_faces_dropped": n_faces_dropped,
        "n_faces_nonmanifold_removed": n_removed,
        "capped": bool(cap), "n_cap_loops": n_loops, "n_cap_faces": n_cap, "cap_methods": methods,
        "watertight": bool(mesh.is_watertight),
        "neighbours": sorted(near), "gingiva": gum is not None,
        "T_arch_from_scan": frame.tolist(), "T_local_from_scan": local.tolist(),
    }
    return Tooth(mesh=mesh, fdi=fdi, seed=None, source=f"ios:{scan.path}", params=params,
                 neighbours=near, gingiva=gum)
