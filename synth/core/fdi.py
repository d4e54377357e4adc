"""FDI (ISO 3950) tooth numbering and the crown-dimension tables every teeth source shares.

A permanent tooth is a two-digit number QP: quadrant Q in 1..4 (1 upper right, 2 upper left,
3 lower left, 4 lower right, the patient's sides) and position P in 1..8 counted from the midline
(1 central incisor ... 8 third molar).

Frames (README, "Frames and units"; millimetres). The *arch frame* of a jaw has its origin at the centroid
of the teeth, +Z occlusal (from the jaw towards the opposing one: down for the upper jaw, up for the
lower one), +Y anterior (towards the central incisors) and +X = Y x Z. A tooth's *local frame* has its
origin at the tooth's centroid and the arch frame's axes. For the posterior teeth a tooth without an
arch (a procedural crown, a single-tooth file) is placed as if its mesiodistal axis were parallel to
+Y (mesial = +Y), so that buccal points along +X or -X as `buccal_sign` says.
"""

from __future__ import annotations

from dataclasses import dataclass

from synth.core.errors import InputError

__all__ = [
    "PERMANENT_TEETH",
    "CrownDimensions",
    "crown_dimensions",
    "tooth_kind",
    "is_upper",
    "buccal_sign",
    "validate_fdi",
    "neighbours",
]

PERMANENT_TEETH: tuple[int, ...] = tuple(q * 10 + p for q in (1, 2, 3, 4) for p in range(1, 9))

_KINDS = {1: "incisor", 2: "incisor", 3: "canine", 4: "premolar", 5: "premolar",
          6: "molar", 7: "molar", 8: "molar"}


@dataclass(frozen=True)
class CrownDimensions:
    """Mean crown dimensions of one tooth type, mm.

    Attributes
    ----------
    mesiodistal_mm, buccolingual_mm, crown_height_mm : float
        Greatest mesiodistal and buccolingual (faciolingual) crown diameters and the cervico-occlusal
        crown length at the buccal side.
    cervical_mesiodistal_mm, cervical_buccolingual_mm : float
        The same diameters at the cervical line.
    """

    mesiodistal_mm: float
    buccolingual_mm: float
    crown_height_mm: float
    cervical_mesiodistal_mm: float
    cervical_buccolingual_mm: float


# Wheeler's Dental Anatomy, Physiology and Occlusion (Nelson, 10th ed.), Table 1-1 "Measurements of
# the teeth": crown length, MD diameter of crown, MD at cervix, labio/buccolingual of crown, at cervix.
# Indexed by (upper?, position).
_WHEELER: dict[tuple[bool, int], tuple[float, float, float, float, float]] = {
    #              crown  MD    MDcerv  BL    BLcerv
    (True, 1):   (10.5, 8.5, 7.0, 7.0, 6.0),
    (True, 2):   (9.0, 6.5, 5.0, 6.0, 5.0),
    (True, 3):   (10.0, 7.5, 5.5, 8.0, 7.0),
    (True, 4):   (8.5, 7.0, 5.0, 9.0, 8.0),
    (True, 5):   (8.5, 7.0, 5.0, 9.0, 8.0),
    (True, 6):   (7.5, 10.0, 8.0, 11.0, 10.0),
    (True, 7):   (7.0, 9.0, 7.0, 11.0, 10.0),
    (True, 8):   (6.5, 8.5, 6.5, 10.0, 9.5),
    (False, 1):  (9.0, 5.0, 3.5, 6.0, 5.3),
    (False, 2):  (9.5, 5.5, 4.0, 6.5, 5.8),
    (False, 3):  (11.0, 7.0, 5.5, 7.5, 7.0),
    (False, 4):  (8.5, 7.0, 5.0, 7.5, 6.5),
    (False, 5):  (8.0, 7.0, 5.0, 8.0, 7.0),
    (False, 6):  (7.5, 11.0, 9.0, 10.5, 9.0),
    (False, 7):  (7.0, 10.5, 8.0, 10.0, 9.0),
    (False, 8):  (7.0, 10.0, 7.5, 9.5, 9.0),
}


def validate_fdi(fdi: int, *, what: str = "FDI number") -> int:
    """Check that `fdi` names a permanent tooth and return it as an int.

    Raises
    ------
    InputError
        If `fdi` is not one of 11-18, 21-28, 31-38, 41-48.
    """
    try:
        value = int(fdi)
    except (TypeError, ValueError):
        raise InputError(f"{what} {fdi!r} is not a number; expected a permanent tooth 11-18, "
                         "21-28, 31-38 or 41-48") from None
    if isinstance(fdi, bool) or isinstance(fdi, float) and fdi != value or value not in PERMANENT_TEETH:
        raise InputError(f"{what} {fdi!r} is not a permanent tooth; expected 11-18, 21-28, "
                         "31-38 or 41-48 (quadrant 1-4, then position 1-8 from the midline)")
    return value


def tooth_kind(fdi: int) -> str:
    """'incisor', 'canine', 'premolar' or 'molar'."""
    return _KINDS[validate_fdi(fdi) % 10]


def is_upper(fdi: int) -> bool:
    """True for the maxillary quadrants 1 and 2."""
    return validate_fdi(fdi) // 10 in (1, 2)


def buccal_sign(fdi: int) -> int:
    """Sign of the local-frame X axis that points buccally (+1 or -1).

    In the arch frame +X = Y x Z points to the patient's left in the upper jaw (Z down) and to the
    patient's right in the lower jaw (Z up); buccal is outwards from the arch.
    """
    quadrant = validate_fdi(fdi) // 10
    return {1: -1, 2: +1, 3: -1, 4: +1}[quadrant]


def crown_dimensions(fdi: int) -> CrownDimensions:
    """Mean crown dimensions of tooth `fdi` from Wheeler's table (left and right are alike).

    References
    ----------
    Nelson SJ. Wheeler's Dental Anatomy, Physiology and Occlusion, 10th ed., Table 1-1.
    """
    fdi = validate_fdi(fdi)
    crown, md, md_c, bl, bl_c = _WHEELER[(is_upper(fdi), fdi % 10)]
    return CrownDimensions(md, bl, crown, md_c, bl_c)


def neighbours(fdi: int) -> tuple[int, ...]:
    """The mesial and distal neighbours of `fdi` in the same jaw, mesial first.

    The central incisors neighbour each other across the midline; third molars have no distal one.
    """
    fdi = validate_fdi(fdi)
    quadrant, position = divmod(fdi, 10)
    if position == 1:
        other_side = {1: 2, 2: 1, 3: 4, 4: 3}[quadrant]
        mesial = other_side * 10 + 1
    else:
        mesial = fdi - 1
    distal = (fdi + 1,) if position < 8 else ()
    return (mesial, *distal)
