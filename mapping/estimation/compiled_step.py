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
"""

from __future__ import annotations

import math
import time
from typing import NamedTuple

import numpy as np
from numba import config as numba_config
from numba import njit, types
from numba.core import cgutils
from numba.extending import intrinsic
from numpy.typing import NDArray

from mapping.core.se2 import cos_sin, wrap_angle_jit
from mapping.estimation.gate import (
    MOVING,
    NO_RETURN,
    STATIC,
    UNCONFIRMED,
    _classify,
    _map_rules,
    _predict,
    _propagate,
    _threshold,
)
from mapping.estimation.occupancy import _integrate_scan
from mapping.estimation.scan_filter import (
    _compass_update,
    _densified_points,
    _insert,
    _iterated_update,
    _nearest_one,
    _odometry_q,
    _predict_fast,
    _sigmas_fast,
)

__all__ = [
    "DIVERGED",
    "FALLBACK_PREDICT",
    "FALLBACK_UPDATE",
    "NEED_CAPACITY",
    "OK",
    "StepBuffers",
    "StepParams",
    "free_at",
    "map_evidence",
    "mapper_step",
]

# what mapper_step returns
OK = 0
NEED_CAPACITY = 1  # the point map needs room for info[3] more points; nothing was changed
FALLBACK_PREDICT = 2  # the prediction's sigma points need the repaired Cholesky; nothing was changed
FALLBACK_UPDATE = 3  # the update's sigma points need it; prediction and gate are done (x, P, Q, labels)
DIVERGED = 4  # the posterior is not finite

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
    g_ox: float
    g_oy: float
    g_inv: float  # cells per metre
    g_res: float  # metres per cell
    clear: float  # no-return clearing distance, cells
    l_hit: float
    l_miss: float
    l_min: float
    l_max: float


class StepBuffers(NamedTuple):
    """Per-beam work arrays of :func:`mapper_step`, allocated once for a beam count."""

    moving_prev: NDArray[np.bool_]
    d_hat: NDArray[np.float64]
    slope: NDArray[np.float64]
    d_front: NDArray[np.float64]
    src_moving: NDArray[np.bool_]
    thr: NDArray[np.float64]
    dist: NDArray[np.float64]
    established: NDArray[np.bool_]
    free: NDArray[np.bool_]
    stale: NDArray[np.int64]
    lab0: NDArray[np.int8]
    keep: NDArray[np.bool_]
    r_sel: NDArray[np.float64]
    b_sel: NDArray[np.float64]
    cb_sel: NDArray[np.float64]
    sb_sel: NDArray[np.float64]
    var_r: NDArray[np.float64]
    var_b: NDArray[np.float64]
    sel: NDArray[np.int64]
    x_new: NDArray[np.float64]
    dP: NDArray[np.float64]
    ca: NDArray[np.float64]  # cos and sin of the beam angles
    sa: NDArray[np.float64]

    @classmethod
    def allocate(cls, angles: NDArray[np.float64]) -> StepBuffers:
        """Buffers for scans with these beam angles."""
        B = int(angles.shape[0])
        ca, sa = cos_sin(np.ascontiguousarray(angles, dtype=np.float64))
        f = lambda: np.zeros(B)  # noqa: E731
        b = lambda: np.zeros(B, dtype=np.bool_)  # noqa: E731
        return cls(
            moving_prev=b(),
            d_hat=f(),
            slope=f(),
            d_front=f(),
            src_moving=b(),
            thr=f(),
            dist=f(),
            established=b(),
            free=b(),
            stale=np.zeros(B, dtype=np.int64),
            lab0=np.zeros(B, dtype=np.int8),
            keep=b(),
            r_sel=f(),
            b_sel=f(),
            cb_sel=f(),
            sb_sel=f(),
            var_r=f(),
            var_b=f(),
            sel=np.zeros(B, dtype=np.int64),
            x_new=np.zeros(3),
            dP=np.zeros((3, 3)),
            ca=ca,
            sa=sa,
        )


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
def _try_sigmas(x, P, scale):  # pragma: no cover - compiled
    """:func:`_sigmas_fast`, or ``(False, zeros)`` where the Cholesky factor fails."""
    try:
        return True, _sigmas_fast(x, P, scale)
    except Exception:
        return False, np.zeros((2 * x.shape[0] + 1, x.shape[0]))


@njit(cache=True, nogil=True)
def _densify_bound(r, ca, sa, spacing, jump_abs, jump_rel):  # pragma: no cover - compiled
    """Most points :func:`_densified_points` can return for any subset of this scan's returns."""
    B = r.shape[0]
    total = 0
    for i in range(B):
        if math.isfinite(r[i]):
            total += 1
    for i in range(B - 1):
        if (
            math.isfinite(r[i])
            and math.isfinite(r[i + 1])
            and abs(r[i] - r[i + 1]) <= jump_abs + jump_rel * min(r[i], r[i + 1])
        ):
            gap = math.hypot(r[i + 1] * ca[i + 1] - r[i] * ca[i], r[i + 1] * sa[i + 1] - r[i] * sa[i])
            total += max(int(gap / spacing), 0)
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
    p,
    x,
    P,
    Q,
    x_prev,
    r,
    a,
    u,
    compass,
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
    mark,
    slot,
    Wm,
    Wc,
    buf,
    labels,
    times,
    info,
):  # pragma: no cover - compiled
    """One scan after the first: predict, gate, update, insert, prune, occupancy (in place).

    Parameters
    ----------
    p : StepParams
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
    prev_r, prev_labels : (B,)
        The previous scan's ranges and gate labels.
    step_index : int
        The scan number (the birth stamp of new map voxels, the prune schedule).
    index, sums, counts, cells, means, born : the point map's arrays
    nl : (2,) int64
        The point map's used slots and live voxels (updated).
    L, mark : the occupancy grid's log odds and scan marks; slot : its mark slot for this scan
    Wm, Wc : the sigma points' weights
    buf : StepBuffers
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
        :data:`OK` or one of the hand-back codes.
    """
    times[0] = clock_ns()
    B = r.shape[0]
    info[0] = 0
    info[1] = 0
    info[2] = 0
    info[3] = 0
    ca = buf.ca
    sa = buf.sa
    need = _densify_bound(r, ca, sa, p.densify_spacing, p.densify_jump_abs, p.densify_jump_rel)
    if nl[0] + need > counts.shape[0]:
        info[3] = need
        return NEED_CAPACITY

    # ---- prediction (ScanPoseFilter.predict) and compass (update_compass)
    Qn = _odometry_q(x[2], u[0], u[1], u[2], p.alpha1, p.alpha2, p.alpha3, p.alpha4, p.rot_var0, p.trans_var0)
    ok, sig = _try_sigmas(x, P, p.sigma_scale)
    if not ok:
        return FALLBACK_PREDICT
    xn, Pn = _predict_fast(sig, u, Qn, Wm, Wc)
    xn[2] = wrap_angle_jit(xn[2])
    if p.use_compass and math.isfinite(compass):
        xn, Pn = _compass_update(xn, Pn, compass, p.compass_var)
    for q in range(3):
        x[q] = xn[q]
        for s in range(3):
            P[q, s] = Pn[q, s]
            Q[q, s] = Qn[q, s]
    times[1] = clock_ns()

    # ---- gate (Mapper._gate)
    if p.gate == 0:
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
            buf.moving_prev[j] = prev_labels[j] == MOVING
        _predict(
            prev_r,
            ca,
            sa,
            buf.moving_prev,
            r,
            m0,
            m1,
            m2,
            p.jump_abs,
            p.jump_rel,
            p.a0,
            p.da,
            p.full,
            p.max_span,
            buf.d_hat,
            buf.slope,
            buf.d_front,
            buf.src_moving,
        )
        if p.gate == 1:
            eps = p.epsilon
            if math.isnan(eps):
                sx = math.sqrt(max(Q[0, 0], Q[1, 1], 0.0))
                eps = p.eps_c4 * sx + p.eps_range3
            for j in range(B):
                buf.thr[j] = eps
            _classify(r, buf.d_hat, buf.d_front, buf.src_moving, buf.thr, labels)
        else:
            # Q in the previous robot frame: R(-theta_prev) Q R(-theta_prev)^T
            cr = math.cos(-x_prev[2])
            sr = math.sin(-x_prev[2])
            Rm = np.array([[cr, -sr, 0.0], [sr, cr, 0.0], [0.0, 0.0, 1.0]])
            Q_rel = Rm @ Q @ Rm.T
            _threshold(r, ca, sa, buf.slope, Q_rel, p.threshold_var0, p.chi2, buf.thr)
            map_evidence(
                x,
                r,
                ca,
                sa,
                p.pm_ox,
                p.pm_oy,
                p.pm_inv,
                p.pm_voxel,
                index,
                means,
                counts,
                born,
                L,
                p.g_ox,
                p.g_oy,
                p.g_inv,
                p.map_far,
                p.free_logodds,
                p.free_logodds_strict,
                p.map_established,
                step_index - p.map_age,
                buf.dist,
                buf.established,
                buf.free,
                buf.stale,
            )
            for j in range(B):  # map points in known free space: a mover once taken for static
                if buf.stale[j] >= 0:
                    nl[1] -= _remove_voxel(buf.stale[j], index, sums, counts, cells)
            _classify(r, buf.d_hat, buf.d_front, buf.src_moving, buf.thr, buf.lab0)
            _map_rules(buf.lab0, buf.dist, buf.free, buf.established, p.map_near, p.map_far)
            _propagate(
                r, ca, sa, buf.lab0, p.full, p.jump_abs, p.jump_rel, p.object_extent, p.object_fraction, labels
            )
    times[2] = clock_ns()

    # ---- scan update (ScanPoseFilter.update_scan)
    m = 0
    for j in range(B):
        use = labels[j] == STATIC or (p.use_unconfirmed and labels[j] == UNCONFIRMED)
        if use and math.isfinite(r[j]) and r[j] > 0.0:
            buf.sel[m] = j
            m += 1
    if p.max_points > 0 and m > p.max_points:
        # numpy.linspace(0, m - 1, max_points).astype(int64), element by element
        num = p.max_points
        if num == 1:
            buf.sel[0] = buf.sel[0]
        else:
            step = (m - 1.0) / (num - 1)
            for t in range(num - 1):
                buf.sel[t] = buf.sel[int(t * step + 0.0)]
            buf.sel[num - 1] = buf.sel[m - 1]
        m = num
    info[0] = m
    if m > 0 and nl[1] > 0:
        for t in range(m):
            rj = r[buf.sel[t]]
            buf.r_sel[t] = rj
            buf.b_sel[t] = a[buf.sel[t]]
            buf.cb_sel[t] = ca[buf.sel[t]]
            buf.sb_sel[t] = sa[buf.sel[t]]
            buf.var_r[t] = p.var_r
            buf.var_b[t] = p.r_inflation * (p.bearing_var + p.map_var / (rj * rj))
        x_pred = x.copy()
        P_pred = P.copy()
        ok, sig = _try_sigmas(x_pred, P_pred, p.sigma_scale)
        if not ok:
            return FALLBACK_UPDATE
        Xc = sig - x_pred
        for i in range(Xc.shape[0]):
            Xc[i, 2] = wrap_angle_jit(Xc[i, 2])
        for q in range(3):
            buf.x_new[q] = x_pred[q]
            for s in range(3):
                buf.dP[q, s] = 0.0
        passes, _, used = _iterated_update(
            sig,
            Wm,
            Wc,
            Xc,
            x_pred,
            buf.r_sel[:m],
            buf.b_sel[:m],
            buf.cb_sel[:m],
            buf.sb_sel[:m],
            buf.var_r[:m],
            buf.var_b[:m],
            p.pm_ox,
            p.pm_oy,
            p.pm_inv,
            p.pm_voxel,
            index,
            means,
            p.max_correspondence,
            p.iterations,
            p.huber_k,
            p.chi2_cut,
            p.coarse_stride,
            buf.x_new,
            buf.dP,
        )
        info[1] = used
        info[2] = passes
        if passes:
            Pk = _keep_pd3(P_pred - buf.dP, P_pred)
            for q in range(3):
                x[q] = buf.x_new[q]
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
        buf.keep[j] = labels[j] == STATIC and math.isfinite(r[j])
    pts = _densified_points(
        x[0], x[1], x[2], r, ca, sa, buf.keep, p.densify_spacing, p.densify_jump_abs, p.densify_jump_rel
    )
    n0 = nl[0]
    n1 = _insert(
        np.ascontiguousarray(pts[:, 0]),
        np.ascontiguousarray(pts[:, 1]),
        p.pm_ox,
        p.pm_oy,
        p.pm_inv,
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
    if p.prune_every > 0 and step_index % p.prune_every == 0:
        for j in range(nl[0]):
            if counts[j] > 0 and free_at(
                L, (means[j, 0] - p.g_ox) / p.g_res, (means[j, 1] - p.g_oy) / p.g_res, 1, p.free_logodds
            ):
                nl[1] -= _remove_voxel(j, index, sums, counts, cells)
    times[3] = clock_ns()

    # ---- occupancy (OccupancyGrid.update)
    for j in range(B):
        buf.keep[j] = math.isfinite(r[j]) and labels[j] != MOVING
    _integrate_scan(
        L,
        mark,
        slot,
        (x[0] - p.g_ox) * p.g_inv,
        (x[1] - p.g_oy) * p.g_inv,
        x[2],
        r,
        a,
        buf.keep,
        p.g_inv,
        p.clear,
        p.l_hit,
        p.l_miss,
        p.l_min,
        p.l_max,
    )
    times[4] = clock_ns()
    return OK
