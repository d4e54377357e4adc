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
- enamel boundary: a `roughdielectric` of IOR `enamel_ior` and GGX alpha ``enamel_roughness ** 2``
  (the principled preset's roughness-to-alpha mapping), wrapped in the `tooth_boundary` BSDF of
  `synth.render`, which can switch off *external* reflection (see diffuse pass below);
- enamel interior: a `homogeneous` medium, ``sigma_s = scattering_per_mm`` (6.6 /mm), ``sigma_a =
  absorption_per_mm`` per RGB channel, `hg` phase function with ``g = anisotropy`` (0.68), Zijp 1995;
- dentin: an opaque `diffuse` core inside the medium: the tooth surface moved inwards along its
  vertex normals by `enamel_thickness_mm` (same faces), coloured with the tooth's vertex tones
  times ``dentin_color / enamel_color`` (so the dentin tone and the fissure staining of
  `synth.scene.shade_tooth` show through the enamel);
- saliva film: not modelled in `sss` (the boundary is one rough dielectric); coverage and film IOR
  are ignored there. Gingiva stays the `fast` principled surface (opaque: an open height field has no
  inside for a medium).
- diffuse.png: the same scene with the enamel boundary's reflection switched off *for light arriving
  from outside* (``external_reflection = 0``): refraction into and out of the enamel, internal
  (total) reflection, scattering and the dentin are unchanged, and the gingiva's principled lobes are
  off as in `fast`. Every path of the diffuse pass is a path of the image pass with the same
  throughput, or is dropped (it reflected off a tooth from outside): diffuse <= image per path, and
  with the shared sampler seed per pixel before denoising. Limit: light reflected off the outside of
  the enamel is removed whole, including what then lights a neighbour diffusely (inter-reflection of
  a highlight), which a "specular lobes off" renderer would also remove.

References
----------
Burley B. Physically-based shading at Disney (2012), the principled BRDF. Zijp JR, ten Bosch JJ.
Optical properties of bovine incisor enamel (1995): enamel scattering ~6.6 /mm, g ~0.68 (the `sss`
preset).
"""

from __future__ import annotations

from typing import Any

__all__ = [
    "SPECULAR_KEYS",
    "fresnel_f0",
    "principled_dict",
    "principled_params",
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


def principled_params(material: dict[str, Any]) -> dict[str, float]:
    """Principled BSDF weights of a resolved `WetEnamel` or `Gingiva` material.

    Returns
    -------
    dict
        roughness, specular, clearcoat, clearcoat_gloss.
    """
    if material["type"] == "wet_enamel":
        ior, rough = material["enamel_ior"], material["enamel_roughness"]
    else:
        ior, rough = material["ior"], material["roughness"]
    clearcoat = material["saliva_coverage"] * fresnel_f0(material["saliva_ior"]) / fresnel_f0(1.5)
    gloss = (0.1 - material["saliva_roughness"]) / 0.099
    return {"roughness": float(rough), "specular": float(min(fresnel_f0(ior) / 0.08, 1.0)),
            "clearcoat": float(min(clearcoat, 1.0)), "clearcoat_gloss": float(min(max(gloss, 0.0), 1.0))}


def principled_dict(material: dict[str, Any]) -> dict[str, Any]:
    """The Mitsuba `load_dict` description of a material's BSDF (base colour from vertex colours)."""
    p = principled_params(material)
    return {"type": "principled", "base_color": {"type": "mesh_attribute", "name": "vertex_color"},
            "metallic": 0.0, "spec_tint": 0.0, "sheen": 0.0, "spec_trans": 0.0, **p}


def sss_boundary_alpha(material: dict[str, Any]) -> float:
    """GGX alpha of the enamel boundary in `sss`: ``enamel_roughness ** 2`` (at least 0.001)."""
    return float(max(material["enamel_roughness"] ** 2, 1e-3))


def sss_boundary_dict(material: dict[str, Any]) -> dict[str, Any]:
    """`load_dict` description of the enamel boundary of `sss` (a `tooth_boundary` around a
    `roughdielectric`; its albedo, the vertex tone, is only the denoiser's guide)."""
    return {"type": "tooth_boundary",
            "inner": {"type": "roughdielectric", "int_ior": float(material["enamel_ior"]),
                      "ext_ior": 1.0, "distribution": "ggx", "alpha": sss_boundary_alpha(material)},
            "albedo": {"type": "mesh_attribute", "name": "vertex_color"}}


def sss_medium_params(material: dict[str, Any]) -> dict[str, Any]:
    """sigma_t (RGB, /mm; also as `scale` times `sigma_t_rgb` in [0, 1]), single-scattering albedo
    (RGB) and hg g of the enamel medium."""
    s = float(material["scattering_per_mm"])
    a = [float(x) for x in material["absorption_per_mm"]]
    sigma_t = [s + x for x in a]
    albedo = [s / t if t > 0 else 0.0 for t in sigma_t]
    scale = max(max(sigma_t), 1e-6)
    return {"sigma_t": sigma_t, "albedo": albedo, "g": float(material["anisotropy"]), "scale": scale,
            "sigma_t_rgb": [t / scale for t in sigma_t]}


def sss_medium_dict(material: dict[str, Any]) -> dict[str, Any]:
    """`load_dict` description of the enamel's homogeneous medium (units: mm)."""
    p = sss_medium_params(material)
    # Mitsuba's RGB values must lie in [0, 1]: sigma_t = scale * (rgb / scale)
    return {"type": "homogeneous", "sigma_t": {"type": "rgb", "value": p["sigma_t_rgb"]},
            "albedo": {"type": "rgb", "value": p["albedo"]}, "scale": p["scale"],
            "phase": {"type": "hg", "g": p["g"]}}

