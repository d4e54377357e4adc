"""Uncertainty calibration: per-vertex sigma against the vertices' distances to the ground truth,
through `evaluate`, a suite case, the results table, the report and the CLI."""

from __future__ import annotations

import json
import math
import re

import numpy as np
import pytest
import trimesh

from eval.calibration import (
    NORMAL_WITHIN_1,
    NORMAL_WITHIN_2,
    UNCERTAINTY_KEYS,
    load_sigma,
    sigma_calibration,
    sigma_path,
)
from eval.evaluation import evaluate
from synth.cli import main
from synth.core.errors import InputError


def _plane(half: float = 50.0) -> trimesh.Trimesh:
    """The plane z = 0 over [-half, half]^2, two triangles (normal +Z)."""
    v = np.array([[-half, -half, 0], [half, -half, 0], [half, half, 0], [-half, half, 0]], float)
    return trimesh.Trimesh(v, [[0, 1, 2], [0, 2, 3]], process=False)


def _noisy_sphere(rng: np.random.Generator, *, radius: float = 5.0, subdivisions: int = 5,
                  sigma_range=(0.01, 0.04)) -> tuple[trimesh.Trimesh, trimesh.Trimesh, np.ndarray]:
    """(ground truth, prediction, sigma): the prediction is the ground truth's vertices moved along
    their normals by e_i ~ N(0, sigma_i), so sigma is calibrated by construction."""
    gt = trimesh.creation.icosphere(subdivisions=subdivisions, radius=radius)
    sigma = rng.uniform(*sigma_range, len(gt.vertices))
    normals = gt.vertices / np.linalg.norm(gt.vertices, axis=1, keepdims=True)
    pred = trimesh.Trimesh(gt.vertices + rng.normal(0.0, sigma)[:, None] * normals, gt.faces, process=False)
    return gt, pred, sigma


def test_normal_offsets_drawn_with_sigma_cover_one_and_two_sigma_as_a_normal_does():
    # vertices above a plane at heights e_i ~ N(0, s_i): the distance is |e_i| exactly, so the
    # coverages are P(|z| <= 1) = 0.6827 and P(|z| <= 2) = 0.9545; 20000 vertices: +-0.0033 (1 SE)
    rng = np.random.default_rng(0)
    n = 20000
    s = rng.uniform(0.05, 0.5, n)
    points = np.c_[rng.uniform(-40, 40, (n, 2)), rng.normal(0.0, s)]
    scores = sigma_calibration(points, s, _plane())
    assert NORMAL_WITHIN_1 == pytest.approx(0.682689, abs=1e-6)
    assert NORMAL_WITHIN_2 == pytest.approx(0.954500, abs=1e-6)
    assert scores.sigma_within_1 == pytest.approx(NORMAL_WITHIN_1, abs=0.015)
    assert scores.sigma_within_2 == pytest.approx(NORMAL_WITHIN_2, abs=0.01)
    assert scores.sigma_error_corr > 0.2  # larger sigma, larger errors
    assert scores.sigma_mean_mm == pytest.approx(s.mean()) and scores.sigma_n == n
    np.testing.assert_allclose(scores.distances_mm, np.abs(points[:, 2]), atol=1e-5)
    # sigmas twice too small: |z| <= 1/2 and <= 1, 0.383 and 0.683
    halved = sigma_calibration(points, s / 2, _plane())
    assert halved.sigma_within_1 == pytest.approx(math.erf(0.5 / math.sqrt(2)), abs=0.015)
    assert halved.sigma_within_2 == pytest.approx(NORMAL_WITHIN_1, abs=0.015)
    # a sigma that knows nothing of where the errors are: no correlation
    shuffled = sigma_calibration(points, rng.permutation(s), _plane())
    assert abs(shuffled.sigma_error_corr) < 0.03


def test_hand_counted_fractions_of_a_plane_prediction_above_a_plane():
    # ten vertices at heights 0.1 .. 1.0 mm above the plane z = 0 (distances 0.1 .. 1.0)
    heights = 0.1 * np.arange(1, 11)
    points = np.c_[np.arange(10.0), np.zeros(10), heights]
    constant = sigma_calibration(points, np.full(10, 0.26), _plane())
    assert constant.sigma_within_1 == pytest.approx(2 / 10)   # 0.1, 0.2 <= 0.26
    assert constant.sigma_within_2 == pytest.approx(5 / 10)   # 0.1 .. 0.5 <= 0.52
    assert math.isnan(constant.sigma_error_corr) and constant.sigma_mean_mm == pytest.approx(0.26)
    assert constant.as_json() == {"sigma_within_1": 0.2, "sigma_within_2": 0.5, "sigma_error_corr": None,
                                  "sigma_mean_mm": pytest.approx(0.26), "sigma_n": 10}
    # small sigma on the five nearest, large on the five farthest
    sigma = np.r_[np.full(5, 0.16), np.full(5, 1.05)]
    two = sigma_calibration(points, sigma, _plane())
    assert two.sigma_within_1 == pytest.approx(6 / 10)   # 0.1 <= 0.16; 0.6 .. 1.0 <= 1.05
    assert two.sigma_within_2 == pytest.approx(8 / 10)   # 0.1 .. 0.3 <= 0.32; 0.6 .. 1.0 <= 2.1
    # Spearman of ranks 1..10 against tied ranks 3 (x5), 8 (x5): 62.5 / sqrt(82.5 * 62.5) = 5 / sqrt(33)
    assert two.sigma_error_corr == pytest.approx(5 / math.sqrt(33))
    # the ROI keeps z >= 0.55: the five farthest
    roi = sigma_calibration(points, sigma, _plane(), roi_z=0.55)
    assert roi.sigma_n == 5 and roi.sigma_within_1 == 1.0 and roi.roi_z_mm == 0.55
    assert math.isnan(roi.sigma_error_corr)  # one sigma left in it
    empty = sigma_calibration(points, sigma, _plane(), roi_z=5.0)
    assert empty.sigma_n == 0 and math.isnan(empty.sigma_within_1)
    assert set(empty.as_json()) == set(UNCERTAINTY_KEYS)


def test_evaluate_scores_sigma_on_the_locally_aligned_vertices():
    rng = np.random.default_rng(1)
    gt, pred, sigma = _noisy_sphere(rng, subdivisions=4)
    pred.apply_translation((0.5, 0.0, 0.0))  # a pose error the local alignment removes
    aligned = evaluate(pred, gt, n_samples=3000, sigma=sigma)
    u = aligned.uncertainty
    assert u.roi_z_mm == aligned.z_th_mm and 0.2 * len(sigma) < u.sigma_n < 0.45 * len(sigma)
    assert u.sigma_within_1 == pytest.approx(NORMAL_WITHIN_1, abs=0.06)
    assert u.sigma_within_2 == pytest.approx(NORMAL_WITHIN_2, abs=0.04)
    moved = aligned.alignment.transform.apply(pred.vertices)
    assert u.sigma_n == int((moved[:, 2] >= aligned.z_th_mm).sum())
    assert aligned.as_json()["uncertainty"] == u.as_json()
    # as placed, the half-millimetre shift is error the sigmas do not cover
    placed = evaluate(pred, gt, align=False, n_samples=3000, sigma=sigma).uncertainty
    assert placed.sigma_within_1 < 0.4
    assert evaluate(pred, gt, n_samples=3000).uncertainty is None
    assert evaluate(pred, gt, n_samples=3000).as_json()["uncertainty"] is None


def test_a_sigma_that_does_not_match_the_prediction_is_refused_before_scoring():
    rng = np.random.default_rng(2)
    gt, pred, sigma = _noisy_sphere(rng, subdivisions=2)
    with pytest.raises(InputError, match=f"sigma holds {len(sigma) - 1} values but the prediction has "
                                         f"{len(sigma)} vertices"):
        evaluate(pred, gt, sigma=sigma[:-1])
    with pytest.raises(InputError, match="values are <= 0"):
        sigma_calibration(pred.vertices, np.zeros(len(sigma)), gt)
    with pytest.raises(InputError, match=r"shape \(5, 2\), expected \(n, 3\)"):
        sigma_calibration(np.zeros((5, 2)), np.ones(5), gt)


@pytest.mark.parametrize("array, match", [
    (np.ones(9), "holds 9 values but the prediction has 10 vertices"),
    (np.r_[np.ones(9), np.nan], "1 of 10 values are NaN or infinite .first: vertex 9"),
    (np.r_[np.ones(8), 0.0, -1.0], "2 of 10 values are <= 0 .first: vertex 8, 0"),
    (np.ones((10, 1)), r"has shape \(10, 1\); expected a 1-D array of 10 values"),
    (np.array(["a"] * 10), "holds <U1 values; expected a 1-D float array"),
])
def test_a_bad_sigma_file_is_refused_with_its_name(tmp_path, array, match):
    path = tmp_path / "pred.sigma.npy"
    np.save(path, array)
    with pytest.raises(InputError, match=re.escape(f"sigma file {path}") + ".*" + match):
        load_sigma(path, 10)


def test_a_sigma_file_that_is_not_one_npy_array_is_refused_with_its_name(tmp_path):
    path = tmp_path / "pred.sigma.npy"
    with pytest.raises(InputError, match=re.escape(f"sigma file {path} does not exist")):
        load_sigma(path, 10)
    path.write_bytes(b"not numpy at all")
    with pytest.raises(InputError, match=re.escape(f"sigma file {path} could not be read as .npy")):
        load_sigma(path, 10)
    np.save(path, np.array([{"a": 1}] * 10, dtype=object))  # needs pickle: refused
    with pytest.raises(InputError, match=re.escape(f"sigma file {path} could not be read as .npy")):
        load_sigma(path, 10)
    archive = tmp_path / "two.npz"
    np.savez(archive, a=np.ones(10))
    with pytest.raises(InputError, match="not numpy.savez"):
        load_sigma(archive, 10)
    np.save(path, np.linspace(0.1, 1.0, 10, dtype=np.float32))
    np.testing.assert_allclose(load_sigma(path, 10), np.linspace(0.1, 1.0, 10), rtol=1e-6)
    assert sigma_path(tmp_path / "pred.ply") == path


def test_a_prediction_keeps_the_vertices_of_its_file(tmp_path):
    # a duplicate vertex and an unreferenced far one: trimesh's processing would merge and drop them,
    # and shift every sigma after them
    from eval.prediction import camera_to_world, prediction_in_world

    gt = trimesh.creation.icosphere(subdivisions=2, radius=5.0)
    vertices = np.vstack([gt.vertices, gt.vertices[:1], [[0.0, 0.0, 40.0]]])
    faces = gt.faces.copy()
    faces[0, faces[0] == 0] = len(gt.vertices)  # one face uses the duplicate
    T = np.eye(4)
    T[:3, :3] = trimesh.transformations.rotation_matrix(0.3, (0, 1, 0))[:3, :3]
    T[:3, 3] = (1.0, -2.0, 60.0)
    camera = tmp_path / "camera.json"
    camera.write_text(json.dumps({"T_cam_world": T.tolist()}))
    in_camera = vertices @ T[:3, :3].T + T[:3, 3]
    trimesh.Trimesh(in_camera, faces, process=False).export(tmp_path / "pred.ply")
    pred = prediction_in_world(tmp_path / "pred.ply", camera)
    assert len(pred.vertices) == len(vertices)
    np.testing.assert_allclose(pred.vertices, camera_to_world(in_camera, T), atol=1e-5)
    np.testing.assert_allclose(pred.vertices, vertices, atol=1e-4)
    # the unreferenced vertex is no part of the surface: not counted in its size, scored the same
    score = evaluate(pred, gt, n_samples=2000, sigma=np.full(len(vertices), 0.01))
    assert score.metrics.rmsd_mm < 0.01 and score.uncertainty.sigma_within_1 > 0.95


class _NoisySphereMethod:
    """A method object as the suite calls it: writes a noisy copy of a known sphere in the camera
    frame, and its sigma unless told not to."""

    name = "noisy"
    oracle_files: tuple[str, ...] = ()

    def __init__(self, pred: trimesh.Trimesh, sigma: np.ndarray, T: np.ndarray, *, write_sigma: bool):
        self.pred, self.sigma, self.T, self.write_sigma = pred, sigma, T, write_sigma

    def __call__(self, inputs, out, *, options):
        from recon.method_registry import MethodResult

        camera = self.pred.vertices @ self.T[:3, :3].T + self.T[:3, 3]
        trimesh.Trimesh(camera, self.pred.faces, process=False).export(out)
        if self.write_sigma:
            np.save(sigma_path(out), self.sigma)
        return MethodResult()


def test_a_suite_case_scores_the_sigma_its_method_wrote_and_the_tables_carry_it(tmp_path):
    from eval.compare import compare_runs
    from eval.report import table3_html, uncertainty_html
    from eval.suite import _run_case
    from eval.suite_config import Case, MethodEntry, MetricOptions
    from eval.suite_results import UNCERTAINTY_COLUMNS, results_table, summarize

    assert UNCERTAINTY_COLUMNS == UNCERTAINTY_KEYS
    rng = np.random.default_rng(3)
    gt, pred, sigma = _noisy_sphere(rng, subdivisions=4)
    T = np.eye(4)
    T[:3, 3] = (0.0, 0.0, 50.0)
    sample = tmp_path / "sample"
    sample.mkdir()
    for name in ("image.png", "mask.png"):
        (sample / name).write_bytes(b"")  # staged, never read by this method
    (sample / "camera.json").write_text(json.dumps({"T_cam_world": T.tolist()}))
    gt.export(sample / "tooth.ply")
    metrics = MetricOptions(n_samples=2000)
    run = tmp_path / "run"

    def case(individual: int) -> Case:
        params = {"method": "noisy", "ablation": "default", "tooth": 26, "view": 1, "seed": 0,
                  "individual": individual}
        return Case(f"{individual:016x}", params, MethodEntry(name="noisy"), {})

    with_sigma = _run_case(case(0), _NoisySphereMethod(pred, sigma, T, write_sigma=True), sample,
                           run / "cases" / "a", metrics, run=run)
    assert with_sigma["status"] == "ok", with_sigma["error"]
    assert with_sigma["sigma"] == "cases/a/pred.sigma.npy"
    assert with_sigma["metrics"]["sigma_within_1"] == pytest.approx(NORMAL_WITHIN_1, abs=0.06)
    assert with_sigma["metrics"]["sigma_error_corr"] > 0
    # the same case folder, a method that writes no sigma: the stale file is not scored
    without = _run_case(case(1), _NoisySphereMethod(pred, sigma, T, write_sigma=False), sample,
                        run / "cases" / "a", metrics, run=run)
    assert without["status"] == "ok" and not set(UNCERTAINTY_COLUMNS) & set(without["metrics"])
    assert not (run / "cases" / "a" / "pred.sigma.npy").exists()
    # a sigma of the wrong length fails the case, naming the file
    bad = _run_case(case(2), _NoisySphereMethod(pred, sigma[:-1], T, write_sigma=True), sample,
                    run / "cases" / "b", metrics, run=run)
    assert bad["status"] == "error" and "pred.sigma.npy holds" in bad["error"]

    table = results_table([with_sigma, without], run)
    assert set(UNCERTAINTY_COLUMNS) <= set(table.columns)
    assert table.loc[0, "sigma_n"] > 0 and table.loc[1, ["sigma_within_1", "sigma_n"]].isna().all()
    summary = summarize(table)
    entry = summary["groups"][0]["metrics"]["sigma_within_1"]
    assert entry["n"] == 1 and entry["mean"] == pytest.approx(with_sigma["metrics"]["sigma_within_1"])
    json.dumps(summary, allow_nan=False)
    assert "within 1σ" in uncertainty_html(summary) and "RMSD" in table3_html(summary)
    comparison = compare_runs(table, table)
    assert not comparison.regressed and not set(UNCERTAINTY_COLUMNS) & set(comparison.key_columns)
    # an older run (no sigma anywhere): no such columns, no uncertainty table, and it pairs with a new one
    old = results_table([without], run)
    assert not set(UNCERTAINTY_COLUMNS) & set(old.columns) and uncertainty_html(summarize(old)) == ""
    assert not compare_runs(old, results_table([without], run)).regressed
    assert not compare_runs(old, table, allow_missing=True).problems


def test_cli_scores_the_sigma_beside_the_prediction_or_the_one_given(tmp_path, capsys):
    rng = np.random.default_rng(4)
    gt, pred, sigma = _noisy_sphere(rng, subdivisions=3)
    gt.export(tmp_path / "gt.ply")
    pred.export(tmp_path / "pred.ply")
    common = ["evaluate", str(tmp_path / "pred.ply"), str(tmp_path / "gt.ply"), "--n-samples", "2000"]
    assert main([*common, "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["uncertainty"] is None
    np.save(tmp_path / "pred.sigma.npy", sigma)
    assert main([*common, "--json"]) == 0
    captured = capsys.readouterr()
    out = json.loads(captured.out)
    assert out["sigma"] == str(tmp_path / "pred.sigma.npy") and "pred.sigma.npy" in captured.err
    assert set(out["uncertainty"]) == set(UNCERTAINTY_KEYS) and out["uncertainty"]["sigma_n"] > 0
    assert main([*common, "--json", "--no-sigma"]) == 0
    assert json.loads(capsys.readouterr().out)["uncertainty"] is None
    np.save(tmp_path / "short.npy", sigma[:10])
    assert main([*common, "--sigma", str(tmp_path / "short.npy")]) == 2
    assert f"sigma file {tmp_path / 'short.npy'} holds 10 values" in capsys.readouterr().err
    assert main(common) == 0
    assert "within 1 sigma" in capsys.readouterr().out
