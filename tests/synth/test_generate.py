"""The generation job and its CLI on the test_small scene (320x180, 8 spp)."""

import json
import shutil
import time

import pytest

from synth.cli import main
from synth.core.dataset import SAMPLE_FILES, read_manifest
from synth.scene_config import load_scene


def _hashes(root):
    return {r["id"]: r["files"] for r in read_manifest(root)}


@pytest.fixture(scope="module")
def full_run(tmp_path_factory):
    root = tmp_path_factory.mktemp("ds") / "full"
    assert main(["generate", "test_small", "--out", str(root), "--n", "2", "--seed", "5"]) == 0
    return root


def test_generate_writes_the_dataset_layout(full_run):
    info = json.loads((full_run / "dataset.json").read_text())
    assert info["seed"] == 5 and info["variant"] and info["versions"]["mitsuba"]
    assert info["scene"]["name"] == "test_small"
    records = read_manifest(full_run)
    assert [r["id"] for r in records] == ["000000", "000001"]
    for r in records:
        assert set(r["files"]) == set(SAMPLE_FILES) and r["tooth"] == 26
    scene = json.loads((full_run / "samples" / "000001" / "scene.json").read_text())
    assert scene["seeds"]["render"] > 0 and "T_cam_world" in scene["camera"]


def test_a_killed_run_resumed_equals_an_uninterrupted_one_byte_for_byte(full_run, tmp_path):
    from synth.generation import generate

    config = load_scene("test_small")
    root = tmp_path / "resumed"
    generate(config, root, n=2, seed=5, stop_after=1, scene_file="test_small")
    # what a kill mid-sample leaves: a partial folder (with the writer's stub record) and a torn
    # manifest line
    (root / "samples" / ".000001.partial").mkdir()
    (root / "samples" / ".000001.partial" / ".sample.json").write_text('{"id": "000001", "partial": true}')
    (root / "samples" / ".000001.partial" / "image.png").write_bytes(b"half")
    with open(root / "manifest.jsonl", "a") as f:
        f.write('{"id": "000001", "fil')
    result = generate(config, root, n=2, seed=5, resume=True, scene_file="test_small")
    assert (result.written, result.skipped) == (1, 1)
    # same scene and seed -> identical files (image.png included) on this machine and variant
    assert _hashes(root) == _hashes(full_run)
    assert main(["verify", str(root)]) == 0


def test_pipelined_generation_writes_the_same_bytes_as_the_serial_path(full_run, tmp_path):
    from synth.generation import generate

    root = tmp_path / "serial"
    result = generate(load_scene("test_small"), root, n=2, seed=5, scene_file="test_small",
                      pipeline=False)
    assert result.written == 2 and "sample_wait" not in result.timings[0]
    assert _hashes(root) == _hashes(full_run)  # full_run: the CLI's default, pipelined path


def test_thread_background_writes_the_same_bytes_and_a_bad_mode_is_refused(full_run, tmp_path):
    from synth.core.dataset import DatasetWriter
    from synth.generation import dataset_info, pipelined_samples
    from synth.render import RenderWorker

    config = load_scene("test_small").model_copy(update={"seed": 5})
    with pytest.raises(ValueError, match="background='gpu'.*'process' or 'thread'"):
        next(pipelined_samples(None, config, [0], background="gpu"))
    root = tmp_path / "thread"
    writer = DatasetWriter(root, dataset_info(config, seed=5, spp=None, scene_file="test_small",
                                              variant="llvm_ad_rgb"))
    for sid, files, record, timings in pipelined_samples(RenderWorker(config), config, [0, 1],
                                                         background="thread"):
        writer.write_sample(sid, files, record)
        assert timings["sample_wait"] >= 0
    assert _hashes(root) == _hashes(full_run)


def test_a_dead_background_sampler_falls_back_to_sampling_here(full_run, tmp_path, monkeypatch):
    import synth.generation as generate_module
    from synth.core.dataset import DatasetWriter
    from synth.generation import dataset_info, pipelined_samples
    from synth.render import RenderWorker

    class Dying(generate_module.BackgroundSampler):
        def __init__(self, config):
            super().__init__(config)
            self._process.kill()  # as if it had failed at start-up
            self._process.wait()

    monkeypatch.setattr(generate_module, "BackgroundSampler", Dying)
    config = load_scene("test_small").model_copy(update={"seed": 5})
    root = tmp_path / "fallback"
    writer = DatasetWriter(root, dataset_info(config, seed=5, spp=None, scene_file="test_small",
                                              variant="llvm_ad_rgb"))
    with pytest.warns(RuntimeWarning, match=r"exit code -9.*sampled in this process"):
        for sid, files, record, _ in pipelined_samples(RenderWorker(config), config, [0, 1]):
            writer.write_sample(sid, files, record)
    assert _hashes(root) == _hashes(full_run)


def test_background_sampler_runs_at_the_lowest_priority_and_passes_errors_on():
    import os

    from synth.generation import BackgroundSampler
    from synth.scene import sample_scene

    config = load_scene("test_small").model_copy(update={"seed": 5})
    with BackgroundSampler(config) as sampler:
        assert sampler.niceness() == 19
        sampler.submit(1)
        sample, seconds = sampler.result(1)
        assert seconds > 0 and sample.index == 1
        here = sample_scene(config, 1)
        assert (sample.tooth.vertices == here.tooth.vertices).all()
        assert sample.params == here.params
        sampler.submit(-1)  # an index sample_scene refuses: the same error, raised here
        with pytest.raises(Exception) as raised:
            sampler.result(-1)
        with pytest.raises(type(raised.value)):
            sample_scene(config, -1)
        sampler.submit(0)  # left pending: closing must not wait for it or hang
        t0 = time.perf_counter()
    # close waits 5 s for the child to see the closed socket, then kills it (a loaded machine may
    # not schedule a nice-19 child that soon): it must not wait for the pending sample
    assert sampler._process.poll() is not None and time.perf_counter() - t0 < 10
    assert os.nice(0) < 19  # this process keeps its priority


def test_verify_names_the_sample_with_a_changed_byte(full_run, tmp_path, capsys):
    root = tmp_path / "copy"
    shutil.copytree(full_run, root)
    image = root / "samples" / "000001" / "depth.exr"
    data = bytearray(image.read_bytes())
    data[len(data) // 2] ^= 1
    image.write_bytes(bytes(data))
    assert main(["verify", str(root)]) == 1
    out = capsys.readouterr().out
    assert "000001: depth.exr changed" in out and "000000" not in out


def test_generate_refuses_bad_input_with_status_2(tmp_path, capsys):
    assert main(["generate", "nonesuch", "--out", str(tmp_path / "x"), "--n", "1"]) == 2
    assert "built-in scenes" in capsys.readouterr().err
    bad = tmp_path / "bad.toml"
    bad.write_text('[tooth]\nmaterial = "chalk"\n')
    assert main(["generate", str(bad), "--out", str(tmp_path / "y"), "--n", "1"]) == 2
    assert "unknown material 'chalk'" in capsys.readouterr().err


def test_scenes_lists_the_builtin_scenes(capsys):
    assert main(["scenes"]) == 0
    assert "default" in capsys.readouterr().out
