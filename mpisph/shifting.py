"""Particle shifting: Xu, Stansby & Laurence (2009), paper eqs. (15)-(17), the
paper's method, or the Fickian shift of Lind et al. (2012) as an option.

After the projection step the particles are moved by a small artificial
displacement that evens out their distribution, and every hydrodynamic field
is carried to the new position by a first-order Taylor step (17), whichever
rule gave the displacement.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from . import kernel
from . import _compiled
from .operators import CompactGeometry, PairGeometry, _f64, support_cutoff

XU = "xu"
FICKIAN = "fickian"
KINDS = (XU, FICKIAN)


def mean_neighbour_distance(g: PairGeometry) -> np.ndarray:
    """rbar_i = (1/M_i) sum_j r_ij over the M_i neighbours of i (Xu 2009; METHOD.md §6)."""
    count = np.bincount(g.i, minlength=g.n_owned)
    total = np.bincount(g.i, weights=g.r, minlength=g.n_owned)
    return np.divide(total, count, out=np.zeros(g.n_owned), where=count > 0)


def xu_displacement(g: PairGeometry, coefficient: float, max_speed: float, dt: float) -> np.ndarray:
    """delta x_i = C alpha X_i, alpha = v_max dt, X_i = sum_j (rbar_i^2 / r_ij^2) n_ij  (15)-(16).

    n_ij = x_ij / r_ij points from j to i, so a crowded particle is pushed away
    from its neighbours.  Coincident pairs (r = 0) are skipped.
    """
    if isinstance(g, CompactGeometry):   # compiled, one pass without per-pair arrays
        return xu_scaled(coefficient, max_speed, dt, _compiled.xu_shift_sum(g.x, g.row_start, g.j))
    rbar = mean_neighbour_distance(g)
    with np.errstate(divide="ignore", invalid="ignore"):
        weight = np.where(g.r > 0.0, rbar[g.i] ** 2 / g.r ** 3, 0.0)   # (rbar^2/r^2) / r
    x_sum = g.sum_over_j(weight[:, None] * g.dx)
    return xu_scaled(coefficient, max_speed, dt, x_sum)


def xu_scaled(coefficient: float, max_speed: float, dt: float, x_sum: np.ndarray) -> np.ndarray:
    """delta x_i = C alpha X_i, alpha = v_max dt (15), from Xu's sum X_i (16)."""
    return coefficient * max_speed * dt * x_sum


def xu_sums(pairs, x: np.ndarray, h: float, volume: np.ndarray, f: np.ndarray,
            out: tuple[np.ndarray, np.ndarray] | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Xu's sum X_i (16) and the Jacobian of ``f`` (owned + halo, (n_total, k)) in form
    (6) at ``x`` from the search ``pairs``, in one compiled pass that measures each
    pair once for both its particles and keeps no geometry
    (``_compiled.xu_shift_sums``; ``pairs`` must list an owned pair in both its rows,
    as ``find_pairs`` does): ``xu_displacement``'s sum and ``operators.gradient`` on
    ``pair_geometry(pairs, x, h)``, to round-off.  ``out``: C-contiguous float arrays
    (n_owned, dim) and (n_owned, k, dim) to write them into, else new ones."""
    x = _f64(x)
    f = _f64(f.reshape(len(f), -1))
    n_owned, dim = pairs.n_owned, x.shape[1]
    if out is None:
        out = (np.empty((n_owned, dim)), np.empty((n_owned, f.shape[1], dim)))
    return _compiled.xu_shift_sums(
        x, pairs.row_start, pairs.j, support_cutoff(h), float(h),
        kernel.normalisation(dim, h), _f64(volume), f, *out)


def concentration(g: PairGeometry, volume: np.ndarray) -> np.ndarray:
    """C_i = sum_j V_j W_ij + V_i W(0), the particle concentration of Lind et al. (2012):
    1 on a uniform lattice (to the kernel's quadrature error), larger where
    particles crowd.  ``volume`` over owned + halo particles."""
    w0 = kernel.value(np.zeros(1), g.h, g.dim)[0]
    return g.sum_over_j(volume[g.j] * kernel.value(g.r, g.h, g.dim)) + volume[:g.n_owned] * w0


def concentration_gradient(g: PairGeometry, volume: np.ndarray) -> np.ndarray:
    """(grad C)_i = sum_j V_j grad_i W_ij (Lind et al. 2012): the gradient of the
    concentration in its plain SPH form (zero on a perfect lattice by symmetry)."""
    return g.sum_over_j(volume[g.j][:, None] * g.grad_w)


def fickian_displacement(g: PairGeometry, volume: np.ndarray, coefficient: float) -> np.ndarray:
    """delta r_i = -D (grad C)_i with D = A h^2: Fick's law for the particle concentration,
    Lind, Xu, Stansby & Rogers (2012), J. Comput. Phys. 231:1499-1523.

    Particles move down the concentration gradient, from crowded to sparse regions.
    A = ``coefficient`` (the case's ``shifting.fickian_coefficient``) is dimensionless;
    the displacement does not scale with the time step (Skillen et al. 2013, CMAME
    265:163, use D = A h |v| dt instead; not implemented).  For one particle displaced
    by e from a uniform lattice, (grad C)_i = -V W''(0) e, so the shift restores
    A h^2 V |W''(0)| e: 0.56 A e in 2D at h = dx with the Morris quintic.  grad W
    vanishes as r -> 0, so close pairs, and a particle near a wall and its mirror
    ghost, are hardly pushed apart (Xu's 1/r^2 weight is a barrier): measured, the
    lid-driven cavity loses particles through its walls with this shift (README).
    """
    return -coefficient * g.h * g.h * concentration_gradient(g, volume)


@dataclass(frozen=True)
class ShiftRule:
    """Which shift follows the projection step, and its coefficient.

    kind "xu": Xu et al. (2009), eqs. (15)-(16), coefficient C (alpha = v_max dt);
    kind "fickian": Lind et al. (2012), coefficient A (D = A h^2).  ``limit``: the
    largest displacement of one particle in one step (a length; None: no limit), see
    ``limited``.  ``bounded``: the Taylor-corrected velocity is kept within the range of
    its neighbourhood's (``neighbour_range``, ``bounded``).
    """

    kind: str
    coefficient: float
    limit: float | None = None
    bounded: bool = False

    def __post_init__(self):
        if self.kind not in KINDS:
            raise ValueError(f"unknown shifting kind {self.kind!r} (one of {', '.join(KINDS)})")


def as_rule(rule: ShiftRule | float) -> ShiftRule:
    """``rule`` as a ``ShiftRule`` (a bare float: Xu's C)."""
    return rule if isinstance(rule, ShiftRule) else ShiftRule(XU, float(rule))


def displacement(rule: ShiftRule | float, g: PairGeometry, volume: np.ndarray,
                 max_speed: float, dt: float) -> np.ndarray:
    """The shift delta x_i of every owned particle by ``rule`` (a bare float: Xu's C)."""
    rule = as_rule(rule)
    if rule.kind == FICKIAN:
        return fickian_displacement(g, volume, rule.coefficient)
    return xu_displacement(g, rule.coefficient, max_speed, dt)


def limited(delta: np.ndarray, limit: float | None) -> np.ndarray:
    """The shift ``delta`` (n, dim) with every displacement longer than ``limit``
    shortened to it, its direction kept (None: as it is).  Not in the paper: Xu's
    1/r^2 weight (16) gives both particles of a close pair a kick that grows without
    bound as they meet; in the lid-driven cavity a pair 0.34 dx apart got 0.6 dx, then
    5 dx, and a particle left the box through a wall (README, walls).  Displacements
    within the limit keep their bits."""
    if limit is None or len(delta) == 0:
        return delta
    length = np.sqrt(np.einsum("ij,ij->i", delta, delta))
    over = length > limit
    if not over.any():
        return delta
    delta = delta.copy()
    delta[over] *= (limit / length[over])[:, None]
    return delta


def neighbour_range(pairs, x: np.ndarray, h: float,
                    f: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(low, high), each (n_owned, dim): the least and the greatest of each component of
    the vectors ``f`` (owned + halo, (n_total, dim): velocities) over each owned particle
    and its neighbours inside the support 3h, from the search ``pairs`` at ``x``
    (compiled, one pass)."""
    if f.ndim != 2 or f.shape[1] != x.shape[1]:
        raise ValueError(f"neighbour_range: vectors of the positions' dimension {x.shape[1]}, "
                         f"got shape {f.shape}")
    return _compiled.neighbour_range(_f64(x), pairs.row_start, pairs.j, support_cutoff(h),
                                     _f64(f))


def bounded(values: np.ndarray, low: np.ndarray, high: np.ndarray) -> np.ndarray:
    """Taylor-corrected ``values`` (n, k) clipped, column by column, to [low, high]: the
    range of the field over the particle and its neighbours (``neighbour_range``).
    Not in the paper: a slope limiter on (17), as finite-volume schemes bound a
    reconstruction (Barth & Jespersen 1989) so that it makes no new extremum.  Where a
    particle is the fastest of its neighbourhood and the SPH gradient is one-sided (the
    toe of a dam-break surge on a no-slip floor: still air ahead, a wall's ghosts
    below) (17) extrapolates it to a speed no neighbour has, every step it is shifted;
    measured, that runaway ends the no-slip dam break (README).  Inside a smooth field
    the correction lies within the range and the values keep their bits."""
    return np.minimum(np.maximum(values, low), high)


def taylor_correct(values: np.ndarray, gradient: np.ndarray, displacement: np.ndarray,
                   column: int | None = None, in_place: bool = False) -> np.ndarray:
    """phi_i' = phi_i + delta x_i . (grad phi)_i, eq. (17).

    ``values`` (n,) with ``gradient`` (n, dim), or (n, k) with the Jacobian (n, k, dim).
    With ``column``, ``gradient`` is a Jacobian (n, K, dim) of which ``values``' own
    columns start there (read in place: no copy of a slice).  ``in_place``: written
    into ``values`` (C-contiguous float64) and returned, else a new array.
    Compiled (``_compiled.taylor_corrected``: numpy's einsum took 2 ms for v at 10^5).
    """
    one = values.ndim == 1
    table = _f64(values)[:, None] if one else _f64(values)
    if in_place and not np.shares_memory(table, values):
        raise ValueError("taylor_correct: in_place needs C-contiguous float64 values")
    if column is None:
        jacobian = _f64(gradient)[:, None, :] if one else _f64(gradient)
        column = 0
    else:
        jacobian = _f64(gradient)
    out = _compiled.taylor_corrected(table, jacobian, _f64(displacement), column,
                                     table if in_place else np.empty(table.shape))
    return out[:, 0] if one else out
