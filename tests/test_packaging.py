"""Packaging: the README's dependency list is the one in pyproject.toml, and each optional
dependency's ImportError names its extra."""

from __future__ import annotations

import re
import tomllib

from .conftest import REPO


def _name(requirement: str) -> str:
    # "dask[distributed]>=2024.1,<2027" -> "dask[distributed]"; "numpy>=1.26" -> "numpy"
    return re.match(r"[A-Za-z0-9_.-]+(\[[^\]]+\])?", requirement).group(0)


def _section() -> str:
    text = (REPO / "README.md").read_text(encoding="utf-8")
    return text.split("## Dependencies", 1)[1].split("\n## ", 1)[0]


def test_the_readme_lists_exactly_the_dependencies_of_pyproject():
    project = tomllib.loads((REPO / "pyproject.toml").read_text(encoding="utf-8"))["project"]
    section = _section()
    required_block = section.split("Required:", 1)[1].split("Extras", 1)[0]
    listed = {n for line in required_block.splitlines() if line.startswith("- ")
              for n in re.findall(r"`([^`]+)`", line)}  # every name a line gives its purpose for
    assert listed == {_name(r) for r in project["dependencies"]}
    extras = {m.group(1): set(re.findall(r"`([^`]+)`", m.group(2)))
              for m in re.finditer(r"^- `(\w+)` extra: (.*?) —", section, re.M)}
    assert extras == {k: {_name(r) for r in v} for k, v in project["optional-dependencies"].items()}


def test_the_test_extra_holds_every_other_extra():
    project = tomllib.loads((REPO / "pyproject.toml").read_text(encoding="utf-8"))["project"]
    extras = project["optional-dependencies"]
    test = set(extras["test"])
    for name, requirements in extras.items():
        assert set(requirements) <= test, f"the test extra lacks {set(requirements) - test} of {name}"


def test_optional_imports_name_their_extra():
    sources = {"sss": REPO / "synth" / "render.py", "sam": REPO / "recon" / "sam.py",
               "learned": REPO / "recon" / "highlight_methods" / "onnx_method.py",
               "cluster": REPO / "synth" / "generation.py", "train": REPO / "train" / "prior_choice.py"}
    for extra, path in sources.items():
        assert f"toothbench[{extra}]" in path.read_text(encoding="utf-8"), path
