import json

import numpy as np
import pytest
import trimesh

from recon.align import render_silhouette
from recon.learned_prior import (
    FIT_OPTIONS,
    LEGACY_FEATURE_SET,
    LearnedPrior,
    LearnedPriorMethod,
    features_of,
    fit_prior,
    load_prior,
    refit,
    vertex_sigma,
)
from recon.method_registry import SampleInputs
from recon.methods import get_method
from recon.ssm.model import SSM, save_ssm, stability
from synth.core.camera import Camera, paper_view
from synth.core.errors import InputError
from synth.core.transform import Similarity


@pytest.fixture(scope="module")
def toy_ssm():
    """A two-mode SSM on a coarse procedural 26 whose modes are smooth bulges (mm scale)."""
    from synth.teeth.procedural import procedural_crown

    mesh = procedural_crown(26, seed=0, resolution_mm=0.35).mesh
    v = np.asarray(mesh.vertices)
    n = len(v)
    centre = v.mean(axis=0)
    m0 = (v - centre) * np.array([1.0, 0.0, 0.0])                  # widen buccolingually
    m1 = np.zeros_like(v)
    m1[:, 2] = np.exp(-((v[:, 0] - centre[0]) ** 2 + (v[:, 1] - centre[1]) ** 2) / 4.0)  # raise the middle
    modes = np.c_[m0.ravel() / np.linalg.norm(m0), m1.ravel() / np.linalg.norm(m1)]
    sigma = np.full(n, 0.1)
    sigma_norm, weights = stability(sigma)
    return SSM(fdi=26, mean=v, modes=modes, variances=np.array([4.0, 1.0]), faces=np.asarray(mesh.faces),
               sigma=sigma, sigma_norm=sigma_norm, weights=weights, z_th=float(np.percentile(v[:, 2], 70)),
               l0_mm=float(np.linalg.norm(mesh.extents)), provenance={"test": True})


def _prior(ssm, *, weights=None, cov=None, floor=0.05):
    """A prior of the toy SSM's 2 modes reading the whole `features_of` row (coefficients, log scale)."""
    k = 2
    weights = np.zeros((k, k + 2)) if weights is None else weights
    return LearnedPrior(26, k, np.asarray(weights, float), np.zeros(k + 1), np.ones(k + 1),
                        np.eye(k) if cov is None else np.asarray(cov, float), floor, 1.0,
                        {"n_points": len(ssm.mean), "variances": ssm.variances[:k].tolist()}, {},
                        LEGACY_FEATURE_SET)


def test_fit_prior_recovers_a_known_linear_map_and_its_noise():
    rng = np.random.default_rng(1)
    n, d, k = 400, 3, 2
    x = rng.normal(size=(n, d)) * [1.0, 2.0, 0.5] + [0.3, -1.0, 2.0]
    a = np.array([[1.0, -0.5, 0.0], [0.0, 0.25, 2.0]])
    noise = rng.normal(size=(n, k)) * [0.1, 0.3]
    y = x @ a.T + np.array([0.5, -2.0]) + noise

    ssm = SSM(fdi=26, mean=np.zeros((3, 3)), modes=np.zeros((9, k)), variances=np.ones(k),
              faces=np.array([[0, 1, 2]]), sigma=np.ones(3), sigma_norm=np.ones(3), weights=np.ones(3),
              z_th=0.0, l0_mm=1.0, provenance={})
    prior = fit_prior(x, y, fdi=26, ssm=ssm, floors_mm=[0.1, 0.2, 0.3], ridges=(0.01, 1e4),
                      feature_set=LEGACY_FEATURE_SET)                   # the whole row
    assert prior.ridge == 0.01                                           # the small ridge wins
    for point in (np.array([0.3, -1.0, 2.0]), np.array([1.3, 1.0, 1.5])):  # within the data
        expected = a @ point + [0.5, -2.0]
        assert np.allclose(prior.predict(point), expected, atol=0.05)
    assert np.allclose(np.sqrt(np.diag(prior.covariance)), [0.1, 0.3], rtol=0.15)
    assert prior.floor_mm == pytest.approx(0.2)
    assert prior.provenance["loo_error_sigma2"]["0.01"] < prior.provenance["loo_error_intercept_only"]

    with pytest.raises(InputError, match="training cases"):
        fit_prior(x[:3], y[:3], fdi=26, ssm=ssm, floors_mm=[0.1], feature_set=LEGACY_FEATURE_SET)


def test_ridge_leave_one_out_matches_refitting_without_each_case():
    rng = np.random.default_rng(2)
    x = rng.normal(size=(30, 2))
    y = x @ np.array([[1.0], [-1.0]]) + rng.normal(size=(30, 1))
    ssm = SSM(fdi=26, mean=np.zeros((3, 3)), modes=np.zeros((9, 1)), variances=np.ones(1),
              faces=np.array([[0, 1, 2]]), sigma=np.ones(3), sigma_norm=np.ones(3), weights=np.ones(3),
              z_th=0.0, l0_mm=1.0, provenance={})
    prior = fit_prior(x, y, fdi=26, ssm=ssm, floors_mm=[0.1], ridges=(3.0,), feature_set=LEGACY_FEATURE_SET)
    # the closed form against brute force: drop each case, standardise and fit again
    errors = []
    for i in range(30):
        keep = np.arange(30) != i
        sub = fit_prior(x[keep], y[keep], fdi=26, ssm=ssm, floors_mm=[0.1], ridges=(3.0,),
                        feature_set=LEGACY_FEATURE_SET)
        errors.append(float(((y[i] - sub.predict(x[i])) ** 2).sum()))
    # both standardise with the training cases' statistics, so they agree to the shift of those
    assert prior.provenance["loo_error_sigma2"]["3"] == pytest.approx(np.mean(errors), rel=0.05)


def test_twin_cases_are_left_out_together_when_grouped():
    # each individual seen twice (two views: nearly the same features, the same targets): leaving one
    # twin out while the other stays in rewards memorising, and picks the smallest ridge
    rng = np.random.default_rng(3)
    x = rng.normal(size=(15, 20))                                       # as many features as individuals
    y = rng.normal(size=(15, 2))                                        # and no relation at all
    x2 = np.r_[x, x + 0.01 * rng.normal(size=x.shape)]
    y2 = np.r_[y, y]
    ssm = SSM(fdi=26, mean=np.zeros((3, 3)), modes=np.zeros((9, 2)), variances=np.ones(2),
              faces=np.array([[0, 1, 2]]), sigma=np.ones(3), sigma_norm=np.ones(3), weights=np.ones(3),
              z_th=0.0, l0_mm=1.0, provenance={})
    ridges = (0.01, 1e3)
    whole = {"feature_set": LEGACY_FEATURE_SET}
    alone = fit_prior(x2, y2, fdi=26, ssm=ssm, floors_mm=[0.1], ridges=ridges, **whole)
    grouped = fit_prior(x2, y2, fdi=26, ssm=ssm, floors_mm=[0.1], ridges=ridges, groups=list(range(15)) * 2,
                        **whole)
    assert alone.ridge == 0.01 and grouped.ridge == 1e3
    assert grouped.provenance["n_groups"] == 15
    assert np.trace(grouped.covariance) > 3 * np.trace(alone.covariance)
    with pytest.raises(InputError, match="groups"):
        fit_prior(x2, y2, fdi=26, ssm=ssm, floors_mm=[0.1], groups=[0, 1], **whole)


def test_prior_round_trips_and_bad_files_are_named(toy_ssm, tmp_path):
    prior = _prior(toy_ssm, weights=np.arange(8.0).reshape(2, 4))
    path = prior.save(tmp_path / "p.json")
    back = load_prior(path, 26)
    assert np.array_equal(back.weights, prior.weights) and back.floor_mm == prior.floor_mm
    back.check(toy_ssm)
    with pytest.raises(InputError, match="tooth 26, but the case is tooth 45"):
        load_prior(path, 45)
    data = json.loads(path.read_text())
    data["weights"] = [[1.0]]
    (tmp_path / "bad.json").write_text(json.dumps(data))
    with pytest.raises(InputError, match="bad.json.*weights"):
        load_prior(tmp_path / "bad.json", 26)
    with pytest.raises(InputError, match="does not exist"):
        load_prior(tmp_path / "none.json", 26)
    other = SSM(**{**toy_ssm.__dict__, "variances": np.array([9.0, 1.0])})
    with pytest.raises(InputError, match="mode variances differ"):
        prior.check(other)


def test_a_coefficients_prior_reads_the_coefficients_of_the_row_and_not_its_log_scale(toy_ssm):
    from recon.learned_prior import FEATURE_SET, model_inputs

    assert FEATURE_SET == "coefficients"
    rng = np.random.default_rng(4)
    n, k = 200, 2
    # features_of rows: 2 coefficients, then a log scale that only the training targets' noise follows
    rows = np.c_[rng.normal(size=(n, k)) * [1.0, 2.0], 1e-5 * rng.normal(size=n)]
    a = np.array([[1.0, -0.5], [0.25, 2.0]])
    y = rows[:, :k] @ a.T + [0.5, -2.0] + 0.05 * rng.normal(size=(n, k))
    y[:, 0] += 1e4 * rows[:, k]                                       # a fitted-noise trap for the whole row
    variances = {"n_points": len(toy_ssm.mean), "variances": toy_ssm.variances[:k].tolist()}
    coeffs = fit_prior(rows, y, fdi=26, ssm=toy_ssm, floors_mm=[0.1], ridges=(0.01,))
    whole = fit_prior(rows, y, fdi=26, ssm=toy_ssm, floors_mm=[0.1], ridges=(0.01,),
                      feature_set=LEGACY_FEATURE_SET)
    assert coeffs.feature_set == "coefficients" and coeffs.feature_mean.shape == (k,)
    assert whole.feature_mean.shape == (k + 1,) and coeffs.ssm_check == variances
    # the known map of the coefficients, whatever the scale reads
    for scale in (0.0, 1e-3, -1.0):
        row = np.array([0.3, -1.0, scale])
        np.testing.assert_allclose(coeffs.predict(row), a @ row[:k] + [0.5, -2.0], atol=0.3)
    assert np.array_equal(coeffs.predict(np.array([0.3, -1.0, 0.0])),
                          coeffs.predict(np.array([0.3, -1.0, 5.0])))
    # the whole-row prior follows the scale (at the bound) and moves
    up, down = whole.predict(np.array([0.3, -1.0, 1.0])), whole.predict(np.array([0.3, -1.0, -1.0]))
    assert abs(up[0] - down[0]) > 0.1
    # the value read at the bound is only a coefficient's
    assert coeffs.case([np.array([40.0, 0.0, 7.0])]).info["features_clipped"] == 1
    assert whole.case([np.array([40.0, 0.0, 7.0])]).info["features_clipped"] == 2
    # a row of another length is named, as is an unknown set
    with pytest.raises(InputError, match="prior of tooth 26 reads 2 features .coefficients. of a row of 3, "
                                         "got 2"):
        coeffs.predict(np.zeros(2))
    with pytest.raises(InputError, match="training rows of tooth 26 reads 2 features"):
        fit_prior(rows[:, :k], y, fdi=26, ssm=toy_ssm, floors_mm=[0.1])
    with pytest.raises(InputError, match="feature_set 'pixels'"):
        model_inputs(rows, "pixels", 2, what="x")
    np.testing.assert_array_equal(model_inputs(rows, "coefficients", 2, what="x"), rows[:, :2])
    np.testing.assert_array_equal(model_inputs(rows, LEGACY_FEATURE_SET, 3, what="x"), rows)


def test_a_prior_file_names_its_feature_set_and_one_without_it_reads_the_whole_row(toy_ssm, tmp_path):
    rng = np.random.default_rng(5)
    rows = np.c_[rng.normal(size=(40, 2)), 0.01 * rng.normal(size=40)]
    y = rows[:, :2] + 0.1 * rng.normal(size=(40, 2))
    prior = fit_prior(rows, y, fdi=26, ssm=toy_ssm, floors_mm=[0.1], ridges=(1.0,))
    data = json.loads(prior.save(tmp_path / "p.json").read_text())
    assert data["feature_set"] == "coefficients"
    back = load_prior(tmp_path / "p.json", 26)
    assert back.feature_set == "coefficients"
    np.testing.assert_array_equal(back.predict(rows[3]), prior.predict(rows[3]))
    # a file written before the field: the whole row (10 coefficients and the log scale, here 2 + 1)
    legacy = _prior(toy_ssm, weights=np.arange(8.0).reshape(2, 4)).to_json()
    del legacy["feature_set"]
    (tmp_path / "old.json").write_text(json.dumps(legacy))
    old = load_prior(tmp_path / "old.json", 26)
    assert old.feature_set == LEGACY_FEATURE_SET
    np.testing.assert_allclose(old.predict(np.array([1.0, 0.0, 1.0])),
                               np.arange(8.0).reshape(2, 4) @ [1, 0, 1, 1])
    # a file whose features do not fit its set, or of an unknown set, is named
    for change, message in (({"feature_set": "coefficients"}, "expected .2, 3., .2,. > 0"),
                            ({"feature_set": "pixels"}, "feature_set 'pixels'")):
        (tmp_path / "bad.json").write_text(json.dumps({**legacy, **change}))
        with pytest.raises(InputError, match=f"bad.json: .*{message}"):
            load_prior(tmp_path / "bad.json", 26)


def test_vertex_sigma_is_the_floor_without_shape_uncertainty_and_the_mode_along_the_normal_with_it(toy_ssm):
    sigma0 = vertex_sigma(toy_ssm, np.zeros(2), np.zeros((2, 2)), pose_scale=1.0, subdivide=1, floor_mm=0.07)
    n_fine = len(trimesh.remesh.subdivide_loop(toy_ssm.mean, toy_ssm.faces)[0])
    assert sigma0.shape == (n_fine,) and np.allclose(sigma0, 0.07)

    # one mode, unit variance in sigma units: |n . mode| * sd, independently computed at subdivide 0
    cov = np.diag([0.0, 1.0])
    sigma = vertex_sigma(toy_ssm, np.zeros(2), cov, pose_scale=2.0, subdivide=0, floor_mm=0.0)
    normals = trimesh.Trimesh(toy_ssm.mean, toy_ssm.faces, process=False).vertex_normals
    mode = toy_ssm.modes[:, 1].reshape(-1, 3) * np.sqrt(toy_ssm.variances[1])
    assert np.allclose(sigma, 2.0 * np.abs((normals * mode).sum(axis=1)), atol=1e-12)

    # subdivided: close to the exact computation on the subdivided surface and mode fields
    b = np.array([0.5, 1.0])
    cov = np.array([[1.0, 0.3], [0.3, 0.5]])
    sigma1 = vertex_sigma(toy_ssm, b * np.sqrt(toy_ssm.variances), cov, pose_scale=1.0, subdivide=1,
                          floor_mm=0.01)
    fine, fine_faces = trimesh.remesh.subdivide_loop(toy_ssm.shape(b * np.sqrt(toy_ssm.variances)),
                                                     toy_ssm.faces)
    fine_normals = trimesh.Trimesh(fine, fine_faces, process=False).vertex_normals
    along = []
    for j in range(2):
        field, _ = trimesh.remesh.subdivide_loop(toy_ssm.modes[:, j].reshape(-1, 3)
                                                 * np.sqrt(toy_ssm.variances[j]), toy_ssm.faces)
        along.append((fine_normals * field).sum(axis=1))
    along = np.array(along).T
    exact = np.sqrt(np.einsum("nk,kl,nl->n", along, cov, along) + 0.01 ** 2)
    assert sigma1.shape == exact.shape
    relative = np.abs(sigma1 / exact - 1)
    assert np.median(relative) < 0.01 and np.percentile(relative, 95) < 0.1


def test_pose_refit_recovers_a_shifted_pose_with_the_true_shape_held(toy_ssm):
    camera = Camera.ov9734(paper_view(1))
    truth = Similarity(1.0, camera.T_cam_world[:3, :3], camera.T_cam_world[:3, 3])
    c_true = np.array([1.0, -1.0])
    sd = np.sqrt(toy_ssm.variances)
    mask = render_silhouette(toy_ssm.shape(c_true * sd), toy_ssm.faces, camera.K, truth,
                             (camera.height, camera.width))
    start = Similarity(1.0, truth.rotation, truth.translation + np.array([0.3, -0.2, 0.0]))
    pose, b = refit(toy_ssm, start, c_true, mask, camera.K, robust_px=None)
    assert np.allclose(b, c_true * sd)
    shape = toy_ssm.shape(c_true * sd)
    # one view leaves depth and scale nearly interchangeable: the surface, not t, is pinned down
    # (to the silhouette's pixels: 0.06 mm mean, 0.12 max here)
    assert np.linalg.norm(pose.apply(shape) - truth.apply(shape), axis=1).max() < 0.15
    assert np.linalg.norm(start.apply(shape) - truth.apply(shape), axis=1).min() > 0.3
    # the edge distance's cubic spline gives one answer from another start (bilinear samples, with
    # their kinks at every pixel edge, landed 0.10 and 0.14 mm off from these two)
    other = Similarity(1.0, truth.rotation, truth.translation + np.array([-0.3, 0.2, 0.1]))
    pose_other, _ = refit(toy_ssm, other, c_true, mask, camera.K, robust_px=None)
    assert np.linalg.norm(pose_other.apply(shape) - pose.apply(shape), axis=1).max() < 0.005
    # with the prior N(c, S) free, a prior centred on the truth keeps the truth
    pose2, b2 = refit(toy_ssm, start, c_true, mask, camera.K, robust_px=None, prior_cov=np.eye(2) * 0.01)
    assert np.allclose(b2 / sd, c_true, atol=0.2)


def test_features_pad_and_scale(toy_ssm):
    f = features_of(np.array([2.0]), 1.1, toy_ssm, 2)
    assert np.allclose(f, [1.0, 0.0, np.log(1.1)])
    with pytest.raises(InputError, match="has 2 modes"):
        features_of(np.zeros(2), 1.0, toy_ssm, 3)


def _sample_folder(ssm, tmp_path):
    """tmp_path/in: a sample of the toy SSM (image.png, mask.png, camera.json); tmp_path/ssm.npz."""
    from synth.core.dataset import encode
    from tests.recon.test_reconstruction import _sample

    image, mask, camera, _ = _sample(ssm)
    (tmp_path / "in").mkdir()
    (tmp_path / "in" / "image.png").write_bytes(encode("image.png", image))
    (tmp_path / "in" / "mask.png").write_bytes(encode("mask.png", (mask * 255).astype(np.uint8)))
    camera.save(tmp_path / "in" / "camera.json")
    save_ssm(ssm, tmp_path / "ssm.npz")


def test_method_writes_a_prediction_and_one_sigma_per_vertex(toy_ssm, tmp_path):
    _sample_folder(toy_ssm, tmp_path)
    # a prior predicting c = (0.5, 0) whatever the features, with mode-0 uncertainty only
    weights = np.zeros((2, 4))
    weights[0, -1] = 0.5
    prior = _prior(toy_ssm, weights=weights, cov=np.diag([0.25, 0.0]), floor=0.02)
    prior.save(tmp_path / "prior.json")
    method = get_method("learned-prior")
    assert isinstance(method, LearnedPriorMethod)
    options = {"ssm": str(tmp_path / "ssm.npz"), "prior": str(tmp_path / "prior.json"), "segmenter": "oracle",
               "subdivide": 1, "inject": False}
    method.check_options(options, tooth=26)
    out = tmp_path / "pred.ply"
    result = method(SampleInputs.from_folder(tmp_path / "in", tooth=26), out, options=options)
    mesh = trimesh.load(out, process=False)
    sigma = np.load(tmp_path / "pred.sigma.npy")
    assert sigma.shape == (len(mesh.vertices),) and np.all(sigma >= 0.02 - 1e-12)
    assert result.info["predicted_sigma"] == pytest.approx([0.5, 0.0])
    assert np.allclose(result.info["coefficients"], [0.5 * 2.0, 0.0])
    # the command line runs the same reconstruction and writes the sigma beside the PLY
    from synth.cli import main

    cli_out = tmp_path / "cli.ply"
    assert main(["reconstruct", str(tmp_path / "in"), "--ssm", options["ssm"], "--out", str(cli_out),
                 "--method", "learned-prior", "--segmenter", "oracle", "--set", f"prior={options['prior']}",
                 "--set", "subdivide=1", "--set", "inject=false"]) == 0
    assert np.allclose(np.load(tmp_path / "cli.sigma.npy"), sigma)
    assert np.allclose(trimesh.load(cli_out, process=False).vertices, mesh.vertices)
    assert json.loads(cli_out.with_suffix(".json").read_text())["method"] == "learned-prior"
    with pytest.raises(InputError, match="n_modes"):
        method.check_options({**options, "n_modes": 3}, tooth=26)
    with pytest.raises(InputError, match="refit"):
        method.check_options({**options, "refit": "all"}, tooth=26)


@pytest.mark.shared
@pytest.mark.parametrize("name", ["builtin", "builtin-ssm"])
@pytest.mark.parametrize("fdi", [26, 45])
def test_shipped_priors_belong_to_the_sjtu_ssm_and_beat_predicting_zero(sjtu_ssm_dir, monkeypatch, fdi, name):
    monkeypatch.setenv("TOOTHBENCH_SHARED", str(sjtu_ssm_dir.parents[2]))
    from recon.methods_builtin import resolve_ssm

    ssm = resolve_ssm("sjtu", fdi)
    prior = load_prior(name, fdi)
    prior.check(ssm)
    LearnedPriorMethod().check_options({"ssm": "sjtu", "segmenter": "oracle", "prior": name}, tooth=fdi)
    p = prior.provenance
    # learned on fits with exactly the settings the method fits with now
    assert p["n_cases"] >= 40 and p["fit_options"] == FIT_OPTIONS
    assert p["n_groups"] == p["n_cases"] // 2         # individuals, each seen from both views
    # on its own training cases, left out one at a time, it beats the SSM mean (zero)
    assert p["loo_error_sigma2"][f"{prior.ridge:g}"] < min(p["loo_error_intercept_only"], p["loo_error_zero"])
    kinds = {d.split("-")[0] for d in p["datasets"]}
    if name == "builtin":
        # the procedural teeth's offset from the SSM mean: the mean of c beats zero
        assert kinds == {"procedural", "ssm"} and p["loo_error_intercept_only"] < p["loo_error_zero"]
    else:
        # SSM samples only: their coefficients are drawn around zero
        assert kinds == {"ssm"} and p["loo_error_intercept_only"] > p["loo_error_zero"]
    assert np.all(np.linalg.eigvalsh(prior.covariance) > 0)
    with pytest.raises(InputError, match=f"no {name} learned prior ships for tooth 16"):
        load_prior(name, 16)


def test_shading_pose_chooses_the_lowest_shading_energy_among_the_alignments_candidates(toy_ssm, tmp_path):
    _sample_folder(toy_ssm, tmp_path)
    _prior(toy_ssm).save(tmp_path / "prior.json")
    method = get_method("shading-pose")
    assert isinstance(method, LearnedPriorMethod) and method.name == "shading-pose"
    options = {"ssm": str(tmp_path / "ssm.npz"), "prior": str(tmp_path / "prior.json"),
               "segmenter": "oracle", "subdivide": 1, "inject": False, "candidates": 3}
    method.check_options(options, tooth=26)
    inputs = SampleInputs.from_folder(tmp_path / "in", tooth=26)
    result = method(inputs, tmp_path / "pred.ply", options=options)
    info = result.info
    assert info["align"] == "shading" and len(info["shading_energies"]) == 3
    assert info["shading_chosen"] == int(np.argmin(info["shading_energies"]))
    assert "shading" in result.timings
    # learned-prior itself keeps the silhouette's choice
    plain = get_method("learned-prior")(SampleInputs.from_folder(tmp_path / "in", tooth=26),
                                        tmp_path / "lp.ply",
                                        options={k: v for k, v in options.items() if k != "candidates"})
    assert plain.info["align"] == "silhouette" and "shading_energies" not in plain.info
    # the command line runs the same reconstruction
    from synth.cli import main

    cli_out = tmp_path / "cli.ply"
    assert main(["reconstruct", str(tmp_path / "in"), "--ssm", options["ssm"], "--out", str(cli_out),
                 "--method", "shading-pose", "--segmenter", "oracle", "--set", f"prior={options['prior']}",
                 "--set", "subdivide=1", "--set", "inject=false", "--set", "candidates=3"]) == 0
    assert np.allclose(trimesh.load(cli_out, process=False).vertices,
                       trimesh.load(tmp_path / "pred.ply", process=False).vertices)
    written = json.loads(cli_out.with_suffix(".json").read_text())
    assert written["method"] == "shading-pose" and written["shading_chosen"] == info["shading_chosen"]
    # refit_from = "alignment" with refit = "none": the pose is the chosen candidate's, unfitted
    from recon.align import align_candidates, mesial_quadrant, undistort_mask
    from synth.core.camera import Camera
    from synth.core.dataset import decode

    held = method(inputs, tmp_path / "held.ply",
                  options={**options, "refit": "none", "refit_from": "alignment"})
    camera = Camera.load(tmp_path / "in" / "camera.json")
    mask = undistort_mask(decode(tmp_path / "in" / "mask.png") > 0, camera)
    candidates = align_candidates(toy_ssm.mesh(), mask, camera.K, n_refine=3,
                                  mesial_prior=mesial_quadrant(camera.T_cam_world))
    chosen = candidates[held.info["shading_chosen"]].pose
    np.testing.assert_allclose(np.asarray(held.info["pose"]), chosen.matrix, atol=1e-12)
    for bad, match in (({"align": "outline"}, "align"), ({"candidates": 0}, "candidates"),
                       ({"led_mm": [1, 2]}, "led_mm"), ({"refit_from": "start"}, "refit_from")):
        with pytest.raises(InputError, match=match):
            method.check_options({**options, **bad}, tooth=26)


def test_a_feature_beyond_the_training_spread_enters_at_the_clip(toy_ssm):
    from recon.learned_prior import FEATURE_CLIP, standardized

    # the last feature spread by 1e-5 over the training cases, as the fit's log pose scale did
    mean, scale = np.array([0.1, -0.2, 0.0]), np.array([1.0, 2.0, 1e-5])
    weights = np.array([[1.0, 0.0, 0.5, 0.1], [0.0, 2.0, -1.0, 0.0]])
    prior = LearnedPrior(26, 2, weights, mean, scale, np.eye(2), 0.05, 1.0,
                         {"n_points": len(toy_ssm.mean), "variances": toy_ssm.variances[:2].tolist()}, {},
                         LEGACY_FEATURE_SET)
    assert FEATURE_CLIP == 3.0
    # within the spread: the linear map itself
    np.testing.assert_allclose(prior.predict(np.array([0.6, 0.8, 2e-5])), weights @ [0.5, 0.5, 2.0, 1.0])
    # a scale that moved by 1e-4 (10 deviations out) and by -1e-3 (-100): read at +3 and -3
    np.testing.assert_allclose(prior.predict(np.array([0.6, 0.8, 1e-4])), weights @ [0.5, 0.5, 3.0, 1.0])
    np.testing.assert_allclose(prior.predict(np.array([0.6, 0.8, -1e-3])), weights @ [0.5, 0.5, -3.0, 1.0])
    np.testing.assert_allclose(standardized([10.1, -0.2, 0.0], mean, scale), [3.0, 0.0, 0.0])
    # the case's info counts the features read at the bound, over its views
    case = prior.case([np.array([0.6, 0.8, 2e-5]), np.array([5.0, 0.8, 1e-4])])
    assert case.info == {"features_clipped": 2}


@pytest.mark.parametrize("name", ["builtin", "builtin-ssm"])
@pytest.mark.parametrize("fdi", [26, 45])
def test_a_shipped_prior_reads_the_coefficients_and_not_the_pose_scale(fdi, name):
    from recon.learned_prior import load_choice

    prior = load_prior(name, fdi)
    choice = load_choice(fdi)
    # learned on the coefficients alone: the fit holds the scale (it spread by 2-15e-6 over the
    # training cases), so the log scale is no reading of the shape
    assert prior.feature_set == "coefficients" and choice.feature_set == "coefficients"
    assert prior.feature_mean.shape == (prior.n_modes,) == choice.feature_mean.shape
    row = np.r_[prior.feature_mean, 0.0]       # a fit at the training mean, scale 1
    off = row.copy()
    off[-1] = np.log(0.99988)                  # the real crown's scale that read 48 deviations out
    np.testing.assert_array_equal(prior.predict(off), prior.predict(row))
    assert choice.probability(off) == choice.probability(row)
    assert prior.case([off]).info["features_clipped"] == 0
    # the coefficients do move it: one training deviation on the first mode
    moved = row.copy()
    moved[0] += prior.feature_scale[0]
    assert np.abs(prior.predict(moved) - prior.predict(row)).max() > 1e-3
