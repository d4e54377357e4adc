import json

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from synth.canvas import distortion_maps, mitsuba_sensor, pixel_rays, remap, undistorted_canvas
from synth.core.camera import OV9734_K, Camera, look_at, paper_view, random_view, view2_rotation
from synth.core.errors import InputError

# The paper's printed view-2 matrix ("Generalization validation"), minus signs lost in extraction.
PRINTED_VIEW2 = np.array([[0.992403, 0.094089, 0.079256, 0.892194],
                          [0.087155, 0.992403, 0.086824, 22.886920],
                          [0.086824, 0.079256, 0.993065, 33.172169]])


def test_view2_matches_the_printed_magnitudes():
    R = view2_rotation()
    assert np.allclose(np.abs(R), PRINTED_VIEW2[:, :3], atol=2e-6)
    centre = Camera.ov9734(paper_view(2)).position
    assert np.allclose(np.abs(centre), PRINTED_VIEW2[:, 3], atol=2e-6)
    assert np.allclose(Camera.ov9734(paper_view(1)).position, [0, 20, 35])



def test_view2_rotation_at_another_turn_is_the_same_three_turns():
    assert np.allclose(view2_rotation(0.0), np.eye(3))
    assert np.allclose(view2_rotation(5.0), view2_rotation())
    # Ry(-a) Rz(-a) Rx(-a) in fixed axes = scipy's extrinsic "xzy" sequence
    for a in (2.0, 15.0):
        expected = Rotation.from_euler("xzy", [-a, -a, -a], degrees=True).as_matrix()
        assert np.allclose(view2_rotation(a), expected, atol=1e-12)
    # a wider turn moves the camera centre further from view 1's
    gaps = [np.linalg.norm(view2_rotation(a) @ [0, 20, 35] - np.array([0, 20, 35])) for a in (5, 10, 15)]
    assert gaps[0] < gaps[1] < gaps[2]

def test_look_at_puts_the_target_on_the_optical_axis():
    T = look_at((3.0, 20.0, 35.0), (1.0, -1.0, 0.5))
    cam = Camera.ov9734(T)
    assert np.allclose(cam.project(np.array([[1.0, -1.0, 0.5]]), distort=False), OV9734_K[:2, 2])
    assert np.allclose(cam.position, (3, 20, 35))
    # image up (-y) points towards world +Z
    up_in_camera = T[:3, :3] @ np.array([0, 0, 1.0])
    assert up_in_camera[1] < 0


def test_undistort_pixels_inverts_opencv_projection_in_the_corners():
    cam = Camera.ov9734(np.eye(4))
    pixels = np.array([[0.0, 0.0], [1279.0, 0.0], [0.0, 719.0], [1279.0, 719.0], [640.0, 360.0]])
    rays = np.c_[cam.undistort_pixels(pixels), np.ones(len(pixels))] * 30.0
    assert np.abs(cam.project(rays) - pixels).max() < 1e-3


def test_distortion_maps_send_each_pixel_to_its_rays_canvas_position():
    cam = Camera.ov9734(paper_view(1))
    canvas = undistorted_canvas(cam)
    map_x, map_y = distortion_maps(cam, canvas)
    rng = np.random.default_rng(0)
    uv = np.c_[rng.integers(0, cam.width, 200), rng.integers(0, cam.height, 200)].astype(float)
    rays = np.c_[cam.undistort_pixels(uv), np.ones(len(uv))] * 40.0
    # project the same camera-frame points onto the canvas pinhole with OpenCV
    on_canvas, _ = cv2.projectPoints(rays.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), canvas.K, None)
    got = np.c_[map_x[uv[:, 1].astype(int), uv[:, 0].astype(int)], map_y[uv[:, 1].astype(int), uv[:, 0].astype(int)]]
    assert np.abs(got - on_canvas.reshape(-1, 2)).max() < 1e-3
    # and the canvas holds every ray
    assert map_x.min() >= 0 and map_y.min() >= 0
    assert map_x.max() <= canvas.width - 1 and map_y.max() <= canvas.height - 1


def test_nearest_remap_keeps_integer_labels():
    cam = Camera.ov9734(np.eye(4))
    canvas = undistorted_canvas(cam)
    labels = np.zeros((canvas.height, canvas.width), np.uint16)
    labels[:, canvas.width // 2:] = 26
    out = remap(labels, distortion_maps(cam, canvas), nearest=True)
    assert out.dtype == np.uint16 and set(np.unique(out)) == {0, 26}


def test_camera_json_round_trip(tmp_path):
    cam = Camera.ov9734(paper_view(2))
    cam.save(tmp_path / "camera.json")
    data = json.loads((tmp_path / "camera.json").read_text())
    assert data["units"] == "mm" and data["model"] == "opencv" and len(data["dist"]) == 5
    back = Camera.load(tmp_path / "camera.json")
    assert np.array_equal(back.T_cam_world, cam.T_cam_world) and np.array_equal(back.K, cam.K)


@pytest.mark.parametrize("change, message", [
    (lambda d: d.pop("K"), "missing field"),
    (lambda d: d.update(width=12.5), "'width' is 12.5"),
    (lambda d: d.update(dist=[0.1, 0.2]), "'dist' has shape \\(2,\\), expected \\(5,\\)"),
    (lambda d: d.update(K=[[700, 1, 640], [0, 700, 360], [0, 0, 1]]), "'K' must be"),
    (lambda d: d.update(T_cam_world=np.diag([2.0, 1, 1, 1]).tolist()), "rigid transform"),
    (lambda d: d.update(units="m"), "units 'm'"),
    (lambda d: d.update(model="fisheye"), "model 'fisheye'"),
])
def test_bad_camera_json_names_the_field(tmp_path, change, message):
    data = Camera.ov9734(paper_view(1)).to_dict()
    change(data)
    (tmp_path / "camera.json").write_text(json.dumps(data))
    with pytest.raises(InputError, match=message):
        Camera.load(tmp_path / "camera.json")


def test_camera_json_that_is_not_json_is_named(tmp_path):
    (tmp_path / "camera.json").write_text("{")
    with pytest.raises(InputError, match="not valid JSON"):
        Camera.load(tmp_path / "camera.json")
    with pytest.raises(InputError, match="does not exist"):
        Camera.load(tmp_path / "none.json")


def test_random_views_stay_in_their_cone_and_repeat_per_seed():
    nominal = paper_view(1)
    eye0 = Camera.ov9734(nominal).position
    angles = []
    for seed in range(50):
        T = random_view(nominal, rng=np.random.default_rng(seed), cone_deg=10.0, roll_deg=5.0)
        eye = Camera.ov9734(T).position
        cos = eye @ eye0 / np.linalg.norm(eye) / np.linalg.norm(eye0)
        angles.append(np.degrees(np.arccos(np.clip(cos, -1, 1))))
        # still looking at the origin
        assert np.linalg.norm(Camera.ov9734(T).project(np.zeros((1, 3)), distort=False) - OV9734_K[:2, 2]) < 1e-6
    assert max(angles) <= 10.0 + 1e-9 and max(angles) > 5.0
    a = random_view(nominal, rng=np.random.default_rng(3), cone_deg=10.0)
    b = random_view(nominal, rng=np.random.default_rng(3), cone_deg=10.0)
    assert np.array_equal(a, b)
    with pytest.raises(InputError, match="cone_deg"):
        random_view(nominal, rng=np.random.default_rng(0), cone_deg=120)


def test_bad_views_and_poses_are_refused():
    with pytest.raises(InputError, match="expected 1 or 2"):
        paper_view(3)
    with pytest.raises(InputError, match="coincide"):
        look_at((0, 0, 0), (0, 0, 0))
    with pytest.raises(InputError, match="parallel to up"):
        look_at((0, 0, 10), (0, 0, 0))


@pytest.mark.slow
def test_a_mitsuba_render_through_the_recipe_matches_opencv_projection():
    from synth.mitsuba_env import choose_variant

    choose_variant()
    import mitsuba as mi
    from scipy import ndimage

    cam = Camera.ov9734(paper_view(2))
    canvas = undistorted_canvas(cam)
    sensor = mitsuba_sensor(canvas, cam.T_cam_world)
    points = np.array([[0, 0, 0], [6, 0, 0], [-6, 3, 0], [4, -5, 2], [-9, 5, -2], [9, -7, 0]], float)
    shapes = {f"s{i}": {"type": "sphere", "center": p.tolist(), "radius": 0.2,
                        "emitter": {"type": "area", "radiance": {"type": "rgb", "value": 1.0}}}
              for i, p in enumerate(points)}
    scene = mi.load_dict({
        "type": "scene", "integrator": {"type": "direct"},
        "sensor": {"type": "perspective", "fov": sensor["fov"], "fov_axis": "x",
                   "principal_point_offset_x": sensor["principal_point_offset_x"],
                   "principal_point_offset_y": sensor["principal_point_offset_y"],
                   "to_world": mi.ScalarTransform4f(sensor["to_world"]),
                   "film": {"type": "hdrfilm", "width": canvas.width, "height": canvas.height,
                            "rfilter": {"type": "box"}},
                   "sampler": {"type": "independent", "sample_count": 16}},
        **shapes})
    image = remap(np.asarray(mi.render(scene))[..., 0].astype(np.float32), distortion_maps(cam, canvas))
    labels, n = ndimage.label(image > 0.05)
    assert n == len(points)
    centres = np.array(ndimage.center_of_mass(image, labels, range(1, n + 1)))[:, ::-1]
    expected = cam.project(points)
    error = np.array([np.linalg.norm(centres - p, axis=1).min() for p in expected])
    assert error.max() < 0.1, error


def test_pixel_rays_are_the_undistorted_pixel_grid_computed_once_per_intrinsics():
    camera = Camera.ov9734(paper_view(1))
    v, u = np.mgrid[0:camera.height, 0:camera.width]
    expected = camera.undistort_pixels(np.c_[u.ravel(), v.ravel()].astype(np.float64))
    rays = pixel_rays(camera)
    np.testing.assert_array_equal(rays, expected)
    assert not rays.flags.writeable
    assert pixel_rays(Camera.ov9734(paper_view(2))) is rays          # another pose, the same rays
    other = Camera.ov9734(paper_view(1))
    other.dist[0] += 0.01
    changed = pixel_rays(other)
    assert changed is not rays and np.abs(changed - rays).max() > 1e-4
