"""prior = "auto": the classifier between the shipped priors (train/prior_choice.py) and its use."""

import json
from dataclasses import replace

import numpy as np
import pytest
import trimesh
from sklearn.linear_model import LogisticRegression

import recon.learned_prior as learned_prior
from recon.learned_prior import (LEGACY_FEATURE_SET, AutoPrior, LearnedPriorMethod, PriorChoice, load_choice,
                                  load_prior)
from recon.method_registry import SampleInputs
import recon.relief as relief_mod
from recon.methods import get_method
from recon.relief import POSE_REFIT_FROM, ShadingReliefMethod, TwoViewReliefMethod, sigma_scale_for
from synth.cli import main as cli_main
from synth.core.errors import InputError
from tests.recon.test_learned_prior import _prior, _sample_folder, toy_ssm  # noqa: F401 (a fixture)
from train.prior_choice import fit_choice, main as train_main


def _choice(weights, intercept, *, mean=None, scale=None, classes=("builtin", "builtin-ssm")):
    weights = np.asarray(weights, dtype=np.float64)
    return PriorChoice(26, classes, np.zeros_like(weights) if mean is None else np.asarray(mean, float),
                       np.ones_like(weights) if scale is None else np.asarray(scale, float), weights,
                       float(intercept), {}, LEGACY_FEATURE_SET)    # the whole row


def _two_populations(rng, n=60):
    """Rows of two populations apart along (1, -1, 0), each individual seen twice (its two views)."""
    centre = np.array([1.0, -1.0, 0.0])
    base = np.r_[rng.normal(size=(n, 3)) - centre, rng.normal(size=(n, 3)) + centre]
    x = np.repeat(base, 2, axis=0) + 0.1 * rng.normal(size=(4 * n, 3))
    y = np.repeat(np.r_[np.zeros(n, int), np.ones(n, int)], 2)
    return x * [1.0, 3.0, 0.5] + [0.0, 2.0, -1.0], y, np.repeat(np.arange(2 * n), 2)


def test_the_learned_choice_gives_scikit_learns_probabilities_and_finds_the_populations_direction(tmp_path):
    rng = np.random.default_rng(3)
    x, y, groups = _two_populations(rng)
    choice = fit_choice(x, y, fdi=26, classes=("builtin", "builtin-ssm"), groups=groups,
                        feature_set=LEGACY_FEATURE_SET)             # the whole row
    # the same probabilities as scikit-learn's own model of the standardised rows (the chosen C)
    z = (x - x.mean(axis=0)) / x.std(axis=0)
    reference = LogisticRegression(C=choice.provenance["C"], max_iter=5000).fit(z, y)
    ours = np.array([choice.probability(row) for row in x])
    assert np.allclose(ours, reference.predict_proba(z)[:, 1], atol=1e-6)
    # the decision direction in the raw features is the populations' (1, -1, 0) / scale
    direction = choice.weights / choice.feature_scale
    direction /= np.linalg.norm(direction)
    expected = np.array([1.0, -1.0 / 3.0, 0.0])
    assert direction @ (expected / np.linalg.norm(expected)) > 0.95
    held = choice.provenance["loo"][f"{choice.provenance['C']:g}"]
    assert held["accuracy"] > 0.8 and choice.provenance["n_groups"] == 120
    assert choice.provenance["n_rows"] == {"builtin": 120, "builtin-ssm": 120}
    # round trip
    again = PriorChoice.from_json(json.loads(choice.save(tmp_path / "c.json").read_text()))
    assert again.probability(x[0]) == pytest.approx(choice.probability(x[0]), abs=1e-12)


def test_twins_are_left_out_together():
    # labels that the features cannot predict, each individual twice (nearly the same features):
    # left out alone, a row's twin in the training set gives its label away to a model of more
    # features than individuals; left out together, the held-out accuracy is chance
    rng = np.random.default_rng(0)
    x = np.repeat(rng.normal(size=(40, 60)), 2, axis=0) + 0.05 * rng.normal(size=(80, 60))
    y = np.repeat(rng.permutation(np.r_[np.zeros(20, int), np.ones(20, int)]), 2)
    grouped = fit_choice(x, y, fdi=26, classes=("builtin", "builtin-ssm"), groups=np.repeat(np.arange(40), 2),
                         c_grid=(100.0,))
    alone = fit_choice(x, y, fdi=26, classes=("builtin", "builtin-ssm"), c_grid=(100.0,))
    assert alone.provenance["loo"]["100"]["accuracy"] > 0.9
    assert grouped.provenance["loo"]["100"]["accuracy"] < 0.7
    with pytest.raises(InputError, match="'builtin-ssm' has 1 individuals"):
        fit_choice(x[:6], np.r_[np.zeros(4, int), np.ones(2, int)], fdi=26,
                   classes=("builtin", "builtin-ssm"), groups=[0, 0, 1, 1, 2, 2])
    with pytest.raises(InputError, match="labels"):
        fit_choice(x, y + 1, fdi=26, classes=("builtin", "builtin-ssm"))


def test_a_coefficients_choice_cannot_read_a_population_told_by_the_log_scale_alone(tmp_path):
    # the two populations differ only in the rows' last value (the log scale), as a fit's held
    # scale could by chance: the whole row separates them, the coefficients do not
    rng = np.random.default_rng(6)
    n = 40
    x = np.repeat(rng.normal(size=(2 * n, 3)), 2, axis=0) + 0.05 * rng.normal(size=(4 * n, 3))
    y = np.repeat(np.r_[np.zeros(n, int), np.ones(n, int)], 2)
    x[:, 2] = 1e-5 * (2 * y - 1) + 1e-6 * rng.normal(size=len(y))
    groups = np.repeat(np.arange(2 * n), 2)
    kw = {"fdi": 26, "classes": ("builtin", "builtin-ssm"), "groups": groups}
    coeffs = fit_choice(x, y, **kw)
    whole = fit_choice(x, y, feature_set=LEGACY_FEATURE_SET, **kw)
    held = {name: c.provenance["loo"][f"{c.provenance['C']:g}"]["accuracy"]
            for name, c in (("coefficients", coeffs), ("whole", whole))}
    assert held["whole"] > 0.95 and held["coefficients"] < 0.7
    assert coeffs.feature_set == "coefficients" and coeffs.feature_mean.shape == (2,)
    # it reads the row's coefficients: the last value changes nothing
    assert coeffs.probability(np.array([0.2, 0.1, 1.0])) == coeffs.probability(np.array([0.2, 0.1, -1.0]))
    again = PriorChoice.from_json(json.loads(coeffs.save(tmp_path / "c.json").read_text()))
    assert again.feature_set == "coefficients"
    assert again.probability(x[5]) == pytest.approx(coeffs.probability(x[5]), abs=1e-12)
    with pytest.raises(InputError, match="prior choice of tooth 26 reads 2 features .coefficients. of a "
                                         "row of 3"):
        coeffs.probability(np.zeros(2))


def test_auto_joins_models_of_either_feature_set_over_one_row(toy_ssm):  # noqa: F811
    # a choice reading the whole row beside priors reading the coefficients only
    coeffs = replace(_prior(toy_ssm), weights=np.array([[1.0, 0.0, 0.5], [0.0, 1.0, -0.5]]),
                     feature_mean=np.zeros(2), feature_scale=np.ones(2), feature_set="coefficients")
    priors = {"builtin": _prior(toy_ssm), "builtin-ssm": coeffs}
    choice = _choice([0.0, 0.0, 1.0], 0.0, scale=[1.0, 1.0, 0.1])
    auto = AutoPrior(choice, priors, mix="pick")
    row = np.array([4.0, 0.0, 0.05])        # the first value beyond every bound, the last within the choice's
    case = auto.case([row])
    assert case.info["prior_chosen"] == "builtin-ssm"
    np.testing.assert_allclose(case.predictions[0], [3.5, -0.5])    # the first value read at +3
    assert case.info["features_clipped"] == 1
    assert auto.case([np.array([0.0, 0.0, 0.5])]).info["features_clipped"] == 1   # the choice's alone
    # a prior of another row length is refused with the counts
    short = replace(coeffs, weights=np.zeros((2, 2)), feature_mean=np.zeros(1), feature_scale=np.ones(1))
    with pytest.raises(InputError, match="rows of \\[2, 3\\] features"):
        AutoPrior(choice, {"builtin": _prior(toy_ssm), "builtin-ssm": short})


def test_pick_uses_the_likelier_populations_prior_and_blend_mixes_them(toy_ssm):  # noqa: F811
    w0, w1 = np.zeros((2, 4)), np.zeros((2, 4))
    w0[:, -1], w1[:, -1] = [1.0, 0.0], [-1.0, 2.0]
    priors = {"builtin": _prior(toy_ssm, weights=w0, cov=np.diag([0.3, 0.1]), floor=0.2),
              "builtin-ssm": _prior(toy_ssm, weights=w1, cov=np.diag([0.1, 0.2]), floor=0.05)}
    choice = _choice([2.0, 0.0, 0.0], 0.0)           # P(builtin-ssm) = logistic(2 f_0)
    assert choice.probability([0.0, 5.0, 5.0]) == pytest.approx(0.5)
    assert choice.probability([1.0, 0.0, 0.0]) == pytest.approx(1 / (1 + np.exp(-2.0)))
    assert _choice([800.0, 0.0, 0.0], 0.0).probability([-1.0, 0.0, 0.0]) == 0.0     # no overflow
    assert choice.probability([-800.0, 0.0, 0.0]) == pytest.approx(1 / (1 + np.exp(6.0)))  # read at -3
    pick = AutoPrior(choice, priors, mix="pick")
    case = pick.case([np.array([1.0, 0.0, 0.0])])
    assert case.info["prior_chosen"] == "builtin-ssm" and case.floor_mm == 0.05
    assert np.allclose(case.predictions[0], [-1.0, 2.0]) and np.allclose(case.covariance, np.diag([0.1, 0.2]))
    # two views: the mean of their probabilities (here 0.5 - 0.12 < 0.5)
    case = pick.case([np.array([1.0, 0.0, 0.0]), np.array([-1.5, 0.0, 0.0])])
    p = (1 / (1 + np.exp(-2.0)) + 1 / (1 + np.exp(3.0))) / 2
    assert case.info["prior_probability"]["builtin-ssm"] == pytest.approx(p)
    assert case.info["prior_chosen"] == "builtin" and len(case.predictions) == 2
    # blend: the moments of the mixture of N(c0, S0) and N(c1, S1), p the weight of the second
    f = np.array([0.3, 0.0, 0.0])
    p = choice.probability(f)
    case = AutoPrior(choice, priors, mix="blend").case([f])
    rng = np.random.default_rng(2)
    n = 400_000
    second = rng.random(n) < p
    draws = np.where(second[:, None], rng.multivariate_normal([-1.0, 2.0], np.diag([0.1, 0.2]), n),
                     rng.multivariate_normal([1.0, 0.0], np.diag([0.3, 0.1]), n))
    assert np.allclose(case.predictions[0], draws.mean(axis=0), atol=0.01)
    assert np.allclose(case.covariance, np.cov(draws.T), atol=0.01)
    assert case.floor_mm == pytest.approx(np.sqrt((1 - p) * 0.2 ** 2 + p * 0.05 ** 2))
    with pytest.raises(InputError, match="prior_mix: 'mean'"):
        AutoPrior(choice, priors, mix="mean")
    with pytest.raises(InputError, match="disagree"):
        AutoPrior(_choice([1.0, 0.0], 0.0), priors)


def test_bad_choice_files_are_named(tmp_path):
    path = tmp_path / "prior_choice_26.json"
    good = _choice([1.0, 0.0, 0.0], 0.0).to_json()
    for change, match in (({"format": "x"}, "format 'x'"), ({"weights": [1.0, 2.0]}, r"weights \(2,\)"),
                          ({"classes": ["builtin", "builtin"]}, "two different prior names"),
                          ({"feature_scale": [1.0, 0.0, 1.0]}, "scales > 0")):
        path.write_text(json.dumps({**good, **change}))
        with pytest.raises(InputError, match=match) as error:
            load_choice(26, path)
        assert str(path) in str(error.value)
    path.write_text("{")
    with pytest.raises(InputError, match="not readable as JSON"):
        load_choice(26, path)
    path.write_text(json.dumps(good))
    with pytest.raises(InputError, match="is for tooth 26, but the case is tooth 45"):
        load_choice(45, path)


def _shipped(monkeypatch, tmp_path, ssm, intercept):
    """Two priors of the toy SSM (floors 0.2 and 0.03) and a choice that always says `intercept`'s sign."""
    for name, floor in (("a", 0.2), ("b", 0.03)):
        (tmp_path / name).mkdir()
        weights = np.zeros((2, 4))
        weights[0, -1] = 0.5 if name == "a" else -0.5
        _prior(ssm, weights=weights, cov=np.diag([0.04, 0.0]), floor=floor).save(tmp_path / name /
                                                                                  "shape_prior_26.json")
    _choice([0.0, 0.0, 0.0], intercept).save(tmp_path / "a" / "prior_choice_26.json")
    monkeypatch.setattr(learned_prior, "MODELS_DIR", tmp_path / "a")
    monkeypatch.setattr(learned_prior, "BUILTIN_PRIORS",
                        {"builtin": tmp_path / "a", "builtin-ssm": tmp_path / "b"})


@pytest.mark.parametrize("intercept, chosen, floor, c0",
                         [(-6.0, "builtin", 0.2, 0.5), (6.0, "builtin-ssm", 0.03, -0.5)])
def test_learned_prior_auto_uses_the_chosen_priors_prediction_and_sigma(
        toy_ssm, tmp_path, monkeypatch, capsys, intercept, chosen, floor, c0):  # noqa: F811
    _sample_folder(toy_ssm, tmp_path)
    _shipped(monkeypatch, tmp_path, toy_ssm, intercept)
    options = {"ssm": str(tmp_path / "ssm.npz"), "prior": "auto", "prior_mix": "pick", "segmenter": "oracle",
               "subdivide": 0, "inject": False}
    method = LearnedPriorMethod()
    method.check_options(options, tooth=26)
    sample = SampleInputs.from_folder(tmp_path / "in", tooth=26)
    result = method(sample, tmp_path / "pred.ply", options=options)
    assert result.info["prior_chosen"] == chosen and result.info["prior"] == "auto"
    assert result.info["predicted_sigma"] == pytest.approx([c0, 0.0])
    sigma = np.load(tmp_path / "pred.sigma.npy")
    assert sigma.shape == (len(trimesh.load(tmp_path / "pred.ply", process=False).vertices),)
    assert sigma.min() == pytest.approx(floor, rel=1e-6)
    # blended (the default): the predictions mixed by p = logistic(intercept)
    p = 1 / (1 + np.exp(-intercept))
    blended = method(sample, tmp_path / "blend.ply", options={**options, "prior_mix": "blend"})
    assert blended.info["prior_probability"]["builtin-ssm"] == pytest.approx(p)
    assert blended.info["predicted_sigma"] == pytest.approx([0.5 * (1 - p) - 0.5 * p, 0.0])
    # the command line says which prior it took
    assert cli_main(["reconstruct", str(tmp_path / "in"), "--ssm", options["ssm"], "--tooth", "26",
                     "--out", str(tmp_path / "cli.ply"), "--method", "learned-prior", "--segmenter", "oracle",
                     "--set", "prior=auto", "--set", "prior_mix=pick", "--set", "subdivide=0"]) == 0
    assert f"prior auto: P(builtin-ssm) {p:.2f} -> {chosen}, " in capsys.readouterr().out
    assert np.allclose(np.load(tmp_path / "cli.sigma.npy").min(), floor)
    with pytest.raises(InputError, match="prior_mix: 'soft'"):
        method.check_options({**options, "prior_mix": "soft"}, tooth=26)
    with pytest.raises(InputError, match="needs the tooth's FDI number"):
        load_prior("auto", None)
    with pytest.raises(InputError, match="no prior choice ships for tooth 45 \\(shipped: 26\\)"):
        load_prior("auto", 45)
    # the relief methods choose the prior per case unless told otherwise
    relief = {"ssm": options["ssm"], "segmenter": "oracle"}
    ShadingReliefMethod().check_options(relief, tooth=26)
    TwoViewReliefMethod().check_options(relief, tooth=26)
    (tmp_path / "a" / "prior_choice_26.json").unlink()
    for relief_method in (ShadingReliefMethod(), TwoViewReliefMethod()):
        with pytest.raises(InputError, match="'auto': no prior choice ships for tooth 26"):
            relief_method.check_options(relief, tooth=26)
        relief_method.check_options({**relief, "prior": "builtin"}, tooth=26)


def test_the_relief_sigma_scale_follows_the_prior_the_case_used(toy_ssm, tmp_path, monkeypatch,  # noqa: F811
                                                                  capsys):
    _sample_folder(toy_ssm, tmp_path)
    _shipped(monkeypatch, tmp_path, toy_ssm, 1.0)
    monkeypatch.setattr(relief_mod, "SIGMA_SCALES", {"builtin": 0.5, "builtin-ssm": 1.5})
    # the prior's part of the scale alone: the relief's own factor (tests/recon/test_relief.py) held at 1
    monkeypatch.setattr(relief_mod, "SIGMA_RELIEF_SLOPE", 0.0)
    p = 1 / (1 + np.exp(-1.0))
    options = {"ssm": str(tmp_path / "ssm.npz"), "segmenter": "oracle", "subdivide": 0, "inject": False,
               "candidates": 2, "relief_iterations": 3}
    sample = SampleInputs.from_folder(tmp_path / "in", tooth=26)
    base_options = {**options, "refit_from": POSE_REFIT_FROM, "sigma_scale": 1.0}
    base_options.pop("relief_iterations")
    # (prior options, expected scale): the named prior's, the pick's, the blend's mixture, an override
    for extra, scale in (({"prior": "builtin"}, 0.5), ({"prior_mix": "pick"}, 1.5),
                         ({"prior_mix": "blend"}, 0.5 * (1 - p) + 1.5 * p), ({"sigma_scale": 0.9}, 0.9)):
        prior = {"prior": extra.get("prior", "auto"), "prior_mix": extra.get("prior_mix", "blend")}
        get_method("shading-pose")(sample, tmp_path / "sp.ply", options={**base_options, **prior})
        result = get_method("shading-relief")(sample, tmp_path / "sr.ply", options={**options, **extra})
        assert result.info["sigma_scale"] == pytest.approx(scale)
        np.testing.assert_allclose(np.load(tmp_path / "sr.sigma.npy"),
                                   scale * np.load(tmp_path / "sp.sigma.npy"), rtol=1e-9)
    # the command line says which scale it took
    assert cli_main(["reconstruct", str(tmp_path / "in"), "--ssm", options["ssm"], "--tooth", "26",
                     "--out", str(tmp_path / "cli.ply"), "--method", "shading-relief",
                     "--segmenter", "oracle", "--set", "subdivide=0", "--set", "inject=false",
                     "--set", "candidates=2", "--set", "relief_iterations=3"]) == 0
    assert f"blended, sigma scale {0.5 * (1 - p) + 1.5 * p:.2f}, " in capsys.readouterr().out
    # from the info alone; a prior file keeps the one scale
    assert sigma_scale_for({"prior": "builtin-ssm"}) == 1.5
    assert sigma_scale_for({"prior": str(tmp_path / "prior.json")}) == relief_mod.SIGMA_SCALE
    assert sigma_scale_for({"prior": "auto", "prior_classes": ["builtin", "builtin-ssm"],
                            "prior_probability": {"builtin-ssm": 0.25}}) == pytest.approx(0.75)


def test_training_command_labels_rows_by_dataset_and_refuses_a_bad_class(tmp_path, capsys):
    rng = np.random.default_rng(5)
    x, y, groups = _two_populations(rng, n=12)
    rows = tmp_path / "rows.jsonl"
    names = {0: "procedural-t26-v1-s800", 1: "ssm-t26-v1-s810"}
    rows.write_text("".join(json.dumps({"sample": str(tmp_path / names[int(label)] / "samples" / f"{g:06d}"),
                                        "tooth": 26, "view": 1, "features": row.tolist()}) + "\n"
                            for row, label, g in zip(x, y, groups)))
    out = tmp_path / "models"
    assert train_main(["--rows", str(rows), "--class", "builtin=procedural-*", "--class", "builtin-ssm=ssm-*",
                       "--out-dir", str(out)]) == 0
    choice = load_choice(26, out / "prior_choice_26.json")
    assert choice.provenance["n_rows"] == {"builtin": 24, "builtin-ssm": 24}
    assert choice.provenance["n_groups"] == 24
    assert choice.provenance["datasets"] == {"builtin": [names[0]], "builtin-ssm": [names[1]]}
    assert np.mean([(choice.probability(row) > 0.5) == label for row, label in zip(x, y)]) > 0.9
    assert choice.feature_set == "coefficients" and choice.feature_mean.shape == (2,)
    assert train_main(["--rows", str(rows), "--class", "builtin=procedural-*", "--class", "builtin-ssm=ssm-*",
                       "--out-dir", str(tmp_path / "whole"), "--feature-set", "coefficients+log-scale"]) == 0
    assert load_choice(26, tmp_path / "whole" / "prior_choice_26.json").feature_mean.shape == (3,)
    assert train_main(["--rows", str(rows), "--class", "builtin=x*", "--out-dir", str(out)]) == 2
    assert "1 --class given; expected two" in capsys.readouterr().err
    assert train_main(["--rows", str(rows), "--class", "mine=x*", "--class", "builtin=y*",
                       "--out-dir", str(out)]) == 2
    assert "'mine' is no shipped prior" in capsys.readouterr().err


@pytest.mark.shared
@pytest.mark.parametrize("fdi", [26, 45])
def test_the_shipped_choice_tells_its_training_populations_apart(sjtu_ssm_dir, monkeypatch, fdi):
    monkeypatch.setenv("TOOTHBENCH_SHARED", str(sjtu_ssm_dir.parents[2]))
    from recon.methods_builtin import resolve_ssm

    ssm = resolve_ssm("sjtu", fdi)
    prior = load_prior("auto", fdi)
    assert isinstance(prior, AutoPrior)
    prior.check(ssm)
    LearnedPriorMethod().check_options({"ssm": "sjtu", "segmenter": "oracle", "prior": "auto"}, tooth=fdi)
    p = prior.choice.provenance
    assert prior.choice.classes == ("builtin", "builtin-ssm")
    # learned on the rows of both shipped priors' populations, individuals left out together
    assert p["n_rows"]["builtin"] >= 60 and p["n_rows"]["builtin-ssm"] >= 50
    assert p["n_groups"] == (p["n_rows"]["builtin"] + p["n_rows"]["builtin-ssm"]) // 2
    held = p["loo"][f"{p['C']:g}"]
    # held out, the shipped choices tell 84-94% of each population apart (tooth 45's SSM samples the
    # least: 47 of 56); a choice at chance would sit near 50%
    assert held["accuracy_builtin"] > 0.8 and held["accuracy_builtin-ssm"] > 0.8
    # the SSM's own mean shape, fitted exactly (coefficients zero, scale one), looks like an SSM sample
    assert prior.choice.probability(np.zeros(prior.n_modes + 1)) > 0.5


def test_auto_counts_the_features_any_of_its_models_reads_at_the_bound(toy_ssm):  # noqa: F811
    priors = {"builtin": _prior(toy_ssm), "builtin-ssm": _prior(toy_ssm)}
    # the choice's spread of the last feature is narrow (0.1): 0.5 is beyond its bound, not the priors'
    choice = _choice([1.0, 0.0, 0.0], 0.0, scale=[1.0, 1.0, 0.1])
    case = AutoPrior(choice, priors).case([np.array([0.0, 0.0, 0.5]), np.array([4.0, 0.0, 0.5])])
    assert case.info["features_clipped"] == 3
    assert AutoPrior(choice, priors).case([np.zeros(3)]).info["features_clipped"] == 0


def test_the_choice_reads_a_feature_beyond_the_training_spread_at_the_clip():
    choice = _choice([0.5, -0.47], 0.2, mean=[0.0, 3e-6], scale=[1.0, 1.5e-5])
    at_bound = 0.5 * (1.0 + np.tanh(0.5 * (0.5 * 1.0 - 0.47 * -3.0 + 0.2)))
    # the fit's log pose scale 1e-4 below the training mean: -7 deviations, read at -3
    assert choice.probability(np.array([1.0, 3e-6 - 1e-4])) == pytest.approx(at_bound, abs=1e-12)
    inside = 0.5 * (1.0 + np.tanh(0.5 * (0.5 * 1.0 - 0.47 * 2.0 + 0.2)))
    assert choice.probability(np.array([1.0, 3e-6 + 3e-5])) == pytest.approx(inside, abs=1e-12)
