"""`toothbench export`: a dataset as BOP, COCO instances or a Hugging Face dataset (synth.export)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from synth.cli import positive_float, positive_int
from synth.core.progress import progress_bar
from synth.export import FORMATS, export

__all__ = ["register"]


def register(subparsers: argparse._SubParsersAction, *, formatter_class: type) -> None:
    """Add `export` to the top-level parser."""
    exp = subparsers.add_parser(
        "export", help="write a dataset as BOP, COCO instances or a Hugging Face dataset",
        formatter_class=formatter_class,
        description="Write DATASET (made by 'toothbench generate' or 'photo import') into --out, a new\n"
                    "or empty folder, in another format (README, 'Exporting'). The export is written\n"
                    "into a hidden sibling of --out and renamed onto it when complete: an interrupted\n"
                    "export leaves no --out behind.\n\n"
                    "  bop   undistorted pinhole rgb/depth/mask/mask_visib, scene_camera/gt/gt_info.json,\n"
                    "        models/ (one obj_id per distinct crown), depth in --depth-scale mm\n"
                    "  coco  images as delivered (lens-distorted) and annotations.json: one RLE\n"
                    "        instance per tooth label (category = FDI number), the target marked\n"
                    "  hf    Parquet shards that datasets.load_dataset(DIR) reads: images, depth,\n"
                    "        normals, camera, crown, per sample",
        epilog="examples:\n  toothbench export data26 --format bop --out data26-bop\n"
               "  toothbench export data26 --format coco --out data26-coco --gingiva\n"
               "  toothbench export data26 --format hf --out data26-hf")
    exp.add_argument("dataset", type=Path, metavar="DATASET", help="a dataset folder")
    exp.add_argument("--format", required=True, choices=FORMATS, help="bop, coco or hf")
    exp.add_argument("--out", required=True, type=Path, help="the folder to write (new or empty)")
    exp.add_argument("--depth-scale", type=positive_float, default=0.01, metavar="MM",
                     help="bop: mm per unit of the 16-bit depth PNGs (at most 65535 units)")
    exp.add_argument("--split", default=None,
                     help="bop: the split folder (default: train_pbr for renders, train_real for "
                     "photographs)")
    exp.add_argument("--gingiva", action="store_true", help="coco: also annotate the gingiva (category 1)")
    exp.add_argument("--rows-per-shard", type=positive_int, default=32, metavar="N",
                     help="hf: samples per Parquet file")
    exp.set_defaults(func=_cmd_export)


def _cmd_export(args: argparse.Namespace) -> int:
    options = {"bop": {"depth_scale_mm": args.depth_scale, "split": args.split},
               "coco": {"gingiva": args.gingiva},
               "hf": {"rows_per_shard": args.rows_per_shard}}[args.format]
    bars: list = []  # made at the first progress report: a refused export prints no bar

    def progress(done: int, total: int) -> None:
        if not bars:
            bars.append(progress_bar(total=total, unit="sample",
                             desc=f"export {args.format}"))
        bars[0].n = done
        bars[0].refresh()

    try:
        result = export(args.dataset, args.out, format=args.format, progress=progress, **options)
    finally:
        for bar in bars:
            bar.close()
    for line in result.skipped:
        print(f"left out: {line}", file=sys.stderr)
    written = ", ".join(f"{name} {n}" for name, n in result.counts.items())
    print(f"{result.n_samples} samples exported as {args.format} into {result.out} (files: {written})",
          file=sys.stderr)
    return 0
