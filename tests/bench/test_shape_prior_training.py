"""train/shape_prior.py: rows in, a prior the method accepts out (the extraction itself runs the
reconstruction and `fit_ssm`, both tested on their own)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from recon.learned_prior import load_prior
from train import shape_prior


def test_rows_become_a_prior_for_the_sjtu_ssm(sjtu_ssm_dir, tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("TOOTHBENCH_SHARED", str(sjtu_ssm_dir.parents[2]))
    from recon.methods_builtin import resolve_ssm

    ssm = resolve_ssm("sjtu", 45)
    rng = np.random.default_rng(0)
    rows = tmp_path / "rows.jsonl"
    x = rng.normal(size=(24, 11))
    y = 0.5 * x[:, :10] + np.r_[[-1.0], np.zeros(9)] + 0.1 * rng.normal(size=(24, 10))
    rows.write_text("".join(json.dumps({"sample": f"/d/ds-{i % 2}/samples/{i:06d}", "tooth": 45, "view": 1,
                                        "features": list(x[i]), "targets": list(y[i]), "floor_mm": 0.2})
                            + "\n" for i in range(24)))
    assert shape_prior.main(["--rows", str(rows), "--out-dir", str(tmp_path / "models")]) == 0
    out = capsys.readouterr().out
    assert "0 samples to extract" in out and "tooth 45: 24 cases" in out
    prior = load_prior(tmp_path / "models" / "shape_prior_{tooth}.json", 45)
    prior.check(ssm)
    assert prior.provenance["datasets"] == ["ds-0", "ds-1"] and prior.floor_mm == pytest.approx(0.2)
    assert np.allclose(prior.predict(np.zeros(11)), [-1.0] + [0.0] * 9, atol=0.3)
    # the coefficients alone by default; the whole row (as the priors before the field) on request
    assert prior.feature_set == "coefficients" and prior.feature_mean.shape == (10,)
    assert np.array_equal(prior.predict(x[0]), prior.predict(np.r_[x[0][:10], 5.0]))
    assert shape_prior.main(["--rows", str(rows), "--out-dir", str(tmp_path / "whole"),
                             "--feature-set", "coefficients+log-scale"]) == 0
    whole = load_prior(tmp_path / "whole" / "shape_prior_45.json", 45)
    assert whole.feature_set == "coefficients+log-scale" and whole.feature_mean.shape == (11,)


def test_a_folder_that_is_no_dataset_is_named(tmp_path, capsys):
    assert shape_prior.main(["--dataset", str(tmp_path), "--rows", str(tmp_path / "r.jsonl")]) == 2
    assert "no manifest.jsonl" in capsys.readouterr().err


def test_only_learns_from_the_rows_of_the_named_datasets(sjtu_ssm_dir, tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("TOOTHBENCH_SHARED", str(sjtu_ssm_dir.parents[2]))
    rng = np.random.default_rng(1)
    rows = tmp_path / "rows.jsonl"
    x = rng.normal(size=(48, 11))
    # two populations of targets: the rows of procedural-* predict +1 in the first mode, ssm-* -1
    names = ["procedural-t45-v1-s800-ab", "ssm-t45-v1-s810-cd"]
    y = np.zeros((48, 10))
    y[:, 0] = np.where(np.arange(48) % 2 == 0, 1.0, -1.0) + 0.01 * rng.normal(size=48)
    rows.write_text("".join(json.dumps({"sample": f"/d/{names[i % 2]}/samples/{i:06d}", "tooth": 45,
                                        "view": 1, "features": list(x[i]), "targets": list(y[i]),
                                        "floor_mm": 0.2}) + "\n" for i in range(48)))
    for pattern, sign in (("procedural-*", 1.0), ("ssm-*-s810-*", -1.0)):
        out = tmp_path / pattern.split("-")[0]
        assert shape_prior.main(["--rows", str(rows), "--only", pattern, "--out-dir", str(out)]) == 0
        prior = load_prior(out / "shape_prior_45.json", 45)
        assert prior.provenance["n_cases"] == 24 and prior.provenance["datasets"] == [names[sign < 0]]
        assert prior.predict(np.zeros(11))[0] == pytest.approx(sign, abs=0.05)
    assert shape_prior.main(["--rows", str(rows), "--only", "real-*", "--out-dir", str(tmp_path / "x")]) == 2
    assert "no row of" in capsys.readouterr().err and not (tmp_path / "x").exists()


@pytest.mark.parametrize("name, kind, seed, individuals", [("procedural-s800", "procedural", 800, 15),
                                                           ("procedural-s830", "procedural", 830, 20),
                                                           ("ssm-s810", "ssm", 810, 8),
                                                           ("ssm-s831", "ssm", 831, 20)])
def test_the_training_suites_name_their_datasets_for_the_training_patterns(
        name, kind, seed, individuals, sjtu_ssm_dir, tmp_path, monkeypatch):
    monkeypatch.setenv("TOOTHBENCH_SHARED", str(sjtu_ssm_dir.parents[2]))
    from eval.suite import plan_datasets
    from eval.suite_config import load_suite

    path = shape_prior.REPO / "train" / "suites" / f"{name}.toml"
    suite = load_suite(path)
    plan = plan_datasets(suite, tmp_path, base=path.parent)
    assert sorted(plan) == [(t, v, seed) for t in (26, 45) for v in (1, 2)]
    assert suite.individual_indices == list(range(individuals))
    for (tooth, view, _), (config, folder) in plan.items():
        assert folder.name.startswith(f"{kind}-t{tooth}-v{view}-s{seed}-")
        assert config.render.spp == 1 and config.tooth.fdi == tooth and config.camera.view == view
        assert config.tooth.source.startswith("ssm:") == (kind == "ssm")
