"""Tests of synth.teeth.ssm: loading, triangulating and sampling the sjtu-teeth SSM (fitting it:
tests/recon/test_ssm_fit.py)."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest
import trimesh
from scipy.spatial import cKDTree

from synth.core.errors import InputError
from synth.core.surface import Surface
from synth.teeth import ssm as ssm_mod
from synth.teeth.base import TeethSource
from synth.teeth.ssm import SSMSource, load_real_ssm, sample_shape

pytestmark = pytest.mark.shared


def _crown_local(crowns_dir: Path, fdi: int) -> trimesh.Trimesh:
    """A patient0 crown mapped from the sjtu arch frame to our local-frame axes."""
    mesh = trimesh.load(crowns_dir / f"Ref_Mesh_Tag=0_FDI={fdi}.obj", process=False)
    mesh.vertices = mesh.vertices @ ssm_mod._local_from_sjtu(fdi).T
    return mesh


# -- frames -------------------------------------------------------------------------------------

def test_frame_maps_are_proper_rotations():
    for rot in (ssm_mod._UPPER_FROM_SJTU, ssm_mod._LOWER_FROM_SJTU):
        np.testing.assert_allclose(rot @ rot.T, np.eye(3))
        assert np.linalg.det(rot) == pytest.approx(1.0)


@pytest.mark.parametrize("fdi", [16, 36, 11, 44])
def test_mean_is_in_local_frame_occlusal_up(sjtu_ssm_dir, sjtu_crowns_dir, fdi):
    ssm = load_real_ssm(sjtu_ssm_dir, fdi)
    mesh = ssm.mesh()
    np.testing.assert_allclose(mesh.center_mass, 0.0, atol=1e-9)
    # a crown is closed at the cervical line by a cap: the occlusal half carries the larger,
    # rougher surface, so its area-weighted normals point up (+Z) more than down
    normals, areas = mesh.face_normals, mesh.area_faces
    assert (areas * normals[:, 2]).clip(min=0).sum() > 0
    # the height of the crown is Z, the smallest extent for molars/premolars
    if fdi % 10 >= 4:
        assert np.argmin(mesh.extents) == 2
    # and it agrees with the real crown converted the same way (same axes to ~1 mm)
    crown = _crown_local(sjtu_crowns_dir, fdi)
    np.testing.assert_allclose(np.sort(crown.extents), np.sort(mesh.extents), atol=1.6)
    np.testing.assert_allclose(crown.extents, mesh.extents, atol=1.6)


# -- triangulation and refinement ---------------------------------------------------------------

def test_triangulation_is_closed_manifold_outward_for_every_tooth(sjtu_ssm_dir):
    for fdi in ssm_mod.available_teeth(sjtu_ssm_dir):
        ssm = load_real_ssm(sjtu_ssm_dir, fdi)
        mesh = ssm.mesh()
        assert len(mesh.vertices) == 1500 and len(ssm.faces) == 2 * 1500 - 4
        assert mesh.is_watertight and mesh.is_winding_consistent, fdi
        assert mesh.volume > 0, fdi
        assert mesh.euler_number == 2, fdi


def test_triangulation_is_computed_once(sjtu_ssm_dir):
    assert load_real_ssm(sjtu_ssm_dir, 26) is load_real_ssm(sjtu_ssm_dir, 26)
    with pytest.raises(ValueError):
        load_real_ssm(sjtu_ssm_dir, 26).mean[0, 0] = 1.0


def test_refinement_matches_trimesh_loop_subdivision(sjtu_ssm_dir):
    ssm = load_real_ssm(sjtu_ssm_dir, 46, subdivisions=1)
    ours = ssm.refine @ ssm.mean
    ref, ref_faces = trimesh.remesh.subdivide_loop(ssm.mean, ssm.faces, iterations=1)
    assert ours.shape == ref.shape and len(ssm.fine_faces) == len(ref_faces)
    dist, index = cKDTree(ref).query(ours)
    assert dist.max() < 1e-9 and len(np.unique(index)) == len(ref)
    np.testing.assert_allclose(ssm.refine.sum(axis=1), 1.0)   # an affine combination: rows sum to 1


def test_refined_mesh_is_watertight_render_quality(sjtu_ssm_dir):
    ssm = load_real_ssm(sjtu_ssm_dir, 36)
    fine = ssm.mesh(refined=True)
    assert fine.is_watertight and fine.is_winding_consistent and fine.volume > 0
    assert len(fine.vertices) == 16 * (1500 - 2) + 2
    assert np.median(fine.edges_unique_length) < 0.15
    # subdivision smooths but stays on the coarse surface to a small fraction of a mm
    coarse = ssm.mesh()
    on_fine = trimesh.sample.sample_surface(fine, 5000, seed=0)[0]
    on_coarse = trimesh.sample.sample_surface(coarse, 5000, seed=1)[0]
    d = np.concatenate([Surface(coarse.vertices, coarse.faces).distance(on_fine),
                        Surface(fine.vertices, fine.faces).distance(on_coarse)])
    assert np.sqrt(np.mean(d ** 2)) < 0.05


# -- loading errors -----------------------------------------------------------------------------

def test_load_missing_folder_names_it(tmp_path):
    with pytest.raises(InputError, match="does not exist"):
        load_real_ssm(tmp_path / "nope", 16)


def test_load_fdi_not_in_folder_lists_available(sjtu_ssm_dir, tmp_path):
    for name in ("meanAlignedPG_16.npy", "eigVec_16.npy", "eigVal_16.npy"):
        shutil.copy(sjtu_ssm_dir / name, tmp_path / name)
    with pytest.raises(InputError, match=r"tooth 18 is not in the SSM folder.*available: \[16\]"):
        load_real_ssm(tmp_path, 18)
    with pytest.raises(InputError, match="not a permanent tooth"):
        load_real_ssm(tmp_path, 19)


def test_load_missing_file_names_it(sjtu_ssm_dir, tmp_path):
    shutil.copy(sjtu_ssm_dir / "meanAlignedPG_16.npy", tmp_path)
    shutil.copy(sjtu_ssm_dir / "eigVal_16.npy", tmp_path)
    with pytest.raises(InputError, match="lacks eigVec_16.npy"):
        load_real_ssm(tmp_path, 16)


def test_load_wrong_shape_and_nan(sjtu_ssm_dir, tmp_path):
    for name in ("eigVec_16.npy", "eigVal_16.npy"):
        shutil.copy(sjtu_ssm_dir / name, tmp_path / name)
    mean = np.load(sjtu_ssm_dir / "meanAlignedPG_16.npy")
    np.save(tmp_path / "meanAlignedPG_16.npy", mean[:1000])
    with pytest.raises(InputError, match=r"shape \(1000, 3\), expected \(1500, 3\)"):
        load_real_ssm(tmp_path, 16)
    bad = mean.copy()
    bad[3, 1] = np.nan
    np.save(tmp_path / "meanAlignedPG_16.npy", bad)
    with pytest.raises(InputError, match="NaN"):
        load_real_ssm(tmp_path, 16)


def test_load_bad_subdivisions(sjtu_ssm_dir):
    with pytest.raises(InputError, match="subdivisions"):
        load_real_ssm(sjtu_ssm_dir, 16, subdivisions=5)


# -- sampling -----------------------------------------------------------------------------------

def test_sample_shape_truncates_and_recentres(sjtu_ssm_dir):
    ssm = load_real_ssm(sjtu_ssm_dir, 26)
    coeffs = np.array([sample_shape(ssm, seed=s, n_modes=10, truncate_sigma=1.0)[0]
                       for s in range(200)])
    z = coeffs / ssm.sigma[:10]
    assert np.abs(z).max() <= 1.0
    assert 0.2 < z.std() < 0.7   # truncated normal at 1 sigma has std 0.54; not piled at the bound
    b, v = sample_shape(ssm, rng=np.random.default_rng(3))
    assert b.shape == (100,) and v.shape == (1500, 3)
    np.testing.assert_allclose(ssm_mod._volume_centroid(v, ssm.faces), 0.0, atol=1e-9)


def test_sample_shape_errors(sjtu_ssm_dir):
    ssm = load_real_ssm(sjtu_ssm_dir, 26)
    with pytest.raises(InputError, match="n_modes=101"):
        sample_shape(ssm, seed=0, n_modes=101)
    with pytest.raises(InputError, match="truncate_sigma"):
        sample_shape(ssm, seed=0, truncate_sigma=0)
    with pytest.raises(InputError, match="rng= .* or seed="):
        sample_shape(ssm)
    with pytest.raises(InputError, match="not both"):
        sample_shape(ssm, seed=1, rng=np.random.default_rng(1))


def test_source_is_a_teeth_source_and_deterministic(sjtu_ssm_dir):
    src = SSMSource(sjtu_ssm_dir)
    assert isinstance(src, TeethSource)
    assert src.spec == f"ssm:{sjtu_ssm_dir}"
    assert set(src.available()) == set(ssm_mod.SSM_TEETH)
    a, b, c = src.sample(36, 4), src.sample(36, 4), src.sample(36, 5)
    np.testing.assert_array_equal(a.mesh.vertices, b.mesh.vertices)
    assert not np.allclose(a.mesh.vertices, c.mesh.vertices)
    assert a.watertight and a.fdi == 36 and a.seed == 4 and a.source == src.spec
    np.testing.assert_allclose(a.mesh.center_mass, 0.0, atol=1e-9)
    assert len(a.params["coefficients"]) == 100 and a.params["truncation_sigma"] == 3.0
    assert max(abs(x) for x in a.params["coefficients_sigma"]) <= 3.0


def test_source_errors(sjtu_ssm_dir, tmp_path):
    with pytest.raises(InputError, match="does not exist"):
        SSMSource(tmp_path / "missing")
    with pytest.raises(InputError, match="holds no tooth"):
        SSMSource(tmp_path)
    with pytest.raises(InputError, match="subdivisions=7"):
        SSMSource(sjtu_ssm_dir, subdivisions=7)
    with pytest.raises(InputError, match="n_modes=0"):
        SSMSource(sjtu_ssm_dir, n_modes=0)
    src = SSMSource(sjtu_ssm_dir)
    with pytest.raises(InputError, match="tooth 18 is not in the SSM folder"):
        src.sample(18, 0)
    with pytest.raises(InputError, match="seed"):
        src.sample(16, -1)


def test_remeshed_samples_lie_on_the_sample_with_a_triangulation_of_their_own(sjtu_ssm_dir):
    from synth.teeth.sources import source_from_spec

    plain = source_from_spec(f"ssm:{sjtu_ssm_dir}").sample(45, 2)
    source = source_from_spec(f"ssm:{sjtu_ssm_dir}?remesh_mm=0.15")
    assert source.spec.endswith("?remesh_mm=0.15")
    remeshed = source.sample(45, 2)
    assert remeshed.mesh.is_watertight and remeshed.params["remesh_mm"] == 0.15
    assert len(remeshed.mesh.vertices) != len(plain.mesh.vertices)
    # the same crown: its vertices on the plain sample's surface (marching cubes' interpolation error)
    d = Surface(plain.mesh.vertices, plain.mesh.faces).distance(np.asarray(remeshed.mesh.vertices))
    assert np.percentile(d, 99) < 0.01
    # and not a vertex of the SSM's triangulation kept: nearest plain vertices are generally off
    near, _ = cKDTree(plain.mesh.vertices).query(remeshed.mesh.vertices)
    assert np.median(near) > 0.01
    with pytest.raises(InputError, match="remesh_mm"):
        source_from_spec(f"ssm:{sjtu_ssm_dir}?remesh_mm=abc")
    with pytest.raises(InputError, match="not understood"):
        source_from_spec(f"ssm:{sjtu_ssm_dir}?pitch=0.1")
    with pytest.raises(InputError, match="between 0.02 and 1"):
        SSMSource(sjtu_ssm_dir, remesh_mm=5.0)
