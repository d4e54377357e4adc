"""The onnx highlight method (recon.highlight_methods.onnx_method) on tiny graphs built with
onnx.helper, whose outputs are known exactly, and the shipped toothbench-cnn model (its contract, and
its verdict against `none` and Telea inpainting on renders it was not trained on)."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("onnxruntime")
onnx = pytest.importorskip("onnx")
from onnx import TensorProto, helper, numpy_helper  # noqa: E402

from eval.highlight import score_dataset  # noqa: E402
from eval.suite_config import set_scene_field  # noqa: E402
from recon.highlight import parse_highlight_method, remove_highlights  # noqa: E402
from recon.highlight_methods.onnx_method import SHIPPED_MODELS, parse_onnx_spec  # noqa: E402
from synth.core.errors import InputError  # noqa: E402
from synth.core.paths import read_toml  # noqa: E402
from synth.generation import generate  # noqa: E402
from synth.scene_config import SCENES_DIR, scene_from_dict  # noqa: E402


def _save(tmp_path, nodes, *, name="m", in_shape=(1, 3, "h", "w"), out_shape=None, inits=(),
          inputs=None, dtype=TensorProto.FLOAT, metadata=None):
    graph = helper.make_graph(
        nodes, name, inputs or [helper.make_tensor_value_info("x", dtype, list(in_shape))],
        [helper.make_tensor_value_info("y", dtype, list(out_shape or in_shape))], list(inits))
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    if metadata:
        helper.set_model_props(model, metadata)
    onnx.checker.check_model(model)
    path = tmp_path / f"{name}.onnx"
    onnx.save(model, str(path))
    return path


def _identity(tmp_path, **kw):
    return _save(tmp_path, [helper.make_node("Identity", ["x"], ["y"])], name="identity", **kw)


def _scale(tmp_path, gains, *, layout="nchw", **kw):
    shape = (1, 3, 1, 1) if layout == "nchw" else (1, 1, 1, 3)
    k = numpy_helper.from_array(np.asarray(gains, np.float32).reshape(shape), "k")
    in_shape = (1, 3, "h", "w") if layout == "nchw" else (1, "h", "w", 3)
    return _save(tmp_path, [helper.make_node("Mul", ["x", "k"], ["y"])], name=f"scale_{layout}",
                 in_shape=in_shape, inits=[k], **kw)


def _image(h=30, w=44, seed=0):
    rng = np.random.default_rng(seed)
    image = rng.integers(0, 256, (h, w, 3)).astype(np.uint8)
    mask = np.zeros((h, w), bool)
    mask[4:-4, 6:-6] = True
    return image, mask


def test_identity_graph_returns_the_image_exactly(tmp_path):
    image, mask = _image()
    path = _identity(tmp_path)
    result = remove_highlights(image, mask, method=f"onnx:{path}")
    assert np.array_equal(result.image, image) and not result.detected.any()
    # sRGB -> linear -> model -> sRGB is exact on 8-bit values too
    linear = remove_highlights(image, mask, method="onnx", model=path, linear=True)
    assert np.array_equal(linear.image, image)


@pytest.mark.parametrize("layout", ["nchw", "nhwc"])
def test_a_per_channel_scale_gives_the_known_output_in_either_layout_and_range(tmp_path, layout):
    image, mask = _image()
    gains = np.array([1.0, 0.5, 0.25])
    expected = image.copy()
    expected[mask] = np.rint(image[mask] * gains).astype(np.uint8)
    path = _scale(tmp_path, gains, layout=layout)
    for value_range in ("0-1", "0-255"):
        result = remove_highlights(image, mask, method=f"onnx:{path} layout={layout} range={value_range}")
        assert np.array_equal(result.image, expected), value_range
    # outside the mask the input comes back untouched; a halved blue and quartered green show as
    # luminance drops above 20 % on the bright pixels only
    assert np.array_equal(result.image[~mask], image[~mask])
    assert result.detected.any() and not result.detected[~mask].any()


def test_the_layout_declared_in_the_model_metadata_is_used_and_an_option_overrides_it(tmp_path):
    image, mask = _image()
    path = _scale(tmp_path, [0.5, 0.5, 0.5], layout="nhwc", metadata={"toothbench.layout": "nhwc",
                                                                      "toothbench.range": "0-255"})
    result = remove_highlights(image, mask, method=f"onnx:{path}")
    assert np.array_equal(result.image[mask], np.rint(image[mask] * 0.5).astype(np.uint8))
    assert result.params["layout"] == "nhwc" and result.params["range"] == "0-255"
    with pytest.raises(InputError, match="axis 1 for layout=nchw; expected 3 .*give layout=nhwc"):
        remove_highlights(image, mask, method=f"onnx:{path} layout=nchw")


def test_tiles_meet_without_seams_and_fixed_size_models_are_tiled(tmp_path):
    image, mask = _image(50, 70)
    mask[:] = True
    box = numpy_helper.from_array(np.full((3, 1, 3, 3), 1 / 9, np.float32), "k")
    blur = [helper.make_node("Conv", ["x", "k"], ["y"], group=3, kernel_shape=[3, 3], pads=[1, 1, 1, 1])]
    path = _save(tmp_path, blur, name="blur", inits=[box])
    whole = remove_highlights(image, mask, method=f"onnx:{path}").image.astype(int)
    tiled = remove_highlights(image, mask, method=f"onnx:{path}", tile_px=24, overlap_px=4).image.astype(int)
    # inside, every output pixel sees the same 3x3 neighbourhood (the frame's border: zero padding in
    # one run, reflected context in tiles)
    assert np.abs(whole - tiled)[1:-1, 1:-1].max() <= 1
    fixed = _save(tmp_path, blur, name="blur32", in_shape=(1, 3, 32, 32), inits=[box])
    again = remove_highlights(image, mask, method=f"onnx:{fixed}", overlap_px=4).image.astype(int)
    assert np.abs(whole - again)[1:-1, 1:-1].max() <= 1
    with pytest.raises(InputError, match="fixed at 32x32; leave tile_px out"):
        remove_highlights(image, mask, method=f"onnx:{fixed}", tile_px=16)
    with pytest.raises(InputError, match="overlap_px=12 leaves nothing"):
        remove_highlights(image, mask, method=f"onnx:{path}", tile_px=24, overlap_px=12)


def test_pad_multiple_serves_a_model_that_needs_sizes_of_a_multiple(tmp_path):
    image, mask = _image(30, 30)
    nodes = [helper.make_node("SpaceToDepth", ["x"], ["s"], blocksize=4),
             helper.make_node("DepthToSpace", ["s"], ["y"], blocksize=4, mode="DCR")]
    path = _save(tmp_path, nodes, name="blocks")
    with pytest.raises(InputError, match="run failed on a \\(1, 3, 30, 30\\) float32 input.*pad_multiple"):
        remove_highlights(image, mask, method=f"onnx:{path}")
    result = remove_highlights(image, mask, method=f"onnx:{path} pad_multiple=4")
    assert np.array_equal(result.image, image)


def test_parse_onnx_spec_reads_path_and_options():
    assert parse_onnx_spec("m.onnx layout=nhwc range=0-255 pad_multiple=8 linear=true") == {
        "model": "m.onnx", "layout": "nhwc", "range": "0-255", "pad_multiple": 8, "linear": True}
    assert parse_onnx_spec("'my model.onnx'") == {"model": "my model.onnx"}
    assert parse_highlight_method("onnx:m.onnx tile_px=64") == ("onnx", {"model": "m.onnx", "tile_px": 64})
    with pytest.raises(InputError, match="names no model"):
        parse_onnx_spec("  ")
    with pytest.raises(InputError, match="'nhwc' is not KEY=VALUE"):
        parse_onnx_spec("m.onnx nhwc")


def test_onnx_errors_name_the_problem(tmp_path):
    image, mask = _image()
    with pytest.raises(InputError, match="not found; give the path of an .onnx file"):
        remove_highlights(image, mask, method=f"onnx:{tmp_path / 'nope.onnx'}")
    with pytest.raises(InputError, match="needs a model"):
        remove_highlights(image, mask, method="onnx")
    bad = tmp_path / "bad.onnx"
    bad.write_bytes(b"not a model")
    with pytest.raises(InputError, match="could not be loaded by onnxruntime"):
        remove_highlights(image, mask, method=f"onnx:{bad}")
    identity = [helper.make_node("Identity", ["x"], ["y"])]
    rank3 = _save(tmp_path, identity, name="rank3", in_shape=(3, "h", "w"))
    with pytest.raises(InputError, match="rank 3\\); expected rank 4, \\(1, 3, H, W\\) for layout=nchw"):
        remove_highlights(image, mask, method=f"onnx:{rank3}")
    grey = _save(tmp_path, identity, name="grey", in_shape=(1, 1, "h", "w"))
    with pytest.raises(InputError, match="1 channels at axis 1"):
        remove_highlights(image, mask, method=f"onnx:{grey}")
    two = _save(tmp_path, [helper.make_node("Add", ["x", "z"], ["y"])], name="two",
                inputs=[helper.make_tensor_value_info(n, TensorProto.FLOAT, [1, 3, "h", "w"]) for n in "xz"])
    with pytest.raises(InputError, match="has 2 inputs \\['x', 'z'\\]; name the image one with input_name"):
        remove_highlights(image, mask, method=f"onnx:{two}")
    crop = _save(tmp_path, [helper.make_node("AveragePool", ["x"], ["y"], kernel_shape=[3, 3])],
                 name="shrinks", out_shape=(1, 3, "h2", "w2"))
    with pytest.raises(InputError, match="expected the input's shape"):
        remove_highlights(image, mask, method=f"onnx:{crop}")
    ident = _identity(tmp_path)
    for spec, match in ((f"onnx:{ident} layout=chw", "layout='chw'; expected one of"),
                        (f"onnx:{ident} range=0-100", "range='0-100'"),
                        (f"onnx:{ident} pad_multiple=0", "at least 1"),
                        (f"onnx:{ident} linear=maybe", "expected true or false"),
                        (f"onnx:{ident} tile_px=30 pad_multiple=4", "not multiples of pad_multiple=4"),
                        (f"onnx:{ident} colour=1", "unexpected keyword")):
        with pytest.raises(InputError, match=match):
            remove_highlights(image, mask, method=spec)
    u8 = _save(tmp_path, [helper.make_node("Identity", ["x"], ["y"])], name="u8", dtype=TensorProto.UINT8)
    with pytest.raises(InputError, match="is uint8; give range=0-255"):
        remove_highlights(image, mask, method=f"onnx:{u8}")
    assert np.array_equal(remove_highlights(image, mask, method=f"onnx:{u8} range=0-255").image, image)


def test_the_shipped_cnn_is_small_declares_its_layout_and_keeps_the_size():
    path = SHIPPED_MODELS["toothbench-cnn"]
    assert path.stat().st_size < 5e6
    props = {p.key: p.value for p in onnx.load(str(path)).metadata_props}
    assert props["toothbench.layout"] == "nchw" and props["toothbench.range"] == "0-1"
    image, mask = _image(37, 53)
    result = remove_highlights(image, mask, method="toothbench-cnn")
    assert result.image.shape == image.shape and result.method == "toothbench-cnn"
    assert np.array_equal(result.image[~mask], image[~mask])


@pytest.mark.slow
def test_the_shipped_cnn_beats_none_and_telea_on_renders_it_was_not_trained_on(tmp_path):
    # seed 300 of the training scene (test_small at 640x360; trained on seeds 100-103, scored in the
    # README on 200-201): the verdict the README gives, on two more samples
    data = read_toml(SCENES_DIR / "test_small.toml")
    set_scene_field(data, "render.scale", 0.5, what="test")
    generate(scene_from_dict(data, source="test_small"), tmp_path / "ds", n=2, seed=300)
    scores = {m: score_dataset(tmp_path / "ds", method=m).summary()
              for m in ("none", "telea", "toothbench-cnn")}
    cnn, none, telea = scores["toothbench-cnn"], scores["none"], scores["telea"]
    assert cnn["psnr_db"] > none["psnr_db"] + 2.0, scores
    assert cnn["psnr_highlight_db"] > none["psnr_highlight_db"] + 3.0, scores
    assert cnn["ciede2000"] < none["ciede2000"], scores
    assert cnn["psnr_db"] > telea["psnr_db"] + 0.5, scores
