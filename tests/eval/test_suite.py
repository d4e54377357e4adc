"""Suites: the grid, the camera-frame mapping, failures, resume, the summary and pairing with compare."""

from __future__ import annotations

import json
import math

import numpy as np
import pandas as pd
import pytest
from scipy import stats

from eval.compare import compare_runs, read_results
from eval.prediction import camera_to_world
from eval.suite import run_suite
from eval.suite_config import expand_cases, load_suite, suite_from_dict
from eval.suite_results import METRIC_COLUMNS, read_cases, summarize
from synth.core.errors import InputError

from .conftest import DATA, oracle_suite


def _grid(**extra):
    data = {"scene": "test_small", "teeth": [26, 45], "views": [1, 2], "seeds": [0, 1], "individuals": 3,
            "ablations": {"segmenter": ["oracle", "classical"]},
            "methods": [{"name": "a", "command": "x {out}", "options": {"no_gating": [False, True]}},
                        {"name": "b", "command": "y {out}", "options": {"d_max_mm": 0.6}}]}
    data.update(extra)
    return suite_from_dict(data)


def test_grid_expands_every_combination_into_a_case_with_its_parameters():
    cases = expand_cases(_grid())
    # teeth x views x seeds x individuals x (a: 2 segmenters x 2 gating + b: 2 segmenters x 1)
    assert len(cases) == 2 * 2 * 2 * 3 * (4 + 2)
    assert len({c.id for c in cases}) == len(cases)
    a = [c for c in cases if c.params["method"] == "a"][0]
    assert {"scene", "tooth", "view", "seed", "individual", "method", "ablation", "opt_segmenter",
            "opt_no_gating", "align", "n_samples", "tau_mm", "roi_percentile"} <= set(a.params)
    assert a.options == {"no_gating": False, "segmenter": "oracle"}
    assert a.params["ablation"] == "no_gating=false,segmenter=oracle"
    assert expand_cases(_grid(individuals=[4, 7]))[0].params["individual"] == 4


def test_a_list_inside_a_list_is_one_value_not_a_grid_axis():
    cases = expand_cases(_grid(ablations={"prompt": [[10, 20]]}))
    assert len(cases) == 2 * 2 * 2 * 3 * 3
    assert cases[0].options["prompt"] == [10, 20]


@pytest.mark.parametrize("change, match", [
    ({"methods": [{"name": "m", "command": "x {out}", "timeout_s": -1}]}, r"methods\.0\.timeout_s"),
    ({"metrics": {"tau_mm": 0}}, r"metrics\.tau_mm"),
    ({"metrics": {"colour": 1}}, r"metrics\.colour: unknown key"),
    ({"views": [3]}, r"views: .*views are 1 and 2"),
    ({"teeth": []}, r"teeth"),
    ({"methods": [{"name": "m", "command": "x", "oracle_files": ["secret.ply"]}]},
     r"methods\.0\.oracle_files.*unknown sample file"),
    ({"methods": [{"name": "m", "command": "x"}, {"name": "m", "command": "y"}]}, r"more than once"),
    ({"ablations": {"s": []}}, r"ablations: .*empty list"),
])
def test_a_bad_suite_names_the_field_path(change, match):
    data = {"teeth": [26], "methods": [{"name": "m", "command": "x {out}"}], **change}
    with pytest.raises(InputError, match=match):
        suite_from_dict(data)


def test_shipped_suites_validate():
    for name in ("smoke", "example"):
        suite = load_suite(DATA.parents[2] / "scenes" / "suites" / f"{name}.toml")
        assert suite.methods[0].command and expand_cases(suite)
    demo = load_suite(DATA.parents[2] / "scenes" / "suites" / "demo.toml")
    assert {c.params["method"] for c in expand_cases(demo)} == {"proposed", "contour-ssm", "mean-shape"}
    geometry = load_suite(DATA.parents[2] / "scenes" / "suites" / "highlight_geometry.toml")
    assert len(expand_cases(geometry)) == 3 * 10  # individuals x highlight methods
    counts = {"paper_table3": 2 * 2 * 3 * 3 * 12, "paper_ablation": 11 * 2 * 3 * 3,
              "paper_table4": 2 * 2 * 3 * 3, "nightly": 2 * 3 * 3, "paper_table3_real": 2 * 2 * 3 * 12,
              "paper_table3_ssm": 2 * 2 * 3 * 3 * 12, "paper_table3_unseen": 2 * 3 * 12}
    for name, n in counts.items():
        assert len(expand_cases(load_suite(DATA.parents[2] / "scenes" / "suites" / f"{name}.toml"))) == n
    real = load_suite(DATA.parents[2] / "scenes" / "suites" / "real_photos.toml")
    assert real.photos is not None and real.photos.photos == [0, 1] and len(real.teeth) == 16
    assert {m.name for m in real.methods} == {"proposed", "contour-ssm", "mean-shape", "ref7-saved-fit"}


def test_scene_overrides_reach_every_dataset_scene_and_bad_paths_are_named(tmp_path):
    from eval.suite import _scene_for

    suite = suite_from_dict({"teeth": [26], "scene": "test_small", "methods": [{"name": "m", "command": "x"}],
                             "scene_overrides": {"tooth.source": "ios:crowns?frame=arch",
                                                 "light.intensity": 5.0}})
    config = _scene_for(suite, tmp_path, 26, 1)
    assert config.tooth.source == f"ios:{(tmp_path / 'crowns?frame=arch').resolve()}"
    assert config.light.intensity == 5.0
    real = load_suite(DATA.parents[2] / "scenes" / "suites" / "paper_table3_real.toml")
    assert _scene_for(real, tmp_path, 26, 1).tooth.source.startswith("ios:{shared}/")
    bad = suite_from_dict({"teeth": [26], "scene": "test_small", "methods": [{"name": "m", "command": "x"}],
                           "scene_overrides": {"lights.intensity": 5.0}})
    with pytest.raises(InputError, match=r"scene_overrides: 'lights.intensity': the scene has no table 'lights'"):
        _scene_for(bad, tmp_path, 26, 1)


def test_camera_to_world_inverts_T_cam_world():
    rng = np.random.default_rng(0)
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = q * np.sign(np.linalg.det(q)), [1.0, -2.0, 40.0]
    world = rng.normal(size=(10, 3))
    cam = world @ T[:3, :3].T + T[:3, 3]
    assert np.allclose(camera_to_world(cam, T), world, atol=1e-12)


def test_oracle_in_the_camera_frame_scores_near_zero_without_alignment(oracle_run):
    result, _ = oracle_run
    gt = result.table[result.table["method"] == "gt"]
    assert len(gt) == 2 and (gt["status"] == "ok").all()
    # align = false: only a correct inv(T_cam_world) mapping gives ~0 (float PLY: 1e-6 mm)
    assert (gt["rmsd_mm"] < 1e-3).all() and (gt["hd_mm"] < 1e-2).all()
    assert (gt["dsc"] > 0.999).all()
    assert set(METRIC_COLUMNS) <= set(result.table.columns)
    assert {"method_s", "evaluate_s", "total_s"} <= set(result.table.columns)


def test_a_failing_command_is_an_error_case_with_its_stderr_and_the_rest_still_runs(oracle_run):
    result, _ = oracle_run
    broken = result.table[result.table["method"] == "broken"]
    assert len(broken) == 2 and (broken["status"] == "error").all()
    assert broken["error"].str.contains("exit status 3").all()
    assert broken["error"].str.contains("deliberate failure").all()
    assert broken["rmsd_mm"].isna().all()
    groups = {g["method"]: g for g in result.summary["groups"]}
    assert (groups["broken"]["n_failed"], groups["gt"]["n_ok"]) == (2, 2)


def test_the_run_folder_holds_the_tables_and_a_resume_redoes_nothing(oracle_run, suite_data):
    result, counter = oracle_run
    run = result.run
    for name in ("results.csv", "results.parquet", "summary.json", "cases.jsonl", "suite.json"):
        assert (run / name).is_file(), name
    assert len(pd.read_csv(run / "results.csv")) == 4
    assert len(pd.read_parquet(run / "results.parquet")) == 4
    calls = len(counter.read_text().splitlines())
    assert calls == 4
    suite = suite_from_dict(oracle_suite(counter))
    with pytest.raises(InputError, match="--resume"):
        run_suite(suite, run, base=DATA, data_dir=suite_data, report=False, progress=False)
    again = run_suite(suite, run, base=DATA, data_dir=suite_data, resume=True, report=False,
                      progress=False)
    assert (again.n_run, again.n_skipped) == (0, 4)
    assert len(counter.read_text().splitlines()) == calls
    # a torn last line (a kill mid-append) is ignored and that case is redone
    with open(run / "cases.jsonl", "a") as f:
        f.write('{"case": "abc", "par')
    retried = run_suite(suite, run, base=DATA, data_dir=suite_data, resume=True, retry_errors=True,
                        report=False, progress=False)
    assert (retried.n_run, retried.n_skipped) == (2, 2)
    assert len(counter.read_text().splitlines()) == calls + 2
    assert len(retried.table) == 4
    assert len(read_cases(run)) == 4  # the torn line was cut: later appends start on a fresh line


def test_results_pair_with_compare_and_a_run_does_not_regress_against_itself(oracle_run):
    result, _ = oracle_run
    table = read_results(result.run)
    comparison = compare_runs(table, table)
    assert not comparison.regressed
    assert {"method", "tooth", "view", "seed", "individual", "ablation"} <= set(comparison.key_columns)
    assert not {"pred", "sample_dir", "status", "error"} & set(comparison.key_columns)
    assert all(m.n_pairs == 2 for m in comparison.metrics)
    # a case that now fails is a regression
    worse = table.copy()
    worse.loc[worse["method"] == "gt", "status"] = "error"
    assert compare_runs(table, worse).newly_failing


def test_summary_mean_std_and_t_interval_match_scipy():
    values = np.array([0.31, 0.42, 0.38, 0.29, 0.47])
    table = pd.DataFrame({"method": "m", "ablation": "default", "status": ["ok"] * 5 + ["error"],
                          "rmsd_mm": [*values, math.nan]})
    group = summarize(table)["groups"][0]
    assert (group["n_ok"], group["n_failed"]) == (5, 1)
    m = group["metrics"]["rmsd_mm"]
    half = stats.t.ppf(0.975, 4) * values.std(ddof=1) / math.sqrt(5)
    assert m["mean"] == pytest.approx(values.mean())
    assert m["std"] == pytest.approx(values.std(ddof=1))
    assert (m["ci_low"], m["ci_high"]) == pytest.approx((values.mean() - half, values.mean() + half))
    lo, hi = stats.t.interval(0.95, 4, loc=values.mean(), scale=stats.sem(values))
    assert (m["ci_low"], m["ci_high"]) == pytest.approx((lo, hi))
    one = summarize(table.iloc[:1])["groups"][0]["metrics"]["rmsd_mm"]
    assert one["std"] is None and one["ci_low"] is None
    json.dumps(summarize(table), allow_nan=False)


def test_an_unknown_registered_method_fails_before_anything_renders(tmp_path):
    suite = suite_from_dict({"teeth": [26], "scene": "test_small", "methods": [{"name": "nonesuch"}]})
    with pytest.raises(InputError, match="unknown method 'nonesuch'"):
        run_suite(suite, tmp_path / "run", report=False, progress=False)
    assert not (tmp_path / "run" / "datasets").exists()


def test_suite_command_runs_the_smoke_suite_shape(tmp_path, suite_data, capsys):
    from synth.cli import main

    suite = tmp_path / "s.toml"
    suite.write_text(
        'name = "cli"\nscene = "test_small"\nteeth = [26]\nindividuals = 1\n'
        f'data_dir = "{suite_data}"\n'
        '[metrics]\nalign = false\nn_samples = 1000\n'
        '[[methods]]\nname = "plane"\n'
        f'command = "{{python}} {DATA.parents[2] / "scenes/suites/methods/mask_plane.py"} '
        '{image} {camera} {mask} {out}"\n')
    assert main(["suite", str(suite), "--out", str(tmp_path / "run"), "--no-report"]) == 0
    table = pd.read_csv(tmp_path / "run" / "results.csv")
    assert list(table["status"]) == ["ok"] and table["rmsd_mm"].iloc[0] > 0
    assert "1 cases" in capsys.readouterr().out


def test_a_run_moved_to_another_folder_resumes_reports_and_compares(tmp_path, capsys):
    import shutil

    from synth.cli import main

    suite = suite_from_dict({**oracle_suite(tmp_path / "calls.txt"), "individuals": 1})
    first = run_suite(suite, tmp_path / "a" / "run", base=DATA, report=False, progress=False)
    record = next(iter(read_cases(first.run).values()))
    assert not record["sample_dir"].startswith("/") and record["sample_dir"].startswith("datasets")
    shutil.copytree(tmp_path / "a" / "run", tmp_path / "copy")
    shutil.move(tmp_path / "a" / "run", tmp_path / "b" / "moved")
    moved = run_suite(suite, tmp_path / "b" / "moved", base=DATA, resume=True, progress=False)
    assert moved.n_run == 0 and moved.n_skipped == first.n_cases
    html_text = moved.report.read_text()
    assert "could not draw" not in html_text and "error map" in html_text
    assert main(["compare", str(tmp_path / "copy"), str(tmp_path / "b" / "moved")]) == 0
    info = json.loads((tmp_path / "b" / "moved" / "summary.json").read_text())["produced_by"]
    assert info["toothbench"] and info["mitsuba"] and "variant" in info and "commit" in info


def test_an_ssm_file_identifies_a_case_by_its_content_not_its_path(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "a").mkdir()
    (tmp_path / "a" / "ssm26.npz").write_bytes(b"model one")
    data = {"scene": "test_small", "teeth": [26], "methods": [{"name": "m", "command": "x {out}",
                                                               "options": {"ssm": "a/ssm{tooth}.npz"}}]}
    first = expand_cases(suite_from_dict(data))[0]
    assert first.params["opt_ssm"].startswith("ssm26.npz@sha256:") and first.options["ssm"] == "a/ssm{tooth}.npz"
    (tmp_path / "b").mkdir()
    (tmp_path / "a" / "ssm26.npz").rename(tmp_path / "b" / "ssm26.npz")
    moved = expand_cases(suite_from_dict({**data, "methods": [{**data["methods"][0],
                                                               "options": {"ssm": "b/ssm{tooth}.npz"}}]}))[0]
    assert moved.id == first.id  # the same model elsewhere: the same case
    (tmp_path / "b" / "ssm26.npz").write_bytes(b"model two")
    rebuilt = expand_cases(suite_from_dict({**data, "methods": [{**data["methods"][0],
                                                                 "options": {"ssm": "b/ssm{tooth}.npz"}}]}))[0]
    assert rebuilt.id != first.id  # another model at that path: another case


def test_an_external_method_that_writes_into_its_inputs_cannot_change_the_dataset(tmp_path):
    from synth.core.dataset import verify

    script = tmp_path / "vandal.py"
    script.write_text("import sys, shutil\nopen(sys.argv[1], 'wb').write(b'overwritten')\n"
                      "shutil.copy(sys.argv[2], sys.argv[3])\n")
    suite = suite_from_dict({
        "name": "vandal", "scene": "test_small", "teeth": [26], "individuals": 1,
        "metrics": {"align": False, "n_samples": 2000},
        "methods": [{"name": "vandal", "command": f"{{python}} {script} {{image}} {{sample}}/tooth.ply {{out}}",
                     "oracle_files": ["tooth.ply"]}]})
    result = run_suite(suite, tmp_path / "run", base=DATA, report=False, progress=False)
    assert result.n_run == 1
    dataset = next(iter(result.datasets.values()))
    assert verify(dataset).ok  # the program overwrote its copy of image.png, not the dataset's


def test_worker_processes_score_every_case_as_one_process_does(oracle_run, suite_data, tmp_path):
    result, _ = oracle_run
    counter = tmp_path / "calls.txt"
    suite = suite_from_dict(oracle_suite(counter))
    parallel = run_suite(suite, tmp_path / "run", base=DATA, data_dir=suite_data, workers=2, report=False,
                         progress=False)
    assert (parallel.n_run, parallel.n_skipped) == (4, 0)
    assert len(counter.read_text().splitlines()) == 4
    key = ["method", "individual"]
    one = result.table.sort_values(key).reset_index(drop=True)
    two = parallel.table.sort_values(key).reset_index(drop=True)
    assert list(two["status"]) == list(one["status"])
    assert (two["status"] == "error").sum() == 2        # the broken command still fails, alone
    for column in ("rmsd_mm", "dsc", "tre_cusps_mm"):
        assert np.allclose(two[column], one[column], equal_nan=True), column


def test_worker_groups_keep_a_sample_s_cases_together_and_every_worker_busy():
    from pathlib import Path

    from eval.suite import _by_sample

    nightly = [Path(f"s{i // 3}") for i in range(18)]          # 6 samples x 3 methods
    groups = _by_sample(nightly, 2)
    assert groups == [[3 * g, 3 * g + 1, 3 * g + 2] for g in range(6)]
    one_sample = [Path("s")] * 6                                # 1 sample x 6 methods: split in 3
    assert _by_sample(one_sample, 2) == [[0, 1], [2, 3], [4, 5]]
    mixed = [Path(p) for p in "abacbcaaaaa"]                 # 11 cases, 1 worker: at most 6 a group
    groups = _by_sample(mixed, 1)
    assert groups == [[0, 2, 6, 7, 8, 9], [10], [1, 4], [3, 5]]


def test_worker_processes_render_here_one_dataset_at_a_time_and_score_as_one_process(tmp_path, monkeypatch):
    import eval.suite as suite_module
    from synth.core.dataset import read_manifest

    workers_of_renders = []
    render = suite_module._render_dataset

    def spy(*args, **kwargs):
        workers_of_renders.append(kwargs.get("workers", 1))
        return render(*args, **kwargs)

    monkeypatch.setattr(suite_module, "_render_dataset", spy)
    data = oracle_suite(tmp_path / "calls.txt")
    data.update(views=[1, 2], individuals=1, scale=0.1, spp=2)
    suite = suite_from_dict(data)
    two = run_suite(suite, tmp_path / "two", base=DATA, data_dir=tmp_path / "data2", workers=2, report=False,
                    progress=False)
    assert workers_of_renders == [1, 1]           # each dataset in this process, before its cases
    one = run_suite(suite, tmp_path / "one", base=DATA, data_dir=tmp_path / "data1", report=False,
                    progress=False)
    key = ["method", "view"]
    a = one.table.sort_values(key).reset_index(drop=True)
    b = two.table.sort_values(key).reset_index(drop=True)
    assert list(a["status"]) == list(b["status"]) == ["error", "error", "ok", "ok"]
    assert np.allclose(a["rmsd_mm"], b["rmsd_mm"], equal_nan=True)
    for dataset_key, folder in one.datasets.items():   # and the same files, byte for byte
        files = [r["files"] for r in read_manifest(folder)]
        assert files == [r["files"] for r in read_manifest(two.datasets[dataset_key])]
