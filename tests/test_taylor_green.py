"""Validation: the Taylor-Green vortex at Re = 100 (runs/taylor_green.toml), on any rank count."""
import io
import os

import numpy as np
import pytest

from mpisph.case import load_case
from mpisph.simulation import Simulation

from conftest import PETSc, REPO

CASE = os.path.join(REPO, "runs", "taylor_green.toml")


def run(comm, outdir, *overrides):
    case = load_case(CASE, ["output.every=0", *overrides])
    with Simulation(comm, case, outdir, PETSc, overwrite=True, out=io.StringIO()) as sim:
        return sim.run()


@pytest.mark.slow
@pytest.mark.mpi3
def test_taylor_green_to_t1_with_shifting(comm, mpi_tmp_path):
    """dx = 1/50, dt = 0.0025, C = 0.1: measured L2 0.47%, decay rate 0.46% off."""
    summary = run(comm, mpi_tmp_path)
    m = summary["metrics"]
    assert summary["steps"] == 400
    assert m["velocity_l2_error"] < 0.006
    assert m["decay_rate_relative_error"] < 0.006
    assert summary["ksp_iterations_max"] < 30


@pytest.mark.slow
def test_refinement_and_shifting_reduce_the_error(comm, mpi_tmp_path):
    """To t = 0.2: dx = 1/100 beats dx = 1/50, and shifting beats no shifting.

    The fine run halves dt with dx (CFL 0.125 on both): Xu's shift is C (v dt) X,
    so at a fixed dt it grows relative to dx, and C (v dt / dx) = 0.025 blows up.
    """
    coarse = run(comm, mpi_tmp_path, "time.end=0.2")["metrics"]["velocity_l2_error"]
    fine = run(comm, mpi_tmp_path, "time.end=0.2", "particles.spacing=0.01",
               "time.dt=0.00125")["metrics"]["velocity_l2_error"]
    unshifted = run(comm, mpi_tmp_path, "time.end=0.2", "shifting.enabled=false")["metrics"]["velocity_l2_error"]
    assert fine < coarse
    # measured: 0.30% (1/100), 0.60% (1/50), 28.5% without shifting
    assert fine < 0.6 * coarse
    assert unshifted > 20 * coarse


@pytest.mark.mpi3
def test_taylor_green_3d_runs_and_decays(comm, mpi_tmp_path):
    """runs/taylor_green_3d.toml (the 2D vortex extruded in z), coarsened to dx = 1/16:
    measured L2 error 0.62% and decay rate 0.26% off at t = 0.05."""
    case = load_case(os.path.join(REPO, "runs", "taylor_green_3d.toml"),
                     ["particles.spacing=0.0625", "time.end=0.05", "time.dt=0.005", "output.every=0"])
    with Simulation(comm, case, mpi_tmp_path, PETSc, overwrite=True, out=io.StringIO()) as sim:
        summary = sim.run()
    assert summary["particles"] == 16 ** 3 and summary["steps"] == 10
    assert summary["metrics"]["velocity_l2_error"] < 0.008
    assert summary["metrics"]["decay_rate_relative_error"] < 0.01
