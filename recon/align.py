"""Image-template alignment: the pose of a 3D template whose projected silhouette best covers the
tooth mask (the seed paper's "Image-template alignment", first stage).

1. Undistort the mask with `camera.json` (`undistort_mask`): everything after works with the
   pinhole K.
2. Multi-scale grid search: rotations that turn the template's occlusal side (+Z) towards the camera
   within `max_tilt_deg` (tilt and its azimuth, and the roll about the viewing ray, on a coarse
   grid), each placed so that its projection has the mask's centroid and area (which fixes the
   translation for a given scale); the IoU of the rasterised silhouette with the mask, on a reduced
   image, ranks them; the best few are refined on a grid of half the step. A molar's occlusal
   outline is nearly the same under a half turn about the tooth axis, so the IoU cannot tell mesial
   from distal: measured on the nightly suite's 18 cases, the unrestricted search placed the crown
   147-161 degrees off in 15. The seed paper works in one coordinate system fixed by the stage
   ("Experimental setup": fixed camera-to-stage extrinsics), so the orientation is known coarsely;
   `mesial_prior` carries that knowledge: the roll is searched only within `prior_window_deg` of
   the image direction the tooth's mesial axis (+Y) is known to point to.
3. Gauss-Newton (Levenberg-Marquardt, `scipy.optimize.least_squares`) on
   E_align = sum_i D(Project(v_i))^2 over the template's boundary vertices V_edge (vertices on
   edges between front- and back-facing faces that project onto the silhouette's outline), D the
   Euclidean distance to the mask's edge, over rotation, translation and scale; a weak prior keeps
   log(scale) near 0, since scale and depth are nearly interchangeable in one calibrated view.

The alignment is a pure function of the template, the mask, K and the options, and the costliest
step a method shares: the paper's method and both of its baselines align the same SSM mean to the
same mask. The last `MEMO_SIZE` alignments are therefore kept in the process, keyed by a digest of
every input (`recon.memo`), so a suite's methods on one sample align it once; each call returns
its own copy.

References
----------
Seed paper, "Image-template alignment and occlusal surface reconstruction" (E_align, IoU grid search).
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import cv2
import numpy as np
import trimesh
from scipy import ndimage
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation

from recon.memo import Memo, digest
from synth.core.camera import Camera
from synth.core.errors import InputError
from synth.core.transform import Similarity

__all__ = ["TemplateAlignment", "undistort_mask", "project", "render_silhouette",
           "boundary_vertices", "outline_vertices", "bilinear", "spline_sampler", "edge_distance",
           "align_template", "align_candidates", "mesial_quadrant"]


@dataclass(frozen=True)
class TemplateAlignment:
    """The pose found and how well its silhouette matches the mask.

    Attributes
    ----------
    pose : Similarity
    iou : float
        Silhouette IoU at the final pose (full resolution, undistorted geometry).
    grid_iou : float
        Best IoU of the grid search.
    boundary_rms_px : float
        RMS of D over the boundary vertices at the final pose.
    n_grid : int
        Poses evaluated by the grid search.
    history : list of float
        IoU after each refinement round.
    """

    pose: Similarity
    iou: float
    grid_iou: float
    boundary_rms_px: float
    n_grid: int
    history: list[float] = field(default_factory=list)


def undistort_mask(mask: np.ndarray, camera: Camera) -> np.ndarray:
    """The mask resampled into the pinhole geometry of `camera.K` (nearest neighbour).

    Raises
    ------
    InputError
        If the mask's shape differs from the camera's image size.
    """
    mask = np.asarray(mask) > 0
    if mask.shape != (camera.height, camera.width):
        raise InputError(f"mask is {mask.shape}, expected ({camera.height}, {camera.width}) to match "
                         "camera.json width/height")
    map_x, map_y = cv2.initUndistortRectifyMap(camera.K, camera.dist, None, camera.K,
                                               (camera.width, camera.height), cv2.CV_32FC1)
    return cv2.remap(mask.astype(np.uint8), map_x, map_y, cv2.INTER_NEAREST) > 0


def project(points_cam: np.ndarray, K: np.ndarray) -> np.ndarray:
    """(n, 3) camera-frame points -> (n, 2) pixels through the pinhole K."""
    z = points_cam[:, 2:3]
    return (points_cam[:, :2] / z) * np.array([K[0, 0], K[1, 1]]) + K[:2, 2]


def render_silhouette(vertices: np.ndarray, faces: np.ndarray, K: np.ndarray, pose: Similarity,
                      shape: tuple[int, int], *, scale: float = 1.0) -> np.ndarray:
    """Rasterise the template's silhouette (every triangle in front of the camera) at `pose`.

    Parameters
    ----------
    vertices : (n, 3)
    faces : (f, 3)
    K : (3, 3)
    pose : Similarity
    shape : (H, W) of the full image
    scale : float
        Raster at this fraction of the full resolution (the grid search uses < 1).

    Returns
    -------
    (round(H*scale), round(W*scale)) bool
    """
    cam = pose.apply(vertices)
    h, w = int(round(shape[0] * scale)), int(round(shape[1] * scale))
    out = np.zeros((h, w), np.uint8)
    if (cam[:, 2] <= 1e-6).any():
        return out.astype(bool)
    px = project(cam, K)
    tri = px[faces]
    cross = ((tri[:, 1, 0] - tri[:, 0, 0]) * (tri[:, 2, 1] - tri[:, 0, 1])
             - (tri[:, 1, 1] - tri[:, 0, 1]) * (tri[:, 2, 0] - tri[:, 0, 0]))
    # fillPoly combines its polygons by the even-odd rule, so overlapping triangles would cancel:
    # draw one side only (the silhouette of a closed surface is covered by its front faces, and
    # equally by its back faces) and fill the holes that folds of that side leave
    side = cross < 0 if np.count_nonzero(cross < 0) >= np.count_nonzero(cross > 0) else cross > 0
    pts = np.round(((tri[side] + 0.5) * scale - 0.5) * 16).astype(np.int32)
    cv2.fillPoly(out, list(pts), 1, lineType=cv2.LINE_8, shift=4)
    x, y, bw, bh = cv2.boundingRect(out)
    if bw and bh:  # fill holes in the silhouette's bounding box only: a few % of the image
        box = out[y:y + bh, x:x + bw]
        out[y:y + bh, x:x + bw] = ndimage.binary_fill_holes(box)
    return out.astype(bool)


def bilinear(image: np.ndarray, px: np.ndarray) -> np.ndarray:
    """Bilinear samples of a (H, W) map at (n, 2) pixel positions (clamped to the image).

    Returns
    -------
    (n,) float64
    """
    h, w = image.shape
    x = np.clip(px[:, 0], 0, w - 1.001)
    y = np.clip(px[:, 1], 0, h - 1.001)
    x0, y0 = np.floor(x).astype(int), np.floor(y).astype(int)
    fx, fy = x - x0, y - y0
    return ((1 - fx) * (1 - fy) * image[y0, x0] + fx * (1 - fy) * image[y0, x0 + 1]
            + (1 - fx) * fy * image[y0 + 1, x0] + fx * fy * image[y0 + 1, x0 + 1])


def spline_sampler(image: np.ndarray):
    """A C2 sampler of a (H, W) map: its cubic B-spline interpolant (scipy.ndimage, prefiltered
    once), evaluated at (n, 2) pixel positions clamped as `bilinear` clamps them.

    Bilinear samples are piecewise linear: their gradient jumps at every pixel edge, and an
    optimiser with finite-difference Jacobians that crosses such kinks follows a path that float
    rounding alone can change. The spline's gradient is continuous.

    Returns
    -------
    callable
        ``sample(px) -> (n,) float64``.
    """
    h, w = image.shape
    coefficients = ndimage.spline_filter(np.asarray(image, dtype=np.float64), order=3, mode="nearest")

    def sample(px: np.ndarray) -> np.ndarray:
        x = np.clip(px[:, 0], 0, w - 1.001)
        y = np.clip(px[:, 1], 0, h - 1.001)
        return ndimage.map_coordinates(coefficients, [y, x], order=3, mode="nearest", prefilter=False)

    return sample


def edge_distance(mask: np.ndarray) -> np.ndarray:
    """(H, W) float32 Euclidean distance of every pixel to the mask's edge pixels: the D of E_align."""
    edge = mask ^ cv2.erode(mask.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)
    return cv2.distanceTransform((~edge).astype(np.uint8), cv2.DIST_L2, 5)


def outline_vertices(mesh: trimesh.Trimesh, K: np.ndarray, pose: Similarity,
                     shape: tuple[int, int]) -> np.ndarray:
    """V_edge: boundary vertices (`boundary_vertices`) that project onto the silhouette's outline
    (within a pixel), i.e. the visible contour the mask's edge should meet.

    Returns
    -------
    (k,) int
    """
    vertices = np.asarray(mesh.vertices)
    sil = render_silhouette(vertices, mesh.faces, K, pose, shape)
    outline = sil ^ cv2.erode(sil.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)
    near = cv2.dilate(outline.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)
    ids = boundary_vertices(mesh, pose)
    px = project(pose.apply(vertices[ids]), K)
    inside = (px[:, 0] >= 0) & (px[:, 1] >= 0) & (px[:, 0] < shape[1] - 1) & (px[:, 1] < shape[0] - 1)
    ids, px = ids[inside], px[inside]
    return ids[near[np.round(px[:, 1]).astype(int), np.round(px[:, 0]).astype(int)]]


def _iou(a: np.ndarray, b: np.ndarray) -> float:
    union = np.count_nonzero(a | b)
    return np.count_nonzero(a & b) / union if union else 0.0


def boundary_vertices(mesh: trimesh.Trimesh, pose: Similarity) -> np.ndarray:
    """Vertices on contour generators at `pose`: edges between a front- and a back-facing face.

    Returns
    -------
    (k,) int
    """
    cam = pose.apply(mesh.vertices)
    tri = cam[mesh.faces]
    normals = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    facing = np.einsum("ij,ij->i", normals, tri.mean(axis=1)) < 0
    pairs = mesh.face_adjacency
    edges = mesh.face_adjacency_edges[facing[pairs[:, 0]] != facing[pairs[:, 1]]]
    open_edges = mesh.edges[trimesh.grouping.group_rows(mesh.edges_sorted, require_count=1)]
    return np.unique(np.concatenate([edges.ravel(), open_edges.ravel()]))


def _look_rotations(max_tilt_deg: float, tilt_step_deg: float, roll_step_deg: float) -> list[np.ndarray]:
    """Rotations taking the template's +Z towards the camera (camera -z), tilted and rolled."""
    base = np.diag([1.0, -1.0, -1.0])  # template +Z -> camera -z (facing the camera), proper rotation
    out = []
    tilts = np.arange(0.0, max_tilt_deg + 1e-9, tilt_step_deg)
    for tilt in tilts:
        azimuths = [0.0] if tilt == 0 else np.arange(0.0, 360.0, max(roll_step_deg, 360.0 / max(
            1, round(360 * np.sin(np.radians(tilt)) / tilt_step_deg))))
        for azimuth in azimuths:
            tilt_rot = Rotation.from_rotvec(np.radians(tilt) * np.array(
                [np.cos(np.radians(azimuth)), np.sin(np.radians(azimuth)), 0.0]))
            for roll in np.arange(0.0, 360.0, roll_step_deg):
                roll_rot = Rotation.from_rotvec([0, 0, np.radians(roll)])
                out.append((roll_rot * tilt_rot).as_matrix() @ base)
    return out


def _within_prior(rotations: list[np.ndarray], mesial_prior: np.ndarray,
                  window_deg: float) -> list[np.ndarray]:
    """The rotations whose template +Y axis, seen in the image (its camera x, y components), lies
    within `window_deg` of `mesial_prior`; an axis nearly along the viewing ray is kept."""
    prior = np.asarray(mesial_prior, dtype=np.float64)
    prior = prior / np.linalg.norm(prior)
    cos_window = np.cos(np.radians(window_deg))
    kept = []
    for rotation in rotations:
        seen = rotation[:2, 1]  # camera x, y of the template's +Y axis
        length = float(np.linalg.norm(seen))
        if length < 0.2 or float(seen @ prior) / length >= cos_window:
            kept.append(rotation)
    return kept


def mesial_quadrant(T_cam_world: np.ndarray) -> np.ndarray:
    """The image direction of a tooth's mesial axis (+Y of its frame) for a camera at
    `T_cam_world`, rounded to the nearest of right, down, left, up: the coarse orientation a setup
    knows (which way mesial points in the endoscope image), not the pose.

    Returns
    -------
    (2,) float64
        A unit vector along image x or y.
    """
    seen = np.asarray(T_cam_world, dtype=np.float64)[:2, 1]
    angle = np.arctan2(seen[1], seen[0])
    quarter = np.round(angle / (np.pi / 2)) * (np.pi / 2)
    return np.round(np.array([np.cos(quarter), np.sin(quarter)]), 12)


def _projected_area(vertices: np.ndarray, faces: np.ndarray, K: np.ndarray, pose: Similarity) -> float:
    """Area in px of the template's silhouette: the summed projected area of its front-facing
    triangles (exact for a closed surface without self-occlusion, and free of raster effects)."""
    px = project(pose.apply(vertices), K)[faces]
    cross = ((px[:, 1, 0] - px[:, 0, 0]) * (px[:, 2, 1] - px[:, 0, 1])
             - (px[:, 1, 1] - px[:, 0, 1]) * (px[:, 2, 0] - px[:, 0, 0]))
    # image y points down, so a triangle wound anticlockwise in 3D appears clockwise: front faces < 0
    front = cross < 0
    area = 0.5 * float(-cross[front].sum())
    back = 0.5 * float(cross[~front].sum())
    return max(area, back)  # whichever way the mesh is wound


def _place(vertices: np.ndarray, rotation: np.ndarray, scale: float, K: np.ndarray, centroid: np.ndarray,
           area: float, faces: np.ndarray, depth0: float) -> Similarity:
    """Translate the rotated template so its projection has the mask's centroid and area."""
    ray = np.linalg.solve(K, np.array([centroid[0], centroid[1], 1.0]))
    centre = scale * rotation @ vertices.mean(axis=0)
    projected = _projected_area(vertices, faces, K, Similarity(scale, rotation, ray * depth0 - centre))
    depth = depth0 * np.sqrt(max(projected, 1e-9) / area)
    return Similarity(scale, rotation, ray * depth - centre)


def _coarse(template: trimesh.Trimesh, n_faces: int) -> tuple[np.ndarray, np.ndarray]:
    """The template decimated for the grid search (quadric decimation, Open3D)."""
    if len(template.faces) <= n_faces:
        return np.asarray(template.vertices, float), np.asarray(template.faces)
    import open3d as o3d

    mesh = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(np.array(template.vertices, float)),
                                     o3d.utility.Vector3iVector(np.array(template.faces, np.int32)))
    small = mesh.simplify_quadric_decimation(target_number_of_triangles=int(n_faces))
    return np.asarray(small.vertices, float), np.asarray(small.triangles)


def align_template(template: trimesh.Trimesh, mask: np.ndarray, K: np.ndarray, *,
                   max_tilt_deg: float = 60.0, tilt_step_deg: float = 15.0, roll_step_deg: float = 15.0,
                   raster_scale: float = 0.25, n_refine: int = 4, scale_prior_sigma: float = 0.05,
                   rounds: int = 3, grid_faces: int = 1500, mesial_prior: np.ndarray | None = None,
                   prior_window_deg: float = 90.0) -> TemplateAlignment:
    """Align `template` (tooth frame, mm) to an undistorted `mask` seen through the pinhole `K`.

    Parameters
    ----------
    template : trimesh.Trimesh
        E.g. the SSM mean; +Z occlusal.
    mask : (H, W) bool
        The tooth mask in the pinhole (undistorted) geometry (`undistort_mask`).
    K : (3, 3)
    max_tilt_deg, tilt_step_deg, roll_step_deg : float
        The coarse rotation grid.
    raster_scale : float
        Resolution of the grid search's rasters.
    n_refine : int
        Best coarse poses refined on the half-step grid.
    scale_prior_sigma : float
        Standard deviation of the log-scale prior in the final least squares.
    rounds : int
        Re-selections of the boundary vertices in the final least squares.
    grid_faces : int
        The coarse grid search uses the template decimated to about this many faces.
    mesial_prior : (2,) float, optional
        Image direction (x right, y down) the template's +Y (mesial) axis is known to point to,
        coarsely; None searches the full circle of rolls.
    prior_window_deg : float
        Rotations whose projected +Y axis is more than this from `mesial_prior` are not searched.

    Returns
    -------
    TemplateAlignment
        A new object on every call; an input seen among the last `MEMO_SIZE` calls of this process
        gets that call's answer again, not a new search (module docstring).

    Raises
    ------
    InputError
        If the mask is empty or the template has no faces.
    """
    return align_candidates(template, mask, K, n_refine=n_refine, mesial_prior=mesial_prior,
                            max_tilt_deg=max_tilt_deg, tilt_step_deg=tilt_step_deg,
                            roll_step_deg=roll_step_deg, raster_scale=raster_scale,
                            scale_prior_sigma=scale_prior_sigma, rounds=rounds, grid_faces=grid_faces,
                            prior_window_deg=prior_window_deg)[0]


def align_candidates(template: trimesh.Trimesh, mask: np.ndarray, K: np.ndarray, *, n_refine: int = 8,
                     mesial_prior: np.ndarray | None = None, **options) -> list[TemplateAlignment]:
    """Every polished candidate of `align_template`'s search, the one it returns first (the best
    silhouette IoU), then the others in the order of their coarse scores: the poses between
    which a silhouette cannot choose well (a molar crown seen from 60 degrees elsewhere can give
    nearly the same outline), for a method that chooses by more than the outline. Parameters as
    `align_template` (`options`: its grid and fit settings), `n_refine` candidates.

    Returns
    -------
    list of TemplateAlignment
        New objects on every call; an input seen among the last `MEMO_SIZE` searches of this process
        gets that search's answer again (`align_template` is the first of them).

    Raises
    ------
    InputError
        If the mask is empty, the template has no faces, or an option is unknown.
    """
    mask = np.asarray(mask) > 0
    if mask.sum() < 50:
        raise InputError(f"the mask holds {int(mask.sum())} pixels; alignment needs a visible tooth")
    if len(template.faces) == 0:
        raise InputError("the template mesh has no faces")
    settings = {"max_tilt_deg": 60.0, "tilt_step_deg": 15.0, "roll_step_deg": 15.0, "raster_scale": 0.25,
                "scale_prior_sigma": 0.05, "rounds": 3, "grid_faces": 1500, "prior_window_deg": 90.0}
    unknown = set(options) - set(settings)
    if unknown:
        raise InputError(f"align_candidates: unknown option(s) {sorted(unknown)}; known: {sorted(settings)}")
    settings.update(options)
    vertices = np.asarray(template.vertices, dtype=np.float64)
    prior = None if mesial_prior is None else np.asarray(mesial_prior, dtype=np.float64)
    key = digest(vertices, np.asarray(template.faces), np.packbits(mask), np.asarray(K, dtype=np.float64),
                 np.asarray(mask.shape), prior, options=(n_refine, sorted(settings.items())))
    found = _MEMO.get(key)
    if found is None:
        found = _align(template, mask, K, n_refine=n_refine, mesial_prior=mesial_prior, **settings)
        _MEMO.put(key, found)
    return [_copy(alignment) for alignment in found]


def _align(template: trimesh.Trimesh, mask: np.ndarray, K: np.ndarray, *, max_tilt_deg: float,
           tilt_step_deg: float, roll_step_deg: float, raster_scale: float, n_refine: int,
           scale_prior_sigma: float, rounds: int, grid_faces: int, mesial_prior: np.ndarray | None,
           prior_window_deg: float) -> list[TemplateAlignment]:
    """`align_template`'s search after its checks, without the memo: every polished candidate, the
    best IoU first (`align_candidates`)."""
    vertices, faces = np.asarray(template.vertices, float), np.asarray(template.faces)
    coarse_v, coarse_f = _coarse(template, grid_faces)
    shape = mask.shape
    ys, xs = np.nonzero(mask)
    centroid, area = np.array([xs.mean(), ys.mean()]), float(mask.sum())
    depth0 = float(K[0, 0]) * float(np.linalg.norm(template.extents)) / np.sqrt(area)
    small = cv2.resize(mask.astype(np.uint8), (int(round(shape[1] * raster_scale)),
                                               int(round(shape[0] * raster_scale))),
                       interpolation=cv2.INTER_AREA) > 0

    def score(pose: Similarity, full: bool = False) -> float:
        if full:
            return _iou(render_silhouette(vertices, faces, K, pose, shape), mask)
        return _iou(render_silhouette(coarse_v, coarse_f, K, pose, shape, scale=raster_scale), small)

    rotations = _look_rotations(max_tilt_deg, tilt_step_deg, roll_step_deg)
    if mesial_prior is not None:
        rotations = _within_prior(rotations, mesial_prior, prior_window_deg)
    candidates = []
    for rotation in rotations:
        pose = _place(coarse_v, rotation, 1.0, K, centroid, area, coarse_f, depth0)
        candidates.append((score(pose), pose))
    n_grid = len(candidates)
    candidates.sort(key=lambda c: -c[0])
    refined = []
    half = np.radians([tilt_step_deg / 2, roll_step_deg / 2])
    for _, pose in candidates[:n_refine]:
        best = (score(pose, full=True), pose)
        for axis in (np.array([1.0, 0, 0]), np.array([0, 1.0, 0]), np.array([0, 0, 1.0])):
            step = half[1] if axis[2] else half[0]
            for sign in (-1, 1):
                rot = Rotation.from_rotvec(sign * step * axis).as_matrix() @ pose.rotation
                p = _place(vertices, rot, 1.0, K, centroid, area, faces, depth0)
                s = score(p, full=True)
                n_grid += 1
                if s > best[0]:
                    best = (s, p)
        refined.append(best)
    grid_iou = max(c[0] for c in refined)

    distance = edge_distance(mask)

    def sample(px: np.ndarray) -> np.ndarray:
        return bilinear(distance, px)

    def polish(pose: Similarity, start_iou: float) -> tuple[Similarity, float, float, list[float]]:
        history = [start_iou]
        rms = float("nan")
        for _ in range(rounds):
            ids = outline_vertices(template, K, pose, shape)
            if len(ids) < 10:
                break
            pts = vertices[ids]
            start = pose

            def residuals(x: np.ndarray) -> np.ndarray:
                p = start.perturbed(x[:7])
                cam = p.apply(pts)
                d = sample(project(cam, K)) if (cam[:, 2] > 1e-6).all() else np.full(len(pts), 1e3)
                return np.concatenate([d / np.sqrt(len(pts)),
                                       [np.log(p.scale) / scale_prior_sigma / np.sqrt(len(pts))]])

            x = least_squares(residuals, np.zeros(7), method="lm",
                              x_scale=[0.01] * 3 + [0.1] * 3 + [0.01]).x
            candidate = start.perturbed(x[:7])
            new_iou = score(candidate, full=True)
            if new_iou + 1e-4 < history[-1]:
                break
            pose = candidate
            rms = float(np.sqrt(np.mean(sample(project(pose.apply(pts), K)) ** 2)))
            history.append(new_iou)
        return pose, history[-1], rms, history

    # every refined candidate is polished: near-symmetric crowns give several poses of almost the
    # same coarse IoU, and only the polished silhouettes tell them apart
    polished = [polish(p, s) for s, p in refined]
    best = max(range(len(polished)), key=lambda i: polished[i][1])
    order = [best] + [i for i in range(len(polished)) if i != best]
    return [TemplateAlignment(polished[i][0], score(polished[i][0], full=True), grid_iou, polished[i][2],
                              n_grid, polished[i][3]) for i in order]


#: How many alignments `align_template` keeps (least recently used out first).
MEMO_SIZE = 8
_MEMO = Memo(MEMO_SIZE)


def _copy(alignment: TemplateAlignment) -> TemplateAlignment:
    pose = alignment.pose
    return replace(alignment, pose=Similarity(pose.scale, pose.rotation.copy(), pose.translation.copy()),
                   history=list(alignment.history))
