import numpy as np
import pytest

from recon.highlight import detect_highlights, remove_highlights
from recon.highlight_methods.registry import available_highlight_methods, register_highlight_method
from synth.core.errors import InputError


def _wet_tooth(seed=0):
    """A shaded near-white disk (the diffuse truth) plus three small specular blobs."""
    h, w = 200, 260
    yy, xx = np.mgrid[:h, :w]
    mask = (xx - 130) ** 2 + (yy - 100) ** 2 < 85**2
    shade = 150 + 60 * np.cos(np.hypot(xx - 130, yy - 100) / 85 * np.pi / 2)
    diffuse = np.where(mask[..., None], np.stack([shade, shade * 0.97, shade * 0.92], -1), 60.0)
    blobs = np.zeros((h, w), bool)
    for cx, cy, r in ((100, 80, 5), (160, 120, 4), (130, 60, 3)):
        blobs |= (xx - cx) ** 2 + (yy - cy) ** 2 < r**2
    rng = np.random.default_rng(seed)
    spec = np.where(blobs, 120.0, 0.0)[..., None]
    image = np.clip(diffuse + spec + rng.normal(0, 2, diffuse.shape), 0, 255).astype(np.uint8)
    return image, np.clip(diffuse, 0, 255).astype(np.uint8), mask, blobs


def test_detection_finds_the_specular_blobs():
    image, _, mask, blobs = _wet_tooth()
    found = detect_highlights(image, mask)
    assert (found & blobs).sum() / blobs.sum() > 0.95   # recall
    core = detect_highlights(image, mask, dilate_px=0)  # the default grows each blob by a 2 px rim
    assert (core & blobs).sum() / core.sum() > 0.9      # precision


def test_a_highlight_free_image_has_no_detections():
    _, diffuse, mask, _ = _wet_tooth()
    assert detect_highlights(diffuse, mask).sum() == 0


@pytest.mark.parametrize("method", ["telea", "ns"])
def test_inpainting_brings_the_blobs_back_to_the_diffuse_truth(method):
    image, diffuse, mask, blobs = _wet_tooth()
    result = remove_highlights(image, mask, method=method)
    before = np.abs(image.astype(float) - diffuse)[blobs].mean()
    after = np.abs(result.image.astype(float) - diffuse)[blobs].mean()
    assert after < 0.1 * before
    outside = ~result.detected
    assert np.array_equal(result.image[outside], image[outside])


def test_none_returns_the_image_and_the_registry_lists_methods():
    image, _, mask, _ = _wet_tooth()
    result = remove_highlights(image, mask, method="none")
    assert np.array_equal(result.image, image) and not result.detected.any()
    assert {"none", "telea", "ns"} <= set(available_highlight_methods())


def test_registering_a_method_twice_is_refused():
    with pytest.raises(ValueError, match="already registered"):
        register_highlight_method("none")(lambda image, mask=None: None)


def test_highlight_errors_name_the_problem():
    image, _, mask, _ = _wet_tooth()
    with pytest.raises(InputError, match="not known"):
        remove_highlights(image, mask, method="yang2010x")
    with pytest.raises(InputError, match="unexpected keyword"):
        remove_highlights(image, mask, method="telea", radius=3)
    with pytest.raises(InputError, match="should exceed 1"):
        detect_highlights(image, mask, ratio=0.9)
    with pytest.raises(InputError, match="odd number"):
        detect_highlights(image, mask, window_px=10)
    with pytest.raises(InputError, match="expected \\(200, 260\\)"):
        detect_highlights(image, mask[:5])
    with pytest.raises(InputError, match="uint8 RGB"):
        detect_highlights(image.astype(float), mask)
