"""Two views of one tooth, one shape: the method ``two-view``.

Beyond the seed paper (its stated future work: more than one view). A robot that moves the
endoscope knows how it moved it: between two images of the same tooth the relative camera motion

    M = T_cam2_world @ inv(T_cam1_world)          (camera-1 frame -> camera-2 frame)

is a legitimate input, while the absolute T_cam_world is not (it would give the tooth's pose
away). The method reads the sample's other views (``sibling_views = True``: the suite stages them,
`recon.method_registry`), uses each camera.json's T_cam_world only through M (`relative_motion`),
and reconstructs ONE shape seen in all views:

1. every view runs the seed paper's pipeline up to the silhouette fit, with the fit settings the
   learned prior was learned with (`recon.learned_prior.FIT_OPTIONS`): a pose and coefficients per
   view, and the learned prior's prediction of the coefficients from each (`recon.learned_prior`);
2. the shape (``shape``):

   - ``"posterior"`` (the default): coefficients fitted to all outlines under the prior
     N(mean prediction, S), S the prior's held-out covariance, weighed by ``prior_weight``;
   - ``"average"``: the mean of the views' predictions, held;
   - ``"primary"``: the primary view's prediction alone, held (``learned-prior``'s shape);
   - ``"joint"``: the seed paper's silhouette fit with the views' outline terms summed, shared
     coefficients and the paper's prior term ``joint_lambda2 * sum b_k^2 / var_k``, started from
     the mean of the views' fitted coefficients (no learned prior, no sigma);

   and the poses (``poses``): ``"tied"`` (one similarity pose in the primary camera; view v sees
   M_v composed with it; started from each view's own fit carried into the primary camera, the
   start with the lower final cost kept) or ``"free"`` (one pose per view; the views share the
   shape only);
3. goes on as ``learned-prior`` and ``proposed`` in the PRIMARY view: subdivision, relief injection
   from the primary view's image (``inject``), the prediction in the primary camera frame, and,
   except for ``shape = "joint"``, the per-vertex sigma of `recon.learned_prior.vertex_sigma` with
   the single-view held-out covariance S (the views' prediction errors are strongly correlated:
   on the training rows averaging the two views' predictions lowered the held-out error little,
   tooth 26 4.6 against 6.5 and 4.2 for one view, tooth 45 6.2 against 7.5 and 6.8;
   bench/FINDINGS.md, "A prior learned on renders").

Defaults (``shape = "posterior"``, ``poses = "tied"``, ``prior_weight = 1``) chosen on a
validation split no suite uses (`bench/recon_sweep.py`, the default scene at 32 spp, teeth 26 and
45, views 1 and 2, 4 individuals each, oracle masks: procedural teeth seed 720 and re-meshed
sjtu-SSM samples seed 721, 16 cases each). Mean RMSD (mm), procedural / SSM samples: mean-shape
0.328 / 0.242, learned-prior 0.272 / 0.260, proposed 0.333 / 0.216; two-view posterior 0.272 /
0.240, average 0.273 / 0.265, primary 0.273 / 0.253, joint 0.380 / 0.211, posterior with free poses
0.284 / 0.247; prior_weight 0.3 and 3: 0.282 / 0.243 and 0.268 / 0.260. The paper's views are 8.7 degrees
apart and see nearly the same outline, so the second view adds little: the gain over
``learned-prior`` is within about 1.5 standard errors on each population.

The alignment of every view keeps the seed paper's orientation prior (``orientation_prior =
"quadrant"``: two bits of each view's T_cam_world, the image direction mesial points to rounded to
one of four), as every other method does; ``orientation_prior = "none"`` removes that too.

References
----------
Seed paper, "Image-template alignment and occlusal surface reconstruction" and its conclusion (a
second view as future work).
"""

from __future__ import annotations

import json
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import trimesh
from scipy.optimize import least_squares

from recon.align import edge_distance, outline_vertices, project, spline_sampler
from recon.learned_prior import (FIT_OPTIONS, MIXES, PRIOR_MIX, CasePrior, features_of, load_prior,
                                 prediction_sigma, write_prediction)
from recon.method_registry import MethodResult, SampleInputs, register_method
from recon.methods_builtin import resolve_ssm
from recon.reconstruction import _outline_residuals, parse_options, reconstruct
from recon.ssm.model import SSM
from synth.core.camera import Camera
from synth.core.dataset import decode
from synth.core.errors import InputError
from synth.core.io import atomic_path
from synth.core.transform import Similarity

__all__ = ["SHAPES", "POSES", "DEFAULTS", "ViewFit", "relative_motion", "fit_views", "reconstruct_two_view",
           "TwoViewMethod"]

#: What step 2 does with the shape (module docstring).
SHAPES = ("average", "primary", "posterior", "joint")
#: How step 2 treats the poses of the views (module docstring).
POSES = ("tied", "free")
#: The defaults of the method's own options (chosen on the validation split: module docstring).
DEFAULTS = {"shape": "posterior", "poses": "tied", "prior_weight": 1.0, "joint_lambda2": 0.08,
            "sigma_scale": 1.0, "inject": True}


def relative_motion(primary: Camera, other: Camera) -> np.ndarray:
    """The rigid motion from the primary camera's frame into the other camera's frame.

    Parameters
    ----------
    primary, other : Camera
        The two views' cameras (camera.json); only the product below is used.

    Returns
    -------
    (4, 4) float64
        ``other.T_cam_world @ inv(primary.T_cam_world)``: a point x in the primary camera's frame
        is ``M[:3, :3] @ x + M[:3, 3]`` in the other's.

    Raises
    ------
    InputError
        If the product is not a rigid motion (a camera.json whose T_cam_world is not rigid).
    """
    motion = np.asarray(other.T_cam_world, dtype=np.float64) @ np.linalg.inv(
        np.asarray(primary.T_cam_world, dtype=np.float64))
    rotation = motion[:3, :3]
    if not (np.allclose(rotation @ rotation.T, np.eye(3), atol=1e-6) and np.linalg.det(rotation) > 0
            and np.allclose(motion[3], [0, 0, 0, 1], atol=1e-9)):
        raise InputError("the relative camera motion between the views is not rigid (rotation with "
                         "determinant 1, last row 0 0 0 1); check both camera.json T_cam_world")
    return motion


@dataclass(frozen=True)
class ViewFit:
    """One view's silhouette fit, and what the joint fit needs of that view.

    Attributes
    ----------
    pose : Similarity
        Template-to-camera similarity of this view's own fit (this view's camera frame).
    b : (k,) float64
        Its fitted coefficients, mm units of the modes.
    mask : (H, W) bool
        The segmentation, undistorted (pinhole geometry of `K`).
    K : (3, 3) float64
    robust_px : float or None
        The outline term's pseudo-Huber scale (None: symmetric).
    motion : (4, 4) float64
        Primary camera frame -> this view's camera frame (identity for the primary view).
    view : int or None
    """

    pose: Similarity
    b: np.ndarray
    mask: np.ndarray
    K: np.ndarray
    robust_px: float | None
    motion: np.ndarray
    view: int | None = None


def _angle_deg(rotation: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip((np.trace(rotation) - 1) / 2, -1.0, 1.0))))


def _rigid(motion: np.ndarray) -> Similarity:
    motion = np.asarray(motion, dtype=np.float64)
    return Similarity(1.0, motion[:3, :3], motion[:3, 3])


def fit_views(ssm: SSM, views: Sequence[ViewFit], c_sigma: np.ndarray, *, tied: bool,
              starts: Sequence[Similarity] | None = None, prior: str = "held", lambda2: float = 0.08,
              prior_cov: np.ndarray | None = None, prior_weight: float = 1.0, scale_sd: float | None = 0.05,
              rounds: int = 3) -> tuple[list[Similarity], np.ndarray, float]:
    """Fit poses (and, unless held, shared coefficients) to the outlines of every view at once.

    Parameters
    ----------
    ssm : SSM
    views : sequence of ViewFit
        The first is the primary view (its `motion` the identity).
    c_sigma : (k,) float64
        The shape to start from (and the centre of ``prior = "learned"``), sigma units.
    tied : bool
        One pose P in the primary camera, view v posed by ``motion_v o P``; else a pose per view.
    starts : sequence of Similarity, optional
        Start poses: one (the primary camera's) when `tied`, one per view otherwise; default each
        view's own `pose` (tied: the primary's).
    prior : {'held', 'ssm', 'learned'}
        'held': the shape is not fitted; 'ssm': the seed paper's term ``lambda2 * sum c_k^2``
        (c in sigma units); 'learned': ``prior_weight * |L^-1 (c - c_sigma)|^2`` with L L' =
        `prior_cov` (as `recon.learned_prior.refit`).
    lambda2, prior_cov, prior_weight
        See `prior`.
    scale_sd : float or None
        The seed paper's fit's weak hold on each pose's scale, a residual log(scale) / scale_sd
        (`recon.reconstruction._fit_shape`); None: none. One view cannot tell scale from depth; two
        views can, through the known motion, but at the paper's views (8.7 degrees apart) weakly: a
        tooth 10% larger than the template is fitted at scale 1.064 with the hold, 1.000 from one
        view (tests/recon/test_two_view.py).
    rounds : int
        Outline vertices are chosen again at the start of each round.

    Returns
    -------
    poses : list of Similarity
        Every view's pose in its own camera frame (tied: ``motion_v o P``).
    b : (k,) float64
        The shared coefficients, mm units of the modes.
    cost : float
        The objective's final value: the views' mean squared outline residuals (px^2) summed, plus
        the prior and scale terms.

    Raises
    ------
    InputError
        For an unknown `prior`, `prior = 'learned'` without `prior_cov`, or a wrong number of starts.
    """
    if prior not in ("held", "ssm", "learned"):
        raise InputError(f"fit_views prior: {prior!r}; expected 'held', 'ssm' or 'learned'")
    if prior == "learned" and prior_cov is None:
        raise InputError("fit_views prior='learned' needs prior_cov")
    n_views = len(views)
    starts = list(starts) if starts is not None else ([views[0].pose] if tied else [v.pose for v in views])
    if len(starts) != (1 if tied else n_views):
        kind = "tied" if tied else "free"
        raise InputError(f"fit_views: {len(starts)} start poses for {n_views} views ({kind}); expected "
                         f"{1 if tied else n_views}")
    k = len(c_sigma)
    sd = np.sqrt(np.maximum(ssm.variances[:k], 1e-12))
    centre = np.asarray(c_sigma, dtype=np.float64).copy()
    c = centre.copy()
    free_shape = prior != "held"
    whiten = np.linalg.inv(np.linalg.cholesky(prior_cov + 1e-9 * np.eye(k))) if prior == "learned" else None
    motions = [_rigid(v.motion) for v in views]
    fields = [spline_sampler(np.where(v.mask, -1.0, 1.0).astype(np.float32) * edge_distance(v.mask))
              for v in views]
    n_pose = 7 if tied else 7 * n_views
    # the parameters: the primary camera's pose (tied) or every view's; each view's pose from them
    params = list(starts)
    cost = float("inf")

    def unpack(x: np.ndarray, base: list[Similarity]) -> tuple[list, list, np.ndarray]:
        moved = [b.perturbed(x[7 * i:7 * i + 7]) for i, b in enumerate(base)]
        posed = [m.compose(moved[0]) for m in motions] if tied else moved
        return moved, posed, (x[n_pose:] if free_shape else c)

    poses = unpack(np.zeros(n_pose), params)[1]
    for _ in range(rounds):
        mesh = trimesh.Trimesh(ssm.shape(c * sd), ssm.faces, process=False)
        ids = [outline_vertices(mesh, v.K, poses[i], v.mask.shape) for i, v in enumerate(views)]
        if min(len(i) for i in ids) < 10:
            break
        base = list(params)
        basis = [ssm.modes[:, :k].reshape(-1, 3, k)[i] * sd for i in ids]
        mean_ids = [ssm.mean[i] for i in ids]

        def residuals(x: np.ndarray) -> np.ndarray:
            moved, ps, coef = unpack(x, base)
            parts = []
            for j, v in enumerate(views):
                cam = ps[j].apply(mean_ids[j] + basis[j] @ coef)
                m = len(cam)
                d = _outline_residuals(fields[j](project(cam, v.K)), robust_px=v.robust_px) \
                    if (cam[:, 2] > 1e-6).all() else np.full(m, 1e3)
                parts.append(d / np.sqrt(m))
            if prior == "ssm":
                parts.append(np.sqrt(lambda2) * coef)
            elif prior == "learned":
                parts.append(np.sqrt(prior_weight) * whiten @ (coef - centre))
            if scale_sd is not None:
                parts.append([np.log(p.scale) / scale_sd for p in moved])
            return np.concatenate(parts)

        x0 = np.r_[np.zeros(n_pose), c] if free_shape else np.zeros(n_pose)
        pose_scale = np.tile(np.r_[[0.01] * 3, [0.1] * 3, [0.01]], n_pose // 7)
        x_scale = np.r_[pose_scale, np.ones(k)] if free_shape else pose_scale
        fit = least_squares(residuals, x0, method="trf", x_scale=x_scale)
        params, poses, c = unpack(fit.x, base)
        c = np.asarray(c, dtype=np.float64).copy()
        cost = float(2.0 * fit.cost)
    return poses, c * sd, cost


@dataclass(frozen=True)
class _Settings:
    ssm: str
    prior: str
    shape: str
    poses: str
    prior_weight: float
    joint_lambda2: float
    sigma_scale: float
    recon: dict[str, Any]
    prior_mix: str = PRIOR_MIX


def _number(opts: dict, name: str, default: float) -> float:
    value = opts.pop(name, default)
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not value > 0:
        raise InputError(f"two-view option {name}: {value!r}; expected a number > 0")
    return float(value)


def _settings(options: Mapping[str, Any]) -> _Settings:
    opts = dict(options)
    ssm = str(opts.pop("ssm", "sjtu"))
    prior = str(opts.pop("prior", "builtin"))
    shape = opts.pop("shape", DEFAULTS["shape"])
    if shape not in SHAPES:
        raise InputError(f"two-view option shape: {shape!r}; expected one of {list(SHAPES)}")
    poses = opts.pop("poses", DEFAULTS["poses"])
    if poses not in POSES:
        raise InputError(f"two-view option poses: {poses!r}; expected one of {list(POSES)}")
    weight = _number(opts, "prior_weight", DEFAULTS["prior_weight"])
    lambda2 = _number(opts, "joint_lambda2", DEFAULTS["joint_lambda2"])
    scale = _number(opts, "sigma_scale", DEFAULTS["sigma_scale"])
    inject = opts.pop("inject", DEFAULTS["inject"])
    if not isinstance(inject, bool):
        raise InputError(f"two-view option inject: {inject!r}; expected true or false")
    mix = str(opts.pop("prior_mix", PRIOR_MIX))
    if mix not in MIXES:
        raise InputError(f"two-view option prior_mix: {mix!r}; expected one of {list(MIXES)}")
    for name, value in FIT_OPTIONS.items():
        if name in opts and opts[name] != value:
            raise InputError(f"two-view option {name}: {opts[name]!r}; each view's silhouette fit runs with "
                             f"{name} = {value!r}, the learned prior's features (joint_lambda2 weighs the "
                             "shape = 'joint' fit)")
    recon = {**opts, **FIT_OPTIONS, "inject": inject}
    return _Settings(ssm, prior, str(shape), str(poses), weight, lambda2, scale, recon, mix)


def _inputs(inputs: SampleInputs) -> tuple[np.ndarray, Camera, np.ndarray]:
    return decode(inputs.image), Camera.load(inputs.camera), decode(inputs.mask) > 0


def reconstruct_two_view(primary: tuple[np.ndarray, Camera, np.ndarray],
                         others: Sequence[tuple[np.ndarray, Camera, np.ndarray]],
                         options: Mapping[str, Any], *, tooth: int | None,
                         views: Sequence[int | None] | None = None, fits_out: list | None = None):
    """``two-view`` on the primary view and the other views of the same tooth (module docstring).

    Parameters
    ----------
    primary : (image, camera, mask)
        The view the prediction is for: image (H, W, 3) uint8 as delivered, its Camera, mask
        (H, W) bool (distorted geometry, as mask.png).
    others : sequence of (image, camera, mask)
        At least one other view of the same tooth.
    options : mapping
        The method's options (`TwoViewMethod`).
    tooth : int or None
    views : sequence of int or None, optional
        The view numbers of `primary` and `others`, for the info.
    fits_out : list, optional
        Receives the other views' `ViewFit` (their own silhouette fits and undistorted
        segmentations), in the order of `others`.

    Returns
    -------
    result : recon.reconstruction.Reconstruction
        In the primary camera's frame.
    sigma : (n,) float64 or None
        Per output vertex, mm (None for ``shape = "joint"``).
    info : dict
        JSON-serialisable: the reconstruction's info, the views' fits and the motion, ``timings``.

    Raises
    ------
    InputError
        For an unknown option, no other view, a missing SSM or prior, or a prior of another SSM.
    """
    settings = _settings(options)
    if not others:
        raise InputError("two-view needs at least one other view of the same tooth; none was given")
    t0 = time.perf_counter()
    ssm = resolve_ssm(settings.ssm, tooth)
    prior = None
    if settings.shape != "joint":
        prior = load_prior(settings.prior, tooth if tooth is not None else ssm.fdi, mix=settings.prior_mix)
        prior.check(ssm)
    k = prior.n_modes if prior is not None else int(FIT_OPTIONS["n_modes"])
    k = min(k, ssm.n_modes)
    sd = np.sqrt(np.maximum(ssm.variances[:k], 1e-12))
    timings: dict[str, float] = {"ssm_load": time.perf_counter() - t0}
    views = list(views) if views is not None else [None] * (1 + len(others))
    motions = [relative_motion(primary[1], camera) for _, camera, _ in others]

    fits: list[ViewFit] = []
    t = time.perf_counter()
    sibling_recon = {**settings.recon, "inject": False, "subdivide": 0}
    for j, ((image, camera, mask), motion) in enumerate(zip(others, motions), start=1):
        def capture(*, pose, b, mask, K, robust_px, motion=motion, view=views[j]):
            fits.append(ViewFit(pose, np.asarray(b, dtype=np.float64), mask, K, robust_px, motion, view))
            return pose, b

        try:
            reconstruct(image, camera, ssm, method="proposed", options=sibling_recon, oracle_mask=mask,
                        refine=capture)
        except InputError as error:
            raise InputError(f"two-view, the other view{'' if views[j] is None else f' (view {views[j]})'}: "
                             f"{error}") from None
    timings["other_views"] = time.perf_counter() - t
    if fits_out is not None:
        fits_out.extend(fits)
    state: dict[str, Any] = {}
    picked: dict[str, CasePrior] = {}

    def step(*, pose: Similarity, b: np.ndarray, mask: np.ndarray, K: np.ndarray, robust_px: float | None
             ) -> tuple[Similarity, np.ndarray]:
        t = time.perf_counter()
        all_fits = [ViewFit(pose, np.asarray(b, dtype=np.float64), mask, K, robust_px, np.eye(4), views[0]),
                    *fits]
        own = [np.r_[f.b[:k], np.zeros(k - len(f.b[:k]))] / sd for f in all_fits]
        if prior is not None:
            case = picked["case"] = prior.case([features_of(f.b, f.pose.scale, ssm, prior.n_modes)
                                                for f in all_fits])
            predicted = case.predictions
            state["predicted_sigma"] = [p.tolist() for p in predicted]
            state.update(case.info)
            c = predicted[0] if settings.shape == "primary" else np.mean(predicted, axis=0)
        else:
            c = np.mean(own, axis=0)
        mode = {"average": "held", "primary": "held", "posterior": "learned", "joint": "ssm"}[settings.shape]
        tied = settings.poses == "tied"
        # tied: each view's own fit, carried into the primary camera, is a start; keep the better end
        candidates = ([[_rigid(np.linalg.inv(f.motion)).compose(f.pose)] for f in all_fits] if tied
                      else [[f.pose for f in all_fits]])
        cov = picked["case"].covariance if prior is not None else None
        ends = [fit_views(ssm, all_fits, c, tied=tied, starts=start, prior=mode,
                          lambda2=settings.joint_lambda2, prior_cov=cov, prior_weight=settings.prior_weight)
                for start in candidates]
        chosen = int(np.argmin([end[2] for end in ends]))
        poses, b_new, cost = ends[chosen]
        state.update(own_sigma=[o.tolist() for o in own], shape_sigma=(b_new / sd).tolist(),
                     start_costs=[end[2] for end in ends], start_chosen=chosen,
                     other_poses=[p.matrix.tolist() for p in poses[1:]],
                     primary_fit_pose=pose.matrix.tolist(), refit_s=time.perf_counter() - t)
        return poses[0], b_new

    result = reconstruct(primary[0], primary[1], ssm, method="proposed", options=settings.recon,
                         oracle_mask=primary[2], refine=step)
    t = time.perf_counter()
    sigma = None
    if prior is not None:
        sigma = prediction_sigma(ssm, result, picked["case"], sigma_scale=settings.sigma_scale)
    info = result.info()
    info.update(ssm=settings.ssm, prior=settings.prior if prior is not None else None, shape=settings.shape,
                poses=settings.poses, views=views,
                motion_rotation_deg=[_angle_deg(m[:3, :3]) for m in motions],
                motion_translation_mm=[float(np.linalg.norm(m[:3, 3])) for m in motions],
                **{key: value for key, value in state.items() if key != "refit_s"})
    if sigma is not None:
        info["sigma_mean_mm"] = float(sigma.mean())
    info["timings"] = {**timings, **result.timings, "refit": state.get("refit_s", 0.0),
                       "sigma": time.perf_counter() - t}
    return result, sigma, info


@register_method("two-view")
class TwoViewMethod:
    """``two-view`` (module docstring): reads the sample's other views (``sibling_views``).

    Options: ``ssm`` (as the paper's methods), ``prior`` and ``prior_mix`` (as ``learned-prior``; with
    ``prior = "auto"`` the views' mean probability chooses one prior for both), ``shape``
    (`SHAPES`), ``poses`` (`POSES`), ``prior_weight`` (``shape = "posterior"``), ``joint_lambda2``
    (``shape = "joint"``), ``sigma_scale``, ``inject``, and the switches of
    `recon.reconstruction.ReconOptions` except the silhouette fit's (`recon.learned_prior.FIT_OPTIONS`).
    """

    name = "two-view"
    oracle_files: tuple[str, ...] = ()
    sibling_views = True

    def check_options(self, options: Mapping[str, Any], *, tooth: int | None = None) -> None:
        """Refuse unknown switches or values, a missing SSM or prior, or a prior of another SSM.

        Raises
        ------
        InputError
            Naming the option, the SSM or the prior.
        """
        settings = _settings(options)
        ssm = resolve_ssm(settings.ssm, tooth)
        if settings.shape != "joint":
            fdi = tooth if tooth is not None else ssm.fdi
            load_prior(settings.prior, fdi, mix=settings.prior_mix).check(ssm)
        parse_options("proposed", settings.recon)

    def __call__(self, inputs: SampleInputs, out: Path, *, options: Mapping[str, Any]) -> MethodResult:
        """Reconstruct the primary view of `inputs` with its `others`; write `out` (primary camera
        frame, mm) and, except for ``shape = "joint"``, ``<out>.sigma.npy``.

        Raises
        ------
        InputError
            If `inputs` holds no other view (a suite with ``views = [1, 2]`` stages it), or from
            `reconstruct_two_view`.
        """
        if not inputs.others:
            raise InputError(f"{self.name} reads the same sample in another view, but {inputs.sample} holds "
                             "none (expected views/<view>/image.png, camera.json, mask.png; a suite stages "
                             "them when it has views = [1, 2])")
        t0 = time.perf_counter()
        primary = _inputs(inputs)
        others = [_inputs(o) for o in inputs.others]
        load_s = time.perf_counter() - t0
        result, sigma, info = self.reconstruct(primary, others, options, tooth=inputs.tooth,
                                               views=[inputs.view, *(o.view for o in inputs.others)])
        out = Path(out)
        if sigma is not None:
            write_prediction(out, result.mesh, sigma)
        else:
            with atomic_path(out) as tmp:
                tmp.write_bytes(result.mesh.export(file_type="ply", encoding="binary"))
        json.dumps(info)
        return MethodResult(timings={"load": load_s, **info.pop("timings")}, info=info)

    def reconstruct(self, primary: tuple[np.ndarray, Camera, np.ndarray],
                    others: Sequence[tuple[np.ndarray, Camera, np.ndarray]], options: Mapping[str, Any], *,
                    tooth: int | None, views: Sequence[int | None]):
        """(result, sigma, info) of the views: `reconstruct_two_view` (a subclass may run more)."""
        return reconstruct_two_view(primary, others, options, tooth=tooth, views=views)
