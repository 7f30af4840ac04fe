"""Decomposition: RCB partition, migration, halos, rebalancing and its errors.

Every test runs on 1, 2 and 3 ranks and checks rank-count independent facts
against a serial reference built from gathered data.
"""
from __future__ import annotations

import numpy as np
import pytest

from mpisph.decomposition import Decomposition, global_rows
from mpisph.domain import Box
from mpisph.errors import DecompositionError
from mpisph.particles import ParticleSet


# ----------------------------------------------------------------- helpers
def lattice(box: Box, n: tuple[int, ...], jitter: float = 0.0, seed: int = 0):
    """Cell-centred lattice points of ``box`` (global order) and the spacing."""
    spacing = box.length / np.asarray(n)
    axes = [box.lower[a] + (np.arange(n[a]) + 0.5) * spacing[a] for a in range(box.dim)]
    x = np.stack([g.ravel() for g in np.meshgrid(*axes, indexing="ij")], axis=1)
    if jitter:
        x += jitter * spacing * np.random.default_rng(seed).uniform(-1.0, 1.0, x.shape)
    return x, spacing


def corner_blob(box: Box, n: int, seed: int = 1) -> np.ndarray:
    """Random points crowded into the lower corner of ``box``."""
    u = np.random.default_rng(seed).uniform(0.0, 1.0, (n, box.dim))
    return box.lower + box.length * u ** 3


def distribute(comm, x: np.ndarray, start: str = "scattered") -> ParticleSet:
    """Global points split among ranks: index % size == rank, or all on rank 0."""
    ids = np.arange(len(x), dtype=np.int64)
    if start == "scattered":
        mine = ids % comm.size == comm.rank
    else:
        mine = np.full(len(x), comm.rank == 0)
    return ParticleSet({"x": x[mine].copy(), "id": ids[mine]})


def gathered(comm, ids: np.ndarray, values: np.ndarray) -> np.ndarray:
    """``values`` of all ranks, indexed by id (ids must be 0..N-1)."""
    all_ids = np.concatenate(comm.allgather(ids))
    all_values = np.concatenate(comm.allgather(values))
    out = np.empty_like(all_values)
    out[all_ids] = all_values
    return out


def imbalance(comm, n_owned: int) -> float:
    counts = np.asarray(comm.allgather(n_owned), dtype=float)
    return counts.max() / counts.mean() - 1.0


def kernel(r: np.ndarray, support: float) -> np.ndarray:
    """A compact test kernel: (1 - r/R)^4 for r < R."""
    q = np.clip(1.0 - r / support, 0.0, None)
    return q ** 4


def partitioned(comm, box, x, halo_width, min_width=0.0, start="scattered"):
    d = Decomposition(comm, box, halo_width=halo_width, min_width=min_width)
    p = distribute(comm, x, start)
    d.partition(p["x"])
    return d, d.migrate(p)


def image_index(box: Box, shift: np.ndarray) -> np.ndarray:
    """Integer periodic image (shift / L) of each row; asserts it is one."""
    k = np.round(shift / box.length)
    np.testing.assert_allclose(shift, k * box.length, rtol=0, atol=1e-12)
    assert np.all(k[:, ~np.array(box.periodic)] == 0)
    return k.astype(np.int64)


PARTITION_CASES = {
    "2d-lattice": (Box([0, 0], [1.25, 1.0], (True, True)), (25, 20)),
    "3d-lattice": (Box([0, 0, 0], [1.0, 0.8, 0.6], (True, False, False)), (10, 8, 6)),
    "2d-blob": (Box([0, 0], [1.0, 1.0], (False, False)), 1500),
    "3d-blob": (Box([-1, 0, 0], [1.0, 1.0, 0.5], (True, True, True)), 1500),
}

HALO_CASES = {
    # box, lattice, jitter (fraction of spacing), halo width (in spacings)
    "2d-periodic": (Box([0, 0], [1.0, 1.0], (True, True)), (16, 16), 0.0, 2.5),
    "3d-periodic-x": (Box([0, 0, 0], [1.0, 0.75, 0.75], (True, False, False)), (8, 6, 6), 0.0, 2.2),
    "2d-perturbed": (Box([0, 0], [1.2, 1.0], (True, True)), (18, 15), 0.3, 2.1),
    "3d-perturbed": (Box([0, 0, 0], [1.0, 1.0, 1.0], (True, True, True)), (7, 7, 7), 0.25, 2.0),
    # sub-boxes thinner than the halo width on 3 ranks: second neighbours needed
    "2d-thin": (Box([0, 0], [1.0, 0.25], (True, False)), (24, 6), 0.2, 9.6),
}


def halo_case(comm, name):
    box, n, jitter, width = HALO_CASES[name]
    x, spacing = lattice(box, n, jitter, seed=3)
    h = width * spacing.max()
    d, p = partitioned(comm, box, x, halo_width=h, min_width=spacing.min())
    return box, x, h, d, p


@pytest.mark.parametrize("lower", [(0.0, 0.0), (-0.3, 0.1)])
def test_wrap_maps_into_the_box_as_the_modulo_does(lower):
    """Box.wrap: every coordinate along a periodic axis is lower + mod(x - lower, L),
    bit for bit (it only takes the modulo where x is outside), in [lower, upper); the
    other axes untouched."""
    box = Box(list(lower), [lower[0] + 1.0, lower[1] + 2.5], (True, False))
    rng = np.random.default_rng(5)
    x = np.asarray(lower) + rng.uniform(-1.2, 2.2, size=(4000, 2)) * box.length
    x[:4, 0] = [lower[0], box.upper[0], -0.0, np.nextafter(lower[0], -np.inf)]
    wrapped = box.wrap(x)
    expected = lower[0] + np.mod(x[:, 0] - lower[0], box.length[0])
    expected[expected >= box.upper[0]] = lower[0]
    np.testing.assert_array_equal(wrapped[:, 0], expected)
    assert np.all((wrapped[:, 0] >= box.lower[0]) & (wrapped[:, 0] < box.upper[0]))
    np.testing.assert_array_equal(wrapped[:, 1], x[:, 1])


# ------------------------------------------------------------- cell order
@pytest.mark.mpi3
@pytest.mark.parametrize("dim", [2, 3])
def test_cell_order_gives_increasing_owned_neighbours(comm, dim):
    """With ``order_cell`` the owned particles come in the search's cell order
    (strip of cells along z, y, then x, then id), whatever order the ids had, and the
    search on the same cells returns each row's owned neighbours in increasing order."""
    from mpisph.neighbours import CELLS_PER_RADIUS, find_pairs
    box = Box([0.0] * dim, [1.0] * dim, (True,) * dim)
    x, spacing = lattice(box, (12,) * dim, jitter=0.3, seed=4)
    # ids that say nothing of position
    x = x[np.random.default_rng(2).permutation(len(x))]
    radius = 3.4 * spacing[0]
    d = Decomposition(comm, box, halo_width=radius)
    d.order_cell = radius / CELLS_PER_RADIUS
    p = distribute(comm, x)
    d.partition(p["x"])
    p = d.migrate(p)
    n = len(p)
    all_ids = np.sort(np.concatenate(comm.allgather(p["id"])))
    halo = d.build_halo(p["x"])
    x_all = np.concatenate((p["x"], halo.exchange_positions(p["x"])))
    kept = d.migrate(p, reorder=False)
    # (collectives above, assertions below)

    np.testing.assert_array_equal(all_ids, np.arange(len(x)))
    cells = np.floor((p["x"] - box.lower) / d.order_cell).astype(np.int64)
    key = [p["id"], p["x"][:, 0]] + [cells[:, a] for a in range(1, dim)]   # last key first
    np.testing.assert_array_equal(np.lexsort(key), np.arange(n))
    # between reorderings the order held is kept (no particle moved: the same order)
    np.testing.assert_array_equal(kept["id"], p["id"])
    pairs = find_pairs(x_all, n, radius, anchor=box.lower)
    for i in range(n):
        row = pairs.j[pairs.row_start[i]:pairs.row_start[i + 1]]
        owned = row[row < n]
        assert np.all(np.diff(owned) > 0)
    # the same pairs as a search on its own cells
    reference = find_pairs(x_all, n, radius)
    assert np.array_equal(pairs.row_start, reference.row_start)
    for i in range(0, n, 7):
        a, b = pairs.row_start[i], pairs.row_start[i + 1]
        assert np.array_equal(np.sort(pairs.j[a:b]), np.sort(reference.j[a:b]))


# ------------------------------------------------------ partition, migrate
@pytest.mark.mpi3
@pytest.mark.parametrize("start", ["scattered", "rank0"])
@pytest.mark.parametrize("case", sorted(PARTITION_CASES))
def test_partition_and_migrate_balance_and_ownership(comm, case, start):
    box, n = PARTITION_CASES[case]
    if isinstance(n, tuple):
        x, spacing = lattice(box, n)
        min_width = spacing.min()
    else:
        x, min_width = corner_blob(box, n), 0.0
    d, p = partitioned(comm, box, x, halo_width=0.05, min_width=min_width, start=start)
    all_ids = np.sort(np.concatenate(comm.allgather(p["id"])))
    spread, rebalance = imbalance(comm, len(p)), d.needs_rebalance(len(p))
    # (collectives above, assertions below: a failure on one rank cannot hang)

    # every particle lives on the rank whose sub-box contains it
    assert np.all(d.owner_of(p["x"]) == comm.rank)
    assert np.all((p["x"] >= d.lower) & (p["x"] < d.upper))
    # nothing lost, nothing duplicated, owned set sorted by id
    np.testing.assert_array_equal(all_ids, np.arange(len(x)))
    assert np.all(np.diff(p["id"]) > 0)
    # balanced, and the counts the partition reports are the real ones
    assert spread <= 0.1
    assert not rebalance
    assert d.counts[comm.rank] == len(p)
    # the sub-boxes tile the box and owner_of names the one containing a point
    assert np.isclose(np.prod(d.uppers - d.lowers, axis=1).sum(), box.volume, rtol=1e-12)
    probe = box.lower + box.length * np.random.default_rng(7).uniform(0, 1, (400, box.dim))
    inside = np.all((probe[:, None] >= d.lowers) & (probe[:, None] < d.uppers), axis=2)
    assert np.all(inside.sum(axis=1) == 1)
    np.testing.assert_array_equal(d.owner_of(probe), np.argmax(inside, axis=1))


@pytest.mark.parametrize("below, staying", [(2, [0, 3, 4]), (0, [1, 2]), (5, []),
                                             (0, [0, 1, 2, 3, 4])])
def test_migration_places_the_stayers_between_the_arrivals(below, staying):
    """The migrated set, field by field: the arrivals from lower ranks, the stayers in
    their held order, the arrivals from higher ranks, as np.concatenate gives them
    (any dtype and trailing shape)."""
    from mpisph.decomposition import _between
    held = {"x": np.arange(10.0).reshape(5, 2), "tag": np.arange(15, dtype=np.int16).reshape(5, 3),
            "flag": np.array([True, False, True, True, False])}
    arrived = {"x": -np.arange(10.0).reshape(5, 2),
               "tag": -np.arange(15, dtype=np.int16).reshape(5, 3),
               "flag": np.array([False, True, False, False, True])}
    stay = np.array(staying, dtype=np.int64)
    out = _between(arrived, held, stay, below)
    for k in held:
        expected = np.concatenate((arrived[k][:below], held[k][stay], arrived[k][below:]))
        assert out[k].dtype == held[k].dtype
        np.testing.assert_array_equal(out[k], expected)


@pytest.mark.mpi3
def test_migrate_carries_every_field(comm):
    box = Box([0, 0, 0], [1.0, 1.0, 0.5], (True, True, False))
    x, spacing = lattice(box, (8, 8, 4))
    d = Decomposition(comm, box, halo_width=0.1, min_width=spacing.min())
    p = distribute(comm, x)
    ids = p["id"]
    p["tag"] = np.stack([ids % 7, -(ids % 11), ids // 3], axis=1).astype(np.int16)
    p["w"] = np.sqrt(ids.astype(np.float64))
    p["flag"] = ids % 3 == 0
    p["x"] = p["x"] + np.array([1.0, -2.0, 0.0])      # migrate wraps periodic axes
    d.partition(p["x"])
    q = d.migrate(p)
    r = d.migrate(q)
    total = sum(comm.allgather(len(q)))

    ids = q["id"]
    assert q["tag"].dtype == np.int16 and q["tag"].shape == (len(q), 3)
    np.testing.assert_array_equal(q["tag"], np.stack([ids % 7, -(ids % 11), ids // 3], axis=1))
    np.testing.assert_array_equal(q["w"], np.sqrt(ids.astype(np.float64)))
    np.testing.assert_array_equal(q["flag"], ids % 3 == 0)
    np.testing.assert_allclose(q["x"], x[ids], rtol=0, atol=1e-12)
    assert np.all(d.owner_of(q["x"]) == comm.rank)
    # a second migration moves nothing and keeps the order
    for name in q.fields:
        np.testing.assert_array_equal(r[name], q[name])
    assert total == len(x)
    # nobody leaves but positions are a period out: wrapped, the order held
    d.order_cell = 0.25
    shifted = ParticleSet({**q.fields, "x": q["x"] + np.array([1.0, -1.0, 0.0])})
    s = d.migrate(shifted, reorder=False)
    np.testing.assert_allclose(s["x"], q["x"], rtol=0, atol=1e-12)
    np.testing.assert_array_equal(s["id"], q["id"])


@pytest.mark.mpi3
def test_migrate_without_reorder_keeps_the_senders_orders(comm):
    """Some particles leave: the received set is every rank's particles for this one,
    source rank by source rank, each in its sender's held order (the stayers in this
    rank's slot), as if every particle had been sent; only the leavers travel."""
    box = Box([0.0, 0.0], [1.0, 1.0], (True, True))
    x, spacing = lattice(box, (16, 16))
    d = Decomposition(comm, box, halo_width=0.1, min_width=spacing.min())
    d.order_cell = 0.1
    p = distribute(comm, x)
    d.partition(p["x"])
    p = d.migrate(p)
    # a held order that is not the cell order, and a move that sends some away
    p = p.take(np.random.default_rng(comm.rank).permutation(len(p)))
    p["x"] = box.wrap(p["x"] + np.array([0.13, 0.07]))
    p["w"] = p["id"] * 0.5
    dest = d.owner_of(p["x"])
    sent = comm.allgather((p["id"], dest))
    q = d.migrate(p, reorder=False)
    left = comm.allreduce(int(np.sum(dest != comm.rank)))

    assert left > 0 or comm.size == 1
    expected = np.concatenate([ids[to == comm.rank] for ids, to in sent])
    np.testing.assert_array_equal(q["id"], expected)
    np.testing.assert_array_equal(q["w"], q["id"] * 0.5)
    assert np.all(d.owner_of(q["x"]) == comm.rank)


# -------------------------------------------------------------------- halo
@pytest.mark.mpi3
@pytest.mark.parametrize("case", sorted(HALO_CASES))
def test_halo_kernel_sum_matches_serial_reference(comm, case):
    box, x, h, d, p = halo_case(comm, case)
    halo = d.build_halo(p["x"])
    halo_ids = halo.exchange(p["id"])
    halo_x = halo.exchange_positions(p["x"])
    xs = gathered(comm, p["id"], p["x"])
    assert halo.n == len(halo.source) == halo.recv_counts.sum() == len(halo_ids)

    # parallel: brute force over owned + halo
    y = np.concatenate((p["x"], halo_x))
    r = np.linalg.norm(p["x"][:, None] - y[None], axis=2)
    density = kernel(r, h).sum(axis=1)
    # serial: minimum-image distances over all particles
    r_ref = np.linalg.norm(box.minimum_image(xs[p["id"], None] - xs[None]), axis=2)
    reference = kernel(r_ref, h).sum(axis=1)
    np.testing.assert_allclose(density, reference, rtol=0, atol=1e-12)
    assert reference.min() > 1.0        # neighbours exist, so the check can fail

    # the halo is exactly the specified set of (particle, image) pairs
    k = image_index(box, halo_x - xs[halo_ids])
    got = sorted(map(tuple, np.column_stack((halo_ids, k)).tolist()))
    periodic = np.array(box.periodic)
    images = np.array(np.meshgrid(*[[-1, 0, 1] if per else [0] for per in periodic],
                                  indexing="ij")).reshape(box.dim, -1).T
    owned_here = np.zeros(len(xs), dtype=bool)
    owned_here[p["id"]] = True
    expected = []
    for image in images:
        z = xs + image * box.length
        hit = np.all((z >= d.lower - h) & (z <= d.upper + h), axis=1)
        if not image.any():
            hit &= ~owned_here
        expected += [(int(i),) + tuple(image.tolist()) for i in np.flatnonzero(hit)]
    assert got == sorted(expected)
    assert len(set(got)) == len(got)


@pytest.mark.mpi3
@pytest.mark.parametrize("case", ["2d-periodic", "3d-periodic-x", "2d-thin"])
def test_halo_refresh_after_particles_move(comm, case):
    box, x, h, d, p = halo_case(comm, case)
    halo = d.build_halo(p["x"])
    ids = p["id"]
    p["tag"] = np.stack([ids, 2 * ids, -ids], axis=1).astype(np.int16)
    xs = gathered(comm, ids, p["x"])
    halo_ids = halo.exchange(ids)
    halo_x = halo.exchange_positions(p["x"])
    # move a little (across sub-box and periodic faces too) and refresh
    step = 0.3 * h * np.sin(np.outer(ids + 1.0, np.arange(1, box.dim + 1)))
    moved = p["x"] + step
    xs_moved = gathered(comm, ids, moved)
    halo_moved = halo.exchange_positions(moved)
    fields = halo.exchange_fields(p, ["id", "tag"])

    k = image_index(box, halo_x - xs[halo_ids])
    np.testing.assert_allclose(halo_moved, xs_moved[halo_ids] + k * box.length, rtol=0, atol=1e-12)
    np.testing.assert_array_equal(fields["id"], halo_ids)
    assert fields["tag"].dtype == np.int16
    np.testing.assert_array_equal(fields["tag"],
                                  np.stack([halo_ids, 2 * halo_ids, -halo_ids], axis=1))


@pytest.mark.mpi3
def test_global_rows_are_contiguous_and_travel_with_the_halo(comm):
    box, x, h, d, p = halo_case(comm, "2d-perturbed")
    rows = global_rows(comm, len(p))
    counts = comm.allgather(len(p))
    all_rows = np.concatenate(comm.allgather(rows))
    halo = d.build_halo(p["x"])
    row_of_id = gathered(comm, p["id"], rows)
    halo_rows, halo_ids = halo.exchange(rows), halo.exchange(p["id"])

    np.testing.assert_array_equal(rows, sum(counts[:comm.rank]) + np.arange(len(p)))
    np.testing.assert_array_equal(np.sort(all_rows), np.arange(len(x)))
    np.testing.assert_array_equal(halo_rows, row_of_id[halo_ids])
    assert halo.n > 0


# --------------------------------------------------------------- rebalance
@pytest.mark.mpi3
def test_rebalance_after_compression(comm):
    box = Box([0, 0], [1.5, 1.0], (True, True))
    x, spacing = lattice(box, (30, 20))
    d, p = partitioned(comm, box, x, halo_width=0.1)
    balanced_before = not d.needs_rebalance(len(p))

    # crowd everything towards x = 0, keep the old tree
    compressed = p["x"].copy()
    compressed[:, 0] = box.length[0] * (compressed[:, 0] / box.length[0]) ** 2
    p["x"] = compressed
    p = d.migrate(p)
    crowded_spread, crowded = imbalance(comm, len(p)), d.needs_rebalance(len(p))
    count_before = d.rebalance_count
    p = d.rebalance(p)
    spread, still = imbalance(comm, len(p)), d.needs_rebalance(len(p))
    all_ids = np.sort(np.concatenate(comm.allgather(p["id"])))

    assert balanced_before
    # one rank is balanced by definition; on more, the old cuts are far off
    assert crowded == (comm.size > 1) == (crowded_spread > 0.1)
    assert (count_before, d.rebalance_count) == (0, 1)
    assert spread <= 0.1 and not still
    assert np.all(d.owner_of(p["x"]) == comm.rank)
    np.testing.assert_array_equal(all_ids, np.arange(len(x)))


# ------------------------------------------------------------------ errors
def raises_everywhere(comm, make) -> list[str]:
    """Run ``make`` on every rank; the DecompositionError message of each rank."""
    try:
        make()
        message = None
    except DecompositionError as exc:
        message = str(exc)
    return comm.allgather(message)


@pytest.mark.mpi3
def test_periodic_box_must_hold_two_halo_widths(comm):
    box = Box([0, 0], [1.0, 1.0], (True, False))
    with pytest.raises(DecompositionError, match="periodic axis 0"):
        Decomposition(comm, box, halo_width=0.6)
    Decomposition(comm, Box([0, 0], [1.0, 1.0], (False, False)), halo_width=0.6)
    Decomposition(comm, box, halo_width=0.5)


@pytest.mark.mpi3
def test_unusable_rank_count_raises_on_every_rank(comm):
    box = Box([0, 0], [1.0, 1.0], (True, True))
    if comm.size == 1:
        # one rank can always be used; its error is a box too small for the halo
        messages = raises_everywhere(comm, lambda: Decomposition(comm, box, halo_width=0.51))
        assert "twice the halo width" in messages[0]
        return
    x, spacing = lattice(box, (12, 12))
    prefix = f"cannot use {comm.size} ranks: "

    # sub-boxes would be narrower than the lattice spacing asks
    wide = Decomposition(comm, box, halo_width=0.1, min_width=0.6)
    messages = raises_everywhere(comm, lambda: wide.partition(distribute(comm, x)["x"]))
    assert all(m is not None and m.startswith(prefix) and "min_width" in m for m in messages)

    # fewer particles than ranks
    d = Decomposition(comm, box, halo_width=0.1)
    few = x[:1] if comm.rank == 0 else x[:0]
    messages = raises_everywhere(comm, lambda: d.partition(few))
    assert all(m is not None and m.startswith(prefix) and "holds only 1" in m for m in messages)

    # particles that no cut can separate (all at one point)
    same = np.repeat([[0.3, 0.7]], 10, axis=0)
    messages = raises_everywhere(comm, lambda: d.partition(same))
    assert all(m is not None and m.startswith(prefix) and "cannot be split" in m for m in messages)
    assert len(set(messages)) == 1


@pytest.mark.mpi3
@pytest.mark.parametrize("case", ["2d-periodic", "3d-periodic-x", "2d-perturbed"])
def test_a_halo_without_migration_holds_the_neighbours_within_its_width_less_the_drift(
        comm, case):
    """Particles moved up to ``drift`` out of their rank's sub-box (across periodic faces
    too, unwrapped) and not migrated: the halo built where they are still gives every
    owned particle all its neighbours within halo_width - drift (kernel sums against
    the serial reference), and ``within_drift`` says so; once one is farther out, it
    says no on every rank."""
    box, n, jitter, width = HALO_CASES[case]
    x, spacing = lattice(box, n, jitter, seed=3)
    support = width * spacing.max()
    drift = 0.8 * spacing.max()     # the outermost planes are half a spacing inside
    d = Decomposition(comm, box, halo_width=support + drift, min_width=spacing.min(),
                      drift=drift)
    p = distribute(comm, x)
    d.partition(p["x"])
    p = d.migrate(p)
    assert d.within_drift(p["x"])
    ids = p["id"]
    direction = np.sin(np.outer(ids + 1.0, np.arange(1, box.dim + 1)))
    direction /= np.abs(direction).max(axis=1, keepdims=True)   # no coordinate moves more
    moved = p["x"] + 0.999 * drift * direction
    assert d.within_drift(moved)
    me = comm.rank
    outside = np.any((moved < d._region_lower[me]) | (moved > d._region_upper[me]), axis=1)
    assert comm.allreduce(int(outside.sum())) > 0    # some did leave: the test can fail
    halo = d.build_halo(moved)
    y = np.concatenate((moved, halo.exchange_positions(moved)))
    density = kernel(np.linalg.norm(moved[:, None] - y[None], axis=2), support).sum(axis=1)
    xs = gathered(comm, ids, moved)
    r_ref = np.linalg.norm(box.minimum_image(xs[ids, None] - xs[None]), axis=2)
    np.testing.assert_allclose(density, kernel(r_ref, support).sum(axis=1), rtol=0, atol=1e-12)
    # x is periodic in every case: a shift of 3 drifts (2.4 spacings) takes the last
    # plane before each sub-box's upper face (0.2-0.8 spacings in) 2 drifts out
    assert not d.within_drift(p["x"] + np.eye(box.dim)[0] * 3.0 * drift)
    bad = p["x"].copy()
    if me == comm.size - 1 and len(bad):
        bad[0, 0] = np.nan
    assert not d.within_drift(bad)


def test_a_drift_wider_than_the_halo_is_refused():
    with pytest.raises(DecompositionError, match="drift"):
        Decomposition(None, Box([0, 0], [1.0, 1.0], (True, True)), halo_width=0.1, drift=0.2)
