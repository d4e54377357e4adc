"""Benchmark: where highlight.png's pixels lie on the surface, against the mirror condition n = h.

highlight.png marks the pixels where specular light is a meaningful share of the image (the specular
share of the smoothed linear luminance above ``render.highlight_threshold``, 0.2; `synth.render`).
A share is not a peak: towards grazing view the Fresnel factor of every specular lobe rises while
the diffuse light falls with the cosine, so the share passes the threshold on a rim along the
outline as well as at the mirror highlights. This script measures, per rendered sample, from its own
ground truth (depth.exr and normals.exr in the camera frame, camera.json, the LED position of
scene.json's ``light.offset_mm``), at every tooth pixel (mask.png with a surface in depth.exr):

- the angle between the normal n and the half vector h of the view and LED directions (``n.h``, 0
  at a mirror reflection of the LED into the camera), and between n and the view direction (``n.v``,
  90 at grazing view);
- of highlight.png's pixels on the tooth: the share of the tooth they cover, their median ``n.h`` and
  ``n.v``, the share at the mirror (``n.h`` <= `MIRROR_DEG`) and the share on the grazing rim
  (``n.v`` >= `RIM_DEG`);
- the mirror pixels' recall (the share of the tooth's mirror pixels that highlight.png marks);
- the peaks: the `PEAK_SHARE` of tooth pixels with the most specular light (linear luminance of
  image.png minus diffuse.png) among those image.png does not clip (every channel below `CLIPPED`:
  where the sensor saturates, the 8-bit difference no longer measures the specular light; the share
  of clipped tooth pixels is reported), their median ``n.h`` (a consistency check of the ground
  truth: the renderer's highlights, the normals, the depth, the camera and the LED agree when it is
  small) and the share of them that highlight.png marks;
- the share of the tooth's specular light (the sum of max(0, Y_image - Y_diffuse)) on highlight.png's
  pixels.

The summary gives the medians over the samples. Photographs (no depth or normals) are refused.

    python bench/highlight_map.py --dataset DIR [--dataset DIR ...] [--samples 4] --out hl_map.json
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

if not __package__:
    # run as `python bench/highlight_map.py`: bench/ leads sys.path and its recon.py would shadow the
    # recon package; put the repository there instead
    _here = Path(__file__).resolve().parent
    sys.path[:] = [str(_here.parent)] + [p for p in sys.path if Path(p or ".").resolve() != _here]

from synth.canvas import pixel_rays  # noqa: E402
from synth.core.camera import Camera  # noqa: E402
from synth.core.color import srgb_decode  # noqa: E402
from synth.core.dataset import MANIFEST, SampleFile, decode, read_manifest, sample_folder  # noqa: E402
from synth.core.errors import InputError  # noqa: E402
from synth.core.io import atomic_write  # noqa: E402
from synth.core.progress import progress_bar  # noqa: E402
from synth.sensor import luminance  # noqa: E402

MIRROR_DEG = 15.0   # n.h at most this: at the mirror highlight of the LED
RIM_DEG = 60.0      # n.v at least this: the grazing rim
PEAK_SHARE = 0.01   # the peaks: this share of the tooth's pixels, most specular light first
CLIPPED = 250       # image.png values at or above this are taken as clipped by the sensor

__all__ = ["MIRROR_DEG", "RIM_DEG", "PEAK_SHARE", "CLIPPED", "mirror_angles", "sample_stats", "summarize",
           "main"]


def mirror_angles(depth: np.ndarray, normals: np.ndarray, rays: np.ndarray, led: np.ndarray
                  ) -> tuple[np.ndarray, np.ndarray]:
    """The angles n.h and n.v (degrees) at pixels with a surface.

    Parameters
    ----------
    depth : (n,) float
        Camera-frame z (mm) of each pixel's surface point (depth.exr's values, > 0).
    normals : (n, 3) float
        Camera-frame normals there (normals.exr's; normalised here).
    rays : (n, 2) float
        The pixels' normalised undistorted coordinates (x/z, y/z) (`synth.canvas.pixel_rays`).
    led : (3,) float
        The LED's position in the camera frame (mm).

    Returns
    -------
    n_h, n_v : (n,) float64
        The angle between the normal and the half vector of the directions to the camera and to the
        LED, and between the normal and the direction to the camera.
    """
    points = np.c_[rays, np.ones(len(rays))] * np.asarray(depth, np.float64)[:, None]
    n = np.asarray(normals, np.float64)
    n = n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
    v = -points / np.linalg.norm(points, axis=1, keepdims=True)
    light = np.asarray(led, np.float64) - points
    light /= np.linalg.norm(light, axis=1, keepdims=True)
    h = v + light
    h /= np.linalg.norm(h, axis=1, keepdims=True)

    def angle(a: np.ndarray, b: np.ndarray) -> np.ndarray:
        return np.degrees(np.arccos(np.clip(np.sum(a * b, axis=1), -1.0, 1.0)))

    return angle(n, h), angle(n, v)


def _frac(selected: np.ndarray) -> float:
    return float(selected.mean()) if selected.size else float("nan")


def _median(values: np.ndarray) -> float:
    return float(np.median(values)) if values.size else float("nan")


def sample_stats(sample: Path) -> dict:
    """The measures of the module docstring for one rendered sample folder."""
    files = {name: sample / name for name in (SampleFile.IMAGE, SampleFile.DIFFUSE, SampleFile.HIGHLIGHT,
                                             SampleFile.MASK, SampleFile.DEPTH, SampleFile.NORMALS,
                                             SampleFile.CAMERA, SampleFile.SCENE)}
    missing = [name for name, path in files.items() if not path.is_file()]
    if missing:
        raise InputError(f"{sample}: no {', '.join(missing)}; this needs a rendered sample (a photograph "
                         "has no depth, normals, diffuse or highlight ground truth)")
    scene = decode(files[SampleFile.SCENE])
    try:
        led = np.asarray(scene["light"]["offset_mm"], np.float64).reshape(3)
    except (KeyError, TypeError, ValueError):
        raise InputError(f"{files[SampleFile.SCENE]}: no light.offset_mm (3 numbers, the LED in the camera "
                         "frame); expected the scene.json a rendered sample holds") from None
    camera = Camera.load(files[SampleFile.CAMERA])
    depth = np.asarray(decode(files[SampleFile.DEPTH]), np.float64)
    depth = depth[..., 0] if depth.ndim == 3 else depth
    normals = np.asarray(decode(files[SampleFile.NORMALS]), np.float64)
    mask = np.asarray(decode(files[SampleFile.MASK])) > 0
    marked = np.asarray(decode(files[SampleFile.HIGHLIGHT])) > 0
    image_u8 = np.asarray(decode(files[SampleFile.IMAGE]))
    clipped = (image_u8 >= CLIPPED).any(axis=2) if image_u8.ndim == 3 else image_u8 >= CLIPPED
    image = luminance(srgb_decode(image_u8))
    diffuse = luminance(srgb_decode(decode(files[SampleFile.DIFFUSE])))
    shape = (camera.height, camera.width)
    for name, array in ((SampleFile.DEPTH, depth), (SampleFile.MASK, mask), (SampleFile.HIGHLIGHT, marked),
                        (SampleFile.IMAGE, image), (SampleFile.DIFFUSE, diffuse),
                        (SampleFile.NORMALS, normals[..., 0])):
        if array.shape[:2] != shape:
            raise InputError(f"{sample / name}: {array.shape[1]}x{array.shape[0]} pixels; camera.json says "
                             f"{camera.width}x{camera.height}")
    tooth = (mask & (depth > 0)).ravel()
    if not tooth.any():
        raise InputError(f"{sample}: no tooth pixel with a surface (mask.png and depth.exr > 0)")
    rays = pixel_rays(camera)[tooth]
    n_h, n_v = mirror_angles(depth.ravel()[tooth], normals.reshape(-1, 3)[tooth], rays, led)
    hl = marked.ravel()[tooth]
    specular = np.maximum(image.ravel()[tooth] - diffuse.ravel()[tooth], 0.0)
    mirror = n_h <= MIRROR_DEG
    clip = clipped.ravel()[tooth]
    n_peaks = max(1, int(round(PEAK_SHARE * tooth.sum())))
    peaks = np.argsort(-np.where(clip, -1.0, specular), kind="stable")[:min(n_peaks, int((~clip).sum()))]
    return {"sample": str(sample), "tooth_px": int(tooth.sum()), "marked_share": _frac(hl),
            "marked_n_h_median_deg": _median(n_h[hl]), "marked_n_v_median_deg": _median(n_v[hl]),
            "marked_at_mirror": _frac(mirror[hl]), "marked_on_rim": _frac(n_v[hl] >= RIM_DEG),
            "mirror_recall": _frac(hl[mirror]), "peaks_n_h_median_deg": _median(n_h[peaks]),
            "peaks_marked": _frac(hl[peaks]), "clipped_share": _frac(clip),
            "specular_on_marked": (float(specular[hl].sum() / specular.sum()) if specular.sum() > 0
                                   else float("nan")),
            "tooth_n_h_median_deg": _median(n_h)}


def summarize(rows: list[dict]) -> dict:
    """The median of every measure over the samples (NaN-skipping), and the count."""
    keys = [k for k in rows[0] if k not in ("sample",)] if rows else []
    out: dict = {"n": len(rows)}
    for key in keys:
        values = np.array([r[key] for r in rows], np.float64)
        out[key] = float(np.nanmedian(values)) if np.isfinite(values).any() else float("nan")
    return out


def _samples(folder: Path, n: int) -> list[Path]:
    """The first `n` complete samples of the dataset `folder`, in its manifest's order."""
    if not (folder / MANIFEST).is_file():
        raise InputError(f"--dataset {folder}: no {MANIFEST}; give a dataset that toothbench generate or a "
                         "suite wrote")
    records = read_manifest(folder)
    if not records:
        raise InputError(f"--dataset {folder}: its {MANIFEST} records no complete sample")
    return [sample_folder(folder, record) for record in records[:n]]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--dataset", type=Path, action="append", required=True,
                        help="a rendered dataset folder (repeat)")
    parser.add_argument("--samples", type=int, default=4, help="the first N samples of each dataset")
    parser.add_argument("--out", type=Path, required=True, help="JSON to write")
    args = parser.parse_args(argv)
    if args.samples < 1:
        parser.error(f"--samples {args.samples}: expected at least 1")
    try:
        samples = [s for d in args.dataset for s in _samples(d, args.samples)]
        rows = [sample_stats(s) for s in progress_bar(samples, desc="highlight map", unit="sample")]
    except InputError as error:
        parser.error(str(error))
    report = {"datasets": [str(d) for d in args.dataset], "mirror_deg": MIRROR_DEG, "rim_deg": RIM_DEG,
              "peak_share": PEAK_SHARE, "rows": rows, "summary": summarize(rows)}
    atomic_write(args.out, json.dumps(report, indent=1))
    s = report["summary"]
    print(f"{s['n']} samples (medians): highlight.png covers {s['marked_share']:.1%} of the tooth; "
          f"its pixels n.h {s['marked_n_h_median_deg']:.0f} deg, n.v {s['marked_n_v_median_deg']:.0f} deg")
    print(f"  at the mirror (n.h <= {MIRROR_DEG:.0f}) {s['marked_at_mirror']:.1%}, on the rim (n.v >= "
          f"{RIM_DEG:.0f}) {s['marked_on_rim']:.1%}; mirror pixels marked {s['mirror_recall']:.1%}")
    print(f"  the peaks' n.h {s['peaks_n_h_median_deg']:.1f} deg, marked {s['peaks_marked']:.1%}; specular "
          f"light on the marked pixels {s['specular_on_marked']:.1%}")
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
