"""One-pass image and diffuse: a path tracer that traces each path once and accumulates both the full
image and the image with every specular lobe off (the 'fast' preset's principled surfaces).

Estimator
---------
Each path is sampled with the scene's (full) BSDFs, as Mitsuba's `path` integrator samples it (the
same sampler dimensions in the same order: with a seed, the image equals `path`'s to float rounding):
next-event estimation at every smooth vertex with MIS (balance heuristic, the full BSDF's pdf) and
BSDF sampling. Along it two throughputs are carried: the image's ``beta *= f / pdf`` (the BSDF
sample's weight) and the diffuse one's ``beta_d *= f_d / pdf``, where ``f_d`` is the *diffuse-only*
BSDF evaluated in the sampled direction and ``pdf`` the full BSDF's sampling pdf. The light sample
adds ``beta * mis * f * Le / p_light`` to the image and ``beta_d * mis * f_d * Le / p_light`` to
the diffuse estimate, with the same MIS weights. Both are unbiased: the full BSDF's pdf is > 0
wherever ``f_d`` is (its diffuse lobe is always sampled with a positive probability), and the MIS
weights of the two techniques sum to 1 for either integrand. A path whose diffuse throughput is 0
(a delta bounce: the diffuse-only BSDF has no delta lobe) still adds to the image. Russian roulette
uses the larger of the two throughputs and divides both by its probability.

The diffuse-only BSDF
---------------------
Mitsuba's `principled` plugin ignores the BSDFContext's type mask and component in `eval` (checked
with Mitsuba 3.9.1: a diffuse-only `type_mask` returns the full value, up to 14x the specular=0
BSDF's), so the diffuse-only BSDF of a shape is a second instance: a copy of its principled BSDF
with `specular` and `clearcoat` at 0, exactly the BSDF the two-pass renderer's diffuse pass uses
(`synth.materials.SPECULAR_KEYS`). The integrator looks it up per hit from the shape pointer
(`OnePass.set_diffuse`); a shape without a copy counts as diffuse-only (its own BSDF for both).
The copy is evaluated in the light sample's and the BSDF sample's directions in one `dr.dispatch`
(one indirect call per vertex instead of two: ~1.1x a `path` render instead of ~1.2x).
`diffuse_copy_dict` builds a copy's description and `sync_diffuse_copy` writes a slot's current
parameters into it before each render (the copy's `mesh_attribute` textures read the hit shape's
attributes, so one copy per slot follows its mesh).

Output: `render_one_pass` returns the (H, W, 3) image and diffuse canvases of one `mi.render` call
(the diffuse estimate is the integrator's three AOV channels).
"""

from __future__ import annotations

import copy
from typing import Any

import numpy as np

from synth.materials import SPECULAR_KEYS

__all__ = ["DIFFUSE_AOVS", "diffuse_copy_dict", "register_one_pass", "render_one_pass", "sync_diffuse_copy"]

DIFFUSE_AOVS = ("diffuse.R", "diffuse.G", "diffuse.B")
_REGISTERED: set[str] = set()
_ZEROED = {key.split(".")[0] for key in SPECULAR_KEYS}  # 'specular', 'clearcoat'


def diffuse_copy_dict(bsdf: dict[str, Any]) -> dict[str, Any]:
    """The `load_dict` description of the diffuse-only copy of a principled BSDF description:
    `specular` and `clearcoat` (a number or a texture, e.g. the wet target's per-vertex film) at 0.

    Raises
    ------
    ValueError
        If `bsdf` is not a principled BSDF.
    """
    if bsdf.get("type") != "principled":
        raise ValueError(f"a diffuse-only copy needs a 'principled' BSDF, got type {bsdf.get('type')!r}: "
                         "the one-pass integrator supports the 'fast' preset's surfaces only")
    out = copy.deepcopy(bsdf)
    for key in _ZEROED:
        out[key] = 0.0
    return out


def sync_diffuse_copy(params, prefix: str, copy_params) -> None:
    """Write the parameters `params` holds under `prefix` (e.g. 'tooth.bsdf.') into the copy's
    `copy_params` (`mi.traverse` of the copy), keeping its specular and clearcoat weights at 0,
    then update the copy."""
    for key in copy_params.keys():
        if key.split(".")[0] in _ZEROED:
            copy_params[key] = 0.0
        elif prefix + key in params:
            copy_params[key] = params[prefix + key]
    copy_params.update()


def render_one_pass(mi, scene, integrator, *, spp: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Render `scene` with the `one_pass` `integrator`: (image, diffuse), each (H, W, 3) float32."""
    out = np.array(mi.render(scene, integrator=integrator, spp=spp, seed=seed), dtype=np.float32)
    if out.shape[-1] < 6:
        raise ValueError(f"the one-pass render has {out.shape[-1]} channels, expected 3 + 3 (RGB and the "
                         f"{DIFFUSE_AOVS} AOVs): render it with the 'one_pass' integrator")
    return np.ascontiguousarray(out[..., :3]), np.ascontiguousarray(out[..., -3:])


def register_one_pass(mi, dr) -> None:
    """Register the `one_pass` integrator (once per process; needs a Mitsuba variant set).

    Properties: max_depth (int, default 6), rr_depth (int, default 5), hide_emitters (bool, default
    False), as Mitsuba's `path`. Its diffuse estimate is the AOVs `DIFFUSE_AOVS`.
    """
    if "one_pass" in _REGISTERED:
        return

    def eval_two(bsdf, ctx, si, wo_a, wo_b, active_a, active_b, active=True):
        return bsdf.eval(ctx, si, wo_a, active_a), bsdf.eval(ctx, si, wo_b, active_b)

    class OnePass(mi.SamplingIntegrator):
        def __init__(self, props):
            mi.SamplingIntegrator.__init__(self, props)
            self.max_depth = int(props.get("max_depth", 6))
            self.rr_depth = int(props.get("rr_depth", 5))
            self.hide_emitters = bool(props.get("hide_emitters", False))
            self._pairs: list[tuple[Any, Any]] = []

        _eval_two = staticmethod(eval_two)

        def set_diffuse(self, pairs) -> None:
            """(shape, diffuse-only BSDF) pairs; other shapes use their own BSDF for both estimates."""
            self._pairs = list(pairs)

        def aov_names(self):
            return list(DIFFUSE_AOVS)

        def _diffuse_bsdf(self, si, bsdf):
            out = mi.BSDFPtr(bsdf)
            for shape, d in self._pairs:
                out = dr.select(si.shape == mi.ShapePtr(shape), mi.BSDFPtr(d), out)
            return out

        @dr.syntax
        def sample(self, scene, sampler, ray, medium=None, active=True):
            # dr.syntax re-executes this function's source with the module's globals: no closure
            import drjit as dr
            import mitsuba as mi

            _eval_two = self._eval_two

            def mis_weight(pdf_a, pdf_b):  # balance heuristic
                a2 = dr.square(pdf_a)
                return dr.select(pdf_a > 0, a2 / dr.fma(pdf_b, pdf_b, a2), 0)

            ctx = mi.BSDFContext()
            ray = mi.Ray3f(ray)
            depth = mi.UInt32(0)
            L = mi.Spectrum(0)
            L_d = mi.Spectrum(0)
            beta = mi.Spectrum(1)
            beta_d = mi.Spectrum(1)
            eta = mi.Float(1)
            active = mi.Bool(active)
            prev_si = dr.zeros(mi.SurfaceInteraction3f)
            prev_bsdf_pdf = mi.Float(1.0)
            prev_bsdf_delta = mi.Bool(True)

            while dr.hint(active, max_iterations=self.max_depth, label="one_pass"):
                si = scene.ray_intersect(ray, ray_flags=mi.RayFlags.All, coherent=depth == 0)
                if dr.hint(self.hide_emitters, mode="scalar"):
                    active &= ~((depth == 0) & ~si.is_valid())

                # emission reached by the previous BSDF sample, MIS against light sampling
                ds = mi.DirectionSample3f(scene, si=si, ref=prev_si)
                em_pdf = scene.pdf_emitter_direction(prev_si, ds, ~prev_bsdf_delta)
                mis = mis_weight(prev_bsdf_pdf, em_pdf)
                Le = mis * ds.emitter.eval(si, active)
                if dr.hint(self.hide_emitters, mode="scalar"):
                    Le = dr.select(depth == 0, 0.0, Le)  # an area LED in view: not seen
                L += beta * Le
                L_d += beta_d * Le

                active_next = active & (depth + 1 < self.max_depth) & si.is_valid()
                bsdf = si.bsdf(ray)
                bsdf_d = self._diffuse_bsdf(si, bsdf)

                # light sample (one shadow ray) and BSDF sample of the full BSDF
                active_em = active_next & mi.has_flag(bsdf.flags(), mi.BSDFFlags.Smooth)
                ds, em_weight = scene.sample_emitter_direction(si, sampler.next_2d(), True, active_em)
                active_em &= ds.pdf != 0.0
                wo = si.to_local(ds.d)
                f_em, pdf_em = bsdf.eval_pdf(ctx, si, wo, active_em)
                bs, bsdf_weight = bsdf.sample(ctx, si, sampler.next_1d(), sampler.next_2d(), active_next)
                delta = mi.has_flag(bs.sampled_type, mi.BSDFFlags.Delta)
                active_d = active_next & ~delta
                # the diffuse-only BSDF in both directions, one dispatch
                f_em_d, f_d = dr.dispatch(bsdf_d, _eval_two, ctx, si, wo, bs.wo, active_em, active_d,
                                          active=active_em | active_d)

                mis_em = dr.select(ds.delta, 1.0, mis_weight(ds.pdf, pdf_em))
                L += dr.select(active_em, beta * mis_em * f_em * em_weight, 0.0)
                L_d += dr.select(active_em, beta_d * mis_em * f_em_d * em_weight, 0.0)

                # the diffuse throughput reweighted by f_d / pdf of the full BSDF's sample
                ok = active_d & (bs.pdf > 0)
                beta *= bsdf_weight
                beta_d *= dr.select(ok, f_d / dr.select(ok, bs.pdf, 1.0), 0.0)
                eta *= bs.eta

                prev_si = si
                prev_bsdf_pdf = bs.pdf
                prev_bsdf_delta = delta
                ray = si.spawn_ray(si.to_world(bs.wo))

                beta_max = dr.maximum(dr.max(beta), dr.max(beta_d))
                active_next &= beta_max != 0
                rr_prob = dr.minimum(beta_max * dr.square(eta), 0.95)
                rr_active = depth >= self.rr_depth
                beta[rr_active] *= dr.rcp(rr_prob)
                beta_d[rr_active] *= dr.rcp(rr_prob)
                active_next &= ~rr_active | (sampler.next_1d() < rr_prob)

                depth[si.is_valid()] += 1
                active = active_next

            return L, depth != 0, [L_d[0], L_d[1], L_d[2]]

        def to_string(self):
            return f"OnePass[max_depth={self.max_depth}, rr_depth={self.rr_depth}]"

    mi.register_integrator("one_pass", lambda props: OnePass(props))
    _REGISTERED.add("one_pass")
