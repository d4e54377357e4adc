"""Render tests at 320x180 / 640x360 on the test_small scene (one render per fixture)."""

import tomllib

import cv2
import numpy as np
import pytest
import trimesh

from synth.scene import sample_scene
from synth.scene_config import SCENES_DIR, scene_from_dict


def _config(**changes):
    data = tomllib.loads((SCENES_DIR / "test_small.toml").read_text())
    for section, values in changes.items():
        data[section].update(values)
    return scene_from_dict(data)


@pytest.fixture(scope="module")
def lone_tooth():
    """The target tooth alone (no occluders), 640x360: geometry checks."""
    from synth.render import RenderWorker

    config = _config(neighbours={"enabled": False}, gingiva={"enabled": False},
                     render={"scale": 0.5, "spp": 2, "diffuse_spp": 2})
    sample = sample_scene(config, 0)
    return sample, RenderWorker(config).render(sample)


@pytest.fixture(scope="module")
def full_scene():
    from synth.render import RenderWorker

    config = _config()
    sample = sample_scene(config, 1)
    return sample, RenderWorker(config).render(sample)


def test_every_mask_pixel_back_projects_onto_the_tooth_mesh(lone_tooth, tmp_path):
    sample, passes = lone_tooth
    cam = sample.camera
    v, u = np.nonzero(passes.mask)
    assert len(u) > 1000
    xy = cv2.undistortPointsIter(np.c_[u, v].astype(np.float64).reshape(-1, 1, 2), cam.K, cam.dist,
                                 None, None, (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 200, 1e-12))
    z = passes.depth[v, u].astype(np.float64)
    p_cam = np.c_[xy.reshape(-1, 2) * z[:, None], z]
    T_world_cam = np.linalg.inv(cam.T_cam_world)
    p_world = p_cam @ T_world_cam[:3, :3].T + T_world_cam[:3, 3]
    _, distance, _ = trimesh.proximity.closest_point(sample.tooth, p_world)
    assert distance.max() < 0.05, f"max {distance.max():.4f} mm"
    assert (passes.depth[passes.mask == 0] == 0).all()


def test_projected_tooth_silhouette_matches_the_mask(lone_tooth, tmp_path):
    sample, passes = lone_tooth
    cam = sample.camera
    pts = cam.project(sample.tooth.vertices)
    raster = np.zeros((cam.height, cam.width), np.uint8)
    # sub-pixel rasterisation of every projected triangle (pixel centres at integers)
    shift = 4
    tris = np.round(pts[sample.tooth.faces] * (1 << shift)).astype(np.int32)
    cv2.fillPoly(raster, list(tris), 255, lineType=cv2.LINE_8, shift=shift)
    a, b = raster > 0, passes.mask > 0
    iou = (a & b).sum() / (a | b).sum()
    band = cv2.dilate(raster, np.ones((3, 3), np.uint8)) != cv2.erode(raster, np.ones((3, 3), np.uint8))
    outside = (a ^ b) & ~band
    if iou < 0.97 or outside.any():
        cv2.imwrite(str(tmp_path / "silhouette.png"), np.dstack([raster, passes.mask, 0 * raster]))
    assert iou > 0.97, f"IoU {iou:.4f}, see {tmp_path}"
    assert not outside.any(), f"{outside.sum()} pixels differ by more than 1 px, see {tmp_path}"


def test_depth_is_camera_z_and_normals_are_unit_and_face_the_camera(lone_tooth):
    sample, passes = lone_tooth
    m = passes.mask > 0
    n = passes.normals[m]
    assert np.allclose(np.linalg.norm(n, axis=1), 1, atol=1e-4)
    assert (n[:, 2] < 0.2).mean() > 0.95  # camera looks along +z: visible surfaces face -z
    z_cam = sample.camera.world_to_camera(sample.tooth.vertices)[:, 2]
    assert z_cam.min() - 0.1 < passes.depth[m].min() and passes.depth[m].max() < z_cam.max() + 0.1


def test_labels_hold_background_gingiva_and_each_tooth(full_scene):
    sample, passes = full_scene
    assert passes.labels.dtype == np.uint16
    assert set(np.unique(passes.labels)) == {0, 1, 25, 26, 27}
    assert np.array_equal(passes.mask > 0, passes.labels == 26)


def test_diffuse_is_not_brighter_than_the_image_inside_the_tooth(full_scene, tmp_path):
    sample, passes = full_scene
    m = passes.mask > 0
    img, dif = passes.image_linear[m], passes.diffuse_linear[m]
    # In expectation diffuse <= image path by path; the two passes share the sampler seed, but the
    # lobe choices differ, so per pixel they differ by Monte Carlo noise. Compare 5x5 box means
    # (25x the samples) with a 10 % noise allowance, and the tooth's mean exactly.
    assert dif.mean() < img.mean()
    k = np.ones((5, 5), np.float32) / 25
    blur = lambda x: cv2.filter2D(x, -1, k)
    inner = cv2.erode(passes.mask, np.ones((5, 5), np.uint8)) > 0
    bi, bd = blur(passes.image_linear)[inner], blur(passes.diffuse_linear)[inner]
    assert (bd <= bi * 1.10 + 1e-4).mean() > 0.995, (bd > bi * 1.10 + 1e-4).mean()
    # and after the sensor (noise on the image only): no brighter on average, few pixels beyond 3 sigma
    d8, i8 = passes.diffuse[m].astype(float), passes.image[m].astype(float)
    assert d8.mean() <= i8.mean() + 0.5
    if not (d8 - i8 > 12).mean() < 0.01:
        cv2.imwrite(str(tmp_path / "image_diffuse.png"), np.concatenate([passes.image, passes.diffuse], 1))
        pytest.fail(f"diffuse.png brighter than image.png by > 12 levels on {(d8 - i8 > 12).mean():.3f}")


def test_highlights_are_where_the_specular_share_is_large(full_scene):
    sample, passes = full_scene
    from synth.sensor import luminance

    h = passes.highlight > 0
    assert 0 < h.mean() < 0.2
    # on the unsmoothed images the marked pixels still carry most of the specular light
    Yi, Yd = luminance(passes.image_linear), luminance(passes.diffuse_linear)
    share = (Yi - Yd) / np.maximum(Yi, 1e-12)
    assert np.median(share[h]) > sample.params["render"]["highlight_threshold"]
    assert np.median(share[~h & (passes.labels > 0)]) < sample.params["render"]["highlight_threshold"]


def test_highlight_map_finds_a_specular_blob_and_ignores_pure_noise():
    from synth.render import highlight_map

    rng = np.random.default_rng(0)
    diffuse = np.full((60, 80, 3), 0.5, np.float32)
    labels = np.full((60, 80), 26, np.uint16)
    noisy_diffuse = diffuse * rng.normal(1.0, 0.15, diffuse.shape).astype(np.float32)
    noisy_image = diffuse * rng.normal(1.0, 0.15, diffuse.shape).astype(np.float32)
    # noise alone (15% per pixel, independent in the two passes) marks no highlight
    assert not highlight_map(noisy_image, noisy_diffuse, labels, labels > 0, threshold=0.2,
                             min_luminance=0.02).any()
    yy, xx = np.mgrid[:60, :80]
    blob = ((yy - 30) ** 2 + (xx - 40) ** 2 < 36)[..., None] * np.float32(1.0)
    found = highlight_map(noisy_image + blob, noisy_diffuse, labels, labels > 0, threshold=0.2,
                          min_luminance=0.02)
    inside = (yy - 30) ** 2 + (xx - 40) ** 2 < 16
    assert found[inside].all() and found.sum() < 2 * blob.sum()


def test_principled_diffuse_lobe_does_not_depend_on_the_specular_weights():
    from synth.mitsuba_env import choose_variant

    choose_variant()
    import drjit as dr
    import mitsuba as mi

    si = dr.zeros(mi.SurfaceInteraction3f)
    si.sh_frame = mi.Frame3f(mi.Vector3f(0, 0, 1))
    si.wi = dr.normalize(mi.Vector3f(0.3, 0, 1))
    rng = np.random.default_rng(0)
    w = rng.normal(size=(3, 64))
    w[2] = np.abs(w[2])
    wo = dr.normalize(mi.Vector3f(*w))

    def f(spec, cc):
        bsdf = mi.load_dict({"type": "principled", "base_color": {"type": "rgb", "value": [0.8, 0.7, 0.6]},
                             "roughness": 0.35, "specular": spec, "clearcoat": cc, "clearcoat_gloss": 0.9})
        return np.array(bsdf.eval(mi.BSDFContext(), si, wo))

    diffuse = f(0.0, 0.0)
    for spec, cc in ((0.717, 0.0), (0.0, 0.51), (0.717, 0.51)):
        assert (f(spec, cc) >= diffuse - 1e-7).all()


def test_nonfinite_estimates_are_zeroed_in_both_passes_and_counted():
    from synth.render import zero_nonfinite

    image = np.ones((4, 5, 3), np.float32)
    diffuse = np.ones((4, 5, 3), np.float32)
    image[1, 2, 0] = np.nan
    diffuse[3, 4, 2] = np.inf
    assert zero_nonfinite(image, diffuse) == 2
    assert np.isfinite(image).all() and np.isfinite(diffuse).all()
    assert image[3, 4].sum() == 0 and diffuse[1, 2].sum() == 0 and image.sum() == 3 * 18


@pytest.fixture(scope="module")
def droplet_pair():
    """The lone target at 640x360 without a saliva film (saliva_coverage 0), dry and with saliva
    droplets, same seed: the drops are the only smooth liquid."""
    from synth.render import RenderWorker

    out = {}
    for name, density in (("dry", 0.0), ("drops", 1.0)):
        data = tomllib.loads((SCENES_DIR / "test_small.toml").read_text())
        data["neighbours"]["enabled"] = data["gingiva"]["enabled"] = False
        data["render"].update(scale=0.5, spp=8, diffuse_spp=8)
        data["materials"]["enamel"]["saliva_coverage"] = 0.0
        data["wetness"] = {"droplets_per_mm2": density, "droplet_radius_mm": [0.2, 0.4]}
        config = scene_from_dict(data)
        sample = sample_scene(config, 0)
        out[name] = (sample, RenderWorker(config).render(sample))
    return out


def _back_project(sample, passes):
    cam = sample.camera
    v, u = np.nonzero(passes.mask)
    xy = cv2.undistortPointsIter(np.c_[u, v].astype(np.float64).reshape(-1, 1, 2), cam.K, cam.dist,
                                 None, None, (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 200, 1e-12))
    z = passes.depth[v, u].astype(np.float64)
    p_cam = np.c_[xy.reshape(-1, 2) * z[:, None], z]
    T_world_cam = np.linalg.inv(cam.T_cam_world)
    return p_cam @ T_world_cam[:3, :3].T + T_world_cam[:3, 3]


@pytest.mark.slow
def test_droplets_add_specular_light_on_the_drops_and_nowhere_else(droplet_pair, tmp_path):
    from synth.sensor import luminance

    (dry_sample, dry), (sample, wet) = droplet_pair["dry"], droplet_pair["drops"]
    assert dry_sample.surface is None and len(sample.surface.droplets) > 50
    cam = sample.camera
    both = (dry.mask > 0) & (wet.mask > 0)
    on_drops = np.zeros_like(both)
    for u, v in np.round(cam.project(sample.surface.droplets.centres)).astype(int):
        if 0 <= v < cam.height and 0 <= u < cam.width:
            on_drops[max(v - 3, 0):v + 4, max(u - 3, 0):u + 4] = True
    on_drops &= both
    off_drops = both & ~(cv2.dilate(on_drops.astype(np.uint8), np.ones((7, 7), np.uint8)) > 0)
    spec = {name: luminance(p.image_linear) - luminance(p.diffuse_linear)
            for name, (_, p) in droplet_pair.items()}
    on = spec["drops"][on_drops].mean() / spec["dry"][on_drops].mean()
    off = spec["drops"][off_drops].mean() / spec["dry"][off_drops].mean()
    if not (on > 1.2 and abs(off - 1) < 0.1):
        cv2.imwrite(str(tmp_path / "dry_drops.png"), np.concatenate([dry.image, wet.image], 1)[..., ::-1])
        pytest.fail(f"specular light, drops over dry: {on:.3f} on the drops, {off:.3f} away from them")
    # (highlight.png need not gain pixels there: a smooth drop trades the enamel's broad specular
    # lobe for a small glint; measured 139 -> 110 marked pixels with well-converged light)
    # diffuse.png stays the specular-free pass: 5x5 box means no brighter than the image's
    k = np.ones((5, 5), np.float32) / 25
    inner = cv2.erode(wet.mask, np.ones((5, 5), np.uint8)) > 0
    bi, bd = cv2.filter2D(wet.image_linear, -1, k)[inner], cv2.filter2D(wet.diffuse_linear, -1, k)[inner]
    assert (bd <= bi * 1.10 + 1e-4).mean() > 0.995


@pytest.mark.slow
def test_with_droplets_depth_lies_on_the_wet_surface_and_tooth_ply_stays_the_enamel(droplet_pair):
    sample, passes = droplet_pair["drops"]
    points = _back_project(sample, passes)
    _, to_wet, _ = trimesh.proximity.closest_point(sample.surface.mesh, points)
    assert to_wet.max() < 0.05, f"max {to_wet.max():.4f} mm from the rendered surface"
    _, to_enamel, _ = trimesh.proximity.closest_point(sample.tooth, points)
    moved = sample.params["wetness"]["generated"]["displacement_max_mm"]
    assert to_enamel.max() < moved + 0.05 and to_enamel.max() > 0.05  # the drops stand out


def test_jit_input_is_a_64_byte_aligned_copy_with_the_same_values():
    from synth.render import _jit_input

    base = np.arange(40, dtype=np.float64).reshape(10, 4)
    for values in (base[:, 1], base.ravel()[1:], np.float32([1.5, -2.0, 3.25])[1:]):
        out = _jit_input(values)
        assert out.ctypes.data % 64 == 0 and out.flags.c_contiguous and out.dtype == np.float32
        assert np.array_equal(out, values.astype(np.float32))
    source = np.ones(7, np.float32)
    out = _jit_input(source)
    source[0] = 5.0
    assert out[0] == 1.0  # a copy: Dr.Jit may read it in place after the source is reused


def test_geometry_rays_reuse_their_kernels_between_samples():
    # Dr.Jit compiles a kernel for each alignment of its NumPy inputs; per-sample ray arrays of
    # varying alignment made new kernels (kept in memory for good) in about every other sample.
    import drjit as dr

    from synth.render import RenderWorker

    config = _config(render={"scale": 0.125, "spp": 1, "diffuse_spp": 1})
    worker = RenderWorker(config)
    sample = sample_scene(config, 0)
    worker.render(sample)
    worker._geometry(sample.camera)
    new = []
    with dr.scoped_set_flag(dr.JitFlag.KernelHistory, True):
        dr.kernel_history_clear()
        for k in range(8):
            _ = [np.empty(1000 * k + 3) for _ in range(k)]  # move NumPy's next allocations about
            worker._geometry(sample.camera)
            new += [h["hash"] for h in dr.kernel_history([dr.KernelType.JIT])
                    if not h["cache_hit"] or h["cache_disk"]]
    assert new == [], f"{len(new)} kernels traced anew for repeated geometry rays: {new[:3]}"


# A needle triangle of a marching-cubes crown (scene 'default' as of seed 1, sample 2: face 9191
# of the target, where a non-finite pixel came from), its first vertex at the sharp tip.
_NEEDLE = np.array([[-5.216440761843234, 1.7318685355769066, 1.460282135264701],
                    [-5.1851983912377655, 1.8118684592829613, 1.4603074076340858],
                    [-5.185214246073276, 1.8118684592829613, 1.460282135264701]])


def _vertex_colour_hits(faces):
    """Mitsuba's 'vertex_color' attribute (1 at every vertex) where rays hit the needle."""
    from synth.mitsuba_env import choose_variant

    choose_variant()
    import drjit as dr
    import mitsuba as mi

    mesh = mi.Mesh("needle", 3, 1, has_vertex_normals=False)
    params = mi.traverse(mesh)
    params["vertex_positions"] = mi.Float(_NEEDLE.astype(np.float32).ravel())
    params["faces"] = mi.UInt32(np.asarray(faces, np.uint32).ravel())
    params.update()
    mesh.add_attribute("vertex_color", 3, np.ones(9, np.float32))
    scene = mi.load_dict({"type": "scene", "needle": mesh})
    rng = np.random.default_rng(0)
    b = rng.uniform(0.05, 0.95, (2000, 2))
    b = np.where(b.sum(1, keepdims=True) > 1, 1 - b, b)
    points = _NEEDLE[0] + b[:, :1] * (_NEEDLE[1] - _NEEDLE[0]) + b[:, 1:] * (_NEEDLE[2] - _NEEDLE[0])
    normal = trimesh.Trimesh(_NEEDLE, [[0, 1, 2]], process=False).face_normals[0]
    origins = (points + normal).astype(np.float32)
    ray = mi.Ray3f(mi.Point3f(*origins.T), mi.Vector3f(*np.tile(-normal, (len(points), 1)).astype(np.float32).T))
    si = scene.ray_intersect(ray)
    colour = scene.shapes()[0].eval_attribute_3("vertex_color", si)
    dr.eval(colour, si.t)
    valid = np.array(si.is_valid())
    return np.array(colour)[:, valid]


def test_needle_triangles_start_at_their_largest_angle_so_vertex_colours_stay_finite():
    from synth.render import largest_angle_first

    # the cause of the non-finite pixels: Mitsuba's float32 barycentrics from the sharp tip
    tip_first = _vertex_colour_hits([[0, 1, 2]])
    assert tip_first.shape[1] > 100 and not np.isfinite(tip_first).all()
    faces = largest_angle_first(_NEEDLE, [[0, 1, 2]])
    assert faces.tolist() == [[2, 0, 1]]  # vertex 2's angle (~90 deg) faces the longest edge
    fixed = _vertex_colour_hits(faces)
    assert fixed.shape[1] > 100 and np.allclose(fixed, 1.0, atol=1e-3)


def test_largest_angle_first_keeps_every_triangle_and_its_orientation():
    from synth.render import largest_angle_first

    mesh = trimesh.creation.icosphere(subdivisions=2)
    rng = np.random.default_rng(3)
    vertices = mesh.vertices * rng.uniform(0.5, 2.0, (1, 3))  # unequal angles
    faces = largest_angle_first(vertices, mesh.faces)
    assert (np.sort(faces, 1) == np.sort(mesh.faces, 1)).all()
    rotated = trimesh.Trimesh(vertices, faces, process=False)
    assert np.allclose(rotated.face_normals, trimesh.Trimesh(vertices, mesh.faces, process=False).face_normals)
    p = vertices[faces]
    opposite = np.linalg.norm(p[:, 1] - p[:, 2], axis=1)
    others = np.linalg.norm(p[:, [0, 0]] - p[:, [1, 2]], axis=2)
    assert (opposite[:, None] >= others - 1e-12).all()


def test_light_samples_go_mostly_to_the_led_which_lowers_the_noise_not_the_mean():
    from synth.render import RenderWorker

    def canvas(share, seed):
        config = _config(light={"ambient_sampling": share}, render={"spp": 8, "diffuse_spp": 1})
        worker = RenderWorker(config)
        worker.render(sample_scene(config, 1))  # builds the scene
        return worker._render(8, seed)

    uniform = [canvas(0.5, s) for s in (1, 2)]
    led = [canvas(0.02, s) for s in (1, 2)]
    lit = (uniform[0] + uniform[1] + led[0] + led[1])[..., 1] > 1e-3
    noise = lambda a, b: (a - b)[lit].std() / np.sqrt(2) / a[lit].mean()
    # a uniform pick sends half of the light samples to the weak ambient light: about twice the noise
    assert noise(*led) < 0.7 * noise(*uniform)
    # the same image in expectation: the means agree within the noise of 4 x 8 spp
    assert abs(sum(x[lit].mean() for x in led) / sum(x[lit].mean() for x in uniform) - 1) < 0.01
    with pytest.raises(Exception, match="ambient_sampling"):
        _config(light={"ambient_sampling": 1.0})
