"""Highlight-removal scores (eval.highlight_scores) against hand-computed values, and the
`toothbench highlight` commands on a tiny rendered dataset."""

from __future__ import annotations

import json

import numpy as np
import pytest

from eval.highlight_scores import (PSNR_CAP_DB, ciede2000_in_mask, detection_scores, highlight_energy_left,
                                   psnr_in_mask, score_highlight_removal, ssim_in_mask)
from synth.core.errors import InputError


def _images(seed=0, h=40, w=50):
    rng = np.random.default_rng(seed)
    truth = rng.integers(40, 200, (h, w, 3)).astype(np.uint8)
    mask = np.zeros((h, w), bool)
    mask[5:35, 10:40] = True
    return truth, mask


def test_identical_images_score_perfectly():
    truth, mask = _images()
    assert psnr_in_mask(truth, truth, mask) == PSNR_CAP_DB     # documented cap, not inf
    assert ssim_in_mask(truth, truth, mask) == pytest.approx(1.0)
    assert ciede2000_in_mask(truth, truth, mask) == pytest.approx(0.0, abs=1e-9)


def test_constant_offset_gives_the_known_psnr():
    truth, mask = _images()
    out = truth + 5   # MSE 25 -> 10 log10(255^2 / 25) = 34.151 dB
    assert psnr_in_mask(out, truth, mask) == pytest.approx(10 * np.log10(255 ** 2 / 25), abs=1e-9)
    assert psnr_in_mask(out, truth, mask) == pytest.approx(34.1514, abs=1e-4)
    # errors outside the mask do not count
    out2 = truth.copy()
    out2[~mask] = 0
    assert psnr_in_mask(out2, truth, mask) == PSNR_CAP_DB


def test_ciede2000_of_a_known_grey_step():
    # sRGB grey 128 vs 138: L* 53.585 vs 57.376, both achromatic; CIEDE2000 of a pure lightness step
    # is dL / (1 + 0.015 (L50 - 50)^2 / sqrt(20 + (L50 - 50)^2)) (Sharma 2005, a = b = 0)
    a = np.full((4, 4, 3), 128, np.uint8)
    b = np.full((4, 4, 3), 138, np.uint8)
    from skimage.color import rgb2lab

    la, lb = rgb2lab(a[:1, :1] / 255.0)[0, 0, 0], rgb2lab(b[:1, :1] / 255.0)[0, 0, 0]
    lm = (la + lb) / 2
    expected = (lb - la) / (1 + 0.015 * (lm - 50) ** 2 / np.sqrt(20 + (lm - 50) ** 2))
    assert ciede2000_in_mask(b, a, np.ones((4, 4), bool)) == pytest.approx(expected, abs=1e-3)


def test_detection_scores_on_known_masks():
    truth = np.zeros((10, 10), bool)
    truth[0:4, 0:5] = True                      # 20 true pixels
    detected = np.zeros((10, 10), bool)
    detected[2:6, 0:5] = True                   # 20 detected, 10 of them true
    p, r, f = detection_scores(detected, truth)
    assert (p, r, f) == pytest.approx((0.5, 0.5, 0.5))
    detected[0:2, 0:5] = True                   # 30 detected, all 20 true found
    p, r, f = detection_scores(detected, truth)
    assert (p, r, f) == pytest.approx((2 / 3, 1.0, 0.8))
    p, r, f = detection_scores(np.zeros_like(truth), truth)
    assert np.isnan(p) and r == 0 and np.isnan(f)
    mask = np.zeros_like(truth)
    mask[:, 5:] = True                          # nothing true or detected inside: all undefined
    assert all(np.isnan(v) for v in detection_scores(detected, truth, mask))


def test_energy_left_is_one_for_the_input_and_zero_for_the_truth():
    truth, mask = _images()
    highlight = np.zeros(mask.shape, bool)
    highlight[10:20, 15:25] = True
    image = truth.copy()
    image[highlight] = 250
    assert highlight_energy_left(image, image, truth, highlight, mask) == pytest.approx(1.0)
    assert highlight_energy_left(image, truth, truth, highlight, mask) == 0.0
    darker = np.where(highlight[..., None], 0, truth).astype(np.uint8)
    assert highlight_energy_left(image, darker, truth, highlight, mask) == 0.0
    assert np.isnan(highlight_energy_left(truth, truth, truth, highlight, mask))


def test_score_highlight_removal_collects_every_score():
    truth, mask = _images()
    scores = score_highlight_removal(truth, truth, mask, image=truth, highlight=np.zeros_like(mask))
    assert scores.psnr_db == PSNR_CAP_DB and np.isnan(scores.f1) and scores.n_mask_px == mask.sum()


def test_mismatched_inputs_raise_input_error():
    truth, mask = _images()
    with pytest.raises(InputError, match="expected \\(40, 50\\) to match the ground truth"):
        psnr_in_mask(truth[:-1], truth, mask)
    with pytest.raises(InputError, match="expected \\(H, W, 3\\) uint8"):
        ssim_in_mask(truth.astype(float), truth, mask)
    with pytest.raises(InputError, match="mask is \\(39, 50\\)"):
        ciede2000_in_mask(truth, truth, mask[:-1])


# -- CLI on a tiny rendered dataset ----------------------------------------------------------------

@pytest.fixture(scope="module")
def tiny_dataset(tmp_path_factory):
    from synth.cli import main

    root = tmp_path_factory.mktemp("hl") / "data"
    assert main(["generate", "test_small", "--out", str(root), "--n", "1", "--seed", "0",
                 "--spp", "2"]) == 0
    return root


def test_highlight_score_cli_writes_json_and_csv(tiny_dataset, tmp_path, capsys):
    from synth.cli import main

    assert main(["highlight", "score", str(tiny_dataset), "--method", "none", "--out",
                 str(tmp_path / "none")]) == 0
    summary = json.loads((tmp_path / "none" / "scores.json").read_text())["summary"]
    assert summary["energy_left"] == pytest.approx(1.0) and summary["n"] == 1
    assert (tmp_path / "none" / "scores.csv").read_text().startswith("id,method,method_s,psnr_db")
    assert main(["highlight", "score", str(tiny_dataset), "--method", "shen2013",
                 "--option", "n_clusters=2"]) == 0
    assert "mean" in capsys.readouterr().out


def test_highlight_score_cli_refuses_reconstruct_and_bad_datasets(tiny_dataset, tmp_path, capsys):
    from synth.cli import main

    assert main(["highlight", "score", str(tiny_dataset), "--method", "none",
                 "--reconstruct", "proposed"]) == 2
    assert "highlight_geometry.toml" in capsys.readouterr().err
    assert main(["highlight", "score", str(tmp_path), "--method", "none"]) == 2
    assert "no manifest.jsonl" in capsys.readouterr().err
    assert main(["highlight", "score", str(tiny_dataset), "--method", "nope"]) == 2
    assert "not known" in capsys.readouterr().err


def test_highlight_sweep_renders_scores_and_reports(tmp_path):
    from synth.cli import main

    suite = tmp_path / "sweep.toml"
    suite.write_text('name = "t"\nscene = "test_small"\nn = 1\nspp = 2\nscale = 0.15\n'
                     'methods = ["none", "telea"]\n'
                     '[axes]\n"materials.enamel.saliva_coverage" = [0.0, 1.0]\n')
    assert main(["highlight", "sweep", str(suite), "--out", str(tmp_path / "run")]) == 0
    import pandas as pd

    table = pd.read_csv(tmp_path / "run" / "sweep.csv")
    assert len(table) == 4 and set(table["method"]) == {"none", "telea"}
    assert "data:image/png;base64" in (tmp_path / "run" / "report.html").read_text()
    bad = tmp_path / "bad.toml"
    bad.write_text('methods = ["none"]\n[axes]\n"materials.enamel.wetness" = [1.0]\n')
    assert main(["highlight", "sweep", str(bad), "--out", str(tmp_path / "bad")]) == 2


@pytest.mark.slow
def test_highlight_sweep_takes_vector_values_and_per_axis_overrides(tmp_path):
    from synth.cli import main

    suite = tmp_path / "sweep.toml"
    suite.write_text('name = "t"\nscene = "test_small"\nn = 1\nspp = 2\nscale = 0.15\n'
                     'methods = ["none"]\n[axes]\n"light.offset_mm" = [[0.0, 0.0, 0.0]]\n'
                     '"light.radius_mm" = [1.0]\n'
                     '[axis_overrides."light.radius_mm"]\n"light.kind" = "area"\n')
    assert main(["highlight", "sweep", str(suite), "--out", str(tmp_path / "run"), "--no-report"]) == 0
    import pandas as pd

    table = pd.read_csv(tmp_path / "run" / "sweep.csv")
    assert list(table["value"]) == ["[0, 0, 0]", "1.0"]
    assert table["light_offset_x_mm"].iloc[0] == 0 and list(table["light_kind"]) == ["spot", "area"]
    datasets = tmp_path / "run" / "datasets"
    assert {p.name for p in datasets.iterdir()} == {"light.offset_mm=0,0,0", "light.radius_mm=1.0"}
    scene = json.loads((datasets / "light.radius_mm=1.0" / "samples" / "000000" / "scene.json").read_text())
    assert scene["light"]["kind"] == "area" and scene["light"]["radius_mm"] == 1.0


def test_highlight_sweep_refuses_overrides_of_an_axis_it_does_not_sweep(tmp_path):
    from eval.highlight import run_sweep, sweep_from_dict

    config = sweep_from_dict({"methods": ["none"], "axes": {"light.intensity": [100.0]},
                              "axis_overrides": {"light.radius_mm": {"light.kind": "area"}}})
    with pytest.raises(InputError, match=r"axis_overrides.'light.radius_mm': no such axis; axes: "
                                         r"\['light.intensity'\]"):
        run_sweep(config, tmp_path / "run", progress=False)
