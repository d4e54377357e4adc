"""Suites on real photographs: the `dataset` and `[photos]` sources, reference 7's saved result as a
method, and the report on samples without render-only files."""

from __future__ import annotations

import numpy as np
import pytest

from eval.report import overlay_png
from eval.suite import run_suite
from eval.suite_config import suite_from_dict
from recon.method_registry import MethodError, SampleInputs
from recon.methods import get_method
from synth.core.errors import InputError
from synth.photos import import_photos


@pytest.fixture(scope="module")
def real_dataset(tmp_path_factory, sjtu_photos_dir, sjtu_crowns_dir, sjtu_ssm_dir):
    out = tmp_path_factory.mktemp("real") / "photos"
    import_photos([(1, sjtu_photos_dir / "photo_1.png", sjtu_photos_dir / "boundary_1.png")],
                  sjtu_photos_dir / "fit-tag0.h5", sjtu_crowns_dir, out, teeth=[46])
    return out


def test_a_suite_scores_an_existing_dataset_and_reference_7s_saved_result(real_dataset, sjtu_photos_dir,
                                                                          tmp_path):
    suite = suite_from_dict({"name": "real", "dataset": str(real_dataset), "teeth": [46],
                             "methods": [{"name": "mean-shape", "options": {"segmenter": "oracle"}},
                                         {"name": "ref7-saved-fit",
                                          "options": {"fit": str(sjtu_photos_dir / "fit-tag0.h5")}}]})
    result = run_suite(suite, tmp_path / "run", progress=False)
    table = result.table.set_index("method")
    assert (table["status"] == "ok").all(), table["error"].tolist()
    assert set(table["sample"]) == {"photo1-46"} and set(table["view"]) == {1}
    # reference 7's five-photo fit, placed in the camera by its own camera estimate, lands within
    # a millimetre or two of the real crown placed by the refined camera; its shape within a few
    # tenths once aligned
    assert table.loc["ref7-saved-fit", "placed_rmsd_mm"] < 2.5
    assert table.loc["ref7-saved-fit", "rmsd_mm"] < 0.4
    assert table.loc["mean-shape", "rmsd_mm"] < 0.6
    assert np.isfinite(table["pose_rotation_deg"]).all()
    assert (tmp_path / "run" / "report.html").stat().st_size > 10_000


def test_reference_7s_method_refuses_a_sample_that_is_not_one_of_its_photos(real_dataset, sjtu_photos_dir,
                                                                            tmp_path):
    sample = real_dataset / "samples" / "photo1-46"
    camera = (sample / "camera.json").read_text().replace('"K": [\n  [\n   ', '"K": [\n  [\n   1')
    staged = tmp_path / "in"
    staged.mkdir()
    for name in ("image.png", "mask.png"):
        (staged / name).write_bytes((sample / name).read_bytes())
    (staged / "camera.json").write_text(camera)
    method = get_method("ref7-saved-fit")
    with pytest.raises(MethodError, match="match 0 of the 5 photos"):
        method(SampleInputs.from_folder(staged, tooth=46), tmp_path / "p.ply",
               options={"fit": str(sjtu_photos_dir / "fit-tag0.h5")})
    with pytest.raises(InputError, match="needs fit = PATH"):
        method.check_options({}, tooth=46)


def test_the_overlay_of_a_photo_sample_has_no_highlight_to_draw(real_dataset):
    assert overlay_png(real_dataset / "samples" / "photo1-46")[:8] == b"\x89PNG\r\n\x1a\n"


@pytest.mark.parametrize("extra, match", [
    ({"dataset": "x", "views": [1]}, r"dataset scores real or existing samples, so \['views'\]"),
    ({"photos": {"folder": "a", "crowns": "b"}, "seeds": [0, 1]}, r"\[photos\] scores .*\['seeds'\]"),
    ({"dataset": "x", "photos": {"folder": "a", "crowns": "b"}}, "either dataset .* or \\[photos\\]"),
    ({"photos": {"folder": "a", "crowns": "b", "photos": [1, 1]}}, "distinct"),
])
def test_real_sources_refuse_the_keys_of_rendering(extra, match):
    with pytest.raises(InputError, match=match):
        suite_from_dict({"teeth": [46], "methods": [{"name": "mean-shape"}], **extra})


def test_a_dataset_without_the_suites_teeth_is_named(real_dataset, tmp_path):
    suite = suite_from_dict({"dataset": str(real_dataset), "teeth": [16],
                             "methods": [{"name": "mean-shape"}]})
    with pytest.raises(InputError, match=r"has no sample of the teeth \[16\]; it has teeth \[46\]"):
        run_suite(suite, tmp_path / "run", progress=False)
    assert not (tmp_path / "run").exists()
