import numpy as np
import pytest
import trimesh
from scipy.spatial.transform import Rotation

from eval.alignment import _problem, align_similarity, icp, lm_icp, refine_similarity, rigid_icp
from synth.core.errors import InputError
from synth.core.surface import surface_of
from synth.core.transform import Similarity


def _asymmetric_shape():
    """An ellipsoid (6 x 4 x 2 mm) with two bumps of different size: no symmetry left."""
    body = trimesh.creation.icosphere(subdivisions=4)
    body.apply_scale((3.0, 2.0, 1.0))
    bump1 = trimesh.creation.icosphere(subdivisions=3, radius=0.8)
    bump1.apply_translation((2.0, 0.5, 0.8))
    bump2 = trimesh.creation.icosphere(subdivisions=3, radius=0.5)
    bump2.apply_translation((-1.5, -1.0, 0.6))
    return trimesh.util.concatenate([body, bump1, bump2])


def _real_crown(sjtu_crowns_dir):
    mesh = trimesh.load(sjtu_crowns_dir / "Ref_Mesh_Tag=0_FDI=26.obj", process=False)
    mesh.vertices -= mesh.centroid
    return mesh


def _bumpy_ellipsoid_pair():
    """(ground truth, prediction): an ellipsoid and a bumpy copy of it turned by 10.8 deg and shifted,
    whose trimmed ICP objective is flat near the optimum."""
    gt = trimesh.creation.icosphere(subdivisions=4, radius=5.0)
    gt.vertices *= [1.0, 0.8, 0.6]
    pred = gt.copy()
    v = pred.vertices
    pred.vertices = v * (1 + 0.1 * np.sin(2 * v[:, [0]] + 1) * np.cos(1.5 * v[:, [1]]))
    pred.vertices = pred.vertices @ Rotation.from_rotvec([0.1, 0.15, 0.05]).as_matrix().T + [0.3, -0.2, 0.1]
    return gt, pred


@pytest.mark.parametrize("euler_deg", [(25, -10, 40), (0, 0, 170), (160, 20, -30)])
def test_icp_recovers_a_known_similarity_of_an_analytic_shape(euler_deg):
    target = _asymmetric_shape()
    true = Similarity(1.2, Rotation.from_euler("xyz", euler_deg, degrees=True).as_matrix(),
                      np.array([3.0, -2.0, 5.0]))
    source = target.copy()
    source.vertices = true.apply(target.vertices)
    found = align_similarity(source, target, n_samples=3000)
    error = np.linalg.norm(found.transform.apply(source.vertices) - target.vertices, axis=1)
    assert error.max() < 0.01
    assert found.transform.scale == pytest.approx(1 / 1.2, rel=1e-4)
    assert found.converged


def test_icp_recovers_known_similarity_of_real_crown_to_0_01_mm(sjtu_crowns_dir):
    target = _real_crown(sjtu_crowns_dir)
    true = Similarity(0.9, Rotation.from_euler("zyx", (120, 15, -20), degrees=True).as_matrix(),
                      np.array([-4.0, 1.0, 2.5]))
    source = target.copy()
    source.vertices = true.apply(target.vertices)
    found = align_similarity(source, target)
    error = np.linalg.norm(found.transform.apply(source.vertices) - target.vertices, axis=1)
    assert error.max() < 0.01


def test_rigid_alignment_keeps_scale_one():
    target = _asymmetric_shape()
    source = target.copy()
    source.apply_scale(1.1)
    found = align_similarity(source, target, scale=False, n_samples=2000)
    assert found.transform.scale == pytest.approx(1.0, abs=1e-9)


def test_similarity_matrix_round_trip_and_composition():
    a = Similarity(2.0, Rotation.from_euler("z", 30, degrees=True).as_matrix(), np.array([1.0, 2, 3]))
    b = Similarity.from_matrix(a.matrix)
    assert b.scale == pytest.approx(2.0) and np.allclose(b.rotation, a.rotation)
    assert a.rotation_deg == pytest.approx(30.0)
    p = np.random.default_rng(0).normal(size=(5, 3))
    assert np.allclose(a.compose(b).apply(p), a.apply(b.apply(p)))


def test_alignment_input_errors():
    box = trimesh.creation.box()
    with pytest.raises(InputError, match="trim_fraction"):
        align_similarity(box, box, trim_fraction=0.6)
    with pytest.raises(InputError, match="ground-truth mesh has no faces"):
        align_similarity(box, trimesh.Trimesh())
    with pytest.raises(InputError, match="predicted mesh has no faces"):
        align_similarity(trimesh.Trimesh(), box)
    with pytest.raises(InputError, match="expected \\(n>=3, 3\\)"):
        align_similarity(np.zeros((2, 3)), box)
    with pytest.raises(InputError, match="non-finite"):
        align_similarity(np.full((5, 3), np.nan), box)


def test_accelerated_icp_reaches_plain_icps_fixed_point_in_fewer_iterations():
    # a small known similarity (ICP's basin) of the analytic shape, from the identity
    target = _asymmetric_shape()
    true = Similarity(1.05, Rotation.from_euler("xyz", (6, -4, 8), degrees=True).as_matrix(),
                      np.array([0.3, -0.2, 0.1]))
    points = true.apply(trimesh.sample.sample_surface(target, 3000, seed=0)[0])
    surface = surface_of(target)
    runs = {acc: icp(points, surface, Similarity.identity(), iterations=500, trim_fraction=0.05,
                     tolerance_mm=1e-9, scale=True, accelerate=acc) for acc in (False, True)}
    (plain, _, n_plain, ok_plain), (fast, _, n_fast, ok_fast) = runs[False], runs[True]
    assert ok_plain and ok_fast
    # both undo the known similarity, and agree with each other to well under a micrometre
    inverse = np.linalg.inv(true.matrix)
    for found in (plain, fast):
        assert np.abs(found.matrix - inverse).max() < 1e-3
    assert np.abs(fast.apply(points) - plain.apply(points)).max() < 1e-3
    assert n_fast < n_plain / 2, (n_fast, n_plain)


def test_the_screened_search_keeps_the_exhaustive_searchs_answer(euler_deg=(160, 20, -30)):
    target = _asymmetric_shape()
    source = target.copy()
    source.vertices = Similarity(0.9, Rotation.from_euler("xyz", euler_deg, degrees=True).as_matrix(),
                                 np.array([1.0, 2.0, -1.0])).apply(target.vertices)
    fast = align_similarity(source, target, n_samples=3000)
    exhaustive = align_similarity(source, target, n_samples=3000, solver="plain", screen_keep=None)
    assert fast.start == exhaustive.start
    moved = fast.transform.apply(source.vertices), exhaustive.transform.apply(source.vertices)
    assert np.abs(moved[0] - moved[1]).max() < 2e-3


def test_local_refinement_runs_to_the_fixed_point_where_the_objective_is_flat():
    # a bumpy copy of an ellipsoid, turned by 10.8 deg: its trimmed objective is flat near the
    # optimum, where a stop on a small RMS change (plain ICP, 1e-5 mm) leaves the rotation short
    gt, pred = _bumpy_ellipsoid_pair()
    found = refine_similarity(pred, gt, n_samples=2000)
    anderson = refine_similarity(pred, gt, n_samples=2000, solver="anderson")
    problem = _problem(pred, gt, n_samples=2000, seed=0, trim_fraction=0.05)
    fixed, fixed_rms, _, converged = icp(problem.points, problem.surface, Similarity.identity(),
                                         iterations=5000, trim_fraction=0.05, tolerance_mm=1e-11, scale=True)
    assert converged and found.converged
    early = refine_similarity(pred, gt, n_samples=2000, solver="plain", tolerance_mm=1e-5)
    assert abs(early.transform.rotation_deg - fixed.rotation_deg) > 0.5  # the case is a flat one
    # the objective is so flat that plain ICP still creeps after 5000 iterations; both solvers stop
    # within 0.1 deg (0.006 mm) of where it is, at a trimmed RMS within 0.01 micrometre of it
    for result in (found, anderson):
        assert abs(result.transform.rotation_deg - fixed.rotation_deg) < 0.1
        assert abs(result.rmse_mm - fixed_rms) < 1e-5
        # one more plain ICP step from the result barely moves the points
        step, _, _, _ = icp(problem.points, problem.surface, result.transform, iterations=1,
                            trim_fraction=0.05, tolerance_mm=0.0, scale=True)
        moved = step.apply(problem.points) - result.transform.apply(problem.points)
        assert np.sqrt(np.mean(np.sum(moved ** 2, axis=1))) < 1e-4
    # Levenberg-Marquardt lands on the fixed point in fewer steps than Anderson's iterations
    assert found.iterations < anderson.iterations / 2, (found.iterations, anderson.iterations)
    moved = found.transform.apply(problem.points) - fixed.apply(problem.points)
    assert np.sqrt(np.mean(np.sum(moved ** 2, axis=1))) < 0.01
    with pytest.raises(InputError, match="solver 'newton' is not one of lm, anderson, plain"):
        refine_similarity(pred, gt, n_samples=200, solver="newton")


def test_lm_icp_with_scale_recovers_a_known_similarity_at_plain_icps_fixed_point():
    # the spread-ratio scale of ICP's Procrustes step, not a least-squares one: the same fixed point
    target = _asymmetric_shape()
    true = Similarity(1.08, Rotation.from_euler("xyz", (7, -5, 9), degrees=True).as_matrix(),
                      np.array([0.4, -0.2, 0.3]))
    points = true.apply(trimesh.sample.sample_surface(target, 3000, seed=1)[0])
    surface = surface_of(target)
    found, rms, steps, converged = lm_icp(points, surface, Similarity.identity(), trim_fraction=0.05,
                                          scale=True)
    assert converged and rms < 1e-4 and steps < 20
    assert np.abs(found.matrix - np.linalg.inv(true.matrix)).max() < 1e-4
    # a partial, noisy copy (a patch of the surface, off it by noise): where plain ICP ends too
    keep = points[:, 2] > np.percentile(points[:, 2], 40)
    noisy = keep.nonzero()[0]
    partial = points[noisy] + np.random.default_rng(0).normal(0, 0.05, (len(noisy), 3))
    fixed, _, _, plain_ok = icp(partial, surface, Similarity.identity(), iterations=20000, trim_fraction=0.05,
                                tolerance_mm=1e-12, scale=True)
    lm, _, lm_steps, lm_ok = lm_icp(partial, surface, Similarity.identity(), trim_fraction=0.05, scale=True)
    assert lm_ok and lm_steps < 40
    assert abs(lm.scale - fixed.scale) < 1e-4
    assert np.sqrt(np.mean(np.sum((lm.apply(partial) - fixed.apply(partial)) ** 2, axis=1))) < 1e-3


def test_rigid_icp_recovers_a_known_rigid_motion_in_a_few_steps():
    target = _asymmetric_shape()
    true = Similarity(1.0, Rotation.from_euler("xyz", (6, -4, 8), degrees=True).as_matrix(),
                      np.array([0.3, -0.2, 0.1]))
    points = true.apply(trimesh.sample.sample_surface(target, 3000, seed=0)[0])
    surface = surface_of(target)
    found, rms, steps, converged = rigid_icp(points, surface, Similarity.identity(), trim_fraction=0.05)
    assert converged and rms < 1e-4
    assert found.scale == 1.0
    assert np.abs(found.matrix - np.linalg.inv(true.matrix)).max() < 1e-4
    _, _, plain_steps, _ = icp(points, surface, Similarity.identity(), iterations=500, trim_fraction=0.05,
                               tolerance_mm=1e-9, scale=False, accelerate=True)
    assert steps < plain_steps / 2, (steps, plain_steps)


def test_rigid_icp_stops_at_plain_icps_fixed_point_where_the_objective_is_flat():
    # the bumpy ellipsoid of the local-refinement test, registered rigidly: plain ICP creeps for
    # hundreds of iterations along the flat direction (and stops by its RMS change a little short);
    # Levenberg-Marquardt lands on the same pose, at an RMS no higher
    gt, pred = _bumpy_ellipsoid_pair()
    problem = _problem(pred, gt, n_samples=2000, seed=0, trim_fraction=0.05)
    fixed, fixed_rms, plain_steps, plain_converged = icp(
        problem.points, problem.surface, Similarity.identity(), iterations=5000, trim_fraction=0.05,
        tolerance_mm=1e-11, scale=False)
    found, rms, steps, converged = rigid_icp(problem.points, problem.surface, Similarity.identity(),
                                             trim_fraction=0.05)
    assert plain_converged and converged
    assert plain_steps > 100 and steps < plain_steps / 5, (steps, plain_steps)
    moved = found.apply(problem.points) - fixed.apply(problem.points)
    assert np.sqrt(np.mean(np.sum(moved ** 2, axis=1))) < 2e-3
    assert rms <= fixed_rms


class _CountedSurface:
    """A surface that counts its closest-point queries."""

    def __init__(self, surface):
        self.surface, self.queries = surface, 0

    def closest(self, points):
        self.queries += 1
        return self.surface.closest(points)


@pytest.mark.parametrize("scale", [False, True])
def test_lm_icp_confirms_a_fixed_point_in_a_few_queries(scale):
    # started where it converged, a run only has to find that no measurable step helps, then take
    # the deciding plain step: 9 queries here, where raising the damping by 4x up to 1e8 took 12
    # (and about 20 on the nightly suite's cases: each rejected step cost one)
    gt, pred = _bumpy_ellipsoid_pair()
    problem = _problem(pred, gt, n_samples=2000, seed=0, trim_fraction=0.05)
    found, rms, _, converged = lm_icp(problem.points, problem.surface, Similarity.identity(),
                                      trim_fraction=0.05, scale=scale)
    assert converged
    counted = _CountedSurface(problem.surface)
    again, rms_again, steps, converged_again = lm_icp(problem.points, counted, found, trim_fraction=0.05,
                                                      scale=scale)
    assert converged_again and steps <= 2 and counted.queries <= 9, (steps, counted.queries)
    # no worse by the objective it minimises: F, or with scale G = F / s (F alone may then rise a
    # little where the scale grows)
    assert rms_again ** 2 / again.scale <= rms ** 2 / found.scale + 1e-12
    # and hardly moves: along the scale the objective's valley is flat, so where a gain below
    # tolerance_mm (1e-9 mm) stops a run the points are fixed to a few 1e-4 mm (1.9e-4 measured with
    # scale on one machine, below 1e-4 on another)
    moved = again.apply(problem.points) - found.apply(problem.points)
    assert np.sqrt(np.mean(np.sum(moved ** 2, axis=1))) < (5e-4 if scale else 1e-4)
