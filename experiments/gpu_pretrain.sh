#!/bin/bash
# Collect simulated data and pretrain the latent goal model on one GPU, in one call that ends
# by itself: collection (MJX-Warp, all worlds at once), the pre-decoded cache (CPU processes),
# then `recon train` for TRAIN_S seconds (SIGTERM saves a checkpoint), and the inference
# checkpoint + training log packed into $OUT/pretrained_gpu.tar.gz.
#
#   OUT=out WORLDS=1024 TRAIN_S=300 bash experiments/gpu_pretrain.sh
#
# Needs MuJoCo, MJX, Warp and Grain importable (device image: ../shared/tools/device-wheels,
# then PYTHONPATH=/tmp/site:$PWD). Defaults: 1,024 training-split worlds of 60 m, 480 commands
# each in 4 files of 120 (491,520 frames at 64x48), seed 21 (not used by any shipped model's
# data), trained on from INIT (the stage-2 CPU model) with experiments/configs/gpu_stage3.json:
# the recipe of the shipped data/pretrained (data/README.md).
# DEADLINE (default 560 s) shortens training so the whole script ends by then. INIT=none trains
# from scratch (needed when CONFIG changes the architecture, e.g. experiments/configs/
# gpu_w05_imagenorm.json: width 0.5, per-picture input standardisation and photometric jitter,
# the next candidate for the shipped model). SPIN (default 0) is `recon collect --spin-share`,
# CHUNK (default 120) its `--chunk-steps`.
# Checked end to end on the 2-core CPU (session 26, before "bf16": true was added to that
# config): WORLDS=4 STEPS=120 TRAIN_S=120 INIT=none SPIN=0.1 CONFIG=that file, 203 s, trained
# from scratch to step 74 (stopped by the signal, checkpoint saved), a 7.1 MB archive.
# Rerunning with the same DATA skips the collection and cache (both resumable) and resumes
# training from WORK's last checkpoint.
set -u
OUT=${OUT:-gpu_pretrain_out}
DATA=${DATA:-/tmp/gpu_sim60}
WORK=${WORK:-/tmp/gpu_train}
WORLDS=${WORLDS:-1024}
STEPS=${STEPS:-480}
SEED=${SEED:-21}
TRAIN_S=${TRAIN_S:-300}
DEADLINE=${DEADLINE:-560}  # seconds from the start: training is cut short to end the call in time
CONFIG=${CONFIG:-experiments/configs/gpu_stage3.json}
INIT=${INIT:-data/pretrained_stage2}
SPIN=${SPIN:-0}
CHUNK=${CHUNK:-120}  # commands per file; the horizon-60 recipe needs files longer than its 80-step negatives
mkdir -p "$OUT"
LOG="$OUT/pretrain.log"
export XLA_PYTHON_CLIENT_PREALLOCATE=false PYTHONUNBUFFERED=1
T0=$(date +%s)
stage() { echo "== $1 at $(( $(date +%s) - T0 )) s, $(date -u +%T)" | tee -a "$LOG"; }
nvidia-smi --query-gpu=name,memory.total --format=csv,noheader | tee -a "$LOG"
recon() { python -m recon_jax.cli "$@" 2>&1 | grep -v -i "warn\|module .* load on device"; }

stage "collect $WORLDS worlds x $STEPS commands"
recon collect --out "$DATA" --worlds "$WORLDS" --steps "$STEPS" --chunk-steps "$CHUNK" \
  --image-size 64x48 --split train --seed "$SEED" --size-m 60 --spin-share "$SPIN" --no-progress \
  | tail -3 | tee -a "$LOG"
cp "$DATA/collection.json" "$OUT/collection.json"
stage "cache"
recon data cache "$DATA" --image-size 64x48 --workers "$(nproc)" --no-progress | tail -2 | tee -a "$LOG"
LEFT=$(( DEADLINE - ($(date +%s) - T0) - 45 ))  # 45 s to save, convert and pack
[ "$LEFT" -lt "$TRAIN_S" ] && TRAIN_S=$LEFT
[ "$TRAIN_S" -lt 30 ] && { stage "no time left to train"; exit 1; }
stage "train for $TRAIN_S s"
INIT_ARG=()
[ "$INIT" != none ] && ! ls "$WORK"/checkpoints >/dev/null 2>&1 && INIT_ARG=(--init-from "$INIT")
timeout -s TERM "$TRAIN_S" python -m recon_jax.cli train --data "$DATA" --workdir "$WORK" \
  --config "$CONFIG" "${INIT_ARG[@]}" --no-progress > "$OUT/train_stdout.log" 2>&1
echo "train rc=$?" | tee -a "$LOG"
grep -v -i "warn" "$OUT/train_stdout.log" | tail -4 | tee -a "$LOG"
stage "pack"
PK=/tmp/pretrained_gpu
rm -rf "$PK" && mkdir -p "$PK"
cp "$WORK/metrics.csv" "$WORK/config.json" "$CONFIG" "$OUT/train_stdout.log" "$PK/" 2>/dev/null
JAX_PLATFORMS=cpu python -c "
from recon_jax.checkpoint import load_model, save_model_only
m, c = load_model('$WORK'); save_model_only(m, c, '$PK/model_only')" 2>&1 | grep -v -i warn | tail -2
tar czf "$OUT/pretrained_gpu.tar.gz" -C /tmp pretrained_gpu
stage "done"
ls -la "$OUT"
