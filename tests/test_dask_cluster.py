"""The LocalCluster the dask backend starts: its workers run without the diagnostics' wake-ups."""

from __future__ import annotations

import pytest

from mapping.study.backend import _LOCAL_CLUSTER_CONFIG, map_trials


def _worker_config(key: str) -> object:
    import dask

    return dask.config.get(key)


def test_the_local_cluster_workers_get_the_quiet_configuration():
    pytest.importorskip("dask.distributed")
    keys = sorted(_LOCAL_CLUSTER_CONFIG)
    got = map_trials(_worker_config, keys, backend="dask", workers=1)
    assert got == [_LOCAL_CLUSTER_CONFIG[k] for k in keys]
    assert _worker_config("distributed.admin.tick.interval") != "1s"  # this process keeps dask's own


def _environ(name: str) -> str | None:
    import os

    return os.environ.get(name)


def test_the_local_cluster_workers_keep_glibc_s_own_trim_threshold(monkeypatch):
    pytest.importorskip("dask.distributed")
    # a Nanny writes its pre-spawn environment into this process's os.environ, so a LocalCluster
    # started earlier in this process with dask's defaults (test_backend's) would leave the
    # threshold here for every later worker to inherit
    monkeypatch.delenv("MALLOC_TRIM_THRESHOLD_", raising=False)
    names = ["MALLOC_TRIM_THRESHOLD_", "OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS"]
    got = map_trials(_environ, names, backend="dask", workers=1)
    assert got == [None, "1", "1"]
