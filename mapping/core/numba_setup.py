"""numba's one-off set-up, done by the commands before their first compiled call."""

from __future__ import annotations


def load_code_generator() -> None:
    """numba's one-off set-up before its first compiled call (0.2-0.5 s: its numpy implementations are
    registered); later calls return at once.

    numba's array functions check at registration that scipy's BLAS bindings import, and so import
    all of ``scipy.linalg`` (27 MB and about 180 modules with scipy's array-API layer) into a
    process whose kernels make no BLAS or LAPACK call (the scan step's 3 x 3 algebra is written out,
    :mod:`mapping.estimation.compiled_step`; lidar SLAM's kernels call none). The check is answered
    here from the installed packages instead; a kernel that does call BLAS or LAPACK still imports
    scipy's bindings when it is first called (numba's helper library takes the functions from
    ``scipy.linalg.cython_blas`` and ``cython_lapack`` then), and compiling one checks them as before.
    """
    import importlib.util

    from numba.core.registry import cpu_target
    from numba.np import linalg as numba_linalg

    check = numba_linalg.ensure_blas

    def blas_installed() -> None:
        if importlib.util.find_spec("scipy.linalg") is None:
            check()  # the same ImportError as numba's own check

    numba_linalg.ensure_blas = blas_installed
    try:
        cpu_target.target_context.refresh()
    finally:
        numba_linalg.ensure_blas = check
