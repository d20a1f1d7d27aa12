"""Shared test setup: CPU, several virtual devices for sharding tests, fast compiles."""

import os

# Must be set before jax is imported anywhere in the test session.
os.environ.setdefault("XLA_FLAGS", "--xla_force_host_platform_device_count=4")
os.environ.setdefault("JAX_PLATFORMS", "cpu")
# Tests are dominated by compiling small programs, not by running them: XLA's cheap pipeline
# makes the suite ~13% faster on 2 cores (14.5 against 16.7 min, measured 2026-12-14). The
# variable reaches the CLI subprocesses too. Benchmarks and users keep the optimised pipeline.
os.environ.setdefault("JAX_DISABLE_MOST_OPTIMIZATIONS", "1")

import jax  # noqa: E402

jax.config.update("jax_threefry_partitionable", True)
