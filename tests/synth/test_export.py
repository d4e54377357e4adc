"""Dataset export (synth.export): each format read back by its own reader and checked against the
source; BOP's undistortion against OpenCV's projection of the delivered camera; the refusals."""

from __future__ import annotations

import json
import re
import shutil

import cv2
import numpy as np
import pytest
import trimesh
from scipy.spatial.distance import pdist

from synth import Dataset
from synth.cli import main
from synth.core.dataset import DatasetWriter, SampleFile
from synth.core.errors import InputError
from synth.export import export, export_bop, export_coco, export_hf, rle_encode

from ..conftest import REPO

_CRITERIA = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 200, 1e-12)
# pycocotools 2.0.11's mask.decode under numpy 2 (its own code, not the export's)
pytestmark = pytest.mark.filterwarnings("ignore:__array__ implementation doesn't accept a copy:DeprecationWarning")


@pytest.fixture(scope="module")
def photo_dataset(tiny_dataset, tmp_path_factory):
    """A dataset of the real-photograph kind (no diffuse, highlight, depth or normals, no distortion)
    made from the tiny renders; its two samples show the same crown."""
    from synth.core.camera import Camera
    from synth.photos import PHOTO_SAMPLE_FILES

    root = tmp_path_factory.mktemp("photo") / "ds"
    source = Dataset(tiny_dataset)
    writer = DatasetWriter(root, {"kind": "photo", "sample_files": [str(f) for f in PHOTO_SAMPLE_FILES]})
    for i, sample in enumerate([source[0], source[1]]):
        cam = sample.camera
        camera = Camera(cam.width, cam.height, cam.K, np.zeros(5), cam.T_cam_world)
        files = {SampleFile.IMAGE: sample.image, SampleFile.MASK: sample.mask.astype(np.uint8) * 255,
                 SampleFile.LABELS: sample.labels, SampleFile.CAMERA: camera.to_dict(),
                 SampleFile.TOOTH: source[0].tooth, SampleFile.SCENE: {"kind": "photo"}}
        writer.write_sample(f"photo{i}-{sample.tooth_fdi}", files,
                            {"tooth": sample.tooth_fdi, "view": i, "kind": "photo"})
    return root


def _read_png(path) -> np.ndarray:
    image = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    assert image is not None, path
    return image


def _pinhole_to_delivered(camera) -> tuple[np.ndarray, np.ndarray]:
    """(H, W, 2) float64: where each pinhole pixel centre (same K) lies in the delivered image,
    by cv2.projectPoints of its ray; (H, W) bool: pixels whose nearest source pixel is a tie."""
    v, u = np.mgrid[0:camera.height, 0:camera.width].astype(np.float64)
    K = camera.K
    rays = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], -1)
    uv, _ = cv2.projectPoints(rays.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), K, camera.dist)
    uv = uv.reshape(camera.height, camera.width, 2)
    frac = uv - np.floor(uv)
    return uv, (np.abs(frac - 0.5) < 1e-3).any(axis=-1)


def _nearest(image: np.ndarray, uv: np.ndarray) -> np.ndarray:
    x, y = np.rint(uv[..., 0]).astype(int), np.rint(uv[..., 1]).astype(int)
    inside = (x >= 0) & (x < image.shape[1]) & (y >= 0) & (y < image.shape[0])
    out = np.zeros(uv.shape[:2] + image.shape[2:], image.dtype)
    out[inside] = image[y[inside], x[inside]]
    return out


def _no_leftovers(parent) -> bool:
    return not any(p.name.endswith(".export-partial") for p in parent.iterdir())


def test_bop_export_is_the_undistorted_pinhole_ground_truth(tiny_dataset, tmp_path):
    data = Dataset(tiny_dataset)
    result = export_bop(data, tmp_path / "bop")
    assert result.format == "bop" and result.n_samples == 3 and result.counts["train_pbr/000000/rgb"] == 3
    assert result.counts["models"] == 4 and any("normals.exr" in s for s in result.skipped)
    root = tmp_path / "bop"
    scene = root / "train_pbr" / "000000"
    cameras, gts, infos = (json.loads((scene / f"{n}.json").read_text())
                           for n in ("scene_camera", "scene_gt", "scene_gt_info"))
    models_info = json.loads((root / "models" / "models_info.json").read_text())
    root_camera = json.loads((root / "camera.json").read_text())
    assert root_camera["width"] == data[0].camera.width and root_camera["fx"] == data[0].camera.K[0, 0]
    obj_ids = [gts[str(i)][0]["obj_id"] for i in range(len(data))]
    assert obj_ids == [1, 2, 3]  # three individuals: three objects
    for im_id, sample in enumerate(data):
        cam = sample.camera
        K = np.reshape(cameras[str(im_id)]["cam_K"], (3, 3))
        scale = cameras[str(im_id)]["depth_scale"]
        R = np.reshape(gts[str(im_id)][0]["cam_R_m2c"], (3, 3))
        t = np.asarray(gts[str(im_id)][0]["cam_t_m2c"])
        model = trimesh.load(root / "models" / f"obj_{obj_ids[im_id]:06d}.ply", process=False)
        assert np.array_equal(model.vertices, sample.tooth.vertices)
        # a point's pinhole projection is where OpenCV undistorts its distorted projection to
        p = model.vertices @ R.T + t
        pinhole = (p[:, :2] / p[:, 2:]) * [K[0, 0], K[1, 1]] + K[:2, 2]
        delivered, _ = cv2.projectPoints(model.vertices, cv2.Rodrigues(cam.T_cam_world[:3, :3])[0],
                                         cam.T_cam_world[:3, 3], cam.K, cam.dist)
        undone = cv2.undistortPointsIter(delivered, cam.K, cam.dist, None, cam.K, _CRITERIA).reshape(-1, 2)
        assert np.abs(undone - pinhole).max() < 1e-6
        # the maps: each pinhole pixel holds what the delivered image shows on its ray
        uv, tie = _pinhole_to_delivered(cam)
        visib = _read_png(scene / "mask_visib" / f"{im_id:06d}_000000.png") > 0
        expected = _nearest(sample.mask, uv)
        assert np.array_equal(visib[~tie], expected[~tie]) and visib.sum() > 100
        depth = _read_png(scene / "depth" / f"{im_id:06d}.png")
        assert depth.dtype == np.uint16
        z = _nearest(sample.depth, uv)
        assert np.abs(depth * scale - z)[~tie].max() <= scale / 2 + 1e-4 and np.array_equal(depth > 0, z > 0)
        rgb = _read_png(scene / "rgb" / f"{im_id:06d}.png")[..., ::-1]
        reference = cv2.remap(sample.image, uv[..., 0].astype(np.float32), uv[..., 1].astype(np.float32),
                              cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
        assert np.abs(rgb.astype(int) - reference).max() <= 1
        # the silhouette: holds mask_visib, and lies between OpenCV's filled triangles shrunk by a
        # pixel and those triangles (cv2.fillConvexPoly also fills pixels its edges touch)
        mask = _read_png(scene / "mask" / f"{im_id:06d}_000000.png") > 0
        assert not (visib & ~mask).any()
        filled = np.zeros(mask.shape, np.uint8)
        for triangle in np.rint(pinhole[model.faces] * 256).astype(np.int32):
            cv2.fillConvexPoly(filled, triangle, 1, cv2.LINE_8, 8)
        assert not (mask & ~(filled > 0) & ~visib).any()
        assert not (cv2.erode(filled, np.ones((3, 3), np.uint8)) & ~mask).any()
        info = infos[str(im_id)][0]
        ys, xs = np.nonzero(visib)
        assert info["bbox_visib"] == [xs.min(), ys.min(), xs.max() - xs.min(), ys.max() - ys.min()]
        assert info["px_count_visib"] == visib.sum() and info["px_count_all"] == mask.sum()  # all in view
        ys, xs = np.nonzero(mask)
        assert info["bbox_obj"] == [xs.min(), ys.min(), xs.max() - xs.min(), ys.max() - ys.min()]
        assert info["px_count_valid"] == (mask & (depth > 0)).sum()
        assert info["visib_fract"] == pytest.approx(visib.sum() / mask.sum())
        meta = models_info[str(obj_ids[im_id])]
        assert meta["diameter"] == pytest.approx(pdist(model.convex_hull.vertices).max(), abs=1e-9)
        assert meta["min_z"] == pytest.approx(model.vertices[:, 2].min())
        assert meta["size_x"] == pytest.approx(np.ptp(model.vertices[:, 0]))
    record = json.loads((root / "toothbench_export.json").read_text())
    assert [e["sample"] for e in record["samples"]] == data.ids and record["depth_scale_mm"] == 0.01


def test_bop_export_of_photographs_copies_the_images_and_shares_a_crown(photo_dataset, tmp_path):
    result = export_bop(photo_dataset, tmp_path / "bop")
    scene = tmp_path / "bop" / "train_real" / "000000"
    assert not (scene / "depth").exists() and any("depth.exr" in s and "no depth/" in s for s in result.skipped)
    gts = json.loads((scene / "scene_gt.json").read_text())
    assert [gts[k][0]["obj_id"] for k in ("0", "1")] == [1, 1] and result.counts["models"] == 2
    data = Dataset(photo_dataset)
    for im_id, sample in enumerate(data):
        assert (scene / "rgb" / f"{im_id:06d}.png").read_bytes() == (sample.folder / "image.png").read_bytes()
        assert np.array_equal(_read_png(scene / "mask_visib" / f"{im_id:06d}_000000.png") > 0, sample.mask)
    assert "px_count_valid" not in json.loads((scene / "scene_gt_info.json").read_text())["0"][0]


def test_bop_refuses_a_depth_beyond_16_bits_and_leaves_nothing(tiny_dataset, tmp_path):
    with pytest.raises(InputError, match=r"beyond the 6\.55 mm a 16-bit PNG holds.*larger --depth-scale"):
        export_bop(tiny_dataset, tmp_path / "bop", depth_scale_mm=0.0001)
    assert not (tmp_path / "bop").exists() and _no_leftovers(tmp_path)
    with pytest.raises(InputError, match="depth_scale_mm is -1; expected a positive number"):
        export_bop(tiny_dataset, tmp_path / "bop", depth_scale_mm=-1)
    with pytest.raises(InputError, match="split '../x' must be a plain name"):
        export_bop(tiny_dataset, tmp_path / "bop", split="../x")


def test_rle_matches_pycocotools_byte_for_byte():
    mask_util = pytest.importorskip("pycocotools.mask", reason="pip install pycocotools")
    rng = np.random.default_rng(0)
    cases = [rng.random((37, 53)) < p for p in (0.02, 0.5, 0.98)]
    cases += [np.zeros((4, 5), bool), np.ones((4, 5), bool), np.eye(6, dtype=bool)]
    blob = np.zeros((72, 128), bool)
    blob[10:50, 20:90] = True
    cases.append(blob)
    for mask in cases:
        ours = rle_encode(mask)
        theirs = mask_util.encode(np.asfortranarray(mask.astype(np.uint8)))
        assert ours["counts"] == theirs["counts"].decode("ascii") and ours["size"] == list(theirs["size"])
        assert np.array_equal(mask_util.decode({"size": ours["size"], "counts": ours["counts"]}), mask)


def test_coco_export_reads_back_with_pycocotools(tiny_dataset, tmp_path):
    coco_mod = pytest.importorskip("pycocotools.coco", reason="pip install pycocotools")
    from pycocotools import mask as mask_util
    from pycocotools.cocoeval import COCOeval

    data = Dataset(tiny_dataset)
    result = export_coco(data, tmp_path / "coco", gingiva=True)
    assert result.counts["images"] == 3 and not any("gingiva" in s for s in result.skipped)
    api = coco_mod.COCO(str(tmp_path / "coco" / "annotations.json"))
    assert api.loadCats([26])[0] == {"id": 26, "name": "tooth 26", "supercategory": "tooth"}
    for image in api.loadImgs(api.getImgIds()):
        sample = data[image["toothbench_sample"]]
        assert (tmp_path / "coco" / "images" / image["file_name"]).read_bytes() == \
            (sample.folder / "image.png").read_bytes()
        assert np.allclose(image["toothbench_camera"]["dist"], sample.camera.dist)
        anns = api.loadAnns(api.getAnnIds(imgIds=[image["id"]]))
        values = [int(v) for v in np.unique(sample.labels) if v >= 1]
        assert sorted(a["category_id"] for a in anns) == values
        for ann in anns:
            region = sample.labels == ann["category_id"]
            assert np.array_equal(api.annToMask(ann), region) and ann["iscrowd"] == 0
            assert ann["area"] == region.sum() == mask_util.area(ann["segmentation"])
            assert ann["bbox"] == mask_util.toBbox(ann["segmentation"]).tolist()
            assert ann["target"] == (ann["category_id"] == sample.tooth_fdi == image["target_fdi"])
        assert np.array_equal(api.annToMask(next(a for a in anns if a["target"])), sample.mask)
    # the annotations scored as detections of themselves: iscrowd 0 with RLE is evaluated, AP 1
    results = [{"image_id": a["image_id"], "category_id": a["category_id"], "segmentation": a["segmentation"],
                "score": 1.0} for a in api.loadAnns(api.getAnnIds())]
    evaluation = COCOeval(api, api.loadRes(results), "segm")
    evaluation.evaluate()
    evaluation.accumulate()
    evaluation.summarize()
    assert evaluation.stats[0] == pytest.approx(1.0)


def test_coco_refuses_labels_that_are_no_teeth(tiny_dataset, tmp_path):
    copy = tmp_path / "ds"
    shutil.copytree(tiny_dataset, copy)
    sample = Dataset(copy)[1]
    labels = sample.labels.copy()
    labels[0, 0] = 99
    cv2.imwrite(str(sample.folder / "labels.png"), labels)
    with pytest.raises(InputError, match=r"sample 000001: labels.png holds \[99\]; expected 0 .* FDI numbers"):
        export_coco(copy, tmp_path / "coco")
    assert not (tmp_path / "coco").exists() and _no_leftovers(tmp_path)


@pytest.fixture()
def hf_datasets(tmp_path, monkeypatch):
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    monkeypatch.setenv("HF_DATASETS_OFFLINE", "1")
    datasets = pytest.importorskip("datasets", reason="pip install datasets")
    monkeypatch.setattr(datasets.config, "HF_DATASETS_CACHE", tmp_path / "hf-cache")
    return datasets


def test_hf_export_loads_with_datasets_equal_to_the_source(tiny_dataset, tmp_path, hf_datasets):
    data = Dataset(tiny_dataset)
    result = export_hf(data, tmp_path / "hf", rows_per_shard=2)
    assert result.counts["data"] == 2 and result.skipped == ()
    files = sorted(str(p) for p in (tmp_path / "hf" / "data").glob("*.parquet"))
    assert [p.rsplit("/", 1)[1] for p in files] == ["train-00000-of-00002.parquet", "train-00001-of-00002.parquet"]
    by_files = hf_datasets.load_dataset("parquet", data_files=files, split="train")
    by_folder = hf_datasets.load_dataset(str(tmp_path / "hf"), split="train")
    assert by_files.features == by_folder.features and len(by_folder) == 3
    assert type(by_folder.features["image"]).__name__ == "Image"
    assert type(by_folder.features["depth"]).__name__ == "Array2D"
    arrays = by_folder.with_format("numpy")
    for i, sample in enumerate(data):
        row, numeric = by_folder[i], arrays[i]
        assert (row["id"], row["tooth"], row["view"], row["seed"]) == \
            (sample.id, sample.tooth_fdi, sample.record["view"], sample.record["seed"])
        assert np.array_equal(np.asarray(row["image"]), sample.image)
        assert np.array_equal(np.asarray(row["diffuse"]), sample.diffuse)
        assert np.array_equal(np.asarray(row["mask"]) > 0, sample.mask)
        assert np.array_equal(np.asarray(row["highlight"]) > 0, sample.highlight)
        labels = np.asarray(row["labels"])
        assert labels.dtype == np.uint16 and np.array_equal(labels, sample.labels)
        assert numeric["depth"].dtype == np.float32 and np.array_equal(numeric["depth"], sample.depth)
        assert np.array_equal(numeric["normals"], sample.normals)
        assert row["camera"]["K"] == sample.camera.K.tolist()
        assert row["camera"]["T_cam_world"] == sample.camera.T_cam_world.tolist()
        assert row["camera"]["dist"] == sample.camera.dist.tolist()
        assert row["tooth_ply"] == (sample.folder / "tooth.ply").read_bytes()
        assert json.loads(row["scene"]) == sample.scene and json.loads(row["record"]) == sample.record


def test_hf_export_of_photographs_has_no_columns_for_what_they_lack(photo_dataset, tmp_path, hf_datasets):
    result = export_hf(photo_dataset, tmp_path / "hf")
    assert any("depth.exr" in s for s in result.skipped)
    loaded = hf_datasets.load_dataset(str(tmp_path / "hf"), split="train")
    assert "depth" not in loaded.features and "diffuse" not in loaded.features
    sample = Dataset(photo_dataset)[1]
    assert loaded[1]["seed"] is None and np.array_equal(np.asarray(loaded[1]["labels"]), sample.labels)


def test_refusals_name_the_problem_and_touch_nothing(tiny_dataset, tmp_path):
    with pytest.raises(InputError, match="is not a dataset"):
        export_bop(tmp_path, tmp_path / "out")
    full = tmp_path / "full"
    full.mkdir()
    (full / "keep.txt").write_text("mine")
    for fmt in ("bop", "coco", "hf"):
        with pytest.raises(InputError, match="is not empty; export into a new or empty folder"):
            export(tiny_dataset, full, format=fmt)
    assert [p.name for p in full.iterdir()] == ["keep.txt"]
    with pytest.raises(InputError, match="unknown export format 'xml'; expected one of bop, coco, hf"):
        export(tiny_dataset, tmp_path / "out", format="xml")
    with pytest.raises(InputError, match="is inside the dataset"):
        export_coco(tiny_dataset, tiny_dataset / "coco")
    with pytest.raises(InputError, match="exists and is not a folder"):
        export_coco(tiny_dataset, full / "keep.txt")
    with pytest.raises(InputError, match="rows_per_shard is 0; expected a positive integer"):
        export_hf(tiny_dataset, tmp_path / "out", rows_per_shard=0)
    empty = tmp_path / "empty"
    empty.mkdir()
    export_coco(tiny_dataset, empty)  # an empty folder is replaced by the export
    assert (empty / "annotations.json").is_file() and _no_leftovers(tmp_path)


def _copy_sample(sample, *, width=None, drop=()):
    """A sample's files as arrays for `DatasetWriter`, cropped to `width` columns."""
    from synth.core.camera import Camera

    cam = sample.camera
    w = width or cam.width
    files = {SampleFile.IMAGE: sample.image, SampleFile.DIFFUSE: sample.diffuse,
             SampleFile.HIGHLIGHT: sample.highlight.astype(np.uint8) * 255,
             SampleFile.MASK: sample.mask.astype(np.uint8) * 255, SampleFile.LABELS: sample.labels,
             SampleFile.DEPTH: sample.depth, SampleFile.NORMALS: sample.normals}
    files = {k: np.ascontiguousarray(v[:, :w]) for k, v in files.items()}
    files.update({SampleFile.CAMERA: Camera(w, cam.height, cam.K, cam.dist, cam.T_cam_world).to_dict(),
                  SampleFile.TOOTH: sample.tooth, SampleFile.SCENE: sample.scene})
    return {k: v for k, v in files.items() if k not in drop}


def test_samples_that_break_their_datasets_promises_are_named(tiny_dataset, tmp_path):
    source = Dataset(tiny_dataset)
    # maps of another size than camera.json says
    copy = tmp_path / "ds"
    shutil.copytree(tiny_dataset, copy)
    cv2.imwrite(str(copy / "samples" / "000002" / "mask.png"), np.zeros((72, 129), np.uint8))
    with pytest.raises(InputError, match=r"sample 000002: mask.png is \(72, 129\), expected \(72, 128\) to "
                                         "match camera.json"):
        export_bop(copy, tmp_path / "bop")
    # samples of two sizes: an Array2D column has one shape
    sizes = tmp_path / "sizes"
    writer = DatasetWriter(sizes, {"scene": "two sizes"})
    writer.write_sample("a", _copy_sample(source[0]), {"tooth": 26, "view": 1, "seed": [3, 0]})
    writer.write_sample("b", _copy_sample(source[1], width=120), {"tooth": 26, "view": 1, "seed": [3, 1]})
    with pytest.raises(InputError, match=r"sample b: depth.exr is \(72, 120\), expected \(72, 128\) as "
                                         "sample a's"):
        export_hf(sizes, tmp_path / "hf")
    # a file that dataset.json promises and a sample lacks
    lacking = tmp_path / "lacking"
    writer = DatasetWriter(lacking, {"kind": "photo", "sample_files": ["image.png", "mask.png", "labels.png",
                                                                        "camera.json", "tooth.ply", "scene.json"]})
    files = _copy_sample(source[0], drop=(SampleFile.DIFFUSE, SampleFile.HIGHLIGHT, SampleFile.DEPTH,
                                          SampleFile.NORMALS, SampleFile.SCENE))
    writer.write_sample("p", files, {"tooth": 26, "view": 0})
    with pytest.raises(InputError, match="sample p has no scene.json .*run 'toothbench verify'"):
        export_hf(lacking, tmp_path / "hf")
    # a dataset without samples
    empty = tmp_path / "none"
    empty.mkdir()
    (empty / "dataset.json").write_text("{}")
    (empty / "manifest.jsonl").write_text("")
    with pytest.raises(InputError, match="holds no complete sample"):
        export_coco(empty, tmp_path / "coco")
    assert _no_leftovers(tmp_path)


def test_an_out_folder_filled_during_the_export_is_not_replaced(tiny_dataset, tmp_path):
    out = tmp_path / "coco"
    out.mkdir()

    def intrude(done, total):
        (out / "theirs.txt").write_text("written meanwhile")

    with pytest.raises(InputError, match="could not be replaced by the export .*write into it meanwhile"):
        export_coco(tiny_dataset, out, progress=intrude)
    assert [p.name for p in out.iterdir()] == ["theirs.txt"] and _no_leftovers(tmp_path)


def test_an_interrupted_export_leaves_no_folder(tiny_dataset, tmp_path):
    def interrupt(done, total):
        if done == 2:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        export_hf(tiny_dataset, tmp_path / "hf", progress=interrupt)
    assert not (tmp_path / "hf").exists() and _no_leftovers(tmp_path)


def test_the_command_exports_and_reports_what_it_left_out(tiny_dataset, tmp_path, capsys):
    out = tmp_path / "bop"
    assert main(["export", str(tiny_dataset), "--format", "bop", "--out", str(out), "--split", "train"]) == 0
    err = capsys.readouterr().err
    assert "3 samples exported as bop" in err and "left out: labels.png" in err
    assert (out / "train" / "000000" / "scene_gt.json").is_file()
    assert main(["export", str(tiny_dataset), "--format", "coco", "--out", str(out)]) == 2
    assert "is not empty" in capsys.readouterr().err
    assert main(["export", str(tmp_path / "nothing"), "--format", "hf", "--out", str(tmp_path / "hf")]) == 2
    assert "is not a dataset" in capsys.readouterr().err
    with pytest.raises(SystemExit) as stop:
        main(["export", str(tiny_dataset), "--format", "xml", "--out", str(tmp_path / "x")])
    assert stop.value.code == 2 and "invalid choice: 'xml'" in capsys.readouterr().err


def test_the_readmes_export_example_runs(tiny_dataset, tmp_path, hf_datasets):
    pytest.importorskip("pycocotools", reason="pip install pycocotools")
    text = (REPO / "README.md").read_text(encoding="utf-8")
    section = text.split("## Exporting", 1)[1].split("\n## ", 1)[0]
    code = re.search(r"```python\n(.*?)```", section, re.DOTALL).group(1)
    code = code.replace('"data26"', repr(str(tiny_dataset))).replace('"data26-', f'"{tmp_path}/data26-')
    exec(compile(code, "README", "exec"), {})  # noqa: S102 (the README's own example)
    assert (tmp_path / "data26-bop" / "train_pbr" / "000000" / "scene_gt.json").is_file()
