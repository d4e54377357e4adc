"""Closest-point, distance and ray queries on a triangle mesh (Open3D's BVH).

Open3D's `RaycastingScene` works in float32. Coordinates in mm of a tooth in an arch or camera frame
lie tens of mm from the origin, where float32 resolves only about 4e-6 mm; so the scene is built
about a local origin (the centre of the mesh's bounding box), every query is shifted by it in
float64 before the cast, and every point that comes back is shifted back in float64. Results are
float64 arrays with about 1e-7 relative precision (of the mesh's size, not of its distance from the
origin).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from synth.core.errors import InputError

__all__ = ["ClosestPoints", "Surface", "surface_of"]


@dataclass(frozen=True)
class ClosestPoints:
    """The closest points of a surface to a set of query points.

    Attributes
    ----------
    points : (m, 3) float64
        Closest point on the surface to each query, mm.
    distances : (m,) float64
        Unsigned distance from each query to its closest point, mm (float64 of the two points).
    triangle_ids : (m,) int64
        Row of `Surface.faces` the closest point lies on.
    barycentric : (m, 3) float64
        Weights of the triangle's three vertices (in face order) that give `points`; they sum to 1.
    normals : (m, 3) float64
        Unit normal of that triangle (right-handed in face order); zero for a degenerate triangle.
    """

    points: np.ndarray
    distances: np.ndarray
    triangle_ids: np.ndarray
    barycentric: np.ndarray
    normals: np.ndarray


def _as_points(points: np.ndarray, what: str) -> np.ndarray:
    points = np.asarray(points, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 3:
        raise InputError(f"{what} has shape {points.shape}, expected (m, 3)")
    return points


class Surface:
    """A triangle mesh prepared for closest-point, distance and ray queries.

    Parameters
    ----------
    vertices : (n, 3) float
        Vertex positions, mm.
    faces : (f, 3) int
        Vertex indices of each triangle.

    Attributes
    ----------
    vertices : (n, 3) float64
    faces : (f, 3) int64
    origin : (3,) float64
        The local origin the float32 scene is built about (the bounding-box centre), mm.

    Raises
    ------
    InputError
        If `vertices` or `faces` is not (n, 3), there are no faces, a vertex is non-finite, or a
        face indexes a vertex that does not exist.
    """

    def __init__(self, vertices: np.ndarray, faces: np.ndarray) -> None:
        import open3d as o3d

        vertices = _as_points(vertices, "surface vertices")
        faces = np.asarray(faces)
        if faces.ndim != 2 or faces.shape[1] != 3:
            raise InputError(f"surface faces have shape {faces.shape}, expected (f, 3) triangles")
        if len(faces) == 0:
            raise InputError("the surface has no faces: give a triangle mesh to query")
        if not np.isfinite(vertices).all():
            raise InputError("the surface has non-finite vertices (NaN or inf)")
        if faces.min() < 0 or faces.max() >= len(vertices):
            raise InputError(f"surface faces index vertices {faces.min()}..{faces.max()}, but there "
                             f"are {len(vertices)} vertices")
        self._o3d = o3d
        self.vertices = vertices
        self.faces = faces.astype(np.int64)
        self.origin = 0.5 * (vertices.min(axis=0) + vertices.max(axis=0))
        self._scene = o3d.t.geometry.RaycastingScene()
        self._scene.add_triangles(
            o3d.core.Tensor(np.ascontiguousarray(vertices - self.origin, dtype=np.float32)),
            o3d.core.Tensor(np.ascontiguousarray(faces, dtype=np.uint32)))

    def _query(self, points: np.ndarray, what: str = "query points"):
        local = _as_points(points, what) - self.origin
        return self._o3d.core.Tensor(np.ascontiguousarray(local, dtype=np.float32))

    def nearest(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The closest surface point to each query and its distance: `closest`'s ``points`` and
        ``distances`` (the same values) without the triangle data, for loops such as ICP.

        Returns
        -------
        points : (m, 3) float64
        distances : (m,) float64

        Raises
        ------
        InputError
            If `points` is not (m, 3).
        """
        points, closest, _ = self._closest(points)
        return closest, np.linalg.norm(points - closest, axis=1)

    def _closest(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray, dict]:
        """The queries as float64, their closest points (float64, shifted back) and Open3D's answer."""
        points = _as_points(points, "query points")
        found = self._scene.compute_closest_points(self._query(points))
        return points, found["points"].numpy().astype(np.float64) + self.origin, found

    def closest(self, points: np.ndarray) -> ClosestPoints:
        """The closest point of the surface to each query point.

        Parameters
        ----------
        points : (m, 3) float
            Query points, mm.

        Returns
        -------
        ClosestPoints

        Raises
        ------
        InputError
            If `points` is not (m, 3).
        """
        points, closest, found = self._closest(points)
        ids = found["primitive_ids"].numpy().astype(np.int64)
        uv = found["primitive_uvs"].numpy().astype(np.float64)
        corners = self.vertices[self.faces[ids]]                       # (m, 3, 3)
        normals = np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0])
        length = np.linalg.norm(normals, axis=1, keepdims=True)
        normals = np.divide(normals, length, out=np.zeros_like(normals), where=length > 0)
        return ClosestPoints(points=closest,
                             distances=np.linalg.norm(points - closest, axis=1),
                             triangle_ids=ids,
                             barycentric=np.c_[1.0 - uv.sum(axis=1), uv],
                             normals=normals)

    def distance(self, points: np.ndarray) -> np.ndarray:
        """Unsigned distance from each point to the surface, computed by Open3D in float32 about
        `origin` (`closest` gives the float64 distance of the two points instead).

        Parameters
        ----------
        points : (m, 3) float
            Where to measure from, mm.

        Returns
        -------
        (m,) float64
            Distances, mm.

        Raises
        ------
        InputError
            If `points` is not (m, 3).
        """
        return self._scene.compute_distance(self._query(points)).numpy().astype(np.float64)

    def signed_distance(self, points: np.ndarray) -> np.ndarray:
        """(m,) float64: `distance`, negative inside; ray parity decides inside (needs a closed mesh).

        Raises
        ------
        InputError
            If `points` is not (m, 3).
        """
        return self._scene.compute_signed_distance(self._query(points)).numpy().astype(np.float64)

    def inside(self, points: np.ndarray) -> np.ndarray:
        """(m,) bool: the points inside the surface, by the ray parity `signed_distance` uses for
        its sign (needs a closed mesh); much cheaper than a distance.

        Raises
        ------
        InputError
            If `points` is not (m, 3).
        """
        return self._scene.compute_occupancy(self._query(points)).numpy() > 0.5

    def cast(self, origins: np.ndarray, directions: np.ndarray) -> np.ndarray:
        """Where each ray first meets the surface.

        Parameters
        ----------
        origins : (m, 3) float
            Ray origins, mm.
        directions : (m, 3) float
            Ray directions; unit vectors make the result a distance.

        Returns
        -------
        (m,) float64
            Ray parameter t of the first hit (the hit is ``origins + t * directions``); inf where the
            ray misses.

        Raises
        ------
        InputError
            If `origins` or `directions` is not (m, 3), or their lengths differ.
        """
        return self._cast(origins, directions)["t_hit"].numpy().astype(np.float64)

    def _cast(self, origins: np.ndarray, directions: np.ndarray) -> dict:
        """Open3D's answer for the rays, after the checks of `cast`."""
        origins = _as_points(origins, "ray origins") - self.origin
        directions = _as_points(directions, "ray directions")
        if len(origins) != len(directions):
            raise InputError(f"{len(origins)} ray origins but {len(directions)} directions; give one "
                             "direction per origin")
        rays = np.ascontiguousarray(np.c_[origins, directions], dtype=np.float32)
        return self._scene.cast_rays(self._o3d.core.Tensor(rays))

    def hits(self, origins: np.ndarray, directions: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Where and on which triangle each ray first meets the surface.

        Returns
        -------
        t : (m,) float64
            As `cast` (inf where the ray misses).
        face : (m,) int64
            The triangle hit (-1 where the ray misses).
        weights : (m, 3) float64
            Barycentric weights of the hit point on that triangle's three vertices (0 on a miss).

        Raises
        ------
        InputError
            As `cast`.
        """
        found = self._cast(origins, directions)
        t = found["t_hit"].numpy().astype(np.float64)
        hit = np.isfinite(t)
        face = np.where(hit, found["primitive_ids"].numpy().astype(np.int64), -1)
        uv = found["primitive_uvs"].numpy().astype(np.float64)
        weights = np.c_[1.0 - uv[:, 0] - uv[:, 1], uv[:, 0], uv[:, 1]]
        weights[~hit] = 0.0
        return t, face, weights


_SURFACES: dict[tuple[int, int], Surface] = {}
_SURFACES_KEPT = 4


def surface_of(mesh) -> Surface:
    """The `Surface` of a trimesh mesh, built once per mesh state (Open3D's BVH takes about 0.8 s
    for a 150,000-face crown; an evaluation queries the same ground truth many times). Keyed by the
    mesh object and the hash of its data, so a changed mesh gets a new one; the last few are kept.

    Raises
    ------
    InputError
        As `Surface`.
    """
    key = (id(mesh), hash(mesh))
    surface = _SURFACES.get(key)
    if surface is None:
        surface = Surface(mesh.vertices, mesh.faces)
        if len(_SURFACES) >= _SURFACES_KEPT:
            _SURFACES.pop(next(iter(_SURFACES)))
        _SURFACES[key] = surface
    return surface
