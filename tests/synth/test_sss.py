"""The `sss` preset: volumetric enamel (volpath), its diffuse pass and the OIDN denoiser, at 320x180."""

import tomllib

import cv2
import numpy as np
import pytest

from synth.core.errors import InputError
from synth.scene import sample_scene
from synth.scene_config import SCENES_DIR, load_scene, scene_from_dict


def _config(**render):
    data = tomllib.loads((SCENES_DIR / "test_small.toml").read_text())
    data["preset"] = "sss"
    data["render"].update({"spp": 4, "diffuse_spp": 4, "max_depth": 16, **render})
    return scene_from_dict(data)


@pytest.fixture(scope="module")
def sss_passes():
    from synth.render import RenderWorker

    config = _config()
    sample = sample_scene(config, 0)
    return sample, RenderWorker(config).render(sample)


def test_sss_scene_file_loads_and_a_bad_preset_names_the_choices():
    config = load_scene("sss")
    assert config.preset == "sss" and config.render.denoise == "oidn"
    with pytest.raises(InputError, match="preset.*'fast'.*'sss'"):
        scene_from_dict({"preset": "volumetric"})


def test_sss_diffuse_pass_is_per_pixel_no_brighter_than_the_image(sss_passes):
    _, passes = sss_passes
    m = passes.mask > 0
    img, dif = passes.image_linear, passes.diffuse_linear
    assert m.sum() > 1000 and img[m].mean() > 0
    # same sampler seed; at the enamel the diffuse pass only drops paths (external reflections),
    # but the gingiva's principled lobe choices change with its specular weights, so paths that
    # touch the gingiva decorrelate: most pixels exactly, 5x5 means within 10 %, the mean strictly
    assert (dif[m] <= img[m] * (1 + 1e-5) + 1e-7).mean() > 0.9
    k = np.ones((5, 5), np.float32) / 25
    inner = cv2.erode(passes.mask, np.ones((5, 5), np.uint8)) > 0
    bi, bd = cv2.filter2D(img, -1, k)[inner], cv2.filter2D(dif, -1, k)[inner]
    assert (bd <= bi * 1.10 + 1e-4).mean() > 0.99
    assert dif[m].mean() < img[m].mean()
    # subsurface light is most of the tooth's light, not a thin film of it
    assert dif[m].mean() > 0.5 * img[m].mean()


def test_tooth_boundary_drops_only_external_reflection():
    from synth.mitsuba_env import choose_variant

    choose_variant()
    import drjit as dr
    import mitsuba as mi

    from synth.materials import register_tooth_boundary

    register_tooth_boundary(mi, dr)
    inner = {"type": "roughdielectric", "int_ior": 1.63, "alpha": 0.2}

    def f(ext, wi_z, wo_z):
        bsdf = mi.load_dict({"type": "tooth_boundary", "inner": inner,
                             "albedo": {"type": "rgb", "value": 0.5}, "external_reflection": ext})
        si = dr.zeros(mi.SurfaceInteraction3f)
        si.sh_frame = mi.Frame3f(mi.Vector3f(0, 0, 1))
        si.wi = dr.normalize(mi.Vector3f(0.2, 0, wi_z))
        wo = dr.normalize(mi.Vector3f(-0.2, 0.05, wo_z))
        return np.array(bsdf.eval(mi.BSDFContext(), si, wo))

    assert f(1.0, 1, 1).max() > 0 and f(0.0, 1, 1).max() == 0       # external reflection
    assert np.allclose(f(0.0, 1, -1), f(1.0, 1, -1))                  # refraction in
    assert np.allclose(f(0.0, -1, -1), f(1.0, -1, -1)) and f(1.0, -1, -1).max() > 0  # internal


def test_oidn_denoising_keeps_the_tooth_brightness():
    pytest.importorskip("pyoidn", reason="pyoidn (Intel Open Image Denoise) is not installed")
    from synth.render import RenderWorker

    config = _config(spp=2, diffuse_spp=2, denoise="oidn", aov_spp=2)
    sample = sample_scene(config, 0)
    passes = RenderWorker(config).render(sample)
    m = passes.mask > 0
    img = passes.image_linear[m]
    assert np.isfinite(img).all() and passes.timings["denoise"] > 0
    # the raw volpath estimate is heavy-tailed (bench/FINDINGS.md): compare with a 16-spp raw render
    raw = RenderWorker(_config(spp=16, diffuse_spp=1)).render(sample).image_linear
    assert abs(img.mean() / raw[m].mean() - 1) < 0.35
    # and the 2-spp denoised image is smoother than the 16-spp raw one (neighbouring-pixel steps)
    step = lambda x: np.abs(np.diff(x, axis=1))[m[:, 1:] & m[:, :-1]].mean()
    assert step(passes.image_linear) < step(raw)


def _matched_bsdf(ext=1.0, alpha=0.2, eta=1.63):
    from synth.mitsuba_env import choose_variant

    choose_variant()
    import drjit as dr
    import mitsuba as mi

    from synth.materials import register_matched_boundary, sss_boundary_dict
    from synth.scene_config import WetEnamel

    register_matched_boundary(mi, dr)
    enamel = WetEnamel(type="wet_enamel", enamel_ior=eta, enamel_roughness=alpha ** 0.5)
    desc = sss_boundary_dict(enamel, boundary="matched")
    desc["albedo"] = {"type": "rgb", "value": 0.5}
    desc["external_reflection"] = ext
    return mi, dr, mi.load_dict(desc)


def _si(mi, dr, wi):
    si = dr.zeros(mi.SurfaceInteraction3f)
    si.sh_frame = mi.Frame3f(mi.Vector3f(0, 0, 1))
    si.wi = dr.normalize(mi.Vector3f(*wi))
    return si


def test_matched_boundary_passes_fresnel_weighted_light_both_ways():
    mi, dr, bsdf = _matched_bsdf()
    first = lambda x: float(np.array(x).ravel()[0])
    fresnel = lambda cos: ((1.63 - 1) / (1.63 + 1)) ** 2 if cos == 1 else first(mi.fresnel(mi.Float(cos), 1.63)[0])
    # rays going in (wi outside) carry light out: (1 - F) / n^2; rays going out carry it in: 1 - F
    t_in = first(bsdf.eval_null_transmission(_si(mi, dr, (0, 0, 1))))
    t_out = first(bsdf.eval_null_transmission(_si(mi, dr, (0, 0, -1))))
    assert t_out == pytest.approx(1 - fresnel(1), rel=1e-5)
    assert t_in == pytest.approx((1 - fresnel(1)) / 1.63 ** 2, rel=1e-5)
    # from inside, camera paths cross straight on with probability T_in and weight T_out / T_in = n^2,
    # and are mirrored otherwise with weight 1
    n = 4000
    si = dr.zeros(mi.SurfaceInteraction3f, n)
    si.sh_frame = mi.Frame3f(mi.Vector3f(0, 0, 1))
    si.wi = dr.normalize(mi.Vector3f(0.3, 0.1, -1.0))
    cos = abs(first(si.wi.z))
    u = mi.Float((np.arange(n) + 0.5) / n)
    bs, w = bsdf.sample(mi.BSDFContext(), si, u, mi.Point2f(0.3, 0.6))
    w, wo, wi = np.array(w).reshape(3, -1)[0], np.array(bs.wo).reshape(3, -1), np.array(si.wi).reshape(3, -1)
    crossed = np.abs(wo + wi).sum(0) < 1e-5
    mirrored = (np.abs(wo[:2] + wi[:2]).sum(0) < 1e-5) & (np.abs(wo[2] - wi[2]) < 1e-5)
    assert (crossed | mirrored).all()
    assert crossed.mean() == pytest.approx((1 - fresnel(cos)) / 1.63 ** 2, abs=1e-3)
    assert np.allclose(w[crossed], 1.63 ** 2, rtol=1e-4) and np.allclose(w[mirrored], 1.0)
    # from outside, they cross with probability T_out and weight T_in / T_out = 1 / n^2
    si.wi = -si.wi
    bs, w = bsdf.sample(mi.BSDFContext(), si, u, mi.Point2f(0.3, 0.6))
    w, wo, wi = np.array(w).reshape(3, -1)[0], np.array(bs.wo).reshape(3, -1), np.array(si.wi).reshape(3, -1)
    crossed = np.abs(wo + wi).sum(0) < 1e-5
    assert crossed.mean() == pytest.approx(1 - fresnel(cos), abs=1e-3)
    assert np.allclose(w[crossed], 1 / 1.63 ** 2, rtol=1e-4)
    assert (wo[2][~crossed] > 0).all()  # the rest is reflected


def test_matched_boundary_diffuse_pass_drops_only_external_reflection():
    mi, dr, on = _matched_bsdf(1.0)
    _, _, off = _matched_bsdf(0.0)
    ctx = mi.BSDFContext()
    si_out, wo_up = _si(mi, dr, (0.2, 0, 1)), dr.normalize(mi.Vector3f(-0.2, 0.05, 1))
    assert np.array(on.eval(ctx, si_out, wo_up)).max() > 0 and np.array(off.eval(ctx, si_out, wo_up)).max() == 0
    # no value for directions across or inside (those are the null and mirror components)
    assert np.array(on.eval(ctx, si_out, dr.normalize(mi.Vector3f(0, 0, -1)))).max() == 0
    si_in = _si(mi, dr, (0.2, 0, -1))
    assert np.allclose(np.array(on.eval_null_transmission(si_in)), np.array(off.eval_null_transmission(si_in)))
    # the same random numbers make the same decisions in both passes
    for u in (0.1, 0.5, 0.9):
        a, wa = on.sample(ctx, si_out, u, mi.Point2f(0.4, 0.7))
        b, wb = off.sample(ctx, si_out, u, mi.Point2f(0.4, 0.7))
        assert np.allclose(np.array(a.wo), np.array(b.wo))
        assert (np.array(wb) <= np.array(wa) + 1e-7).all()


def test_sss_boundary_dict_names_the_choices():
    from synth.materials import sss_boundary_dict
    from synth.scene_config import WetEnamel

    with pytest.raises(ValueError, match="'dielectric' or 'matched'"):
        sss_boundary_dict(WetEnamel(type="wet_enamel"), boundary="null")


def test_matched_sss_diffuse_pass_is_no_brighter_than_the_image():
    from synth.render import RenderWorker

    config = _config(sss_boundary="matched", max_depth=64, rr_depth=64)
    sample = sample_scene(config, 0)
    passes = RenderWorker(config).render(sample)
    m = passes.mask > 0
    img, dif = passes.image_linear, passes.diffuse_linear
    assert (dif[m] <= img[m] * (1 + 1e-5) + 1e-7).mean() > 0.9
    assert 0.5 * img[m].mean() < dif[m].mean() < img[m].mean()


def test_matched_sss_with_oidn_is_deterministic():
    pytest.importorskip("pyoidn", reason="pyoidn (Intel Open Image Denoise) is not installed")
    from synth.render import RenderWorker

    config = _config(sss_boundary="matched", spp=2, diffuse_spp=2, denoise="oidn", aov_spp=2)
    sample = sample_scene(config, 0)
    a, b = (RenderWorker(config).render(sample) for _ in range(2))
    assert a.image.tobytes() == b.image.tobytes() and a.diffuse.tobytes() == b.diffuse.tobytes()


def _translucent_config(**render):
    data = tomllib.loads((SCENES_DIR / "test_small.toml").read_text())
    data["preset"] = "sss"
    data["render"].update({"spp": 2, "diffuse_spp": 2, "max_depth": 64, "rr_depth": 8,
                           "sss_boundary": "matched", **render})
    data["materials"]["gingiva"]["translucent"] = True
    return scene_from_dict(data)


def test_matched_passes_trace_the_same_paths_so_the_specular_difference_is_never_negative():
    # every surface of this scene is a matched boundary (enamel, translucent gingiva) or diffuse
    # (dentin): the diffuse pass only zeroes the weight of external reflections, so with the same
    # seed and spp each path of the diffuse pass is a path of the image pass, cut at its first
    # external reflection; image - diffuse is then >= 0 in every pixel, with no Monte Carlo slack
    from synth.render import RenderWorker

    config = _translucent_config(denoise="oidn")
    worker = RenderWorker(config)
    seen = {}

    def capture(image, diffuse, seed):
        seen["image"], seen["diffuse"] = image.copy(), diffuse.copy()
        return image, diffuse

    worker._denoise = capture
    worker.render(sample_scene(config, 0))
    s = seen["image"] - seen["diffuse"]
    assert s.min() >= 0.0
    assert (s > 0).mean() > 0.03 and (seen["diffuse"] > 0).mean() > 0.05  # both parts are there
    # against an image pass with another seed the difference goes negative in many pixels
    other = worker._render(2, 12345) - seen["diffuse"]
    assert (other < 0).mean() > 0.3 * (seen["diffuse"] > 0).mean()


def test_split_denoising_recombines_exactly_and_keeps_diffuse_below_the_image(monkeypatch):
    pyoidn = pytest.importorskip("pyoidn", reason="pyoidn (Intel Open Image Denoise) is not installed")
    from synth.render import RenderWorker

    config = _translucent_config(denoise="oidn", aov_spp=2)
    sample = sample_scene(config, 0)
    passes = RenderWorker(config).render(sample)
    assert (passes.diffuse_linear <= passes.image_linear + 1e-6).all()  # every pixel, every channel
    m = passes.mask > 0
    assert passes.diffuse_linear[m].mean() < passes.image_linear[m].mean()
    # with an identity "denoiser" the split gives the raw image back exactly, including a negative
    # part of image - diffuse (where a principled surface changes its lobe choices)
    monkeypatch.setattr(pyoidn, "denoise", lambda color, *a, **k: color.copy())
    worker = RenderWorker(config)
    worker.render(sample)  # builds the scene the guide pass needs
    rng = np.random.default_rng(0)
    image = rng.random((worker._canvas.height, worker._canvas.width, 3), dtype=np.float32)
    diffuse = image + rng.normal(0, 0.1, image.shape).astype(np.float32) ** 2 * np.sign(rng.random(image.shape) - 0.7)
    diffuse = np.maximum(diffuse, 0).astype(np.float32)
    out_image, out_diffuse = worker._denoise(image, diffuse, 0)
    assert ((image - diffuse) < 0).any()
    np.testing.assert_allclose(out_image, image, atol=1e-6)
    np.testing.assert_array_equal(out_diffuse, diffuse)


def test_split_denoising_needs_equal_spp():
    with pytest.raises(InputError, match=r"render.diffuse_spp = 4 with render.spp = 8.*same spp"):
        _config(spp=8, diffuse_spp=4, denoise="oidn")
    assert _config(spp=8, diffuse_spp=4, denoise="oidn", denoise_split=False).render.diffuse_spp == 4
    assert _config(spp=8, diffuse_spp=4).render.denoise == "none"  # no denoiser: no constraint


# -- translucent gingiva ------------------------------------------------------------------------

def _sheet(n=12, size=6.0, z=0.0):
    """A flat open height field (n x n grid, normals up), like `procedural_gingiva`'s."""
    import trimesh

    X, Y = np.meshgrid(np.linspace(-size / 2, size / 2, n), np.linspace(-size / 2, size / 2, n))
    idx = np.arange(n * n).reshape(n, n)
    a, b, c, d = idx[:-1, :-1].ravel(), idx[:-1, 1:].ravel(), idx[1:, :-1].ravel(), idx[1:, 1:].ravel()
    return trimesh.Trimesh(np.c_[X.ravel(), Y.ravel(), np.full(n * n, z)],
                           np.r_[np.c_[a, b, d], np.c_[a, d, c]], process=False)


def test_gingiva_base_closes_the_procedural_gingiva_into_an_outward_slab():
    import trimesh

    from synth.scene import gingiva_base

    sample = sample_scene(_config(), 0, with_geometry=True)
    surface = sample.gingiva
    assert not surface.is_watertight
    base = gingiva_base(surface, depth_mm=2.5)
    slab = trimesh.util.concatenate([surface, base])
    slab.merge_vertices()
    assert slab.is_watertight and slab.is_winding_consistent
    assert slab.volume > 0  # outward normals
    assert base.bounds[0, 2] == pytest.approx(surface.bounds[0, 2] - 2.5)
    # a flat sheet of area 36 closed 1 mm deep is a 36 mm^3 box
    sheet = _sheet()
    box = trimesh.util.concatenate([sheet, gingiva_base(sheet, depth_mm=1.0)])
    box.merge_vertices()
    assert box.is_watertight and box.volume == pytest.approx(36.0, rel=1e-9)


def test_gingiva_base_refuses_a_surface_with_a_hole():
    from synth.scene import gingiva_base

    sheet = _sheet()
    centre = np.linalg.norm(sheet.triangles_center[:, :2], axis=1) < 1.0
    sheet.update_faces(~centre)
    with pytest.raises(InputError, match="more than one loop"):
        gingiva_base(sheet, depth_mm=1.0)


def test_translucent_gingiva_config_is_validated():
    data = tomllib.loads((SCENES_DIR / "test_small.toml").read_text())
    data["preset"] = "sss"
    data["gingiva"]["kind"] = "jaw"
    with pytest.raises(InputError, match="translucent.*open shell.*translucent = false"):
        scene_from_dict(data)
    data["materials"]["gingiva"]["translucent"] = False
    scene_from_dict(data)  # an opaque jaw gingiva is fine
    data["gingiva"]["kind"] = "procedural"
    data["materials"]["gingiva"]["absorption_per_mm"] = [0.04, -0.1, 0.5]
    with pytest.raises(InputError, match=r"materials.gingiva.absorption_per_mm.1: value -0.1 "
                                         r"is outside the allowed range \[0, 100\]"):
        scene_from_dict(data)
    data["materials"]["gingiva"]["absorption_per_mm"] = [0.04, 0.37, 0.5]
    data["gingiva"]["slab_depth_mm"] = 0
    with pytest.raises(InputError, match="gingiva.slab_depth_mm"):
        scene_from_dict(data)


def _backlit_slab(translucent: bool) -> np.ndarray:
    """A 6 x 6 x 1 mm gingiva slab seen from above, lit only by a spot light below it: (H, W, 3)."""
    from synth.mitsuba_env import choose_variant

    choose_variant()
    import drjit as dr
    import mitsuba as mi

    from synth.materials import (gingiva_boundary_dict, gingiva_medium_dict, principled_dict,
                                 register_matched_boundary)
    from synth.scene import gingiva_base
    from synth.scene_config import Gingiva

    register_matched_boundary(mi, dr)
    material = Gingiva(type="gingiva")
    sheet = _sheet()
    base = gingiva_base(sheet, depth_mm=1.0)

    def mesh(name, m, bsdf, medium):
        props = mi.Properties()
        props["bsdf"] = mi.load_dict(bsdf)
        if medium:
            props["interior"] = mi.load_dict(gingiva_medium_dict(material))
        out = mi.Mesh(name, len(m.vertices), len(m.faces), props, has_vertex_normals=False)
        out.add_attribute("vertex_color", 3, np.tile(np.float32(material.color), len(m.vertices)))
        p = mi.traverse(out)
        p["vertex_positions"] = mi.Float(np.asarray(m.vertices, np.float32).ravel())
        p["faces"] = mi.UInt32(np.asarray(m.faces, np.uint32).ravel())
        p.update()
        return out

    bsdf = gingiva_boundary_dict(material) if translucent else principled_dict(material)
    scene = mi.load_dict({
        "type": "scene", "integrator": {"type": "volpath", "max_depth": 128, "hide_emitters": True},
        "sensor": {"type": "perspective", "fov": 30, "to_world": mi.ScalarTransform4f.look_at(
            origin=[0, 0, 20], target=[0, 0, 0], up=[0, 1, 0]),
            "film": {"type": "hdrfilm", "width": 24, "height": 24, "rfilter": {"type": "box"}},
            "sampler": {"type": "independent", "sample_count": 32}},
        "light": {"type": "spot", "intensity": 1000.0, "cutoff_angle": 40.0, "to_world":
                  mi.ScalarTransform4f.look_at(origin=[0, 0, -5], target=[0, 0, 0], up=[0, 1, 0])},
        "top": mesh("top", sheet, bsdf, translucent),
        "base": mesh("base", base, bsdf, translucent),
    })
    return np.array(mi.render(scene, seed=1), dtype=np.float32)[..., :3]


def test_a_translucent_gingiva_transmits_light_from_behind_and_an_opaque_one_does_not():
    lit = _backlit_slab(True)
    dark = _backlit_slab(False)
    centre = lit[8:16, 8:16]
    assert dark.max() == 0.0
    assert centre.mean() > 1e-3
    # soft tissue passes red light furthest (lowest absorption): the glow is red
    assert centre[..., 0].mean() > 2 * centre[..., 1].mean()


def test_translucent_gingiva_keeps_the_maps_and_labels_its_walls_gingiva():
    from synth.render import RenderWorker

    passes = {}
    for translucent in (False, True):
        data = tomllib.loads((SCENES_DIR / "test_small.toml").read_text())
        data["preset"] = "sss"
        data["render"].update({"spp": 1, "diffuse_spp": 1, "max_depth": 16, "scale": 0.125})
        data["materials"]["gingiva"]["translucent"] = translucent
        config = scene_from_dict(data)
        passes[translucent] = RenderWorker(config).render(sample_scene(config, 0))
    a, b = passes[False], passes[True]
    assert (b.labels == 1).sum() > 100
    assert np.array_equal(a.mask, b.mask)
    # where the open surface is hit the maps are the same; the slab's walls add gingiva pixels
    # (seen against the background at the ridge's ends), with a depth, never other labels
    seen = a.depth > 0
    for name in ("labels", "depth", "normals"):
        assert np.array_equal(getattr(a, name)[seen], getattr(b, name)[seen]), name
    walls = ~seen & (b.depth > 0)
    assert np.all(b.labels[walls] == 1) and np.all(b.labels[~seen & ~walls] == 0)
    gum = a.labels == 1
    assert not np.allclose(a.image_linear[gum].mean(0), b.image_linear[gum].mean(0), rtol=0.05)


def test_similarity_relation_keeps_absorption_and_reduces_scattering_to_isotropic():
    from synth.materials import sss_medium_dict, sss_medium_params
    from synth.scene_config import WetEnamel

    enamel = WetEnamel(type="wet_enamel", scattering_per_mm=6.6, anisotropy=0.68,
                       absorption_per_mm=(0.01, 0.02, 0.04))
    exact = sss_medium_params(enamel)
    reduced = sss_medium_params(enamel, similarity=True)
    assert exact["g"] == 0.68 and reduced["g"] == 0.0
    s_exact = [t * a for t, a in zip(exact["sigma_t"], exact["albedo"])]
    s_reduced = [t * a for t, a in zip(reduced["sigma_t"], reduced["albedo"])]
    assert s_reduced == pytest.approx([x * (1 - 0.68) for x in s_exact])
    absorption = lambda p: [t * (1 - a) for t, a in zip(p["sigma_t"], p["albedo"])]
    assert absorption(reduced) == pytest.approx([0.01, 0.02, 0.04])
    assert absorption(exact) == pytest.approx([0.01, 0.02, 0.04])
    assert sss_medium_dict(enamel, similarity=True)["phase"] == {"type": "hg", "g": 0.0}
    with pytest.raises(InputError, match="render.sss_similarity"):
        _config(sss_similarity="maybe")


def test_sss_samples_carry_their_dentin_cores_and_gingiva_slab():
    from synth.scene import gingiva_base

    sample = sample_scene(_translucent_config(), 0)
    assert set(sample.dentin_cores) == {sample.fdi, *sample.neighbours} and len(sample.neighbours) == 2
    # the target's core: its rendered surface moved enamel_thickness_mm inwards, tones times dentin / enamel
    core, colors = sample.dentin_cores[sample.fdi]
    mesh, tones = sample.rendered_tooth()
    enamel = sample.params["materials"]["enamel"]
    assert np.allclose(core.vertices, mesh.vertices - enamel["enamel_thickness_mm"] * mesh.vertex_normals)
    assert np.array_equal(core.faces, mesh.faces) and colors.dtype == np.float32
    ratio = np.asarray(enamel["dentin_color"]) / np.asarray(enamel["enamel_color"])
    np.testing.assert_allclose(colors, np.clip(tones * ratio, 0, 1), rtol=1e-6)
    base = gingiva_base(sample.gingiva, depth_mm=sample.params["gingiva"]["slab_depth_mm"])
    assert np.array_equal(sample.gingiva_base.vertices, base.vertices)
    # the fast preset needs neither, nor does an opaque gingiva
    fast = sample_scene(scene_from_dict(tomllib.loads((SCENES_DIR / "test_small.toml").read_text())), 0)
    assert fast.dentin_cores == {} and fast.gingiva_base is None
    data = tomllib.loads((SCENES_DIR / "test_small.toml").read_text())
    data["preset"] = "sss"
    data["materials"]["gingiva"]["translucent"] = False
    assert sample_scene(scene_from_dict(data), 0).gingiva_base is None


def test_the_renderer_refuses_an_sss_sample_without_its_sampled_geometry():
    from synth.render import RenderWorker

    config = _translucent_config()
    sample = sample_scene(config, 0)
    del sample.dentin_cores[sample.fdi]
    with pytest.raises(ValueError, match="'tooth' has no dentin core.*synth.scene.sample_scene"):
        RenderWorker(config).render(sample)
    sample = sample_scene(config, 0)
    sample.gingiva_base = None
    with pytest.raises(ValueError, match="needs the sample's gingiva_base.*synth.scene.sample_scene"):
        RenderWorker(config).render(sample)
