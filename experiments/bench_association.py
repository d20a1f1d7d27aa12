"""Association cost per exploration cycle, early against late encoder fusion (JAX only, no sim).

    python experiments/bench_association.py --worlds 1024 --image-size 64x48,160x120
    python experiments/bench_association.py --worlds 4 --width 0.25 --capacity 32   # CPU, ~1 min

Times the graph work of one cycle of Alg. 1 (explore.cycle) on random images and a random
paper-size model (width 1.0 unless --width), for N worlds with M graph slots of which
--fill are used: o_t -> every used node ("to"), then o_H <-> every used node ("to" and
"from"), as AssociateToVertex and ExpandGraph need. Three ways, each its own jitted call
(mean of --repeats after a warm-up, block_until_ready), each chunk capped at
--association-max-pixels per encoder call as explore.cycle caps it (am.effective_chunk; before
2026-12-14 this script applied no cap, so its C was --association-chunk at every size):
  early        the paper's encoder on stacked pairs, in chunks of --association-chunk slots
               that skip unused ones (am.node_pairs_chunked, the default path)
  late         a late-fusion (Siamese) model on the same path (frame features per pair call)
  late cached  the late model with the nodes' features cached (am.node_pairs_cached, what
               explore.cycle runs for such a model): only o_t's and o_H's own MobileNet
               passes and the dense heads over N x M pairs
plus, for the cache, the cost of refilling it for every used node (after a fine-tuning
round; am.node_features). Needs no MuJoCo: it runs on the project's device image as it is.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import common  # noqa: F401  (puts the repo on sys.path)
from common import device_line, entry


def _timed(fn, *args, repeats):
    import jax

    jax.block_until_ready(fn(*args))  # compile + first call
    t0 = time.perf_counter()
    for _ in range(repeats):
        out = fn(*args)
    jax.block_until_ready(out)
    return (time.perf_counter() - t0) / max(1, repeats)


def measure(n, size, args) -> dict:
    import jax
    import jax.numpy as jnp
    from flax import nnx

    from recon_jax import agent_model as am
    from recon_jax.config import ModelConfig
    from recon_jax.models.goal_model import LatentGoalModel

    w, h = size
    m_slots = args.capacity
    used = max(1, round(args.fill * m_slots))
    key = jax.random.key(0)
    k1, k2 = jax.random.split(key)
    obs = jax.random.randint(k1, (n, h, w, 3), 0, 256).astype(jnp.uint8)
    node_obs = jax.random.randint(k2, (n, m_slots, h, w, 3), 0, 256).astype(jnp.uint8)
    valid = jnp.broadcast_to(jnp.arange(m_slots) < used, (n, m_slots))
    dtype = jnp.bfloat16 if args.dtype == "bfloat16" else jnp.float32
    chunk = lambda dirs: am.effective_chunk(
        n, m_slots, args.association_chunk, dirs, (h, w), args.association_max_pixels
    )  # the slots per encoder call explore.cycle uses, for 1 and 2 directions
    row = {"worlds": n, "size": f"{w}x{h}", "capacity": m_slots, "used_slots": used,
           "width": args.width, "dtype": args.dtype, "chunk_to": chunk(1),
           "chunk_to_from": chunk(2), "max_pixels": args.association_max_pixels}  # fmt: skip
    for fusion in ("early", "late"):
        cfg = ModelConfig(image_width=w, image_height=h, width=args.width, encoder_fusion=fusion)
        model = LatentGoalModel(cfg, rngs=nnx.Rngs(0), dtype=dtype)
        model.eval()
        graphdef, state = nnx.split(model)

        def pairs(state, obs, node_obs, valid, graphdef=graphdef):
            m = nnx.merge(graphdef, state)
            chunked = lambda o, dirs: am.node_pairs_chunked(
                m, o, m.obs_features(o), node_obs, valid, args.association_chunk, dirs,
                args.association_max_pixels,
            )  # fmt: skip
            # one cycle's association as explore.cycle does it: with reuse_association (the
            # default) only the endpoint's "to" and "from" pass, the start's being carried
            end = chunked(obs, ("to", "from"))
            return end if args.reuse_association else (chunked(obs, ("to",)), end)

        row[fusion] = _timed(jax.jit(pairs), state, obs, node_obs, valid, repeats=args.repeats)
        if fusion != "late":
            continue

        def fill(state, node_obs, valid, graphdef=graphdef):
            m = nnx.merge(graphdef, state)
            return am.node_features(
                m, node_obs, valid, args.association_chunk, args.association_max_pixels
            )

        nf = jax.jit(fill)(state, node_obs, valid)
        row["late_refill"] = _timed(jax.jit(fill), state, node_obs, valid, repeats=args.repeats)

        def cached(state, obs, nf, graphdef=graphdef):
            m = nnx.merge(graphdef, state)
            one = lambda o, dirs: am.node_pairs_cached(
                m, m.frame_features(o), m.obs_features(o), nf, dirs
            )
            return one(obs, ("to",)), one(obs, ("to", "from"))

        row["late_cached"] = _timed(jax.jit(cached), state, obs, nf, repeats=args.repeats)
    row["early_over_late_cached"] = row["early"] / row["late_cached"]
    return row


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--worlds", default="1024", help="comma-separated world counts")
    p.add_argument("--image-size", default="64x48", help="comma-separated WxH")
    p.add_argument("--width", type=float, default=1.0, help="MobileNet width")
    p.add_argument("--capacity", type=int, default=64, help="graph slots M per world")
    p.add_argument("--fill", type=float, default=0.5, help="share of the M slots in use")
    p.add_argument("--association-chunk", type=int, default=16)
    p.add_argument(
        "--association-max-pixels",
        type=int,
        default=None,
        help="cap on the image pairs' pixels per encoder call, as explore.cycle applies it "
        "(default ExploreConfig.association_max_pixels; 0 = no cap)",
    )
    p.add_argument("--dtype", default="float32", choices=("float32", "bfloat16"))
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument(
        "--no-reuse-association", dest="reuse_association", action="store_false",
        help="time the start's 'to' pass too (ExploreConfig.reuse_association False; runs before "
        "2026-12-24 timed it always)",
    )  # fmt: skip
    p.add_argument("--out", help="write the rows as JSON here (after every size)")
    args = p.parse_args()

    from recon_jax.config import parse_image_size
    from recon_jax.explore_config import ExploreConfig

    if args.association_max_pixels is None:
        args.association_max_pixels = ExploreConfig.association_max_pixels

    print(f"device: {device_line()}", flush=True)
    print(
        f"capacity M = {args.capacity}, fill {args.fill:g}, chunk {args.association_chunk}, "
        f"width {args.width:g}, {args.dtype}; ms per cycle (o_t -> nodes, o_H <-> nodes)"
    )
    print(f"{'worlds':>6} {'size':>8} {'early':>9} {'late':>9} {'cached':>9} {'refill':>9} "
          f"{'early/cached':>13}")  # fmt: skip
    rows = []
    for size in (parse_image_size(t) for t in args.image_size.split(",")):
        for n in (int(t) for t in args.worlds.split(",")):
            r = measure(n, size, args)
            rows.append(r)
            ms = " ".join(f"{1e3 * r[k]:>9.1f}" for k in ("early", "late", "late_cached",
                                                          "late_refill"))  # fmt: skip
            chunks = f"(C = {r['chunk_to']} / {r['chunk_to_from']} slots per call)"
            print(f"{n:>6} {r['size']:>8} {ms} {r['early_over_late_cached']:>13.1f}   {chunks}",
                  flush=True)  # fmt: skip
            if args.out:
                Path(args.out).write_text(json.dumps({"device": device_line(), "rows": rows}))
    return 0


if __name__ == "__main__":
    entry(main)
