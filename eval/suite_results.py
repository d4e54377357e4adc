"""Suite results: the run's case log (cases.jsonl), the results table and its per-group summary.

The columns are listed in `eval.suite`'s module docstring.
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from synth.core.errors import InputError
from synth.core.io import append_line

__all__ = ["METRIC_COLUMNS", "POSE_COLUMNS", "UNCERTAINTY_COLUMNS", "pose_columns", "append_case",
           "case_path", "read_cases", "results_table", "summarize"]

#: Metric columns of the results table, in report order: the seed paper's, after the LOCAL
#: alignment from the prediction's own pose (`eval.evaluation`).
METRIC_COLUMNS: tuple[str, ...] = ("rmsd_mm", "assd_mm", "hd_mm", "cd_mm2", "dsc", "dsc_at_0.3",
                                   "dsc_at_0.5", "dsc_at_0.7")
_FIVE = ("rmsd_mm", "assd_mm", "hd_mm", "cd_mm2", "dsc")
#: Pose, registration, as-placed and shape-only columns (`eval.evaluation`'s module docstring):
#: pose_* the prediction's pose error in the calibrated frame, flip_deg / pose_flip the global
#: alignment's distance from the local one, tre_* the registration error at the drill targets and
#: axis_error_deg the tooth axis's, placed_* the metrics without alignment, shape_* after the global one.
POSE_COLUMNS: tuple[str, ...] = ("pose_rotation_deg", "pose_translation_mm", "pose_scale", "flip_deg",
                                 "pose_flip", "tre_centroid_mm", "tre_cusps_mm", "tre_max_mm",
                                 "axis_error_deg", *(f"placed_{m}" for m in _FIVE),
                                 *(f"shape_{m}" for m in _FIVE))
#: Calibration of a method's per-vertex sigma (`eval.calibration`; its ``UNCERTAINTY_KEYS``): in the
#: results table only when some case of the run wrote a pred.sigma.npy, NaN for the cases without.
UNCERTAINTY_COLUMNS: tuple[str, ...] = ("sigma_within_1", "sigma_within_2", "sigma_error_corr",
                                        "sigma_mean_mm", "sigma_n")


def pose_columns(evaluation) -> dict[str, Any]:
    """The `POSE_COLUMNS` of one `eval.evaluation.Evaluation` (NaN / None where not computed)."""
    out: dict[str, Any] = {name: math.nan for name in POSE_COLUMNS}
    out["pose_flip"] = evaluation.pose_flip
    if evaluation.pose is not None:
        out.update(pose_rotation_deg=evaluation.pose.rotation_deg,
                   pose_translation_mm=evaluation.pose.translation_mm, pose_scale=evaluation.pose.scale)
    if evaluation.flip_deg is not None:
        out["flip_deg"] = evaluation.flip_deg
    r = evaluation.registration
    if r is not None:
        out.update(tre_centroid_mm=r.tre_centroid_mm, tre_cusps_mm=r.tre_cusps_mm, tre_max_mm=r.tre_max_mm,
                   axis_error_deg=r.axis_error_deg)
    for prefix, metrics in (("placed", evaluation.placed), ("shape", evaluation.shape)):
        if metrics is not None:
            out.update({f"{prefix}_{m}": getattr(metrics, m) for m in _FIVE})
    return out


def append_case(path: Path, record: dict) -> None:
    """Append one case record to a case log (cases.jsonl) as one JSON line in a single write, flushed
    and fsynced (a torn line can only be the last)."""
    append_line(path, json.dumps(record, allow_nan=True, default=str))


def read_cases(run: str | os.PathLike, *, repair: bool = False) -> dict[str, dict]:
    """The finished cases of a run's cases.jsonl, by case id (the last record wins).

    A torn last line (an interrupted append) is ignored; with `repair` it is also cut from the file,
    so the next append starts on a fresh line.

    Raises
    ------
    InputError
        If a line other than the last is not a JSON object with a 'case' key.
    """
    path = Path(run) / "cases.jsonl"
    if not path.exists():
        return {}
    raw = path.read_bytes()
    lines = raw.split(b"\n")
    out, good_bytes = {}, 0
    for number, line in enumerate(lines, start=1):
        last = number == len(lines)
        if line.strip():
            try:
                record = json.loads(line)
                out[record["case"]] = record
            except (json.JSONDecodeError, UnicodeDecodeError, KeyError, TypeError):
                if last:
                    break  # torn last line
                raise InputError(f"{path}, line {number}: not a case record; the log is damaged: "
                                 "remove that line to redo the case") from None
        if not last:
            good_bytes += len(line) + 1
    if repair and good_bytes < len(raw):
        with open(path, "r+b") as f:
            f.truncate(good_bytes)
    return out


def _row(record: dict, run: Path, *, uncertainty: bool = False) -> dict[str, Any]:
    row = dict(record["params"])
    row["status"], row["error"] = record["status"], record["error"]
    for name in METRIC_COLUMNS:
        row[name] = record["metrics"].get(name, math.nan)
    for name in POSE_COLUMNS:
        row[name] = record["metrics"].get(name, None if name == "pose_flip" else math.nan)
    for name in UNCERTAINTY_COLUMNS if uncertainty else ():
        value = record["metrics"].get(name)  # None: undefined (a constant sigma's correlation)
        row[name] = math.nan if value is None else value
    a = record.get("alignment") or {}
    row["scale"] = a.get("scale", math.nan)
    row["rotation_deg"] = a.get("rotation_deg", math.nan)
    t = a.get("translation_mm") or [math.nan] * 3
    row.update({"translation_x_mm": t[0], "translation_y_mm": t[1], "translation_z_mm": t[2]})
    row.update(record.get("timings", {}))
    pred = record.get("pred")
    row["pred"] = _relative(pred, run) if pred else ""
    row["sample_dir"] = _relative(record["sample_dir"], run)
    return row


def _relative(value: str, run: Path) -> str:
    """A path of a case record as stored: relative to the run folder (absolute in older runs)."""
    return value if not os.path.isabs(value) else os.path.relpath(value, Path(run).resolve())


def case_path(run: str | os.PathLike, value: str) -> Path:
    """A path from a case record (`sample_dir`, `pred`), resolved: they are stored relative to the
    run folder, so a run moved or copied with its datasets still finds them."""
    path = Path(value)
    if path.is_absolute():
        return path
    inside = Path(run) / path
    if inside.exists() or not path.exists():
        return inside
    return path  # a run written before paths were relative to it: relative to where it ran


def results_table(records: Iterable[dict], run: Path) -> pd.DataFrame:
    """The results table (one row per case) from case records; with `UNCERTAINTY_COLUMNS` when some
    record has them (NaN in the others)."""
    records = list(records)
    uncertainty = any(name in r.get("metrics", {}) for r in records for name in UNCERTAINTY_COLUMNS)
    table = pd.DataFrame([_row(r, run, uncertainty=uncertainty) for r in records])
    for column in [c for c in table.columns if c.startswith("opt_")]:
        kinds = {type(v) for v in table[column] if v is not None and not (isinstance(v, float) and math.isnan(v))}
        if len(kinds) > 1:  # pyarrow needs one type per column
            table[column] = [None if v is None else str(v) for v in table[column]]
    return table


def _t_ci(values: np.ndarray, confidence: float = 0.95) -> tuple[float | None, float | None]:
    from scipy import stats

    n = len(values)
    if n < 2:
        return None, None
    half = float(stats.t.ppf(0.5 + confidence / 2, n - 1) * values.std(ddof=1) / math.sqrt(n))
    mean = float(values.mean())
    return mean - half, mean + half


def summarize(table: pd.DataFrame, *, confidence: float = 0.95) -> dict[str, Any]:
    """Per (method, ablation): n ok / n failed and, per metric over the ok cases, mean, std (ddof 1)
    and the `confidence` interval of the mean from Student's t (n - 1 degrees of freedom).

    Returns
    -------
    dict
        ``{"confidence": .95, "groups": [{"method", "ablation", "n", "n_ok", "n_failed", "n_pose_flip",
        "metrics": {name: {"n", "mean", "median", "std", "ci_low", "ci_high"}},
        "timings": {name: mean}}]}`` (metrics: `METRIC_COLUMNS`, `POSE_COLUMNS` and, when the table
        has them, `UNCERTAINTY_COLUMNS`, over the cases where they are defined); undefined values
        (fewer than 2 cases) are None.
    """
    groups = []
    if table.empty:
        return {"confidence": confidence, "groups": groups}
    for (method, ablation), group in table.groupby(["method", "ablation"], sort=False):
        ok = group[group["status"] == "ok"]
        entry: dict[str, Any] = {"method": method, "ablation": ablation, "n": int(len(group)),
                                 "n_ok": int(len(ok)), "n_failed": int(len(group) - len(ok)),
                                 "metrics": {}, "timings": {}}
        if "pose_flip" in table.columns:
            flips = ok["pose_flip"].map(lambda v: v is True or v == "True" or v == 1.0)
            entry["n_pose_flip"] = int(flips.sum())
        for name in [c for c in (*METRIC_COLUMNS, *POSE_COLUMNS, *UNCERTAINTY_COLUMNS)
                     if c in table.columns and c != "pose_flip"]:
            values = pd.to_numeric(ok[name], errors="coerce").dropna().to_numpy(float)
            lo, hi = _t_ci(values, confidence)
            entry["metrics"][name] = {
                "n": int(len(values)), "mean": float(values.mean()) if len(values) else None,
                "median": float(np.median(values)) if len(values) else None,
                "std": float(values.std(ddof=1)) if len(values) > 1 else None, "ci_low": lo, "ci_high": hi}
        for name in [c for c in table.columns if c.endswith("_s")]:
            values = pd.to_numeric(ok[name], errors="coerce").dropna()
            entry["timings"][name] = float(values.mean()) if len(values) else None
        groups.append(entry)
    return {"confidence": confidence, "groups": groups}

