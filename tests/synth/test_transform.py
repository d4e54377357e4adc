import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from synth.core.transform import Similarity


def test_perturbed_matches_its_definition_and_zero_is_the_identity_move():
    rng = np.random.default_rng(0)
    base = Similarity(1.3, Rotation.from_rotvec(rng.normal(size=3)).as_matrix(), rng.normal(size=3))
    same = base.perturbed(np.zeros(7))
    assert same.scale == base.scale and np.allclose(same.matrix, base.matrix, atol=1e-15)
    x = np.r_[0.1, -0.2, 0.05, 1.0, 2.0, -3.0, np.log(1.1)]
    moved = base.perturbed(x)
    points = rng.normal(size=(20, 3))
    # the extra rotation and scale act on the template side, before the (shifted) translation
    R = Rotation.from_rotvec(x[:3]).as_matrix()
    expected = (1.3 * 1.1) * points @ (R @ base.rotation).T + base.translation + x[3:6]
    assert moved.scale == pytest.approx(1.3 * 1.1)
    assert np.allclose(moved.rotation, Rotation.from_rotvec(x[:3]).as_matrix() @ base.rotation)
    assert np.allclose(moved.apply(points), expected)
    assert np.allclose(Similarity.from_matrix(moved.matrix).matrix, moved.matrix)


def test_a_remembered_rotation_is_the_same_floats_and_no_caller_can_change_it():
    rng = np.random.default_rng(2)
    base = Similarity(0.9, Rotation.from_rotvec(rng.normal(size=3)).as_matrix(), rng.normal(size=3))
    for _ in range(200):  # more rotation vectors than the cache holds, each asked for twice
        x = np.r_[rng.normal(scale=0.3, size=3), rng.normal(size=3), 0.01]
        first, again = base.perturbed(x), base.perturbed(x.copy())
        fresh = Rotation.from_rotvec(x[:3]).as_matrix() @ base.rotation
        assert np.array_equal(first.rotation, fresh) and np.array_equal(again.rotation, fresh)
    # the result is a product, never the remembered matrix itself
    x = np.r_[0.2, 0.1, -0.3, 0, 0, 0, 0]
    moved = Similarity.identity().perturbed(x)
    moved.rotation[0, 0] = 5.0
    fresh = Rotation.from_rotvec(x[:3]).as_matrix()
    assert np.array_equal(Similarity.identity().perturbed(x).rotation, fresh)


def test_inverse_undoes_apply_and_is_the_inverse_matrix():
    rng = np.random.default_rng(1)
    t = Similarity(0.7, Rotation.from_rotvec(rng.normal(size=3)).as_matrix(), rng.normal(size=3) * 10)
    points = rng.normal(size=(50, 3)) * 5
    np.testing.assert_allclose(t.inverse().apply(t.apply(points)), points, atol=1e-12)
    np.testing.assert_allclose(t.inverse().matrix, np.linalg.inv(t.matrix), atol=1e-12)
    assert t.inverse().scale == pytest.approx(1 / 0.7)
