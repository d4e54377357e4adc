"""`toothbench verify` on a real rendered dataset: every corruption is reported, none by a traceback."""

import json
import os
import shutil

import pytest

from synth.cli import main


def _lines(root):
    return (root / "manifest.jsonl").read_bytes().splitlines(keepends=True)


def _write_lines(root, lines):
    (root / "manifest.jsonl").write_bytes(b"".join(lines))


def _edit_line(root, index, change):
    lines = _lines(root)
    record = json.loads(lines[index])
    change(record)
    lines[index] = (json.dumps(record) + "\n").encode()
    _write_lines(root, lines)


def _flip_byte(path):
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0x40
    path.write_bytes(bytes(data))


def _symlink_to_copy(path, outside):
    copy = outside / f"copy_{path.name}"
    if path.is_dir():
        shutil.copytree(path, copy)
        shutil.rmtree(path)
    else:
        shutil.copy2(path, copy)
        path.unlink()
    path.symlink_to(copy)


def _escape_id(root, outside, absolute):
    # the manifest points sample 000001 at an identical copy outside the dataset; the real one is gone
    reference = outside / "ref" / "samples" / "000001"
    shutil.copytree(root / "samples" / "000001", reference)
    shutil.rmtree(root / "samples" / "000001")
    target = str(reference) if absolute else os.path.relpath(reference, root / "samples")
    _edit_line(root, 1, lambda r: r.__setitem__("id", target))


def _escape_file_key(root, outside):
    shutil.copy2(root / "samples" / "000001" / "image.png", outside / "image.png")
    (root / "samples" / "000001" / "image.png").unlink()
    key = os.path.relpath(outside / "image.png", root / "samples" / "000001")

    def change(record):
        record["files"][key] = record["files"].pop("image.png")
    _edit_line(root, 1, change)


def _camera_to_folder(root):
    path = root / "samples" / "000000" / "camera.json"
    path.unlink()
    path.mkdir()


# (name, corruption(root, outside), what the report must say)
CORRUPTIONS = [
    ("flipped byte", lambda r, o: _flip_byte(r / "samples/000001/image.png"),
     "000001: image.png changed"),
    ("file removed", lambda r, o: (r / "samples/000002/depth.exr").unlink(), "000002: depth.exr missing"),
    ("extra file in a sample", lambda r, o: (r / "samples/000000/extra.txt").write_text("x"),
     "000000: holds a file not in its manifest record: extra.txt"),
    ("extra file at the top level", lambda r, o: (r / "README.txt").write_text("x"),
     "dataset: not part of a dataset: README.txt"),
    ("metadata field changed", lambda r, o: _edit_line(r, 0, lambda x: x.__setitem__("tooth", 27)),
     "line 1 (sample 000000): line_sha256 does not match"),
    ("two lines swapped", lambda r, o: _write_lines(r, [_lines(r)[1], _lines(r)[0], _lines(r)[2]]),
     "line 1 (sample 000001): line_sha256 does not match"),
    ("middle line removed", lambda r, o: _write_lines(r, [_lines(r)[0], _lines(r)[2]]),
     "line 2 (sample 000002): line_sha256 does not match"),
    ("last line removed", lambda r, o: _write_lines(r, _lines(r)[:2]),
     "in samples/ but not in the manifest: 000002 (a sample of this dataset: 'generate --resume' "
     "re-adopts it)"),
    ("torn last line", lambda r, o: _write_lines(r, [*_lines(r)[:2], _lines(r)[2][:40]]),
     "the last line is torn"),
    ("line duplicated", lambda r, o: _write_lines(r, [*_lines(r), _lines(r)[2]]),
     "line 4: sample 000002 appears twice"),
    ("garbage line", lambda r, o: _write_lines(r, [_lines(r)[0], b"{not json\n", *_lines(r)[1:]]),
     "line 2: not valid JSON"),
    ("dataset.json edited", lambda r, o: (r / "dataset.json").write_text(
        (r / "dataset.json").read_text().replace('"seed": 3', '"seed": 4')),
     "line 1 (sample 000000): line_sha256 does not match"),
    ("dataset.json replaced by garbage", lambda r, o: (r / "dataset.json").write_bytes(b"\x00garbage"),
     "dataset.json is not valid JSON"),
    ("image.png a symlink to an identical copy", lambda r, o: _symlink_to_copy(r / "samples/000000/image.png", o),
     "000000: image.png is a symbolic link"),
    ("sample folder a symlink to an identical copy", lambda r, o: _symlink_to_copy(r / "samples/000001", o),
     "000001: its folder is a symbolic link"),
    ("dataset.json a symlink", lambda r, o: _symlink_to_copy(r / "dataset.json", o),
     "dataset.json is not a regular file"),
    ("id escapes by a relative path", lambda r, o: _escape_id(r, o, absolute=False),
     "is not a plain name"),
    ("id escapes by an absolute path", lambda r, o: _escape_id(r, o, absolute=True),
     "is not a plain name"),
    ("file key escapes", lambda r, o: _escape_file_key(r, o), "file name '../../"),
    ("camera.json replaced by a folder", lambda r, o: _camera_to_folder(r),
     "000000: camera.json is not a regular file"),
    ("own record edited", lambda r, o: (r / "samples/000001/.sample.json").write_text('{"id": "000001"}'),
     "000001: .sample.json differs from the manifest line"),
    ("own record removed", lambda r, o: (r / "samples/000001/.sample.json").unlink(),
     "000001: .sample.json (the sample's own record) is missing"),
    ("sample folder removed", lambda r, o: shutil.rmtree(r / "samples/000002"), "000002: its folder is missing"),
    ("stray folder in samples", lambda r, o: (r / "samples/000009").mkdir(),
     "in samples/ but not in the manifest: 000009"),
    ("leftover partial folder", lambda r, o: (r / "samples/.000003.partial").mkdir(),
     "in samples/ but not in the manifest: .000003.partial"),
    ("manifest replaced by a folder", lambda r, o: ((r / "manifest.jsonl").unlink(), (r / "manifest.jsonl").mkdir()),
     "manifest.jsonl is not a regular file"),
    ("samples replaced by a file", lambda r, o: (shutil.rmtree(r / "samples"), (r / "samples").write_text("x")),
     "samples is not a real folder"),
    ("required file dropped from a record", lambda r, o: _edit_line(r, 2, lambda x: x["files"].pop("mask.png")),
     "000002: mask.png missing from its manifest record"),
]


@pytest.mark.parametrize("name, corrupt, expected", CORRUPTIONS, ids=[c[0] for c in CORRUPTIONS])
def test_verify_reports_each_corruption_by_name_without_a_traceback(tiny_dataset, tmp_path, capsys,
                                                                     name, corrupt, expected):
    root, outside = tmp_path / "ds", tmp_path / "outside"
    shutil.copytree(tiny_dataset, root, symlinks=True)
    outside.mkdir()
    assert main(["verify", str(root)]) == 0
    capsys.readouterr()
    corrupt(root, outside)
    assert main(["verify", str(root)]) == 1
    captured = capsys.readouterr()
    assert expected in captured.out, captured.out
    assert "Traceback" not in captured.out + captured.err


def test_verify_of_a_folder_that_is_no_dataset_is_one_line_and_exit_2(tmp_path, capsys):
    assert main(["verify", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "is not a dataset: it has no dataset.json" in err
    (tmp_path / "file").write_text("x")
    assert main(["verify", str(tmp_path / "file")]) == 2
    assert "is not a folder" in capsys.readouterr().err
