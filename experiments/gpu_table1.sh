#!/bin/bash
# Table 1 at the paper's scale on one GPU, resumable across calls that may be cut short:
# every method of METHODS over GOALS held-out goals per distance at 10, 20, 40 and 80 m
# (--mix-distances: all distances in one batched env, so one compile per method), 30 simulated
# minutes of exploration, 5 of navigation, with the shipped models. Finished chunks are kept in
# WORK/chunks (one JSON per method and chunk); a rerun with the same WORK skips them. The call
# ends by itself before DEADLINE seconds (default 560): the method running then is cut and
# redone next time. Everything made so far is packed into $OUT/table1_gpu.tar.gz, which
# unpacks to table1_gpu/ (chunks, results.json, table1.md, table1_per_env.png, the log, and
# table2/ with Table 2 once its four methods are done).
#
#   OUT=out METHODS=recon,ecr EXTRA=--no-finetune bash experiments/gpu_table1.sh
#
# CKPT (default data/pretrained) is the RECON-family methods' model, e.g. CKPT=data/pretrained_negfix
# with its own WORK (the chunks record the checkpoint and a mixed table is refused).
#   OUT=out PARALLEL=3 bash experiments/gpu_table1.sh   # three methods at a time
#   # resuming a run kept in the repository: SEED names it, its chunks are copied into WORK
#   # (outside the repository, default /tmp/table1_gpu) and skipped:
#   OUT=out SEED=docs/gpu_runs/table1_s15 METHODS=ving,vanilla_sampling \
#       EXTRA=--no-finetune bash experiments/gpu_table1.sh
# Why WORK stays outside the repository: each device call gets a fresh copy of the working
# tree, so files a call wrote there are gone by the next call, even on the same warm machine
# (session 21: WORK=docs/gpu_runs/table1_s15 lost the first call's two new chunks; the
# archive in $OUT still had them). /tmp lasts as long as the machine. SEED checked on the 2-core
# CPU (session 21): a GOALS=1 WORLDS=4 MINUTES=0.5 NAV=0.25 recon run (444 s) as the seed, then
# METHODS=recon with SEED= and a new WORK: "seeded ... 1 chunks", skipped, 17 s.
#
# Needs MuJoCo, MJX, Warp and Grain (device image: ../shared/tools/device-wheels, then
# PYTHONPATH=/tmp/site:$PWD). EXTRA passes more table1.py flags (e.g. --no-finetune); a chunk
# refuses to resume under other flags. Runtime on an H100 (session 15, 100 worlds, 30 + 5
# simulated minutes, --no-finetune, the shipped 64x48 models): recon 246 s, reactive 170 s,
# ecr 219 s per method, env build and compilation included; session 21, kernel caches
# restored: vanilla_sampling 199 s, ving 175 s, infobot 161 s, ppo_rnd 162 s, ans 232 s
# (docs/RESULTS.md section 3c). A ~560 s call fits three methods one after another.
# Checked end to end on the 2-core CPU with `GOALS=1 WORLDS=4 MINUTES=0.5 NAV=0.25
# METHODS=recon,reactive` (290 s), then resumed with METHODS=ecr,vanilla_sampling (383 s,
# Table 2 built from the four methods' chunks) and with METHODS=recon (17 s: all skipped).
# PARALLEL=2 on the same 2 cores, the same settings, the four methods in one call: 485 s
# (against 673 s one at a time), Table 2 built; with DEADLINE=100 both running methods were
# cut and reported as cut.
# Why a GPU: on the 2-core CPU the same chunk (vanilla_sampling, 100 worlds, --no-finetune,
# session 19) compiled in ~1.5 min, then ran 8 exploration cycles a minute while the graphs
# were small and 1.3 a minute by cycle 110 (association grows with the graph), reaching cycle
# 118 of 360 after 46 min (part of it sharing the cores with a second method): several hours
# a method, against 170-246 s on an H100. (That day the same CPU ran `bench_train.py --width
# 0.25 --batch-sizes 32` at 199 samples/s against the 417 of BENCHMARKS.md: a slow day, but
# twice the speed is still hours.)
# PARALLEL on the H100 (session 20): vanilla_sampling, ving and infobot at once, DEADLINE=500,
# were all cut at 485 s at exploration cycles 208, 205 and 246 of 360 (about 40 cycles per 30 s
# each once compiled); recon alone took 246 s in all. Within one ~540 s call, run methods one
# at a time (PARALLEL=1, the default): session 15's first call finished recon and reactive
# that way in 433 s; three at once finished none.
# Rechecked after session 17's module split (session 18, 2-core CPU): METHODS=vanilla_sampling,
# ving,infobot,ppo_rnd,ans PARALLEL=5 GOALS=1 WORLDS=4 MINUTES=0.5 NAV=0.25: all five finished
# in 392 s, Table 1 built. Session 22 (packing moved to `gpu_cache.sh pack`): METHODS=recon,
# reactive GOALS=1 WORLDS=2 MINUTES=0.25 NAV=0.1 EXTRA=--no-finetune, 386 s, archive written.
set -u
OUT=${OUT:-gpu_table1_out}
WORK=${WORK:-/tmp/table1_gpu}
METHODS=${METHODS:-recon,ecr,ving,reactive,vanilla_sampling,infobot,ppo_rnd,ans}
GOALS=${GOALS:-25}
WORLDS=${WORLDS:-100}
MINUTES=${MINUTES:-30}
NAV=${NAV:-5}
DEADLINE=${DEADLINE:-560}
EXTRA=${EXTRA:-}
SEED=${SEED:-}
CKPT=${CKPT:-data/pretrained}
mkdir -p "$OUT" "$WORK/chunks"
if [ -n "$SEED" ]; then
  # cp -n: a chunk this machine already finished is not replaced by the seed's copy.
  cp -n "$SEED"/chunks/*.json "$WORK/chunks/" 2>/dev/null
  [ -f "$SEED/table1_gpu.log" ] && cp -n "$SEED/table1_gpu.log" "$WORK/"
  echo "seeded $WORK from $SEED: $(ls "$WORK/chunks" | wc -l) chunks"
fi
LOG="$WORK/table1_gpu.log"
export XLA_PYTHON_CLIENT_PREALLOCATE=false PYTHONUNBUFFERED=1
# JAX's persistent compilation cache: a method rerun on the same machine after a cut (and the
# programs methods share) skip XLA's compile. On the 2-core CPU a rerun of recon
# (GOALS=1 WORLDS=4 MINUTES=0.5) took 136 s against 171 s, with identical rows.
export JAX_COMPILATION_CACHE_DIR=${JAX_COMPILATION_CACHE_DIR:-/tmp/recon_jax_cache}
export JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS=${JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS:-1}
T0=$(date +%s)
# Kernels compiled on an earlier machine (experiments/gpu_cache.sh; saved again at the end).
bash experiments/gpu_cache.sh restore | tee -a "$LOG"
nvidia-smi --query-gpu=name,memory.total --format=csv,noheader 2>/dev/null | tee -a "$LOG"
echo "== $(date -u +%FT%TZ) methods $METHODS, $GOALS goals per distance, chunks of $WORLDS" \
  | tee -a "$LOG"
# The outputs are rebuilt from the chunks after every method, so a cut call still leaves a
# table of what finished. PARALLEL methods run at once, each its own process with its own log
# (WORK/logs/M.log, appended to the main log when it ends): 100 worlds leave most of the GPU
# idle and much of a method's time is XLA compiling on the host's cores, so methods overlap
# well. The timeout cuts only the methods still running at the deadline.
IFS=, read -r -a LIST <<< "$METHODS"
PARALLEL=${PARALLEL:-1}
mkdir -p "$WORK/logs"
run_method() {  # method, seconds left
  local m=$1 left=$2 rc
  # TERM, not INT: a background job of a script starts with SIGINT ignored.
  # shellcheck disable=SC2086
  timeout -s TERM -k 15 "$left" python experiments/table1.py --checkpoint "$CKPT" \
    --vanilla-checkpoint data/pretrained_vanilla --out "$WORK" --methods "$m" --mix-distances \
    --goals "$GOALS" --worlds "$WORLDS" --max-minutes "$MINUTES" --nav-max-minutes "$NAV" \
    $EXTRA > "$WORK/logs/$m.log" 2>&1
  rc=$?
  grep -v -i "warn\|module .* load on device\|iterations limit\|Delay kernel" \
    "$WORK/logs/$m.log" >> "$LOG"
  if (( rc == 124 || rc == 137 )); then
    echo "== $m: cut at the deadline (its unfinished chunk reruns next time)" | tee -a "$LOG"
  elif (( rc != 0 )); then
    echo "== $m: failed (exit $rc; $WORK/logs/$m.log)" | tee -a "$LOG"
  else
    echo "== $m: finished at $(( $(date +%s) - T0 )) s: $(grep 'done in' "$WORK/logs/$m.log" | tail -1)" \
      | tee -a "$LOG"
  fi
}
for m in "${LIST[@]}"; do
  while (( $(jobs -rp | wc -l) >= PARALLEL )); do wait -n; done
  left=$(( DEADLINE - ($(date +%s) - T0) - 15 ))
  if (( left < 60 )); then
    echo "== $m: not started, $left s left" | tee -a "$LOG"
    continue
  fi
  echo "== $m at $(( $(date +%s) - T0 )) s, $left s left" | tee -a "$LOG"
  run_method "$m" "$left" &
done
wait
# The table over every method with chunks so far (a method never started is left out).
CHUNKS=$(( (GOALS * 4 + WORLDS - 1) / WORLDS ))  # table1.py's 4 default goal distances
done_methods=""
for m in recon ecr ving reactive vanilla_sampling infobot ppo_rnd ans; do  # the paper's order
  n=$(ls "$WORK/chunks" 2>/dev/null | grep -c "^${m}_mix_c[0-9]*\.json$")
  (( n == CHUNKS )) && done_methods="${done_methods:+$done_methods,}$m"
done
if [ -n "$done_methods" ]; then
  # shellcheck disable=SC2086
  python experiments/table1.py --checkpoint "$CKPT" \
    --vanilla-checkpoint data/pretrained_vanilla --out "$WORK" --methods "$done_methods" \
    --mix-distances --goals "$GOALS" --worlds "$WORLDS" --max-minutes "$MINUTES" \
    --nav-max-minutes "$NAV" $EXTRA 2>&1 | grep -v -i "warn" | tail -3 | tee -a "$LOG"
fi
# Table 2 (the ablations) is four of these methods: once all four are done, it is rebuilt from
# copies of their chunks in WORK/table2 (table2.py's own results.json and table2.md there).
t2=0
for m in recon vanilla_sampling reactive ecr; do
  [[ ",$done_methods," == *",$m,"* ]] && t2=$((t2 + 1))
done
if (( t2 == 4 )); then
  mkdir -p "$WORK/table2/chunks"
  for m in recon vanilla_sampling reactive ecr; do
    cp "$WORK/chunks/${m}"_mix_c*.json "$WORK/table2/chunks/"
  done
  # shellcheck disable=SC2086
  python experiments/table2.py --checkpoint "$CKPT" \
    --vanilla-checkpoint data/pretrained_vanilla --out "$WORK/table2" \
    --mix-distances --goals "$GOALS" --worlds "$WORLDS" --max-minutes "$MINUTES" \
    --nav-max-minutes "$NAV" $EXTRA 2>&1 | grep -v -i "warn" | tail -3 | tee -a "$LOG"
fi
echo "== done at $(( $(date +%s) - T0 )) s" | tee -a "$LOG"
bash experiments/gpu_cache.sh pack "$WORK" table1_gpu "$OUT"
