"""Uncertainty calibration: how well a method's per-vertex standard deviation predicts its error.

A method may write, beside its prediction ``pred.ply``, the file ``pred.sigma.npy`` (`sigma_path`):
a 1-D float array with one value per PLY vertex, in the PLY's vertex order, in mm: the standard
deviation sigma_i of that vertex's error along the surface normal, i.e. how far the true surface may
lie from it AFTER the evaluation's local similarity alignment (`eval.evaluation`). Pose is removed by
that alignment, so sigma describes the shape alone.

Scoring. Each vertex (optionally only those in the occlusal ROI: aligned z >= z_th, the threshold the
RMSD uses) is given its unsigned distance d_i to the ground-truth surface. If the normal error of
vertex i is N(0, sigma_i), then |e_i| <= sigma_i with probability erf(1/sqrt 2) = 0.683 and
|e_i| <= 2 sigma_i with probability erf(sqrt 2) = 0.954 (`NORMAL_WITHIN_1`, `NORMAL_WITHIN_2`); the
distance to the closest surface point is |e_i| where the error is small against the surface's
curvature radius. The scores:

- ``sigma_within_1``, ``sigma_within_2``: fraction of vertices with d_i <= sigma_i, <= 2 sigma_i.
  Below 0.683 / 0.954 the sigmas are too small (overconfident); above, too large.
- ``sigma_error_corr``: Spearman's rank correlation of d_i and sigma_i: whether the method knows
  WHERE it is wrong (positive is good); undefined (NaN) when sigma or d is constant.
- ``sigma_mean_mm``: the mean sigma (sharpness: of two methods with the same coverage, the one
  with the smaller sigmas says more).
- ``sigma_n``: vertices scored.

The distances are those of the vertices, not of area-uniform samples as in `eval.metrics`: sigma
belongs to the vertices.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import trimesh

from synth.core.errors import InputError
from synth.core.surface import surface_of

__all__ = ["SIGMA_SUFFIX", "NORMAL_WITHIN_1", "NORMAL_WITHIN_2", "UNCERTAINTY_KEYS", "UncertaintyScores",
           "sigma_path", "check_sigma", "load_sigma", "sigma_calibration"]

#: What replaces a prediction's suffix to name its sigma file: pred.ply -> pred.sigma.npy.
SIGMA_SUFFIX = ".sigma.npy"
#: Fraction of a normal error within one / two standard deviations of zero (the calibrated values).
NORMAL_WITHIN_1 = math.erf(1 / math.sqrt(2))
NORMAL_WITHIN_2 = math.erf(math.sqrt(2))
#: The keys of `UncertaintyScores.as_json` (and of a suite case's metrics, when it has a sigma file).
UNCERTAINTY_KEYS: tuple[str, ...] = ("sigma_within_1", "sigma_within_2", "sigma_error_corr",
                                     "sigma_mean_mm", "sigma_n")


@dataclass(frozen=True)
class UncertaintyScores:
    """Calibration of a per-vertex sigma against the true errors (module docstring).

    Attributes
    ----------
    sigma_within_1, sigma_within_2 : float
        Fraction of the scored vertices whose distance to the ground truth is <= sigma, <= 2 sigma
        (NaN when no vertex is scored); calibrated: `NORMAL_WITHIN_1`, `NORMAL_WITHIN_2`.
    sigma_error_corr : float
        Spearman rank correlation of distance and sigma; NaN when either is constant or fewer than
        two vertices are scored.
    sigma_mean_mm : float
        Mean sigma of the scored vertices, mm (NaN when none).
    sigma_n : int
        Vertices scored.
    roi_z_mm : float or None
        The ROI threshold applied (aligned z >= it), mm; None: every vertex was scored.
    distances_mm : (sigma_n,) float64
        Unsigned distance of each scored vertex to the ground-truth surface, mm.
    sigma_mm : (sigma_n,) float64
        Their sigmas, mm.
    """

    sigma_within_1: float
    sigma_within_2: float
    sigma_error_corr: float
    sigma_mean_mm: float
    sigma_n: int
    roi_z_mm: float | None = None
    distances_mm: np.ndarray = field(default_factory=lambda: np.zeros(0), repr=False)
    sigma_mm: np.ndarray = field(default_factory=lambda: np.zeros(0), repr=False)

    def as_json(self) -> dict[str, Any]:
        """`UNCERTAINTY_KEYS` as a JSON-safe dict: undefined (NaN) values are None."""
        out: dict[str, Any] = {}
        for key in UNCERTAINTY_KEYS:
            value = getattr(self, key)
            out[key] = int(value) if key == "sigma_n" else (None if math.isnan(value) else float(value))
        return out


def sigma_path(pred_path: str | Path) -> Path:
    """The sigma file of a prediction: ``pred.ply`` -> ``pred.sigma.npy`` (beside it)."""
    return Path(pred_path).with_suffix(SIGMA_SUFFIX)


def check_sigma(sigma: np.ndarray, n_vertices: int, *, what: str = "sigma") -> np.ndarray:
    """`sigma` checked against a prediction of `n_vertices` vertices.

    Parameters
    ----------
    sigma : (n_vertices,) float
        Standard deviations, mm.
    n_vertices : int
    what : str
        What `sigma` is (a file name), for the messages.

    Returns
    -------
    (n_vertices,) float64

    Raises
    ------
    InputError
        If `sigma` is not numeric, not 1-D, not `n_vertices` long, or holds a non-finite or
        non-positive value.
    """
    sigma = np.asarray(sigma)
    if sigma.dtype.kind not in "iuf":
        raise InputError(f"{what} holds {sigma.dtype} values; expected a 1-D float array of standard "
                         "deviations in mm")
    if sigma.ndim != 1:
        raise InputError(f"{what} has shape {sigma.shape}; expected a 1-D array of {n_vertices} values, "
                         "one per prediction vertex (flatten it, in the PLY's vertex order)")
    if len(sigma) != n_vertices:
        raise InputError(f"{what} holds {len(sigma)} values but the prediction has {n_vertices} vertices; "
                         "expected one sigma per PLY vertex, in the PLY's vertex order")
    sigma = sigma.astype(np.float64)
    bad = ~np.isfinite(sigma)
    if bad.any():
        raise InputError(f"{what}: {int(bad.sum())} of {len(sigma)} values are NaN or infinite (first: "
                         f"vertex {int(np.flatnonzero(bad)[0])}); expected finite standard deviations in mm")
    bad = sigma <= 0
    if bad.any():
        first = int(np.flatnonzero(bad)[0])
        raise InputError(f"{what}: {int(bad.sum())} of {len(sigma)} values are <= 0 (first: vertex {first}, "
                         f"{sigma[first]:g}); expected standard deviations > 0 mm (write a small positive "
                         "floor for a vertex the method is sure of)")
    return sigma


def load_sigma(path: str | Path, n_vertices: int) -> np.ndarray:
    """Read a prediction's sigma file (module docstring) and check it against the prediction.

    Parameters
    ----------
    path : path
        The ``.npy`` file (`sigma_path` of the prediction).
    n_vertices : int
        Vertices of the prediction PLY (as written: `eval.prediction.load_prediction` keeps them).

    Returns
    -------
    (n_vertices,) float64
        Standard deviations, mm, in the PLY's vertex order.

    Raises
    ------
    InputError
        If the file is missing or not readable as .npy, or its array is not 1-D, does not hold
        `n_vertices` values, or holds a non-finite or non-positive value.
    """
    path = Path(path)
    if not path.is_file():
        raise InputError(f"sigma file {path} does not exist; expected a .npy array of per-vertex "
                         "standard deviations (mm) beside the prediction")
    try:
        sigma = np.load(path, allow_pickle=False)
    except (OSError, ValueError, EOFError) as error:  # numpy's errors for a damaged or foreign file
        raise InputError(f"sigma file {path} could not be read as .npy ({type(error).__name__}: "
                         f"{str(error)[:200]}); expected an array saved with numpy.save") from None
    if not isinstance(sigma, np.ndarray):
        if hasattr(sigma, "close"):  # an .npz archive holds its file open
            sigma.close()
        raise InputError(f"sigma file {path} holds a {type(sigma).__name__}; expected one array "
                         "saved with numpy.save, not numpy.savez")
    return check_sigma(sigma, n_vertices, what=f"sigma file {path}")


def sigma_calibration(pred_vertices_aligned: np.ndarray, sigma: np.ndarray, gt_mesh: trimesh.Trimesh, *,
                      roi_z: float | None = None) -> UncertaintyScores:
    """Score per-vertex standard deviations against the vertices' distances to the ground truth.

    Parameters
    ----------
    pred_vertices_aligned : (n, 3) float
        The prediction's vertices after the evaluation's alignment, in the ground truth's tooth
        frame, mm (`eval.evaluation.evaluate` passes the locally aligned ones).
    sigma : (n,) float
        Standard deviation of each vertex's normal error, mm, > 0.
    gt_mesh : trimesh.Trimesh
        Ground-truth surface, tooth frame (+Z occlusal), mm.
    roi_z : float, optional
        Score only the vertices with z >= `roi_z` (the occlusal ROI's z_th); None: all of them.

    Returns
    -------
    UncertaintyScores
        NaN scores and ``sigma_n = 0`` when no vertex lies in the ROI.

    Raises
    ------
    InputError
        If the vertices are not (n, 3) finite, or `sigma` is not (n,) finite and positive.
    """
    from scipy import stats

    points = np.asarray(pred_vertices_aligned, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 3:
        raise InputError(f"the prediction's vertices have shape {points.shape}, expected (n, 3)")
    if not np.isfinite(points).all():
        raise InputError("the prediction's vertices are not all finite (NaN or inf)")
    sigma = check_sigma(sigma, len(points))
    if roi_z is not None:
        keep = points[:, 2] >= roi_z
        points, sigma = points[keep], sigma[keep]
    n = len(points)
    if n == 0:
        return UncertaintyScores(math.nan, math.nan, math.nan, math.nan, 0, roi_z)
    distances = surface_of(gt_mesh).distance(points)
    corr = math.nan
    # spearmanr warns and returns NaN on a constant input; say so without the warning
    if n >= 2 and np.ptp(sigma) > 0 and np.ptp(distances) > 0:
        corr = float(stats.spearmanr(distances, sigma).statistic)
    return UncertaintyScores(sigma_within_1=float(np.mean(distances <= sigma)),
                             sigma_within_2=float(np.mean(distances <= 2 * sigma)),
                             sigma_error_corr=corr, sigma_mean_mm=float(sigma.mean()), sigma_n=int(n),
                             roi_z_mm=roi_z, distances_mm=distances, sigma_mm=sigma)
