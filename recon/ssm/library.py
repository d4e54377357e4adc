"""SSM training libraries: homologous teeth of one FDI type from a folder of meshes or a teeth source.

Library specs
-------------
``PATH`` (a folder)
    Every STL/OBJ/PLY/OFF mesh in it, in the tooth local frame (+Z occlusal), mm. A two-digit FDI
    token in a file name (``26_anna.stl``) must match the requested tooth.
``procedural[:N]``
    N procedural individuals (seeds seed, seed+1, ...); each is its own marching-cubes mesh.
``ssm:PATH[:N]``
    N samples of the real sjtu-teeth SSM in PATH, each independently re-meshed (marching cubes of
    its signed distance on a grid with a random sub-voxel offset), so that the triangulation the SSM
    samples share is gone and correspondence really has to be found. Each member keeps its true
    coarse SSM vertices, so the correspondence error can be measured (`LibraryMember.ssm_vertices`).
``ios:FOLDER[?key=value&...]``
    Real intraoral scans: single-tooth files (STL/OBJ/PLY/OFF/VTP) in the scanner's frame, open at
    the gum line or closed, each naming its FDI number ('..._FDI=26.obj', 'tooth26.stl',
    '26_anna.stl'), and labelled jaw scans (a .vtp, or an .obj with its Teeth3DS .json), each
    contributing the requested tooth. Every member is brought into the tooth local frame by
    `synth.teeth.files.IOSSource`, the reader of the 'ios:' teeth source: a jaw tooth by
    `extract_tooth` (the jaw's arch frame, as ``toothbench teeth extract``), a single-tooth file
    with its largest piece kept, its cervical opening capped (`cap_boundaries`), the origin at its
    centroid and the axes the options give: ``frame=arch`` (files in the arch frame, as the
    sjtu-teeth crowns) or ``up=``/``anterior=`` (the file's occlusal and anterior directions, e.g.
    ``up=-z``), shared by every single-tooth file of the folder; ``units=`` (default 'auto') and
    ``cap=`` as in the teeth source. A file naming no tooth that is not a labelled jaw is skipped
    with a warning. With ``mirror_contralateral`` the contralateral tooth (16 for 26, 46 for 36:
    the same type on the other side) joins as its mirror image: X -> -X in the local frame (the
    arch's left-right axis, so buccal stays buccal and mesial stays mesial; the face order is
    reversed so the mirrored crown stays outward-wound). Off by default: a patient's left and
    right teeth are not independent individuals, so mirrored members add less shape variation
    than their count suggests. Each member is checked (`check_ios_member`): one tooth type,
    mm (largest crown extent within `CROWN_EXTENT_MM`), finite with a surface, outward-wound
    and closed (a member left open warns: the build keeps only its occlusal part, so it is still
    usable), the cervical cap below its centroid (+Z occlusal). Real scans are few, so an 'ios:'
    library needs `MIN_IOS_MEMBERS` members (a warning below `MIN_MEMBERS`).
"""

from __future__ import annotations

import re
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import trimesh

from synth.core import fdi as fdi_mod
from synth.core.errors import InputError
from synth.core.meshio import SURFACE_EXTENSIONS, load_mesh
from synth.core.remesh import remesh_marching_cubes
from synth.teeth.base import Tooth
from synth.teeth.files import IOSSource, fdi_from_filename
from synth.teeth.jaw import is_jaw_scan
from synth.teeth.procedural import SUPPORTED_TEETH, ProceduralSource
from synth.teeth.sources import ios_options
from synth.teeth.ssm import load_real_ssm, sample_shape

__all__ = ["Library", "LibraryMember", "LibraryWarning", "MIN_MEMBERS", "MIN_IOS_MEMBERS",
           "CROWN_EXTENT_MM", "load_library", "remesh_marching_cubes", "check_library",
           "check_ios_member", "contralateral", "mirror_x"]

MIN_MEMBERS = 5
#: The fewest members of an 'ios:' library: 3 give 2 modes, and a median residual (the build's
#: outlier report) that one bad member cannot move. Real scans of one tooth type are few (one
#: patient has one, two with its mirrored contralateral), so 3-4 build, with a warning.
MIN_IOS_MEMBERS = 3
#: Plausible largest AABB extent of a crown in the local frame, mm (third molars to lower incisors
#: are about 5-12 mm across and 6-11 mm high; a file in cm is a tenth, in m a thousandth of that).
CROWN_EXTENT_MM = (4.0, 20.0)
_MESH_EXT = {".stl", ".obj", ".ply", ".off"}
_FDI_TOKEN = re.compile(r"(?<!\d)([1-4][1-8])(?!\d)")
_UNITS_ADVICE = re.compile(r"looks like \w+ .*pass units='(\w+)'")


class LibraryWarning(UserWarning):
    """A library member was skipped or is usable but imperfect, or the library is small."""


@dataclass(eq=False)
class LibraryMember:
    """One homologous tooth.

    Attributes
    ----------
    name : str
        File name, or ``'<source>#<seed>'``.
    mesh : trimesh.Trimesh
        The crown in its local frame (+Z occlusal), mm.
    fdi : int
    seed : int or None
    ssm_vertices : (1500, 3) float64 or None
        For real-SSM members, the true SSM vertices in the frame of `mesh` (the truth of
        correspondence); None otherwise.
    info : dict
        For 'ios:' members: the file, the tooth it was read as, whether it was mirrored, capped
        and is watertight, its extent (mm), and the reader's `Tooth.params`.
    """

    name: str
    mesh: trimesh.Trimesh
    fdi: int
    seed: int | None = None
    ssm_vertices: np.ndarray | None = None
    info: dict[str, Any] = field(default_factory=dict)


@dataclass(eq=False)
class Library:
    """Homologous teeth of one type.

    Attributes
    ----------
    spec : str
    fdi : int
    members : list of LibraryMember
    truth : object or None
        The `synth.teeth.ssm.RealSSM` whose samples the members are (ssm: specs), else None.
    params : dict
        How the library was made (spec, n, seed, re-mesh pitch; for 'ios:' the members' files,
        mirroring and the warnings); stored in the SSM's provenance.
    min_members : int
        The fewest members an SSM of this library needs (`MIN_MEMBERS`, `MIN_IOS_MEMBERS`).
    warnings : list of str
        What loading warned about (also issued as `LibraryWarning`).
    """

    spec: str
    fdi: int
    members: list[LibraryMember]
    truth: Any = None
    params: dict[str, Any] = field(default_factory=dict)
    min_members: int = MIN_MEMBERS
    warnings: list[str] = field(default_factory=list)


def check_library(members: list[LibraryMember], *, fdi: int, spec: str,
                  min_members: int = MIN_MEMBERS) -> None:
    """Reject a library that cannot give an SSM: too few members, empty meshes, mixed types or units.

    Parameters
    ----------
    members : list of LibraryMember
    fdi : int, keyword-only
    spec : str, keyword-only
        The library spec, for messages.
    min_members : int, keyword-only
        The fewest members accepted.

    Raises
    ------
    InputError
        Naming the member at fault.
    """
    if len(members) < min_members:
        raise InputError(f"library {spec!r} has {len(members)} members of tooth {fdi}; expected at "
                         f"least {min_members} for an SSM; add teeth or raise N")
    diagonals = []
    for m in members:
        if m.fdi != fdi:
            raise InputError(f"library {spec!r}: member {m.name} is tooth {m.fdi}, expected {fdi}; "
                             "a library holds one tooth type: remove it or rename the file")
        if not isinstance(m.mesh, trimesh.Trimesh) or len(m.mesh.faces) == 0:
            raise InputError(f"library {spec!r}: member {m.name} has an empty mesh; expected a tooth "
                             "surface: remove or fix the file")
        if not np.isfinite(m.mesh.vertices).all() or float(m.mesh.area) <= 1e-9:
            raise InputError(f"library {spec!r}: member {m.name} is degenerate (non-finite vertices "
                             "or zero area); remove or fix the file")
        diagonals.append(float(np.linalg.norm(np.ptp(m.mesh.vertices, axis=0))))
    diag = np.array(diagonals)
    median = float(np.median(diag))
    for m, d in zip(members, diag):
        if not 0.5 <= d / median <= 2.0:
            raise InputError(f"library {spec!r}: member {m.name} is {d:.3g} across (AABB diagonal), "
                             f"the library's median is {median:.3g}: mixed units or tooth types; "
                             "expected every member in mm and of tooth "
                             f"{fdi}: convert or remove it")
    if not 2.0 <= median <= 40.0:
        raise InputError(f"library {spec!r}: the members are {median:.3g} across (median AABB "
                         "diagonal); expected a tooth crown in mm (about 5-15): convert the units")


def contralateral(fdi: int) -> int:
    """The same tooth type on the other side of the jaw (16 <-> 26, 36 <-> 46).

    Raises
    ------
    InputError
        If `fdi` is not a permanent tooth.
    """
    quadrant, position = divmod(fdi_mod.validate_fdi(fdi), 10)
    return {1: 2, 2: 1, 3: 4, 4: 3}[quadrant] * 10 + position


def mirror_x(mesh: trimesh.Trimesh) -> trimesh.Trimesh:
    """The mirror image of a crown in its local frame across the plane X = 0, outward-wound.

    X is the arch's left-right axis (`synth.core.fdi`), so a right tooth becomes the left tooth of
    the same type: buccal (+-X) changes sign as `buccal_sign` does between the sides, mesial (+Y
    for posterior teeth) and occlusal (+Z) stay. A reflection turns every face inside out, so the
    face order is reversed too.

    Parameters
    ----------
    mesh : trimesh.Trimesh
        Local frame, mm.

    Returns
    -------
    trimesh.Trimesh
        A new mesh; a centroid on X = 0 stays there.
    """
    vertices = np.asarray(mesh.vertices, dtype=np.float64) * np.array([-1.0, 1.0, 1.0])
    return trimesh.Trimesh(vertices, np.asarray(mesh.faces)[:, ::-1], process=False)


def _unit_hint(extent: float) -> str:
    lo, hi = CROWN_EXTENT_MM
    for units, factor in (("m", 1000.0), ("cm", 10.0), ("um", 1e-3)):
        if lo <= extent * factor <= hi:
            name = {"m": "metres", "cm": "centimetres", "um": "micrometres"}[units]
            return (f"it looks like {name}: add '?units={units}' to the spec "
                    f"(ios:FOLDER?units={units}) or convert the file to mm")
    return "expected one crown in mm: convert the file, or remove it if it is not a single tooth"


def check_ios_member(member: LibraryMember, *, spec: str, cap_faces: int = 0) -> list[str]:
    """Check one IOS member in its local frame: a surface, mm, outward-wound, closed, +Z occlusal.

    Parameters
    ----------
    member : LibraryMember
        Its mesh in the tooth local frame, mm.
    spec : str, keyword-only
        The library spec, for messages.
    cap_faces : int, keyword-only
        How many of the mesh's last faces cap its cervical opening (0: it had none).

    Returns
    -------
    list of str
        Warnings that do not stop the build (an open member).

    Raises
    ------
    InputError
        Naming the member's file: too few faces, non-finite vertices or no area, a largest extent
        outside `CROWN_EXTENT_MM` (with the units it looks like), an inside-out closed mesh, or a
        cervical cap above the centroid (the occlusal direction is not +Z).
    """
    mesh, name = member.mesh, member.name
    where = f"library {spec!r}: member {name}"
    if len(mesh.faces) < 4 or not np.isfinite(mesh.vertices).all() or float(mesh.area) <= 1e-9:
        raise InputError(f"{where} is degenerate ({len(mesh.faces)} faces, area "
                         f"{float(mesh.area) if np.isfinite(mesh.vertices).all() else float('nan'):.3g}"
                         "); expected a tooth surface: fix or remove the file")
    extent = float(np.ptp(mesh.vertices, axis=0).max())
    lo, hi = CROWN_EXTENT_MM
    if not lo <= extent <= hi:
        raise InputError(f"{where} is {extent:.4g} across (largest extent in file units taken as "
                         f"mm); expected a crown {lo:g}-{hi:g} mm across: {_unit_hint(extent)}")
    notes = []
    if mesh.is_watertight:
        if float(mesh.volume) <= 0:
            raise InputError(f"{where} is closed but inside out (volume {float(mesh.volume):.3g} "
                             "mm^3); expected outward-facing triangles: flip its faces")
    else:
        open_edges = len(trimesh.grouping.group_rows(mesh.edges_sorted, require_count=1))
        notes.append(f"{where} is not closed after capping ({open_edges} open edges, "
                     "cap=false in the spec leaves it open); used as it is: the build keeps "
                     "only its occlusal part, but its origin is the surface centroid, not the "
                     "volume's")
    if cap_faces > 0:
        cap_z = float(mesh.triangles[-cap_faces:, :, 2].mean())
        if cap_z >= 0:
            raise InputError(f"{where}: its cervical opening is above its centroid (cap at z = "
                             f"{cap_z:.2f} mm), so +Z is not occlusal in the frame given; expected "
                             "the crown's occlusal side up: add the file's occlusal direction to "
                             "the spec (ios:FOLDER?up=-z, or ?frame=arch for arch-frame files)")
    return notes


def _load_ios(spec: str, rest: str, *, fdi: int, mirror: bool, n: int | None, tick
              ) -> tuple[list[LibraryMember], dict[str, Any], list[str]]:
    """The members of 'ios:FOLDER[?options]' (see the module docstring), their record, warnings."""
    text, options = ios_options(rest, spec=spec)
    folder = Path(text).expanduser()
    if not text or not folder.is_dir():
        raise InputError(f"library spec {spec!r}: {folder} is not a folder; expected "
                         "'ios:FOLDER' with single-tooth IOS files or labelled jaw scans")
    jaw_options = {k: v for k, v in options.items() if k in ("units", "cap")}
    other = contralateral(fdi)
    wanted = (fdi, other) if mirror else (fdi,)
    members: list[LibraryMember] = []
    notes: list[str] = []
    record: list[dict[str, Any]] = []

    def add(tooth: Tooth, path: Path, name: str, source_fdi: int) -> None:
        mirrored = source_fdi != fdi
        mesh = mirror_x(tooth.mesh) if mirrored else tooth.mesh
        if mirrored:
            name = f"{name} (mirrored {source_fdi})"
        info = {"file": str(path), "read_as": source_fdi, "mirrored": mirrored,
                "capped": bool(tooth.params.get("capped")) and tooth.params.get("n_cap_faces", 0) > 0,
                "watertight": bool(mesh.is_watertight),
                "extent_mm": [round(float(e), 3) for e in np.ptp(mesh.vertices, axis=0)],
                "reader": tooth.params}
        member = LibraryMember(name, mesh, fdi, None, info=info)
        notes.extend(check_ios_member(member, spec=spec,
                                      cap_faces=int(tooth.params.get("n_cap_faces", 0))))
        members.append(member)
        record.append({k: v for k, v in info.items() if k != "reader"} | {"name": name})
        tick()

    files = sorted(p for p in folder.iterdir()
                   if p.is_file() and p.suffix.lower() in SURFACE_EXTENSIONS)
    for path in files:
        where = f"library {spec!r}: member {path.name}"
        try:
            if is_jaw_scan(path):
                source = IOSSource(path, neighbours=False, gingiva=False, **jaw_options)
                present = [t for t in wanted if t in source.available()]
                if not present:
                    hint = (f" or {other} (with mirroring)" if mirror else
                            f"; its tooth {other} joins mirrored with --mirror-contralateral"
                            if other in source.available() else "")
                    raise InputError(f"{where} is a jaw scan without tooth {fdi}{hint}; it has "
                                     f"{', '.join(map(str, source.available())) or 'no teeth'}: "
                                     "remove it from the folder")
                for t in present:
                    add(source.sample(t, 0), path, f"{path.name}#{t}", t)
                continue
            number = fdi_from_filename(path)
            if number is None:
                tokens = {int(t) for t in _FDI_TOKEN.findall(path.stem)}
                number = tokens.pop() if len(tokens) == 1 else None
            if number is None:
                note = (f"{where} skipped: its name states no FDI number and it is not a labelled "
                        "jaw scan; name it like 'tooth26.stl' (or give an .obj its Teeth3DS .json)")
                notes.append(note)
                continue
            if number not in wanted:
                hint = ("; it joins mirrored with --mirror-contralateral"
                        if number == other else "")
                raise InputError(f"{where} is tooth {number}, expected {fdi}{hint}; a library "
                                 "holds one tooth type: remove it from the folder or rename it")
            add(IOSSource(path, fdi=number, neighbours=False, gingiva=False, **options)
                .sample(number, 0), path, path.name, number)
        except InputError as error:
            text = str(error)
            units = _UNITS_ADVICE.search(text)
            if units:
                text += f"; in a library spec: 'ios:FOLDER?units={units.group(1)}'"
            raise InputError(text if text.startswith(where) else f"{where}: {text}") from None
        except (ValueError, IndexError, KeyError, OSError) as error:
            raise InputError(f"{where} could not be read ({type(error).__name__}: {error}); "
                             "expected a mesh file trimesh can read: fix or remove it") from None
    if n:
        members, record = members[:n], record[:n]
    params = {"folder": str(folder), "options": {k: str(v) for k, v in options.items()},
              "mirror_contralateral": bool(mirror), "members": record}
    return members, params, notes


def _count(text: str, spec: str) -> int:
    if not text.isdigit() or int(text) < 1:
        raise InputError(f"library spec {spec!r}: member count {text!r}; expected a positive integer")
    return int(text)


def load_library(spec: str, *, fdi: int, n: int | None = None, seed: int = 0,
                 pitch_mm: float = 0.15, mirror_contralateral: bool = False,
                 progress=None) -> Library:
    """Read or generate a library (see the module docstring for the specs).

    Parameters
    ----------
    spec : str
        A folder, ``procedural[:N]``, ``ssm:PATH[:N]`` or ``ios:FOLDER[?key=value&...]``.
    fdi : int, keyword-only
        The tooth type.
    n : int, keyword-only
        Members for a source spec (overrides ``:N``; default 50); for a folder, the first n files.
    seed : int, keyword-only
        First seed of a source spec; also seeds the re-mesh offsets.
    pitch_mm : float, keyword-only
        Marching-cubes pitch of the real-SSM re-mesh.
    mirror_contralateral : bool, keyword-only
        For 'ios:': include the contralateral tooth (16 for 26), mirrored (`mirror_x`).
    progress : callable, optional
        Called once per member loaded.

    Returns
    -------
    Library

    Raises
    ------
    InputError
        For an unknown spec, a missing path, a tooth the source lacks, a member `check_ios_member`
        refuses or of another tooth type (named by its file), or a library `check_library` rejects.

    Warns
    -----
    LibraryWarning
        For 'ios:': a file skipped (no tooth named, not a labelled jaw), a member left open, or
        fewer than `MIN_MEMBERS` members.
    """
    fdi = fdi_mod.validate_fdi(fdi)
    tick = progress or (lambda: None)
    members: list[LibraryMember] = []
    truth = None
    kind, _, rest = spec.partition(":")
    params: dict[str, Any] = {"spec": spec, "seed": int(seed)}
    notes: list[str] = []
    minimum = MIN_MEMBERS
    if mirror_contralateral and kind != "ios":
        raise InputError(f"library spec {spec!r}: mirroring the contralateral tooth applies to "
                         "'ios:FOLDER' libraries (real scans); the other specs have every member "
                         "of the requested tooth already")
    if kind == "ios":
        members, ios_params, notes = _load_ios(spec, rest, fdi=fdi, mirror=mirror_contralateral,
                                               n=n, tick=tick)
        params.update(ios_params)
        minimum = MIN_IOS_MEMBERS
        if MIN_IOS_MEMBERS <= len(members) < MIN_MEMBERS:
            notes.append(f"library {spec!r} has only {len(members)} members of tooth {fdi} "
                         f"(fewer than {MIN_MEMBERS}): the SSM's {len(members) - 1} modes describe "
                         "these individuals, not a population; add scans"
                         f"{'' if mirror_contralateral else ' (or --mirror-contralateral)'} "
                         "before relying on it")
    elif kind == "procedural":
        count = n or (_count(rest, spec) if rest else 50)
        if fdi not in SUPPORTED_TEETH:
            raise InputError(f"library {spec!r}: the procedural source has no tooth {fdi}; expected "
                             f"one of {sorted(SUPPORTED_TEETH)}")
        src = ProceduralSource()
        for s in range(seed, seed + count):
            members.append(LibraryMember(f"procedural#{s}", src.sample(fdi, s).mesh, fdi, s))
            tick()
    elif kind == "ssm":
        path, _, tail = rest.rpartition(":")
        if not tail.isdigit():
            path, tail = rest, ""
        if not path:
            raise InputError(f"library spec {spec!r} needs a folder: 'ssm:PATH[:N]'")
        count = n or (_count(tail, spec) if tail else 50)
        real = load_real_ssm(Path(path).expanduser(), fdi, subdivisions=2)
        truth = real
        params["pitch_mm"] = pitch_mm
        for s in range(seed, seed + count):
            rng = np.random.default_rng([int(s), fdi])
            _, coarse = sample_shape(real, rng=rng)
            fine = trimesh.Trimesh(real.refine @ coarse, real.fine_faces, process=False)
            centre = np.asarray(fine.center_mass)
            fine.apply_translation(-centre)
            mesh = remesh_marching_cubes(fine, pitch_mm=pitch_mm, rng=rng)
            members.append(LibraryMember(f"ssm#{s}", mesh, fdi, s, ssm_vertices=coarse - centre))
            tick()
    else:
        folder = Path(spec).expanduser()
        if not folder.is_dir():
            raise InputError(f"library spec {spec!r} is neither a folder nor 'procedural[:N]' / "
                             "'ssm:PATH[:N]' / 'ios:FOLDER'")
        files = sorted(p for p in folder.iterdir() if p.suffix.lower() in _MESH_EXT)
        if n:
            files = files[:n]
        for p in files:
            tokens = {int(t) for t in _FDI_TOKEN.findall(p.stem)}
            member_fdi = tokens.pop() if len(tokens) == 1 else fdi
            if len(tokens) > 0:
                raise InputError(f"library {spec!r}: file {p.name} names several FDI numbers; "
                                 "expected one tooth type per file name")
            try:
                mesh = load_mesh(p, units="mm")
            except InputError as error:
                raise InputError(f"library {spec!r}: member {p.name}: {error}") from None
            members.append(LibraryMember(p.name, mesh, member_fdi, None))
            tick()
    params["n"] = len(members)
    check_library(members, fdi=fdi, spec=spec, min_members=minimum)
    if notes:
        params["warnings"] = list(notes)
    for note in notes:
        warnings.warn(note, LibraryWarning, stacklevel=2)
    return Library(spec=spec, fdi=fdi, members=members, truth=truth, params=params,
                   min_members=minimum, warnings=notes)
