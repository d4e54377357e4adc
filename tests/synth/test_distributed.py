"""`generate` on a dask.distributed LocalCluster and with --workers 2: the same files as a local run."""

import pytest

from synth.core.dataset import read_manifest
from synth.scene_config import load_scene


def _hashes(root):
    return {r["id"]: r["files"] for r in read_manifest(root)}


@pytest.fixture(scope="module")
def local_run(tmp_path_factory):
    from synth.generation import generate

    root = tmp_path_factory.mktemp("local") / "ds"
    generate(load_scene("test_small"), root, n=2, seed=3, scene_file="test_small")
    return root


@pytest.mark.slow
def test_dask_cluster_writes_the_same_files_as_a_local_run(local_run, tmp_path):
    distributed = pytest.importorskip("distributed", reason="dask[distributed] is not installed")
    from synth.generation import generate

    with distributed.LocalCluster(n_workers=1, threads_per_worker=1, processes=True,
                                  dashboard_address=None) as cluster:
        root = tmp_path / "dask"
        result = generate(load_scene("test_small"), root, n=2, seed=3, scene_file="test_small",
                          scheduler=cluster.scheduler_address)
    assert result.written == 2
    assert _hashes(root) == _hashes(local_run)
    assert [r["id"] for r in read_manifest(root)] == ["000000", "000001"]


@pytest.mark.slow
def test_two_worker_processes_write_the_same_files_as_a_local_run(local_run, tmp_path):
    from synth.generation import generate

    root = tmp_path / "two"
    generate(load_scene("test_small"), root, n=2, seed=3, scene_file="test_small", workers=2)
    assert _hashes(root) == _hashes(local_run)


def test_scheduler_refuses_workers_and_an_unreachable_address(tmp_path, monkeypatch):
    pytest.importorskip("distributed", reason="dask[distributed] is not installed")
    from synth import generation as generate_module
    from synth.core.errors import InputError
    from synth.generation import generate

    monkeypatch.setattr(generate_module, "_CONNECT_TIMEOUT", "1s")
    config = load_scene("test_small")
    with pytest.raises(InputError, match="drop --workers"):
        generate(config, tmp_path / "a", n=1, workers=2, scheduler="tcp://127.0.0.1:1")
    with pytest.raises(InputError, match="could not connect to a dask scheduler"):
        list(generate(config, tmp_path / "b", n=1, scheduler="tcp://127.0.0.1:1").timings)
