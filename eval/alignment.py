"""Similarity alignment of a prediction to the ground truth: multi-start initialisation, then ICP
with scale to convergence ("automatic scaling, similarity transformation and ICP" in the seed
paper's "Geometric error evaluation").

The initialisation tries the identity (the usual case: both already in the tooth frame) and the
four proper rotations that map the prediction's principal axes onto the ground truth's, with the
scale from the ratio of RMS radii; each start runs a short ICP and the best (lowest trimmed RMS)
continues to convergence, except that the identity is kept unless another start is better by more
than `identity_margin` (crowns are nearly symmetric under a half turn about Z). Correspondences are closest points on the ground-truth SURFACE (not its
vertices), so the converged transform does not depend on either tessellation. The worst
`trim_fraction` of correspondences are left out of each update, which keeps a partial prediction
(an occlusal surface only) from being pulled onto the whole crown.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import trimesh
from trimesh.registration import procrustes

from synth.errors import InputError
from synth.surface import Surface
from synth.transform import Similarity

__all__ = ["Similarity", "Alignment", "align_similarity"]


@dataclass(frozen=True)
class Alignment:
    """The similarity found and how well it fits.

    Attributes
    ----------
    transform : Similarity
        Takes the source (prediction) onto the target (ground truth).
    rmse_mm : float
        RMS of the kept (untrimmed) closest-point distances at convergence, mm.
    iterations : int
        ICP iterations of the winning start.
    start : str
        Which initialisation won ('identity', 'pca+++', ...).
    converged : bool
        False if the iteration limit was reached first.
    """

    transform: Similarity
    rmse_mm: float
    iterations: int
    start: str
    converged: bool


def _principal_axes(points: np.ndarray) -> np.ndarray:
    centred = points - points.mean(axis=0)
    _, vectors = np.linalg.eigh(centred.T @ centred)
    return vectors[:, ::-1]  # columns: major to minor


def _icp(source: np.ndarray, surface: Surface, start: Similarity, *, iterations: int,
         trim_fraction: float, tolerance_mm: float, scale: bool) -> tuple[Similarity, float, int, bool]:
    transform = start
    previous = np.inf
    keep = max(3, int(round(len(source) * (1.0 - trim_fraction))))
    for iteration in range(1, iterations + 1):
        moved = transform.apply(source)
        found = surface.closest(moved)
        targets, distances = found.points, found.distances
        kept = np.argpartition(distances, keep - 1)[:keep] if keep < len(source) else slice(None)
        rmse = float(np.sqrt(np.mean(distances[kept] ** 2)))
        matrix, _, _ = procrustes(source[kept], targets[kept], reflection=False, scale=scale,
                                  return_cost=True)
        transform = Similarity.from_matrix(matrix)
        if abs(previous - rmse) < tolerance_mm:
            return transform, rmse, iteration, True
        previous = rmse
    return transform, previous, iterations, False


def align_similarity(source: trimesh.Trimesh | np.ndarray, target: trimesh.Trimesh, *,
                     n_samples: int = 5000, seed: int = 0, scale: bool = True,
                     trim_fraction: float = 0.05, max_iterations: int = 200,
                     tolerance_mm: float = 1e-6, identity_margin: float = 0.25) -> Alignment:
    """Find the similarity that takes `source` onto the surface of `target`.

    Parameters
    ----------
    source : trimesh.Trimesh or (n, 3) float
        The prediction: a mesh (sampled area-uniformly) or a point cloud.
    target : trimesh.Trimesh
        The ground-truth surface.
    n_samples : int
        Source samples used by ICP.
    seed : int
        Seed of the source sampling.
    scale : bool
        Estimate the scale (similarity); False gives a rigid alignment.
    trim_fraction : float
        Fraction of the worst correspondences left out of each update, in [0, 0.5).
    max_iterations : int
        Iteration limit of the final ICP.
    tolerance_mm : float
        Convergence: change of the trimmed RMS between iterations.
    identity_margin : float
        The identity start (the frames as given) wins unless another start's trimmed RMS is lower
        by more than this fraction.

    Returns
    -------
    Alignment

    Raises
    ------
    InputError
        If either input is empty or non-finite, or an option is out of range.
    """
    if not 0 <= trim_fraction < 0.5:
        raise InputError(f"trim_fraction {trim_fraction} should be in [0, 0.5)")
    if n_samples < 10:
        raise InputError(f"n_samples {n_samples} should be at least 10")
    if len(target.faces) == 0:
        raise InputError("the ground-truth mesh has no faces: nothing to align to")
    if isinstance(source, trimesh.Trimesh):
        if len(source.faces) == 0:
            raise InputError("the predicted mesh has no faces: nothing to align")
        points = np.asarray(trimesh.sample.sample_surface(source, n_samples, seed=seed)[0])
    else:
        points = np.asarray(source, dtype=np.float64)
        if points.ndim != 2 or points.shape[1] != 3 or len(points) < 3:
            raise InputError(f"the predicted point cloud has shape {points.shape}, expected (n>=3, 3)")
        if len(points) > n_samples:
            points = points[np.random.default_rng(seed).choice(len(points), n_samples, replace=False)]
    if not np.isfinite(points).all() or not np.isfinite(target.vertices).all():
        raise InputError("non-finite coordinates (NaN or inf) in the prediction or ground truth")

    surface = Surface(target.vertices, target.faces)
    target_points = np.asarray(trimesh.sample.sample_surface(target, n_samples, seed=seed + 1)[0])
    src_c, tgt_c = points.mean(axis=0), target_points.mean(axis=0)
    ratio = 1.0
    if scale:
        ratio = float(np.sqrt(np.mean(np.sum((target_points - tgt_c) ** 2, 1)) /
                              np.mean(np.sum((points - src_c) ** 2, 1))))

    starts: dict[str, Similarity] = {"identity": Similarity.identity()}
    axes_s, axes_t = _principal_axes(points), _principal_axes(target_points)
    if np.linalg.det(axes_s) * np.linalg.det(axes_t) < 0:
        axes_s = axes_s * np.array([1.0, 1.0, -1.0])
    for signs in ((1, 1, 1), (1, -1, -1), (-1, 1, -1), (-1, -1, 1)):  # the proper sign flips
        rotation = axes_t @ (axes_s * np.array(signs, dtype=float)).T
        key = "pca" + "".join("+" if s > 0 else "-" for s in signs)
        starts[key] = Similarity(ratio, rotation, tgt_c - ratio * rotation @ src_c)
    starts["centroids"] = Similarity(ratio, np.eye(3), tgt_c - ratio * src_c)

    trials = []
    for name, start in starts.items():
        transform, rmse, _, _ = _icp(points, surface, start, iterations=15, trim_fraction=trim_fraction,
                                     tolerance_mm=tolerance_mm, scale=scale)
        trials.append((rmse, name, transform))
    best_rmse, name, transform = min(trials, key=lambda t: t[0])
    # A prediction given in the ground truth's frame keeps that frame unless another start is clearly
    # better: crowns are nearly symmetric under a half turn about Z, and an imperfect prediction can
    # fit a flipped pose a little better, which would hide a mesial-distal or buccal-lingual error.
    identity_rmse, _, identity_transform = trials[0]
    if identity_rmse <= (1.0 + identity_margin) * best_rmse:
        name, transform = "identity", identity_transform
    transform, rmse, iterations, converged = _icp(points, surface, transform,
                                                  iterations=max_iterations,
                                                  trim_fraction=trim_fraction,
                                                  tolerance_mm=tolerance_mm, scale=scale)
    return Alignment(transform, rmse, iterations, name, converged)
