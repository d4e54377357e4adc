"""SSM libraries of real intraoral scans ('ios:FOLDER'): members in the local frame, mirroring,
the member checks and their errors, the build's report of members that registered badly."""

from __future__ import annotations

import json
import warnings

import numpy as np
import pytest
import trimesh
from scipy.spatial import cKDTree

from recon.ssm import BuildOptions, SSMBuildWarning, build_ssm, load_library, save_ssm
from recon.ssm.build import residual_outliers, shape_outliers
from recon.ssm.library import (
    MIN_IOS_MEMBERS,
    Library,
    LibraryMember,
    LibraryWarning,
    contralateral,
    mirror_x,
)
from synth.cli import main
from synth.core.errors import InputError
from synth.teeth.base import tooth_centroid
from synth.teeth.files import IOSSource
from synth.teeth.jaw import load_jaw_scan
from synth.teeth.jaw_frame import extract_tooth

# small and fast, as in test_ssm_build.py
_FAST = dict(m=400, n_samples=3000, depth=7, stiffness=(100.0, 50.0, 20.0), workers=2, max_rms_mm=0.2)
_CROWN = "Ref_Mesh_Tag=0_FDI={}.obj"


def _chamfer(a: np.ndarray, b: np.ndarray) -> float:
    """Symmetric mean closest-vertex distance, mm."""
    return float((cKDTree(b).query(a)[0].mean() + cKDTree(a).query(b)[0].mean()) / 2)


def _link(folder, *paths):
    folder.mkdir(exist_ok=True)
    for p in paths:
        (folder / p.name).symlink_to(p)
    return folder


@pytest.fixture(scope="module")
def ios_folder(tmp_path_factory, sjtu_crowns_dir, vtp_scan):
    """patient0's crowns 26 and 16 (arch frame), its unlabelled upper arch, and Example_01.vtp."""
    return _link(tmp_path_factory.mktemp("ios") / "lib26", sjtu_crowns_dir / _CROWN.format(26),
                 sjtu_crowns_dir / _CROWN.format(16), sjtu_crowns_dir / "Ref_Upper_Mesh_Tag=0.obj",
                 vtp_scan)


@pytest.fixture(scope="module")
def library(ios_folder):
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        lib = load_library(f"ios:{ios_folder}?frame=arch", fdi=26, mirror_contralateral=True)
    lib.caught = [str(w.message) for w in caught if issubclass(w.category, LibraryWarning)]
    return lib


@pytest.fixture(scope="module")
def built(library):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return build_ssm(library, options=BuildOptions(seed=1, **_FAST))


def test_contralateral_pairs_the_sides_of_each_jaw():
    assert [contralateral(t) for t in (16, 26, 36, 46, 11, 21)] == [26, 16, 46, 36, 21, 11]
    with pytest.raises(InputError, match="99"):
        contralateral(99)


def test_ios_library_reads_crowns_and_jaw_teeth_mirrored_and_warns_of_what_it_skips(library):
    names = [m.name for m in library.members]
    assert names == ["Example_01.vtp#26", "Example_01.vtp#16 (mirrored 16)",
                     "Ref_Mesh_Tag=0_FDI=16.obj (mirrored 16)", "Ref_Mesh_Tag=0_FDI=26.obj"]
    assert all(m.fdi == 26 for m in library.members)
    assert library.min_members == MIN_IOS_MEMBERS == 3
    # the unlabelled arch is skipped, and a 4-member library warns that it is small
    assert any("Ref_Upper_Mesh_Tag=0.obj skipped" in w for w in library.caught), library.caught
    assert any("only 4 members" in w for w in library.caught), library.caught
    assert library.warnings == library.params["warnings"]
    assert [r["mirrored"] for r in library.params["members"]] == [False, True, True, False]


def test_members_are_in_the_local_frame_occlusal_side_up(library, vtp_scan):
    for m in library.members:
        assert m.mesh.is_watertight and m.mesh.volume > 0, m.name
        # origin at the volume centroid (mirroring keeps it there)
        assert np.linalg.norm(tooth_centroid(m.mesh)) < 1e-6, m.name
        assert 6.0 < np.ptp(m.mesh.vertices, axis=0).max() < 16.0, m.name
    # the jaw tooth is the one `teeth extract` writes
    jaw26 = library.members[0]
    scan = load_jaw_scan(vtp_scan)
    extracted = extract_tooth(scan, 26, neighbours=False, gingiva=True)
    np.testing.assert_allclose(jaw26.mesh.vertices, extracted.mesh.vertices, atol=1e-9)
    # its cervical cap (the last faces) and the gingiva lie below the centroid: +Z is occlusal
    n_cap = jaw26.info["reader"]["n_cap_faces"]
    assert n_cap > 0 and jaw26.mesh.triangles[-n_cap:, :, 2].mean() < -0.5
    assert extracted.gingiva.vertices[:, 2].mean() < -2.0
    # the same jaw's mirrored 16 matches it upright far better than upside down (X, Z negated)
    flip = np.array([-1.0, 1.0, -1.0])
    up, down = (_chamfer(library.members[1].mesh.vertices * s, jaw26.mesh.vertices) for s in (1.0, flip))
    assert up < 0.5 * down, (up, down)
    # every member's flat cervical base faces -Z: the area facing straight down (n_z < -0.95) is
    # well over that facing straight up (the occlusal surface is cusps and fissures)
    for m in library.members:
        nz, area = m.mesh.face_normals[:, 2], m.mesh.area_faces
        assert area[nz < -0.95].sum() > 1.4 * area[nz > 0.95].sum(), m.name


def test_mirrored_member_is_outward_wound_with_buccal_and_lingual_swapped(library, sjtu_crowns_dir):
    mirrored = library.members[2]
    raw16 = IOSSource(sjtu_crowns_dir / _CROWN.format(16), frame="arch").sample(16, 0).mesh
    np.testing.assert_allclose(mirrored.mesh.vertices, raw16.vertices * [-1.0, 1.0, 1.0], atol=1e-12)
    assert mirrored.mesh.is_winding_consistent
    assert mirrored.mesh.volume == pytest.approx(raw16.volume, rel=1e-9) and mirrored.mesh.volume > 0
    # face normals still point outwards: away from the centroid on average
    outward = np.einsum("ij,ij->i", mirrored.mesh.face_normals, mirrored.mesh.triangles_center)
    assert np.mean(outward > 0) > 0.9
    # the mirror across X = 0 (the arch's left-right axis: buccal -X of 16 becomes buccal +X of 26,
    # mesial stays +Y) makes 16 like the same patient's 26; a flip of Y (mesial <-> distal) does not
    own26 = library.members[3].mesh.vertices
    across_x = _chamfer(mirrored.mesh.vertices, own26)
    assert across_x < 0.8 * _chamfer(raw16.vertices, own26)
    assert across_x < 0.95 * _chamfer(raw16.vertices * [1.0, -1.0, 1.0], own26)
    flipped = mirror_x(trimesh.creation.icosphere(subdivisions=1, radius=5.0))
    assert flipped.volume > 0 and flipped.is_winding_consistent


@pytest.mark.slow
def test_ios_ssm_has_k_minus_1_modes_and_a_mean_among_its_members(built, library, tmp_path, capsys):
    ssm = built.ssm
    assert ssm.n_modes == len(library.members) - 1 == 3
    assert ssm.modes.shape == (3 * ssm.n_points, 3) and np.all(ssm.variances > 0)
    assert np.all(built.rms_mm < 0.2), built.rms_mm
    # the mean shape lies within 0.5 mm (mean closest-point distance; L0 is about 20 mm) of every
    # prepared member's occlusal surface, in the normalised frame
    for p in built.prepared:
        d = p.mesh.nearest.on_surface(ssm.mean)[1]
        assert d.mean() < 0.5, (p.name, d.mean())
    # and, in correspondence, nearer the members on average than any member is to the others
    reg = built.registered

    def rms(a, b):
        return float(np.sqrt(((a - b) ** 2).sum(axis=1).mean()))

    to_mean = np.mean([rms(r, ssm.mean) for r in reg])
    to_others = [np.mean([rms(reg[i], reg[j]) for j in range(len(reg)) if j != i])
                 for i in range(len(reg))]
    assert to_mean < min(to_others), (to_mean, to_others)
    assert ssm.provenance["library"]["mirror_contralateral"] is True
    assert ssm.provenance["outliers"]["members"] == [] and built.outliers == []
    # the file keeps the library's warnings; `ssm info` prints them
    path = save_ssm(ssm, tmp_path / "ssm26.npz")
    capsys.readouterr()
    assert main(["ssm", "info", str(path)]) == 0
    out = capsys.readouterr().out
    assert "Ref_Upper_Mesh_Tag=0.obj skipped" in out and "only 4 members" in out


def test_residual_outlier_rule_on_given_residuals():
    rms = np.array([0.050, 0.055, 0.048, 0.052, 0.30, 0.051])
    bad, limit = residual_outliers(rms)
    assert bad.tolist() == [4] and 0.055 < limit < 0.30
    # a tight library: the MAD is tiny, the floor keeps small differences from counting
    assert residual_outliers(np.array([0.010, 0.010, 0.010, 0.012]))[0].tolist() == []
    assert residual_outliers(np.array([0.010, 0.010, 0.010, 0.012]), floor_mm=0.0)[0].tolist() == [3]
    assert residual_outliers(np.array([0.1, 0.2]), mads=100.0)[0].tolist() == []
    with pytest.raises(InputError, match="expected one finite residual per member"):
        residual_outliers(np.array([0.1, np.nan]))
    with pytest.raises(InputError, match="expected both >= 0"):
        residual_outliers(np.array([0.1]), floor_mm=-1.0)


def _bumpy(mesh: trimesh.Trimesh, amplitude_mm: float = 1.0, wavelength_mm: float = 3.0) -> trimesh.Trimesh:
    """A crown with an egg-box relief it never had: a shape the reference cannot follow."""
    v = mesh.vertices
    k = 2 * np.pi / wavelength_mm
    h = amplitude_mm * np.sin(k * v[:, 0]) * np.sin(k * v[:, 1])
    return trimesh.Trimesh(v + mesh.vertex_normals * h[:, None], mesh.faces)


@pytest.mark.slow
def test_build_reports_the_member_that_registered_badly_by_name(sjtu_crowns_dir):
    # four near-copies of a real crown (a few per cent of anisotropic scale) register closely; a
    # fifth with an egg-box relief of 1 mm the reference cannot follow is the outlier
    base = IOSSource(sjtu_crowns_dir / _CROWN.format(26), frame="arch").sample(26, 0).mesh
    scales = [(1.0, 1.0, 1.0), (1.04, 0.97, 1.0), (0.97, 1.03, 1.02), (1.02, 1.02, 0.96)]
    members = [LibraryMember(f"crown{i}.stl", trimesh.Trimesh(base.vertices * s, base.faces), 26)
               for i, s in enumerate(scales)]
    members.append(LibraryMember("bumpy26.stl", _bumpy(base), 26))
    lib = Library("ios:synthetic", 26, members, min_members=3)
    # seed 1 takes member 2 as the reference, not the bumpy one
    with pytest.warns(SSMBuildWarning, match=r"registered badly .*bumpy26\.stl \(\d\.\d{3} mm\)"):
        result = build_ssm(lib, options=BuildOptions(seed=1, **{**_FAST, "m": 300}))
    assert result.reference_index == 2
    assert [name for name, _ in result.outliers] == ["bumpy26.stl"], result.rms_mm
    assert result.rms_mm[4] > 2.5 * np.max(result.rms_mm[:4]), result.rms_mm
    prov = result.ssm.provenance["outliers"]
    assert prov["members"] == [{"name": "bumpy26.stl", "rms_mm": float(result.rms_mm[4])}]
    assert np.max(result.rms_mm[:4]) < prov["limit_mm"] < result.rms_mm[4]
    assert any("bumpy26.stl" in w for w in result.warnings)
    assert json.loads(json.dumps(result.ssm.provenance))["outliers"] == prov


def test_member_errors_name_the_file(tmp_path, sjtu_crowns_dir):
    crown = trimesh.load(sjtu_crowns_dir / _CROWN.format(26), process=False)

    def folder(name, files):
        d = tmp_path / name
        d.mkdir()
        for file_name, mesh in files.items():
            if isinstance(mesh, str):
                (d / file_name).write_text(mesh)
            else:
                mesh.export(d / file_name)
        return f"ios:{d}?frame=arch"

    def scaled(s):
        return trimesh.Trimesh(crown.vertices * s, crown.faces, process=False)

    three = {f"tooth26_{i}.stl": crown for i in "abc"}
    with pytest.warns(LibraryWarning, match="only 3 members of tooth 26 .* 2 modes"):
        assert len(load_library(folder("ok", three), fdi=26).members) == 3
    with pytest.raises(InputError, match=r"member tooth27\.stl is tooth 27, expected 26"):
        load_library(folder("type", {**three, "tooth27.stl": crown}), fdi=26)
    with pytest.raises(InputError, match=r"member tooth16\.stl is tooth 16, expected 26; it joins "
                                         "mirrored with --mirror-contralateral"):
        load_library(folder("contra", {**three, "tooth16.stl": crown}), fdi=26)
    with pytest.raises(InputError, match=r"member tooth26_m\.stl: .* looks like metres.*"
                                         r"'ios:FOLDER\?units=m'"):
        load_library(folder("metres", {**three, "tooth26_m.stl": scaled(1e-3)}), fdi=26)
    with pytest.raises(InputError, match=r"member tooth26_cm\.stl is 1\.2\d+ across .* "
                                         r"centimetres: add '\?units=cm'"):
        load_library(folder("cm", {**three, "tooth26_cm.stl": scaled(0.1)}), fdi=26)
    with pytest.raises(InputError, match=r"member tooth26_x\.stl: .*holds no triangles"):
        load_library(folder("broken", {**three, "tooth26_x.stl": "solid x\n not a mesh\n"}), fdi=26)
    with pytest.raises(InputError, match=r"'ios:.*' has 2 members of tooth 26; expected at least 3"):
        load_library(folder("few", {"tooth26_a.stl": crown, "tooth26_b.stl": crown}), fdi=26)
    with pytest.raises(InputError, match="applies to 'ios:FOLDER'"):
        load_library("procedural:5", fdi=26, mirror_contralateral=True)
    with pytest.raises(InputError, match="is not a folder"):
        load_library(f"ios:{tmp_path / 'nowhere'}", fdi=26)


def test_open_crown_in_the_scanner_frame_is_capped_and_turned_occlusal_side_up(tmp_path, vtp_scan):
    # Example_01's scanner frame has the upper teeth's occlusal side along -z and anterior along -y
    scan = load_jaw_scan(vtp_scan)
    extracted = extract_tooth(scan, 26, neighbours=False, gingiva=False)
    d = tmp_path / "open"
    d.mkdir()
    scan.submesh(26).export(d / "tooth26_a.ply")  # the labelled faces: open at the gum line
    for name in ("b", "c"):
        (d / f"tooth26_{name}.ply").symlink_to(d / "tooth26_a.ply")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", LibraryWarning)
        lib = load_library(f"ios:{d}?up=-z&anterior=-y", fdi=26)
    m = lib.members[0]
    assert m.info["capped"] and m.mesh.is_watertight and m.mesh.volume > 0
    assert np.linalg.norm(tooth_centroid(m.mesh)) < 1e-6
    n_cap = m.info["reader"]["n_cap_faces"]
    assert m.mesh.triangles[-n_cap:, :, 2].mean() < -0.5
    # the scanner's axes are within 2 degrees of the jaw's arch frame: the crown `teeth extract`
    # writes is within 0.3 mm
    assert _chamfer(m.mesh.vertices, extracted.mesh.vertices) < 0.3
    with pytest.raises(InputError, match=r"member tooth26_a\.ply: its cervical opening is above its "
                                         r"centroid .*\?up="):
        load_library(f"ios:{d}?up=+z", fdi=26)


def test_cli_help_lists_the_ios_spec_and_the_mirror_flag(capsys):
    with pytest.raises(SystemExit):
        main(["ssm", "build", "--help"])
    out = capsys.readouterr().out
    assert "ios:FOLDER" in out and "--mirror-contralateral" in out


def test_shape_outlier_rule_on_given_registrations():
    # five members: four are the same shape up to 0.02 mm noise, one is shifted 1 mm on every vertex
    rng = np.random.default_rng(3)
    base = rng.normal(0, 3, (200, 3))
    x = np.stack([base + rng.normal(0, 0.02, base.shape) for _ in range(5)])
    x[3] += [1.0, 0.0, 0.0]
    bad, distances, limit = shape_outliers(x)
    assert bad.tolist() == [3]
    # the median of the others ignores the shifted one: each near-copy is its noise away from it
    # (0.02 mm per coordinate: about 0.04 mm), the shifted one 1 mm
    assert distances[3] == pytest.approx(1.0, abs=0.05)
    assert np.all(distances[[0, 1, 2, 4]] < 0.06), distances
    assert distances[[0, 1, 2, 4]].max() < limit < distances[3]
    # the floor keeps a tight library quiet, however small its spread
    assert shape_outliers(x[[0, 1, 2, 4]], floor_mm=0.1)[0].tolist() == []
    with pytest.raises(InputError, match="expected finite"):
        shape_outliers(x[:2])
    with pytest.raises(InputError, match=">= 0"):
        shape_outliers(x, mads=-1.0)


@pytest.mark.slow
def test_build_reports_an_upside_down_member_that_registered_closely(sjtu_crowns_dir):
    # NICP follows a crown turned upside down closely (a low residual), but its registered shape
    # lies far from the other members': the shape rule names it
    base = IOSSource(sjtu_crowns_dir / _CROWN.format(26), frame="arch").sample(26, 0).mesh
    scales = [(1.0, 1.0, 1.0), (1.04, 0.97, 1.0), (0.97, 1.03, 1.02), (1.02, 1.02, 0.96)]
    members = [LibraryMember(f"crown{i}.stl", trimesh.Trimesh(base.vertices * s, base.faces), 26)
               for i, s in enumerate(scales)]
    flipped = base.copy()
    flipped.apply_transform(trimesh.transformations.rotation_matrix(np.pi, [1, 0, 0]))
    members.append(LibraryMember("upside_down26.stl", flipped, 26))
    lib = Library("ios:synthetic", 26, members, min_members=3)
    with pytest.warns(SSMBuildWarning, match=r"far from the others' shapes .*upside_down26\.stl"):
        result = build_ssm(lib, options=BuildOptions(seed=1, **{**_FAST, "m": 300}))
    assert result.reference_index != 4
    assert [name for name, _ in result.shape_outliers] == ["upside_down26.stl"]
    prov = result.ssm.provenance["shape_outliers"]
    assert prov["members"][0]["name"] == "upside_down26.stl"
    assert max(prov["distance_mm"][:4]) < prov["limit_mm"] < prov["distance_mm"][4]
