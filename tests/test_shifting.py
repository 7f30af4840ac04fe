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


@pytest.mark.mpi3
def test_perturbed_lattice_relaxes_toward_uniform_spacing(comm):
    n, dim = 32, 2
    dx = 1.0 / n
    h = dx
    box = Box(np.zeros(dim), np.ones(dim), (True, True))
    x, ids = lattice_chunk(comm, box, dx)
    noise = np.random.default_rng(3).uniform(-0.25 * dx, 0.25 * dx, size=(n * n, dim))
    particles = ParticleSet({"x": box.wrap(x + noise[ids]), "id": ids})
    decomposition = Decomposition(comm, box, SUPPORT * h, min_width=dx)
    decomposition.partition(particles["x"])
    spreads = []
    for _ in range(30):
        particles = decomposition.migrate(particles)
        x = particles["x"]
        halo = decomposition.build_halo(x)
        x_all = np.concatenate((x, halo.exchange_positions(x)))
        g = ops.PairGeometry.from_pairs(find_pairs(x_all, len(x), SUPPORT * h), x_all, h)
        spreads.append(nearest_distance_spread(comm, g))
        # alpha = v_max dt = dx / 4: a shift of a few percent of dx per iteration
        delta = shifting.xu_displacement(g, 0.1, 1.0, 0.25 * dx)
        particles["x"] = x + delta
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
