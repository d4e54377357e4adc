"""Benchmark data: the validation splits every default beyond the paper was chosen on, as suites.

Each default of the methods beyond the paper (bench/FINDINGS.md) was chosen on validation splits:
new render seeds, new individuals, teeth no test suite holds; the Table 3 test suites (seeds 0-2)
ran once after each choice. This module is the one list of those splits, so that a number in
FINDINGS can be traced to its data and the data rendered again (about 10 minutes per split on
2 cores):

    python bench/splits.py list
    python bench/splits.py write C --out val/C          # the suite files only
    python bench/splits.py render C --out val/C         # ... and render them with `toothbench suite`
    python bench/recon_sweep.py $(cat val/C/datasets.txt) --methods shading-relief --out sweep.json

A split is up to four kinds of teeth, each the make of a Table 3 test suite with other seeds:

- ``procedural``: `paper_table3` (procedural teeth 26 and 45, both views, `individuals` per seed);
- ``ssm``: `paper_table3_ssm` (re-meshed samples of the sjtu SSM);
- ``unseen``: `paper_table3_unseen` (the 26 of `mesh-labeler/Example_01.vtp`, a real crown the SSM
  never saw; the same crown as the test suite's, other render seeds);
- ``patientlike``: patient0's contralateral crowns mirrored into the known teeth (its 16 as a 26, its
  35 as a 45; `bench/mirror_crowns.py`): teeth of the test patient that no test suite holds.

The suites hold `mean-shape` alone (the sweeps run the methods); oracle masks, the default scene.
`check_disjoint` (and the tests) refuse a split that reuses a test suite's or a training suite's
seed for the same kind of tooth.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tomllib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

if not __package__:
    # run as `python bench/splits.py`: bench/ leads sys.path and its recon.py would shadow the recon
    # package; put the repository there instead
    _here = Path(__file__).resolve().parent
    sys.path[:] = [str(_here.parent)] + [p for p in sys.path if Path(p or ".").resolve() != _here]

from bench.mirror_crowns import mirror_pair  # noqa: E402
from eval.suite_config import load_suite, set_scene_field, suite_from_dict  # noqa: E402
from synth.core.errors import InputError  # noqa: E402
from synth.core.io import atomic_write  # noqa: E402
from synth.core.paths import shared_root  # noqa: E402
from synth.scene_config import SCENES_DIR, load_scene, scene_from_dict  # noqa: E402

__all__ = ["Kind", "KINDS", "SPLITS", "TEST_SUITES", "TRAINING_SUITES", "PATIENT_PAIRS", "split_suites",
           "suite_toml", "write_split", "check_disjoint", "main"]

REPO = Path(__file__).resolve().parents[1]


@dataclass(frozen=True)
class Kind:
    """How one kind of tooth is rendered: its teeth, views, individuals per seed and tooth source."""

    teeth: tuple[int, ...]
    views: tuple[int, ...]
    individuals: int
    source: str | None       # the ``tooth.source`` override; None: the scene's (procedural)


#: The kinds of tooth a split may hold (module docstring). ``{crowns}`` is the split's mirrored crowns.
KINDS = {
    "procedural": Kind((26, 45), (1, 2), 4, None),
    "ssm": Kind((26, 45), (1, 2), 4, "ssm:{shared}/data/sjtu-teeth/ssm?remesh_mm=0.1"),
    "unseen": Kind((26,), (1, 2), 1, "ios:{shared}/data/mesh-labeler/Example_01.vtp?label_map=mesh-labeler"),
    "patientlike": Kind((26, 45), (1, 2), 1, "ios:{crowns}?frame=arch"),
}
#: The crowns mirrored for ``patientlike``: (patient0's tooth, the tooth it stands for).
PATIENT_PAIRS = ((16, 26), (35, 45))
_seeds = lambda first, n: tuple(range(first, first + n))  # noqa: E731

#: The validation splits: name -> (kind -> seeds, what the split served). Kinds with other
#: individuals or views than `KINDS` say so as (seeds, individuals, views).
SPLITS: dict[str, tuple[dict[str, tuple], str]] = {
    "design": ({"procedural": ((700,), 6, (1,)), "ssm": ((710,), 4, (1,))},
               "the relief's smoothness (view 1 only); bench/fit_causes.py's causes (seed 700)"),
    "A": ({"procedural": (720,), "ssm": (721,), "unseen": _seeds(730, 8)},
          "the prior for real teeth, prior = auto; a fresh check of tilt_gain"),
    "B": ({"procedural": (740,), "ssm": (741,), "unseen": _seeds(740, 8)},
          "tilt_gain (with C), the pose floor, two-view-relief's base (with A, C)"),
    "C": ({"procedural": (750,), "ssm": (751,), "unseen": _seeds(750, 8)},
          "tilt_gain (with B), two-view-relief's tilt_gain, the sigma scales (with D, E, PL)"),
    "D": ({"procedural": (760,), "ssm": (761,), "unseen": _seeds(760, 8)},
          "shading-relief's tilt_gain default (fresh), the feature clip, the sigma scales"),
    "PL": ({"patientlike": _seeds(770, 6)},
           "the sigma scales with patient-like crowns, the premolar's prior"),
    "E": ({"procedural": (780,), "ssm": (781,), "unseen": _seeds(780, 8), "patientlike": _seeds(776, 4)},
          "a fresh check of the sigma's relief factor; pooled into the shipped sigma"),
    "W": ({"ssm": (790,), "unseen": _seeds(790, 4)},
          "what a wider second view (camera.stage_deg) gives the two-view methods; nothing chosen"),
}
#: The test suites (run once after each choice) and the kind each renders.
TEST_SUITES = {"paper_table3": "procedural", "paper_table3_ssm": "ssm", "paper_table3_unseen": "unseen",
               "paper_table3_real": "patient0"}
#: The priors' training renders (train/suites/) and their kinds.
TRAINING_SUITES = {"procedural-s800": "procedural", "procedural-s830": "procedural", "ssm-s810": "ssm",
                   "ssm-s831": "ssm"}


def _entry(kind: str, spec: tuple) -> tuple[tuple[int, ...], int, tuple[int, ...]]:
    """(seeds, individuals, views) of one kind of a split, from its seeds or its triple."""
    if spec and isinstance(spec[0], tuple):
        seeds, individuals, views = spec
    else:
        seeds, individuals, views = spec, KINDS[kind].individuals, KINDS[kind].views
    return tuple(seeds), int(individuals), tuple(views)


def _entries(name: str) -> dict[str, tuple[tuple[int, ...], int, tuple[int, ...]]]:
    if name not in SPLITS:
        raise InputError(f"split {name!r}: no such validation split; expected one of {', '.join(SPLITS)}")
    return {kind: _entry(kind, spec) for kind, spec in SPLITS[name][0].items()}


def split_suites(name: str, *, crowns: Path | None = None, methods: Sequence[str] = (),
                 overrides: Mapping[str, Any] | None = None) -> dict[str, dict]:
    """The suite of each kind of split `name`, as the dict a suite file parses to (validated).

    `crowns` is the folder of the mirrored crowns a ``patientlike`` kind reads (`write_split` makes it);
    `methods` are run after `mean-shape` (each with the sjtu SSM and its defaults), `overrides` are
    more ``[scene_overrides]`` (dotted scene fields, e.g. ``camera.stage_deg``).
    """
    extra = _checked(overrides) if overrides else {}
    suites = {}
    for kind, (seeds, individuals, views) in _entries(name).items():
        spec = KINDS[kind]
        data: dict = {"name": f"validation-{name}-{kind}", "scene": "default", "teeth": list(spec.teeth),
                      "views": list(views), "seeds": list(seeds), "individuals": individuals}
        if spec.source is not None:
            if "{crowns}" in spec.source and crowns is None:
                raise InputError(f"split {name!r}: its {kind} teeth need the mirrored crowns' folder")
            data["scene_overrides"] = {"tooth.source": spec.source.replace("{crowns}", str(crowns))}
        if extra:
            data["scene_overrides"] = {**extra, **data.get("scene_overrides", {})}
        data["metrics"] = {"align": True, "n_samples": 20000}
        data["ablations"] = {"segmenter": "oracle"}
        data["methods"] = [{"name": m, "options": {"ssm": "sjtu"}}
                           for m in ["mean-shape", *(m for m in methods if m != "mean-shape")]]
        suite_from_dict(data, source=f"split {name} {kind}")
        suites[kind] = data
    return suites


def _checked(overrides: Mapping[str, Any]) -> dict[str, Any]:
    """`overrides` once they set fields of the default scene to values it accepts."""
    if "tooth.source" in overrides:
        raise InputError("--set tooth.source: each kind of a split sets its own tooth source")
    scene = load_scene("default").model_dump(mode="json")
    for key, value in overrides.items():
        set_scene_field(scene, key, value, what="--set")
    scene_from_dict(scene, source="the default scene with --set", base=SCENES_DIR)
    return dict(overrides)


def _value(value) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, (int, float)):
        return repr(value)
    if isinstance(value, str):
        return json.dumps(value)
    if isinstance(value, list):
        return "[" + ", ".join(_value(v) for v in value) + "]"
    raise TypeError(f"no TOML form for {value!r}")


def suite_toml(data: dict, *, header: str = "") -> str:
    """`data` (a `split_suites` entry) as suite-file text."""
    lines = [f"# {line}" if line else "#" for line in header.splitlines()]
    lines += [f"{key} = {_value(value)}" for key, value in data.items() if not isinstance(value, (dict, list))
              or (isinstance(value, list) and not any(isinstance(v, dict) for v in value))]
    for key in ("scene_overrides", "metrics", "ablations"):
        if key in data:
            lines += ["", f"[{key}]"] + [f"{json.dumps(k) if '.' in k else k} = {_value(v)}"
                                         for k, v in data[key].items()]
    for method in data["methods"]:
        lines += ["", "[[methods]]", f"name = {_value(method['name'])}", "[methods.options]"]
        lines += [f"{k} = {_value(v)}" for k, v in method["options"].items()]
    return "\n".join(lines) + "\n"


def write_split(name: str, out: Path, *, methods: Sequence[str] = (),
                overrides: Mapping[str, Any] | None = None) -> dict[str, Path]:
    """Write split `name`'s suite files into ``out/suites/`` (and its mirrored crowns into
    ``out/crowns/`` where it holds patient-like teeth); the suite file of each kind. `methods` and
    `overrides` as `split_suites`."""
    kinds = _entries(name)
    crowns = None
    if "patientlike" in kinds:
        source = shared_root() / "data" / "sjtu-teeth" / "crowns" / "patient0"
        if not source.is_dir():
            raise InputError(f"split {name!r}: its patient-like teeth are mirrored from {source}, which is "
                             "missing; set TOOTHBENCH_SHARED to the shared folder")
        crowns = (out / "crowns").resolve()
        crowns.mkdir(parents=True, exist_ok=True)
        for src, dst in PATIENT_PAIRS:
            mirror_pair(source, crowns, src, dst)
    files = {}
    for kind, data in split_suites(name, crowns=crowns, methods=methods, overrides=overrides).items():
        path = out / "suites" / f"{kind}.toml"
        path.parent.mkdir(parents=True, exist_ok=True)
        header = (f"Validation split {name}, {kind} teeth (bench/splits.py; {SPLITS[name][1]}).\n"
                  f"  toothbench suite {path} --out RUN --data-dir DATA --workers 2")
        atomic_write(path, suite_toml(data, header=header).encode())
        load_suite(path)  # the file reads back as a suite
        files[kind] = path
    return files


def _suite_seeds(folder: Path, suites: dict[str, str]) -> dict[str, set[int]]:
    """Kind -> the seeds the suite files ``folder/<name>.toml`` of `suites` (name -> kind) render."""
    seeds: dict[str, set[int]] = {}
    for suite, kind in suites.items():
        seeds.setdefault(kind, set()).update(load_suite(folder / f"{suite}.toml").seeds)
    return seeds


def check_disjoint(splits: dict | None = None, *, test: dict[str, set[int]] | None = None,
                   training: dict[str, set[int]] | None = None) -> None:
    """Refuse a split that shares seeds of the same kind of tooth with another split, a test suite or
    a training suite. `test` and `training` map a kind to its seeds (default: read from the shipped
    suite files)."""
    splits = SPLITS if splits is None else splits
    test = _suite_seeds(REPO / "scenes" / "suites", TEST_SUITES) if test is None else test
    training = _suite_seeds(REPO / "train" / "suites", TRAINING_SUITES) if training is None else training
    seen: dict[tuple[str, int], str] = {}
    for name, (kinds, _) in splits.items():
        for kind, spec in kinds.items():
            for seed in _entry(kind, spec)[0]:
                for what, table in (("test", test), ("training", training)):
                    if seed in table.get(kind, set()):
                        raise InputError(f"split {name!r}: {kind} seed {seed} is a {what} suite's seed")
                if (kind, seed) in seen:
                    other = seen[kind, seed]
                    raise InputError(f"split {name!r}: {kind} seed {seed} is split {other!r}'s too")
                seen[kind, seed] = name


def _cases(name: str) -> dict[str, int]:
    return {kind: len(seeds) * individuals * len(views) * len(KINDS[kind].teeth)
            for kind, (seeds, individuals, views) in _entries(name).items()}


def _override(text: str) -> tuple[str, Any]:
    key, sep, value = text.partition("=")
    if not sep or not key.strip():
        raise InputError(f"--set {text!r}: expected FIELD=VALUE, e.g. camera.stage_deg=15")
    try:
        parsed = tomllib.loads(f"v = {value.strip()}")["v"]
    except tomllib.TOMLDecodeError:
        parsed = value.strip()                      # a bare word: a string
    return key.strip(), parsed


def _span(seeds: list[int]) -> str:
    return f"{min(seeds)}-{max(seeds)}" if len(seeds) > 1 else str(seeds[0])


def _render(name: str, out: Path, files: dict[str, Path], workers: int) -> Path:
    datasets = []
    for kind, path in files.items():
        data = out / f"data-{kind}"
        command = [sys.executable, "-m", "synth.cli", "suite", str(path), "--out", str(out / f"run-{kind}"),
                   "--data-dir", str(data), "--workers", str(workers), "--resume"]
        print(f"{name} {kind}: {' '.join(command)}", flush=True)
        subprocess.run(command, check=True, cwd=REPO)
        datasets += sorted(p for p in data.iterdir() if (p / "manifest.jsonl").is_file())
    listing = out / "datasets.txt"
    atomic_write(listing, "".join(f"--dataset {p}\n" for p in datasets).encode())
    return listing


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                     formatter_class=argparse.RawDescriptionHelpFormatter,
                                     epilog="example:\n  python bench/splits.py render E --out val/E")
    sub = parser.add_subparsers(dest="command", required=True)
    listing = sub.add_parser("list", help="the splits, their seeds and what they served")
    listing.add_argument("--json", action="store_true", help="as JSON")
    for command, text in (("write", "write a split's suite files"),
                          ("render", "write a split's suite files and render its datasets")):
        p = sub.add_parser(command, help=text)
        p.add_argument("split", help=f"one of {', '.join(SPLITS)}")
        p.add_argument("--out", type=Path, required=True, help="folder for suites/, crowns/, data-*/, run-*/")
        p.add_argument("--method", action="append", default=[], metavar="NAME",
                       help="also run this method after mean-shape (repeat)")
        p.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE", dest="overrides",
                       help="a scene field for every suite of the split, e.g. camera.stage_deg=15 (repeat)")
        if command == "render":
            p.add_argument("--workers", type=int, default=2, help="render processes (default 2)")
    args = parser.parse_args(argv)
    try:
        if args.command == "list":
            table = {name: {"kinds": {k: {"seeds": list(s), "individuals": i, "views": list(v)}
                                      for k, (s, i, v) in _entries(name).items()},
                            "cases": _cases(name), "served": SPLITS[name][1]} for name in SPLITS}
            if args.json:
                print(json.dumps(table, indent=1))
            else:
                for name, row in table.items():
                    kinds = "; ".join(f"{k} {_span(r['seeds'])} ({row['cases'][k]})"
                                      for k, r in row["kinds"].items())
                    print(f"{name:7s} {kinds}\n        {row['served']}")
            return 0
        if args.command == "render" and args.workers < 1:
            raise InputError(f"--workers {args.workers}: expected at least 1")
        files = write_split(args.split, args.out, methods=args.method,
                            overrides=dict(_override(text) for text in args.overrides))
        for kind, path in files.items():
            print(f"{kind}: {path} ({_cases(args.split)[kind]} cases)")
        if args.command == "render":
            listing = _render(args.split, args.out, files, args.workers)
            print(f"the datasets, as recon_sweep arguments: {listing}")
    except InputError as error:
        parser.error(str(error))
    except subprocess.CalledProcessError as error:
        print(f"splits: toothbench suite {error.cmd[4]} failed (exit {error.returncode}); run the same "
              "command again to resume", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
