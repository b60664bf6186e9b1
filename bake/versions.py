"""Code versions derived from the import graph: a stage's cache key covers exactly the code it runs.

A module's version hashes the source of every `bake` module it imports, directly or not (found by reading
the sources, so nothing is imported to find it), the Python version, and the installed versions of the
third-party distributions those modules import (Embree's hits, scipy's Sobol scramble shape results).
Sources are hashed as their syntax trees without docstrings, so editing a comment or a docstring keeps
every cache, and editing a module keeps the caches of the stages that do not import it
(docs/ARCHITECTURE.md, "Cache keys").
"""
from __future__ import annotations

import ast
import functools
import hashlib
import importlib.util
import json
import sys
from importlib import metadata
from pathlib import Path

from .files import memo_path, write_memo

#: The folder of the `bake` package, whose modules are hashed.
PACKAGE = Path(__file__).resolve().parent


def _file(module: str, root: Path) -> Path | None:
    """The source of `module`: `bake.x.y` under `root` (the package folder), any other module where Python
    finds it (a stage defined outside the package); None for none (a compiled or missing module)."""
    if module == "bake" or module.startswith("bake."):
        path = root.joinpath(*module.split(".")[1:])
        candidates = [path.with_suffix(".py"), path / "__init__.py"]
    else:
        try:
            spec = importlib.util.find_spec(module)
        except (ImportError, ValueError):
            return None
        candidates = [Path(spec.origin)] if spec and spec.origin and spec.origin.endswith(".py") else []
    return next((c for c in candidates if c.is_file()), None)


def _strip_docstrings(tree: ast.AST) -> ast.AST:
    for node in ast.walk(tree):
        body = getattr(node, "body", None)
        if isinstance(node, (ast.Module, ast.ClassDef, ast.FunctionDef, ast.AsyncFunctionDef)) and body \
                and isinstance(body[0], ast.Expr) and isinstance(body[0].value, ast.Constant) \
                and isinstance(body[0].value.value, str):
            node.body = body[1:] or [ast.Pass()]
    return tree


@functools.lru_cache(maxsize=None)
def _parse(source: bytes, package: str) -> tuple[str, frozenset[str], frozenset[str]]:
    """(the hash of the normalised syntax tree of a source file of `package`, the absolute names it imports,
    and for each `from X import a, b` the names X.a and X.b, which may be submodules). Cached by content,
    in memory and on disk (`files.memo_path`: parsing and dumping the trees of a stage's closure took 1-2 s a run)."""
    key = hashlib.sha256(source + b"\0" + package.encode()).hexdigest()
    # Keyed by the source and the Python version, whose `ast` the trees are.
    memo = memo_path("versions", f"py{sys.version_info.major}.{sys.version_info.minor}-{key}.json")
    if memo is not None and memo.is_file():
        try:
            tree_hash, names, members = json.loads(memo.read_text())
            return tree_hash, frozenset(names), frozenset(members)
        except (OSError, ValueError):
            pass
    result = _parse_source(source, package)
    write_memo(memo, json.dumps([result[0], sorted(result[1]), sorted(result[2])]).encode())
    return result


def _parse_source(source: bytes, package: str) -> tuple[str, frozenset[str], frozenset[str]]:
    tree = ast.parse(source)
    names, members = set(), set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = package.split(".")[:len(package.split(".")) - node.level + 1]
                base = ".".join(anchor + ([base] if base else []))
            names.add(base)
            members.update(f"{base}.{alias.name}" for alias in node.names)
    return hashlib.sha256(ast.dump(_strip_docstrings(tree)).encode()).hexdigest(), frozenset(names), frozenset(members)


def _source(module: str, root: Path) -> tuple[str, frozenset[str], frozenset[str]] | None:
    """`_parse` of a module's source, or None when it has none."""
    path = _file(module, root)
    if path is None:
        return None
    return _parse(path.read_bytes(), module if path.name == "__init__.py" else module.rpartition(".")[0])


def closure(module: str, root: Path = PACKAGE, extra: tuple[str, ...] = ()) -> tuple[list[str], set[str]]:
    """(the `bake` modules `module` and `extra` import directly or not, themselves included, sorted; the
    top-level names of the other modules they import, the standard library left out). root: the package
    folder."""
    seen: set[str] = set()
    external: set[str] = set()
    todo = [module, *extra]
    while todo:
        name = todo.pop()
        if name in seen:
            continue
        source = _source(name, root)
        if source is None:
            continue
        seen.add(name)
        # A package's modules import through its __init__, as Python runs it.
        parent = name.rpartition(".")[0]
        if parent and parent not in seen:
            todo.append(parent)
        _, names, members = source
        for imported in names | members:
            top = imported.split(".")[0]
            if top == "bake":
                if _file(imported, root) is not None:
                    todo.append(imported)
            elif imported in names and top not in sys.stdlib_module_names and top != "__future__":
                external.add(top)
    return sorted(seen), external


@functools.lru_cache(maxsize=1)
def _distributions() -> dict[str, list[str]]:
    return metadata.packages_distributions()


@functools.lru_cache(maxsize=None)
def _providers(top: str) -> tuple[str, ...]:
    """The distributions providing import name `top`: the distribution of that name when there is one
    (numpy, scipy, embreex...: no scan of every installed distribution, 0.7 s), else those
    `packages_distributions` maps it to (yaml: PyYAML), else `top` itself."""
    try:
        metadata.distribution(top)
        return (top,)
    except metadata.PackageNotFoundError:
        return tuple(sorted(_distributions().get(top, [top])))


def code_version(module: str, root: Path = PACKAGE, extra: tuple[str, ...] = ()) -> str:
    """The code version of `module` (a dotted `bake` name) and the modules `extra` (an optional backend):
    16 hex digits of the hash of their import closure's normalised sources, the Python version, and the
    installed versions of the distributions the closure imports."""
    modules, external = closure(module, root, extra)
    h = hashlib.sha256(f"python {sys.version_info.major}.{sys.version_info.minor}\0".encode())
    for name in modules:
        h.update(f"{name}\0{_source(name, root)[0]}\0".encode())
    for dist in sorted({d for top in external for d in _providers(top)}):
        try:
            h.update(f"{dist}=={metadata.version(dist)}\0".encode())
        except metadata.PackageNotFoundError:
            h.update(f"{dist} (not installed)\0".encode())
    return h.hexdigest()[:16]
