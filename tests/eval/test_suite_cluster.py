"""`suite --scheduler`: a suite on a dask.distributed LocalCluster equals the local run; what is refused."""

from __future__ import annotations

import types

import pandas as pd
import pytest

from eval import suite as suite_module
from eval.suite import _dask_case, _failed_record, run_suite
from eval.suite_cluster import CaseTasks, _sees_run, check_workers_share
from eval.suite_config import expand_cases, suite_from_dict
from eval.suite_results import METRIC_COLUMNS, read_cases
from synth.core.dataset import read_manifest
from synth.core.errors import InputError

from .conftest import DATA, oracle_suite


def _tiny(counter, **extra):
    """The oracle suite (a ground-truth command and a failing one) on 128x72, 2-spp renders."""
    return suite_from_dict({**oracle_suite(counter), "name": "cluster", "scale": 0.1, "spp": 2, **extra})


def _comparable(table: pd.DataFrame, run) -> pd.DataFrame:
    keep = [c for c in table.columns if not c.endswith("_s")]  # timings differ; all else must not
    out = table[keep].copy()
    out["error"] = out["error"].str.replace(str(run), "RUN", regex=False)
    return out.reset_index(drop=True)


def _hashes(root):
    return {r["id"]: r["files"] for r in read_manifest(root)}


@pytest.mark.slow
def test_a_suite_on_a_local_cluster_equals_the_local_run_and_resumes_after_an_interruption(tmp_path):
    distributed = pytest.importorskip("distributed", reason="dask[distributed] is not installed")
    suite = _tiny(tmp_path / "calls.txt")
    local = run_suite(suite, tmp_path / "local", base=DATA, report=False, progress=False)
    finished = []

    def interrupt(record):
        finished.append(record["case"])
        raise KeyboardInterrupt  # Ctrl-C after the first case

    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                                  dashboard_address=None) as cluster:
        with pytest.raises(KeyboardInterrupt):
            run_suite(suite, tmp_path / "dask", base=DATA, scheduler=cluster.scheduler_address,
                      report=False, progress=False, on_case=interrupt)
        assert list(read_cases(tmp_path / "dask")) == finished  # the log keeps what was finished
        result = run_suite(suite, tmp_path / "dask", base=DATA, scheduler=cluster.scheduler_address,
                           resume=True, report=False, progress=False)
    assert (result.n_run, result.n_skipped) == (3, 1)
    for name in ("results.csv", "results.parquet", "summary.json", "suite.json"):
        assert (tmp_path / "dask" / name).is_file(), name
    # the same cases with the same results: metrics equal, the same failures
    assert set(read_cases(tmp_path / "dask")) == set(read_cases(tmp_path / "local")) == \
        {c.id for c in expand_cases(suite)}
    pd.testing.assert_frame_equal(_comparable(result.table, tmp_path / "dask"),
                                  _comparable(local.table, tmp_path / "local"))
    assert set(METRIC_COLUMNS) <= set(result.table.columns)
    assert (result.table["status"] == ["ok", "error", "ok", "error"]).all()
    # the dataset the client wrote from the workers' renders is the local one, byte for byte
    (key, folder), = result.datasets.items()
    assert _hashes(folder) == _hashes(local.datasets[key])


def test_the_cluster_refuses_workers_and_an_unreachable_scheduler_writing_nothing(tmp_path, monkeypatch):
    pytest.importorskip("distributed", reason="dask[distributed] is not installed")
    from synth import generation as generate_module

    monkeypatch.setattr(generate_module, "_CONNECT_TIMEOUT", "1s")
    suite = _tiny(tmp_path / "calls.txt")
    with pytest.raises(InputError, match=r"--workers 2 with --scheduler tcp://127.0.0.1:1: .*drop --workers"):
        run_suite(suite, tmp_path / "run", base=DATA, workers=2, scheduler="tcp://127.0.0.1:1",
                  progress=False)
    with pytest.raises(InputError, match=r"--scheduler tcp://127.0.0.1:1: could not connect to a dask "
                                         r"scheduler.*dask worker tcp://127.0.0.1:1 --nthreads 1"):
        run_suite(suite, tmp_path / "run", base=DATA, scheduler="tcp://127.0.0.1:1", progress=False)
    assert not (tmp_path / "run").exists()


class _ElsewhereClient:
    """A client whose one worker sees another file system: the run folder is not there."""

    def scheduler_info(self):
        return {"address": "tcp://10.0.0.1:8786", "workers": {"tcp://10.0.0.2:40000": {}}}

    def run(self, function, run, digest, base):
        return {"tcp://10.0.0.2:40000": function(run.replace("/", "/elsewhere/", 1), digest, base)}

    def close(self):
        pass


def test_a_worker_that_cannot_see_the_run_folder_stops_the_suite_before_a_case(tmp_path, monkeypatch):
    monkeypatch.setattr(suite_module, "connect_scheduler", lambda address: _ElsewhereClient())
    suite = _tiny(tmp_path / "calls.txt")
    with pytest.raises(InputError, match=r"dask worker tcp://10.0.0.2:40000: it cannot see the run folder "
                                         r"/elsewhere/.*run; the workers .* same paths"):
        run_suite(suite, tmp_path / "run", base=DATA, scheduler="tcp://10.0.0.1:8786", progress=False)
    assert not (tmp_path / "run").exists()  # the run folder it had created is removed again
    assert not (tmp_path / "calls.txt").exists()


def test_what_a_worker_checks_in_the_run_folder(tmp_path):
    run = tmp_path / "run"
    run.mkdir()
    assert "cannot read" in _sees_run(str(run), "0" * 64, str(tmp_path))
    (run / "suite.json").write_text("{}")
    assert "not the one this client wrote" in _sees_run(str(run), "0" * 64, str(tmp_path))
    import hashlib

    digest = hashlib.sha256(b"{}").hexdigest()
    assert "cannot see the suite's folder" in _sees_run(str(run), digest, str(tmp_path / "nowhere"))
    assert _sees_run(str(run), digest, str(tmp_path)) is None


def test_a_case_whose_sample_the_worker_cannot_see_raises_naming_it(tmp_path):
    suite = _tiny(tmp_path / "calls.txt")
    case = expand_cases(suite)[0]
    with pytest.raises(InputError, match=r"dask worker .* cannot see the sample folder .*nowhere.*000000, "
                                         r"which the client sees complete"):
        _dask_case(case, str(DATA), str(tmp_path / "nowhere" / "000000"), str(tmp_path / "case"),
                   suite.metrics, str(tmp_path))


class _KilledFuture:
    """A finished dask future whose worker died (`result` raises KilledWorker)."""

    def __init__(self, address: str):
        self.address = address

    def done(self):
        return True

    def result(self):
        from distributed.scheduler import KilledWorker

        raise KilledWorker("case-x", types.SimpleNamespace(address=self.address), 3)

    def release(self):
        pass


def test_a_worker_that_died_running_a_case_makes_it_an_error_case(tmp_path):
    pytest.importorskip("distributed", reason="dask[distributed] is not installed")
    client = types.SimpleNamespace(submit=lambda *args, **kwargs: _KilledFuture("tcp://10.0.0.2:40000"),
                                   cancel=lambda futures: None)
    case = expand_cases(_tiny(tmp_path / "calls.txt"))[0]
    records = []
    tasks = CaseTasks(client, finish=records.append,
                      failed=lambda c, error: _failed_record(c, tmp_path / "s" / c.sample_id, tmp_path, error))
    tasks.submit(case, print)
    tasks.collect()
    (record,) = records
    assert record["case"] == case.id and record["status"] == "error"
    assert "the dask worker running it died" in record["error"] and "tcp://10.0.0.2:40000" in record["error"]
    assert record["sample_dir"] == "s/000000" and record["metrics"] == {}


def test_check_workers_share_names_the_worker(tmp_path):
    run = tmp_path / "run"
    run.mkdir()
    (run / "suite.json").write_text("{}")
    with pytest.raises(InputError, match=r"dask worker tcp://10.0.0.2:40000: it cannot see the run folder"):
        check_workers_share(_ElsewhereClient(), run, tmp_path, progress=False)


def test_without_dask_distributed_the_scheduler_names_the_extra(monkeypatch):
    import sys

    from synth.generation import connect_scheduler

    monkeypatch.setitem(sys.modules, "distributed", None)  # as if it were not installed
    with pytest.raises(ImportError, match=r"--scheduler needs dask.distributed: pip install 'toothbench\[cluster\]'"):
        connect_scheduler("tcp://127.0.0.1:1")


def test_a_dead_worker_fails_every_case_of_its_group(tmp_path):
    pytest.importorskip("distributed", reason="dask[distributed] is not installed")

    class Finished(_KilledFuture):
        def __init__(self, records):
            self.records = records

        def result(self):
            return self.records

    cases = expand_cases(_tiny(tmp_path / "calls.txt"))
    done = [{"case": c.id, "status": "ok"} for c in cases[2:]]
    futures = iter([_KilledFuture("tcp://10.0.0.3:40000"), Finished(done)])
    client = types.SimpleNamespace(submit=lambda *args, **kwargs: next(futures),
                                   cancel=lambda futures: None)
    records = []

    def failed(c, error):
        return _failed_record(c, tmp_path / "s" / c.sample_id, tmp_path, error)

    tasks = CaseTasks(client, finish=records.append, failed=failed)
    tasks.submit_group(cases[:2], print)
    tasks.submit_group(cases[2:], print)
    tasks.collect(wait=False)
    assert [r["case"] for r in records] == [c.id for c in cases]
    assert all(r["status"] == "error" and "tcp://10.0.0.3:40000" in r["error"] for r in records[:2])
    assert records[2:] == done


def test_the_cluster_path_sends_a_samples_cases_in_one_task(tmp_path, monkeypatch):
    # _cluster_cases groups the cases by sample (_by_sample over the cluster's threads)
    submitted = []

    class Tasks:
        def __init__(self, client, *, finish, failed):
            pass

        def submit_group(self, cases, task, jobs):
            assert task is suite_module._dask_cases and len(jobs) == len(cases)
            submitted.append([c.id for c in cases])

        def collect(self, *, wait=False):
            pass

        def cancel(self):
            pass

    monkeypatch.setattr(suite_module, "CaseTasks", Tasks)
    suite = _tiny(tmp_path / "calls.txt")
    cases = expand_cases(suite)
    datasets = {key: tmp_path / "data" for key in {c.dataset_key for c in cases}}
    client = types.SimpleNamespace(nthreads=lambda: {"tcp://a": 1, "tcp://b": 1})
    suite_module._cluster_cases(client, suite, cases, datasets, None, run=tmp_path / "run",
                                base=DATA, finish=lambda r: None, progress=False)
    by_sample = {}
    for c in cases:
        by_sample.setdefault(c.sample_id, []).append(c.id)
    limit = -(-len(cases) // 4)
    assert sorted(sum(submitted, [])) == sorted(c.id for c in cases)
    for group in submitted:        # one sample per task, at most ceil(n / 2 threads) cases
        samples = {next(c.sample_id for c in cases if c.id == i) for i in group}
        assert len(samples) == 1 and len(group) <= limit
    assert len(submitted) >= min(len(by_sample), 2)
