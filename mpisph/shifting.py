"""Particle shifting of Xu, Stansby & Laurence (2009): paper eqs. (15)-(17).

After the projection step the particles are moved by a small artificial
displacement that evens out their distribution, and every hydrodynamic field
is carried to the new position by a first-order Taylor step.
"""
from __future__ import annotations

import numpy as np

from ._compiled import xu_shift_sum
from .operators import CompactGeometry, PairGeometry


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
        return coefficient * max_speed * dt * xu_shift_sum(g.x, g.row_start, g.j)
    rbar = mean_neighbour_distance(g)
    with np.errstate(divide="ignore", invalid="ignore"):
        weight = np.where(g.r > 0.0, rbar[g.i] ** 2 / g.r ** 3, 0.0)   # (rbar^2/r^2) / r
    x_sum = g.sum_over_j(weight[:, None] * g.dx)
    return coefficient * max_speed * dt * x_sum


def taylor_correct(values: np.ndarray, gradient: np.ndarray, displacement: np.ndarray) -> np.ndarray:
    """phi_i' = phi_i + delta x_i . (grad phi)_i, eq. (17).

    ``values`` (n,) with ``gradient`` (n, dim), or (n, k) with the Jacobian (n, k, dim).
    """
    if values.ndim == 1:
        return values + np.einsum("ij,ij->i", gradient, displacement)
    return values + np.einsum("ikj,ij->ik", gradient, displacement)
