"""The package layout's rules, read from the source (bench/layout.py does the reading).

synth at the bottom, recon above it, eval on top; `synth.core` holds the contracts and imports nothing
else of the project; recon and eval reach the rest of synth only where the README's layout section
says; no import circles; project imports at module level; no docstring cites a file the repository
does not hold.
"""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from bench.layout import REPO, read_layout

LAYERS = {"synth": 0, "recon": 1, "eval": 2, "bench": 3}

# (importer prefix, imported prefix): the named exceptions of the README's layout section
ALLOWED_OUTSIDE_CORE = (
    ("eval.suite", "synth.generation"), ("eval.suite", "synth.scene"), ("eval.suite", "synth.photos"), ("eval.suite", "synth.twins"),
    ("eval.highlight", "synth.generation"), ("eval.highlight", "synth.scene"),
    ("recon.ssm", "synth.teeth"), ("recon.relief", "synth.mitsuba_env"),
    ("recon.saved_fit", "synth.photos"), ("recon.saved_fit", "synth.teeth.ssm"),
    ("eval.report", "synth.teeth.sheet"),
    ("recon.commands", "synth.cli"), ("eval.commands", "synth.cli"), ("eval.highlight_commands", "synth.cli"),
)


@pytest.fixture(scope="module")
def layout():
    return read_layout()


def test_the_reader_finds_a_circle_and_an_import_inside_a_function(tmp_path):
    # the analysis itself, on a made-up tree
    (tmp_path / "synth").mkdir()
    (tmp_path / "synth" / "__init__.py").write_text("")
    (tmp_path / "synth" / "a.py").write_text("from synth import b\n")
    (tmp_path / "synth" / "b.py").write_text("def f():\n    from synth.a import x\n")
    (tmp_path / "synth" / "c.py").write_text("from .a import y\n")
    # an import for static checkers only does not run, so it closes no circle
    (tmp_path / "synth" / "d.py").write_text("from synth import c\n")
    (tmp_path / "synth" / "e.py").write_text("import typing\nif typing.TYPE_CHECKING:\n    from synth import d\n")
    found = read_layout(tmp_path, ("synth",))
    assert found.circles() == [["synth.a", "synth.b"]]
    assert ("synth.e", "synth.d") not in {(i.source, i.target) for i in found.imports}
    assert [(i.source, i.target) for i in found.function_level()] == [("synth.b", "synth.a")]
    assert ("synth.c", "synth.a") in {(i.source, i.target) for i in found.imports}


def test_no_import_circles(layout):
    assert layout.circles() == []


def test_no_import_runs_back_up(layout):
    up = sorted(f"{i.source} -> {i.target}" for i in layout.imports
                if LAYERS[i.target.split(".")[0]] > LAYERS[i.source.split(".")[0]])
    assert up == []


def test_synth_core_imports_nothing_else_of_the_project(layout):
    outside = sorted(f"{i.source} -> {i.target}" for i in layout.imports
                     if i.source.startswith("synth.core") and not i.target.startswith("synth.core")
                     and i.target != "synth")
    assert outside == []


def test_recon_and_eval_reach_synth_through_core_or_a_named_exception(layout):
    def allowed(source: str, target: str) -> bool:
        return any(source.startswith(a) and target.startswith(b) for a, b in ALLOWED_OUTSIDE_CORE)

    unexpected = sorted(f"{i.source} -> {i.target}" for i in layout.synth_outside_core()
                        if not allowed(i.source, i.target))
    assert unexpected == []


def test_project_imports_are_made_at_module_level(layout):
    inside = sorted(f"{layout.modules[i.source].relative_to(REPO)}:{i.line} imports {i.target}"
                    for i in layout.function_level() if not i.source.startswith("bench"))
    assert inside == []


def test_no_docstring_cites_a_file_outside_the_repository():
    cited = [f"{p.relative_to(REPO)}:{n}" for package in ("synth", "recon", "eval", "bench", "tests")
             for p in sorted((REPO / package).rglob("*.py"))
             for n, line in enumerate(p.read_text(encoding="utf-8").splitlines(), 1)
             if re.search(r"DESIGN\.md", line)]
    assert cited == []
    assert not re.search(r"DESIGN\.md", (REPO / "README.md").read_text(encoding="utf-8"))


def test_the_readme_names_the_exceptions_it_allows():
    text = (REPO / "README.md").read_text(encoding="utf-8")
    assert "## Layout" in text
    section = text.split("## Layout", 1)[1].split("\n## ", 1)[0]
    for _, target in ALLOWED_OUTSIDE_CORE:
        assert target in section, f"the README's layout section does not name {target}"
    assert Path(REPO / "synth" / "core").is_dir()
