"""tan2005's compiled iteration (recon.highlight_methods.tan2005) against a plain implementation of
the same iteration, written here as the SIHR reference runs it: after every pass the totals,
chromaticities, ``Delta`` and labels of the whole image computed again, the pass a loop over the
whole image in raster order. The compiled one computes them again only where a pass changed
something and keeps a list of the labelled pixels; the results must be the same to the bit."""

from __future__ import annotations

import numpy as np
import pytest

from recon.highlight_methods.tan2005 import specular_free, tan2005_separate
from synth.core.errors import InputError

SPECULAR_X, SPECULAR_Y, DIFFUSE, BOUNDARY, NOISE, DARK = 1, 2, 3, 4, 5, 6


def numpy_specular_free(rgb: np.ndarray, lambda_: float) -> np.ndarray:
    """The specular-free image in numpy (0-255 scale): every pixel moved to maximum chromaticity
    `lambda_`, clipped to [0, 255], black where black."""
    total = rgb[..., 0] + rgb[..., 1] + rgb[..., 2]
    largest = rgb.max(-1)
    with np.errstate(invalid="ignore", divide="ignore"):
        c = np.where(total != 0, largest / total, 0.0)
        diffuse = largest * (3 * c - 1) / (c * (3 * lambda_ - 1))
        out = np.clip(rgb - ((total - diffuse) / 3)[..., None], 0, 255)
    return np.nan_to_num(out, nan=0.0)


def plain_tan2005(rgb: np.ndarray, *, lambda_: float = 0.6, dark: float = 20 / 255,
                  epsilon_start: float = 0.5, epsilon_step: float = 0.01, threshold_r: float = 0.1,
                  threshold_g: float = 0.1, noise: float = 0.01, log_difference: bool = True
                  ) -> tuple[np.ndarray, int]:
    """The module docstring's iteration, everything over the whole image. Returns (diffuse, passes)."""
    work = 255 * np.concatenate([rgb, rgb[-1:]], 0)
    work = np.concatenate([work, work[:, -1:]], 1)
    h, w = work.shape[:2]
    labels = np.zeros((h, w), np.uint8)
    labels[(work < 255 * dark).all(-1)] = DARK

    def along(values):                      # (right or lower neighbour, pixel) on (h - 1, w - 1)
        return ((values[:-1, 1:], values[:-1, :-1]), (values[1:, :-1], values[:-1, :-1]))

    def step(total):
        with np.errstate(divide="ignore", invalid="ignore"):
            if log_difference:
                return [np.log(np.abs(there - here)) for there, here in along(total)]
            return [np.log(there) - np.log(here) for there, here in along(total)]

    free = numpy_specular_free(work, lambda_)
    free_step = step(free[..., 0] + free[..., 1] + free[..., 2])

    def pairs():
        """|Delta| along x and y; whether each pair is a boundary, noise; the maximum chromaticity."""
        total = work[..., 0] + work[..., 1] + work[..., 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            chroma = np.where(total[..., None] != 0, work[..., :2] / total[..., None], 0.0)
            max_chroma = np.where(total != 0, work.max(-1) / total, 0.0)
            deltas = [np.abs(s - f) for s, f in zip(step(total), free_step)]
        edges, flats = [], []
        for (there, here), (there_c, here_c) in zip(along(chroma), along(max_chroma)):
            edge = (np.abs(there[..., 0] - here[..., 0]) > threshold_r) & (
                np.abs(there[..., 1] - here[..., 1]) > threshold_g)
            edges.append(edge)
            flats.append(~edge & (np.abs(here_c - there_c) < noise))
        return deltas, edges, flats, max_chroma

    def label(deltas, epsilon):
        inner = labels[:-1, :-1]
        free = (inner != BOUNDARY) & (inner != NOISE) & (inner != DARK)
        with np.errstate(invalid="ignore"):
            x, y = deltas[0] > epsilon, deltas[1] > epsilon
        inner[free] = np.where(x, SPECULAR_X, np.where(y, SPECULAR_Y, DIFFUSE))[free]
        return int(np.count_nonzero(free & (x | y)))

    epsilons, epsilon = [epsilon_start], epsilon_start
    while epsilon >= 0:
        epsilons.append(epsilon)
        epsilon = epsilon - epsilon_step
    passes = 0
    for epsilon in epsilons:
        deltas, edges, flats, max_chroma = pairs()
        count = label(deltas, epsilon)
        while True:
            for y in range(h - 1):
                for x in range(w - 1):
                    if labels[y, x] not in (SPECULAR_X, SPECULAR_Y):
                        continue
                    axis = 0 if labels[y, x] == SPECULAR_X else 1
                    qy, qx = (y, x + 1) if axis == 0 else (y + 1, x)
                    if edges[axis][y, x]:
                        labels[y, x] = BOUNDARY
                    elif flats[axis][y, x]:
                        labels[y, x] = NOISE
                    else:
                        here, there = max_chroma[y, x], max_chroma[qy, qx]
                        ty, tx, towards = (y, x, there) if here < there else (qy, qx, here)
                        pixel = work[ty, tx]
                        total = pixel[0] + pixel[1] + pixel[2]
                        with np.errstate(divide="ignore", invalid="ignore"):
                            c = pixel.max() / total if total != 0 else 0.0
                            moved = pixel - (total - pixel.max() * (3 * c - 1) / (c * (3 * towards - 1))) / 3
                        if (moved > 0).all() and np.isfinite(moved).all():
                            work[ty, tx] = moved
                        labels[y, x] = labels[qy, qx] = DIFFUSE
            passes += 1
            deltas, edges, flats, max_chroma = pairs()
            previous, count = count, label(deltas, epsilon)
            if previous <= count:
                break
        labels[labels != DARK] = 0
    return work[:-1, :-1] / 255, passes


def image(shape: tuple[int, int], seed: int, *, dark: bool) -> np.ndarray:
    """Three body colours in blocks of 3 x 4, shaded, with white highlights and noise; `dark`: a
    black band across the middle, a dark corner and dark pixels of the body colours scattered (camera
    dark, below 20/255: not labelled, unless the mechanism moves them as a specular pixel's partner;
    then they are labelled as any other)."""
    rng = np.random.default_rng(seed)
    h, w = shape
    blocks = rng.integers(0, 3, (h // 3 + 1, w // 4 + 1)).repeat(3, 0).repeat(4, 1)[:h, :w]
    body = np.array([[0.7, 0.35, 0.2], [0.25, 0.5, 0.3], [0.86, 0.82, 0.72]])[blocks]
    yy, xx = np.mgrid[:h, :w]
    lobe = 0.4 * np.exp(-((yy - 0.4 * h) ** 2 + (xx - 0.6 * w) ** 2) / (0.02 * h * w))
    specular = lobe + np.where(rng.uniform(0, 1, shape) < 0.1, rng.uniform(0, 0.3, shape), 0)
    rgb = body * rng.uniform(0.4, 0.9, shape)[..., None] + specular[..., None]
    rgb = np.clip(rgb + rng.normal(0, 0.01, rgb.shape), 0, 1)
    if dark:
        rgb[h // 2:h // 2 + 2] = 0.0
        rgb[:3, :4] = 0.03
        scattered = rng.uniform(0, 1, shape) < 0.15
        rgb[scattered] = 0.08 * body[scattered]
    return rgb


@pytest.mark.parametrize(("shape", "seed", "dark", "options"), [
    ((14, 17), 1, False, {}),
    ((13, 18), 2, True, {}),                              # dark pixels: some become partners
    ((15, 16), 3, True, {"log_difference": False}),       # the paper's Delta
    ((12, 19), 4, False, {"lambda_": 0.5, "epsilon_step": 0.03, "noise": 0.002}),
    ((2, 9), 5, False, {}),                               # the smallest image: two rows
])
def test_the_compiled_iteration_equals_the_plain_one(shape, seed, dark, options):
    rgb = image(shape, seed, dark=dark)
    expected, passes = plain_tan2005(rgb, **options)
    got = tan2005_separate(rgb, **options)
    assert passes > 40 and got.info["passes"] == passes
    assert np.abs(expected - rgb).max() > 0.01                    # the mechanism moved pixels
    assert np.array_equal(got.diffuse, expected)


def test_the_compiled_iteration_equals_the_plain_one_on_random_pixels():
    """Uniform random pixels: mostly colour boundaries, some black pixels (maximum chromaticity 0)."""
    rng = np.random.default_rng(7)
    rgb = rng.uniform(0, 1, (11, 13, 3))
    rgb[rng.uniform(0, 1, (11, 13)) < 0.1] = 0.0
    expected, passes = plain_tan2005(rgb)
    got = tan2005_separate(rgb)
    assert got.info["passes"] == passes
    assert np.array_equal(got.diffuse, expected)


def test_specular_free_equals_the_numpy_formula_and_checks_its_input():
    rng = np.random.default_rng(8)
    rgb = 255 * rng.uniform(0, 1, (9, 10, 3)) ** 3
    rgb[0, :3] = 0.0                                              # black: 0, not NaN
    for lambda_ in (0.6, 0.45, 0.9):
        assert np.array_equal(specular_free(rgb, lambda_=lambda_), numpy_specular_free(rgb, lambda_))
    assert np.array_equal(specular_free(rgb)[0, :3], np.zeros((3, 3)))
    with pytest.raises(InputError, match=r"specular_free: rgb is \(9, 30\); expected \(h, w, 3\)"):
        specular_free(rgb.reshape(9, 30))
