"""Keep numba's on-disk cache honest across modules.

numba checks a cached kernel against the source file of the function it was compiled from (its
time stamp and size), but a kernel compiles in every jitted function it calls, including those
of other modules. After such a callee changes, the cached caller would go on running the old
callee. :func:`drop_stale_kernels` closes that gap: called at the end of a module that defines
cached kernels, it hashes the sources of every project module the module's kernels can reach
(the modules of the names it imports, transitively) and, when the hash differs from the one
recorded beside the cache, deletes the module's cached kernels so that numba compiles them again.
"""

from __future__ import annotations

import hashlib
import os
import sys
import types
from pathlib import Path

_PACKAGES = ("mapping", "sim_lidar")


def _project_module(obj: object) -> types.ModuleType | None:
    """The project module an object comes from (a module, or a function or class defined in one)."""
    name = obj.__name__ if isinstance(obj, types.ModuleType) else getattr(obj, "__module__", None)
    if not isinstance(name, str) or name.split(".")[0] not in _PACKAGES:
        return None
    module = sys.modules.get(name)
    return module if module is not None and getattr(module, "__file__", None) else None


def reachable_sources(module: types.ModuleType) -> list[Path]:
    """Source files of ``module`` and of every project module it reaches through its imported names."""
    seen: dict[str, types.ModuleType] = {module.__name__: module}
    stack = [module]
    while stack:
        for value in list(vars(stack.pop()).values()):
            dep = _project_module(value)
            if dep is not None and dep.__name__ not in seen:
                seen[dep.__name__] = dep
                stack.append(dep)
    return sorted(Path(m.__file__) for m in seen.values())


def sources_digest(paths: list[Path]) -> str:
    """SHA-256 over the names and contents of ``paths``."""
    h = hashlib.sha256()
    for p in paths:
        h.update(p.name.encode())
        h.update(p.read_bytes())
    return h.hexdigest()


def drop_stale_kernels(module_name: str) -> bool:
    """Delete the cached kernels of module ``module_name`` when a source they compile in has changed.

    The cache folder is the one numba uses for the module's cached dispatchers; the digest of
    :func:`reachable_sources` is kept there as ``<module>.sources.sha256``. Returns True when
    cached kernels were deleted. A cache that cannot be read or written is left to numba.
    """
    module = sys.modules[module_name]
    caches = [
        v._cache._cache_path
        for v in vars(module).values()
        if getattr(v, "__module__", None) == module_name and getattr(getattr(v, "_cache", None), "_cache_path", None)
    ]
    if not caches:
        return False
    folder = Path(caches[0])
    stem = Path(module.__file__).stem
    stamp = folder / f"{stem}.sources.sha256"
    try:
        digest = sources_digest(reachable_sources(module))
        if stamp.is_file() and stamp.read_text().strip() == digest:
            return False
        dropped = False
        for old in folder.glob(f"{stem}.*.nb[ic]"):
            try:
                old.unlink()
                dropped = True
            except FileNotFoundError:
                pass  # another process dropped it first
        folder.mkdir(parents=True, exist_ok=True)
        tmp = stamp.with_name(f"{stamp.name}.{os.getpid()}.tmp")
        tmp.write_text(digest + "\n")
        os.replace(tmp, stamp)
        return dropped
    except OSError:
        return False
