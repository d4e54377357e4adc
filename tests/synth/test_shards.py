"""`generate --shard I/N` and `toothbench merge`: shards of a run join into the unsharded run's dataset."""

import json
import shutil

import pytest

from synth.cli import main
from synth.core.dataset import DatasetWriter, read_manifest, verify
from synth.core.errors import InputError
from synth.shards import check_shard, merge_shards, parse_shard, shard_indices


def _lines(root):
    return [{k: v for k, v in r.items() if k != "line_sha256"} for r in read_manifest(root)]


def _info(root):
    return {k: v for k, v in json.loads((root / "dataset.json").read_text()).items() if k != "created"}


def _sample_bytes(root):
    return {p.relative_to(root).as_posix(): p.read_bytes() for p in sorted((root / "samples").rglob("*"))
            if p.is_file()}


def _fake(root, *, n, shard=None, ids=None, seed=0):
    """A dataset written by DatasetWriter without rendering: one camera.json per sample."""
    info = {"scene": {"name": "fake"}, "seed": seed, "spp": 1, "variant": "scalar_rgb",
            "sample_files": ["camera.json"], "created": "2026-01-01T00:00:00+0000"}
    if shard is not None:
        info["shard"] = {"index": shard[0], "count": shard[1], "n": n}
    writer = DatasetWriter(root, info)
    for i in (ids if ids is not None else shard_indices(n, shard)):
        writer.write_sample(f"{i:06d}", {"camera.json": {"sample": i, "seed": seed}},
                            {"seed": seed, "index": i, "tooth": 26})
    return root


@pytest.fixture
def fake_shards(tmp_path):
    return [_fake(tmp_path / f"shard{i}", n=5, shard=(i, 2)) for i in (1, 2)]


def test_shard_i_of_n_holds_the_samples_i_mod_n_and_together_they_cover_the_run():
    assert shard_indices(7, (1, 3)) == [0, 3, 6] and shard_indices(7, (3, 3)) == [2, 5]
    assert sorted(i for k in (1, 2, 3) for i in shard_indices(7, (k, 3))) == list(range(7))
    assert shard_indices(3, None) == [0, 1, 2]
    assert parse_shard("2/8") == (2, 8) and parse_shard(" 8/8 ") == (8, 8)
    assert check_shard((1, 3), n=3) == (1, 3)


@pytest.mark.parametrize("text", ["0/4", "5/4", "3", "a/4", "1/2/3", "-1/4", ""])
def test_a_bad_shard_argument_says_what_is_expected(text):
    with pytest.raises(InputError, match=r"expected I/N with 1 <= I <= N.*SLURM_ARRAY_TASK_ID"):
        parse_shard(text)


def test_more_shards_than_samples_and_a_bad_tuple_are_refused():
    with pytest.raises(InputError, match=r"--shard 1/4 with --n 3: .*use at most 3 shards"):
        check_shard((1, 4), n=3)
    with pytest.raises(InputError, match=r"--shard 0/2: expected I/N"):
        check_shard((0, 2), n=3)
    with pytest.raises(InputError, match=r"shard 'x': expected \(I, N\)"):
        check_shard("x", n=3)


def test_the_cli_refuses_a_bad_shard_before_rendering(tmp_path, capsys):
    with pytest.raises(SystemExit) as stop:
        main(["generate", "test_small", "--out", str(tmp_path / "a"), "--n", "2", "--shard", "0/2"])
    assert stop.value.code == 2
    assert "argument --shard: expected I/N" in capsys.readouterr().err
    assert main(["generate", "test_small", "--out", str(tmp_path / "b"), "--n", "1", "--shard", "1/2"]) == 2
    assert "use at most 1 shards" in capsys.readouterr().err
    assert not (tmp_path / "a").exists() and not (tmp_path / "b").exists()


def test_merged_fake_shards_equal_the_unsharded_dataset_but_for_the_line_hashes(fake_shards, tmp_path):
    whole = _fake(tmp_path / "whole", n=5)
    out = tmp_path / "merged"
    out.mkdir()  # an empty folder is taken
    result = merge_shards(fake_shards[::-1], out)
    assert (result.n_samples, result.shards) == (5, fake_shards)
    assert verify(out).ok
    assert [r["id"] for r in read_manifest(out)] == [f"{i:06d}" for i in range(5)]
    assert _lines(out) == _lines(whole) and _info(out) == _info(whole)
    assert _sample_bytes(out) == _sample_bytes(whole)
    assert [r["line_sha256"] for r in read_manifest(out)] != [r["line_sha256"] for r in read_manifest(whole)]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["merged", "shard1", "shard2", "whole"]


def test_merge_refuses_an_out_that_is_a_file_or_not_empty_and_no_shards(fake_shards, tmp_path):
    (tmp_path / "file").write_text("mine")
    with pytest.raises(InputError, match=r"--out .*file is a file"):
        merge_shards(fake_shards, tmp_path / "file")
    (tmp_path / "full").mkdir()
    (tmp_path / "full" / "notes.txt").write_text("mine")
    with pytest.raises(InputError, match=r"--out .*full is not empty"):
        merge_shards(fake_shards, tmp_path / "full")
    assert (tmp_path / "full" / "notes.txt").read_text() == "mine"
    with pytest.raises(InputError, match="no shard given"):
        merge_shards([], tmp_path / "new")


def test_merge_names_the_shard_that_is_not_one(fake_shards, tmp_path):
    with pytest.raises(InputError, match=r"shard .*nowhere is not a folder"):
        merge_shards([fake_shards[0], tmp_path / "nowhere"], tmp_path / "m")
    (tmp_path / "empty").mkdir()
    with pytest.raises(InputError, match=r"shard .*empty is not a dataset \(no dataset.json\)"):
        merge_shards([fake_shards[0], tmp_path / "empty"], tmp_path / "m")
    whole = _fake(tmp_path / "whole", n=5)
    with pytest.raises(InputError, match=r"shard .*whole: its dataset.json has no 'shard' record"):
        merge_shards([fake_shards[0], whole], tmp_path / "m")
    bad = _fake(tmp_path / "bad", n=5, shard=(3, 2), ids=[2])
    with pytest.raises(InputError, match=r"shard .*bad: dataset.json 'shard' is .*1 <= I <= N <= n"):
        merge_shards([fake_shards[0], bad], tmp_path / "m")
    assert not (tmp_path / "m").exists()


def test_merge_refuses_shards_of_other_runs_overlaps_and_gaps(fake_shards, tmp_path):
    other_seed = _fake(tmp_path / "seed1", n=5, shard=(2, 2), seed=1)
    with pytest.raises(InputError, match=r"shard .*seed1 differs from shard .*shard1 in \['seed'\]"):
        merge_shards([fake_shards[0], other_seed], tmp_path / "m")
    of_three = _fake(tmp_path / "of3", n=5, shard=(2, 3))
    with pytest.raises(InputError, match=r"shard .*of3 is shard 2/3 of a run of 5 samples.*one sharded run"):
        merge_shards([fake_shards[0], of_three], tmp_path / "m")
    with pytest.raises(InputError, match=r"shards .*shard1 and .*shard1 are both shard 1/2: they overlap"):
        merge_shards([fake_shards[0], fake_shards[0]], tmp_path / "m")
    with pytest.raises(InputError, match=r"shard\(s\) 2/2 missing: the shards given are 1/2, which leave "
                                         r"out samples 1, 3; render"):
        merge_shards([fake_shards[0]], tmp_path / "m")
    assert not (tmp_path / "m").exists()


def test_merge_verifies_each_shard_and_its_samples_first(fake_shards, tmp_path):
    damaged = tmp_path / "damaged"
    shutil.copytree(fake_shards[1], damaged)
    (damaged / "samples" / "000003" / "camera.json").write_text("{}\n")
    with pytest.raises(InputError, match=r"shard .*damaged \(2/2\) does not verify: 000003: camera.json "
                                         r"changed.*--shard 2/2 --resume"):
        merge_shards([fake_shards[0], damaged], tmp_path / "m")
    short = tmp_path / "short"
    shutil.copytree(fake_shards[1], short)
    lines = (short / "manifest.jsonl").read_text().splitlines(keepends=True)
    (short / "manifest.jsonl").write_text("".join(lines[:-1]))  # its last sample never finished
    shutil.rmtree(short / "samples" / "000003")
    with pytest.raises(InputError, match=r"shard .*short \(2/2\) lacks 1 of its 2 samples \(000003\).*"
                                         r"--shard 2/2 --resume"):
        merge_shards([fake_shards[0], short], tmp_path / "m")
    foreign = _fake(tmp_path / "foreign", n=5, shard=(2, 2), ids=[1, 2, 3])
    with pytest.raises(InputError, match=r"shard .*foreign \(2/2\) holds samples that are not its own "
                                         r"\(000002\).*i % 2 == 1"):
        merge_shards([fake_shards[0], foreign], tmp_path / "m")
    assert not (tmp_path / "m").exists()


def test_a_failed_or_interrupted_merge_leaves_nothing_behind(fake_shards, tmp_path):
    out = tmp_path / "m"

    def change_a_shard(done, total):
        if done == 1:
            (fake_shards[1] / "samples" / "000001" / "camera.json").write_text("{}\n")

    def interrupt(done, total):
        raise KeyboardInterrupt

    def fill_out(done, total):
        if done == total:
            out.mkdir()
            (out / "notes.txt").write_text("mine")

    with pytest.raises(KeyboardInterrupt):
        merge_shards(fake_shards, out, progress=interrupt)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["shard1", "shard2"]
    with pytest.raises(InputError, match=r"--out .*m could not take the merged dataset"):
        merge_shards(fake_shards, out, progress=fill_out)
    assert [p.name for p in out.iterdir()] == ["notes.txt"]
    shutil.rmtree(out)
    with pytest.raises(InputError, match=r"000001.camera.json changed while it was merged"):
        merge_shards(fake_shards, out, progress=change_a_shard)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["shard1", "shard2"]


@pytest.mark.slow
def test_rendered_shards_merge_into_the_unsharded_run_byte_for_byte(tiny_scene, tiny_dataset, tmp_path, capsys):
    from synth.generation import generate

    shards = []
    for index in (1, 2):
        root = tmp_path / f"shard-{index}"
        # --resume on a fresh folder starts it (what a job array's requeued task runs)
        result = generate(tiny_scene, root, n=3, seed=3, scene_file="tiny", shard=(index, 2),
                          resume=index == 1)
        assert result.written == len(shard_indices(3, (index, 2)))
        assert json.loads((root / "dataset.json").read_text())["shard"] == {"index": index, "count": 2, "n": 3}
        shards.append(root)
    assert [r["id"] for r in read_manifest(shards[0])] == ["000000", "000002"]
    # each shard's samples are the unsharded run's, byte for byte
    whole = _sample_bytes(tiny_dataset)
    for root in shards:
        assert _sample_bytes(root).items() <= whole.items()
    again = generate(tiny_scene, shards[1], n=3, seed=3, scene_file="tiny", shard=(2, 2), resume=True)
    assert (again.written, again.skipped) == (0, 1)
    out = tmp_path / "merged"
    assert main(["merge", *map(str, shards), "--out", str(out)]) == 0
    assert "merged 2 shards (3 samples)" in capsys.readouterr().err
    assert main(["verify", str(out)]) == 0
    assert _sample_bytes(out) == whole
    assert _lines(out) == _lines(tiny_dataset)
    assert _info(out) == _info(tiny_dataset)
    # the merged dataset is an ordinary one: generate --resume completes it as the unsharded run
    result = generate(tiny_scene, out, n=3, seed=3, scene_file="tiny", resume=True)
    assert (result.written, result.skipped) == (0, 3)
