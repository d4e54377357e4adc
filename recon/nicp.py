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

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla
import trimesh

from synth.errors import InputError

__all__ = ["DEFAULT_STIFFNESS", "NICPResult", "vertex_curvature", "edge_weights", "nicp"]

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


class _Target:
    """Closest points and their face normals on the target surface."""

    def __init__(self, mesh: trimesh.Trimesh):
        import open3d as o3d

        self._o3d = o3d
        self.origin = mesh.bounds.mean(axis=0)
        self.normals = np.asarray(mesh.face_normals)
        self.scene = o3d.t.geometry.RaycastingScene()
        self.scene.add_triangles(o3d.core.Tensor((mesh.vertices - self.origin).astype(np.float32)),
                                 o3d.core.Tensor(np.asarray(mesh.faces, dtype=np.uint32)))

    def closest(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        result = self.scene.compute_closest_points(
            self._o3d.core.Tensor((points - self.origin).astype(np.float32)))
        face = result["primitive_ids"].numpy().astype(np.int64)
        return result["points"].numpy().astype(np.float64) + self.origin, self.normals[face]


def _vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    tri = vertices[faces]
    face_n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    normals = np.zeros_like(vertices)
    for corner in range(3):
        np.add.at(normals, faces[:, corner], face_n)
    length = np.linalg.norm(normals, axis=1, keepdims=True)
    return normals / np.where(length > 0, length, 1.0)


def nicp(reference: trimesh.Trimesh, target: trimesh.Trimesh, *,
         stiffness: Sequence[float] = DEFAULT_STIFFNESS, beta: float = 2.5, adaptive: bool = True,
         translation_weight: float = 1.0, max_distance_mm: float | None = None,
         max_normal_angle_deg: float = 60.0, tolerance: float = 1e-4,
         max_iterations_per_level: int = 30,
         progress: Callable[[float, int, float], None] | None = None) -> NICPResult:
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

    v = np.asarray(reference.vertices, dtype=np.float64)
    faces = np.asarray(reference.faces)
    n = len(v)
    edges = reference.edges_unique
    w = edge_weights(reference, beta=beta, adaptive=adaptive)
    max_distance = max_distance_mm or 0.1 * float(np.linalg.norm(target.extents))
    cos_limit = np.cos(np.radians(max_normal_angle_deg))
    tgt = _Target(target)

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
    X = np.tile(np.vstack([np.eye(3), np.zeros((1, 3))]), (n, 1))  # (4n, 3): X_i^T stacked
    history: list[tuple[float, int, float]] = []
    total, all_converged, inliers = 0, True, 1.0

    for gamma in stiffness:
        converged = False
        for iteration in range(1, max_iterations_per_level + 1):
            moved = np.einsum("ij,ijk->ik", homogeneous, X.reshape(n, 4, 3))
            closest, target_normals = tgt.closest(moved)
            normals = _vertex_normals(moved, faces)
            distance = np.linalg.norm(moved - closest, axis=1)
            valid = (distance <= max_distance) & (np.einsum("ij,ij->i", normals, target_normals) >= cos_limit)
            inliers = float(valid.mean())
            data = sp.csr_matrix((homogeneous.ravel() * np.repeat(valid, 4), (d_rows, d_cols)),
                                 shape=(n, 4 * n))
            A = sp.vstack([np.sqrt(gamma) * stiff, data]).tocsc()
            B = np.vstack([np.zeros((stiff.shape[0], 3)), closest * valid[:, None]])
            X_new = spla.splu((A.T @ A).tocsc()).solve(np.asarray(A.T @ B))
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
    closest, _ = tgt.closest(final)
    rms = float(np.sqrt(np.mean(np.sum((final - closest) ** 2, axis=1))))
    mesh = trimesh.Trimesh(final, faces, process=False)
    transforms = X.reshape(n, 4, 3).transpose(0, 2, 1)
    return NICPResult(final, mesh, rms, total, all_converged, inliers, history, w, transforms)
