"""synth's rendering commands: `toothbench generate`, `toothbench verify`, `toothbench scenes`."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from tqdm import tqdm

from synth.cli import nonnegative_int, positive_int
from synth.core.dataset import verify
from synth.generate import generate
from synth.scene_config import SCENES_DIR, builtin_scenes, load_scene

__all__ = ["register"]


def register(subparsers: argparse._SubParsersAction, *, formatter_class: type) -> None:
    """Add `generate`, `verify` and `scenes` to the top-level parser."""
    gen = subparsers.add_parser(
        "generate", help="render a ground-truth dataset of a scene", formatter_class=formatter_class,
        description="Render N samples of SCENE (a TOML file or a built-in scene name) into --out in the "
                    "dataset layout of the README ('Datasets'). Sample i depends only on the scene, --seed and i.",
        epilog="example:\n  toothbench generate default --out data26 --n 100 --seed 0\n"
               "  toothbench generate default --out data26 --n 100 --seed 0 --resume")
    gen.add_argument("scene", metavar="SCENE", help="scene file or built-in name (toothbench scenes)")
    gen.add_argument("--out", required=True, type=Path, help="dataset folder")
    gen.add_argument("--n", required=True, type=positive_int, help="number of samples")
    gen.add_argument("--seed", type=nonnegative_int, default=None, help="seed (default: the scene's)")
    gen.add_argument("--spp", type=positive_int, default=None, help="samples per pixel (default: "
                     "the scene's render.spp)")
    gen.add_argument("--workers", type=positive_int, default=1, help="render processes")
    gen.add_argument("--resume", action="store_true", help="complete an interrupted run in --out")
    gen.add_argument("--scheduler", default=None, metavar="tcp://HOST:PORT",
                     help="render on the workers of this dask.distributed scheduler (start them "
                     "with `dask worker tcp://HOST:PORT --nthreads 1`; needs dask[distributed])")
    gen.set_defaults(func=_cmd_generate)

    ver = subparsers.add_parser(
        "verify", help="check every file of a dataset against its manifest",
        formatter_class=formatter_class,
        description="Check DIR against everything a dataset promises: every file of every sample "
                    "in DIR/manifest.jsonl against its sha256, each manifest line against its "
                    "line_sha256 chain (edited metadata, swapped or removed lines, an edited "
                    "dataset.json), each sample's own record, symbolic links (refused), and files "
                    "or folders that are not part of the dataset. Exit 1 naming each problem.")
    ver.add_argument("dataset", type=Path, metavar="DIR")
    ver.set_defaults(func=_cmd_verify)

    sc = subparsers.add_parser("scenes", help="list the built-in scenes", formatter_class=formatter_class)
    sc.set_defaults(func=_cmd_scenes)


def _cmd_generate(args: argparse.Namespace) -> int:
    config = load_scene(args.scene)
    bars: list[tqdm] = []  # made at the first progress report: a refused run prints no bar

    def progress(done: int, total: int) -> None:
        if not bars:
            bars.append(tqdm(total=total, unit="sample", file=sys.stderr, dynamic_ncols=True,
                             desc="generate"))
        bars[0].n = done
        bars[0].refresh()

    try:
        result = generate(config, args.out, n=args.n, seed=args.seed, spp=args.spp,
                          workers=args.workers, scheduler=args.scheduler, resume=args.resume,
                          scene_file=str(args.scene), progress=progress)
    finally:
        for bar in bars:
            bar.close()
    print(f"{result.written} samples written, {result.skipped} already complete, in {result.root} "
          f"({result.variant})", file=sys.stderr)
    return 0


def _cmd_verify(args: argparse.Namespace) -> int:
    report = verify(args.dataset)
    for sid, problems in report.problems.items():
        for problem in problems:
            print(f"{sid}: {problem}")
    if report.ok:
        print(f"{args.dataset}: {report.n_samples} samples, all files match the manifest")
        return 0
    bad = len([k for k in report.problems if k != "dataset"])
    whole = " and problems with the dataset as a whole" if "dataset" in report.problems else ""
    print(f"{args.dataset}: {bad} bad of {report.n_samples} samples{whole}", file=sys.stderr)
    return 1


def _cmd_scenes(args: argparse.Namespace) -> int:
    for name in builtin_scenes():
        print(f"{name}\t{SCENES_DIR / (name + '.toml')}")
    return 0
