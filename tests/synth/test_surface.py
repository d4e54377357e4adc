"""synth.core.surface: closest points, distances and rays on a triangle mesh, against analytic shapes."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from synth.core.errors import InputError
from synth.core.surface import Surface

FAR = np.array([1000.0, -700.0, 400.0])  # an offset where float32 alone resolves only ~6e-5 mm


def _cube_distance(points: np.ndarray, centre: np.ndarray) -> np.ndarray:
    """Signed distance to the axis-aligned unit cube about `centre` (negative inside)."""
    q = np.abs(points - centre) - 0.5
    outside = np.linalg.norm(np.maximum(q, 0.0), axis=1)
    return outside + np.minimum(q.max(axis=1), 0.0)


def _cube(centre: np.ndarray) -> Surface:
    box = trimesh.creation.box(extents=(1.0, 1.0, 1.0))
    return Surface(box.vertices + centre, box.faces)


def test_distances_to_a_unit_cube_far_from_the_origin_are_exact_to_float32_of_its_size():
    rng = np.random.default_rng(0)
    points = FAR + rng.uniform(-1.5, 1.5, (2000, 3))
    surface = _cube(FAR)
    truth = _cube_distance(points, FAR)
    # tolerance: float32 about the cube's centre (~1e-7 of 1.5 mm), far below the 6e-5 at 1000 mm
    np.testing.assert_allclose(surface.distance(points), np.abs(truth), atol=2e-6)
    np.testing.assert_allclose(surface.signed_distance(points), truth, atol=2e-6)
    found = surface.closest(points)
    np.testing.assert_allclose(found.distances, np.abs(truth), atol=2e-6)
    np.testing.assert_allclose(found.distances, np.linalg.norm(points - found.points, axis=1))


def test_closest_points_on_a_cube_face_have_its_outward_normal():
    centre = np.array([3.0, 4.0, 5.0])
    axis = np.eye(3)
    normals = np.concatenate([axis, -axis])
    in_plane = 0.2 * np.roll(normals, 1, axis=1) - 0.1 * np.roll(normals, 2, axis=1)
    points = centre + normals + in_plane              # 0.5 mm above an off-centre point of each face
    found = _cube(centre).closest(points)
    np.testing.assert_allclose(found.normals, normals, atol=1e-12)
    np.testing.assert_allclose(found.points, centre + 0.5 * normals + in_plane, atol=1e-6)


def test_closest_points_on_a_sphere_mesh_are_the_radial_projection_within_the_chord_error():
    radius = 10.0
    sphere = trimesh.creation.icosphere(subdivisions=4, radius=radius)
    # the mesh lies in the shell [radius - sagitta, radius]: its faces' centroids are the deepest
    sagitta = radius - np.linalg.norm(sphere.triangles_center, axis=1).min()
    rng = np.random.default_rng(1)
    direction = rng.standard_normal((1000, 3))
    direction /= np.linalg.norm(direction, axis=1, keepdims=True)
    points = direction * rng.uniform(2.0, 20.0, (1000, 1)) + FAR
    found = Surface(sphere.vertices + FAR, sphere.faces).closest(points)
    projection = FAR + radius * direction
    # the closest point is within the chord error of the sphere, radially and tangentially
    depth = radius - np.linalg.norm(found.points - FAR, axis=1)
    assert depth.min() > -1e-5 and depth.max() < sagitta + 1e-5
    tangential = np.linalg.norm(found.points - projection, axis=1)
    assert tangential.max() < np.sqrt(2 * radius * sagitta)
    np.testing.assert_allclose(found.distances, np.abs(np.linalg.norm(points - FAR, axis=1) - radius),
                               atol=sagitta + 1e-5)


def test_barycentric_coordinates_rebuild_the_closest_point_from_its_triangle():
    sphere = trimesh.creation.icosphere(subdivisions=3, radius=4.0)
    vertices = sphere.vertices * [1.0, 0.7, 1.3] + FAR
    points = FAR + np.random.default_rng(2).uniform(-8.0, 8.0, (500, 3))
    found = Surface(vertices, sphere.faces).closest(points)
    bary = found.barycentric
    assert bary.shape == (500, 3) and found.triangle_ids.dtype == np.int64
    np.testing.assert_allclose(bary.sum(axis=1), 1.0)
    assert bary.min() > -1e-6 and bary.max() < 1.0 + 1e-6
    rebuilt = np.einsum("mj,mjd->md", bary, vertices[sphere.faces[found.triangle_ids]])
    np.testing.assert_allclose(rebuilt, found.points, atol=1e-5)


def test_rays_hit_a_cube_at_the_known_distance_and_miss_with_inf():
    centre = np.array([0.0, 0.0, 50.0])   # a camera-frame tooth: the camera at the origin
    surface = _cube(centre)
    targets = centre + np.array([[0.0, 0.0, 0.0], [0.3, -0.2, 0.0], [3.0, 0.0, 0.0]])
    directions = targets / np.linalg.norm(targets, axis=1, keepdims=True)
    t = surface.cast(np.zeros((3, 3)), directions)
    assert t[0] == pytest.approx(49.5, abs=1e-5)
    hit = t[1] * directions[1]
    assert hit[2] == pytest.approx(49.5, abs=1e-5)
    assert np.isinf(t[2])


def test_surface_errors_say_what_was_expected():
    box = trimesh.creation.box()
    with pytest.raises(InputError, match=r"vertices has shape \(8, 2\), expected \(m, 3\)"):
        Surface(box.vertices[:, :2], box.faces)
    with pytest.raises(InputError, match=r"faces have shape \(12, 2\), expected \(f, 3\)"):
        Surface(box.vertices, box.faces[:, :2])
    with pytest.raises(InputError, match="no faces"):
        Surface(box.vertices, np.zeros((0, 3), dtype=int))
    bad = box.vertices.copy()
    bad[0, 1] = np.nan
    with pytest.raises(InputError, match="non-finite vertices"):
        Surface(bad, box.faces)
    with pytest.raises(InputError, match="index vertices 0..8, but there are 8 vertices"):
        Surface(box.vertices, np.r_[box.faces, [[0, 1, 8]]])
    surface = Surface(box.vertices, box.faces)
    with pytest.raises(InputError, match=r"query points has shape \(3,\)"):
        surface.closest(np.zeros(3))
    with pytest.raises(InputError, match=r"query points has shape \(2, 2\)"):
        surface.distance(np.zeros((2, 2)))
    with pytest.raises(InputError, match="2 ray origins but 3 directions"):
        surface.cast(np.zeros((2, 3)), np.ones((3, 3)))


def test_inside_agrees_with_the_sign_of_the_signed_distance_and_the_analytic_cube():
    rng = np.random.default_rng(1)
    points = FAR + rng.uniform(-1.5, 1.5, (2000, 3))
    surface = _cube(FAR)
    inside = surface.inside(points)
    np.testing.assert_array_equal(inside, _cube_distance(points, FAR) < 0)
    np.testing.assert_array_equal(inside, surface.signed_distance(points) < 0)


def test_ray_hits_give_the_triangle_and_barycentric_weights_of_the_first_hit():
    sphere = trimesh.creation.icosphere(subdivisions=3, radius=2.0)
    vertices = np.asarray(sphere.vertices) + [0.0, 0.0, 10.0]
    surface = Surface(vertices, sphere.faces)
    rng = np.random.default_rng(0)
    directions = np.c_[rng.uniform(-0.12, 0.12, (200, 2)), np.ones(200)]   # all within the sphere
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    directions = np.r_[directions, [[1.0, 0.0, 0.0]]]           # the last ray misses
    origins = np.zeros_like(directions)
    t, face, weights = surface.hits(origins, directions)
    assert face[-1] == -1 and np.isinf(t[-1]) and not weights[-1].any()
    hit = face >= 0
    assert hit[:-1].all()
    np.testing.assert_allclose(t, surface.cast(origins, directions))
    # the weights rebuild the hit point from the triangle's corners, on the near side of the sphere
    rebuilt = np.einsum("ij,ijk->ik", weights[hit], vertices[sphere.faces[face[hit]]])
    np.testing.assert_allclose(rebuilt, directions[hit] * t[hit, None], atol=1e-4)
    assert np.all(weights[hit] >= -1e-6) and np.allclose(weights[hit].sum(axis=1), 1.0)
    assert np.all(rebuilt[:, 2] < 10.0)
