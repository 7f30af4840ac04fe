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
