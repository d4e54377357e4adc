"""Labelled jaw scans: Teeth3DS and VTP reading, the arch frame, tooth extraction, the real VTP."""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np
import pytest
import trimesh

from synth.core.errors import InputError
from synth.teeth.files import IOSSource
from synth.teeth.jaw import LABEL_MAPS, is_jaw_scan, load_jaw_scan
from synth.teeth.jaw_frame import JawScan, arch_frame, extract_tooth, tooth_centroids

# Tooth positions (x, y) in the arch frame, mm: +Y anterior, +X the patient's left (upper jaw).
ARCH_UPPER = {11: (-4, 22), 21: (4, 22), 12: (-11, 19), 22: (11, 19), 13: (-17, 13), 23: (17, 13),
              16: (-24, -8), 26: (24, -8), 17: (-26, -18), 27: (26, -18)}


def lower_arch() -> dict[int, tuple[float, float]]:
    # In a lower jaw +X is the patient's right (Z up): quadrant 4 lies at +X.
    return {(40 if t // 10 == 1 else 30) + t % 10: (-x, y) for t, (x, y) in ARCH_UPPER.items()}


def dome(radius: float = 4.0) -> trimesh.Trimesh:
    """An open crown: an icosphere above z = -0.5, open at the bottom, its cusp at +Z."""
    s = trimesh.creation.icosphere(subdivisions=2, radius=radius)
    keep = s.triangles_center[:, 2] > -0.5
    d = trimesh.Trimesh(s.vertices, s.faces[keep], process=False)
    d.remove_unreferenced_vertices()
    return d


def random_rigid(seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    t = trimesh.transformations.random_rotation_matrix(rng.random(3))
    t[:3, 3] = rng.uniform(-30, 30, 3)
    return t


def synthetic_jaw(arch: dict[int, tuple[float, float]], *, scan_from_arch: np.ndarray,
                  gingiva: bool = True, closed: bool = False, stray: bool = False
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Vertices (n, 3), faces (m, 3), per-vertex FDI labels of open domes on a gum slab.

    The domes stand on z = 0 of the arch frame with their cusps at +Z (occlusal); the slab lies
    below them. All is then moved by `scan_from_arch`.
    """
    parts, labels = [], []
    for t, (x, y) in arch.items():
        d = trimesh.creation.icosphere(subdivisions=2, radius=4.0) if closed else dome()
        d.apply_translation([x, y, 0.0])
        parts.append(d)
        labels.append(np.full(len(d.vertices), t))
        if stray:  # a mislabelled island of the same label
            island = trimesh.creation.icosphere(subdivisions=0, radius=0.3)
            island.apply_translation([x, y, -5.0])
            parts.append(island)
            labels.append(np.full(len(island.vertices), t))
    if gingiva:
        slab = trimesh.creation.box(extents=[70, 50, 6])
        slab = slab.subdivide().subdivide()
        slab.apply_translation([0, 2, -4.0])
        parts.append(slab)
        labels.append(np.zeros(len(slab.vertices), dtype=int))
    mesh = trimesh.util.concatenate(parts)
    mesh.apply_transform(scan_from_arch)
    return np.asarray(mesh.vertices), np.asarray(mesh.faces), np.concatenate(labels)


def write_teeth3ds(folder: Path, vertices, faces, labels, *, jaw="upper", name="scan",
                   scale: float = 1.0) -> Path:
    lines = [f"v {a:.7f} {b:.7f} {c:.7f}" for a, b, c in vertices * scale]
    lines += [f"f {a + 1} {b + 1} {c + 1}" for a, b, c in faces]
    obj = folder / f"{name}.obj"
    obj.write_text("\n".join(lines) + "\n")
    doc = {"id_patient": "P01", "jaw": jaw, "labels": [int(v) for v in labels],
           "instances": [int(v) for v in labels]}
    if jaw is None:
        del doc["jaw"]
    obj.with_suffix(".json").write_text(json.dumps(doc))
    return obj


def write_vtp(path: Path, vertices, faces, cell_labels=None, *, name="Label", dtype=np.float32,
              point_labels=None, polys=None, strips=False) -> Path:
    import vtk
    from vtk.util.numpy_support import numpy_to_vtk

    poly = vtk.vtkPolyData()
    points = vtk.vtkPoints()
    points.SetData(numpy_to_vtk(np.ascontiguousarray(vertices, dtype=np.float64), deep=True))
    poly.SetPoints(points)
    cells = vtk.vtkCellArray()
    for f in (faces if polys is None else polys):
        cells.InsertNextCell(len(f), [int(i) for i in f])
    if strips:
        poly.SetStrips(cells)
    else:
        poly.SetPolys(cells)
    if cell_labels is not None:
        arr = numpy_to_vtk(np.ascontiguousarray(cell_labels, dtype=dtype), deep=True)
        arr.SetName(name)
        poly.GetCellData().AddArray(arr)
    if point_labels is not None:
        arr = numpy_to_vtk(np.ascontiguousarray(point_labels, dtype=dtype), deep=True)
        arr.SetName(name)
        poly.GetPointData().AddArray(arr)
    writer = vtk.vtkXMLPolyDataWriter()
    writer.SetFileName(str(path))
    writer.SetInputData(poly)
    writer.Write()
    return path


def face_labels_majority(faces, labels):
    a, b, c = labels[faces].T
    return np.where((a == b) | (a == c), a, np.where(b == c, b, 0))


@pytest.fixture
def upper_scan(tmp_path) -> tuple[Path, np.ndarray]:
    t = random_rigid(1)
    v, f, lab = synthetic_jaw(ARCH_UPPER, scan_from_arch=t)
    return write_teeth3ds(tmp_path, v, f, lab), t


# --------------------------------------------------------------------------------------------------
# Teeth3DS


def test_teeth3ds_pair_loads_with_face_labels_jaw_and_patient(upper_scan):
    obj, _ = upper_scan
    assert is_jaw_scan(obj)
    scan = load_jaw_scan(obj)
    assert isinstance(scan, JawScan)
    assert scan.teeth == tuple(sorted(ARCH_UPPER)) and scan.jaw == "upper"
    assert scan.format == "teeth3ds" and scan.label_map == "fdi" and scan.id_patient == "P01"
    assert scan.face_fdi.shape == (len(scan.mesh.faces),)
    assert scan.labels_path == obj.with_suffix(".json")
    # Every dome is 160 - (the faces below z = -0.5) faces; the slab is gingiva.
    assert (scan.face_fdi == 0).sum() == 12 * 16


def test_vertex_labels_become_face_labels_by_majority(tmp_path):
    v = np.array([[0, 0, 0], [10, 0, 0], [0, 10, 0], [10, 10, 0], [20, 0, 0], [20, 10, 0]], float)
    f = np.array([[0, 1, 2], [1, 3, 2], [1, 4, 3], [4, 5, 3]])
    lab = np.array([11, 11, 11, 0, 21, 12])
    scan = load_jaw_scan(write_teeth3ds(tmp_path, v, f, lab, jaw=None), units="mm")
    # (11,11,11) -> 11, (11,0,11) -> 11, (11,21,0) all differ -> 0, (21,12,0) -> 0.
    assert scan.face_fdi.tolist() == [11, 11, 0, 0]
    assert scan.jaw == "upper"  # inferred from the FDI numbers


def test_lower_jaw_is_inferred_and_labels_given_elsewhere(tmp_path):
    v, f, lab = synthetic_jaw(lower_arch(), scan_from_arch=np.eye(4))
    obj = write_teeth3ds(tmp_path, v, f, lab, jaw="lower")
    moved = tmp_path / "other.json"
    obj.with_suffix(".json").rename(moved)
    assert not is_jaw_scan(obj) and is_jaw_scan(obj, labels=moved)
    scan = load_jaw_scan(obj, labels=moved)
    assert scan.jaw == "lower" and 31 in scan.teeth and 41 in scan.teeth


def test_teeth3ds_in_metres_needs_units_m(tmp_path):
    v, f, lab = synthetic_jaw(ARCH_UPPER, scan_from_arch=np.eye(4))
    obj = write_teeth3ds(tmp_path, v, f, lab, scale=1e-3)
    with pytest.raises(InputError, match=r"jaw scan looks like metres .*units='m'"):
        load_jaw_scan(obj)
    scan = load_jaw_scan(obj, units="m")
    np.testing.assert_allclose(scan.mesh.vertices, v, atol=1e-3)
    assert scan.scale_to_mm == 1000.0


@pytest.mark.parametrize("doc,match", [
    ("[1, 2]", r"expected a JSON object with 'labels'"),
    ('{"jaw": "upper"}', r"expected a JSON object with 'labels'.*keys \['jaw'\]"),
    ("{not json", r"is not valid JSON"),
    ('{"labels": [11, 11]}', r"has 2 labels, expected one per vertex"),
    ('{"labels": "11"}', r"has shape \(\); expected a flat list"),
    ('{"labels": ["a", "b", "c"]}', r"holds text values; expected integer labels"),
    ('{"labels": [11, null, 11]}', r"holds mixed or missing values"),
    ('{"labels": [[11], [12, 13]]}', r"(not a flat list|has shape)"),
    ('{"labels": [true, false]}', r"holds true/false"),
    ('{"labels": [11.5, 11]}', r"holds non-integer values"),
    ('{"labels": [1e300, 11]}', r"(non-integer|as large as)"),
    ('{"labels": [99999999999, 11]}', r"as large as"),
])
def test_bad_label_json_raises(tmp_path, doc, match):
    v = np.array([[0, 0, 0], [10, 0, 0], [0, 10, 0]], float)
    obj = write_teeth3ds(tmp_path, v, np.array([[0, 1, 2]]), [11, 11, 11])
    obj.with_suffix(".json").write_text(doc)
    with pytest.raises(InputError, match=match):
        load_jaw_scan(obj, units="mm")


@pytest.mark.parametrize("labels,kwargs,match", [
    ([11, 11, 11, 31, 31, 31], {}, r"mixes upper and lower teeth"),
    ([0, 0, 0, 0, 0, 0], {}, r"labels no tooth"),
    ([11, 11, 19], {}, r"labels \[19\] are not in label map 'fdi'"),
    ([11, 11, 11], {"jaw": "lower"}, r"jaw= 'lower' disagrees with the teeth labelled"),
    ([11, 11, 11], {"jaw": "top"}, r"jaw= 'top': expected 'upper' or 'lower'"),
    ([11, 11, 11], {"label_map": "nope"}, r"label_map='nope': unknown"),
    ([11, 11, 11], {"label_map": 3}, r"label_map=3: expected a map name"),
    ([1, 1, 1], {"label_map": {"x": 11}}, r"label_map key 'x' is not an integer"),
    ([1, 1, 1], {"label_map": {1: 19}}, r"label_map\[1\] 19 is not a permanent tooth"),
])
def test_bad_labels_raise(tmp_path, labels, kwargs, match):
    v = np.array([[0, 0, 0], [10, 0, 0], [0, 10, 0], [20, 0, 0], [30, 0, 0], [20, 10, 0]], float)
    faces = np.array([[0, 1, 2], [3, 4, 5]])[: len(labels) // 3]
    obj = write_teeth3ds(tmp_path, v[: len(labels)], faces, labels, jaw=None)
    with pytest.raises(InputError, match=match):
        load_jaw_scan(obj, units="mm", **kwargs)


def test_json_jaw_disagreeing_with_the_labels_raises(tmp_path):
    v = np.array([[0, 0, 0], [10, 0, 0], [0, 10, 0]], float)
    obj = write_teeth3ds(tmp_path, v, np.array([[0, 1, 2]]), [11, 11, 11], jaw="lower")
    with pytest.raises(InputError, match=r"scan\.json 'jaw' 'lower' disagrees"):
        load_jaw_scan(obj, units="mm")


def test_custom_label_map_dict_applies_to_teeth3ds(tmp_path):
    v = np.array([[0, 0, 0], [10, 0, 0], [0, 10, 0]], float)
    obj = write_teeth3ds(tmp_path, v, np.array([[0, 1, 2]]), [5, 5, 5], jaw=None)
    scan = load_jaw_scan(obj, units="mm", label_map={0: 0, 5: 36})
    assert scan.teeth == (36,) and scan.jaw == "lower" and scan.label_map == "custom"


def test_missing_labels_json_raises(tmp_path):
    obj = tmp_path / "scan.obj"
    obj.write_text("v 0 0 0\nv 10 0 0\nv 0 10 0\nf 1 2 3\n")
    with pytest.raises(InputError, match=r"scan\.json: no such file; a Teeth3DS OBJ needs"):
        load_jaw_scan(obj)


def test_obj_with_several_objects_raises(tmp_path, monkeypatch):
    from synth.teeth import jaw
    monkeypatch.setattr(jaw, "read_geometry", lambda p, **k: trimesh.Scene(
        [trimesh.creation.box(), trimesh.creation.icosphere()]))
    obj = tmp_path / "scan.obj"
    obj.write_text("v 0 0 0\n")
    with pytest.raises(InputError, match=r"holds 2 objects; a Teeth3DS scan is one mesh"):
        load_jaw_scan(obj, labels=tmp_path / "x.json")


def test_obj_whose_vertices_were_reordered_raises(tmp_path, monkeypatch):
    from synth.teeth import jaw
    monkeypatch.setattr(jaw, "read_geometry", lambda p, **k: trimesh.Trimesh(
        [[0, 0, 0], [1, 0, 0], [0, 1, 0]], [[0, 1, 2]], process=False))
    obj = tmp_path / "scan.obj"
    obj.write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nv 5 5 5\nf 1 2 3\n")
    with pytest.raises(InputError, match=r"has 4 'v' lines but 3 vertices were read"):
        load_jaw_scan(obj, labels=tmp_path / "x.json")


def test_unsupported_jaw_scan_extension_raises(tmp_path):
    p = tmp_path / "scan.stl"
    p.write_text("solid")
    with pytest.raises(InputError, match=r"unsupported extension '\.stl'; expected a jaw scan"):
        load_jaw_scan(p)


# --------------------------------------------------------------------------------------------------
# VTP


def _mesh_labeler_labels(face_fdi: np.ndarray, name: str = "mesh-labeler") -> np.ndarray:
    inverse = {v: k for k, v in LABEL_MAPS[name].items()}
    return np.array([inverse[int(t)] for t in face_fdi])


def test_vtp_with_mesh_labeler_labels_matches_the_teeth3ds_scan(tmp_path, upper_scan):
    obj, _ = upper_scan
    ref = load_jaw_scan(obj)
    vtp = write_vtp(tmp_path / "scan.vtp", ref.mesh.vertices, ref.mesh.faces,
                    _mesh_labeler_labels(ref.face_fdi))
    scan = load_jaw_scan(vtp)
    assert scan.format == "vtp" and scan.label_map == "mesh-labeler" and scan.jaw == "upper"
    np.testing.assert_array_equal(scan.face_fdi, ref.face_fdi)
    np.testing.assert_allclose(scan.mesh.vertices, ref.mesh.vertices, atol=1e-9)
    np.testing.assert_allclose(arch_frame(scan), arch_frame(ref), atol=1e-9)


def test_mesh_labeler_maps_follow_the_documented_order():
    assert [LABEL_MAPS["mesh-labeler"][i] for i in (0, 1, 8, 9, 16)] == [0, 18, 11, 21, 28]
    assert [LABEL_MAPS["mesh-labeler-lower"][i] for i in (1, 8, 9, 16)] == [48, 41, 31, 38]


@pytest.mark.parametrize("name,dtype", [("label", np.int32), ("Labels", np.uint8), ("seg", np.int64)])
def test_vtp_label_array_is_found_by_name_or_as_the_only_int_array(tmp_path, name, dtype):
    v = np.array([[0, 0, 0], [10, 0, 0], [0, 10, 0], [10, 10, 0]], float)
    f = np.array([[0, 1, 2], [1, 3, 2]])
    scan = load_jaw_scan(write_vtp(tmp_path / "a.vtp", v, f, [8, 0], name=name, dtype=dtype),
                         units="mm")
    assert scan.face_fdi.tolist() == [11, 0]


def test_vtp_label_array_named_by_the_user_and_point_labels(tmp_path):
    v = np.array([[0, 0, 0], [10, 0, 0], [0, 10, 0], [10, 10, 0]], float)
    f = np.array([[0, 1, 2], [1, 3, 2]])
    p = write_vtp(tmp_path / "a.vtp", v, f, point_labels=[9, 9, 9, 0], name="teeth", dtype=np.float32)
    scan = load_jaw_scan(p, units="mm", label_array="teeth")
    assert scan.face_fdi.tolist() == [21, 21]  # the second face has two vertices labelled 21


def test_vtp_quads_are_triangulated_with_their_labels(tmp_path):
    v = np.array([[0, 0, 0], [10, 0, 0], [10, 10, 0], [0, 10, 0], [20, 0, 0]], float)
    p = write_vtp(tmp_path / "q.vtp", v, None, [8, 9], polys=[[0, 1, 2, 3], [1, 4, 2]])
    scan = load_jaw_scan(p, units="mm")
    assert len(scan.mesh.faces) == 3 and scan.face_fdi.tolist() == [11, 11, 21]
    assert scan.mesh.area == pytest.approx(150.0)


def test_vtp_lower_jaw_needs_the_lower_map(tmp_path):
    v = np.array([[0, 0, 0], [10, 0, 0], [0, 10, 0]], float)
    p = write_vtp(tmp_path / "l.vtp", v, [[0, 1, 2]], [3])
    assert load_jaw_scan(p, units="mm", label_map="mesh-labeler-lower").teeth == (46,)
    with pytest.raises(InputError, match=r"jaw= 'lower' disagrees.*label_map='mesh-labeler-lower'"):
        load_jaw_scan(p, units="mm", jaw="lower")


def test_vtp_without_a_label_array_lists_its_arrays(tmp_path):
    v = np.array([[0, 0, 0], [10, 0, 0], [0, 10, 0]], float)
    p = write_vtp(tmp_path / "n.vtp", v, [[0, 1, 2]], [1.5], name="Curvature")
    with pytest.raises(InputError, match=r"no label array 'Label' / 'label'.*arrays are Curvature; "
                                         r"pass label_array="):
        load_jaw_scan(p, units="mm")
    with pytest.raises(InputError, match=r"no label array 'seg'"):
        load_jaw_scan(p, units="mm", label_array="seg")


def test_vtp_non_integer_and_unknown_labels_raise(tmp_path):
    v = np.array([[0, 0, 0], [10, 0, 0], [0, 10, 0]], float)
    with pytest.raises(InputError, match=r"label array: holds non-integer values"):
        load_jaw_scan(write_vtp(tmp_path / "a.vtp", v, [[0, 1, 2]], [1.5]), units="mm")
    with pytest.raises(InputError, match=r"labels \[17\] are not in label map 'mesh-labeler' "
                                         r"\(which covers 0-16\)"):
        load_jaw_scan(write_vtp(tmp_path / "b.vtp", v, [[0, 1, 2]], [17]), units="mm")


def test_vtp_damaged_files_raise(tmp_path):
    v, f, lab = synthetic_jaw(ARCH_UPPER, scan_from_arch=np.eye(4))
    good = write_vtp(tmp_path / "g.vtp", v, f, face_labels_majority(f, lab) * 0)
    cut = tmp_path / "cut.vtp"
    cut.write_bytes(good.read_bytes()[: len(good.read_bytes()) // 2])
    with pytest.raises(InputError, match=r"cut\.vtp: could not be read as VTK PolyData"):
        load_jaw_scan(cut)
    junk = tmp_path / "junk.vtp"
    junk.write_text("hello")
    with pytest.raises(InputError, match=r"junk\.vtp: is not a VTK XML PolyData file"):
        load_jaw_scan(junk)


def test_vtp_with_strips_points_only_or_labels_argument_raises(tmp_path):
    v = np.array([[0, 0, 0], [10, 0, 0], [0, 10, 0], [10, 10, 0]], float)
    with pytest.raises(InputError, match=r"holds triangle strips"):
        load_jaw_scan(write_vtp(tmp_path / "s.vtp", v, [[0, 1, 2, 3]], [1], strips=True), units="mm")
    with pytest.raises(InputError, match=r"has 4 points but no polygons"):
        load_jaw_scan(write_vtp(tmp_path / "p.vtp", v, []), units="mm")
    with pytest.raises(InputError, match=r"a \.vtp carries its labels"):
        load_jaw_scan(write_vtp(tmp_path / "l.vtp", v, [[0, 1, 2]], [1]), labels="x.json")


# --------------------------------------------------------------------------------------------------
# arch frame


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_arch_frame_recovers_a_known_pose_of_an_upper_jaw(tmp_path, seed):
    t = random_rigid(seed)
    v, f, lab = synthetic_jaw(ARCH_UPPER, scan_from_arch=t)
    scan = load_jaw_scan(write_teeth3ds(tmp_path, v, f, lab))
    frame = arch_frame(scan)
    np.testing.assert_allclose(frame[:3, :3], t[:3, :3].T, atol=1e-9)
    arch = {k: trimesh.transform_points([c], frame)[0] for k, c in tooth_centroids(scan).items()}
    np.testing.assert_allclose(np.mean([arch[k] for k in arch if k % 10 != 8], axis=0), 0, atol=1e-9)
    assert arch[11][1] > 15 and arch[21][1] > 15  # incisors anterior
    assert arch[26][0] > 0 > arch[16][0]  # upper jaw: +X is the patient's left


def test_arch_frame_of_a_lower_jaw_puts_the_right_side_at_plus_x(tmp_path):
    t = random_rigid(5)
    v, f, lab = synthetic_jaw(lower_arch(), scan_from_arch=t)
    scan = load_jaw_scan(write_teeth3ds(tmp_path, v, f, lab, jaw="lower"))
    frame = arch_frame(scan)
    np.testing.assert_allclose(frame[:3, :3], t[:3, :3].T, atol=1e-9)
    c = tooth_centroids(scan)
    assert trimesh.transform_points([c[46]], frame)[0][0] > 0


def test_arch_frame_without_central_incisors_uses_left_right_pairs(tmp_path):
    arch = {k: p for k, p in ARCH_UPPER.items() if k % 10 != 1}
    t = random_rigid(7)
    v, f, lab = synthetic_jaw(arch, scan_from_arch=t)
    frame = arch_frame(load_jaw_scan(write_teeth3ds(tmp_path, v, f, lab)))
    np.testing.assert_allclose(frame[:3, :3], t[:3, :3].T, atol=1e-9)


def test_arch_frame_uses_the_gingiva_when_teeth_are_closed(tmp_path):
    t = random_rigid(8)
    v, f, lab = synthetic_jaw(ARCH_UPPER, scan_from_arch=t, closed=True)
    frame = arch_frame(load_jaw_scan(write_teeth3ds(tmp_path, v, f, lab)))
    np.testing.assert_allclose(frame[:3, :3], t[:3, :3].T, atol=1e-9)


@pytest.mark.parametrize("arch,kwargs,match", [
    ({11: (-4, 22), 21: (4, 22)}, {}, r"needs at least three teeth .* it has 11, 21"),
    ({11: (0, 0), 12: (0, 10), 13: (0, 20)}, {}, r"lie on a line"),
    ({13: (-17, 13), 15: (-22, -2), 17: (-26, -18), 23: (17, 13)}, {},
     r"cannot tell the anterior direction: "
                                                         r"needs both central incisors \(11 and 21\)"),
    (ARCH_UPPER, {"closed": True, "gingiva": False}, r"cannot tell the occlusal side"),
])
def test_arch_frame_errors(tmp_path, arch, kwargs, match):
    v, f, lab = synthetic_jaw(arch, scan_from_arch=np.eye(4), **kwargs)
    scan = load_jaw_scan(write_teeth3ds(tmp_path, v, f, lab))
    with pytest.raises(InputError, match=match):
        arch_frame(scan)


# --------------------------------------------------------------------------------------------------
# extraction


def test_extract_tooth_caps_and_moves_into_the_local_frame(tmp_path):
    t = random_rigid(4)
    v, f, lab = synthetic_jaw(ARCH_UPPER, scan_from_arch=t, stray=True)
    scan = load_jaw_scan(write_teeth3ds(tmp_path, v, f, lab))
    tooth = extract_tooth(scan, 21)
    assert tooth.fdi == 21 and tooth.seed is None and tooth.source == f"ios:{scan.path}"
    assert tooth.watertight and tooth.params["capped"] and tooth.params["n_cap_loops"] == 1
    assert tooth.params["n_components_dropped"] == 1 and tooth.params["n_faces_dropped"] == 20
    np.testing.assert_allclose(tooth.mesh.center_mass if tooth.mesh.is_watertight else tooth.mesh.centroid, 0, atol=1e-9)
    # The dome's cusp (arch (4, 22, 4) before the scan pose) is the highest point, above the origin.
    local = np.array(tooth.params["T_local_from_scan"])
    cusp = trimesh.transform_points(trimesh.transform_points([[4.0, 22.0, 4.0]], t), local)[0]
    assert cusp[2] == pytest.approx(tooth.mesh.vertices[:, 2].max(), abs=1e-6)
    np.testing.assert_allclose(cusp[:2], 0, atol=1e-6)
    assert tooth.mesh.volume > 0
    assert sorted(tooth.neighbours) == [11, 22]  # both are present
    assert tooth.gingiva is not None and tooth.gingiva.centroid[2] < tooth.mesh.vertices[:, 2].min()
    # The neighbours sit where the arch says, in this tooth's frame.
    np.testing.assert_allclose(tooth.neighbours[11].bounds.mean(axis=0)[:2], [-8, 0], atol=1e-6)
    json.dumps(tooth.params)


def test_extract_tooth_without_cap_neighbours_gingiva(upper_scan):
    scan = load_jaw_scan(upper_scan[0])
    tooth = extract_tooth(scan, 16, cap=False, neighbours=False, gingiva=False)
    assert not tooth.watertight and not tooth.params["capped"]
    assert tooth.neighbours == {} and tooth.gingiva is None
    assert sorted(extract_tooth(scan, 17).neighbours) == [16]  # 18 is absent


def test_extract_tooth_errors(upper_scan):
    scan = load_jaw_scan(upper_scan[0])
    with pytest.raises(InputError, match=r"tooth 36 is not in this scan; the teeth present are "
                                         r"11, 12, 13, 16, 17, 21"):
        extract_tooth(scan, 36)
    with pytest.raises(InputError, match=r"19 is not a permanent tooth"):
        extract_tooth(scan, 19)


def test_ios_source_on_a_jaw_scan(upper_scan):
    obj, _ = upper_scan
    src = IOSSource(obj)
    assert src.kind == "jaw" and src.available() == tuple(sorted(ARCH_UPPER))
    tooth = src.sample(26, 0)
    assert tooth.seed == 0 and tooth.params["seed"] == 0 and tooth.source == f"ios:{obj}"
    assert tooth.watertight
    with pytest.raises(InputError, match=r"seed 1 for tooth 26 is out of range; it has 1 individual "):
        src.sample(26, 1)
    with pytest.raises(InputError, match=r"has no tooth 14"):
        src.sample(14, 0)


def test_ios_source_rejects_options_of_the_other_kind(upper_scan, tmp_path):
    obj, _ = upper_scan
    with pytest.raises(InputError, match=r"fdi=, up= apply to single-tooth files"):
        IOSSource(obj, fdi=11, up="+z")
    single = tmp_path / "tooth11.stl"
    trimesh.creation.icosphere(radius=4).export(single)
    with pytest.raises(InputError, match=r"label_map=, jaw= apply to jaw scans"):
        IOSSource(single, label_map="fdi", jaw="upper")


def test_ios_spec_names_the_label_map_of_a_lower_jaw_vtp(tmp_path):
    from synth.teeth.sources import source_from_spec

    t = random_rigid(5)
    v, f, lab = synthetic_jaw(lower_arch(), scan_from_arch=t)
    p = write_vtp(tmp_path / "lower.vtp", v, f, _mesh_labeler_labels(face_labels_majority(f, lab),
                                                                     "mesh-labeler-lower"))
    src = source_from_spec(f"ios:{p}?label_map=mesh-labeler-lower&jaw=lower")
    assert src.available() == tuple(sorted(lower_arch()))
    direct = IOSSource(p, label_map="mesh-labeler-lower").sample(46, 0)
    np.testing.assert_allclose(src.sample(46, 0).mesh.vertices, direct.mesh.vertices, atol=1e-12)
    # read with the default (upper) map, the same labels name upper teeth: 16, not 46
    assert 16 in source_from_spec(f"ios:{p}").available()
    with pytest.raises(InputError, match=r"label_map='lower': unknown; expected one of"):
        source_from_spec(f"ios:{p}?label_map=lower")


# --------------------------------------------------------------------------------------------------
# the real Mesh Labeler scan


@pytest.fixture(scope="module")
def real_scan(vtp_scan):
    start = time.perf_counter()
    scan = load_jaw_scan(vtp_scan)
    return scan, time.perf_counter() - start


@pytest.mark.shared
def test_real_vtp_loads_the_upper_teeth(real_scan):
    scan, seconds = real_scan
    assert scan.jaw == "upper" and scan.label_map == "mesh-labeler"
    assert 95_000 < len(scan.mesh.faces) < 105_000
    present = set(scan.teeth)
    # Measured: 11-17 and 21-27 (labels 2-15); no third molars.
    assert {11, 16, 21, 26} <= present <= set(range(11, 19)) | set(range(21, 29))
    assert len(present) >= 12
    assert seconds < 20


@pytest.mark.shared
def test_real_vtp_arch_frame_puts_incisors_anterior_and_left_teeth_at_plus_x(real_scan):
    scan, _ = real_scan
    frame = arch_frame(scan)
    arch = {k: trimesh.transform_points([c], frame)[0] for k, c in tooth_centroids(scan).items()}
    front = max(arch, key=lambda k: arch[k][1])
    assert front in (11, 21)
    assert all(arch[k][0] > 0 for k in arch if k // 10 == 2)
    assert all(arch[k][0] < 0 for k in arch if k // 10 == 1)
    # The teeth are nearly coplanar in this frame (a flat occlusal plane), within a few mm.
    assert np.ptp([p[2] for p in arch.values()]) < 8


@pytest.mark.shared
def test_real_vtp_extracts_26_as_a_watertight_molar_with_cusps_up(real_scan):
    scan, _ = real_scan
    tooth = extract_tooth(scan, 26)
    assert tooth.watertight  # measured: all 14 teeth of this scan cap watertight
    assert tooth.mesh.volume > 0
    # Footprint: the smallest-area rectangle around the XY outline; measured 13.3 x 13.1 mm (the
    # segment includes a margin of gum-coloured surface around the cervical line, so above the
    # 10 x 11 mm of Wheeler's table).
    xy = tooth.mesh.vertices[:, :2]
    best = min((np.ptp(xy @ np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]]), axis=0)
                for a in np.radians(np.arange(0, 90, 1.0))), key=np.prod)
    assert 9 <= best.min() and best.max() <= 14
    assert 5 <= tooth.extents_mm[2] <= 10  # measured 7.8
    # +Z is occlusal: the cap (the open cervical side) is at the bottom, the gum below it.
    n_cap = tooth.params["n_cap_faces"]
    assert n_cap > 0
    cap = trimesh.Trimesh(tooth.mesh.vertices, tooth.mesh.faces[-n_cap:], process=False)
    crown = trimesh.Trimesh(tooth.mesh.vertices, tooth.mesh.faces[:-n_cap], process=False)
    # Measured: cap centroid z -1.3, crown-surface centroid z +0.9, area-weighted cap normal
    # (0.06, 0.15, -0.69): the cap faces down, the cervical line dips and rises (-4.2 to +2.5 mm).
    assert cap.centroid[2] < crown.centroid[2] - 1.5
    cap_normal = (cap.face_normals * cap.area_faces[:, None]).sum(axis=0) / cap.area
    assert cap_normal[2] < -0.5
    # The highest 10% of the crown's surface (the cusps) lies above the origin.
    assert np.percentile(crown.vertices[:, 2], 90) > 2
    assert tooth.gingiva.centroid[2] < 0
    assert set(tooth.neighbours) == {25, 27}
    for n in tooth.neighbours.values():
        assert abs(n.centroid[1]) > 6  # mesial and distal along the arch, roughly +-Y at a molar
