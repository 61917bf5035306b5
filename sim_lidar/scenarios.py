"""Dynamic scenarios: doors and furniture that change the layout, named presets, and beam classes.

Scenery (:func:`simulate_scenery`) adds *fixtures* to a run: objects that are part of the layout
wherever they stand, given the robot's whole trajectory in advance (the robot's path never meets
them):

- **doors**: a thin box across a doorway on the robot's route (a point of the route where the free
  span across the direction of travel is at most ``door_max_width``). A closed door is present, an
  open one absent. Each door follows its own schedule - period drawn from ``door_period_s``, a
  closed fraction ``1 - door_open_fraction``, a drawn phase - and is held open while the robot is
  within ``door_clear_m`` of it (so that the fixed path passes).
- **furniture**: boxes of ``furniture_size`` beside the robot's route (within ``furniture_near_m``
  of it, never closer than the robot's radius plus the box's half diagonal plus 0.3 m). Each stays
  put until the robot has passed it once (come within ``furniture_near_m + 1`` m and then gone
  more than 5 m away) and is then moved, at once, to another free place 1 to 3 m away. Only places
  the robot comes back to after the move are used (so that the change can be seen).

Scenarios (:data:`SCENARIOS`, :func:`scenario_overrides`) are named presets of
:class:`~sim_lidar.run.SimulationConfig` keys: the three original mover modes, ``stop_and_go``
(4 walkers who stand up to 30 s at their goals), ``crowd`` (12 walkers, some in groups of 2-4),
``doors`` (3 doors and one walker) and ``moved_furniture`` (3 boxes that move after the robot's
first pass, and one walker). :data:`REALISTIC` is the preset of ``--realistic``.

Beam classes (:func:`beam_classes`, int8, beside the mover labels of :mod:`sim_lidar.raycast`):
:data:`CLASS_NO_RETURN` -1, :data:`CLASS_STATIC` 0 (the plan's walls and objects that never
change), :data:`CLASS_MOVING` 1 (an object moving now: it moved more than 2 cm, or appeared or
vanished, within 0.5 s either side) and :data:`CLASS_SEMI_STATIC` 2 (an object standing now that
moves at some other time of the run: a standing person, a closed door, furniture).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from floorplans.floorplan import Floorplan, footprint_mask
from mapping.core.errors import ConfigError
from sim_lidar.movers import MoverTracks
from sim_lidar.raycast import Raycaster

CLASS_NO_RETURN: int = -1
CLASS_STATIC: int = 0
CLASS_MOVING: int = 1
CLASS_SEMI_STATIC: int = 2
CLASS_NAMES = {CLASS_STATIC: "static", CLASS_MOVING: "moving", CLASS_SEMI_STATIC: "semi_static"}

SCENARIOS = ("random_walk", "crossing", "circling", "stop_and_go", "crowd", "doors", "moved_furniture")

_PRESETS: dict[str, dict[str, Any]] = {
    "random_walk": {"movers": {"mode": "random_walk"}},
    "crossing": {"movers": {"mode": "crossing"}},
    "circling": {"movers": {"mode": "circling"}},
    "stop_and_go": {"movers": {"mode": "stop_and_go", "count": 4}},
    "crowd": {"movers": {"mode": "crowd", "count": 12}},
    "doors": {"movers": {"mode": "random_walk", "count": 1}, "scenery": {"doors": 3}},
    "moved_furniture": {"movers": {"mode": "random_walk", "count": 1}, "scenery": {"furniture": 3}},
}

# ``--realistic``: a simulator no kinder than the world (each key also settable on its own)
REALISTIC: dict[str, dict[str, Any]] = {
    "odometry": {
        "wheel_scale_error": 0.015,  # 1.5 % too long a distance per wheel turn
        "heading_drift_deg_per_m": 0.5,  # unequal wheels: the heading creeps 0.5 degrees a metre
        "compass_bias_deg": 2.0,
        "compass_drift_deg_per_sqrt_s": 0.05,
    },
    "lidar": {
        "angular_jitter_deg": 0.05,
        "dropout": 0.005,
        "dark_dropout": 0.8,
        "mixed_pixel_prob": 0.5,
    },
}

_DOOR_THICKNESS = 0.1  # m
_DOOR_SPACING = 3.0  # m between two doors
_PASS_LEAVE_M = 5.0  # m: the robot has passed a box once it is this far from it again
_SEEN_RANGE_M = 8.0  # m: a box's old place counts as seen again through lines of sight this long
_SEEN_STEP = 5  # every 5th pose of the second pass is checked for those lines of sight


def _old_place_seen_again(
    caster: Raycaster,
    cells: NDArray[np.float64],
    poses: NDArray[np.float64],
    boxes: NDArray[np.float64],
) -> bool:
    """Whether every cell centre in ``cells`` (``(M, 2)``, metres) has a clear line of sight from one
    of ``poses`` (``(P, 2)``) that passes through it: the plan and ``boxes`` (``(J, 5)``, the
    raycaster's box rows, the furniture after the move) leave the ray free at least 0.1 m beyond
    the cell, within :data:`_SEEN_RANGE_M`. Scenery only: the true layout and the planned route."""
    from sim_lidar.raycast import MoverShapes

    shapes = MoverShapes(boxes=boxes, box_ids=np.arange(boxes.shape[0], dtype=np.int64))
    todo = np.ones(cells.shape[0], dtype=bool)
    for p in poses[::_SEEN_STEP]:
        d = np.hypot(*(cells - p).T)
        ask = todo & (d <= _SEEN_RANGE_M - 0.1)
        if not ask.any():
            continue
        v = cells[ask] - p
        r, _ = caster.cast(p, np.arctan2(v[:, 1], v[:, 0]), _SEEN_RANGE_M, shapes)
        idx = np.flatnonzero(ask)
        todo[idx[~(r <= d[ask] + 0.1)]] = False  # NaN: nothing within the range, the ray passes
        if not todo.any():
            return True
    return False


def scenario_overrides(name: str) -> dict[str, dict[str, Any]]:
    """The :class:`~sim_lidar.run.SimulationConfig` keys a named scenario sets (a fresh copy).

    Raises
    ------
    ConfigError
        For an unknown name.
    """
    if name not in _PRESETS:
        raise ConfigError(f"unknown scenario {name!r}; choose one of {', '.join(SCENARIOS)}")
    return {section: dict(keys) for section, keys in _PRESETS[name].items()}


def realistic_overrides() -> dict[str, dict[str, Any]]:
    """The keys ``--realistic`` sets (a fresh copy of :data:`REALISTIC`)."""
    return {section: dict(keys) for section, keys in REALISTIC.items()}


@dataclass
class SceneryConfig:
    """Doors and furniture (module docstring). Validation raises :class:`~mapping.core.errors.ConfigError`."""

    doors: int = 0  # number of doors on the robot's route (fewer when the route has fewer doorways)
    door_max_width: float = 1.6  # m, widest doorway a door is put in
    door_period_s: tuple[float, float] = (20.0, 40.0)  # s, range of a door's open-close period
    door_open_fraction: float = 0.5  # fraction of each period a door stands open, in [0, 1]
    door_clear_m: float = 1.5  # m, a door is held open while the robot is this close to its edge
    furniture: int = 0  # number of boxes that move after the robot's first pass
    furniture_size: tuple[float, float] = (0.8, 0.5)  # m, box length and width
    furniture_near_m: float = 2.0  # m, farthest a box stands from the robot's route

    def __post_init__(self) -> None:
        for name in ("doors", "furniture"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 0:
                raise ConfigError(f"SceneryConfig.{name} must be an integer >= 0 (got {v!r})")
            setattr(self, name, int(v))
        for name in ("door_max_width", "door_clear_m", "furniture_near_m"):
            v = float(getattr(self, name))
            if not (math.isfinite(v) and v > 0):
                raise ConfigError(f"SceneryConfig.{name} must be a distance > 0 m (got {v!r})")
            setattr(self, name, v)
        if not 0.0 <= float(self.door_open_fraction) <= 1.0:
            raise ConfigError(f"SceneryConfig.door_open_fraction must lie in [0, 1] (got {self.door_open_fraction!r})")
        self.door_open_fraction = float(self.door_open_fraction)
        for name in ("door_period_s", "furniture_size"):
            try:
                pair = tuple(float(v) for v in getattr(self, name))
            except (TypeError, ValueError):
                raise ConfigError(f"SceneryConfig.{name} must be two positive numbers") from None
            if len(pair) != 2 or not all(math.isfinite(v) and v > 0 for v in pair):
                raise ConfigError(f"SceneryConfig.{name} must be two positive numbers (got {getattr(self, name)!r})")
            setattr(self, name, pair)
        if self.door_period_s[0] > self.door_period_s[1]:
            raise ConfigError(f"SceneryConfig.door_period_s must be (shortest, longest), got {self.door_period_s!r}")


def _empty(T: int) -> MoverTracks:
    return MoverTracks(np.zeros((T, 0, 2)), np.zeros((T, 0)), "box")


def _doors(
    plan: Floorplan, poses: NDArray[np.float64], times: NDArray[np.float64], cfg: SceneryConfig, rng, robot_radius
) -> MoverTracks:
    T = poses.shape[0]
    caster = Raycaster(plan)
    step = max(1, T // 2000)
    idx = np.arange(0, T, step)
    chosen: list[tuple[NDArray[np.float64], float, float]] = []
    spans = []
    for k in idx:
        x, y, th = poses[k]
        r, _ = caster.cast((x, y), np.array([th + 0.5 * math.pi, th - 0.5 * math.pi]), cfg.door_max_width)
        spans.append(r[0] + r[1] if np.isfinite(r).all() else np.inf)
    spans_a = np.asarray(spans)
    for j in np.argsort(spans_a, kind="stable"):
        if len(chosen) >= cfg.doors or not np.isfinite(spans_a[j]) or spans_a[j] > cfg.door_max_width:
            break
        x, y, th = poses[idx[j]]
        r, _ = caster.cast((x, y), np.array([th + 0.5 * math.pi, th - 0.5 * math.pi]), cfg.door_max_width)
        n = np.array([-math.sin(th), math.cos(th)])
        centre = np.array([x, y]) + n * 0.5 * (r[0] - r[1])
        if any(np.hypot(*(centre - c)) < _DOOR_SPACING for c, _, _ in chosen):
            continue
        chosen.append((centre, float(spans_a[j]) + 2.0 * _DOOR_THICKNESS, math.atan2(n[1], n[0])))
    n_doors = len(chosen)
    if n_doors == 0:
        return _empty(T)
    positions = np.tile(np.array([c for c, _, _ in chosen])[None], (T, 1, 1))
    headings = np.tile(np.array([yaw for _, _, yaw in chosen])[None], (T, 1))
    sizes = np.array([[length, _DOOR_THICKNESS] for _, length, _ in chosen])
    present = np.zeros((T, n_doors), dtype=bool)
    t = times - times[0]
    for i, (c, length, _) in enumerate(chosen):
        period = rng.uniform(*cfg.door_period_s)
        phase = rng.uniform(0.0, period)
        closed = np.mod(t + phase, period) >= cfg.door_open_fraction * period
        near = np.hypot(*(poses[:, :2] - c).T) < 0.5 * length + robot_radius + cfg.door_clear_m
        present[:, i] = closed & ~near
    return MoverTracks(
        positions,
        headings,
        "box",
        is_box=np.ones(n_doors, bool),
        sizes=sizes,
        present=present,
        fixture=np.ones(n_doors, bool),
    )


def _furniture(plan: Floorplan, poses: NDArray[np.float64], cfg: SceneryConfig, rng, robot_radius) -> MoverTracks:
    T = poses.shape[0]
    half_diag = 0.5 * math.hypot(*cfg.furniture_size)
    clear_robot = robot_radius + half_diag + 0.3
    free = plan.free & (plan.wall_clearance >= half_diag + 0.05)
    iy, ix = np.nonzero(free[::2, ::2])
    cells = np.column_stack([2 * ix, 2 * iy])
    pts = plan.cell_to_world(cells)
    if pts.shape[0] == 0:
        return _empty(T)
    route = poses[:: max(1, T // 1500), :2]
    d_route = np.full(pts.shape[0], np.inf)
    for chunk in range(0, route.shape[0], 200):
        r = route[chunk : chunk + 200]
        d_route = np.minimum(d_route, np.sqrt(np.min(((pts[:, None] - r[None]) ** 2).sum(axis=2), axis=1)))
    # every pose, not the thinned route, must keep clear: check the candidates near enough first
    ok = (d_route >= clear_robot + 0.1) & (d_route <= cfg.furniture_near_m)
    cand = pts[ok]
    placed: list[NDArray[np.float64]] = []
    rows = []
    caster = Raycaster(plan)
    half = 0.5 * np.asarray(cfg.furniture_size, dtype=np.float64)
    for _ in range(cfg.furniture):
        found = None
        for a_i in rng.permutation(cand.shape[0])[:300]:
            a = cand[a_i]
            if any(np.hypot(*(a - p)) < 2.0 * half_diag + 0.3 for p in placed):
                continue
            if np.min(np.hypot(*(poses[:, :2] - a).T)) < clear_robot:
                continue
            d_all = np.hypot(*(poses[:, :2] - a).T)
            near = np.flatnonzero(d_all <= cfg.furniture_near_m + 1.0)
            if near.size == 0:
                continue
            later = np.flatnonzero((np.arange(T) > near[0] + 30) & (d_all > _PASS_LEAVE_M))
            if later.size == 0:
                continue
            k_move = int(later[0])
            if not (d_all[k_move:] <= cfg.furniture_near_m + 1.0).any():
                continue  # the robot never comes back: the move could not be seen
            shift = np.hypot(*(cand - a).T)
            b_pool = np.flatnonzero((shift >= max(1.0, 2.0 * half_diag + 0.1)) & (shift <= 3.0))
            yaw_a = rng.uniform(-math.pi, math.pi)
            old_cells = plan.cell_to_world(
                np.argwhere(footprint_mask(plan, a[None], np.asarray(cfg.furniture_size)[None], [True], [yaw_a]))[
                    :, ::-1
                ]
            )
            for b_i in rng.permutation(b_pool)[:50]:
                b = cand[b_i]
                if any(np.hypot(*(b - p)) < 2.0 * half_diag + 0.3 for p in placed):
                    continue
                if np.min(np.hypot(*(poses[:, :2] - b).T)) < clear_robot:
                    continue
                yaw_b = rng.uniform(-math.pi, math.pi)
                after = np.array([[*row[1], *half, row[4]] for row in rows] + [[*b, *half, yaw_b]])
                if not _old_place_seen_again(caster, old_cells, poses[k_move:, :2], after):
                    continue  # the second pass never looks through the old place: not "moved between two passes"
                found = (a, b, k_move, yaw_a, yaw_b)
                break
            if found is not None:
                break
        if found is None:
            break
        a, b, k_move, yaw_a, yaw_b = found
        placed += [a, b]
        rows.append((a, b, k_move, yaw_a, yaw_b))
    n = len(rows)
    if n == 0:
        return _empty(T)
    positions = np.zeros((T, n, 2))
    headings = np.zeros((T, n))
    for i, (a, b, k_move, yaw_a, yaw_b) in enumerate(rows):
        positions[:k_move, i] = a
        positions[k_move:, i] = b
        headings[:k_move, i] = yaw_a
        headings[k_move:, i] = yaw_b
    sizes = np.tile(np.asarray(cfg.furniture_size), (n, 1))
    return MoverTracks(positions, headings, "box", is_box=np.ones(n, bool), sizes=sizes, fixture=np.ones(n, bool))


def simulate_scenery(
    plan: Floorplan,
    robot_poses: ArrayLike,
    times: ArrayLike,
    cfg: SceneryConfig,
    rng: np.random.Generator,
    robot_radius: float = 0.2,
) -> MoverTracks:
    """Doors then furniture around a given robot trajectory (module docstring).

    Parameters
    ----------
    plan
        The floor plan.
    robot_poses
        ``(T, 3)`` true robot poses.
    times
        ``(T,)`` seconds.
    cfg
        Scenery parameters.
    rng
        Source of every random choice (door schedules, furniture places).
    robot_radius
        The robot's radius, metres.

    Returns
    -------
    MoverTracks of the fixtures (``fixture`` all True); fewer than asked where the route offers
    no doorway or place.
    """
    poses = np.asarray(robot_poses, dtype=np.float64)
    t = np.asarray(times, dtype=np.float64)
    tracks = _empty(poses.shape[0])
    if cfg.doors:
        tracks = MoverTracks.concat(tracks, _doors(plan, poses, t, cfg, rng, robot_radius))
    if cfg.furniture:
        tracks = MoverTracks.concat(tracks, _furniture(plan, poses, cfg, rng, robot_radius))
    return tracks


def fixture_plan(plan: Floorplan, tracks: MoverTracks) -> Floorplan:
    """The plan with every place furniture ever stands made occupied (where movers must not walk).

    Doors (fixtures that come and go) are left out: people walk through doorways.
    """
    furniture = tracks.fixture & tracks.present.all(axis=0)
    if not furniture.any():
        return plan
    mask = np.zeros(plan.occupancy.shape, dtype=bool)
    for i in np.flatnonzero(furniture):
        changes = np.flatnonzero(np.any(np.diff(tracks.positions[:, i], axis=0) != 0, axis=1)) + 1
        for k in np.concatenate([[0], changes]):
            mask |= footprint_mask(
                plan,
                tracks.positions[k, i][None],
                tracks.sizes[i][None],
                tracks.is_box[i : i + 1],
                tracks.headings[k, i : i + 1],
            )
    return plan.with_occupied(mask, plan.name)


def beam_classes(labels: ArrayLike, tracks: MoverTracks, dt: float) -> NDArray[np.int8]:
    """The class of every beam (module docstring) from its mover label (-1, 0, object + 1).

    Parameters
    ----------
    labels
        ``(T, B)`` int16 ground-truth labels of :mod:`sim_lidar.raycast`.
    tracks
        The run's objects (movers, then fixtures).
    dt
        Seconds per step.

    Returns
    -------
    ``(T, B)`` int8 classes.
    """
    lab = np.asarray(labels)
    out = np.where(lab < 0, CLASS_NO_RETURN, CLASS_STATIC).astype(np.int8)
    if tracks.count == 0:
        return out
    moving = tracks.moving_now(dt)
    changes = tracks.ever_changes()
    k_idx, b_idx = np.nonzero(lab > 0)
    obj = lab[k_idx, b_idx].astype(np.int64) - 1
    cls = np.where(moving[k_idx, obj], CLASS_MOVING, np.where(changes[obj], CLASS_SEMI_STATIC, CLASS_STATIC))
    out[k_idx, b_idx] = cls
    return out
