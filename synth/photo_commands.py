"""`toothbench photo import`, `photo check` and `photo twins`: real photographs as dataset samples,
and their digital twins."""

from __future__ import annotations

import argparse
from pathlib import Path

from synth.cli import positive_float, positive_int
from synth.core import fdi as fdi_mod
from synth.core.errors import InputError
from synth.core.progress import logger, progress_bar
from synth.photos import (
    POSTERIOR,
    analyse_photo,
    check_json,
    crowns_in_local_frames,
    import_photos,
    photo_files,
    read_fit,
    read_fit_relation,
    summary_lines,
)
from synth.scene_config import load_scene
from synth.twins import render_twins

__all__ = ["register"]

_LOG = logger(__name__)


def _photo_list(text: str) -> list[int]:
    try:
        values = [int(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: expected photo indices such as 0,1") from None
    if not values or min(values) < 0:
        raise argparse.ArgumentTypeError(f"{text!r}: expected non-negative photo indices such as 0,1")
    return values


def _teeth(text: str) -> list[int] | None:
    if text == "posterior":
        return list(POSTERIOR)
    if text == "all":
        return None
    try:
        return [fdi_mod.validate_fdi(int(v)) for v in text.split(",") if v.strip()]
    except (ValueError, InputError) as error:
        raise argparse.ArgumentTypeError(f"{text!r}: expected 'posterior', 'all' or FDI numbers "
                                         f"such as 16,26 ({error})") from None


def register(subparsers: argparse._SubParsersAction, *, formatter_class: type) -> None:
    """Add `photo import`, `photo check` and `photo twins` to the top-level parser."""
    photo = subparsers.add_parser(
        "photo", help="real photographs with real crowns as dataset samples",
        formatter_class=formatter_class,
        description="Real intra-oral photographs as samples of the dataset layout (README, 'Real "
                    "photographs'): the photo, the tooth's region filled from hand-drawn boundary "
                    "lines, the camera of a saved fit refined to the real crowns' outlines, and the "
                    "real crown as tooth.ply.")
    sub = photo.add_subparsers(dest="photo_command", metavar="ACTION", required=True)

    def common(p: argparse.ArgumentParser) -> None:
        p.add_argument("folder", type=Path, metavar="FOLDER",
                       help="folder with photo_<i>.png, boundary_<i>.png and the fit (.h5)")
        p.add_argument("--crowns", required=True, type=Path,
                       help="folder of the patient's crowns, one mesh per tooth named with its FDI "
                            "number, in the arch frame (x patient's left, y up, z anterior)")
        p.add_argument("--photos", type=_photo_list, default=[0, 1], metavar="I[,I...]",
                       help="photo indices (photo_<i>.png; the fit's i-th camera) (default: 0,1)")
        p.add_argument("--fit", type=Path, default=None,
                       help="the saved fit (default: the one .h5 file in FOLDER)")
        p.add_argument("--min-iou", type=positive_float, default=0.5,
                       help="least IoU of a crown's projection and a region for a match")
        p.add_argument("--no-refine", action="store_true",
                       help="keep the fit's camera instead of refining its pose to the crowns' outlines")

    imp = sub.add_parser(
        "import", help="write a dataset of real samples", formatter_class=formatter_class,
        description="Write one sample per matched target tooth of each photo into --out (a new "
                    "folder), print the camera check (outline distance of each projected crown to "
                    "its boundary, px).",
        epilog="example:\n  toothbench photo import ../shared/data/sjtu-teeth/photos/patient0 \\\n"
               "      --crowns ../shared/data/sjtu-teeth/crowns/patient0 --out real0")
    common(imp)
    imp.add_argument("--out", required=True, type=Path, help="the dataset folder to write")
    imp.add_argument("--teeth", type=_teeth, default=list(POSTERIOR), metavar="posterior|all|FDI,...",
                     help="which matched teeth become samples (default: posterior, premolars and molars)")
    imp.set_defaults(func=_cmd_import)

    tw = sub.add_parser(
        "twins", help="render the digital twin of every real sample", formatter_class=formatter_class,
        description="Render each sample of PHOTOS (a dataset of 'photo import') again: the same crown "
                    "through the same camera, with its real neighbours, a procedural gingiva and "
                    "SCENE's materials, light and sensor (synth.twins). The twins keep the samples' ids.",
        epilog="example:\n  toothbench photo twins real0 --out real0-twins --scene default")
    tw.add_argument("photos", type=Path, metavar="PHOTOS", help="a dataset written by 'photo import'")
    tw.add_argument("--out", required=True, type=Path, help="the twin dataset folder")
    tw.add_argument("--scene", default="default", help="scene file or built-in name ('fast' preset)")
    tw.add_argument("--spp", type=positive_int, default=None, help="samples per pixel (default: the scene's)")
    tw.add_argument("--resume", action="store_true", help="complete an interrupted run in --out")
    tw.set_defaults(func=_cmd_twins)

    chk = sub.add_parser(
        "check", help="the camera check only (writes nothing)", formatter_class=formatter_class,
        description="Match the crowns to the boundary regions and measure each projected crown's "
                    "outline against its region's, through the fit's and the refined camera.")
    common(chk)
    chk.add_argument("--json", action="store_true", help="print JSON instead of lines")
    chk.set_defaults(func=_cmd_check)


def _inputs(args: argparse.Namespace) -> tuple[Path, list[tuple[int, Path, Path]]]:
    return photo_files(args.folder, args.photos, fit=args.fit)


def _cmd_import(args: argparse.Namespace) -> int:
    fit, photos = _inputs(args)
    bar: list = []

    def progress(done: int, total: int) -> None:
        if not bar:
            bar.append(progress_bar(total=total, unit="sample", desc="import"))
        bar[0].n = done
        bar[0].refresh()

    _LOG.info("matching the crowns to %d photo(s) and refining their cameras (about 5 s each)", len(photos))
    try:
        analyses = import_photos(photos, fit, args.crowns, args.out, teeth=args.teeth, min_iou=args.min_iou,
                                 refine=not args.no_refine, progress=progress)
    finally:
        for b in bar:
            b.close()
    print("\n".join(summary_lines(analyses)))
    n = sum(1 for a in analyses for t in a.teeth if args.teeth is None or t in args.teeth)
    _LOG.info("%d samples written in %s", n, args.out)
    return 0


def _cmd_twins(args: argparse.Namespace) -> int:
    config = load_scene(args.scene)
    bar: list = []

    def progress(done: int, total: int) -> None:
        if not bar:
            bar.append(progress_bar(total=total, unit="sample", desc="twins"))
        bar[0].n = done
        bar[0].refresh()

    try:
        written = render_twins(args.photos, config, args.out, spp=args.spp, scene_file=str(args.scene),
                               resume=args.resume, progress=progress)
    finally:
        for b in bar:
            b.close()
    _LOG.info("%d twins written in %s", written, args.out)
    return 0


def _cmd_check(args: argparse.Namespace) -> int:
    fit, photos = _inputs(args)
    fits = read_fit(fit)
    relation = read_fit_relation(fit)
    crowns = crowns_in_local_frames(args.crowns)
    analyses = []
    for index, photo, boundary in photos:
        if not 0 <= index < len(fits):
            raise InputError(f"photo index {index}: the fit {fit} holds {len(fits)} photos "
                             f"(0-{len(fits) - 1})")
        analyses.append(analyse_photo(index, photo, boundary, fits[index], crowns, min_iou=args.min_iou,
                                      refine=not args.no_refine, relation=relation))
    print(check_json(analyses) if args.json else "\n".join(summary_lines(analyses)))
    return 0
