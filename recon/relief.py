"""Relief from the shading: a bounded displacement of every vertex along its normal, refined so that a
differentiable render of the surface matches the image's shading inside the tooth mask.

Beyond the seed paper. The paper injects relief from a pseudo-height field of the fissures (a
filter response scaled into millimetres); here the relief is whatever the shading asks for. The
render is `recon.shading`'s model, a Lambertian surface under a point light at the LED seen through
the pinhole K, written in Dr.Jit (through Mitsuba 3's types) and differentiated by its automatic
differentiation. At every step Open3D's ray cast finds the face each pixel's ray meets; the hit
point on that face (Moeller-Trumbore) and the angle-weighted vertex normals interpolated there
depend on the vertex positions, and Dr.Jit carries the derivative of the energy back to them. The
render equals the one from Mitsuba's own `Scene.ray_intersect` and shading normal to float
precision, and the gradient the energy's finite difference (tests). The visibility (which face a
pixel's ray meets) is not differentiated; inside the eroded mask it hardly changes. Rebuilding
Mitsuba's own ray-casting structure at every step instead made a refinement about 3 times as slow
(bench/FINDINGS.md, "A faster render").

Unknowns: h, one displacement per vertex along its starting normal n0 (mm), |h| <= `h_max_mm`. The
objective, minimised by projected Adam steps from h = 0:

    E(h) = mean_pixels (L - a s(h))^2 / mean(L)^2 + smooth |(I - A) h|^2 / n + magnitude |h|^2 / n

L the image's linear luminance at `recon.shading.ShadingTarget`'s pixels, s(h) the render, a its
best scale (in closed form; being the minimiser, its own derivative does not enter the gradient),
A the mesh's neighbour-averaging operator (trimesh's umbrella Laplacian), n the vertex count. The
smoothness weight was chosen on a design and a validation split, and Adam's step size (0.02 mm) on
the validation split; the size weight and the number of steps were tried on a few design cases and
kept (bench/FINDINGS.md, "Relief from the shading"). Larger steps (0.04, 0.08 mm) scored better
still on the validation split's procedural teeth, but at 0.08 the analytic bump of the tests is no
longer recovered, and at 0.04 the truth is no longer a fixed point: Adam moves every vertex by
about the step size whatever its gradient. A bound of 0.5 mm scored worse.

The render holds only the faces the pixels' rays meet at the start, grown by `RINGS` rings, since
the ray-casting structure is rebuilt at every step. The steps run on one Dr.Jit thread, so a
refinement is the same from run to run.

With several views (``two-view-relief``) the shading term is the mean of the views' terms, each
with its own scale a: every view's rays and LED are carried into the first camera's frame by the
rigid motion between the views, so one surface answers to every image. Its start (``base``) is
``two-view``'s surface (the default) or ``shading-pose``'s, whose candidate poses are then scored by
every view's shading (`reconstruct_two_view_relief`). On three validation splits (144 cases) the
second start gave nearer poses on the SSM-like teeth (a real crown the SSM never saw: 32 of 48 within
5 degrees, median 3.4, against 12 and 7.4) and the same shape on procedural teeth and SSM samples,
but a worse shape on that real crown (0.171 mm against 0.160, better in 8 of 48), so the default
stays; on the test suites its pose was nearer on procedural teeth only, and its shape worse on
the real crowns and SSM samples (bench/FINDINGS.md, "two-view-relief from the shading's pose").

With ``tilt_gain = g`` (an option, 0.5 by default, `TILT_GAIN`) the start is first turned about its
centroid by g times the shading's tilt estimate (`recon.shading.shading_tilt_estimate`: the minimum
of a quadratic fitted to the start's energies on a 3 x 3 grid of tilts `TILT_STEP_DEG` apart about
the camera's x and y axes; 9 energies, about 0.4 s). The outline hardly changes with a tilt, which
is most of the pose error left on SSM-like teeth; the estimate correlates with the start's true tilt
error (0.53 / 0.67 about x / y on 32 validation cases of SSM samples) but overshoots it, hence the
gain, 0.5 on two validation splits. There it brought more SSM-like cases within 5 degrees (22
against 20 of 32 on the split it was not chosen on, 24 against 18 on the other) at about the same
RMSD (-0.008 to +0.003 mm per kind), too little to move ``shading-relief``'s default then; on a
fourth split, fresh, and a rule fixed before it was run (the within-5 count up, no kind's paired
RMSD worse by 0.005 mm, no pose flip added), 21 against 17 of 48 cases within 5 degrees, paired RMSD
-0.002 / +0.000 / -0.001 mm on procedural teeth, SSM samples and an unseen real crown, the same two
flips, so it is the default (``tilt_gain = 0`` gives the relief alone). With
``two-view-relief`` (``base = "two-view"``) the primary's surface is turned in its camera's frame
and every other view sees it through the same motion; there the gain defaults to 0.5
(`TWO_VIEW_TILT_GAIN`): on two validation splits, the first fresh for it, the median rotation was
nearer on every kind of tooth (32 against 21 of 96 cases within 5 degrees) at the same RMSD (-0.003
to +0.002 mm per kind; bench/FINDINGS.md, "The tilt from the shading of the start"). With
``tilt_views = "all"`` the estimate reads every view's shading (the mean energy, each view seeing the
tilted surface through its motion from the primary camera); on a validation split it brought no
case nearer (12 against 13 of 48 within 5 degrees at gain 0.5, 12 at 0.75), so the primary view's
alone stays the default (`TILT_VIEW`; bench/FINDINGS.md, "The tilt from both views").

What the model leaves out (albedo variation, interreflection, the enamel's non-Lambertian lobe)
the relief will try to explain with geometry: a stained fissure is read as a deeper one. The bound
and the smoothness keep that in check; the validation split measures what is left.

References
----------
Horn BKP. Obtaining shape from shading information. In: The Psychology of Computer Vision, 1975.
Kingma DP, Ba J. Adam: a method for stochastic optimization. ICLR 2015.
Jakob W, Speierer S, Roussel N, et al. Dr.Jit: a just-in-time compiler for differentiable
rendering. ACM TOG 2022;41(4).
"""

from __future__ import annotations

import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, replace
from typing import Any

import cv2
import numpy as np
import trimesh

from recon.learned_prior import AUTO, LearnedPriorMethod, reconstruct_learned
from recon.method_registry import register_method
from recon.shading import ShadingTarget, shading_tilt_estimate, tilt_about
from recon.two_view import TwoViewMethod, _angle_deg, reconstruct_two_view, relative_motion
from synth.core.camera import Camera
from synth.core.errors import InputError
from synth.core.surface import Surface
from synth.mitsuba_env import choose_variant

__all__ = ["ReliefResult", "ShadingRelief", "DEFAULTS", "SIGMA_SCALE", "SIGMA_SCALES", "SIGMA_RELIEF_SLOPE",
           "SIGMA_RELIEF_REF_MM", "relief_sigma_factor", "POSE_REFIT_FROM",
           "PRIOR", "START_DEFAULTS", "OPTIONS", "TILT_GAIN", "TWO_VIEW_TILT_GAIN", "TILT_STEP_DEG",
           "TILT_VIEWS", "TILT_VIEW", "sigma_scale_for", "reconstruct_relief", "reconstruct_two_view_relief",
           "ShadingReliefMethod", "TwoViewReliefMethod"]

#: Rings of faces kept around those the pixels see (`ShadingRelief`).
RINGS = 3
#: The refinement's defaults (chosen on the validation split, bench/FINDINGS.md).
DEFAULTS = {"smooth": 0.03, "magnitude": 0.01, "h_max_mm": 0.3, "iterations": 100, "step_mm": 0.02}
#: The methods' ``sigma_scale`` (``learned-prior``'s option) for a prior file: the relief brings the
#: surface nearer the truth than the prior's posterior says; at 0.8, 61% / 92% (procedural) and
#: 73% / 95% (SSM samples) of the validation split's errors were within 1 / 2 sigma.
SIGMA_SCALE = 0.8
#: The default ``sigma_scale`` by the shipped prior a case used (``prior`` a name of
#: `recon.learned_prior.BUILTIN_PRIORS`); with ``prior = "auto"`` the chosen prior's (``pick``) or the
#: scales mixed by the classifier's probability (``blend``); `SIGMA_SCALE` for a prior file
#: (`sigma_scale_for`); times the relief's factor (`relief_sigma_factor`). A ``sigma_scale`` option
#: overrides both for every prior. Chosen with `SIGMA_RELIEF_SLOPE` on four validation splits pooled
#: (C, D and E: procedural teeth, SSM samples and a real crown the SSM never saw; a patient-like one:
#: one patient's contralateral crowns mirrored, `bench/mirror_crowns.py`; 184 cases per relief
#: method, 8 (method, population) groups) as the optimum of `bench/sigma_scales.py --fit-slope`: the
#: factor cut the loss left out by one split per group by a quarter against the pair alone; the
#: pair chosen on C, D and the patient-like split alone (0.91 / 0.61) did not carry to E
#: (bench/FINDINGS.md, "The sigma scale with patient-like crowns").
SIGMA_SCALES = {"builtin": 0.87, "builtin-ssm": 0.63}
#: The relief's factor on the default sigma: exp(SIGMA_RELIEF_SLOPE (r - SIGMA_RELIEF_REF_MM)), r the
#: relief's RMS displacement (mm). A case whose start the relief had to move further is farther from
#: the truth (Spearman 0.69 between r and the scale a case needs for 68% within 1 sigma, validation).
#: Not applied when a ``sigma_scale`` option is given.
SIGMA_RELIEF_SLOPE = 14.0
SIGMA_RELIEF_REF_MM = 0.075
#: The method's default ``refit_from`` (``shading-pose``'s option): the pose refit starts from the
#: candidate the shading chose, not from the silhouette fit's pose. On the validation split, with
#: either shipped prior, it scored better in 5 of 6 populations x priors (-0.011 to -0.001 mm; +0.0003
#: on the sixth) and brought the rotation nearer (bench/FINDINGS.md, "An unseen real crown").
POSE_REFIT_FROM = "alignment"
#: The relief methods' default ``prior`` (``learned-prior``'s option): the shipped prior of the
#: population the case looks like (`recon.learned_prior.AutoPrior`, mixed by the classifier's
#: probability). On the validation split (48 cases: procedural teeth, SSM samples, a real crown the
#: SSM never saw) ``shading-relief`` scored 0.198 mm against 0.212 with ``builtin`` and 0.220 with
#: ``builtin-ssm`` (better than ``builtin`` in 30 of 48), ``two-view-relief`` 0.190 against 0.202
#: and 0.215 (32 of 48); bench/FINDINGS.md, "A prior chosen per case".
PRIOR = "auto"
#: The default ``tilt_gain``: the share of the shading's tilt estimate (`recon.shading.shading_tilt_estimate`
#: on the start, `TILT_STEP_DEG`) applied to the start before the relief; 0 leaves the start as it is
#: (module docstring: chosen on two validation splits, checked on a third, made the default on a
#: fourth, fresh one).
TILT_GAIN = 0.5
#: ``two-view-relief``'s default ``tilt_gain`` with ``base = "two-view"`` (with ``"shading-pose"`` it is
#: `TILT_GAIN`, as `reconstruct_relief` runs).
TWO_VIEW_TILT_GAIN = 0.5
#: The step of the 3 x 3 tilt grid the estimate fits, deg.
TILT_STEP_DEG = 4.0
#: Whose shading the tilt estimate reads (``tilt_views``): the primary view's alone, or the mean
#: energy of every view the relief sees (each through its motion from the primary camera).
TILT_VIEWS = ("primary", "all")
TILT_VIEW = "primary"
#: ``shading-pose``'s options that the relief methods' start defaults differently (over the caller's).
START_DEFAULTS = {"prior": PRIOR, "sigma_scale": 1.0, "refit_from": POSE_REFIT_FROM}
#: What ``two-view-relief`` refines (`reconstruct_two_view_relief`), and its default.
BASES = ("two-view", "shading-pose")
BASE = "two-view"
#: ``two-view``'s own options, which ``base = "shading-pose"`` refuses.
TWO_VIEW_ONLY = ("shape", "poses", "joint_lambda2")


@dataclass(frozen=True)
class ReliefResult:
    """The refined surface and how it got there.

    Attributes
    ----------
    vertices : (n, 3) float64
        The displaced vertices (camera frame, mm), in the input's order; the faces are the input's.
    displacement_mm : (n,) float64
        h, along each vertex's starting normal.
    energy_start, energy_end : float
        The shading term of E (relative mean squared residual) at h = 0 and at the end.
    seconds : float
    energies : list of float
        The shading term at each step.
    """

    vertices: np.ndarray
    displacement_mm: np.ndarray
    energy_start: float
    energy_end: float
    seconds: float
    energies: list[float] = field(default_factory=list, repr=False)


def _check(*, smooth: float, magnitude: float, h_max_mm: float, iterations: int, step_mm: float) -> None:
    """Raise InputError unless the weights are >= 0, the bound and step > 0, the steps an integer >= 1."""
    numbers = (smooth, magnitude, h_max_mm, step_mm)
    if any(isinstance(x, bool) or not isinstance(x, (int, float)) for x in numbers) \
            or not (smooth >= 0 and magnitude >= 0 and h_max_mm > 0 and step_mm > 0) \
            or isinstance(iterations, bool) or not isinstance(iterations, int) or iterations < 1:
        raise InputError(f"relief: smooth {smooth!r}, magnitude {magnitude!r} (numbers >= 0), h_max_mm "
                         f"{h_max_mm!r}, step_mm {step_mm!r} (> 0), iterations {iterations!r} "
                         "(an integer >= 1)")


class ShadingRelief:
    """A surface, a shading target, and the differentiable render between them (module docstring).

    Parameters
    ----------
    vertices : (n, 3) float
        The surface in the camera frame, mm.
    faces : (m, 3) int
    target : recon.shading.ShadingTarget
        The image's pixels, luminance and LED.
    others : sequence of (ShadingTarget, (4, 4) float)
        Other views of the same surface: each one's target (in its own camera's frame) and the rigid
        motion from the first camera's frame into its own (`recon.two_view.relative_motion`). The
        shading term is then the mean of the views' terms, each with its own brightness scale.

    Raises
    ------
    InputError
        If Dr.Jit's LLVM backend (or CUDA) is not available (automatic differentiation needs it), or
        no pixel sees the surface.
    """

    def __init__(self, vertices: np.ndarray, faces: np.ndarray, target: ShadingTarget, *,
                 others: Sequence[tuple[ShadingTarget, np.ndarray]] = ()) -> None:
        variant = choose_variant("llvm_ad_rgb")       # the renderer's own choice (one variant a process)
        if "_ad_" not in variant:
            raise InputError(f"relief from the shading: Mitsuba runs as {variant}, which does not "
                             "differentiate; install Debian's libllvm19 (apt-get install libllvm19) or "
                             "set DRJIT_LIBLLVM_PATH so that llvm_ad_rgb can run")
        import drjit as dr
        import mitsuba as mi

        self._dr, self._mi = dr, mi
        self.v0 = np.asarray(vertices, dtype=np.float64)
        self.faces = np.asarray(faces, dtype=np.int64)
        mesh = trimesh.Trimesh(self.v0, self.faces, process=False)
        self.n0 = np.asarray(mesh.vertex_normals, dtype=np.float64)
        self.averaging = trimesh.smoothing.laplacian_calculation(mesh, equal_weight=True)
        # each view's rays, its LED and its luminance, carried into the first camera's frame
        views = []
        for view_target, motion in [(target, np.eye(4)), *others]:
            inverse = np.linalg.inv(np.asarray(motion, dtype=np.float64))
            directions = np.asarray(view_target.directions, dtype=np.float64) @ inverse[:3, :3].T
            origin = inverse[:3, 3]
            led = inverse[:3, :3] @ np.asarray(view_target.led, dtype=np.float64) + origin
            views.append((origin, directions, led, np.asarray(view_target.luminance, dtype=np.float64)))
        # the render holds only the part the pixels see (the faces their rays meet at the start, grown
        # by `RINGS` rings: the normals there are those of the whole surface), as the ray-casting
        # structure is rebuilt at every step; the rest keeps h = 0 but for the smoothness term
        surface = Surface(self.v0, self.faces)
        seen = np.zeros(len(self.faces), dtype=bool)
        for origin, directions, _, _ in views:
            _, hit_face, _ = surface.hits(np.broadcast_to(origin, directions.shape).copy(), directions)
            seen[hit_face[hit_face >= 0]] = True
        if not seen.any():
            raise InputError("relief from the shading: no pixel of the mask sees the surface; is it in the "
                             "camera frame of the image?")
        for _ in range(RINGS):
            near = np.zeros(len(self.v0), dtype=bool)
            near[self.faces[seen].ravel()] = True
            seen = near[self.faces].any(axis=1)
        self._used, local = np.unique(self.faces[seen], return_inverse=True)
        self._v0_used, self._n0_used = self.v0[self._used], self.n0[self._used]
        self._faces_used = local.reshape(-1, 3).astype(np.int64)
        self._face_flat = mi.UInt32(self._faces_used.ravel().astype(np.uint32))
        self._corner_index = [mi.UInt32(np.ascontiguousarray(self._faces_used[:, i], dtype=np.uint32))
                              for i in range(3)]
        self._hits: list | None = None
        self._rays = [(np.broadcast_to(origin, directions.shape).copy(), directions)
                      for origin, directions, _, _ in views]
        self._views = []
        for origin, directions, led, luminance in views:
            d = [np.ascontiguousarray(directions[:, i], dtype=np.float32) for i in range(3)]
            rays = mi.Ray3f(mi.Point3f(*(float(x) + 0.0 for x in origin)), mi.Vector3f(*d))   # no -0.0
            self._views.append((rays, mi.Float(luminance.astype(np.float32)), float(np.mean(luminance)) ** 2,
                                mi.Point3f(*(float(x) for x in led))))

    def _moved(self, h: np.ndarray) -> np.ndarray:
        """The used vertices displaced by h along their starting normals."""
        return self._v0_used + self._n0_used * np.asarray(h)[self._used, None]

    def _intersect(self, h: np.ndarray) -> None:
        """Which face each pixel's ray meets on the surface displaced by h (Open3D's ray cast, its
        ray-casting structure built for the displaced surface: a few milliseconds)."""
        mi = self._mi
        surface = Surface(self._moved(h), self._faces_used)
        self._hits = []
        for origins, directions in self._rays:
            _, face, _ = surface.hits(origins, directions)
            self._hits.append((mi.UInt32(np.maximum(face, 0).astype(np.uint32)), mi.Bool(face >= 0)))

    def _render(self, positions):
        """Per view, the predicted shading (a Dr.Jit Float per pixel) of the surface at `positions`
        (the used vertices, flat, camera frame), the faces the rays meet held (`_intersect`): the
        hit point by Moeller-Trumbore on that face, the vertex normals angle-weighted (as Mitsuba
        computes a mesh's) and interpolated with the hit's barycentric weights."""
        dr, mi = self._dr, self._mi
        points = dr.unravel(mi.Point3f, positions)
        corners = [dr.gather(mi.Point3f, points, f) for f in self._corner_index]
        face_normal = dr.normalize(dr.cross(corners[1] - corners[0], corners[2] - corners[0]))
        sums = [dr.zeros(mi.Float, len(self._used)) for _ in range(3)]
        for i in range(3):
            angle = dr.unit_angle(dr.normalize(corners[(i + 1) % 3] - corners[i]),
                                  dr.normalize(corners[(i + 2) % 3] - corners[i]))
            for axis in range(3):
                dr.scatter_add(sums[axis], face_normal[axis] * angle, self._corner_index[i])
        normals = dr.normalize(mi.Vector3f(*sums))
        out = []
        for (rays, _, _, led), (prim, valid) in zip(self._views, self._hits):
            index = [dr.gather(mi.UInt32, self._face_flat, 3 * prim + i) for i in range(3)]
            a, b, c = (dr.gather(mi.Point3f, points, j) for j in index)
            e1, e2 = b - a, c - a
            pvec = dr.cross(rays.d, e2)
            inverse = dr.rcp(dr.dot(e1, pvec))
            tvec = rays.o - a
            u = dr.dot(tvec, pvec) * inverse
            qvec = dr.cross(tvec, e1)
            v = dr.dot(rays.d, qvec) * inverse
            p = rays.o + rays.d * (dr.dot(e2, qvec) * inverse)
            n = dr.normalize(dr.gather(mi.Vector3f, normals, index[0]) * (1.0 - u - v)
                             + dr.gather(mi.Vector3f, normals, index[1]) * u
                             + dr.gather(mi.Vector3f, normals, index[2]) * v)
            to_led = led - p
            r2 = dr.squared_norm(to_led)
            out.append(dr.select(valid, dr.maximum(dr.dot(n, to_led), 0.0) / (dr.sqrt(r2) * r2), 0.0))
        return out

    def render(self, h: np.ndarray) -> list[np.ndarray]:
        """The unscaled predicted shading of every view's pixels (float64, 0 where the ray misses) on
        the surface displaced by h, the faces the rays meet found again."""
        self._intersect(h)
        positions = self._mi.Float(self._moved(h).astype(np.float32).ravel())
        return [np.asarray(s, dtype=np.float64) for s in self._render(positions)]

    def shading_energy(self, h: np.ndarray, *, gradient: bool = True,
                       intersect: bool = True) -> tuple[float, np.ndarray | None]:
        """The shading term of E at displacement h, and its gradient with respect to h.

        With ``intersect = False`` each ray keeps the face it met at the last intersection (the
        first call always intersects): the energy is then a smooth function of h, and a step costs
        no rebuild of the ray-casting structure."""
        dr, mi = self._dr, self._mi
        if intersect or self._hits is None:
            self._intersect(h)
        positions = mi.Float(self._moved(h).astype(np.float32).ravel())
        if gradient:
            dr.enable_grad(positions)
        energy = None
        for shading, (_, luminance, norm, _) in zip(self._render(positions), self._views):
            fixed = dr.detach(shading)
            scale = dr.sum(luminance * fixed) / dr.maximum(dr.sum(fixed * fixed), 1e-30)
            residual = luminance - scale * shading     # scale stays an array: no literal per step
            term = dr.mean(residual * residual) / (norm * len(self._views))
            energy = term if energy is None else energy + term
        value = float(energy[0])
        if not gradient:
            return value, None
        dr.backward(energy)
        g = np.asarray(dr.grad(positions), dtype=np.float64).reshape(-1, 3)
        out = np.zeros(len(self.v0))
        out[self._used] = np.einsum("ij,ij->i", g, self._n0_used)
        return value, out

    def refine(self, *, smooth: float = DEFAULTS["smooth"], magnitude: float = DEFAULTS["magnitude"],
               h_max_mm: float = DEFAULTS["h_max_mm"], iterations: int = DEFAULTS["iterations"],
               step_mm: float = DEFAULTS["step_mm"]) -> ReliefResult:
        """Projected Adam on E from h = 0 (module docstring); `step_mm` is Adam's step size.

        Raises
        ------
        InputError
            For a weight below 0, a bound or step not above 0, or fewer than 1 iteration.
        """
        _check(smooth=smooth, magnitude=magnitude, h_max_mm=h_max_mm, iterations=iterations, step_mm=step_mm)
        t0 = time.perf_counter()
        # one Dr.Jit thread: the gradient's scatter-adds and sums are then done in one order, and a
        # refinement is the same from run to run (with two threads the atomic float additions came
        # in varying order, and Adam's steps, which normalise each vertex's gradient, carried that
        # noise to 0.1 mm at a few vertices and 0.003 mm of RMSD)
        threads = self._dr.thread_count()
        self._dr.set_thread_count(1)
        try:
            n = len(self.v0)
            h = np.zeros(n)
            m1, m2 = np.zeros(n), np.zeros(n)
            beta1, beta2 = 0.9, 0.999
            energies = []
            for it in range(1, iterations + 1):
                energy, g = self.shading_energy(h)
                energies.append(energy)
                lap = h - self.averaging @ h
                g = g + (2.0 * smooth * (lap - self.averaging.T @ lap) + 2.0 * magnitude * h) / n
                m1 = beta1 * m1 + (1 - beta1) * g
                m2 = beta2 * m2 + (1 - beta2) * g * g
                step = step_mm * (m1 / (1 - beta1 ** it)) / (np.sqrt(m2 / (1 - beta2 ** it)) + 1e-12)
                h = np.clip(h - step, -h_max_mm, h_max_mm)
            end, _ = self.shading_energy(h, gradient=False)
        finally:
            self._dr.set_thread_count(threads)
        return ReliefResult(self.v0 + self.n0 * h[:, None], h, energies[0], end, time.perf_counter() - t0,
                            energies + [end])


#: The method's own options and the `ShadingRelief.refine` keywords they set.
OPTIONS = {"relief_smooth": "smooth", "relief_magnitude": "magnitude", "relief_h_max_mm": "h_max_mm",
           "relief_iterations": "iterations", "relief_step_mm": "step_mm"}


def _split(options: Mapping[str, Any]) -> tuple[dict[str, Any], dict[str, Any]]:
    """(every `ShadingRelief.refine` keyword, defaults filled in and checked; the other options)."""
    rest = dict(options)
    keywords = {**DEFAULTS, **{OPTIONS[name]: rest.pop(name) for name in list(rest) if name in OPTIONS}}
    try:
        _check(**keywords)
    except InputError as error:
        raise InputError(f"shading-relief options ({', '.join(OPTIONS)}): {error}") from None
    return keywords, rest


def _tilt_options(options: Mapping[str, Any],
                  default: float = TILT_GAIN) -> tuple[float, str, dict[str, Any]]:
    """(``tilt_gain``, `default` where not given, checked; ``tilt_views``, checked; the other options)."""
    rest = dict(options)
    gain = rest.pop("tilt_gain", default)
    if isinstance(gain, bool) or not isinstance(gain, (int, float)) or not 0.0 <= float(gain) <= 1.0:
        raise InputError(f"relief option tilt_gain: {gain!r}; expected a number from 0 (the start's tilt "
                         "kept) to 1 (the shading's whole tilt estimate applied)")
    views = rest.pop("tilt_views", TILT_VIEW)
    if views not in TILT_VIEWS:
        raise InputError(f"relief option tilt_views: {views!r}; expected one of {list(TILT_VIEWS)} (whose "
                         "shading the tilt estimate reads)")
    return float(gain), str(views), rest


def _tilted(result, info: dict[str, Any], target: ShadingTarget, gain: float,
            others: Sequence[tuple[ShadingTarget, np.ndarray]] = ()):
    """`result` turned by `gain` times the shading's tilt estimate of its surface about the surface's
    centroid (its pose composed with the same motion), the estimate reading `target` and `others`
    (each another view's target and the motion from the primary camera to it); `info` gets ``tilt``."""
    t0 = time.perf_counter()
    mesh = result.mesh
    x_deg, y_deg = shading_tilt_estimate(target, mesh.vertices, mesh.faces, step_deg=TILT_STEP_DEG,
                                         others=others)
    vertices, motion = tilt_about(mesh.vertices, gain * x_deg, gain * y_deg)
    info["tilt"] = {"estimate_x_deg": x_deg, "estimate_y_deg": y_deg, "gain": gain,
                    "applied_deg": motion.rotation_deg, "step_deg": TILT_STEP_DEG, "views": 1 + len(others)}
    pose = motion.compose(result.pose)
    info["pose"] = pose.matrix.tolist()
    info["timings"]["tilt"] = time.perf_counter() - t0
    return replace(result, mesh=trimesh.Trimesh(vertices, np.asarray(mesh.faces), process=False), pose=pose)


def reconstruct_relief(image: np.ndarray, camera: Camera, options: Mapping[str, Any], *, tooth: int | None,
                       oracle_mask: np.ndarray | None = None, prompt: tuple[float, float] | None = None,
                       other_views: Sequence[tuple[np.ndarray, Camera, np.ndarray, np.ndarray]] = ()):
    """``shading-relief`` on one image: ``shading-pose`` (`recon.learned_prior.reconstruct_learned`
    with ``align = "shading"``, ``refit_from`` defaulting to `POSE_REFIT_FROM`), then its output surface
    refined by `ShadingRelief` against the undistorted image inside the segmentation, the LED at the
    method's ``led_mm``.

    With ``tilt_gain`` above 0 the start is turned by that share of the shading's tilt estimate before
    the relief (module docstring; ``tilt`` in `info`, the pose composed with the turn).

    With `other_views` (each (image, Camera, oracle mask, (4, 4) motion from this camera's frame into
    its own), `recon.learned_prior.reconstruct_learned`'s), their shading also scores the candidate
    poses and enters the relief, each view seen through its motion (``two-view-relief`` with
    ``base = "shading-pose"``).

    Returns
    -------
    result : recon.reconstruction.Reconstruction
        With the refined mesh (the same vertices and faces, displaced).
    sigma : (n,) float64
        ``shading-pose``'s per-vertex standard deviation, mm, at ``sigma_scale`` (default: the prior's,
        `sigma_scale_for`, times `relief_sigma_factor` of the relief's RMS displacement).
    info : dict
        ``shading-pose``'s, with ``relief`` (energies, the largest and the RMS displacement, the
        settings) and its seconds in ``timings``.

    Raises
    ------
    InputError
        For an unknown or malformed option (the relief's or ``shading-pose``'s).
    """
    settings, rest = _split(options)
    gain, tilt_views, rest = _tilt_options(rest)
    given = "sigma_scale" in rest
    rest = {**START_DEFAULTS, **rest}
    targets: list[ShadingTarget] = []
    result, sigma, info = reconstruct_learned(image, camera, {**rest, "align": "shading"}, tooth=tooth,
                                              oracle_mask=oracle_mask, prompt=prompt,
                                              other_views=other_views, targets_out=targets)
    t = time.perf_counter()
    led = {"led_mm": rest["led_mm"]} if "led_mm" in rest else {}      # else ShadingTarget's nominal LED
    target = ShadingTarget(cv2.undistort(image, camera.K, camera.dist), result.mask, camera.K, **led)
    others = [(view_target, view[3]) for view_target, view in zip(targets, other_views)]
    if gain > 0:
        result = _tilted(result, info, target, gain, others if tilt_views == "all" else ())
        t += info["timings"]["tilt"]                       # the relief's own seconds exclude the tilt's
    result = _refined(result, info, target, others, settings, t)
    return result, _scaled(sigma, info, given, rest["sigma_scale"]), info


def sigma_scale_for(info: Mapping[str, Any]) -> float:
    """The relief methods' default ``sigma_scale`` for a case whose learned-prior step returned `info`
    (its ``prior``; with ``"auto"`` its ``prior_classes``, ``prior_probability``, ``prior_chosen``):
    `SIGMA_SCALES` of the named shipped prior; with ``"auto"`` the chosen one's (``pick``), or both
    mixed by the probability p of the second, (1 - p) s_0 + p s_1 (``blend``); `SIGMA_SCALE` for a
    prior file."""
    prior = info.get("prior")
    if prior != AUTO:
        return float(SIGMA_SCALES.get(str(prior), SIGMA_SCALE))
    if info.get("prior_chosen") is not None:
        return float(SIGMA_SCALES.get(info["prior_chosen"], SIGMA_SCALE))
    first, second = (float(SIGMA_SCALES.get(name, SIGMA_SCALE)) for name in info["prior_classes"])
    p = float(info["prior_probability"][info["prior_classes"][1]])
    return (1.0 - p) * first + p * second


def relief_sigma_factor(rms_displacement_mm: float) -> float:
    """The default sigma's factor for a case whose relief moved the surface by `rms_displacement_mm`
    (RMS over the vertices): exp(`SIGMA_RELIEF_SLOPE` (r - `SIGMA_RELIEF_REF_MM`))."""
    return float(np.exp(SIGMA_RELIEF_SLOPE * (float(rms_displacement_mm) - SIGMA_RELIEF_REF_MM)))


def _scaled(sigma: np.ndarray | None, info: dict[str, Any], given: bool, scale: float) -> np.ndarray | None:
    """`sigma` (computed at `scale`) after the relief: at the option's scale when `given`, else at
    `sigma_scale_for` times `relief_sigma_factor` of the relief in `info`; `info` gets the factor
    (``sigma_relief_factor``, 1 when given), the scale used and the mean sigma."""
    if sigma is None:
        return None
    factor = 1.0
    if not given:
        factor = relief_sigma_factor(info["relief"]["rms_displacement_mm"])
        scale = sigma_scale_for(info) * factor
        sigma = scale * np.asarray(sigma)
    info["sigma_relief_factor"] = factor
    info["sigma_scale"] = float(scale)
    info["sigma_mean_mm"] = float(np.mean(sigma))
    return sigma


def _refined(result, info: dict[str, Any], target: ShadingTarget, others: list, settings: dict[str, Any],
             t0: float):
    """`result` with its mesh refined by `ShadingRelief` (`info` gets ``relief`` and its seconds)."""
    mesh = result.mesh
    refined = ShadingRelief(mesh.vertices, mesh.faces, target, others=others).refine(**settings)
    info["relief"] = {"energy_start": refined.energy_start, "energy_end": refined.energy_end,
                      "max_displacement_mm": float(np.abs(refined.displacement_mm).max()),
                      "rms_displacement_mm": float(np.sqrt(np.mean(refined.displacement_mm ** 2))),
                      **({"views": 1 + len(others)} if others else {}), **settings}
    info["timings"]["relief"] = time.perf_counter() - t0
    return replace(result, mesh=trimesh.Trimesh(refined.vertices, np.asarray(mesh.faces), process=False))


@register_method("shading-relief")
class ShadingReliefMethod(LearnedPriorMethod):
    """``shading-relief``: ``shading-pose``, then a bounded relief refined by the shading (module
    docstring). Options: ``shading-pose``'s (``sigma_scale`` defaults to the prior's, `SIGMA_SCALES`,
    ``refit_from`` to `POSE_REFIT_FROM`), `OPTIONS` (``relief_smooth``, ``relief_magnitude``,
    ``relief_h_max_mm``, ``relief_iterations``, ``relief_step_mm``; defaults `DEFAULTS`) and
    ``tilt_gain`` (0 to 1, default `TILT_GAIN`) and ``tilt_views`` (`TILT_VIEWS`; one view: its own)."""

    name = "shading-relief"

    def check_options(self, options: Mapping[str, Any], *, tooth: int | None = None) -> None:
        _, rest = _split(options)
        _, _, rest = _tilt_options(rest)
        super().check_options({"prior": PRIOR, **rest, "align": "shading"}, tooth=tooth)

    def reconstruct(self, image: np.ndarray, camera: Camera, options: Mapping[str, Any], *, tooth: int | None,
                    oracle_mask: np.ndarray):
        return reconstruct_relief(image, camera, options, tooth=tooth, oracle_mask=oracle_mask)


def reconstruct_two_view_relief(primary: tuple[np.ndarray, Camera, np.ndarray],
                                others: Sequence[tuple[np.ndarray, Camera, np.ndarray]],
                                options: Mapping[str, Any], *, tooth: int | None,
                                views: Sequence[int | None] | None = None):
    """``two-view-relief``: a shape and pose for the primary view (``base``), then its surface refined
    by `ShadingRelief` against the shading of every view at once, each view's pixels and nominal LED
    carried into the primary camera's frame.

    ``base``:

    - ``"two-view"``: `recon.two_view.reconstruct_two_view` (one shape fitted to every view's
      outline, the poses tied by the known motion); each other view sees the surface through the
      pose the joint fit gave it. With ``tilt_gain`` above 0 (default `TWO_VIEW_TILT_GAIN`) the
      primary's surface is first turned by that share of the shading's tilt estimate (with
      ``tilt_views = "all"``, the estimate of every view's shading at once), and the other views see
      it turned through the same motion;
    - ``"shading-pose"``: ``shading-pose`` on the primary view (`reconstruct_relief`'s start), its
      candidate poses scored by the mean shading energy of every view, each other view seeing the
      candidate through the known motion between the cameras (`recon.two_view.relative_motion`), as
      it then sees the surface the relief refines.

    Returns
    -------
    result, sigma, info
        As `reconstruct_relief` (the result in the primary camera's frame).

    Raises
    ------
    InputError
        For an unknown or malformed option, or from ``two-view`` / ``shading-pose``.
    """
    settings, rest = _split(options)
    base, rest = _base(rest)
    if base == "shading-pose":
        return _relief_from_shading_pose(primary, others, {k: v for k, v in options.items() if k != "base"},
                                         tooth=tooth, views=views)
    gain, tilt_views, rest = _tilt_options(rest, TWO_VIEW_TILT_GAIN)
    given = "sigma_scale" in rest
    rest = {"prior": PRIOR, "sigma_scale": 1.0, **rest}
    fits: list = []
    result, sigma, info = reconstruct_two_view(primary, others, rest, tooth=tooth, views=views,
                                               fits_out=fits)
    t = time.perf_counter()
    image, camera, _ = primary
    target = ShadingTarget(cv2.undistort(image, camera.K, camera.dist), result.mask, camera.K)
    # each other view sees the primary's surface through the pose the joint fit gave it
    other_poses = [np.asarray(m, dtype=np.float64) for m in info.get("other_poses", [])]
    extra = []
    for (view_image, view_camera, _), fit, pose in zip(others, fits, other_poses):
        to_view = pose @ np.linalg.inv(result.pose.matrix)      # primary camera -> this view's camera
        view_target = ShadingTarget(cv2.undistort(view_image, view_camera.K, view_camera.dist), fit.mask,
                                    view_camera.K)
        extra.append((view_target, to_view))
    if gain > 0:
        # the primary's surface turned in its camera's frame; every other view sees the turned surface
        # through the same motion, so its pose turns with it
        result = _tilted(result, info, target, gain, extra if tilt_views == "all" else ())
        info["other_poses"] = [(to_view @ result.pose.matrix).tolist() for _, to_view in extra]
        t += info["timings"]["tilt"]
    info["base"] = base
    result = _refined(result, info, target, extra, settings, t)
    return result, _scaled(sigma, info, given, rest["sigma_scale"]), info


def _base(rest: Mapping[str, Any]) -> tuple[str, dict[str, Any]]:
    """(``base``, the other options) of ``two-view-relief``'s options (less the relief's), checked."""
    rest = dict(rest)
    base = rest.pop("base", BASE)
    if base not in BASES:
        raise InputError(f"two-view-relief option base: {base!r}; expected one of {list(BASES)}")
    if base == "shading-pose":
        for name in TWO_VIEW_ONLY:
            if name in rest:
                raise InputError(f"two-view-relief option {name}: it belongs to base = \"two-view\" (the "
                                 "joint silhouette fit); base = \"shading-pose\" takes shading-relief's "
                                 "options")
    return str(base), rest


def _relief_from_shading_pose(primary, others, options: Mapping[str, Any], *, tooth: int | None,
                              views: Sequence[int | None] | None):
    """`reconstruct_two_view_relief` with ``base = "shading-pose"``: `reconstruct_relief` on the
    primary view with the others through the cameras' motion."""
    if not others:
        raise InputError("two-view-relief needs at least one other view of the same tooth; none was given")
    image, camera, mask = primary
    motions = [relative_motion(camera, view_camera) for _, view_camera, _ in others]
    result, sigma, info = reconstruct_relief(image, camera, options, tooth=tooth, oracle_mask=mask,
                                             other_views=[(*v, m) for v, m in zip(others, motions)])
    info.update(base="shading-pose", views=list(views) if views is not None else [None] * (1 + len(others)),
                motion_rotation_deg=[_angle_deg(m[:3, :3]) for m in motions])
    return result, sigma, info


@register_method("two-view-relief")
class TwoViewReliefMethod(TwoViewMethod):
    """``two-view-relief`` (`reconstruct_two_view_relief`): reads the sample's other views. Options:
    ``two-view``'s (``sigma_scale`` defaults to the prior's, `SIGMA_SCALES`), `OPTIONS`, ``base`` and
    ``tilt_gain`` (default `TWO_VIEW_TILT_GAIN` with ``base = "two-view"``, `TILT_GAIN` with
    ``"shading-pose"``) and ``tilt_views`` (`TILT_VIEWS`, default `TILT_VIEW`)."""

    name = "two-view-relief"

    def check_options(self, options: Mapping[str, Any], *, tooth: int | None = None) -> None:
        _, rest = _split(options)
        base, rest = _base(rest)
        _, _, rest = _tilt_options(rest)
        if base == "shading-pose":
            LearnedPriorMethod().check_options({"prior": PRIOR, **rest, "align": "shading"}, tooth=tooth)
        else:
            super().check_options({"prior": PRIOR, **rest}, tooth=tooth)

    def reconstruct(self, primary: tuple[np.ndarray, Camera, np.ndarray],
                    others: Sequence[tuple[np.ndarray, Camera, np.ndarray]], options: Mapping[str, Any], *,
                    tooth: int | None, views: Sequence[int | None]):
        result, sigma, info = reconstruct_two_view_relief(primary, others, options, tooth=tooth, views=views)
        if sigma is None:
            raise InputError("two-view-relief needs a learned prior's sigma; shape = \"joint\" has none")
        return result, sigma, info
