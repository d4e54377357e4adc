"""Benchmark: the relief methods' sigma scale per shipped prior, chosen on validation sweeps.

Reads `bench/recon_sweep.py` JSON files of the relief methods run with ``prior = "auto"`` blended
(their default): every row holds the classifier's probability p of the second prior
(``info["prior_probability.<name>"]``), the scale its sigma was written at (``info["sigma_scale"]``)
and its coverage had that sigma been scaled by each of a set of factors (``within_by_scale``). For
scales (s_0, s_1) of the two shipped priors and a relief slope b, a case's sigma scale is the
blend's (1 - p) s_0 + p s_1 (`recon.relief.sigma_scale_for`) times the relief's factor
exp(b (r - r0)), r the case's RMS relief displacement (``info["relief.rms_displacement_mm"]``) and
r0 `recon.relief.SIGMA_RELIEF_REF_MM` (`recon.relief.relief_sigma_factor`; b is the shipped
`SIGMA_RELIEF_SLOPE` unless ``--slope`` gives another, 0 for the pair alone, or ``--fit-slope``
searches it too), and its coverage within 1 and 2 sigma at that scale is read off its factors by
linear interpolation. The pair is chosen on a grid to minimise, over the (method,
population) groups, the squared distance of each group's mean coverage from the centre of the
target ranges (68% and 94%, half-widths 10 and 4 points), in units of the half-widths. A row's
population is the first ``--population NAME=PATTERN`` whose pattern (fnmatch, on the sample path)
it matches.

    python bench/sigma_scales.py SWEEP.json [SWEEP.json ...] \\
        --population procedural='*/data-paper_table3/*' --population ssm='*_ssm/*' \\
        --out bench/results/sigma_scales.json

``--within-ranges`` takes, instead, the pair of least loss among those that put every group's mean
coverage inside both ranges (none, and ``scales`` is null, when no pair of the grid does).

Writes one JSON file: the chosen scales and slope, every group's coverage at them, at the shipped
scales and slope (`recon.relief.SIGMA_SCALES`, `SIGMA_RELIEF_SLOPE`) and at the rows' own scale when
they share one; the unconstrained
optimum and whether it, and the shipped pair, put every group inside the ranges.
"""

from __future__ import annotations

import argparse
import fnmatch
import json
import sys
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

from recon.learned_prior import BUILTIN_PRIORS  # noqa: E402
from recon.relief import SIGMA_RELIEF_REF_MM, SIGMA_RELIEF_SLOPE, SIGMA_SCALE, SIGMA_SCALES  # noqa: E402
from synth.core.errors import InputError  # noqa: E402
from synth.core.io import atomic_write  # noqa: E402

#: The centre of the target coverage ranges (58-78% within 1 sigma, 90-98% within 2) and their
#: half-widths, the objective's units.
TARGET = (0.68, 0.94)
HALF_WIDTH = (0.10, 0.04)
#: The grid each scale is searched on.
GRID = np.round(np.arange(0.5, 1.5 + 1e-9, 0.01), 2)
#: The grid of the relief slope (per mm) with --fit-slope.
SLOPE_GRID = np.arange(0.0, 30.0 + 1e-9, 1.0)


def read_rows(paths: list[Path], populations: list[tuple[str, str]]) -> list[dict]:
    """The scored relief rows of the sweeps, each with its method, population, p, base scale and
    coverage by factor.

    Raises
    ------
    InputError
        For a file that is not a sweep, a row without the classifier's probability or its scale
        (a named prior, or ``prior_mix = "pick"``), a row no population matches, or no rows.
    """
    rows = []
    for path in paths:
        try:
            sweep = json.loads(Path(path).read_text())
            records = sweep["rows"]
        except (OSError, ValueError, KeyError, TypeError) as error:
            raise InputError(f"{path}: not a bench/recon_sweep.py JSON file ({error})") from None
        for r in records:
            if r["method"] == "mean-shape" or not r.get("uncertainty", {}).get("within_by_scale"):
                continue
            info = r.get("info", {})
            probability = {k.split(".", 1)[1]: v for k, v in info.items()
                           if k.startswith("prior_probability.")}
            if len(probability) != 1 or "sigma_scale" not in info:
                raise InputError(f"{path}: row {r['sample']} ({r['method']}) holds no classifier probability "
                                 "or sigma scale; run the sweep with prior = auto and prior_mix = blend")
            (second, p), = probability.items()
            name = next((n for n, pattern in populations if fnmatch.fnmatch(r["sample"], pattern)), None)
            if name is None:
                raise InputError(f"{path}: sample {r['sample']} matches no --population pattern")
            table = r["uncertainty"]["within_by_scale"]
            factors = np.array(sorted(float(f) for f in table))
            displacement = info.get("relief.rms_displacement_mm")
            if displacement is None:
                raise InputError(f"{path}: row {r['sample']} ({r['method']}) holds no "
                                 "relief.rms_displacement_mm; run the sweep with a relief method")
            rows.append({"method": r["method"], "population": name, "second": second, "p": float(p),
                         "base": float(info["sigma_scale"]), "r": float(displacement), "factors": factors,
                         "within": np.array([table[f"{f:g}"] for f in factors], dtype=np.float64)})
    if not rows:
        raise InputError("no scored relief rows in " + ", ".join(map(str, paths)))
    return rows


def _case_scale(r: dict, s0, s1, slope):
    """A row's sigma scale at the pair (s0, s1) and the relief slope (arrays broadcast)."""
    return ((1.0 - r["p"]) * s0 + r["p"] * s1) * np.exp(slope * (r["r"] - SIGMA_RELIEF_REF_MM))


def coverage(rows: list[dict], scales: tuple[float, float],
             slope: float = 0.0) -> dict[tuple[str, str], list[float]]:
    """Per (method, population): [cases, mean within 1 sigma, mean within 2 sigma] at `scales` and the
    relief `slope` (per mm; 0: the pair alone)."""
    groups: dict[tuple[str, str], list] = {}
    for r in rows:
        factor = _case_scale(r, scales[0], scales[1], slope) / r["base"]
        groups.setdefault((r["method"], r["population"]), []).append(
            [np.interp(factor, r["factors"], r["within"][:, j]) for j in (0, 1)])
    return {key: [len(v), *np.mean(v, axis=0).tolist()] for key, v in sorted(groups.items())}


def loss(rows: list[dict], scales: tuple[float, float], slope: float = 0.0) -> float:
    """The objective (module docstring)."""
    return float(sum(((w1 - TARGET[0]) / HALF_WIDTH[0]) ** 2 + ((w2 - TARGET[1]) / HALF_WIDTH[1]) ** 2
                     for _, w1, w2 in coverage(rows, scales, slope).values()))


def in_ranges(cover: dict[tuple[str, str], list[float]]) -> bool:
    """Whether every group's mean coverage lies inside the target ranges (58-78%, 90-98%, inclusive)."""
    return all(abs(w1 - TARGET[0]) <= HALF_WIDTH[0] + 1e-12 and abs(w2 - TARGET[1]) <= HALF_WIDTH[1] + 1e-12
               for _, w1, w2 in cover.values())


def _grid_coverage(rows: list[dict], pairs: np.ndarray) -> np.ndarray:
    """(groups, pairs, 2): every group's mean coverage within 1 and 2 sigma at each row of `pairs`
    ((n, 3): s0, s1, slope), as `coverage` computes it for one."""
    keys = sorted({(r["method"], r["population"]) for r in rows})
    index = {key: i for i, key in enumerate(keys)}
    total = np.zeros((len(keys), len(pairs), 2))
    count = np.zeros(len(keys))
    for r in rows:
        factor = _case_scale(r, pairs[:, 0], pairs[:, 1], pairs[:, 2]) / r["base"]
        g = index[(r["method"], r["population"])]
        for j in (0, 1):
            total[g, :, j] += np.interp(factor, r["factors"], r["within"][:, j])
        count[g] += 1
    return total / count[:, None, None]


def choose(rows: list[dict], *, within_ranges: bool = False,
           slopes: tuple[float, ...] = (0.0,)) -> tuple[float, float, float] | None:
    """The grid pair (s_0, s_1), and the slope of `slopes`, of least `loss`; with `within_ranges`, of
    least loss among those that put every group inside the target ranges (None when none does)."""
    pairs = np.array([(a, b, c) for a in GRID for b in GRID for c in slopes])
    cover = _grid_coverage(rows, pairs)
    target, half = np.array(TARGET), np.array(HALF_WIDTH)
    losses = (((cover - target) / half) ** 2).sum(axis=(0, 2))
    if within_ranges:
        inside = (np.abs(cover - target) <= half + 1e-12).all(axis=(0, 2))
        if not inside.any():
            return None
        losses = np.where(inside, losses, np.inf)
    best = pairs[int(np.argmin(losses))]
    return float(best[0]), float(best[1]), float(best[2])


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("sweeps", type=Path, nargs="+", help="bench/recon_sweep.py JSON files")
    parser.add_argument("--population", action="append", required=True, metavar="NAME=PATTERN",
                        help="a population and the sample paths it holds (fnmatch; repeat)")
    parser.add_argument("--within-ranges", action="store_true",
                        help="choose the pair of least loss among those that put every group inside the "
                             "target ranges (the unconstrained optimum is written beside it)")
    parser.add_argument("--slope", type=float, default=SIGMA_RELIEF_SLOPE,
                        help="the relief slope b per mm of the case factor exp(b (r - r0)) (default: the "
                             f"shipped {SIGMA_RELIEF_SLOPE:g}; 0: the pair alone)")
    parser.add_argument("--fit-slope", action="store_true",
                        help=f"search the slope too, on {SLOPE_GRID[0]:g}-{SLOPE_GRID[-1]:g} per mm")
    parser.add_argument("--out", type=Path, default=REPO / "bench/results/sigma_scales.json")
    args = parser.parse_args(argv)
    populations = []
    for item in args.population:
        name, sep, pattern = item.partition("=")
        if not sep or not name or not pattern:
            raise InputError(f"--population {item!r}: expected NAME=PATTERN (e.g. ssm='*_ssm/*')")
        populations.append((name, pattern))
    rows = read_rows(args.sweeps, populations)
    seconds = sorted({r["second"] for r in rows})
    if len(seconds) != 1 or seconds[0] not in BUILTIN_PRIORS:
        raise InputError(f"the rows' classifiers name {seconds}; expected one shipped prior of "
                         f"{list(BUILTIN_PRIORS)}")
    first = next(n for n in BUILTIN_PRIORS if n != seconds[0])
    slopes = tuple(float(b) for b in SLOPE_GRID) if args.fit_slope else (args.slope,)
    optimum = choose(rows, slopes=slopes)
    chosen = choose(rows, within_ranges=True, slopes=slopes) if args.within_ranges else optimum
    own = sorted({r["base"] for r in rows})

    def named(pair) -> dict[str, float]:
        return {first: pair[0], seconds[0]: pair[1]}

    def table(pair, slope: float) -> dict[str, list[float]]:
        return {f"{m} {p}": [round(x, 4) for x in v] for (m, p), v in coverage(rows, pair, slope).items()}

    shipped = (float(SIGMA_SCALES.get(first, SIGMA_SCALE)), float(SIGMA_SCALES.get(seconds[0], SIGMA_SCALE)))
    out = {"sweeps": [str(s) for s in args.sweeps], "populations": dict(populations), "target": TARGET,
           "half_width": HALF_WIDTH, "within_ranges": args.within_ranges, "slope_ref_mm": SIGMA_RELIEF_REF_MM,
           "optimum": named(optimum), "optimum_slope": optimum[2],
           "optimum_in_ranges": in_ranges(coverage(rows, optimum[:2], optimum[2])),
           "rows_scale": own, "shipped": named(shipped), "shipped_slope": SIGMA_RELIEF_SLOPE,
           "loss_at_shipped": round(loss(rows, shipped, SIGMA_RELIEF_SLOPE), 4),
           "coverage_at_shipped": table(shipped, SIGMA_RELIEF_SLOPE),
           "shipped_in_ranges": in_ranges(coverage(rows, shipped, SIGMA_RELIEF_SLOPE))}
    if chosen is None:
        out.update(scales=None, slope=None, loss=None, coverage=None)
    else:
        out.update(scales=named(chosen), slope=chosen[2], loss=round(loss(rows, chosen[:2], chosen[2]), 4),
                   coverage=table(chosen[:2], chosen[2]))
    if len(own) == 1:
        out["coverage_at_rows_scale"] = table((own[0], own[0]), 0.0)
        out["loss_at_rows_scale"] = round(loss(rows, (own[0], own[0]), 0.0), 4)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    atomic_write(args.out, json.dumps(out, indent=1))
    print(json.dumps({"scales": out["scales"], "slope": out["slope"], "loss": out["loss"],
                      "optimum": out["optimum"], "optimum_slope": out["optimum_slope"],
                      "optimum_in_ranges": out["optimum_in_ranges"]}))
    if chosen is None:
        print("  no pair of the grid puts every group inside the ranges")
    for key, value in (out["coverage"] or out["coverage_at_shipped"]).items():
        print(f"  {key}: {value[0]} cases, within 1 / 2 sigma {value[1]:.3f} / {value[2]:.3f}"
              + ("" if out["coverage"] else " (at the shipped scales)"))
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    try:
        raise SystemExit(main())
    except InputError as error:
        raise SystemExit(f"error: {error}") from None
