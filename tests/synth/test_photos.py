"""Real photographs as samples (synth.photos): regions from boundary lines, silhouettes, matching,
the camera refinement, the fit reader, and an import of a real photo checked independently."""

from __future__ import annotations

import json

import cv2
import h5py
import numpy as np
import pytest
import trimesh

from synth.core.camera import Camera
from synth.core.dataset import SAMPLE_FILES, read_manifest, verify
from synth.core.errors import InputError
from synth.core.meshio import load_mesh
from synth.photos import (PHOTO_SAMPLE_FILES, boundary_regions, import_photos, match_regions,
                          outline_distances, read_fit, read_fit_teeth, refine_camera, silhouette)

K = np.array([[800.0, 0.0, 320.0], [0.0, 800.0, 240.0], [0.0, 0.0, 1.0]])


def _camera(T: np.ndarray | None = None) -> Camera:
    return Camera(640, 480, K.copy(), np.zeros(5), np.eye(4) if T is None else T)


def test_regions_are_the_closed_outlines_with_their_lines_and_without_the_background():
    lines = np.zeros((300, 400), np.uint8)
    cv2.circle(lines, (100, 150), 60, 255, 3)
    cv2.circle(lines, (280, 150), 40, 255, 3)
    cv2.line(lines, (0, 10), (399, 10), 255, 3)  # an open line: what it cuts off touches the border
    regions = boundary_regions(lines, min_region_px=200)
    assert regions.max() == 2
    areas = sorted(np.count_nonzero(regions == r) for r in (1, 2))
    # each region reaches to about the middle of its line: radius 40 and 60 +- 1.5 px
    for area, radius in zip(areas, (40, 60)):
        assert np.pi * (radius - 1.5) ** 2 < area < np.pi * (radius + 1.5) ** 2
    assert regions[150, 100] != regions[150, 280] and regions[5, 5] == 0 and regions[150, 200] == 0


def test_a_boundary_without_lines_is_refused():
    with pytest.raises(InputError, match="no line pixels"):
        boundary_regions(np.zeros((50, 50), np.uint8))


def test_the_silhouette_of_a_sphere_has_the_analytic_area():
    r, d = 5.0, 60.0
    sphere = trimesh.creation.icosphere(subdivisions=5, radius=r)
    sphere.apply_translation([0, 0, d])
    mask = silhouette(sphere, _camera())
    # a sphere seen from distance d subtends a cone of half-angle asin(r / d): on the axis, a disc of
    # radius f tan(asin(r / d)) = f r / sqrt(d^2 - r^2)
    radius = K[0, 0] * r / np.sqrt(d * d - r * r)
    assert mask.sum() == pytest.approx(np.pi * radius ** 2, rel=0.02)
    ys, xs = np.nonzero(mask)
    assert xs.mean() == pytest.approx(K[0, 2], abs=0.5) and ys.mean() == pytest.approx(K[1, 2], abs=0.5)


def test_a_mesh_behind_the_camera_is_refused():
    box = trimesh.creation.box(extents=(1, 1, 1))
    with pytest.raises(InputError, match="behind the camera"):
        silhouette(box, _camera())


def test_matching_pairs_each_shape_with_its_region_whatever_the_labels():
    regions = np.zeros((100, 100), np.int32)
    regions[10:40, 10:40], regions[50:90, 50:90], regions[60:70, 5:15] = 3, 1, 2
    shapes = {26: np.zeros((100, 100), bool), 27: np.zeros((100, 100), bool), 36: np.zeros((100, 100), bool)}
    shapes[26][12:42, 8:40] = True
    shapes[27][52:90, 50:88] = True
    shapes[36][0:5, 90:100] = True  # overlaps nothing
    matched = match_regions(regions, shapes, min_iou=0.5)
    assert set(matched) == {26, 27}
    assert matched[26][0] == 3 and matched[27][0] == 1
    assert matched[26][1] == pytest.approx(28 * 30 / (30 * 30 + 30 * 32 - 28 * 30))


def test_outline_distance_of_a_shifted_square_is_the_shift():
    a = np.zeros((100, 100), bool)
    a[20:60, 20:60] = True
    b = np.roll(a, 3, axis=1)
    d = outline_distances(a, b)
    # the left and right edges are 3 px off, the top and bottom 0 px (they overlap): median of a mix
    assert d["p90_px"] == pytest.approx(3.0, abs=0.01)
    assert outline_distances(a, a)["median_px"] == 0.0


def test_refinement_recovers_a_perturbed_camera_from_outlines():
    meshes = []
    for x, y, r in ((-6, 0, 4.0), (5, 2, 3.0), (0, -7, 3.5)):
        m = trimesh.creation.capsule(height=3.0, radius=r, count=[24, 24])
        m.apply_transform(trimesh.transformations.rotation_matrix(0.4 * x, [1, 0.3, 0]))
        m.apply_translation([x, y, 0])
        meshes.append(m)
    truth = np.eye(4)
    truth[:3, :3] = cv2.Rodrigues(np.array([0.1, -0.05, 0.02]))[0]
    truth[:3, 3] = [0.5, -0.3, 70.0]
    regions = [silhouette(m, _camera(truth)) for m in meshes]
    start = truth.copy()
    start[:3, :3] = cv2.Rodrigues(np.array([0.12, -0.03, 0.0]))[0]
    start[:3, 3] = [1.5, 0.4, 67.0]
    before = np.mean([outline_distances(silhouette(m, _camera(start)), r)["median_px"]
                      for m, r in zip(meshes, regions)])
    refined, history = refine_camera(_camera(start), meshes, regions)
    after = np.mean([outline_distances(silhouette(m, refined), r)["median_px"]
                     for m, r in zip(meshes, regions)])
    assert before > 8 and after < 1.0
    assert history[-1] < history[0]
    assert np.abs(refined.T_cam_world[:3, 3] - truth[:3, 3]).max() < 0.5


def _fit_file(path, **changes):
    data = {"FOCLTH": np.array([90.0, 100.0]), "DPIX": np.array([0.1, 0.1]), "U0": np.array([400.0, 390.0]),
            "V0": np.array([300.0, 310.0]), "EX_RXYZ": np.zeros((2, 3)),
            "EX_TXYZ": np.array([[0, 0, 70.0]] * 2), "UPPER_PRED": np.zeros((14, 10, 3))}
    data.update(changes)
    with h5py.File(path, "w") as h5:
        group = h5.create_group("EMOPT")
        for key, value in data.items():
            if value is not None:
                group[key] = value
    return path


def test_the_fit_reader_scales_intrinsics_and_names_what_is_wrong(tmp_path):
    cams = read_fit(_fit_file(tmp_path / "a.h5"))
    assert len(cams) == 2 and cams[1].f_px == pytest.approx(1000.0)
    assert np.allclose(cams[0].K((1440, 1080)), [[1620.0, 0, 720.0], [0, 1620.0, 540.0], [0, 0, 1]])
    with pytest.raises(InputError, match="aspect ratio"):
        cams[0].K((1280, 720))
    with pytest.raises(InputError, match="lacks \\['V0'\\]"):
        read_fit(_fit_file(tmp_path / "b.h5", V0=None))
    with pytest.raises(InputError, match="EX_TXYZ has shape"):
        read_fit(_fit_file(tmp_path / "c.h5", EX_TXYZ=np.zeros((2, 2))))
    (tmp_path / "d.h5").write_text("not hdf5")
    with pytest.raises(InputError, match="cannot be read as HDF5"):
        read_fit(tmp_path / "d.h5")
    teeth = read_fit_teeth(tmp_path / "a.h5")
    assert sorted(teeth) == [11, 12, 13, 14, 15, 16, 17, 21, 22, 23, 24, 25, 26, 27]


@pytest.fixture(scope="module")
def lower_photo(tmp_path_factory, sjtu_photos_dir, sjtu_crowns_dir):
    out = tmp_path_factory.mktemp("photos") / "real"
    analyses = import_photos([(1, sjtu_photos_dir / "photo_1.png", sjtu_photos_dir / "boundary_1.png")],
                             sjtu_photos_dir / "fit-tag0.h5", sjtu_crowns_dir, out, teeth=[36, 46])
    return out, analyses[0]


def test_a_real_photo_matches_every_tooth_and_the_refined_camera_meets_the_boundaries(lower_photo):
    _, analysis = lower_photo
    assert analysis.arch == "lower" and sorted(analysis.teeth) == [31, 32, 33, 34, 35, 36, 37,
                                                                    41, 42, 43, 44, 45, 46, 47]
    assert analysis.unmatched_regions == []
    # the fit's camera belongs to the fit's own (smaller) arch: the real crowns land over 10 px off;
    # refined to the real crowns' outlines, a few pixels
    assert analysis.fit_median_outline_px > 10
    assert analysis.median_outline_px < 5


def test_a_real_sample_is_a_dataset_sample_its_camera_projects_its_crown_onto_its_mask(lower_photo):
    out, analysis = lower_photo
    assert verify(out).ok
    records = read_manifest(out)
    assert [r["id"] for r in records] == ["photo1-36", "photo1-46"]
    info = json.loads((out / "dataset.json").read_text())
    assert info["kind"] == "photo" and tuple(info["sample_files"]) == PHOTO_SAMPLE_FILES
    sample = out / "samples" / "photo1-46"
    assert {p.name for p in sample.iterdir()} == set(PHOTO_SAMPLE_FILES) | {".sample.json"}
    assert not set(SAMPLE_FILES) - set(PHOTO_SAMPLE_FILES) & {p.name for p in sample.iterdir()}
    camera = Camera.load(sample / "camera.json")
    crown = load_mesh(sample / "tooth.ply", units="mm")
    # an independent projection: OpenCV's own, of the crown's vertices
    rvec = cv2.Rodrigues(camera.T_cam_world[:3, :3])[0]
    uv = cv2.projectPoints(crown.vertices, rvec, camera.T_cam_world[:3, 3], camera.K, None)[0].reshape(-1, 2)
    mask = cv2.imread(str(sample / "mask.png"), cv2.IMREAD_GRAYSCALE) > 0
    hull = np.zeros_like(mask, np.uint8)
    cv2.fillConvexPoly(hull, cv2.convexHull(np.round(uv).astype(np.int32)), 1)
    iou = np.count_nonzero(mask & (hull > 0)) / np.count_nonzero(mask | (hull > 0))
    assert iou > 0.75
    labels = cv2.imread(str(sample / "labels.png"), cv2.IMREAD_UNCHANGED)
    assert labels.dtype == np.uint16 and set(np.unique(labels)) == {0} | set(analysis.teeth)
    assert np.array_equal(labels == 46, mask)
    # the tooth frame: origin at the crown's centre, +Z occlusal, so the camera looks down on it
    assert abs(crown.vertices.mean(axis=0)).max() < 1.5
    assert (camera.T_cam_world[:3, :3] @ [0, 0, 1])[2] < -0.5


def test_an_import_refuses_a_fit_index_it_does_not_hold(tmp_path, sjtu_photos_dir, sjtu_crowns_dir):
    with pytest.raises(InputError, match="fit index 7"):
        import_photos([(7, sjtu_photos_dir / "photo_1.png", sjtu_photos_dir / "boundary_1.png")],
                      sjtu_photos_dir / "fit-tag0.h5", sjtu_crowns_dir, tmp_path / "x")
    assert not (tmp_path / "x").exists()


def test_the_photo_commands_check_and_refuse_with_one_line(tmp_path, capsys, sjtu_photos_dir,
                                                           sjtu_crowns_dir):
    from synth.cli import main

    assert main(["photo", "check", str(sjtu_photos_dir), "--crowns", str(sjtu_crowns_dir), "--photos", "1",
                 "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report[0]["photo"] == 1 and report[0]["median_outline_px"] < 5 and len(report[0]["teeth"]) == 14
    assert main(["photo", "import", str(tmp_path), "--crowns", str(sjtu_crowns_dir),
                 "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert "holds 0 .h5 files; name the fit with --fit" in err and "Traceback" not in err


def test_a_frontal_photo_shows_both_arches_the_lower_through_the_fits_relation(sjtu_photos_dir,
                                                                               sjtu_crowns_dir):
    from synth.photos import analyse_photo, crowns_in_local_frames, read_fit_relation

    fit = sjtu_photos_dir / "fit-tag0.h5"
    analysis = analyse_photo(4, sjtu_photos_dir / "photo_4.png", sjtu_photos_dir / "boundary_4.png",
                             read_fit(fit)[4], crowns_in_local_frames(sjtu_crowns_dir),
                             relation=read_fit_relation(fit))
    assert analysis.arch == "upper+lower" and analysis.arches["lower"].relative
    assert any(t < 30 for t in analysis.teeth) and any(t > 30 for t in analysis.teeth)
    assert analysis.median_outline_px < analysis.fit_median_outline_px


def test_a_crop_of_a_real_boundary_gives_the_same_tooth_region(lower_photo, sjtu_photos_dir):
    out, _ = lower_photo
    mask = cv2.imread(str(out / "samples" / "photo1-46" / "mask.png"), cv2.IMREAD_GRAYSCALE) > 0
    ys, xs = np.nonzero(mask)
    y0, y1, x0, x1 = ys.min() - 40, ys.max() + 40, xs.min() - 40, xs.max() + 40
    lines = cv2.imread(str(sjtu_photos_dir / "boundary_1.png"), cv2.IMREAD_UNCHANGED)[y0:y1, x0:x1, :3]
    regions = boundary_regions(lines)
    # the tooth's whole outline lies inside the crop: its region is the one from the full image, up to
    # the shared lines, which it no longer splits with the neighbours the crop cuts off
    label = np.bincount(regions[mask[y0:y1, x0:x1]]).argmax()
    crop = regions == label
    iou = np.count_nonzero(crop & mask[y0:y1, x0:x1]) / np.count_nonzero(crop | mask[y0:y1, x0:x1])
    assert label > 0 and iou > 0.97
