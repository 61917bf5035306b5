"""The mapper's per-scan step as one compiled call: prediction, gate, UKF update, point map, grid.

:meth:`mapping.estimation.mapper.Mapper.step` calls :func:`mapper_step` once per scan. It runs the
same stages, in the same order and with the same floating-point operations, as the staged path
(:meth:`~mapping.estimation.mapper.Mapper.step` with ``compiled=False``, which calls each stage's
own kernel from Python): the odometry prediction and compass correction
(:class:`~mapping.estimation.scan_filter.ScanPoseFilter`), the gate
(:mod:`mapping.estimation.gate`), the iterated scan-to-map update, the insertion of the static
points into the point map and its pruning, and the occupancy update
(:mod:`mapping.estimation.occupancy`). Every per-beam array lives in a :class:`StepBuffers`
allocated once per beam count. Python is left only at the edges: converting the input, and the
rare cases the kernel hands back (:data:`NEED_CAPACITY`, :data:`FALLBACK_PREDICT`,
:data:`FALLBACK_UPDATE`, :data:`DIVERGED`).

numba's on-disk cache of :func:`mapper_step` is checked against this file alone, though it compiles
in the kernels it calls from other modules (``scan_filter._iterated_update`` among them);
:func:`mapping.core.jit_cache.drop_stale_kernels`, run when this module is imported, drops the
cached step when one of those sources has changed.
"""

from __future__ import annotations

import math
import time
from fractions import Fraction
from typing import NamedTuple

import numpy as np
from numba import config as numba_config
from numba import njit, types
from numba.core import cgutils
from numba.extending import intrinsic
from numpy.typing import NDArray

from mapping.core.jit_cache import drop_stale_kernels
from mapping.core.se2 import cos_sin, wrap_angle_jit
from mapping.estimation.gate import (
    MOVING,
    NO_RETURN,
    STATIC,
    UNCONFIRMED,
    _classify,
    _hold_tracked,
    _map_rules,
    _predict,
    _propagate,
    _threshold,
)
from mapping.estimation.occupancy import _integrate_scan
from mapping.estimation.point_map import _densify, _insert, _nearest_one, _surface_gaps
from mapping.estimation.scan_filter import (
    _compass_update,
    _iterated_update,
    _odometry_q,
    _predict_fast,
)

__all__ = [
    "DIVERGED",
    "FALLBACK_PREDICT",
    "FALLBACK_UPDATE",
    "NEED_CAPACITY",
    "NEW_LAYOUT",
    "OK",
    "StepBuffers",
    "StepParams",
    "free_at",
    "map_evidence",
    "mapper_step",
    "mixed_pixel_beams",
    "veiled_beams",
]

# what mapper_step returns
OK = 0
NEED_CAPACITY = 1  # the point map needs room for info[3] more points; nothing was changed
FALLBACK_PREDICT = 2  # the prediction's sigma points need the repaired Cholesky; nothing was changed
FALLBACK_UPDATE = 3  # the update's sigma points need it; prediction and gate are done (x, P, Q, labels)
DIVERGED = 4  # the posterior is not finite
NEW_LAYOUT = 5  # the beam angles differ from the buffers' (StepBuffers.angles); nothing was changed

GATE_CODES = {"none": 0, "euclidean": 1, "adaptive": 2}


# ---------------------------------------------------------------------------------- clock
if numba_config.DISABLE_JIT:  # the kernels run as Python: the clock is Python's

    def clock_ns() -> int:
        """Monotonic clock, nanoseconds."""
        return time.monotonic_ns()

else:

    @intrinsic
    def clock_ns(typingctx):  # pragma: no cover - compiled
        """Monotonic clock in nanoseconds inside a kernel: libc ``clock_gettime(CLOCK_MONOTONIC)``.

        A libc symbol (not a ctypes pointer), so the kernels that call it stay cacheable.
        """
        from llvmlite import ir

        def codegen(context, builder, signature, args):
            i32 = ir.IntType(32)
            i64 = ir.IntType(64)
            timespec = ir.LiteralStructType([i64, i64])
            fnty = ir.FunctionType(i32, [i32, timespec.as_pointer()])
            fn = cgutils.get_or_insert_function(builder.module, fnty, "clock_gettime")
            ts = cgutils.alloca_once(builder, timespec)
            builder.call(fn, [ir.Constant(i32, 1), ts])  # CLOCK_MONOTONIC = 1 on Linux
            sec = builder.load(cgutils.gep_inbounds(builder, ts, 0, 0))
            nsec = builder.load(cgutils.gep_inbounds(builder, ts, 0, 1))
            return builder.add(builder.mul(sec, ir.Constant(i64, 1_000_000_000)), nsec)

        return types.int64(), codegen


# ------------------------------------------------------------------------- 3 x 3 linear algebra
# The step's 3 x 3 products and Cholesky factor in plain arithmetic, the same operations in the
# same order as the BLAS and LAPACK calls numba makes for ``@`` and ``np.linalg.cholesky``
# (OpenBLAS's dgemm and dpotf2: fused multiply-adds along k, scaling by the reciprocal of the
# pivot). The results are those of the library calls bit for bit (320 000 random covariances
# of 1e-14 to 1 compared on this machine, BENCHMARKS "Demo time and memory (session 12, demo)"), and
# a run that makes no BLAS or LAPACK call never loads scipy.linalg, which numba takes them from
# (27 MB and 180 modules in the demo's process).
if numba_config.DISABLE_JIT:

    def fma(a: float, b: float, c: float) -> float:
        """``a * b + c`` rounded once, as compiled (exact rational arithmetic, then one rounding)."""
        if not (math.isfinite(a) and math.isfinite(b) and math.isfinite(c)):
            return a * b + c
        return float(Fraction(a) * Fraction(b) + Fraction(c))

else:

    @intrinsic
    def fma(typingctx, a, b, c):  # pragma: no cover - compiled
        """``a * b + c`` rounded once (LLVM's ``llvm.fma.f64``; a libm call where the CPU has no FMA)."""
        from llvmlite import ir

        def codegen(context, builder, signature, args):
            f64 = ir.DoubleType()
            fn = cgutils.get_or_insert_function(builder.module, ir.FunctionType(f64, [f64, f64, f64]), "llvm.fma.f64")
            return builder.call(fn, args)

        return types.float64(types.float64, types.float64, types.float64), codegen


@njit(cache=True, nogil=True)
def _matmul3(A, B):  # pragma: no cover - compiled
    """``A @ B`` of two 3 x 3 matrices, as dgemm sums it: ``fma(a2, b2, fma(a1, b1, a0 b0))``."""
    C = np.empty((3, 3))
    for i in range(3):
        for j in range(3):
            C[i, j] = fma(A[i, 2], B[2, j], fma(A[i, 1], B[1, j], A[i, 0] * B[0, j]))
    return C


@njit(cache=True, nogil=True)
def _cholesky3(A, L):  # pragma: no cover - compiled
    """Lower Cholesky factor of the 3 x 3 ``A`` into ``L``; False where ``A`` is not positive definite.

    Golub and Van Loan (2013), algorithm 4.2.1 (column by column), in the operations of LAPACK's
    unblocked dpotf2 as OpenBLAS runs it for ``np.linalg.cholesky``: each column scaled by the
    reciprocal of its pivot, a pivot that is not above zero fails (NaN passes through, as there).
    """
    l00 = A[0, 0]
    if l00 <= 0.0:
        return False
    l00 = math.sqrt(l00)
    r = 1.0 / l00
    l10 = A[1, 0] * r
    l20 = A[2, 0] * r
    l11 = A[1, 1] - l10 * l10
    if l11 <= 0.0:
        return False
    l11 = math.sqrt(l11)
    l21 = fma(-l20, l10, A[2, 1]) * (1.0 / l11)
    l22 = A[2, 2] - (l20 * l20 + l21 * l21)
    if l22 <= 0.0:
        return False
    L[0, 0] = l00
    L[0, 1] = 0.0
    L[0, 2] = 0.0
    L[1, 0] = l10
    L[1, 1] = l11
    L[1, 2] = 0.0
    L[2, 0] = l20
    L[2, 1] = l21
    L[2, 2] = math.sqrt(l22)
    return True


# ---------------------------------------------------------------------------------- inputs
class StepParams(NamedTuple):
    """Every constant of the step, read once from the configs (units as in the configs)."""

    # motion model (FilterNoise) and sigma points
    alpha1: float
    alpha2: float
    alpha3: float
    alpha4: float
    rot_var0: float  # rot_floor^2
    trans_var0: float  # trans_floor^2
    sigma_scale: float  # n + lambda
    compass_var: float  # compass_sigma^2
    use_compass: bool
    # gate (GateConfig)
    gate: int  # GATE_CODES
    epsilon: float  # the fixed Euclidean threshold, or NaN: default_epsilon of Q
    eps_c4: float  # 4 sqrt((4 - pi) / 2), default_epsilon's factor of sigma_X
    eps_range3: float  # 3 sigma_M
    jump_abs: float
    jump_rel: float
    max_span: int
    a0: float  # beam layout: first angle, spacing, full circle
    da: float
    full: bool
    threshold_var0: float  # 2 sigma_range^2 + sigma_model^2
    chi2: float
    map_near: float
    map_far: float
    free_logodds: float
    free_logodds_strict: float
    map_established: float
    map_age: int
    object_extent: float
    object_fraction: float
    hold_scans: float  # scans a standing object seen moving stays moving (0: off)
    hold_gap: float  # scans: a flagged object this soon after a track moved near it continues it
    hold_jump_rel: float
    accept_persistent: float  # scans an untracked flagged object stays in one place before it is kept (0: off)
    hold_reach: int  # cells
    hold_coast: float  # scans a track out of view may reappear standing (0: off)
    hold_coast_reach: int  # cells from where it was last seen
    person_points: int  # beams; fewest returns of a person-shaped segment (coasting only)
    person_width: float  # m, widest person-shaped segment
    person_radius: float  # m, largest radius of its fitted circle
    person_line: float  # m, least RMS deviation of its points from their best line
    person_corner_ratio: float  # its circle fit's RMS residual is below this times the corner fit's
    # scan update (ScanFilterConfig)
    use_unconfirmed: bool
    max_points: int
    var_r: float  # r_inflation (sigma_r^2 + sigma_map^2)
    r_inflation: float
    bearing_var: float  # sigma_b^2
    map_var: float  # sigma_map^2
    max_correspondence: float
    iterations: int
    huber_k: float
    chi2_cut: float
    coarse_stride: int
    # point map and its densified insertion
    pm_ox: float
    pm_oy: float
    pm_inv: float
    pm_voxel: float
    densify_spacing: float  # m
    densify_jump_abs: float
    densify_jump_rel: float
    prune_every: int
    # occupancy grid
    ray_stride: int  # the free space of every ray_stride-th beam (MapperConfig.free_space_stride)
    g_ox: float
    g_oy: float
    g_inv: float  # cells per metre
    g_res: float  # metres per cell
    clear: float  # no-return clearing distance, cells
    l_hit: float
    l_miss: float
    l_min: float
    l_max: float
    surface_jump: float  # cells; neighbouring returns of one surface (OccupancyConfig.surface_jump_abs_m)
    surface_jump_rel: float
    l_miss_far: float  # miss far before the endpoint (OccupancyConfig.p_miss_far)
    miss_near: float  # cells; distance before the endpoint at which a miss is halfway to l_miss_far
    # veiled points and mixed pixels (MapperConfig.veil_angle_deg, mixed_pixel_sigmas)
    veil: bool  # the veil test is on
    veil_cos: float  # cosine of the veil angle
    mixed: bool  # the mixed-pixel test is on
    mixed_tol: float  # m, mixed_pixel_sigmas * range_sigma
    veil_full: bool  # the beams span a full turn (the first and last are neighbours)


FLOAT_PARAMS: tuple[str, ...] = (
    "alpha1",
    "alpha2",
    "alpha3",
    "alpha4",
    "rot_var0",
    "trans_var0",
    "sigma_scale",
    "compass_var",
    "epsilon",
    "eps_c4",
    "eps_range3",
    "jump_abs",
    "jump_rel",
    "a0",
    "da",
    "threshold_var0",
    "chi2",
    "map_near",
    "map_far",
    "free_logodds",
    "free_logodds_strict",
    "map_established",
    "object_extent",
    "object_fraction",
    "var_r",
    "r_inflation",
    "bearing_var",
    "map_var",
    "max_correspondence",
    "huber_k",
    "chi2_cut",
    "pm_ox",
    "pm_oy",
    "pm_inv",
    "pm_voxel",
    "densify_spacing",
    "densify_jump_abs",
    "densify_jump_rel",
    "g_ox",
    "g_oy",
    "g_inv",
    "g_res",
    "clear",
    "l_hit",
    "l_miss",
    "l_min",
    "l_max",
    "surface_jump",
    "surface_jump_rel",
    "l_miss_far",
    "miss_near",
    "veil_cos",
    "mixed_tol",
    "hold_scans",
    "hold_gap",
    "hold_jump_rel",
    "accept_persistent",
    "hold_coast",
    "person_width",
    "person_radius",
    "person_line",
    "person_corner_ratio",
)
INT_PARAMS: tuple[str, ...] = (
    "use_compass",
    "gate",
    "max_span",
    "full",
    "map_age",
    "use_unconfirmed",
    "max_points",
    "iterations",
    "coarse_stride",
    "prune_every",
    "veil",
    "veil_full",
    "mixed",
    "hold_reach",
    "hold_coast_reach",
    "person_points",
    "ray_stride",
)


def pack_params(params: StepParams) -> tuple[NDArray[np.float64], NDArray[np.int64]]:
    """``params`` as the two arrays :func:`mapper_step` reads (arrays pass into a kernel faster than a tuple)."""
    pf = np.array([getattr(params, n) for n in FLOAT_PARAMS], dtype=np.float64)
    pi = np.array([int(getattr(params, n)) for n in INT_PARAMS], dtype=np.int64)
    return pf, pi


class StepBuffers:
    """Per-beam work arrays of :func:`mapper_step`, allocated once for a beam layout.

    ``fb`` rows: d_hat, slope, d_front, thr, dist, r_sel, b_sel, cb_sel, sb_sel, var_r_sel, var_b_sel, ca, sa,
    r_grid, seg_stamp, the beam angles the buffers were made for, the scan's surface gaps; ``bb`` rows: moving_prev, src_moving,
    established, free, keep, veiled, motion; ``ib`` rows: stale, sel, seg, seg_start, seg_len.
    """

    def __init__(self, angles: NDArray[np.float64]) -> None:
        B = int(angles.shape[0])
        self.fb = np.zeros((17, B))
        self.fb[15] = angles
        self.bb = np.zeros((7, B), dtype=np.bool_)
        self.ib = np.zeros((5, B), dtype=np.int64)
        self.lab0 = np.zeros(B, dtype=np.int8)
        ca, sa = cos_sin(np.ascontiguousarray(angles, dtype=np.float64))
        self.fb[11] = ca
        self.fb[12] = sa

    @property
    def beams(self) -> int:
        return int(self.fb.shape[1])

    @property
    def angles(self) -> NDArray[np.float64]:
        """The beam angles the buffers were made for (a read-only view)."""
        view = self.fb[15].view()
        view.flags.writeable = False
        return view


# ---------------------------------------------------------------------------------- pieces
@njit(cache=True, nogil=True)
def free_at(L, gx, gy, reach, below):  # pragma: no cover - compiled
    """Cell ``(gx, gy)`` (continuous cell units) and its neighbours within ``reach`` all below ``below``."""
    H, W = L.shape
    ix = math.floor(gx)
    iy = math.floor(gy)
    if ix < reach or iy < reach or ix >= W - reach or iy >= H - reach:
        return False
    for dy in range(-reach, reach + 1):
        for dx in range(-reach, reach + 1):
            if not L[iy + dy, ix + dx] < below:
                return False
    return True


@njit(cache=True, nogil=True)
def map_evidence(
    x,
    r,
    ca,
    sa,
    mox,
    moy,
    minv,
    voxel,
    index,
    means,
    counts,
    born,
    L,
    gox,
    goy,
    ginv,
    map_far,
    free_l,
    strict_l,
    min_count,
    born_before,
    dist,
    established,
    free,
    stale,
):  # pragma: no cover - compiled
    """The adaptive gate's evidence from the maps built so far, per beam.

    For the beam's point placed with the pose ``x``: the distance to the nearest static-map point
    within ``map_far`` (inf if none), whether that point is established (``counts >= min_count``
    or born at or before ``born_before``), whether the point lies in known free space (its cell
    and 8 neighbours below ``free_l``, or its own cell below ``strict_l``), and the index of a
    nearest map point that itself lies in free space (stale, to remove; -1 otherwise). ``ca, sa``
    are the cosines and sines of the beam angles.
    """
    c = math.cos(x[2])
    s = math.sin(x[2])
    for j in range(r.shape[0]):
        dist[j] = np.inf
        established[j] = False
        free[j] = False
        stale[j] = -1
        if not math.isfinite(r[j]):
            continue
        lx = r[j] * ca[j]
        ly = r[j] * sa[j]
        px = x[0] + c * lx - s * ly
        py = x[1] + s * lx + c * ly
        j1, _ = _nearest_one(px, py, mox, moy, minv, voxel, index, means, map_far)
        if j1 >= 0:
            mx = means[j1, 0]
            my = means[j1, 1]
            if free_at(L, (mx - gox) * ginv, (my - goy) * ginv, 1, free_l):
                stale[j] = j1
            else:
                dist[j] = math.hypot(mx - px, my - py)
                established[j] = counts[j1] >= min_count or born[j1] <= born_before
        gx = (px - gox) * ginv
        gy = (py - goy) * ginv
        free[j] = free_at(L, gx, gy, 1, free_l) or free_at(L, gx, gy, 0, strict_l)


@njit(cache=True, nogil=True)
def veiled_beams(r, ca, sa, cos_max, full, out):  # pragma: no cover - compiled
    """``out[j]``: beam ``j``'s point is veiled (see :func:`mapping.estimation.mapper.veiled_points`).

    The segment from the point to a neighbouring beam's point runs within the veil angle of the
    beam's own line: ``|u_j . (p_k - p_j)| > cos_max |p_k - p_j|`` for ``k = j - 1`` or ``j + 1``.
    ``ca, sa`` are the cosines and sines of the beam angles; with ``full`` the first and last beams
    are neighbours. A beam or neighbour without a return veils nothing.
    """
    B = r.shape[0]
    for j in range(B):
        out[j] = False
    if B < 3:
        return
    for j in range(B):
        if not math.isfinite(r[j]):
            continue
        px = r[j] * ca[j]
        py = r[j] * sa[j]
        for side in (-1, 1):
            k = j + side
            if k < 0 or k >= B:
                if not full:
                    continue
                k %= B
            if not math.isfinite(r[k]):
                continue
            dx = r[k] * ca[k] - px
            dy = r[k] * sa[k] - py
            norm = math.hypot(dx, dy)
            if norm > 1e-9 and abs(ca[j] * dx + sa[j] * dy) > cos_max * norm:
                out[j] = True


@njit(cache=True, nogil=True)
def _off_line(r, ca, sa, j, k1, k2, tol):  # pragma: no cover - compiled
    """Point ``j`` lies farther than ``tol`` from the line through the points of beams ``k1`` and ``k2``."""
    ax = r[k2] * ca[k2]
    ay = r[k2] * sa[k2]
    ux = r[k1] * ca[k1] - ax
    uy = r[k1] * sa[k1] - ay
    n = math.hypot(ux, uy)
    if not n > 1e-9:
        return True
    return abs(ux * (r[j] * sa[j] - ay) - uy * (r[j] * ca[j] - ax)) > tol * n


@njit(cache=True, nogil=True)
def mixed_pixel_beams(r, ca, sa, tol, full, out):  # pragma: no cover - compiled
    """``out[j] |= ``: beam ``j``'s point is a mixed pixel (see :func:`mapping.estimation.mapper.mixed_pixels`).

    Its range lies between its neighbours' ranges, more than ``tol`` from each, and the point lies
    more than ``tol`` from both lines continued from the two points before it and the two after it
    (``j-2, j-1`` and ``j+1, j+2``). Beams without all four neighbours' returns are not tested.
    """
    B = r.shape[0]
    if B < 5:
        return
    for j in range(B):
        if not full and (j < 2 or j > B - 3):
            continue
        km2 = (j - 2) % B
        km1 = (j - 1) % B
        kp1 = (j + 1) % B
        kp2 = (j + 2) % B
        if not (
            math.isfinite(r[j])
            and math.isfinite(r[km2])
            and math.isfinite(r[km1])
            and math.isfinite(r[kp1])
            and math.isfinite(r[kp2])
        ):
            continue
        lo = min(r[km1], r[kp1])
        hi = max(r[km1], r[kp1])
        if not (lo + tol < r[j] < hi - tol):
            continue
        if _off_line(r, ca, sa, j, km2, km1, tol) and _off_line(r, ca, sa, j, kp2, kp1, tol):
            out[j] = True


@njit(cache=True, nogil=True)
def _try_sigmas(x, P, scale):  # pragma: no cover - compiled
    """:func:`_sigmas_fast` of the 3-state pose (its Cholesky factor by :func:`_cholesky3`), or
    ``(False, zeros)`` where the factor fails."""
    n = x.shape[0]
    out = np.zeros((2 * n + 1, n))
    L = np.empty((3, 3))
    if n != 3 or not _cholesky3(scale * P, L):
        return False, out
    for q in range(n):
        out[0, q] = x[q]
    for i in range(n):
        for q in range(n):
            out[1 + i, q] = x[q] + L[q, i]
            out[1 + n + i, q] = x[q] - L[q, i]
    return True, out


@njit(cache=True, nogil=True)
def _densify_bound(r, gaps, spacing):  # pragma: no cover - compiled
    """Most points :func:`~mapping.estimation.point_map._densify` can return for any subset of this
    scan's returns (``gaps``: the scan's :func:`~mapping.estimation.point_map._surface_gaps`)."""
    B = r.shape[0]
    total = 0
    for i in range(B):
        if math.isfinite(r[i]):
            total += 1
        if gaps[i] >= 0.0:
            total += max(int(gaps[i] / spacing), 0)
    return total


@njit(cache=True, nogil=True)
def _remove_voxel(j, index, sums, counts, cells):  # pragma: no cover - compiled
    """Remove live voxel ``j`` of the point map; returns 1 if it was live."""
    if counts[j] > 0:
        index[cells[j, 0], cells[j, 1]] = -1
        counts[j] = 0.0
        sums[j, 0] = 0.0
        sums[j, 1] = 0.0
        return 1
    return 0


@njit(cache=True, nogil=True)
def _keep_pd3(P, P_prior):  # pragma: no cover - compiled
    """:func:`mapping.estimation.scan_filter._keep_positive_definite` for a 3 x 3 ``P``."""
    S = 0.5 * (P + P.T)
    a = S[0, 0]
    b = S[0, 1]
    c = S[0, 2]
    e = S[1, 1]
    f = S[1, 2]
    i = S[2, 2]
    m2 = a * e - b * b
    det = a * (e * i - f * f) - b * (b * i - f * c) + c * (b * f - e * c)
    if a > 0.0 and m2 > 0.0 and det > 0.0:
        return S
    w, V = np.linalg.eigh(S)
    floor = 1e-9 * max(np.trace(P_prior), 1e-12)
    return (V * np.maximum(w, floor)) @ V.T


# ---------------------------------------------------------------------------------- the step
@njit(cache=True, nogil=True)
def mapper_step(
    pf,
    pi,
    x,
    P,
    Q,
    x_prev,
    r,
    a,
    u,
    compass,
    first,
    prev_r,
    prev_labels,
    step_index,
    index,
    sums,
    counts,
    cells,
    means,
    born,
    nl,
    L,
    L_open,
    moved_at,
    flag_at,
    mark,
    miss,
    slot,
    Wm,
    Wc,
    fb,
    bb,
    ib,
    lab0,
    labels,
    times,
    info,
):  # pragma: no cover - compiled
    """One scan: predict, gate, update, insert, prune, occupancy (in place); the first scan
    (``first``) only inserts and integrates, at the known start pose (``Mapper._first``).

    Parameters
    ----------
    pf, pi : the float and integer parameters (:func:`pack_params`)
    x, P, Q : (3,), (3, 3), (3, 3)
        The filter's state and covariance (updated) and the process noise of this prediction (written).
    x_prev : (3,)
        The posterior of the previous scan (the gate's motion estimate starts there).
    r, a : (B,)
        Ranges (NaN for no return) and beam angles.
    u : (3,)
        Odometry increment.
    compass : float
        Measured heading, NaN for none.
    first : bool
        The run's first scan: no prediction, gate or update; every return is static and enters both
        maps (``prev_r``, ``prev_labels``, ``x_prev`` and ``u`` are not read).
    prev_r, prev_labels : (B,)
        The previous scan's ranges and gate labels.
    step_index : int
        The scan number (the birth stamp of new map voxels, the prune schedule).
    index, sums, counts, cells, means, born : the point map's arrays
    nl : (2,) int64
        The point map's used slots and live voxels (updated).
    L, L_open, mark, miss : the occupancy grid's log odds, its count per block of cells above the free
        clamp, scan marks and this scan's misses; slot : its mark slot
    moved_at, flag_at : (H, W), (5, H, W) the adaptive gate's track memory (:func:`~mapping.estimation.gate.track_memory`)
    Wm, Wc : the sigma points' weights
    fb, bb, ib, lab0 : the work arrays of a :class:`StepBuffers`
    labels : (B,) int8
        Receives the gate labels.
    times : (5,) int64
        Receives clock readings (ns) at the start and after prediction, gate, update and occupancy.
    info : (4,) int64
        Receives points offered, points used, update passes, and for :data:`NEED_CAPACITY` the
        room needed.

    Returns
    -------
    int
        :data:`OK` or one of the hand-back codes (:data:`NEW_LAYOUT` first when ``a`` are not the
        angles ``fb`` was made for).
    """
    times[0] = clock_ns()
    alpha1 = pf[0]
    alpha2 = pf[1]
    alpha3 = pf[2]
    alpha4 = pf[3]
    rot_var0 = pf[4]
    trans_var0 = pf[5]
    sigma_scale = pf[6]
    compass_var = pf[7]
    epsilon = pf[8]
    eps_c4 = pf[9]
    eps_range3 = pf[10]
    jump_abs = pf[11]
    jump_rel = pf[12]
    a0 = pf[13]
    da = pf[14]
    threshold_var0 = pf[15]
    chi2 = pf[16]
    map_near = pf[17]
    map_far = pf[18]
    free_logodds = pf[19]
    free_logodds_strict = pf[20]
    map_established = pf[21]
    object_extent = pf[22]
    object_fraction = pf[23]
    var_r = pf[24]
    r_inflation = pf[25]
    bearing_var = pf[26]
    map_var = pf[27]
    max_correspondence = pf[28]
    huber_k = pf[29]
    chi2_cut = pf[30]
    pm_ox = pf[31]
    pm_oy = pf[32]
    pm_inv = pf[33]
    pm_voxel = pf[34]
    densify_spacing = pf[35]
    densify_jump_abs = pf[36]
    densify_jump_rel = pf[37]
    g_ox = pf[38]
    g_oy = pf[39]
    g_inv = pf[40]
    g_res = pf[41]
    clear = pf[42]
    l_hit = pf[43]
    l_miss = pf[44]
    l_min = pf[45]
    l_max = pf[46]
    surface_jump = pf[47]
    surface_jump_rel = pf[48]
    l_miss_far = pf[49]
    miss_near = pf[50]
    veil_cos = pf[51]
    mixed_tol = pf[52]
    hold_scans = pf[53]
    hold_gap = pf[54]
    hold_jump_rel = pf[55]
    accept_persistent = pf[56]
    hold_coast = pf[57]
    person_width = pf[58]
    person_radius = pf[59]
    person_line = pf[60]
    person_corner_ratio = pf[61]
    use_compass = pi[0] != 0
    gate = pi[1]
    max_span = pi[2]
    full = pi[3] != 0
    map_age = pi[4]
    use_unconfirmed = pi[5] != 0
    max_points = pi[6]
    iterations = pi[7]
    coarse_stride = pi[8]
    prune_every = pi[9]
    veil = pi[10] != 0
    veil_full = pi[11] != 0
    mixed = pi[12] != 0
    hold_reach = pi[13]
    hold_coast_reach = pi[14]
    person_points = pi[15]
    ray_stride = pi[16]
    d_hat = fb[0]
    slope = fb[1]
    d_front = fb[2]
    thr = fb[3]
    dist = fb[4]
    r_sel = fb[5]
    b_sel = fb[6]
    cb_sel = fb[7]
    sb_sel = fb[8]
    var_r_sel = fb[9]
    var_b_sel = fb[10]
    ca = fb[11]
    sa = fb[12]
    moving_prev = bb[0]
    src_moving = bb[1]
    established = bb[2]
    free = bb[3]
    keep = bb[4]
    veiled = bb[5]
    r_grid = fb[13]
    motion = bb[6]
    stale = ib[0]
    sel = ib[1]
    B = r.shape[0]
    info[0] = 0
    info[1] = 0
    info[2] = 0
    info[3] = 0
    if B != fb.shape[1]:
        return NEW_LAYOUT
    for j in range(B):  # the same angles as the buffers' (NaN equal to NaN)
        if not (a[j] == fb[15, j] or (a[j] != a[j] and fb[15, j] != fb[15, j])):
            return NEW_LAYOUT
    gaps = fb[16]
    _surface_gaps(r, ca, sa, densify_jump_abs, densify_jump_rel, gaps)
    need = _densify_bound(r, gaps, densify_spacing)
    if nl[0] + need > counts.shape[0]:
        info[3] = need
        return NEED_CAPACITY

    # ---- prediction (ScanPoseFilter.predict) and compass (update_compass)
    if not first:
        Qn = _odometry_q(x[2], u[0], u[1], u[2], alpha1, alpha2, alpha3, alpha4, rot_var0, trans_var0)
        ok, sig = _try_sigmas(x, P, sigma_scale)
        if not ok:
            return FALLBACK_PREDICT
        xn, Pn = _predict_fast(sig, u, Qn, Wm, Wc)
        xn[2] = wrap_angle_jit(xn[2])
        if use_compass and math.isfinite(compass):
            xn, Pn = _compass_update(xn, Pn, compass, compass_var)
        for q in range(3):
            x[q] = xn[q]
            for s in range(3):
                P[q, s] = Pn[q, s]
                Q[q, s] = Qn[q, s]
    times[1] = clock_ns()

    # ---- gate (Mapper._gate); the first scan's returns are all static
    if gate == 0 or first:
        for j in range(B):
            labels[j] = STATIC if math.isfinite(r[j]) else NO_RETURN
    else:
        # the motion estimate from the previous posterior to this prediction, in the previous frame
        c = math.cos(x_prev[2])
        s = math.sin(x_prev[2])
        ddx = x[0] - x_prev[0]
        ddy = x[1] - x_prev[1]
        m0 = c * ddx + s * ddy
        m1 = -s * ddx + c * ddy
        m2 = wrap_angle_jit(x[2] - x_prev[2])
        for j in range(B):
            moving_prev[j] = prev_labels[j] == MOVING
        _predict(
            prev_r,
            ca,
            sa,
            moving_prev,
            r,
            m0,
            m1,
            m2,
            jump_abs,
            jump_rel,
            a0,
            da,
            full,
            max_span,
            d_hat,
            slope,
            d_front,
            src_moving,
        )
        if gate == 1:
            eps = epsilon
            if math.isnan(eps):
                sx = math.sqrt(max(Q[0, 0], Q[1, 1], 0.0))
                eps = eps_c4 * sx + eps_range3
            for j in range(B):
                thr[j] = eps
            _classify(r, d_hat, d_front, src_moving, thr, labels)
        else:
            # Q in the previous robot frame: R(-theta_prev) Q R(-theta_prev)^T
            cr = math.cos(-x_prev[2])
            sr = math.sin(-x_prev[2])
            Rm = np.array([[cr, -sr, 0.0], [sr, cr, 0.0], [0.0, 0.0, 1.0]])
            Q_rel = _matmul3(_matmul3(Rm, Q), Rm.T)
            _threshold(r, ca, sa, slope, Q_rel, threshold_var0, chi2, thr)
            map_evidence(
                x,
                r,
                ca,
                sa,
                pm_ox,
                pm_oy,
                pm_inv,
                pm_voxel,
                index,
                means,
                counts,
                born,
                L,
                g_ox,
                g_oy,
                g_inv,
                map_far,
                free_logodds,
                free_logodds_strict,
                map_established,
                step_index - map_age,
                dist,
                established,
                free,
                stale,
            )
            for j in range(B):  # map points in known free space: a mover once taken for static
                if stale[j] >= 0:
                    nl[1] -= _remove_voxel(stale[j], index, sums, counts, cells)
            _classify(r, d_hat, d_front, src_moving, thr, lab0)
            if hold_scans > 0.0:
                for j in range(B):
                    motion[j] = lab0[j] == MOVING and not (established[j] and dist[j] <= map_near)
            _map_rules(lab0, dist, free, established, map_near, map_far)
            _propagate(r, ca, sa, lab0, full, jump_abs, jump_rel, object_extent, object_fraction, labels)
            if hold_scans > 0.0:
                _hold_tracked(
                    r,
                    ca,
                    sa,
                    x,
                    g_ox,
                    g_oy,
                    g_inv,
                    motion,
                    dist,
                    established,
                    map_near,
                    object_fraction,
                    full,
                    jump_abs,
                    hold_jump_rel,
                    object_extent,
                    moved_at,
                    flag_at,
                    L,
                    float(step_index),
                    hold_scans,
                    hold_gap,
                    accept_persistent,
                    hold_reach,
                    hold_coast,
                    hold_coast_reach,
                    person_points,
                    person_width,
                    person_radius,
                    person_line,
                    person_corner_ratio,
                    ib[2],
                    ib[3],
                    ib[4],
                    fb[14],
                    labels,
                )
    times[2] = clock_ns()

    # ---- veiled points and mixed pixels enter neither map nor the update, and neither mark nor clear cells
    if veil:
        veiled_beams(r, ca, sa, veil_cos, veil_full, veiled)
    else:
        for j in range(B):
            veiled[j] = False
    if mixed:
        mixed_pixel_beams(r, ca, sa, mixed_tol, veil_full, veiled)

    # ---- scan update (ScanPoseFilter.update_scan)
    m = 0
    for j in range(B):
        use = labels[j] == STATIC or (use_unconfirmed and labels[j] == UNCONFIRMED)
        if use and not veiled[j] and math.isfinite(r[j]) and r[j] > 0.0:
            sel[m] = j
            m += 1
    if max_points > 0 and m > max_points:
        # numpy.linspace(0, m - 1, max_points).astype(int64), element by element
        num = max_points
        if num == 1:
            sel[0] = sel[0]
        else:
            step = (m - 1.0) / (num - 1)
            for t in range(num - 1):
                sel[t] = sel[int(t * step + 0.0)]
            sel[num - 1] = sel[m - 1]
        m = num
    info[0] = m
    if m > 0 and nl[1] > 0 and not first:
        for t in range(m):
            rj = r[sel[t]]
            r_sel[t] = rj
            b_sel[t] = a[sel[t]]
            cb_sel[t] = ca[sel[t]]
            sb_sel[t] = sa[sel[t]]
            var_r_sel[t] = var_r
            var_b_sel[t] = r_inflation * (bearing_var + map_var / (rj * rj))
        x_pred = x.copy()
        P_pred = P.copy()
        ok, sig = _try_sigmas(x_pred, P_pred, sigma_scale)
        if not ok:
            return FALLBACK_UPDATE
        Xc = sig - x_pred
        for i in range(Xc.shape[0]):
            Xc[i, 2] = wrap_angle_jit(Xc[i, 2])
        x_new = x_pred.copy()
        dP = np.zeros((3, 3))
        passes, _, used = _iterated_update(
            sig,
            Wm,
            Wc,
            Xc,
            x_pred,
            r_sel[:m],
            b_sel[:m],
            cb_sel[:m],
            sb_sel[:m],
            var_r_sel[:m],
            var_b_sel[:m],
            pm_ox,
            pm_oy,
            pm_inv,
            pm_voxel,
            index,
            means,
            max_correspondence,
            iterations,
            huber_k,
            chi2_cut,
            coarse_stride,
            x_new,
            dP,
        )
        info[1] = used
        info[2] = passes
        if passes:
            Pk = _keep_pd3(P_pred - dP, P_pred)
            for q in range(3):
                x[q] = x_new[q]
                for s in range(3):
                    P[q, s] = Pk[q, s]
    for q in range(3):
        if not math.isfinite(x[q]):
            return DIVERGED
        for s in range(3):
            if not math.isfinite(P[q, s]):
                return DIVERGED

    # ---- insertion of the static points (ScanPoseFilter.insert) and pruning (Mapper._prune)
    for j in range(B):
        keep[j] = labels[j] == STATIC and math.isfinite(r[j]) and not veiled[j]
    pts = _densify(x[0], x[1], x[2], r, ca, sa, keep, gaps, densify_spacing)
    n0 = nl[0]
    n1 = _insert(
        np.ascontiguousarray(pts[:, 0]),
        np.ascontiguousarray(pts[:, 1]),
        pm_ox,
        pm_oy,
        pm_inv,
        index,
        sums,
        counts,
        cells,
        means,
        born,
        step_index,
        n0,
    )
    nl[0] = n1
    nl[1] += n1 - n0
    if prune_every > 0 and step_index % prune_every == 0 and not first:
        for j in range(nl[0]):
            if counts[j] > 0 and free_at(
                L, (means[j, 0] - g_ox) / g_res, (means[j, 1] - g_oy) / g_res, 1, free_logodds
            ):
                nl[1] -= _remove_voxel(j, index, sums, counts, cells)
    times[3] = clock_ns()

    # ---- occupancy (OccupancyGrid.update)
    for j in range(B):
        keep[j] = math.isfinite(r[j]) and labels[j] != MOVING and not veiled[j]
        r_grid[j] = 0.0 if veiled[j] else r[j]
    _integrate_scan(
        L,
        L_open,
        mark,
        miss,
        slot,
        (x[0] - g_ox) * g_inv,
        (x[1] - g_oy) * g_inv,
        x[2],
        r_grid,
        ca,
        sa,
        True,
        keep,
        g_inv,
        clear,
        l_hit,
        l_miss,
        l_min,
        l_max,
        surface_jump,
        surface_jump_rel,
        l_miss_far,
        miss_near,
        1 if first else ray_stride,  # the first scan traces every ray, as Mapper._first
        0 if first else step_index % ray_stride,
    )
    times[4] = clock_ns()
    return OK


drop_stale_kernels(__name__)  # cached kernels compile in other modules' kernels: mapping.core.jit_cache
