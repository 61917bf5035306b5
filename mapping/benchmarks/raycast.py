"""Ray-casting benchmarks: ours on the lab and a generated 1000 x 1000 plan (static and with movers,
360 and 1080 beams), and ours beside open3d's ``RaycastingScene`` on the same plans (walls extruded to
a mesh) and the same rays."""

from __future__ import annotations

import math
from functools import partial
from typing import Any

import numpy as np
from numpy.typing import NDArray

from floorplans import Floorplan
from floorplans.floorplan import FREE, OCCUPIED
from mapping.benchmarks.common import Sizes, spread, timed


def grid_plan(size: int = 1000, resolution: float = 0.05, room: int = 100, seed: int = 0) -> Floorplan:
    """A deterministic ``size x size`` floor plan of rooms with doorways and boxes.

    Rooms are ``room`` cells square, separated by 2-cell walls, each wall segment with one
    1 m doorway at a random place; each room holds 0 to 3 boxes of 6 to 24 cells a side. The
    same ``seed`` gives the same plan.
    """
    rng = np.random.default_rng(seed)
    occ = np.full((size, size), FREE, dtype=np.int8)
    wall, door = 2, max(2, round(1.0 / resolution))
    lines = [*range(0, size, room), size - wall]
    for c in lines:
        occ[c : c + wall, :] = OCCUPIED
        occ[:, c : c + wall] = OCCUPIED
    inner = lines[1:-1]
    for c in inner:  # doorways through the wall at row/column c, one per room segment
        for a in lines[:-1]:
            lo = a + wall + 2
            hi = min(a + room, size - wall) - door - 2
            if hi <= lo:
                continue
            s = int(rng.integers(lo, hi))
            occ[c : c + wall, s : s + door] = FREE
            occ[s : s + door, c : c + wall] = FREE
    for y0 in lines[:-1]:
        for x0 in lines[:-1]:
            for _ in range(int(rng.integers(0, 4))):
                w, h = (int(v) for v in rng.integers(6, 25, size=2))
                span_x = min(x0 + room, size - wall) - x0 - 2 * wall - w - 8
                span_y = min(y0 + room, size - wall) - y0 - 2 * wall - h - 8
                if span_x <= 0 or span_y <= 0:
                    continue
                bx = x0 + wall + 4 + int(rng.integers(0, span_x))
                by = y0 + wall + 4 + int(rng.integers(0, span_y))
                occ[by : by + h, bx : bx + w] = OCCUPIED
    return Floorplan(occupancy=occ, resolution=resolution, origin=(0.0, 0.0, 0.0), name=f"grid{size}")


def _free_poses(plan: Floorplan, n: int, rng: np.random.Generator, clearance_m: float = 0.2) -> NDArray[np.float64]:
    """``n`` random poses at cell centres at least ``clearance_m`` from any occupied cell."""
    from scipy.ndimage import distance_transform_edt

    d = distance_transform_edt(~plan.occupied) * plan.resolution
    iy, ix = np.nonzero((plan.occupancy == FREE) & (d >= clearance_m))
    pick = rng.integers(0, iy.size, size=n)
    xy = plan.cell_to_world(np.column_stack([ix[pick], iy[pick]]))
    return np.column_stack([xy, rng.uniform(-math.pi, math.pi, size=n)])


def _movers_near(poses: NDArray[np.float64], rng: np.random.Generator):
    """Per scan, a disc (r 0.25 m) and a box (0.6 x 0.4 m) 1 to 3 m from the sensor."""
    from sim_lidar.raycast import MoverShapes

    out = []
    for x, y, _ in poses:
        d = rng.uniform(1.0, 3.0, size=2)
        b = rng.uniform(-math.pi, math.pi, size=3)
        out.append(
            MoverShapes(
                discs=[[x + d[0] * math.cos(b[0]), y + d[0] * math.sin(b[0]), 0.25]],
                disc_ids=[0],
                boxes=[[x + d[1] * math.cos(b[1]), y + d[1] * math.sin(b[1]), 0.3, 0.2, b[2]]],
                box_ids=[1],
            )
        )
    return out


def _cast_static(caster, poses: NDArray[np.float64], angles: NDArray[np.float64], max_range: float) -> None:
    caster.cast_batch(poses[:, :2], angles, poses[:, 2], max_range)


def _cast_with_movers(caster, poses, angles, max_range: float, movers) -> None:
    for i in range(poses.shape[0]):
        caster.cast(poses[i, :2], angles + poses[i, 2], max_range, movers[i])


def extruded_mesh(plan: Floorplan, height: float = 1.0) -> tuple[NDArray[np.float64], NDArray[np.int32]]:
    """The plan's occupied cells as walls: a triangle mesh of every cell side between an occupied
    cell and a free, unknown or outside one, extruded from ``z = -height`` to ``+height`` metres.

    Returns ``(vertices (V, 3), triangles (T, 3))``; two triangles per cell side. The walls are the
    closed squares :class:`sim_lidar.raycast.Raycaster` casts against, so a ray in the plane z = 0
    meets the mesh where it meets the grid.
    """
    occ = np.pad(plan.occupied, 1, constant_values=False)
    res = plan.resolution
    ox, oy = plan.origin[0], plan.origin[1]
    # sides between rows (horizontal segments) and between columns (vertical segments), in padded cells
    iy, ix = np.nonzero(occ[1:, 1:-1] != occ[:-1, 1:-1])  # boundary at y = iy (grid row index), x from ix to ix+1
    h_segments = np.column_stack([ix, iy, ix + 1, iy])
    iy, ix = np.nonzero(occ[1:-1, 1:] != occ[1:-1, :-1])  # boundary at x = ix, y from iy to iy+1
    v_segments = np.column_stack([ix, iy, ix, iy + 1])
    seg = np.vstack([h_segments, v_segments]).astype(np.float64)
    x0, y0 = ox + seg[:, 0] * res, oy + seg[:, 1] * res
    x1, y1 = ox + seg[:, 2] * res, oy + seg[:, 3] * res
    lo, hi = np.full(len(seg), -height), np.full(len(seg), height)
    vertices = np.stack(
        [
            np.column_stack([x0, y0, lo]),
            np.column_stack([x1, y1, lo]),
            np.column_stack([x1, y1, hi]),
            np.column_stack([x0, y0, hi]),
        ],
        axis=1,
    ).reshape(-1, 3)
    base = 4 * np.arange(len(seg), dtype=np.int32)[:, None]
    triangles = np.concatenate([base + np.array([0, 1, 2]), base + np.array([0, 2, 3])], axis=1).reshape(-1, 3)
    return vertices, triangles.astype(np.int32)


def _open3d_scene(plan: Floorplan):
    import open3d as o3d

    vertices, triangles = extruded_mesh(plan)
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(vertices.astype(np.float32)), o3d.core.Tensor(triangles.astype(np.uint32)))
    return scene


def _open3d_rays(poses: NDArray[np.float64], angles: NDArray[np.float64]):
    """The same rays as ``cast_batch(poses[:, :2], angles, poses[:, 2])``: ``(N B, 6)`` float32 rays in z = 0."""
    import open3d as o3d

    h = poses[:, 2:3] + angles[None, :]
    n = h.size
    rays = np.zeros((n, 6), dtype=np.float32)
    rays[:, 0] = np.repeat(poses[:, 0], angles.shape[0])
    rays[:, 1] = np.repeat(poses[:, 1], angles.shape[0])
    rays[:, 3] = np.cos(h).reshape(-1)
    rays[:, 4] = np.sin(h).reshape(-1)
    return o3d.core.Tensor(rays)


def bench_raycast_open3d(plans: dict[str, Floorplan], sizes: Sizes, max_range: float = 12.0) -> list[dict[str, Any]]:
    """Ours (``cast_batch``) and open3d's ``RaycastingScene.cast_rays`` on the same plans and rays.

    The plan's walls are extruded to a mesh (:func:`extruded_mesh`); open3d casts the rays of the
    same random poses and beam angles in the plane z = 0, in float32 on all cores, without a range
    limit (every plan here is closed, so every ray hits). The two are timed alternately, each
    repeat, so load on the machine hits both alike. ``agree`` is the fraction of our returns that
    open3d puts within 1 mm.
    """
    from sim_lidar.raycast import Raycaster

    rows = []
    for name, plan in plans.items():
        caster = Raycaster(plan)
        scene = _open3d_scene(plan)
        poses = _free_poses(plan, sizes.ray_scans, np.random.default_rng(1))
        angles = -math.pi + (2.0 * math.pi / 360) * np.arange(360)
        rays = _open3d_rays(poses, angles)
        n_rays = poses.shape[0] * angles.shape[0]
        ours_fn = partial(caster.cast_batch, poses[:, :2], angles, poses[:, 2], max_range)
        theirs_fn = partial(scene.cast_rays, rays)
        ours_r, theirs = ours_fn(), theirs_fn()  # warm-up, and the agreement check
        t_hit = theirs["t_hit"].numpy().reshape(ours_r.shape)
        ok = np.isfinite(ours_r)
        agree = float(np.mean(np.abs(t_hit[ok] - ours_r[ok]) < 1e-3)) if ok.any() else math.nan
        rates: dict[str, list[float]] = {"ours": [], "open3d": []}
        cpu_rates: dict[str, list[float]] = {"ours": [], "open3d": []}
        for _ in range(sizes.repeats):
            for key, fn in (("ours", ours_fn), ("open3d", theirs_fn)):
                wall, cpu = timed(fn)
                rates[key].append(n_rays / wall / 1e6)
                cpu_rates[key].append(n_rays / cpu / 1e6)
        ratio = [a / b for a, b in zip(rates["ours"], rates["open3d"], strict=True)]
        rows.append(
            {
                "plan": name,
                "beams": 360,
                "scans": int(poses.shape[0]),
                "ours_mrays_per_s": spread(rates["ours"]),
                "open3d_mrays_per_s": spread(rates["open3d"]),
                "ours_mrays_per_cpu_s": spread(cpu_rates["ours"]),
                "open3d_mrays_per_cpu_s": spread(cpu_rates["open3d"]),
                "ours_over_open3d": spread(ratio),
                "agree": agree,
            }
        )
    return rows


def bench_raycast(plans: dict[str, Floorplan], sizes: Sizes, max_range: float = 12.0) -> list[dict[str, Any]]:
    """Rays per second, static (``cast_batch``, all cores) and with two movers (``cast`` per scan)."""
    from sim_lidar.raycast import Raycaster

    rows = []
    for name, plan in plans.items():
        caster = Raycaster(plan)
        rng = np.random.default_rng(1)
        poses = _free_poses(plan, sizes.ray_scans, rng)
        movers = _movers_near(poses, rng)
        for beams in (360, 1080):
            angles = -math.pi + (2.0 * math.pi / beams) * np.arange(beams)
            n_rays = poses.shape[0] * beams

            for kind, fn in (
                ("static", partial(_cast_static, caster, poses, angles, max_range)),
                ("movers", partial(_cast_with_movers, caster, poses, angles, max_range, movers)),
            ):
                fn()  # warm-up (compilation cache, page faults)
                rates, cpu_rates = [], []
                for _ in range(sizes.repeats):
                    wall, cpu = timed(fn)
                    rates.append(n_rays / wall / 1e6)
                    cpu_rates.append(n_rays / cpu / 1e6)
                rows.append(
                    {
                        "plan": name,
                        "beams": beams,
                        "kind": kind,
                        "scans": int(poses.shape[0]),
                        "mrays_per_s": spread(rates),
                        "mrays_per_cpu_s": spread(cpu_rates),
                    }
                )
    return rows
