"""Moving obstacles (people, carts) that share the floor with the robot.

Every mover is a disc or an oriented box that moves at a fixed speed (at most ``speed dt`` per
step) through the free space of the plan, given the robot's whole trajectory in advance. Modes:

- ``random_walk``: collision-free paths (the robot's planner, :class:`~sim_lidar.trajectory.NavigationGrid`)
  to goals drawn near the robot's *future* positions, so the mover stays around the robot's route
  for much of the run, as the paper keeps its movers among the waypoints (NOTES.md).
- ``crossing``: back and forth across the robot's route a little ahead of the robot, then on to a
  new crossing point.
- ``circling``: the blind spot of the Euclidean test (paper, Fig. 3; NOTES.md): the mover keeps a
  constant distance ``circle_radius`` from the robot and travels around it. Where the circle is
  blocked the mover reverses; only when no point of the circle within reach is free does its
  distance change.
- ``stop_and_go``: a random walk in which a mover that reaches its goal stands there for a time
  drawn uniformly from ``[stand_min_s, stand_max_s]`` (at most 30 s by default), then walks on. A
  standing mover still gives way to the robot (below), which ends its stand.
- ``crowd``: random walkers, some in groups of 2 to ``group_max`` that walk together: the first of
  a group leads (a random walk), the others keep a fixed offset beside or behind the leader (in
  the leader's frame), catching up at up to 1.5 times the speed, and walk on their own while the
  offset is blocked. ``group_fraction`` of the walkers start a group.

Hard constraints at every step (checked against the footprint radius: the disc radius, or the
half diagonal of a box): the mover's cell lies on a navigation grid whose cells have at least the
footprint radius plus a margin of clearance (unknown cells count as blocked, so
``wall_clearance >= radius`` holds); its distance to the robot is at least
``robot_radius + radius + gap`` and to every other mover at least ``2 radius + gap``.

Because the robot's path is fixed in advance (so that movers never change it), the movers give way:

- a next position must also keep clear of where the robot will be over the next 2 s;
- when the robot's next 6 s pass close by, the mover walks (geodesically) to the nearest cell that
  they keep well clear of;
- a mover whose next step is blocked steps around the blocker if a free step gets it no farther
  from its route, otherwise waits, and after 1 s of waiting re-plans, away from a blocking mover;
- a mover whose current position is about to be run over steps to the free position within one
  step that stays farthest from the robot's next 4 s.

These rules are a greedy policy, not a proof: a mover trapped in a dead end that the robot drives
into could still be reached. The tests check the constraints on the bundled plans.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike, NDArray

from floorplans.floorplan import Floorplan
from mapping.core.errors import ConfigError, EstimationError
from sim_lidar.trajectory import NavigationGrid, densify

SHAPES = ("disc", "box")
MODES = ("random_walk", "crossing", "circling", "stop_and_go", "crowd")
# offsets (m, in the leader's frame: x ahead, y to the left) of the 2nd, 3rd and 4th member of a group
_GROUP_OFFSETS = ((0.0, 0.65), (-0.65, 0.0), (-0.65, 0.65))
GAP = 0.05  # m, free space kept between a mover and the robot or another mover
_WALL_MARGIN = 0.02  # m, clearance beyond the footprint radius (plus half a cell diagonal) on the movers' grid
_ESCAPE_DIRECTIONS = 16
_AHEAD_STEPS = 20  # steps of the robot's future a mover's next position must keep clear of
_LOOK_STEPS = 40  # steps of the robot's future a mover stepping aside keeps away from
_EVADE_STEPS = 60  # steps of the robot's future a mover gets out of the way of
_REPLAN_AFTER = 10  # blocked steps before a mover re-plans


@dataclass
class MoverConfig:
    """Moving obstacles. Validation raises :class:`~mapping.core.errors.ConfigError`."""

    count: int = 1  # number of movers, >= 0
    shape: str = "disc"  # 'disc' or 'box'
    radius: float = 0.25  # m, disc radius
    box_size: tuple[float, float] = (0.6, 0.4)  # m, box length (along its heading) and width
    speed: float = 1.0  # m/s, fixed walking speed
    mode: str = "random_walk"  # 'random_walk', 'crossing' or 'circling'
    circle_radius: float = 2.0  # m, distance kept from the robot in 'circling' mode
    near_robot: float = 4.0  # m, random-walk goals and crossings lie this close to the robot's route
    crossing_half_width: float = 2.5  # m, how far a crossing mover goes either side of the route
    stand_min_s: float = 5.0  # s, shortest stand of a 'stop_and_go' mover at a goal
    stand_max_s: float = 30.0  # s, longest stand of a 'stop_and_go' mover at a goal
    group_max: int = 4  # largest group of a 'crowd' (2..4 walkers walking together)
    group_fraction: float = 0.5  # probability that a 'crowd' walker starts a group, in [0, 1]

    def __post_init__(self) -> None:
        if isinstance(self.count, bool) or not isinstance(self.count, (int, np.integer)) or self.count < 0:
            raise ConfigError(f"MoverConfig.count must be an integer >= 0 (got {self.count!r})")
        self.count = int(self.count)
        if self.shape not in SHAPES:
            raise ConfigError(f"MoverConfig.shape must be one of {', '.join(SHAPES)} (got {self.shape!r})")
        if self.mode not in MODES:
            raise ConfigError(f"MoverConfig.mode must be one of {', '.join(MODES)} (got {self.mode!r})")
        for name in ("radius", "speed", "circle_radius", "near_robot", "crossing_half_width"):
            value = getattr(self, name)
            try:
                value = float(value)
            except (TypeError, ValueError):
                raise ConfigError(f"MoverConfig.{name} must be a number (got {value!r})") from None
            if not math.isfinite(value) or value <= 0.0:
                raise ConfigError(f"MoverConfig.{name} must be a finite number > 0 (got {value!r})")
            setattr(self, name, value)
        try:
            size = tuple(float(v) for v in self.box_size)
        except (TypeError, ValueError):
            raise ConfigError(f"MoverConfig.box_size must be two lengths in metres (got {self.box_size!r})") from None
        if len(size) != 2 or not all(math.isfinite(v) and v > 0.0 for v in size):
            raise ConfigError(f"MoverConfig.box_size must be two positive lengths in metres (got {self.box_size!r})")
        self.box_size = size
        if not 0.0 < float(self.stand_min_s) <= float(self.stand_max_s) or not math.isfinite(float(self.stand_max_s)):
            raise ConfigError(
                f"MoverConfig stand times must satisfy 0 < stand_min_s <= stand_max_s, finite "
                f"(got {self.stand_min_s!r} s, {self.stand_max_s!r} s)"
            )
        self.stand_min_s, self.stand_max_s = float(self.stand_min_s), float(self.stand_max_s)
        if isinstance(self.group_max, bool) or not isinstance(self.group_max, (int, np.integer)):
            raise ConfigError(f"MoverConfig.group_max must be an integer in 2..4 (got {self.group_max!r})")
        if not 2 <= int(self.group_max) <= 1 + len(_GROUP_OFFSETS):
            raise ConfigError(f"MoverConfig.group_max must be an integer in 2..4 (got {self.group_max!r})")
        self.group_max = int(self.group_max)
        if not 0.0 <= float(self.group_fraction) <= 1.0:
            raise ConfigError(f"MoverConfig.group_fraction must lie in [0, 1] (got {self.group_fraction!r})")
        self.group_fraction = float(self.group_fraction)

    @property
    def footprint_radius(self) -> float:
        """Radius of the disc that contains the mover: the radius, or a box's half diagonal (m)."""
        if self.shape == "disc":
            return self.radius
        return 0.5 * math.hypot(*self.box_size)


@dataclass
class MoverTracks:
    """Where every object that can move (movers, doors, furniture) is at every step.

    Attributes
    ----------
    positions
        ``(T, N, 2)`` centres in metres.
    headings
        ``(T, N)`` direction of travel in radians (a box's yaw).
    shape
        ``'disc'`` or ``'box'``: the movers' shape (the default of ``is_box``).
    radius
        Disc radius in metres.
    box_size
        Box length and width in metres.
    is_box
        ``(N,)`` per object: a box (True) or a disc; default from ``shape``.
    sizes
        ``(N, 2)`` per object: box length and width, or a disc's diameter twice (metres).
    present
        ``(T, N)`` whether the object is there at step ``k`` (an open door is absent); default all.
    fixture
        ``(N,)`` doors and furniture (True): part of the layout wherever they stand; people False.
    """

    positions: NDArray[np.float64]
    headings: NDArray[np.float64]
    shape: str = "disc"
    radius: float = 0.25
    box_size: tuple[float, float] = (0.6, 0.4)
    is_box: NDArray[np.bool_] | None = None
    sizes: NDArray[np.float64] | None = None
    present: NDArray[np.bool_] | None = None
    fixture: NDArray[np.bool_] | None = None
    _ids: NDArray[np.int64] = field(init=False, repr=False)

    def __post_init__(self) -> None:
        T, n = self.positions.shape[:2]
        self._ids = np.arange(n, dtype=np.int64)
        if self.is_box is None:
            self.is_box = np.full(n, self.shape == "box")
        if self.sizes is None:
            one = self.box_size if self.shape == "box" else (2.0 * self.radius, 2.0 * self.radius)
            self.sizes = np.tile(np.asarray(one, dtype=np.float64), (n, 1))
        if self.present is None:
            self.present = np.ones((T, n), dtype=bool)
        if self.fixture is None:
            self.fixture = np.zeros(n, dtype=bool)
        self.is_box = np.asarray(self.is_box, dtype=bool).reshape(n)
        self.sizes = np.asarray(self.sizes, dtype=np.float64).reshape(n, 2)
        self.present = np.asarray(self.present, dtype=bool).reshape(T, n)
        self.fixture = np.asarray(self.fixture, dtype=bool).reshape(n)

    @property
    def count(self) -> int:
        """Number of objects."""
        return int(self.positions.shape[1])

    @property
    def footprint_radius(self) -> float:
        """Radius of the disc containing one mover, metres."""
        return self.radius if self.shape == "disc" else 0.5 * math.hypot(*self.box_size)

    def shapes_at(self, k: int):
        """The objects present at step ``k`` as :class:`sim_lidar.raycast.MoverShapes`."""
        from sim_lidar.raycast import MoverShapes

        p = self.positions[k]
        here = self.present[k]
        disc = here & ~self.is_box
        box = here & self.is_box
        discs = np.column_stack([p[disc], 0.5 * self.sizes[disc, 0]])
        boxes = np.column_stack([p[box], 0.5 * self.sizes[box], self.headings[k, box]])
        return MoverShapes(discs=discs, disc_ids=self._ids[disc], boxes=boxes, box_ids=self._ids[box])

    def moving_now(self, dt: float, window_s: float = 0.5) -> NDArray[np.bool_]:
        """``(T, N)``: the object moved more than 2 cm, or appeared or vanished, within ``window_s``
        either side of step ``k`` (a walker held up for a moment still counts as moving)."""
        T, n = self.positions.shape[:2]
        w = max(1, round(window_s / dt))
        # one pass per offset d of the window instead of one per step: step k compares with step
        # k + d clipped to the run, which stays inside its window [k - w, k + w] and covers it
        # (the same distances, maxima and flags as step by step; a whole run in ms, not 0.15 s)
        span = np.zeros((T, n))
        seen_any = self.present.copy()
        seen_all = self.present.copy()
        steps = np.arange(T)
        for d in range(-w, w + 1):
            other = np.clip(steps + d, 0, max(T - 1, 0))
            np.maximum(span, np.linalg.norm(self.positions[other] - self.positions, axis=2), out=span)
            seen_any |= self.present[other]
            seen_all &= self.present[other]
        return (span > 0.02) | (seen_any != seen_all)

    def ever_changes(self) -> NDArray[np.bool_]:
        """``(N,)``: the object moves or appears/vanishes at some time of the run."""
        if self.positions.shape[0] == 0:
            return np.zeros(self.count, dtype=bool)
        moved = np.max(np.linalg.norm(self.positions - self.positions[0], axis=2), axis=0) > 0.02
        return moved | (self.present.any(axis=0) != self.present.all(axis=0))

    @staticmethod
    def concat(a: MoverTracks, b: MoverTracks) -> MoverTracks:
        """The objects of ``a`` followed by those of ``b`` (same steps)."""
        return MoverTracks(
            np.concatenate([a.positions, b.positions], axis=1),
            np.concatenate([a.headings, b.headings], axis=1),
            a.shape,
            a.radius,
            a.box_size,
            np.concatenate([a.is_box, b.is_box]),
            np.concatenate([a.sizes, b.sizes]),
            np.concatenate([a.present, b.present], axis=1),
            np.concatenate([a.fixture, b.fixture]),
        )


# ---------------------------------------------------------------------- simulation
class _Mover:
    """State of one mover: position, heading, the polyline it follows and its progress."""

    def __init__(self, xy: NDArray[np.float64], heading: float) -> None:
        self.xy = xy.copy()
        self.heading = heading
        self.route: NDArray[np.float64] | None = None  # (P, 2) dense polyline, 5 cm spacing
        self.route_i = 0
        self.blocked = 0
        self.crossings_left = 0
        self.ends: tuple[NDArray[np.float64], NDArray[np.float64]] | None = None
        self.phi = 0.0
        self.direction = 1.0
        self.evading = False
        self.blocker: NDArray[np.float64] | None = None  # where the mover that last blocked this one was
        self.goal_route = False  # the route leads to a drawn goal (not an evasion)
        self.stand_until = -1  # 'stop_and_go': the step at which a stand ends
        self.leader = -1  # 'crowd': index of the group's leader (-1: walks alone or leads)
        self.offset = np.zeros(2)  # 'crowd': place in the leader's frame, metres


class _Simulator:
    def __init__(
        self,
        plan: Floorplan,
        robot_xy: NDArray[np.float64],
        robot_heading: NDArray[np.float64],
        dt: float,
        cfg: MoverConfig,
        rng: np.random.Generator,
        robot_radius: float,
    ) -> None:
        self.cfg = cfg
        self.rng = rng
        self.robot = robot_xy
        self.robot_heading = robot_heading
        self.T = robot_xy.shape[0]
        self.dt = dt
        self.R = cfg.footprint_radius
        self.step = cfg.speed * dt
        self.d_robot = robot_radius + self.R + GAP  # minimum centre distance to the robot
        self.d_mover = 2.0 * self.R + GAP  # minimum centre distance between movers
        try:
            # a mover lies within half a cell diagonal of the cell centre its clearance is measured at
            margin = _WALL_MARGIN + 0.5 * math.sqrt(2.0) * plan.resolution
            self.grid = NavigationGrid(plan, self.R + margin, "a mover")
        except ConfigError:
            raise ConfigError(
                f"MoverConfig: a mover of radius {self.R:.2f} m does not fit anywhere in plan '{plan.name}'; "
                "use a smaller radius or box_size"
            ) from None
        if cfg.mode == "circling" and cfg.circle_radius < self.d_robot:
            raise ConfigError(
                f"MoverConfig.circle_radius={cfg.circle_radius:g} m must be at least robot radius + mover radius "
                f"+ {GAP} m = {self.d_robot:.2f} m"
            )
        self.movers: list[_Mover] = []
        # evasion targets: every other cell in x and y is enough
        self._coarse = (self.grid.cells[:, 0] % 2 == 0) & (self.grid.cells[:, 1] % 2 == 0)

    # ------------------------------------------------------------------ checks
    def _robot_ok(self, xy: NDArray[np.float64], k: int, ahead: int = 3) -> NDArray[np.bool_]:
        """Whether points ``(C, 2)`` keep their distance from the robot over steps ``k..k+ahead``."""
        r = self.robot[k : min(self.T, k + ahead + 1)]
        d = np.sqrt(np.min(np.sum((xy[:, None, :] - r[None, :, :]) ** 2, axis=2), axis=1))
        return d >= self.d_robot

    def _movers_ok(self, xy: NDArray[np.float64], me: int, others: NDArray[np.float64]) -> NDArray[np.bool_]:
        if others.shape[0] <= 1:
            return np.ones(xy.shape[0], dtype=bool)
        o = others[np.arange(others.shape[0]) != me]
        d = np.sqrt(np.min(np.sum((xy[:, None, :] - o[None, :, :]) ** 2, axis=2), axis=1))
        return d >= self.d_mover

    def _valid(
        self, xy: NDArray[np.float64], k: int, me: int, others: NDArray[np.float64], ahead: int = _AHEAD_STEPS
    ) -> NDArray[np.bool_]:
        return self.grid.contains(xy) & self._robot_ok(xy, k, ahead) & self._movers_ok(xy, me, others)

    # ------------------------------------------------------------------ placement
    def _groups(self) -> list[int]:
        """'crowd': the leader index of every walker (its own index for a leader or a lone walker).

        Groups of 2..group_max are formed in index order; the first group always has at least 2.
        """
        cfg = self.cfg
        leaders: list[int] = []
        i = 0
        while i < cfg.count:
            start_group = i == 0 or self.rng.random() < cfg.group_fraction
            size = int(self.rng.integers(2, cfg.group_max + 1)) if start_group else 1
            size = min(size, cfg.count - i)
            leaders += [i] * size
            i += size
        return leaders

    def place(self) -> None:
        cfg = self.cfg
        placed = np.zeros((0, 2))
        leaders = self._groups() if cfg.mode == "crowd" else list(range(cfg.count))
        for i in range(cfg.count):
            xy = None
            lead = leaders[i]
            if lead != i:
                rank = i - lead - 1
                offset = np.asarray(_GROUP_OFFSETS[rank], dtype=np.float64)
                lm = self.movers[lead]
                c, s = math.cos(lm.heading), math.sin(lm.heading)
                cand = lm.xy + np.array([c * offset[0] - s * offset[1], s * offset[0] + c * offset[1]])
                ok = self.grid.contains(cand[None]) & self._robot_ok(cand[None], 0)
                if placed.shape[0]:
                    ok &= np.min(np.hypot(*(placed - cand).T)) >= self.d_mover
                if ok[0]:
                    xy = cand
            if xy is None:
                xy = self._initial_position(i, placed)
            if xy is None:
                raise ConfigError(
                    f"MoverConfig.count={cfg.count}: only {i} movers of radius {self.R:.2f} m fit near the robot's "
                    "start without overlapping; use fewer or smaller movers"
                )
            m = _Mover(xy, float(self.rng.uniform(-math.pi, math.pi)))
            if lead != i:
                m.leader = lead
                m.offset = np.asarray(_GROUP_OFFSETS[i - lead - 1], dtype=np.float64)
                m.heading = self.movers[lead].heading
            if cfg.mode == "circling":
                d = xy - self.robot[0]
                m.phi = math.atan2(d[1], d[0])
                m.direction = 1.0 if i % 2 == 0 else -1.0
            self.movers.append(m)
            placed = np.vstack([placed, xy])

    def _initial_position(self, i: int, placed: NDArray[np.float64]) -> NDArray[np.float64] | None:
        cfg = self.cfg
        start = self.robot[0]
        if cfg.mode == "circling":
            phis = self.rng.uniform(-math.pi, math.pi) + np.linspace(0.0, 2.0 * math.pi, 72, endpoint=False)
            cand = start + cfg.circle_radius * np.column_stack([np.cos(phis), np.sin(phis)])
        else:
            d = np.hypot(*(self.grid.points - start).T)
            near = np.flatnonzero((d >= self.d_robot + 0.5) & (d <= max(cfg.near_robot, self.d_robot + 1.0)))
            pool = near if near.size else np.arange(self.grid.size)
            cand = self.grid.points[self.rng.permutation(pool)[:4000]]
        ok = self.grid.contains(cand) & self._robot_ok(cand, 0)
        if placed.shape[0]:
            dm = np.sqrt(np.min(np.sum((cand[:, None] - placed[None]) ** 2, axis=2), axis=1))
            ok &= dm >= self.d_mover
        hits = np.flatnonzero(ok)
        return cand[hits[0]].copy() if hits.size else None

    # ------------------------------------------------------------------ routes
    def _route_to(self, m: _Mover, goal: NDArray[np.float64]) -> NDArray[np.float64] | None:
        src, dst = (int(v) for v in self.grid.node_of(np.vstack([m.xy, goal])))
        if src == dst:
            return None
        if self.grid.line_of_sight(m.xy, self.grid.points[dst]):
            return densify(np.vstack([m.xy, self.grid.points[dst]]), 0.05)
        straight = float(np.hypot(*(self.grid.points[dst] - self.grid.points[src])))
        # A search bounded at this many metres that stops once dst is settled: the route of an
        # unbounded search where it is reached (grid_search.dijkstra), nothing beyond.
        dist, pred = self.grid.shortest_paths([src], limit=4.0 * straight + 10.0, targets=[dst])
        if not np.isfinite(dist[0, dst]):
            return None
        cells = self.grid.path_points(pred[0], src, dst)
        cells[0] = m.xy
        return densify(self.grid.shortcut(cells), 0.05)

    def _new_route(self, m: _Mover, k: int) -> None:
        cfg = self.cfg
        m.route, m.route_i, m.blocked = None, 0, 0
        for _ in range(8):
            if cfg.mode == "crossing":
                goal = self._crossing_goal(m, k)
            else:
                ahead = min(self.T - 1, k + round(self.rng.uniform(3.0, 10.0) / self.dt))
                r = cfg.near_robot * math.sqrt(self.rng.random())
                a = self.rng.uniform(-math.pi, math.pi)
                goal = self.robot[ahead] + r * np.array([math.cos(a), math.sin(a)])
                if float(np.hypot(*(goal - m.xy))) < 1.5:
                    continue  # too short a walk
                if m.blocker is not None and np.dot(goal - m.xy, m.blocker - m.xy) > 0.0:
                    continue  # blocked by another mover: walk away from it
            route = self._route_to(m, goal)
            if route is not None and route.shape[0] > 1:
                m.route = route
                m.blocker = None
                m.goal_route = True
                return
        m.blocker = None

    def _crossing_goal(self, m: _Mover, k: int) -> NDArray[np.float64]:
        cfg = self.cfg
        if m.crossings_left <= 0 or m.ends is None:
            ahead = min(self.T - 1, k + round(self.rng.uniform(2.0, 6.0) / self.dt))
            q = self.robot[ahead]
            th = self.robot_heading[ahead]
            n = np.array([-math.sin(th), math.cos(th)])
            ends = []
            for sign in (1.0, -1.0):
                s = np.linspace(0.0, cfg.crossing_half_width, 51)[:, None]
                line = q + sign * s * n
                inside = self.grid.contains(line)
                last = int(np.argmin(inside)) - 1 if not inside.all() else line.shape[0] - 1
                ends.append(line[max(last, 0)])
            m.ends = (ends[0], ends[1])
            m.crossings_left = 4
            # start with the far end
            far = int(np.argmax([np.hypot(*(e - m.xy)) for e in m.ends]))
            m.ends = (m.ends[far], m.ends[1 - far])
        m.crossings_left -= 1
        goal = m.ends[0]
        m.ends = (m.ends[1], m.ends[0])
        return goal

    # ------------------------------------------------------------------ stepping
    def _escape(self, m: _Mover, k: int, me: int, others: NDArray[np.float64]) -> NDArray[np.float64]:
        """Best free position within one step: farthest from the robot's next seconds of travel."""
        a = np.linspace(0.0, 2.0 * math.pi, _ESCAPE_DIRECTIONS, endpoint=False)
        cand = np.vstack([m.xy, m.xy + self.step * np.column_stack([np.cos(a), np.sin(a)])])
        cand = np.vstack([cand, m.xy + 0.5 * self.step * np.column_stack([np.cos(a), np.sin(a)])])
        r = self.robot[k : min(self.T, k + _LOOK_STEPS + 1)]
        d_r = np.sqrt(np.min(np.sum((cand[:, None] - r[None]) ** 2, axis=2), axis=1))
        for ahead in (_AHEAD_STEPS, 0):
            ok = self._valid(cand, k, me, others, ahead)
            if ok.any():
                score = np.where(ok, d_r, -np.inf)
                return cand[int(np.argmax(score))]
        # nothing satisfies every constraint: keep what the walls allow, farthest from the robot
        on_grid = self.grid.contains(cand)
        score = np.where(on_grid, d_r, -np.inf)
        return cand[int(np.argmax(score))]

    def _evade(self, m: _Mover, k: int) -> bool:
        """When the robot's next seconds pass close by, route to the nearest cell (geodesically) that they
        keep well clear of. Returns whether an evasion route was set."""
        r = self.robot[k : min(self.T, k + _EVADE_STEPS + 1) : 3]  # every third pose: < 0.2 m apart
        if float(np.min(np.sum((r - m.xy) ** 2, axis=1))) >= (self.d_robot + 0.3) ** 2:
            return False
        src = int(self.grid.node_of(m.xy[None])[0])
        dist, pred = self.grid.shortest_paths([src], limit=3.0)
        reach = np.flatnonzero(np.isfinite(dist[0]) & self._coarse)
        if reach.size == 0:
            return False
        pts = self.grid.points[reach]
        d2 = np.min(np.sum((pts[:, None, :] - r[None, :, :]) ** 2, axis=2), axis=1)
        clear = d2 >= (self.d_robot + 0.5) ** 2
        if not clear.any():
            return False
        best = reach[clear][int(np.argmin(dist[0, reach[clear]]))]
        cells = self.grid.path_points(pred[0], src, int(best))
        cells[0] = m.xy
        m.route, m.route_i, m.blocked, m.evading = densify(cells, 0.05), 0, 0, True
        m.goal_route, m.stand_until = False, -1
        return True

    def _detour(self, m: _Mover, k: int, me: int, others: NDArray[np.float64], i: int) -> NDArray[np.float64] | None:
        """A free full step that gets no farther from the route half a metre ahead (around a blocker)."""
        target = m.route[min(i + 10, m.route.shape[0] - 1)]
        a = np.linspace(0.0, 2.0 * math.pi, _ESCAPE_DIRECTIONS, endpoint=False)
        cand = m.xy + self.step * np.column_stack([np.cos(a), np.sin(a)])
        ok = self._valid(cand, k, me, others)
        if not ok.any():
            return None
        d = np.where(ok, np.hypot(*(cand - target).T), np.inf)
        j = int(np.argmin(d))
        if d[j] > float(np.hypot(*(m.xy - target))) + 0.2 * self.step:
            return None
        return cand[j]

    def _advance_route(self, m: _Mover, k: int, me: int, others: NDArray[np.float64]) -> NDArray[np.float64]:
        if not m.evading and self.cfg.mode != "circling" and k % 3 == 0:
            self._evade(m, k)
        if m.evading and (m.route is None or m.route_i >= m.route.shape[0] - 1):
            m.evading = False
            m.route = None
        if (m.route is None or m.route_i >= m.route.shape[0] - 1) and self.cfg.mode != "circling":
            if self.cfg.mode == "stop_and_go" and m.goal_route:
                # arrived: stand for a drawn time, then walk on
                m.goal_route = False
                m.stand_until = k + round(self.rng.uniform(self.cfg.stand_min_s, self.cfg.stand_max_s) / self.dt)
            if k < m.stand_until:
                if self._valid(m.xy[None], k, me, others, ahead=3)[0]:
                    return m.xy
                m.stand_until = -1
            self._new_route(m, k)
            if m.route is None:
                return self._escape(m, k, me, others) if not self._valid(m.xy[None], k, me, others)[0] else m.xy
        # walk speed*dt along the route from the current position
        remaining = self.step
        pos = m.xy.copy()
        i = m.route_i
        while i < m.route.shape[0] - 1 and remaining > 0:
            nxt = m.route[i + 1]
            d = float(np.hypot(*(nxt - pos)))
            if d <= remaining:
                pos, remaining, i = nxt.copy(), remaining - d, i + 1
            else:
                pos = pos + (nxt - pos) * (remaining / d)
                remaining = 0.0
        if self._valid(pos[None], k, me, others)[0]:
            if i > m.route_i:
                m.blocked = 0  # progress along the route; a step back onto it after a detour is not
            m.route_i = i
            return pos
        m.blocked += 1
        if not self._movers_ok(pos[None], me, others)[0]:
            o = others[np.arange(others.shape[0]) != me]
            m.blocker = o[int(np.argmin(np.hypot(*(o - pos).T)))].copy()
        if m.blocked < _REPLAN_AFTER:
            detour = self._detour(m, k, me, others, i)
            if detour is not None:
                return detour
        else:
            # blocked for a while, detours included (two people side-stepping each other): re-plan
            m.route, m.evading = None, False
            m.crossings_left = 0 if self.cfg.mode == "crossing" else m.crossings_left
        if self._valid(m.xy[None], k, me, others)[0]:
            return m.xy  # wait
        m.route = None
        return self._escape(m, k, me, others)

    def _advance_circle(self, m: _Mover, k: int, me: int, others: NDArray[np.float64]) -> NDArray[np.float64]:
        Rc = self.cfg.circle_radius
        c = self.robot[k]
        span = 2.5 * self.step / Rc
        dphi = np.linspace(-span, span, 201)
        phis = m.phi + dphi
        cand = c + Rc * np.column_stack([np.cos(phis), np.sin(phis)])
        reach = np.hypot(*(cand - m.xy).T) <= self.step + 1e-12
        ok = reach & self._valid(cand, k, me, others, ahead=0)
        if ok.any():
            progress = np.where(ok, m.direction * dphi, -np.inf)
            j = int(np.argmax(progress))
            if progress[j] <= 0.0:
                # blocked ahead: turn round next time
                m.direction = -m.direction
            m.phi = float(phis[j])
            m.route = None
            return cand[j]
        # the circle is out of reach: head for the nearest free point of it along a planned route
        ring = np.linspace(-math.pi, math.pi, 360, endpoint=False)
        full = c + Rc * np.column_stack([np.cos(ring), np.sin(ring)])
        free = full[self.grid.contains(full)]
        if free.shape[0]:
            target = free[int(np.argmin(np.hypot(*(free - m.xy).T)))]
            if m.route is None or m.blocked >= _REPLAN_AFTER or k % 10 == 0:
                m.route, m.route_i, m.blocked = self._route_to(m, target), 0, 0
        else:
            m.route = None
        if m.route is not None and m.route_i < m.route.shape[0] - 1:
            pos = self._advance_route(m, k, me, others)
        else:
            pos = self._escape(m, k, me, others)
        off = pos - c
        m.phi = math.atan2(off[1], off[0])
        return pos

    def _advance_follower(self, m: _Mover, k: int, me: int, others: NDArray[np.float64]) -> NDArray[np.float64]:
        """'crowd': keep the offset from the leader (already stepped), else walk alone this step."""
        lm = self.movers[m.leader]
        c, s = math.cos(lm.heading), math.sin(lm.heading)
        goal = lm.xy + np.array([c * m.offset[0] - s * m.offset[1], s * m.offset[0] + c * m.offset[1]])
        d = goal - m.xy
        dist = float(np.hypot(*d))
        reach = 1.5 * self.step
        pos = goal if dist <= reach else m.xy + d * (reach / dist)
        if self._valid(pos[None], k, me, others)[0]:
            m.route, m.evading = None, False
            return pos
        return self._advance_route(m, k, me, others)

    def run(self) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        n = len(self.movers)
        positions = np.zeros((self.T, n, 2))
        headings = np.zeros((self.T, n))
        if n == 0:
            return positions, headings
        positions[0] = [m.xy for m in self.movers]
        headings[0] = [m.heading for m in self.movers]
        current = positions[0].copy()
        for k in range(1, self.T):
            for i, m in enumerate(self.movers):
                if self.cfg.mode == "circling":
                    new = self._advance_circle(m, k, i, current)
                elif m.leader >= 0:
                    new = self._advance_follower(m, k, i, current)
                else:
                    new = self._advance_route(m, k, i, current)
                move = new - m.xy
                if float(np.hypot(*move)) > 1e-9:
                    m.heading = math.atan2(move[1], move[0])
                m.xy = np.asarray(new, dtype=np.float64).copy()
                current[i] = m.xy
            positions[k] = current
            headings[k] = [m.heading for m in self.movers]
        return positions, headings


def simulate_movers(
    plan: Floorplan,
    robot_poses: ArrayLike,
    times: ArrayLike,
    cfg: MoverConfig,
    rng: np.random.Generator,
    robot_radius: float = 0.2,
) -> MoverTracks:
    """Simulate the movers around a given robot trajectory (see the module docstring).

    Parameters
    ----------
    plan
        The floor plan.
    robot_poses
        ``(T, 3)`` true robot poses.
    times
        ``(T,)`` seconds, evenly spaced (the step ``dt`` is ``times[1] - times[0]``).
    cfg
        Mover parameters.
    rng
        Source of every random choice (start positions, goals, crossing points).
    robot_radius
        The robot's radius in metres.

    Returns
    -------
    MoverTracks

    Raises
    ------
    ConfigError
        When the movers do not fit in the plan or near the robot's start, or ``circle_radius`` is
        too small.
    """
    poses = np.asarray(robot_poses, dtype=np.float64)
    t = np.asarray(times, dtype=np.float64)
    if poses.ndim != 2 or poses.shape[1] != 3 or poses.shape[0] < 1 or t.shape != (poses.shape[0],):
        raise ConfigError(f"robot_poses must be (T, 3) and times (T,), got {poses.shape} and {t.shape}")
    dt = float(t[1] - t[0]) if t.size > 1 else 0.1
    if not dt > 0:
        raise ConfigError(f"times must increase, got a first step of {dt!r} s")
    if cfg.count == 0:
        return MoverTracks(
            np.zeros((poses.shape[0], 0, 2)), np.zeros((poses.shape[0], 0)), cfg.shape, cfg.radius, cfg.box_size
        )
    sim = _Simulator(plan, poses[:, :2], poses[:, 2], dt, cfg, rng, robot_radius)
    sim.place()
    positions, headings = sim.run()
    if not np.isfinite(positions).all():
        raise EstimationError("mover simulation produced non-finite positions; report this as a bug")
    return MoverTracks(positions, headings, cfg.shape, cfg.radius, cfg.box_size)
