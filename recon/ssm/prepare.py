"""Library-member preparation: normalise, occlusal subset, FPS point set, screened Poisson surface.

The seed paper's "Template construction" steps before registration: each homologous sample is put
in pose and scale (s = L0 / L), its occlusal part (z >= Z_th) is sampled (20,000 area-uniform
points), reduced by farthest-point sampling to M = 2000 points with normals, and rebuilt as a
regular mesh by screened Poisson reconstruction (Open3D, octree depth 8). Poisson closes the surface,
so the result is cropped back to the sampled region: vertices farther than `crop_mm` from every
sample point, or below Z_th minus half a point spacing, are dropped with their faces, and only the
largest connected component is kept.

References
----------
Seed paper, Methods, "Template construction".
Kazhdan M, Hoppe H. Screened Poisson surface reconstruction. ACM TOG 2013.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import trimesh
from scipy.spatial import cKDTree

from recon.ssm.normalize import Normalized, occlusal_point_set
from synth.core.errors import InputError

__all__ = ["PreparedMember", "prepare_member", "poisson_surface"]


@dataclass(eq=False)
class PreparedMember:
    """One library member ready for registration.

    Attributes
    ----------
    name : str
        The member's name (file name or source spec and seed).
    mesh : trimesh.Trimesh
        The cropped Poisson surface of the occlusal region, normalised frame, mm.
    points : (m, 3) float64
        The farthest-point occlusal samples the surface was rebuilt from.
    normals : (m, 3) float64
        Their unit normals.
    z_th : float
        Occlusal threshold in the normalised frame, mm.
    z_method : str
        'contour' or 'percentile': how `z_th` was found.
    normalized : Normalized
        The pose and scale normalisation (its `transform` maps input to normalised coordinates).
    spacing_mm : float
        Median nearest-neighbour distance of `points`.
    """

    name: str
    mesh: trimesh.Trimesh
    points: np.ndarray
    normals: np.ndarray
    z_th: float
    z_method: str
    normalized: Normalized
    spacing_mm: float


def poisson_surface(points: np.ndarray, normals: np.ndarray, *, depth: int = 8,
                    crop_mm: float | None = None, z_min: float | None = None,
                    name: str = "points") -> trimesh.Trimesh:
    """Screened Poisson surface of oriented points, cropped to the sampled region.

    Parameters
    ----------
    points : (m, 3) float
        Samples, mm.
    normals : (m, 3) float
        Their outward unit normals.
    depth : int, keyword-only
        Octree depth (the paper: 8).
    crop_mm : float, keyword-only
        Keep vertices within this distance of a sample; default 1.5 times the median sample spacing.
    z_min : float, keyword-only
        Also drop vertices below this height.
    name : str, keyword-only
        Named in error messages.

    Returns
    -------
    trimesh.Trimesh
        The largest connected component of the cropped surface.

    Raises
    ------
    InputError
        If there are fewer than 10 points, the arrays disagree, or nothing is left after cropping.
    """
    import open3d as o3d

    pts = np.asarray(points, dtype=np.float64)
    nrm = np.asarray(normals, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3 or len(pts) < 10 or nrm.shape != pts.shape \
            or not np.isfinite(pts).all() or not np.isfinite(nrm).all():
        raise InputError(f"{name}: points {pts.shape} and normals {nrm.shape}; expected matching finite "
                         "(m, 3) arrays with m >= 10")
    tree = cKDTree(pts)
    spacing = float(np.median(tree.query(pts, k=2)[0][:, 1]))
    crop = 1.5 * spacing if crop_mm is None else float(crop_mm)
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
    cloud.normals = o3d.utility.Vector3dVector(nrm)
    with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):
        surface, _ = o3d.geometry.TriangleMesh.create_from_point_cloud_poisson(cloud, depth=int(depth))
    v = np.asarray(surface.vertices)
    f = np.asarray(surface.triangles)
    keep = tree.query(v)[0] <= crop
    if z_min is not None:
        keep &= v[:, 2] >= z_min
    f = f[keep[f].all(axis=1)]
    if len(f) == 0:
        raise InputError(f"{name}: the Poisson surface has no face within {crop:.3f} mm of the samples; "
                         "expected a surface sample of a tooth (check the mesh and its units)")
    mesh = trimesh.Trimesh(v, f, process=True)
    parts = mesh.split(only_watertight=False)
    if len(parts) > 1:
        mesh = max(parts, key=lambda p: p.area)
    return mesh


def prepare_member(mesh: trimesh.Trimesh, *, l0_mm: float, name: str, z_method: str = "contour",
                   percentile: float = 70.0, n_samples: int = 20000, m: int = 2000,
                   depth: int = 8, seed: int = 0) -> PreparedMember:
    """Normalise one member and rebuild its occlusal surface (see the module docstring).

    Parameters
    ----------
    mesh : trimesh.Trimesh
        The member in its tooth local frame, mm.
    l0_mm : float, keyword-only
        The library's mean AABB diagonal L0.
    name : str, keyword-only
        Named in errors.
    z_method, percentile : keyword-only
        Z_th method ('contour', the paper's single-contour height, or 'percentile').
    n_samples, m : int, keyword-only
        Surface samples drawn and points kept by farthest-point sampling.
    depth : int, keyword-only
        Poisson octree depth.
    seed : int, keyword-only
        Seed of the surface sampling.

    Returns
    -------
    PreparedMember

    Raises
    ------
    InputError
        If the mesh is empty or degenerate, or a step fails; the message names the member.
    """
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0 or len(mesh.vertices) < 4:
        raise InputError(f"library member {name}: the mesh is empty; expected a tooth surface mesh")
    if not np.isfinite(mesh.vertices).all() or float(mesh.area) <= 1e-9 \
            or np.linalg.matrix_rank(mesh.vertices - mesh.vertices.mean(0), tol=1e-9) < 3:
        raise InputError(f"library member {name}: the mesh is degenerate (non-finite, zero area or "
                         "flat); expected a closed tooth crown surface, mm")
    try:
        ps = occlusal_point_set(mesh, l0_mm=l0_mm, n_samples=n_samples, m=m, z_method=z_method,
                                percentile=percentile, seed=seed)
    except InputError as error:
        raise InputError(f"library member {name}: {error}") from None
    spacing = float(np.median(cKDTree(ps.points).query(ps.points, k=2)[0][:, 1]))
    surface = poisson_surface(ps.points, ps.normals, depth=depth, z_min=ps.z_th - 0.5 * spacing,
                              name=f"library member {name}")
    return PreparedMember(name=name, mesh=surface, points=ps.points, normals=ps.normals, z_th=ps.z_th,
                          z_method=z_method, normalized=ps.normalized, spacing_mm=spacing)
