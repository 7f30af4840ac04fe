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
