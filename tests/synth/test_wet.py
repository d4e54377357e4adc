"""Wet surface geometry (synth.wet): droplet profile, placement and refinement; film pooling."""

import math

import numpy as np
import pytest
import trimesh

from synth.core.errors import InputError
from synth.wet import (Droplets, apply_droplets, droplet_profile, refine_near, saliva_film, sample_droplets,
                       wet_surface)


def _grid(n: int = 61, size_mm: float = 6.0, depth_mm: float = 0.0, half_mm: float = 1.0):
    """A square height field in z: a plane, or with a V-groove along y (apex at x = 0, depth
    `depth_mm`, walls reaching the plane at |x| = `half_mm`)."""
    x = np.linspace(-size_mm / 2, size_mm / 2, n)
    X, Y = np.meshgrid(x, x)
    Z = -depth_mm * np.clip(1 - np.abs(X) / half_mm, 0, None)
    idx = np.arange(n * n).reshape(n, n)
    a, b, c, d = idx[:-1, :-1].ravel(), idx[:-1, 1:].ravel(), idx[1:, :-1].ravel(), idx[1:, 1:].ravel()
    return trimesh.Trimesh(np.c_[X.ravel(), Y.ravel(), Z.ravel()], np.r_[np.c_[a, b, d], np.c_[a, d, c]],
                           process=False)


_WET = {"film_thickness_mm": 0.0, "film_pool_factor": 4.0, "film_meniscus_mm": 0.3,
        "droplets_per_mm2": 0.0, "droplet_radius_mm": [0.2, 0.4], "droplet_height_ratio": 0.4,
        "droplet_profile": "cap", "droplet_max_tilt_deg": 60.0}


@pytest.mark.parametrize("profile", ["cap", "cos2"])
def test_droplet_profile_peaks_at_the_height_vanishes_beyond_the_radius_and_is_smooth(profile):
    a, h = 0.3, 0.12
    r = np.linspace(0, 0.5, 5001)
    z = droplet_profile(r, a, h, profile=profile)
    assert z[0] == pytest.approx(h, abs=1e-12)
    assert (z[r >= a] == 0).all() and (z[r < a] > 0).all()
    assert (np.diff(z) <= 1e-15).all()  # falls monotonically from the centre
    slope = np.diff(z) / np.diff(r)
    assert np.abs(np.diff(slope)[r[1:-1] < a - 0.01]).max() < 0.01  # no kinks inside
    if profile == "cap":  # a sphere of radius R = (a^2 + h^2) / 2h through the rim
        R = (a * a + h * h) / (2 * h)
        inside = r < a
        np.testing.assert_allclose(r[inside] ** 2 + (z[inside] + R - h) ** 2, R * R, rtol=1e-12)
    else:  # C1: the slope reaches 0 at the rim
        assert abs(slope[r[1:] < a][-1]) < 0.01


def test_a_droplet_on_a_flat_mesh_has_the_profile_after_refinement():
    plane = _grid(n=31, size_mm=3.0)  # 0.1 mm edges, coarser than the drop wants
    drops = Droplets(np.array([[0.0, 0.0, 0.0]]), np.array([[0.0, 0.0, 1.0]]), np.array([0.3]),
                     np.array([0.12]))
    fine, _ = refine_near(plane, drops.centres, drops.radii_mm)
    assert fine.is_winding_consistent and len(fine.faces) > len(plane.faces)
    edges = fine.vertices[fine.edges_unique]
    near = np.linalg.norm(edges.mean(axis=1)[:, :2], axis=1) < 0.3
    assert fine.edges_unique_length[near].max() <= 0.3 / 4 + 1e-9
    wet, _, inside = apply_droplets(fine, drops, profile="cap")
    r = np.linalg.norm(fine.vertices[:, :2], axis=1)
    np.testing.assert_allclose(wet.vertices[:, 2], droplet_profile(r, 0.3, 0.12), atol=1e-12)
    assert wet.vertices[:, 2].max() == pytest.approx(0.12, abs=1e-12)  # a vertex at the centre
    assert (wet.vertices[r >= 0.3, 2] == 0).all() and inside.sum() == (r < 0.3).sum()


def test_refinement_keeps_a_closed_mesh_closed():
    sphere = trimesh.creation.icosphere(subdivisions=3, radius=3.0)
    drops = sample_droplets(sphere, per_mm2=0.3, radius_mm=(0.2, 0.4), height_ratio=0.4,
                            rng=np.random.default_rng(1))
    fine, attrs = refine_near(sphere, drops.centres, drops.radii_mm,
                              attributes={"x": sphere.vertices[:, 0]})
    assert fine.is_watertight and fine.is_winding_consistent
    np.testing.assert_allclose(attrs["x"], fine.vertices[:, 0], atol=1e-12)  # linear attributes
    assert fine.volume == pytest.approx(sphere.volume, rel=1e-9)  # midpoints on the old faces


def test_droplet_count_per_area_matches_in_expectation_and_a_seed_repeats_its_drops():
    plane = _grid(n=41, size_mm=10.0)  # 100 mm^2, all occlusal-facing
    counts = [len(sample_droplets(plane, per_mm2=0.5, radius_mm=(0.1, 0.3), height_ratio=0.4,
                                  rng=np.random.default_rng(seed))) for seed in range(40)]
    # Poisson(50): the mean of 40 draws has sd 50 ** 0.5 / 40 ** 0.5 = 1.1
    assert abs(np.mean(counts) - 50) < 4
    a = sample_droplets(plane, per_mm2=0.5, radius_mm=(0.1, 0.3), height_ratio=0.4,
                        rng=np.random.default_rng(7))
    b = sample_droplets(plane, per_mm2=0.5, radius_mm=(0.1, 0.3), height_ratio=0.4,
                        rng=np.random.default_rng(7))
    np.testing.assert_array_equal(a.centres, b.centres)
    np.testing.assert_array_equal(a.radii_mm, b.radii_mm)
    assert ((a.radii_mm >= 0.1) & (a.radii_mm <= 0.3)).all()
    np.testing.assert_allclose(a.heights_mm, 0.4 * a.radii_mm)
    assert (np.abs(a.centres[:, :2]) <= 5).all() and (a.centres[:, 2] == 0).all()


def test_droplets_sit_only_on_the_occlusal_facing_part():
    sphere = trimesh.creation.icosphere(subdivisions=4, radius=3.0)
    drops = sample_droplets(sphere, per_mm2=2.0, radius_mm=(0.1, 0.2), height_ratio=0.4,
                            max_tilt_deg=30.0, rng=np.random.default_rng(0))
    cap_area = 2 * math.pi * 9.0 * (1 - math.cos(math.radians(30)))
    assert len(drops) > 0.7 * 2.0 * cap_area
    assert (drops.normals[:, 2] > math.cos(math.radians(32))).all()


def test_film_offsets_a_plane_by_exactly_its_thickness():
    plane = _grid()
    film = saliva_film(plane, thickness_mm=0.05, pool_factor=4.0, meniscus_mm=0.3)
    np.testing.assert_allclose(film.vertices, plane.vertices + [0, 0, 0.05], atol=1e-12)
    assert (film.pool_mm == 0).all()


@pytest.mark.parametrize("depth_mm,half_mm", [(0.5, 1.0), (0.5, 0.5), (1.0, 0.5)])
def test_film_pools_at_the_bottom_of_a_v_groove_as_a_closing_ball(depth_mm, half_mm):
    groove = _grid(n=121, depth_mm=depth_mm, half_mm=half_mm)  # 0.05 mm edges
    rho, t = 0.3, 0.05
    film = saliva_film(groove, thickness_mm=t, pool_factor=20.0, meniscus_mm=rho)
    V = groove.vertices
    apex = np.flatnonzero((np.abs(V[:, 0]) < 1e-9) & (np.abs(V[:, 1]) < 1))
    phi = math.atan(depth_mm / half_mm)
    expected = rho * (1 / math.cos(phi) - 1)  # a ball of radius rho resting on both walls
    np.testing.assert_allclose(film.pool_mm[apex], expected, atol=0.05 * 0.6)
    flat = np.abs(V[:, 0]) > half_mm + rho  # the plane beside the groove: only the film
    assert np.abs(film.vertices[flat] - V[flat] - [0, 0, t]).max() < 1e-12
    assert (film.pool_mm[np.abs(V[:, 0]) > half_mm - 1e-9] < 1e-9).all()  # not on the rims
    wet = trimesh.Trimesh(film.vertices, groove.faces, process=False)
    assert (np.einsum("ij,ij->i", wet.face_normals, groove.face_normals) > 0).all()  # no folds
    capped = saliva_film(groove, thickness_mm=t, pool_factor=1.0, meniscus_mm=rho)
    assert capped.pool_mm.max() <= t + 1e-12 and capped.thickness_mm.max() <= 2 * t + 1e-12


def test_wet_surface_is_the_enamel_mesh_itself_when_dry_and_is_repeatable_when_wet():
    sphere = trimesh.creation.icosphere(subdivisions=3, radius=3.0)
    colors = np.full((len(sphere.vertices), 3), 0.8, np.float32)
    dry = wet_surface(sphere, colors, _WET, rng=np.random.default_rng(0))
    assert dry.mesh is sphere and dry.colors is colors and len(dry.droplets) == 0
    wet = {**_WET, "droplets_per_mm2": 0.5, "film_thickness_mm": 0.05}
    a = wet_surface(sphere, colors, wet, rng=np.random.default_rng(3))
    b = wet_surface(sphere, colors, wet, rng=np.random.default_rng(3))
    np.testing.assert_array_equal(a.mesh.vertices, b.mesh.vertices)
    assert len(a.droplets) > 0 and a.mesh.is_watertight
    assert a.colors.shape == (len(a.mesh.vertices), 3) and a.liquid.shape == (len(a.mesh.vertices),)
    assert a.liquid.max() == 1 and a.displacement_mm.min() > 0.049  # chords of refined faces
    record = a.record()
    assert record["droplet_count"] == len(a.droplets) == len(record["droplets"])


def test_bad_wetness_values_name_the_field():
    plane = _grid(n=5)
    with pytest.raises(InputError, match=r"wetness.film_thickness_mm = -0.1: expected 0 or more"):
        saliva_film(plane, thickness_mm=-0.1)
    with pytest.raises(InputError, match=r"wetness.film_meniscus_mm = 0: expected more than 0"):
        saliva_film(plane, thickness_mm=0.1, meniscus_mm=0)
    with pytest.raises(InputError, match=r"wetness.droplets_per_mm2 = -1: expected 0 or more"):
        sample_droplets(plane, per_mm2=-1, radius_mm=(0.1, 0.2), height_ratio=0.4,
                        rng=np.random.default_rng(0))
    with pytest.raises(InputError, match=r"droplet_radius_mm = \[0.3, 0.2\]: expected \[low, high\]"):
        sample_droplets(plane, per_mm2=1, radius_mm=(0.3, 0.2), height_ratio=0.4,
                        rng=np.random.default_rng(0))
    with pytest.raises(InputError, match=r"droplet_profile 'box' is unknown"):
        droplet_profile(np.zeros(1), 0.1, 0.1, profile="box")
