"""Sim-to-real: a suite run on real photographs against the run on their digital twins.

Cases pair by (sample, method, ablation): the twin of a real sample keeps its id (`synth.twins`).
For one metric (RMSD by default, lower is better):

- per method and ablation ("variant"): the mean on real and on twins, their difference (twin -
  real), and Kendall's tau between the real and the twin values over the cases (do the twins rank
  the cases as the photos do);
- per case: Kendall's tau between the variants' real and twin values (do the twins rank the methods
  as the photo does), and whether the best variant is the same; their mean over cases;
- over the variants: Kendall's tau between the mean real and the mean twin values (the ranking of
  the methods, overall).

Kendall's tau is `scipy.stats.kendalltau` (tau-b: ties count half), NaN where a side is constant.
"""

from __future__ import annotations

import math
import os
from typing import Any

import numpy as np
from scipy import stats

from eval.compare import read_results
from synth.core.errors import InputError

__all__ = ["sim_to_real", "format_sim_to_real"]

_KEY = ("sample", "method", "ablation")


def _tau(a: Any, b: Any) -> float:
    a, b = np.asarray(a, float), np.asarray(b, float)
    if len(a) < 2 or np.ptp(a) == 0 or np.ptp(b) == 0:
        return float("nan")
    return float(stats.kendalltau(a, b).statistic)


def _clean(value: float) -> float | None:
    return None if value is None or not math.isfinite(value) else float(value)


def sim_to_real(real_run: str | os.PathLike, twin_run: str | os.PathLike, *, metric: str = "rmsd_mm") -> dict:
    """Compare a real-photo run with its twin run (module docstring).

    Returns
    -------
    dict
        ``variants`` (list of per-variant dicts: method, ablation, n, real, twin, difference,
        tau_cases), ``cases`` (per sample: tau_methods, same_best), ``tau_methods_mean``,
        ``same_best_share``, ``tau_overall``, ``metric``, ``n_pairs``, and what was left out:
        ``failed`` (per side, the cases not 'ok' or without the metric) and ``unpaired`` (per side,
        the cases the other run lacks), as 'sample/method/ablation'.

    Raises
    ------
    InputError
        If a run has no results, lacks the metric or the pairing columns, or nothing pairs.
    """
    real, twin = read_results(real_run), read_results(twin_run)
    for name, table in (("real", real), ("twin", twin)):
        missing = [c for c in (*_KEY, metric, "status") if c not in table.columns]
        if missing:
            raise InputError(f"the {name} run lacks the column(s) {missing}; expected the results of a suite "
                             "over real photographs (`[photos]`) or their twins")
    # what is not compared is counted, so that a failed or missing case cannot pass unseen
    keys = [set(map(tuple, t[list(_KEY)].astype(str).values)) for t in (real, twin)]
    failed = {name: sorted("/".join(k) for k in map(tuple, t.loc[(t["status"] != "ok") | t[metric].isna(),
                                                                  list(_KEY)].astype(str).values))
              for name, t in (("real", real), ("twin", twin))}
    unpaired = {"real": sorted("/".join(k) for k in keys[0] - keys[1]),
                "twin": sorted("/".join(k) for k in keys[1] - keys[0])}
    real, twin = (t[(t["status"] == "ok") & t[metric].notna()][[*_KEY, metric]] for t in (real, twin))
    pairs = real.merge(twin, on=list(_KEY), suffixes=("_real", "_twin"))
    if pairs.empty:
        raise InputError("no case of the real run pairs with one of the twin run by (sample, method, "
                         "ablation); compare a [photos] run with its twin_scene run")
    a, b = f"{metric}_real", f"{metric}_twin"
    variants = []
    for (method, ablation), g in pairs.groupby(["method", "ablation"], sort=True):
        variants.append({"method": method, "ablation": ablation, "n": int(len(g)),
                         "real": float(g[a].mean()), "twin": float(g[b].mean()),
                         "difference": float(g[b].mean() - g[a].mean()),
                         "tau_cases": _clean(_tau(g[a], g[b]))})
    cases = []
    for sample, g in pairs.groupby("sample", sort=True):
        best_real = g.loc[g[a].idxmin(), ["method", "ablation"]].tolist()
        best_twin = g.loc[g[b].idxmin(), ["method", "ablation"]].tolist()
        cases.append({"sample": sample, "n": int(len(g)), "tau_methods": _clean(_tau(g[a], g[b])),
                      "same_best": best_real == best_twin})
    taus = [c["tau_methods"] for c in cases if c["tau_methods"] is not None]
    return {"metric": metric, "n_pairs": int(len(pairs)), "failed": failed, "unpaired": unpaired,
            "variants": variants, "cases": cases,
            "tau_methods_mean": _clean(float(np.mean(taus))) if taus else None,
            "same_best_share": float(np.mean([c["same_best"] for c in cases])),
            "tau_overall": _clean(_tau([v["real"] for v in variants], [v["twin"] for v in variants]))}


def _fmt(value: float | None, digits: int = 3) -> str:
    return "n/a" if value is None else f"{value:.{digits}f}"


def format_sim_to_real(result: dict) -> str:
    """The comparison as a Markdown table and a few summary lines."""
    m = result["metric"]
    lines = [f"| method | ablation | n | {m} real | {m} twin | twin - real | tau over cases |",
             "|---|---|---|---|---|---|---|"]
    for v in result["variants"]:
        lines.append(f"| {v['method']} | {v['ablation']} | {v['n']} | {_fmt(v['real'])} | "
                     f"{_fmt(v['twin'])} | {v['difference']:+.3f} | {_fmt(v['tau_cases'], 2)} |")
    lines.append("")
    lines.append(f"ranking of the methods, overall (Kendall tau of the means): "
                 f"{_fmt(result['tau_overall'], 2)}")
    lines.append(f"per case (mean Kendall tau over the methods): {_fmt(result['tau_methods_mean'], 2)}; "
                 f"same best method in {result['same_best_share']:.0%} of {len(result['cases'])} cases")
    for side in ("real", "twin"):
        for what, names in (("failed or without the metric", result["failed"][side]),
                            ("without a partner in the other run", result["unpaired"][side])):
            if names:
                lines.append(f"not compared: {len(names)} {side} case(s) {what}: " + ", ".join(names[:5])
                             + (" ..." if len(names) > 5 else ""))
    return "\n".join(lines)
