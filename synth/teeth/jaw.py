"""Labelled jaw scans: reading them (Teeth3DS OBJ + JSON, VTK PolyData) into a `JawScan`.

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
agree with them. The scan itself (`JawScan`), its arch frame and tooth extraction are
`synth.teeth.jaw_frame`.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Mapping

import numpy as np
import trimesh

from synth.core import fdi as _fdi
from synth.core.errors import InputError
from synth.core.meshio import as_single_trimesh, check_path, read_geometry, units_scale, validated_arrays
from synth.teeth.jaw_frame import JawScan

__all__ = ["LABEL_MAPS", "JAW_SCAN_EXTENSIONS", "is_jaw_scan", "load_jaw_scan"]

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
    geometry = read_geometry(path, maintain_order=True, skip_materials=True)
    if isinstance(geometry, trimesh.Scene) and len(geometry.geometry) > 1:
        raise InputError(f"{path}: holds {len(geometry.geometry)} objects; a Teeth3DS scan is one "
                         "mesh whose vertices match the JSON labels one to one")
    vertices, faces = validated_arrays(as_single_trimesh(geometry, path), path)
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
        File units, as in `synth.core.meshio.load_mesh` ('auto' checks the size of the whole scan).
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
    p = check_path(path, JAW_SCAN_EXTENSIONS, what="jaw scan")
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
