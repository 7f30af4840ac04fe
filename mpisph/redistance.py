"""Redistancing the level set: phi made a signed distance to the interface again (not in
the paper; with surface tension, surface_tension.py).

phi moves with its particle (interface.py), so the flow stretches and squeezes it: in
a rising bubble |grad phi| ranges from 0.06 to 1.5 near the interface by t = 3 (Hysing
test case 1, 40 particles across the box), and the curvature from it, a second
derivative, grows noisy (from 0 to twice its mean between neighbouring interface
particles).  The interface itself is exact: it is where the particles' phases meet.
So, at the start of a step:

1. interface points: on every pair (i, j) closer than ``POINT_PAIR_RANGE`` h with
   phi_i < 0 <= phi_j (each such pair once over all ranks: i is owned, and the pair's
   other listing has phi of the other sign), the point where phi, linear along the
   pair, vanishes: x_b = x_i + phi_i / (phi_i - phi_j) (x_j - x_i).  Near its zero phi
   is smooth even when stretched, so the points lie on the interface to O(dx^2);
2. the points of every rank gathered on every rank (with their periodic images near a
   periodic face): the only collective part;
3. phi_i = -+ the distance from x_i to the curve through the points (the nearest of the
   segments from the nearest point to the next two, ``_compiled.interface_distance``),
   the sign the particle's own (its phase: the interface correction's sign rule is
   kept), for the particles within ``band``; the others keep their phi, at least
   ``band`` in size.

The points are the same set on any number of ranks, so phi is too (to the order of
equal distances).  Pure numpy but for ``redistanced`` (collective, communicator first).
"""
from __future__ import annotations

import numpy as np

from . import _compiled
from .neighbours import PairList

FAR_FIELD_BAND = 8.0
"""``far_field_redistanced`` makes phi a distance within this many h of the interface:
the curvature at a particle near the interface reads phi over two kernel supports (6 h);
beyond, phi keeps its sign and a size of at least the band."""

POINT_PAIR_RANGE = 1.5
"""Interface points come from the pairs closer than this many h: the crossing of phi
interpolated linearly along a pair, accurate for short pairs; about three points a
particle spacing along the interface at h = dx."""


def interface_points(pairs: PairList, x: np.ndarray, phi: np.ndarray,
                     h: float) -> np.ndarray:
    """The points where phi, linear along a pair, changes sign: one per pair (i owned,
    j) within POINT_PAIR_RANGE h with phi_i < 0 <= phi_j; ``x``, ``phi`` over owned +
    halo.  (m, dim)."""
    i, j = pairs.i, pairs.j
    crossing = (phi[i] < 0.0) & (phi[j] >= 0.0)
    i, j = i[crossing], j[crossing]
    d = x[j] - x[i]
    near = np.einsum("pk,pk->p", d, d) < (POINT_PAIR_RANGE * h) ** 2
    i, j, d = i[near], j[near], d[near]
    t = phi[i] / (phi[i] - phi[j])
    return x[i] + t[:, None] * d


def with_periodic_images(points: np.ndarray, box, band: float) -> np.ndarray:
    """``points`` and, for each periodic axis, the images of those within ``band`` of
    its faces (shifted by the box's length: a particle near the other face finds them),
    corners included."""
    out = points
    for axis in range(box.dim):
        if not box.periodic[axis]:
            continue
        length = box.length[axis]
        low = out[out[:, axis] < box.lower[axis] + band].copy()
        high = out[out[:, axis] >= box.upper[axis] - band].copy()
        low[:, axis] += length
        high[:, axis] -= length
        out = np.concatenate((out, low, high))
    return out


def signed_distance(x: np.ndarray, phi: np.ndarray, points: np.ndarray,
                    band: float) -> np.ndarray:
    """The redistanced level set of the owned particles at ``x`` (phi their current
    level set, for the sign and outside the band): -+ the distance to the curve through
    ``points`` within ``band``, elsewhere phi with its size raised to ``band``."""
    x = np.ascontiguousarray(x, dtype=np.float64)
    if len(x) == 0:
        return np.zeros(0)
    points = np.ascontiguousarray(points, dtype=np.float64).reshape(-1, x.shape[1])
    origin = np.min(np.concatenate((x, points)), axis=0) - band
    distance = _compiled.interface_distance(x, points, float(band),
                                            np.ascontiguousarray(origin, dtype=np.float64))
    sign = np.where(phi < 0.0, -1.0, 1.0)
    inside = np.isfinite(distance)
    # a particle of phase 0 stays below 0: never -0.0 (no point lies on it, as phi < 0)
    size = np.where(inside, np.maximum(distance, 1e-300), np.maximum(np.abs(phi), band))
    return sign * size


def redistanced(comm, pairs: PairList, x: np.ndarray, phi: np.ndarray, n_owned: int,
                h: float, box, band: float) -> np.ndarray:
    """Collective: the owned particles' level set made a signed distance within
    ``band`` (module docstring); ``pairs`` of the owned particles at ``x``, ``x`` and
    ``phi`` over owned + halo."""
    local = interface_points(pairs, x, phi, h)
    points = np.concatenate(comm.allgather(local)) if comm.size > 1 else local
    points = with_periodic_images(points, box, band)
    return signed_distance(x[:n_owned], phi[:n_owned], points, band)


def far_field_redistanced(comm, pairs: PairList, x: np.ndarray, phi: np.ndarray,
                          n_owned: int, h: float, box, keep: float) -> np.ndarray:
    """Collective: the owned particles' level set with its own (material) values kept
    within ``keep`` h of the interface and made a signed distance beyond, to
    FAR_FIELD_BAND h (``redistanced``), for the surface tension's curvature
    (``[surface_tension] redistance_every``).  The flow winds a material level set up:
    inside a rising bubble the circulation carries the interface's small values to the
    centre (Hysing's test case 1 in 3D at 5 spacings a radius: phi between -0.03 and 0
    across the whole bubble by t = 1.5, where a distance reaches -0.2), and the
    curvature from it slows the bubble.  Near the interface phi stays as it is, so the
    interface, where the phases meet, does not move and the curvature is not taken from
    the distance's kinks (the crossings' polyline: README, surface tension).  ``pairs``
    of the owned particles at ``x``, ``x`` and ``phi`` over owned + halo."""
    distance = redistanced(comm, pairs, x, phi, n_owned, h, box, FAR_FIELD_BAND * h)
    return np.where(np.abs(distance) < keep * h, phi[:n_owned], distance)
