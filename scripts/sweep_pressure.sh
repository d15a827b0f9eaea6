#!/usr/bin/env bash
# The plain-shell pressure sweep: one `sphsim run` per polytropic constant K, one after another.
# Same physics as the Dask sweep in docs/sweeps.md (uniform sphere, M = R = 1, G = 1, with
# P = K rho^(5/3)); from cold runaway collapse (small K) to an expanding hot cloud (large K).
#
#   scripts/sweep_pressure.sh [OUT_DIR] [K ...]      e.g.  scripts/sweep_pressure.sh sweeps/pressure_sh 0.01 1 10
#
# Reruns continue interrupted runs (--resume) and skip finished and unphysical ones (exit 3:
# rerunning would stop the same way). The script exits 1 if any run failed (exit 1 or 2).
set -u
OUT=${1:-sweeps/pressure_sh}
shift || true
KS=${*:-0.01 0.1 0.3 1 3 10}
CONFIG=${CONFIG:-configs/uniform_sphere.yaml}
export NUMBA_NUM_THREADS=${NUMBA_NUM_THREADS:-1}
SETS=(--set physics.hydro.enabled=true --set physics.eos.type=polytropic --set physics.eos.gamma=1.6667
      --set initial_conditions.n_particles=500 --set physics.hydro.n_neighbours=40
      --set physics.gravity.softening=0.02 --set time.t_end=1.5 --set output.snapshot_dt=0.25)
mkdir -p "$OUT"
FAILED=0
for K in $KS; do
    DIR="$OUT/physics.eos.K=$K"
    if grep -q "reached t_end" "$DIR/log.txt" 2>/dev/null; then
        echo "skip $DIR (finished)"; continue
    fi
    if grep -q "unphysical state" "$DIR/log.txt" 2>/dev/null; then
        echo "skip $DIR (stopped unphysical: see its log.txt)"; continue
    fi
    FLAG=--overwrite
    ls "$DIR"/checkpoints/checkpoint_*.hdf5 >/dev/null 2>&1 && FLAG=--resume
    sphsim run "$CONFIG" --out "$DIR" "${SETS[@]}" --set physics.eos.K="$K" --quiet $FLAG
    CODE=$?
    echo "K=$K exit $CODE -> $DIR"
    case $CODE in 0|3) ;; 130) exit 130 ;; *) FAILED=1 ;; esac
done
exit $FAILED
