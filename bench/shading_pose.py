"""Benchmark: does the shading choose the right pose among the silhouette alignment's candidates?

Per sample of the given datasets (oracle mask, the sjtu SSM of the tooth), this script takes the
polished candidate poses of the template alignment (`recon.align.align_candidates`, the aligned SSM
mean), scores each by the shading energy of `recon.shading.ShadingTarget` on the undistorted
image.png (the LED at `--led-mm`, as `shading-pose` runs it) and on the undistorted ground-truth
diffuse.png, and measures each candidate's rotation against the pose of the oracle 3D fit of the
same SSM to tooth.ply (`recon.ssm.fit.fit_ssm`, 10 modes, carried into the camera frame by
camera.json). It reports, per case and per tooth, the rotation error of the alignment's own choice
(`align_template`: the best IoU of its 4 candidates), of the best-IoU and the lowest-energy of the
`--candidates` candidates, and of the nearest candidate. Also the energies of the ground-truth mesh
and of the oracle fit at their true poses (the model's floor), and the suites' pose score of the
oracle fit at its own pose (`oracle_fit_pose_error_deg`: the rotation of the local similarity
alignment to the ground truth that `eval.evaluation` reads as a pose error; what the best shape of
these modes, placed as well as it can be, already scores). Writes one JSON file.

    python bench/shading_pose.py --dataset DIR [--dataset DIR ...] --out bench/results/shading_pose.json
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import trimesh

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

from eval.alignment import rotation_between_deg  # noqa: E402
from eval.evaluation import evaluate  # noqa: E402
from recon.align import align_candidates, align_template, mesial_quadrant, undistort_mask  # noqa: E402
from recon.methods_builtin import resolve_ssm, sjtu_ssm_dir  # noqa: E402
from recon.shading import ShadingTarget, shading_energies, shape_vertices  # noqa: E402
from recon.ssm.fit import UPRIGHT_DEG, fit_ssm  # noqa: E402
from synth.core.camera import Camera  # noqa: E402
from synth.core.dataset import SampleFile, decode  # noqa: E402
from synth.core.meshio import load_mesh  # noqa: E402
from synth.core.transform import Similarity  # noqa: E402
from synth.teeth.ssm import load_real_ssm  # noqa: E402


def run_case(sample: Path, *, candidates: int, led_mm: list[float]) -> dict:
    """The module docstring's measures on one sample."""
    camera = Camera.load(sample / SampleFile.CAMERA)
    scene = json.loads((sample / "scene.json").read_text())
    tooth = int(scene["tooth"]["fdi"])
    ssm = resolve_ssm("sjtu", tooth)
    K = camera.K
    mask = undistort_mask(decode(sample / SampleFile.MASK) > 0, camera)
    image = cv2.undistort(decode(sample / SampleFile.IMAGE), K, camera.dist)
    diffuse = cv2.undistort(decode(sample / SampleFile.DIFFUSE), K, camera.dist)
    gt = load_mesh(sample / SampleFile.TOOTH, units="mm")
    T_cam_world = Similarity.from_matrix(camera.T_cam_world)
    oracle = fit_ssm(load_real_ssm(sjtu_ssm_dir(), tooth), gt, n_modes=10, max_tilt_deg=UPRIGHT_DEG)
    true_pose = T_cam_world.compose(Similarity(oracle.scale, oracle.rotation, oracle.translation))
    prior = mesial_quadrant(camera.T_cam_world)
    template = ssm.mesh()
    own = align_template(template, mask, K, mesial_prior=prior)
    found = align_candidates(template, mask, K, n_refine=candidates, mesial_prior=prior)
    poses = [c.pose for c in found]
    on_image = shading_energies(ShadingTarget(image, mask, K, led_mm=led_mm), ssm, poses)
    truth_target = ShadingTarget(diffuse, mask, K, led_mm=scene["light"]["offset_mm"], exclude_brightest=0.0)
    on_diffuse = shading_energies(truth_target, ssm, poses)
    errors = [rotation_between_deg(p.rotation, true_pose.rotation) for p in poses]
    gt_cam = T_cam_world.apply(np.asarray(gt.vertices))
    oracle_cam = shape_vertices(ssm, np.asarray(oracle.coefficients), true_pose)
    T_world_cam = T_cam_world.inverse()
    return {
        "sample": str(sample), "tooth": tooth,
        "alignment_deg": rotation_between_deg(own.pose.rotation, true_pose.rotation),
        "best_iou_deg": errors[0], "lowest_energy_deg": errors[int(np.argmin(on_image))],
        "lowest_energy_on_diffuse_deg": errors[int(np.argmin(on_diffuse))], "nearest_deg": min(errors),
        "candidates": [{"iou": c.iou, "energy": float(e), "energy_on_diffuse": float(d), "rotation_deg": r}
                       for c, e, d, r in zip(found, on_image, on_diffuse, errors)],
        "energy_of_truth_on_diffuse": truth_target.energy(gt_cam, np.asarray(gt.faces)),
        "energy_of_oracle_fit_on_diffuse": truth_target.energy(*oracle_cam),
        # the floor of the suites' pose score for these modes: the oracle fit, placed at its own
        # pose and scored as a method's output is (`eval.evaluation.evaluate`, in the tooth frame)
        "oracle_fit_pose_error_deg": evaluate(trimesh.Trimesh(T_world_cam.apply(oracle_cam[0]), oracle_cam[1],
                                                              process=False), gt, align=True,
                                              n_samples=10000).pose.rotation_deg}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--dataset", type=Path, action="append", required=True, help="a dataset folder")
    parser.add_argument("--candidates", type=int, default=8, help="polished candidates of the alignment")
    parser.add_argument("--led-mm", type=float, nargs=3, default=[3.0, 0.0, 0.0],
                        help="the LED position the method assumes, camera frame, mm")
    parser.add_argument("--out", type=Path, default=REPO / "bench/results/shading_pose.json")
    args = parser.parse_args(argv)
    rows = []
    t0 = time.perf_counter()
    for dataset in args.dataset:
        for sample in sorted(p for p in (dataset / "samples").iterdir() if (p / SampleFile.IMAGE).is_file()):
            row = run_case(sample, candidates=args.candidates, led_mm=args.led_mm)
            rows.append(row)
            print(f"{sample}: alignment {row['alignment_deg']:.1f} deg, lowest energy "
                  f"{row['lowest_energy_deg']:.1f}, nearest {row['nearest_deg']:.1f}", flush=True)
    summary = {}
    for tooth in sorted({r["tooth"] for r in rows}):
        group = [r for r in rows if r["tooth"] == tooth]
        keys = ("alignment_deg", "best_iou_deg", "lowest_energy_deg", "lowest_energy_on_diffuse_deg",
                "nearest_deg", "oracle_fit_pose_error_deg")
        summary[str(tooth)] = {key: round(float(np.mean([r[key] for r in group])), 2) for key in keys}
        summary[str(tooth)]["cases"] = len(group)
        summary[str(tooth)]["alignment_over_45deg"] = sum(r["alignment_deg"] > 45 for r in group)
        summary[str(tooth)]["lowest_energy_over_45deg"] = sum(r["lowest_energy_deg"] > 45 for r in group)
    report = {"benchmark": "shading_pose", "datasets": [str(d) for d in args.dataset],
              "candidates": args.candidates, "led_mm": args.led_mm, "summary": summary, "rows": rows,
              "seconds": time.perf_counter() - t0,
              "machine": {"cpus": os.cpu_count(), "platform": platform.platform(),
                          "loadavg_1min": os.getloadavg()[0]}}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(report, indent=1))
    print(json.dumps(summary, indent=1))
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
