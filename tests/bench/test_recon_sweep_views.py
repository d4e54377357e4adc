"""bench/recon_sweep.py with a method that reads other views: pairing the datasets, staging them."""

from __future__ import annotations

import json

import pytest

from bench import recon_sweep
from synth.core.errors import InputError


def _dataset(folder, *, view, seed=720, fdi=26):
    folder.mkdir(parents=True)
    scene = {"camera": {"view": view, "cone_deg": 4.0}, "tooth": {"fdi": fdi}}
    (folder / "dataset.json").write_text(json.dumps({"scene": scene, "seed": seed}))
    return folder


def test_datasets_of_one_scene_and_seed_pair_by_view(tmp_path):
    v1 = _dataset(tmp_path / "a", view=1)
    v2 = _dataset(tmp_path / "b", view=2)
    other_seed = _dataset(tmp_path / "c", view=2, seed=721)
    other_tooth = _dataset(tmp_path / "d", view=1, fdi=45)
    groups = recon_sweep.view_groups([v1, v2, other_seed, other_tooth])
    assert groups[v1] == (1, {1: v1, 2: v2}) and groups[v2] == (2, {1: v1, 2: v2})
    assert groups[other_seed] == (2, {2: other_seed}) and groups[other_tooth] == (1, {1: other_tooth})
    twin = _dataset(tmp_path / "e", view=1)
    with pytest.raises(InputError, match=r"both view 1 of the same scene and seed"):
        recon_sweep.view_groups([v1, twin])
    with pytest.raises(InputError, match=r"both view 1"):
        recon_sweep.view_groups([v1, v1])


def test_a_method_that_reads_other_views_without_them_is_refused(tmp_path):
    sample = tmp_path / "a" / "samples" / "000000"
    sample.mkdir(parents=True)
    with pytest.raises(InputError, match=r"reads the same sample in another view, but no --dataset"):
        recon_sweep._run_registered("two-view", sample, 26, {}, tmp_path / "work", view=1, siblings={})


def test_the_summary_gives_the_median_rotation_error():
    rows = [{"sample": s, "method": "m", "switches": {}, "rmsd_mm": 0.3, "pose_rotation_deg": r}
            for s, r in zip("abc", (2.0, 9.0, 40.0))]
    assert recon_sweep.summarize(rows)[0]["rotation_median_deg"] == 9.0
