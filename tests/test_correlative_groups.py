"""The branch and bound over rotation groups (correlative._best_first): the exhaustive best of the window, exactly.

Scans with far points (the groups' bounds take coarser levels or the top level's tiles for them), wide and
narrow rotation windows, every prior the front end uses (split along the heading, across, the arc), negative
weights and the observed free space; each against a brute force over every rotation and cell of the window.
"""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from mapping.estimation import correlative
from mapping.estimation.correlative import (
    CorrelativeConfig,
    FreeSpace,
    _arc_q_min,
    _box_prior_q,
    _cells_range,
    _group_bound,
    _group_prior,
    field_pyramid,
    pyramid_depth,
    pyramid_match,
)
from tests.search_oracle import exhaustive_match

pytestmark = pytest.mark.simd


def _scene(rng, size_m: float, res: float):
    """A field of walls (blurred segments, values in [0, 1]) over ``size_m`` and a noise floor: structure, so
    that the bounds cut, and no two poses tie."""
    cells = int(size_m / res)
    L = (rng.random((cells, cells)) ** 6 * 0.3).astype(np.float32)
    for _ in range(12):
        a, b = rng.uniform(0, cells, 2), rng.uniform(0, cells, 2)
        for t in np.linspace(0.0, 1.0, 4 * cells):
            x, y = (a + t * (b - a)).astype(int)
            L[max(y - 1, 0) : y + 2, max(x - 1, 0) : x + 2] = np.maximum(
                L[max(y - 1, 0) : y + 2, max(x - 1, 0) : x + 2], 0.8
            )
            L[y, x] = 1.0
    return L


@pytest.mark.parametrize("group_min", [1, None])
@pytest.mark.parametrize("seed", range(8))
def test_grouped_search_returns_the_exhaustive_best_pose(seed, group_min, monkeypatch):
    # group_min 1: every window's rotations in groups (by default only windows of GROUP_MIN_ROTATIONS or more)
    if group_min is not None:
        monkeypatch.setattr(correlative, "GROUP_MIN_ROTATIONS", group_min)
    rng = np.random.default_rng(1000 + seed)
    res = 0.05
    size = 24.0
    L = _scene(rng, size, res)
    E = rng.random(L.shape).astype(np.float32) if seed % 2 else np.zeros_like(L)
    fw = 0.6 if seed % 2 else 0.0
    # points near and far (up to 11 m: the groups' reach grows with range), some with negative weights
    npts = 50
    ang = rng.uniform(-math.pi, math.pi, npts)
    rng_m = np.where(rng.random(npts) < 0.3, rng.uniform(6.0, 11.0, npts), rng.uniform(0.3, 4.0, npts))
    pts = np.c_[rng_m * np.cos(ang), rng_m * np.sin(ang)]
    w = np.where(rng.random(npts) < 0.25, -rng.uniform(0.1, 1.0, npts), rng.uniform(0.5, 1.5, npts))
    window = [0.3, 0.6, 1.0][seed % 3]
    deg, step_deg = [(30.0, 1.0), (180.0, 1.0), (12.0, 0.5), (60.0, 2.0)][seed % 4]
    cfg = CorrelativeConfig(
        enabled=True,
        linear_window_m=window,
        angular_window_deg=deg,
        angular_step_deg=step_deg,
        resolution_m=res,
        prior_sigma_m=2.0,
        prior_sigma_deg=[180.0, 25.0][seed % 2],
        max_points=1000,
        min_score=0.0,
    )
    pose = np.array([size / 2 + rng.uniform(-0.5, 0.5), size / 2 + rng.uniform(-0.5, 0.5), rng.uniform(-3.0, 3.0)])
    across = [2.0, 0.5, 0.8, 1.2][seed % 4]
    behind = [2.0, 0.6][(seed // 2) % 2]
    arc = None if seed % 3 == 0 else (0.4, -0.1, math.radians(rng.uniform(-20.0, 20.0)), 0.3, 0.5)
    pyr = field_pyramid(L, (0.0, 0.0), res, pyramid_depth(window, res))
    free = FreeSpace(E, (0, 0), res) if fw > 0.0 else None
    got, score = pyramid_match(pyr, pose, pts, cfg, w, across, arc, behind, free, fw)
    # the pyramid's origin is one top block below and left of the field's: the field's cells in the brute force
    Ld = L.astype(np.float64)
    best, arg = exhaustive_match(Ld, E.astype(np.float64), fw, res, pose, pts, w, cfg, across, arc, behind)
    assert best > 0.0
    assert score == pytest.approx(best, rel=1e-9)
    np.testing.assert_allclose(got, arg, atol=1e-9)


@pytest.mark.parametrize("seed", range(4))
def test_arc_bound_over_a_group_is_below_the_arc_term_at_every_rotation_and_offset(seed):
    # _arc_q_min over a box of offsets and the chord directions within dphi: at most the exact arc term anywhere in them
    rng = np.random.default_rng(seed)
    arc = np.array([rng.uniform(-1, 1), rng.uniform(-1, 1), rng.uniform(-0.5, 0.5), 0.3, 0.5])
    heading = rng.uniform(-3, 3)
    ch, sh = math.cos(heading), math.sin(heading)
    cv, sv = math.cos(arc[2]), math.sin(arc[2])
    for _ in range(50):
        x0, y0 = rng.uniform(-3, 3, 2)
        x1, y1 = x0 + rng.uniform(0, 1.5), y0 + rng.uniform(0, 1.5)
        phi, dphi = rng.uniform(-1, 1), rng.uniform(0, 0.2)
        bound = _arc_q_min(x0, x1, y0, y1, ch, sh, arc, math.cos(phi), math.sin(phi), cv, sv, dphi)
        gx, gy, gp = np.meshgrid(np.linspace(x0, x1, 9), np.linspace(y0, y1, 9), np.linspace(phi - dphi, phi + dphi, 9))
        al, ac = ch * gx + sh * gy, -sh * gx + ch * gy
        tx, ty = arc[0] + cv * al - sv * ac, arc[1] + sv * al + cv * ac
        along = np.cos(gp) * tx + np.sin(gp) * ty
        across = -np.sin(gp) * tx + np.cos(gp) * ty
        exact = 0.5 * across**2 / (arc[3] + arc[4] * np.abs(along)) ** 2
        assert bound <= exact.min() + 1e-12
        # with no spread of directions, the box bound's own arc term (less its Gaussian part) is the same
        if dphi == 0.0:
            q0 = _box_prior_q(x0, x1, y0, y1, 0.0, 0.0, ch, sh, True, arc, math.cos(phi), math.sin(phi), cv, sv)
            assert bound * (1.0 - 1e-9) == pytest.approx(q0, rel=1e-12)


def _cells(px, py, theta, base_x, base_y, res):
    ix = np.empty(px.shape[0], np.int32)
    iy = np.empty(px.shape[0], np.int32)
    _cells_range(px, py, theta, base_x, base_y, res, ix, iy, 0, px.shape[0])
    return ix, iy


@pytest.mark.parametrize("seed", range(6))
def test_group_bound_holds_at_every_rotation_of_the_group_and_translation_of_the_block(seed):
    # a field that changes from cell to cell, and one or two points (a sum of many points' maxima over their
    # footprints bounds loosely, hiding a footprint one cell short of a rotation's reach); the group's bound
    # must be at least every member's score on the block
    rng = np.random.default_rng(50 + seed)
    res = 0.05
    L = cv2.GaussianBlur(rng.random((700, 700)).astype(np.float32), (0, 0), 2.0)
    L = ((L - L.min()) / (L.max() - L.min())) ** 6
    depth = 5 + seed % 3
    pyr = field_pyramid(L, (0.0, 0.0), res, depth)
    P = pyr.levels
    npts = 1 + seed % 2
    ang = rng.uniform(-math.pi, math.pi, npts)
    r = rng.uniform(0.2, 16.0, npts)
    px, py = r * np.cos(ang), r * np.sin(ang)
    w = rng.uniform(0.2, 1.0, npts)
    step = math.radians([0.5, 1.0, 2.0][seed % 3])
    base_x, base_y = 17.5 - pyr.origin[0], 17.5 - pyr.origin[1]
    worst = np.inf
    for _ in range(200):
        h = int(rng.integers(1, depth))
        k0 = int(rng.integers(0, 40))
        k1 = k0 + int(rng.integers(1, 24))
        kc = (k0 + k1) >> 1
        i0, j0 = (int(v) for v in rng.integers(-(1 << h), 3 << h, 2))
        scale = max(kc - k0, k1 - kc) * step * (1.0 + 1e-12) / res + 1e-12
        cx, cy = _cells(px, py, 0.3 + kc * step, base_x, base_y, res)
        bound = _group_bound(P, cx, cy, w, r, npts, h, i0, j0, scale)
        exact = 0.0
        for k in range(k0, k1 + 1):
            ix, iy = _cells(px, py, 0.3 + k * step, base_x, base_y, res)
            for i in range(i0, i0 + (1 << h)):
                rows = iy[None, :] + np.arange(j0, j0 + (1 << h))[:, None]
                cols = np.broadcast_to(ix + i, rows.shape)
                ok = (rows >= 0) & (rows < P.shape[1]) & (cols >= 0) & (cols < P.shape[2])
                v = np.where(ok, P[0][np.clip(rows, 0, P.shape[1] - 1), np.clip(cols, 0, P.shape[2] - 1)], 0.0)
                exact = max(exact, float((v * w).sum(axis=1).max()))
        assert bound >= exact * (1.0 - 1e-12)
        worst = min(worst, (bound - exact) / w.sum())
    assert worst < 0.05  # not trivially loose: some block's bound is near its best score


@pytest.mark.parametrize("use_arc", [False, True])
def test_group_prior_holds_at_every_rotation_of_the_group_and_translation_of_the_block(rng, use_arc):
    # _group_prior over a group of rotations and a block of cells: at least the exact prior of every member
    res, n, m = 0.05, 60, 180
    step = math.radians(0.5)
    wt, wc, wb, wr = 1.0 / 6.0**2, 1.0 / 0.7**2, 1.0 / 1.5**2, 1.0 / math.radians(30.0) ** 2
    heading = 0.7
    ch, sh = math.cos(heading), math.sin(heading)
    arc = np.array([1.2, 0.2, 0.4, 0.3, 0.5]) if use_arc else np.zeros(5)
    cv, sv = math.cos(arc[2]), math.sin(arc[2])
    for _ in range(40):
        h = int(rng.integers(1, 7))
        lo, lo2 = (int(v) for v in rng.integers(0, 2 * n + 1 - (1 << h), 2))
        up, up2 = lo + (1 << h) - 1, lo2 + (1 << h) - 1
        k0 = int(rng.integers(100, 260))
        k1 = k0 + int(rng.integers(0, 40))
        bound = _group_prior(
            lo, up, lo2, up2, n, res, k0, k1, m, step, wr, True, min(wt, wb), wc, ch, sh, use_arc, arc, cv, sv
        )
        i, j = np.meshgrid(np.arange(lo, up + 1), np.arange(lo2, up2 + 1))
        ox, oy = (i - n) * res, (j - n) * res
        al, ac = ch * ox + sh * oy, -sh * ox + ch * oy
        for k in range(k0, k1 + 1):
            q = 0.5 * wr * ((k - m) * step) ** 2 + 0.5 * (np.where(al >= 0.0, wt, wb) * al * al + wc * ac * ac)
            if use_arc:
                tx, ty = arc[0] + cv * al - sv * ac, arc[1] + sv * al + cv * ac
                phi = 0.5 * (arc[2] + (k - m) * step)
                along = math.cos(phi) * tx + math.sin(phi) * ty
                acr = -math.sin(phi) * tx + math.cos(phi) * ty
                q = q + 0.5 * acr**2 / (arc[3] + arc[4] * np.abs(along)) ** 2
            assert bound >= float(np.exp(-q).max()) * (1.0 - 1e-12)
