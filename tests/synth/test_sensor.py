import numpy as np
import pytest

from synth.core.color import srgb_decode, srgb_encode
from synth.sensor import apply_sensor, exposure_scale, luminance, srgb_encode8

PARAMS = {"exposure_target": 0.5, "exposure_ev": 0.0, "vignetting": 0.0, "full_well_e": 1000.0,
          "read_noise_e": 3.0, "jpeg_quality": 0}


def test_srgb_encoding_matches_the_standard_and_round_trips():
    # IEC 61966-2-1 reference points
    assert srgb_encode(np.array([0.0, 0.0031308, 0.18, 1.0])) == pytest.approx(
        [0.0, 0.04045, 0.46135, 1.0], abs=2e-5)
    x = np.linspace(0, 1, 101, dtype=np.float32)
    assert np.allclose(srgb_decode(srgb_encode(x)), x, atol=1e-5)


def test_8_bit_encoding_rounds_the_exact_curve():
    def exact(x):  # float64 curve, round half up
        x = np.clip(np.asarray(x, np.float64), 0, 1)
        y = np.where(x <= 0.0031308, 12.92 * x, 1.055 * x ** (1 / 2.4) - 0.055)
        return np.floor(y * 255 + 0.5).astype(int)

    rng = np.random.default_rng(3)
    x = np.r_[rng.random(200_000) ** 3, -0.5, 0.0, 1.0, 7.0].astype(np.float32)
    got = srgb_encode8(x)
    assert got.dtype == np.uint8 and (got.astype(int) == exact(x)).all()
    # next to every code step, where a table could put a value in the wrong code
    v = (np.arange(255) + 0.5) / 255
    steps = np.where(v <= 0.04045, v / 12.92, ((v + 0.055) / 1.055) ** 2.4).astype(np.float32)
    for side in (np.nextafter(steps, np.float32(0)), np.nextafter(steps, np.float32(1))):
        assert (srgb_encode8(side).astype(int) == exact(side)).mean() > 0.99  # half-way ties aside
        assert np.abs(srgb_encode8(side).astype(int) - exact(side)).max() <= 1
    assert (srgb_encode8(np.nextafter(steps, np.float32(1))).astype(int) == np.arange(1, 256)).all()
    assert (srgb_encode8(np.nextafter(steps, np.float32(0))).astype(int) == np.arange(0, 255)).all()


def test_exposure_puts_the_tooth_p95_at_the_target():
    rng = np.random.default_rng(0)
    dif = rng.uniform(0, 0.01, (50, 60, 3)).astype(np.float32)
    mask = np.zeros((50, 60), bool)
    mask[10:30, 10:30] = True
    k = exposure_scale(dif, mask, mask, exposure_target=0.5, exposure_ev=1.0)
    assert np.percentile(luminance(dif)[mask] * k, 95) == pytest.approx(1.0, rel=1e-5)


def test_noise_is_poisson_gaussian_on_the_image_only():
    H, W = 200, 200
    lin = np.full((H, W, 3), 0.2, np.float32)
    mask = np.ones((H, W), bool)
    out = apply_sensor(lin, lin, ray_cos=np.ones((H, W), np.float32), mask=mask, surface=mask,
                       params=PARAMS, rng=np.random.default_rng(1))
    assert out.exposure == pytest.approx(0.5 / 0.2)
    assert len(np.unique(out.diffuse)) == 1  # no noise on diffuse.png
    got = srgb_decode(out.image)[..., 1]
    expected_sigma = np.sqrt(0.5 * 1000 + 3.0 ** 2) / 1000
    assert got.mean() == pytest.approx(0.5, abs=0.01)
    assert got.std() == pytest.approx(expected_sigma, rel=0.1)  # 8-bit quantisation adds a little


def test_vignetting_darkens_off_axis_pixels_alike_in_both_images():
    H, W = 10, 10
    lin = np.full((H, W, 3), 0.2, np.float32)
    cos = np.full((H, W), 1.0, np.float32)
    cos[:, 5:] = 0.8
    mask = np.ones((H, W), bool)
    out = apply_sensor(lin, lin, ray_cos=cos, mask=mask, surface=mask,
                       params=dict(PARAMS, vignetting=1.0), rng=np.random.default_rng(0))
    assert np.allclose(out.diffuse_linear[:, 5:], out.diffuse_linear[:, :5] * 0.8 ** 4)
    assert np.allclose(out.image_linear, out.diffuse_linear)


def test_jpeg_round_trip_changes_the_image_a_little():
    ramp = np.linspace(0.05, 0.3, 64, dtype=np.float32)
    lin = np.repeat(np.add.outer(ramp, ramp)[..., None] / 2, 3, axis=2)
    mask = np.ones((64, 64), bool)
    kw = dict(ray_cos=np.ones((64, 64), np.float32), mask=mask, surface=mask)
    a = apply_sensor(lin, lin, params=PARAMS, rng=np.random.default_rng(0), **kw).image
    b = apply_sensor(lin, lin, params=dict(PARAMS, jpeg_quality=80), rng=np.random.default_rng(0), **kw).image
    assert a.shape == b.shape and a.dtype == b.dtype == np.uint8
    assert 0 < np.abs(a.astype(int) - b).mean() < 20
