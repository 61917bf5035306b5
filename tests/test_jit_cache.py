"""numba's cached kernels are dropped when a module they compile in changes (mapping.core.jit_cache)."""

from __future__ import annotations

import importlib
from pathlib import Path

import pytest

from mapping.core import jit_cache


def test_the_compiled_step_reaches_the_kernels_it_compiles_in():
    step = importlib.import_module("mapping.estimation.compiled_step")
    names = {p.name for p in jit_cache.reachable_sources(step)}
    assert {"compiled_step.py", "scan_filter.py", "gate.py", "occupancy.py", "point_map.py", "se2.py"} <= names


def test_a_changed_source_drops_the_cached_kernels_once():
    se2 = importlib.import_module("mapping.core.se2")
    caches = [v._cache._cache_path for v in vars(se2).values() if getattr(v, "_cache", None) is not None]
    if not caches:
        pytest.skip("numba's JIT is disabled: nothing is cached")
    folder = Path(caches[0])
    stamp = folder / "se2.sources.sha256"
    marker = folder / "se2.fake_kernel-1.py311.nbi"
    marker.write_bytes(b"stale")
    stamp.write_text("a digest of other sources\n")
    assert jit_cache.drop_stale_kernels("mapping.core.se2")
    assert not marker.exists()
    assert stamp.read_text().strip() == jit_cache.sources_digest(jit_cache.reachable_sources(se2))
    marker.write_bytes(b"fresh")
    assert not jit_cache.drop_stale_kernels("mapping.core.se2")
    assert marker.exists()
    marker.unlink()
