"""Solid walls (METHOD.md §5, issue #5): ghost particles mirrored across the box faces,
built by the halo on any rank count; Poiseuille flow against the Morris et al. (1997)
series; the same wall run on 1, 2 and 3 ranks."""
import io
import json
import os
import subprocess

import numpy as np
import pytest

from mpisph import operators as ops
from mpisph.case import load_case, parse_case
from mpisph.decomposition import Decomposition, global_rows
from mpisph.domain import Box
from mpisph.metrics import read_columns
from mpisph.errors import CaseError
from mpisph.kernel import SUPPORT
from mpisph.metrics import duct_velocity, poiseuille_velocity
from mpisph.neighbours import find_pairs
from mpisph.particles import ParticleSet
from mpisph.ppe import assemble_csr
from mpisph.simulation import Simulation, lattice_chunk
from mpisph.walls import FREESLIP, NOSLIP, PERIODIC, Walls, clip_shift

from conftest import MPI_ENV, PETSc, PYTHON, REPO

POISEUILLE = os.path.join(REPO, "runs", "poiseuille.toml")
DUCT = os.path.join(REPO, "runs", "duct_poiseuille.toml")
STEADY_L2 = 0.01
LID = np.array([0.7, 0.0, 0.3])   # tangential velocity of the moving upper y wall (3D: x, z)


def wall_cloud(comm, kinds, n):
    """A cell-centred lattice in the unit box with the given face kinds; every owned
    particle has v = (1 + id, 2 + id, ...) / N so that each copy is traceable."""
    dim = len(kinds)
    box = Box(np.zeros(dim), np.ones(dim), tuple(k[0] == PERIODIC for k in kinds))
    velocity = np.zeros((dim, 2, dim))
    if kinds[1][1] == NOSLIP:
        velocity[1, 1] = LID[:dim] * (np.arange(dim) != 1)
    walls = Walls(tuple(kinds), velocity)
    dx = 1.0 / n
    x, ids = lattice_chunk(comm, box, dx)
    v = (ids[:, None] + 1.0 + np.arange(dim)[None, :]) / n ** dim
    decomposition = Decomposition(comm, box, SUPPORT * dx, min_width=dx, walls=walls)
    decomposition.partition(x)
    owned = decomposition.migrate(ParticleSet({"x": x, "v": v, "id": ids}))
    halo = decomposition.build_halo(owned["x"])
    rows = global_rows(comm, len(owned))
    return dict(
        box=box, walls=walls, dx=dx, n_owned=len(owned), halo=halo,
        x=np.concatenate((owned["x"], halo.exchange_positions(owned["x"]))),
        v=np.concatenate((owned["v"], halo.exchange_velocity(owned["v"]))),
        v_reflected=np.concatenate((owned["v"], halo.exchange_velocity(owned["v"], reflected=True))),
        ids=np.concatenate((owned["id"], halo.exchange(owned["id"]))),
        rows=np.concatenate((rows, halo.exchange(rows))),
        all_x=np.concatenate(comm.allgather(owned["x"])),
        all_v=np.concatenate(comm.allgather(owned["v"])),
        all_ids=np.concatenate(comm.allgather(owned["id"])),
        all_rows=np.concatenate(comm.allgather(rows)))


def expected_copy(c, partner_x, partner_v, copy_x):
    """The mirror map and velocity rule, independently of walls.py: the walls applied one
    after the other, averaged over the orders (they differ at a moving wall's corner)."""
    import itertools
    dim = len(partner_x)
    orders = list(itertools.permutations(range(dim)))
    return sum(_mirrored_velocity(c, partner_x, partner_v, copy_x, order)
               for order in orders) / len(orders)


def _mirrored_velocity(c, partner_x, partner_v, copy_x, order):
    v = partner_v.copy()
    for a in order:
        if np.isclose(copy_x[a], partner_x[a], atol=1e-12):
            continue
        if c["box"].periodic[a]:
            assert np.isclose(abs(copy_x[a] - partner_x[a]), 1.0, atol=1e-12)
            continue
        side = 0 if copy_x[a] < 0 else 1
        assert np.isclose(copy_x[a], 2.0 * side - partner_x[a], atol=1e-12), "mirror position"
        kind = c["walls"].kinds[a][side]
        if kind == NOSLIP:
            v = 2.0 * c["walls"].velocity[a, side] - v
        else:
            assert kind == FREESLIP
            v[a] = -v[a]
    return v


KINDS_2D = [(FREESLIP, FREESLIP), (NOSLIP, NOSLIP)]
KINDS_3D = [(NOSLIP, NOSLIP), (NOSLIP, NOSLIP), (PERIODIC, PERIODIC)]


@pytest.mark.mpi3
@pytest.mark.parametrize("kinds,n", [(KINDS_2D, 12), (KINDS_3D, 8)], ids=["2d", "3d"])
def test_ghosts_mirror_positions_velocities_and_rows(comm, kinds, n):
    """Every halo copy is its partner shifted (periodic) or mirrored across one, two
    (corner: ghost of a ghost) or three walls, with the no-slip (2 u_wall - v, a moving
    wall included) or free-slip (normal part mirrored) velocity and the partner's row."""
    c = wall_cloud(comm, kinds, n)
    by_id = np.argsort(c["all_ids"])
    partner = by_id[np.searchsorted(c["all_ids"][by_id], c["ids"])]
    ghosts = 0
    corners = 0
    for k in range(c["n_owned"], len(c["x"])):
        p = partner[k]
        want = expected_copy(c, c["all_x"][p], c["all_v"][p], c["x"][k])
        np.testing.assert_allclose(c["v"][k], want, rtol=0, atol=1e-14)
        # the divergence's rule on either kind: each mirrored axis's component reversed
        mirrored = ~np.asarray(c["box"].periodic) & ((c["x"][k] < 0) | (c["x"][k] > 1))
        np.testing.assert_allclose(c["v_reflected"][k],
                                   np.where(mirrored, -1.0, 1.0) * c["all_v"][p],
                                   rtol=0, atol=1e-14)
        assert c["rows"][k] == c["all_rows"][p]
        outside = np.sum((c["x"][k] < 0) | (c["x"][k] > 1))
        ghosts += outside > 0
        corners += outside > 1
    totals = comm.allreduce(np.array([ghosts, corners]))
    assert totals[0] > 0 and totals[1] > 0


@pytest.mark.mpi3
@pytest.mark.parametrize("kinds,n", [(KINDS_2D, 12), (KINDS_3D, 8),
                                     ([(NOSLIP, FREESLIP), (PERIODIC, PERIODIC)], 10)],
                         ids=["2d", "3d", "mixed"])
def test_ghosts_complete_the_lattice_up_to_the_walls(comm, kinds, n):
    """On a cell-centred lattice the ghosts continue the lattice across every wall and
    corner, so every particle, next to a wall or a corner or not, has the kernel sum
    of an infinite lattice (a missing or doubled ghost changes it)."""
    c = wall_cloud(comm, kinds, n)
    pairs = find_pairs(c["x"], c["n_owned"], SUPPORT * c["dx"])
    g = ops.PairGeometry.from_pairs(pairs, c["x"], c["dx"])
    density = ops.kernel_sum(g) * c["dx"] ** len(kinds)
    interior = ops.kernel_sum(ops.PairGeometry.from_pairs(
        *_infinite_lattice(len(kinds), c["dx"]))) * c["dx"] ** len(kinds)
    np.testing.assert_allclose(density, interior[0], rtol=1e-12)


def _infinite_lattice(dim, dx):
    r = np.arange(-4, 5) * dx
    x = np.stack(np.meshgrid(*([r] * dim), indexing="ij"), axis=-1).reshape(-1, dim)
    x = np.concatenate((np.zeros((1, dim)), x[np.any(x != 0, axis=1)]))
    return find_pairs(x, 1, SUPPORT * dx), x, dx


@pytest.mark.mpi3
def test_neumann_ghosts_keep_rows_summing_to_zero(comm):
    """The ghost's PPE unknown is its partner's: no extra column, each row sums to zero."""
    c = wall_cloud(comm, KINDS_2D, 12)
    pairs = find_pairs(c["x"], c["n_owned"], SUPPORT * c["dx"])
    g = ops.PairGeometry.from_pairs(pairs, c["x"], c["dx"])
    volume = np.full(len(c["x"]), c["dx"] ** 2)
    coefficients = ops.pressure_laplacian_coefficients(g, volume, np.ones(len(c["x"])))
    first = int(c["rows"][0]) if c["n_owned"] else 0
    indptr, indices, values = assemble_csr(g, coefficients, c["rows"], first)
    assert indices.max() < 144
    sums = np.add.reduceat(values, indptr[:-1]) if len(values) else np.zeros(0)
    np.testing.assert_allclose(sums, 0.0, atol=1e-10 * np.abs(values).max())


def _self_reflecting_field(x):
    """u = (sin 2 pi x cos pi y, sin pi y): even in y about y = 0 and 1 in its first
    component, odd in its second, so its reflection across either wall is itself."""
    return np.column_stack((np.sin(2 * np.pi * x[:, 0]) * np.cos(np.pi * x[:, 1]),
                            np.sin(np.pi * x[:, 1])))


def _div_and_grad(comm, x_all, n_owned, v_all, dx):
    """Gathered over the ranks, sorted by lattice cell: cells, div v, grad v."""
    pairs = find_pairs(x_all, n_owned, SUPPORT * dx)
    g = ops.PairGeometry.from_pairs(pairs, x_all, dx)
    volume = np.full(len(x_all), dx ** 2)
    cells = np.floor(x_all[:n_owned] / dx).astype(np.int64)
    div = ops.divergence(g, volume, v_all)
    grad = ops.gradient(g, volume, v_all).reshape(n_owned, -1)
    cells, div, grad = (np.concatenate(comm.allgather(a)) for a in (cells, div, grad))
    order = np.lexsort(cells.T[::-1])
    return cells[order], div[order], grad[order]


@pytest.mark.mpi3
def test_reflected_ghosts_give_the_divergence_and_gradient_of_the_reflected_field(comm):
    """div v (12) and grad v (17) next to no-slip walls y = 0, 1 (periodic in x), with
    the ghosts' velocity reflected (the rule div v* and the Taylor correction use), are
    those of the same lattice and field continued periodically across y = 0 and 2: to
    round-off, on every row.  The no-slip ghost (2 u_wall - u, the viscous term's)
    reverses u_x there and is not: its wall rows' divergence is off by more than the
    interior's own error (checked, so that the test can fail)."""
    n = 16
    c = wall_cloud(comm, [(PERIODIC, PERIODIC), (NOSLIP, NOSLIP)], n)
    dx, k = c["dx"], c["n_owned"]
    u = _self_reflecting_field(c["x"][:k])
    reflected = np.concatenate((u, c["halo"].exchange_velocity(u, reflected=True)))
    cells, div, grad = _div_and_grad(comm, c["x"], k, reflected, dx)

    # the periodic continuation: y in [0, 2), the field itself (its own reflection)
    box = Box(np.zeros(2), np.array([1.0, 2.0]), (True, True))
    x, ids = lattice_chunk(comm, box, dx)
    decomposition = Decomposition(comm, box, SUPPORT * dx, min_width=dx)
    decomposition.partition(x)
    owned = decomposition.migrate(ParticleSet({"x": x, "id": ids}))["x"]
    halo = decomposition.build_halo(owned)
    x_all = np.concatenate((owned, halo.exchange_positions(owned)))
    v = _self_reflecting_field(owned)
    cells_p, div_p, grad_p = _div_and_grad(comm, x_all, len(owned),
                                           np.concatenate((v, halo.exchange(v))), dx)
    lower = cells_p[:, 1] < n
    np.testing.assert_array_equal(cells, cells_p[lower])
    scale = 2 * np.pi
    np.testing.assert_allclose(div, div_p[lower], rtol=0, atol=1e-12 * scale)
    np.testing.assert_allclose(grad, grad_p[lower], rtol=0, atol=1e-12 * scale)

    no_slip = np.concatenate((u, c["halo"].exchange_velocity(u)))
    _, div_no_slip, _ = _div_and_grad(comm, c["x"], k, no_slip, dx)
    centre = (cells[:, 1] + 0.5) * dx
    exact = (2 * np.pi * np.cos(2 * np.pi * (cells[:, 0] + 0.5) * dx) + np.pi) * np.cos(np.pi * centre)
    wall_rows = (centre < 2 * dx) | (centre > 1 - 2 * dx)
    interior_error = np.max(np.abs(div - exact)[~wall_rows])
    assert np.max(np.abs(div_no_slip - exact)[wall_rows]) > 3 * interior_error


def test_shift_is_clipped_inside_the_walls():
    x = np.array([[0.05, 0.5], [0.5, 0.99], [0.5, 0.001]])
    delta = np.array([[-0.2, 0.0], [0.0, 0.5], [0.0, -0.1]])
    low, high = np.array([-np.inf, 0.0]), np.array([np.inf, 1.0])
    out = x + clip_shift(x, delta, low, high, 0.01)
    np.testing.assert_allclose(out, [[-0.15, 0.5], [0.5, 0.99], [0.5, 0.001]])


def test_wall_settings_are_checked():
    text = open(POISEUILLE).read().split("[analytic]")[0]   # its benchmark wants walls at rest
    with pytest.raises(CaseError, match="walls.lower.*axis x is periodic"):
        parse_case(text.replace('lower = ["periodic", "noslip"]', 'lower = ["noslip", "noslip"]'))
    with pytest.raises(CaseError, match="tangential"):
        parse_case(text + '', overrides=["walls.velocity_ymax=[1.0, 0.5]"])
    with pytest.raises(CaseError, match="only no-slip walls move"):
        parse_case(text, overrides=["walls.upper=[\"periodic\", \"freeslip\"]",
                                    "walls.velocity_ymax=[1.0, 0.0]"])
    case = parse_case(text, overrides=["walls.velocity_ymax=[2.0, 0.0]"])
    walls = Walls.from_case(case)
    assert walls.kinds == ((PERIODIC, PERIODIC), (NOSLIP, NOSLIP))
    np.testing.assert_array_equal(walls.velocity[1, 1], [2.0, 0.0])


def test_series_solution_starts_at_rest_and_reaches_the_parabola():
    y = np.linspace(0, 1, 41)
    assert np.max(np.abs(poiseuille_velocity(y, 0.0, 8.0, 1.0, 1.0))) < 1e-5
    np.testing.assert_allclose(poiseuille_velocity(y, 5.0, 8.0, 1.0, 1.0), 4 * y * (1 - y),
                               atol=1e-12)


@pytest.mark.serial
def test_poiseuille_transient_matches_the_series(comm, mpi_tmp_path):
    """30 particles across, t = 0.02 (144 steps): relative L2 error of u(y) vs the series
    0.43% (measured; 0.51% without the case's laplacian_correction); no transverse flow,
    no particle through a wall."""
    case = load_case(POISEUILLE, ["time.end=0.02"])
    with Simulation(comm, case, mpi_tmp_path, PETSc, overwrite=True, out=io.StringIO()) as sim:
        summary = sim.run()
    m = summary["metrics"]
    assert summary["steps"] == 144
    assert m["poiseuille_l2_error"] < 0.005
    assert m["poiseuille_max_transverse_velocity"] < 1e-4


@pytest.mark.slow
@pytest.mark.serial
def test_poiseuille_steady_profile_stays_within_the_ceiling(comm, mpi_tmp_path):
    """The issue's ceiling, a steady-state L2 error <= 1% at 30 particles across, checked
    where it is cheap: started from the exact parabola, the profile stays within 0.3% of
    it over two relaxation times L^2/(pi^2 nu) (measured 0.18%, 0.14%, 0.21%, 0.16% at
    t = 0.05, 0.1, 0.15, 0.2).  The run from rest (README) is steady from t = 0.7 to 1.5
    within 0.28-0.44% of the parabola: the error fluctuates as the rows slide past each
    other and the kernel sums between rows change with their alignment."""
    case = load_case(POISEUILLE, ["time.end=0.2", 'initial.velocity=["4*y*(1 - y)", "0"]',
                                  "analytic.history_interval=0.05"])
    with Simulation(comm, case, mpi_tmp_path, PETSc, overwrite=True, out=io.StringIO()) as sim:
        summary = sim.run()
    m = summary["metrics"]
    history = [e["poiseuille_steady_l2_error"] for e in m["error_history"]]
    assert len(history) == 4
    assert max(history) < STEADY_L2
    assert max(history) < 0.003
    assert m["poiseuille_max_transverse_velocity"] < 3e-4      # measured 1.35e-4


def test_duct_series_starts_at_rest_and_meets_whites_centre_value():
    """metrics.duct_velocity: at rest at t = 0, the steady centre value of a square duct
    u_max = 0.2947 F a^2 / nu with a the half-width (White, Viscous Fluid Flow, sec.
    3-3.3: 0.07367 for width 1), zero on the walls, symmetric under y <-> z, and in the
    middle of a duct 20 times as tall as wide the plane flow's series (poiseuille_velocity)
    at every t.  "Zero" and "symmetric" to the truncation of the series (100 odd terms:
    4e-7 of the peak at the walls)."""
    y = np.linspace(0.0, 1.0, 21)
    yy, zz = np.meshgrid(y, y)
    assert np.max(np.abs(duct_velocity(yy.ravel(), zz.ravel(), 0.0, 8.0, 1.0, 1.0, 1.0))) < 1e-6 * 8
    centre = duct_velocity(np.array([0.5]), np.array([0.5]), np.inf, 1.0, 1.0, 1.0, 1.0)[0]
    assert centre == pytest.approx(0.2947 * 0.25, rel=2e-4)
    for t in (0.01, 0.05, np.inf):
        u = duct_velocity(yy.ravel(), zz.ravel(), t, 8.0, 1.0, 1.0, 1.0).reshape(yy.shape)
        np.testing.assert_allclose(u, u.T, atol=1e-6)      # the sums' truncation
        wide = duct_velocity(y, np.full_like(y, 10.0), t, 8.0, 1.0, 1.0, 20.0)
        np.testing.assert_allclose(wide, poiseuille_velocity(y, t, 8.0, 1.0, 1.0), atol=1e-10)
    assert np.max(np.abs(u[[0, -1], :])) < 1e-6 and np.max(np.abs(u[:, [0, -1]])) < 1e-6   # walls


@pytest.mark.serial
def test_duct_start_up_matches_the_series(comm, mpi_tmp_path):
    """runs/duct_poiseuille.toml (3D, no-slip on four walls that meet along four edges)
    with the paper's explicit viscous step to t = 0.02, 64 steps: u(y, z) against the
    start-up series, relative L2 error measured 1.61% (0.72% at 30 particles across, 144
    steps); no transverse flow."""
    case = load_case(DUCT, ["time.end=0.02", 'viscosity.scheme="explicit"',
                            "analytic.history_interval=0.01"])
    with Simulation(comm, case, mpi_tmp_path, PETSc, overwrite=True, out=io.StringIO()) as sim:
        summary = sim.run()
    m = summary["metrics"]
    assert summary["steps"] == 64
    assert m["poiseuille_l2_error"] < 0.02
    assert m["poiseuille_max_transverse_velocity"] < 1e-4


def test_duct_reaches_the_steady_series(comm, mpi_tmp_path):
    """runs/duct_poiseuille.toml as it stands (implicit viscous step, 21 steps to t = 0.4,
    on 1 and 2 ranks): the steady profile within 0.89% of the series (measured; 0.92%
    against the series at t = 0.4, 1.26% without the case's laplacian_correction); the
    transverse velocity 3e-5 of the peak."""
    case = load_case(DUCT, [])
    with Simulation(comm, case, mpi_tmp_path, PETSc, overwrite=True, out=io.StringIO()) as sim:
        summary = sim.run()
    m = summary["metrics"]
    history = [e["poiseuille_steady_l2_error"] for e in m["error_history"]]
    assert len(history) == 4
    assert m["poiseuille_steady_l2_error"] < STEADY_L2 * 1.2
    assert m["poiseuille_max_transverse_velocity"] < 1e-4


@pytest.mark.parametrize("spacing,steps,bound", [(0.025, 40, 0.017), (0.0125, 128, 0.0065)])
def test_a_started_wall_drags_the_fluid_as_stokes_first_problem(comm, mpi_tmp_path, spacing,
                                                                 steps, bound):
    """runs/stokes_first_problem.toml (the wall at y = 0 started at U = 1, nu = 0.01) to
    t = 0.25, where the layer sqrt(nu t) is 2 and 4 spacings thick: the velocity against
    U erfc(y / (2 sqrt(nu t))), relative L2 error measured 1.41% and 0.52% (6.5% at
    dx = 0.05, where the layer is one spacing: README, "Walls")."""
    case = load_case(os.path.join(REPO, "runs", "stokes_first_problem.toml"),
                     [f"particles.spacing={spacing}"])
    with Simulation(comm, case, mpi_tmp_path, PETSc, overwrite=True, out=io.StringIO()) as sim:
        summary = sim.run()
    assert summary["steps"] == steps
    assert summary["metrics"]["velocity_l2_error"] < bound


def test_the_duct_and_plate_benchmarks_need_resting_no_slip_walls():
    """analytic.kind = "poiseuille" in 3D: the z faces walls make it the duct, whose
    walls must be no-slip and at rest as the plates' must."""
    with pytest.raises(CaseError, match=r"needs no-slip walls on the z faces, got "
                                        r"walls.upper\[2\] = \"freeslip\""):
        load_case(DUCT, ['walls.upper=["periodic", "noslip", "freeslip"]'])
    with pytest.raises(CaseError, match=r"needs walls at rest, got walls.velocity_ymax"):
        load_case(DUCT, ["walls.velocity_ymax=[1.0, 0.0, 0.0]"])
    with pytest.raises(CaseError, match=r"needs no-slip walls on the y faces"):
        load_case(POISEUILLE, ['walls.lower=["periodic", "freeslip"]'])
    load_case(DUCT, ["domain.periodic=[true, false, true]",
                     'walls.lower=["periodic", "noslip", "periodic"]',
                     'walls.upper=["periodic", "noslip", "periodic"]'])   # plates in 3D


@pytest.mark.serial
@pytest.mark.parametrize("viscous_scheme,no_slip_in", [("explicit", "all"), ("implicit", "all"),
                                                       ("implicit", "viscous")])
def test_walls_give_the_same_run_on_1_2_and_3_ranks(tmp_path, viscous_scheme, no_slip_in):
    """A lid-driven box (no-slip, moving lid and free-slip walls, corners) for 10 steps:
    final x, v, p by id agree to 1e-8 absolute + 1e-12 relative on 1, 2 and 3 ranks;
    with the implicit viscous step too (its solve at rtol 1e-12: its matrix and the
    wall rule in it are split over the ranks), and with the no-slip ghost velocity in
    the viscous term only (the reflected ghosts of div v* and the Taylor correction)."""
    from mpisph.io import read_snapshot
    env = dict(os.environ, **MPI_ENV)
    overrides = ["particles.spacing=0.05", "time.end=0.05", "time.dt=0.005",
                 "time.steady_tolerance=1e-12", "output.every=0", "walls.lower=[\"freeslip\", \"noslip\"]",
                 f"viscosity.scheme={viscous_scheme}", "viscosity.rtol=1e-12",
                 f'walls.no_slip_in="{no_slip_in}"']
    results = {}
    for n in (1, 2, 3):
        out = tmp_path / f"run{n}"
        args = ["mpirun", "-n", str(n), PYTHON, "-m", "mpisph",
                os.path.join(REPO, "runs", "lid_driven_cavity.toml"), "-o", str(out)]
        for item in overrides:
            args += ["--set", item]
        done = subprocess.run(args, capture_output=True, text=True, cwd=REPO, env=env,
                              timeout=120)
        assert done.returncode == 0, done.stderr
        data = read_snapshot(str(out / "snapshots" / "step_0000010.h5"))
        order = np.argsort(data["id"])
        results[n] = {k: data[k][order] for k in ("x", "v", "p")}
        summary = json.loads((out / "summary.json").read_text())
        assert summary["steps"] == 10
    for n in (2, 3):
        for k in ("x", "v", "p"):
            np.testing.assert_allclose(results[n][k], results[1][k], rtol=1e-12, atol=1e-8,
                                       err_msg=f"{k} on {n} ranks")


@pytest.mark.serial
@pytest.mark.parametrize("no_slip_in", ["all", "viscous"])
def test_cavity_stops_at_the_steady_state(comm, mpi_tmp_path, no_slip_in):
    """A coarse cavity (dx = 1/20) stops once the kinetic energy changes by less than
    1e-2 per unit time over a window of 1, long before time.end.  Its centreline
    deviations from Ghia et al. are at the mercy of round-off: over seven runs that
    differ only in the solver's round-off (rtol 1e-8/1e-10/1e-12, BoomerAMG set up on
    A or on the 1.8 h / 2.1 h pairs) it stopped at t = 4.0-5.8, with max deviations
    0.024-0.042 (u and v) and RMS deviations 0.013-0.026 (the later the stop, the
    smaller).  The bounds sit above that spread.  With walls.no_slip_in = "viscous"
    (the no-slip ghost velocity in the viscous term only) the same bounds hold: measured
    max 0.019 / 0.024 and RMS 0.012 / 0.015 (u / v), the default 0.023 / 0.017 and
    0.014 / 0.011 on the same code (at dx = 1/50 "viscous" is 2.5-3 times closer: README,
    Walls)."""
    case = load_case(os.path.join(REPO, "runs", "lid_driven_cavity.toml"),
                     ["particles.spacing=0.05", "time.steady_tolerance=1e-2", "output.every=0",
                      f'walls.no_slip_in="{no_slip_in}"'])
    with Simulation(comm, case, mpi_tmp_path, PETSc, overwrite=True, out=io.StringIO()) as sim:
        summary = sim.run()
    m = summary["metrics"]
    assert m["steady"] and m["steady_relative_change"] < 1e-2
    assert 1.0 < summary["time"] < 20.0
    assert m["cavity_max_u_deviation"] < 0.05 and m["cavity_max_v_deviation"] < 0.05
    reference = read_columns(os.path.join(REPO, "runs", "data", "ghia1982_re100.csv"))
    for axis, along in (("u", "y"), ("v", "x")):
        inner = np.isfinite(reference[along]) & (reference[along] > 0) & (reference[along] < 1)
        deviation = np.asarray(m[f"cavity_centreline_{axis}"]) - reference[axis][inner]
        assert np.sqrt(np.mean(deviation ** 2)) < 0.03, axis


def test_a_particle_beyond_a_wall_stops_the_run(comm, mpi_tmp_path):
    """The check after every step: SolverError naming the step, the particle id and its
    position, raised on every rank."""
    from mpisph.errors import SolverError
    case = load_case(POISEUILLE, ["time.end=0.001"])
    with Simulation(comm, case, mpi_tmp_path, PETSc, overwrite=True, out=io.StringIO()) as sim:
        p = sim.particles
        target = int(comm.allreduce(int(p["id"].min(initial=10 ** 9)), op=_mpi_min()))
        mine = np.flatnonzero(p["id"] == target)
        if len(mine):
            p["x"][mine[0], 1] = 1.0 + 1e-3
        with pytest.raises(SolverError, match=rf"particle id {target} left the box through a "
                                              r"wall at step 0 \(t = 0\): at \(.*, 1\.001\)"):
            sim.check_finite()


def _mpi_min():
    from mpi4py import MPI
    return MPI.MIN


def test_ghia_tables_share_their_points_and_meet_the_walls():
    """Ghia et al. (1982) tabulate every Re at the same 17 grid points of their 129 x 129
    grid: the Re = 100 and Re = 1000 files agree on y and x, and both end at the wall
    values (u = 1 on the lid, 0 on the other walls; v = 0 on the side walls)."""
    from mpisph.metrics import read_columns
    tables = [read_columns(os.path.join(REPO, "runs", "data", f"ghia1982_re{re}.csv"))
              for re in (100, 1000)]
    for name in ("y", "x"):
        np.testing.assert_array_equal(tables[0][name], tables[1][name])
        points = tables[0][name]
        assert len(points) == 17 and np.all(np.diff(points) < 0)
        # every point is a node of the 129-point grid, to the table's 4 decimals
        np.testing.assert_allclose(points * 128, np.rint(points * 128), atol=128 * 6e-5)
    for t in tables:
        assert (t["u"][0], t["u"][-1], t["v"][0], t["v"][-1]) == (1.0, 0.0, 0.0, 0.0)
    # Re = 1000: the stronger vortex (Table I minimum u = -0.38289 at y = 0.1719)
    assert tables[1]["u"].min() < tables[0]["u"].min()


def test_closest_pair_leaves_out_a_particles_own_ghost():
    """Near a wall a particle's own mirror image is 2d away: not clustering.  With the
    identity (global row) of every copy, the closest pair skips it and finds the next
    particle (its ghost, farther, stays in the sum)."""
    x = np.array([[0.5, 0.1], [0.5, -0.1], [0.8, -0.15], [0.8, 0.15]])   # owned 0, its ghost,
    rows = np.array([0, 0, 1, 1])                                      # another's ghost, it
    g = ops.PairGeometry.from_pairs(find_pairs(x, 1, SUPPORT * 0.2), x, 0.2)
    assert ops.closest_pair(g) == pytest.approx((0.2, 0))
    distance, i = ops.closest_pair(g, rows)
    assert i == 0 and distance == pytest.approx(np.hypot(0.3, 0.05))
    assert ops.closest_pair(g, np.zeros(4, dtype=int)) == (float("inf"), -1)
