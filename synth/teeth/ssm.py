"""Real-population tooth SSM: loading the sjtu-teeth model and sampling crowns from it (fitting it to a
mesh: `recon.ssm.fit`).

The model (`../shared/data/sjtu-teeth/ssm`, see its SOURCE.md) holds, per FDI tooth, a mean shape of
1500 corresponding surface points and 100 PCA modes. Its arch frame is x = the patient's left,
y = the patient's up, z = anterior, with the upper teeth's occlusal faces towards -y and the lower
teeth's towards +y. It is mapped to our tooth local frame (`synth.core.fdi`: +Z occlusal, +Y anterior,
+X = Y x Z) by the proper rotations

    upper teeth: (X, Y, Z) = ( x, z, -y)
    lower teeth: (X, Y, Z) = (-x, z,  y)

and then moved so that the origin is the centroid of the enclosed volume.

The 1500 points carry no faces. One triangulation of the mean, whose vertices are the 1500 points, is
computed once per process and shared by every sample (the points correspond across samples, so the
same faces serve all of them): the mean crowns are star-shaped about their centroid, so the convex hull
of the points projected radially onto a unit sphere triangulates them; every face is checked to keep
its orientation under that projection (no fold-overs), which makes the surface closed, manifold and
outward-wound. (The folder's `Mu_normals.npy` is not used: measured, 41-53 % of those normals point
inwards, so they carry no orientation.) Render-quality meshes come from a fixed sparse Loop-subdivision matrix
(`RealSSM.refine`): a sample's fine vertices are ``S @ coarse_vertices``.

The crowns in ``sjtu-teeth/crowns/patient0`` fit this SSM's mean to 0.1-0.17 mm RMS with the mean shape
alone, so they are probably members of its training set: scores against them are optimistic, and
procedural or other crowns are the unseen test teeth.
"""

from __future__ import annotations

import functools
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import scipy.sparse as sp
import trimesh
from scipy.spatial import ConvexHull

from synth.core import fdi as fdi_mod
from synth.core.errors import InputError
from synth.core.remesh import remesh_marching_cubes
from synth.teeth.base import Tooth

__all__ = [
    "SSM_TEETH",
    "RealSSM",
    "SSMSource",
    "available_teeth",
    "load_real_ssm",
    "sample_shape",
]

#: Teeth of the sjtu-teeth model, in the order of `Mu_normals.npy` (no third molars).
SSM_TEETH: tuple[int, ...] = tuple(q * 10 + p for q in (1, 2, 3, 4) for p in range(1, 8))

_N_POINTS = 1500
_UPPER_FROM_SJTU = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])
_LOWER_FROM_SJTU = np.array([[-1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, 1.0, 0.0]])


def _local_from_sjtu(fdi: int) -> np.ndarray:
    """(3, 3) rotation taking sjtu arch-frame vectors to our local-frame axes."""
    return _UPPER_FROM_SJTU if fdi_mod.is_upper(fdi) else _LOWER_FROM_SJTU


# --------------------------------------------------------------------------------------------------
# The model
# --------------------------------------------------------------------------------------------------

@dataclass(frozen=True, eq=False)
class RealSSM:
    """The real-population SSM of one tooth, in the tooth's local frame.

    Attributes
    ----------
    fdi : int
        FDI number.
    mean : (n, 3) float64
        Mean shape, local frame (origin at the centroid of its enclosed volume), mm. n = 1500.
    modes : (3n, k) float64
        Orthonormal PCA modes as columns, rows flattened x0, y0, z0, x1, ... in the local frame.
    variances : (k,) float64
        Variance of each mode's coefficient, mm^2 (the coefficient's standard deviation is
        ``sqrt(variances)``; a unit mode moves the points by ``1/sqrt(n)`` mm RMS per mm of
        coefficient).
    faces : (f, 3) int64
        The one triangulation of the mean shared by every sample, outward-wound, closed, manifold.
    refine : scipy.sparse.csr_matrix, (n_fine, n)
        Fixed Loop-subdivision operator: a sample's render-quality vertices are ``refine @ vertices``.
    fine_faces : (f_fine, 3) int64
        Faces of the refined mesh.
    path : pathlib.Path
        The folder the model was read from.
    subdivisions : int
        Loop-subdivision levels in `refine`.
    """

    fdi: int
    mean: np.ndarray
    modes: np.ndarray
    variances: np.ndarray
    faces: np.ndarray
    refine: sp.csr_matrix
    fine_faces: np.ndarray
    path: Path
    subdivisions: int

    @property
    def n_points(self) -> int:
        return int(self.mean.shape[0])

    @property
    def n_modes(self) -> int:
        return int(self.modes.shape[1])

    @property
    def sigma(self) -> np.ndarray:
        """(k,) float64 standard deviation of each mode's coefficient, mm."""
        return np.sqrt(self.variances)

    def shape(self, coefficients: np.ndarray) -> np.ndarray:
        """(n, 3) float64 vertices ``mean + modes[:, :len(b)] @ b`` (not recentred)."""
        b = np.asarray(coefficients, dtype=np.float64)
        return self.mean + (self.modes[:, : b.shape[0]] @ b).reshape(-1, 3)

    def mesh(self, vertices: np.ndarray | None = None, *, refined: bool = False) -> trimesh.Trimesh:
        """The mesh of `vertices` ((n, 3), default the mean) with the shared faces.

        With ``refined=True`` the Loop-subdivided render-quality mesh.
        """
        v = self.mean if vertices is None else np.asarray(vertices, dtype=np.float64)
        if refined:
            return trimesh.Trimesh(self.refine @ v, self.fine_faces, process=False)
        return trimesh.Trimesh(v, self.faces, process=False)


def _volume_centroid(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(3,) centroid of the volume a closed outward-wound mesh encloses."""
    a, b, c = (vertices[faces[:, i]] for i in range(3))
    vol6 = np.einsum("ij,ij->i", a, np.cross(b, c))
    return (vol6[:, None] * (a + b + c)).sum(0) / (4.0 * vol6.sum())


def _star_triangulation(points: np.ndarray, *, source: str) -> np.ndarray:
    """Faces triangulating `points` (a star-shaped closed surface sample) by radial projection.

    Raises
    ------
    InputError
        If the points are not star-shaped about their mean so that the projected hull folds over.
    """
    centre = points.mean(0)
    d = points - centre
    r = np.linalg.norm(d, axis=1)
    if np.any(r < 1e-9):
        raise InputError(f"{source}: a point coincides with the points' mean; expected a closed crown "
                         "surface sample")
    faces = ConvexHull(d / r[:, None]).simplices.astype(np.int64)
    # signed volume of the tetrahedron (centre, face): orient every face outward, then require that
    # the real triangles agree with their spherical images (no fold-over anywhere)
    vol = np.einsum("ij,ij->i", d[faces[:, 0]], np.cross(d[faces[:, 1]], d[faces[:, 2]]))
    faces[vol < 0] = faces[vol < 0][:, ::-1]
    u = d / r[:, None]
    vol_sphere = np.einsum("ij,ij->i", u[faces[:, 0]], np.cross(u[faces[:, 1]], u[faces[:, 2]]))
    if len(faces) != 2 * len(points) - 4 or np.any(vol_sphere <= 0):
        raise InputError(f"{source}: the mean shape is not star-shaped about its centroid, so the "
                         "radial triangulation folds over; expected an sjtu-teeth mean crown")
    return faces


def _loop_matrix(faces: np.ndarray, n_vertices: int) -> tuple[sp.csr_matrix, np.ndarray]:
    """One Loop subdivision of a closed manifold mesh as a sparse matrix and the new faces.

    The vertex order and faces match `trimesh.remesh.subdivide_loop` (even vertices first, then one
    odd vertex per unique edge), with Loop's original weights.
    """
    edges = faces[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2)
    edges_sorted = np.sort(edges, axis=1)
    unique, inverse = np.unique(edges_sorted, axis=0, return_inverse=True)
    inverse = inverse.reshape(-1)
    n_edges = len(unique)
    # the vertex opposite each directed edge in its face
    opposite = faces[:, [2, 0, 1]].reshape(-1)
    rows, cols, vals = [], [], []
    # odd vertices: 3/8 on the edge ends, 1/8 on the two opposite vertices
    e_ids = np.arange(n_edges)
    rows += [n_vertices + e_ids, n_vertices + e_ids]
    cols += [unique[:, 0], unique[:, 1]]
    vals += [np.full(n_edges, 0.375), np.full(n_edges, 0.375)]
    rows.append(n_vertices + inverse)
    cols.append(opposite)
    vals.append(np.full(len(inverse), 0.125))
    # even vertices: (1 - k beta) v + beta * sum(neighbours)
    k = np.bincount(unique.reshape(-1), minlength=n_vertices).astype(np.float64)
    beta = (40.0 - (2.0 * np.cos(2.0 * np.pi / k) + 3.0) ** 2) / (64.0 * k)
    rows += [np.arange(n_vertices), unique[:, 0], unique[:, 1]]
    cols += [np.arange(n_vertices), unique[:, 1], unique[:, 0]]
    vals += [1.0 - k * beta, beta[unique[:, 0]], beta[unique[:, 1]]]
    matrix = sp.csr_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
                           shape=(n_vertices + n_edges, n_vertices))
    odd = inverse.reshape(-1, 3) + n_vertices
    new_faces = np.column_stack([faces[:, 0], odd[:, 0], odd[:, 2],
                                 odd[:, 0], faces[:, 1], odd[:, 1],
                                 odd[:, 2], odd[:, 1], faces[:, 2],
                                 odd[:, 0], odd[:, 1], odd[:, 2]]).reshape(-1, 3)
    return matrix, new_faces


def _refinement(faces: np.ndarray, n_vertices: int, levels: int) -> tuple[sp.csr_matrix, np.ndarray]:
    matrix = sp.identity(n_vertices, format="csr")
    for _ in range(levels):
        step, faces = _loop_matrix(faces, matrix.shape[0])
        matrix = (step @ matrix).tocsr()
    return matrix, faces


def _ssm_files(folder: Path, fdi: int) -> dict[str, Path]:
    return {"mean": folder / f"meanAlignedPG_{fdi}.npy",
            "modes": folder / f"eigVec_{fdi}.npy",
            "variances": folder / f"eigVal_{fdi}.npy"}


def available_teeth(folder: str | os.PathLike) -> tuple[int, ...]:
    """FDI numbers whose three files (mean, modes, variances) are all present in `folder`."""
    folder = Path(folder)
    if not folder.is_dir():
        return ()
    return tuple(f for f in SSM_TEETH if all(p.is_file() for p in _ssm_files(folder, f).values()))


def _load_array(path: Path, shape: tuple[int | None, ...], what: str) -> np.ndarray:
    try:
        array = np.load(path, allow_pickle=False)
    except (OSError, ValueError) as exc:
        raise InputError(f"{path}: cannot read it as a .npy array ({exc}); expected the {what} of the "
                         "sjtu-teeth SSM; restore the file from the data release") from None
    if array.ndim != len(shape) or any(want is not None and got != want
                                       for got, want in zip(array.shape, shape)) or 0 in array.shape:
        shape = tuple("k" if want is None else want for want in shape)
        raise InputError(f"{path} has shape {array.shape}, expected {shape} ({what}); is this the "
                         "sjtu-teeth SSM folder?")
    if not np.all(np.isfinite(array)):
        raise InputError(f"{path} holds {int(np.sum(~np.isfinite(array)))} NaN/inf values; expected "
                         f"finite {what}; restore the file from the data release")
    return array.astype(np.float64)


@functools.lru_cache(maxsize=64)
def _load_cached(folder: str, fdi: int, subdivisions: int) -> RealSSM:
    path = Path(folder)
    files = _ssm_files(path, fdi)
    mean = _load_array(files["mean"], (_N_POINTS, 3), "mean shape (points, xyz)")
    modes = _load_array(files["modes"], (3 * _N_POINTS, None), "PCA modes (3 x points, modes)")
    variances = _load_array(files["variances"], (modes.shape[1],), "PCA variances, mm^2")
    if np.any(variances < 0):
        raise InputError(f"{files['variances']} has negative variances; expected PCA variances >= 0")
    rot = _local_from_sjtu(fdi)
    mean = mean @ rot.T
    k = modes.shape[1]
    modes = np.einsum("ij,njk->nik", rot, modes.reshape(_N_POINTS, 3, k)).reshape(3 * _N_POINTS, k)
    faces = _star_triangulation(mean, source=str(files["mean"]))
    mean = mean - _volume_centroid(mean, faces)
    refine, fine_faces = _refinement(faces, _N_POINTS, subdivisions)
    for a in (mean, modes, variances, faces, fine_faces):
        a.setflags(write=False)
    return RealSSM(fdi=fdi, mean=mean, modes=modes, variances=variances, faces=faces, refine=refine,
                   fine_faces=fine_faces, path=path, subdivisions=subdivisions)


def load_real_ssm(folder: str | os.PathLike, fdi: int, *, subdivisions: int = 2) -> RealSSM:
    """Read the sjtu-teeth SSM of tooth `fdi` from `folder`, in the tooth's local frame.

    Parameters
    ----------
    folder : str or path
        The SSM folder (``.../sjtu-teeth/ssm``) holding ``meanAlignedPG_<FDI>.npy`` (1500, 3),
        ``eigVec_<FDI>.npy`` (4500, k) and ``eigVal_<FDI>.npy`` (k,).
    fdi : int
        FDI number (11-17, 21-27, 31-37, 41-47).
    subdivisions : int, keyword-only
        Loop-subdivision levels of the render-quality mesh (0-3; 2 gives ~24k vertices).

    Returns
    -------
    RealSSM
        Cached per (folder, fdi, subdivisions): calling again is free and returns the same object,
        whose arrays are read-only.

    Raises
    ------
    InputError
        If the folder or one of the tooth's files is missing, `fdi` is not in the folder, an array
        has the wrong shape or non-finite values, or `subdivisions` is out of range.
    """
    folder = Path(folder).expanduser()
    fdi = fdi_mod.validate_fdi(fdi)
    if isinstance(subdivisions, bool) or not isinstance(subdivisions, (int, np.integer)) \
            or not 0 <= subdivisions <= 3:
        raise InputError(f"subdivisions={subdivisions!r}; expected an integer 0-3 (levels of Loop "
                         "subdivision of the render mesh)")
    if not folder.is_dir():
        raise InputError(f"SSM folder {folder} does not exist; expected the sjtu-teeth SSM folder "
                         "(e.g. ../shared/data/sjtu-teeth/ssm)")
    files = _ssm_files(folder, fdi)
    missing = [p.name for p in files.values() if not p.is_file()]
    if missing:
        have = available_teeth(folder)
        if len(missing) == 3:
            raise InputError(f"tooth {fdi} is not in the SSM folder {folder} (no {', '.join(missing)}); "
                             f"available: {list(have) if have else 'none'}")
        raise InputError(f"SSM folder {folder} lacks {', '.join(missing)} for tooth {fdi}; expected "
                         "meanAlignedPG_, eigVec_ and eigVal_ files for every tooth; restore them from "
                         "the data release")
    return _load_cached(str(folder.resolve()), fdi, int(subdivisions))


# --------------------------------------------------------------------------------------------------
# Sampling
# --------------------------------------------------------------------------------------------------

def _rng(rng: np.random.Generator | None, seed: int | None) -> np.random.Generator:
    if rng is not None and seed is not None:
        raise InputError("pass either rng or seed, not both")
    if rng is not None:
        if not isinstance(rng, np.random.Generator):
            raise InputError(f"rng is {type(rng).__name__}; expected a numpy.random.Generator "
                             "(np.random.default_rng(seed))")
        return rng
    if seed is None:
        raise InputError("pass rng= (a numpy.random.Generator) or seed= (an int) so the result can be "
                         "reproduced")
    return np.random.default_rng(seed)


def _check_modes(ssm: RealSSM, n_modes: int | None, *, low: int = 1) -> int:
    if n_modes is None:
        return ssm.n_modes
    if isinstance(n_modes, bool) or not isinstance(n_modes, (int, np.integer)) \
            or not low <= n_modes <= ssm.n_modes:
        raise InputError(f"n_modes={n_modes!r}; expected an integer {low}-{ssm.n_modes} (the modes "
                         f"the SSM of tooth {ssm.fdi} has)")
    return int(n_modes)


def _check_sigma(value: float, name: str) -> float:
    if not np.isfinite(value) or value <= 0:
        raise InputError(f"{name}={value!r}; expected a positive number of standard deviations "
                         "(e.g. 3.0)")
    return float(value)


def sample_shape(ssm: RealSSM, *, rng: np.random.Generator | None = None, seed: int | None = None,
                 n_modes: int | None = None, truncate_sigma: float = 3.0
                 ) -> tuple[np.ndarray, np.ndarray]:
    """Draw one shape from the SSM.

    Each coefficient is drawn from N(0, variance) truncated to ``|b_i| <= truncate_sigma * sigma_i``
    by resampling (rejection), so the draws follow the truncated normal rather than piling up at the
    bound as clipping would.

    Parameters
    ----------
    ssm : RealSSM
    rng : numpy.random.Generator, keyword-only
        Randomness (or give `seed`).
    seed : int, keyword-only
        Seed of a fresh generator (or give `rng`).
    n_modes : int, keyword-only
        Use the first `n_modes` modes (default all).
    truncate_sigma : float, keyword-only
        Bound on every coefficient, in standard deviations.

    Returns
    -------
    coefficients : (n_modes,) float64
        The coefficients b, mm (divide by ``ssm.sigma[:n_modes]`` for sigma units).
    vertices : (n, 3) float64
        ``mean + modes @ b`` in the local frame, moved so the enclosed volume's centroid is the origin.

    Raises
    ------
    InputError
        If `n_modes` or `truncate_sigma` is out of range, or neither/both of rng and seed are given.
    """
    gen = _rng(rng, seed)
    k = _check_modes(ssm, n_modes)
    bound = _check_sigma(truncate_sigma, "truncate_sigma")
    z = gen.standard_normal(k)
    bad = np.abs(z) > bound
    while np.any(bad):
        z[bad] = gen.standard_normal(int(bad.sum()))
        bad = np.abs(z) > bound
    b = z * ssm.sigma[:k]
    vertices = ssm.shape(b)
    vertices = vertices - _volume_centroid(vertices, ssm.faces)
    return b, vertices


class SSMSource:
    """Teeth source: random crowns of the real-population sjtu-teeth SSM.

    Parameters
    ----------
    folder : str or path
        The SSM folder (``.../sjtu-teeth/ssm``).
    n_modes : int, keyword-only
        Modes to sample (default all 100).
    truncate_sigma : float, keyword-only
        Bound on every coefficient in standard deviations (resampled, see `sample_shape`).
    subdivisions : int, keyword-only
        Loop-subdivision levels of the returned mesh.
    remesh_mm : float, keyword-only, optional
        Re-mesh every sample by marching cubes at this pitch (`synth.core.remesh`), so its
        triangulation shares nothing with the SSM's (the spec ``ssm:PATH?remesh_mm=0.1``). None
        (the default): the SSM's own triangulation, subdivided.

    Raises
    ------
    InputError
        If the folder does not exist or holds no tooth, or an option is out of range.
    """

    def __init__(self, folder: str | os.PathLike, *, n_modes: int | None = None,
                 truncate_sigma: float = 3.0, subdivisions: int = 2, remesh_mm: float | None = None) -> None:
        self.folder = Path(folder).expanduser()
        if not self.folder.is_dir():
            raise InputError(f"SSM folder {self.folder} does not exist; expected the sjtu-teeth SSM "
                             "folder (e.g. ../shared/data/sjtu-teeth/ssm)")
        if not available_teeth(self.folder):
            raise InputError(f"SSM folder {self.folder} holds no tooth (no meanAlignedPG_/eigVec_/"
                             "eigVal_<FDI>.npy triple); point it at .../sjtu-teeth/ssm")
        if isinstance(subdivisions, bool) or not isinstance(subdivisions, (int, np.integer)) \
                or not 0 <= subdivisions <= 3:
            raise InputError(f"subdivisions={subdivisions!r}; expected an integer 0-3")
        if n_modes is not None and (isinstance(n_modes, bool) or not isinstance(n_modes, (int, np.integer))
                                    or n_modes < 1):
            raise InputError(f"n_modes={n_modes!r}; expected a positive integer or None (all modes)")
        self.n_modes = n_modes
        self.truncate_sigma = _check_sigma(truncate_sigma, "truncate_sigma")
        self.subdivisions = subdivisions
        if remesh_mm is not None and (isinstance(remesh_mm, bool) or not isinstance(remesh_mm, (int, float))
                                      or not 0.02 <= remesh_mm <= 1.0):
            raise InputError(f"remesh_mm={remesh_mm!r}; expected a pitch in mm between 0.02 and 1")
        self.remesh_mm = None if remesh_mm is None else float(remesh_mm)
        self.spec = f"ssm:{self.folder}" + (f"?remesh_mm={self.remesh_mm:g}" if self.remesh_mm else "")

    def available(self) -> tuple[int, ...]:
        """FDI numbers with all three files present."""
        return available_teeth(self.folder)

    def sample(self, fdi: int, seed: int) -> Tooth:
        """The individual `seed` of tooth `fdi`: a refined, watertight crown in the local frame.

        The generator is seeded with ``(seed, fdi)`` so different teeth of one seed are independent.

        Raises
        ------
        InputError
            If `fdi` is not in the folder or `seed` is not a non-negative integer.
        """
        if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
            raise InputError(f"seed={seed!r}; expected a non-negative integer")
        ssm = load_real_ssm(self.folder, fdi, subdivisions=self.subdivisions)
        k = _check_modes(ssm, self.n_modes)
        b, vertices = sample_shape(ssm, rng=np.random.default_rng([int(seed), ssm.fdi]), n_modes=k,
                                   truncate_sigma=self.truncate_sigma)
        mesh = ssm.mesh(vertices, refined=True)
        mesh.apply_translation(-mesh.center_mass)
        if self.remesh_mm:
            mesh = remesh_marching_cubes(mesh, pitch_mm=self.remesh_mm,
                                         rng=np.random.default_rng([int(seed), ssm.fdi, 1]))
            mesh.apply_translation(-mesh.center_mass)
        params: dict[str, Any] = {
            "remesh_mm": self.remesh_mm,
            "coefficients": [float(x) for x in b],
            "coefficients_sigma": [float(x) for x in b / ssm.sigma[:k]],
            "n_modes": k,
            "truncation_sigma": self.truncate_sigma,
            "truncation": "resample",
            "subdivisions": ssm.subdivisions,
            "folder": str(self.folder),
        }
        return Tooth(mesh=mesh, fdi=ssm.fdi, seed=int(seed), source=self.spec, params=params)
