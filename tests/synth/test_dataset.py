
import numpy as np
import pytest
import trimesh

from synth.core.dataset import DatasetWriter, decode, encode, read_manifest, verify
from synth.core.errors import InputError

CONFIG = {"scene": {"name": "t"}, "seed": 3, "versions": {"toothbench": "0"}}


def _files(i: int) -> dict:
    rng = np.random.default_rng(i)
    return {
        "image.png": rng.integers(0, 256, (6, 8, 3), dtype=np.uint8),
        "mask.png": (rng.random((6, 8)) > 0.5).astype(np.uint8) * 255,
        "labels.png": rng.integers(0, 50, (6, 8)).astype(np.uint16),
        "depth.exr": rng.random((6, 8)).astype(np.float32),
        "normals.exr": rng.random((6, 8, 3)).astype(np.float32),
        "scene.json": {"i": i, "roughness": np.float64(0.1)},
        "tooth.ply": trimesh.creation.icosphere(subdivisions=1),
    }


def test_every_format_round_trips_exactly(tmp_path):
    for name, value in _files(0).items():
        (tmp_path / name).write_bytes(encode(name, value))
        back = decode(tmp_path / name)
        if isinstance(value, np.ndarray):
            assert back.dtype == value.dtype and np.array_equal(back, value), name
        elif name.endswith(".json"):
            assert back == {"i": 0, "roughness": 0.1}
        else:
            assert np.allclose(back.vertices, value.vertices)


def test_encoding_is_byte_deterministic():
    for name, value in _files(1).items():
        assert encode(name, value) == encode(name, value), name


def test_written_samples_verify_and_a_changed_byte_is_caught(tmp_path):
    writer = DatasetWriter(tmp_path / "d", CONFIG)
    for i in range(3):
        writer.write_sample(f"{i:06d}", _files(i), {"seed": i})
    report = verify(tmp_path / "d", required=_files(0).keys())
    assert report.ok and report.n_samples == 3
    target = tmp_path / "d" / "samples" / "000001" / "depth.exr"
    data = bytearray(target.read_bytes())
    data[-1] ^= 1
    target.write_bytes(bytes(data))
    (tmp_path / "d" / "samples" / "000002" / "mask.png").unlink()
    report = verify(tmp_path / "d", required=_files(0).keys())
    assert not report.ok
    assert report.problems["000001"] == ["depth.exr changed (sha256 differs from the manifest)"]
    assert report.problems["000002"] == ["mask.png missing"]


def test_resume_removes_only_its_own_leftovers_and_continues(tmp_path):
    root = tmp_path / "d"
    writer = DatasetWriter(root, CONFIG)
    writer.write_sample("000000", _files(0), {"seed": 0})
    writer.write_sample("000001", _files(1), {"seed": 1})
    # an interruption: a partial folder holding its stub record, an empty one (killed right after
    # mkdir), and a torn manifest line
    partial = root / "samples" / ".000002.partial"
    partial.mkdir()
    (partial / ".sample.json").write_text('{"id": "000002", "partial": true}')
    (partial / "image.png").write_bytes(b"half")
    (root / "samples" / ".000004.partial").mkdir()
    with open(root / "manifest.jsonl", "a") as handle:
        handle.write('{"id": "000002", "fi')
    resumed = DatasetWriter(root, CONFIG, resume=True)
    assert resumed.done == {"000000", "000001"}
    assert sorted(p.name for p in (root / "samples").iterdir()) == ["000000", "000001"]
    resumed.write_sample("000002", _files(2), {"seed": 2})
    assert [r["id"] for r in read_manifest(root)] == ["000000", "000001", "000002"]
    assert verify(root, required=_files(0).keys()).ok


def test_resumed_dataset_equals_an_uninterrupted_one(tmp_path):
    a = DatasetWriter(tmp_path / "a", CONFIG)
    for i in range(3):
        a.write_sample(f"{i:06d}", _files(i), {"seed": i})
    b = DatasetWriter(tmp_path / "b", CONFIG)
    b.write_sample("000000", _files(0), {"seed": 0})
    b = DatasetWriter(tmp_path / "b", CONFIG, resume=True)
    for i in (1, 2):
        b.write_sample(f"{i:06d}", _files(i), {"seed": i})
    assert (tmp_path / "a/manifest.jsonl").read_bytes() == (tmp_path / "b/manifest.jsonl").read_bytes()


def test_writer_refuses_to_mix_datasets(tmp_path):
    DatasetWriter(tmp_path / "d", CONFIG).write_sample("000000", _files(0), {})
    with pytest.raises(InputError, match="pass --resume"):
        DatasetWriter(tmp_path / "d", CONFIG)
    with pytest.raises(InputError, match="differs in \\['seed'\\]"):
        DatasetWriter(tmp_path / "d", {**CONFIG, "seed": 4}, resume=True)
    (tmp_path / "other").mkdir()
    (tmp_path / "other" / "x.txt").write_text("x")
    with pytest.raises(InputError, match="not empty"):
        DatasetWriter(tmp_path / "other", CONFIG)
    w = DatasetWriter(tmp_path / "d", CONFIG, resume=True)
    with pytest.raises(InputError, match="already in"):
        w.write_sample("000000", _files(0), {})
    with pytest.raises(InputError, match="plain folder name"):
        w.write_sample("../x", _files(0), {})


def test_bad_values_and_files_are_named(tmp_path):
    with pytest.raises(InputError, match="mask.png: expected"):
        encode("mask.png", np.zeros((4, 4), np.float32))
    with pytest.raises(InputError, match="depth.exr: expected"):
        encode("depth.exr", np.zeros((4, 4), np.float64))
    (tmp_path / "x.png").write_bytes(b"not a png")
    with pytest.raises(InputError, match="could not be decoded"):
        decode(tmp_path / "x.png")
    with pytest.raises(InputError, match="not a dataset"):
        verify(tmp_path)
    (tmp_path / "dataset.json").write_text("{}")
    (tmp_path / "manifest.jsonl").write_text('garbage\n{"id": "a", "files": {}}\n')
    with pytest.raises(InputError, match="manifest.jsonl line 1: not valid JSON"):
        read_manifest(tmp_path)
    (tmp_path / "manifest.jsonl").write_text('{"id": "a"}\n{"id": "b", "files": {}}\n')
    with pytest.raises(InputError, match="line 1: not a sample record"):
        read_manifest(tmp_path)
    (tmp_path / "manifest.jsonl").write_text('{"id": "a", "files": {"../../x": "00"}}\n')
    with pytest.raises(InputError, match="line 1: file name '../../x' is not a plain name"):
        read_manifest(tmp_path)
    (tmp_path / "camera.json").mkdir()
    with pytest.raises(InputError, match="camera.json is not a regular file"):
        decode(tmp_path / "camera.json")
