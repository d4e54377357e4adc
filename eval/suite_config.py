"""Suite files: the suite's model (pydantic), reading a suite file, and the case grid it expands to.

The file format, key by key, is in `eval.suite`'s module docstring. `set_scene_field` applies a
dotted-path scene override (a suite's `scene_overrides`, a highlight sweep's axes).
"""

from __future__ import annotations

import hashlib
import itertools
import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from synth.core.dataset import SAMPLE_FILES
from synth.core.errors import InputError, validation_message
from synth.core.fdi import validate_fdi
from synth.core.paths import is_file, read_toml

__all__ = ["MetricOptions", "MethodEntry", "SuiteConfig", "load_suite", "suite_from_dict", "Case",
           "DatasetSample", "PhotoSource", "expand_cases", "set_scene_field"]

_SCALAR = (bool, int, float, str)


class MetricOptions(BaseModel):
    """How each case is scored (`eval.evaluation.evaluate`)."""

    model_config = ConfigDict(frozen=True, extra="forbid")
    align: bool = Field(default=True, description="similarity + ICP first; false: calibrated frames")
    n_samples: int = Field(default=20000, ge=100, description="area-uniform samples per surface")
    tau_mm: float = Field(default=0.5, gt=0, description="DSC tolerance, mm")
    roi_percentile: float = Field(default=70.0, ge=0, lt=100, description="occlusal ROI, percent")
    seed: int = Field(default=0, ge=0, description="seed of the surface sampling")


def _check_switches(value: dict[str, Any]) -> dict[str, Any]:
    for key, v in value.items():
        if not key.isidentifier():
            raise ValueError(f"switch name {key!r} must be an identifier (letters, digits, _)")
        values = v if isinstance(v, list) else [v]
        if isinstance(v, list) and not v:
            raise ValueError(f"switch {key!r}: an empty list expands to no case; give a value")
        for item in values:
            if not isinstance(item, (*_SCALAR, list)):
                raise ValueError(f"switch {key!r}: value {item!r} should be a bool, number or string")
    return value


class MethodEntry(BaseModel):
    """One method of the grid: a registered name, or a named external command template."""

    model_config = ConfigDict(frozen=True, extra="forbid")
    name: str = Field(min_length=1, description="registered method, or the label of a command")
    command: str | None = Field(default=None, description="external command template")
    timeout_s: float = Field(default=600.0, gt=0, description="external command time limit, s")
    env: dict[str, str] = Field(default_factory=dict, description="extra environment variables")
    oracle_files: tuple[str, ...] = Field(default=(), description="ground-truth files it may read")
    options: dict[str, Any] = Field(default_factory=dict, description="its switches; lists expand")

    @field_validator("name")
    @classmethod
    def _name(cls, v: str) -> str:
        if any(c.isspace() for c in v):
            raise ValueError(f"method name {v!r} must not contain whitespace")
        return v

    @field_validator("options")
    @classmethod
    def _options(cls, v: dict[str, Any]) -> dict[str, Any]:
        return _check_switches(v)

    @field_validator("oracle_files")
    @classmethod
    def _oracle(cls, v: tuple[str, ...]) -> tuple[str, ...]:
        bad = sorted(set(v) - set(SAMPLE_FILES))
        if bad:
            raise ValueError(f"unknown sample file(s) {bad}; a sample holds {', '.join(SAMPLE_FILES)}")
        return v


class PhotoSource(BaseModel):
    """Real photographs a suite imports into its datasets folder and scores (`synth.photos`)."""

    model_config = ConfigDict(frozen=True, extra="forbid")
    folder: str = Field(min_length=1, description="photo_<i>.png, boundary_<i>.png and the fit; "
                        "'{shared}' stands for the shared data folder")
    crowns: str = Field(min_length=1, description="the patient's crowns, arch frame, one file per tooth")
    photos: list[int] = Field(default=[0, 1], min_length=1, description="photo indices")
    fit: str | None = Field(default=None, description="the saved fit (default: the one .h5 in folder)")
    min_iou: float = Field(default=0.5, gt=0, le=1, description="least IoU of a crown-region match")
    refine: bool = Field(default=True, description="refine the fit's camera to the crowns' outlines")
    twin_scene: str | None = Field(default=None, description="score the photos' digital twins rendered "
                                   "with this scene (built-in name or file; synth.twins) "
                                   "instead of the photos")
    twin_spp: int | None = Field(default=None, ge=1, description="override the twin scene's render.spp")

    @field_validator("photos")
    @classmethod
    def _photos(cls, v: list[int]) -> list[int]:
        if any(i < 0 for i in v) or len(set(v)) != len(v):
            raise ValueError(f"photos {v}: expected distinct non-negative photo indices")
        return v


#: Suite keys that describe rendering datasets (refused beside `dataset` or `photos`).
_RENDER_KEYS = frozenset({"scene", "spp", "scale", "views", "seeds", "individuals", "data_dir",
                          "scene_overrides"})


class SuiteConfig(BaseModel):
    """A suite file (see the module docstring for every key)."""

    model_config = ConfigDict(frozen=True, extra="forbid")
    name: str = Field(default="suite", min_length=1)
    scene: str = Field(default="default", description="built-in scene name or scene file")
    spp: int | None = Field(default=None, ge=1, description="override render.spp")
    scale: float | None = Field(default=None, gt=0, le=1, description="override render.scale")
    teeth: list[int] = Field(min_length=1, description="FDI numbers")
    views: list[int] = Field(default=[1], min_length=1, description="paper views (1, 2)")
    seeds: list[int] = Field(default=[0], min_length=1, description="dataset seeds")
    individuals: int | list[int] = Field(default=1, description="count, or sample indices")
    max_cases: int = Field(default=100_000, ge=1, description="refuse a grid of more cases than this "
                           "(a typo such as individuals = 100000 would otherwise run for months)")
    data_dir: str | None = Field(default=None, description="dataset folder (default RUN/datasets)")
    dataset: str | None = Field(default=None, description="an existing dataset (e.g. real photographs, "
                                "toothbench photo import): its samples of `teeth` are the cases' "
                                "images, nothing is rendered")
    photos: PhotoSource | None = Field(default=None, description="real photographs to import and "
                                       "score (instead of rendering)")
    scene_overrides: dict[str, Any] = Field(default_factory=dict,
                                            description="scene fields by dotted path ('tooth.source')")
    metrics: MetricOptions = Field(default_factory=MetricOptions)
    ablations: dict[str, Any] = Field(default_factory=dict, description="switches of every method")
    methods: list[MethodEntry] = Field(min_length=1)

    @field_validator("teeth")
    @classmethod
    def _teeth(cls, v: list[int]) -> list[int]:
        for fdi in v:
            validate_fdi(fdi)
        return v

    @field_validator("views")
    @classmethod
    def _views(cls, v: list[int]) -> list[int]:
        bad = [x for x in v if x not in (1, 2)]
        if bad:
            raise ValueError(f"views {bad}: the paper's views are 1 and 2")
        return v

    @field_validator("seeds")
    @classmethod
    def _seeds(cls, v: list[int]) -> list[int]:
        if any(s < 0 for s in v) or len(set(v)) != len(v):
            raise ValueError(f"seeds {v}: expected distinct non-negative integers")
        return v

    @field_validator("individuals")
    @classmethod
    def _individuals(cls, v: int | list[int]) -> int | list[int]:
        if isinstance(v, int) and v < 1:
            raise ValueError(f"{v}: expected at least 1 individual")
        if isinstance(v, list) and (not v or any(i < 0 for i in v) or len(set(v)) != len(v)):
            raise ValueError(f"{v}: expected a non-empty list of distinct sample indices >= 0")
        return v

    @field_validator("ablations")
    @classmethod
    def _ablations(cls, v: dict[str, Any]) -> dict[str, Any]:
        return _check_switches(v)

    @model_validator(mode="after")
    def _unique(self) -> SuiteConfig:
        names = [m.name for m in self.methods]
        twice = sorted({n for n in names if names.count(n) > 1})
        if twice:
            raise ValueError(f"methods: name(s) {twice} appear more than once; give each entry its "
                             "own name")
        for m in self.methods:
            clash = sorted(set(m.options) & set(self.ablations))
            if clash:
                raise ValueError(f"methods: {m.name!r} sets switch(es) {clash} that [ablations] "
                                 "also sets; set each switch in one place")
        return self

    @model_validator(mode="after")
    def _dataset_alone(self) -> SuiteConfig:
        rendering = sorted(self.model_fields_set & (_RENDER_KEYS - {"data_dir"}))
        if self.dataset is not None and self.photos is not None:
            raise ValueError("give either dataset (an existing dataset) or [photos] (photographs to "
                             "import), not both")
        if self.dataset is not None and "data_dir" in self.model_fields_set:
            rendering.append("data_dir")
        source = "dataset" if self.dataset is not None else "[photos]" if self.photos is not None else None
        if source and rendering:
            raise ValueError(f"{source} scores real or existing samples, so {rendering} (which say how "
                             "to render a dataset) do not apply; drop them")
        return self

    @model_validator(mode="after")
    def _grid_size(self) -> SuiteConfig:
        if self.dataset is not None or self.photos is not None:
            return self  # counted when the dataset's samples are known (expand_cases)
        n_individuals = self.individuals if isinstance(self.individuals, int) else len(self.individuals)
        per_sample = sum(_n_combinations({**self.ablations, **m.options}) for m in self.methods)
        n = len(self.teeth) * len(self.views) * len(self.seeds) * n_individuals * per_sample
        if n > self.max_cases:
            raise ValueError(f"the grid has {n} cases, more than max_cases = {self.max_cases}; shrink "
                             "it, or raise max_cases if you mean it")
        if not isinstance(self.individuals, int) and max(self.individuals) >= 10 * self.max_cases:
            raise ValueError(f"individuals: sample index {max(self.individuals)} would render that many "
                             "samples; expected indices below 10 x max_cases")
        return self

    @property
    def individual_indices(self) -> list[int]:
        return list(range(self.individuals)) if isinstance(self.individuals, int) else list(self.individuals)


def _format_errors(error: ValidationError, source: str) -> str:
    def keep(part: Any) -> bool:
        return not (isinstance(part, str) and part.startswith(("function-", "list[", "int", "str"))
                    and part != "individuals")

    return validation_message(error.errors(), source, keep=keep, unknown_hint=lambda loc: (
        " (see eval.suite's docstring or scenes/suites/example.toml for the allowed keys)"), limit=20)


def suite_from_dict(data: dict, *, source: str = "suite") -> SuiteConfig:
    """Validate a suite given as a dict (a parsed TOML file).

    Raises
    ------
    InputError
        Naming each bad field path (e.g. ``methods.0.timeout_s``), its value and what is allowed.
    """
    try:
        return SuiteConfig.model_validate(data)
    except ValidationError as error:
        raise InputError(_format_errors(error, source)) from None


def load_suite(path: str | os.PathLike) -> SuiteConfig:
    """Read a suite file.

    Raises
    ------
    InputError
        If the file is missing, not TOML, or fails validation (the message names the field path).
    """
    path = Path(path)
    if not path.is_file():
        raise InputError(f"suite file {path} does not exist; see scenes/suites/ for examples")
    data = read_toml(path, what="suite file")
    return suite_from_dict(data, source=str(path))


def set_scene_field(scene: dict, dotted: str, value: Any, *, what: str) -> None:
    """Set the field at a dotted path (``"tooth.source"``) of a scene given as a dict, in place.

    Every part but the last must name a table of the scene; the last may be new (the scene's own
    validation, `synth.scene_config.scene_from_dict`, then names an unknown field and its allowed keys).

    Parameters
    ----------
    scene : dict
        A scene as `SceneConfig.model_dump(mode="json")` gives it.
    dotted : str
        The field's path, parts joined by '.'.
    value
        Its new value.
    what : str
        Where the path comes from, for messages ("suite scene_overrides", "sweep axis").

    Raises
    ------
    InputError
        If a part before the last is not a table of the scene.
    """
    *parents, last = dotted.split(".")
    table = scene
    for part in parents:
        if not isinstance(table.get(part), dict):
            raise InputError(f"{what}: {dotted!r}: the scene has no table {part!r}; expected a dotted "
                             "path into the scene such as 'tooth.source'")
        table = table[part]
    table[last] = value


# -- the grid -------------------------------------------------------------------------------------

def _n_combinations(switches: dict[str, Any]) -> int:
    n = 1
    for value in switches.values():
        n *= len(value) if isinstance(value, list) else 1
    return n


def _expand(switches: dict[str, Any]) -> list[dict[str, Any]]:
    keys = sorted(switches)
    lists = [switches[k] if isinstance(switches[k], list) else [switches[k]] for k in keys]
    return [dict(zip(keys, combo)) for combo in itertools.product(*lists)]


def _ssm_identity(value: Any, tooth: int) -> Any:
    """How an ``ssm`` switch identifies a case: a model file by its name and the sha256 of its
    bytes (so a run's cases do not depend on where the file lies, and a rebuilt model is a new case);
    "sjtu" and paths that do not exist (refused later, by the method) as written."""
    if not isinstance(value, str) or value == "sjtu":
        return value
    path = Path(value.replace("{tooth}", str(tooth))).expanduser()
    if not is_file(path):
        return value
    digest = hashlib.sha256(path.read_bytes()).hexdigest()
    return f"{path.name}@sha256:{digest[:16]}"


def _identified(options: dict[str, Any], tooth: int) -> dict[str, Any]:
    return {k: (_ssm_identity(v, tooth) if k == "ssm" else v) for k, v in options.items()}


def _label(options: dict[str, Any]) -> str:
    if not options:
        return "default"
    return ",".join(f"{k}={json.dumps(v) if not isinstance(v, str) else v}"
                    for k, v in sorted(options.items()))


@dataclass(frozen=True)
class Case:
    """One cell of the grid.

    Attributes
    ----------
    id : str
        16 hex digits, a hash of `params` (names the case's folder and its cases.jsonl line).
    params : dict
        The parameter columns of its results row.
    method : MethodEntry
    options : dict
        The ablation switches given to the method.
    """

    id: str
    params: dict[str, Any]
    method: MethodEntry
    options: dict[str, Any]

    @property
    def dataset_key(self) -> tuple[int, int, int]:
        return self.params["tooth"], self.params["view"], self.params["seed"]

    @property
    def sample_id(self) -> str:
        """The sample folder's name in its dataset."""
        return self.params.get("sample") or f"{self.params['individual']:06d}"


@dataclass(frozen=True)
class DatasetSample:
    """A sample of an existing dataset a suite scores (`SuiteConfig.dataset`)."""

    id: str
    tooth: int
    view: int


def expand_cases(suite: SuiteConfig, samples: list[DatasetSample] | None = None) -> list[Case]:
    """Every case of the grid, in a fixed order (teeth, views, seeds, individuals, methods, switches).

    Parameters
    ----------
    suite : SuiteConfig
    samples : list of DatasetSample, optional
        With `suite.dataset` or `suite.photos`: the samples of the suite's teeth
        (`eval.suite.dataset_samples`), each
        one case per method and switch combination (in their order), 'individual' their position.

    Returns
    -------
    list of Case
        len = teeth x views x seeds x individuals (or samples) x sum over methods of its switch
        combinations. An ``ssm`` switch naming a model file appears in the parameters (and so in
        the case's id) as the file's name and sha256 (`_ssm_identity`); the method still gets the path.

    Raises
    ------
    InputError
        With `suite.dataset` or `suite.photos` and no `samples`, or more cases than `max_cases`.
    """
    m = suite.metrics
    if suite.dataset is not None or suite.photos is not None:
        if samples is None:
            raise InputError(f"suite {suite.name!r} scores existing samples: they are needed "
                             "(eval.suite.dataset_samples)")
        scene_name = (Path(suite.dataset).name if suite.dataset is not None else
                      "twins" if suite.photos.twin_scene else "photos")
        cells = [(s.tooth, s.view, 0, i, {"sample": s.id}) for i, s in enumerate(samples)]
    else:
        scene_name = Path(suite.scene).stem
        cells = [(tooth, view, seed, individual, {}) for tooth, view, seed, individual in itertools.product(
            suite.teeth, suite.views, suite.seeds, suite.individual_indices)]
    cases = []
    for tooth, view, seed, individual, extra in cells:
        for method in suite.methods:
            for options in _expand({**suite.ablations, **method.options}):
                named = _identified(options, tooth)
                params = {"scene": scene_name, "tooth": tooth, "view": view, "seed": seed,
                          "individual": individual, **extra, "method": method.name, "ablation": _label(named),
                          **{f"opt_{k}": (json.dumps(v) if isinstance(v, list) else v)
                             for k, v in named.items()},
                          "align": m.align, "n_samples": m.n_samples, "tau_mm": m.tau_mm,
                          "roi_percentile": m.roi_percentile}
                digest = hashlib.sha1(json.dumps(params, sort_keys=True).encode()).hexdigest()[:16]
                cases.append(Case(digest, params, method, options))
    if len(cases) > suite.max_cases:
        raise InputError(f"suite {suite.name!r}: {len(cases)} cases, more than max_cases = "
                         f"{suite.max_cases}; shrink the grid, or raise max_cases if you mean it")
    return cases
