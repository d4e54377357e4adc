"""SSM construction: reference choice, curvature-adaptive NICP of the reference to every member, PCA.

References
----------
Seed paper, Methods, "Template construction" (reference S_ref chosen at random from the library,
improved NICP, PCA x = mu + U alpha, per-vertex sigma_i of Eq. 6).
"""

from __future__ import annotations

import multiprocessing as mp
import os
import time
import warnings
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import trimesh

from recon.nicp import nicp
from recon.ssm.library import MIN_MEMBERS, Library
from recon.ssm.model import SSM, stability
from recon.ssm.normalize import library_scale
from recon.ssm.prepare import PreparedMember, prepare_member
from synth import __version__
from synth.core.errors import InputError

__all__ = ["BuildOptions", "BuildResult", "SSMBuildWarning", "build_ssm", "decimate", "pca",
           "residual_outliers", "shape_outliers"]


class SSMBuildWarning(UserWarning):
    """A library member registered badly, or a step fell back to a simpler method."""


@dataclass(frozen=True)
class BuildOptions:
    """Every option of `build_ssm` (recorded in the SSM's provenance).

    Attributes
    ----------
    seed : int
        Chooses the reference member and seeds the surface sampling.
    n_samples, m : int
        Surface samples per member and farthest-point samples kept (the paper: 20,000 and 2000).
    depth : int
        Poisson octree depth (the paper: 8).
    z_method : str
        'percentile' (default: one fixed percentile of heights per member) or 'contour' (the paper's
        single-contour Z_th; falls back to 'percentile' for the whole library, with a warning, when
        a member has no such height).
    percentile : float
    reference_vertices : int
        The reference Poisson surface is decimated to about this many vertices (default m).
    adaptive : bool
        Curvature-adaptive stiffness (False: constant, conventional NICP).
    beta : float
    stiffness : tuple of float
        NICP gamma levels, stiff to soft. Stiffer and fewer than `recon.nicp.DEFAULT_STIFFNESS`,
        with at most 3 solves per level (measurements: bench/FINDINGS.md, SSM build).
    max_iterations_per_level : int
    prealign : str
        Global ICP before the non-rigid levels ('affine', 'rigid', 'none'; `recon.nicp.nicp`).
        Default 'affine' with feature weight 0.6 mm (bench/FINDINGS.md, SSM build).
    feature_weight_mm, feature_radius_mm : float
        Feature-aware (signed-curvature) correspondences of `recon.nicp.nicp`; weight 0 turns them
        off.
    symmetric_weight : float
        Target-to-source data term of `recon.nicp.nicp` (0: off).
    mean_rerun : bool
        Register the library again with the first pass's mean as the reference.
    max_rms_mm : float
        A member whose NICP residual exceeds this, or whose inlier fraction is below
        `min_inlier_fraction`, counts as not converged (a warning; an error with `strict`).
    min_inlier_fraction : float
    outlier_mads : float
        A member whose NICP residual exceeds the library's median by more than this many robust
        standard deviations (1.4826 MAD) and `outlier_floor_mm` registered badly: it is reported
        (`residual_outliers`; a warning and ``provenance['outliers']``), not removed.
    outlier_floor_mm : float
        Residuals up to this are never reported (a tight library has a tiny MAD).
    shape_outlier_floor_mm : float
        A member whose registered shape lies farther from the median of the others than the
        library's median by `outlier_mads` robust standard deviations and at least this is reported
        too (`shape_outliers`): NICP follows a wrong shape (another tooth type, a crown upside
        down) closely, so a low residual alone does not clear a member.
    strict : bool
    workers : int
        Processes (default: min(2, cpu count)).
    """

    seed: int = 0
    n_samples: int = 20000
    m: int = 2000
    depth: int = 8
    z_method: str = "percentile"
    percentile: float = 70.0
    reference_vertices: int | None = None
    adaptive: bool = True
    beta: float = 2.5
    stiffness: tuple[float, ...] = (100.0, 50.0, 20.0, 10.0, 5.0)
    max_iterations_per_level: int = 3
    prealign: str = "affine"
    feature_weight_mm: float = 0.6
    feature_radius_mm: float = 0.5
    symmetric_weight: float = 0.0
    mean_rerun: bool = False
    max_rms_mm: float = 0.1
    min_inlier_fraction: float = 0.7
    outlier_mads: float = 3.0
    outlier_floor_mm: float = 0.03
    shape_outlier_floor_mm: float = 0.1
    strict: bool = False
    workers: int | None = None


@dataclass(eq=False)
class BuildResult:
    """An SSM and how it was made.

    Attributes
    ----------
    ssm : SSM
    registered : (K, n, 3) float64
        The reference registered onto every member (point-to-point correspondence).
    prepared : list of PreparedMember
    reference_index : int
        The library member used as the reference.
    reference : trimesh.Trimesh
        The reference mesh (before registration), normalised frame.
    rms_mm : (K,) float64
        NICP residual per member.
    inlier_fraction : (K,) float64
    seconds : dict
        Wall time of each stage.
    warnings : list of str
    options : BuildOptions
    outliers : list of (str, float)
        Members that registered badly (`residual_outliers`): name and NICP residual, mm RMS.
    shape_outliers : list of (str, float)
        Members whose registered shape is far from the others' (`shape_outliers`): name and mean
        vertex distance to the median of the other members, mm.
    """

    ssm: SSM
    registered: np.ndarray
    prepared: list[PreparedMember]
    reference_index: int
    reference: trimesh.Trimesh
    rms_mm: np.ndarray
    inlier_fraction: np.ndarray
    seconds: dict[str, float] = field(default_factory=dict)
    warnings: list[str] = field(default_factory=list)
    options: BuildOptions = field(default_factory=BuildOptions)
    outliers: list[tuple[str, float]] = field(default_factory=list)
    shape_outliers: list[tuple[str, float]] = field(default_factory=list)


def _robust_limit(values: np.ndarray, mads: float, floor: float) -> float:
    median = float(np.median(values))
    return max(median + mads * 1.4826 * float(np.median(np.abs(values - median))), float(floor))


def shape_outliers(registered: np.ndarray, *, mads: float = 3.0, floor_mm: float = 0.1
                   ) -> tuple[np.ndarray, np.ndarray, float]:
    """The members whose registered shape lies far from the rest of the library.

    Each member's distance is the mean vertex distance of its registration to the per-coordinate
    median of the OTHER members' registrations (so an outlier pulls neither its own reference nor,
    much, the others'); it counts when it exceeds both ``median + mads * 1.4826 * MAD`` of these
    distances and `floor_mm`.

    Parameters
    ----------
    registered : (K, n, 3) float
        The template registered onto every member (corresponding vertices), K >= 3.
    mads, floor_mm : float, keyword-only

    Returns
    -------
    indices : (k,) int64
        The outliers, in member order.
    distances_mm : (K,) float64
        Every member's distance to the median of the others.
    limit_mm : float

    Raises
    ------
    InputError
        If `registered` is not (K, n, 3) with K >= 3 and finite, or `mads` or `floor_mm` is
        negative.
    """
    x = np.asarray(registered, dtype=np.float64)
    if x.ndim != 3 or x.shape[2] != 3 or len(x) < 3 or not np.isfinite(x).all():
        raise InputError(f"registered has shape {x.shape}; expected finite (K, n, 3) with K >= 3")
    if not (mads >= 0 and floor_mm >= 0):
        raise InputError(f"mads={mads!r}, floor_mm={floor_mm!r}; expected both >= 0")
    distances = np.array([np.linalg.norm(x[k] - np.median(np.delete(x, k, axis=0), axis=0),
                                         axis=1).mean() for k in range(len(x))])
    limit = _robust_limit(distances, mads, floor_mm)
    return np.flatnonzero(distances > limit), distances, limit


def residual_outliers(rms_mm: np.ndarray, *, mads: float = 3.0, floor_mm: float = 0.03
                      ) -> tuple[np.ndarray, float]:
    """The members whose registration residual is an outlier of the library's.

    A residual counts when it exceeds both ``median + mads * 1.4826 * MAD`` (1.4826 MAD estimates
    the standard deviation of normal residuals robustly, so one bad member does not hide itself)
    and `floor_mm`.

    Parameters
    ----------
    rms_mm : (K,) float
        NICP residual per member, mm RMS.
    mads : float, keyword-only
    floor_mm : float, keyword-only

    Returns
    -------
    indices : (k,) int64
        The outliers, in member order.
    limit_mm : float
        The residual above which a member counts.

    Raises
    ------
    InputError
        If `rms_mm` is empty or not finite, or `mads` or `floor_mm` is negative.
    """
    r = np.asarray(rms_mm, dtype=np.float64).ravel()
    if len(r) == 0 or not np.isfinite(r).all():
        raise InputError(f"rms_mm has {len(r)} values{'' if np.isfinite(r).all() else ', not all finite'}; "
                         "expected one finite residual per member")
    if not (mads >= 0 and floor_mm >= 0):
        raise InputError(f"mads={mads!r}, floor_mm={floor_mm!r}; expected both >= 0")
    limit = _robust_limit(r, mads, floor_mm)
    return np.flatnonzero(r > limit), limit


def decimate(mesh: trimesh.Trimesh, n_vertices: int) -> trimesh.Trimesh:
    """Quadric-error decimation (Open3D) to about `n_vertices` vertices, largest component kept.

    Parameters
    ----------
    mesh : trimesh.Trimesh
    n_vertices : int

    Returns
    -------
    trimesh.Trimesh
        `mesh` itself when it has no more than `n_vertices` vertices.
    """
    import open3d as o3d

    if len(mesh.vertices) <= n_vertices:
        return mesh
    om = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(np.asarray(mesh.vertices)),
                                   o3d.utility.Vector3iVector(np.asarray(mesh.faces)))
    # an open surface has about 2 faces per vertex
    om = om.simplify_quadric_decimation(target_number_of_triangles=int(2 * n_vertices))
    out = trimesh.Trimesh(np.asarray(om.vertices), np.asarray(om.triangles), process=True)
    parts = out.split(only_watertight=False)
    return max(parts, key=lambda p: p.area) if len(parts) > 1 else out


def pca(samples: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """PCA of corresponding shapes.

    Parameters
    ----------
    samples : (K, n, 3) float
        K shapes with point-to-point correspondence.

    Returns
    -------
    mean : (n, 3) float64
    modes : (3n, K-1) float64
        Orthonormal columns, descending variance.
    variances : (K-1,) float64
        mm^2, unbiased (divided by K - 1).
    """
    x = np.asarray(samples, dtype=np.float64).reshape(len(samples), -1)
    mean = x.mean(axis=0)
    _, s, vt = np.linalg.svd(x - mean, full_matrices=False)
    k = len(x) - 1
    return mean.reshape(-1, 3), vt[:k].T.copy(), s[:k] ** 2 / max(len(x) - 1, 1)


# ------------------------------------------------------------------------------------------------
# per-member work (module level so that worker processes can run it)

def _prepare_task(args: tuple) -> tuple[str, PreparedMember | str]:
    mesh, name, l0, opts, seed = args
    try:
        return "ok", prepare_member(mesh, l0_mm=l0, name=name, z_method=opts.z_method,
                                    percentile=opts.percentile, n_samples=opts.n_samples, m=opts.m,
                                    depth=opts.depth, seed=seed)
    except InputError as error:
        return "error", str(error)


def _register_task(args: tuple) -> tuple[np.ndarray, float, float, bool]:
    reference, target, opts = args
    res = nicp(reference, target, stiffness=opts.stiffness, beta=opts.beta, adaptive=opts.adaptive,
               max_iterations_per_level=opts.max_iterations_per_level, prealign=opts.prealign,
               feature_weight_mm=opts.feature_weight_mm, feature_radius_mm=opts.feature_radius_mm,
               symmetric_weight=opts.symmetric_weight)
    return res.vertices, res.rms_mm, res.inlier_fraction, res.converged


def _map(func: Callable, tasks: list, workers: int, tick: Callable[[], None]) -> list:
    if workers <= 1 or len(tasks) <= 1:
        out = []
        for t in tasks:
            out.append(func(t))
            tick()
        return out
    ctx = mp.get_context("fork") if "fork" in mp.get_all_start_methods() else mp.get_context()
    out: list = []
    try:
        with ProcessPoolExecutor(workers, mp_context=ctx) as pool:
            for r in pool.map(func, tasks):
                out.append(r)
                tick()
    except BrokenProcessPool:
        # a worker died (measured once: a protection fault inside Open3D in a forked worker);
        # a multiprocessing.Pool would wait for it forever; the tasks are deterministic, so the
        # ones left are run here instead, with the same results
        left = len(tasks) - len(out)
        warnings.warn(SSMBuildWarning(
            f"a worker process died after {len(out)} of {len(tasks)} tasks; running the {left} "
            "left in this process (slower, same results)"), stacklevel=3)
        for t in tasks[len(out):]:
            out.append(func(t))
            tick()
    return out


def _warn(messages: list[str], text: str) -> None:
    messages.append(text)
    warnings.warn(text, SSMBuildWarning, stacklevel=3)


def build_ssm(library: Library, *, options: BuildOptions | None = None,
              progress: Callable[[str, int, int], None] | None = None,
              prepared: list[PreparedMember] | None = None) -> BuildResult:
    """Build the SSM of a library (the seed paper's template construction).

    Steps: L0 = the library's mean AABB diagonal; every member prepared (`prepare_member`); the
    reference chosen by ``options.seed`` among the members, its Poisson surface decimated to about
    ``reference_vertices``; NICP of the reference onto every member (the reference included); PCA;
    sigma_i, sigma_norm, w_i. With ``mean_rerun`` the registration and PCA are repeated with the
    mean shape as the reference.

    Parameters
    ----------
    library : Library
    options : BuildOptions, keyword-only
    progress : callable, optional
        Called as ``progress(stage, done, total)`` with stage 'prepare', 'register' or 'rerun'.
    prepared : list of PreparedMember, keyword-only
        The members already prepared (``BuildResult.prepared`` of an earlier build of this library
        with the same preparation options): preparation is skipped, e.g. to compare registration
        options.

    Returns
    -------
    BuildResult

    Raises
    ------
    InputError
        If the library has fewer members than it needs (``library.min_members``: 5, or 3 for an
        'ios:' library), a member cannot be prepared (the message names
        it), `prepared` does not match the library, or with ``strict`` a member's NICP does not
        converge.

    Warns
    -----
    SSMBuildWarning
        A member's NICP did not converge (named), members registered badly (named with their
        residuals, `residual_outliers`), or Z_th fell back from 'contour' to 'percentile'.
    """
    opts = options or BuildOptions()
    members = library.members
    minimum = getattr(library, "min_members", MIN_MEMBERS)
    if len(members) < minimum:
        raise InputError(f"library {library.spec!r} has {len(members)} members; expected at least "
                         f"{minimum} for an SSM")
    if opts.z_method not in ("contour", "percentile"):
        raise InputError(f"z_method={opts.z_method!r}; expected 'contour' or 'percentile'")
    workers = opts.workers or min(2, os.cpu_count() or 1)
    messages: list[str] = []
    seconds: dict[str, float] = {}
    t0 = time.perf_counter()
    l0 = library_scale([m.mesh for m in members])

    def ticker(stage: str, total: int) -> Callable[[], None]:
        done = [0]

        def tick() -> None:
            done[0] += 1
            if progress is not None:
                progress(stage, done[0], total)
        return tick

    def prepare_all(o: BuildOptions) -> list:
        tasks = [(m.mesh, m.name, l0, o, o.seed + i) for i, m in enumerate(members)]
        return _map(_prepare_task, tasks, workers, ticker("prepare", len(tasks)))

    if prepared is not None:
        if [p.name for p in prepared] != [m.name for m in members]:
            raise InputError(f"prepared members {[p.name for p in prepared][:3]}... do not match "
                             f"library {library.spec!r} ({len(members)} members); pass the "
                             "`prepared` of a build of this library")
        results = [("ok", p) for p in prepared]
    else:
        results = prepare_all(opts)
    failed = [(m.name, r[1]) for m, r in zip(members, results) if r[0] == "error"]
    if failed and opts.z_method == "contour" and all("contour" in text for _, text in failed):
        _warn(messages, f"Z_th by 'contour' failed for {len(failed)} of {len(members)} members "
                        f"(first: {failed[0][1]}); using 'percentile' ({opts.percentile:g}) for the "
                        "whole library so every member is cropped alike")
        opts = BuildOptions(**{**opts.__dict__, "z_method": "percentile"})
        results = prepare_all(opts)
        failed = [(m.name, r[1]) for m, r in zip(members, results) if r[0] == "error"]
    if failed:
        raise InputError(failed[0][1] + (f" (and {len(failed) - 1} more members failed)"
                                          if len(failed) > 1 else ""))
    prepared = [r[1] for r in results]
    seconds["prepare"] = time.perf_counter() - t0

    rng = np.random.default_rng(opts.seed)
    ref_index = int(rng.integers(len(members)))
    reference = decimate(prepared[ref_index].mesh, opts.reference_vertices or opts.m)

    def register_all(ref: trimesh.Trimesh, stage: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        tasks = [(ref, p.mesh, opts) for p in prepared]
        out = _map(_register_task, tasks, workers, ticker(stage, len(tasks)))
        return (np.stack([o[0] for o in out]), np.array([o[1] for o in out]),
                np.array([o[2] for o in out]))

    t1 = time.perf_counter()
    registered, rms, inliers = register_all(reference, "register")
    template = reference
    if opts.mean_rerun:
        mean, _, _ = pca(registered)
        template = trimesh.Trimesh(mean, reference.faces, process=False)
        registered, rms, inliers = register_all(template, "rerun")
    seconds["register"] = time.perf_counter() - t1
    for p, r, f in zip(prepared, rms, inliers):
        if r > opts.max_rms_mm or f < opts.min_inlier_fraction:
            text = (f"library member {p.name}: NICP did not converge (residual {r:.3f} mm RMS, "
                    f"limit {opts.max_rms_mm:g}; inliers {f:.0%}, limit {opts.min_inlier_fraction:.0%}); "
                    "check the mesh, or remove it from the library")
            if opts.strict:
                raise InputError(text)
            _warn(messages, text)
    bad, limit = residual_outliers(rms, mads=opts.outlier_mads, floor_mm=opts.outlier_floor_mm)
    outliers = [(prepared[i].name, float(rms[i])) for i in bad]
    if outliers:
        listed = ", ".join(f"{name} ({r:.3f} mm)" for name, r in outliers)
        _warn(messages, f"{len(outliers)} of {len(members)} members registered badly (NICP "
                        f"residual above {limit:.3f} mm RMS: the median {np.median(rms):.3f} + "
                        f"{opts.outlier_mads:g} x 1.4826 MAD, at least {opts.outlier_floor_mm:g}): "
                        f"{listed}; look at them (wrong tooth, frame or scan defects) and remove "
                        "them or rebuild")
    far, shape_distance, shape_limit = shape_outliers(
        registered, mads=opts.outlier_mads, floor_mm=opts.shape_outlier_floor_mm)
    far_members = [(prepared[i].name, float(shape_distance[i])) for i in far]
    if far_members:
        listed = ", ".join(f"{name} ({d:.3f} mm)" for name, d in far_members)
        _warn(messages, f"{len(far_members)} of {len(members)} members registered far from the "
                        f"others' shapes (mean vertex distance to the median of the others above "
                        f"{shape_limit:.3f} mm: the median {np.median(shape_distance):.3f} + "
                        f"{opts.outlier_mads:g} x 1.4826 MAD, at least "
                        f"{opts.shape_outlier_floor_mm:g}): {listed}; look at them (another tooth "
                        "type, upside down, another frame) and remove them or rebuild")

    mean, modes, variances = pca(registered)
    sigma = np.sqrt(np.mean(np.sum((registered - mean) ** 2, axis=2), axis=0))
    sigma_norm, weights = stability(sigma)
    z_th = float(np.mean([p.z_th for p in prepared]))
    seconds["total"] = time.perf_counter() - t0
    provenance: dict[str, Any] = {
        "library": {**library.params, "fdi": library.fdi},
        "members": [p.name for p in prepared],
        "reference": {"index": ref_index, "name": prepared[ref_index].name,
                      "vertices": int(len(reference.vertices)), "mean_rerun": opts.mean_rerun},
        "options": {k: (list(v) if isinstance(v, tuple) else v) for k, v in opts.__dict__.items()},
        "nicp_rms_mm": [float(r) for r in rms],
        "outliers": {"limit_mm": round(float(limit), 5),
                     "members": [{"name": name, "rms_mm": r} for name, r in outliers]},
        "shape_outliers": {"limit_mm": round(float(shape_limit), 5),
                           "distance_mm": [round(float(d), 5) for d in shape_distance],
                           "members": [{"name": name, "distance_mm": d} for name, d in far_members]},
        "z_th_members": [float(p.z_th) for p in prepared],
        "warnings": messages,
        "seconds": {k: round(v, 3) for k, v in seconds.items()},
        "versions": _versions(),
    }
    ssm = SSM(fdi=library.fdi, mean=mean, modes=modes, variances=variances,
              faces=np.asarray(template.faces, dtype=np.int64), sigma=sigma, sigma_norm=sigma_norm,
              weights=weights, z_th=z_th, l0_mm=l0, provenance=provenance)
    return BuildResult(ssm=ssm, registered=registered, prepared=prepared, reference_index=ref_index,
                       reference=reference, rms_mm=rms, inlier_fraction=inliers, seconds=seconds,
                       warnings=messages, options=opts, outliers=outliers,
                       shape_outliers=far_members)


def _versions() -> dict[str, str]:
    import open3d
    import scipy

    return {"toothbench": __version__, "numpy": np.__version__, "scipy": scipy.__version__,
            "trimesh": trimesh.__version__, "open3d": open3d.__version__}
