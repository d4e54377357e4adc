"""Sample normalisation for template construction: pose and scale, occlusal threshold, occlusal point set.

The seed paper's "Template construction" section: every homologous sample is put in the unified
(tooth local) frame, scaled isotropically by s = L0 / L where L is its axis-aligned bounding-box
diagonal and L0 the library's mean diagonal, and its occlusal part (heights z >= Z_th) is sampled
uniformly (20,000 points) and reduced to the point set used for registration.

References
----------
Seed paper (``shared/seed/000_71f0126d09b184de.txt``), Methods, "Template construction".
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import trimesh

from synth.core.errors import InputError
from synth.teeth.base import tooth_centroid

__all__ = [
    "Normalized",
    "OcclusalPointSet",
    "aabb_diagonal",
    "farthest_point_sampling",
    "library_scale",
    "normalize",
    "occlusal_point_set",
    "occlusal_subset",
    "occlusal_threshold",
    "sample_surface",
]


def _check_mesh(mesh, what: str = "mesh") -> trimesh.Trimesh:
    if not isinstance(mesh, trimesh.Trimesh):
        raise InputError(f"{what} is {type(mesh).__name__}; expected a trimesh.Trimesh")
    if len(mesh.faces) == 0 or len(mesh.vertices) == 0:
        raise InputError(f"{what} is empty (no faces); expected a tooth surface mesh")
    if not np.all(np.isfinite(mesh.vertices)):
        raise InputError(f"{what} has NaN/inf vertices; expected finite coordinates in mm")
    return mesh


_centroid = tooth_centroid


def aabb_diagonal(mesh: trimesh.Trimesh) -> float:
    """Length L of the diagonal of the mesh's axis-aligned bounding box, in its units.

    ``L = sqrt(Lx^2 + Ly^2 + Lz^2)`` with ``Lx = x_max - x_min`` etc.

    Raises
    ------
    InputError
        If the mesh is empty or not finite.
    """
    mesh = _check_mesh(mesh)
    return float(np.linalg.norm(mesh.vertices.max(0) - mesh.vertices.min(0)))


def library_scale(meshes: Sequence[trimesh.Trimesh]) -> float:
    """L0: the mean AABB diagonal of a library of homologous samples (already in the local frame).

    Raises
    ------
    InputError
        If `meshes` is empty or one of them is empty.
    """
    meshes = list(meshes)
    if not meshes:
        raise InputError("library_scale got no meshes; expected one or more samples of a tooth type")
    return float(np.mean([aabb_diagonal(_check_mesh(m, f"mesh {i}")) for i, m in enumerate(meshes)]))


@dataclass(eq=False)
class Normalized:
    """A sample normalised in pose and scale.

    Attributes
    ----------
    mesh : trimesh.Trimesh
        The normalised mesh: local frame, centroid at the origin, AABB diagonal = `l0_mm`.
    scale : float
        s = L0 / L, the isotropic factor applied after centring.
    transform : (4, 4) float64
        Normalised-from-input homogeneous transform (scale @ centring @ frame).
    l0_mm : float
        The reference diagonal L0.
    diagonal_mm : float
        L, the sample's own AABB diagonal in the local frame before scaling, mm.
    """

    mesh: trimesh.Trimesh
    scale: float
    transform: np.ndarray
    l0_mm: float
    diagonal_mm: float

    def to_mm(self, points: np.ndarray) -> np.ndarray:
        """Map normalised points back to the input mesh's frame, mm.

        Parameters
        ----------
        points : (m, 3) float
            Points in the normalised frame.

        Returns
        -------
        (m, 3) float64
        """
        p = np.asarray(points, dtype=np.float64)
        inv = np.linalg.inv(self.transform)
        return p @ inv[:3, :3].T + inv[:3, 3]


def _check_positive(value, name: str) -> float:
    try:
        value = float(value)
    except (TypeError, ValueError):
        raise InputError(f"{name}={value!r}; expected a positive number") from None
    if not np.isfinite(value) or value <= 0:
        raise InputError(f"{name}={value!r}; expected a positive number (mm)")
    return value


def normalize(mesh: trimesh.Trimesh, *, l0_mm: float, frame: np.ndarray | None = None) -> Normalized:
    """Normalise a sample in pose and scale (the seed paper's s = L0 / L).

    Parameters
    ----------
    mesh : trimesh.Trimesh
        The sample, mm.
    l0_mm : float, keyword-only
        The library's reference diagonal L0 (`library_scale`).
    frame : (4, 4) float, keyword-only
        Local-from-input rigid transform, applied first. Without it the mesh is taken to be in the
        tooth local frame already and is only moved so its centroid is the origin.

    Returns
    -------
    Normalized

    Raises
    ------
    InputError
        If the mesh is empty, `l0_mm` is not positive, or `frame` is not a finite (4, 4) transform.

    Notes
    -----
    The centroid is that of the enclosed volume for a watertight mesh, else the area-weighted
    surface centroid. The AABB diagonal is measured after the pose is applied.
    """
    mesh = _check_mesh(mesh)
    l0 = _check_positive(l0_mm, "l0_mm")
    pose = np.eye(4)
    if frame is not None:
        pose = np.asarray(frame, dtype=np.float64)
        if pose.shape != (4, 4) or not np.all(np.isfinite(pose)) \
                or not np.allclose(pose[3], [0.0, 0.0, 0.0, 1.0]):
            raise InputError(f"frame has shape {np.shape(frame)} or is not a homogeneous transform; "
                             "expected a finite (4, 4) local-from-input matrix with last row 0 0 0 1")
    posed = mesh.copy()
    posed.apply_transform(pose)
    centre = np.eye(4)
    centre[:3, 3] = -_centroid(posed)
    posed.apply_transform(centre)
    diagonal = aabb_diagonal(posed)
    if diagonal <= 0:
        raise InputError("mesh has a zero-size bounding box; expected a tooth surface")
    s = l0 / diagonal
    scale = np.diag([s, s, s, 1.0])
    posed.apply_transform(scale)
    return Normalized(mesh=posed, scale=s, transform=scale @ centre @ pose, l0_mm=l0,
                      diagonal_mm=diagonal)


def _section_loops(segments: np.ndarray, tol: float) -> list[np.ndarray]:
    """Group 2D segments (s, 2, 2) into connected pieces; each piece's segments, (s_i, 2, 2)."""
    ends = segments.reshape(-1, 2)
    keys = np.round(ends / tol).astype(np.int64)
    _, node = np.unique(keys, axis=0, return_inverse=True)
    node = node.reshape(-1, 2)
    parent = np.arange(node.max() + 1)

    def find(i: int) -> int:
        while parent[i] != i:
            parent[i] = parent[parent[i]]
            i = parent[i]
        return i

    for a, b in node:
        ra, rb = find(a), find(b)
        if ra != rb:
            parent[ra] = rb
    roots = np.array([find(a) for a in node[:, 0]])
    return [segments[roots == r] for r in np.unique(roots)]


def _encloses_origin(segments: np.ndarray) -> bool:
    """Even-odd test of the point (0, 0) against a closed polyline given as segments (s, 2, 2)."""
    p, q = segments[:, 0], segments[:, 1]
    straddle = (p[:, 1] > 0) != (q[:, 1] > 0)
    with np.errstate(divide="ignore", invalid="ignore"):
        x = p[:, 0] + (0.0 - p[:, 1]) * (q[:, 0] - p[:, 0]) / (q[:, 1] - p[:, 1])
    return bool(np.sum(straddle & (x > 0)) % 2 == 1)


def _single_contour_around_axis(mesh: trimesh.Trimesh, z: float, tol: float) -> bool:
    lines = trimesh.intersections.mesh_plane(mesh, plane_normal=[0.0, 0.0, 1.0],
                                             plane_origin=[0.0, 0.0, z])
    if len(lines) == 0:
        return False
    loops = _section_loops(np.asarray(lines)[:, :, :2], tol)
    return len(loops) == 1 and _encloses_origin(loops[0])


def occlusal_threshold(mesh: trimesh.Trimesh, *, method: str = "contour", percentile: float = 70.0,
                       step_mm: float = 0.05) -> float:
    """Height Z_th above which a tooth's surface counts as occlusal (local frame, +Z occlusal).

    Parameters
    ----------
    mesh : trimesh.Trimesh
        A crown in its local frame (origin at the centroid, so the local Z axis is x = y = 0).
    method : {'contour', 'percentile'}, keyword-only
        'contour' is the seed paper's Z_th, "the Z-axis height at which the tooth cross-section
        formed a closed contour intersecting the Z-axis at only one point", read as follows. Slice
        the mesh with horizontal planes every `step_mm` from the top down to the centroid height
        z = 0. A section *qualifies* if it is one single closed contour that encloses the local Z
        axis (x = y = 0), so the axis meets the section's interior once. Z_th is the highest height
        from which every section down to z = 0 qualifies. Above it the cusps cut the plane in
        several separate islands, or in a ring around the central fossa (two contours), or in an
        island off the axis. Requiring every lower section to qualify too (not only the one at Z_th)
        matters for canines and premolars, whose main cusp tip can lie over the axis: the top
        section there is a single island around the axis, yet lower down a second cusp appears as
        a separate island; the threshold is set below the level where the cusps merge.
        'percentile' returns the `percentile`-th
        percentile of the mesh's vertex heights (the paper's "fixed percentile threshold of template
        height", the template being its vertices).
    percentile : float, keyword-only
        For 'percentile', in (0, 100).
    step_mm : float, keyword-only
        For 'contour', the scan step (the result is within one step of the exact height).

    Returns
    -------
    float
        Z_th in the mesh's units.

    Raises
    ------
    InputError
        If the mesh is empty, `method` is unknown, `percentile` is outside (0, 100), `step_mm` is
        not positive, or the sections just above z = 0 do not qualify (the mesh is not a crown in
        its local frame).

    References
    ----------
    Seed paper, Methods, "Template construction" (Z_th) and "Parameter settings" (z_th percentile).
    """
    mesh = _check_mesh(mesh)
    if method == "percentile":
        if not np.isfinite(percentile) or not 0.0 < percentile < 100.0:
            raise InputError(f"percentile={percentile!r}; expected a number in (0, 100)")
        return float(np.percentile(mesh.vertices[:, 2], percentile))
    if method != "contour":
        raise InputError(f"method={method!r}; expected 'contour' or 'percentile'")
    step = _check_positive(step_mm, "step_mm")
    z_max = float(mesh.vertices[:, 2].max())
    z_low = max(float(mesh.vertices[:, 2].min()), 0.0)
    if z_max <= z_low:
        raise InputError(f"the mesh's top is at z = {z_max:.3f}, not above its centroid height 0; "
                         "expected a crown in its local frame with +Z occlusal (use normalize first)")
    tol = 1e-6 * max(float(np.ptp(mesh.vertices, axis=0).max()), 1e-12)
    # start half a step below the top so the plane never sits exactly on the apex
    heights = np.arange(z_max - 0.5 * step, z_low, -step)
    ok = np.array([_single_contour_around_axis(mesh, float(z), tol) for z in heights], dtype=bool)
    if len(ok) == 0 or not ok[-1]:
        raise InputError("the horizontal section of the mesh just above its centroid is not a single "
                         "closed contour around the local Z axis (x = y = 0); expected a crown in its "
                         "local frame, centred at its centroid with +Z occlusal (use normalize first)")
    failed = np.flatnonzero(~ok)
    return float(heights[failed[-1] + 1] if len(failed) else heights[0])


def occlusal_subset(points_or_mesh: np.ndarray | trimesh.Trimesh, z_th: float) -> np.ndarray:
    """Mask of the points (or mesh vertices) at or above the height `z_th`: P_occ = {p : p_z >= z_th}.

    Parameters
    ----------
    points_or_mesh : (n, 3) float or trimesh.Trimesh
        Points, or a mesh whose vertices are used.
    z_th : float
        The threshold height.

    Returns
    -------
    (n,) bool
        ``points[mask]`` is the occlusal subset.

    Raises
    ------
    InputError
        If the points are not an (n, 3) finite array.
    """
    pts = points_or_mesh.vertices if isinstance(points_or_mesh, trimesh.Trimesh) else points_or_mesh
    pts = np.asarray(pts, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3 or not np.all(np.isfinite(pts)):
        raise InputError(f"points have shape {pts.shape}; expected a finite (n, 3) array")
    return pts[:, 2] >= float(z_th)


def sample_surface(mesh: trimesh.Trimesh, n: int = 20000, *, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Area-uniform random surface samples and their face normals; the same seed gives the same set.

    Parameters
    ----------
    mesh : trimesh.Trimesh
    n : int
        Number of samples.
    seed : int, keyword-only

    Returns
    -------
    points : (n, 3) float64
    normals : (n, 3) float64
        Unit normals of the faces the samples lie on.

    Raises
    ------
    InputError
        If the mesh is empty or `n` is not a positive integer.
    """
    mesh = _check_mesh(mesh)
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 1:
        raise InputError(f"n={n!r}; expected a positive integer number of samples")
    points, face_ids = trimesh.sample.sample_surface(mesh, int(n), seed=seed)
    return np.asarray(points, dtype=np.float64), np.asarray(mesh.face_normals[face_ids],
                                                            dtype=np.float64)


def farthest_point_sampling(points: np.ndarray, m: int = 2000, *, start: int = 0) -> np.ndarray:
    """Indices of `m` points chosen by farthest-point sampling, deterministic from `start`.

    Parameters
    ----------
    points : (n, 3) float
    m : int
        Points to keep, 1 <= m <= n.
    start : int, keyword-only
        Index of the first point.

    Returns
    -------
    (m,) int64
        Distinct indices into `points`, in the order chosen.

    Raises
    ------
    InputError
        If `points` is not a finite (n, 3) array, `m` is out of range or `start` is not an index.
    """
    pts = np.asarray(points, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3 or len(pts) == 0 or not np.all(np.isfinite(pts)):
        raise InputError(f"points have shape {pts.shape}; expected a finite non-empty (n, 3) array")
    n = len(pts)
    if isinstance(m, bool) or not isinstance(m, (int, np.integer)) or not 1 <= m <= n:
        raise InputError(f"m={m!r} points requested from {n}; expected 1 <= m <= {n}")
    if isinstance(start, bool) or not isinstance(start, (int, np.integer)) or not 0 <= start < n:
        raise InputError(f"start={start!r}; expected an index 0-{n - 1}")
    # per-coordinate arrays and preallocated buffers: ~0.2 s for 20k -> 2k on one core
    x, y, z = (np.ascontiguousarray(pts[:, k]) for k in range(3))
    chosen = np.empty(m, dtype=np.int64)
    chosen[0] = current = int(start)
    dist = np.full(n, np.inf)
    d2, tmp = np.empty(n), np.empty(n)
    for i in range(1, m):
        np.subtract(x, x[current], out=d2)
        np.multiply(d2, d2, out=d2)
        for coord in (y, z):
            np.subtract(coord, coord[current], out=tmp)
            np.multiply(tmp, tmp, out=tmp)
            d2 += tmp
        np.minimum(dist, d2, out=dist)
        current = int(np.argmax(dist))
        chosen[i] = current
    return chosen


@dataclass(eq=False)
class OcclusalPointSet:
    """The normalised occlusal point set of one sample, ready for registration.

    Attributes
    ----------
    points : (m, 3) float64
        Farthest-point subset of the occlusal surface samples, normalised frame.
    normals : (m, 3) float64
        Their unit face normals.
    z_th : float
        The occlusal threshold in the normalised frame.
    scale : float
        s = L0 / L of the normalisation (`Normalized.scale`).
    normalized : Normalized
        The normalisation, whose `to_mm` maps `points` back to the input frame.
    z_method : str
    seed : int
    n_candidates : int
        Surface samples at or above `z_th`, before farthest-point sampling.
    """

    points: np.ndarray
    normals: np.ndarray
    z_th: float
    scale: float
    normalized: Normalized
    z_method: str
    seed: int
    n_candidates: int


def occlusal_point_set(mesh: trimesh.Trimesh, *, l0_mm: float, n_samples: int = 20000, m: int = 2000,
                       z_method: str = "contour", percentile: float = 70.0,
                       frame: np.ndarray | None = None, seed: int = 0) -> OcclusalPointSet:
    """The seed paper's sample normalisation pipeline: normalise, threshold, sample, reduce.

    Normalise pose and scale (`normalize`), find Z_th (`occlusal_threshold`), draw `n_samples`
    area-uniform surface samples (`sample_surface`), keep those with z >= Z_th
    (`occlusal_subset`), and reduce them to `m` points by farthest-point sampling starting at the
    highest candidate.

    Parameters
    ----------
    mesh : trimesh.Trimesh
        The sample, mm.
    l0_mm : float, keyword-only
        Library reference diagonal L0.
    n_samples, m : int, keyword-only
        Surface samples drawn, and points kept.
    z_method, percentile : keyword-only
        As in `occlusal_threshold`.
    frame : (4, 4) float, keyword-only
        As in `normalize`.
    seed : int, keyword-only
        Seed of the surface samples.

    Returns
    -------
    OcclusalPointSet

    Raises
    ------
    InputError
        As the steps raise, and if fewer than `m` samples lie above Z_th.

    References
    ----------
    Seed paper, Methods, "Template construction".
    """
    norm = normalize(mesh, l0_mm=l0_mm, frame=frame)
    z_th = occlusal_threshold(norm.mesh, method=z_method, percentile=percentile)
    points, normals = sample_surface(norm.mesh, n_samples, seed=seed)
    keep = occlusal_subset(points, z_th)
    if keep.sum() < m:
        raise InputError(f"only {int(keep.sum())} of {n_samples} surface samples lie at or above "
                         f"Z_th = {z_th:.3f}; expected at least m = {m}; draw more samples "
                         "(n_samples) or ask for fewer points (m)")
    cand, cand_n = points[keep], normals[keep]
    idx = farthest_point_sampling(cand, m, start=int(np.argmax(cand[:, 2])))
    return OcclusalPointSet(points=cand[idx], normals=cand_n[idx], z_th=z_th, scale=norm.scale,
                            normalized=norm, z_method=z_method, seed=int(seed),
                            n_candidates=int(keep.sum()))
