"""Tests of recon.ssm.normalize (the seed paper's "Template construction" normalisation)."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh
from scipy.spatial import cKDTree

from recon.ssm.normalize import (aabb_diagonal, farthest_point_sampling, library_scale, normalize,
                                 occlusal_point_set, occlusal_subset, occlusal_threshold, sample_surface)
from synth.core.errors import InputError


def _cusped_block(top: float = 0.0) -> trimesh.Trimesh:
    """A 8 x 10 x 4 mm block with its top face at z = `top` and two 1.5 mm spherical cusps on it."""
    block = trimesh.creation.box((8.0, 10.0, 4.0))
    block.apply_translation([0.0, 0.0, top - 2.0])
    cusps = []
    for x in (-2.5, 2.5):
        s = trimesh.creation.icosphere(subdivisions=4, radius=1.5)
        s.apply_translation([x, 0.0, top])
        cusps.append(s)
    return trimesh.boolean.union([block, *cusps])


def test_aabb_diagonal_of_box():
    assert aabb_diagonal(trimesh.creation.box((3.0, 4.0, 12.0))) == pytest.approx(13.0)


def test_library_scale_is_mean_diagonal():
    boxes = [trimesh.creation.box((3.0, 4.0, 12.0)), trimesh.creation.box((6.0, 8.0, 24.0))]
    assert library_scale(boxes) == pytest.approx(19.5)


def test_normalize_box_centres_scales_and_inverts():
    box = trimesh.creation.box((3.0, 4.0, 12.0))
    box.apply_translation([5.0, -1.0, 2.0])
    out = normalize(box, l0_mm=26.0)
    np.testing.assert_allclose(out.mesh.center_mass, 0.0, atol=1e-12)
    assert aabb_diagonal(out.mesh) == pytest.approx(26.0, abs=1e-9)
    assert out.scale == pytest.approx(2.0) and out.diagonal_mm == pytest.approx(13.0)
    np.testing.assert_allclose(out.to_mm(out.mesh.vertices), box.vertices, atol=1e-12)
    np.testing.assert_allclose(out.mesh.vertices, trimesh.transform_points(box.vertices,
                                                                           out.transform))


def test_normalize_applies_frame_first_and_keeps_occlusal_up():
    cyl = trimesh.creation.cylinder(radius=2.0, height=6.0)
    cyl.vertices[cyl.vertices[:, 2] > 0, :2] *= 0.5        # narrow top: "occlusal" end at +Z
    # the input lies on its side: occlusal towards +X; the frame turns +X to +Z
    frame = trimesh.transformations.rotation_matrix(-np.pi / 2, [0.0, 1.0, 0.0])
    lying = cyl.copy()
    lying.apply_transform(np.linalg.inv(frame))
    lying.apply_translation([1.0, 2.0, 3.0])
    frame = frame @ trimesh.transformations.translation_matrix([-1.0, -2.0, -3.0])
    out = normalize(lying, l0_mm=10.0, frame=frame)
    np.testing.assert_allclose(out.mesh.center_mass, 0.0, atol=1e-9)
    top = out.mesh.vertices[:, 2] > 0.3 * out.mesh.vertices[:, 2].max()
    bottom = out.mesh.vertices[:, 2] < 0.3 * out.mesh.vertices[:, 2].min()
    assert np.abs(out.mesh.vertices[top, :2]).max() < np.abs(out.mesh.vertices[bottom, :2]).max()
    assert aabb_diagonal(out.mesh) == pytest.approx(10.0, abs=1e-9)
    np.testing.assert_allclose(out.to_mm(out.mesh.vertices), lying.vertices, atol=1e-9)


def test_contour_threshold_is_block_top_under_cusps():
    step = 0.05
    norm = normalize(_cusped_block(top=0.0), l0_mm=aabb_diagonal(_cusped_block()))
    top = norm.transform[2, 3]              # the block's top (z = 0 before) in the normalised frame
    z_th = occlusal_threshold(norm.mesh, method="contour", step_mm=step)
    assert top - step <= z_th <= top + 1e-9


def test_percentile_threshold_is_numpy_percentile():
    mesh = trimesh.creation.icosphere(subdivisions=3)
    assert occlusal_threshold(mesh, method="percentile", percentile=70.0) == \
        pytest.approx(np.percentile(mesh.vertices[:, 2], 70.0))


def test_occlusal_subset_mask():
    pts = np.array([[0.0, 0.0, -1.0], [0.0, 0.0, 0.5], [1.0, 1.0, 0.49999]])
    np.testing.assert_array_equal(occlusal_subset(pts, 0.5), [False, True, False])
    box = trimesh.creation.box((1.0, 1.0, 1.0))
    assert occlusal_subset(box, 0.0).sum() == 4


def test_sample_surface_is_deterministic_and_on_surface():
    mesh = trimesh.creation.box((2.0, 3.0, 4.0))
    a, na = sample_surface(mesh, 5000, seed=3)
    b, nb = sample_surface(mesh, 5000, seed=3)
    c, _ = sample_surface(mesh, 5000, seed=4)
    np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(na, nb)
    assert not np.array_equal(a, c)
    assert a.shape == (5000, 3) and np.allclose(np.linalg.norm(na, axis=1), 1.0)
    # area-uniform: the share on the 3 x 4 faces (z-normal excluded) matches the area share
    share = np.mean(np.abs(na[:, 0]) > 0.5)
    assert share == pytest.approx(2 * 12.0 / mesh.area, abs=0.03)


def test_farthest_point_sampling_covers_better_than_random():
    pts, _ = sample_surface(trimesh.creation.icosphere(subdivisions=4, radius=5.0), 20000, seed=0)
    idx = farthest_point_sampling(pts, 2000, start=0)
    assert len(np.unique(idx)) == 2000 and idx[0] == 0
    rand = np.random.default_rng(0).choice(len(pts), 2000, replace=False)
    cover_fps = cKDTree(pts[idx]).query(pts)[0].max()
    cover_rand = cKDTree(pts[rand]).query(pts)[0].max()
    assert cover_fps < 0.5 * cover_rand
    np.testing.assert_array_equal(idx, farthest_point_sampling(pts, 2000, start=0))


def test_occlusal_point_set_pipeline():
    mesh = _cusped_block(top=0.0)
    ops = occlusal_point_set(mesh, l0_mm=12.0, n_samples=20000, m=500, seed=1)
    assert ops.points.shape == (500, 3) and ops.normals.shape == (500, 3)
    assert ops.points[:, 2].min() >= ops.z_th
    assert ops.scale == pytest.approx(12.0 / aabb_diagonal(mesh))
    back = ops.normalized.to_mm(ops.points)
    assert back[:, 2].min() > -0.1            # the occlusal set is the cusps and the block's top


def test_errors():
    empty = trimesh.Trimesh()
    with pytest.raises(InputError, match="empty"):
        normalize(empty, l0_mm=10.0)
    with pytest.raises(InputError, match="empty"):
        aabb_diagonal(empty)
    with pytest.raises(InputError, match="no meshes"):
        library_scale([])
    box = trimesh.creation.box((1.0, 1.0, 1.0))
    with pytest.raises(InputError, match="l0_mm=0"):
        normalize(box, l0_mm=0)
    with pytest.raises(InputError, match="l0_mm=-1"):
        normalize(box, l0_mm=-1.0)
    with pytest.raises(InputError, match="frame"):
        normalize(box, l0_mm=1.0, frame=np.eye(3))
    with pytest.raises(InputError, match=r"percentile=100.*\(0, 100\)"):
        occlusal_threshold(box, method="percentile", percentile=100.0)
    with pytest.raises(InputError, match=r"percentile=0"):
        occlusal_threshold(box, method="percentile", percentile=0.0)
    with pytest.raises(InputError, match="method='top'"):
        occlusal_threshold(box, method="top")
    shifted = box.copy()
    shifted.apply_translation([5.0, 0.0, 0.0])           # the Z axis misses it: no contour around it
    with pytest.raises(InputError, match="single closed contour"):
        occlusal_threshold(shifted)
    with pytest.raises(InputError, match=r"m=11 points requested from 10"):
        farthest_point_sampling(np.zeros((10, 3)), 11)
    with pytest.raises(InputError, match="start=10"):
        farthest_point_sampling(np.random.default_rng(0).random((10, 3)), 5, start=10)
    with pytest.raises(InputError, match=r"expected a finite non-empty \(n, 3\)"):
        farthest_point_sampling(np.zeros((10, 2)), 5)
    with pytest.raises(InputError, match="n=0"):
        sample_surface(box, 0, seed=0)
    with pytest.raises(InputError, match=r"\(n, 3\)"):
        occlusal_subset(np.zeros(4), 0.0)
    with pytest.raises(InputError, match="at least m = 2000"):
        occlusal_point_set(_cusped_block(), l0_mm=12.0, n_samples=2000, m=2000, seed=0)
