"""A shape prior learned on toothbench renders, and the method ``learned-prior`` that uses it.

Beyond the seed paper (its own name; the paper's method and baselines are unchanged). On teeth the
SSM never saw, the silhouette fit's shape coefficients miss the truth by 0.7-1.7 sigma per mode and
score worse than the aligned mean (bench/FINDINGS.md, "Why the silhouette fit loses"), yet they are
not noise: they are a biased, coupled reading of the outline. `LearnedPrior` maps them to the
coefficients of an oracle 3D fit of the same modes (`recon.ssm.fit.fit_ssm` to the ground-truth
mesh), by ridge regression learned on rendered training datasets (`train/shape_prior.py`):

    c = W [f; 1],    f = the contour fit's coefficients / sigma

(priors learned before the feature set was recorded also read the log of its pose scale:
`FEATURE_SETS`)

with the ridge weight chosen by leave-one-individual-out error on the training cases (both views
of a tooth left out together), and keeps the held-out residual covariance S of c (sigma units): the
spread of the truth around the prediction. The method then

1. runs the seed paper's pipeline up to the silhouette fit (`recon.reconstruction.reconstruct` with
   the paper's fit settings, the prior's `fit_options`), giving f;
2. replaces the coefficients by the prediction and refits the similarity pose alone to the
   silhouette with that shape (``refit = "pose"``, the default), or refits pose and coefficients
   with the prior N(c, S) in place of the SSM's N(0, I) (``refit = "posterior"``), or keeps the
   contour fit's pose (``refit = "none"``);
3. goes on as ``proposed`` (subdivision, relief injection; ``inject = false``: none).

Per-vertex uncertainty (`vertex_sigma`): the standard deviation of each output vertex's error along
its normal, sigma_i = sigma_scale * sqrt(n_i' D_i S D_i' n_i + floor^2), D_i the vertex's
displacement per sigma of each mode (subdivided like the surface, in mm), floor the training
cases' median RMS of the oracle fit (what the modes cannot represent). Written beside the PLY as
``<out>.sigma.npy`` (one float per PLY vertex, mm), scored by `eval.calibration`.

``shading-pose`` is the same method started from another pose (``align = "shading"``): step 1's
silhouette fit starts from the one of the template alignment's `candidates` polished poses
(`recon.align.align_candidates`) whose aligned mean shape best explains the image's shading under a
Lambertian model of the LED at ``led_mm`` (`recon.shading`), rather than from the best-IoU one. A
molar's outline is nearly the same from poses tens of degrees apart; its shading is not.
Validation (bench/FINDINGS.md, "Choosing the pose by the shading"): median rotation error 20.6
against 37.9 degrees on procedural teeth, RMSD 0.276 against 0.278 mm.

A prior serves one tooth type and one SSM (its number of modes, variances and vertex count are
checked). Two ship for teeth 26 and 45, both tied to the sjtu SSM and learned on renders of the
default scene (their provenance names the datasets):

Which prior
-----------
- ``prior = "builtin"`` (``recon/models/shape_prior_<FDI>.json``, the default): 30 procedural teeth
  and 16 SSM samples per tooth. It has learned the procedural generator's offset from the SSM mean
  (the training mean of c alone beats zero), which serves procedural teeth and harms real ones.
- ``prior = "builtin-ssm"`` (``recon/models/ssm_samples/shape_prior_<FDI>.json``): 56 SSM samples
  per tooth (28 individuals, both views), the real population as the SSM describes it. Its floor
  is 0.07-0.08 mm against 0.2.

On the validation split (bench/FINDINGS.md, "An unseen real crown"), ``shading-relief`` with
``builtin-ssm`` against ``builtin``: -0.061 mm RMSD on a real crown the SSM never saw (16 of 16
cases better), -0.018 on SSM samples, +0.098 on procedural teeth (0 of 16). So: ``builtin-ssm``
for real teeth, ``builtin`` for toothbench's procedural ones.

- ``prior = "auto"`` (`AutoPrior`): both, chosen per case by `PriorChoice`, a logistic regression on
  the same features (``recon/models/prior_choice_<FDI>.json``, learned by `train/prior_choice.py`
  on both priors' training rows; right in 91% / 87% of them for teeth 26 / 45, one individual left
  out at a time). ``prior_mix = "blend"`` (`PRIOR_MIX`) mixes the two priors by the probability,
  ``"pick"`` takes the likelier. On the validation split (48 cases of three kinds of teeth)
  ``shading-relief`` scored 0.198 mm with it against 0.212 (``builtin``) and 0.220
  (``builtin-ssm``); the relief methods default to it (`recon.relief.PRIOR`).
"""

from __future__ import annotations

import json
import os
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import trimesh
from scipy.optimize import least_squares

from recon.align import (align_candidates, align_template, edge_distance, outline_vertices, project,
                         spline_sampler)
from recon.method_registry import MethodResult, SampleInputs, register_method
from recon.methods_builtin import resolve_ssm
from recon.reconstruction import _outline_residuals, _subdivide, parse_options, reconstruct, segment_view
from recon.shading import ShadingTarget, shading_energies
from recon.ssm.model import SSM
from synth.core.camera import Camera
from synth.core.dataset import decode
from synth.core.errors import InputError
from synth.core.io import atomic_path, atomic_write
from synth.core.transform import Similarity

__all__ = ["MODELS_DIR", "BUILTIN_PRIORS", "AUTO", "MIXES", "PRIOR_MIX", "REFITS", "ALIGNS", "REFIT_FROM",
           "LearnedPrior", "PriorChoice", "CasePrior", "AutoPrior", "fit_prior", "load_prior", "load_choice",
           "features_of", "FEATURE_SETS", "FEATURE_SET", "LEGACY_FEATURE_SET", "model_inputs", "row_length",
           "standardized",
           "beyond_clip", "FEATURE_CLIP", "vertex_sigma", "prediction_sigma",
           "refit", "reconstruct_learned", "write_prediction", "LearnedPriorMethod", "ShadingPoseMethod"]

#: Where the shipped priors live: shape_prior_<FDI>.json.
MODELS_DIR = Path(__file__).resolve().parent / "models"
#: The shipped priors a ``prior`` option can name, and the folder of each one's shape_prior_<FDI>.json:
#: ``builtin`` learned on procedural and SSM-sampled renders, ``builtin-ssm`` on SSM-sampled renders
#: only (module docstring, "Which prior").
BUILTIN_PRIORS = {"builtin": MODELS_DIR, "builtin-ssm": MODELS_DIR / "ssm_samples"}
#: The ``prior`` value that picks a shipped prior per case (`AutoPrior`; module docstring, "Which prior").
AUTO = "auto"
#: How ``prior = "auto"`` uses the classifier's probability (``prior_mix``): the likelier population's
#: prior, or the two priors' predictions and covariances mixed by it (`AutoPrior.case`).
MIXES = ("pick", "blend")
#: The default ``prior_mix``. On the validation split the two scored alike (``shading-relief``: blend
#: - pick -0.002 +- 0.003 mm, 24 of 48 cases better; ``two-view-relief`` +0.001 +- 0.003); blending
#: widens the sigma where the classifier is unsure, and brought the procedural teeth's 2-sigma
#: coverage from 0.888 to 0.905 (bench/FINDINGS.md, "A prior chosen per case").
PRIOR_MIX = "blend"
#: What step 2 refits (module docstring).
REFITS = ("pose", "posterior", "none")
#: The silhouette-fit settings whose coefficients are the features (the paper's, as `proposed`,
#: with the edge distance sampled by its cubic spline, as the refits here sample it too).
FIT_OPTIONS = {"n_modes": 10, "lambda2": 0.08, "occlusion": "robust", "occlusion_px": 2.0,
               "outline_sampler": "cubic"}
#: How far (in the training features' standard deviations) a feature may lie from the training mean
#: when a prior or the prior choice reads it; beyond, it enters at this bound (`standardized`). The
#: log of the silhouette fit's pose scale spread by 2-15e-6 over the training cases (the fit holds
#: the scale), so a fit whose scale moved by 1e-4 read 48 deviations out, and the ridge regression
#: extrapolated coefficients of 6 sigma (a real crown's start at 1.29 mm RMSD; 0.22 within it). The
#: method's info counts the features read at the bound (``features_clipped``, over the views; with
#: ``prior = "auto"``, those beyond the bound of either prior or the choice). The shipped models no
#: longer read the scale (`FEATURE_SET`); the bound guards the coefficients.
FEATURE_CLIP = 3.0
#: What a prior or a prior choice reads of `features_of`'s row (the contour fit's coefficients in sigma
#: units, then the log of its pose scale): the coefficients alone, or the whole row. A model file
#: names its set (``feature_set``); one without the field reads the whole row (`LEGACY_FEATURE_SET`), as
#: every model did before the field existed.
FEATURE_SETS = ("coefficients", "coefficients+log-scale")
#: The set the training scripts learn on: the pose scale carries no reading of the shape (over the
#: training cases it spread by 2-15e-6, the fit holds it; see `FEATURE_CLIP`).
FEATURE_SET = "coefficients"
#: The set of a model file without a ``feature_set`` field.
LEGACY_FEATURE_SET = "coefficients+log-scale"
_FORMAT = "toothbench-learned-prior/1"
_CHOICE_FORMAT = "toothbench-prior-choice/1"


def row_length(feature_set: str, n_inputs: int) -> int:
    """The length of the `features_of` row from which a model of `feature_set` reads `n_inputs`
    values: one more (the log scale it leaves out) for ``"coefficients"``, the same for the whole row."""
    return n_inputs + (feature_set == "coefficients")


def model_inputs(row: np.ndarray, feature_set: str, n_inputs: int, *, what: str) -> np.ndarray:
    """The `n_inputs` values a model of `feature_set` (`FEATURE_SETS`) reads of a `features_of` row
    (or of each row of a stack, the last axis): the first n_inputs of a row of n_inputs + 1
    (``"coefficients"``: the coefficients, not the log scale) or the whole row of n_inputs.

    Raises
    ------
    InputError
        For an unknown set, or a row whose length does not fit the model (naming `what`).
    """
    if feature_set not in FEATURE_SETS:
        raise InputError(f"{what}: feature_set {feature_set!r}; expected one of {list(FEATURE_SETS)}")
    f = np.asarray(row, dtype=np.float64)
    expected = row_length(feature_set, n_inputs)
    if f.ndim == 0 or f.shape[-1] != expected:
        raise InputError(f"{what} reads {n_inputs} features ({feature_set}) of a row of {expected}, got "
                         f"{f.shape[-1] if f.ndim else 'a scalar'}")
    return f[..., :n_inputs]


def standardized(features: np.ndarray, mean: np.ndarray, scale: np.ndarray) -> np.ndarray:
    """(features - mean) / scale, each clipped to +-`FEATURE_CLIP`: a regression learned on the
    training features does not extrapolate beyond their spread."""
    return np.clip((np.asarray(features, dtype=np.float64) - mean) / scale, -FEATURE_CLIP, FEATURE_CLIP)


def beyond_clip(features: np.ndarray, mean: np.ndarray, scale: np.ndarray) -> np.ndarray:
    """(n_features,) bool: which features `standardized` reads at the bound."""
    return np.abs((np.asarray(features, dtype=np.float64) - mean) / scale) > FEATURE_CLIP


class _ReadsFeatureRow:
    """What a model with ``feature_set``, ``feature_mean`` and ``feature_scale`` reads of a
    `features_of` row (`LearnedPrior`, `PriorChoice`); `_reader` names it in errors."""

    feature_set: str
    feature_mean: np.ndarray
    feature_scale: np.ndarray

    @property
    def _reader(self) -> str:
        raise NotImplementedError

    @property
    def row_length(self) -> int:
        """The length of the `features_of` rows it reads (`row_length`)."""
        return row_length(self.feature_set, self.feature_mean.size)

    def inputs(self, row: np.ndarray) -> np.ndarray:
        """The values of one `features_of` row it reads (`model_inputs`)."""
        return model_inputs(row, self.feature_set, self.feature_mean.size, what=self._reader)

    def beyond(self, features: np.ndarray) -> np.ndarray:
        """Which values of one `features_of` row it reads at the bound (bool, the row's length; False
        where it does not read)."""
        inputs = self.inputs(features)
        out = np.zeros(np.asarray(features).size, dtype=bool)
        out[:inputs.size] = beyond_clip(inputs, self.feature_mean, self.feature_scale)
        return out


def features_of(coefficients: np.ndarray, pose_scale: float, ssm: SSM, n_modes: int) -> np.ndarray:
    """The regression's features of one silhouette fit: its coefficients in sigma units (padded
    with zeros to `n_modes`), then the log of its pose scale.

    Raises
    ------
    InputError
        If the SSM has fewer than `n_modes` modes.
    """
    if ssm.n_modes < n_modes:
        raise InputError(f"the SSM of tooth {ssm.fdi} has {ssm.n_modes} modes; the prior needs {n_modes}")
    b = np.zeros(n_modes)
    coefficients = np.asarray(coefficients, dtype=np.float64)[:n_modes]
    b[:len(coefficients)] = coefficients
    sd = np.sqrt(np.maximum(ssm.variances[:n_modes], 1e-12))
    return np.r_[b / sd, np.log(max(float(pose_scale), 1e-9))]


@dataclass(frozen=True, eq=False)
class LearnedPrior(_ReadsFeatureRow):
    """Ridge regression from silhouette-fit features to a tooth's true SSM coefficients.

    Attributes
    ----------
    fdi : int
    n_modes : int
        Coefficients predicted (the first `n_modes` of the SSM).
    weights : (n_modes, n_features + 1) float64
        c = weights @ [(f - feature_mean) / feature_scale; 1], c in sigma units.
    feature_mean, feature_scale : (n_features,) float64
    covariance : (n_modes, n_modes) float64
        Held-out (leave-one-group-out) residual covariance of c on the training cases, sigma units.
    floor_mm : float
        Median RMS distance of the oracle fits to their ground truths (training cases).
    ridge : float
        The chosen ridge weight (on standardised features).
    ssm_check : dict
        The SSM the prior belongs to: ``n_points``, ``variances`` of the first `n_modes`.
    provenance : dict
        Training datasets, case counts, the held-out errors of every ridge weight tried.
    feature_set : str
        Which values of a `features_of` row it reads (`FEATURE_SETS`).
    """

    fdi: int
    n_modes: int
    weights: np.ndarray
    feature_mean: np.ndarray
    feature_scale: np.ndarray
    covariance: np.ndarray
    floor_mm: float
    ridge: float
    ssm_check: dict[str, Any]
    provenance: dict[str, Any] = field(default_factory=dict)
    feature_set: str = FEATURE_SET

    @property
    def _reader(self) -> str:
        return f"the prior of tooth {self.fdi}"

    def predict(self, features: np.ndarray) -> np.ndarray:
        """(n_modes,) predicted coefficients, sigma units, for one `features_of` row (each feature
        read within `FEATURE_CLIP` training deviations, `standardized`)."""
        f = self.inputs(features)
        return self.weights @ np.r_[standardized(f, self.feature_mean, self.feature_scale), 1.0]

    def case(self, features: Sequence[np.ndarray]) -> CasePrior:
        """The prior of one case seen in ``len(features)`` views (one `features_of` row each): each
        view's prediction, and this prior's covariance and floor."""
        clipped = sum(int(self.beyond(f).sum()) for f in features)
        return CasePrior([self.predict(f) for f in features], self.covariance, self.floor_mm,
                         {"features_clipped": clipped})

    def check(self, ssm: SSM, *, what: str = "prior") -> None:
        """Refuse an SSM other than the one the prior was learned for.

        Raises
        ------
        InputError
            Naming the tooth, the vertex count or the variances that differ.
        """
        if int(ssm.fdi) != self.fdi:
            raise InputError(f"{what} is for tooth {self.fdi}, but the SSM models tooth {ssm.fdi}")
        n_points = int(self.ssm_check.get("n_points", -1))
        if len(ssm.mean) != n_points or ssm.n_modes < self.n_modes:
            raise InputError(f"{what} was learned for an SSM of {n_points} points and >= {self.n_modes} "
                             f"modes; this SSM has {len(ssm.mean)} points and {ssm.n_modes} modes")
        expected = np.asarray(self.ssm_check.get("variances", []), dtype=np.float64)
        if not np.allclose(ssm.variances[:self.n_modes], expected, rtol=1e-6):
            raise InputError(f"{what} was learned for another SSM of tooth {self.fdi} (its mode variances "
                             "differ); learn one for this SSM with train/shape_prior.py")

    def to_json(self) -> dict[str, Any]:
        return {"format": _FORMAT, "fdi": self.fdi, "n_modes": self.n_modes, "weights": self.weights.tolist(),
                "feature_mean": self.feature_mean.tolist(), "feature_scale": self.feature_scale.tolist(),
                "covariance": self.covariance.tolist(), "floor_mm": self.floor_mm, "ridge": self.ridge,
                "ssm_check": self.ssm_check, "feature_set": self.feature_set, "provenance": self.provenance}

    def save(self, path: str | os.PathLike) -> Path:
        """Write the prior as JSON (atomically)."""
        return atomic_write(path, json.dumps(self.to_json(), indent=1) + "\n")

    @classmethod
    def from_json(cls, data: Mapping[str, Any], *, source: str = "prior") -> LearnedPrior:
        """Read a prior written by `save`.

        Raises
        ------
        InputError
            Naming `source` and the field that is missing or of the wrong shape.
        """
        if data.get("format") != _FORMAT:
            raise InputError(f"{source}: format {data.get('format')!r}; expected {_FORMAT!r} (a file "
                             "written by train/shape_prior.py)")
        try:
            k = int(data["n_modes"])
            weights = np.asarray(data["weights"], dtype=np.float64)
            mean = np.asarray(data["feature_mean"], dtype=np.float64)
            scale = np.asarray(data["feature_scale"], dtype=np.float64)
            cov = np.asarray(data["covariance"], dtype=np.float64)
            feature_set = str(data.get("feature_set", LEGACY_FEATURE_SET))
            prior = cls(int(data["fdi"]), k, weights, mean, scale, cov, float(data["floor_mm"]),
                        float(data["ridge"]), dict(data["ssm_check"]), dict(data.get("provenance", {})),
                        feature_set)
        except (KeyError, TypeError, ValueError) as error:
            raise InputError(f"{source}: field {error} missing or malformed") from None
        if feature_set not in FEATURE_SETS:
            raise InputError(f"{source}: feature_set {feature_set!r}; expected one of {list(FEATURE_SETS)}")
        d = mean.size
        expected_d = k + (feature_set == LEGACY_FEATURE_SET)
        if weights.shape != (k, d + 1) or scale.shape != (d,) or cov.shape != (k, k) or d != expected_d \
                or not np.all(np.isfinite(weights)) or not np.all(scale > 0):
            raise InputError(f"{source}: weights {weights.shape}, feature_scale {scale.shape}, covariance "
                             f"{cov.shape}; expected ({k}, {expected_d + 1}), ({expected_d},) > 0, "
                             f"({k}, {k}) "
                             f"for {k} modes and feature_set {feature_set!r}")
        return prior


@dataclass(frozen=True)
class CasePrior:
    """The prior of one case (`LearnedPrior.case`, `AutoPrior.case`).

    Attributes
    ----------
    predictions : list of (n_modes,) float64
        The predicted coefficients of each view's silhouette fit, sigma units.
    covariance : (n_modes, n_modes) float64
        The spread of the truth around the prediction, sigma units (the refit's and sigma's).
    floor_mm : float
        What the modes cannot represent (`vertex_sigma`).
    info : dict
        JSON-serialisable: how the prior was chosen (empty for one named prior).
    """

    predictions: list[np.ndarray]
    covariance: np.ndarray
    floor_mm: float
    info: dict[str, Any]


@dataclass(frozen=True, eq=False)
class PriorChoice(_ReadsFeatureRow):
    """Logistic regression from silhouette-fit features (`features_of`) to the population a case
    looks like: P(``classes[1]``) = 1 / (1 + exp(-(weights . (f - feature_mean) / feature_scale +
    intercept))). Learned by `train/prior_choice.py` on the training rows of the shipped priors.

    Attributes
    ----------
    fdi : int
    classes : (str, str)
        The shipped priors (`BUILTIN_PRIORS`) of the two populations.
    feature_mean, feature_scale, weights : (n_features,) float64
    intercept : float
    provenance : dict
        Training rows per class, the regularisation tried and chosen, leave-one-individual-out accuracy.
    feature_set : str
        Which values of a `features_of` row it reads (`FEATURE_SETS`).
    """

    fdi: int
    classes: tuple[str, str]
    feature_mean: np.ndarray
    feature_scale: np.ndarray
    weights: np.ndarray
    intercept: float
    provenance: dict[str, Any] = field(default_factory=dict)
    feature_set: str = FEATURE_SET

    @property
    def _reader(self) -> str:
        return f"the prior choice of tooth {self.fdi}"

    def probability(self, features: np.ndarray) -> float:
        """P(``classes[1]``) of one `features_of` row (each feature read within `FEATURE_CLIP`
        training deviations, `standardized`).

        Raises
        ------
        InputError
            For a row of another length.
        """
        f = self.inputs(features)
        z = float(self.weights @ standardized(f, self.feature_mean, self.feature_scale) + self.intercept)
        return float(0.5 * (1.0 + np.tanh(0.5 * z)))     # the logistic function, without overflow

    def to_json(self) -> dict[str, Any]:
        return {"format": _CHOICE_FORMAT, "fdi": self.fdi, "classes": list(self.classes),
                "feature_mean": self.feature_mean.tolist(), "feature_scale": self.feature_scale.tolist(),
                "weights": self.weights.tolist(), "intercept": self.intercept,
                "feature_set": self.feature_set, "provenance": self.provenance}

    def save(self, path: str | os.PathLike) -> Path:
        """Write the choice as JSON (atomically)."""
        return atomic_write(path, json.dumps(self.to_json(), indent=1) + "\n")

    @classmethod
    def from_json(cls, data: Mapping[str, Any], *, source: str = "prior choice") -> PriorChoice:
        """Read a choice written by `save`.

        Raises
        ------
        InputError
            Naming `source` and the field that is missing or malformed.
        """
        if data.get("format") != _CHOICE_FORMAT:
            raise InputError(f"{source}: format {data.get('format')!r}; expected {_CHOICE_FORMAT!r} (a file "
                             "written by train/prior_choice.py)")
        try:
            classes = tuple(str(c) for c in data["classes"])
            mean = np.asarray(data["feature_mean"], dtype=np.float64)
            scale = np.asarray(data["feature_scale"], dtype=np.float64)
            weights = np.asarray(data["weights"], dtype=np.float64)
            feature_set = str(data.get("feature_set", LEGACY_FEATURE_SET))
            choice = cls(int(data["fdi"]), classes, mean, scale, weights, float(data["intercept"]),
                         dict(data.get("provenance", {})), feature_set)
        except (KeyError, TypeError, ValueError) as error:
            raise InputError(f"{source}: field {error} missing or malformed") from None
        if feature_set not in FEATURE_SETS:
            raise InputError(f"{source}: feature_set {feature_set!r}; expected one of {list(FEATURE_SETS)}")
        if len(classes) != 2 or classes[0] == classes[1]:
            raise InputError(f"{source}: classes {list(classes)}; expected two different prior names")
        if mean.ndim != 1 or scale.shape != mean.shape or weights.shape != mean.shape \
                or not np.all(np.isfinite(weights)) or not np.all(scale > 0) \
                or not np.isfinite(choice.intercept):
            raise InputError(f"{source}: feature_mean {mean.shape}, feature_scale {scale.shape}, weights "
                             f"{weights.shape}; expected one (n,) shape, scales > 0, finite weights")
        return choice


class AutoPrior:
    """``prior = "auto"``: the shipped priors of two populations and the `PriorChoice` between them.

    `case` asks the classifier how likely each population is (the mean probability over the case's
    views) and, with ``mix = "pick"``, uses the likelier population's prior; with ``"blend"``, the
    priors mixed by the probability p: predictions (1 - p) c_0 + p c_1, covariance the mixture's,
    (1 - p) S_0 + p S_1 + p (1 - p) d d' (d the mean over views of c_1 - c_0), floor
    sqrt((1 - p) floor_0^2 + p floor_1^2).
    """

    def __init__(self, choice: PriorChoice, priors: Mapping[str, LearnedPrior], *, mix: str = PRIOR_MIX):
        if mix not in MIXES:
            raise InputError(f"prior_mix: {mix!r}; expected one of {list(MIXES)}")
        self.choice = choice
        self.priors = [priors[name] for name in choice.classes]
        self.mix = mix
        sizes = {p.n_modes for p in self.priors}
        # the row length each model expects of `features_of` (n_modes + 1 for both sets)
        rows = {model.row_length for model in (choice, *self.priors)}
        if len(sizes) != 1 or rows != {next(iter(sizes)) + 1}:
            raise InputError(f"the priors {list(choice.classes)} of tooth {choice.fdi} and their choice "
                             f"disagree: {sorted(sizes)} modes, rows of {sorted(rows)} features")
        self.n_modes = self.priors[0].n_modes

    def check(self, ssm: SSM, *, what: str = "prior") -> None:
        """Refuse an SSM other than the one both priors were learned for (`LearnedPrior.check`)."""
        for name, prior in zip(self.choice.classes, self.priors):
            prior.check(ssm, what=f"{what} {name!r}")
        if int(ssm.fdi) != self.choice.fdi:
            raise InputError(f"the prior choice is for tooth {self.choice.fdi}, but the SSM models tooth "
                             f"{ssm.fdi}")

    def case(self, features: Sequence[np.ndarray]) -> CasePrior:
        """The prior of one case seen in ``len(features)`` views (class docstring)."""
        p = float(np.mean([self.choice.probability(f) for f in features]))
        first, second = self.choice.classes
        models = [self.choice, *self.priors]
        clipped = sum(int(np.any([m.beyond(f) for m in models], axis=0).sum()) for f in features)
        info: dict[str, Any] = {"prior_probability": {second: p}, "prior_classes": [first, second],
                                "prior_mix": self.mix, "features_clipped": clipped}
        if self.mix == "pick":
            info["prior_chosen"] = second if p > 0.5 else first
            return replace(self.priors[int(p > 0.5)].case(features), info=info)
        a, b = ([prior.predict(f) for f in features] for prior in self.priors)
        d = np.mean([cb - ca for ca, cb in zip(a, b)], axis=0)
        covariance = (1 - p) * self.priors[0].covariance + p * self.priors[1].covariance \
            + p * (1 - p) * np.outer(d, d)
        floor = float(np.sqrt((1 - p) * self.priors[0].floor_mm ** 2 + p * self.priors[1].floor_mm ** 2))
        return CasePrior([(1 - p) * ca + p * cb for ca, cb in zip(a, b)], covariance, floor, info)


def load_choice(tooth: int, path: str | os.PathLike | None = None) -> PriorChoice:
    """The shipped `PriorChoice` of `tooth` (``recon/models/prior_choice_<FDI>.json``), or the one at
    `path`.

    Raises
    ------
    InputError
        If no choice ships for the tooth, or the file is missing, malformed or of another tooth.
    """
    if path is None:
        path = MODELS_DIR / f"prior_choice_{int(tooth)}.json"
        if not path.is_file():
            shipped = sorted(p.stem.rsplit("_", 1)[-1] for p in MODELS_DIR.glob("prior_choice_*.json"))
            raise InputError(f"prior {AUTO!r}: no prior choice ships for tooth {tooth} (shipped: "
                             f"{', '.join(shipped) or 'none'}); name a prior instead, or learn a choice "
                             "with train/prior_choice.py")
    path = Path(path)
    try:
        data = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as error:
        raise InputError(f"prior choice {path}: not readable as JSON ({error})") from None
    choice = PriorChoice.from_json(data, source=str(path))
    if choice.fdi != int(tooth):
        raise InputError(f"prior choice {path} is for tooth {choice.fdi}, but the case is tooth {tooth}")
    return choice


def load_prior(spec: str | os.PathLike, tooth: int | None, *,
               mix: str = PRIOR_MIX) -> LearnedPrior | AutoPrior:
    """The prior a ``prior`` option names: a shipped one of `tooth` (``"builtin"``, ``"builtin-ssm"``:
    `BUILTIN_PRIORS`), ``"auto"`` (both, chosen per case by the shipped `PriorChoice`: `AutoPrior`,
    with `mix`), or a path, in which ``{tooth}`` becomes the FDI number.

    Raises
    ------
    InputError
        If the file is missing or malformed, or no prior of that name ships for the tooth.
    """
    text = str(spec)
    if text == AUTO:
        if tooth is None:
            raise InputError(f"prior {AUTO!r} needs the tooth's FDI number; pass --tooth")
        choice = load_choice(int(tooth))
        unknown = [name for name in choice.classes if name not in BUILTIN_PRIORS]
        if unknown:
            raise InputError(f"the prior choice of tooth {tooth} names {unknown}; expected shipped priors "
                             f"({', '.join(map(repr, BUILTIN_PRIORS))})")
        return AutoPrior(choice, {name: load_prior(name, tooth) for name in choice.classes}, mix=mix)
    if mix not in MIXES:
        raise InputError(f"prior_mix: {mix!r}; expected one of {list(MIXES)}")
    if text in BUILTIN_PRIORS:
        if tooth is None:
            raise InputError(f"the {text} learned prior needs the tooth's FDI number; pass --tooth")
        folder = BUILTIN_PRIORS[text]
        path = folder / f"shape_prior_{int(tooth)}.json"
        if not path.is_file():
            shipped = sorted(p.stem.rsplit("_", 1)[-1] for p in folder.glob("shape_prior_*.json"))
            raise InputError(f"no {text} learned prior ships for tooth {tooth} (shipped: "
                             f"{', '.join(shipped) or 'none'}); "
                             "learn one with train/shape_prior.py and pass its path as prior")
    else:
        if "{tooth}" in text and tooth is None:
            raise InputError(f"prior {text!r} names {{tooth}}, but the tooth is not known; pass --tooth")
        path = Path(text.replace("{tooth}", str(tooth))).expanduser()
        if not path.is_file():
            raise InputError(f"learned prior {path} does not exist; expected a JSON file written by "
                             "train/shape_prior.py, or one of "
                             f"{', '.join(map(repr, [*BUILTIN_PRIORS, AUTO]))}")
    try:
        data = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as error:
        raise InputError(f"learned prior {path}: not readable as JSON ({error})") from None
    prior = LearnedPrior.from_json(data, source=str(path))
    if tooth is not None and prior.fdi != int(tooth):
        raise InputError(f"learned prior {path} is for tooth {prior.fdi}, but the case is tooth {tooth}")
    return prior


@dataclass(frozen=True)
class _Ridge:
    """A ridge fit on standardised features with an unpenalised intercept."""

    mean: np.ndarray
    scale: np.ndarray
    weights: np.ndarray          # (k, d + 1)

    def __call__(self, x: np.ndarray) -> np.ndarray:
        z = (np.atleast_2d(x) - self.mean) / self.scale
        return z @ self.weights[:, :-1].T + self.weights[:, -1]


def _ridge(x: np.ndarray, y: np.ndarray, lam: float) -> _Ridge:
    mean = x.mean(axis=0)
    scale = x.std(axis=0)
    scale = np.where(scale > 1e-12, scale, 1.0)
    z = (x - mean) / scale
    y_mean = y.mean(axis=0)
    u, s, vt = np.linalg.svd(z, full_matrices=False)
    coef = vt.T @ np.diag(s / (s ** 2 + lam)) @ u.T @ (y - y_mean)       # (d, k)
    return _Ridge(mean, scale, np.c_[coef.T, y_mean])


def fit_prior(features: np.ndarray, targets: np.ndarray, *, fdi: int, ssm: SSM, floors_mm: Sequence[float],
              ridges: Sequence[float] = (0.01, 0.1, 0.3, 1, 3, 10, 30, 100, 300, 1000),
              groups: Sequence[Any] | None = None, feature_set: str = FEATURE_SET,
              provenance: Mapping[str, Any] | None = None) -> LearnedPrior:
    """Learn a prior from training cases: ridge regression chosen by leave-one-group-out error.

    Parameters
    ----------
    features : (n, m) float64
        `features_of` of each case's silhouette fit (m = k + 1: its k coefficients, then its log
        scale); `feature_set` picks what the prior reads of them (`model_inputs`).
    targets : (n, k) float64
        Each case's oracle-fit coefficients, sigma units.
    fdi : int
    ssm : SSM
        The SSM the features and targets were computed with.
    floors_mm : sequence of float
        Each case's oracle-fit RMS, mm.
    ridges : sequence of float
        Ridge weights tried (on standardised features; the intercept is not penalised).
    groups : sequence, optional
        A label per case: cases of one label are left out together (the views of one individual
        share its targets, so leaving one view out while its twin stays in would flatter small
        ridges). None: every case on its own.
    feature_set : str
        `FEATURE_SETS`: ``"coefficients"`` (the first k of each row, the default) or
        ``"coefficients+log-scale"`` (the whole row, of any length).
    provenance : mapping, optional

    Returns
    -------
    LearnedPrior

    Raises
    ------
    InputError
        With fewer cases than features + 2, rows of another length than the set reads, or
        non-finite values.
    """
    x = np.asarray(features, dtype=np.float64)
    y = np.asarray(targets, dtype=np.float64)
    if x.ndim != 2 or y.ndim != 2 or len(x) != len(y):
        raise InputError(f"features {x.shape} and targets {y.shape}: expected (n, d) and (n, k)")
    x = model_inputs(x, feature_set, y.shape[1] if feature_set == "coefficients" else x.shape[1],
                     what=f"the training rows of tooth {fdi}")
    n, d = x.shape
    if n < d + 2:
        raise InputError(f"{n} training cases for {d} features; need at least {d + 2}")
    if not (np.all(np.isfinite(x)) and np.all(np.isfinite(y))):
        raise InputError("training features or targets hold NaN or inf")
    group_of = np.arange(n) if groups is None else np.unique(np.asarray(groups), return_inverse=True)[1]
    if len(group_of) != n:
        raise InputError(f"{len(group_of)} groups for {n} training cases")
    scores = {}
    best = None
    for lam in ridges:
        held = np.zeros_like(y)
        for g in np.unique(group_of):
            out = group_of == g
            fitted = _ridge(x[~out], y[~out], float(lam))
            held[out] = y[out] - fitted(x[out])
        err = float((held ** 2).sum(axis=1).mean())
        scores[f"{lam:g}"] = err
        if best is None or err < best[0]:
            best = (err, float(lam), held)
    _, lam, held = best
    model = _ridge(x, y, lam)
    intercept_only = np.zeros_like(y)
    for g in np.unique(group_of):
        out = group_of == g
        intercept_only[out] = y[out] - y[~out].mean(axis=0)
    provenance = dict(provenance or {})
    provenance.update(n_cases=int(n), n_groups=int(len(np.unique(group_of))), loo_error_sigma2=scores,
                      loo_error_intercept_only=float((intercept_only ** 2).sum(axis=1).mean()),
                      loo_error_zero=float((y ** 2).sum(axis=1).mean()), fit_options=FIT_OPTIONS)
    mean, scale, weights = model.mean, model.scale, model.weights
    covariance = held.T @ held / n
    k = y.shape[1]
    return LearnedPrior(int(fdi), k, weights, mean, scale, covariance, float(np.median(floors_mm)),
                        float(lam),
                        {"n_points": int(len(ssm.mean)), "variances": ssm.variances[:k].tolist()}, provenance,
                        feature_set)


def prediction_sigma(ssm: SSM, result, prior: LearnedPrior | CasePrior, *, sigma_scale: float) -> np.ndarray:
    """`vertex_sigma` of a reconstruction (`recon.reconstruction.Reconstruction`) under `prior` (its
    ``covariance`` and ``floor_mm``): one value per vertex of ``result.mesh``.

    Raises
    ------
    RuntimeError
        If the sigmas do not match the mesh's vertices one to one.
    """
    sigma = vertex_sigma(ssm, result.coefficients, prior.covariance, pose_scale=result.pose.scale,
                         subdivide=result.options.subdivide, floor_mm=prior.floor_mm, sigma_scale=sigma_scale)
    if len(sigma) != len(result.mesh.vertices):
        raise RuntimeError(f"{len(sigma)} sigmas for {len(result.mesh.vertices)} vertices")
    return sigma


def vertex_sigma(ssm: SSM, b_mm: np.ndarray, covariance: np.ndarray, *, pose_scale: float, subdivide: int,
                 floor_mm: float, sigma_scale: float = 1.0) -> np.ndarray:
    """Per-vertex standard deviation along the normal of the shape b, subdivided (module docstring).

    Computed exactly at the SSM's vertices (normals of the shape b, each mode's displacement per
    sigma), then Loop-subdivided with the surface as a scalar, like the stability weights in
    `recon.reconstruction`: exact where neighbouring vertices move together, as the smooth modes
    make them (on the test model: within 1% of the exact subdivided computation at the median vertex,
    8% at the 95th percentile, where the coarse normals turn), and it costs two
    subdivisions instead of one per mode.

    Returns
    -------
    (n,) float64, mm
        In the vertex order of the subdivided surface.
    """
    k = covariance.shape[0]
    vertices = ssm.shape(np.asarray(b_mm, dtype=np.float64)) if len(b_mm) else ssm.mean.copy()
    sd = np.sqrt(np.maximum(ssm.variances[:k], 1e-12))
    modes = ssm.modes[:, :k].reshape(-1, 3, k) * sd
    normals = np.asarray(trimesh.Trimesh(vertices, ssm.faces, process=False).vertex_normals)
    along = np.einsum("nd,ndk->nk", normals, modes) * float(pose_scale)       # (n, k) mm per sigma
    var = np.einsum("nk,kl,nl->n", along, covariance, along)
    sigma = float(sigma_scale) * np.sqrt(np.maximum(var, 0.0) + float(floor_mm) ** 2)
    faces = ssm.faces
    for _ in range(subdivide):
        vertices, fine, faces = _subdivide(vertices, sigma, faces)
        sigma = fine
    return sigma


def refit(ssm: SSM, pose: Similarity, c_sigma: np.ndarray, mask: np.ndarray, K: np.ndarray, *,
          robust_px: float | None, prior_cov: np.ndarray | None = None, prior_weight: float = 1.0,
          rounds: int = 3) -> tuple[Similarity, np.ndarray]:
    """Refit the similarity pose to the silhouette with the shape c (sigma units) held, or, with
    `prior_cov`, pose and coefficients under the prior N(c, prior_cov) (weight `prior_weight`
    against the outline term, as lambda2 weighs the SSM's prior in the paper's fit).

    Returns
    -------
    pose : Similarity
    b : (k,) float64
        The coefficients, mm units of the modes.
    """
    k = len(c_sigma)
    sd = np.sqrt(np.maximum(ssm.variances[:k], 1e-12))
    c = np.asarray(c_sigma, dtype=np.float64).copy()
    free = prior_cov is not None
    whiten = np.linalg.inv(np.linalg.cholesky(prior_cov + 1e-9 * np.eye(k))) if free else None
    centre = c.copy()
    distance = spline_sampler(np.where(mask, -1.0, 1.0).astype(np.float32) * edge_distance(mask))
    for _ in range(rounds):
        vertices = ssm.shape(c * sd)
        ids = outline_vertices(trimesh.Trimesh(vertices, ssm.faces, process=False), K, pose, mask.shape)
        if len(ids) < 10:
            break
        start = pose
        basis = ssm.modes[:, :k].reshape(-1, 3, k)[ids] * sd
        mean_ids = ssm.mean[ids]
        m = len(ids)

        def residuals(x: np.ndarray) -> np.ndarray:
            coef = x[7:] if free else c
            p = start.perturbed(x[:7])
            cam = p.apply(mean_ids + basis @ coef)
            d = _outline_residuals(distance(project(cam, K)), robust_px=robust_px) \
                if (cam[:, 2] > 1e-6).all() else np.full(m, 1e3)
            extra = [np.sqrt(prior_weight) * whiten @ (coef - centre)] if free else []
            # the paper's fit's weak hold on the scale (recon.reconstruction._fit_shape)
            return np.concatenate([d / np.sqrt(m), *extra, [np.log(p.scale) / 0.05]])

        x0 = np.r_[np.zeros(7), c] if free else np.zeros(7)
        pose_scale = np.r_[[0.01] * 3, [0.1] * 3, [0.01]]
        x_scale = np.r_[pose_scale, np.ones(k)] if free else pose_scale
        x = least_squares(residuals, x0, method="trf", x_scale=x_scale).x
        pose = start.perturbed(x[:7])
        if free:
            c = x[7:]
    return pose, c * sd


def _option(opts: dict, name: str, kind: type, default: Any) -> Any:
    value = opts.pop(name, default)
    wrong_float = isinstance(value, bool) or not isinstance(value, (int, float))
    if (kind is bool and not isinstance(value, bool)) or (kind is float and wrong_float):
        raise InputError(f"learned-prior option {name}: {value!r}; expected a {kind.__name__}")
    return kind(value)


@dataclass(frozen=True)
class _Settings:
    ssm: str
    prior: str
    refit: str
    prior_weight: float
    sigma_scale: float
    recon: dict[str, Any]
    align: str = "silhouette"
    candidates: int = 8
    led_mm: tuple[float, float, float] = (3.0, 0.0, 0.0)
    refit_from: str = "fit"
    prior_mix: str = PRIOR_MIX


#: The defaults of the method's own options (chosen on the validation split, bench/FINDINGS.md).
DEFAULTS = {"refit": "pose", "prior_weight": 1.0, "sigma_scale": 1.0, "inject": True}
#: How the template's starting pose is chosen: the silhouette alignment's best IoU (`learned-prior`),
#: or the lowest shading energy among its polished candidates (`shading-pose`, `recon.shading`).
ALIGNS = ("silhouette", "shading")
#: Where the pose refit starts: the silhouette fit's pose, or the template alignment's (the pose the
#: fit started from, before the outline pulled it with the SSM's shape).
REFIT_FROM = ("fit", "alignment")


def _settings(options: Mapping[str, Any]) -> _Settings:
    opts = dict(options)
    ssm = str(opts.pop("ssm", "sjtu"))
    prior = str(opts.pop("prior", "builtin"))
    mode = str(opts.pop("refit", DEFAULTS["refit"]))
    if mode not in REFITS:
        raise InputError(f"learned-prior option refit: {mode!r}; expected one of {list(REFITS)}")
    weight = _option(opts, "prior_weight", float, DEFAULTS["prior_weight"])
    scale = _option(opts, "sigma_scale", float, DEFAULTS["sigma_scale"])
    if weight <= 0 or scale <= 0:
        raise InputError(f"learned-prior options prior_weight {weight} and sigma_scale {scale} must be > 0")
    inject = _option(opts, "inject", bool, DEFAULTS["inject"])
    align = str(opts.pop("align", "silhouette"))
    if align not in ALIGNS:
        raise InputError(f"learned-prior option align: {align!r}; expected one of {list(ALIGNS)}")
    candidates = opts.pop("candidates", 8)
    if isinstance(candidates, bool) or not isinstance(candidates, int) or not 1 <= candidates <= 32:
        raise InputError(f"learned-prior option candidates: {candidates!r}; expected an integer in 1..32")
    led = opts.pop("led_mm", [3.0, 0.0, 0.0])
    try:
        led_mm = tuple(float(v) for v in led)
    except (TypeError, ValueError):
        led_mm = ()
    if len(led_mm) != 3 or not np.isfinite(led_mm).all():
        raise InputError(f"learned-prior option led_mm: {led!r}; expected 3 numbers (mm, camera frame)")
    refit_from = str(opts.pop("refit_from", "fit"))
    if refit_from not in REFIT_FROM:
        raise InputError(f"learned-prior option refit_from: {refit_from!r}; expected one of "
                         f"{list(REFIT_FROM)}")
    mix = str(opts.pop("prior_mix", PRIOR_MIX))
    if mix not in MIXES:
        raise InputError(f"learned-prior option prior_mix: {mix!r}; expected one of {list(MIXES)}")
    for name, value in FIT_OPTIONS.items():
        if name in opts and opts[name] != value:
            raise InputError(f"learned-prior option {name}: {opts[name]!r}; the prior's features come from "
                             f"the silhouette fit with {name} = {value!r} (learn a new prior to change it)")
    recon = {**opts, **FIT_OPTIONS, "inject": inject}
    return _Settings(ssm, prior, mode, weight, scale, recon, align, candidates, led_mm, refit_from, mix)


@register_method("learned-prior")
class LearnedPriorMethod:
    """``learned-prior`` (module docstring). Options: ``ssm`` (as the paper's methods), ``prior``
    (``"builtin"``, ``"builtin-ssm"``, ``"auto"`` or a path, ``{tooth}`` allowed), ``prior_mix``
    (`MIXES`, for ``"auto"``), ``refit`` (`REFITS`), ``prior_weight``, ``sigma_scale``, ``inject``,
    and the switches of
    `recon.reconstruction.ReconOptions` except the silhouette fit's (`FIT_OPTIONS`, fixed by the prior)."""

    name = "learned-prior"
    oracle_files: tuple[str, ...] = ()

    def check_options(self, options: Mapping[str, Any], *, tooth: int | None = None) -> None:
        """Refuse unknown switches, a missing SSM or prior, or a prior of another SSM, before any work.

        Raises
        ------
        InputError
        """
        settings = _settings(options)
        ssm = resolve_ssm(settings.ssm, tooth)
        load_prior(settings.prior, tooth if tooth is not None else ssm.fdi, mix=settings.prior_mix).check(ssm)
        parse_options("proposed", settings.recon)

    def __call__(self, inputs: SampleInputs, out: Path, *, options: Mapping[str, Any]) -> MethodResult:
        t0 = time.perf_counter()
        camera = Camera.load(inputs.camera)
        image = decode(inputs.image)
        mask = decode(inputs.mask) > 0
        load_s = time.perf_counter() - t0
        result, sigma, info = self.reconstruct(image, camera, options, tooth=inputs.tooth, oracle_mask=mask)
        write_prediction(out, result.mesh, sigma)
        json.dumps(info)
        return MethodResult(timings={"load": load_s, **info.pop("timings")}, info=info)

    def reconstruct(self, image: np.ndarray, camera: Camera, options: Mapping[str, Any], *, tooth: int | None,
                    oracle_mask: np.ndarray):
        """(result, sigma, info) of one image: `reconstruct_learned` (a subclass may run more)."""
        return reconstruct_learned(image, camera, options, tooth=tooth, oracle_mask=oracle_mask)


@register_method("shading-pose")
class ShadingPoseMethod(LearnedPriorMethod):
    """``shading-pose``: ``learned-prior`` whose silhouette fit starts from the pose chosen by the
    shading (``align = "shading"``): among the silhouette alignment's `candidates` polished poses
    (`recon.align.align_candidates`), the one whose aligned mean shape best explains the image's
    shading under a Lambertian LED model (`recon.shading`, the LED at ``led_mm`` in the camera frame).
    Options as ``learned-prior``'s (``refit_from = "alignment"`` starts the pose refit from the chosen
    candidate instead of the silhouette fit's pose; `REFIT_FROM`); ``align = "silhouette"`` is
    ``learned-prior`` itself."""

    name = "shading-pose"

    def check_options(self, options: Mapping[str, Any], *, tooth: int | None = None) -> None:
        super().check_options({"align": "shading", **options}, tooth=tooth)

    def __call__(self, inputs: SampleInputs, out: Path, *, options: Mapping[str, Any]) -> MethodResult:
        return super().__call__(inputs, out, options={"align": "shading", **options})


def reconstruct_learned(image: np.ndarray, camera, options: Mapping[str, Any], *, tooth: int | None,
                        oracle_mask: np.ndarray | None = None, prompt: tuple[float, float] | None = None,
                        other_views: Sequence[tuple[np.ndarray, Camera, np.ndarray | None, np.ndarray]] = (),
                        targets_out: list | None = None):
    """``learned-prior`` on one image (module docstring).

    Parameters
    ----------
    other_views : sequence of (image, Camera, mask or None, (4, 4) float64)
        With ``align = "shading"``: other views of the same tooth, each as delivered (image, camera,
        the oracle mask in distorted geometry or None) with the rigid motion from this camera's frame
        into its own. Each is segmented as this image is, and a candidate pose P is scored by the
        mean of every view's shading energy, the other views seeing the template at ``motion o P``.
        Empty: this image's energy alone.
    targets_out : list, optional
        Receives each other view's `ShadingTarget` (its undistorted image inside its segmentation,
        the LED at ``led_mm``), in the order of `other_views`.

    Returns
    -------
    result : recon.reconstruction.Reconstruction
    sigma : (n,) float64
        Per output vertex, mm.
    info : dict
        JSON-serialisable: the reconstruction's info, the features and prediction, ``timings``.

    Raises
    ------
    InputError
        For an unknown option, a missing SSM or prior, or a prior of another SSM.
    """
    settings = _settings(options)
    t0 = time.perf_counter()
    ssm = resolve_ssm(settings.ssm, tooth)
    prior = load_prior(settings.prior, tooth if tooth is not None else ssm.fdi, mix=settings.prior_mix)
    prior.check(ssm)
    load_s = time.perf_counter() - t0
    state: dict[str, Any] = {}
    picked: dict[str, CasePrior] = {}

    def step(*, pose: Similarity, b: np.ndarray, mask: np.ndarray, K: np.ndarray, robust_px: float | None
             ) -> tuple[Similarity, np.ndarray]:
        t = time.perf_counter()
        f = features_of(b, pose.scale, ssm, prior.n_modes)
        case = picked["case"] = prior.case([f])
        c = case.predictions[0]
        state.update(features=f.tolist(), predicted_sigma=c.tolist(), contour_scale=pose.scale, **case.info)
        sd = np.sqrt(np.maximum(ssm.variances[:prior.n_modes], 1e-12))
        if settings.refit_from == "alignment":
            pose = aligned["pose"]
        if settings.refit == "none":
            new = (pose, c * sd)
        else:
            new = refit(ssm, pose, c, mask, K, robust_px=robust_px,
                        prior_cov=case.covariance if settings.refit == "posterior" else None,
                        prior_weight=settings.prior_weight)
        state["refit_s"] = time.perf_counter() - t
        return new

    def choose(*, template: trimesh.Trimesh, mask: np.ndarray, K: np.ndarray, mesial_prior,
               image: np.ndarray):
        t = time.perf_counter()
        candidates = align_candidates(template, mask, K, n_refine=settings.candidates,
                                      mesial_prior=mesial_prior)
        target = ShadingTarget(image, mask, K, led_mm=settings.led_mm)
        poses = [c.pose for c in candidates]
        energies = shading_energies(target, ssm, poses)
        if other_views:
            per_view = [energies]
            for other, motion in zip(others, motions):
                per_view.append(shading_energies(other, ssm, [motion.compose(p) for p in poses]))
            energies = np.mean(per_view, axis=0)
            state["shading_energies_views"] = [e.tolist() for e in per_view]
        chosen = int(np.argmin(energies))
        state.update(shading_energies=energies.tolist(), shading_chosen=chosen,
                     candidate_ious=[c.iou for c in candidates], shading_s=time.perf_counter() - t)
        aligned["pose"] = candidates[chosen].pose
        return candidates[chosen]

    def silhouette(*, template: trimesh.Trimesh, mask: np.ndarray, K: np.ndarray, mesial_prior,
                   image: np.ndarray):
        found = align_template(template, mask, K, mesial_prior=mesial_prior)   # reconstruct's own
        aligned["pose"] = found.pose
        return found

    others: list[ShadingTarget] = []
    motions = [Similarity(1.0, m[:3, :3], m[:3, 3])
               for m in (np.asarray(view[3], dtype=np.float64) for view in other_views)]
    if other_views:
        if settings.align != "shading":
            raise InputError("learned-prior: other views inform only the shading's choice of the pose "
                             "(align = \"shading\")")
        t = time.perf_counter()
        opts = parse_options("proposed", settings.recon)
        for view_image, view_camera, view_mask, _ in other_views:
            pinhole, seg = segment_view(view_image, view_camera, opts, oracle_mask=view_mask)
            others.append(ShadingTarget(pinhole, seg.mask, view_camera.K, led_mm=settings.led_mm))
        if targets_out is not None:
            targets_out.extend(others)
        state["other_views_s"] = time.perf_counter() - t
    aligned: dict[str, Similarity] = {}
    result = reconstruct(image, camera, ssm, method="proposed", options=settings.recon,
                         oracle_mask=oracle_mask, prompt=prompt, refine=step,
                         align=choose if settings.align == "shading" else silhouette)
    t = time.perf_counter()
    sigma = prediction_sigma(ssm, result, picked["case"], sigma_scale=settings.sigma_scale)
    info = result.info()
    info.update(ssm=settings.ssm, prior=settings.prior, refit=settings.refit, **state,
                sigma_mean_mm=float(sigma.mean()))
    info.pop("refit_s", None)
    info.pop("shading_s", None)
    info.pop("other_views_s", None)
    info["timings"] = {"ssm_load": load_s, **result.timings, "refit": state.get("refit_s", 0.0),
                       "sigma": time.perf_counter() - t}
    if other_views:
        info["timings"]["other_views"] = state["other_views_s"]
    if settings.align == "shading":
        info["timings"]["shading"] = state.get("shading_s", 0.0)   # part of "align"
    info["align"] = settings.align
    return result, sigma, info


def write_prediction(out: Path, mesh: trimesh.Trimesh, sigma: np.ndarray) -> None:
    """Write the PLY `out` and its ``.sigma.npy`` beside it, each atomically (the sigma first, so a
    PLY on disk always has its sigma)."""
    out = Path(out)
    with atomic_path(out) as tmp, atomic_path(out.with_suffix(".sigma.npy")) as tmp_sigma:
        with open(tmp_sigma, "wb") as handle:           # a handle: np.save would append .npy to a name
            np.save(handle, np.asarray(sigma, dtype=np.float64))
        tmp.write_bytes(mesh.export(file_type="ply", encoding="binary"))
