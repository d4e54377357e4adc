"""Cleaning and capping open tooth meshes: the largest component, and boundary loops closed so that
an IOS tooth segment (open where it met the gum) becomes watertight where possible."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import trimesh

__all__ = ["CapResult", "cap_boundaries", "largest_component"]


def largest_component(mesh: trimesh.Trimesh) -> tuple[trimesh.Trimesh, int, int]:
    """Keep the edge-connected component with the most faces.

    Parameters
    ----------
    mesh : trimesh.Trimesh
        Any mesh.

    Returns
    -------
    mesh : trimesh.Trimesh
        The largest component (unreferenced vertices removed).
    n_dropped : int
        Number of other components dropped.
    n_faces_dropped : int
        Faces in them.
    """
    n = len(mesh.faces)
    labels = trimesh.graph.connected_component_labels(mesh.face_adjacency, node_count=n)
    counts = np.bincount(labels)
    if len(counts) <= 1:
        return mesh, 0, 0
    keep = labels == int(np.argmax(counts))
    part = trimesh.Trimesh(mesh.vertices, mesh.faces[keep], process=False)
    part.remove_unreferenced_vertices()
    return part, len(counts) - 1, int(n - keep.sum())


@dataclass
class CapResult:
    """A mesh whose open boundary loops were closed.

    Attributes
    ----------
    mesh : trimesh.Trimesh
        The capped mesh (the original faces first, then the cap faces).
    n_loops : int
        Boundary loops found and filled.
    n_cap_faces : int
        Faces added.
    cap_face_mask : (n_faces,) bool
        True for the added faces.
    methods : list of str
        Per loop, 'fan' (a centroid fan) or 'earclip' (the loop triangulated in its best-fit plane).
    watertight : bool
        Whether every edge of the result is shared by exactly two faces.
    n_faces_removed : int
        Input faces dropped first: those on edges shared by more than two faces (a closed surface
        cannot keep them), and pieces that this cut off the largest one.
    """

    mesh: trimesh.Trimesh
    n_loops: int
    n_cap_faces: int
    cap_face_mask: np.ndarray
    methods: list[str]
    watertight: bool
    n_faces_removed: int = 0


def _boundary_loops(faces: np.ndarray) -> list[list[int]]:
    """Closed loops of boundary edges, each in the direction its edges run in their faces."""
    directed = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    key = np.sort(directed, axis=1)
    _, inverse, counts = np.unique(key, axis=0, return_inverse=True, return_counts=True)
    boundary = directed[counts[inverse.ravel()] == 1]
    outgoing: dict[int, list[int]] = {}
    for a, b in boundary.tolist():
        outgoing.setdefault(a, []).append(b)
    loops = []
    while outgoing:
        start = next(iter(outgoing))
        loop, v = [start], start
        while True:
            nxt = outgoing[v].pop()
            if not outgoing[v]:
                del outgoing[v]
            if nxt == start:
                break
            if nxt not in outgoing:  # an open chain (boundary through a non-manifold vertex)
                loop = []
                break
            loop.append(nxt)
            v = nxt
        loops.extend(_simple_loops(loop))
    return loops


def _simple_loops(loop: list[int]) -> list[list[int]]:
    """Split a loop that passes a vertex twice (a pinch) into loops that pass each vertex once."""
    out, stack, where = [], [], {}
    for v in loop:
        if v in where:
            j = where[v]
            out.append(stack[j:])
            for u in stack[j + 1:]:
                del where[u]
            stack = stack[:j + 1]
        else:
            where[v] = len(stack)
            stack.append(v)
    out.append(stack)
    return [part for part in out if len(part) >= 3]


def _drop_nonmanifold_faces(faces: np.ndarray) -> np.ndarray:
    """(m,) bool: faces kept after dropping every face on an edge shared by more than two."""
    keep = np.ones(len(faces), dtype=bool)
    edges = np.sort(np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]]), axis=1)
    _, inverse, counts = np.unique(edges, axis=0, return_inverse=True, return_counts=True)
    bad = counts[inverse.ravel()] > 2
    keep[np.tile(np.arange(len(faces)), 3)[bad]] = False
    return keep


def _signed_area(poly: np.ndarray) -> float:
    x, y = poly[:, 0], poly[:, 1]
    return 0.5 * float(np.dot(x, np.roll(y, -1)) - np.dot(np.roll(x, -1), y))


def _earclip(poly: np.ndarray) -> list[tuple[int, int, int]] | None:
    """Ear-clipping triangulation of a simple 2D polygon (n, 2), counter-clockwise triangles.

    Returns None when no ear is found (a self-intersecting projection).
    """
    idx = list(range(len(poly)))
    if _signed_area(poly) < 0:
        idx.reverse()
    tris = []

    def cross(o, a, b):
        return (a[..., 0] - o[..., 0]) * (b[..., 1] - o[..., 1]) - \
               (a[..., 1] - o[..., 1]) * (b[..., 0] - o[..., 0])

    while len(idx) > 3:
        pts = poly[idx]
        prev, nxt = np.roll(pts, 1, axis=0), np.roll(pts, -1, axis=0)
        convex = cross(prev, pts, nxt) > 1e-12
        found = False
        for i in np.flatnonzero(convex):
            a, b, c = prev[i], pts[i], nxt[i]
            others = np.delete(pts, [(i - 1) % len(idx), i, (i + 1) % len(idx)], axis=0)
            inside = (cross(a, b, others) >= 0) & (cross(b, c, others) >= 0) & \
                     (cross(c, a, others) >= 0)
            if not inside.any():
                n = len(idx)
                tris.append((idx[(i - 1) % n], idx[i], idx[(i + 1) % n]))
                del idx[i]
                found = True
                break
        if not found:
            return None
    tris.append((idx[0], idx[1], idx[2]))
    return tris


def _cap_loop(vertices: np.ndarray, loop: list[int], existing_edges: set[tuple[int, int]],
              next_vertex: int) -> tuple[np.ndarray, np.ndarray, str]:
    """Cap faces (k, 3) and new vertices (0 or 1, 3) closing one loop, wound against the loop."""
    pts = vertices[loop]
    centre = pts.mean(axis=0)
    _, _, vt = np.linalg.svd(pts - centre)
    uv = (pts - centre) @ vt[:2].T
    area = _signed_area(uv)
    # A fan from the centroid is clean where the loop is star-shaped about it in its plane.
    nxt = np.roll(uv, -1, axis=0)
    fan_ok = abs(area) > 0 and bool((np.sign(uv[:, 0] * nxt[:, 1] - uv[:, 1] * nxt[:, 0])
                                     == np.sign(area)).all())
    if not fan_ok and len(loop) > 3:
        tris = _earclip(uv)
        if tris is not None:
            faces = np.array([[loop[c], loop[b], loop[a]] for a, b, c in tris], dtype=np.int64)
            if area < 0:  # _earclip wound them counter-clockwise; the loop runs clockwise
                faces = faces[:, ::-1]
            diagonals = {tuple(sorted(e)) for f in faces.tolist()
                         for e in ((f[0], f[1]), (f[1], f[2]), (f[2], f[0]))}
            loop_edges = {tuple(sorted((loop[i], loop[(i + 1) % len(loop)])))
                          for i in range(len(loop))}
            # A diagonal that is already a mesh edge would make it non-manifold: use the fan then.
            if not ((diagonals - loop_edges) & existing_edges):
                return faces, np.empty((0, 3)), "earclip"
    if len(loop) == 3:
        return np.array([[loop[2], loop[1], loop[0]]], dtype=np.int64), np.empty((0, 3)), "fan"
    ring = np.array(loop, dtype=np.int64)
    faces = np.column_stack([np.full(len(ring), next_vertex), np.roll(ring, -1), ring])
    return faces, centre[None, :], "fan"


def cap_boundaries(mesh: trimesh.Trimesh) -> CapResult:
    """Close every open boundary loop of `mesh` (the cervical opening of an IOS tooth segment).

    Faces on edges shared by more than two faces are removed first (the hole they leave is capped
    too). A loop that passes a vertex twice is split there. Each loop is filled by a fan from its
    centroid when it is star-shaped about that centroid in its best-fit plane, else by ear clipping
    of its projection onto that plane (no new vertices), else by the fan anyway (closed, though its
    triangles may fold).

    Parameters
    ----------
    mesh : trimesh.Trimesh
        A surface with open boundaries, consistently wound.

    Returns
    -------
    CapResult
        The closed mesh; its normals point outwards when it is watertight (volume > 0).
    """
    n_input = len(mesh.faces)
    keep = _drop_nonmanifold_faces(np.asarray(mesh.faces, dtype=np.int64))
    if not keep.all():
        mesh = trimesh.Trimesh(mesh.vertices, mesh.faces[keep], process=False)
        mesh = largest_component(mesh)[0]
    vertices = np.asarray(mesh.vertices, dtype=np.float64)
    faces = np.asarray(mesh.faces, dtype=np.int64)
    loops = _boundary_loops(faces)
    existing = {tuple(e) for e in np.asarray(mesh.edges_unique).tolist()}
    new_faces, new_vertices, methods = [], [], []
    n_vertices = len(vertices)
    for loop in loops:
        f, v, method = _cap_loop(vertices, loop, existing, n_vertices)
        new_faces.append(f)
        new_vertices.append(v)
        n_vertices += len(v)
        methods.append(method)
    all_vertices = np.concatenate([vertices, *new_vertices]) if new_vertices else vertices
    cap = np.concatenate(new_faces) if new_faces else np.empty((0, 3), dtype=np.int64)
    out = trimesh.Trimesh(all_vertices, np.concatenate([faces, cap]), process=False)
    mask = np.zeros(len(out.faces), dtype=bool)
    mask[len(faces):] = True
    watertight = bool(out.is_watertight)
    if watertight and out.volume < 0:
        out.invert()
    return CapResult(out, len(loops), len(cap), mask, methods, watertight, n_input - len(faces))
