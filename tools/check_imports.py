"""Fail on an import circle among the project's modules, or a layering rule broken.

Reads every module under the given package directories (default: ``wsr_gtsam``
and ``drivers``) with ``ast`` and follows its imports, also those inside
functions (a lazy import does not make a circle go away), but not those under
``if TYPE_CHECKING``. ``from pkg import name`` counts as importing ``pkg.name``
when that is a module, else ``pkg``. Rules on top of "no circle":

* ``wsr_gtsam`` does not import ``drivers`` when a module loads (``drivers``
  sits above it; a documented lazy import for the hardware is allowed);
* ``wsr_gtsam.core`` imports of ``wsr_gtsam.config`` go to ``config.schema``
  only (the math knows no TOML), and none to ``io``, ``viz``, ``live``, ``sim``,
  ``pipeline`` or ``cli``.

Usage: ``python tools/check_imports.py [package_dir ...]``; exit status 1 and
one line per problem when something is wrong.
"""

from __future__ import annotations

import ast
import sys
from collections.abc import Iterable, Sequence
from pathlib import Path

CORE_FORBIDDEN = ("io", "viz", "live", "sim", "pipeline", "cli")


def module_name(path: Path, root: Path) -> str:
    """Dotted name of ``path`` relative to the directory holding its top package."""
    parts = list(path.relative_to(root).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def _is_type_checking(test: ast.expr) -> bool:
    return (isinstance(test, ast.Name) and test.id == "TYPE_CHECKING") or (
        isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING"
    )


def _imports(
    body: Iterable[ast.AST], at_load: bool = True
) -> Iterable[tuple[ast.Import | ast.ImportFrom, bool]]:
    """Every import statement of ``body`` and whether it runs when the module loads."""
    for node in body:
        if isinstance(node, ast.Import | ast.ImportFrom):
            yield node, at_load
        elif isinstance(node, ast.If) and _is_type_checking(node.test):
            yield from _imports(node.orelse, at_load)
        elif isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef):
            yield from _imports(node.body, False)
        elif isinstance(node, ast.ClassDef):
            yield from _imports(node.body, at_load)
        else:
            for field in ("body", "orelse", "finalbody", "handlers"):
                inner = getattr(node, field, None)
                if isinstance(inner, list):
                    yield from _imports(inner, at_load)


def import_graph(
    package_dirs: Sequence[Path], *, load_time_only: bool = False
) -> dict[str, set[str]]:
    """Module → the project modules it imports (``load_time_only``: when it loads)."""
    files: dict[str, Path] = {}
    for pkg in package_dirs:
        for path in sorted(pkg.rglob("*.py")):
            files[module_name(path, pkg.parent)] = path
    graph: dict[str, set[str]] = {}
    for name, path in files.items():
        is_pkg = path.name == "__init__.py"
        deps: set[str] = set()
        for node, at_load in _imports(ast.parse(path.read_text(encoding="utf-8")).body):
            if load_time_only and not at_load:
                continue
            if isinstance(node, ast.Import):
                targets = [a.name for a in node.names]
            else:
                base = node.module or ""
                if node.level:
                    anchor = name.split(".")
                    anchor = anchor if is_pkg else anchor[:-1]
                    anchor = anchor[: len(anchor) - node.level + 1]
                    base = ".".join([*anchor, *([base] if base else [])])
                targets = [
                    f"{base}.{a.name}" if f"{base}.{a.name}" in files else base for a in node.names
                ]
            deps.update(t for t in targets if t in files and t != name)
        graph[name] = deps
    return graph


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components with more than one module (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    out: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in sorted(graph[v]):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    sys.setrecursionlimit(max(10_000, sys.getrecursionlimit()))
    for v in sorted(graph):
        if v not in index:
            visit(v)
    return out


def layering_problems(graph: dict[str, set[str]]) -> list[str]:
    """Imports that break the layering rules of the module docstring."""
    out = []
    for mod, deps in sorted(graph.items()):
        for dep in sorted(deps):
            if mod.startswith("wsr_gtsam") and dep.split(".")[0] == "drivers":
                out.append(f"{mod} imports {dep}: wsr_gtsam must not import drivers")
            if mod.startswith("wsr_gtsam.core"):
                if dep == "wsr_gtsam.config" or dep.startswith("wsr_gtsam.config.loading"):
                    out.append(f"{mod} imports {dep}: core imports wsr_gtsam.config.schema only")
                parts = dep.split(".")
                if parts[0] == "wsr_gtsam" and len(parts) > 1 and parts[1] in CORE_FORBIDDEN:
                    out.append(f"{mod} imports {dep}: core imports no I/O, viz or runners")
    return out


def problems(package_dirs: Sequence[Path]) -> list[str]:
    """Every import circle and layering problem under ``package_dirs``, one line each."""
    graph = import_graph(package_dirs)
    out = ["import circle: " + " → ".join([*c, c[0]]) for c in cycles(graph)]
    return out + layering_problems(import_graph(package_dirs, load_time_only=True))


def main(argv: Sequence[str]) -> int:
    root = Path(__file__).resolve().parents[1]
    dirs = [Path(a) for a in argv] or [root / "wsr_gtsam", root / "drivers"]
    found = problems(dirs)
    for line in found:
        sys.stderr.write(line + "\n")
    return 1 if found else 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
