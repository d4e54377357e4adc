"""Bad scene input to `toothbench generate`: one line naming the field or file, exit 2, nothing left behind."""

import numpy as np
import pytest
import trimesh

from synth.cli import main

BASE = """
name = "bad"
[render]
scale = 0.1
spp = 2
diffuse_spp = 2
"""


def _mesh_files(folder):
    sphere = trimesh.creation.icosphere(subdivisions=2, radius=5.0)
    (folder / "text.ply").write_text("this is not a mesh\n")
    (folder / "empty.ply").write_bytes(b"")
    metres = sphere.copy()
    metres.apply_scale(1e-3)
    metres.export(folder / "metres.ply")
    nan = sphere.copy()
    vertices = np.array(nan.vertices)
    vertices[3] = np.nan
    trimesh.Trimesh(vertices, nan.faces, process=False).export(folder / "nan.obj")
    sphere.export(folder / "good.ply")


CASES = [
    ("nan value", "[light]\nintensity = nan\n", "light.intensity: Input should be a finite number"),
    ("inf value", "[light]\nintensity = inf\n", "light.intensity: Input should be a finite number"),
    ("-inf in a distribution", "[camera]\ncone_deg = {uniform = [-inf, 3.0]}\n",
     "camera.cone_deg.uniform.0: Input should be a finite number"),
    ("inverted clip", "[sensor]\nexposure_ev = {normal = [0.0, 0.2], clip = [0.6, -0.6]}\n",
     "clip bounds [0.6, -0.6] are reversed"),
    ("text file as mesh", '[tooth]\nmesh = "text.ply"\nsource = ""\n', "tooth.mesh: "),
    ("empty mesh file", '[tooth]\nmesh = "empty.ply"\nsource = ""\n', "empty.ply: the file is empty"),
    ("NaN vertex", '[tooth]\nmesh = "nan.obj"\nsource = ""\n', "vertices are NaN or infinite"),
    ("mesh in metres", '[tooth]\nmesh = "metres.ply"\nsource = ""\n', "metres.ply: mesh looks like metres"),
    ("unknown mesh units", '[tooth]\nmesh = "good.ply"\nmesh_units = "inch"\nsource = ""\n',
     "tooth.mesh_units: Input should be 'auto', 'mm', 'm', 'cm' or 'um'"),
    ("scene name escaping", 'name = "../../../escaped"\n', "name: Value error, scene name '../../../escaped'"
     .replace("Value error, ", "")),
    ("absolute scene name", 'name = "/tmp/escaped"\n', "scene name '/tmp/escaped' is not a plain name"),
]


@pytest.mark.parametrize("name, text, expected", CASES, ids=[c[0] for c in CASES])
def test_bad_scene_is_one_line_exit_2_and_creates_nothing(tmp_path, capsys, name, text, expected):
    _mesh_files(tmp_path)
    body = BASE.replace('name = "bad"\n', "") if text.startswith("name") else BASE
    scene = tmp_path / "scene.toml"
    scene.write_text(text + body if text.startswith("name") else body + text)
    out = tmp_path / "out" / "ds"
    assert main(["generate", str(scene), "--out", str(out), "--n", "1"]) == 2
    err = capsys.readouterr().err
    assert expected in err, err
    assert err.count("\n") == 1 and "Traceback" not in err
    assert not (tmp_path / "out").exists()


def test_a_mesh_in_metres_renders_when_its_units_are_given(tmp_path):
    from synth.scene import check_scene_files
    from synth.scene_config import load_scene

    _mesh_files(tmp_path)
    scene = tmp_path / "scene.toml"
    scene.write_text(BASE + '[tooth]\nmesh = "metres.ply"\nmesh_units = "m"\nsource = ""\n')
    config = load_scene(scene)
    check_scene_files(config)  # no error: converted to mm


def test_out_naming_a_file_and_an_unreachable_scheduler_leave_nothing(tmp_path, capsys, monkeypatch):
    monkeypatch.setattr("synth.generation._CONNECT_TIMEOUT", "1s")
    (tmp_path / "file").write_text("mine")
    assert main(["generate", "test_small", "--out", str(tmp_path / "file"), "--n", "1"]) == 2
    assert "is a file; give a folder" in capsys.readouterr().err
    assert (tmp_path / "file").read_text() == "mine"
    out = tmp_path / "ds"
    assert main(["generate", "test_small", "--out", str(out), "--n", "1",
                 "--scheduler", "tcp://127.0.0.1:9"]) == 2
    assert "could not connect to a dask scheduler" in capsys.readouterr().err
    assert not out.exists()
