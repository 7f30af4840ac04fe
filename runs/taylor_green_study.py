"""Taylor-Green (Re = 100) accuracy study: prints the README's table.

    .venv/bin/python runs/taylor_green_study.py            # serial, about 5 minutes
    mpirun -n 2 .venv/bin/python runs/taylor_green_study.py
"""
import io
import os
import sys
import tempfile

from mpisph._deps import init_petsc, mpi

PETSc = init_petsc([])
comm = mpi().COMM_WORLD

from mpisph.case import load_case          # noqa: E402  (after PETSc's init)
from mpisph.errors import MpisphError      # noqa: E402
from mpisph.simulation import Simulation   # noqa: E402

CASE = os.path.join(os.path.dirname(os.path.abspath(__file__)), "taylor_green.toml")
VARIANTS = [
    ("dx = 1/50, dt = 0.0025, C = 0.1 (the case as shipped)", []),
    ("same, dt = 0.005 (CFL 0.25)", ["time.dt=0.005"]),
    ("same, C = 0.04", ["shifting.coefficient=0.04"]),
    ("same, cell-centred lattice", ["particles.lattice_offset=0.5"]),
    ("dx = 1/50, no shifting, to t = 0.2", ["shifting.enabled=false", "time.end=0.2"]),
    ("dx = 1/50, to t = 0.2", ["time.end=0.2"]),
    ("dx = 1/100, dt = 0.00125, to t = 0.2", ["particles.spacing=0.01", "time.dt=0.00125", "time.end=0.2"]),
]


def main() -> None:
    rows = []
    for label, overrides in VARIANTS:
        outdir = comm.bcast(tempfile.mkdtemp() if comm.rank == 0 else None)
        case = load_case(CASE, ["output.every=0", *overrides])
        try:
            with Simulation(comm, case, outdir, PETSc, overwrite=True, out=io.StringIO()) as sim:
                s = sim.run()
            m = s["metrics"]
            rows.append(f"| {label} | {s['time']:.2g} | {100 * m['velocity_l2_error']:.2f}% | "
                        f"{100 * m['velocity_linf_error']:.2f}% | "
                        f"{100 * m['decay_rate_relative_error']:.2f}% | {s['ksp_iterations_mean']:.1f} |")
        except MpisphError as err:
            rows.append(f"| {label} | - | failed: {str(err)[:60]} | | | |")
        if comm.rank == 0:
            print(rows[-1], file=sys.stderr, flush=True)
    if comm.rank == 0:
        print("| variant | t | L2 velocity error | Linf | decay-rate error | KSP its/step |")
        print("| --- | --- | --- | --- | --- | --- |")
        print("\n".join(rows))


if __name__ == "__main__":
    main()
