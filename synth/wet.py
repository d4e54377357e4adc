"""Wet surface geometry: the saliva film (a thickness that pools in concavities) and saliva droplets
(small smooth bumps) over the target tooth, as the *rendered* surface. This module does not know
Mitsuba; `synth.scene` calls `wet_surface` and `synth.render` renders what it returns.

Ground truth with a wet surface
-------------------------------
- tooth.ply stays the enamel surface (the teeth source's mesh): what a reconstruction is scored
  against, since the saliva is not part of the tooth.
- image.png, diffuse.png, highlight.png, depth.exr, normals.exr, labels.png and mask.png come from
  the rendered, wet surface: the first surface a camera ray meets. Depth and normals therefore lie on
  the saliva where there is some; they differ from tooth.ply by at most the film plus the tallest
  droplet, which scene.json records (``wetness.generated.displacement_max_mm``). With the defaults (no film,
  no droplets) the rendered surface *is* the enamel mesh and every file is as without this module.

Film model (``film_thickness_mm`` t, ``film_pool_factor`` k, ``film_meniscus_mm`` rho)
---------------------------------------------------------------------------------------
A film of thickness t covers the tooth, and liquid pools where the surface is concave on a scale
finer than rho (fissures, pits): the liquid surface there is the surface's *morphological closing*
by a ball of radius rho, the boundary of what a ball of radius rho rolled over the outside cannot
reach. Per enamel vertex v (unit normal n)::

    free centres  C = {p_j + rho n_j : no vertex closer to it than rho}   (balls resting on the surface,
                  p_j the vertices and face centroids, n_j their normals)
    pool depth    g = min(dist(v, C) - rho, k t)                           (0 where a ball touches v)
    wet vertex    w = v + (t + g) u,   u = unit vector from v to its nearest free centre

On a plane and on convex or gently curved parts (radius of curvature >= rho) a ball touches every
vertex, u = n, g = 0 and the surface is offset by exactly t. At the bottom of a V-groove whose walls rise at
phi from the horizontal, the ball rests on both walls and ``g = min(rho (1 / cos(phi) - 1), k t)``.
Uncapped, w lies on the closing offset outwards by t (a sphere of radius rho - t about the free
centre); moving each vertex straight towards its ball's centre, not along n, keeps the two walls of
a groove from crossing. The discrete free centres make g exact to within about one edge length. It is a geometric model of capillary pooling, not a fluid simulation (no gravity, no
volume conservation). Only the target tooth is wetted.

Droplets (``droplets_per_mm2``, ``droplet_radius_mm`` = [lo, hi], ``droplet_height_ratio``)
-----------------------------------------------------------------------------------------
Centres: a Poisson number of points, mean ``droplets_per_mm2 * A`` with A the area of the faces
whose normal lies within ``droplet_max_tilt_deg`` of +Z (the occlusal-facing part, tooth frame),
uniform over that area, on the film surface. Footprint radius a ~ U(lo, hi) per drop, height
``h = droplet_height_ratio * a``. Each vertex within a (Euclidean distance r from the centre, on
the drop's side: vertex normal . drop normal > 0) moves along its vertex normal by the profile

- ``cap`` (a sessile drop, a spherical cap of contact angle 2 atan(h / a)):
  ``sqrt(R^2 - r^2) - (R - h)``, ``R = (a^2 + h^2) / (2 h)``;
- ``cos2`` (a C1 bump): ``h cos^2(pi r / (2 a))``;

and 0 beyond a; overlapping drops take the larger height (they merge). Before displacing, the faces
near each drop are refined (red-green: split 1-to-4, with their neighbours split 1-to-2 so the mesh
stays closed) until their edges are at most a / 4, so even a 0.2 mm mesh resolves a 0.1 mm drop.

Optics
------
A drop or a pool is all liquid, so the film's optical weight (`synth.materials`: the clearcoat
lobe, whose strength stands for ``saliva_coverage``) is raised to full coverage there: per vertex
``coverage + (1 - coverage) * liquid`` with liquid = 1 inside a drop's footprint and
``clip(g / t, 0, 1)`` on the film (1 where a pool is at least as deep as the base film).
diffuse.png switches that lobe off like every other specular lobe, so it shows the diffuse shading
of the wet surface's shape and highlight.png marks the drops' highlights as it marks any other.
The sss preset renders the wet surface as the enamel boundary (it has no film lobe).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import trimesh

from synth.core.errors import InputError

__all__ = ["Droplets", "WetSurface", "droplet_profile", "Film", "saliva_film", "sample_droplets",
           "refine_near", "apply_droplets", "wet_surface", "wetness_enabled"]

_MAX_FILM_ROUNDS = 2000
_MAX_REFINE_LEVELS = 5


@dataclass
class Droplets:
    """Saliva droplets on a surface.

    Attributes
    ----------
    centres : (k, 3) float64
        Footprint centres on the surface, mm.
    normals : (k, 3) float64
        Unit surface normals at the centres.
    radii_mm : (k,) float64
        Footprint radii a.
    heights_mm : (k,) float64
        Heights h at the centres.
    """

    centres: np.ndarray
    normals: np.ndarray
    radii_mm: np.ndarray
    heights_mm: np.ndarray

    def __len__(self) -> int:
        return len(self.radii_mm)

    def record(self) -> list[dict[str, Any]]:
        """One dict per drop (scene.json), 4 decimals."""
        return [{"centre_mm": np.round(c, 4).tolist(), "radius_mm": round(float(a), 4),
                 "height_mm": round(float(h), 4)}
                for c, a, h in zip(self.centres, self.radii_mm, self.heights_mm)]


@dataclass
class Film:
    """A saliva film over a surface of n vertices.

    Attributes
    ----------
    vertices : (n, 3) float64
        The film's surface (the wet vertices, same faces as the enamel), mm.
    thickness_mm : (n,) float64
        Film thickness t + g at each vertex.
    pool_mm : (n,) float64
        Pool depth g beyond the base film, in [0, k t].
    """

    vertices: np.ndarray
    thickness_mm: np.ndarray
    pool_mm: np.ndarray


@dataclass
class WetSurface:
    """The rendered (wet) surface of a tooth.

    Attributes
    ----------
    mesh : trimesh.Trimesh
        The wet surface, mm (the enamel mesh itself when wetness is off).
    colors : (n, 3) float32
        Linear vertex albedo (the enamel's, interpolated onto refined vertices).
    liquid : (n,) float32
        Share of the vertex covered by liquid beyond the material's saliva_coverage, in [0, 1].
    film_mm : (n,) float64
        Film thickness at each vertex (before droplets).
    displacement_mm : (n,) float64
        Distance of each vertex from where it lies on the enamel surface (film plus drop; for
        vertices added by refinement, from the enamel's interpolated position).
    droplets : Droplets
    params : dict
        The resolved wetness parameters it was made with.
    seed : int
        Seed of the droplet generator.
    """

    mesh: trimesh.Trimesh
    colors: np.ndarray
    liquid: np.ndarray
    film_mm: np.ndarray
    displacement_mm: np.ndarray
    droplets: Droplets
    params: dict = field(default_factory=dict)
    seed: int = 0

    def record(self) -> dict[str, Any]:
        """What scene.json keeps: the drops, the film's extremes, the largest displacement."""
        film, moved = self.film_mm, self.displacement_mm
        return {"droplets": self.droplets.record(), "droplet_count": len(self.droplets),
                "film_min_mm": round(float(film.min()), 5) if len(film) else 0.0,
                "film_max_mm": round(float(film.max()), 5) if len(film) else 0.0,
                "displacement_max_mm": round(float(moved.max()), 5) if len(moved) else 0.0,
                "vertices": len(self.mesh.vertices)}


def wetness_enabled(wetness: dict[str, Any]) -> bool:
    """Whether resolved wetness parameters change the surface (a film or droplets)."""
    return wetness["film_thickness_mm"] > 0 or wetness["droplets_per_mm2"] > 0


def droplet_profile(r: np.ndarray, radius_mm: float | np.ndarray, height_mm: float | np.ndarray, *,
                    profile: str = "cap") -> np.ndarray:
    """Height of a droplet at distance `r` from its centre.

    Parameters
    ----------
    r : (n,) float
        Distances from the centre, mm.
    radius_mm, height_mm : float or (n,) float
        Footprint radius a > 0 and centre height h >= 0.
    profile : {'cap', 'cos2'}
        Spherical cap (sessile drop) or ``h cos^2(pi r / 2a)``.

    Returns
    -------
    (n,) float64
        h at r = 0, 0 for r >= a.

    Raises
    ------
    InputError
        On an unknown profile.
    """
    r = np.abs(np.asarray(r, np.float64))
    a = np.broadcast_to(np.asarray(radius_mm, np.float64), r.shape)
    h = np.broadcast_to(np.asarray(height_mm, np.float64), r.shape)
    inside = r < a
    if profile == "cos2":
        z = h * np.cos(np.pi * np.minimum(r / np.maximum(a, 1e-12), 1.0) / 2) ** 2
    elif profile == "cap":
        R = (a * a + h * h) / np.maximum(2 * h, 1e-12)
        z = np.sqrt(np.maximum(R * R - np.minimum(r, a) ** 2, 0)) - (R - h)
        z = np.where(h > 0, z, 0.0)
    else:
        raise InputError(f"wetness.droplet_profile {profile!r} is unknown; expected 'cap' or 'cos2'")
    return np.where(inside, np.maximum(z, 0.0), 0.0)


def saliva_film(mesh: trimesh.Trimesh, *, thickness_mm: float, pool_factor: float = 4.0,
                meniscus_mm: float = 0.3) -> Film:
    """The saliva film of the module docstring's film model over `mesh`.

    Parameters
    ----------
    mesh : trimesh.Trimesh
        The enamel surface (n vertices), outward normals, mm.
    thickness_mm : float
        Base film thickness t >= 0 (0: no film; the vertices are returned unchanged).
    pool_factor : float
        Pools are at most ``pool_factor * t`` deep on top of the base film.
    meniscus_mm : float
        Radius rho of the closing ball: the liquid bridges concavities narrower than about 2 rho.

    Returns
    -------
    Film

    Raises
    ------
    InputError
        If a parameter is negative or the meniscus radius is not positive.
    """
    from scipy.spatial import cKDTree

    for name, value in (("film_thickness_mm", thickness_mm), ("film_pool_factor", pool_factor)):
        if value < 0:
            raise InputError(f"wetness.{name} = {value}: expected 0 or more")
    if meniscus_mm <= 0:
        raise InputError(f"wetness.film_meniscus_mm = {meniscus_mm}: expected more than 0")
    V = np.asarray(mesh.vertices, np.float64)
    n = len(V)
    pool = np.zeros(n)
    if thickness_mm == 0 or n == 0:
        return Film(V.copy(), np.full(n, float(thickness_mm)), pool)
    N = np.asarray(mesh.vertex_normals, np.float64)
    rho = float(meniscus_mm)
    # balls resting on the vertices and on the face centroids (twice as many: g is closer to exact)
    centres = np.r_[V + rho * N, np.asarray(mesh.triangles_center) + rho * np.asarray(mesh.face_normals)]
    # a ball resting on a vertex is free if no vertex lies inside it (vertices lie on the surface,
    # so this misses only intrusions between vertices, by less than edge^2 / 8 rho)
    nearest, _ = cKDTree(V).query(centres)
    free = centres[nearest >= rho * (1 - 1e-6)]
    if len(free):
        distance, index = cKDTree(free).query(V)
        depth = np.maximum(distance - rho, 0.0)
        pool = np.minimum(depth, pool_factor * thickness_mm)
        toward = free[index] - V
        toward /= np.maximum(np.linalg.norm(toward, axis=1, keepdims=True), 1e-12)
        # where a ball touches the vertex the nearest free centre is its own: toward = n exactly
        toward = np.where((depth == 0)[:, None], N, toward)
    else:
        toward = N
    W = V + (thickness_mm + pool)[:, None] * toward
    return Film(W, thickness_mm + pool, pool)


def sample_droplets(mesh: trimesh.Trimesh, *, per_mm2: float, radius_mm: tuple[float, float],
                    height_ratio: float, max_tilt_deg: float = 60.0,
                    rng: np.random.Generator) -> Droplets:
    """Droplet centres, radii and heights on the occlusal-facing part of `mesh` (module docstring).

    Parameters
    ----------
    mesh : trimesh.Trimesh
        The surface the drops sit on (tooth frame: +Z occlusal), mm.
    per_mm2 : float
        Mean number of drops per mm^2 of occlusal-facing area.
    radius_mm : (2,) float
        [lo, hi] of the footprint radius, 0 < lo <= hi.
    height_ratio : float
        h / a, >= 0.
    max_tilt_deg : float
        Faces whose normal is within this angle of +Z count as occlusal-facing.
    rng : numpy.random.Generator

    Returns
    -------
    Droplets

    Raises
    ------
    InputError
        On a negative density or ratio, or a radius range that is not 0 < lo <= hi.
    """
    lo, hi = (float(x) for x in radius_mm)
    if per_mm2 < 0:
        raise InputError(f"wetness.droplets_per_mm2 = {per_mm2}: expected 0 or more")
    if height_ratio < 0:
        raise InputError(f"wetness.droplet_height_ratio = {height_ratio}: expected 0 or more")
    if not 0 < lo <= hi:
        raise InputError(f"wetness.droplet_radius_mm = [{lo}, {hi}]: expected [low, high] with "
                         "0 < low <= high")
    normals = np.asarray(mesh.face_normals, np.float64)
    faces = np.flatnonzero(normals[:, 2] >= math.cos(math.radians(max_tilt_deg)))
    areas = np.asarray(mesh.area_faces, np.float64)[faces]
    total = float(areas.sum())
    count = int(rng.poisson(per_mm2 * total)) if total > 0 else 0
    if count == 0:
        empty = np.zeros((0, 3))
        return Droplets(empty, empty.copy(), np.zeros(0), np.zeros(0))
    chosen = faces[rng.choice(len(faces), size=count, p=areas / total)]
    u, v = rng.random(count), rng.random(count)
    su = np.sqrt(u)
    bary = np.c_[1 - su, su * (1 - v), su * v]
    tri = np.asarray(mesh.vertices, np.float64)[mesh.faces[chosen]]
    centres = np.einsum("kj,kjd->kd", bary, tri)
    vn = np.asarray(mesh.vertex_normals, np.float64)[mesh.faces[chosen]]
    n = np.einsum("kj,kjd->kd", bary, vn)
    n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
    radii = rng.uniform(lo, hi, size=count)
    return Droplets(centres, n, radii, height_ratio * radii)


def _split(vertices: np.ndarray, faces: np.ndarray, attributes: dict[str, np.ndarray],
           split: np.ndarray) -> tuple[np.ndarray, np.ndarray, dict[str, np.ndarray]]:
    """Red-green refinement: faces in `split` (and any face with two split edges) 1-to-4, faces
    with one split edge 1-to-2; orientation kept, no T-junctions."""
    m = len(faces)
    half = np.sort(faces[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1)
    keys, inverse = np.unique(half[:, 0] * len(vertices) + half[:, 1], return_inverse=True)
    edges = np.c_[keys // len(vertices), keys % len(vertices)]
    face_edges = inverse.reshape(m, 3)  # edge k of a face joins its corners k and k+1
    marked = np.zeros(len(edges), bool)
    marked[face_edges[split].ravel()] = True
    while True:
        two = marked[face_edges].sum(axis=1) == 2
        if not two.any():
            break
        marked[face_edges[two].ravel()] = True
    ids = np.full(len(edges), -1, np.int64)
    ids[marked] = len(vertices) + np.arange(marked.sum())
    e = edges[marked]
    vertices = np.r_[vertices, (vertices[e[:, 0]] + vertices[e[:, 1]]) / 2]
    attributes = {k: np.r_[a, (a[e[:, 0]] + a[e[:, 1]]) / 2] for k, a in attributes.items()}
    count = marked[face_edges].sum(axis=1)
    keep = faces[count == 0]
    red = count == 3
    a, b, c = faces[red].T
    mab, mbc, mca = ids[face_edges[red]].T
    reds = np.c_[a, mab, mca, mab, b, mbc, mca, mbc, c, mab, mbc, mca].reshape(-1, 3)
    green = np.flatnonzero(count == 1)
    k = np.argmax(marked[face_edges[green]], axis=1)  # the split edge: corners k, k+1
    rows = green[:, None]
    order = (k[:, None] + np.arange(3)) % 3
    f = faces[rows, order]  # rotated so the split edge is (f0, f1)
    mid = ids[face_edges[green, k]]
    greens = np.c_[f[:, 0], mid, f[:, 2], mid, f[:, 1], f[:, 2]].reshape(-1, 3)
    return vertices, np.r_[keep, reds, greens], attributes


def refine_near(mesh: trimesh.Trimesh, centres: np.ndarray, radii_mm: np.ndarray, *,
                attributes: dict[str, np.ndarray] | None = None,
                edge_fraction: float = 0.25) -> tuple[trimesh.Trimesh, dict[str, np.ndarray]]:
    """Refine the faces near each drop until their edges are at most ``edge_fraction * a``.

    Parameters
    ----------
    mesh : trimesh.Trimesh
    centres : (k, 3) float
    radii_mm : (k,) float
    attributes : dict of (n, ...) arrays, optional
        Vertex attributes, linearly interpolated onto new vertices.
    edge_fraction : float
        Target longest edge as a fraction of the drop's radius.

    Returns
    -------
    (trimesh.Trimesh, dict)
        The refined mesh (still closed if `mesh` was) and its attributes.
    """
    from scipy.spatial import cKDTree

    V = np.asarray(mesh.vertices, np.float64)
    F = np.asarray(mesh.faces, np.int64)
    attrs = {k: np.asarray(v) for k, v in (attributes or {}).items()}
    if len(centres) == 0:
        return mesh, attrs
    centres = np.asarray(centres, np.float64)
    radii = np.asarray(radii_mm, np.float64)
    for _ in range(_MAX_REFINE_LEVELS):
        tri = V[F]
        longest = np.linalg.norm(tri - np.roll(tri, 1, axis=1), axis=2).max(axis=1)
        centroid = tri.mean(axis=1)
        tree = cKDTree(centroid)
        split = np.zeros(len(F), bool)
        for c, a in zip(centres, radii):
            near = np.asarray(tree.query_ball_point(c, a + longest.max()), np.int64)
            if len(near) == 0:
                continue
            d = np.linalg.norm(centroid[near] - c, axis=1)
            split[near[(d < a + longest[near]) & (longest[near] > edge_fraction * a)]] = True
        if not split.any():
            break
        V, F, attrs = _split(V, F, attrs, split)
    return trimesh.Trimesh(V, F, process=False), attrs


def apply_droplets(mesh: trimesh.Trimesh, droplets: Droplets, *,
                   profile: str = "cap") -> tuple[trimesh.Trimesh, np.ndarray, np.ndarray]:
    """Displace the vertices of `mesh` along its vertex normals by the drops' profiles.

    Parameters
    ----------
    mesh : trimesh.Trimesh
        Fine enough near the drops (`refine_near`).
    droplets : Droplets
    profile : {'cap', 'cos2'}

    Returns
    -------
    (trimesh.Trimesh, (n,) float64, (n,) bool)
        The displaced mesh (same faces), the height added per vertex, and which vertices lie inside a
        drop's footprint.
    """
    from scipy.spatial import cKDTree

    V = np.asarray(mesh.vertices, np.float64)
    N = np.asarray(mesh.vertex_normals, np.float64)
    height = np.zeros(len(V))
    inside = np.zeros(len(V), bool)
    if len(droplets) == 0:
        return mesh, height, inside
    tree = cKDTree(V)
    for c, n, a, h in zip(droplets.centres, droplets.normals, droplets.radii_mm, droplets.heights_mm):
        near = np.asarray(tree.query_ball_point(c, a), np.int64)
        if len(near) == 0:
            continue
        near = near[N[near] @ n > 0]  # the drop's side of a thin wall only
        r = np.linalg.norm(V[near] - c, axis=1)
        np.maximum.at(height, near, droplet_profile(r, a, h, profile=profile))
        inside[near[r < a]] = True
    return trimesh.Trimesh(V + height[:, None] * N, mesh.faces, process=False), height, inside


def wet_surface(tooth: trimesh.Trimesh, colors: np.ndarray, wetness: dict[str, Any], *,
                rng: np.random.Generator, seed: int = 0) -> WetSurface:
    """The rendered surface of a wet tooth: film (pooling), then droplets (module docstring).

    Parameters
    ----------
    tooth : trimesh.Trimesh
        The enamel surface, tooth frame (+Z occlusal), mm.
    colors : (n, 3) float32
        Its vertex albedo.
    wetness : dict
        Resolved `synth.scene_config.WetnessConfig` parameters.
    rng : numpy.random.Generator
        Draws the droplets.
    seed : int
        Recorded in the result (the seed `rng` was made from).

    Returns
    -------
    WetSurface
        `mesh` is `tooth` itself when there is neither film nor droplets.

    Raises
    ------
    InputError
        On a negative parameter (see `saliva_film`, `sample_droplets`).
    """
    n = len(tooth.vertices)
    t = float(wetness["film_thickness_mm"])
    film = saliva_film(tooth, thickness_mm=t, pool_factor=float(wetness["film_pool_factor"]),
                       meniscus_mm=float(wetness["film_meniscus_mm"]))
    empty = Droplets(np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0), np.zeros(0))
    if not wetness_enabled(wetness):
        return WetSurface(tooth, colors, np.zeros(n, np.float32), film.thickness_mm,
                          np.zeros(n), empty, dict(wetness), seed)
    liquid = np.clip(film.pool_mm / t, 0, 1) if t > 0 else np.zeros(n)
    mesh = trimesh.Trimesh(film.vertices, tooth.faces, process=False) if t > 0 else tooth
    drops = sample_droplets(mesh, per_mm2=float(wetness["droplets_per_mm2"]),
                            radius_mm=tuple(wetness["droplet_radius_mm"]),
                            height_ratio=float(wetness["droplet_height_ratio"]),
                            max_tilt_deg=float(wetness["droplet_max_tilt_deg"]), rng=rng)
    attrs = {"colors": np.asarray(colors, np.float64), "liquid": liquid,
             "film": film.thickness_mm, "enamel": np.asarray(tooth.vertices, np.float64)}
    mesh, attrs = refine_near(mesh, drops.centres, drops.radii_mm, attributes=attrs)
    mesh, _, inside = apply_droplets(mesh, drops, profile=str(wetness["droplet_profile"]))
    liquid = np.where(inside, 1.0, attrs["liquid"])
    moved = np.linalg.norm(np.asarray(mesh.vertices) - attrs["enamel"], axis=1)
    return WetSurface(mesh, attrs["colors"].astype(np.float32), liquid.astype(np.float32),
                      attrs["film"], moved, drops, dict(wetness), seed)
