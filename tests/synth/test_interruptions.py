"""A generate run killed (SIGKILL-like: no clean-up runs) at each point of writing a sample resumes to the
files of an uninterrupted run; SIGTERM and SIGINT stop it with a message and keep what was complete."""

import signal
import subprocess
import sys
import textwrap
import time

import pytest

from synth.cli import main
from synth.core.dataset import read_manifest, verify

# Runs generate in a fresh interpreter and ends it with os._exit(9) at one point of writing sample
# 000001: no finally block, no exception handler, no atexit runs, as with SIGKILL.
DRIVER = textwrap.dedent('''
    import os, sys
    from pathlib import Path
    from synth import render
    from synth.core import dataset
    from synth.generation import generate
    from synth.scene_config import SceneConfig

    point, scene_file, out = sys.argv[1:]
    config = SceneConfig.model_validate_json(Path(scene_file).read_text())
    die = lambda: os._exit(9)
    if point == "mid-render":
        real_render = render.RenderWorker.render
        calls = []
        def render_(self, sample, **kwargs):
            calls.append(1)
            if len(calls) == 2:
                die()
            return real_render(self, sample, **kwargs)
        render.RenderWorker.render = render_
    elif point == "mid-write":
        real_encode = dataset.encode
        def encode(name, value):
            if name == "depth.exr" and any(Path(out, "samples").glob(".000001.partial")):
                die()
            return real_encode(name, value)
        dataset.encode = encode
    elif point == "after-rename":
        real_replace = os.replace
        def replace(src, dst):
            real_replace(src, dst)
            if Path(dst).name == "000001":
                die()
        dataset.os.replace = replace
    elif point == "after-line":
        real_fsync = os.fsync
        def fsync(fd):
            real_fsync(fd)
            if len(dataset.read_manifest(out)) == 2:
                die()
        dataset.os.fsync = fsync
    elif point == "torn-line":
        real_append = dataset.DatasetWriter._append
        def append(self, record):
            if record["id"] == "000001":
                with open(Path(out, "manifest.jsonl"), "a") as handle:
                    handle.write('{"id": "000001", "seed": [3, 1], "fi')
                die()
            return real_append(self, record)
        dataset.DatasetWriter._append = append
    generate(config, out, n=3, seed=3, scene_file="tiny")
    sys.exit(0)
''')


def _records(root):
    return [{k: v for k, v in r.items() if k != "line_sha256"} for r in read_manifest(root)]


@pytest.mark.slow
@pytest.mark.parametrize("point", ["mid-render", "mid-write", "after-rename", "after-line", "torn-line"])
def test_a_run_killed_at_any_point_resumes_to_the_uninterrupted_files(tiny_dataset, tiny_scene, tmp_path, point):
    scene_file = tmp_path / "scene.json"
    scene_file.write_text(tiny_scene.model_dump_json())
    out = tmp_path / "ds"
    done = subprocess.run([sys.executable, "-c", DRIVER, point, str(scene_file), str(out)],
                          capture_output=True, text=True, timeout=300)
    assert done.returncode == 9, done.stderr[-2000:]
    from synth.generation import generate

    result = generate(tiny_scene, out, n=3, seed=3, resume=True, scene_file="tiny")
    # re-adopted where the folder was renamed into place, rendered again where it was not
    expected_written = {"mid-render": 2, "mid-write": 2, "after-rename": 1, "after-line": 1, "torn-line": 1}
    assert result.written == expected_written[point]
    assert _records(out) == _records(tiny_dataset)
    assert verify(out).ok
    assert sorted(p.name for p in (out / "samples").iterdir()) == ["000000", "000001", "000002"]


def _default_sigint() -> None:
    # a test run started in the background (`cmd &` in a script) ignores SIGINT, and a child that
    # inherits the ignore never sees Ctrl-C: give the command the terminal's default
    signal.signal(signal.SIGINT, signal.SIG_DFL)


@pytest.mark.slow
@pytest.mark.parametrize("sig, status, word", [(signal.SIGTERM, 143, "terminated"),
                                              (signal.SIGINT, 130, "interrupted")])
def test_sigterm_and_sigint_stop_generate_with_a_message_and_keep_complete_samples(tiny_scene, tmp_path,
                                                                                  sig, status, word):
    scene_file = tmp_path / "scene.json"
    scene_file.write_text(tiny_scene.model_dump_json())
    out = tmp_path / "ds"
    # the command line itself (its signal handling is under test), reading the tiny scene
    driver = ("import sys; from pathlib import Path; import synth.render_commands as rc; "
              "from synth.cli import main; from synth.scene_config import SceneConfig; "
              "config = SceneConfig.model_validate_json(Path(sys.argv[1]).read_text()); "
              "rc.load_scene = lambda name: config; sys.exit(main(sys.argv[2:]))")
    process = subprocess.Popen([sys.executable, "-c", driver, str(scene_file), "generate", "tiny", "--out",
                                str(out), "--n", "40"], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                               text=True, preexec_fn=_default_sigint)
    manifest = out / "manifest.jsonl"
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and not (manifest.exists() and manifest.read_bytes().endswith(b"\n")):
        time.sleep(0.05)
    process.send_signal(sig)
    _, err = process.communicate(timeout=120)
    assert process.returncode == status, err[-2000:]
    assert f"toothbench generate: {word}" in err and "Traceback" not in err
    assert not list((out / "samples").glob(".*.partial"))  # the sample being written was removed
    complete = sorted(p.name for p in (out / "samples").iterdir())
    assert 1 <= len(read_manifest(out)) <= len(complete) < 40
    # a signal between a rename and its manifest line leaves that sample unrecorded: resume
    # re-adopts it without rendering
    from synth.generation import generate

    result = generate(tiny_scene, out, n=len(complete), resume=True, scene_file="tiny")
    assert result.written == 0
    assert [r["id"] for r in read_manifest(out)] == complete
    assert verify(out).ok
    assert main(["verify", str(out)]) == 0
