"""The pictures a recording draws, as plain arrays (no rerun): covariance ellipses, grey map images,
their downsampling and cropping, the plan's outline, the timing plot's range, and the checks on the
arrays a recorder is given."""

from __future__ import annotations

import functools

import numpy as np
from numpy.typing import ArrayLike, NDArray

from floorplans.floorplan import Floorplan
from mapping.core.errors import ConfigError
from mapping.outputs.recorder import ELLIPSE_POINTS, GREY_UNKNOWN, WALL_QUANTILE


def covariance_ellipse(
    mean: ArrayLike, P: ArrayLike, n_sigma: float = 2.0, n_points: int = ELLIPSE_POINTS
) -> NDArray[np.float64]:
    """Closed polyline of the ``n_sigma`` contour of a 2D Gaussian.

    The contour is the set ``{x : (x - mean)^T P^-1 (x - mean) = n_sigma^2}``, drawn as
    ``mean + n_sigma * V sqrt(Lambda) [cos t, sin t]^T`` with ``P = V Lambda V^T`` (Thrun, Burgard
    and Fox, *Probabilistic Robotics*, 2005, §3.2, the multivariate normal). For two dimensions the
    2-sigma ellipse holds ``1 - exp(-2) = 86.5 %`` of the probability.

    Parameters
    ----------
    mean
        ``(2,)`` centre in metres.
    P
        ``(2, 2)`` covariance in square metres; negative eigenvalues (round-off) are clipped to 0.
    n_sigma
        Mahalanobis radius of the contour.
    n_points
        Number of vertices; the first and last coincide, so the polyline is closed.

    Returns
    -------
    ``(n_points, 2)`` float64 points in metres.
    """
    mu = np.asarray(mean, dtype=np.float64).reshape(2)
    return mu + covariance_ellipses(np.asarray(P, dtype=np.float64).reshape(1, 2, 2), n_sigma, n_points)[0]


def covariance_ellipses(P: ArrayLike, n_sigma: float = 2.0, n_points: int = ELLIPSE_POINTS) -> NDArray[np.float64]:
    """:func:`covariance_ellipse` of a stack of ``(n, 2, 2)`` covariances about the origin: ``(n, n_points, 2)``."""
    S = np.asarray(P, dtype=np.float64).reshape(-1, 2, 2)
    S = 0.5 * (S + S.transpose(0, 2, 1))
    lam, V = np.linalg.eigh(S)  # eigenvalues (ascending) and eigenvectors of each covariance
    A = V * np.sqrt(np.clip(lam, 0.0, None))[:, None, :]  # A A^T = P
    return n_sigma * np.matmul(A, _unit_circle(n_points)).transpose(0, 2, 1)


@functools.lru_cache(maxsize=8)
def _unit_circle(n_points: int) -> NDArray[np.float64]:
    """``(2, n_points)`` closed unit circle (read-only, shared)."""
    t = np.linspace(0.0, 2.0 * np.pi, n_points)
    circle = np.stack([np.cos(t), np.sin(t)])
    circle.flags.writeable = False
    return circle


def probability_image(probability: ArrayLike) -> NDArray[np.uint8]:
    """8-bit grey image of an occupancy probability grid, row 0 at the top.

    ``probability[iy, ix]`` in [0, 1] with row 0 at the bottom (the Floorplan order); NaN marks an
    unknown cell. Free cells are white (255), occupied black (0), unknown map_server grey (205).
    """
    p = np.asarray(probability, dtype=np.float64)
    if p.ndim != 2:
        raise ConfigError(f"probability: expected an (H, W) grid, got shape {p.shape}; pass one 2D array")
    # whole-array passes (the same operations per cell as on the known cells alone, without the
    # gather and scatter): NaN stays NaN through them and is set to grey before the cast
    v = np.clip(p, 0.0, 1.0)
    np.subtract(1.0, v, out=v)
    np.multiply(255.0, v, out=v)
    np.rint(v, out=v)
    np.copyto(v, GREY_UNKNOWN, where=~np.isfinite(p))
    return np.ascontiguousarray(v.astype(np.uint8)[::-1])


def grid_image(image: NDArray[np.uint8], factor: int) -> NDArray[np.uint8]:
    """Downsample a grey map image by an integer ``factor``, keeping the darkest cell of each block.

    Taking the minimum keeps one-cell walls (black) visible at the coarser resolution. The image
    is padded with unknown grey to a multiple of ``factor``.
    """
    if factor <= 1:
        return image
    h, w = image.shape
    H, W = -(-h // factor) * factor, -(-w // factor) * factor
    padded = np.full((H, W), GREY_UNKNOWN, dtype=np.uint8)
    # Pad at the top of the picture (the first rows) so the bottom-left corner moves by whole cells
    padded[H - h :, :w] = image
    return padded.reshape(H // factor, factor, W // factor, factor).min(axis=(1, 3))


def plan_outline(plan: Floorplan) -> list[NDArray[np.float32]]:
    """The boundaries of the plan's occupied regions as closed polylines in world metres.

    OpenCV's border following (``cv2.findContours``, Suzuki and Abe, CVGIP 1985) on the occupied
    mask, with straight runs compressed to their end points; each vertex is the centre of a
    boundary cell, so the outline runs half a cell inside the wall's edge.
    """
    import cv2

    contours, _ = cv2.findContours(plan.occupied.astype(np.uint8), cv2.RETR_LIST, cv2.CHAIN_APPROX_SIMPLE)
    ox, oy = float(plan.origin[0]), float(plan.origin[1])
    strips = []
    for c in contours:
        cells = c.reshape(-1, 2).astype(np.float64)  # (col, row), row 0 at the bottom
        cells = np.vstack([cells, cells[:1]])
        strips.append(
            np.column_stack(
                [ox + (cells[:, 0] + 0.5) * plan.resolution, oy + (cells[:, 1] + 0.5) * plan.resolution]
            ).astype(np.float32)
        )
    return strips


def timing_range(ms: ArrayLike) -> tuple[float, float, int]:
    """The y range of the time-per-scan plot and the number of scans above it.

    The first scan carries the compilation of the numba kernels (thousands of ms against a median
    below 1 ms), so the range is set by the later scans: ``[0, 1.3 q]`` with ``q`` the 99th
    percentile of scans 1 onwards. Scans above the range (the first, and any later compilation)
    are counted, so the plot can say how many are off scale.
    """
    a = np.asarray(ms, dtype=np.float64).reshape(-1)
    a = a[np.isfinite(a)]
    if a.size == 0:
        return 0.0, 1.0, 0
    rest = a[1:] if a.size > 1 else a
    top = 1.3 * float(np.quantile(rest, 0.99))
    top = top if top > 0.0 else 1.0
    return 0.0, top, int(np.count_nonzero(a > top))


def crop_to_walls(
    image: NDArray[np.uint8], origin_xy: tuple[float, float], resolution: float, pad: int = 5
) -> tuple[NDArray[np.uint8], tuple[float, float]]:
    """Crop a grey map image (row 0 at the top) to its walls plus ``pad`` cells.

    The box is that of the occupied cells (darker than mid-grey) between their 0.5th and 99.5th
    percentiles in each direction, grown by ``pad`` cells; without occupied cells, that of the
    known cells. Returns the cropped
    image and the world position of its bottom-left corner (the whole image when nothing is
    known). A real log's grid is allocated far larger than the building, and rays that end
    without a return mark free cells out to its border, so the walls are what says where the
    building is; what is cut is free space seen beyond the outermost walls.
    """
    walls = image < 128
    mask = walls if walls.any() else image != GREY_UNKNOWN
    # the row and the column of every marked cell, sorted (what np.nonzero gives, up to the
    # columns' order, which a quantile ignores), from the counts per row and per column
    h, w = image.shape
    rows = np.repeat(np.arange(h), np.count_nonzero(mask, axis=1))
    if rows.size == 0:
        return image, (float(origin_xy[0]), float(origin_xy[1]))
    cols = np.repeat(np.arange(w), np.count_nonzero(mask, axis=0))
    # a few stray occupied cells far out (spurious returns) must not set the box
    (ra, rb), (ca, cb) = (np.quantile(v, [WALL_QUANTILE, 1.0 - WALL_QUANTILE]) for v in (rows, cols))
    r0, r1 = max(0, int(ra) - pad), min(h, int(rb) + 1 + pad)
    c0, c1 = max(0, int(ca) - pad), min(w, int(cb) + 1 + pad)
    r = float(resolution)
    return np.ascontiguousarray(image[r0:r1, c0:c1]), (float(origin_xy[0]) + c0 * r, float(origin_xy[1]) + (h - r1) * r)


def _as_rows(name: str, value: ArrayLike, width: int, what: str) -> NDArray[np.float64]:
    """``value`` as an ``(N, width)`` float64 array (empty input gives ``(0, width)``), else a one-line error."""
    a = np.asarray(value, dtype=np.float64)
    if a.size == 0:
        return np.zeros((0, width))
    if a.ndim != 2 or a.shape[1] != width:
        raise ConfigError(f"{name}: expected an (N, {width}) array of {what}, got shape {a.shape}")
    return a


def as_points(name: str, value: ArrayLike) -> NDArray[np.float64]:
    """``(N, 2)`` points in metres."""
    return _as_rows(name, value, 2, "points in metres")


def as_poses(name: str, value: ArrayLike) -> NDArray[np.float64]:
    """``(N, 3)`` poses ``(x, y, theta)``."""
    return _as_rows(name, value, 3, "poses (x, y, theta)")


def as_pose(name: str, value: ArrayLike) -> NDArray[np.float64]:
    """One ``(3,)`` pose ``(x, y, theta)``."""
    a = np.asarray(value, dtype=np.float64).reshape(-1)
    if a.shape != (3,):
        raise ConfigError(f"{name}: expected a (3,) pose (x, y, theta), got shape {np.shape(value)}")
    return a
