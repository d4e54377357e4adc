"""bench/ssm_purpose.py's measures on inputs whose answers are known: the paired RMSD comparison of two
results tables, and the correspondence-free generalisation on spheres."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest
import trimesh
from scipy import stats

from bench.ssm_purpose import paired_difference, surface_generalisation, vertex_areas
from recon.ssm.quality import generalisation
from synth.core.errors import InputError


def _table(rmsd: dict[tuple[str, int], float], *, ids: str, failed: tuple = ()) -> pd.DataFrame:
    rows = [{"case": f"{ids}{n}", "tooth": 26, "view": 1, "seed": 0, "individual": ind, "method": m,
             "status": "error" if (m, ind) in failed else "ok", "rmsd_mm": v}
            for n, ((m, ind), v) in enumerate(rmsd.items())]
    return pd.DataFrame(rows)


def test_paired_difference_pairs_by_case_not_by_row_or_id():
    base = {("proposed", 0): 0.20, ("proposed", 1): 0.30, ("proposed", 2): 0.25,
            ("mean-shape", 0): 0.40, ("mean-shape", 1): 0.50, ("mean-shape", 2): 0.45,
            ("mean-shape", 3): 0.42}
    step = {("proposed", 0): 0.01, ("proposed", 1): 0.03, ("proposed", 2): 0.02,
            ("mean-shape", 0): -0.005, ("mean-shape", 1): 0.0, ("mean-shape", 2): 0.005,
            ("mean-shape", 3): 1.0}
    new = {k: base[k] + step[k] for k in reversed(list(base))}  # another row order, other case ids
    result = paired_difference(_table(base, ids="a"), _table(new, ids="b",
                                                             failed=(("mean-shape", 3),)))
    t2 = stats.t.ppf(0.975, 2)
    p = result["proposed"]
    assert p.n_pairs == 3 and p.n_unpaired == 0
    assert p.mean_difference == pytest.approx(0.02, abs=1e-12)
    assert p.base_mean == pytest.approx(0.25) and p.new_mean == pytest.approx(0.27)
    half = t2 * 0.01 / np.sqrt(3)  # the differences' std is 0.01
    assert (p.ci_low, p.ci_high) == pytest.approx((0.02 - half, 0.02 + half), abs=1e-12)
    assert (p.n_new_lower, p.n_new_higher, p.n_equal) == (0, 3, 0)
    assert not p.within_tolerance and not p.ci_within_tolerance
    m = result["mean-shape"]  # the failed case of the new run is left out, not paired
    assert m.n_pairs == 3 and m.n_unpaired == 1
    assert m.mean_difference == pytest.approx(0.0, abs=1e-12)
    assert (m.n_new_lower, m.n_new_higher, m.n_equal) == (1, 1, 1)
    assert m.within_tolerance
    # +-t * 0.005 / sqrt(3) = +-0.0124 mm: the mean is within 0.01 mm, its interval is not
    assert m.ci_high == pytest.approx(t2 * 0.005 / np.sqrt(3), abs=1e-12)
    assert not m.ci_within_tolerance


def test_paired_difference_refuses_tables_it_cannot_pair():
    good = _table({("proposed", 0): 0.2, ("proposed", 1): 0.3}, ids="a")
    with pytest.raises(InputError, match=r"lack column\(s\) \['rmsd_mm'\]"):
        paired_difference(good, good.drop(columns="rmsd_mm"))
    with pytest.raises(InputError, match="repeat a case"):
        paired_difference(good, pd.concat([good, good]))
    with pytest.raises(InputError, match="must include 'method'"):
        paired_difference(good, good, keys=("tooth", "individual"))


def _sphere(subdivisions: int, radius: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    s = trimesh.creation.icosphere(subdivisions=subdivisions, radius=1.0)
    v = np.asarray(s.vertices) / np.linalg.norm(s.vertices, axis=1, keepdims=True)
    return radius * v, np.asarray(s.faces)


def test_vertex_areas_sum_to_the_mesh_area():
    v, f = _sphere(2)
    assert vertex_areas(v, f).sum() == pytest.approx(trimesh.Trimesh(v, f).area, rel=1e-12)


def test_surface_generalisation_of_spheres_of_known_radii():
    # spheres with corresponding vertices: the mean of the others is the sphere of their mean
    # radius, so with no mode the error is |r_i - mean of the others|; one mode rebuilds exactly
    radii = np.array([1.0, 1.1, 1.3, 0.9, 1.2])
    coarse, faces = _sphere(3)
    samples = np.stack([r * coarse for r in radii])
    fine = [_sphere(5, r) for r in radii]
    g = surface_generalisation(samples, faces, fine, fine, max_modes=2)
    others = (radii.sum() - radii) / (len(radii) - 1)
    expected = np.abs(radii - others).mean()  # 0.15 mm
    # tolerances: the chords of the fine (to_true) and the coarse (from_true) spheres
    assert g.to_true_mm[0] == pytest.approx(expected, abs=5e-4)
    assert g.from_true_mm[0] == pytest.approx(expected, abs=3e-3)
    assert g.symmetric_mm.shape == (3,)
    assert np.all(g.to_true_mm[1:] < 1e-6) and np.all(g.from_true_mm[1:] < 4e-3)
    assert np.all(g.symmetric_mm[1:] < 2e-3)
    assert generalisation(samples, max_modes=2)[0] == pytest.approx(expected, rel=1e-9)


def test_surface_generalisation_does_not_score_a_slide_along_the_surface():
    # one unit sphere, each member's vertices turned about z (a pure slide along the surface): the
    # vertex measure sees the slide, the surface measure sees only the slight shrink of averaging
    coarse, faces = _sphere(3)
    angles = np.array([-0.1, -0.05, 0.0, 0.05, 0.1])
    samples = np.stack([coarse @ trimesh.transformations.rotation_matrix(a, [0, 0, 1])[:3, :3].T
                        for a in angles])
    fine = [_sphere(5)] * len(angles)
    vertex = generalisation(samples, max_modes=1)
    surface = surface_generalisation(samples, faces, fine, fine, max_modes=1)
    assert vertex[0] > 0.045  # 0.059 mm: the slide, about 0.05 rad on a unit sphere
    # 0.003 mm: mostly the chords of the coarse sphere (from_true), the shrink is about 0.001 mm
    assert surface.symmetric_mm[0] < 0.005 and surface.symmetric_mm[0] < vertex[0] / 10


def test_surface_generalisation_refuses_mismatched_inputs():
    coarse, faces = _sphere(1)
    fine = [_sphere(2)] * 3
    with pytest.raises(InputError, match="K >= 3"):
        surface_generalisation(np.stack([coarse] * 2), faces, fine[:2], fine[:2])
    with pytest.raises(InputError, match="one true surface and one region per shape"):
        surface_generalisation(np.stack([coarse] * 3), faces, fine[:2], fine)
