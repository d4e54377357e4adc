import numpy as np
import pandas as pd
import pytest

from eval.compare import Tolerance, compare_runs, load_tolerances, paired_se, read_results
from synth.cli import main
from synth.core.errors import InputError


def _table(n=20, seed=0, rmsd_shift=0.0, rmsd_noise=0.0, dsc_shift=0.0):
    rng = np.random.default_rng(seed)
    base = rng.uniform(0.3, 0.6, n)
    return pd.DataFrame({
        "tooth": 26, "individual": np.arange(n), "view": np.where(np.arange(n) % 2, "view1", "view2"),
        "method": "proposed",
        "rmsd_mm": base + rmsd_shift + rmsd_noise * np.random.default_rng(seed + 1).normal(size=n),
        "dsc": 0.4 + dsc_shift + 0.0 * base, "hd_mm": 2.5 + 0 * base, "reconstruct_s": rng.uniform(1, 2, n),
    })


def _verdicts(result):
    return {m.metric: m.regressed for m in result.metrics}


def test_identical_runs_do_not_regress_and_timings_do_not_pair():
    result = compare_runs(_table(), _table())
    assert result.key_columns == ["individual", "method", "tooth", "view"]
    assert not result.regressed and set(_verdicts(result)) == {"rmsd_mm", "dsc", "hd_mm"}


def test_a_consistent_worsening_beyond_tolerance_regresses():
    result = compare_runs(_table(), _table(rmsd_shift=0.05))
    assert _verdicts(result)["rmsd_mm"] is True and result.regressed
    change = next(m for m in result.metrics if m.metric == "rmsd_mm")
    assert change.worse == pytest.approx(0.05) and change.n_pairs == 20


def test_lower_dsc_is_worse_and_higher_is_not():
    assert _verdicts(compare_runs(_table(), _table(dsc_shift=-0.05)))["dsc"] is True
    assert not compare_runs(_table(), _table(dsc_shift=+0.05)).regressed


def test_a_change_inside_the_paired_noise_is_not_a_regression():
    # mean change 0.02 (over both tolerances) but per-case noise 0.2: SE ~ 0.045
    noisy = _table(rmsd_shift=0.02, rmsd_noise=0.2, seed=0)
    result = compare_runs(_table(), noisy)
    change = next(m for m in result.metrics if m.metric == "rmsd_mm")
    assert change.se > change.worse / 2
    assert change.regressed is False


def test_a_change_below_the_absolute_tolerance_is_not_a_regression():
    assert not compare_runs(_table(), _table(rmsd_shift=0.005)).regressed
    assert compare_runs(_table(), _table(rmsd_shift=0.005),
                        tolerances={"rmsd_mm": Tolerance(abs=0.001, rel=0.001)}).regressed


def test_new_and_missing_cases_are_reported_and_new_failures_regress():
    base, new = _table(), _table()
    new = pd.concat([new.iloc[1:], new.iloc[[0]].assign(individual=99)])
    result = compare_runs(base, new)
    assert result.missing_cases == [{"individual": "0", "method": "proposed", "tooth": "26", "view": "view2"}]
    assert [c["individual"] for c in result.new_cases] == ["99"]
    assert result.regressed and result.problems == [
        "1 of the baseline's 20 cases are missing from the new run, e.g. individual=0, method=proposed, "
        "tooth=26, view=view2 (pass --allow-missing if that is intended)"]
    assert not compare_runs(base, new, allow_missing=True).regressed
    failing = _table().assign(status="ok")
    failing.loc[3, "status"] = "error"
    result = compare_runs(_table().assign(status="ok"), failing)
    assert result.regressed and [c["individual"] for c in result.newly_failing] == ["3"]


def test_duplicate_cases_are_an_error():
    doubled = pd.concat([_table(), _table().iloc[[0]]])
    with pytest.raises(InputError, match="several rows for one case"):
        compare_runs(_table(), doubled)


def test_tolerance_files_are_validated(tmp_path):
    good = tmp_path / "tol.toml"
    good.write_text("noise_k = 3.0\n[metrics.rmsd_mm]\nabs = 0.02\nrel = 0.1\n")
    tolerances, k = load_tolerances(good)
    assert k == 3.0 and tolerances["rmsd_mm"] == Tolerance(abs=0.02, rel=0.1)
    assert tolerances["dsc"].abs == 0.01  # the default stays
    for text, message in [("[metrics.rmsd]\nabs = 1\nrel = 1\n", "unknown metric"),
                          ("[metrics.rmsd_mm]\nabs = -1\nrel = 0\n", "metrics.rmsd_mm.abs"),
                          ("noise = 1\n", "noise"), ("[[", "not valid TOML")]:
        good.write_text(text)
        with pytest.raises(InputError, match=message):
            load_tolerances(good)


def test_cli_exit_codes_and_parquet_runs(tmp_path, capsys):
    (tmp_path / "base").mkdir()
    (tmp_path / "new").mkdir()
    _table().to_parquet(tmp_path / "base" / "results.parquet")
    _table().to_csv(tmp_path / "new" / "results.csv", index=False)
    assert main(["compare", str(tmp_path / "base"), str(tmp_path / "new")]) == 0
    assert "no regression" in capsys.readouterr().out
    _table(rmsd_shift=0.1).to_csv(tmp_path / "new" / "results.csv", index=False)
    assert main(["compare", str(tmp_path / "base"), str(tmp_path / "new")]) == 1
    assert "REGRESSED" in capsys.readouterr().out
    assert main(["compare", str(tmp_path / "base"), str(tmp_path / "nothing")]) == 2
    assert "holds no results" in capsys.readouterr().err


def test_read_results_refuses_tables_without_metrics(tmp_path):
    pd.DataFrame({"a": [1]}).to_csv(tmp_path / "results.csv", index=False)
    with pytest.raises(InputError, match="no metric column"):
        read_results(tmp_path)


def _run_folder(folder, table, suite="nightly"):
    folder.mkdir()
    table.to_csv(folder / "results.csv", index=False)
    (folder / "summary.json").write_text(f'{{"suite": "{suite}"}}')
    return folder


@pytest.mark.parametrize("make_new, message", [
    (lambda t: t.iloc[:0], "FAIL: the new run has no case (the baseline has 20); it produced nothing"),
    (lambda t: t.assign(method="other"), "FAIL: no case of the new run pairs with the baseline"),
    (lambda t: t.assign(rmsd_mm=np.nan), "FAIL: rmsd_mm: NaN or infinite in 20 case(s) of the new run"),
    (lambda t: t.assign(rmsd_mm=np.where(np.arange(len(t)) < 3, np.nan, t["rmsd_mm"])),
     "FAIL: rmsd_mm: NaN or infinite in 3 case(s) of the new run that were finite in the baseline, e.g. "
     "individual=0, method=proposed, tooth=26, view=view2"),
    (lambda t: t.drop(columns=["hd_mm"]), "FAIL: hd_mm: the baseline has it, the new run has no such column"),
    (lambda t: t.iloc[:15], "FAIL: 5 of the baseline's 20 cases are missing from the new run"),
])
def test_compare_fails_loudly_on_a_run_that_could_hide_a_failure(tmp_path, capsys, make_new, message):
    base = _run_folder(tmp_path / "base", _table())
    new = _run_folder(tmp_path / "new", make_new(_table()))
    assert main(["compare", str(base), str(new)]) == 1
    out = capsys.readouterr().out
    assert message in out and "REGRESSION" in out


def test_compare_fails_on_runs_of_different_suites_and_passes_a_self_compare(tmp_path, capsys):
    base = _run_folder(tmp_path / "base", _table())
    assert main(["compare", str(base), str(_run_folder(tmp_path / "same", _table()))]) == 0
    assert main(["compare", str(base), str(_run_folder(tmp_path / "other", _table(), suite="smoke"))]) == 1
    assert "FAIL: the runs are of different suites: baseline 'nightly', new 'smoke'" in capsys.readouterr().out


def test_the_committed_nightly_baseline_passes_against_itself(capsys):
    from pathlib import Path

    baseline = Path(__file__).resolve().parents[2] / "scenes" / "suites" / "baselines" / "nightly"
    assert main(["compare", str(baseline), str(baseline), "--tolerances", str(baseline / "tolerances.toml")]) == 0
    assert "FAIL" not in capsys.readouterr().out


def test_paired_se_is_the_cluster_robust_one_and_the_plain_one_without_shared_samples():
    rng = np.random.default_rng(3)
    worse = rng.normal(size=12)
    plain = worse.std(ddof=1) / np.sqrt(12)
    assert paired_se(worse) == pytest.approx(plain)
    assert paired_se(worse, np.arange(12)) == pytest.approx(plain)  # one case per sample
    # an independent computation: G/(G-1) * sum over clusters of (sum of centred changes)^2, / n^2
    clusters = np.repeat(np.arange(4), 3)
    centred = worse - worse.mean()
    expected = np.sqrt(4 / 3 * sum(centred[clusters == g].sum() ** 2 for g in range(4))) / 12
    assert paired_se(worse, clusters) == pytest.approx(expected)
    # three cases per sample moving together: three times the cases, but no more information
    shared = np.repeat(rng.normal(size=6), 3)
    assert paired_se(shared, np.repeat(np.arange(6), 3)) == pytest.approx(
        shared[::3].std(ddof=1) / np.sqrt(6) * np.sqrt(5 / 6 * 6 / 5), rel=0.05)
    assert paired_se(worse[:1]) == 0.0


def test_methods_sharing_an_image_do_not_count_as_independent_evidence():
    # 6 images x 3 methods; each image's change moves all three methods alike
    rng = np.random.default_rng(5)
    rows = [{"tooth": 26, "view": 1, "seed": 0, "individual": i, "method": m, "rmsd_mm": 0.4, "dsc": 0.7}
            for i in range(6) for m in ("a", "b", "c")]
    base = pd.DataFrame(rows)
    image_change = np.repeat(0.02 + 0.03 * rng.normal(size=6), 3)
    new = base.assign(rmsd_mm=base["rmsd_mm"] + image_change)
    change = next(m for m in compare_runs(base, new).metrics if m.metric == "rmsd_mm")
    naive = image_change.std(ddof=1) / np.sqrt(18)
    assert change.se > 1.5 * naive  # about sqrt(3) x: 6 samples of evidence, not 18
    assert change.se == pytest.approx(paired_se(image_change, np.repeat(np.arange(6), 3)))


def test_runs_from_different_cpus_get_a_note_not_a_failure(tmp_path, capsys):
    import json

    base = _run_folder(tmp_path / "base", _table())
    new = _run_folder(tmp_path / "new", _table())
    for folder, cpu in ((base, "CPU A [avx avx2 avx512f]"), (new, "CPU B [avx avx2]")):
        (folder / "summary.json").write_text(json.dumps(
            {"suite": "nightly", "produced_by": {"machine": cpu, "mitsuba": "3.9.1"}}))
    assert main(["compare", str(base), str(new)]) == 0
    out = capsys.readouterr().out
    assert "note: the runs differ in machine: baseline 'CPU A [avx avx2 avx512f]', new 'CPU B [avx avx2]'" in out
    assert "mitsuba" not in out and "FAIL" not in out
    same = compare_runs(read_results(base), read_results(base))
    assert same.notes == []


def test_run_versions_name_the_cpu_and_its_vector_flags():
    from eval.suite import machine_description, run_versions

    text = machine_description()
    assert text.endswith("]") and "[" in text
    assert run_versions()["machine"] == text
