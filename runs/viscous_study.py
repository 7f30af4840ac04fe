"""Explicit against implicit viscosity on Taylor-Green (Re = 100) in the unit box.

    OMP_NUM_THREADS=1 .venv/bin/python runs/viscous_study.py [--sides 100 200 316] [--end 0.1]

For each lattice (sides x sides particles, h = dx) both schemes run to t = end: the
explicit step at min(CFL 0.125 dx / U, 0.125 h^2 / nu) (the viscous limit binds below
dx = 1/100), the implicit one at the CFL step alone.  Prints, per run, the step, the
steps, CPU seconds a step, simulated time per CPU second, the velocity's relative L2
error against the exact decay and the decay rate's error (README, implicit viscosity).
"""
from __future__ import annotations

import argparse
import io
import json
import sys
import tempfile
import time
from pathlib import Path

RUNS = Path(__file__).resolve().parent
sys.path.insert(0, str(RUNS.parent))

from mpisph._deps import init_petsc, mpi  # noqa: E402
from mpisph.case import load_case  # noqa: E402
from mpisph.simulation import Simulation  # noqa: E402

CFL = 0.125       # the case file's dt = 0.0025 at dx = 0.02
NU = 0.01
U = 1.0


def run(comm, PETSc, side: int, scheme: str, end: float) -> dict:
    dx = 1.0 / side
    dt = CFL * dx / U if scheme == "implicit" else min(CFL * dx / U, 0.125 * dx * dx / NU)
    steps = max(1, round(end / dt))
    dt = end / steps
    case = load_case(str(RUNS / "taylor_green.toml"), [
        f"particles.spacing={dx!r}", f"time.dt={dt!r}", f"time.end={end!r}",
        f"viscosity.scheme={scheme}", "output.every=0", "output.progress_seconds=1e9"])
    with tempfile.TemporaryDirectory() as out:
        with Simulation(comm, case, out, PETSc, overwrite=True, out=io.StringIO()) as sim:
            cpu = time.process_time()
            summary = sim.run()
            cpu = time.process_time() - cpu
    m = summary["metrics"]
    return {"side": side, "particles": summary["particles"], "scheme": scheme, "dt_over_dx": dt / dx,
            "steps": summary["steps"], "cpu_seconds_per_step": cpu / summary["steps"],
            "simulated_time_per_cpu_second": end / cpu,
            "velocity_l2_error": m["velocity_l2_error"],
            "decay_rate_relative_error": m["decay_rate_relative_error"]}


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sides", type=int, nargs="+", default=[100, 200, 316])
    parser.add_argument("--end", type=float, default=0.1)
    parser.add_argument("--json", help="write the rows as JSON")
    args = parser.parse_args(argv)
    PETSc = init_petsc([])
    comm = mpi().COMM_WORLD
    rows = []
    print("| particles | scheme | dt / dx | steps | CPU s a step | simulated time per CPU s "
          "| velocity L2 error | decay-rate error |")
    print("| --- | --- | --- | --- | --- | --- | --- | --- |")
    for side in args.sides:
        for scheme in ("explicit", "implicit"):
            r = run(comm, PETSc, side, scheme, args.end)
            rows.append(r)
            print(f"| {r['particles']} | {scheme} | {r['dt_over_dx']:.4f} | {r['steps']} "
                  f"| {r['cpu_seconds_per_step']:.4f} | {r['simulated_time_per_cpu_second']:.3e} "
                  f"| {100 * r['velocity_l2_error']:.3f}% "
                  f"| {100 * r['decay_rate_relative_error']:.3f}% |", flush=True)
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
