import pytest

from synth.core import fdi
from synth.core.errors import InputError


def test_permanent_teeth_are_the_32_fdi_numbers():
    assert len(fdi.PERMANENT_TEETH) == 32
    assert {t // 10 for t in fdi.PERMANENT_TEETH} == {1, 2, 3, 4}
    assert {t % 10 for t in fdi.PERMANENT_TEETH} == set(range(1, 9))


@pytest.mark.parametrize("bad", [0, 10, 19, 29, 51, 99, -26, 26.5, True, "x"])
def test_validate_fdi_rejects_non_teeth_with_the_allowed_ranges(bad):
    with pytest.raises(InputError, match="11-18, 21-28"):
        fdi.validate_fdi(bad)


def test_validate_fdi_accepts_strings_and_integral_floats():
    assert fdi.validate_fdi("26") == 26
    assert fdi.validate_fdi(36.0) == 36


@pytest.mark.parametrize("tooth, kind", [(11, "incisor"), (23, "canine"), (45, "premolar"),
                                         (26, "molar"), (38, "molar")])
def test_tooth_kind(tooth, kind):
    assert fdi.tooth_kind(tooth) == kind


def test_upper_first_molar_dimensions_are_wheelers_and_left_equals_right():
    d = fdi.crown_dimensions(26)
    assert (d.mesiodistal_mm, d.buccolingual_mm, d.crown_height_mm) == (10.0, 11.0, 7.5)
    assert fdi.crown_dimensions(16) == d
    # the lower first molar is longer mesiodistally than buccolingually, the upper one the reverse
    lower = fdi.crown_dimensions(36)
    assert lower.mesiodistal_mm > lower.buccolingual_mm
    assert d.mesiodistal_mm < d.buccolingual_mm


def test_cervical_diameters_are_smaller_than_crown_diameters_for_every_tooth():
    for tooth in fdi.PERMANENT_TEETH:
        d = fdi.crown_dimensions(tooth)
        assert d.cervical_mesiodistal_mm < d.mesiodistal_mm
        assert d.cervical_buccolingual_mm < d.buccolingual_mm


def test_neighbours_cross_the_midline_and_stop_at_third_molars():
    assert fdi.neighbours(26) == (25, 27)
    assert fdi.neighbours(45) == (44, 46)
    assert fdi.neighbours(11) == (21, 12)
    assert fdi.neighbours(31) == (41, 32)
    assert fdi.neighbours(48) == (47,)


def test_buccal_sign_is_outwards_from_the_arch():
    # upper jaw: +X is the patient's left, so the left side (2x) is buccal at +X
    assert fdi.buccal_sign(26) == 1 and fdi.buccal_sign(16) == -1
    # lower jaw: +X is the patient's right
    assert fdi.buccal_sign(46) == 1 and fdi.buccal_sign(36) == -1
    assert fdi.is_upper(26) and not fdi.is_upper(36)
