"""The import layers of the package: no import cycle between its modules, and no import that runs back up.

Every module under src/editfollower is parsed with ``ast`` (nothing is imported or run), and every import it makes
of the package becomes an arrow of the module graph: ``import x`` and ``from x import y`` at module level or inside
a function, relative imports, and a string that names a module of the package
(``importlib.import_module("editfollower.models.fastpath.lstm")``, or a registry of module names that is imported by
name later). ``from a import b``
is an arrow to module ``a.b`` where ``b`` is a module, else to ``a``; a package's ``__init__`` is a module like
any other, and importing a submodule is not counted as importing its package (Python runs the package's
``__init__`` first, but that is how a package works, not a dependency its code chose).

:data:`LAYERS` lists the layers bottom to top. A module may import modules of its own layer and of the layers
below; each module belongs to the layer of the longest prefix that names it, so moving modules into subpackages
means editing the prefixes here.
"""

from __future__ import annotations

import ast
import functools
from dataclasses import dataclass
from pathlib import Path

import pytest

PACKAGE = "editfollower"
SRC = Path(__file__).resolve().parents[1] / "src" / PACKAGE
ROOT = "__init__"  # the name the map gives the package's own __init__.py (editfollower/__init__.py)

#: layer -> module-name prefixes (relative to the package; "data" is data/__init__.py and every module under
#: data/), bottom to top. The longest matching prefix decides.
LAYERS: dict[str, tuple[str, ...]] = {
    # the package's __init__ is core: Python runs it before any module of the package, and it holds only the
    # errors, Event and __version__ that every layer reads
    # with the one run configuration and its presets (torch-free; the psi metrics' names live in config)
    "core": (ROOT, "core", "config", "presets", "bundled"),
    "data": ("data",),
    "models": ("models",),
    # what training selects by and the experiments report: the accuracy, safety and sweep figures, the knob's aims
    "evaluation": ("evaluation",),
    "training": ("training",),
    "control": ("control",),
    "experiments": ("experiments",),
    "face": ("cli", "cli_config", "cli_commands", "pipeline"),
}


@dataclass(frozen=True)
class Arrow:
    """One import: ``source`` imports ``target`` (names relative to the package) at ``line`` of ``file``."""

    source: str
    target: str
    file: str  # the file, from the folder above the package's
    line: int
    text: str  # the source line, stripped

    def __str__(self) -> str:
        return f"{self.source} -> {self.target}  ({self.file}:{self.line}: {self.text})"


def relative(name: str, package: str) -> str:
    """``editfollower.data.store`` -> ``data.store``; the package itself -> :data:`ROOT`."""
    return ROOT if name == package else name.removeprefix(package + ".")


def module_files(root: Path, package: str) -> dict[str, Path]:
    """Every module under ``root`` (the package's folder) by its full dotted name; a package is its __init__.py."""
    modules = {}
    for path in sorted(root.rglob("*.py")):
        parts = (package, *path.relative_to(root).with_suffix("").parts)
        if parts[-1] == "__init__":
            parts = parts[:-1]
        modules[".".join(parts)] = path
    return modules


def resolve(name: str, modules: dict[str, Path]) -> str | None:
    """The module ``name`` refers to: itself, or its longest prefix that is a module (``a.b.C`` -> ``a.b``)."""
    parts = name.split(".")
    for end in range(len(parts), 0, -1):
        candidate = ".".join(parts[:end])
        if candidate in modules:
            return candidate
    return None


def imported_names(name: str, path: Path, tree: ast.Module) -> list[tuple[str, ast.AST]]:
    """(dotted module name, node) of every import in ``tree``, relative ones made absolute; ``from a import b``
    gives ``a.b`` (which :func:`resolve` takes back to ``a`` when ``b`` is not a module); every string constant
    too (a module named by a string, for importlib: :func:`arrows` keeps those naming a submodule)."""
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    found: list[tuple[str, ast.AST]] = []
    typing_only = {id(n) for block in ast.walk(tree) if _is_type_checking(block) for n in ast.walk(block)}
    for node in ast.walk(tree):
        if id(node) in typing_only:
            continue  # imported for annotations only: never runs
        if isinstance(node, ast.Import):
            found += [(alias.name, node) for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = package.split(".")[: len(package.split(".")) - (node.level - 1)]
                base = ".".join([*anchor, *([base] if base else [])])
            found += [(base if alias.name == "*" else f"{base}.{alias.name}", node) for alias in node.names]
        elif isinstance(node, ast.Constant) and isinstance(node.value, str):
            found.append((node.value, node))
    return found


def _is_type_checking(node: ast.AST) -> bool:
    """An ``if TYPE_CHECKING:`` (or ``typing.TYPE_CHECKING``) block, whose imports never run."""
    if not isinstance(node, ast.If):
        return False
    test = node.test
    return (isinstance(test, ast.Name) and test.id == "TYPE_CHECKING") or (
        isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING"
    )


def arrows(root: Path = SRC, package: str = PACKAGE) -> list[Arrow]:
    """Every import between two modules of the package under ``root``, in file and line order."""
    modules = module_files(root, package)
    result: dict[tuple[str, str, int], Arrow] = {}
    for name, path in modules.items():
        text = path.read_text(encoding="utf-8")
        lines = text.splitlines()
        for imported, node in imported_names(name, path, ast.parse(text, str(path))):
            is_string = isinstance(node, ast.Constant)
            inside = imported == package or imported.startswith(package + ".")
            if not inside or (is_string and (imported not in modules or imported == package)):
                continue  # a third-party import, or a string that is not a submodule's name (a logger's...)
            target = resolve(imported, modules)
            if target is None or target == name:
                continue
            source, goal = relative(name, package), relative(target, package)
            line = node.lineno
            where = path.relative_to(root.parent).as_posix()
            result.setdefault((source, goal, line), Arrow(source, goal, where, line, lines[line - 1].strip()))
    return list(result.values())


def layer_of(module: str, layers: dict[str, tuple[str, ...]] = LAYERS) -> str | None:
    """The layer of ``module`` (relative name): that of the longest prefix naming it, None when none does."""
    matches = [
        (len(prefix), layer)
        for layer, prefixes in layers.items()
        for prefix in prefixes
        if module == prefix or module.startswith(prefix + ".")
    ]
    return max(matches)[1] if matches else None


def upward(found: list[Arrow], layers: dict[str, tuple[str, ...]] = LAYERS) -> list[str]:
    """The arrows from a layer to a layer above it, as lines ``layer: source -> layer: target (file:line: ...)``."""
    rank = {layer: i for i, layer in enumerate(layers)}
    out = []
    for arrow in found:
        low, high = layer_of(arrow.source, layers), layer_of(arrow.target, layers)
        if low is not None and high is not None and rank[high] > rank[low]:
            out.append(f"{low} -> {high}: {arrow}")
    return out


def circles(found: list[Arrow]) -> list[tuple[list[str], list[list[Arrow]]]]:
    """Each group of two or more modules that import each other round a circle (a strongly connected component),
    as (its modules in name order, cycles that together pass through every one of them): the shortest cycle
    through its first module, then through the first module no cycle so far has passed."""
    graph: dict[str, dict[str, Arrow]] = {}
    for arrow in found:
        graph.setdefault(arrow.source, {}).setdefault(arrow.target, arrow)
        graph.setdefault(arrow.target, {})
    result = []
    for group in strongly_connected(graph):
        if len(group) < 2:
            continue
        members, shown, passed = sorted(group), [], set()
        for member in members:
            if member not in passed:
                shown.append(shortest_cycle(graph, member, group))
                passed.update(arrow.source for arrow in shown[-1])
        result.append((members, shown))
    return result


def strongly_connected(graph: dict[str, dict[str, Arrow]]) -> list[set[str]]:
    """The strongly connected components of ``graph`` (iterative Tarjan, so deep graphs do not recurse)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    groups: list[set[str]] = []
    for start in sorted(graph):
        if start in index:
            continue
        work = [(start, iter(sorted(graph[start])))]
        index[start] = low[start] = len(index)
        stack.append(start)
        on_stack.add(start)
        while work:
            node, children = work[-1]
            child = next(children, None)
            if child is None:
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
            elif child not in index:
                index[child] = low[child] = len(index)
                stack.append(child)
                on_stack.add(child)
                work.append((child, iter(sorted(graph[child]))))
            elif child in on_stack:
                low[node] = min(low[node], index[child])
    return sorted(groups, key=min)


def shortest_cycle(graph: dict[str, dict[str, Arrow]], start: str, group: set[str]) -> list[Arrow]:
    """The shortest cycle from ``start`` back to itself inside ``group`` (breadth first)."""
    came_from: dict[str, Arrow] = {}
    frontier = [start]
    while frontier:
        following = []
        for node in frontier:
            for child in sorted(graph[node]):
                if child not in group:
                    continue
                if child == start:
                    path = [graph[node][child]]
                    while path[0].source != start:
                        path.insert(0, came_from[path[0].source])
                    return path
                if child not in came_from:
                    came_from[child] = graph[node][child]
                    following.append(child)
        frontier = following
    raise AssertionError(f"no cycle through {start} in its strongly connected group")  # unreachable


def describe(members: list[str], shown: list[list[Arrow]]) -> str:
    """A circle's modules, then each of its cycles as ``a -> b -> a`` and one line per import."""
    lines = [f"{len(members)} modules: {', '.join(members)}"]
    for cycle in shown:
        lines.append("  " + " -> ".join([arrow.source for arrow in cycle] + [cycle[0].source]))
        lines += [f"      {arrow}" for arrow in cycle]
    return "\n".join(lines)


@functools.cache
def package_arrows() -> tuple[Arrow, ...]:
    """The arrows of src/editfollower, parsed once per session."""
    return tuple(arrows())


# -------------------------------------------------------------------------------------------- the package itself


def test_every_module_has_a_layer():
    names = [relative(name, PACKAGE) for name in module_files(SRC, PACKAGE)]
    missing = [name for name in names if layer_of(name) is None]
    assert not missing, f"modules with no layer: add their name or a prefix to LAYERS in {__file__}: {missing}"


def test_no_import_cycle():
    found = circles(list(package_arrows()))
    assert not found, f"{len(found)} import circle(s):\n" + "\n".join(describe(*circle) for circle in found)


def test_no_import_runs_up_the_layers():
    found = upward(list(package_arrows()))
    order = " < ".join(LAYERS)
    assert not found, f"{len(found)} import(s) run up the layers ({order}):\n" + "\n".join(found)


# --------------------------------------------------------------------------------------- the check on a known tree


@pytest.fixture()
def tree(tmp_path: Path) -> Path:
    """A package ``pkg`` whose imports are known: every kind the check reads, a cycle and an upward arrow."""
    files = {
        "__init__.py": "from pkg.low import value\n",
        "low.py": "import os\nvalue = 1\n\ndef late():\n    from . import high  # upward, inside a function\n",
        "high.py": "import pkg.low\nfrom pkg.sub import deep\n",
        "sub/__init__.py": "from .deep import thing\n",
        "sub/deep.py": "import importlib\nthing = 2\n\ndef load():\n"
        "    return importlib.import_module('pkg.sub.other')\n"
        "\nNAMES = ('pkg', 'pkg.low.value')\n",  # strings naming the package's face and a name, not submodules
        "sub/other.py": "from ..sub import deep\nNAME = 'pkg.not_a_module'\n",
    }
    for name, text in files.items():
        (tmp_path / "pkg" / name).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / "pkg" / name).write_text(text)
    return tmp_path / "pkg"


def test_every_kind_of_import_is_an_arrow(tree):
    found = {(a.source, a.target, a.line) for a in arrows(tree, "pkg")}
    assert found == {
        (ROOT, "low", 1),  # from pkg.low import value: the module, not the name
        ("low", "high", 5),  # relative, inside a function
        ("high", "low", 1),
        ("high", "sub.deep", 2),  # from a package import a submodule: the submodule
        ("sub", "sub.deep", 1),
        ("sub.deep", "sub.other", 5),  # importlib by a string
        ("sub.other", "sub.deep", 1),  # ..sub resolves to pkg.sub, then its submodule deep
    }


def test_cycles_and_upward_arrows_are_found_and_named(tree):
    found = arrows(tree, "pkg")
    found_circles = circles(found)
    assert [(members, [[a.source for a in c] for c in shown]) for members, shown in found_circles] == [
        (["high", "low"], [["high", "low"]]),
        (["sub.deep", "sub.other"], [["sub.deep", "sub.other"]]),
    ]
    assert describe(*found_circles[0]).splitlines()[:2] == ["2 modules: high, low", "  high -> low -> high"]
    layers = {"bottom": ("low", "sub"), "top": ("high", ROOT)}
    (line,) = upward(found, layers)
    assert line.startswith("bottom -> top: low -> high  (pkg/low.py:5: from . import high")
    assert layer_of("sub.deep.x", {"a": ("sub",), "b": ("sub.deep",)}) == "b"  # the longest prefix decides
    assert layer_of("subway", layers) is None
