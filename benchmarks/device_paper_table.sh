#!/usr/bin/env bash
# On the GPU machine, from the repo root: benchmarks/paper_table.py inside calls of at most 10
# minutes, through benchmarks/device_run.sh (which installs the carried site once per machine).
# The table lives in /tmp/ptg: a rerun on the same warm machine reuses the demos and the rows
# already evaluated, and resumes a row cut off mid-training from its last checkpoint (pass
# --checkpoint_every). To seed a fresh machine, put an earlier run's paper_table.json in
# /tmp/ptg (its rows are not evaluated again) and unpack an earlier $OUT/warpcache.tgz into
# /tmp/warpcache (Warp's CUDA kernels, built in ~2 min on first use otherwise) in a call before
# this one. Every 15 s it copies the table, each row's metrics.jsonl and
# the log's tail (and the collection's last progress lines) to $OUT, so a call cut at its limit still brings back what was measured; at the
# end it also returns the Warp kernel cache as $OUT/warpcache.tgz. Usage:
#   bash benchmarks/device_paper_table.sh LIMIT_S --scale=small --rows=rt1,bcz,gato \
#       --checkpoint_every=500
set -uo pipefail
limit=$1
shift
root=/tmp/ptg
log=/tmp/ptg.log
mkdir -p "$root" /tmp/warpcache
copy_out() {
  cp "$root"/paper_table.* "$OUT"/ 2>/dev/null
  for metrics in "$root"/*/logs/metrics.jsonl; do
    [ -f "$metrics" ] && cp "$metrics" "$OUT/$(basename "$(dirname "$(dirname "$metrics")")")_metrics.jsonl"
  done
  grep -v -E "^Module |^\s+\"|^Warp|^   |cuda_timer" "$log" | tr '\r' '\n' | grep -v "it/s]$" \
    | tail -120 > "$OUT/run_tail.log"
  # The tail above drops progress bars; the collection's last bar lines give its rate.
  tr '\r' '\n' < "$log" | grep -E "^demo episodes" | tail -3 > "$OUT/collect_progress.log"
}
(while sleep 15; do copy_out; done) &
watcher=$!
start=$(date +%s)
echo "=== $(date -u) paper_table.py ($limit s) $*" >> "$log"
timeout --signal=INT --kill-after=20 "$limit" bash benchmarks/device_run.sh \
  python "$PWD/benchmarks/paper_table.py" --out="$root" "$@" >> "$log" 2>&1
status=$?
echo "=== paper_table.py exit $status after $(( $(date +%s) - start )) s" >> "$log"
kill "$watcher" 2>/dev/null
copy_out
tar czf "$OUT/warpcache.tgz" -C /tmp/warpcache . 2>/dev/null
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader > "$OUT/gpu.txt" 2>&1
tail -5 "$log"
exit "$status"
