"""Benchmark of the SSM build: registration accuracy on known truth (against no-registration and
rigid/affine-only baselines and the error floor), registration variants, SSM quality, adaptive vs
constant stiffness, speed. Writes one JSON file.

Run:  .venv/bin/python -m bench.ssm --n 50 --out bench/results/ssm.json

On the real-SSM library (independently re-meshed samples of the sjtu-teeth SSM, so the true
correspondence is known) every variant registers the same prepared members (prepared once, by the
default build, whose time includes the preparation); `seconds.register` is each variant's own
registration time. Baselines: 'none' pairs each template vertex with the closest point of every
member after the normalisation alone; 'rigid' and 'affine' first fit one global transform by ICP.

Two references for reading the correspondence error:
- `truth_quality`: compactness, generalisation and specificity of the *true* correspondence (the
  SSM built from the true positions of the template vertices on every member), against which the
  variants' quality measures compare;
- `start_at_truth`: the default NICP started at the true correspondence (`nicp(start=...)`) on
  `--drift-members` members: how far the energy's own minimum lies from the truth (a registration
  cannot be expected to end nearer the truth than where it goes from the truth itself).
Every error summary also splits the mean error into its parts along / across the true surface and
shared by all members / the members' own (`CorrespondenceError.decomposition`).

Landmarks (`recon.ssm.landmarks`): cusp tips, fossae, marginal ridges and central-fissure points of
the SSM mean, carried to every member by the truth and by each registration; `landmarks` holds their
definition and spread (ill-defined ones are left out of the means), and every variant, baseline and
the start-at-truth run get the mean landmark error by kind (`landmarks` in their rows; the
start-at-truth one is the floor), and the geometric landmark error: the distance of each
registration's (and the true correspondence's) landmark to the landmark found afresh on the member's
own surface (`geometric_*` and `truth_geometric_*` keys; `recon.ssm.landmarks.detect_on_members`),
which asks no correspondence of the truth. `--teeth 26 36 45` runs the real-SSM part for several teeth (the
first is stored as `libraries.ssm`, the others as `libraries.ssm_<FDI>`).
"""

from __future__ import annotations

import argparse
import json
import os
import time
import warnings
from dataclasses import replace
from pathlib import Path

import numpy as np

from recon.nicp import global_icp, nicp
from recon.ssm import BuildOptions, build_ssm, load_library
from recon.ssm.build import pca
from recon.ssm.landmarks import KINDS, detect_on_members, landmark_error, landmark_spread, ssm_landmarks
from recon.ssm.quality import compactness, correspondence_error, generalisation, specificity
from synth.core.surface import Surface

_SSM_DIR = Path(__file__).resolve().parent.parent.parent / "shared" / "data" / "sjtu-teeth" / "ssm"

#: Registration variants on the real-SSM library: name -> BuildOptions changes from the default.
VARIANTS: dict[str, dict] = {
    "paper_nicp": {"prealign": "none", "feature_weight_mm": 0.0},
    "affine_prealign": {"feature_weight_mm": 0.0},
    "default": {},
    "default_mean_rerun": {"mean_rerun": True},
    "default_constant_stiffness": {"adaptive": False},
    "paper_nicp_constant_stiffness": {"prealign": "none", "feature_weight_mm": 0.0,
                                      "adaptive": False},
}


def _quality(result) -> dict:
    reg = result.registered
    return {"compactness": [round(float(c), 4) for c in compactness(pca(reg)[2])[:10]],
            "generalisation_mm_vs_k": [round(float(g), 4) for g in generalisation(reg, max_modes=10)],
            "specificity_mm_vs_k": [round(float(s), 4)
                                    for s in specificity(reg, n_random=200, max_modes=10)]}


def _registration(result) -> dict:
    return {"nicp_rms_mm_median": float(np.median(result.rms_mm)),
            "nicp_rms_mm_max": float(np.max(result.rms_mm)),
            "seconds": {k: round(v, 2) for k, v in result.seconds.items()},
            "n_warnings": len(result.warnings)}


def _closest(mesh, points: np.ndarray) -> np.ndarray:
    return Surface(mesh.vertices, mesh.faces).closest(points).points


def _landmark_summary(result, library, marks, *, registered=None, members=None) -> dict:
    landmarks, detected = marks
    err = landmark_error(result, library, landmarks, registered=registered, detected=detected)
    return _round(err.summary(members=members))


def _baselines(result, library, marks) -> dict:
    """Correspondence and landmark error of the template vertices after no / rigid / affine
    registration."""
    v = np.asarray(result.reference.vertices)
    out = {}
    for kind in ("none", "rigid", "affine"):
        t = time.perf_counter()
        registered = []
        for p in result.prepared:
            M = global_icp(result.reference, p.mesh, kind=kind)
            registered.append(_closest(p.mesh, v @ M[:, :3].T + M[:, 3]))
        registered = np.stack(registered)
        summary = correspondence_error(result, library, registered=registered).summary()
        out[kind] = {"truth": summary, "seconds": round(time.perf_counter() - t, 2),
                     "landmarks": _landmark_summary(result, library, marks,
                                                    registered=registered)}
        print("baseline", kind, json.dumps(out[kind]), flush=True)
    return out


def _start_at_truth(result, err, count: int, library, marks) -> dict:
    """The default NICP on `count` members (not the reference's), started at the true positions;
    its landmark error on those members is the floor of the landmark error."""
    o = result.options
    ref = result.reference_index
    members = [k for k in np.linspace(0, len(result.prepared) - 1, count + 1).astype(int)
               if k != ref][:count]
    drift, rms = [], []
    started = err.truth.copy()
    t = time.perf_counter()
    for k in members:
        r = nicp(result.reference, result.prepared[k].mesh, start=err.truth[k], stiffness=o.stiffness,
                 beta=o.beta, adaptive=o.adaptive, max_iterations_per_level=o.max_iterations_per_level,
                 feature_weight_mm=o.feature_weight_mm, feature_radius_mm=o.feature_radius_mm,
                 symmetric_weight=o.symmetric_weight)
        drift.append(float(np.linalg.norm(r.vertices - err.truth[k], axis=1).mean()))
        rms.append(r.rms_mm)
        started[k] = r.vertices
    return {"members": [int(k) for k in members], "drift_from_truth_mean_mm": float(np.mean(drift)),
            "default_error_on_these_mm": float(err.per_vertex_mm[members].mean()),
            "nicp_rms_mm_median": float(np.median(rms)), "seconds": round(time.perf_counter() - t, 2),
            "landmarks": _landmark_summary(result, library, marks, registered=started,
                                           members=members),
            "default_landmarks_on_these": _landmark_summary(result, library, marks,
                                                            members=members)}


def _round(d: dict) -> dict:
    return {k: (round(v, 4) if isinstance(v, float) else v) for k, v in d.items()}


def _landmark_definition(library) -> tuple:
    """The SSM mean's landmarks with their spread over the library members' true surfaces, and
    the landmarks found on every member (for the geometric error)."""
    t = time.perf_counter()
    real = library.truth
    members = [m.ssm_vertices for m in library.members]
    landmarks = ssm_landmarks(real)
    detected = detect_on_members(landmarks, real, members)
    landmarks = landmark_spread(landmarks, real, members, detected=detected)
    table = landmarks.table()
    counts = {kind: int(landmarks.of_kind(kind).sum()) for kind in KINDS}
    info = {"counts": counts, "n_ill_defined": int(landmarks.ill_defined.sum()),
            "ill_defined": [{k: r[k] for k in ("name", "spread_mm", "spread_median_mm",
                                               "found_fraction", "flat_radius_mm")}
                            for r in table if r["ill_defined"]],
            "table": table, "seconds": round(time.perf_counter() - t, 2)}
    return (landmarks, detected), info


def _real_ssm_entry(args, fdi: int) -> dict:
    t = time.perf_counter()
    library = load_library(f"ssm:{args.ssm_dir}:{args.n}", fdi=fdi)
    entry: dict = {"tooth": fdi, "library_seconds": round(time.perf_counter() - t, 2)}
    marks, entry["landmarks"] = _landmark_definition(library)
    landmarks, detected = marks
    print("landmarks", fdi, json.dumps({k: v for k, v in entry["landmarks"].items() if k != "table"}),
          flush=True)
    for row in entry["landmarks"]["table"]:
        if row["kind"] != "fissure":
            print("  ", json.dumps(row), flush=True)
    options = BuildOptions(percentile=args.z_percentile)
    default = build_ssm(library, options=options)
    err = correspondence_error(default, library)
    entry["floor"] = {"anchor_off_true_surface_mm_interior": err.summary()[
        "floor_anchor_off_surface_mm_interior"],
        "truth_off_prepared_surface_mm_interior": err.summary()[
        "floor_truth_off_prepared_mm_interior"],
        # the true correspondence of the template vertices, read between them like a registration
        "landmarks_truth_interpolated": _landmark_summary(default, library, marks,
                                                          registered=err.truth)}
    truth = replace(default, registered=err.truth)
    entry["truth_quality"] = _quality(truth)
    print("truth quality", json.dumps(entry["truth_quality"]), flush=True)
    if args.drift_members > 0:
        entry["start_at_truth"] = _start_at_truth(default, err, args.drift_members, library, marks)
        print("start at truth", json.dumps(entry["start_at_truth"]), flush=True)
    if not args.no_baselines:
        entry["baselines"] = _baselines(default, library, marks)
    entry["variants"] = {}
    for name in args.variants:
        result = default if name == "default" else build_ssm(
            library, options=replace(options, **VARIANTS[name]), prepared=default.prepared)
        lm = landmark_error(result, library, landmarks, detected=detected)
        row = {"truth": _round(correspondence_error(result, library).summary()),
               "landmarks": _round(lm.summary()),
               "landmarks_per_name_mm": _round(lm.per_landmark()),
               "landmarks_off_template": [n for n, on in zip(landmarks.names, lm.on_template) if not on],
               **_registration(result)}
        if name in ("default", "default_constant_stiffness", "paper_nicp") and not args.no_quality:
            row.update(_quality(result))
        entry["variants"][name] = row
        print("ssm", fdi, name, json.dumps(row), flush=True)
    pairs = [("default", "default_constant_stiffness"), ("paper_nicp", "paper_nicp_constant_stiffness")]
    entry["adaptive_minus_constant_landmarks_mm"] = {
        f"{a} - {b}": {key: round(entry["variants"][a]["landmarks"][key]
                                  - entry["variants"][b]["landmarks"][key], 4)
                       for kind in (*KINDS, "fissure_across")
                       for key in (f"{kind}_mean_mm", f"all_{kind}_mean_mm")}
        for a, b in pairs if a in entry["variants"] and b in entry["variants"]}
    if entry["adaptive_minus_constant_landmarks_mm"]:
        print("adaptive - constant", json.dumps(entry["adaptive_minus_constant_landmarks_mm"]),
              flush=True)
    entry["build_seconds_default"] = round(default.seconds["total"], 2)
    return entry


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n", type=int, default=50, help="library members (default 50)")
    parser.add_argument("--tooth", type=int, default=26,
                        help="tooth of the procedural library, and of the real-SSM one without --teeth")
    parser.add_argument("--teeth", type=int, nargs="+", default=None,
                        help="teeth of the real-SSM library, e.g. 26 36 45 (default: --tooth)")
    parser.add_argument("--ssm-dir", type=Path, default=_SSM_DIR)
    parser.add_argument("--variants", nargs="*", default=list(VARIANTS), choices=list(VARIANTS),
                        help="registration variants on the real-SSM library (default all)")
    parser.add_argument("--no-procedural", action="store_true",
                        help="skip the procedural library")
    parser.add_argument("--no-baselines", action="store_true",
                        help="skip the none / rigid / affine baselines")
    parser.add_argument("--no-quality", action="store_true",
                        help="skip compactness / generalisation / specificity of the variants")
    parser.add_argument("--drift-members", type=int, default=10,
                        help="members for the start-at-truth run (default 10; 0 skips it)")
    parser.add_argument("--z-percentile", type=float, default=BuildOptions().percentile,
                        help="occlusal crop of every build (ssm build --z-percentile; default the "
                             "paper's 70; 20 keeps the walls, the fossa and the fissure)")
    parser.add_argument("--out", type=Path, default=Path("bench/results/ssm.json"))
    args = parser.parse_args()
    warnings.simplefilter("ignore")
    teeth = args.teeth or [args.tooth]
    out: dict = {"z_percentile": args.z_percentile, "n": args.n, "tooth": teeth[0], "teeth": teeth,
                 "cpus": os.cpu_count(),
                 "load_average_at_start": [round(x, 2) for x in os.getloadavg()],
                 "default_options": {k: (list(v) if isinstance(v, tuple) else v)
                                     for k, v in BuildOptions().__dict__.items()},
                 "variants": VARIANTS, "libraries": {}}
    for i, fdi in enumerate(teeth):
        out["libraries"]["ssm" if i == 0 else f"ssm_{fdi}"] = _real_ssm_entry(args, fdi)
        # written after every tooth, so that a long run leaves what it has
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(out, indent=1))

    if not args.no_procedural:
        t = time.perf_counter()
        library = load_library(f"procedural:{args.n}", fdi=args.tooth)
        entry = {"library_seconds": round(time.perf_counter() - t, 2)}
        for adaptive in (True, False):
            result = build_ssm(library, options=BuildOptions(adaptive=adaptive))
            q = {**_quality(result), **_registration(result)}
            entry["adaptive" if adaptive else "constant"] = q
            print("procedural", adaptive, json.dumps(q), flush=True)
        out["libraries"]["procedural"] = entry
    out["load_average_at_end"] = [round(x, 2) for x in os.getloadavg()]
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(out, indent=1))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
