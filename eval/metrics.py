"""Surface metrics of the seed paper's "Geometric error evaluation": RMSD, ASSD, HD, CD and DSC.

Everything is computed from two arrays of point-to-SURFACE distances: from area-uniform samples of
the prediction to the ground-truth surface, and from samples of the ground truth to the predicted
surface. Point-to-surface (closest point on the other triangle mesh) makes the numbers independent
of how either surface is tessellated; vertex-to-vertex distances are not.

With S the prediction samples and T the ground-truth samples (both inside the ROI),
d(x, T) the distance from x to the surface T:

- RMSD = sqrt( (mean_S d(x,T)^2 + mean_T d(y,S)^2) / 2 )       (the printed formula lost its root)
- ASSD = (mean_S d(x,T) + mean_T d(y,S)) / 2
- HD   = max( max_S d(x,T), max_T d(y,S) )
- CD   = mean_S d(x,T)^2 + mean_T d(y,S)^2                         (mm^2)
- DSC_tau = 2 P R / (P + R), P = fraction of S within tau of T, R = fraction of T within tau of S.

References
----------
Seed paper, section "Geometric error evaluation" (tau = 0.5 mm; sensitivity at 0.3, 0.5, 0.7 mm).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import trimesh

from synth.core.errors import InputError
from synth.core.surface import surface_of

__all__ = ["DEFAULT_TAUS_MM", "SurfaceMetrics", "surface_distances", "cloud_distances",
           "metrics_from_distances"]

DEFAULT_TAUS_MM: tuple[float, ...] = (0.3, 0.5, 0.7)


@dataclass(frozen=True)
class SurfaceMetrics:
    """The paper's metrics for one (prediction, ground truth) pair.

    Attributes
    ----------
    rmsd_mm, assd_mm, hd_mm : float
        Symmetric RMS, mean and Hausdorff surface distances, mm.
    cd_mm2 : float
        Symmetric Chamfer distance (sum of the two mean squared distances), mm^2.
    dsc : float
        DSC at `dsc_tau_mm`.
    dsc_tau_mm : float
        Tolerance of `dsc`.
    precision, recall : float
        P and R at `dsc_tau_mm`.
    dsc_at : dict[str, float]
        DSC at each sensitivity tolerance, keyed by the tolerance as printed ("0.3", ...).
    n_pred, n_gt : int
        Number of samples the metrics came from.
    """

    rmsd_mm: float
    assd_mm: float
    hd_mm: float
    cd_mm2: float
    dsc: float
    dsc_tau_mm: float
    precision: float
    recall: float
    dsc_at: dict[str, float] = field(default_factory=dict)
    n_pred: int = 0
    n_gt: int = 0

    def as_dict(self) -> dict:
        return {k: getattr(self, k) for k in self.__dataclass_fields__}


def _check_points(points: np.ndarray, what: str) -> np.ndarray:
    points = np.asarray(points, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 3:
        raise InputError(f"{what} has shape {points.shape}, expected (n, 3) points")
    if len(points) == 0:
        raise InputError(f"{what} is empty: no points to measure from")
    if not np.isfinite(points).all():
        raise InputError(f"{what} holds non-finite coordinates (NaN or inf)")
    return points


def surface_distances(points: np.ndarray, mesh: trimesh.Trimesh) -> np.ndarray:
    """Unsigned distance from each point to the closest point of the mesh surface.

    Parameters
    ----------
    points : (n, 3) float
        Query points, mm.
    mesh : trimesh.Trimesh
        The surface, mm.

    Returns
    -------
    (n,) float64
        Distances, mm (`synth.core.surface.Surface.distance`: float32 about the mesh's centre, about
        1e-6 relative precision).

    Raises
    ------
    InputError
        If the points are empty or non-finite, or the mesh has no faces or non-finite vertices.
    """
    points = _check_points(points, "query points")
    if len(mesh.faces) == 0:
        raise InputError("the surface to measure against has no faces")
    return surface_of(mesh).distance(points)


def cloud_distances(points: np.ndarray, cloud: np.ndarray) -> np.ndarray:
    """Distance from each point to the nearest point of a point cloud (for predictions without faces).

    Returns
    -------
    (n,) float64
    """
    from scipy.spatial import cKDTree

    points = _check_points(points, "query points")
    cloud = _check_points(cloud, "point cloud")
    return cKDTree(cloud).query(points, workers=-1)[0]


def metrics_from_distances(d_pred_to_gt: np.ndarray, d_gt_to_pred: np.ndarray, *,
                           tau_mm: float = 0.5,
                           taus_mm: tuple[float, ...] = DEFAULT_TAUS_MM) -> SurfaceMetrics:
    """The paper's metrics from the two directed distance arrays.

    Parameters
    ----------
    d_pred_to_gt : (n_pred,) float
        d(x, T) for prediction samples x, mm.
    d_gt_to_pred : (n_gt,) float
        d(y, S) for ground-truth samples y, mm.
    tau_mm : float
        DSC tolerance of the main result.
    taus_mm : tuple of float
        Tolerances of the sensitivity analysis.

    Returns
    -------
    SurfaceMetrics

    Raises
    ------
    InputError
        If either array is empty or non-finite, or a tolerance is not positive.
    """
    a = np.asarray(d_pred_to_gt, dtype=np.float64).ravel()
    b = np.asarray(d_gt_to_pred, dtype=np.float64).ravel()
    for name, d in (("prediction-to-ground-truth", a), ("ground-truth-to-prediction", b)):
        if d.size == 0:
            raise InputError(f"no {name} distances: the region of interest holds no samples")
        if not np.isfinite(d).all() or (d < 0).any():
            raise InputError(f"{name} distances must be finite and non-negative")
    for tau in (tau_mm, *taus_mm):
        if not tau > 0:
            raise InputError(f"DSC tolerance {tau} mm should be positive")

    def dsc(tau: float) -> tuple[float, float, float]:
        p, r = float(np.mean(a <= tau)), float(np.mean(b <= tau))
        return (2 * p * r / (p + r) if p + r > 0 else 0.0), p, r

    cd = float(np.mean(a**2) + np.mean(b**2))
    main, p, r = dsc(tau_mm)
    return SurfaceMetrics(
        rmsd_mm=float(np.sqrt(cd / 2)),
        assd_mm=float((a.mean() + b.mean()) / 2),
        hd_mm=float(max(a.max(), b.max())),
        cd_mm2=cd,
        dsc=main,
        dsc_tau_mm=float(tau_mm),
        precision=p,
        recall=r,
        dsc_at={f"{t:g}": dsc(t)[0] for t in taus_mm},
        n_pred=int(a.size),
        n_gt=int(b.size),
    )
