"""Real photographs as dataset samples: a photo, its hand-drawn tooth boundaries, a saved camera fit
and the patient's real crowns become samples of the dataset layout, one per target tooth.

Inputs
------
- photo (RGB, any size) and its boundary image (same size; the line's intensity in any channel,
  or in alpha: closed lines around each visible tooth);
- a camera fit: per photo the focal length ``FOCLTH`` and pixel size ``DPIX`` (fx = fy =
  FOCLTH / DPIX px), principal point ``U0``, ``V0`` and the extrinsics ``EX_RXYZ`` (rotation vector)
  and ``EX_TXYZ`` (mm) taking the crowns' arch frame to the camera (OpenCV axes), all for a
  FIT_WIDTH x FIT_HEIGHT image (800 x 600 for the sjtu-teeth fits), scaled to the photo's size;
  no lens distortion. Read from the HDF5 group EMOPT of the sjtu-teeth fit files (`read_fit`);
- the crowns, one closed mesh per FDI tooth in the arch frame (x patient's left, y up, z
  anterior), read through the 'ios:' teeth source with ``frame=arch``, which puts each crown into
  its local tooth frame (origin at its volume centroid, +Z occlusal) and records the transform.

What is made (`import_photos`)
------------------------------
The boundary lines are filled into regions (`boundary_regions`): the pixels off the lines split
into 4-connected components; components touching the image border (the background) or under
`min_region_px` are dropped; each kept region then takes the line pixels nearest to it, up to the
line's middle. Each crown is projected through the fit's camera and rasterised (`silhouette`: the
union of its projected triangles); regions and crowns are matched one-to-one by the largest total
intersection-over-union (`scipy.optimize.linear_sum_assignment`), and a pair is kept when its IoU
reaches `min_iou`. The arch the photo shows (upper or lower crowns) is the one whose matches
explain more of the regions.

Per matched target tooth (molars and premolars by default) one sample:

- image.png: the photo (8-bit sRGB as delivered);
- mask.png: the tooth's region, uint8 0/255 (the visible tooth as the annotator drew it);
- labels.png: uint16, every matched region's FDI number, 0 elsewhere (the gingiva is not labelled);
- camera.json: the fit's camera scaled to the photo (``dist`` all zero), ``T_cam_world`` =
  ``T_cam_arch @ inv(T_local_from_arch)``: the tooth's local frame is the world, as in renders;
- tooth.ply: the real crown in its local frame, mm;
- scene.json: provenance (files and their sha256, fit index, scale) and the camera check.

Renders' diffuse.png, highlight.png, depth.exr and normals.exr are absent: a photo has no such
ground truth. dataset.json says ``"kind": "photo"`` and lists the sample's files in
``"sample_files"`` (which `synth.core.dataset.verify` then requires).

The camera check (`outline_distances`): for each matched tooth, the distance of every pixel of the
projected crown's outline to the nearest pixel of its region's outline (median and 90th
percentile, px). It measures the fit's camera and crown pose against the annotator's line; an
error of convention (pixel-centre shift, axis flip, wrong scale) shows as tens of pixels.
"""

from __future__ import annotations

import json
import os
import platform
import time
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
import trimesh
from scipy.optimize import linear_sum_assignment
from skimage.segmentation import expand_labels

from synth import __version__
from synth.core import fdi as fdi_mod
from synth.core.camera import Camera
from synth.core.dataset import DatasetWriter, SampleFile, sha256_file
from synth.core.errors import InputError
from synth.teeth.files import IOSSource

__all__ = ["PhotoCamera", "read_fit", "read_fit_teeth", "read_fit_relation", "FIT_PREDICTIONS",
           "boundary_regions", "silhouette", "match_regions", "refine_camera", "ArchView",
           "outline_distances", "PhotoTooth", "PhotoImport", "analyse_photo", "import_photos",
           "PHOTO_SAMPLE_FILES", "POSTERIOR", "summary_lines", "check_json",
           "crowns_in_local_frames", "photo_files"]

#: The files of a photo sample (a photo has no diffuse, highlight, depth or normals ground truth).
PHOTO_SAMPLE_FILES: tuple[str, ...] = tuple(str(f) for f in (
    SampleFile.IMAGE, SampleFile.MASK, SampleFile.LABELS, SampleFile.CAMERA, SampleFile.TOOTH,
    SampleFile.SCENE))

#: Premolars and molars (FDI tooth numbers 4-7 of each quadrant): the default targets.
POSTERIOR: tuple[int, ...] = tuple(q * 10 + t for q in (1, 2, 3, 4) for t in (4, 5, 6, 7))

_FIT_KEYS = ("FOCLTH", "DPIX", "U0", "V0", "EX_RXYZ", "EX_TXYZ")


@dataclass(frozen=True)
class PhotoCamera:
    """One photo's camera of a saved fit, at the fit's image size.

    Attributes
    ----------
    f_px : float
        Focal length in pixels (FOCLTH / DPIX).
    cx, cy : float
        Principal point, px.
    rvec, tvec : (3,) float64
        Arch-to-camera rotation vector and translation (mm).
    fit_size : (int, int)
        Width and height the fit's intrinsics are for.
    """

    f_px: float
    cx: float
    cy: float
    rvec: np.ndarray
    tvec: np.ndarray
    fit_size: tuple[int, int]

    def T_cam_arch(self) -> np.ndarray:
        """(4, 4) arch-to-camera rigid transform, mm."""
        T = np.eye(4)
        T[:3, :3] = cv2.Rodrigues(np.asarray(self.rvec, np.float64).reshape(3, 1))[0]
        T[:3, 3] = self.tvec
        return T

    def K(self, size: tuple[int, int]) -> np.ndarray:
        """(3, 3) intrinsics for an image of `size` (width, height), scaled from the fit's size.

        Raises
        ------
        InputError
            If `size` has another aspect ratio than the fit's.
        """
        width, height = size
        s = width / self.fit_size[0]
        if abs(height / self.fit_size[1] - s) > 1e-6:
            raise InputError(f"a {width}x{height} photo does not scale to the fit's "
                             f"{self.fit_size[0]}x{self.fit_size[1]} (another aspect ratio); give "
                             "the photo the fit was made for")
        return np.array([[s * self.f_px, 0.0, s * self.cx], [0.0, s * self.f_px, s * self.cy],
                         [0.0, 0.0, 1.0]])

    def camera(self, size: tuple[int, int], T_cam_world: np.ndarray | None = None) -> Camera:
        """The `Camera` of an image of `size`, no distortion; world = arch frame unless given."""
        T = self.T_cam_arch() if T_cam_world is None else np.asarray(T_cam_world, np.float64)
        return Camera(int(size[0]), int(size[1]), self.K(size), np.zeros(5), T)


def read_fit(path: str | os.PathLike, *, fit_size: tuple[int, int] = (800, 600)) -> list[PhotoCamera]:
    """The per-photo cameras of a saved fit (HDF5, group EMOPT; see the module docstring).

    Raises
    ------
    InputError
        If the file is missing, not HDF5, or lacks a field (named) or its shape is wrong.
    """
    import h5py

    path = Path(path)
    if not path.is_file():
        raise InputError(f"fit file {path} does not exist or is not a file")
    try:
        with h5py.File(path, "r") as h5:
            if "EMOPT" not in h5:
                raise InputError(f"{path}: no group EMOPT; expected a saved fit with per-photo "
                                 f"{', '.join(_FIT_KEYS)}")
            group = h5["EMOPT"]
            missing = [k for k in _FIT_KEYS if k not in group]
            if missing:
                raise InputError(f"{path}: EMOPT lacks {missing}")
            data = {k: np.asarray(group[k], np.float64) for k in _FIT_KEYS}
    except OSError as error:
        raise InputError(f"{path} cannot be read as HDF5 ({error})") from None
    n = data["FOCLTH"].shape[0]
    for key in _FIT_KEYS:
        want = (n, 3) if key.startswith("EX_") else (n,)
        if data[key].shape != want or not np.isfinite(data[key]).all():
            raise InputError(f"{path}: EMOPT/{key} has shape {data[key].shape}, expected finite {want}")
    if (data["DPIX"] <= 0).any() or (data["FOCLTH"] <= 0).any():
        raise InputError(f"{path}: EMOPT/FOCLTH and DPIX must be positive")
    return [PhotoCamera(float(data["FOCLTH"][i] / data["DPIX"][i]), float(data["U0"][i]),
                        float(data["V0"][i]), data["EX_RXYZ"][i].copy(), data["EX_TXYZ"][i].copy(),
                        fit_size) for i in range(n)]


#: The arch each of a fit's saved reconstructions holds, and its teeth in order (FDI 11..17, 21..27
#: for the upper, 31..37, 41..47 for the lower).
FIT_PREDICTIONS: dict[str, tuple[int, ...]] = {
    "UPPER_PRED": tuple(q * 10 + p for q in (1, 2) for p in range(1, 8)),
    "LOWER_PRED": tuple(q * 10 + p for q in (3, 4) for p in range(1, 8))}


def read_fit_teeth(path: str | os.PathLike) -> dict[int, np.ndarray]:
    """FDI -> (n, 3) float64: the teeth a saved fit reconstructed (``UPPER_PRED``/``LOWER_PRED``),
    points in the arch frame (mm) and in the correspondence of the sjtu-teeth SSM.

    Raises
    ------
    InputError
        If the file cannot be read or lacks both arrays or their shape is wrong.
    """
    import h5py

    path = Path(path)
    if not path.is_file():
        raise InputError(f"fit file {path} does not exist or is not a file")
    out: dict[int, np.ndarray] = {}
    try:
        with h5py.File(path, "r") as h5:
            group = h5.get("EMOPT")
            if group is None:
                raise InputError(f"{path}: no group EMOPT")
            for key, teeth in FIT_PREDICTIONS.items():
                if key not in group:
                    continue
                data = np.asarray(group[key], np.float64)
                if (data.ndim != 3 or data.shape[0] != len(teeth) or data.shape[2] != 3
                        or not np.isfinite(data).all()):
                    raise InputError(f"{path}: EMOPT/{key} has shape {data.shape}, expected finite "
                                     f"({len(teeth)}, n, 3)")
                out.update({fdi: data[i] for i, fdi in enumerate(teeth)})
    except OSError as error:
        raise InputError(f"{path} cannot be read as HDF5 ({error})") from None
    if not out:
        raise InputError(f"{path}: EMOPT holds neither {' nor '.join(FIT_PREDICTIONS)}")
    return out


def read_fit_relation(path: str | os.PathLike) -> np.ndarray | None:
    """(4, 4) the fit's lower-to-upper arch transform (``RELA_R``, ``RELA_T``): a lower-arch point p
    is seen by a photo's camera of the upper arch at ``T_cam_arch @ relation @ p``; None if absent.

    Raises
    ------
    InputError
        If the file cannot be read or the arrays have the wrong shape.
    """
    import h5py

    try:
        with h5py.File(path, "r") as h5:
            group = h5.get("EMOPT")
            if group is None or "RELA_R" not in group or "RELA_T" not in group:
                return None
            R, t = np.asarray(group["RELA_R"], np.float64), np.asarray(group["RELA_T"], np.float64)
    except OSError as error:
        raise InputError(f"{path} cannot be read as HDF5 ({error})") from None
    if R.shape != (3, 3) or t.shape != (3,) or not np.isfinite(R).all() or not np.isfinite(t).all():
        raise InputError(f"{path}: EMOPT/RELA_R and RELA_T should be finite (3, 3) and (3,)")
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    return T


def photo_files(folder: str | os.PathLike, indices: Iterable[int], *, fit: str | os.PathLike | None = None,
                fit_option: str = "--fit") -> tuple[Path, list[tuple[int, Path, Path]]]:
    """The fit and the (index, photo_<i>.png, boundary_<i>.png) of a photo folder, checked.

    Parameters
    ----------
    folder : path
    indices : iterable of int
    fit : path, optional
        The saved fit; default: the one .h5 file in `folder`.
    fit_option : str
        How the caller names `fit`, for the message when the folder holds no or several .h5 files.

    Raises
    ------
    InputError
        If the folder, the fit, a photo or its boundary image is missing.
    """
    folder = Path(folder)
    if not folder.is_dir():
        raise InputError(f"{folder} is not a folder; expected one holding photo_<i>.png and boundary_<i>.png")
    if fit is None:
        found = sorted(folder.glob("*.h5"))
        if len(found) != 1:
            raise InputError(f"{folder} holds {len(found)} .h5 files; name the fit with {fit_option}")
        fit = found[0]
    fit = Path(fit)
    if not fit.is_file():
        raise InputError(f"fit file {fit} does not exist or is not a file")
    items = []
    for i in indices:
        photo, boundary = folder / f"photo_{i}.png", folder / f"boundary_{i}.png"
        for path in (photo, boundary):
            if not path.is_file():
                raise InputError(f"{path} does not exist (photo index {i})")
        items.append((i, photo, boundary))
    return fit, items


def _read_image(path: Path, what: str, *, unchanged: bool = False) -> np.ndarray:
    if not path.is_file():
        raise InputError(f"{what} {path} does not exist or is not a file")
    image = cv2.imread(str(path), cv2.IMREAD_UNCHANGED if unchanged else cv2.IMREAD_COLOR)
    if image is None:
        raise InputError(f"{what} {path} could not be decoded as an image")
    return image


def boundary_regions(boundary: np.ndarray, *, threshold: int = 64, close_px: int = 1,
                     min_region_px: int = 2000) -> np.ndarray:
    """The closed regions of a boundary-line image, labelled 1..n (0: line, background, small).

    Parameters
    ----------
    boundary : (H, W) or (H, W, C) uint8
        Line intensity (the maximum over channels is used).
    threshold : int
        Line pixels: intensity above this.
    close_px : int
        The lines are dilated by this many pixels before the regions are split (closes one-pixel
        gaps); the regions then take the line pixels back.
    min_region_px : int
        Smaller regions are dropped (gaps between neighbouring outlines).

    Returns
    -------
    (H, W) int32
    """
    line = (boundary.max(axis=2) if boundary.ndim == 3 else boundary) > threshold
    if not line.any():
        raise InputError("the boundary image has no line pixels (no value above "
                         f"{threshold}); expected closed lines around each tooth")
    grown = cv2.dilate(line.astype(np.uint8), np.ones((2 * close_px + 1,) * 2, np.uint8)) > 0
    n, labels = cv2.connectedComponents((~grown).astype(np.uint8), connectivity=4)
    height, width = labels.shape
    border = np.unique(np.r_[labels[0], labels[-1], labels[:, 0], labels[:, -1]])
    areas = np.bincount(labels.ravel(), minlength=n)
    keep = np.zeros(n, bool)
    keep[1:] = areas[1:] >= min_region_px
    keep[border] = False
    keep[0] = False
    remap = np.zeros(n, np.int32)
    remap[keep] = np.arange(1, keep.sum() + 1)
    regions = remap[labels]
    # the line pixels go to the nearest region, up to the line's middle (the region then ends where
    # the annotator drew the line; its half beyond belongs to the background or the neighbour)
    half_width = float(cv2.distanceTransform(line.astype(np.uint8), cv2.DIST_L2, 5).max())
    expanded = expand_labels(regions, distance=close_px + half_width)
    return np.where(grown & (regions == 0), expanded, regions).astype(np.int32)


def silhouette(mesh: trimesh.Trimesh, camera: Camera) -> np.ndarray:
    """(H, W) bool: the pixels the mesh covers through `camera` (union of its projected triangles).

    Raises
    ------
    InputError
        If a vertex lies behind the camera.
    """
    z = camera.world_to_camera(mesh.vertices)[:, 2]
    if (z <= 0).any():
        raise InputError("the crown lies (partly) behind the camera: the fit's camera does not see "
                         "this arch")
    uv = camera.project(mesh.vertices, distort=False)
    out = np.zeros((camera.height, camera.width), np.uint8)
    inside = np.abs(uv).max(axis=1) < 4 * max(camera.width, camera.height)
    faces = mesh.faces[inside[mesh.faces].all(axis=1)]
    # fixed point with 4 fractional bits: sub-pixel vertex positions
    tris = np.round(uv[faces] * 16).astype(np.int32)
    for tri in tris:
        cv2.fillConvexPoly(out, tri, 1, lineType=cv2.LINE_8, shift=4)
    return out.astype(bool)


def match_regions(regions: np.ndarray, silhouettes: dict[int, np.ndarray], *,
                  min_iou: float) -> dict[int, tuple[int, float]]:
    """FDI -> (region label, IoU): the one-to-one matching of largest total IoU, pairs >= min_iou."""
    labels = [r for r in np.unique(regions) if r > 0]
    teeth = sorted(silhouettes)
    if not labels or not teeth:
        return {}
    iou = np.zeros((len(teeth), len(labels)))
    for i, tooth in enumerate(teeth):
        s = silhouettes[tooth]
        hit = np.bincount(regions[s].ravel(), minlength=regions.max() + 1)
        for j, label in enumerate(labels):
            if hit[label]:
                area = np.count_nonzero(regions == label)
                iou[i, j] = hit[label] / (area + s.sum() - hit[label])
    rows, cols = linear_sum_assignment(-iou)
    return {teeth[i]: (int(labels[j]), float(iou[i, j])) for i, j in zip(rows, cols) if iou[i, j] >= min_iou}


def _outline(mask: np.ndarray) -> np.ndarray:
    m = mask.astype(np.uint8)
    return (m - cv2.erode(m, np.ones((3, 3), np.uint8))) > 0


def outline_distances(projected: np.ndarray, region: np.ndarray) -> dict[str, float]:
    """Distances (px) of the projected crown's outline pixels to the region's outline.

    Returns
    -------
    dict
        ``median_px``, ``p90_px``, ``mean_px`` (crown outline to region outline) and
        ``median_back_px`` (region outline to crown outline).
    """
    a, b = _outline(projected), _outline(region)
    if not a.any() or not b.any():
        return {"median_px": float("nan"), "p90_px": float("nan"), "mean_px": float("nan"),
                "median_back_px": float("nan")}
    to_b = cv2.distanceTransform((~b).astype(np.uint8), cv2.DIST_L2, 5)
    to_a = cv2.distanceTransform((~a).astype(np.uint8), cv2.DIST_L2, 5)
    d = to_b[a]
    return {"median_px": float(np.median(d)), "p90_px": float(np.percentile(d, 90)),
            "mean_px": float(d.mean()), "median_back_px": float(np.median(to_a[b]))}


def _outline_targets(outline: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per pixel: the distance to the nearest outline pixel and that pixel's (x, y)."""
    dist, labels = cv2.distanceTransformWithLabels((~outline).astype(np.uint8), cv2.DIST_L2, 5,
                                                   labelType=cv2.DIST_LABEL_PIXEL)
    ys, xs = np.nonzero(outline)
    # labels number the zero pixels 1..n in row-major order, as np.nonzero lists them
    lookup = np.zeros((len(xs) + 1, 2), np.float64)
    lookup[1:, 0], lookup[1:, 1] = xs, ys
    return dist, lookup[labels]


def _contour_pairs(mesh: trimesh.Trimesh, camera: Camera, targets: tuple[np.ndarray, np.ndarray]
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Vertices on the projected outline, their nearest region-outline pixels and the distances."""
    outline = cv2.dilate(_outline(silhouette(mesh, camera)).astype(np.uint8), np.ones((3, 3), np.uint8)) > 0
    uv = camera.project(mesh.vertices, distort=False)
    px = np.round(uv).astype(int)
    h, w = outline.shape
    ok = (px[:, 0] >= 0) & (px[:, 0] < w) & (px[:, 1] >= 0) & (px[:, 1] < h)
    ok[ok] = outline[px[ok, 1], px[ok, 0]]
    dist, nearest = targets
    return mesh.vertices[ok], nearest[px[ok, 1], px[ok, 0]], dist[px[ok, 1], px[ok, 0]]


def refine_camera(camera: Camera, meshes: Sequence[trimesh.Trimesh], regions: Sequence[np.ndarray], *,
                  iterations: int = 30, tol_px: float = 0.02) -> tuple[Camera, list[float]]:
    """The camera pose under which the meshes' outlines best meet their regions' outlines.

    A silhouette ICP on the extrinsics only (the intrinsics are kept): each round rasterises every
    mesh, pairs the vertices that project onto its outline with the nearest pixel of its region's
    outline, drops pairs farther than three times the median, and solves the pose from all pairs
    with `cv2.solvePnP` (Levenberg-Marquardt from the current pose). It stops when the mean paired
    distance improves by less than `tol_px`.

    Parameters
    ----------
    camera : Camera
        The starting camera (world frame = the meshes' frame).
    meshes, regions
        Each mesh with its region mask (same size as the camera's image).

    Returns
    -------
    (Camera, list of float)
        The refined camera and the mean paired distance (px) of each round.
    """
    targets = [_outline_targets(_outline(r)) for r in regions]
    history: list[float] = []
    current = camera
    best = (np.inf, camera)
    for _ in range(iterations):
        obj, img, dist = [], [], []
        for mesh, target in zip(meshes, targets):
            o, i, d = _contour_pairs(mesh, current, target)
            obj.append(o), img.append(i), dist.append(d)
        obj, img, dist = np.concatenate(obj), np.concatenate(img), np.concatenate(dist)
        mean = float(dist.mean()) if len(dist) else np.inf
        history.append(mean)
        if mean < best[0]:
            best = (mean, current)
        if len(history) > 1 and history[-2] - mean < tol_px:
            break
        keep = dist <= 3 * max(float(np.median(dist)), 1.0)
        if keep.sum() < 6:
            break
        rvec = cv2.Rodrigues(current.T_cam_world[:3, :3])[0]
        tvec = current.T_cam_world[:3, 3].reshape(3, 1).copy()
        ok, rvec, tvec = cv2.solvePnP(obj[keep], img[keep], current.K, None, rvec, tvec,
                                      useExtrinsicGuess=True, flags=cv2.SOLVEPNP_ITERATIVE)
        if not ok:
            break
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = cv2.Rodrigues(rvec)[0], tvec.ravel()
        current = Camera(current.width, current.height, current.K, current.dist, T)
    return best[1], history


@dataclass
class PhotoTooth:
    """One crown matched to a region of a photo.

    Attributes
    ----------
    fdi, region : int
        The tooth and its region's label.
    iou : float
        IoU of its projection through the fit's camera and its region (the match).
    outline, fit_outline : dict
        `outline_distances` through the sample's camera (refined) and through the fit's.
    placed_iou : float
        IoU of its projection through the sample's camera and its region.
    T_local_from_arch : (4, 4)
        Arch frame to the tooth's local frame.
    mesh : trimesh.Trimesh
        The crown in its local frame.
    """

    fdi: int
    region: int
    iou: float
    outline: dict[str, float]
    T_local_from_arch: np.ndarray
    mesh: trimesh.Trimesh
    fit_outline: dict[str, float] = field(default_factory=dict)
    placed_iou: float = float("nan")


@dataclass
class ArchView:
    """How one photo sees one arch: the fit's camera and the refined one (world = arch frame).

    Attributes
    ----------
    fit_camera, camera : Camera
    relative : bool
        The fit's camera of the lower arch composed with the fit's lower-to-upper relation (photos
        that show both arches) rather than the photo's own extrinsics.
    refine_history : list of float
        `refine_camera`'s mean paired distance per round, px (empty without refinement).
    """

    fit_camera: Camera
    camera: Camera
    relative: bool = False
    refine_history: list[float] = field(default_factory=list)


@dataclass
class PhotoImport:
    """What `analyse_photo` found on one photo: its regions, the arches it shows and the matches."""

    index: int
    photo: Path
    boundary: Path
    size: tuple[int, int]
    regions: np.ndarray
    arches: dict[str, ArchView] = field(default_factory=dict)
    teeth: dict[int, PhotoTooth] = field(default_factory=dict)
    unmatched_regions: list[int] = field(default_factory=list)

    @property
    def arch(self) -> str:
        """'upper', 'lower' or 'upper+lower'."""
        return "+".join(sorted(self.arches, key=("upper", "lower").index))

    @property
    def median_outline_px(self) -> float:
        """Median over the matched teeth of their outline's median distance (sample camera), px."""
        values = [t.outline["median_px"] for t in self.teeth.values()]
        return float(np.median(values)) if values else float("nan")

    @property
    def fit_median_outline_px(self) -> float:
        """The same through the fit's camera, px."""
        values = [t.fit_outline["median_px"] for t in self.teeth.values()]
        return float(np.median(values)) if values else float("nan")


def _crowns(crowns: str | os.PathLike) -> tuple[IOSSource, dict[int, tuple[trimesh.Trimesh, np.ndarray]]]:
    source = IOSSource(crowns, frame="arch")
    out = {}
    for fdi in source.available():
        tooth = source.sample(fdi, 0)
        out[fdi] = (tooth.mesh, np.asarray(tooth.params["T_local_from_file_mm"], np.float64))
    return source, out


def crowns_in_local_frames(crowns: str | os.PathLike) -> dict[int, tuple[trimesh.Trimesh, np.ndarray]]:
    """FDI -> (crown in its local frame, (4, 4) arch-to-local transform) of a folder of crowns in
    the arch frame (the 'ios:' source with ``frame=arch``).

    Raises
    ------
    InputError
        If the folder is missing or names no tooth.
    """
    return _crowns(crowns)[1]


def analyse_photo(index: int, photo: str | os.PathLike, boundary: str | os.PathLike,
                  fit: PhotoCamera, crowns: dict[int, tuple[trimesh.Trimesh, np.ndarray]], *,
                  min_iou: float = 0.5, min_region_px: int = 2000, refine: bool = True,
                  relation: np.ndarray | None = None) -> PhotoImport:
    """Regions of one photo matched to the crowns through its fit's camera (module docstring).

    `relation` is the fit's (4, 4) lower-to-upper arch transform (`read_fit_relation`): with it, the
    lower arch may also be seen through ``T_cam_arch @ relation`` (photos of both arches).

    Raises
    ------
    InputError
        If the photo or boundary cannot be read, their sizes differ, or no crown matches a region.
    """
    photo, boundary = Path(photo), Path(boundary)
    image = _read_image(photo, "photo")
    lines = _read_image(boundary, "boundary image", unchanged=True)
    if lines.shape[:2] != image.shape[:2]:
        raise InputError(f"boundary image {boundary} is {lines.shape[1]}x{lines.shape[0]}, the photo "
                         f"{photo} {image.shape[1]}x{image.shape[0]}; expected the same size")
    size = (image.shape[1], image.shape[0])
    if lines.ndim == 3 and lines.shape[2] == 4 and lines[..., :3].max() == 0:
        lines = lines[..., 3]  # the line in alpha only
    elif lines.ndim == 3:
        lines = lines[..., :3]
    regions = boundary_regions(lines, min_region_px=min_region_px)
    # the views an arch may be seen in: the photo's own extrinsics, and for the lower arch also
    # the fit's lower-to-upper relation on top of them (a photo of both arches)
    views: dict[tuple[str, bool], tuple[Camera, dict[int, np.ndarray]]] = {}
    arch_meshes = {n: mesh.copy().apply_transform(np.linalg.inv(T)) for n, (mesh, T) in crowns.items()}
    candidates = [("upper", False, fit.T_cam_arch()), ("lower", False, fit.T_cam_arch())]
    if relation is not None:
        candidates.append(("lower", True, fit.T_cam_arch() @ relation))
    for arch, relative, T in candidates:
        camera = fit.camera(size, T)
        shapes = {}
        for number, mesh in arch_meshes.items():
            if fdi_mod.is_upper(number) != (arch == "upper"):
                continue
            if (camera.world_to_camera(mesh.vertices)[:, 2] <= 0).any():
                continue
            shapes[number] = silhouette(mesh, camera)
        views[(arch, relative)] = (camera, shapes)
    options = [[k] for k in views] + [[("upper", False), k] for k in views if k[0] == "lower"]
    best: tuple[float, list, dict] | None = None
    for option in options:
        shapes = {n: m for key in option for n, m in views[key][1].items()}
        matched = match_regions(regions, shapes, min_iou=min_iou)
        # every arch of the option must explain some region; an arch adds little unless it matches
        if any(not any(fdi_mod.is_upper(n) == (key[0] == "upper") for n in matched) for key in option):
            continue
        score = sum(iou for _, iou in matched.values())
        if best is None or score > best[0] + 1e-9:
            best = (score, option, matched)
    if best is None or not best[2]:
        raise InputError(f"photo {photo}: no crown's projection overlaps a boundary region by IoU >= "
                         f"{min_iou}; check that the fit, the photo index and the crowns belong together")
    _, option, matched = best
    result = PhotoImport(index, photo, boundary, size, regions)
    for arch, relative in option:
        fit_camera, _ = views[(arch, relative)]
        numbers = sorted(n for n in matched if fdi_mod.is_upper(n) == (arch == "upper"))
        camera, history = fit_camera, []
        if refine and len(numbers) >= 2:
            camera, history = refine_camera(fit_camera, [arch_meshes[n] for n in numbers],
                                            [regions == matched[n][0] for n in numbers])
        result.arches[arch] = ArchView(fit_camera, camera, relative, history)
    for number, (label, iou) in sorted(matched.items()):
        mesh, T_local = crowns[number]
        arch = "upper" if fdi_mod.is_upper(number) else "lower"
        view = result.arches[arch]
        region = regions == label
        fit_shape = views[(arch, view.relative)][1][number]
        placed = silhouette(arch_meshes[number], view.camera) if view.refine_history else fit_shape
        inter = np.count_nonzero(placed & region)
        result.teeth[number] = PhotoTooth(
            number, label, iou, outline_distances(placed, region), T_local, mesh,
            fit_outline=outline_distances(fit_shape, region),
            placed_iou=inter / max(np.count_nonzero(placed | region), 1))
    used = {t.region for t in result.teeth.values()}
    result.unmatched_regions = [int(r) for r in np.unique(regions) if r > 0 and r not in used]
    return result


def import_photos(photos: Sequence[tuple[int, str | os.PathLike, str | os.PathLike]],
                  fit_path: str | os.PathLike, crowns: str | os.PathLike, out: str | os.PathLike, *,
                  teeth: Iterable[int] | None = POSTERIOR, min_iou: float = 0.5,
                  fit_size: tuple[int, int] = (800, 600), refine: bool = True,
                  progress=None) -> list[PhotoImport]:
    """Write a dataset of real samples, one per matched target tooth of each photo.

    Parameters
    ----------
    photos : sequence of (fit index, photo path, boundary path)
    fit_path : path
        The saved fit (`read_fit`).
    crowns : path
        Folder of the patient's crowns, one file per tooth named with its FDI number, arch frame.
    out : path
        The new dataset folder (must not exist or be empty).
    teeth : iterable of int, optional
        Which matched teeth become samples (default: premolars and molars); None: every one.
    min_iou : float
        The least IoU of a crown's projection and its region for the match to count.
    refine : bool
        Refine each photo's camera pose to the real crowns' outlines (`refine_camera`); False
        keeps the fit's camera.

    Returns
    -------
    list of PhotoImport
        Per photo: the regions, the matches and the camera check.

    Raises
    ------
    InputError
        For a bad input (named), a fit index out of range, or `out` holding something.
    """
    if not photos:
        raise InputError("no photo given")
    fits = read_fit(fit_path, fit_size=fit_size)
    relation = read_fit_relation(fit_path)
    fit_path = Path(fit_path)
    source, meshes = _crowns(crowns)
    wanted = None if teeth is None else {fdi_mod.validate_fdi(t) for t in teeth}
    analyses = []
    for index, photo, boundary in photos:
        if not 0 <= index < len(fits):
            raise InputError(f"fit index {index} for {photo}: the fit {fit_path} holds {len(fits)} "
                             f"photos (0-{len(fits) - 1})")
        analyses.append(analyse_photo(index, photo, boundary, fits[index], meshes, min_iou=min_iou,
                                      refine=refine, relation=relation))
    info = {"toothbench": __version__, "kind": "photo", "sample_files": list(PHOTO_SAMPLE_FILES),
            "fit": {"file": str(fit_path.resolve()), "sha256": sha256_file(fit_path),
                    "fit_size": list(fit_size)},
            "crowns": source.spec, "min_iou": min_iou, "refine": refine,
            "teeth": None if wanted is None else sorted(wanted),
            "photos": [{"index": a.index, "photo": str(a.photo.resolve()),
                        "photo_sha256": sha256_file(a.photo),
                        "boundary": str(a.boundary.resolve()), "boundary_sha256": sha256_file(a.boundary)}
                       for a in analyses],
            "versions": {"numpy": np.__version__, "opencv": cv2.__version__, "trimesh": trimesh.__version__,
                         "python": platform.python_version()},
            "created": time.strftime("%Y-%m-%dT%H:%M:%S%z")}
    todo = [(a, t) for a in analyses for t in a.teeth.values() if wanted is None or t.fdi in wanted]
    if not todo:
        raise InputError(f"none of the teeth {sorted(wanted or [])} was matched in the photos; "
                         "matched: " + ", ".join(f"photo {a.index}: {sorted(a.teeth)}" for a in analyses))
    writer = DatasetWriter(out, info)
    images: dict[int, np.ndarray] = {}
    try:
        for n, (analysis, tooth) in enumerate(todo):
            if analysis.index not in images:  # each photo decoded once, not once per tooth
                photo = _read_image(analysis.photo, "photo")
                images = {analysis.index: cv2.cvtColor(photo, cv2.COLOR_BGR2RGB)}
            image = images[analysis.index]
            labels = np.zeros(analysis.regions.shape, np.uint16)
            for other in analysis.teeth.values():
                labels[analysis.regions == other.region] = other.fdi
            view = analysis.arches["upper" if fdi_mod.is_upper(tooth.fdi) else "lower"]
            T_cam_world = view.camera.T_cam_world @ np.linalg.inv(tooth.T_local_from_arch)
            camera = Camera(view.camera.width, view.camera.height, view.camera.K, view.camera.dist,
                            T_cam_world)
            scene = {"kind": "photo", "photo_index": analysis.index, "photo": str(analysis.photo),
                     "boundary": str(analysis.boundary), "fit": str(fit_path), "arch": analysis.arch,
                     "tooth": tooth.fdi, "region": tooth.region, "iou": tooth.iou,
                     "camera_check": {"camera": "refined" if view.refine_history else "fit", **tooth.outline,
                                      "iou": tooth.placed_iou, "fit_camera": tooth.fit_outline},
                     "T_cam_arch_fit": view.fit_camera.T_cam_world, "T_cam_arch": view.camera.T_cam_world,
                     "lower_relative": view.relative, "refine_mean_px": view.refine_history,
                     "T_local_from_arch": tooth.T_local_from_arch,
                     "scale_from_fit": analysis.size[0] / fit_size[0]}
            files = {SampleFile.IMAGE: image,
                     SampleFile.MASK: np.where(analysis.regions == tooth.region, 255, 0).astype(np.uint8),
                     SampleFile.LABELS: labels,
                     SampleFile.CAMERA: camera.to_dict(),
                     SampleFile.TOOTH: tooth.mesh,
                     SampleFile.SCENE: scene}
            record = {"tooth": tooth.fdi, "view": analysis.index, "kind": "photo", "iou": round(tooth.iou, 4),
                      "outline_median_px": round(tooth.outline["median_px"], 3)}
            writer.write_sample(f"photo{analysis.index}-{tooth.fdi}", files, record)
            if progress:
                progress(n + 1, len(todo))
    except BaseException:
        writer.abandon()
        raise
    return analyses


def summary_lines(analyses: Sequence[PhotoImport]) -> list[str]:
    """Human-readable lines: per photo the arch, matched teeth and the camera check."""
    lines = []
    for a in analyses:
        lines.append(f"photo {a.index} ({a.photo.name}): {a.arch} arch, {len(a.teeth)} teeth matched, "
                     f"{len(a.unmatched_regions)} regions unmatched; outline distance median "
                     f"{a.median_outline_px:.2f} px (fit's camera: {a.fit_median_outline_px:.2f} px)")
        for t in a.teeth.values():
            lines.append(f"  {t.fdi}: IoU {t.placed_iou:.3f}, "
                         f"outline median {t.outline['median_px']:.2f} px, "
                         f"p90 {t.outline['p90_px']:.2f} px (fit's camera: median "
                         f"{t.fit_outline['median_px']:.2f} px, IoU {t.iou:.3f})")
    return lines


def check_json(analyses: Sequence[PhotoImport]) -> str:
    """The camera check as JSON (per photo, per tooth)."""
    return json.dumps([{"photo": a.index, "arch": a.arch, "median_outline_px": a.median_outline_px,
                        "fit_median_outline_px": a.fit_median_outline_px,
                        "refine_mean_px": {k: v.refine_history for k, v in a.arches.items()},
                        "lower_relative": bool(a.arches.get("lower") and a.arches["lower"].relative),
                        "teeth": {str(t.fdi): {"iou": t.placed_iou, **t.outline, "fit_iou": t.iou,
                                               "fit_camera": t.fit_outline} for t in a.teeth.values()}}
                       for a in analyses], indent=1)
