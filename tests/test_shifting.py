"""Xu particle shifting, eqs. (15)-(17)."""
import numpy as np
import pytest

from mpisph import operators as ops
from mpisph import shifting
from mpisph.decomposition import Decomposition
from mpisph.domain import Box
from mpisph.kernel import SUPPORT
from mpisph.neighbours import find_pairs
from mpisph.parallel import global_max, global_sum
from mpisph.particles import ParticleSet
from mpisph.simulation import lattice_chunk
from sph_setup import periodic_cloud


def nearest_distance_spread(comm, g: ops.PairGeometry):
    """Relative standard deviation of each particle's nearest-neighbour distance."""
    nearest = np.full(g.n_owned, np.inf)
    np.minimum.at(nearest, g.i, g.r)
    s = global_sum(comm, np.array([nearest.sum(), (nearest ** 2).sum(), len(nearest)]))
    mean = s[0] / s[2]
    return np.sqrt(s[1] / s[2] - mean ** 2) / mean


def relaxing_lattice(comm, n: int, iterations: int, amplitude: float = 0.25, seed: int = 3):
    """A periodic n x n lattice perturbed by +-amplitude dx (the same noise on any rank
    count), decomposed over the ranks.  Yields, per iteration, (particles, owned + halo
    positions, geometry at h = dx): the caller moves ``particles["x"]`` before the next."""
    dim = 2
    dx = 1.0 / n
    box = Box(np.zeros(dim), np.ones(dim), (True, True))
    x, ids = lattice_chunk(comm, box, dx)
    noise = np.random.default_rng(seed).uniform(-amplitude * dx, amplitude * dx, size=(n * n, dim))
    particles = ParticleSet({"x": box.wrap(x + noise[ids]), "id": ids})
    decomposition = Decomposition(comm, box, SUPPORT * dx, min_width=dx)
    decomposition.partition(particles["x"])
    for _ in range(iterations):
        particles = decomposition.migrate(particles)
        x = particles["x"]
        halo = decomposition.build_halo(x)
        x_all = np.concatenate((x, halo.exchange_positions(x)))
        yield particles, x_all, ops.PairGeometry.from_pairs(find_pairs(x_all, len(x), SUPPORT * dx),
                                                            x_all, dx)


@pytest.mark.mpi3
def test_perturbed_lattice_relaxes_toward_uniform_spacing(comm):
    dx = 1.0 / 32
    spreads = []
    for particles, _, g in relaxing_lattice(comm, 32, 30):
        spreads.append(nearest_distance_spread(comm, g))
        # alpha = v_max dt = dx / 4: a shift of a few percent of dx per iteration
        delta = shifting.xu_displacement(g, 0.1, 1.0, 0.25 * dx)
        particles["x"] = particles["x"] + delta
    # measured: 0.147 -> 0.014 within 15 iterations, then a floor of about 0.015
    # set by the fixed shift amplitude
    assert spreads[-1] < 0.15 * spreads[0], spreads
    assert all(b < a for a, b in zip(spreads[:12], spreads[1:12])), spreads


@pytest.mark.mpi3
def test_uniform_lattice_is_not_shifted(comm):
    c = periodic_cloud(comm, 2, 24, perturb=0.0)
    # interior symmetry: the Xu sum cancels (up to round-off at r = 3h)
    shifts = shifting.xu_displacement(c.geometry, 0.1, 1.0, c.dx)
    assert global_max(comm, np.abs(shifts).max(initial=0.0)) < 0.1 * 0.1 * c.dx


def test_taylor_correction_of_linear_field_is_exact_with_its_gradient():
    rng = np.random.default_rng(0)
    x = rng.uniform(size=(100, 3))
    a, b = np.array([0.3, -2.0, 1.1]), 0.7
    delta = rng.normal(scale=0.01, size=(100, 3))
    f = x @ a + b
    moved = shifting.taylor_correct(f, np.broadcast_to(a, x.shape), delta)
    assert np.allclose(moved, (x + delta) @ a + b, rtol=0, atol=1e-14)
    # vector field: Jacobian (n, k, dim)
    A = rng.normal(size=(2, 3))
    v = x @ A.T
    moved_v = shifting.taylor_correct(v, np.broadcast_to(A, (100, 2, 3)), delta)
    assert np.allclose(moved_v, (x + delta) @ A.T, rtol=0, atol=1e-14)


@pytest.mark.mpi3
def test_taylor_correction_with_sph_gradient_on_lattice(comm):
    c = periodic_cloud(comm, 2, 32)
    a = np.array([1.5, -0.5])
    f = c.x @ a
    grad = ops.gradient(c.geometry, c.volume, f)
    delta = np.random.default_rng(1).normal(scale=0.1 * c.dx, size=(c.n_owned, 2))
    moved = shifting.taylor_correct(f[:c.n_owned], grad, delta)
    exact = (c.x[:c.n_owned] + delta) @ a
    # the lattice gradient is exact to 1e-3 (test_operators): the error is that times |delta||a|
    assert np.abs(moved - exact).max() < 1.5e-3 * np.abs(delta).max() * np.abs(a).sum()


# -- Fickian shifting (Lind et al. 2012) ------------------------------------------

@pytest.mark.mpi3
def test_fickian_shift_vanishes_on_a_perfect_lattice(comm):
    """On a periodic lattice the concentration is uniform and its gradient cancels by
    symmetry: no shift (up to round-off), whatever A."""
    c = periodic_cloud(comm, 2, 24)
    shifts = shifting.fickian_displacement(c.geometry, c.volume, 1.0)
    assert global_max(comm, np.abs(shifts).max(initial=0.0)) < 1e-12 * c.dx
    concentration = shifting.concentration(c.geometry, c.volume)
    assert global_max(comm, np.abs(concentration - concentration.mean()).max(initial=0.0)) < 1e-12


def test_fickian_shift_restores_one_displaced_particle():
    """One particle displaced by e on a lattice: (grad C)_i = -V W''(0) e to first order,
    so delta = -A h^2 V |W''(0)| e = -0.5594 A e in 2D at h = dx (Morris quintic:
    W''(0) = -120 a_2 / h^2, a_2 = 7 / (478 pi h^2)); measured 0.5564 A e, the lattice
    sum of the Hessian over the other particles is not exactly the integral (0.5%)."""
    n, dx = 9, 1.0
    r = (np.arange(n) - n // 2) * dx
    x = np.stack(np.meshgrid(r, r, indexing="ij"), axis=-1).reshape(-1, 2)
    centre = np.flatnonzero(np.all(x == 0, axis=1))[0]
    order = np.r_[centre, np.delete(np.arange(len(x)), centre)]
    x = x[order]
    e = np.array([0.003, -0.002])
    x[0] += e
    g = ops.PairGeometry.from_pairs(find_pairs(x, 1, SUPPORT * dx), x, dx)
    delta = shifting.fickian_displacement(g, np.full(len(x), dx * dx), 1.0)[0]
    expected = -840.0 / (478.0 * np.pi) * e
    np.testing.assert_allclose(delta, expected, rtol=1e-2)


@pytest.mark.mpi3
def test_fickian_concentration_gradient_matches_a_stretched_lattice(comm):
    """Lattice stretched along x, x = xi + (eps / 2 pi) sin(2 pi xi): the concentration is
    C = 1 / (1 + eps cos 2 pi xi), dC/dx = 2 pi eps sin(2 pi xi) / (1 + eps cos 2 pi xi)^3.
    The SPH gradient matches it to the kernel's smoothing and the lattice's quadrature
    error (measured 3.9%, 1.4%, 0.9% at n = 24, 48, 96)."""
    n, eps = 48, 0.2
    box = Box(np.zeros(2), np.ones(2), (True, True))
    dx = 1.0 / n
    xi, ids = lattice_chunk(comm, box, dx)
    x = xi.copy()
    x[:, 0] = xi[:, 0] + eps / (2 * np.pi) * np.sin(2 * np.pi * xi[:, 0])
    particles = ParticleSet({"x": box.wrap(x), "xi": xi[:, 0].copy(), "id": ids})
    decomposition = Decomposition(comm, box, SUPPORT * dx, min_width=dx)
    decomposition.partition(particles["x"])
    particles = decomposition.migrate(particles)
    x = particles["x"]
    halo = decomposition.build_halo(x)
    x_all = np.concatenate((x, halo.exchange_positions(x)))
    g = ops.PairGeometry.from_pairs(find_pairs(x_all, len(x), SUPPORT * dx), x_all, dx)
    volume = np.full(len(x_all), dx * dx)
    phase = 2 * np.pi * particles["xi"]
    exact = 2 * np.pi * eps * np.sin(phase) / (1 + eps * np.cos(phase)) ** 3
    grad = shifting.concentration_gradient(g, volume)
    error = global_sum(comm, np.array([np.sum((grad[:, 0] - exact) ** 2), np.sum(exact ** 2)]))
    assert np.sqrt(error[0] / error[1]) < 0.015
    assert global_max(comm, np.abs(grad[:, 1]).max(initial=0.0)) < 1e-10
    # the shift points down the gradient, from crowded to sparse
    delta = shifting.fickian_displacement(g, volume, 0.5)
    np.testing.assert_allclose(delta, -0.5 * dx * dx * grad)


@pytest.mark.mpi3
def test_fickian_shift_evens_out_the_concentration(comm):
    """A lattice perturbed by 0.25 dx: repeated Fickian shifts (A = 1) reduce the variance
    of the concentration C (measured: by 200 times in 10 iterations)."""
    dx = 1.0 / 32
    box = Box(np.zeros(2), np.ones(2), (True, True))
    variances = []
    for particles, x_all, g in relaxing_lattice(comm, 32, 11):
        volume = np.full(len(x_all), dx * dx)
        c = shifting.concentration(g, volume)
        s = global_sum(comm, np.array([c.sum(), (c * c).sum(), len(c)]))
        variances.append(s[1] / s[2] - (s[0] / s[2]) ** 2)
        particles["x"] = box.wrap(particles["x"] + shifting.fickian_displacement(g, volume, 1.0))
    assert all(b < a for a, b in zip(variances, variances[1:])), variances
    assert variances[-1] < 0.01 * variances[0], variances


def test_shift_rule_dispatches_and_a_bare_float_is_xu():
    c = periodic_cloud(_serial(), 2, 16, perturb=0.2)
    xu = shifting.xu_displacement(c.geometry, 0.1, 2.0, 0.01)
    np.testing.assert_array_equal(shifting.displacement(0.1, c.geometry, c.volume, 2.0, 0.01), xu)
    np.testing.assert_array_equal(
        shifting.displacement(shifting.ShiftRule("xu", 0.1), c.geometry, c.volume, 2.0, 0.01), xu)
    fick = shifting.displacement(shifting.ShiftRule("fickian", 0.3), c.geometry, c.volume, 2.0, 0.01)
    np.testing.assert_array_equal(fick, shifting.fickian_displacement(c.geometry, c.volume, 0.3))
    with pytest.raises(ValueError, match="unknown shifting kind"):
        shifting.ShiftRule("lind", 1.0)


def _serial():
    from mpi4py import MPI
    return MPI.COMM_SELF


def test_a_close_pair_gets_at_most_the_displacement_limit():
    """Xu's 1/r^2 weight kicks a particle of a close pair by more than a spacing in one
    step (C alpha = 0.1 dx here); ``limited`` shortens such displacements to the
    limit, direction kept, and leaves the others bit for bit."""
    n, dx = 9, 1.0
    r = (np.arange(n) - n // 2) * dx
    x = np.stack(np.meshgrid(r, r, indexing="ij"), axis=-1).reshape(-1, 2)
    centre = np.flatnonzero(np.all(x == 0, axis=1))[0]
    x = x[np.r_[centre, np.delete(np.arange(len(x)), centre)]]
    x[0] = x[1] + np.array([0.05, 0.02])      # 0.054 dx from its neighbour
    g = ops.PairGeometry.from_pairs(find_pairs(x, len(x), SUPPORT * dx), x, dx)
    delta = shifting.xu_displacement(g, 0.1, 1.0, 1.0)
    length = np.linalg.norm(delta, axis=1)
    assert length.max() > 2.0 * dx            # the kick the limit is for
    out = shifting.limited(delta, 0.2 * dx)
    kept = length <= 0.2 * dx
    assert kept.any() and np.array_equal(out[kept], delta[kept])
    np.testing.assert_allclose(np.linalg.norm(out[~kept], axis=1), 0.2 * dx, rtol=1e-14)
    np.testing.assert_allclose(out[~kept] / np.linalg.norm(out[~kept], axis=1)[:, None],
                               delta[~kept] / length[~kept, None], rtol=1e-12)
    assert shifting.limited(delta, None) is delta


def test_the_case_sets_the_displacement_limit_in_spacings():
    """shifting.max_displacement (default 0.2) is in particle spacings: the run's shift
    rule carries 0.2 dx; 0 turns the limit off."""
    import os
    from types import SimpleNamespace
    from mpisph.case import load_case
    from mpisph.simulation import Simulation
    path = os.path.join(os.path.dirname(__file__), "..", "runs", "lid_driven_cavity.toml")
    for overrides, kind, limit in (([], "xu", 0.2 / 50), (['shifting.kind="fickian"'], "fickian", 0.2 / 50),
                                   (["shifting.max_displacement=0"], "xu", None)):
        case = load_case(path, overrides)
        assert case.particles.spacing == pytest.approx(1 / 50)
        rule = Simulation.shift_rule(SimpleNamespace(case=case))
        assert rule.kind == kind
        assert rule.limit == (None if limit is None else pytest.approx(limit))


def test_taylor_correction_matches_numpy():
    """The compiled Taylor correction (17) against the einsum it replaced, for a field
    (n,) with its gradient and for (n, k) fields with their Jacobian."""
    rng = np.random.default_rng(3)
    for dim in (2, 3):
        n, k = 50, dim + 2
        delta = rng.normal(size=(n, dim))
        values, jacobian = rng.normal(size=(n, k)), rng.normal(size=(n, k, dim))
        np.testing.assert_allclose(shifting.taylor_correct(values, jacobian, delta),
                                   values + np.einsum("ikj,ij->ik", jacobian, delta), rtol=1e-14)
        np.testing.assert_allclose(shifting.taylor_correct(values[:, 0], jacobian[:, 0], delta),
                                   values[:, 0] + np.einsum("ij,ij->i", jacobian[:, 0], delta),
                                   rtol=1e-14)
        # columns of a larger Jacobian, read in place: the slice's result, bit for bit
        np.testing.assert_array_equal(
            shifting.taylor_correct(values[:, :dim], jacobian, delta, column=0),
            shifting.taylor_correct(values[:, :dim], jacobian[:, :dim, :], delta))
        np.testing.assert_array_equal(
            shifting.taylor_correct(values[:, 1], jacobian, delta, column=dim),
            shifting.taylor_correct(values[:, 1], jacobian[:, dim, :], delta))
    assert shifting.taylor_correct(np.zeros((0, 2)), np.zeros((0, 2, 2)), np.zeros((0, 2))).shape == (0, 2)


def test_taylor_correction_in_place_gives_the_same_bits_in_the_values_array():
    """in_place=True (the step's v^{n+1}, its own array): the new array's values, written
    over the old; values that are no C-contiguous float64 array are refused."""
    rng = np.random.default_rng(4)
    n, dim = 40, 2
    delta, jacobian = rng.normal(size=(n, dim)), rng.normal(size=(n, dim + 1, dim))
    for values, column in ((rng.normal(size=(n, dim)), 0), (rng.normal(size=n), dim)):
        expected = shifting.taylor_correct(values, jacobian, delta, column=column)
        before = values.copy()
        result = shifting.taylor_correct(values, jacobian, delta, column=column, in_place=True)
        assert np.shares_memory(result, values) and np.array_equal(result, expected)
        assert not np.array_equal(values, before)
    strided = rng.normal(size=(n, 2 * dim))[:, ::2]
    with pytest.raises(ValueError, match="in_place"):
        shifting.taylor_correct(strided, jacobian, delta, column=0, in_place=True)


# -- the bounded Taylor correction (shifting.bounded_correction; not in the paper) --

@pytest.mark.mpi3
@pytest.mark.parametrize("dim,n", [(2, 16), (3, 8)])
def test_neighbour_range_is_the_least_and_greatest_within_the_support(comm, dim, n):
    """The compiled range over a particle and its neighbours inside 3h, on a perturbed
    periodic cloud decomposed over the ranks (halo copies included), against numpy on
    the pair geometry (whose pairs are exactly those inside the support)."""
    c = periodic_cloud(comm, dim, n, perturb=0.2)
    f = np.random.default_rng(5).normal(size=(n ** dim, dim))[c.ids]   # by id: any rank count
    pairs = find_pairs(c.x, c.n_owned, SUPPORT * c.dx + 0.5 * c.dx)   # a search radius with skin
    low, high = shifting.neighbour_range(pairs, c.x, c.dx, f)
    g = c.geometry
    expected_low, expected_high = f[:c.n_owned].copy(), f[:c.n_owned].copy()
    for col in range(dim):
        np.minimum.at(expected_low[:, col], g.i, f[g.j, col])
        np.maximum.at(expected_high[:, col], g.i, f[g.j, col])
    np.testing.assert_array_equal(low, expected_low)
    np.testing.assert_array_equal(high, expected_high)
    # pairs beyond the support (the search's skin) are not counted: with them the range
    # would be wider somewhere
    far = shifting._compiled.neighbour_range(c.x, pairs.row_start, pairs.j,
                                             (SUPPORT + 0.5) * c.dx, f)
    assert np.any(far[1] > high) and np.all(far[1] >= high)


def test_bounded_correction_makes_no_new_extremum_and_keeps_smooth_fields():
    """At the fastest particle of a row of speeds, with a one-sided gradient (slow
    particles on one side only, the toe of a surge on a no-slip floor), the plain
    Taylor correction (17) gives it a speed no neighbour has; bounded, it stays within
    its neighbourhood's range.  In a linear field the corrected values of particles with
    a full support of neighbours lie within the range and are kept bit for bit."""
    dx = 1.0
    x = np.stack([np.arange(7.0) * dx, np.zeros(7)], axis=1)
    u = np.array([[1.0, 0.0], [1.2, 0.0], [1.4, 0.0], [2.0, 0.0], [0.1, 0.0], [0.05, 0.0],
                  [0.0, 0.0]])
    pairs = find_pairs(x, len(x), SUPPORT * dx, anchor=np.zeros(2))
    low, high = shifting.neighbour_range(pairs, x, dx, u)
    # particle 3 (u = 2) shifted back, against the gradient the still particles ahead give
    jacobian = np.zeros((7, 2, 2))
    jacobian[3, 0, 0] = -0.6          # du/dx < 0 at the toe (the slow particles ahead)
    delta = np.zeros((7, 2))
    delta[3, 0] = -0.1 * dx
    plain = shifting.taylor_correct(u, jacobian, delta)
    assert plain[3, 0] > u.max()      # the runaway: faster than every neighbour
    kept = shifting.bounded(plain, low, high)
    assert kept[3, 0] == u[3, 0] == high[3, 0]
    np.testing.assert_array_equal(np.delete(kept, 3, axis=0), np.delete(plain, 3, axis=0))
    # a linear field on a 2D lattice, small shifts: nothing clipped
    r = np.arange(9.0) * dx
    lattice = np.stack(np.meshgrid(r, r, indexing="ij"), axis=-1).reshape(-1, 2)
    a = np.array([[0.3, -1.2], [0.8, 0.1]])
    v = lattice @ a.T
    pairs = find_pairs(lattice, len(lattice), SUPPORT * dx, anchor=np.zeros(2))
    low, high = shifting.neighbour_range(pairs, lattice, dx, v)
    shift = np.random.default_rng(2).uniform(-0.1 * dx, 0.1 * dx, size=lattice.shape)
    moved = shifting.taylor_correct(v, np.broadcast_to(a, (len(v), 2, 2)), shift)
    out = shifting.bounded(moved, low, high)
    # inside (a full support of neighbours) nothing is clipped; at the lattice's edge,
    # with no neighbours beyond, a shift outward is an extrapolation and may be
    inside = np.all((lattice >= 3 * dx) & (lattice <= 5 * dx), axis=1)
    np.testing.assert_array_equal(out[inside], moved[inside])
    assert np.all((out >= low) & (out <= high))


def test_the_case_sets_the_bounded_correction():
    """shifting.bounded_correction (default false: the paper's (17)) reaches the rule."""
    import os
    from types import SimpleNamespace
    from mpisph.case import load_case
    from mpisph.simulation import Simulation
    path = os.path.join(os.path.dirname(__file__), "..", "runs", "dam_break.toml")
    for overrides, expected in (([], False), (["shifting.bounded_correction=true"], True),
                                (['shifting.kind="fickian"', "shifting.bounded_correction=true"],
                                 True)):
        rule = Simulation.shift_rule(SimpleNamespace(case=load_case(path, overrides)))
        assert rule.bounded is expected
