#!/usr/bin/env bash
# On the GPU machine, after install_device_site.sh (same machine): runs benchmarks/paper_table.py
# with the given flags into /tmp/ptg, seeded once from a carried .devsite/ptg/paper_table.json
# (rows already evaluated are reused; a rerun on the same machine resumes training from the
# rows' checkpoints). Every 10 s it copies paper_table.* and the log's tail to $OUT, so a call
# that runs past its limit still brings back what finished. The Warp kernel cache lives in
# /tmp/warpcache, seeded from a carried .devsite/warpcache.tgz and sent back as
# $OUT/warpcache.tgz whenever it grows (carry it next time: saves the ~3 min of first-use CUDA
# kernel builds; Warp keys its kernels by version and GPU arch, so a mismatch only rebuilds).
# Usage, from the repo root there:
#   bash benchmarks/device_paper_table.sh --scale=gpu --rows=bcz,rt1 --steps=500 ...
set -uo pipefail
source benchmarks/device_setup.sh
export PYTHONPATH="${PYTHONPATH}:/tmp/site" PYTHONUNBUFFERED=1 JAX_COMPILATION_CACHE_DIR=/tmp/jaxcache
export WARP_CACHE_PATH=/tmp/warpcache
mkdir -p /tmp/ptg "$WARP_CACHE_PATH"
if [ -z "$(ls -A "$WARP_CACHE_PATH")" ] && [ -f .devsite/warpcache.tgz ]; then
  tar xzf .devsite/warpcache.tgz -C "$WARP_CACHE_PATH"
fi
if [ ! -f /tmp/ptg/paper_table.json ] && [ -f .devsite/ptg/paper_table.json ]; then
  cp .devsite/ptg/paper_table.json /tmp/ptg/
fi
copy_out() {
  cp /tmp/ptg/paper_table.* "$OUT"/ 2>/dev/null
  grep -v "^Module\|^\s\|cuda_timer" /tmp/run.log | tail -80 > "$OUT/run_tail.log"
  if [ ! -f "$OUT/warpcache.tgz" ] || [ -n "$(find "$WARP_CACHE_PATH" -newer "$OUT/warpcache.tgz" -print -quit)" ]; then
    tar czf "$OUT/warpcache.tgz.part" -C "$WARP_CACHE_PATH" . && mv "$OUT/warpcache.tgz.part" "$OUT/warpcache.tgz"
  fi
}
(while sleep 10; do copy_out; done) &
watcher=$!
echo "=== $(date -u) paper_table.py $*" >> /tmp/run.log
python benchmarks/paper_table.py --out=/tmp/ptg "$@" >> /tmp/run.log 2>&1
status=$?
kill "$watcher"
copy_out
echo "paper_table.py exit $status"
exit "$status"
