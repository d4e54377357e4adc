import numpy as np
import pytest
import trimesh
from scipy.spatial.transform import Rotation

from recon.align import align_template, render_silhouette, undistort_mask
from synth.core.camera import OV9734_K, Camera, paper_view
from synth.core.errors import InputError
from synth.core.transform import Similarity


def _perturbed_view(seed=0):
    T = paper_view(1)
    rng = np.random.default_rng(seed)
    return Similarity(1.0, Rotation.from_rotvec(rng.normal(0, 0.1, 3)).as_matrix() @ T[:3, :3],
                      T[:3, 3] + rng.normal(0, 1, 3))


def _procedural_template():
    from synth.teeth.procedural import procedural_crown

    mesh = procedural_crown(26, seed=0, resolution_mm=0.35).mesh
    return mesh


def test_silhouette_of_a_sphere_has_the_analytic_area():
    sphere = trimesh.creation.icosphere(subdivisions=4, radius=5.0)
    pose = Similarity(1.0, np.eye(3), np.array([0.0, 0.0, 40.0]))
    sil = render_silhouette(sphere.vertices, sphere.faces, OV9734_K, pose, (720, 1280))
    f = np.sqrt(OV9734_K[0, 0] * OV9734_K[1, 1])
    r_px = f * 5.0 / np.sqrt(40.0**2 - 5.0**2)  # the tangent cone's half-angle
    assert sil.sum() == pytest.approx(np.pi * r_px**2, rel=0.02)


def test_alignment_recovers_a_known_pose_of_a_procedural_crown():
    template = _procedural_template()
    true = _perturbed_view(0)
    mask = render_silhouette(template.vertices, template.faces, OV9734_K, true, (720, 1280))
    found = align_template(template, mask, OV9734_K)
    assert found.iou > 0.98
    error = np.linalg.norm(found.pose.apply(template.vertices) - true.apply(template.vertices), axis=1)
    assert error.mean() < 0.15
    assert Rotation.from_matrix(found.pose.rotation @ true.rotation.T).magnitude() < np.radians(2)


def test_alignment_recovers_a_known_pose_of_the_real_ssm_mean(sjtu_ssm_dir):
    from synth.teeth.ssm import load_real_ssm

    ssm = load_real_ssm(sjtu_ssm_dir, 26)
    template = trimesh.Trimesh(ssm.mean, ssm.faces, process=False)
    true = _perturbed_view(1)
    mask = render_silhouette(template.vertices, template.faces, OV9734_K, true, (720, 1280))
    found = align_template(template, mask, OV9734_K)
    error = np.linalg.norm(found.pose.apply(template.vertices) - true.apply(template.vertices), axis=1)
    assert found.iou > 0.99 and error.mean() < 0.15


def test_undistort_mask_inverts_the_lens_distortion():
    camera = Camera.ov9734(paper_view(1))
    sphere = trimesh.creation.icosphere(subdivisions=4, radius=4.0)
    sphere.apply_translation((14.0, -9.0, 0.0))
    pose = Similarity(1.0, camera.T_cam_world[:3, :3], camera.T_cam_world[:3, 3])
    pinhole = render_silhouette(sphere.vertices, sphere.faces, camera.K, pose, (720, 1280))
    # the distorted image of the same sphere: each distorted pixel looks along its undistorted ray
    v, u = np.mgrid[:720, :1280]
    rays = camera.undistort_pixels(np.c_[u.ravel(), v.ravel()])
    px = rays * [camera.K[0, 0], camera.K[1, 1]] + camera.K[:2, 2]
    xi, yi = np.round(px[:, 0]).astype(int), np.round(px[:, 1]).astype(int)
    ok = (xi >= 0) & (xi < 1280) & (yi >= 0) & (yi < 720)
    distorted = np.zeros(720 * 1280, bool)
    distorted[ok] = pinhole[yi[ok], xi[ok]]
    back = undistort_mask(distorted.reshape(720, 1280), camera)
    iou = (back & pinhole).sum() / (back | pinhole).sum()
    assert iou > 0.98
    assert (distorted.reshape(720, 1280) ^ pinhole).sum() > 0.05 * pinhole.sum()  # distortion matters


def test_alignment_errors():
    sphere = trimesh.creation.icosphere()
    with pytest.raises(InputError, match="alignment needs a visible tooth"):
        align_template(sphere, np.zeros((720, 1280), bool), OV9734_K)
    with pytest.raises(InputError, match="no faces"):
        align_template(trimesh.Trimesh(), np.ones((720, 1280), bool), OV9734_K)
    with pytest.raises(InputError, match="camera.json width/height"):
        undistort_mask(np.zeros((10, 10), bool), Camera.ov9734(np.eye(4)))


def test_mesial_quadrant_is_the_image_direction_of_the_mesial_axis_rounded():
    from recon.align import mesial_quadrant

    # mesial (+Y of the tooth) seen pointing right, rolled 30 degrees: still "right"
    for roll_deg, expected in ((0, (1, 0)), (30, (1, 0)), (80, (0, 1)), (-100, (0, -1)), (170, (-1, 0))):
        a = np.radians(roll_deg)
        R = np.array([[0, np.cos(a), 0], [0, np.sin(a), 0], [0, 0, 1.0]])
        R[:, 0] = np.cross(R[:, 1], [0, 0, 1.0])  # any completion: only the mesial column matters
        T = np.eye(4)
        T[:3, :3] = R
        assert np.allclose(mesial_quadrant(T), expected), roll_deg


def test_the_orientation_prior_keeps_a_molar_from_landing_a_half_turn_off(sjtu_ssm_dir):
    from recon.align import mesial_quadrant
    from synth.teeth.ssm import load_real_ssm

    ssm = load_real_ssm(sjtu_ssm_dir, 26)
    template = trimesh.Trimesh(ssm.mean, ssm.faces, process=False)
    true = _perturbed_view(2)
    # the truth's silhouette, with the template turned half a turn about its own axis: the same
    # outline up to the crown's asymmetry, so the IoU alone cannot tell the two apart
    mask = render_silhouette(template.vertices, template.faces, OV9734_K, true, (720, 1280))
    T = np.eye(4)
    T[:3, :3] = true.rotation
    found = align_template(template, mask, OV9734_K, mesial_prior=mesial_quadrant(T))
    assert Rotation.from_matrix(found.pose.rotation @ true.rotation.T).magnitude() < np.radians(10)
    half = Rotation.from_rotvec([0, 0, np.pi]).as_matrix()
    turned = Similarity(1.0, true.rotation @ half, true.translation)
    flipped_mask = render_silhouette(template.vertices, template.faces, OV9734_K, turned, (720, 1280))
    found = align_template(template, flipped_mask, OV9734_K, mesial_prior=mesial_quadrant(T))
    # the prior says mesial points the other way: the half-turned pose is not searched
    assert Rotation.from_matrix(found.pose.rotation @ turned.rotation.T).magnitude() > np.radians(90)


def test_spline_sampler_interpolates_and_reproduces_a_bilinear_function():
    from recon.align import bilinear, spline_sampler

    yy, xx = np.mgrid[0:40, 0:60].astype(float)
    image = 0.3 * xx - 0.2 * yy + 0.01 * xx * yy
    sample = spline_sampler(image)
    grid = np.c_[xx.ravel(), yy.ravel()]
    # away from the border (where the 'nearest' boundary's error has decayed below 1e-5)
    inner = (grid[:, 0] > 10) & (grid[:, 0] < 49) & (grid[:, 1] > 10) & (grid[:, 1] < 29)
    np.testing.assert_allclose(sample(grid[inner]), image.ravel()[inner], atol=1e-5)
    px = np.random.default_rng(0).uniform([10, 10], [49, 29], size=(200, 2))
    exact = 0.3 * px[:, 0] - 0.2 * px[:, 1] + 0.01 * px[:, 0] * px[:, 1]
    np.testing.assert_allclose(sample(px), exact, atol=1e-5)
    # on a rough map the spline's slope is continuous across a pixel edge, bilinear's is not
    rough = np.random.default_rng(1).normal(size=(20, 20))
    h = 1e-6
    left, right = np.array([[9.0 - h, 7.3], [9.0, 7.3]]), np.array([[9.0, 7.3], [9.0 + h, 7.3]])
    s = spline_sampler(rough)
    slope = [np.diff(s(p))[0] / h for p in (left, right)]
    assert abs(slope[0] - slope[1]) < 1e-3
    linear = [np.diff(bilinear(rough, p))[0] / h for p in (left, right)]
    assert abs(linear[0] - linear[1]) > 1e-2


def test_the_shape_fit_lands_in_the_same_place_from_starts_1e9_rad_apart(sjtu_ssm_dir):
    from recon.reconstruction import _fit_shape
    from recon.ssm.model import ssm_from_real

    ssm = ssm_from_real(sjtu_ssm_dir, 26)
    true_b = np.zeros(ssm.n_modes)
    true_b[:3] = [1.0, -0.8, 0.5] * np.sqrt(ssm.variances[:3])
    true = _perturbed_view(2)
    mask = render_silhouette(ssm.shape(true_b), ssm.faces, OV9734_K, true, (720, 1280))
    start = true.perturbed(np.r_[0.03, -0.02, 0.02, 0.3, -0.2, 0.5, 0.02])
    fits = [_fit_shape(ssm, start.perturbed(np.r_[eps, -eps, eps, 0, 0, 0, 0]), mask, OV9734_K, n_modes=10,
                       lambda2=0.08, robust_px=2.0) for eps in (0.0, 1e-9)]
    (pose_a, b_a), (pose_b, b_b) = fits
    moved = pose_a.apply(ssm.shape(b_a)) - pose_b.apply(ssm.shape(b_b))
    assert np.abs(moved).max() < 0.01


def test_alignments_are_memoized_by_every_input(monkeypatch):
    import recon.align as align_module

    calls = []

    def fake(template, mask, K, **options):
        calls.append(options)
        return [align_module.TemplateAlignment(Similarity(1.0 + len(calls), np.eye(3), np.zeros(3)),
                                               0.9, 0.8, 1.0, 10, [0.8, 0.9])]

    monkeypatch.setattr(align_module, "_align", fake)
    monkeypatch.setattr(align_module, "_MEMO", align_module.Memo(align_module.MEMO_SIZE))
    sphere = trimesh.creation.icosphere(subdivisions=2, radius=5.0)
    mask = np.zeros((72, 128), bool)
    mask[20:50, 30:80] = True
    first = align_template(sphere, mask, OV9734_K)
    again = align_template(sphere, mask.astype(np.uint8), OV9734_K)    # the same mask, another dtype
    assert len(calls) == 1 and again.pose.scale == first.pose.scale == 2.0
    again.history.append(0.0)
    again.pose.rotation[0, 0] = 5.0                     # a caller's change stays its own
    third = align_template(sphere, mask, OV9734_K)
    assert third.history == [0.8, 0.9] and third.pose.rotation[0, 0] == 1.0 and len(calls) == 1

    moved = mask.copy()
    moved[20, 29] = True
    other_k = OV9734_K.copy()
    other_k[0, 2] += 0.5
    other_mesh = trimesh.Trimesh(sphere.vertices * 1.001, sphere.faces, process=False)
    variants = [dict(mask=moved), dict(K=other_k), dict(template=other_mesh),
                dict(options=dict(mesial_prior=np.array([0.0, 1.0]))),
                dict(options=dict(mesial_prior=np.array([1.0, 0.0]))),
                dict(options=dict(roll_step_deg=10.0))]
    for n, variant in enumerate(variants, start=2):
        align_template(variant.get("template", sphere), variant.get("mask", mask), variant.get("K", OV9734_K),
                       **variant.get("options", {}))
        assert len(calls) == n, variant
    assert calls[-1]["roll_step_deg"] == 10.0

    for n in range(align_module.MEMO_SIZE):             # the oldest entries leave the memo
        small = np.zeros((72, 128), bool)
        small[10:30 + n, 10:30] = True
        align_template(sphere, small, OV9734_K)
    before = len(calls)
    align_template(sphere, mask, OV9734_K)
    assert len(calls) == before + 1


def test_a_memoized_alignment_is_the_search_s_own_answer():
    import recon.align as align_module

    template = _procedural_template()
    mask = render_silhouette(template.vertices, template.faces, OV9734_K, _perturbed_view(2), (720, 1280))
    direct = align_module._align(template, mask, OV9734_K, max_tilt_deg=60.0, tilt_step_deg=15.0,
                                 roll_step_deg=15.0, raster_scale=0.25, n_refine=4, scale_prior_sigma=0.05,
                                 rounds=3, grid_faces=1500, mesial_prior=None, prior_window_deg=90.0)[0]
    first, second = align_template(template, mask, OV9734_K), align_template(template, mask, OV9734_K)
    for found in (first, second):
        assert found.pose.scale == direct.pose.scale and found.iou == direct.iou
        np.testing.assert_array_equal(found.pose.rotation, direct.pose.rotation)
        np.testing.assert_array_equal(found.pose.translation, direct.pose.translation)


def test_silhouette_fits_are_memoized_by_every_input(monkeypatch):
    import recon.reconstruction as reconstruction
    from recon.memo import Memo
    from recon.ssm.model import SSM

    calls = []

    def fake(ssm, pose, mask, K, **options):
        calls.append(options)
        n = len(calls)
        return Similarity(1.0 + n, np.eye(3), np.zeros(3)), np.full(options["n_modes"], float(n))

    monkeypatch.setattr(reconstruction, "_fit_shape_once", fake)
    monkeypatch.setattr(reconstruction, "_FIT_MEMO", Memo(reconstruction.FIT_MEMO_SIZE))
    sphere = trimesh.creation.icosphere(subdivisions=1, radius=5.0)
    n = len(sphere.vertices)
    modes = np.linalg.qr(np.random.default_rng(0).normal(size=(3 * n, 4)))[0]
    ones = np.ones(n)
    ssm = SSM(26, np.asarray(sphere.vertices), modes, np.array([4.0, 3.0, 2.0, 1.0]),
              np.asarray(sphere.faces), ones, ones, ones, 0.0, 10.0)
    mask = np.zeros((72, 128), bool)
    mask[20:50, 30:80] = True
    pose = Similarity(1.0, np.eye(3), np.array([0.0, 0.0, 40.0]))

    def fit(**changes):
        args = dict(ssm=ssm, pose=pose, mask=mask, K=OV9734_K, n_modes=3, lambda2=0.08)
        args.update(changes)
        return reconstruction._fit_shape(args.pop("ssm"), args.pop("pose"), args.pop("mask"), args.pop("K"),
                                         **args)

    first_pose, first_b = fit()
    first_b[0] = 99.0                                      # a caller's change stays its own
    again_pose, again_b = fit()
    assert len(calls) == 1 and again_b[0] == 1.0 and again_pose.scale == 2.0
    unused = modes.copy()                                  # a mode beyond the fitted ones: the same fit
    unused[:, 3] *= -1
    fit(ssm=SSM(26, ssm.mean, unused, ssm.variances, ssm.faces, ones, ones, ones, 0.0, 10.0))
    assert len(calls) == 1
    moved = mask.copy()
    moved[20, 29] = True
    other_modes = modes.copy()
    other_modes[0, 2] += 1e-3
    variants = [dict(mask=moved), dict(pose=Similarity(1.0, np.eye(3), np.array([0.0, 0.0, 40.5]))),
                dict(n_modes=4), dict(lambda2=1.0), dict(sampler="bilinear"), dict(robust_px=2.0),
                dict(scale=1.0), dict(depth_mm=39.0),
                dict(ssm=SSM(26, ssm.mean, other_modes, ssm.variances, ssm.faces, ones, ones, ones, 0.0,
                             10.0))]
    for count, variant in enumerate(variants, start=2):
        fit(**variant)
        assert len(calls) == count, variant


def test_clear_memos_empties_every_memo():
    import recon.align as align_module
    import recon.reconstruction as reconstruction
    from recon.memo import Memo, clear_memos

    mine = Memo(2)
    mine.put("a", 1)
    align_module._MEMO.put("x", object())
    reconstruction._FIT_MEMO.put("y", object())
    clear_memos()
    assert len(mine) == len(align_module._MEMO) == len(reconstruction._FIT_MEMO) == 0
    assert mine.get("a") is None


def test_a_memo_shared_between_threads_keeps_its_size_and_raises_nothing():
    from concurrent.futures import ThreadPoolExecutor

    from recon.memo import Memo

    memo = Memo(3)

    def hammer(seed):
        rng = np.random.default_rng(seed)
        for _ in range(3000):
            key = str(rng.integers(6))
            if memo.get(key) is None:
                memo.put(key, int(key))
            assert len(memo) <= 3
        return True

    with ThreadPoolExecutor(4) as pool:
        assert all(pool.map(hammer, range(4)))
    assert len(memo) == 3 and all(memo.get(k) in (None, int(k)) for k in "012345")


def test_the_candidates_start_with_the_alignment_and_are_its_other_polished_poses():
    from recon.align import align_candidates

    template = _procedural_template()
    mask = render_silhouette(template.vertices, template.faces, OV9734_K, _perturbed_view(3), (720, 1280))
    best = align_template(template, mask, OV9734_K)
    candidates = align_candidates(template, mask, OV9734_K, n_refine=4)
    assert len(candidates) == 4
    np.testing.assert_array_equal(candidates[0].pose.rotation, best.pose.rotation)
    assert candidates[0].iou == best.iou == max(c.iou for c in candidates)
    # other poses, each polished to a silhouette close to the mask's
    angles = [Rotation.from_matrix(c.pose.rotation @ best.pose.rotation.T).magnitude()
              for c in candidates[1:]]
    assert max(angles) > np.radians(2) and all(c.iou > 0.8 for c in candidates)
    # a caller's change stays its own
    candidates[0].pose.rotation[:] = 0
    assert np.abs(align_candidates(template, mask, OV9734_K, n_refine=4)[0].pose.rotation).sum() > 0
    with pytest.raises(InputError, match="unknown option"):
        align_candidates(template, mask, OV9734_K, tilt_deg=5)
