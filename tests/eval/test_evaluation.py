import json

import numpy as np
import pytest
import trimesh

from eval.evaluation import evaluate, occlusal_threshold
from synth.cli import main
from synth.core.errors import InputError

CONTRACT_KEYS = {"rmsd_mm", "assd_mm", "hd_mm", "cd_mm2", "dsc", "dsc_tau_mm", "dsc_at", "scale",
                 "rotation_deg", "translation_mm"}


def _crown_like():
    """A dome on a cylinder (+Z occlusal): 10 mm wide, 7 mm tall."""
    body = trimesh.creation.cylinder(radius=5.0, height=4.0, sections=96)
    dome = trimesh.creation.icosphere(subdivisions=4, radius=5.0)
    dome.vertices[:, 2] *= 0.5
    dome.apply_translation((0, 0, 2.0))
    mesh = trimesh.boolean.union([body, dome])
    mesh.vertices -= mesh.centroid
    return mesh


def test_a_surface_scored_against_itself_is_perfect():
    gt = _crown_like()
    result = evaluate(gt.copy(), gt, n_samples=5000)
    m = result.metrics
    assert m.rmsd_mm < 0.005 and m.hd_mm < 0.05 and m.dsc == 1.0
    assert result.alignment.transform.scale == pytest.approx(1.0, abs=1e-3)


def test_concentric_spheres_score_d_in_the_roi_without_alignment():
    r, d = 5.0, 0.3
    gt = trimesh.creation.icosphere(subdivisions=5, radius=r)
    pred = trimesh.creation.icosphere(subdivisions=5, radius=r + d)
    m = evaluate(pred, gt, align=False, n_samples=8000, taus_mm=(0.25, 0.35)).metrics
    assert m.rmsd_mm == pytest.approx(d, abs=0.01)
    assert m.assd_mm == pytest.approx(d, abs=0.01)
    assert m.cd_mm2 == pytest.approx(2 * d * d, abs=0.01)
    assert m.dsc == 1.0 and m.dsc_at == {"0.25": 0.0, "0.35": 1.0}


def test_roi_threshold_is_the_percentile_of_ground_truth_heights():
    gt = _crown_like()
    result = evaluate(gt.copy(), gt, n_samples=4000, roi_percentile=70)
    samples = trimesh.sample.sample_surface(gt, 4000, seed=0)[0]
    assert result.z_th_mm == pytest.approx(np.percentile(samples[:, 2], 70))
    assert (result.gt_roi_points[:, 2] >= result.z_th_mm).all()
    assert len(result.gt_roi_points) == pytest.approx(0.3 * 4000, abs=2)


def test_no_align_counts_a_ten_percent_scale_error_and_align_removes_it():
    gt = _crown_like()
    pred = gt.copy()
    pred.apply_scale(1.1)
    unaligned = evaluate(pred, gt, align=False, n_samples=5000)
    aligned = evaluate(pred, gt, n_samples=5000)
    assert unaligned.metrics.rmsd_mm > 0.2
    assert aligned.metrics.rmsd_mm < 0.01
    assert aligned.alignment.transform.scale == pytest.approx(1 / 1.1, rel=1e-3)


def test_a_point_cloud_prediction_is_scored_and_flagged():
    gt = _crown_like()
    cloud = trimesh.sample.sample_surface(gt, 30000, seed=5)[0]
    result = evaluate(cloud, gt, n_samples=5000)
    assert result.pred_is_point_cloud and result.as_json()["pred_is_point_cloud"] is True
    assert result.metrics.assd_mm < 0.05


def test_bad_pairs_get_errors_that_say_what_is_wrong():
    gt = _crown_like()
    metres = gt.copy()
    metres.apply_scale(0.001)
    with pytest.raises(InputError, match="metres vs mm"):
        evaluate(metres, gt)
    below = gt.copy()
    below.apply_translation((0, 0, -30))
    with pytest.raises(InputError, match="no predicted point lies in the occlusal ROI"):
        evaluate(below, gt, align=False)
    with pytest.raises(InputError, match="is empty"):
        evaluate(trimesh.Trimesh(), gt)
    bad = gt.copy()
    bad.vertices[0] = np.nan
    with pytest.raises(InputError, match="non-finite"):
        evaluate(bad, gt)
    with pytest.raises(InputError, match="should be in \\[0, 100\\)"):
        occlusal_threshold(np.zeros((3, 3)), percentile=100)


def test_cli_json_carries_the_contract_keys(tmp_path, capsys):
    gt = _crown_like()
    pred = gt.copy()
    pred.apply_translation((0.5, 0, 0))
    gt.export(tmp_path / "gt.ply")
    pred.export(tmp_path / "pred.ply")
    assert main(["evaluate", str(tmp_path / "pred.ply"), str(tmp_path / "gt.ply"), "--json",
                 "--n-samples", "4000"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert CONTRACT_KEYS <= set(out)
    assert set(out["dsc_at"]) == {"0.3", "0.5", "0.7"}
    assert out["rmsd_mm"] < 0.01
    assert np.linalg.norm(out["translation_mm"]) == pytest.approx(0.5, abs=0.01)


def test_vtk_predictions_score_as_their_ply_twins(tmp_path, capsys):
    # a .vtp mesh (quads, fan-triangulated on reading) and a legacy .vtk point cloud, written by
    # pyvista, against the same geometry as PLY
    import pyvista

    gt = _crown_like()
    gt.export(tmp_path / "gt.ply")
    pred = gt.copy()
    pred.apply_translation((0.3, 0, 0))
    pred.export(tmp_path / "pred.ply")
    faces = np.column_stack([np.full(len(pred.faces), 3), pred.faces]).ravel()
    pyvista.PolyData(pred.vertices, faces).save(tmp_path / "pred.vtp")
    pyvista.PolyData(pred.vertices).save(tmp_path / "points.vtk")
    scores = {}
    for name in ("pred.ply", "pred.vtp", "points.vtk"):
        assert main(["evaluate", str(tmp_path / name), str(tmp_path / "gt.ply"), "--json",
                     "--n-samples", "4000"]) == 0
        scores[name] = json.loads(capsys.readouterr().out)
    # the same surface: equal up to the alignment's residual (a few um)
    assert scores["pred.vtp"]["rmsd_mm"] == pytest.approx(scores["pred.ply"]["rmsd_mm"], abs=1e-4)
    assert scores["pred.vtp"]["translation_mm"] == pytest.approx(scores["pred.ply"]["translation_mm"], abs=1e-3)
    assert np.linalg.norm(scores["pred.vtp"]["translation_mm"]) == pytest.approx(0.3, abs=0.01)
    assert scores["points.vtk"]["pred_is_point_cloud"] and not scores["pred.vtp"]["pred_is_point_cloud"]
    (tmp_path / "broken.vtp").write_text("<VTKFile type='PolyData'>")
    assert main(["evaluate", str(tmp_path / "broken.vtp"), str(tmp_path / "gt.ply")]) == 2
    assert "broken.vtp" in capsys.readouterr().err


def test_evaluate_maps_a_camera_frame_prediction_with_its_camera_and_warns_without(tiny_dataset, tmp_path,
                                                                                  capsys):
    import json as json_

    from synth.cli import main
    from synth.core.camera import Camera

    sample = tiny_dataset / "samples" / "000001"
    gt = trimesh.load(sample / "tooth.ply", process=False)
    T = Camera.load(sample / "camera.json").T_cam_world
    in_camera = gt.copy()
    in_camera.vertices = np.asarray(gt.vertices) @ T[:3, :3].T + T[:3, 3]  # what reconstruct writes
    pred = tmp_path / "pred.ply"
    in_camera.export(pred)
    common = ["evaluate", str(pred), str(sample / "tooth.ply"), "--no-align", "--json", "--n-samples", "3000"]
    assert main([*common, "--camera", str(sample / "camera.json")]) == 0
    scored = json_.loads(capsys.readouterr().out)
    assert scored["rmsd_mm"] < 0.05 and scored["camera"] == str(sample / "camera.json")
    # without the camera: scored as given (tens of mm off), with a warning that names the likely cause
    assert main(common) == 0
    captured = capsys.readouterr()
    assert json_.loads(captured.out)["rmsd_mm"] > 5
    assert "warning: the prediction does not overlap the ground truth" in captured.err
    assert "pass --camera" in captured.err
    # the .json reconstruct writes beside its PLY says the frame: the sample's camera.json is used
    (tmp_path / "pred.json").write_text(json_.dumps({"frame": "camera (OpenCV axes), mm"}))
    assert main(common) == 0
    captured = capsys.readouterr()
    assert json_.loads(captured.out)["rmsd_mm"] < 0.05 and "mapping it into the tooth frame" in captured.err
    other = tmp_path / "elsewhere"
    other.mkdir()
    (other / "tooth.ply").write_bytes((sample / "tooth.ply").read_bytes())
    assert main(["evaluate", str(pred), str(other / "tooth.ply"), "--no-align"]) == 2
    assert "pass --camera camera.json" in capsys.readouterr().err
