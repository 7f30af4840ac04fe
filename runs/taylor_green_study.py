"""Taylor-Green (Re = 100) accuracy study: prints the README's tables.

    .venv/bin/python runs/taylor_green_study.py                  # both tables, serial
    .venv/bin/python runs/taylor_green_study.py --table long     # the t = 2 shifting table
    mpirun -n 2 .venv/bin/python runs/taylor_green_study.py --table short

``short``: resolution, time step, C and lattice variants to t = 1 (about 5 minutes);
``long``: the shifting variants to t = 2 at dx = 1/50 (800 steps each, about 10 minutes):
Xu, Xu + gradient correction, Xu + Laplacian correction, Fickian, Fickian + gradient
correction, no shifting, with the closest particle approach over the run
(``min_distance_over_dx``).
"""
import argparse
import io
import os
import sys

from mpisph._deps import init_petsc, mpi

PETSc = init_petsc([])
comm = mpi().COMM_WORLD

from mpisph.case import load_case          # noqa: E402  (after PETSc's init)
from mpisph.errors import MpisphError      # noqa: E402
from mpisph.parallel import temporary_directory   # noqa: E402
from mpisph.simulation import Simulation   # noqa: E402

CASE = os.path.join(os.path.dirname(os.path.abspath(__file__)), "taylor_green.toml")
SHORT = [
    ("dx = 1/50, dt = 0.0025, C = 0.1 (the case as shipped)", []),
    ("same, dt = 0.005 (CFL 0.25)", ["time.dt=0.005"]),
    ("same, C = 0.04", ["shifting.coefficient=0.04"]),
    ("same, cell-centred lattice", ["particles.lattice_offset=0.5"]),
    ("dx = 1/50, no shifting, to t = 0.2", ["shifting.enabled=false", "time.end=0.2"]),
    ("dx = 1/50, to t = 0.2", ["time.end=0.2"]),
    ("dx = 1/100, dt = 0.00125, to t = 0.2", ["particles.spacing=0.01", "time.dt=0.00125", "time.end=0.2"]),
]
GC = "consistency.gradient_correction=true"
FICKIAN = 'shifting.kind="fickian"'
LONG = [
    ("Xu, C = 0.1 (the paper's shift)", ["time.end=2"]),
    ("Xu + gradient correction", ["time.end=2", GC]),
    ("Xu + Laplacian correction", ["time.end=2", "consistency.laplacian_correction=true"]),
    ("Fickian, A = 0.5 (the default)", ["time.end=2", FICKIAN]),
    ("Fickian + gradient correction", ["time.end=2", FICKIAN, GC]),
    ("no shifting", ["time.end=2", "shifting.enabled=false"]),
]


def run(label: str, overrides: list[str]) -> dict | str:
    case = load_case(CASE, ["output.every=0", *overrides])
    with temporary_directory(comm) as outdir:
        try:
            with Simulation(comm, case, outdir, PETSc, overwrite=True, out=io.StringIO()) as sim:
                return sim.run()
        except MpisphError as err:
            return str(err)


def table(header: list[str], variants, cells, failed_width: int) -> list[str]:
    """A markdown table: one run per variant, its row ``cells(summary)`` after the
    label (or the failure's message); each row is echoed to stderr as it comes."""
    rows = ["| " + " | ".join(header) + " |", "|" + " --- |" * len(header)]
    for label, overrides in variants:
        s = run(label, overrides)
        if isinstance(s, str):
            rows.append(f"| {label} | failed: {s[:failed_width]} |" + " |" * (len(header) - 2))
        else:
            rows.append(f"| {label} | " + " | ".join(cells(s)) + " |")
        if comm.rank == 0:
            print(rows[-1], file=sys.stderr, flush=True)
    return rows


def errors(m: dict) -> list[str]:
    return [f"{100 * m['velocity_l2_error']:.2f}%", f"{100 * m['velocity_linf_error']:.2f}%",
            f"{100 * m['decay_rate_relative_error']:.2f}%"]


def short_table() -> list[str]:
    return table(["variant", "t", "L2 velocity error", "Linf", "decay-rate error", "KSP its/step"],
                 SHORT, lambda s: [f"{s['time']:.2g}", *errors(s["metrics"]),
                                   f"{s['ksp_iterations_mean']:.1f}"], 60)


def long_table() -> list[str]:
    return table(["shifting (dx = 1/50, dt = 0.0025, to t = 2)", "L2 velocity error", "Linf",
                  "decay-rate error", "min distance / dx", "KSP its/step", "wall (s)"],
                 LONG, lambda s: [*errors(s["metrics"]), f"{s['metrics']['min_distance_over_dx']:.3f}",
                                  f"{s['ksp_iterations_mean']:.1f}", f"{s['wall_seconds']:.0f}"], 120)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--table", choices=("short", "long", "all"), default="all")
    args = parser.parse_args()
    tables = []
    if args.table in ("short", "all"):
        tables.append(short_table())
    if args.table in ("long", "all"):
        tables.append(long_table())
    if comm.rank == 0:
        print("\n\n".join("\n".join(t) for t in tables))


if __name__ == "__main__":
    main()
