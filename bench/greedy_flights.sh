#!/usr/bin/env bash
# Logged flights of the greedy policy for offline training (issue 6): N flights of T steps through
# `aerolidar demo` (simulator + controller on loopback), one after another on instance 10 (ports clear of the test suite's).
#
#   bench/greedy_flights.sh [N=20] [T=100] [OUT=logs/greedy-flights]
#   aerolidar train-offline --dataset logs/greedy-flights --algo cql --out logs/learning/offline-cql
set -euo pipefail
n=${1:-20}; steps=${2:-100}; out=${3:-logs/greedy-flights}
mkdir -p "$out"
fly() {  # fly SEED INSTANCE
  local d="$out/flight-$1"
  if grep -qs "\"status\": \"completed\"" "$d/summary.json"; then echo "skip flight $1 (done)"; return; fi
  rm -rf "$d"
  nice -n 19 aerolidar demo --policy greedy --seed "$1" --steps "$steps" --instance "$2" --out "$d" \
    > "$out/flight-$1.log" 2>&1 || { echo "flight $1 failed: see $out/flight-$1.log"; return 1; }
  echo "flight $1 done ($(date +%T))"
}
status=0
for ((s = 0; s < n; s++)); do fly "$s" 10 || status=1; done
exit $status
