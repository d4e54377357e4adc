import numpy as np
import pytest
import trimesh
from scipy.spatial.transform import Rotation

from recon.align import render_silhouette
from recon.shading import ShadingTarget, shading_energies
from recon.ssm.model import SSM, stability
from synth.core.camera import OV9734_K
from synth.core.color import srgb_encode
from synth.core.errors import InputError
from synth.core.transform import Similarity

SHAPE = (720, 1280)
CENTRE = np.array([0.0, 0.0, 40.0])
RADIUS = 5.0


def _analytic_sphere_image(centre=CENTRE, radius=RADIUS, led=(0.0, 0.0, 0.0), peak=0.6):
    """An sRGB image of a Lambertian sphere under a point light, computed in closed form per pixel
    (ray-sphere intersection), with the natural vignetting cos^4 of the sensor model."""
    ys, xs = np.mgrid[0:SHAPE[0], 0:SHAPE[1]]
    rays = np.linalg.solve(OV9734_K, np.c_[xs.ravel(), ys.ravel(), np.ones(xs.size)].T).T
    d = rays / np.linalg.norm(rays, axis=1, keepdims=True)
    dc = d @ centre
    disc = dc ** 2 - centre @ centre + radius ** 2
    hit = disc > 0
    t = dc[hit] - np.sqrt(disc[hit])
    p = d[hit] * t[:, None]
    n = (p - centre) / radius
    to_led = np.asarray(led) - p
    r2 = np.sum(to_led ** 2, axis=1)
    shading = np.zeros(len(d))
    shading[hit] = np.maximum(np.sum(n * to_led, axis=1), 0) / (np.sqrt(r2) * r2)
    cos = d[:, 2]
    linear = shading * cos ** 4
    linear *= peak / linear.max()
    gray = np.round(255 * srgb_encode(linear)).astype(np.uint8).reshape(SHAPE)
    return np.repeat(gray[:, :, None], 3, axis=2), hit.reshape(SHAPE), shading


def test_the_model_renders_a_sphere_as_the_analytic_lambertian_image():
    image, mask, shading = _analytic_sphere_image()
    target = ShadingTarget(image, mask, OV9734_K, led_mm=(0, 0, 0), exclude_brightest=0.0)
    sphere = trimesh.creation.icosphere(subdivisions=5, radius=RADIUS)
    vertices = np.asarray(sphere.vertices) + CENTRE
    rendered, hit = target.render(vertices, sphere.faces)
    assert hit.all()
    # against the closed form at the same pixels (both up to the same unknown factor)
    rays = target.directions / target.directions[:, 2:]
    px = np.round(rays @ OV9734_K.T)[:, :2].astype(int)
    exact = shading.reshape(SHAPE)[px[:, 1], px[:, 0]]
    ratio = rendered / exact
    assert np.abs(ratio / np.median(ratio) - 1).max() < 0.02
    # so the energy of the true sphere is 8-bit rounding and faceting; a sphere 0.5 mm off is not
    true = target.energy(vertices, sphere.faces)
    assert true < 0.01
    assert target.energy(vertices + [0.5, 0.0, 0.0], sphere.faces) > 5 * true


def _hemisphere() -> trimesh.Trimesh:
    # a sphere whose lower half is pressed flat onto z = 0: a dome over a flat disk, closed
    sphere = trimesh.creation.icosphere(subdivisions=4, radius=RADIUS)
    vertices = np.asarray(sphere.vertices).copy()
    vertices[:, 2] = np.maximum(vertices[:, 2], 0.0)
    return trimesh.Trimesh(vertices, sphere.faces, process=False)


def _toy_ssm(mesh: trimesh.Trimesh) -> SSM:
    v = np.asarray(mesh.vertices)
    sigma = np.full(len(v), 0.1)
    sigma_norm, weights = stability(sigma)
    return SSM(fdi=26, mean=v, modes=np.zeros((3 * len(v), 1)), variances=np.array([1.0]),
               faces=np.asarray(mesh.faces), sigma=sigma, sigma_norm=sigma_norm, weights=weights,
               z_th=0.0, l0_mm=float(np.linalg.norm(mesh.extents)), provenance={"test": True})


def test_the_shading_tells_a_dome_from_a_flat_face_that_give_the_same_outline():
    # a solid hemisphere seen dome first or flat face first: one circular outline, two shadings;
    # the image is the dome's (a sphere's, in closed form)
    hemisphere = _hemisphere()
    ssm = _toy_ssm(hemisphere)
    dome_first = Similarity(1.0, Rotation.from_rotvec([np.pi, 0, 0]).as_matrix(), CENTRE)  # +Z to camera
    flat_first = Similarity(1.0, np.eye(3), CENTRE)
    outlines = [render_silhouette(hemisphere.vertices, hemisphere.faces, OV9734_K, p, SHAPE)
                for p in (dome_first, flat_first)]
    iou = (outlines[0] & outlines[1]).sum() / (outlines[0] | outlines[1]).sum()
    assert iou > 0.98   # perspective: a sphere's outline lies a little in front of its equator
    image, mask, _ = _analytic_sphere_image(led=(3.0, 0.0, 0.0))
    target = ShadingTarget(image, mask, OV9734_K)
    energies = shading_energies(target, ssm, [flat_first, dome_first], levels=0)
    assert np.argmin(energies) == 1 and energies[0] > 3 * energies[1], energies


def test_shading_target_errors_name_what_was_expected():
    image, mask, _ = _analytic_sphere_image()
    with pytest.raises(InputError, match="expected"):
        ShadingTarget(image[:, :, 0], mask, OV9734_K)
    with pytest.raises(InputError, match="exclude_brightest"):
        ShadingTarget(image, mask, OV9734_K, exclude_brightest=0.7)
    tiny = np.zeros(SHAPE, bool)
    tiny[300:306, 600:606] = True
    with pytest.raises(InputError, match="usable pixels"):
        ShadingTarget(image, tiny, OV9734_K)


class _TiltEnergy:
    """A stand-in for a ShadingTarget whose energy is a known function of the tilt (about the camera's
    x and y axes through the centroid) that carries `reference` onto the given vertices."""

    def __init__(self, reference: np.ndarray, energy, frame: np.ndarray | None = None):
        self.reference = np.asarray(reference, dtype=np.float64)
        self.function = energy
        self.frame = Rotation.identity() if frame is None else Rotation.from_matrix(frame)
        self.calls = 0

    def energy(self, vertices, faces):
        self.calls += 1
        a = self.reference - self.reference.mean(axis=0)
        b = np.asarray(vertices) - np.asarray(vertices).mean(axis=0)
        rotation, _ = Rotation.align_vectors(b, a)
        # another view's camera sees the first camera's tilt T as F T F^-1 (F: its frame's rotation)
        x_deg, y_deg, _ = (self.frame.inv() * rotation * self.frame).as_euler("xyz", degrees=True)
        return self.function(x_deg, y_deg)


def _points():
    return np.random.default_rng(5).normal(size=(40, 3)) * [3.0, 2.0, 1.0] + [0.5, -0.3, 20.0]


def test_tilt_about_turns_the_surface_about_its_centroid():
    from recon.shading import tilt, tilt_about

    v = _points()
    turned, motion = tilt_about(v, 3.0, -2.0)
    np.testing.assert_allclose(turned.mean(axis=0), v.mean(axis=0), atol=1e-12)
    np.testing.assert_allclose(motion.apply(v), turned, atol=1e-12)
    np.testing.assert_allclose(tilt(3.0, -2.0),
                               Rotation.from_euler("xy", [3.0, -2.0], degrees=True).as_matrix())
    np.testing.assert_allclose(turned - turned.mean(axis=0), (v - v.mean(axis=0)) @ tilt(3.0, -2.0).T,
                               atol=1e-12)


def test_the_tilt_estimate_is_the_minimum_of_the_fitted_quadratic():
    from recon.shading import shading_tilt_estimate

    v = _points()
    # an exact quadratic: the 3 x 3 grid's fit is exact, its minimum the function's own (2.5, -1.5)
    target = _TiltEnergy(v, lambda x, y: (1.0 + (x - 2.5) ** 2 + 2.0 * (y + 1.5) ** 2
                                          + 0.5 * (x - 2.5) * (y + 1.5)))
    x, y = shading_tilt_estimate(target, v, None, step_deg=4.0)
    assert (x, y) == (pytest.approx(2.5, abs=1e-6), pytest.approx(-1.5, abs=1e-6)) and target.calls == 9
    # no minimum (a saddle): the grid's lowest tilt
    saddle = _TiltEnergy(v, lambda x, y: (x - 1.0) ** 2 - (y - 1.0) ** 2)
    assert shading_tilt_estimate(saddle, v, None, step_deg=4.0) == (pytest.approx(0.0, abs=1e-9),
                                                                   pytest.approx(-4.0, abs=1e-9))
    # a minimum more than 3 steps out: the grid's lowest tilt
    far = _TiltEnergy(v, lambda x, y: (x - 20.0) ** 2 + y ** 2)
    assert shading_tilt_estimate(far, v, None, step_deg=4.0) == (pytest.approx(4.0, abs=1e-9),
                                                                pytest.approx(0.0, abs=1e-9))
    with pytest.raises(InputError, match="tilt step"):
        shading_tilt_estimate(target, v, None, step_deg=0.0)


def test_the_tilt_estimate_of_two_views_is_the_minimum_of_their_mean_energy():
    from recon.shading import shading_tilt_estimate

    v = _points()
    motion = np.eye(4)
    motion[:3, :3] = Rotation.from_euler("yz", [25.0, 10.0], degrees=True).as_matrix()
    motion[:3, 3] = [4.0, -1.0, 2.0]
    seen = v @ motion[:3, :3].T + motion[:3, 3]           # the surface in the other camera's frame
    first = _TiltEnergy(v, lambda x, y: 1.0 + (x - 2.0) ** 2 + y ** 2)
    second = _TiltEnergy(seen, lambda x, y: 1.0 + x ** 2 + (y - 3.0) ** 2, frame=motion[:3, :3])
    # the mean of the two quadratics: its minimum halfway, (1, 1.5); every view rendered at each tilt
    x, y = shading_tilt_estimate(first, v, None, step_deg=4.0, others=[(second, motion)])
    assert (x, y) == (pytest.approx(1.0, abs=1e-6), pytest.approx(1.5, abs=1e-6))
    assert first.calls == 9 and second.calls == 9
    # the first view alone: its own minimum
    assert shading_tilt_estimate(first, v, None, step_deg=4.0) == (pytest.approx(2.0, abs=1e-6),
                                                                  pytest.approx(0.0, abs=1e-6))
    with pytest.raises(InputError, match="4x4"):
        shading_tilt_estimate(first, v, None, step_deg=4.0, others=[(second, motion[:3])])


def test_the_tilt_estimate_finds_a_rendered_surface_s_tilt():
    from recon.shading import shading_tilt_estimate, tilt_about
    from tests.recon.test_relief import _sphere, _target

    mesh = _sphere(bump_mm=0.6)
    truth, _ = tilt_about(mesh.vertices, 2.5, -1.5)
    target = _target(trimesh.Trimesh(truth, mesh.faces, process=False))
    x, y = shading_tilt_estimate(target, np.asarray(mesh.vertices), np.asarray(mesh.faces), step_deg=4.0)
    # within a quarter of the grid's step: the energy is an RMS, a cone near its zero, which the
    # quadratic only approximates
    assert abs(x - 2.5) < 1.0 and abs(y + 1.5) < 1.0
    # from the image's own surface: no tilt
    x0, y0 = shading_tilt_estimate(target, truth, np.asarray(mesh.faces), step_deg=4.0)
    assert abs(x0) < 0.5 and abs(y0) < 0.5
