"""SSM quality: compactness, generalisation, specificity, and correspondence error against known truth.

References
----------
Styner MA et al. Evaluation of 3D correspondence methods for model building. IPMI 2003 (the three
standard measures). Seed paper, Methods, "Template construction".
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp
import trimesh

from recon.nicp import vertex_curvature
from recon.ssm.build import BuildResult, pca
from synth.core.errors import InputError
from synth.core.surface import Surface

__all__ = ["compactness", "generalisation", "specificity", "CorrespondenceError",
           "correspondence_error", "feature_vertices", "boundary_distance"]


def compactness(variances: np.ndarray) -> np.ndarray:
    """Cumulative share of the variance explained by the first k modes.

    Parameters
    ----------
    variances : (k,) float

    Returns
    -------
    (k,) float64
        Entry j-1 is the share of the first j modes.
    """
    v = np.asarray(variances, dtype=np.float64)
    return np.cumsum(v) / v.sum() if v.sum() > 0 else np.zeros_like(v)


def _mean_vertex_distance(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.linalg.norm(a - b, axis=-1).mean(axis=-1)


def generalisation(samples: np.ndarray, *, max_modes: int | None = None) -> np.ndarray:
    """Leave-one-out reconstruction error against the number of modes.

    For each shape, PCA of the others; the left-out shape is projected on the first k modes and
    rebuilt; the error is the mean vertex distance, mm, averaged over the shapes.

    Parameters
    ----------
    samples : (K, n, 3) float
        Corresponding shapes, K >= 3.
    max_modes : int, keyword-only
        Largest k (default K - 2).

    Returns
    -------
    (k_max + 1,) float64
        Entry k is the error with k modes (entry 0: the mean alone).

    Raises
    ------
    InputError
        If K < 3.
    """
    x = np.asarray(samples, dtype=np.float64)
    if len(x) < 3:
        raise InputError(f"generalisation needs at least 3 shapes, got {len(x)}")
    k_max = min(max_modes or len(x) - 2, len(x) - 2)
    errors = np.zeros((len(x), k_max + 1))
    for i in range(len(x)):
        mean, modes, _ = pca(np.delete(x, i, axis=0))
        d = (x[i] - mean).ravel()
        b = modes[:, :k_max].T @ d
        for k in range(k_max + 1):
            rebuilt = mean.ravel() + modes[:, :k] @ b[:k]
            errors[i, k] = _mean_vertex_distance(rebuilt.reshape(-1, 3), x[i])
    return errors.mean(axis=0)


def specificity(samples: np.ndarray, *, n_random: int = 200, max_modes: int | None = None,
                seed: int = 0) -> np.ndarray:
    """Mean distance of random model shapes to their nearest training shape, against k.

    Coefficients are drawn from N(0, variance) on the first k modes of the PCA of `samples`.

    Parameters
    ----------
    samples : (K, n, 3) float
    n_random : int, keyword-only
    max_modes : int, keyword-only
        Largest k (default K - 1).
    seed : int, keyword-only

    Returns
    -------
    (k_max,) float64
        Entry k-1: mean over the random shapes of the mean vertex distance to the nearest sample, mm.
    """
    x = np.asarray(samples, dtype=np.float64)
    mean, modes, variances = pca(x)
    k_max = min(max_modes or modes.shape[1], modes.shape[1])
    rng = np.random.default_rng(seed)
    z = rng.standard_normal((n_random, k_max)) * np.sqrt(variances[:k_max])
    out = np.zeros(k_max)
    for k in range(1, k_max + 1):
        shapes = (mean.ravel() + z[:, :k] @ modes[:, :k].T).reshape(n_random, -1, 3)
        d = np.stack([_mean_vertex_distance(shapes, s) for s in x], axis=1)
        out[k - 1] = d.min(axis=1).mean()
    return out


def boundary_distance(mesh: trimesh.Trimesh) -> np.ndarray:
    """(n,) float64 Euclidean distance of each vertex to the nearest boundary vertex, mm (inf if closed)."""
    from scipy.spatial import cKDTree

    edges = mesh.edges_sorted
    _, index, counts = np.unique(edges, axis=0, return_index=True, return_counts=True)
    boundary = np.unique(edges[index[counts == 1]])
    if len(boundary) == 0:
        return np.full(len(mesh.vertices), np.inf)
    return cKDTree(mesh.vertices[boundary]).query(mesh.vertices)[0]


def feature_vertices(mesh: trimesh.Trimesh, *, quantile: float = 0.9) -> np.ndarray:
    """(n,) bool: the high-curvature vertices (fissures, cusps, ridges): absolute mean curvature at or
    above its `quantile`."""
    k = vertex_curvature(mesh)
    return k >= np.quantile(k, quantile)


@dataclass(frozen=True)
class CorrespondenceError:
    """Registration error where the true correspondence is known (real-SSM members).

    Attributes
    ----------
    per_vertex_mm : (K, n) float64
        Distance of each registered vertex to its true position on member k.
    surface_mm : (K, n) float64
        Distance of each registered vertex to member k's true surface.
    interior : (n,) bool
        Vertices at least `margin_mm` from the reference's open boundary.
    feature : (n,) bool
        High-curvature interior vertices (`feature_vertices`).
    anchor_off_surface_mm : (n,) float64
        Distance of the anchor vertices (the registration onto the reference's own member) to that
        member's true surface: how far the rebuilt surfaces sit from the truth they are read on.
    truth_off_prepared_mm : (K, n) float64
        Distance of each true position to member k's prepared (Poisson) surface, which registration
        sees instead of the true one: the floor of the correspondence error.
    truth : (K, n, 3) float64
        Where each template vertex truly belongs on every member (the true correspondence).
    error : (K, n, 3) float64
        Registered minus true position.
    normal_mm, tangential_mm : (K, n) float64
        The error's part along the true surface's normal (absolute) and across it (length).
    """

    per_vertex_mm: np.ndarray
    surface_mm: np.ndarray
    interior: np.ndarray
    feature: np.ndarray
    anchor_off_surface_mm: np.ndarray = field(default_factory=lambda: np.zeros(0))
    truth_off_prepared_mm: np.ndarray = field(default_factory=lambda: np.zeros((0, 0)))
    truth: np.ndarray = field(default_factory=lambda: np.zeros((0, 0, 3)), repr=False)
    error: np.ndarray = field(default_factory=lambda: np.zeros((0, 0, 3)), repr=False)
    normal_mm: np.ndarray = field(default_factory=lambda: np.zeros((0, 0)), repr=False)
    tangential_mm: np.ndarray = field(default_factory=lambda: np.zeros((0, 0)), repr=False)

    def decomposition(self) -> dict[str, float]:
        """Mean error (mm, all vertices) split two ways: along / across the true surface
        (``normal_mean_mm``, ``tangential_mean_mm``); and into the part every member shares
        (``systematic_mean_mm``: the length of the error averaged over the members, per vertex)
        and the rest (``member_mean_mm``: the length of each member's error less that average)."""
        if not self.error.size:
            return {}
        shared = self.error.mean(axis=0)
        return {"normal_mean_mm": float(self.normal_mm.mean()),
                "tangential_mean_mm": float(self.tangential_mm.mean()),
                "systematic_mean_mm": float(np.linalg.norm(shared, axis=1).mean()),
                "member_mean_mm": float(np.linalg.norm(self.error - shared, axis=2).mean())}

    def summary(self) -> dict[str, float]:
        """Mean correspondence error and RMS surface distance, all / interior / feature vertices,
        the two floors (interior means) and the `decomposition`."""
        out = {}
        for name, mask in (("all", np.ones_like(self.interior)), ("interior", self.interior),
                           ("feature", self.feature)):
            out[f"correspondence_mean_mm_{name}"] = float(self.per_vertex_mm[:, mask].mean())
            out[f"surface_rms_mm_{name}"] = float(np.sqrt(np.mean(self.surface_mm[:, mask] ** 2)))
        out["n_interior"], out["n_feature"] = int(self.interior.sum()), int(self.feature.sum())
        if self.anchor_off_surface_mm.size:
            out["floor_anchor_off_surface_mm_interior"] = float(
                self.anchor_off_surface_mm[self.interior].mean())
        if self.truth_off_prepared_mm.size:
            out["floor_truth_off_prepared_mm_interior"] = float(
                self.truth_off_prepared_mm[:, self.interior].mean())
        out.update(self.decomposition())
        return out


def _fine_mesh(real, vertices: np.ndarray, transform: np.ndarray) -> trimesh.Trimesh:
    fine = trimesh.Trimesh(real.refine @ vertices, real.fine_faces, process=False)
    fine.apply_transform(transform)
    return fine


def _barycentric_operator(points: np.ndarray, real, coarse: np.ndarray, transform: np.ndarray
                          ) -> tuple[sp.csr_matrix, np.ndarray]:
    """Sparse (m, n_coarse) W with W @ coarse = the closest points of `points` on the fine mesh
    (both mapped by `transform`), and the distances to it."""
    fine = _fine_mesh(real, coarse, transform)
    closest, distance, face = trimesh.proximity.closest_point(fine, points)
    bary = trimesh.triangles.points_to_barycentric(fine.triangles[face], closest)
    rows = np.repeat(np.arange(len(points)), 3)
    pick = sp.csr_matrix((bary.ravel(), (rows, real.fine_faces[face].ravel())),
                         shape=(len(points), real.refine.shape[0]))
    return (pick @ real.refine).tocsr(), distance


def correspondence_error(result: BuildResult, library, *, registered: np.ndarray | None = None,
                         margin_mm: float = 0.5, feature_quantile: float = 0.9
                         ) -> CorrespondenceError:
    """Correspondence and surface error of a build on a real-SSM library (known truth).

    A registration gives template vertex i a point on every member. The anchor is its point on the
    reference's own member (for a build from a member this is the reference vertex itself, up to
    the self-registration): located on that member's true SSM surface, as barycentric weights on
    the SSM's coarse vertices through the fixed subdivision operator, the same weights on member
    k's true SSM vertices, normalised like member k, give where vertex i truly belongs on member k.
    The error is the distance of the registered vertex to it. This is the error of the
    correspondence between members, so it applies alike to a mean-shape template (``mean_rerun``)
    and to the baselines (`registered`).

    Parameters
    ----------
    result : BuildResult
    library : Library
        The library built from; its members must carry `ssm_vertices`.
    registered : (K, n, 3) float, keyword-only
        Score these registrations (e.g. a baseline) instead of ``result.registered``.
    margin_mm : float, keyword-only
        Vertices nearer than this to the reference's open boundary are not 'interior'.
    feature_quantile : float, keyword-only

    Returns
    -------
    CorrespondenceError

    Raises
    ------
    InputError
        If the library has no known truth, or `registered` does not match the build.
    """
    if library.truth is None or any(m.ssm_vertices is None for m in library.members):
        raise InputError(f"library {library.spec!r} has no known correspondence; use an "
                         "'ssm:PATH[:N]' library")
    real = library.truth
    registered = result.registered if registered is None else np.asarray(registered, dtype=float)
    if registered.shape != result.registered.shape:
        raise InputError(f"registered is {registered.shape}; expected {result.registered.shape} "
                         "(one registration of the template per library member)")
    anchor = result.reference_index
    ref_member = library.members[anchor]
    W, anchor_off = _barycentric_operator(registered[anchor], real, ref_member.ssm_vertices,
                                          result.prepared[anchor].normalized.transform)
    surface = np.zeros(registered.shape[:2])
    floor = np.zeros(registered.shape[:2])
    truth = np.zeros(registered.shape)
    normal = np.zeros(registered.shape[:2])
    for k, (member, prep) in enumerate(zip(library.members, result.prepared)):
        T = prep.normalized.transform
        truth[k] = (W @ member.ssm_vertices) @ T[:3, :3].T + T[:3, 3]
        fine = _fine_mesh(real, member.ssm_vertices, T)
        surface[k] = trimesh.proximity.closest_point(fine, registered[k])[1]
        floor[k] = trimesh.proximity.closest_point(prep.mesh, truth[k])[1]
        # the true surface's normal at each true position (the anchor's faces and barycentrics)
        n_true = Surface(fine.vertices, fine.faces).closest(truth[k]).normals
        normal[k] = np.abs(np.einsum("ij,ij->i", registered[k] - truth[k], n_true))
    error = registered - truth
    per_vertex = np.linalg.norm(error, axis=2)
    tangential = np.sqrt(np.maximum(per_vertex**2 - normal**2, 0.0))
    template = trimesh.Trimesh(result.ssm.mean, result.ssm.faces, process=False)
    interior = boundary_distance(template) >= margin_mm
    feature = feature_vertices(template, quantile=feature_quantile) & interior
    return CorrespondenceError(per_vertex, surface, interior, feature, anchor_off, floor, truth,
                               error, normal, tangential)
