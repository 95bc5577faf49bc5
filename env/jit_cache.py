"""Keep numba's disk cache honest about the files a compiled module depends on.

numba keys the cache of a module's ``@njit(cache=True)`` functions on that module's own
source file only. A compiled function that calls into another module's compiled
functions, or reads another module's integer constants (numba folds them in), keeps
running the old code after only that other module changed: seen here when `env.kernel`
changed and `env.kernel_obs` went on using a cached copy built against the old kernel.
`drop_stale` closes the gap: each compiled module records a digest of itself and the files
it depends on next to its cache, and drops its cached functions when the digest changes,
before any of them is loaded (numba loads a function's cache on its first call).
"""
from __future__ import annotations

import hashlib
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


def drop_stale(module_file: str, depends_on: Iterable[str]) -> bool:
    """Remove the numba cache files of ``module_file`` when it or any of ``depends_on``
    (paths relative to the project root, the parent of ``module_file``'s package) changed
    since the digest recorded with them; record the new digest. True when files were
    dropped. Never raises: a read-only tree or a race with another process starting at the
    same moment leaves numba to recompile, which is always correct."""
    here = Path(module_file).resolve()
    root = here.parent.parent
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


__all__ = ["drop_stale", "sources_digest"]
