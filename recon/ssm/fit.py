"""Fitting the real-population SSM to a target mesh: a similarity transform and mode coefficients,
solved jointly and bounded (used by the realism benchmark, bench/realism.py, and as a shape prior).

Distances and closest points come from `synth.core.surface`. The measured fact behind the controls:
the crowns in ``sjtu-teeth/crowns/patient0`` fit this SSM's mean to 0.1-0.17 mm RMS, so they are
probably in its training set; fits scored on them are optimistic.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
import trimesh
from scipy.optimize import lsq_linear

from synth.core.errors import InputError
from synth.core.surface import Surface, surface_of
from synth.teeth.ssm import RealSSM, _check_modes, _check_sigma

__all__ = ["SSMFit", "UPRIGHT_DEG", "fit_ssm", "surface_distances"]


@dataclass(eq=False)
class SSMFit:
    """An SSM fitted to a target mesh by a similarity transform and mode coefficients.

    The fitted surface is ``scale * shape(b) @ rotation.T + translation`` with the SSM's faces, where
    ``shape(b) = mean + modes[:, :k] @ b`` is in the SSM's local frame.

    Attributes
    ----------
    fdi : int
    scale : float
    rotation : (3, 3) float64
    translation : (3,) float64, mm
    coefficients : (k,) float64
        b, mm.
    coefficients_sigma : (k,) float64
        b / sigma: the coefficients in standard deviations.
    vertices : (n, 3) float64
        The fitted SSM vertices in the target's frame, mm.
    faces : (f, 3) int64
        The SSM's faces.
    rms_mm, mean_mm, max_mm : float
        Symmetric point-to-surface residual: area-uniform samples of both surfaces, each to the
        other surface, pooled.
    iterations : int
        Alternation iterations run from the chosen start.
    converged : bool
        True if the objective's relative change fell below the tolerance before `max_iterations`.
    n_modes : int
    max_sigma : float
    start : str
        Which initial rotation won ('identity', 'pca+++', ...).
    seed : int
    history : list of float
        The fitting objective per iteration of the joint refinement: weighted mean of squared
        point-to-plane plus ``point_weight`` x squared point-to-point distances (mm^2), plus the
        prior ``regularization * |c|^2``.
    """

    fdi: int
    scale: float
    rotation: np.ndarray
    translation: np.ndarray
    coefficients: np.ndarray
    coefficients_sigma: np.ndarray
    vertices: np.ndarray
    faces: np.ndarray
    rms_mm: float
    mean_mm: float
    max_mm: float
    iterations: int
    converged: bool
    n_modes: int
    max_sigma: float
    start: str
    seed: int
    history: list[float] = field(default_factory=list)

    @property
    def mesh(self) -> trimesh.Trimesh:
        """The fitted SSM surface in the target's frame."""
        return trimesh.Trimesh(self.vertices, self.faces, process=False)

    @property
    def rotation_deg(self) -> float:
        """Angle of `rotation`, degrees."""
        return float(np.degrees(np.arccos(np.clip((np.trace(self.rotation) - 1) / 2, -1, 1))))


def _rotvec_to_matrix(w: np.ndarray) -> np.ndarray:
    """(3, 3) rotation of the rotation vector `w` (Rodrigues)."""
    angle = float(np.linalg.norm(w))
    if angle < 1e-15:
        return np.eye(3)
    kx, ky, kz = w / angle
    kmat = np.array([[0.0, -kz, ky], [kz, 0.0, -kx], [-ky, kx, 0.0]])
    return np.eye(3) + np.sin(angle) * kmat + (1.0 - np.cos(angle)) * kmat @ kmat


def _sample(vertices: np.ndarray, faces: np.ndarray, n: int, seed: int,
            *, normals: bool = False):
    mesh = trimesh.Trimesh(vertices, faces, process=False)
    points, face_ids = trimesh.sample.sample_surface(mesh, n, seed=seed)
    points = np.asarray(points, dtype=np.float64)
    if normals:
        return points, np.asarray(mesh.face_normals[face_ids], dtype=np.float64)
    return points


def surface_distances(a: trimesh.Trimesh, b: trimesh.Trimesh, *, n_samples: int = 20000,
                      seed: int = 0) -> np.ndarray:
    """Symmetric point-to-surface distances between two meshes.

    Parameters
    ----------
    a, b : trimesh.Trimesh
    n_samples : int, keyword-only
        Area-uniform samples drawn on each surface.
    seed : int, keyword-only

    Returns
    -------
    (2 * n_samples,) float64
        Distances of `a`'s samples to `b`'s surface, then of `b`'s samples to `a`'s surface, mm
        (`synth.core.surface.surface_of(...).distance`).

    Raises
    ------
    InputError
        If either mesh has no faces or non-finite vertices.
    """
    pa = _sample(a.vertices, a.faces, n_samples, seed)
    pb = _sample(b.vertices, b.faces, n_samples, seed + 1)
    return np.concatenate([surface_of(b).distance(pa), surface_of(a).distance(pb)])


def _umeyama(src: np.ndarray, dst: np.ndarray, w: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
    """Weighted similarity (s, R, t) minimising sum w |s R src + t - dst|^2 (Umeyama 1991)."""
    w = w / w.sum()
    mu_s, mu_d = w @ src, w @ dst
    xs, xd = src - mu_s, dst - mu_d
    cov = (xd * w[:, None]).T @ xs
    u, d, vt = np.linalg.svd(cov)
    e = np.ones(3)
    if np.linalg.det(u) * np.linalg.det(vt) < 0:
        e[2] = -1.0
    rot = (u * e) @ vt
    var_s = w @ (xs ** 2).sum(1)
    s = float((d * e).sum() / var_s)
    return s, rot, mu_d - s * rot @ mu_s


def _pca_axes(points: np.ndarray) -> np.ndarray:
    c = points - points.mean(0)
    _, vec = np.linalg.eigh(c.T @ c)
    vec = vec[:, ::-1]
    if np.linalg.det(vec) < 0:
        vec[:, 2] *= -1
    return vec


#: `fit_ssm`'s ``max_tilt_deg`` for a crown in the tooth frame (the oracle fits of the benches and of
#: the prior's training): its occlusal side is up, so no start more than a quarter turn off is
#: taken.
UPRIGHT_DEG = 90.0


def _starts(model_pts: np.ndarray, target_pts: np.ndarray) -> list[tuple[str, np.ndarray]]:
    """Initial rotations: the identity (same frame convention) and principal-axes alignments."""
    am, at = _pca_axes(model_pts), _pca_axes(target_pts)
    starts = [("identity", np.eye(3))]
    for signs in ((1, 1, 1), (1, -1, -1), (-1, 1, -1), (-1, -1, 1)):
        starts.append(("pca" + "".join("+" if s > 0 else "-" for s in signs),
                       at @ np.diag(signs) @ am.T))
    return starts


def _check_target(target: Any) -> trimesh.Trimesh:
    if not isinstance(target, trimesh.Trimesh):
        raise InputError(f"target is {type(target).__name__}; expected a trimesh.Trimesh")
    if len(target.faces) == 0 or target.area <= 0:
        raise InputError("target mesh has no faces (or zero area); expected a crown surface")
    if not np.all(np.isfinite(target.vertices)):
        raise InputError("target mesh has NaN/inf vertices; expected finite coordinates in mm")
    return target


def fit_ssm(ssm: RealSSM, target: trimesh.Trimesh, *, n_modes: int = 30, max_sigma: float = 3.0,
            regularization: float = 1e-5, point_weight: float = 0.1, iterations: int = 60,
            tol: float = 1e-6,
            n_fit_samples: int = 4000, n_eval_samples: int = 20000, seed: int = 0,
            init_iterations: int = 8, max_tilt_deg: float | None = None) -> SSMFit:
    """Fit the SSM to a target surface: similarity transform plus bounded mode coefficients.

    Method. Start: both shapes are centred at their centroids and scaled to the same RMS radius;
    several starting rotations are tried (the identity, since both are meant to be in the tooth
    local frame, and the four proper principal-axes alignments, i.e. the sign ambiguities), each
    refined by `init_iterations` similarity-only ICP steps (weighted Umeyama), and the start with
    the lowest error is kept. Then iterate to convergence: (1) symmetric closest-point
    correspondences: every SSM vertex to the target surface, and `n_fit_samples` area-uniform target
    samples to the current SSM surface (as barycentric combinations of its vertices), the two sets
    weighted equally so the fit cannot cover only part of the target; (2) one regularised linear
    least-squares step, solved jointly for the similarity (log-scale, rotation vector and
    translation, linearised about the current pose) and the coefficients in sigma units
    c = b / sigma, minimising the point-to-plane distances (target normals) plus `point_weight`
    times the point-to-point distances, plus the Tikhonov prior ``regularization * |c|^2``, with the
    bounds ``|c_i| <= max_sigma`` (`scipy.optimize.lsq_linear`, method 'bvls', on the normal
    equations). Solving the similarity and the coefficients in one linearised step, with
    point-to-plane terms, is the alternation "similarity update, then coefficients" done at once: it
    converges in tens of iterations where point-to-point alternation needs hundreds.

    Parameters
    ----------
    ssm : RealSSM
    target : trimesh.Trimesh
        The surface to fit, mm, in any frame (the result is in this frame).
    n_modes : int, keyword-only
        Modes used (the first `n_modes`; 0 fits the mean shape by a similarity alone).
    max_sigma : float, keyword-only
        Bound on every coefficient, standard deviations.
    regularization : float, keyword-only
        Weight of the prior |c|^2 against the mean squared correspondence distance (mm^2 per squared
        sigma). The default 1e-5 is about (0.12 mm)^2 noise over 1500 independent points.
    point_weight : float, keyword-only
        Weight of the point-to-point term beside the point-to-plane one (keeps tangential sliding
        and the scale well determined).
    iterations : int, keyword-only
        Maximum refinement iterations. SSM-made targets converge in 30-50; crowns from elsewhere
        (procedural) often still improve slowly at 60 (measured on a procedural 44: RMS 0.134 mm at
        60, 0.106 mm at 200), so `converged` False means the residuals are upper bounds.
    tol : float, keyword-only
        Stop when the objective's relative decrease over an iteration is below this.
    n_fit_samples : int, keyword-only
        Area-uniform target samples used for the target-to-SSM correspondences.
    n_eval_samples : int, keyword-only
        Samples per surface for the reported residual (`surface_distances`).
    seed : int, keyword-only
        Seed of the target and evaluation samples.
    init_iterations : int, keyword-only
        Similarity-only ICP iterations per starting rotation.
    max_tilt_deg : float or None, keyword-only
        For a target in the tooth frame (occlusal side +Z, as the SSM): a start whose similarity ICP
        turns the model's +Z more than this from the target's +Z is not considered. The start is
        chosen by the mean shape's error after `init_iterations` steps, and on a procedural premolar
        (validation split) a principal-axes start turned upside down (155 deg) won that way at
        0.140 mm RMS, where the identity start ends at 0.130 mm. None (default): every start, for a
        target in any frame.

    Returns
    -------
    SSMFit

    Raises
    ------
    InputError
        If the target is not a non-empty finite mesh, or an option is out of range.

    Notes
    -----
    Scored against the ``sjtu-teeth/crowns/patient0`` crowns the residuals are optimistic: those
    crowns fit this SSM's mean to 0.1-0.17 mm RMS and are probably in its training set.

    References
    ----------
    Umeyama S. Least-squares estimation of transformation parameters between two point patterns.
    IEEE TPAMI 1991;13(4):376-80.
    """
    target = _check_target(target)
    k = _check_modes(ssm, n_modes, low=0)
    bound = _check_sigma(max_sigma, "max_sigma")
    for name, value, low in (("iterations", iterations, 1), ("n_fit_samples", n_fit_samples, 100),
                             ("n_eval_samples", n_eval_samples, 100),
                             ("init_iterations", init_iterations, 0)):
        if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < low:
            raise InputError(f"{name}={value!r}; expected an integer >= {low}")
    for name, value in (("regularization", regularization), ("point_weight", point_weight)):
        if not np.isfinite(value) or value < 0:
            raise InputError(f"{name}={value!r}; expected a number >= 0")
    if max_tilt_deg is not None and not (np.isfinite(max_tilt_deg) and 0 < max_tilt_deg <= 180):
        raise InputError(f"max_tilt_deg={max_tilt_deg!r}; expected None or a number of degrees in (0, 180]")

    n = ssm.n_points
    sigma = ssm.sigma[:k]
    basis = ssm.modes[:, :k] * sigma            # (3n, k): columns move the shape by one sigma
    basis3 = basis.reshape(n, 3, k)
    faces = ssm.faces
    tgt_vertices = np.asarray(target.vertices, dtype=np.float64)
    tgt_surface = Surface(tgt_vertices, target.faces)
    tgt_pts, tgt_normals = _sample(tgt_vertices, target.faces, n_fit_samples, seed, normals=True)
    w_fwd = np.full(n, 0.5 / n)
    w_bwd = np.full(len(tgt_pts), 0.5 / len(tgt_pts))
    weights = np.concatenate([w_fwd, w_bwd])

    def correspondences(model: np.ndarray):
        """Model-side points (as vertex combinations) and their target-side partners."""
        bwd = Surface(model, faces).closest(tgt_pts)
        return tgt_surface.closest(model).points, faces[bwd.triangle_ids], bwd.barycentric

    def model_points(shape: np.ndarray, idx: np.ndarray, bary: np.ndarray) -> np.ndarray:
        return np.concatenate([shape, np.einsum("mj,mjd->md", bary, shape[idx])])

    def objective(s, rot, t, shape, fwd_q, idx, bary) -> float:
        x = s * model_points(shape, idx, bary) @ rot.T + t
        q = np.concatenate([fwd_q, tgt_pts])
        return float(weights @ ((x - q) ** 2).sum(1))

    mean = ssm.mean
    m_centre = mean.mean(0)
    t_centre = tgt_pts.mean(0)
    model_samples = _sample(mean, faces, n_fit_samples, seed + 7)
    s0 = np.sqrt(((tgt_pts - t_centre) ** 2).sum(1).mean()
                 / ((model_samples - model_samples.mean(0)) ** 2).sum(1).mean())

    # -- robust start: similarity-only ICP from each candidate rotation, keep the best ----------
    best = None
    for name, rot0 in _starts(model_samples, tgt_pts):
        s, rot = s0, rot0
        t = t_centre - s * rot @ m_centre
        err = np.inf
        for _ in range(max(init_iterations, 1)):
            fwd_q, idx, bary = correspondences(s * mean @ rot.T + t)
            err = objective(s, rot, t, mean, fwd_q, idx, bary)
            s, rot, t = _umeyama(model_points(mean, idx, bary), np.concatenate([fwd_q, tgt_pts]),
                                 weights)
        if max_tilt_deg is not None and np.degrees(np.arccos(np.clip(rot[2, 2], -1.0, 1.0))) > max_tilt_deg:
            continue
        if best is None or err < best[0]:
            best = (err, name, s, rot, t)
    if best is None:
        raise InputError(f"fit_ssm: every start turns the model's +Z more than max_tilt_deg={max_tilt_deg} "
                         "from the target's; is the target in the tooth frame (occlusal side +Z)?")
    _, start, s, rot, t = best

    # -- joint refinement ---------------------------------------------------------------------
    c = np.zeros(k)
    shape = mean.copy()
    history: list[float] = []
    converged = False
    it = 0
    n_var = 7 + k
    lower = np.concatenate([np.full(7, -np.inf), np.zeros(k)])
    upper = np.concatenate([np.full(7, np.inf), np.zeros(k)])
    sw = np.sqrt(weights)
    for it in range(1, iterations + 1):
        x_fwd = s * shape @ rot.T + t
        fwd = tgt_surface.closest(x_fwd)
        fwd_q, fwd_n = fwd.points, fwd.normals
        bwd = Surface(x_fwd, faces).closest(tgt_pts)
        idx, bary = faces[bwd.triangle_ids], bwd.barycentric
        x = model_points(x_fwd, idx, bary)                      # (m, 3) model side, target frame
        q = np.concatenate([fwd_q, tgt_pts])
        nrm = np.concatenate([fwd_n, tgt_normals])
        diff = x - q
        plane = (diff * nrm).sum(1)
        history.append(float(weights @ (plane ** 2 + point_weight * (diff ** 2).sum(1))
                             + regularization * c @ c))
        if len(history) > 1 and abs(history[-2] - history[-1]) <= tol * max(history[-2], 1e-12):
            converged = True
            break
        # Jacobian of x (m, 3, 7 + k) for the step (d_logscale, omega, dt, dc), rotating and scaling
        # about the current centroid so the similarity part stays well conditioned
        centre = weights @ x / weights.sum()
        rel = x - centre
        jac = np.zeros((len(x), 3, n_var))
        jac[:, :, 0] = rel
        jac[:, 0, 2], jac[:, 0, 3] = rel[:, 2], -rel[:, 1]      # omega x rel
        jac[:, 1, 1], jac[:, 1, 3] = -rel[:, 2], rel[:, 0]
        jac[:, 2, 1], jac[:, 2, 2] = rel[:, 1], -rel[:, 0]
        jac[:, :, 4:7] = np.eye(3)
        basis_rot = np.tensordot(basis3, s * rot, axes=([1], [1])).transpose(0, 2, 1)  # (n, 3, k)
        jac[:n, :, 7:] = basis_rot
        jac[n:, :, 7:] = (basis_rot[idx[:, 0]] * bary[:, 0, None, None]
                          + basis_rot[idx[:, 1]] * bary[:, 1, None, None]
                          + basis_rot[idx[:, 2]] * bary[:, 2, None, None])
        rows_plane = (nrm[:, :, None] * jac).sum(1) * sw[:, None]
        rows_point = jac.reshape(-1, n_var) * np.repeat(sw, 3)[:, None] * np.sqrt(point_weight)
        lhs = np.concatenate([rows_plane, rows_point])
        rhs = -np.concatenate([plane * sw, diff.reshape(-1) * np.repeat(sw, 3) * np.sqrt(point_weight)])
        gram = lhs.T @ lhs
        gram[7:, 7:] += regularization * np.eye(k)
        grad = lhs.T @ rhs
        grad[7:] -= regularization * c
        gram[np.diag_indices(n_var)] += 1e-9 * np.maximum(np.diag(gram).max(), 1.0)
        chol = np.linalg.cholesky(gram)
        lower[7:], upper[7:] = -bound - c, bound - c
        step = lsq_linear(chol.T, np.linalg.solve(chol, grad), bounds=(lower, upper),
                          method="bvls").x
        # apply the step: x' = centre + e^ds R_w (x - centre) + dt + s R B dc
        dscale = float(np.exp(step[0]))
        rot_step = _rotvec_to_matrix(step[1:4])
        s = s * dscale
        rot = rot_step @ rot
        t = centre + dscale * rot_step @ (t - centre) + step[4:7]
        c = np.clip(c + step[7:], -bound, bound)
        shape = mean + (basis @ c).reshape(n, 3)

    vertices = s * shape @ rot.T + t
    fitted = trimesh.Trimesh(vertices, faces, process=False)
    d = surface_distances(fitted, target, n_samples=n_eval_samples, seed=seed + 11)
    return SSMFit(fdi=ssm.fdi, scale=float(s), rotation=rot, translation=np.asarray(t, dtype=float),
                  coefficients=c * sigma, coefficients_sigma=c, vertices=vertices,
                  faces=np.asarray(faces), rms_mm=float(np.sqrt(np.mean(d ** 2))),
                  mean_mm=float(d.mean()), max_mm=float(d.max()), iterations=it,
                  converged=converged, n_modes=k, max_sigma=bound, start=start, seed=int(seed),
                  history=history)
