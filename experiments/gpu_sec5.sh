#!/bin/bash
# The paper's Sec. 5 experiments other than the tables, at scale on one GPU, resumable across
# calls that may be cut short (gpu_table1.sh does Table 1 and Table 2):
#
#   coverage       experiments/coverage.py: WORLDS held-out worlds, MINUTES_COV simulated
#                  minutes each of latent-goal rollouts against the random walk (paper: 5x)
#   nonstationary  experiments/nonstationary.py: WORLDS junkyard worlds explored once
#                  (MINUTES, NAV), then navigated back under each unseen change (CONDITIONS,
#                  comma-separated, default all five: e.g. CONDITIONS=overcast,twilight to fit
#                  a call; each condition is one NAV-minute navigation of every world)
#
#   OUT=out bash experiments/gpu_sec5.sh coverage nonstationary
#   OUT=out SEED=docs/gpu_runs/sec5 bash experiments/gpu_sec5.sh nonstationary  # resume a kept run
#
# Each section runs under the time left before DEADLINE seconds (default 560) and keeps its
# finished chunks in WORK/<section>/chunks (WORK outside the repository, default /tmp/gpu_sec5:
# each device call gets a fresh copy of the working tree; SEED's chunks are copied in first, as
# in gpu_table1.sh). A cut section reruns its unfinished chunk next time; nonstationary also
# keeps the conditions a cut chunk finished (chunks/c<k>.partial.json, summarised offline by
# nonstationary.py --summarize-partial). Everything is packed
# into $OUT/gpu_sec5.tar.gz (unpacks to gpu_sec5/: per section results.json, the .md table, the
# picture, chunks and log). Needs MuJoCo, MJX, Warp and Grain (device image:
# ../shared/tools/device-wheels, then PYTHONPATH=/tmp/site:$PWD).
# Checked end to end on the 2-core CPU (session 21, the shipped model): `WORLDS=2 MINUTES_COV=0.25
# MINUTES=0.5 NAV=0.25 bash experiments/gpu_sec5.sh coverage nonstationary` took 133 s (coverage
# 33 s, nonstationary 98 s, both finished, the archive written); the same with SEED= the
# unpacked archive and a new WORK skipped both chunks, 11 s; with CHUNK=1 (two chunks each,
# each chunk building its own env) 306 s, coverage 64 s and nonstationary 242 s; on the GPU the
# second chunk's compile should come from JAX's persistent cache (same shapes), not measured.
# Session 22, after the control row and `gpu_cache.sh pack`: the same WORLDS=2 command, 220 s
# on the 2-core CPU, both sections finished, the archive written.
# Session 26, the cut path on the 2-core CPU: `WORLDS=2 CHUNK=2 MINUTES=0.25 NAV=0.5
# CONDITIONS=overcast,twilight,recolor DEADLINE=100` was cut during the control row after the
# three conditions (85 s), kept chunks/c000.partial.json, and nonstationary.py with the same
# flags plus --summarize-partial wrote results.json and the table from it (control row empty).
# On one H100 (session 22) the defaults took 516 s in one call: coverage 87 s, nonstationary
# 429 s (docs/gpu_runs/sec5_s22/gpu_sec5.log; RESULTS.md sections 2 and 3).
set -u
OUT=${OUT:-gpu_sec5_out}
WORK=${WORK:-/tmp/gpu_sec5}
SEED=${SEED:-}
WORLDS=${WORLDS:-100}
# Worlds per chunk: a chunk is what a cut loses. The non-stationary chunk explores for MINUTES,
# then navigates once per condition (six times); 100 worlds in one chunk could outlast a call.
CHUNK=${CHUNK:-50}
MINUTES_COV=${MINUTES_COV:-5}
MINUTES=${MINUTES:-30}
NAV=${NAV:-5}
DEADLINE=${DEADLINE:-560}
CKPT=${CKPT:-data/pretrained}
export XLA_PYTHON_CLIENT_PREALLOCATE=false PYTHONUNBUFFERED=1
export JAX_COMPILATION_CACHE_DIR=${JAX_COMPILATION_CACHE_DIR:-/tmp/recon_jax_cache}
export JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS=${JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS:-1}
T0=$(date +%s)
mkdir -p "$OUT" "$WORK"
LOG="$WORK/gpu_sec5.log"
bash experiments/gpu_cache.sh restore | tee -a "$LOG"
nvidia-smi --query-gpu=name,memory.total --format=csv,noheader 2>/dev/null | tee -a "$LOG"
echo "== $(date -u +%FT%TZ) sections ${*:-none}, $WORLDS worlds in chunks of $CHUNK" | tee -a "$LOG"
for section in "$@"; do
  dir="$WORK/$section"
  mkdir -p "$dir/chunks"
  if [ -n "$SEED" ] && [ -d "$SEED/$section/chunks" ]; then
    # cp -n: a chunk this machine already finished is not replaced by the seed's copy.
    cp -n "$SEED/$section"/chunks/* "$dir/chunks/" 2>/dev/null
  fi
  left=$(( DEADLINE - ($(date +%s) - T0) - 15 ))
  if (( left < 60 )); then
    echo "== $section: not started, $left s left" | tee -a "$LOG"
    continue
  fi
  case $section in
    coverage)
      cmd=(python experiments/coverage.py --checkpoint "$CKPT" --out "$dir"
           --num-worlds "$WORLDS" --worlds "$CHUNK" --minutes "$MINUTES_COV") ;;
    nonstationary)
      cmd=(python experiments/nonstationary.py --checkpoint "$CKPT" --out "$dir"
           --num-worlds "$WORLDS" --worlds "$CHUNK" --max-minutes "$MINUTES"
           --nav-max-minutes "$NAV" --no-finetune ${CONDITIONS:+--conditions "$CONDITIONS"}) ;;
    *) echo "== unknown section $section (coverage, nonstationary)" | tee -a "$LOG"; continue ;;
  esac
  echo "== $section at $(( $(date +%s) - T0 )) s, $left s left: ${cmd[*]}" | tee -a "$LOG"
  # TERM, then KILL 15 s later: the chunk being written is redone next time.
  timeout -s TERM -k 15 "$left" "${cmd[@]}" > "$dir/$section.log" 2>&1
  rc=$?
  grep -v -i "warn\|module .* load on device\|Delay kernel" "$dir/$section.log" | tail -8 \
    | tee -a "$LOG"
  if (( rc == 124 || rc == 137 )); then
    echo "== $section: cut at the deadline (its unfinished chunk reruns next time)" | tee -a "$LOG"
    # nonstationary keeps a cut chunk's finished conditions: summarise them from the archive on
    # any machine with the same command plus --summarize-partial (--out the unpacked folder).
    ls "$dir"/chunks/*.partial.json 2>/dev/null | sed 's/^/== kept partial: /' | tee -a "$LOG"
  elif (( rc != 0 )); then
    echo "== $section: failed (exit $rc; $dir/$section.log)" | tee -a "$LOG"
  else
    echo "== $section: finished at $(( $(date +%s) - T0 )) s" | tee -a "$LOG"
  fi
done
echo "== done at $(( $(date +%s) - T0 )) s" | tee -a "$LOG"
bash experiments/gpu_cache.sh pack "$WORK" gpu_sec5 "$OUT"
