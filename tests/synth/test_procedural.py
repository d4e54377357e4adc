"""Tests of the procedural crown generator (`synth.teeth.procedural`)."""

from __future__ import annotations

import json
from functools import lru_cache

import numpy as np
import pytest
from scipy import ndimage
from skimage.feature import peak_local_max

from synth.core.errors import InputError
from synth.core.fdi import buccal_sign, crown_dimensions
from synth.teeth.base import TeethSource
from synth.teeth.procedural import ProceduralSource, procedural_crown, sample_crown_params
from synth.teeth.procedural.surface import crown_geometry

# One tooth of each supported type, plus a mirrored one of each jaw.
TYPES = (26, 27, 36, 37, 24, 25, 34, 35)
MIRRORED = (16, 46)


@lru_cache(maxsize=None)
def _crown(fdi: int, seed: int, **overrides):
    return procedural_crown(fdi, seed=seed, **overrides)


def _sampled(params: dict) -> dict:
    """The overridable part of a Tooth.params record."""
    skip = {"generator", "type", "fdi", "seed", "resolution_mm", "centroid_offset_mm"}
    return {k: v for k, v in params.items() if k not in skip}


def _zmap(mesh, bin_mm: float = 0.15) -> np.ndarray:
    """Top-view height map: the highest vertex per (x, y) bin, small gaps closed."""
    v = mesh.vertices
    ij = np.floor((v[:, :2] - v[:, :2].min(0)) / bin_mm).astype(int)
    z = np.full(ij.max(0) + 1, -np.inf)
    np.maximum.at(z, (ij[:, 0], ij[:, 1]), v[:, 2])
    z = np.where(np.isfinite(z), z, v[:, 2].min())
    return ndimage.grey_closing(z, size=3)


def _count_cusps(mesh, bin_mm: float = 0.15) -> int:
    z = _zmap(mesh, bin_mm)
    peaks = peak_local_max(z, min_distance=int(1.0 / bin_mm),
                           threshold_abs=z.min() + 0.25 * np.ptp(z), exclude_border=False)
    return len(peaks)


@pytest.mark.parametrize("fdi", TYPES + MIRRORED)
def test_crown_is_watertight_with_positive_volume_and_consistent_winding(fdi):
    mesh = _crown(fdi, 0).mesh
    assert mesh.is_watertight
    assert mesh.is_winding_consistent
    assert mesh.volume > 100.0          # mm^3; real premolar crowns are ~200, molars ~400
    assert len(mesh.vertices) < 300_000


@pytest.mark.parametrize("fdi", TYPES)
def test_crown_dimensions_are_within_15_percent_of_wheeler(fdi):
    dims = crown_dimensions(fdi)
    for seed in range(3):
        tooth = _crown(fdi, seed)
        bl, md, height = tooth.extents_mm
        assert abs(bl / dims.buccolingual_mm - 1.0) < 0.15, (seed, bl)
        assert abs(md / dims.mesiodistal_mm - 1.0) < 0.15, (seed, md)
        # The crown is cut at the gingival margin above the CEJ, so it is shorter than Wheeler's
        # CEJ-to-cusp crown length: 60-100% of it (the real SSM crowns: 70-99%).
        assert 0.6 < height / dims.crown_height_mm < 1.0, (seed, height)


def test_same_seed_gives_byte_identical_mesh():
    a = procedural_crown(36, seed=7)
    b = procedural_crown(36, seed=7)
    assert a.mesh.vertices.tobytes() == b.mesh.vertices.tobytes()
    assert a.mesh.faces.tobytes() == b.mesh.faces.tobytes()
    assert a.params == b.params


def test_different_seeds_give_different_individuals():
    a, b = _crown(26, 0), _crown(26, 1)
    assert a.params["cusps"] != b.params["cusps"]
    assert not np.allclose(a.extents_mm, b.extents_mm, atol=0.05)


def test_params_hold_the_seed_and_are_json_serialisable():
    tooth = _crown(25, 0)
    assert tooth.params["seed"] == 0 and tooth.seed == 0 and tooth.params["fdi"] == 25
    assert json.loads(json.dumps(tooth.params)) == tooth.params
    assert tooth.source == "procedural"


@pytest.mark.parametrize("fdi", (26, 36, 25))
def test_origin_is_the_volume_centroid(fdi):
    mesh = _crown(fdi, 0).mesh
    np.testing.assert_allclose(mesh.center_mass, 0.0, atol=1e-9)


@pytest.mark.parametrize("fdi", (26, 46, 34))
def test_occlusal_side_is_up_and_cap_is_down(fdi):
    tooth = _crown(fdi, 0)
    mesh = tooth.mesh
    z = mesh.triangles_center[:, 2]
    lo, hi = z.min(), z.max()
    top = z > hi - 0.3 * (hi - lo)
    bottom = z < lo + 0.05 * (hi - lo)
    area = mesh.area_faces
    assert (mesh.face_normals[top, 2] * area[top]).sum() / area[top].sum() > 0.4
    assert (mesh.face_normals[bottom, 2] * area[bottom]).sum() / area[bottom].sum() < -0.7
    # Every cusp tip (canonical frame -> local) lies in the top 30% of the crown.
    offset = np.array(tooth.params["centroid_offset_mm"])
    for name, (cx, cy, cz, *_) in crown_geometry(tooth.params).cusps.items():
        if name == "C":                 # the cusp of Carabelli sits on the palatal wall
            continue
        assert cz - offset[2] > hi - 0.3 * (hi - lo) - tooth.params["wear_mm"]


def test_buccal_side_follows_buccal_sign():
    # The mesiobuccal cusp tip of the params maps to +X * buccal_sign, and the mesh has it there.
    for fdi in (26, 16, 36, 46):
        tooth = _crown(fdi, 0)
        geometry = crown_geometry(tooth.params)
        offset = np.array(tooth.params["centroid_offset_mm"])
        mb_x = geometry.cusps["MB"][0] * buccal_sign(fdi) - offset[0]
        top = tooth.mesh.vertices[tooth.mesh.vertices[:, 2] > tooth.mesh.vertices[:, 2].max() - 1.5]
        assert np.sign(mb_x) == buccal_sign(fdi)
        # and the mesh really has cusp material there
        near = np.hypot(top[:, 0] - mb_x, top[:, 1] - (geometry.cusps["MB"][1] - offset[1])) < 0.8
        assert near.any()


@pytest.mark.parametrize(("fdi", "overrides", "expected"), [
    (26, (("carabelli", False),), 4),
    (16, (("carabelli", False),), 4),
    (36, (), 5),
    (46, (), 5),
    (37, (), 4),
    (25, (), 2),
    (24, (), 2),
    (35, (("three_cusp", True),), 3),
    (35, (("three_cusp", False),), 2),
])
def test_occlusal_surface_has_the_right_number_of_cusps(fdi, overrides, expected):
    for seed in range(3):
        mesh = _crown(fdi, seed, **dict(overrides)).mesh
        assert _count_cusps(mesh) == expected, seed


def test_carabelli_cusp_bulges_the_mesiopalatal_wall():
    params = _sampled(sample_crown_params(26, seed=2))
    params.update(carabelli=True)
    with_c = procedural_crown(26, seed=2, **params)
    params.update(carabelli=False)
    without = procedural_crown(26, seed=2, **params)
    assert with_c.mesh.volume > without.mesh.volume
    # Palatal (-X for 26) extent over the mesial half is larger with the cusp.
    def palatal_reach(tooth):
        v = tooth.mesh.vertices + tooth.params["centroid_offset_mm"]
        return -v[v[:, 1] > 0.0, 0].min()
    assert palatal_reach(with_c) > palatal_reach(without) + 0.15


def _surface_z(mesh, xy: np.ndarray) -> np.ndarray:
    origins = np.c_[xy, np.full(len(xy), 50.0)]
    directions = np.tile([0.0, 0.0, -1.0], (len(xy), 1))
    locations, index_ray, _ = mesh.ray.intersects_location(origins, directions, multiple_hits=False)
    z = np.full(len(xy), np.nan)
    z[index_ray] = locations[:, 2]
    return z


def _central_groove_depth(tooth) -> float:
    """Depth of the central groove below its V rims, measured on the mesh (mean along it)."""
    geometry = crown_geometry(tooth.params)
    line, _, _ = geometry.grooves[0]          # the central groove comes first in every table
    offset = np.array(tooth.params["centroid_offset_mm"])
    sign = buccal_sign(tooth.fdi)
    half = 0.5 * tooth.params["fissure_width_mm"]
    depths = []
    for a, b in zip(line[:-1], line[1:]):
        d = b - a
        normal = np.array([-d[1], d[0]]) / np.hypot(*d)
        for t in (0.4, 0.5, 0.6):
            p = a + t * d
            pts = np.array([p, p + normal * (half + 0.05), p - normal * (half + 0.05)])
            pts = np.c_[pts[:, 0] * sign - offset[0], pts[:, 1] - offset[1]]
            z = _surface_z(tooth.mesh, pts)
            depths.append(0.5 * (z[1] + z[2]) - z[0])
    return float(np.nanmean(depths))


def test_fissure_depth_on_the_mesh_tracks_the_sampled_depth():
    params = _sampled(sample_crown_params(36, seed=3))
    shallow = procedural_crown(36, seed=3, **{**params, "fissure_depth_mm": 0.4})
    deep = procedural_crown(36, seed=3, **{**params, "fissure_depth_mm": 0.9})
    d_shallow, d_deep = _central_groove_depth(shallow), _central_groove_depth(deep)
    assert 0.25 < d_shallow < 0.7
    assert 0.6 < d_deep < 1.2
    assert 0.5 - 0.2 < d_deep - d_shallow < 0.5 + 0.2


def test_sampled_fissures_are_in_the_anatomical_range():
    for seed in range(20):
        p = sample_crown_params(26, seed=seed)
        assert 0.3 <= p["fissure_depth_mm"] <= 1.0
        assert 0.2 <= p["fissure_width_mm"] <= 0.5


def test_left_and_right_crowns_are_mirror_images_in_x():
    right = _crown(26, 0)
    left = procedural_crown(16, seed=0, **_sampled(right.params))
    np.testing.assert_allclose(left.mesh.vertices * [-1.0, 1.0, 1.0], right.mesh.vertices,
                               atol=1e-9)
    assert left.mesh.volume == pytest.approx(right.mesh.volume, rel=1e-9)


def test_source_follows_the_teeth_source_protocol():
    source = ProceduralSource()
    assert isinstance(source, TeethSource)
    assert source.spec == "procedural"
    assert {14, 15, 16, 17, 24, 25, 26, 27, 34, 35, 36, 37, 44, 45, 46, 47} <= set(source.available())
    tooth = source.sample(45, 1)
    assert tooth.fdi == 45 and tooth.seed == 1 and tooth.watertight


def test_unsupported_tooth_raises_input_error():
    with pytest.raises(InputError, match="not supported by the procedural source"):
        procedural_crown(11, seed=0)
    with pytest.raises(InputError, match="not a permanent tooth"):
        procedural_crown(99, seed=0)
    with pytest.raises(InputError, match="not supported"):
        ProceduralSource().sample(18, 0)


def test_bad_override_seed_or_resolution_raises_input_error():
    with pytest.raises(InputError, match="unknown procedural crown parameter 'cusp_count'"):
        procedural_crown(26, seed=0, cusp_count=3)
    with pytest.raises(InputError, match="'wear_mm' is -1"):
        procedural_crown(26, seed=0, wear_mm=-1.0)
    with pytest.raises(InputError, match="expected True or False"):
        procedural_crown(26, seed=0, carabelli=1)
    with pytest.raises(InputError, match="seed is -3"):
        procedural_crown(26, seed=-3)
    with pytest.raises(InputError, match="resolution_mm is 1.0"):
        procedural_crown(26, seed=0, resolution_mm=1.0)


def test_tooth_centroid_is_the_volume_centroid_and_falls_back_for_open_meshes():
    import trimesh

    from synth.teeth.base import tooth_centroid

    # an L-shaped solid far from the origin: volume centroid known analytically
    a = trimesh.creation.box(extents=[2.0, 1.0, 1.0])
    a.apply_translation([1.0, 0.5, 0.5])
    b = trimesh.creation.box(extents=[1.0, 2.0, 1.0])
    b.apply_translation([0.5, 2.0, 0.5])
    solid = trimesh.util.concatenate([a, b])  # two closed boxes, volumes 2 and 2
    solid.apply_translation([500.0, -300.0, 200.0])
    expected = (2.0 * np.array([1.0, 0.5, 0.5]) + 2.0 * np.array([0.5, 2.0, 0.5])) / 4.0
    np.testing.assert_allclose(tooth_centroid(solid), expected + [500.0, -300.0, 200.0], atol=1e-9)
    crown = ProceduralSource().sample(26, 3).mesh
    crown.apply_translation([0.3, -0.2, 0.1])
    np.testing.assert_allclose(tooth_centroid(crown), crown.center_mass, atol=1e-9)
    open_crown = trimesh.Trimesh(crown.vertices, crown.faces[:-10], process=False)
    np.testing.assert_allclose(tooth_centroid(open_crown), open_crown.centroid)
