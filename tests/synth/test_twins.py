"""Digital twins (synth.twins): the real crown, its real neighbours, the photo's camera, rendered."""

from __future__ import annotations

import numpy as np
import pytest

from synth.core.camera import Camera
from synth.core.dataset import read_manifest, verify
from synth.core.errors import InputError
from synth.photos import crowns_in_local_frames, import_photos
from synth.scene_config import load_scene
from synth.twins import render_twins, twin_neighbours, twin_scene


def test_neighbours_are_the_mesial_and_distal_teeth_of_the_quadrant_that_exist():
    assert twin_neighbours(46, {45, 46, 47, 36}) == [45, 47]
    assert twin_neighbours(47, {45, 46, 47}) == [46]
    assert twin_neighbours(14, {13, 15, 24}) == [13, 15]


@pytest.fixture(scope="module")
def photo_46(tmp_path_factory, sjtu_photos_dir, sjtu_crowns_dir):
    out = tmp_path_factory.mktemp("twins") / "real"
    import_photos([(1, sjtu_photos_dir / "photo_1.png", sjtu_photos_dir / "boundary_1.png")],
                  sjtu_photos_dir / "fit-tag0.h5", sjtu_crowns_dir, out, teeth=[46])
    return out


def test_a_twin_scene_has_the_photos_camera_and_the_real_neighbours_along_the_arch(photo_46, sjtu_crowns_dir):
    sample = photo_46 / "samples" / "photo1-46"
    scene = twin_scene(load_scene("default"), sample, crowns_in_local_frames(sjtu_crowns_dir), index=0)
    camera = Camera.load(sample / "camera.json")
    assert (np.array_equal(scene.camera.K, camera.K)
            and np.array_equal(scene.camera.T_cam_world, camera.T_cam_world))
    assert (scene.camera.width, scene.camera.height) == (1440, 1080)
    assert sorted(scene.neighbours) == [45, 47] and scene.fdi == 46
    # in the target's local frame +Y is mesial: the premolar 45 lies mesial, the molar 47 distal,
    # each about a crown's width (9-12 mm) away, at about the same height
    for number, sign in ((45, 1), (47, -1)):
        offset = scene.neighbours[number].vertices.mean(axis=0)
        assert sign * offset[1] > 6 and 7 < np.linalg.norm(offset) < 13 and abs(offset[2]) < 3
    assert scene.gingiva is not None and scene.params["twin_of"]["neighbours"] == [45, 47]


def test_twins_are_refused_for_a_rendered_dataset(tmp_path):
    (tmp_path / "d").mkdir()
    (tmp_path / "d" / "dataset.json").write_text('{"scene": {}}')
    with pytest.raises(InputError, match="not a dataset of real photographs"):
        render_twins(tmp_path / "d", load_scene("default"), tmp_path / "t")


@pytest.mark.slow
def test_the_rendered_twin_covers_the_photos_tooth(photo_46, tmp_path):
    import cv2

    out = tmp_path / "twins"
    assert render_twins(photo_46, load_scene("default"), out, spp=2) == 1
    assert verify(out).ok and read_manifest(out)[0]["twin_of"] == "photo1-46"
    assert read_manifest(out)[0]["tooth"] == 46 and read_manifest(out)[0]["view"] == 1
    twin = cv2.imread(str(out / "samples" / "photo1-46" / "mask.png"), cv2.IMREAD_GRAYSCALE) > 0
    real = cv2.imread(str(photo_46 / "samples" / "photo1-46" / "mask.png"), cv2.IMREAD_GRAYSCALE) > 0
    assert np.count_nonzero(twin & real) / np.count_nonzero(twin | real) > 0.75
    labels = cv2.imread(str(out / "samples" / "photo1-46" / "labels.png"), cv2.IMREAD_UNCHANGED)
    assert {45, 46, 47} <= set(np.unique(labels))
