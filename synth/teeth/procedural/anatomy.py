"""Procedural crowns, stage 1: per-type anatomy tables and the seeded sampling of one individual.

Everything here is in the *canonical crown frame*: x buccal, y mesial, z occlusal, mm, with z = 0 at
the cemento-enamel junction (CEJ) on the buccal side. `surface` builds the mesh in that frame and
`crown` mirrors it into the tooth's local frame (`synth.core.fdi`).

Positions of cusp tips and groove landmarks are *normalised*: u in [-1, 1] across the crown
buccolingually (+1 the buccal height of contour, -1 the lingual one) and v in [-1, 1] mesiodistally
(+1 mesial). Cusp heights are fractions of the buccal crown length (CEJ to cusp tip).

References
----------
Nelson SJ. Wheeler's Dental Anatomy, Physiology and Occlusion, 10th ed. Elsevier, 2015: chapters 9
("The permanent maxillary premolars") to 11 ("The permanent mandibular molars") for the cusp counts,
their relative sizes and heights, the groove patterns and the heights of contour; Table 1-1 (via
`synth.core.fdi.crown_dimensions`) for the crown dimensions.
Ash MM, Nelson SJ. Wheeler's Dental Anatomy, Physiology and Occlusion, 8th ed. Saunders, 2003
(the same chapters; cusp of Carabelli in about 40% of upper first molars in European populations;
3-cusp "Y" form of the lower second premolar about as common as the 2-cusp forms).
Gingival margin: about 0.5-2 mm coronal to the CEJ in a healthy adult (Wheeler, chapter 5), which is
where intraoral scans, and so the SSM crowns, are cut.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from synth.core import fdi as _fdi
from synth.core.errors import InputError

__all__ = ["TypeAnatomy", "ANATOMY", "SUPPORTED_TEETH", "anatomy_for", "sample_params",
           "GENERATOR_VERSION"]

GENERATOR_VERSION = "procedural-1"


@dataclass(frozen=True)
class TypeAnatomy:
    """The mean morphology of one tooth type (both sides of the arch).

    Attributes
    ----------
    name : str
        E.g. 'upper_first_molar'.
    cusps : dict[str, tuple[float, float, float, float, float]]
        Cusp name -> (u, v, height, tip_radius_mm, slope): normalised tip position, tip height as a
        fraction of the crown length, radius of the rounded tip, and the cusp incline (tan of its
        inclination).
    optional_cusps : dict[str, str]
        Cusp name -> the boolean parameter that says whether this individual has it.
    variants : dict[str, tuple[str, ...]]
        For types with alternative forms: form name -> the cusps present in it (others are dropped).
    landmarks : dict[str, tuple[dict[str, float], float | None, float | None]]
        Groove landmark -> (cusp weights, fixed u or None, fixed v or None): the weighted mean of the
        cusp tips, with u or v then replaced where given (groove ends on the outline, pits near the
        marginal ridges).
    grooves : tuple[tuple[tuple[str, ...], float, str], ...]
        (landmark names of the polyline, depth factor, variant or '' for all).
    ridges : tuple[tuple[tuple[str | tuple[float, float], ...], str, str], ...]
        (points, kind, variant): a ridge polyline through cusp tips and normalised (u, v) points; kind
        'marginal' or 'oblique' picks how far its middle sits below the cusps it joins.
    outline_n : float
        Superellipse exponent of the occlusal outline (2 ellipse, larger boxier).
    shear : float
        Mesial shift of the buccal half against the lingual one (the rhomboid of upper molars).
    taper : float
        Relative buccolingual widening towards mesial (crowns converge distally).
    hoc : tuple[float, float, float]
        Heights of contour (buccal, lingual, proximal) as fractions of the exposed crown (0 at the
        gingival cut, 1 at the highest cusp tip).
    convergence : tuple[float, float, float]
        Half-width at cusp-tip level over the half-width at the height of contour (buccal, lingual,
        proximal): how much the walls converge occlusally.
    cut_mm : float
        Mean height of the gingival cut above the CEJ, tuned so that height over width matches the
        IOS-segmented crowns of the sjtu-teeth SSM (1.0-2.6 mm; anatomically 0.5-2 mm).
    cervical_curve_mm : float
        How much higher the cut lies interproximally than at the buccal and lingual sides.
    probabilities : dict[str, float]
        Probability of each optional feature (boolean parameters).
    """

    name: str
    cusps: dict[str, tuple[float, float, float, float, float]]
    landmarks: dict[str, tuple[dict[str, float], float | None, float | None]]
    grooves: tuple[tuple[tuple[str, ...], float, str], ...]
    ridges: tuple[tuple[tuple, str, str], ...]
    outline_n: float
    shear: float
    taper: float
    hoc: tuple[float, float, float]
    convergence: tuple[float, float, float]
    cut_mm: float
    cervical_curve_mm: float
    optional_cusps: dict[str, str] = field(default_factory=dict)
    variants: dict[str, tuple[str, ...]] = field(default_factory=dict)
    probabilities: dict[str, float] = field(default_factory=dict)


def _lm(weights: dict[str, float], u: float | None = None, v: float | None = None):
    return (weights, u, v)


# Upper first molar (Wheeler ch. 10): four major cusps, MP the largest and longest, MB and DB next, DP
# the smallest; the oblique ridge joins MP and DB; the lingual cusps lie distal of the buccal ones
# (rhomboid outline, acute MB and DP angles); Carabelli cusp on the mesiopalatal surface of MP,
# 1.5-2 mm below its tip. Central fossa mesial of the oblique ridge, distal fossa distal of it.
_UPPER_MOLAR_LANDMARKS = {
    "CF": _lm({"MB": 1, "DB": 1, "MP": 2}),
    "MTF": _lm({"MB": 1, "MP": 1}, v=0.66),
    "DF": _lm({"DB": 1, "DP": 1, "MP": 0.5}),
    "DTF": _lm({"DB": 1, "DP": 1}, v=-0.68),
    "B_END": _lm({"MB": 1, "DB": 1}, u=1.08),
    "L_END": _lm({"MP": 1, "DP": 1.3}, u=-1.08),
    "MTF_B": _lm({"MB": 1}, v=0.82),
    "MTF_L": _lm({"MP": 1}, v=0.80),
    "DTF_B": _lm({"DB": 1}, v=-0.84),
    "C_GROOVE_M": _lm({"MP": 1, "C": 1}, v=0.75),
    "C_GROOVE_D": _lm({"MP": 1, "C": 1.4}, v=-0.05),
}
_UPPER_MOLAR_GROOVES = (
    (("MTF", "CF"), 1.0, ""),                  # central groove
    (("CF", "B_END"), 0.9, ""),                # buccal groove
    (("CF", "DF"), 0.45, ""),                  # transverse groove of the oblique ridge
    (("DTF", "DF", "L_END"), 0.9, ""),         # distal oblique groove, lingual groove
    (("MTF", "MTF_B"), 0.5, ""),               # supplementary grooves of the triangular fossae
    (("MTF", "MTF_L"), 0.45, ""),
    (("DTF", "DTF_B"), 0.4, ""),
    (("C_GROOVE_M", "C_GROOVE_D"), 0.6, "carabelli"),
)
_UPPER_MOLAR_RIDGES = (
    (("MB", (0.25, 0.86), (-0.2, 0.86), "MP"), "marginal", ""),
    (("DB", (0.2, -0.86), (-0.25, -0.86), "DP"), "marginal", ""),
    (("MP", "DB"), "oblique", ""),
)

# Lower molars (Wheeler ch. 11): lingual cusps higher and more pointed than the buccal ones (which
# are functional and rounder); first molar: MB, DB, D on the buccal side, ML, DL on the lingual side,
# central groove with mesiobuccal, distobuccal and lingual branches; second molar: four cusps and a
# cross ("+") groove pattern.
_LOWER_FIRST_MOLAR_LANDMARKS = {
    "MTF": _lm({"MB": 1, "ML": 1}, v=0.68),
    "CF": _lm({"MB": 1, "DB": 1.2, "ML": 1, "DL": 1.2}),
    "CP2": _lm({"DB": 1, "D": 1, "DL": 1.5}),
    "DTF": _lm({"D": 1, "DL": 1}, v=-0.72),
    "MB_END": _lm({"MB": 1, "DB": 1}, u=1.08),
    "DB_END": _lm({"DB": 1, "D": 1}, u=1.08),
    "L_END": _lm({"ML": 1, "DL": 1}, u=-1.08),
    "MTF_B": _lm({"MB": 1}, v=0.82),
    "MTF_L": _lm({"ML": 1}, v=0.82),
}
_LOWER_FIRST_MOLAR_GROOVES = (
    (("MTF", "CF", "CP2", "DTF"), 1.0, ""),
    (("CF", "MB_END"), 0.85, ""),
    (("CP2", "DB_END"), 0.7, ""),
    (("CF", "L_END"), 0.8, ""),
    (("MTF", "MTF_B"), 0.45, ""),
    (("MTF", "MTF_L"), 0.45, ""),
)
_LOWER_FIRST_MOLAR_RIDGES = (
    (("MB", (0.25, 0.88), (-0.25, 0.88), "ML"), "marginal", ""),
    (("D", (0.15, -0.9), (-0.25, -0.88), "DL"), "marginal", ""),
)

_LOWER_SECOND_MOLAR_LANDMARKS = {
    "MTF": _lm({"MB": 1, "ML": 1}, v=0.66),
    "CF": _lm({"MB": 1, "DB": 1, "ML": 1, "DL": 1}),
    "DTF": _lm({"DB": 1, "DL": 1}, v=-0.68),
    "B_END": _lm({"MB": 1, "DB": 1}, u=1.08),
    "L_END": _lm({"ML": 1, "DL": 1}, u=-1.08),
    "MTF_B": _lm({"MB": 1}, v=0.82),
    "DTF_L": _lm({"DL": 1}, v=-0.82),
}
_LOWER_SECOND_MOLAR_GROOVES = (
    (("MTF", "CF", "DTF"), 1.0, ""),
    (("CF", "B_END"), 0.85, ""),
    (("CF", "L_END"), 0.8, ""),
    (("MTF", "MTF_B"), 0.45, ""),
    (("DTF", "DTF_L"), 0.4, ""),
)
_LOWER_SECOND_MOLAR_RIDGES = (
    (("MB", (0.25, 0.88), (-0.25, 0.88), "ML"), "marginal", ""),
    (("DB", (0.25, -0.88), (-0.25, -0.88), "DL"), "marginal", ""),
)

# Premolars (Wheeler ch. 9-10). Upper: buccal and palatal cusp, the buccal about 1 mm longer on the
# first premolar and nearly equal on the second; central groove between mesial and distal pits.
# Lower first: a large buccal cusp over the centre and a small, nonfunctional lingual cusp joined by
# a transverse ridge, a mesiolingual groove. Lower second: 2-cusp (H/U) or 3-cusp (Y) form.
_PREMOLAR_LANDMARKS = {
    "MP": _lm({"B": 1, "P": 1}, v=0.52),
    "DP": _lm({"B": 1, "P": 1}, v=-0.52),
    "C": _lm({"B": 1, "P": 1}),
    "MP_B": _lm({"B": 1}, v=0.74),
    "DP_B": _lm({"B": 1}, v=-0.74),
}
_PREMOLAR_GROOVES = (
    (("MP", "C", "DP"), 1.0, ""),
    (("MP", "MP_B"), 0.45, ""),
    (("DP", "DP_B"), 0.45, ""),
)
_PREMOLAR_RIDGES = (
    (("B", (0.2, 0.84), (-0.2, 0.84), "P"), "marginal", ""),
    (("B", (0.2, -0.84), (-0.2, -0.84), "P"), "marginal", ""),
)

_LOWER_FIRST_PREMOLAR_LANDMARKS = {
    "MF": _lm({"B": 1, "L": 1.3}, v=0.42),
    "DF": _lm({"B": 1, "L": 1.3}, v=-0.42),
    "ML_END": _lm({"L": 1}, u=-1.05, v=0.4),
}
_LOWER_FIRST_PREMOLAR_GROOVES = (
    (("ML_END", "MF"), 0.7, ""),
)
_LOWER_FIRST_PREMOLAR_RIDGES = (
    (("B", (0.05, 0.8), (-0.4, 0.72), "L"), "marginal", ""),
    (("B", (0.05, -0.8), (-0.4, -0.72), "L"), "marginal", ""),
)

_LOWER_SECOND_PREMOLAR_LANDMARKS = {
    "MP": _lm({"B": 1, "L": 1}, v=0.52),
    "DP": _lm({"B": 1, "L": 1}, v=-0.52),
    "C": _lm({"B": 1, "L": 1}),
    "YP": _lm({"B": 1.6, "ML": 1, "DL": 1}),
    "YM": _lm({"B": 1, "ML": 1}, v=0.56),
    "YD": _lm({"B": 1, "DL": 1}, v=-0.56),
    "YL": _lm({"ML": 1, "DL": 1}, u=-1.08),
}
_LOWER_SECOND_PREMOLAR_GROOVES = (
    (("MP", "C", "DP"), 1.0, "two_cusp"),
    (("YM", "YP", "YD"), 1.0, "three_cusp"),
    (("YP", "YL"), 0.85, "three_cusp"),
)
_LOWER_SECOND_PREMOLAR_RIDGES = (
    (("B", (0.2, 0.84), (-0.2, 0.84), "L"), "marginal", "two_cusp"),
    (("B", (0.2, -0.84), (-0.2, -0.84), "L"), "marginal", "two_cusp"),
    (("B", (0.2, 0.84), (-0.25, 0.8), "ML"), "marginal", "three_cusp"),
    (("B", (0.2, -0.84), (-0.25, -0.8), "DL"), "marginal", "three_cusp"),
)

ANATOMY: dict[str, TypeAnatomy] = {
    "upper_first_molar": TypeAnatomy(
        name="upper_first_molar",
        cusps={"MB": (0.50, 0.48, 0.97, 0.91, 1.08), "DB": (0.52, -0.36, 0.93, 0.84, 1.08),
               "MP": (-0.42, 0.22, 1.00, 1.19, 0.98), "DP": (-0.46, -0.50, 0.88, 0.70, 1.08),
               "C": (-0.86, 0.45, 0.66, 0.56, 1.26)},
        optional_cusps={"C": "carabelli"},
        landmarks=_UPPER_MOLAR_LANDMARKS, grooves=_UPPER_MOLAR_GROOVES, ridges=_UPPER_MOLAR_RIDGES,
        outline_n=2.4, shear=0.12, taper=0.06, hoc=(0.3, 0.45, 0.55), convergence=(0.8, 0.78, 0.86),
        cut_mm=1.6, cervical_curve_mm=1.2, probabilities={"carabelli": 0.4}),
    "upper_second_molar": TypeAnatomy(
        name="upper_second_molar",
        cusps={"MB": (0.50, 0.46, 1.00, 0.91, 1.08), "DB": (0.48, -0.40, 0.90, 0.77, 1.08),
               "MP": (-0.40, 0.20, 1.00, 1.19, 0.98), "DP": (-0.44, -0.52, 0.76, 0.56, 1.13),
               "C": (-0.86, 0.42, 0.64, 0.49, 1.26)},
        optional_cusps={"C": "carabelli"},
        landmarks=_UPPER_MOLAR_LANDMARKS, grooves=_UPPER_MOLAR_GROOVES, ridges=_UPPER_MOLAR_RIDGES,
        outline_n=2.3, shear=0.16, taper=0.12, hoc=(0.3, 0.45, 0.55), convergence=(0.8, 0.76, 0.84),
        cut_mm=1.0, cervical_curve_mm=1.0, probabilities={"carabelli": 0.1}),
    "lower_first_molar": TypeAnatomy(
        name="lower_first_molar",
        cusps={"MB": (0.52, 0.55, 0.90, 0.91, 0.93), "DB": (0.56, -0.05, 0.88, 0.91, 0.93),
               "D": (0.46, -0.64, 0.84, 0.70, 0.98), "ML": (-0.52, 0.48, 1.00, 0.91, 1.13),
               "DL": (-0.52, -0.32, 0.97, 0.84, 1.13)},
        landmarks=_LOWER_FIRST_MOLAR_LANDMARKS, grooves=_LOWER_FIRST_MOLAR_GROOVES,
        ridges=_LOWER_FIRST_MOLAR_RIDGES,
        outline_n=2.4, shear=0.0, taper=0.04, hoc=(0.3, 0.45, 0.55), convergence=(0.72, 0.82, 0.84),
        cut_mm=1.8, cervical_curve_mm=1.2),
    "lower_second_molar": TypeAnatomy(
        name="lower_second_molar",
        cusps={"MB": (0.52, 0.48, 0.90, 0.91, 0.93), "DB": (0.52, -0.45, 0.86, 0.84, 0.93),
               "ML": (-0.52, 0.48, 1.00, 0.91, 1.13), "DL": (-0.52, -0.45, 0.95, 0.84, 1.13)},
        landmarks=_LOWER_SECOND_MOLAR_LANDMARKS, grooves=_LOWER_SECOND_MOLAR_GROOVES,
        ridges=_LOWER_SECOND_MOLAR_RIDGES,
        outline_n=2.5, shear=0.0, taper=0.05, hoc=(0.3, 0.45, 0.55), convergence=(0.72, 0.82, 0.84),
        cut_mm=1.2, cervical_curve_mm=1.0),
    "upper_first_premolar": TypeAnatomy(
        name="upper_first_premolar",
        cusps={"B": (0.45, 0.00, 1.00, 0.77, 1.26), "P": (-0.45, 0.04, 0.86, 0.77, 1.20)},
        landmarks=_PREMOLAR_LANDMARKS, grooves=_PREMOLAR_GROOVES, ridges=_PREMOLAR_RIDGES,
        outline_n=2.3, shear=0.0, taper=0.0, hoc=(0.3, 0.45, 0.55), convergence=(0.8, 0.76, 0.74),
        cut_mm=1.9, cervical_curve_mm=1.3),
    "upper_second_premolar": TypeAnatomy(
        name="upper_second_premolar",
        cusps={"B": (0.45, 0.00, 1.00, 0.84, 1.20), "P": (-0.45, 0.03, 0.93, 0.84, 1.20)},
        landmarks=_PREMOLAR_LANDMARKS, grooves=_PREMOLAR_GROOVES, ridges=_PREMOLAR_RIDGES,
        outline_n=2.3, shear=0.0, taper=0.0, hoc=(0.3, 0.45, 0.55), convergence=(0.8, 0.78, 0.74),
        cut_mm=2.6, cervical_curve_mm=1.3),
    "lower_first_premolar": TypeAnatomy(
        name="lower_first_premolar",
        cusps={"B": (0.25, 0.00, 1.00, 0.84, 1.6), "L": (-0.55, 0.00, 0.72, 0.45, 1.3)},
        landmarks=_LOWER_FIRST_PREMOLAR_LANDMARKS, grooves=_LOWER_FIRST_PREMOLAR_GROOVES,
        ridges=_LOWER_FIRST_PREMOLAR_RIDGES,
        outline_n=2.1, shear=0.0, taper=0.0, hoc=(0.3, 0.45, 0.55), convergence=(0.66, 0.88, 0.74),
        cut_mm=1.7, cervical_curve_mm=1.3),
    "lower_second_premolar": TypeAnatomy(
        name="lower_second_premolar",
        cusps={"B": (0.38, 0.00, 1.00, 0.84, 1.20), "L": (-0.50, 0.00, 0.84, 0.77, 1.20),
               "ML": (-0.48, 0.36, 0.86, 0.63, 1.26), "DL": (-0.50, -0.40, 0.78, 0.56, 1.26)},
        variants={"two_cusp": ("B", "L"), "three_cusp": ("B", "ML", "DL")},
        landmarks=_LOWER_SECOND_PREMOLAR_LANDMARKS, grooves=_LOWER_SECOND_PREMOLAR_GROOVES,
        ridges=_LOWER_SECOND_PREMOLAR_RIDGES,
        outline_n=2.2, shear=0.0, taper=0.0, hoc=(0.3, 0.45, 0.55), convergence=(0.7, 0.84, 0.74),
        cut_mm=2.4, cervical_curve_mm=1.3, probabilities={"three_cusp": 0.55}),
}

_TYPE_BY_POSITION = {(True, 4): "upper_first_premolar", (True, 5): "upper_second_premolar",
                     (True, 6): "upper_first_molar", (True, 7): "upper_second_molar",
                     (False, 4): "lower_first_premolar", (False, 5): "lower_second_premolar",
                     (False, 6): "lower_first_molar", (False, 7): "lower_second_molar"}

SUPPORTED_TEETH: tuple[int, ...] = tuple(sorted(q * 10 + p for q in (1, 2, 3, 4) for p in (4, 5, 6, 7)))


def anatomy_for(fdi: int) -> TypeAnatomy:
    """The anatomy table of tooth `fdi`.

    Raises
    ------
    InputError
        If `fdi` is not a permanent tooth, or not a premolar or first/second molar.
    """
    value = _fdi.validate_fdi(fdi)
    key = (_fdi.is_upper(value), value % 10)
    if key not in _TYPE_BY_POSITION:
        raise InputError(
            f"FDI {fdi!r} is not supported by the procedural source; expected a premolar or a first "
            f"or second molar ({', '.join(map(str, SUPPORTED_TEETH))}); use the 'ssm:PATH' source "
            "for incisors, canines and third molars")
    return ANATOMY[_TYPE_BY_POSITION[key]]


def _rounded(x: float, digits: int = 6) -> float:
    return float(round(float(x), digits))


def sample_params(fdi: int, rng: np.random.Generator) -> dict:
    """Sample every shape parameter of one individual of tooth `fdi`.

    Parameters
    ----------
    fdi : int
        FDI number of a supported tooth (`SUPPORTED_TEETH`).
    rng : numpy.random.Generator
        The individual's generator; the draws are made in a fixed order, so one seed gives one
        individual.

    Returns
    -------
    dict
        JSON-serialisable parameters (floats, ints, bools, strings, nested dicts): crown dimensions
        (mm), outline and profile shape, per-cusp tip position/height/radius/slope, fissure depth
        and width, pit depth, wear, and the optional features. `surface.crown_mesh` reads it.

    Raises
    ------
    InputError
        If `fdi` is not supported (see `anatomy_for`).
    """
    anatomy = anatomy_for(fdi)
    dims = _fdi.crown_dimensions(fdi)
    # Size varies as one common factor plus a per-dimension part: about 5-6% per dimension in all.
    size = 1.0 + 0.04 * np.clip(rng.standard_normal(), -2.0, 2.0)
    per_dim = 1.0 + 0.03 * np.clip(rng.standard_normal(5), -2.0, 2.0)
    params: dict = {
        "generator": GENERATOR_VERSION,
        "type": anatomy.name,
        "mesiodistal_mm": _rounded(dims.mesiodistal_mm * size * per_dim[0]),
        "buccolingual_mm": _rounded(dims.buccolingual_mm * size * per_dim[1]),
        "crown_length_mm": _rounded(dims.crown_height_mm * size * per_dim[2]),
        "cervical_mesiodistal_mm": _rounded(dims.cervical_mesiodistal_mm * size * per_dim[3]),
        "cervical_buccolingual_mm": _rounded(dims.cervical_buccolingual_mm * size * per_dim[4]),
        "cut_mm": _rounded(anatomy.cut_mm * (1.0 + 0.12 * rng.standard_normal())),
        "cervical_curve_mm": _rounded(anatomy.cervical_curve_mm * rng.uniform(0.6, 1.4)),
        "outline_n": _rounded(anatomy.outline_n * rng.uniform(0.93, 1.07)),
        "shear": _rounded(anatomy.shear + 0.03 * rng.standard_normal()),
        "taper": _rounded(anatomy.taper + 0.02 * rng.standard_normal()),
        "hoc_buccal": _rounded(anatomy.hoc[0] + 0.03 * rng.standard_normal()),
        "hoc_lingual": _rounded(anatomy.hoc[1] + 0.04 * rng.standard_normal()),
        "hoc_proximal": _rounded(anatomy.hoc[2] + 0.04 * rng.standard_normal()),
        "convergence_buccal": _rounded(anatomy.convergence[0] * rng.uniform(0.96, 1.04)),
        "convergence_lingual": _rounded(anatomy.convergence[1] * rng.uniform(0.96, 1.04)),
        "convergence_proximal": _rounded(anatomy.convergence[2] * rng.uniform(0.97, 1.03)),
        "fissure_depth_mm": _rounded(rng.uniform(0.35, 0.9)),
        "fissure_width_mm": _rounded(rng.uniform(0.22, 0.45)),
        "pit_depth_mm": _rounded(rng.uniform(0.15, 0.45)),
        "valley_softness_mm": _rounded(rng.uniform(0.06, 0.16)),
        "marginal_drop_mm": _rounded(rng.uniform(0.9, 1.5)),
        "oblique_drop_mm": _rounded(rng.uniform(0.5, 1.0)),
        "shoulder_mm": _rounded(rng.uniform(0.4, 0.7)),
        "wear_mm": _rounded(rng.uniform(0.0, 0.5)),
        "dome_mm": _rounded(rng.uniform(0.15, 0.45)),
        "cusp_elongation": _rounded(rng.uniform(1.0, 1.15)),
        "groove_valley_depth_mm": _rounded(rng.uniform(0.15, 0.35)),
        "groove_valley_width_mm": _rounded(rng.uniform(1.2, 2.0)),
        "groove_wiggle_mm": _rounded(rng.uniform(0.03, 0.12)),
        "wall_groove_depth_mm": _rounded(rng.uniform(0.1, 0.3)),
        "carabelli_size_mm": _rounded(rng.uniform(0.35, 0.8)),
        "detail_seed": int(rng.integers(0, 2**31 - 1)),
    }
    for flag, probability in anatomy.probabilities.items():
        params[flag] = bool(rng.random() < probability)
    cusps = {}
    for name, (u, v, height, radius, slope) in anatomy.cusps.items():
        jitter = rng.standard_normal(5)
        cusps[name] = {
            "u": _rounded(u + 0.03 * jitter[0]),
            "v": _rounded(v + 0.03 * jitter[1]),
            "height": _rounded(height + 0.025 * jitter[2]),
            "tip_radius_mm": _rounded(radius * (1.0 + 0.1 * jitter[3])),
            "slope": _rounded(slope * (1.0 + 0.07 * jitter[4])),
        }
    params["cusps"] = cusps
    return params
