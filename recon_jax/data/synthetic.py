"""Synthetic RECON-release-layout HDF5 files for tests, demos and benchmarks.

The frames are a smooth pattern that scrolls with the robot's position and turns with its yaw, so
temporal distance between two frames of one trajectory is learnable from the pixels: a goal model
trained on these files can, in principle, reach low distance error. Frames are real JPEGs
(Pillow), stored like the release: a (T,) fixed-length byte-string dataset (`np.bytes_`).
"""

from __future__ import annotations

import io
from collections.abc import Sequence
from pathlib import Path

import numpy as np

DT = 0.25  # s per step: the release is recorded at ~4 Hz (reference/recon-family.md 1.1)


def render_frame(x: float, y: float, yaw: float, image_hw: tuple[int, int]) -> np.ndarray:
    """uint8 [H, W, 3] view of a striped world from pose (x, y, yaw).

    Red: vertical stripes whose phase moves with x (1 stripe period = 2 m of travel) and with yaw
    (turning scrolls the view sideways). Green: a horizontal gradient tilted by y. Blue: a slow
    checker in x and y, so two poses far apart rarely look alike.
    """
    h, w = image_hw
    u = np.linspace(-1.0, 1.0, w, dtype=np.float32)[None, :]
    v = np.linspace(-1.0, 1.0, h, dtype=np.float32)[:, None]
    red = 0.5 + 0.5 * np.sin(2 * np.pi * (2.0 * u + x / 2.0 + yaw / np.pi))
    green = 0.5 + 0.5 * np.tanh(2.0 * v + 0.5 * np.sin(y) + 0.3 * u)
    blue = 0.5 + 0.5 * np.sin(np.pi * (x / 5.0 + u)) * np.cos(np.pi * (y / 5.0 + v))
    red, green, blue = np.broadcast_arrays(red, green, blue)
    img = np.stack([red, green, blue], axis=-1)
    return np.clip(img * 255.0 + 0.5, 0, 255).astype(np.uint8)


def encode_jpeg(image: np.ndarray, quality: int = 90) -> bytes:
    """uint8 [H, W, 3] -> JPEG bytes (Pillow)."""
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(image, "RGB").save(buf, format="JPEG", quality=quality)
    return buf.getvalue()


def jpeg_dataset_array(jpegs: Sequence[bytes]) -> np.ndarray:
    """Packs JPEG byte strings as the release does: a fixed-length `S<n>` array (interior NULs kept;
    numpy strips trailing NULs on read, harmless since a JPEG ends with FF D9)."""
    width = max((len(b) for b in jpegs), default=1)
    return np.array(list(jpegs), dtype=f"S{width}")


def random_walk(num_steps: int, rng: np.random.Generator) -> dict[str, np.ndarray]:
    """Commands and integrated odometry of a forward-driving random walk (unicycle, DT steps)."""
    linear = rng.uniform(0.5, 1.0, num_steps).astype(np.float32)
    # Smooth turning: a low-pass filtered random signal, |w| < ~0.6 rad/s.
    noise = rng.normal(0.0, 0.4, num_steps)
    angular = np.zeros(num_steps, np.float32)
    for t in range(1, num_steps):
        angular[t] = 0.8 * angular[t - 1] + 0.2 * noise[t]
    pos = np.zeros((num_steps, 3), np.float32)
    yaw = np.zeros(num_steps, np.float32)
    for t in range(1, num_steps):
        yaw[t] = yaw[t - 1] + DT * angular[t - 1]
        pos[t, 0] = pos[t - 1, 0] + DT * linear[t - 1] * np.cos(yaw[t - 1])
        pos[t, 1] = pos[t - 1, 1] + DT * linear[t - 1] * np.sin(yaw[t - 1])
    return {"linear": linear, "angular": angular, "position": pos, "yaw": yaw}


def write_recon_file(
    path: str | Path,
    num_steps: int,
    *,
    image_hw: tuple[int, int] = (120, 160),
    collision_at: int | Sequence[int] | None = None,
    seed: int = 0,
) -> Path:
    """Writes one RECON-release-layout HDF5 file with `num_steps` steps and returns its path.

    collision_at: an int marks collision/any True from that step to the end (the release's files
    usually end in a collision); a sequence marks exactly those steps. Steps marked as collisions
    command a back-up (negative linear velocity), as the collecting robot did.
    image_hw: (H, W) of the stored JPEGs (the release stores 640x480; small is faster for tests).
    """
    import h5py

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    walk = random_walk(num_steps, rng)
    collision = np.zeros(num_steps, bool)
    if isinstance(collision_at, int | np.integer):
        collision[int(collision_at) :] = True
    elif collision_at is not None:
        collision[np.asarray(list(collision_at), dtype=int)] = True
    walk["linear"] = np.where(collision, -0.3, walk["linear"]).astype(np.float32)
    # Measured velocities: the commands plus a little noise, as EKF odometry would report.
    meas_lin = walk["linear"] + rng.normal(0, 0.02, num_steps).astype(np.float32)
    meas_ang = walk["angular"] + rng.normal(0, 0.02, num_steps).astype(np.float32)
    jpegs = [
        encode_jpeg(render_frame(float(p[0]), float(p[1]), float(a), image_hw))
        for p, a in zip(walk["position"], walk["yaw"], strict=True)
    ]
    with h5py.File(path, "w") as f:
        f["images/rgb_left"] = jpeg_dataset_array(jpegs)
        f["commands/linear_velocity"] = walk["linear"]
        f["commands/angular_velocity"] = walk["angular"]
        f["jackal/position"] = walk["position"]
        f["jackal/yaw"] = walk["yaw"]
        f["jackal/linear_velocity"] = meas_lin
        f["jackal/angular_velocity"] = meas_ang
        f["collision/any"] = collision
        f["collision/physical"] = collision
        f["collision/close"] = np.zeros(num_steps, bool)
    return path


def write_synthetic_dataset(
    data_dir: str | Path,
    *,
    sessions: int = 3,
    files_per_session: int = 2,
    num_steps: int = 24,
    image_hw: tuple[int, int] = (48, 64),
    seed: int = 0,
) -> list[Path]:
    """A small dataset of release-named files: `sessions` sessions of `files_per_session` pieces,
    each ending in a collision 3 steps before its end."""
    paths = []
    for s in range(sessions):
        stamp = f"2019-08-{10 + s:02d}-16-42-{s:02d}"
        for r in range(files_per_session):
            name = f"jackal_{stamp}_{s}_r{r:02d}.hdf5"
            paths.append(
                write_recon_file(
                    Path(data_dir) / name,
                    num_steps,
                    image_hw=image_hw,
                    collision_at=num_steps - 3,
                    seed=seed + 1000 * s + r,
                )
            )
    return paths
