"""Single-tooth mesh files: reading, units, capping, the ios: source, and fuzzing of the readers."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import trimesh
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from synth.core.errors import InputError
from synth.core.meshio import load_mesh, units_scale
from synth.teeth.base import TeethSource, Tooth
from synth.teeth.cap import cap_boundaries, largest_component
from synth.teeth.files import IOSSource, fdi_from_filename
from synth.teeth.jaw import load_jaw_scan

FORMATS = ("stl", "obj", "ply", "off")


def sphere_mm() -> trimesh.Trimesh:
    """Icosphere of radius 5 mm: area and volume are known to mesh precision."""
    return trimesh.creation.icosphere(subdivisions=3, radius=5.0)


def write(mesh: trimesh.Trimesh, path: Path, **kwargs) -> Path:
    mesh.export(path, **kwargs)
    return path


def open_dome(radius: float = 5.0) -> trimesh.Trimesh:
    """The upper part (z > -1) of an icosphere: an open surface with one boundary loop."""
    s = trimesh.creation.icosphere(subdivisions=3, radius=radius)
    keep = s.triangles_center[:, 2] > -1.0
    dome = trimesh.Trimesh(s.vertices, s.faces[keep], process=False)
    dome.remove_unreferenced_vertices()
    return dome


# --------------------------------------------------------------------------------------------------
# round trips and units


@pytest.mark.parametrize("fmt", FORMATS)
def test_round_trip_of_icosphere_keeps_vertices_area_and_volume(tmp_path, fmt):
    ref = sphere_mm()
    mesh = load_mesh(write(ref, tmp_path / f"s.{fmt}"))
    assert mesh.is_watertight  # STL's unshared vertices were merged
    assert len(mesh.vertices) == len(ref.vertices)
    # Same vertex set (order may differ): every loaded vertex is on a reference vertex.
    dist, _ = trimesh.proximity.ProximityQuery(ref).vertex(mesh.vertices)
    assert dist.max() < 1e-5  # STL stores float32
    assert mesh.area == pytest.approx(ref.area, rel=1e-6)
    assert mesh.volume == pytest.approx(ref.volume, rel=1e-6)
    assert mesh.metadata["scale_to_mm"] == 1.0


def test_ascii_stl_and_ascii_ply_read(tmp_path):
    ref = sphere_mm()
    for name, kwargs in (("a.stl", {"file_type": "stl_ascii"}), ("a.ply", {"encoding": "ascii"})):
        mesh = load_mesh(write(ref, tmp_path / name, **kwargs))
        assert mesh.volume == pytest.approx(ref.volume, rel=1e-5)


@pytest.mark.parametrize("units,factor", [("m", 1e-3), ("cm", 0.1), ("um", 1e3), ("mm", 1.0)])
def test_explicit_units_scale_to_the_mm_mesh(tmp_path, units, factor):
    ref = sphere_mm()
    scaled = ref.copy()
    scaled.apply_scale(factor)
    mesh = load_mesh(write(scaled, tmp_path / "s.ply"), units=units)
    np.testing.assert_allclose(mesh.vertices, ref.vertices, rtol=0, atol=1e-4)
    assert mesh.metadata["units"] == units


def test_metres_in_auto_mode_raise_with_the_fix(tmp_path):
    m = sphere_mm()
    m.apply_scale(1e-3)
    path = write(m, tmp_path / "metres.stl")
    with pytest.raises(InputError, match=r"metres\.stl.*looks like metres \(diagonal 0\.01\d*.*"
                                         r"pass units='m' \(CLI: --units m\) to convert"):
        load_mesh(path)


def test_micrometres_in_auto_mode_raise_with_the_fix(tmp_path):
    m = sphere_mm()
    m.apply_scale(1e3)
    with pytest.raises(InputError, match=r"looks like micrometres.*pass units='um'"):
        load_mesh(write(m, tmp_path / "um.obj"))


def test_units_mm_accepts_a_tiny_mesh_that_auto_rejects(tmp_path):
    m = sphere_mm()
    m.apply_scale(1e-3)
    assert load_mesh(write(m, tmp_path / "tiny.ply"), units="mm").extents.max() < 0.011


def test_unknown_units_raise():
    with pytest.raises(InputError, match=r"units='inch'.*expected one of 'mm', 'm', 'cm', 'um'"):
        units_scale("inch", 10.0, path="x.stl")


# --------------------------------------------------------------------------------------------------
# errors


def test_missing_file_raises(tmp_path):
    with pytest.raises(InputError, match=r"nope\.stl: no such file"):
        load_mesh(tmp_path / "nope.stl")


def test_folder_instead_of_file_raises(tmp_path):
    (tmp_path / "d.stl").mkdir()
    with pytest.raises(InputError, match=r"d\.stl is not a file"):
        load_mesh(tmp_path / "d.stl")


def test_non_path_raises():
    with pytest.raises(InputError, match=r"is not a path"):
        load_mesh(12)


def test_unsupported_extension_raises(tmp_path):
    path = tmp_path / "tooth.glb"
    path.write_bytes(b"glTF")
    with pytest.raises(InputError, match=r"tooth\.glb: unsupported extension '\.glb'.*\.stl, \.obj"):
        load_mesh(path)


def test_empty_file_raises(tmp_path):
    path = tmp_path / "empty.obj"
    path.write_text("  \n")
    with pytest.raises(InputError, match=r"empty\.obj: the file is empty"):
        load_mesh(path)


def test_corrupt_file_raises_naming_the_format(tmp_path):
    path = tmp_path / "bad.ply"
    path.write_bytes(b"ply\nformat binary_little_endian 1.0\nelement vertex 99\nproperty float x\n"
                     b"end_header\n\x00\x01")
    with pytest.raises(InputError, match=r"bad\.ply: could not be read as PLY.*truncated"):
        load_mesh(path)


def test_point_cloud_raises_no_faces(tmp_path):
    path = tmp_path / "pc.ply"
    path.write_text("ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\n"
                    "property float z\nend_header\n0 0 0\n1 0 0\n0 1 0\n")
    with pytest.raises(InputError, match=r"pc\.ply: holds a PointCloud, not a triangle mesh"):
        load_mesh(path)


def test_vertices_without_faces_raise(tmp_path):
    path = tmp_path / "verts.off"
    path.write_text("OFF\n3 0 0\n0 0 0\n1 0 0\n0 1 0\n")
    with pytest.raises(InputError, match=r"verts\.off: (has 3 vertices but no faces|holds a)"):
        load_mesh(path)


def test_scene_without_triangles_raises():
    from synth.core.meshio import as_single_trimesh
    with pytest.raises(InputError, match=r"x\.obj: holds no triangles"):
        as_single_trimesh(trimesh.Scene(), Path("x.obj"))


def test_nan_vertices_raise(tmp_path):
    path = tmp_path / "nan.obj"
    path.write_text("v nan 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n")
    with pytest.raises(InputError, match=r"nan\.obj: 1 of 3 vertices are NaN or infinite"):
        load_mesh(path)


def test_infinite_vertices_in_ascii_stl_raise(tmp_path):
    path = tmp_path / "inf.stl"
    path.write_text("solid s\nfacet normal 0 0 1\nouter loop\nvertex inf 0 0\nvertex 1 0 0\n"
                    "vertex 0 1 0\nendloop\nendfacet\nendsolid s\n")
    with pytest.raises(InputError, match=r"inf\.stl: .*NaN or infinite"):
        load_mesh(path)


def test_face_indexing_a_missing_vertex_raises(tmp_path):
    path = tmp_path / "oor.ply"
    path.write_text("ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\n"
                    "property float z\nelement face 1\nproperty list uchar int vertex_indices\n"
                    "end_header\n0 0 0\n1 0 0\n0 1 0\n3 0 1 7\n")
    with pytest.raises(InputError, match=r"oor\.ply: face 0 indexes vertex 7, but there are 3"):
        load_mesh(path)


def test_face_out_of_range_in_obj_raises(tmp_path):
    path = tmp_path / "oor.obj"
    path.write_text("v 0 0 0\nv 10 0 0\nv 0 10 0\nf 1 2 9\n")
    with pytest.raises(InputError, match=r"oor\.obj: (could not be read as OBJ|face 0 indexes)"):
        load_mesh(path)


def test_obj_split_by_material_is_concatenated(tmp_path):
    (tmp_path / "two.mtl").write_text("newmtl a\nKd 1 0 0\nnewmtl b\nKd 0 1 0\n")
    path = tmp_path / "two.obj"
    path.write_text("mtllib two.mtl\nv 0 0 0\nv 10 0 0\nv 0 10 0\nv 0 0 10\nusemtl a\nf 1 2 3\n"
                    "usemtl b\nf 1 2 4\n")
    mesh = load_mesh(path)
    assert len(mesh.faces) == 2 and len(mesh.vertices) == 4


def test_scene_of_two_meshes_is_concatenated():
    from synth.core.meshio import as_single_trimesh
    scene = trimesh.Scene([trimesh.creation.box(), trimesh.creation.icosphere()])
    assert len(as_single_trimesh(scene, Path("x.obj")).faces) == 12 + 1280


# --------------------------------------------------------------------------------------------------
# cleaning and capping


def test_cap_closes_an_open_dome_watertight_with_outward_normals():
    dome = open_dome()
    assert not dome.is_watertight
    result = cap_boundaries(dome)
    assert result.watertight and result.mesh.is_watertight and result.mesh.is_winding_consistent
    assert result.n_loops == 1 and result.methods == ["fan"]
    assert result.mesh.volume > 0
    # The cap is the flat bottom: its faces lie lowest.
    cap_z = result.mesh.triangles_center[result.cap_face_mask, 2]
    assert cap_z.max() < result.mesh.triangles_center[~result.cap_face_mask, 2].mean()
    # Volume of a sphere cut at z = -1 (about 5% coarser as a polyhedron).
    r, h = 5.0, 6.0
    assert result.mesh.volume == pytest.approx(np.pi * h * h * (3 * r - h) / 3, rel=0.05)


def test_cap_of_non_star_shaped_loop_uses_ear_clipping():
    # A U-shaped open prism: its top opening is not star-shaped about its centroid.
    outline = np.array([[0, 0], [6, 0], [6, 6], [4, 6], [4, 2], [2, 2], [2, 6], [0, 6]], float)
    n = len(outline)
    verts = np.vstack([np.column_stack([outline, np.zeros(n)]), np.column_stack([outline, np.ones(n)])])
    sides = [[i, (i + 1) % n, n + (i + 1) % n] for i in range(n)] + \
            [[i, n + (i + 1) % n, n + i] for i in range(n)]
    open_box = trimesh.Trimesh(verts, sides, process=False)
    result = cap_boundaries(open_box)
    assert result.n_loops == 2 and result.methods == ["earclip", "earclip"]
    assert result.mesh.is_watertight
    assert result.mesh.volume == pytest.approx(6 * 6 - 2 * 4, rel=1e-9)


def test_cap_splits_a_loop_through_a_pinch_vertex():
    # Two open domes touching at one rim vertex: one boundary walk through that vertex twice.
    a = open_dome()
    rim = np.unique(a.edges_sorted[trimesh.grouping.group_rows(a.edges_sorted, require_count=1)])
    touch = int(rim[np.argmax(a.vertices[rim, 0])])
    b = a.copy()
    b.vertices[:, 0] = -b.vertices[:, 0] + 2 * a.vertices[touch, 0]
    b.invert()  # mirroring flipped its winding
    both = trimesh.util.concatenate([a, b])
    both.merge_vertices()
    result = cap_boundaries(both)
    assert result.n_loops == 2
    assert result.mesh.is_watertight


def test_cap_removes_faces_on_non_manifold_edges():
    dome = open_dome()
    e = dome.edges_unique[0]
    fin = trimesh.Trimesh(np.vstack([dome.vertices, [[20.0, 20.0, 20.0]]]),
                          np.vstack([dome.faces, [[e[0], e[1], len(dome.vertices)]]]), process=False)
    result = cap_boundaries(fin)
    assert result.n_faces_removed >= 3
    assert result.mesh.is_watertight


def test_largest_component_drops_islands_and_counts_them():
    big = trimesh.creation.icosphere(subdivisions=2)
    small = trimesh.creation.box()
    small.apply_translation([5, 0, 0])
    kept, n_dropped, n_faces = largest_component(trimesh.util.concatenate([big, small]))
    assert (n_dropped, n_faces, len(kept.faces)) == (1, 12, len(big.faces))


# --------------------------------------------------------------------------------------------------
# file names and the ios: source


@pytest.mark.parametrize("name,fdi", [("Ref_Mesh_Tag=0_FDI=26.obj", 26), ("tooth26.stl", 26),
                                      ("TOOTH_11.ply", 11), ("47.off", 47), ("scan.stl", None),
                                      ("tooth_260.stl", None)])
def test_fdi_from_filename(name, fdi):
    assert fdi_from_filename(name) == fdi


def test_fdi_from_filename_rejects_a_non_tooth_number():
    with pytest.raises(InputError, match=r"FDI number in file name tooth99\.stl 99 is not a permanent"):
        fdi_from_filename("tooth99.stl")


def test_single_file_source_centres_the_mesh_and_records_the_file(tmp_path):
    m = sphere_mm()
    m.apply_translation([10, 20, 30])
    path = write(m, tmp_path / "tooth36.stl")
    src = IOSSource(path)
    assert isinstance(src, TeethSource)
    assert src.spec == f"ios:{path}" and src.available() == (36,) and src.kind == "file"
    tooth = src.sample(36, 0)
    assert isinstance(tooth, Tooth) and tooth.seed == 0 and tooth.source == src.spec
    np.testing.assert_allclose(tooth.mesh.centroid, 0, atol=1e-9)
    assert tooth.watertight and not tooth.params["capped"]
    assert tooth.params["file"] == str(path)
    json.dumps(tooth.params)


def test_single_file_source_caps_an_open_mesh_and_applies_up(tmp_path):
    dome = open_dome()
    dome.apply_transform(trimesh.transformations.rotation_matrix(np.pi / 2, [1, 0, 0]))  # +z -> -y
    src = IOSSource(write(dome, tmp_path / "t.ply"), fdi=16, up="-y")
    tooth = src.sample(16, 0)
    assert tooth.params["capped"] and tooth.watertight
    np.testing.assert_allclose(tooth.mesh.center_mass, 0, atol=1e-9)  # capped: volume centroid
    # The dome's apex (file: lowest y) is now the highest point, straight above the origin.
    apex = dome.vertices[np.argmin(dome.vertices[:, 1])]
    local = trimesh.transform_points([apex], np.array(tooth.params["T_local_from_file_mm"]))[0]
    assert local[2] == pytest.approx(tooth.mesh.vertices[:, 2].max())
    np.testing.assert_allclose(local[:2], 0, atol=0.05)


def test_up_and_anterior_give_a_rotation():
    from synth.teeth.files import _file_rotation
    # sjtu-teeth crowns: x = patient's left, y = up, z = anterior; upper teeth: occlusal = -y.
    np.testing.assert_allclose(_file_rotation("-y", "+z"), [[1, 0, 0], [0, 0, 1], [0, -1, 0]], atol=1e-12)
    np.testing.assert_allclose(_file_rotation("-y", None), [[1, 0, 0], [0, 0, 1], [0, -1, 0]], atol=1e-12)
    # Lower teeth: occlusal = +y; +X is then the patient's right (as synth.teeth.ssm has it).
    np.testing.assert_allclose(_file_rotation("+y", "+z"), [[-1, 0, 0], [0, 0, 1], [0, 1, 0]], atol=1e-12)
    np.testing.assert_allclose(_file_rotation("-z", None), np.diag([1, -1, -1]))
    np.testing.assert_allclose(_file_rotation([0, 0, 2], None), np.eye(3), atol=1e-12)


@pytest.mark.parametrize("up,anterior,match", [
    ("w", None, r"up='w': expected an axis"),
    ([0, 0, 0], None, r"up=\[0, 0, 0\]: expected a finite non-zero"),
    ("abc", None, r"expected an axis"),
    (object(), None, r"expected an axis such as '-y' or a 3-vector"),
    (None, "+y", r"anterior= needs up="),
    ("+z", "-z", r"anterior='-z' is parallel to up='\+z'"),
])
def test_bad_directions_raise(tmp_path, up, anterior, match):
    path = write(sphere_mm(), tmp_path / "tooth11.stl")
    with pytest.raises(InputError, match=match):
        IOSSource(path, up=up, anterior=anterior)


def test_single_file_without_fdi_raises(tmp_path):
    path = write(sphere_mm(), tmp_path / "scan.stl")
    with pytest.raises(InputError, match=r"states no FDI number; pass fdi="):
        IOSSource(path)


def test_single_file_with_unsupported_extension_raises(tmp_path):
    path = tmp_path / "tooth11.glb"
    path.write_bytes(b"x")
    with pytest.raises(InputError, match=r"unsupported extension '\.glb'"):
        IOSSource(path)


def test_source_on_missing_path_raises(tmp_path):
    with pytest.raises(InputError, match=r"does not exist; expected a jaw scan"):
        IOSSource(tmp_path / "gone")


def test_from_spec_and_bad_spec():
    with pytest.raises(InputError, match=r"teeth source 'ssm:x': expected 'ios:PATH'"):
        IOSSource.from_spec("ssm:x")


def test_folder_source_seeds_pick_files_in_sorted_order(tmp_path):
    for i, r in enumerate((4.0, 5.0, 6.0)):
        write(trimesh.creation.icosphere(radius=r), tmp_path / f"b{i}_tooth26.stl")
    write(sphere_mm(), tmp_path / "tooth11.obj")
    write(sphere_mm(), tmp_path / "notes.stl")  # names no tooth: skipped
    src = IOSSource.from_spec(f"ios:{tmp_path}")
    assert src.kind == "folder" and src.available() == (11, 26)
    assert [p.name for p in src.skipped] == ["notes.stl"]
    assert src.n_individuals(26) == 3
    sizes = [src.sample(26, s).extents_mm[0] for s in range(3)]
    np.testing.assert_allclose(sizes, [8.0, 10.0, 12.0], rtol=0.02)
    assert src.sample(26, 2).params["file"].endswith("b2_tooth26.stl")
    with pytest.raises(InputError, match=r"seed 3 for tooth 26 is out of range; it has 3 individuals"):
        src.sample(26, 3)
    with pytest.raises(InputError, match=r"has no tooth 36; it has 11, 26"):
        src.sample(36, 0)
    with pytest.raises(InputError, match=r"seed -1"):
        src.sample(11, -1)
    with pytest.raises(InputError, match=r"is not a permanent tooth"):
        src.sample(19, 0)


def test_folder_with_fdi_argument_raises(tmp_path):
    with pytest.raises(InputError, match=r"fdi=26 applies to a single file"):
        IOSSource(tmp_path, fdi=26)


def test_folder_without_tooth_files_raises(tmp_path):
    write(sphere_mm(), tmp_path / "scan.stl")
    with pytest.raises(InputError, match=r"no mesh file in the folder names its tooth"):
        IOSSource(tmp_path)


@pytest.mark.shared
def test_sjtu_crowns_round_trip_into_the_arch_frame(sjtu_crowns_dir, tmp_path):
    src = IOSSource(sjtu_crowns_dir, up="-y", anterior="+z")  # right for the upper teeth
    assert set(src.available()) >= {11, 16, 26, 36, 47}
    tooth = src.sample(26, 0)
    raw = trimesh.load(sjtu_crowns_dir / "Ref_Mesh_Tag=0_FDI=26.obj", process=False)
    assert raw.is_watertight and tooth.watertight and not tooth.params["capped"]
    assert tooth.mesh.volume == pytest.approx(raw.volume, rel=1e-9)
    # File (x, y, z) -> local (x, z, -y) about the volume centroid.
    expected = (raw.vertices - raw.center_mass) @ np.array([[1, 0, 0], [0, 0, 1], [0, -1, 0]]).T
    np.testing.assert_allclose(np.sort(tooth.mesh.vertices, axis=0), np.sort(expected, axis=0),
                               atol=1e-6)
    # An upper first molar: a 9-13 mm footprint, the occlusal surface (cusps) at +Z.
    assert 9 <= tooth.extents_mm[0] <= 13 and 9 <= tooth.extents_mm[1] <= 13
    top = tooth.mesh.vertices[:, 2].max()
    bottom = tooth.mesh.vertices[:, 2].min()
    assert top > 0 > bottom
    # A copy of the file in mm-as-metres is caught by 'auto'.
    m = raw.copy()
    m.apply_scale(1e-3)
    metres = write(m, tmp_path / "Ref_Mesh_Tag=0_FDI=26.obj")
    with pytest.raises(InputError, match=r"looks like metres"):
        IOSSource(metres).sample(26, 0)
    assert IOSSource(metres, units="m").sample(26, 0).mesh.volume == pytest.approx(raw.volume, rel=1e-6)


# --------------------------------------------------------------------------------------------------
# fuzzing: a damaged file loads into a valid mesh or raises InputError, never anything else


_SEED_MESH = trimesh.creation.icosphere(subdivisions=1, radius=5.0)
_BLOBS = {
    "stl": _SEED_MESH.export(file_type="stl"),
    "stl_ascii": _SEED_MESH.export(file_type="stl_ascii").encode(),
    "obj": _SEED_MESH.export(file_type="obj").encode(),
    "ply": _SEED_MESH.export(file_type="ply"),
    "ply_ascii": _SEED_MESH.export(file_type="ply", encoding="ascii"),
    "off": _SEED_MESH.export(file_type="off").encode(),
}
_EXT = {"stl_ascii": "stl", "ply_ascii": "ply"}


def _check_loads_or_input_error(path: Path) -> None:
    try:
        mesh = load_mesh(path, units="mm")
    except InputError:
        return
    assert len(mesh.faces) > 0
    assert np.isfinite(mesh.vertices).all()
    assert mesh.faces.min() >= 0 and mesh.faces.max() < len(mesh.vertices)


@pytest.fixture(scope="module")
def fuzz_dir(tmp_path_factory):
    return tmp_path_factory.mktemp("fuzz")


_fuzz = settings(max_examples=80, deadline=None, derandomize=True,
                 suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])


@_fuzz
@given(kind=st.sampled_from(sorted(_BLOBS)), data=st.data())
def test_fuzz_mutated_mesh_files_load_or_raise_input_error(fuzz_dir, kind, data):
    blob = bytearray(_BLOBS[kind])
    op = data.draw(st.sampled_from(["truncate", "flip", "insert", "delete"]))
    if op == "truncate":
        blob = blob[:data.draw(st.integers(0, len(blob)))]
    elif op == "flip":
        for _ in range(data.draw(st.integers(1, 16))):
            blob[data.draw(st.integers(0, len(blob) - 1))] = data.draw(st.integers(0, 255))
    elif op == "insert":
        at = data.draw(st.integers(0, len(blob)))
        blob[at:at] = data.draw(st.binary(min_size=1, max_size=40))
    else:
        at = data.draw(st.integers(0, len(blob) - 1))
        del blob[at:at + data.draw(st.integers(1, 200))]
    path = fuzz_dir / f"m.{_EXT.get(kind, kind)}"
    path.write_bytes(bytes(blob))
    _check_loads_or_input_error(path)


@_fuzz
@given(ext=st.sampled_from(FORMATS), blob=st.binary(max_size=400),
       header=st.sampled_from([b"", b"ply\n", b"solid x\n", b"OFF\n", b"v 0 0 0\n", b"ply\nformat ascii 1.0\n"]))
def test_fuzz_random_bytes_load_or_raise_input_error(fuzz_dir, ext, blob, header):
    path = fuzz_dir / f"r.{ext}"
    path.write_bytes(header + blob)
    _check_loads_or_input_error(path)


@pytest.fixture(scope="module")
def teeth3ds_pair(tmp_path_factory):
    """A tiny Teeth3DS OBJ (3 separate triangles-worth of vertices) for label fuzzing."""
    d = tmp_path_factory.mktemp("t3ds")
    rng = np.random.default_rng(0)
    parts = []
    for i, (x, y) in enumerate([(-5, 10), (5, 10), (20, -5)]):
        s = trimesh.creation.icosphere(subdivisions=1, radius=3)
        s.apply_translation([x, y, 0])
        parts.append(s)
    mesh = trimesh.util.concatenate(parts)
    mesh.vertices += rng.normal(scale=1e-3, size=mesh.vertices.shape)
    lines = [f"v {a:.6f} {b:.6f} {c:.6f}" for a, b, c in mesh.vertices]
    lines += [f"f {a + 1} {b + 1} {c + 1}" for a, b, c in mesh.faces]
    (d / "scan.obj").write_text("\n".join(lines) + "\n")
    return d / "scan.obj", len(mesh.vertices)


_json_values = st.recursive(
    st.none() | st.booleans() | st.integers(-10**20, 10**20) | st.floats(allow_nan=True) | st.text(max_size=5),
    lambda children: st.lists(children, max_size=5) | st.dictionaries(st.text(max_size=8), children, max_size=5),
    max_leaves=20)


@_fuzz
@given(data=st.data())
def test_fuzz_random_label_json_loads_or_raises_input_error(teeth3ds_pair, data):
    obj, n_vertices = teeth3ds_pair
    choice = data.draw(st.sampled_from(["any", "labels", "text"]))
    if choice == "any":
        text = json.dumps(data.draw(_json_values))
    elif choice == "labels":
        n = data.draw(st.sampled_from([n_vertices, n_vertices - 1, 0]))
        pool = st.sampled_from([0, 11, 21, 26, 31, 46, 9, 99, -1, 11.0, 11.5, True, None, "11"])
        labels = data.draw(st.lists(pool, min_size=n, max_size=n))
        doc = {"labels": labels, "jaw": data.draw(st.sampled_from(["upper", "lower", "left", 3, None])),
               "instances": [0] * n, "id_patient": "x"}
        text = json.dumps(doc)
    else:
        text = data.draw(st.text(max_size=60))
    labels_path = obj.with_suffix(".json")
    labels_path.write_text(text)
    try:
        scan = load_jaw_scan(obj)
    except InputError:
        return
    assert scan.face_fdi.shape == (len(scan.mesh.faces),)
    assert scan.jaw in ("upper", "lower") and scan.teeth


def test_fuzz_json_survives_a_fixed_random_sample_of_mixed_labels(teeth3ds_pair):
    # A known-good labelling as the positive control of the fuzz test above.
    obj, n = teeth3ds_pair
    labels = [11] * 42 + [21] * 42 + [26] * 42
    obj.with_suffix(".json").write_text(json.dumps({"labels": labels, "jaw": "upper"}))
    scan = load_jaw_scan(obj)
    assert scan.teeth == (11, 21, 26) and scan.jaw == "upper"
    assert n == 126


@pytest.mark.shared
def test_arch_frame_option_picks_up_per_jaw_like_explicit_directions(sjtu_crowns_dir):
    from synth.teeth.sources import source_from_spec

    arch = source_from_spec(f"ios:{sjtu_crowns_dir}?frame=arch")
    for fdi, up in ((26, "-y"), (45, "+y")):
        explicit = IOSSource(sjtu_crowns_dir, up=up, anterior="+z").sample(fdi, 0)
        tooth = arch.sample(fdi, 0)
        np.testing.assert_allclose(tooth.mesh.vertices, explicit.mesh.vertices, atol=1e-9)
        assert tooth.params["up"] == up and tooth.params["frame"] == "arch"


def test_ios_spec_options_and_their_errors(tmp_path):
    from synth.teeth.sources import source_from_spec

    write(sphere_mm(), tmp_path / "tooth26.stl")
    src = source_from_spec(f"ios:{tmp_path}?up=-y&anterior=%2Bz".replace("%2B", "+"))
    assert src.sample(26, 0).params["up"] == "-y"
    with pytest.raises(InputError, match=r"option 'colour=red' not understood; expected KEY=VALUE"):
        source_from_spec(f"ios:{tmp_path}?colour=red")
    with pytest.raises(InputError, match=r"frame='jaw' not known; expected 'arch'"):
        source_from_spec(f"ios:{tmp_path}?frame=jaw")
    with pytest.raises(InputError, match=r"frame= sets up= and anterior= per tooth"):
        source_from_spec(f"ios:{tmp_path}?frame=arch&up=-y")
