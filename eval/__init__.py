"""eval: the seed paper's metrics, alignment, suites, regression checks and reports.

The public names below are imported on first use (`synth.core.faces`). Write ``from eval import
evaluate``: a bare ``import eval`` shadows the builtin in that module::

    from eval import evaluate, camera_to_world

    score = evaluate(pred_in_tooth_frame, sample.tooth)   # score.metrics.rmsd_mm, score.pose, ...
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from synth.core.faces import lazy_face

_FACE = {
    "eval.evaluation": ("Evaluation", "evaluate"),
    "eval.metrics": ("SurfaceMetrics",),
    "eval.calibration": ("UncertaintyScores", "load_sigma", "sigma_calibration"),
    "eval.alignment": ("Alignment", "align_similarity"),
    "eval.prediction": ("camera_to_world", "load_prediction", "prediction_in_world"),
    "eval.suite_config": ("SuiteConfig", "load_suite", "suite_from_dict"),
    "eval.suite": ("SuiteResult", "run_suite"),
    "eval.compare": ("Comparison", "compare_runs", "read_results"),
    "eval.report": ("write_report",),
    "eval.highlight": ("run_sweep", "score_dataset"),
}

_MODULE_OF = {name: module for module, names in _FACE.items() for name in names}
__all__ = ["Evaluation", "evaluate", "SurfaceMetrics", "UncertaintyScores", "load_sigma", "sigma_calibration",
           "Alignment", "align_similarity", "camera_to_world",
           "load_prediction", "prediction_in_world", "SuiteConfig", "load_suite", "suite_from_dict",
           "SuiteResult", "run_suite", "Comparison", "compare_runs", "read_results", "write_report",
           "run_sweep", "score_dataset"]
__getattr__, __dir__ = lazy_face(__name__, _MODULE_OF, globals())

if TYPE_CHECKING:  # pragma: no cover
    from eval.alignment import Alignment, align_similarity
    from eval.calibration import UncertaintyScores, load_sigma, sigma_calibration
    from eval.compare import Comparison, compare_runs, read_results
    from eval.evaluation import Evaluation, evaluate
    from eval.highlight import run_sweep, score_dataset
    from eval.metrics import SurfaceMetrics
    from eval.prediction import camera_to_world, load_prediction, prediction_in_world
    from eval.report import write_report
    from eval.suite import SuiteResult, run_suite
    from eval.suite_config import SuiteConfig, load_suite, suite_from_dict
