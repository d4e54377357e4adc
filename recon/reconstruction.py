"""Single-view occlusal-surface reconstruction: the seed paper's method and its baselines.

Pipeline (`reconstruct`), every stage switchable for ablations (`ReconOptions`):

1. Undistort the image with camera.json (everything after works in the pinhole geometry of K).
2. Segment the target tooth (`recon.segmentation`: classical or SAM from a prompt point, or the oracle
   mask, optionally degraded by N px).
3. Remove highlights (`recon.highlight`) and build the pseudo-height field H
   (`recon.heightfield`: illumination normalisation, valley map, H = d_max tanh(alpha I_norm)).
4. Align the SSM mean to the mask (`recon.align`: IoU grid search, then LM on the distance field).
5. Fit shape and pose to the silhouette: E_proj + lambda2 * E_reg over the first `n_modes` shape
   coefficients and the similarity pose, coarse to fine (few modes first, then more), with
   E_proj = sum over boundary vertices of rho(D(Project(v_i))) (D the signed distance to the mask's
   edge, negative inside) and E_reg = sum_k b_k^2 / var_k. The mask is the VISIBLE crown: where a
   neighbour or the gingiva hides part of it (up to 11% of the silhouette of tooth 26 in the
   default scene), the true outline lies beyond the mask. So rho is the square inside the mask and
   a pseudo-Huber of scale `occlusion_px` beyond it (``occlusion = "robust"``, the default;
   ``"symmetric"``: the square on both sides, as the paper writes it).
6. Subdivide the fitted template (`subdivide` Loop steps, every method, so all outputs have the
   same resolution; the stability weights are subdivided alike). The sjtu SSM's 1500 points are
   0.52 mm apart (mean edge), too coarse for fissures 0.2-0.5 mm wide.
7. Detail injection: for each visible vertex (ray cast from the camera centre), Delta_i = H at its
   projection; top gating g_i = [z_i > z_th and n_i . n_up > cos(theta)] in the template frame
   (z_th the 70th percentile of the template's heights, theta = 45 deg); stability weight w_i from
   the SSM; v_i' = v_i - g_i w_i Delta_i n_i. H is a depth offset (large in fissures), so vertices
   move INTO the surface, along the inward normal. With ``detail = "relative"`` (the default)
   Delta_i is H less its weight-averaged value over the gated vertices: the injection adds relief
   around the fitted surface instead of also lowering the whole occlusal table by mean(H), an
   offset the alignment and shape fit have already settled ("absolute": H as given).

Choices beyond the paper (robust outline, subdivision, relative detail) each ablate by their option
(`ABLATIONS`). Measurements: bench/FINDINGS.md (reconstruction choices).

Reading of E_total. The paper minimises E_total = E_proj + lambda1 E_height + lambda2 E_reg over
(alpha, T). With the injection applied as given, E_height (the agreement of the injected relief with
H) is zero by construction, so the joint minimisation reduces to step 5 followed by step 7; lambda1
is kept as a scale on the injected displacement (1.0: as given).

Methods (registered in `recon.methods`): ``proposed`` (all of the above), ``contour-ssm`` (steps
1-6: the SSM fitted to the silhouette only, reference 7's approach), ``mean-shape`` (steps 1, 2, 4, 6:
the aligned mean). Output: the mesh in the CAMERA frame, mm, plus pose, coefficients and timings.

References
----------
Seed paper, "Surgical tooth segmentation", "Image feature enhancement and height field",
"Image-template alignment and occlusal surface reconstruction", Table 2.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import trimesh
from pydantic import BaseModel, ConfigDict, Field, ValidationError
from scipy.optimize import least_squares

from recon.align import (
    TemplateAlignment,
    align_template,
    bilinear,
    edge_distance,
    mesial_quadrant,
    outline_vertices,
    project,
    render_silhouette,
    spline_sampler,
    undistort_mask,
)
from recon.heightfield import height_field
from recon.highlight import remove_highlights
from recon.memo import Memo, digest
from recon.sam import SamSegmenter, load_segmenter
from recon.segmentation import Segmentation, segment
from recon.ssm.model import SSM
from recon.subdivision import subdivide
from synth.core.camera import Camera
from synth.core.errors import InputError, validation_message
from synth.core.surface import Surface
from synth.core.transform import Similarity

__all__ = ["METHODS", "ABLATIONS", "ReconOptions", "Reconstruction", "parse_options", "segment_view",
           "reconstruct"]

METHODS = ("proposed", "contour-ssm", "mean-shape")


class ReconOptions(BaseModel):
    """Every switch of the reconstruction (the ablations of the seed paper, and more)."""

    model_config = ConfigDict(frozen=True, extra="forbid")
    segmenter: str = Field(default="classical", pattern="^(classical|oracle|sam)$")
    sam_encoder: Path | None = Field(default=None, description="SAM image encoder, ONNX (segmenter sam)")
    sam_decoder: Path | None = Field(default=None, description="SAM prompt decoder, ONNX (segmenter sam)")
    sam_tau: float = Field(default=0.5, gt=0, lt=1, description="SAM mask threshold on sigmoid(logit)")
    degrade_px: int = Field(default=0, ge=-50, le=50, description="dilate (>0) / erode (<0) the mask")
    highlight: str = Field(default="telea", description="highlight-removal method ('none' to skip)")
    illumination: str = Field(default="flatfield", pattern="^(flatfield|none)$")
    stability_weights: bool = True
    top_gating: bool = True
    gating_angle_deg: float = Field(default=45.0, gt=0, le=90)
    z_th_percentile: float = Field(default=70.0, ge=0, lt=100)
    d_max_mm: float = Field(default=0.60, gt=0)
    alpha: float = Field(default=1.5, gt=0)
    lambda1: float = Field(default=1.00, ge=0, description="scale of the injected displacement")
    lambda2: float = Field(default=0.08, ge=0, description="shape regularisation weight")
    n_modes: int = Field(default=10, ge=0)
    occlusion: str = Field(default="robust", pattern="^(robust|symmetric)$",
                           description="'robust': template outline beyond the mask (where neighbours "
                           "or gingiva hide the crown) costs a pseudo-Huber of scale occlusion_px; "
                           "'symmetric': squared distance on both sides")
    occlusion_px: float = Field(default=2.0, gt=0, description="pseudo-Huber scale, px")
    outline_sampler: str = Field(default="cubic", pattern="^(cubic|bilinear)$",
                                 description="how the shape fit samples the mask's signed edge distance: "
                                 "'cubic' (a C2 spline, recon.align.spline_sampler), 'bilinear' (piecewise "
                                 "linear: the fit's path then turns on float rounding, and a 1e-9 rad change "
                                 "of its start moved the fitted surface by up to 0.57 mm)")
    fit_shape: bool = True
    inject: bool = True
    subdivide: int = Field(default=2, ge=0, le=3, description="Loop subdivisions of the fitted template "
                           "before the injection (every method, so outputs stay comparable)")
    orientation_prior: str = Field(default="quadrant", pattern="^(quadrant|none)$",
                                   description="'quadrant': the alignment searches rolls within 90 deg of "
                                   "the image direction mesial is known to point to, rounded to one of "
                                   "four (recon.align.mesial_quadrant; the paper's fixed stage frame); "
                                   "'none': the full circle (a molar can land a half turn off)")
    detail: str = Field(default="relative", pattern="^(absolute|relative)$",
                        description="'absolute': Delta = H as given; 'relative': H less its weighted "
                        "mean over the gated vertices (detail only, no net offset)")


_METHOD_DEFAULTS = {"proposed": {}, "contour-ssm": {"inject": False},
                    "mean-shape": {"inject": False, "fit_shape": False}}
_SWITCHES = {"no_illumination": ("illumination", "none"), "no_highlight_removal": ("highlight", "none"),
             "no_stability": ("stability_weights", False), "no_gating": ("top_gating", False)}
#: Named one-at-a-time ablations (the switch ``ablate = NAME``), the paper's Figure 13 and its weaker
#: segmentations (UNet-ASPP stood in for by an eroded or dilated oracle mask).
ABLATIONS: dict[str, dict[str, Any]] = {
    "none": {}, "no_illumination": {"illumination": "none"}, "no_stability": {"stability_weights": False},
    "no_gating": {"top_gating": False}, "no_highlight_removal": {"highlight": "none"},
    "classical_segmenter": {"segmenter": "classical"}, "eroded_6px": {"degrade_px": -6},
    "dilated_6px": {"degrade_px": 6},
    # the choices beyond the paper, one at a time
    "symmetric_outline": {"occlusion": "symmetric"}, "no_subdivision": {"subdivide": 0},
    "absolute_detail": {"detail": "absolute"}, "no_orientation_prior": {"orientation_prior": "none"},
}


def parse_options(method: str, options: dict[str, Any] | None = None) -> ReconOptions:
    """The options of `method` with a case's switches applied.

    Switches: any `ReconOptions` field by name, plus the ablation shorthands ``no_illumination``,
    ``no_highlight_removal``, ``no_stability``, ``no_gating`` (true to switch that stage off), and
    ``ablate = NAME`` for one named ablation of `ABLATIONS` (a suite lists several to get one case
    each). The ablation is applied last, over the other switches, whatever their order: a suite's
    common ``segmenter = "oracle"`` must not undo ``ablate = "classical_segmenter"``.

    Raises
    ------
    InputError
        For an unknown method or switch, or a value out of range (naming the field).
    """
    if method not in METHODS:
        raise InputError(f"method {method!r} not known; expected one of {list(METHODS)}")
    values: dict[str, Any] = dict(_METHOD_DEFAULTS[method])
    ablation: dict[str, Any] = {}
    for key, value in (options or {}).items():
        if key == "ablate":
            if value not in ABLATIONS:
                raise InputError(f"{method} option ablate: {value!r} is not an ablation; expected one of "
                                 f"{sorted(ABLATIONS)}")
            ablation = ABLATIONS[value]
        elif key in _SWITCHES:
            if value:
                name, off = _SWITCHES[key]
                values[name] = off
        else:
            values[key] = value
    values.update(ablation)
    try:
        return _check_sam(method, ReconOptions(**values))
    except ValidationError as error:
        allowed = sorted(ReconOptions.model_fields) + sorted(_SWITCHES) + ["ablate"]
        raise InputError(validation_message(error.errors(), f"{method} option", unknown_hint=lambda loc: (
            f"; switches are {allowed}"))) from None


def _check_sam(method: str, opts: ReconOptions) -> ReconOptions:
    missing = [name for name in ("sam_encoder", "sam_decoder") if getattr(opts, name) is None]
    if opts.segmenter == "sam" and missing:
        raise InputError(f"{method} option segmenter='sam' needs {' and '.join(missing)}: the ONNX "
                         "files of SAM's image encoder and prompt decoder (toothbench reconstruct "
                         "--sam-encoder FILE --sam-decoder FILE; README.md, 'Segment Anything')")
    return opts


@dataclass
class Reconstruction:
    """A reconstructed occlusal surface and what produced it.

    Attributes
    ----------
    mesh : trimesh.Trimesh
        The surface in the CAMERA frame, mm.
    pose : Similarity
        Template-to-camera similarity.
    coefficients : (k,) float64
        Shape coefficients b (mm units of the modes).
    mask : (H, W) bool
        The segmentation used (undistorted geometry).
    iou : float
        Silhouette IoU of the final shape and pose.
    n_injected : int
        Vertices displaced by the height field.
    timings : dict of str to float
    options : ReconOptions
    """

    mesh: trimesh.Trimesh
    pose: Similarity
    coefficients: np.ndarray
    mask: np.ndarray
    iou: float
    n_injected: int
    timings: dict[str, float] = field(default_factory=dict)
    options: ReconOptions | None = None
    height_mm: np.ndarray | None = field(default=None, repr=False)

    def info(self) -> dict[str, Any]:
        """JSON-serialisable summary (pose, coefficients, timings, options)."""
        return {"pose": self.pose.matrix.tolist(), "scale": self.pose.scale,
                "coefficients": self.coefficients.tolist(), "iou": self.iou,
                "n_injected": self.n_injected, "timings": self.timings,
                "options": self.options.model_dump(mode="json") if self.options else None}


def _outline_residuals(signed: np.ndarray, *, robust_px: float | None) -> np.ndarray:
    """Residuals of the outline term from signed edge distances (negative inside the mask), px.

    Inside the mask the residual is the distance itself (the template is too small there). Beyond
    the mask it is sqrt(rho) of the pseudo-Huber rho(s) = 2 c^2 (sqrt(1 + (s/c)^2) - 1) with
    c = `robust_px`: equal to s to second order near the edge, growing like sqrt(s) far out, so
    outline vertices hidden behind a neighbour or the gingiva (the mask is the VISIBLE crown, so
    the template may only overshoot it) pull weakly instead of shrinking the shape.
    """
    if robust_px is None:
        return signed
    c = robust_px
    out = np.sqrt(2 * c * c * (np.sqrt(1 + (np.maximum(signed, 0) / c) ** 2) - 1))
    return np.where(signed > 0, out, signed)


#: How many silhouette fits `_fit_shape` keeps in a process (`recon.memo`).
FIT_MEMO_SIZE = 8
_FIT_MEMO = Memo(FIT_MEMO_SIZE)


def _fit_shape(ssm: SSM, pose: Similarity, mask: np.ndarray, K: np.ndarray, *, n_modes: int, lambda2: float,
               robust_px: float | None = None, rounds: int = 3, scale: float | None = None,
               depth_mm: float | None = None, sampler: str = "cubic") -> tuple[Similarity, np.ndarray]:
    """Coarse-to-fine fit of pose and the first modes to the silhouette (step 5).

    `sampler` samples the signed edge distance at the projected outline vertices: 'cubic'
    (`recon.align.spline_sampler`) or 'bilinear' (`ReconstructionOptions.outline_sampler`).

    `scale` and `depth_mm` (both None by default: free) hold the pose's scale, and the camera z of
    the fitted shape's vertex centroid (mm), at the given values throughout, the start included:
    the one-view scale/depth ambiguity taken away (bench/fit_causes.py).

    A fit of the same inputs among the last `FIT_MEMO_SIZE` of this process is not run again
    (`recon.memo`: `proposed` and `contour-ssm` fit the same modes to the same mask); each call
    gets its own copy.
    """
    mask = np.asarray(mask) > 0
    k_all = min(n_modes, ssm.n_modes)
    key = digest(ssm.mean, ssm.faces, ssm.modes[:, :k_all], ssm.variances[:k_all], np.packbits(mask),
                 np.asarray(mask.shape), np.asarray(K, dtype=np.float64),
                 np.asarray(pose.rotation, np.float64), np.asarray(pose.translation, np.float64),
                 options=(float(pose.scale), n_modes, lambda2, robust_px, rounds, scale, depth_mm, sampler))
    found = _FIT_MEMO.get(key)
    if found is None:
        found = _fit_shape_once(ssm, pose, mask, K, n_modes=n_modes, lambda2=lambda2, robust_px=robust_px,
                                rounds=rounds, scale=scale, depth_mm=depth_mm, sampler=sampler)
        _FIT_MEMO.put(key, found)
    fitted, b = found
    return Similarity(fitted.scale, fitted.rotation.copy(), fitted.translation.copy()), b.copy()


def _fit_shape_once(ssm: SSM, pose: Similarity, mask: np.ndarray, K: np.ndarray, *, n_modes: int,
                    lambda2: float, robust_px: float | None, rounds: int, scale: float | None,
                    depth_mm: float | None, sampler: str) -> tuple[Similarity, np.ndarray]:
    """`_fit_shape` without the memo."""
    distance = np.where(mask, -1.0, 1.0).astype(np.float32) * edge_distance(mask)
    if sampler == "cubic":
        sample = spline_sampler(distance)
    elif sampler == "bilinear":
        def sample(px: np.ndarray) -> np.ndarray:
            return bilinear(distance, px)
    else:
        raise InputError(f"outline sampler {sampler!r}: expected 'cubic' or 'bilinear'")
    b = np.zeros(0)
    faces = ssm.faces
    k_all = min(n_modes, ssm.n_modes)
    centroid_basis = ssm.modes[:, :k_all].reshape(-1, 3, k_all).mean(axis=0)  # (3, k): centroid per b

    def held(p: Similarity, coef: np.ndarray) -> Similarity:
        if scale is None and depth_mm is None:
            return p
        if scale is not None:
            p = Similarity(float(scale), p.rotation, p.translation)
        if depth_mm is not None:
            centre = p.apply((ssm.mean.mean(axis=0) + centroid_basis[:, :len(coef)] @ coef)[None])[0]
            p = Similarity(p.scale, p.rotation, p.translation + np.array([0.0, 0.0, depth_mm - centre[2]]))
        return p

    pose = held(pose, b)
    schedule = sorted({min(n_modes, k) for k in (min(3, n_modes), n_modes)})
    for k in schedule:
        b = np.r_[b, np.zeros(k - len(b))]
        sd = np.sqrt(np.maximum(ssm.variances[:k], 1e-12))
        for _ in range(rounds):
            vertices = ssm.shape(b) if k else ssm.mean
            ids = outline_vertices(trimesh.Trimesh(vertices, faces, process=False), K, pose, mask.shape)
            if len(ids) < 10:
                break
            start = pose
            basis = ssm.modes[:, :k].reshape(-1, 3, k)[ids]  # (m, 3, k)
            mean_ids = ssm.mean[ids]
            m = len(ids)

            def residuals(x: np.ndarray) -> np.ndarray:
                coef = x[7:]
                p = held(start.perturbed(x[:7]), coef)
                pts = mean_ids + (basis @ coef if k else 0.0)
                cam = p.apply(pts)
                d = _outline_residuals(sample(project(cam, K)), robust_px=robust_px) \
                    if (cam[:, 2] > 1e-6).all() else np.full(m, 1e3)
                return np.concatenate([d / np.sqrt(m), np.sqrt(lambda2) * coef / sd,
                                       [np.log(p.scale) / 0.05]])

            x0 = np.r_[np.zeros(7), b]
            fit = least_squares(residuals, x0, method="trf",
                                x_scale=np.r_[[0.01] * 3, [0.1] * 3, [0.01], sd])
            x = fit.x
            b = x[7:]
            pose = held(start.perturbed(x[:7]), b)
    return pose, b


def _subdivide(vertices: np.ndarray, values: np.ndarray, faces: np.ndarray
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One Loop subdivision of a mesh carrying a per-vertex scalar (the stability weights).

    Loop's weights depend on the connectivity alone, so the scalar is subdivided as a coordinate.
    """
    fine, fine_faces = subdivide(np.c_[vertices, values], faces)  # recon.subdivision: kept per template
    return fine[:, :3], fine[:, 3], fine_faces


def _visible(mesh_cam: trimesh.Trimesh) -> np.ndarray:
    """(n,) bool: vertices the camera at the origin sees (the first hit along their ray is them)."""
    v = np.asarray(mesh_cam.vertices, dtype=np.float64)
    dist = np.linalg.norm(v, axis=1)
    hit = Surface(v, mesh_cam.faces).cast(np.zeros_like(v), v / dist[:, None])
    return hit >= dist - 1e-3 * np.maximum(dist, 1.0)


def _load_sam(method: str, opts: ReconOptions) -> SamSegmenter | None:
    if opts.segmenter != "sam":
        return None
    _check_sam(method, opts)
    return load_segmenter(opts.sam_encoder, opts.sam_decoder)


def segment_view(image: np.ndarray, camera: Camera, opts: ReconOptions, *,
                 oracle_mask: np.ndarray | None = None, prompt: tuple[float, float] | None = None,
                 sam: SamSegmenter | None = None) -> tuple[np.ndarray, Segmentation]:
    """Step 1 of `reconstruct`: undistort `image` and segment the tooth in it (`opts.segmenter`).

    Parameters
    ----------
    image : (H, W, 3) uint8
        As the camera delivers it, the size of camera.json.
    camera : Camera
    opts : ReconOptions
    oracle_mask : (H, W) bool, optional
        The dataset's mask.png (distorted geometry).
    prompt : (x, y), optional
        A point inside the crown in the distorted image, px.
    sam : SamSegmenter, optional
        The loaded SAM model; loaded from `opts` when the segmenter is 'sam' and none is given.

    Returns
    -------
    pinhole : (H, W, 3) uint8
        The undistorted image (pinhole geometry of camera.K).
    segmentation : recon.segmentation.Segmentation
        Its mask in the same geometry.

    Raises
    ------
    InputError
        If the image does not match camera.json, or the segmentation holds fewer than 50 pixels.
    """
    if sam is None:
        sam = _load_sam("segment_view", opts)
    image = np.asarray(image)
    if image.shape[:2] != (camera.height, camera.width) or image.ndim != 3:
        raise InputError(f"image is {image.shape}, expected ({camera.height}, {camera.width}, 3) to "
                         "match camera.json width/height")
    K = camera.K
    pinhole = cv2.undistort(image, K, camera.dist)
    pin_mask = undistort_mask(oracle_mask, camera) if oracle_mask is not None else None
    pin_prompt = None
    if prompt is not None:
        und = camera.undistort_pixels(np.array([prompt], dtype=np.float64))[0]
        pin_prompt = (float(und[0] * K[0, 0] + K[0, 2]), float(und[1] * K[1, 1] + K[1, 2]))
    seg = segment(pinhole, method=opts.segmenter, prompt=pin_prompt, oracle_mask=pin_mask,
                  degrade_px=opts.degrade_px, sam=sam, sam_tau=opts.sam_tau)
    if seg.mask.sum() < 50:
        raise InputError(f"the segmentation holds {int(seg.mask.sum())} pixels: no tooth to reconstruct")
    return pinhole, seg


def reconstruct(image: np.ndarray, camera: Camera, ssm: SSM, *, method: str = "proposed",
                options: ReconOptions | dict[str, Any] | None = None,
                oracle_mask: np.ndarray | None = None,
                prompt: tuple[float, float] | None = None,
                refine: Callable[..., tuple[Similarity, np.ndarray]] | None = None,
                align: Callable[..., TemplateAlignment] | None = None) -> Reconstruction:
    """Reconstruct the target tooth's occlusal surface from one image.

    Parameters
    ----------
    image : (H, W, 3) uint8
        RGB as the camera delivers it (lens-distorted), the size of camera.json.
    camera : Camera
    ssm : SSM
        Statistical shape model of the tooth type (its mean is the template), mm, +Z occlusal.
    method : {'proposed', 'contour-ssm', 'mean-shape'}
    options : ReconOptions or dict, optional
        Switches (see `parse_options`).
    oracle_mask : (H, W) bool, optional
        The dataset's mask.png (distorted geometry): required by the oracle segmenter, and the
        default source of the prompt point (its centroid) for benchmarks.
    prompt : (x, y), optional
        A point inside the crown in the distorted image, px.
    refine : callable, optional
        Called after step 5 as ``refine(pose=, b=, mask=, K=, robust_px=)`` (the fitted pose and
        coefficients, the undistorted mask, K, the outline term's pseudo-Huber scale or None) and
        returning the (pose, b) the later steps use: the hook of methods beyond the paper
        (`recon.learned_prior`). None for the paper's methods.
    align : callable, optional
        Called in place of step 4's `recon.align.align_template` as ``align(template=, mask=, K=,
        mesial_prior=, image=)`` (the undistorted mask and image) and returning the
        `TemplateAlignment` the fit starts from: the other hook of methods beyond the paper
        (`recon.learned_prior`'s ``align = "shading"``). None for the paper's methods.

    Returns
    -------
    Reconstruction

    Raises
    ------
    InputError
        On inputs that do not match camera.json, an unknown method or switch, an empty mask, or
        (segmenter 'sam') missing or unusable SAM files.
    ImportError
        For segmenter 'sam' without onnxruntime (the ``sam`` extra).
    """
    opts = options if isinstance(options, ReconOptions) else parse_options(method, options)
    sam = _load_sam(method, opts)
    timings: dict[str, float] = {}
    t = time.perf_counter()
    K = camera.K
    pinhole, seg = segment_view(image, camera, opts, oracle_mask=oracle_mask, prompt=prompt, sam=sam)
    mask = seg.mask
    timings["segment"] = time.perf_counter() - t

    t = time.perf_counter()
    template = ssm.mesh()
    prior = mesial_quadrant(camera.T_cam_world) if opts.orientation_prior == "quadrant" else None
    if align is None:
        alignment = align_template(template, mask, K, mesial_prior=prior)
    else:
        alignment = align(template=template, mask=mask, K=K, mesial_prior=prior, image=pinhole)
    pose = alignment.pose
    timings["align"] = time.perf_counter() - t

    t = time.perf_counter()
    b = np.zeros(0)
    if opts.fit_shape and opts.n_modes > 0:
        pose, b = _fit_shape(ssm, pose, mask, K, n_modes=min(opts.n_modes, ssm.n_modes),
                             lambda2=opts.lambda2,
                             robust_px=opts.occlusion_px if opts.occlusion == "robust" else None,
                             sampler=opts.outline_sampler)
    if refine is not None:
        pose, b = refine(pose=pose, b=b, mask=mask, K=K,
                         robust_px=opts.occlusion_px if opts.occlusion == "robust" else None)
        b = np.asarray(b, dtype=np.float64)
    vertices = ssm.shape(b) if len(b) else ssm.mean.copy()
    faces = ssm.faces
    stability = ssm.weights
    for _ in range(opts.subdivide):
        vertices, stability, faces = _subdivide(vertices, stability, faces)
    timings["fit"] = time.perf_counter() - t

    n_injected = 0
    height = None
    if opts.inject:
        t = time.perf_counter()
        clean = remove_highlights(pinhole, mask, method=opts.highlight).image
        hf = height_field(clean, mask, d_max_mm=opts.d_max_mm, alpha=opts.alpha,
                          illumination=opts.illumination)
        height = hf.height_mm
        mesh = trimesh.Trimesh(vertices, faces, process=False)
        normals = np.asarray(mesh.vertex_normals)
        cam_mesh = trimesh.Trimesh(pose.apply(vertices), faces, process=False)
        visible = _visible(cam_mesh)
        px = project(np.asarray(cam_mesh.vertices), K)
        inside = (px[:, 0] >= 0) & (px[:, 1] >= 0) & (px[:, 0] < mask.shape[1] - 1) & \
            (px[:, 1] < mask.shape[0] - 1)
        delta = np.zeros(len(vertices))
        delta[inside] = bilinear(height, px[inside])
        gate = visible & inside
        if opts.top_gating:
            z_th = float(np.percentile(vertices[:, 2], opts.z_th_percentile))
            gate &= (vertices[:, 2] > z_th) & (normals[:, 2] > np.cos(np.radians(opts.gating_angle_deg)))
        w = stability if opts.stability_weights else np.ones(len(vertices))
        if opts.detail == "relative" and gate.any():
            delta = delta - np.average(delta[gate], weights=np.maximum(w[gate], 1e-12))
        # delta is in mm of the real tooth; the template is in the pose's units (scale s)
        step = opts.lambda1 * gate * w * delta / max(pose.scale, 1e-9)
        vertices = vertices - step[:, None] * normals
        n_injected = int(np.count_nonzero(step != 0))
        timings["inject"] = time.perf_counter() - t

    final = trimesh.Trimesh(pose.apply(vertices), faces, process=False)
    silhouette = render_silhouette(vertices, faces, K, pose, mask.shape)
    iou = float((silhouette & mask).sum() / max((silhouette | mask).sum(), 1))
    return Reconstruction(final, pose, np.asarray(b, dtype=np.float64), mask, iou, n_injected, timings,
                          opts, height)
