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
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import trimesh

from synth.core import fdi as fdi_mod
from synth.core.errors import InputError
from synth.core.meshio import load_mesh
from synth.core.surface import Surface
from synth.teeth.procedural import SUPPORTED_TEETH, ProceduralSource
from synth.teeth.ssm import load_real_ssm, sample_shape

__all__ = ["Library", "LibraryMember", "MIN_MEMBERS", "load_library", "remesh_marching_cubes",
           "check_library"]

MIN_MEMBERS = 5
_MESH_EXT = {".stl", ".obj", ".ply", ".off"}
_FDI_TOKEN = re.compile(r"(?<!\d)([1-4][1-8])(?!\d)")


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
    """

    name: str
    mesh: trimesh.Trimesh
    fdi: int
    seed: int | None = None
    ssm_vertices: np.ndarray | None = None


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
        How the library was made (spec, n, seed, re-mesh pitch).
    """

    spec: str
    fdi: int
    members: list[LibraryMember]
    truth: Any = None
    params: dict[str, Any] = field(default_factory=dict)


def remesh_marching_cubes(mesh: trimesh.Trimesh, *, pitch_mm: float = 0.15,
                          rng: np.random.Generator) -> trimesh.Trimesh:
    """An independent triangulation of a closed mesh: marching cubes of its signed distance.

    Parameters
    ----------
    mesh : trimesh.Trimesh
        Watertight surface, mm.
    pitch_mm : float, keyword-only
        Grid spacing.
    rng : numpy.random.Generator, keyword-only
        Draws the grid's sub-voxel offset.

    Returns
    -------
    trimesh.Trimesh
        Outward-wound, vertices on the zero level set (up to marching-cubes interpolation).
    """
    from skimage.measure import marching_cubes

    lo = mesh.bounds[0] - 3 * pitch_mm + rng.uniform(0, pitch_mm, 3)
    shape = np.ceil((mesh.bounds[1] + 3 * pitch_mm - lo) / pitch_mm).astype(int)
    axes = [lo[k] + pitch_mm * np.arange(shape[k]) for k in range(3)]
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
    sdf = _narrow_band_sdf(Surface(mesh.vertices, mesh.faces), grid, shape, pitch_mm)
    verts, faces, _, _ = marching_cubes(sdf, level=0.0, spacing=(pitch_mm,) * 3)
    # skimage winds faces with normals towards increasing values (outward for a signed distance)
    out = trimesh.Trimesh(verts + lo, faces[:, ::-1], process=True)
    if out.volume < 0:
        out.invert()
    return out


def _narrow_band_sdf(surface: Surface, grid: np.ndarray, shape: np.ndarray, pitch_mm: float
                     ) -> np.ndarray:
    """The signed distance on a grid where marching cubes reads it, its sign elsewhere.

    Marching cubes interpolates only along the edges of cells whose corners differ in sign, and
    every corner of such a cell has a point of the other sign in its 3x3x3 neighbourhood. So the
    exact distance is needed only there; the other points get +-2 pitch by the sign (the same ray
    parity `Surface.signed_distance` signs with), and the mesh is the one of the full field, at a
    fraction of the cost (the distance query dominates: most of the grid is far from the surface).
    """
    from scipy import ndimage

    inside = surface.inside(grid).reshape(tuple(shape))
    cube = np.ones((3, 3, 3), bool)
    band = ndimage.binary_dilation(inside, cube) & ndimage.binary_dilation(~inside, cube)
    sdf = np.where(inside, -2.0 * pitch_mm, 2.0 * pitch_mm)
    flat = band.ravel()
    sdf.ravel()[flat] = surface.signed_distance(grid[flat])
    return sdf


def check_library(members: list[LibraryMember], *, fdi: int, spec: str) -> None:
    """Reject a library that cannot give an SSM: too few members, empty meshes, mixed types or units.

    Raises
    ------
    InputError
        Naming the member at fault.
    """
    if len(members) < MIN_MEMBERS:
        raise InputError(f"library {spec!r} has {len(members)} members of tooth {fdi}; expected at "
                         f"least {MIN_MEMBERS} for an SSM; add teeth or raise N")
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


def _count(text: str, spec: str) -> int:
    if not text.isdigit() or int(text) < 1:
        raise InputError(f"library spec {spec!r}: member count {text!r}; expected a positive integer")
    return int(text)


def load_library(spec: str, *, fdi: int, n: int | None = None, seed: int = 0,
                 pitch_mm: float = 0.15, progress=None) -> Library:
    """Read or generate a library (see the module docstring for the specs).

    Parameters
    ----------
    spec : str
        A folder, ``procedural[:N]`` or ``ssm:PATH[:N]``.
    fdi : int, keyword-only
        The tooth type.
    n : int, keyword-only
        Members for a source spec (overrides ``:N``; default 50); for a folder, the first n files.
    seed : int, keyword-only
        First seed of a source spec; also seeds the re-mesh offsets.
    pitch_mm : float, keyword-only
        Marching-cubes pitch of the real-SSM re-mesh.
    progress : callable, optional
        Called once per member loaded.

    Returns
    -------
    Library

    Raises
    ------
    InputError
        For an unknown spec, a missing path, a tooth the source lacks, or a library `check_library`
        rejects.
    """
    fdi = fdi_mod.validate_fdi(fdi)
    tick = progress or (lambda: None)
    members: list[LibraryMember] = []
    truth = None
    kind, _, rest = spec.partition(":")
    params: dict[str, Any] = {"spec": spec, "seed": int(seed)}
    if kind == "procedural":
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
                             "'ssm:PATH[:N]'")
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
    check_library(members, fdi=fdi, spec=spec)
    return Library(spec=spec, fdi=fdi, members=members, truth=truth, params=params)
