"""Materials of the `fast` preset: wet enamel and gingiva as Mitsuba `principled` BSDF parameters.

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

References
----------
Burley B. Physically-based shading at Disney (2012), the principled BRDF. Zijp JR, ten Bosch JJ.
Optical properties of bovine incisor enamel (1995): enamel scattering ~6.6 /mm, g ~0.68 (the `sss`
preset, not implemented yet).
"""

from __future__ import annotations

from typing import Any

__all__ = ["fresnel_f0", "principled_params", "principled_dict", "SPECULAR_KEYS"]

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
