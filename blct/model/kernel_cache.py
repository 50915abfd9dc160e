"""Keeping a module's numba cache honest: numba's on-disk cache (``cache=True``) keys a
kernel on its own file only, so a cached kernel that inlines a function (or freezes a
constant) of another file goes stale when that file changes (numba's documented
limitation). :func:`drop_stale_cache` deletes the module's cached code when any such file
changed since the code was cached. The files are found, not listed
(:func:`kernel_sources`): moving a kernel or a constant to another module keeps the cache
correct. :func:`on_first_compile` tells a caller when a cached kernel is really compiled (a
fresh checkout, or after an edit), so a command can say why its first step is slow."""

from __future__ import annotations

import ast
import os
import sys
import types
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from functools import cache
from pathlib import Path
from typing import Any

_OWN = ("blct", "bilevel")  # packages whose files can change under a cached kernel


def _own(module: str | None) -> bool:
    return module is not None and module.split(".")[0] in _OWN


@cache
def _tree(file: str) -> ast.Module:
    return ast.parse(Path(file).read_text(encoding="utf-8"))


def _top_level(tree: ast.Module) -> list[ast.stmt]:
    """Module-level statements, those under ``if``/``try`` included."""
    out: list[ast.stmt] = []
    todo = list(tree.body)
    while todo:
        node = todo.pop(0)
        out.append(node)
        if isinstance(node, (ast.If, ast.Try)):
            todo[:0] = [*node.body, *node.orelse, *getattr(node, "handlers", []),
                        *getattr(node, "finalbody", [])]
        elif isinstance(node, ast.ExceptHandler):
            todo[:0] = node.body
    return out


def _defining_file(module: str, name: str, depth: int = 0) -> str | None:
    """The file that assigns ``name`` (followed through ``from x import name`` and
    ``name = alias.attr``), starting in ``module``; None outside :data:`_OWN`."""
    mod = sys.modules.get(module)
    file = getattr(mod, "__file__", None)
    if mod is None or not _own(module) or not file or depth > 16:
        return None
    for node in _top_level(_tree(file)):
        if isinstance(node, ast.ImportFrom):
            for alias in node.names:
                if (alias.asname or alias.name) == name:
                    base = module if file.endswith("__init__.py") else module.rpartition(".")[0]
                    for _ in range(max(node.level - 1, 0)):
                        base = base.rpartition(".")[0]
                    src = (f"{base}.{node.module}" if node.module else base) if node.level \
                        else (node.module or "")
                    if isinstance(sys.modules.get(f"{src}.{alias.name}"), types.ModuleType):
                        return sys.modules[f"{src}.{alias.name}"].__file__
                    return _defining_file(src, alias.name, depth + 1)
        targets: list[ast.expr] = []
        if isinstance(node, ast.Assign):
            targets = node.targets
        elif isinstance(node, ast.AnnAssign):
            targets = [node.target]
        names = {n.id for t in targets for n in ast.walk(t) if isinstance(n, ast.Name)}
        if name in names:
            value = getattr(node, "value", None)
            if isinstance(value, ast.Attribute) and isinstance(value.value, ast.Name):
                owner = vars(mod).get(value.value.id)
                if isinstance(owner, types.ModuleType):
                    return _defining_file(owner.__name__, value.attr, depth + 1) or file
            return file
    return file


def _code_names(code: types.CodeType) -> set[str]:
    names = set(code.co_names)
    for c in code.co_consts:
        if isinstance(c, types.CodeType):
            names |= _code_names(c)
    return names


def _decorator_names(fn: Any) -> set[str]:
    """Global names read by the decorators of ``fn`` (e.g. ``fastmath=FAST``)."""
    file, line = fn.__code__.co_filename, fn.__code__.co_firstlineno
    for node in ast.walk(_tree(file)):
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)) and node.name == \
                fn.__name__ and min([node.lineno, *(d.lineno for d in node.decorator_list)]) \
                == line:
            return {n.id for d in node.decorator_list for n in ast.walk(d)
                    if isinstance(n, ast.Name)}
    return set()


def kernel_sources(namespace: dict[str, Any]) -> list[Path]:
    """The source files whose change can make the cached machine code of the kernels in
    ``namespace`` (a module's globals) stale: the compiled functions reachable from them
    (numba inlines its callees into the caller's cached library), the files defining the
    constants they read (frozen into the code) and their decorators' arguments, and
    :mod:`bilevel._numba`."""
    from bilevel import _numba

    files = {str(Path(_numba.__file__ or "").resolve())}
    module = namespace["__name__"]
    todo: list[Any] = [v for v in namespace.values()
                       if hasattr(v, "py_func") and v.py_func.__module__ == module]
    seen: set[int] = set()

    def constant(owner: str, name: str) -> None:
        f = _defining_file(owner, name)
        if f:
            files.add(str(Path(f).resolve()))

    while todo:
        fn = todo.pop()
        py = getattr(fn, "py_func", fn)
        if id(py) in seen or not _own(py.__module__):
            continue
        seen.add(id(py))
        files.add(str(Path(py.__code__.co_filename).resolve()))
        g = py.__globals__
        names = _code_names(py.__code__)
        for name in names | _decorator_names(py):
            if name not in g:
                continue
            v = g[name]
            if hasattr(v, "py_func"):
                todo.append(v)
            elif isinstance(v, types.ModuleType):
                if not _own(v.__name__):
                    continue
                files.add(str(Path(v.__file__ or "").resolve()))
                for attr in names:
                    a = getattr(v, attr, None)
                    if hasattr(a, "py_func"):
                        todo.append(a)
                    elif a is not None and not callable(a) \
                            and not isinstance(a, types.ModuleType):
                        constant(v.__name__, attr)
            elif not callable(v):
                constant(py.__module__, name)
    return sorted(Path(f) for f in files)


def drop_stale_cache(file: str, namespace: dict[str, Any]) -> None:
    """Delete the numba cache files of the module ``file`` (globals ``namespace``) in its
    ``__pycache__`` when a file of :func:`kernel_sources` changed (size or mtime; or the
    set of files) since the stamp was written; then write the stamp. Call it after the
    module's kernels are defined and before their first call (numba reads its cache then)."""
    here = Path(file).resolve()
    cache_dir = here.parent / "__pycache__"
    root = here.parents[2]
    try:
        deps = kernel_sources(namespace)
        stamp = "\n".join(
            f"{p.relative_to(root) if p.is_relative_to(root) else p}:{p.stat().st_size}:"
            f"{p.stat().st_mtime_ns}" for p in deps)
        mark = cache_dir / f"{here.stem}.deps"
        if mark.is_file() and mark.read_text() == stamp:
            return
        for f in cache_dir.glob(f"{here.stem}.*.nb[ci]"):
            f.unlink(missing_ok=True)
        cache_dir.mkdir(exist_ok=True)
        # atomically: processes importing at once (pytest-xdist workers) never read half
        tmp = mark.with_name(f"{mark.name}.{os.getpid()}.tmp")
        tmp.write_text(stamp)
        tmp.replace(mark)
    except (OSError, SyntaxError):  # a read-only install: numba caches elsewhere, or not at all
        pass


@contextmanager
def on_first_compile(callback: Callable[[], None]) -> Iterator[None]:
    """Call ``callback()`` once inside the block, when numba starts compiling a kernel that
    keeps an on-disk cache (``cache=True``) and did not find its machine code there.

    Loading a kernel from the cache, and compiling a kernel that has no cache (it compiles
    in every process), call nothing: the callback means "this is the first run, it is
    compiling", e.g. to print that the first training iteration will be slow. Without numba
    the block runs as it is."""
    try:
        from numba.core import event
        from numba.core.caching import NullCache
    except ImportError:  # pragma: no cover - numba is a dependency
        yield
        return
    fired = False

    class _FirstCompile(event.Listener):
        def on_start(self, ev: Any) -> None:
            nonlocal fired
            dispatcher = (ev.data or {}).get("dispatcher")
            cached = not isinstance(getattr(dispatcher, "_cache", None), NullCache | None)
            if not fired and cached:
                fired = True
                callback()

        def on_end(self, ev: Any) -> None:
            pass

    with event.install_listener("numba:compile", _FirstCompile()):
        yield
