"""Pose error, pose flips, registration error at the target, and alignment from any start: known answers."""

from dataclasses import replace

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from eval.alignment import align_similarity, rotation_between_deg
from eval.evaluation import evaluate, target_points
from synth.core.transform import Similarity
from synth.teeth.procedural import ProceduralSource


@pytest.fixture(scope="module")
def crown():
    return ProceduralSource().sample(26, 4).mesh


def _moved(mesh, transform: Similarity):
    out = mesh.copy()
    out.vertices = transform.apply(mesh.vertices)
    return out


def test_a_known_similarity_gives_its_pose_error_back(crown):
    rotation = Rotation.from_rotvec(np.radians(12.0) * np.array([0.3, -0.5, 0.81]) / np.linalg.norm(
        [0.3, -0.5, 0.81])).as_matrix()
    c = np.asarray(crown.center_mass)
    shift = np.array([0.6, -0.4, 0.3])
    # about the centroid, then shifted: the centroid lands `shift` away, the crown is 5% larger
    S = Similarity(1.05, rotation, c + shift - 1.05 * rotation @ c)
    result = evaluate(_moved(crown, S), crown, n_samples=8000)
    assert result.pose.rotation_deg == pytest.approx(12.0, abs=0.05)
    assert result.pose.translation_mm == pytest.approx(np.linalg.norm(shift), abs=0.01)
    assert result.pose.scale == pytest.approx(1.05, abs=1e-3)
    assert result.pose_flip is False and result.flip_deg < 1.0
    assert result.metrics.rmsd_mm < 0.01  # the local refinement undoes it
    assert result.placed.rmsd_mm > 0.3    # as placed, the error counts


def test_a_crown_turned_half_a_turn_about_its_axis_is_flagged(crown):
    c = np.asarray(crown.center_mass)
    half = Rotation.from_rotvec([0, 0, np.pi]).as_matrix()
    result = evaluate(_moved(crown, Similarity(1.0, half, c - half @ c)), crown, n_samples=8000)
    assert result.pose_flip is True and result.flip_deg > 150
    assert result.shape.rmsd_mm < 0.01              # the shape itself is perfect
    # the aligned score stays in the turned pose's basin, so it is worse than the shape's
    assert result.metrics.rmsd_mm > 5 * result.shape.rmsd_mm
    assert np.isfinite(result.registration.tre_mm).all()
    # the flag needs the other basin to fit the occlusal ROI better: the same alignments with the
    # global one scored worse there are no flip (flip_deg unchanged)
    worse = replace(result, shape=replace(result.shape, rmsd_mm=1.2 * result.metrics.rmsd_mm))
    assert worse.flip_deg == result.flip_deg and worse.pose_flip is False
    # a score that cannot be compared (NaN) hides nothing: the flag stays
    unknown = replace(result, shape=replace(result.shape, rmsd_mm=float("nan")))
    assert unknown.pose_flip is True


def test_an_offset_along_the_tooth_axis_is_the_registration_error_at_every_target(crown):
    result = evaluate(_moved(crown, Similarity(1.0, np.eye(3), np.array([0.0, 0.0, 0.3]))), crown,
                      n_samples=8000)
    assert result.registration.tre_centroid_mm == pytest.approx(0.3, abs=0.02)
    assert result.registration.tre_cusps_mm == pytest.approx(0.3, abs=0.02)
    assert result.registration.axis_error_deg < 0.2
    assert result.pose.translation_mm == pytest.approx(0.3, abs=0.01)


def test_drill_targets_lie_inside_the_crown_under_its_cusps(crown):
    targets = target_points(crown)
    assert targets.shape == (5, 3)
    assert np.allclose(targets[0], crown.center_mass)
    assert crown.contains(targets).all()
    top = np.asarray(crown.vertices)[:, 2].max()
    assert np.all(targets[1:, 2] < top - 3.5)


@pytest.mark.parametrize("fdi", [16, 36])
def test_the_global_alignment_finds_another_shape_from_any_start(sjtu_ssm_dir, sjtu_crowns_dir, fdi):
    from recon.methods_builtin import resolve_ssm
    from synth.teeth.sources import source_from_spec

    mean = resolve_ssm("sjtu", fdi).mesh()
    real = source_from_spec(f"ios:{sjtu_crowns_dir}?frame=arch").sample(fdi, 0).mesh
    reference = align_similarity(mean, real)  # from the tooth frames, where both already are
    rng = np.random.default_rng(fdi)
    for angle_deg, offset_mm in ((180.0, 50.0), (120.0, 25.0), (0.0, 30.0)):
        axis = rng.normal(size=3)
        R = Rotation.from_rotvec(np.radians(angle_deg) * axis / np.linalg.norm(axis)).as_matrix()
        move = Similarity(1.0, R, offset_mm * np.array([0.6, 0.8, 0.0]))
        found = align_similarity(_moved(mean, move), real)
        # the same fit as from the right frames: undo `move`, then the reference alignment
        combined = found.transform.compose(move)
        assert rotation_between_deg(combined.rotation, reference.transform.rotation) < 3.0, angle_deg
        assert found.rmse_mm < 1.1 * reference.rmse_mm + 0.02
