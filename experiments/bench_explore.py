"""Exploration throughput (env steps/s) and where a cycle of Alg. 1 spends its time.

    python experiments/bench_explore.py --worlds 256,1024,4096 --image-size 64x48,160x120
    python experiments/bench_explore.py --worlds 4 --image-size 64x48 --width 0.25   # CPU, ~2 min

For each (worlds N, image size) it builds N training worlds, the batched MJX-Warp env at that
resolution and a model (random init, or --checkpoint), runs one exploration cycle to fill the
state, then times, each as its own jitted function on the same state (mean of --repeats calls
after a warm-up, block_until_ready):
  step      physics + camera: env.step of all N worlds (one control step)
  policy    decoder: MobileNet features of o_t + head -> clipped (v, w), N worlds (per step)
  goal      encoder o_t -> o_g + distance head, N pairs (the per-step stop test)
  assoc     the per-cycle graph work: encoder o_t -> every used node slot (N x M pairs at
            most), node features and o_H <-> every used node (2 x N x M pairs at most):
            AssociateToVertex / ExpandGraph, in chunks of the first --association-chunk slots;
            with --encoder-fusion late the nodes' features are cached (explore.cycle does the
            same), so only o_t's own MobileNet passes and the dense heads over the pairs run
  finetune  one fine-tuning step (Adam on Eq. 2, --finetune-batch samples from the buffer)
  cycle     the full jitted cycle (H steps + association + graph update), no fine-tuning
Derived: steps/s = N * H / cycle; "sum" = H * (step + policy + goal) + assoc, to compare
with the measured cycle; "steps/s ft" adds --finetune-steps fine-tuning steps per cycle
(the paper's gamma = 10 epochs grows to the ExploreConfig cap of 100 steps per cycle).
Association skips chunks of slots that no world uses yet (am.node_pairs_chunked), so its cost
grows with the graph; a second table times it for each --association-chunk value (0 = all M
slots in one call, the pre-chunking behaviour) at three fills of the same state: early (the 2
nodes after one cycle), half and full (the valid mask set to M / 2 and M slots: timing only,
the encoder's cost does not depend on the images). Memory grows as N x M x frame (graph) and
N x S x (H + 1) x frame (buffer).

    python experiments/bench_explore.py --worlds 4 --image-size 64x48 --width 0.25 \
        --capacity 32 --association-chunk 0,8 --repeats 2          # chunked vs one call, CPU

With --cycle-only only the full cycle (first-cycle fill, half fill and, with "full" in
--fills, every slot), the compile time and
the memory are measured: one compile per configuration instead of seven, for short GPU calls.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))


def _timed(fn, *args, repeats):
    """(compile + first call seconds, mean seconds per call afterwards)."""
    import jax

    t0 = time.perf_counter()
    out = jax.block_until_ready(fn(*args))
    first = time.perf_counter() - t0
    t0 = time.perf_counter()
    for _ in range(repeats):
        out = fn(*args)
    jax.block_until_ready(out)
    return first, (time.perf_counter() - t0) / max(1, repeats)


def _timed_chain(cycle, agent, p, state, *, repeats):
    """(last state, mean seconds per call) of a donating cycle, each call fed the state the one
    before returned (one untimed call first)."""
    import jax

    state, _ = jax.block_until_ready(cycle(agent, p, state))
    t0 = time.perf_counter()
    for _ in range(repeats):
        state, out = cycle(agent, p, state)
    jax.block_until_ready((state, out))
    return state, (time.perf_counter() - t0) / max(1, repeats)


def _memory(compiled, state, n):
    """Bytes of the exploration state (graph, buffer, sim) and of the cycle's XLA temporaries,
    in total and per world: what sets the largest world count per GPU."""
    import jax

    state_bytes = sum(getattr(x, "nbytes", 0) for x in jax.tree.leaves(state))
    out = {"state_bytes": int(state_bytes)}
    try:
        m = compiled.memory_analysis()
        out["cycle_temp_bytes"] = int(m.temp_size_in_bytes)
        out["cycle_argument_bytes"] = int(m.argument_size_in_bytes)
        out["cycle_output_bytes"] = int(m.output_size_in_bytes)
        # Outputs written over donated arguments: the state is not held twice.
        out["cycle_alias_bytes"] = int(m.alias_size_in_bytes)
    except Exception:  # not every backend reports buffer sizes
        return out
    out["bytes_per_world"] = (state_bytes + out["cycle_temp_bytes"]) / n
    return out


def _device_memory():
    """The allocator's peak and limit so far (GPU; {} where the backend keeps no stats). The
    peak covers every size measured before in this process, so sizes run in ascending order
    give each one's own peak."""
    import jax

    stats = jax.local_devices()[0].memory_stats() or {}
    keys = {"peak_bytes_in_use": "device_peak_bytes", "bytes_limit": "device_limit_bytes"}
    return {new: int(stats[k]) for k, new in keys.items() if k in stats}


def measure(n, size, args, fusion="early"):
    import jax
    import jax.numpy as jnp
    import optax
    from flax import nnx

    from recon_jax import agent_model as am
    from recon_jax import episodes
    from recon_jax import explore as E
    from recon_jax import explore_run as ER
    from recon_jax.config import ModelConfig
    from recon_jax.models.goal_model import LatentGoalModel

    if args.checkpoint:
        from recon_jax.checkpoint import load_model

        model, mcfg = load_model(args.checkpoint)
        if (mcfg.image_width, mcfg.image_height) != size:
            return None  # the checkpoint fixes the resolution
    else:
        mcfg = ModelConfig(
            image_width=size[0], image_height=size[1], width=args.width, encoder_fusion=fusion
        )
        model = LatentGoalModel(mcfg, rngs=nnx.Rngs(0))
    agent = am.split_model(model)
    ep = episodes.build_episodes(episodes.EpisodeSpec(n, split="train", seed=0), size)
    env = ep.env
    cfg = ep.explore_config(
        capacity=args.capacity, horizon_s=args.horizon_s, buffer_segments=args.buffer_segments,
        finetune_batch=args.finetune_batch, finetune_chunk=1, association_chunk=args.chunks[0],
        association_dtype=args.association_dtype,
        reuse_association=not args.no_reuse_association,
        association_shortlist=args.association_shortlist,
        association_recent=args.association_recent,
        association_descriptor=args.association_descriptor,
        **({} if args.association_max_pixels is None
           else {"association_max_pixels": args.association_max_pixels}),
    )  # fmt: skip
    p = cfg.params()
    key = jax.random.key(0)
    env_state, obs, goal = ER.start_episode(env, key, ep.starts, ep.goals)
    s = E.init_state(cfg, env_state, obs, goal, jnp.asarray(ep.starts), key)
    s = E.with_node_features(cfg, agent, s)  # late fusion: the nodes' features cached
    s = jax.tree.map(jnp.copy, s)  # no buffer twice in a donated state (as run_exploration)
    t0 = time.perf_counter()
    # Compiled ahead of time so XLA's buffer sizes come from the executable that is timed; the
    # state donated as in ER.run_exploration (each call deletes the state it is given).
    cycle = ER.donating_cycle(env, cfg).lower(agent, p, s).compile()
    s, _ = jax.block_until_ready(cycle(agent, p, s))  # one node more, a segment in the buffer
    t_first_cycle = time.perf_counter() - t0
    r = args.repeats
    res = {"worlds": n, "size": f"{size[0]}x{size[1]}", "capacity": cfg.capacity,
           "association_max_pixels": cfg.association_max_pixels,
           "association_dtype": cfg.association_dtype,
           "reuse_association": cfg.reuse_association,
           "association_shortlist": cfg.association_shortlist,
           "association_recent": cfg.association_recent,
           "association_descriptor": cfg.association_descriptor,
           "encoder_fusion": mcfg.encoder_fusion, "horizon": cfg.horizon,
           "compile_cycle_s": t_first_cycle,
           "association_chunk_used": am.effective_chunk(
               n, cfg.capacity, cfg.association_chunk, 2, (size[1], size[0]),
               cfg.association_max_pixels)}  # fmt: skip
    res.update(_memory(cycle, s, n))
    m_slots = cfg.capacity
    half_fill = jnp.arange(m_slots) < m_slots // 2
    h = cfg.horizon

    def time_cycles():  # the compiled cycle at the first cycle's fill, half and all the slots
        # Chained, since each call donates its state: the graph gains a node per call (2 to
        # 2 + r of 64 slots here, 32 to 32 + r below). Last, as s is used up.
        st, res["cycle"] = _timed_chain(cycle, agent, p, s, repeats=r)
        # Association, the part that grows with the map, at a mid-run size instead of the 2
        # nodes of the first cycle, and at a full graph (its inserts overflow, which costs
        # nothing measurable: the encoder passes are the same). A shortlist's descriptors of
        # the slots marked valid here are not recomputed, so which K slots it scores is
        # arbitrary; its cost (K pairs a direction) is not.
        valid = jnp.broadcast_to(half_fill, (n, m_slots))
        st, res["cycle_half"] = _timed_chain(
            cycle, agent, p, st.replace(graph=st.graph.replace(valid=valid)), repeats=r
        )
        res["steps_per_s"] = n * h / res["cycle"]
        res["steps_per_s_half"] = n * h / res["cycle_half"]
        if "full" in args.fills:
            full = jnp.ones((n, m_slots), bool)
            res["cycle_full"] = _timed_chain(
                cycle, agent, p, st.replace(graph=st.graph.replace(valid=full)), repeats=r
            )[1]
            res["steps_per_s_full"] = n * h / res["cycle_full"]

    if args.cycle_only:  # no per-part compiles: the throughput and memory of a short GPU call
        time_cycles()
        res.update(_device_memory())
        return res

    step = jax.jit(env.step)
    res["step"] = _timed(step, s.env, jnp.full((n, 2), 0.5), repeats=r)[1]

    def policy(a, obs, z):
        m = a.acting()
        return am.policy_action(m, z, m.obs_features(obs), p.max_linear, p.max_angular)

    z = jnp.zeros((n, mcfg.latent_dim))
    res["policy"] = _timed(jax.jit(policy), agent, s.obs, z, repeats=r)[1]

    def goal_check(a, obs, goal, feats):
        return am.encode_distance(a.acting(), obs, goal, feats)

    feats = jax.jit(lambda a, o: a.acting().obs_features(o))(agent, s.obs)
    res["goal"] = _timed(jax.jit(goal_check), agent, s.obs, s.goal, feats, repeats=r)[1]

    def assoc(a, s, chunk):  # the association / expansion work of explore.cycle, no env
        m = a.acting()
        cfg_c = dataclasses.replace(cfg, association_chunk=chunk)
        nodes = E.node_scorer(cfg_c, m, s)  # as explore.cycle: cached for late fusion
        end = nodes(s.obs, m.obs_features(s.obs), ("to", "from"))
        if cfg.reuse_association:  # the cycle's start distances are the last cycle's end's
            return end
        return nodes(s.obs, m.obs_features(s.obs), ("to",)), end

    fills = {"early": s.graph.valid, "half": half_fill, "full": jnp.ones(m_slots, bool)}
    fills = {k: v for k, v in fills.items() if k in args.fills}
    res["assoc_by_chunk"] = {}
    for c in args.chunks:
        fn = jax.jit(lambda a, s, c=c: assoc(a, s, c))
        for fill, valid in fills.items():
            sf = s.replace(graph=s.graph.replace(valid=jnp.broadcast_to(valid, (n, m_slots))))
            res["assoc_by_chunk"][c, fill] = _timed(fn, agent, sf, repeats=r)[1]
    res["assoc"] = res["assoc_by_chunk"][args.chunks[0], "early"]
    if args.assoc_only:
        return res

    opt = optax.adam(cfg.learning_rate)
    ft = am.make_finetune(opt, batch_size=cfg.finetune_batch, chunk=1)
    res["finetune"] = _timed(
        ft, agent, opt.init(agent.params), s.buffer, key, jnp.float32(1.0), repeats=r
    )[1]
    time_cycles()
    res["sum"] = h * (res["step"] + res["policy"] + res["goal"]) + res["assoc"]
    res["steps_per_s_ft"] = n * h / (res["cycle"] + args.finetune_steps * res["finetune"])
    return res


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--worlds", default="256,1024,4096", help="comma-separated world counts")
    ap.add_argument("--image-size", default="64x48,160x120", help="comma-separated WxH")
    ap.add_argument("--width", type=float, default=1.0, help="MobileNet width (random model)")
    ap.add_argument("--checkpoint", default=None, help="use this model instead (fixes WxH)")
    ap.add_argument("--capacity", type=int, default=64, help="graph slots M per world")
    ap.add_argument("--buffer-segments", type=int, default=8, help="segments S per world")
    ap.add_argument("--horizon-s", type=float, default=5.0)
    ap.add_argument("--finetune-batch", type=int, default=64)
    ap.add_argument("--finetune-steps", type=int, default=10, help="per cycle, for steps/s ft")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument(
        "--association-chunk", default="16", help="comma-separated slot chunk sizes C to time "
        "association with (0 = all slots in one call); the first one is used by the cycle",
    )  # fmt: skip
    ap.add_argument(
        "--association-dtype", default="float32", choices=("float32", "bfloat16"),
        help="compute dtype of association and graph expansion (ExploreConfig)",
    )  # fmt: skip
    ap.add_argument(
        "--association-max-pixels", type=int, default=None,
        help="pixels of image pairs one association call may encode (default: ExploreConfig's; "
        "the chunk C shrinks to fit)",
    )  # fmt: skip
    ap.add_argument(
        "--no-reuse-association", action="store_true",
        help="encode o_t against every node each cycle instead of carrying the last cycle's o_H "
        "pass (ExploreConfig.reuse_association)",
    )  # fmt: skip
    ap.add_argument(
        "--association-shortlist", type=int, default=0,
        help="score o_t / o_H against this many nodes only (ExploreConfig; 0 = every node)",
    )  # fmt: skip
    ap.add_argument(
        "--association-recent", type=int, default=0,
        help="of which the nodes added last (ExploreConfig.association_recent)",
    )  # fmt: skip
    ap.add_argument(
        "--association-descriptor", default="pixels", choices=("pixels", "decoder"),
        help="what the shortlist compares (ExploreConfig.association_descriptor)",
    )  # fmt: skip
    ap.add_argument("--assoc-only", action="store_true", help="time the association only")
    ap.add_argument(
        "--cycle-only", action="store_true",
        help="time the full cycle (and memory) only, skipping the per-part compiles",
    )  # fmt: skip
    ap.add_argument(
        "--fills", default="early,half,full", help="graph fills to time association at "
        "(early, half, full); fewer compile faster",
    )  # fmt: skip
    ap.add_argument(
        "--encoder-fusion", default="early", help="comma-separated ModelConfig.encoder_fusion "
        "values of the random model (early = the paper's stacked frames, late = Siamese)",
    )  # fmt: skip
    ap.add_argument("--out", help="write the rows as JSON here (after every configuration)")
    args = ap.parse_args()
    args.chunks = [int(t) for t in args.association_chunk.split(",")]
    args.fills = args.fills.split(",")

    import jax

    from recon_jax.config import parse_image_size

    d = jax.devices()[0]
    print(f"device: {jax.default_backend()} ({d.device_kind}), jax {jax.__version__}")
    sizes = [parse_image_size(t) for t in args.image_size.split(",")]
    counts = [int(t) for t in args.worlds.split(",")]
    cols = ("step", "policy", "goal", "assoc", "finetune", "cycle", "sum")
    print(
        f"capacity M = {args.capacity}, H = {args.horizon_s} s; times in ms (step / policy / "
        "goal per control step, assoc / cycle / sum per cycle, finetune per Adam step)"
    )
    print(f"{'worlds':>6} {'size':>8}" + "".join(f"{c:>9}" for c in cols)
          + f"{'steps/s':>10}{'half':>8}{'full':>8}{'steps/s ft':>11}")  # fmt: skip
    rows = []
    fusions = args.encoder_fusion.split(",")
    if args.checkpoint:
        fusions = fusions[:1]  # the checkpoint fixes it
    for size, n, fusion in ((sz, c, f) for sz in sizes for c in counts for f in fusions):
        try:
            r = measure(n, size, args, fusion)
        except Exception as e:  # out of GPU memory: recorded, the next size still runs
            if "RESOURCE_EXHAUSTED" not in str(e) and "out of memory" not in str(e).lower():
                raise
            print(f"{n:>6} {size[0]}x{size[1]}: out of memory ({str(e).splitlines()[0][:160]})")
            rows.append({"worlds": n, "size": f"{size[0]}x{size[1]}", "error": "out of memory"})
            if args.out:
                _write_rows(args.out, d, rows)
            continue
        if r is None:
            continue
        rows.append(r)
        if args.out:
            _write_rows(args.out, d, rows)
        if args.assoc_only:
            continue
        times = "".join(f"{1e3 * r.get(c, float('nan')):>9.1f}" for c in cols)
        print(
            f"{n:>6} {r['size']:>8}{times}{r['steps_per_s']:>10.0f}"
            f"{r['steps_per_s_half']:>8.0f}{r.get('steps_per_s_full', float('nan')):>8.0f}"
            f"{r.get('steps_per_s_ft', float('nan')):>11.0f}   "
            f"(cycle compile {r['compile_cycle_s']:.0f} s, "
            f"chunk C = {r['association_chunk_used']}, {r['association_dtype']}, "
            f"{r['encoder_fusion']} fusion, "
            f"reuse {'on' if r['reuse_association'] else 'off'}, "
            f"shortlist {r['association_shortlist'] or 'off'}, "
            f"{r.get('bytes_per_world', float('nan')) / 2**20:.1f} MiB/world"
            + (
                f", device peak {r['device_peak_bytes'] / 2**30:.1f} GiB"
                if "device_peak_bytes" in r
                else ""
            )
            + ")",
            flush=True,
        )
    print_association(rows, args)
    return 0


def _write_rows(path, device, rows) -> None:
    import json

    import jax

    def plain(r):  # (chunk, fill) keys -> "C=16 early"
        t = r.get("assoc_by_chunk", {})
        return dict(r, assoc_by_chunk={f"C={c} {f}": v for (c, f), v in t.items()})

    doc = {"device": device.device_kind, "jax": jax.__version__, "rows": [plain(r) for r in rows]}
    Path(path).write_text(json.dumps(doc, indent=1))


def print_association(rows, args) -> None:
    """Association ms per cycle for each chunk size and fill, with the ratio to C = 0 (the
    first chunk size when 0 was not timed)."""
    fills = args.fills
    ref = 0 if 0 in args.chunks else args.chunks[0]
    print(f"\nassociation per cycle (ms), chunk C (0 = one call over all M = {args.capacity}) "
          f"by fill; ratio = time / time at C = {ref}")  # fmt: skip
    print(f"{'worlds':>6} {'size':>8} {'fusion':>7} {'C':>4}" + "".join(f"{f:>9}" for f in fills)
          + "".join(f"{'x ' + f:>10}" for f in fills))  # fmt: skip
    for r in rows:
        if "error" in r or "assoc_by_chunk" not in r:
            continue
        t = r["assoc_by_chunk"]
        for c in args.chunks:
            ms = "".join(f"{1e3 * t[c, f]:>9.1f}" for f in fills)
            ratio = "".join(f"{t[c, f] / t[ref, f]:>10.2f}" for f in fills)
            fusion = r["encoder_fusion"]
            print(f"{r['worlds']:>6} {r['size']:>8} {fusion:>7} {c:>4}{ms}{ratio}", flush=True)


if __name__ == "__main__":
    sys.exit(main())
