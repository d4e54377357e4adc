"""Learned highlight removers run by onnxruntime: ``onnx:MODEL.onnx`` and the shipped ``toothbench-cnn``.

``remove_highlights(image, mask, method="onnx:model.onnx")`` (or ``method="onnx", model=...``; on
the command line ``--method onnx:model.onnx``, with ``--option KEY=VALUE`` or inline
``"onnx:model.onnx layout=nhwc range=0-255"``) runs an image-to-image ONNX graph: the RGB image in,
its highlight-free estimate out, of the same size. Pixels outside the mask are returned unchanged,
as by every method here.

The model's contract, each an option of `onnx` that the model may also declare in its metadata
(``metadata_props``, key ``toothbench.<option>``; an option given overrides it, the default applies
when neither does):

- ``layout``: ``"nchw"`` (default) or ``"nhwc"``: input and output tensors are (1, 3, H, W) or
  (1, H, W, 3). Rank 4, batch 1, 3 channels; float32, float16, float64 or uint8 elements (uint8 only
  with ``range=0-255``). Spatial sizes may be symbolic (any size) or fixed (then the image is cut
  into tiles of that size).
- ``range``: ``"0-1"`` (default) or ``"0-255"``: the scale of the values in and out.
- ``linear``: false (default): the dataset's 8-bit sRGB values, scaled; true: decoded to linear RGB
  (IEC 61966-2-1) before the model and encoded back after.
- ``pad_multiple``: H and W are padded up to a multiple of this before the run (a U-Net with k
  halvings needs 2**k; default 1), and the padding cut off after.
- ``tile_px``: 0 (default): the whole image in one run; N: tiles of N x N pixels (a multiple of
  ``pad_multiple``), each run with ``overlap_px`` (default 16) of context on every side that is then
  thrown away, so tiles meet without seams.
- ``pad_mode``: how the image is extended for padding and tile context: ``"reflect"`` (default),
  ``"edge"`` or ``"zero"``.

The output is clipped to the range and rounded to uint8. `detected` marks the tooth's pixels whose
linear luminance the model lowered by more than ``detect_share`` (default 0.2, the dataset's own rule
for highlight.png, ``render.highlight_threshold``) of the input's.

``toothbench-cnn`` is the small U-Net of train/highlight_cnn.py (models/toothbench_cnn.onnx, 0.5 MB;
nchw, range 0-1, sRGB, pad_multiple 4, all declared in its metadata), trained on toothbench's own
image/diffuse pairs (seeds 100-103; models/toothbench_cnn.json holds its training record).
"""

from __future__ import annotations

import shlex
from functools import lru_cache
from pathlib import Path
from typing import Any

import numpy as np

from recon.highlight_methods.registry import HighlightResult, check_image_mask, register_highlight_method
from synth.core.color import srgb_decode_curve, srgb_encode
from synth.core.errors import InputError
from synth.core.options import option_value

__all__ = ["onnx", "toothbench_cnn", "parse_onnx_spec", "MODELS_DIR", "SHIPPED_MODELS", "LAYOUTS",
           "RANGES", "PAD_MODES"]

MODELS_DIR = Path(__file__).resolve().parent / "models"
SHIPPED_MODELS = {"toothbench-cnn": MODELS_DIR / "toothbench_cnn.onnx"}
LAYOUTS = ("nchw", "nhwc")
RANGES = {"0-1": 1.0, "0-255": 255.0}
PAD_MODES = {"reflect": "reflect", "edge": "edge", "zero": "constant"}
_DEFAULTS = {"layout": "nchw", "range": "0-1", "linear": False, "pad_multiple": 1, "tile_px": 0,
             "overlap_px": 16, "pad_mode": "reflect"}
_DTYPES = {"tensor(float)": np.float32, "tensor(float16)": np.float16, "tensor(double)": np.float64,
           "tensor(uint8)": np.uint8}
_LUMA = np.array([0.2126, 0.7152, 0.0722], np.float32)


def parse_onnx_spec(text: str) -> dict[str, Any]:
    """``"MODEL.onnx [KEY=VALUE ...]"`` -> options of `onnx` (``model`` and the rest).

    Split like a shell would (quote a path with spaces); each value is read as JSON where it parses
    (``pad_multiple=8``, ``linear=true``), else kept as text (``range=0-255``).

    Raises
    ------
    InputError
        If no model is named or an option is not KEY=VALUE.
    """
    try:
        parts = shlex.split(text)
    except ValueError as error:
        raise InputError(f"onnx:{text}: {error}; write onnx:MODEL.onnx [KEY=VALUE ...]") from None
    if not parts:
        raise InputError("onnx: names no model; write onnx:MODEL.onnx [KEY=VALUE ...]")
    options: dict[str, Any] = {"model": parts[0]}
    for part in parts[1:]:
        key, sep, value = part.partition("=")
        if not sep or not key:
            raise InputError(f"onnx:{text}: option {part!r} is not KEY=VALUE, e.g. layout=nhwc")
        options[key] = option_value(value)
    return options


def _onnxruntime():
    try:
        import onnxruntime
    except ImportError as error:
        raise ImportError("the onnx highlight method needs onnxruntime: pip install 'toothbench[learned]' "
                          "(or pip install onnxruntime)") from error
    return onnxruntime


@lru_cache(maxsize=8)
def _session(path: str, mtime_ns: int, size: int, threads: int):
    """One onnxruntime session per model file version (the lab runs a model on every sample)."""
    ort = _onnxruntime()
    options = ort.SessionOptions()
    options.intra_op_num_threads = threads
    options.log_severity_level = 3
    try:
        return ort.InferenceSession(path, sess_options=options, providers=["CPUExecutionProvider"])
    except Exception as error:  # onnxruntime raises its own exception types for a bad file
        raise InputError(f"onnx model {path} could not be loaded by onnxruntime: {error}; give an "
                         ".onnx file (an image-to-image graph)") from None


def _flag(name: str, value: Any) -> bool:
    if isinstance(value, bool):
        return value
    if isinstance(value, str) and value.strip().lower() in ("true", "1", "yes", "false", "0", "no"):
        return value.strip().lower() in ("true", "1", "yes")
    if isinstance(value, int) and value in (0, 1):
        return bool(value)
    raise InputError(f"onnx option {name}={value!r}; expected true or false")


def _whole(name: str, value: Any, *, low: int) -> int:
    try:
        number = int(value)
    except (TypeError, ValueError):
        number = None
    if number is None or number != float(value) or number < low:
        raise InputError(f"onnx option {name}={value!r}; expected a whole number of at least {low}")
    return number


def _settings(given: dict[str, Any], declared: dict[str, str]) -> dict[str, Any]:
    """Options given, else declared in the model's metadata (``toothbench.*``), else the defaults."""
    raw = {}
    for key, default in _DEFAULTS.items():
        if given.get(key) is not None:
            raw[key] = given[key]
        elif f"toothbench.{key}" in declared:
            raw[key] = declared[f"toothbench.{key}"]
        else:
            raw[key] = default
    layout = str(raw["layout"]).lower()
    if layout not in LAYOUTS:
        raise InputError(f"onnx option layout={raw['layout']!r}; expected one of {list(LAYOUTS)}")
    value_range = str(raw["range"])
    if value_range not in RANGES:
        raise InputError(f"onnx option range={raw['range']!r}; expected one of {list(RANGES)}")
    pad_mode = str(raw["pad_mode"])
    if pad_mode not in PAD_MODES:
        raise InputError(f"onnx option pad_mode={raw['pad_mode']!r}; expected one of {list(PAD_MODES)}")
    return {"layout": layout, "range": value_range, "linear": _flag("linear", raw["linear"]),
            "pad_multiple": _whole("pad_multiple", raw["pad_multiple"], low=1),
            "tile_px": _whole("tile_px", raw["tile_px"], low=0),
            "overlap_px": _whole("overlap_px", raw["overlap_px"], low=0), "pad_mode": pad_mode}


def _pick(arguments: list, name: str | None, what: str, path: Path):
    if name is not None:
        for argument in arguments:
            if argument.name == name:
                return argument
        raise InputError(f"onnx model {path} has no {what} {name!r}; its {what}s: "
                         f"{[a.name for a in arguments]}")
    if len(arguments) != 1:
        raise InputError(f"onnx model {path} has {len(arguments)} {what}s {[a.name for a in arguments]}; "
                         f"name the image one with {what}_name=...")
    return arguments[0]


def _check_port(port, layout: str, what: str, path: Path) -> tuple[int | None, int | None]:
    """Rank, batch and channels of an input or output; returns its fixed (H, W) (None: any size)."""
    shape = list(port.shape)
    expected = "(1, 3, H, W)" if layout == "nchw" else "(1, H, W, 3)"
    if len(shape) != 4:
        raise InputError(f"onnx model {path}: {what} {port.name!r} has shape {shape} (rank {len(shape)}); "
                         f"expected rank 4, {expected} for layout={layout}")
    channel_axis, other_axis = (1, 3) if layout == "nchw" else (3, 1)
    channels = shape[channel_axis]
    # a symbolic size where the channels should be, and a fixed 3 where the other layout has them
    swapped = not isinstance(channels, int) and shape[other_axis] == 3
    if (isinstance(channels, int) and channels != 3) or swapped:
        other = "nhwc" if layout == "nchw" else "nchw"
        raise InputError(f"onnx model {path}: {what} {port.name!r} has shape {shape}: {channels!r} channels "
                         f"at axis {channel_axis} for layout={layout}; expected 3 (RGB), {expected}; if the "
                         f"channels are on the other axis give layout={other}")
    if isinstance(shape[0], int) and shape[0] != 1:
        raise InputError(f"onnx model {path}: {what} {port.name!r} has batch {shape[0]}; expected 1 "
                         "(or a symbolic batch)")
    spatial = shape[2:] if layout == "nchw" else shape[1:3]
    return tuple(s if isinstance(s, int) and s > 0 else None for s in spatial)


def _extend(x: np.ndarray, top: int, bottom: int, left: int, right: int, mode: str) -> np.ndarray:
    pads = ((top, bottom), (left, right), (0, 0))
    if mode == "constant":
        return np.pad(x, pads, mode="constant")
    return np.pad(x, pads, mode=mode)


def _ceil_to(n: int, multiple: int) -> int:
    return -(-n // multiple) * multiple


def _infer(session, port, out_name: str, dtype, layout: str, x: np.ndarray) -> np.ndarray:
    """One run on an (h, w, 3) float array in the model's scale; returns (h, w, 3) float32."""
    tensor = x.transpose(2, 0, 1)[None] if layout == "nchw" else x[None]
    if dtype == np.uint8:
        tensor = np.clip(np.rint(tensor), 0, 255)
    try:
        y = session.run([out_name], {port.name: np.ascontiguousarray(tensor, dtype)})[0]
    except Exception as error:  # onnxruntime's own exception types
        raise InputError(f"onnx model run failed on a {tuple(tensor.shape)} {np.dtype(dtype).name} input: "
                         f"{str(error).strip()[:300]}; check layout/range, and give pad_multiple=N if the "
                         "model needs sizes that are multiples of N (or tile_px for a fixed size)") from None
    expected = tensor.shape
    if y.shape != expected:
        raise InputError(f"onnx model output {out_name!r} is {tuple(y.shape)} for a {tuple(expected)} input; "
                         "expected the input's shape (an image-to-image model in the same layout)")
    y = y[0].transpose(1, 2, 0) if layout == "nchw" else y[0]
    return y.astype(np.float32)


def _run_model(run, x: np.ndarray, *, tile: tuple[int, int] | None, overlap: int, multiple: int,
               mode: str) -> np.ndarray:
    """`run` on the whole of `x` (padded to `multiple`) or tile by tile (module docstring)."""
    h, w = x.shape[:2]
    if tile is None:
        hp, wp = _ceil_to(h, multiple), _ceil_to(w, multiple)
        return run(_extend(x, 0, hp - h, 0, wp - w, mode))[:h, :w]
    th, tw = tile
    core_h, core_w = th - 2 * overlap, tw - 2 * overlap
    ny, nx = -(-h // core_h), -(-w // core_w)
    padded = _extend(x, overlap, ny * core_h - h + overlap, overlap, nx * core_w - w + overlap, mode)
    out = np.empty((ny * core_h, nx * core_w, 3), np.float32)
    for i in range(ny):
        for j in range(nx):
            y0, x0 = i * core_h, j * core_w
            result = run(padded[y0:y0 + th, x0:x0 + tw])
            out[y0:y0 + core_h, x0:x0 + core_w] = result[overlap:overlap + core_h, overlap:overlap + core_w]
    return out[:h, :w]


def _remove(image: np.ndarray, mask: np.ndarray | None, *, model: str | Path, name: str,
            options: dict[str, Any], input_name: str | None, output_name: str | None,
            detect_share: float, threads: int) -> HighlightResult:
    image, mask = check_image_mask(image, mask)
    path = Path(model).expanduser()
    if not path.is_file():
        raise InputError(f"onnx model {path} not found; give the path of an .onnx file "
                         "(--method onnx:PATH or model=PATH)")
    if not 0 < detect_share < 1:
        raise InputError(f"onnx option detect_share={detect_share!r}; expected a number in (0, 1)")
    stat = path.stat()
    session = _session(str(path.resolve()), stat.st_mtime_ns, stat.st_size, int(threads))
    declared = dict(session.get_modelmeta().custom_metadata_map)
    settings = _settings(options, declared)
    layout = settings["layout"]
    port = _pick(session.get_inputs(), input_name, "input", path)
    out_port = _pick(session.get_outputs(), output_name, "output", path)
    fixed = _check_port(port, layout, "input", path)
    _check_port(out_port, layout, "output", path)
    dtype = _DTYPES.get(port.type)
    if dtype is None:
        raise InputError(f"onnx model {path}: input {port.name!r} is {port.type}; expected "
                         f"one of {list(_DTYPES)}")
    scale = RANGES[settings["range"]]
    if dtype == np.uint8 and scale != 255.0:
        raise InputError(f"onnx model {path}: input {port.name!r} is uint8; give range=0-255")
    multiple, overlap = settings["pad_multiple"], settings["overlap_px"]
    tile = None
    if settings["tile_px"]:
        tile = (settings["tile_px"], settings["tile_px"])
    if any(fixed):
        if None in fixed:
            raise InputError(f"onnx model {path}: input {port.name!r} fixes one spatial size only "
                             f"({list(port.shape)}); expected both fixed or both symbolic")
        if tile is not None and tile != fixed:
            raise InputError(f"onnx option tile_px={settings['tile_px']} but the model's input is fixed at "
                             f"{fixed[0]}x{fixed[1]}; leave tile_px out (tiles of the fixed size are used)")
        tile = fixed
    if tile is not None:
        if tile[0] % multiple or tile[1] % multiple:
            raise InputError(f"onnx tiles of {tile[0]}x{tile[1]} px are not multiples of pad_multiple="
                             f"{multiple}; give tile_px a multiple of it")
        if 2 * overlap >= min(tile):
            raise InputError(f"onnx option overlap_px={overlap} leaves nothing of a {tile[0]}x{tile[1]} tile "
                             f"(2 x overlap must be below the tile); give overlap_px below {min(tile) // 2}")
    out = image.copy()
    detected = np.zeros(mask.shape, bool)
    if mask.any():
        rgb = image.astype(np.float32) / 255.0
        if settings["linear"]:
            rgb = srgb_decode_curve(rgb).astype(np.float32)

        def run(x):
            return _infer(session, port, out_port.name, dtype, layout, x)

        y = _run_model(run, rgb * scale, tile=tile, overlap=overlap, multiple=multiple,
                       mode=PAD_MODES[settings["pad_mode"]])
        y = np.clip(np.nan_to_num(y / scale, nan=0.0), 0.0, 1.0)
        coded = srgb_encode(y) if settings["linear"] else y
        estimate = np.clip(np.rint(coded * 255.0), 0, 255).astype(np.uint8)
        out[mask] = estimate[mask]
        y_in = srgb_decode_curve(image.astype(np.float32) / 255.0) @ _LUMA
        y_out = srgb_decode_curve(estimate.astype(np.float32) / 255.0) @ _LUMA
        detected = mask & ((y_in - y_out) > detect_share * np.maximum(y_in, 1e-6))
    params = {"model": str(path), **settings, "detect_share": detect_share,
              "declared": {k: v for k, v in declared.items() if k.startswith("toothbench.")}}
    return HighlightResult(out, detected, name, params)


@register_highlight_method("onnx")
def onnx(image: np.ndarray, mask: np.ndarray | None = None, *, model: str | Path = "",
         layout: str | None = None, range: str | None = None, linear: bool | None = None,  # noqa: A002
         pad_multiple: int | None = None, tile_px: int | None = None, overlap_px: int | None = None,
         pad_mode: str | None = None, input_name: str | None = None, output_name: str | None = None,
         detect_share: float = 0.2, threads: int = 0) -> HighlightResult:
    """Run the image-to-image ONNX graph `model` on `image` (module docstring for the contract).

    Parameters
    ----------
    image : (H, W, 3) uint8
        sRGB, as in the dataset.
    mask : (H, W) bool, optional
        The tooth; pixels outside it are returned unchanged (default: the whole image).
    model : path
        The .onnx file.
    layout : {"nchw", "nhwc"}, optional
    range : {"0-1", "0-255"}, optional
    linear : bool, optional
    pad_multiple, tile_px, overlap_px : int, optional
    pad_mode : {"reflect", "edge", "zero"}, optional
        Each None: the model's declared ``toothbench.<name>``, else the default (module docstring).
    input_name, output_name : str, optional
        The image input / output, for a model with several.
    detect_share : float
        Luminance drop, as a share of the input's, that marks a pixel as a detected highlight.
    threads : int
        onnxruntime's intra-op threads (0: its default).

    Returns
    -------
    HighlightResult

    Raises
    ------
    InputError
        If the model file is missing or unreadable, its input or output is not rank 4 with 3 channels
        where `layout` puts them (or has a batch other than 1), its element type is not supported, its
        output's shape differs from its input's, or an option is out of range.
    ImportError
        Without onnxruntime (the ``learned`` extra).
    """
    if not model:
        raise InputError("highlight method 'onnx' needs a model: --method onnx:MODEL.onnx (or model=PATH)")
    given = {"layout": layout, "range": range, "linear": linear, "pad_multiple": pad_multiple,
             "tile_px": tile_px, "overlap_px": overlap_px, "pad_mode": pad_mode}
    return _remove(image, mask, model=model, name="onnx", options=given, input_name=input_name,
                   output_name=output_name, detect_share=detect_share, threads=threads)


@register_highlight_method("toothbench-cnn")
def toothbench_cnn(image: np.ndarray, mask: np.ndarray | None = None, *, tile_px: int | None = None,
                   overlap_px: int | None = None, detect_share: float = 0.2,
                   threads: int = 0) -> HighlightResult:
    """The shipped U-Net (train/highlight_cnn.py), run as `onnx` with its declared layout.

    Parameters
    ----------
    image : (H, W, 3) uint8
    mask : (H, W) bool, optional
    tile_px, overlap_px : int, optional
        Tiling for large images (default: the whole image at once).
    detect_share : float
    threads : int

    Returns
    -------
    HighlightResult

    Raises
    ------
    InputError
        If the model file is missing (retrain it with train/highlight_cnn.py), or as `onnx` raises.
    """
    path = SHIPPED_MODELS["toothbench-cnn"]
    if not path.is_file():
        raise InputError(f"the toothbench-cnn model {path} is missing; train it with "
                         "'python train/highlight_cnn.py train ...' (its docstring says how)")
    given = {"tile_px": tile_px, "overlap_px": overlap_px}
    return _remove(image, mask, model=path, name="toothbench-cnn", options=given, input_name=None,
                   output_name=None, detect_share=detect_share, threads=threads)
