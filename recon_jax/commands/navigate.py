"""`recon navigate`: reach a world's goal again with a saved graph (Alg. 2 only).

World flags left out are taken from the episode.json written next to the graph by
`recon explore` (so `--graph OUT/world_3/graph.npz --world 3` is enough); a graph from another
world, or made with a model of another image size, is refused. The navigation settings of that
exploration (H, delta1, nav_edges, goal_servo, final_spin, the stop test's thresholds, ...) come
from its OUT/config.json, so navigating again runs Alg. 2 as `recon explore` did; --horizon-s
overrides H. Without a config.json the defaults apply.
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path


def add_parser(subparsers) -> None:
    from recon_jax.commands.explore import add_world_args

    p = subparsers.add_parser(
        "navigate",
        help="navigate to a world's goal with a graph saved by `recon explore`",
        description="Alg. 2: AssociateToVertex, shortest path over predicted distances, "
        "subgoal navigation node by node, from the world's start to its goal image.",
    )
    p.add_argument("--checkpoint", required=True, help="model checkpoint (workdir or step dir)")
    p.add_argument("--graph", required=True, help="graph.npz written by `recon explore`")
    p.add_argument("--world", type=int, required=True, help="world index in its batch")
    add_world_args(p, split_default=None)
    p.add_argument("--nav-max-minutes", type=float, default=5.0, help="navigation time limit")
    p.add_argument("--frames", type=int, default=8, help="frames in camera_strip.png")
    p.add_argument("--out", required=True, help="output directory")
    p.set_defaults(func=run)


def _saved_episode(graph_path: Path):
    from recon_jax.errors import UserError

    f = graph_path.parent / "episode.json"
    if not f.is_file():
        return None
    try:
        return json.loads(f.read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise UserError(f"{f}: unreadable episode record ({e})") from None


# Settings a navigation run takes from its own flags, the graph or the env, not the exploration.
NOT_FROM_EXPLORATION = (
    "capacity", "time_limit_s", "nav_time_limit_s", "finetune", "horizon_s",
    "control_hz", "max_linear", "max_angular",
)  # fmt: skip


def saved_exploration(graph_path: Path) -> dict:
    """The ExploreConfig fields of the `recon explore` run that wrote graph_path (the "explore"
    object of its OUT/config.json) that this version knows; {} without a config.json."""
    import dataclasses

    from recon_jax.errors import UserError
    from recon_jax.explore_config import ExploreConfig

    f = graph_path.parent.parent / "config.json"
    if not f.is_file():
        return {}
    try:
        saved = json.loads(f.read_text()).get("explore", {})
    except (OSError, json.JSONDecodeError, AttributeError) as e:
        raise UserError(f"{f}: unreadable exploration config ({e})") from None
    fields = {x.name: x for x in dataclasses.fields(ExploreConfig)}
    # config.json is strict JSON (jsonsafe): an infinite float setting was written as null
    off = {k for k, x in fields.items() if isinstance(x.default, float)}
    return {k: (math.inf if v is None and k in off else v) for k, v in saved.items() if k in fields}


def load_world_graph(path: Path, image_shape):
    """One world's GraphState from `path`, checked against the model's image shape."""
    from recon_jax import graph as G
    from recon_jax.errors import UserError

    g = G.load_graph(path)
    if g.valid.ndim == 2 and g.valid.shape[0] == 1:
        g = type(g)(**{f: getattr(g, f)[0] for f in G._FIELDS})
    if g.valid.ndim != 1:
        raise UserError(f"{path}: holds {g.valid.shape[0]} graphs; pass one world's graph.npz")
    got = tuple(g.node_obs.shape[1:])
    if got != tuple(image_shape):
        raise UserError(
            f"{path}: graph images are {got[1]}x{got[0]} but the checkpoint's model expects "
            f"{image_shape[1]}x{image_shape[0]}"
        )
    if int(g.num_nodes) < 1:
        raise UserError(f"{path}: the graph has no nodes")
    return g


def run(args: argparse.Namespace) -> int:
    import dataclasses

    from recon_jax import explore as E
    from recon_jax.commands.explore import (
        check_common,
        console,
        load_agent,
        prepare_out,
        print_table,
        refuse_late_fusion_shortlist,
        world_spec,
    )
    from recon_jax.errors import UserError

    horizon = check_common(args)
    if args.world < 0:
        raise UserError(f"--world: must be >= 0, got {args.world}")
    prepare_out(args.out)
    graph_path = Path(args.graph)
    saved = _saved_episode(graph_path)
    if saved is not None and int(saved.get("world", args.world)) != args.world:
        raise UserError(
            f"{graph_path}: graph was made in world {saved['world']}, not --world {args.world}"
        )
    spec = world_spec(args, args.world + 1, saved)
    agent, mcfg = load_agent(args.checkpoint)
    graph = load_world_graph(graph_path, mcfg.image_shape)

    import jax
    import numpy as np

    from recon_jax import episodes

    con = console()
    ep = episodes.build_episodes(spec, (mcfg.image_width, mcfg.image_height), only=[args.world])
    if saved is not None and not np.allclose(saved["start"], ep.starts[0], atol=1e-4):
        raise UserError(
            f"{graph_path}: graph was made in another world (start pose differs; check "
            "--family/--split/--seed/--goal-distance/--size-m)"
        )
    explored = saved_exploration(graph_path)
    if args.horizon_s is None and "horizon_s" in explored:
        horizon = float(explored["horizon_s"])
    cfg = ep.explore_config(
        **{k: v for k, v in explored.items() if k not in NOT_FROM_EXPLORATION},
        horizon_s=horizon,
        nav_time_limit_s=60.0 * args.nav_max_minutes,
        capacity=graph.capacity,
        finetune=False,
    )
    refuse_late_fusion_shortlist(
        agent, E.shortlisting(cfg), args.checkpoint,
        f"{graph_path}: its exploration used association_shortlist {cfg.association_shortlist}",
    )  # fmt: skip
    graphs = jax.tree.map(lambda x: x[None], graph)
    log = episodes.progress_log(cfg, 1, con.print)
    results, _ = episodes.run_navigation_only(
        ep, agent, graphs, cfg, jax.random.key(spec.seed), log=log
    )
    extra = {
        "checkpoint": str(args.checkpoint),
        "graph": str(graph_path),
        "spec": dataclasses.asdict(spec),
        "explore": dataclasses.asdict(cfg),
        "model": dataclasses.asdict(mcfg),
    }
    rows = episodes.write_results(args.out, ep, results, frames=args.frames, extra=extra)
    print_table(rows, f"RECON navigation with {graph_path}", explore=False)
    con.print(f"wrote {args.out}/results.json")
    return 0
