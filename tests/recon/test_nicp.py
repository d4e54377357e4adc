import numpy as np
import pytest
import trimesh

from recon.nicp import edge_weights, global_icp, nicp
from synth.core.errors import InputError


def _grid(n, height):
    x, y = np.meshgrid(np.linspace(-5, 5, n), np.linspace(-5, 5, n))
    v = np.c_[x.ravel(), y.ravel(), height(x.ravel(), y.ravel())]
    idx = np.arange(n * n).reshape(n, n)
    a, b, c, d = idx[:-1, :-1].ravel(), idx[:-1, 1:].ravel(), idx[1:, :-1].ravel(), idx[1:, 1:].ravel()
    return trimesh.Trimesh(v, np.r_[np.c_[a, b, d], np.c_[a, d, c]], process=False)


def _groove(x, y):
    """A fissure-like valley 0.6 mm deep along Y."""
    return -0.6 * np.exp(-x**2 / (2 * 0.3**2))


def test_adaptive_weights_are_stiffer_in_the_fissure_than_on_the_flat():
    mesh = _grid(41, _groove)
    w = edge_weights(mesh, beta=2.5)
    x = mesh.vertices[mesh.edges_unique].mean(axis=1)[:, 0]
    assert w[np.abs(x) < 0.3].mean() > 5 * w[np.abs(x) > 2].mean()
    assert w.min() >= 1.0 and w.max() <= np.exp(2.5) + 1e-9
    assert np.all(edge_weights(mesh, adaptive=False) == 1.0)


def test_nicp_fits_a_deformed_sphere_and_keeps_the_topology():
    reference = trimesh.creation.icosphere(subdivisions=3, radius=5.0)
    fine = trimesh.creation.icosphere(subdivisions=5, radius=5.0)
    p = fine.vertices
    warped = p * np.array([1.2, 0.9, 0.8])
    warped[:, 2] += 0.8 * np.exp(-((p[:, 0] - 2) ** 2 + p[:, 1] ** 2) / 4)
    target = trimesh.Trimesh(warped, fine.faces)
    result = nicp(reference, target)
    assert result.rms_mm < 0.02
    assert np.array_equal(result.mesh.faces, reference.faces)
    assert result.inlier_fraction > 0.99
    # the true map moves points by up to ~1 mm; closest-point sliding stays well below that
    assert result.vertices.shape == reference.vertices.shape


def test_adaptive_stiffness_keeps_the_fissure_locally_rigid():
    reference = _grid(31, _groove)
    target = _grid(91, lambda x, y: _groove(x - 0.4, y) + 0.03 * y**2 + 0.02 * x**2)
    x = reference.vertices[reference.edges_unique].mean(axis=1)[:, 0]
    fissure = np.abs(x) < 0.3
    spread = {}
    for adaptive in (True, False):
        result = nicp(reference, target, adaptive=adaptive, stiffness=(20.0, 5.0, 2.0, 1.0))
        assert result.rms_mm < 0.02
        X = result.transforms
        e = reference.edges_unique
        spread[adaptive] = np.linalg.norm(X[e[:, 0]] - X[e[:, 1]], axis=(1, 2))[fissure].mean()
    # the paper's claim, as its text states it: more rigidity (more similar neighbouring transforms)
    # where the curvature is high
    assert spread[True] < 0.8 * spread[False]


def test_nicp_input_errors():
    sphere = trimesh.creation.icosphere(subdivisions=1)
    with pytest.raises(InputError, match="reference mesh is empty"):
        nicp(trimesh.Trimesh(), sphere)
    bad = sphere.copy()
    bad.vertices[0] = np.nan
    with pytest.raises(InputError, match="target mesh has non-finite"):
        nicp(sphere, bad)
    with pytest.raises(InputError, match="must be positive"):
        nicp(sphere, sphere, stiffness=[1.0, 0.0])
    with pytest.raises(InputError, match="max_normal_angle_deg"):
        nicp(sphere, sphere, max_normal_angle_deg=0)
    with pytest.raises(InputError, match="beta"):
        edge_weights(sphere, beta=-1)


def _cusps(x, y):
    """A fissure along Y at x = 0 and a cusp at (2, 2): features that pin a tangential shift."""
    return _groove(x, y) + 0.8 * np.exp(-((x - 2) ** 2 + (y - 2) ** 2) / (2 * 0.5**2))


@pytest.mark.slow
def test_feature_term_recovers_a_known_tangential_shift_better_than_closest_points():
    # the truth: every point moves by (0.4, 0.3) mm along the surface's flat parts, and the cusp
    # and fissure move with it; closest points see no reason to slide on the flat
    shift = np.array([0.4, 0.3])
    reference = _grid(41, _cusps)
    target = _grid(141, lambda x, y: _cusps(x - shift[0], y - shift[1]))
    target.vertices[:, :2] = target.vertices[:, :2] * 7 / 5  # the grid over [-7, 7]
    target.vertices[:, 2] = _cusps(target.vertices[:, 0] - shift[0], target.vertices[:, 1] - shift[1])
    truth = reference.vertices + np.r_[shift, 0.0]
    inner = np.all(np.abs(reference.vertices[:, :2]) < 4, axis=1)
    none = np.linalg.norm(target.nearest.on_surface(reference.vertices)[0] - truth, axis=1)[inner]
    errors = {}
    for weight in (0.0, 1.0):
        result = nicp(reference, target, stiffness=(50.0, 20.0, 10.0), max_iterations_per_level=10,
                      prealign="rigid", feature_weight_mm=weight)
        errors[weight] = np.linalg.norm(result.vertices - truth, axis=1)[inner].mean()
        assert result.rms_mm < 0.03
    # measured: 0.16 mm with the feature term, 0.23 mm without, 0.47 mm without registration
    assert errors[1.0] < 0.2, errors  # the shift is 0.5 mm
    assert errors[1.0] < 0.5 * none.mean() and errors[1.0] < 0.8 * errors[0.0], (errors, none.mean())


def test_global_icp_recovers_a_known_rigid_motion():
    reference = _grid(41, _cusps)
    angle = np.radians(4.0)
    R = np.array([[np.cos(angle), -np.sin(angle), 0], [np.sin(angle), np.cos(angle), 0], [0, 0, 1]])
    target = _grid(61, _cusps)
    target.vertices = target.vertices @ R.T + [0.2, -0.1, 0.05]
    inner = np.all(np.abs(reference.vertices[:, :2]) < 4, axis=1)
    M = global_icp(reference, target, kind="rigid", iterations=100)
    moved = reference.vertices @ M[:, :3].T + M[:, 3]
    truth = reference.vertices @ R.T + [0.2, -0.1, 0.05]
    assert np.linalg.norm(moved - truth, axis=1)[inner].mean() < 0.05
    assert np.allclose(global_icp(reference, target, kind="none"), np.eye(3, 4))


def test_new_nicp_options_are_checked():
    sphere = trimesh.creation.icosphere(subdivisions=1)
    with pytest.raises(InputError, match="prealign='similar'"):
        nicp(sphere, sphere, prealign="similar")
    with pytest.raises(InputError, match="feature_weight_mm -1"):
        nicp(sphere, sphere, feature_weight_mm=-1)
    with pytest.raises(InputError, match="symmetric_weight -1"):
        nicp(sphere, sphere, symmetric_weight=-1)
    with pytest.raises(InputError, match="kind='x'"):
        global_icp(sphere, sphere, kind="x")


def test_a_start_at_the_true_correspondence_is_kept_where_a_cold_start_slides():
    shift = np.array([0.4, 0.3])
    reference = _grid(41, _cusps)
    target = _grid(141, lambda x, y: _cusps(x - shift[0], y - shift[1]))
    target.vertices[:, :2] = target.vertices[:, :2] * 7 / 5
    target.vertices[:, 2] = _cusps(target.vertices[:, 0] - shift[0], target.vertices[:, 1] - shift[1])
    truth = reference.vertices + np.r_[shift, 0.0]
    inner = np.all(np.abs(reference.vertices[:, :2]) < 4, axis=1)
    options = dict(stiffness=(20.0, 10.0), max_iterations_per_level=10)
    warm = nicp(reference, target, start=truth, **options)
    cold = nicp(reference, target, prealign="none", **options)
    warm_error = np.linalg.norm(warm.vertices - truth, axis=1)[inner].mean()
    cold_error = np.linalg.norm(cold.vertices - truth, axis=1)[inner].mean()
    assert warm_error < 0.05 and warm_error < 0.25 * cold_error, (warm_error, cold_error)
    assert np.allclose(warm.prealignment, np.eye(3, 4))
    with pytest.raises(InputError, match=r"start has shape \(3, 3\)"):
        nicp(reference, target, start=np.zeros((3, 3)))
