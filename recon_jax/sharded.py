"""`recon explore --devices D`: one exploration sweep sharded over the GPUs of a host.

Why processes, not a device mesh: MJX-Warp's batch renderer holds one render context per process
and device, so each device gets its own child process, `recon explore ... --shard k/D`, pinned to
GPU k with CUDA_VISIBLE_DEVICES (or the variable named by RECON_SHARD_ENV_VAR). A child that
crashes or runs out of memory takes only its shard down. The parent never imports JAX: it starts
the children, relays their stderr prefixed `[shard k] `, and merges their outputs.

Layout: child k runs worlds i with i % D == k (the same worlds a single batch of --worlds would
hold) and writes OUT/shards/k/ (results.json, config.json, world_<i>/) plus log.txt (its whole
stdout and stderr). The merge writes OUT/results.json (rows sorted by world), OUT/config.json
(shard 0's, plus "shards" and "shard_configs") and moves each world_<i>/ up to OUT/. A shard
whose results.json exists is skipped on a rerun, so a failed sweep resumes where it stopped.

Sampling: worlds, starts and goals are those of a one-process run. The random draws are not:
keys are split per batch and shard k starts from fold_in(key(seed), k), and fine-tuning (one set
of weights shared by the worlds of a batch) is shared within a shard only. A D-shard run is
therefore a different, equally valid sample of the same episodes, not a bit-for-bit copy.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import threading
from pathlib import Path

from recon_jax import jsonsafe
from recon_jax.errors import UserError

CHILD = [sys.executable, "-m", "recon_jax.cli"]  # how a shard is started (tests swap it)
ERROR_PREFIX = "recon explore: error: "  # a child's one-line error, folded into the parent's
# shard-0-only entries left out of the merged config (finetuned_checkpoint: each shard tunes
# its own copy of the weights on its worlds; the merged config maps worlds to them)
SHARD_KEYS = ("shard", "shard_worlds", "finetuned_checkpoint")


def parse_shard(text: str, num_worlds: int) -> tuple[int, int]:
    """(k, D) of `--shard k/D`, checked against the number of worlds."""
    try:
        k, d = (int(v) for v in text.split("/"))
    except ValueError:
        raise UserError(f"--shard: expected K/D such as 0/4, got {text!r}") from None
    if not 0 <= k < d:
        raise UserError(f"--shard: need 0 <= K < D, got {text}")
    if d > num_worlds:
        raise UserError(f"--shard: {d} shards for {num_worlds} worlds; D must be <= --worlds")
    return k, d


def shard_worlds(k: int, d: int, num_worlds: int) -> list[int]:
    return list(range(k, num_worlds, d))


def strip_flags(argv: list[str], flags=("--devices", "--shard", "--out")) -> list[str]:
    """argv without `flags` and their values (`--out X`, `--out=X`, argparse prefixes `--ou X`)."""

    def which(tok):
        name = tok.split("=", 1)[0]
        return len(name) > 2 and tok.startswith("--") and any(f.startswith(name) for f in flags)

    kept, it = [], iter(argv)
    for tok in it:
        if not which(tok):
            kept.append(tok)
        elif "=" not in tok:
            next(it, None)
    return kept


def device_envs(d: int) -> list[dict]:
    """Per child, the environment entry that pins it to one GPU ({} when running on CPU).

    GPUs are assumed when nvidia-smi is on PATH and JAX_PLATFORMS is not "cpu"; child k gets
    the k-th of the GPUs already visible (CUDA_VISIBLE_DEVICES if set, else nvidia-smi -L).
    RECON_SHARD_ENV_VAR names another variable (e.g. ROCR_VISIBLE_DEVICES) and forces pinning.
    """
    var = os.environ.get("RECON_SHARD_ENV_VAR")
    if os.environ.get("JAX_PLATFORMS", "").strip().lower() == "cpu":
        return [{} for _ in range(d)]
    if var is None:
        if shutil.which("nvidia-smi") is None:
            return [{} for _ in range(d)]
        var = "CUDA_VISIBLE_DEVICES"
    if var in os.environ:
        ids = [s.strip() for s in os.environ[var].split(",") if s.strip()]
    elif var == "CUDA_VISIBLE_DEVICES":
        ids = _nvidia_gpus()
    else:
        ids = [str(k) for k in range(d)]
    if len(ids) < d:
        raise UserError(f"--devices: {d} shards but {len(ids)} GPUs visible ({var})")
    return [{var: ids[k]} for k in range(d)]


def _nvidia_gpus() -> list[str]:
    try:
        out = subprocess.run(["nvidia-smi", "-L"], capture_output=True, text=True, timeout=30)
    except (OSError, subprocess.SubprocessError):
        return []
    gpus = [ln for ln in out.stdout.splitlines() if ln.startswith("GPU ")]
    return [str(i) for i in range(len(gpus))]


def merge_rows(per_shard: list[list[dict]], num_worlds: int) -> list[dict]:
    """The shards' results.json rows as one list sorted by world; every world exactly once."""
    seen = {}
    for k, rows in enumerate(per_shard):
        for r in rows:
            if r["world"] in seen:
                raise UserError(f"world {r['world']} is in shards {seen[r['world']]} and {k}")
            seen[r["world"]] = k
    want, got = set(range(num_worlds)), set(seen)
    if got != want:
        raise UserError(f"shard results: worlds missing {sorted(want - got)}, "
                        f"unexpected {sorted(got - want)}")  # fmt: skip
    return sorted((r for rows in per_shard for r in rows), key=lambda r: r["world"])


def _read_json(path: Path):
    try:
        return json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise UserError(f"{path}: unreadable ({e})") from None


class _Child:
    """One running shard: its process, the threads copying its output, its log file."""

    def __init__(self, k: int, cmd: list[str], env: dict, log_path: Path):
        self.k, self.log_path = k, log_path
        self.error = self.last = None  # its "recon explore: error:" line; its last stderr line
        self.log = open(log_path, "w", encoding="utf-8")  # noqa: SIM115 (closed in wait)
        self.lock = threading.Lock()
        pipe = subprocess.PIPE
        self.proc = subprocess.Popen(
            cmd, stdout=pipe, stderr=pipe, env=env, text=True, encoding="utf-8", errors="replace"
        )
        self.threads = [
            threading.Thread(target=self._copy, args=(self.proc.stdout, False), daemon=True),
            threading.Thread(target=self._copy, args=(self.proc.stderr, True), daemon=True),
        ]
        for t in self.threads:
            t.start()

    def _copy(self, stream, relay: bool):
        """Every line to the log; stderr lines also to our stderr as `[shard k] line`, except
        the child's own error line, which is held for the parent's one-line message."""
        for line in stream:
            with self.lock:
                self.log.write(line)
                self.log.flush()
            if not relay or not line.strip():
                continue
            self.last = line.strip()
            if line.startswith(ERROR_PREFIX):
                self.error = line[len(ERROR_PREFIX) :].strip()
            else:
                sys.stderr.write(f"[shard {self.k}] {line}")
                sys.stderr.flush()

    def wait(self) -> int:
        rc = self.proc.wait()
        for t in self.threads:
            t.join()
        self.log.close()
        return rc

    def stop(self):
        if self.proc.poll() is None:
            self.proc.terminate()
        self.wait()


def launch(args) -> int:
    """Runs the shards not finished yet (all at once), then merges all of them."""
    from recon_jax.commands.explore import print_table

    d, out = args.devices, Path(args.out)
    common = strip_flags(args.argv)
    envs = device_envs(d)
    todo = []
    for k in range(d):
        sd = out / "shards" / str(k)
        if not (sd / "results.json").is_file():
            todo.append(k)
            continue
        made = _read_json(sd / "config.json")
        if (made.get("shard"), made.get("shard_argv")) != (f"{k}/{d}", common):
            raise UserError(f"{sd}: made with other flags; delete it or use another --out")
        sys.stderr.write(f"[shard {k}] skipped: {sd / 'results.json'} exists\n")
    children = []
    try:
        for k in todo:
            sd = out / "shards" / str(k)
            sd.mkdir(parents=True, exist_ok=True)
            cmd = [*CHILD, *common, "--shard", f"{k}/{d}", "--out", str(sd)]
            env = {**os.environ, **envs[k], "PYTHONUNBUFFERED": "1"}
            children.append(_Child(k, cmd, env, sd / "log.txt"))
        codes = [c.wait() for c in children]
    finally:  # interrupted: stop the others (what finished stays on disk)
        for c in children:
            c.stop()
    failed = [c for c, rc in zip(children, codes, strict=True) if rc != 0]
    if failed:
        c, rc = failed[0], failed[0].proc.returncode
        more = f"; {len(failed)} of {d} shards failed" if len(failed) > 1 else ""
        sys.stderr.write(
            f"{ERROR_PREFIX}shard {c.k}/{d} failed (exit {rc}): {c.error or c.last or '-'}"
            f"; log {c.log_path}{more}; finished shards are kept, rerun to resume\n"
        )
        return 2 if rc == 2 else 1
    rows, cfg = merge(out, d, args.worlds)
    spec = cfg.get("spec", {})
    title = f"RECON exploration, {spec.get('split')} worlds (seed {spec.get('seed')}), {d} shards"
    print_table(rows, title)
    sys.stderr.write(f"wrote {out / 'results.json'}\n")
    return 0


def merge(out: Path, d: int, num_worlds: int) -> tuple[list[dict], dict]:
    """OUT/shards/k -> OUT/results.json, OUT/config.json, OUT/world_<i>/. Returns (rows, config)."""
    shards = [out / "shards" / str(k) for k in range(d)]
    per_shard = [_read_json(sd / "results.json") for sd in shards]
    rows = merge_rows(per_shard, num_worlds)
    for sd, shard_rows in zip(shards, per_shard, strict=True):
        for r in shard_rows:
            src, dst = sd / f"world_{r['world']}", out / f"world_{r['world']}"
            if src.is_dir():  # a fresh shard; a skipped one was moved by an earlier merge
                if dst.is_dir():
                    shutil.rmtree(dst)
                src.rename(dst)
            elif not dst.is_dir():
                raise UserError(f"{src}: missing (world {r['world']} of {sd})")
    configs = [_read_json(sd / "config.json") for sd in shards]
    cfg = {k: v for k, v in configs[0].items() if k not in SHARD_KEYS}
    cfg.update(shards=d, shard_configs=[str(sd.relative_to(out) / "config.json") for sd in shards])
    tuned = {str(w): c["finetuned_checkpoint"] for c in configs if c.get("finetuned_checkpoint")
             for w in c.get("shard_worlds") or []}  # fmt: skip
    if tuned:  # world -> the weights its shard fine-tuned (navigate world i with those)
        cfg["finetuned_checkpoint_of_world"] = tuned
    (out / "results.json").write_text(jsonsafe.dumps(rows, indent=1))
    (out / "config.json").write_text(jsonsafe.dumps(cfg, indent=1))
    return rows, cfg
