import numpy as np
import pytest

from recon.sam import select_candidate
from recon.segmentation import degrade_mask, mask_centroid_prompt, segment
from synth.core.errors import InputError


def _scene():
    """Two near-white 'teeth' separated by a dark gap, on pink gingiva, with mild noise."""
    h, w = 240, 320
    yy, xx = np.mgrid[:h, :w]
    image = np.zeros((h, w, 3), np.float64)
    image[:] = (190, 120, 120)
    target = (xx - 130) ** 2 / 60**2 + (yy - 120) ** 2 / 50**2 < 1
    neighbour = (xx - 250) ** 2 / 50**2 + (yy - 120) ** 2 / 45**2 < 1
    image[target | neighbour] = (235, 230, 220)
    image += np.random.default_rng(0).normal(0, 4, image.shape)
    return np.clip(image, 0, 255).astype(np.uint8), target


def _iou(a, b):
    return (a & b).sum() / (a | b).sum()


def test_classical_segmentation_finds_the_prompted_tooth_only():
    image, target = _scene()
    result = segment(image, prompt=(130, 120))
    assert _iou(result.mask, target) > 0.95
    assert not result.mask[:, 215:].any()  # the neighbour is left out


def test_classical_segmentation_cuts_touching_neighbours_at_the_contact():
    h, w = 240, 360
    yy, xx = np.mgrid[:h, :w]
    image = np.full((h, w, 3), (190, 120, 120), np.float64)
    target = (xx - 120) ** 2 / 60**2 + (yy - 120) ** 2 / 50**2 < 1
    neighbour = (xx - 235) ** 2 / 57**2 + (yy - 120) ** 2 / 48**2 < 1   # overlaps: a contact
    image[target | neighbour] = (235, 230, 220)
    image = np.clip(image + np.random.default_rng(1).normal(0, 4, image.shape), 0, 255).astype(np.uint8)
    assert (target & neighbour).any()
    result = segment(image, prompt=(120, 120))
    assert _iou(result.mask, target) > 0.9
    assert result.mask[:, 200:].sum() < 0.02 * result.mask.sum()


def test_oracle_masks_and_their_degradations():
    image, target = _scene()
    oracle = segment(image, method="oracle", oracle_mask=target)
    assert np.array_equal(oracle.mask, target) and oracle.prompt == mask_centroid_prompt(target)
    grown = segment(image, method="oracle", oracle_mask=target, degrade_px=5).mask
    shrunk = segment(image, method="oracle", oracle_mask=target, degrade_px=-5).mask
    assert shrunk.sum() < target.sum() < grown.sum()
    assert (shrunk <= target).all() and (target <= grown).all()
    # a 5 px dilation of a 60 x 50 px ellipse adds about perimeter x 5 pixels
    assert grown.sum() - target.sum() == pytest.approx(5 * 347, rel=0.1)


def test_prompt_of_a_crescent_lies_inside_it():
    yy, xx = np.mgrid[:100, :100]
    crescent = ((xx - 50) ** 2 + (yy - 50) ** 2 < 40**2) & ((xx - 65) ** 2 + (yy - 50) ** 2 > 30**2)
    x, y = mask_centroid_prompt(crescent)
    assert crescent[int(y), int(x)]


def test_candidate_selection_is_best_score_among_masks_holding_the_prompt():
    masks = np.zeros((3, 10, 10), bool)
    masks[0, :5] = True
    masks[1, 5:] = True
    masks[2, :, :] = True
    scores = np.array([0.9, 0.5, 0.7])
    assert select_candidate(masks, scores, (2, 8)) == 2   # 0 scores higher but misses the point
    assert select_candidate(masks, scores, (2, 1)) == 0
    with pytest.raises(InputError, match="no candidate mask contains"):
        select_candidate(masks[:1], scores[:1], (2, 8))


def test_degrade_zero_is_a_copy():
    m = np.eye(5, dtype=bool)
    out = degrade_mask(m, 0)
    assert np.array_equal(out, m) and out is not m


def test_segmentation_errors():
    image, target = _scene()
    with pytest.raises(InputError, match="not known"):
        segment(image, method="sam2")
    with pytest.raises(InputError, match="needs a prompt"):
        segment(image)
    with pytest.raises(InputError, match="outside the 320x240 image"):
        segment(image, prompt=(400, 10))
    with pytest.raises(InputError, match="needs the dataset's mask.png"):
        segment(image, method="oracle", prompt=(10, 10))
    with pytest.raises(InputError, match="expected \\(240, 320\\)"):
        segment(image, method="oracle", oracle_mask=target[:10])
    with pytest.raises(InputError, match="expected \\(H, W, 3\\) uint8"):
        segment(image[..., 0], prompt=(10, 10))
    with pytest.raises(InputError, match="mask is empty"):
        mask_centroid_prompt(np.zeros((4, 4), bool))
