import numpy as np
import pytest

from recon.heightfield import fissure_map, height_field, normalize_illumination
from synth.core.errors import InputError


def _crown_image():
    """A crown-like disk lit from the left (a 2x brightness ramp) with a dark cross of grooves and
    a bright ridge; returns the image, mask, groove and ridge pixels."""
    h, w = 200, 240
    yy, xx = np.mgrid[:h, :w]
    mask = (xx - 120) ** 2 + (yy - 100) ** 2 < 80**2
    ramp = 110 + 110 * (1 - (xx - 40) / 160).clip(0, 1)
    groove = ((np.abs(xx - 120) < 2) | (np.abs(yy - 100) < 2)) & mask
    ridge = (np.abs(yy - 60) < 2) & (np.abs(xx - 150) < 20)
    y = ramp * np.where(groove, 0.6, 1.0) * np.where(ridge, 1.3, 1.0)
    y = y + np.random.default_rng(0).normal(0, 1.0, y.shape)
    image = np.repeat(np.clip(y, 0, 255)[..., None], 3, axis=2).astype(np.uint8)
    return image, mask, groove, ridge & mask


def test_flat_field_removes_the_illumination_ramp_and_keeps_the_grooves():
    image, mask, groove, _ = _crown_image()
    flat = normalize_illumination(image, mask)
    inner = mask & ~groove & (np.abs(np.mgrid[:200, :240][1] - 120) > 10)
    left = inner & (np.mgrid[:200, :240][1] < 90)
    right = inner & (np.mgrid[:200, :240][1] > 150)
    raw = image[..., 0].astype(float)
    raw_ratio = raw[left].mean() / raw[right].mean()
    flat_ratio = flat[left].mean() / flat[right].mean()
    assert raw_ratio > 1.4
    # at least 80% of the ramp's log-contrast is gone (the rest is the mask rim's bias)
    assert abs(np.log(flat_ratio)) < 0.2 * np.log(raw_ratio)
    assert flat[groove].mean() < 0.8 * flat[inner].mean()
    none = normalize_illumination(image, mask, method="none")
    assert none[mask].mean() == pytest.approx(1.0, abs=1e-3)
    assert none[left].mean() / none[right].mean() > 1.4


def test_height_field_is_high_in_valleys_low_on_ridges_and_bounded():
    image, mask, groove, ridge = _crown_image()
    result = height_field(image, mask)
    H = result.height_mm
    inner_groove = groove & (result.fissure > 0)
    assert H[inner_groove].mean() > 0.3
    assert H[ridge].mean() < 0.05
    flat_region = mask & ~groove & ~ridge
    assert np.median(H[flat_region]) < 0.05
    assert H.min() >= 0 and H.max() <= 0.6 * np.tanh(1.5) + 1e-6
    assert (H[~mask] == 0).all()
    assert result.params["alpha"] == 1.5 and result.params["d_max_mm"] == 0.6


def test_fissure_map_ignores_the_silhouette():
    yy, xx = np.mgrid[:120, :120]
    mask = (xx - 60) ** 2 + (yy - 60) ** 2 < 40**2
    image = np.where(mask, 200, 30).astype(np.uint8)
    v = fissure_map(np.repeat(image[..., None], 3, 2), mask)
    assert v.max() < 1e-3


def test_height_field_errors():
    image, mask, _, _ = _crown_image()
    with pytest.raises(InputError, match="not known"):
        normalize_illumination(image, mask, method="retinex")
    with pytest.raises(InputError, match="should be positive"):
        height_field(image, mask, d_max_mm=0)
    with pytest.raises(InputError, match="percentiles"):
        height_field(image, mask, percentiles=(90, 10))
    with pytest.raises(InputError, match="expected \\(200, 240\\)"):
        height_field(image, mask[:10])
    with pytest.raises(InputError, match="at least 25 pixels"):
        height_field(image, np.zeros_like(mask))
    with pytest.raises(InputError, match="expected \\(H, W, 3\\) RGB"):
        height_field(image[None], mask)
