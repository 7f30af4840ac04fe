"""Reversed-vortex metrics for several reversal times T (800 steps each, reversal at 400).

    .venv/bin/python runs/reversed_vortex_study.py --dx 0.02 --times 0.5 1 2
    mpirun -n 2 .venv/bin/python runs/reversed_vortex_study.py --dx 0.01

Prints a markdown table: misclassified fraction, area error, max |V_n - 1| per variant and T.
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

CASE = os.path.join(os.path.dirname(os.path.abspath(__file__)), "reversed_vortex.toml")
VARIANTS = [
    ("no correction", ["shifting.enabled=false", "interface.correction=false", "interface.redistribute_mass=false"]),
    ("Xu shifting", ["interface.correction=false", "interface.redistribute_mass=false"]),
    ("Xu + level set", ["interface.redistribute_mass=false"]),
    ("Xu + level set + redistribution", []),
]


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--dx", type=float, default=0.01)
    parser.add_argument("--times", type=float, nargs="+", default=[0.5, 1.0, 2.0])
    args = parser.parse_args()
    rows = []
    for T in args.times:
        for label, overrides in VARIANTS:
            case = load_case(CASE, [f"particles.spacing={args.dx}", f"time.end={T}",
                                    f"time.dt={T / 800}", "output.every=0", *overrides])
            with temporary_directory(comm) as outdir:
                try:
                    with Simulation(comm, case, outdir, PETSc, overwrite=True,
                                    out=io.StringIO()) as sim:
                        m = sim.run()["metrics"]
                    rows.append(f"| {T:g} | {label} | {100 * m['misclassified_fraction']:.3f}% | "
                                f"{100 * m['area_error']:.3f}% | {m['max_volume_deviation']:.2e} |")
                except MpisphError as err:
                    rows.append(f"| {T:g} | {label} | failed: {str(err)[:70]} | | |")
            if comm.rank == 0:
                print(rows[-1], file=sys.stderr, flush=True)
    if comm.rank == 0:
        print(f"dx = {args.dx}, 800 steps, reversal at step 400, {comm.size} rank(s)\n")
        print("| T | variant | misclassified | area error | max \\|V_n - 1\\| |")
        print("| --- | --- | --- | --- | --- |")
        print("\n".join(rows))


if __name__ == "__main__":
    main()
