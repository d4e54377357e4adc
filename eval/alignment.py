"""Similarity alignment of a prediction to the ground truth by ICP with scale ("automatic scaling,
similarity transformation and ICP" in the seed paper's "Geometric error evaluation"), two ways:

- `refine_similarity`, LOCAL: from the prediction's own pose (and from its own rotation with the
  centroids matched, whichever fits better). This is the aligned score's transform: it cannot turn
  a prediction around, so a pose error stays visible (`eval.evaluation` reports it).
- `align_similarity`, GLOBAL (shape only): centroids and scale (ratio of RMS radii) matched first,
  then rotations tried: the prediction's own and its quarter turns about its Z, and the rotations
  that map its height (minor principal) axis onto the ground truth's, either way up, each turned
  in eighths about that axis (a crown's in-plane principal axes are too ill-defined to trust); each
  runs a short ICP on a subsample and the best continues on every sample to convergence. It
  answers "how good is the shape, whatever its pose".

Starts are ranked by a symmetric score (the RMS of the trimmed prediction-to-surface distances and
of the ground truth's samples to the nearest moved prediction point), so a start where ICP shrank
the prediction onto one patch of the crown (small one-sided distances) does not win.
Correspondences are closest points on the ground-truth SURFACE (not its vertices), so the converged
transform does not depend on either tessellation. The worst `trim_fraction` of correspondences are
left out of each update, which keeps a partial prediction (an occlusal surface only) from being
pulled onto the whole crown.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import trimesh
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation
from trimesh.registration import procrustes

from synth.core.errors import InputError
from synth.core.surface import Surface, surface_of
from synth.core.transform import Similarity

__all__ = ["Alignment", "align_similarity", "refine_similarity", "icp", "lm_icp", "rigid_icp", "SOLVERS",
           "REFINE_TOLERANCE_MM", "rotation_between_deg"]


@dataclass(frozen=True)
class Alignment:
    """The similarity found and how well it fits.

    Attributes
    ----------
    transform : Similarity
        Takes the source (prediction) onto the target (ground truth).
    rmse_mm : float
        RMS of the kept (untrimmed) closest-point distances at convergence, mm.
    iterations : int
        ICP iterations of the winning start.
    start : str
        Which initialisation won ('identity', 'pca+++', ...).
    converged : bool
        False if the iteration limit was reached first.
    """

    transform: Similarity
    rmse_mm: float
    iterations: int
    start: str
    converged: bool


def _principal_axes(points: np.ndarray) -> np.ndarray:
    centred = points - points.mean(axis=0)
    _, vectors = np.linalg.eigh(centred.T @ centred)
    return vectors[:, ::-1]  # columns: major to minor


def _to_params(transform: Similarity, centre: np.ndarray) -> np.ndarray:
    """(7,) parameters of a similarity about `centre`: rotation vector, the centre's displacement,
    log scale (coordinates in which averaging iterates, as Anderson mixing does, is well posed)."""
    moved_centre = transform.scale * transform.rotation @ centre + transform.translation
    return np.r_[Rotation.from_matrix(transform.rotation).as_rotvec(), moved_centre - centre,
                 np.log(transform.scale)]


def _from_params(x: np.ndarray, centre: np.ndarray) -> Similarity:
    rotation = Rotation.from_rotvec(x[:3]).as_matrix()
    scale = float(np.exp(x[6]))
    return Similarity(scale, rotation, centre + x[3:6] - scale * rotation @ centre)


def icp(source: np.ndarray, surface: Surface, start: Similarity, *, iterations: int,
        trim_fraction: float, tolerance_mm: float, scale: bool, accelerate: bool = False,
        memory: int = 5, step_tolerance_mm: float = 1e-3) -> tuple[Similarity, float, int, bool]:
    """Trimmed ICP of the (n, 3) `source` points onto `surface` from `start`, with or without scale.

    Each iteration pairs the moved points with their closest surface points, leaves out the worst
    `trim_fraction`, and solves the similarity (Procrustes). With `accelerate`, the iterates are
    Anderson-mixed (AA-ICP): the next transform extrapolates the last `memory` fixed-point steps,
    and is kept only when it lowers the trimmed RMS (else the plain step is taken and the memory
    cleared). The fixed point is plain ICP's, reached in far fewer iterations (point-to-point ICP
    converges linearly, slowly in its tail); as accelerated iterates do not lower the RMS smoothly,
    convergence is then a plain step that moves the points by less than `step_tolerance_mm` (RMS)
    with the RMS changing by less than `tolerance_mm`. Plain ICP (the default) stops on the RMS
    change alone.

    Returns
    -------
    (Similarity, float, int, bool)
        The transform, the trimmed RMS of the last iteration (mm), the iterations run, and whether
        the RMS changed by less than `tolerance_mm` before `iterations` ran out.

    References
    ----------
    Pavlov, Ovchinnikov, Derbyshev, Tsetserukou, Oseledets, "AA-ICP: iterative closest point with
    Anderson acceleration", ICRA 2018.
    """
    transform = start
    previous = np.inf
    keep = max(3, int(round(len(source) * (1.0 - trim_fraction))))
    centre = source.mean(axis=0)
    xs: list[np.ndarray] = []      # iterates x_k
    fs: list[np.ndarray] = []      # their residuals g(x_k) - x_k
    plain: tuple[Similarity, float] | None = None  # the last plain step and the RMS it came from
    for iteration in range(1, iterations + 1):
        moved = transform.apply(source)
        targets, distances = surface.nearest(moved)
        kept = np.argpartition(distances, keep - 1)[:keep] if keep < len(source) else slice(None)
        rmse = float(np.sqrt(np.mean(distances[kept] ** 2)))
        if plain is not None and rmse > plain[1]:
            # the extrapolated transform fits worse than the one it came from: take the plain step
            # from there instead, and start the memory afresh
            transform, rmse = plain[0], plain[1]
            xs, fs = [], []
            moved = transform.apply(source)
            targets, distances = surface.nearest(moved)
            kept = np.argpartition(distances, keep - 1)[:keep] if keep < len(source) else slice(None)
            rmse = float(np.sqrt(np.mean(distances[kept] ** 2)))
        matrix, _, _ = procrustes(source[kept], targets[kept], reflection=False, scale=scale,
                                  return_cost=True)
        stepped = Similarity.from_matrix(matrix)
        if not accelerate:
            if abs(previous - rmse) < tolerance_mm:
                return stepped, rmse, iteration, True
            previous = rmse
            transform = stepped
            continue
        step = float(np.sqrt(np.mean(np.sum((stepped.apply(source) - moved) ** 2, axis=1))))
        if step < step_tolerance_mm and abs(previous - rmse) < tolerance_mm:
            return stepped, rmse, iteration, True
        previous = rmse
        x, g = _to_params(transform, centre), _to_params(stepped, centre)
        xs.append(x)
        fs.append(g - x)
        xs, fs = xs[-(memory + 1):], fs[-(memory + 1):]
        plain = (stepped, rmse)
        if len(fs) < 2:
            transform = stepped
            continue
        # Anderson (type II): the combination of the last steps with the smallest residual
        d_f = np.diff(np.asarray(fs), axis=0).T           # (7, m)
        d_g = np.diff(np.asarray(xs) + np.asarray(fs), axis=0).T
        gamma = np.linalg.lstsq(d_f, fs[-1], rcond=None)[0]
        mixed = g - d_g @ gamma
        if not np.isfinite(mixed).all():
            transform = stepped
            xs, fs = [], []
            continue
        transform = _from_params(mixed, centre)
        if not scale:
            transform = Similarity(1.0, transform.rotation, transform.translation)
    return transform, previous, iterations, False


def rigid_icp(source: np.ndarray, surface: Surface, start: Similarity, *, iterations: int = 200,
              trim_fraction: float, tolerance_mm: float = 1e-9,
              step_tolerance_mm: float = 1e-7) -> tuple[Similarity, float, int, bool]:
    """Rigid trimmed ICP's fixed point by Levenberg-Marquardt: `lm_icp` without scale."""
    return lm_icp(source, surface, start, iterations=iterations, trim_fraction=trim_fraction,
                  tolerance_mm=tolerance_mm, step_tolerance_mm=step_tolerance_mm, scale=False)


def lm_icp(source: np.ndarray, surface: Surface, start: Similarity, *, iterations: int = 200,
           trim_fraction: float, tolerance_mm: float = 1e-9, step_tolerance_mm: float = 1e-7,
           scale: bool = False) -> tuple[Similarity, float, int, bool]:
    """Trimmed ICP's fixed point (rigid, or with scale), reached by Levenberg-Marquardt on the
    closest-point distances instead of by alternating closest points and Procrustes (`icp`).

    Rigid: the objective is ``F = sum d(T x_i)^2`` over the kept (best ``1 - trim_fraction``)
    points. Its gradient, ``2 sum (p_i - c_i) . dp_i`` with ``c_i`` the closest surface points (the
    distance's gradient where the closest point is unique), is what vanishes at plain ICP's fixed
    point, so both stop at the same poses.

    With scale, ICP's Procrustes step sets the scale to the ratio of the RMS spreads of the
    correspondences (not the least-squares scale, which would shrink a partial prediction onto a
    patch). Its fixed point is where ``G = F / s`` is stationary: the rotation and translation
    conditions are F's (the factor 1/s does not move them), and ``dG/ds = 0`` reads ``2 sum (p_i -
    c_i) . (p_i - m) = sum |p_i - c_i|^2`` (m the points' mean, the translation condition making
    the residuals' mean zero), which is exactly ``s^2 sum |x_i - x_m|^2 = sum |c_i - c_m|^2``, the
    spread ratio. G, not F, is then minimised over the rotation vector, the shift and log s.

    Each step linearises the distances along ``u_i = (p_i - c_i) / d_i`` (point-to-plane where the
    closest point lies inside a triangle: a Gauss-Newton step that slides along the surface, where
    plain ICP creeps), damped by the point-to-point metric (a large damping is a small plain-ICP-like
    step); a step is kept only when it lowers the objective, else the damping grows (at once to
    1e-2, below which it hardly shortens the step). When a kept step moves the points by less than
    `step_tolerance_mm` (RMS) or lowers the square root of the objective by less than
    `tolerance_mm`, or no damped step that moves them by at least `step_tolerance_mm` lowers it (a
    kink of the objective, where the trimmed set or a closest point switches), one plain ICP step
    decides: converged if it lowers it by less than `tolerance_mm`, else it is taken and the
    iteration goes on. (A converged run used to spend about 17 closest-point queries raising the
    damping from 1e-9 to 1e8; it now spends about 5, and the nightly scores moved by at most
    0.00016 mm.)

    Measured on the nightly suite's 18 evaluations with scale (2000 samples): 8-17 steps against
    Anderson-accelerated ICP's 46-117 iterations, a third of the time, and within 0.0001 mm (RMS
    displacement of the samples) of where plain ICP run on from there for 3000 iterations ends,
    where the Anderson answer was up to 0.025 mm from it.

    Returns
    -------
    (Similarity, float, int, bool)
        As `icp`: the transform (scale 1 when not `scale`), the trimmed RMS distance (mm), the
        steps taken, and whether it converged before `iterations` ran out.

    References
    ----------
    Chen Y, Medioni G. Object modelling by registration of multiple range images. Image and Vision
    Computing 1992, 10(3):145-155 (point-to-plane). Fitzgibbon AW. Robust registration of 2D and 3D
    point sets. Image and Vision Computing 2003, 21:1145-1153 (Levenberg-Marquardt on the
    closest-point distances). Horn BKP. Closed-form solution of absolute orientation using unit
    quaternions. JOSA A 1987, 4(4):629-642 (the symmetric, spread-ratio scale).
    """
    source = np.asarray(source, dtype=np.float64)
    keep = max(3, int(round(len(source) * (1.0 - trim_fraction))))
    n_params = 7 if scale else 6

    def state(transform: Similarity, moved: np.ndarray | None = None):
        moved = transform.apply(source) if moved is None else moved
        found = surface.closest(moved)
        kept = (np.argpartition(found.distances, keep - 1)[:keep] if keep < len(source)
                else np.arange(len(source)))
        f = float(np.mean(found.distances[kept] ** 2))
        return moved, found, kept, f, f / transform.scale

    transform = start if scale else Similarity(1.0, start.rotation, start.translation)
    moved, found, kept, f, g = state(transform)
    damping = 1e-3
    for iteration in range(1, iterations + 1):
        p, d = moved[kept], found.distances[kept]
        e = p - found.points[kept]
        u = np.divide(e, d[:, None], out=found.normals[kept].copy(), where=d[:, None] > 1e-12)
        m = p.mean(axis=0)
        q = p - m
        columns = [np.cross(q, u), u] + ([np.sum(u * q, axis=1)[:, None]] if scale else [])
        jac = np.hstack(columns)                 # d distance / d(rotation vector, shift[, log s])
        hessian, gradient = jac.T @ jac, jac.T @ d
        qq = q.T @ q                                          # the point-to-point metric (damping)
        metric = np.zeros((n_params, n_params))
        metric[:3, :3] = np.trace(qq) * np.eye(3) - qq
        metric[3:6, 3:6] = len(q) * np.eye(3)
        if scale:
            # half the Gauss-Newton model of G = e^(-log s) F about the current scale
            total = float(d @ d)
            hessian[6, :] -= gradient
            hessian[:, 6] -= gradient
            hessian[6, 6] += 0.5 * total
            gradient[6] -= 0.5 * total
            metric[6, 6] = np.trace(qq)
        stalled = False
        while True:
            delta = -np.linalg.solve(hessian + damping * metric, gradient)
            rotation = Rotation.from_rotvec(delta[:3]).as_matrix()
            factor = float(np.exp(delta[6])) if scale else 1.0
            shift_about_mean = m + delta[3:6] - factor * rotation @ m
            trial = Similarity(transform.scale * factor, rotation @ transform.rotation,
                               factor * rotation @ transform.translation + shift_about_mean)
            moved2 = trial.apply(source)
            shift = float(np.sqrt(np.mean(np.sum((moved2 - moved) ** 2, axis=1))))
            if shift < step_tolerance_mm or damping > 1e8:
                # no step along the linearisation that moves the points measurably lowers the
                # objective (a damped step this short is not worth a closest-point query)
                stalled = True
                break
            moved2, found2, kept2, f2, g2 = state(trial, moved2)
            if g2 <= g:
                gain = np.sqrt(g) - np.sqrt(g2)
                transform, moved, found, kept, f, g = trial, moved2, found2, kept2, f2, g2
                damping = max(damping / 3.0, 1e-9)
                break
            # below about 1e-2 the damping hardly shortens the step (the Gauss-Newton matrix and
            # the point-to-point metric are of one size): a rejected step jumps there at once
            damping = max(damping * 4.0, 1e-2)
        if stalled or shift < step_tolerance_mm or gain < tolerance_mm:
            # where the trimmed set or a closest point switches, the objective has a kink that
            # stalls the linearisation: plain ICP's step decides
            matrix = procrustes(source[kept], found.points[kept], reflection=False, scale=scale,
                                return_cost=False)
            plain = Similarity.from_matrix(matrix)
            if not scale:
                plain = Similarity(1.0, plain.rotation, plain.translation)
            moved2, found2, kept2, f2, g2 = state(plain)
            if not np.sqrt(g) - np.sqrt(g2) >= tolerance_mm:
                return transform, float(np.sqrt(f)), iteration, True
            transform, moved, found, kept, f, g = plain, moved2, found2, kept2, f2, g2
            damping = 1e-3
    return transform, float(np.sqrt(f)), iterations, False


def _axis_angle(axis: np.ndarray, angle: float) -> np.ndarray:
    """The 3x3 rotation by `angle` (radians) about the unit vector `axis` (Rodrigues)."""
    x, y, z = np.asarray(axis, dtype=np.float64) / np.linalg.norm(axis)
    k = np.array([[0, -z, y], [z, 0, -x], [-y, x, 0]])
    return np.eye(3) + np.sin(angle) * k + (1 - np.cos(angle)) * (k @ k)


def rotation_between_deg(a: np.ndarray, b: np.ndarray) -> float:
    """The angle of the rotation that takes rotation `a` to rotation `b` (3x3 each), degrees."""
    relative = np.asarray(b) @ np.asarray(a).T
    c = (np.trace(relative) - 1.0) / 2.0
    return float(np.degrees(np.arccos(np.clip(c, -1.0, 1.0))))


class _SampledSurface:
    """A stand-in for a `Surface` in the screening of starts: its closest point is the nearest of
    dense area-uniform samples (a KD-tree), off the true one by about their spacing (0.1 mm on a
    molar crown with 20,000), at a cost that does not grow with the distance (Open3D's exact query
    takes 20x longer 1 mm off the surface than 0.05 mm off: a poor start is a far one)."""

    def __init__(self, mesh: trimesh.Trimesh, n_samples: int, seed: int):
        self.points = np.asarray(trimesh.sample.sample_surface(mesh, n_samples, seed=seed)[0])
        self._tree = cKDTree(self.points)

    def nearest(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        distances, ids = self._tree.query(points)
        return self.points[ids], distances


#: Samples of the target that stand in for its surface while the starts are screened (`_best`).
SCREEN_SURFACE_SAMPLES = 20000


@dataclass
class _Problem:
    points: np.ndarray          # source samples
    surface: Surface            # the target surface
    target_points: np.ndarray   # target samples
    target: trimesh.Trimesh | None = None   # the target mesh (for the screening's stand-in surface)

    def score(self, transform: Similarity, trim_fraction: float) -> float:
        """Symmetric trimmed RMS of `transform` (see the module docstring), mm."""
        moved = transform.apply(self.points)
        d1 = self.surface.nearest(moved)[1]
        keep = max(3, int(round(len(d1) * (1.0 - trim_fraction))))
        d1 = np.partition(d1, keep - 1)[:keep]
        d2, _ = cKDTree(moved).query(self.target_points)
        d2 = np.partition(d2, keep - 1)[:keep] if keep < len(d2) else d2
        return float(np.sqrt(0.5 * (np.mean(d1 ** 2) + np.mean(d2 ** 2))))


def _problem(source: trimesh.Trimesh | np.ndarray, target: trimesh.Trimesh, *, n_samples: int,
             seed: int, trim_fraction: float) -> _Problem:
    if not 0 <= trim_fraction < 0.5:
        raise InputError(f"trim_fraction {trim_fraction} should be in [0, 0.5)")
    if n_samples < 10:
        raise InputError(f"n_samples {n_samples} should be at least 10")
    if len(target.faces) == 0:
        raise InputError("the ground-truth mesh has no faces: nothing to align to")
    if isinstance(source, trimesh.Trimesh):
        if len(source.faces) == 0:
            raise InputError("the predicted mesh has no faces: nothing to align")
        points = np.asarray(trimesh.sample.sample_surface(source, n_samples, seed=seed)[0])
    else:
        points = np.asarray(source, dtype=np.float64)
        if points.ndim != 2 or points.shape[1] != 3 or len(points) < 3:
            raise InputError(f"the predicted point cloud has shape {points.shape}, expected (n>=3, 3)")
        if len(points) > n_samples:
            points = points[np.random.default_rng(seed).choice(len(points), n_samples, replace=False)]
    if not np.isfinite(points).all() or not np.isfinite(target.vertices).all():
        raise InputError("non-finite coordinates (NaN or inf) in the prediction or ground truth")
    target_points = np.asarray(trimesh.sample.sample_surface(target, n_samples, seed=seed + 1)[0])
    return _Problem(points, surface_of(target), target_points, target)


def _subproblem(problem: _Problem, n: int, rng: np.random.Generator, surface=None) -> _Problem:
    return _Problem(problem.points[rng.permutation(len(problem.points))[:n]],
                    problem.surface if surface is None else surface,
                    problem.target_points[rng.permutation(len(problem.target_points))[:n]], problem.target)


def _best(problem: _Problem, starts: dict[str, Similarity], *, scale: bool, trim_fraction: float,
          max_iterations: int, tolerance_mm: float, coarse_points: int = 500,
          coarse_iterations: int = 10, screen_points: int = 200, screen_iterations: int = 3,
          screen_keep: int = 4, solver: str = "plain") -> Alignment:
    """From many starts, a screening (`screen_iterations` of ICP on `screen_points` samples,
    ranked by the symmetric score, closest points from `_SampledSurface`: on the nightly suite's 18
    global alignments the same starts were kept as with the exact surface, at 0.64 of the time)
    keeps the `screen_keep` best; each of those gets a short ICP on
    `coarse_points` samples, and the best of them (symmetric score) runs on every sample to
    convergence by `solver` (`_final`)."""
    rng = np.random.default_rng(0)
    coarse = _subproblem(problem, coarse_points, rng)
    if len(starts) > screen_keep:
        stand_in = (None if problem.target is None else
                    _SampledSurface(problem.target, SCREEN_SURFACE_SAMPLES, seed=0))
        screen = _subproblem(problem, screen_points, rng, surface=stand_in)
        screened = []
        for name, start in starts.items():
            transform, _, _, _ = icp(screen.points, screen.surface, start, iterations=screen_iterations,
                                      trim_fraction=trim_fraction, tolerance_mm=tolerance_mm, scale=scale,
                                      accelerate=False)
            screened.append((screen.score(transform, trim_fraction), name))
        starts = {name: starts[name] for _, name in sorted(screened)[:screen_keep]}
    trials = []
    for name, start in starts.items():
        transform, _, _, _ = icp(coarse.points, coarse.surface, start, iterations=coarse_iterations,
                                  trim_fraction=trim_fraction, tolerance_mm=tolerance_mm, scale=scale,
                                  accelerate=False)
        trials.append((coarse.score(transform, trim_fraction), name, transform))
    _, name, transform = min(trials, key=lambda t: t[0])
    transform, rmse, iterations, converged = _final(problem, transform, solver=solver, scale=scale,
                                                     max_iterations=max_iterations,
                                                     trim_fraction=trim_fraction, tolerance_mm=tolerance_mm)
    return Alignment(transform, rmse, iterations, name, converged)


#: The final ICP's solvers: Levenberg-Marquardt (`lm_icp`), Anderson-accelerated and plain ICP (`icp`).
SOLVERS = ("lm", "anderson", "plain")


def _final(problem: _Problem, start: Similarity, *, solver: str, scale: bool, max_iterations: int,
           trim_fraction: float, tolerance_mm: float) -> tuple[Similarity, float, int, bool]:
    """The ICP fixed point from `start` on every sample of `problem`, by `solver` (`SOLVERS`)."""
    if solver not in SOLVERS:
        raise InputError(f"solver {solver!r} is not one of {', '.join(SOLVERS)}")
    if solver == "lm":
        return lm_icp(problem.points, problem.surface, start, iterations=max_iterations,
                      trim_fraction=trim_fraction, tolerance_mm=tolerance_mm, scale=scale)
    return icp(problem.points, problem.surface, start, iterations=max_iterations, trim_fraction=trim_fraction,
               tolerance_mm=tolerance_mm, scale=scale, accelerate=solver == "anderson")


#: `refine_similarity`'s stop per solver: Levenberg-Marquardt converges fast near the fixed point, so
#: a gain under 1e-7 mm is the fixed point's; Anderson's and plain ICP's iterations creep on a flat
#: objective (a bumpy ellipsoid's, tests), where such a gain can come 0.5 deg short of it.
REFINE_TOLERANCE_MM = {"lm": 1e-7, "anderson": 1e-9, "plain": 1e-9}


def refine_similarity(source: trimesh.Trimesh | np.ndarray, target: trimesh.Trimesh, *,
                      n_samples: int = 5000, seed: int = 0, scale: bool = True,
                      trim_fraction: float = 0.05, max_iterations: int = 500,
                      tolerance_mm: float | None = None, solver: str = "lm") -> Alignment:
    """The LOCAL similarity that takes `source` onto `target`: ICP from the prediction's own pose
    ('own pose'), or from its own rotation and scale with the centroids matched ('own rotation'),
    whichever scores better, run to the trimmed ICP's fixed point. Parameters as
    `align_similarity`, but `tolerance_mm` defaults to the solver's (`REFINE_TOLERANCE_MM`).

    The defaults converge: the aligned score and the pose error are the fixed point's, not where a
    looser stop happened to leave the iteration. A badly fitting prediction has a flat trimmed
    objective, where plain ICP stopped by an RMS change under 1e-5 mm lay up to 0.05 mm of aligned
    RMSD and 2 degrees of rotation short of the fixed point (nightly cases, bench/metrics.py);
    Levenberg-Marquardt (`lm_icp`, the default `solver`) reaches it in 8-17 steps, Anderson
    acceleration (`solver="anderson"`) to within 0.025 mm in 46-117 iterations. The stop at a
    trimmed-RMS gain under 1e-7 mm (Levenberg-Marquardt's default `tolerance_mm`) rather than 1e-9
    moved the nightly suite's 18
    aligned scores by at most 3e-5 mm (RMSD), 1.3e-4 mm (HD) and 0.002 deg, and saved a fifth of
    the evaluation's closest-point queries.

    Returns
    -------
    Alignment

    Raises
    ------
    InputError
        If either input is empty or non-finite, or an option is out of range.
    """
    if tolerance_mm is None:
        if solver not in REFINE_TOLERANCE_MM:
            raise InputError(f"solver {solver!r} is not one of {', '.join(SOLVERS)}")
        tolerance_mm = REFINE_TOLERANCE_MM[solver]
    problem = _problem(source, target, n_samples=n_samples, seed=seed, trim_fraction=trim_fraction)
    shift = problem.target_points.mean(axis=0) - problem.points.mean(axis=0)
    starts = {"own pose": Similarity.identity(), "own rotation": Similarity(1.0, np.eye(3), shift)}
    return _best(problem, starts, scale=scale, trim_fraction=trim_fraction,
                 max_iterations=max_iterations, tolerance_mm=tolerance_mm, solver=solver)


def align_similarity(source: trimesh.Trimesh | np.ndarray, target: trimesh.Trimesh, *,
                     n_samples: int = 5000, seed: int = 0, scale: bool = True,
                     trim_fraction: float = 0.05, max_iterations: int = 200,
                     tolerance_mm: float = 1e-6, also: dict[str, Similarity] | None = None,
                     solver: str = "lm", screen_keep: int | None = 4) -> Alignment:
    """The GLOBAL similarity that takes `source` onto the surface of `target`, from any pose (the
    shape-only score; see the module docstring).

    Parameters
    ----------
    source : trimesh.Trimesh or (n, 3) float
        The prediction: a mesh (sampled area-uniformly) or a point cloud.
    target : trimesh.Trimesh
        The ground-truth surface.
    n_samples : int
        Source samples used by ICP.
    seed : int
        Seed of the source sampling.
    scale : bool
        Estimate the scale (similarity); False gives a rigid alignment.
    trim_fraction : float
        Fraction of the worst correspondences left out of each update, in [0, 0.5).
    max_iterations : int
        Iteration limit of the final ICP.
    tolerance_mm : float
        Convergence: change of the trimmed RMS between iterations.
    also : dict of str to Similarity, optional
        More starts (a local refinement already found, say: when it wins, the final ICP from it
        converges at once).
    solver : {'lm', 'anderson', 'plain'}
        How the final ICP reaches its fixed point: Levenberg-Marquardt (`lm_icp`), Anderson-
        accelerated or plain ICP (`icp`).
    screen_keep : int or None
        Starts kept after the cheap screening for the coarse ICP; None: every start gets it (the
        exhaustive search, about 5x the coarse work).

    Returns
    -------
    Alignment

    Raises
    ------
    InputError
        If either input is empty or non-finite, or an option is out of range.
    """
    problem = _problem(source, target, n_samples=n_samples, seed=seed, trim_fraction=trim_fraction)
    points, target_points = problem.points, problem.target_points
    src_c, tgt_c = points.mean(axis=0), target_points.mean(axis=0)
    ratio = 1.0
    if scale:
        ratio = float(np.sqrt(np.mean(np.sum((target_points - tgt_c) ** 2, 1)) /
                              np.mean(np.sum((points - src_c) ** 2, 1))))

    rotations: dict[str, np.ndarray] = {}
    for quarter in range(4):  # the prediction's own rotation, and quarter turns about Z
        a = np.pi / 2 * quarter
        rotations[f"own+{90 * quarter}z"] = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0],
                                                      [0, 0, 1]])
    # the principal axes give the crown's height axis (the minor one) well, its in-plane axes
    # poorly (a lower molar is nearly as long as wide): the minor axes matched both ways up, then
    # eight turns about the ground truth's minor axis
    axes_s, axes_t = _principal_axes(points), _principal_axes(target_points)
    if np.linalg.det(axes_s) * np.linalg.det(axes_t) < 0:
        axes_s = axes_s * np.array([1.0, 1.0, -1.0])
    minor = axes_t[:, 2]
    for up, signs in (("up", (1, 1, 1)), ("down", (1, -1, -1))):
        matched = axes_t @ (axes_s * np.array(signs, dtype=float)).T
        for eighth in range(8):
            turn = _axis_angle(minor, np.pi / 4 * eighth)
            rotations[f"pca-{up}+{45 * eighth}"] = turn @ matched
    starts = {name: Similarity(ratio, rotation, tgt_c - ratio * rotation @ src_c)
              for name, rotation in rotations.items()}
    starts.update(also or {})
    best = _best(problem, starts, scale=scale, trim_fraction=trim_fraction,
                 max_iterations=max_iterations, tolerance_mm=tolerance_mm, solver=solver,
                 screen_keep=screen_keep if screen_keep is not None else len(starts))
    # a converged alignment given in `also` is kept when the search's winner is no better on every
    # sample (the coarse ranking uses a subsample)
    score = problem.score(best.transform, trim_fraction)
    for name, transform in (also or {}).items():
        if problem.score(transform, trim_fraction) <= score:
            refined, rmse, iterations, converged = _final(
                problem, transform, solver=solver, scale=scale, max_iterations=max_iterations,
                trim_fraction=trim_fraction, tolerance_mm=tolerance_mm)
            best = Alignment(refined, rmse, iterations, name, converged)
            score = problem.score(refined, trim_fraction)
    return best
