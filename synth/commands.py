"""synth's subcommands: `toothbench teeth sample|extract|sheet` and `toothbench info`."""

from __future__ import annotations

import argparse
import hashlib
import json
import platform
import time
import warnings
from pathlib import Path
from typing import Any

import numpy as np
import trimesh

from synth import __version__
from synth.cli import nonnegative_int, positive_int
from synth.core.dataset import json_default
from synth.core.errors import InputError
from synth.core.fdi import validate_fdi
from synth.core.io import atomic_write
from synth.core.meshio import UNIT_SCALES, load_mesh
from synth.core.paths import output_file
from synth.core.progress import logger, progress_bar
from synth.mitsuba_env import choose_variant, find_llvm
from synth.teeth.base import require_watertight
from synth.teeth.jaw import load_jaw_scan
from synth.teeth.jaw_frame import extract_tooth
from synth.teeth.sheet import contact_sheet, write_contact_sheet
from synth.teeth.sources import source_from_spec

__all__ = ["register", "write_tooth", "read_tooth_record"]

_LOG = logger(__name__)


def register(subparsers: argparse._SubParsersAction, *, formatter_class: type) -> None:
    """Add synth's commands to the top-level parser."""
    info = subparsers.add_parser("info", help="versions of toothbench and its tools, and the "
                                 "rendering backend this machine will use",
                                 formatter_class=formatter_class)
    info.set_defaults(func=_cmd_info)

    teeth = subparsers.add_parser(
        "teeth", help="sample, extract and look at tooth meshes", formatter_class=formatter_class,
        description="Tooth sources: procedural crowns, samples of a real-population SSM, and teeth "
                    "extracted from intraoral scans.")
    teeth_sub = teeth.add_subparsers(dest="teeth_command", metavar="ACTION", required=True)

    sample = teeth_sub.add_parser(
        "sample", help="write N individuals of one or more tooth types", formatter_class=formatter_class,
        description="Write one PLY (tooth local frame, mm) and one JSON of parameters per tooth.\n"
                    "Individual i of a tooth uses seed SEED+i; the same seed gives the same mesh.",
        epilog="sources:\n  procedural       our anatomical generator (no data needed)\n"
               "  ssm:PATH         samples of a real-population SSM (e.g. ../shared/data/sjtu-teeth/ssm)\n"
               "  ios:PATH         a tooth mesh file, a folder of them, or a labelled jaw scan\n\n"
               "example:\n  toothbench teeth sample --tooth 26 --n 50 --seed 0 --out teeth26")
    sample.add_argument("--tooth", required=True, type=_fdi_list, metavar="FDI[,FDI...]",
                        help="FDI number(s), e.g. 26 or 25,26,27")
    sample.add_argument("--n", type=positive_int, default=1, help="individuals per tooth")
    sample.add_argument("--seed", type=nonnegative_int, default=0, help="seed of the first individual")
    sample.add_argument("--source", default="procedural", help="teeth source (see below)")
    sample.add_argument("--out", required=True, type=Path, help="output folder")
    sample.add_argument("--resume", action="store_true",
                        help="keep the teeth already complete in --out and write the rest")
    sample.add_argument("--require-watertight", action="store_true",
                        help="stop with an error at a crown that is not closed (e.g. for volumetric "
                             "rendering)")
    sample.set_defaults(func=_cmd_sample)

    extract = teeth_sub.add_parser(
        "extract", help="cut one tooth out of a labelled jaw scan", formatter_class=formatter_class,
        description="Extract the tooth FDI from a labelled scan (Teeth3DS OBJ + JSON, or VTK .vtp "
                    "with a per-cell label array) into its local frame (arch axes, origin at its "
                    "centroid, +Z occlusal), cap its cervical opening, and write it as F.ply with "
                    "F.json beside it. With --context, the neighbours and gingiva are written too.",
        epilog="example:\n  toothbench teeth extract ../shared/data/mesh-labeler/Example_01.vtp "
               "--fdi 26 --out tooth26.ply --context")
    extract.add_argument("scan", type=Path, help="jaw scan (.obj with .json labels, or .vtp)")
    extract.add_argument("--fdi", required=True, type=_fdi, help="FDI number of the tooth")
    extract.add_argument("--out", required=True, type=Path, help="output .ply")
    extract.add_argument("--labels", type=Path, default=None,
                         help="Teeth3DS label JSON (default: beside the OBJ, same stem)")
    extract.add_argument("--label-map", default=None,
                         help="label-to-FDI mapping: 'mesh-labeler' (the default for .vtp: labels "
                              "1-16 = FDI 18..11, 21..28), 'mesh-labeler-lower' (48..41, 31..38) "
                              "or 'fdi' (the default for Teeth3DS: labels are FDI numbers)")
    extract.add_argument("--label-array", default=None,
                         help="name of the per-cell label array of a .vtp scan (default: found)")
    extract.add_argument("--units", default="auto", choices=["auto", *UNIT_SCALES],
                         help="units of the scan ('auto' refuses files that look like metres)")
    extract.add_argument("--no-cap", action="store_true", help="leave the cervical opening open")
    extract.add_argument("--context", action="store_true",
                         help="also write F_neighbour_<FDI>.ply and F_gingiva.ply")
    extract.set_defaults(func=_cmd_extract)

    sheet = teeth_sub.add_parser(
        "sheet", help="a contact sheet (PNG) of the tooth meshes in a folder",
        formatter_class=formatter_class,
        description="Render every .ply in DIR off screen from a few views, at one common scale, "
                    "into one PNG.")
    sheet.add_argument("folder", type=Path, metavar="DIR", help="folder of .ply files")
    sheet.add_argument("--out", required=True, type=Path, help="output .png")
    sheet.add_argument("--views", default="occlusal,oblique",
                       help="comma-separated views: occlusal, oblique, buccal, lingual, mesial")
    sheet.add_argument("--tile", type=positive_int, default=256, help="tile size in pixels")
    sheet.add_argument("--columns", type=positive_int, default=None, help="cells per row")
    sheet.set_defaults(func=_cmd_sheet)


# ---------------------------------------------------------------------------------------------------
# argument types: argparse turns their ValueError/TypeError into a usage error naming the option.

def _fdi(text: str) -> int:
    try:
        return validate_fdi(int(text))
    except (InputError, ValueError) as error:
        raise argparse.ArgumentTypeError(str(error) if isinstance(error, InputError) else
                                         f"{text!r} is not an FDI number (e.g. 26)") from None


def _fdi_list(text: str) -> list[int]:
    return [_fdi(part.strip()) for part in text.split(",") if part.strip()]


# ---------------------------------------------------------------------------------------------------

def write_tooth(tooth, path: Path) -> dict[str, Any]:
    """Write `tooth.mesh` as binary PLY at `path` and its record as JSON beside it (same stem).

    The JSON is written last, so its presence marks a complete tooth. Returns the record.
    """
    ply = trimesh.exchange.ply.export_ply(tooth.mesh, encoding="binary")
    atomic_write(path, ply)
    record = {
        "fdi": tooth.fdi,
        "seed": tooth.seed,
        "source": tooth.source,
        "file": path.name,
        "sha256": hashlib.sha256(ply).hexdigest(),
        "units": "mm",
        "frame": "tooth local: origin at centroid, +Z occlusal, arch axes",
        "watertight": bool(tooth.mesh.is_watertight),
        "n_vertices": int(len(tooth.mesh.vertices)),
        "n_faces": int(len(tooth.mesh.faces)),
        "extents_mm": np.round(tooth.mesh.extents, 4).tolist(),
        "volume_mm3": float(tooth.mesh.volume) if tooth.mesh.is_watertight else None,
        "params": tooth.params,
        "toothbench": __version__,
    }
    text = json.dumps(record, indent=1, default=json_default, sort_keys=False)
    atomic_write(path.with_suffix(".json"), text.encode())
    return record


def read_tooth_record(ply: Path) -> dict[str, Any] | None:
    """The JSON record beside a tooth PLY, or None when there is none."""
    meta = ply.with_suffix(".json")
    if not meta.exists():
        return None
    try:
        return json.loads(meta.read_text())
    except json.JSONDecodeError as error:
        raise InputError(f"{meta} is not valid JSON ({error}); delete it or regenerate the tooth") from None


def _cmd_sample(args: argparse.Namespace) -> int:
    source = source_from_spec(args.source)
    missing = [f for f in args.tooth if f not in source.available()]
    if missing:
        raise InputError(f"source {args.source!r} has no tooth {missing}; it has "
                         f"{list(source.available())}")
    out: Path = args.out
    if out.exists() and not out.is_dir():
        raise InputError(f"--out {out} is a file; give a folder")
    if out.is_dir() and any(out.glob("*.ply")) and not args.resume:
        raise InputError(f"--out {out} already holds teeth; pass --resume to complete it, or "
                         "choose an empty folder")
    out.mkdir(parents=True, exist_ok=True)
    jobs = [(fdi, args.seed + i) for fdi in args.tooth for i in range(args.n)]
    done = skipped = 0
    with progress_bar(jobs, desc=f"teeth ({args.source})", unit="tooth") as bar:
        for fdi, seed in bar:
            path = out / f"{fdi}_{seed:04d}.ply"
            if args.resume and path.with_suffix(".json").exists() and path.exists():
                skipped += 1
                continue
            bar.set_postfix_str(f"{fdi} seed {seed}")
            t0 = time.perf_counter()
            tooth = source.sample(fdi, seed)
            _LOG.debug("tooth %d seed %d: %d vertices, %d faces in %.2f s -> %s", fdi, seed,
                       len(tooth.mesh.vertices), len(tooth.mesh.faces), time.perf_counter() - t0, path)
            if args.require_watertight:
                what = tooth.params.get("file") or f"tooth {fdi} seed {seed} of {args.source}"
                require_watertight(tooth.mesh, what=str(what), why="--require-watertight was given")
            write_tooth(tooth, path)
            done += 1
    print(f"wrote {done} teeth to {out}" + (f" ({skipped} already there)" if skipped else ""))
    return 0


def _cmd_extract(args: argparse.Namespace) -> int:
    output_file(args.out, suffixes=(".ply",))
    scan = load_jaw_scan(args.scan, labels=args.labels, label_map=args.label_map,
                         label_array=args.label_array, units=args.units)
    tooth = extract_tooth(scan, args.fdi, cap=not args.no_cap)
    record = write_tooth(tooth, args.out)
    if args.context:
        for fdi, mesh in tooth.neighbours.items():
            path = args.out.with_name(f"{args.out.stem}_neighbour_{fdi}.ply")
            atomic_write(path, trimesh.exchange.ply.export_ply(mesh, encoding="binary"))
        if tooth.gingiva is not None:
            path = args.out.with_name(f"{args.out.stem}_gingiva.ply")
            atomic_write(path, trimesh.exchange.ply.export_ply(tooth.gingiva, encoding="binary"))
    ext = record["extents_mm"]
    print(f"tooth {args.fdi}: {record['n_faces']} faces, extents {ext[0]:.2f} x {ext[1]:.2f} x "
          f"{ext[2]:.2f} mm, watertight {record['watertight']}; neighbours "
          f"{sorted(tooth.neighbours) or 'none'} -> {args.out}")
    return 0


def _cmd_sheet(args: argparse.Namespace) -> int:
    if not args.folder.is_dir():
        raise InputError(f"{args.folder} is not a folder of .ply files")
    plys = sorted(p for p in args.folder.glob("*.ply") if "_neighbour_" not in p.stem
                  and not p.stem.endswith("_gingiva"))
    if not plys:
        raise InputError(f"{args.folder} holds no .ply files; write some with "
                         "'toothbench teeth sample'")
    views = [v.strip() for v in args.views.split(",") if v.strip()]
    meshes, labels = [], []
    for ply in plys:
        meshes.append(load_mesh(ply))
        record = read_tooth_record(ply) or {}
        label = ply.stem
        if record:
            label = f"{record.get('fdi')} seed {record.get('seed')}  {record.get('source', '')}"[:60]
        labels.append(label)
    with progress_bar(total=len(meshes), desc="rendering", unit="tooth") as bar:
        image = contact_sheet(meshes, labels, views=views, tile_px=args.tile, columns=args.columns,
                              progress=bar.update)
    write_contact_sheet(image, args.out)
    print(f"wrote {args.out} ({len(meshes)} teeth, {image.shape[1]}x{image.shape[0]} px)")
    return 0


def _cmd_info(args: argparse.Namespace) -> int:
    from importlib import metadata

    print(f"toothbench {__version__} on Python {platform.python_version()} ({platform.machine()})")
    for name in ("numpy", "scipy", "trimesh", "open3d", "opencv-python-headless", "scikit-image",
                 "mitsuba", "drjit", "pydantic", "pyvista", "dask", "distributed", "pyoidn", "onnxruntime"):
        try:
            version = metadata.version(name)
        except metadata.PackageNotFoundError:
            version = "not installed"
        print(f"  {name:24s} {version}")
    llvm = find_llvm()
    print(f"  libLLVM for Dr.Jit       {llvm or 'none found: rendering falls back to scalar_rgb'}")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the missing-LLVM warning is the line above
        variant = choose_variant()
    print(f"  Mitsuba variant          {variant} (what generate and suites render with here)")
    return 0
