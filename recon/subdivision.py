"""Loop subdivision as a sparse matrix of the connectivity, built once per template.

Loop's new vertices are fixed linear combinations of the old ones, with weights that depend on the
connectivity alone, so one subdivision step is ``fine = S @ coarse`` for a sparse matrix S of the
faces. A reconstruction subdivides its fitted template (and the per-vertex stability weights along
with it) twice; every template of an SSM has the same faces, so S is built once and each step is a
sparse product, where `trimesh.remesh.subdivide_loop` works out the connectivity again on every call
(nearly all of its time). The vertex order and the fine faces are trimesh's, and the first product
of each operator is checked against trimesh's own subdivision: a connectivity whose result differs
(a non-manifold edge, say) is subdivided by trimesh from then on.

Rules (Loop 1987, as trimesh implements them): the new vertex on an edge (a, b) is 3/8 (a + b) +
1/8 (c + d), with c and d the opposite corners of its two faces, or (a + b) / 2 on a boundary edge;
an old vertex with k neighbours becomes (1 - k beta) v + beta * (sum of the neighbours), beta = (40
- (3 + 2 cos(2 pi / k))^2) / (64 k); an old vertex on the boundary becomes 3/4 v + 1/8 of each
neighbour that is itself on the boundary.

References
----------
Loop C. Smooth subdivision surfaces based on triangles. MS thesis, University of Utah, 1987.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
import trimesh
from trimesh.geometry import faces_to_edges
from trimesh.grouping import unique_rows

from recon.memo import Memo, digest

__all__ = ["LoopOperator", "loop_operator", "subdivide"]

#: Operators kept per process, by connectivity (one per SSM template and subdivision level).
_OPERATORS = Memo(8)
# The check of an operator's first product against trimesh (mm or the scalar's own unit).
_CHECK_TOLERANCE = 1e-9


@dataclass
class LoopOperator:
    """One Loop step of a connectivity: ``fine = matrix @ coarse`` and its faces."""

    matrix: sp.csr_matrix | None   # None: trimesh subdivides this connectivity (the check failed)
    faces: np.ndarray              # (4m, 3) int64, trimesh's fine faces
    checked: bool = False


def _loop_matrix(faces: np.ndarray, n_vertices: int) -> sp.csr_matrix | None:
    """The sparse (n + edges, n) matrix of one Loop step in trimesh's vertex order (old vertices,
    then one per unique edge in `trimesh.grouping.unique_rows` order), or None for a connectivity
    with an edge of more than two faces."""
    edges = faces_to_edges(faces)                      # (3m, 2): (f0, f1), (f1, f2), (f2, f0) per face
    edges.sort(axis=1)
    unique, inverse = unique_rows(edges)
    counts = np.bincount(inverse, minlength=len(unique))
    if counts.max() > 2:
        return None
    opposite = faces[:, [2, 0, 1]].reshape(-1)        # the third corner of each face edge
    n_edges = len(unique)
    a, b = edges[unique, 0], edges[unique, 1]
    interior = counts == 2
    # the opposite corners of each unique edge: the first and the last occurrence
    order = np.argsort(inverse, kind="stable")
    first = np.r_[0, np.cumsum(counts)[:-1]]
    c = opposite[order[first]]
    d = opposite[order[first + counts - 1]]

    rows, cols, vals = [], [], []
    odd = n_vertices + np.arange(n_edges)
    for ends, weight in (((a, b), np.where(interior, 0.375, 0.5)), ((c, d), np.where(interior, 0.125, 0.0))):
        for end in ends:
            rows.append(odd), cols.append(end), vals.append(weight)

    # even vertices: neighbours through the unique edges
    ends = np.r_[a, b]
    others = np.r_[b, a]
    k = np.bincount(ends, minlength=n_vertices)
    boundary_vertex = np.zeros(n_vertices, dtype=bool)
    boundary_vertex[a[~interior]] = True
    boundary_vertex[b[~interior]] = True
    with np.errstate(divide="ignore", invalid="ignore"):
        beta = (40.0 - (2.0 * np.cos(2.0 * np.pi / k) + 3.0) ** 2) / (64.0 * k)
    beta = np.where(k > 0, beta, 0.0)
    inner = ~boundary_vertex[ends]
    rows.append(ends[inner]), cols.append(others[inner]), vals.append(beta[ends[inner]])
    on_rim = boundary_vertex[ends] & boundary_vertex[others]
    rows.append(ends[on_rim]), cols.append(others[on_rim]), vals.append(np.full(on_rim.sum(), 0.125))
    self_weight = np.where(boundary_vertex, 0.75, 1.0 - k * beta)
    rows.append(np.arange(n_vertices)), cols.append(np.arange(n_vertices)), vals.append(self_weight)
    matrix = sp.coo_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
                           shape=(n_vertices + n_edges, n_vertices))
    return matrix.tocsr()


def loop_operator(faces: np.ndarray, n_vertices: int) -> LoopOperator:
    """The Loop step of a connectivity, built on first use and then kept (`recon.memo`)."""
    faces = np.asarray(faces, dtype=np.int64)
    key = digest(faces, options=("loop", int(n_vertices)))
    operator = _OPERATORS.get(key)
    if operator is None:
        operator = LoopOperator(_loop_matrix(faces, int(n_vertices)), np.empty((0, 3), dtype=np.int64))
        _OPERATORS.put(key, operator)
    return operator


def subdivide(values: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """One Loop step of per-vertex values ((n, 3) coordinates, or (n,) / (n, d) scalars): the fine
    values and the fine faces, as `trimesh.remesh.subdivide_loop` gives them for coordinates."""
    values = np.asarray(values, dtype=np.float64)
    faces = np.asarray(faces, dtype=np.int64)
    columns = values.reshape(len(values), -1)
    operator = loop_operator(faces, len(values))
    if not operator.checked:
        # the first product is checked against trimesh's own subdivision of the same values
        fine, operator.faces = _by_trimesh(columns, faces)
        if operator.matrix is not None:
            product = operator.matrix @ columns
            if product.shape != fine.shape or not np.allclose(product, fine, rtol=0, atol=_CHECK_TOLERANCE):
                operator.matrix = None
        operator.checked = True
    elif operator.matrix is None:
        fine, _ = _by_trimesh(columns, faces)
    else:
        fine = operator.matrix @ columns
    return fine.reshape((-1, *values.shape[1:])), operator.faces.copy()


def _by_trimesh(columns: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """trimesh's Loop step of (n, d) values, three columns at a time (it takes coordinates)."""
    width = 3 * -(-columns.shape[1] // 3)
    padded = np.zeros((len(columns), width))
    padded[:, :columns.shape[1]] = columns
    parts = [trimesh.remesh.subdivide_loop(padded[:, i:i + 3], faces) for i in range(0, width, 3)]
    fine = np.hstack([vertices for vertices, _ in parts])[:, :columns.shape[1]]
    return fine, np.asarray(parts[0][1], dtype=np.int64)
