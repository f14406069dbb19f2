#!/usr/bin/env bash
# Logged flights of the greedy policy for offline training (issue 6): N flights of T steps through
# `aerolidar demo` (simulator + controller on loopback, simulator at speed-up 2), one after another on
# instance 97 (ports clear of the test suite's; instance 10 would stream to the ground-station port 14550).
# A flight that does not complete (e.g. PX4's offboard-loss landing when a loaded machine starves the
# controller) is flown once more; a folder whose summary says "completed" is skipped on a re-run.
#
#   bench/greedy_flights.sh [N=20] [T=100] [OUT=logs/greedy-flights]
#   aerolidar train-offline --dataset logs/greedy-flights --algo cql --out logs/learning/offline-cql
set -euo pipefail
n=${1:-20}; steps=${2:-100}; out=${3:-logs/greedy-flights}
mkdir -p "$out"
completed() { grep -qs '"status": "completed"' "$1/summary.json"; }
for ((s = 0; s < n; s++)); do
  d="$out/flight-$s"
  if completed "$d"; then echo "skip flight $s (done)"; continue; fi
  for attempt in 1 2; do
    rm -rf "$d"
    aerolidar demo --policy greedy --seed "$s" --steps "$steps" --instance 97 --speedup 2 --out "$d" \
      > "$out/flight-$s.log" 2>&1 || true
    if completed "$d"; then echo "flight $s done ($(date +%T))"; break; fi
    echo "flight $s attempt $attempt did not complete: see $out/flight-$s.log"
  done
done
