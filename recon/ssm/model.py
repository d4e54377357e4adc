"""The statistical shape model of one tooth type: data, npz save/load, and the real sjtu SSM as one.

References
----------
Seed paper, Methods, "Template construction" (x(alpha) = mu + U alpha; sigma_i, Eq. 6) and
"Deformation" (the stability weight w_i built from sigma_i).
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import trimesh

from synth.core.errors import InputError
from synth.teeth.ssm import load_real_ssm

__all__ = ["SSM", "FORMAT", "stability", "load_ssm", "save_ssm", "ssm_from_real"]

FORMAT = "toothbench-ssm/1"
_ARRAYS = ("mean", "modes", "variances", "faces", "sigma", "sigma_norm", "weights")


def stability(sigma: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Normalised sigma and stability weights.

    ``sigma_norm = (sigma - min) / (max - min)`` (linear to [0, 1] per tooth type, as the paper says)
    and ``w_i = exp(-sigma_norm_i / median(sigma_norm))``: 1 where a vertex never moves across the
    library, smaller where it varies.

    Parameters
    ----------
    sigma : (n,) float
        Per-vertex standard deviation of position across the library, mm.

    Returns
    -------
    sigma_norm : (n,) float64
    weights : (n,) float64
    """
    s = np.asarray(sigma, dtype=np.float64)
    span = float(s.max() - s.min())
    norm = (s - s.min()) / span if span > 0 else np.zeros_like(s)
    med = float(np.median(norm))
    weights = np.exp(-norm / med) if med > 0 else np.ones_like(norm)
    return norm, weights


@dataclass(frozen=True, eq=False)
class SSM:
    """A point-distribution model of one tooth type's occlusal surface, normalised frame (mm).

    Attributes
    ----------
    fdi : int
        Tooth type (FDI number).
    mean : (n, 3) float64
        Mean shape mu.
    modes : (3n, k) float64
        Orthonormal PCA modes U as columns, rows x0, y0, z0, x1, ...
    variances : (k,) float64
        Variance of each mode's coefficient, mm^2 (descending).
    faces : (f, 3) int64
        The triangulation every shape shares (the reference mesh's).
    sigma : (n,) float64
        Per-vertex standard deviation of position across the training set, mm (Eq. 6).
    sigma_norm : (n,) float64
        `sigma` linearly normalised to [0, 1].
    weights : (n,) float64
        Stability weights w_i = exp(-sigma_norm_i / median(sigma_norm)).
    z_th : float
        The occlusal threshold of the normalised frame, mm.
    l0_mm : float
        The library's mean AABB diagonal L0 every member was scaled to.
    provenance : dict
        JSON-serialisable record of how the model was built (library spec, members, seed, options,
        versions, NICP residuals).
    """

    fdi: int
    mean: np.ndarray
    modes: np.ndarray
    variances: np.ndarray
    faces: np.ndarray
    sigma: np.ndarray
    sigma_norm: np.ndarray
    weights: np.ndarray
    z_th: float
    l0_mm: float
    provenance: dict[str, Any] = field(default_factory=dict)

    @property
    def n_points(self) -> int:
        return int(self.mean.shape[0])

    @property
    def n_modes(self) -> int:
        return int(self.modes.shape[1])

    @property
    def explained_variance_ratio(self) -> np.ndarray:
        """(k,) float64 share of the total variance each mode explains."""
        total = float(self.variances.sum())
        return self.variances / total if total > 0 else np.zeros_like(self.variances)

    def shape(self, coefficients: np.ndarray) -> np.ndarray:
        """Vertices ``mean + modes[:, :len(b)] @ b``.

        Parameters
        ----------
        coefficients : (j,) float
            Mode coefficients b, mm, j <= k.

        Returns
        -------
        (n, 3) float64

        Raises
        ------
        InputError
            If there are more coefficients than modes, or they are not finite.
        """
        b = np.atleast_1d(np.asarray(coefficients, dtype=np.float64))
        if b.ndim != 1 or len(b) > self.n_modes or not np.isfinite(b).all():
            raise InputError(f"coefficients have shape {b.shape}; expected at most {self.n_modes} "
                             "finite values (one per mode)")
        return self.mean + (self.modes[:, : len(b)] @ b).reshape(-1, 3)

    def project(self, vertices: np.ndarray, *, n_modes: int | None = None) -> np.ndarray:
        """Coefficients of the best fit (least squares, orthonormal modes) of corresponding vertices.

        Parameters
        ----------
        vertices : (n, 3) float
        n_modes : int, keyword-only
            Modes to use (default all).

        Returns
        -------
        (n_modes,) float64
        """
        k = self.n_modes if n_modes is None else int(n_modes)
        d = (np.asarray(vertices, dtype=np.float64) - self.mean).ravel()
        return self.modes[:, :k].T @ d

    def mesh(self, vertices: np.ndarray | None = None) -> trimesh.Trimesh:
        """The mesh of `vertices` ((n, 3), default the mean) with the shared faces."""
        v = self.mean if vertices is None else np.asarray(vertices, dtype=np.float64)
        return trimesh.Trimesh(v, self.faces, process=False)


def save_ssm(ssm: SSM, path: str | os.PathLike) -> Path:
    """Write `ssm` as one npz file (arrays plus a JSON header with fdi, z_th, l0_mm, provenance).

    Returns
    -------
    pathlib.Path
        The file written.
    """
    path = Path(path)
    header = {"format": FORMAT, "fdi": int(ssm.fdi), "z_th": float(ssm.z_th), "l0_mm": float(ssm.l0_mm),
              "provenance": ssm.provenance}
    arrays = {name: np.asarray(getattr(ssm, name)) for name in _ARRAYS}
    tmp = path.with_name(path.name + ".tmp.npz")
    np.savez_compressed(tmp, header=np.array(json.dumps(header, allow_nan=False)), **arrays)
    os.replace(tmp, path)
    return path


def load_ssm(path: str | os.PathLike) -> SSM:
    """Read an SSM written by `save_ssm`.

    Raises
    ------
    InputError
        If the file is missing, is not an SSM npz, or its arrays disagree in size.
    """
    path = Path(path)
    if not path.is_file():
        raise InputError(f"SSM file {path} does not exist; build one with 'toothbench ssm build'")
    try:
        with np.load(path, allow_pickle=False) as data:
            header = json.loads(str(data["header"]))
            arrays = {name: np.asarray(data[name]) for name in _ARRAYS}
    except (OSError, ValueError, KeyError) as error:
        raise InputError(f"{path} is not a toothbench SSM file ({error}); expected an npz written by "
                         "'toothbench ssm build'") from None
    if header.get("format") != FORMAT:
        raise InputError(f"{path}: format {header.get('format')!r}, expected {FORMAT!r}")
    n = len(arrays["mean"])
    if arrays["modes"].shape[0] != 3 * n or arrays["modes"].shape[1] != len(arrays["variances"]) \
            or any(len(arrays[a]) != n for a in ("sigma", "sigma_norm", "weights")):
        raise InputError(f"{path}: array sizes disagree (mean {arrays['mean'].shape}, modes "
                         f"{arrays['modes'].shape}, variances {arrays['variances'].shape}); the file "
                         "is corrupt: rebuild it")
    return SSM(fdi=int(header["fdi"]), z_th=float(header["z_th"]), l0_mm=float(header["l0_mm"]),
               provenance=header.get("provenance", {}), **arrays)


def ssm_from_real(folder: str | os.PathLike, fdi: int, *, n_modes: int | None = None) -> SSM:
    """The real sjtu-teeth SSM of tooth `fdi` as an `SSM` (point-only: its fixed triangulation).

    sigma_i is the model's own per-vertex standard deviation, ``sqrt(sum_k var_k |U_ik|^2)``; z_th is
    the 70th percentile of the mean's heights (the paper's fixed-percentile reading); l0_mm the
    mean's AABB diagonal.

    Parameters
    ----------
    folder : str or path
        The sjtu-teeth SSM folder.
    fdi : int
    n_modes : int, keyword-only
        Keep the first modes only (default all).

    Returns
    -------
    SSM

    Raises
    ------
    InputError
        As `synth.teeth.ssm.load_real_ssm` raises.
    """
    real = load_real_ssm(folder, fdi)
    k = real.n_modes if n_modes is None else int(n_modes)
    modes = np.array(real.modes[:, :k])
    variances = np.array(real.variances[:k])
    n = real.n_points
    sigma = np.sqrt(np.einsum("nck,k->n", modes.reshape(n, 3, k) ** 2, variances))
    sigma_norm, weights = stability(sigma)
    mean = np.array(real.mean)
    return SSM(fdi=real.fdi, mean=mean, modes=modes, variances=variances, faces=np.array(real.faces),
               sigma=sigma, sigma_norm=sigma_norm, weights=weights,
               z_th=float(np.percentile(mean[:, 2], 70.0)),
               l0_mm=float(np.linalg.norm(np.ptp(mean, axis=0))),
               provenance={"source": f"sjtu-teeth SSM {Path(folder).resolve()}", "fdi": real.fdi,
                           "n_modes": k, "point_only": True})
