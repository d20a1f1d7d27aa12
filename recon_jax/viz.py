"""Pictures of exploration runs (matplotlib, Agg backend): Fig.-3-style maps and camera strips.

`plot_episode(ax, worlds, i, ...)` draws on top of `sim.render_tools.plot_world_map`: the
exploration trajectory, the navigation trajectory, the topological graph (nodes at their
ground-truth insertion poses `node_pose`, edges wherever a predicted distance is stored),
start and goal; the view is zoomed to what the robot saw. `save_episode_map` puts the goal image
beside the map (the paper's Fig. 3 layout); `save_camera_strip` writes rows of frames.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

EXPLORE_COLOR = "#1565c0"
NAV_COLOR = "#ff6f00"
GRAPH_COLOR = "#37474f"


def _figure(*args, **kwargs):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt, plt.subplots(*args, **kwargs)


def graph_segments(graph) -> tuple[np.ndarray, np.ndarray]:
    """(node xy [K, 2] of the valid nodes, edge segments [E, 2, 2]) of ONE world's graph.

    An undirected segment per node pair with an edge in either direction."""
    valid = np.asarray(graph.valid, bool)
    pose = np.asarray(graph.node_pose)[:, :2]
    dist = np.asarray(graph.dist)
    linked = np.isfinite(dist) | np.isfinite(dist.T)
    linked &= valid[:, None] & valid[None, :]
    ii, jj = np.nonzero(np.triu(linked, k=1))
    return pose[valid], np.stack([pose[ii], pose[jj]], axis=1).reshape(-1, 2, 2)


def driven_segments(graph) -> np.ndarray:
    """Segments [E, 2, 2] of the edges the robot drove (GraphState.driven), one per pair."""
    driven = getattr(graph, "driven", None)
    if driven is None:
        return np.zeros((0, 2, 2))
    valid = np.asarray(graph.valid, bool)
    pose = np.asarray(graph.node_pose)[:, :2]
    d = np.asarray(driven, bool)
    d = (d | d.T) & valid[:, None] & valid[None, :]
    ii, jj = np.nonzero(np.triu(d, k=1))
    return np.stack([pose[ii], pose[jj]], axis=1).reshape(-1, 2, 2)


def _zoom(ax, points, margin=3.0, size_m=None):
    """Square view around all points [K, 2] with `margin` metres, inside the map."""
    lo, hi = points.min(0) - margin, points.max(0) + margin
    c, half = (lo + hi) / 2, max(hi - lo) / 2
    if size_m is not None:
        half = min(half, size_m / 2)
        c = np.clip(c, -size_m / 2 + half, size_m / 2 - half)
    ax.set_xlim(c[0] - half, c[0] + half)
    ax.set_ylim(c[1] - half, c[1] + half)


def plot_episode(
    ax, worlds, i, *, explore_traj=None, nav_traj=None, graph=None, zoom=True, legend=True
):
    """World i's map with the runs and graph on top (metres). legend=False leaves the legend
    to the caller (ax.get_legend_handles_labels()). Returns ax."""
    from matplotlib.collections import LineCollection

    from recon_jax.sim.render_tools import plot_world_map

    plot_world_map(ax, worlds, i, legend=False)
    pts = [np.asarray(worlds.start[i])[None, :2], np.asarray(worlds.goal[i])[None, :2]]
    if graph is not None:
        nodes, segs = graph_segments(graph)
        if len(segs):
            ax.add_collection(
                LineCollection(segs, colors=GRAPH_COLOR, linewidths=0.6, alpha=0.6, zorder=3)
            )
        ax.plot(
            nodes[:, 0], nodes[:, 1], "o", ms=4, mfc="white", mec=GRAPH_COLOR, zorder=4,
            label=f"graph ({len(nodes)} nodes, {len(segs)} edges)",
        )  # fmt: skip
        driven = driven_segments(graph)
        if len(driven):  # the edges the robot drove: the explored route as a graph
            ax.add_collection(
                LineCollection(driven, colors="black", linewidths=1.4, alpha=0.8, zorder=3)
            )
            ax.plot([], [], "-", color="black", lw=1.4, label=f"driven edges ({len(driven)})")
        pts.append(nodes)
    # Navigation dashed on top of a wider exploration line: where they coincide (Alg. 2
    # retracing the explored route) both stay visible.
    for tr, color, name, style, lw in ((explore_traj, EXPLORE_COLOR, "exploration", "-", 2.4),
                                       (nav_traj, NAV_COLOR, "navigation", "--", 1.4)):  # fmt: skip
        if tr is None:
            continue
        tr = np.asarray(tr)
        ax.plot(tr[:, 0], tr[:, 1], style, color=color, lw=lw, zorder=5, label=name)
        ax.plot(tr[-1, 0], tr[-1, 1], "o", ms=5, color=color, mec="k", zorder=6)
        pts.append(tr[:, :2])
    if zoom:
        _zoom(ax, np.concatenate(pts), size_m=worlds.size_m)
    if legend:
        ax.legend(loc="upper left", fontsize=7, framealpha=0.8)
    return ax


def save_episode_map(path, worlds, i, *, goal_image, explore_traj=None, nav_traj=None,
                     graph=None, result=None):  # fmt: skip
    """map.png: the episode map (left) beside the goal image (right), with the scores in the
    title when `result` (a results.json entry) is given."""
    plt, (fig, (ax_map, ax_goal)) = _figure(
        1, 2, figsize=(11, 6), dpi=110, gridspec_kw={"width_ratios": [2, 1]}
    )
    plot_episode(
        ax_map, worlds, i, explore_traj=explore_traj, nav_traj=nav_traj, graph=graph, legend=False
    )
    ax_goal.imshow(np.asarray(goal_image))
    ax_goal.set_title("goal image")
    ax_goal.axis("off")
    # The legend goes under the goal image, where it cannot hide the start or goal markers
    # (in the map's corner it covered them when the route ran there).
    handles, labels = ax_map.get_legend_handles_labels()
    ax_goal.legend(
        handles, labels, loc="upper center", bbox_to_anchor=(0.5, -0.03), fontsize=8, ncol=2
    )
    if result is not None:
        interrupted = result.get("interrupted")
        parts = ["interrupted while exploring"] if interrupted else [f"success {result['success']}"]
        for key, name in (("exploration_time_s", "explore"), ("navigation_time_s", "navigate")):
            if result.get(key) is not None:
                parts.append(f"{name} {result[key]:.1f} s")
        if result.get("sct") is not None:
            parts.append(f"SCT {result['sct']:.2f}")
        fig.suptitle(", ".join(parts), fontsize=10)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return Path(path)


def save_camera_strip(path, rows, goal_image=None):
    """camera_strip.png: rows = [(label, uint8 [K, h, w, 3]), ...], one row of frames each
    (in route order), the goal image at the end of the first row."""
    cols = max(len(f) for _, f in rows) + (goal_image is not None)
    h, w = rows[0][1].shape[1:3]
    plt, (fig, axes) = _figure(
        len(rows), cols, figsize=(1.6 * cols, 1.6 * h / w * len(rows) + 0.4), dpi=110,
        squeeze=False,
    )  # fmt: skip
    for r, (label, frames) in enumerate(rows):
        for c in range(cols):
            ax = axes[r, c]
            ax.axis("off")
            if c < len(frames):
                ax.imshow(frames[c])
                if c == 0:
                    ax.set_title(label, fontsize=8, loc="left")
            elif r == 0 and goal_image is not None and c == cols - 1:
                ax.imshow(goal_image)
                ax.set_title("goal", fontsize=8)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return Path(path)
