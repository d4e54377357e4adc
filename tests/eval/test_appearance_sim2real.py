"""Appearance statistics (eval.appearance) against painted images, and the sim-to-real pairing
(eval.sim_to_real) against hand-computed rankings."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pandas as pd
import pytest
from scipy import stats
from skimage.color import lab2rgb

from eval.appearance import appearance, summarize_appearance
from eval.sim_to_real import format_sim_to_real, sim_to_real
from synth.core.errors import InputError


def _sample(folder, image, mask, labels=None):
    folder.mkdir(parents=True)
    cv2.imwrite(str(folder / "image.png"), image[..., ::-1])
    cv2.imwrite(str(folder / "mask.png"), np.where(mask, 255, 0).astype(np.uint8))
    if labels is not None:
        cv2.imwrite(str(folder / "labels.png"), labels.astype(np.uint16))
    return folder


def test_colour_and_highlights_of_a_painted_tooth(tmp_path):
    enamel_lab, gum_lab = (70.0, 5.0, 20.0), (45.0, 25.0, 15.0)
    h, w = 300, 400
    image = np.zeros((h, w, 3), np.uint8)
    gum = np.clip(lab2rgb(np.array([[gum_lab]]))[0, 0] * 255 + 0.5, 0, 255).astype(np.uint8)
    tooth = np.clip(lab2rgb(np.array([[enamel_lab]]))[0, 0] * 255 + 0.5, 0, 255).astype(np.uint8)
    image[:] = gum
    mask = np.zeros((h, w), bool)
    cv2.circle(image, (200, 150), 80, tooth.tolist(), -1)
    cv2.circle(mask.view(np.uint8), (200, 150), 80, 1, -1)
    spots = [(170, 120, 6), (230, 170, 4), (200, 190, 3)]
    for x, y, r in spots:
        cv2.circle(image, (x, y), r, (255, 255, 250), -1)
    labels = np.where(mask, 26, 0)
    stats_ = appearance(_sample(tmp_path / "s", image, mask, labels))
    n_mask = mask.sum()
    spot_area = sum(np.count_nonzero(cv2.circle(np.zeros((h, w), np.uint8), (x, y), r, 1, -1))
                    for x, y, r in spots)
    assert stats_["highlight_share"] == pytest.approx(spot_area / n_mask)
    assert stats_["highlight_blobs_per_10k"] == pytest.approx(3 * 1e4 / n_mask)
    assert stats_["enamel_L"] == pytest.approx(enamel_lab[0], abs=0.5)
    assert stats_["enamel_b"] == pytest.approx(enamel_lab[2], abs=0.7)
    assert stats_["enamel_L_std"] < 0.5
    assert stats_["gingiva_a"] == pytest.approx(gum_lab[1], abs=0.7)
    assert stats_["fissure_contrast"] == pytest.approx(0.0, abs=0.02)  # a flat tooth has no fissure
    # a dark groove painted across the tooth
    cv2.line(image, (140, 150), (260, 150), (tooth * 0.6).astype(np.uint8).tolist(), 3)
    grooved = appearance(_sample(tmp_path / "g", image, mask, labels))
    assert grooved["fissure_contrast"] > 0.2 and grooved["valley_mean"] > stats_["valley_mean"]
    assert summarize_appearance([stats_, grooved])["enamel_a"] == pytest.approx(
        (stats_["enamel_a"] + grooved["enamel_a"]) / 2)


def _results(path, rows):
    path.mkdir()
    pd.DataFrame(rows).to_csv(path / "results.csv", index=False)
    return path


def test_sim_to_real_pairs_cases_and_ranks_methods(tmp_path):
    real_rows, twin_rows = [], []
    values = {"a": [0.20, 0.30, 0.25], "b": [0.35, 0.25, 0.40], "c": [0.50, 0.45, 0.30]}
    twin_values = {"a": [0.18, 0.20, 0.22], "b": [0.30, 0.35, 0.33], "c": [0.40, 0.30, 0.45]}
    for method in values:
        for i, sample in enumerate(("p0-16", "p0-26", "p1-36")):
            base = {"sample": sample, "method": method, "ablation": "default", "status": "ok"}
            real_rows.append({**base, "rmsd_mm": values[method][i]})
            twin_rows.append({**base, "rmsd_mm": twin_values[method][i]})
    twin_rows.append({"sample": "p9-99", "method": "a", "ablation": "default", "status": "ok",
                      "rmsd_mm": 1.0})
    result = sim_to_real(_results(tmp_path / "real", real_rows), _results(tmp_path / "twin", twin_rows))
    assert result["n_pairs"] == 9
    by = {v["method"]: v for v in result["variants"]}
    assert by["a"]["real"] == pytest.approx(0.25) and by["a"]["difference"] == pytest.approx(0.20 - 0.25)
    assert by["b"]["tau_cases"] == pytest.approx(stats.kendalltau(values["b"], twin_values["b"]).statistic)
    per_case = {c["sample"]: c for c in result["cases"]}
    assert per_case["p0-16"]["tau_methods"] == pytest.approx(1.0) and per_case["p0-16"]["same_best"]
    assert per_case["p1-36"]["tau_methods"] == pytest.approx(
        stats.kendalltau([0.25, 0.40, 0.30], [0.22, 0.33, 0.45]).statistic)
    assert result["tau_overall"] == pytest.approx(1.0)  # a < b < c on both sides
    assert "| a | default | 3 |" in format_sim_to_real(result)
    json.dumps(result, allow_nan=False)


def test_sim_to_real_names_what_does_not_pair(tmp_path):
    real = _results(tmp_path / "real", [{"sample": "x", "method": "a", "ablation": "default",
                                         "status": "ok", "rmsd_mm": 0.2}])
    twin = _results(tmp_path / "twin", [{"sample": "y", "method": "a", "ablation": "default",
                                         "status": "ok", "rmsd_mm": 0.2}])
    with pytest.raises(InputError, match="no case of the real run pairs"):
        sim_to_real(real, twin)
    other = _results(tmp_path / "other", [{"method": "a", "status": "ok", "rmsd_mm": 0.2}])
    with pytest.raises(InputError, match=r"lacks the column\(s\) \['sample', 'ablation'\]"):
        sim_to_real(real, other)


def test_sim_to_real_counts_the_cases_it_could_not_compare(tmp_path):
    base = {"method": "a", "ablation": "default"}
    real = _results(tmp_path / "real", [{**base, "sample": "x", "status": "ok", "rmsd_mm": 0.2},
                                        {**base, "sample": "y", "status": "error", "rmsd_mm": float("nan")},
                                        {**base, "sample": "z", "status": "ok", "rmsd_mm": 0.3}])
    twin = _results(tmp_path / "twin", [{**base, "sample": "x", "status": "ok", "rmsd_mm": 0.1},
                                        {**base, "sample": "y", "status": "ok", "rmsd_mm": 0.2}])
    result = sim_to_real(real, twin)
    assert result["n_pairs"] == 1
    assert result["failed"] == {"real": ["y/a/default"], "twin": []}
    assert result["unpaired"] == {"real": ["z/a/default"], "twin": []}
    text = format_sim_to_real(result)
    assert "not compared: 1 real case(s) failed" in text and "z/a/default" in text
