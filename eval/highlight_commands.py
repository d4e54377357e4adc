"""`toothbench highlight score|sweep`: highlight-removal scores against exact diffuse ground truth."""

from __future__ import annotations

import argparse
import math
from pathlib import Path

from eval.highlight import FRAMES, load_sweep, run_sweep, score_dataset
from synth.core.errors import InputError
from synth.core.options import option_value

__all__ = ["register"]

# the printed table: column -> header (scores.csv keeps the full names)
_TABLE = {"psnr_db": "psnr_db", "psnr_gain_db": "psnr_gain", "psnr_highlight_db": "psnr_hl", "ssim": "ssim",
          "ciede2000": "ciede2000", "precision": "precision", "recall": "recall", "f1": "f1",
          "energy_left": "energy_left", "method_s": "method_s"}


def register(subparsers: argparse._SubParsersAction, *, formatter_class: type) -> None:
    """Add the `highlight` command group to the top-level parser."""
    group = subparsers.add_parser(
        "highlight", help="score highlight-removal methods against diffuse.png / highlight.png",
        formatter_class=formatter_class,
        description="Highlight-removal stress tests (eval.highlight): scores inside the tooth mask "
                    "against the exact diffuse ground truth.")
    sub = group.add_subparsers(dest="highlight_command", metavar="ACTION", required=True)

    score = sub.add_parser(
        "score", help="run one method on every sample of a dataset and score it",
        formatter_class=formatter_class,
        epilog="Methods: a registered name (none, telea, ns, yang2010, shen2013, shen2008,\n"
               "toothbench-cnn, ...), 'command:PROGRAM ARGS {in} {out}' for an external program (image\n"
               "in, image out), or 'onnx:MODEL.onnx [layout=nchw range=0-1 ...]' for a learned remover\n"
               "(recon.highlight_methods.onnx_method). Every method gets the same input: the tooth's\n"
               "crop (--frame crop, the default) or the full frame (--frame full); the scores are taken\n"
               "on the crop, inside the mask. Columns: psnr_db, psnr_gain (after a least-squares gain),\n"
               "psnr_hl (highlight.png's pixels only), ssim (Gaussian window, Wang 2004), ciede2000,\n"
               "detection precision/recall/f1, energy_left, method_s (seconds per image).")
    score.add_argument("dataset", type=Path, help="dataset folder")
    score.add_argument("--method", required=True, help="highlight-removal method")
    score.add_argument("--option", action="append", default=[], metavar="KEY=JSON",
                       help="method option, value as JSON (repeatable): --option tol=0.001")
    score.add_argument("--out", type=Path, help="write scores.json and scores.csv here")
    score.add_argument("--keep-outputs", action="store_true",
                       help="also write each method output to OUT/outputs/<id>.png (needs --out)")
    score.add_argument("--frame", choices=FRAMES, default="crop",
                       help="what every method is given: the tooth's crop or the full frame")
    score.add_argument("--margin-px", type=int, default=16,
                       help="margin of the crop around the mask's bounding box")
    score.add_argument("--limit", type=int, help="score only the first N samples")
    score.add_argument("--reconstruct", metavar="RECON_METHOD",
                       help="not here: geometry per removal method is scored by a suite "
                            "(scenes/suites/highlight_geometry.toml); errors with that pointer")
    score.set_defaults(func=_cmd_score)

    sweep = sub.add_parser("sweep", help="render and score a wetness / lighting sweep",
                           formatter_class=formatter_class,
                           description="Sweep file: scenes/suites/highlight_stress.toml "
                                       "(eval.highlight.SweepConfig).")
    sweep.add_argument("suite", type=Path, help="sweep TOML file")
    sweep.add_argument("--out", type=Path, required=True, help="run folder")
    sweep.add_argument("--no-report", action="store_true", help="skip report.html")
    sweep.set_defaults(func=_cmd_sweep)


def _options(pairs: list[str]) -> dict:
    options = {}
    for pair in pairs:
        key, sep, value = pair.partition("=")
        if not sep or not key:
            raise InputError(f"--option {pair!r}: expected KEY=VALUE, e.g. --option tol=0.001")
        options[key] = option_value(value)
    return options


def _fmt(value) -> str:
    return "-" if value is None or (isinstance(value, float) and math.isnan(value)) else f"{value:.4g}"


def _cmd_score(args: argparse.Namespace) -> int:
    scored = score_dataset(args.dataset, method=args.method, options=_options(args.option), out=args.out,
                           save_outputs=args.keep_outputs, frame=args.frame, margin_px=args.margin_px,
                           reconstruct=args.reconstruct, limit=args.limit)
    print("id".ljust(10) + "".join(h.rjust(12) for h in _TABLE.values()))
    for row in scored.table.to_dict(orient="records"):
        print(str(row["id"]).ljust(10) + "".join(_fmt(row.get(c)).rjust(12) for c in _TABLE))
    summary = scored.summary()
    print("mean".ljust(10) + "".join(_fmt(summary.get(c)).rjust(12) for c in _TABLE))
    if args.out:
        print(f"wrote {args.out / 'scores.json'} and {args.out / 'scores.csv'}"
              + (f", outputs in {args.out / 'outputs'}" if args.keep_outputs else ""))
    return 0


def _cmd_sweep(args: argparse.Namespace) -> int:
    config, base = load_sweep(args.suite)
    result = run_sweep(config, args.out, base=base, report=not args.no_report)
    print(f"wrote {result.run / 'sweep.csv'}" + (f" and {result.report}" if result.report else ""))
    return 0
