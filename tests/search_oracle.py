"""The exhaustive search that the correlative branch-and-bound tests compare against."""

from __future__ import annotations

import math

import numpy as np


def exhaustive_match(L, E, fw, res, pose, pts, w, cfg, across, arc=None, behind=None):
    """Every rotation and cell of ``cfg``'s window on the field ``L`` (origin at 0, 0): ``(score, pose)`` of
    the best, with the prior of _best_first's leaves (``cfg.prior_sigma_m`` along the heading ahead,
    ``behind`` behind it when given, ``across`` across it, the arc, ``cfg.prior_sigma_deg`` on the turn) and
    with ``fw > 0`` the free-space factor of the evidence ``E`` (on ``L``'s grid)."""
    n = math.ceil(cfg.linear_window_m / res)
    step = math.radians(cfg.angular_step_deg)
    m = math.floor(math.radians(cfg.angular_window_deg) / step + 1e-9)
    wn = w / w[w > 0].sum()
    wt, wc = 1.0 / cfg.prior_sigma_m**2, 1.0 / across**2
    wb = wt if behind is None else 1.0 / behind**2
    wr = 1.0 / math.radians(cfg.prior_sigma_deg) ** 2
    ch, sh = math.cos(pose[2]), math.sin(pose[2])
    i, j = np.meshgrid(np.arange(2 * n + 1), np.arange(2 * n + 1), indexing="ij")
    ox, oy = (i - n) * res, (j - n) * res
    al, ac = ch * ox + sh * oy, -sh * ox + ch * oy
    q_t = 0.5 * (np.where(al >= 0.0, wt, wb) * al * al + wc * ac * ac)
    best, arg = -np.inf, None
    for k in range(2 * m + 1):
        th = pose[2] + step * (k - m)
        c, s = math.cos(th), math.sin(th)
        bx = np.floor((pose[0] - n * res - 0.0 + c * pts[:, 0] - s * pts[:, 1]) / res).astype(int)
        by = np.floor((pose[1] - n * res - 0.0 + s * pts[:, 0] + c * pts[:, 1]) / res).astype(int)
        r = by[None, None, :] + j[..., None]
        cc = bx[None, None, :] + i[..., None]
        ok = (r >= 0) & (r < L.shape[0]) & (cc >= 0) & (cc < L.shape[1])
        v = np.where(ok, L[np.clip(r, 0, L.shape[0] - 1), np.clip(cc, 0, L.shape[1] - 1)], 0.0)
        score = (v * wn).sum(axis=2)
        if fw > 0.0:
            f = np.where(ok & (w > 0), E[np.clip(r, 0, L.shape[0] - 1), np.clip(cc, 0, L.shape[1] - 1)], 0.0)
            score *= 1.0 - fw * (f * (1.0 - np.minimum(v, 1.0)) * np.maximum(wn, 0.0)).sum(axis=2)
        q = q_t + 0.5 * wr * ((k - m) * step) ** 2
        if arc is not None:
            cv, sv = math.cos(arc[2]), math.sin(arc[2])
            tx, ty = arc[0] + cv * al - sv * ac, arc[1] + sv * al + cv * ac
            phi = 0.5 * (arc[2] + (k - m) * step)
            along = math.cos(phi) * tx + math.sin(phi) * ty
            acr = -math.sin(phi) * tx + math.cos(phi) * ty
            q = q + 0.5 * acr**2 / (arc[3] + arc[4] * np.abs(along)) ** 2
        score = score * np.exp(-q)
        a = np.unravel_index(np.argmax(score), score.shape)
        if score[a] > best:
            best = float(score[a])
            arg = np.array([pose[0] + (a[0] - n) * res, pose[1] + (a[1] - n) * res, th])
    arg[2] = math.atan2(math.sin(arg[2]), math.cos(arg[2]))
    return best, arg
