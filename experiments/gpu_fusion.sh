#!/bin/bash
# Early against late encoder fusion (ModelConfig.encoder_fusion), trained from scratch on the
# same data for the same steps on one GPU, in one call that ends by itself: collect WORLDS
# training worlds with turns in place (--spin-share 0.3, so one place is seen under many
# headings), cache, then `recon train` with experiments/configs/fusion_{early,late}.json (no
# bottleneck, Adam 1e-3, batch 256, revisit positives 0.3, STEPS steps each), and both
# inference checkpoints + logs packed into $OUT/fusion_gpu.tar.gz. Score them afterwards with
#   python experiments/goal_landscape.py --checkpoint fusion_gpu/<early|late> --worlds 12 \
#       --split heldout --goal-distance 6 --radius 6 --scan-headings 12 --out runs/landscape
#
#   OUT=out WORLDS=384 bash experiments/gpu_fusion.sh
#   # a long late-fusion run over several sessions: FUSIONS picks the encoders (default "early
#   # late"); each call leaves $OUT/work_<fusion>.tar.gz, the last checkpoint's whole training
#   # state; put those in an untracked folder of the repository (it travels with the tree) and
#   # name it in the next session's call (the data is collected again from the same seed: the same worlds and files):
#   OUT=out FUSIONS=late STEPS=30000 RESUME_DIR=runs/fusion_work bash experiments/gpu_fusion.sh
#
# Needs MuJoCo, MJX, Warp and Grain (device image: ../shared/tools/device-wheels, then
# PYTHONPATH=/tmp/site:$PWD). Rerunning with the same DATA and WORK resumes: collection and
# cache skip what exists, training resumes from each run's last checkpoint. DEADLINE (default
# 560 s from the start) cuts training short so the call ends in time; each model gets half of
# what is left after collection. Run on an H100 in session 32 (two calls: 512 s, cut at steps
# 2,903 and 953; then 292 s to 3,000 each; docs/RESULTS.md section 1g). Checked on the 2-core CPU with
# `WORLDS=4 STEPS=10 DEADLINE=900` (183 s: collection 50 s, each training ~65 s, both
# checkpoints loadable from the tarball); RESUME_DIR checked the same way in session 32:
# `WORLDS=2 STEPS=10 FUSIONS=late` (67 s), then fresh DATA and WORK, `STEPS=20 RESUME_DIR=` the
# first OUT: "resumed from .../checkpoints/10", done at step 20 (63 s).
set -u
OUT=${OUT:-gpu_fusion_out}
DATA=${DATA:-/tmp/gpu_spin}
WORK=${WORK:-/tmp/gpu_fusion}
WORLDS=${WORLDS:-384}
SEED=${SEED:-41}
STEPS=${STEPS:-3000}
DEADLINE=${DEADLINE:-560}
FUSIONS=${FUSIONS:-early late}
RESUME_DIR=${RESUME_DIR:-}
mkdir -p "$OUT"
LOG="$OUT/fusion.log"
export XLA_PYTHON_CLIENT_PREALLOCATE=false PYTHONUNBUFFERED=1
T0=$(date +%s)
stage() { echo "== $1 at $(( $(date +%s) - T0 )) s, $(date -u +%T)" | tee -a "$LOG"; }
nvidia-smi --query-gpu=name,memory.total --format=csv,noheader | tee -a "$LOG"
recon() { python -m recon_jax.cli "$@" 2>&1 | grep -v -i "warn\|module .* load on device"; }

stage "collect $WORLDS worlds x 480 commands, spin share 0.3"
recon collect --out "$DATA" --worlds "$WORLDS" --steps 480 --chunk-steps 120 --image-size 64x48 \
  --split train --seed "$SEED" --size-m 60 --spin-share 0.3 --no-progress | tail -3 | tee -a "$LOG"
stage "cache"
recon data cache "$DATA" --image-size 64x48 --workers "$(nproc)" --no-progress | tail -2 | tee -a "$LOG"
PK=/tmp/fusion_gpu
mkdir -p "$PK"
set -- $FUSIONS
FIRST=$1
for FUSION in "$@"; do
  LEFT=$(( DEADLINE - ($(date +%s) - T0) - 40 ))
  # the first of two gets half of what is left, the second the rest
  [ $# -gt 1 ] && [ "$FUSION" = "$FIRST" ] && LEFT=$(( LEFT / 2 ))
  [ "$LEFT" -lt 30 ] && { stage "no time left to train $FUSION"; break; }
  if [ -n "$RESUME_DIR" ] && [ ! -d "$WORK/$FUSION" ] && [ -f "$RESUME_DIR/work_$FUSION.tar.gz" ]; then
    mkdir -p "$WORK" && tar xzf "$RESUME_DIR/work_$FUSION.tar.gz" -C "$WORK"
    stage "unpacked $FUSION's training state from $RESUME_DIR/work_$FUSION.tar.gz"
  fi
  stage "train $FUSION for at most $LEFT s ($STEPS steps)"
  CFG=/tmp/fusion_$FUSION.json
  python -c "import json,sys; c=json.load(open('experiments/configs/fusion_$FUSION.json')); \
c['train']['steps']=$STEPS; json.dump(c, open('$CFG','w'))"
  timeout -s TERM "$LEFT" python -m recon_jax.cli train --data "$DATA" --workdir "$WORK/$FUSION" \
    --config "$CFG" --no-progress > "$OUT/train_$FUSION.log" 2>&1
  echo "train $FUSION rc=$?" | tee -a "$LOG"
  grep -v -i "warn" "$OUT/train_$FUSION.log" | tail -2 | tee -a "$LOG"
  # A resumed call packs the model anew (session 32: the first call's model stayed, since
  # save_model_only refuses an existing folder).
  rm -rf "$PK/$FUSION/model"
  mkdir -p "$PK/$FUSION"
  cp "$WORK/$FUSION/metrics.csv" "$CFG" "$PK/$FUSION/" 2>/dev/null
  JAX_PLATFORMS=cpu python -c "
from recon_jax.checkpoint import load_model, save_model_only
m, c = load_model('$WORK/$FUSION'); save_model_only(m, c, '$PK/$FUSION/model')" 2>&1 \
    | grep -v -i warn | tail -1
  # The whole training state of the last checkpoint (weights, BatchNorm statistics, Adam),
  # ~9 MB a model at width 0.25, so a later session can train on where this one stopped
  # (RESUME_DIR): the machine's /tmp does not outlive the session.
  LAST=$(ls "$WORK/$FUSION/checkpoints" 2>/dev/null | sort -n | tail -1)
  [ -n "$LAST" ] && tar czf "$OUT/work_$FUSION.tar.gz" -C "$WORK" "$FUSION/config.json" \
    "$FUSION/metrics.csv" "$FUSION/data_order.json" "$FUSION/checkpoints/$LAST"
done
cp "$DATA/collection.json" "$PK/" 2>/dev/null
tar czf "$OUT/fusion_gpu.tar.gz" -C /tmp fusion_gpu
stage "done"
ls -la "$OUT"
