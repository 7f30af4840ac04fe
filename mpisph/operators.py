"""SPH operators on pair arrays (paper eqs. 6-8), no MPI.

Every operator sums over the pairs (i owned, j owned or halo) of a pair
geometry; per-particle inputs are arrays over owned + halo particles
(length ``n_total``), outputs are over owned particles (length ``n_owned``).
Notation (METHOD.md): x_ij = x_i - x_j, V_j = m_j / rho_j, eta^2 = 0.01 h^2.

Two geometries, one set of operators: ``PairGeometry`` stores x_ij, r_ij and
grad W per pair and the operators below are pure numpy on it (the reference);
``CompactGeometry`` (what the solver uses, ``pair_geometry``) stores only the
pairs' CSR and the positions, and the operators hand it to the compiled
kernels of ``_compiled``, which recompute x_ij, r_ij and W where they use them.
"""
from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np

from . import _compiled as compiled
from . import kernel
from .neighbours import PairList, row_of_pairs
from .scratch import Scratch, array as scratch_array

ETA2_FACTOR = 0.01  # eta^2 = 0.01 h^2, the regularisation of eqs. (7)-(8)
# Pairs at the edge of the support, where W and grad W vanish, are dropped with
# a relative margin: round-off in r would otherwise keep one of two symmetric
# lattice neighbours at r = 3h and not the other, and Xu's shifting sum (15),
# whose weight does not vanish at 3h, would push particles of a perfect lattice.
SUPPORT_EDGE_TOLERANCE = 1e-9


def support_cutoff(h: float) -> float:
    """The distance below which a pair is inside the support 3h (less the tolerance)."""
    return kernel.SUPPORT * h * (1.0 - SUPPORT_EDGE_TOLERANCE)


@dataclass
class PairGeometry:
    """Separations and kernel gradients of the pairs inside the kernel support.

    Built from a ``PairList`` (which may carry a skin) and the current positions;
    pairs beyond 3h are dropped, so one neighbour search serves every stage of
    a step.
    """

    i: np.ndarray          # owned index
    j: np.ndarray          # owned + halo index
    dx: np.ndarray         # x_i - x_j, (npairs, dim)
    r: np.ndarray          # |x_ij|
    grad_w: np.ndarray     # grad_i W_ij, (npairs, dim)
    n_owned: int
    h: float
    dim: int

    @classmethod
    def from_pairs(cls, pairs: PairList, x: np.ndarray, h: float) -> "PairGeometry":
        dim = x.shape[1]
        dx = x[pairs.i] - x[pairs.j]
        r = np.sqrt(np.einsum("ij,ij->i", dx, dx))
        inside = r < support_cutoff(h)
        if not inside.all():
            dx, r = dx[inside], r[inside]
            i, j = pairs.i[inside], pairs.j[inside]
        else:
            i, j = pairs.i, pairs.j
        return cls(i, j, dx, r, kernel.gradient(dx, r, h, dim), pairs.n_owned, h, dim)

    @property
    def eta2(self) -> float:
        return ETA2_FACTOR * self.h * self.h

    def sum_over_j(self, pair_values: np.ndarray) -> np.ndarray:
        """Sum per-pair values (npairs,) or (npairs, k...) into owned particles i."""
        if pair_values.ndim == 1:
            return np.bincount(self.i, weights=pair_values, minlength=self.n_owned)
        flat = pair_values.reshape(len(pair_values), -1)
        out = np.empty((self.n_owned, flat.shape[1]))
        for c in range(flat.shape[1]):
            out[:, c] = np.bincount(self.i, weights=flat[:, c], minlength=self.n_owned)
        return out.reshape((self.n_owned,) + pair_values.shape[1:])

    def x_dot_grad_w(self) -> np.ndarray:
        """x_ij . grad_i W_ij (= r dW/dr <= 0), shared by eqs. (7) and (8)."""
        return np.einsum("ij,ij->i", self.dx, self.grad_w)


class CompactGeometry:
    """The pairs inside the kernel support as CSR (``row_start``, int32 ``j``), their
    kernel factor ``factor`` = (dW/dr) / r (grad_i W_ij = factor x_ij) and the
    positions: 12 bytes per pair.  The operators of this module run compiled on
    it; ``i``, ``dx``, ``r`` and ``grad_w`` are computed on first use (numpy, for
    diagnostics and tests), with the Bonet-Lok matrices applied if ``correction``
    (n_owned, dim, dim) is set (``corrected_gradients``).
    """

    def __init__(self, x: np.ndarray, row_start: np.ndarray, j: np.ndarray, factor: np.ndarray,
                 h: float, correction: np.ndarray | None = None):
        self.x = x
        self.row_start = row_start
        self.j = j
        self.factor = factor
        self.n_owned = len(row_start) - 1
        self.h = h
        self.dim = x.shape[1]
        self.correction = correction
        self.a = kernel.normalisation(self.dim, h)

    @classmethod
    def from_pairs(cls, pairs: PairList, x: np.ndarray, h: float,
                   scratch: Scratch | None = None) -> "CompactGeometry":
        """The geometry at ``x``; with ``scratch``, in its reused arrays (valid until the
        next geometry built with the same scratch)."""
        x = np.ascontiguousarray(x, dtype=np.float64)
        cutoff = support_cutoff(h)
        a = kernel.normalisation(x.shape[1], h)
        return cls(x, *compiled.pair_geometry(x, pairs.row_start, pairs.j, cutoff, h, a,
                                              *geometry_buffers(pairs, scratch)), h)

    def __len__(self) -> int:
        return len(self.j)

    @property
    def eta2(self) -> float:
        return ETA2_FACTOR * self.h * self.h

    @property
    def _correction(self) -> np.ndarray:
        """The correction matrices, or an empty array (the kernels' 'none')."""
        if self.correction is None:
            return np.zeros((0, self.dim, self.dim))
        return self.correction

    @cached_property
    def i(self) -> np.ndarray:
        return row_of_pairs(self.row_start)

    @cached_property
    def dx(self) -> np.ndarray:
        return self.x[self.i] - self.x[self.j]

    @cached_property
    def r(self) -> np.ndarray:
        return np.sqrt(np.einsum("ij,ij->i", self.dx, self.dx))

    @cached_property
    def grad_w(self) -> np.ndarray:
        grad = self.dx * self.factor[:, None]
        if self.correction is not None:
            grad = np.einsum("pbc,pc->pb", self.correction[self.i], grad)
        return grad

    sum_over_j = PairGeometry.sum_over_j
    x_dot_grad_w = PairGeometry.x_dot_grad_w


GEOMETRY_FACTOR = "geometry.factor"
"""The scratch name of a geometry's F_ij (``geometry_buffers``), float64, one per search pair."""


def geometry_buffers(pairs: PairList, scratch: Scratch | None) -> tuple[np.ndarray, ...]:
    """The arrays a compiled pass writes a ``CompactGeometry`` of ``pairs`` into (row
    pointer, j, F), long enough for every pair: ``scratch``'s (the same for every
    geometry built with it) or new ones."""
    n, m = pairs.n_owned, len(pairs.j)
    return (scratch_array(scratch, "geometry.row_start", n + 1, np.int64),
            scratch_array(scratch, "geometry.j", m, np.int32),
            scratch_array(scratch, GEOMETRY_FACTOR, m))


def pair_geometry(pairs: PairList, x: np.ndarray, h: float,
                  scratch: Scratch | None = None) -> CompactGeometry:
    """The solver's pair geometry: pairs inside the support at positions ``x`` (in the
    reused arrays of ``scratch``, if given: see ``CompactGeometry.from_pairs``)."""
    return CompactGeometry.from_pairs(pairs, x, h, scratch)


def _f64(a: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(a, dtype=np.float64)


def kernel_sum(g: PairGeometry) -> np.ndarray:
    """sum_j W_ij + W(0): the SPH number density of each owned particle."""
    if isinstance(g, CompactGeometry):
        return compiled.kernel_sum(g.x, g.row_start, g.j, g.h, g.a)
    return g.sum_over_j(kernel.value(g.r, g.h, g.dim)) + kernel.value(np.zeros(1), g.h, g.dim)[0]


def gradient(g: PairGeometry, volume: np.ndarray, f: np.ndarray) -> np.ndarray:
    """Difference-form gradient, eq. (6): (grad f)_i = sum_j V_j (f_j - f_i) grad_i W_ij.

    ``f`` is a scalar (n_total,) -> result (n_owned, dim); or a vector
    (n_total, k) -> the Jacobian (n_owned, k, dim), entry [a, b] = d f_a / d x_b.
    """
    if isinstance(g, CompactGeometry):
        jac = compiled.jacobian_sums(g.x, g.row_start, g.j, g.factor, _f64(volume),
                                     _f64(f.reshape(len(f), -1)), g._correction)
        return jac[:, 0, :] if f.ndim == 1 else jac
    df = f[g.j] - f[g.i]
    vw = volume[g.j][:, None] * g.grad_w
    if f.ndim == 1:
        return g.sum_over_j(df[:, None] * vw)
    return g.sum_over_j(df[:, :, None] * vw[:, None, :])


def divergence(g: PairGeometry, volume: np.ndarray, v: np.ndarray) -> np.ndarray:
    """(div v)_i = sum_j V_j (v_j - v_i) . grad_i W_ij, the divergence in form (6)."""
    if isinstance(g, CompactGeometry):
        return compiled.divergence(g.x, g.row_start, g.j, g.factor, _f64(volume), _f64(v),
                                   g._correction)
    dv = v[g.j] - v[g.i]
    return g.sum_over_j(volume[g.j] * np.einsum("ij,ij->i", dv, g.grad_w))


def pressure_acceleration(g: PairGeometry, volume: np.ndarray, rho: np.ndarray,
                          p: np.ndarray) -> np.ndarray:
    """((1/rho) grad p)_i of the projection (13), in the difference form (6) with the
    density averaged across the pair as in the Laplacian (8):

    ((1/rho) grad p)_i = sum_j V_j (2 / (rho_i + rho_j)) (p_j - p_i) grad_i W_ij.

    For one density this is (6) divided by rho.  Across a density jump it is the
    gradient whose divergence is (8), so a hydrostatic pressure (grad p = rho F in
    each phase) gives (1/rho) grad p = F on both sides of the interface; dividing (6)
    by rho_i instead mixes the two phases' slopes in the first rows and accelerates
    a fluid at rest there.
    """
    if isinstance(g, CompactGeometry):
        if g.correction is None:   # each pair once for both its particles
            return compiled.pressure_acceleration_once(g.x, g.row_start, g.j, g.factor,
                                                       _f64(volume), _f64(rho), _f64(p))
        return compiled.pressure_acceleration(g.x, g.row_start, g.j, g.factor, _f64(volume),
                                              _f64(rho), _f64(p), g._correction)
    i, j = g.i, g.j
    weight = volume[j] * (2.0 / (rho[i] + rho[j])) * (p[j] - p[i])
    return g.sum_over_j(weight[:, None] * g.grad_w)


def viscous_acceleration(g: PairGeometry, mass: np.ndarray, rho: np.ndarray,
                         mu: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Morris et al. (1997) viscous term, eq. (7), with rho_i rho_j (METHOD.md §3):

    ((1/rho) div(mu grad v))_i = sum_j m_j (mu_i + mu_j) (x_ij . grad_i W_ij)
                                 / (rho_i rho_j (r_ij^2 + eta^2)) v_ij.
    """
    if isinstance(g, CompactGeometry):
        return compiled.viscous_acceleration(g.x, g.row_start, g.j, g.factor, g.eta2,
                                             _f64(mass), _f64(rho), _f64(mu), _f64(v))
    i, j = g.i, g.j
    coeff = (mass[j] * (mu[i] + mu[j]) * g.x_dot_grad_w()
             / (rho[i] * rho[j] * (g.r * g.r + g.eta2)))
    return g.sum_over_j(coeff[:, None] * (v[i] - v[j]))


def rows_meeting_another_value(pairs: PairList, values: np.ndarray) -> PairList:
    """``pairs`` with only the rows of the owned particles that have a neighbour of
    another value (``values`` owned + halo; the phases' viscosities: the interface's
    band, 3h wide); the other rows are emptied.  The same particle indices, so that
    operators on it give zero on the emptied rows (``_compiled``: with numpy's gathers
    over every pair the term made Rayleigh-Taylor's step at 1e5 12-14% longer, with
    this pass 8-9%, interleaved runs, README)."""
    row_start, j = compiled.rows_meeting_another_value(pairs.row_start, pairs.j,
                                                       _f64(values))
    return PairList(j, row_start, pairs.n_owned, pairs.n_total, pairs.radius)


def viscous_transpose_acceleration(g: PairGeometry, volume: np.ndarray, rho: np.ndarray,
                                   mu: np.ndarray, v: np.ndarray) -> np.ndarray:
    """The part of the viscous stress's divergence that eq. (7) leaves out, per owned
    particle (not in the paper; ``viscosity.stress = "full"``):

    (1/rho) div(mu (grad v + grad v^T)) = (1/rho) div(mu grad v) + (1/rho) (grad v)^T grad mu

    for div v = 0; eq. (7) is the first term, this is the second,
    ((grad v)^T grad mu)_a = sum_b (d v_b / d x_a) (d mu / d x_b), both gradients in the
    form (6) on ``g`` (give it the corrected gradients, ``corrected_gradients``, for
    gradients exact for linear fields).  It vanishes where mu is uniform (to round-off:
    sum_j V_j (mu_j - mu_i) grad W_ij = 0) and carries the viscous stress's normal part
    across an interface where mu jumps, which (7) misses (a bubble in a liquid ten
    times as viscous: README, rising bubble).  ``v`` owned + halo (n_total, dim),
    ``volume``/``rho``/``mu`` owned + halo."""
    dim = v.shape[1]
    # one pass for both: the Jacobian of (v, mu), [i, a, b] = d (v, mu)_a / d x_b
    jacobian = gradient(g, volume, np.column_stack((v, mu)))
    n = len(jacobian)
    return (np.einsum("iba,ib->ia", jacobian[:, :dim, :], jacobian[:, dim, :])
            / rho[:n, None])


def viscous_transpose_coefficients(g: PairGeometry, volume: np.ndarray, rho: np.ndarray,
                                   mu: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The term of ``viscous_transpose_acceleration`` as a linear map of v, for an
    implicit step: (i, j, C) per pair with

    ((1/rho) (grad v)^T grad mu)_{i,a} = sum_pairs sum_b C[p, a, b] (v_{j,b} - v_{i,b}),
    C[p, a, b] = V_j (grad_i W_ij)_a (grad mu)_{i,b} / rho_i,

    grad mu in the form (6) on ``g`` (corrected gradients, as there); mu is a property
    of the phases, fixed within a step, so only v is unknown."""
    grad_mu = gradient(g, volume, mu)
    i, j = g.i, g.j
    coefficients = ((volume[j] / rho[i])[:, None, None] * g.grad_w[:, :, None]
                    * grad_mu[i][:, None, :])
    return i, j, coefficients


def laplacian_normalisation(g: PairGeometry, volume: np.ndarray) -> np.ndarray:
    """s_i = d / sum_j V_j r_ij^2 (-x_ij . grad_i W_ij) / (r_ij^2 + eta^2), per owned particle.

    The Laplacians (7)-(8) applied to f = |x - x_i|^2 / 2, whose Laplacian is d, give
    1/s_i; multiplying the operator by s_i makes it exact for that field, and on a
    lattice for every quadratic one.  This removes the eta^2 = 0.01 h^2 bias of the
    nearest neighbours (s = 1.006 inside a 2D lattice at h = dx); it is a scalar (the
    trace) of the tensor correction of second derivatives of Fatehi & Manzari (2011),
    Comput. Math. Appl. 61:482, and does not cure the noise of a disordered cloud
    (measured: 64% against 63% error for a sinusoid on a lattice perturbed by 0.2 dx).
    1 where the sum vanishes (no neighbours).
    """
    moment = g.sum_over_j(volume[g.j] * g.r * g.r * -g.x_dot_grad_w() / (g.r * g.r + g.eta2))
    return np.divide(g.dim, moment, out=np.ones(g.n_owned), where=moment > 0)


_NO_IDENTITY = np.zeros(0, dtype=np.int64)


def _identity(identity: np.ndarray | None) -> np.ndarray:
    return _NO_IDENTITY if identity is None else np.ascontiguousarray(identity, dtype=np.int64)


def _closest(r_min: float, where: int) -> tuple[float, int]:
    return (float(r_min), int(where)) if where >= 0 else (float("inf"), -1)


def largest_displacement(x: np.ndarray, x_before: np.ndarray) -> float:
    """max_i |x_i - x_before_i| (this rank's rows; 0 without): how far a particle moved
    since the search, for the skin test (compiled: no (n, dim) temporary)."""
    return float(compiled.largest_separation(_f64(x), _f64(x_before)))


def closest_pair_on_pairs(pairs: PairList, x: np.ndarray,
                          identity: np.ndarray | None = None) -> tuple[float, int]:
    """``closest_pair`` straight on the search pairs at positions ``x`` (no geometry)."""
    return _closest(*compiled.closest_pair(_f64(x), pairs.row_start, pairs.j, _identity(identity)))


def viscous_acceleration_on_pairs(pairs: PairList, x: np.ndarray, h: float, mass: np.ndarray,
                                  rho: np.ndarray, mu: np.ndarray, v: np.ndarray,
                                  identity: np.ndarray | None = None, closest: bool = False):
    """Eq. (7) straight on the search pairs at positions ``x``, those beyond the support
    skipped on the fly: ``viscous_acceleration(pair_geometry(pairs, x, h), ...)`` to
    round-off, without building (or storing) the geometry, for a stage that needs (7)
    alone.  Each pair is measured once for both its particles
    (``_compiled.viscous_acceleration_pairs_once``): ``pairs`` must list an owned pair
    in both its rows, as ``find_pairs`` does.  With ``closest``, returns (eq. 7, (r_min,
    i)): also ``closest_pair_on_pairs(pairs, x, identity)``, found in the same pass."""
    x = _f64(x)
    dim = x.shape[1]
    cutoff = support_cutoff(h)
    viscous, r_min, where = compiled.viscous_acceleration_pairs_once(
        x, pairs.row_start, pairs.j, ETA2_FACTOR * h * h, _f64(mass), _f64(rho),
        _f64(mu), _f64(v), cutoff, h, kernel.normalisation(dim, h), closest, _identity(identity))
    return (viscous, _closest(r_min, where)) if closest else viscous


def pressure_laplacian_coefficients(g: PairGeometry, volume: np.ndarray,
                                    rho: np.ndarray) -> np.ndarray:
    """Per-pair weights c_ij >= 0 of the Cleary & Monaghan (1999) Laplacian, eq. (8).

    (div((1/rho) grad p))_i = sum_j V_j 4/(rho_i + rho_j) p_ij (x_ij . grad_i W_ij)
                              / (r_ij^2 + eta^2)  =  sum_j c_ij (p_j - p_i).
    Rows of the matrix (c_ij off the diagonal, -sum_j c_ij on it) sum to zero.
    """
    if isinstance(g, CompactGeometry):
        return compiled.pressure_laplacian_coefficients(g.x, g.row_start, g.j, g.factor,
                                                        g.eta2, _f64(volume), _f64(rho))
    i, j = g.i, g.j
    return (-4.0 * volume[j] / (rho[i] + rho[j])) * g.x_dot_grad_w() / (g.r * g.r + g.eta2)


def pressure_laplacian(g: PairGeometry, volume: np.ndarray, rho: np.ndarray,
                       p: np.ndarray) -> np.ndarray:
    """Apply eq. (8) to a pressure field (for tests and diagnostics)."""
    c = pressure_laplacian_coefficients(g, volume, rho)
    return g.sum_over_j(c * (p[g.j] - p[g.i]))


def corrected_gradients(g: PairGeometry, volume: np.ndarray) -> PairGeometry:
    """The pair geometry with the kernel gradients of Bonet & Lok (1999):
    grad~_i W_ij = L_i grad_i W_ij,  L_i = [sum_j V_j grad_i W_ij (x_j - x_i)^T]^(-1),

    so that the gradient (6) and the divergence built on it are exact for linear
    fields, at walls and in a disordered particle cloud alike.  Only for (6) and its
    divergence: the Laplacians (7)-(8) keep x_ij . grad W of the plain kernel (a
    symmetric PPE).  Where the matrix is singular (a particle with too few
    neighbours) L_i is the identity.
    """
    if isinstance(g, CompactGeometry):
        moment = compiled.moment_matrices(g.x, g.row_start, g.j, g.factor, _f64(volume))
    else:
        moment = -g.sum_over_j(volume[g.j][:, None, None] * g.grad_w[:, :, None]
                               * g.dx[:, None, :])
    det = np.linalg.det(moment) if len(moment) else np.zeros(0)
    scale = np.abs(np.einsum("ijj->i", moment)) ** g.dim if len(moment) else np.zeros(0)
    ok = np.abs(det) > 1e-8 * np.maximum(scale, 1e-300)
    inverse = np.broadcast_to(np.eye(g.dim), moment.shape).copy()
    if ok.any():
        inverse[ok] = np.linalg.inv(moment[ok])
    if isinstance(g, CompactGeometry):
        return CompactGeometry(g.x, g.row_start, g.j, g.factor, g.h, correction=inverse)
    grad = np.einsum("pbc,pc->pb", inverse[g.i], g.grad_w)
    return PairGeometry(g.i, g.j, g.dx, g.r, grad, g.n_owned, g.h, g.dim)


def closest_pair(g: PairGeometry, identity: np.ndarray | None = None) -> tuple[float, int]:
    """(min_ij r_ij, the owned i of that pair): the particle clustering measure
    (inf, -1 without pairs).  With ``identity`` (over owned + halo: the particle a copy
    stands for, e.g. its global row), pairs of a particle with its own image (a wall
    ghost at twice its distance to the wall, a periodic image) are left out; ghosts
    of other particles count."""
    if isinstance(g, CompactGeometry):
        return closest_pair_on_pairs(g, g.x, identity)   # the same CSR rows
    r = g.r
    if identity is not None:
        r = np.where(identity[g.i] == identity[g.j], np.inf, r)
    if len(r) == 0 or not np.isfinite(r.min()):
        return float("inf"), -1
    k = int(np.argmin(r))
    return float(r[k]), int(g.i[k])
