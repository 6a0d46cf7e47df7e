#!/usr/bin/env bash
# On the GPU machine, from the repo root: benchmarks/paper_table.py inside calls of at most 10
# minutes, through benchmarks/device_run.sh (which installs the carried site once per machine).
# The table lives in /tmp/ptg: a rerun on the same warm machine reuses the demos and the rows
# already evaluated, and resumes a row cut off mid-training from its last checkpoint (pass
# --checkpoint_every). To seed a fresh machine, put an earlier run's paper_table.json in
# /tmp/ptg (its rows are not evaluated again) and unpack an earlier $OUT/warpcache.tgz into
# /tmp/warpcache (Warp's CUDA kernels, built in ~2 min on first use otherwise) in a call before
# this one. Every 15 s it copies the table, each row's metrics.jsonl and the log's tail (with
# the collection's last progress lines) to $OUT, so a call cut at its limit still brings back
# what was measured; at the end it also returns the Warp kernel cache as $OUT/warpcache.tgz
# unless /tmp/warpcache was seeded. Usage:
#   bash benchmarks/device_paper_table.sh LIMIT_S --scale=small --rows=rt1,bcz,gato \
#       --checkpoint_every=500
# With ALSO_ROWS=<rows> a second paper_table.py runs those rows into the same table at the same
# time, once the first has collected the demos and started its first training (a small model
# leaves most of the GPU idle: its input pipeline is the bound). The two share the card
# (XLA_PYTHON_CLIENT_MEM_FRACTION=0.4 each), so their train and inference times are
# contended, not comparable with rows run alone. Its log is /tmp/ptg_also.log ($OUT/also_tail.log).
set -uo pipefail
limit=$1
shift
root=/tmp/ptg
log=/tmp/ptg.log
also_log=/tmp/ptg_also.log
also_rows=${ALSO_ROWS:-}
mkdir -p "$root" /tmp/warpcache
seeded=$(ls -A /tmp/warpcache)  # Warp kernels unpacked from an earlier $OUT/warpcache.tgz
copy_out() {
  # By name: not the lock file or a half-written .tmp (at most 8 files come back; the PNG is
  # left too: `paper_table.py --table_only` remakes it from the JSON).
  cp "$root"/paper_table.json "$root"/paper_table.md "$OUT"/ 2>/dev/null
  for metrics in "$root"/*/logs/metrics.jsonl; do
    [ -f "$metrics" ] && cp "$metrics" "$OUT/$(basename "$(dirname "$(dirname "$metrics")")")_metrics.jsonl"
  done
  grep -v -E "^Module |^\s+\"|^Warp|^   |cuda_timer" "$log" | tr '\r' '\n' | grep -v "it/s]$" \
    | tail -120 > "$OUT/run_tail.log"
  if [ -f "$also_log" ]; then
    grep -v -E "^Module |^\s+\"|^Warp|^   |cuda_timer" "$also_log" | tr '\r' '\n' \
      | grep -v "it/s]$" | tail -60 > "$OUT/also_tail.log"
  fi
  # The tail above drops progress bars; the collection's last bar lines give its rate.
  { echo "--- the collection's last progress lines:"
    tr '\r' '\n' < "$log" | grep -E "^demo episodes" | tail -3; } >> "$OUT/run_tail.log"
}
(while sleep 15; do copy_out; done) &
watcher=$!
start=$(date +%s)
left() { echo $(( limit - ($(date +%s) - start) )); }
echo "=== $(date -u) paper_table.py ($limit s) $*" >> "$log"
# The site's install and the package layout once, before any process runs from the layout;
# both processes then keep it (RT1_LAYOUT=keep).
timeout "$limit" bash benchmarks/device_run.sh true >> "$log" 2>&1 || {
  echo "=== setup failed" >> "$log"; kill "$watcher"; copy_out; exit 1; }
export RT1_LAYOUT=keep
if [ -n "$also_rows" ]; then
  export XLA_PYTHON_CLIENT_MEM_FRACTION=0.4
  (
    # After the demos are complete and the first process trains (no two writers of the demos).
    until [ -f "$root/demos/README.md" ] && compgen -G "$root/*/logs/metrics.jsonl" > /dev/null; do
      sleep 5
      [ "$(left)" -gt 0 ] || exit 0
    done
    also_limit=$(left)
    [ "$also_limit" -gt 0 ] || exit 0  # timeout 0 would mean no limit
    echo "=== $(date -u) paper_table.py ($also_limit s) $* --rows=$also_rows" >> "$also_log"
    timeout --signal=INT --kill-after=20 "$also_limit" bash benchmarks/device_run.sh \
      python "$PWD/benchmarks/paper_table.py" --out="$root" "$@" --rows="$also_rows" \
      >> "$also_log" 2>&1
    echo "=== paper_table.py (also) exit $?" >> "$also_log"
  ) &
  also=$!
fi
main_limit=$(left)
if [ "$main_limit" -gt 0 ]; then
  timeout --signal=INT --kill-after=20 "$main_limit" bash benchmarks/device_run.sh \
    python "$PWD/benchmarks/paper_table.py" --out="$root" "$@" >> "$log" 2>&1
  status=$?
else
  status=124
fi
[ -n "$also_rows" ] && wait "$also"
echo "=== paper_table.py exit $status after $(( $(date +%s) - start )) s" >> "$log"
kill "$watcher" 2>/dev/null
copy_out
# At most 8 files come back: the kernels only when this machine built them.
[ -z "$seeded" ] && tar czf "$OUT/warpcache.tgz" -C /tmp/warpcache . 2>/dev/null
# The card, and the CPUs the input pipeline and the collection's writer really get (a container's
# quota can be far below nproc).
{ nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader
  echo "nproc $(nproc); cgroup cpu.max $(cat /sys/fs/cgroup/cpu.max 2>/dev/null || echo n/a)"
  lscpu | grep -E "^Model name|^Thread|^Core|^Socket"; } > "$OUT/gpu.txt" 2>&1
tail -5 "$log"
exit "$status"
