"""bench/highlight_map.py: the mirror angles on an analytic sphere, and the per-sample measures on a
sample folder whose every map is known."""

from __future__ import annotations

import json

import numpy as np
import pytest

from bench.highlight_map import MIRROR_DEG, RIM_DEG, main, mirror_angles, sample_stats
from synth.core.camera import Camera
from synth.core.dataset import SampleFile, encode
from synth.core.errors import InputError

CENTRE = np.array([0.4, -0.3, 20.0])
RADIUS = 4.0


def _sphere(rays: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Ray-sphere intersection (the nearer root) along normalised coordinates: hit, depth, normal."""
    d = np.c_[rays, np.ones(len(rays))]
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    b = d @ CENTRE
    disc = b ** 2 - CENTRE @ CENTRE + RADIUS ** 2
    hit = disc > 0
    t = b - np.sqrt(np.where(hit, disc, 0.0))
    points = d * t[:, None]
    return hit, points[:, 2], (points - CENTRE) / RADIUS


def test_colocated_led_reads_the_law_of_sines_angle():
    # LED at the camera: h = v, and on a sphere the angle between the normal and the view direction
    # follows from the triangle camera-centre-point: sin(angle) = |c| sin(theta) / R, theta the angle
    # of the ray from the direction to the centre
    rng = np.random.default_rng(0)
    rays = CENTRE[:2] / CENTRE[2] + rng.uniform(-0.2, 0.2, size=(4000, 2))
    hit, depth, normals = _sphere(rays)
    rays, depth, normals = rays[hit], depth[hit], normals[hit]
    n_h, n_v = mirror_angles(depth, normals * 3.0, rays, np.zeros(3))   # the normals' length is ignored
    d = np.c_[rays, np.ones(len(rays))]
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    theta = np.arccos(np.clip(d @ CENTRE / np.linalg.norm(CENTRE), -1, 1))
    expected = np.degrees(np.arcsin(np.clip(np.linalg.norm(CENTRE) * np.sin(theta) / RADIUS, -1, 1)))
    assert len(rays) > 1000
    np.testing.assert_allclose(n_v, expected, atol=1e-5)
    np.testing.assert_allclose(n_h, n_v, atol=1e-9)


def test_an_offset_led_is_mirrored_where_the_normal_bisects_view_and_light():
    # a point of the sphere and an LED placed on the view direction reflected about its normal:
    # there n.h is 0; a point beside it is not at the mirror
    n0 = np.array([0.3, -0.2, -1.0]) / np.linalg.norm([0.3, -0.2, -1.0])
    p = CENTRE + RADIUS * n0
    v = -p / np.linalg.norm(p)
    led = p + 7.0 * (2 * (n0 @ v) * n0 - v)
    n1 = np.array([-0.5, 0.3, -1.0]) / np.linalg.norm([-0.5, 0.3, -1.0])
    q = CENTRE + RADIUS * n1
    rays = np.stack([p[:2] / p[2], q[:2] / q[2]])
    n_h, n_v = mirror_angles(np.array([p[2], q[2]]), np.stack([n0, n1]), rays, led)
    assert n_h[0] == pytest.approx(0.0, abs=1e-5)
    assert n_v[0] == pytest.approx(np.degrees(np.arccos(n0 @ v)), abs=1e-9)
    assert n_h[1] > 10.0


def _write_sample(folder, *, clip_centre: bool = False):
    """A 160x120 sample of the sphere with the LED at the camera: diffuse grey, a specular lobe at the
    mirror (n.h <= 5 deg), highlight.png = the rim (n.v >= 70) and the lobe's core (n.h <= 5)."""
    w, h = 160, 120
    K = np.array([[200.0, 0, 79.5], [0, 200.0, 59.5], [0, 0, 1]])
    camera = Camera(w, h, K, np.zeros(5), np.eye(4))
    u, vv = np.meshgrid(np.arange(w, dtype=float), np.arange(h, dtype=float))
    rays = np.c_[(u.ravel() - K[0, 2]) / K[0, 0], (vv.ravel() - K[1, 2]) / K[1, 1]]
    hit, depth, normals = _sphere(rays)
    _, n_v = mirror_angles(np.where(hit, depth, 1.0), np.where(hit[:, None], normals, [0, 0, -1]), rays,
                           np.zeros(3))
    core = hit & (n_v <= 5.0)
    rim = hit & (n_v >= 70.0)
    diffuse = np.full((h * w, 3), 100, np.uint8)
    image = diffuse.copy()
    image[core] = 200
    if clip_centre:
        image[core & (n_v <= 2.0)] = 255
    files = {SampleFile.IMAGE: image.reshape(h, w, 3), SampleFile.DIFFUSE: diffuse.reshape(h, w, 3),
             SampleFile.HIGHLIGHT: ((core | rim) * 255).astype(np.uint8).reshape(h, w),
             SampleFile.MASK: (hit * 255).astype(np.uint8).reshape(h, w),
             SampleFile.DEPTH: np.where(hit, depth, 0.0).astype(np.float32).reshape(h, w),
             SampleFile.NORMALS: np.where(hit[:, None], normals, 0.0).astype(np.float32).reshape(h, w, 3),
             SampleFile.SCENE: {"light": {"offset_mm": [0.0, 0.0, 0.0]}}}
    folder.mkdir(parents=True)
    for name, value in files.items():
        (folder / name).write_bytes(encode(name, value))
    camera.save(folder / SampleFile.CAMERA)
    mirror = hit & (n_v <= MIRROR_DEG)
    return {"tooth": int(hit.sum()), "core": int(core.sum()), "rim": int(rim.sum()),
            "mirror": int(mirror.sum()),
            "clipped": int((core & (n_v <= 2.0)).sum()) if clip_centre else 0}


def test_sample_stats_count_the_mirror_and_the_rim_of_a_known_sample(tmp_path):
    counts = _write_sample(tmp_path / "ds" / "samples" / "000000")
    stats = sample_stats(tmp_path / "ds" / "samples" / "000000")
    marked = counts["core"] + counts["rim"]
    assert counts["core"] > 20 and counts["rim"] > 100 and counts["mirror"] > counts["core"]
    assert stats["tooth_px"] == counts["tooth"]
    assert stats["marked_share"] == pytest.approx(marked / counts["tooth"])
    assert stats["marked_at_mirror"] == pytest.approx(counts["core"] / marked)   # the rim is far from it
    assert stats["marked_on_rim"] == pytest.approx(counts["rim"] / marked)       # 70 deg is past RIM_DEG
    assert RIM_DEG <= 70.0
    assert stats["mirror_recall"] == pytest.approx(counts["core"] / counts["mirror"])
    assert stats["specular_on_marked"] == pytest.approx(1.0)
    assert stats["peaks_n_h_median_deg"] <= 5.0 and stats["peaks_marked"] == 1.0
    assert stats["clipped_share"] == 0.0


def test_clipped_pixels_are_not_peaks(tmp_path):
    counts = _write_sample(tmp_path / "s", clip_centre=True)
    stats = sample_stats(tmp_path / "s")
    assert counts["clipped"] > 0
    assert stats["clipped_share"] == pytest.approx(counts["clipped"] / counts["tooth"])
    # the peaks come from the unclipped part of the lobe's core, 2-5 deg from the mirror
    assert 2.0 <= stats["peaks_n_h_median_deg"] <= 5.0


def _manifest(root, ids):
    """A manifest recording `ids` as complete samples (the reader checks ids and file names only)."""
    lines = [json.dumps({"id": i, "files": {SampleFile.IMAGE: "0" * 64}}) for i in ids]
    (root / "manifest.jsonl").write_text("".join(line + "\n" for line in lines))


def test_main_reads_the_manifests_samples_and_refuses_a_photo(tmp_path):
    for i in ("000000", "000001", "000002"):
        _write_sample(tmp_path / "ds" / "samples" / i)
    _manifest(tmp_path / "ds", ["000000", "000001"])         # 000002 is not recorded: not complete
    out = tmp_path / "out.json"
    assert main(["--dataset", str(tmp_path / "ds"), "--out", str(out)]) == 0
    report = json.loads(out.read_text())
    assert report["summary"]["n"] == 2 and [r["sample"][-6:] for r in report["rows"]] == ["000000", "000001"]
    assert report["summary"]["specular_on_marked"] == pytest.approx(1.0)
    photo = tmp_path / "photo" / "samples" / "000000"
    _write_sample(photo)
    _manifest(tmp_path / "photo", ["000000"])
    (photo / SampleFile.DEPTH).unlink()
    with pytest.raises(InputError, match="depth.exr"):
        sample_stats(photo)
    with pytest.raises(SystemExit):
        main(["--dataset", str(tmp_path / "photo"), "--out", str(tmp_path / "x.json")])
    assert not (tmp_path / "x.json").exists()


def test_a_folder_without_a_manifest_is_named(tmp_path, capsys):
    _write_sample(tmp_path / "ds" / "samples" / "000000")
    with pytest.raises(SystemExit):
        main(["--dataset", str(tmp_path / "ds"), "--out", str(tmp_path / "x.json")])
    assert "no manifest.jsonl" in capsys.readouterr().err
