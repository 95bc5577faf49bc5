"""Keep numba's disk cache honest about the files a compiled module depends on.

numba keys the cache of a module's ``@njit(cache=True)`` functions on that module's own
source file only. A compiled function that calls into another module's compiled
functions, or reads another module's integer constants (numba folds them in), keeps
running the old code after only that other module changed: seen here when `env.compiled.kernel`
changed and `env.compiled.kernel_obs` went on using a cached copy built against the old kernel.
`drop_stale` closes the gap: each compiled module records a digest of itself and the files
it depends on next to its cache, and drops its cached functions when the digest changes,
before any of them is loaded (numba loads a function's cache on its first call).

Nothing happens at import. Each compiled module names what it depends on in a module-level
``CACHE_DEPENDS`` (paths from the project root), and a process's entry point calls
`refresh_caches` once, before the first compiled call: the CLI (`cli.main`), the test
suite (`tests/conftest.py`) and the benchmark scripts. A spawned child needs no call of its
own: its parent already left the cache in order on disk.
"""
from __future__ import annotations

import ast
import hashlib
import importlib.util
import os
from pathlib import Path
from typing import Iterable


def sources_digest(paths: Iterable[Path]) -> str:
    """SHA-256 over the files' names and bytes (a missing file counts as empty)."""
    h = hashlib.sha256()
    for path in paths:
        h.update(path.name.encode())
        try:
            h.update(path.read_bytes())
        except OSError:
            pass
        h.update(b"\0")
    return h.hexdigest()


def project_root(module_file: Path) -> Path:
    """The folder that holds ``module_file``'s top-level package: the first folder above it
    without an ``__init__.py``."""
    folder = module_file.parent
    while (folder / "__init__.py").exists() and folder.parent != folder:
        folder = folder.parent
    return folder


def drop_stale(module_file: str, depends_on: Iterable[str]) -> bool:
    """Remove the numba cache files of ``module_file`` when it or any of ``depends_on``
    (paths relative to the project root, `project_root`) changed
    since the digest recorded with them; record the new digest. True when files were
    dropped. Never raises: a read-only tree or a race with another process starting at the
    same moment leaves numba to recompile, which is always correct."""
    here = Path(module_file).resolve()
    root = project_root(here)
    cache = here.parent / "__pycache__"
    digest = sources_digest([here, *(root / d for d in depends_on)])
    stamp = cache / f"{here.stem}.nbdeps"
    try:
        if stamp.read_text() == digest:
            return False
    except OSError:
        pass
    dropped = False
    try:
        for f in cache.glob(f"{here.stem}.*.nb[ic]"):
            try:
                f.unlink()
                dropped = True
            except FileNotFoundError:
                pass
        cache.mkdir(exist_ok=True)
        tmp = cache / f"{stamp.name}.{os.getpid()}"
        tmp.write_text(digest)
        os.replace(tmp, stamp)
    except OSError:
        pass
    return dropped


COMPILED_MODULES = ("env.compiled.kernel", "env.compiled.kernel_obs", "env.compiled.rule_based")
"""The game's compiled modules (packages above the game pass theirs to `refresh_caches`)."""

_refreshed: set[str] = set()


def compiled_dependencies(name: str) -> tuple[Path, tuple[str, ...]]:
    """The source file of compiled module ``name`` and its ``CACHE_DEPENDS``, read from the
    source without importing the module (which would import numba)."""
    spec = importlib.util.find_spec(name)
    if spec is None or spec.origin is None:
        raise ImportError(f"no compiled module {name!r}")
    path = Path(spec.origin)
    for node in ast.parse(path.read_text(), filename=str(path)).body:
        if isinstance(node, ast.Assign) and any(
                isinstance(t, ast.Name) and t.id == "CACHE_DEPENDS" for t in node.targets):
            return path, tuple(ast.literal_eval(node.value))
    raise ImportError(f"{name} names no CACHE_DEPENDS")


def refresh_caches(modules: Iterable[str] = ()) -> list[str]:
    """`drop_stale` for the game's compiled modules and ``modules`` (dotted names, each
    with a literal ``CACHE_DEPENDS``), each once per process; returns the modules whose
    cache was dropped. It must run before a compiled function's first call (numba loads
    the cache then), not before the import, and imports nothing itself."""
    dropped = []
    for name in (*COMPILED_MODULES, *modules):
        if name in _refreshed:
            continue
        path, depends_on = compiled_dependencies(name)
        if drop_stale(str(path), depends_on):
            dropped.append(name)
        _refreshed.add(name)
    return dropped


__all__ = ["COMPILED_MODULES", "compiled_dependencies", "drop_stale", "project_root", "refresh_caches",
           "sources_digest"]
