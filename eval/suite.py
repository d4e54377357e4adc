"""Suites: a grid of teeth x seeds x individuals x views x methods x ablation switches, run and scored.

A suite file (TOML, `SuiteConfig`; examples in scenes/suites/)::

    name = "smoke"
    scene = "test_small"        # built-in scene name, or a scene file (relative to this file)
    spp = 8                     # optional: override the scene's render.spp
    scale = 0.25                # optional: override render.scale (1.0 = 1280x720)
    teeth = [26]                # FDI numbers (override tooth.fdi)
    views = [1]                 # paper views (override camera.view)
    seeds = [0]                 # dataset seeds
    individuals = 2             # samples per dataset (individual i = sample i); or a list [0, 3]
    max_cases = 100000          # optional: a larger grid is refused (a guard against typos)
    data_dir = "datasets"       # optional: where datasets live (relative to this file); default RUN/datasets
    # dataset = "real0"         # instead of rendering: score an existing dataset's samples of `teeth`
    #                           # (scene, spp, scale, views, seeds, individuals, data_dir, scene_overrides
    #                           # then do not apply; '{shared}' = the shared data folder)

    # [photos]                  # instead of rendering: import real photographs (synth.photos) into
    # folder = "{shared}/data/sjtu-teeth/photos/patient0"   # DATA_DIR/photos-<hash>, then score them
    # crowns = "{shared}/data/sjtu-teeth/crowns/patient0"
    # photos = [0, 1]           # photo_<i>.png, boundary_<i>.png; fit = "..." (default: the one .h5)
    # min_iou = 0.5             # refine = true: the fit's camera refined to the crowns' outlines
    # twin_scene = "default"    # score the photos' digital twins (synth.twins) rendered with this scene

    [scene_overrides]           # optional: scene fields by dotted path, for every dataset
    "tooth.source" = "ios:{shared}/data/sjtu-teeth/crowns/patient0?frame=arch"

    [metrics]                   # eval.evaluation options
    align = true                # false: score in the calibrated camera's frame (scale errors count)
    n_samples = 20000
    tau_mm = 0.5
    roi_percentile = 70.0
    seed = 0

    [ablations]                 # switches given to EVERY method; a list expands into one case per value
    # segmenter = ["oracle", "classical"]

    [[methods]]                 # a registered method ...
    name = "proposed"
    [methods.options]           # ... with its own switches (lists expand too)
    # no_gating = [false, true]

    [[methods]]                 # ... or an external command (placeholders: recon.methods.PLACEHOLDERS)
    name = "mine"
    command = "{python} my_method.py {image} {camera} {out}"
    timeout_s = 120
    oracle_files = []           # ground-truth files the program may read (an explicit oracle)

A list always expands (every combination is a case); to pass a list as ONE value, nest it: [[1, 2]].

Datasets: one per (tooth, view, seed), with max(individuals) + 1 samples, rendered by
`synth.generation.generate` into DATA_DIR/<scene>-t<tooth>-v<view>-s<seed>-<hash of the resolved
scene>, and reused when its manifest already holds every sample needed and its dataset.json records
the same scene, seed and spp (otherwise it is completed with resume).

With `dataset` or `[photos]` the cases are that dataset's samples of `teeth` (in manifest order;
'view' is the manifest's view, for photos the photo index; 'sample' names the sample folder).

Each case: the method sees a staging folder with only image.png, camera.json and mask.png (plus its
`oracle_files`; a method with ``sibling_views = True`` also gets the same three files of the same
sample in each other view of the suite, in ``views/<view>/``: `recon.method_registry`), writes
RUN/cases/<case>/pred.ply in the CAMERA frame (mm), and optionally pred.sigma.npy, one standard
deviation (mm) per PLY vertex (`eval.calibration`); the prediction is mapped into the ground truth's
tooth frame with inv(T_cam_world) from camera.json and scored by `eval.evaluation.evaluate` against
tooth.ply, with its sigma when there is one. (With `align = true` the similarity ICP would hide a
wrong frame; with `align = false` this mapping is what is scored.)

Outputs in RUN: cases.jsonl (one JSON line per finished case, appended atomically: the resume log),
results.csv and results.parquet (one row per case of the current grid, rewritten from the log),
summary.json (per method x ablation, `eval.suite_results.summarize`), report.html (`eval.report`),
suite.json (the resolved suite). Columns: the parameters (scene, tooth, view, seed, individual,
method, ablation, opt_<switch>..., align, n_samples, tau_mm, roi_percentile), status ('ok' |
'error'), error, the metrics (dsc_at flattened to dsc_at_0.3 ...; after the LOCAL alignment from the
prediction's own pose), the pose and registration columns (`eval.suite_results.POSE_COLUMNS`:
pose_rotation_deg, pose_translation_mm, pose_scale, flip_deg, pose_flip, tre_centroid_mm,
tre_cusps_mm, tre_max_mm, axis_error_deg, and the five metrics as placed, placed_*, and for the shape
alone, shape_*; `eval.evaluation`), when some case of the run wrote a sigma file the uncertainty
columns (`eval.suite_results.UNCERTAINTY_COLUMNS`: sigma_within_1, sigma_within_2, sigma_error_corr,
sigma_mean_mm, sigma_n; NaN for a case without one), the local alignment (scale, rotation_deg,
translation_*_mm), timings (*_s) and the pred/sample_dir paths, so `eval.compare` pairs cases by the
parameters alone.

With ``scheduler="tcp://HOST:PORT"`` (``toothbench suite --scheduler``) the datasets render and the
cases run on the workers of a dask.distributed cluster, which must share the file system with this
process at the same paths (checked before a case runs); this process alone writes the datasets,
cases.jsonl and the outputs, as a local run does, and an interrupted run resumes with ``--resume``
(`eval.suite_cluster`).

This module runs a suite (datasets, cases, outputs); the suite file's model and its grid are in
`eval.suite_config`, the case log, results table and summary in `eval.suite_results`, reading a
prediction and mapping it out of the camera frame in `eval.prediction`.
"""

from __future__ import annotations

import contextlib
import hashlib
import itertools
import json
import multiprocessing
import os
import platform
import shutil
import subprocess
import time
from collections.abc import Callable, Iterable
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass, field
from importlib import metadata
from pathlib import Path
from typing import Any

import pandas as pd
import trimesh

from eval.calibration import load_sigma, sigma_path
from eval.evaluation import evaluate
from eval.prediction import prediction_in_world
from eval.report import write_report
from eval.suite_cluster import CaseTasks, check_workers_share, require_visible
from eval.suite_config import (
    Case,
    DatasetSample,
    MethodEntry,
    MetricOptions,
    PhotoSource,
    SuiteConfig,
    expand_cases,
    set_scene_field,
)
from eval.suite_results import append_case, pose_columns, read_cases, results_table, summarize
from recon.method_registry import CONTRACT_FILES, SIBLINGS_DIR, MethodError, SampleInputs, wants_sibling_views
from recon.methods import CommandMethod, get_method
from synth import __version__
from synth.core.dataset import SampleFile, decode, read_manifest
from synth.core.errors import InputError
from synth.core.io import atomic_path, atomic_write
from synth.core.meshio import load_mesh
from synth.core.paths import confined, is_dir, is_file, shared_root
from synth.core.progress import logger, progress_bar
from synth.generation import connect_scheduler, generate, render_variant
from synth.photos import import_photos, photo_files
from synth.scene import check_scene_files
from synth.scene_config import SCENES_DIR, SceneConfig, load_scene, scene_from_dict
from synth.twins import render_twins

__all__ = ["SuiteResult", "check_suite", "plan_datasets", "prepare_datasets", "dataset_samples",
           "photo_inputs", "photo_dataset", "twin_dataset", "run_suite", "run_versions",
           "machine_description"]

_LOG = logger(__name__)


# -- datasets -------------------------------------------------------------------------------------

def _suite_scene(spec: str, base: Path, *, what: str = "suite scene") -> tuple[SceneConfig, str]:
    """A scene a suite names (a file relative to the suite's folder, or a built-in name) and how to
    record it (the file's path, or the name)."""
    path = Path(spec) if Path(spec).is_absolute() else base / spec
    if not is_file(path) and not is_file(SCENES_DIR / f"{spec}.toml"):
        shown = spec if len(spec) <= 80 else spec[:77] + "..."
        raise InputError(f"{what} {shown!r}: neither a file (looked at {str(path)[:200]!r}) nor a "
                         "built-in scene")
    return (load_scene(path), str(path)) if is_file(path) else (load_scene(spec), spec)


def _scene_for(suite: SuiteConfig, base: Path, tooth: int, view: int):
    spec = suite.scene
    config, _ = _suite_scene(spec, base)
    data = config.model_dump(mode="json")
    data["tooth"]["fdi"] = tooth
    data["camera"]["view"] = view
    if suite.spp is not None:
        data["render"]["spp"] = suite.spp
    if suite.scale is not None:
        data["render"]["scale"] = suite.scale
    for key, value in suite.scene_overrides.items():
        set_scene_field(data, key, value, what="suite scene_overrides")
    return scene_from_dict(data, source=f"suite scene {spec} (tooth {tooth}, view {view})", base=base)


def plan_datasets(suite: SuiteConfig, data_dir: Path, *, base: Path) -> dict[tuple[int, int, int], tuple]:
    """The scene and folder of every (tooth, view, seed) dataset of the suite, checked (scene
    fields, the files the scene names) but not rendered.

    Returns
    -------
    dict of (tooth, view, seed) to (SceneConfig, Path)
        The folder is DATA_DIR/<scene name>-t<tooth>-v<view>-s<seed>-<hash of the resolved scene>,
        confined to DATA_DIR.

    Raises
    ------
    InputError
        From the scene (a bad field, a missing or bad mesh or teeth source).
    """
    plan = {}
    for tooth, view, seed in itertools.product(suite.teeth, suite.views, suite.seeds):
        config = _scene_for(suite, base, tooth, view)
        check_scene_files(config)
        scene_json = config.model_dump(mode="json")
        digest = hashlib.sha1(json.dumps(scene_json, sort_keys=True).encode()).hexdigest()[:8]
        name = f"{config.name}-t{tooth}-v{view}-s{seed}-{digest}"
        plan[(tooth, view, seed)] = (config, confined(data_dir, name, what="dataset folder"))
    return plan


def _dataset_complete(suite: SuiteConfig, config: SceneConfig, root: Path, seed: int) -> bool:
    """Whether `root` holds every sample the suite needs, made with `config`, `seed` and its spp."""
    info_path = root / "dataset.json"
    if not info_path.exists():
        return False
    info = decode(info_path)
    if not isinstance(info, dict):
        raise InputError(f"{info_path} is not a dataset.json (a JSON object); the dataset "
                         "folder is damaged: remove it to render it again")
    done = {r["id"] for r in read_manifest(root)}
    same = info.get("scene") == config.model_dump(mode="json") and info.get("seed") == seed and \
        info.get("spp") == config.render.spp
    return same and all(f"{i:06d}" in done for i in suite.individual_indices)


def _render_dataset(suite: SuiteConfig, config: SceneConfig, root: Path, key: tuple[int, int, int], *,
                    workers: int = 1, scheduler=None, progress: bool = True,
                    after_sample: Callable[[], None] | None = None) -> None:
    """Generate or complete (resume) the dataset `key` = (tooth, view, seed) of the suite in `root`."""
    tooth, view, seed = key
    n = max(suite.individual_indices) + 1
    bar = _bar(n, f"render t{tooth} v{view} s{seed}", "sample") if progress else None

    def report(done: int, total: int) -> None:
        if bar is not None:
            bar.n = done
            bar.refresh()
        if after_sample is not None:
            after_sample()

    try:
        generate(config, root, n=n, seed=seed, workers=workers, scheduler=scheduler,
                 resume=(root / "dataset.json").exists(), scene_file=suite.scene, progress=report)
    finally:
        if bar is not None:
            bar.close()


def prepare_datasets(suite: SuiteConfig, data_dir: Path, *, base: Path, workers: int = 1,
                     progress: bool = True) -> dict[tuple[int, int, int], Path]:
    """Generate, complete or reuse the dataset of every (tooth, view, seed) of the suite.

    Returns
    -------
    dict of (tooth, view, seed) to Path
        The dataset folders.

    Raises
    ------
    InputError
        From the scene or the dataset writer (e.g. a folder holding a dataset of other settings).
    """
    folders = {}
    for key, (config, root) in plan_datasets(suite, data_dir, base=base).items():
        folders[key] = root
        if not _dataset_complete(suite, config, root, key[2]):
            _render_dataset(suite, config, root, key, workers=workers, progress=progress)
    return folders


def _user_path(text: str, base: Path) -> Path:
    path = Path(text.replace("{shared}", str(shared_root()))).expanduser()
    return path if path.is_absolute() else base / path


def photo_inputs(photos: PhotoSource, base: Path) -> tuple[Path, Path, list[tuple[int, Path, Path]]]:
    """(fit file, crowns folder, [(index, photo, boundary)]) of a suite's `[photos]`, paths resolved.

    Raises
    ------
    InputError
        If the folder, a photo, its boundary image or the fit is missing.
    """
    folder, crowns = _user_path(photos.folder, base), _user_path(photos.crowns, base)
    if not is_dir(folder):
        raise InputError(f"suite photos.folder {photos.folder!r}: {folder} is not a folder")
    if not is_dir(crowns):
        raise InputError(f"suite photos.crowns {photos.crowns!r}: {crowns} is not a folder")
    fit = None if photos.fit is None else _user_path(photos.fit, base)
    try:
        fit, items = photo_files(folder, photos.photos, fit=fit, fit_option="photos.fit")
    except InputError as error:
        raise InputError(f"suite photos: {error}") from None
    return fit, crowns, items


def photo_dataset(suite: SuiteConfig, data_dir: Path, *, base: Path, progress: bool = True) -> Path:
    """Import a suite's `[photos]` into DATA_DIR/photos-<hash> (`synth.photos.import_photos`), or
    reuse the folder when it already holds that import.

    Raises
    ------
    InputError
        From the import (a bad photo, fit or crown; no tooth of the suite matched).
    """
    fit, crowns, items = photo_inputs(suite.photos, base)
    key = {"photos": suite.photos.model_dump(mode="json"), "teeth": suite.teeth,
           "files": [[i, str(p), str(b)] for i, p, b in items], "fit": str(fit), "crowns": str(crowns)}
    digest = hashlib.sha1(json.dumps(key, sort_keys=True).encode()).hexdigest()[:8]
    root = confined(data_dir, f"photos-{digest}", what="dataset folder")
    if (root / "dataset.json").is_file():
        return root
    if progress:
        _LOG.info("importing photos %s into %s", suite.photos.photos, root)
    import_photos(items, fit, crowns, root, teeth=suite.teeth, min_iou=suite.photos.min_iou,
                  refine=suite.photos.refine)
    return root


def _twin_config(photos: PhotoSource, base: Path):
    return _suite_scene(photos.twin_scene, base, what="suite photos.twin_scene")


def twin_dataset(suite: SuiteConfig, photo_root: Path, data_dir: Path, *, base: Path,
                 progress: bool = True) -> Path:
    """Render (or complete, or reuse) the digital twins of a suite's imported photos
    (`synth.twins.render_twins`) into DATA_DIR/twins-<hash of the photos and the scene>.

    Raises
    ------
    InputError
        From the twin scene or the render.
    """
    config, scene_file = _twin_config(suite.photos, base)
    key = {"photos": photo_root.name, "scene": config.model_dump(mode="json"), "spp": suite.photos.twin_spp}
    digest = hashlib.sha1(json.dumps(key, sort_keys=True).encode()).hexdigest()[:8]
    root = confined(data_dir, f"twins-{photo_root.name.removeprefix('photos-')}-{digest}",
                    what="dataset folder")
    n = len(read_manifest(photo_root))
    if (root / "dataset.json").is_file() and len(read_manifest(root)) == n:
        return root
    bar = _bar(n, "render twins", "sample") if progress else None

    def report(done: int, total: int) -> None:
        if bar is not None:
            bar.n = done
            bar.refresh()

    try:
        render_twins(photo_root, config, root, spp=suite.photos.twin_spp, scene_file=scene_file,
                     resume=(root / "dataset.json").is_file(), progress=report)
    finally:
        if bar is not None:
            bar.close()
    return root


def dataset_samples(suite: SuiteConfig, base: Path,
                    root: Path | None = None) -> tuple[Path, list[DatasetSample]]:
    """The folder of a suite's existing dataset (`dataset`, or the `[photos]` import at `root`) and
    its samples of the suite's teeth, in manifest order.

    Raises
    ------
    InputError
        If the folder is not a dataset, its manifest is damaged, or it has no sample of the teeth.
    """
    if root is None:
        root = _user_path(suite.dataset, base)
    if not (root / "dataset.json").is_file():
        raise InputError(f"suite dataset {suite.dataset!r}: {root} is not a dataset (no dataset.json); "
                         "make one with 'toothbench generate' or 'toothbench photo import'")
    records = read_manifest(root)
    samples = [DatasetSample(r["id"], int(r["tooth"]), int(r.get("view", 0))) for r in records
               if isinstance(r.get("tooth"), int) and r["tooth"] in suite.teeth]
    if not samples:
        have = sorted({r.get("tooth") for r in records if isinstance(r.get("tooth"), int)})
        raise InputError(f"suite dataset {root} has no sample of the teeth {suite.teeth}; "
                         f"it has teeth {have}")
    return root, samples


def check_suite(suite: SuiteConfig, run: str | os.PathLike, *, base: str | os.PathLike = ".",
                data_dir: str | os.PathLike | None = None) -> tuple[dict, list[Case], Path]:
    """Everything about a suite that can be checked without rendering: its methods exist, every
    case's switches are known to its method, every dataset's scene and the files it names are good.
    Writes nothing.

    Returns
    -------
    (dict of method name to method, list of Case, Path)
        The methods, the cases, and the folder the datasets live in.

    Raises
    ------
    InputError
        Naming the method, switch, scene field or file that is wrong.
    """
    run, base = Path(run), Path(base)
    methods = {m.name: _method_for(m, base) for m in suite.methods}
    _check_sibling_views(suite, methods)
    if suite.dataset is not None:
        root, samples = dataset_samples(suite, base)
        cases = expand_cases(suite, samples)
        _check_case_options(suite, cases, methods)
        return methods, cases, root
    root = Path(data_dir) if data_dir is not None else (
        base / suite.data_dir if suite.data_dir is not None else run / "datasets")
    if suite.photos is not None:
        photo_inputs(suite.photos, base)  # the cases are known once the photos are imported
        if suite.photos.twin_scene:
            config, _ = _twin_config(suite.photos, base)
            if config.preset != "fast":
                raise InputError(f"suite photos.twin_scene {suite.photos.twin_scene!r}: twins render with "
                                 f"the 'fast' preset, the scene has {config.preset!r}")
        return methods, [], root
    cases = expand_cases(suite)
    _check_case_options(suite, cases, methods)
    root = Path(data_dir) if data_dir is not None else (
        base / suite.data_dir if suite.data_dir is not None else run / "datasets")
    plan_datasets(suite, root, base=base)
    return methods, cases, root


def _check_sibling_views(suite: SuiteConfig, methods: dict) -> None:
    """Refuse a method that reads the sample's other views (``sibling_views``) in a suite that has none:
    one view, or existing samples (`dataset`, `[photos]`) whose views are not paired."""
    wanting = sorted(name for name, method in methods.items() if wants_sibling_views(method))
    if not wanting:
        return
    if suite.dataset is not None or suite.photos is not None:
        source = "dataset" if suite.dataset is not None else "[photos]"
        raise InputError(f"suite {suite.name!r}: method {wanting[0]!r} reads the same sample in another view "
                         f"(sibling_views), but the suite scores the existing samples of its {source}, "
                         "which pairs no views; render the views instead (views = [1, 2], no dataset)")
    if len(set(suite.views)) < 2:
        raise InputError(f"suite {suite.name!r}: method {wanting[0]!r} reads the same sample in another view "
                         f"(sibling_views), but the suite has views = {suite.views}; set views = [1, 2]")


def _sample_of(case: Case, datasets: dict) -> Path:
    """The sample folder of `case`: in the suite's one `dataset`, or in its (tooth, view, seed) dataset."""
    folder = datasets["dataset"] if "dataset" in datasets else datasets[case.dataset_key]
    return folder / "samples" / case.sample_id


def _worker_siblings(suite: SuiteConfig, case: Case, datasets: dict) -> dict[int, str]:
    """`_sibling_samples` as a worker process takes them: absolute paths, as strings."""
    return {v: os.path.abspath(p) for v, p in _sibling_samples(suite, case, datasets).items()}


def _sibling_samples(suite: SuiteConfig, case: Case, datasets: dict) -> dict[int, Path]:
    """The same sample as `case` (tooth, seed, index) in each other view of the suite: view -> folder."""
    if "dataset" in datasets:
        return {}
    tooth, view, seed = case.dataset_key
    return {other: datasets[(tooth, other, seed)] / "samples" / case.sample_id
            for other in sorted(set(suite.views)) if other != view and (tooth, other, seed) in datasets}


def _check_case_options(suite: SuiteConfig, cases: list[Case], methods: dict) -> None:
    """Every case's switches, checked by its method (`check_options`, where it has one) before
    any work: a misspelt switch stops the suite instead of failing every case."""
    seen = set()
    for case in cases:
        method = methods[case.method.name]
        check = getattr(method, "check_options", None)
        key = (case.method.name, json.dumps(case.options, sort_keys=True), case.params["tooth"])
        if check is None or key in seen:
            continue
        seen.add(key)
        try:
            check(dict(case.options), tooth=int(case.params["tooth"]))
        except InputError as error:
            raise InputError(f"suite {suite.name!r}, method {case.method.name!r} (switches "
                             f"{case.params['ablation']}, tooth {case.params['tooth']}): {error}") from None


class _Created:
    """Undo a run folder this run created, if the run fails before finishing a case: only the
    names a run writes are removed, so anything else in the folder keeps it."""

    def __init__(self, run: Path):
        self.run = run
        self.existed = run.exists()

    def undo(self) -> None:
        if self.existed or not self.run.is_dir() or (self.run / "cases.jsonl").exists():
            return
        for name in ("suite.json", ".suite.json.tmp"):
            path = self.run / name
            if path.is_file() and not path.is_symlink():
                path.unlink()
        for name in ("datasets", "cases"):
            folder = self.run / name
            if folder.is_dir() and not folder.is_symlink():
                with contextlib.suppress(OSError):
                    folder.rmdir()  # only if empty: a dataset that holds samples is kept
        with contextlib.suppress(OSError):
            self.run.rmdir()


def _bar(total: int, desc: str, unit: str):
    return progress_bar(total=total, desc=desc, unit=unit)


# -- running a case -------------------------------------------------------------------------------

def _method_for(entry: MethodEntry, base: Path):
    if entry.command is not None:
        return CommandMethod(entry.name, entry.command, cwd=base, timeout_s=entry.timeout_s,
                             env=dict(entry.env), oracle_files=tuple(entry.oracle_files))
    method = get_method(entry.name)
    if entry.oracle_files:
        method.oracle_files = tuple(sorted(set(method.oracle_files) | set(entry.oracle_files)))
    return method


def _stage(sample: Path, folder: Path, names: Iterable[str], *, copy: bool = False,
           siblings: dict[int, Path] | None = None) -> None:
    """Hard-link (or, with `copy` or across file systems, copy) the named files of `sample` into a
    fresh `folder`. External programs get copies: one that wrote into its input through a hard link
    would change the dataset's own file.

    `siblings` (view -> sample folder: the same sample in the other views) get their contract files
    alone, never ground truth, in ``folder/views/<view>/`` (`recon.method_registry.SIBLINGS_DIR`).

    Raises
    ------
    InputError
        Naming the file or the sibling sample that is missing.
    """
    if folder.exists():
        shutil.rmtree(folder)
    folder.mkdir(parents=True)
    for name in names:
        source = sample / name
        if not source.exists():
            raise InputError(f"{source} is missing: the dataset is incomplete (run toothbench verify)")
        if copy:
            shutil.copy2(source, folder / name)
            continue
        try:
            os.link(source, folder / name)
        except OSError:
            shutil.copy2(source, folder / name)
    for view, other in sorted((siblings or {}).items()):
        if not other.is_dir():
            raise InputError(f"the view-{view} image of sample {sample.name} is missing: {other} does not "
                             "exist (render that view's dataset with the same scene, seed and individuals)")
        _stage(other, folder / SIBLINGS_DIR / str(int(view)), CONTRACT_FILES, copy=copy)


def _case_record(case: Case, sample: Path, run: Path) -> dict[str, Any]:
    """A case's record before it runs (status 'ok' until something fails)."""
    return {"case": case.id, "params": case.params, "sample_dir": _stored(sample, run),
            "status": "ok", "error": "", "metrics": {}, "alignment": {}, "timings": {}, "info": {}}


def _failed_record(case: Case, sample: Path, run: Path, error: str) -> dict[str, Any]:
    """The record of a case that could not run at all (its dask worker died, say)."""
    record = _case_record(case, sample, run)
    record.update(status="error", error=error, finished=time.strftime("%Y-%m-%dT%H:%M:%S%z"))
    return record


_GROUND_TRUTH: dict[tuple[str, int, int], trimesh.Trimesh] = {}


def _ground_truth(path: Path) -> trimesh.Trimesh:
    """The ground-truth mesh of a sample, loaded once for the cases that share it (a suite's
    methods and ablations run on each sample in turn): the same object then keeps its Open3D
    surface (`synth.core.surface.surface_of`) and trimesh's cached properties between them. Keyed by
    the file and its modification time and size; the last one is kept. `evaluate` reads the mesh
    and never changes it."""
    stat = path.stat()
    key = (str(path.resolve()), stat.st_mtime_ns, stat.st_size)
    mesh = _GROUND_TRUTH.get(key)
    if mesh is None:
        mesh = load_mesh(path, units="mm")
        _GROUND_TRUTH.clear()
        _GROUND_TRUTH[key] = mesh
    return mesh


def _run_case(case: Case, method, sample: Path, case_dir: Path, metrics: MetricOptions, *,
              run: Path, siblings: dict[int, Path] | None = None) -> dict:
    """Run one case; never raises for a failure of the method or the evaluation (status 'error').
    `siblings` (view -> sample folder) are staged for a method with ``sibling_views``."""
    record = _case_record(case, sample, run)
    t_start = time.perf_counter()
    stage = "stage inputs"
    try:
        inputs_dir = case_dir / "input"
        wants = wants_sibling_views(method)
        if wants and not siblings:
            raise InputError(f"method {case.method.name!r} reads the same sample in another view "
                             f"(sibling_views), but no other view of sample {sample} is known to the suite "
                             f"(view {case.params['view']} only)")
        _stage(sample, inputs_dir, (*CONTRACT_FILES, *method.oracle_files),
               copy=isinstance(method, CommandMethod), siblings=siblings if wants else None)
        pred_path = case_dir / "pred.ply"
        sigma_file = sigma_path(pred_path)
        for stale in (pred_path, sigma_file):  # a rerun's method must write its own
            if stale.exists():
                stale.unlink()
        stage = "method"
        t0 = time.perf_counter()
        result = method(SampleInputs.from_folder(inputs_dir, tooth=int(case.params["tooth"]),
                                                 view=int(case.params["view"])), pred_path,
                        options=dict(case.options))
        record["timings"]["method_s"] = time.perf_counter() - t0
        for key, value in (result.timings or {}).items():
            record["timings"][f"method_{key}_s"] = float(value)
        record["info"] = result.info or {}
        if not pred_path.is_file():
            raise InputError(f"the method returned without writing its prediction {pred_path}")
        record["pred"] = _stored(pred_path, run)
        stage = "evaluate"
        t0 = time.perf_counter()
        pred = prediction_in_world(pred_path, sample / SampleFile.CAMERA)
        gt = _ground_truth(sample / SampleFile.TOOTH)
        sigma = None
        if sigma_file.is_file():
            n_vertices = len(pred.vertices) if isinstance(pred, trimesh.Trimesh) else len(pred)
            sigma = load_sigma(sigma_file, n_vertices)
            record["sigma"] = _stored(sigma_file, run)
        ev = evaluate(pred, gt, align=metrics.align, n_samples=metrics.n_samples, seed=metrics.seed,
                      roi_percentile=metrics.roi_percentile, tau_mm=metrics.tau_mm, sigma=sigma)
        record["timings"]["evaluate_s"] = time.perf_counter() - t0
        out = ev.as_json()
        record["metrics"] = {k: out[k] for k in ("rmsd_mm", "assd_mm", "hd_mm", "cd_mm2", "dsc")}
        record["metrics"].update({f"dsc_at_{k}": v for k, v in out["dsc_at"].items()})
        record["metrics"].update(pose_columns(ev))
        if ev.uncertainty is not None:
            record["metrics"].update(ev.uncertainty.as_json())
        record["alignment"] = {"scale": out["scale"], "rotation_deg": out["rotation_deg"],
                               "translation_mm": out["translation_mm"],
                               "matrix": (out["alignment"] or {}).get("matrix")}
        record["info"].update({"roi": out["roi"], "pred_is_point_cloud": out["pred_is_point_cloud"]})
    except Exception as error:  # a method's failure or bug must not stop the suite: record it
        kind = "" if isinstance(error, (InputError, MethodError)) else f"{type(error).__name__}: "
        record["status"] = "error"
        record["error"] = f"{stage}: {kind}{error}"
    record["timings"]["total_s"] = time.perf_counter() - t_start
    record["finished"] = time.strftime("%Y-%m-%dT%H:%M:%S%z")
    return record


_WORKER_METHODS: dict[tuple[str, str], Any] = {}


def _worker_method(entry: MethodEntry, base: str):
    """The method of a suite entry in a worker process, built once (`_method_for`) and kept for
    the next case of that entry."""
    key = (entry.model_dump_json(), base)
    if key not in _WORKER_METHODS:
        if len(_WORKER_METHODS) >= 32:  # a long-lived worker that ran many suites
            _WORKER_METHODS.clear()
        _WORKER_METHODS[key] = _method_for(entry, Path(base))
    return _WORKER_METHODS[key]


def _dask_case(case: Case, base: str, sample: str, case_dir: str, metrics: MetricOptions, run: str,
               siblings: dict[int, str] | None = None) -> dict:
    """`_run_case` on a dask worker (`eval.suite_cluster`) or a local worker process
    (`_process_cases`): the method is rebuilt from the case's suite entry (`_method_for`) and kept
    in this process for the next case of that entry.

    Raises
    ------
    InputError
        If this worker cannot see the sample folder (`require_visible`).
    """
    require_visible(Path(sample))
    return _run_case(case, _worker_method(case.method, base), Path(sample), Path(case_dir), metrics,
                     run=Path(run), siblings={int(v): Path(p) for v, p in (siblings or {}).items()})


def _needed(suite: SuiteConfig, case: Case, sibling_methods: frozenset[str]) -> set:
    """The (tooth, view, seed) datasets a case reads: its own, and for a method of
    `sibling_methods` the same tooth and seed in every view of the suite."""
    keys = {case.dataset_key}
    if case.method.name in sibling_methods:
        tooth, _, seed = case.dataset_key
        keys |= {(tooth, view, seed) for view in suite.views}
    return keys


def _ready(suite: SuiteConfig, waiting: list[Case], complete: set,
           sibling_methods: frozenset[str]) -> tuple[list[Case], list[Case]]:
    """`waiting` split into the cases whose datasets are all `complete` (`_needed`) and the rest."""
    ready, rest = [], []
    for case in waiting:
        (ready if _needed(suite, case, sibling_methods) <= complete else rest).append(case)
    return ready, rest


def _cluster_cases(client, suite: SuiteConfig, todo: list[Case], datasets: dict, plan: dict | None, *,
                   run: Path, base: Path, finish: Callable[[dict], None], progress: bool,
                   sibling_methods: frozenset[str] = frozenset()) -> None:
    """Render the datasets of `plan` (None: they exist) through `client`, one after the other, and
    run the `todo` cases of each on the cluster once it is complete (a case of `sibling_methods` once
    its other views' datasets are complete too), the cases of one sample in one task (`_by_sample`,
    at most ceil(n / (2 threads)) per task, over the cluster's worker threads), so that its methods
    share the sample's alignment and fit on that worker (`recon.memo`); `finish` each record here."""
    run_abs, base_abs = Path(os.path.abspath(run)), Path(os.path.abspath(base))

    def sample_of(case: Case) -> Path:
        return Path(os.path.abspath(_sample_of(case, datasets)))

    tasks = CaseTasks(client, finish=finish,
                      failed=lambda case, error: _failed_record(case, sample_of(case), run, error))
    threads = max(1, sum(client.nthreads().values()))

    def submit(cases: Iterable[Case]) -> None:
        # a sample's cases go to one worker together (`_by_sample`), as in `_process_cases`
        cases = list(cases)
        for group in _by_sample([sample_of(c) for c in cases], threads):
            members = [cases[i] for i in group]
            jobs = [(c, str(base_abs), str(sample_of(c)), str(run_abs / "cases" / c.id), suite.metrics,
                     str(run_abs), _worker_siblings(suite, c, datasets) if c.method.name in sibling_methods
                     else {}) for c in members]
            tasks.submit_group(members, _dask_cases, jobs)

    try:
        if plan is None:
            submit(todo)
        else:
            complete: set = set()
            waiting = list(todo)
            for key, (config, root) in plan.items():
                if not _dataset_complete(suite, config, root, key[2]):
                    _render_dataset(suite, config, root, key, scheduler=client, progress=progress,
                                    after_sample=tasks.collect)
                complete.add(key)
                ready, waiting = _ready(suite, waiting, complete, sibling_methods)
                submit(ready)
                tasks.collect()
        tasks.collect(wait=True)
    finally:
        tasks.cancel()


def _warm_worker(entries: list[MethodEntry], base: str) -> None:
    """Build a worker process's methods (its imports, `_WORKER_METHODS`) before its first case,
    while this process renders the first sample."""
    for entry in entries:
        _worker_method(entry, base)


def _dask_cases(jobs: list[tuple]) -> list[dict]:
    """`_dask_case` for each argument tuple of `jobs`, in turn, in this process."""
    return [_dask_case(*job) for job in jobs]


def _by_sample(samples: list[Path], workers: int) -> list[list[int]]:
    """The indices of cases (given by their sample folders) in groups of one sample each, in the
    order the samples first appear, split so that no group holds more than ceil(n / (2 workers))
    cases: a worker process then runs the methods of one sample one after the other and aligns and
    fits the sample once (`recon.memo`), while every worker still gets work."""
    limit = max(1, -(-len(samples) // (2 * workers)))
    groups: dict[Path, list[int]] = {}
    for index, sample in enumerate(samples):
        groups.setdefault(sample, []).append(index)
    return [group[i:i + limit] for group in groups.values() for i in range(0, len(group), limit)]


def _process_cases(suite: SuiteConfig, todo: list[Case], datasets: dict, workers: int, *, run: Path,
                   base: Path, finish: Callable[[dict], None], plan: dict | None = None,
                   progress: bool = True, sibling_methods: frozenset[str] = frozenset()) -> None:
    """Run the `todo` cases in `workers` processes of this machine (each rebuilds a case's method
    from its suite entry once, as a dask worker does: `_dask_case`), the cases of one sample
    together (`_by_sample`), and `finish` each record here, in the order the groups end. Processes,
    not threads: most of a case is Python that holds the GIL. A worker process that dies fails the
    cases of its group, not the run.

    With a `plan` (`plan_datasets`), this process renders its datasets one after the other while
    the workers run the cases of those already complete (a case of `sibling_methods` once its
    datasets in every view are). Nightly suite on two cores, fresh: 87.6 s, against 99.6 s when
    each sample's cases started as soon as it was written (the renderer's threads and the cases
    then compete for longer) and about 127 s when each dataset was rendered in two processes
    before any case ran."""
    run_abs, base_abs = Path(os.path.abspath(run)), Path(os.path.abspath(base))
    samples = {case.id: Path(os.path.abspath(_sample_of(case, datasets))) for case in todo}
    context = multiprocessing.get_context("spawn")    # no fork of a process with Dr.Jit's threads
    with ProcessPoolExecutor(workers, mp_context=context) as pool:
        futures: dict = {}

        def submit(cases: list[Case]) -> None:
            for group in _by_sample([samples[c.id] for c in cases], workers):
                members = [cases[i] for i in group]
                jobs = [(c, str(base_abs), str(samples[c.id]), str(run_abs / "cases" / c.id), suite.metrics,
                         str(run_abs), _worker_siblings(suite, c, datasets)) for c in members]
                futures[pool.submit(_dask_cases, jobs)] = members

        def collect(wait: bool = False) -> None:
            done = list(as_completed(futures)) if wait else [f for f in futures if f.done()]
            for future in done:
                members = futures.pop(future)
                try:
                    records = future.result()
                except Exception as error:  # noqa: BLE001  (a dead worker process: its cases fail)
                    records = [_failed_record(c, samples[c.id], run,
                                              f"worker process: {type(error).__name__}: {error}")
                               for c in members]
                for record in records:
                    finish(record)

        try:
            if plan is None:
                submit(todo)
            else:
                entries = list({c.method.model_dump_json(): c.method for c in todo}.values())
                for _ in range(workers):
                    pool.submit(_warm_worker, entries, str(base_abs))
                complete: set = set()
                waiting = list(todo)

                for key, (config, root) in plan.items():
                    if not _dataset_complete(suite, config, root, key[2]):
                        _render_dataset(suite, config, root, key, progress=progress, after_sample=collect)
                    complete.add(key)
                    ready, waiting = _ready(suite, waiting, complete, sibling_methods)
                    submit(ready)
                    collect()
            collect(wait=True)
        except BaseException:
            for future in futures:
                future.cancel()
            raise


#: What a run folder holds (a folder with only these, e.g. datasets/ rendered beforehand, may be used).
_RUN_ENTRIES = frozenset({"datasets", "cases", "cases.jsonl", "suite.json", "results.csv", "results.parquet",
                          "summary.json", "report.html"})


def _stored(path: Path, run: Path) -> str:
    """A path as a case record keeps it: relative to the run folder when inside it (so the run can
    be moved or copied whole), absolute otherwise (datasets kept elsewhere stay found)."""
    real, root = path.resolve(), run.resolve()
    return os.path.relpath(real, root) if root in real.parents else str(real)


@dataclass
class SuiteResult:
    """What `run_suite` did.

    Attributes
    ----------
    run : Path
    table : pandas.DataFrame
        The results table (one row per case).
    summary : dict
        `summarize` of the table.
    n_cases, n_run, n_skipped : int
        Cases in the grid; run now; already finished (resume).
    seconds : float
    report : Path or None
    """

    run: Path
    table: pd.DataFrame
    summary: dict
    n_cases: int
    n_run: int
    n_skipped: int
    seconds: float
    report: Path | None = None
    datasets: dict = field(default_factory=dict)


def run_suite(suite: SuiteConfig, run: str | os.PathLike, *, base: str | os.PathLike = ".",
              resume: bool = False, workers: int = 1, scheduler: str | None = None,
              data_dir: str | os.PathLike | None = None,
              retry_errors: bool = False, report: bool = True, progress: bool = True,
              on_case: Callable[[dict], None] | None = None) -> SuiteResult:
    """Run every case of `suite` into the run folder `run`.

    Parameters
    ----------
    suite : SuiteConfig
    run : path
        Output folder (see the module docstring for what it holds).
    base : path
        Folder that relative paths of the suite (scene, data_dir, commands) are relative to: the
        suite file's folder.
    resume : bool
        Continue a run in `run`: cases in its cases.jsonl are not redone.
    workers : int
        Cases run at once (worker processes, each rebuilding a case's method from its suite entry)
        and render processes.
    scheduler : str, optional
        ``tcp://HOST:PORT`` of a dask.distributed scheduler: render the datasets and run the cases
        on its workers (`eval.suite_cluster`), which must share this machine's file system at the
        same paths; `workers` must then be 1.
    data_dir : path, optional
        Overrides the suite's `data_dir`.
    retry_errors : bool
        With `resume`, redo the cases that failed.
    report : bool
        Write report.html.
    on_case : callable(record), optional
        Called with each finished case record.

    Returns
    -------
    SuiteResult

    Raises
    ------
    InputError
        If `run` holds a run and `resume` is False, `workers` < 1, `workers` > 1 with `scheduler`,
        a method or scene is unknown, the scheduler cannot be reached, or a dask worker cannot see
        the run folder, the suite's folder or a sample (`eval.suite_cluster`).
    ImportError
        If `scheduler` is given and dask.distributed is not installed.
    """
    t_start = time.perf_counter()
    if workers < 1:
        raise InputError(f"--workers {workers}: expected at least 1")
    if scheduler is not None and workers != 1:
        raise InputError(f"--workers {workers} with --scheduler {scheduler}: the cluster's workers run "
                         "the cases; drop --workers (start more dask workers instead)")
    run, base = Path(run), Path(base)
    log = run / "cases.jsonl"
    if run.exists() and not run.is_dir():
        raise InputError(f"--out {run} is a file; give a folder for the run")
    if log.exists() and not resume:
        raise InputError(f"{run} already holds a suite run ({log}); pass --resume to continue it, "
                         "or choose another --out")
    foreign = [p.name for p in run.iterdir() if p.name not in _RUN_ENTRIES] if run.is_dir() else []
    if not log.exists() and not (run / "suite.json").exists() and foreign:
        raise InputError(f"--out {run} is not empty and holds no suite run; choose an empty or new "
                         "folder")
    # everything that can be checked without rendering is checked before anything is written
    methods, cases, root = check_suite(suite, run, base=base, data_dir=data_dir)
    client = connect_scheduler(scheduler) if scheduler is not None else None
    try:
        return _run_suite(suite, run, base, methods, cases, root, client=client, resume=resume,
                          workers=workers, retry_errors=retry_errors, report=report, progress=progress,
                          on_case=on_case, t_start=t_start)
    finally:
        if client is not None:
            client.close()


def _run_suite(suite: SuiteConfig, run: Path, base: Path, methods: dict, cases: list[Case], root: Path, *,
               client, resume: bool, workers: int, retry_errors: bool, report: bool, progress: bool,
               on_case: Callable[[dict], None] | None, t_start: float) -> SuiteResult:
    """`run_suite` after its checks: datasets, cases, outputs (`client`: on a cluster)."""
    log = run / "cases.jsonl"
    plan = None
    created = _Created(run)
    try:
        run.mkdir(parents=True, exist_ok=True)
        resolved = {**suite.model_dump(mode="json"), "produced_by": run_versions()}
        atomic_write(run / "suite.json", json.dumps(resolved, indent=1).encode())
        if client is not None:
            check_workers_share(client, Path(os.path.abspath(run)), Path(os.path.abspath(base)),
                                progress=progress)
        if suite.photos is not None:
            photo_root = photo_dataset(suite, root, base=base, progress=progress)
            if suite.photos.twin_scene:
                photo_root = twin_dataset(suite, photo_root, root, base=base, progress=progress)
            _, samples = dataset_samples(suite, base, photo_root)
            cases = expand_cases(suite, samples)
            _check_case_options(suite, cases, methods)
            datasets = {"dataset": photo_root}
        elif suite.dataset is not None:
            datasets = {"dataset": root}
        elif client is None and workers == 1:
            datasets = prepare_datasets(suite, root, base=base, workers=workers, progress=progress)
        else:  # rendered here or on the cluster, each one's cases started as soon as it is complete
            plan = plan_datasets(suite, root, base=base)
            datasets = {key: folder for key, (_, folder) in plan.items()}
    except BaseException:
        created.undo()
        raise

    finished = read_cases(run, repair=True)
    if retry_errors:
        finished = {k: v for k, v in finished.items() if v["status"] == "ok"}
    todo = [c for c in cases if c.id not in finished]
    bar = _bar(len(cases), f"suite {suite.name}", "case") if progress else None
    if bar is not None:
        bar.update(len(cases) - len(todo))

    def job(case: Case) -> dict:
        return _run_case(case, methods[case.method.name], _sample_of(case, datasets), run / "cases" / case.id,
                         suite.metrics, run=run, siblings=_sibling_samples(suite, case, datasets))

    def finish(record: dict) -> None:
        append_case(log, record)
        finished[record["case"]] = record
        if bar is not None:
            bar.update(1)
            if record["status"] != "ok":
                bar.write(f"case {record['case']} ({record['params']['method']}): {record['error'][:200]}")
        if on_case:
            on_case(record)

    try:
        if client is not None:
            _cluster_cases(client, suite, todo, datasets, plan, run=run, base=base, finish=finish,
                           progress=progress,
                           sibling_methods=frozenset(n for n, m in methods.items() if wants_sibling_views(m)))
        elif workers == 1:
            for case in todo:
                finish(job(case))
        else:
            _process_cases(suite, todo, datasets, workers, run=run, base=base, finish=finish, plan=plan,
                           progress=progress,
                           sibling_methods=frozenset(n for n, m in methods.items() if wants_sibling_views(m)))
    finally:
        if bar is not None:
            bar.close()

    records = [finished[c.id] for c in cases if c.id in finished]
    table = results_table(records, run)
    with atomic_path(run / "results.csv") as tmp:
        table.to_csv(tmp, index=False)
    with atomic_path(run / "results.parquet") as tmp:
        table.to_parquet(tmp, index=False)
    summary = summarize(table)
    summary.update({"suite": suite.name, "n_cases": len(cases), "produced_by": run_versions()})
    atomic_write(run / "summary.json", json.dumps(summary, indent=1, allow_nan=False).encode())
    result = SuiteResult(run, table, summary, len(cases), len(todo), len(cases) - len(todo),
                         0.0, datasets=datasets)
    if report:
        result.report = write_report(run, table=table, summary=summary, title=f"suite {suite.name}")
    result.seconds = time.perf_counter() - t_start
    return result


#: CPU features that change what the JIT-compiled renderer and NumPy's SIMD loops round differently.
_ISA_FLAGS = ("sse4_2", "avx", "avx2", "fma", "avx512f", "avx512bw", "avx512vl", "avx512_vnni", "neon",
              "asimd")


def machine_description() -> str:
    """The CPU model and its vector-instruction flags (`_ISA_FLAGS`), e.g. 'AMD EPYC [avx avx2 fma
    sse4_2]': on another CPU the same code may round differently (README, "Nightly regression")."""
    model, flags = platform.processor() or platform.machine(), set()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            name, _, value = line.partition(":")
            name = name.strip().lower()
            if name in ("model name", "cpu model") and value.strip():
                model = value.strip()
            elif name in ("flags", "features"):
                flags |= set(value.split())
    except OSError:
        pass
    return f"{model} [{' '.join(sorted(f for f in _ISA_FLAGS if f in flags))}]"


def run_versions() -> dict[str, Any]:
    """What produced a run: toothbench's version and git commit (when run from a checkout), and
    the versions of Python, Mitsuba and Dr.Jit and the Mitsuba variant this machine renders with."""
    out: dict[str, Any] = {"toothbench": __version__, "python": platform.python_version()}
    for name in ("mitsuba", "drjit", "numpy", "open3d", "trimesh"):
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            out[name] = None
    try:
        out["variant"] = render_variant()
    except Exception:  # noqa: BLE001 - a version report never fails a run
        out["variant"] = None
    out["machine"] = machine_description()
    try:
        done = subprocess.run(["git", "rev-parse", "HEAD"], cwd=Path(__file__).resolve().parent,
                              capture_output=True, text=True, timeout=10)
        out["commit"] = done.stdout.strip() if done.returncode == 0 else None
        if out["commit"]:
            dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"],
                                   cwd=Path(__file__).resolve().parent, capture_output=True, text=True,
                                   timeout=10)
            out["commit_dirty"] = bool(dirty.stdout.strip())
    except (OSError, subprocess.SubprocessError):
        out["commit"] = None
    return out
