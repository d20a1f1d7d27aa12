#!/bin/bash
# The GPU benchmarks of docs/BENCHMARKS.md, one section per argument, each under its own time
# limit, logs in $OUT (default bench_out/). Needs MuJoCo, MJX, Warp and Grain importable (on the
# project's device image: ../shared/tools/device-wheels, then PYTHONPATH=/tmp/site:$PWD).
#
#   bash experiments/gpu_benchmarks.sh sim explore64 explore160 train
#
# sim         env steps/s with the camera, 1k/4k/16k worlds, 64x48 and 160x120   (~4 min, H100)
# explore64   exploration loop with its time split, 256/1024/4096 worlds, 64x48
# explore160  the same at 160x120, 1024/256 worlds, association timed at the early fill only
# explore160bf16 / explore64bf16   the same with association in bfloat16 (ExploreConfig.association_dtype)
# explore4k   64x48 at 4,096 worlds (association chunk capped by association_max_pixels)
# cycles      the full cycle only (bench_explore --cycle-only: one compile per size, memory per
#             world), 256/1024/4096 worlds at 160x120, then 4,096 at 64x48: the short version
#             of explore160 + explore4k for a machine that may be taken back
# cycles1k    the full cycle only at 1,024 worlds and 160x120 (its compile ran past ~250 s in run
#             9, so it gets a call of its own)      cycles4k64  the same at 4,096 worlds, 64x48
# cycles8k64  8,192 worlds at 64x48, XLA allowed 92% of the card: the most worlds that fit
#             there (4,096 peaked at 36.2 GiB in run 13)
# bnpallas    BatchNorm's per-channel sums as Pallas kernels (RECON_BATCHNORM=pallas, session 27,
#             untried on a GPU): the 27 BN layers alone (flax / fused / pallas), then the bf16
#             train step at batch 128 and 512 with flax and pallas BatchNorm, command buffers on
# cycles1kbf16  run 12's cycles1kc1 at 1,024 worlds with the association in bfloat16 (its
#             depthwise layers bf16 grouped convs since run 13's default): the 160x120 half-fill
#             goal (10k env steps/s; run 12: 9.5k in float32)
# data        the input pipeline on this host's cores: JPEG decoding and the cache, batch 256,
#             0/4/8/15 grain workers (bench_data.py, synthetic 640x480 frames)
# train       train step at the paper config, JAX vs the PyTorch reference, bf16 and f32
# bf16nan     the bf16 batch-128 NaN of BENCHMARKS.md: loss and grad norm per step
# traindiag   batch 128 bf16 with cuDNN's grouped conv against shifted slices for the depthwise
#             layers, XLA's FLOP/byte counts, copy/matmul ceilings, PyTorch default and CUDA graphs
# conv32      bf16 with the depthwise grouped conv in float32 (the NaN's candidate fix), batch
#             128 and 512, beside f32
# mixed       bf16 with the depthwise layers as conv32 and as mixed (bf16 grouped conv, float32
#             weight gradient), batch 128 and 512, 30 steps for the NaN check, command buffers
#             on, beside the PyTorch reference with CUDA graphs
# autotune128 run 16's suspect (docs/BENCHMARKS.md): the default bf16 step at batch 128 was slower
#             per step than at 512 after XLA printed "Delay kernel timed out" while autotuning.
#             The same step with autotuning off (--xla_gpu_autotune_level=0) beside the default,
#             command buffers on, then the PyTorch reference: is the slowness the autotuner's?
# vstorch512  the default bf16 step at batch 512 beside the PyTorch reference with CUDA graphs
#             (run 16's call was cut before PyTorch at 512), command buffers on
# bnlayers    BatchNorm + ReLU6 alone over the MobileNet's 27 BN shapes, fwd+bwd, flax / fused /
#             fuseddot (channel sums as matmuls), batch 128 and 512 (bench_bn.py, JAX only)
# trainnext   bnlayers, then the step at batch 512 with depthwise mixed and conv32 beside PyTorch
#             (CUDA graphs), then mixed with fuseddot BatchNorm, then batch 128 mixed and conv32
# mixedlong   depthwise mixed beside conv32, bf16, batch 512 then 128, 1,500 steps each on
#             bench_train's fixed batch, command buffers on: the long-run NaN check (loss and grad
#             norm per step in the JSON) that mixed needs before it can be the bf16 default
# kernels     bf16 with conv32 depthwise layers, pointwise as cuDNN conv and as dot (GEMM),
#             batch 128 and 512, each with a 5-step profile by kernel (trace_summary.py)
# cmdbuf      the same step with XLA command buffers (CUDA graphs) over convolutions and custom
#             calls too (BENCHMARKS.md run 5: +13% with the 1x1 convs as matmuls)
# vstorch     the default bf16 step with command buffers beside the PyTorch reference with CUDA
#             graphs, in one run: the issue's ratio, side by side (BatchNorm flax and fused)
# assoc       association per cycle, the paper's early fusion against a late-fusion encoder with
#             cached node features, 1,024 worlds at 64x48 and 256 at 160x120 (JAX only, no MuJoCo)
# explorefusion  the whole exploration loop, early and late fusion side by side, 1,024 worlds
# bn          BatchNorm + ReLU6 by autodiff (flax) against the hand-written gradient
#             (recon_jax/models/fused_bn.py), bf16 and f32, batch 128 and 512, with profiles
# dwgrad      the depthwise weight gradient from bf16 without float32 copies (session 35): the
#             13 depthwise layers alone (bench_depthwise.py, batch 512, Pallas tilings $TILES:
#             cuDNN f32 wgrad, 9 tap sums in XLA, the Pallas kernel; the forward with BN's sums by cuDNN + Pallas
#             sums or by one Pallas kernel), then the bf16 train step at batch 512 with depthwise
#             $DWMODES (default mixed / mixedpallas / pallas), 30 steps, command buffers on
# dwgrad128   the same step at batch 128, then both batch sizes beside PyTorch with CUDA graphs
#             for the best form (DW=mixedpallas by default), and a 5-step profile at 512
# dwdefault   the default tilings (session 36): the layers alone at batch 128 and 512 (cuDNN
#             against the Pallas kernels), then the bf16 step with depthwise auto (pallas from
#             batch 512) beside mixed for 1,500 steps at batch 512 (finite? how fast?), and auto
#             (= mixed) beside pallas for 30 steps at 128 with command buffers on, and again
#             without them (do the Triton calls keep XLA from forming its CUDA graphs?)
# bigbatch    the bf16 step with the defaults (depthwise auto = pallas from batch 512) at batch
#             512, 768 and 1,024, 100 steps each with a 5-step profile, command buffers on, then
#             PyTorch's reference with CUDA graphs at 1,024 beside the same step (session 37)
# stemdgrad   the stem's forms (conv / pad8 / patches, recon_jax/models/stem.py) against the
#             strided depthwise layers' input gradient (cuDNN's conv / dilated), the bf16 step
#             at batch 512 and 128 with the other defaults, command buffers on (session 37)
# xlafusion  the default bf16 step at batch $BATCH (default 1,024), 60 steps with a 3-step
#             profile, once per set of XLA fusion options, each in a process of its own (XLA
#             reads XLA_FLAGS once): command buffers only, then with Triton GEMMs for every dot
#             (triton_gemm_any: BatchNorm's apply may fuse into the pointwise GEMM's read),
#             cuDNN GEMM fusions (level 2), the block-level fusion rewriter, cuDNN level 3; then batch
#             2,048 alone with command buffers only (run 21's 2,048 ran after 512 and 1,024)
# shortlist64 the exploration cycle at 4,096 worlds and 64x48 (M = 64) at the first fill, half
#             and every slot, association against a shortlist of the 8 nodes added last
#             (--association-shortlist 8 --association-recent 8), of the 32 pixel-nearest
#             (--association-shortlist 32, descriptor pixels: the paper's choice in 86% of the
#             cycles on the shipped model) and against every node (the paper)
#             KR="32:0 0:0" picks the K:R pairs (default "8:8 32:0 0:0")
# bnfold      the default bf16 step with BatchNorm + ReLU6 folded into the Pallas depthwise layers
#             read (RECON_BN_FOLD=1, models/bn_fold.py) beside unfolded, each alone in a process,
#             at batch $BATCHES (default 1,024, 2,048, 512; session 41)
# dwcols      the Pallas depthwise kernels with their rows cut into column blocks (K of
#             RECON_PALLAS_DW_TILES / RECON_PALLAS_DW_COLS; whole rows leave 37.5% of a tile's
#             lanes masked at the paper's widths): the 13 layers alone at batch $DWBATCH (1,024)
#             over $TILES with both walks (RECON_PALLAS_DW_WALK rows / stream: each input row
#             loaded once, depthwise_stream.py), then the default bf16 step for each
#             walk:K[:fold[:dgrad]] of $COMBOS (dgrad: RECON_DEPTHWISE_DGRAD, pallas = pallas_dgrad.py),
#             each alone in a process, at batch $BATCHES (1,024; session 42);
#             dwlayers / dwsteps: the first part / the second part alone
# b2048       the default bf16 step at batch 2,048 and then 1,024, each alone in a process of
#             its own, 60 steps, command buffers on: the best batch on an H100 (issue 7's 25k)
# shortlist160  the same at 1,024 worlds and 160x120, association in bfloat16 (run 14's form);
#             each configuration's compile ran past 150 s there (run 22): give it LIMIT=300
set -u
OUT=${OUT:-bench_out}
mkdir -p "$OUT"
LIMIT=${LIMIT:-560}
# XLA command buffers (CUDA graphs) as `recon train` sets them (recon_jax/commands/train.py)
CMDBUF="--xla_gpu_enable_command_buffer=FUSION,CUBLAS,CUBLASLT,CUSTOM_CALL,CUDNN --xla_gpu_graph_min_graph_size=1"
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader | tee -a "$OUT/device.txt"
date -u | tee -a "$OUT/device.txt"
# Warp and XLA share the GPU: let XLA allocate on demand instead of taking 75% up front.
export XLA_PYTHON_CLIENT_PREALLOCATE=false
# A section rerun on the same machine (after a cut run) reuses what finished compiling.
export JAX_COMPILATION_CACHE_DIR=${JAX_COMPILATION_CACHE_DIR:-/tmp/recon_jax_cache}
# Kernels compiled on an earlier machine (Warp's and XLA's caches, carried in .gpu_cache/;
# experiments/gpu_cache.sh says how), so a fresh machine need not rebuild them.
bash experiments/gpu_cache.sh restore | tee -a "$OUT/device.txt"
run() {  # name, command...
  local name=$1
  shift
  echo "== $name: $*" | tee -a "$OUT/$name.log"
  local t0=$(date +%s)
  timeout -s INT "$LIMIT" "$@" 2>&1 | grep -v -i "warn" | tee -a "$OUT/$name.log"
  echo "== $name done in $(( $(date +%s) - t0 )) s" | tee -a "$OUT/$name.log"
  nvidia-smi --query-gpu=memory.used --format=csv,noheader | tee -a "$OUT/$name.log"
}
for section in "$@"; do
  case $section in
    sim) run sim python -u experiments/bench_sim.py --worlds 1024,4096,16384 --sizes 64x48,160x120 --steps 32 ;;
    sim16k) run sim16k python -u experiments/bench_sim.py --worlds 4096,16384 --sizes 64x48,160x120 --steps 32 ;;
    explore64) run explore64 python -u experiments/bench_explore.py --worlds 256,1024,4096 --image-size 64x48 ;;
    explore160) run explore160 python -u experiments/bench_explore.py --worlds 1024,256 --image-size 160x120 --fills early --out "$OUT/explore160.json" ;;
    explore160bf16) run explore160bf16 python -u experiments/bench_explore.py --worlds 1024,256 --image-size 160x120 --fills early --association-dtype bfloat16 --out "$OUT/explore160bf16.json" ;;
    explore64bf16) run explore64bf16 python -u experiments/bench_explore.py --worlds 1024 --image-size 64x48 --fills early --association-dtype bfloat16 --out "$OUT/explore64bf16.json" ;;
    cycles) run cycles160 python -u experiments/bench_explore.py --worlds 256,1024,4096 --image-size 160x120 --cycle-only --repeats 2 --out "$OUT/cycles160.json"
        run cycles4k python -u experiments/bench_explore.py --worlds 4096 --image-size 64x48 --cycle-only --repeats 2 --out "$OUT/cycles4k.json" ;;
    cycles1k) run cycles1k python -u experiments/bench_explore.py --worlds 1024 --image-size 160x120 --cycle-only --repeats 2 --out "$OUT/cycles1k160.json" ;;
    cycles8k64) XLA_PYTHON_CLIENT_MEM_FRACTION=0.92 run cycles8k64 python -u experiments/bench_explore.py --worlds 8192 --image-size 64x48 --cycle-only --repeats 2 --out "$OUT/cycles8k64.json" ;;
    cycles1kbf16) XLA_PYTHON_CLIENT_MEM_FRACTION=0.92 run cycles1kbf16 python -u experiments/bench_explore.py --worlds 1024 --image-size 160x120 --cycle-only --repeats 2 --association-max-pixels 39321600 --association-dtype bfloat16 --out "$OUT/cycles1kbf16.json" ;;
    cycles1kc1) XLA_PYTHON_CLIENT_MEM_FRACTION=0.92 run cycles1kc1 python -u experiments/bench_explore.py --worlds 1024,1536 --image-size 160x120 --cycle-only --repeats 2 --association-max-pixels 39321600 --out "$OUT/cycles1kc1.json" ;;
    reuse) run reuse python -u experiments/bench_explore.py --worlds 512 --image-size 160x120 --cycle-only --repeats 2 --out "$OUT/reuse_on.json"
        run reuse python -u experiments/bench_explore.py --worlds 512 --image-size 160x120 --cycle-only --repeats 2 --no-reuse-association --out "$OUT/reuse_off.json" ;;
    cycles4k64) run cycles4k64 python -u experiments/bench_explore.py --worlds 4096 --image-size 64x48 --cycle-only --repeats 2 --out "$OUT/cycles4k64.json" ;;
    data) run data python -u experiments/bench_data.py --batches 40 --batch-size 256 --workers 0,4,8,15 ;;
    explore4k) run explore4k python -u experiments/bench_explore.py --worlds 4096 --image-size 64x48 --fills early --out "$OUT/explore4k.json" ;;
    train) run train python -u experiments/bench_train.py --batch-sizes 128,256,512 --dtypes bf16,f32 --torch --out "$OUT/bench_train.json" ;;
    traindiag) run traindiag python -u experiments/bench_train.py --batch-sizes 128 --dtypes bf16 --depthwise conv,shift --ceilings --torch --torch-modes default,reduce-overhead --out "$OUT/traindiag.json" ;;
    conv32) run conv32 python -u experiments/bench_train.py --batch-sizes 128,512 --dtypes bf16 --depthwise conv32 --out "$OUT/conv32.json" ;;
    mixed) XLA_FLAGS="${XLA_FLAGS:-} $CMDBUF" \
        run mixed python -u experiments/bench_train.py --batch-sizes 512,128 --dtypes bf16 --depthwise mixed,conv32 --steps 30 --torch --torch-modes reduce-overhead --out "$OUT/mixed.json" ;;
    bnlayers) run bnlayers python -u experiments/bench_bn.py --batch-sizes 128,512 --out "$OUT/bnlayers.json" ;;
    trainnext) run bnlayers python -u experiments/bench_bn.py --batch-sizes 128,512 --out "$OUT/bnlayers.json"
        export XLA_FLAGS="${XLA_FLAGS:-} $CMDBUF"
        run trainnext python -u experiments/bench_train.py --batch-sizes 512 --dtypes bf16 --depthwise mixed,conv32 --steps 30 --torch --torch-modes reduce-overhead --out "$OUT/train512.json"
        run trainnext python -u experiments/bench_train.py --batch-sizes 512 --dtypes bf16 --depthwise mixed --batchnorm fuseddot --steps 30 --out "$OUT/train512dot.json"
        run trainnext python -u experiments/bench_train.py --batch-sizes 128 --dtypes bf16 --depthwise mixed,conv32 --steps 30 --out "$OUT/train128.json" ;;
    mixedlong) export XLA_FLAGS="${XLA_FLAGS:-} $CMDBUF"
        run mixedlong python -u experiments/bench_train.py --batch-sizes 512 --dtypes bf16 --depthwise mixed,conv32 --steps 1500 --out "$OUT/mixedlong512.json"
        run mixedlong python -u experiments/bench_train.py --batch-sizes 128 --dtypes bf16 --depthwise mixed,conv32 --steps 1500 --out "$OUT/mixedlong128.json" ;;
    kernels) run kernels python -u experiments/bench_train.py --batch-sizes 128,512 --dtypes bf16 --depthwise conv32 --pointwise conv,dot --profile-steps 5 --out "$OUT/kernels.json" ;;
    cmdbuf) XLA_FLAGS="${XLA_FLAGS:-} $CMDBUF" \
        run cmdbuf python -u experiments/bench_train.py --batch-sizes 128 --dtypes bf16 --depthwise conv32 --pointwise conv,dot --profile-steps 5 --out "$OUT/cmdbuf.json" ;;
    nocmdbuf) XLA_FLAGS="${XLA_FLAGS:-} --xla_gpu_enable_command_buffer=" \
        run nocmdbuf python -u experiments/bench_train.py --batch-sizes 128 --dtypes bf16 --depthwise conv32 --pointwise dot --out "$OUT/nocmdbuf.json" ;;
    vstorch) XLA_FLAGS="${XLA_FLAGS:-} $CMDBUF" \
        run vstorch python -u experiments/bench_train.py --batch-sizes 128,512 --dtypes bf16 --batchnorm flax,fused --torch --torch-modes reduce-overhead --out "$OUT/vstorch.json" ;;
    bnpallas) run bnpallas python -u experiments/bench_bn.py --batch-sizes 128,512 --modes flax,fused,pallas --out "$OUT/bnpallas_layers.json"
        XLA_FLAGS="${XLA_FLAGS:-} $CMDBUF" \
        run bnpallas python -u experiments/bench_train.py --batch-sizes 128,512 --dtypes bf16 --batchnorm flax,pallas --out "$OUT/bnpallas_train.json" ;;
    bn) run bn python -u experiments/bench_train.py --batch-sizes 128,512 --dtypes bf16,f32 --batchnorm flax,fused --profile-steps 3 --out "$OUT/bn.json" ;;
    assoc) run assoc python -u experiments/bench_association.py --worlds 1024 --image-size 64x48 --out "$OUT/assoc64.json" &&
        run assoc python -u experiments/bench_association.py --worlds 256 --image-size 160x120 --out "$OUT/assoc160.json" ;;
    explorefusion) run explorefusion python -u experiments/bench_explore.py --worlds 1024 --image-size 64x48 --fills early,half --encoder-fusion early,late --out "$OUT/explorefusion.json" ;;
    autotune128) export XLA_FLAGS="${XLA_FLAGS:-} $CMDBUF"
        XLA_FLAGS="$XLA_FLAGS --xla_gpu_autotune_level=0" run autotune128 python -u experiments/bench_train.py --batch-sizes 128 --dtypes bf16 --out "$OUT/autotune0_128.json"
        run autotune128 python -u experiments/bench_train.py --batch-sizes 128 --dtypes bf16 --torch --torch-modes reduce-overhead --out "$OUT/autotune_default_128.json" ;;
    vstorch512) XLA_FLAGS="${XLA_FLAGS:-} $CMDBUF" \
        run vstorch512 python -u experiments/bench_train.py --batch-sizes 512 --dtypes bf16 --torch --torch-modes reduce-overhead --out "$OUT/vstorch512.json" ;;
    dwgrad) run dwgrad python -u experiments/bench_depthwise.py --batch-sizes 512 --tiles "${TILES:-128,16,1;64,16,1;128,8,1}" --out "$OUT/dwlayers.json"
        XLA_FLAGS="${XLA_FLAGS:-} $CMDBUF" \
        run dwgrad python -u experiments/bench_train.py --batch-sizes 512 --dtypes bf16 --depthwise "${DWMODES:-mixed,mixedpallas,pallas}" --steps 30 --out "$OUT/dwgrad512.json" ;;
    dwgrad128) export XLA_FLAGS="${XLA_FLAGS:-} $CMDBUF"
        run dwgrad128 python -u experiments/bench_train.py --batch-sizes 128 --dtypes bf16 --depthwise mixed,mixedtaps,mixedpallas,pallas --steps 30 --out "$OUT/dwgrad128.json"
        run dwgrad128 python -u experiments/bench_train.py --batch-sizes 128,512 --dtypes bf16 --depthwise "${DW:-mixedpallas}" --torch --torch-modes reduce-overhead --profile-steps 5 --out "$OUT/dwgrad_vstorch.json" ;;
    dwdefault) run dwdefault python -u experiments/bench_depthwise.py --batch-sizes 128,512 --weight-grads conv32,pallas --forwards cudnn,pallas --full-modes "" --out "$OUT/dwdefault_layers.json"
        XLA_FLAGS="${XLA_FLAGS:-} $CMDBUF" \
        run dwdefault python -u experiments/bench_train.py --batch-sizes 512 --dtypes bf16 --depthwise auto,mixed --steps 1500 --out "$OUT/dwdefault_train512.json"
        XLA_FLAGS="${XLA_FLAGS:-} $CMDBUF" \
        run dwdefault python -u experiments/bench_train.py --batch-sizes 128 --dtypes bf16 --depthwise auto,pallas --steps 30 --out "$OUT/dwdefault_train128.json"
        run dwdefault python -u experiments/bench_train.py --batch-sizes 128 --dtypes bf16 --depthwise auto,pallas --steps 30 --out "$OUT/dwdefault_train128_nocb.json" ;;
    bigbatch) export XLA_FLAGS="${XLA_FLAGS:-} $CMDBUF"
        run bigbatch python -u experiments/bench_train.py --batch-sizes 512,768,1024 --dtypes bf16 --steps 100 --profile-steps 5 --out "$OUT/bigbatch.json"
        run bigbatch python -u experiments/bench_train.py --batch-sizes 1024 --dtypes bf16 --steps 60 --torch --torch-modes reduce-overhead --out "$OUT/bigbatch_torch.json" ;;
    stemdgrad) export XLA_FLAGS="${XLA_FLAGS:-} $CMDBUF"
        run stemdgrad python -u experiments/bench_train.py --batch-sizes 512 --dtypes bf16 --steps 60 --stem conv,pad8,patches --dw-dgrad conv,dilated --out "$OUT/stemdgrad512.json"
        run stemdgrad python -u experiments/bench_train.py --batch-sizes 128 --dtypes bf16 --steps 100 --stem conv,pad8,patches --dw-dgrad conv,dilated --out "$OUT/stemdgrad128.json" ;;
    shortlist64) for kr in ${KR:-8:8 32:0 0:0}; do
          k=${kr%%:*} r=${kr#*:}
          run shortlist64 python -u experiments/bench_explore.py --worlds 4096 --image-size 64x48 --cycle-only \
            --repeats 2 --fills early,half,full --association-shortlist $k --association-recent $r \
            --out "$OUT/shortlist64_k${k}r$r.json"
        done ;;
    shortlist160) for kr in ${KR:-8:8 32:0 0:0}; do
          k=${kr%%:*} r=${kr#*:}
          run shortlist160 python -u experiments/bench_explore.py --worlds 1024 --image-size 160x120 --cycle-only \
            --repeats 2 --fills early,half,full --association-dtype bfloat16 --association-shortlist $k \
            --association-recent $r --out "$OUT/shortlist160_k${k}r$r.json"
        done ;;
    xlafusion)
        for variant in base:"" tritongemm:"--xla_gpu_triton_gemm_any=true" \
            cudnnfusion2:"--xla_gpu_cudnn_gemm_fusion_level=2" \
            blocklevel:"--xla_gpu_experimental_enable_fusion_block_level_rewriter=true" \
            cudnnfusion3:"--xla_gpu_cudnn_gemm_fusion_level=3"; do
          name=${variant%%:*} extra=${variant#*:}
          # its own compilation cache: XLA's options are not all part of the cache key
          XLA_FLAGS="${XLA_FLAGS:-} $CMDBUF $extra" JAX_COMPILATION_CACHE_DIR=/tmp/xlafusion_$name \
            run xlafusion python -u experiments/bench_train.py --batch-sizes "${BATCH:-1024}" --dtypes bf16 \
            --steps 60 --profile-steps 3 --out "$OUT/xla_$name.json"
        done
        XLA_FLAGS="${XLA_FLAGS:-} $CMDBUF" run xlafusion python -u experiments/bench_train.py \
          --batch-sizes 2048 --dtypes bf16 --steps 40 --out "$OUT/xla_base2048.json" ;;
    b2048) export XLA_FLAGS="${XLA_FLAGS:-} $CMDBUF"  # each batch alone in its process (run 21's 2,048 OOM'd after 1,024)
        for b in 2048 1024; do
          run b2048 python -u experiments/bench_train.py --batch-sizes $b --dtypes bf16 --steps 60 --out "$OUT/b$b.json"
        done ;;
    bnfold) export XLA_FLAGS="${XLA_FLAGS:-} $CMDBUF"  # BatchNorm folded into the Pallas depthwise read (bn_fold.py)
        for b in ${BATCHES:-1024 2048 512}; do
          for f in 0 1; do
            RECON_BN_FOLD=$f run bnfold python -u experiments/bench_train.py --batch-sizes $b --dtypes bf16 \
              --steps 60 --out "$OUT/bnfold_b${b}_f$f.json"
          done
        done ;;
    dwcols|dwlayers|dwsteps) export XLA_FLAGS="${XLA_FLAGS:-} $CMDBUF"  # column blocks and the stream walk
        if [ "$section" != dwsteps ]; then
          run dwcols python -u experiments/bench_depthwise.py --batch-sizes ${DWBATCH:-1024} --full-modes "" \
            --weight-grads pallas --forwards pallas --steps 20 --out "$OUT/dwcols_layers.json" --walks rows,stream \
            --tiles "${TILES:-128,16,1,0;64,16,1,0;32,16,1,0;128,16,1,16}"
        fi
        if [ "$section" != dwlayers ]; then
          for b in ${BATCHES:-1024}; do
            # column blocks (K > 0) were slower alone (run 25): the steps keep whole rows
            for combo in ${COMBOS:-rows:0 stream:0 rows:0:0:pallas stream:0:1}; do
              IFS=: read -r walk k fold dgrad <<< "$combo"
              RECON_PALLAS_DW_WALK=$walk RECON_PALLAS_DW_COLS=$k RECON_BN_FOLD=${fold:-0} run dwcols \
                python -u experiments/bench_train.py --batch-sizes $b --dtypes bf16 --steps 60 \
                --dw-dgrad ${dgrad:-auto} \
                --out "$OUT/dwcols_b${b}_${walk}_k${k}_f${fold:-0}_${dgrad:-auto}.json"
            done
          done
        fi ;;
    bf16nan) run bf16nan python -u experiments/bench_train.py --batch-sizes 128 --dtypes bf16 --steps 40 --out "$OUT/bf16nan.json" ;;
    *) echo "unknown section $section" ; exit 2 ;;
  esac
done
bash experiments/gpu_cache.sh save "$OUT"
