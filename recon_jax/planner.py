"""T*: the fastest collision-free time to the goal on the TRUE map, for the SCT metric.

SCT (Yokoyama et al. 2021) wants the fastest time allowed by the agent's dynamics; they use
RRT*-Unicycle. We use a deterministic, exact-on-its-lattice alternative that runs on the host:
Dijkstra (scipy.sparse.csgraph) over (cell, heading-bin) states of the occupancy grid.

- K heading bins (default 16, 22.5 deg apart). From (cell, k) the robot may drive one lattice
  step along heading k (offsets (1,0), (2,1), (1,1), (1,2), ... i.e. 8-connected moves plus
  knight moves, so 16 directions), costing step length / v_max; with `reverse` (the default:
  the simulator's robot takes v in [-v_max, v_max]) also one step backwards, heading kept; or
  turn in place to k +- 1, costing (2 pi / K) / w_max; or drive the step while turning one bin
  (arriving with heading k +- 1), costing the longer of the two, as a unicycle that turns as it
  drives. Without that last move (`turn_while_driving=False`, the lattice until session 40) a
  turn always stopped the robot, and T* exceeded drives the simulated robot makes (a quarter
  turn then 8 m: 5.12 s against a 5.00 s drive in the simulator, a review found). The step is
  taken along heading k while the heading sweeps to k +- 1 (an arc's chord is at most half a
  bin off k), and straight lines off the 16 directions pay at most ~2% length, so T* is a
  close, not a strict, lower bound.
- A move is allowed only if the cells it sweeps are free (for diagonal and knight moves the
  cells beside the segment too: no corner cutting). Obstacles may be inflated by a robot radius.
- The start snaps to the nearest bin of its yaw and, like the goal, to the nearest free cell.
  Any heading at any free cell within `goal_radius` of the goal ends the search.

Grid convention (shared with metrics.py): occupancy bool [G_y, G_x], occupancy[iy, ix] covers
x in [ox + ix * res, ox + (ix + 1) * res) and y likewise, with origin = (ox, oy) in metres.
Cost: K * G_y * G_x states and ~3 edges each; a 200 x 200 grid with K = 16 (640k states) plans in
about a second on one CPU core.
"""

from __future__ import annotations

import math

import numpy as np
from scipy import ndimage
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import dijkstra

# Lattice step for each of the 16 heading bins, counter-clockwise from +x (dx, dy in cells).
_OFFSETS_16 = [
    (1, 0), (2, 1), (1, 1), (1, 2), (0, 1), (-1, 2), (-1, 1), (-2, 1),
    (-1, 0), (-2, -1), (-1, -1), (-1, -2), (0, -1), (1, -2), (1, -1), (2, -1),
]  # fmt: skip
_OFFSETS_8 = _OFFSETS_16[::2]


def _swept_cells(dx, dy):
    """Cells (relative to the source) that a move must find free, besides source and target."""
    if abs(dx) + abs(dy) == 1:
        return []
    if abs(dx) == 1 and abs(dy) == 1:
        return [(dx, 0), (0, dy)]
    # Knight move: the segment passes through the two cells between source and target plus the
    # corner cells they share with it; require the 2 x 3 block spanned by the move to be free.
    sx, sy = int(math.copysign(1, dx)), int(math.copysign(1, dy))
    xs = range(0, dx + sx, sx)
    ys = range(0, dy + sy, sy)
    return [(x, y) for x in xs for y in ys if (x, y) not in ((0, 0), (dx, dy))]


def world_to_cell(xy, origin, resolution):
    """(x, y) metres -> (iy, ix) integer cell indices (may be outside the grid)."""
    ix = math.floor((float(xy[0]) - origin[0]) / resolution)
    iy = math.floor((float(xy[1]) - origin[1]) / resolution)
    return iy, ix


def inflate(occupancy, resolution, radius):
    """Marks as occupied every cell whose centre lies within `radius` metres of an obstacle."""
    occ = np.asarray(occupancy, bool)
    if radius <= 0 or not occ.any():
        return occ
    return ndimage.distance_transform_edt(~occ) * resolution <= radius


def _nearest_free(free, cell):
    """The free cell nearest to `cell` (clamped into the grid); None if the grid has none."""
    iy = min(max(cell[0], 0), free.shape[0] - 1)
    ix = min(max(cell[1], 0), free.shape[1] - 1)
    if free[iy, ix]:
        return iy, ix
    if not free.any():
        return None
    _, (ny, nx) = ndimage.distance_transform_edt(~free, return_indices=True)
    return int(ny[iy, ix]), int(nx[iy, ix])


def plan_time(
    occupancy,
    origin,
    resolution,
    start_pose,
    goal_xy,
    *,
    v_max,
    w_max,
    goal_radius=0.0,
    robot_radius=0.0,
    heading_bins=16,
    reverse=True,
    turn_while_driving=True,
    return_border=False,
):
    """T* in seconds from start_pose (x, y, yaw) to goal_xy on the true occupancy grid.

    Returns inf when the goal is unreachable. See the module docstring for the model.
    turn_while_driving: False keeps only drives and turns in place (the lattice before
    session 40, whose T* could exceed a drive the robot makes).
    return_border: also return whether the fastest path found touches the grid's outermost
    cells (on a window cut from a larger map, a faster path may then leave the window).
    """
    if heading_bins not in (8, 16):
        raise ValueError("heading_bins must be 8 or 16")
    offsets = _OFFSETS_16 if heading_bins == 16 else _OFFSETS_8
    free = ~inflate(occupancy, resolution, robot_radius)
    gy, gx = free.shape
    k_bins = heading_bins
    start = _nearest_free(free, world_to_cell(start_pose[:2], origin, resolution))
    goal = _nearest_free(free, world_to_cell(goal_xy, origin, resolution))
    if start is None or goal is None:
        return (math.inf, False) if return_border else math.inf

    n_cells = gy * gx
    cell_id = np.arange(n_cells).reshape(gy, gx)
    rows, cols, costs = [], [], []
    # Turns in place: (cell, k) -> (cell, k +- 1).
    turn_cost = (2 * math.pi / k_bins) / w_max
    free_ids = cell_id[free]
    for k in range(k_bins):
        for dk in (-1, 1):
            rows.append(k * n_cells + free_ids)
            cols.append(((k + dk) % k_bins) * n_cells + free_ids)
            costs.append(np.full(free_ids.shape, turn_cost))
    # Drives: (cell, k) -> (cell + offset_k, k) when source, target and swept cells are free.
    yy, xx = np.nonzero(free)
    for k, (dx, dy) in enumerate(offsets):
        ok = np.ones(yy.shape, bool)
        for cx, cy in [(dx, dy), *_swept_cells(dx, dy)]:
            ty, tx = yy + cy, xx + cx
            inside = (ty >= 0) & (ty < gy) & (tx >= 0) & (tx < gx)
            ok &= inside
            ok[inside] &= free[ty[inside], tx[inside]]
        src = cell_id[yy[ok], xx[ok]]
        dst = cell_id[yy[ok] + dy, xx[ok] + dx]
        drive = math.hypot(dx, dy) * resolution / v_max
        cost = np.full(src.shape, drive)
        # Turning one bin while driving the step: the unicycle does both at once, so the
        # move takes the longer of the two (it arrives with heading k +- 1).
        turning = np.full(src.shape, max(drive, turn_cost))
        # Forward along heading k; with reverse also backwards along the opposite heading,
        # which makes the same cell move (offset k + K/2 = -offset k).
        layers = (k, (k + k_bins // 2) % k_bins) if reverse else (k,)
        for layer in layers:
            rows.append(layer * n_cells + src)
            cols.append(layer * n_cells + dst)
            costs.append(cost)
            if turn_while_driving:
                for dk in (-1, 1):
                    rows.append(layer * n_cells + src)
                    cols.append(((layer + dk) % k_bins) * n_cells + dst)
                    costs.append(turning)
    n_states = k_bins * n_cells
    mat = csr_matrix(
        (np.concatenate(costs), (np.concatenate(rows), np.concatenate(cols))),
        shape=(n_states, n_states),
    )
    k0 = round(float(start_pose[2]) / (2 * math.pi / k_bins)) % k_bins
    src_state = k0 * n_cells + cell_id[start]
    dist, pred = dijkstra(mat, directed=True, indices=src_state, return_predecessors=True)
    # Goal region: free cells whose centres lie within goal_radius of the goal point (or the
    # goal's own cell), any heading.
    cy = origin[1] + (np.arange(gy) + 0.5) * resolution
    cx = origin[0] + (np.arange(gx) + 0.5) * resolution
    near = np.hypot(cx[None, :] - goal_xy[0], cy[:, None] - goal_xy[1]) <= goal_radius
    region = (near & free).copy()
    region[goal] = True
    goal_ids = cell_id[region]
    per_state = dist.reshape(k_bins, n_cells)[:, goal_ids]
    best = float(per_state.min())
    if not return_border:
        return best
    if not math.isfinite(best):
        return best, False
    k_end, j_end = np.unravel_index(int(np.argmin(per_state)), per_state.shape)
    state, cells = int(k_end) * n_cells + int(goal_ids[j_end]), []
    while state >= 0:  # predecessors back to the start (-9999 ends the chain)
        cells.append(state % n_cells)
        state = int(pred[state])
    iy, ix = np.divmod(np.asarray(cells), gx)
    border = bool(np.any((iy == 0) | (iy == gy - 1) | (ix == 0) | (ix == gx - 1)))
    return best, border
