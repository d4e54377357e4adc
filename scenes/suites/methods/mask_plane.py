"""A crude example method for suites: the tooth's mask back-projected onto a fronto-parallel plane.

Usage (a suite's command template):  {python} methods/mask_plane.py {image} {camera} {mask} {out}

It reads only the dataset contract (image.png is ignored; camera.json; mask.png) and writes a PLY in
the CAMERA frame (OpenCV axes, mm): the undistorted mask pixels on the plane z = the depth of the
world origin (the tooth's centroid, from T_cam_world). It is a floor to beat, not a reconstruction;
copy this file to plug in your own method: read the inputs, write `out`, exit 0 (non-zero = failure,
stderr is recorded).
"""

import json
import sys

import cv2
import numpy as np
import trimesh


def main(image_path: str, camera_path: str, mask_path: str, out_path: str, step: int = 2) -> int:
    camera = json.loads(open(camera_path).read())
    K, dist = np.asarray(camera["K"], float), np.asarray(camera["dist"], float)
    depth_mm = float(np.asarray(camera["T_cam_world"], float)[2, 3])
    mask = cv2.imread(mask_path, cv2.IMREAD_GRAYSCALE)
    if mask is None or not (mask > 0).any():
        print(f"{mask_path}: no tooth pixels", file=sys.stderr)
        return 1
    inside = mask[::step, ::step] > 0
    rows, cols = np.nonzero(inside)
    index = -np.ones(inside.shape, int)
    index[rows, cols] = np.arange(len(rows))
    pixels = np.stack([cols * step, rows * step], axis=1).astype(np.float64)
    criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 200, 1e-12)
    normalized = cv2.undistortPointsIter(pixels[:, None], K, dist, None, None, criteria)[:, 0]
    vertices = np.column_stack([normalized * depth_mm, np.full(len(normalized), depth_mm)])
    a, b, c, d = index[:-1, :-1], index[:-1, 1:], index[1:, :-1], index[1:, 1:]
    full = (a >= 0) & (b >= 0) & (c >= 0) & (d >= 0)
    faces = np.concatenate([np.stack([a[full], c[full], b[full]], 1), np.stack([b[full], c[full], d[full]], 1)])
    if len(faces) == 0:
        print(f"{mask_path}: the mask is too thin to triangulate", file=sys.stderr)
        return 1
    trimesh.Trimesh(vertices, faces, process=False).export(out_path)
    return 0


if __name__ == "__main__":
    if len(sys.argv) != 5:
        print("usage: mask_plane.py IMAGE CAMERA MASK OUT", file=sys.stderr)
        sys.exit(2)
    sys.exit(main(*sys.argv[1:]))
