"""Labelled jaw scans: reading them (Teeth3DS OBJ + JSON, VTK PolyData), the arch frame, tooth extraction.

A jaw scan is one IOS surface (teeth and gums, open) with a tooth label per face. Two layouts are read:

- Teeth3DS: ``NAME.obj`` plus ``NAME.json`` with "labels" (one FDI number per *vertex*, 0 = gingiva),
  "instances", "jaw" ('upper'/'lower') and "id_patient". A face takes the label that at least two of
  its three vertices share; a face whose three vertices all differ is gingiva (0).
- VTK XML PolyData ``.vtp`` with a per-face (cell) label array, as Mesh Labeler writes it. Its labels
  are not FDI numbers: a label map (`LABEL_MAPS`, or a dict) turns them into FDI numbers.
  'mesh-labeler' is the upper jaw: 0 gingiva, labels 1-16 = FDI 18, 17, ..., 11, 21, ..., 28 (what
  `shared/data/mesh-labeler/Example_01.vtp` uses); 'mesh-labeler-lower' assumes the same order on the
  lower jaw, 1-16 = 48, ..., 41, 31, ..., 38 (an assumption: no lower-jaw file was at hand).

The jaw (upper/lower) follows from the FDI numbers found; a `jaw=` argument or the JSON's "jaw" must
agree with them.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping

import numpy as np
import trimesh

from synth import fdi as _fdi
from synth.errors import InputError
from synth.teeth.base import Tooth, tooth_centroid
from synth.teeth.cap import cap_boundaries, largest_component
from synth.teeth.files import _as_single_trimesh, _check_path, _read_geometry, _validated_arrays, units_scale

__all__ = [
    "LABEL_MAPS",
    "JAW_SCAN_EXTENSIONS",
    "JawScan",
    "is_jaw_scan",
    "load_jaw_scan",
    "tooth_centroids",
    "arch_frame",
    "extract_tooth",
]

JAW_SCAN_EXTENSIONS: tuple[str, ...] = (".vtp", ".obj")

_UPPER_ORDER = [18, 17, 16, 15, 14, 13, 12, 11, 21, 22, 23, 24, 25, 26, 27, 28]
_LOWER_ORDER = [48, 47, 46, 45, 44, 43, 42, 41, 31, 32, 33, 34, 35, 36, 37, 38]

#: Named label-to-FDI maps (0 = gingiva). 'fdi': the labels are FDI numbers already (Teeth3DS).
LABEL_MAPS: dict[str, dict[int, int]] = {
    "mesh-labeler": {0: 0, **{i + 1: t for i, t in enumerate(_UPPER_ORDER)}},
    "mesh-labeler-lower": {0: 0, **{i + 1: t for i, t in enumerate(_LOWER_ORDER)}},
    "fdi": {0: 0, **{t: t for t in _fdi.PERMANENT_TEETH}},
}

_LABEL_ARRAY_NAMES = ("Label", "label", "labels", "Labels")


@dataclass
class JawScan:
    """One labelled jaw scan.

    Attributes
    ----------
    mesh : trimesh.Trimesh
        The whole surface (teeth and gingiva) in the scan's frame, mm; faces in file order.
    face_fdi : (n_faces,) int64
        FDI number of each face, 0 for gingiva.
    jaw : str
        'upper' or 'lower'.
    path : Path
        The mesh file.
    labels_path : Path or None
        The Teeth3DS JSON, None for a .vtp.
    format : str
        'vtp' or 'teeth3ds'.
    label_map : str
        The label map's name, or 'custom' for a dict.
    units : str
        The units given ('auto' resolved to 'mm').
    scale_to_mm : float
        Factor applied to the file's coordinates.
    id_patient : str or None
        Teeth3DS "id_patient".
    """

    mesh: trimesh.Trimesh
    face_fdi: np.ndarray
    jaw: str
    path: Path
    labels_path: Path | None = None
    format: str = "vtp"
    label_map: str = "mesh-labeler"
    units: str = "mm"
    scale_to_mm: float = 1.0
    id_patient: str | None = None

    @property
    def teeth(self) -> tuple[int, ...]:
        """FDI numbers present, sorted."""
        return tuple(int(t) for t in np.unique(self.face_fdi) if t != 0)

    def face_mask(self, fdi: int) -> np.ndarray:
        """(n_faces,) bool: the faces of tooth `fdi` (0: the gingiva)."""
        return self.face_fdi == int(fdi)

    def submesh(self, fdi: int) -> trimesh.Trimesh:
        """The faces of tooth `fdi` (0: the gingiva) as a mesh in the scan frame (may be empty)."""
        part = trimesh.Trimesh(self.mesh.vertices, self.mesh.faces[self.face_mask(fdi)],
                               process=False)
        part.remove_unreferenced_vertices()
        return part

    def require_tooth(self, fdi: int) -> int:
        """`fdi` validated and present.

        Raises
        ------
        InputError
            If `fdi` is not a permanent tooth or is not in the scan.
        """
        fdi = _fdi.validate_fdi(fdi)
        if fdi not in self.teeth:
            raise InputError(f"{self.path}: tooth {fdi} is not in this scan; the teeth present are "
                             f"{', '.join(map(str, self.teeth)) or 'none'}")
        return fdi


# --------------------------------------------------------------------------------------------------
# reading


def is_jaw_scan(path: str | Path, *, labels: str | Path | None = None) -> bool:
    """Whether `path` is read by `load_jaw_scan`: a .vtp, or an .obj with a labels JSON beside it."""
    p = Path(path)
    ext = p.suffix.lower()
    return ext == ".vtp" or (ext == ".obj" and (labels is not None or p.with_suffix(".json").exists()))


def _resolve_label_map(label_map: Any, default: str) -> tuple[dict[int, int], str]:
    if label_map is None:
        label_map = default
    if isinstance(label_map, str):
        if label_map not in LABEL_MAPS:
            raise InputError(f"label_map={label_map!r}: unknown; expected one of "
                             f"{', '.join(map(repr, LABEL_MAPS))} or a dict {{label: FDI or 0}}")
        return LABEL_MAPS[label_map], label_map
    if not isinstance(label_map, Mapping):
        raise InputError(f"label_map={label_map!r}: expected a map name "
                         f"({', '.join(map(repr, LABEL_MAPS))}) or a dict {{label: FDI or 0}}")
    out = {}
    for key, value in label_map.items():
        try:
            k = int(key)
        except (TypeError, ValueError):
            raise InputError(f"label_map key {key!r} is not an integer label") from None
        out[k] = 0 if value == 0 else _fdi.validate_fdi(value, what=f"label_map[{key!r}]")
    return out, "custom"


def _integer_labels(values: Any, *, where: str) -> np.ndarray:
    """(n,) int64 from a list or array of integral numbers."""
    if isinstance(values, list) and any(isinstance(v, bool) for v in values):
        raise InputError(f"{where}: holds true/false; expected integer labels")
    try:
        arr = np.asarray(values)
    except (ValueError, TypeError, OverflowError):
        raise InputError(f"{where}: is not a flat list of numbers; expected integer labels") from None
    if arr.ndim != 1:
        raise InputError(f"{where}: has shape {arr.shape}; expected a flat list of integer labels")
    if arr.size == 0:
        return arr.astype(np.int64)
    if arr.dtype.kind == "f":
        if not np.isfinite(arr).all() or (arr != np.round(arr)).any():
            raise InputError(f"{where}: holds non-integer values (e.g. "
                             f"{arr[~np.isfinite(arr) | (arr != np.round(arr))][0]!r}); expected "
                             "integer labels")
    elif arr.dtype.kind not in "iu":
        kind = {"U": "text", "S": "bytes", "O": "mixed or missing", "b": "true/false",
                "c": "complex"}.get(arr.dtype.kind, str(arr.dtype))
        raise InputError(f"{where}: holds {kind} values; expected integer labels")
    if np.abs(arr).max() > 2**31:
        raise InputError(f"{where}: holds labels as large as {np.abs(arr).max():.4g}; expected "
                         "small integer labels")
    return arr.astype(np.int64)


def _apply_label_map(raw: np.ndarray, mapping: dict[int, int], name: str, *, where: str) -> np.ndarray:
    values, inverse = np.unique(raw, return_inverse=True)
    unknown = [int(v) for v in values if int(v) not in mapping]
    if unknown:
        raise InputError(f"{where}: labels {unknown[:10]} are not in label map {name!r} (which "
                         f"covers {min(mapping)}-{max(mapping)}); pass label_map= a map that "
                         "covers them (a name or a dict {label: FDI or 0})")
    return np.array([mapping[int(v)] for v in values], dtype=np.int64)[inverse.ravel()]


def _faces_from_vertex_labels(vertex_labels: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """A face's label is the one at least two of its vertices share; 0 when all three differ."""
    a, b, c = (vertex_labels[faces[:, i]] for i in range(3))
    return np.where((a == b) | (a == c), a, np.where(b == c, b, 0))


def _read_vtp(path: Path, label_array: str | None) -> tuple[np.ndarray, np.ndarray, np.ndarray, str]:
    """vertices (n, 3), triangles (m, 3), labels (m,) or (n,), and 'cell'/'point'."""
    try:
        import vtk
        from vtk.util.numpy_support import vtk_to_numpy
    except ImportError:  # pragma: no cover - vtk is a core dependency
        raise ImportError("reading .vtp needs vtk: pip install 'vtk>=9.3'") from None
    reader = vtk.vtkXMLPolyDataReader()
    if not reader.CanReadFile(str(path)):
        raise InputError(f"{path}: is not a VTK XML PolyData file; expected a .vtp written by VTK "
                         "(e.g. Mesh Labeler, pyvista's save)")
    previous = vtk.vtkObject.GetGlobalWarningDisplay()
    vtk.vtkObject.GlobalWarningDisplayOff()  # the InputError below reports failures once
    try:
        reader.SetFileName(str(path))
        reader.Update()
    finally:
        vtk.vtkObject.SetGlobalWarningDisplay(previous)
    poly = reader.GetOutput()
    if reader.GetErrorCode() != 0 or poly is None or poly.GetNumberOfPoints() == 0:
        raise InputError(f"{path}: could not be read as VTK PolyData (VTK error code "
                         f"{reader.GetErrorCode()}, {poly.GetNumberOfPoints() if poly else 0} "
                         "points); expected a complete .vtp file - is it truncated?")
    vertices = vtk_to_numpy(poly.GetPoints().GetData()).astype(np.float64)
    n_points = len(vertices)
    if poly.GetNumberOfStrips():
        raise InputError(f"{path}: holds triangle strips; expected polygons (triangulate it first, "
                         "e.g. pyvista's mesh.triangulate().save(...))")
    cells = poly.GetPolys()
    offsets = vtk_to_numpy(cells.GetOffsetsArray()).astype(np.int64)
    conn = vtk_to_numpy(cells.GetConnectivityArray()).astype(np.int64)
    if len(offsets) < 2:
        raise InputError(f"{path}: has {n_points} points but no polygons; expected a surface mesh")
    if conn.size and (conn.min() < 0 or conn.max() >= n_points):
        raise InputError(f"{path}: polygons index points up to {conn.max()}, but there are "
                         f"{n_points}; the file is damaged - re-export it")
    sizes = np.diff(offsets)
    if (sizes < 3).any():
        raise InputError(f"{path}: has polygons with fewer than 3 points; expected a surface mesh")
    # Fan-triangulate polygons (IOS exports are triangles already); cell data follows its polygon.
    poly_index = np.repeat(np.arange(len(sizes)), sizes - 2)
    if (sizes == 3).all():
        triangles = conn.reshape(-1, 3)
    else:
        local = np.concatenate([np.arange(1, s - 1) for s in sizes])
        start = offsets[:-1][poly_index]
        triangles = np.column_stack([conn[start], conn[start + local], conn[start + local + 1]])
    first_poly = poly.GetNumberOfVerts() + poly.GetNumberOfLines()

    def arrays(data):
        return {data.GetArrayName(i): data.GetArray(i) for i in range(data.GetNumberOfArrays())
                if data.GetArray(i) is not None and data.GetArray(i).GetNumberOfComponents() == 1}

    cell_arrays, point_arrays = arrays(poly.GetCellData()), arrays(poly.GetPointData())
    names = [label_array] if label_array is not None else list(_LABEL_ARRAY_NAMES)
    for where, found in (("cell", cell_arrays), ("point", point_arrays)):
        for name in names:
            if name in found:
                values = vtk_to_numpy(found[name])
                if where == "cell":
                    return vertices, triangles, values[first_poly:][poly_index], where
                return vertices, triangles, values, where
    if label_array is None:
        integral = {n: a for n, a in cell_arrays.items() if a.GetDataType() in
                    (vtk.VTK_INT, vtk.VTK_UNSIGNED_INT, vtk.VTK_SHORT, vtk.VTK_UNSIGNED_SHORT,
                     vtk.VTK_CHAR, vtk.VTK_SIGNED_CHAR, vtk.VTK_UNSIGNED_CHAR, vtk.VTK_LONG,
                     vtk.VTK_UNSIGNED_LONG, vtk.VTK_LONG_LONG, vtk.VTK_UNSIGNED_LONG_LONG,
                     vtk.VTK_ID_TYPE)}
        if len(integral) == 1:
            (name, found), = integral.items()
            return vertices, triangles, vtk_to_numpy(found)[first_poly:][poly_index], "cell"
    available = sorted(cell_arrays) + [f"{n} (point)" for n in sorted(point_arrays)]
    raise InputError(f"{path}: no label array {' / '.join(map(repr, names))}; its arrays are "
                     f"{', '.join(available) or 'none'}; pass label_array= the name of the per-face "
                     "tooth label array")


def _read_teeth3ds(path: Path, labels_path: Path) -> tuple[np.ndarray, np.ndarray, Any, dict]:
    """vertices (n, 3), faces (m, 3), the raw per-vertex labels and the JSON object."""
    geometry = _read_geometry(path, maintain_order=True, skip_materials=True)
    if isinstance(geometry, trimesh.Scene) and len(geometry.geometry) > 1:
        raise InputError(f"{path}: holds {len(geometry.geometry)} objects; a Teeth3DS scan is one "
                         "mesh whose vertices match the JSON labels one to one")
    vertices, faces = _validated_arrays(_as_single_trimesh(geometry, path), path)
    n_v_lines = sum(1 for line in path.read_bytes().splitlines() if line.startswith(b"v "))
    if n_v_lines != len(vertices):
        raise InputError(f"{path}: has {n_v_lines} 'v' lines but {len(vertices)} vertices were read "
                         "(unused or texture-split vertices); the per-vertex labels cannot be "
                         "matched - expected a plain OBJ of 'v' and 'f' lines as in Teeth3DS")
    try:
        data = json.loads(labels_path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise InputError(f"{labels_path}: no such file; a Teeth3DS OBJ needs its labels JSON (same "
                         "name, .json), or pass labels= its path") from None
    except (OSError, UnicodeDecodeError, ValueError, RecursionError) as exc:
        raise InputError(f"{labels_path}: is not valid JSON ({type(exc).__name__}: "
                         f"{str(exc)[:120]}); expected an object with 'labels' (one FDI number per "
                         "vertex) and 'jaw'") from None
    if not isinstance(data, dict) or "labels" not in data:
        raise InputError(f"{labels_path}: expected a JSON object with 'labels' (one FDI number per "
                         f"vertex, 0 = gingiva); got {type(data).__name__}"
                         + (f" with keys {sorted(map(str, data))[:6]}" if isinstance(data, dict) else ""))
    return vertices, faces, data["labels"], data


def load_jaw_scan(path: str | Path, *, labels: str | Path | None = None, label_map: Any = None,
                  label_array: str | None = None, units: str = "auto",
                  jaw: str | None = None) -> JawScan:
    """Read a labelled jaw scan (Teeth3DS OBJ + JSON, or a .vtp with a per-face label array).

    Parameters
    ----------
    path : str or Path
        The .obj (Teeth3DS) or .vtp file.
    labels : str or Path, optional
        The Teeth3DS JSON; default: beside the OBJ with the same stem.
    label_map : str or dict, optional
        How file labels become FDI numbers: a name in `LABEL_MAPS` or ``{label: FDI or 0}``.
        Default: 'mesh-labeler' for .vtp, 'fdi' for Teeth3DS.
    label_array : str, optional
        Name of the .vtp label array; default: 'Label', 'label', 'labels' or 'Labels' (cell data,
        then point data), else the only integer cell array. Point labels become face labels as in
        Teeth3DS.
    units : str
        File units, as in `synth.teeth.files.load_mesh` ('auto' checks the size of the whole scan).
    jaw : str, optional
        'upper' or 'lower'; default: from the FDI numbers.

    Returns
    -------
    JawScan

    Raises
    ------
    InputError
        If a file is missing, damaged or of another format; the labels do not match the mesh or
        the label map; they mix upper and lower teeth or name none; `jaw` disagrees with them.
    """
    p = _check_path(path, JAW_SCAN_EXTENSIONS, what="jaw scan")
    if p.suffix.lower() == ".vtp":
        if labels is not None:
            raise InputError(f"labels={labels!r}: a .vtp carries its labels; labels= is for the "
                             "JSON of a Teeth3DS .obj")
        vertices, faces, raw, where = _read_vtp(p, label_array)
        mapping, map_name = _resolve_label_map(label_map, "mesh-labeler")
        labels_path, fmt, meta = None, "vtp", {}
        origin = f"{p} label array"
    else:
        labels_path = Path(labels) if labels is not None else p.with_suffix(".json")
        vertices, faces, raw, meta = _read_teeth3ds(p, labels_path)
        mapping, map_name = _resolve_label_map(label_map, "fdi")
        where, fmt, origin = "point", "teeth3ds", f"{labels_path} 'labels'"
    raw = _integer_labels(raw, where=origin)
    expected = len(faces) if where == "cell" else len(vertices)
    if len(raw) != expected:
        raise InputError(f"{origin}: has {len(raw)} labels, expected one per "
                         f"{'face' if where == 'cell' else 'vertex'} ({expected})")
    mapped = _apply_label_map(raw, mapping, map_name, where=origin)
    face_fdi = mapped if where == "cell" else _faces_from_vertex_labels(mapped, faces)

    teeth = sorted(set(np.unique(face_fdi).tolist()) - {0})
    if not teeth:
        raise InputError(f"{origin}: labels no tooth (every face is gingiva); expected tooth labels")
    quadrants = {t // 10 for t in teeth}
    inferred = "upper" if quadrants <= {1, 2} else "lower" if quadrants <= {3, 4} else None
    if inferred is None:
        raise InputError(f"{origin}: mixes upper and lower teeth ({teeth}); expected one jaw - for a "
                         "lower-jaw Mesh Labeler file pass label_map='mesh-labeler-lower'")
    for given, what in ((jaw, "jaw="), (meta.get("jaw"), f"{labels_path} 'jaw'")):
        if given is None:
            continue
        if given not in ("upper", "lower"):
            raise InputError(f"{what} {given!r}: expected 'upper' or 'lower'")
        if given != inferred:
            hint = (" (pass label_map='mesh-labeler-lower' for a lower-jaw Mesh Labeler file)"
                    if fmt == "vtp" else "")
            raise InputError(f"{what} {given!r} disagrees with the teeth labelled ({teeth}: "
                             f"{inferred} jaw){hint}")

    used = np.unique(faces)
    diagonal = float(np.linalg.norm(np.ptp(vertices[used], axis=0)))
    scale = units_scale(units, diagonal, path=p, what="jaw scan")
    mesh = trimesh.Trimesh(vertices * scale, faces, process=False)
    patient = meta.get("id_patient")
    return JawScan(mesh=mesh, face_fdi=face_fdi.astype(np.int64), jaw=inferred, path=p,
                   labels_path=labels_path, format=fmt, label_map=map_name,
                   units="mm" if units == "auto" else units, scale_to_mm=scale,
                   id_patient=None if patient is None else str(patient))


# --------------------------------------------------------------------------------------------------
# arch frame


def _area_centroid(mesh: trimesh.Trimesh) -> np.ndarray:
    tri = mesh.triangles
    area = mesh.area_faces
    if area.sum() <= 0:
        return tri.reshape(-1, 3).mean(axis=0)
    return (tri.mean(axis=1) * area[:, None]).sum(axis=0) / area.sum()


def tooth_centroids(scan: JawScan) -> dict[int, np.ndarray]:
    """Area-weighted centroid of each tooth's largest connected piece, scan frame, mm.

    Returns
    -------
    dict[int, (3,) float64]
        FDI number -> centroid.
    """
    return {t: _area_centroid(largest_component(scan.submesh(t))[0]) for t in scan.teeth}


def _occlusal_votes(scan: JawScan, teeth: list[int], centroids: dict[int, np.ndarray]) -> np.ndarray:
    """(k, 3) unit vectors, per tooth, from its cervical line (where it meets the gingiva, else its
    open boundary) to its centroid: the crown lies occlusal of its cervical line."""
    faces = scan.mesh.faces
    gum_vertices = np.zeros(len(scan.mesh.vertices), dtype=bool)
    gum_vertices[faces[scan.face_fdi == 0].ravel()] = True
    votes = []
    for t in teeth:
        tooth_v = np.unique(faces[scan.face_fdi == t].ravel())
        cervical = tooth_v[gum_vertices[tooth_v]]
        if len(cervical) < 3:
            sub = scan.submesh(t)
            edges = sub.edges_sorted
            _, inv, cnt = np.unique(edges, axis=0, return_inverse=True, return_counts=True)
            boundary = np.unique(edges[cnt[inv.ravel()] == 1].ravel())
            points = sub.vertices[boundary]
        else:
            points = scan.mesh.vertices[cervical]
        if len(points) < 3:
            continue
        v = centroids[t] - points.mean(axis=0)
        if np.linalg.norm(v) > 1e-9:
            votes.append(v / np.linalg.norm(v))
    return np.array(votes).reshape(-1, 3)


def arch_frame(scan: JawScan) -> np.ndarray:
    """The arch frame of a jaw scan: the seed paper's template frame with +Z occlusal.

    Origin O: the mean of the tooth centroids (`tooth_centroids`), third molars excluded.
    +Z: the normal of the least-squares plane through those centroids, signed occlusally (from each
    tooth's cervical line towards its crown: down for an upper jaw). +Y: anterior, from O towards the
    midpoint of the central incisors' centroids (11/21 or 31/41), projected into the plane; without
    both central incisors, from the midpoint of the rearmost left-right pair of the same tooth type
    to that of the frontmost pair. +X = Y x Z (the patient's left in an upper jaw).

    The paper ("Template construction", after its reference 7) names these axes differently: its
    +Z is our +Y (O towards the incisor midpoint A); its horizontal plane (helped by the second
    molars' centroids) is our XY plane, so its X/Y are our X/Z up to sign. We follow DESIGN.md:
    +Z occlusal, +Y anterior.

    Parameters
    ----------
    scan : JawScan

    Returns
    -------
    (4, 4) float64
        T_arch_from_scan: homogeneous transform taking scan coordinates to arch coordinates (mm).

    Raises
    ------
    InputError
        If there are fewer than three teeth (third molars aside), their centroids are collinear,
        the occlusal side cannot be told, or neither both central incisors nor two left-right
        pairs are present to give the anterior direction.

    References
    ----------
    Seed paper, section "Template construction" (coordinate system after its reference 7).
    """
    centroids = tooth_centroids(scan)
    teeth = [t for t in centroids if t % 10 != 8]
    present = ", ".join(map(str, scan.teeth))
    if len(teeth) < 3:
        raise InputError(f"{scan.path}: needs at least three teeth (third molars aside) for the arch "
                         f"frame; it has {present}. Load the tooth as a single-tooth file instead "
                         "(IOSSource with up=/anterior=)")
    points = np.array([centroids[t] for t in teeth])
    origin = points.mean(axis=0)
    _, s, vt = np.linalg.svd(points - origin)
    if s[1] < 0.05 * s[0]:
        raise InputError(f"{scan.path}: the centroids of teeth {present} lie on a line, so the "
                         "occlusal plane is undetermined; needs teeth from both sides or along a "
                         "curve of the arch")
    z = vt[2]
    votes = _occlusal_votes(scan, teeth, centroids)
    score = float((votes @ z).sum()) if len(votes) else 0.0
    if abs(score) < 0.25 * max(len(votes), 1):
        gum = scan.submesh(0)
        if len(gum.faces) == 0:
            raise InputError(f"{scan.path}: cannot tell the occlusal side (the teeth have no "
                             "cervical boundary and there is no gingiva)")
        score = float((origin - _area_centroid(gum)) @ z)
    if score < 0:
        z = -z

    quadrants = (1, 2) if scan.jaw == "upper" else (4, 3)
    pairs = sorted(p for p in range(1, 8) if all(q * 10 + p in centroids for q in quadrants))
    incisors = [q * 10 + 1 for q in quadrants]
    if all(t in centroids for t in incisors):
        y = (centroids[incisors[0]] + centroids[incisors[1]]) / 2 - origin
    elif len(pairs) >= 2:
        def mid(p):
            return (centroids[quadrants[0] * 10 + p] + centroids[quadrants[1] * 10 + p]) / 2
        y = mid(pairs[0]) - mid(pairs[-1])
    else:
        raise InputError(f"{scan.path}: cannot tell the anterior direction: needs both central "
                         f"incisors ({incisors[0]} and {incisors[1]}) or two left-right pairs of "
                         f"the same tooth types; it has {present}")
    y = y - z * float(y @ z)
    if np.linalg.norm(y) < 1e-6:
        raise InputError(f"{scan.path}: the anterior direction is along the occlusal normal; the "
                         "tooth labels or geometry look inconsistent")
    y /= np.linalg.norm(y)
    x = np.cross(y, z)
    rotation = np.stack([x, y, z])
    transform = np.eye(4)
    transform[:3, :3] = rotation
    transform[:3, 3] = -rotation @ origin
    return transform


# --------------------------------------------------------------------------------------------------
# extraction


def extract_tooth(scan: JawScan, fdi: int, *, cap: bool = True, neighbours: bool = True,
                  gingiva: bool = True, frame: np.ndarray | None = None) -> Tooth:
    """One tooth of a jaw scan in its local frame (arch axes, origin at its centroid).

    The tooth's labelled faces are reduced to their largest edge-connected piece (stray islands of
    the label are dropped and counted in ``params``), then, with `cap`, every open boundary (the
    cervical opening where it met the gum, and any small holes) is closed by `cap_boundaries`; the
    cap faces are the last ``params['n_cap_faces']`` faces of the mesh.
    The origin is `tooth_centroid` of that final mesh (the volume centroid once it is capped). Neighbours and gingiva are the
    scan's faces with those labels, uncapped, in the same frame.

    Parameters
    ----------
    scan : JawScan
    fdi : int
        The tooth.
    cap : bool
        Close the open boundaries so the crown is watertight where its surface allows.
    neighbours : bool
        Fill ``Tooth.neighbours`` with those of `synth.fdi.neighbours(fdi)` present in the scan.
    gingiva : bool
        Fill ``Tooth.gingiva`` with the gingiva faces (label 0).
    frame : (4, 4) float64, optional
        T_arch_from_scan, when already computed; default `arch_frame(scan)`.

    Returns
    -------
    Tooth
        ``seed`` None, ``source`` 'ios:PATH'; ``params`` hold the file, FDI, jaw, label map, units,
        face counts, components dropped, whether capped and watertight, the arch frame and
        T_local_from_scan.

    Raises
    ------
    InputError
        If `fdi` is not a permanent tooth or not in the scan (the message lists those present), or
        the arch frame cannot be built (see `arch_frame`).
    """
    fdi = scan.require_tooth(fdi)
    frame = arch_frame(scan) if frame is None else np.asarray(frame, dtype=np.float64)
    raw = scan.submesh(fdi)
    mesh, n_dropped, n_faces_dropped = largest_component(raw)
    n_loops, methods, n_cap, n_removed = 0, [], 0, 0
    if cap:
        result = cap_boundaries(mesh)
        mesh, n_loops, methods = result.mesh, result.n_loops, result.methods
        n_cap, n_removed = result.n_cap_faces, result.n_faces_removed
    rotation = frame[:3, :3]
    centre = tooth_centroid(mesh)
    local = np.eye(4)
    local[:3, :3] = rotation
    local[:3, 3] = -rotation @ centre
    mesh.apply_transform(local)

    near = {}
    if neighbours:
        for n in _fdi.neighbours(fdi):
            if n in scan.teeth:
                near[n] = scan.submesh(n).apply_transform(local)
    gum = None
    if gingiva and scan.face_mask(0).any():
        gum = scan.submesh(0).apply_transform(local)
    params = {
        "file": str(scan.path),
        "labels_file": None if scan.labels_path is None else str(scan.labels_path),
        "format": scan.format, "fdi": fdi, "jaw": scan.jaw, "label_map": scan.label_map,
        "units": scan.units, "scale_to_mm": scan.scale_to_mm, "id_patient": scan.id_patient,
        "n_faces_label": int(len(raw.faces)), "n_faces": int(len(mesh.faces)),
        "n_components_dropped": n_dropped, "n_faces_dropped": n_faces_dropped,
        "n_faces_nonmanifold_removed": n_removed,
        "capped": bool(cap), "n_cap_loops": n_loops, "n_cap_faces": n_cap, "cap_methods": methods,
        "watertight": bool(mesh.is_watertight),
        "neighbours": sorted(near), "gingiva": gum is not None,
        "T_arch_from_scan": frame.tolist(), "T_local_from_scan": local.tolist(),
    }
    return Tooth(mesh=mesh, fdi=fdi, seed=None, source=f"ios:{scan.path}", params=params,
                 neighbours=near, gingiva=gum)
