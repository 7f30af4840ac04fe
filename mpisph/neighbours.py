"""Cell-list neighbour search producing pair arrays.

Periodicity is not handled here: periodic neighbours arrive as image particles
in the halo (``decomposition.build_halo``), so the search works on plain
owned + halo positions, the same code on one rank and on many.

The search returns every ordered pair (i, j), i an owned particle, j any owned
or halo particle, j != i, |x_i - x_j| < radius, sorted by i (CSR order).  The
radius may exceed the kernel support by a skin, so that the list stays valid
while particles move within a step (``PairGeometry`` re-measures and masks).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class PairList:
    """Neighbour pairs of the owned particles, sorted by ``i``.

    ``i`` indexes owned particles (0 <= i < n_owned), ``j`` owned + halo
    particles; ``row_start`` is the CSR pointer over ``i`` (length n_owned + 1).
    """

    i: np.ndarray
    j: np.ndarray
    row_start: np.ndarray
    n_owned: int
    n_total: int
    radius: float

    def __len__(self) -> int:
        return len(self.i)


def _cell_coordinates(x: np.ndarray, origin: np.ndarray, cell: float) -> np.ndarray:
    return np.floor((x - origin) / cell).astype(np.int64)


def find_pairs(x: np.ndarray, n_owned: int, radius: float) -> PairList:
    """All pairs (i owned, j in x) with 0 < |x_i - x_j| < radius, or i != j at r = 0.

    ``x`` holds owned positions first (rows < n_owned), then halo positions.
    Cells of side ``radius`` and their 3^d neighbours are scanned with numpy
    repeats: O(N) work, no Python loop over particles.
    """
    x = np.asarray(x, dtype=np.float64)
    n_total, dim = x.shape
    if n_owned == 0 or n_total < 2:
        empty = np.zeros(0, dtype=np.int64)
        return PairList(empty, empty, np.zeros(n_owned + 1, dtype=np.int64),
                        n_owned, n_total, radius)
    origin = x.min(axis=0) - 1e-12
    coords = _cell_coordinates(x, origin, radius)
    ncell = coords.max(axis=0) + 3            # one spare layer on each side
    coords += 1
    strides = np.cumprod(np.concatenate(([1], ncell[:-1])))
    cell_id = coords @ strides
    order = np.argsort(cell_id, kind="stable")
    sorted_cells = cell_id[order]
    n_cells = int(np.prod(ncell))
    cell_count = np.bincount(sorted_cells, minlength=n_cells)
    cell_begin = np.concatenate(([0], np.cumsum(cell_count)[:-1]))

    owned = np.arange(n_owned, dtype=np.int64)
    owned_cell = cell_id[:n_owned]
    offsets = np.stack(np.meshgrid(*([np.array([-1, 0, 1])] * dim), indexing="ij"),
                       axis=-1).reshape(-1, dim) @ strides
    r2max = radius * radius
    pair_i, pair_j = [], []
    for off in offsets:
        neighbour_cell = owned_cell + off
        counts = cell_count[neighbour_cell]
        total = int(counts.sum())
        if total == 0:
            continue
        ii = np.repeat(owned, counts)
        first = np.repeat(cell_begin[neighbour_cell] - np.cumsum(counts) + counts, counts)
        jj = order[first + np.arange(total, dtype=np.int64)]
        d = x[ii] - x[jj]
        keep = (np.einsum("ij,ij->i", d, d) < r2max) & (ii != jj)
        pair_i.append(ii[keep])
        pair_j.append(jj[keep])
    if pair_i:
        i = np.concatenate(pair_i)
        j = np.concatenate(pair_j)
        # each block is sorted by i: a stable merge of 3^d runs is cheap,
        # and sorting by (i, j) gives deterministic, CSR-ready rows.
        perm = np.lexsort((j, i))
        i, j = i[perm], j[perm]
    else:
        i = j = np.zeros(0, dtype=np.int64)
    row_start = np.zeros(n_owned + 1, dtype=np.int64)
    np.cumsum(np.bincount(i, minlength=n_owned), out=row_start[1:])
    return PairList(i, j, row_start, n_owned, n_total, radius)


def brute_force_pairs(x: np.ndarray, n_owned: int, radius: float) -> tuple[np.ndarray, np.ndarray]:
    """O(N^2) reference for tests: the (i, j) pairs ``find_pairs`` must return."""
    d = x[:n_owned, None, :] - x[None, :, :]
    r2 = np.einsum("ijk,ijk->ij", d, d)
    mask = r2 < radius * radius
    mask[np.arange(n_owned), np.arange(n_owned)] = False
    i, j = np.nonzero(mask)
    return i.astype(np.int64), j.astype(np.int64)
