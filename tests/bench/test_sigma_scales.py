"""bench/sigma_scales.py: the per-prior sigma scales recovered from sweep rows of known coverage."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from bench import sigma_scales
from bench.recon_sweep import SIGMA_FACTORS
from recon.relief import SIGMA_RELIEF_REF_MM
from synth.core.errors import InputError


def _within(k: float) -> float:
    """P(|z| <= k), z standard normal: the coverage of half-normal errors at k of their sigma."""
    return math.erf(k / math.sqrt(2.0))


def _row(sample: str, p: float, true_ratio: float, *, base: float = 0.8, method: str = "shading-relief",
         r: float = SIGMA_RELIEF_REF_MM):
    """A sweep row whose errors are |N(0, true_ratio)| in units of the unscaled sigma, written at
    `base`: at factor f the sigma is f * base, so f * base / true_ratio of the errors' own sigma. Its
    relief moved the surface by `r` (RMS, mm; at the reference the relief's factor is 1 at any slope)."""
    table = {f"{f:g}": [_within(f * base / true_ratio), _within(2 * f * base / true_ratio)]
             for f in SIGMA_FACTORS}
    return {"sample": sample, "method": method, "rmsd_mm": 0.2,
            "uncertainty": {"within_by_scale": table},
            "info": {"prior_probability.builtin-ssm": p, "sigma_scale": base,
                     "relief.rms_displacement_mm": r}}


def _best_alone(true_ratio: float) -> float:
    """The grid scale whose exact coverage is nearest the targets (an independent computation)."""
    return min(sigma_scales.GRID, key=lambda s: ((_within(s / true_ratio) - 0.68) / 0.10) ** 2
               + ((_within(2 * s / true_ratio) - 0.94) / 0.04) ** 2)


def _sweep(tmp_path, rows, name="sweep.json"):
    path = tmp_path / name
    path.write_text(json.dumps({"rows": [{"sample": r["sample"], "method": "mean-shape", "rmsd_mm": 0.3}
                                         for r in rows] + rows}))
    return path


def test_each_priors_scale_is_recovered_and_centres_its_populations_coverage(tmp_path, capsys):
    # procedural cases take builtin (p = 0), their errors 1.1 of the unscaled sigma; SSM-like ones
    # take builtin-ssm (p = 1), 0.6 of it; the blended ones in between carry both
    rows = [_row(f"/d/proc/{i}", 0.0, 1.1) for i in range(6)]
    rows += [_row(f"/d/ssm/{i}", 1.0, 0.6) for i in range(6)]
    chosen = sigma_scales.choose(sigma_scales.read_rows([_sweep(tmp_path, rows)],
                                                        [("procedural", "*/proc/*"), ("ssm", "*/ssm/*")]))
    assert chosen[0] == pytest.approx(_best_alone(1.1), abs=0.015)
    assert chosen[1] == pytest.approx(_best_alone(0.6), abs=0.015)
    assert 1.0 < chosen[0] < 1.1 and 0.55 < chosen[1] < 0.6      # a little below the errors' sigma
    # a blended case's scale is the mixture of the two
    mixed = [_row("/d/mix/0", 0.25, 0.25 * 0.6 + 0.75 * 1.1)]
    cover = sigma_scales.coverage(sigma_scales.read_rows([_sweep(tmp_path, mixed, "m.json")], [("mix", "*")]),
                                  (1.1, 0.6))
    assert cover[("shading-relief", "mix")][1] == pytest.approx(_within(1.0), abs=2e-3)
    # the command writes the scales by prior name and each group's coverage
    out = tmp_path / "scales.json"
    assert sigma_scales.main([str(_sweep(tmp_path, rows)), "--population", "procedural=*/proc/*",
                              "--population", "ssm=*/ssm/*", "--out", str(out)]) == 0
    written = json.loads(out.read_text())
    assert written["scales"] == {"builtin": chosen[0], "builtin-ssm": chosen[1]}
    for _, within_1, within_2 in written["coverage"].values():
        assert 0.58 <= within_1 <= 0.78 and 0.90 <= within_2 <= 0.98
    # at the rows' own 0.8 the procedural cases were under-covered
    assert written["coverage_at_rows_scale"]["shading-relief procedural"][1] < 0.58
    assert "wrote" in capsys.readouterr().out


def test_rows_it_cannot_use_are_named(tmp_path):
    good = _row("/d/proc/0", 0.0, 1.0)
    named = {**good, "info": {"sigma_scale": 0.8}}           # a named prior: no probability
    with pytest.raises(InputError, match="sweep.json: row /d/proc/0 .*prior = auto"):
        sigma_scales.read_rows([_sweep(tmp_path, [named])], [("p", "*")])
    with pytest.raises(InputError, match="matches no --population"):
        sigma_scales.read_rows([_sweep(tmp_path, [good])], [("ssm", "*/ssm/*")])
    (tmp_path / "bad.json").write_text("{}")
    with pytest.raises(InputError, match="bad.json: not a bench/recon_sweep.py JSON"):
        sigma_scales.read_rows([tmp_path / "bad.json"], [("p", "*")])
    with pytest.raises(InputError, match="expected NAME=PATTERN"):
        sigma_scales.main([str(_sweep(tmp_path, [good])), "--population", "nopattern"])


def _in_ranges_exact(scale: float, ratios: list[float]) -> bool:
    return all(0.58 <= _within(scale / r) <= 0.78 and 0.90 <= _within(2 * scale / r) <= 0.98 for r in ratios)


def test_within_ranges_takes_the_inside_pair_the_optimum_misses(tmp_path, capsys):
    # five groups whose errors are 0.5 of the sigma outvote one at 0.66: the optimum serves the five
    # and leaves the sixth under-covered; the inside pairs are those the exact coverage admits for
    # both ratios, and among them the least loss is the one nearest the optimum
    def rows_for(ratio_b: float) -> list[dict]:
        methods = ("m1", "m2", "m3", "m4", "m5")
        return ([_row(f"/d/a/{i}", 1.0, 0.5, method=m) for i in range(2) for m in methods]
                + [_row(f"/d/b/{i}", 1.0, ratio_b) for i in range(2)])

    populations = [("a", "*/a/*"), ("b", "*/b/*")]
    rows = sigma_scales.read_rows([_sweep(tmp_path, rows_for(0.66))], populations)
    optimum = sigma_scales.choose(rows)
    inside = sigma_scales.choose(rows, within_ranges=True)
    assert not sigma_scales.in_ranges(sigma_scales.coverage(rows, optimum))
    assert sigma_scales.in_ranges(sigma_scales.coverage(rows, inside))
    admitted = [float(s) for s in sigma_scales.GRID if _in_ranges_exact(float(s), [0.5, 0.66])]
    assert admitted and inside[1] == pytest.approx(min(admitted))     # the optimum lies below them
    assert optimum[1] < inside[1]
    assert sigma_scales.loss(rows, inside) > sigma_scales.loss(rows, optimum)
    # the vectorised search agrees with the loss of each pair
    brute = min(sigma_scales.loss(rows, (0.5, float(s))) for s in sigma_scales.GRID)
    assert sigma_scales.loss(rows, optimum) == pytest.approx(brute)
    # no pair serves 0.5 and 0.72 at once: none, and the command writes null and says so
    far = _sweep(tmp_path, rows_for(0.72), "far.json")
    assert sigma_scales.choose(sigma_scales.read_rows([far], populations), within_ranges=True) is None
    assert not any(_in_ranges_exact(float(s), [0.5, 0.72]) for s in sigma_scales.GRID)
    out = tmp_path / "far_scales.json"
    assert sigma_scales.main([str(far), "--population", "a=*/a/*", "--population", "b=*/b/*",
                              "--within-ranges", "--out", str(out)]) == 0
    written = json.loads(out.read_text())
    assert written["scales"] is None and written["optimum_in_ranges"] is False
    assert set(written["shipped"]) == {"builtin", "builtin-ssm"} and written["coverage_at_shipped"]
    assert "no pair of the grid" in capsys.readouterr().out


def test_the_relief_slope_is_recovered_from_cases_whose_errors_follow_their_relief(tmp_path):
    # one prior (p = 1); a case's errors are 0.6 exp(12 (r - r0)) of the unscaled sigma: a population
    # whose relief moved little (r = r0 - 0.03) and one whose relief moved much (r0 + 0.04) need scales
    # exp(12 x 0.07) = 2.3 apart, which only the slope 12 gives both at one s1
    slope = 12.0
    rows = [_row(f"/d/{name}/{i}", 1.0, 0.6 * np.exp(slope * (r - SIGMA_RELIEF_REF_MM)), r=r)
            for name, r in (("low", SIGMA_RELIEF_REF_MM - 0.03), ("high", SIGMA_RELIEF_REF_MM + 0.04))
            for i in range(4)]
    populations = [("low", "*/low/*"), ("high", "*/high/*")]
    read = sigma_scales.read_rows([_sweep(tmp_path, rows)], populations)
    s0, s1, b = sigma_scales.choose(read, slopes=tuple(float(x) for x in sigma_scales.SLOPE_GRID))
    assert b == slope and s1 == pytest.approx(_best_alone(0.6), abs=0.015)
    # the pair alone (slope 0) cannot: its coverage spreads over the cases and its loss is higher
    flat = sigma_scales.choose(read)
    assert flat[2] == 0.0
    assert sigma_scales.loss(read, flat[:2], 0.0) > sigma_scales.loss(read, (s0, s1), b) + 0.01
    # the command fits it with --fit-slope and reports the shipped slope's coverage beside it
    out = tmp_path / "slope.json"
    assert sigma_scales.main([str(_sweep(tmp_path, rows)), "--population", "low=*/low/*",
                              "--population", "high=*/high/*", "--fit-slope", "--out", str(out)]) == 0
    written = json.loads(out.read_text())
    assert written["slope"] == slope and written["shipped_slope"] == sigma_scales.SIGMA_RELIEF_SLOPE
    # a row without the relief's displacement is named
    bare = _row("/d/a/x", 1.0, 0.6)
    del bare["info"]["relief.rms_displacement_mm"]
    with pytest.raises(InputError, match="relief.rms_displacement_mm"):
        sigma_scales.read_rows([_sweep(tmp_path, [bare], "bare.json")], [("a", "*")])
