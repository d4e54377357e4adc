"""Highlight-removal scores (eval.highlight_scores) against hand-computed values, and the
`toothbench highlight` commands on a tiny rendered dataset."""

from __future__ import annotations

import json

import numpy as np
import pytest

from eval.highlight_scores import (
    PSNR_CAP_DB,
    SSIM_OPTIONS,
    ciede2000_in_mask,
    crop_box,
    detection_scores,
    gain_in_mask,
    highlight_energy_left,
    psnr_gain_in_mask,
    psnr_in_mask,
    psnr_on_highlights,
    score_highlight_removal,
    ssim_in_mask,
)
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


def _gaussian_ssim_at(x, y, r, c):
    """SSIM at pixel (r, c) by Wang et al. 2004, eq. 13-16 with the 11x11 Gaussian of sigma 1.5
    (normalised), K1 0.01, K2 0.03, L 255, averaged over RGB: written out here, not skimage."""
    d = np.arange(-5, 6)
    g = np.exp(-d ** 2 / (2 * 1.5 ** 2))
    w = np.outer(g, g) / np.outer(g, g).sum()
    c1, c2 = (0.01 * 255) ** 2, (0.03 * 255) ** 2
    values = []
    for ch in range(3):
        a = x[r - 5:r + 6, c - 5:c + 6, ch].astype(float)
        b = y[r - 5:r + 6, c - 5:c + 6, ch].astype(float)
        ma, mb = (w * a).sum(), (w * b).sum()
        va, vb = (w * a * a).sum() - ma ** 2, (w * b * b).sum() - mb ** 2
        cab = (w * a * b).sum() - ma * mb
        values.append((2 * ma * mb + c1) * (2 * cab + c2) / ((ma ** 2 + mb ** 2 + c1) * (va + vb + c2)))
    return float(np.mean(values))


def test_ssim_is_the_gaussian_window_of_wang_2004():
    from skimage.metrics import structural_similarity

    truth, mask = _images()
    rng = np.random.default_rng(1)
    out = truth.copy()
    noisy = np.clip(truth.astype(int) + rng.integers(-30, 31, truth.shape), 0, 255).astype(np.uint8)
    out[mask] = noisy[mask]
    # one pixel: the formula written out (outside that one-pixel mask the output counts as the truth)
    one = np.zeros_like(mask)
    one[20, 25] = True
    seen = truth.copy()
    seen[20, 25] = out[20, 25]
    assert ssim_in_mask(out, truth, one) == pytest.approx(_gaussian_ssim_at(seen, truth, 20, 25), abs=1e-9)
    assert ssim_in_mask(out, truth, mask) == pytest.approx(
        np.mean([_gaussian_ssim_at(out, truth, r, c) for r, c in zip(*np.nonzero(mask))]), abs=1e-9)
    # the whole mask: skimage's full map of the whole image, read inside the mask (out differs from
    # truth only there, so the crop and the background replacement change nothing)
    _, full = structural_similarity(out, truth, channel_axis=-1, data_range=255, full=True,
                                    gaussian_weights=True, sigma=1.5, use_sample_covariance=False)
    assert ssim_in_mask(out, truth, mask) == pytest.approx(full.mean(-1)[mask].mean(), abs=1e-9)
    # ... and not the 7x7 uniform window it used to be
    _, uniform = structural_similarity(out, truth, channel_axis=-1, data_range=255, full=True)
    assert abs(ssim_in_mask(out, truth, mask) - uniform.mean(-1)[mask].mean()) > 1e-3
    assert SSIM_OPTIONS["sigma"] == 1.5 and SSIM_OPTIONS["K1"] == 0.01 and SSIM_OPTIONS["K2"] == 0.03


def test_ssim_ignores_what_lies_outside_the_mask():
    truth, mask = _images()
    out = truth.copy()
    out[~mask] = 0          # a method that blackened the background, or left its highlights in
    assert ssim_in_mask(out, truth, mask) == pytest.approx(1.0)


def test_gain_invariant_psnr_forgives_an_exposure_shift_and_plain_psnr_does_not():
    truth, mask = _images()
    truth = (truth // 5 * 5).astype(np.uint8)            # 0.8 x truth is then exact in 8 bits
    dark = (truth.astype(int) * 4 // 5).astype(np.uint8)
    assert gain_in_mask(dark, truth, mask) == pytest.approx(1.25, abs=1e-12)
    assert psnr_gain_in_mask(dark, truth, mask) == PSNR_CAP_DB
    plain = psnr_in_mask(dark, truth, mask)
    expected = 10 * np.log10(255 ** 2 / np.mean((truth[mask].astype(float) * 0.2) ** 2))
    assert plain == pytest.approx(expected, abs=1e-9) and plain < 30
    # the least-squares gain never scores below the plain PSNR (g = 1 is one candidate), and cannot
    # fix a structural error: zero-mean noise stays as bad
    noisy = np.clip(truth + np.random.default_rng(2).normal(0, 10, truth.shape), 0, 255).astype(np.uint8)
    assert 0 <= psnr_gain_in_mask(noisy, truth, mask) - psnr_in_mask(noisy, truth, mask) < 0.1


def test_highlight_psnr_counts_exactly_the_highlight_pixels_on_the_tooth():
    truth, mask = _images()
    highlight = np.zeros(mask.shape, bool)
    highlight[10:14, 12:20] = True                        # on the tooth
    highlight[0:3, 0:5] = True                            # off the tooth (outside the mask): not counted
    out = truth.astype(int)
    out[10:14, 12:20] += 10                               # error 10 on every highlight pixel
    out[20:30, 20:30] += 40                               # tooth pixels that are not highlights
    out[0:3, 0:5] = 0
    out = np.clip(out, 0, 255).astype(np.uint8)
    assert np.all(truth[10:14, 12:20] <= 245)
    assert psnr_on_highlights(out, truth, highlight, mask) == pytest.approx(10 * np.log10(255 ** 2 / 100),
                                                                            abs=1e-9)
    assert psnr_in_mask(out, truth, mask) < psnr_on_highlights(out, truth, highlight, mask)
    assert np.isnan(psnr_on_highlights(out, truth, np.zeros_like(mask), mask))
    scores = score_highlight_removal(out, truth, mask, image=out, highlight=highlight)
    assert scores.psnr_highlight_db == pytest.approx(10 * np.log10(255 ** 2 / 100), abs=1e-9)
    assert scores.n_highlight_px == 32


def test_crop_box_grows_and_clamps():
    mask = np.zeros((40, 50), bool)
    mask[5:35, 10:40] = True
    assert crop_box(mask, margin_px=3) == (slice(2, 38), slice(7, 43))
    assert crop_box(mask, margin_px=20) == (slice(0, 40), slice(0, 50))
    assert crop_box(np.zeros((4, 6), bool)) == (slice(0, 4), slice(0, 6))
    with pytest.raises(InputError, match="margin_px -1 is negative"):
        crop_box(mask, margin_px=-1)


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
    assert main(["highlight", "score", str(tiny_dataset), "--method", "telea",
                 "--option", "radius_px=3"]) == 0
    assert "mean" in capsys.readouterr().out


_RECORDER = """import sys, json
import cv2
image = cv2.imread(sys.argv[1])
cv2.imwrite(sys.argv[2], image)
open(sys.argv[3], "a").write(json.dumps(list(image.shape)) + "\\n")
"""


def test_every_method_gets_the_tooths_crop_or_the_full_frame(tiny_dataset, tmp_path):
    from eval.highlight import score_dataset
    from synth import Dataset

    script, log = tmp_path / "recorder.py", tmp_path / "shapes.jsonl"
    script.write_text(_RECORDER)
    spec = f"command:{{python}} {script} {{in}} {{out}} {log}"
    crop = score_dataset(tiny_dataset, method=spec)
    row = crop.table.iloc[0]
    assert json.loads(log.read_text().splitlines()[0]) == [row["crop_h"], row["crop_w"], 3]
    full = score_dataset(tiny_dataset, method=spec, frame="full")
    sample = Dataset(tiny_dataset)[0]
    assert json.loads(log.read_text().splitlines()[1]) == [*sample.image.shape[:2], 3]
    # an untouched image scores the same whichever frame the method saw (the scores are on the crop)
    for column in ("psnr_db", "psnr_gain_db", "psnr_highlight_db", "ssim", "ciede2000", "energy_left"):
        assert full.table[column].iloc[0] == pytest.approx(row[column], nan_ok=True), column
    none = score_dataset(tiny_dataset, method="none")
    assert none.table["psnr_db"].iloc[0] == pytest.approx(row["psnr_db"])
    box = (slice(row["crop_y0"], row["crop_y0"] + row["crop_h"]),
           slice(row["crop_x0"], row["crop_x0"] + row["crop_w"]))
    assert np.array_equal(sample.mask[box].sum(), sample.mask.sum())      # the crop holds the tooth
    assert row["crop_y0"] == max(0, np.flatnonzero(sample.mask.any(1))[0] - 16)
    with pytest.raises(InputError, match="frame 'tooth' not known"):
        score_dataset(tiny_dataset, method="none", frame="tooth")


def test_highlight_score_cli_keeps_outputs_and_prints_the_new_columns(tiny_dataset, tmp_path, capsys):
    from synth.cli import main

    out = tmp_path / "telea"
    assert main(["highlight", "score", str(tiny_dataset), "--method", "telea", "--out", str(out),
                 "--keep-outputs"]) == 0
    printed = capsys.readouterr().out
    assert "psnr_gain" in printed and "psnr_hl" in printed and "method_s" in printed
    import cv2
    import pandas as pd

    table = pd.read_csv(out / "scores.csv")
    saved = cv2.imread(str(out / "outputs" / f"{table['id'].iloc[0]:06d}.png"))
    assert saved.shape == (table["crop_h"].iloc[0], table["crop_w"].iloc[0], 3)
    assert {"psnr_highlight_db", "psnr_gain_db", "gain", "frame"} <= set(table.columns)
    assert main(["highlight", "score", str(tiny_dataset), "--method", "none", "--keep-outputs"]) == 2
    assert "give --out DIR" in capsys.readouterr().err


def test_an_onnx_identity_model_scores_like_none(tiny_dataset, tmp_path):
    onnx = pytest.importorskip("onnx")
    pytest.importorskip("onnxruntime")
    from onnx import TensorProto, helper

    from eval.highlight import score_dataset

    shape = [1, "h", "w", 3]
    graph = helper.make_graph([helper.make_node("Identity", ["x"], ["y"])], "id",
                              [helper.make_tensor_value_info("x", TensorProto.FLOAT, shape)],
                              [helper.make_tensor_value_info("y", TensorProto.FLOAT, shape)])
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    onnx.save(model, str(tmp_path / "id.onnx"))
    learned = score_dataset(tiny_dataset, method=f"onnx:{tmp_path / 'id.onnx'} layout=nhwc range=0-255")
    none = score_dataset(tiny_dataset, method="none")
    assert learned.table["psnr_db"].iloc[0] == pytest.approx(none.table["psnr_db"].iloc[0])
    assert learned.table["method"].iloc[0].startswith("onnx:")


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
