"""The implicit viscous step (mpisph/viscous.py): its matrix against the explicit operator,
the limit it lifts, and the flows it must keep (Taylor-Green decay, Poiseuille, rest)."""
import io
import math
import os

import numpy as np
import pytest

from mpisph import operators as ops
from mpisph._compiled import split_csr
from mpisph.case import load_case
from mpisph.decomposition import global_rows
from mpisph.errors import SolverError
from mpisph.simulation import Simulation
from mpisph.viscous import ImplicitViscosity, coupled_rows, coupled_rows_numpy, system_rows

from conftest import PETSc, REPO

CAVITY = os.path.join(REPO, "runs", "lid_driven_cavity.toml")
TAYLOR_GREEN = os.path.join(REPO, "runs", "taylor_green.toml")
POISEUILLE = os.path.join(REPO, "runs", "poiseuille.toml")
HYDROSTATIC = os.path.join(REPO, "runs", "two_phase_hydrostatic.toml")


def _stepped_cavity(comm, path, overrides=()):
    """A coarse cavity (moving lid; free-slip x = 0 wall: per-component ghost signs)
    after two steps, with its halo and pairs rebuilt at the current positions."""
    case = load_case(CAVITY, ["particles.spacing=0.1", "time.dt=0.01", "time.max_steps=2",
                              "output.every=0", 'walls.lower=["freeslip", "noslip"]',
                              *overrides])
    sim = Simulation(comm, case, path, PETSc, overwrite=True, out=io.StringIO())
    sim.run()
    p = sim.particles
    nb = sim.neighbourhood
    nb.build(p["x"], {"mass": p["mass"], "rho": p["rho"], "mu": p["mu"],
                      "row": global_rows(comm, len(p))}, ids=p["id"])
    return sim, p, nb


@pytest.mark.mpi3
@pytest.mark.parametrize("laplacian_correction", [False, True])
def test_matrix_is_the_explicit_operator_with_the_wall_rule(comm, mpi_tmp_path,
                                                            laplacian_correction):
    """M w - dt sum_j c_ij o_j = w - dt L(w) per component, L eq. (7) with the halo's
    velocities (no-slip, a moving lid, free-slip): ``viscous_acceleration_on_pairs``,
    to round-off, on every rank count; and the closest pair of the same pass."""
    sim, p, nb = _stepped_cavity(comm, mpi_tmp_path)
    with sim:
        n, dt = len(p), 0.02
        x_all = nb.positions(p["x"])
        mass, rho, mu, row = (nb.constants[k] for k in ("mass", "rho", "mu", "row"))
        rng = np.random.default_rng(5 + comm.rank)
        w = p["v"] + 0.3 * rng.standard_normal(p["v"].shape)
        explicit = ops.viscous_acceleration_on_pairs(nb.pairs, x_all, nb.h, mass, rho, mu,
                                                     nb.with_halo_velocity(w))
        if laplacian_correction:
            scale = ops.laplacian_normalisation(ops.pair_geometry(nb.pairs, x_all, nb.h),
                                                mass / rho)
            explicit *= scale[:, None]
            # the correction does change the rows (collective: no rank left waiting)
            assert comm.allreduce(float(np.ptp(scale)) if n else 0.0, op=max) > 1e-3
        else:
            scale = np.ones(n)
        sign, offset = nb.velocity_rule(n)
        assert comm.allreduce(bool(np.any(sign[:, 0] != sign[:, 1])))   # free-slip ghosts
        assert comm.allreduce(bool(np.any(offset)))                       # the lid
        viscosity = ImplicitViscosity(comm, PETSc, {"ksp_type": "bcgs", "pc_type": "jacobi"})
        try:
            split = n if comm.size > 1 else None
            first_row = int(row[0]) if n else 0
            for k in range(2):
                rows, rhs, closest = system_rows(nb.pairs, x_all, nb.h, mass, rho, mu, scale,
                                                 sign[:, k], offset, dt, np.zeros((n, 2)),
                                                 row, first_row, split)
                viscosity.solver.set_matrix(rows, n_global=nb.n_global, first_row=first_row)
                M = viscosity.solver.matrix
                w_vec, m_w = M.createVecs()
                w_vec.array[:] = w[:, k]
                M.mult(w_vec, m_w)
                applied = m_w.array - rhs[:, k]
                expected = w[:, k] - dt * explicit[:, k]
                w_vec.destroy()
                m_w.destroy()
                viscosity.solver.release()
                error = comm.allreduce(float(np.abs(applied - expected).max(initial=0.0)), op=max)
                assert error < 1e-12 * comm.allreduce(float(np.abs(w).max(initial=0.0)), op=max)
            assert comm.allreduce(closest == ops.closest_pair_on_pairs(nb.pairs, x_all, row),
                                  op=min)
        finally:
            viscosity.close()


@pytest.mark.mpi3
def test_coupled_matrix_is_the_whole_stress_with_the_wall_rule(comm, mpi_tmp_path):
    """The whole viscous stress's coupled rows (``coupled_rows``): M w - b = w - dt (L(w)
    + T(w)) with L eq. (7) and T = (1/rho) (grad v)^T grad mu
    (``viscous_transpose_acceleration``) on the halo's velocities (no-slip, a moving lid,
    free-slip), for a viscosity varying in space, to round-off, on every rank count; the
    compiled rows are the numpy form's (``coupled_rows_numpy``)."""
    sim, p, nb = _stepped_cavity(comm, mpi_tmp_path)
    with sim:
        n, dt = len(p), 0.02
        x_all = nb.positions(p["x"])
        mass, rho, row = (nb.constants[k] for k in ("mass", "rho", "row"))
        # any viscosity field will do, the same array for both sides
        mu = 1.0 + 0.5 * np.sin(2 * np.pi * x_all[:, 0]) * np.cos(np.pi * x_all[:, 1])
        volume = mass / rho
        rng = np.random.default_rng(7 + comm.rank)
        w = p["v"] + 0.3 * rng.standard_normal(p["v"].shape)
        w_all = nb.with_halo_velocity(w)
        band = ops.rows_meeting_another_value(nb.pairs, mu)
        gc = ops.corrected_gradients(ops.pair_geometry(band, x_all, nb.h), volume)
        explicit = (ops.viscous_acceleration_on_pairs(nb.pairs, x_all, nb.h, mass, rho, mu,
                                                      w_all)
                    + ops.viscous_transpose_acceleration(gc, volume, rho, mu, w_all))
        transpose = ops.viscous_transpose_coefficients(gc, volume, rho, mu)
        sign, offset = nb.velocity_rule(n)
        assert comm.allreduce(bool(np.any(sign[:, 0] != sign[:, 1])))   # free-slip ghosts
        assert comm.allreduce(bool(np.any(offset)))                       # the lid
        first_row = int(row[0]) if n else 0
        component_rows, rhs = [], np.empty((n, 2))
        for k in range(2):
            rows, rhs_k, _ = system_rows(nb.pairs, x_all, nb.h, mass, rho, mu, np.ones(n),
                                         sign[:, k], offset, dt, np.zeros((n, 2)), row,
                                         first_row)
            component_rows.append(rows)
            rhs[:, k] = rhs_k[:, k]
        csr, rhs_coupled = coupled_rows(component_rows, rhs, transpose, sign, offset, row, dt)
        # the compiled pass makes the numpy form's rows, the repeats summed in another order
        reference, rhs_reference = coupled_rows_numpy(component_rows, rhs, transpose, sign,
                                                      offset, row, dt)
        np.testing.assert_array_equal(csr[0], reference[0])
        np.testing.assert_array_equal(csr[1], reference[1])
        np.testing.assert_allclose(csr[2], reference[2], rtol=1e-12,
                                   atol=1e-14 * np.abs(reference[2]).max(initial=1.0))
        np.testing.assert_array_equal(rhs_coupled, rhs_reference)
        rhs = rhs_coupled
        viscosity = ImplicitViscosity(comm, PETSc, {"ksp_type": "bcgs", "pc_type": "jacobi"})
        try:
            viscosity.solver.set_matrix(csr, n_global=2 * nb.n_global, first_row=2 * first_row)
            M = viscosity.solver.matrix
            w_vec, m_w = M.createVecs()
            w_vec.array[:] = w.ravel()
            M.mult(w_vec, m_w)
            applied = m_w.array.reshape(n, 2) - rhs
            w_vec.destroy()
            m_w.destroy()
        finally:
            viscosity.close()
        expected = w - dt * explicit
        error = comm.allreduce(float(np.abs(applied - expected).max(initial=0.0)), op=max)
        assert error < 1e-12 * comm.allreduce(float(np.abs(w).max(initial=0.0)), op=max)
        # and T is not nothing here
        size = comm.allreduce(float(np.abs(explicit - ops.viscous_acceleration_on_pairs(
            nb.pairs, x_all, nb.h, mass, rho, mu, w_all)).max(initial=0.0)), op=max)
        assert size > 1e-2 * comm.allreduce(float(np.abs(explicit).max(initial=0.0)), op=max)


def test_coupled_solve_with_one_viscosity_is_the_per_component_one(comm, mpi_tmp_path):
    """With one viscosity T vanishes (grad mu = 0 to round-off) and the coupled solve
    gives the per-component solves' w to the solvers' tolerance."""
    sim, p, nb = _stepped_cavity(comm, mpi_tmp_path)
    with sim:
        n, dt = len(p), 0.05
        x_all = nb.positions(p["x"])
        mass, rho, mu, row = (nb.constants[k] for k in ("mass", "rho", "mu", "row"))
        volume = mass / rho
        gc = ops.corrected_gradients(ops.pair_geometry(nb.pairs, x_all, nb.h), volume)
        transpose = ops.viscous_transpose_coefficients(gc, volume, rho, mu)
        sign, offset = nb.velocity_rule(n)
        first_row = int(row[0]) if n else 0
        options = {"ksp_type": "bcgs", "pc_type": "jacobi", "ksp_rtol": 1e-12}
        got = {}
        for coupled in (False, True):
            viscosity = ImplicitViscosity(comm, PETSc, options)
            try:
                got[coupled] = viscosity.predict(
                    nb.pairs, x_all, nb.h, mass, rho, mu, np.ones(n), p["v"], sign, offset,
                    dt, row, first_row, nb.n_global, 1,
                    transpose=transpose if coupled else None)
            finally:
                viscosity.close()
        scale = comm.allreduce(float(np.abs(got[False]).max(initial=0.0)), op=max)
        error = comm.allreduce(float(np.abs(got[True] - got[False]).max(initial=0.0)), op=max)
        assert scale > 0.1
        assert error < 1e-9 * scale


@pytest.mark.serial
def test_split_rows_are_the_whole_rows_split(comm, mpi_tmp_path):
    """Rows split into PETSc's blocks in the pass (several ranks) are the whole rows
    split afterwards (``split_csr``), for a block boundary inside the rows."""
    sim, p, nb = _stepped_cavity(comm, mpi_tmp_path)
    with sim:
        n = len(p)
        x_all = nb.positions(p["x"])
        mass, rho, mu, row = (nb.constants[k] for k in ("mass", "rho", "mu", "row"))
        sign, offset = nb.velocity_rule(n)
        args = (nb.pairs, x_all, nb.h, mass, rho, mu, np.ones(n), sign[:, 1], offset, 0.01,
                p["v"], row, 0)
        whole, rhs, _ = system_rows(*args)
        owned_columns = n // 2
        split, rhs_split, _ = system_rows(*args, owned_columns)
        expected = split_csr(*whole, 0, owned_columns)
        for got, want in zip((*split.diagonal, *split.off_diagonal), expected):
            np.testing.assert_array_equal(got, want)
        assert len(split.off_diagonal[1]) > 0
        np.testing.assert_array_equal(rhs, rhs_split)


def _run(comm, path, case_file, overrides):
    """The run's summary (collective)."""
    case = load_case(case_file, overrides)
    with Simulation(comm, case, path, PETSc, overwrite=True, out=io.StringIO()) as sim:
        return sim.run()


def _taylor_green(comm, path, scheme, dt, steps, nu):
    return _run(comm, path, TAYLOR_GREEN, [
        f"viscosity.scheme={scheme}", f"time.dt={dt!r}", f"time.end={dt * steps!r}",
        "output.every=0", f"parameters.nu={nu!r}", f"phases.fluid.viscosity={nu!r}",
        "solver.rtol=1e-10", "viscosity.rtol=1e-10"])


def test_taylor_green_at_five_times_the_explicit_limit(comm, mpi_tmp_path):
    """Re = 10 (nu = 0.1), dx = 0.02: the explicit limit 0.125 h^2 / nu is 5e-4.  At
    dt = 2.5e-3, five times it, the implicit step decays within 4% of the exact rate
    8 pi^2 nu to t = 0.1 (measured 2.77%, of which backward Euler's lag lambda dt / 2 is
    1%) with the velocity within 5% of the exact field (measured 3.61%; the explicit
    step at its limit: 1.81% and 3.23%, the lattice's own error); the explicit step
    at that dt blows up (measured: 66% off the rate, 343% off the field)."""
    m = _taylor_green(comm, mpi_tmp_path, "implicit", 2.5e-3, 40, 0.1)["metrics"]
    assert m["decay_rate_relative_error"] < 0.04
    assert m["velocity_l2_error"] < 0.05
    try:
        m = _taylor_green(comm, mpi_tmp_path, "explicit", 2.5e-3, 40, 0.1)["metrics"]
    except SolverError:   # a blow-up stopped early is as good a proof
        return
    assert m["velocity_l2_error"] > 1.0


def test_implicit_tends_to_the_explicit_step(comm, mpi_tmp_path):
    """Re = 100 at the case's dt (within the explicit limit): both schemes are first
    order in time and differ by O(dt^2) a step; over 40 steps their decay rates agree
    to 0.3% (measured 0.21%)."""
    rates = [_taylor_green(comm, mpi_tmp_path, s, 2.5e-3, 40, 0.01)["metrics"]
             ["decay_rate_measured"] for s in ("explicit", "implicit")]
    assert abs(rates[1] - rates[0]) < 0.003 * rates[0]


@pytest.mark.serial
def test_poiseuille_steady_at_thirty_six_times_the_explicit_limit(comm, mpi_tmp_path):
    """The walls' no-slip rule and the body force: started from the exact parabola, the
    implicit step at dt = 0.005 (36x the explicit limit 1.39e-4: 40 steps where the
    explicit run takes 1440) keeps the profile within 0.3% of it, the explicit step's
    bound in test_walls (measured 0.19, 0.15, 0.23, 0.17% at t = 0.05, 0.1, 0.15, 0.2;
    explicit 0.18, 0.14, 0.21, 0.16%)."""
    summary = _run(comm, mpi_tmp_path, POISEUILLE, [
        "time.end=0.2", "time.dt=0.005", "viscosity.scheme=implicit",
        'initial.velocity=["4*y*(1 - y)", "0"]', "analytic.history_interval=0.05"])
    m = summary["metrics"]
    history = [e["poiseuille_steady_l2_error"] for e in m["error_history"]]
    assert summary["steps"] == 40 and len(history) == 4
    assert max(history) < 0.003
    assert m["poiseuille_max_transverse_velocity"] < 3e-4


@pytest.mark.serial
def test_poiseuille_transient_at_ten_times_the_explicit_limit(comm, mpi_tmp_path):
    """From rest to t = 0.05 at dt = 1.39e-3 (10x the explicit limit, 36 steps): the
    profile within 1% of the series (measured 0.49%, backward Euler's lag; the explicit
    step, 360 steps: 0.25%)."""
    summary = _run(comm, mpi_tmp_path, POISEUILLE, [
        "time.end=0.05", f"time.dt={0.05 / 36!r}", "viscosity.scheme=implicit"])
    m = summary["metrics"]
    assert summary["steps"] == 36
    assert m["poiseuille_l2_error"] < 0.01
    assert m["poiseuille_max_transverse_velocity"] < 1e-4


def test_no_viscous_limit_on_the_adaptive_step(comm, mpi_tmp_path):
    """The adaptive step drops 0.125 h^2 / nu with the implicit scheme, keeps it without."""
    for scheme, expected in (("explicit", True), ("implicit", False)):
        case = load_case(POISEUILLE, [f"viscosity.scheme={scheme}", "output.every=0"])
        with Simulation(comm, case, mpi_tmp_path, PETSc, overwrite=True,
                        out=io.StringIO()) as sim:
            limits = sim.dt_limits(1.0)
        assert ("viscous" in limits) is expected
        assert limits["CFL"] == pytest.approx(0.25 * sim.h)
    assert math.isclose(limits["body-force"], 0.25 * math.sqrt(sim.h / 8.0))


def _at_rest(comm, path, scheme, dt, steps, density_ratio):
    case = load_case(HYDROSTATIC, [f"viscosity.scheme={scheme}", f"time.dt={dt!r}",
                                   f"time.max_steps={steps}", "output.every=0",
                                   f"phases.light.density={10.0 / density_ratio!r}"])
    with Simulation(comm, case, path, PETSc, overwrite=True, out=io.StringIO()) as sim:
        sim.run()
        return sim.max_speed()


@pytest.mark.parametrize("density_ratio", [1.0, 10.0])
def test_fluid_at_rest_under_gravity_stays_at_rest(comm, mpi_tmp_path, density_ratio):
    """Fluid at rest under gravity (g = 1) between no-slip walls (the hydrostatic case,
    one fluid or its two layers): gravity's kick enters after the solve, unmirrored, so
    v* = dt g is uniform and the projection removes it.  At the explicit limit dt =
    0.0078, 10 steps, the implicit step leaves the explicit step's residual speed
    within 10% (measured 2.660e-5 against 2.644e-5 for one fluid, 1.71e-3 against
    1.61e-3 for the layers, whose interface makes it); at 5x that step, 10 steps to
    t = 0.39, one fluid stays within 1e-3 of rest (measured 2.68e-4, 0.7% of dt g; the
    explicit step at its limit to that time: 5.25e-5)."""
    dt = 0.0078125
    explicit = _at_rest(comm, mpi_tmp_path, "explicit", dt, 10, density_ratio)
    implicit = _at_rest(comm, mpi_tmp_path, "implicit", dt, 10, density_ratio)
    assert implicit < 1.1 * explicit
    if density_ratio == 1.0:
        assert _at_rest(comm, mpi_tmp_path, "implicit", 5 * dt, 10, density_ratio) < 1e-3


def test_a_failing_viscous_solve_is_named(comm, mpi_tmp_path):
    """Bad KSP options are a case error naming [viscosity]; a solve that runs out of
    iterations stops the run naming the viscous solve and the step."""
    from mpisph.errors import CaseError
    case = load_case(TAYLOR_GREEN, ["viscosity.scheme=implicit", "viscosity.ksp_type=nonsense",
                                    "output.every=0"])
    with pytest.raises(CaseError, match=r"viscous solver's options .*\[viscosity\]"):
        Simulation(comm, case, mpi_tmp_path, PETSc, overwrite=True, out=io.StringIO())
    case = load_case(TAYLOR_GREEN, ["viscosity.scheme=implicit", "viscosity.max_it=1",
                                    "viscosity.rtol=1e-14", "output.every=0"])
    with Simulation(comm, case, mpi_tmp_path, PETSc, overwrite=True, out=io.StringIO()) as sim:
        with pytest.raises(SolverError, match=r"viscous solve failed at step \d+: KSP bcgs DIVERGED_MAX_IT"):
            sim.run()


def test_viscosity_options_reach_its_solve_alone(comm, mpi_tmp_path):
    """[viscosity.options] are PETSc options of the viscous KSP (prefix viscous_), not of
    the pressure's, and the command line's -viscous_* options win over them."""
    case = load_case(TAYLOR_GREEN, ["viscosity.scheme=implicit", "output.every=0",
                                    "time.max_steps=2", 'viscosity.options.ksp_pc_side="right"'])
    with Simulation(comm, case, mpi_tmp_path, PETSc, overwrite=True, out=io.StringIO()) as sim:
        assert sim.viscosity.solver.ksp.getPCSide() == PETSc.PC.Side.RIGHT
        assert sim.solver.ksp.getPCSide() == PETSc.PC.Side.LEFT
        sim.run()
        assert sim.step == 2
    db = PETSc.Options()
    assert not db.hasName("viscous_ksp_pc_side")       # the case's options do not linger
    db.setValue("viscous_ksp_pc_side", "left")         # as -viscous_ksp_pc_side left
    try:
        with Simulation(comm, case, mpi_tmp_path, PETSc, overwrite=True, out=io.StringIO()) as sim:
            assert sim.viscosity.solver.ksp.getPCSide() == PETSc.PC.Side.LEFT
    finally:
        db.delValue("viscous_ksp_pc_side")
