import numpy as np
import pytest
import trimesh

import recon.subdivision as subdivision
from recon.memo import clear_memos
from recon.subdivision import loop_operator, subdivide


def _open_cap() -> trimesh.Trimesh:
    sphere = trimesh.creation.icosphere(2)
    mesh = trimesh.Trimesh(sphere.vertices, sphere.faces[sphere.vertices[sphere.faces].mean(1)[:, 2] < 0.5])
    mesh.remove_unreferenced_vertices()
    return mesh


def _strip() -> trimesh.Trimesh:
    # every vertex on the boundary, two of them joined by an interior edge
    return trimesh.Trimesh([[0, 0, 0], [1, 0, 0], [2, 0, 0], [0, 1, 0], [1, 1, 0], [2, 1, 0]],
                           [[0, 1, 4], [0, 4, 3], [1, 2, 5], [1, 5, 4]], process=False)


@pytest.mark.parametrize("mesh", [trimesh.creation.icosphere(2), _open_cap(), _strip()],
                         ids=["closed", "open", "strip"])
def test_the_sparse_step_is_trimeshs_loop_subdivision(mesh):
    clear_memos()
    vertices, faces = np.asarray(mesh.vertices), np.asarray(mesh.faces)
    rng = np.random.default_rng(0)
    for level in range(2):
        expected, expected_faces = trimesh.remesh.subdivide_loop(vertices, faces)
        operator = loop_operator(faces, len(vertices))
        assert operator.matrix is not None
        assert np.abs(operator.matrix @ vertices - expected).max() < 1e-12
        # the first call is trimesh's own (and checks the matrix); later ones are the product
        for _ in range(2):
            fine, fine_faces = subdivide(vertices, faces)
            assert np.abs(fine - expected).max() < 1e-12 and np.array_equal(fine_faces, expected_faces)
        # scalars: as a coordinate would be subdivided
        values = rng.normal(size=(len(vertices), 2))
        as_coordinates, _ = trimesh.remesh.subdivide_loop(np.c_[values, np.zeros(len(values))], faces)
        fine_values, _ = subdivide(values, faces)
        assert np.abs(fine_values - as_coordinates[:, :2]).max() < 1e-12
        one, _ = subdivide(values[:, 0], faces)
        assert one.shape == (len(expected),) and np.abs(one - as_coordinates[:, 0]).max() < 1e-12
        vertices, faces = expected, expected_faces


def test_a_matrix_that_disagrees_with_trimesh_is_dropped_for_trimesh(monkeypatch):
    clear_memos()
    mesh = trimesh.creation.icosphere(1)
    real = subdivision._loop_matrix
    monkeypatch.setattr(subdivision, "_loop_matrix", lambda f, n: real(f, n) * 1.001)
    expected, _ = trimesh.remesh.subdivide_loop(mesh.vertices, mesh.faces)
    for _ in range(2):
        fine, _ = subdivide(mesh.vertices, mesh.faces)
        assert np.abs(fine - expected).max() < 1e-12
    assert loop_operator(mesh.faces, len(mesh.vertices)).matrix is None


def test_an_edge_of_three_faces_has_no_matrix():
    faces = np.array([[0, 1, 2], [1, 0, 3], [0, 1, 4]])
    assert subdivision._loop_matrix(faces, 5) is None
