"""bench/pose_floor.py: moving a surface between poses, the summary, and bad input, on known answers."""

from __future__ import annotations

import json

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from bench.pose_floor import VARIANTS, WITHIN_DEG, _samples, _tooth, main, moved_to, summarize
from synth.core.errors import InputError
from synth.core.transform import Similarity


def test_moved_to_places_the_surface_by_the_other_pose():
    rng = np.random.default_rng(3)
    template = rng.normal(size=(50, 3))
    start = Similarity(1.07, Rotation.from_rotvec([0.3, -0.2, 0.9]).as_matrix(), np.array([1.0, 2.0, 15.0]))
    end = Similarity(0.95, Rotation.from_rotvec([-0.1, 0.4, 0.2]).as_matrix(), np.array([-1.0, 0.5, 14.0]))
    placed = start.apply(template)
    np.testing.assert_allclose(moved_to(placed, start, end), end.apply(template), atol=1e-12)
    np.testing.assert_allclose(moved_to(placed, start, start), placed, atol=1e-12)


def _row(tooth: int, rotations: dict[str, float]) -> dict:
    return {"tooth": tooth, "variants": {v: {"rotation_deg": rotations.get(v, 1.0),
                                             "rmsd_mm": 0.1 * tooth / 26} for v in VARIANTS}}


def test_summary_counts_the_criterion_inclusively_and_groups_by_tooth():
    rows = [_row(26, {"method": 2.0}), _row(26, {"method": WITHIN_DEG}), _row(26, {"method": 9.0}),
            _row(45, {"method": 12.0})]
    out = summarize(rows)
    assert out["all"]["method"] == {"n": 4, "rotation_median_deg": pytest.approx((5.0 + 9.0) / 2),
                                    "within_5deg": 2,
                                    "rmsd_mean_mm": pytest.approx((0.3 + 0.1 * 45 / 26) / 4)}
    assert out["26"]["method"]["rotation_median_deg"] == pytest.approx(5.0)
    assert out["26"]["method"]["within_5deg"] == 2 and out["45"]["method"]["within_5deg"] == 0
    assert out["45"]["oracle"]["n"] == 1 and set(out["all"]) == set(VARIANTS)


def test_bad_datasets_are_named(tmp_path, capsys):
    with pytest.raises(InputError, match="no samples/<id>/ folders"):
        _samples(tmp_path, 4)
    sample = tmp_path / "samples" / "000000"
    sample.mkdir(parents=True)
    assert _samples(tmp_path, 4) == [sample]
    with pytest.raises(InputError, match="scene.json: no tooth.fdi"):
        _tooth(sample)
    (sample / "scene.json").write_text(json.dumps({"tooth": {"fdi": 45}}))
    assert _tooth(sample) == 45
    with pytest.raises(SystemExit):
        main(["--dataset", str(tmp_path / "missing"), "--out", str(tmp_path / "x.json")])
    assert "no samples/<id>/ folders" in capsys.readouterr().err
    assert not (tmp_path / "x.json").exists()


def test_shading_tilt_finds_the_tilt_of_the_image_s_surface():
    from bench.pose_floor import shading_tilt, summarize_tilts, tilt
    from tests.recon.test_relief import K, LED, _sphere, _target

    from recon.shading import ShadingTarget

    mesh = _sphere(bump_mm=0.6)
    vertices = np.asarray(mesh.vertices)
    centre = vertices.mean(axis=0)
    tilted = mesh.copy()
    tilted.vertices = (vertices - centre) @ tilt(4.0, -2.0).T + centre
    target = _target(tilted)
    assert isinstance(target, ShadingTarget) and target.led.tolist() == list(LED) and K.shape == (3, 3)
    found = shading_tilt(target, vertices, np.asarray(mesh.faces))
    assert (found["x_deg"], found["y_deg"]) == (4.0, -2.0)
    assert found["energy_best"] < 1e-2 < found["energy_untilted"]
    assert found["angle_deg"] == pytest.approx(np.degrees(np.arccos((np.trace(tilt(4.0, -2.0)) - 1) / 2)))
    # the image's own surface is its best tilt
    assert shading_tilt(target, np.asarray(tilted.vertices), np.asarray(mesh.faces))["angle_deg"] == 0.0
    rows = [{"tilt": {"ground_truth": {"angle_deg": a}, "oracle_shape": {"angle_deg": 2 * a}}}
            for a in (0.0, 2.0, 2.8, 6.0)]
    assert summarize_tilts(rows) == {"ground_truth": {"n": 4, "angle_median_deg": pytest.approx(2.4),
                                                      "within_5deg": 3},
                                     "oracle_shape": {"n": 4, "angle_median_deg": pytest.approx(4.8),
                                                      "within_5deg": 2}}


def test_the_needed_tilt_is_read_in_the_camera_s_frame_and_undone_by_the_same_turn():
    from bench.pose_floor import camera_rotvec_deg, turned_error_deg
    from recon.shading import tilt
    from synth.core.camera import Camera, OV9734_K

    to_camera = Rotation.from_rotvec([0.4, -0.3, 1.1]).as_matrix()
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = to_camera, [1.0, -2.0, 30.0]
    camera = Camera(K=OV9734_K, dist=np.zeros(5), T_cam_world=T, width=1280, height=720)
    in_camera = tilt(3.0, -2.0)
    # the same rotation written in the ground truth's frame reads back as the camera-frame tilt
    np.testing.assert_allclose(camera_rotvec_deg(to_camera.T @ in_camera @ to_camera, camera),
                               Rotation.from_matrix(in_camera).as_rotvec(degrees=True), atol=1e-9)
    needed = Rotation.from_matrix(in_camera).as_rotvec(degrees=True)
    assert turned_error_deg(needed, 3.0, -2.0) == pytest.approx(0.0, abs=1e-9)
    angle = np.degrees(Rotation.from_matrix(in_camera).magnitude())
    assert turned_error_deg(needed, 0.0, 0.0) == pytest.approx(angle)
    assert turned_error_deg([0.0, 0.0, 0.0], 4.0, 0.0) == pytest.approx(4.0)


def test_the_tilt_estimate_summary_on_known_answers(tmp_path, capsys):
    from bench.pose_floor import GAINS, summarize_tilt_estimates

    needed = [[4.0, -6.0, 0.0], [-3.0, 2.0, 0.0], [8.0, 1.0, 0.0], [-7.0, -5.0, 0.0]]
    # an estimate twice the needed tilt: slope 0.5, correlation 1, every case undone at gain 0.5
    rows = [{"tilt_estimate": {"x_deg": 2 * n[0], "y_deg": 2 * n[1], "needed_rotvec_deg": n}} for n in needed]
    out = summarize_tilt_estimates(rows + [{"tooth": 26}])
    assert out["n"] == 4 and out["corr_x"] == pytest.approx(1.0) and out["corr_y"] == pytest.approx(1.0)
    assert out["slope_x"] == pytest.approx(0.5) and out["slope_y"] == pytest.approx(0.5)
    assert set(out["within_5deg_at_gain"]) == {str(g) for g in GAINS}
    # at gain 0 the cases as they are (|needed| 7.2, 3.6, 8.1, 8.6 deg): one within 5; at 0.5 all
    assert out["within_5deg_at_gain"]["0.0"] == 1 and out["within_5deg_at_gain"]["0.5"] == 4
    assert summarize_tilt_estimates(rows[:2]) == {"n": 2}
    with pytest.raises(SystemExit):
        main(["--dataset", str(tmp_path), "--method", "shading-pose", "--tilt-estimate", "--out",
              str(tmp_path / "x.json")])
    assert "--tilt-estimate reads shading-relief's start" in capsys.readouterr().err
    assert not (tmp_path / "x.json").exists()
