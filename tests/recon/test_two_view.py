"""two-view: the relative camera motion, the joint fit of several outlines, and the method's frame."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh
from scipy.spatial.transform import Rotation

from recon.align import render_silhouette
from recon.method_registry import SampleInputs
from recon.methods import get_method
from recon.ssm.model import SSM, save_ssm, stability
from recon.two_view import TwoViewMethod, ViewFit, fit_views, relative_motion
from synth.core.camera import Camera, paper_view, view2_rotation
from synth.core.dataset import encode
from synth.core.errors import InputError
from synth.core.transform import Similarity
from synth.teeth.procedural import procedural_crown
from tests.recon.test_learned_prior import _prior
from tests.recon.test_reconstruction import _sample


@pytest.fixture(scope="module")
def toy_ssm():
    """A two-mode SSM on a coarse procedural 26: mode 0 widens it buccolingually, mode 1 raises its
    middle (as tests/recon/test_learned_prior.py's)."""
    mesh = procedural_crown(26, seed=0, resolution_mm=0.35).mesh
    v = np.asarray(mesh.vertices)
    centre = v.mean(axis=0)
    m0 = (v - centre) * np.array([1.0, 0.0, 0.0])
    m1 = np.zeros_like(v)
    m1[:, 2] = np.exp(-((v[:, 0] - centre[0]) ** 2 + (v[:, 1] - centre[1]) ** 2) / 4.0)
    modes = np.c_[m0.ravel() / np.linalg.norm(m0), m1.ravel() / np.linalg.norm(m1)]
    sigma = np.full(len(v), 0.1)
    sigma_norm, weights = stability(sigma)
    return SSM(fdi=26, mean=v, modes=modes, variances=np.array([4.0, 1.0]), faces=np.asarray(mesh.faces),
               sigma=sigma, sigma_norm=sigma_norm, weights=weights, z_th=float(np.percentile(v[:, 2], 70)),
               l0_mm=float(np.linalg.norm(mesh.extents)), provenance={"test": True})


def _T(rotation: np.ndarray, translation) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = rotation, translation
    return T


def test_relative_motion_of_two_hand_built_cameras(tmp_path):
    # x_c1 = x_w + t1 and x_c2 = R x_w + t2, so x_c2 = R x_c1 + (t2 - R t1)
    R = Rotation.from_euler("y", 10, degrees=True).as_matrix()
    t1, t2 = np.array([0.0, 0.0, 30.0]), np.array([1.0, -2.0, 31.0])
    Camera.ov9734(_T(np.eye(3), t1)).save(tmp_path / "c1.json")
    Camera.ov9734(_T(R, t2)).save(tmp_path / "c2.json")
    M = relative_motion(Camera.load(tmp_path / "c1.json"), Camera.load(tmp_path / "c2.json"))
    assert np.allclose(M, _T(R, t2 - R @ t1), atol=1e-12)
    # a world point seen by both cameras: the motion carries its camera-1 coordinates to camera 2
    x = np.array([0.4, -1.2, 0.7])
    assert np.allclose(M[:3, :3] @ (x + t1) + M[:3, 3], R @ x + t2)
    # the paper's two views: the view-2 rotation about the tooth, seen from camera 1
    M12 = relative_motion(Camera.ov9734(paper_view(1)), Camera.ov9734(paper_view(2)))
    angle = np.degrees(Rotation.from_matrix(M12[:3, :3]).magnitude())
    assert angle == pytest.approx(np.degrees(Rotation.from_matrix(view2_rotation()).magnitude()), abs=1e-9)
    assert np.allclose(relative_motion(Camera.ov9734(paper_view(2)), Camera.ov9734(paper_view(1))),
                       np.linalg.inv(M12), atol=1e-12)


def test_relative_motion_refuses_a_camera_that_is_not_rigid():
    scaled = _T(np.eye(3) * 1.1, [0, 0, 30])
    camera = Camera(1280, 720, np.eye(3), np.zeros(5), scaled)
    with pytest.raises(InputError, match="not rigid"):
        relative_motion(Camera.ov9734(paper_view(1)), camera)


def _pair(ssm, *, scale=1.0, c=(0.0, 0.0)):
    """The SSM shape c (sigma units) at the world origin seen by the paper's two views (pinhole masks),
    scaled by `scale`: the true pose in each camera, and a ViewFit per view (pose: the truth)."""
    cams = [Camera.ov9734(paper_view(v)) for v in (1, 2)]
    shape = ssm.shape(np.asarray(c) * np.sqrt(ssm.variances))
    truths = [Similarity(scale, cam.T_cam_world[:3, :3], cam.T_cam_world[:3, 3]) for cam in cams]
    motions = [np.eye(4), relative_motion(cams[0], cams[1])]
    fits = [ViewFit(truth, np.zeros(2),
                    render_silhouette(shape, ssm.faces, cam.K, truth, (cam.height, cam.width)), cam.K, None,
                    motion, v)
            for v, (cam, truth, motion) in enumerate(zip(cams, truths, motions), start=1)]
    return fits, truths, shape


def test_tied_views_recover_the_scale_that_one_view_trades_for_depth(toy_ssm):
    # the tooth 10% larger than the template: one view sees the same outline nearer and smaller, and
    # the fit's weak hold on the scale keeps it there; the second view's parallax (the known motion)
    # tells the two apart, weakly at the paper's 8.7 degrees: with the hold it gets part of the way
    fits, truths, shape = _pair(toy_ssm, scale=1.1)
    start = Similarity(1.0, truths[0].rotation, truths[0].translation + [0.2, -0.1, 0.0])
    one, _, _ = fit_views(toy_ssm, fits[:1], np.zeros(2), tied=True, starts=[start])
    held, _, _ = fit_views(toy_ssm, fits, np.zeros(2), tied=True, starts=[start])
    two, b, cost = fit_views(toy_ssm, fits, np.zeros(2), tied=True, starts=[start], scale_sd=None)
    assert np.allclose(b, 0.0) and np.isfinite(cost)
    assert abs(one[0].scale - 1.0) < 0.005
    assert 1.04 < held[0].scale < 1.09
    assert abs(two[0].scale - 1.1) < 0.01
    for pose, truth in zip(two, truths):                          # right in both cameras
        assert np.linalg.norm(pose.apply(shape) - truth.apply(shape), axis=1).max() < 0.1
    assert np.linalg.norm(two[0].translation - truths[0].translation) < 0.2
    assert np.allclose(two[1].matrix, fits[1].motion @ two[0].matrix, atol=1e-9)


def test_free_poses_share_the_shape_only(toy_ssm):
    fits, truths, shape = _pair(toy_ssm)
    starts = [Similarity(1.0, t.rotation, t.translation + [0.3, 0.0, 0.0]) for t in truths]
    poses, _, _ = fit_views(toy_ssm, fits, np.zeros(2), tied=False, starts=starts)
    for pose, truth in zip(poses, truths):
        assert np.linalg.norm(pose.apply(shape) - truth.apply(shape), axis=1).mean() < 0.1
    with pytest.raises(InputError, match="1 start poses for 2 views"):
        fit_views(toy_ssm, fits, np.zeros(2), tied=False, starts=starts[:1])
    with pytest.raises(InputError, match="prior"):
        fit_views(toy_ssm, fits, np.zeros(2), tied=True, prior="gaussian")
    with pytest.raises(InputError, match="prior_cov"):
        fit_views(toy_ssm, fits, np.zeros(2), tied=True, prior="learned")


def test_joint_shape_fit_recovers_the_width_of_a_tooth_from_both_outlines(toy_ssm):
    # 1 sigma of the toy's mode 0 widens the crown by about a pixel: 8 sigma, about 8 px
    c_true = np.array([8.0, 0.0])
    fits, truths, shape = _pair(toy_ssm, c=c_true)
    _, b, _ = fit_views(toy_ssm, fits, np.zeros(2), tied=True, prior="ssm", lambda2=1e-4)
    assert b[0] / np.sqrt(toy_ssm.variances[0]) == pytest.approx(8.0, abs=0.5)     # half a pixel


def _write(folder, image, mask, camera):
    folder.mkdir(parents=True)
    (folder / "image.png").write_bytes(encode("image.png", image))
    (folder / "mask.png").write_bytes(encode("mask.png", (mask * 255).astype(np.uint8)))
    camera.save(folder / "camera.json")


@pytest.mark.slow
def test_method_predicts_the_tooth_in_the_primary_camera_frame(toy_ssm, tmp_path):
    # the template itself seen from views 1 and 2; a prior predicting the template (c = 0)
    samples = {v: _sample(toy_ssm, camera=Camera.ov9734(paper_view(v))) for v in (1, 2)}
    for primary, other in ((1, 2), (2, 1)):
        _write(tmp_path / f"in{primary}", *samples[primary][:3])
        _write(tmp_path / f"in{primary}" / "views" / str(other), *samples[other][:3])
    save_ssm(toy_ssm, tmp_path / "ssm.npz")
    _prior(toy_ssm, cov=np.eye(2) * 0.01, floor=0.02).save(tmp_path / "prior.json")
    method = get_method("two-view")
    assert isinstance(method, TwoViewMethod) and method.sibling_views
    options = {"ssm": str(tmp_path / "ssm.npz"), "prior": str(tmp_path / "prior.json"), "segmenter": "oracle",
               "subdivide": 0, "inject": False}
    method.check_options(options, tooth=26)
    meshes = {}
    for primary in (1, 2):
        inputs = SampleInputs.from_folder(tmp_path / f"in{primary}", tooth=26, view=primary)
        out = tmp_path / f"pred{primary}.ply"
        result = method(inputs, out, options=options)
        meshes[primary] = np.asarray(trimesh.load(out, process=False).vertices)
        sigma = np.load(tmp_path / f"pred{primary}.sigma.npy")
        assert sigma.shape == (len(meshes[primary]),) and np.all(sigma >= 0.02 - 1e-12)
        assert result.info["views"] == [primary, 3 - primary]
        assert result.info["motion_rotation_deg"][0] == pytest.approx(
            np.degrees(Rotation.from_matrix(view2_rotation()).magnitude()), abs=1e-6)
    for primary in (1, 2):
        own = samples[primary][3].apply(toy_ssm.mean)             # the template in this view's camera
        other = samples[3 - primary][3].apply(toy_ssm.mean)
        assert np.linalg.norm(meshes[primary] - own, axis=1).mean() < 0.1
        # the views are 8.7 degrees apart about the tooth: half a millimetre on average
        assert np.linalg.norm(meshes[primary] - other, axis=1).mean() > 0.3
    # shape = "joint" needs no prior and writes no sigma
    joint = {**options, "shape": "joint"}
    joint.pop("prior")
    out = tmp_path / "joint.ply"
    method(SampleInputs.from_folder(tmp_path / "in1", tooth=26, view=1), out, options=joint)
    assert not (tmp_path / "joint.sigma.npy").exists()
    assert np.linalg.norm(np.asarray(trimesh.load(out, process=False).vertices)
                          - samples[1][3].apply(toy_ssm.mean), axis=1).mean() < 0.2


@pytest.mark.parametrize("change, match", [
    ({"shape": "median"}, r"two-view option shape: 'median'; expected one of"),
    ({"poses": "loose"}, r"two-view option poses"),
    ({"prior_weight": 0}, r"two-view option prior_weight: 0; expected a number > 0"),
    ({"inject": "yes"}, r"two-view option inject"),
    ({"n_modes": 3}, r"two-view option n_modes: 3; each view's silhouette fit runs with n_modes = 10"),
    ({"gating": True}, r"gating"),
])
def test_bad_options_name_the_field(toy_ssm, tmp_path, change, match):
    save_ssm(toy_ssm, tmp_path / "ssm.npz")
    options = {"ssm": str(tmp_path / "ssm.npz"), "shape": "joint", **change}
    with pytest.raises(InputError, match=match):
        TwoViewMethod().check_options(options, tooth=26)


def test_the_method_without_another_view_says_what_it_needs(toy_ssm, tmp_path):
    image, mask, camera, _ = _sample(toy_ssm)
    _write(tmp_path / "in", image, mask, camera)
    with pytest.raises(InputError, match=r"another view, but .*in holds none \(expected views/<view>/"):
        TwoViewMethod()(SampleInputs.from_folder(tmp_path / "in", tooth=26), tmp_path / "p.ply", options={})
