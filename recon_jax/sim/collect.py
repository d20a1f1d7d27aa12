"""Self-supervised random-walk collection in simulation, written in the RECON release layout.

Policy (paper appendix "Self-Supervised Data Collection"): a time-correlated random walk, so
the robot turns and explores instead of driving straight. Each command is an Ornstein-Uhlenbeck
step towards a target (linear, angular) that is re-drawn with probability `switch_prob` per
command, i.e. held for ~1/switch_prob commands. On a collision or when stuck, the automated
back-up manoeuvre (robot.py) runs, then the walk restarts.

Files: one HDF5 file per (world, chunk): `jackal_<YYYY-MM-DD-HH-MM-SS>_<k>_r00.hdf5` where the
timestamp encodes the world (one session per world: base date + the world's index in hours,
+ 1000 days per seed, + 500 days for the held-out split) and k is the chunk. A chunk is
`chunk_steps` commands from a fresh start (chunk 0: the world's start pose; later chunks: a
free pose drawn from (seed, world, chunk)), so every file is a deterministic function of
(seed, world, chunk) alone. Step t of a file holds the frame o_t and pose seen before command
a_t; collision/* at t means the robot is in contact (or stuck) at t: the back-up commands
follow it (negative linear velocity first), as in the release, and the reader cuts there.

Resumable: each file is written to a dot-temp name and renamed atomically; a rerun skips
chunks whose files all exist, re-simulates the others (deterministically) and writes only the
missing files, so a run killed at any moment and restarted yields the same files as one
uninterrupted run.
"""

from __future__ import annotations

import dataclasses
import datetime as dt
import io
import json
import os
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from recon_jax.sim import robot
from recon_jax.sim.scenes import SPLITS, WorldBatch, occupancy_grid

BASE_DATE = dt.datetime(2030, 1, 1)


@dataclasses.dataclass(frozen=True)
class WalkConfig:
    """Time-correlated random walk. theta: OU pull per command towards the target; sigma_*:
    OU noise per command; targets: linear ~ U(linear_range) * max_linear, angular ~
    U(-1, 1) * angular_frac * max_angular. spin_share: the share of targets that are a turn in
    place instead (linear 0, angular +-spin_frac * max_angular, held like any target): frames
    of one place under many headings, which a walk that always drives forward never records
    (RESULTS.md 1c: the model recognises a goal only facing about the photo's heading). 0, the
    default, draws exactly the walk of earlier collections."""

    switch_prob: float = 0.15
    theta: float = 0.35
    sigma_linear: float = 0.05
    sigma_angular: float = 0.15
    linear_range: tuple[float, float] = (0.3, 0.9)
    angular_frac: float = 0.7
    spin_share: float = 0.0
    spin_frac: float = 0.7


@struct.dataclass
class WalkState:
    """command [N,2] current (linear, angular); target [N,2] the held target."""

    command: jax.Array
    target: jax.Array


def walk_init(keys, max_linear: float, max_angular: float, cfg: WalkConfig = WalkConfig()):
    """keys [N]: one PRNG key per world (draws never depend on the batch size)."""
    t = _draw_target(keys, max_linear, max_angular, cfg)
    return WalkState(command=t, target=t)


def _draw_target(keys, max_linear, max_angular, cfg):
    lo, hi = cfg.linear_range

    def one(k):
        k1, k2 = jax.random.split(k)
        v = jax.random.uniform(k1, minval=lo, maxval=hi) * max_linear
        w = jax.random.uniform(k2, minval=-1.0, maxval=1.0) * cfg.angular_frac * max_angular
        if cfg.spin_share > 0:  # its own stream (fold_in), so k1 and k2 draw as before
            k3, k4 = jax.random.split(jax.random.fold_in(k, 3))
            spin = jax.random.bernoulli(k3, cfg.spin_share)
            side = jnp.where(jax.random.bernoulli(k4), 1.0, -1.0)
            v = jnp.where(spin, 0.0, v)
            w = jnp.where(spin, side * cfg.spin_frac * max_angular, w)
        return jnp.stack([v, w])

    return jax.vmap(one)(keys)


def walk_step(ws: WalkState, keys, max_linear, max_angular, cfg: WalkConfig = WalkConfig()):
    """(action [N,2], next WalkState): one OU step towards the (possibly re-drawn) target;
    keys [N] one PRNG key per world."""
    ks = jax.vmap(lambda k: jax.random.split(k, 3))(keys)
    switch = jax.vmap(lambda k: jax.random.bernoulli(k, cfg.switch_prob))(ks[:, 0])
    target = jnp.where(
        switch[:, None], _draw_target(ks[:, 1], max_linear, max_angular, cfg), ws.target
    )
    sigma = jnp.array([cfg.sigma_linear * max_linear, cfg.sigma_angular * max_angular])
    noise = jax.vmap(lambda k: jax.random.normal(k, (2,)))(ks[:, 2])
    cmd = ws.command + cfg.theta * (target - ws.command) + sigma * noise
    cmd = jnp.clip(cmd, jnp.array([0.0, -max_angular]), jnp.array([max_linear, max_angular]))
    return cmd, WalkState(command=cmd, target=target)


def restart_after_backup(ws: WalkState, ws_next: WalkState, backing) -> WalkState:
    """The walk restarts from rest after a back-up: while backing [N] the command is 0 and the
    target held, so the first walk step after it eases from 0 towards the target (before
    2026-12-24 the command was set to the target: the speed that had caused the collision)."""
    return WalkState(
        command=jnp.where(backing[:, None], 0.0, ws_next.command),
        target=jnp.where(backing[:, None], ws.target, ws_next.target),
    )


def rollout_fn(env, steps: int, walk_cfg: WalkConfig = WalkConfig(), bcfg=robot.BackupConfig()):
    """jit-able (state, key) -> (state, record) running the random walk with back-ups for
    `steps` commands. record: obs [T,N,H,W,3] (before each command), pose [T,N,3],
    velocity [T,N,2] (measured at t), action [T,N,2], physical/stuck [T,N] (at t)."""
    cfg = env.cfg

    def body(carry, t):
        state, obs, ws, bs, phys, stuck, keys = carry
        kt = jax.vmap(lambda k: jax.random.split(jax.random.fold_in(k, t)))(keys)
        k_walk, k_back = kt[:, 0], kt[:, 1]
        # a contact or stuck flag at t starts the back-up with the command of step t
        bs = robot.backup_trigger(bs, phys | stuck, k_back, bcfg)
        a_bk, active, bs_next = robot.backup_action(bs, bcfg)
        a_walk, ws_next = walk_step(ws, k_walk, cfg.max_linear, cfg.max_angular, walk_cfg)
        ws_next = restart_after_backup(ws, ws_next, active)
        action = env.clip_action(jnp.where(active[:, None], a_bk, a_walk))
        pose, vel = env.pose(state), _velocity(state)
        new_state, new_obs, info = env.step(state, action)
        rec = dict(obs=obs, pose=pose, velocity=vel, action=action, physical=phys, stuck=stuck)
        carry = (new_state, new_obs, ws_next, bs_next, info["collision"], info["stuck"], keys)
        return carry, rec

    def run(state, keys):
        """keys [N]: one PRNG key per world."""
        n = cfg.num_worlds
        ws = walk_init(
            jax.vmap(lambda k: jax.random.fold_in(k, 2**31 - 1))(keys),
            cfg.max_linear,
            cfg.max_angular,
            walk_cfg,
        )
        z = jnp.zeros(n, bool)
        init = (state, env.observe(state), ws, robot.backup_init(n), z, z, keys)
        carry, rec = jax.lax.scan(body, init, jnp.arange(steps))
        return carry[0], rec

    return run


def _velocity(state):
    q, qd = state.data.qpos, state.data.qvel
    c, s = jnp.cos(q[:, 2]), jnp.sin(q[:, 2])
    return jnp.stack([qd[:, 0] * c + qd[:, 1] * s, qd[:, 2]], -1)


def world_keys(worlds: WorldBatch, seed: int, chunk: int) -> jax.Array:
    """[N] PRNG keys, one per world, from (seed, world seed, chunk)."""
    base = jax.random.key(seed)
    ws = jnp.asarray(worlds.world_seed.astype(np.uint32))
    return jax.vmap(lambda s: jax.random.fold_in(jax.random.fold_in(base, s), chunk))(ws)


MAX_NAMED_WORLDS = 500 * 24


def session_name(worlds: WorldBatch, i: int, seed: int) -> str:
    """Timestamp of world i's session (unique per split, seed and world index below
    MAX_NAMED_WORLDS: one hour per world, 500 days per split, 1000 days per seed)."""
    if int(worlds.index[i]) >= MAX_NAMED_WORLDS:
        from recon_jax.errors import UserError

        raise UserError(
            f"world index {int(worlds.index[i])}: collections name at most {MAX_NAMED_WORLDS} "
            "worlds per split and seed (the next would reuse another world's session name)"
        )
    days = 1000 * seed + (500 if worlds.split == "heldout" else 0)
    t = BASE_DATE + dt.timedelta(days=days, hours=int(worlds.index[i]))
    return t.strftime("%Y-%m-%d-%H-%M-%S")


def file_name(worlds: WorldBatch, i: int, seed: int, chunk: int) -> str:
    return f"jackal_{session_name(worlds, i, seed)}_{chunk}_r00.hdf5"


def chunk_starts(worlds: WorldBatch, seed: int, chunk: int) -> np.ndarray:
    """[N,3] start poses of a chunk: the worlds' starts for chunk 0, else free poses (>= 1 m
    from obstacles) drawn from (seed, world index, chunk)."""
    if chunk == 0:
        return np.asarray(worlds.start, np.float32)
    from scipy import ndimage

    occ, origin, res = occupancy_grid(worlds, resolution_m=0.5)
    out = []
    for i in range(worlds.num_worlds):
        rng = np.random.default_rng([seed, int(worlds.world_seed[i]), chunk])
        clear = ndimage.distance_transform_edt(~occ[i]) * res
        m = int(4.0 / res)
        clear[:m], clear[-m:], clear[:, :m], clear[:, -m:] = 0, 0, 0, 0
        cand = np.argwhere(clear >= 1.0)
        r, c = cand[rng.integers(len(cand))]
        out.append(
            [origin[0] + (c + 0.5) * res, origin[1] + (r + 0.5) * res, rng.uniform(-np.pi, np.pi)]
        )
    return np.asarray(out, np.float32)


def write_file(path: Path, rec: dict, i: int, meta: dict, quality: int = 90) -> None:
    """Write world i of a chunk record atomically (dot-temp file + rename)."""
    import h5py
    from PIL import Image

    tmp = path.with_name(f".{path.name}.tmp")
    jpegs = []
    for frame in rec["obs"][:, i]:
        buf = io.BytesIO()
        Image.fromarray(frame, "RGB").save(buf, format="JPEG", quality=quality)
        jpegs.append(np.frombuffer(buf.getvalue(), np.uint8))
    phys, stuck = rec["physical"][:, i].astype(bool), rec["stuck"][:, i].astype(bool)
    pose = rec["pose"][:, i].astype(np.float32)
    t = len(jpegs)
    with h5py.File(tmp, "w", track_order=False) as f:
        img = f.create_dataset(
            "images/rgb_left", (t,), dtype=h5py.vlen_dtype(np.uint8), track_times=False
        )
        for k, j in enumerate(jpegs):
            img[k] = j
        cols = {
            "commands/linear_velocity": rec["action"][:, i, 0],
            "commands/angular_velocity": rec["action"][:, i, 1],
            "jackal/position": np.concatenate([pose[:, :2], np.zeros((t, 1), np.float32)], 1),
            "jackal/yaw": pose[:, 2],
            "jackal/linear_velocity": rec["velocity"][:, i, 0],
            "jackal/angular_velocity": rec["velocity"][:, i, 1],
            "collision/any": phys | stuck,
            "collision/physical": phys,
            "collision/stuck": stuck,
        }
        for k, v in cols.items():
            f.create_dataset(k, data=np.asarray(v), track_times=False)
        for k, v in meta.items():
            f.attrs[k] = v
    os.replace(tmp, path)


def _check_same_collection(path: Path, manifest: dict) -> dict:
    """Resuming into a folder collected with other settings would mix two datasets. Returns
    the sessions the old manifest lists ({} when there is none). An unreadable manifest beside
    data files is refused: nothing could tell whether they were collected with these settings
    (it was rewritten, and chunks of another image size appended to the old ones)."""
    if not path.exists():
        return {}
    try:
        old = json.loads(path.read_text())  # UnicodeDecodeError and JSONDecodeError: ValueError
        if not isinstance(old, dict):
            raise ValueError(f"a JSON {type(old).__name__}, not an object")
    except (OSError, ValueError) as e:
        data = sorted(path.parent.glob("jackal_*.hdf5"))
        if not data:
            return {}  # nothing collected yet: the manifest is rewritten below
        from recon_jax.errors import UserError

        raise UserError(
            f"{path}: unreadable ({type(e).__name__}: {e}); cannot check that the "
            f"{len(data)} data file(s) beside it were collected with these settings: restore "
            "it, use a new --out, or move it away to resume without the check"
        ) from None
    keys = [k for k in manifest if k != "sessions" and k in old]
    if "walk" in manifest and "walk" not in old:
        keys.append("walk")  # made before the walk was recorded: default walk
        old = dict(old, walk=dataclasses.asdict(WalkConfig()))
    if "lighting" in manifest and "lighting" not in old:  # made before lighting was recorded
        keys.append("lighting")
        old = dict(old, lighting="sunny")
    if "walk" in old:  # fields added since (spin_share, spin_frac) had their defaults
        old = dict(old, walk={**dataclasses.asdict(WalkConfig()), **old["walk"]})
    changed = [k for k in keys if json.loads(json.dumps(manifest[k])) != old[k]]
    # Sessions of both: the same world (file names depend on seed, split and world index only,
    # so another --family would fill the missing chunks from other worlds under the same names).
    mine, theirs = manifest.get("sessions", {}), old.get("sessions") or {}
    other = [s for s in mine if isinstance(mine[s], dict) and isinstance(theirs.get(s), dict)
             and any(theirs[s][k] != mine[s][k] for k in ("family", "world_seed")
                     if k in theirs[s] and k in mine[s])]  # fmt: skip
    if other:
        changed.append(f"worlds of {len(other)} sessions, e.g. {other[0]}: "
                       f"{theirs[other[0]]} != {mine[other[0]]}")  # fmt: skip
    if changed:
        from recon_jax.errors import UserError

        raise UserError(
            f"{path.parent}: already holds a collection with other settings "
            f"({', '.join(changed)}); use a new --out"
        )
    return dict(old.get("sessions") or {})


def _check_kept_files(names: list[list[Path]], worlds: WorldBatch, manifest: dict) -> None:
    """With no collection.json, the files a resumed run would keep (its own names, already
    there) are checked against these settings one by one from their own metadata: world,
    split, seed, rate and frame size (walk and lighting too where the file records them, since
    session 40). A mismatch is refused: the run would mix two datasets under one folder."""
    import h5py
    from PIL import Image

    from recon_jax.errors import UserError

    want_size = tuple(manifest["image_size"])
    for k, row in enumerate(names):
        for i, path in enumerate(row):
            if not path.exists():
                continue
            want = {
                "family": worlds.family[i],
                "split": worlds.split,
                "seed": manifest["seed"],
                "world_index": int(worlds.index[i]),
                "chunk": k,
                "control_hz": manifest["control_hz"],
                "walk": json.dumps(manifest["walk"], sort_keys=True),
                "lighting": manifest["lighting"],
            }
            try:
                with h5py.File(path, "r") as f:
                    got = {a: f.attrs[a] for a in want if a in f.attrs}
                    first = f["images/rgb_left"][0]
                size = Image.open(io.BytesIO(np.asarray(first, np.uint8).tobytes())).size
            except (OSError, KeyError, ValueError, IndexError) as e:  # PIL: OSError too
                raise UserError(
                    f"{path}: unreadable ({type(e).__name__}: {e}) and no collection.json "
                    "beside it to resume by; move it away or use a new --out"
                ) from None
            got = {a: v.item() if hasattr(v, "item") else v for a, v in got.items()}
            diff = [f"{a} {got[a]!r} != {want[a]!r}" for a in got if got[a] != want[a]]
            if size != want_size:
                diff.append(f"frames {size[0]}x{size[1]} != {want_size[0]}x{want_size[1]}")
            if diff:
                raise UserError(
                    f"{path}: collected with other settings ({', '.join(diff)}) and no "
                    "collection.json beside it; use a new --out"
                )


def collect(
    out_dir,
    worlds: WorldBatch,
    *,
    steps: int,
    chunk_steps: int = 200,
    seed: int = 0,
    image_size: tuple[int, int] = (160, 120),
    progress: bool = True,
    env_overrides: dict | None = None,
    walk: WalkConfig = WalkConfig(),
    lighting: str = "sunny",
    timings: dict | None = None,
) -> list[Path]:
    """Collect `steps` commands per world in chunks; returns the paths of all files (new and
    already present). Writes `collection.json` describing sessions and settings (walk included).

    The device simulates chunk k + 1 while the host encodes and writes chunk k's files (JAX
    dispatches the rollout asynchronously). timings, if given, receives where the wall time
    went, in seconds: build_s (env construction), compile_s (tracing and compiling the first
    rollout), simulate_s (waiting for the device's chunks), write_s (JPEG encoding and HDF5
    writes), chunks (how many ran). MuJoCo Warp may build its kernels in either of the first two.

    lighting: "sunny" (the worlds as generated), "varied" (each world its own mix of the light
    presets) or a condition name (sim/conditions.py collection_lighting). The random walk does
    not depend on it: the same seed under two lightings drives the same trajectories.
    """
    from recon_jax.sim.conditions import collection_lighting
    from recon_jax.sim.env import BatchedEnv, EnvConfig

    worlds = collection_lighting(worlds, lighting, seed)

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    for stale in out.glob(".jackal_*.tmp"):  # half-written files of a killed run
        stale.unlink()
    n = worlds.num_worlds
    cfg = EnvConfig(
        num_worlds=n, image_width=image_size[0], image_height=image_size[1], **(env_overrides or {})
    )
    n_chunks = -(-steps // chunk_steps)
    names = [[out / file_name(worlds, i, seed, k) for i in range(n)] for k in range(n_chunks)]
    manifest = {
        "seed": seed,
        "split": worlds.split,
        "size_m": worlds.size_m,
        "steps": steps,
        "chunk_steps": chunk_steps,
        "image_size": list(image_size),
        "control_hz": cfg.control_hz,
        "walk": dataclasses.asdict(walk),
        "lighting": lighting,
        "sessions": {
            session_name(worlds, i, seed): {
                "family": worlds.family[i],
                "world_index": int(worlds.index[i]),
                "world_seed": int(worlds.world_seed[i]),
            }
            for i in range(n)
        },
    }
    old_sessions = _check_same_collection(out / "collection.json", manifest)
    if not (out / "collection.json").exists():
        _check_kept_files(names, worlds, manifest)
    # a smaller rerun keeps the sessions of the files already there in the manifest
    manifest["sessions"] = {**old_sessions, **manifest["sessions"]}
    (out / ".collection.json.tmp").write_text(json.dumps(manifest, indent=1))
    os.replace(out / ".collection.json.tmp", out / "collection.json")
    todo = [k for k in range(n_chunks) if not all(p.exists() for p in names[k])]
    spent = {"build_s": 0.0, "compile_s": 0.0, "simulate_s": 0.0, "write_s": 0.0, "chunks": 0}
    if todo:
        t = time.perf_counter()
        env = BatchedEnv(cfg, worlds)
        run = jax.jit(rollout_fn(env, chunk_steps, walk))
        reset = jax.jit(env.reset)
        spent["build_s"] = time.perf_counter() - t

        def launch(k):  # returns at once: the device runs the chunk while the host goes on
            state = reset(jax.random.key(0), jnp.asarray(chunk_starts(worlds, seed, k)))
            return run(state, world_keys(worlds, seed, k))[1]

        bar = _progress(len(todo) * n, progress, "collect")
        t = time.perf_counter()
        in_flight = launch(todo[0])
        spent["compile_s"] = time.perf_counter() - t
        with ThreadPoolExecutor(max(1, min(16, os.cpu_count() or 1))) as pool:
            for j, k in enumerate(todo):
                t = time.perf_counter()
                rec = jax.device_get(in_flight)
                spent["simulate_s"] += time.perf_counter() - t
                # drop the device copy first, so at most one chunk's output is on the device
                in_flight = None
                if j + 1 < len(todo):
                    in_flight = launch(todo[j + 1])
                length = min(chunk_steps, steps - k * chunk_steps)
                rec = {a: b[:length] for a, b in rec.items()}

                def write(i, k=k, rec=rec):
                    if not names[k][i].exists():
                        meta = {
                            "family": worlds.family[i],
                            "split": worlds.split,
                            "seed": seed,
                            "world_index": int(worlds.index[i]),
                            "chunk": k,
                            "control_hz": cfg.control_hz,
                            "simulated": True,
                            # what a folder without its collection.json is checked against
                            "walk": json.dumps(manifest["walk"], sort_keys=True),
                            "lighting": lighting,
                        }
                        write_file(names[k][i], rec, i, meta)

                # Threads: Pillow's JPEG encoder releases the GIL (the bulk of the host time; h5py
                # serialises its own calls), and each file is a function of (rec, i) alone, so the
                # files are the same in any order.
                t = time.perf_counter()
                for _ in pool.map(write, range(n)):
                    bar.update(1)
                spent["write_s"] += time.perf_counter() - t
                spent["chunks"] += 1
        bar.close()
    if timings is not None:
        timings.update(spent)
    return [p for row in names for p in row]


class _NoBar:
    def update(self, n):
        pass

    def close(self):
        pass


def _progress(total, enabled, desc):
    if not enabled:
        return _NoBar()
    from tqdm import tqdm

    return tqdm(total=total, desc=desc, unit="file")


__all__ = ["SPLITS", "WalkConfig", "collect", "rollout_fn", "walk_init", "walk_step"]
