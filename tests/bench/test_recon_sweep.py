"""bench/recon_sweep.py: the switch grid and the per-setting summary, on known inputs."""

from __future__ import annotations

import pytest

from bench import recon_sweep
from synth.core.errors import InputError


def test_the_grid_is_every_combination_with_typed_values():
    grid = recon_sweep.parse_grid(["lambda2=0.08,1,8", "n_modes=3,10", "detail=relative"])
    assert grid == {"lambda2": [0.08, 1, 8], "n_modes": [3, 10], "detail": ["relative"]}
    combos = recon_sweep.combinations(grid)
    assert len(combos) == 6
    assert combos[0] == {"lambda2": 0.08, "n_modes": 3, "detail": "relative"}
    assert combos[-1] == {"lambda2": 8, "n_modes": 10, "detail": "relative"}
    assert recon_sweep.combinations({}) == [{}]
    for bad in ("lambda2", "lambda2=", "=1,2", "lambda2=,"):
        with pytest.raises(InputError, match="expected KEY=V1,V2"):
            recon_sweep.parse_grid([bad])


def test_the_summary_pairs_each_setting_with_mean_shape_on_the_same_sample():
    rows = [{"sample": s, "method": "mean-shape", "switches": {}, "rmsd_mm": m}
            for s, m in (("a", 0.30), ("b", 0.40), ("c", 0.50))]
    rows += [{"sample": s, "method": "contour-ssm", "switches": {"lambda2": 1}, "rmsd_mm": m}
             for s, m in (("a", 0.20), ("b", 0.45), ("c", 0.40))]
    rows += [{"sample": s, "method": "contour-ssm", "switches": {"lambda2": 8}, "rmsd_mm": m}
             for s, m in (("a", 0.31), ("b", 0.41), ("c", 0.51))]
    summary = {(s["method"], s["switches"].get("lambda2")): s for s in recon_sweep.summarize(rows)}
    one = summary[("contour-ssm", 1)]
    assert one["n"] == 3 and one["beats_mean_shape"] == 2
    assert one["rmsd_mean_mm"] == pytest.approx(0.35)
    assert one["rmsd_median_mm"] == pytest.approx(0.40)
    assert one["vs_mean_shape_mm"] == pytest.approx((-0.10 + 0.05 - 0.10) / 3, abs=1e-4)
    eight = summary[("contour-ssm", 8)]
    assert eight["beats_mean_shape"] == 0 and eight["vs_mean_shape_mm"] == pytest.approx(0.01)
    assert summary[("mean-shape", None)]["vs_mean_shape_mm"] == 0.0


def test_the_summary_counts_poses_flips_and_averages_the_calibration():
    rows = [{"sample": s, "method": "mean-shape", "switches": {}, "rmsd_mm": 0.4, "pose_rotation_deg": 10.0,
             "pose_flip": False} for s in "ab"]
    rows += [{"sample": "a", "method": "learned-prior", "switches": {}, "rmsd_mm": 0.2,
              "pose_rotation_deg": 4.0, "pose_flip": False,
              "uncertainty": {"sigma_within_1": 0.6, "sigma_within_2": 0.9, "sigma_error_corr": None}},
             {"sample": "b", "method": "learned-prior", "switches": {}, "rmsd_mm": 0.4,
              "pose_rotation_deg": 6.0, "pose_flip": True,
              "uncertainty": {"sigma_within_1": 0.8, "sigma_within_2": 1.0, "sigma_error_corr": 0.2}}]
    learned = next(s for s in recon_sweep.summarize(rows) if s["method"] == "learned-prior")
    assert learned["ratio_to_mean_shape"] == pytest.approx(0.75)
    assert learned["rotation_le_5deg"] == 1 and learned["pose_flips"] == 1
    assert learned["sigma_within_1_mean"] == pytest.approx(0.7)
    assert learned["sigma_within_2_mean"] == pytest.approx(0.95)
    assert learned["sigma_error_corr_mean"] == pytest.approx(0.2)      # None (constant sigma) left out
    mean_shape = next(s for s in recon_sweep.summarize(rows) if s["method"] == "mean-shape")
    assert "sigma_within_1_mean" not in mean_shape


def test_a_row_keeps_the_finite_numbers_of_the_method_s_info():
    info = {"iou": 0.9, "align": "shading", "pose": [[1.0]], "flip": True, "bad": float("nan"),
            "relief": {"energy_end": 0.01, "views": 2, "nested": {"x": 3}}}
    assert recon_sweep.method_numbers(info) == {"iou": 0.9, "relief.energy_end": 0.01, "relief.views": 2.0,
                                                "relief.nested.x": 3.0}
