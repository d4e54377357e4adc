"""Segment Anything (SAM) through onnxruntime: the seed paper's segmenter ("Surgical tooth segmentation").

SAM comes as two ONNX files in the standard export layout, given by the user (weights are not shipped):

- the image encoder, run once per image (its embedding is cached): one float32 input, either
  ``(1, 3, 1024, 1024)`` -- the image resized so its longest side is 1024, normalised with the
  ImageNet mean and standard deviation of SAM (in 0-255 units) and zero-padded at the bottom and
  right (segment-anything's own ``Sam.preprocess``; the input is named ``x``, ``image``, ``images``
  or ``input_image`` depending on the exporter) -- or ``(h, w, 3)``: the resized, un-normalised
  image for an encoder exported with the preprocessing inside the graph. The output is the
  ``(1, 256, 64, 64)`` embedding (``image_embeddings`` or ``embeddings``). Names are read from the
  file, not assumed.
- the prompt decoder of segment-anything's ``scripts/export_onnx_model.py``: inputs
  ``image_embeddings (1, 256, 64, 64)``, ``point_coords (1, n, 2)`` (x, y in the resized
  1024-longest-side frame), ``point_labels (1, n)`` (1 foreground, 0 background, -1 padding),
  ``mask_input (1, 1, 256, 256)``, ``has_mask_input (1,)``, ``orig_im_size (2,)`` (H, W); outputs
  ``masks (1, k, H, W)`` (logits at the original size), ``iou_predictions (1, k)`` and
  ``low_res_masks (1, k, 256, 256)``.

The prompt is one foreground click, followed (as segment-anything's predictor does without a box) by
a padding point (0, 0) labelled -1. The candidates are the decoder's multimask outputs: with k = 4
(the default export) the last three, M = {m1, m2, m3} of the paper (output 0 is the single-mask
token, which segment-anything's predictor also drops when asked for several masks); with any other k
(1 for ``--return-single-mask``), all of them. Among the candidates whose binary mask holds the prompt
pixel, the one of highest predicted IoU is taken (`select_candidate`; the paper gives
no fallback, so no candidate holding the point is an error), and binarised as
``sigmoid(logit) > tau``. The paper leaves tau's value open; the default 0.5 is SAM's own threshold
(logit 0).

Exporting real weights: see README.md, "Segment Anything".

References
----------
Seed paper, "Surgical tooth segmentation". Kirillov et al., Segment Anything, ICCV 2023 (its
``ResizeLongestSide`` transform, ``Sam.preprocess`` and ONNX export define the layout above).
"""

from __future__ import annotations

import functools
import hashlib
import os
from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from synth.core.errors import InputError

__all__ = ["IMAGE_SIZE", "PIXEL_MEAN", "PIXEL_STD", "DECODER_INPUTS", "SamPrediction", "SamSegmenter",
           "resized_size", "to_model_frame", "preprocess", "select_candidate", "load_segmenter"]

#: The longest side of SAM's input frame, px.
IMAGE_SIZE = 1024
#: SAM's normalisation of RGB, in 0-255 units (segment-anything's ``Sam.pixel_mean``/``pixel_std``).
PIXEL_MEAN = np.array([123.675, 116.28, 103.53], dtype=np.float32)
PIXEL_STD = np.array([58.395, 57.12, 57.375], dtype=np.float32)
#: The inputs of segment-anything's exported prompt decoder.
DECODER_INPUTS = ("image_embeddings", "point_coords", "point_labels", "mask_input", "has_mask_input",
                  "orig_im_size")
_DECODER_OUTPUTS = ("masks", "iou_predictions")
_EMBEDDING_NAMES = ("image_embeddings", "embeddings")
_EXPORT_HINT = ("export SAM with segment-anything's scripts/export_onnx_model.py (decoder) and an "
                "image-encoder export; README.md, 'Segment Anything'")


def _onnxruntime():
    try:
        import onnxruntime
    except ImportError as error:
        raise ImportError("the sam segmenter needs onnxruntime: pip install 'toothbench[sam]'") from error
    return onnxruntime


def resized_size(height: int, width: int, *, longest: int = IMAGE_SIZE) -> tuple[int, int]:
    """The size of an image resized so that its longest side is `longest` (SAM's ResizeLongestSide).

    Returns
    -------
    (int, int)
        (height, width) after resizing, px, each rounded half up.
    """
    scale = longest / max(height, width)
    return int(height * scale + 0.5), int(width * scale + 0.5)


def to_model_frame(points: np.ndarray, height: int, width: int, *, longest: int = IMAGE_SIZE) -> np.ndarray:
    """Map pixel coordinates of the original image into SAM's resized input frame.

    Parameters
    ----------
    points : (n, 2) float
        (x, y) in the original image, px.
    height, width : int
        The original image's size, px.

    Returns
    -------
    (n, 2) float32
        (x * w' / W, y * h' / H), with (h', w') = `resized_size`.
    """
    new_h, new_w = resized_size(height, width, longest=longest)
    points = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    return (points * [new_w / width, new_h / height]).astype(np.float32)


def _resize(image: np.ndarray, longest: int) -> np.ndarray:
    from PIL import Image

    new_h, new_w = resized_size(*image.shape[:2], longest=longest)
    # segment-anything resizes a PIL image, bilinear
    return np.asarray(Image.fromarray(image).resize((new_w, new_h), Image.BILINEAR))


def preprocess(image: np.ndarray, *, longest: int = IMAGE_SIZE) -> np.ndarray:
    """SAM's encoder input: resized to the longest side, normalised, zero-padded bottom and right.

    Parameters
    ----------
    image : (H, W, 3) uint8
        RGB.

    Returns
    -------
    (1, 3, longest, longest) float32
    """
    resized = _resize(np.asarray(image), longest)
    out = np.zeros((1, 3, longest, longest), np.float32)
    h, w = resized.shape[:2]
    out[0, :, :h, :w] = ((resized.astype(np.float32) - PIXEL_MEAN) / PIXEL_STD).transpose(2, 0, 1)
    return out


@dataclass(frozen=True)
class SamPrediction:
    """SAM's answer to one prompt point.

    Attributes
    ----------
    mask : (H, W) bool
        The chosen candidate, ``sigmoid(logit) > tau``.
    index : int
        The decoder output chosen (an index into `scores` and `logits`).
    candidates : (c,) int
        The decoder outputs the choice was made among.
    scores : (k,) float32
        Predicted IoU of every decoder output.
    logits : (k, H, W) float32
        Every decoder output's mask logits, original size.
    point_coords : (n, 2) float32
        The points fed to the decoder, in the resized input frame (the prompt, then the padding
        point).
    point_labels : (n,) float32
        Their labels (1 foreground, -1 padding).
    prompt : (x, y)
        The prompt point in the original image, px.
    tau : float
    from_cache : bool
        Whether the image embedding was reused from an earlier call.
    """

    mask: np.ndarray
    index: int
    candidates: np.ndarray
    scores: np.ndarray
    logits: np.ndarray
    point_coords: np.ndarray
    point_labels: np.ndarray
    prompt: tuple[float, float]
    tau: float
    from_cache: bool

    @property
    def score(self) -> float:
        """Predicted IoU of the chosen candidate."""
        return float(self.scores[self.index])


def _describe(args: list) -> str:
    return ", ".join(f"{a.name} {a.type} {list(a.shape)}" for a in args) or "none"


def _static(dim: Any, default: int) -> int:
    return dim if isinstance(dim, int) and dim > 0 else default


class SamSegmenter:
    """SAM's image encoder and prompt decoder, loaded from ONNX files.

    Parameters
    ----------
    encoder_path, decoder_path : path
        The exported image encoder and prompt decoder (see the module docstring).
    tau : float
        Binarisation threshold on the mask probability, in (0, 1).
    providers : sequence of str, optional
        onnxruntime execution providers, in order of preference (default CPU only), e.g.
        ``["CUDAExecutionProvider", "CPUExecutionProvider"]``.
    cache_size : int
        Image embeddings kept, most recent first (a second prompt on the same image reuses its
        embedding).

    Raises
    ------
    ImportError
        If onnxruntime is not installed (the ``sam`` extra).
    InputError
        If a file is missing, is not an ONNX model, or does not have the layout of the module
        docstring (naming the file and the inputs and outputs it has), or tau is out of range.
    """

    def __init__(self, encoder_path: str | os.PathLike, decoder_path: str | os.PathLike, *,
                 tau: float = 0.5, providers: list[str] | tuple[str, ...] | None = None,
                 cache_size: int = 4):
        _check_tau(tau)
        self.tau = float(tau)
        self.encoder_path, self.decoder_path = Path(encoder_path), Path(decoder_path)
        self.providers = tuple(providers) if providers else ("CPUExecutionProvider",)
        self.cache_size = max(int(cache_size), 1)
        self._encoder = self._session(self.encoder_path, "image encoder")
        self._decoder = self._session(self.decoder_path, "prompt decoder")
        self._check_encoder()
        self._check_decoder()
        self._cache: OrderedDict[str, np.ndarray] = OrderedDict()
        self.n_encoded = 0

    def _session(self, path: Path, role: str):
        ort = _onnxruntime()
        if not path.is_file():
            raise InputError(f"SAM {role} {path}: no such file; {_EXPORT_HINT}")
        try:
            return ort.InferenceSession(str(path), providers=list(self.providers))
        except Exception as error:  # noqa: BLE001 (onnxruntime raises untyped errors for bad models)
            raise InputError(f"SAM {role} {path} could not be loaded by onnxruntime ({error}); expected an "
                             f"ONNX model: {_EXPORT_HINT}") from None

    def _check_encoder(self) -> None:
        inputs, outputs = self._encoder.get_inputs(), self._encoder.get_outputs()
        found = f"it has inputs {_describe(inputs)}; outputs {_describe(outputs)}"
        image = inputs[0] if len(inputs) == 1 else None
        shape = list(image.shape) if image is not None else []
        if image is not None and image.type == "tensor(float)" and len(shape) == 4 and shape[1] == 3:
            self._raw_input = False
            self.image_size = _static(shape[2], IMAGE_SIZE)
        elif image is not None and image.type == "tensor(float)" and len(shape) == 3 and shape[2] == 3:
            self._raw_input = True  # normalisation and padding inside the graph
            self.image_size = IMAGE_SIZE
        else:
            raise InputError(f"SAM image encoder {self.encoder_path}: expected one float32 image input, "
                             f"(1, 3, {IMAGE_SIZE}, {IMAGE_SIZE}) or (h, w, 3); {found}; is it the "
                             "decoder, or another model?")
        self._image_input = image.name
        names = [o.name for o in outputs]
        if len(names) == 1:
            self._embedding_output = names[0]
        else:
            known = [n for n in _EMBEDDING_NAMES if n in names]
            if not known:
                raise InputError(f"SAM image encoder {self.encoder_path}: expected one output, or one named "
                                 f"{' or '.join(_EMBEDDING_NAMES)}; {found}")
            self._embedding_output = known[0]

    def _check_decoder(self) -> None:
        inputs, outputs = self._decoder.get_inputs(), self._decoder.get_outputs()
        found = f"it has inputs {_describe(inputs)}; outputs {_describe(outputs)}"
        names = {a.name: a for a in inputs}
        missing = [n for n in DECODER_INPUTS if n not in names]
        extra = sorted(set(names) - set(DECODER_INPUTS))
        missing_out = [n for n in _DECODER_OUTPUTS if n not in {o.name for o in outputs}]
        if missing or extra or missing_out:
            raise InputError(f"SAM prompt decoder {self.decoder_path}: expected inputs {list(DECODER_INPUTS)} "
                             f"and outputs {list(_DECODER_OUTPUTS)} (segment-anything's "
                             f"export_onnx_model.py); {found}")
        shape = list(names["image_embeddings"].shape)
        self.embedding_shape = tuple(_static(d, default) for d, default in
                                     zip(shape + [None] * (4 - len(shape)), (1, 256, 64, 64)))
        mask_shape = list(names["mask_input"].shape)
        side = 4 * self.embedding_shape[2]
        self.mask_input_shape = tuple(_static(d, default) for d, default in
                                      zip(mask_shape + [None] * (4 - len(mask_shape)), (1, 1, side, side)))

    @staticmethod
    def _key(image: np.ndarray) -> str:
        digest = hashlib.blake2b(np.ascontiguousarray(image).data, digest_size=16)
        digest.update(repr(image.shape).encode())
        return digest.hexdigest()

    def embed(self, image: np.ndarray) -> np.ndarray:
        """The image embedding, from the cache when this image was embedded before.

        Parameters
        ----------
        image : (H, W, 3) uint8
            RGB.

        Returns
        -------
        (1, 256, 64, 64) float32

        Raises
        ------
        InputError
            If the image is not (H, W, 3) uint8, or the encoder's output does not fit the decoder.
        """
        return self._embed(_check_image(image))[0]

    def _embed(self, image: np.ndarray) -> tuple[np.ndarray, bool]:
        key = self._key(image)
        if key in self._cache:
            self._cache.move_to_end(key)
            return self._cache[key], True
        if self._raw_input:
            feed = _resize(image, self.image_size).astype(np.float32)
        else:
            feed = preprocess(image, longest=self.image_size)
        embedding = self._encoder.run([self._embedding_output], {self._image_input: feed})[0]
        embedding = np.asarray(embedding, dtype=np.float32)
        if embedding.ndim == 3:
            embedding = embedding[None]
        if embedding.shape != self.embedding_shape:
            raise InputError(f"SAM image encoder {self.encoder_path} gave an embedding of shape "
                             f"{embedding.shape}, but the decoder {self.decoder_path} expects "
                             f"{self.embedding_shape}: the two files come from different models")
        self.n_encoded += 1
        self._cache[key] = embedding
        while len(self._cache) > self.cache_size:
            self._cache.popitem(last=False)
        return embedding, False

    def predict(self, image: np.ndarray, prompt: tuple[float, float], *,
                tau: float | None = None) -> SamPrediction:
        """Segment the object under one foreground click.

        Parameters
        ----------
        image : (H, W, 3) uint8
            RGB.
        prompt : (x, y)
            A point inside the target, px of `image`.
        tau : float, optional
            Binarisation threshold on the probability; default the segmenter's.

        Returns
        -------
        SamPrediction

        Raises
        ------
        InputError
            If the image is not (H, W, 3) uint8, the prompt lies outside it, tau is out of range,
            the decoder's outputs have unexpected shapes, or no candidate holds the prompt point.
        """
        tau = self.tau if tau is None else float(tau)
        _check_tau(tau)
        image = _check_image(image)
        h, w = image.shape[:2]
        x, y = float(prompt[0]), float(prompt[1])
        if not (0 <= round(x) < w and 0 <= round(y) < h):
            raise InputError(f"prompt ({x}, {y}) lies outside the {w}x{h} image")
        embedding, cached = self._embed(image)
        coords = np.concatenate([to_model_frame([[x, y]], h, w, longest=self.image_size),
                                 np.zeros((1, 2), np.float32)])
        labels = np.array([1.0, -1.0], np.float32)
        feed = {"image_embeddings": embedding, "point_coords": coords[None], "point_labels": labels[None],
                "mask_input": np.zeros(self.mask_input_shape, np.float32),
                "has_mask_input": np.zeros(1, np.float32),
                "orig_im_size": np.array([h, w], np.float32)}
        masks, scores = self._decoder.run(list(_DECODER_OUTPUTS), feed)
        masks, scores = np.asarray(masks, np.float32), np.asarray(scores, np.float32)
        k = masks.shape[1] if masks.ndim == 4 else -1
        if masks.shape != (1, k, h, w) or scores.shape != (1, k):
            raise InputError(f"SAM prompt decoder {self.decoder_path} returned masks {masks.shape} and "
                             f"iou_predictions {scores.shape}; expected (1, k, {h}, {w}) and (1, k)")
        logits, scores = masks[0], scores[0]
        candidates = np.arange(1, 4) if k == 4 else np.arange(k)
        # sigmoid(l) > tau  <=>  l > logit(tau), without overflow
        binary = logits[candidates] > (np.log(tau) - np.log1p(-tau))
        chosen = int(candidates[select_candidate(binary, scores[candidates], (x, y))])
        mask = binary[list(candidates).index(chosen)]
        return SamPrediction(mask, chosen, candidates, scores, logits, coords, labels, (x, y), tau, cached)


def select_candidate(masks: np.ndarray, scores: np.ndarray, prompt: tuple[float, float]) -> int:
    """The seed paper's rule: argmax of predicted IoU over the candidates that contain the prompt.

    Parameters
    ----------
    masks : (k, H, W) bool
    scores : (k,) float
    prompt : (x, y)

    Returns
    -------
    int
        Index of the chosen candidate.

    Raises
    ------
    InputError
        If no candidate contains the prompt point.
    """
    x, y = int(round(prompt[0])), int(round(prompt[1]))
    contains = np.array([bool(m[y, x]) for m in masks])
    if not contains.any():
        raise InputError(f"no candidate mask contains the prompt point ({x}, {y}); move the prompt "
                         "inside the target crown")
    return int(np.argmax(np.where(contains, scores, -np.inf)))


def _check_tau(tau: float) -> None:
    if not 0 < tau < 1:
        raise InputError(f"sam tau {tau!r}: expected a probability threshold in (0, 1), e.g. 0.5")


def _check_image(image: np.ndarray) -> np.ndarray:
    image = np.asarray(image)
    if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
        raise InputError(f"image is {image.shape} {image.dtype}; expected (H, W, 3) uint8 RGB")
    return image


@functools.lru_cache(maxsize=4)
def _load(encoder: str, decoder: str, stamp: tuple, providers: tuple[str, ...] | None) -> SamSegmenter:
    return SamSegmenter(encoder, decoder, providers=providers)


def load_segmenter(encoder_path: str | os.PathLike, decoder_path: str | os.PathLike, *,
                   providers: list[str] | tuple[str, ...] | None = None) -> SamSegmenter:
    """A `SamSegmenter` for these files, shared between calls (loading SAM takes seconds, and the
    embedding cache is then shared too); reloaded when a file changes.

    Raises
    ------
    ImportError
        If onnxruntime is not installed.
    InputError
        As `SamSegmenter`.
    """
    encoder, decoder = Path(encoder_path).expanduser().resolve(), Path(decoder_path).expanduser().resolve()
    stamp = tuple(p.stat().st_mtime_ns if p.is_file() else None for p in (encoder, decoder))
    return _load(str(encoder), str(decoder), stamp, tuple(providers) if providers else None)
