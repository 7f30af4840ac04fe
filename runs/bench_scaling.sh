#!/bin/sh
# Strong scaling on 1 and 2 ranks: 2D Taylor-Green with 250,000 particles and
# the 3D (extruded) Taylor-Green with about 100,000 particles.
#
#   sh runs/bench_scaling.sh [OUTDIR] [RANKS...]       (default: out/bench_scaling, 1 2)
#
# REPEAT (default 3) rounds, each running every rank count and case once with
# STEPS (default 18, a whole number of AMG set-up cycles) measured steps: interleaving the rank counts exposes them
# alike to other jobs on shared cores.  The table keeps the fastest round of
# each configuration and gives the parallel efficiency T1 / (R T_R) and the
# share of the step in halo exchange + migration.  As root, export
# OMPI_ALLOW_RUN_AS_ROOT=1 OMPI_ALLOW_RUN_AS_ROOT_CONFIRM=1 first.
set -eu
cd "$(dirname "$0")/.."
OUT=${1:-out/bench_scaling}
[ $# -gt 0 ] && shift
RANKS=${*:-1 2}
PYTHON=${PYTHON:-.venv/bin/python}
STEPS=${STEPS:-18}
REPEAT=${REPEAT:-3}
mkdir -p "$OUT"
files=""
round=1
while [ "$round" -le "$REPEAT" ]; do
    for n in $RANKS; do
        for case in "2 250000" "3 100000"; do
            set -- $case
            json="$OUT/tg${1}d_${2}_np${n}_round${round}.json"
            mpirun -n "$n" "$PYTHON" -m mpisph.bench --dim "$1" --sizes "$2" \
                --steps "$STEPS" --json "$json"
            files="$files $json"
        done
    done
    round=$((round + 1))
done
"$PYTHON" -m mpisph.bench --scaling-report $files | tee "$OUT/scaling.md"
