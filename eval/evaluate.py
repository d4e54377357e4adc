"""Scoring one reconstruction against its ground truth: align, cut the occlusal ROI, measure.

The occlusal ROI (the seed paper's z_th, Table 2: the 70th top-surface height percentile). In the
ground truth's tooth frame (+Z occlusal; DESIGN.md "Frames and units"), z_th is the `roi_percentile`
percentile of the Z coordinates of area-uniform samples of the ground-truth surface. After the
prediction has been aligned into that frame, the ROI of each surface is its samples with z >= z_th.
Distances are measured from the ROI samples of one surface to the WHOLE other surface, so a ROI
boundary that falls slightly differently on the two surfaces adds no spurious error.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
import trimesh

from eval.alignment import Alignment, Similarity, align_similarity
from eval.metrics import (DEFAULT_TAUS_MM, SurfaceMetrics, cloud_distances, metrics_from_distances,
                          surface_distances)
from synth.errors import InputError

__all__ = ["Evaluation", "occlusal_threshold", "evaluate"]


@dataclass(frozen=True)
class Evaluation:
    """Metrics of one (prediction, ground truth) pair and how they were obtained.

    Attributes
    ----------
    metrics : SurfaceMetrics
    alignment : Alignment or None
        None with ``align=False`` (scored in the given frames).
    z_th_mm : float
        ROI threshold in the ground-truth frame.
    roi_percentile : float
    n_samples : int
        Samples drawn on each whole surface before the ROI cut.
    seed : int
    pred_is_point_cloud : bool
        The prediction had no faces: its distances are to the nearest cloud point, which
        overestimates point-to-surface distances by up to half the point spacing.
    d_pred_to_gt, d_gt_to_pred : ndarray
        The ROI distance arrays, for error maps.
    pred_roi_points, gt_roi_points : ndarray
        The ROI samples, in the ground-truth frame.
    """

    metrics: SurfaceMetrics
    alignment: Alignment | None
    z_th_mm: float
    roi_percentile: float
    n_samples: int
    seed: int
    pred_is_point_cloud: bool
    d_pred_to_gt: np.ndarray = field(repr=False)
    d_gt_to_pred: np.ndarray = field(repr=False)
    pred_roi_points: np.ndarray = field(repr=False)
    gt_roi_points: np.ndarray = field(repr=False)

    def as_json(self) -> dict[str, Any]:
        """The `toothbench evaluate --json` object (DESIGN.md "Metrics" fixes its first keys)."""
        transform = self.alignment.transform if self.alignment else Similarity.identity()
        out: dict[str, Any] = self.metrics.as_dict()
        out.update({
            "scale": transform.scale,
            "rotation_deg": transform.rotation_deg,
            "translation_mm": transform.translation.tolist(),
            "aligned": self.alignment is not None,
            "alignment": None if self.alignment is None else {
                "matrix": transform.matrix.tolist(), "rmse_mm": self.alignment.rmse_mm,
                "iterations": self.alignment.iterations, "start": self.alignment.start,
                "converged": self.alignment.converged},
            "roi": {"percentile": self.roi_percentile, "z_th_mm": self.z_th_mm,
                    "n_pred": self.metrics.n_pred, "n_gt": self.metrics.n_gt},
            "n_samples": self.n_samples,
            "seed": self.seed,
            "pred_is_point_cloud": self.pred_is_point_cloud,
        })
        return out


def occlusal_threshold(points: np.ndarray, *, percentile: float = 70.0) -> float:
    """z_th: the `percentile` percentile of the points' Z (the tooth frame's occlusal axis), mm.

    Raises
    ------
    InputError
        If `percentile` is outside [0, 100).
    """
    if not 0 <= percentile < 100:
        raise InputError(f"ROI percentile {percentile} should be in [0, 100)")
    return float(np.percentile(np.asarray(points)[:, 2], percentile))


def _check_mesh(mesh: trimesh.Trimesh, what: str) -> None:
    if len(mesh.vertices) == 0:
        raise InputError(f"{what} is empty")
    if not np.isfinite(mesh.vertices).all():
        raise InputError(f"{what} has non-finite vertices (NaN or inf)")
    if len(mesh.faces) and float(mesh.area) <= 0:
        raise InputError(f"{what} is degenerate: its faces have zero area")


def evaluate(pred: trimesh.Trimesh | np.ndarray, gt: trimesh.Trimesh, *, align: bool = True,
             n_samples: int = 20000, seed: int = 0, roi_percentile: float = 70.0,
             tau_mm: float = 0.5, taus_mm: tuple[float, ...] = DEFAULT_TAUS_MM,
             max_scale_ratio: float = 10.0) -> Evaluation:
    """Score a predicted surface against the ground-truth mesh as the seed paper does.

    Parameters
    ----------
    pred : trimesh.Trimesh or (n, 3) float
        The reconstruction, mm; a mesh, or a point cloud (flagged in the result).
    gt : trimesh.Trimesh
        Ground-truth mesh in its tooth frame (+Z occlusal), mm.
    align : bool
        Similarity + ICP alignment of `pred` onto `gt` first; False scores in the given frames (the
        calibrated-camera case, where scale errors count).
    n_samples : int
        Area-uniform samples per whole surface (the ROI keeps about 30% of them).
    seed : int
        Seed of all sampling.
    roi_percentile : float
        z_th percentile of the ground-truth heights.
    tau_mm, taus_mm
        DSC tolerances (main, sensitivity).
    max_scale_ratio : float
        Refuse pairs whose sizes differ by more than this factor (a unit mismatch, e.g. metres).

    Returns
    -------
    Evaluation

    Raises
    ------
    InputError
        On empty, non-finite or degenerate input, a unit mismatch, or an empty ROI.

    References
    ----------
    Seed paper, "Geometric error evaluation" and Table 2 (z_th).
    """
    if n_samples < 100:
        raise InputError(f"n_samples {n_samples} is too few; use at least 100 (default 20000)")
    _check_mesh(gt, "the ground-truth mesh")
    if len(gt.faces) == 0:
        raise InputError("the ground-truth mesh has no faces; it must be a surface")
    is_cloud = not isinstance(pred, trimesh.Trimesh) or len(pred.faces) == 0
    if isinstance(pred, trimesh.Trimesh):
        _check_mesh(pred, "the prediction")
        cloud = np.asarray(pred.vertices, dtype=np.float64)
    else:
        cloud = np.asarray(pred, dtype=np.float64)
        if cloud.ndim != 2 or cloud.shape[1] != 3 or len(cloud) == 0:
            raise InputError(f"the predicted point cloud has shape {cloud.shape}, expected (n, 3)")
        if not np.isfinite(cloud).all():
            raise InputError("the predicted point cloud has non-finite coordinates")

    gt_size = float(np.linalg.norm(gt.extents))
    pred_size = float(np.linalg.norm(np.ptp(cloud, axis=0)))
    if pred_size == 0:
        raise InputError("the prediction is a single point: it has no extent")
    ratio = pred_size / gt_size
    if not 1 / max_scale_ratio <= ratio <= max_scale_ratio:
        hint = " (metres vs mm?)" if ratio < 0.01 or ratio > 100 else ""
        raise InputError(f"the prediction is {ratio:.3g}x the size of the ground truth (diagonals "
                         f"{pred_size:.4g} vs {gt_size:.4g}){hint}; both must be in mm: convert "
                         "the prediction, e.g. with --pred-units m")

    source = cloud if is_cloud else pred
    alignment = align_similarity(source, gt, seed=seed) if align else None
    transform = alignment.transform if alignment else Similarity.identity()

    gt_points = np.asarray(trimesh.sample.sample_surface(gt, n_samples, seed=seed)[0])
    z_th = occlusal_threshold(gt_points, percentile=roi_percentile)
    if is_cloud:
        pred_points = transform.apply(cloud)
    else:
        moved = pred.copy()
        moved.vertices = transform.apply(pred.vertices)
        pred_points = np.asarray(trimesh.sample.sample_surface(moved, n_samples, seed=seed + 1)[0])
    gt_roi = gt_points[gt_points[:, 2] >= z_th]
    pred_roi = pred_points[pred_points[:, 2] >= z_th]
    if len(pred_roi) == 0:
        raise InputError(f"no predicted point lies in the occlusal ROI (z >= {z_th:.3f} mm in the "
                         "ground-truth frame): the prediction is below the crown's top, upside "
                         "down, or in another frame" + ("" if align else "; try without --no-align"))
    d_pred = surface_distances(pred_roi, gt)
    d_gt = cloud_distances(gt_roi, pred_points) if is_cloud else surface_distances(gt_roi, moved)
    metrics = metrics_from_distances(d_pred, d_gt, tau_mm=tau_mm, taus_mm=taus_mm)
    return Evaluation(metrics, alignment, z_th, roi_percentile, n_samples, seed, is_cloud,
                      d_pred, d_gt, pred_roi, gt_roi)
