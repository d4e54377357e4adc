"""An independent triangulation of a closed surface: marching cubes of its signed distance.

Used where a surface must not share a model's triangulation (re-meshed SSM samples: a teeth source
``ssm:PATH?remesh_mm=X``, SSM libraries `recon.ssm.library`), so nothing downstream can lean on a
known vertex correspondence.
"""

from __future__ import annotations

import numpy as np
import trimesh

from synth.core.surface import Surface

__all__ = ["remesh_marching_cubes"]


def remesh_marching_cubes(mesh: trimesh.Trimesh, *, pitch_mm: float = 0.15,
                          rng: np.random.Generator) -> trimesh.Trimesh:
    """An independent triangulation of a closed mesh: marching cubes of its signed distance.

    Parameters
    ----------
    mesh : trimesh.Trimesh
        Watertight surface, mm.
    pitch_mm : float, keyword-only
        Grid spacing.
    rng : numpy.random.Generator, keyword-only
        Draws the grid's sub-voxel offset.

    Returns
    -------
    trimesh.Trimesh
        Outward-wound, vertices on the zero level set (up to marching-cubes interpolation).
    """
    from skimage.measure import marching_cubes

    lo = mesh.bounds[0] - 3 * pitch_mm + rng.uniform(0, pitch_mm, 3)
    shape = np.ceil((mesh.bounds[1] + 3 * pitch_mm - lo) / pitch_mm).astype(int)
    axes = [lo[k] + pitch_mm * np.arange(shape[k]) for k in range(3)]
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
    sdf = _narrow_band_sdf(Surface(mesh.vertices, mesh.faces), grid, shape, pitch_mm)
    verts, faces, _, _ = marching_cubes(sdf, level=0.0, spacing=(pitch_mm,) * 3)
    # skimage winds faces with normals towards increasing values (outward for a signed distance)
    out = trimesh.Trimesh(verts + lo, faces[:, ::-1], process=True)
    if out.volume < 0:
        out.invert()
    return out


def _narrow_band_sdf(surface: Surface, grid: np.ndarray, shape: np.ndarray, pitch_mm: float
                     ) -> np.ndarray:
    """The signed distance on a grid where marching cubes reads it, its sign elsewhere.

    Marching cubes interpolates only along the edges of cells whose corners differ in sign, and
    every corner of such a cell has a point of the other sign in its 3x3x3 neighbourhood. So the
    exact distance is needed only there; the other points get +-2 pitch by the sign (the same ray
    parity `Surface.signed_distance` signs with), and the mesh is the one of the full field, at a
    fraction of the cost (the distance query dominates: most of the grid is far from the surface).
    """
    from scipy import ndimage

    inside = surface.inside(grid).reshape(tuple(shape))
    cube = np.ones((3, 3, 3), bool)
    band = ndimage.binary_dilation(inside, cube) & ndimage.binary_dilation(~inside, cube)
    sdf = np.where(inside, -2.0 * pitch_mm, 2.0 * pitch_mm)
    flat = band.ravel()
    sdf.ravel()[flat] = surface.signed_distance(grid[flat])
    return sdf
