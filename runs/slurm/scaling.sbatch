#!/bin/bash
# mpisph's strong and weak scaling on a cluster, in one allocation.
#
#   sbatch [--nodes=N] [--ntasks-per-node=R] [--time=HH:MM:SS] [--partition=P] \
#          runs/slurm/scaling.sbatch [OUTDIR]        (default: out/scaling-JOBID)
#
# Submit from the repository (the job runs in the submit directory).  For each rank
# count of RANKS (default: 1, 2, 4, ... below the job's task count, and that count) the
# job runs, as job steps one after another,
#     srun -n R python -m mpisph.bench --dim DIM --sizes STRONG_SIZE   (strong: N fixed)
#     srun -n R python -m mpisph.bench --dim DIM --sizes WEAK_SIZE --per-rank   (weak)
# REPEAT rounds, interleaved (every rank count once a round, so that a slow moment of the
# machine falls on all alike), each run's JSON into OUTDIR; then
#     python -m mpisph.bench --scaling-report OUTDIR/*.json  >  OUTDIR/scaling.md
# the strong table (T1 / (R T_R)) and the weak one (particle-steps a second a rank at R
# ranks over one rank's), the fastest round of each configuration kept.
#
# Parameters (environment variables at submission; sbatch exports them):
#   MPISPH_PYTHON        Python with mpisph installed          (default: .venv/bin/python)
#   MPISPH_SRUN_OPTIONS  extra srun options, e.g. "--cpu-bind=cores"
#   RANKS                the rank counts, e.g. "1 8 64 512"    (default: powers of two)
#   DIM                  2 or 3                                 (default: 2)
#   STRONG_SIZE          particles of the strong-scaling runs   (default: 1e6)
#   WEAK_SIZE            particles a rank of the weak runs      (default: 1e5)
#   STEPS                measured steps a run                   (default: 5)
#   REPEAT               rounds                                 (default: 2)
# One rank of STRONG_SIZE = 1e6 in 2D needs ~1.7 GB and ~4 s a step on one core.
#
#SBATCH --job-name=mpisph-scaling
#SBATCH --nodes=1
#SBATCH --ntasks-per-node=4
#SBATCH --cpus-per-task=1
#SBATCH --time=01:00:00
#SBATCH --output=mpisph-scaling-%j.out

set -u
cd "${SLURM_SUBMIT_DIR:-.}" || exit 1
python=${MPISPH_PYTHON:-.venv/bin/python}
out=${1:-out/scaling-${SLURM_JOB_ID:-local}}
tasks=${SLURM_NTASKS:-}
if [ -z "$tasks" ]; then
    echo "scaling.sbatch: SLURM_NTASKS is not set: submit it with sbatch" >&2
    exit 2
fi
ranks=${RANKS:-}
if [ -z "$ranks" ]; then
    n=1
    while [ "$n" -lt "$tasks" ]; do ranks="$ranks $n"; n=$((n * 2)); done
    ranks="$ranks $tasks"
fi
for n in $ranks; do
    if [ "$n" -gt "$tasks" ]; then
        echo "scaling.sbatch: RANKS asks for $n ranks, the job has $tasks tasks" >&2
        exit 2
    fi
done
dim=${DIM:-2}
strong=${STRONG_SIZE:-1e6}
weak=${WEAK_SIZE:-1e5}
steps=${STEPS:-5}
repeat=${REPEAT:-2}
say() { echo "scaling.sbatch: $(date '+%F %T'): $*"; }
mkdir -p "$out" || exit 1

bench() {   # ranks, JSON file, bench options...
    local n=$1 json=$2
    shift 2
    say "srun -n $n $python -m mpisph.bench --dim $dim --steps $steps $* --json $json"
    # shellcheck disable=SC2086  # MPISPH_SRUN_OPTIONS is a list of options
    srun -n "$n" ${MPISPH_SRUN_OPTIONS:-} "$python" -m mpisph.bench --dim "$dim" \
        --steps "$steps" "$@" --json "$json"
}

say "job ${SLURM_JOB_ID:-?}: $tasks tasks; rank counts:$ranks; strong N = $strong, weak $weak a rank, ${dim}D"
round=1
while [ "$round" -le "$repeat" ]; do
    for n in $ranks; do
        bench "$n" "$out/strong_np${n}_round${round}.json" --sizes "$strong" || exit $?
        bench "$n" "$out/weak_np${n}_round${round}.json" --sizes "$weak" --per-rank || exit $?
    done
    round=$((round + 1))
done
"$python" -m mpisph.bench --scaling-report "$out"/strong_np*_round*.json \
    "$out"/weak_np*_round*.json > "$out/scaling.md" || exit $?
cat "$out/scaling.md"
say "tables in $out/scaling.md"
