"""The paper's landmark benchmark: waypoints, a TSP route, static and moving point landmarks.

One *trial* is a closed tour of a unicycle robot through ``M`` random waypoints (visited in the
order of a travelling-salesman tour, :func:`sim_lidar.tsp.tsp_tour`), ``N`` point landmarks
placed near the waypoints, ``N_d`` of which move, and the robot's noisy odometry and
range-bearing observations of every landmark within its sensing range (paper, sec. V-A; defaults
from the authors' released code where the paper is silent, see /work/shared/paper/NOTES.md).

Generation (:func:`generate_trial`), in this order, all draws from one ``numpy.random.Generator``:

1. ``M`` waypoints uniform in ``[0, world_size]^2``, ordered by a closed TSP tour.
2. The route: the robot starts on the first waypoint facing the second and drives the closed tour
   with ``v = min(d / dt, v_max) * max(cos(e), 0)`` and ``omega = clip(e / dt, +-omega_max)``
   (``d`` distance and ``e`` heading error to the current waypoint), so it turns on the spot when
   the waypoint is behind it; a waypoint counts as reached within ``reach_tolerance`` (the
   authors' 0.01) or once it is behind the robot within two steps' travel (with a bounded turn
   rate and per-step motion noise comparable to 0.01, an overshoot would otherwise make the robot
   turn around for every waypoint). The
   executed motion is the unicycle increment of NOTES.md erratum 3 plus Gaussian noise
   ``(sigma_x, sigma_y, sigma_theta)`` per step; the odometry reports the commanded increment.
   The turn rate is bounded (``omega_max``), unlike the authors' code.
3. ``N`` landmarks: each uniform in a disc of radius ``landmark_radius`` (default
   ``max(ceil(L / 15), 3)`` with ``L`` the tour length, as in the authors' code) around a random
   waypoint, redrawn until it complies: inside the world, at least ``min_clearance`` from the
   route and ``min_separation`` from the landmarks placed before it.
4. ``N_d`` of them (a random subset) move at ``mover_speed`` along axis-aligned random paths whose
   direction is redrawn every ``mover_turn_steps`` steps; a mover outside the waypoints' convex
   hull steps toward the hull's centroid instead (authors' code), so it stays near the route.
5. Observations: every landmark within ``sensing_range`` (default ``landmark_radius``, no field of
   view limit) gives a range with noise ``sigma_range`` and a bearing (robot frame, radians) with
   noise ``sigma_bearing``; others are NaN.

The file format (:func:`save_trial` / :func:`load_trial`) is an uncompressed NumPy ``.npz``
archive, readable by any NumPy, holding:

==================  ===============  ==========================================================
key                 shape, dtype     meaning
==================  ===============  ==========================================================
``format``          () str           ``"euclid-slam-landmarks"``
``version``         () int64         format version, currently 1
``config_json``     () str           the :class:`LandmarkDatasetConfig` as JSON (plus ``seed``)
``times``           (T+1,) float64   seconds, ``k * dt``
``poses``           (T+1, 3) f8      true robot poses ``(x, y, theta)``, metres / radians
``odometry``        (T+1, 3) f8      per step ``(dx, dy, dtheta)`` from pose k-1 in its frame; row 0 zero
``ranges``          (T+1, N) f8      measured ranges, metres; NaN when not visible
``bearings``        (T+1, N) f8      measured bearings, radians in (-pi, pi]; NaN when not visible
``landmarks``       (T+1, N, 2) f8   true landmark positions at every step
``moving``          (N,) bool        which landmarks move
``waypoints``       (M, 2) f8        the waypoints in tour order
``sensing_range``   () float64       metres
==================  ===============  ==========================================================

This module is the I/O module of the landmark benchmark; generation itself does no I/O.
"""

from __future__ import annotations

import dataclasses
import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numba import njit
from numpy.typing import NDArray

from mapping.core.errors import ConfigError, DataFormatError
from mapping.core.fileio import atomic_path
from mapping.core.jit_cache import drop_stale_kernels
from mapping.core.se2 import wrap_angle
from sim_lidar.tsp import tour_length, tsp_tour

__all__ = [
    "FORMAT_NAME",
    "FORMAT_VERSION",
    "LandmarkDatasetConfig",
    "LandmarkTrial",
    "circling_track",
    "default_landmark_radius",
    "drive_route",
    "generate_circling_trial",
    "generate_trial",
    "load_trial",
    "move_landmarks",
    "observe",
    "place_landmarks",
    "save_trial",
]

FORMAT_NAME = "euclid-slam-landmarks"
FORMAT_VERSION = 1

Array = NDArray[np.float64]


@dataclass
class LandmarkDatasetConfig:
    """Parameters of one benchmark trial (defaults: the authors' code, NOTES.md)."""

    world_size: float = 10.0  # m; waypoints are uniform in [0, world_size]^2
    n_waypoints: int = 20  # M, waypoints of the closed tour
    n_landmarks: int = 10  # N, landmarks in total (static + moving)
    n_moving: int = 3  # N_d, moving landmarks among the N
    dt: float = 0.1  # s, time step
    v_max: float = 0.5  # m/s, the robot's top speed
    omega_max: float = 2.0  # rad/s, bound on the robot's turn rate
    reach_tolerance: float = 0.01  # m, a waypoint is reached within this distance
    landmark_radius: float | None = None  # m; None: max(ceil(L / 15), 3) with L the tour length
    sensing_range: float | None = None  # m; None: equal to the landmark radius
    min_clearance: float = 0.2  # m, landmarks start at least this far from the route
    min_separation: float = 0.2  # m, between landmarks at placement
    mover_speed: float = 6.0  # m/s, speed of a moving landmark
    mover_turn_steps: int = 2  # steps between direction changes of a mover
    sigma_x: float = 0.01  # m, motion noise per step along world x
    sigma_y: float = 0.01  # m, motion noise per step along world y
    sigma_theta: float = 0.01  # rad, heading noise per step
    sigma_range: float = 0.02  # m, range noise (sigma_M)
    sigma_bearing: float = 0.02  # rad, bearing noise
    max_steps: int = 50_000  # steps; a route longer than this is an error

    def __post_init__(self) -> None:
        def positive(name: str) -> None:
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ConfigError(f"{name}={v}: must be a positive number; see LandmarkDatasetConfig")

        def non_negative(name: str) -> None:
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                raise ConfigError(f"{name}={v}: must be a finite number >= 0; see LandmarkDatasetConfig")

        for name in ("world_size", "dt", "v_max", "omega_max", "reach_tolerance"):
            positive(name)
        for name in ("min_clearance", "min_separation", "mover_speed", "sigma_x", "sigma_y", "sigma_theta"):
            non_negative(name)
        for name in ("sigma_range", "sigma_bearing"):
            non_negative(name)
        for name in ("landmark_radius", "sensing_range"):
            if getattr(self, name) is not None:
                positive(name)
        if int(self.n_waypoints) != self.n_waypoints or self.n_waypoints < 2:
            raise ConfigError(f"n_waypoints={self.n_waypoints}: the tour needs at least 2 waypoints")
        if int(self.n_landmarks) != self.n_landmarks or self.n_landmarks < 0:
            raise ConfigError(f"n_landmarks={self.n_landmarks}: must be an integer >= 0")
        if int(self.n_moving) != self.n_moving or not 0 <= self.n_moving <= self.n_landmarks:
            raise ConfigError(f"n_moving={self.n_moving}: must be between 0 and n_landmarks={self.n_landmarks}")
        if int(self.mover_turn_steps) != self.mover_turn_steps or self.mover_turn_steps < 1:
            raise ConfigError(f"mover_turn_steps={self.mover_turn_steps}: must be an integer >= 1")
        if int(self.max_steps) != self.max_steps or self.max_steps < 1:
            raise ConfigError(f"max_steps={self.max_steps}: must be an integer >= 1")

    def to_json(self) -> str:
        """The config as a JSON object string."""
        return json.dumps(dataclasses.asdict(self), sort_keys=True)

    @classmethod
    def from_json(cls, text: str) -> LandmarkDatasetConfig:
        """Parse :meth:`to_json` output; unknown keys are an error."""
        data = json.loads(text)
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = set(data) - names
        if unknown:
            raise ConfigError(f"unknown landmark dataset parameter(s) {sorted(unknown)}; see LandmarkDatasetConfig")
        return cls(**data)


@dataclass
class LandmarkTrial:
    """One generated trial (arrays as in the module docstring's table)."""

    config: LandmarkDatasetConfig
    times: Array  # (T+1,) s
    poses: Array  # (T+1, 3) true poses
    odometry: Array  # (T+1, 3) (dx, dy, dtheta) in the frame of pose k-1
    ranges: Array  # (T+1, N) m, NaN = not visible
    bearings: Array  # (T+1, N) rad, NaN = not visible
    landmarks: Array  # (T+1, N, 2) true positions
    moving: NDArray[np.bool_]  # (N,)
    waypoints: Array  # (M, 2) in tour order
    sensing_range: float  # m
    seed: int | None = None  # the seed the trial was generated from, if known

    @property
    def n_steps(self) -> int:
        """Number of motion steps ``T``."""
        return self.poses.shape[0] - 1

    def head(self, steps: int) -> LandmarkTrial:
        """The first ``steps`` motion steps of the trial (``steps + 1`` samples)."""
        k = int(steps) + 1
        return dataclasses.replace(
            self,
            times=self.times[:k],
            poses=self.poses[:k],
            odometry=self.odometry[:k],
            ranges=self.ranges[:k],
            bearings=self.bearings[:k],
            landmarks=self.landmarks[:k],
        )


def default_landmark_radius(tour_len: float) -> float:
    """``max(ceil(L / 15), 3)``, the authors' landmark disc radius and sensing range (NOTES.md)."""
    return float(max(math.ceil(tour_len / 15.0), 3))


def drive_route(waypoints: Array, config: LandmarkDatasetConfig, rng: np.random.Generator) -> tuple[Array, Array]:
    """Drive the closed tour through ``waypoints`` (already in tour order).

    Parameters
    ----------
    waypoints : (M, 2) array
    config : LandmarkDatasetConfig
    rng : numpy.random.Generator
        Source of the motion noise.

    Returns
    -------
    poses : (T+1, 3) true poses, headings wrapped to (-pi, pi]
    odometry : (T+1, 3) commanded increments ``(v dt, 0, omega dt)``; row 0 is zero

    Notes
    -----
    The executed motion is ``x += v cos(theta) dt, y += v sin(theta) dt, theta += omega dt``
    (NOTES.md erratum 3) plus ``N(0, diag(sigma_x^2, sigma_y^2, sigma_theta^2))``.
    """
    dt = config.dt
    goals = np.vstack([waypoints[1:], waypoints[:1]])  # closed tour back to the start
    x, y = float(waypoints[0, 0]), float(waypoints[0, 1])
    th = math.atan2(goals[0, 1] - y, goals[0, 0] - x)
    sx, sy, sth = config.sigma_x, config.sigma_y, config.sigma_theta
    poses = [(x, y, th)]
    odo = [(0.0, 0.0, 0.0)]
    g = 0
    tol = config.reach_tolerance
    overshoot = 2.0 * config.v_max * dt
    noise = rng.normal(0.0, 1.0, size=(0, 3)).tolist()
    two_pi = 2.0 * math.pi
    for _ in range(config.max_steps):
        while g < len(goals):
            dx, dy = goals[g, 0] - x, goals[g, 1] - y
            d = math.hypot(dx, dy)
            e = math.pi - (math.pi - (math.atan2(dy, dx) - th)) % two_pi
            # reached, or just passed (behind the robot and within two steps)
            if d <= tol or (d <= overshoot and abs(e) > 0.5 * math.pi):
                g += 1
                continue
            break
        if g == len(goals):
            break
        omega = min(max(e / dt, -config.omega_max), config.omega_max)
        v = min(d / dt, config.v_max) * max(math.cos(e), 0.0)
        if not noise:
            noise = rng.normal(0.0, 1.0, size=(256, 3)).tolist()
        nx, ny, nth = noise.pop()
        x = x + v * math.cos(th) * dt + sx * nx
        y = y + v * math.sin(th) * dt + sy * ny
        th = math.pi - (math.pi - (th + omega * dt + sth * nth)) % two_pi
        poses.append((x, y, th))
        odo.append((v * dt, 0.0, omega * dt))
    else:
        raise ConfigError(
            f"max_steps={config.max_steps}: the route is not finished; raise max_steps or reach_tolerance"
        )
    return np.array(poses), np.array(odo)


def _segment_distance(points: Array, a: Array, b: Array) -> Array:
    """Distance from each point ``(K, 2)`` to the closest of the segments ``a[i] -> b[i]``."""
    ab = b - a  # (S, 2)
    ap = points[:, None, :] - a[None, :, :]  # (K, S, 2)
    denom = np.maximum(np.sum(ab * ab, axis=1), 1e-300)
    t = np.clip(np.sum(ap * ab[None], axis=2) / denom[None], 0.0, 1.0)
    closest = a[None] + t[..., None] * ab[None]
    return np.min(np.linalg.norm(points[:, None, :] - closest, axis=2), axis=1)


def place_landmarks(
    waypoints: Array, n: int, radius: float, config: LandmarkDatasetConfig, rng: np.random.Generator
) -> Array:
    """``n`` landmarks uniform in discs of ``radius`` around random waypoints, redrawn until they comply.

    A landmark complies when it lies inside ``[0, world_size]^2``, at least ``min_clearance``
    from the closed route polyline and at least ``min_separation`` from the landmarks before it.

    Raises
    ------
    ConfigError
        When 10 000 draws in a row fail (the world is too crowded for the clearances).
    """
    a = waypoints
    b = np.vstack([waypoints[1:], waypoints[:1]])
    out = np.empty((n, 2))
    for i in range(n):
        for _ in range(10_000):
            c = waypoints[rng.integers(len(waypoints))]
            rr = radius * math.sqrt(rng.random())
            phi = rng.uniform(-math.pi, math.pi)
            q = c + rr * np.array([math.cos(phi), math.sin(phi)])
            if not (0.0 <= q[0] <= config.world_size and 0.0 <= q[1] <= config.world_size):
                continue
            if _segment_distance(q[None], a, b)[0] < config.min_clearance:
                continue
            if i and np.min(np.linalg.norm(out[:i] - q, axis=1)) < config.min_separation:
                continue
            out[i] = q
            break
        else:
            raise ConfigError(
                f"n_landmarks={n}: cannot place landmark {i} with min_clearance={config.min_clearance} "
                f"and min_separation={config.min_separation}; lower them or the number of landmarks"
            )
    return out


def _hull(waypoints: Array) -> tuple[Array | None, Array]:
    """Convex-hull half-planes ``(E, 3)`` (``A x + b <= 0`` inside) and the centroid of the waypoints."""
    centroid = waypoints.mean(axis=0)
    try:
        from scipy.spatial import ConvexHull, QhullError

        return ConvexHull(waypoints).equations, centroid
    except (QhullError, ValueError):  # fewer than 3 points, or collinear: use the bounding box
        lo, hi = waypoints.min(axis=0), waypoints.max(axis=0)
        eq = np.array([[-1, 0, lo[0]], [1, 0, -hi[0]], [0, -1, lo[1]], [0, 1, -hi[1]]], dtype=np.float64)
        return eq, centroid


def move_landmarks(
    start: Array,
    moving: NDArray[np.bool_],
    n_steps: int,
    waypoints: Array,
    config: LandmarkDatasetConfig,
    rng: np.random.Generator,
) -> Array:
    """True landmark positions at every step, ``(n_steps + 1, N, 2)``.

    Movers take axis-aligned steps of ``mover_speed * dt``; their direction (one of +-x, +-y) is
    redrawn every ``mover_turn_steps`` steps. A mover outside the convex hull of the waypoints
    steps along the axis that points most toward the hull's centroid (authors' code).
    """
    tracks = np.repeat(start[None], n_steps + 1, axis=0)
    idx = np.flatnonzero(moving)
    if idx.size == 0 or n_steps == 0:
        return tracks
    eq, centroid = _hull(waypoints)
    n_turns = (n_steps - 1) // config.mover_turn_steps + 1
    choice = rng.integers(4, size=(n_turns, idx.size))
    _move_kernel(tracks, idx, choice, eq, centroid, config.mover_speed * config.dt, int(config.mover_turn_steps))
    return tracks


@njit(cache=True)
def _move_kernel(tracks, idx, choice, eq, centroid, step, turn_steps):  # pragma: no cover - compiled
    ax = np.array([1.0, -1.0, 0.0, 0.0])
    ay = np.array([0.0, 0.0, 1.0, -1.0])
    for j in range(idx.size):
        i = idx[j]
        px, py = tracks[0, i, 0], tracks[0, i, 1]
        for k in range(1, tracks.shape[0]):
            c = choice[(k - 1) // turn_steps, j]
            dx, dy = ax[c], ay[c]
            outside = False
            for e in range(eq.shape[0]):
                if eq[e, 0] * px + eq[e, 1] * py + eq[e, 2] > 1e-12:
                    outside = True
                    break
            if outside:
                cx, cy = centroid[0] - px, centroid[1] - py
                if abs(cx) >= abs(cy):
                    dx, dy = np.sign(cx), 0.0
                else:
                    dx, dy = 0.0, np.sign(cy)
            px += step * dx
            py += step * dy
            tracks[k, i, 0] = px
            tracks[k, i, 1] = py


def observe(
    poses: Array,
    tracks: Array,
    sensing_range: float,
    sigma_range: float,
    sigma_bearing: float,
    rng: np.random.Generator,
) -> tuple[Array, Array]:
    """Noisy range-bearing observations of every landmark within ``sensing_range``.

    Parameters
    ----------
    poses : (T+1, 3) true poses
    tracks : (T+1, N, 2) true landmark positions
    sensing_range : float, metres (visibility uses the true distance; no field-of-view limit)
    sigma_range, sigma_bearing : noise standard deviations, metres and radians
    rng : numpy.random.Generator

    Returns
    -------
    ranges, bearings : (T+1, N), NaN where the landmark is out of range; bearings in (-pi, pi]
    """
    d = tracks - poses[:, None, :2]
    true_r = np.hypot(d[..., 0], d[..., 1])
    true_b = np.arctan2(d[..., 1], d[..., 0]) - poses[:, None, 2]
    noise = rng.normal(0.0, 1.0, size=(2, *true_r.shape))
    ranges = true_r + sigma_range * noise[0]
    bearings = wrap_angle(true_b + sigma_bearing * noise[1])
    hidden = true_r > sensing_range
    ranges[hidden] = np.nan
    bearings[hidden] = np.nan
    return ranges, bearings


def generate_trial(config: LandmarkDatasetConfig, rng: np.random.Generator, seed: int | None = None) -> LandmarkTrial:
    """Generate one trial (see the module docstring for the steps and their order).

    ``seed`` is only recorded in the trial (and its file); every draw comes from ``rng``.
    """
    M = int(config.n_waypoints)
    W = config.world_size
    raw = rng.uniform(0.0, W, size=(M, 2))
    D = np.linalg.norm(raw[:, None] - raw[None], axis=2)
    order = tsp_tour(D)
    waypoints = raw[order]
    L = tour_length(D, order)
    radius = config.landmark_radius if config.landmark_radius is not None else default_landmark_radius(L)
    sensing = config.sensing_range if config.sensing_range is not None else radius
    poses, odometry = drive_route(waypoints, config, rng)
    start = place_landmarks(waypoints, int(config.n_landmarks), radius, config, rng)
    moving = np.zeros(int(config.n_landmarks), dtype=bool)
    if config.n_moving:
        moving[rng.choice(int(config.n_landmarks), size=int(config.n_moving), replace=False)] = True
    tracks = move_landmarks(start, moving, poses.shape[0] - 1, waypoints, config, rng)
    ranges, bearings = observe(poses, tracks, sensing, config.sigma_range, config.sigma_bearing, rng)
    times = np.arange(poses.shape[0]) * config.dt
    return LandmarkTrial(
        config, times, poses, odometry, ranges, bearings, tracks, moving, waypoints, float(sensing), seed
    )


def circling_track(poses: Array, start: Array, angular_step: float) -> Array:
    """A landmark that circles the robot, the blind spot of the Euclidean test (paper Fig. 3).

    At every step the landmark is rotated by ``angular_step`` about the robot's *new* position,
    keeping its distance to that position, so its measured distance always equals the distance a
    stationary landmark would have (the law-of-cosines prediction) although it moves.

    Returns
    -------
    (T+1, 2) positions.
    """
    out = np.empty((poses.shape[0], 2))
    out[0] = start
    c, s = math.cos(angular_step), math.sin(angular_step)
    for k in range(1, poses.shape[0]):
        v = out[k - 1] - poses[k, :2]
        out[k] = poses[k, :2] + np.array([c * v[0] - s * v[1], s * v[0] + c * v[1]])
    return out


def generate_circling_trial(
    config: LandmarkDatasetConfig,
    rng: np.random.Generator,
    distance: float = 1.0,
    angular_step: float = 0.2,
) -> LandmarkTrial:
    """A trial of ``config`` (its movers kept) plus one extra landmark circling the robot.

    The circling landmark starts ``distance`` to the left of the start pose and is appended as the
    last landmark, marked moving (:func:`circling_track`).
    """
    base = generate_trial(config, rng)
    p0 = base.poses[0]
    start = p0[:2] + distance * np.array([math.cos(p0[2] + math.pi / 2), math.sin(p0[2] + math.pi / 2)])
    track = circling_track(base.poses, start, angular_step)
    tracks = np.concatenate([base.landmarks, track[:, None, :]], axis=1)
    cfg = dataclasses.replace(config, n_landmarks=config.n_landmarks + 1, n_moving=config.n_moving + 1)
    moving = np.append(base.moving, True)
    ranges, bearings = observe(base.poses, tracks, base.sensing_range, config.sigma_range, config.sigma_bearing, rng)
    return dataclasses.replace(base, config=cfg, ranges=ranges, bearings=bearings, landmarks=tracks, moving=moving)


# ---------------------------------------------------------------------------------- file I/O
_ARRAYS = ("times", "poses", "odometry", "ranges", "bearings", "landmarks", "moving", "waypoints")


def save_trial(path: str | Path, trial: LandmarkTrial) -> Path:
    """Write ``trial`` to ``path`` (a ``.npz`` archive, format in the module docstring), atomically."""
    path = Path(path)
    cfg = json.loads(trial.config.to_json())
    meta = {"config": cfg, "seed": trial.seed}
    arrays = {name: np.asarray(getattr(trial, name)) for name in _ARRAYS}
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as fh:
            np.savez(
                fh,
                format=np.array(FORMAT_NAME),
                version=np.array(FORMAT_VERSION, dtype=np.int64),
                config_json=np.array(json.dumps(meta, sort_keys=True)),
                sensing_range=np.array(trial.sensing_range, dtype=np.float64),
                **arrays,
            )
    return path


def load_trial(path: str | Path) -> LandmarkTrial:
    """Read a trial written by :func:`save_trial`.

    Raises
    ------
    DataFormatError
        When the file is missing, not an ``.npz`` archive of this format, or its arrays have
        inconsistent shapes.
    """
    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as npz:
            data = {k: npz[k] for k in npz.files}
    except FileNotFoundError:
        raise DataFormatError(f"{path}: no such landmark trial file; generate one with `euclid-slam dataset`") from None
    except (OSError, ValueError) as exc:
        raise DataFormatError(f"{path}: not a readable .npz landmark trial ({exc}); regenerate it") from None
    if str(data.get("format", "")) != FORMAT_NAME:
        raise DataFormatError(f"{path}: not a {FORMAT_NAME} file; generate one with `euclid-slam dataset`")
    version = int(data.get("version", -1))
    if version != FORMAT_VERSION:
        raise DataFormatError(f"{path}: format version {version}, this program reads {FORMAT_VERSION}; regenerate it")
    missing = [k for k in (*_ARRAYS, "config_json", "sensing_range") if k not in data]
    if missing:
        raise DataFormatError(f"{path}: missing array(s) {missing}; regenerate the file")
    try:
        meta = json.loads(str(data["config_json"]))
        config = LandmarkDatasetConfig(**meta["config"])
    except (ValueError, TypeError, KeyError) as exc:
        raise DataFormatError(f"{path}: bad config_json ({exc}); regenerate the file") from None
    times = np.asarray(data["times"], dtype=np.float64)
    T1 = times.shape[0] if times.ndim == 1 else -1
    N = int(config.n_landmarks)
    expect = {
        "poses": (T1, 3),
        "odometry": (T1, 3),
        "ranges": (T1, N),
        "bearings": (T1, N),
        "landmarks": (T1, N, 2),
        "moving": (N,),
        "waypoints": (int(config.n_waypoints), 2),
    }
    for key, shape in expect.items():
        if T1 < 1 or data[key].shape != shape:
            raise DataFormatError(f"{path}: array {key!r} has shape {data[key].shape}, expected {shape}; regenerate it")
    if data["moving"].dtype != np.bool_:
        raise DataFormatError(f"{path}: array 'moving' must be bool; regenerate the file")
    seed = meta.get("seed")
    return LandmarkTrial(
        config=config,
        times=times,
        poses=np.asarray(data["poses"], dtype=np.float64),
        odometry=np.asarray(data["odometry"], dtype=np.float64),
        ranges=np.asarray(data["ranges"], dtype=np.float64),
        bearings=np.asarray(data["bearings"], dtype=np.float64),
        landmarks=np.asarray(data["landmarks"], dtype=np.float64),
        moving=np.asarray(data["moving"], dtype=bool),
        waypoints=np.asarray(data["waypoints"], dtype=np.float64),
        sensing_range=float(data["sensing_range"]),
        seed=None if seed is None else int(seed),
    )


drop_stale_kernels(__name__)  # cached kernels compile in other modules' kernels: mapping.core.jit_cache
