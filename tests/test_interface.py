"""The two-phase interface (eqs. 18-25) and the prescribed, reversed vortex (eq. 21).

Run cases are runs/reversed_vortex.toml coarsened to dx = 1/30 (900 particles) and
T = 0.25: 100 steps of dt = 1/400, reversed after step 50 (largest shift measured:
0.04 dx).  Longer runs need the paper's smaller step: at dx = 0.02, T = 0.5, dt = 1/400,
Xu's shift C v_max dt X once threw a particle of a squeezed pair 0.76 across the box;
at dt = 1/800 the largest shift of the full T = 1 run is 0.085 dx.
"""
from __future__ import annotations

import csv
import io
import os
import subprocess
import sys

import numpy as np
import pytest
from mpi4py import MPI

from mpisph import interface as two_phase
from mpisph import operators as ops
from mpisph.case import load_case, parse_case
from mpisph.errors import CaseError
from mpisph.integrator import rk4_positions
from mpisph.io import read_snapshot
from mpisph.parallel import global_count, global_sum
from mpisph.particles import ParticleSet
from mpisph.simulation import Simulation, lattice_chunk

from conftest import MPI_ENV, PETSc, REPO
from sph_setup import periodic_cloud

CASE = os.path.join(REPO, "runs", "reversed_vortex.toml")
DX = 1.0 / 30.0
SMALL = [f"particles.spacing={DX!r}", "time.end=0.25", "time.dt=0.0025", "flow.reverse_at=50",
         "output.every=0", "interface.area_every=0"]
NO_SHIFT = ["shifting.enabled=false", "interface.correction=false",
            "interface.redistribute_mass=false"]
XU_ONLY = ["interface.correction=false", "interface.redistribute_mass=false"]
XU_LEVEL_SET = ["interface.redistribute_mass=false"]


def disc(x: np.ndarray) -> np.ndarray:
    return np.hypot(x[:, 0] - 0.5, x[:, 1] - 0.5) - 0.4


def run(comm, outdir, *overrides) -> tuple[dict, Simulation]:
    case = load_case(CASE, [*SMALL, *overrides])
    with Simulation(comm, case, outdir, PETSc, overwrite=True, out=io.StringIO()) as sim:
        return sim.run(), sim


def whole_lattice(box, spacing: float) -> tuple[np.ndarray, np.ndarray]:
    """Every site of the initial lattice (positions, ids), on this rank alone."""
    return lattice_chunk(MPI.COMM_SELF, box, spacing)


# -- the case file ------------------------------------------------------------------

def test_interface_and_flow_sections_are_checked():
    text = open(CASE).read()
    case = parse_case(text, "rv.toml")
    assert case.interface.correction and case.interface.redistribute_mass
    assert case.flow.prescribed and case.flow.reverse_at == 400
    with pytest.raises(CaseError, match="interface.level_set.*exactly two"):
        parse_case(text.replace("[phases.B]\ndensity = 1.0\nviscosity = 0.0\n", ""), "rv.toml")
    without_velocity = "\n".join(line for line in text.splitlines()
                                  if not line.startswith("velocity ="))
    with pytest.raises(CaseError, match="flow.velocity.*required"):
        parse_case(without_velocity, "rv.toml")
    with pytest.raises(CaseError, match="flow.reverse_at.*fixed time step"):
        parse_case(text.replace("dt = 0.00125", ""), "rv.toml")
    with pytest.raises(CaseError, match="flow.reverse_at.*>= 0"):
        parse_case(text, "rv.toml", ["flow.reverse_at=-1"])
    with pytest.raises(CaseError, match="interface.points.*together"):
        parse_case(text, "rv.toml", ["interface.points=p.txt"])


# -- initial phases -------------------------------------------------------------------

@pytest.mark.mpi3
def test_initial_phases_follow_the_level_set(comm, mpi_tmp_path):
    case = load_case(CASE, SMALL)
    with Simulation(comm, case, mpi_tmp_path, PETSc, overwrite=True, out=io.StringIO()) as sim:
        p = sim.particles
        np.testing.assert_allclose(p["phi"], disc(p["x"]), atol=1e-15)
        assert np.array_equal(p["phase"], np.where(p["phi"] < 0, 0, 1))
        density, viscosity = np.array([2.0, 1.0]), np.array([0.0, 0.0])
        assert np.array_equal(p["rho"], density[p["phase"]])
        assert np.array_equal(p["mu"], viscosity[p["phase"]])
        assert np.array_equal(p["mass"], density[p["phase"]] * DX * DX)
        # the velocity is the prescribed field
        np.testing.assert_allclose(p["v"][:, 0], -np.cos(2 * np.pi * p["x"][:, 0])
                                   * np.sin(2 * np.pi * p["x"][:, 1]), atol=1e-14)
        # counts: the lattice points inside the disc, whichever rank holds them
        x_all, _ = whole_lattice(case.box, DX)
        inside = int(np.count_nonzero(disc(x_all) < 0))
        assert global_count(comm, int(np.count_nonzero(p["phase"] == 0))) == inside
        assert sim.interface.initial_counts.tolist() == [inside, 900 - inside]
        np.testing.assert_allclose(sim.interface.total_mass,
                                   [2.0 * inside * DX * DX, (900 - inside) * DX * DX], rtol=1e-13)


def test_level_set_from_interface_points_is_the_signed_distance(tmp_path):
    """Eq. (18) from 720 points on the circle with outward normals: phi is the distance
    to the circle up to r (1 - cos(pi/720)) <= 1e-5 (the nearest point is at most half a
    spacing of the points away in angle)."""
    theta = (np.arange(720) + 0.5) * 2 * np.pi / 720
    normals = np.stack([np.cos(theta), np.sin(theta)], axis=1)
    points = 0.5 + 0.4 * normals
    path = tmp_path / "circle.txt"
    np.savetxt(path, np.hstack([points, normals]), header="x y nx ny")
    text = open(CASE).read().replace('level_set = "sqrt((x - 0.5)**2 + (y - 0.5)**2) - 0.4"',
                                     'points = "circle.txt"')
    case_path = tmp_path / "rv.toml"
    case_path.write_text(text)
    case = load_case(str(case_path))
    x, _ = whole_lattice(case.box, 0.02)
    phi = two_phase.initial_level_set(case, x)
    assert np.max(np.abs(phi - disc(x))) < 1e-5
    assert np.array_equal(two_phase.initial_phases(phi), two_phase.initial_phases(disc(x)))
    with pytest.raises(CaseError, match="need 4 columns"):
        np.savetxt(path, points)
        two_phase.initial_level_set(case, x)


# -- the correction (19)-(23) and the switch ---------------------------------------------

def test_taylor_correction_of_a_linear_level_set_is_exact():
    rng = np.random.default_rng(4)
    x = rng.uniform(0, 1, (50, 2))
    delta = rng.uniform(-0.01, 0.01, (50, 2))
    a, b = np.array([0.7, -1.3]), 0.2
    corrected = two_phase.level_set_correction(x @ a + b, np.tile(a, (50, 1)), delta)
    np.testing.assert_allclose(corrected, (x + delta) @ a + b, rtol=0, atol=1e-15)


@pytest.mark.mpi3
def test_sph_gradient_of_a_linear_level_set_on_the_lattice(comm):
    """With grad phi by (20) on the periodic lattice (h = dx): the lattice sums of form (6)
    reproduce a linear gradient to 7e-4 relative (measured), so phi' is that close."""
    cloud = periodic_cloud(comm, 2, 30)
    a = np.array([0.7, -1.3])
    phi_all = cloud.x @ a + 0.2       # images carry shifted positions: differences are exact
    n = cloud.n_owned
    delta = np.full((n, 2), 0.3 * cloud.dx)
    grad = ops.gradient(cloud.geometry, cloud.volume, phi_all)
    corrected = two_phase.level_set_correction(phi_all[:n], grad, delta)
    exact = (cloud.x[:n] + delta) @ a + 0.2
    scale = np.linalg.norm(a) * np.linalg.norm(delta[0])
    error = float(np.max(np.abs(corrected - exact), initial=0.0)) / scale
    assert comm.allreduce(error, op=MPI.MAX) < 1e-3


def model() -> two_phase.PhaseModel:
    return two_phase.PhaseModel(names=("A", "B"), density=np.array([1000.0, 1.0]),
                                viscosity=np.array([1e-3, 1e-5]),
                                particle_mass=np.array([1000.0, 1.0]) * 0.01 ** 2)


def test_phase_switch_updates_density_viscosity_and_mass_together():
    m = model()
    phase = np.array([0, 0, 1, 1, 0, 1], dtype=np.int32)
    phi = np.array([-1.0, 0.5, 0.2, -0.1, 0.0, 0.0])
    new_phase, changed = two_phase.reassign_phases(phi, phase)
    assert new_phase.tolist() == [0, 1, 1, 0, 0, 1]        # phi = 0 keeps its phase
    assert changed.tolist() == [False, True, False, True, False, False]
    rho, mu, mass = m.density[phase], m.viscosity[phase], np.full(6, 7.0)   # 7: "redistributed"
    rho2, mu2, mass2 = two_phase.apply_phase_properties(new_phase, changed, rho, mu, mass, m)
    assert rho2.tolist() == [1000.0, 1.0, 1.0, 1000.0, 1000.0, 1.0]
    assert mu2.tolist() == [1e-3, 1e-5, 1e-5, 1e-3, 1e-3, 1e-5]
    assert mass2.tolist() == [7.0, 1e-4, 7.0, 0.1, 7.0, 7.0]


@pytest.mark.mpi3
def test_correct_interface_moves_particles_across_a_plane(comm):
    """phi = x - 0.5 on the lattice, every particle shifted by 0.6 dx along x: exactly the
    particles with -0.6 dx < phi < 0 go to phase 1, with phase 1's properties."""
    cloud = periodic_cloud(comm, 2, 30)
    n = cloud.n_owned
    x = cloud.x[:n]
    phi_all = cloud.x[:, 0] - 0.5
    m = model()
    phase = two_phase.initial_phases(phi_all[:n])
    state = ParticleSet({"x": x, "phi": phi_all[:n].copy(), "phase": phase,
                         "rho": m.density[phase], "mu": m.viscosity[phase],
                         "mass": m.particle_mass[phase], "id": cloud.ids[:n]})
    delta = np.zeros((n, 2))
    delta[:, 0] = 0.6 * cloud.dx
    changed = two_phase.correct_interface(
        state, ops.gradient(cloud.geometry, cloud.volume, phi_all), delta, m)
    expected = (phi_all[:n] < 0) & (phi_all[:n] > -0.6 * cloud.dx)
    assert changed == np.count_nonzero(expected)
    assert global_count(comm, changed) == 30                # the column at x = 14.5 dx
    assert np.array_equal(state["phase"], np.where(expected, 1, phase))
    assert np.array_equal(state["rho"], m.density[state["phase"]])
    assert np.array_equal(state["mu"], m.viscosity[state["phase"]])
    assert np.array_equal(state["mass"], m.particle_mass[state["phase"]])


# -- mass redistribution (25) --------------------------------------------------------------

@pytest.mark.mpi3
def test_redistribution_gives_phase_mass_over_global_count(comm):
    rng = np.random.default_rng(comm.rank)
    n = 20 + 7 * comm.rank
    m = model()
    phase = (rng.uniform(size=n) < 0.4).astype(np.int32)
    particles = ParticleSet({"phase": phase, "mass": m.particle_mass[phase], "id": np.arange(n)})
    m.start(comm, particles["phase"], particles["mass"])
    total = m.total_mass.copy()
    before = particles["mass"].copy()
    # no change anywhere: masses untouched
    counts, changed = two_phase.redistribute_masses(comm, particles, m, 0)
    assert changed == 0 and np.array_equal(particles["mass"], before)
    assert counts.tolist() == m.initial_counts.tolist()
    # rank 0 alone switches two particles: every rank redistributes
    if comm.rank == 0:
        particles["phase"] = np.where(np.arange(n) < 2, 1 - phase, phase).astype(np.int32)
    counts, changed = two_phase.redistribute_masses(comm, particles, m, 2 if comm.rank == 0 else 0)
    assert changed == 2
    np.testing.assert_allclose(particles["mass"], (total / counts)[particles["phase"]], rtol=1e-15)
    sums = global_sum(comm, np.bincount(particles["phase"], weights=particles["mass"], minlength=2))
    np.testing.assert_allclose(sums, total, rtol=1e-13)


# -- the geometric measure ----------------------------------------------------------------

@pytest.mark.mpi3
def test_colour_area_of_the_initial_disc(comm, mpi_tmp_path):
    """The colour-function area of the lattice disc (dx = 1/30, grid dx/4) is the exact
    pi 0.4^2 to 1.4% (measured 1.37%: the lattice's staircase), and each fine cell
    belongs to exactly one phase."""
    case = load_case(CASE, SMALL)
    with Simulation(comm, case, mpi_tmp_path, PETSc, overwrite=True, out=io.StringIO()) as sim:
        areas = two_phase.colour_areas(comm, sim.decomposition, sim.particles, sim.h, DX, 4)
        reference = two_phase.level_set_area(comm, sim.decomposition, disc, DX, 4)
    assert abs(reference - np.pi * 0.16) < 1e-3
    assert abs(areas[0] - np.pi * 0.16) / (np.pi * 0.16) < 0.015
    assert abs(areas.sum() - 1.0) < 1e-12


# -- RK4 and the reversed vortex ----------------------------------------------------------

def test_rk4_is_fourth_order():
    def velocity(x, t):
        return np.stack([-np.cos(2 * np.pi * x[:, 0]) * np.sin(2 * np.pi * x[:, 1]),
                         np.sin(2 * np.pi * x[:, 0]) * np.cos(2 * np.pi * x[:, 1])], axis=1)
    x0 = np.array([[0.3, 0.2], [0.6, 0.9]])
    errors = []
    reference = x0
    for _ in range(800):
        reference = rk4_positions(velocity, reference, 0.0, 0.25 / 800)
    for steps in (25, 50):
        x = x0
        for _ in range(steps):
            x = rk4_positions(velocity, x, 0.0, 0.25 / steps)
        errors.append(np.abs(x - reference).max())
    assert 14 < errors[0] / errors[1] < 18


@pytest.mark.mpi3
def test_reversal_without_shifting_recovers_the_disc(comm, mpi_tmp_path):
    summary, sim = run(comm, mpi_tmp_path, *NO_SHIFT)
    particles = sim.particles
    m = summary["metrics"]
    assert summary["steps"] == 100
    assert m["misclassified_fraction"] <= 1e-3          # measured 0
    # no switch: V_A changes only by the order of the sums as particles migrate
    assert m["phase_changes_total"] == 0 and m["max_volume_deviation"] <= 1e-14
    # the particles are back on their lattice sites (RK4: measured 3e-11)
    x0, ids = whole_lattice(sim.box, DX)
    lattice = dict(zip(ids.tolist(), x0))
    back = np.array([lattice[i] for i in particles["id"].tolist()]).reshape(-1, 2)
    shift = np.mod(particles["x"] - back + 0.5, 1.0) - 0.5
    assert comm.allreduce(float(np.abs(shift).max(initial=0.0)), op=MPI.MAX) < 1e-8


@pytest.mark.mpi3
def test_shifting_damages_the_interface_and_the_level_set_recovers_it(comm, mpi_tmp_path):
    """Xu shifting (C = 0.04) without the interface correction leaves particles on the
    wrong side of the returned interface: measured 1.33% (12 of 900 particles). The
    threshold, 0.3%, is three particles: the unshifted run has none. With the level-set
    correction every particle's phase is right (measured 0, the issue asks <= 0.5%)."""
    damaged = run(comm, mpi_tmp_path, *XU_ONLY)[0]["metrics"]
    assert damaged["misclassified_fraction"] > 3e-3
    assert damaged["phase_changes_total"] == 0
    corrected = run(comm, mpi_tmp_path, *XU_LEVEL_SET)[0]["metrics"]
    assert corrected["misclassified_fraction"] <= 5e-3
    assert corrected["misclassified_fraction"] < damaged["misclassified_fraction"] / 2
    # without redistribution the 12 switched particles change V_A (measured 1.8%)
    assert corrected["phase_changes_total"] > 0
    assert corrected["max_volume_deviation"] > 1e-3


@pytest.mark.mpi3
def test_mass_redistribution_conserves_each_phase_volume(comm, mpi_tmp_path):
    summary, sim = run(comm, mpi_tmp_path)
    particles = sim.particles
    m = summary["metrics"]
    assert m["phase_changes_total"] > 0
    assert m["max_volume_deviation_A"] <= 1e-12 and m["max_volume_deviation_B"] <= 1e-12
    assert m["misclassified_fraction"] <= 5e-3
    # eq. (25): m_i = M_P / N_P with the global counts
    counts = [m["count_final_A"], m["count_final_B"]]
    total = sim.interface.total_mass
    n_a = sim.interface.initial_counts[0]
    np.testing.assert_allclose(total, [2.0 * n_a * DX * DX, (900 - n_a) * DX * DX], rtol=1e-13)
    np.testing.assert_allclose(particles["mass"], (total / counts)[particles["phase"]], rtol=1e-12)


@pytest.mark.mpi3
def test_two_phase_projection_step_with_equal_phases_matches_one_phase(comm, mpi_tmp_path):
    """The interface hook in projection_step: a Taylor-Green run split into two phases of
    the same fluid gives the one-phase velocities (to round-off) while phases switch."""
    tg = os.path.join(REPO, "runs", "taylor_green.toml")
    common = ["particles.spacing=0.05", "time.end=0.025", "time.dt=0.0025", "output.every=0"]
    one = load_case(tg, common)
    text = open(tg).read().replace("[phases.fluid]", "[phases.inner]\ndensity = 1.0\n"
                                   "viscosity = 0.01\n[phases.outer]")
    text += '\n[interface]\nlevel_set = "sqrt((x - 0.5)**2 + (y - 0.5)**2) - 0.33"\n'
    two = parse_case(text, tg, common)
    results = []
    for case in (one, two):
        with Simulation(comm, case, mpi_tmp_path, PETSc, overwrite=True, out=io.StringIO()) as sim:
            summary = sim.run()
            results.append((summary, sim.particles["v"].copy(), sim.particles["id"].copy()))
    assert np.array_equal(results[0][2], results[1][2])
    np.testing.assert_allclose(results[1][1], results[0][1], rtol=0, atol=1e-10)
    m = results[1][0]["metrics"]
    assert m["max_volume_deviation"] < 1e-12


# -- the same run on 1, 2 and 3 ranks -------------------------------------------------------

def _mpirun(n: int, outdir: str) -> None:
    env = dict(os.environ, **MPI_ENV)
    command = ["mpirun", "-n", str(n), sys.executable, "-m", "mpisph", CASE, "-o", outdir,
               "--overwrite"]
    for item in [*SMALL, "output.every=50", "interface.area_every=25"]:
        command += ["--set", item]
    result = subprocess.run(command, cwd=REPO, env=env, capture_output=True, text=True,
                            timeout=300)
    assert result.returncode == 0, result.stderr[-2000:]


def _diagnostics(path: str) -> list[dict]:
    with open(path, newline="") as stream:
        return list(csv.DictReader(stream))


@pytest.mark.serial
def test_phase_counts_and_fields_agree_on_one_two_and_three_ranks(tmp_path):
    runs = {}
    for n in (1, 2, 3):
        outdir = str(tmp_path / f"np{n}")
        _mpirun(n, outdir)
        final = read_snapshot(os.path.join(outdir, "snapshots", "step_0000100.h5"))
        order = np.argsort(final["id"])
        runs[n] = (_diagnostics(os.path.join(outdir, "diagnostics.csv")),
                   {k: final[k][order] for k in ("id", "x", "phase", "phi", "mass", "rho")})
    rows1, fields1 = runs[1]
    assert len(rows1) == 101
    assert sum(int(r["phase_changes"]) for r in rows1) > 0
    for n in (2, 3):
        rows, fields = runs[n]
        for a, b in zip(rows1, rows):
            for key in ("step", "phase_changes", "count_A", "count_B"):
                assert a[key] == b[key], (n, a["step"], key)
            for key in ("volume_A", "volume_B", "area_A", "area_B", "max_shift"):
                if a[key] or b[key]:
                    assert float(a[key]) == pytest.approx(float(b[key]), rel=1e-9, abs=1e-15), \
                        (n, a["step"], key)
        assert np.array_equal(fields["id"], fields1["id"])
        assert np.array_equal(fields["phase"], fields1["phase"])
        # the unit box is periodic: x = 0 and x = 1 are one position (round-off may put a
        # particle on a face at one end in one run and at the other in another)
        moved = load_case(CASE).box.minimum_image(fields["x"] - fields1["x"])
        np.testing.assert_allclose(moved, 0.0, rtol=0, atol=1e-10)
        np.testing.assert_allclose(fields["phi"], fields1["phi"], rtol=0, atol=1e-10)
        np.testing.assert_allclose(fields["mass"], fields1["mass"], rtol=1e-12)
