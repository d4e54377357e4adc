"""SSM build end to end on small libraries, its bad-input errors, and the CLI."""

from __future__ import annotations

import json
import os
import warnings

import numpy as np
import pytest
import trimesh

from recon.ssm import BuildOptions, SSMBuildWarning, build_ssm, load_library, load_ssm
from recon.ssm.library import Library, LibraryMember
from recon.ssm.quality import correspondence_error
from synth.cli import main
from synth.core.errors import InputError

# small and fast: 5 members, 600 points each, 4000 surface samples
_FAST = dict(m=500, n_samples=3000, depth=7, stiffness=(100.0, 50.0, 20.0), workers=2, max_rms_mm=0.2)


@pytest.mark.slow
def test_build_on_resampled_real_ssm_recovers_the_surface_and_beats_no_registration(sjtu_ssm_dir):
    library = load_library(f"ssm:{sjtu_ssm_dir}:5", fdi=26, seed=3)
    assert len({len(m.mesh.vertices) for m in library.members}) == 5  # independently re-meshed
    result = build_ssm(library, options=BuildOptions(seed=1, **_FAST))
    ssm = result.ssm
    assert ssm.modes.shape == (3 * ssm.n_points, 4) and result.registered.shape[0] == 5
    assert np.all(np.diff(ssm.variances) <= 0) and ssm.weights.max() == pytest.approx(1.0)
    err = correspondence_error(result, library).summary()
    # tolerances for this reduced setting (m = 600); the benchmark measures the full-size build
    assert err["surface_rms_mm_interior"] < 0.12, err
    assert err["correspondence_mean_mm_interior"] < 0.6, err
    assert result.ssm.provenance["reference"]["index"] == result.reference_index
    # no registration: each template vertex paired with the closest point of every member
    v = result.reference.vertices
    free = np.stack([p.mesh.nearest.on_surface(v)[0] for p in result.prepared])
    none = correspondence_error(result, library, registered=free).summary()
    assert err["correspondence_mean_mm_interior"] < none["correspondence_mean_mm_interior"], (err, none)
    # the truth of the reference's own member is read where its surface is: the floors are small
    assert err["floor_anchor_off_surface_mm_interior"] < 0.03, err
    assert err["floor_truth_off_prepared_mm_interior"] < 0.05, err
    # the registered vertices lie on the members' surfaces: what error is left slides along them
    assert err["normal_mean_mm"] < 0.3 * err["tangential_mean_mm"], err
    with pytest.raises(InputError, match=r"registered is \(5, 3, 3\)"):
        correspondence_error(result, library, registered=np.zeros((5, 3, 3)))
    # a mean-shape re-run of the same prepared members is scored the same way
    rerun = build_ssm(library, options=BuildOptions(seed=1, mean_rerun=True, **_FAST),
                      prepared=result.prepared)
    assert rerun.seconds["prepare"] < 1.0
    assert correspondence_error(rerun, library).summary()["correspondence_mean_mm_interior"] < 0.6
    with pytest.raises(InputError, match="prepared members .* do not match"):
        build_ssm(library, options=BuildOptions(**_FAST), prepared=result.prepared[:4])


@pytest.mark.slow
def test_nicp_that_does_not_converge_warns_or_fails_naming_the_member():
    library = load_library("procedural:5", fdi=26)
    opts = {**_FAST, "max_rms_mm": 1e-9, "stiffness": (100.0,)}
    with pytest.warns(SSMBuildWarning, match=r"member procedural#\d+: NICP did not converge"):
        build_ssm(library, options=BuildOptions(**opts))
    with pytest.raises(InputError, match=r"member procedural#\d+: NICP did not converge"):
        build_ssm(library, options=BuildOptions(strict=True, **opts))


@pytest.mark.slow
def test_contour_threshold_falls_back_to_percentile_with_a_warning():
    library = load_library("procedural:5", fdi=26, seed=2)  # seeds 2-6: most have no single contour
    with pytest.warns(SSMBuildWarning, match="using 'percentile'"):
        result = build_ssm(library, options=BuildOptions(z_method="contour", **_FAST))
    assert result.options.z_method == "percentile"


def _box(path, size=10.0):
    trimesh.creation.box(extents=(size, 0.8 * size, 0.6 * size)).export(path)


def test_library_errors_name_the_member(tmp_path):
    with pytest.raises(InputError, match="has 3 members .* at least 5"):
        load_library("procedural:3", fdi=26)
    with pytest.raises(InputError, match="neither a folder"):
        load_library("nowhere/at/all", fdi=26)
    mixed = tmp_path / "mixed"
    mixed.mkdir()
    for i in range(5):
        _box(mixed / f"26_{i}.stl")
    _box(mixed / "36_x.stl")
    with pytest.raises(InputError, match="member 36_x.stl is tooth 36, expected 26"):
        load_library(str(mixed), fdi=26)
    (mixed / "36_x.stl").unlink()
    _box(mixed / "26_metres.stl", size=0.01)
    with pytest.raises(InputError, match="member 26_metres.stl .* mixed units"):
        load_library(str(mixed), fdi=26)


def test_degenerate_member_is_named():
    members = [LibraryMember(f"m{i}", trimesh.creation.icosphere(radius=5.0), 26) for i in range(5)]
    flat = trimesh.Trimesh([[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0]], [[0, 1, 2], [1, 3, 2]])
    members.append(LibraryMember("flat.stl", flat, 26))
    from recon.ssm.library import check_library

    with pytest.raises(InputError, match="member flat.stl"):
        check_library(members, fdi=26, spec="x")
    members[-1] = LibraryMember("empty.stl", trimesh.Trimesh(), 26)
    with pytest.raises(InputError, match="member empty.stl has an empty mesh"):
        check_library(members, fdi=26, spec="x")
    # a flat mesh of tooth size passes the library check but cannot be prepared
    big_flat = trimesh.Trimesh(flat.vertices * 8.0, flat.faces)
    lib = Library("x", 26, members[:5] + [LibraryMember("flat8.stl", big_flat, 26)])
    with pytest.raises(InputError, match="library member flat8.stl: the mesh is degenerate"):
        build_ssm(lib, options=BuildOptions(**_FAST))


@pytest.mark.slow
def test_cli_builds_and_describes_an_ssm(tmp_path, capsys):
    out = tmp_path / "ssm26.npz"
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        rc = main(["ssm", "build", "--tooth", "26", "--library", "procedural:5", "--out", str(out),
                   "--m", "500", "--constant-stiffness", "--prealign", "rigid", "--feature-weight-mm", "0"])
    assert rc == 0 and out.is_file()
    ssm = load_ssm(out)
    assert ssm.provenance["options"]["adaptive"] is False and ssm.n_modes == 4
    assert ssm.provenance["options"]["prealign"] == "rigid"
    assert ssm.provenance["options"]["feature_weight_mm"] == 0
    capsys.readouterr()
    assert main(["ssm", "info", str(out), "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["fdi"] == 26 and info["n_modes"] == 4 and info["provenance"]["library"]["n"] == 5
    assert main(["ssm", "build", "--tooth", "26", "--library", "procedural:2", "--out",
                 str(out)]) == 2
    assert "at least 5" in capsys.readouterr().err


def test_cli_refuses_an_out_that_is_not_an_npz_file(tmp_path, capsys):
    assert main(["ssm", "build", "--tooth", "26", "--library", "procedural:5", "--out", str(tmp_path)]) == 2
    assert "is a folder; give a file path ending in .npz" in capsys.readouterr().err
    (tmp_path / "afile").write_text("")
    assert main(["ssm", "build", "--tooth", "26", "--library", "procedural:5",
                 "--out", str(tmp_path / "afile" / "m.npz")]) == 2
    assert "cannot be a folder, a part of it is a file" in capsys.readouterr().err


def test_narrow_band_remesh_equals_marching_cubes_of_the_full_signed_distance():
    from skimage.measure import marching_cubes

    from recon.ssm.library import remesh_marching_cubes
    from synth.core.surface import Surface

    sphere = trimesh.creation.icosphere(subdivisions=4, radius=3.0)
    sphere.apply_scale([1.0, 0.8, 0.6])
    pitch = 0.2
    fast = remesh_marching_cubes(sphere, pitch_mm=pitch, rng=np.random.default_rng(5))
    # the same grid (same rng draw), the distance computed everywhere
    lo = sphere.bounds[0] - 3 * pitch + np.random.default_rng(5).uniform(0, pitch, 3)
    shape = np.ceil((sphere.bounds[1] + 3 * pitch - lo) / pitch).astype(int)
    axes = [lo[k] + pitch * np.arange(shape[k]) for k in range(3)]
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
    sdf = Surface(sphere.vertices, sphere.faces).signed_distance(grid).reshape(shape)
    verts, faces, _, _ = marching_cubes(sdf, level=0.0, spacing=(pitch,) * 3)
    full = trimesh.Trimesh(verts + lo, faces[:, ::-1], process=True)
    if full.volume < 0:
        full.invert()
    np.testing.assert_array_equal(fast.faces, full.faces)
    np.testing.assert_allclose(fast.vertices, full.vertices, atol=1e-9)
    assert fast.is_watertight and abs(fast.volume - sphere.volume) / sphere.volume < 0.02


def test_error_decomposition_separates_the_shared_error_from_each_members():
    from recon.ssm.quality import CorrespondenceError

    rng = np.random.default_rng(0)
    shared = rng.normal(0, 0.2, (50, 3))
    own = rng.normal(0, 0.1, (8, 50, 3))
    own -= own.mean(axis=0)
    error = shared + own
    per_vertex = np.linalg.norm(error, axis=2)
    normal = np.abs(error[:, :, 2])
    err = CorrespondenceError(per_vertex, np.zeros_like(per_vertex), np.ones(50, bool),
                              np.zeros(50, bool), error=error, normal_mm=normal,
                              tangential_mm=np.linalg.norm(error[:, :, :2], axis=2))
    d = err.decomposition()
    assert d["systematic_mean_mm"] == pytest.approx(np.linalg.norm(shared, axis=1).mean())
    assert d["member_mean_mm"] == pytest.approx(np.linalg.norm(own, axis=2).mean())
    assert d["normal_mean_mm"] == pytest.approx(normal.mean())
    assert "systematic_mean_mm" in err.summary()


_PARENT = os.getpid()


def _square_dying_in_a_worker(x: int) -> int:
    if x == 3 and os.getpid() != _PARENT:
        os._exit(1)  # a worker dying mid-task, as a fault in a native library does
    return x * x


def test_a_worker_that_dies_does_not_hang_the_build_and_the_rest_runs_here():
    from recon.ssm.build import _map

    ticks = []
    with pytest.warns(SSMBuildWarning, match=r"a worker process died after \d of 6 tasks"):
        out = _map(_square_dying_in_a_worker, list(range(6)), 2, lambda: ticks.append(1))
    assert out == [x * x for x in range(6)] and len(ticks) == 6
