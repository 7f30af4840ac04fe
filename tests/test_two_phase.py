"""Dynamic two-phase ISPH (issue #7): hydrostatic wall ghosts, the density-averaged
pressure acceleration, the pairwise viscous step limit, and the validation cases
(two-phase hydrostatics, two-layer Poiseuille, Rayleigh-Taylor, the dam break against
Martin & Moyce) in short versions."""
import io
import json
import math
import os
import subprocess

import numpy as np
import pytest

from mpisph import dam_break, instability, metrics
from mpisph import operators as ops
from mpisph.case import load_case
from mpisph.simulation import Simulation, effective_viscosity

from conftest import MPI_ENV, PETSc, PYTHON, REPO
from sph_setup import periodic_cloud

RUNS = os.path.join(REPO, "runs")


def run(comm, path, case_file, overrides):
    case = load_case(os.path.join(RUNS, case_file), overrides)
    with Simulation(comm, case, path, PETSc, overwrite=True, out=io.StringIO()) as sim:
        return sim.run()


# -- operators and formulas ---------------------------------------------------------

def test_pressure_acceleration_of_a_hydrostatic_two_density_column(comm):
    """p hydrostatic in each phase (grad p = rho F), densities 1 and 10 meeting at
    y = 0.5 between two lattice rows: the density-averaged form gives (1/rho) grad p = F
    to 1e-3 away from the interface and to 3.2% in the two rows on each side of it
    (measured 3.15%); (6) divided by rho_i is off by 242% there (which is why (13) uses
    the averaged form)."""
    c = periodic_cloud(comm, 2, 40)
    g = c.geometry
    y = c.x[:, 1]
    rho = np.where(y < 0.5, 10.0, 1.0)
    p = -np.where(y < 0.5, 10.0, 1.0) * (y - 0.5)      # F = (0, -1)
    owned = slice(0, c.n_owned)
    band = np.abs(y[owned] - 0.5) < 0.2                # away from the periodic wrap
    averaged = ops.pressure_acceleration(g, c.volume, rho, p)
    naive = ops.gradient(g, c.volume, p) / rho[owned, None]
    near = np.abs(y[owned] - 0.5) < 0.05
    assert np.max(np.abs(averaged[band & ~near] - [0.0, -1.0]), initial=0.0) < 1e-3
    assert np.max(np.abs(averaged[near] - [0.0, -1.0]), initial=0.0) < 0.032
    assert comm.allreduce(float(np.max(np.abs(naive[band, 1] + 1.0), initial=0.0)), op=_max()) > 1.0


def test_pressure_acceleration_is_the_gradient_over_rho_for_one_density(comm):
    c = periodic_cloud(comm, 2, 24, perturb=0.1)
    p = np.sin(2 * np.pi * c.x[:, 0]) * np.cos(2 * np.pi * c.x[:, 1])
    rho = np.full(len(c.x), 3.0)
    np.testing.assert_allclose(ops.pressure_acceleration(c.geometry, c.volume, rho, p),
                               ops.gradient(c.geometry, c.volume, p) / 3.0, rtol=1e-12, atol=1e-12)


def test_effective_viscosity_of_the_morris_term():
    class Phase:
        def __init__(self, density, viscosity):
            self.density, self.viscosity = density, viscosity
    assert effective_viscosity([Phase(2.0, 0.5)]) == 0.25
    # a light phase beside a viscous heavy one: (mu_l + mu_h) / (2 rho_l)
    assert effective_viscosity([Phase(100.0, 1.0), Phase(1.0, 0.01)]) == pytest.approx(0.505)


def test_two_layer_profile_reduces_to_the_parabola_and_balances_stress():
    y = np.linspace(0.0, 1.0, 101)
    one = metrics.two_layer_poiseuille_velocity(y, 8.0, 1.0, 0.3, (1.0, 1.0), (1.0, 1.0))
    np.testing.assert_allclose(one, 4.0 * y * (1.0 - y), atol=1e-12)
    mu, rho, a, e = (1.0, 0.25), (2.0, 1.0), 0.4, 1e-6
    u = lambda s: metrics.two_layer_poiseuille_velocity(np.array([s]), 4.0, 1.0, a, mu, rho)[0]
    assert u(0.0) == pytest.approx(0.0, abs=1e-12) and u(1.0) == pytest.approx(0.0, abs=1e-12)
    assert u(a - e) == pytest.approx(u(a + e), abs=1e-5)
    stress_below = mu[0] * (u(a - e) - u(a - 2 * e)) / e
    stress_above = mu[1] * (u(a + 2 * e) - u(a + e)) / e
    assert stress_below == pytest.approx(stress_above, rel=1e-4)


def test_linear_growth_rate_and_its_fit():
    atwood, k = 0.8 / 2.8, 2 * math.pi
    assert instability.linear_growth_rate(atwood, 1.0, k, 0.0) == pytest.approx(math.sqrt(atwood * k))
    n = instability.linear_growth_rate(atwood, 1.0, k, 1 / 420, depth=1.0)
    assert n == pytest.approx(1.24914, abs=1e-5)   # sqrt(1.795189 + 0.008835) - 0.093996
    t = np.linspace(0.1, 1.5, 40)
    assert instability.fit_growth_rate(t, -0.3 * np.sinh(n * t)) == pytest.approx(n, rel=1e-4)


# -- validation cases (short versions; README: full runs) -----------------------------

def test_hydrostatic_column_at_density_ratio_10_stays_at_rest(comm, mpi_tmp_path):
    """runs/two_phase_hydrostatic.toml (40 x 40, ratio 10) to t = 0.5 (64 steps):
    pressure L2 error 0.12% and max speed 1.9e-3 sqrt(gH) measured (issue ceilings:
    2% and 1e-2); no particle changes phase."""
    m = run(comm, mpi_tmp_path, "two_phase_hydrostatic.toml", ["time.end=0.5"])["metrics"]
    assert m["pressure_l2_relative"] < 0.0015
    assert m["max_speed_over_run_relative"] < 2.5e-3
    assert m["phase_changes_total"] == 0


@pytest.mark.parametrize("stress", ["laplacian", "full"])
def test_two_layer_poiseuille_keeps_its_steady_profile(comm, mpi_tmp_path, stress):
    """Viscosity ratio 4, 30 particles across, started from the exact steady profile and
    run for t = 0.05 (the viscous time of the interface rows is ~dx^2/nu = 4e-3): the
    profile stays within 0.8% (relative L2; measured 0.68%, issue ceiling 2%).  The
    full run from rest (README) reaches 0.82%.  The whole stress (viscosity.stress =
    "full") keeps it too: a shear flow along the jump has (grad v)^T grad mu = 0."""
    a1, a2 = _two_layer_constants(4.0, 1.0, 0.5, (1.0, 0.25), (1.0, 1.0))
    u = (f"where(y < 0.5, -4.0*y**2/2 + {a1!r}*y, -4.0*(y - 1)**2/(2*0.25) + {a2!r}*(y - 1))")
    m = run(comm, mpi_tmp_path, "two_layer_poiseuille.toml",
            ["time.end=0.05", f"initial.velocity=[\"{u}\", \"0\"]",
             f"viscosity.stress={stress}"])["metrics"]
    assert m["interface_height"] == pytest.approx(0.5, abs=1e-4)
    assert m["two_layer_poiseuille_l2_error"] < 0.008
    assert m["two_layer_poiseuille_max_transverse_velocity"] < 1e-2


def _bubble_rise(comm, path, overrides) -> np.ndarray:
    """The rising bubble's (Hysing case 1) rise velocity over 40 steps at dx = 1/20."""
    m = run(comm, path, "rising_bubble.toml",
            ["particles.spacing=0.05", "time.max_steps=40", "output.every=0"] + overrides)
    return np.array(m["metrics"]["history_rise_velocity"])


@pytest.mark.parametrize("scheme", ["explicit", "implicit"])
def test_the_whole_viscous_stress_acts_where_the_viscosity_jumps(comm, mpi_tmp_path, scheme):
    """viscosity.stress = "full" adds (1/rho) (grad v)^T grad mu in either viscous scheme:
    the rising bubble's velocity at step 40 is 2.4% lower with it (measured, both
    schemes), while with one viscosity in both phases the run is the paper's eq. (7)
    bit for bit (the term is not even computed)."""
    step = [f"viscosity.scheme={scheme}"]
    paper = _bubble_rise(comm, mpi_tmp_path, step + ["viscosity.stress=laplacian"])
    full = _bubble_rise(comm, mpi_tmp_path, step + ["viscosity.stress=full"])
    assert len(full) == len(paper) == 41 and paper[-1] > 0.0
    assert full[-1] / paper[-1] - 1.0 < -0.01
    one = ["phases.bubble.viscosity=10.0"]
    paper = _bubble_rise(comm, mpi_tmp_path, step + one + ["viscosity.stress=laplacian"])
    full = _bubble_rise(comm, mpi_tmp_path, step + one + ["viscosity.stress=full"])
    np.testing.assert_array_equal(full, paper)


def _two_layer_constants(force, width, a, mu, rho):
    """A_1, A_2 of metrics.two_layer_poiseuille_velocity, recovered from its values."""
    y1, y2 = np.array([a / 2]), np.array([(a + width) / 2])
    u1 = metrics.two_layer_poiseuille_velocity(y1, force, width, a, mu, rho)[0]
    u2 = metrics.two_layer_poiseuille_velocity(y2, force, width, a, mu, rho)[0]
    a1 = (u1 + rho[0] * force * y1[0] ** 2 / (2 * mu[0])) / y1[0]
    a2 = (u2 + rho[1] * force * (y2[0] - width) ** 2 / (2 * mu[1])) / (y2[0] - width)
    return float(a1), float(a2)


@pytest.mark.serial
def test_small_amplitude_rayleigh_taylor_grows_at_the_linear_rate(tmp_path, comm):
    """runs/rayleigh_taylor_linear.toml as it is (50 x 100, t = 1.5): the fitted growth
    rate of the fundamental is within 10% of linear theory (measured 1.135 against
    1.249: 9.2%; issue ceiling 15%)."""
    m = run(comm, str(tmp_path), "rayleigh_taylor_linear.toml", [])["metrics"]
    assert m["growth_rate_linear_theory"] == pytest.approx(1.2491, abs=1e-4)
    assert m["growth_rate_relative_error"] < 0.10


@pytest.mark.serial
def test_rayleigh_taylor_to_t1_on_two_ranks_matches_one(tmp_path):
    """runs/rayleigh_taylor.toml at dx = 1/40 to t = 1 under mpirun -n 1 and -n 2: both
    finish (no KSP failure), each phase's geometric area is kept to 0.02% (issue: 1%),
    and the two runs have the same phase counts and tips to 1e-7."""
    results = {}
    for n in (1, 2):
        out = tmp_path / f"run{n}"
        args = ["mpirun", "-n", str(n), PYTHON, "-m", "mpisph", os.path.join(RUNS, "rayleigh_taylor.toml"),
                "-o", str(out), "--set", "time.end=1", "--set", "particles.spacing=0.025",
                "--set", "output.every=0"]
        done = subprocess.run(args, capture_output=True, text=True, cwd=REPO,
                              env=dict(os.environ, **MPI_ENV), timeout=300)
        assert done.returncode == 0, done.stderr
        results[n] = json.loads((out / "summary.json").read_text())["metrics"]
    for m in results.values():
        assert m["area_error_light"] < 2e-4 and m["area_error_heavy"] < 2e-4
        assert m["bubble_tip_t1"] > 1.2 and m["spike_tip_t1"] < 0.8   # it has grown from 1 +- 0.15
    for key in ("count_final_light", "count_final_heavy", "phase_changes_total"):
        assert results[2][key] == results[1][key]
    for key in ("bubble_tip_final", "spike_tip_final"):
        assert results[2][key] == pytest.approx(results[1][key], abs=1e-7)


def _max():
    from mpi4py import MPI
    return MPI.MAX


def test_front_errors_against_a_reference():
    """Z and T scaled by the column's width and g, Z interpolated in time, the reference
    times outside the run left out."""
    history = np.array([[0.0, 1.5], [1.0, 2.5], [2.0, 3.5]])      # front = 1.5 + t, wall at 0.5
    reference = np.array([[0.5, 1.0], [math.sqrt(2.0), 1.8], [9.0, 5.0]])   # T, Z
    out = dam_break.front_errors(history, reference, width=1.0, gravity=1.0, lower=0.5)
    # T = t sqrt(2): T = 0.5 at t = 0.354, Z = 1.354; T = sqrt(2) at t = 1, Z = 2
    assert out["front_Z_T0_5"] == pytest.approx(1.0 + 0.5 / math.sqrt(2.0), rel=1e-12)
    assert out["front_error_T0_5"] == pytest.approx(0.5 / math.sqrt(2.0), rel=1e-12)
    assert out["front_error_T1_41421"] == pytest.approx(0.2 / 1.8, rel=1e-12)
    assert "front_Z_T9" not in out                                  # after the run's end
    assert out["front_error_max"] == pytest.approx(0.5 / math.sqrt(2.0), rel=1e-12)
    # a far wall at x = 3: the front reaches it (within the spacing 0.1) at t = 1.4,
    # T = 1.98; the experiment's Z = 1.8 at T = sqrt(2) is still inside the tank (2.3)
    walled = dam_break.front_errors(history, reference, 1.0, 1.0, lower=0.5, upper=3.0,
                                    spacing=0.1)
    assert set(walled) == {"front_Z_T0_5", "front_error_T0_5", "front_Z_T1_41421",
                           "front_error_T1_41421", "front_error_max"}
    late = np.array([[1.9, 2.0], [2.1, 2.0], [1.0, 2.6]])        # after it; beyond the wall
    assert dam_break.front_errors(history, late, 1.0, 1.0, lower=0.5, upper=3.0,
                                  spacing=0.1).keys() == {"front_Z_T1_9", "front_error_T1_9",
                                                          "front_error_max"}


@pytest.mark.parametrize("walls,settings", [
    ("freeslip", []),
    ("noslip", ['walls.no_slip_in="viscous"']),
    ("noslip", ["shifting.bounded_correction=true"]),
], ids=["freeslip", "noslip-viscous", "noslip-bounded"])
def test_dam_break_front_runs_as_martin_and_moyce_measured(comm, mpi_tmp_path, walls, settings):
    """runs/dam_break.toml at a/10 to t = 1.5 (T = 2.1): water and air at 1000 : 1 keep
    their volumes and the front is within 25% of Martin & Moyce's at
    each of their times up to T = 2 (measured 10 / 14 / 14% with free-slip walls,
    8 / 12 / 16% with no-slip ones and walls.no_slip_in = "viscous", and 8 / 16 / 11%
    with no-slip ones, the paper's rule and the bounded Taylor correction, ahead of the
    experiment; a/25 and a/50 in the README).  With no-slip walls, the paper's rule and
    the plain correction (17) the front runs 31% ahead at T = 2 (82% with the case's
    earlier shifting.coefficient = 0.04), and at a/25 that run fails at t = 2.31."""
    kinds = f'["{walls}", "{walls}"]'
    summary = run(comm, mpi_tmp_path, "dam_break.toml",
                  ["particles.spacing=0.1", "time.end=1.5", "output.every=0",
                   f"walls.lower={kinds}", f"walls.upper={kinds}", *settings])
    m = summary["metrics"]
    assert m["max_volume_deviation"] < 1e-10
    assert m["column_width"] == pytest.approx(1.0, abs=1e-12)
    assert m["history_front"][0] == pytest.approx(1.0) and m["front_final"] > 2.5
    errors = [m[f"front_error_T{t}"] for t in ("0_832", "1_219", "1_997")]
    assert max(errors) == m["front_error_max"] < 0.25


def test_cg_and_gmres_agree_once_masses_are_redistributed(comm, mpi_tmp_path):
    """Once particles change phase and masses are redistributed (eq. 25), V_j differs
    between the phases; the PPE's rows scaled by V_i are symmetric (ppe.scale_rows), so
    CG solves them as GMRES does: Rayleigh-Taylor at dx = 1/40 to t = 2 (6 particles
    change phase) gives the same tips to 1e-8 either way, both stopping on the true
    residual (GMRES preconditioned on the right; measured: 2e-10 on 1, 2 and 3 ranks).
    GMRES on the left (the two-phase cases' method until session 28) stops on ||B r||,
    whose ratio to ||r|| moves with the preconditioner: up to 1.4e-7 from CG's tips (2
    ranks).  Before the scaling GMRES stopped with the true residual far above the
    tolerance (tests/test_ppe.py)."""
    results = {}
    for ksp in ("cg", "gmres"):
        summary = run(comm, f"{mpi_tmp_path}/{ksp}", "rayleigh_taylor.toml",
                      ["time.end=2", "particles.spacing=0.025", "output.every=0",
                       f'solver.ksp_type="{ksp}"']
                      + (['solver.options.ksp_pc_side="right"'] if ksp == "gmres" else []))
        results[ksp] = summary
    assert results["cg"]["metrics"]["phase_changes_total"] > 0
    for key in ("bubble_tip_t2", "spike_tip_t2"):
        assert results["cg"]["metrics"][key] == pytest.approx(results["gmres"]["metrics"][key],
                                                         abs=1e-8)
    # with the Gram-Schmidt refinement (ppe.GMRES_REFINEMENT) no GMRES solve stalls:
    # without it step 67 took 67 iterations (one rank; CG's most: 11)
    assert results["gmres"]["ksp_iterations_max"] <= results["cg"]["ksp_iterations_max"] + 2


@pytest.mark.parametrize("case_file", ["rising_bubble.toml", "rising_bubble_case2.toml"])
def test_two_phase_cases_solve_the_ppe_to_their_tolerance(comm, mpi_tmp_path, case_file):
    """The two-phase case files solve the PPE by CG, which stops on the true residual
    ||b - A p|| / ||b|| (the rows scaled symmetric: ppe.scale_rows): at dx = 1/20 its
    first check (step 1) is within the case's rtol (measured 1.9e-11 at 1e-10, Hysing's
    test case 2, density ratio 1000).  GMRES preconditioned on the left, the cases'
    method until session 28, stopped on its preconditioned residual with the true one at
    5.5e-7, 5,500 times the tolerance (1.1e-7 at dx = 1/40; the run warned)."""
    case = load_case(os.path.join(RUNS, case_file), [])
    assert case.solver.ksp_type == "cg"
    summary = run(comm, mpi_tmp_path, case_file,
                  ["particles.spacing=0.05", "time.max_steps=2", "output.every=0"])
    assert 0.0 < summary["ksp_true_residual_max"] <= case.solver.rtol
