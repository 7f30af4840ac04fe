"""Throughput benchmark on the Taylor-Green vortex, 2D and 3D.

    mpirun -n R python -m mpisph.bench [--sizes N ...] [--dim 2|3] [--steps S]
                                       [--repeat K] [--json FILE] [PETSc options]
    python -m mpisph.bench --scaling-report ONE_RANK.json TWO_RANKS.json ...

Each size builds a ``Simulation`` of runs/taylor_green.toml (2D) or
runs/taylor_green_3d.toml (3D) whose box is the case's (cubic) box tiled m
times per axis, with ``round(N^(1/d))`` particles per axis: the spacing stays
near the case's, so dt, h and the neighbour count per particle are the
validated case's at every size.  It runs ``--warmup`` steps (default
``WARMUP_STEPS``, 30: long enough for the particles to leave their initial lattice,
whose solve is not a run's), then ``--steps`` measured steps (set-up, the warm-up
and the snapshots are not measured; the window runs from the end of the last
warm-up step's work to the end of the last step's work, ``Timers.mark_step``).
``--repeat K`` keeps the fastest of K runs.

Reported per size: particles, ranks, wall seconds per step (slowest rank) and
CPU seconds per step (the busiest rank: less sensitive to other jobs on shared
cores, but it counts MPI's busy waiting), particle-steps per second per rank,
the time per phase (``timing.PHASES`` and ``other``, each the maximum over
ranks, and its share of their sum; in wall and in CPU seconds), KSP
iterations per step, and the peak resident memory summed over ranks per
particle (``ru_maxrss``, its high-water mark reset before each run through
/proc/self/clear_refs where Linux allows it, after returning free heap memory
with malloc_trim; the resident set before the run is reported too, as
``baseline``, and (peak - baseline) / N as the incremental memory per
particle).  With ``--repeat``, memory figures are the largest over the runs.  The JSON
and the printed table have the minor page faults per step, summed over ranks (the JSON
per phase too; ``minor_faults_per_step``: pages touched first since they were mapped;
the AMD kind's virtual machine takes 3.7 us for each).

``--two-phase`` measures the Rayleigh-Taylor case instead (or, with ``--dim``, as
well): runs/rayleigh_taylor.toml with its spacing refined to each size (a box with
walls and an interface cannot be tiled): CG + BoomerAMG, the Xu shift, the
level-set correction and the mass redistribution every step.

``--per-rank`` reads each size as particles per rank (N = size x ranks), for
weak scaling.

``--scaling-report`` reads the JSON of runs at different rank counts (the
fastest of several files of one configuration) and prints the parallel
efficiency T1 / (R T_R) and the halo share at R ranks; runs made with
``--per-rank`` go into a weak-scaling table instead, whose efficiency is the
particle-steps a second a rank at R ranks over those at one rank.
"""
from __future__ import annotations

import argparse
import ctypes
import gc
import json
import math
import os
import platform
import resource
import sys
from pathlib import Path

import numpy as np

from ._deps import blas_threads
from .errors import CaseError, MpisphError, OutputError
from .parallel import temporary_directory
from .timing import OTHER, PHASES, fractions, max_over_ranks

PROG = "mpisph.bench"
"""The name that starts the benchmark's error lines (``mpisph.bench: error: ...``)."""
RUNS = Path(__file__).resolve().parent.parent / "runs"
TWO_PHASE = "two_phase"
CASE_FILES = {2: RUNS / "taylor_green.toml", 3: RUNS / "taylor_green_3d.toml",
              TWO_PHASE: RUNS / "rayleigh_taylor.toml"}
DEFAULT_SIZES = {2: (1e4, 1e5), 3: (3e4,), TWO_PHASE: (1e4, 1e5)}
WARMUP_STEPS = 30
"""Steps run before the measured ones (``--warmup``).  The case starts on a lattice, on
which BoomerAMG's hierarchy is the cheapest it will be: in 2D Taylor-Green (AMD kind,
session 25) its operator complexity is 1.35 for the first 6 steps, climbs as the
particles leave the lattice and stays at 2.0-2.2 from step 25 on (10^4, 400 steps), and
the solve of steps 31-40 takes 1.8x that of steps 2-6 at 10^5 (9.5 CG iterations
against 5.6); the rest of the step changes less.  One warm-up step, as before session
25, measured that first state instead of a run's (docs/performance-history.md,
fourteenth round)."""
MEASURED_STEPS = 18
"""Steps measured after the warm-up (``--steps``): a whole number of the set-up cycles
(``simulation.REORDER_EVERY``, 18: a reordering and set-up, then set-ups every up to 9
steps), so that the window holds a run's share of AMG set-ups.  With 5, as before
session 27, the window could fall between two set-ups and hold none."""
PHASE_COLUMNS = {"neighbour_search": "nbr", "halo_exchange": "halo", "operators": "ops",
                 "viscous_solve": "visc", "matrix_assembly": "asm", "amg_setup": "amg", "ksp_solve": "ksp",
                 "shifting": "shift", "output": "out", OTHER: "other"}


def tiled_lattice(case, n_target: float) -> tuple[list[str], dict]:
    """``--set`` overrides that tile the case's box to hold about ``n_target`` particles.

    Returns the overrides and a description (tiles per axis, spacing, box).
    """
    dim = case.dimension
    lower = np.asarray(case.domain.lower, dtype=np.float64)
    length = np.asarray(case.domain.upper, dtype=np.float64) - lower
    n_axis = max(1, round(float(n_target) ** (1.0 / dim)))
    # tiles of the base box per axis, so that the spacing stays near the case's
    tiles = max(1, round(n_axis * case.particles.spacing / float(length.max())))
    spacing = tiles * float(length.max()) / n_axis
    upper = lower + tiles * length
    overrides = [f"particles.spacing={spacing!r}",
                 "domain.upper=[" + ", ".join(repr(float(u)) for u in upper) + "]"]
    return overrides, {"tiles": tiles, "spacing": spacing, "upper": upper.tolist()}


def refined_lattice(case, n_target: float) -> tuple[list[str], dict]:
    """``--set`` overrides that fill the case's own box with about ``n_target``
    particles (walls and an interface cannot be tiled)."""
    length = np.asarray(case.domain.upper, dtype=np.float64) - np.asarray(case.domain.lower)
    spacing = float((np.prod(length) / float(n_target)) ** (1.0 / case.dimension))
    return [f"particles.spacing={spacing!r}"], {"tiles": 1, "spacing": spacing,
                                                "upper": list(map(float, case.domain.upper))}


def run_overrides(case, steps: int, warmup: int = WARMUP_STEPS) -> list[str]:
    """Overrides that stop after ``warmup`` plus ``steps`` steps and write no snapshots on
    the way."""
    total = warmup + steps
    out = [f"time.max_steps={total}", "output.every=0", "output.progress_seconds=1e9"]
    if case.time.dt is not None and case.time.dt * total > case.time.end:
        out.append(f"time.end={case.time.dt * (total + 1)!r}")
    return out


def _release_free_memory() -> None:
    """Give the C heap's free memory back to the OS (glibc), so that one run's
    leftovers do not count in the next run's baseline."""
    try:
        ctypes.CDLL(None).malloc_trim(0)
    except (OSError, AttributeError):
        pass


def _reset_peak_rss() -> bool:
    """Reset this process's resident-memory high-water mark (Linux >= 4.0)."""
    try:
        with open("/proc/self/clear_refs", "w") as stream:
            stream.write("5")
        return True
    except OSError:
        return False


def _current_rss_bytes() -> int:
    try:
        with open("/proc/self/statm") as stream:
            return int(stream.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")
    except (OSError, ValueError, IndexError):
        return 0


def _peak_rss_bytes() -> int:
    scale = 1 if sys.platform == "darwin" else 1024     # ru_maxrss is kB on Linux
    return int(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss) * scale


def measure(comm, PETSc, case_path: Path, n_target: float, steps: int, tile: bool = True,
            overrides: tuple[str, ...] = (), warmup: int = WARMUP_STEPS) -> dict:
    """Run one size (collective): ``warmup`` steps, then ``steps`` measured ones; return
    the measurements (the same on every rank).  ``overrides``: the user's ``--set``
    items, after the benchmark's own."""
    from mpi4py import MPI

    from .case import load_case
    from .simulation import Simulation

    base = load_case(str(case_path))
    lattice, layout = (tiled_lattice if tile else refined_lattice)(base, n_target)
    case = load_case(str(case_path),
                     lattice + run_overrides(base, steps, warmup) + list(overrides))
    with temporary_directory(comm, prefix="mpisph-bench-") as outdir:
        gc.collect()
        _release_free_memory()
        comm.barrier()
        reset = all(comm.allgather(_reset_peak_rss()))
        baseline = comm.allreduce(_current_rss_bytes(), op=MPI.SUM)
        load_before = os.getloadavg()[0]
        try:
            with open(os.devnull, "w") as quiet, \
                    Simulation(comm, case, outdir, PETSc, overwrite=True, out=quiet) as sim:
                sim.timers.step_marks = []
                sim.timers.track_cpu()
                sim.timers.track_faults()
                sim.run()
                first, last = warmup - 1, warmup + steps - 1    # step marks: ends of steps
                wall, seconds = sim.timers.window(first, last)
                cpu, cpu_seconds = sim.timers.cpu_window(first, last)
                faults, phase_faults = sim.timers.faults_window(first, last)
                marks = sim.timers.step_marks[first:last + 1]
                step_seconds = np.diff([mark[0] for mark in marks])
                its = sim.ksp_iterations[warmup:warmup + steps]
                setups = int(sum(sim.fresh_setups[warmup:warmup + steps]))
                n = sim.n_global
                rebuilds = sim.neighbourhood.rebuilds
            peak = comm.allreduce(_peak_rss_bytes(), op=MPI.SUM)
        finally:
            gc.collect()
    wall = comm.allreduce(wall, op=MPI.MAX)
    cpu = comm.allreduce(cpu, op=MPI.MAX)
    step_seconds = np.max(comm.allgather(step_seconds), axis=0)
    seconds = max_over_ranks(comm, seconds)
    cpu_seconds = max_over_ranks(comm, cpu_seconds)
    faults = comm.allreduce(faults, op=MPI.SUM)
    phase_faults = dict(zip(phase_faults, comm.allreduce(
        np.array(list(phase_faults.values()), dtype=np.float64), op=MPI.SUM)))
    return {
        "case": case.name,
        "dim": case.dimension,
        "particles": n,
        "ranks": comm.size,
        "steps": steps,
        "warmup_steps": warmup,
        "spacing": layout["spacing"],
        "tiles_per_axis": layout["tiles"],
        "domain_upper": layout["upper"],
        "seconds_per_step": wall / steps,
        # each measured step's (the slowest rank's): the machine's speed can change
        # within a run, and a slow spell shows as a run of slow steps (README, performance)
        "step_seconds": [float(t) for t in step_seconds],
        "cpu_seconds_per_step": cpu / steps,
        "particle_steps_per_second_per_rank": n * steps / wall / comm.size if wall > 0 else 0.0,
        "phase_seconds_per_step": {k: v / steps for k, v in seconds.items()},
        "phase_fractions": fractions(seconds),
        "phase_cpu_seconds_per_step": {k: v / steps for k, v in cpu_seconds.items()},
        "phase_cpu_fractions": fractions(cpu_seconds),
        "ksp_iterations_per_step": float(np.mean(its)) if its else 0.0,
        # the measured steps whose solve set up the AMG hierarchy afresh (ppe.PC_REUSE_STEPS)
        "amg_setups": setups,
        # pages touched for the first time since they were mapped, summed over ranks
        "minor_faults_per_step": faults / steps,
        "phase_minor_faults_per_step": {k: float(v) / steps for k, v in phase_faults.items()},
        "neighbour_rebuilds": rebuilds,
        "peak_rss_bytes": peak,
        "peak_rss_bytes_per_particle": peak / n,
        "baseline_rss_bytes": baseline,
        "incremental_rss_bytes_per_particle": (peak - baseline) / n,
        "peak_rss_reset": reset,
        "load_average": [load_before, os.getloadavg()[0]],
    }


def run_benchmark(comm, PETSc, sizes: dict[int, list[float]], steps: int, repeat: int = 1,
                  out=sys.stdout, overrides: tuple[str, ...] = (), per_rank: bool = False,
                  warmup: int = WARMUP_STEPS) -> dict:
    """Every (dim, size), the fastest of ``repeat`` runs each (collective); with
    ``per_rank`` a size is particles per rank (weak scaling)."""
    results = []
    for dim, dim_sizes in sizes.items():
        for size in dim_sizes:
            n_target = size * comm.size if per_rank else size
            runs = [measure(comm, PETSc, CASE_FILES[dim], n_target, steps,
                            tile=dim != TWO_PHASE, overrides=overrides, warmup=warmup)
                    for _ in range(repeat)]
            best = dict(min(runs, key=lambda r: r["seconds_per_step"]))
            best["particles_per_rank_target"] = size if per_rank else None
            best["repeats_seconds_per_step"] = [r["seconds_per_step"] for r in runs]
            best["repeats_cpu_seconds_per_step"] = [r["cpu_seconds_per_step"] for r in runs]
            # memory: the largest of the runs (a run may reuse an earlier one's heap)
            peak = max(runs, key=lambda r: r["peak_rss_bytes"])
            for key in ("peak_rss_bytes", "peak_rss_bytes_per_particle", "baseline_rss_bytes",
                        "incremental_rss_bytes_per_particle"):
                best[key] = peak[key]
            results.append(best)
            if comm.rank == 0 and out is not None:
                print(format_row(best), file=out, flush=True)
    return {
        "benchmark": "mpisph.bench",
        "ranks": comm.size,
        "host": platform.node(),
        "cpus": os.cpu_count(),
        "numpy": np.__version__,
        "petsc": ".".join(str(v) for v in PETSc.Sys.getVersion()),
        # malloc's transparent huge pages (_deps.exec_with_huge_pages) on or not
        "glibc_tunables": os.environ.get("GLIBC_TUNABLES", ""),
        # OpenBLAS's threads a rank (_deps.one_thread_per_rank; None: no OpenBLAS)
        "blas_threads": blas_threads(),
        "phases": {**PHASES, OTHER: "outside every phase"},
        "results": results,
    }


def table_header() -> str:
    phases = " ".join(f"{c:>5}" for c in PHASE_COLUMNS.values())
    return (f"{'case':<16} {'ranks':>5} {'particles':>10} {'s/step':>8} {'cpu s':>8} "
            f"{'p-steps/s/rank':>14} {'ksp/step':>8} {'B/particle':>10} {'faults/step':>11}  "
            f"{phases}   (% of step)")


def format_row(r: dict) -> str:
    shares = " ".join(f"{100 * r['phase_fractions'][k]:5.1f}" for k in PHASE_COLUMNS)
    return (f"{r['case']:<16} {r['ranks']:>5} {r['particles']:>10} {r['seconds_per_step']:>8.3f} "
            f"{r.get('cpu_seconds_per_step', float('nan')):>8.3f} "
            f"{r['particle_steps_per_second_per_rank']:>14.4g} {r['ksp_iterations_per_step']:>8.1f} "
            f"{r['peak_rss_bytes_per_particle']:>10.0f} "
            f"{r.get('minor_faults_per_step', float('nan')):>11.0f}  {shares}")


def markdown_table(results: list[dict], shares: str = "phase_fractions") -> str:
    """The results as a markdown table (for the README); phase shares from ``shares``
    (``phase_fractions``: wall time, ``phase_cpu_fractions``: CPU time)."""
    head = ["case", "N", "ranks", "s/step", "CPU s/step", "particle-steps/s/rank",
            "KSP its/step", "peak RSS B/particle", "(peak - baseline) B/particle", *[f"{c} %" for c in PHASE_COLUMNS.values()]]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in results:
        cells = [r["case"], str(r["particles"]), str(r["ranks"]), f"{r['seconds_per_step']:.3f}",
                 f"{r.get('cpu_seconds_per_step', float('nan')):.3f}",
                 f"{r['particle_steps_per_second_per_rank']:.3g}",
                 f"{r['ksp_iterations_per_step']:.1f}", f"{r['peak_rss_bytes_per_particle']:.0f}",
                 f"{r.get('incremental_rss_bytes_per_particle', float('nan')):.0f}",
                 *[f"{100 * r[shares][k]:.1f}" for k in PHASE_COLUMNS]]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


REPORT_KEYS = ("case", "particles", "ranks", "seconds_per_step",
               "particle_steps_per_second_per_rank", "phase_fractions", "ksp_iterations_per_step")
"""The keys of a result that ``scaling_report`` reads."""


def read_results(path: str) -> list[dict]:
    """The ``results`` of a ``--json`` file; OutputError naming the file (exit 4, as for
    an unreadable checkpoint) if it cannot be read or is not a benchmark's report."""
    try:
        with open(path) as stream:
            report = json.load(stream)
    except OSError as exc:
        raise OutputError(f"{path}: cannot read benchmark results: "
                          f"{exc.strerror or exc}") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise OutputError(f"{path}: cannot read benchmark results: not JSON ({exc})") from None
    results = report.get("results") if isinstance(report, dict) else None
    if not isinstance(results, list):
        raise OutputError(f"{path}: cannot read benchmark results: no 'results' list "
                          f"(not a file written by {PROG} --json)")
    for k, r in enumerate(results):
        missing = [key for key in REPORT_KEYS if not isinstance(r, dict) or key not in r]
        if missing or not isinstance(r["phase_fractions"], dict) \
                or "halo_exchange" not in r["phase_fractions"]:
            what = f"no {missing[0]!r}" if missing else "no phase_fractions.halo_exchange"
            raise OutputError(f"{path}: cannot read benchmark results: result {k} has {what}")
    return results


def scaling_report(paths: list[str]) -> str:
    """Parallel efficiency and halo share from bench JSON files at several rank counts.

    Strong scaling (runs of one N): T1 / (R T_R).  Weak scaling (``--per-rank`` runs
    of one size a rank): the particle-steps a second a rank at R ranks over those at
    one rank (N differs a little between rank counts: the lattice is rounded).  The
    efficiency is given from wall time and from CPU time (the busiest rank's, MPI's
    busy waiting included): on cores shared with other jobs the CPU figure is the
    steadier one.
    """
    strong: dict[tuple[str, int], dict[int, dict]] = {}
    weak: dict[tuple[str, float], dict[int, dict]] = {}
    for path in paths:
        for r in read_results(path):
            per_rank = r.get("particles_per_rank_target")
            group = (strong.setdefault((r["case"], r["particles"]), {}) if per_rank is None
                     else weak.setdefault((r["case"], per_rank), {}))
            known = group.get(r["ranks"])
            # several files of one configuration (repeats): keep the fastest
            if known is None or r["seconds_per_step"] < known["seconds_per_step"]:
                group[r["ranks"]] = r
    nan = float("nan")

    def rate(r: dict, cpu: bool) -> float:
        """Particle-steps a second a rank (of one N: T1 / (R T_R) as a ratio to 1 rank's)."""
        seconds = r.get("cpu_seconds_per_step", nan) if cpu else r["seconds_per_step"]
        return r["particles"] / (r["ranks"] * seconds)

    def rows(groups: dict, size) -> list[str]:
        out = []
        for (name, key), by_ranks in sorted(groups.items()):
            one = by_ranks.get(1)
            for ranks, r in sorted(by_ranks.items()):
                eff = rate(r, False) / rate(one, False) if one else nan
                eff_cpu = rate(r, True) / rate(one, True) if one else nan
                out.append(f"| {name} | {size(r)} | {ranks} | {r['seconds_per_step']:.3f} | "
                           f"{r.get('cpu_seconds_per_step', nan):.3f} | "
                           f"{r['particle_steps_per_second_per_rank']:.3g} | {eff:.2f} | "
                           f"{eff_cpu:.2f} | {100 * r['phase_fractions']['halo_exchange']:.1f} % | "
                           f"{r['ksp_iterations_per_step']:.1f} |")
        return out

    tail = ("| s/step | CPU s/step | particle-steps/s/rank | {} | efficiency, CPU "
            "| halo + migration share | KSP its/step |")
    rule = "|---|---|---|---|---|---|---|---|---|---|"
    lines = []
    if strong or not weak:
        lines += ["| case | N | ranks " + tail.format("efficiency T1/(R T_R), wall"), rule,
                  *rows(strong, lambda r: str(r["particles"]))]
    if weak:
        lines += ["", "weak scaling (--per-rank):", ""] if lines else []
        lines += ["| case | N (per rank) | ranks "
                  + tail.format("efficiency (rate a rank / 1 rank's), wall"), rule,
                  *rows(weak, lambda r: f"{r['particles']} ({r['particles'] / r['ranks']:.0f})")]
    return "\n".join(lines)


def _size(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a particle count: {text!r}") from None
    if not (math.isfinite(value) and value >= 1):
        raise argparse.ArgumentTypeError(f"not a particle count: {text!r}")
    return value


class _ArgumentParser(argparse.ArgumentParser):
    """argparse whose errors are raised (CaseError), for ``main`` to print once, from
    rank 0 (argparse prints its usage and the error on every rank)."""

    def error(self, message: str):
        raise CaseError(message)


def parse_arguments(argv: list[str]) -> tuple[argparse.Namespace, list[str]]:
    """Split argv into the benchmark's options and PETSc's; CaseError on misuse."""
    parser = _ArgumentParser(
        prog="python -m mpisph.bench",
        description="Taylor-Green throughput benchmark (run under mpirun for several ranks). "
                    "Unknown options starting with '-' go to PETSc (e.g. -log_view).")
    parser.add_argument("--sizes", nargs="+", type=_size, metavar="N",
                        help="particle counts (default: 1e4 1e5 in 2D, 3e4 in 3D); "
                             "with --sizes, --dim defaults to 2")
    parser.add_argument("--dim", type=int, choices=(2, 3), action="append",
                        help="dimension (repeatable; default: 2 and 3)")
    parser.add_argument("--two-phase", action="store_true",
                        help="also (with --dim: only that too) the two-phase Rayleigh-Taylor case "
                             "(runs/rayleigh_taylor.toml refined to each size: CG, shifting, "
                             "level-set correction, mass redistribution; default sizes 1e4 1e5)")
    parser.add_argument("--steps", type=int, default=MEASURED_STEPS,
                        help=f"measured steps (default {MEASURED_STEPS}: a whole number of the "
                             "AMG set-up cycles)")
    parser.add_argument("--warmup", type=int, default=WARMUP_STEPS, metavar="K",
                        help=f"steps run before the measured ones (default {WARMUP_STEPS}: "
                             "the particles have left their initial lattice, on which the "
                             "solve is cheaper than in the rest of a run)")
    parser.add_argument("--per-rank", action="store_true",
                        help="each size is particles per rank (weak scaling: N = size x ranks)")
    parser.add_argument("--repeat", type=int, default=1,
                        help="runs per size, the fastest is kept (default 1)")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                        help="a case-file override for every run, as for python -m mpisph "
                             "(repeatable; e.g. viscosity.scheme=implicit)")
    parser.add_argument("--json", metavar="FILE", help="write the results as JSON")
    parser.add_argument("--markdown", action="store_true", help="also print a markdown table")
    parser.add_argument("--scaling-report", nargs="+", metavar="JSON",
                        help="print the strong- (and, for --per-rank runs, weak-) scaling "
                             "tables of earlier --json files and exit")
    # PETSc's -help would otherwise be read as -h plus "elp"
    petsc_help = [w for w in argv if w == "-help"]
    args, rest = parser.parse_known_args([w for w in argv if w != "-help"])
    rest = petsc_help + rest
    if args.steps < 1 or args.repeat < 1 or args.warmup < 1:
        parser.error("--steps, --warmup and --repeat must be at least 1")
    unknown = [w for w in rest if w.startswith("--")]
    if unknown:
        parser.error(f"unknown option {unknown[0]} (PETSc options take one dash)")
    return args, rest


def check_sizes(sizes: dict, steps: int, ranks: int, overrides: tuple[str, ...] = (),
                per_rank: bool = False, warmup: int = WARMUP_STEPS) -> None:
    """Load every case the benchmark would run (as ``measure`` does, without building
    anything): a CaseError before the first run, naming ``--set`` for the user's own
    overrides and ``--sizes`` for what the benchmark derives from a size (the spacing
    and the box), so that a bad size or key is not found after minutes of runs."""
    from .case import load_case

    for dim, dim_sizes in sizes.items():
        base = load_case(str(CASE_FILES[dim]))
        if overrides:   # "--set: ..." is the user's; with the run's own stop, as measured
            load_case(str(CASE_FILES[dim]), run_overrides(base, steps, warmup) + list(overrides))
        for size in dim_sizes:
            lattice, _ = (tiled_lattice if dim != TWO_PHASE else refined_lattice)(
                base, size * ranks if per_rank else size)
            try:
                load_case(str(CASE_FILES[dim]),
                          lattice + run_overrides(base, steps, warmup) + list(overrides))
            except CaseError as err:
                reason = str(err).removeprefix("--set: ")
                keys = " and ".join(item.partition("=")[0] for item in lattice)
                per = f" a rank on {ranks} rank(s)" if per_rank else ""
                raise CaseError(f"--sizes {size:g}: no {base.name} case of {size:g} particles"
                                f"{per} ({keys} are set from the size): {reason}") from None


def json_refusal(path: str) -> str | None:
    """Why ``--json PATH`` could not be written after the runs (checked before them),
    or None."""
    if os.path.isdir(path):
        return f"{path}: cannot write --json results: a directory"
    if os.path.exists(path):
        return None if os.access(path, os.W_OK) else f"{path}: cannot write --json results: not writable"
    parent = os.path.dirname(os.path.abspath(path))
    if not os.path.isdir(parent):
        return f"{path}: cannot write --json results: no directory {parent}"
    if not os.access(parent, os.W_OK | os.X_OK):
        return f"{path}: cannot write --json results: {parent} is not writable"
    return None


def main(argv: list[str] | None = None) -> int:
    """The benchmark's command line.  Errors end it with one line ``mpisph.bench: error:``
    from rank 0 and mpisph's exit codes (errors.py): those of the command line before MPI
    starts as ``cli.early_error``; bad sizes, keys and --json paths before the first
    run, on every rank alike (no MPI_Abort); a failure during a run as ``python -m
    mpisph`` ends one."""
    from .cli import early_error

    argv = list(sys.argv[1:] if argv is None else argv)
    try:
        args, petsc_args = parse_arguments(argv)
        if args.scaling_report:
            print(scaling_report(args.scaling_report))
            return 0
    except MpisphError as err:
        return early_error(err, PROG)
    dims = args.dim or ([] if args.two_phase else [2] if args.sizes else [2, 3])
    if args.two_phase:
        dims = [*dims, TWO_PHASE]
    sizes = {d: list(args.sizes) if args.sizes else list(DEFAULT_SIZES[d]) for d in dims}

    from ._deps import init_petsc, mpi
    PETSc = init_petsc(petsc_args)
    comm = mpi().COMM_WORLD
    try:
        # collective: every rank loads the same cases; rank 0 alone writes the JSON
        check_sizes(sizes, args.steps, comm.size, tuple(args.set), args.per_rank, args.warmup)
        refusal = comm.bcast(json_refusal(args.json) if args.json and comm.rank == 0
                             else None, root=0)
        if refusal is not None:
            raise OutputError(refusal)
        if comm.rank == 0:
            print(table_header(), flush=True)
        report = run_benchmark(comm, PETSc, sizes, args.steps, args.repeat,
                               overrides=tuple(args.set), per_rank=args.per_rank,
                               warmup=args.warmup)
    except MpisphError as err:
        if getattr(err, "collective", True):
            if comm.rank == 0:
                print(f"{PROG}: error: {err}", file=sys.stderr, flush=True)
            return err.exit_code
        # on this rank alone: the others may be waiting in a collective
        print(f"{PROG}: error: rank {comm.rank}: {err}", file=sys.stderr, flush=True)
        comm.Abort(err.exit_code)
        return err.exit_code
    except Exception as err:
        # a failure on some ranks only would leave the others waiting in a collective
        first = str(err).splitlines()[0] if str(err) else ""
        print(f"{PROG}: error: rank {comm.rank}: internal error: {type(err).__name__}: {first}",
              file=sys.stderr, flush=True)
        comm.Abort(1)
        return 1
    report["command_line"] = " ".join(["python", "-m", "mpisph.bench", *(argv or sys.argv[1:])])
    if comm.rank == 0:
        if args.markdown:
            print("\nphase shares of wall time:\n" + markdown_table(report["results"]))
            print("\nphase shares of CPU time:\n"
                  + markdown_table(report["results"], "phase_cpu_fractions"))
        if args.json:
            try:
                with open(args.json, "w") as stream:
                    json.dump(report, stream, indent=2)
                    stream.write("\n")
            except OSError as exc:   # checked before the runs: a full disk, a race
                print(f"{PROG}: error: {args.json}: cannot write --json results: "
                      f"{exc.strerror or exc} (the table above has the results)",
                      file=sys.stderr, flush=True)
                return OutputError.exit_code
    return 0


if __name__ == "__main__":
    from ._deps import exec_with_huge_pages
    exec_with_huge_pages()   # as python -m mpisph does: the benchmark measures what runs
    sys.exit(main())
