"""Tests of recon.ssm.fit: fitting the sjtu-teeth SSM to a mesh by a similarity and bounded modes.

The patient0 crowns are probably in the SSM's training set: the small residuals of fits to them are a
sanity check of the fitter, not a measure of how well the SSM generalises.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import trimesh

from recon.ssm import fit as fit_mod
from recon.ssm.fit import fit_ssm
from synth.core.errors import InputError
from synth.teeth import ssm as ssm_mod
from synth.teeth.ssm import load_real_ssm

pytestmark = pytest.mark.shared


def _rotation(axis, degrees: float) -> np.ndarray:
    axis = np.asarray(axis, dtype=float) / np.linalg.norm(axis)
    return fit_mod._rotvec_to_matrix(np.radians(degrees) * axis)


def _crown_local(crowns_dir: Path, fdi: int) -> trimesh.Trimesh:
    """A patient0 crown mapped from the sjtu arch frame to our local-frame axes."""
    mesh = trimesh.load(crowns_dir / f"Ref_Mesh_Tag=0_FDI={fdi}.obj", process=False)
    mesh.vertices = mesh.vertices @ ssm_mod._local_from_sjtu(fdi).T
    return mesh


# -- fitting ------------------------------------------------------------------------------------

def test_fit_recovers_known_similarity_and_coefficients(sjtu_ssm_dir):
    ssm = load_real_ssm(sjtu_ssm_dir, 36)
    c_true = np.clip(np.random.default_rng(1).standard_normal(30), -2.5, 2.5)
    rot = _rotation([1.0, 2.0, 3.0], 20.0)
    shift = np.array([3.0, -2.0, 5.0])
    target = trimesh.Trimesh(1.1 * ssm.shape(c_true * ssm.sigma[:30]) @ rot.T + shift, ssm.faces,
                             process=False)
    fit = fit_ssm(ssm, target, n_modes=30)
    assert fit.converged
    assert fit.rms_mm < 0.02 and fit.max_mm < 0.05          # tolerance: the prior's small bias
    assert fit.scale == pytest.approx(1.1, abs=2e-3)
    assert np.degrees(np.arccos((np.trace(fit.rotation.T @ rot) - 1) / 2)) < 0.1
    np.testing.assert_allclose(fit.translation, shift, atol=0.01)
    np.testing.assert_allclose(fit.coefficients_sigma, c_true, atol=0.2)
    np.testing.assert_allclose(fit.coefficients, fit.coefficients_sigma * ssm.sigma[:30])
    assert fit.vertices.shape == (1500, 3) and fit.mesh.is_watertight


def test_fit_mean_to_real_crown_is_close(sjtu_ssm_dir, sjtu_crowns_dir):
    # optimistic: patient0's crowns are probably in the SSM's training set
    ssm = load_real_ssm(sjtu_ssm_dir, 16)
    crown = _crown_local(sjtu_crowns_dir, 16)
    mean_only = fit_ssm(ssm, crown, n_modes=0)
    assert mean_only.rms_mm < 0.2 and mean_only.coefficients.shape == (0,)
    full = fit_ssm(ssm, crown, n_modes=30)
    assert full.rms_mm < 0.08 < mean_only.rms_mm
    assert np.abs(full.coefficients_sigma).max() <= 3.0 + 1e-9
    assert full.rotation_deg < 20.0                           # same frame convention: small rotation


def test_fit_recovers_arch_frame_crown_by_principal_axes(sjtu_ssm_dir, sjtu_crowns_dir):
    # the crown left in the sjtu arch frame: 90 degrees from ours, found by the principal-axes starts
    ssm = load_real_ssm(sjtu_ssm_dir, 16)
    raw = trimesh.load(sjtu_crowns_dir / "Ref_Mesh_Tag=0_FDI=16.obj", process=False)
    fit = fit_ssm(ssm, raw, n_modes=0)
    assert fit.start.startswith("pca") and fit.rms_mm < 0.2


def test_max_tilt_deg_keeps_the_fit_upright(sjtu_ssm_dir):
    # the mean crown turned upside down (180 deg about x): every start finds the half turn; with
    # max_tilt_deg the upside-down starts are skipped and the fit keeps the occlusal side up
    ssm = load_real_ssm(sjtu_ssm_dir, 36)
    flip = _rotation([1.0, 0.0, 0.0], 180.0)
    target = trimesh.Trimesh(ssm.mean @ flip.T, ssm.faces, process=False)
    free = fit_ssm(ssm, target, n_modes=0)
    assert free.rotation[2, 2] < -0.99 and free.rms_mm < 0.01
    upright = fit_ssm(ssm, target, n_modes=0, max_tilt_deg=90.0)
    assert upright.rotation[2, 2] > 0.0 and upright.rms_mm > 10 * free.rms_mm
    # an upright target: the option changes nothing
    crown = trimesh.Trimesh(ssm.mean @ _rotation([0.0, 0.0, 1.0], 10.0).T, ssm.faces, process=False)
    a, b = fit_ssm(ssm, crown, n_modes=3), fit_ssm(ssm, crown, n_modes=3, max_tilt_deg=90.0)
    np.testing.assert_array_equal(a.rotation, b.rotation)
    assert a.start == b.start


def test_fit_errors(sjtu_ssm_dir):
    ssm = load_real_ssm(sjtu_ssm_dir, 16)
    box = trimesh.creation.box((8.0, 8.0, 6.0))
    with pytest.raises(InputError, match="expected a trimesh.Trimesh"):
        fit_ssm(ssm, box.vertices)
    with pytest.raises(InputError, match="no faces"):
        fit_ssm(ssm, trimesh.Trimesh())
    with pytest.raises(InputError, match="n_modes=-1; expected an integer 0-100"):
        fit_ssm(ssm, box, n_modes=-1)
    with pytest.raises(InputError, match="n_modes=200"):
        fit_ssm(ssm, box, n_modes=200)
    with pytest.raises(InputError, match="max_sigma"):
        fit_ssm(ssm, box, max_sigma=-1.0)
    with pytest.raises(InputError, match="iterations"):
        fit_ssm(ssm, box, iterations=0)
    with pytest.raises(InputError, match="regularization"):
        fit_ssm(ssm, box, regularization=np.nan)
    for bad in (0.0, 181.0, np.nan):
        with pytest.raises(InputError, match="max_tilt_deg"):
            fit_ssm(ssm, box, max_tilt_deg=bad)
