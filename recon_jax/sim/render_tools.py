"""Pictures of worlds: top-down maps (matplotlib) and camera-frame grids / animations.

`plot_world_map(ax, worlds, i, trajectory=None)` draws world i's obstacles by kind, the start
and goal; the exploration code draws its graphs on top of the same axes (world metres).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from recon_jax.sim.slots import BOX, CYL, KINDS

KIND_COLORS = {
    "tree": "#6b4a2b", "canopy": "#2e7d32", "rock": "#8d8d8d", "building": "#b0a48f",
    "wall": "#7b6f63", "fence": "#c8b27a", "car": "#1f77b4", "dumpster": "#0d47a1",
    "bin": "#2e7d5b", "bench": "#8d6e63", "cone": "#ff7f0e", "pole": "#607d8b",
    "hay_bale": "#e0c068", "crate": "#a0522d", "table": "#795548", "truck": "#d62728",
    "landmark": "#e91e63", "skyline": "#9e9e9e",
}  # fmt: skip


def plot_world_map(ax, worlds, i: int, trajectory=None, *, legend: bool = True):
    """Top-down map of world i on ax: obstacles coloured by kind (canopies translucent), start
    (green triangle, pointing along its yaw), goal (red star), optional trajectory [T,>=2]."""
    from matplotlib import patches
    from matplotlib.transforms import Affine2D

    st = worlds.slot_type
    seen = set()
    order = np.argsort(worlds.kind[i] == KINDS.index("canopy"))[::-1]  # canopies first (below)
    for s in order:
        if not worlds.active[i, s]:
            continue
        kind = KINDS[worlds.kind[i, s]]
        x, y, _ = worlds.pos[i, s]
        sz, yaw = worlds.size[i, s], float(worlds.yaw[i, s])
        color = KIND_COLORS[kind]
        alpha = 0.25 if kind == "canopy" else 0.9
        if st[s] == BOX or (st[s] == CYL and worlds.lying[i, s]):
            hx, hy = (sz[0], sz[1]) if st[s] == BOX else (sz[1], sz[0])
            p = patches.Rectangle((-hx, -hy), 2 * hx, 2 * hy, color=color, alpha=alpha, lw=0)
            p.set_transform(Affine2D().rotate(yaw).translate(x, y) + ax.transData)
        else:
            p = patches.Circle((x, y), sz[0], color=color, alpha=alpha, lw=0)
        p.set_label(kind if kind not in seen else None)
        seen.add(kind)
        ax.add_patch(p)
    if trajectory is not None:
        tr = np.asarray(trajectory)
        ax.plot(tr[:, 0], tr[:, 1], "-", color="cyan", lw=1.2, label="trajectory")
    sx, sy, syaw = worlds.start[i]
    gx, gy, _ = worlds.goal[i]
    ax.plot(
        sx,
        sy,
        marker=(3, 0, np.degrees(syaw) - 90),
        ms=12,
        color="limegreen",
        mec="k",
        ls="",
        label="start",
    )
    ax.plot(gx, gy, "*", ms=16, color="red", mec="k", ls="", label="goal")
    h = worlds.size_m / 2
    ax.set_xlim(-h, h)
    ax.set_ylim(-h, h)
    ax.set_aspect("equal")
    ax.set_facecolor(tuple(worlds.ground_rgba[i, :3] * 0.5 + 0.5))
    ax.set_title(f"{worlds.family[i]} ({worlds.split}, world {int(worlds.index[i])})")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    if legend:
        ax.legend(loc="upper left", fontsize=6, ncol=2, framealpha=0.7)
    return ax


def frame_grid(frames: np.ndarray, cols: int = 4, pad: int = 2) -> np.ndarray:
    """uint8 [K,H,W,3] -> one uint8 image with the frames in a grid (white padding)."""
    k, h, w, _ = frames.shape
    rows = -(-k // cols)
    out = np.full((rows * (h + pad) + pad, cols * (w + pad) + pad, 3), 255, np.uint8)
    for j, f in enumerate(frames):
        r, c = divmod(j, cols)
        out[
            pad + r * (h + pad) : pad + r * (h + pad) + h,
            pad + c * (w + pad) : pad + c * (w + pad) + w,
        ] = f
    return out


def render_world(
    out_dir,
    worlds,
    *,
    frames: int = 16,
    seed: int = 0,
    image_size=(160, 120),
    video: bool = False,
) -> list[Path]:
    """Write map.png (with a random-walk trajectory), frames.png (camera frames along it) and,
    with video, rollout.gif for world 0 of `worlds` (a 1-world batch). Returns the paths."""
    import jax
    import jax.numpy as jnp
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from PIL import Image

    from recon_jax.sim.collect import rollout_fn, world_keys
    from recon_jax.sim.env import BatchedEnv, EnvConfig

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    env = BatchedEnv(
        EnvConfig(num_worlds=1, image_width=image_size[0], image_height=image_size[1]), worlds
    )
    state = jax.jit(env.reset)(jax.random.key(0))
    _, rec = jax.jit(rollout_fn(env, frames))(state, world_keys(worlds, seed, 0))
    rec = jax.device_get(rec)
    obs, traj = rec["obs"][:, 0], rec["pose"][:, 0]
    goal = np.asarray(env.goal_images(state, jnp.asarray(worlds.goal)))[0]

    fig, ax = plt.subplots(figsize=(7, 7), dpi=120)
    plot_world_map(ax, worlds, 0, trajectory=traj)
    paths = [out / "map.png", out / "frames.png"]
    fig.savefig(paths[0], bbox_inches="tight")
    plt.close(fig)
    shown = np.concatenate([obs[:: max(1, len(obs) // 15)][:15], goal[None]])
    Image.fromarray(frame_grid(shown, cols=4)).save(paths[1])
    if video:
        import imageio.v2 as imageio

        paths.append(out / "rollout.gif")
        imageio.mimsave(paths[2], list(obs), duration=0.25, loop=0)
    return paths
