"""The viscous term (7) taken implicitly: backward Euler instead of eq. (11)'s forward step.

Not in the paper (its eq. 11 is explicit, so the step obeys 0.125 h^2 / nu, METHOD.md §4);
opt-in with ``[viscosity] scheme = "implicit"``.  The explicit limit shrinks with the
square of the spacing: at fine resolution and low Reynolds number it, not the flow, sets
the step (2D Taylor-Green, Re = 100, dx = 1/316: 0.040 dx against the CFL step's 0.125
dx, README, performance).  Taken implicitly the term lifts that limit:

    w - dt L(w) = v^n + dt F_driving,    v* = w + dt F_balanced

L the Morris Laplacian (7) at x^n, (L v)_i = sum_j c_ij (v_j - v_i), c_ij >= 0
(its coefficients in ``_compiled.viscous_rows``).  A halo copy's velocity is its owner's times a
sign plus an offset (periodic and inter-rank copies: 1, 0; wall ghosts: the no-slip or
free-slip rule, ``Halo.velocity_rule``), so L(w) is affine in the owned unknowns: per
component k, the rows of

    M_k = I + dt (diag(sum_j c_ij) - [c_ij s_jk at column row(j)]),   b_k = v^n_k + dt sum_j c_ij o_jk

one PETSc MPIAIJ matrix per distinct sign pattern (one unless free-slip walls make the
normal component's sign differ), solved by KSP (BiCGStab + Jacobi by default: M is
diagonally dominant, and not symmetric where masses differ).

The body force: its components along periodic axes drive a flow that the walls'
friction balances and enter the solve (b_k += dt F_k: a steady Poiseuille flow is then
the explicit step's, L(v) = -F with the wall rule); those along wall-bounded axes are the
pressure's to balance and enter after the solve, their kick not mirrored at walls, as in
the explicit step's ``_with_halo_predicted``, so a fluid at rest under gravity gets the
uniform v* = dt F that the projection removes.  With the whole force in the solve a
fluid at rest would not stay at rest (the no-slip ghosts of dt F make a boundary layer
the projection cannot remove: measured 9.2e-3 after 10 steps at dt = 0.0078, g = 1,
against 2.7e-5); with the whole force after it, a Poiseuille flow would slip by dt F at
the walls (measured: 4.9% off the parabola at dt = 0.005).  First
order in time, as eq. (11); as dt -> 0 it tends to the explicit step
(tests/test_viscous.py).

With the whole viscous stress (``viscosity.stress = "full"``) and two viscosities, its
other term (1/rho) (grad v)^T grad mu is implicit too: linear in v on the corrected
gradients, it couples the components, and the step solves one system of dim N unknowns
(``coupled_rows``: the components' rows of M with the term's pair entries added) instead
of one per component.  Explicit beside the implicit (7) that term is as stiff as (7)
where mu jumps, and it blew up Hysing's test case 2 (README, rising bubble).
"""
from __future__ import annotations

import numpy as np

from . import _compiled, kernel
from .neighbours import PairList
from .operators import ETA2_FACTOR, _f64, support_cutoff
from .ppe import PressureSolver, SplitCSR, _mpi_land
from .scratch import Scratch, array as scratch_array
from .timing import Timers

PREFIX = "viscous_"
"""PETSc options prefix of the viscous solve (``-viscous_ksp_type bcgs``)."""


def system_rows(pairs: PairList, x: np.ndarray, h: float, mass: np.ndarray, rho: np.ndarray,
                mu: np.ndarray, scale: np.ndarray, sign: np.ndarray, offset: np.ndarray,
                dt: float, v: np.ndarray, row_of: np.ndarray, first_row: int,
                n_owned_columns: int | None = None, scratch: Scratch | None = None):
    """(rows of M for one component, rhs, (r_min, i)) at positions ``x`` (owned + halo)
    from the search ``pairs``, in one compiled pass (``_compiled.viscous_rows``): M = I +
    dt (diag(sum_j c_ij) - [c_ij sign_j]) with ``sign`` (owned + halo) that component's
    halo rule, rhs = v + dt sum_j c_ij offset_j for every column of ``v`` (owned) and
    ``offset`` (owned + halo), and the closest pair (``ops.closest_pair_on_pairs`` with
    ``row_of`` as the identity: a particle's own ghost does not count).  ``scale``: per
    owned row, the Laplacian correction's s_i (``ops.laplacian_normalisation``) or ones.
    Rows (indptr, indices, values), or ``SplitCSR`` with ``n_owned_columns`` (this rank's
    row count, on several ranks); with ``scratch``, in the arrays of the pressure
    matrix's rows (``ppe.assemble_system``): the matrix made of them must be gone
    before that is assembled."""
    x = _f64(x)
    n, m = pairs.n_owned, len(pairs.j)
    capacity = m + n
    v = _f64(v)
    rhs = np.empty_like(v)
    split = n_owned_columns is not None
    row_of = np.ascontiguousarray(row_of, dtype=np.int64)
    blocks = _compiled.viscous_rows(
        x, pairs.row_start, pairs.j, support_cutoff(h), float(h),
        kernel.normalisation(x.shape[1], h), ETA2_FACTOR * h * h, _f64(mass), _f64(rho),
        _f64(mu), _f64(scale), row_of, int(first_row),
        int(n_owned_columns) if split else -1, _f64(sign),
        _f64(offset) if np.any(offset) else np.zeros((0, v.shape[1])), float(dt), v, row_of,
        rhs, scratch_array(scratch, "matrix.d_ptr", n + 1, np.int32),
        scratch_array(scratch, "matrix.d_col", capacity, np.int32),
        scratch_array(scratch, "matrix.d_val", capacity),
        scratch_array(scratch, "matrix.o_ptr", n + 1, np.int32),
        scratch_array(scratch, "matrix.o_col", capacity if split else 0, np.int32),
        scratch_array(scratch, "matrix.o_val", capacity if split else 0))
    rows = SplitCSR(blocks[:3], blocks[3:6]) if split else blocks[:3]
    r_min, where = blocks[6:]
    return rows, rhs, ((float(r_min), int(where)) if where >= 0 else (float("inf"), -1))


def coupled_rows(component_rows, rhs: np.ndarray, transpose, sign: np.ndarray,
                 offset: np.ndarray, row_of: np.ndarray, dt: float):
    """``coupled_rows_numpy`` in one compiled pass (``_compiled.coupled_viscous_rows``):
    the same rows, the repeats summed in another order (the same to round-off)."""
    n, dim = rhs.shape
    i, j, coefficients = transpose
    rhs = _coupled_rhs(rhs, transpose, offset, dt)
    ptr = np.empty((dim, n + 1), dtype=np.int64)
    cols, vals, base = [], [], 0
    for a, (indptr, indices, values) in enumerate(component_rows):
        ptr[a] = np.asarray(indptr, dtype=np.int64) - indptr[0] + base
        base += len(indices)
        cols.append(np.asarray(indices, dtype=np.int64))
        vals.append(np.asarray(values, dtype=np.float64))
    t_start = np.zeros(n + 1, dtype=np.int64)
    np.cumsum(np.bincount(i, minlength=n), out=t_start[1:])   # i sorted: CSR pair order
    csr = _compiled.coupled_viscous_rows(
        ptr, np.concatenate(cols), np.concatenate(vals), t_start,
        np.ascontiguousarray(j, dtype=np.int64), _f64(coefficients), _f64(sign),
        np.ascontiguousarray(row_of, dtype=np.int64), float(dt))
    return csr, rhs


def _coupled_rhs(rhs: np.ndarray, transpose, offset: np.ndarray, dt: float) -> np.ndarray:
    """The coupled system's right-hand side: each component's, plus T's part of the
    halo rule's known offsets (a moving wall's ghosts), dt sum_p sum_b C[p,a,b] o_jb."""
    i, j, coefficients = transpose
    rhs = np.array(rhs, dtype=np.float64, copy=True)
    if len(i) and np.any(offset):
        for a in range(rhs.shape[1]):
            rhs[:, a] += np.bincount(i, weights=dt * np.einsum(
                "pb,pb->p", coefficients[:, a, :], offset[j]), minlength=len(rhs))
    return rhs


def coupled_rows_numpy(component_rows, rhs: np.ndarray, transpose, sign: np.ndarray,
                       offset: np.ndarray, row_of: np.ndarray, dt: float):
    """The rows and right-hand side of the backward-Euler step of the whole viscous
    stress (``viscosity.stress = "full"``), the components coupled:

    w - dt L(w) - dt T(w) = v_base,   T(v) = (1/rho) (grad v)^T grad mu,

    unknown (particle r, component a) numbered dim r + a.  ``component_rows``: per
    component k the whole CSR rows of M_k (``system_rows``: global particle columns);
    ``rhs`` (owned, dim): each component's right-hand side; ``transpose``: (i, j, C) of
    ``ops.viscous_transpose_coefficients``, T_{i,a} = sum_p sum_b C[p,a,b] (v_{j,b} -
    v_{i,b}) with the halo's affine rule v_j = sign_j w_row(j) + offset_j.  T couples
    the components and is as stiff as eq. (7) where mu jumps: explicit beside the
    implicit (7) it blew up the bubble of Hysing's test case 2 (density 1, viscosity 0.1
    in a liquid of 1000 and 10: README, rising bubble).  Returns ((indptr, indices,
    values) of dim n rows, sorted, repeats summed, global columns; the right-hand side
    (owned, dim))."""
    dim = len(component_rows)
    n = len(rhs)
    rows, cols, vals = [], [], []
    for a, (indptr, indices, values) in enumerate(component_rows):
        rows.append(np.repeat(np.arange(n, dtype=np.int64) * dim + a, np.diff(indptr)))
        cols.append(np.asarray(indices, dtype=np.int64) * dim + a)
        vals.append(np.asarray(values, dtype=np.float64))
    i, j, coefficients = transpose
    rhs = _coupled_rhs(rhs, transpose, offset, dt)
    if len(i):
        own = np.asarray(row_of, dtype=np.int64)[i] * dim
        other = np.asarray(row_of, dtype=np.int64)[j] * dim
        for a in range(dim):
            for b in range(dim):
                c = dt * coefficients[:, a, b]
                rows += [i * dim + a, i * dim + a]
                cols += [other + b, own + b]
                vals += [-c * sign[j, b], c]
    rows, cols, vals = np.concatenate(rows), np.concatenate(cols), np.concatenate(vals)
    order = np.lexsort((cols, rows))
    rows, cols, vals = rows[order], cols[order], vals[order]
    first = np.ones(len(rows), dtype=bool)
    first[1:] = (rows[1:] != rows[:-1]) | (cols[1:] != cols[:-1])
    starts = np.flatnonzero(first)
    vals = np.add.reduceat(vals, starts) if len(starts) else vals
    indptr = np.zeros(dim * n + 1, dtype=np.int64)
    np.cumsum(np.bincount(rows[starts], minlength=dim * n), out=indptr[1:])
    return (indptr, cols[starts], vals), rhs


class ImplicitViscosity:
    """The backward-Euler viscous step's KSP, created once per run (``PressureSolver``
    with the options prefix ``viscous_``); ``predict`` gives v* each step."""

    def __init__(self, comm, PETSc, options: dict[str, object], timers: Timers | None = None):
        self.comm = comm
        self.solver = PressureSolver(comm, PETSc, options, null_space=False, timers=timers,
                                     prefix=PREFIX, name="viscous", section="viscosity",
                                     phases=("viscous_solve",) * 3)
        self.iterations = 0   # of the last step, all components
        self.closest = (float("inf"), -1)   # the last step's closest pair (r, i)

    def predict(self, pairs: PairList, x: np.ndarray, h: float, mass: np.ndarray,
                rho: np.ndarray, mu: np.ndarray, scale: np.ndarray, v_base: np.ndarray,
                sign: np.ndarray, offset: np.ndarray, dt: float, row_of: np.ndarray,
                first_row: int, n_global: int, step: int,
                scratch: Scratch | None = None, guess: np.ndarray | None = None,
                transpose=None) -> np.ndarray:
        """w solving (I - dt L) w = ``v_base`` (owned: v^n plus the driving force's kick)
        at positions ``x`` (owned + halo), L with the halo's affine rule ``sign``,
        ``offset`` ((owned + halo, dim), 1 and 0 on owned rows); returns w (collective)
        and keeps the closest pair at ``x`` in ``closest`` ((r_min, i), ``system_rows``).
        ``scratch``: see ``system_rows``; ``guess`` (owned): the initial guess (default
        ``v_base``).  ``transpose``: (i, j, C) of ``ops.viscous_transpose_coefficients``,
        the whole viscous stress's other term, taken implicitly too: one system of the
        coupled components (``coupled_rows``) instead of one per component."""
        guess = v_base if guess is None else guess
        n, dim = v_base.shape
        if transpose is not None:
            return self._predict_coupled(pairs, x, h, mass, rho, mu, scale, v_base, sign,
                                         offset, dt, row_of, first_row, n_global, step,
                                         guess, transpose)
        split = n if self.comm.size > 1 else None
        # a component whose signs agree with the last one's on every rank shares its matrix
        same = [k > 0 and bool(self.comm.allreduce(
            bool(np.array_equal(sign[:, k], sign[:, k - 1])), op=_mpi_land())) for k in range(dim)]
        w = np.empty_like(v_base)
        self.iterations = 0
        for k in range(dim):
            if not same[k]:
                self.solver.release()   # its rows may be in the scratch arrays rewritten now
                rows, rhs, closest = system_rows(pairs, x, h, mass, rho, mu, scale, sign[:, k],
                                                 offset, dt, v_base, row_of, first_row, split,
                                                 scratch)
                if k == 0:
                    self.closest = closest
                self.solver.set_matrix(rows, n_global=n_global, first_row=first_row)
            # the matrix stays for the components that share it
            w[:, k], its = self.solver.solve(rhs[:, k], guess[:, k], step, keep=True)
            self.iterations += its
        self.solver.release()
        return w

    def _predict_coupled(self, pairs, x, h, mass, rho, mu, scale, v_base, sign, offset, dt,
                         row_of, first_row, n_global, step, guess, transpose) -> np.ndarray:
        """``predict`` with the whole viscous stress: one solve of the coupled system."""
        n, dim = v_base.shape
        self.solver.release()
        component_rows, rhs = [], np.empty_like(v_base)
        for k in range(dim):
            if k > 0 and np.array_equal(sign[:, k], sign[:, k - 1]):
                # the same halo rule: the same rows, and the rhs of every component
                component_rows.append(component_rows[-1])
            else:
                # new arrays (no scratch): every component's rows are alive at once
                rows, rhs_all, closest = system_rows(pairs, x, h, mass, rho, mu, scale,
                                                     sign[:, k], offset, dt, v_base, row_of,
                                                     first_row)
                if k == 0:
                    self.closest = closest
                component_rows.append(rows)
            rhs[:, k] = rhs_all[:, k]
        csr, rhs = coupled_rows(component_rows, rhs, transpose, sign, offset, row_of, dt)
        del component_rows
        self.solver.set_matrix(csr, n_global=dim * n_global, first_row=dim * first_row)
        w, self.iterations = self.solver.solve(
            rhs.ravel(), np.ascontiguousarray(guess, dtype=np.float64).ravel(), step)
        self.solver.release()
        return w.reshape(n, dim)

    def close(self) -> None:
        self.solver.close()

