"""Materials of the two presets: wet enamel and gingiva as Mitsuba BSDF (and medium) descriptions.

The `fast` preset is a layered *surface* model, no volumetric transport:

- base colour: the per-vertex albedo of `synth.scene.shade_tooth` (enamel tone over dentin tone,
  fissure staining), read through a `mesh_attribute` texture named 'vertex_color';
- the enamel's own specular reflection: principled `specular` lobe with Disney's
  ``F0 = 0.08 * specular``, so ``specular = F0(enamel_ior) / 0.08`` (1.63 -> 0.717) and roughness
  `enamel_roughness`;
- the saliva film: principled `clearcoat` lobe. Its Fresnel term is fixed by Mitsuba at F0 = 0.04
  (IOR 1.5), and its weight scales it (measured here: clearcoat = 1 reflects 0.026-0.029 of normal
  incident light over the hemisphere, the F0 = 0.04 lobe less its shadowing). A film of IOR 1.333
  has F0 = 0.0204, so the weight is ``coverage * F0(saliva_ior) / F0(1.5)`` (0.51 per unit coverage):
  this matches the film's reflectance at normal incidence, which is where a co-located endoscope LED
  sees its highlights; towards grazing the Schlick curves of both IORs rise to 1 alike, so the
  approximation slightly overstates the film there (by up to 1/0.51 at grazing angles, where little
  light returns to the camera). Film roughness maps to Disney's clearcoat alpha
  ``lerp(0.1, 0.001, gloss)``: ``gloss = (0.1 - saliva_roughness) / 0.099``. Coverage is uniform
  over a surface.

`diffuse.png` is rendered with the same BSDFs and ``specular = clearcoat = 0``. Mitsuba's principled
diffuse lobe does not depend on either weight (checked in tests/synth/test_render.py with
`BSDF.eval`), so every light path of the diffuse pass is a path of the image pass with the same
throughput and the image adds the paths with a specular vertex: diffuse <= image, by construction.

The `sss` preset (volumetric subsurface scattering, `volpath` integrator)
------------------------------------------------------------------------
- enamel boundary (render.sss_boundary): 'matched' (scenes/sss.toml), the `matched_boundary` of
  `register_matched_boundary`: index-matched for transport, with the interface's Fresnel kept as a
  GGX reflection lobe outside and a mirror inside, and the escaping radiance scaled by 1/n^2 as a
  refracting interface does; or 'dielectric', a `roughdielectric` wrapped in the `tooth_boundary`
  BSDF of `register_tooth_boundary`. Both: IOR `enamel_ior`, GGX alpha ``enamel_roughness ** 2`` (the
  principled preset's roughness-to-alpha mapping), and *external* reflection that can be switched
  off (see diffuse pass below);
- enamel interior: a `homogeneous` medium, ``sigma_s = scattering_per_mm`` (6.6 /mm), ``sigma_a =
  absorption_per_mm`` per RGB channel, `hg` phase function with ``g = anisotropy`` (0.68), Zijp 1995;
  with render.sss_similarity (scenes/sss.toml) the similarity relation instead: ``sigma_s (1 - g)``
  (2.1 /mm) with an isotropic phase function and the same absorption (Wyman, Patterson and Wilson
  1989);
- dentin: an opaque `diffuse` core inside the medium: the tooth surface moved inwards along its
  vertex normals by `enamel_thickness_mm` (same faces), coloured with the tooth's vertex tones
  times ``dentin_color / enamel_color`` (so the dentin tone and the fissure staining of
  `synth.scene.shade_tooth` show through the enamel);
- saliva film: not modelled in `sss` (the boundary is one rough interface); coverage and film IOR
  are ignored there (enamel and gingiva alike).
- gingiva (materials.<gingiva>.translucent = true, the default; false keeps the `fast` principled
  surface): the procedural ridge, an open height field, is closed into a slab by
  `synth.scene.gingiva_base` (vertical walls down from its boundary to a flat bottom
  gingiva.slab_depth_mm below its lowest point) and filled with a homogeneous medium behind a
  `matched_boundary` of eta = `ior` (1.4) and GGX alpha ``roughness ** 2``, index-matched like the
  enamel's so that every scattering event inside sees the LED. Coefficients per RGB channel
  (about 610, 550 and 465 nm), `gingiva_medium_params`:

  - reduced scattering mu_s' = (2.1, 2.5, 3.3) /mm with an isotropic phase function: the power law
    through the in-vivo dermis values of the Swedish cohort study (3.22 /mm at 475 nm, 1.20 /mm at
    850 nm; exponent -1.7), of the order of Jacques' (2013) soft-tissue review. Tissue is strongly
    forward scattering (g ~ 0.9, so mu_s ~ 20-30 /mm); the similarity relation (isotropic phase,
    mu_s' = mu_s (1 - g)) holds for the mm-scale diffusion that makes gingiva look translucent and
    costs ~10x fewer scattering events;
  - absorption mu_a = (0.04, 0.37, 0.50) /mm: whole blood (150 g/L haemoglobin, ~70 % oxygen
    saturation; Prahl's tabulated extinction coefficients give ~2, ~25 and ~24 /mm at the three
    wavelengths) at a blood volume fraction of ~1.5 % (gingiva is more perfused than dermis, whose
    cohort median is 0.094 /mm at 475 nm), plus ~0.15 /mm in blue and ~0.01 /mm in red for the
    other chromophores. These are literature-plausible values for perfused soft tissue, not a
    measurement of gingiva; they make red light diffuse ~2 mm (1 / sqrt(3 mu_a mu_s')) and green
    and blue ~0.5 mm, hence the pink glow at thin margins and the red halo of a lit spot.

  The material's `color` is then only the denoiser's albedo guide. Where the slab's cut sides are
  in view (the ends of the ridge) image.png shows them, and the geometry pass labels them gingiva
  (`synth.render`); elsewhere labels, mask, depth and normals equal those of the opaque gingiva.
  Limits: the crowns reach into the slab below the gum line, and a
  path inside the gingiva that meets a crown continues in the crown's exterior (vacuum), so the
  buried part of a tooth is not embedded in the tissue; the jaw scan's gingiva ('jaw') is an open
  shell with a hole at every tooth and cannot be closed this way (the scene refuses
  translucent = true with it in `sss`).
- `fast` has no translucent gingiva, on purpose. Mitsuba's `principled` BSDF has no subsurface
  lobe (its `spec_trans` is specular transmission through a dielectric, glass-like, not
  scattering); `principledthin`'s `diff_trans` and `flatness` model a thin two-sided sheet and it
  has no clear coat, which carries the saliva film here. The gingiva's `color` is the tissue's
  diffuse (multiple-scattering) albedo, so its mean appearance is right; what `fast` lacks is the
  light bleeding of `sss` (mm-scale softening of shading and shadows, the glow at thin margins).
- diffuse.png: the same scene with the enamel boundary's reflection switched off *for light arriving
  from outside* (``external_reflection = 0``): refraction into and out of the enamel, internal
  (total) reflection ('matched': crossing and the internal mirror), scattering and the dentin are
  unchanged, and the gingiva's principled lobes are
  off as in `fast`. Every path of the diffuse pass is a path of the image pass with the same
  throughput, or is dropped (it reflected off a tooth from outside): diffuse <= image per path, and
  with the shared sampler seed per pixel before denoising. Limit: light reflected off the outside of
  the enamel is removed whole, including what then lights a neighbour diffusely (inter-reflection of
  a highlight), which a "specular lobes off" renderer would also remove.

The `sss` preset's light-transport settings (scenes/sss.toml) and why: a refracting boundary blocks
shadow rays, so no scattering event inside the enamel could connect to the LED; the 'matched'
boundary lets every one sample it. Walks are not truncated early (max_depth 256; a short max_depth
darkens the tooth) and Russian roulette starts at rr_depth 32. The enamel uses the similarity
relation, the gingiva is translucent, 32 spp. The image and diffuse passes trace the same paths, so
``s = image - diffuse`` (>= 0) is denoised apart from the diffuse part (render.denoise_split,
OIDN's clean-guide mode on `s` only: render.denoise_clean_aux = 'specular'), and 2 % of the light
samples go to the ambient light (light.ambient_sampling). Relative noise 0.036 against the preset's
own converged image, 52 s per 1280x720 sample. Measurements: bench/FINDINGS.md (sss preset).

References
----------
Burley B. Physically-based shading at Disney (2012), the principled BRDF. Zijp JR, ten Bosch JJ.
Optical properties of bovine incisor enamel (1995): enamel scattering ~6.6 /mm, g ~0.68 (the `sss`
preset). Wyman DR, Patterson MS, Wilson BC. Similarity relations for the interaction parameters
in radiation transport (Applied Optics 28, 1989): the similarity relation. Jacques SL. Optical
properties of biological tissues: a review (Phys. Med. Biol. 58, R37, 2013). Absorption and
reduced scattering coefficients in epidermis and dermis from a Swedish cohort study (J. Biomed.
Opt. 28(11) 115001, 2023). Prahl S. Tabulated molar extinction coefficient for hemoglobin in
water (Oregon Medical Laser Center, 1999).
"""

from __future__ import annotations

from typing import Any

from synth.scene_config import Gingiva, WetEnamel

__all__ = [
    "SPECULAR_KEYS",
    "fresnel_f0",
    "gingiva_boundary_alpha",
    "gingiva_boundary_dict",
    "gingiva_medium_dict",
    "gingiva_medium_params",
    "principled_dict",
    "principled_params",
    "register_matched_boundary",
    "register_tooth_boundary",
    "sss_boundary_alpha",
    "sss_boundary_dict",
    "sss_medium_dict",
    "sss_medium_params",
]

# The principled parameters set to 0 for the diffuse pass.
SPECULAR_KEYS = ("specular", "clearcoat.value")


def fresnel_f0(ior: float) -> float:
    """Normal-incidence Fresnel reflectance of an interface air/`ior`: ((n - 1) / (n + 1))^2."""
    return ((ior - 1.0) / (ior + 1.0)) ** 2


def principled_params(material: WetEnamel | Gingiva) -> dict[str, float]:
    """Principled BSDF weights of a resolved material (every parameter a number).

    Returns
    -------
    dict
        roughness, specular, clearcoat, clearcoat_gloss.
    """
    if isinstance(material, WetEnamel):
        ior, rough = material.enamel_ior, material.enamel_roughness
    else:
        ior, rough = material.ior, material.roughness
    clearcoat = material.saliva_coverage * fresnel_f0(material.saliva_ior) / fresnel_f0(1.5)
    gloss = (0.1 - material.saliva_roughness) / 0.099
    return {"roughness": float(rough), "specular": float(min(fresnel_f0(ior) / 0.08, 1.0)),
            "clearcoat": float(min(clearcoat, 1.0)), "clearcoat_gloss": float(min(max(gloss, 0.0), 1.0))}


def principled_dict(material: WetEnamel | Gingiva) -> dict[str, Any]:
    """The Mitsuba `load_dict` description of a material's BSDF (base colour from vertex colours)."""
    p = principled_params(material)
    return {"type": "principled", "base_color": {"type": "mesh_attribute", "name": "vertex_color"},
            "metallic": 0.0, "spec_tint": 0.0, "sheen": 0.0, "spec_trans": 0.0, **p}


def sss_boundary_alpha(material: WetEnamel) -> float:
    """GGX alpha of the enamel boundary in `sss`: ``enamel_roughness ** 2`` (at least 0.001)."""
    return _ggx_alpha(material.enamel_roughness)


def sss_boundary_dict(material: WetEnamel, *, boundary: str = "dielectric") -> dict[str, Any]:
    """`load_dict` description of the enamel boundary of `sss` (its albedo, the vertex tone, is only
    the denoiser's guide).

    Parameters
    ----------
    material : WetEnamel
        Resolved (every parameter a number).
    boundary : {'dielectric', 'matched'}
        'dielectric': a `tooth_boundary` (`register_tooth_boundary`) around a `roughdielectric`;
        'matched': a `matched_boundary` (`register_matched_boundary`) around the same GGX
        reflection lobe (a `roughconductor` of eta = enamel_ior, k = 0).

    Raises
    ------
    ValueError
        If `boundary` is neither.
    """
    alpha = sss_boundary_alpha(material)
    albedo = {"type": "mesh_attribute", "name": "vertex_color"}
    ior = float(material.enamel_ior)
    if boundary == "dielectric":
        return {"type": "tooth_boundary",
                "inner": {"type": "roughdielectric", "int_ior": ior, "ext_ior": 1.0,
                          "distribution": "ggx", "alpha": alpha},
                "albedo": albedo}
    if boundary == "matched":
        return {"type": "matched_boundary", "eta": ior,
                "inner": {"type": "roughconductor", "eta": ior, "k": 0.0, "distribution": "ggx",
                          "alpha": alpha},
                "albedo": albedo}
    raise ValueError(f"sss boundary {boundary!r} should be 'dielectric' or 'matched'")


_REGISTERED: set[str] = set()


def register_tooth_boundary(mi, dr) -> None:
    """Register the `tooth_boundary` BSDF of `sss` (once per process).

    It wraps a BSDF (the enamel's rough dielectric) and multiplies the weight of every *external*
    reflection (incident and outgoing directions both on the outside, cos_theta(wi) > 0 and
    cos_theta(wo) > 0 in the shading frame) by its parameter `external_reflection` (1: unchanged,
    0: the diffuse pass). Sampling and pdfs are the inner BSDF's, so the random decisions of a
    path are identical in both passes. `eval_diffuse_reflectance` returns its `albedo` texture (the
    denoiser's albedo guide; a dielectric has no diffuse albedo of its own).
    """
    if "tooth_boundary" in _REGISTERED:
        return

    class ToothBoundary(mi.BSDF):
        def __init__(self, props):
            mi.BSDF.__init__(self, props)
            self.inner = props["inner"]
            self.albedo = props["albedo"]
            self.external_reflection = mi.Float(props.get("external_reflection", 1.0))
            self.m_components = [self.inner.flags(i) for i in range(self.inner.component_count())]
            self.m_flags = self.inner.flags()

        def _factor(self, si, wo):
            outside = mi.Frame3f.cos_theta(si.wi) > 0
            reflected = mi.Frame3f.cos_theta(si.wi) * mi.Frame3f.cos_theta(wo) > 0
            return dr.select(outside & reflected, self.external_reflection, 1.0)

        def sample(self, ctx, si, sample1, sample2, active=True):
            bs, weight = self.inner.sample(ctx, si, sample1, sample2, active)
            return bs, weight * self._factor(si, bs.wo)

        def eval(self, ctx, si, wo, active=True):
            return self.inner.eval(ctx, si, wo, active) * self._factor(si, wo)

        def pdf(self, ctx, si, wo, active=True):
            return self.inner.pdf(ctx, si, wo, active)

        def eval_pdf(self, ctx, si, wo, active=True):
            value, pdf = self.inner.eval_pdf(ctx, si, wo, active)
            return value * self._factor(si, wo), pdf

        def eval_diffuse_reflectance(self, si, active=True):
            return self.albedo.eval(si, active)

        def traverse(self, callback):
            callback.put("external_reflection", self.external_reflection,
                         mi.ParamFlags.NonDifferentiable)

        def parameters_changed(self, keys):
            pass

        def to_string(self):
            return f"ToothBoundary[inner={self.inner}]"

    mi.register_bsdf("tooth_boundary", lambda props: ToothBoundary(props))
    _REGISTERED.add("tooth_boundary")


def register_matched_boundary(mi, dr) -> None:
    """Register the `matched_boundary` BSDF of `sss` (once per process).

    An index-matched enamel boundary with the interface's Fresnel kept as surface lobes: light
    crosses it along a straight line (a *null* component), so shadow rays from scattering events
    inside the enamel reach the LED (through a refracting boundary they cannot: only paths that
    happen to exit towards it do, the main source of noise of 'dielectric'). With F = F(|cos|, n)
    the dielectric Fresnel reflectance (no total internal reflection), light

    - arriving from outside enters with weight ``T_out = 1 - F`` and is reflected by `inner`, the
      GGX reflection lobe of the rough dielectric (a `roughconductor` of eta = n, k = 0: the same
      microfacet reflection);
    - arriving from inside leaves with weight ``T_in = (1 - F) / n^2`` and is mirrored back with
      ``1 - T_in``. This is the radiance a flat refracting interface lets out of an isotropic
      radiance field inside, ``L_out = (1 - F) L_in / n^2``, so the escaping flux, ``1 - r_i`` (r_i
      the internal diffuse reflectance, total internal reflection included), and the exitant
      angular profile match the refracting boundary's; what is lost is the bending of the rays
      (entering light is not steered towards the normal). Its bias: bench/FINDINGS.md
      (sss preset).

    Camera paths sample the adjoint: outside, cross with probability T_out (weight T_in / T_out =
    1/n^2) or reflect with probability F; inside, mirror with probability 1 - T_in (weight 1) or
    cross (weight T_out / T_in = n^2).
    `eval_null_transmission` is T_in for rays going in and T_out for rays going out (a shadow ray
    from inside to the LED carries light inwards).

    Parameter `external_reflection` scales the outside reflection lobe (0: the diffuse pass);
    sampling decisions do not depend on it, so every path of the diffuse pass is a path of the image
    pass with the same or zero throughput. `eval_diffuse_reflectance` returns `albedo` (the
    denoiser's guide).
    """
    if "matched_boundary" in _REGISTERED:
        return
    Frame = mi.Frame3f

    class MatchedBoundary(mi.BSDF):
        def __init__(self, props):
            mi.BSDF.__init__(self, props)
            self.inner = props["inner"]
            self.albedo = props["albedo"]
            self.eta = float(props["eta"])
            self.external_reflection = mi.Float(props.get("external_reflection", 1.0))
            outer = mi.BSDFFlags.GlossyReflection | mi.BSDFFlags.FrontSide
            null = mi.BSDFFlags.Null | mi.BSDFFlags.FrontSide | mi.BSDFFlags.BackSide
            internal = mi.BSDFFlags.DeltaReflection | mi.BSDFFlags.BackSide
            self.m_components = [outer, null, internal]
            self.m_flags = outer | null | internal

        def _weights(self, cos_theta):
            """(T_out, T_in): weights of light crossing inwards and outwards."""
            f, _, _, _ = mi.fresnel(dr.abs(cos_theta), self.eta)
            return 1.0 - f, (1.0 - f) / (self.eta * self.eta)

        def sample(self, ctx, si, sample1, sample2, active=True):
            cos_i = Frame.cos_theta(si.wi)
            outside = cos_i > 0
            t_out, t_in = self._weights(cos_i)
            # outside, cross with probability T_out (not T_in, its value): most of a tooth's light
            # comes from inside, and a rarer crossing made it a coin toss per pixel sample
            p_cross = dr.select(outside, t_out, t_in)
            cross = sample1 < p_cross
            bs, weight = self.inner.sample(ctx, si, (sample1 - t_out) / dr.maximum(1.0 - t_out, 1e-7),
                                           sample2, active & outside & ~cross)
            weight = weight * self.external_reflection / dr.maximum(1.0 - t_out, 1e-7)
            bs.pdf = bs.pdf * (1.0 - t_out)
            bs.wo[cross] = -si.wi
            bs.pdf[cross] = p_cross
            bs.eta[cross] = 1.0
            bs.sampled_type[cross] = mi.UInt32(+mi.BSDFFlags.Null)
            bs.sampled_component[cross] = 1
            weight[cross] = dr.select(outside, t_in / t_out, t_out / t_in)
            mirror = ~outside & ~cross
            bs.wo[mirror] = mi.reflect(si.wi)
            bs.pdf[mirror] = 1.0 - t_in
            bs.eta[mirror] = 1.0
            bs.sampled_type[mirror] = mi.UInt32(+mi.BSDFFlags.DeltaReflection)
            bs.sampled_component[mirror] = 2
            weight[mirror] = 1.0
            ok = active & (cos_i != 0)
            weight[~ok] = 0.0
            bs.pdf[~ok] = 0.0
            return bs, weight

        def _outer(self, si, wo):
            return (Frame.cos_theta(si.wi) > 0) & (Frame.cos_theta(wo) > 0)

        def eval(self, ctx, si, wo, active=True):
            on = active & self._outer(si, wo)
            return dr.select(on, self.inner.eval(ctx, si, wo, on) * self.external_reflection, 0.0)

        def pdf(self, ctx, si, wo, active=True):
            on = active & self._outer(si, wo)
            t_out, _ = self._weights(Frame.cos_theta(si.wi))
            return dr.select(on, self.inner.pdf(ctx, si, wo, on) * (1.0 - t_out), 0.0)

        def eval_pdf(self, ctx, si, wo, active=True):
            return self.eval(ctx, si, wo, active), self.pdf(ctx, si, wo, active)

        def eval_null_transmission(self, si, active=True):
            cos_i = Frame.cos_theta(si.wi)
            t_out, t_in = self._weights(cos_i)
            return mi.Spectrum(dr.select(active, dr.select(cos_i > 0, t_in, t_out), 0.0))

        def eval_diffuse_reflectance(self, si, active=True):
            return self.albedo.eval(si, active)

        def traverse(self, callback):
            callback.put("external_reflection", self.external_reflection,
                         mi.ParamFlags.NonDifferentiable)

        def parameters_changed(self, keys):
            pass

        def to_string(self):
            return f"MatchedBoundary[eta={self.eta}, inner={self.inner}]"

    mi.register_bsdf("matched_boundary", lambda props: MatchedBoundary(props))
    _REGISTERED.add("matched_boundary")


def _homogeneous(scattering: list[float], absorption: list[float], g: float) -> dict[str, Any]:
    """sigma_t (RGB, /mm; also as `scale` times `sigma_t_rgb` in [0, 1]), single-scattering albedo
    (RGB) and phase g of a homogeneous medium from its scattering and absorption coefficients."""
    sigma_t = [float(x) + float(y) for x, y in zip(scattering, absorption)]
    albedo = [float(x) / t if t > 0 else 0.0 for x, t in zip(scattering, sigma_t)]
    scale = max(max(sigma_t), 1e-6)
    return {"sigma_t": sigma_t, "albedo": albedo, "g": float(g), "scale": scale,
            "sigma_t_rgb": [t / scale for t in sigma_t]}


def _homogeneous_dict(p: dict[str, Any], phase: dict[str, Any]) -> dict[str, Any]:
    """`load_dict` description of the medium `_homogeneous` describes (units: mm)."""
    # Mitsuba's RGB values must lie in [0, 1]: sigma_t = scale * (rgb / scale)
    return {"type": "homogeneous", "sigma_t": {"type": "rgb", "value": p["sigma_t_rgb"]},
            "albedo": {"type": "rgb", "value": p["albedo"]}, "scale": p["scale"], "phase": phase}


def _ggx_alpha(roughness: float) -> float:
    """GGX alpha of a boundary's reflection lobe: ``roughness ** 2``, at least 0.001."""
    return float(max(roughness ** 2, 1e-3))


def sss_medium_params(material: WetEnamel, *, similarity: bool = False) -> dict[str, Any]:
    """sigma_t (RGB, /mm; also as `scale` times `sigma_t_rgb` in [0, 1]), single-scattering albedo
    (RGB) and hg g of the enamel medium.

    Parameters
    ----------
    material : WetEnamel
        Resolved (every parameter a number).
    similarity : bool
        Use the similarity relation: reduced scattering ``sigma_s (1 - g)`` with an isotropic phase
        function (g = 0), same absorption (Wyman, Patterson and Wilson 1989).
    """
    s = float(material.scattering_per_mm)
    g = float(material.anisotropy)
    if similarity:
        s, g = s * (1.0 - g), 0.0
    return _homogeneous([s] * 3, material.absorption_per_mm, g)


def sss_medium_dict(material: WetEnamel, *, similarity: bool = False) -> dict[str, Any]:
    """`load_dict` description of the enamel's homogeneous medium (units: mm; `sss_medium_params`)."""
    p = sss_medium_params(material, similarity=similarity)
    return _homogeneous_dict(p, {"type": "hg", "g": p["g"]})


def gingiva_boundary_alpha(material: Gingiva) -> float:
    """GGX alpha of a translucent gingiva's boundary in `sss`: ``roughness ** 2`` (at least 0.001)."""
    return _ggx_alpha(material.roughness)


def gingiva_boundary_dict(material: Gingiva) -> dict[str, Any]:
    """`load_dict` description of a translucent gingiva's boundary in `sss`: a `matched_boundary`
    (`register_matched_boundary`) of eta = `ior` around a GGX reflection lobe of alpha
    `gingiva_boundary_alpha`; its albedo, the gingiva colour, is the denoiser's guide."""
    ior = float(material.ior)
    return {"type": "matched_boundary", "eta": ior,
            "inner": {"type": "roughconductor", "eta": ior, "k": 0.0, "distribution": "ggx",
                      "alpha": gingiva_boundary_alpha(material)},
            "albedo": {"type": "mesh_attribute", "name": "vertex_color"}}


def gingiva_medium_params(material: Gingiva) -> dict[str, Any]:
    """sigma_t (RGB, /mm; also as `scale` times `sigma_t_rgb` in [0, 1]), single-scattering albedo
    (RGB) and g (0: the coefficients are the reduced ones) of a translucent gingiva's medium."""
    return _homogeneous(material.scattering_per_mm, material.absorption_per_mm, 0.0)


def gingiva_medium_dict(material: Gingiva) -> dict[str, Any]:
    """`load_dict` description of a translucent gingiva's homogeneous medium (units: mm)."""
    return _homogeneous_dict(gingiva_medium_params(material), {"type": "isotropic"})
