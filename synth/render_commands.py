"""synth's rendering commands: `toothbench generate`, `merge`, `verify`, `scenes`."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from synth.cli import nonnegative_int, positive_int
from synth.core.dataset import verify
from synth.core.errors import InputError
from synth.core.progress import progress_bar
from synth.generation import generate
from synth.scene_config import SCENES_DIR, builtin_scenes, load_scene
from synth.shards import merge_shards, parse_shard

__all__ = ["register"]


def register(subparsers: argparse._SubParsersAction, *, formatter_class: type) -> None:
    """Add `generate`, `merge`, `verify` and `scenes` to the top-level parser."""
    gen = subparsers.add_parser(
        "generate", help="render a ground-truth dataset of a scene", formatter_class=formatter_class,
        description="Render N samples of SCENE (a TOML file or a built-in scene name) into --out in the "
                    "dataset layout of the README ('Datasets'). Sample i depends only on the scene, --seed and i.",
        epilog="example:\n  toothbench generate default --out data26 --n 100 --seed 0\n"
               "  toothbench generate default --out data26 --n 100 --seed 0 --resume\n"
               "  # one task of a Slurm job array (sbatch --array=1-8), then `toothbench merge`:\n"
               "  toothbench generate default --out shards/$SLURM_ARRAY_TASK_ID --n 100 --seed 0 "
               "--shard $SLURM_ARRAY_TASK_ID/8")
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
    gen.add_argument("--shard", type=_shard, default=None, metavar="I/N",
                     help="render only shard I of N (I from 1 to N: the samples i with i %% N == I-1) "
                     "into --out, its own dataset folder; join the N shards with `toothbench merge`")
    gen.set_defaults(func=_cmd_generate)

    merge = subparsers.add_parser(
        "merge", help="join the shards of a `generate --shard I/N` run into one dataset",
        formatter_class=formatter_class,
        description="Check that the SHARD folders are the N shards of one `generate --shard I/N` run "
                    "(the same scene, seed, spp, Mitsuba variant and versions; shards 1..N once each, "
                    "each complete), verify each, and write a new dataset into --out: the dataset "
                    "the unsharded run writes (sample folders byte for byte, manifest in sample "
                    "order and chained afresh, dataset.json without the shard record). The shards are "
                    "only read; --out must be new or empty.",
        epilog="example:\n  toothbench merge shards/* --out data26\n  toothbench verify data26")
    merge.add_argument("shards", type=Path, nargs="+", metavar="SHARD", help="shard dataset folders")
    merge.add_argument("--out", required=True, type=Path, help="new or empty folder for the dataset")
    merge.set_defaults(func=_cmd_merge)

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


def _shard(text: str) -> tuple[int, int]:
    try:
        return parse_shard(text)
    except InputError as error:
        raise argparse.ArgumentTypeError(str(error).removeprefix(f"--shard {text!r}: ")) from None


def _progress_bar(desc: str):
    """A progress callback that makes its tqdm bar at the first report (a refused run prints no
    bar), and the list that holds it, to close."""
    bars: list = []

    def progress(done: int, total: int) -> None:
        if not bars:
            bars.append(progress_bar(total=total, unit="sample", desc=desc))
        bars[0].n = done
        bars[0].refresh()

    return progress, bars


def _cmd_merge(args: argparse.Namespace) -> int:
    progress, bars = _progress_bar("merge")
    try:
        result = merge_shards(args.shards, args.out, progress=progress)
    finally:
        for bar in bars:
            bar.close()
    print(f"merged {len(result.shards)} shards ({result.n_samples} samples) into {result.root}",
          file=sys.stderr)
    return 0


def _cmd_generate(args: argparse.Namespace) -> int:
    config = load_scene(args.scene)
    progress, bars = _progress_bar("generate" if args.shard is None else
                                   f"generate shard {args.shard[0]}/{args.shard[1]}")
    try:
        result = generate(config, args.out, n=args.n, seed=args.seed, spp=args.spp,
                          workers=args.workers, scheduler=args.scheduler, shard=args.shard,
                          resume=args.resume, scene_file=str(args.scene), progress=progress)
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
