"""Cell-list neighbour search producing pair arrays.

Periodicity is not handled here: periodic neighbours arrive as image particles
in the halo (``decomposition.build_halo``), so the search works on plain
owned + halo positions, the same code on one rank and on many.

The search returns every ordered pair (i, j), i an owned particle, j any owned
or halo particle, j != i, |x_i - x_j| < radius, sorted by i (CSR order).  The
radius may exceed the kernel support by a skin, so that the list stays valid
while particles move within a step (the pair geometry re-measures and masks).

``find_pairs`` is compiled (``_compiled.find_pairs``: a counting-sorted cell
list, j in cell order within a row); ``find_pairs_numpy`` is the vectorised
numpy reference (j ascending within a row).  Both give the same pairs.
"""
from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np

from . import _compiled
from .scratch import Scratch

SCRATCH_J = "pairs.j"


@dataclass
class PairList:
    """Neighbour pairs of the owned particles as CSR rows.

    ``j`` (int32) indexes owned + halo particles; ``row_start`` is the CSR
    pointer over the owned particles (length n_owned + 1); ``i``, the owned
    index of every pair (0 <= i < n_owned), is expanded from it on first use.
    """

    j: np.ndarray
    row_start: np.ndarray
    n_owned: int
    n_total: int
    radius: float

    def __len__(self) -> int:
        return len(self.j)

    @cached_property
    def i(self) -> np.ndarray:
        return row_of_pairs(self.row_start)


def row_of_pairs(row_start: np.ndarray) -> np.ndarray:
    """The row (owned particle) of every pair of CSR rows ``row_start``."""
    return np.repeat(np.arange(len(row_start) - 1, dtype=np.int64), np.diff(row_start))


def _cell_coordinates(x: np.ndarray, origin: np.ndarray, cell: float) -> np.ndarray:
    return np.floor((x - origin) / cell).astype(np.int64)


CELLS_PER_RADIUS = 2
"""Cells per search radius along each axis: cells of side radius/2 and their
5^d neighbours cover 1.7x (3D; 1.4x in 2D) fewer candidate pairs than cells of
side radius and their 3^d neighbours, for the same pairs."""


def _empty(n_owned: int, n_total: int, radius: float) -> PairList:
    return PairList(np.zeros(0, dtype=np.int32), np.zeros(n_owned + 1, dtype=np.int64),
                    n_owned, n_total, radius)


def find_pairs(x: np.ndarray, n_owned: int, radius: float,
               anchor: np.ndarray | None = None, scratch: Scratch | None = None) -> PairList:
    """All pairs (i owned, j in x) with 0 < |x_i - x_j| < radius, or i != j at r = 0.

    ``x`` holds owned positions first (rows < n_owned), then halo positions.
    Compiled; the same pairs as ``find_pairs_numpy``, j in cell order within a row.
    With ``anchor`` (a point, e.g. the box's lower corner) the cells of side
    ``radius / CELLS_PER_RADIUS`` are those of the lattice through it, the cells
    of ``Decomposition.owned_order``: owned j then come in increasing order.
    With ``scratch``, ``j`` is a view of its array "pairs.j" (valid until the next
    search with it; the array grows as needed and is kept).
    """
    x = np.ascontiguousarray(x, dtype=np.float64)
    n_total = len(x)
    if n_owned == 0 or n_total < 2:
        return _empty(n_owned, n_total, radius)
    cell = float(radius) / CELLS_PER_RADIUS
    # column by column: numpy's min over axis 0 of an (n, 2) array is 10x slower
    low = np.array([x[:, k].min() for k in range(x.shape[1])])
    if anchor is None:
        origin = low - 1e-12
    else:
        # a whole number of cells below the lowest particle; one cell more so
        # that round-off in the floor cannot put it below the grid
        origin = anchor + (np.floor((low - anchor) / cell) - 1.0) * cell
    buffer = np.zeros(0, dtype=np.int32) if scratch is None else scratch.held(SCRATCH_J, np.int32)
    row_start, j, buffer = _compiled.find_pairs(x, n_owned, float(radius), CELLS_PER_RADIUS,
                                                np.ascontiguousarray(origin, dtype=np.float64),
                                                buffer)
    if scratch is None:
        j = j.copy()     # its own array, not a view of a larger one
    else:
        scratch.keep(SCRATCH_J, buffer)
    return PairList(j, row_start, n_owned, n_total, radius)


def find_pairs_numpy(x: np.ndarray, n_owned: int, radius: float) -> PairList:
    """All pairs (i owned, j in x) with 0 < |x_i - x_j| < radius, or i != j at r = 0.

    ``x`` holds owned positions first (rows < n_owned), then halo positions.
    Cells of side ``radius / CELLS_PER_RADIUS`` and their (2 CELLS_PER_RADIUS + 1)^d
    neighbours are scanned with numpy repeats: O(N) work, no Python loop over
    particles.
    """
    x = np.asarray(x, dtype=np.float64)
    n_total, dim = x.shape
    if n_owned == 0 or n_total < 2:
        return _empty(n_owned, n_total, radius)
    reach = CELLS_PER_RADIUS
    origin = x.min(axis=0) - 1e-12
    coords = _cell_coordinates(x, origin, radius / reach)
    ncell = coords.max(axis=0) + 1 + 2 * reach    # ``reach`` spare layers on each side
    coords += reach
    strides = np.cumprod(np.concatenate(([1], ncell[:-1])))
    cell_id = coords @ strides
    order = np.argsort(cell_id, kind="stable")
    sorted_cells = cell_id[order]
    n_cells = int(np.prod(ncell))
    cell_count = np.bincount(sorted_cells, minlength=n_cells)
    cell_begin = np.concatenate(([0], np.cumsum(cell_count)[:-1]))
    # candidates j are read in cell order ("slots"), contiguous per cell: a
    # cache-friendly np.take instead of a fancy-index gather through ``order``
    x_sorted = x[order]
    x_owned = x[:n_owned]

    owned = np.arange(n_owned, dtype=np.int64)
    owned_cell = cell_id[:n_owned]
    offsets = np.stack(np.meshgrid(*([np.arange(-reach, reach + 1)] * dim), indexing="ij"),
                       axis=-1).reshape(-1, dim) @ strides
    r2max = radius * radius
    pair_i, pair_j = [], []
    for off in offsets:
        neighbour_cell = owned_cell + off
        counts = cell_count[neighbour_cell]
        total = int(counts.sum())
        if total == 0:
            continue
        slot = np.repeat(cell_begin[neighbour_cell] - np.cumsum(counts) + counts, counts)
        slot += np.arange(total, dtype=np.int64)
        d = np.repeat(x_owned, counts, axis=0) - np.take(x_sorted, slot, axis=0)
        keep = np.einsum("ij,ij->i", d, d) < r2max
        if off == 0:
            # only a particle's own cell holds the particle itself
            slot_of = np.empty(n_total, dtype=np.int64)
            slot_of[order] = np.arange(n_total, dtype=np.int64)
            keep &= np.repeat(slot_of[:n_owned], counts) != slot
        pair_i.append(np.repeat(owned, counts)[keep])
        pair_j.append(order[slot[keep]])
    if pair_i:
        i = np.concatenate(pair_i)
        j = np.concatenate(pair_j)
        # every block is sorted by (i, j) (i ascending, j ascending within a
        # cell): a stable sort of the one key merges the runs cheaply, and the
        # (i, j) order makes rows deterministic and CSR-ready.
        perm = np.argsort(i * n_total + j, kind="stable")
        i, j = i[perm], j[perm]
    else:
        i = j = np.zeros(0, dtype=np.int64)
    row_start = np.zeros(n_owned + 1, dtype=np.int64)
    np.cumsum(np.bincount(i, minlength=n_owned), out=row_start[1:])
    return PairList(j.astype(np.int32), row_start, n_owned, n_total, radius)


def brute_force_pairs(x: np.ndarray, n_owned: int, radius: float) -> tuple[np.ndarray, np.ndarray]:
    """O(N^2) reference for tests: the (i, j) pairs ``find_pairs`` must return."""
    d = x[:n_owned, None, :] - x[None, :, :]
    r2 = np.einsum("ijk,ijk->ij", d, d)
    mask = r2 < radius * radius
    mask[np.arange(n_owned), np.arange(n_owned)] = False
    i, j = np.nonzero(mask)
    return i.astype(np.int64), j.astype(np.int64)
