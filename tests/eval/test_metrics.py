import numpy as np
import pytest
import trimesh

from eval.metrics import cloud_distances, metrics_from_distances, surface_distances
from synth.core.errors import InputError


def test_metrics_match_a_hand_computation():
    a = np.array([0.1, 0.2, 0.6, 1.0])   # prediction -> ground truth
    b = np.array([0.4, 0.8])             # ground truth -> prediction
    m = metrics_from_distances(a, b, tau_mm=0.5)
    mean_sq = (a**2).mean() + (b**2).mean()   # 0.3525 + 0.4
    assert m.cd_mm2 == pytest.approx(0.7525)
    assert m.cd_mm2 == pytest.approx(mean_sq)
    assert m.rmsd_mm == pytest.approx(np.sqrt(0.7525 / 2))
    assert m.assd_mm == pytest.approx((0.475 + 0.6) / 2)
    assert m.hd_mm == 1.0
    assert (m.precision, m.recall, m.dsc) == (0.5, 0.5, 0.5)
    assert m.dsc_at == pytest.approx({"0.3": 2 * 0.5 * 0 / 0.5, "0.5": 0.5, "0.7": 2 * 0.75 * 0.5 / 1.25})
    assert (m.n_pred, m.n_gt) == (4, 2)


def test_dsc_is_zero_when_nothing_is_within_tolerance():
    m = metrics_from_distances(np.full(5, 2.0), np.full(5, 3.0), tau_mm=0.5)
    assert m.dsc == 0.0 and m.dsc_at["0.7"] == 0.0


def test_concentric_spheres_are_everywhere_d_apart():
    r, d = 5.0, 0.4
    inner = trimesh.creation.icosphere(subdivisions=5, radius=r)
    outer = trimesh.creation.icosphere(subdivisions=5, radius=r + d)
    points = trimesh.sample.sample_surface(inner, 5000, seed=1)[0]
    dist = surface_distances(points, outer)
    # the outer icosphere's facets sit up to r(1 - cos(half edge angle)) ~ 0.003 mm inside the sphere
    assert np.abs(dist - d).max() < 0.01


def test_parallel_planes_are_exactly_d_apart():
    d = 0.25
    lower = trimesh.creation.box(extents=(10, 10, 1e-3))
    upper = lower.copy()
    upper.apply_translation((0, 0, d))
    rng = np.random.default_rng(0)
    points = np.c_[rng.uniform(-5, 5, (1000, 2)), np.zeros(1000)]
    dist = surface_distances(points, upper)
    assert np.allclose(dist, d - 0.5e-3, atol=1e-5)


def test_cloud_distances_are_nearest_neighbour_distances():
    cloud = np.array([[0.0, 0, 0], [1, 0, 0]])
    q = np.array([[0.2, 0, 0], [1, 0.5, 0]])
    assert np.allclose(cloud_distances(q, cloud), [0.2, 0.5])


def test_bad_distance_input_is_refused():
    with pytest.raises(InputError, match="region of interest holds no samples"):
        metrics_from_distances(np.array([]), np.array([0.1]))
    with pytest.raises(InputError, match="finite and non-negative"):
        metrics_from_distances(np.array([np.nan]), np.array([0.1]))
    with pytest.raises(InputError, match="should be positive"):
        metrics_from_distances(np.array([0.1]), np.array([0.1]), tau_mm=0)
    with pytest.raises(InputError, match="expected \\(n, 3\\)"):
        surface_distances(np.zeros((3, 2)), trimesh.creation.box())
    with pytest.raises(InputError, match="non-finite"):
        surface_distances(np.full((1, 3), np.inf), trimesh.creation.box())
    with pytest.raises(InputError, match="no faces"):
        surface_distances(np.zeros((1, 3)), trimesh.Trimesh())
