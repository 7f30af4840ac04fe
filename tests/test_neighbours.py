"""Cell-list pair search against brute force."""
import numpy as np
import pytest

from mpisph.neighbours import brute_force_pairs, find_pairs


@pytest.mark.parametrize("dim", [2, 3])
@pytest.mark.parametrize("n_owned_fraction", [1.0, 0.6])
def test_matches_brute_force(dim, n_owned_fraction):
    rng = np.random.default_rng(dim)
    x = rng.uniform(-0.3, 1.7, size=(700, dim))
    n_owned = int(n_owned_fraction * len(x))
    radius = 0.21
    pairs = find_pairs(x, n_owned, radius)
    i_ref, j_ref = brute_force_pairs(x, n_owned, radius)
    got = set(zip(pairs.i.tolist(), pairs.j.tolist()))
    assert got == set(zip(i_ref.tolist(), j_ref.tolist()))
    assert len(got) == len(pairs)            # no duplicates
    assert np.all(np.diff(pairs.i) >= 0)     # CSR order
    assert np.all(pairs.i < n_owned)
    counts = np.diff(pairs.row_start)
    assert np.array_equal(counts, np.bincount(pairs.i, minlength=n_owned))


def test_coincident_particles_are_neighbours_not_self():
    x = np.array([[0.0, 0.0], [0.0, 0.0], [0.5, 0.0]])
    pairs = find_pairs(x, 3, 0.1)
    assert sorted(zip(pairs.i.tolist(), pairs.j.tolist())) == [(0, 1), (1, 0)]


def test_empty_and_isolated():
    assert len(find_pairs(np.zeros((0, 2)), 0, 1.0)) == 0
    pairs = find_pairs(np.array([[0.0, 0.0], [5.0, 5.0]]), 2, 1.0)
    assert len(pairs) == 0 and list(pairs.row_start) == [0, 0, 0]


def test_a_search_made_beyond_the_drift_holds_for_less_of_its_skin():
    """The halo holds every particle within the search radius of an owned one at most
    the decomposition's drift outside its sub-box.  One particle e farther out misses
    the pairs in the outer e of its radius, which a search then keeps for less of its
    skin (``Neighbourhood.valid_skin``).  Here A is 0.1 h beyond the drift (x = L + 0.6 h)
    and B's periodic image 3.45 h from it is not in the halo: once the two have come
    0.23 h closer each (2.99 h, within the support), a search holding for the whole
    0.5 h skin would still be kept and miss them; it is made again and finds them."""
    from mpi4py import MPI

    from mpisph.decomposition import Decomposition
    from mpisph.domain import Box
    from mpisph.integrator import Neighbourhood
    from mpisph.kernel import SUPPORT
    h, skin, drift, length = 1.0, 0.5, 0.5, 20.0
    radius = SUPPORT * h + skin
    box = Box([0.0, 0.0], [length, length], (True, True))
    d = Decomposition(MPI.COMM_SELF, box, halo_width=radius + drift, drift=drift)
    x = np.array([[length + drift + 0.1, 10.0], [radius + drift + 0.05, 10.0],
                  [10.0, 10.0]])   # A, B and one far from both
    d.partition(x)
    nb = Neighbourhood(d, h, skin)
    ones = np.ones(len(x))
    nb.build(x, {"mass": ones, "rho": ones, "mu": ones, "row": np.arange(len(x))},
             ids=np.arange(len(x)))
    assert nb.valid_skin == pytest.approx(skin - 0.1)

    def distances_from_a(x_all):
        row = nb.pairs.j[nb.pairs.row_start[0]:nb.pairs.row_start[1]]
        return np.linalg.norm(x_all[row] - x_all[0], axis=1)

    assert len(distances_from_a(nb.positions(x))) == 0    # B's image: not in the halo
    moved = x + np.array([[0.23, 0.0], [-0.23, 0.0], [0.0, 0.0]])
    r = distances_from_a(nb.positions(moved))
    assert nb.rebuilds == 1 and len(r) == 1 and r[0] == pytest.approx(2.99)
    assert r[0] < SUPPORT * h
