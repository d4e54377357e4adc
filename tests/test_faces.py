"""The package faces (synth.core.faces): every public name resolves to the object its module defines,
`import synth` stays free of the pipeline's heavy imports, and the README's ten-line example runs."""

from __future__ import annotations

import importlib
import re
import subprocess
import sys
from pathlib import Path

import pytest

import eval as tb_eval
import recon
import synth
from synth.core.faces import lazy_face

from .conftest import REPO


@pytest.mark.parametrize("package", [synth, recon, tb_eval], ids=["synth", "recon", "eval"])
def test_every_public_name_is_the_object_its_module_defines(package):
    assert len(package.__all__) == len(set(package.__all__)) > 5
    assert set(package.__all__) - {"__version__"} == set(package._MODULE_OF)
    for name in package.__all__:
        if name == "__version__":
            continue
        module = importlib.import_module(package._MODULE_OF[name])
        assert getattr(package, name) is getattr(module, name), name
        assert name in dir(package)
        assert name in getattr(module, "__all__", [name]), f"{module.__name__} does not list {name}"


@pytest.mark.parametrize("package", [synth, recon, tb_eval], ids=["synth", "recon", "eval"])
def test_no_public_name_is_also_a_submodule(package):
    # importing a submodule sets the package attribute of its name: `from eval import evaluate` would
    # then give the module eval.evaluate instead of the function, depending on what ran before
    folder = Path(package.__file__).parent
    submodules = {p.stem for p in folder.glob("*.py")} | {p.name for p in folder.iterdir() if p.is_dir()}
    assert sorted(set(package.__all__) & submodules) == []


def test_an_unknown_name_is_an_attribute_error_naming_the_package():
    with pytest.raises(AttributeError, match="module 'recon' has no attribute 'nope'"):
        recon.nope  # noqa: B018
    getattr_, _ = lazy_face("pkg", {"x": "json"}, namespace := {})
    with pytest.raises(AttributeError, match="module 'json' has no attribute 'x'"):
        getattr_("x")  # the face names a module that lacks the name: Python's own error
    assert namespace == {}


def test_importing_synth_loads_no_renderer_or_mesh_library():
    code = ("import sys, synth; import synth.cli; "
            "print(sorted(m for m in ('mitsuba', 'drjit', 'open3d', 'trimesh', 'vtk', 'cv2', 'numpy') "
            "if m in sys.modules))")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=REPO, check=True)
    assert done.stdout.strip() == "[]"


def test_the_readmes_ten_line_example_runs(sjtu_ssm_dir, tmp_path, monkeypatch, capsys):
    text = (REPO / "README.md").read_text(encoding="utf-8")
    section = text.split("## Python in ten lines", 1)[1].split("\n## ", 1)[0]
    code = re.search(r"```python\n(.*?)```", section, re.S).group(1)
    assert len(code.strip().splitlines()) <= 12
    monkeypatch.chdir(tmp_path)
    exec(compile(code, "README", "exec"), {})
    out = capsys.readouterr().out
    rmsd = float(re.search(r"RMSD ([0-9.]+) mm", out).group(1))
    assert 0 < rmsd < 3.0  # a tooth of ~10 mm: a wrong frame would be several mm off
    assert synth.Dataset(tmp_path / "data26").verify().ok
