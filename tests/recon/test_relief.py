"""Tests of recon.relief: the differentiable shading render and the relief it refines."""

import json

import numpy as np
import pytest
import trimesh

import recon.relief as relief_mod
from recon.method_registry import SampleInputs
from recon.methods import get_method
from recon.relief import POSE_REFIT_FROM, SIGMA_RELIEF_REF_MM, SIGMA_RELIEF_SLOPE, SIGMA_SCALE, ShadingRelief
from recon.shading import ShadingTarget
from synth.core.color import srgb_encode
from synth.core.errors import InputError
from tests.recon.test_learned_prior import _prior, _sample_folder, toy_ssm  # noqa: F401  (fixture)

# an off-grid principal point: no pixel ray runs exactly along the icosphere's edges in x = 0 or y = 0,
# through which a ray cast can slip to the far side
K = np.array([[600.0, 0.0, 100.37], [0.0, 600.0, 99.71], [0.0, 0.0, 1.0]])
LED = (3.0, 0.0, 0.0)


def _sphere(bump_mm: float = 0.0) -> trimesh.Trimesh:
    """A 3 mm sphere 15 mm in front of the camera, with a Gaussian bump (sigma 0.8 mm, along the
    normals) on the side facing the camera, centred 1 mm right of the axis."""
    sphere = trimesh.creation.icosphere(4, radius=3.0)
    v = np.asarray(sphere.vertices)
    n = v / np.linalg.norm(v, axis=1, keepdims=True)
    front = np.array([1.0, 0.0, -np.sqrt(8.0)])                # on the sphere: |front| = 3
    bump = bump_mm * np.exp(-np.sum((v - front) ** 2, axis=1) / (2 * 0.8 ** 2))
    return trimesh.Trimesh(v + n * bump[:, None] + [0.0, 0.0, 15.0], sphere.faces, process=False)


def _image_of(mesh: trimesh.Trimesh) -> tuple[np.ndarray, np.ndarray]:
    """(image, mask) of the mesh under recon.shading's own model (no vignetting), 200 x 200."""
    grey = np.full((200, 200, 3), 128, np.uint8)
    everything = ShadingTarget(grey, np.ones((200, 200), bool), K, led_mm=LED,
                               vignetting=0.0, step=1, erode_px=0, exclude_brightest=0.0)
    shading, hit = everything.render(mesh.vertices, mesh.faces)
    linear = 0.6 * shading.reshape(200, 200) / shading.max()
    image = np.round(255 * srgb_encode(linear)).astype(np.uint8)
    return np.repeat(image[..., None], 3, axis=2), hit.reshape(200, 200)


def _target(mesh: trimesh.Trimesh) -> ShadingTarget:
    image, mask = _image_of(mesh)
    return ShadingTarget(image, mask, K, led_mm=LED, vignetting=0.0, step=1, erode_px=3,
                         exclude_brightest=0.0)


def test_the_energy_gradient_is_the_finite_difference_of_the_energy():
    sphere = _sphere()
    model = ShadingRelief(sphere.vertices, sphere.faces, _target(_sphere(0.2)))
    rng = np.random.default_rng(0)
    h0 = 0.02 * rng.standard_normal(len(sphere.vertices))
    _, gradient = model.shading_energy(h0)
    v = np.asarray(sphere.vertices)
    for _ in range(3):
        centre = v[np.argmin(v[:, 2])] + rng.normal(size=3)
        delta = np.exp(-np.sum((v - centre) ** 2, axis=1) / 2.0)
        eps = 1e-3
        fd = (model.shading_energy(h0 + eps * delta, gradient=False)[0]
              - model.shading_energy(h0 - eps * delta, gradient=False)[0]) / (2 * eps)
        assert gradient @ delta == pytest.approx(fd, rel=0.03, abs=1e-6)


def test_the_render_is_mitsuba_s_own_ray_cast_and_holds_the_faces_between_intersections():
    import drjit as dr
    import mitsuba as mi

    sphere = _sphere()
    model = ShadingRelief(sphere.vertices, sphere.faces, _target(_sphere(0.2)))
    h = 0.05 * np.sin(3.0 * np.asarray(sphere.vertices)[:, 0])
    mine = model.render(h)[0]
    # Mitsuba's own ray cast of the same displaced surface, its shading normal at the hit
    shape = mi.Mesh("sphere", len(sphere.vertices), len(sphere.faces), has_vertex_normals=True)
    params = mi.traverse(shape)
    moved = model.v0 + model.n0 * h[:, None]
    params["vertex_positions"] = mi.Float(moved.astype(np.float32).ravel())
    params["faces"] = mi.UInt32(np.asarray(sphere.faces, dtype=np.uint32).ravel())
    params.update()
    rays, _, _, led = model._views[0]
    hit = mi.load_dict({"type": "scene", "sphere": shape}).ray_intersect(rays)
    to_led = led - hit.p
    r2 = dr.squared_norm(to_led)
    theirs = np.asarray(dr.select(hit.is_valid(), dr.maximum(dr.dot(hit.sh_frame.n, to_led), 0.0)
                                  / (dr.sqrt(r2) * r2), 0.0))
    assert (theirs > 0).sum() > 30000
    np.testing.assert_allclose(mine, theirs, rtol=0, atol=1e-5 * theirs.max())
    # between intersections the faces are held: the energy is then smooth in h, and its
    # finite difference matches the gradient closely
    _, gradient = model.shading_energy(h)
    v = np.asarray(sphere.vertices)
    delta = np.exp(-np.sum((v - v[np.argmin(v[:, 2])]) ** 2, axis=1) / 2.0)
    eps = 3e-3
    plus = model.shading_energy(h + eps * delta, gradient=False, intersect=False)[0]
    minus = model.shading_energy(h - eps * delta, gradient=False, intersect=False)[0]
    assert gradient @ delta == pytest.approx((plus - minus) / (2 * eps), rel=2e-3)


def test_refine_recovers_a_bump_the_outline_cannot_see():
    truth, start = _sphere(0.25), _sphere(0.0)
    model = ShadingRelief(start.vertices, start.faces, _target(truth))
    result = model.refine(iterations=150)
    assert result.energy_end < 0.2 * result.energy_start
    v = np.asarray(start.vertices)
    seen = v[:, 2] < 15.0 - 1.5                        # the cap the camera sees well
    bump = np.linalg.norm(np.asarray(truth.vertices) - v, axis=1)
    h = result.displacement_mm
    assert np.corrcoef(h[seen], bump[seen])[0, 1] > 0.9
    # up to a uniform offset along the normals (a slightly larger sphere shades alike once the
    # brightness is fitted): the error left is under 40% of the bump's RMS
    error = h[seen] - bump[seen]
    assert np.std(error) < 0.4 * np.sqrt(np.mean(bump[seen] ** 2))
    assert np.abs(h).max() <= 0.3 + 1e-12                               # the default bound
    # the same from run to run (one Dr.Jit thread: the float additions always in one order)
    again = model.refine(iterations=150)
    np.testing.assert_array_equal(again.vertices, result.vertices)
    # the truth itself is a fixed point: nothing to explain, nothing moves far
    still = ShadingRelief(truth.vertices, truth.faces, _target(truth)).refine(iterations=50)
    assert np.abs(still.displacement_mm[seen]).mean() < 0.02


def test_a_second_view_is_carried_into_the_first_camera_s_frame():
    # view 2: the camera turned 10 degrees about the sphere's centre; its term, computed with the
    # surface moved into its own frame, is what the two-view model adds to the first view's
    from scipy.spatial.transform import Rotation

    truth, start = _sphere(0.25), _sphere(0.0)
    centre = np.array([0.0, 0.0, 15.0])
    turn = Rotation.from_rotvec(np.radians(10.0) * np.array([0.0, 1.0, 0.0])).as_matrix()
    motion = np.eye(4)
    motion[:3, :3] = turn
    motion[:3, 3] = centre - turn @ centre
    moved = lambda m: trimesh.Trimesh(m.vertices @ turn.T + motion[:3, 3], m.faces, process=False)  # noqa: E731
    first, second = _target(truth), _target(moved(truth))
    both = ShadingRelief(start.vertices, start.faces, first, others=[(second, motion)])
    alone = ShadingRelief(start.vertices, start.faces, first)
    other = ShadingRelief(moved(start).vertices, start.faces, second)
    h = 0.05 * np.sin(np.asarray(start.vertices)[:, 0])
    e_both, g_both = both.shading_energy(h)
    e_alone, g_alone = alone.shading_energy(h)
    e_other, g_other = other.shading_energy(h)          # the same h: normals turn with the surface
    assert e_both == pytest.approx((e_alone + e_other) / 2, rel=1e-3)
    np.testing.assert_allclose(g_both, (g_alone + g_other) / 2, atol=1e-3 * np.abs(g_alone).max())
    # and both views together recover the bump
    result = both.refine(iterations=150)
    v = np.asarray(start.vertices)
    seen = v[:, 2] < 15.0 - 1.5
    bump = np.linalg.norm(np.asarray(truth.vertices) - v, axis=1)
    assert np.corrcoef(result.displacement_mm[seen], bump[seen])[0, 1] > 0.9


def test_bad_settings_and_a_variant_without_derivatives_are_refused(monkeypatch):
    sphere = _sphere()
    model = ShadingRelief(sphere.vertices, sphere.faces, _target(sphere))
    for bad in ({"smooth": -1.0}, {"h_max_mm": 0.0}, {"iterations": 0}, {"iterations": 2.5},
                {"step_mm": True}):
        with pytest.raises(InputError, match="relief"):
            model.refine(**bad)
    monkeypatch.setattr(relief_mod, "choose_variant", lambda variant: "scalar_rgb")
    with pytest.raises(InputError, match="libllvm19"):
        ShadingRelief(sphere.vertices, sphere.faces, _target(sphere))


def _check_refined(base: str, refined: str, result, folder) -> dict:
    """The refined PLY is the base's surface displaced along its normals by at most the default bound,
    its sigma the base's times SIGMA_SCALE and the relief's factor, its shading energy lowered; returns
    the info's relief."""
    before = trimesh.load(folder / f"{base}.ply", process=False)
    after = trimesh.load(folder / f"{refined}.ply", process=False)
    assert np.array_equal(before.faces, after.faces)
    step = np.asarray(after.vertices) - np.asarray(before.vertices)
    moved = np.linalg.norm(step, axis=1)
    assert 0 < moved.max() <= 0.3 + 1e-5
    # along the base's own normals: the refinement started from the base's surface
    across = np.linalg.norm(np.cross(step, np.asarray(before.vertex_normals)), axis=1)
    assert across.max() <= 1e-4 + 1e-3 * moved.max()
    # the sigma follows the relief: SIGMA_SCALE times exp(slope (r - r0)), r the RMS of the displacement
    # the meshes show
    rms = float(np.sqrt(np.mean(moved ** 2)))
    factor = np.exp(SIGMA_RELIEF_SLOPE * (rms - SIGMA_RELIEF_REF_MM))
    assert result.info["sigma_relief_factor"] == pytest.approx(factor, rel=1e-4)
    np.testing.assert_allclose(np.load(folder / f"{refined}.sigma.npy"),
                               SIGMA_SCALE * factor * np.load(folder / f"{base}.sigma.npy"), rtol=1e-4)
    assert result.info["sigma_scale"] == pytest.approx(SIGMA_SCALE * factor, rel=1e-4)
    relief = result.info["relief"]
    assert relief["energy_end"] < relief["energy_start"]
    return relief


def test_shading_relief_refines_shading_pose_s_surface(toy_ssm, tmp_path):  # noqa: F811
    _sample_folder(toy_ssm, tmp_path)
    _prior(toy_ssm).save(tmp_path / "prior.json")
    options = {"ssm": str(tmp_path / "ssm.npz"), "prior": str(tmp_path / "prior.json"),
               "segmenter": "oracle", "subdivide": 1, "inject": False, "candidates": 3}
    inputs = SampleInputs.from_folder(tmp_path / "in", tooth=26)
    # shading-relief's start is shading-pose's refit from the chosen candidate (POSE_REFIT_FROM)
    assert POSE_REFIT_FROM == "alignment"
    base = get_method("shading-pose")(inputs, tmp_path / "sp.ply",
                                      options={**options, "refit_from": POSE_REFIT_FROM})
    method = get_method("shading-relief")
    method.check_options({**options, "relief_iterations": 20}, tooth=26)
    # the relief alone (the default also turns the start by the shading's tilt: the test below)
    options = {**options, "tilt_gain": 0.0}
    result = method(inputs, tmp_path / "sr.ply", options={**options, "relief_iterations": 20})
    # the same surface, displaced along its normals by at most the bound; shading-pose's sigma, scaled
    assert _check_refined("sp", "sr", result, tmp_path)["iterations"] == 20
    sr = trimesh.load(tmp_path / "sr.ply", process=False)
    assert result.info["shading_chosen"] == base.info["shading_chosen"] and "relief" in result.timings
    # the command line runs the same reconstruction
    from synth.cli import main

    cli_out = tmp_path / "cli.ply"
    assert main(["reconstruct", str(tmp_path / "in"), "--ssm", options["ssm"], "--out", str(cli_out),
                 "--method", "shading-relief", "--segmenter", "oracle", "--set", f"prior={options['prior']}",
                 "--set", "subdivide=1", "--set", "inject=false", "--set", "candidates=3",
                 "--set", "relief_iterations=20", "--set", "tilt_gain=0"]) == 0
    assert np.allclose(trimesh.load(cli_out, process=False).vertices, sr.vertices, atol=1e-5)
    assert json.loads(cli_out.with_suffix(".json").read_text())["relief"]["iterations"] == 20
    with pytest.raises(InputError, match="relief_iterations"):
        method.check_options({**options, "relief_iterations": 0}, tooth=26)
    with pytest.raises(InputError, match="refit"):
        method.check_options({**options, "refit": "all"}, tooth=26)


def _two_views(ssm, folder):
    """The toy SSM's mean seen in the paper's views 1 and 2, staged as a sample with its other view;
    the SSM and a toy prior saved beside it. Returns (samples by view, inputs, options)."""
    from recon.ssm.model import save_ssm
    from synth.core.camera import Camera, paper_view
    from tests.recon.test_reconstruction import _sample
    from tests.recon.test_two_view import _write

    samples = {v: _sample(ssm, camera=Camera.ov9734(paper_view(v))) for v in (1, 2)}
    _write(folder / "in1", *samples[1][:3])
    _write(folder / "in1" / "views" / "2", *samples[2][:3])
    save_ssm(ssm, folder / "ssm.npz")
    _prior(ssm).save(folder / "prior.json")
    options = {"ssm": str(folder / "ssm.npz"), "prior": str(folder / "prior.json"), "segmenter": "oracle",
               "subdivide": 1, "inject": False}
    return samples, SampleInputs.from_folder(folder / "in1", tooth=26, view=1), options


@pytest.mark.slow
def test_two_view_relief_refines_two_view_s_surface_with_both_views(toy_ssm, tmp_path):  # noqa: F811
    _, inputs, options = _two_views(toy_ssm, tmp_path)
    get_method("two-view")(inputs, tmp_path / "tv.ply", options=options)
    method = get_method("two-view-relief")
    assert method.sibling_views
    # the relief alone (the default also turns the start by the shading's tilt: the test below)
    options = {**options, "tilt_gain": 0.0}
    method.check_options({**options, "relief_iterations": 20}, tooth=26)
    result = method(inputs, tmp_path / "tvr.ply", options={**options, "relief_iterations": 20})
    assert _check_refined("tv", "tvr", result, tmp_path)["views"] == 2
    alone = SampleInputs.from_folder(tmp_path / "in1" / "views" / "2", tooth=26, view=2)
    with pytest.raises(InputError, match="another view"):
        method(alone, tmp_path / "x.ply", options=options)


@pytest.mark.slow
def test_two_view_relief_from_shading_pose_scores_every_view_s_shading(toy_ssm, tmp_path,  # noqa: F811
                                                                       monkeypatch):
    import cv2

    import recon.learned_prior as learned_prior_mod
    from recon.align import undistort_mask
    from recon.shading import shading_energies
    from synth.core.transform import Similarity

    samples, inputs, options = _two_views(toy_ssm, tmp_path)
    # the relief alone (the default also turns the start by the shading's tilt, as shading-relief's)
    options = {**options, "candidates": 3, "relief_iterations": 20, "base": "shading-pose", "tilt_gain": 0.0}
    found = []
    real = learned_prior_mod.align_candidates
    monkeypatch.setattr(learned_prior_mod, "align_candidates",
                        lambda *a, **k: found.append(real(*a, **k)) or found[-1])
    method = get_method("two-view-relief")
    method.check_options(options, tooth=26)
    result = method(inputs, tmp_path / "all.ply", options=options)
    # every candidate scored in both views: view 2 sees it through the cameras' motion, M o P
    image2, mask2, camera2, true2 = samples[2]
    camera1, true1 = samples[1][2], samples[1][3]
    motion = camera2.T_cam_world @ np.linalg.inv(camera1.T_cam_world)
    rigid = Similarity(1.0, motion[:3, :3], motion[:3, 3])
    assert np.allclose(rigid.compose(true1).matrix, true2.matrix, atol=1e-9)
    target2 = ShadingTarget(cv2.undistort(image2, camera2.K, camera2.dist), undistort_mask(mask2, camera2),
                            camera2.K)
    expected = shading_energies(target2, toy_ssm, [rigid.compose(c.pose) for c in found[0]])
    first, second = (np.asarray(e) for e in result.info["shading_energies_views"])
    np.testing.assert_allclose(second, expected, rtol=1e-9)
    np.testing.assert_allclose(result.info["shading_energies"], (first + second) / 2, rtol=1e-12)
    assert result.info["shading_chosen"] == int(np.argmin(first + second))
    assert result.info["base"] == "shading-pose" and result.info["relief"]["views"] == 2
    # the start is shading-pose's own surface at the candidate both views chose, its sigma scaled
    # (a prior file: SIGMA_SCALE); the relief moved it along its normals and lowered the energy
    monkeypatch.setattr(learned_prior_mod, "align_candidates",
                        lambda *a, **k: [real(*a, **k)[result.info["shading_chosen"]]])
    relief_only = ("relief_iterations", "base", "tilt_gain")
    get_method("shading-pose")(inputs, tmp_path / "sp.ply",
                               options={**{k: v for k, v in options.items() if k not in relief_only},
                                        "refit_from": POSE_REFIT_FROM})
    assert _check_refined("sp", "all", result, tmp_path)["iterations"] == 20
    # options of the other base, or of none, are named
    for bad, match in (({"base": "joint"}, "base"), ({"shape": "average"}, "shape"),
                       ({"poses": "free"}, "poses")):
        with pytest.raises(InputError, match=match):
            method.check_options({**options, **bad}, tooth=26)
    with pytest.raises(InputError, match="candidates"):             # shading-pose's, not two-view's
        method.check_options({**options, "base": "two-view"}, tooth=26)


@pytest.mark.slow
def test_reconstruct_runs_two_view_relief_on_the_other_view_s_folder(toy_ssm, tmp_path,  # noqa: F811
                                                                    capsys):
    import shutil

    from synth.cli import main

    _, inputs, options = _two_views(toy_ssm, tmp_path)
    options = {**options, "relief_iterations": 10}
    get_method("two-view-relief")(inputs, tmp_path / "method.ply", options=options)
    expected = trimesh.load(tmp_path / "method.ply", process=False).vertices
    shutil.copytree(tmp_path / "in1" / "views" / "2", tmp_path / "view2")
    shutil.copytree(tmp_path / "in1", tmp_path / "alone", ignore=shutil.ignore_patterns("views"))
    common = ["--ssm", options["ssm"], "--tooth", "26", "--method", "two-view-relief",
              "--segmenter", "oracle", "--set", f"prior={options['prior']}", "--set", "subdivide=1",
              "--set", "inject=false", "--set", "relief_iterations=10"]
    # the other view from --other-view, or from the sample's own views/<view>/ as a suite stages it
    alone = tmp_path / "alone"
    for name, args in (("given", [str(alone), "--other-view", str(tmp_path / "view2")]),
                       ("staged", [str(tmp_path / "in1")]),
                       ("files", ["--image", str(alone / "image.png"), "--camera", str(alone / "camera.json"),
                                  "--mask", str(alone / "mask.png"),
                                  "--other-view", str(tmp_path / "view2")])):
        out = tmp_path / f"{name}.ply"
        assert main(["reconstruct", *args, "--out", str(out), *common]) == 0
        np.testing.assert_allclose(trimesh.load(out, process=False).vertices, expected, atol=1e-5)
        assert out.with_suffix(".sigma.npy").is_file()
        info = json.loads(out.with_suffix(".json").read_text())
        assert info["relief"]["views"] == 2 and info["method"] == "two-view-relief"
    (tmp_path / "view2" / "mask.png").unlink()
    for args, match in (([str(tmp_path / "alone")], "needs the same tooth seen from another"),
                        ([str(tmp_path / "alone"), "--other-view", str(tmp_path / "view2")],
                         "view2/mask.png: missing"),
                        ([str(tmp_path / "in1"), "--prompt", "640,360"], "--prompt is for one image"),
                        (["--image", str(alone / "image.png"), "--camera", str(alone / "camera.json"),
                          "--other-view", str(tmp_path / "in1" / "views" / "2")], "give --mask")):
        capsys.readouterr()
        assert main(["reconstruct", *args, "--out", str(tmp_path / "x.ply"), *common]) == 2
        assert match in capsys.readouterr().err
    assert not (tmp_path / "x.ply").exists()


def test_tilt_gain_turns_shading_pose_s_start_by_the_shading_s_tilt(toy_ssm, tmp_path):  # noqa: F811
    from recon.shading import tilt
    from recon.two_view import _angle_deg

    _sample_folder(toy_ssm, tmp_path)
    _prior(toy_ssm).save(tmp_path / "prior.json")
    options = {"ssm": str(tmp_path / "ssm.npz"), "prior": str(tmp_path / "prior.json"),
               "segmenter": "oracle", "subdivide": 1, "inject": False, "candidates": 3,
               "relief_iterations": 2}
    inputs = SampleInputs.from_folder(tmp_path / "in", tooth=26)
    method = get_method("shading-relief")
    plain = method(inputs, tmp_path / "plain.ply", options={**options, "tilt_gain": 0.0})
    turned = method(inputs, tmp_path / "turned.ply", options=options)         # the default's turn
    assert "tilt" not in plain.info and relief_mod.TILT_GAIN == 0.5
    t = turned.info["tilt"]
    assert t["gain"] == 0.5 and t["step_deg"] == 4.0 and "tilt" in turned.timings
    # the start turned about the camera's x and y axes by half the estimate: the pose composed with it
    rotation = tilt(0.5 * t["estimate_x_deg"], 0.5 * t["estimate_y_deg"])
    assert t["applied_deg"] == pytest.approx(_angle_deg(rotation), abs=1e-9)
    before, after = (np.asarray(r.info["pose"])[:3, :3] for r in (plain, turned))
    np.testing.assert_allclose(after, rotation @ before, atol=1e-9)
    assert turned.info["shading_chosen"] == plain.info["shading_chosen"]
    for bad in (-0.1, 1.5, "half", True):
        with pytest.raises(InputError, match="tilt_gain"):
            method.check_options({**options, "tilt_gain": bad}, tooth=26)
    with pytest.raises(InputError, match="tilt_gain"):
        get_method("two-view-relief").check_options({**options, "tilt_gain": 2.0}, tooth=26)
    for bad in ("both", 2, None):
        with pytest.raises(InputError, match="tilt_views"):
            get_method("two-view-relief").check_options({**options, "tilt_views": bad}, tooth=26)
    # one view: "all" is the primary alone
    alone = method(inputs, tmp_path / "alone.ply", options={**options, "tilt_gain": 0.5, "tilt_views": "all"})
    assert alone.info["tilt"] == t and t["views"] == 1


@pytest.mark.slow
def test_tilt_gain_turns_two_view_s_surface_and_the_other_view_s_pose_with_it(toy_ssm, tmp_path,  # noqa: F811
                                                                          monkeypatch):
    from recon.relief import TWO_VIEW_TILT_GAIN
    from recon.shading import tilt

    _, inputs, options = _two_views(toy_ssm, tmp_path)
    options = {**options, "relief_iterations": 2}
    method = get_method("two-view-relief")
    method.check_options({**options, "tilt_gain": 0.0}, tooth=26)
    plain = method(inputs, tmp_path / "plain.ply", options={**options, "tilt_gain": 0.0})
    turned = method(inputs, tmp_path / "turned.ply", options=options)      # the default's turn
    assert "tilt" not in plain.info and TWO_VIEW_TILT_GAIN == 0.5
    t = turned.info["tilt"]
    assert t["gain"] == TWO_VIEW_TILT_GAIN
    rotation = tilt(0.5 * t["estimate_x_deg"], 0.5 * t["estimate_y_deg"])
    before, after = (np.asarray(r.info["pose"]) for r in (plain, turned))
    np.testing.assert_allclose(after[:3, :3], rotation @ before[:3, :3], atol=1e-9)
    # the other view's pose keeps its motion from the primary's: it turned with the surface
    other_before, other_after = (np.asarray(r.info["other_poses"][0]) for r in (plain, turned))
    np.testing.assert_allclose(other_after @ np.linalg.inv(after), other_before @ np.linalg.inv(before),
                               atol=1e-9)
    assert turned.info["relief"]["views"] == 2 and t["views"] == 1
    # the estimate from both views' shading: it reads the other view through the joint fit's motion
    # between the cameras, and the turn is its half, composed as before
    calls = []

    def spy(*args, **kwargs):
        calls.append(kwargs.get("others", ()))
        return estimate(*args, **kwargs)

    estimate = relief_mod.shading_tilt_estimate
    monkeypatch.setattr(relief_mod, "shading_tilt_estimate", spy)
    both = method(inputs, tmp_path / "both.ply", options={**options, "tilt_views": "all"})
    b = both.info["tilt"]
    assert b["views"] == 2 and len(calls) == 1 and len(calls[0]) == 1
    view_target, motion = calls[0][0]
    assert isinstance(view_target, ShadingTarget)
    np.testing.assert_allclose(motion, other_before @ np.linalg.inv(before), atol=1e-9)
    np.testing.assert_allclose(np.asarray(both.info["pose"])[:3, :3],
                               tilt(0.5 * b["estimate_x_deg"], 0.5 * b["estimate_y_deg"]) @ before[:3, :3],
                               atol=1e-9)
