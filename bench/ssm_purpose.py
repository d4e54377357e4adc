"""Benchmark: is an SSM built by toothbench fit for purpose? Writes one JSON file.

Two comparisons: the built SSM's generalisation against the SSM of the true correspondence, and the
nightly suite's reconstructions with it against the sjtu SSM.

Run:  nice .venv/bin/python -m bench.ssm_purpose --work /tmp/purpose --out /tmp/purpose/purpose.json
      [--n 50] [--tooth 26] [--z-percentile 70] [--ssm-file F.npz] [--max-modes 15]
      [--skip-suites] [--no-truth-arm]

The SSM is built as ``toothbench ssm build --tooth 26 --library ssm:SHARED/data/sjtu-teeth/ssm:50``
does (`recon.ssm.build_ssm` with the default `BuildOptions`, library seed 0), once: the model is
cached as WORK/ssm<tooth>_n<n>.npz and the build's registrations, the true correspondence and the
members' true surfaces beside it (``.build.npz``); both are reused when present. ``--ssm-file F``
uses F instead of building (the generalisation then needs F's ``.build.npz`` beside it).

1. Generalisation (leave-one-out, against the number of modes k), of the default build's
   correspondence and of the truth's (the same members, the template vertices at their true
   positions, as bench/ssm.py builds its "truth SSM"), the ratio build / truth per k (target: at
   most 1.05):
   - ``vertex``: `recon.ssm.quality.generalisation`, the mean distance of the rebuilt vertices to
     the left-out member's own registered vertices. Each SSM is scored in its own correspondence,
     so a correspondence that is smooth (or slides along the surface) scores well;
   - ``surface``: correspondence-free (`surface_generalisation`): the rebuilt left-out member
     against the member's TRUE surface, the mean of the area-weighted distances from the rebuilt
     patch to the true crown and from the true patch (the template's region at its true position
     on the member) to the rebuilt patch. Sliding along the surface earns nothing here.
2. Reconstruction: scenes/suites/nightly.toml as it is (the sjtu SSM) and the same suite with every
   method's ``ssm`` set to the built file (a suite written to WORK/nightly_built.toml), both on the
   datasets cached in WORK/datasets (``toothbench suite ... --data-dir``), runs in WORK/run_sjtu and
   WORK/run_built (resumed when present). Per method, the RMSD of the two runs paired by case
   (tooth, view, seed, individual, method; the case ids differ, as the ``ssm`` option is part of
   them): the mean difference built - sjtu, its 95 % Student-t interval, the cases each way
   (target: |mean difference| <= 0.01 mm). A third run (WORK/run_truth; ``--no-truth-arm`` skips
   it) uses the SSM of the true correspondence (WORK/ssm<tooth>_n<n>_truth.npz: the same members,
   template, crop and normalisation), which tells what the correspondence costs from what the
   rest of the build does. The same paired comparison of ``shape_rmsd_mm``, ``placed_rmsd_mm``
   and ``pose_scale`` says where the runs differ. ``--z-percentile P`` builds with the occlusal
   crop of ``ssm build --z-percentile P`` (default 70, the build's own default).

Caveat: the library's members are samples of the sjtu SSM, so the comparison measures what the
build loses (the correspondence, the occlusal crop, the size normalisation, the modes of 50 members)
against the model the members came from, not a new population.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import time
import tomllib
import warnings
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np
import pandas as pd

from recon.ssm.build import pca
from synth.core.errors import InputError
from synth.core.surface import Surface

__all__ = ["SurfaceGeneralisation", "surface_generalisation", "vertex_areas", "PairedDifference",
           "paired_difference"]

_REPO = Path(__file__).resolve().parent.parent
_SSM_DIR = _REPO.parent / "shared" / "data" / "sjtu-teeth" / "ssm"
_NIGHTLY = _REPO / "scenes" / "suites" / "nightly.toml"
#: Columns that pair a case of one run with the same case of the other (not the case id: that
#: hashes the ``ssm`` option too).
PAIR_KEYS = ("tooth", "view", "seed", "individual", "method")


#: Further columns compared like the RMSD (their `within_tolerance` uses the same 0.01).
_DIAGNOSTICS = ("shape_rmsd_mm", "placed_rmsd_mm", "pose_scale")


def _load() -> list[float]:
    return [round(x, 2) for x in os.getloadavg()]


# -- correspondence-free generalisation -----------------------------------------------------------

def vertex_areas(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """A third of the area of every face around each vertex (its share of the surface).

    Parameters
    ----------
    vertices : (n, 3) float
    faces : (f, 3) int

    Returns
    -------
    (n,) float64
        Sums to the mesh's area; 0 for a vertex no face uses.
    """
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    area = 0.5 * np.linalg.norm(np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]]), axis=1)
    out = np.zeros(len(v))
    np.add.at(out, f.ravel(), np.repeat(area / 3.0, 3))
    return out


@dataclass(frozen=True)
class SurfaceGeneralisation:
    """Leave-one-out error against k, measured on the members' true surfaces.

    Attributes
    ----------
    to_true_mm : (k_max + 1,) float64
        Area-weighted mean distance of the rebuilt vertices to the member's true surface.
    from_true_mm : (k_max + 1,) float64
        Area-weighted mean distance of the member's true region to the rebuilt surface.
    symmetric_mm : (k_max + 1,) float64
        Their mean. Entry k of each: k modes (0: the mean alone), averaged over the members.
    """

    to_true_mm: np.ndarray
    from_true_mm: np.ndarray
    symmetric_mm: np.ndarray


def surface_generalisation(samples: np.ndarray, faces: np.ndarray, surfaces: list, regions: list, *,
                           max_modes: int | None = None) -> SurfaceGeneralisation:
    """Leave-one-out generalisation scored by surface distance instead of vertex distance.

    For each member i, PCA of the others; member i's corresponding shape is projected on the first
    k modes and rebuilt (as `recon.ssm.quality.generalisation` does); the rebuilt mesh (`faces`) is
    then scored against member i's true surface, both ways: its vertices to ``surfaces[i]``, and the
    vertices of ``regions[i]`` (the part of the true surface the template should cover) to it, each
    mean weighted by the vertices' areas (`vertex_areas`).

    Parameters
    ----------
    samples : (K, n, 3) float
        Corresponding shapes, K >= 3, mm.
    faces : (f, 3) int
        The triangulation every shape shares.
    surfaces : list of (vertices (m, 3), faces (g, 3))
        Member i's true surface (the whole of it), mm, in the frame of ``samples[i]``.
    regions : list of (vertices (p, 3), faces (h, 3))
        The region of member i's true surface the template covers, mm.
    max_modes : int, keyword-only
        Largest k (default K - 2).

    Returns
    -------
    SurfaceGeneralisation

    Raises
    ------
    InputError
        If K < 3, or `surfaces` or `regions` does not hold one mesh per shape.
    """
    x = np.asarray(samples, dtype=np.float64)
    if x.ndim != 3 or x.shape[2] != 3 or len(x) < 3:
        raise InputError(f"samples have shape {x.shape}; expected (K, n, 3) with K >= 3 shapes")
    if len(surfaces) != len(x) or len(regions) != len(x):
        raise InputError(f"{len(surfaces)} surfaces and {len(regions)} regions for {len(x)} shapes; "
                         "expected one true surface and one region per shape")
    faces = np.asarray(faces, dtype=np.int64)
    k_max = min(max_modes or len(x) - 2, len(x) - 2)
    to_true = np.zeros((len(x), k_max + 1))
    from_true = np.zeros((len(x), k_max + 1))
    for i in range(len(x)):
        truth = Surface(*surfaces[i])
        region_v = np.asarray(regions[i][0], dtype=np.float64)
        region_w = vertex_areas(region_v, regions[i][1])
        mean, modes, _ = pca(np.delete(x, i, axis=0))
        b = modes[:, :k_max].T @ (x[i] - mean).ravel()
        for k in range(k_max + 1):
            rebuilt = (mean.ravel() + modes[:, :k] @ b[:k]).reshape(-1, 3)
            w = vertex_areas(rebuilt, faces)
            to_true[i, k] = np.average(truth.distance(rebuilt), weights=w)
            from_true[i, k] = np.average(Surface(rebuilt, faces).distance(region_v), weights=region_w)
    a, b_ = to_true.mean(axis=0), from_true.mean(axis=0)
    return SurfaceGeneralisation(a, b_, 0.5 * (a + b_))


# -- paired comparison of two suite runs ----------------------------------------------------------

@dataclass(frozen=True)
class PairedDifference:
    """One method's metric in two runs, paired by case (`paired_difference`).

    Attributes
    ----------
    n_pairs : int
        Cases that succeeded in both runs.
    n_unpaired : int
        Cases of either run without an ok partner in the other.
    base_mean, new_mean : float
        Mean of the metric over the pairs.
    mean_difference : float
        Mean of new - base over the pairs.
    ci_low, ci_high : float or None
        Its `confidence` interval (Student's t, n - 1 degrees of freedom); None below 2 pairs.
    n_new_lower, n_new_higher, n_equal : int
        Pairs where new < base, new > base, new == base.
    within_tolerance : bool
        |mean_difference| <= tolerance.
    ci_within_tolerance : bool
        The whole interval lies within +-tolerance.
    """

    n_pairs: int
    n_unpaired: int
    base_mean: float
    new_mean: float
    mean_difference: float
    ci_low: float | None
    ci_high: float | None
    n_new_lower: int
    n_new_higher: int
    n_equal: int
    within_tolerance: bool
    ci_within_tolerance: bool


def paired_difference(base: pd.DataFrame, new: pd.DataFrame, *, metric: str = "rmsd_mm",
                      keys: tuple[str, ...] = PAIR_KEYS, tolerance: float = 0.01,
                      confidence: float = 0.95) -> dict[str, PairedDifference]:
    """Per method, `metric` of `new` against `base`, paired by the `keys` columns.

    Parameters
    ----------
    base, new : pandas.DataFrame
        Results tables (`eval.compare.read_results`), one row per case; rows whose 'status' is not
        'ok' are left out.
    metric : str, keyword-only
    keys : tuple of str, keyword-only
        Columns that identify a case in both runs; they must include 'method'.
    tolerance : float, keyword-only
        In the metric's units.
    confidence : float, keyword-only

    Returns
    -------
    dict
        Method name -> PairedDifference, in the order of `base`.

    Raises
    ------
    InputError
        If a table lacks a key or the metric, 'method' is not a key, or a key repeats within a run.
    """
    from scipy import stats

    if "method" not in keys:
        raise InputError(f"keys {keys} must include 'method' (the comparison is per method)")
    tables = []
    for name, table in (("base", base), ("new", new)):
        missing = [c for c in (*keys, metric) if c not in table.columns]
        if missing:
            raise InputError(f"the {name} results lack column(s) {missing}; expected a suite's "
                             "results table (results.csv or results.parquet)")
        ok = table if "status" not in table.columns else table[table["status"].fillna("ok") == "ok"]
        if ok.duplicated(list(keys)).any():
            raise InputError(f"the {name} results repeat a case of keys {keys}; add the column that "
                             "tells them apart to keys")
        tables.append(ok[[*keys, metric]].assign(**{metric: pd.to_numeric(ok[metric], errors="coerce")})
                      .dropna(subset=[metric]))
    merged = tables[0].merge(tables[1], on=list(keys), suffixes=("_base", "_new"), how="outer")
    out = {}
    for method in dict.fromkeys(list(tables[0]["method"]) + list(tables[1]["method"])):
        rows = merged[merged["method"] == method]
        both = rows.dropna(subset=[f"{metric}_base", f"{metric}_new"])
        b = both[f"{metric}_base"].to_numpy(float)
        n = both[f"{metric}_new"].to_numpy(float)
        d = n - b
        lo = hi = None
        if len(d) >= 2:
            half = float(stats.t.ppf(0.5 + confidence / 2, len(d) - 1) * d.std(ddof=1)
                         / math.sqrt(len(d)))
            lo, hi = float(d.mean() - half), float(d.mean() + half)
        mean = float(d.mean()) if len(d) else float("nan")
        out[str(method)] = PairedDifference(
            n_pairs=int(len(d)), n_unpaired=int(len(rows) - len(both)),
            base_mean=float(b.mean()) if len(b) else float("nan"),
            new_mean=float(n.mean()) if len(n) else float("nan"), mean_difference=mean,
            ci_low=lo, ci_high=hi, n_new_lower=int((d < 0).sum()), n_new_higher=int((d > 0).sum()),
            n_equal=int((d == 0).sum()), within_tolerance=bool(abs(mean) <= tolerance),
            ci_within_tolerance=bool(lo is not None and -tolerance <= lo and hi <= tolerance))
    return out


# -- the build and its cache ----------------------------------------------------------------------

def _build(ssm_dir: Path, tooth: int, n: int, ssm_path: Path, side_path: Path, *,
           z_percentile: float = 70.0) -> dict:
    """Build the SSM as `toothbench ssm build` does; save it and the truth needed to score it."""
    from recon.ssm import BuildOptions, build_ssm, load_library, save_ssm
    from recon.ssm.quality import correspondence_error

    spec = f"ssm:{ssm_dir}:{n}"
    t = time.perf_counter()
    library = load_library(spec, fdi=tooth)
    library_s = time.perf_counter() - t
    result = build_ssm(library, options=BuildOptions(percentile=z_percentile))
    err = correspondence_error(result, library)
    ssm_path.parent.mkdir(parents=True, exist_ok=True)
    save_ssm(result.ssm, ssm_path)
    np.savez_compressed(
        side_path, registered=result.registered, truth=err.truth, faces=result.ssm.faces,
        member_ssm_vertices=np.stack([m.ssm_vertices for m in library.members]),
        transforms=np.stack([p.normalized.transform for p in result.prepared]),
        interior=err.interior, reference_index=result.reference_index)
    option = "" if z_percentile == 70.0 else f" --z-percentile {z_percentile:g}"
    info = {"library_spec": spec, "command": f"toothbench ssm build --tooth {tooth} --library {spec}"
            f"{option} --out {ssm_path}", "z_percentile": z_percentile,
            "library_seconds": round(library_s, 1),
            "build_seconds": {k: round(v, 1) for k, v in result.seconds.items()},
            "n_warnings": len(result.warnings),
            "nicp_rms_mm_median": float(np.median(result.rms_mm)),
            "correspondence": {k: round(v, 4) for k, v in err.summary().items()}}
    (ssm_path.with_suffix(".build.json")).write_text(json.dumps(info, indent=1))
    return info


def _generalisation(side_path: Path, ssm_dir: Path, tooth: int, max_modes: int) -> dict:
    from recon.ssm.quality import generalisation
    from synth.teeth.ssm import load_real_ssm

    with np.load(side_path) as data:
        side = {k: np.asarray(data[k]) for k in data.files}
    real = load_real_ssm(ssm_dir, tooth, subdivisions=2)
    surfaces = []
    for coarse, T in zip(side["member_ssm_vertices"], side["transforms"]):
        fine = (real.refine @ coarse) @ T[:3, :3].T + T[:3, 3]
        surfaces.append((fine, real.fine_faces))
    faces = side["faces"]
    regions = [(truth, faces) for truth in side["truth"]]
    out: dict = {"k": list(range(max_modes + 1))}
    for kind in ("vertex", "surface"):
        out[kind] = {}
        for name, key in (("build", "registered"), ("truth", "truth")):
            t = time.perf_counter()
            if kind == "vertex":
                g = generalisation(side[key], max_modes=max_modes)
                out[kind][name] = [round(float(v), 4) for v in g]
            else:
                s = surface_generalisation(side[key], faces, surfaces, regions, max_modes=max_modes)
                out[kind][name] = [round(float(v), 4) for v in s.symmetric_mm]
                out[kind][f"{name}_to_true_mm"] = [round(float(v), 4) for v in s.to_true_mm]
                out[kind][f"{name}_from_true_mm"] = [round(float(v), 4) for v in s.from_true_mm]
            out[kind][f"{name}_seconds"] = round(time.perf_counter() - t, 1)
        ratio = np.array(out[kind]["build"]) / np.array(out[kind]["truth"])
        out[kind]["ratio_build_over_truth"] = [round(float(r), 3) for r in ratio]
        out[kind]["within_5_percent"] = [bool(r <= 1.05) for r in ratio]
        print("generalisation", kind, json.dumps(out[kind]), flush=True)
    return out


# -- what the reconstruction reads of each SSM ----------------------------------------------------

def _describe(ssm, n_modes_used: int) -> dict:
    import trimesh

    mesh = trimesh.Trimesh(ssm.mean, ssm.faces, process=False)
    k = min(n_modes_used, ssm.n_modes)
    # a mode's variance sums over all 3n coordinates: per vertex (RMS) the models compare
    per_vertex = np.sqrt(ssm.variances / ssm.n_points)
    return {"n_points": ssm.n_points, "n_faces": int(len(ssm.faces)), "n_modes": ssm.n_modes,
            "n_modes_used_by_fit": k,
            "mode_sd_rms_per_vertex_mm": [round(float(v), 4) for v in per_vertex[:k]],
            "total_sd_rms_per_vertex_mm": round(float(np.sqrt(ssm.variances.sum() / ssm.n_points)), 4),
            "share_of_variance_in_used_modes": round(float(ssm.variances[:k].sum()
                                                           / ssm.variances.sum()), 4),
            "mean_watertight": bool(mesh.is_watertight), "mean_area_mm2": round(float(mesh.area), 2),
            "mean_extent_mm": [round(float(v), 3) for v in np.ptp(ssm.mean, axis=0)],
            "mean_centroid_mm": [round(float(v), 3) for v in ssm.mean.mean(axis=0)],
            "mean_z_range_mm": [round(float(ssm.mean[:, 2].min()), 3),
                                round(float(ssm.mean[:, 2].max()), 3)],
            "weights_median": round(float(np.median(ssm.weights)), 4),
            "l0_mm": round(float(ssm.l0_mm), 3), "z_th_mm": round(float(ssm.z_th), 3)}


# -- the suites -----------------------------------------------------------------------------------

def _truth_ssm(ssm_path: Path, side_path: Path, out: Path) -> Path:
    """The built SSM with its registrations replaced by the true correspondence (the same members,
    template, crop and normalisation): PCA, sigma and stability weights as `build_ssm` makes them."""
    from recon.ssm import load_ssm, save_ssm
    from recon.ssm.model import stability

    ssm = load_ssm(ssm_path)
    with np.load(side_path) as data:
        truth = np.asarray(data["truth"])
    mean, modes, variances = pca(truth)
    sigma = np.sqrt(np.mean(np.sum((truth - mean) ** 2, axis=2), axis=0))
    sigma_norm, weights = stability(sigma)
    provenance = {**ssm.provenance, "correspondence": f"the true positions of {ssm_path.name}'s "
                  "template vertices on every member (bench/ssm_purpose.py)"}
    save_ssm(replace(ssm, mean=mean, modes=modes, variances=variances, sigma=sigma,
                     sigma_norm=sigma_norm, weights=weights, provenance=provenance), out)
    return out.resolve()


def _ssm_suite(nightly: Path, ssm_path: Path, out: Path, label: str) -> Path:
    """The nightly suite with every method's ``ssm`` set to `ssm_path` (a copy of its text, so that
    everything else stays as written)."""
    from eval.suite_config import load_suite

    text = nightly.read_text()
    old = 'ssm = "sjtu"'
    n_methods = len(tomllib.loads(text)["methods"])
    if text.count(old) != n_methods:
        raise InputError(f"{nightly}: expected one line {old!r} per method ({n_methods}), found "
                         f"{text.count(old)}; update bench/ssm_purpose.py to the suite's new form")
    text = text.replace(old, f"ssm = {json.dumps(str(ssm_path))}")
    text = text.replace('name = "nightly"', f'name = "nightly-{label}-ssm"', 1)
    out.write_text(f"# written by bench/ssm_purpose.py: {nightly.name} with the {label} SSM\n" + text)
    load_suite(out)  # refuse a broken file now rather than after the sjtu run
    return out


def _run_suite(suite_path: Path, run: Path, data_dir: Path) -> dict:
    from eval.suite import run_suite
    from eval.suite_config import load_suite

    start = _load()
    t = time.perf_counter()
    resumed = (run / "cases.jsonl").exists()
    run_suite(load_suite(suite_path), run, base=suite_path.parent, data_dir=data_dir, resume=resumed,
              report=False, progress=False)
    return {"suite": str(suite_path), "run": str(run), "resumed": resumed,
            "command": f"toothbench suite {suite_path} --out {run} --data-dir {data_dir}"
                       + (" --resume" if resumed else ""),
            "seconds": round(time.perf_counter() - t, 1), "load_average_at_start": start,
            "load_average_at_end": _load()}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0],
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--work", type=Path, default=Path("/tmp/purpose"),
                        help="folder of the cached SSM, datasets and runs (default /tmp/purpose)")
    parser.add_argument("--out", type=Path, default=None, help="JSON to write (default WORK/purpose.json)")
    parser.add_argument("--n", type=int, default=50, help="library members (default 50)")
    parser.add_argument("--tooth", type=int, default=26)
    parser.add_argument("--ssm-dir", type=Path, default=_SSM_DIR, help="the sjtu-teeth SSM folder")
    parser.add_argument("--ssm-file", type=Path, default=None,
                        help="use this built SSM instead of building (its .build.npz beside it, if "
                             "any, gives the generalisation)")
    parser.add_argument("--z-percentile", type=float, default=70.0,
                        help="the build's occlusal crop, as ssm build --z-percentile (default 70, "
                             "the build's default; lower keeps more of the crown's walls)")
    parser.add_argument("--max-modes", type=int, default=15, help="largest k of the generalisation")
    parser.add_argument("--suite", type=Path, default=_NIGHTLY, help="the suite run with both SSMs")
    parser.add_argument("--skip-suites", action="store_true", help="generalisation only")
    parser.add_argument("--no-truth-arm", action="store_true",
                        help="skip the third suite run, with the SSM of the true correspondence")
    args = parser.parse_args(argv)
    warnings.simplefilter("ignore")
    work = args.work
    work.mkdir(parents=True, exist_ok=True)
    out_path = args.out or work / "purpose.json"
    out: dict = {"benchmark": "ssm_purpose", "tooth": args.tooth, "n": args.n, "cpus": os.cpu_count(),
                 "load_average_at_start": _load(), "seconds": {}}
    t0 = time.perf_counter()

    crop = "" if args.z_percentile == 70.0 else f"_p{args.z_percentile:g}"
    ssm_path = args.ssm_file or work / f"ssm{args.tooth}_n{args.n}{crop}.npz"
    side_path = ssm_path.with_suffix(".build.npz")
    if args.ssm_file is None and not (ssm_path.is_file() and side_path.is_file()):
        t = time.perf_counter()
        out["build"] = {"cached": False, **_build(args.ssm_dir, args.tooth, args.n, ssm_path,
                                                   side_path, z_percentile=args.z_percentile)}
        out["seconds"]["build"] = round(time.perf_counter() - t, 1)
        out["load_average_after_build"] = _load()
    else:
        info = ssm_path.with_suffix(".build.json")
        out["build"] = {"cached": True, "file": str(ssm_path),
                        **(json.loads(info.read_text()) if info.is_file() else {})}
    print("build", json.dumps(out["build"]), flush=True)

    if side_path.is_file():
        t = time.perf_counter()
        out["generalisation"] = _generalisation(side_path, args.ssm_dir, args.tooth, args.max_modes)
        out["seconds"]["generalisation"] = round(time.perf_counter() - t, 1)
    else:
        out["generalisation"] = None
        out["generalisation_skipped"] = f"{side_path} is missing (written only by this script's build)"

    from recon.methods_builtin import resolve_ssm
    from recon.reconstruction import parse_options

    n_used = parse_options("proposed").n_modes
    out["ssms"] = {"sjtu": _describe(resolve_ssm("sjtu", args.tooth), n_used),
                   "built": _describe(resolve_ssm(str(ssm_path), args.tooth), n_used)}

    if not args.skip_suites:
        from eval.compare import read_results

        data_dir = work / "datasets"
        arms = {"built": ssm_path.resolve()}
        if side_path.is_file() and not args.no_truth_arm:
            arms["truth"] = _truth_ssm(ssm_path, side_path, work / f"{ssm_path.stem}_truth.npz")
            out["ssms"]["truth"] = _describe(resolve_ssm(str(arms["truth"]), args.tooth), n_used)
        out["suites"] = {"sjtu": _run_suite(args.suite, work / "run_sjtu", data_dir)}
        print("suite sjtu", json.dumps(out["suites"]["sjtu"]), flush=True)
        tables = {"sjtu": read_results(work / "run_sjtu")}
        for arm, path in arms.items():
            suite = _ssm_suite(args.suite, path, work / f"nightly_{arm}.toml", arm)
            out["suites"][arm] = _run_suite(suite, work / f"run_{arm}", data_dir)
            print("suite", arm, json.dumps(out["suites"][arm]), flush=True)
            tables[arm] = read_results(work / f"run_{arm}")
        pairs = [("built", "sjtu")] + ([("truth", "sjtu"), ("built", "truth")] if "truth" in arms else [])
        for new, base in pairs:
            out[f"rmsd_paired_{new}_minus_{base}"] = {
                m: asdict(p) for m, p in paired_difference(tables[base], tables[new]).items()}
            print("rmsd", new, "-", base, json.dumps(out[f"rmsd_paired_{new}_minus_{base}"]), flush=True)
            # where they differ: the shape alone (global similarity fit), as placed, the fitted size
            out[f"diagnostics_paired_{new}_minus_{base}"] = {
                metric: {m: asdict(p) for m, p in
                         paired_difference(tables[base], tables[new], metric=metric).items()}
                for metric in _DIAGNOSTICS
                if metric in tables[base].columns and metric in tables[new].columns}
    out["seconds"]["total"] = round(time.perf_counter() - t0, 1)
    out["load_average_at_end"] = _load()
    out_path.parent.mkdir(parents=True, exist_ok=True)
    out_path.write_text(json.dumps(out, indent=1))
    print(f"wrote {out_path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
