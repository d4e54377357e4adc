"""Scoring one reconstruction against its ground truth: its pose, its registration error at the
target, and the seed paper's metrics as placed, after a local alignment, and for the shape alone.

Three scores of the same pair (the paper's five metrics each, `SurfaceMetrics`):

- **as placed** (`placed`): in the given frames, no alignment (the calibrated-camera case). Beside
  an aligned score, a prediction placed wholly below the ROI has its whole surface measured instead.
- **aligned** (`metrics`, the paper's "similarity + ICP"): after `eval.alignment.refine_similarity`,
  a LOCAL refinement from the prediction's own pose; it never turns the prediction around.
- **shape** (`shape`): after `eval.alignment.align_similarity`, a GLOBAL search from any pose. When
  its rotation is more than `FLIP_DEG` from the local one's and its occlusal RMSD is below the
  local one's, the prediction's own pose is in another basin than its best fit (a half turn about
  the tooth axis, say): `pose_flip`. The global search ranks whole surfaces in both directions;
  where the ground truth holds more of the tooth than the prediction (a scanned crown cut at the
  gum line, taller than the SSM's), a half turn can rank a little better there and still fit the
  occlusal surface far worse. That is no better fit, and not flagged.

**Pose error** (`PoseError`): the similarity that the local refinement had to apply, read as the
prediction's error: its rotation angle (deg), how far the prediction placed the crown's centroid
(mm) and its scale ratio (prediction / truth).

**Registration error at the target** (`Registration`), the clinical number: the prediction's
occlusal part (its samples above z_th) is registered to the whole ground-truth tooth (the CBCT's
stand-in) by a rigid trimmed ICP from the prediction's own pose, and the error of that registration
is measured at points inside the tooth where a root-canal drill goes: the crown's volume centroid
and, under each of the four highest cusp tips (the highest ground-truth point of each quadrant
about the centroid, in the tooth frame: a molar's four main cusps; on a premolar the quadrants fall
on its two cusps' slopes), a point 4 mm below the occlusal table (the tips' mean height) along the
tooth axis. TRE at a target q is |T^-1 q - q| for the registration T (the truth is the identity: the
prediction was given in the tooth frame). Also the angle between the registered and the true tooth
axis (+Z), deg.

The occlusal ROI (the seed paper's z_th, Table 2: the 70th top-surface height percentile). In the
ground truth's tooth frame (+Z occlusal; README "Frames and units"), z_th is the `roi_percentile`
percentile of the Z coordinates of area-uniform samples of the ground-truth surface. After the
prediction has been aligned into that frame, the ROI of each surface is its samples with z >= z_th.
Distances are measured from the ROI samples of one surface to the WHOLE other surface, so a ROI
boundary that falls slightly differently on the two surfaces adds no spurious error.

**Uncertainty** (`uncertainty`, optional): given a per-vertex standard deviation of the prediction
(`eval.calibration`), its calibration against the distances of the prediction's vertices, moved by
the same transform as the aligned score (`metrics`: the local refinement, or none with
``align=False``), to the ground-truth surface, over the vertices in the ROI (z >= z_th).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
import trimesh

from eval.alignment import Alignment, align_similarity, refine_similarity, rigid_icp, rotation_between_deg
from eval.calibration import UncertaintyScores, check_sigma, sigma_calibration
from eval.metrics import (DEFAULT_TAUS_MM, SurfaceMetrics, cloud_distances, metrics_from_distances,
                          surface_distances)
from synth.core.errors import InputError
from synth.core.surface import surface_of
from synth.core.transform import Similarity

__all__ = ["FLIP_DEG", "TARGET_DEPTH_MM", "PoseError", "Registration", "Evaluation",
           "occlusal_threshold", "target_points", "evaluate"]

#: A case whose global (shape) alignment is this far from its local one, and fits the occlusal ROI
#: better, is flagged `pose_flip`.
FLIP_DEG = 30.0
#: Depth of the drill targets below the occlusal table, mm.
TARGET_DEPTH_MM = 4.0
# Samples each ICP uses: on exact copies 2000 recover a similarity to 1e-3 mm as 5000 do, in 40% of
# the time (the closest-point queries are nearly all of an evaluation's time).
_ICP_SAMPLES = 2000


@dataclass(frozen=True)
class PoseError:
    """The prediction's pose error in the given (calibrated) frame.

    Attributes
    ----------
    rotation_deg : float
        Angle of the rotation the local refinement applied.
    translation_mm : float
        Distance from where the prediction put the crown's centroid to where it is.
    scale : float
        Prediction size / ground-truth size (1 = right).
    """

    rotation_deg: float
    translation_mm: float
    scale: float


@dataclass(frozen=True)
class Registration:
    """Rigid registration of the prediction's occlusal part to the ground-truth tooth, and its error
    at the drill targets (module docstring).

    Attributes
    ----------
    transform : Similarity
        The rigid registration (scale 1), prediction frame -> ground-truth frame.
    targets : (k, 3) float64
        The targets in the ground-truth frame: the centroid first, then the cusp targets.
    tre_mm : (k,) float64
        Target registration error at each target, mm.
    axis_error_deg : float
        Angle between the registered and the true tooth axis.
    n_points : int
        Prediction samples registered.
    """

    transform: Similarity
    targets: np.ndarray
    tre_mm: np.ndarray
    axis_error_deg: float
    n_points: int

    @property
    def tre_centroid_mm(self) -> float:
        return float(self.tre_mm[0])

    @property
    def tre_cusps_mm(self) -> float:
        return float(self.tre_mm[1:].mean()) if len(self.tre_mm) > 1 else float("nan")

    @property
    def tre_max_mm(self) -> float:
        return float(self.tre_mm.max())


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
    placed : SurfaceMetrics
        The metrics as placed (no alignment).
    shape, shape_alignment : SurfaceMetrics, Alignment or None
        The shape-only score after the global search (None with ``align=False``).
    pose : PoseError
    registration : Registration
    uncertainty : UncertaintyScores or None
        The calibration of the prediction's per-vertex sigma (None when no sigma was given).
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
    placed: SurfaceMetrics | None = None
    shape: SurfaceMetrics | None = None
    shape_alignment: Alignment | None = None
    pose: PoseError | None = None
    registration: Registration | None = None
    uncertainty: UncertaintyScores | None = None

    @property
    def flip_deg(self) -> float | None:
        """Rotation between the global (shape) and the local alignment, deg (None without them)."""
        if self.shape_alignment is None or self.alignment is None:
            return None
        return rotation_between_deg(self.alignment.transform.rotation,
                                    self.shape_alignment.transform.rotation)

    @property
    def pose_flip(self) -> bool | None:
        """Whether the global alignment is more than `FLIP_DEG` from the local one AND fits the
        occlusal ROI better (module docstring); None without the alignments."""
        flip = self.flip_deg
        if flip is None:
            return None
        # only a global fit known to be no better on the ROI clears the flag (a NaN score keeps it)
        no_better = self.shape is not None and bool(self.shape.rmsd_mm >= self.metrics.rmsd_mm)
        return bool(flip > FLIP_DEG and not no_better)

    def as_json(self) -> dict[str, Any]:
        """The `toothbench evaluate --json` object (its first keys are a contract: README, "Evaluation")."""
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
            "placed": self.placed.as_dict() if self.placed else None,
            "shape": None if self.shape is None else {
                **self.shape.as_dict(), "rotation_deg": self.shape_alignment.transform.rotation_deg,
                "scale": self.shape_alignment.transform.scale, "start": self.shape_alignment.start},
            "pose": None if self.pose is None else {
                "rotation_deg": self.pose.rotation_deg, "translation_mm": self.pose.translation_mm,
                "scale": self.pose.scale, "flip_deg": self.flip_deg, "pose_flip": self.pose_flip},
            "registration": None if self.registration is None else {
                "tre_centroid_mm": self.registration.tre_centroid_mm,
                "tre_cusps_mm": self.registration.tre_cusps_mm, "tre_max_mm": self.registration.tre_max_mm,
                "axis_error_deg": self.registration.axis_error_deg,
                "targets_mm": self.registration.targets.tolist(), "tre_mm": self.registration.tre_mm.tolist(),
                "matrix": self.registration.transform.matrix.tolist(),
                "n_points": self.registration.n_points},
            "uncertainty": None if self.uncertainty is None else self.uncertainty.as_json(),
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
             max_scale_ratio: float = 10.0, sigma: np.ndarray | None = None) -> Evaluation:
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
    sigma : (n,) float, optional
        Standard deviation of each prediction vertex's normal error after the alignment, mm, one
        per vertex of `pred` in its order (`eval.calibration.load_sigma` reads a method's
        ``pred.sigma.npy``): scored into `Evaluation.uncertainty` over the ROI vertices.

    Returns
    -------
    Evaluation

    Raises
    ------
    InputError
        On empty, non-finite or degenerate input, a unit mismatch, an empty ROI, or a `sigma` that
        is not one finite positive value per prediction vertex.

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
    if sigma is not None:  # before the costly part
        sigma = check_sigma(sigma, len(cloud))

    gt_size = float(np.linalg.norm(gt.extents))
    # a mesh's vertices as written may include unreferenced ones: the surface's extent is its faces'
    used = cloud if is_cloud else cloud[np.unique(pred.faces)]
    pred_size = float(np.linalg.norm(np.ptp(used, axis=0)))
    if pred_size == 0:
        raise InputError("the prediction is a single point: it has no extent")
    ratio = pred_size / gt_size
    if not 1 / max_scale_ratio <= ratio <= max_scale_ratio:
        hint = " (metres vs mm?)" if ratio < 0.01 or ratio > 100 else ""
        raise InputError(f"the prediction is {ratio:.3g}x the size of the ground truth (diagonals "
                         f"{pred_size:.4g} vs {gt_size:.4g}){hint}; both must be in mm: convert "
                         "the prediction, e.g. with --pred-units m")

    source = cloud if is_cloud else pred
    gt_points = np.asarray(trimesh.sample.sample_surface(gt, n_samples, seed=seed)[0])
    z_th = occlusal_threshold(gt_points, percentile=roi_percentile)
    if is_cloud:
        pred_points_placed = cloud
    else:
        pred_points_placed = np.asarray(trimesh.sample.sample_surface(pred, n_samples, seed=seed + 1)[0])

    centroid = _centroid(gt)
    local = refine_similarity(source, gt, seed=seed, n_samples=_ICP_SAMPLES)
    pose = _pose_error(local.transform, centroid)
    registration = _registration(pred_points_placed, gt, z_th, centroid, seed=seed)

    def score(transform: Similarity, what: str, *, whole_if_empty: bool = False):
        pred_points = transform.apply(pred_points_placed)
        gt_roi = gt_points[gt_points[:, 2] >= z_th]
        pred_roi = pred_points[pred_points[:, 2] >= z_th]
        if len(pred_roi) == 0 and whole_if_empty:
            # placed wholly below the ROI (too deep, say): its whole surface is what the placement
            # costs, rather than no score at all
            pred_roi = pred_points
        if len(pred_roi) == 0:
            raise InputError(f"no predicted point lies in the occlusal ROI {what} (z >= {z_th:.3f} mm in "
                             "the ground-truth frame): the prediction is below the crown's top, upside "
                             "down, or in another frame" + ("" if align else "; try without --no-align"))
        d_pred = surface_distances(pred_roi, gt)
        if is_cloud:
            d_gt = cloud_distances(gt_roi, pred_points)
        else:
            # the distance to the moved prediction is its scale times the distance of the points
            # moved back to the prediction as given: one surface of the prediction serves every score
            d_gt = transform.scale * surface_distances(transform.inverse().apply(gt_roi), pred)
        metrics = metrics_from_distances(d_pred, d_gt, tau_mm=tau_mm, taus_mm=taus_mm)
        return metrics, d_pred, d_gt, pred_roi, gt_roi

    placed, *placed_arrays = score(Similarity.identity(), "as placed", whole_if_empty=align)
    shape_alignment = shape = None
    if align:
        metrics, d_pred, d_gt, pred_roi, gt_roi = score(local.transform, "after the local alignment")
        shape_alignment = align_similarity(source, gt, seed=seed, n_samples=_ICP_SAMPLES,
                                           also={"local": local.transform})
        shape = score(shape_alignment.transform, "after the global alignment")[0]
        alignment = local
    else:
        metrics, (d_pred, d_gt, pred_roi, gt_roi), alignment = placed, placed_arrays, None
    uncertainty = None
    if sigma is not None:
        # the vertices moved exactly as the aligned score's samples were
        moved_vertices = (alignment.transform if alignment else Similarity.identity()).apply(cloud)
        uncertainty = sigma_calibration(moved_vertices, sigma, gt, roi_z=z_th)
    return Evaluation(metrics, alignment, z_th, roi_percentile, n_samples, seed, is_cloud,
                      d_pred, d_gt, pred_roi, gt_roi, placed=placed, shape=shape,
                      shape_alignment=shape_alignment, pose=pose, registration=registration,
                      uncertainty=uncertainty)


def _pose_error(refinement: Similarity, centroid: np.ndarray) -> PoseError:
    """The prediction's pose error from the local refinement T (prediction -> truth): the
    prediction is T^-1 of where it should be; `centroid` is the ground truth's (`_centroid`)."""
    inverse = np.linalg.inv(refinement.matrix)
    placed = inverse[:3, :3] @ centroid + inverse[:3, 3]
    return PoseError(refinement.rotation_deg, float(np.linalg.norm(placed - centroid)),
                     1.0 / refinement.scale)


def _centroid(gt: trimesh.Trimesh) -> np.ndarray:
    if gt.is_watertight and gt.volume > 0:
        return np.asarray(gt.center_mass, dtype=np.float64)
    return np.asarray(gt.centroid, dtype=np.float64)


def target_points(gt: trimesh.Trimesh, *, depth_mm: float = TARGET_DEPTH_MM, n_samples: int = 20000,
                  seed: int = 0, centroid: np.ndarray | None = None) -> np.ndarray:
    """The drill targets of a crown in its tooth frame (+Z occlusal): its centroid, then one point
    `depth_mm` below the occlusal table under each of the four quadrant cusp tips (module docstring).

    Returns
    -------
    (5, 3) float64
        mm, tooth frame.
    """
    centroid = _centroid(gt) if centroid is None else np.asarray(centroid, dtype=np.float64)
    points = np.asarray(trimesh.sample.sample_surface(gt, n_samples, seed=seed)[0])
    rel = points[:, :2] - centroid[:2]
    tips = []
    for sx, sy in ((1, 1), (-1, 1), (-1, -1), (1, -1)):
        quadrant = points[(np.sign(rel[:, 0]) == sx) & (np.sign(rel[:, 1]) == sy)]
        if len(quadrant):
            tips.append(quadrant[np.argmax(quadrant[:, 2])])
    tips = np.asarray(tips)
    table = float(tips[:, 2].mean())
    below = np.c_[tips[:, :2], np.full(len(tips), table - depth_mm)]
    return np.vstack([centroid, below])


def _registration(pred_points: np.ndarray, gt: trimesh.Trimesh, z_th: float, centroid: np.ndarray, *,
                  seed: int, trim_fraction: float = 0.05, min_points: int = 50) -> Registration:
    """Rigid trimmed ICP of the prediction's occlusal samples onto the ground truth, from the
    prediction's own pose, to its fixed point (by Levenberg-Marquardt: `eval.alignment.rigid_icp`),
    and its error at the drill targets."""
    occlusal = pred_points[pred_points[:, 2] >= z_th]
    if len(occlusal) < min_points:  # placed far off: register what there is
        occlusal = pred_points
    if len(occlusal) > _ICP_SAMPLES:
        occlusal = occlusal[np.random.default_rng(seed).choice(len(occlusal), _ICP_SAMPLES, replace=False)]
    transform, _, _, _ = rigid_icp(occlusal, surface_of(gt), Similarity.identity(), iterations=200,
                                    trim_fraction=trim_fraction, tolerance_mm=1e-9)
    targets = target_points(gt, seed=seed, centroid=centroid)
    inverse = np.linalg.inv(transform.matrix)
    estimated = targets @ inverse[:3, :3].T + inverse[:3, 3]
    tre = np.linalg.norm(estimated - targets, axis=1)
    axis = transform.rotation @ np.array([0.0, 0.0, 1.0])
    axis_error = float(np.degrees(np.arccos(np.clip(axis[2], -1.0, 1.0))))
    return Registration(transform, targets, tre, axis_error, len(occlusal))
