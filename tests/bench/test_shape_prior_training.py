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
