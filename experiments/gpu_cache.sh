#!/bin/bash
# Carry compiled kernels from one fresh GPU machine to the next. Every device call may land on a
# bare machine, and a large share of a 600 s call goes on compiling: Warp builds its CUDA
# kernels once per machine (108-139 s of the first env step, BENCHMARKS.md "Simulator"), and
# XLA compiles each program (the 160x120 exploration cycle: 114 s at 256 worlds). Both keep
# caches on disk, so the scripts that run on the GPU save them to $OUT at the end and restore
# them at the start from CACHE_DIR (default .gpu_cache/, git-ignored: copy the fetched files
# there and name it in the next call's `carry`).
#
#   bash experiments/gpu_cache.sh restore          # before the first JAX/Warp program
#   bash experiments/gpu_cache.sh save "$OUT"      # at the end: $OUT/warp_cache.tar.gz, ...
#   bash experiments/gpu_cache.sh pack WORK NAME "$OUT"   # $OUT/NAME.tar.gz of WORK, then save
#
# Warp's cache holds sm_90 binaries, good on an H100 and an H200 alike; XLA's is keyed by the
# device kind and the jax version, so it helps only on the same card model (a stale entry is
# never used, only ignored). Measured (session 21, H100): with the restored Warp cache all 40
# of a Table 1 method's Warp modules loaded from it, where a cold machine compiled 34 of them
# (187 s summed, session 20, three processes at once); the XLA cache's saving is not
# separated. The device carries at most 64 MiB with the working tree (~11 MB), so carry
# .gpu_cache (~19 MB) in a call of its own, e.g. `bash experiments/gpu_cache.sh restore` as
# the first call: the caches land outside the working tree and last as long as the machine.
# An archive over MAX_MB (default 15: the device returns files of up to 16 MB) is not written;
# the script says so and the run's other outputs are kept.
set -u
CACHE_DIR=${CACHE_DIR:-.gpu_cache}
WARP_DIR=${WARP_CACHE_PATH:-$HOME/.cache/warp}
XLA_DIR=${JAX_COMPILATION_CACHE_DIR:-/tmp/recon_jax_cache}
MAX_MB=${MAX_MB:-15}
case ${1:-} in
  restore)
    for pair in "warp_cache:$WARP_DIR" "xla_cache:$XLA_DIR"; do
      name=${pair%%:*} dir=${pair#*:}
      if [ -f "$CACHE_DIR/$name.tar.gz" ]; then
        mkdir -p "$dir"
        if tar xzf "$CACHE_DIR/$name.tar.gz" -C "$dir"; then
          echo "gpu_cache: restored $name into $dir ($(du -sh "$dir" | cut -f1))"
        else
          echo "gpu_cache: $CACHE_DIR/$name.tar.gz is not a readable archive; starting cold"
        fi
      fi
    done
    ;;
  save)
    out=${2:?usage: gpu_cache.sh save OUT_DIR}
    mkdir -p "$out"
    for pair in "warp_cache:$WARP_DIR" "xla_cache:$XLA_DIR"; do
      name=${pair%%:*} dir=${pair#*:}
      [ -d "$dir" ] && [ -n "$(ls -A "$dir")" ] || continue
      tar czf "/tmp/$name.tar.gz" -C "$dir" .
      mb=$(( $(stat -c %s "/tmp/$name.tar.gz") / 1048576 ))
      if (( mb < MAX_MB )); then
        mv "/tmp/$name.tar.gz" "$out/$name.tar.gz"
        echo "gpu_cache: saved $dir as $out/$name.tar.gz ($mb MB)"
      else
        rm -f "/tmp/$name.tar.gz"
        echo "gpu_cache: $dir packs to $mb MB, over MAX_MB=$MAX_MB: not saved"
      fi
    done
    ;;
  pack)
    # The end of a resumable GPU run (gpu_table1.sh, gpu_sec5.sh): its work folder as
    # OUT/NAME.tar.gz (unpacks to NAME/), then the caches as `save` does, then what OUT holds.
    work=${2:?usage: gpu_cache.sh pack WORK_DIR NAME OUT_DIR} name=${3:?NAME} out=${4:?OUT_DIR}
    mkdir -p "$out"
    tmp=$(mktemp -d)
    cp -r "$work" "$tmp/$name" && tar czf "$out/$name.tar.gz" -C "$tmp" "$name"
    rm -rf "$tmp"
    bash "$0" save "$out"
    ls -la "$out"
    ;;
  *) echo "usage: gpu_cache.sh restore | save OUT_DIR | pack WORK_DIR NAME OUT_DIR" >&2; exit 2 ;;
esac
