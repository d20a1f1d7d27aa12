"""Shared test setup: CPU, several virtual devices for sharding tests, fast compiles."""

import os

# Must be set before jax is imported anywhere in the test session.
os.environ.setdefault("XLA_FLAGS", "--xla_force_host_platform_device_count=4")
os.environ.setdefault("JAX_PLATFORMS", "cpu")

import jax  # noqa: E402

jax.config.update("jax_threefry_partitionable", True)

# The Makefile runs `pytest -n 2 --dist loadfile`: each file's tests stay on one worker, so a
# module-scoped fixture (a collection run, an exploration, a compiled model) is built once, not
# once per worker (session 12's CI built tests/test_sim_collect.py's 40 s fixture twice). The
# files costing most on 2 CPU cores (CI durations, session 12) are sent first, so that no long
# file starts last and leaves one worker idle at the end.
HEAVY_FIRST = (
    "test_train.py", "test_sharded.py", "test_baselines.py", "test_sim_collect.py",
    "test_multiprocess.py", "test_shipped_model.py", "test_cli_explore.py", "test_explore.py",
    "test_faults.py", "test_experiments.py", "test_export.py",
)  # fmt: skip


def pytest_collection_modifyitems(items):
    rank = {name: i for i, name in enumerate(HEAVY_FIRST)}
    items.sort(key=lambda item: rank.get(item.nodeid.split("::")[0].rsplit("/", 1)[-1], len(rank)))
