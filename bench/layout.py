"""The project's import structure and documentation share, read from the source (nothing is run).

Reports, for the packages `synth`, `recon`, `eval` (and `bench`):

- import circles: groups of modules that import each other, directly or through others (every
  import counts, at module level or inside a function);
- imports of project modules made inside functions;
- imports of `synth` by `recon` and `eval` that do not go through `synth.core`, the contracts
  package (the layout section of the README names the few that may);
- docstring lines against all lines.

`tests/test_layout.py` holds the same analysis to the layout's rules.

    python bench/layout.py [--out bench/results/layout.json]
"""

from __future__ import annotations

import argparse
import ast
import json
import sys
from dataclasses import dataclass, field
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
PACKAGES = ("synth", "recon", "eval", "bench")


@dataclass
class Import:
    """One import of a project module: who, what, where, and whether it sits inside a function."""

    source: str
    target: str
    line: int
    in_function: bool
    implicit: bool = False  # a package above the named module, which the import initialises


@dataclass
class Layout:
    modules: dict[str, Path]
    imports: list[Import] = field(default_factory=list)
    docstring_lines: int = 0
    lines: int = 0

    def circles(self) -> list[list[str]]:
        """Strongly connected groups of more than one module (or a module importing itself)."""
        graph: dict[str, set[str]] = {name: set() for name in self.modules}
        for imp in self.imports:
            graph[imp.source].add(imp.target)
        return [sorted(group) for group in _strongly_connected(graph)
                if len(group) > 1 or next(iter(group)) in graph[next(iter(group))]]

    def function_level(self) -> list[Import]:
        """Imports made inside functions (the named module, not the packages above it)."""
        return [imp for imp in self.imports if imp.in_function and not imp.implicit]

    def synth_outside_core(self) -> list[Import]:
        """Imports of `synth` modules by `recon` and `eval` other than `synth.core` (and the
        package's own `__init__`, which holds only its version)."""
        return [imp for imp in self.imports
                if imp.source.split(".")[0] in ("recon", "eval") and imp.target.split(".")[0] == "synth"
                and not imp.implicit and imp.target != "synth" and not imp.target.startswith("synth.core")]


def module_name(path: Path, root: Path = REPO) -> str:
    parts = list(path.relative_to(root).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def read_layout(root: Path = REPO, packages: tuple[str, ...] = PACKAGES) -> Layout:
    files = sorted(p for package in packages for p in (root / package).rglob("*.py"))
    layout = Layout(modules={module_name(p, root): p for p in files})
    for path in files:
        source = module_name(path, root)
        text = path.read_text(encoding="utf-8")
        tree = ast.parse(text, filename=str(path))
        layout.lines += len(text.splitlines())
        layout.docstring_lines += _docstring_lines(tree)
        is_package = path.name == "__init__.py"
        for node, in_function in _imports(tree):
            named, implicit = _targets(node, source, is_package, layout.modules)
            for target in sorted(named | implicit):
                if target != source:
                    layout.imports.append(Import(source, target, node.lineno, in_function,
                                                 implicit=target in implicit and target not in named))
    return layout


def _imports(tree: ast.AST):
    """(import node, inside a function?) for every import statement of a module that runs: imports
    under ``if TYPE_CHECKING:`` (for static checkers only; the package faces use them) are left out."""
    stack = [(tree, False)]
    while stack:
        node, in_function = stack.pop()
        for child in ast.iter_child_nodes(node):
            if _type_checking_only(child):
                continue
            if isinstance(child, (ast.Import, ast.ImportFrom)):
                yield child, in_function
            inner = in_function or isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef, ast.Lambda))
            stack.append((child, inner))


def _type_checking_only(node: ast.AST) -> bool:
    if not isinstance(node, ast.If) or node.orelse:
        return False
    test = node.test
    return ((isinstance(test, ast.Name) and test.id == "TYPE_CHECKING")
            or (isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING"))


def _targets(node, source: str, is_package: bool, modules: dict[str, Path]) -> tuple[set[str], set[str]]:
    """The project modules an import statement loads: the named modules (or the submodules a
    `from X import name` names), and the packages above them that are not the importer's own."""
    if isinstance(node, ast.Import):
        names = [alias.name for alias in node.names]
    else:
        base = node.module or ""
        if node.level:
            package = source.split(".") if is_package else source.split(".")[:-1]
            package = package[:len(package) - (node.level - 1)]
            base = ".".join(package + ([base] if base else []))
        names = [f"{base}.{alias.name}" if f"{base}.{alias.name}" in modules else base for alias in node.names]
    own = {".".join(source.split(".")[:i]) for i in range(1, source.count(".") + 2)}
    named, implicit = set(), set()
    for name in names:
        parts = name.split(".")
        if name in modules:
            named.add(name)
        for i in range(1, len(parts)):
            prefix = ".".join(parts[:i])
            if prefix in modules and prefix not in own:
                implicit.add(prefix)
    return named, implicit


def _docstring_lines(tree: ast.AST) -> int:
    total = 0
    for node in ast.walk(tree):
        if isinstance(node, (ast.Module, ast.ClassDef, ast.FunctionDef, ast.AsyncFunctionDef)) and node.body:
            first = node.body[0]
            if isinstance(first, ast.Expr) and isinstance(first.value, ast.Constant) \
                    and isinstance(first.value.value, str):
                total += first.end_lineno - first.lineno + 1
    return total


def _strongly_connected(graph: dict[str, set[str]]) -> list[set[str]]:
    """Tarjan's algorithm, iterative."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    on_stack: set[str] = set()
    stack: list[str] = []
    groups: list[set[str]] = []
    counter = 0
    for start in graph:
        if start in index:
            continue
        work = [(start, iter(sorted(graph[start])))]
        index[start] = low[start] = counter
        counter += 1
        stack.append(start)
        on_stack.add(start)
        while work:
            node, children = work[-1]
            advanced = False
            for child in children:
                if child not in index:
                    index[child] = low[child] = counter
                    counter += 1
                    stack.append(child)
                    on_stack.add(child)
                    work.append((child, iter(sorted(graph[child]))))
                    advanced = True
                    break
                if child in on_stack:
                    low[node] = min(low[node], index[child])
            if advanced:
                continue
            work.pop()
            if work:
                low[work[-1][0]] = min(low[work[-1][0]], low[node])
            if low[node] == index[node]:
                group = set()
                while True:
                    member = stack.pop()
                    on_stack.discard(member)
                    group.add(member)
                    if member == node:
                        break
                groups.append(group)
    return groups


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, help="write the report as JSON here too")
    args = parser.parse_args(argv)
    layout = read_layout()
    report = {
        "modules": len(layout.modules),
        "lines": layout.lines,
        "docstring_lines": layout.docstring_lines,
        "docstring_share": round(layout.docstring_lines / max(layout.lines, 1), 3),
        "import_circles": layout.circles(),
        "function_level_imports": [f"{layout.modules[i.source].relative_to(REPO)}:{i.line} {i.target}"
                                   for i in layout.function_level() if not i.source.startswith("bench")],
        "synth_imports_outside_core": sorted({f"{i.source} -> {i.target}" for i in layout.synth_outside_core()}),
    }
    text = json.dumps(report, indent=2)
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(text + "\n")
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
