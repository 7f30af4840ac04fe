"""Compiled (numba) pair kernels: neighbour search, pair geometry, operators, PPE rows.

Each function is one pass over the CSR pairs (``row_start``, ``j``) of the owned
particles.  The pair geometry keeps, per pair inside the support, its int32
``j`` and the kernel factor F = (dW/dr) / r (eq. 9) computed once; x_ij and
r_ij are recomputed from the positions where they are used: 12 bytes a pair
instead of the ~100 of numpy's ``PairGeometry`` (x_ij, r, grad W, i, j) and its
temporaries.  The pure-numpy functions of ``neighbours``, ``operators``,
``shifting`` and ``ppe`` are the reference; tests/test_compiled.py checks every
kernel against them to 1e-12.  No fastmath (results stay within round-off of
numpy's), no threads (one rank per core), ``cache=True`` (compiled once per
source version, see the README for the first-call cost).

Arrays only, no MPI, no PETSc; ``operators.CompactGeometry`` is the interface.
"""
from __future__ import annotations

import numpy as np

from ._deps import numba

njit = numba().njit


# -- the Morris quintic, eq. (9), and the separation of a pair -----------------------

@njit(cache=True, inline="always")
def _clipped(r, inv_h):
    """(3 - R)+, (2 - R)+, (1 - R)+ with R = r / h: the quintic's three pieces."""
    R = r * inv_h
    return max(3.0 - R, 0.0), max(2.0 - R, 0.0), max(1.0 - R, 0.0)


@njit(cache=True, inline="always")
def _w(r, inv_h, a):
    q3, q2, q1 = _clipped(r, inv_h)
    return a * (q3 ** 5 - 6.0 * q2 ** 5 + 15.0 * q1 ** 5)


@njit(cache=True, inline="always")
def _dwdr(r, inv_h, a):
    """dW/dr; x_ij . grad_i W_ij = r dW/dr and grad_i W_ij = x_ij dW/dr / r."""
    q3, q2, q1 = _clipped(r, inv_h)
    q3 *= q3
    q2 *= q2
    q1 *= q1
    return (-5.0 * a * inv_h) * (q3 * q3 - 6.0 * q2 * q2 + 15.0 * q1 * q1)


@njit(cache=True, inline="always")
def _dwdr_over_r(r, inv_h, a):
    """(dW/dr) / r, zero at r = 0 (the kernel is flat at its centre)."""
    if r <= 0.0:
        return 0.0
    return _dwdr(r, inv_h, a) / r


@njit(cache=True, inline="always")
def _separation(x, i, y, q, three):
    """x_i - y_q as three components (the third 0 in 2D) and its squared length:
    scalars, not a loop over a run-time dimension (twice as fast)."""
    d0 = x[i, 0] - y[q, 0]
    d1 = x[i, 1] - y[q, 1]
    d2 = x[i, 2] - y[q, 2] if three else 0.0
    return d0, d1, d2, d0 * d0 + d1 * d1 + d2 * d2


@njit(cache=True, inline="always")
def _inside(r2, r, cutoff, below, above):
    """r < cutoff, decided on r^2 away from the edge and on r (as numpy does) near it;
    no branch (a coin-flip test for search pairs)."""
    return (r2 < below) | ((r2 < above) & (r < cutoff))


@njit(cache=True, inline="always")
def _factor_of(factor, p, r2, cutoff, below, above, inv_h, a):
    """F of pair p: stored (a pair geometry), or for search pairs (``factor`` empty)
    computed from r, 0 beyond the support."""
    if factor.shape[0] > 0:
        return factor[p]
    if r2 >= above:
        return 0.0     # most pairs beyond the support: no square root for them
    r = np.sqrt(r2)
    if _inside(r2, r, cutoff, below, above):
        return _dwdr_over_r(r, inv_h, a)
    return 0.0


# -- neighbour search --------------------------------------------------------------

@njit(cache=True)
def _scan_rows(x, xs, order, cell_id, begin, offsets, reach, r2max, first, row_start, j, count):
    """Rows ``first``.. into ``j`` from ``count`` on; stops before a row that might
    not fit (returns that row and the count; the caller grows ``j``)."""
    n_owned = len(row_start) - 1
    three = x.shape[1] == 3
    capacity = len(j)
    for i in range(first, n_owned):
        ci = cell_id[i]
        candidates = 0
        for o in range(len(offsets)):
            c = ci + offsets[o]
            candidates += begin[c + reach + 1] - begin[c - reach]
        if count + candidates > capacity:
            return i, count
        for o in range(len(offsets)):
            c = ci + offsets[o]
            for s in range(begin[c - reach], begin[c + reach + 1]):
                d2 = _separation(x, i, xs, s, three)[3]
                q = order[s]
                # written always, kept by the count: no branch on a coin-flip test
                # (half the candidates are pairs), twice as fast
                j[count] = q
                count += (d2 < r2max) & (q != i)
        row_start[i + 1] = count
    return n_owned, count


@njit(cache=True)
def find_pairs(x, n_owned, radius, reach, origin):
    """(row_start int64 (n_owned + 1), j int32): every j != i with |x_i - x_j| < radius.

    Cells of side radius / reach, counting-sorted; each owned particle scans the
    (2 reach + 1)^d cells around its own, as (2 reach + 1)^(d-1) runs of the
    sorted order.  Within a row, j comes in cell order.  ``origin``: the lower
    corner of the cell grid, at or below every position.
    """
    n, dim = x.shape
    cell = radius / reach
    coords = np.empty((n, dim), dtype=np.int64)
    ncell = np.zeros(dim, dtype=np.int64)
    for p in range(n):
        for k in range(dim):
            c = np.int64(np.floor((x[p, k] - origin[k]) / cell))
            coords[p, k] = c
            if c + 1 > ncell[k]:
                ncell[k] = c + 1
    strides = np.empty(dim, dtype=np.int64)
    n_cells = 1
    for k in range(dim):
        ncell[k] += 2 * reach
        strides[k] = n_cells
        n_cells *= ncell[k]
    cell_id = np.empty(n, dtype=np.int64)
    begin = np.zeros(n_cells + 1, dtype=np.int64)
    for p in range(n):
        c = 0
        for k in range(dim):
            c += (coords[p, k] + reach) * strides[k]
        cell_id[p] = c
        begin[c + 1] += 1
    for c in range(n_cells):
        begin[c + 1] += begin[c]
    cursor = begin[:-1].copy()
    order = np.empty(n, dtype=np.int64)
    for p in range(n):
        c = cell_id[p]
        order[cursor[c]] = p
        cursor[c] += 1
    xs = np.empty((n, dim))
    for s in range(n):
        for k in range(dim):
            xs[s, k] = x[order[s], k]
    # cells (c - reach .. c + reach) along axis 0 are consecutive ids, their
    # particles one run of the sorted order
    width = 2 * reach + 1
    n_off = width ** (dim - 1)
    offsets = np.zeros(n_off, dtype=np.int64)
    for o in range(n_off):
        rest = o
        for k in range(1, dim):
            offsets[o] += (rest % width - reach) * strides[k]
            rest //= width
    row_start = np.zeros(n_owned + 1, dtype=np.int64)
    j = np.empty(max(1024, 48 * n_owned), dtype=np.int32)
    row, count = 0, 0
    while True:
        row, count = _scan_rows(x, xs, order, cell_id, begin, offsets, reach, radius * radius,
                                row, row_start, j, count)
        if row == n_owned:
            break
        grown = np.empty(2 * len(j), dtype=np.int32)
        grown[:count] = j[:count]
        j = grown
    return row_start, j[:count].copy()


@njit(cache=True)
def pair_geometry(x, row_start, j, cutoff, h, a, out_start, out_j, factor):
    """The pairs with r < cutoff (the kernel support), same order, and their
    kernel factor F = (dW/dr) / r (grad_i W_ij = F x_ij): (row_start, j, F).
    One pass into ``out_start`` (>= n_owned + 1 int64), ``out_j`` (int32) and
    ``factor`` (>= len(j) each, fresh or reused: ``scratch``), returned as views
    of their first ``count`` entries: a quarter faster than counting first (the
    pass is bound by reading x_j), and, as the unwritten tail of a fresh
    allocation is never touched, no more resident memory than arrays of their
    size (copying them to their size made the step's peak, 2D, 10^6 particles:
    +0.2 kB a particle)."""
    n_owned = len(row_start) - 1
    three = x.shape[1] == 3
    inv_h = 1.0 / h
    below = cutoff * cutoff * (1.0 - 1e-12)
    above = cutoff * cutoff * (1.0 + 1e-12)
    out_start[0] = 0
    count = 0
    for i in range(n_owned):
        for p in range(row_start[i], row_start[i + 1]):
            q = j[p]
            r2 = _separation(x, i, x, q, three)[3]
            r = np.sqrt(r2)
            # written always, kept by the count (no branch on inside/outside)
            out_j[count] = q
            factor[count] = _dwdr_over_r(r, inv_h, a)
            count += _inside(r2, r, cutoff, below, above)
        out_start[i + 1] = count
    return out_start[:n_owned + 1], out_j[:count], factor[:count]


# -- operators (eqs. 6-8), each one pass over the pairs -----------------------------

@njit(cache=True)
def kernel_sum(x, row_start, j, h, a):
    n_owned = len(row_start) - 1
    three = x.shape[1] == 3
    inv_h = 1.0 / h
    out = np.empty(n_owned)
    w0 = _w(0.0, inv_h, a)
    for i in range(n_owned):
        total = 0.0
        for p in range(row_start[i], row_start[i + 1]):
            total += _w(np.sqrt(_separation(x, i, x, j[p], three)[3]), inv_h, a)
        out[i] = total + w0
    return out


@njit(cache=True)
def jacobian_sums(x, row_start, j, factor, volume, f, correction):
    """sum_j V_j (f_j - f_i) (x) grad_i W_ij, (n_owned, k, dim), eq. (6); times the
    Bonet-Lok matrix L_i (``correction`` (n_owned, dim, dim), or empty: none)."""
    n_owned = len(row_start) - 1
    dim = x.shape[1]
    three = dim == 3
    nf = f.shape[1]
    corrected = correction.shape[0] > 0
    out = np.empty((n_owned, nf, dim))
    if nf == 1 and not corrected:
        # the scalar gradient: scalar accumulators (a third faster than an array)
        for i in range(n_owned):
            s0 = s1 = s2 = 0.0
            for p in range(row_start[i], row_start[i + 1]):
                q = j[p]
                d0, d1, d2, _ = _separation(x, i, x, q, three)
                df = (f[q, 0] - f[i, 0]) * (volume[q] * factor[p])
                s0 += df * d0
                s1 += df * d1
                s2 += df * d2
            out[i, 0, 0] = s0
            out[i, 0, 1] = s1
            if three:
                out[i, 0, 2] = s2
        return out
    acc = np.empty((nf, 3))
    for i in range(n_owned):
        acc[:, :] = 0.0
        for p in range(row_start[i], row_start[i + 1]):
            q = j[p]
            d0, d1, d2, _ = _separation(x, i, x, q, three)
            vw = volume[q] * factor[p]
            for c in range(nf):
                df = (f[q, c] - f[i, c]) * vw
                acc[c, 0] += df * d0
                acc[c, 1] += df * d1
                acc[c, 2] += df * d2
        if corrected:
            # (L grad W)_b = sum_e L_be grad W_e: entry [c, b] = sum_e acc[c, e] L_be
            for c in range(nf):
                for b in range(dim):
                    total = 0.0
                    for e in range(dim):
                        total += acc[c, e] * correction[i, b, e]
                    out[i, c, b] = total
        else:
            for c in range(nf):
                for b in range(dim):
                    out[i, c, b] = acc[c, b]
    return out


@njit(cache=True)
def divergence(x, row_start, j, factor, volume, v, correction):
    """sum_j V_j (v_j - v_i) . grad_i W_ij (with L_i grad W if ``correction``)."""
    n_owned = len(row_start) - 1
    dim = x.shape[1]
    three = dim == 3
    if correction.shape[0] > 0:
        jac = jacobian_sums(x, row_start, j, factor, volume, v, correction)
        out = np.zeros(n_owned)
        for i in range(n_owned):
            for k in range(dim):
                out[i] += jac[i, k, k]
        return out
    out = np.empty(n_owned)
    for i in range(n_owned):
        total = 0.0
        for p in range(row_start[i], row_start[i + 1]):
            q = j[p]
            d0, d1, d2, _ = _separation(x, i, x, q, three)
            dv = (v[q, 0] - v[i, 0]) * d0 + (v[q, 1] - v[i, 1]) * d1
            if three:
                dv += (v[q, 2] - v[i, 2]) * d2
            total += volume[q] * factor[p] * dv
        out[i] = total
    return out


@njit(cache=True)
def closest_pair(x, row_start, j, identity):
    """(min r_ij, owned i of that pair) over the pairs whose two particles are not
    images of one another (``identity`` differs; empty: every pair), (inf, -1) if none."""
    n_owned = len(row_start) - 1
    three = x.shape[1] == 3
    check = identity.shape[0] > 0
    best = np.inf
    where = -1
    for i in range(n_owned):
        for k in range(row_start[i], row_start[i + 1]):
            q = j[k]
            if check and identity[q] == identity[i]:
                continue
            _, _, _, r2 = _separation(x, i, x, q, three)
            if r2 < best:
                best = r2
                where = i
    return np.sqrt(best), where


@njit(cache=True)
def pressure_acceleration(x, row_start, j, factor, volume, rho, p, correction):
    """sum_j V_j 2/(rho_i + rho_j) (p_j - p_i) grad_i W_ij, (n_owned, dim): (13) in the
    density-averaged form (with L_i grad W if ``correction``)."""
    n_owned = len(row_start) - 1
    dim = x.shape[1]
    three = dim == 3
    corrected = correction.shape[0] > 0
    out = np.empty((n_owned, dim))
    for i in range(n_owned):
        s0 = s1 = s2 = 0.0
        for k in range(row_start[i], row_start[i + 1]):
            q = j[k]
            d0, d1, d2, _ = _separation(x, i, x, q, three)
            w = volume[q] * (2.0 / (rho[i] + rho[q])) * (p[q] - p[i]) * factor[k]
            s0 += w * d0
            s1 += w * d1
            s2 += w * d2
        if corrected:
            for b in range(dim):
                out[i, b] = correction[i, b, 0] * s0 + correction[i, b, 1] * s1
                if three:
                    out[i, b] += correction[i, b, 2] * s2
        else:
            out[i, 0] = s0
            out[i, 1] = s1
            if three:
                out[i, 2] = s2
    return out


@njit(cache=True)
def moment_matrices(x, row_start, j, factor, volume):
    """-sum_j V_j grad_i W_ij (x) x_ij, (n_owned, dim, dim): the Bonet-Lok moment."""
    n_owned = len(row_start) - 1
    dim = x.shape[1]
    out = np.zeros((n_owned, dim, dim))
    dx = np.empty(dim)
    for i in range(n_owned):
        for p in range(row_start[i], row_start[i + 1]):
            q = j[p]
            for k in range(dim):
                dx[k] = x[i, k] - x[q, k]
            vw = volume[q] * factor[p]
            for b in range(dim):
                for c in range(dim):
                    out[i, b, c] -= vw * dx[b] * dx[c]
    return out


@njit(cache=True)
def viscous_acceleration(x, row_start, j, factor, eta2, mass, rho, mu, v, cutoff, h, a):
    """Eq. (7): sum_j m_j (mu_i + mu_j) (x_ij . grad W) / (rho_i rho_j (r^2 + eta^2)) v_ij.

    On a pair geometry (``factor`` per pair), or with an empty ``factor`` straight on
    search pairs (``j`` of a ``PairList``), skipping those beyond ``cutoff``; ``h``
    and ``a`` (the kernel's normalisation) are used only then."""
    n_owned = len(row_start) - 1
    three = x.shape[1] == 3
    nv = v.shape[1]
    inv_h = 1.0 / h
    below = cutoff * cutoff * (1.0 - 1e-12)
    above = cutoff * cutoff * (1.0 + 1e-12)
    out = np.zeros((n_owned, nv))
    if nv == x.shape[1]:
        # a velocity: scalar accumulators (a third faster than an array row)
        for i in range(n_owned):
            s0 = s1 = s2 = 0.0
            for p in range(row_start[i], row_start[i + 1]):
                q = j[p]
                r2 = _separation(x, i, x, q, three)[3]
                f = _factor_of(factor, p, r2, cutoff, below, above, inv_h, a)
                coeff = (mass[q] * (mu[i] + mu[q]) * (r2 * f)
                         / (rho[i] * rho[q] * (r2 + eta2)))
                s0 += coeff * (v[i, 0] - v[q, 0])
                s1 += coeff * (v[i, 1] - v[q, 1])
                if three:
                    s2 += coeff * (v[i, 2] - v[q, 2])
            out[i, 0] = s0
            out[i, 1] = s1
            if three:
                out[i, 2] = s2
        return out
    for i in range(n_owned):
        for p in range(row_start[i], row_start[i + 1]):
            q = j[p]
            r2 = _separation(x, i, x, q, three)[3]
            f = _factor_of(factor, p, r2, cutoff, below, above, inv_h, a)
            coeff = (mass[q] * (mu[i] + mu[q]) * (r2 * f)
                     / (rho[i] * rho[q] * (r2 + eta2)))
            for k in range(nv):
                out[i, k] += coeff * (v[i, k] - v[q, k])
    return out


@njit(cache=True)
def pressure_laplacian_coefficients(x, row_start, j, factor, eta2, volume, rho):
    """Eq. (8) per pair: c_ij = -4 V_j / (rho_i + rho_j) (x_ij . grad W) / (r^2 + eta^2)."""
    n_owned = len(row_start) - 1
    three = x.shape[1] == 3
    out = np.empty(len(j))
    for i in range(n_owned):
        for p in range(row_start[i], row_start[i + 1]):
            q = j[p]
            r2 = _separation(x, i, x, q, three)[3]
            out[p] = (-4.0 * volume[q] / (rho[i] + rho[q])) * (r2 * factor[p]) / (r2 + eta2)
    return out


INSERTION_SORT_LIMIT = 48
"""Rows up to this long are insertion-sorted (2D: ~27 entries), longer ones (3D:
~120) go through argsort, O(k log k) instead of O(k^2)."""


@njit(cache=True, inline="always")
def _assembled_row(row_start, j, coefficients, row_of, first_row, i, row_cols, row_vals,
                   indices, values, count):
    """Row i of A = -L into ``indices``/``values`` from ``count`` on: columns sorted,
    repeats summed, the diagonal sum_j c_ij added; returns the new count."""
    begin, end = row_start[i], row_start[i + 1]
    m = end - begin + 1
    # the row's entries: the diagonal (its sum added below), then -c_ij per pair
    row_cols[0] = first_row + i
    row_vals[0] = 0.0
    diagonal = 0.0
    for p in range(begin, end):
        row_cols[p - begin + 1] = row_of[j[p]]
        row_vals[p - begin + 1] = -coefficients[p]
        diagonal += coefficients[p]
    start = count
    if m <= INSERTION_SORT_LIMIT:
        for e in range(m):
            c = row_cols[e]
            pos = count
            while pos > start and indices[pos - 1] > c:
                pos -= 1
            if pos > start and indices[pos - 1] == c:
                values[pos - 1] += row_vals[e]
                continue
            for s in range(count, pos, -1):
                indices[s] = indices[s - 1]
                values[s] = values[s - 1]
            indices[pos] = c
            values[pos] = row_vals[e]
            count += 1
    else:
        order = np.argsort(row_cols[:m])
        for e in range(m):
            c = row_cols[order[e]]
            if count > start and indices[count - 1] == c:
                values[count - 1] += row_vals[order[e]]
            else:
                indices[count] = c
                values[count] = row_vals[order[e]]
                count += 1
    for s in range(start, count):
        if indices[s] == first_row + i:
            values[s] += diagonal
            break
    return count


@njit(cache=True, inline="always")
def _longest_row(row_start):
    longest = 0
    for i in range(len(row_start) - 1):
        longest = max(longest, row_start[i + 1] - row_start[i] + 1)
    return longest


@njit(cache=True)
def assemble_csr(row_start, j, coefficients, row_of, first_row, indptr, indices, values):
    """CSR of A = -L (``ppe.assemble_csr``): columns sorted per row, repeats summed.
    Written into ``indptr`` (>= n_owned + 1 int32), ``indices`` (int32) and
    ``values`` (>= len(j) + n_owned each); returns views of the filled parts."""
    n_owned = len(row_start) - 1
    indptr[0] = 0
    longest = _longest_row(row_start)
    row_cols = np.empty(longest, dtype=np.int64)
    row_vals = np.empty(longest)
    count = 0
    for i in range(n_owned):
        count = _assembled_row(row_start, j, coefficients, row_of, first_row, i, row_cols,
                               row_vals, indices, values, count)
        indptr[i + 1] = count
    return indptr[:n_owned + 1], indices[:count], values[:count]


@njit(cache=True, inline="always")
def _dealt_row(cols, vals, begin, end, first_row, last, d_col, d_val, d, o_col, o_val, o):
    """Entries begin..end of a sorted row dealt into the MPIAIJ blocks: columns
    first_row..last-1 to the diagonal one (from first_row), the rest to the
    off-diagonal one (global); returns the blocks' new counts."""
    for e in range(begin, end):
        c = cols[e]
        if first_row <= c < last:
            d_col[d] = c - first_row
            d_val[d] = vals[e]
            d += 1
        else:
            o_col[o] = c
            o_val[o] = vals[e]
            o += 1
    return d, o


@njit(cache=True)
def assemble_split_csr(row_start, j, coefficients, row_of, first_row, n_columns_owned,
                       d_ptr, d_col, d_val, o_ptr, o_col, o_val):
    """``assemble_csr`` straight into PETSc's MPIAIJ blocks (``split_csr`` of its
    result, without the second pass over the whole matrix): each row is assembled
    into a scratch row and dealt out while it is in cache.  Written into the
    blocks' arrays (pointers >= n_owned + 1, the others >= len(j) + n_owned each;
    views of the filled parts returned)."""
    n_owned = len(row_start) - 1
    last = first_row + n_columns_owned
    d_ptr[0] = 0
    o_ptr[0] = 0
    longest = _longest_row(row_start)
    row_cols = np.empty(longest, dtype=np.int64)
    row_vals = np.empty(longest)
    sorted_cols = np.empty(longest, dtype=np.int32)
    sorted_vals = np.empty(longest)
    d = 0
    o = 0
    for i in range(n_owned):
        m = _assembled_row(row_start, j, coefficients, row_of, first_row, i, row_cols,
                           row_vals, sorted_cols, sorted_vals, 0)
        d, o = _dealt_row(sorted_cols, sorted_vals, 0, m, first_row, last,
                          d_col, d_val, d, o_col, o_val, o)
        d_ptr[i + 1] = d
        o_ptr[i + 1] = o
    return d_ptr[:n_owned + 1], d_col[:d], d_val[:d], o_ptr[:n_owned + 1], o_col[:o], o_val[:o]


@njit(cache=True)
def pairs_within(x, row_start, j, coefficients, cutoff, out_start, out_j, out_c):
    """The pairs closer than ``cutoff`` and their coefficients, same order:
    (row_start, j, coefficients) of the shorter-range operator that the
    preconditioner is set up on (``ppe.preconditioner_csr``), written into the
    output arrays (>= n_owned + 1, >= len(j), >= len(j))."""
    n_owned = len(row_start) - 1
    three = x.shape[1] == 3
    cutoff2 = cutoff * cutoff
    out_start[0] = 0
    count = 0
    for i in range(n_owned):
        for p in range(row_start[i], row_start[i + 1]):
            q = j[p]
            if _separation(x, i, x, q, three)[3] < cutoff2:
                out_j[count] = q
                out_c[count] = coefficients[p]
                count += 1
        out_start[i + 1] = count
    return out_start[:n_owned + 1], out_j[:count], out_c[:count]


@njit(cache=True)
def split_csr(indptr, indices, values, first_row, n_columns_owned):
    """Split sorted CSR rows into PETSc's MPIAIJ blocks: the "diagonal" block
    (columns ``first_row .. first_row + n_columns_owned - 1``, stored relative to
    ``first_row``) and the "off-diagonal" one (global columns).  Sorted rows stay
    sorted in both, as MatCreateMPIAIJWithSplitArrays needs."""
    n = len(indptr) - 1
    last = first_row + n_columns_owned
    inside = 0
    for e in range(len(indices)):
        if first_row <= indices[e] < last:
            inside += 1
    d_ptr = np.zeros(n + 1, dtype=indptr.dtype)
    d_col = np.empty(inside, dtype=indices.dtype)
    d_val = np.empty(inside)
    o_ptr = np.zeros(n + 1, dtype=indptr.dtype)
    o_col = np.empty(len(indices) - inside, dtype=indices.dtype)
    o_val = np.empty(len(indices) - inside)
    d = 0
    o = 0
    for i in range(n):
        d, o = _dealt_row(indices, values, indptr[i], indptr[i + 1], first_row, last,
                          d_col, d_val, d, o_col, o_val, o)
        d_ptr[i + 1] = d
        o_ptr[i + 1] = o
    return d_ptr, d_col, d_val, o_ptr, o_col, o_val


# -- Xu shifting, eqs. (15)-(16) -----------------------------------------------------

@njit(cache=True)
def xu_shift_sum(x, row_start, j):
    """X_i = sum_j (rbar_i^2 / r_ij^2) x_ij / r_ij, rbar_i the mean neighbour distance."""
    n_owned = len(row_start) - 1
    dim = x.shape[1]
    three = dim == 3
    out = np.zeros((n_owned, dim))
    for i in range(n_owned):
        begin, end = row_start[i], row_start[i + 1]
        if end == begin:
            continue
        total = 0.0
        for p in range(begin, end):
            total += np.sqrt(_separation(x, i, x, j[p], three)[3])
        rbar2 = (total / (end - begin)) ** 2
        s0 = s1 = s2 = 0.0
        for p in range(begin, end):
            d0, d1, d2, r2 = _separation(x, i, x, j[p], three)
            if r2 > 0.0:
                r = np.sqrt(r2)
                weight = rbar2 / (r * r * r)
                s0 += weight * d0
                s1 += weight * d1
                s2 += weight * d2
        out[i, 0] = s0
        out[i, 1] = s1
        if three:
            out[i, 2] = s2
    return out
