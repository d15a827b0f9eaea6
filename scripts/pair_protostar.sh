#!/usr/bin/env bash
# Individual vs global time steps on configs/protostar.yaml (issue 8), measured so that a
# noisy or oversubscribed host cancels out: both runs at the same time, one thread each, on
# separate CPUs (taskset), the CPUs swapped between rounds; the individual run is repeated
# three times while the global run runs once. Prints wall / user seconds per run and the
# host's CPU steal (from /proc/stat) per round; ratio = global wall / mean individual wall.
# Usage: bash scripts/pair_protostar.sh [OUTDIR] [ROUNDS]     (Linux, 2 CPUs)
set -euo pipefail
out=${1:-pair_results}
rounds=${2:-2}
cfg=configs/protostar.yaml
mkdir -p "$out"
steal() { awk '/^cpu /{print $9}' /proc/stat; }
for r in $(seq 1 "$rounds"); do
  if (( r % 2 )); then cg=1; ci=0; else cg=0; ci=1; fi
  s0=$(steal); t0=$(date +%s.%N)
  ( /usr/bin/time -f "round $r global (cpu $cg) wall %e user %U" taskset -c $cg env NUMBA_NUM_THREADS=1 \
      sphsim run $cfg --set integrator.timesteps=global --out "$out/global" --overwrite --quiet ) &
  ( for k in 1 2 3; do
      /usr/bin/time -f "round $r individual #$k (cpu $ci) wall %e user %U" taskset -c $ci env NUMBA_NUM_THREADS=1 \
        sphsim run $cfg --out "$out/individual" --overwrite --quiet
    done ) &
  wait
  s1=$(steal); t1=$(date +%s.%N)
  python3 -c "print('round $r: host steal %.0f%% of 2 CPUs' % (($s1 - $s0) / (2.0 * ($t1 - $t0))))"
done
grep -h "particle updates" "$out/individual/log.txt" "$out/global/log.txt"
