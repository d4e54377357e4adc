"""recon's subcommands: `toothbench ssm build|info` and `toothbench reconstruct`."""

from __future__ import annotations

import argparse
import json
import warnings
from pathlib import Path
from typing import Any

import numpy as np

from recon.learned_prior import reconstruct_learned, write_prediction
from recon.method_registry import SIBLINGS_DIR, SampleInputs
from recon.methods import get_method
from recon.methods_builtin import occlusal_patch_note, resolve_ssm
from recon.reconstruction import reconstruct
from recon.relief import reconstruct_relief
from recon.ssm import BuildOptions, build_ssm, load_library, load_ssm, save_ssm
from recon.ssm.quality import compactness
from synth.core.camera import Camera
from synth.core.dataset import SampleFile, decode
from synth.core.errors import InputError
from synth.core.io import atomic_write
from synth.core.options import option_value
from synth.core.paths import output_file
from synth.core.progress import logger, progress_bar

__all__ = ["register", "TWO_VIEW_METHODS"]

#: The methods `toothbench reconstruct` runs on several views of one tooth (``--other-view``).
TWO_VIEW_METHODS = ("two-view", "two-view-relief")

_LOG = logger(__name__)


def register(subparsers: argparse._SubParsersAction, *, formatter_class: type) -> None:
    """Add recon's commands to the top-level parser."""
    ssm = subparsers.add_parser(
        "ssm", help="build or inspect a statistical shape model of one tooth type",
        formatter_class=formatter_class,
        description="Statistical shape models (the seed paper's template construction): curvature-"
                    "adaptive NICP of a reference member onto every library member, then PCA.")
    sub = ssm.add_subparsers(dest="ssm_command", metavar="SUBCOMMAND", required=True)
    b = sub.add_parser(
        "build", help="build an SSM from a library of homologous teeth",
        formatter_class=formatter_class,
        description="Normalise every member (pose, AABB diagonal to L0), cut its occlusal part at "
                    "Z_th, sample 20,000 points, keep 2000 by farthest-point sampling, rebuild a "
                    "mesh by screened Poisson (depth 8), register a seeded reference member onto "
                    "every member by curvature-adaptive NICP and run PCA.",
        epilog="library specs:\n  FOLDER            meshes of one tooth type (local frame, mm)\n"
               "  procedural[:N]    N procedural individuals\n"
               "  ssm:PATH[:N]      N re-meshed samples of the sjtu-teeth SSM in PATH\n"
               "  ios:FOLDER[?OPT]  real IOS crowns (scanner frame; ?frame=arch or ?up=-z) and "
               "labelled jaw scans\n\n"
               "examples:\n  toothbench ssm build --tooth 26 --library procedural:50 --out ssm26.npz\n"
               "  toothbench ssm build --tooth 26 --library 'ios:scans26?frame=arch' "
               "--mirror-contralateral --out ssm26.npz")
    b.add_argument("--tooth", type=int, required=True, help="FDI number of the tooth type")
    b.add_argument("--library", required=True, help="library spec (see below)")
    b.add_argument("--out", type=Path, required=True, help="SSM file to write (.npz)")
    b.add_argument("--seed", type=int, default=0, help="seed of the reference choice and sampling")
    b.add_argument("--n", type=int, default=None, help="members (overrides the spec's :N)")
    b.add_argument("--mirror-contralateral", action="store_true",
                   help="ios: libraries: also take the same tooth of the other side (16 for 26), "
                        "mirrored left-right; one patient's two sides are not independent, so "
                        "off by default")
    b.add_argument("--m", type=int, default=2000, help="farthest-point samples per member")
    b.add_argument("--constant-stiffness", action="store_true",
                   help="conventional NICP (w_ij = 1) instead of curvature-adaptive stiffness")
    b.add_argument("--z-method", choices=("percentile", "contour"), default="percentile",
                   help="occlusal threshold Z_th")
    b.add_argument("--z-percentile", type=float, default=70.0,
                   help="with --z-method percentile: keep heights above this percentile (lower keeps "
                        "more of the crown's walls). 70 is the paper's occlusal cut; an SSM that "
                        "reconstruct or a suite fits to a silhouette needs the crown's widest "
                        "outline: build it with 20")
    b.add_argument("--mean-rerun", action="store_true",
                   help="register again with the first pass's mean as the reference")
    b.add_argument("--prealign", choices=("affine", "rigid", "none"), default="affine",
                   help="global ICP of each member before the non-rigid levels")
    b.add_argument("--feature-weight-mm", type=float, default=0.6,
                   help="weight of signed curvature in the correspondence search, mm (0: plain "
                        "closest points)")
    b.add_argument("--workers", type=int, default=None, help="processes (default: up to 2)")
    b.add_argument("--strict", action="store_true", help="fail on a member whose NICP does not converge")
    b.set_defaults(func=_cmd_build)
    i = sub.add_parser("info", help="print an SSM file's modes, variance explained, sizes, provenance",
                       formatter_class=formatter_class)
    i.add_argument("file", type=Path, help="SSM file (.npz)")
    i.add_argument("--json", action="store_true", help="print one JSON object")
    i.set_defaults(func=_cmd_info)

    r = subparsers.add_parser(
        "reconstruct", help="reconstruct a tooth's occlusal surface from one image",
        formatter_class=formatter_class,
        description="The seed paper's single-view reconstruction (or a baseline): segment the tooth "
                    "from a prompt point, remove highlights, build the pseudo-height field, align the "
                    "SSM to the mask, fit shape and pose, inject the detail. Writes PRED.ply in the "
                    "camera frame (mm) and PRED.json (pose, shape coefficients, timings).",
        epilog="switches (repeat --set): segmenter=oracle|classical|sam, degrade_px=N, highlight=NAME, "
               "illumination=flatfield|none,\n  no_illumination=true, no_highlight_removal=true, "
               "no_stability=true, no_gating=true, n_modes=K, lambda2=X, sam_tau=P, ...\n\n"
               "examples:\n  toothbench reconstruct DATASET/samples/000000 --ssm ssm26.npz --out pred.ply\n"
               "  toothbench reconstruct --image photo.png --camera camera.json --prompt 640,360 "
               "--ssm ssm26.npz --out pred.ply\n"
               "  toothbench reconstruct DATASET/samples/000000 --segmenter sam --sam-encoder "
               "sam_encoder.onnx --sam-decoder sam_decoder.onnx --ssm ssm26.npz --out pred.ply\n"
               "  toothbench reconstruct VIEW1/samples/000000 --other-view VIEW2/samples/000000 "
               "--method two-view-relief --ssm sjtu --tooth 26 --out pred.ply")
    r.add_argument("sample", type=Path, nargs="?", default=None,
                   help="a dataset sample folder (image.png, camera.json, mask.png)")
    r.add_argument("--image", type=Path, default=None, help="an image instead of a sample folder")
    r.add_argument("--camera", type=Path, default=None, help="its camera.json")
    r.add_argument("--mask", type=Path, default=None, help="a mask.png (oracle segmentation / prompt)")
    r.add_argument("--ssm", required=True,
                   help="SSM file (toothbench ssm build; '{tooth}' is replaced by --tooth), or 'sjtu'")
    r.add_argument("--tooth", type=int, default=None, help="FDI number (needed by --ssm sjtu)")
    r.add_argument("--out", type=Path, required=True, help="PLY to write (camera frame, mm)")
    r.add_argument("--method", default="proposed",
                   choices=["proposed", "contour-ssm", "mean-shape", "learned-prior", "shading-pose",
                            "shading-relief", *TWO_VIEW_METHODS],
                   help="the paper's method or a baseline, or learned-prior, shading-pose, shading-relief, "
                        "two-view or two-view-relief (beyond the paper: also write PRED.sigma.npy, a "
                        "per-vertex standard deviation in mm; the two-view methods need --other-view)")
    r.add_argument("--other-view", type=Path, action="append", default=[], metavar="FOLDER",
                   help="two-view and two-view-relief: the same tooth from another endoscope pose, a "
                        "folder with image.png, camera.json and mask.png (a dataset sample folder of the "
                        "other view); repeat for more views. Default: the sample's own views/<view>/ "
                        "folders, as a suite stages them. Only the motion between the camera.json files "
                        "is read, never where either camera is")
    r.add_argument("--segmenter", default=None, choices=["classical", "oracle", "sam"],
                   help="segmentation backend (default classical, or sam when --sam-encoder/--sam-decoder "
                        "are given; oracle needs a mask)")
    r.add_argument("--sam-encoder", type=Path, default=None, metavar="FILE",
                   help="SAM image encoder, ONNX (--segmenter sam; README, 'Segment Anything')")
    r.add_argument("--sam-decoder", type=Path, default=None, metavar="FILE",
                   help="SAM prompt decoder, ONNX, from segment-anything's export_onnx_model.py")
    r.add_argument("--prompt", default=None, metavar="X,Y", help="a point inside the crown, px")
    r.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="a reconstruction switch (see below)")
    r.set_defaults(func=_cmd_reconstruct)


def _cmd_build(args: argparse.Namespace) -> int:
    output_file(args.out, suffixes=(".npz",))
    bars: dict[str, Any] = {}

    def progress(stage: str, done: int, total: int) -> None:
        bar = bars.get(stage)
        if bar is None:
            bar = bars[stage] = progress_bar(total=total, desc=stage, unit="tooth")
        bar.update(done - bar.n)

    lib_bar = progress_bar(desc="library", unit="tooth")
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        library = load_library(args.library, fdi=args.tooth, n=args.n, seed=args.seed,
                               mirror_contralateral=args.mirror_contralateral,
                               progress=lib_bar.update)
    lib_bar.close()
    for w in caught:
        _LOG.warning("%s", w.message)
    options = BuildOptions(seed=args.seed, m=args.m, adaptive=not args.constant_stiffness,
                           z_method=args.z_method, percentile=args.z_percentile,
                           mean_rerun=args.mean_rerun, prealign=args.prealign,
                           feature_weight_mm=args.feature_weight_mm,
                           workers=args.workers, strict=args.strict)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        result = build_ssm(library, options=options, progress=progress)
    for bar in bars.values():
        bar.close()
    for w in caught:
        _LOG.warning("%s", w.message)
    path = save_ssm(result.ssm, args.out)
    ssm = result.ssm
    print(f"wrote {path}: tooth {ssm.fdi}, {len(library.members)} members, {ssm.n_points} vertices, "
          f"{ssm.n_modes} modes; NICP residual median {np.median(result.rms_mm):.4f} mm; "
          f"{result.seconds['total']:.1f} s")
    for name, rms in result.outliers:
        print(f"  registered badly: {name}: NICP residual {rms:.4f} mm RMS")
    note = occlusal_patch_note(ssm)
    if note:
        _LOG.warning("note: %s", note)
    for name, distance in result.shape_outliers:
        print(f"  far from the others: {name}: {distance:.4f} mm from the median of the other members")
    return 0


def _cmd_info(args: argparse.Namespace) -> int:
    ssm = load_ssm(args.file)
    cum = compactness(ssm.variances)
    k95 = int(np.searchsorted(cum, 0.95) + 1) if len(cum) else 0
    info = {"file": str(args.file), "fdi": ssm.fdi, "n_points": ssm.n_points,
            "n_faces": int(len(ssm.faces)), "n_modes": ssm.n_modes, "z_th": ssm.z_th,
            "l0_mm": ssm.l0_mm, "variances_mm2": [float(v) for v in ssm.variances],
            "cumulative_variance": [float(c) for c in cum], "modes_for_95pct": k95,
            "sigma_mm": {"min": float(ssm.sigma.min()), "median": float(np.median(ssm.sigma)),
                         "max": float(ssm.sigma.max())},
            "provenance": ssm.provenance}
    if args.json:
        print(json.dumps(info, allow_nan=False))
        return 0
    print(f"{args.file}: tooth {ssm.fdi}, {ssm.n_points} vertices, {len(ssm.faces)} faces, "
          f"{ssm.n_modes} modes, Z_th {ssm.z_th:.3f} mm, L0 {ssm.l0_mm:.3f} mm")
    print("  variance explained (cumulative): "
          + ", ".join(f"{k + 1}: {c:.1%}" for k, c in enumerate(cum[:8])) + f"; 95% at {k95} modes")
    print(f"  sigma_i: min {ssm.sigma.min():.3f}, median {np.median(ssm.sigma):.3f}, "
          f"max {ssm.sigma.max():.3f} mm")
    prov = ssm.provenance
    if "library" in prov:
        print(f"  library: {prov['library'].get('spec')} ({prov['library'].get('n')} members), "
              f"reference {prov['reference']['name']}, seed {prov['options']['seed']}, "
              f"adaptive {prov['options']['adaptive']}")
        for w in prov["library"].get("warnings", []) + prov.get("warnings", []):
            print(f"  warning: {w}")
        for item in prov.get("outliers", {}).get("members", []):
            print(f"  registered badly: {item['name']}: NICP residual {item['rms_mm']:.4f} mm RMS "
                  f"(limit {prov['outliers']['limit_mm']:.4f})")
        for item in prov.get("shape_outliers", {}).get("members", []):
            print(f"  far from the others: {item['name']}: {item['distance_mm']:.4f} mm from the median "
                  f"of the other members (limit {prov['shape_outliers']['limit_mm']:.4f})")
    else:
        print(f"  provenance: {json.dumps(prov)}")
    return 0


def _cmd_reconstruct(args: argparse.Namespace) -> int:
    if args.sample is not None:
        if args.image or args.camera:
            raise InputError("give a sample folder or --image with --camera, not both")
        if not args.sample.is_dir():
            raise InputError(f"SAMPLE {args.sample} is not a folder; give a dataset sample folder "
                             "(DATASET/samples/<id>), or --image IMG --camera camera.json")
        image_path, camera_path = args.sample / SampleFile.IMAGE, args.sample / SampleFile.CAMERA
        mask_path = args.mask or args.sample / SampleFile.MASK
    else:
        if not (args.image and args.camera):
            raise InputError("give a sample folder, or --image IMG --camera camera.json")
        image_path, camera_path, mask_path = args.image, args.camera, args.mask
    output_file(args.out, suffixes=(".ply",))
    options = {}
    for item in args.set:
        key, sep, value = item.partition("=")
        if not sep:
            raise InputError(f"--set {item!r}: expected KEY=VALUE")
        options[key.strip()] = option_value(value.strip())
    if args.segmenter:
        options["segmenter"] = args.segmenter
    for key in ("sam_encoder", "sam_decoder"):
        if getattr(args, key) is not None:
            options[key] = str(getattr(args, key))
            options.setdefault("segmenter", "sam")
    prompt = None
    if args.prompt:
        try:
            x, y = (float(v) for v in args.prompt.split(","))
        except ValueError:
            raise InputError(f"--prompt {args.prompt!r}: expected X,Y in pixels, e.g. 640,360") from None
        prompt = (x, y)
    if args.method in TWO_VIEW_METHODS:
        return _reconstruct_views(args, image_path, camera_path, mask_path, options, prompt)
    camera = Camera.load(camera_path)
    image = decode(image_path)
    if image.ndim != 3:
        raise InputError(f"{image_path} is not an RGB image")
    mask = decode(mask_path) > 0 if mask_path is not None and Path(mask_path).exists() else None
    if mask is None and prompt is None:
        raise InputError(f"without a mask the {options.get('segmenter', 'classical')} segmenter needs "
                         "--prompt X,Y inside the crown")
    if args.method == "shading-relief":
        result, sigma, info = reconstruct_relief(image, camera, {"ssm": args.ssm, **options},
                                                 tooth=args.tooth, oracle_mask=mask, prompt=prompt)
        write_prediction(args.out, result.mesh, sigma)
    elif args.method in ("learned-prior", "shading-pose"):
        align = {"align": "shading"} if args.method == "shading-pose" else {}
        result, sigma, info = reconstruct_learned(image, camera, {"ssm": args.ssm, **align, **options},
                                                  tooth=args.tooth, oracle_mask=mask, prompt=prompt)
        write_prediction(args.out, result.mesh, sigma)
    else:
        ssm = resolve_ssm(args.ssm, args.tooth)
        result = reconstruct(image, camera, ssm, method=args.method, options=options, oracle_mask=mask,
                             prompt=prompt)
        atomic_write(args.out, result.mesh.export(file_type="ply", encoding="binary"))
        info = result.info()
    _report(args, info, result.timings, result.iou, result.n_injected, image_path)
    return 0


def _reconstruct_views(args: argparse.Namespace, image_path: Path, camera_path: Path, mask_path: Path | None,
                       options: dict[str, Any], prompt: tuple[float, float] | None) -> int:
    """`toothbench reconstruct` with a two-view method: the registered method on the primary view
    and the ``--other-view`` folders (or the sample's ``views/<view>/``)."""
    if prompt is not None:
        raise InputError(f"--prompt is for one image; {args.method} takes every view's mask.png (the "
                         "segmenter's prompt is each mask's centroid)")
    if args.other_view:
        others = []
        for folder in args.other_view:
            if not folder.is_dir():
                raise InputError(f"--other-view {folder} is not a folder; expected one holding image.png, "
                                 "camera.json and mask.png")
            others.append(SampleInputs(folder, folder / SampleFile.IMAGE, folder / SampleFile.CAMERA,
                                       folder / SampleFile.MASK, {}, args.tooth, None))
    elif args.sample is not None and (args.sample / SIBLINGS_DIR).is_dir():
        others = list(SampleInputs.from_folder(args.sample, tooth=args.tooth).others)
    else:
        raise InputError(f"{args.method} needs the same tooth seen from another endoscope pose: give "
                         "--other-view FOLDER (image.png, camera.json, mask.png)")
    if mask_path is None:
        raise InputError(f"{args.method} needs every view's mask.png (the segmenter's prompt is its "
                         "centroid): give --mask MASK.png with --image")
    for files in [(image_path, camera_path, mask_path)] + [(o.image, o.camera, o.mask) for o in others]:
        for path, what in zip(files, ("image", "camera.json", "mask.png (the segmenter's prompt)")):
            if not Path(path).is_file():
                raise InputError(f"{args.method}: {path}: missing; each view needs its {what}")
    inputs = SampleInputs(args.sample or Path(image_path).parent, image_path, camera_path, mask_path, {},
                          args.tooth, None, tuple(others))
    method = get_method(args.method)
    method_options = {"ssm": args.ssm, **options}
    method.check_options(method_options, tooth=args.tooth)
    done = method(inputs, args.out, options=method_options)
    info = dict(done.info)
    info["view_images"] = [str(image_path)] + [str(o.image) for o in others]
    _report(args, info, done.timings, float(info.get("iou", float("nan"))), int(info.get("n_injected", 0)),
            image_path)
    return 0


def _report(args: argparse.Namespace, info: dict[str, Any], timings: dict[str, float], iou: float,
            n_injected: int, image_path: Path) -> None:
    """Write PRED.json beside the PLY and print the one-line summary."""
    info.update({"method": args.method, "ssm": args.ssm, "image": str(image_path),
                 "frame": "camera (OpenCV axes), mm"})
    atomic_write(args.out.with_suffix(".json"), json.dumps(info, indent=1))
    total = sum(timings.values())
    said = ""                               # what the method chose for this case
    if "prior_probability" in info:          # prior = "auto" (recon.learned_prior.AutoPrior)
        (name, p), = info["prior_probability"].items()
        picked = f" -> {info['prior_chosen']}" if "prior_chosen" in info else f", {info['prior_mix']}ed"
        said = f"prior auto: P({name}) {p:.2f}{picked}, "
    if "sigma_scale" in info:                # the relief methods' scale (recon.relief.sigma_scale_for)
        said += f"sigma scale {info['sigma_scale']:.2f}, "
    if info.get("base") == "shading-pose":   # two-view-relief's start (recon.relief)
        said += "base shading-pose, "
    print(f"{args.method}: silhouette IoU {iou:.3f}, {n_injected} vertices injected, "
          f"{said}{total:.1f} s -> {args.out}")
