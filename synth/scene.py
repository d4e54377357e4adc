"""Scene sampling: one resolved scene per sample (parameters and geometry) from a scene description.
The description (the TOML schema, its distributions, reading a file) is `synth.scene_config`. This
module does not know Mitsuba; `synth.render` does.

A scene file holds every tunable number. A number may be a constant or a distribution::

    roughness = 0.3                               # constant
    roughness = {uniform = [0.2, 0.4]}            # U(a, b)
    roughness = {normal = [0.3, 0.05], clip = [0.1, 0.5]}   # N(mu, sigma), clipped
    view = {choice = [1, 2]}                      # one of the listed values, equally likely

Sample `i` of a scene with seed `S` draws from ``np.random.default_rng([S, i])`` (NumPy's SeedSequence
of the pair), walking the schema in its field order, and every drawn value is written to scene.json.
So a sample depends only on the scene file, `S` and `i`: never on the worker or the order of samples.

Schema (top level; see scenes/default.toml for every key with a comment):
``name, seed, preset, [render], [camera], [tooth], [neighbours], [gingiva], [light], [materials.NAME],
[sensor], [wetness]``.

Raises `synth.core.errors.InputError` naming the field path, the bad value and what is allowed.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import trimesh
from pydantic import BaseModel

from synth.core.camera import PAPER_STAGE_DEG, Camera, paper_view, random_view
from synth.core.errors import InputError
from synth.core.fdi import neighbours as fdi_neighbours
from synth.core.fdi import validate_fdi
from synth.core.meshio import load_mesh
from synth.scene_config import Choice, Normal, SceneConfig, Uniform, WetEnamel, draw
from synth.teeth.base import require_watertight
from synth.teeth.sources import source_from_spec
from synth.wet import WetSurface, wet_surface

__all__ = ["SampledScene", "sample_scene", "load_tooth_mesh", "check_scene_files", "gingiva_base",
           "procedural_gingiva", "shade_tooth", "dentin_core"]


# -- sampling -------------------------------------------------------------------------------------

def _resolve(value: Any, rng: np.random.Generator) -> Any:
    if isinstance(value, (Uniform, Normal, Choice)):
        return draw(value, rng)
    if isinstance(value, BaseModel):
        omitted = getattr(type(value), "omitted_at_default", {})
        return {name: _resolve(getattr(value, name), rng) for name in type(value).model_fields
                if not (name in omitted and getattr(value, name) == omitted[name])}
    if isinstance(value, dict):
        return {k: _resolve(v, rng) for k, v in value.items()}
    if isinstance(value, (tuple, list)):
        return [_resolve(v, rng) for v in value]
    if isinstance(value, Path):
        return str(value)
    return value


@dataclass
class SampledScene:
    """One resolved sample of a scene: every drawn parameter and the geometry they make.

    Attributes
    ----------
    index : int
        Sample index within the dataset.
    seed : list[int]
        The entropy ``[scene seed, index]`` of the sample's generator.
    params : dict
        Every parameter of the scene with distributions replaced by their draws (scene.json).
    camera : Camera
        The camera of this sample (scaled by render.scale).
    tooth : trimesh.Trimesh
        The target tooth, world frame (its local frame), mm.
    fdi : int
    tooth_colors : (n, 3) float32
        Linear vertex albedo of the tooth (enamel over dentin, fissure staining).
    neighbours : dict[int, trimesh.Trimesh]
    neighbour_colors : dict[int, (m, 3) float32]
    gingiva : trimesh.Trimesh or None
    surface : WetSurface or None
        The rendered surface of the target tooth when `[wetness]` adds a film or droplets
        (`synth.wet`); None: the rendered surface is `tooth`. `tooth` stays the enamel surface
        (tooth.ply), the geometry passes see the rendered one.
    dentin_cores : dict[int, (trimesh.Trimesh, (k, 3) float32)]
        Preset 'sss': the opaque dentin inside each enamel surface and its vertex albedo, by FDI
        number (the target's rendered surface and its enamel neighbours; `dentin_core`).
    gingiva_base : trimesh.Trimesh or None
        Preset 'sss' with a translucent gingiva: the walls and bottom that close `gingiva` into a
        slab (`gingiva_base`).
    """

    index: int
    seed: list[int]
    params: dict[str, Any]
    camera: Camera
    tooth: trimesh.Trimesh
    fdi: int
    tooth_colors: np.ndarray
    neighbours: dict[int, trimesh.Trimesh] = field(default_factory=dict)
    neighbour_colors: dict[int, np.ndarray] = field(default_factory=dict)
    gingiva: trimesh.Trimesh | None = None
    surface: WetSurface | None = None
    dentin_cores: dict[int, tuple[trimesh.Trimesh, np.ndarray]] = field(default_factory=dict)
    gingiva_base: trimesh.Trimesh | None = None

    def rendered_tooth(self) -> tuple[trimesh.Trimesh, np.ndarray]:
        """The target tooth's rendered mesh and its (n, 3) float32 vertex albedo."""
        if self.surface is None:
            return self.tooth, self.tooth_colors
        return self.surface.mesh, self.surface.colors


def _vertex_concavity(mesh: trimesh.Trimesh) -> np.ndarray:
    """Per-vertex concavity, mm: the umbrella Laplacian along the vertex normal (> 0 in valleys)."""
    import scipy.sparse as sp

    edges = mesh.edges_unique
    n = len(mesh.vertices)
    A = sp.coo_matrix((np.ones(2 * len(edges)), (np.r_[edges[:, 0], edges[:, 1]],
                                                  np.r_[edges[:, 1], edges[:, 0]])), shape=(n, n)).tocsr()
    degree = np.asarray(A.sum(axis=1)).ravel()
    V = np.asarray(mesh.vertices)
    lap = (A @ V) / np.maximum(degree, 1)[:, None] - V
    # two smoothing rounds: the marching-cubes facets otherwise speckle the stain
    value = np.einsum("ij,ij->i", lap, mesh.vertex_normals)
    for _ in range(2):
        value = (A @ value + value) / (degree + 1)
    return value


def shade_tooth(mesh: trimesh.Trimesh, material: dict[str, Any]) -> np.ndarray:
    """Linear vertex albedo of a tooth: enamel tone over dentin tone, plus fissure staining.

    The dentin tone shows where enamel is thin, towards the cervical line: weight
    ``dentin_show * (1 - h)^2`` with h the vertex height from the crown's lowest to highest point.
    Fissure staining darkens concave vertices (umbrella-Laplacian concavity c, mm) with weight
    ``fissure_stain * smoothstep(0, fissure_width * 0.05, c)`` in the upper half of the crown.

    Parameters
    ----------
    mesh : trimesh.Trimesh
    material : dict
        Resolved `WetEnamel` parameters.

    Returns
    -------
    (n, 3) float32 in [0, 1]
    """
    z = np.asarray(mesh.vertices)[:, 2]
    h = (z - z.min()) / max(np.ptp(z), 1e-9)
    enamel, dentin = np.asarray(material["enamel_color"]), np.asarray(material["dentin_color"])
    w = material["dentin_show"] * (1 - h) ** 2
    color = enamel * (1 - w[:, None]) + dentin * w[:, None]
    if material["fissure_stain"] > 0:
        c = _vertex_concavity(mesh)
        edge = max(material["fissure_width"] * 0.05, 1e-6)
        t = np.clip(c / edge, 0, 1)
        s = material["fissure_stain"] * t * t * (3 - 2 * t) * (h > 0.5)
        color = color * (1 - s[:, None]) + np.asarray(material["fissure_color"]) * s[:, None]
    return np.clip(color, 0, 1).astype(np.float32)


def procedural_gingiva(teeth: list[trimesh.Trimesh], *, cover_mm: float, papilla_mm: float,
                       width_mm: float, drop_per_mm2: float, bumps_mm: float, grid_mm: float,
                       rng: np.random.Generator) -> trimesh.Trimesh:
    """A smooth gingival ridge (height field) around the cervical region of a row of teeth along Y.

    Its surface lies `cover_mm` above the lowest cervical point of the teeth at each tooth's middle
    and rises by `papilla_mm` between neighbouring teeth (the scalloped margin: interdental papillae),
    falls off buccally and lingually beyond `width_mm`/2 from the arch line as ``drop * d^2``, and
    carries a few random low-frequency bumps of amplitude `bumps_mm`.

    Parameters
    ----------
    teeth : list of trimesh.Trimesh
        The crowns in the world frame, ordered along Y.

    Returns
    -------
    trimesh.Trimesh
        Open height-field surface, normals up (+Z), mm.
    """
    bounds = np.array([t.bounds for t in teeth])
    y0, y1 = bounds[:, 0, 1].min() - 3.0, bounds[:, 1, 1].max() + 3.0
    x0, x1 = bounds[:, 0, 0].min() - 6.0, bounds[:, 1, 0].max() + 6.0
    z_cerv = bounds[:, 0, 2].min()
    nx, ny = int(math.ceil((x1 - x0) / grid_mm)) + 1, int(math.ceil((y1 - y0) / grid_mm)) + 1
    X, Y = np.meshgrid(np.linspace(x0, x1, nx), np.linspace(y0, y1, ny), indexing="xy")
    centres_y = np.sort((bounds[:, 0, 1] + bounds[:, 1, 1]) / 2)
    half = (bounds[:, 1, 1] - bounds[:, 0, 1]) / 2
    order = np.argsort((bounds[:, 0, 1] + bounds[:, 1, 1]) / 2)
    # interdental points: the contacts between consecutive teeth, plus the row's two ends
    contacts = [centres_y[0] - half[order[0]]] + [
        (bounds[order[i], 1, 1] + bounds[order[i + 1], 0, 1]) / 2 for i in range(len(teeth) - 1)
    ] + [centres_y[-1] + half[order[-1]]]
    Z = np.full_like(X, z_cerv + cover_mm)
    sigma = 1.2
    for c in contacts:
        Z += papilla_mm * np.exp(-((Y - c) ** 2) / (2 * sigma ** 2))
    x_mid = (bounds[:, 0, 0].min() + bounds[:, 1, 0].max()) / 2
    d = np.maximum(np.abs(X - x_mid) - width_mm / 2, 0)
    Z -= drop_per_mm2 * d ** 2
    for _ in range(4):
        kx, ky = rng.uniform(0.1, 0.5, size=2)
        phase = rng.uniform(0, 2 * math.pi)
        Z += bumps_mm / 2 * np.sin(kx * X + ky * Y + phase)
    vertices = np.c_[X.ravel(), Y.ravel(), Z.ravel()]
    idx = np.arange(nx * ny).reshape(ny, nx)
    a, b, c_, d_ = idx[:-1, :-1].ravel(), idx[:-1, 1:].ravel(), idx[1:, :-1].ravel(), idx[1:, 1:].ravel()
    faces = np.r_[np.c_[a, b, d_], np.c_[a, d_, c_]]
    return trimesh.Trimesh(vertices, faces, process=False)


def gingiva_base(surface: trimesh.Trimesh, *, depth_mm: float) -> trimesh.Trimesh:
    """The walls and flat bottom that close an open height-field surface into a slab.

    Each boundary edge of `surface` gets a vertical wall down to ``z_min - depth_mm``, and the
    bottom is a fan around the boundary's centroid (valid where the boundary is star-shaped about
    it in XY, as the rectangular grid of `procedural_gingiva` is). The wall and bottom triangles
    have their own vertices (flat normals); the ones on the surface's boundary are the surface's
    own positions, so `surface` plus this mesh is a closed, consistently wound surface (outward
    normals) once coincident vertices are merged.

    Parameters
    ----------
    surface : trimesh.Trimesh
        An open height field, normals up (+Z), with one boundary loop (a topological disc).
    depth_mm : float
        The bottom lies this far below the surface's lowest vertex.

    Returns
    -------
    trimesh.Trimesh
        (2 k + k) triangles for k boundary edges, mm.

    Raises
    ------
    InputError
        If the surface's boundary is not one closed loop.
    """
    faces = np.asarray(surface.faces)
    edges = faces[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2)
    key = np.sort(edges, axis=1)
    _, inverse, counts = np.unique(key, axis=0, return_inverse=True, return_counts=True)
    boundary = edges[counts[inverse.ravel()] == 1]  # directed as in their face: the face on the left
    nxt = dict(zip(boundary[:, 0].tolist(), boundary[:, 1].tolist()))
    if len(boundary) < 3 or len(nxt) != len(boundary):
        raise InputError(f"the gingiva surface has {len(boundary)} boundary edges that do not form "
                         "one loop; a translucent gingiva needs a height field with one outer boundary")
    loop = [int(boundary[0, 0])]
    while len(loop) <= len(boundary):
        loop.append(nxt[loop[-1]])
        if loop[-1] == loop[0]:
            break
    if loop[-1] != loop[0] or len(loop) - 1 != len(boundary):
        raise InputError(f"the gingiva surface's boundary is {len(boundary)} edges in more than one "
                         "loop (holes?); a translucent gingiva needs a height field with one outer "
                         "boundary")
    v = np.asarray(surface.vertices, dtype=np.float64)
    top = v[loop[:-1]]
    low = top.copy()
    low[:, 2] = v[:, 2].min() - float(depth_mm)
    centre = np.r_[top[:, :2].mean(0), low[0, 2]]
    a, b = top, np.roll(top, -1, axis=0)
    a2, b2 = low, np.roll(low, -1, axis=0)
    c = np.broadcast_to(centre, a.shape)
    tris = np.concatenate([np.stack([b, a, a2], 1), np.stack([b, a2, b2], 1), np.stack([c, b2, a2], 1)])
    return trimesh.Trimesh(tris.reshape(-1, 3), np.arange(3 * len(tris)).reshape(-1, 3), process=False)


def dentin_core(mesh: trimesh.Trimesh, colors: np.ndarray,
                material: dict[str, Any]) -> tuple[trimesh.Trimesh, np.ndarray]:
    """The dentin core of an enamel surface (preset 'sss'): its vertices moved
    `enamel_thickness_mm` inwards along the vertex normals (same faces), coloured with the surface
    tones times ``dentin_color / enamel_color`` (so the dentin tone and the fissure staining of
    `shade_tooth` show through the enamel).

    Parameters
    ----------
    mesh : trimesh.Trimesh
        The enamel surface, mm.
    colors : (n, 3) float
        Its linear vertex albedo.
    material : dict
        Resolved `WetEnamel` parameters.

    Returns
    -------
    (trimesh.Trimesh, (n, 3) float32)
        The core, mm, and its vertex albedo in [0, 1].
    """
    t = float(material["enamel_thickness_mm"])
    core = trimesh.Trimesh(np.asarray(mesh.vertices) - t * np.asarray(mesh.vertex_normals),
                           mesh.faces, process=False)
    ratio = np.asarray(material["dentin_color"]) / np.maximum(material["enamel_color"], 1e-3)
    return core, np.clip(np.asarray(colors) * ratio, 0, 1).astype(np.float32)


def load_tooth_mesh(path: str | Path, *, units: str = "auto") -> trimesh.Trimesh:
    """A scene's `tooth.mesh` file in mm, checked (`synth.core.meshio.load_mesh`: a mesh, finite,
    in millimetres unless `units` says otherwise).

    Raises
    ------
    InputError
        Naming the file (and the field tooth.mesh) and what was wrong with it.
    """
    try:
        return load_mesh(path, units=units)
    except InputError as error:
        raise InputError(f"tooth.mesh: {error}") from None


_SOURCES: dict[tuple[str, float], Any] = {}


def _source(spec: str, resolution_mm: float):
    key = (spec, resolution_mm)
    if key not in _SOURCES:
        source = source_from_spec(spec)
        if hasattr(source, "resolution_mm"):
            source.resolution_mm = resolution_mm
        _SOURCES[key] = source
    return _SOURCES[key]


def check_scene_files(config: SceneConfig) -> None:
    """Read what a scene names on disk (its tooth mesh, or its teeth source) before any output is
    created, so a bad file stops a run with its name and nothing written. The source is cached for
    `sample_scene`.

    Raises
    ------
    InputError
        From `load_tooth_mesh` or `synth.teeth.sources.source_from_spec`.
    """
    if config.tooth.mesh is not None:
        load_tooth_mesh(config.tooth.mesh, units=config.tooth.mesh_units)
    elif config.tooth.source:
        _source(config.tooth.source, config.tooth.resolution_mm)


def sample_scene(config: SceneConfig, index: int, *, with_geometry: bool = True) -> SampledScene:
    """Draw sample `index` of a scene: parameters from ``default_rng([config.seed, index])``, then
    the tooth, its neighbours, the gingiva and the camera pose, and with preset 'sss' the geometry
    its media need (`dentin_core`, `gingiva_base`).

    Raises
    ------
    InputError
        If the teeth source cannot make the tooth, or a 'jaw' neighbour/gingiva is asked of a source
        that has none.
    """
    if index < 0:
        raise InputError(f"sample index {index} should be 0 or more")
    rng = np.random.default_rng([config.seed, index])
    params = _resolve(config, rng)
    # integer seeds of the stochastic builders, drawn after the parameters (fixed order)
    seeds = {"tooth": int(rng.integers(2 ** 31)), "neighbours": int(rng.integers(2 ** 31)),
             "gingiva": int(rng.integers(2 ** 31)), "view": int(rng.integers(2 ** 31)),
             "sensor": int(rng.integers(2 ** 31)), "render": int(rng.integers(2 ** 31)),
             "wetness": int(rng.integers(2 ** 31))}
    params["seeds"] = seeds
    fdi = validate_fdi(params["tooth"]["fdi"], what="tooth.fdi")
    params["tooth"]["fdi"] = fdi

    cam = params["camera"]
    nominal = paper_view(int(cam["view"]), stage_deg=float(cam.get("stage_deg", PAPER_STAGE_DEG)))
    if cam["cone_deg"] > 0 or cam["roll_deg"] > 0 or cam["distance_jitter"] > 0:
        T = random_view(nominal, rng=np.random.default_rng(seeds["view"]), cone_deg=cam["cone_deg"],
                        roll_deg=cam["roll_deg"], distance_jitter=cam["distance_jitter"])
    else:
        T = nominal
    camera = config.camera_model(T)
    params["camera"]["T_cam_world"] = T.tolist()

    materials = params["materials"]
    if not with_geometry:
        empty = trimesh.Trimesh()
        return SampledScene(index, [config.seed, index], params, camera, empty, fdi,
                            np.zeros((0, 3), np.float32))

    tooth_cfg = params["tooth"]
    jaw_tooth = None
    if tooth_cfg["mesh"]:
        mesh = load_tooth_mesh(tooth_cfg["mesh"], units=tooth_cfg.get("mesh_units", "auto"))
        tooth_record: dict[str, Any] = {"mesh": tooth_cfg["mesh"]}
    else:
        source = _source(tooth_cfg["source"], tooth_cfg["resolution_mm"])
        tooth_seed = seeds["tooth"]
        if hasattr(source, "n_individuals"):
            # a finite source (files, a jaw scan): sample i shows individual i, cycling
            tooth_seed = index % max(source.n_individuals(fdi), 1)
        jaw_tooth = source.sample(fdi, tooth_seed)
        mesh = jaw_tooth.mesh
        tooth_record = {"source": tooth_cfg["source"], "seed": tooth_seed,
                        "params": jaw_tooth.params}
    params["tooth"]["generated"] = tooth_record
    if config.preset == "sss":
        require_watertight(mesh, what=f"the target tooth ({tooth_cfg['mesh'] or tooth_cfg['source']})",
                           why="the sss preset fills the enamel with a scattering medium, which needs "
                               "a closed surface")
    tooth_colors = shade_tooth(mesh, materials[tooth_cfg["material"]])

    out = SampledScene(index, [config.seed, index], params, camera, mesh, fdi, tooth_colors)
    surface = wet_surface(mesh, tooth_colors, params["wetness"],
                          rng=np.random.default_rng(seeds["wetness"]), seed=seeds["wetness"])
    if surface.mesh is not mesh:
        out.surface = surface
        params["wetness"]["generated"] = surface.record()
    nb = params["neighbours"]
    if nb["enabled"]:
        if nb["kind"] == "jaw":
            if jaw_tooth is None or not jaw_tooth.neighbours:
                raise InputError("neighbours.kind = 'jaw' needs a tooth from a jaw scan "
                                 "(tooth.source = 'ios:SCAN'); this tooth has no neighbours. Use "
                                 "kind = 'procedural'")
            out.neighbours = dict(jaw_tooth.neighbours)
        else:
            out.neighbours = _procedural_neighbours(mesh, fdi, nb, tooth_cfg, seeds["neighbours"])
        nb_material = materials[nb["material"]]
        if isinstance(config.materials[nb["material"]], WetEnamel):
            out.neighbour_colors = {k: shade_tooth(m, nb_material) for k, m in out.neighbours.items()}
        else:
            out.neighbour_colors = {k: np.tile(np.float32(nb_material["color"]), (len(m.vertices), 1))
                                    for k, m in out.neighbours.items()}
        params["neighbours"]["placed"] = {str(k): np.round(m.bounds, 4).tolist()
                                          for k, m in out.neighbours.items()}
    g = params["gingiva"]
    if g["enabled"]:
        if g["kind"] == "jaw":
            if jaw_tooth is None or jaw_tooth.gingiva is None:
                raise InputError("gingiva.kind = 'jaw' needs a tooth from a jaw scan with gingiva "
                                 "(tooth.source = 'ios:SCAN'); use kind = 'procedural'")
            out.gingiva = jaw_tooth.gingiva
        else:
            out.gingiva = procedural_gingiva(
                [mesh, *out.neighbours.values()], cover_mm=g["cover_mm"], papilla_mm=g["papilla_mm"],
                width_mm=g["width_mm"], drop_per_mm2=g["drop_per_mm2"], bumps_mm=g["bumps_mm"],
                grid_mm=g["grid_mm"], rng=np.random.default_rng(seeds["gingiva"]))
        if config.preset == "sss" and config.materials[g["material"]].translucent:
            out.gingiva_base = gingiva_base(out.gingiva, depth_mm=g["slab_depth_mm"])
    if config.preset == "sss":  # the enamel is a medium around an opaque dentin core
        out.dentin_cores[fdi] = dentin_core(*out.rendered_tooth(), materials[tooth_cfg["material"]])
        if isinstance(config.materials[nb["material"]], WetEnamel):
            for k, m in out.neighbours.items():
                out.dentin_cores[k] = dentin_core(m, out.neighbour_colors[k], materials[nb["material"]])
    return out


def _procedural_neighbours(target: trimesh.Trimesh, fdi: int, nb: dict, tooth_cfg: dict,
                           seed: int) -> dict[int, trimesh.Trimesh]:
    """The `neighbours(fdi)` teeth, mesial at +Y and distal at -Y, `gap_mm` from the target, their
    highest point `occlusal_offset_mm` from the target's and centred buccolingually (+ offset)."""
    spec = tooth_cfg["source"] if tooth_cfg["source"] and not tooth_cfg["source"].startswith("ios:") \
        else "procedural"
    source = _source(spec, nb["resolution_mm"])
    available = set(source.available())
    placed = {}
    lo, hi = target.bounds
    for k, other in enumerate(fdi_neighbours(fdi)):
        if other not in available:
            continue
        m = source.sample(other, seed + k).mesh.copy()
        mlo, mhi = m.bounds
        mesial = k == 0
        dy = (hi[1] + nb["gap_mm"] - mlo[1]) if mesial else (lo[1] - nb["gap_mm"] - mhi[1])
        dz = hi[2] + nb["occlusal_offset_mm"] - mhi[2]
        dx = (lo[0] + hi[0]) / 2 - (mlo[0] + mhi[0]) / 2 + nb["buccal_offset_mm"]
        m.apply_translation([dx, dy, dz])
        placed[other] = m
    return placed
