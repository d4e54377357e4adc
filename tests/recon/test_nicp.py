import numpy as np
import pytest
import trimesh

from recon.nicp import edge_weights, nicp
from synth.errors import InputError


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
