"""Resume never deletes what it did not write; a damaged manifest stops it before anything changes."""

import hashlib
import json
import os

import numpy as np
import pytest

from synth.core.dataset import DatasetWarning, DatasetWriter, line_hash, read_manifest, verify
from synth.core.errors import InputError

CONFIG = {"scene": {"name": "t"}, "seed": 3, "versions": {"toothbench": "0"}}
NAMES = ("image.png", "mask.png", "scene.json")


def _files(i: int) -> dict:
    rng = np.random.default_rng(i)
    return {"image.png": rng.integers(0, 256, (6, 8, 3), dtype=np.uint8),
            "mask.png": (rng.random((6, 8)) > 0.5).astype(np.uint8) * 255,
            "scene.json": {"i": i}}


def _dataset(root, n: int) -> None:
    writer = DatasetWriter(root, CONFIG)
    for i in range(n):
        writer.write_sample(f"{i:06d}", _files(i), {"seed": i, "tooth": 26})


def _tree(root) -> dict[str, str]:
    """Every file under root (relative path -> sha256), symlinks as their target."""
    out = {}
    for dirpath, dirnames, filenames in os.walk(root):
        for name in filenames + [d for d in dirnames if os.path.islink(os.path.join(dirpath, d))]:
            path = os.path.join(dirpath, name)
            rel = os.path.relpath(path, root)
            out[rel] = ("-> " + os.readlink(path)) if os.path.islink(path) else \
                hashlib.sha256(open(path, "rb").read()).hexdigest()
    return out


def test_resume_leaves_a_users_files_in_samples_alone_and_warns(tmp_path):
    root = tmp_path / "d"
    _dataset(root, 2)
    (root / "samples" / "my_annotations").mkdir()
    (root / "samples" / "my_annotations" / "labels.csv").write_text("id,label\n0,ok\n")
    (root / "samples" / "NOTES.txt").write_text("rendered for the ISBI paper\n")
    with pytest.warns(DatasetWarning, match="did not write, left alone: NOTES.txt, my_annotations"):
        writer = DatasetWriter(root, CONFIG, resume=True)
    writer.write_sample("000002", _files(2), {"seed": 2, "tooth": 26})
    assert (root / "samples" / "my_annotations" / "labels.csv").read_text() == "id,label\n0,ok\n"
    assert (root / "samples" / "NOTES.txt").read_text() == "rendered for the ISBI paper\n"
    # verify still says the folder is not a clean dataset
    report = verify(root, required=NAMES)
    assert report.problems == {"dataset": ["in samples/ but not in the manifest: NOTES.txt",
                                           "in samples/ but not in the manifest: my_annotations"]}


def test_an_emptied_manifest_re_adopts_every_complete_sample_instead_of_deleting_it(tmp_path):
    root = tmp_path / "d"
    _dataset(root, 7)
    manifest = (root / "manifest.jsonl").read_bytes()
    before = _tree(root / "samples")
    (root / "manifest.jsonl").write_bytes(b"")  # a full disk, say
    writer = DatasetWriter(root, CONFIG, resume=True)
    assert writer.done == {f"{i:06d}" for i in range(7)}
    assert _tree(root / "samples") == before  # nothing deleted, nothing rewritten
    assert (root / "manifest.jsonl").read_bytes() == manifest  # the same lines, the same chain
    assert verify(root, required=NAMES).ok


def test_a_sample_renamed_but_not_recorded_is_re_adopted(tmp_path):
    # a kill between the rename and the manifest append
    root, reference = tmp_path / "d", tmp_path / "ref"
    _dataset(reference, 3)
    _dataset(root, 3)
    lines = (root / "manifest.jsonl").read_bytes().splitlines(keepends=True)
    (root / "manifest.jsonl").write_bytes(b"".join(lines[:2]))
    writer = DatasetWriter(root, CONFIG, resume=True)
    assert writer.done == {"000000", "000001", "000002"} and writer.written == 0
    assert (root / "manifest.jsonl").read_bytes() == (reference / "manifest.jsonl").read_bytes()


def test_a_damaged_unrecorded_sample_of_its_own_is_removed_but_one_with_foreign_files_stops(tmp_path):
    root = tmp_path / "d"
    _dataset(root, 3)
    lines = (root / "manifest.jsonl").read_bytes().splitlines(keepends=True)
    (root / "manifest.jsonl").write_bytes(lines[0])
    (root / "samples" / "000001" / "image.png").write_bytes(b"damaged")
    (root / "samples" / "000002" / "my_notes.txt").write_text("mine")
    before = _tree(root)
    with pytest.raises(InputError, match=r"000002 is a sample of this dataset missing from the manifest, "
                                         r"and holds files toothbench did not write: my_notes.txt"):
        DatasetWriter(root, CONFIG, resume=True)
    assert _tree(root) == before  # refused before anything was touched
    (root / "samples" / "000002" / "my_notes.txt").unlink()
    writer = DatasetWriter(root, CONFIG, resume=True)
    assert writer.done == {"000000", "000002"}  # 000002 re-adopted, the damaged 000001 removed
    assert not (root / "samples" / "000001").exists()


@pytest.mark.parametrize("damage, message", [
    (lambda lines: [b"garbage\n", *lines[1:]], "line 1: not valid JSON"),
    (lambda lines: [lines[0], b"\n", *lines[1:]], "line 2: empty"),
    (lambda lines: [lines[0], lines[0], *lines[1:]], "line 2: sample 000000 appears twice"),
    (lambda lines: [lines[1], lines[0], *lines[2:]], "line 1 \\(sample 000001\\): line_sha256 does not match"),
    (lambda lines: [lines[0].replace(b'"tooth": 26', b'"tooth": 27'), *lines[1:]],
     "line 1 \\(sample 000000\\): line_sha256 does not match"),
    (lambda lines: [lines[0], *lines[2:]], "line 2 \\(sample 000002\\): line_sha256 does not match"),
    (lambda lines: [lines[0].replace(b'"000000"', b'"../../outside"', 1), *lines[1:]],
     "line 1: id '../../outside' is not a plain name"),
])
def test_a_damaged_manifest_stops_resume_before_anything_is_touched(tmp_path, damage, message):
    root = tmp_path / "d"
    _dataset(root, 3)
    lines = (root / "manifest.jsonl").read_bytes().splitlines(keepends=True)
    (root / "manifest.jsonl").write_bytes(b"".join(damage(lines)))
    (root / "samples" / ".000003.partial").mkdir()
    before = _tree(root)
    with pytest.raises(InputError, match=f"is damaged, so nothing was changed: manifest.jsonl {message}"):
        DatasetWriter(root, CONFIG, resume=True)
    assert _tree(root) == before and (root / "samples" / ".000003.partial").is_dir()


def test_a_record_whose_newline_was_cut_is_torn_and_its_sample_re_adopted(tmp_path):
    root, reference = tmp_path / "d", tmp_path / "ref"
    _dataset(reference, 2)
    _dataset(root, 2)
    (root / "manifest.jsonl").write_bytes((root / "manifest.jsonl").read_bytes()[:-1])
    assert [r["id"] for r in read_manifest(root)] == ["000000"]
    DatasetWriter(root, CONFIG, resume=True)
    assert (root / "manifest.jsonl").read_bytes() == (reference / "manifest.jsonl").read_bytes()


def test_reserve_refuses_a_folder_it_did_not_write_in_a_samples_place(tmp_path):
    root = tmp_path / "d"
    _dataset(root, 1)
    (root / "samples" / "000001").mkdir()
    (root / "samples" / "000001" / "mine.txt").write_text("x")
    with pytest.warns(DatasetWarning):
        writer = DatasetWriter(root, CONFIG, resume=True)
    writer.reserve(["000000"])  # complete: nothing to write
    with pytest.raises(InputError, match="000001 is in the way of sample 000001 and was not written"):
        writer.reserve(["000000", "000001"])
    with pytest.raises(InputError, match="is in the way"):
        writer.write_sample("000001", _files(1), {})
    assert (root / "samples" / "000001" / "mine.txt").read_text() == "x"
    with pytest.raises(InputError, match="sample id '../x' is not a plain name"):
        writer.reserve(["../x"])


def test_the_line_hash_chains_dataset_json_and_every_line(tmp_path):
    root = tmp_path / "d"
    _dataset(root, 2)
    lines = [json.loads(line) for line in (root / "manifest.jsonl").read_text().splitlines()]
    first = line_hash(hashlib.sha256((root / "dataset.json").read_bytes()).hexdigest(), lines[0])
    assert lines[0]["line_sha256"] == first
    assert lines[1]["line_sha256"] == line_hash(first, lines[1])
    # the sample's own record is its manifest line without the hash
    own = json.loads((root / "samples" / "000001" / ".sample.json").read_text())
    assert own == {k: v for k, v in lines[1].items() if k != "line_sha256"}


def test_nothing_is_created_before_the_first_sample_and_a_failed_run_leaves_nothing(tmp_path):
    root = tmp_path / "new" / "d"
    writer = DatasetWriter(root, CONFIG)
    assert not (tmp_path / "new").exists()
    with pytest.raises(InputError, match="mask.png: expected"):
        writer.write_sample("000000", {**_files(0), "mask.png": np.zeros((2, 2), np.float32)}, {})
    assert sorted(p.name for p in (root / "samples").iterdir()) == []  # the partial folder is gone
    writer.abandon()
    assert not root.exists()
    # a folder that existed stays, and so does one with a sample in it
    _dataset(tmp_path / "kept", 1)
    writer = DatasetWriter(tmp_path / "kept", CONFIG, resume=True)
    writer.abandon()
    assert (tmp_path / "kept" / "samples" / "000000").is_dir()


@pytest.mark.parametrize("stage", ["after-rename", "after-line"])
def test_a_signal_before_the_count_is_updated_keeps_the_recorded_sample(tmp_path, monkeypatch, stage):
    # SIGTERM arrives as an exception anywhere in the main thread; here it lands after the
    # folder's rename (or after its manifest line was written) but before `written` counts it
    root = tmp_path / "d"
    writer = DatasetWriter(root, CONFIG)
    append = DatasetWriter._append

    def interrupted(self, record):
        if stage == "after-line":
            append(self, record)
        raise KeyboardInterrupt

    monkeypatch.setattr(DatasetWriter, "_append", interrupted)
    with pytest.raises(KeyboardInterrupt):
        writer.write_sample("000000", _files(0), {})
    writer.abandon()
    assert (root / "samples" / "000000" / ".sample.json").is_file()
    assert (root / "dataset.json").is_file()
    assert len(read_manifest(root)) == (1 if stage == "after-line" else 0)


def test_out_naming_a_file_or_a_damaged_dataset_json_is_refused(tmp_path):
    (tmp_path / "file").write_text("x")
    with pytest.raises(InputError, match="--out .*file is a file; give a folder"):
        DatasetWriter(tmp_path / "file", CONFIG)
    _dataset(tmp_path / "d", 1)
    (tmp_path / "d" / "dataset.json").write_text("[1, 2]")
    with pytest.raises(InputError, match="dataset.json holds a list, expected the JSON object"):
        DatasetWriter(tmp_path / "d", CONFIG, resume=True)
    (tmp_path / "d" / "dataset.json").write_text("{garbage")
    with pytest.raises(InputError, match="dataset.json is not valid JSON"):
        DatasetWriter(tmp_path / "d", CONFIG, resume=True)


def test_a_partial_folder_holding_a_users_file_stops_resume_and_keeps_it(tmp_path):
    root = tmp_path / "d"
    _dataset(root, 2)
    lines = (root / "manifest.jsonl").read_bytes().splitlines(keepends=True)
    (root / "manifest.jsonl").write_bytes(lines[0])
    (root / "samples" / "000001").rename(root / "samples" / ".000001.partial")
    (root / "samples" / ".000001.partial" / "NOTES.txt").write_text("mine")
    before = _tree(root)
    with pytest.raises(InputError, match=r"\.000001\.partial is a sample this dataset's writer left "
                                         r"unfinished, and it holds files toothbench did not write: NOTES.txt"):
        DatasetWriter(root, CONFIG, resume=True)
    assert _tree(root) == before
    (root / "samples" / ".000001.partial" / "NOTES.txt").unlink()
    DatasetWriter(root, CONFIG, resume=True)  # now only its own files: removed, to be written again
    assert not (root / "samples" / ".000001.partial").exists()
