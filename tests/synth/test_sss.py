"""The `sss` preset: volumetric enamel (volpath), its diffuse pass and the OIDN denoiser, at 320x180."""

import tomllib

import cv2
import numpy as np
import pytest

from synth.errors import InputError
from synth.scene import SCENES_DIR, load_scene, sample_scene, scene_from_dict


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

    from synth.render import _register_boundary

    _register_boundary(mi, dr)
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
    # the raw volpath estimate is heavy-tailed (DESIGN.md): compare with a 16-spp raw render
    raw = RenderWorker(_config(spp=16, diffuse_spp=1)).render(sample).image_linear
    assert abs(img.mean() / raw[m].mean() - 1) < 0.35
    # and the 2-spp denoised image is smoother than the 16-spp raw one (neighbouring-pixel steps)
    step = lambda x: np.abs(np.diff(x, axis=1))[m[:, 1:] & m[:, :-1]].mean()
    assert step(passes.image_linear) < step(raw)
