"""The nightly regression check: pair the cases of two runs and flag metrics that got worse.

A run is a folder with `results.csv` (or `results.parquet`), one row per case. A case is identified
by its parameter columns (`key_columns`; by default every column that is neither a metric, nor a
timing `*_s`, nor one of the per-run bookkeeping columns in `NON_KEY_COLUMNS`). Cases present in both
runs are paired; for each metric the per-case change is signed so that positive means worse
(higher RMSD, lower DSC, ...). A metric has REGRESSED when its mean paired change d is

    d > abs_tol  and  d > rel_tol * |baseline mean|  and  d > noise_k * SE(d),

SE(d) the standard error of that mean over the n paired cases: all three, so a change must be large
in absolute terms, large relative to the metric's scale, and larger than the case-to-case noise of
the pairing. Cases that share a sample (the methods and ablations run on one image: the columns
`SAMPLE_COLUMNS` among the keys) are not independent, as a change of that image moves all of them:
SE(d) is clustered by sample (the cluster-robust standard error of a mean, sqrt(G / (G - 1) *
sum_g S_g^2) / n, S_g the sum of the centred changes of sample g, over G samples), and std(d) /
sqrt(n) where no two cases share one.
A case that succeeded in the baseline and failed in the new run ('status' column) is a regression
too.

A comparison that could hide a failure fails as well (`Comparison.problems`, exit 1): cases of the
baseline missing from the new run (unless `allow_missing`), no case paired at all, a metric of the
baseline absent from the new run, or NaN in a paired case that succeeded (named), and runs of two
different suites (when both folders say which suite they ran: summary.json or suite.json).
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from eval.suite_results import UNCERTAINTY_COLUMNS
from synth.core.errors import InputError, validation_message
from synth.core.paths import read_toml

__all__ = ["METRIC_DIRECTIONS", "NON_KEY_COLUMNS", "SAMPLE_COLUMNS", "Tolerance", "DEFAULT_TOLERANCES",
           "load_tolerances", "read_results", "MetricChange", "Comparison", "compare_runs", "paired_se"]

#: +1: higher is better; -1: lower is better.
_FIVE = {"rmsd_mm": -1, "assd_mm": -1, "hd_mm": -1, "cd_mm2": -1, "dsc": +1}
METRIC_DIRECTIONS: dict[str, int] = {
    **_FIVE, "dsc_at_0.3": +1, "dsc_at_0.5": +1, "dsc_at_0.7": +1,
    "pose_rotation_deg": -1, "pose_translation_mm": -1, "tre_centroid_mm": -1, "tre_cusps_mm": -1,
    "tre_max_mm": -1, "axis_error_deg": -1,
    **{f"placed_{k}": v for k, v in _FIVE.items()}, **{f"shape_{k}": v for k, v in _FIVE.items()},
}
#: Columns that neither identify a case nor are compared as a metric (pose_flip is counted). The
#: uncertainty columns are not compared: a calibrated coverage is a target value (0.683), not a
#: direction, and a run whose methods write no sigma file has none of them.
NON_KEY_COLUMNS = frozenset({"status", "error", "pred", "gt", "sample_dir", "run", "host", "started",
                             "finished", "toothbench", "pose_scale", "flip_deg", "pose_flip",
                             *UNCERTAINTY_COLUMNS})


#: The key columns that say which sample (image) a case was run on; cases agreeing on all of them
#: share it, and their changes are clustered in the standard error.
SAMPLE_COLUMNS = ("scene", "tooth", "view", "seed", "individual", "sample", "dataset")


def paired_se(worse: np.ndarray, clusters: np.ndarray | None = None) -> float:
    """The standard error of the mean of the paired changes `worse`, clustered by `clusters` (one
    label per change; module docstring); the plain std / sqrt(n) without clusters or with one case
    per cluster, and 0 for fewer than two changes (or one cluster)."""
    worse = np.asarray(worse, dtype=np.float64)
    n = len(worse)
    if n < 2:
        return 0.0
    plain = float(worse.std(ddof=1) / math.sqrt(n))
    if clusters is None:
        return plain
    labels, index = np.unique(np.asarray(clusters), return_inverse=True)
    g = len(labels)
    if g == n:
        return plain
    if g < 2:
        return 0.0
    sums = np.bincount(index, weights=worse - worse.mean(), minlength=g)
    return float(math.sqrt(g / (g - 1) * float((sums ** 2).sum())) / n)


class Tolerance(BaseModel):
    """How much worse a metric may get before it counts: both bounds must be exceeded."""

    model_config = ConfigDict(frozen=True, extra="forbid")
    abs: float = Field(ge=0, description="absolute tolerance, in the metric's units")
    rel: float = Field(ge=0, description="relative tolerance, a fraction of the baseline mean")


_FIVE_TOLERANCES = {
    "rmsd_mm": Tolerance(abs=0.01, rel=0.03), "assd_mm": Tolerance(abs=0.01, rel=0.03),
    "hd_mm": Tolerance(abs=0.05, rel=0.05), "cd_mm2": Tolerance(abs=0.01, rel=0.05),
    "dsc": Tolerance(abs=0.01, rel=0.03)}
DEFAULT_TOLERANCES: dict[str, Tolerance] = {
    **_FIVE_TOLERANCES, "dsc_at_0.3": Tolerance(abs=0.01, rel=0.03),
    "dsc_at_0.5": Tolerance(abs=0.01, rel=0.03), "dsc_at_0.7": Tolerance(abs=0.01, rel=0.03),
    "pose_rotation_deg": Tolerance(abs=0.5, rel=0.05), "pose_translation_mm": Tolerance(abs=0.02, rel=0.05),
    "tre_centroid_mm": Tolerance(abs=0.02, rel=0.05), "tre_cusps_mm": Tolerance(abs=0.02, rel=0.05),
    "tre_max_mm": Tolerance(abs=0.05, rel=0.05), "axis_error_deg": Tolerance(abs=0.5, rel=0.05),
    **{f"placed_{k}": v for k, v in _FIVE_TOLERANCES.items()},
    **{f"shape_{k}": v for k, v in _FIVE_TOLERANCES.items()},
}


class _TolerancesFile(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")
    noise_k: float = Field(default=2.0, ge=0)
    metrics: dict[str, Tolerance] = Field(default_factory=dict)


def load_tolerances(path: str | os.PathLike) -> tuple[dict[str, Tolerance], float]:
    """Tolerances from a TOML file: ``noise_k = 2.0`` and ``[metrics.rmsd_mm] abs = .., rel = ..``.

    Metrics the file does not name keep `DEFAULT_TOLERANCES`.

    Raises
    ------
    InputError
        If the file is missing, not TOML, or has an unknown key, metric or negative tolerance.
    """
    path = Path(path)
    raw = read_toml(path, what="tolerances file")
    try:
        parsed = _TolerancesFile.model_validate(raw)
    except ValidationError as error:
        raise InputError(validation_message(error.errors(), str(path))) from None
    unknown = sorted(set(parsed.metrics) - set(METRIC_DIRECTIONS))
    if unknown:
        raise InputError(f"{path}: unknown metric(s) {unknown}; known: {sorted(METRIC_DIRECTIONS)}")
    return {**DEFAULT_TOLERANCES, **parsed.metrics}, parsed.noise_k


def _suite_name(folder: Path) -> str | None:
    """The suite a run folder ran, from its summary.json or suite.json (None if neither says)."""
    import json

    for name in ("summary.json", "suite.json"):
        path = folder / name
        if path.is_file():
            try:
                value = json.loads(path.read_text()).get("suite" if name == "summary.json" else "name")
            except (ValueError, UnicodeDecodeError, AttributeError):
                continue
            if isinstance(value, str):
                return value
    return None


def _produced_by(folder: Path) -> dict | None:
    """summary.json's `produced_by` (versions, commit, machine), or None."""
    import json

    path = folder / "summary.json"
    try:
        value = json.loads(path.read_text()).get("produced_by") if path.is_file() else None
    except (ValueError, UnicodeDecodeError, AttributeError):
        return None
    return value if isinstance(value, dict) else None


#: `produced_by` entries whose difference between two runs is worth a note (`Comparison.notes`).
_ENVIRONMENT_KEYS = ("machine", "mitsuba", "drjit", "numpy", "open3d", "trimesh", "variant", "python")


def _environment_notes(baseline: dict | None, run: dict | None) -> list[str]:
    if not baseline or not run:
        return []
    differ = [k for k in _ENVIRONMENT_KEYS if k in baseline and k in run and baseline[k] != run[k]]
    return [f"the runs differ in {key}: baseline {baseline[key]!r}, new {run[key]!r}; float rounding "
            "differs with it, so a change may come from the machine rather than the code" for key in differ]


def read_results(run: str | os.PathLike) -> pd.DataFrame:
    """The results table of a run folder (results.parquet if present, else results.csv), or a file.
    ``attrs["suite"]`` holds the suite's name when the folder's summary.json or suite.json says it,
    ``attrs["produced_by"]`` summary.json's `produced_by` (or None).

    Raises
    ------
    InputError
        If there is no results table or it has no metric column.
    """
    run = Path(run)
    candidates = [run] if run.is_file() else [run / "results.parquet", run / "results.csv"]
    for path in candidates:
        if path.exists():
            try:
                table = pd.read_parquet(path) if path.suffix == ".parquet" else pd.read_csv(path)
            except pd.errors.EmptyDataError:  # a run of no case writes an empty table
                table = pd.DataFrame()
            except Exception as error:  # pandas/pyarrow raise many types for damaged files
                raise InputError(f"{path} could not be read as a results table: {error}") from None
            if len(table.columns) and not set(table.columns) & set(METRIC_DIRECTIONS):
                raise InputError(f"{path} has no metric column; expected some of "
                                 f"{sorted(METRIC_DIRECTIONS)}")
            table.attrs["suite"] = _suite_name(path.parent)
            table.attrs["produced_by"] = _produced_by(path.parent)
            return table
    raise InputError(f"{run} holds no results.parquet or results.csv; run 'toothbench suite' first")


@dataclass(frozen=True)
class MetricChange:
    """One metric's paired change between the runs (positive `worse` = got worse)."""

    metric: str
    n_pairs: int
    baseline_mean: float
    new_mean: float
    worse: float
    se: float
    tolerance: Tolerance
    regressed: bool


@dataclass
class Comparison:
    """Everything `compare_runs` found.

    Attributes
    ----------
    problems : list of str
        Why the comparison cannot vouch for the new run (missing or unpaired cases, NaN metrics,
        another suite), one line each; any of them fails it like a regression.
    notes : list of str
        What the reader should know but does not fail the run: the runs were produced on different
        CPUs or with different library versions (summary.json's `produced_by`), so a change may come
        from the machine rather than the code.
    """

    key_columns: list[str]
    metrics: list[MetricChange]
    new_cases: list[dict] = field(default_factory=list)
    missing_cases: list[dict] = field(default_factory=list)
    newly_failing: list[dict] = field(default_factory=list)
    worst_cases: dict[str, list[dict]] = field(default_factory=dict)
    problems: list[str] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)

    @property
    def regressed(self) -> bool:
        return bool(self.newly_failing) or bool(self.problems) or any(m.regressed for m in self.metrics)


def _infer_keys(table: pd.DataFrame) -> list[str]:
    return [c for c in table.columns if c not in METRIC_DIRECTIONS and not c.endswith("_s")
            and c not in NON_KEY_COLUMNS and c not in ("scale", "rotation_deg")
            and not c.startswith(("translation", "alignment"))]


def _ok(table: pd.DataFrame) -> pd.Series:
    if "status" not in table.columns:
        return pd.Series(True, index=table.index)
    return table["status"].fillna("ok").astype(str).eq("ok")


def _case(row: dict) -> str:
    return ", ".join(f"{k}={v}" for k, v in row.items())


def compare_runs(baseline: pd.DataFrame, run: pd.DataFrame, *,
                 tolerances: dict[str, Tolerance] | None = None, noise_k: float = 2.0,
                 key_columns: list[str] | None = None, n_worst: int = 3,
                 allow_missing: bool = False) -> Comparison:
    """Pair the cases of two results tables and decide, per metric, whether the new run regressed.

    Parameters
    ----------
    baseline, run : pandas.DataFrame
        Results tables, one row per case.
    tolerances : dict, optional
        Per metric; default `DEFAULT_TOLERANCES`.
    noise_k : float
        How many standard errors of the paired change a regression must exceed.
    key_columns : list of str, optional
        Columns that identify a case; inferred when omitted (see the module docstring).
    n_worst : int
        Worst cases listed per metric.
    allow_missing : bool
        Baseline cases missing from the new run are reported but do not fail it.

    Returns
    -------
    Comparison

    Raises
    ------
    InputError
        If a key column is missing from either table, or a key is not unique.
    """
    tolerances = {**DEFAULT_TOLERANCES, **(tolerances or {})}
    suites = (baseline.attrs.get("suite"), run.attrs.get("suite"))
    if len(run) == 0:
        return Comparison(key_columns=list(key_columns or []), metrics=[],
                          missing_cases=[{"cases": len(baseline)}] if len(baseline) else [],
                          problems=[f"the new run has no case (the baseline has {len(baseline)}); "
                                    "it produced nothing"])
    keys = key_columns or sorted(set(_infer_keys(baseline)) & set(_infer_keys(run)))
    if not keys:
        raise InputError("the results tables share no parameter column to pair cases by")
    for name, table in (("baseline", baseline), ("run", run)):
        missing = [k for k in keys if k not in table.columns]
        if missing:
            raise InputError(f"the {name} table lacks key column(s) {missing}")
        duplicated = table.duplicated(subset=keys)
        if duplicated.any():
            example = table.loc[duplicated, keys].iloc[0].to_dict()
            raise InputError(f"the {name} table has several rows for one case, e.g. {example}; "
                             f"the key columns {keys} do not identify a case")
    b = baseline.assign(_ok=_ok(baseline)).astype({k: str for k in keys})
    r = run.assign(_ok=_ok(run)).astype({k: str for k in keys})
    merged = b.merge(r, on=keys, how="outer", suffixes=("_base", "_new"), indicator=True)
    comparison = Comparison(key_columns=keys, metrics=[])
    comparison.notes = _environment_notes(baseline.attrs.get("produced_by"), run.attrs.get("produced_by"))
    comparison.new_cases = merged.loc[merged["_merge"] == "right_only", keys].to_dict("records")
    comparison.missing_cases = merged.loc[merged["_merge"] == "left_only", keys].to_dict("records")
    both = merged[merged["_merge"] == "both"]
    failing = both[both["_ok_base"].astype(bool) & ~both["_ok_new"].astype(bool)]
    comparison.newly_failing = failing[keys].to_dict("records")
    paired = both[both["_ok_base"].astype(bool) & both["_ok_new"].astype(bool)]
    problems = comparison.problems
    if None not in suites and suites[0] != suites[1]:
        problems.append(f"the runs are of different suites: baseline {suites[0]!r}, new {suites[1]!r}")
    if comparison.missing_cases and not allow_missing:
        problems.append(f"{len(comparison.missing_cases)} of the baseline's {len(baseline)} cases are "
                        f"missing from the new run, e.g. {_case(comparison.missing_cases[0])} (pass "
                        "--allow-missing if that is intended)")
    if len(both) == 0:
        problems.append(f"no case of the new run pairs with the baseline (paired by {', '.join(keys)})")

    if "pose_flip" in baseline.columns and "pose_flip" in run.columns and len(paired):
        flips = [int(paired[f"pose_flip_{side}"].map(lambda v: v is True or str(v) == "True").sum())
                 for side in ("base", "new")]
        if flips[1] > flips[0]:
            problems.append(f"pose_flip: {flips[1]} paired case(s) of the new run are flagged, "
                            f"{flips[0]} of the baseline's: a reconstruction's pose turned around")
    sample_keys = [k for k in keys if k in SAMPLE_COLUMNS]
    samples = (paired[sample_keys].astype(str).agg("\x1f".join, axis=1).to_numpy()
               if sample_keys and len(paired) else None)
    for metric, direction in METRIC_DIRECTIONS.items():
        if metric not in baseline.columns:
            continue
        if metric not in run.columns:
            problems.append(f"{metric}: the baseline has it, the new run has no such column")
            continue
        base = pd.to_numeric(paired[f"{metric}_base"], errors="coerce").to_numpy(float)
        new = pd.to_numeric(paired[f"{metric}_new"], errors="coerce").to_numpy(float)
        lost = np.isfinite(base) & ~np.isfinite(new)
        if lost.any():
            example = paired[lost].iloc[0]
            problems.append(f"{metric}: NaN or infinite in {int(lost.sum())} case(s) of the new run that "
                            f"were finite in the baseline, e.g. {_case({k: example[k] for k in keys})}")
        valid = np.isfinite(base) & np.isfinite(new)
        if not valid.any():
            continue
        worse = -direction * (new[valid] - base[valid])
        n = int(valid.sum())
        mean = float(worse.mean())
        se = paired_se(worse, samples[valid] if samples is not None else None)
        tol = tolerances[metric]
        base_mean = float(base[valid].mean())
        regressed = mean > tol.abs and mean > tol.rel * abs(base_mean) and mean > noise_k * se
        comparison.metrics.append(MetricChange(metric, n, base_mean, float(new[valid].mean()), mean,
                                               se, tol, regressed))
        order = np.argsort(-worse)[:n_worst]
        rows = paired[valid].iloc[order]
        comparison.worst_cases[metric] = [
            {**{k: row[k] for k in keys}, "baseline": float(row[f"{metric}_base"]),
             "new": float(row[f"{metric}_new"])} for _, row in rows.iterrows()]
    return comparison
