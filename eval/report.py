"""Reports: a self-contained report.html of a suite run (tables, box plots, error maps, overlays).

Every image is a PNG embedded as base64, with no external stylesheet, script or image, so the file
can be mailed or archived alone. Sections:

- Table 3 (the seed paper's form): one row per method x ablation, the mean +- std of RMSD, ASSD, HD,
  CD and DSC (and DSC at 0.3/0.5/0.7 mm), the best mean of each column in bold.
- Uncertainty (only when some case's method wrote a sigma file, `eval.calibration`): per method the
  mean coverage of its sigma (within 1 and 2 sigma, against the calibrated 0.683 / 0.954), the rank
  correlation of sigma and error, and the mean sigma.
- Table 4: the same means split by view, by individual and by tooth (best per block in bold).
- Box plots per metric and method (matplotlib, Agg backend).
- Error maps of the best, median and worst case by RMSD: the ground-truth mesh (tooth frame, seen
  from +Z, occlusal) coloured per vertex by its distance to the prediction (point-to-surface, the
  prediction mapped and aligned exactly as it was scored); vertices below the ROI threshold are grey.
  pyvista off screen.
- The input image of those cases with the mask outline (green) and the highlight map (magenta).
"""

from __future__ import annotations

import base64
import html
import io
import json
import os
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import trimesh

from eval.compare import METRIC_DIRECTIONS, read_results
from eval.metrics import cloud_distances, surface_distances
from eval.prediction import prediction_in_world
from eval.suite_results import case_path, read_cases, summarize
from synth.core.dataset import SampleFile
from synth.core.io import atomic_write
from synth.core.meshio import load_mesh
from synth.core.transform import Similarity
from synth.teeth.sheet import offscreen_pyvista

__all__ = ["TABLE3_COLUMNS", "UNCERTAINTY_TABLE", "write_report", "table3_html", "pose_html",
           "uncertainty_html", "table4_html", "box_plots_png", "error_map_png", "overlay_png"]

#: (column, header) of Table 3, in order.
TABLE3_COLUMNS: tuple[tuple[str, str], ...] = (
    ("rmsd_mm", "RMSD (mm)"), ("assd_mm", "ASSD (mm)"), ("hd_mm", "HD (mm)"), ("cd_mm2", "CD (mm²)"),
    ("dsc", "DSC"), ("dsc_at_0.3", "DSC@0.3"), ("dsc_at_0.5", "DSC@0.5"), ("dsc_at_0.7", "DSC@0.7"))
_BOX_METRICS = ("rmsd_mm", "assd_mm", "hd_mm", "cd_mm2", "dsc")

_CSS = """body{font-family:sans-serif;margin:2em;max-width:1200px;color:#222}
table{border-collapse:collapse;margin:1em 0}th,td{border:1px solid #bbb;padding:4px 8px;text-align:right}
th{background:#eee}td.l{text-align:left}caption{text-align:left;font-weight:bold;padding:4px 0}
figure{display:inline-block;margin:8px;vertical-align:top}figcaption{font-size:90%;max-width:420px}
.err{color:#a00}"""


def _img(png: bytes, alt: str) -> str:
    return f'<img alt="{html.escape(alt)}" src="data:image/png;base64,{base64.b64encode(png).decode()}">'


def _label(row: pd.Series | dict) -> str:
    return row["method"] if row["ablation"] == "default" else f"{row['method']} [{row['ablation']}]"


def _best(values: dict[str, float], column: str) -> str | None:
    finite = {k: v for k, v in values.items() if v is not None and np.isfinite(v)}
    if not finite:
        return None
    pick = max if METRIC_DIRECTIONS.get(column, -1) > 0 else min
    return pick(finite, key=finite.get)


def table3_html(summary: dict) -> str:
    """Table 3: methods x metrics, mean +- std over the ok cases, the best mean per column in bold."""
    groups = summary["groups"]
    labels = [_label(g) for g in groups]
    head = "".join(f"<th>{h}</th>" for _, h in TABLE3_COLUMNS)
    best = {c: _best({lab: g["metrics"].get(c, {}).get("mean") for lab, g in zip(labels, groups)}, c)
            for c, _ in TABLE3_COLUMNS}
    rows = []
    for lab, g in zip(labels, groups):
        cells = []
        for c, _ in TABLE3_COLUMNS:
            m = g["metrics"].get(c) or {}
            if m.get("mean") is None:
                cells.append("<td>–</td>")
                continue
            text = f"{m['mean']:.3f}" + (f" ± {m['std']:.3f}" if m.get("std") is not None else "")
            cells.append(f"<td><b>{text}</b></td>" if best[c] == lab else f"<td>{text}</td>")
        rows.append(f"<tr><td class=l>{html.escape(lab)}</td><td>{g['n_ok']}/{g['n']}</td>"
                    + "".join(cells) + "</tr>")
    return (f"<table><caption>Table 3: methods (mean ± std over the cases; best in bold; "
            f"{int(summary.get('confidence', .95) * 100)}% t-intervals in summary.json)</caption>"
            f"<tr><th>Method</th><th>ok/n</th>{head}</tr>" + "".join(rows) + "</table>")


POSE_TABLE: tuple[tuple[str, str, str], ...] = (
    ("pose_rotation_deg", "median", "rotation error (deg)"),
    ("pose_translation_mm", "median", "centroid error (mm)"),
    ("tre_centroid_mm", "median", "TRE centroid (mm)"), ("tre_cusps_mm", "median", "TRE under cusps (mm)"),
    ("axis_error_deg", "median", "axis error (deg)"), ("placed_rmsd_mm", "mean", "RMSD as placed (mm)"),
    ("rmsd_mm", "mean", "RMSD aligned (mm)"), ("shape_rmsd_mm", "mean", "RMSD shape only (mm)"))


def pose_html(summary: dict) -> str:
    """Per method: the pose error, the registration error at the drill targets, pose flips, and
    RMSD as placed / aligned locally / shape only (`eval.evaluation`)."""
    groups = summary["groups"]
    head = "".join(f"<th>{html.escape(h)}</th>" for _, _, h in POSE_TABLE)
    rows = []
    for g in groups:
        cells = []
        for column, stat, _ in POSE_TABLE:
            value = (g["metrics"].get(column) or {}).get(stat)
            cells.append("<td>–</td>" if value is None else f"<td>{value:.3f}</td>")
        flips = g.get("n_pose_flip")
        rows.append(f"<tr><td class=l>{html.escape(_label(g))}</td><td>{g['n_ok']}/{g['n']}</td>"
                    f"<td>{'–' if flips is None else flips}</td>" + "".join(cells) + "</tr>")
    return ("<table><caption>Pose and registration at the target (as placed in the calibrated frame; "
            "pose flip: the best global fit is more than 30° from the prediction's own pose)</caption>"
            f"<tr><th>Method</th><th>ok/n</th><th>pose flips</th>{head}</tr>" + "".join(rows) + "</table>")


#: (column, header) of the uncertainty table (means over the cases with a sigma file).
UNCERTAINTY_TABLE: tuple[tuple[str, str], ...] = (
    ("sigma_within_1", "within 1σ (calibrated 0.683)"), ("sigma_within_2", "within 2σ (calibrated 0.954)"),
    ("sigma_error_corr", "rank corr. σ vs error"), ("sigma_mean_mm", "mean σ (mm)"),
    ("sigma_n", "vertices scored"))


def uncertainty_html(summary: dict) -> str:
    """Per method: the calibration of its per-vertex sigma (`eval.calibration`), means over the cases
    that had a sigma file; an empty string when no case had one (a run of older methods)."""
    groups = [g for g in summary["groups"]
              if (g["metrics"].get("sigma_within_1") or {}).get("mean") is not None]
    if not groups:
        return ""
    head = "".join(f"<th>{html.escape(h)}</th>" for _, h in UNCERTAINTY_TABLE)
    rows = []
    for g in groups:
        cells = []
        for column, _ in UNCERTAINTY_TABLE:
            value = (g["metrics"].get(column) or {}).get("mean")
            text = "–" if value is None else (f"{value:.0f}" if column == "sigma_n" else f"{value:.3f}")
            cells.append(f"<td>{text}</td>")
        n_sigma = g["metrics"]["sigma_within_1"]["n"]
        rows.append(f"<tr><td class=l>{html.escape(_label(g))}</td><td>{n_sigma}/{g['n']}</td>"
                    + "".join(cells) + "</tr>")
    return ("<table><caption>Uncertainty: how often the true surface lies within the method's per-vertex "
            "σ of each vertex (occlusal ROI, after the local alignment)</caption>"
            f"<tr><th>Method</th><th>with σ/n</th>{head}</tr>" + "".join(rows) + "</table>")


def table4_html(table: pd.DataFrame, *, factors: tuple[str, ...] = ("view", "individual", "tooth")) -> str:
    """Table 4: metric means per factor value (view, individual, tooth) and method, best per block bold."""
    ok = table[table["status"] == "ok"]
    if ok.empty:
        return "<p>No successful case.</p>"
    columns = [(c, h) for c, h in TABLE3_COLUMNS[:5] if c in ok.columns]
    out = []
    for factor in [f for f in factors if f in ok.columns]:
        rows = []
        for value, block in ok.groupby(factor, sort=True):
            means = {}
            for (method, ablation), g in block.groupby(["method", "ablation"], sort=False):
                means[_label({"method": method, "ablation": ablation})] = {
                    c: float(pd.to_numeric(g[c], errors="coerce").mean()) for c, _ in columns}
            best = {c: _best({k: v[c] for k, v in means.items()}, c) for c, _ in columns}
            for i, (lab, values) in enumerate(means.items()):
                cells = "".join(
                    f"<td><b>{values[c]:.3f}</b></td>" if best[c] == lab else f"<td>{values[c]:.3f}</td>"
                    for c, _ in columns)
                first = f"<td class=l rowspan={len(means)}>{html.escape(str(value))}</td>" if i == 0 else ""
                rows.append(f"<tr>{first}<td class=l>{html.escape(lab)}</td>{cells}</tr>")
        head = "".join(f"<th>{h}</th>" for _, h in columns)
        out.append(f"<table><caption>Table 4: by {factor} (means; best per {factor} in bold)</caption>"
                   f"<tr><th>{factor.capitalize()}</th><th>Method</th>{head}</tr>" + "".join(rows)
                   + "</table>")
    return "\n".join(out)


def box_plots_png(table: pd.DataFrame) -> bytes | None:
    """Box plots of each metric per method x ablation (ok cases), one panel per metric; PNG bytes."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ok = table[table["status"] == "ok"]
    metrics = [m for m in _BOX_METRICS if m in ok.columns and ok[m].notna().any()]
    if ok.empty or not metrics:
        return None
    labels = list(dict.fromkeys(_label(r) for _, r in ok.iterrows()))
    keyed = ok.assign(_label=[_label(r) for _, r in ok.iterrows()])
    width = max(3.2, 0.7 * len(labels) + 1.5)
    fig, axes = plt.subplots(1, len(metrics), figsize=(width * len(metrics), 3.8), squeeze=False)
    headers = dict(TABLE3_COLUMNS)
    for ax, metric in zip(axes[0], metrics):
        data = [pd.to_numeric(keyed.loc[keyed["_label"] == lab, metric], errors="coerce").dropna()
                for lab in labels]
        ax.boxplot(data, showmeans=True)
        ax.set_xticks(range(1, len(labels) + 1), labels, rotation=30, ha="right", fontsize=8)
        ax.set_title(headers[metric] + (" ↑" if METRIC_DIRECTIONS[metric] > 0 else " ↓"))
        ax.grid(axis="y", alpha=0.3)
    fig.tight_layout()
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png", dpi=100)
    plt.close(fig)
    return buffer.getvalue()


def _vertex_errors(record: dict, *, run: Path | None = None) -> tuple[Any, np.ndarray, float]:
    """(gt mesh, per-vertex distance to the scored prediction (NaN below the ROI), z_th); the
    record's paths are relative to `run` (the run folder) when given."""
    sample = case_path(run, record["sample_dir"]) if run is not None else Path(record["sample_dir"])
    pred_path = case_path(run, record["pred"]) if run is not None else Path(record["pred"])
    gt = load_mesh(sample / SampleFile.TOOTH, units="mm")
    pred = prediction_in_world(pred_path, sample / SampleFile.CAMERA)
    matrix = (record.get("alignment") or {}).get("matrix")
    transform = Similarity.from_matrix(np.asarray(matrix)) if matrix else Similarity.identity()
    if isinstance(pred, trimesh.Trimesh):
        pred = pred.copy()
        pred.vertices = transform.apply(pred.vertices)
        d = surface_distances(np.asarray(gt.vertices), pred) if len(pred.faces) else \
            cloud_distances(np.asarray(gt.vertices), np.asarray(pred.vertices))
    else:
        d = cloud_distances(np.asarray(gt.vertices), transform.apply(pred))
    z_th = float(((record.get("info") or {}).get("roi") or {}).get("z_th_mm", -np.inf))
    d = np.where(np.asarray(gt.vertices)[:, 2] >= z_th, d, np.nan)
    return gt, d, z_th


def error_map_png(record: dict, *, clim_mm: float | None = None, size: int = 420) -> bytes:
    """The ground-truth mesh seen from +Z, coloured by each vertex's distance to the prediction; PNG.

    Parameters
    ----------
    record : dict
        A case record of cases.jsonl (status 'ok').
    clim_mm : float, optional
        Top of the colour scale (default: the 95th percentile of the distances, at least 0.1 mm).
    """
    pv = offscreen_pyvista()

    gt, d, _ = _vertex_errors(record)
    faces = np.column_stack([np.full(len(gt.faces), 3), gt.faces]).ravel()
    mesh = pv.PolyData(np.asarray(gt.vertices), faces)
    mesh.point_data["distance (mm)"] = d
    if clim_mm is not None:
        top = clim_mm
    else:
        top = max(0.1, float(np.nanpercentile(d, 95))) if np.isfinite(d).any() else 1.0
    plotter = pv.Plotter(off_screen=True, window_size=(size, size))
    plotter.set_background("white")
    plotter.add_mesh(mesh, scalars="distance (mm)", cmap="turbo", clim=(0.0, top), nan_color="lightgrey",
                     scalar_bar_args={"title": "distance to prediction (mm)", "color": "black",
                                      "vertical": False, "position_x": 0.15, "width": 0.7,
                                      "title_font_size": 14, "label_font_size": 12, "fmt": "%.2f"})
    plotter.view_xy()
    plotter.camera.zoom(1.1)
    image = plotter.screenshot(return_img=True)
    plotter.close()
    return _encode_png(np.asarray(image)[..., :3])


def _encode_png(rgb: np.ndarray) -> bytes:
    import cv2

    ok, buffer = cv2.imencode(".png", np.ascontiguousarray(rgb[..., ::-1]))
    return buffer.tobytes()


def overlay_png(sample: str | os.PathLike, *, max_width: int = 480) -> bytes:
    """image.png with the mask outline (green) and highlight pixels (magenta, where the sample has
    highlight.png); PNG bytes."""
    import cv2

    sample = Path(sample)
    image = cv2.imread(str(sample / SampleFile.IMAGE), cv2.IMREAD_COLOR)[..., ::-1].copy()
    mask = cv2.imread(str(sample / SampleFile.MASK), cv2.IMREAD_GRAYSCALE)
    highlight_file = sample / SampleFile.HIGHLIGHT  # a real photograph has none
    highlight = cv2.imread(str(highlight_file), cv2.IMREAD_GRAYSCALE) if highlight_file.is_file() else None
    if highlight is not None:
        on = highlight > 0
        image[on] = (0.4 * image[on] + 0.6 * np.array([255, 0, 255])).astype(np.uint8)
    if mask is not None:
        contours, _ = cv2.findContours((mask > 0).astype(np.uint8), cv2.RETR_EXTERNAL,
                                       cv2.CHAIN_APPROX_NONE)
        cv2.drawContours(image, contours, -1, (0, 255, 0), max(1, image.shape[1] // 400))
    if image.shape[1] > max_width:
        h = round(image.shape[0] * max_width / image.shape[1])
        image = cv2.resize(image, (max_width, h), interpolation=cv2.INTER_AREA)
    elif image.shape[1] < max_width:  # small test renders: enlarge so the outline stays visible
        h = round(image.shape[0] * max_width / image.shape[1])
        image = cv2.resize(image, (max_width, h), interpolation=cv2.INTER_LINEAR)
    return _encode_png(image)


def _cases_section(run: Path, table: pd.DataFrame) -> str:
    ok = table[(table["status"] == "ok") & table["rmsd_mm"].notna()].sort_values("rmsd_mm")
    if ok.empty:
        return "<p>No successful case to map.</p>"
    records = read_cases(run)
    picks = {"best": 0, "median": len(ok) // 2, "worst": len(ok) - 1}
    seen, parts = set(), []
    for name, position in picks.items():
        if position in seen:
            continue
        seen.add(position)
        row = ok.iloc[position]
        record = records.get(Path(str(row["pred"])).parent.name) if row.get("pred") else None
        if record is not None:  # its paths are relative to the run folder
            record = {**record, "sample_dir": str(case_path(run, record["sample_dir"])),
                      "pred": str(case_path(run, record["pred"])) if record.get("pred") else None}
        caption = (f"{name} by RMSD: {html.escape(_label(row))}, tooth {row['tooth']}, view {row['view']}, "
                   f"seed {row['seed']}, individual {row['individual']}: RMSD {row['rmsd_mm']:.3f} mm, "
                   f"HD {row['hd_mm']:.3f} mm")
        try:
            if record is None:
                raise FileNotFoundError("no case record in cases.jsonl")
            heat = _img(error_map_png(record), f"{name} error map")
            over = _img(overlay_png(record["sample_dir"]), f"{name} input")
            parts.append(f"<figure>{heat}<figcaption>{caption}: ground truth coloured by distance to "
                         "the prediction (grey: below the ROI)</figcaption></figure>"
                         f"<figure>{over}<figcaption>input image; mask outline green, highlights "
                         "magenta</figcaption></figure><br>")
        except Exception as error:  # a missing file must not lose the rest of the report
            parts.append(f"<p class=err>{caption}: could not draw ({html.escape(str(error))})</p>")
    return "".join(parts)


def write_report(run: str | os.PathLike, *, table: pd.DataFrame | None = None,
                 summary: dict | None = None, title: str = "toothbench suite",
                 maps: bool = True) -> Path:
    """Write RUN/report.html from the run's results table and summary.

    Parameters
    ----------
    run : path
        A suite run folder (results.parquet or .csv, summary.json, cases.jsonl).
    table, summary : optional
        Already in memory (else read from `run`).
    maps : bool
        Draw the error maps and overlays (pyvista; the slowest part).

    Returns
    -------
    Path
        The report file.

    Raises
    ------
    InputError
        If the run has no results table.
    """
    run = Path(run)
    table = read_results(run) if table is None else table
    if summary is None:
        path = run / "summary.json"
        summary = json.loads(path.read_text()) if path.exists() else summarize(table)
    n_failed = int((table["status"] != "ok").sum())
    options = ""
    if (run / "suite.json").exists():
        metrics = json.loads((run / "suite.json").read_text()).get("metrics", {})
        options = ", ".join(f"{k} = {v}" for k, v in metrics.items())
    parts = [f"<!DOCTYPE html><html><head><meta charset='utf-8'><title>{html.escape(title)}</title>"
             f"<style>{_CSS}</style></head><body><h1>{html.escape(title)}</h1>",
             f"<p>{len(table)} cases, {n_failed} failed. Scoring: {html.escape(options)}. Predictions "
             "are in the camera frame, mapped into the tooth frame with inv(T_cam_world) before "
             "scoring.</p>", "<h2>Methods</h2>", table3_html(summary), "<h2>Pose and registration</h2>",
             pose_html(summary)]
    uncertainty = uncertainty_html(summary)
    if uncertainty:
        parts += ["<h2>Uncertainty</h2>", uncertainty]
    parts += ["<h2>Per view, individual and tooth</h2>", table4_html(table), "<h2>Distributions</h2>"]
    box = box_plots_png(table)
    parts.append(_img(box, "box plots") if box else "<p>No successful case.</p>")
    if maps:
        parts += ["<h2>Error maps: best, median and worst case</h2>", _cases_section(run, table)]
    failed = table[table["status"] != "ok"]
    if len(failed):
        rows = "".join(f"<tr><td class=l>{html.escape(_label(r))}</td><td>{r['tooth']}</td>"
                       f"<td>{r['view']}</td><td>{r['seed']}</td><td>{r['individual']}</td>"
                       f"<td class=l>{html.escape(str(r['error'])[:300])}</td></tr>"
                       for _, r in failed.head(50).iterrows())
        parts.append("<h2>Failed cases</h2><table><tr><th>Method</th><th>Tooth</th><th>View</th>"
                     f"<th>Seed</th><th>Individual</th><th>Error</th></tr>{rows}</table>")
    parts.append("</body></html>")
    out = run / "report.html"
    atomic_write(out, "\n".join(parts))
    return out
