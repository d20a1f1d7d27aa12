#!/bin/bash
# Re-pack ../shared/tools/device-wheels' folders (.dw1 .. .dw4, ~47 MB each) so that each one
# fits a device call beside this repository: a call carries the working tree plus its `carry`
# folders, 64 MiB in all, and the tree (tracked + untracked files, ~22 MB since session 25's
# shipped checkpoints) plus a 47 MB folder no longer fits. Keeps one warp part in each of .dw1 ..
# .dw4 (install.sh and warp.name stay in .dw4) and moves every other wheel into .dw5, .dw6, ...
# of at most BUDGET_MB each (default: 64 MiB minus the tree minus 2 MB; session 32: with a 24 MB
# tree the old 4 MB margin left no room for a 35 MB warp part). Run from the repository
# root after device-wheels; it prints the copy calls to make, one per folder, the .dw4 one last:
#
#   ../shared/tools/device-wheels && bash experiments/split_wheels.sh
#
# Checked (session 26, CPU): tree 20 MB, budget 40 MB: .dw1 .. .dw4 of 36 MB, .dw5 of 40 MB
# and .dw6 of 2 MB. (The GPU calls of session 26 used a hand split of the same files.)
set -euo pipefail
cd "$(git rev-parse --show-toplevel)"
for d in .dw1 .dw2 .dw3 .dw4; do
  [ -d "$d" ] || { echo "split_wheels: $d missing: run ../shared/tools/device-wheels first" >&2; exit 2; }
done
tree_kb=$( (git ls-files -z; git ls-files -z --others --exclude-standard) | du -c -k --files0-from=- 2>/dev/null | tail -1 | cut -f1)
budget_kb=$(( ${BUDGET_MB:-$(( 64 - 2 - tree_kb / 1024 ))} * 1024 ))
# Each warp part must fit a folder with 2 MB to spare. When the tree has grown past that
# (session 34: a 27 MB tree left 36 MB for parts of 35.6 MB), the parts are joined and cut
# again smaller: .dw1 .. .dw4 keep one each and the rest travel like wheels (install.sh joins
# warp.part.a? in name order, whichever folder brought them).
part_kb=$(du -k .dw1/warp.part.a? | cut -f1)
stage=.dw_stage
mkdir -p "$stage"
if (( part_kb + 2048 > budget_kb )); then
  (( budget_kb > 8192 )) || { echo "split_wheels: the tree leaves $((budget_kb / 1024)) MB a call: too little" >&2; exit 2; }
  cat $(ls .dw[1-9]/warp.part.a? | sort -t/ -k2) > "$stage/warp.whole"
  rm -f .dw[1-9]/warp.part.a?
  (cd "$stage" && split -b $(( (budget_kb - 2048) * 1024 )) -a 2 warp.whole warp.part. && rm warp.whole)
  k=1
  for part in $(ls "$stage"/warp.part.a? | sort); do
    (( k <= 4 )) && { mv "$part" ".dw$k/"; k=$((k + 1)); }
  done
fi
# Wheels out of .dw1 .. .dw4, largest first, into .dw5, .dw6, ... (first fit).
# A second run re-packs: wheels already in .dw5 ... are gathered first, then those folders go.
mv .dw[5-9]/warp.part.a? "$stage/" 2>/dev/null || true
mv .dw[1-9]/*.whl "$stage/" 2>/dev/null || true
rm -rf .dw[5-9]
wheels=$(ls -S "$stage"/*.whl "$stage"/warp.part.a? 2>/dev/null || true)
n=5
for w in $wheels; do
  size=$(du -k "$w" | cut -f1)
  placed=
  for ((k = 5; k < n; k++)); do
    if (( $(du -sk ".dw$k" | cut -f1) + size <= budget_kb )); then mv "$w" ".dw$k/"; placed=1; break; fi
  done
  if [ -z "$placed" ]; then
    mkdir -p ".dw$n" && mv "$w" ".dw$n/"
    grep -qx "/.dw$n/" .git/info/exclude 2>/dev/null || echo "/.dw$n/" >> .git/info/exclude
    n=$((n + 1))
  fi
done
rmdir "$stage"
du -sh .dw[1-9]
echo "tree $((tree_kb / 1024)) MB, budget per folder $((budget_kb / 1024)) MB; device calls, in order:"
for d in .dw1 .dw2 .dw3 $(ls -d .dw[5-9] 2>/dev/null); do
  echo "  carry [$d]: mkdir -p /tmp/wh && cp $d/* /tmp/wh/"
done
echo "  carry [.dw4]: cp .dw4/* /tmp/wh/ && bash .dw4/install.sh && export PYTHONPATH=/tmp/site:\$PWD && ..."
