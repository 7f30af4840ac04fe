"""Command line: ``python -m mpisph CASE.toml [-o OUTDIR] [--set KEY=VALUE ...] [PETSc options]``.

Options mpisph does not know that start with '-' go to PETSc's options
database (with their value, when the next word is not an option), so
``-ksp_monitor``, ``-ksp_rtol 1e-12`` or ``-log_view`` act on the pressure
solve and override the case file's [solver] table.

Errors end the run with one line on rank 0 and an exit code by kind
(errors.py): collective errors (raised on every rank alike) exit normally;
an error on some ranks only prints that rank's line and calls MPI_Abort, so no
rank is left waiting in a collective.
"""
from __future__ import annotations

import difflib
import os
import shlex
import sys
import traceback

from .errors import CaseError, MpisphError

USAGE = """usage: python -m mpisph CASE.toml [-o OUTDIR] [--set KEY=VALUE ...] [--overwrite] [--check] [PETSc options]
       python -m mpisph [CASE.toml] --restart FILE|latest [-o OUTDIR] [--set KEY=VALUE ...] [--check]
       mpirun -n N python -m mpisph CASE.toml ...

Run an incompressible SPH (ISPH) case described by a TOML case file.

arguments:
  CASE.toml             the case file (see the README, "Case file reference")

options:
  -o, --output OUTDIR   output directory (default: out/<case name>)
  --set KEY=VALUE       override a case key, VALUE parsed as TOML (repeatable),
                        e.g. --set time.end=0.1 --set shifting.enabled=false
  --overwrite           replace the run files of an existing output directory
  --check               do all a run does before its first step (validate the
                        case, build and decompose the particles on these ranks,
                        check memory, solver options and OUTDIR), print what the
                        run would be (particles a rank, dt and its limits, steps,
                        snapshots, memory) and exit; writes nothing.  With
                        --restart: read the checkpoint and repartition it on
                        these ranks, and say what the restart would remove
  --restart FILE|latest continue a run from a checkpoint (OUTDIR/checkpoints/
                        step_NNNNNNN.h5, or the newest one of OUTDIR), on any
                        number of ranks, appending to OUTDIR (for FILE: the
                        checkpoint's own run directory unless -o is given);
                        without CASE.toml the checkpoint's case is used
  -h, --help            show this help and exit
  --version             print the mpisph version and exit

Signals: SIGTERM, SIGINT or SIGUSR1 stop the run at the end of the current step
with a checkpoint and exit 0; so does run.wall_limit = "HH:MM:SS". Under mpirun
send SIGUSR1 (mpirun forwards it; on SIGTERM it kills the ranks within 2 s and
exits 1) or use runs/slurm/mpirun-graceful.

PETSc options: any other option starting with '-' goes to PETSc and acts on the
pressure solve, overriding the case file's [solver] table (the command line
wins), e.g. -ksp_monitor, -ksp_type cg, -ksp_rtol 1e-12,
-pc_hypre_boomeramg_strong_threshold 0.5, -log_view.

exit codes: 0 done or stopped with a checkpoint, 1 internal error, 2 bad case file
or command line, 3 numerical failure (NaN, diverging solver, dt below its floor,
a particle through a wall), 4 output error (unwritable, full disk), 5 unusable rank
count, 130 interrupted twice; under mpirun a rank killed by signal N: 128 + N.
"""

INTERRUPTED = 130
"""Exit code of a second Ctrl-C (128 + SIGINT), after which no checkpoint is written."""

MPISPH_OPTIONS = ["--output", "--set", "--overwrite", "--restart", "--check", "--help",
                  "--version"]


class Arguments:
    def __init__(self):
        self.case: str | None = None
        self.output: str | None = None
        self.overrides: list[str] = []
        self.overwrite = False
        self.restart: str | None = None
        self.check = False
        self.help = False
        self.version = False
        self.petsc: list[str] = []


def _takes_value(word: str | None) -> bool:
    """Whether the word after a PETSc option is its value (not an option, not the case)."""
    if word is None or word.endswith(".toml"):
        return False
    if word.startswith("-"):
        try:
            float(word)          # a negative number is a value
            return True
        except ValueError:
            return False
    return True


def parse_arguments(argv: list[str]) -> Arguments:
    """Split argv into mpisph's options and PETSc's; raise CaseError on misuse."""
    args = Arguments()
    k = 0
    while k < len(argv):
        word = argv[k]
        nxt = argv[k + 1] if k + 1 < len(argv) else None
        name, _, inline = word.partition("=") if word.startswith("--") else (word, "", "")
        if word in ("-h", "--help"):
            args.help = True
        elif word == "--version":
            args.version = True
        elif word == "--overwrite":
            args.overwrite = True
        elif word == "--check":
            args.check = True
        elif name in ("-o", "--output") or word == "-o":
            value = inline or nxt
            if not value or (not inline and value.startswith("-")):
                raise CaseError(f"{name} needs a directory")
            args.output = value
            k += 0 if inline else 1
        elif name == "--restart":
            value = inline or nxt
            if not value or (not inline and value.startswith("-")):
                raise CaseError("--restart needs a checkpoint file or 'latest'")
            args.restart = value
            k += 0 if inline else 1
        elif name == "--set":
            value = inline or nxt
            if value is None:
                raise CaseError("--set needs KEY=VALUE")
            args.overrides.append(value)
            k += 0 if inline else 1
        elif word.startswith("--"):
            close = difflib.get_close_matches(name, MPISPH_OPTIONS, n=1)
            hint = f" (did you mean {close[0]}?)" if close else ""
            raise CaseError(f"unknown option {name}{hint}; PETSc options take one dash")
        elif word.startswith("-") and len(word) > 1:
            args.petsc.append(word)
            if _takes_value(nxt):
                args.petsc.append(nxt)
                k += 1
        elif args.case is None:
            args.case = word
        else:
            raise CaseError(f"unexpected argument {word!r}: one case file only")
        k += 1
    if args.case is None and not (args.help or args.version or args.restart):
        raise CaseError("no case file given (usage: python -m mpisph CASE.toml; --help for more)")
    if args.restart and args.overwrite:
        raise CaseError("--restart continues a run, --overwrite replaces it: give one of them")
    if args.restart == "latest" and args.case is None and args.output is None:
        raise CaseError("--restart latest needs the case file or -o OUTDIR to find the run")
    return args


def _print_error(message: str) -> None:
    print(f"mpisph: error: {message}", file=sys.stderr, flush=True)


LAUNCHER_RANK_VARIABLES = ("OMPI_COMM_WORLD_RANK", "PMI_RANK", "PMIX_RANK", "SLURM_PROCID")
"""Where Open MPI's mpirun, MPICH's mpiexec (hydra), PMIx launchers and srun put this
process's rank, read before MPI starts."""


def launcher_rank() -> int:
    """This process's rank as its launcher gives it (0 outside a launcher)."""
    for name in LAUNCHER_RANK_VARIABLES:
        value = os.environ.get(name, "").strip()
        if value.isdigit():
            return int(value)
    return 0


def early_error(err: MpisphError, prog: str = "mpisph") -> int:
    """Report an error found before MPI starts (in argv) and return this rank's exit code.

    Every rank parses the same argv and fails alike; rank 0 prints the line and exits
    with the error's code, the other ranks print nothing and exit 0, leaving the job's
    status to rank 0.  Were they to exit nonzero, mpirun would end the job, rank 0
    included, as soon as the first of them did: a rank 0 slower to start (a loaded
    machine) was killed before it printed, about 1 run in 10 on 3 ranks.  A rank
    exiting 0 before MPI starts ends nothing, so rank 0 always prints, however late,
    and mpirun's (or srun's) exit status is still rank 0's code."""
    if launcher_rank() != 0:
        return 0
    print(f"{prog}: error: {err}", file=sys.stderr, flush=True)
    return err.exit_code


def command() -> int:
    """The ``mpisph`` command: ``main`` in a process with malloc's huge pages
    (``_deps.exec_with_huge_pages``)."""
    from ._deps import exec_with_huge_pages
    exec_with_huge_pages()
    return main()


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    try:
        args = parse_arguments(argv)
    except CaseError as err:
        return early_error(err)
    if args.help:
        print(USAGE)
        return 0
    if args.version:
        from . import __version__
        print(f"mpisph {__version__}")
        return 0

    from ._deps import MissingDependency, init_petsc, mpi
    try:
        PETSc = init_petsc(args.petsc)
        MPI = mpi()
    except MissingDependency as err:
        _print_error(str(err))
        return 1
    comm = MPI.COMM_WORLD
    try:
        return _run(comm, PETSc, args, argv)
    except MpisphError as err:
        if getattr(err, "collective", True):
            if comm.rank == 0:
                _print_error(str(err))
            return err.exit_code
        _print_error(f"rank {comm.rank}: {err}")
        comm.Abort(err.exit_code)
    except KeyboardInterrupt:
        _print_error(f"rank {comm.rank}: interrupted")
        comm.Abort(INTERRUPTED)
    except Exception as err:  # a bug or an unforeseen fault on this rank only
        if os.environ.get("MPISPH_DEBUG"):
            traceback.print_exc()
        first = str(err).splitlines()[0] if str(err) else ""
        _print_error(f"rank {comm.rank}: internal error: {type(err).__name__}: {first} "
                     f"(set MPISPH_DEBUG=1 for the traceback)")
        comm.Abort(1)
    return 1


def _collective_case(comm, load):
    """``load()`` on rank 0 first, so that a broken case gives one message; then on all."""
    error = None
    if comm.rank == 0:
        try:
            load()
        except CaseError as err:
            error = str(err)
    error = comm.bcast(error, root=0)
    if error is not None:
        raise CaseError(error)
    return load()


def _open_restart(comm, args: Arguments, case, announce: bool = True):
    """(checkpoint, case, outdir) of ``--restart``; the case from the checkpoint if none given.
    ``announce``: say on rank 0 which checkpoint the run continues from."""
    from . import checkpoint
    from .case import parse_case

    outdir = args.output
    if outdir is None and case is not None and args.restart == "latest":
        outdir = os.path.join("out", case.name)
    path, error = None, None
    if comm.rank == 0:
        try:
            path = checkpoint.resolve(args.restart, outdir)
        except CaseError as err:
            error = str(err)
    path, error = comm.bcast((path, error), root=0)
    if error is not None:
        raise CaseError(error)
    outdir = outdir or checkpoint.run_directory(path)
    ckpt = checkpoint.Checkpoint.open(comm, path)
    if case is None:
        overrides = [*ckpt.attrs["case_overrides"], *args.overrides]
        case = _collective_case(comm, lambda: parse_case(ckpt.case_text,
                                                         checkpoint.recorded_case_path(ckpt.attrs),
                                                         overrides))
    ckpt.check_case(case)
    if announce and comm.rank == 0:
        print(f"mpisph: restarting from {path}: step {ckpt.step}, t = {ckpt.time:.6g}, written on "
              f"{ckpt.ranks} rank(s), continuing on {comm.size} ({ckpt.reading(comm.size)})",
              flush=True)
    return ckpt, case, outdir


def _run(comm, PETSc, args: Arguments, argv: list[str]) -> int:
    from . import checkpoint
    from .case import load_case
    from .simulation import Simulation

    case = None
    if args.case is not None:
        case = _collective_case(comm, lambda: load_case(args.case, args.overrides))
    restart = None
    if args.restart is not None:
        restart, case, outdir = _open_restart(comm, args, case, announce=not args.check)
    else:
        outdir = args.output or os.path.join("out", case.name)
    if args.check:
        from .check import run_check
        return run_check(comm, PETSc, case, outdir, args.overwrite, sys.stdout, restart)
    command_line = " ".join(shlex.quote(a) for a in ["python", "-m", "mpisph", *argv])
    stop = checkpoint.StopRequest()    # SIGTERM, SIGINT, SIGUSR1: checkpoint and stop
    with stop.catching(), Simulation(comm, case, outdir, PETSc, overwrite=args.overwrite,
                                     command_line=command_line, restart=restart,
                                     stop=stop) as sim:
        summary = sim.run()
    if isinstance(summary, checkpoint.Stopped):
        if comm.rank == 0:
            print(summary.message(), flush=True)
        return 0
    if comm.rank == 0:
        figures = ", ".join(f"{k} = {v:.4g}" for k, v in summary["metrics"].items()
                            if isinstance(v, float))
        print(f"mpisph: {case.name} done: {summary['steps']} steps, {summary['particles']} particles, "
              f"{summary['wall_seconds']:.1f} s on {comm.size} rank(s); outputs in {outdir}"
              + (f"\n  {figures}" if figures else ""), flush=True)
    return 0
