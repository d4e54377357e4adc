"""Procedural crowns, stage 2: the crown as an implicit solid, meshed by marching cubes.

The solid, in the canonical crown frame of `anatomy` (x buccal, y mesial, z occlusal, z = 0 at the
buccal CEJ), is the intersection of three regions, each given by an approximately distance-like
function that is negative inside:

- *side wall*: a superellipse outline per height whose four half-widths (buccal, lingual, mesial,
  distal) follow a profile from the cervical diameters up to the height of contour and then converge
  towards the occlusal table; a shear makes the rhomboid of upper molars and a taper narrows the crown
  distally;
- *occlusal table*: z below a height field h(x, y) = soft maximum of rounded cusp cones and ridge
  crests (marginal, oblique, transverse), minus V-shaped fissures along the groove polylines and
  Gaussian pits at the fossae, clipped smoothly by the wear level;
- *cervical cap*: z above the cut at the gingival margin, which rises interproximally.

Side wall and occlusal table are blended by a smooth maximum (the rounded shoulder where the cusps
meet the buccal and lingual surfaces); the cap meets them with a sharp edge, like a cut crown. The
zero level set is meshed with `skimage.measure.marching_cubes` on a padded grid, so the mesh is closed
and free of self-intersections by construction.
"""

from __future__ import annotations

import numpy as np
import trimesh
from skimage import measure

from synth.core.errors import InputError
from synth.teeth.base import volume_and_centroid
from synth.teeth.procedural.anatomy import ANATOMY, TypeAnatomy

__all__ = ["CrownGeometry", "crown_geometry", "occlusal_height", "crown_mesh"]


class CrownGeometry:
    """Cusps, ridges, grooves and pits of one individual, resolved to millimetres.

    Attributes
    ----------
    params : dict
        The sampled parameters (see `anatomy.sample_params`).
    cusps : dict[str, tuple[float, float, float, float, float]]
        Present cusps: name -> (x_mm, y_mm, z_mm tip, tip_radius_mm, slope).
    ridges : list of (k, 3) float64
        Ridge crest polylines (x, y, z), mm.
    grooves : list of tuple[(k, 2) float64, float, tuple[bool, bool]]
        Fissure polylines (x, y), mm; their depth factor; whether each end is free (fades out).
    pits : (p, 2) float64
        Fossa pit centres, mm.
    z_top_mm : float
        The highest cusp tip before wear.
    """

    def __init__(self, params: dict, anatomy: TypeAnatomy) -> None:
        self.params = params
        self.anatomy = anatomy
        present = _present_cusps(params, anatomy)
        self.cusps = {}
        for name in present:
            c = params["cusps"][name]
            x, y = self.to_mm(c["u"], c["v"])
            self.cusps[name] = (x, y, c["height"] * params["crown_length_mm"], c["tip_radius_mm"],
                                c["slope"])
        self.z_top_mm = max(c[2] for c in self.cusps.values())
        variant = _variant(params, anatomy)
        landmarks = {}
        wall_ends: dict[str, tuple[float, float]] = {}
        for name, (weights, u_fix, v_fix) in anatomy.landmarks.items():
            if not all(k in present for k in weights):
                continue
            w = np.array(list(weights.values()), dtype=np.float64)
            uv = np.array([[params["cusps"][k]["u"], params["cusps"][k]["v"]] for k in weights])
            u, v = (w[:, None] * uv).sum(0) / w.sum()
            u = u if u_fix is None else u_fix
            v = v if v_fix is None else v_fix
            landmarks[name] = self.to_mm(u, v)
            if u_fix is not None and abs(u_fix) > 1.0:
                wall_ends[name] = (float(np.sign(u_fix)), landmarks[name][1])
        self.grooves = []
        counts: dict[str, int] = {}
        for names, depth, groove_variant in anatomy.grooves:
            if groove_variant and groove_variant != variant and not params.get(groove_variant, False):
                continue
            if not all(n in landmarks for n in names):
                continue
            for i, n in enumerate(names):
                counts[n] = counts.get(n, 0) + (2 if 0 < i < len(names) - 1 else 1)
            self.grooves.append((names, depth))
        wiggle_rng = np.random.default_rng(int(params["detail_seed"]))
        self.wall_grooves = [(*wall_ends[n], depth) for names, depth in self.grooves
                             for n in (names[0], names[-1]) if n in wall_ends]
        self.grooves = [
            (_wiggle(np.array([landmarks[n] for n in names]), params["groove_wiggle_mm"],
                     wiggle_rng),
             depth, (counts[names[0]] < 2, counts[names[-1]] < 2))
            for names, depth in self.grooves]
        self.pits = np.array([landmarks[n] for n, k in counts.items() if k >= 2]).reshape(-1, 2)
        self.ridges = []
        for points, kind, ridge_variant in anatomy.ridges:
            if ridge_variant and ridge_variant != variant:
                continue
            if not all(p in self.cusps for p in points if isinstance(p, str)):
                continue
            ends = [self.cusps[p][2] for p in points if isinstance(p, str)]
            drop = params["marginal_drop_mm"] if kind == "marginal" else params["oblique_drop_mm"]
            mid_z = min(ends) - drop
            if kind != "marginal" and all(isinstance(p, str) for p in points):
                a, b = self.cusps[points[0]], self.cusps[points[1]]
                points = (points[0], ((a[0] + b[0]) / 2, (a[1] + b[1]) / 2, None), points[1])
            crest = []
            for p in points:
                if isinstance(p, str):
                    x, y, z = self.cusps[p][:3]
                    crest.append((x, y, z - 0.35))
                elif len(p) == 3:
                    crest.append((p[0], p[1], mid_z))
                else:
                    crest.append((*self.to_mm(*p), mid_z))
            self.ridges.append(np.array(crest, dtype=np.float64))

    def to_mm(self, u: float, v: float) -> tuple[float, float]:
        """Normalised outline coordinates (u, v) -> canonical (x, y), mm."""
        p = self.params
        half_bl = 0.5 * p["buccolingual_mm"] * (1.0 + p["taper"] * v)
        x = u * half_bl
        y = v * 0.5 * p["mesiodistal_mm"] + p["shear"] * x
        return float(x), float(y)


def _wiggle(line: np.ndarray, amplitude_mm: float, rng: np.random.Generator) -> np.ndarray:
    """Subdivide a groove polyline and jitter its interior points sideways (grooves meander)."""
    out = [line[0]]
    for a, b in zip(line[:-1], line[1:]):
        d = b - a
        length = float(np.hypot(*d))
        normal = np.array([-d[1], d[0]]) / max(length, 1e-9)
        n_sub = max(2, int(np.ceil(length / 0.8)))
        for i in range(1, n_sub + 1):
            point = a + d * (i / n_sub)
            if i < n_sub:
                point = point + normal * amplitude_mm * rng.standard_normal()
            out.append(point)
    return np.array(out)


def _variant(params: dict, anatomy: TypeAnatomy) -> str:
    if not anatomy.variants:
        return ""
    return "three_cusp" if params.get("three_cusp", False) else "two_cusp"


def _present_cusps(params: dict, anatomy: TypeAnatomy) -> list[str]:
    names = list(anatomy.cusps)
    if anatomy.variants:
        names = list(anatomy.variants[_variant(params, anatomy)])
    return [n for n in names
            if n not in anatomy.optional_cusps or params.get(anatomy.optional_cusps[n], False)]


def crown_geometry(params: dict) -> CrownGeometry:
    """Resolve `params` (from `anatomy.sample_params`) to cusps, ridges, grooves and pits in mm.

    Raises
    ------
    InputError
        If `params['type']` is not a known tooth type.
    """
    if params.get("type") not in ANATOMY:
        raise InputError(f"crown parameter 'type' is {params.get('type')!r}; expected one of "
                         f"{sorted(ANATOMY)} (use anatomy.sample_params to make parameters)")
    return CrownGeometry(params, ANATOMY[params["type"]])


def _segments_distance(x: np.ndarray, y: np.ndarray, a: np.ndarray, b: np.ndarray):
    """Distance from points (x, y) to segment a-b and the segment parameter t in [0, 1]."""
    d = b - a
    length2 = max(float(d @ d), 1e-12)
    t = np.clip(((x - a[0]) * d[0] + (y - a[1]) * d[1]) / length2, 0.0, 1.0)
    return np.hypot(x - a[0] - t * d[0], y - a[1] - t * d[1]), t


def _smin(a: np.ndarray, b: np.ndarray | float, k: float) -> np.ndarray:
    """Polynomial smooth minimum (blend radius `k`)."""
    h = np.clip(0.5 + 0.5 * (b - a) / k, 0.0, 1.0)
    return b + (a - b) * h - k * h * (1.0 - h)


def occlusal_height(geometry: CrownGeometry, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """The occlusal height field h(x, y) of one individual, canonical frame.

    Parameters
    ----------
    geometry : CrownGeometry
        From `crown_geometry`.
    x, y : (...) float64
        Canonical coordinates, mm (broadcastable).

    Returns
    -------
    (...) float64
        Height of the occlusal surface above the buccal CEJ, mm. Meaningful inside the outline;
        outside it keeps falling and the side wall cuts it off.
    """
    p = geometry.params
    x, y = np.broadcast_arrays(np.asarray(x, np.float64), np.asarray(y, np.float64))
    terms = []
    elongation = p["cusp_elongation"]
    for cx, cy, cz, radius, slope in geometry.cusps.values():
        d = np.hypot(x - cx, (y - cy) / elongation)
        terms.append(cz - slope * (np.sqrt(d * d + radius * radius) - radius))
    ridge_radius, ridge_slope = 0.45, 1.0
    for crest in geometry.ridges:
        best = np.full(x.shape, -np.inf)
        for a, b in zip(crest[:-1], crest[1:]):
            d, t = _segments_distance(x, y, a[:2], b[:2])
            z = a[2] + t * (b[2] - a[2])
            best = np.maximum(best, z - ridge_slope * (np.sqrt(d * d + ridge_radius ** 2)
                                                       - ridge_radius))
        terms.append(best)
    stack = np.stack(terms)
    k = p["valley_softness_mm"]
    top = stack.max(axis=0)
    h = top + k * np.log(np.exp((stack - top) / k).sum(axis=0))
    half_width = 0.5 * p["fissure_width_mm"]
    valley_half = 0.5 * p["groove_valley_width_mm"]
    cut = np.zeros(x.shape)
    for line, depth, free_ends in geometry.grooves:
        n_seg = len(line) - 1
        for i, (a, b) in enumerate(zip(line[:-1], line[1:])):
            d, t = _segments_distance(x, y, a, b)
            fade = np.ones_like(t)
            if i == 0 and free_ends[0]:
                fade = np.minimum(fade, np.clip(t / 0.4, 0.0, 1.0))
            if i == n_seg - 1 and free_ends[1]:
                fade = np.minimum(fade, np.clip((1.0 - t) / 0.4, 0.0, 1.0))
            v_profile = np.clip(1.0 - d / half_width, 0.0, 1.0) ** 1.6
            valley = 0.5 + 0.5 * np.cos(np.pi * np.clip(d / valley_half, 0.0, 1.0))
            cut = np.maximum(cut, depth * fade * (p["fissure_depth_mm"] * v_profile
                                                  + p["groove_valley_depth_mm"] * valley))
    for px, py in geometry.pits:
        r2 = (x - px) ** 2 + (y - py) ** 2
        cut = np.maximum(cut, p["pit_depth_mm"] * np.exp(-r2 / (2 * 0.3 ** 2)))
    h = h - cut
    wear_k = 0.5
    return _smin(h, geometry.z_top_mm - p["wear_mm"] + 0.5 * wear_k, wear_k)


def _profile(s: np.ndarray, cervical: float, widest: float, s_contour: float,
             convergence: float) -> np.ndarray:
    """Half-width of one side over the relative height s (0 at the gingival cut, 1 at the tips).

    Rises from `cervical` with a sine ease-out to `widest` at the height of contour `s_contour`, then
    converges quadratically to `convergence * widest` at s = 1 (and on above it).
    """
    s_contour = float(np.clip(s_contour, 0.05, 0.95))
    below = cervical + (widest - cervical) * np.sin(0.5 * np.pi * np.clip(s / s_contour, 0.0, 1.0))
    r = np.maximum(s - s_contour, 0.0) / (1.0 - s_contour)
    above = widest - widest * (1.0 - convergence) * r * r
    return np.maximum(np.where(s <= s_contour, below, above), 0.05 * widest)


def crown_mesh(params: dict, *, resolution_mm: float = 0.08) -> trimesh.Trimesh:
    """Mesh one individual's crown in the canonical crown frame.

    Parameters
    ----------
    params : dict
        From `anatomy.sample_params` (possibly overridden).
    resolution_mm : float
        Voxel size of the marching-cubes grid, mm; vertex spacing is about this.

    Returns
    -------
    trimesh.Trimesh
        Closed, outward-oriented crown, canonical frame (x buccal, y mesial, z occlusal, z = 0 at the
        buccal CEJ; the mesh starts at the gingival cut), mm.

    Raises
    ------
    InputError
        If `resolution_mm` is outside [0.02, 0.5].
    """
    if not 0.02 <= resolution_mm <= 0.5:
        raise InputError(f"resolution_mm is {resolution_mm!r}; expected 0.02-0.5 mm (0.08 resolves "
                         "fissures at render resolution)")
    geometry = crown_geometry(params)
    p = params
    half_bl, half_md = 0.5 * p["buccolingual_mm"], 0.5 * p["mesiodistal_mm"]
    pad = 3 * resolution_mm + 0.2
    x_max = half_bl * (1.0 + abs(p["taper"])) + pad
    y_max = half_md + abs(p["shear"]) * x_max + pad
    z_lo = p["cut_mm"] - p["dome_mm"] - pad
    z_hi = geometry.z_top_mm + pad
    xs = np.arange(-x_max, x_max + resolution_mm, resolution_mm)
    ys = np.arange(-y_max, y_max + resolution_mm, resolution_mm)
    zs = np.arange(z_lo, z_hi + resolution_mm, resolution_mm)
    X, Y = np.meshgrid(xs, ys, indexing="ij")

    h = occlusal_height(geometry, X, Y)
    gx, gy = np.gradient(h, resolution_mm)
    top_norm = 1.0 / np.sqrt(1.0 + gx * gx + gy * gy)

    # Wall profiles over the exposed crown; at the cut the crown is between its cervical (CEJ)
    # diameter and its greatest one, since the cut lies above the CEJ.
    rel = (zs - p["cut_mm"]) / (geometry.z_top_mm - p["cut_mm"])
    cervical_bl = 0.5 * (0.5 * p["cervical_buccolingual_mm"] + half_bl)
    cervical_md = 0.5 * (0.5 * p["cervical_mesiodistal_mm"] + half_md)
    buccal = _profile(rel, cervical_bl, half_bl, p["hoc_buccal"], p["convergence_buccal"])
    lingual = _profile(rel, cervical_bl, half_bl, p["hoc_lingual"], p["convergence_lingual"])
    proximal = _profile(rel, cervical_md, half_md, p["hoc_proximal"], p["convergence_proximal"])
    # Developmental grooves that end on the buccal or lingual wall run on down it a little way.
    wall_dent = [np.zeros_like(X) for _ in range(2)]
    wall_ramp = np.clip((rel - 0.45) / 0.4, 0.0, 1.0)
    for side, y_end, depth in geometry.wall_grooves:
        dent = depth * p["wall_groove_depth_mm"] * np.exp(-((Y - y_end) / 0.6) ** 2)
        dent = np.where(X * side > 0, dent, 0.0)
        wall_dent[0] = np.maximum(wall_dent[0], dent)
    # Cusp of Carabelli: a lobe on the mesiopalatal wall below the MP tip, set off by a groove.
    lobe = np.zeros((len(zs),) + X.shape)
    if "C" in geometry.cusps:
        cx, cy, cz = geometry.cusps["C"][:3]
        rel_c = (cz - p["cut_mm"]) / (geometry.z_top_mm - p["cut_mm"])
        along = np.exp(-((Y - cy) / 1.1) ** 2)
        height = np.exp(-((rel - rel_c) / 0.2) ** 2)
        groove = np.exp(-((np.abs(Y - cy) - 1.3) / 0.3) ** 2)
        lobe = p["carabelli_size_mm"] * (height[:, None, None] * (along - 0.5 * groove)[None])
        lobe = lobe * (X < 0)[None]
    n = p["outline_n"]
    field = np.empty((len(xs), len(ys), len(zs)), dtype=np.float32)
    v_flat = (Y - p["shear"] * X) / half_md
    u_flat = X / half_bl
    cap = (p["cut_mm"] + p["cervical_curve_mm"] * np.clip(v_flat, -1.2, 1.2) ** 2
           - p["dome_mm"] * np.clip(1.0 - u_flat ** 2 - v_flat ** 2, 0.0, 1.0))
    side_sign = np.where(X >= 0.0, 1.0, 0.0)
    taper = 1.0 + p["taper"] * v_flat
    for k, z in enumerate(zs):
        v = (Y - p["shear"] * X) / proximal[k]
        side_half = (side_sign * buccal[k] + (1.0 - side_sign) * lingual[k]) * taper
        side_half = side_half - wall_ramp[k] * wall_dent[0] + lobe[k]
        u = X / side_half
        au, av = np.abs(u) ** n, np.abs(v) ** n
        rho = (au + av) ** (1.0 / n)
        scale = (au * side_half + av * proximal[k]) / np.maximum(au + av, 1e-12)
        f_side = (rho - 1.0) * scale
        f_top = (z - h) * top_norm
        f = -_smin(-f_side, -f_top, p["shoulder_mm"])
        field[:, :, k] = np.maximum(f, cap - z)
    # Exact zeros at grid nodes make marching cubes emit degenerate faces; nudge them off the level.
    field[field == 0.0] = 1e-6
    field[[0, -1], :, :] = field[:, [0, -1], :] = 1.0
    field[:, :, [0, -1]] = 1.0
    verts, faces, _, _ = measure.marching_cubes(field, level=0.0, spacing=(resolution_mm,) * 3,
                                                allow_degenerate=False)
    verts = verts + np.array([xs[0], ys[0], zs[0]])
    mesh = trimesh.Trimesh(verts.astype(np.float64), faces.astype(np.int64), process=False)
    if volume_and_centroid(mesh)[0] < 0:  # the sign alone, without trimesh's mass properties
        mesh.invert()
    return mesh
