"""Where a step's change of velocity comes from: viscous + body force, pressure, Taylor
correction (a diagnostic for runaway particles; README, dam break with no-slip walls).

    .venv/bin/python runs/velocity_budget.py runs/dam_break.toml -o out/budget \\
        --set 'walls.lower=["noslip", "noslip"]' --set 'walls.upper=["noslip", "noslip"]'

Runs the case on one process, as ``python -m mpisph`` would, and writes OUTDIR/budget.csv,
a row a step: the fastest particle (id, phase, position, speed) and its three parts of
v^{n+1} - v^n, the toe (the heavy phase's particle of largest first coordinate: id,
position, velocity), and the work of each part, sum_i m_i v_i^{n+1/2} . dv_i, over the
heavy phase's particles within 1.5 dx of the lower wall of axis 1 and over all particles.
The parts are taken by wrapping three functions of the step (``integrator``'s predicted
velocity, ``operators.pressure_acceleration`` and ``shifting.taylor_correct``), so the
run is the plain one, step for step.
"""
from __future__ import annotations

import argparse
import csv
import io
import os
import sys

import numpy as np

from mpisph._deps import init_petsc, mpi
from mpisph import integrator, simulation, shifting
from mpisph import operators as ops
from mpisph.case import load_case

COLUMNS = ("step", "dt", "fast_id", "fast_phase", "fast_x", "fast_y", "fast_speed",
           "fast_dv_viscous_x", "fast_dv_pressure_x", "fast_dv_taylor_x",
           "toe_id", "toe_x", "toe_y", "toe_u", "toe_v",
           "floor_work_viscous", "floor_work_pressure", "floor_work_taylor",
           "work_viscous", "work_pressure", "work_taylor")


def instrument(rows: list, heavy: int, floor_level: float) -> None:
    """Wrap the step's parts to record them into ``rows`` (one dict a step); ``heavy``
    the heavy phase's index, ``floor_level`` the height below which its particles count
    as the floor row."""
    parts: dict[str, np.ndarray] = {}
    predicted, pressure, taylor, step = (integrator._with_halo_predicted,
                                         ops.pressure_acceleration, shifting.taylor_correct,
                                         simulation.projection_step)

    def with_halo_predicted(nb, v_star, *args, **kwargs):
        parts["v_star"] = v_star.copy()
        return predicted(nb, v_star, *args, **kwargs)

    def pressure_acceleration(*args, **kwargs):
        parts["pressure"] = out = pressure(*args, **kwargs)
        return out

    def taylor_correct(values, gradient, displacement, column=None):
        out = taylor(values, gradient, displacement, column=column)
        if column == 0:
            parts["taylor"] = out - values
        return out

    def projection_step(state, nb, solver, dt, body_force, number, *args, **kwargs):
        v_n = state["v"].copy()
        parts.clear()
        report = step(state, nb, solver, dt, body_force, number, *args, **kwargs)
        x, v, phase = state["x"], state["v"], state["phase"]
        mass = nb.constants["mass"][:len(v)]
        dv = {"viscous": parts["v_star"] - v_n, "pressure": -dt * parts["pressure"],
              "taylor": parts.get("taylor", np.zeros_like(v))}   # bounded: before the bound
        mid = 0.5 * (v_n + v)
        in_heavy = phase == heavy
        floor = in_heavy & (x[:, 1] < floor_level)
        fast = int(np.argmax(np.linalg.norm(v, axis=1)))
        toe = int(np.argmax(np.where(in_heavy, x[:, 0], -np.inf)))
        row = {"step": number, "dt": dt, "fast_id": int(state["id"][fast]),
               "fast_phase": int(phase[fast]), "fast_x": x[fast, 0], "fast_y": x[fast, 1],
               "fast_speed": float(np.linalg.norm(v[fast])),
               "toe_id": int(state["id"][toe]), "toe_x": x[toe, 0], "toe_y": x[toe, 1],
               "toe_u": v[toe, 0], "toe_v": v[toe, 1]}
        for name, part in dv.items():
            row[f"fast_dv_{name}_x"] = part[fast, 0]
            row[f"floor_work_{name}"] = float(np.sum(mass[floor] * np.sum(mid[floor] * part[floor], axis=1)))
            row[f"work_{name}"] = float(np.sum(mass * np.sum(mid * part, axis=1)))
        rows.append(row)
        return report

    integrator._with_halo_predicted = with_halo_predicted
    ops.pressure_acceleration = pressure_acceleration
    shifting.taylor_correct = taylor_correct
    simulation.projection_step = projection_step


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("case")
    parser.add_argument("-o", "--outdir", required=True)
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    args = parser.parse_args()
    PETSc = init_petsc([])
    comm = mpi().COMM_WORLD
    if comm.size != 1:
        sys.exit("velocity_budget.py: runs on one process (the budget is of one rank's particles)")
    case = load_case(args.case, args.set)
    rows: list = []
    densities = [phase.density for phase in case.phases]
    instrument(rows, int(np.argmax(densities)),
               case.domain.lower[1] + 1.5 * case.particles.spacing)
    try:
        with simulation.Simulation(comm, case, args.outdir, PETSc, overwrite=True,
                                   out=io.StringIO()) as sim:
            sim.run()
        print(f"{args.outdir}: the run finished")
    except Exception as err:   # the run's own error: the budget up to it is the point
        print(f"{args.outdir}: the run stopped: {str(err).splitlines()[0]}")
    path = os.path.join(args.outdir, "budget.csv")
    with open(path, "w", newline="") as stream:
        writer = csv.DictWriter(stream, fieldnames=COLUMNS)
        writer.writeheader()
        writer.writerows(rows)
    print(f"{path}: {len(rows)} steps")


if __name__ == "__main__":
    main()
