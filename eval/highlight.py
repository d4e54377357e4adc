"""Highlight-removal stress tests: score a method on a dataset, sweep wetness/lighting, report.

- `score_dataset`: run one registered highlight method (`recon.highlight`) on every sample of a
  dataset and score it against diffuse.png / highlight.png (`eval.highlight_scores`).

Fair scoring: every method, built-in, external (``command:``) or learned (``onnx:``), gets the same
input: the tooth's crop (mask.png's bounding box grown by `margin_px`, default 16 px, clamped to the
frame) with the mask cut alike, as (h, w, 3) uint8 sRGB, the dataset's own 8-bit values (no method
gets linear or rescaled values from the lab; a method that wants them converts itself, as the
dichromatic ones and the onnx method's ``linear``/``range`` options do). ``frame="full"`` gives
every method the whole frame instead, and its output is cut to the same crop. Either way the scores
are taken on that crop, inside the mask, so the two frames give comparable numbers.
- `run_sweep`: a sweep file (`SweepConfig`, e.g. scenes/suites/highlight_stress.toml) varies one scene
  field at a time (saliva coverage, roughness and film thickness, droplets, LED intensity, size and
  position, exposure, sensor noise); each sweep point
  is its own dataset, rendered by `synth.generation.generate` with that field overridden, then every
  method is scored on it. Writes sweep.csv / sweep.json and report.html (score against each axis
  per method, as PNG plots, and example panels: input, output, ground truth, error).

Downstream geometry (which removal gives the best reconstruction) is a suite: the registered
reconstruction methods take a `highlight` switch, so `scenes/suites/highlight_geometry.toml` (a list
of removal methods under `[methods.options]`) scores the geometry per removal method with
`toothbench suite`. `reconstruct=` here raises an `InputError` that points there.
"""

from __future__ import annotations

import base64
import html
import io
import json
import math
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import cv2
import numpy as np
import pandas as pd
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from eval.highlight_scores import crop_box, score_highlight_removal
from eval.suite_config import set_scene_field
from recon.highlight import parse_highlight_method, remove_highlights
from synth.core.dataset import SampleFile, decode, read_manifest, sample_folder
from synth.core.errors import InputError, validation_message
from synth.core.paths import confined, read_toml
from synth.generation import generate
from synth.scene_config import load_scene, scene_from_dict

__all__ = ["parse_method", "DatasetScores", "score_dataset", "SweepConfig", "load_sweep",
           "sweep_from_dict", "SweepResult", "run_sweep", "SCORE_COLUMNS", "FRAMES"]

SCORE_COLUMNS = ("psnr_db", "ssim", "ciede2000", "precision", "recall", "f1", "energy_left",
                 "psnr_highlight_db", "psnr_gain_db")
FRAMES = ("crop", "full")


def parse_method(spec: str) -> tuple[str, dict[str, Any]]:
    """A method given on the command line -> (registered name, options).

    ``"command:python my.py {in} {out}"`` is the external-command method with that template;
    ``"onnx:MODEL.onnx [KEY=VALUE ...]"`` the onnx method on that model with those options; any
    other text is a registered method's name (`recon.highlight.parse_highlight_method`).
    """
    return parse_highlight_method(spec)


def _json_safe(value: Any) -> Any:
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, dict):
        return {k: _json_safe(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_json_safe(v) for v in value]
    if isinstance(value, np.generic):
        return _json_safe(value.item())
    return value


def _scene_fields(scene: dict) -> dict[str, Any]:
    """The stress-axis values a sample was rendered with (scene.json), flattened."""
    out: dict[str, Any] = {}
    enamel = (scene.get("materials") or {}).get("enamel") or {}
    for key in ("saliva_coverage", "saliva_roughness", "enamel_roughness"):
        if isinstance(enamel.get(key), (int, float)):
            out[key] = enamel[key]
    for section, keys in (("light", ("intensity", "radius_mm")),
                          ("sensor", ("exposure_ev", "read_noise_e", "full_well_e")),
                          ("wetness", ("film_thickness_mm", "droplets_per_mm2"))):
        for key in keys:
            value = (scene.get(section) or {}).get(key)
            if isinstance(value, (int, float)):
                out[f"{section}_{key}"] = value
    light = scene.get("light") or {}
    if isinstance(light.get("kind"), str):
        out["light_kind"] = light["kind"]
    offset = light.get("offset_mm")
    if isinstance(offset, list) and len(offset) == 3:
        out.update({f"light_offset_{c}_mm": v for c, v in zip("xyz", offset)})
    generated = (scene.get("wetness") or {}).get("generated") or {}
    out["droplet_count"] = generated.get("droplet_count", 0) if scene.get("wetness") else None
    return out


@dataclass
class DatasetScores:
    """Per-sample scores of one method on one dataset.

    Attributes
    ----------
    table : pandas.DataFrame
        One row per sample: id, method, method_s (seconds the method took), the `SCORE_COLUMNS`, the
        gain of the exposure-invariant PSNR, pixel counts, the frame and the crop scored
        (crop_y0, crop_x0, crop_h, crop_w in the full frame), scene fields.
    method : str
    options : dict
    dataset : Path
    outputs : dict
        Sample id -> (h, w, 3) uint8 output on the scored crop, for the samples asked for with
        `keep_outputs`.
    frame : str
        What the method was given: "crop" or "full" (module docstring).
    """

    table: pd.DataFrame
    method: str
    options: dict
    dataset: Path
    outputs: dict = field(default_factory=dict)
    frame: str = "crop"

    def summary(self) -> dict[str, Any]:
        """Mean of each score and of the seconds per image (NaNs skipped)."""
        means = {c: float(self.table[c].mean()) for c in (*SCORE_COLUMNS, "method_s")
                 if c in self.table}
        return _json_safe({"method": self.method, "options": self.options, "frame": self.frame,
                           "n": len(self.table), **means})


def score_dataset(dataset: str | os.PathLike, *, method: str, options: dict | None = None,
                  out: str | os.PathLike | None = None, keep_outputs: int = 0,
                  save_outputs: bool = False, frame: str = "crop", margin_px: int = 16,
                  reconstruct: str | None = None, limit: int | None = None) -> DatasetScores:
    """Run `method` on every sample of `dataset` and score it.

    Parameters
    ----------
    dataset : path
        A dataset folder (its layout: README, "Datasets").
    method : str
        A registered highlight method (`recon.highlight.available_highlight_methods`), or
        ``command:...`` / ``onnx:...`` (`parse_method`).
    options : dict, optional
        Its options.
    out : path, optional
        Writes scores.json (summary + rows) and scores.csv there.
    keep_outputs : int
        Keep the outputs (on the scored crop) of the first this many samples in the result (for
        report panels).
    save_outputs : bool
        Write every output as it came from the method (the crop, or the full frame with
        ``frame="full"``) to ``out/outputs/<id>.png``; needs `out`.
    frame : {"crop", "full"}
        What every method is given (module docstring, "Fair scoring").
    margin_px : int
        Margin of the crop around the mask's bounding box.
    reconstruct : str, optional
        Score downstream geometry with this reconstruction method: not available yet (see the module
        docstring); giving it raises.
    limit : int, optional
        Score only the first `limit` samples.

    Returns
    -------
    DatasetScores

    Raises
    ------
    InputError
        If the dataset has no complete samples, a file is missing or malformed, the method is unknown
        or fails, its output is not the size of its input, `frame` or `margin_px` is bad,
        `save_outputs` is asked for without `out`, or `reconstruct` is given.
    """
    if frame not in FRAMES:
        raise InputError(f"frame {frame!r} not known; expected one of {list(FRAMES)} (--frame crop|full)")
    if not isinstance(margin_px, int) or margin_px < 0:
        raise InputError(f"margin_px {margin_px!r}: expected a whole number of pixels, 0 or more")
    if save_outputs and out is None:
        raise InputError("--keep-outputs writes the outputs under --out; give --out DIR")
    if reconstruct is not None:
        raise InputError(f"--reconstruct {reconstruct!r}: the geometry per highlight-removal method is "
                         "scored by a suite: run 'toothbench suite scenes/suites/highlight_geometry.toml "
                         "--out RUN' (its methods take a list of highlight methods); run this command "
                         "without --reconstruct")
    if out is not None and Path(out).exists() and not Path(out).is_dir():
        raise InputError(f"--out {out} is a file; give a folder for scores.csv and scores.json")
    root = Path(dataset)
    if not (root / "manifest.jsonl").is_file():
        raise InputError(f"{root}: no manifest.jsonl; expected a dataset folder written by "
                         "'toothbench generate'")
    records = read_manifest(root)
    if not records:
        raise InputError(f"{root}/manifest.jsonl lists no complete sample; render some with "
                         "'toothbench generate'")
    records = records[:limit] if limit else records
    name, spec_options = parse_method(method)
    options = {**spec_options, **(options or {})}
    saved = None
    if save_outputs:
        saved = Path(out) / "outputs"
        saved.mkdir(parents=True, exist_ok=True)
    rows, outputs = [], {}
    for i, record in enumerate(records):
        folder = sample_folder(root, record)
        try:
            image, truth = decode(folder / SampleFile.IMAGE), decode(folder / SampleFile.DIFFUSE)
            mask, highlight = decode(folder / SampleFile.MASK) > 0, decode(folder / SampleFile.HIGHLIGHT) > 0
        except (FileNotFoundError, OSError) as error:
            raise InputError(f"{folder}: {error}; the sample is incomplete (verify the dataset with "
                             "'toothbench verify')") from None
        scene = decode(folder / SampleFile.SCENE) if (folder / SampleFile.SCENE).is_file() else {}
        box = crop_box(mask, margin_px=margin_px)
        given = (image[box], mask[box]) if frame == "crop" else (image, mask)
        start = time.perf_counter()
        result = remove_highlights(*given, method=name, **options)
        seconds = time.perf_counter() - start
        if result.image.shape != given[0].shape:
            raise InputError(f"highlight method {method!r} returned a {result.image.shape} image for a "
                             f"{given[0].shape} input ({folder}); it must keep the input's size")
        if saved is not None:
            cv2.imwrite(str(saved / f"{record['id']}.png"), result.image[..., ::-1])
        output = result.image[box] if frame == "full" else result.image
        detected = None if name in ("none", "command") else result.detected
        if detected is not None and frame == "full":
            detected = detected[box]
        scores = score_highlight_removal(output, truth[box], mask[box], image=image[box],
                                         highlight=highlight[box], detected=detected)
        rows.append({"id": record["id"], "method": method, "method_s": seconds, **scores.as_dict(),
                     "frame": frame, "crop_y0": box[0].start, "crop_x0": box[1].start,
                     "crop_h": box[0].stop - box[0].start, "crop_w": box[1].stop - box[1].start,
                     **_scene_fields(scene)})
        if i < keep_outputs:
            outputs[record["id"]] = output
    scored = DatasetScores(pd.DataFrame(rows), method, options, root, outputs, frame)
    if out is not None:
        out = Path(out)
        out.mkdir(parents=True, exist_ok=True)
        scored.table.to_csv(out / "scores.csv", index=False)
        payload = {"dataset": str(root), "summary": scored.summary(), "margin_px": margin_px,
                   "samples": _json_safe(scored.table.to_dict(orient="records"))}
        (out / "scores.json").write_text(json.dumps(payload, indent=2))
    return scored


# -- sweeps ---------------------------------------------------------------------------------------

class SweepConfig(BaseModel):
    """A highlight stress sweep (TOML; scenes/suites/highlight_stress.toml).

    Each entry of `axes` maps a dotted scene field (``materials.enamel.saliva_coverage``) to the
    values it takes; axes are swept one at a time around the base scene (not a full grid), each value
    rendered as its own dataset of `n` samples. A value is a number or, for a vector field such as
    ``light.offset_mm``, a list of numbers (``[[0.0, 0.0, 0.0], [4.0, 0.0, 0.0]]``).
    `axis_overrides` sets further fields at every point of one axis: ``[axis_overrides.
    "light.radius_mm"]`` with ``"light.kind" = "area"`` sweeps the LED's size as a disk.
    """

    model_config = ConfigDict(frozen=True, extra="forbid")

    name: str = "highlight_stress"
    scene: str = Field("test_small", description="built-in scene name or scene file (relative to "
                       "the sweep file)")
    n: int = Field(2, ge=1, le=1000, description="samples per sweep point")
    seed: int = Field(0, ge=0)
    spp: int | None = Field(None, ge=1, description="override render.spp (and diffuse_spp)")
    scale: float | None = Field(None, gt=0, le=1, description="override render.scale")
    methods: list[str] = Field(default_factory=lambda: ["none", "telea"], min_length=1,
                               description="registered names, 'command:...' or 'onnx:MODEL [KEY=VALUE ...]'")
    frame: Literal["crop", "full"] = Field("crop", description="what every method is given: the "
                                           "tooth's crop or the full frame (eval.highlight, fair scoring)")
    margin_px: int = Field(16, ge=0, le=512, description="margin of the crop around the mask's box")
    axes: dict[str, list[float | list[float]]] = Field(default_factory=dict)
    axis_overrides: dict[str, dict[str, Any]] = Field(
        default_factory=dict, description="axis -> {dotted field: value} set at each of its points")
    panels: int = Field(1, ge=0, le=10, description="example panels per method in the report")


def sweep_from_dict(data: dict, *, source: str = "sweep") -> SweepConfig:
    """Validate a sweep given as a dict.

    Raises
    ------
    InputError
        Naming each bad field path and value.
    """
    try:
        return SweepConfig.model_validate(data)
    except ValidationError as error:
        raise InputError(validation_message(error.errors(), source)) from None


def load_sweep(path: str | os.PathLike) -> tuple[SweepConfig, Path]:
    """Read a sweep TOML file; returns it and its folder (the base of relative paths).

    Raises
    ------
    InputError
        If the file is missing, not TOML, or fails validation.
    """
    path = Path(path)
    if not path.is_file():
        raise InputError(f"sweep file {path} not found")
    data = read_toml(path, what="sweep file")
    return sweep_from_dict(data, source=str(path)), path.parent


def _base_scene(config: SweepConfig, base: Path) -> dict:
    candidate = base / config.scene
    scene = load_scene(candidate if candidate.is_file() else config.scene).model_dump(mode="json")
    if config.spp is not None:
        scene["render"]["spp"] = config.spp
        scene["render"]["diffuse_spp"] = config.spp
    if config.scale is not None:
        scene["render"]["scale"] = config.scale
    return scene


@dataclass
class SweepResult:
    """A finished sweep: one row per (axis, value, method, sample) in `table`; files in `run`."""

    table: pd.DataFrame
    run: Path
    report: Path | None


def run_sweep(config: SweepConfig, run: str | os.PathLike, *, base: str | os.PathLike = ".",
              report: bool = True, progress: bool = True) -> SweepResult:
    """Render every sweep point, score every method on it, write the tables and the report.

    Parameters
    ----------
    config : SweepConfig
    run : path
        Output folder: datasets/<axis>=<value>/, sweep.csv, sweep.json, report.html.
    base : path
        Folder relative scene paths are read from (the sweep file's).
    report : bool
        Write report.html.
    progress : bool
        Print one line per sweep point.

    Returns
    -------
    SweepResult

    Raises
    ------
    InputError
        On an unknown axis field, a value the scene rejects, or a failing method.
    """
    run, base = Path(run), Path(base)
    if run.exists() and not run.is_dir():
        raise InputError(f"--out {run} is a file; give a folder for the sweep")
    for axis in config.axis_overrides:
        if axis not in config.axes:
            raise InputError(f"axis_overrides.{axis!r}: no such axis; axes: {sorted(config.axes)}")
    points = [(axis, value) for axis, values in config.axes.items() for value in values] or [("base", None)]
    scenes = []  # every point's scene checked before anything is written
    for axis, value in points:
        scene = _base_scene(config, base)
        if value is not None:
            set_scene_field(scene, axis, value, what="sweep axis")
            for field_, fixed in config.axis_overrides.get(axis, {}).items():
                set_scene_field(scene, field_, fixed, what=f"axis_overrides.{axis!r}")
        scene_config = scene_from_dict(scene, source=f"sweep axis {axis}={value}")
        scenes.append((axis, value, scene_config, confined(run / "datasets", _point_folder(axis, value),
                                                           what=f"sweep point {axis}={value}")))
    run.mkdir(parents=True, exist_ok=True)
    rows, examples = [], {}
    for axis, value, scene_config, folder in scenes:
        generate(scene_config, folder, n=config.n, seed=config.seed, resume=True,
                 scene_file=f"{config.scene} [{axis}={value}]")
        for spec in config.methods:
            scored = score_dataset(folder, method=spec, keep_outputs=config.panels, frame=config.frame,
                                   margin_px=config.margin_px)
            table = scored.table.assign(axis=axis, value=_value_label(value), method=spec)
            rows.append(table)
            for sample_id, image in scored.outputs.items():
                key = (axis, tuple(value) if isinstance(value, list) else value)
                examples.setdefault(key, {}).setdefault(sample_id, {})[spec] = image
            if progress:
                s = scored.summary()
                print(f"{axis}={value} {spec}: PSNR {s['psnr_db']:.2f} dB, SSIM {s['ssim']:.4f}, "
                      f"dE00 {s['ciede2000']:.2f}, energy left {s.get('energy_left')}", flush=True)
    table = pd.concat(rows, ignore_index=True)
    table.to_csv(run / "sweep.csv", index=False)
    (run / "sweep.json").write_text(json.dumps({"sweep": config.model_dump(),
                                                "rows": _json_safe(table.to_dict(orient="records"))},
                                               indent=2))
    path = _write_report(config, table, examples, run) if report else None
    return SweepResult(table, run, path)


def _value_label(value: Any) -> Any:
    """A sweep value as it appears in the table: numbers as they are, vectors as '[x, y, z]'."""
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(f"{v:g}" for v in value) + "]"
    return value


def _point_folder(axis: str, value: Any) -> str:
    """datasets/ folder name of a sweep point (vectors as x,y,z: no spaces or brackets)."""
    if value is None:
        return "base"
    if isinstance(value, (list, tuple)):
        return f"{axis}=" + ",".join(f"{v:g}" for v in value)
    return f"{axis}={value}"


def _png(fig) -> str:
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png", dpi=90, bbox_inches="tight")
    return base64.b64encode(buffer.getvalue()).decode()


def _write_report(config: SweepConfig, table: pd.DataFrame, examples: dict, run: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    parts = [f"<h1>Highlight stress sweep: {html.escape(config.name)}</h1>",
             f"<p>Scene {html.escape(config.scene)}, {config.n} sample(s) per point, seed "
             f"{config.seed}. Every method given the {config.frame} frame; scores on the tooth's crop, "
             "inside the mask, against diffuse.png (eval.highlight_scores)."
             "</p>"]
    for axis in table["axis"].unique():
        sub = table[table["axis"] == axis]
        if sub["value"].isna().all():
            continue
        fig, axes = plt.subplots(1, 4, figsize=(16, 3.2))
        for ax, metric in zip(axes, ("psnr_db", "ssim", "ciede2000", "energy_left")):
            for method, group in sub.groupby("method"):
                mean = group.groupby("value", sort=False)[metric].mean()
                ax.plot(mean.index, mean.values, "o-", label=method)
            ax.set_xlabel(axis)
            ax.set_title(metric)
        axes[0].legend(fontsize=7)
        parts.append(f"<h2>{html.escape(axis)}</h2><img src='data:image/png;base64,{_png(fig)}'>")
        plt.close(fig)
    # sort=False: an axis of vectors has text values beside the numbers of the others
    summary = table.groupby(["axis", "value", "method"], dropna=False,
                            sort=False)[list(SCORE_COLUMNS)].mean()
    parts.append("<h2>Means</h2>" + summary.to_html(float_format=lambda v: f"{v:.4g}"))
    for (axis, value), samples in list(examples.items())[:: max(1, len(examples) // 3)][:3]:
        folder = run / "datasets" / _point_folder(axis, value)
        for sample_id, outputs in samples.items():
            sample = folder / "samples" / sample_id
            image, truth = decode(sample / SampleFile.IMAGE), decode(sample / SampleFile.DIFFUSE)
            mask = decode(sample / SampleFile.MASK) > 0
            box = crop_box(mask, margin_px=config.margin_px)   # the outputs are on the scored crop
            image, truth, mask = image[box], truth[box], mask[box]
            rows_ = len(outputs)
            fig, axes = plt.subplots(rows_, 4, figsize=(14, 2.4 * rows_), squeeze=False)
            for row, (method, output) in zip(axes, outputs.items()):
                error = np.abs(output.astype(float) - truth).mean(-1) * mask
                for ax, picture, title in zip(row, (image, output, truth, error),
                                              ("input", f"output: {method}", "ground truth",
                                               "|error| in mask")):
                    ax.imshow(picture, cmap="magma" if picture.ndim == 2 else None,
                              vmin=0 if picture.ndim == 2 else None,
                              vmax=40 if picture.ndim == 2 else None)
                    ax.set_title(title, fontsize=8)
                    ax.axis("off")
            parts.append(f"<h2>Examples: {html.escape(str(axis))}={value}, sample {sample_id}</h2>"
                         f"<img src='data:image/png;base64,{_png(fig)}'>")
            plt.close(fig)
    path = run / "report.html"
    path.write_text("<!doctype html><meta charset='utf-8'><title>highlight sweep</title>"
                    "<body style='font-family:sans-serif'>" + "\n".join(parts) + "</body>")
    return path
