"""Contact sheets: a grid of shaded off-screen views of tooth meshes, one row of views per tooth."""

from __future__ import annotations

import math
import os
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np
import trimesh
from PIL import Image, ImageDraw, ImageFont

from synth.core.errors import InputError
from synth.core.io import atomic_path
from synth.core.paths import output_file

__all__ = ["VIEWS", "offscreen_pyvista", "render_views", "contact_sheet", "write_contact_sheet"]

# View directions in the tooth local frame (+Z occlusal, +Y mesial): where the camera sits, looking at
# the origin, and the screen-up vector.
VIEWS: dict[str, tuple[tuple[float, float, float], tuple[float, float, float]]] = {
    "occlusal": ((0.0, 0.0, 1.0), (0.0, 1.0, 0.0)),
    "buccal": ((1.0, 0.0, 0.25), (0.0, 0.0, 1.0)),
    "lingual": ((-1.0, 0.0, 0.25), (0.0, 0.0, 1.0)),
    "mesial": ((0.0, 1.0, 0.25), (0.0, 0.0, 1.0)),
    "oblique": ((0.6, -0.5, 0.8), (0.0, 0.0, 1.0)),
}


def offscreen_pyvista():
    """pyvista, ready for off-screen plots: VTK's warning that there is no X display (it renders
    off screen without one) is silenced, errors still print."""
    import vtk

    vtk.vtkLogger.SetStderrVerbosity(vtk.vtkLogger.VERBOSITY_ERROR)
    import pyvista as pv

    return pv


def _check_views(views: Sequence[str]) -> None:
    unknown = [v for v in views if v not in VIEWS]
    if unknown or not views:
        raise InputError(f"view(s) {unknown or list(views)!r} not known; expected one or more of "
                         f"{sorted(VIEWS)}")


def render_views(meshes: Sequence[trimesh.Trimesh], *, views: Sequence[str] = ("occlusal", "oblique"),
                 tile_px: int = 256, progress: Callable[[int], None] | None = None
                 ) -> list[list[np.ndarray]]:
    """Render each mesh from each view, off screen, with a common scale across all meshes.

    Parameters
    ----------
    meshes : sequence of trimesh.Trimesh
        Meshes in a tooth local frame (+Z occlusal), mm.
    views : sequence of str
        Keys of `VIEWS`.
    tile_px : int
        Side length of each square tile in pixels.
    progress : callable, optional
        Called with 1 after each mesh, e.g. a tqdm bar's `update`.

    Returns
    -------
    list of list of (tile_px, tile_px, 3) uint8
        ``tiles[i][j]`` is mesh i seen from view j.

    Raises
    ------
    InputError
        If a view is unknown or a mesh is empty.
    """
    _check_views(views)
    pv = offscreen_pyvista()  # imported here: VTK start-up costs ~1 s and only sheets need it

    radius = 0.0
    for i, mesh in enumerate(meshes):
        if len(mesh.faces) == 0:
            raise InputError(f"mesh {i} has no faces; a contact sheet needs triangle meshes")
        radius = max(radius, float(np.linalg.norm(mesh.vertices - mesh.bounds.mean(axis=0), axis=1).max()))

    plotter = pv.Plotter(off_screen=True, window_size=(tile_px, tile_px))
    plotter.set_background("white")
    tiles: list[list[np.ndarray]] = []
    try:
        for mesh in meshes:
            centre = mesh.bounds.mean(axis=0)
            faces = np.hstack([np.full((len(mesh.faces), 1), 3), mesh.faces]).ravel()
            actor = plotter.add_mesh(pv.PolyData(np.asarray(mesh.vertices), faces), color="#f3eee2",
                                     smooth_shading=True, specular=0.3, specular_power=20)
            row = []
            for view in views:
                direction, up = VIEWS[view]
                d = np.asarray(direction) / np.linalg.norm(direction)
                plotter.camera.focal_point = tuple(centre)
                plotter.camera.position = tuple(centre + d * radius * 6.0)
                plotter.camera.up = up
                plotter.camera.parallel_projection = True
                plotter.camera.parallel_scale = radius * 1.05
                plotter.reset_camera_clipping_range()
                plotter.render()
                row.append(np.asarray(plotter.screenshot(return_img=True))[..., :3].copy())
            plotter.remove_actor(actor)
            tiles.append(row)
            if progress is not None:
                progress(1)
    finally:
        plotter.close()
    return tiles


def contact_sheet(meshes: Sequence[trimesh.Trimesh], labels: Sequence[str], *,
                  views: Sequence[str] = ("occlusal", "oblique"), tile_px: int = 256,
                  columns: int | None = None,
                  progress: Callable[[int], None] | None = None) -> np.ndarray:
    """A grid image of the meshes: each cell holds one mesh's views side by side and its label.

    Parameters
    ----------
    meshes : sequence of trimesh.Trimesh
        Meshes in a tooth local frame, mm; all drawn at the same scale.
    labels : sequence of str
        One caption per mesh.
    views, tile_px, progress
        As in `render_views`.
    columns : int, optional
        Cells per row; by default about square.

    Returns
    -------
    (H, W, 3) uint8
        The sheet.

    Raises
    ------
    InputError
        If there are no meshes or the labels do not match them.
    """
    if len(meshes) == 0:
        raise InputError("no meshes to put on a contact sheet")
    if len(labels) != len(meshes):
        raise InputError(f"{len(labels)} labels for {len(meshes)} meshes; give one label per mesh")
    tiles = render_views(meshes, views=views, tile_px=tile_px, progress=progress)
    n = len(meshes)
    cols = columns or max(1, math.ceil(math.sqrt(n / len(views))))
    rows = math.ceil(n / cols)
    caption = 18
    cell_w, cell_h = tile_px * len(views), tile_px + caption
    sheet = Image.new("RGB", (cols * cell_w, rows * cell_h), "white")
    draw = ImageDraw.Draw(sheet)
    font = ImageFont.load_default()
    for i, (row, label) in enumerate(zip(tiles, labels)):
        x0, y0 = (i % cols) * cell_w, (i // cols) * cell_h
        for j, tile in enumerate(row):
            sheet.paste(Image.fromarray(tile), (x0 + j * tile_px, y0 + caption))
        draw.text((x0 + 4, y0 + 3), label, fill=(40, 40, 40), font=font)
        draw.rectangle((x0, y0, x0 + cell_w - 1, y0 + cell_h - 1), outline=(200, 200, 200))
    return np.asarray(sheet)


def write_contact_sheet(image: np.ndarray, path: str | os.PathLike) -> Path:
    """Write `image` as a PNG atomically (a temporary file renamed into place).

    Raises
    ------
    InputError
        If `path` does not end in .png, or its folder cannot be made (`synth.core.paths.output_file`).
    """
    path = output_file(path, suffixes=(".png",), what="contact sheet path")
    with atomic_path(path) as tmp:
        Image.fromarray(image).save(tmp, format="PNG")
    return path
