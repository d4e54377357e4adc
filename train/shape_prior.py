"""Learn the shape priors of the ``learned-prior`` method (`recon.learned_prior`) from rendered datasets.

For every sample of the given datasets (rendered by ``toothbench generate``; oracle masks, the
geometry pass only matters, so ``--spp 1`` serves): the seed paper's silhouette fit of the SSM
(`recon.reconstruction.reconstruct`, method ``contour-ssm``, the prior's fit settings) gives the
features, the oracle 3D fit of the same modes to the sample's ``tooth.ply`` (`recon.ssm.fit.fit_ssm`)
the targets. The rows are appended to ``--rows`` (JSON lines; a rerun skips the samples already
there), then one prior per tooth is fitted (`recon.learned_prior.fit_prior`; the ridge weight by
leaving out one individual at a time: the samples of one tooth mesh, by its sha256 in the dataset
manifests, i.e. both views of it) and written to ``--out-dir/shape_prior_<FDI>.json``.

Use datasets of seeds no suite uses (the suites use 0-2; the validation splits of bench/FINDINGS.md
use 700-767): the shipped priors were learned on

    procedural teeth, seed 800, 15 samples per tooth (26, 45) and view (1, 2), and sjtu-SSM samples
    (scene ``tooth.source = "ssm:..."``), seed 810, 8 per tooth and view: 46 cases per tooth
    (``prior = "builtin"``, recon/models/);

    the SSM samples alone: seed 810 as above and seed 831, 20 more per tooth and view: 56 cases per
    tooth (``prior = "builtin-ssm"``, recon/models/ssm_samples/);

and the prior choice (`train/prior_choice.py`) on those and procedural teeth of seed 830 (20 per
tooth and view). The whole recipe, the datasets rendered by the suites of train/suites/ (1 spp,
named ``procedural-...`` / ``ssm-...``), the rows extracted once, each model learned from its rows::

    for s in train/suites/*.toml; do
        toothbench suite $s --out runs/train-$(basename $s .toml) --data-dir train-data --workers 2
    done
    python train/shape_prior.py $(printf -- '--dataset %s ' train-data/*) --rows rows.jsonl --workers 2
    python train/shape_prior.py --rows rows.jsonl --only 'procedural-*-s800-*' --only 'ssm-*-s810-*' \\
        --out-dir recon/models
    python train/shape_prior.py --rows rows.jsonl --only 'ssm-*' --out-dir recon/models/ssm_samples
    python train/prior_choice.py --rows rows.jsonl --class builtin='procedural-*' \\
        --class builtin-ssm='ssm-*' --out-dir recon/models

(about 20 min of rendering and 13 min of extraction on 2 cores). ``--feature-set`` picks what a
prior reads of each row (`recon.learned_prior.FEATURE_SETS`): the coefficients (the default) or
the whole row with the log pose scale, as the priors learned before the field existed.
"""

from __future__ import annotations

import argparse
import fnmatch
import json
import os
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

from recon.learned_prior import FEATURE_SET, FEATURE_SETS, FIT_OPTIONS, features_of, fit_prior  # noqa: E402
from recon.methods_builtin import resolve_ssm, sjtu_ssm_dir  # noqa: E402
from recon.reconstruction import reconstruct  # noqa: E402
from recon.ssm.fit import UPRIGHT_DEG, fit_ssm  # noqa: E402
from synth.core.camera import Camera  # noqa: E402
from synth.core.dataset import SampleFile, decode  # noqa: E402
from synth.core.errors import InputError  # noqa: E402
from synth.core.io import append_line  # noqa: E402
from synth.core.meshio import load_mesh  # noqa: E402
from synth.teeth.ssm import load_real_ssm  # noqa: E402


def samples_of(dataset: Path) -> list[tuple[Path, int, int]]:
    """(sample folder, tooth, view) of every sample in a dataset's manifest.

    Raises
    ------
    InputError
        If the dataset has no manifest.jsonl.
    """
    manifest = dataset / "manifest.jsonl"
    if not manifest.is_file():
        raise InputError(f"{dataset}: no manifest.jsonl; expected a dataset written by toothbench generate")
    out = []
    for line in manifest.read_text().splitlines():
        if line.strip():
            entry = json.loads(line)
            out.append((dataset / "samples" / entry["id"], int(entry["tooth"]), int(entry["view"])))
    return out


def tooth_hashes(dataset: Path) -> dict[str, str]:
    """Sample id -> sha256 of its tooth.ply, from a dataset's manifest: the views of one individual
    share it, so it groups the cases for the leave-one-out choice of the ridge weight."""
    out = {}
    for line in (dataset / "manifest.jsonl").read_text().splitlines():
        if line.strip():
            entry = json.loads(line)
            out[entry["id"]] = entry.get("files", {}).get("tooth.ply", f"{dataset}/{entry['id']}")
    return out


def row_groups(rows: list[dict]) -> list[str]:
    """The individual of each row (`tooth_hashes` of its dataset; the sample itself where the dataset
    has no manifest): the rows of one label are left out together when a weight is chosen."""
    hashes: dict[Path, dict[str, str]] = {}
    out = []
    for r in rows:
        dataset = Path(r["sample"]).parent.parent
        if dataset not in hashes:
            hashes[dataset] = tooth_hashes(dataset) if (dataset / "manifest.jsonl").is_file() else {}
        out.append(hashes[dataset].get(Path(r["sample"]).name, r["sample"]))
    return out


def case_row(sample: str, tooth: int, view: int) -> dict:
    """Features and targets of one sample (module docstring)."""
    folder = Path(sample)
    t = time.perf_counter()
    ssm = resolve_ssm("sjtu", tooth)
    k = FIT_OPTIONS["n_modes"]
    camera = Camera.load(folder / SampleFile.CAMERA)
    rec = reconstruct(decode(folder / SampleFile.IMAGE), camera, ssm, method="contour-ssm",
                      options={"segmenter": "oracle", "subdivide": 0, **FIT_OPTIONS},
                      oracle_mask=decode(folder / SampleFile.MASK) > 0)
    features = features_of(rec.coefficients, rec.pose.scale, ssm, k)
    gt = load_mesh(folder / SampleFile.TOOTH, units="mm")
    oracle = fit_ssm(load_real_ssm(sjtu_ssm_dir(), tooth), gt, n_modes=k, max_tilt_deg=UPRIGHT_DEG)
    sd = np.sqrt(np.maximum(ssm.variances[:k], 1e-12))
    return {"sample": str(folder), "tooth": tooth, "view": view, "features": features.tolist(),
            "targets": (np.asarray(oracle.coefficients) / sd).tolist(), "floor_mm": oracle.rms_mm,
            "elapsed_s": time.perf_counter() - t}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                     formatter_class=argparse.RawDescriptionHelpFormatter, epilog=__doc__)
    parser.add_argument("--dataset", action="append", type=Path, default=[], metavar="DIR",
                        help="a rendered dataset (repeatable)")
    parser.add_argument("--rows", type=Path, required=True, help="JSON-lines file of the cases (appended)")
    parser.add_argument("--out-dir", type=Path, default=None,
                        help="write shape_prior_<FDI>.json here (default: only extract the rows)")
    parser.add_argument("--workers", type=int, default=1, help="processes for the extraction")
    parser.add_argument("--only", action="append", default=[], metavar="PATTERN",
                        help="learn from the rows whose dataset folder name matches this shell pattern "
                             "(repeatable; default: every row of --rows)")
    parser.add_argument("--feature-set", choices=FEATURE_SETS, default=FEATURE_SET,
                        help="what the prior reads of each row (default: %(default)s; "
                             "coefficients+log-scale: the whole row, as the priors before 2026-12-25)")
    args = parser.parse_args(argv)
    try:
        todo = [s for d in args.dataset for s in samples_of(d)]
        done = set()
        if args.rows.is_file():
            done = {json.loads(line)["sample"] for line in args.rows.read_text().splitlines() if line.strip()}
        todo = [s for s in todo if str(s[0]) not in done]
        print(f"{len(todo)} samples to extract ({len(done)} already in {args.rows})", flush=True)
        t0 = time.perf_counter()
        with ProcessPoolExecutor(max(1, args.workers)) as pool:
            futures = [pool.submit(case_row, str(s), tooth, view) for s, tooth, view in todo]
            for i, future in enumerate(futures, 1):
                row = future.result()
                append_line(args.rows, json.dumps(row))
                print(f"[{i}/{len(todo)}] {row['sample']}: {row['elapsed_s']:.1f} s "
                      f"({time.perf_counter() - t0:.0f} s so far)", flush=True)
        if args.out_dir is None:
            return 0
        rows = [json.loads(line) for line in args.rows.read_text().splitlines() if line.strip()]
        if args.only:
            rows = [r for r in rows if any(fnmatch.fnmatch(Path(r["sample"]).parent.parent.name, pattern)
                                           for pattern in args.only)]
            if not rows:
                raise InputError(f"no row of {args.rows} is in a dataset matching "
                                 f"{' or '.join(args.only)}")
        args.out_dir.mkdir(parents=True, exist_ok=True)
        for r, group in zip(rows, row_groups(rows)):
            r.setdefault("group", group)
        for tooth in sorted({r["tooth"] for r in rows}):
            mine = [r for r in rows if r["tooth"] == tooth]
            prior = fit_prior(np.array([r["features"] for r in mine]), np.array([r["targets"] for r in mine]),
                              fdi=tooth, ssm=resolve_ssm("sjtu", tooth),
                              floors_mm=[r["floor_mm"] for r in mine], groups=[r["group"] for r in mine],
                              feature_set=args.feature_set,
                              provenance={"datasets": sorted({str(Path(r["sample"]).parent.parent.name)
                                                              for r in mine}),
                                          "trained": time.strftime("%Y-%m-%d"),
                                          "script": "train/shape_prior.py"})
            path = prior.save(args.out_dir / f"shape_prior_{tooth}.json")
            loo = prior.provenance["loo_error_sigma2"][f"{prior.ridge:g}"]
            base = prior.provenance
            print(f"tooth {tooth}: {len(mine)} cases, ridge {prior.ridge:g}, held-out error {loo:.2f} "
                  f"sigma^2 (the training mean: {base['loo_error_intercept_only']:.2f}, zero: "
                  f"{base['loo_error_zero']:.2f}), floor {prior.floor_mm:.3f} mm -> {path}")
    except InputError as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    sys.exit(main())
