"""SSM landmarks: cusp tips, fossae, marginal ridges and the central fissure of an occlusal crown
surface, carried to library members through a correspondence, and the landmark error of a build.

The landmarks are read from the height (local frame, +Z occlusal, mm) of a crown surface:

- ``cusp``: a vertex higher than every vertex within `cusp_radius_mm` whose topographic prominence
  (the drop needed to reach higher ground) is at least `cusp_prominence_mm`, in the top
  `occlusal_depth_mm` of the crown. Cusps are split into buccal and lingual by X (the side of the
  tips' mean X that `synth.core.fdi.buccal_sign` calls buccal) and numbered from mesial (+Y) on each
  side: ``B1``, ``B2``, ``L1`` ...
- ``fossa``: a local minimum of height with depth prominence (the climb to any lower ground) at
  least `fossa_prominence_mm`, lower than every vertex within `fossa_radius_mm`, facing up, inside
  the occlusal outline (the XY convex hull of the ground within `outline_drop_mm` of the lowest cusp
  tip); the lowest is the central fossa, the others ``fossa_1`` ...
- ``ridge``: the marginal ridges. The local frame's Y axis is the mesio-distal one (mesial = +Y;
  on the sjtu means the buccal cusps of 26 line up within ~9 degrees of it). On the part of the
  crown mesial to both the most mesial buccal and the most mesial lingual tip (Y >= the larger of
  their Y), the highest path between the highest point on the buccal and on the lingual side
  crosses the mesial marginal ridge; its lowest point is the ridge's saddle. Distally alike. The
  buccal and lingual groove notches lie between two cusps of one side, so no such path crosses
  them; a saddle that is not convex (signed mean curvature <= 0 in a `curvature_radius_mm` ball) is
  a pit or groove the path runs through, not a crest, and is dropped.
- ``fissure``: the valley floor (`_valley_path`: shortest path when climbing costs exponentially)
  from the mesial ridge through the fossae, mesial to distal, to the distal ridge, inside the
  outline of the tips and ridges, with its convex ends (the climb onto the ridges) cut off; sampled
  every `fissure_step_mm` of arc length. A point on a line is not fixed along it, so fissure points
  are also scored by their distance to the line.

On a real SSM (`ssm_landmarks`) the landmarks are found on the mean shape's fine mesh and stored
as weights on the coarse SSM vertices (through the subdivision operator ``refine``), so that
``weights @ coarse`` carries them to any sample through the true correspondence. `landmark_spread`
finds every landmark again on each member's true surface, near where it was carried, and marks
those whose spread or flat top makes them ill-defined. `landmark_error` scores a build: each
landmark's true position on the reference member is located on the template registered there,
as barycentric weights on template triangles, and the same weights applied to every registration.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field, replace

import numpy as np
import scipy.sparse as sp
import trimesh
from scipy.sparse.csgraph import breadth_first_order, connected_components, dijkstra, minimum_spanning_tree
from scipy.spatial import Delaunay, cKDTree

from synth.core import fdi as fdi_mod
from synth.core.errors import InputError
from synth.core.surface import Surface

__all__ = ["KINDS", "OcclusalLandmarks", "LandmarkSet", "LandmarkError", "MemberLandmarks",
           "detect_landmarks", "detect_on_members", "ssm_landmarks", "landmark_spread",
           "landmark_error", "polyline_distance"]

#: Landmark kinds, in report order.
KINDS: tuple[str, ...] = ("cusp", "fossa", "ridge", "fissure")


@dataclass(frozen=True, eq=False)
class OcclusalLandmarks:
    """Landmarks found on one mesh.

    Attributes
    ----------
    names : tuple of str
        ``cusp_B1``, ``fossa_central``, ``ridge_mesial``, ``fissure_00`` ...
    kinds : tuple of str
        One of `KINDS` per landmark.
    edges : (L, 2) int64
        Each landmark lies on the mesh edge (a, b) ...
    t : (L,) float64
        ... at ``(1 - t) * v[a] + t * v[b]`` (a vertex landmark has a == b, t = 0).
    points : (L, 3) float64
        Positions, mm.
    flat_radius_mm : (L,) float64
        Equivalent radius sqrt(area / pi) of the connected region around a cusp tip (fossa bottom)
        within `flat_tolerance_mm` of its height; NaN for ridges and fissure points.
    fissure_path : (m,) int64
        Vertex indices of the central fissure line (empty with fewer than two fossae).
    prominence_mm : (L,) float64
        Topographic prominence of a cusp (depth of a fossa); NaN for the other kinds.
    """

    names: tuple[str, ...]
    kinds: tuple[str, ...]
    edges: np.ndarray
    t: np.ndarray
    points: np.ndarray
    flat_radius_mm: np.ndarray
    fissure_path: np.ndarray
    prominence_mm: np.ndarray

    def interpolation(self, n_vertices: int) -> sp.csr_matrix:
        """(L, n_vertices) sparse W with ``W @ vertices`` = the landmark points."""
        rows = np.repeat(np.arange(len(self.t)), 2)
        values = np.c_[1.0 - self.t, self.t].ravel()
        return sp.csr_matrix((values, (rows, self.edges.ravel())), shape=(len(self.t), n_vertices))

    def of_kind(self, kind: str) -> np.ndarray:
        """(L,) bool: the landmarks of `kind`."""
        return np.array([k == kind for k in self.kinds], dtype=bool)


@dataclass(frozen=True, eq=False)
class LandmarkSet:
    """Landmarks of one tooth type as weights on the coarse vertices of its SSM.

    Attributes
    ----------
    fdi : int or None
    names, kinds : tuple of str
    points : (L, 3) float64
        On the shape they were found on (the SSM mean), local frame, mm.
    weights : (L, n) scipy.sparse.csr_matrix
        ``weights @ coarse`` is each landmark on a shape with coarse vertices ``coarse`` (n, 3).
    fissure_weights : (m, n) scipy.sparse.csr_matrix
        The same for the vertices of the central fissure line (carries the whole line).
    flat_radius_mm, prominence_mm : (L,) float64
        As in `OcclusalLandmarks`.
    spread_mm : (L,) float64
        Mean distance between where a landmark is carried and where it is found again on the
        members where its kind is found (`landmark_spread`; across the line for fissure points);
        empty until measured.
    ill_defined : (L,) bool
        Spread above the limit, found on too few members, or top too flat; left out of the error
        means.
    spread_median_mm, found_fraction : (L,) float64
        The median of the same distances, and the share of members on which it was found.
    """

    fdi: int | None
    names: tuple[str, ...]
    kinds: tuple[str, ...]
    points: np.ndarray
    weights: sp.csr_matrix
    fissure_weights: sp.csr_matrix
    flat_radius_mm: np.ndarray
    prominence_mm: np.ndarray
    spread_mm: np.ndarray = field(default_factory=lambda: np.zeros(0))
    ill_defined: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=bool))
    spread_median_mm: np.ndarray = field(default_factory=lambda: np.zeros(0))
    found_fraction: np.ndarray = field(default_factory=lambda: np.zeros(0))

    def carry(self, coarse: np.ndarray) -> np.ndarray:
        """(L, 3) float64 the landmarks on the shape with coarse vertices `coarse` (n, 3)."""
        return np.asarray(self.weights @ np.asarray(coarse, dtype=np.float64))

    def fissure_line(self, coarse: np.ndarray) -> np.ndarray:
        """(m, 3) float64 the central fissure polyline on the shape with coarse vertices `coarse`."""
        return np.asarray(self.fissure_weights @ np.asarray(coarse, dtype=np.float64))

    def of_kind(self, kind: str) -> np.ndarray:
        """(L,) bool: the landmarks of `kind`."""
        return np.array([k == kind for k in self.kinds], dtype=bool)

    def table(self) -> list[dict]:
        """One dict per landmark: name, kind, point, spread, flat radius, prominence, ill-defined."""
        empty = np.full(len(self.names), np.nan)
        spread = self.spread_mm if self.spread_mm.size else empty
        median = self.spread_median_mm if self.spread_median_mm.size else empty
        found = self.found_fraction if self.found_fraction.size else empty
        bad = self.ill_defined if self.ill_defined.size else np.zeros(len(self.names), bool)
        return [{"name": n, "kind": k, "point_mm": [round(float(c), 3) for c in p],
                 "spread_mm": _rounded(s), "spread_median_mm": _rounded(m),
                 "found_fraction": _rounded(f_), "flat_radius_mm": _rounded(f),
                 "prominence_mm": _rounded(q), "ill_defined": bool(b)}
                for n, k, p, s, m, f_, f, q, b in zip(self.names, self.kinds, self.points, spread,
                                                      median, found, self.flat_radius_mm,
                                                      self.prominence_mm, bad)]


def _rounded(x: float) -> float | None:
    return None if not np.isfinite(x) else round(float(x), 4)


# ------------------------------------------------------------------------------------------------
# height topology on the vertex graph

def _graph(mesh: trimesh.Trimesh) -> tuple[np.ndarray, sp.csr_matrix]:
    edges = np.asarray(mesh.edges_unique)
    n = len(mesh.vertices)
    g = sp.coo_matrix((np.ones(len(edges)), (edges[:, 0], edges[:, 1])), shape=(n, n))
    return edges, (g + g.T).tocsr()


def _prominence(height: np.ndarray, graph: sp.csr_matrix) -> dict[int, float]:
    """Topographic prominence of every local maximum of `height` on the vertex graph.

    Vertices join in order of decreasing height; where two components meet, the one with the lower
    peak ends there (the elder rule of 0-dimensional persistence) and its peak's prominence is its
    height above that vertex. Peaks of components that never end get their height above the
    lowest vertex.
    """
    order = np.argsort(-height, kind="stable").tolist()
    h = height.tolist()
    indptr, indices = graph.indptr.tolist(), graph.indices.tolist()
    parent = [-1] * len(h)
    peak = [-1] * len(h)
    out: dict[int, float] = {}

    def find(a: int) -> int:
        root = a
        while parent[root] != root:
            root = parent[root]
        while parent[a] != root:
            parent[a], a = root, parent[a]
        return root

    for v in order:
        roots = {find(u) for u in indices[indptr[v]:indptr[v + 1]] if parent[u] >= 0}
        if not roots:
            parent[v] = peak[v] = v
            continue
        ranked = sorted(roots, key=lambda r: -h[peak[r]])
        parent[v] = ranked[0]
        for r in ranked[1:]:
            out[peak[r]] = h[peak[r]] - h[v]
            parent[r] = ranked[0]
    low = min(h)
    for v in range(len(h)):
        if parent[v] == v:
            out[peak[v]] = h[peak[v]] - low
    return out


def _extrema(height: np.ndarray, graph: sp.csr_matrix, tree: cKDTree, vertices: np.ndarray, *,
             radius_mm: float, prominence_mm: float) -> tuple[np.ndarray, np.ndarray]:
    """Vertices higher than all within `radius_mm` with prominence >= `prominence_mm`, highest first,
    and their prominences."""
    found = [(v, p) for v, p in _prominence(height, graph).items() if p >= prominence_mm]
    keep = [(v, p) for v, p in found
            if height[tree.query_ball_point(vertices[v], radius_mm)].max() <= height[v]]
    keep.sort(key=lambda vp: -height[vp[0]])
    return (np.array([v for v, _ in keep], dtype=np.int64),
            np.array([p for _, p in keep], dtype=np.float64))


def _bottleneck_path(edges: np.ndarray, height: np.ndarray, source: int, target: int, *,
                     highest: bool, keep: np.ndarray | None = None) -> np.ndarray:
    """Vertex path from `source` to `target` whose lowest point is highest (`highest`) or whose
    highest point is lowest, every sub-path as well: the path in the maximum (minimum) spanning
    tree of the edge heights. Only vertices in `keep` (bool) are used."""
    n = len(height)
    if keep is not None:
        edges = edges[keep[edges[:, 0]] & keep[edges[:, 1]]]
    a, b = height[edges[:, 0]], height[edges[:, 1]]
    # csgraph drops zero weights: shift so the smallest is positive
    w = (height.max() - np.minimum(a, b)) if highest else (np.maximum(a, b) - height.min())
    w = w + 1e-9 + 1e-9 * np.abs(w).max()
    tree = minimum_spanning_tree(sp.coo_matrix((w, (edges[:, 0], edges[:, 1])), shape=(n, n)))
    _, pred = breadth_first_order(tree, source, directed=False, return_predecessors=True)
    if target != source and pred[target] < 0:
        raise InputError(f"no path between vertices {source} and {target} on the part of the mesh "
                         "searched; expected a connected occlusal surface")
    path = [target]
    while path[-1] != source:
        path.append(int(pred[path[-1]]))
    return np.array(path[::-1], dtype=np.int64)


def _valley_path(vertices: np.ndarray, edges: np.ndarray, source: int, target: int,
                 keep: np.ndarray, tau_mm: float) -> np.ndarray:
    """The valley floor from `source` to `target`: the shortest path within `keep` when an edge
    costs its length times exp(its highest end's height / `tau_mm`), so that a path climbs tau
    only to save e times its length (a bottleneck path would be free to wander down a slope).
    Where `keep` does not connect the ends (a ridge vertex whose neighbours face down) the whole
    mesh is used."""
    z = vertices[:, 2]
    n = len(z)
    for use in (edges[keep[edges[:, 0]] & keep[edges[:, 1]]], edges):
        length = np.linalg.norm(vertices[use[:, 0]] - vertices[use[:, 1]], axis=1)
        high = np.maximum(z[use[:, 0]], z[use[:, 1]])
        w = np.maximum(length, 1e-9) * np.exp((high - high.min()) / tau_mm)
        graph = sp.coo_matrix((w, (use[:, 0], use[:, 1])), shape=(n, n)).tocsr()
        _, pred = dijkstra(graph, directed=False, indices=source, return_predecessors=True)
        if pred[target] >= 0 or target == source:
            path = [target]
            while path[-1] != source:
                path.append(int(pred[path[-1]]))
            return np.array(path[::-1], dtype=np.int64)
    raise InputError(f"no path between vertices {source} and {target}; expected a connected "
                     "occlusal surface")


def _flat_radius(height: np.ndarray, graph: sp.csr_matrix, areas: np.ndarray, vertex: int,
                 tolerance_mm: float, sign: float) -> float:
    """Equivalent radius of the connected region around `vertex` within `tolerance_mm` of its
    height (above for sign -1: a fossa bottom; below for +1: a cusp tip)."""
    near = sign * (height[vertex] - height) <= tolerance_mm
    sub = graph[near][:, near]
    _, label = connected_components(sub, directed=False)
    index = np.flatnonzero(near)
    region = index[label == label[np.searchsorted(index, vertex)]]
    return float(np.sqrt(areas[region].sum() / np.pi))


def _mean_curvature(mesh: trimesh.Trimesh, points: np.ndarray, radius_mm: float) -> np.ndarray:
    """Signed mean curvature (1/mm) at `points` in a ball of `radius_mm`: trimesh's discrete
    measure over the ball's cross-section, positive on convex crests of an outward-wound surface
    (the sign `recon.nicp.signed_curvature` uses), negative in valleys."""
    measure = trimesh.curvature.discrete_mean_curvature_measure(mesh, points, radius_mm)
    return measure / (np.pi * radius_mm**2)


def _vertex_areas(mesh: trimesh.Trimesh) -> np.ndarray:
    """(n,) a third of the area of the faces around each vertex (they sum to the mesh area)."""
    return np.bincount(np.asarray(mesh.faces).ravel(), np.repeat(mesh.area_faces / 3.0, 3),
                       minlength=len(mesh.vertices))


def _sample_polyline(points: np.ndarray, step_mm: float) -> tuple[np.ndarray, np.ndarray]:
    """Segment index and parameter of the points every `step_mm` of arc length, ends excluded."""
    seg = np.linalg.norm(np.diff(points, axis=0), axis=1)
    s = np.r_[0.0, np.cumsum(seg)]
    n = int(np.floor((s[-1] - 0.5 * step_mm) / step_mm))
    at = step_mm * np.arange(1, n + 1)
    index = np.clip(np.searchsorted(s, at, side="right") - 1, 0, len(seg) - 1)
    t = (at - s[index]) / np.where(seg[index] > 0, seg[index], 1.0)
    return index, np.clip(t, 0.0, 1.0)


def polyline_distance(points: np.ndarray, line: np.ndarray) -> np.ndarray:
    """Distance of each point to a polyline.

    Parameters
    ----------
    points : (m, 3) float
    line : (p, 3) float
        Polyline vertices in order, p >= 1.

    Returns
    -------
    (m,) float64
    """
    points, line = np.asarray(points, float), np.asarray(line, float)
    if len(line) == 1:
        return np.linalg.norm(points - line[0], axis=1)
    a, d = line[:-1], np.diff(line, axis=0)
    rel = points[:, None, :] - a[None]
    length2 = np.maximum((d * d).sum(axis=1), 1e-300)
    t = np.clip(np.einsum("mpk,pk->mp", rel, d) / length2, 0.0, 1.0)
    return np.linalg.norm(rel - t[..., None] * d[None], axis=2).min(axis=1)


# ------------------------------------------------------------------------------------------------
# detection on one mesh

def detect_landmarks(mesh: trimesh.Trimesh, *, fdi: int | None = None, cusp_radius_mm: float = 1.0,
                     cusp_prominence_mm: float = 0.1, occlusal_depth_mm: float = 3.0,
                     fossa_radius_mm: float = 0.5, fossa_prominence_mm: float = 0.1,
                     outline_drop_mm: float = 0.5, fissure_step_mm: float = 0.5,
                     fissure_tau_mm: float = 0.1, curvature_radius_mm: float = 0.5,
                     flat_tolerance_mm: float = 0.05) -> OcclusalLandmarks:
    """Cusp tips, fossae, marginal ridges and central-fissure points of a crown surface.

    Parameters
    ----------
    mesh : trimesh.Trimesh
        The crown (or any surface whose top is an occlusal table), tooth local frame: +Z occlusal,
        +Y mesial, mm. A closed crown or an open height field.
    fdi : int, keyword-only
        Tooth number: names the buccal side (`synth.core.fdi.buccal_sign`); None: +X is buccal.
    cusp_radius_mm, cusp_prominence_mm : float, keyword-only
        A cusp tip is higher than every vertex within the radius and stands at least the
        prominence above the saddle to any higher ground.
    occlusal_depth_mm : float, keyword-only
        Cusps lie within this of the highest vertex; fossae no further than this below the lowest
        cusp tip.
    fossa_radius_mm, fossa_prominence_mm : float, keyword-only
        A fossa is lower than every vertex within the radius and lies at least the prominence
        below the lowest way out of it.
    outline_drop_mm : float, keyword-only
        The occlusal outline is the XY convex hull of the ground within this of the lowest tip.
    fissure_step_mm : float, keyword-only
        Arc-length spacing of the fissure points.
    fissure_tau_mm : float, keyword-only
        Height scale of the fissure path's cost (see `_valley_path`): smaller keeps it lower.
    curvature_radius_mm : float, keyword-only
        Ball radius of the mean curvature that tells crests (ridges) from valleys (the fissure).
    flat_tolerance_mm : float, keyword-only
        Height band of the flat-top measure (`OcclusalLandmarks.flat_radius_mm`).

    Returns
    -------
    OcclusalLandmarks

    Raises
    ------
    InputError
        If the mesh is empty, or fewer than two cusps are found (no occlusal table to read).
    """
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
        raise InputError(f"mesh is {type(mesh).__name__} with no faces; expected a crown surface "
                         "(trimesh.Trimesh) in the tooth local frame")
    v = np.asarray(mesh.vertices, dtype=np.float64)
    z = v[:, 2]
    edges, graph = _graph(mesh)
    tree = cKDTree(v)
    buccal = fdi_mod.buccal_sign(fdi) if fdi is not None else 1

    tips, prom = _extrema(z, graph, tree, v, radius_mm=cusp_radius_mm, prominence_mm=cusp_prominence_mm)
    top = tips[z[tips] >= z.max() - occlusal_depth_mm]
    prom = prom[z[tips] >= z.max() - occlusal_depth_mm]
    tips = top
    if len(tips) < 2:
        raise InputError(f"found {len(tips)} cusp tip(s) (prominence >= {cusp_prominence_mm:g} mm "
                         f"within {cusp_radius_mm:g} mm); expected at least 2 on an occlusal surface "
                         "in the local frame (+Z occlusal): check the mesh's orientation")
    side = buccal * (v[tips, 0] - v[tips, 0].mean())
    cusp_names, order = [], []
    for letter, mask in (("B", side > 0), ("L", side <= 0)):
        idx = np.flatnonzero(mask)
        idx = idx[np.argsort(-v[tips[idx], 1])]
        order += idx.tolist()
        cusp_names += [f"cusp_{letter}{i + 1}" for i in range(len(idx))]
    tips, prom = tips[order], prom[order]
    is_buccal = np.array([n.startswith("cusp_B") for n in cusp_names])

    # marginal ridges: the highest path between the buccal and the lingual side over the part of
    # the crown mesial (distal) to the pair's tips; its lowest point
    ridge_vertices, ridge_names = [], []
    if is_buccal.any() and (~is_buccal).any():
        b, lingual = tips[is_buccal], tips[~is_buccal]
        for name, pair, sign in (("ridge_mesial", (b[0], lingual[0]), 1.0),
                                 ("ridge_distal", (b[-1], lingual[-1]), -1.0)):
            pair = np.array(pair)
            part = sign * v[:, 1] >= (sign * v[pair, 1]).max()
            middle = buccal * (v[:, 0] - v[pair, 0].mean())
            ends = []
            for mask in (part & (middle > 0), part & (middle <= 0)):
                idx = np.flatnonzero(mask)
                ends.append(int(idx[np.argmax(z[idx])]) if len(idx) else -1)
            if min(ends) < 0:
                continue
            path = _bottleneck_path(edges, z, ends[0], ends[1], highest=True, keep=part)
            saddle = int(path[np.argmin(z[path])])
            # a marginal ridge is a crest (convex across); a concave lowest point is a groove or
            # pit the path crosses, not a ridge
            if _mean_curvature(mesh, v[[saddle]], curvature_radius_mm)[0] > 0:
                ridge_vertices.append(saddle)
                ridge_names.append(name)
    ridges = np.array(ridge_vertices, dtype=np.int64)

    # fossae: minima of height facing up inside the occlusal outline (the XY convex hull of the
    # ground within `outline_drop_mm` of the lowest cusp tip)
    high = np.flatnonzero(z >= z[tips].min() - outline_drop_mm)
    try:
        inside = Delaunay(v[high, :2]).find_simplex(v[:, :2]) >= 0
    except Exception:  # flat or collinear high ground: no outline
        inside = np.zeros(len(v), bool)
    occlusal = inside & (np.asarray(mesh.vertex_normals)[:, 2] > 0) & \
        (z >= z[tips].min() - occlusal_depth_mm)
    pits, depth = _extrema(-z, graph, tree, v, radius_mm=fossa_radius_mm,
                           prominence_mm=fossa_prominence_mm)
    ok = occlusal[pits]
    pits, depth = pits[ok][::-1], depth[ok][::-1]      # lowest first
    fossa_names = (["fossa_central"] + [f"fossa_{i + 1}" for i in range(len(pits) - 1)])[:len(pits)]

    # central fissure: the valley floor from the mesial ridge through the fossae (mesial to distal)
    # to the distal ridge inside their outline, its convex ends (the climb onto the ridges) cut off
    fissure_path = np.zeros(0, dtype=np.int64)
    fissure_edges, fissure_t = np.zeros((0, 2), np.int64), np.zeros(0)
    stops = np.r_[ridges[:1], pits[np.argsort(-v[pits, 1])], ridges[1:]].astype(np.int64)
    corners = np.r_[tips, ridges]
    if len(pits) and len(stops) >= 2 and len(corners) >= 3:
        # within the outline of the tips and ridges: the path does not go round the crown's rim
        try:
            keep = occlusal & (Delaunay(v[corners, :2]).find_simplex(v[:, :2]) >= 0)
        except Exception:  # collinear tips and ridges
            keep = occlusal.copy()
        keep[stops] = True
        parts = [_valley_path(v, edges, int(a), int(c), keep, fissure_tau_mm)
                 for a, c in zip(stops[:-1], stops[1:])]
        path = np.concatenate([parts[0]] + [p[1:] for p in parts[1:]])
        concave = np.flatnonzero(_mean_curvature(mesh, v[path], curvature_radius_mm) < 0)
        if len(concave) >= 2:
            fissure_path = path[concave[0]:concave[-1] + 1]
            seg, t = _sample_polyline(v[fissure_path], fissure_step_mm)
            fissure_edges, fissure_t = np.c_[fissure_path[seg], fissure_path[seg + 1]], t

    vertex_marks = np.r_[tips, pits, ridges].astype(np.int64)
    edge_list = np.r_[np.c_[vertex_marks, vertex_marks], fissure_edges].astype(np.int64)
    t_all = np.r_[np.zeros(len(vertex_marks)), fissure_t]
    points = (1.0 - t_all)[:, None] * v[edge_list[:, 0]] + t_all[:, None] * v[edge_list[:, 1]]
    names = tuple(cusp_names + fossa_names + ridge_names
                  + [f"fissure_{i:02d}" for i in range(len(fissure_t))])
    kinds = tuple(["cusp"] * len(tips) + ["fossa"] * len(pits) + ["ridge"] * len(ridge_names)
                  + ["fissure"] * len(fissure_t))
    flat = np.full(len(names), np.nan)
    areas = _vertex_areas(mesh)
    for i, vert in enumerate(tips):
        flat[i] = _flat_radius(z, graph, areas, int(vert), flat_tolerance_mm, +1.0)
    for i, vert in enumerate(pits):
        flat[len(tips) + i] = _flat_radius(z, graph, areas, int(vert), flat_tolerance_mm, -1.0)
    prominence = np.full(len(names), np.nan)
    prominence[:len(tips)] = prom
    prominence[len(tips):len(tips) + len(pits)] = depth
    return OcclusalLandmarks(names=names, kinds=kinds, edges=edge_list, t=t_all, points=points,
                             flat_radius_mm=flat, fissure_path=fissure_path, prominence_mm=prominence)


# ------------------------------------------------------------------------------------------------
# on the SSM: the mean's landmarks, carried to members, their spread

def ssm_landmarks(real, *, vertices: np.ndarray | None = None, **detect_options) -> LandmarkSet:
    """Landmarks of a real SSM's mean fine mesh as weights on its coarse vertices.

    Parameters
    ----------
    real : synth.teeth.ssm.RealSSM
        Needs ``mean``, ``refine``, ``fine_faces`` and ``fdi``.
    vertices : (n, 3) float, keyword-only
        Coarse vertices of the shape to read them on (default ``real.mean``).
    **detect_options
        Passed to `detect_landmarks`.

    Returns
    -------
    LandmarkSet
        Spread not yet measured (`landmark_spread`).
    """
    coarse = real.mean if vertices is None else np.asarray(vertices, dtype=np.float64)
    fine = trimesh.Trimesh(real.refine @ coarse, real.fine_faces, process=False)
    found = detect_landmarks(fine, fdi=real.fdi, **detect_options)
    n_fine = real.refine.shape[0]
    weights = (found.interpolation(n_fine) @ real.refine).tocsr()
    path = sp.csr_matrix((np.ones(len(found.fissure_path)),
                          (np.arange(len(found.fissure_path)), found.fissure_path)),
                         shape=(len(found.fissure_path), n_fine))
    return LandmarkSet(fdi=real.fdi, names=found.names, kinds=found.kinds,
                       points=np.asarray(weights @ coarse), weights=weights,
                       fissure_weights=(path @ real.refine).tocsr(),
                       flat_radius_mm=found.flat_radius_mm, prominence_mm=found.prominence_mm)


@dataclass(frozen=True, eq=False)
class MemberLandmarks:
    """The landmarks found afresh on each member's own true surface (`detect_on_members`).

    Attributes
    ----------
    points : (K, L, 3) float64
        For each member and landmark, the detected landmark it is matched to (the nearest of its
        kind to where the true correspondence carries it; a ridge: the ridge of the same name), in
        the member's SSM frame (that of its coarse vertices); NaN where none is found, and for
        fissure points (a point on a line is not fixed along it).
    lines : list of (m_k, 3) float64
        Each member's detected central fissure line (empty where none is found).
    """

    points: np.ndarray
    lines: list

    def distance(self, carried: np.ndarray, kinds: Sequence[str]) -> np.ndarray:
        """(K, L) float64 distance of positions `carried` (K, L, 3; same frames) to the detected
        landmarks: to the matched point, or for fissure points to the member's fissure line; NaN
        where not found."""
        carried = np.asarray(carried, dtype=np.float64)
        out = np.linalg.norm(carried - self.points, axis=2)
        fissure = np.array([k == "fissure" for k in kinds], dtype=bool)
        if fissure.any():
            for k, line in enumerate(self.lines):
                out[k, fissure] = (polyline_distance(carried[k, fissure], line) if len(line)
                                   else np.nan)
        return out

    def mapped(self, transforms: Sequence[np.ndarray]) -> "MemberLandmarks":
        """The same landmarks mapped by one 4x4 (similarity) transform per member."""
        points = np.stack([p @ T[:3, :3].T + T[:3, 3] for p, T in zip(self.points, transforms)])
        lines = [line @ T[:3, :3].T + T[:3, 3] if len(line) else line
                 for line, T in zip(self.lines, transforms)]
        return MemberLandmarks(points, lines)


def detect_on_members(landmarks: LandmarkSet, real, members: Sequence[np.ndarray],
                      **detect_options) -> MemberLandmarks:
    """Detect the landmarks afresh on each member's true fine mesh (``real.refine @ members[k]``)
    and match them to `landmarks` as carried there by the true correspondence.

    Parameters
    ----------
    landmarks : LandmarkSet
    real : synth.teeth.ssm.RealSSM
    members : sequence of (n, 3) float
        True coarse SSM vertices of the members (e.g. ``LibraryMember.ssm_vertices``).
    **detect_options
        Passed to `detect_landmarks`.

    Returns
    -------
    MemberLandmarks

    Raises
    ------
    InputError
        If `members` is empty or a member is not (n, 3) like the SSM's coarse vertices.
    """
    n = real.refine.shape[1]
    if len(members) == 0:
        raise InputError("members is empty; expected the true coarse vertices of at least one member")
    points = np.full((len(members), len(landmarks.names), 3), np.nan)
    lines: list = []
    kinds = np.array(landmarks.kinds)
    for k, coarse in enumerate(members):
        coarse = np.asarray(coarse, dtype=np.float64)
        if coarse.shape != (n, 3):
            raise InputError(f"member {k} has vertices of shape {coarse.shape}; expected ({n}, 3), "
                             "the SSM's coarse vertices")
        fine = trimesh.Trimesh(real.refine @ coarse, real.fine_faces, process=False)
        try:
            found = detect_landmarks(fine, fdi=landmarks.fdi, **detect_options)
        except InputError:
            lines.append(np.zeros((0, 3)))
            continue
        lines.append(np.asarray(fine.vertices[found.fissure_path], dtype=np.float64))
        carried = landmarks.carry(coarse)
        for kind in KINDS:
            mine = np.flatnonzero(kinds == kind)
            if not len(mine) or kind == "fissure":
                continue
            if kind == "ridge":
                # a ridge is its pair's: the mesial one is not found again in the distal one
                for i in mine:
                    name = landmarks.names[i]
                    if name in found.names:
                        points[k, i] = found.points[found.names.index(name)]
                continue
            theirs = found.points[found.of_kind(kind)]
            if len(theirs):
                points[k, mine] = theirs[cKDTree(theirs).query(carried[mine])[1]]
    return MemberLandmarks(points, lines)


def landmark_spread(landmarks: LandmarkSet, real, members: Sequence[np.ndarray], *,
                    max_spread_mm: float = 0.15, max_flat_radius_mm: float = 0.6,
                    min_found_fraction: float = 0.9, detected: MemberLandmarks | None = None,
                    **detect_options) -> LandmarkSet:
    """How well each landmark is defined: found again on every member's own surface.

    On member k's true fine mesh the landmarks are detected afresh (`detect_on_members`); each
    carried landmark is compared with the detected landmark it is matched to (fissure points: the
    distance to the detected fissure line). The spread is the mean of that distance over the
    members on which it is found: how far the true correspondence itself carries the landmark
    from where the member's geometry puts it.

    Parameters
    ----------
    landmarks : LandmarkSet
    real : synth.teeth.ssm.RealSSM
    members : sequence of (n, 3) float
        True coarse SSM vertices of the members (e.g. ``LibraryMember.ssm_vertices``).
    max_spread_mm : float, keyword-only
        A landmark spread wider than this is ill-defined.
    max_flat_radius_mm : float, keyword-only
        A cusp or fossa whose top (bottom) within the flat tolerance is wider than this (equivalent
        radius) is ill-defined.
    min_found_fraction : float, keyword-only
        A landmark whose kind is found on fewer of the members than this share is ill-defined.
    detected : MemberLandmarks, keyword-only
        `detect_on_members` of the same members, if already computed.
    **detect_options
        Passed to `detect_landmarks`.

    Returns
    -------
    LandmarkSet
        `landmarks` with ``spread_mm`` and ``ill_defined`` set.

    Raises
    ------
    InputError
        If `members` is empty or a member is not (n, 3) like the SSM's coarse vertices.
    """
    if detected is None:
        detected = detect_on_members(landmarks, real, members, **detect_options)
    carried = np.stack([landmarks.carry(np.asarray(c, dtype=np.float64)) for c in members])
    distance = detected.distance(carried, landmarks.kinds)
    found = np.isfinite(distance)
    fraction = found.mean(axis=0)
    with np.errstate(invalid="ignore"):
        spread = np.where(fraction > 0, np.nansum(distance, axis=0) / np.maximum(found.sum(axis=0), 1),
                          np.inf)
        median = np.array([np.median(d[np.isfinite(d)]) if np.isfinite(d).any() else np.inf
                           for d in distance.T])
    flat = np.nan_to_num(landmarks.flat_radius_mm, nan=0.0) > max_flat_radius_mm
    bad = (spread > max_spread_mm) | flat | (fraction < min_found_fraction)
    return replace(landmarks, spread_mm=spread, ill_defined=bad, spread_median_mm=median,
                   found_fraction=fraction)


# ------------------------------------------------------------------------------------------------
# the landmark error of a build

@dataclass(frozen=True, eq=False)
class LandmarkError:
    """Where a registration puts each landmark on every member, against where it truly is.

    Attributes
    ----------
    landmarks : LandmarkSet
    per_landmark_mm : (K, L) float64
        Distance between the landmark carried by the registration and by the truth, member k.
    across_mm : (K, L) float64
        For fissure points, the distance of the registration's point to member k's true fissure
        line (the error across the line); NaN for the other kinds.
    truth, carried : (K, L, 3) float64
        The true and the registration's positions (normalised frame of each member).
    anchor_off_mm : (L,) float64
        Distance of each landmark's true position on the reference member to the template
        registered there (where it is read from).
    reference_index : int
    on_template : (L,) bool
        ``anchor_off_mm <= max_anchor_off_mm``: the landmark lies on the template. One that does
        not (below the occlusal crop Z_th, where the template has a hole) has no registered
        position, only the nearest template point's, and is left out of every mean.
    geometric_mm, truth_geometric_mm : (K, L) float64
        With `landmark_error`'s ``detected``: the distance of the registration's (and of the true
        correspondence's) landmark to the one member k's own geometry puts there (fissure points:
        to its detected fissure line); NaN where it is not found; empty without ``detected``.
    """

    landmarks: LandmarkSet
    per_landmark_mm: np.ndarray
    across_mm: np.ndarray
    truth: np.ndarray
    carried: np.ndarray
    anchor_off_mm: np.ndarray
    reference_index: int
    on_template: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=bool))
    geometric_mm: np.ndarray = field(default_factory=lambda: np.zeros((0, 0)))
    truth_geometric_mm: np.ndarray = field(default_factory=lambda: np.zeros((0, 0)))

    def per_landmark(self) -> dict[str, float]:
        """Mean error of each landmark over the members (the reference left out), mm (also for
        landmarks off the template, whose number is the nearest template point's)."""
        rows = np.arange(self.per_landmark_mm.shape[0]) != self.reference_index
        return {n: float(e) for n, e in zip(self.landmarks.names, self.per_landmark_mm[rows].mean(axis=0))}

    def summary(self, *, members: Sequence[int] | None = None) -> dict[str, float]:
        """Mean error per kind over the well-defined landmarks on the template and the members
        (the reference left out): ``cusp_mean_mm`` ..., ``fissure_across_mean_mm``; the same over
        every landmark of the kind on the template (``all_cusp_mean_mm`` ...);
        ``ill_defined_mean_mm`` (the ill-defined ones together), counts (``n_off_template``: left
        out, not on the template), ``anchor_off_mean_mm`` (on-template landmarks) and, with
        ``geometric_mm``, ``geometric_<kind>_mean_mm`` / ``_median_mm`` and the same of the truth
        (``truth_geometric_...``) over every on-template landmark of the kind where found."""
        rows = np.arange(self.per_landmark_mm.shape[0]) if members is None else np.asarray(members)
        rows = rows[rows != self.reference_index]
        kinds = np.array(self.landmarks.kinds)
        bad = (self.landmarks.ill_defined if self.landmarks.ill_defined.size
               else np.zeros(len(kinds), bool))
        on = self.on_template if self.on_template.size else np.ones(len(kinds), bool)
        err = self.per_landmark_mm[rows]
        out: dict[str, float] = {}
        def mean(values, use):
            return float(values[:, use].mean()) if use.any() and len(rows) else float("nan")

        for kind in KINDS:
            use = (kinds == kind) & ~bad & on
            out[f"n_{kind}"] = int(use.sum())
            out[f"{kind}_mean_mm"] = mean(err, use)
            if kind == "fissure":
                out["fissure_across_mean_mm"] = mean(self.across_mm[rows], use)
        for kind in KINDS:
            # every landmark of the kind on the template, ill-defined ones included
            out[f"all_{kind}_mean_mm"] = mean(err, (kinds == kind) & on)
            out[f"n_all_{kind}"] = int(((kinds == kind) & on).sum())
        out["all_fissure_across_mean_mm"] = mean(self.across_mm[rows], (kinds == "fissure") & on)
        out["n_ill_defined"] = int((bad & on).sum())
        out["ill_defined_mean_mm"] = mean(err, bad & on)
        out["n_off_template"] = int((~on).sum())
        out["anchor_off_mean_mm"] = float(self.anchor_off_mm[on].mean()) if on.any() else float("nan")
        if self.geometric_mm.size:
            # against each member's own landmarks, every on-template landmark (the geometric
            # error needs no well-defined correspondence), where found
            for kind in KINDS:
                use = (kinds == kind) & on
                for key, values in (("geometric", self.geometric_mm),
                                    ("truth_geometric", self.truth_geometric_mm)):
                    picked = values[rows][:, use]
                    found = np.isfinite(picked).any()
                    out[f"{key}_{kind}_mean_mm"] = float(np.nanmean(picked)) if found else float("nan")
                    # the detector's mismatches on a few members weigh on the mean, not the median
                    out[f"{key}_{kind}_median_mm"] = (float(np.nanmedian(picked)) if found
                                                      else float("nan"))
        return out


def landmark_error(result, library, landmarks: LandmarkSet, *, registered: np.ndarray | None = None,
                   max_anchor_off_mm: float = 0.05, detected: MemberLandmarks | None = None
                   ) -> LandmarkError:
    """Landmark error of a build on a real-SSM library (known truth).

    Each landmark's true position on member k is ``landmarks.carry(ssm_vertices_k)``, mapped by
    member k's normalisation. Its position by the registration: the true position on the reference
    member is located on the template as registered onto that member (``registered[ref]`` with
    ``result.ssm.faces``; for a build from a member this is the reference mesh up to its
    self-registration, and it is where `recon.ssm.quality.correspondence_error` anchors too) as
    barycentric weights on a template triangle, and the same weights are applied to
    ``registered[k]``.

    Parameters
    ----------
    result : BuildResult
        Needs ``registered``, ``reference_index``, ``prepared`` and ``ssm.faces``.
    library : Library
        The library built from; its members must carry `ssm_vertices`.
    landmarks : LandmarkSet
        Landmarks of the library's SSM (`ssm_landmarks`, optionally `landmark_spread`).
    registered : (K, n, 3) float, keyword-only
        Score these registrations (a baseline, the truth, a start-at-truth run) instead of
        ``result.registered``.
    max_anchor_off_mm : float, keyword-only
        A landmark farther than this from the template registered on the reference member is not
        on the template (`LandmarkError.on_template`).
    detected : MemberLandmarks, keyword-only
        `detect_on_members` of the library's members: also score the registration (and the true
        correspondence) against the landmarks each member's own geometry shows
        (`LandmarkError.geometric_mm`).

    Returns
    -------
    LandmarkError

    Raises
    ------
    InputError
        If the library has no known truth, `registered` does not match the build, or the landmarks
        do not fit the library's SSM.
    """
    if library.truth is None or any(m.ssm_vertices is None for m in library.members):
        raise InputError(f"library {library.spec!r} has no known correspondence; use an "
                         "'ssm:PATH[:N]' library")
    registered = result.registered if registered is None else np.asarray(registered, dtype=float)
    if registered.shape != result.registered.shape:
        raise InputError(f"registered is {registered.shape}; expected {result.registered.shape} "
                         "(one registration of the template per library member)")
    n_coarse = library.members[0].ssm_vertices.shape[0]
    if landmarks.weights.shape[1] != n_coarse:
        raise InputError(f"landmarks are weights on {landmarks.weights.shape[1]} vertices; the "
                         f"library's SSM has {n_coarse}: use the landmarks of this tooth's SSM")
    truth = np.zeros((len(library.members), len(landmarks.names), 3))
    lines = []
    for k, (member, prep) in enumerate(zip(library.members, result.prepared)):
        T = prep.normalized.transform
        truth[k] = landmarks.carry(member.ssm_vertices) @ T[:3, :3].T + T[:3, 3]
        lines.append(landmarks.fissure_line(member.ssm_vertices) @ T[:3, :3].T + T[:3, 3])
    ref = result.reference_index
    faces = np.asarray(result.ssm.faces, dtype=np.int64)
    hit = Surface(registered[ref], faces).closest(truth[ref])
    corners = faces[hit.triangle_ids]                                  # (L, 3)
    carried = np.einsum("lc,klcd->kld", hit.barycentric, registered[:, corners])
    per = np.linalg.norm(carried - truth, axis=2)
    across = np.full(per.shape, np.nan)
    fissure = landmarks.of_kind("fissure")
    if fissure.any() and landmarks.fissure_weights.shape[0]:
        for k, line in enumerate(lines):
            across[k, fissure] = polyline_distance(carried[k, fissure], line)
    geometric = truth_geometric = np.zeros((0, 0))
    if detected is not None:
        if detected.points.shape != truth.shape:
            raise InputError(f"detected landmarks are {detected.points.shape}; expected {truth.shape} "
                             "(detect_on_members of this library's members and landmarks)")
        moved = detected.mapped([prep.normalized.transform for prep in result.prepared])
        geometric = moved.distance(carried, landmarks.kinds)
        truth_geometric = moved.distance(truth, landmarks.kinds)
    return LandmarkError(landmarks=landmarks, per_landmark_mm=per, across_mm=across, truth=truth,
                         carried=carried, anchor_off_mm=hit.distances, reference_index=ref,
                         on_template=hit.distances <= max_anchor_off_mm, geometric_mm=geometric,
                         truth_geometric_mm=truth_geometric)
