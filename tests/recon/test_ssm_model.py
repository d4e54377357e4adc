"""SSM model, PCA and quality measures on known answers."""

from __future__ import annotations

import numpy as np
import pytest

from recon.ssm.build import pca
from recon.ssm.model import SSM, load_ssm, save_ssm, ssm_from_real, stability
from recon.ssm.quality import compactness, generalisation, specificity
from synth.core.errors import InputError


def _one_mode_shapes(k: int = 8, n: int = 50, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    mean = rng.normal(size=(n, 3))
    mode = rng.normal(size=(n, 3))
    mode /= np.linalg.norm(mode)
    b = np.linspace(-2.0, 2.0, k)
    return mean + b[:, None, None] * mode, mode


def test_pca_recovers_the_single_mode_of_a_one_parameter_family():
    shapes, mode = _one_mode_shapes()
    mean, modes, variances = pca(shapes)
    assert modes.shape == (150, 7)
    assert abs(abs(modes[:, 0] @ mode.ravel()) - 1.0) < 1e-9
    assert variances[1] < 1e-20 * variances[0] + 1e-24
    np.testing.assert_allclose(compactness(variances)[0], 1.0)
    # leave-one-out with one mode rebuilds every (interior) member exactly; the mean alone does not
    gen = generalisation(shapes)
    assert gen[1] < 1e-9 < gen[0]
    spec = specificity(shapes, n_random=20)
    assert spec.shape == (7,) and np.all(spec >= 0)


def test_stability_weight_is_one_at_the_stillest_vertex_and_exp_minus_one_at_the_median():
    sigma = np.array([0.1, 0.2, 0.3, 0.5])
    norm, w = stability(sigma)
    np.testing.assert_allclose(norm, [0.0, 0.25, 0.5, 1.0])
    np.testing.assert_allclose(w, np.exp(-norm / np.median(norm)))
    assert w[0] == 1.0 and w.argmin() == 3


def _toy_ssm() -> SSM:
    shapes, _ = _one_mode_shapes()
    mean, modes, variances = pca(shapes)
    sigma = np.linalg.norm(shapes - mean, axis=2).std(axis=0) + 0.01
    norm, w = stability(sigma)
    return SSM(fdi=26, mean=mean, modes=modes, variances=variances, faces=np.array([[0, 1, 2]]),
               sigma=sigma, sigma_norm=norm, weights=w, z_th=0.5, l0_mm=10.0,
               provenance={"library": {"spec": "toy"}})


def test_ssm_file_round_trip_keeps_arrays_and_provenance(tmp_path):
    ssm = _toy_ssm()
    loaded = load_ssm(save_ssm(ssm, tmp_path / "s.npz"))
    for name in ("mean", "modes", "variances", "faces", "sigma", "weights"):
        np.testing.assert_array_equal(getattr(loaded, name), getattr(ssm, name))
    assert loaded.provenance == ssm.provenance and loaded.fdi == 26 and loaded.l0_mm == 10.0
    b = np.array([0.3])
    np.testing.assert_allclose(loaded.project(loaded.shape(b), n_modes=1), b, atol=1e-12)


def test_ssm_file_errors(tmp_path):
    with pytest.raises(InputError, match="does not exist"):
        load_ssm(tmp_path / "missing.npz")
    bad = tmp_path / "bad.npz"
    np.savez(bad, x=np.zeros(3))
    with pytest.raises(InputError, match="not a toothbench SSM"):
        load_ssm(bad)
    with pytest.raises(InputError, match="at most 7"):
        _toy_ssm().shape(np.zeros(9))


def test_real_sjtu_ssm_loads_as_point_only_ssm(sjtu_ssm_dir):
    ssm = ssm_from_real(sjtu_ssm_dir, 26, n_modes=20)
    assert ssm.mean.shape == (1500, 3) and ssm.modes.shape == (4500, 20)
    assert ssm.provenance["point_only"] and len(ssm.faces) == 2 * 1500 - 4
    # sigma_i from the modes equals the spread of many samples drawn from the model
    rng = np.random.default_rng(0)
    b = rng.standard_normal((4000, 20)) * np.sqrt(ssm.variances)
    samples = ssm.mean.ravel() + b @ ssm.modes.T
    spread = np.sqrt(np.mean(np.sum((samples.reshape(4000, -1, 3) - ssm.mean) ** 2, axis=2), axis=0))
    np.testing.assert_allclose(spread, ssm.sigma, rtol=0.06)


def test_a_built_ssm_cut_at_the_papers_percentile_is_flagged_when_a_suite_loads_it(tmp_path):
    import dataclasses
    import warnings

    from recon.methods_builtin import occlusal_patch_note, resolve_ssm

    toy = _toy_ssm()

    def built(percentile, z_method="percentile"):
        return dataclasses.replace(toy, provenance={"options": {"z_method": z_method,
                                                                "percentile": percentile}})

    note = occlusal_patch_note(built(70.0))
    assert note is not None and "--z-percentile 70" in note and "--z-percentile 20" in note
    assert occlusal_patch_note(built(20.0)) is None
    assert occlusal_patch_note(built(70.0, z_method="contour")) is None
    assert occlusal_patch_note(toy) is None  # no build options: the real SSM, a hand-made file
    patch = save_ssm(built(70.0), tmp_path / "patch.npz")
    walls = save_ssm(built(20.0), tmp_path / "walls.npz")
    with pytest.warns(UserWarning, match=r"patch\.npz: the SSM of tooth 26 .*--z-percentile 20"):
        resolve_ssm(str(patch), 26)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        resolve_ssm(str(walls), 26)
