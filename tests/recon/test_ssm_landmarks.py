"""SSM landmarks: detection on analytic height fields with known cusps, ridges, fossae and fissure;
barycentric carrying; the landmark error against known shifts; ill-defined landmarks; the real SSM."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest
import scipy.sparse as sp
import trimesh

from recon.ssm.landmarks import (
    LandmarkSet,
    detect_landmarks,
    detect_on_members,
    landmark_error,
    landmark_spread,
    polyline_distance,
    ssm_landmarks,
)
from synth.core.errors import InputError

_STEP = 0.1        # grid spacing, mm: the analytic answers are grid points


def _grid(extent: float = 3.5, step: float = _STEP) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    ticks = np.round(np.arange(-extent, extent + step / 2, step), 10)
    x, y = np.meshgrid(ticks, ticks, indexing="ij")
    n = len(ticks)
    idx = np.arange(n * n).reshape(n, n)
    a, b, c, d = idx[:-1, :-1].ravel(), idx[1:, :-1].ravel(), idx[1:, 1:].ravel(), idx[:-1, 1:].ravel()
    faces = np.r_[np.c_[a, b, c], np.c_[a, c, d]]   # counter-clockwise seen from +Z: normals up
    return x.ravel(), y.ravel(), faces


def _gauss(x, y, cx, cy, sigma):
    return np.exp(-((x - cx) ** 2 + (y - cy) ** 2) / (2 * sigma**2))


def _crown(shift=(0.0, 0.0), flat_top: bool = False, distal_ridge: bool = True) -> trimesh.Trimesh:
    """Four cusps (sigma 0.8 mm, 1 mm high) at (+-2, +-2), marginal-ridge crests along y = +-2, a
    valley along x = 0 between them and two pits at (0, +-0.6): by symmetry the marginal ridges'
    saddles are at (0, +-2), the fossae at (0, +-0.6) and the fissure on x = 0, while the groove
    notches at (+-2, 0) are saddles too. `shift` moves the cusp B1 at (2, 2); `flat_top` cuts every
    cusp flat at 1 mm (and leaves the ridges out); without `distal_ridge` the distal cusps meet in a
    concave saddle (no crest)."""
    x, y, faces = _grid()
    centres = [(2.0 + shift[0], 2.0 + shift[1]), (2.0, -2.0), (-2.0, 2.0), (-2.0, -2.0)]
    if flat_top:
        z = sum(np.minimum(1.5 * _gauss(x, y, cx, cy, 0.8), 1.0) for cx, cy in centres)
    else:
        z = sum(_gauss(x, y, cx, cy, 0.8) for cx, cy in centres)
    flat_in_x = np.exp(-((x / 3.0) ** 16))          # 1 between the cusps, 0 beyond them
    z = z + (0.0 if flat_top else 0.4) * flat_in_x * (np.exp(-((y - 2) ** 2) / (2 * 0.25**2))
                               + float(distal_ridge) * np.exp(-((y + 2) ** 2) / (2 * 0.25**2)))
    valley = np.exp(-x**2 / (2 * 0.3**2)) * np.exp(-((y / 1.3) ** 4))
    z = z - 0.3 * valley - 0.3 * (_gauss(x, y, 0, 0.6, 0.25) + _gauss(x, y, 0, -0.6, 0.25))
    return trimesh.Trimesh(np.c_[x, y, z], faces, process=False)


def _point(found, name):
    return found.points[found.names.index(name)]


def test_detects_the_known_cusps_ridges_fossae_and_fissure_of_an_analytic_crown():
    found = detect_landmarks(_crown())
    # +X buccal (no tooth given), numbered from mesial (+Y)
    cusps = {n: _point(found, n) for n, k in zip(found.names, found.kinds) if k == "cusp"}
    assert sorted(cusps) == ["cusp_B1", "cusp_B2", "cusp_L1", "cusp_L2"]
    for name, xy in (("cusp_B1", (2, 2)), ("cusp_B2", (2, -2)), ("cusp_L1", (-2, 2)),
                     ("cusp_L2", (-2, -2))):
        # the other bumps' tails and the ridges move the true maxima by < 0.005 mm
        np.testing.assert_allclose(cusps[name][:2], xy, atol=_STEP / 2 + 0.005)
    # the marginal ridges, not the groove notches at (+-2, 0)
    np.testing.assert_allclose(_point(found, "ridge_mesial")[:2], (0, 2), atol=_STEP / 2 + 1e-9)
    np.testing.assert_allclose(_point(found, "ridge_distal")[:2], (0, -2), atol=_STEP / 2 + 1e-9)
    fossae = found.points[found.of_kind("fossa")]
    assert len(fossae) == 2
    np.testing.assert_allclose(sorted(fossae[:, 1]), (-0.6, 0.6), atol=_STEP / 2 + 1e-9)
    np.testing.assert_allclose(fossae[:, 0], 0, atol=1e-9)
    fissure = found.points[found.of_kind("fissure")]
    assert len(fissure) >= 4
    np.testing.assert_allclose(fissure[:, 0], 0, atol=1e-9)          # on the valley line
    steps = np.linalg.norm(np.diff(fissure, axis=0), axis=1)
    # every 0.5 mm of arc: the chords are no longer, and shorter only where the floor dips into a pit
    assert np.all(steps <= 0.5 + 1e-9) and np.all(steps > 0.4), steps
    assert np.all(np.diff(fissure[:, 1]) < 0)                          # mesial to distal
    # a known prominence: B1 stands 1 mm (plus the others' tails) above the ridge saddle
    b1 = found.names.index("cusp_B1")
    saddle_z = _point(found, "ridge_mesial")[2]
    assert found.prominence_mm[b1] <= found.points[b1, 2] - saddle_z + 1e-9


def test_buccal_side_follows_the_tooth_number():
    # 36 is buccal towards -X (synth.core.fdi.buccal_sign): the +X cusps become lingual
    found = detect_landmarks(_crown(shift=(0.3, 0.0)), fdi=36)
    assert _point(found, "cusp_L1")[0] == pytest.approx(2.3, abs=_STEP)


def test_noise_bumps_below_the_prominence_are_not_cusps():
    mesh = _crown()
    x, y = mesh.vertices[:, 0], mesh.vertices[:, 1]
    v = mesh.vertices.copy()
    v[:, 2] += 0.05 * _gauss(x, y, 0.0, 1.2, 0.15)                     # a 0.05 mm bump
    found = detect_landmarks(trimesh.Trimesh(v, mesh.faces, process=False))
    assert sum(k == "cusp" for k in found.kinds) == 4
    with pytest.raises(InputError, match="found 0 cusp tip"):
        detect_landmarks(trimesh.Trimesh(v * [1, 1, 0], mesh.faces, process=False))


def test_polyline_distance_is_the_distance_to_the_nearest_segment():
    line = np.array([[0.0, 0, 0], [1, 0, 0], [1, 1, 0]])
    points = np.array([[0.5, 0.3, 0], [2, 0.5, 0], [-1, 0, 0], [1, 1, 2]])
    np.testing.assert_allclose(polyline_distance(points, line), [0.3, 1.0, 1.0, 2.0])


def _set_on_grid(found, n_vertices) -> LandmarkSet:
    """Landmarks of a mesh whose vertices are the 'coarse' ones (refine = identity)."""
    w = found.interpolation(n_vertices)
    path = sp.csr_matrix((np.ones(len(found.fissure_path)),
                          (np.arange(len(found.fissure_path)), found.fissure_path)),
                         shape=(len(found.fissure_path), n_vertices))
    return LandmarkSet(fdi=None, names=found.names, kinds=found.kinds, points=found.points,
                       weights=w, fissure_weights=path, flat_radius_mm=found.flat_radius_mm,
                       prominence_mm=found.prominence_mm)


def test_carrying_is_exact_under_an_affine_map_of_the_vertices():
    mesh = _crown()
    found = detect_landmarks(mesh)
    landmarks = _set_on_grid(found, len(mesh.vertices))
    A = np.array([[1.1, 0.2, 0.0], [-0.1, 0.9, 0.1], [0.05, 0.0, 1.2]])
    b = np.array([0.3, -2.0, 1.0])
    np.testing.assert_allclose(landmarks.carry(mesh.vertices @ A.T + b), found.points @ A.T + b,
                               atol=1e-12)
    line = landmarks.fissure_line(mesh.vertices @ A.T + b)
    np.testing.assert_allclose(line, mesh.vertices[found.fissure_path] @ A.T + b, atol=1e-12)


def _fake_build(n_members=4, reference=1, shift=(0.0, 0.0, 0.0)):
    """A 'build' whose template is the coarse mesh itself and whose registrations are the truth,
    member k an affine map of the analytic crown; every member but the reference shifted."""
    mesh = _crown()
    rng = np.random.default_rng(4)
    members, registered = [], []
    for k in range(n_members):
        A = np.eye(3) + 0.05 * rng.standard_normal((3, 3))
        coarse = mesh.vertices @ A.T + rng.normal(0, 0.2, 3)
        members.append(SimpleNamespace(ssm_vertices=coarse))
        registered.append(coarse + (0.0 if k == reference else np.asarray(shift)))
    prepared = [SimpleNamespace(normalized=SimpleNamespace(transform=np.eye(4)))] * n_members
    result = SimpleNamespace(registered=np.stack(registered), reference_index=reference,
                             prepared=prepared, ssm=SimpleNamespace(faces=mesh.faces))
    real = SimpleNamespace(refine=sp.identity(len(mesh.vertices), format="csr"),
                           fine_faces=mesh.faces)
    library = SimpleNamespace(truth=real, members=members, spec="analytic")
    return result, library, _set_on_grid(detect_landmarks(mesh), len(mesh.vertices))


def test_landmark_error_is_zero_for_the_truth_and_the_shift_for_a_shifted_registration():
    result, library, landmarks = _fake_build()
    err = landmark_error(result, library, landmarks)
    np.testing.assert_allclose(err.per_landmark_mm, 0.0, atol=1e-5)
    shift = np.array([0.12, -0.05, 0.0])
    result, library, landmarks = _fake_build(shift=tuple(shift))
    err = landmark_error(result, library, landmarks)
    others = [k for k in range(4) if k != result.reference_index]
    np.testing.assert_allclose(err.per_landmark_mm[others], np.linalg.norm(shift), atol=1e-5)
    np.testing.assert_allclose(err.per_landmark_mm[result.reference_index], 0.0, atol=1e-5)
    summary = err.summary()
    for kind in ("cusp", "fossa", "ridge", "fissure"):
        assert summary[f"{kind}_mean_mm"] == pytest.approx(np.linalg.norm(shift), abs=1e-5), kind
    # across the fissure line: only the part of the shift across it (the line runs along ~y)
    assert 0.0 < summary["fissure_across_mean_mm"] < np.linalg.norm(shift)
    # the same registrations passed in explicitly score the same; a wrong shape is refused
    again = landmark_error(result, library, landmarks, registered=result.registered).summary()
    assert again["cusp_mean_mm"] == pytest.approx(summary["cusp_mean_mm"])
    with pytest.raises(InputError, match=r"registered is \(4, 3, 3\)"):
        landmark_error(result, library, landmarks, registered=np.zeros((4, 3, 3)))
    with pytest.raises(InputError, match="no known correspondence"):
        landmark_error(result, SimpleNamespace(truth=None, members=[], spec="x"), landmarks)


def test_landmarks_in_a_hole_of_the_template_are_left_out():
    shift = np.array([0.0, 0.0, 0.1])
    result, library, landmarks = _fake_build(shift=tuple(shift))
    # the template cropped like an occlusal subset: no faces within 0.4 mm of the fossae
    fossae = landmarks.points[landmarks.of_kind("fossa")]
    verts = library.members[result.reference_index].ssm_vertices
    near = np.zeros(len(verts), bool)
    for f in landmarks.carry(verts)[landmarks.of_kind("fossa")]:
        near |= np.linalg.norm(verts - f, axis=1) < 0.4
    result.ssm.faces = result.ssm.faces[~near[result.ssm.faces].any(axis=1)]
    err = landmark_error(result, library, landmarks)
    assert len(fossae) == 2 and not err.on_template[landmarks.of_kind("fossa")].any()
    assert err.anchor_off_mm[landmarks.of_kind("fossa")].min() > 0.2
    assert err.on_template[landmarks.of_kind("cusp")].all()
    summary = err.summary()
    assert summary["n_fossa"] == 0 and np.isnan(summary["fossa_mean_mm"])
    assert summary["n_off_template"] >= 2
    assert summary["cusp_mean_mm"] == pytest.approx(0.1, abs=1e-5)


def test_moved_or_flat_topped_cusps_are_ill_defined():
    mesh = _crown()
    result, library, landmarks = _fake_build()
    real = library.truth
    # members whose cusp B1 moved 0.3 mm while the correspondence (the vertex) stayed: B1 spreads
    moved = _crown(shift=(0.3, 0.0)).vertices
    spread = landmark_spread(landmarks, real, [mesh.vertices, moved])
    b1 = landmarks.names.index("cusp_B1")
    assert spread.spread_mm[b1] == pytest.approx(0.15, abs=_STEP)   # mean of 0 and 0.3
    assert spread.spread_mm[landmarks.names.index("cusp_L2")] < 0.01
    assert not spread.ill_defined[landmarks.names.index("cusp_L2")]
    strict = landmark_spread(landmarks, real, [mesh.vertices, moved], max_spread_mm=0.1)
    assert strict.ill_defined[b1]
    # a member without a distal marginal ridge: that ridge is found on half the members only
    assert "ridge_distal" not in detect_landmarks(_crown(distal_ridge=False)).names
    half = landmark_spread(landmarks, real, [mesh.vertices, _crown(distal_ridge=False).vertices])
    mesial, distal = landmarks.names.index("ridge_mesial"), landmarks.names.index("ridge_distal")
    assert half.found_fraction[distal] == 0.5 and half.ill_defined[distal]
    assert half.found_fraction[mesial] == 1.0 and half.spread_mm[mesial] < 0.01
    assert not half.ill_defined[mesial]
    # flat tops: the area within 0.05 mm of the tip is a disc of radius ~0.8 sqrt(2 ln 1.5) mm
    flat = _crown(flat_top=True)
    found = detect_landmarks(flat)
    tips = found.of_kind("cusp")
    assert np.all(found.flat_radius_mm[tips] > 0.6)
    sharp = detect_landmarks(mesh)
    assert np.all(sharp.flat_radius_mm[sharp.of_kind("cusp")] < 0.45)
    flat_set = landmark_spread(_set_on_grid(found, len(flat.vertices)), real, [flat.vertices])
    assert flat_set.ill_defined[tips].all()
    with pytest.raises(InputError, match="members is empty"):
        landmark_spread(landmarks, real, [])
    with pytest.raises(InputError, match=r"member 0 has vertices of shape \(3, 3\)"):
        landmark_spread(landmarks, real, [np.zeros((3, 3))])


def test_geometric_error_is_measured_against_each_members_own_landmarks():
    # member 2's cusp B1 is 0.3 mm away from where the true correspondence carries it (its
    # geometry moved, its vertices' correspondence did not): against the truth a registration
    # equal to the truth has no error there, against the member's own geometry it has 0.3 mm; a
    # registration that follows the geometry instead has it the other way round
    result, library, landmarks = _fake_build(n_members=3, reference=0)
    b1 = landmarks.names.index("cusp_B1")
    member = library.members[2]
    moved = _crown(shift=(0.3, 0.0)).vertices
    member.ssm_vertices = moved
    result.registered[2] = moved
    detected = detect_on_members(landmarks, library.truth, [m.ssm_vertices for m in library.members])
    assert detected.points.shape == (3, len(landmarks.names), 3)
    np.testing.assert_allclose(detected.points[2, b1, :2], [2.3, 2.0], atol=_STEP)
    assert np.isnan(detected.points[:, landmarks.of_kind("fissure")]).all()
    err = landmark_error(result, library, landmarks, detected=detected)
    assert err.per_landmark_mm[2, b1] == pytest.approx(0.0, abs=1e-6)
    assert err.geometric_mm[2, b1] == pytest.approx(0.3, abs=_STEP)
    assert err.truth_geometric_mm[2, b1] == pytest.approx(0.3, abs=_STEP)
    l2 = landmarks.names.index("cusp_L2")
    assert err.geometric_mm[2, l2] < 0.02 and err.geometric_mm[1, b1] < 0.02
    # following the geometry: the registration's B1 on member 2 moved onto the member's tip
    follow = result.registered.copy()
    tip = np.argmin(np.linalg.norm(moved - detected.points[2, b1], axis=1))
    start = np.argmin(np.linalg.norm(moved - err.carried[2, b1], axis=1))
    follow[2, start] = moved[tip]
    err2 = landmark_error(result, library, landmarks, registered=follow, detected=detected)
    assert err2.geometric_mm[2, b1] < err.geometric_mm[2, b1] - 0.1
    assert err2.per_landmark_mm[2, b1] > 0.1
    summary = err.summary()
    assert summary["geometric_cusp_mean_mm"] == pytest.approx(
        np.nanmean(err.geometric_mm[1:, landmarks.of_kind("cusp")]))
    assert summary["truth_geometric_cusp_mean_mm"] == pytest.approx(summary["geometric_cusp_mean_mm"])
    assert summary["geometric_cusp_median_mm"] == pytest.approx(
        np.nanmedian(err.geometric_mm[1:, landmarks.of_kind("cusp")]))
    with pytest.raises(InputError, match="detected landmarks are"):
        landmark_error(result, library, landmarks, detected=detect_on_members(
            landmarks, library.truth, [m.ssm_vertices for m in library.members[:2]]))


def test_four_cusps_and_both_marginal_ridges_on_the_real_first_upper_molar(sjtu_ssm_dir):
    from synth.teeth.ssm import load_real_ssm

    real = load_real_ssm(sjtu_ssm_dir, 26, subdivisions=2)
    landmarks = ssm_landmarks(real)
    assert landmarks.names.count("ridge_mesial") == 1 and "ridge_distal" in landmarks.names
    cusps = landmarks.points[landmarks.of_kind("cusp")]
    assert len(cusps) == 4
    # two buccal (+X for tooth 26) and two lingual, each pair split mesio-distally along Y
    names = [n for n, k in zip(landmarks.names, landmarks.kinds) if k == "cusp"]
    assert names == ["cusp_B1", "cusp_B2", "cusp_L1", "cusp_L2"]
    assert np.all(cusps[:2, 0] > 0) and np.all(cusps[2:, 0] < 0)
    assert cusps[0, 1] > cusps[1, 1] and cusps[2, 1] > cusps[3, 1]
    # the central fossa lies below every tip, inside their outline; the fissure passes near it
    fossa = landmarks.points[landmarks.names.index("fossa_central")]
    assert fossa[2] < cusps[:, 2].min() - 1.0
    fissure = landmarks.points[landmarks.of_kind("fissure")]
    assert len(fissure) >= 10
    assert np.linalg.norm(fissure - fossa, axis=1).min() < 0.5
    # the weights carry the mean onto itself
    np.testing.assert_allclose(landmarks.carry(real.mean), landmarks.points, atol=1e-12)
