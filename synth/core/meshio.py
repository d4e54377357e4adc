"""Reading mesh files (STL, OBJ, PLY, OFF; VTK's .vtp and .vtk) in millimetres: the one reader every
package uses.

Units. Every mesh leaves this module in millimetres. A file states no units, so the caller says which
(`units='mm'|'m'|'cm'|'um'`); with `units='auto'` the file is taken as millimetres unless its size
says otherwise: a bounding-box diagonal under 0.1 looks like metres (a 12 mm crown written in metres
is 0.012 long) and one over 1000 looks like micrometres, and both raise `InputError` that says which
`units=` to pass. Centimetres are not guessed (a 1.2 cm crown is as plausible as a tiny test mesh).
"""

from __future__ import annotations

import io
import logging
import warnings
from pathlib import Path
from typing import Any, Sequence

import numpy as np
import trimesh

from synth.core.errors import InputError

__all__ = ["MESH_EXTENSIONS", "VTK_EXTENSIONS", "SURFACE_EXTENSIONS", "UNIT_SCALES", "load_mesh", "mesh_in_mm", "units_scale", "check_path", "read_geometry",
           "as_single_trimesh", "validated_arrays"]

#: File extensions of single meshes (trimesh's readers; folder sources look for these).
MESH_EXTENSIONS: tuple[str, ...] = (".stl", ".obj", ".ply", ".off")
#: VTK PolyData files (XML .vtp, legacy .vtk), read through pyvista; jaw scans come as .vtp.
VTK_EXTENSIONS: tuple[str, ...] = (".vtp", ".vtk")
#: Every file `load_mesh` reads.
SURFACE_EXTENSIONS: tuple[str, ...] = MESH_EXTENSIONS + VTK_EXTENSIONS

#: Millimetres per file unit.
UNIT_SCALES: dict[str, float] = {"mm": 1.0, "m": 1000.0, "cm": 10.0, "um": 1e-3}

# 'auto' thresholds on the bounding-box diagonal in file units (see the module docstring).
_METRES_BELOW = 0.1
_MICROMETRES_ABOVE = 1000.0


# --------------------------------------------------------------------------------------------------
# units


def units_scale(units: str, diagonal: float, *, path: str | Path, what: str = "mesh") -> float:
    """Millimetres per file unit for a mesh of bounding-box `diagonal` (file units).

    Parameters
    ----------
    units : str
        'mm', 'm', 'cm', 'um' or 'auto' (millimetres unless the size looks like metres or
        micrometres, which raises).
    diagonal : float
        Bounding-box diagonal of the mesh in the file's units.
    path : str or Path
        The file, for messages.
    what : str
        What the file holds ('mesh', 'jaw scan'), for messages.

    Returns
    -------
    float
        The factor that takes file coordinates to millimetres.

    Raises
    ------
    InputError
        If `units` is not one of the above, or in 'auto' mode the size looks like metres or
        micrometres.
    """
    if not isinstance(units, str) or units not in (*UNIT_SCALES, "auto"):
        raise InputError(f"units={units!r} for {path}: expected one of 'mm', 'm', 'cm', 'um' or "
                         "'auto' (mm unless the size looks like metres or micrometres)")
    if units != "auto":
        return UNIT_SCALES[units]
    if diagonal < _METRES_BELOW:
        raise InputError(
            f"{path}: {what} looks like metres (diagonal {diagonal:.4g} file units, expected "
            f"{_METRES_BELOW:g}-{_MICROMETRES_ABOVE:g} for millimetres); pass units='m' "
            "(CLI: --units m) to convert, or units='mm' if it really is that small")
    if diagonal > _MICROMETRES_ABOVE:
        raise InputError(
            f"{path}: {what} looks like micrometres (diagonal {diagonal:.4g} file units, expected "
            f"{_METRES_BELOW:g}-{_MICROMETRES_ABOVE:g} for millimetres); pass units='um' "
            "(CLI: --units um) to convert, or units='mm' if it really is that large")
    return 1.0


# --------------------------------------------------------------------------------------------------
# reading


def check_path(path: str | Path, extensions: Sequence[str], *, what: str) -> Path:
    try:
        p = Path(path)
    except TypeError:
        raise InputError(f"{what} path {path!r} is not a path; expected a file name") from None
    if not p.exists():
        raise InputError(f"{p}: no such file; expected an existing {what} "
                         f"({', '.join(extensions)})")
    if not p.is_file():
        raise InputError(f"{p} is not a file; expected a {what} ({', '.join(extensions)})")
    if p.suffix.lower() not in extensions:
        raise InputError(f"{p}: unsupported extension {p.suffix or '(none)'!r}; expected a {what} "
                         f"with one of {', '.join(extensions)} (convert it, e.g. with meshlab)")
    return p


def _read_vtk(path: Path) -> trimesh.Trimesh | trimesh.PointCloud:
    """A .vtp/.vtk file as a triangle mesh (polygons fan-triangulated), or as points when it has
    no polygons."""
    import pyvista

    try:
        data = pyvista.read(str(path))
    except Exception as exc:  # VTK's readers raise several types on damaged files
        raise InputError(f"{path}: could not be read as VTK data ({type(exc).__name__}: "
                         f"{str(exc)[:200]}); expected a VTK PolyData file (.vtp or legacy .vtk)") from None
    if isinstance(data, pyvista.MultiBlock):
        data = data.combine()
    if data is None or data.n_points == 0:
        raise InputError(f"{path}: holds no points; expected a surface mesh or a point cloud")
    surface = data if isinstance(data, pyvista.PolyData) else data.extract_surface()
    vertices = np.asarray(surface.points, dtype=np.float64)
    if surface.faces.size:  # polygons (lines and vertex cells are kept apart by VTK)
        tri = surface.triangulate()
        return trimesh.Trimesh(np.asarray(tri.points, dtype=np.float64),
                               np.asarray(tri.regular_faces, dtype=np.int64), process=False)
    return trimesh.PointCloud(vertices)


def read_geometry(path: Path, **kwargs: Any) -> Any:
    """trimesh's reader on `path` (pyvista's for .vtp/.vtk), every failure turned into an InputError
    naming the file."""
    ext = path.suffix.lower()[1:]
    if f".{ext}" in VTK_EXTENSIONS:
        return _read_vtk(path)
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise InputError(f"{path}: cannot be read ({exc}); check its permissions") from None
    if not data.strip():
        raise InputError(f"{path}: the file is empty; expected a {ext.upper()} triangle mesh")
    try:
        # trimesh's readers warn and log on damaged input; the InputError below says it once.
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            level = logging.getLogger("trimesh").level
            logging.getLogger("trimesh").setLevel(logging.CRITICAL)
            try:
                return trimesh.load(io.BytesIO(data), file_type=ext, process=False, **kwargs)
            finally:
                logging.getLogger("trimesh").setLevel(level)
    except Exception as exc:  # any reader failure on a damaged file is an input problem
        detail = str(exc).splitlines()[0][:200] if str(exc) else ""
        raise InputError(f"{path}: could not be read as {ext.upper()} ({type(exc).__name__}: "
                         f"{detail}); expected a valid {ext.upper()} triangle mesh: check the file "
                         "is complete (not truncated) or re-export it") from None


def as_single_trimesh(geometry: Any, path: Path) -> trimesh.Trimesh:
    """One Trimesh from what trimesh read: a Scene's meshes are concatenated (transforms applied)."""
    if isinstance(geometry, trimesh.Scene):
        meshes = [g for g in geometry.dump(concatenate=False) if isinstance(g, trimesh.Trimesh)]
        meshes = [m for m in meshes if len(m.faces)]
        if not meshes:
            raise InputError(f"{path}: holds no triangles (a scene of {len(geometry.geometry)} "
                             "non-mesh geometries); expected a triangle mesh")
        if len(meshes) == 1:
            return meshes[0]
        # An OBJ is split per material/group by trimesh; for one tooth those parts are one surface.
        return trimesh.util.concatenate(meshes)
    if isinstance(geometry, trimesh.Trimesh):
        return geometry
    raise InputError(f"{path}: holds a {type(geometry).__name__}, not a triangle mesh (no faces); "
                     "expected a surface mesh, not a point cloud or curves")


def validated_arrays(mesh: trimesh.Trimesh, path: Path) -> tuple[np.ndarray, np.ndarray]:
    """(n, 3) float64 vertices and (m, 3) int64 faces, checked finite and in range."""
    vertices = np.asarray(mesh.vertices, dtype=np.float64)
    faces = np.asarray(mesh.faces)
    if vertices.ndim != 2 or vertices.shape[1] != 3 or len(vertices) == 0:
        raise InputError(f"{path}: has no vertices (shape {vertices.shape}); expected a triangle mesh")
    if faces.size == 0:
        raise InputError(f"{path}: has {len(vertices)} vertices but no faces; expected a triangle "
                         "mesh (is it a point cloud?)")
    if faces.ndim != 2 or faces.shape[1] != 3 or faces.dtype.kind not in "iu":
        raise InputError(f"{path}: faces have shape {faces.shape} ({faces.dtype}); expected (m, 3) "
                         "integer triangles")
    bad = ~np.isfinite(vertices).all(axis=1)
    if bad.any():
        raise InputError(f"{path}: {int(bad.sum())} of {len(vertices)} vertices are NaN or infinite "
                         f"(first: vertex {int(np.flatnonzero(bad)[0])}); expected finite coordinates "
                         "- repair or re-export the mesh")
    faces = faces.astype(np.int64)
    out = (faces < 0) | (faces >= len(vertices))
    if out.any():
        row = int(np.flatnonzero(out.any(axis=1))[0])
        raise InputError(f"{path}: face {row} indexes vertex {int(faces[row][out[row]][0])}, but "
                         f"there are {len(vertices)} vertices (0-{len(vertices) - 1}); the file is "
                         "damaged - re-export it")
    return vertices, faces


def load_mesh(path: str | Path, *, units: str = "auto") -> trimesh.Trimesh:
    """Read a single-tooth (or any) triangle mesh file, in millimetres.

    Parameters
    ----------
    path : str or Path
        An STL (binary or ASCII), OBJ, PLY or OFF file, or VTK PolyData (.vtp, .vtk; polygons
        fan-triangulated). An OBJ that trimesh splits into several parts (per material or group)
        is concatenated into one mesh, transforms applied.
    units : str
        The file's units: 'mm', 'm', 'cm', 'um', or 'auto' (see the module docstring).

    Returns
    -------
    trimesh.Trimesh
        The mesh in mm, duplicate vertices merged (STL stores none shared), faces as in the file.
        ``metadata`` holds 'file', 'units' (the file's) and 'scale_to_mm'.

    Raises
    ------
    InputError
        If the file is missing, has an unsupported extension, cannot be parsed, holds no faces,
        has NaN/infinite vertices or faces indexing missing vertices, or `units` is invalid or
        'auto' finds metres/micrometres.
    """
    p = check_path(path, SURFACE_EXTENSIONS, what="mesh file")
    return mesh_in_mm(read_geometry(p), p, units)


def mesh_in_mm(loaded: Any, path: Path, units: str = "auto", *, process: bool = True) -> trimesh.Trimesh:
    """A loaded geometry as one validated mesh in mm (`load_mesh` after reading).

    `process` False keeps the vertices exactly as written (no merging of duplicates, no dropping of
    unreferenced ones), for data stored per vertex beside the file. The units' size check looks at
    the referenced vertices only. Raises as `load_mesh`.
    """
    mesh = as_single_trimesh(loaded, path)
    vertices, faces = validated_arrays(mesh, path)
    diagonal = float(np.linalg.norm(np.ptp(vertices[np.unique(faces)], axis=0)))
    scale = units_scale(units, diagonal, path=path)
    out = trimesh.Trimesh(vertices * scale, faces, process=process)
    out.metadata.update({"file": str(path), "units": "mm" if units == "auto" else units,
                         "scale_to_mm": scale})
    return out
