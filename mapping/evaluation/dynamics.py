"""Scores for a changing world: the final true layout, how fast the map forgets, the gate per beam class.

Scoring only: these functions read the simulator's truth (a run's object tracks and beam classes,
passed in as arrays or as a run object with the attributes of ``sim_lidar.run.SimulatedRun``); the
mapper never sees them.

- **Final layout** (:func:`final_layout`): the plan's walls plus every fixture (door, furniture)
  present at the last step, in its last place, and every person standing still (for at least a
  second) at the last step. Ghost cells and map F1 are scored against it
  (:func:`mapping.evaluation.map_compare.compare_maps`); objects that left are ghosts if the map
  still holds them.
- **Observable walls** (:func:`observable_walls`): the layout's occupied cells within one cell of a
  true beam endpoint on a static wall or on a fixture standing where it ends up.
- **Forget time** (:class:`ForgetTracker`): an object *leaves* a place when it has stood there at
  least ``min_stand_s`` and then moves away or vanishes (a person walking on, a door opening,
  furniture moved). The cells of its footprint there and their neighbours (less the final
  layout's walls) that the map holds occupied at that step are watched; the forget time is the
  time until none of them reads occupied (log odds above ``logit(occupied_thresh)``), NaN if
  some still do at the end. A watched
  cell is *seen again* once its occupancy drops at some scan after the departure (a beam crossed
  it: a miss). Cells still occupied at the end that were never seen again are the ghosts no map
  update can clear (:meth:`ForgetTracker.unseen_cells`, ``ghost_cells_unseen``).
- **Gate per class** (:func:`gate_label_scores`): for moving beams the gate should flag them
  (``MOVING``); for static and semi-static beams it should keep them (anything else: an object
  standing now is static to every gate, and the map must forget it once it leaves). Per class,
  ``recall`` is the fraction of its beams given that answer and ``precision`` the fraction of
  the beams given that answer whose class expects it (static and semi-static share the kept answer).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from floorplans.floorplan import OCCUPIED, Floorplan, footprint_mask
from mapping.estimation.gate import MOVING
from mapping.estimation.occupancy import OccupancyGrid, logit

# beam classes of the simulator's runs (sim_lidar.scenarios; not imported: evaluation reads arrays)
CLASS_STATIC = 0
CLASS_MOVING = 1
CLASS_SEMI_STATIC = 2
_CLASS_NAMES = {CLASS_STATIC: "static", CLASS_MOVING: "moving", CLASS_SEMI_STATIC: "semi_static"}
_RING = np.ones((3, 3), np.uint8)  # a footprint's cells and their 8 neighbours


def _fixture_final(run: Any) -> tuple[NDArray[np.int64], NDArray[np.bool_]]:
    """Indices of the fixtures present at the last step, and ``(T, N)``: object ``i`` is at its final pose."""
    fixture = np.asarray(run.object_fixture, dtype=bool)
    present = np.asarray(run.object_present, dtype=bool)
    pos = np.asarray(run.mover_positions)
    final = np.flatnonzero(fixture & present[-1]) if pos.shape[1] else np.zeros(0, dtype=np.int64)
    at_final = np.zeros(present.shape, dtype=bool)
    if pos.shape[1]:
        at_final = (np.linalg.norm(pos - pos[-1], axis=2) <= 1e-9) & present
    return final, at_final


def _standing_at_end(run: Any, min_stand_s: float) -> NDArray[np.int64]:
    """Objects that are not fixtures, present at the last step and unmoved for its last ``min_stand_s``."""
    pos = np.asarray(run.mover_positions)
    T = pos.shape[0]
    if pos.shape[1] == 0 or T < 2:
        return np.zeros(0, dtype=np.int64)
    dt = float(run.times[1] - run.times[0])
    m = min(T, max(2, math.ceil(min_stand_s / dt) + 1))
    present = np.asarray(run.object_present, dtype=bool)[-m:].all(axis=0)
    still = (np.linalg.norm(pos[-m:] - pos[-1], axis=2) <= 1e-9).all(axis=0)
    return np.flatnonzero(present & still & ~np.asarray(run.object_fixture, dtype=bool))


def final_layout(plan: Floorplan, run: Any, min_stand_s: float = 1.0) -> Floorplan:
    """The plan with the objects standing at the run's last step rasterised as occupied.

    Those are the fixtures present at the last step, in their last place, and the people who have
    stood still for at least ``min_stand_s`` at its end: a map that holds a person standing there
    is right, not haunted. Only the fixtures count among the walls the map should find
    (:func:`observable_walls`); a mapped standing person is neither a ghost nor required.
    """
    final, _ = _fixture_final(run)
    final = np.union1d(final, _standing_at_end(run, min_stand_s)).astype(np.int64)
    if final.size == 0:
        return plan
    k = -1
    mask = footprint_mask(
        plan,
        np.asarray(run.mover_positions)[k, final],
        np.asarray(run.object_sizes)[final],
        np.asarray(run.object_is_box)[final],
        np.asarray(run.mover_headings)[k, final],
    )
    return plan.with_occupied(mask, f"{plan.name}_final")


def observable_walls(layout: Floorplan, run: Any) -> NDArray[np.bool_]:
    """Wall cells of ``layout`` that some true beam hit (scoring only: uses the true poses).

    A beam counts when it returned from a static wall (label 0) or from a fixture standing at its
    final place; the layout's occupied cells within one cell of those endpoints are observable.
    """
    final, at_final = _fixture_final(run)
    labels = np.asarray(run.labels)
    hit = np.zeros(layout.occupancy.shape, dtype=np.uint8)
    angles = np.asarray(run.angles)
    keep_obj = np.zeros(max(int(labels.max(initial=0)), np.asarray(run.mover_positions).shape[1]) + 1, dtype=bool)
    keep_obj[final + 1] = True
    for k in range(labels.shape[0]):
        ok = labels[k] == 0
        if final.size:
            lab = labels[k]
            obj_ok = (lab > 0) & keep_obj[np.maximum(lab, 0)]
            obj_ok[obj_ok] &= at_final[k, lab[obj_ok] - 1]
            ok = ok | obj_ok
        if not ok.any():
            continue
        x, y, th = run.poses[k]
        r = run.ranges[k, ok]
        a = angles[ok] + th
        ij = layout.world_to_cell(np.column_stack([x + r * np.cos(a), y + r * np.sin(a)]))
        inside = layout.in_bounds(ij)
        hit[ij[inside, 1], ij[inside, 0]] = 1
    near = cv2.dilate(hit, np.ones((3, 3), np.uint8)).astype(bool)
    return near & layout.occupied


def ghost_mask(constructed: NDArray[np.integer], layout: Floorplan, tolerance_cells: float = 2) -> NDArray[np.bool_]:
    """Ghost cells of a trinary map on ``layout``'s grid: occupied, in the layout's free space and
    farther than ``tolerance_cells`` from its walls (as :func:`mapping.evaluation.map_compare.compare_maps`
    counts them for a map in the layout's frame)."""
    occupied = np.asarray(constructed) == OCCUPIED
    walls = layout.occupied
    if not walls.any():
        return occupied & layout.free
    d = cv2.distanceTransform(np.where(walls, 0, 1).astype(np.uint8), cv2.DIST_L2, cv2.DIST_MASK_PRECISE)
    return occupied & (d > tolerance_cells) & layout.free


@dataclass
class LeaveEvent:
    """An object leaving a place it stood at: its index, the step it left and the footprint cells."""

    obj: int
    step: int
    cells: NDArray[np.int64]  # (M, 2) (iy, ix) on the map grid


def leave_events(layout: Floorplan, run: Any, min_stand_s: float = 1.0) -> list[LeaveEvent]:
    """Every departure of an object from a place it stood at for at least ``min_stand_s`` (module docstring)."""
    pos = np.asarray(run.mover_positions)
    present = np.asarray(run.object_present, dtype=bool)
    T, n = pos.shape[:2]
    if n == 0 or T < 2:
        return []
    dt = float(run.times[1] - run.times[0])
    min_steps = max(1, math.ceil(min_stand_s / dt))
    moved = np.zeros((T, n), dtype=bool)
    moved[1:] = np.linalg.norm(np.diff(pos, axis=0), axis=2) > 1e-9
    events = []
    for i in range(n):
        still = 0
        for k in range(1, T):
            if present[k - 1, i] and not moved[k, i] and present[k, i]:
                still += 1
                continue
            if present[k - 1, i] and still + 1 >= min_steps and (moved[k, i] or not present[k, i]):
                mask = footprint_mask(
                    layout,
                    pos[k - 1, i][None],
                    np.asarray(run.object_sizes)[i][None],
                    np.asarray(run.object_is_box)[i : i + 1],
                    np.asarray(run.mover_headings)[k - 1, i : i + 1],
                )
                # and the cells around it: a surface on a cell boundary puts its returns in the
                # neighbouring cell, whose centre lies outside the footprint
                mask = cv2.dilate(mask.astype(np.uint8), _RING).astype(bool) & ~layout.occupied
                if mask.any():
                    events.append(LeaveEvent(i, k, np.argwhere(mask)))
            still = 0
    return events


@dataclass
class ForgetTracker:
    """Follows, scan by scan, how long the map keeps each object that left (module docstring).

    Call :meth:`step` after every scan's map update with the scan index and the grid.
    """

    events: list[LeaveEvent]
    dt: float
    watched: dict[int, NDArray[np.int64]] = field(default_factory=dict)
    forget_s: dict[int, float] = field(default_factory=dict)
    seen: dict[int, NDArray[np.bool_]] = field(default_factory=dict)  # watched cell crossed after leaving
    last: dict[int, NDArray[np.float64]] = field(default_factory=dict)  # watched cells' last value

    def step(self, k: int, grid: OccupancyGrid) -> None:
        """Record the event cells the map holds at their departure and which of them cleared."""
        self._step(k, grid.log_odds, logit(grid.config.occupied_thresh))

    def step_probability(self, k: int, probability: NDArray[np.float64], occupied_thresh: float) -> None:
        """:meth:`step` from the grid's occupancy probabilities (NaN: never observed)."""
        self._step(k, probability, occupied_thresh)

    def needs(self, k: int) -> bool:
        """Whether :meth:`step` at scan ``k`` reads the grid: an event departs at ``k``, or one the map
        still holds has not cleared yet (every other scan, the grid need not be computed)."""
        return any(
            e.step == k or (e_i in self.watched and e_i not in self.forget_s and k >= e.step)
            for e_i, e in enumerate(self.events)
        )

    def _step(self, k: int, value: NDArray[np.float64], above: float) -> None:
        for e_i, e in enumerate(self.events):
            if e.step == k:
                occ = value[e.cells[:, 0], e.cells[:, 1]] > above
                if occ.any():
                    self.watched[e_i] = e.cells[occ]
                    self.seen[e_i] = np.zeros(int(occ.sum()), dtype=bool)
                    self.last[e_i] = value[e.cells[occ, 0], e.cells[occ, 1]].astype(np.float64)
                    continue
            if e_i in self.watched and k > e.step:
                c = self.watched[e_i]
                now = value[c[:, 0], c[:, 1]]
                self.seen[e_i] |= now < self.last[e_i]
                self.last[e_i] = now.astype(np.float64)
                if e_i not in self.forget_s and not (now > above).any():
                    self.forget_s[e_i] = (k - e.step) * self.dt

    def unseen_cells(self, above: float) -> NDArray[np.int64]:
        """``(M, 2)`` (iy, ix): watched cells whose last value is above ``above`` and that no beam
        crossed after their object left (``above`` on the scale :meth:`_step` was given)."""
        parts = [c[~self.seen[i] & (self.last[i] > above)] for i, c in self.watched.items()]
        return np.unique(np.concatenate(parts), axis=0) if parts else np.zeros((0, 2), dtype=np.int64)

    def summary(self) -> dict[str, Any]:
        """Events seen in the map, how many were forgotten, and the median and worst forget time (s)."""
        times = [self.forget_s[i] for i in self.watched if i in self.forget_s]
        return {
            "events": len(self.events),
            "mapped": len(self.watched),
            "forgotten": len(times),
            "forget_s_median": float(np.median(times)) if times else math.nan,
            "forget_s_max": float(np.max(times)) if times else math.nan,
        }


def gate_label_scores(gate_labels: NDArray[np.integer], classes: NDArray[np.integer]) -> dict[str, dict[str, Any]]:
    """Per beam class: beams, fraction flagged, precision and recall of the expected answer (module docstring)."""
    g = np.asarray(gate_labels)
    c = np.asarray(classes)
    judged = c >= 0
    flagged = (g == MOVING) & judged
    kept = ~(g == MOVING) & judged
    static_now = (c == CLASS_STATIC) | (c == CLASS_SEMI_STATIC)
    out: dict[str, dict[str, Any]] = {}
    for cls, name in _CLASS_NAMES.items():
        mine = c == cls
        n = int(mine.sum())
        answer = flagged if cls == CLASS_MOVING else kept
        right = (c == CLASS_MOVING) if cls == CLASS_MOVING else static_now
        given = int(answer.sum())
        out[name] = {
            "beams": n,
            "given": given,
            "flagged_fraction": float((flagged & mine).sum() / n) if n else math.nan,
            "recall": float((answer & mine).sum() / n) if n else math.nan,
            "precision": float((answer & right).sum() / given) if given else math.nan,
        }
    return out


def pool_label_scores(per_run: list[dict[str, dict[str, Any]]]) -> dict[str, dict[str, Any]]:
    """Pool :func:`gate_label_scores` of several runs (fractions weighted by their beam counts)."""
    out: dict[str, dict[str, Any]] = {}
    for name in _CLASS_NAMES.values():
        rows = [r[name] for r in per_run if name in r]
        beams = sum(r["beams"] for r in rows)
        given = sum(r["given"] for r in rows)

        def mean(key: str, weight: str, rows=rows) -> float:
            w = sum(r[weight] for r in rows if r[weight])
            return sum(r[key] * r[weight] for r in rows if r[weight]) / w if w else math.nan

        out[name] = {
            "beams": beams,
            "given": given,
            "flagged_fraction": mean("flagged_fraction", "beams"),
            "recall": mean("recall", "beams"),
            "precision": mean("precision", "given"),
        }
    return out
