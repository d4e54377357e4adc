"""IOS mesh files: single-tooth meshes (STL/OBJ/PLY/OFF), their units, cervical capping, the `ios:` source.

Jaw scans with per-face tooth labels (Teeth3DS OBJ + JSON, VTK PolyData) are read by `synth.teeth.jaw`
and taken apart by `synth.teeth.jaw_frame`; `IOSSource` here fronts both: a single-tooth file, a folder
of them, or one labelled jaw scan. Meshes are read by `synth.core.meshio` (millimetres, units checked).
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import Any

import numpy as np

from synth.core import fdi as _fdi
from synth.core.errors import InputError
from synth.core.meshio import MESH_EXTENSIONS, check_path, load_mesh
from synth.teeth.base import Tooth, tooth_centroid
from synth.teeth.cap import cap_boundaries, largest_component
from synth.teeth.jaw import is_jaw_scan, load_jaw_scan
from synth.teeth.jaw_frame import arch_frame, extract_tooth

__all__ = [
    "fdi_from_filename",
    "IOSSource",
]

# --------------------------------------------------------------------------------------------------
# the ios: source

_FDI_PATTERNS = (re.compile(r"(?i)(?:fdi|tooth)[\s=_-]*(\d{2})(?!\d)"),
                 re.compile(r"^(\d{2})$"))


def fdi_from_filename(path: str | Path) -> int | None:
    """The FDI number a file name states ('..._FDI=26.obj', 'tooth26.stl', 'tooth_26.ply', '26.off').

    Returns
    -------
    int or None
        The number, or None when the name states none.

    Raises
    ------
    InputError
        If the name states a number that is not a permanent tooth ('FDI=99').
    """
    stem = Path(path).stem
    for pattern in _FDI_PATTERNS:
        match = pattern.search(stem)
        if match:
            return _fdi.validate_fdi(int(match.group(1)), what=f"FDI number in file name {path}")
    return None


_AXES = {"x": 0, "y": 1, "z": 2}


def _direction(value: Any, *, name: str) -> np.ndarray:
    """A unit (3,) vector from '+x'/'-y'/'z' or a 3-sequence."""
    if isinstance(value, str):
        s = value.strip().lower()
        sign = -1.0 if s.startswith("-") else 1.0
        axis = s.lstrip("+-")
        if axis not in _AXES:
            raise InputError(f"{name}={value!r}: expected an axis '+x', '-x', '+y', '-y', '+z', "
                             "'-z' or a 3-vector in the file's frame")
        v = np.zeros(3)
        v[_AXES[axis]] = sign
        return v
    try:
        v = np.asarray(value, dtype=np.float64).reshape(3)
    except (TypeError, ValueError):
        raise InputError(f"{name}={value!r}: expected an axis such as '-y' or a 3-vector") from None
    norm = float(np.linalg.norm(v))
    if not np.isfinite(norm) or norm < 1e-12:
        raise InputError(f"{name}={value!r}: expected a finite non-zero 3-vector")
    return v / norm


def _file_rotation(up: Any, anterior: Any) -> np.ndarray:
    """(3, 3) rotation taking file coordinates to the local frame (rows: local X, Y, Z in the file)."""
    if up is None:
        if anterior is not None:
            raise InputError("anterior= needs up= as well (the occlusal direction in the file)")
        return np.eye(3)
    z = _direction(up, name="up")
    if anterior is None:
        # The smallest rotation that takes `up` onto +Z keeps the rest of the file's axes.
        axis = np.cross(z, [0.0, 0.0, 1.0])
        s, c = float(np.linalg.norm(axis)), float(z[2])
        if s < 1e-12:
            return np.eye(3) if c > 0 else np.diag([1.0, -1.0, -1.0])
        k = axis / s
        kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
        return np.eye(3) + s * kx + (1 - c) * kx @ kx
    y = _direction(anterior, name="anterior")
    y = y - z * float(y @ z)
    if np.linalg.norm(y) < 1e-6:
        raise InputError(f"anterior={anterior!r} is parallel to up={up!r}; expected two different "
                         "directions (occlusal and anterior)")
    y /= np.linalg.norm(y)
    return np.stack([np.cross(y, z), y, z])


class IOSSource:
    """Teeth read from IOS files: spec 'ios:PATH'.

    PATH is one of

    - a labelled jaw scan (`.vtp`, or a Teeth3DS `.obj` with its `.json`; see
      `synth.teeth.jaw.load_jaw_scan`): every tooth in it, extracted by `extract_tooth` into its local
      frame (arch axes), with neighbours and gingiva;
    - a single-tooth mesh file (STL/OBJ/PLY/OFF): the tooth `fdi=`, or the one its name states
      ('..._FDI=26.obj', 'tooth26.stl');
    - a folder of single-tooth files, each naming its FDI number (files naming none are skipped,
      see `skipped`): seed i is the i-th file of that tooth in sorted name order.

    A single-tooth file carries no arch, so its local frame is: origin at `tooth_centroid` of the mesh, axes
    as in the file, unless `up=` gives the file's occlusal direction (which becomes +Z, by the
    smallest rotation) and optionally `anterior=` (which becomes +Y; for mesiodistal-along-Y teeth
    that is the mesial direction of a posterior tooth, see `synth.core.fdi`). Example: the sjtu-teeth
    crowns (file x = patient's left, y = up, z = anterior) are in the arch frame with
    ``up='-y', anterior='+z'`` for upper teeth and ``up='+y', anterior='+z'`` for lower ones.
    Open single-tooth meshes are capped like jaw-scan teeth when `cap` is true.

    A file holds one individual per tooth: only seed 0 exists for a jaw scan or a single file;
    a folder has as many seeds as files of that tooth.

    Parameters
    ----------
    path : str or Path
        The file or folder.
    fdi : int, optional
        The tooth of a single-tooth file whose name states none.
    up, anterior : str or (3,) array_like, optional
        Occlusal and anterior directions of single-tooth files, in file coordinates ('-y', [0, 0, 1]).
    frame : {'arch'}, optional
        Single-tooth files in the arch frame (x patient's left, y up, z anterior: the sjtu-teeth
        crowns): up='-y', anterior='+z' for upper teeth and up='+y', anterior='+z' for lower ones,
        chosen per tooth from its FDI number.
    units : str
        File units, as in `load_mesh`.
    labels, label_map, label_array, jaw
        Passed to `load_jaw_scan` for a jaw scan.
    cap, neighbours, gingiva : bool
        As in `extract_tooth` (`cap` also applies to open single-tooth files).

    Raises
    ------
    InputError
        If PATH does not exist or holds no usable file, or a single file's FDI number is unknown.
    """

    def __init__(self, path: str | Path, *, fdi: int | None = None, up: Any = None,
                 anterior: Any = None, frame: str | None = None, units: str = "auto", labels: str | Path | None = None,
                 label_map: Any = None, label_array: str | None = None, jaw: str | None = None,
                 cap: bool = True, neighbours: bool = True, gingiva: bool = True) -> None:
        self.path = Path(path)
        self.spec = f"ios:{self.path}"
        if frame not in (None, "arch"):
            raise InputError(f"ios:{path}: frame={frame!r} not known; expected 'arch' (files in the "
                             "arch frame: x patient's left, y up, z anterior, as the sjtu-teeth crowns)")
        if frame is not None and (up is not None or anterior is not None):
            raise InputError(f"ios:{path}: frame= sets up= and anterior= per tooth; give one or the other")
        self._frame_name = frame
        self._rotation = _file_rotation(up, anterior)
        self._up, self._anterior = up, anterior
        self._units = units
        self._options = {"cap": cap, "neighbours": neighbours, "gingiva": gingiva}
        self._scan = None
        self._frame = None
        self.skipped: tuple[Path, ...] = ()
        self._files: dict[int, list[Path]] = {}
        if not self.path.exists():
            raise InputError(f"{self.spec}: {self.path} does not exist; expected a jaw scan, a "
                             "single-tooth mesh file or a folder of them")
        jaw_options = [n for n, v in (("labels", labels), ("label_map", label_map),
                                      ("label_array", label_array), ("jaw", jaw)) if v is not None]
        if jaw_options and not is_jaw_scan(self.path, labels=labels):
            raise InputError(f"{self.spec}: {'=, '.join(jaw_options)}= apply to jaw scans (.vtp, or "
                             ".obj with labels JSON), not to single-tooth files or folders")
        if self.path.is_dir():
            if fdi is not None:
                raise InputError(f"{self.spec}: fdi={fdi} applies to a single file, not a folder "
                                 "(each file's name states its tooth)")
            skipped = []
            for f in sorted(self.path.iterdir()):
                if not f.is_file() or f.suffix.lower() not in MESH_EXTENSIONS:
                    continue
                number = fdi_from_filename(f)
                if number is None:
                    skipped.append(f)
                else:
                    self._files.setdefault(number, []).append(f)
            self.skipped = tuple(skipped)
            if not self._files:
                raise InputError(f"{self.spec}: no mesh file in the folder names its tooth; expected "
                                 f"files ({', '.join(MESH_EXTENSIONS)}) named like "
                                 "'..._FDI=26.obj' or 'tooth26.stl'")
            self.kind = "folder"
        elif is_jaw_scan(self.path, labels=labels):
            given = [n for n, v in (("fdi", fdi), ("up", up), ("anterior", anterior)) if v is not None]
            if given:
                raise InputError(f"{self.spec}: {'=, '.join(given)}= apply to single-tooth files; "
                                 "a jaw scan has its teeth labelled and its arch frame")
            self._scan = load_jaw_scan(self.path, labels=labels, label_map=label_map,
                                       label_array=label_array, units=units, jaw=jaw)
            self.kind = "jaw"
        else:
            number = fdi_from_filename(self.path) if fdi is None else _fdi.validate_fdi(fdi)
            if number is None:
                raise InputError(f"{self.spec}: the file name states no FDI number; pass fdi= "
                                 "(e.g. IOSSource(path, fdi=26)) or rename it like 'tooth26.stl'")
            check_path(self.path, MESH_EXTENSIONS, what="mesh file")
            self._files = {number: [self.path]}
            self.kind = "file"

    @classmethod
    def from_spec(cls, spec: str, **options: Any) -> "IOSSource":
        """The source for 'ios:PATH'.

        Raises
        ------
        InputError
            If `spec` does not start with 'ios:'.
        """
        if not isinstance(spec, str) or not spec.startswith("ios:") or len(spec) == 4:
            raise InputError(f"teeth source {spec!r}: expected 'ios:PATH' (a jaw scan, a "
                             "single-tooth mesh file or a folder of them)")
        return cls(spec[4:], **options)

    def available(self) -> tuple[int, ...]:
        """FDI numbers this source has, sorted."""
        if self._scan is not None:
            return self._scan.teeth
        return tuple(sorted(self._files))

    def n_individuals(self, fdi: int) -> int:
        """How many seeds tooth `fdi` has (0 when absent)."""
        fdi = _fdi.validate_fdi(fdi)
        if self._scan is not None:
            return int(fdi in self._scan.teeth)
        return len(self._files.get(fdi, ()))

    def sample(self, fdi: int, seed: int) -> Tooth:
        """Tooth `fdi`, individual `seed`, in its local frame.

        Raises
        ------
        InputError
            If `fdi` is not a tooth, not in this source, or `seed` is out of range.
        """
        fdi = _fdi.validate_fdi(fdi)
        if fdi not in self.available():
            raise InputError(f"{self.spec}: has no tooth {fdi}; it has "
                             f"{', '.join(map(str, self.available()))}")
        n = self.n_individuals(fdi)
        if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or not 0 <= seed < n:
            raise InputError(f"{self.spec}: seed {seed!r} for tooth {fdi} is out of range; it has "
                             f"{n} individual{'s' if n != 1 else ''} (seeds 0-{n - 1})")
        seed = int(seed)
        if self._scan is not None:
            if self._frame is None:
                self._frame = arch_frame(self._scan)
            tooth = extract_tooth(self._scan, fdi, frame=self._frame, **self._options)
            tooth.seed, tooth.source = seed, self.spec
            tooth.params["seed"] = seed
            return tooth
        return self._single(self._files[fdi][seed], fdi, seed)

    def _single(self, path: Path, fdi: int, seed: int) -> Tooth:
        mesh = load_mesh(path, units=self._units)
        scale = float(mesh.metadata["scale_to_mm"])
        n_faces_file = len(mesh.faces)
        mesh, n_dropped, n_faces_dropped = largest_component(mesh)
        capped, n_cap = False, 0
        if self._options["cap"] and not mesh.is_watertight:
            result = cap_boundaries(mesh)
            mesh, capped, n_cap = result.mesh, True, result.n_cap_faces
        origin = tooth_centroid(mesh)
        up, anterior, rotation = self._up, self._anterior, self._rotation
        if self._frame_name == "arch":
            up, anterior = ("-y" if _fdi.is_upper(fdi) else "+y"), "+z"
            rotation = _file_rotation(up, anterior)
        transform = np.eye(4)
        transform[:3, :3] = rotation
        transform[:3, 3] = -rotation @ origin
        mesh.apply_transform(transform)
        params = {
            "file": str(path), "fdi": fdi, "seed": seed, "kind": "single-tooth file",
            "units": self._units, "scale_to_mm": scale,
            "n_faces_file": n_faces_file, "n_faces": int(len(mesh.faces)),
            "n_components_dropped": n_dropped, "n_faces_dropped": n_faces_dropped,
            "capped": capped, "n_cap_faces": n_cap, "watertight": bool(mesh.is_watertight),
            "up": _jsonable(up), "anterior": _jsonable(anterior), "frame": self._frame_name,
            "T_local_from_file_mm": transform.tolist(),
        }
        return Tooth(mesh=mesh, fdi=fdi, seed=seed, source=self.spec, params=params)

    def __repr__(self) -> str:
        return f"IOSSource({str(self.path)!r}, kind={self.kind!r}, teeth={self.available()})"


def _jsonable(value: Any) -> Any:
    if value is None or isinstance(value, str):
        return value
    return np.asarray(value, dtype=np.float64).tolist()
