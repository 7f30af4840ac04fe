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

A step makes one pass over its pairs at each of its three positions (fifth round
of issue #8): the viscous term with the closest pair at x^n
(``viscous_acceleration_pairs_once``), the pressure system at x* (``ppe_rows``:
geometry, coefficients, both matrices' rows, div v*) and the shift at x^{n+1}
(``xu_shift_sums``: Xu's sum and the Jacobian of v, p and phi).  The x^n and x^{n+1} passes measure each
pair once for both its particles (sixth round): the search lists an owned pair in
both its rows, and the pass takes it in the row of its lower index only, adding its
terms to both particles; the sums then come in another order than row by row, the
same to round-off.  The x* pass keeps whole rows (a matrix row needs every
coefficient of its row together).  The single-purpose kernels stay for the other
configurations and as the separate passes those are tested against.

Arrays only, no MPI, no PETSc; ``operators.CompactGeometry`` is the interface.
"""
from __future__ import annotations

import numpy as np

from ._deps import numba
from .kernel import SUPPORT

_numba_njit = numba().njit


def njit(*args, **options):
    """numba's ``njit`` with numpy's error model: a float division by zero gives inf
    or nan instead of a check for it on every division, which kept LLVM from
    vectorising the loops (no kernel divides by zero on valid input)."""
    options.setdefault("error_model", "numpy")
    return _numba_njit(*args, **options)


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
def _at(j, p):
    """j[p] as an unsigned index: numba then skips the negative-index wraparound on
    every array it indexes (a fifth faster per gathered pair)."""
    return np.uint32(j[p])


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


# -- a row's pairs staged in buffers ---------------------------------------------------
# The square roots and divisions of a row's pairs are done in a function of their own
# over the row's staged r^2 (not inlined: inlined into the loop over rows, LLVM left
# those loops scalar), which LLVM vectorises: the pair geometry 30% faster.  Every
# value is computed as before, bit for bit; only the order of work changes.

@njit(cache=True, inline="always")
def _longest_row(row_start):
    longest = 0
    for i in range(len(row_start) - 1):
        longest = max(longest, row_start[i + 1] - row_start[i] + 1)
    return longest


@njit(cache=True, inline="always")
def _support_edges(cutoff):
    """The r^2 below which a pair is inside ``cutoff`` and above which it is outside,
    whatever its r: ``_inside`` decides on r between them."""
    return cutoff * cutoff * (1.0 - 1e-12), cutoff * cutoff * (1.0 + 1e-12)


@njit(cache=True, inline="always")
def _row_buffers(longest):
    """A row's staging buffers: x_ij's three components, r^2, r, F and inside."""
    return (np.empty(longest), np.empty(longest), np.empty(longest), np.empty(longest),
            np.empty(longest), np.empty(longest), np.empty(longest, dtype=np.int8))


@njit(cache=True, inline="always")
def _stage_row(x, i, j, begin, end, three, d0, d1, d2, r2):
    """x_i - x_j (three components, the third 0 in 2D) and r^2 of the pairs begin..end
    of row i into the buffers, from their first entry on."""
    xi0 = x[i, 0]
    xi1 = x[i, 1]
    xi2 = x[i, 2] if three else 0.0
    for k in range(end - begin):
        _stage_pair(x, xi0, xi1, xi2, _at(j, begin + k), three, k, d0, d1, d2, r2)


@njit(cache=True, inline="always")
def _stage_pair(x, xi0, xi1, xi2, q, three, k, d0, d1, d2, r2):
    """x_i - x_q (x_i given as xi0..2) and its r^2 into entry k of the row buffers."""
    a0 = xi0 - x[q, 0]
    a1 = xi1 - x[q, 1]
    a2 = xi2 - x[q, 2] if three else 0.0
    d0[k] = a0
    d1[k] = a1
    d2[k] = a2
    r2[k] = a0 * a0 + a1 * a1 + a2 * a2


@njit(cache=True, inline="always")
def _upper_row(x, i, j, begin, end, three, d0, d1, d2, r2, qs):
    """``_stage_row`` of the pairs of row i with j > i (every halo pair, the owned ones
    once: the search lists an owned pair in both its rows), their j into ``qs``;
    returns how many."""
    xi0 = x[i, 0]
    xi1 = x[i, 1]
    xi2 = x[i, 2] if three else 0.0
    m = 0
    for p in range(begin, end):
        q = _at(j, p)
        if q > i:
            _stage_pair(x, xi0, xi1, xi2, q, three, m, d0, d1, d2, r2)
            qs[m] = q
            m += 1
    return m


@njit(cache=True, inline="never")
def _row_factors(r2, m, inv_h, a, cutoff, below, above, r, factor, inside):
    """r, F = (dW/dr) / r (0 at r = 0: the kernel is flat at its centre) and r < cutoff
    (``_inside``) of a row's m staged pairs."""
    for k in range(m):
        rk = np.sqrt(r2[k])
        f = _dwdr(rk, inv_h, a) / rk
        r[k] = rk
        factor[k] = 0.0 if rk <= 0.0 else f
        inside[k] = _inside(r2[k], rk, cutoff, below, above)


@njit(cache=True, inline="never")
def _row_laplacian(r2, factor, volume_j, rho_j, rho_i, eta2, m, out):
    """Eq. (8)'s c_ij of a row's m staged pairs (``pressure_laplacian_coefficients``)."""
    for k in range(m):
        out[k] = (-4.0 * volume_j[k] / (rho_i + rho_j[k])) * (r2[k] * factor[k]) / (r2[k] + eta2)


@njit(cache=True, inline="never")
def _row_viscous(r2, factor, mass_j, mu_j, rho_j, mu_i, rho_i, eta2, m, out):
    """Eq. (7)'s pair coefficient m_j (mu_i + mu_j) (x_ij . grad W) / (rho_i rho_j
    (r^2 + eta^2)) of a row's m staged pairs."""
    for k in range(m):
        out[k] = (mass_j[k] * (mu_i + mu_j[k]) * (r2[k] * factor[k])
                  / (rho_i * rho_j[k] * (r2[k] + eta2)))


@njit(cache=True, inline="never")
def _row_sqrt(r2, m, out):
    for k in range(m):
        out[k] = np.sqrt(r2[k])


@njit(cache=True, inline="never")
def _row_xu_weights(r2, r, rbar2, m, out):
    """rbar_i^2 / r^3 of a row's m staged pairs, 0 for coincident ones (eq. 16)."""
    for k in range(m):
        w = rbar2 / (r[k] * r[k] * r[k])
        out[k] = w if r2[k] > 0.0 else 0.0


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
        # x_i in registers: the stores into j below could alias x as far as LLVM
        # knows, which made it load x_i again for every candidate
        xi0 = x[i, 0]
        xi1 = x[i, 1]
        xi2 = x[i, 2] if three else 0.0
        for o in range(len(offsets)):
            c = ci + offsets[o]
            for s in range(begin[c - reach], begin[c + reach + 1]):
                a0 = xi0 - xs[s, 0]
                a1 = xi1 - xs[s, 1]
                a2 = xi2 - xs[s, 2] if three else 0.0
                d2 = a0 * a0 + a1 * a1 + a2 * a2
                q = order[s]
                # written always, kept by the count: no branch on a coin-flip test
                # (half the candidates are pairs), twice as fast
                j[count] = q
                count += (d2 < r2max) & (q != i)
        row_start[i + 1] = count
    return n_owned, count


@njit(cache=True)
def find_pairs(x, n_owned, radius, reach, origin, j):
    """(row_start int64 (n_owned + 1), j int32, the array j is a view of): every
    j != i with |x_i - x_j| < radius, written into ``j`` (int32, any length: replaced
    by one twice as long, returned, while too short).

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
    if len(j) < 1024:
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
    return row_start, j[:count], j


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
    below, above = _support_edges(cutoff)
    longest = _longest_row(row_start)
    d0, d1, d2, r2, r, f, inside = _row_buffers(longest)
    out_start[0] = 0
    count = 0
    for i in range(n_owned):
        begin, end = row_start[i], row_start[i + 1]
        _stage_row(x, i, j, begin, end, three, d0, d1, d2, r2)
        _row_factors(r2, end - begin, inv_h, a, cutoff, below, above, r, f, inside)
        for k in range(end - begin):
            # written always, kept by the count (no branch on inside/outside)
            out_j[count] = j[begin + k]
            factor[count] = f[k]
            count += inside[k]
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
            total += _w(np.sqrt(_separation(x, i, x, _at(j, p), three)[3]), inv_h, a)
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
                q = _at(j, p)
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
            q = _at(j, p)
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
            q = _at(j, p)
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
            q = _at(j, k)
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
            q = _at(j, k)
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
def pressure_acceleration_once(x, row_start, j, factor, volume, rho, p):
    """``pressure_acceleration`` without a correction, to round-off, each pair of the
    geometry taken once for both its particles (as ``xu_shift_sums``; the geometry
    must list an owned pair in both its rows, as one measured from ``find_pairs``'s
    pairs does): the pair term t = 2/(rho_i + rho_q) (p_q - p_i) F x_iq is symmetric,
    V_q t goes to i and, q owned, V_i t to q."""
    n_owned = len(row_start) - 1
    dim = x.shape[1]
    three = dim == 3
    out = np.zeros((n_owned, dim))
    for i in range(n_owned):
        s0 = s1 = s2 = 0.0
        volume_i, rho_i, p_i = volume[i], rho[i], p[i]
        for k in range(row_start[i], row_start[i + 1]):
            q = _at(j, k)
            if q <= i:
                continue
            d0, d1, d2, _ = _separation(x, i, x, q, three)
            t = (2.0 / (rho_i + rho[q])) * (p[q] - p_i) * factor[k]
            e0, e1, e2 = t * d0, t * d1, t * d2
            volume_q = volume[q]
            s0 += volume_q * e0
            s1 += volume_q * e1
            s2 += volume_q * e2
            if q < n_owned:
                out[q, 0] += volume_i * e0
                out[q, 1] += volume_i * e1
                if three:
                    out[q, 2] += volume_i * e2
        out[i, 0] += s0
        out[i, 1] += s1
        if three:
            out[i, 2] += s2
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
            q = _at(j, p)
            for k in range(dim):
                dx[k] = x[i, k] - x[q, k]
            vw = volume[q] * factor[p]
            for b in range(dim):
                for c in range(dim):
                    out[i, b, c] -= vw * dx[b] * dx[c]
    return out


@njit(cache=True)
def viscous_acceleration(x, row_start, j, factor, eta2, mass, rho, mu, v):
    """Eq. (7): sum_j m_j (mu_i + mu_j) (x_ij . grad W) / (rho_i rho_j (r^2 + eta^2)) v_ij
    on a pair geometry (``factor`` per pair); straight on search pairs, each pair once,
    ``viscous_acceleration_pairs_once``."""
    n_owned = len(row_start) - 1
    three = x.shape[1] == 3
    nv = v.shape[1]
    longest = _longest_row(row_start)
    d0, d1, d2, r2, _, _, _ = _row_buffers(longest)
    coeff, mass_j, mu_j, rho_j = (np.empty(longest), np.empty(longest), np.empty(longest),
                                  np.empty(longest))
    out = np.zeros((n_owned, nv))
    for i in range(n_owned):
        begin, end = row_start[i], row_start[i + 1]
        m = end - begin
        _stage_row(x, i, j, begin, end, three, d0, d1, d2, r2)
        for k in range(m):
            q = _at(j, begin + k)
            mass_j[k] = mass[q]
            mu_j[k] = mu[q]
            rho_j[k] = rho[q]
        _row_viscous(r2, factor[begin:end], mass_j, mu_j, rho_j, mu[i], rho[i], eta2, m, coeff)
        if nv == x.shape[1]:
            # a velocity: scalar accumulators (a third faster than an array row)
            s0 = s1 = s2 = 0.0
            for k in range(m):
                q = _at(j, begin + k)
                s0 += coeff[k] * (v[i, 0] - v[q, 0])
                s1 += coeff[k] * (v[i, 1] - v[q, 1])
                if three:
                    s2 += coeff[k] * (v[i, 2] - v[q, 2])
            out[i, 0] = s0
            out[i, 1] = s1
            if three:
                out[i, 2] = s2
        else:
            for k in range(m):
                q = _at(j, begin + k)
                for c in range(nv):
                    out[i, c] += coeff[k] * (v[i, c] - v[q, c])
    return out


@njit(cache=True, inline="never")
def _row_viscous_pair(r2, factor, inside, mu_j, rho_j, mu_i, rho_i, eta2, m, out):
    """Eq. (7)'s pair coefficient without the neighbour's mass, (mu_i + mu_j)
    (x_ij . grad W) / (rho_i rho_j (r^2 + eta^2)), symmetric in i and j, of a row's m
    staged pairs, 0 where ``inside`` is 0."""
    for k in range(m):
        f = factor[k] if inside[k] else 0.0
        out[k] = (mu_i + mu_j[k]) * (r2[k] * f) / (rho_i * rho_j[k] * (r2[k] + eta2))


@njit(cache=True)
def viscous_acceleration_pairs_once(x, row_start, j, eta2, mass, rho, mu, v, cutoff, h, a,
                                    closest, identity):
    """``viscous_acceleration`` on search pairs (to round-off), each pair measured once
    for both its particles, as ``xu_shift_sums`` takes them: the pair (i, q), q > i,
    adds m_q s_iq (v_i - v_q) to i and, q owned, m_i s_iq (v_q - v_i) to q, s_iq the
    symmetric coefficient (``_row_viscous_pair``).  The closest pair comes as
    ``closest_pair`` finds it (each pair is met first in the row of its lower index,
    in both).  Returns (the sums, r_min, i)."""
    n_owned = len(row_start) - 1
    three = x.shape[1] == 3
    nv = v.shape[1]
    velocity = nv == x.shape[1]
    inv_h = 1.0 / h
    below, above = _support_edges(cutoff)
    longest = _longest_row(row_start)
    d0, d1, d2, r2, r, f, inside = _row_buffers(longest)
    qs = np.empty(longest, dtype=np.uint32)
    coeff, mu_j, rho_j = np.empty(longest), np.empty(longest), np.empty(longest)
    out = np.zeros((n_owned, nv))
    check = identity.shape[0] > 0
    best = np.inf
    where = -1
    for i in range(n_owned):
        m = _upper_row(x, i, j, row_start[i], row_start[i + 1], three, d0, d1, d2, r2, qs)
        if closest:
            for k in range(m):
                if r2[k] < best and not (check and identity[qs[k]] == identity[i]):
                    best = r2[k]
                    where = i
        _row_factors(r2, m, inv_h, a, cutoff, below, above, r, f, inside)
        for k in range(m):
            q = qs[k]
            mu_j[k] = mu[q]
            rho_j[k] = rho[q]
        _row_viscous_pair(r2, f, inside, mu_j, rho_j, mu[i], rho[i], eta2, m, coeff)
        mass_i = mass[i]
        if velocity:
            s0 = s1 = s2 = 0.0
            for k in range(m):
                q = qs[k]
                c = coeff[k]
                e0 = c * (v[i, 0] - v[q, 0])
                e1 = c * (v[i, 1] - v[q, 1])
                e2 = c * (v[i, 2] - v[q, 2]) if three else 0.0
                mass_q = mass[q]
                s0 += mass_q * e0
                s1 += mass_q * e1
                s2 += mass_q * e2
                if q < n_owned:
                    out[q, 0] -= mass_i * e0
                    out[q, 1] -= mass_i * e1
                    if three:
                        out[q, 2] -= mass_i * e2
            out[i, 0] += s0
            out[i, 1] += s1
            if three:
                out[i, 2] += s2
        else:
            for k in range(m):
                q = qs[k]
                for c in range(nv):
                    e = coeff[k] * (v[i, c] - v[q, c])
                    out[i, c] += mass[q] * e
                    if q < n_owned:
                        out[q, c] -= mass_i * e
    return out, np.sqrt(best), where


@njit(cache=True)
def pressure_laplacian_coefficients(x, row_start, j, factor, eta2, volume, rho):
    """Eq. (8) per pair: c_ij = -4 V_j / (rho_i + rho_j) (x_ij . grad W) / (r^2 + eta^2)."""
    n_owned = len(row_start) - 1
    three = x.shape[1] == 3
    longest = _longest_row(row_start)
    d0, d1, d2, r2 = np.empty(longest), np.empty(longest), np.empty(longest), np.empty(longest)
    volume_j, rho_j = np.empty(longest), np.empty(longest)
    out = np.empty(len(j))
    for i in range(n_owned):
        begin, end = row_start[i], row_start[i + 1]
        _stage_row(x, i, j, begin, end, three, d0, d1, d2, r2)
        for k in range(end - begin):
            q = _at(j, begin + k)
            volume_j[k] = volume[q]
            rho_j[k] = rho[q]
        _row_laplacian(r2, factor[begin:end], volume_j, rho_j, rho[i], eta2, end - begin,
                       out[begin:end])
    return out


INSERTION_SORT_LIMIT = 256
"""Rows up to this long are insertion-sorted (2D: ~29 entries, 3D: ~107), longer ones
(h/dx = 2 in 3D: ~900) go through argsort, O(k log k) instead of O(k^2).  The search
lists a row's neighbours in cell order and the owned particles are kept in that order
(``Decomposition.owned_order``), so rows arrive nearly sorted (3D Taylor-Green, 97,336
particles: 7 descents in a row of 107) and the insertion costs little more than a
copy: the 3D x* pass 445 -> 379 ms against argsort (limit 48, seventh round of #8)."""


@njit(cache=True, inline="always")
def _inserted(pos, column, value, count, indices, values):
    """A new entry at ``pos`` of the entries ..count, those from ``pos`` on moved up one;
    returns the new count."""
    for s in range(count, pos, -1):
        indices[s] = indices[s - 1]
        values[s] = values[s - 1]
    indices[pos] = column
    values[pos] = value
    return count + 1


@njit(cache=True, inline="always")
def _insertion_sorted(start, count, indices, values, flags):
    """Entries start..count (uint64 positions) of ``indices``/``values`` sorted by
    column in place, by a stable insertion that tests each entry once against the one
    before and shifts while it searches (the rows come nearly sorted); ``flags`` (if
    not empty: one per entry, from position ``start``) move with their entries.
    Returns how many columns repeat.  Unsigned positions: numba then skips the
    negative-index wraparound on every access."""
    one = np.uint64(1)
    flagged = len(flags) > 0
    s = start + one
    while s < count:
        column = indices[s]
        if indices[s - one] > column:
            value = values[s]
            flag = flags[s - start] if flagged else 0
            t = s
            while t > start and indices[t - one] > column:
                indices[t] = indices[t - one]
                values[t] = values[t - one]
                if flagged:
                    flags[t - start] = flags[t - one - start]
                t -= one
            indices[t] = column
            values[t] = value
            if flagged:
                flags[t - start] = flag
        s += one
    repeats = 0
    s = start + one
    while s < count:
        repeats += indices[s] == indices[s - one]
        s += one
    return repeats


@njit(cache=True, inline="always")
def _repeats_summed(start, count, indices, values):
    """The sorted entries start..count with each repeated column's values summed in
    their order into its first entry (a particle's own periodic image, or two images
    of one particle: small boxes); returns the new count (int64)."""
    one = np.uint64(1)
    out = start
    s = start + one
    while s < count:
        if indices[s] == indices[out]:
            values[out] += values[s]
        else:
            out += one
            indices[out] = indices[s]
            values[out] = values[s]
        s += one
    return np.int64(out + one)


@njit(cache=True, inline="always")
def _sorted_entries(start, count, indices, values):
    """Entries start..count sorted by column in place (``_insertion_sorted``), repeated
    columns then summed in their order; returns the new count (int64)."""
    if _insertion_sorted(start, count, indices, values, indices[:0]) == 0:   # no flags
        return np.int64(count)
    return _repeats_summed(start, count, indices, values)


@njit(cache=True, inline="always")
def _copied_and_sorted(begin, end, j, coefficients, row_of, diagonal_column, indices,
                       values, count):
    """A short row of A = -L: the pairs' -c_ij copied out in pair order with the
    diagonal sum_j c_ij after them, then sorted in place (``_sorted_entries``), into
    ``indices``/``values`` from ``count`` on; returns the new count and that sum."""
    one = np.uint64(1)
    e = base = np.uint64(count)
    diagonal = 0.0
    for p in range(begin, end):
        indices[e] = row_of[_at(j, p)]
        values[e] = -coefficients[p]
        e += one
        diagonal += coefficients[p]
    indices[e] = diagonal_column
    values[e] = diagonal
    return _sorted_entries(base, e + one, indices, values), diagonal


@njit(cache=True, inline="always")
def _assembled_row(begin, end, j, coefficients, row_of, diagonal_column, row_cols, row_vals,
                   indices, values, count):
    """The row of A = -L of pairs begin..end into ``indices``/``values`` from ``count``
    on: columns sorted, repeats summed, the diagonal (at ``diagonal_column``) sum_j
    c_ij added; returns the new count and that sum.  ``row_cols``/``row_vals``: room
    for a long row (argsort)."""
    start = count
    diagonal = 0.0
    if end - begin + 1 <= INSERTION_SORT_LIMIT:
        # the pairs' -c_ij copied out in pair order with the diagonal after them, then
        # sorted in place (_sorted_entries), rather than each entry inserted where it
        # sorts as it comes (a search and a shift, on signed positions): assemble_csr,
        # 2D, 10^5 after 30 steps (69% of rows out of order), AMD kind, 23 -> 18 ms.
        # The same entries, each sum taken in the same order (a repeat's values in
        # pair order, the diagonal's last), as before.
        return _copied_and_sorted(begin, end, j, coefficients, row_of, diagonal_column,
                                  indices, values, count)
    m = end - begin + 1
    row_cols[0] = diagonal_column
    row_vals[0] = 0.0
    for p in range(begin, end):
        row_cols[p - begin + 1] = row_of[_at(j, p)]
        row_vals[p - begin + 1] = -coefficients[p]
        diagonal += coefficients[p]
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
        if indices[s] == diagonal_column:
            values[s] += diagonal
            break
    return np.int64(count), diagonal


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
        count = _assembled_row(row_start[i], row_start[i + 1], j, coefficients, row_of,
                               first_row + i, row_cols, row_vals, indices, values, count)[0]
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
        m = _assembled_row(row_start[i], row_start[i + 1], j, coefficients, row_of,
                           first_row + i, row_cols, row_vals, sorted_cols, sorted_vals, 0)[0]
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
            q = _at(j, p)
            if _separation(x, i, x, q, three)[3] < cutoff2:
                out_j[count] = q
                out_c[count] = coefficients[p]
                count += 1
        out_start[i + 1] = count
    return out_start[:n_owned + 1], out_j[:count], out_c[:count]


@njit(cache=True, inline="never")
def _copied_row(row_j, c_row, m, row_of, diagonal_column, cols, vals, count):
    """A's row of a row's m pairs (``_assembled_row`` for a short row) into
    ``cols``/``vals`` from ``count`` on, in a function of its own; returns the new
    count."""
    return _copied_and_sorted(0, m, row_j, c_row, row_of, diagonal_column, cols, vals,
                              count)[0]


@njit(cache=True, inline="never")
def _copied_pair_rows(row_j, c_row, near, m, row_of, diagonal_column, lonely, cols, vals,
                      count, flags, p_cols, p_vals, p_count):
    """A's row (``_copied_row``) and the preconditioner's, of the ``near`` pairs, from
    one copy of the row: A's entries are sorted with their near flags (``flags``:
    room for m + 1), and the preconditioner's are the flagged ones in that order,
    with its diagonal sum_near c_ij (all c_ij if ``lonely``: no near pair).  The
    entries and sums ``_assembled_row`` gives each.  Into ``cols``/``vals`` from
    ``count`` and ``p_cols``/``p_vals`` from ``p_count``; returns both new counts, or
    (-1, -1) if a column repeats (A's entries then sorted but not summed: the
    caller assembles the row another way)."""
    one = np.uint64(1)
    e = base = np.uint64(count)
    diagonal = near_diagonal = 0.0
    for k in range(m):
        cols[e] = row_of[_at(row_j, k)]
        vals[e] = -c_row[k]
        flags[k] = near[k]
        e += one
        diagonal += c_row[k]
        near_diagonal += c_row[k] if near[k] else 0.0
    cols[e] = diagonal_column
    vals[e] = diagonal
    flags[m] = 1
    end = e + one
    if _insertion_sorted(base, end, cols, vals, flags) > 0:
        return np.int64(-1), np.int64(-1)
    if lonely:
        near_diagonal = diagonal
    pe = np.uint64(p_count)
    s = base
    while s < end:
        # written always, kept if flagged: no branch on a coin flip
        column = cols[s]
        p_cols[pe] = column
        p_vals[pe] = near_diagonal if column == diagonal_column else vals[s]
        pe += np.uint64(flags[s - base])
        s += one
    return np.int64(end), np.int64(pe)


ALL_COLUMNS = np.int64(1) << 62
"""An upper column bound no matrix reaches: rows dealt with it go whole into the
first block (``ppe_rows`` without a split)."""


@njit(cache=True)
def ppe_rows(x, row_start, j, cutoff, h, a, eta2, volume, rho, row_of, first_row,
             n_columns_owned, pc_cutoff, v, g_start, g_j, g_factor, coefficients,
             a_ptr, a_col, a_val, b_ptr, b_col, b_val, p_ptr, p_col, p_val, q_ptr, q_col, q_val):
    """The pressure system at positions ``x`` in one pass over the search pairs:
    ``pair_geometry``, the eq. (8) coefficients of its pairs
    (``pressure_laplacian_coefficients``), the rows of A = -L (``assemble_csr``) and
    of the preconditioner's matrix (``pairs_within`` ``pc_cutoff`` and
    ``assemble_csr``, a row without such pair keeping its sum of all c_ij on the
    diagonal: ``ppe.preconditioner_csr``).  Each row is measured, its coefficients
    computed and its two matrix rows assembled while its
    pairs are in cache; the results are those of the separate passes, bit for bit.

    ``n_columns_owned`` < 0: whole rows, A into ``a_*`` and the preconditioner into
    ``p_*`` (``b_*``, ``q_*`` untouched); >= 0: split into PETSc's MPIAIJ blocks
    (``split_csr``), A's diagonal block into ``a_*``, its off-diagonal one into
    ``b_*``, the preconditioner's into ``p_*`` and ``q_*``.  ``pc_cutoff`` <= 0: no
    preconditioner rows (``p_*``, ``q_*`` untouched); an empty ``coefficients``: not
    kept (the rows are made from each row's own).  With ``v`` (owned + halo, not
    empty) the divergence of v on the geometry (``divergence``) comes too, else
    an empty array.  Outputs as in ``pair_geometry``
    and ``assemble_csr``, sized for every search pair (+ n_owned for the rows); the
    pointers ``a_ptr`` and ``b_ptr`` always n_owned + 1 long; views of the filled parts
    returned."""
    n_owned = len(row_start) - 1
    three = x.shape[1] == 3
    inv_h = 1.0 / h
    below, above = _support_edges(cutoff)
    near2 = pc_cutoff * pc_cutoff
    with_pc = pc_cutoff > 0.0
    keep_coefficients = coefficients.shape[0] > 0
    with_divergence = v.shape[0] > 0
    div = np.empty(n_owned if with_divergence else 0)
    whole = n_columns_owned < 0
    if whole:
        low, high = np.int64(0), ALL_COLUMNS
    else:
        low, high = np.int64(first_row), np.int64(first_row + n_columns_owned)
    longest = _longest_row(row_start)
    d0, d1, d2, r2, r, f, inside = _row_buffers(longest)
    near = np.empty(longest, dtype=np.int8)
    flags = np.empty(longest, dtype=np.int8)
    volume_j, rho_j, c_row = np.empty(longest), np.empty(longest), np.empty(longest)
    row_cols = np.empty(longest, dtype=np.int64)
    row_vals = np.empty(longest)
    sorted_cols = np.empty(longest, dtype=np.int32)
    sorted_vals = np.empty(longest)
    near_j = np.empty(longest, dtype=np.int32)
    near_c = np.empty(longest)
    g_start[0] = 0
    a_ptr[0] = b_ptr[0] = 0
    if with_pc:
        p_ptr[0] = q_ptr[0] = 0
    count = na = nb = npc = nq = 0
    for i in range(n_owned):
        begin, end = row_start[i], row_start[i + 1]
        # the row's pairs inside the support, then their coefficients
        first = count
        # (pair_geometry's row, written out: as an inline function shared with it, LLVM
        # made this pass 72.6 -> 78.8 ms; the kept pairs are then staged again from x,
        # in cache, rather than their staged values compacted: 2D, 10^5, AMD kind, the
        # pass 88.5 -> 76.3 ms)
        _stage_row(x, i, j, begin, end, three, d0, d1, d2, r2)
        _row_factors(r2, end - begin, inv_h, a, cutoff, below, above, r, f, inside)
        for k in range(end - begin):
            g_j[count] = j[begin + k]
            g_factor[count] = f[k]
            count += inside[k]
        g_start[i + 1] = count
        m = count - first
        _stage_row(x, i, g_j, first, count, three, d0, d1, d2, r2)
        n_near_pairs = 0
        for k in range(m):
            q = _at(g_j, first + k)
            volume_j[k] = volume[q]
            rho_j[k] = rho[q]
            near[k] = r2[k] < near2
            n_near_pairs += near[k]
        _row_laplacian(r2, g_factor[first:count], volume_j, rho_j, rho[i], eta2, m, c_row)
        if with_divergence:
            total = 0.0
            for k in range(m):
                q = _at(g_j, first + k)
                dv = (v[q, 0] - v[i, 0]) * d0[k] + (v[q, 1] - v[i, 1]) * d1[k]
                if three:
                    dv += (v[q, 2] - v[i, 2]) * d2[k]
                total += volume_j[k] * g_factor[first + k] * dv
            div[i] = total
        if keep_coefficients:
            coefficients[first:count] = c_row[:m]
        row_j = g_j[first:count]
        if with_pc and m + 1 <= INSERTION_SORT_LIMIT:
            # both matrices' rows from one sorted copy of the row (_copied_pair_rows);
            # its own function, as _copied_row (below), measured with it: 2D Taylor-
            # Green at step 40, AMD kind, the pass at 10^5 whole 56.3 -> 44.7 ms for
            # A alone, 62.8 -> 50.4 with the preconditioner's rows; split (rank 0 of
            # 2 at 2e5) 60.3 -> 54.9 and 59.4 -> 54.9 (each entry inserted where it
            # sorts, as it came, before)
            if whole:
                stop_a, stop_p = _copied_pair_rows(row_j, c_row, near, m, row_of,
                                                   first_row + i, n_near_pairs == 0,
                                                   a_col, a_val, na, flags, p_col, p_val,
                                                   npc)
            else:
                stop_a, stop_p = _copied_pair_rows(row_j, c_row, near, m, row_of,
                                                   first_row + i, n_near_pairs == 0,
                                                   sorted_cols, sorted_vals, 0, flags,
                                                   near_j, near_c, 0)
            if stop_a >= 0:
                if whole:
                    na, npc = stop_a, stop_p
                else:
                    na, nb = _dealt_row(sorted_cols, sorted_vals, 0, stop_a, low, high,
                                        a_col, a_val, na, b_col, b_val, nb)
                    npc, nq = _dealt_row(near_j, near_c, 0, stop_p, low, high,
                                         p_col, p_val, npc, q_col, q_val, nq)
                a_ptr[i + 1] = na
                b_ptr[i + 1] = nb
                p_ptr[i + 1] = npc
                q_ptr[i + 1] = nq
                continue
            # a repeated column (small periodic boxes): assembled below
        if m + 1 <= INSERTION_SORT_LIMIT and not with_pc:
            # A's row alone (a reused set-up), in a function of its own: inlined into
            # this loop (as _assembled_row is, below) LLVM compiled it slower
            if whole:
                na = _copied_row(row_j, c_row, m, row_of, first_row + i, a_col, a_val, na)
            else:
                n_row = _copied_row(row_j, c_row, m, row_of, first_row + i, sorted_cols,
                                    sorted_vals, 0)
                na, nb = _dealt_row(sorted_cols, sorted_vals, 0, n_row, low, high,
                                    a_col, a_val, na, b_col, b_val, nb)
            a_ptr[i + 1] = na
            b_ptr[i + 1] = nb
            continue
        # whole rows: A's row sorted straight into its place in a_* (what dealing a
        # sorted copy of it out gives, without the copy)
        cols = a_col[na:] if whole else sorted_cols
        vals = a_val[na:] if whole else sorted_vals
        n_row, diagonal = _assembled_row(0, m, row_j, c_row, row_of, first_row + i,
                                         row_cols, row_vals, cols, vals, 0)
        if whole:
            na += n_row
        else:
            na, nb = _dealt_row(cols, vals, 0, n_row, low, high,
                                a_col, a_val, na, b_col, b_val, nb)
        a_ptr[i + 1] = na
        b_ptr[i + 1] = nb
        if not with_pc:
            continue
        # the preconditioner's row assembled apart from its near pairs (a third of
        # the row): the same entries and sums as sorting both rows at once, faster
        m_near = 0
        for k in range(m):
            near_j[m_near] = row_j[k]
            near_c[m_near] = c_row[k]
            m_near += near[k]
        cols = p_col[npc:] if whole else sorted_cols
        vals = p_val[npc:] if whole else sorted_vals
        n_near = _assembled_row(0, m_near, near_j, near_c, row_of, first_row + i,
                                row_cols, row_vals, cols, vals, 0)[0]
        if n_near_pairs == 0:
            # its one entry, the diagonal, gets all the row's c_ij (nonsingular, symmetric)
            vals[0] = diagonal
        if whole:
            npc += n_near
        else:
            npc, nq = _dealt_row(cols, vals, 0, n_near, low, high,
                                 p_col, p_val, npc, q_col, q_val, nq)
        p_ptr[i + 1] = npc
        q_ptr[i + 1] = nq
    n1 = n_owned + 1
    return (g_start[:n1], g_j[:count], g_factor[:count],
            coefficients[:count] if keep_coefficients else coefficients,
            a_ptr[:n1], a_col[:na], a_val[:na], b_ptr[:n1], b_col[:nb], b_val[:nb],
            p_ptr[:n1], p_col[:npc], p_val[:npc], q_ptr[:n1], q_col[:nq], q_val[:nq], div)


@njit(cache=True)
def viscous_rows(x, row_start, j, cutoff, h, a, eta2, mass, rho, mu, scale, row_of,
                 first_row, n_columns_owned, sign, offset, dt, v, identity, rhs,
                 a_ptr, a_col, a_val, b_ptr, b_col, b_val):
    """The implicit viscous step's system (``viscous.py``) in one pass over the search
    pairs at positions ``x``: eq. (7)'s c_ij = -s_i m_j (mu_i + mu_j) (x_ij . grad W) /
    (rho_i rho_j (r^2 + eta^2)) >= 0 of the pairs inside ``cutoff`` (s_i = ``scale``),
    the rows of M = I + dt (diag(sum_j c_ij) - [c_ij sign_j at column row_of[j]]) and
    rhs_i = v_i + dt sum_j c_ij offset_j (every column of ``v``, into ``rhs``).
    ``sign`` (owned + halo) is the halo rule's sign of one velocity component, 1 on
    owned rows; ``offset`` (owned + halo, as ``v``) its offsets, or empty: none.
    Rows sorted, repeats summed, whole into ``a_*`` (``n_columns_owned`` < 0) or split
    into PETSc's MPIAIJ blocks ``a_*`` / ``b_*`` (as ``ppe_rows``).  The closest pair
    comes too, as ``closest_pair`` finds it.  Returns views of the filled parts, the
    closest pair's r and i."""
    n_owned = len(row_start) - 1
    three = x.shape[1] == 3
    nv = v.shape[1]
    inv_h = 1.0 / h
    below, above = _support_edges(cutoff)
    whole = n_columns_owned < 0
    if whole:
        low, high = np.int64(0), ALL_COLUMNS
    else:
        low, high = np.int64(first_row), np.int64(first_row + n_columns_owned)
    with_offset = offset.shape[0] > 0
    check = identity.shape[0] > 0
    best = np.inf
    where = -1
    longest = _longest_row(row_start)
    d0, d1, d2, r2, r, f, inside = _row_buffers(longest)
    row_j = np.empty(longest, dtype=np.int32)
    row_f, c_row, row_vals = np.empty(longest), np.empty(longest), np.empty(longest)
    mass_j, mu_j, rho_j = np.empty(longest), np.empty(longest), np.empty(longest)
    c_pair = np.empty(longest)
    row_cols = np.empty(longest, dtype=np.int64)
    sorted_cols = np.empty(longest, dtype=np.int32)
    sorted_vals = np.empty(longest)
    a_ptr[0] = b_ptr[0] = 0
    na = nb = 0
    for i in range(n_owned):
        begin, end = row_start[i], row_start[i + 1]
        _stage_row(x, i, j, begin, end, three, d0, d1, d2, r2)
        for k in range(end - begin):
            if r2[k] < best and not (check and identity[_at(j, begin + k)] == identity[i]):
                best = r2[k]
                where = i
        # the pairs inside the support kept, with their r^2 (written always, kept by
        # the count; the other staged buffers are not needed after)
        _row_factors(r2, end - begin, inv_h, a, cutoff, below, above, r, f, inside)
        m = 0
        for k in range(end - begin):
            row_j[m] = j[begin + k]
            row_f[m] = f[k]
            r2[m] = r2[k]
            m += inside[k]
        for k in range(m):
            q = _at(row_j, k)
            mass_j[k] = mass[q]
            mu_j[k] = mu[q]
            rho_j[k] = rho[q]
        # eq. (7)'s coefficient, -c_ij / s_i (vectorised apart)
        _row_viscous(r2, row_f, mass_j, mu_j, rho_j, mu[i], rho[i], eta2, m, c_pair)
        total = 0.0
        s_i = -scale[i]
        for k in range(m):
            c = s_i * c_pair[k]
            c_pair[k] = c
            total += c
            c_row[k] = dt * c * sign[_at(row_j, k)]
        for comp in range(nv):
            rhs[i, comp] = v[i, comp]
        if with_offset:   # wall ghosts' offsets (a moving wall): dt sum_j c_ij offset_j
            for comp in range(nv):
                extra = 0.0
                for k in range(m):
                    extra += c_pair[k] * offset[_at(row_j, k), comp]
                rhs[i, comp] += dt * extra
        diagonal_column = first_row + i
        # whole rows straight into a_*, split ones sorted apart and dealt out
        cols = a_col if whole else sorted_cols
        vals = a_val if whole else sorted_vals
        start = na if whole else 0
        stop, assembled = _assembled_row(0, m, row_j, c_row, row_of, diagonal_column,
                                         row_cols, row_vals, cols, vals, start)
        # the assembly put sum_j dt c_ij sign_j on the diagonal (a particle's own wall
        # ghost adds its -dt c sign there too): M's diagonal is 1 + dt sum_j c_ij
        for e in range(start, stop):
            if cols[e] == diagonal_column:
                vals[e] += 1.0 + dt * total - assembled
                break
        if whole:
            na = stop
        else:
            na, nb = _dealt_row(sorted_cols, sorted_vals, 0, stop, low, high,
                                a_col, a_val, na, b_col, b_val, nb)
        a_ptr[i + 1] = na
        b_ptr[i + 1] = nb
    n1 = n_owned + 1
    return (a_ptr[:n1], a_col[:na], a_val[:na], b_ptr[:n1], b_col[:nb], b_val[:nb],
            np.sqrt(best), where)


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

@njit(cache=True, inline="always")
def _xu_row(r2, r, d0, d1, d2, m, w, out, i, three):
    """Xu's sum X_i (16) of a row's m > 0 staged pairs (r taken) into ``out[i]``."""
    total = 0.0
    for k in range(m):
        total += r[k]
    rbar2 = (total / m) ** 2
    _row_xu_weights(r2, r, rbar2, m, w)
    s0 = s1 = s2 = 0.0
    for k in range(m):
        s0 += w[k] * d0[k]
        s1 += w[k] * d1[k]
        s2 += w[k] * d2[k]
    out[i, 0] = s0
    out[i, 1] = s1
    if three:
        out[i, 2] = s2


@njit(cache=True)
def xu_shift_sum(x, row_start, j):
    """X_i = sum_j (rbar_i^2 / r_ij^2) x_ij / r_ij, rbar_i the mean neighbour distance."""
    n_owned = len(row_start) - 1
    dim = x.shape[1]
    three = dim == 3
    longest = _longest_row(row_start)
    d0, d1, d2, r2 = np.empty(longest), np.empty(longest), np.empty(longest), np.empty(longest)
    r, w = np.empty(longest), np.empty(longest)
    out = np.zeros((n_owned, dim))
    for i in range(n_owned):
        begin, end = row_start[i], row_start[i + 1]
        m = end - begin
        if m == 0:
            continue
        _stage_row(x, i, j, begin, end, three, d0, d1, d2, r2)
        _row_sqrt(r2, m, r)
        _xu_row(r2, r, d0, d1, d2, m, w, out, i, three)
    return out


@njit(cache=True)
def xu_shift_sums(x, row_start, j, cutoff, h, a, volume, f, x_sum, jac):
    """Xu's sum X_i (16) and the Jacobian of ``f`` (owned + halo, (n_total, k)) in form
    (6), as ``xu_shift_sum`` and ``jacobian_sums`` give them on the pair geometry (to
    round-off), each pair measured once for both its particles: the pair (i, q) is taken in row i when q > i and its terms
    added to both (q < n_owned) or to i alone (q a halo particle).  The search's
    pairs must list every owned pair in both its rows (``find_pairs`` does).
    X_i = rbar_i^2 sum_j x_ij / r_ij^3 with rbar_i = (sum_j r_ij) / M_i, the sums
    taken over the pairs inside the support; the Jacobian's term of a pair is
    V_q (f_q - f_i) (x) x_iq F for i and V_i (f_q - f_i) (x) x_iq F for q (x_qi = -x_iq).
    No geometry is kept.  X (n_owned, dim) and the Jacobian (n_owned, k, dim) go into
    ``x_sum`` and ``jac`` (contents overwritten; the caller's, so that the step can
    lend them memory already mapped), which are returned."""
    n_owned = len(row_start) - 1
    dim = x.shape[1]
    three = dim == 3
    nf = f.shape[1]
    inv_h = 1.0 / h
    below, above = _support_edges(cutoff)
    longest = _longest_row(row_start)
    d0, d1, d2, r2, r, fac, inside = _row_buffers(longest)
    qs = np.empty(longest, dtype=np.uint32)
    s = x_sum                                # sum_j x_ij / r^3, then X in its place
    s[:, :] = 0.0
    total_r = np.zeros(n_owned)
    count = np.zeros(n_owned, dtype=np.int64)
    jac[:, :, :] = 0.0
    row_jac = np.empty((nf, dim))
    df = np.empty(nf)
    plane_velocity_pressure = nf == 3 and not three
    space_velocity_pressure = nf == 4 and three
    plane_with_phi = nf == 4 and not three
    f0 = f1 = f2 = f3 = 0.0
    for i in range(n_owned):
        m = _upper_row(x, i, j, row_start[i], row_start[i + 1], three, d0, d1, d2, r2, qs)
        _row_factors(r2, m, inv_h, a, cutoff, below, above, r, fac, inside)
        row_jac[:, :] = 0.0
        j00 = j01 = j10 = j11 = j20 = j21 = 0.0
        j02 = j12 = j22 = j30 = j31 = j32 = 0.0
        if plane_velocity_pressure:
            f0, f1, f2 = f[i, 0], f[i, 1], f[i, 2]
        if space_velocity_pressure or plane_with_phi:
            f0, f1, f2, f3 = f[i, 0], f[i, 1], f[i, 2], f[i, 3]
        s0 = s1 = s2 = 0.0
        sum_r = 0.0
        n_in = 0
        volume_i = volume[i]
        for k in range(m):
            if not inside[k]:
                continue
            q = qs[k]
            owned = q < n_owned
            rk = r[k]
            w = 1.0 / (rk * rk * rk) if r2[k] > 0.0 else 0.0
            g0, g1, g2 = w * d0[k], w * d1[k], w * d2[k]
            s0 += g0
            s1 += g1
            s2 += g2
            sum_r += rk
            n_in += 1
            if owned:
                s[q, 0] -= g0
                s[q, 1] -= g1
                if three:
                    s[q, 2] -= g2
                total_r[q] += rk
                count[q] += 1
            volume_q = volume[q]
            if plane_velocity_pressure:
                # (u, v, p) in 2D: the six products in scalars (the generic loop over
                # the columns through arrays is a quarter slower)
                e0 = (f[q, 0] - f0) * fac[k]
                e1 = (f[q, 1] - f1) * fac[k]
                e2 = (f[q, 2] - f2) * fac[k]
                p00, p01 = e0 * d0[k], e0 * d1[k]
                p10, p11 = e1 * d0[k], e1 * d1[k]
                p20, p21 = e2 * d0[k], e2 * d1[k]
                j00 += volume_q * p00
                j01 += volume_q * p01
                j10 += volume_q * p10
                j11 += volume_q * p11
                j20 += volume_q * p20
                j21 += volume_q * p21
                if owned:
                    jac[q, 0, 0] += volume_i * p00
                    jac[q, 0, 1] += volume_i * p01
                    jac[q, 1, 0] += volume_i * p10
                    jac[q, 1, 1] += volume_i * p11
                    jac[q, 2, 0] += volume_i * p20
                    jac[q, 2, 1] += volume_i * p21
                continue
            if plane_with_phi:
                # (u, v, p, phi) in 2D (an interface corrected): eight products, in a
                # branch of its own (folded into the one above behind a flag, both ran
                # slower in one measurement)
                e0 = (f[q, 0] - f0) * fac[k]
                e1 = (f[q, 1] - f1) * fac[k]
                e2 = (f[q, 2] - f2) * fac[k]
                e3 = (f[q, 3] - f3) * fac[k]
                p00, p01 = e0 * d0[k], e0 * d1[k]
                p10, p11 = e1 * d0[k], e1 * d1[k]
                p20, p21 = e2 * d0[k], e2 * d1[k]
                p30, p31 = e3 * d0[k], e3 * d1[k]
                j00 += volume_q * p00
                j01 += volume_q * p01
                j10 += volume_q * p10
                j11 += volume_q * p11
                j20 += volume_q * p20
                j21 += volume_q * p21
                j30 += volume_q * p30
                j31 += volume_q * p31
                if owned:
                    jac[q, 0, 0] += volume_i * p00
                    jac[q, 0, 1] += volume_i * p01
                    jac[q, 1, 0] += volume_i * p10
                    jac[q, 1, 1] += volume_i * p11
                    jac[q, 2, 0] += volume_i * p20
                    jac[q, 2, 1] += volume_i * p21
                    jac[q, 3, 0] += volume_i * p30
                    jac[q, 3, 1] += volume_i * p31
                continue
            if space_velocity_pressure:
                # (u, v, w, p) in 3D: the twelve products in scalars likewise
                e0 = (f[q, 0] - f0) * fac[k]
                e1 = (f[q, 1] - f1) * fac[k]
                e2 = (f[q, 2] - f2) * fac[k]
                e3 = (f[q, 3] - f3) * fac[k]
                p00, p01, p02 = e0 * d0[k], e0 * d1[k], e0 * d2[k]
                p10, p11, p12 = e1 * d0[k], e1 * d1[k], e1 * d2[k]
                p20, p21, p22 = e2 * d0[k], e2 * d1[k], e2 * d2[k]
                p30, p31, p32 = e3 * d0[k], e3 * d1[k], e3 * d2[k]
                j00 += volume_q * p00
                j01 += volume_q * p01
                j02 += volume_q * p02
                j10 += volume_q * p10
                j11 += volume_q * p11
                j12 += volume_q * p12
                j20 += volume_q * p20
                j21 += volume_q * p21
                j22 += volume_q * p22
                j30 += volume_q * p30
                j31 += volume_q * p31
                j32 += volume_q * p32
                if owned:
                    jac[q, 0, 0] += volume_i * p00
                    jac[q, 0, 1] += volume_i * p01
                    jac[q, 0, 2] += volume_i * p02
                    jac[q, 1, 0] += volume_i * p10
                    jac[q, 1, 1] += volume_i * p11
                    jac[q, 1, 2] += volume_i * p12
                    jac[q, 2, 0] += volume_i * p20
                    jac[q, 2, 1] += volume_i * p21
                    jac[q, 2, 2] += volume_i * p22
                    jac[q, 3, 0] += volume_i * p30
                    jac[q, 3, 1] += volume_i * p31
                    jac[q, 3, 2] += volume_i * p32
                continue
            for c in range(nf):
                df[c] = (f[q, c] - f[i, c]) * fac[k]
            for c in range(nf):
                e0, e1 = df[c] * d0[k], df[c] * d1[k]
                row_jac[c, 0] += volume_q * e0
                row_jac[c, 1] += volume_q * e1
                if owned:
                    jac[q, c, 0] += volume_i * e0
                    jac[q, c, 1] += volume_i * e1
                if three:
                    e2 = df[c] * d2[k]
                    row_jac[c, 2] += volume_q * e2
                    if owned:
                        jac[q, c, 2] += volume_i * e2
        s[i, 0] += s0
        s[i, 1] += s1
        if three:
            s[i, 2] += s2
        total_r[i] += sum_r
        count[i] += n_in
        if plane_velocity_pressure:
            row_jac[0, 0], row_jac[0, 1] = j00, j01
            row_jac[1, 0], row_jac[1, 1] = j10, j11
            row_jac[2, 0], row_jac[2, 1] = j20, j21
        if plane_with_phi:
            row_jac[0, 0], row_jac[0, 1] = j00, j01
            row_jac[1, 0], row_jac[1, 1] = j10, j11
            row_jac[2, 0], row_jac[2, 1] = j20, j21
            row_jac[3, 0], row_jac[3, 1] = j30, j31
        if space_velocity_pressure:
            row_jac[0, 0], row_jac[0, 1], row_jac[0, 2] = j00, j01, j02
            row_jac[1, 0], row_jac[1, 1], row_jac[1, 2] = j10, j11, j12
            row_jac[2, 0], row_jac[2, 1], row_jac[2, 2] = j20, j21, j22
            row_jac[3, 0], row_jac[3, 1], row_jac[3, 2] = j30, j31, j32
        for c in range(nf):
            for b in range(dim):
                jac[i, c, b] += row_jac[c, b]
    for i in range(n_owned):
        if count[i] > 0:   # else no pair added to s[i]: it is still the 0 it was set to
            rbar = total_r[i] / count[i]
            for b in range(dim):
                x_sum[i, b] = rbar * rbar * s[i, b]
    return x_sum, jac


# -- small per-particle passes of the step -----------------------------------------

@njit(cache=True)
def largest_separation(x, y):
    """max_i |x_i - y_i| over the rows of two (n, dim) arrays (0 without rows): how far
    the particles moved since the search, without numpy's (n, dim) temporary."""
    dim = x.shape[1]
    best = 0.0
    for i in range(x.shape[0]):
        s = 0.0
        for b in range(dim):
            d = x[i, b] - y[i, b]
            s += d * d
        best = max(best, s)
    return np.sqrt(best)


@njit(cache=True)
def taylor_corrected(values, gradient, displacement, first, out):
    """values_ic + sum_b gradient_i(first+c)b displacement_ib, eq. (17), for (n, k)
    values and a Jacobian (n, >= first + k, dim) whose columns first.. are theirs (the
    step's Jacobian of (v, p, ...) is read in place, not sliced into a copy), into
    ``out`` (n, k), which may be ``values`` itself (each entry is read before it is
    written), and returned."""
    n, k = values.shape
    dim = displacement.shape[1]
    for i in range(n):
        for c in range(k):
            s = 0.0
            for b in range(dim):
                s += gradient[i, first + c, b] * displacement[i, b]
            out[i, c] = values[i, c] + s
    return out


@njit(cache=True)
def neighbour_range(x, row_start, j, cutoff, f):
    """The least and the greatest of each component of the vectors ``f`` (owned + halo,
    (n_total, dim), dim 2 or 3: velocities) over each owned particle and the particles
    of its row closer than ``cutoff`` (``_inside``'s test): ``(low, high)``, each
    (n_owned, dim).  Branch-free in the pair loop (a select, not an if: 3.7 times
    faster at 10^5 in 2D), the square root only near the edge."""
    n_owned = len(row_start) - 1
    three = x.shape[1] == 3
    below, above = _support_edges(cutoff)
    low = np.empty((n_owned, f.shape[1]))
    high = np.empty((n_owned, f.shape[1]))
    for i in range(n_owned):
        xi0, xi1 = x[i, 0], x[i, 1]
        xi2 = x[i, 2] if three else 0.0
        lo0 = hi0 = f[i, 0]
        lo1 = hi1 = f[i, 1]
        lo2 = hi2 = f[i, 2] if three else 0.0
        for p in range(row_start[i], row_start[i + 1]):
            q = j[p]
            d0, d1 = xi0 - x[q, 0], xi1 - x[q, 1]
            r2 = d0 * d0 + d1 * d1
            if three:
                d2 = xi2 - x[q, 2]
                r2 += d2 * d2
            w = r2 < below
            if not w and r2 < above:   # rare: decided on r, as _inside does
                w = np.sqrt(r2) < cutoff
            a, b = f[q, 0], f[q, 1]
            lo0, hi0 = min(lo0, a if w else lo0), max(hi0, a if w else hi0)
            lo1, hi1 = min(lo1, b if w else lo1), max(hi1, b if w else hi1)
            if three:
                c = f[q, 2]
                lo2, hi2 = min(lo2, c if w else lo2), max(hi2, c if w else hi2)
        low[i, 0], low[i, 1], high[i, 0], high[i, 1] = lo0, lo1, hi0, hi1
        if three:
            low[i, 2], high[i, 2] = lo2, hi2
    return low, high


# -- the phase-area diagnostic (interface.colour_areas) ------------------------------

@njit(cache=True, inline="always")
def _stencil_axis(xp, origin, cell, first, shape, reach, d):
    """Along one axis: the signed offsets from the particle at ``xp`` to the centres of
    the 2 reach + 1 cells around it (as ``interface.shepard_colours_numpy`` computes
    them) into ``d``; returns the local index of the first of those cells and the
    range lo..hi of them that are this rank's."""
    base = np.int64(np.floor((xp - origin) / cell - 0.5))
    for k in range(2 * reach + 1):
        d[k] = origin + ((base + k - reach) + 0.5) * cell - xp
    start = base - reach - first
    return start, max(0, -start), min(2 * reach + 1, shape - start)


@njit(cache=True, inline="never")
def _cell_row_weights(r2, m, inv_h, a, radius2, volume, out):
    """V W(r) of m cells along the grid's last axis, 0 beyond the support."""
    for k in range(m):
        w = volume * _w(np.sqrt(r2[k]), inv_h, a)
        out[k] = w if r2[k] < radius2 else 0.0


@njit(cache=True)
def shepard_sums(x, volume, phase, n_phases, origin, cell, first, shape, reach, h, a):
    """sum_j V_j c_Pj W(x_c - x_j) per phase P and sum_j V_j W(x_c - x_j) at the cell
    centres x_c of a grid (``interface.AreaGrid``: ``origin``, ``cell``, this rank's
    ``first`` cell and ``shape`` per axis, C order), each particle scattering into the
    cells within 3h of it (``reach`` cells per axis around its own): (numerator
    (n_phases, cells), denominator (cells)).  One pass, no temporaries (the numpy
    reference builds (particles x stencil) arrays); the weights of a row of cells
    along the last axis computed together (vectorised) and added to consecutive
    cells."""
    n, dim = x.shape
    inv_h = 1.0 / h
    radius2 = (SUPPORT * h) ** 2
    size = 1
    for k in range(dim):
        size *= shape[k]
    numerator = np.zeros((n_phases, size))
    denominator = np.zeros(size)
    longest = 2 * reach.max() + 1
    d = np.empty((3, longest))
    r2 = np.empty(longest)
    w = np.empty(longest)
    start = np.zeros(3, dtype=np.int64)
    lo = np.zeros(3, dtype=np.int64)
    hi = np.ones(3, dtype=np.int64)
    last = dim - 1
    stride0 = shape[1] if dim == 2 else shape[1] * shape[2]
    stride1 = 1 if dim == 2 else shape[2]
    for p in range(n):
        for k in range(dim):
            start[k], lo[k], hi[k] = _stencil_axis(x[p, k], origin[k], cell[k], first[k],
                                                   shape[k], reach[k], d[k])
        vp = volume[p]
        ph = phase[p]
        m = hi[last] - lo[last]
        if m <= 0:
            continue
        for k0 in range(lo[0], hi[0]):
            r2_0 = d[0, k0] * d[0, k0]
            k1_range = range(lo[1], hi[1]) if dim == 3 else range(0, 1)
            for k1 in k1_range:
                r2_01 = r2_0 + d[1, k1] * d[1, k1] if dim == 3 else r2_0
                for k in range(m):
                    r2[k] = r2_01 + d[last, lo[last] + k] * d[last, lo[last] + k]
                _cell_row_weights(r2, m, inv_h, a, radius2, vp, w)
                c = (start[0] + k0) * stride0 + start[last] + lo[last]
                if dim == 3:
                    c += (start[1] + k1) * stride1
                for k in range(m):
                    denominator[c + k] += w[k]
                    numerator[ph, c + k] += w[k]
    return numerator, denominator


# -- the level set's distance to the interface (redistance.py) -------------------------

@njit(cache=True, inline="always")
def _segment_distance2(x, p, a, b, dim):
    """|x_p - s|^2 for the nearest point s of the segment [a, b] (rows of ``points``)."""
    ab2 = 0.0
    t = 0.0
    for k in range(dim):
        e = b[k] - a[k]
        ab2 += e * e
        t += (x[p, k] - a[k]) * e
    t = min(max(t / ab2, 0.0), 1.0) if ab2 > 0.0 else 0.0
    d2 = 0.0
    for k in range(dim):
        e = x[p, k] - (a[k] + t * (b[k] - a[k]))
        d2 += e * e
    return d2


@njit(cache=True)
def rows_meeting_another_value(row_start, j, values):
    """(row_start, j) of the CSR pair rows whose particle has a neighbour of another
    value (``values`` over owned + halo), the other rows emptied: one pass that stops
    at a row's first differing neighbour, and a copy of the kept rows."""
    n = len(row_start) - 1
    keep = np.zeros(n, dtype=np.bool_)
    count = 0
    for i in range(n):
        vi = values[i]
        for k in range(row_start[i], row_start[i + 1]):
            if values[j[k]] != vi:
                keep[i] = True
                count += row_start[i + 1] - row_start[i]
                break
    kept_start = np.empty(n + 1, dtype=row_start.dtype)
    kept_j = np.empty(count, dtype=j.dtype)
    kept_start[0] = 0
    m = 0
    for i in range(n):
        if keep[i]:
            for k in range(row_start[i], row_start[i + 1]):
                kept_j[m] = j[k]
                m += 1
        kept_start[i + 1] = m
    return kept_start, kept_j


@njit(cache=True)
def interface_distance(x, points, radius, origin):
    """The distance from each row of ``x`` to the curve (surface) sampled by ``points``,
    inf beyond ``radius``: the least of the distances to the segments from the nearest
    point to the second and to the third nearest (points closer than 1e-9 radius to the
    nearest one skipped: duplicates), or to the nearest point alone.  A cell list of the
    points of side ``radius`` whose lattice passes through ``origin`` (at or below every
    row of x and of points)."""
    n, dim = x.shape
    m = points.shape[0]
    out = np.full(n, np.inf)
    if m == 0:
        return out
    inv = 1.0 / radius
    shape = np.ones(3, dtype=np.int64)
    for k in range(dim):
        top = 0.0
        for q in range(m):
            top = max(top, points[q, k])
        for p in range(n):
            top = max(top, x[p, k])
        shape[k] = int(np.floor((top - origin[k]) * inv)) + 2
    cells = shape[0] * shape[1] * shape[2]
    cell_of = np.empty(m, dtype=np.int64)
    count = np.zeros(cells + 1, dtype=np.int64)
    for q in range(m):
        c = 0
        for k in range(dim):
            c = c * shape[k] + int(np.floor((points[q, k] - origin[k]) * inv))
        cell_of[q] = c
        count[c + 1] += 1
    for c in range(cells):
        count[c + 1] += count[c]
    order = np.empty(m, dtype=np.int64)
    fill = count[:-1].copy()
    for q in range(m):
        order[fill[cell_of[q]]] = q
        fill[cell_of[q]] += 1
    radius2 = radius * radius
    tiny2 = (1e-9 * radius) ** 2
    home = np.zeros(3, dtype=np.int64)
    best = np.empty(3)
    which = np.empty(3, dtype=np.int64)
    for p in range(n):
        for k in range(dim):
            home[k] = int(np.floor((x[p, k] - origin[k]) * inv))
        best[:] = np.inf   # the three nearest points so far, reset for each row of x
        which[:] = -1
        for c0 in range(max(home[0] - 1, 0), min(home[0] + 2, shape[0])):
            for c1 in range(max(home[1] - 1, 0), min(home[1] + 2, shape[1])):
                lo2 = max(home[2] - 1, 0) if dim == 3 else 0
                hi2 = min(home[2] + 2, shape[2]) if dim == 3 else 1
                for c2 in range(lo2, hi2):
                    c = (c0 * shape[1] + c1) * shape[2] + c2 if dim == 3 else c0 * shape[1] + c1
                    for s in range(count[c], count[c + 1]):
                        q = order[s]
                        d2 = 0.0
                        for k in range(dim):
                            e = x[p, k] - points[q, k]
                            d2 += e * e
                        if d2 >= radius2:
                            continue
                        # keep the three nearest, in order
                        if d2 < best[0]:
                            best[2], which[2] = best[1], which[1]
                            best[1], which[1] = best[0], which[0]
                            best[0], which[0] = d2, q
                        elif d2 < best[1]:
                            best[2], which[2] = best[1], which[1]
                            best[1], which[1] = d2, q
                        elif d2 < best[2]:
                            best[2], which[2] = d2, q
        if which[0] < 0:
            continue
        a = points[which[0]]
        d2 = best[0]
        for r in range(1, 3):
            if which[r] < 0:
                continue
            b = points[which[r]]
            gap = 0.0
            for k in range(dim):
                gap += (b[k] - a[k]) ** 2
            if gap > tiny2:
                d2 = min(d2, _segment_distance2(x, p, a, b, dim))
        out[p] = np.sqrt(d2)
    return out


@njit(cache=True, inline="always")
def _added_to_sorted_row(cols, vals, k, column, value):
    """Add ``value`` at ``column`` to the sorted row ``cols[:k]`` / ``vals[:k]`` (a new
    entry inserted in order if the column is not there); returns the new length."""
    low, high = 0, k
    while low < high:
        middle = (low + high) // 2
        if cols[middle] < column:
            low = middle + 1
        else:
            high = middle
    if low < k and cols[low] == column:
        vals[low] += value
        return k
    return _inserted(low, column, value, k, cols, vals)


@njit(cache=True)
def coupled_viscous_rows(ptr, col, val, t_start, t_j, coefficients, sign, row_of, dt):
    """The rows of the whole viscous stress's implicit step, the components coupled
    (``viscous.coupled_rows``, whose numpy form is the reference): per owned particle i
    and component a the row dim i + a holds component a's row of M (``ptr`` (dim, n + 1)
    into ``col`` / ``val``, sorted global particle columns) at columns dim col + a, and
    for the pairs p of row i (``t_start``, ``t_j``) -dt C[p,a,b] sign[j,b] at dim
    row_of[j] + b and dt C[p,a,b] at dim row_of[i] + b, added into the sorted row (rows
    without pairs, off the interface's band, are copied as they are).  Returns (indptr,
    indices, values)."""
    dim = ptr.shape[0]
    n = ptr.shape[1] - 1
    total = 0
    longest = 0
    for i in range(n):
        t = 2 * dim * (t_start[i + 1] - t_start[i])
        for a in range(dim):
            length = ptr[a, i + 1] - ptr[a, i]
            total += length + t
            longest = max(longest, length + t)
    out_ptr = np.empty(dim * n + 1, dtype=np.int64)
    out_col = np.empty(total, dtype=np.int64)
    out_val = np.empty(total)
    row_col = np.empty(longest, dtype=np.int64)
    row_val = np.empty(longest)
    out_ptr[0] = 0
    m = 0
    for i in range(n):
        own = row_of[i] * dim
        for a in range(dim):
            k = 0
            for e in range(ptr[a, i], ptr[a, i + 1]):
                row_col[k] = col[e] * dim + a
                row_val[k] = val[e]
                k += 1
            for p in range(t_start[i], t_start[i + 1]):
                q = t_j[p]
                other = row_of[q] * dim
                for b in range(dim):
                    c = dt * coefficients[p, a, b]
                    k = _added_to_sorted_row(row_col, row_val, k, other + b, -c * sign[q, b])
                    k = _added_to_sorted_row(row_col, row_val, k, own + b, c)
            for e in range(k):
                out_col[m] = row_col[e]
                out_val[m] = row_val[e]
                m += 1
            out_ptr[i * dim + a + 1] = m
    return out_ptr, out_col[:m], out_val[:m]
