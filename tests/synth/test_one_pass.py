"""The one-pass image + diffuse integrator (`synth.one_pass`) against the two-pass renders, on the
test_small scene at 128x72."""

import copy
import tomllib

import numpy as np
import pytest

from synth.scene import sample_scene
from synth.scene_config import SCENES_DIR, scene_from_dict

SEEDS = 8  # independent renders per method: the spread of their means is the noise of the mean
SPP = 32
Z_MAX = 4.5  # Welch t with ~14 dof: P(|t| > 4.5) ~ 5e-4 per comparison


def _config(*, wet: bool = False, **render):
    data = tomllib.loads((SCENES_DIR / "test_small.toml").read_text())
    data["render"].update({"scale": 0.1, "spp": SPP, "diffuse_spp": SPP, **render})
    if wet:  # the wet target: a per-vertex film (clearcoat) weight, `_FilmSlot`
        data.setdefault("wetness", {}).update({"film_thickness_mm": 0.05, "droplets_per_mm2": 0.5})
    return scene_from_dict(data)


def _renders(worker, sample, seeds):
    """(seeds, H, W, 3) image_linear and diffuse_linear of `sample` rendered with each render seed."""
    images, diffuses = [], []
    for seed in seeds:
        s = copy.copy(sample)
        s.params = {**sample.params, "seeds": {**sample.params["seeds"], "render": seed}}
        passes = worker.render(s)
        images.append(passes.image_linear)
        diffuses.append(passes.diffuse_linear)
    return np.stack(images), np.stack(diffuses), passes.labels


@pytest.fixture(scope="module", params=["dry", "wet"])
def both_methods(request):
    from synth.render import RenderWorker

    config = _config(wet=request.param == "wet")
    sample = sample_scene(config, 1)
    one_pass = RenderWorker(config, one_pass=True)
    one = _renders(one_pass, sample, range(100, 100 + SEEDS))
    kind = "_FilmSlot" if request.param == "wet" else "_PrincipledSlot"
    assert type(one_pass._kinds["tooth"]).__name__ == kind
    two = _renders(RenderWorker(config, one_pass=False), sample, range(200, 200 + SEEDS))
    return one, two, sample.fdi


def _region_t(a: np.ndarray, b: np.ndarray, region: np.ndarray) -> tuple[float, float, float]:
    """Welch t of the difference of the region means of renders `a` and `b` ((seeds, H, W, 3)),
    each seed's region mean one observation (so the pixels' correlations from the distortion
    resampling are in the variance): (t, mean a, mean b)."""
    ma, mb = a[:, region].mean(axis=(1, 2)), b[:, region].mean(axis=(1, 2))
    se = np.sqrt(ma.var(ddof=1) / len(ma) + mb.var(ddof=1) / len(mb))
    return float((ma.mean() - mb.mean()) / se), float(ma.mean()), float(mb.mean())


@pytest.mark.slow
@pytest.mark.parametrize("output", ["image", "diffuse"])
def test_one_pass_means_equal_the_two_pass_means_within_the_noise(both_methods, output, tmp_path):
    (img1, dif1, labels), (img2, dif2, _), fdi = both_methods
    a, b = (img1, img2) if output == "image" else (dif1, dif2)
    regions = {"all": labels >= 0, "tooth": labels == fdi, "gingiva": labels == 1,
               "neighbours": (labels > 1) & (labels != fdi)}
    report = {}
    for name, region in regions.items():
        assert region.sum() > 50, f"region {name} has {region.sum()} pixels"
        report[name] = _region_t(a, b, region)
    # per 8x8 block of the image: the same test, with Bonferroni-sized bounds on its extremes
    H, W = labels.shape
    blocks = a[:, :H // 8 * 8, :W // 8 * 8].reshape(SEEDS, H // 8, 8, W // 8, 8, 3).mean(axis=(2, 4, 5))
    blocks2 = b[:, :H // 8 * 8, :W // 8 * 8].reshape(SEEDS, H // 8, 8, W // 8, 8, 3).mean(axis=(2, 4, 5))
    se = np.sqrt(blocks.var(0, ddof=1) / SEEDS + blocks2.var(0, ddof=1) / SEEDS)
    lit = se > 0
    t_blocks = (blocks.mean(0) - blocks2.mean(0))[lit] / se[lit]
    bad = {k: v for k, v in report.items() if abs(v[0]) > Z_MAX}
    if bad or np.abs(t_blocks).max() > 6.0 or abs(t_blocks.mean()) * np.sqrt(t_blocks.size) > Z_MAX:
        np.save(tmp_path / f"{output}_one_pass.npy", a.mean(0))
        np.save(tmp_path / f"{output}_two_pass.npy", b.mean(0))
    assert not bad, f"{output}: region (t, one-pass mean, two-pass mean) {bad}; saved in {tmp_path}"
    assert np.abs(t_blocks).max() < 6.0, f"{output}: an 8x8 block differs by t = {np.abs(t_blocks).max():.1f}"
    # the blocks' t values have mean 0 under the null: a bias shared by many blocks shows here
    assert abs(t_blocks.mean()) * np.sqrt(t_blocks.size) < Z_MAX
    # the comparison can see a bias: the two outputs differ by far more than the noise
    assert abs(_region_t(img1, dif1, labels == fdi)[0]) > 3 * Z_MAX


@pytest.mark.slow
def test_one_pass_diffuse_equals_the_image_when_every_specular_lobe_is_off():
    from synth.one_pass import render_one_pass, sync_diffuse_copy
    from synth.render import RenderWorker

    config = _config(spp=4, diffuse_spp=4)
    sample = sample_scene(config, 0)
    worker = RenderWorker(config, one_pass=True)
    worker.render(sample)  # builds the scene and the diffuse copies
    p = worker._params
    for slot in worker._slots:
        worker._kinds[slot].specular_off(p)
    p.update()
    for slot, bsdf in worker._copies.items():
        sync_diffuse_copy(p, f"{slot}.bsdf.", worker._mi.traverse(bsdf))
    image, diffuse = render_one_pass(worker._mi, worker._scene, worker._one_pass, spp=4, seed=7)
    assert image.max() > 0
    # same paths and BSDF values: f_d / pdf and the sample's weight f / pdf round alike (bitwise)
    np.testing.assert_array_equal(diffuse, image)


def test_one_pass_refuses_the_sss_preset_and_a_different_diffuse_spp():
    from synth.render import RenderWorker

    with pytest.raises(ValueError, match="one_pass renders preset 'fast'.*diffuse_spp 2"):
        RenderWorker(_config(spp=4, diffuse_spp=2), one_pass=True)
    data = tomllib.loads((SCENES_DIR / "test_small.toml").read_text())
    data["preset"] = "sss"
    with pytest.raises(ValueError, match="preset 'sss'"):
        RenderWorker(scene_from_dict(data), one_pass=True)


def test_diffuse_copy_zeroes_specular_and_clearcoat_and_refuses_other_bsdfs():
    from synth.one_pass import diffuse_copy_dict

    bsdf = {"type": "principled", "specular": 0.5, "roughness": 0.3,
            "clearcoat": {"type": "mesh_attribute", "name": "vertex_clearcoat"}}
    out = diffuse_copy_dict(bsdf)
    assert out == {"type": "principled", "specular": 0.0, "roughness": 0.3, "clearcoat": 0.0}
    assert bsdf["clearcoat"]["type"] == "mesh_attribute"  # the input is not changed
    with pytest.raises(ValueError, match="needs a 'principled' BSDF, got type 'roughdielectric'"):
        diffuse_copy_dict({"type": "roughdielectric"})


def test_one_pass_is_the_fast_presets_default_and_the_scene_can_turn_it_off():
    from synth.render import RenderWorker

    assert RenderWorker(_config(spp=4, diffuse_spp=4)).one_pass
    assert RenderWorker(_config(spp=4, diffuse_spp=None)).one_pass
    assert RenderWorker(_config(spp=4, diffuse_spp=4), spp=8).one_pass  # spp= sets both
    assert not RenderWorker(_config(spp=4, diffuse_spp=2)).one_pass    # cannot: two passes
    assert not RenderWorker(_config(spp=4, diffuse_spp=4, one_pass=False)).one_pass
    assert not RenderWorker(_config(spp=4, diffuse_spp=4, one_pass=True), one_pass=False).one_pass
    data = tomllib.loads((SCENES_DIR / "test_small.toml").read_text())
    data["preset"] = "sss"
    assert not RenderWorker(scene_from_dict(data)).one_pass


def test_scene_refuses_one_pass_where_it_cannot_render():
    from synth.core.errors import InputError

    with pytest.raises(InputError, match="render.one_pass = true renders the 'fast' preset.*diffuse_spp 2"):
        _config(spp=4, diffuse_spp=2, one_pass=True)
    data = tomllib.loads((SCENES_DIR / "test_small.toml").read_text())
    data["preset"] = "sss"
    data["render"]["one_pass"] = True
    with pytest.raises(InputError, match="got preset 'sss'"):
        scene_from_dict(data)
