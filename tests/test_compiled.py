"""The compiled pair kernels (mpisph._compiled) against the numpy reference, to 1e-12.

Random particle clouds (owned particles first, then a 'halo' of further
particles), in 2D and 3D, with random per-particle fields; every operator is
evaluated on ``PairGeometry`` (numpy) and on ``CompactGeometry`` (compiled) of
the same pairs.  Pure functions: one rank.
"""
import numpy as np
import pytest

from mpisph import operators as ops
from mpisph import shifting
from mpisph.kernel import SUPPORT
from mpisph.neighbours import find_pairs, find_pairs_numpy
from mpisph.ppe import assemble_csr

pytestmark = pytest.mark.serial

TOLERANCE = 1e-12


def close(compiled, reference):
    """Within TOLERANCE of the reference's largest magnitude."""
    compiled, reference = np.asarray(compiled), np.asarray(reference)
    assert compiled.shape == reference.shape
    scale = max(np.abs(reference).max(initial=0.0), 1e-300)
    return np.abs(compiled - reference).max(initial=0.0) <= TOLERANCE * scale


def cloud(dim, seed=0, n=600, n_owned=400):
    """Jittered lattice (so that every particle has neighbours) of spacing 1, h = 1."""
    rng = np.random.default_rng(seed)
    side = int(np.ceil(n ** (1.0 / dim)))
    grid = np.stack(np.meshgrid(*([np.arange(side)] * dim), indexing="ij"), -1).reshape(-1, dim)
    x = grid[rng.permutation(len(grid))[:n]] + rng.uniform(-0.3, 0.3, size=(n, dim))
    h = 1.0
    skin = 0.5 * h
    pairs_np = find_pairs_numpy(x, n_owned, SUPPORT * h + skin)
    pairs = find_pairs(x, n_owned, SUPPORT * h + skin)
    # the geometry is measured at moved positions, as in a step (the skin covers them)
    moved = x + rng.uniform(-0.1, 0.1, size=x.shape)
    fields = {
        "mass": rng.uniform(0.5, 1.5, n), "rho": rng.uniform(0.8, 1.2, n),
        "mu": rng.uniform(0.01, 0.02, n), "scalar": rng.normal(size=n),
        "vector": rng.normal(size=(n, dim)), "rows": rng.permutation(n).astype(np.int64),
    }
    return (ops.PairGeometry.from_pairs(pairs_np, moved, h),
            ops.pair_geometry(pairs, moved, h), pairs_np, pairs, fields)


@pytest.mark.parametrize("dim", [2, 3])
def test_neighbour_search_finds_the_reference_pairs(dim):
    _, _, pairs_np, pairs, _ = cloud(dim)
    assert np.array_equal(pairs.row_start, pairs_np.row_start)
    assert pairs.j.dtype == np.int32
    # the same pairs; j in cell order within a row instead of ascending
    key = pairs.i * pairs.n_total + pairs.j
    key_np = pairs_np.i * pairs_np.n_total + pairs_np.j
    assert np.array_equal(np.sort(key), key_np)


@pytest.mark.parametrize("dim", [2, 3])
def test_geometry_keeps_the_pairs_inside_the_support(dim):
    g_np, g, *_ = cloud(dim)
    assert len(g.j) == len(g_np.j) < len(cloud(dim)[3].j)
    assert np.array_equal(np.bincount(g.i, minlength=g.n_owned),
                          np.bincount(g_np.i, minlength=g_np.n_owned))
    order = np.lexsort((g.j, g.i))
    assert np.array_equal(g.j[order], g_np.j)
    assert close(g.r[order], g_np.r)
    assert close(g.grad_w[order], g_np.grad_w)


@pytest.mark.parametrize("dim", [2, 3])
@pytest.mark.parametrize("corrected", [False, True])
def test_operators_match_numpy(dim, corrected):
    g_np, g, _, pairs, f = cloud(dim, seed=dim)
    volume = f["mass"] / f["rho"]
    if corrected:
        g_np, g = ops.corrected_gradients(g_np, volume), ops.corrected_gradients(g, volume)
    assert close(ops.kernel_sum(g), ops.kernel_sum(g_np))
    assert close(ops.gradient(g, volume, f["scalar"]), ops.gradient(g_np, volume, f["scalar"]))
    assert close(ops.gradient(g, volume, f["vector"]), ops.gradient(g_np, volume, f["vector"]))
    assert close(ops.divergence(g, volume, f["vector"]), ops.divergence(g_np, volume, f["vector"]))
    assert close(ops.pressure_acceleration(g, volume, f["rho"], f["scalar"]),
                 ops.pressure_acceleration(g_np, volume, f["rho"], f["scalar"]))
    for identity in (None, f["rows"] % 50):
        assert ops.closest_pair(g, identity) == pytest.approx(ops.closest_pair(g_np, identity), rel=1e-12)
    if corrected:
        return   # the correction is for (6) and its divergence only (the integrator's use)
    args = (f["mass"], f["rho"], f["mu"], f["vector"])
    assert close(ops.viscous_acceleration(g, *args), ops.viscous_acceleration(g_np, *args))
    # (7) straight on the search pairs (the skin's pairs skipped), without a geometry
    assert close(ops.viscous_acceleration_on_pairs(pairs, g.x, g.h, *args),
                 ops.viscous_acceleration(g_np, *args))
    scalar = f["vector"][:, :1]   # the general path (a field that is not a velocity)
    assert close(ops.viscous_acceleration(g, *args[:3], scalar),
                 ops.viscous_acceleration(g_np, *args[:3], scalar))
    assert close(ops.viscous_acceleration_on_pairs(pairs, g.x, g.h, *args[:3], scalar),
                 ops.viscous_acceleration(g_np, *args[:3], scalar))
    lap = ops.pressure_laplacian(g, volume, f["rho"], f["scalar"])
    assert close(lap, ops.pressure_laplacian(g_np, volume, f["rho"], f["scalar"]))
    assert close(shifting.xu_displacement(g, 0.1, 2.0, 0.01),
                 shifting.xu_displacement(g_np, 0.1, 2.0, 0.01))


@pytest.mark.parametrize("dim", [2, 3])
@pytest.mark.parametrize("repeated_rows", [False, True])
def test_matrix_rows_match_numpy(dim, repeated_rows):
    g_np, g, _, _, f = cloud(dim, seed=5 + dim)
    volume = f["mass"] / f["rho"]
    rows = f["rows"]
    if repeated_rows:
        # periodic images: several particles (and i's own image) share a matrix row
        rows = rows % (len(rows) // 3)
    first_row = 0
    c_np = ops.pressure_laplacian_coefficients(g_np, volume, f["rho"])
    c = ops.pressure_laplacian_coefficients(g, volume, f["rho"])
    order = np.lexsort((g.j, g.i))
    assert close(c[order], c_np)
    indptr_np, indices_np, values_np = assemble_csr(g_np, c_np, rows, first_row)
    indptr, indices, values = assemble_csr(g, c, rows, first_row)
    assert np.array_equal(indptr, indptr_np)
    assert np.array_equal(indices, indices_np)
    assert indptr.dtype == indices.dtype == np.int32
    assert close(values, values_np)


def test_empty_rows_and_no_pairs():
    x = np.array([[0.0, 0.0], [10.0, 0.0], [10.5, 0.0]])
    pairs = find_pairs(x, 3, 3.5)
    g = ops.pair_geometry(pairs, x, 1.0)
    assert list(g.row_start) == [0, 0, 1, 2]
    volume = np.ones(3)
    assert np.all(ops.gradient(g, volume, x[:, 0])[0] == 0.0)
    assert np.all(shifting.xu_displacement(g, 0.1, 1.0, 1.0)[0] == 0.0)
    indptr, indices, values = assemble_csr(g, ops.pressure_laplacian_coefficients(
        g, volume, volume), np.arange(3), 0)
    assert list(indptr) == [0, 1, 3, 5] and values[0] == 0.0


def test_split_rows_recombine_into_the_rows():
    """The MPIAIJ split (several ranks): diagonal block relative to the rank's first
    row, off-diagonal block global, both sorted, together the original rows."""
    from mpisph._compiled import split_csr
    g_np, g, _, _, f = cloud(2, seed=11)
    volume = f["mass"] / f["rho"]
    rows = f["rows"]
    first_row, owned = 7, g.n_owned
    indptr, indices, values = assemble_csr(g, ops.pressure_laplacian_coefficients(
        g, volume, f["rho"]), rows + first_row, first_row)
    d_ptr, d_col, d_val, o_ptr, o_col, o_val = split_csr(indptr, indices, values, first_row, owned)
    assert len(d_col) > 0 and len(o_col) > 0
    assert np.all((d_col >= 0) & (d_col < owned))
    assert not np.any((o_col >= first_row) & (o_col < first_row + owned))
    for i in range(owned):
        d = slice(d_ptr[i], d_ptr[i + 1])
        o = slice(o_ptr[i], o_ptr[i + 1])
        assert np.all(np.diff(d_col[d]) > 0) and np.all(np.diff(o_col[o]) > 0)
        cols = np.concatenate((d_col[d] + first_row, o_col[o]))
        vals = np.concatenate((d_val[d], o_val[o]))
        order = np.argsort(cols)
        row = slice(indptr[i], indptr[i + 1])
        assert np.array_equal(cols[order], indices[row])
        assert np.array_equal(vals[order], values[row])


def test_assembly_split_in_its_own_pass_equals_the_split_of_the_rows():
    """assemble_csr(..., n_owned_columns): the MPIAIJ blocks in the assembly's pass are
    exactly split_csr of the unsplit rows, for A and for the preconditioner's matrix."""
    from mpisph.ppe import SplitCSR, preconditioner_csr, split
    g_np, g, _, _, f = cloud(2, seed=11)
    volume = f["mass"] / f["rho"]
    coefficients = ops.pressure_laplacian_coefficients(g, volume, f["rho"])
    first_row, owned = 7, g.n_owned
    rows = f["rows"] + first_row
    for build in (lambda *a: assemble_csr(g, coefficients, rows, first_row, *a),
                  lambda *a: preconditioner_csr(g, coefficients, rows, first_row, 1.8 * g.h, *a)):
        fused = build(owned)
        assert isinstance(fused, SplitCSR)
        reference = split(build(), first_row, owned)
        assert len(fused.off_diagonal[1]) > 0
        for a, b in zip(fused.diagonal + fused.off_diagonal,
                        reference.diagonal + reference.off_diagonal):
            assert a.dtype == b.dtype and np.array_equal(a, b)


def isolated_particle_cloud(dim, h=1.0):
    """``cloud`` plus an owned particle 2.5 h from its nearest neighbour: inside the
    support, beyond the preconditioner's 1.8 h (a row without near pairs); pairs for
    smoothing length ``h`` (the cloud's spacing is 1)."""
    g_np, g, pairs_np, pairs, f = cloud(dim, seed=3)
    x = g.x
    far = x[np.argmin(x[:, 0])] - np.eye(dim)[0] * 2.5 * h   # every other particle further
    x = np.vstack((far, x))
    n_owned = g.n_owned + 1
    fields = {k: np.concatenate((v[:1], v)) for k, v in f.items()}
    fields["rows"] = np.arange(len(x), dtype=np.int64)[::-1].copy()
    pairs = find_pairs(x, n_owned, (SUPPORT + 0.5) * h)
    return pairs, x, fields


def flat(rows):
    from mpisph.ppe import SplitCSR
    return list(rows.diagonal + rows.off_diagonal) if isinstance(rows, SplitCSR) else list(rows)


@pytest.mark.parametrize("dim, h", [(2, 1.0), (3, 1.0), (3, 1.7)])
@pytest.mark.parametrize("repeated_rows", [False, True])
@pytest.mark.parametrize("split_rows", [False, True])
def test_one_pass_pressure_system_equals_the_separate_passes(dim, h, repeated_rows, split_rows):
    """ppe.assemble_system (the step's one pass at x*) gives what pair_geometry,
    pressure_laplacian_coefficients, assemble_csr, preconditioner_csr and divergence
    give, bit for bit: with rows shared by images (repeated columns, i's own image),
    split into MPIAIJ blocks, a row without a pair closer than 1.8 h, rows in random
    column order, and (3D, h = 1.7) rows longer than the insertion sort's limit."""
    from mpisph._compiled import INSERTION_SORT_LIMIT
    from mpisph.ppe import assemble_system, preconditioner_csr
    pairs, x, f = isolated_particle_cloud(dim, h)
    first_row = 5
    rows = f["rows"] % (len(f["rows"]) // 3) if repeated_rows else f["rows"]
    rows = rows + first_row
    volume = f["mass"] / f["rho"]
    n_columns = pairs.n_owned if split_rows else None
    g = ops.pair_geometry(pairs, x, h)
    c = ops.pressure_laplacian_coefficients(g, volume, f["rho"])
    a_rows = assemble_csr(g, c, rows, first_row, n_columns)
    p_rows = preconditioner_csr(g, c, rows, first_row, 1.8 * h, n_columns)
    assert g.row_start[1] > 0   # the isolated particle has pairs, none closer than 1.8 h
    longest = np.diff(g.row_start).max()
    assert (longest + 1 > INSERTION_SORT_LIMIT) == (h > 1.0)   # both sorts, where meant
    system = assemble_system(pairs, x, h, volume, f["rho"], rows, first_row, n_columns,
                             1.8 * h, velocity=f["vector"])
    for a, b in ((system.geometry.row_start, g.row_start), (system.geometry.j, g.j),
                 (system.geometry.factor, g.factor), (system.coefficients, c),
                 (system.divergence, ops.divergence(g, volume, f["vector"])),
                 *zip(flat(system.matrix), flat(a_rows)),
                 *zip(flat(system.preconditioner), flat(p_rows))):
        assert a.dtype == b.dtype and np.array_equal(a, b)
    # the isolated particle's preconditioner row: its diagonal alone, all its c_ij
    p_indptr, _, p_values = flat(system.preconditioner)[:3]
    assert p_indptr[1] - p_indptr[0] == 1 and p_values[0] == pytest.approx(c[:g.row_start[1]].sum())
    # without the preconditioner, the coefficients or the velocity
    bare = assemble_system(pairs, x, h, volume, f["rho"], rows, first_row, n_columns,
                           keep_coefficients=False)
    assert bare.preconditioner is None and bare.coefficients is None and bare.divergence is None
    for a, b in zip(flat(bare.matrix), flat(a_rows)):
        assert np.array_equal(a, b)


@pytest.mark.parametrize("dim", [2, 3])
@pytest.mark.parametrize("components", [1, "velocity and pressure", "velocity, pressure, phi"])
def test_one_pass_shift_equals_the_separate_passes(dim, components):
    """shifting.xu_sums (the step's one pass at x^{n+1}, each pair measured once, halo
    pairs for their owned particle only): xu_shift_sum and the Jacobian (6) of the same
    fields on pair_geometry, and the numpy reference, to round-off."""
    from mpisph._compiled import xu_shift_sum
    g_np, g, _, pairs, f = cloud(dim, seed=8)
    volume = f["mass"] / f["rho"]
    fields = {1: f["scalar"][:, None],
              "velocity and pressure": np.column_stack((f["vector"], f["scalar"])),
              "velocity, pressure, phi": np.column_stack((f["vector"], f["scalar"],
                                                          f["mu"]))}[components]
    x_sum, jacobian = shifting.xu_sums(pairs, g.x, 1.0, volume, fields)
    # into arrays of the caller's holding garbage (the step lends it used memory): the
    # same bits, in those arrays
    out = (np.full(x_sum.shape, np.nan), np.full(jacobian.shape, 7.0))
    lent = shifting.xu_sums(pairs, g.x, 1.0, volume, fields, out=out)
    for a, b, c in zip(lent, out, (x_sum, jacobian)):
        assert a is b and np.array_equal(a, c)
    assert close(x_sum, xu_shift_sum(g.x, g.row_start, g.j))
    assert close(jacobian, ops.gradient(g, volume, fields))
    assert close(jacobian, ops.gradient(g_np, volume, fields))
    assert close(shifting.xu_scaled(0.1, 2.0, 0.01, x_sum),
                 shifting.xu_displacement(g_np, 0.1, 2.0, 0.01))


@pytest.mark.parametrize("dim", [2, 3])
def test_viscous_pass_finds_the_closest_pair(dim):
    """viscous_acceleration_on_pairs(..., closest=True): eq. (7) as without, and the
    closest pair as closest_pair_on_pairs finds it, images of a particle skipped."""
    _, g, _, pairs, f = cloud(dim, seed=2)
    args = (f["mass"], f["rho"], f["mu"], f["vector"])
    plain = ops.viscous_acceleration_on_pairs(pairs, g.x, g.h, *args)
    for identity in (None, f["rows"] % 50):
        viscous, closest = ops.viscous_acceleration_on_pairs(pairs, g.x, g.h, *args,
                                                             identity, closest=True)
        assert np.array_equal(viscous, plain)
        assert closest == ops.closest_pair_on_pairs(pairs, g.x, identity)
    with_images = ops.closest_pair_on_pairs(pairs, g.x, f["rows"] % 50)
    assert with_images[0] >= ops.closest_pair_on_pairs(pairs, g.x)[0]


@pytest.mark.parametrize("dim", [2, 3])
def test_search_into_a_scratch_array(dim):
    """find_pairs(..., scratch=): the same pairs, j a view of the scratch's array, which
    grows (3D: more than its first guess of pairs) and is kept for the next search."""
    from mpisph.neighbours import SCRATCH_J
    from mpisph.scratch import Scratch
    _, g, _, first, _ = cloud(dim, seed=4)
    pairs = find_pairs(g.x, first.n_owned, first.radius)   # the reference: no scratch
    scratch = Scratch()
    scratch.keep(SCRATCH_J, np.zeros(1024, dtype=np.int32))   # short: it has to grow
    again = find_pairs(g.x, pairs.n_owned, pairs.radius, scratch=scratch)
    assert np.array_equal(again.row_start, pairs.row_start) and np.array_equal(again.j, pairs.j)
    held = scratch.held(SCRATCH_J, np.int32)
    assert np.shares_memory(again.j, held) and len(held) >= len(pairs.j)
    third = find_pairs(g.x, pairs.n_owned, pairs.radius, scratch=scratch)
    assert scratch.held(SCRATCH_J, np.int32) is held and np.array_equal(third.j, pairs.j)


@pytest.mark.parametrize("dim", [2, 3])
@pytest.mark.parametrize("part", ["whole box", "a rank's sub-box"])
def test_shepard_colours_match_numpy(dim, part):
    """The phase-area diagnostic's compiled scatter (interface.shepard_colours) against
    its numpy reference, on a whole grid and on the cells of one sub-box."""
    from mpisph import interface
    from mpisph.domain import Box
    rng = np.random.default_rng(dim)
    side = 14 if dim == 2 else 8
    dx = 1.0 / side
    grid_points = np.stack(np.meshgrid(*([np.arange(side)] * dim), indexing="ij"), -1)
    x = (grid_points.reshape(-1, dim) + 0.5 + rng.uniform(-0.25, 0.25, (side ** dim, dim))) * dx
    volume = dx ** dim * rng.uniform(0.9, 1.1, len(x))
    phase = (x[:, 1] > 0.5 + 0.1 * np.sin(6.0 * x[:, 0])).astype(np.int32)
    box = Box(np.zeros(dim), np.ones(dim), (False,) * dim)
    lower, upper = ((np.zeros(dim), np.ones(dim)) if part == "whole box"
                    else (np.full(dim, 0.3), np.full(dim, 0.8)))
    grid = interface.AreaGrid.covering(box, dx, 4 if dim == 2 else 3, lower, upper)
    compiled = interface.shepard_colours(grid, x, volume, phase, dx)
    reference = interface.shepard_colours_numpy(grid, x, volume, phase, dx)
    assert compiled.shape == reference.shape == (2, grid.size)
    assert np.all(reference.sum(axis=0)[reference.sum(axis=0) > 0] == pytest.approx(1.0))
    assert close(compiled, reference)


def test_one_pass_kernels_with_empty_rows_and_no_particles():
    """A particle without neighbours, and a rank without particles (n_owned = 0): the
    one-pass kernels return empty rows (the diagonal alone in the matrices) or nothing."""
    from mpisph.ppe import assemble_system
    x = np.array([[0.0, 0.0], [10.0, 0.0], [10.5, 0.0]])
    volume, v = np.ones(3), np.zeros((3, 2))
    for n_owned in (3, 0):
        pairs = find_pairs(x, n_owned, 3.5)
        system = assemble_system(pairs, x, 1.0, volume, volume, np.arange(3), 0, None, 1.8,
                                 velocity=v)
        indptr, _, values = system.matrix
        assert len(indptr) == n_owned + 1 and len(system.divergence) == n_owned
        x_sum, jacobian = shifting.xu_sums(pairs, x, 1.0, volume, np.column_stack((v, volume)))
        assert x_sum.shape == (n_owned, 2) and jacobian.shape == (n_owned, 3, 2)
        viscous, closest = ops.viscous_acceleration_on_pairs(pairs, x, 1.0, volume, volume,
                                                             volume, v, None, closest=True)
        assert viscous.shape == (n_owned, 2)
        if n_owned:
            assert list(indptr) == [0, 1, 3, 5] and values[0] == 0.0
            assert np.all(x_sum[0] == 0.0) and np.all(jacobian[0] == 0.0)
            assert closest == (0.5, 1)
        else:
            assert closest == (float("inf"), -1)
