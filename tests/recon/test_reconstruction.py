import json

import numpy as np
import pytest
import trimesh

from recon.align import project, render_silhouette
from recon.method_registry import SampleInputs
from recon.methods import available_methods, get_method
from recon.reconstruction import parse_options, reconstruct
from recon.ssm.model import SSM, save_ssm, stability
from synth.cli import main
from synth.core.camera import Camera, paper_view
from synth.core.errors import InputError
from synth.core.transform import Similarity


@pytest.fixture(scope="module")
def toy_ssm():
    """A two-mode SSM whose mean is a coarse procedural 26 (the truth of the tests below)."""
    from synth.teeth.procedural import procedural_crown

    mesh = procedural_crown(26, seed=0, resolution_mm=0.35).mesh
    n = len(mesh.vertices)
    rng = np.random.default_rng(0)
    modes, _ = np.linalg.qr(rng.normal(size=(3 * n, 2)))
    sigma = 0.05 + 0.05 * rng.random(n)
    sigma_norm, weights = stability(sigma)
    return SSM(fdi=26, mean=np.asarray(mesh.vertices), modes=modes, variances=np.array([0.01, 0.005]),
               faces=np.asarray(mesh.faces), sigma=sigma, sigma_norm=sigma_norm, weights=weights,
               z_th=float(np.percentile(mesh.vertices[:, 2], 70)), l0_mm=float(np.linalg.norm(mesh.extents)),
               provenance={"test": True})


def _sample(ssm, *, camera=None, line=False):
    """The SSM mean seen from the paper's view 1: a distorted image and mask (a flat grey tooth)."""
    camera = camera or Camera.ov9734(paper_view(1))
    pose = Similarity(1.0, camera.T_cam_world[:3, :3], camera.T_cam_world[:3, 3])
    pinhole = render_silhouette(ssm.mean, ssm.faces, camera.K, pose, (camera.height, camera.width))
    # distort: each output pixel takes the pinhole pixel its ray goes through
    v, u = np.mgrid[:camera.height, :camera.width]
    rays = camera.undistort_pixels(np.c_[u.ravel(), v.ravel()])
    px = np.round(rays * [camera.K[0, 0], camera.K[1, 1]] + camera.K[:2, 2]).astype(int)
    ok = (px[:, 0] >= 0) & (px[:, 0] < camera.width) & (px[:, 1] >= 0) & (px[:, 1] < camera.height)
    mask = np.zeros(camera.height * camera.width, bool)
    mask[ok] = pinhole[px[ok, 1], px[ok, 0]]
    mask = mask.reshape(camera.height, camera.width)
    image = np.full((camera.height, camera.width, 3), 40, np.uint8)
    image[mask] = 200
    if line:
        ys, xs = np.nonzero(mask)
        image[(np.abs(np.arange(camera.width) - int(xs.mean())) < 2)[None, :] & mask] = 120
    return image, mask, camera, pose


def test_mean_shape_recovers_the_template_from_its_own_silhouette(toy_ssm):
    image, mask, camera, pose = _sample(toy_ssm)
    result = reconstruct(image, camera, toy_ssm, method="mean-shape",
                         options={"segmenter": "oracle", "subdivide": 0}, oracle_mask=mask)
    truth = pose.apply(toy_ssm.mean)
    error = np.linalg.norm(np.asarray(result.mesh.vertices) - truth, axis=1)
    assert result.iou > 0.97 and error.mean() < 0.2
    assert result.n_injected == 0 and len(result.coefficients) == 0


@pytest.mark.slow
def test_proposed_moves_vertices_inwards_where_the_image_shows_a_fissure(toy_ssm):
    image, mask, camera, pose = _sample(toy_ssm, line=True)
    opts = {"segmenter": "oracle", "fit_shape": False, "subdivide": 0, "detail": "absolute"}
    plain = reconstruct(image, camera, toy_ssm, method="contour-ssm", options=opts, oracle_mask=mask)
    injected = reconstruct(image, camera, toy_ssm, method="proposed", options=opts, oracle_mask=mask)
    assert injected.n_injected > 0
    moved = np.asarray(injected.mesh.vertices) - np.asarray(plain.mesh.vertices)
    normals_cam = np.asarray(plain.mesh.vertex_normals)
    along = np.einsum("ij,ij->i", moved, normals_cam)
    changed = np.linalg.norm(moved, axis=1) > 1e-9
    assert changed.sum() == injected.n_injected
    assert (along[changed] < 0).all() and -along.min() <= 0.6 + 1e-6   # inwards, at most d_max
    # gating: only the top of the crown moved
    z = toy_ssm.mean[:, 2]
    assert z[changed].min() > np.percentile(z, 70)


def test_relative_detail_adds_relief_without_a_net_offset(toy_ssm):
    image, mask, camera, _ = _sample(toy_ssm, line=True)
    opts = {"segmenter": "oracle", "fit_shape": False, "subdivide": 0}
    plain = reconstruct(image, camera, toy_ssm, method="contour-ssm", options=opts, oracle_mask=mask)
    injected = reconstruct(image, camera, toy_ssm, method="proposed", options={**opts, "detail": "relative"},
                           oracle_mask=mask)
    moved = np.asarray(injected.mesh.vertices) - np.asarray(plain.mesh.vertices)
    along = np.einsum("ij,ij->i", moved, np.asarray(plain.mesh.vertex_normals))
    changed = np.linalg.norm(moved, axis=1) > 1e-9
    # the fissure line goes in, the rest of the gated top comes out: weighted mean zero
    assert (along[changed] < 0).any() and (along[changed] > 0).any()
    w = toy_ssm.weights[changed]
    assert abs(np.average(along[changed] / w, weights=w)) < 1e-6


@pytest.mark.slow
def test_subdivided_output_keeps_the_template_surface(toy_ssm):
    image, mask, camera, pose = _sample(toy_ssm)
    coarse = reconstruct(image, camera, toy_ssm, method="mean-shape",
                         options={"segmenter": "oracle", "subdivide": 0}, oracle_mask=mask)
    fine = reconstruct(image, camera, toy_ssm, method="mean-shape",
                       options={"segmenter": "oracle", "subdivide": 2}, oracle_mask=mask)
    assert len(fine.mesh.faces) == 16 * len(coarse.mesh.faces)
    # Loop subdivision smooths a little: within a tenth of a mm of the coarse surface
    _, distance, _ = trimesh.proximity.closest_point(coarse.mesh, np.asarray(fine.mesh.vertices))
    assert np.percentile(distance, 95) < 0.1 and fine.iou > 0.95


def test_outline_residuals_are_square_inside_and_robust_beyond_the_mask():
    from recon.reconstruction import _outline_residuals

    s = np.array([-5.0, -0.5, 0.0, 0.01, 2.0, 20.0])
    r = _outline_residuals(s, robust_px=2.0)
    assert np.array_equal(r[:3], s[:3])
    assert r[3] == pytest.approx(0.01, rel=1e-4)               # quadratic near the edge
    rho = 2 * 4 * (np.sqrt(1 + (s[4:] / 2) ** 2) - 1)          # pseudo-Huber, c = 2
    assert np.allclose(r[4:] ** 2, rho) and r[5] < 0.5 * s[5]   # cost linear, not quadratic, far out
    assert np.array_equal(_outline_residuals(s, robust_px=None), s)


@pytest.mark.slow
def test_robust_outline_resists_an_occluded_mask(toy_ssm):
    """A neighbour hides one side of the crown: the robust fit stays closer to the true crown, in
    3D and, clearly, in the image (the symmetric fit shrinks the template onto the visible part;
    how far along the view ray either lands, one view cannot tell)."""
    image, mask, camera, pose = _sample(toy_ssm)
    ys, xs = np.nonzero(mask)
    hidden = mask & (np.arange(camera.width)[None, :] > np.percentile(xs, 85))
    visible = mask & ~hidden
    errors, image_errors = {}, {}
    truth = pose.apply(toy_ssm.mean)
    for occlusion in ("robust", "symmetric"):
        result = reconstruct(image, camera, toy_ssm, method="contour-ssm", oracle_mask=visible,
                             options={"segmenter": "oracle", "subdivide": 0, "occlusion": occlusion})
        vertices = np.asarray(result.mesh.vertices)
        errors[occlusion] = float(np.linalg.norm(vertices - truth, axis=1).mean())
        image_errors[occlusion] = float(np.linalg.norm(project(vertices, camera.K) - project(truth, camera.K),
                                                       axis=1).mean())
    assert errors["robust"] < errors["symmetric"]
    assert image_errors["robust"] < 0.8 * image_errors["symmetric"]


def test_switches_map_to_options_and_bad_ones_are_named():
    o = parse_options("proposed", {"no_gating": True, "no_stability": True, "no_illumination": True,
                                   "no_highlight_removal": True, "segmenter": "oracle", "degrade_px": -3})
    assert (o.top_gating, o.stability_weights, o.illumination, o.highlight) == (False, False, "none", "none")
    assert parse_options("contour-ssm").inject is False
    assert parse_options("mean-shape").fit_shape is False
    with pytest.raises(InputError, match="switches are"):
        parse_options("proposed", {"no_gatting": True})
    with pytest.raises(InputError, match="segmenter"):
        parse_options("proposed", {"segmenter": "sam9"})
    with pytest.raises(InputError, match="method 'magic' not known"):
        parse_options("magic")
    assert parse_options("proposed", {"ablate": "eroded_6px"}).degrade_px == -6
    # the ablation wins over a common switch, in either order
    for opts in ({"ablate": "classical_segmenter", "segmenter": "oracle"},
                 {"segmenter": "oracle", "ablate": "classical_segmenter"}):
        assert parse_options("proposed", opts).segmenter == "classical"
    assert parse_options("proposed", {"segmenter": "oracle", "ablate": "eroded_6px"}).segmenter == "oracle"
    assert parse_options("proposed", {"ablate": "no_gating"}).top_gating is False
    assert parse_options("proposed", {"ablate": "none"}) == parse_options("proposed")
    with pytest.raises(InputError, match="ablate: 'no_everything' is not an ablation"):
        parse_options("proposed", {"ablate": "no_everything"})


@pytest.mark.slow
def test_registered_methods_write_a_camera_frame_prediction(toy_ssm, tmp_path):
    assert {"proposed", "contour-ssm", "mean-shape"} <= set(available_methods())
    image, mask, camera, pose = _sample(toy_ssm)
    folder = tmp_path / "sample"
    folder.mkdir()
    from synth.core.dataset import encode

    (folder / "image.png").write_bytes(encode("image.png", image))
    (folder / "mask.png").write_bytes(encode("mask.png", (mask * 255).astype(np.uint8)))
    camera.save(folder / "camera.json")
    save_ssm(toy_ssm, tmp_path / "ssm26.npz")
    method = get_method("mean-shape")
    result = method(SampleInputs.from_folder(folder, tooth=26), tmp_path / "pred.ply",
                    options={"ssm": str(tmp_path / "ssm{tooth}.npz"), "segmenter": "oracle",
                             "subdivide": 0})
    pred = trimesh.load(tmp_path / "pred.ply", process=False)
    assert np.linalg.norm(np.asarray(pred.vertices) - pose.apply(toy_ssm.mean), axis=1).mean() < 0.2
    assert json.dumps(result.info) and "align" in result.timings
    with pytest.raises(InputError, match="models tooth 26, but the case is tooth 36"):
        method(SampleInputs.from_folder(folder, tooth=36), tmp_path / "p2.ply",
               options={"ssm": str(tmp_path / "ssm26.npz")})


@pytest.mark.slow
def test_reconstruct_cli_writes_ply_and_json_and_names_bad_input(toy_ssm, tmp_path, capsys):
    image, mask, camera, _ = _sample(toy_ssm)
    from synth.core.dataset import encode

    folder = tmp_path / "s"
    folder.mkdir()
    (folder / "image.png").write_bytes(encode("image.png", image))
    (folder / "mask.png").write_bytes(encode("mask.png", (mask * 255).astype(np.uint8)))
    camera.save(folder / "camera.json")
    save_ssm(toy_ssm, tmp_path / "m.npz")
    out = tmp_path / "pred.ply"
    assert main(["reconstruct", str(folder), "--ssm", str(tmp_path / "m.npz"), "--out", str(out),
                 "--method", "mean-shape", "--segmenter", "oracle"]) == 0
    info = json.loads(out.with_suffix(".json").read_text())
    assert info["method"] == "mean-shape" and len(info["pose"]) == 4
    assert main(["reconstruct", "--image", str(folder / "image.png"), "--ssm", "m.npz",
                 "--out", str(out)]) == 2
    assert "--camera" in capsys.readouterr().err
    assert main(["reconstruct", str(folder), "--ssm", str(tmp_path / "m.npz"), "--out", str(out),
                 "--set", "nonsense"]) == 2
    assert "KEY=VALUE" in capsys.readouterr().err


def test_segment_view_is_reconstruct_s_first_step(toy_ssm):
    import cv2

    from recon.align import undistort_mask
    from recon.reconstruction import segment_view

    image, mask, camera, _ = _sample(toy_ssm)
    opts = parse_options("mean-shape", {"segmenter": "oracle", "subdivide": 0})
    pinhole, seg = segment_view(image, camera, opts, oracle_mask=mask)
    assert np.array_equal(pinhole, cv2.undistort(image, camera.K, camera.dist))
    assert np.array_equal(seg.mask, undistort_mask(mask, camera))
    result = reconstruct(image, camera, toy_ssm, method="mean-shape", options=opts, oracle_mask=mask)
    assert np.array_equal(result.mask, seg.mask)
    few = np.zeros_like(mask)
    few[300:305, 600:605] = True                       # 25 pixels
    with pytest.raises(InputError, match="segmentation holds .* pixels: no tooth"):
        segment_view(image, camera, opts, oracle_mask=few)
    with pytest.raises(InputError, match="expected \\(720, 1280, 3\\)"):
        segment_view(image[:100], camera, opts, oracle_mask=mask)
