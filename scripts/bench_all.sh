#!/usr/bin/env bash
# Regenerate every table in docs/performance.md (medians of repeated runs on 2 threads).
# Usage: bash scripts/bench_all.sh [OUTDIR]    (needs: pip install -e ".[bench]")
set -euo pipefail
out=${1:-bench_results}
mkdir -p "$out"
export NUMBA_NUM_THREADS=${NUMBA_NUM_THREADS:-2}
{
  echo "# machine"; lscpu | grep -E 'Model name|^CPU\(s\)|Thread|MHz' || true
  echo "threads: $NUMBA_NUM_THREADS"; echo "load: $(cat /proc/loadavg)"; date -u
} | tee "$out/machine.txt"

# cold and warm start: the same tiny run with an empty and with a filled Numba cache
tmp=$(mktemp -d)
cfg=configs/evrard.yaml
( export NUMBA_CACHE_DIR="$tmp/cache"
  s=$(date +%s.%N); sphsim run $cfg --out "$tmp/cold" --quiet --max-steps 1 --set initial_conditions.n_particles=2000; e=$(date +%s.%N)
  echo "cold_start_s: $(echo "$e - $s" | bc)"
  s=$(date +%s.%N); sphsim run $cfg --out "$tmp/warm" --quiet --max-steps 1 --set initial_conditions.n_particles=2000; e=$(date +%s.%N)
  echo "warm_start_s: $(echo "$e - $s" | bc)" ) | tee "$out/startup.txt"
rm -rf "$tmp"

# gravity vs pytreegrav
python scripts/bench_gravity.py --n 10000 100000 1000000 | tee "$out/gravity.txt"

# full steps (global time steps), evrard and protostar
for n in 10000 100000 1000000; do
  sphsim bench step --scene evrard --n $n --steps 3 --json | tee -a "$out/step_evrard.jsonl"
done
sphsim bench step --scene protostar --n 6000 --steps 5 --json | tee -a "$out/step_protostar.jsonl"

# individual vs global time steps on the protostar demo, side by side on one thread each (~8 min)
bash scripts/pair_protostar.sh "$out/pair" 2 | tee "$out/pair_protostar.txt"

# render vs sarracen
python scripts/bench_render.py --n 100000 1000000 --repeat 3 | tee "$out/render.txt"
