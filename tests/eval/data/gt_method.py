"""A test 'method' (an explicit oracle): writes the ground-truth tooth.ply moved into the camera frame.

Usage: gt_method.py SAMPLE_DIR CAMERA_JSON OUT [--fail]

Reads {sample}/tooth.ply (the suite stages it only because the method lists it in oracle_files),
maps its vertices world -> camera with T_cam_world, and writes an ASCII PLY, so a correct
camera-to-tooth-frame mapping in the suite scores ~0 error even without alignment. Appends one line
to the file in $COUNTER (if set) per call, so tests can count invocations. --fail: print to stderr
and exit 3. Written for the suite tests (tests/eval/test_suite.py); numpy only, to start fast.
"""

import json
import os
import sys

import numpy as np


def read_ply(path):
    import trimesh

    mesh = trimesh.load(path, process=False)
    return np.asarray(mesh.vertices, float), np.asarray(mesh.faces, int)


def main(argv):
    if os.environ.get("COUNTER"):
        with open(os.environ["COUNTER"], "a") as f:
            f.write("call\n")
    if "--fail" in argv:
        print("gt_method: deliberate failure for the test", file=sys.stderr)
        return 3
    sample, camera, out = argv[:3]
    vertices, faces = read_ply(os.path.join(sample, "tooth.ply"))
    T = np.asarray(json.load(open(camera))["T_cam_world"], float)
    cam = vertices @ T[:3, :3].T + T[:3, 3]
    with open(out, "w") as f:
        f.write(f"ply\nformat ascii 1.0\nelement vertex {len(cam)}\nproperty float x\nproperty float y\n"
                f"property float z\nelement face {len(faces)}\nproperty list uchar int vertex_indices\n"
                "end_header\n")
        np.savetxt(f, cam, fmt="%.6f")
        np.savetxt(f, np.column_stack([np.full(len(faces), 3), faces]), fmt="%d")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
