"""Predictions: reading a predicted surface (mesh or points, mm), mapping it out of the camera frame.

A reconstruction method writes its prediction in the CAMERA frame (OpenCV axes, mm); the ground truth
is in the tooth (world) frame, so a prediction is mapped with inv(T_cam_world) from the sample's
camera.json before it is scored (`eval.suite`, `eval.report`).

A prediction mesh keeps its vertices as the file has them (order and count: no merging of duplicates,
no dropping of unreferenced ones), so per-vertex data written beside it (a method's ``pred.sigma.npy``,
`eval.calibration`) stays aligned with them.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import trimesh

from synth.core.errors import InputError
from synth.core.meshio import UNIT_SCALES, VTK_EXTENSIONS, mesh_in_mm, read_geometry

__all__ = ["load_prediction", "camera_to_world", "prediction_in_world"]


def load_prediction(path: Path, *, units: str = "mm") -> trimesh.Trimesh | np.ndarray:
    """A predicted surface as a mesh, or as (n, 3) points when the file has no faces; mm. Any file
    trimesh reads (PLY, OBJ, STL, OFF, ...) or VTK PolyData (.vtp, .vtk).

    Returns
    -------
    trimesh.Trimesh or (n, 3) float64
        The mesh with its vertices in the file's order and number (unprocessed; ``metadata`` holds
        'file', 'units' and 'scale_to_mm'), or the points in the file's order; mm.

    Raises
    ------
    InputError
        If the file is missing or unreadable, holds no points, has non-finite vertices or faces that
        index missing vertices, or `units` is unknown.
    """
    if not path.exists():
        raise InputError(f"prediction {path} does not exist")
    if path.suffix.lower() in VTK_EXTENSIONS:
        loaded = read_geometry(path)  # its errors name the file
    else:
        try:
            loaded = trimesh.load(path, process=False)
        except Exception as error:  # trimesh raises many types for bad files
            raise InputError(f"prediction {path} could not be read as a mesh or point cloud: {error}") from None
    if isinstance(loaded, trimesh.PointCloud):
        points = np.asarray(loaded.vertices, dtype=np.float64) * UNIT_SCALES[units]
        if len(points) == 0:
            raise InputError(f"prediction {path} holds no points")
        return points
    # not synth.core.meshio.load_mesh: it merges duplicate vertices and drops unreferenced ones,
    # which would shift per-vertex data written beside the prediction
    return mesh_in_mm(loaded, path, units, process=False)


def camera_to_world(points: np.ndarray, T_cam_world: np.ndarray) -> np.ndarray:
    """Map camera-frame points into the world (tooth) frame: inv(T_cam_world).

    Parameters
    ----------
    points : (n, 3) float
        Camera frame (OpenCV axes), mm.
    T_cam_world : (4, 4) float
        camera.json's world-to-camera transform.

    Returns
    -------
    (n, 3) float64
        World frame, mm.
    """
    T = np.linalg.inv(np.asarray(T_cam_world, dtype=np.float64))
    return np.asarray(points, dtype=np.float64) @ T[:3, :3].T + T[:3, 3]


def prediction_in_world(pred_path: Path, camera_json: Path) -> trimesh.Trimesh | np.ndarray:
    """The prediction at `pred_path` (camera frame, mm) mapped into the world (tooth) frame with
    inv(T_cam_world) of `camera_json`: a mesh, or (n, 3) float64 points, vertices in the file's order
    and number (`load_prediction`).

    Raises
    ------
    InputError
        From `load_prediction`.
    """
    pred = load_prediction(pred_path)
    T = np.asarray(json.loads(camera_json.read_text())["T_cam_world"], dtype=np.float64)
    if isinstance(pred, trimesh.Trimesh):
        moved = pred.copy()
        moved.vertices = camera_to_world(pred.vertices, T)
        return moved
    return camera_to_world(pred, T)
