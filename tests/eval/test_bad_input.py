"""Bad input to `toothbench suite` and `evaluate`: one line naming what is wrong, exit 2, checked before
any work, nothing left behind and nothing written outside --out."""

import time

import pytest
import trimesh

from synth.cli import main

SUITE = """
name = "bad"
scene = "{scene}"
scale = 0.1
spp = 2
teeth = [26]
individuals = 1
{extra}
[[methods]]
name = "{method}"
{method_extra}
"""


def _suite(tmp_path, *, scene="test_small", extra="", method="mean-shape", method_extra=""):
    path = tmp_path / "suite.toml"
    path.write_text(SUITE.format(scene=scene, extra=extra, method=method, method_extra=method_extra))
    return path


def _run(tmp_path, suite, capsys):
    out = tmp_path / "runs" / "run"
    status = main(["suite", str(suite), "--out", str(out)])
    err = capsys.readouterr().err
    assert "Traceback" not in err
    return status, err, out


def test_an_unknown_switch_stops_the_suite_before_any_rendering(tmp_path, capsys, sjtu_ssm_dir):
    suite = _suite(tmp_path, extra="[ablations]\nno_gatting = true\n")
    t0 = time.perf_counter()
    status, err, out = _run(tmp_path, suite, capsys)
    assert status == 2 and time.perf_counter() - t0 < 20
    assert "method 'mean-shape' (switches no_gatting=true, tooth 26): mean-shape option: no_gatting: " \
           "unknown key 'no_gatting'; switches are [" in err
    assert err.count("\n") == 1
    assert not (tmp_path / "runs").exists()


def test_a_missing_ssm_file_stops_the_suite_before_any_rendering(tmp_path, capsys):
    suite = _suite(tmp_path, method_extra='[methods.options]\nssm = "missing_{tooth}.npz"\n')
    status, err, out = _run(tmp_path, suite, capsys)
    assert status == 2 and "missing_26.npz" in err
    assert not (tmp_path / "runs").exists()


@pytest.mark.parametrize("name", ["../../../escaped", "/tmp/escaped"])
def test_a_scene_name_cannot_put_a_dataset_outside_the_data_folder(tmp_path, capsys, name):
    scene = tmp_path / "scene.toml"
    scene.write_text(f'name = "{name}"\n')
    suite = _suite(tmp_path, scene="scene.toml", method="x", method_extra='command = "{python} -c pass"')
    before = sorted(p.name for p in tmp_path.parent.iterdir())
    status, err, out = _run(tmp_path, suite, capsys)
    assert status == 2 and f"scene name '{name}' is not a plain name" in err
    assert not (tmp_path / "runs").exists()
    assert sorted(p.name for p in tmp_path.parent.iterdir()) == before
    assert not list(tmp_path.parent.parent.glob("escaped*"))


def test_a_bad_tooth_mesh_in_a_suite_scene_stops_it_and_leaves_nothing(tmp_path, capsys):
    (tmp_path / "tooth.ply").write_text("not a mesh")
    scene = tmp_path / "scene.toml"
    scene.write_text('name = "m"\n[tooth]\nmesh = "tooth.ply"\nsource = ""\n')
    suite = _suite(tmp_path, scene="scene.toml", method="x", method_extra='command = "{python} -c pass"')
    status, err, out = _run(tmp_path, suite, capsys)
    assert status == 2 and "tooth.mesh: " in err and "tooth.ply" in err
    assert not (tmp_path / "runs").exists()


def test_suite_out_naming_a_file_or_a_foreign_folder_is_refused(tmp_path, capsys):
    suite = _suite(tmp_path, method="x", method_extra='command = "{python} -c pass"')
    (tmp_path / "file").write_text("mine")
    assert main(["suite", str(suite), "--out", str(tmp_path / "file")]) == 2
    assert "is a file; give a folder" in capsys.readouterr().err
    (tmp_path / "folder").mkdir()
    (tmp_path / "folder" / "thesis.tex").write_text("mine")
    assert main(["suite", str(suite), "--out", str(tmp_path / "folder")]) == 2
    assert "is not empty and holds no suite run" in capsys.readouterr().err
    assert (tmp_path / "file").read_text() == "mine" and (tmp_path / "folder" / "thesis.tex").exists()


@pytest.mark.parametrize("option, value, expected", [
    ("--tau", "-1", "argument --tau: -1 should be a finite number above 0"),
    ("--tau", "nan", "argument --tau: nan should be a finite number above 0"),
    ("--n-samples", "5", "argument --n-samples: 5 should be at least 100"),
    ("--roi-percentile", "100", "argument --roi-percentile: 100 should be a percentile in [0, 100)"),
    ("--seed", "-2", "argument --seed: -2 should be 0 or more"),
])
def test_evaluate_options_are_refused_before_any_work(tmp_path, capsys, option, value, expected):
    # the files do not even exist: the option is checked first, at once
    with pytest.raises(SystemExit) as stop:
        main(["evaluate", str(tmp_path / "pred.ply"), str(tmp_path / "gt.ply"), option, value])
    assert stop.value.code == 2
    err = capsys.readouterr().err
    assert expected in err and err.count("\n") == 1


def test_a_ground_truth_in_metres_is_refused_not_scored(tmp_path, capsys):
    crown = trimesh.creation.icosphere(subdivisions=3, radius=5.0)
    crown.export(tmp_path / "pred.ply")
    metres = crown.copy()
    metres.apply_scale(1e-3)
    metres.export(tmp_path / "gt.ply")
    assert main(["evaluate", str(tmp_path / "pred.ply"), str(tmp_path / "gt.ply")]) == 2
    err = capsys.readouterr().err
    assert "gt.ply: mesh looks like metres" in err and err.count("\n") == 1
    # said so, it is converted and scored
    assert main(["evaluate", str(tmp_path / "pred.ply"), str(tmp_path / "gt.ply"), "--gt-units", "m",
                 "--json", "--n-samples", "2000"]) == 0
    assert '"rmsd_mm": ' in capsys.readouterr().out
