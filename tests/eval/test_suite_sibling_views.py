"""Staging the sample's other views for a method with ``sibling_views`` (suites and bench/recon_sweep)."""

from __future__ import annotations

import hashlib
from pathlib import Path

import numpy as np
import pytest
import trimesh

from bench.recon_sweep import view_groups
from eval.suite import _stage, check_suite, run_suite
from eval.suite_config import suite_from_dict
from recon.method_registry import CONTRACT_FILES, MethodResult, SampleInputs, register_method
from synth.core.camera import Camera
from synth.core.errors import InputError

#: What the probe method saw, per case: appended by `_Probe`.
SEEN: list[dict] = []


@register_method("test-sibling-probe")
class _Probe:
    """Records the inputs it was given and returns its own ground truth (an oracle) in its camera frame."""

    name = "test-sibling-probe"
    oracle_files = ("tooth.ply",)          # an oracle for its own sample, never for the siblings
    sibling_views = True

    def __call__(self, inputs: SampleInputs, out: Path, *, options) -> MethodResult:
        SEEN.append({"view": inputs.view, "files": sorted(p.name for p in inputs.sample.iterdir()),
                     "oracle": sorted(inputs.oracle),
                     "others": [(o.view, sorted(p.name for p in o.sample.iterdir()),
                                 hashlib.sha256(o.image.read_bytes()).hexdigest(),
                                 Camera.load(o.camera).T_cam_world.tolist()) for o in inputs.others]})
        mesh = trimesh.load(inputs.oracle["tooth.ply"], process=False)
        mesh.apply_transform(Camera.load(inputs.camera).T_cam_world)
        mesh.export(out)
        return MethodResult()


def _sample(folder: Path, *, extra=("tooth.ply", "depth.exr")) -> Path:
    folder.mkdir(parents=True)
    for name in (*CONTRACT_FILES, *extra):
        (folder / name).write_bytes(name.encode())
    return folder


def test_stage_gives_the_siblings_their_contract_files_only(tmp_path):
    primary = _sample(tmp_path / "v1" / "samples" / "000003")
    sibling = _sample(tmp_path / "v2" / "samples" / "000003")
    staged = tmp_path / "input"
    _stage(primary, staged, (*CONTRACT_FILES, "tooth.ply"), siblings={2: sibling})
    assert sorted(p.name for p in staged.iterdir()) == sorted([*CONTRACT_FILES, "tooth.ply", "views"])
    assert sorted(p.name for p in (staged / "views" / "2").iterdir()) == sorted(CONTRACT_FILES)
    inputs = SampleInputs.from_folder(staged, tooth=26, view=1)
    assert set(inputs.oracle) == {"tooth.ply"}                   # "views" is not an oracle file
    assert [o.view for o in inputs.others] == [2] and inputs.others[0].oracle == {}
    assert inputs.others[0].image.read_bytes() == b"image.png" and inputs.others[0].tooth == 26
    # no sibling: nothing extra, and others stays empty
    _stage(primary, staged, CONTRACT_FILES)
    assert SampleInputs.from_folder(staged).others == ()


def test_a_missing_sibling_names_the_view_and_the_folder(tmp_path):
    primary = _sample(tmp_path / "v1" / "samples" / "000003")
    with pytest.raises(InputError, match=r"view-2 image of sample 000003 is missing: .*v2.*does not exist"):
        _stage(primary, tmp_path / "input", CONTRACT_FILES,
               siblings={2: tmp_path / "v2" / "samples" / "000003"})
    sibling = _sample(tmp_path / "v2" / "samples" / "000003", extra=())
    (sibling / "mask.png").unlink()
    with pytest.raises(InputError, match=r"v2/samples/000003/mask.png is missing"):
        _stage(primary, tmp_path / "input", CONTRACT_FILES, siblings={2: sibling})


def test_a_folder_in_views_that_is_not_a_view_number_is_refused(tmp_path):
    staged = _sample(tmp_path / "input", extra=())
    (staged / "views" / "left").mkdir(parents=True)
    with pytest.raises(InputError, match=r"views/left: expected only folders named by a view number"):
        SampleInputs.from_folder(staged)


def _suite(**extra):
    data = {"name": "pair", "scene": "test_small", "scale": 0.1, "spp": 2, "teeth": [26], "views": [1, 2],
            "seeds": [5], "individuals": 2, "metrics": {"n_samples": 500},
            "methods": [{"name": "test-sibling-probe"}]}
    if "dataset" in extra:                              # an existing dataset: nothing to render
        data = {k: v for k, v in data.items() if k in ("name", "teeth", "metrics", "methods")}
    data.update(extra)
    return suite_from_dict(data)


@pytest.mark.parametrize("extra, match", [
    ({"views": [1]}, r"method 'test-sibling-probe' reads the same sample in another view.*views = \[1\]"),
    ({"views": [2, 2]}, r"views = \[2, 2\]; set views = \[1, 2\]"),
    ({"dataset": "somewhere"}, r"existing samples of its dataset"),
])
def test_a_suite_without_a_second_view_is_refused_before_anything_renders(tmp_path, extra, match):
    with pytest.raises(InputError, match=match):
        check_suite(_suite(**extra), tmp_path / "run", base=tmp_path)
    assert not (tmp_path / "run").exists()


@pytest.mark.slow
def test_a_suite_stages_the_same_sample_of_the_other_view(tmp_path):
    SEEN.clear()
    result = run_suite(_suite(), tmp_path / "run", base=tmp_path, report=False, progress=False)
    assert (result.table["status"] == "ok").all() and len(result.table) == 4
    datasets = result.datasets
    for seen in SEEN:
        assert seen["files"] == sorted([*CONTRACT_FILES, "tooth.ply", "views"])
        assert seen["oracle"] == ["tooth.ply"]
        (other_view, other_files, image_sha, T), = seen["others"]
        assert other_view == 3 - seen["view"] and other_files == sorted(CONTRACT_FILES)
        # it is the other view's image and camera of a sample of this seed (the same individual is
        # checked through the case's own folder below)
        matches = [p for p in (datasets[(26, other_view, 5)] / "samples").iterdir()
                   if hashlib.sha256((p / "image.png").read_bytes()).hexdigest() == image_sha]
        assert len(matches) == 1
        assert np.allclose(Camera.load(matches[0] / "camera.json").T_cam_world, T)
    # per case: the sibling staged beside it is the same individual (identical tooth.ply)
    for case_dir in (tmp_path / "run" / "cases").iterdir():
        sibling = next((case_dir / "input" / "views").iterdir())
        own_sample = [p for d in datasets.values() for p in (d / "samples").iterdir()
                      if (p / "image.png").read_bytes() == (case_dir / "input" / "image.png").read_bytes()][0]
        other_sample = [p for d in datasets.values() for p in (d / "samples").iterdir()
                        if (p / "image.png").read_bytes() == (sibling / "image.png").read_bytes()][0]
        assert own_sample.name == other_sample.name
        assert (own_sample / "tooth.ply").read_bytes() == (other_sample / "tooth.ply").read_bytes()
    # the sweep pairs the two datasets the same way
    groups = view_groups([datasets[(26, 1, 5)], datasets[(26, 2, 5)]])
    assert groups[datasets[(26, 1, 5)]] == (1, {1: datasets[(26, 1, 5)], 2: datasets[(26, 2, 5)]})
