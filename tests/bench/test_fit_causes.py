"""bench/fit_causes.py: its pure arithmetic (the roll about the tooth axis, the share of the gap,
the summary) on known answers."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from bench.fit_causes import VARIANTS, gap_share, summarize, twist_deg


def _rot(axis: str, deg: float) -> np.ndarray:
    return Rotation.from_euler(axis, deg, degrees=True).as_matrix()


@pytest.mark.parametrize("deg", [0.0, 30.0, -75.0, 150.0, 179.0])
def test_twist_of_a_pure_roll_about_the_tooth_axis_is_its_angle(deg):
    reference = _rot("x", 180.0) @ _rot("y", 10.0)  # some template-to-camera rotation
    assert twist_deg(reference @ _rot("z", deg), reference) == pytest.approx(deg, abs=1e-9)


def test_twist_ignores_a_swing_applied_after_the_roll():
    # R_rel = swing (about x) after twist (about z): the twist is recovered exactly
    reference = _rot("z", 40.0)
    rotation = reference @ _rot("x", 40.0) @ _rot("z", 30.0)
    assert twist_deg(rotation, reference) == pytest.approx(30.0, abs=1e-9)
    # while the total angle between them is 2 acos(cos 20 cos 15) = 49.6 deg
    total = math.degrees(Rotation.from_matrix(reference.T @ rotation).magnitude())
    half = math.acos(math.cos(math.radians(20)) * math.cos(math.radians(15)))
    assert total == pytest.approx(2 * math.degrees(half))
    assert total == pytest.approx(49.6, abs=0.05)


def test_twist_of_a_half_turn_reads_plus_180_and_wraps():
    assert twist_deg(_rot("z", 180.0), np.eye(3)) == pytest.approx(180.0, abs=1e-9)
    assert twist_deg(_rot("z", 200.0), np.eye(3)) == pytest.approx(-160.0, abs=1e-9)
    assert twist_deg(np.eye(3), _rot("z", 90.0)) == pytest.approx(-90.0, abs=1e-9)


def test_gap_share_on_known_values():
    # contour 0.44, oracle 0.20: a variant at 0.32 removes half the gap, one at 0.50 adds a quarter
    assert gap_share(0.44, 0.20, 0.32) == pytest.approx(0.5)
    assert gap_share(0.44, 0.20, 0.20) == pytest.approx(1.0)
    assert gap_share(0.44, 0.20, 0.50) == pytest.approx(-0.25)
    assert math.isnan(gap_share(0.3, 0.3, 0.1))


def test_summary_shares_are_those_of_the_means_and_count_flipped_rolls():
    def row(contour, oracle, full, roll):
        rmsd = {v: 0.3 for v in VARIANTS}
        rmsd.update(contour_ssm=contour, oracle_fit=oracle, full_silhouette=full)
        return {"rmsd_mm": rmsd, "roll_deg": {"contour_ssm": roll, "alignment": roll},
                "coefficient_error_sigma": [1.0, -2.0], "occluded_share": 0.1}

    out = summarize([row(0.5, 0.2, 0.4, 170.0), row(0.3, 0.2, 0.3, -10.0)])
    # means: contour 0.4, oracle 0.2, full 0.35 -> 0.25 of the gap (not the 0.167 mean of the cases)
    assert out["gap_share"]["full_silhouette"] == pytest.approx(0.25)
    assert out["contour_ssm_roll_deg"]["n_over_135"] == 1
    assert out["contour_ssm_roll_deg"]["abs_mean"] == pytest.approx(90.0)
    assert out["coefficient_abs_error_sigma_per_mode"] == pytest.approx([1.0, 2.0])
