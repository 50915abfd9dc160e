"""The package tree's rules, checked so that a restructuring cannot quietly undo them
(issues 14 and 27): no import cycle between modules, counting the imports inside functions
(only those under ``if TYPE_CHECKING:`` never run); ``bilevel`` knows nothing of its
applications; the onboard controller nothing of the experiments, the MuJoCo worlds,
drawing, the gym adapters or the planners; every name is imported from the module that
defines it (or from a package face that lists it in ``__all__``); and a module over 400
lines says at its top why it is one module."""

from __future__ import annotations

import ast
import re
from collections.abc import Iterable, Iterator
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
PACKAGES = ("bilevel", "blct", "acrl")
#: Where code that imports the packages lives (the home rule holds there too).
USERS = (*PACKAGES, "tests", "examples", "bench")
MAX_LINES = 400


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


def _modules() -> dict[str, Path]:
    return {_module_name(path): path
            for pkg in PACKAGES for path in sorted((ROOT / pkg).rglob("*.py"))}


def _typing_only(node: ast.AST) -> bool:
    return isinstance(node, ast.If) and "TYPE_CHECKING" in ast.unparse(node.test)


def _import_nodes(tree: ast.AST) -> Iterator[ast.Import | ast.ImportFrom]:
    """Every import statement of ``tree``, at any depth (functions, methods, ``try``),
    except the body of an ``if TYPE_CHECKING:`` (its ``else`` runs)."""
    todo: list[ast.AST] = [tree]
    while todo:
        node = todo.pop()
        if isinstance(node, ast.Import | ast.ImportFrom):
            yield node
        elif _typing_only(node):
            assert isinstance(node, ast.If)
            todo.extend(node.orelse)
        else:
            todo.extend(ast.iter_child_nodes(node))


def _absolute(node: ast.ImportFrom, name: str, is_pkg: bool) -> str:
    """The absolute module of ``from [.]X import ...`` inside module ``name``."""
    if not node.level:
        return node.module or ""
    here = name.split(".") if is_pkg else name.split(".")[:-1]
    here = here[: len(here) - (node.level - 1)]
    return ".".join([*here, node.module] if node.module else here)


def _imports(source: str, name: str, is_pkg: bool, modules: set[str]) -> set[str]:
    """The project modules module ``name`` imports whenever any of its code runs: each
    ``import X`` as ``X``, each ``from X import y`` as ``X.y`` where that is a module, else
    ``X``."""
    deps: set[str] = set()
    for node in _import_nodes(ast.parse(source)):
        if isinstance(node, ast.Import):
            deps.update(a.name for a in node.names)
            continue
        base = _absolute(node, name, is_pkg)
        for a in node.names:
            sub = f"{base}.{a.name}"
            deps.add(sub if sub in modules else base)
    return {d for d in deps if d in modules and d != name}


def _graph() -> dict[str, set[str]]:
    modules = _modules()
    return {name: _imports(path.read_text(), name, path.name == "__init__.py", set(modules))
            for name, path in modules.items()}


def _cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components with more than one module (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on: set[str] = set()
    out: list[list[str]] = []

    def strong(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in sorted(graph[v]):
            if w not in index:
                strong(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    for v in sorted(graph):
        if v not in index:
            strong(v)
    return out


def _loop(graph: dict[str, set[str]], component: list[str]) -> list[str]:
    """One shortest import loop through the first module of ``component`` (a strongly
    connected component): ``[a, b, ..., a]``."""
    start, inside = component[0], set(component)
    paths = {start: [start]}
    todo = [start]
    while todo:
        v = todo.pop(0)
        for w in sorted(graph[v] & inside):
            if w == start:
                return [*paths[v], start]
            if w not in paths:
                paths[w] = [*paths[v], w]
                todo.append(w)
    raise AssertionError(f"{component} is not strongly connected")


def _report(graph: dict[str, set[str]], components: list[list[str]]) -> str:
    lines = []
    for comp in components:
        lines.append(f"{len(comp)} modules import each other: {', '.join(comp)}")
        lines.append("  for instance " + " -> ".join(_loop(graph, comp)))
    return "\n".join(lines)


def _with_parents(graph: dict[str, set[str]]) -> dict[str, set[str]]:
    """``graph`` with each module also importing its packages (importing ``a.b.c`` runs
    ``a`` and ``a.b`` first): what actually runs, for the layering rules."""
    out = {m: set(deps) for m, deps in graph.items()}
    for m in graph:
        parts = m.split(".")
        out[m].update(p for p in (".".join(parts[:k]) for k in range(1, len(parts)))
                      if p in graph)
    return out


def _reach(graph: dict[str, set[str]], starts: list[str]) -> set[str]:
    seen: set[str] = set()
    todo = list(starts)
    while todo:
        for d in graph[todo.pop()]:
            if d not in seen:
                seen.add(d)
                todo.append(d)
    return seen


# ----------------------------------------------------------------------------- cycles
def test_no_import_cycle_between_modules():
    """A package's ``__init__`` importing its own modules is not a cycle (importing a
    submodule runs its package first by design); two modules needing each other is, be it
    through an import inside a function (a module that imports its package's face, which
    imports it back, is one too: import from the defining module)."""
    graph = _graph()
    assert len(graph) > 100
    cycles = _cycles(graph)
    assert not cycles, "import cycles:\n" + _report(graph, cycles)


def test_the_cycle_check_finds_a_cycle_and_names_its_loop():
    graph = {"a": {"b"}, "b": {"c"}, "c": {"a", "b"}, "d": {"a"}}
    assert _cycles(graph) == [["a", "b", "c"]]
    assert _loop(graph, ["a", "b", "c"]) == ["a", "b", "c", "a"]
    assert "a -> b -> c -> a" in _report(graph, _cycles(graph))
    assert _cycles({"a": {"b"}, "b": set()}) == []


def test_the_import_reader_counts_function_level_imports_but_not_typing_only_ones():
    source = (
        "from typing import TYPE_CHECKING\n"
        "import p.a\n"
        "if TYPE_CHECKING:\n"
        "    from p.b import B\n"
        "else:\n"
        "    from p import c\n"
        "def f():\n"
        "    from .d import x\n"
        "    class K:\n"
        "        def g(self):\n"
        "            from p.e import y\n"
    )
    modules = {"p", "p.a", "p.b", "p.c", "p.d", "p.e", "p.mod"}
    assert _imports(source, "p.mod", False, modules) == {"p.a", "p.c", "p.d", "p.e"}


# --------------------------------------------------------------------------- layering
def test_bilevel_imports_nothing_of_its_applications():
    graph = _graph()
    leaks = {m: sorted(d for d in deps if not d.startswith("bilevel"))
             for m, deps in graph.items() if m.startswith("bilevel")}
    assert {m: d for m, d in leaks.items() if d} == {}
    for path in (ROOT / "bilevel").rglob("*.py"):
        text = path.read_text()
        assert not re.search(r"^\s*(from|import) (blct|acrl|examples)\b", text, re.M), path


#: What the onboard controller runs without (docs/controller.md: one team's decision with
#: nothing of the training stack).
NOT_ONBOARD = ("blct.experiments", "blct.physics", "blct.viz", "blct.envs", "blct.baselines")


@pytest.mark.parametrize(("package", "below"), [
    ("blct.controller", NOT_ONBOARD),
    # what the controller and the experiments both read: below both
    *[(m, ("blct.controller", "blct.experiments"))
      for m in ("blct.checkpoint", "blct.worlds", "blct.lower")],
])
def test_a_lower_layer_runs_nothing_of_the_upper_ones(package: str, below: tuple[str, ...]):
    """Everything ``package`` runs when imported or called (its imports, theirs, and the
    packages they sit in) stays out of ``below``."""
    graph = _with_parents(_graph())
    mine = [m for m in graph if m == package or m.startswith(package + ".")]
    assert mine
    reached = _reach(graph, mine)
    for m in mine:  # the direct import, for the message
        bad = sorted(d for d in graph[m] if d.startswith(below))
        assert not bad, f"{m} imports {bad}"
    assert not sorted(d for d in reached if d.startswith(below))


# ------------------------------------------------------------------------ one home
def _defined(tree: ast.Module) -> tuple[set[str], list[str] | None, dict[str, tuple[str, str]]]:
    """Names a module binds itself at its top level (``def``, ``class``, assignments, also
    under ``if`` / ``try``), its ``__all__``, and the names it imports absolutely (name →
    (module, name there))."""
    names: set[str] = set()
    exported: list[str] | None = None
    imported: dict[str, tuple[str, str]] = {}
    todo: list[ast.stmt] = list(tree.body)
    while todo:
        node = todo.pop()
        if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef | ast.ClassDef):
            names.add(node.name)
        elif isinstance(node, ast.Assign | ast.AnnAssign | ast.AugAssign):
            targets = node.targets if isinstance(node, ast.Assign) else [node.target]
            names.update(n.id for t in targets for n in ast.walk(t) if isinstance(n, ast.Name))
            if (isinstance(node, ast.Assign) and ast.unparse(node.targets[0]) == "__all__"
                    and isinstance(node.value, ast.List | ast.Tuple)):
                exported = [ast.literal_eval(e) for e in node.value.elts]
        elif isinstance(node, ast.ImportFrom) and node.module and not node.level:
            imported.update({a.asname or a.name: (node.module, a.name) for a in node.names})
        elif isinstance(node, ast.If | ast.Try):
            todo.extend([*node.body, *node.orelse, *getattr(node, "finalbody", [])])
            for handler in getattr(node, "handlers", []):
                todo.extend(handler.body)
    return names, exported, imported


def _sources() -> Iterator[tuple[str, str, bool, str]]:
    """``(where, module name, is a package, source)`` of every Python file of :data:`USERS`,
    and of every ``python`` block of the README and the docs pages."""
    for top in USERS:
        for path in sorted((ROOT / top).rglob("*.py")):
            yield (str(path.relative_to(ROOT)), _module_name(path), path.name == "__init__.py",
                   path.read_text())
    for page in [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]:
        for i, block in enumerate(re.findall(r"```python\n(.*?)```", page.read_text(), re.S)):
            yield f"{page.relative_to(ROOT)} block {i}", "__main__", False, block


def _misplaced(modules: dict[str, tuple[bool, str]],
               users: Iterable[tuple[str, str, bool, str]]) -> list[str]:
    """Each ``from M import n`` of ``users`` whose ``M`` (one of ``modules``: name → (is a
    package, source)) neither defines ``n`` nor has it as a submodule, unless ``M`` is a
    package face (an ``__init__`` with ``__all__``) listing ``n`` and the importer lives
    outside that package."""
    defined = {m: _defined(ast.parse(src)) for m, (_, src) in modules.items()}
    out = []
    for where, me, is_pkg, source in users:
        for node in sorted(_import_nodes(ast.parse(source)), key=lambda n: n.lineno):
            if not isinstance(node, ast.ImportFrom):
                continue
            base = _absolute(node, me, is_pkg)
            if base not in defined:
                continue
            names, exported, _ = defined[base]
            outside = not (me == base or me.startswith(base + "."))
            face = set(exported or []) if modules[base][0] and outside else set()
            out += [f"{where}:{node.lineno}: from {base} import {a.name} "
                    f"({_home(defined, base, a.name)})"
                    for a in node.names
                    if a.name not in names | face and f"{base}.{a.name}" not in modules]
    return out


def _home(defined: dict[str, tuple[set[str], list[str] | None, dict[str, tuple[str, str]]]],
          module: str, name: str) -> str:
    """Where ``name`` as seen in ``module`` is defined (following its imports), for the
    message."""
    for _ in range(16):
        if module not in defined or name in defined[module][0]:
            return f"defined in {module}"
        if name not in defined[module][2]:
            break
        module, name = defined[module][2][name]
    return "not defined there"


def test_every_name_is_imported_from_the_module_that_defines_it():
    """One address per name: ``from M import n`` only where ``M`` defines ``n`` (or ``n`` is
    a submodule), or ``M`` is a package face listing ``n`` in ``__all__`` and the importer
    lives outside that package. No module re-exports another's names for compatibility."""
    modules = {m: (p.name == "__init__.py", p.read_text()) for m, p in _modules().items()}
    misplaced = _misplaced(modules, _sources())
    assert not misplaced, "\n".join(misplaced)


def test_the_home_check_finds_a_re_export():
    modules = {
        "p": (True, "from p.a import f, g\n__all__ = ['f']\n"),
        "p.a": (False, "from p.b import h\ndef f(): pass\ng = 1\n"),
        "p.b": (False, "def h(): pass\n"),
    }
    users = [("u.py", "u", False, "from p import f\nfrom p.a import f, g\nfrom p import a\n"),
             ("v.py", "v", False, "from p import g\nfrom p.a import h\n"),
             ("p/c.py", "p.c", False, "from p import f\n")]
    assert _misplaced(modules, users) == [
        "v.py:1: from p import g (defined in p.a)",
        "v.py:2: from p.a import h (defined in p.b)",
        "p/c.py:1: from p import f (defined in p.a)",
    ]


@pytest.mark.parametrize("path", sorted(p for pkg in PACKAGES for p in (ROOT / pkg).rglob("*.py")),
                         ids=lambda p: str(p.relative_to(ROOT)))
def test_a_long_module_says_why_it_is_one(path: Path):
    lines = len(path.read_text().splitlines())
    if lines <= MAX_LINES:
        return
    doc = ast.get_docstring(ast.parse(path.read_text())) or ""
    assert re.search(r"(≈|about|over)\s*\d+\s*lines", doc), (
        f"{path.relative_to(ROOT)} has {lines} lines: split it, or say at its top why it is "
        "one module (e.g. 'Why one module of ≈ 650 lines: ...')")
