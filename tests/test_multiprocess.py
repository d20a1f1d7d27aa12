"""Two local processes (jax.distributed on 127.0.0.1, one CPU device each) train together on
their halves of each global batch: the 2-device sharded program of one process (bit for bit
where both compile the same kernels; see the test), and
within float32 rounding of one device on the global batch (see the test for the numbers)."""

import json
import os
import signal
import subprocess
import sys
import textwrap
from pathlib import Path

import jax
import numpy as np
import pytest
import test_train as tt
from jax.sharding import Mesh

REPO = Path(__file__).resolve().parents[1]

WORKER = textwrap.dedent(
    """
    import os, sys
    os.environ["JAX_PLATFORMS"] = "cpu"
    os.environ["XLA_FLAGS"] = "--xla_force_host_platform_device_count=1"
    import jax
    pid, port, out = int(sys.argv[1]), sys.argv[2], sys.argv[3]
    jax.distributed.initialize(f"127.0.0.1:{port}", num_processes=2, process_id=pid)
    jax.config.update("jax_disable_most_optimizations", True)
    jax.config.update("jax_threefry_partitionable", True)  # as tests/conftest.py: same noise
    import numpy as np
    from recon_jax import train_state as ts
    from recon_jax.config import TrainConfig
    sys.path.insert(0, sys.argv[4])
    from test_train import MODEL, SGD, random_batch

    assert jax.process_count() == 2 and jax.device_count() == 2 and jax.local_device_count() == 1
    tcfg = TrainConfig(batch_size=8)
    mesh = ts.data_mesh()
    step = ts.make_train_step(tcfg, mesh, tx=SGD)
    state = ts.replicate_state(ts.init_train_state(MODEL, tcfg, tx=SGD), mesh)
    local_copy = lambda tree: [np.array(x.addressable_data(0)) for x in jax.tree.leaves(tree)]
    losses = []
    for i in range(3):
        full = random_batch(i)
        local = {k: v[pid * 4 : (pid + 1) * 4] for k, v in full.items()}  # this host's shard
        state, m = step(state, ts.global_batch(local, mesh), 1.0)
        losses.append(float(m["loss"]))
        if i == 0:
            grads = local_copy(state.opt_state)  # SGD's state: this step's gradient
    final = local_copy((state.params, state.batch_stats))  # replicated: the local copy
    np.savez(out, losses=np.array(losses), *grads, *final)
    """
)


@pytest.fixture(autouse=True, scope="module")
def _fast_compile():
    old = jax.config.read("jax_disable_most_optimizations")
    jax.config.update("jax_disable_most_optimizations", True)
    yield
    jax.config.update("jax_disable_most_optimizations", old)


def _free_port():
    try:
        import portpicker

        return portpicker.pick_unused_port()
    except ImportError:  # portpicker is a dev extra; a bound-then-closed socket does as well
        import socket

        with socket.socket() as s:
            s.bind(("127.0.0.1", 0))
            return s.getsockname()[1]


@pytest.mark.slow  # 2 fresh interpreters + 2 references compile the step: ~2 min on busy cores
def _start_two(tmp_path, source, args_of, stdout_of):
    """Starts `source` (a worker script) as processes 0 and 1 of a local jax.distributed run:
    argv [i, coordinator port, *args_of(i)], output to stdout_of(i), stderr with it."""
    script = tmp_path / "worker.py"
    script.write_text(source)
    port = _free_port()
    env = dict(os.environ, PYTHONPATH=str(REPO))
    env.pop("XLA_FLAGS", None)
    return [
        subprocess.Popen(
            [sys.executable, str(script), str(i), str(port), *map(str, args_of(i))],
            env=env,
            stdout=stdout_of(i),
            stderr=subprocess.STDOUT,
        )
        for i in range(2)
    ]


def test_two_processes_match_single_process(tmp_path):
    logs = [open(tmp_path / f"p{i}.log", "w") for i in range(2)]  # noqa: SIM115 (closed below)
    procs = _start_two(
        tmp_path, WORKER, lambda i: (tmp_path / f"p{i}.npz", REPO / "tests"), lambda i: logs[i]
    )
    try:
        # While the workers compile: two references in this process, the same 2-way sharded
        # program on 2 of the 4 virtual devices, and one device on the global batch.
        batches = [tt.random_batch(i) for i in range(3)]
        mesh2 = Mesh(np.array(jax.devices()[:2]), ("data",))
        ref2, ref2_metrics = tt.run_sgd_steps(mesh2, batches)
        ref1, ref1_metrics = tt.run_sgd_steps(None, batches)
        for p in procs:
            p.wait(timeout=150)
    finally:
        for p in procs:
            p.kill()
        for f in logs:
            f.close()
    for i, p in enumerate(procs):
        assert p.returncode == 0, (tmp_path / f"p{i}.log").read_text()[-3000:]

    ref2_final, ref1_final = tt.params_of(ref2), tt.params_of(ref1)
    n = len(jax.tree.leaves(ref1.params))  # params, then BatchNorm statistics
    init = tt.params_of(tt.ts.init_train_state(tt.MODEL, tt.TrainConfig(batch_size=8), tx=tt.SGD))
    ng = len(ref1_metrics[0]["grads"])
    for i in range(2):
        with np.load(tmp_path / f"p{i}.npz", allow_pickle=False) as f:
            losses = f["losses"]
            grads = [f[f"arr_{j}"] for j in range(ng)]
            final = [f[f"arr_{j}"] for j in range(ng, ng + len(ref1_final))]

        # 1) Two processes run the program of a 2-device mesh in one process. Measured on the
        # AMD EPYC CI machine (2026-12-13): bit-identical losses, step-1 gradients, parameters
        # and BatchNorm statistics after 3 steps. Another machine of the same size
        # (2026-12-22) compiled the two processes' kernels differently: losses 1.0e-5 apart,
        # the step-1 gradient 2.3e-5 (L1-relative; one small array up to 2.4% of its largest
        # entry), the parameters after 3 steps 2.6e-8. So the check is L1-relative over each
        # whole tree, with 4x to 40x slack over those; the bugs this guards against
        # (per-process BatchNorm statistics or loss mean, latent noise repeated per process,
        # shards in the wrong order) change step-1 gradients by whole percents.
        np.testing.assert_allclose(losses, [m["loss"] for m in ref2_metrics], rtol=1e-4)
        assert tt.rel_l1(ref2_metrics[0]["grads"], grads) < 1e-4
        assert tt.rel_l1(ref2_final, final) < 1e-6

        # 2) Against one device on the same global batch. Step 1 (same parameters): loss within
        # 1.7e-7 and the whole gradient within 4.7e-5 (L1-relative); a float64 evaluation of
        # that step puts the f32 gradient of 1 device 6.2e-5 and of 2 processes 5.4e-5 from the
        # exact one, so at step 1 the difference is f32 rounding (BatchNorm over 8 examples).
        np.testing.assert_allclose(losses[0], ref1_metrics[0]["loss"], rtol=1e-5)
        assert tt.rel_l1(ref1_metrics[0]["grads"], grads) < 2e-4
        # Later steps (13-block model, before blocks=4): measured update-relative parameter
        # differences 4.7e-5, 1.0e-3, 2.0e-3
        # after steps 1-3 (1-device f32 vs f64 training: 6.1e-5, 8.2e-4, 8.5e-4); losses differ
        # 1.1e-5, 2.8e-5 at steps 2, 3. OPEN: at the step-1 parameters of the 1-device run, its
        # f32 gradient is 6.0e-5 from float64 but the 2-way sharded one 1.5e-3 (the error sits
        # in the decoder MobileNet's conv kernels), so the sharded backward loses more digits
        # there; not a multi-process effect (1 above), cause not yet found. How far the step-3
        # loss drifts depends on the CPU's kernels: 2.8e-5 on the AMD EPYC CI machine, 1.0e-3 on
        # an Intel Xeon of the same size (2026-12-13), both well under the whole-percent errors
        # of the bugs part 1 guards against.
        # The parameters after 3 steps: 2.0e-3 of the update on the EPYC, 6.9e-2 on the Xeon
        # (the small-batch BatchNorm amplifies the f32 differences from step to step); the
        # step-1 checks above are the tight ones.
        np.testing.assert_allclose(losses[1:], [m["loss"] for m in ref1_metrics[1:]], rtol=3e-3)
        tt.assert_updates_close(init[:n], ref1_final[:n], final[:n], tol=0.15, elementwise=False)
        # running statistics: 5.6e-6 of their change after 3 steps (f32 vs f64: 4.3e-6)
        tt.assert_updates_close(init[n:], ref1_final[n:], final[n:], tol=1e-4, elementwise=False)


CTRL_C_WORKER = textwrap.dedent(
    """
    import os, signal, sys
    os.environ["JAX_PLATFORMS"] = "cpu"
    os.environ["XLA_FLAGS"] = "--xla_force_host_platform_device_count=1"
    import jax
    pid, port, data, work = int(sys.argv[1]), sys.argv[2], sys.argv[3], sys.argv[4]
    jax.distributed.initialize(f"127.0.0.1:{port}", num_processes=2, process_id=pid)
    jax.config.update("jax_disable_most_optimizations", True)
    from recon_jax import train as train_lib
    from recon_jax.config import ModelConfig, TrainConfig
    model = ModelConfig(image_width=32, image_height=32, width=0.25, blocks=4)
    cfg = TrainConfig(batch_size=8, steps=60, checkpoint_every=100, val_every=100, log_every=2)
    signal.signal(signal.SIGINT, signal.default_int_handler)  # as in a terminal
    def ctrl_c_at_3(step, _metrics):  # process 0 only: the other learns of it by the notifier
        if step == 3 and pid == 0:
            os.kill(os.getpid(), signal.SIGINT)
    from recon_jax.errors import UserError
    if len(sys.argv) > 5 and int(sys.argv[5]) == pid:  # this process alone reads a bad file
        from recon_jax import checkpoint
        checkpoint._checksum_problem = lambda d, items: ("damaged", f"{d}: model/x: changed")
    try:
        r = train_lib.train(data, work, model, cfg, progress=False, on_step=ctrl_c_at_3)
    except UserError as e:
        print("USERERROR", e, flush=True)
        raise SystemExit(2)
    print("RESULT", r.step, r.preempted, r.signal, flush=True)
    """
)


def _run_two(tmp_path, data_of, damaged_on=-1):
    """Runs CTRL_C_WORKER in two local processes, process i on data_of[i]; [(rc, output)].
    damaged_on: the process that finds the checkpoint it resumes from damaged (-1: none)."""
    procs = _start_two(
        tmp_path,
        CTRL_C_WORKER,
        lambda i: (data_of[i], tmp_path / "work", damaged_on),
        lambda i: subprocess.PIPE,
    )
    try:
        outs = [p.communicate(timeout=150)[0].decode() for p in procs]
    finally:
        for p in procs:
            p.kill()
    return [(p.returncode, out) for p, out in zip(procs, outs, strict=True)]


@pytest.mark.slow  # 2 fresh interpreters compile the step: ~20 s on 2 cores
def test_ctrl_c_on_one_process_stops_both_at_one_step_with_a_checkpoint(tmp_path):
    # Ctrl-C on one host of a multi-process run is passed on to jax.distributed's preemption
    # notifier: every process stops at the same step boundary after the signal and saves it
    # (it was a KeyboardInterrupt on that host alone, and the others hung at the next
    # collective). The step is where the processes agree, a few steps after the signal.
    from recon_jax import checkpoint as ckpt
    from recon_jax.data import synthetic

    data = tmp_path / "data"
    synthetic.write_synthetic_dataset(data, sessions=3, files_per_session=1, num_steps=24)
    runs = _run_two(tmp_path, (data, data))
    results = []
    for rc, out in runs:
        assert rc == 0, out[-3000:]
        line = [ln for ln in out.splitlines() if ln.startswith("RESULT")]
        assert len(line) == 1, out[-3000:]
        results.append(line[0].split()[1:])
    (step0, pre0, sig0), (step1, pre1, sig1) = results
    assert step0 == step1 and 3 < int(step0) < 60, results  # one step, after the Ctrl-C
    assert pre0 == pre1 == "True"
    assert int(sig0) == signal.SIGINT and int(sig1) == signal.SIGTERM  # where Ctrl-C came
    assert ckpt.latest_step(tmp_path / "work") == int(step0)
    # One checksum manifest, written by process 0 once both had written their files: the
    # data position of each process is in it, and every file checks out.
    step_dir = ckpt.checkpoints_dir(tmp_path / "work") / step0
    listed = json.loads((step_dir / ckpt.MANIFEST).read_text())["files"]
    assert {"data/process_0-of-2.json", "data/process_1-of-2.json"} <= set(listed), sorted(listed)
    assert ckpt.check_checksums(step_dir) is True
    # Resuming where only process 1 reads a damaged file (a host with a stale NFS view): both
    # stop with one line (process 0 went on into orbax's restore and waited there for ever).
    runs = _run_two(tmp_path, (data, data), damaged_on=1)
    for pid, (rc, out) in enumerate(runs):
        assert rc == 2, out[-3000:]
        line = [ln for ln in out.splitlines() if ln.startswith("USERERROR")]
        assert len(line) == 1, out[-3000:]
        want = "model/x: changed" if pid == 1 else "process 1 found this checkpoint damaged"
        assert want in line[0] and str(step_dir) in line[0], line[0]


@pytest.mark.slow  # 2 fresh interpreters: ~15 s on 2 cores
def test_processes_reading_different_data_are_refused_before_training(tmp_path):
    # Each host scans its own copy of --data: a copy with a file fewer gave shards of two
    # different orders (examples overlapping or left out, no sign). Now both stop at start.
    import shutil

    from recon_jax.data import synthetic

    full, short = tmp_path / "full", tmp_path / "short"
    synthetic.write_synthetic_dataset(full, sessions=3, files_per_session=1, num_steps=24)
    shutil.copytree(full, short)
    next(iter(sorted(short.glob("*.hdf5")))).unlink()
    for rc, out in _run_two(tmp_path, (full, short)):
        assert rc == 2, out[-3000:]
        line = [ln for ln in out.splitlines() if ln.startswith("USERERROR")]
        assert len(line) == 1, out[-3000:]
        want = "see different train data: examples per process [40, 20], file lists differ"
        assert want in line[0]
    assert not (tmp_path / "work" / "checkpoints").exists() or not any(
        (tmp_path / "work" / "checkpoints").iterdir()
    )
