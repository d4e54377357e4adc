"""Learn the choice between two shipped shape priors (``prior = "auto"``, `recon.learned_prior.AutoPrior`).

The rows are those `train/shape_prior.py` extracts (one per rendered sample: `features_of` of the
seed paper's silhouette fit, JSON lines). Each ``--class NAME=PATTERN`` labels the rows whose
dataset folder name matches the shell PATTERN as the population of the shipped prior NAME; exactly
two classes. A logistic regression on the standardised features (scikit-learn), its
regularisation C chosen by leave-one-individual-out log loss (the views of one tooth mesh, by its
sha256 in the dataset manifests, left out together), is written to
``--out-dir/prior_choice_<FDI>.json`` per tooth.

The shipped choices (recon/models/prior_choice_<FDI>.json) were learned on the rows of both shipped
priors: procedural teeth of seeds 800 and 830 (``builtin``'s population) against sjtu-SSM samples of
seeds 810 and 831 (``builtin-ssm``'s), 70 and 56 rows per tooth:

    python train/prior_choice.py --rows rows.jsonl --class builtin='procedural-*' \\
        --class builtin-ssm='ssm-*' --out-dir recon/models

Requires scikit-learn (``pip install 'toothbench[train]'``).
"""

from __future__ import annotations

import argparse
import fnmatch
import json
import sys
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

try:
    from sklearn.linear_model import LogisticRegression
    from sklearn.metrics import log_loss
    from sklearn.model_selection import LeaveOneGroupOut
except ImportError as error:
    raise ImportError("train/prior_choice.py needs scikit-learn, the train extra: "
                      "pip install 'toothbench[train]'") from error

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

from recon.learned_prior import BUILTIN_PRIORS, FEATURE_SET, FEATURE_SETS, PriorChoice, model_inputs  # noqa: E402
from synth.core.errors import InputError  # noqa: E402
from train.shape_prior import row_groups  # noqa: E402

#: Regularisations tried (scikit-learn's C: the inverse of the L2 weight on standardised features).
C_GRID = (0.01, 0.03, 0.1, 0.3, 1.0, 3.0, 10.0, 100.0)


def fit_choice(features: np.ndarray, labels: np.ndarray, *, fdi: int, classes: tuple[str, str],
               groups: Sequence[Any] | None = None, c_grid: Sequence[float] = C_GRID,
               feature_set: str = FEATURE_SET, provenance: Mapping[str, Any] | None = None) -> PriorChoice:
    """A `PriorChoice` learned from training rows (module docstring).

    Parameters
    ----------
    features : (n, m) float64
        `features_of` rows; `feature_set` (`recon.learned_prior.FEATURE_SETS`) picks what the choice
        reads of them: ``"coefficients"`` (all but the last value, the log scale) or
        ``"coefficients+log-scale"`` (the whole row).
    labels : (n,) int
        0 for ``classes[0]``, 1 for ``classes[1]``.
    groups : sequence, optional
        A label per row; rows of one label are left out together. None: every row on its own.

    Raises
    ------
    InputError
        For mismatched shapes, non-finite features, labels other than 0/1, or a class with fewer
        than two groups.
    """
    x = np.asarray(features, dtype=np.float64)
    y = np.asarray(labels)
    if x.ndim != 2 or y.shape != (len(x),):
        raise InputError(f"features {x.shape} and labels {y.shape}: expected (n, d) and (n,)")
    x = model_inputs(x, feature_set, x.shape[1] - (feature_set == "coefficients"), what="the training rows")
    if not np.all(np.isfinite(x)):
        raise InputError("training features hold NaN or inf")
    if not set(np.unique(y).tolist()) <= {0, 1}:
        raise InputError(f"labels {sorted(set(np.unique(y).tolist()))}; expected 0 and 1")
    group_of = np.arange(len(x)) if groups is None else np.unique(np.asarray(groups), return_inverse=True)[1]
    if len(group_of) != len(x):
        raise InputError(f"{len(group_of)} groups for {len(x)} training rows")
    for label in (0, 1):
        if len(np.unique(group_of[y == label])) < 2:
            raise InputError(f"class {classes[label]!r} has {len(np.unique(group_of[y == label]))} "
                             "individuals; need at least 2 of each")
    mean = x.mean(axis=0)
    scale = x.std(axis=0)
    scale = np.where(scale > 1e-12, scale, 1.0)
    z = (x - mean) / scale
    splits = list(LeaveOneGroupOut().split(z, y, group_of))
    scores: dict[str, dict[str, float]] = {}
    best: tuple[float, float] | None = None
    for c in c_grid:
        held = np.zeros(len(y))
        for train, test in splits:
            model = LogisticRegression(C=float(c), max_iter=5000).fit(z[train], y[train])
            held[test] = model.predict_proba(z[test])[:, 1]
        loss = float(log_loss(y, held, labels=[0, 1]))
        scores[f"{c:g}"] = {"log_loss": loss, "accuracy": float(np.mean((held > 0.5) == y)),
                            **{f"accuracy_{classes[label]}": float(np.mean((held[y == label] > 0.5) == label))
                               for label in (0, 1)}}
        if best is None or loss < best[0]:
            best = (loss, float(c))
    c = best[1]
    model = LogisticRegression(C=c, max_iter=5000).fit(z, y)
    provenance = dict(provenance or {})
    provenance.update(n_rows={classes[label]: int(np.sum(y == label)) for label in (0, 1)},
                      n_groups=int(len(np.unique(group_of))), C=c, loo=scores)
    return PriorChoice(int(fdi), tuple(classes), mean, scale, model.coef_[0].astype(np.float64),
                       float(model.intercept_[0]), provenance, feature_set)


def _classes(specs: Sequence[str]) -> list[tuple[str, str]]:
    out = []
    for spec in specs:
        name, sep, pattern = spec.partition("=")
        if not sep or not name or not pattern:
            raise InputError(f"--class {spec!r}: expected NAME=PATTERN (a shipped prior and a dataset-name "
                             "pattern, e.g. builtin-ssm='ssm-*')")
        if name not in BUILTIN_PRIORS:
            raise InputError(f"--class {spec!r}: {name!r} is no shipped prior; expected one of "
                             f"{', '.join(map(repr, BUILTIN_PRIORS))}")
        out.append((name, pattern))
    if len(out) != 2 or out[0][0] == out[1][0]:
        raise InputError(f"{len(out)} --class given; expected two, of two different priors")
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                     formatter_class=argparse.RawDescriptionHelpFormatter, epilog=__doc__)
    parser.add_argument("--rows", type=Path, required=True,
                        help="JSON-lines rows written by train/shape_prior.py --rows")
    parser.add_argument("--class", dest="classes", action="append", default=[], metavar="NAME=PATTERN",
                        help="a shipped prior and the dataset names of its population (twice)")
    parser.add_argument("--out-dir", type=Path, required=True, help="write prior_choice_<FDI>.json here")
    parser.add_argument("--feature-set", choices=FEATURE_SETS, default=FEATURE_SET,
                        help="what the choice reads of each row (default: %(default)s; "
                             "coefficients+log-scale: the whole row, as the choices before 2026-12-25)")
    args = parser.parse_args(argv)
    try:
        classes = _classes(args.classes)
        if not args.rows.is_file():
            raise InputError(f"{args.rows}: no such rows file; write one with train/shape_prior.py --rows")
        rows = [json.loads(line) for line in args.rows.read_text().splitlines() if line.strip()]
        labelled = []
        for r in rows:
            dataset = Path(r["sample"]).parent.parent
            hits = [i for i, (_, pattern) in enumerate(classes) if fnmatch.fnmatch(dataset.name, pattern)]
            if len(hits) > 1:
                raise InputError(f"{r['sample']}: dataset {dataset.name!r} matches both --class patterns")
            if hits:
                labelled.append((r, hits[0], dataset))
        if not labelled:
            raise InputError(f"no row of {args.rows} is in a dataset matching "
                             f"{' or '.join(p for _, p in classes)}")
        args.out_dir.mkdir(parents=True, exist_ok=True)
        names = (classes[0][0], classes[1][0])
        for tooth in sorted({r["tooth"] for r, _, _ in labelled}):
            mine = [(r, label, d) for r, label, d in labelled if r["tooth"] == tooth]
            choice = fit_choice(np.array([r["features"] for r, _, _ in mine]),
                                np.array([label for _, label, _ in mine]), fdi=tooth, classes=names,
                                groups=row_groups([r for r, _, _ in mine]), feature_set=args.feature_set,
                                provenance={"datasets": {name: sorted({d.name for _, label, d in mine
                                                                        if label == i})
                                                         for i, name in enumerate(names)},
                                            "trained": time.strftime("%Y-%m-%d"),
                                            "script": "train/prior_choice.py"})
            path = choice.save(args.out_dir / f"prior_choice_{tooth}.json")
            held = choice.provenance["loo"][f"{choice.provenance['C']:g}"]
            per_class = ", ".join(f"{n} {held['accuracy_' + n]:.2f}" for n in names)
            print(f"tooth {tooth}: {choice.provenance['n_rows']}, C {choice.provenance['C']:g}, held-out "
                  f"accuracy {held['accuracy']:.2f} ({per_class}), log loss {held['log_loss']:.3f} -> {path}")
    except InputError as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
