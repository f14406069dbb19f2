#!/usr/bin/env bash
# The training runs behind the README's "Learning: results" (issue 6), at low CPU priority (nice 19).
# A run folder that holds policy.pt is skipped, one another copy of this script is working on (a lock
# folder NAME.lock) too, so two copies share the work on a 2-core machine and the script can be re-run.
#
#   bench/learning_runs.sh [OUT [NAME ...]]   # OUT: default logs/learning; NAMEs: a subset, in that order
#
#   OUT/strong          the strong preset, 15k env steps (the bundled policy's recipe)
#   OUT/strong-long     the strong preset, 40k env steps
#   OUT/paper           the paper preset (Table 1), 20k env steps, paper-like LIDAR
#   OUT/strong-xi1      the strong preset with the unscaled reward (ξ = 1): Figs. 6-7
#   OUT/abl-no-*        the strong preset without double DQN, dueling, n-step or prioritised replay
set -euo pipefail
out=${1:-logs/learning}
shift || true
mkdir -p "$out"
declare -A args=(
  [strong]="--config strong"
  [strong-long]="--config strong --steps 40000"
  [paper]="--config paper"
  [strong-xi1]="--config strong --set reward.xi=1"
  [abl-no-double]="--config strong --set train.double_dqn=false"
  [abl-no-dueling]="--config strong --set train.dueling=false"
  [abl-no-nstep]="--config strong --set train.n_step=1"
  [abl-no-per]="--config strong --set train.prioritized=false"
)
names=("$@")
((${#names[@]})) || names=(strong strong-long paper strong-xi1 abl-no-double abl-no-dueling abl-no-nstep abl-no-per)
for name in "${names[@]}"; do
  [[ -n ${args[$name]:-} ]] || { echo "unknown run $name (one of: ${!args[*]})"; exit 2; }
  if [[ -f "$out/$name/policy.pt" ]]; then echo "skip $name (done)"; continue; fi
  mkdir "$out/$name.lock" 2>/dev/null || { echo "skip $name (another copy is training it)"; continue; }
  rm -rf "$out/$name"
  echo "== $name: aerolidar train ${args[$name]} ($(date +%T))"
  # shellcheck disable=SC2086
  /usr/bin/time -f "$name: %e s wall, %U s user" nice -n 19 aerolidar train ${args[$name]} \
    --out "$out/$name" --no-progress || { rmdir "$out/$name.lock"; exit 1; }
  rmdir "$out/$name.lock"
done
echo "training runs done ($(date +%T))"
