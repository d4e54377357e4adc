"""report.html: self-contained, the paper's tables, plots and error maps."""

from __future__ import annotations

import base64
import re

import numpy as np
import pandas as pd

from eval.report import TABLE3_COLUMNS, _vertex_errors, table3_html, write_report
from eval.suite_results import read_cases, summarize


def test_report_is_self_contained_with_the_tables_plots_and_maps(oracle_run, tmp_path):
    result, _ = oracle_run
    path = write_report(result.run, title="oracle suite")
    text = path.read_text(encoding="utf-8")
    # nothing external: every src is an embedded PNG, no links, scripts or stylesheets to fetch
    sources = re.findall(r'(?:src|href)\s*=\s*["\']?([^"\' >]+)', text)
    assert sources and all(s.startswith("data:image/png;base64,") for s in sources)
    assert "<script" not in text and "<link" not in text
    for header in ["Method", *(h for _, h in TABLE3_COLUMNS)]:
        assert f"<th>{header}</th>" in text
    assert "Table 4: by view" in text and "Table 4: by individual" in text
    assert "Failed cases" in text and "deliberate failure" in text
    images = re.findall(r"base64,([A-Za-z0-9+/=]+)", text)
    assert len(images) == 1 + 2 * 2  # box plots; (error map, overlay) for best and worst of 2 cases
    for i, image in enumerate(images):  # for a person to look at
        data = base64.b64decode(image)
        assert data[:8] == b"\x89PNG\r\n\x1a\n"
        (tmp_path / f"report_{i}.png").write_bytes(data)


def test_the_error_map_of_the_oracle_is_zero_inside_the_roi_and_grey_below(oracle_run):
    result, _ = oracle_run
    record = next(r for r in read_cases(result.run).values() if r["params"]["method"] == "gt")
    gt, d, z_th = _vertex_errors(record, run=result.run)
    inside = np.asarray(gt.vertices)[:, 2] >= z_th
    assert inside.any() and (~inside).any()
    assert np.nanmax(d) < 1e-3 and np.isnan(d[~inside]).all()


def test_table3_bolds_the_best_mean_per_metric_in_its_direction():
    table = pd.DataFrame({"method": ["a", "a", "b", "b"], "ablation": "default", "status": "ok",
                          "rmsd_mm": [0.3, 0.4, 0.5, 0.6], "dsc": [0.6, 0.7, 0.8, 0.9]})
    text = table3_html(summarize(table))
    assert "<b>0.350 ± 0.071</b>" in text  # lower RMSD is better: a
    assert "<b>0.850 ± 0.071</b>" in text  # higher DSC is better: b
    assert text.count("<b>") == 2
