"""akashi2016's compiled factorisation (recon.highlight_methods.akashi2016) against a plain numpy
implementation of the same updates and stopping rule, written here: the same iterates to float
rounding, the same number of updates, and block sums that do not depend on the number of threads."""

from __future__ import annotations

import numba
import numpy as np
import pytest

from recon.highlight_methods._common import column_pixels, from_columns
from recon.highlight_methods.akashi2016 import akashi2016_separate


def numpy_akashi(rgb: np.ndarray, h0: np.ndarray, w_d: np.ndarray, *, lam: float = 3.0,
                 tol: float = float(np.exp(-15)), max_iter: int = 10000,
                 squared_norm: bool = True) -> tuple[np.ndarray, int, float]:
    """The module docstring's updates in numpy, one array operation at a time: H (R, h, w), W_d (3, R-1)
    the start. Returns (diffuse (h, w, 3), iterations, objective)."""
    h, w, _ = rgb.shape
    v = 255 * column_pixels(rgb).T
    hh = column_pixels(h0.transpose(1, 2, 0)).T.copy()
    i_s = np.full((3, 1), 1 / np.sqrt(3))

    def unit_columns(m):
        norm = np.sqrt((m ** 2).sum(0))
        return np.divide(m, norm, out=np.zeros_like(m), where=norm != 0)

    basis = np.hstack([i_s, unit_columns(w_d)])
    ones = np.ones((3, 3))
    previous, iterations = np.inf, 0
    while True:
        unit = unit_columns(basis)
        hh = hh * (unit.T @ v) / (unit.T @ unit @ hh + lam)
        v_l = np.maximum(v - i_s * hh[0], 0)
        w_bar, h_d = unit[:, 1:], hh[1:]
        gram, v_l_h = h_d @ h_d.T, v_l @ h_d.T
        w_d = w_bar * (v_l_h + w_bar * (ones @ w_bar @ gram)) / (w_bar @ gram + w_bar * (ones @ v_l_h))
        basis = np.hstack([i_s, w_d])
        squared = float(((v - basis @ hh) ** 2).sum())                  # the residual itself
        objective = 0.5 * (squared if squared_norm else np.sqrt(squared)) + lam * float(hh.sum())
        if abs(objective - previous) < tol * abs(objective) or iterations >= max_iter:
            break
        previous = objective
        iterations += 1
    return from_columns((basis[:, 1:] @ hh[1:]).T / 255, (h, w)), iterations, objective


def start(shape: tuple[int, int], rank: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    return rng.uniform(1, 255, (rank, *shape)), rng.uniform(1, 255, (3, rank - 1))


def image(shape: tuple[int, int], seed: int) -> np.ndarray:
    """A few body colours under white highlights, with noise (the model's kind of image)."""
    rng = np.random.default_rng(seed)
    labels = rng.integers(0, 3, (shape[0] // 4 + 1, shape[1] // 4 + 1)).repeat(4, 0).repeat(4, 1)
    body = np.array([[0.6, 0.3, 0.2], [0.2, 0.5, 0.3], [0.7, 0.6, 0.4]])[labels[:shape[0], :shape[1]]]
    shade = rng.uniform(0.4, 1.0, shape)[..., None]
    specular = np.where(rng.uniform(0, 1, shape) < 0.1, rng.uniform(0, 0.3, shape), 0)[..., None]
    return np.clip(body * shade * 0.8 + specular + rng.normal(0, 0.01, (*shape, 3)), 0, 1)


@pytest.mark.parametrize(("shape", "n_colours", "max_iter"), [
    ((23, 37), 6, 300),            # 851 pixels: one block of 1024, most of it padding
    ((40, 61), 6, 300),            # 2440: three blocks, the last one partial (one thread)
    ((90, 101), 6, 100),           # 9090: nine blocks, run in parallel
    ((30, 35), 1, 200),            # R = 2 and R = 5: the passes of four rows with missing rows
    ((30, 35), 4, 200),
])
def test_the_compiled_updates_equal_numpy_updates(shape, n_colours, max_iter):
    rgb = image(shape, 1)
    h0, w_d = start(shape, n_colours + 1, 2)
    expected, iterations, objective = numpy_akashi(rgb, h0, w_d, max_iter=max_iter)
    got = akashi2016_separate(rgb, n_colours=n_colours, init=(h0, w_d), max_iter=max_iter)
    assert iterations == max_iter                                    # not converged: all updates ran
    assert got.info["iterations"] == iterations
    assert got.info["objective"] == pytest.approx(objective, rel=1e-9)
    np.testing.assert_allclose(got.diffuse, expected, rtol=0, atol=1e-9 * np.abs(expected).max())


@pytest.mark.parametrize("squared_norm", [True, False])
def test_the_compiled_updates_stop_where_numpy_stops(squared_norm):
    """A tolerance that stops after a few hundred updates: the stopping update must agree."""
    rgb = image((24, 30), 3)
    h0, w_d = start((24, 30), 7, 4)
    expected, iterations, objective = numpy_akashi(rgb, h0, w_d, tol=1e-5, squared_norm=squared_norm)
    got = akashi2016_separate(rgb, init=(h0, w_d), tol=1e-5, squared_norm=squared_norm)
    assert 50 < iterations < 2000
    assert got.info["iterations"] == iterations
    assert got.info["objective"] == pytest.approx(objective, rel=1e-9)
    np.testing.assert_allclose(got.diffuse, expected, rtol=0, atol=1e-9 * np.abs(expected).max())


@pytest.mark.skipif(numba.config.NUMBA_NUM_THREADS < 2, reason="numba runs on one thread here")
def test_the_result_does_not_depend_on_the_number_of_threads():
    rgb = image((100, 110), 5)                                       # 11000 pixels: eleven blocks
    before = numba.get_num_threads()
    try:
        numba.set_num_threads(1)
        one = akashi2016_separate(rgb, max_iter=150)
        numba.set_num_threads(2)
        two = akashi2016_separate(rgb, max_iter=150)
    finally:
        numba.set_num_threads(before)
    assert one.info == two.info
    assert np.array_equal(one.diffuse, two.diffuse)
