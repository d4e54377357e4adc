"""Digital twins of real samples: the real crown rendered through the real photo's camera.

A twin of a real sample (`synth.photos`) is a render of the same crown, seen by the same camera
(the photo's intrinsics and refined pose, no distortion, the photo's size), with a scene's
materials, light and sensor, and with the crown's real neighbours from the arch (the mesial and
distal teeth of the same quadrant that the crowns folder holds, placed as in the arch) and a
procedural gingiva around the three. So each real case has a synthetic case whose geometry and
view are the real ones and whose appearance is the renderer's: a method's score on the twin
against its score on the photo isolates what the renderer does not reproduce (materials, light,
saliva, the segmentation it makes easy or hard).

Each twin is a complete render sample (every file of the dataset layout, `camera.json` the
photo's) with the photo sample's id; its manifest line adds ``"twin_of"``.
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from synth.core.camera import Camera
from synth.core.dataset import DatasetWriter, SampleFile, decode, read_manifest, sha256_file
from synth.core.errors import InputError
from synth.generation import dataset_info, package_sample, render_variant
from synth.photos import crowns_in_local_frames
from synth.render import RenderWorker, release_memory
from synth.scene import SampledScene, procedural_gingiva, sample_scene, shade_tooth
from synth.scene_config import SceneConfig, scene_from_dict

__all__ = ["twin_neighbours", "twin_scene", "render_twins"]


def twin_neighbours(fdi: int, available: set[int]) -> list[int]:
    """The mesial and distal neighbours of tooth `fdi` in its quadrant that `available` holds."""
    quadrant, number = divmod(fdi, 10)
    return [quadrant * 10 + n for n in (number - 1, number + 1)
            if 1 <= n <= 8 and quadrant * 10 + n in available]


def _photo_config(config: SceneConfig, tooth_ply: Path, fdi: int) -> SceneConfig:
    data = config.model_dump(mode="json")
    data["tooth"]["fdi"] = fdi
    data["tooth"]["mesh"] = str(tooth_ply)
    data["tooth"]["mesh_units"] = "mm"
    data["tooth"]["source"] = "procedural"
    data["neighbours"]["enabled"] = False  # the real ones are placed below
    data["gingiva"]["enabled"] = False
    data["camera"].update({"cone_deg": 0.0, "roll_deg": 0.0, "distance_jitter": 0.0})
    return scene_from_dict(data, source=f"twin scene ({config.name})")


def twin_scene(config: SceneConfig, sample: str | os.PathLike, crowns: dict, *, index: int) -> SampledScene:
    """The scene of one twin: `config`'s draw `index` of materials, light and sensor, the sample's
    crown, camera and real neighbours, a procedural gingiva.

    Parameters
    ----------
    config : SceneConfig
        The scene whose materials, light, sensor and gingiva parameters are used (preset 'fast').
    sample : path
        A real sample folder (tooth.ply, camera.json, scene.json of `synth.photos`).
    crowns : dict
        `synth.photos.crowns_in_local_frames` of the patient's crowns.
    index : int
        Which draw of the scene's distributions.

    Raises
    ------
    InputError
        If the sample is not a real sample, or the preset is not 'fast'.
    """
    if config.preset != "fast":
        raise InputError(f"twins render with the 'fast' preset; scene {config.name!r} has {config.preset!r}")
    sample = Path(sample)
    info = decode(sample / SampleFile.SCENE)
    if not isinstance(info, dict) or info.get("kind") != "photo":
        raise InputError(f"{sample} is not a real sample (its scene.json has no kind = 'photo'); twins are "
                         "made of samples written by 'toothbench photo import'")
    camera = Camera.load(sample / SampleFile.CAMERA)
    fdi = int(info["tooth"])
    scene = sample_scene(_photo_config(config, sample / SampleFile.TOOTH, fdi), index)
    if scene.fdi != fdi:  # the labels, the mask and the manifest name the real tooth
        raise InputError(f"{sample}: the twin scene drew tooth {scene.fdi}, the sample is tooth {fdi}")
    scene.camera = camera
    scene.params["camera"]["T_cam_world"] = camera.T_cam_world.tolist()
    scene.params["camera"]["view"] = int(info["photo_index"])
    T_target = np.asarray(info["T_local_from_arch"], np.float64)
    params, materials = scene.params, scene.params["materials"]
    nb_material = materials[params["neighbours"]["material"]]
    for number in twin_neighbours(fdi, set(crowns)):
        mesh, T_nb = crowns[number]
        placed = mesh.copy().apply_transform(T_target @ np.linalg.inv(T_nb))
        scene.neighbours[number] = placed
        scene.neighbour_colors[number] = shade_tooth(placed, nb_material)
    params["neighbours"]["placed"] = {str(k): np.round(m.bounds, 4).tolist()
                                      for k, m in scene.neighbours.items()}
    g = params["gingiva"]
    scene.gingiva = procedural_gingiva(
        [scene.tooth, *scene.neighbours.values()], cover_mm=g["cover_mm"], papilla_mm=g["papilla_mm"],
        width_mm=g["width_mm"], drop_per_mm2=g["drop_per_mm2"], bumps_mm=g["bumps_mm"], grid_mm=g["grid_mm"],
        rng=np.random.default_rng(params["seeds"]["gingiva"]))
    params["twin_of"] = {"sample": sample.name, "photo": info.get("photo"), "tooth": fdi,
                         "neighbours": sorted(scene.neighbours)}
    return scene


def render_twins(photos: str | os.PathLike, config: SceneConfig, out: str | os.PathLike, *,
                 spp: int | None = None, scene_file: str = "", resume: bool = False,
                 progress: Callable[[int, int], None] | None = None) -> int:
    """Render the twin of every sample of a real dataset into the dataset `out`.

    Sample i of the real dataset (manifest order) uses draw i of `config`; ids are kept.

    Returns
    -------
    int
        Twins written now.

    Raises
    ------
    InputError
        If `photos` is not a dataset of real samples, or `out` holds another dataset.
    """
    photos = Path(photos)
    info_path = photos / "dataset.json"
    photo_info = decode(info_path) if info_path.is_file() else None
    if not isinstance(photo_info, dict) or photo_info.get("kind") != "photo":
        raise InputError(f"{photos} is not a dataset of real photographs "
                         "(no dataset.json with kind = 'photo'); "
                         "make one with 'toothbench photo import'")
    crowns_spec = str(photo_info.get("crowns", ""))
    crowns = crowns_in_local_frames(crowns_spec.removeprefix("ios:").split("?")[0])
    variant = render_variant()
    info = dataset_info(config, seed=config.seed, spp=spp, scene_file=scene_file, variant=variant)
    info.update({"kind": "twin", "twin_of": str(photos.resolve()),
                 "photos_manifest_sha256": sha256_file(photos / "manifest.jsonl")})
    writer = DatasetWriter(out, info, resume=resume)
    records = read_manifest(photos)
    todo = [(i, r) for i, r in enumerate(records) if r["id"] not in writer.done]
    writer.reserve(r["id"] for _, r in todo)
    worker = RenderWorker(config, spp=spp, variant=variant)
    written = 0
    try:
        for i, record in todo:
            release_memory()
            t0 = time.perf_counter()
            scene = twin_scene(config, photos / "samples" / record["id"], crowns, index=i)
            passes = worker.render(scene)
            _, files, line, _ = package_sample(scene, passes, i, time.perf_counter() - t0)
            line.update({"twin_of": record["id"], "kind": "twin"})
            writer.write_sample(record["id"], files, line)
            written += 1
            if progress:
                progress(len(records) - len(todo) + written, len(records))
    except BaseException:
        writer.abandon()
        raise
    return written
