"""recon.sam against small ONNX graphs with the signatures of segment-anything's exports.

The graphs are built here with onnx's helper API. The stand-in encoder average-pools the
preprocessed 1024x1024 input to 64x64 and repeats its three channels over 256 (so the embedding
shows exactly what was fed); the stand-in decoders draw their candidate masks from known geometry
in SAM's 1024 frame (discs about the prompt point, or the embedding's first channel) and
post-process them as segment-anything's export does (x4 bilinear up-sampling, crop to the resized
image, bilinear resize to orig_im_size), with iou_predictions set by the test.
"""

import json
import sys

import numpy as np
import pytest

onnx = pytest.importorskip("onnx", reason="the sam tests build ONNX graphs: pip install 'toothbench[sam]'")
pytest.importorskip("onnxruntime", reason="the sam segmenter needs onnxruntime: pip install 'toothbench[sam]'")

from onnx import TensorProto, helper, numpy_helper

from recon.reconstruction import parse_options
from recon.sam import (PIXEL_MEAN, PIXEL_STD, SamSegmenter, load_segmenter, preprocess, resized_size,
                       to_model_frame)
from recon.segmentation import segment
from synth.core.errors import InputError
from synth.core.transform import Similarity

F = TensorProto.FLOAT


def _const(name, array, dtype=np.float32):
    return helper.make_node("Constant", [], [name], value=numpy_helper.from_array(np.asarray(array, dtype),
                                                                                   name))


def _save(nodes, inputs, outputs, path):
    graph = helper.make_graph(nodes, path.stem, inputs, outputs)
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8  # readable by onnxruntime 1.16 as well
    onnx.checker.check_model(model)
    onnx.save(model, str(path))
    return path


def _encoder(path, *, input_name="x", output_name="image_embeddings", channels=256, batch=1, raw=False):
    """A stand-in image encoder: 16x16 average pooling, then channel c = input channel c % 3."""
    weight = np.zeros((channels, 3, 1, 1), np.float32)
    weight[np.arange(channels), np.arange(channels) % 3] = 1.0
    nodes = [_const("w", weight)]
    if raw:  # (h, w, 3) resized RGB in, SAM's normalisation and padding inside the graph
        nodes += [_const("mean", PIXEL_MEAN), _const("std", PIXEL_STD),
                  helper.make_node("Sub", [input_name, "mean"], ["centred"]),
                  helper.make_node("Div", ["centred", "std"], ["normed"]),
                  helper.make_node("Transpose", ["normed"], ["chw"], perm=[2, 0, 1]),
                  _const("ax0", [0], np.int64), helper.make_node("Unsqueeze", ["chw", "ax0"], ["nchw"]),
                  helper.make_node("Shape", ["nchw"], ["shape"]),
                  _const("full", [1, 3, 1024, 1024], np.int64),
                  helper.make_node("Sub", ["full", "shape"], ["after"]),
                  _const("before", [0, 0, 0, 0], np.int64),
                  helper.make_node("Concat", ["before", "after"], ["pads"], axis=0),
                  helper.make_node("Pad", ["nchw", "pads"], ["padded"])]
        image = helper.make_tensor_value_info(input_name, F, ["h", "w", 3])
        pooled_from = "padded"
    else:
        image = helper.make_tensor_value_info(input_name, F, [batch, 3, 1024, 1024])
        pooled_from = input_name
    nodes += [helper.make_node("AveragePool", [pooled_from], ["pooled"], kernel_shape=[16, 16],
                               strides=[16, 16]),
              helper.make_node("Conv", ["pooled", "w"], [output_name])]
    out = helper.make_tensor_value_info(output_name, F, [batch, channels, 64, 64])
    return _save(nodes, [image], [out], path)


def _decoder_inputs():
    return [helper.make_tensor_value_info("image_embeddings", F, [1, 256, 64, 64]),
            helper.make_tensor_value_info("point_coords", F, [1, "num_points", 2]),
            helper.make_tensor_value_info("point_labels", F, [1, "num_points"]),
            helper.make_tensor_value_info("mask_input", F, [1, 1, 256, 256]),
            helper.make_tensor_value_info("has_mask_input", F, [1]),
            helper.make_tensor_value_info("orig_im_size", F, [2])]


def _postprocess(k, scores, *, output_names=("masks", "iou_predictions", "low_res_masks")):
    """segment-anything's mask post-processing of "low" (1, k, 256, 256), and the outputs."""
    masks, iou, low = output_names
    nodes = [_const("x4", [1, 1, 4, 4]),
             helper.make_node("Resize", ["low", "", "x4"], ["up"], mode="linear",
                              coordinate_transformation_mode="half_pixel"),
             helper.make_node("ReduceMax", ["orig_im_size"], ["longest"], keepdims=1),
             _const("side", [1024.0]), _const("half", [0.5]),
             helper.make_node("Div", ["side", "longest"], ["scale"]),
             helper.make_node("Mul", ["orig_im_size", "scale"], ["scaled"]),
             helper.make_node("Add", ["scaled", "half"], ["rounded"]),
             helper.make_node("Floor", ["rounded"], ["pre_f"]),
             helper.make_node("Cast", ["pre_f"], ["pre"], to=TensorProto.INT64),
             _const("zeros2", [0, 0], np.int64), _const("axes23", [2, 3], np.int64),
             helper.make_node("Slice", ["up", "zeros2", "pre", "axes23"], ["cropped"]),
             helper.make_node("Cast", ["orig_im_size"], ["orig_i"], to=TensorProto.INT64),
             _const("lead", [1, k], np.int64),
             helper.make_node("Concat", ["lead", "orig_i"], ["sizes"], axis=0),
             helper.make_node("Resize", ["cropped", "", "", "sizes"], [masks], mode="linear",
                              coordinate_transformation_mode="half_pixel"),
             _const(iou, np.asarray(scores, np.float32)[None]),
             helper.make_node("Identity", ["low"], [low])]
    outputs = [helper.make_tensor_value_info(masks, F, [1, k, "H", "W"]),
               helper.make_tensor_value_info(iou, F, [1, k]),
               helper.make_tensor_value_info(low, F, [1, k, 256, 256])]
    return nodes, outputs


def _disc_decoder(path, radii, signs, scores, *, gain=1.0, **names):
    """Candidate k: logit = gain * sign_k * (radius_k - |q - p|) in the 1024 frame, p the first point.

    A positive sign gives a disc of radius_k about the prompt, a negative one its complement (which
    does not hold the prompt).
    """
    k = len(radii)
    j, i = np.meshgrid(np.arange(256), np.arange(256))
    grid = np.stack([4 * j + 1.5, 4 * i + 1.5], axis=-1)  # low-res pixel centres in the 1024 frame
    nodes = [_const("grid", grid), _const("radii", np.reshape(radii, (k, 1, 1))),
             _const("signs", gain * np.reshape(signs, (k, 1, 1))),
             _const("s0", [0], np.int64), _const("e1", [1], np.int64), _const("a1", [1], np.int64),
             helper.make_node("Slice", ["point_coords", "s0", "e1", "a1"], ["p"]),
             helper.make_node("Sub", ["grid", "p"], ["diff"]),
             helper.make_node("Mul", ["diff", "diff"], ["sq"]),
             _const("a2", [2], np.int64),
             helper.make_node("ReduceSum", ["sq", "a2"], ["d2"], keepdims=0),
             helper.make_node("Sqrt", ["d2"], ["d"]),
             helper.make_node("Sub", ["radii", "d"], ["inside"]),
             helper.make_node("Mul", ["signs", "inside"], ["low3"]),
             helper.make_node("Unsqueeze", ["low3", "s0"], ["low"])]
    post, outputs = _postprocess(k, scores, **names)
    return _save(nodes + post, _decoder_inputs(), outputs, path)


def _bright_decoder(path, thresholds, scores, *, gain=4.0):
    """Candidate k: logit = gain * (embedding channel 0 - threshold_k), up-sampled from 64x64."""
    k = len(thresholds)
    nodes = [_const("s0", [0], np.int64), _const("e1", [1], np.int64), _const("a1", [1], np.int64),
             helper.make_node("Slice", ["image_embeddings", "s0", "e1", "a1"], ["red"]),
             _const("x4e", [1, 1, 4, 4]),
             helper.make_node("Resize", ["red", "", "x4e"], ["red256"], mode="linear",
                              coordinate_transformation_mode="half_pixel"),
             _const("t", np.reshape(thresholds, (1, k, 1, 1))), _const("g", [gain]),
             helper.make_node("Sub", ["red256", "t"], ["above"]),
             helper.make_node("Mul", ["above", "g"], ["low"])]
    post, outputs = _postprocess(k, scores)
    return _save(nodes + post, _decoder_inputs(), outputs, path)


# Four outputs, as segment-anything's default export: output 0 (the single-mask token, dropped) has
# the best score; output 3 scores best of the three multimask outputs but does not hold the prompt.
RADII, SIGNS, SCORES = [128.0, 32.0, 64.0, 48.0], [1, 1, 1, -1], [0.99, 0.70, 0.85, 0.95]


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    folder = tmp_path_factory.mktemp("sam")
    return {"encoder": _encoder(folder / "encoder.onnx"),
            "decoder": _disc_decoder(folder / "decoder.onnx", RADII, SIGNS, SCORES, gain=0.125)}


def _image(h=240, w=320, colour=(10, 100, 250)):
    return np.full((h, w, 3), colour, np.uint8)


def test_prompt_maps_into_the_1024_frame_as_computed_by_hand():
    # 1280x720: scale 1024/1280 = 0.8 exactly, resized to 576x1024
    assert resized_size(720, 1280) == (576, 1024)
    np.testing.assert_allclose(to_model_frame([[640, 360]], 720, 1280), [[512, 288]])
    # 500x333: 1024/500 = 2.048, 333 * 2.048 = 681.98 -> 682 rows; x * 1024/500, y * 682/333
    assert resized_size(333, 500) == (682, 1024)
    np.testing.assert_allclose(to_model_frame([[100.5, 200.25]], 333, 500),
                               [[205.824, 136570.5 / 333]], rtol=1e-6)


def test_encoder_input_is_normalised_and_padded_at_the_bottom(files):
    sam = SamSegmenter(files["encoder"], files["decoder"])
    embedding = sam.embed(_image())  # 240x320 -> 768x1024: rows 768.. are padding, 48.. pooled
    assert embedding.shape == (1, 256, 64, 64)
    expected = (np.array([10, 100, 250]) - PIXEL_MEAN) / PIXEL_STD
    for c in (0, 1, 2, 3, 255):
        np.testing.assert_allclose(embedding[0, c, :48], expected[c % 3], rtol=1e-5)
    assert np.all(embedding[0, :, 48:] == 0)
    direct = preprocess(_image())
    assert direct.shape == (1, 3, 1024, 1024) and np.all(direct[..., 768:, :] == 0)


def test_the_best_scored_candidate_holding_the_prompt_is_chosen_and_thresholded(files):
    sam = SamSegmenter(files["encoder"], files["decoder"])
    prompt = (150.0, 100.0)
    found = sam.predict(_image(), prompt)
    # output 0 is dropped, output 3 (score 0.95) does not hold the prompt: output 2 (0.85) it is
    assert list(found.candidates) == [1, 2, 3] and found.index == 2 and found.score == pytest.approx(0.85)
    np.testing.assert_array_equal(found.mask, 1 / (1 + np.exp(-found.logits[2].astype(np.float64))) > 0.5)
    # a disc of 64 px in the 1024 frame (scale s = 3.2) about the prompt: radius 20 px. Its centre:
    # the prompt is scaled as segment-anything's ResizeLongestSide.apply_coords does (x s, no
    # half-pixel shift), while the mask post-processing resizes half-pixel-centred, so the disc is
    # centred on the pixel whose centre maps to x s: (x s + 0.5) / s - 0.5 = x - 0.34 px here.
    ys, xs = np.nonzero(found.mask)
    centre = (np.array(prompt) * 3.2 + 0.5) / 3.2 - 0.5
    np.testing.assert_allclose([xs.mean(), ys.mean()], centre, atol=0.05)
    assert np.sqrt(found.mask.sum() / np.pi) == pytest.approx(20.0, abs=0.5)
    # tau on sigmoid(logit): logit(0.9) = 2.197 is 17.6 px of the 1024 frame at gain 1/8
    strict = sam.predict(_image(), prompt, tau=0.9)
    np.testing.assert_array_equal(strict.mask, 1 / (1 + np.exp(-strict.logits[2].astype(np.float64))) > 0.9)
    assert np.sqrt(strict.mask.sum() / np.pi) == pytest.approx((64 - 8 * np.log(9)) / 3.2, abs=0.5)


def test_three_and_single_mask_exports_consider_every_output(files, tmp_path):
    three = _disc_decoder(tmp_path / "three.onnx", RADII[1:], SIGNS[1:], SCORES[1:], gain=0.125)
    found = SamSegmenter(files["encoder"], three).predict(_image(), (150, 100))
    assert list(found.candidates) == [0, 1, 2] and found.index == 1
    single = _disc_decoder(tmp_path / "single.onnx", [64.0], [1], [0.5])
    assert SamSegmenter(files["encoder"], single).predict(_image(), (150, 100)).index == 0


def test_the_prompt_and_a_padding_point_reach_the_decoder(files):
    sam = SamSegmenter(files["encoder"], files["decoder"])
    feeds = []

    class Spy:
        def __init__(self, session):
            self.session = session

        def run(self, names, feed):
            feeds.append(feed)
            return self.session.run(names, feed)

    sam._decoder = Spy(sam._decoder)
    sam.predict(_image(), (150.0, 100.0))
    feed = feeds[0]
    np.testing.assert_allclose(feed["point_coords"], [[[480.0, 320.0], [0.0, 0.0]]])
    np.testing.assert_array_equal(feed["point_labels"], [[1.0, -1.0]])
    np.testing.assert_array_equal(feed["orig_im_size"], [240.0, 320.0])
    assert feed["mask_input"].shape == (1, 1, 256, 256) and not feed["mask_input"].any()
    assert feed["has_mask_input"].shape == (1,) and feed["has_mask_input"][0] == 0
    assert all(v.dtype == np.float32 for v in feed.values())


def test_a_second_prompt_on_the_same_image_reuses_its_embedding(files):
    sam = SamSegmenter(files["encoder"], files["decoder"])
    first = sam.predict(_image(), (150, 100))
    second = sam.predict(_image(), (60, 60))
    assert sam.n_encoded == 1 and not first.from_cache and second.from_cache
    sam.predict(_image(colour=(200, 10, 10)), (150, 100))
    assert sam.n_encoded == 2
    assert load_segmenter(files["encoder"], files["decoder"]) is load_segmenter(files["encoder"],
                                                                                files["decoder"])


@pytest.mark.parametrize("names", [("x", "image_embeddings"), ("image", "embeddings"),
                                   ("images", "embeddings"), ("input_image", "image_embeddings")])
def test_encoder_names_are_read_from_the_file(files, tmp_path, names):
    path = _encoder(tmp_path / "enc.onnx", input_name=names[0], output_name=names[1], batch="batch")
    embedding = SamSegmenter(path, files["decoder"]).embed(_image())
    np.testing.assert_allclose(embedding, SamSegmenter(files["encoder"], files["decoder"]).embed(_image()))


def test_encoder_with_preprocessing_inside_gets_the_resized_image(files, tmp_path):
    path = _encoder(tmp_path / "raw.onnx", input_name="input_image", raw=True)
    image = np.random.default_rng(0).integers(0, 256, (240, 320, 3), dtype=np.uint8)
    np.testing.assert_allclose(SamSegmenter(path, files["decoder"]).embed(image),
                               SamSegmenter(files["encoder"], files["decoder"]).embed(image), atol=1e-4)


def test_segment_uses_sam_and_records_its_score(files):
    sam = load_segmenter(files["encoder"], files["decoder"])
    result = segment(_image(), method="sam", prompt=(150, 100), sam=sam, degrade_px=2)
    assert result.method == "sam" and result.score == pytest.approx(0.85)
    assert np.sqrt(result.mask.sum() / np.pi) == pytest.approx(22.0, abs=0.6)
    with pytest.raises(InputError, match="sam segmenter needs a SAM model"):
        segment(_image(), method="sam", prompt=(150, 100))
    with pytest.raises(InputError, match="sam segmenter needs a prompt point"):
        segment(_image(), method="sam", sam=sam)


def test_bad_files_and_signatures_are_named(files, tmp_path):
    with pytest.raises(InputError, match="nothing.onnx: no such file"):
        SamSegmenter(tmp_path / "nothing.onnx", files["decoder"])
    garbage = tmp_path / "garbage.onnx"
    garbage.write_bytes(b"not an onnx model")
    with pytest.raises(InputError, match="garbage.onnx could not be loaded"):
        SamSegmenter(files["encoder"], garbage)
    with pytest.raises(InputError, match=r"image encoder .*decoder.onnx.*point_coords"):
        SamSegmenter(files["decoder"], files["decoder"])
    with pytest.raises(InputError, match=r"prompt decoder .*encoder.onnx: expected inputs"):
        SamSegmenter(files["encoder"], files["encoder"])
    renamed = _disc_decoder(tmp_path / "renamed.onnx", [64.0], [1], [0.5],
                            output_names=("masks", "scores", "low_res_masks"))
    with pytest.raises(InputError, match=r"renamed.onnx.*iou_predictions.*outputs masks .*scores"):
        SamSegmenter(files["encoder"], renamed)
    narrow = _encoder(tmp_path / "narrow.onnx", channels=128)
    with pytest.raises(InputError, match=r"narrow.onnx gave an embedding of shape \(1, 128, 64, 64\).*"
                                         r"expects \(1, 256, 64, 64\)"):
        SamSegmenter(narrow, files["decoder"]).embed(_image())


def test_no_candidate_holding_the_prompt_and_bad_arguments_are_errors(files, tmp_path):
    outside = _disc_decoder(tmp_path / "outside.onnx", [32.0, 48.0, 64.0], [-1, -1, -1], [0.5, 0.6, 0.7])
    sam = SamSegmenter(files["encoder"], outside)
    with pytest.raises(InputError, match=r"no candidate mask contains the prompt point \(150, 100\)"):
        sam.predict(_image(), (150, 100))
    with pytest.raises(InputError, match="tau 1.5"):
        SamSegmenter(files["encoder"], files["decoder"], tau=1.5)
    with pytest.raises(InputError, match="outside the 320x240 image"):
        sam.predict(_image(), (320, 10))
    with pytest.raises(InputError, match=r"expected \(H, W, 3\) uint8"):
        sam.embed(np.zeros((240, 320), np.uint8))


def test_missing_onnxruntime_names_the_extra(files, monkeypatch):
    monkeypatch.setitem(sys.modules, "onnxruntime", None)
    with pytest.raises(ImportError, match=r"pip install 'toothbench\[sam\]'"):
        SamSegmenter(files["encoder"], files["decoder"])


def test_reconstruction_options_select_sam_and_need_both_files(files):
    opts = parse_options("proposed", {"segmenter": "sam", "sam_encoder": str(files["encoder"]),
                                      "sam_decoder": str(files["decoder"]), "sam_tau": 0.6})
    assert opts.sam_encoder == files["encoder"] and opts.sam_tau == 0.6
    with pytest.raises(InputError, match="segmenter='sam' needs sam_encoder and sam_decoder"):
        parse_options("proposed", {"segmenter": "sam"})
    with pytest.raises(InputError, match="needs sam_decoder: "):
        parse_options("proposed", {"segmenter": "sam", "sam_encoder": "e.onnx"})
    with pytest.raises(InputError, match="sam_tau"):
        parse_options("proposed", {"sam_tau": 1.0})


@pytest.fixture(scope="module")
def tooth_case(tmp_path_factory):
    """A coarse procedural 26 as a one-mode SSM, seen through a quarter-size distortion-free camera
    (keeps the reconstruction fast), as a flat bright tooth on a dark background."""
    from recon.align import render_silhouette
    from recon.ssm.model import SSM, save_ssm, stability
    from synth.core.camera import OV9734_K, Camera, paper_view
    from synth.core.dataset import encode
    from synth.teeth.procedural import procedural_crown

    mesh = procedural_crown(26, seed=0, resolution_mm=0.5).mesh
    n = len(mesh.vertices)
    sigma = np.full(n, 0.05)
    sigma_norm, weights = stability(sigma)
    ssm = SSM(fdi=26, mean=np.asarray(mesh.vertices), modes=np.linalg.qr(np.ones((3 * n, 1)))[0],
              variances=np.array([0.01]), faces=np.asarray(mesh.faces), sigma=sigma, sigma_norm=sigma_norm,
              weights=weights, z_th=float(np.percentile(mesh.vertices[:, 2], 70)),
              l0_mm=float(np.linalg.norm(mesh.extents)), provenance={"test": True})
    K = OV9734_K.copy()
    K[:2] /= 4
    camera = Camera(320, 180, K, np.zeros(5), paper_view(1))
    pose = Similarity(1.0, camera.T_cam_world[:3, :3], camera.T_cam_world[:3, 3])
    mask = render_silhouette(ssm.mean, ssm.faces, K, pose, (camera.height, camera.width))
    image = np.full((camera.height, camera.width, 3), 40, np.uint8)
    image[mask] = 200
    folder = tmp_path_factory.mktemp("tooth")
    sample = folder / "sample"
    sample.mkdir()
    (sample / "image.png").write_bytes(encode("image.png", image))
    (sample / "mask.png").write_bytes(encode("mask.png", (mask * 255).astype(np.uint8)))
    camera.save(sample / "camera.json")
    save_ssm(ssm, folder / "ssm26.npz")
    # candidates: the bright region at three thresholds of the embedding's red channel, the middle
    # one (between the tooth's and the background's normalised red) scored best
    decoder = _bright_decoder(folder / "decoder.onnx", [-1.0, 0.0, 1.0], [0.6, 0.9, 0.7])
    return {"sample": sample, "ssm": folder / "ssm26.npz", "mask": mask, "encoder": _encoder(folder / "enc.onnx"),
            "decoder": decoder}


def test_registered_method_reconstructs_with_sam_options_from_a_suite_case(tooth_case, tmp_path):
    from recon.method_registry import SampleInputs
    from recon.methods import get_method

    options = {"ssm": str(tooth_case["ssm"]), "segmenter": "sam", "sam_encoder": str(tooth_case["encoder"]),
               "sam_decoder": str(tooth_case["decoder"])}
    result = get_method("mean-shape")(SampleInputs.from_folder(tooth_case["sample"], tooth=26),
                                      tmp_path / "pred.ply", options=options)
    info = json.loads(json.dumps(result.info))
    assert info["options"]["segmenter"] == "sam"
    assert info["options"]["sam_decoder"] == str(tooth_case["decoder"])
    assert info["iou"] > 0.85 and (tmp_path / "pred.ply").is_file()


def test_reconstruct_cli_passes_the_sam_files(tooth_case, tmp_path, monkeypatch, capsys):
    import recon.commands
    import recon.reconstruction
    from synth.cli import main

    seen = {}

    def fake(image, camera, ssm, *, method, options, oracle_mask, prompt):
        seen.update(options)
        return recon.reconstruction.parse_options(method, options)  # stop here: the options are what counts

    monkeypatch.setattr(recon.commands, "reconstruct", fake)
    args = ["reconstruct", str(tooth_case["sample"]), "--ssm", str(tooth_case["ssm"]),
            "--out", str(tmp_path / "p.ply")]
    with pytest.raises(AttributeError):  # the fake returns options, not a Reconstruction
        main(args + ["--sam-encoder", str(tooth_case["encoder"]), "--sam-decoder", str(tooth_case["decoder"]),
                     "--set", "sam_tau=0.7"])
    assert seen == {"segmenter": "sam", "sam_encoder": str(tooth_case["encoder"]),
                    "sam_decoder": str(tooth_case["decoder"]), "sam_tau": 0.7}
    monkeypatch.undo()
    assert main(args + ["--segmenter", "sam"]) == 2
    assert "needs sam_encoder and sam_decoder" in capsys.readouterr().err
