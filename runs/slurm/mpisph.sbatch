#!/bin/bash
# mpisph on Slurm: one case run to the end over as many time-limited jobs as it takes.
#
#   sbatch [--nodes=N] [--ntasks-per-node=R] [--time=HH:MM:SS] [--partition=P] \
#          runs/slurm/mpisph.sbatch CASE.toml OUTDIR [mpisph options, e.g. --set time.end=2]
#
# Submit from the repository (the job runs in the submit directory).  Each job runs
#     srun python -m mpisph CASE.toml -o OUTDIR [--restart latest] [options]
# with `--restart latest` as soon as OUTDIR/checkpoints holds a checkpoint.  Set
# checkpoint.every or checkpoint.wall_minutes in the case for periodic checkpoints too.
#
# How a job ends before its time limit (nothing is lost, no step is done twice):
#   * 120 s before the limit Slurm sends SIGUSR1 to this batch shell (--signal=B:USR1@120);
#     the trap below forwards it to srun, srun to every rank, and mpisph writes a
#     checkpoint at the end of the current step and exits 0 ("mpisph: stopped by SIGUSR1
#     at step ...").  Make 120 larger than two steps plus one checkpoint write.
#     (Alternative: `#SBATCH --signal=USR1@120`, without B:, signals the ranks directly.)
#   * as a second line of defence mpisph gets run.wall_limit = the job's remaining time
#     minus MPISPH_WALL_MARGIN seconds, and stops by itself the same way.
#   * scancel (SIGTERM to the job step) is handled alike: checkpoint, exit 0; this script
#     then resubmits unless MPISPH_NO_RESUBMIT=1.  `scancel --signal=USR1 --batch JOBID`
#     asks for a checkpoint-and-stop by hand.
# Then, if OUTDIR/summary.json does not exist (the case is not finished) and mpisph exited
# 0, the script submits itself again with the same arguments and resources, to start when
# this job has ended (--dependency=afterany).  It stops resubmitting when mpisph fails
# (exit != 0: read the job's output), when a job made no progress (same checkpoint step
# as the job before), or after MPISPH_MAX_JOBS jobs.
#
# Parameters (environment variables at submission; sbatch exports them):
#   MPISPH_PYTHON        Python with mpisph installed     (default: .venv/bin/python)
#   MPISPH_MAX_JOBS      most jobs in the chain           (default: 50)
#   MPISPH_WALL_MARGIN   seconds of run.wall_limit slack  (default: 180)
#   MPISPH_SRUN_OPTIONS  extra srun options, e.g. "--cpu-bind=cores"
#   MPISPH_NO_RESUBMIT   1: never resubmit
# Nodes and ranks are sbatch's: --nodes and --ntasks-per-node (or --ntasks) below or on
# the sbatch command line; a restart may use a different rank count (the checkpoint is
# repartitioned on load).
#
#SBATCH --job-name=mpisph
#SBATCH --nodes=1
#SBATCH --ntasks-per-node=4
#SBATCH --cpus-per-task=1
#SBATCH --time=01:00:00
#SBATCH --signal=B:USR1@120
#SBATCH --output=mpisph-%j.out
#SBATCH --open-mode=append

set -u
if [ $# -lt 2 ]; then
    echo "usage: sbatch runs/slurm/mpisph.sbatch CASE.toml OUTDIR [mpisph options]" >&2
    exit 2
fi
case_file=$1
outdir=$2
shift 2

cd "${SLURM_SUBMIT_DIR:-.}" || exit 1
python=${MPISPH_PYTHON:-.venv/bin/python}
job_number=${MPISPH_JOB_NUMBER:-1}
max_jobs=${MPISPH_MAX_JOBS:-50}
margin=${MPISPH_WALL_MARGIN:-180}
say() { echo "mpisph.sbatch: $(date '+%F %T'): $*"; }

latest_step() {   # step of the newest checkpoint, or -1
    local newest
    newest=$(ls "$outdir"/checkpoints/step_*.h5 2>/dev/null | sort | tail -n 1)
    if [ -z "$newest" ]; then echo -1; return; fi
    newest=${newest##*/step_}
    echo $((10#${newest%.h5}))
}

seconds_left() {  # the job's remaining time from squeue (D-HH:MM:SS, HH:MM:SS, MM:SS), or empty
    local left days=0 h=0 m=0 s=0
    left=$(squeue -h -j "${SLURM_JOB_ID:-0}" -o %L 2>/dev/null) || return 0
    case $left in ""|*INVALID*|*UNLIMITED*|*NOT_SET*) return 0 ;; esac
    if [[ $left == *-* ]]; then days=${left%%-*}; left=${left#*-}; fi
    IFS=: read -r -a parts <<< "$left"
    case ${#parts[@]} in
        3) h=${parts[0]}; m=${parts[1]}; s=${parts[2]} ;;
        2) m=${parts[0]}; s=${parts[1]} ;;
        1) s=${parts[0]} ;;
    esac
    echo $(( ((10#$days * 24 + 10#$h) * 60 + 10#$m) * 60 + 10#$s ))
}

args=("$case_file" -o "$outdir" "$@")
before=$(latest_step)
if [ "$before" -ge 0 ]; then
    args+=(--restart latest)
fi
left=$(seconds_left)
if [ -n "$left" ] && [ "$left" -gt $((margin + 60)) ]; then
    limit=$((left - margin))
    args+=(--set "run.wall_limit=\"$(printf '%02d:%02d:%02d' $((limit / 3600)) $((limit % 3600 / 60)) $((limit % 60)))\"")
fi

say "job ${SLURM_JOB_ID:-?} (number $job_number of at most $max_jobs): $python -m mpisph ${args[*]}"
# srun in the background, so that this shell runs the trap when Slurm signals it
# shellcheck disable=SC2086
srun ${MPISPH_SRUN_OPTIONS:-} "$python" -m mpisph "${args[@]}" &
srun_pid=$!
forwarded=0
forward() {
    forwarded=1
    say "signal received: asking mpisph to checkpoint and stop"
    kill -USR1 "$srun_pid" 2>/dev/null || true
}
trap forward USR1 TERM INT
while :; do
    forwarded=0
    wait "$srun_pid"
    status=$?
    # a trapped signal interrupts wait while srun still runs: wait for srun itself
    if [ "$status" -gt 128 ] && [ "$forwarded" = 1 ]; then
        continue
    fi
    break
done

if [ -f "$outdir/summary.json" ]; then
    say "the case is finished: $outdir/summary.json"
    exit 0
fi
if [ "$status" -ne 0 ]; then
    say "mpisph exited with $status: not resubmitting (the output above says why)"
    exit "$status"
fi
after=$(latest_step)
if [ "$after" -le "$before" ]; then
    say "no new checkpoint (step $after): not resubmitting"
    exit 1
fi
if [ "${MPISPH_NO_RESUBMIT:-0}" = 1 ] || [ "$job_number" -ge "$max_jobs" ]; then
    say "stopped at step $after; not resubmitting (MPISPH_NO_RESUBMIT or MPISPH_MAX_JOBS); continue with"
    say "  sbatch $0 $case_file $outdir $*"
    exit 0
fi

script=${MPISPH_SBATCH_SCRIPT:-$(scontrol show job "${SLURM_JOB_ID:-0}" 2>/dev/null \
                                 | sed -n 's/^ *Command=\([^ ]*\).*/\1/p')}
script=${script:-$0}
resources=()
[ -n "${SLURM_JOB_NUM_NODES:-}" ] && resources+=(--nodes="$SLURM_JOB_NUM_NODES")
[ -n "${SLURM_NTASKS:-}" ] && resources+=(--ntasks="$SLURM_NTASKS")
[ -n "${SLURM_JOB_PARTITION:-}" ] && resources+=(--partition="$SLURM_JOB_PARTITION")
[ -n "${SLURM_JOB_ACCOUNT:-}" ] && resources+=(--account="$SLURM_JOB_ACCOUNT")
limit=$(squeue -h -j "${SLURM_JOB_ID:-0}" -o %l 2>/dev/null || true)
[ -n "$limit" ] && resources+=(--time="$limit")
[ -n "${SLURM_JOB_ID:-}" ] && resources+=(--dependency="afterany:$SLURM_JOB_ID")
say "stopped at step $after with a checkpoint; resubmitting $script (job $((job_number + 1)))"
MPISPH_JOB_NUMBER=$((job_number + 1)) MPISPH_SBATCH_SCRIPT=$script \
    sbatch --export=ALL "${resources[@]}" "$script" "$case_file" "$outdir" "$@"
