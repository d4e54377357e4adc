"""Scene description, the file model: the TOML schema (pydantic), parameter distributions, and
reading a scene file. This module does not know Mitsuba; `synth.render` does.

The format (constants or distributions per number) and how a sample draws from it are described in
the module docstring of `synth.scene`, which samples scenes from this description.

Raises `synth.core.errors.InputError` naming the field path, the bad value and what is allowed.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Any, ClassVar, Literal, Union

import numpy as np
from pydantic import (AfterValidator, BaseModel, ConfigDict, Field, ValidationError, field_validator,
                      model_serializer, model_validator)

from synth.core.camera import OV9734_DIST, OV9734_K, OV9734_SIZE, PAPER_STAGE_DEG, Camera
from synth.core.errors import InputError, validation_message
from synth.core.fdi import validate_fdi
from synth.core.meshio import UNIT_SCALES
from synth.core.paths import SAFE_NAME_RULE, is_safe_name, read_toml

__all__ = [
    "Uniform", "Normal", "Choice", "draw", "SceneConfig", "RenderConfig", "CameraConfig", "ToothConfig",
    "NeighboursConfig", "GingivaConfig", "LightConfig", "WetEnamel", "Gingiva", "SensorConfig",
    "WetnessConfig", "SCENES_DIR", "builtin_scenes", "load_scene", "scene_from_dict",
]

SCENES_DIR = Path(__file__).resolve().parent.parent / "scenes"

# tooth.mesh_units: 'auto' or one of the units `synth.core.meshio` reads
_MESH_UNITS = Literal[("auto", *UNIT_SCALES)]


class _Model(BaseModel):
    # allow_inf_nan=False: a `nan` or `inf` in a scene file (TOML has both) is refused with its field
    model_config = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False)


# -- distributions --------------------------------------------------------------------------------

class Uniform(_Model):
    """``{uniform = [a, b]}``: U(a, b), a <= b."""

    uniform: tuple[float, float]

    @model_validator(mode="after")
    def _ordered(self) -> Uniform:
        if self.uniform[0] > self.uniform[1]:
            raise ValueError(f"uniform bounds {list(self.uniform)} are reversed; write [low, high]")
        return self


class Normal(_Model):
    """``{normal = [mu, sigma], clip = [lo, hi]}``: N(mu, sigma^2), optionally clipped."""

    normal: tuple[float, Annotated[float, Field(ge=0)]]
    clip: tuple[float, float] | None = None

    @model_validator(mode="after")
    def _clip_ordered(self) -> Normal:
        if self.clip is not None and self.clip[0] > self.clip[1]:
            raise ValueError(f"clip bounds {list(self.clip)} are reversed; write [low, high]")
        return self


class Choice(_Model):
    """``{choice = [v1, v2, ...]}``: one of the values, equally likely."""

    choice: list[Union[int, float, str]] = Field(min_length=1)


Distribution = Union[Uniform, Normal, Choice]


def draw(value: Any, rng: np.random.Generator) -> Any:
    """One value of a parameter: a constant is returned as is, a distribution is sampled."""
    if isinstance(value, Uniform):
        return float(rng.uniform(*value.uniform))
    if isinstance(value, Normal):
        x = float(rng.normal(*value.normal))
        return float(np.clip(x, *value.clip)) if value.clip else x
    if isinstance(value, Choice):
        item = value.choice[int(rng.integers(len(value.choice)))]
        return item
    return value


def _support(value: Any) -> list[float] | None:
    """The values a parameter can take at its extremes (None: unbounded)."""
    if isinstance(value, Uniform):
        return list(value.uniform)
    if isinstance(value, Normal):
        return list(value.clip) if value.clip else None
    if isinstance(value, Choice):
        return [v for v in value.choice if isinstance(v, (int, float))]
    return [value]


def _ranged(lo: float | None, hi: float | None):
    def check(value: Any) -> Any:
        support = _support(value)
        allowed = f"[{'-inf' if lo is None else lo}, {'inf' if hi is None else hi}]"
        if support is None:
            if lo is not None or hi is not None:
                raise ValueError(f"a normal distribution can leave the allowed range {allowed}; "
                                 "add clip = [low, high] inside it")
            return value
        for v in support:
            if (lo is not None and v < lo) or (hi is not None and v > hi):
                raise ValueError(f"value {v} is outside the allowed range {allowed}")
        return value
    check.allowed_range = (lo, hi)  # read by synth.scene_reference
    return AfterValidator(check)


def P(lo: float | None = None, hi: float | None = None):
    """A number parameter (constant or distribution) whose values must lie in [lo, hi]."""
    return Annotated[Union[float, Distribution], _ranged(lo, hi)]


RGB = tuple[P(0, 1), P(0, 1), P(0, 1)]
Vec3 = tuple[P(), P(), P()]


# -- sections -------------------------------------------------------------------------------------

class RenderConfig(_Model):
    """How the passes are rendered."""

    spp: int = Field(32, ge=1, le=65536, description="samples per pixel of image.png's pass")
    diffuse_spp: int | None = Field(None, ge=1, description="spp of diffuse.png (default: spp); "
                                    "rendered with the same sampler seed as the image")
    one_pass: bool | None = Field(None, description="image and diffuse from one path-traced pass "
                                  "(each path traced once, two unbiased estimates; synth.one_pass) "
                                  "instead of two: about 0.6x the seconds per sample at equal "
                                  "noise. Unset: on for the 'fast' preset with diffuse_spp = spp, "
                                  "else off; true needs both")
    max_depth: int = Field(4, ge=2, le=1024, description="path length (path tracer; volpath for "
                           "'sss', where scattering events inside the enamel count too)")
    rr_depth: int = Field(5, ge=1, le=1024, description="path length after which Russian roulette "
                          "starts ('sss' only)")
    denoise: Literal["none", "oidn"] = Field("none", description="'oidn': Intel Open Image Denoise "
                                             "(pyoidn) on image and diffuse, guided by albedo and "
                                             "normal AOVs ('sss' only; the sss extra: pip install 'toothbench[sss]')")
    aov_spp: int = Field(4, ge=1, le=256, description="spp of the albedo/normal guide pass of the "
                         "denoiser")
    denoise_split: bool = Field(True, description="denoise='oidn': image.png = D(diffuse) + "
                                "D(image - diffuse), the diffuse pass and the specular difference "
                                "denoised apart (needs diffuse_spp = spp; see synth.render); false: "
                                "D(image)")
    denoise_clean_aux: Literal["none", "specular", "all"] = Field(
        "specular", description="denoise='oidn': which denoiser calls are told that the guides are "
        "noise-free (OIDN cleanAux; they are first-hit albedo and normals): 'specular', the "
        "specular difference's call of the split (sharper highlights; OIDN then uses its larger, "
        "about 2.3x slower model), 'all' or 'none'")
    sss_boundary: Literal["dielectric", "matched"] = Field(
        "dielectric", description="'sss' enamel boundary: 'dielectric' (refracting rough dielectric) "
        "or 'matched' (index-matched, Fresnel kept as surface lobes; see synth.materials)")
    sss_similarity: bool = Field(False, description="'sss' media: replace (sigma_s, hg g) by the "
                                 "reduced scattering sigma_s (1 - g) with an isotropic phase function "
                                 "(similarity relation; see synth.materials)")
    highlight_threshold: float = Field(0.2, gt=0, lt=1, description="specular share of the "
                                       "linear luminance above which highlight.png is 255")
    highlight_min_luminance: float = Field(0.02, ge=0, description="pixels darker than this "
                                           "fraction of the tooth's 95th-percentile diffuse "
                                           "luminance are never highlights")
    scale: float = Field(1.0, gt=0, le=1, description="image size factor (tests): width, height, "
                         "fx, fy, cx, cy scaled")

    @model_validator(mode="after")
    def _split_needs_equal_spp(self) -> RenderConfig:
        if (self.denoise == "oidn" and self.denoise_split and self.diffuse_spp is not None
                and self.diffuse_spp != self.spp):
            raise ValueError(f"render.diffuse_spp = {self.diffuse_spp} with render.spp = {self.spp} "
                             "and render.denoise_split = true: the split denoiser subtracts the "
                             "diffuse pass from the image pass sample by sample, so both need the "
                             "same spp; set diffuse_spp = spp (or drop it), or denoise_split = false")
        return self


class CameraConfig(_Model):
    """The OV9734 endoscope and its views (seed paper, Table 1 and "Generalization validation")."""

    view: Union[Literal[1, 2], Choice] = 1
    cone_deg: P(0, 90) = 0.0
    roll_deg: P(0, 90) = 0.0
    distance_jitter: P(0, 0.99) = 0.0
    stage_deg: float = Field(PAPER_STAGE_DEG, ge=0.0, le=45.0,
                             description="view 2: the stage's turn about X, then Z, then Y, degrees (the "
                             "paper's 5); wider, a wider baseline between the two views")

    #: Fields written (dumped, resolved into scene.json) only when they differ from this default, so
    #: that every scene without them names its datasets and writes its samples as before they existed.
    omitted_at_default: ClassVar[dict[str, Any]] = {"stage_deg": PAPER_STAGE_DEG}

    @model_serializer(mode="wrap")
    def _dump(self, handler):
        data = handler(self)
        if isinstance(data, dict):
            for name, default in self.omitted_at_default.items():
                if name in data and data[name] == default:
                    data.pop(name)
        return data

    @field_validator("view")
    @classmethod
    def _views(cls, v: Any) -> Any:
        if isinstance(v, Choice) and any(x not in (1, 2) for x in v.choice):
            raise ValueError(f"view choices {v.choice} must each be 1 or 2 (the paper's views)")
        return v


class ToothConfig(_Model):
    """The target tooth: from a teeth source, or one mesh file (tooth local frame, mm)."""

    fdi: Union[int, Choice] = 26
    source: str | None = Field("procedural", description="'procedural', 'ssm:PATH' or 'ios:PATH'")
    mesh: Path | None = Field(None, description="a mesh file instead of a source")
    mesh_units: _MESH_UNITS = Field(
        "auto", description="units of the mesh file; 'auto' refuses files that look like metres or "
        "micrometres (synth.core.meshio.load_mesh)")
    resolution_mm: float = Field(0.08, ge=0.02, le=0.5, description="procedural marching-cubes step")
    material: str = "enamel"

    @field_validator("fdi")
    @classmethod
    def _fdi(cls, v: Any) -> Any:
        for x in (v.choice if isinstance(v, Choice) else [v]):
            try:
                validate_fdi(x)
            except InputError as error:
                raise ValueError(str(error)) from None
        return v

    @field_validator("mesh")
    @classmethod
    def _mesh_exists(cls, v: Path | None) -> Path | None:
        if v is not None and not v.is_file():
            raise ValueError(f"mesh file {str(v)!r} does not exist; give a path to a PLY/STL/OBJ "
                             "(relative paths are relative to the scene file)")
        return v


class NeighboursConfig(_Model):
    """The mesial and distal neighbours (`synth.core.fdi.neighbours`)."""

    enabled: bool = True
    kind: Literal["procedural", "jaw"] = Field("procedural", description="'procedural': sampled "
                                               "and placed; 'jaw': the jaw scan's own")
    gap_mm: P(0, 2) = 0.1
    occlusal_offset_mm: P(-3, 3) = 0.0
    buccal_offset_mm: P(-3, 3) = 0.0
    resolution_mm: float = Field(0.15, ge=0.02, le=0.5, description="procedural marching-cubes "
                                 "step of the neighbours (coarser than the target: cheaper)")
    material: str = "enamel"


class GingivaConfig(_Model):
    """The gingiva: a procedural scalloped ridge below the cervical lines, or the jaw scan's own."""

    enabled: bool = True
    kind: Literal["procedural", "jaw"] = "procedural"
    cover_mm: P(-2, 4) = 0.8
    papilla_mm: P(0, 5) = 1.5
    width_mm: P(4, 30) = 12.0
    drop_per_mm2: P(0, 2) = 0.08
    bumps_mm: P(0, 1) = 0.15
    grid_mm: float = Field(0.2, ge=0.05, le=1.0)
    slab_depth_mm: float = Field(3.0, gt=0, le=20, description="'sss' translucent gingiva: the "
                                 "procedural surface is closed into a slab whose flat bottom lies "
                                 "this far below its lowest point (synth.scene.gingiva_base)")
    material: str = "gingiva"


class LightConfig(_Model):
    """The endoscope LED (in the camera frame, pointing along the optical axis) and weak ambient."""

    kind: Literal["spot", "area"] = "spot"
    offset_mm: Vec3 = (3.0, 0.0, 0.0)
    intensity: P(0) = 1000.0
    cutoff_deg: P(1, 89) = 60.0
    beam_width_deg: P(1, 89) = 40.0
    radius_mm: P(0.01, 5) = 0.5
    ambient: P(0) = 0.01
    ambient_sampling: float = Field(0.02, gt=0, lt=1, description="share of the light samples "
                                    "(next-event estimation) drawn from the ambient light, the rest "
                                    "from the LED; any share is unbiased, it only sets the noise "
                                    "(Mitsuba's emitter sampling_weight; see synth.render)")


class WetEnamel(_Model):
    """Enamel tone over dentin tone, under a saliva film (the `fast` layered surface model)."""

    type: Literal["wet_enamel"]
    enamel_color: RGB = (0.86, 0.82, 0.72)
    dentin_color: RGB = (0.78, 0.66, 0.48)
    dentin_show: P(0, 1) = 0.35
    enamel_ior: P(1, 3) = 1.63
    enamel_roughness: P(0, 1) = 0.35
    saliva_ior: P(1, 2) = 1.333
    saliva_coverage: P(0, 1) = 0.8
    saliva_roughness: P(0.001, 0.1) = 0.01
    fissure_stain: P(0, 1) = 0.0
    fissure_color: RGB = (0.45, 0.32, 0.18)
    fissure_width: P(0.01, 2) = 0.25
    scattering_per_mm: P(0) = 6.6
    anisotropy: P(-1, 1) = 0.68
    absorption_per_mm: tuple[P(0), P(0), P(0)] = (0.01, 0.02, 0.04)
    enamel_thickness_mm: P(0.05, 3) = 1.0


class Gingiva(_Model):
    """Pink gingiva: a rough dielectric-like coat over a pink diffuse tone."""

    type: Literal["gingiva"]
    color: RGB = (0.72, 0.36, 0.36)
    roughness: P(0, 1) = 0.45
    ior: P(1, 3) = 1.4
    saliva_coverage: P(0, 1) = 0.6
    saliva_ior: P(1, 2) = 1.333
    saliva_roughness: P(0.001, 0.1) = 0.02
    translucent: bool = Field(True, description="'sss' only: a homogeneous medium inside the "
                              "(closed) gingiva, with an index-matched boundary of `ior` and "
                              "`roughness`; false: the opaque principled surface of 'fast'")
    scattering_per_mm: tuple[P(0, 100), P(0, 100), P(0, 100)] = Field(
        (2.1, 2.5, 3.3), description="reduced scattering coefficient mu_s' per RGB channel, /mm "
        "(isotropic phase function; see synth.materials)")
    absorption_per_mm: tuple[P(0, 100), P(0, 100), P(0, 100)] = Field(
        (0.04, 0.37, 0.50), description="absorption coefficient mu_a per RGB channel, /mm")


Material = Annotated[Union[WetEnamel, Gingiva], Field(discriminator="type")]


class SensorConfig(_Model):
    """The sensor model of `synth.sensor` (applied to image.png; exposure also to diffuse.png)."""

    exposure_target: P(0.01, 1) = 0.6
    exposure_ev: P(-10, 10) = 0.0
    vignetting: P(0, 2) = 1.0
    full_well_e: P(10) = 8000.0
    read_noise_e: P(0) = 4.0
    jpeg_quality: int = Field(0, ge=0, le=100, description="0: no JPEG round trip")


class WetnessConfig(_Model):
    """The saliva's geometry on the target tooth: a film that pools in concavities, and droplets
    (`synth.wet`, which defines the models). The film's optics are the tooth material's
    ``saliva_*`` fields. All zero by default: the rendered surface is then the enamel mesh."""

    film_thickness_mm: P(0, 0.5) = Field(0.0, description="base film thickness t (0: no film)")
    film_pool_factor: P(0, 20) = Field(4.0, description="pools in concavities are at most this "
                                       "times t deep on top of the film")
    film_meniscus_mm: P(0.01, 5) = Field(0.3, description="closing-ball radius: liquid bridges "
                                         "concavities narrower than about twice this")
    droplets_per_mm2: P(0, 20) = Field(0.0, description="mean droplets per mm^2 of occlusal-facing "
                                       "area (Poisson)")
    droplet_radius_mm: tuple[P(0.01, 2), P(0.01, 2)] = Field(
        (0.1, 0.3), description="[low, high] footprint radius, uniform per drop")
    droplet_height_ratio: P(0, 1) = Field(0.4, description="drop height / footprint radius "
                                          "(contact angle 2 atan(ratio))")
    droplet_profile: Literal["cap", "cos2"] = Field("cap", description="'cap': spherical cap "
                                                    "(sessile drop); 'cos2': h cos^2(pi r / 2a)")
    droplet_max_tilt_deg: P(0, 90) = Field(60.0, description="drops sit on faces whose normal is "
                                           "within this angle of +Z (occlusal-facing)")

    def can_wet(self) -> bool:
        """Whether some sample may get a film or droplets (their largest possible value > 0)."""
        return any(max(_support(v) or [1.0]) > 0
                   for v in (self.film_thickness_mm, self.droplets_per_mm2))

    @field_validator("droplet_radius_mm")
    @classmethod
    def _radius_range(cls, v: Any) -> Any:
        lo, hi = v
        if isinstance(lo, (int, float)) and isinstance(hi, (int, float)) and lo > hi:
            raise ValueError(f"droplet radius range [{lo}, {hi}] is reversed; write [low, high]")
        return v


class SceneConfig(_Model):
    """A whole scene file."""

    name: str = Field("scene", description="names the suite's dataset folders: a plain name "
                      "(letters, digits, '.', '_', '-')")
    seed: int = Field(0, ge=0)
    preset: Literal["fast", "sss"] = Field("fast", description="'fast': layered surface model, no "
                                           "volumetric transport; 'sss': volumetric subsurface "
                                           "scattering in the enamel (see synth.materials)")
    render: RenderConfig = RenderConfig()
    camera: CameraConfig = CameraConfig()
    tooth: ToothConfig = ToothConfig()
    neighbours: NeighboursConfig = NeighboursConfig()
    gingiva: GingivaConfig = GingivaConfig()
    light: LightConfig = LightConfig()
    materials: dict[str, Material] = Field(default_factory=lambda: {
        "enamel": WetEnamel(type="wet_enamel"), "gingiva": Gingiva(type="gingiva")})
    sensor: SensorConfig = SensorConfig()
    wetness: WetnessConfig = WetnessConfig()

    @field_validator("name")
    @classmethod
    def _plain_name(cls, v: str) -> str:
        if not is_safe_name(v):
            raise ValueError(f"scene name {v!r} is not {SAFE_NAME_RULE}")
        return v

    @model_validator(mode="after")
    def _materials_exist(self) -> SceneConfig:
        for where, name in (("tooth.material", self.tooth.material),
                            ("neighbours.material", self.neighbours.material),
                            ("gingiva.material", self.gingiva.material)):
            if name not in self.materials:
                raise ValueError(f"{where}: unknown material {name!r}; defined materials: "
                                 f"{sorted(self.materials)} (add a [materials.{name}] table)")
        if self.tooth.mesh is None and not self.tooth.source:
            raise ValueError("tooth: give a teeth 'source' or a 'mesh' file")
        kinds = {"tooth.material": WetEnamel, "gingiva.material": Gingiva}
        for where, cls in kinds.items():
            name = self.tooth.material if where.startswith("tooth") else self.gingiva.material
            if not isinstance(self.materials[name], cls):
                expected = "wet_enamel" if cls is WetEnamel else "gingiva"
                raise ValueError(f"{where}: material {name!r} has type "
                                 f"{self.materials[name].type!r}, expected {expected!r}")
        r = self.render
        if r.one_pass and (self.preset != "fast" or r.diffuse_spp not in (None, r.spp)):
            raise ValueError(f"render.one_pass = true renders the 'fast' preset with diffuse_spp = spp, got "
                             f"preset {self.preset!r}, spp {self.render.spp}, diffuse_spp "
                             f"{self.render.diffuse_spp}: drop render.one_pass (or set it false) for "
                             "the two passes")
        gum = self.materials[self.gingiva.material]
        if (self.preset == "sss" and self.gingiva.enabled and self.gingiva.kind == "jaw"
                and gum.translucent):
            raise ValueError(f"materials.{self.gingiva.material}.translucent: a translucent gingiva "
                             "needs a closed surface, and the jaw scan's gingiva is an open shell "
                             "with a hole at every tooth; set translucent = false or "
                             "gingiva.kind = 'procedural'")
        return self

    def camera_model(self, T_cam_world: np.ndarray) -> Camera:
        """The OV9734 at pose `T_cam_world`, scaled by `render.scale`."""
        s = self.render.scale
        K = OV9734_K.copy()
        K[:2] *= s
        # pixel centres at integers: a pixel of the scaled image covers 1/s original pixels
        K[0, 2] = (OV9734_K[0, 2] + 0.5) * s - 0.5
        K[1, 2] = (OV9734_K[1, 2] + 0.5) * s - 0.5
        w, h = (round(v * s) for v in OV9734_SIZE)
        return Camera(w, h, K, OV9734_DIST.copy(), np.asarray(T_cam_world, float))


# -- loading --------------------------------------------------------------------------------------

def builtin_scenes() -> list[str]:
    """Names of the scenes shipped in scenes/ (SCENE may be one of them)."""
    return sorted(p.stem for p in SCENES_DIR.glob("*.toml"))


def _field_names(model: type[BaseModel], loc: tuple) -> list[str] | None:
    """Allowed keys of the table at `loc` (for 'unknown key' errors)."""
    current: Any = model
    for part in loc:
        if isinstance(part, int):
            continue
        if isinstance(current, type) and issubclass(current, BaseModel):
            info = current.model_fields.get(part)
            if info is None:
                return None
            annotation = info.annotation
        else:
            return None
        candidates = [annotation, *getattr(annotation, "__args__", ())]
        current = next((c for c in candidates if isinstance(c, type) and issubclass(c, BaseModel)),
                       None)
        if current is None and part == "materials":
            return None
    return sorted(current.model_fields) if isinstance(current, type) else None


_BRANCHES = {"float": "float", "int": "float", "Uniform": "uniform", "Normal": "normal", "Choice": "choice"}


def _branch(part: Any) -> str | None:
    """The union member a loc part names ('float', 'uniform', ...), or None."""
    if not isinstance(part, str):
        return None
    if part in _BRANCHES:
        return _BRANCHES[part]
    for name, branch in _BRANCHES.items():
        if part.startswith("function-after[") and part.endswith(f", {name}]"):
            return branch
    return None


def _intended(data: Any, loc: tuple) -> str | None:
    """Which member of a number-or-distribution union the input at `loc` meant."""
    value = data
    for part in loc:
        try:
            value = value[part]
        except (KeyError, IndexError, TypeError):
            return None
    if isinstance(value, dict):
        return next((k for k in ("uniform", "normal", "choice") if k in value), None)
    return "float" if isinstance(value, (int, float)) else None


_ANY_NUMBER = ("expected a number or a distribution: {uniform = [low, high]}, "
               "{normal = [mean, sd], clip = [low, high]} or {choice = [v1, v2, ...]}")


def _one_branch(errors: list[dict], data: Any) -> list[dict]:
    """A value that fits no member of a union gets an error per member; keep those of the member
    the input meant (``{uniform = ...}`` -> Uniform), so the message says what is wrong with it. A
    value that names no member (a string, a list, ``{uniforn = ...}``) gets one error saying what a
    number parameter accepts."""
    kept, unnamed = [], {}
    for item in errors:
        loc = tuple(item["loc"])
        if len(loc) > 2 and loc[0] == "materials" and loc[2] in ("wet_enamel", "gingiva"):
            loc = loc[:2] + loc[3:]  # the discriminator's tag, not a key of the file
            item = {**item, "loc": loc}
        at = next((i for i, part in enumerate(loc) if _branch(part)), None)
        if at is None:
            kept.append(item)
            continue
        field = tuple(p for p in loc[:at] if not (isinstance(p, str) and p.startswith("function-")))
        intended = _intended(data, field)
        if intended is None:
            if field not in unnamed:
                unnamed[field] = {"loc": field, "msg": _ANY_NUMBER, "type": "number_or_distribution",
                                  "input": item.get("input")}
                kept.append(unnamed[field])
        elif _branch(loc[at]) == intended:
            kept.append(item)
    for item in kept:  # a material table without `type`, or with an unknown one
        if item["type"] == "union_tag_not_found":
            item.update(msg="a material needs type = 'wet_enamel' or 'gingiva' (see scenes/default.toml)")
        elif item["type"] == "union_tag_invalid":
            tag = (item.get("ctx") or {}).get("tag")
            item.update(msg=f"type {tag!r} is not a material type; write type = 'wet_enamel' or 'gingiva'")
    return kept or errors


_UNION_TAGS = ("float", "int", "str", "Uniform", "Normal", "Choice",
               "function-after[check(), union[float,Uniform,Normal,Choice]]")


def _format_errors(error: ValidationError, source: str, data: Any = None) -> str:
    def keep(part: Any) -> bool:
        return not (isinstance(part, str) and (part in _UNION_TAGS or _branch(part)))

    def hint(loc: tuple) -> str:
        allowed = _field_names(SceneConfig, loc[:-1])
        return f"; allowed keys: {', '.join(allowed)}" if allowed else ""

    return validation_message(_one_branch(error.errors(), data), source, keep=keep, unknown_hint=hint)


def _absolutise(data: dict, base: Path) -> dict:
    tooth = data.get("tooth")
    if isinstance(tooth, dict):
        tooth = dict(tooth)
        if isinstance(tooth.get("mesh"), str) and not Path(tooth["mesh"]).is_absolute():
            tooth["mesh"] = str((base / tooth["mesh"]).resolve())
        src = tooth.get("source")
        if isinstance(src, str) and ":" in src:
            kind, _, rest = src.partition(":")
            if rest and not rest.startswith("{shared}") and not Path(rest).expanduser().is_absolute():
                tooth["source"] = f"{kind}:{(base / rest).resolve()}"
        data = {**data, "tooth": tooth}
    return data


def scene_from_dict(data: dict, *, source: str = "scene", base: Path | None = None) -> SceneConfig:
    """Validate a scene given as a dict (a parsed TOML file).

    Raises
    ------
    InputError
        Naming each bad field path, its value and what is allowed.
    """
    if base is not None:
        data = _absolutise(data, base)
    try:
        return SceneConfig.model_validate(data)
    except ValidationError as error:
        raise InputError(_format_errors(error, source, data)) from None


def load_scene(scene: str | Path) -> SceneConfig:
    """Read a scene: a TOML file, or the name of a built-in scene (`builtin_scenes`).

    Raises
    ------
    InputError
        If the file does not exist, is not TOML, or fails validation.
    """
    path = Path(scene)
    if not path.is_file():
        builtin = SCENES_DIR / f"{scene}.toml"
        if builtin.is_file() and "/" not in str(scene):
            path = builtin
        else:
            raise InputError(f"scene {str(scene)!r} is neither a file nor a built-in scene; "
                             f"built-in scenes: {', '.join(builtin_scenes())}")
    data = read_toml(path, what="scene file")
    return scene_from_dict(data, source=str(path), base=path.parent)
