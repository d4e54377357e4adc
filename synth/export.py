"""Dataset export: a toothbench dataset as BOP, COCO instances or a Hugging Face (Parquet) dataset.

Every export reads the dataset through `synth.Dataset` (manifest order) and writes into a new
hidden sibling of `out` (``.<name>.<random>.export-partial``), renamed onto `out` only when every
sample is written: an interrupted or failing export leaves no `out` that looks complete. `out` must
not exist or be an empty folder. Each export also writes ``toothbench_export.json``: the source,
one line per sample (its id, FDI number, image or object id) and what was left out. A dataset of
real photographs (dataset.json ``"kind": "photo"``) has no diffuse, highlight, depth or normals:
what needs them is left out and said so in `ExportResult.skipped`.

BOP (`export_bop`, bop_toolkit conventions, README "Exporting")
    ``camera.json``, ``models/obj_NNNNNN.ply`` with ``models_info.json``, and one scene
    ``<split>/000000/`` (split ``train_pbr`` for renders, ``train_real`` for photographs; im_id =
    the sample's position in the manifest) with ``rgb/``, ``depth/``, ``mask/``, ``mask_visib/``,
    ``scene_camera.json``, ``scene_gt.json`` and ``scene_gt_info.json``. BOP's images are ideal
    pinhole images: each map is undistorted with ``cv2.initUndistortRectifyMap`` (the sample's K as
    the new camera matrix, so cam_K = K; pixels whose source lies outside the delivered image are
    0), RGB bilinearly, masks and depth by nearest neighbour (a depth value is never a blend of two
    surfaces). Depth: uint16 PNG, mm = value * depth_scale, 0.01 mm by default: quantisation within
    5 um, far below the sub-millimetre fissure and height-field detail the benchmark measures
    (BOP's usual 0.1 mm would round it to 50 um), and 65535 steps reach 655 mm, ten times the
    farthest endoscope depth (a depth beyond the range is refused, never clipped). obj_id: one per
    distinct crown (tooth.ply's sha256), numbered from 1 in the order first seen: every rendered
    individual is its own object, and a crown seen in several photographs is one object; the model
    is tooth.ply as it is (the tooth's local frame, mm), so cam_R_m2c, cam_t_m2c = T_cam_world.
    ``mask/`` is the model's silhouette through the pinhole K (every pixel whose centre a
    projected triangle covers, as a rasteriser samples it) united with ``mask_visib/`` (the undistorted mask.png): a
    wet surface (synth.wet) can show a little beyond the enamel's outline, and BOP requires
    mask_visib within mask. scene_gt_info follows bop_toolkit's calc_gt_info (a canvas three times
    the image for px_count_all and bbox_obj, boxes [x, y, x_max - x_min, y_max - y_min]).
COCO instances (`export_coco`)
    ``images/<id>.png`` (image.png as delivered: lens-distorted, the geometry every label is in,
    nothing resampled; each image's camera in its ``toothbench_camera`` field) and
    ``annotations.json``: one annotation per tooth label of labels.png (FDI number >= 11;
    category id = FDI number, name "tooth NN", supercategory "tooth"; gingiva, id 1, on request),
    ``target`` true for the sample's target tooth. Segmentations are compressed RLE (pycocotools'
    string form, encoded here) with iscrowd 0: the tooth is one object, and iscrowd 1 would make
    COCOeval ignore it; pycocotools (annToMask, COCOeval) and detectron2 read RLE with iscrowd 0,
    a tool that expects polygons for iscrowd 0 does not.
Hugging Face (`export_hf`)
    ``data/train-NNNNN-of-NNNNN.parquet`` and a dataset card ``README.md``: the Parquet layout the
    `datasets` library writes itself, written with pyarrow (a dependency already; `datasets` is
    not needed to export). Image columns are the ``Image`` feature's struct {bytes, path} holding
    the sample's PNG files byte for byte; depth and normals are ``Array2D``/``Array3D`` float32;
    the features are declared in the schema metadata, so ``datasets.load_dataset(DIR)`` and
    ``load_dataset("parquet", data_files=...)`` decode them. Parquet rather than WebDataset: typed
    columns, random access and column selection (a camera without its images), and the Hub's
    viewer; WebDataset's tar shards only stream, with no schema, through their own reader.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import shutil
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from synth import __version__
from synth.core.camera import Camera
from synth.core.dataset import DATASET_JSON, SampleFile, encode, sha256_file
from synth.core.errors import InputError
from synth.core.fdi import PERMANENT_TEETH
from synth.core.io import staged_folder
from synth.core.paths import SAFE_NAME_RULE, is_safe_name
from synth.core.reader import Dataset, Sample

__all__ = ["FORMATS", "ExportResult", "export", "export_bop", "export_coco", "export_hf", "rle_encode"]

FORMATS = ("bop", "coco", "hf")
EXPORT_JSON = "toothbench_export.json"
_U16_MAX = 65535
_ABSENT_IN_PHOTOS = (SampleFile.DIFFUSE, SampleFile.HIGHLIGHT, SampleFile.DEPTH, SampleFile.NORMALS)

Progress = Callable[[int, int], None]


@dataclass(frozen=True)
class ExportResult:
    """What an export wrote.

    Attributes
    ----------
    format : str
        'bop', 'coco' or 'hf'.
    out : Path
        The folder written.
    n_samples : int
        Samples exported (all of the dataset's).
    counts : dict of str to int
        Files written per folder of `out` (a file at the top by its own name), e.g.
        ``{"models": 4, "train_pbr/000000/rgb": 3, ...}``.
    skipped : tuple of str
        What the dataset holds, or a format expects, that was not written, one line each.
    """

    format: str
    out: Path
    n_samples: int
    counts: dict[str, int] = field(default_factory=dict)
    skipped: tuple[str, ...] = ()


# -- shared ---------------------------------------------------------------------------------------

def _open(dataset: Dataset | str | os.PathLike) -> Dataset:
    data = dataset if isinstance(dataset, Dataset) else Dataset(dataset)
    if len(data) == 0:
        raise InputError(f"{data.root} holds no complete sample (its manifest is empty); nothing to "
                         "export")
    return data


def _is_photo(data: Dataset) -> bool:
    return data.info.get("kind") == "photo"


def _absent(data: Dataset) -> list[str]:
    return [str(name) for name in _ABSENT_IN_PHOTOS if str(name) not in data.sample_files]


@contextlib.contextmanager
def _staging(out: str | os.PathLike, source: Path) -> Iterator[Path]:
    """A new hidden sibling of `out` to write into, renamed onto `out` when the block succeeds and
    removed when it raises (Ctrl-C included)."""
    out = Path(out)
    if out.is_symlink() or (out.exists() and not out.is_dir()):
        raise InputError(f"--out {out} exists and is not a folder; give a new folder")
    if out.is_dir() and any(out.iterdir()):
        raise InputError(f"--out {out} is not empty; export into a new or empty folder (remove {out} "
                         "to export again)")
    src, dst = source.resolve(), out.resolve()
    if dst == src or src in dst.parents:
        raise InputError(f"--out {out} is inside the dataset {source}; write the export outside it")
    with staged_folder(dst, tag="export-partial",
                       taken=lambda error: f"--out {out} could not be replaced by the export "
                       f"({error.strerror}); did something write into it meanwhile?") as tmp:
        yield tmp


def _counts(root: Path) -> dict[str, int]:
    counts: dict[str, int] = {}
    for path in sorted(root.rglob("*")):
        if path.is_file():
            rel = path.relative_to(root)
            key = rel.name if rel.parent == Path(".") else rel.parent.as_posix()
            counts[key] = counts.get(key, 0) + 1
    return counts


def _checked(sample: Sample, name: str, array: np.ndarray, camera: Camera) -> np.ndarray:
    if array.shape[:2] != (camera.height, camera.width):
        raise InputError(f"sample {sample.id}: {name} is {array.shape[:2]}, expected "
                         f"({camera.height}, {camera.width}) to match camera.json height/width")
    return array


def _file(sample: Sample, name: str) -> Path:
    """The path of a file the sample's record lists (a file copied as it is, not decoded)."""
    path = sample.folder / name
    if name not in sample.files or not path.is_file():
        raise InputError(f"sample {sample.id} has no {name} (its record lists {', '.join(sample.files)}), "
                         "though its dataset.json says every sample has one; run 'toothbench verify'")
    return path


def _write_json(path: Path, value: Any) -> None:
    path.write_text(json.dumps(value, indent=1, allow_nan=False) + "\n")


def _export_json(tmp: Path, fmt: str, data: Dataset, entries: list[dict], skipped: list[str],
                 **extra: Any) -> None:
    _write_json(tmp / EXPORT_JSON, {
        "format": fmt, "toothbench": __version__, "created": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        "source": str(data.root.resolve()), "source_kind": data.info.get("kind", "render"),
        "source_dataset_json_sha256": sha256_file(data.root / DATASET_JSON), **extra,
        "samples": entries, "skipped": skipped})


def _finish(fmt: str, out: str | os.PathLike, tmp: Path, n: int, skipped: list[str]) -> ExportResult:
    return ExportResult(fmt, Path(out), n, _counts(tmp), tuple(skipped))


# -- BOP ------------------------------------------------------------------------------------------

def _undistortion_maps(camera: Camera, cache: dict) -> tuple[np.ndarray, np.ndarray] | None:
    """`cv2.remap` maps from the pinhole image (same K) to the delivered one; None without distortion."""
    if not np.any(camera.dist):
        return None
    key = (camera.width, camera.height, camera.K.tobytes(), camera.dist.tobytes())
    if key not in cache:
        cache.clear()  # one camera per dataset in practice; keep one pair of maps
        cache[key] = cv2.initUndistortRectifyMap(camera.K, camera.dist, None, camera.K,
                                                 (camera.width, camera.height), cv2.CV_32FC1)
    return cache[key]


def _remap(image: np.ndarray, maps: tuple[np.ndarray, np.ndarray] | None, *, nearest: bool) -> np.ndarray:
    if maps is None:
        return image
    return cv2.remap(image, maps[0], maps[1], cv2.INTER_NEAREST if nearest else cv2.INTER_LINEAR,
                     borderMode=cv2.BORDER_CONSTANT, borderValue=0)


def _fill_triangles(x: np.ndarray, y: np.ndarray, canvas: np.ndarray, *, budget: int = 1 << 22) -> None:
    """Set every pixel of `canvas` whose centre lies in a triangle (edges included).

    x, y : (m, 3) float, the triangles' corners in canvas pixels (centres at integers). Candidate
    pixels are each triangle's bounding box, tested with edge functions, `budget` at a time.
    """
    h, w = canvas.shape
    x0 = np.clip(np.ceil(x.min(axis=1)), 0, w).astype(np.int64)
    x1 = np.clip(np.floor(x.max(axis=1)), -1, w - 1).astype(np.int64)
    y0 = np.clip(np.ceil(y.min(axis=1)), 0, h).astype(np.int64)
    y1 = np.clip(np.floor(y.max(axis=1)), -1, h - 1).astype(np.int64)
    nx, ny = x1 - x0 + 1, y1 - y0 + 1
    area = (x[:, 1] - x[:, 0]) * (y[:, 2] - y[:, 0]) - (x[:, 2] - x[:, 0]) * (y[:, 1] - y[:, 0])
    keep = np.flatnonzero((nx > 0) & (ny > 0) & (area != 0))
    sizes = (nx * ny)[keep]
    ends = np.cumsum(sizes)
    begin = 0
    while begin < len(keep):
        stop = max(begin + 1, int(np.searchsorted(ends, (ends[begin - 1] if begin else 0) + budget)))
        tri, n = keep[begin:stop], sizes[begin:stop]
        owner = np.repeat(np.arange(len(tri)), n)
        k = np.arange(int(n.sum())) - np.repeat(np.cumsum(n) - n, n)
        t = tri[owner]
        px, py = x0[t] + k % nx[t], y0[t] + k // nx[t]
        sign = np.sign(area[t])
        inside = np.ones(len(t), bool)
        for a, b in ((0, 1), (1, 2), (2, 0)):
            edge = (x[t, b] - x[t, a]) * (py - y[t, a]) - (y[t, b] - y[t, a]) * (px - x[t, a])
            inside &= edge * sign >= 0
        canvas[py[inside], px[inside]] = True
        begin = stop


def _silhouette(vertices: np.ndarray, faces: np.ndarray, camera: Camera, *, pad: int = 1) -> np.ndarray:
    """The pinhole silhouette of a mesh: the pixels whose centre a projected triangle covers.

    Parameters
    ----------
    vertices : (n, 3) float
        World points, mm.
    faces : (m, 3) int
    camera : Camera
        Its K and T_cam_world (its distortion is not used).
    pad : int
        Image sizes added on each side: the canvas is (H * (1 + 2 pad), W * (1 + 2 pad)) with the
        image at offset (pad * W, pad * H), so that a truncated silhouette is counted in full.

    Returns
    -------
    (H * (1 + 2 pad), W * (1 + 2 pad)) bool
        Triangles with a corner behind or on the camera plane are left out.
    """
    w, h = camera.width, camera.height
    pts = camera.world_to_camera(vertices)
    front = pts[:, 2] > 1e-6
    faces = np.asarray(faces)
    faces = faces[front[faces].all(axis=1)]
    z = np.where(front, pts[:, 2], 1.0)
    u = camera.K[0, 0] * pts[:, 0] / z + camera.K[0, 2] + pad * w
    v = camera.K[1, 1] * pts[:, 1] / z + camera.K[1, 2] + pad * h
    canvas = np.zeros((h * (1 + 2 * pad), w * (1 + 2 * pad)), bool)
    _fill_triangles(u[faces], v[faces], canvas)
    return canvas


def _bbox_bop(mask: np.ndarray, dx: int = 0, dy: int = 0) -> list[int]:
    ys, xs = np.nonzero(mask)
    if len(xs) == 0:
        return [-1, -1, -1, -1]
    return [int(xs.min()) - dx, int(ys.min()) - dy, int(xs.max() - xs.min()), int(ys.max() - ys.min())]


def _model_info(mesh) -> dict[str, float]:
    from scipy.spatial import ConvexHull, QhullError
    from scipy.spatial.distance import cdist

    v = np.asarray(mesh.vertices, np.float64)
    lo, hi = v.min(axis=0), v.max(axis=0)
    try:
        hull = v[ConvexHull(v).vertices]  # the farthest pair lies on the hull: exact and fast
    except QhullError:  # flat or degenerate: every vertex
        hull = v
    # the farthest pair, exactly: a pair longer than `best` has r_p + r_q > best, so both points lie
    # at least best - max(r) from the centre; a crown is nearly convex and its hull is large
    r = np.linalg.norm(hull - (lo + hi) / 2, axis=1)
    best = float(np.linalg.norm(hull - hull[np.argmax(r)], axis=1).max())
    far = hull[r >= best - r.max()]
    diameter = max([best] + [float(cdist(far[i:i + 1024], far).max()) for i in range(0, len(far), 1024)])
    return {"diameter": diameter, **{f"min_{a}": float(lo[i]) for i, a in enumerate("xyz")},
            **{f"size_{a}": float(hi[i] - lo[i]) for i, a in enumerate("xyz")}}


def export_bop(dataset: Dataset | str | os.PathLike, out: str | os.PathLike, *,
               depth_scale_mm: float = 0.01, split: str | None = None,
               progress: Progress | None = None) -> ExportResult:
    """Write `dataset` in the BOP format (module docstring: undistortion, depth scale, obj_id).

    Parameters
    ----------
    dataset : Dataset or path
    out : path
        A new (or empty) folder.
    depth_scale_mm : float
        mm per unit of the uint16 depth PNGs (BOP's depth_scale).
    split : str, optional
        The split folder; default ``train_pbr`` for renders, ``train_real`` for photographs.
    progress : callable(done, total), optional

    Returns
    -------
    ExportResult

    Raises
    ------
    InputError
        If `dataset` is not a dataset or empty, `out` is not empty or inside the dataset,
        `depth_scale_mm` is not a positive number or a depth does not fit 16 bits at that scale,
        `split` is not a plain name, or a sample's maps do not match its camera.
    """
    if not (isinstance(depth_scale_mm, (int, float)) and math.isfinite(depth_scale_mm) and depth_scale_mm > 0):
        raise InputError(f"depth_scale_mm is {depth_scale_mm!r}; expected a positive number of mm per "
                         "depth unit, e.g. 0.01")
    if split is not None and not is_safe_name(split):
        raise InputError(f"split {split!r} must be {SAFE_NAME_RULE}, e.g. 'train_pbr'")
    data = _open(dataset)
    photo = _is_photo(data)
    split = split or ("train_real" if photo else "train_pbr")
    has_depth = str(SampleFile.DEPTH) in data.sample_files
    skipped = [f"{', '.join(_absent(data))}: not in this dataset (real photographs)" +
               ("; no depth/ folder, and no px_count_valid in scene_gt_info.json" if not has_depth else "")
               ] if _absent(data) else []
    skipped += ["labels.png, scene.json" + (", diffuse.png, highlight.png, normals.exr" if not photo else "")
                + ": BOP has no place for them (the COCO and HF exports keep labels)",
                "models_eval/: not written (evaluate against models/, the exact crowns)"]
    with _staging(out, data.root) as tmp:
        scene = tmp / split / "000000"
        for name in ("rgb", "mask", "mask_visib") + (("depth",) if has_depth else ()):
            (scene / name).mkdir(parents=True)
        (tmp / "models").mkdir()
        objects: dict[str, int] = {}
        models_info: dict[str, dict] = {}
        cameras, gts, infos, entries = {}, {}, {}, []
        cache: dict = {}
        for im_id, sample in enumerate(data):
            cam, mesh = sample.camera, sample.tooth
            digest = sample.record["files"][str(SampleFile.TOOTH)]  # there: the mesh was read
            if digest not in objects:
                objects[digest] = obj_id = len(objects) + 1
                shutil.copyfile(_file(sample, SampleFile.TOOTH), tmp / "models" / f"obj_{obj_id:06d}.ply")
                models_info[str(obj_id)] = _model_info(mesh)
            obj_id = objects[digest]
            maps = _undistortion_maps(cam, cache)
            stem = f"{im_id:06d}"
            if maps is None:
                shutil.copyfile(_file(sample, SampleFile.IMAGE), scene / "rgb" / f"{stem}.png")
                _checked(sample, "image.png", sample.image, cam)
            else:
                rgb = _remap(_checked(sample, "image.png", sample.image, cam), maps, nearest=False)
                (scene / "rgb" / f"{stem}.png").write_bytes(encode("rgb.png", rgb))
            visib = _remap(_checked(sample, "mask.png", sample.mask, cam).astype(np.uint8), maps,
                           nearest=True) > 0
            h, w = cam.height, cam.width
            full = _silhouette(mesh.vertices, mesh.faces, cam)
            full[h:2 * h, w:2 * w] |= visib
            mask = full[h:2 * h, w:2 * w]
            (scene / "mask" / f"{stem}_000000.png").write_bytes(encode("m.png", mask.astype(np.uint8) * 255))
            (scene / "mask_visib" / f"{stem}_000000.png").write_bytes(
                encode("m.png", visib.astype(np.uint8) * 255))
            # as calc_gt_info: no box, not even the silhouette's, for an object with no visible pixel
            info = {"bbox_obj": _bbox_bop(full, w, h) if visib.any() else [-1, -1, -1, -1],
                    "bbox_visib": _bbox_bop(visib),
                    "px_count_all": int(full.sum()), "px_count_visib": int(visib.sum())}
            if has_depth:
                depth = _remap(_checked(sample, "depth.exr", sample.depth, cam), maps, nearest=True)
                units = np.rint(depth.astype(np.float64) / depth_scale_mm)
                if units.max(initial=0) > _U16_MAX:
                    raise InputError(f"sample {sample.id}: depth reaches {float(depth.max()):.2f} mm, beyond "
                                     f"the {_U16_MAX * depth_scale_mm:.2f} mm a 16-bit PNG holds at "
                                     f"depth_scale {depth_scale_mm} mm; pass a larger --depth-scale")
                units[(depth > 0) & (units == 0)] = 1  # a surface never reads as 'no depth'
                (scene / "depth" / f"{stem}.png").write_bytes(encode("d.png", units.astype(np.uint16)))
                info["px_count_valid"] = int(((depth > 0) & mask).sum())
            info["visib_fract"] = info["px_count_visib"] / info["px_count_all"] if info["px_count_all"] else 0.0
            R, t = cam.T_cam_world[:3, :3], cam.T_cam_world[:3, 3]
            cameras[str(im_id)] = {"cam_K": cam.K.ravel().tolist(), "depth_scale": depth_scale_mm}
            gts[str(im_id)] = [{"cam_R_m2c": R.ravel().tolist(), "cam_t_m2c": t.tolist(), "obj_id": obj_id}]
            infos[str(im_id)] = [info]
            entries.append({"im_id": im_id, "sample": sample.id, "tooth": sample.tooth_fdi, "obj_id": obj_id,
                            "dist": cam.dist.tolist(), "view": sample.record.get("view")})
            if progress:
                progress(im_id + 1, len(data))
        for name, value in (("scene_camera", cameras), ("scene_gt", gts), ("scene_gt_info", infos)):
            _write_json(scene / f"{name}.json", value)
        _write_json(tmp / "models" / "models_info.json", models_info)
        first = data[0].camera
        _write_json(tmp / "camera.json", {"cx": first.K[0, 2], "cy": first.K[1, 2], "depth_scale": depth_scale_mm,
                                          "fx": first.K[0, 0], "fy": first.K[1, 1],
                                          "height": first.height, "width": first.width})
        _export_json(tmp, "bop", data, entries, skipped, split=split, scene_id=0, depth_scale_mm=depth_scale_mm,
                     undistorted=bool(cache))
        return _finish("bop", out, tmp, len(data), skipped)


# -- COCO -----------------------------------------------------------------------------------------

def rle_encode(mask: np.ndarray) -> dict[str, Any]:
    """COCO's compressed RLE of a binary mask (pycocotools' ``mask.encode`` and string form).

    Parameters
    ----------
    mask : (H, W) bool

    Returns
    -------
    dict
        ``{"size": [H, W], "counts": str}``: run lengths in column-major order starting with a run
        of zeros, each stored as the difference to the run two before (from the fourth on) in 5-bit
        groups offset by 48, as in the COCO API's ``rleToString``.
    """
    flat = np.asarray(mask, bool).ravel(order="F")
    change = np.flatnonzero(flat[1:] != flat[:-1]) + 1
    runs = np.diff(np.concatenate([[0], change, [flat.size]])).tolist()
    if flat.size and flat[0]:
        runs = [0] + runs
    chars = []
    for i, run in enumerate(runs):
        x = run - runs[i - 2] if i > 2 else run
        more = True
        while more:
            c = x & 0x1F
            x >>= 5  # arithmetic, as the C code's long
            more = x != -1 if c & 0x10 else x != 0
            chars.append(chr((c | 0x20 if more else c) + 48))
    return {"size": [int(mask.shape[0]), int(mask.shape[1])], "counts": "".join(chars)}


def _bbox_coco(mask: np.ndarray) -> list[float]:
    ys, xs = np.nonzero(mask)
    return [float(xs.min()), float(ys.min()), float(xs.max() - xs.min() + 1), float(ys.max() - ys.min() + 1)]


def export_coco(dataset: Dataset | str | os.PathLike, out: str | os.PathLike, *, gingiva: bool = False,
                progress: Progress | None = None) -> ExportResult:
    """Write `dataset` as COCO instances: one image per sample, one annotation per tooth label.

    Parameters
    ----------
    dataset : Dataset or path
    out : path
        A new (or empty) folder.
    gingiva : bool
        Also annotate the gingiva (label 1) as category 1.
    progress : callable(done, total), optional

    Returns
    -------
    ExportResult

    Raises
    ------
    InputError
        If `dataset` is not a dataset or empty, `out` is not empty or inside the dataset, or a
        labels.png holds a value that is neither 0, 1 nor a permanent tooth's FDI number.
    """
    data = _open(dataset)
    skipped = [f"{', '.join(_absent(data))}: not in this dataset (real photographs)"] if _absent(data) else []
    present = [n for n in ("diffuse.png", "highlight.png", "depth.exr", "normals.exr") if n in data.sample_files]
    skipped.append(", ".join(present + ["tooth.ply", "scene.json"]) + ": not part of COCO instances (the BOP "
                   "and HF exports keep them)")
    if not gingiva:
        skipped.append("gingiva (label 1): not annotated (pass gingiva=True / --gingiva)")
    categories = ([{"id": 1, "name": "gingiva", "supercategory": "gingiva"}] if gingiva else []) + [
        {"id": n, "name": f"tooth {n}", "supercategory": "tooth"} for n in PERMANENT_TEETH]
    allowed = set(PERMANENT_TEETH) | {0, 1}
    with _staging(out, data.root) as tmp:
        (tmp / "images").mkdir()
        images, annotations, entries = [], [], []
        for i, sample in enumerate(data):
            cam = sample.camera
            labels = _checked(sample, "labels.png", sample.labels, cam)
            values = [int(v) for v in np.unique(labels)]
            bad = sorted(set(values) - allowed)
            if bad:
                raise InputError(f"sample {sample.id}: labels.png holds {bad}; expected 0 (background), 1 "
                                 "(gingiva) or FDI numbers of permanent teeth (11-48); is it a labels.png?")
            name = f"{sample.id}.png"
            shutil.copyfile(_file(sample, SampleFile.IMAGE), tmp / "images" / name)
            images.append({"id": i + 1, "file_name": name, "width": cam.width, "height": cam.height,
                           "toothbench_sample": sample.id, "target_fdi": sample.tooth_fdi,
                           "view": sample.record.get("view"), "toothbench_camera": cam.to_dict()})
            for value in values:
                if value == 0 or (value == 1 and not gingiva):
                    continue
                region = labels == value
                annotations.append({"id": len(annotations) + 1, "image_id": i + 1, "category_id": value,
                                    "segmentation": rle_encode(region), "area": float(region.sum()),
                                    "bbox": _bbox_coco(region), "iscrowd": 0,
                                    "target": value == sample.tooth_fdi})
            entries.append({"image_id": i + 1, "sample": sample.id, "tooth": sample.tooth_fdi})
            if progress:
                progress(i + 1, len(data))
        _write_json(tmp / "annotations.json", {
            "info": {"description": f"toothbench dataset {data.root.name}: tooth instances",
                     "version": __version__, "year": int(time.strftime("%Y")),
                     "date_created": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
                     "contributor": "toothbench export"},
            "licenses": [], "images": images, "annotations": annotations, "categories": categories})
        _export_json(tmp, "coco", data, entries, skipped, images="as delivered (lens-distorted)")
        return _finish("coco", out, tmp, len(data), skipped)


# -- Hugging Face ---------------------------------------------------------------------------------

_IMAGE_COLUMNS = (("image", SampleFile.IMAGE), ("diffuse", SampleFile.DIFFUSE),
                  ("highlight", SampleFile.HIGHLIGHT), ("mask", SampleFile.MASK), ("labels", SampleFile.LABELS))
_ARRAY_COLUMNS = (("depth", SampleFile.DEPTH, "Array2D"), ("normals", SampleFile.NORMALS, "Array3D"))
_CARD = """---
configs:
- config_name: default
  data_files:
  - split: train
    path: data/train-*
---
# {name}

toothbench dataset `{name}` ({n} samples), exported by toothbench {version} (`toothbench export
--format hf`). One row per sample: {columns}. Images are the sample's PNG files as stored (image:
8-bit sRGB RGB, lens-distorted; mask and highlight 0/255; labels 16-bit: 0 background, 1 gingiva,
else the FDI number); depth is camera-frame z in mm (0: no surface), normals camera-frame x, y, z;
camera holds the OpenCV K, dist (k1, k2, p1, p2, k3) and T_cam_world (tooth frame to camera, mm);
tooth_ply the crown's binary PLY in the tooth's frame (mm).
"""


def _nested(arrays: list[np.ndarray]):
    """Same-shape float32 arrays as one nested pyarrow list array (the storage of Array2D/3D)."""
    import pyarrow as pa

    shape = arrays[0].shape
    column = pa.array(np.concatenate([a.ravel() for a in arrays]), type=pa.float32())
    count = len(arrays) * int(np.prod(shape))
    for size in reversed(shape):
        count //= size
        column = pa.ListArray.from_arrays(pa.array(np.arange(0, count * size + 1, size, dtype=np.int32)), column)
    return column


def export_hf(dataset: Dataset | str | os.PathLike, out: str | os.PathLike, *, rows_per_shard: int = 32,
              progress: Progress | None = None) -> ExportResult:
    """Write `dataset` as a Hugging Face `datasets` dataset: Parquet shards and a dataset card.

    Columns: id, tooth, view, seed, image, [diffuse, highlight,] mask, labels, [depth, normals,]
    camera {width, height, K, dist, T_cam_world}, tooth_ply (bytes), scene (JSON text), record
    (the manifest line, JSON text); the bracketed ones only where the dataset has them.

    Parameters
    ----------
    dataset : Dataset or path
    out : path
        A new (or empty) folder.
    rows_per_shard : int
        Samples per Parquet file (a 1280x720 render is about 15 MB; row groups of 8).
    progress : callable(done, total), optional

    Returns
    -------
    ExportResult

    Raises
    ------
    InputError
        If `dataset` is not a dataset or empty, `out` is not empty or inside the dataset,
        `rows_per_shard` is not a positive integer, or samples' maps differ in size (an Array2D
        column has one shape).
    """
    import pyarrow as pa
    import pyarrow.parquet as pq

    if not isinstance(rows_per_shard, int) or isinstance(rows_per_shard, bool) or rows_per_shard < 1:
        raise InputError(f"rows_per_shard is {rows_per_shard!r}; expected a positive integer")
    data = _open(dataset)
    files = set(data.sample_files)
    images = [(c, f) for c, f in _IMAGE_COLUMNS if str(f) in files]
    arrays = [(c, f, kind) for c, f, kind in _ARRAY_COLUMNS if str(f) in files]
    skipped = [f"{', '.join(_absent(data))}: not in this dataset (real photographs); no column"] \
        if _absent(data) else []
    first = data[0].camera
    shapes = {"depth": (first.height, first.width), "normals": (first.height, first.width, 3)}
    matrix = pa.list_(pa.list_(pa.float64()))
    fields = [pa.field("id", pa.string()), pa.field("tooth", pa.int64()), pa.field("view", pa.int64()),
              pa.field("seed", pa.list_(pa.int64()))]
    features: dict[str, Any] = {"id": {"dtype": "string", "_type": "Value"},
                                "tooth": {"dtype": "int64", "_type": "Value"},
                                "view": {"dtype": "int64", "_type": "Value"}}
    for column, _ in images:
        fields.append(pa.field(column, pa.struct([("bytes", pa.binary()), ("path", pa.string())])))
        features[column] = {"_type": "Image"}
    for column, _, kind in arrays:
        # the field metadata is what `datasets` writes itself: with it, pyarrow rebuilds the
        # extension type that `datasets` registers on import
        ext = {"ARROW:extension:name": f"datasets.features.features.{kind}ExtensionType",
               "ARROW:extension:metadata": json.dumps([list(shapes[column]), "float32"])}
        storage = pa.float32()
        for _ in shapes[column]:
            storage = pa.list_(storage)
        fields.append(pa.field(column, storage, metadata=ext))
        features[column] = {"shape": list(shapes[column]), "dtype": "float32", "_type": kind}
    fields += [pa.field("camera", pa.struct([("width", pa.int64()), ("height", pa.int64()), ("K", matrix),
                                             ("dist", pa.list_(pa.float64())), ("T_cam_world", matrix)])),
               pa.field("tooth_ply", pa.binary()), pa.field("scene", pa.string()), pa.field("record", pa.string())]
    features.update({"tooth_ply": {"dtype": "binary", "_type": "Value"},
                     "scene": {"dtype": "string", "_type": "Value"},
                     "record": {"dtype": "string", "_type": "Value"}})
    schema = pa.schema(fields, metadata={"huggingface": json.dumps({"info": {"features": features}})})
    n_shards = math.ceil(len(data) / rows_per_shard)
    with _staging(out, data.root) as tmp:
        (tmp / "data").mkdir()
        entries: list[dict] = []

        def rows(sample: Sample) -> dict[str, Any]:
            cam = sample.camera
            seed = sample.record.get("seed")
            row: dict[str, Any] = {
                "id": sample.id, "tooth": sample.tooth_fdi, "view": sample.record.get("view"),
                "seed": [int(s) for s in seed] if isinstance(seed, list) else None if seed is None else [int(seed)]}
            for column, name in images:
                row[column] = {"bytes": _file(sample, name).read_bytes(), "path": f"{sample.id}/{name}"}
            for column, name, _ in arrays:
                value = getattr(sample, column)
                if value.shape != shapes[column]:
                    raise InputError(f"sample {sample.id}: {name} is {value.shape}, expected {shapes[column]} "
                                     f"as sample {data[0].id}'s; an HF export holds samples of one size")
                row[column] = value
            row["camera"] = {"width": cam.width, "height": cam.height, "K": cam.K.tolist(),
                             "dist": cam.dist.tolist(), "T_cam_world": cam.T_cam_world.tolist()}
            row["tooth_ply"] = _file(sample, SampleFile.TOOTH).read_bytes()
            row["scene"] = _file(sample, SampleFile.SCENE).read_text()
            row["record"] = json.dumps(sample.record, sort_keys=True)
            return row

        def table(batch: list[dict]):
            columns = {}
            for f in schema:
                values = [r[f.name] for r in batch]
                columns[f.name] = _nested(values) if f.metadata else pa.array(values, type=f.type)
            return pa.Table.from_arrays([columns[f.name] for f in schema], schema=schema)

        done = 0
        for shard in range(n_shards):
            name = f"train-{shard:05d}-of-{n_shards:05d}.parquet"
            with pq.ParquetWriter(tmp / "data" / name, schema, compression="zstd") as writer:
                batch: list[dict] = []
                for index in range(shard * rows_per_shard, min(len(data), (shard + 1) * rows_per_shard)):
                    sample = data[index]
                    batch.append(rows(sample))
                    entries.append({"row": index, "sample": sample.id, "tooth": sample.tooth_fdi,
                                    "shard": name})
                    done += 1
                    if len(batch) == 8:  # row groups of 8 samples: bounded memory, cheap random access
                        writer.write_table(table(batch))
                        batch = []
                    if progress:
                        progress(done, len(data))
                if batch:
                    writer.write_table(table(batch))
        (tmp / "README.md").write_text(_CARD.format(name=data.root.name, n=len(data), version=__version__,
                                                    columns=", ".join(f.name for f in schema)))
        _export_json(tmp, "hf", data, entries, skipped, columns=[f.name for f in schema])
        return _finish("hf", out, tmp, len(data), skipped)


def export(dataset: Dataset | str | os.PathLike, out: str | os.PathLike, *, format: str,
           **options: Any) -> ExportResult:
    """`export_bop`, `export_coco` or `export_hf` by name.

    Raises
    ------
    InputError
        If `format` is not one of `FORMATS` (and as the chosen export raises).
    """
    exporters = {"bop": export_bop, "coco": export_coco, "hf": export_hf}
    if format not in exporters:
        raise InputError(f"unknown export format {format!r}; expected one of {', '.join(FORMATS)}")
    return exporters[format](dataset, out, **options)
