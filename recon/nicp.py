"""Curvature-adaptive non-rigid ICP: register a reference mesh onto a target surface, keeping the
reference's vertices and connectivity (the seed paper's "Template construction", after Amberg et
al.'s optimal-step NICP).

Each reference vertex v_i gets its own affine transform X_i (3x4). Per stiffness level gamma the
energy

    E(X) = sum_i c_i ||X_i v_i - u_i||^2 + gamma * sum_{(i,j) in edges} w_ij ||X_i - X_j||_F^2

is minimised by alternating closest points u_i on the target surface (c_i = 0 for rejected pairs:
too far, or normals more than `max_normal_angle_deg` apart) with one sparse linear least-squares
solve for all X at once (normal equations, SciPy's sparse LU), until X stops changing; gamma is then
lowered (annealed from stiff to soft). The translation column of X_i is measured against the other
columns with weight `translation_weight` (Amberg's G = diag(1, 1, 1, g)).

Before the non-rigid levels one global transform is fitted by ICP (`prealign`, default affine):
the energy's gamma -> infinity limit, which the stiff levels otherwise approach only slowly; the
members' normalisation (centroid and bounding box of the whole crown) leaves their occlusal parts
offset by a few tenths of a mm, which closest-point NICP otherwise keeps as tangential sliding.

Feature-aware correspondences (`feature_weight_mm`): closest points are sought in
(x, y, z, lambda k) with k the scaled signed mean curvature of each surface, so that cusp ridges
pair with ridges and fissures with fissures; the last level(s) use plain closest points. An
optional symmetric (target-to-source) data term is available (`symmetric_weight`).

Curvature-adaptive stiffness. The paper's intent: more rigidity in high-curvature regions (fissures,
cusps) so that the registration keeps their shape instead of smearing them. Its printed formula lost
its sign; implemented here as

    w_ij = exp(beta * (k_i + k_j) / 2),   beta = 2.5,

with k_i the vertex's absolute mean curvature linearly normalised to [0, 1] over the mesh (0 at the
5th percentile and below, 1 at the 95th and above), so w ranges from 1 on flat regions to e^2.5 ~ 12 on the sharpest ridges
and grooves. `adaptive=False` gives constant w_ij = 1 (conventional NICP) for comparison.

References
----------
Seed paper, "Template construction" (E(X), w_ij, beta).
Amberg B, Romdhani S, Vetter T. Optimal step nonrigid ICP algorithms for surface registration.
CVPR 2007.
"""

from __future__ import annotations

import hashlib
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla
import trimesh

from synth.core.errors import InputError
from synth.core.surface import Surface

__all__ = ["DEFAULT_STIFFNESS", "NICPResult", "vertex_curvature", "signed_curvature", "edge_weights",
           "global_icp", "nicp"]

DEFAULT_STIFFNESS: tuple[float, ...] = (50.0, 20.0, 10.0, 5.0, 2.0, 1.0, 0.5)


@dataclass(frozen=True)
class NICPResult:
    """A reference mesh registered onto a target.

    Attributes
    ----------
    vertices : (n, 3) float64
        The deformed reference vertices (same order and faces as the reference).
    mesh : trimesh.Trimesh
        The deformed reference.
    rms_mm : float
        RMS distance of the deformed vertices to the target surface (all vertices, none rejected).
    iterations : int
        Solves in total.
    converged : bool
        Every stiffness level reached its tolerance before its iteration limit.
    inlier_fraction : float
        Fraction of vertices with a valid correspondence in the last iteration.
    history : list of (gamma, iterations, rms_mm)
    weights : (n_edges,) float64
        The stiffness weights w_ij used.
    transforms : (n, 3, 4) float64
        The affine transform X_i of each vertex.
    prealignment : (3, 4) float64
        The global transform found before the non-rigid levels (identity with ``prealign='none'``).
    """

    vertices: np.ndarray
    mesh: trimesh.Trimesh
    rms_mm: float
    iterations: int
    converged: bool
    inlier_fraction: float
    history: list[tuple[float, int, float]] = field(default_factory=list)
    weights: np.ndarray = field(default_factory=lambda: np.zeros(0), repr=False)
    transforms: np.ndarray = field(default_factory=lambda: np.zeros((0, 3, 4)), repr=False)
    prealignment: np.ndarray = field(default_factory=lambda: np.eye(3, 4), repr=False)


def vertex_curvature(mesh: trimesh.Trimesh, *, radius_mm: float | None = None) -> np.ndarray:
    """Absolute mean curvature per vertex, 1/mm (trimesh's discrete mean-curvature measure in a ball,
    divided by the ball's cross-section area).

    Parameters
    ----------
    mesh : trimesh.Trimesh
    radius_mm : float, optional
        Ball radius; default twice the mean edge length.

    Returns
    -------
    (n,) float64
    """
    radius = radius_mm or 2.0 * float(mesh.edges_unique_length.mean())
    measure = trimesh.curvature.discrete_mean_curvature_measure(mesh, mesh.vertices, radius)
    return np.abs(measure) / (np.pi * radius**2)


def signed_curvature(mesh: trimesh.Trimesh, *, radius_mm: float = 0.5) -> np.ndarray:
    """Signed mean curvature per vertex in a ball of `radius_mm`, scaled by its 90th percentile of
    absolute values (dimensionless: about +1 on cusp ridges, negative in fissures for an
    outward-wound surface).

    Parameters
    ----------
    mesh : trimesh.Trimesh
    radius_mm : float, keyword-only

    Returns
    -------
    (n,) float64
    """
    measure = trimesh.curvature.discrete_mean_curvature_measure(mesh, mesh.vertices, radius_mm)
    h = measure / (np.pi * radius_mm**2)
    scale = float(np.percentile(np.abs(h), 90))
    return h / scale if scale > 0 else np.zeros_like(h)


def edge_weights(mesh: trimesh.Trimesh, *, beta: float = 2.5, adaptive: bool = True,
                 curvature: np.ndarray | None = None) -> np.ndarray:
    """The stiffness weights w_ij of the unique edges (see the module docstring).

    Returns
    -------
    (n_edges,) float64
        In the order of `mesh.edges_unique`.

    Raises
    ------
    InputError
        If `beta` is negative.
    """
    if beta < 0:
        raise InputError(f"beta {beta} should be >= 0 (the paper uses 2.5)")
    edges = mesh.edges_unique
    if not adaptive:
        return np.ones(len(edges))
    k = vertex_curvature(mesh) if curvature is None else np.asarray(curvature, dtype=np.float64)
    low, high = np.percentile(k, [5, 95])
    k = np.clip((k - low) / (high - low), 0.0, 1.0) if high > low else np.zeros_like(k)
    return np.exp(beta * (k[edges[:, 0]] + k[edges[:, 1]]) / 2.0)


_REFERENCE_CACHE: dict[tuple, np.ndarray] = {}


def _cached(mesh: trimesh.Trimesh, what: tuple, compute: Callable[[], np.ndarray]) -> np.ndarray:
    """`compute()` for this mesh (by the bytes of its vertices and faces), kept for the next few
    calls: an SSM build registers one reference onto every member, and its curvatures cost more
    than a solve."""
    digest = hashlib.blake2b(np.ascontiguousarray(mesh.vertices, dtype=np.float64).tobytes()
                             + np.ascontiguousarray(mesh.faces, dtype=np.int64).tobytes(),
                             digest_size=16).digest()
    key = (digest, *what)
    if key not in _REFERENCE_CACHE:
        while len(_REFERENCE_CACHE) >= 8:
            _REFERENCE_CACHE.pop(next(iter(_REFERENCE_CACHE)))
        _REFERENCE_CACHE[key] = compute()
    return _REFERENCE_CACHE[key].copy()


class _FeatureTarget:
    """Nearest target samples in (position, feature_weight_mm * signed curvature) space."""

    def __init__(self, mesh: trimesh.Trimesh, *, weight_mm: float, radius_mm: float,
                 n_samples: int = 20000):
        from scipy.spatial import cKDTree

        k = signed_curvature(mesh, radius_mm=radius_mm)
        points, face = trimesh.sample.sample_surface(mesh, n_samples, seed=0)
        bary = trimesh.triangles.points_to_barycentric(mesh.triangles[face], points)
        feature = np.einsum("ij,ij->i", bary, k[mesh.faces[face]])
        self.points = np.vstack([mesh.vertices, points])
        self.normals = np.vstack([mesh.vertex_normals, mesh.face_normals[face]])
        self.weight = float(weight_mm)
        self.tree = cKDTree(np.c_[self.points, self.weight * np.r_[k, feature]])

    def closest(self, points: np.ndarray, feature: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        _, index = self.tree.query(np.c_[points, self.weight * feature])
        return self.points[index], self.normals[index]


def _closest_with_normals(surface: Surface, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Closest points (m, 3) on `surface` and the unit normals (m, 3) of the faces they lie on."""
    found = surface.closest(points)
    return found.points, found.normals


def _vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    tri = vertices[faces]
    face_n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    normals = np.zeros_like(vertices)
    for corner in range(3):
        np.add.at(normals, faces[:, corner], face_n)
    length = np.linalg.norm(normals, axis=1, keepdims=True)
    return normals / np.where(length > 0, length, 1.0)


def _boundary_vertices(faces: np.ndarray, n: int) -> np.ndarray:
    """(n,) bool: vertices on an open boundary (edges used by one face)."""
    edges = np.sort(np.r_[faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]], axis=1)
    unique, counts = np.unique(edges, axis=0, return_counts=True)
    out = np.zeros(n, dtype=bool)
    out[unique[counts == 1].ravel()] = True
    return out


def _compatible(moved: np.ndarray, normals: np.ndarray, closest: np.ndarray,
                target_normals: np.ndarray, max_distance: float, cos_limit: float) -> np.ndarray:
    distance = np.linalg.norm(moved - closest, axis=1)
    return (distance <= max_distance) & (np.einsum("ij,ij->i", normals, target_normals) >= cos_limit)


def _prealign(v: np.ndarray, faces: np.ndarray, pairs: Callable, kind: str, *, max_distance: float,
              cos_limit: float, iterations: int) -> np.ndarray:
    """ICP of the reference vertices onto the target: (3, 4) rigid or affine transform."""
    M = np.hstack([np.eye(3), np.zeros((3, 1))])
    if kind == "none":
        return M
    homogeneous = np.c_[v, np.ones(len(v))]
    for _ in range(iterations):
        moved = homogeneous @ M.T
        closest, target_normals = pairs(moved)
        valid = _compatible(moved, _vertex_normals(moved, faces), closest, target_normals,
                            max_distance, cos_limit)
        if valid.sum() < 4:
            break
        if kind == "affine":
            new = np.linalg.lstsq(homogeneous[valid], closest[valid], rcond=None)[0].T
        else:  # rigid, composed with the current transform (Kabsch)
            a, b = moved[valid], closest[valid]
            ma, mb = a.mean(axis=0), b.mean(axis=0)
            U, _, Vt = np.linalg.svd((a - ma).T @ (b - mb))
            R = Vt.T @ np.diag([1.0, 1.0, np.sign(np.linalg.det(Vt.T @ U.T))]) @ U.T
            new = np.hstack([R @ M[:, :3], (R @ (M[:, 3] - ma) + mb)[:, None]])
        step = float(np.abs(homogeneous @ (new - M).T).max())
        M = new
        if step < 1e-4:
            break
    return M


def global_icp(reference: trimesh.Trimesh, target: trimesh.Trimesh, *, kind: str = "affine",
               iterations: int = 30, max_distance_mm: float | None = None,
               max_normal_angle_deg: float = 60.0, feature_weight_mm: float = 0.0,
               feature_radius_mm: float = 0.5) -> np.ndarray:
    """One global transform of `reference` onto `target` by ICP (the pre-alignment of `nicp`, and the
    rigid/affine-only baselines of a registration).

    Parameters
    ----------
    reference, target : trimesh.Trimesh
    kind : {'affine', 'rigid', 'none'}, keyword-only
    iterations : int, keyword-only
    max_distance_mm, max_normal_angle_deg, feature_weight_mm, feature_radius_mm : keyword-only
        As in `nicp`.

    Returns
    -------
    (3, 4) float64
        x -> M[:, :3] @ x + M[:, 3].

    Raises
    ------
    InputError
        If `kind` is unknown, or the target has no faces or non-finite vertices.
    """
    if kind not in ("affine", "rigid", "none"):
        raise InputError(f"kind={kind!r}; expected 'affine', 'rigid' or 'none'")
    surface = Surface(target.vertices, target.faces)
    max_distance = max_distance_mm or 0.1 * float(np.linalg.norm(target.extents))
    cos_limit = np.cos(np.radians(max_normal_angle_deg))
    if feature_weight_mm > 0:
        features = _FeatureTarget(target, weight_mm=feature_weight_mm, radius_mm=feature_radius_mm)
        k_ref = _cached(reference, ("signed_curvature", feature_radius_mm),
                        lambda: signed_curvature(reference, radius_mm=feature_radius_mm))
        pairs = lambda p: features.closest(p, k_ref)  # noqa: E731
    else:
        pairs = lambda p: _closest_with_normals(surface, p)
    return _prealign(np.asarray(reference.vertices, dtype=np.float64), np.asarray(reference.faces),
                     pairs, kind, max_distance=max_distance, cos_limit=cos_limit,
                     iterations=iterations)


def nicp(reference: trimesh.Trimesh, target: trimesh.Trimesh, *,
         stiffness: Sequence[float] = DEFAULT_STIFFNESS, beta: float = 2.5, adaptive: bool = True,
         translation_weight: float = 1.0, max_distance_mm: float | None = None,
         max_normal_angle_deg: float = 60.0, tolerance: float = 1e-4,
         max_iterations_per_level: int = 30, prealign: str = "affine",
         prealign_iterations: int = 30, symmetric_weight: float = 0.0,
         target_points: np.ndarray | None = None, feature_weight_mm: float = 0.0,
         feature_radius_mm: float = 0.5, feature_final_levels: int = 1,
         start: np.ndarray | None = None, progress: Callable[[float, int, float], None] | None = None) -> NICPResult:
    """Register `reference` onto `target` by curvature-adaptive non-rigid ICP.

    Parameters
    ----------
    reference : trimesh.Trimesh
        The template; its vertices move, its faces stay. Roughly pre-aligned with `target` (e.g. both
        normalised into the tooth frame).
    target : trimesh.Trimesh
        The surface to fit, mm.
    stiffness : sequence of float
        gamma per level, stiff to soft.
    beta : float
        Curvature sensitivity of the adaptive weights.
    adaptive : bool
        Curvature-adaptive w_ij; False for constant stiffness.
    translation_weight : float
        Weight of the translation column in ||X_i - X_j||_F.
    max_distance_mm : float, optional
        Reject correspondences farther than this; default 10% of the target's bounding-box diagonal.
    max_normal_angle_deg : float
        Reject correspondences whose normals differ by more than this.
    tolerance : float
        A level ends when the mean change of X (Frobenius, per vertex) falls below this.
    max_iterations_per_level : int
    prealign : {'affine', 'rigid', 'none'}
        A global ICP (one transform for all vertices, same rejection rules) before the non-rigid
        levels; its transform starts every X_i. The limit gamma -> infinity of the energy is this
        global affine fit, which the stiff levels otherwise approach only in many solves.
    prealign_iterations : int
    symmetric_weight : float
        Weight of a target-to-source data term: each target point (`target_points`) pulls the
        closest point of the deformed reference (barycentric in its face) towards itself, pairs at
        the reference's open boundary or failing the distance/normal tests rejected. It stops the
        reference from bunching into the target's concavities. 0 turns it off.
    target_points : (m, 3) float, optional
        Target samples of the symmetric term; default the target's vertices.
    feature_weight_mm : float
        Feature-aware correspondence: a reference vertex is paired with the nearest target sample
        in (x, y, z, feature_weight_mm * k) with k the `signed_curvature` of each surface (the
        reference's taken on the undeformed template), so cusp ridges pair with cusp ridges and
        fissures with fissures instead of with whatever surface is closest. 0 turns it off (plain
        closest points).
    feature_radius_mm : float
        Ball radius of the signed curvature.
    feature_final_levels : int
        The last this many stiffness levels use plain closest points (to settle the surface
        residual once the features have set the tangential placement).
    start : (n, 3) float, optional
        Start the reference's vertices here (X_i = [I | start_i - v_i]) instead of at the prealigned
        reference, e.g. to continue from an earlier registration. The prealignment is skipped.
    progress : callable, optional
        Called with (gamma, iteration, rms_mm) after each solve.

    Returns
    -------
    NICPResult

    Raises
    ------
    InputError
        If a mesh is empty or degenerate, or an option is out of range.
    """
    for name, mesh in (("reference", reference), ("target", target)):
        if len(mesh.faces) == 0 or len(mesh.vertices) < 4:
            raise InputError(f"the {name} mesh is empty or has fewer than 4 vertices")
        if not np.isfinite(mesh.vertices).all():
            raise InputError(f"the {name} mesh has non-finite vertices")
        if float(mesh.area) <= 0:
            raise InputError(f"the {name} mesh is degenerate (zero area)")
    if not stiffness or any(g <= 0 for g in stiffness):
        raise InputError(f"stiffness levels {list(stiffness)} must be positive and non-empty")
    if not 0 < max_normal_angle_deg <= 180:
        raise InputError(f"max_normal_angle_deg {max_normal_angle_deg} should be in (0, 180]")
    if prealign not in ("affine", "rigid", "none"):
        raise InputError(f"prealign={prealign!r}; expected 'affine', 'rigid' or 'none'")
    if not feature_weight_mm >= 0 or not feature_radius_mm > 0:
        raise InputError(f"feature_weight_mm {feature_weight_mm} should be >= 0 and "
                         f"feature_radius_mm {feature_radius_mm} > 0")
    if not symmetric_weight >= 0:
        raise InputError(f"symmetric_weight {symmetric_weight} should be >= 0 (0 turns it off)")

    v = np.asarray(reference.vertices, dtype=np.float64)
    faces = np.asarray(reference.faces)
    n = len(v)
    edges = reference.edges_unique
    w = _cached(reference, ("weights", beta, adaptive),
                lambda: edge_weights(reference, beta=beta, adaptive=adaptive))
    max_distance = max_distance_mm or 0.1 * float(np.linalg.norm(target.extents))
    cos_limit = np.cos(np.radians(max_normal_angle_deg))
    surface = Surface(target.vertices, target.faces)
    features = None
    if feature_weight_mm > 0:
        features = _FeatureTarget(target, weight_mm=feature_weight_mm, radius_mm=feature_radius_mm)
        k_ref = _cached(reference, ("signed_curvature", feature_radius_mm),
                        lambda: signed_curvature(reference, radius_mm=feature_radius_mm))
    if symmetric_weight > 0:
        points = np.asarray(target.vertices if target_points is None else target_points,
                            dtype=np.float64)
        if points.ndim != 2 or points.shape[1] != 3 or not np.isfinite(points).all():
            raise InputError(f"target_points has shape {points.shape}; expected finite (m, 3)")
        point_normals = surface.closest(points).normals
        open_face = _boundary_vertices(faces, n)[faces].any(axis=1)
        sym_scale = np.sqrt(symmetric_weight * n / len(points))

    # M (node-arc incidence, one row per edge) kron G: the stiffness term's operator.
    m_rows = np.repeat(np.arange(len(edges)), 2)
    incidence = sp.csr_matrix((np.tile([1.0, -1.0], len(edges)), (m_rows, edges.ravel())),
                              shape=(len(edges), n))
    stiff = sp.kron(sp.diags(np.sqrt(w)) @ incidence, sp.diags([1.0, 1.0, 1.0, translation_weight]),
                    format="csr")
    # D: row i holds the homogeneous v_i in columns 4i..4i+3, so (D X)_i = X_i v_i.
    homogeneous = np.c_[v, np.ones(n)]
    d_rows = np.repeat(np.arange(n), 4)
    d_cols = np.arange(4 * n)
    def pairs(moved: np.ndarray, use_features: bool) -> tuple[np.ndarray, np.ndarray]:
        if use_features and features is not None:
            return features.closest(moved, k_ref)
        return _closest_with_normals(surface, moved)

    if start is None:
        initial = _prealign(v, faces, lambda p: pairs(p, True), prealign, max_distance=max_distance,
                            cos_limit=cos_limit, iterations=prealign_iterations)
        X = np.tile(initial.T, (n, 1))  # (4n, 3): X_i^T stacked
    else:
        start = np.asarray(start, dtype=np.float64)
        if start.shape != v.shape or not np.isfinite(start).all():
            raise InputError(f"start has shape {start.shape}; expected finite {v.shape} (one point "
                             "per reference vertex)")
        initial = np.c_[np.eye(3), np.zeros(3)]
        X = np.tile(initial.T, (n, 1)).reshape(n, 4, 3)
        X[:, 3, :] = start - v
        X = X.reshape(4 * n, 3)
    history: list[tuple[float, int, float]] = []
    total, all_converged, inliers = 0, True, 1.0
    lu, lu_key = None, None

    for level, gamma in enumerate(stiffness):
        use_features = level < len(stiffness) - feature_final_levels
        converged = False
        for iteration in range(1, max_iterations_per_level + 1):
            moved = np.einsum("ij,ijk->ik", homogeneous, X.reshape(n, 4, 3))
            closest, target_normals = pairs(moved, use_features)
            normals = _vertex_normals(moved, faces)
            distance = np.linalg.norm(moved - closest, axis=1)
            valid = _compatible(moved, normals, closest, target_normals, max_distance, cos_limit)
            inliers = float(valid.mean())
            blocks = [np.sqrt(gamma) * stiff,
                      sp.csr_matrix((homogeneous.ravel() * np.repeat(valid, 4), (d_rows, d_cols)),
                                    shape=(n, 4 * n))]
            rhs = [np.zeros((stiff.shape[0], 3)), closest * valid[:, None]]
            if symmetric_weight > 0:
                on_moved = Surface(moved, faces).closest(points)
                on_source, face, bary = on_moved.points, on_moved.triangle_ids, on_moved.barycentric
                source_normals = np.einsum("ij,ijk->ik", bary, normals[faces[face]])
                source_normals /= np.linalg.norm(source_normals, axis=1, keepdims=True) + 1e-12
                keep = ~open_face[face] & _compatible(points, point_normals, on_source,
                                                      source_normals, max_distance, cos_limit)
                corner = faces[face[keep]]  # (m', 3)
                values = (bary[keep][:, :, None] * homogeneous[corner]).reshape(-1)
                cols = (4 * corner[:, :, None] + np.arange(4)).reshape(-1)
                rows = np.repeat(np.arange(int(keep.sum())), 12)
                blocks.append(sym_scale * sp.csr_matrix((values, (rows, cols)),
                                                        shape=(int(keep.sum()), 4 * n)))
                rhs.append(sym_scale * points[keep])
            A = sp.vstack(blocks).tocsc()
            B = np.vstack(rhs)
            # the normal matrix changes only with gamma and the rejected pairs (and the symmetric
            # term): while they stay, the factorisation is reused (the same matrix, the same LU)
            key = (gamma, valid.tobytes()) if symmetric_weight == 0 else None
            if key is None or key != lu_key:
                lu, lu_key = spla.splu((A.T @ A).tocsc()), key
            X_new = lu.solve(np.asarray(A.T @ B))
            change = float(np.linalg.norm((X_new - X).reshape(n, 12), axis=1).mean())
            X = X_new
            total += 1
            rms = float(np.sqrt(np.mean(distance**2)))
            if progress is not None:
                progress(gamma, iteration, rms)
            if change < tolerance:
                converged = True
                break
        history.append((gamma, iteration, rms))
        all_converged &= converged

    final = np.einsum("ij,ijk->ik", homogeneous, X.reshape(n, 4, 3))
    closest = surface.closest(final).points
    rms = float(np.sqrt(np.mean(np.sum((final - closest) ** 2, axis=1))))
    mesh = trimesh.Trimesh(final, faces, process=False)
    transforms = X.reshape(n, 4, 3).transpose(0, 2, 1)
    return NICPResult(final, mesh, rms, total, all_converged, inliers, history, w, transforms,
                      initial)
