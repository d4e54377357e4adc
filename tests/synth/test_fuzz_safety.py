"""Fuzzing the inputs a careless or hostile user controls: scene and suite files, and dataset trees.

The property everywhere: a command ends with exit 0 and a valid result, or with exit 1/2 and one
message; never a traceback, never a write outside its folder, never a deleted file it did not write.
"""

from __future__ import annotations

import copy
import hashlib
import json
import os
import shutil
import tempfile
import tomllib
from pathlib import Path

import pytest
from hypothesis import HealthCheck, assume, event, given, settings
from hypothesis import strategies as st

from synth.cli import main
from synth.core.errors import InputError

REPO = Path(__file__).resolve().parents[2]
NASTY = st.one_of(
    st.sampled_from([float("nan"), float("inf"), -float("inf"), -1, 0, 1, 2 ** 63, 1e300, -1e-300, True,
                     "", "../../../escaped", "/etc/passwd", "x" * 300, "26", [], [1], [1, 2, 3], {},
                     {"uniform": [1.0, 0.0]}, {"normal": [0.0, -1.0]}, {"normal": [0.0, 1.0], "clip": [1, -1]},
                     {"choice": []}, {"uniform": [0, float("nan")]}, {"bogus": 1}]),
    st.floats(allow_nan=True, allow_infinity=True), st.integers(-10, 10 ** 6), st.text(max_size=12))


def _leaves(data, path=()):
    """Every (path, value) of a nested dict/list."""
    if isinstance(data, dict):
        yield path, data
        for key, value in data.items():
            yield from _leaves(value, (*path, key))
    elif isinstance(data, list):
        yield path, data
        for i, value in enumerate(data):
            yield from _leaves(value, (*path, i))
    else:
        yield path, data


def _mutate(data, draw):
    """One random change: a value replaced by a nasty one, a key removed, or an unknown key added."""
    data = copy.deepcopy(data)
    paths = [p for p, _ in _leaves(data) if p]
    path = draw(st.sampled_from(paths))
    parent = data
    for part in path[:-1]:
        parent = parent[part]
    action = draw(st.sampled_from(["replace", "replace", "remove", "add"]))
    if action == "replace":
        parent[path[-1]] = draw(NASTY)
    elif action == "remove" and isinstance(parent, dict):
        del parent[path[-1]]
    elif isinstance(parent, dict):
        parent[draw(st.sampled_from(["bogus", "../x", "name", "seed"]))] = draw(NASTY)
    return data


SCENE = tomllib.loads((REPO / "scenes" / "test_small.toml").read_text())
SUITE = tomllib.loads((REPO / "scenes" / "suites" / "smoke.toml").read_text())


@settings(max_examples=150, deadline=None)
@given(st.data())
def test_fuzzed_scenes_validate_or_fail_with_one_input_error(data):
    from synth.core.paths import is_safe_name
    from synth.scene import check_scene_files
    from synth.scene_config import scene_from_dict

    scene = SCENE
    for _ in range(data.draw(st.integers(1, 3))):
        scene = _mutate(scene, data.draw)
    try:
        config = scene_from_dict(scene, source="fuzzed scene", base=REPO / "scenes")
    except InputError as error:
        assert str(error).startswith("fuzzed scene: ") and "\n" not in str(error)
        return
    assert is_safe_name(config.name)
    try:
        check_scene_files(config)
    except InputError:
        pass


@settings(max_examples=150, deadline=None)
@given(st.data())
def test_fuzzed_scene_files_are_read_or_refused_with_one_line(data):
    from synth.scene_config import load_scene

    text = bytearray((REPO / "scenes" / "test_small.toml").read_bytes())
    for _ in range(data.draw(st.integers(1, 4))):
        at = data.draw(st.integers(0, len(text) - 1))
        kind = data.draw(st.sampled_from(["flip", "cut", "insert"]))
        if kind == "flip":
            text[at] ^= data.draw(st.integers(1, 255))
        elif kind == "cut":
            del text[at:at + data.draw(st.integers(1, 40))]
        else:
            text[at:at] = data.draw(st.sampled_from([b" = nan", b"\n[tooth]\n", b'"../../x"', b"\x00", b"{",
                                                     b"inf", b"\nname = '/abs'\n"]))
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "scene.toml"
        path.write_bytes(bytes(text))
        try:
            load_scene(path)
        except InputError as error:
            assert "\n" not in str(error).strip()


@settings(max_examples=120, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.data())
def test_fuzzed_suites_are_checked_before_any_work_and_stay_inside_their_folders(data):
    from eval.suite import check_suite
    from eval.suite_config import suite_from_dict

    suite = SUITE
    for _ in range(data.draw(st.integers(1, 3))):
        suite = _mutate(suite, data.draw)
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        try:
            config = suite_from_dict(suite, source="fuzzed suite")
            methods, cases, root = check_suite(config, tmp / "run", base=REPO / "scenes" / "suites",
                                               data_dir=tmp / "data")
        except InputError as error:
            assert "\n" not in str(error).strip()
            return
        assert root == tmp / "data" and len(cases) <= config.max_cases
        assert not list(tmp.iterdir())  # checking wrote nothing


# -- dataset trees --------------------------------------------------------------------------------

def _snapshot(root: Path) -> dict[str, str]:
    out = {}
    for dirpath, dirnames, filenames in os.walk(root):
        for name in filenames + [d for d in dirnames if os.path.islink(os.path.join(dirpath, d))]:
            path = Path(dirpath) / name
            key = str(path.relative_to(root))
            out[key] = "link:" + os.readlink(path) if path.is_symlink() else \
                hashlib.sha256(path.read_bytes()).hexdigest()
    return out


def _entries(root: Path) -> list[Path]:
    return sorted(p for p in root.rglob("*") if not p.is_symlink())


def _apply(draw, root: Path, outside: Path, foreign: dict[Path, bytes]) -> None:
    """One random corruption of the dataset at `root`, which always changes something."""
    files = [p for p in _entries(root) if p.is_file()]
    folders = [root, *[p for p in _entries(root) if p.is_dir()]]
    kind = draw(st.sampled_from(["flip", "flip", "truncate", "delete", "add", "folder", "symlink", "lines",
                                 "rename"]))
    if kind in ("flip", "truncate", "delete", "folder", "symlink") and not files:
        kind = "add"
    if kind == "flip":
        path = draw(st.sampled_from(files))
        data = bytearray(path.read_bytes())
        if not data:
            path.write_bytes(b"x")
            return
        data[draw(st.integers(0, len(data) - 1))] ^= 0x40
        path.write_bytes(bytes(data))
    elif kind == "truncate":
        path = draw(st.sampled_from(files))
        size = path.stat().st_size
        with open(path, "r+b") as handle:
            handle.truncate(draw(st.integers(0, max(size - 1, 0))))
        if size == 0:
            path.unlink()
    elif kind == "delete":
        draw(st.sampled_from(files)).unlink()
    elif kind == "add":
        folder = draw(st.sampled_from(folders))
        name = draw(st.sampled_from(["NOTES.txt", "labels.csv", "000007", ".hidden", "extra.png", "x.tmp",
                                     ".000005.partial"]))
        path = folder / name
        if not path.exists():
            content = f"a user's file in {folder.name}".encode()
            path.write_bytes(content)
            foreign[path] = content
        else:
            _apply(draw, root, outside, foreign)
    elif kind == "folder":
        path = draw(st.sampled_from(files))
        path.unlink()
        path.mkdir()
    elif kind == "symlink":
        path = draw(st.sampled_from([*files, *folders[1:]]))
        copy_ = outside / f"copy{len(list(outside.iterdir()))}"
        (shutil.copytree if path.is_dir() else shutil.copy2)(path, copy_)
        shutil.rmtree(path) if path.is_dir() else path.unlink()
        path.symlink_to(copy_)
    elif kind == "lines":
        manifest = root / "manifest.jsonl"
        if not manifest.is_file() or manifest.is_symlink():
            return _apply(draw, root, outside, foreign)
        lines = manifest.read_bytes().splitlines(keepends=True)
        how = draw(st.sampled_from(["swap", "drop", "drop-last", "drop-last-damaged", "empty", "duplicate"]))
        if how == "swap" and len(lines) >= 2 and lines[0] != lines[-1]:
            lines[0], lines[-1] = lines[-1], lines[0]
        elif how == "drop" and lines:
            del lines[draw(st.integers(0, len(lines) - 1))]
        elif how == "drop-last" and lines:  # what an interruption leaves: the chain still holds
            lines.pop()
        elif how == "drop-last-damaged" and lines:  # ... and the unrecorded sample damaged: rendered again
            image = root / "samples" / json.loads(lines.pop())["id"] / "image.png"
            if image.is_file() and not image.is_symlink():
                image.write_bytes(image.read_bytes()[:100])
        elif how == "empty" and lines:  # a full disk
            lines = []
        else:
            lines.append(lines[0] if lines else b"{}\n")
        manifest.write_bytes(b"".join(lines))
    else:
        samples = [p for p in folders if p.parent.name == "samples"]
        if not samples:
            return _apply(draw, root, outside, foreign)
        source = draw(st.sampled_from(samples))
        target = source.with_name(draw(st.sampled_from(["000009", "renamed", ".000001.partial"])))
        if target.exists():
            return _apply(draw, root, outside, foreign)
        source.rename(target)


@pytest.mark.slow
@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture,
                                                                  HealthCheck.too_slow])
@given(data=st.data())
def test_fuzzed_dataset_trees_never_pass_verify_and_resume_never_harms_them(data, tiny_dataset, tiny_scene,
                                                                          monkeypatch, capsys):
    import synth.render_commands

    monkeypatch.setattr(synth.render_commands, "load_scene", lambda name: tiny_scene)
    with tempfile.TemporaryDirectory() as tmp:
        box = Path(tmp)
        root, outside = box / "ds", box / "outside"
        shutil.copytree(tiny_dataset, root)
        outside.mkdir()
        (outside / "precious.txt").write_text("not the dataset's")
        foreign: dict[Path, bytes] = {}
        original = _snapshot(root)
        for _ in range(data.draw(st.integers(1, 3))):
            _apply(data.draw, root, outside, foreign)
        assume(_snapshot(root) != original)  # two changes can undo each other (the same byte flipped twice)
        # the user's files as they are now (a later change may have hit one of them)
        foreign = {p: p.read_bytes() for p in foreign if p.is_file() and not p.is_symlink()}
        outside_before = _snapshot(outside)

        status = main(["verify", str(root)])
        captured = capsys.readouterr()
        assert status in (1, 2), captured.out  # verify misses nothing: every corruption changes something
        assert "Traceback" not in captured.out + captured.err
        problems_before = set(captured.out.splitlines())

        status = main(["generate", "tiny", "--out", str(root), "--n", "3", "--seed", "3", "--resume"])
        captured = capsys.readouterr()
        assert status in (0, 2), captured.err
        assert "Traceback" not in captured.err
        if status == 2:
            assert captured.err.count("error:") == 1
        assert _snapshot(outside) == outside_before  # nothing written or deleted outside --out
        for path, content in foreign.items():  # nothing of the user's deleted or changed
            assert path.is_file() and path.read_bytes() == content, path
        if status == 0:
            # resume completed the dataset: what verify reports now (damage to a complete sample,
            # which resume does not read, or the user's files) it reported before; nothing is new
            verified = main(["verify", str(root)])
            problems_after = set(capsys.readouterr().out.splitlines())
            assert problems_after <= problems_before or verified == 0, problems_after - problems_before
            if verified == 1:
                event("resume exit 0, problems left that verify saw before")
            else:
                event("resume exit 0, the dataset verifies")
        else:
            event("resume exit 2")


def test_a_suite_naming_a_file_the_file_system_refuses_gets_an_input_error(tmp_path):
    from eval.suite import check_suite
    from eval.suite_config import suite_from_dict

    suite = copy.deepcopy(SUITE)
    suite["scene"] = "x" * 300  # longer than a file name may be (ENAMETOOLONG)
    config = suite_from_dict(suite, source="suite")
    with pytest.raises(InputError, match=r"suite scene 'x{77}\.\.\.': neither a file"):
        check_suite(config, tmp_path / "run", base=REPO / "scenes" / "suites", data_dir=tmp_path / "data")
    assert not list(tmp_path.iterdir())
