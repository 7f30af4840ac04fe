"""Domain decomposition: recursive coordinate bisection, migration and halos.

Design
------
* ``Decomposition.partition`` splits the ``Box`` among ``comm.size`` ranks by
  recursive coordinate bisection (RCB) weighted by particle count.  A node that
  holds ``n`` ranks gives ``n1 = n // 2`` of them to the part below a cut along
  the longest axis of its sub-box, so any rank count works.  Cut positions are
  found collectively by bisection on the coordinate with allreduced counts,
  all nodes of one tree level at once: the number of allreduces is
  O(levels x iterations), independent of the number of ranks.  A cut is then
  moved to the middle of the gap between the particles on either side, so that
  cuts through a lattice fall between lattice planes.
* Every decision (cut, error) is made from allreduced integers and min/max
  values, which are identical on all ranks: the tree is the same everywhere
  and an impossible decomposition raises ``DecompositionError`` on every rank.
* ``owner_of`` walks the tree one level at a time with numpy.  On non-periodic
  axes the outermost sub-boxes extend to infinity, so a particle slightly
  outside the box (a wall particle) still has an owner and a halo.
* ``migrate`` packs every field of a ``ParticleSet`` into one byte record per
  particle and sends them with a single ``Alltoallv``; the result is sorted by
  ``id``, or, with ``order_cell`` set, by strip of cells of that size (z, y),
  then by x (the neighbour search's cell order) and ``id`` (the simulation
  reorders every ``REORDER_EVERY`` steps and keeps the order in between):
  either way the order follows from the particles held, not from timing.  The cell order
  keeps neighbours close in memory however the flow mixes the particles, and
  makes a neighbour search on the same cells return each row's owned
  neighbours in increasing order, which the PPE rows need (ppe.py).
* ``within_drift`` says whether every owned particle is still within ``drift`` of
  its rank's sub-box; the halo is ``drift`` wider than the pair search, so a step
  may then skip the migration (the simulation does on steps that reuse the AMG
  set-up, which needs each rank's rows to stay).
* ``build_halo`` returns a ``Halo``: the pattern (which owned particle goes to
  which rank, with which periodic shift or wall mirror), built once per step
  and reused to refresh any field (``exchange``), the positions
  (``exchange_positions``) or velocities (``exchange_velocity``: the wall rule
  for ghosts, see ``walls.py``).
"""
from __future__ import annotations

from typing import Iterable

import numpy as np

from ._deps import mpi
from .domain import Box
from .errors import DecompositionError
from .particles import ParticleSet
from .walls import images as wall_images

# bisection steps per tree level at most; the interval halves every step
_MAX_BISECTIONS = 100
# relative slack on min_width so that a cut exactly min_width away passes
_WIDTH_SLACK = 1e-9


def global_rows(comm, n_owned: int) -> np.ndarray:
    """Global row numbers of the owned particles: rank offset + 0..n_owned-1.

    Collective.  Rows are contiguous per rank and number 0..N-1 over all ranks
    in rank order; send them through ``Halo.exchange`` so that halo copies carry
    their owner's row.
    """
    offset = comm.exscan(int(n_owned))
    offset = 0 if offset is None or comm.rank == 0 else int(offset)
    return offset + np.arange(int(n_owned), dtype=np.int64)


def _displacements(counts: np.ndarray) -> np.ndarray:
    return np.concatenate(([0], np.cumsum(counts)[:-1])).astype(np.int64)


def _between(arrived: dict[str, np.ndarray], fields: dict[str, np.ndarray],
             staying: np.ndarray, below: int) -> dict[str, np.ndarray]:
    """Each field as the arrivals' first ``below`` rows, the rows ``staying`` (indices,
    ascending) of the held ones, then the other arrivals: ``np.concatenate`` of the
    three, written once into the result instead of through a masked copy (2 ranks,
    1.25e5 a rank, every field of a step's migration: 5.8 -> 2.5 ms)."""
    out = {}
    n_stay = len(staying)
    for k, held in fields.items():
        came = arrived[k]
        result = np.empty((len(came) + n_stay,) + held.shape[1:], dtype=held.dtype)
        result[:below] = came[:below]
        np.take(held, staying, axis=0, out=result[below:below + n_stay])
        result[below + n_stay:] = came[below:]
        out[k] = result
    return out


def _alltoallv_rows(comm, arrays: list[np.ndarray], send_counts: np.ndarray,
                    recv_counts: np.ndarray) -> list[np.ndarray]:
    """Send the rows of each array (already grouped by destination rank).

    Collective.  All arrays go in one ``Alltoallv`` as byte records, so any
    dtype and trailing shape travels; every rank must pass arrays of the same
    dtypes and trailing shapes in the same order.  Received rows are in
    source-rank order.
    """
    if comm.size == 1:   # every row to this rank: a copy, without packing or MPI
        return [np.array(a, copy=True) for a in arrays]
    MPI = mpi()
    n_send = int(np.sum(send_counts))
    n_recv = int(np.sum(recv_counts))
    widths = []
    for a in arrays:
        if a.dtype.hasobject:
            raise TypeError(f"cannot send arrays of dtype {a.dtype} between ranks")
        widths.append(a.dtype.itemsize * int(np.prod(a.shape[1:], dtype=np.int64)))
    send_counts = np.asarray(send_counts, dtype=np.int64)
    recv_counts = np.asarray(recv_counts, dtype=np.int64)
    if len(arrays) == 1 and widths[0]:
        # one array (the per-step refreshes of x, v, p): sent as it is, received
        # into the result, without packing into records and out again
        a = np.ascontiguousarray(arrays[0])
        w = widths[0]
        recv = np.empty((n_recv,) + a.shape[1:], dtype=a.dtype)
        comm.Alltoallv([a, (send_counts * w, _displacements(send_counts) * w), MPI.BYTE],
                       [recv, (recv_counts * w, _displacements(recv_counts) * w), MPI.BYTE])
        return [recv]
    record = max(sum(widths), 1)
    send = np.zeros((n_send, record), dtype=np.uint8)
    offset = 0
    for a, w in zip(arrays, widths):
        if w:
            flat = np.ascontiguousarray(a).reshape(n_send, w // a.dtype.itemsize)
            send[:, offset:offset + w] = flat.view(np.uint8)
        offset += w
    recv = np.empty((n_recv, record), dtype=np.uint8)
    comm.Alltoallv([send, (send_counts * record, _displacements(send_counts) * record), MPI.BYTE],
                   [recv, (recv_counts * record, _displacements(recv_counts) * record), MPI.BYTE])
    out = []
    offset = 0
    for a, w in zip(arrays, widths):
        rows = np.ascontiguousarray(recv[:, offset:offset + w])
        out.append(rows.view(a.dtype).reshape((n_recv,) + a.shape[1:]) if w
                   else np.empty((n_recv,) + a.shape[1:], dtype=a.dtype))
        offset += w
    return out


def _ranks_meeting(y: np.ndarray, lower: np.ndarray, upper: np.ndarray) -> np.ndarray:
    """The ranks (ascending) whose box [lower_r, upper_r] (closed, (ranks, dim)) meets the
    bounding box of the positions ``y`` (n, dim): no other rank's box holds any of them.
    NaN coordinates are left out of the bounding box (no box holds them either)."""
    if len(y) == 0:
        return np.zeros(0, dtype=np.int64)
    low = np.array([np.fmin.reduce(y[:, a]) for a in range(y.shape[1])])
    high = np.array([np.fmax.reduce(y[:, a]) for a in range(y.shape[1])])
    meets = np.all((lower <= high) & (upper >= low), axis=1)
    return np.flatnonzero(meets)


def _alltoall_counts(comm, send_counts: np.ndarray) -> np.ndarray:
    send_counts = np.ascontiguousarray(send_counts, dtype=np.int64)
    recv_counts = np.empty_like(send_counts)
    comm.Alltoall(send_counts, recv_counts)
    return recv_counts


class Halo:
    """Which owned particles each rank sends as halo copies, and with which shift.

    ``send_index`` are owned indices grouped by destination rank (``send_counts``,
    ``send_displs``); ``send_shift`` is the periodic shift (a multiple of the box
    length on periodic axes) added to each sent copy's position.  ``n`` halo
    particles are received, in source-rank order (``recv_counts``,
    ``recv_displs``); ``source`` is the owning rank of each.
    """

    def __init__(self, comm, send_index: np.ndarray, send_shift: np.ndarray,
                 send_counts: np.ndarray, send_sign: np.ndarray | None = None,
                 velocity_sign: np.ndarray | None = None,
                 velocity_offset: np.ndarray | None = None):
        self.comm = comm
        self.send_index = np.ascontiguousarray(send_index, dtype=np.int64)
        self.send_shift = np.ascontiguousarray(send_shift, dtype=np.float64)
        # wall ghosts (walls.py): a copy's position is x * send_sign + send_shift and
        # its velocity v * velocity_sign + velocity_offset; all ones/zeros without walls
        ones = np.ones_like(self.send_shift)
        self.send_sign = ones if send_sign is None else np.ascontiguousarray(send_sign, dtype=np.float64)
        self.velocity_sign = (ones if velocity_sign is None
                              else np.ascontiguousarray(velocity_sign, dtype=np.float64))
        self.velocity_offset = (np.zeros_like(self.send_shift) if velocity_offset is None
                                else np.ascontiguousarray(velocity_offset, dtype=np.float64))
        self.mirrored = bool(np.any(self.send_sign != 1.0))
        # the same on every rank (the images are the case's): collective branches test it
        self.has_wall_images = send_sign is not None
        self.send_counts = np.asarray(send_counts, dtype=np.int64)
        self.send_displs = _displacements(self.send_counts)
        self.recv_counts = _alltoall_counts(comm, self.send_counts)
        self.recv_displs = _displacements(self.recv_counts)
        self.n = int(self.recv_counts.sum())
        self.source = np.repeat(np.arange(comm.size), self.recv_counts)

    def _send(self, rows: list[np.ndarray]) -> list[np.ndarray]:
        return _alltoallv_rows(self.comm, rows, self.send_counts, self.recv_counts)

    def exchange(self, array: np.ndarray) -> np.ndarray:
        """Halo values ``(n, ...)`` of a per-owned-particle array (collective)."""
        return self._send([np.asarray(array)[self.send_index]])[0]

    def exchange_positions(self, x_owned: np.ndarray) -> np.ndarray:
        """Halo positions ``(n, dim)``: owned positions plus each copy's periodic shift.

        Collective.  Reuses the pattern, so it refreshes halo positions after
        the owned particles have moved.
        """
        x = np.asarray(x_owned, dtype=np.float64)
        if self.mirrored:
            return self._send([x[self.send_index] * self.send_sign + self.send_shift])[0]
        return self._send([x[self.send_index] + self.send_shift])[0]

    def exchange_velocity(self, v_owned: np.ndarray, reflected: bool = False) -> np.ndarray:
        """Halo velocities ``(n, dim)``: wall ghosts get the no-slip/free-slip rule, or
        with ``reflected`` their partner's velocity reflected (normal component
        reversed, tangential kept) whatever the wall's kind, what div v* (12) and the
        Taylor correction (17) see with walls.no_slip_in = "viscous".

        Collective.  Periodic and inter-rank copies are plain copies; a ghost's
        velocity is ``v * velocity_sign + velocity_offset`` (walls.py), reflected
        ``v * send_sign`` (the position's sign: -1 on each axis mirrored across).
        """
        v = np.asarray(v_owned, dtype=np.float64)
        if not self.mirrored:
            return self._send([v[self.send_index]])[0]
        if reflected:
            return self._send([v[self.send_index] * self.send_sign])[0]
        return self._send([v[self.send_index] * self.velocity_sign + self.velocity_offset])[0]

    def velocity_rule(self) -> tuple[np.ndarray, np.ndarray]:
        """(sign, offset), each ``(n, dim)``: a halo copy's velocity is its owner's times
        sign plus offset (``exchange_velocity``), the affine map an implicit viscous
        step writes into its matrix.  Collective when there are wall ghosts (the same
        on every rank), else ones and zeros without a message."""
        dim = self.send_shift.shape[1]
        if not self.has_wall_images:
            return np.ones((self.n, dim)), np.zeros((self.n, dim))
        sign, offset = self._send([self.velocity_sign, self.velocity_offset])
        return sign.reshape(self.n, dim), offset.reshape(self.n, dim)

    def exchange_pressure_offset(self, x_owned: np.ndarray, rho_owned: np.ndarray,
                                 force: np.ndarray) -> np.ndarray:
        """Per halo copy, rho F . (x_ghost - x) summed over the axes it is mirrored across:
        the hydrostatic jump from a fluid particle to its wall ghost (walls.py), zero for
        inter-rank and periodic copies.  Collective (every rank calls it, as for
        ``exchange``); no message when there are no wall ghosts or no force.
        """
        force = np.asarray(force, dtype=np.float64)
        if not self.has_wall_images or not np.any(force):
            return np.zeros(self.n)
        x = np.asarray(x_owned, dtype=np.float64)[self.send_index]
        mirrored_axes = self.send_sign == -1.0
        jump = np.where(mirrored_axes, x * self.send_sign + self.send_shift - x, 0.0)
        offset = np.asarray(rho_owned, dtype=np.float64)[self.send_index] * (jump @ force)
        return self._send([offset])[0]

    def exchange_fields(self, particles: ParticleSet,
                        names: Iterable[str]) -> dict[str, np.ndarray]:
        """Halo values of several fields in one message (collective).

        Field ``"x"``, if named, is sent like ``exchange`` (without shift); use
        ``exchange_positions`` for positions.
        """
        names = list(names)
        rows = [particles[name][self.send_index] for name in names]
        return dict(zip(names, self._send(rows)))


class Decomposition:
    """Recursive coordinate bisection of ``box`` among the ranks of ``comm``.

    ``halo_width`` is the distance within which other ranks' particles (and
    periodic images) are copied into the halo; ``imbalance`` is the tolerated
    max/mean - 1 of the owned counts before ``needs_rebalance`` says so;
    ``min_width`` (the lattice spacing) is the narrowest sub-box a cut may make;
    ``drift`` (part of ``halo_width``) is how far an owned particle may stray outside
    its rank's sub-box between two migrations (``within_drift``): its neighbours are
    still in the halo.  Call ``partition`` (collective) before anything else.
    """

    def __init__(self, comm, box: Box, halo_width: float, imbalance: float = 0.1,
                 min_width: float = 0.0, walls=None, drift: float = 0.0):
        self.comm = comm
        self.drift = float(drift)
        self.box = box
        self.walls = walls    # a walls.Walls: ghost images across wall faces (None: none)
        self._images = wall_images(box, walls)
        self.halo_width = float(halo_width)
        self.imbalance = float(imbalance)
        self.min_width = float(min_width)
        self.rebalance_count = 0
        self.order_cell: float | None = None   # see migrate; None: owned order by id
        if self.halo_width < 0:
            raise DecompositionError(f"halo width {self.halo_width} is negative")
        if not 0.0 <= self.drift <= self.halo_width:
            raise DecompositionError(f"drift {self.drift} is not between 0 and the halo width "
                                     f"{self.halo_width}")
        for a in range(box.dim):
            if box.periodic[a] and box.length[a] < 2.0 * self.halo_width:
                raise DecompositionError(
                    f"box length {box.length[a]:.6g} along periodic axis {a} is less than "
                    f"twice the halo width {self.halo_width:.6g}")
        self._tree = None
        self.lowers = self.uppers = None
        self.counts = None

    # ------------------------------------------------------------------ tree
    @property
    def lower(self) -> np.ndarray:
        """Lower corner of this rank's sub-box (clipped to the box)."""
        self._require_tree()
        return self.lowers[self.comm.rank]

    @property
    def upper(self) -> np.ndarray:
        """Upper corner of this rank's sub-box (clipped to the box)."""
        self._require_tree()
        return self.uppers[self.comm.rank]

    def _require_tree(self) -> None:
        if self._tree is None:
            raise RuntimeError("Decomposition.partition() must be called first")

    def _fail(self, reason: str) -> None:
        raise DecompositionError(f"cannot use {self.comm.size} ranks: {reason}")

    def partition(self, x_owned: np.ndarray) -> None:
        """Build the RCB tree from the current owned positions (collective).

        Raises ``DecompositionError`` on every rank if a cut would make a
        sub-box narrower than ``min_width`` or a rank would own no particle.
        """
        MPI = mpi()
        comm, box, size = self.comm, self.box, self.comm.size
        dim = box.dim
        x = box.wrap(np.asarray(x_owned, dtype=np.float64).reshape(-1, dim))
        n_nodes = 2 * size - 1
        lower = np.empty((n_nodes, dim))
        upper = np.empty((n_nodes, dim))
        open_low = np.zeros((n_nodes, dim), dtype=bool)
        open_high = np.zeros((n_nodes, dim), dtype=bool)
        first_rank = np.zeros(n_nodes, dtype=np.int64)
        n_ranks = np.zeros(n_nodes, dtype=np.int64)
        axis = np.zeros(n_nodes, dtype=np.int64)
        cut = np.full(n_nodes, np.nan)
        child = np.full((n_nodes, 2), -1, dtype=np.int64)
        lower[0], upper[0] = box.lower, box.upper
        open_low[0] = open_high[0] = ~np.array(box.periodic, dtype=bool)
        n_ranks[0] = size
        used = 1
        node_of = np.zeros(len(x), dtype=np.int64)
        level = np.array([0] if size > 1 else [], dtype=np.int64)
        depth = 0
        while len(level):
            depth += 1
            n_level = len(level)
            lookup = np.full(n_nodes, -1, dtype=np.int64)
            lookup[level] = np.arange(n_level)
            in_level = np.flatnonzero(lookup[node_of] >= 0)
            k_of = lookup[node_of[in_level]]
            ax = np.argmax(upper[level] - lower[level], axis=1)
            xa = x[in_level, ax[k_of]]
            nr = n_ranks[level]
            n1 = nr // 2

            total = self._sum(np.bincount(k_of, minlength=n_level))
            short = np.flatnonzero(total < nr)
            if len(short):
                k = short[0]
                self._fail(f"a sub-box shared by {nr[k]} ranks holds only {total[k]} particles")
            lo, hi = self._min_max(k_of, xa, n_level, MPI)
            hi = np.nextafter(hi, np.inf)       # count(x < hi) is the whole node
            target = (2 * total * n1 + nr) // (2 * nr)   # round(total * n1 / nr)
            count_lo = np.zeros(n_level, dtype=np.int64)
            count_hi = total.copy()
            for _ in range(_MAX_BISECTIONS):
                tol = 4.0 * np.spacing(np.maximum(np.abs(lo), np.abs(hi)))
                todo = (count_lo != target) & (count_hi != target) & (hi - lo > tol)
                if not todo.any():
                    break
                mid = 0.5 * (lo + hi)
                below = self._sum(np.bincount(k_of[xa < mid[k_of]], minlength=n_level))
                go_up = todo & (below < target)
                go_down = todo & (below >= target)
                lo = np.where(go_up, mid, lo)
                count_lo = np.where(go_up, below, count_lo)
                hi = np.where(go_down, mid, hi)
                count_hi = np.where(go_down, below, count_hi)
            take_hi = (count_hi - target) <= (target - count_lo)
            c = np.where(take_hi, hi, lo)
            n_left = np.where(take_hi, count_hi, count_lo)
            c = self._centre_in_gap(k_of, xa, c, n_level, MPI)

            node_lo = lower[level, ax]
            node_hi = upper[level, ax]
            limit = self.min_width * (1.0 - _WIDTH_SLACK)
            width = np.minimum(c - node_lo, node_hi - c)
            narrow = np.flatnonzero(width < limit)
            if len(narrow):
                k = narrow[0]
                self._fail(f"cutting a sub-box of {nr[k]} ranks along axis {ax[k]} leaves a part "
                           f"{width[k]:.4g} wide, narrower than min_width {self.min_width:.4g}")
            empty = np.flatnonzero((n_left < n1) | (total - n_left < nr - n1))
            if len(empty):
                k = empty[0]
                self._fail(f"{total[k]} particles of a sub-box shared by {nr[k]} ranks cannot "
                           f"be split along axis {ax[k]} so that every rank owns one")

            left = used + 2 * np.arange(n_level)
            right = left + 1
            used += 2 * n_level
            axis[level], cut[level] = ax, c
            child[level, 0], child[level, 1] = left, right
            for kids in (left, right):
                lower[kids], upper[kids] = lower[level], upper[level]
                open_low[kids], open_high[kids] = open_low[level], open_high[level]
            upper[left, ax] = c
            open_high[left, ax] = False
            lower[right, ax] = c
            open_low[right, ax] = False
            first_rank[left], n_ranks[left] = first_rank[level], n1
            first_rank[right], n_ranks[right] = first_rank[level] + n1, nr - n1
            node_of[in_level] = child[level[k_of], (xa >= c[k_of]).astype(np.int64)]
            level = np.concatenate((left, right))
            level = np.sort(level[n_ranks[level] > 1])

        leaf_rank = np.where(child[:used, 0] < 0, first_rank[:used], -1)
        leaves = np.flatnonzero(leaf_rank >= 0)
        order = leaves[np.argsort(leaf_rank[leaves])]
        self._tree = dict(axis=axis[:used], cut=cut[:used], child=child[:used],
                          leaf_rank=leaf_rank, depth=depth)
        self.lowers = lower[order].copy()
        self.uppers = upper[order].copy()
        # ownership regions: outer faces on non-periodic axes reach infinity
        self._region_lower = np.where(open_low[order], -np.inf, self.lowers)
        self._region_upper = np.where(open_high[order], np.inf, self.uppers)
        self.counts = self._sum(np.bincount(leaf_rank[node_of], minlength=size))

    def _sum(self, local: np.ndarray) -> np.ndarray:
        local = np.ascontiguousarray(local, dtype=np.int64)
        out = np.empty_like(local)
        self.comm.Allreduce(local, out, op=mpi().SUM)
        return out

    def _max(self, local: np.ndarray, MPI) -> np.ndarray:
        local = np.ascontiguousarray(local, dtype=np.float64)
        out = np.empty_like(local)
        self.comm.Allreduce(local, out, op=MPI.MAX)
        return out

    def _min_max(self, k_of, xa, n_level, MPI) -> tuple[np.ndarray, np.ndarray]:
        """Smallest and largest coordinate of each node's particles over all ranks."""
        neg_min = np.full(n_level, -np.inf)
        big = np.full(n_level, -np.inf)
        np.maximum.at(neg_min, k_of, -xa)
        np.maximum.at(big, k_of, xa)
        both = self._max(np.concatenate((neg_min, big)), MPI)
        return -both[:n_level], both[n_level:]

    def _centre_in_gap(self, k_of, xa, c, n_level, MPI) -> np.ndarray:
        """Move each cut to the middle of the particle-free gap around it."""
        below = np.full(n_level, -np.inf)
        neg_above = np.full(n_level, -np.inf)
        left = xa < c[k_of]
        np.maximum.at(below, k_of[left], xa[left])
        np.maximum.at(neg_above, k_of[~left], -xa[~left])
        both = self._max(np.concatenate((below, neg_above)), MPI)
        below, above = both[:n_level], -both[n_level:]
        centre = 0.5 * (below + above)
        ok = np.isfinite(centre) & (centre > below) & (centre <= above)
        return np.where(ok, centre, c)

    def owner_of(self, x: np.ndarray) -> np.ndarray:
        """Rank owning each position ``x`` (n, dim), by walking the tree (local)."""
        self._require_tree()
        t = self._tree
        x = np.asarray(x, dtype=np.float64).reshape(-1, self.box.dim)
        if t["leaf_rank"][0] >= 0:   # the root is a leaf: one rank owns everything
            return np.full(len(x), t["leaf_rank"][0], dtype=t["leaf_rank"].dtype)
        # the root's cut for every particle at once, without the gathers of the walk
        # below (2 ranks, 1.25e5 a rank: 2.6 -> 0.5 ms)
        up = x[:, t["axis"][0]] >= t["cut"][0]
        node = t["child"][0, up.astype(np.int64)]
        rows = np.arange(len(x))
        for _ in range(t["depth"] - 1):
            inner = t["leaf_rank"][node] < 0
            if not inner.any():
                break
            idx, nd = rows[inner], node[inner]
            up = x[idx, t["axis"][nd]] >= t["cut"][nd]
            node[idx] = t["child"][nd, up.astype(np.int64)]
        return t["leaf_rank"][node]

    # ------------------------------------------------------------- migration
    def migrate(self, particles: ParticleSet, reorder: bool = True) -> ParticleSet:
        """Send every particle that changed owner, with all its fields, to its owner
        (collective; the others stay).

        Positions are first wrapped into the periodic box.  The returned set
        is sorted by ``id``, or by cell and ``id`` with ``order_cell`` set.  With
        ``order_cell`` set and ``reorder`` false the received order is kept (the
        senders' orders, in rank order: on one rank, the order held), so that the
        rows of the PPE keep their unknowns between reorderings (the AMG set-up
        reuse needs that).
        """
        fields = dict(particles.fields)
        fields["x"] = self.box.wrap(fields["x"])
        dest = self.owner_of(fields["x"])
        leaving = dest != self.comm.rank
        MPI = mpi()
        if not self.comm.allreduce(bool(leaving.any()), op=MPI.LOR):
            # nobody leaves (one rank; most steps of a slow flow): what the exchange
            # would return, the held order, without sending every field to itself
            received = fields
        else:
            # only the leavers travel; the stayers keep their place between what comes
            # from lower and from higher ranks: the order a send of every particle
            # (to itself too) would give, without copying the whole set through
            # MPI (2 ranks, 2.5e5 particles: 46 ms a step when all were sent)
            out = np.flatnonzero(leaving)
            out = out[np.argsort(dest[out], kind="stable")]
            send_counts = np.bincount(dest[out], minlength=self.comm.size).astype(np.int64)
            recv_counts = _alltoall_counts(self.comm, send_counts)
            names = sorted(fields)
            arrived = dict(zip(names, _alltoallv_rows(self.comm, [fields[k][out] for k in names],
                                                      send_counts, recv_counts)))
            below = int(recv_counts[:self.comm.rank].sum())
            received = _between(arrived, fields, np.flatnonzero(~leaving), below)
        if self.order_cell is not None and not reorder:
            return ParticleSet({k: received[k] for k in fields})
        order = self.owned_order(received["x"], received["id"])
        return ParticleSet({k: received[k][order] for k in fields})

    def owned_order(self, x: np.ndarray, ids: np.ndarray) -> np.ndarray:
        """The permutation that puts particles in ``migrate``'s order (local).

        With ``order_cell``: by strip (the cell along z, then y), then by x, then
        by id.  Sorting by x itself inside a strip orders its cells along x, as the
        neighbour search scans them, and on a lattice gives the lattice's own
        row-by-row order, which BoomerAMG's Gauss-Seidel sweeps and the matrix
        product run best in (cell by cell, the 2D benchmark's KSP was ~15% slower).
        """
        ids = np.asarray(ids, dtype=np.int64)
        if self.order_cell is None or len(ids) == 0:
            return np.argsort(ids, kind="stable")
        dim = x.shape[1]
        if dim == 1:
            return np.lexsort((ids, x[:, 0]))
        cells = np.floor((x[:, 1:] - self.box.lower[1:]) / self.order_cell).astype(np.int64)
        low = np.array([cells[:, a].min() for a in range(dim - 1)])
        span = np.array([cells[:, a].max() for a in range(dim - 1)]) - low + 1
        strip = np.zeros(len(ids), dtype=np.int64)
        for axis in range(dim - 2, -1, -1):      # z, then y
            strip = strip * span[axis] + (cells[:, axis] - low[axis])
        return np.lexsort((ids, x[:, 0], strip))

    def within_drift(self, x_owned: np.ndarray) -> bool:
        """Whether every rank's owned particles lie within ``drift`` of its sub-box
        (collective): then a step may go without a migration, the halo still holding
        every neighbour.  Positions are not wrapped: a particle that crossed a periodic
        face is as far outside as it went, its images are made from where it is."""
        return self.farthest_outside(x_owned) <= self.drift

    def farthest_outside(self, x_owned: np.ndarray) -> float:
        """The largest distance, along an axis, of an owned particle outside its rank's
        sub-box, over all ranks (collective; 0 if none is outside, inf for a NaN)."""
        MPI = mpi()
        self._require_tree()
        me = self.comm.rank
        x = np.asarray(x_owned, dtype=np.float64).reshape(-1, self.box.dim)
        lower, upper = self._region_lower[me], self._region_upper[me]
        outside = [0.0]
        if len(x):
            for a in range(self.box.dim):   # axis by axis: no (n, dim) temporaries
                outside += [np.max(lower[a] - x[:, a]), np.max(x[:, a] - upper[a])]
        # np.max keeps a NaN (a NaN position: the migration after it reports it)
        outside = float(np.nan_to_num(np.max(outside), nan=np.inf))
        return float(self.comm.allreduce(outside, op=MPI.MAX))

    def needs_rebalance(self, n_owned: int) -> bool:
        """Whether max/mean - 1 of the owned counts exceeds ``imbalance`` (collective)."""
        counts = np.asarray(self.comm.allgather(int(n_owned)), dtype=np.float64)
        mean = counts.mean()
        return bool(mean > 0 and counts.max() / mean - 1.0 > self.imbalance)

    def rebalance(self, particles: ParticleSet) -> ParticleSet:
        """Repartition at the current positions and migrate (collective)."""
        self.partition(particles["x"])
        self.rebalance_count += 1
        return self.migrate(particles)

    # ------------------------------------------------------------------ halo
    def build_halo(self, x_owned: np.ndarray) -> Halo:
        """The halo pattern at the owned positions ``x_owned`` (collective).

        A rank receives a copy of every particle (its own included, for
        periodic images and wall ghosts) whose position, shifted by 0 or +-L
        along each periodic axis and mirrored or not across each wall
        (``walls.images``), lies in its sub-box expanded by ``halo_width``; the
        untransformed copy of a rank's own particle is not sent to itself.
        """
        self._require_tree()
        box, h, me = self.box, self.halo_width, self.comm.rank
        x = np.asarray(x_owned, dtype=np.float64).reshape(-1, box.dim)
        # only particles within h of their own sub-box's faces can qualify
        # (or of a wall, for ghosts: the outermost regions reach infinity)
        near_lo, near_hi = self._region_lower[me], self._region_upper[me]
        if self.walls is not None and self.walls.any:
            wall_lo, wall_hi = self.walls.limits(box)
            near_lo = np.where(np.isfinite(near_lo), near_lo, wall_lo)
            near_hi = np.where(np.isfinite(near_hi), near_hi, wall_hi)
        near = np.zeros(len(x), dtype=bool)
        for a in range(box.dim):   # axis by axis: no (n, dim) temporaries to reduce
            near |= (x[:, a] <= near_lo[a] + h) | (x[:, a] >= near_hi[a] - h)
        candidates = np.flatnonzero(near)
        xc = x[candidates]
        reach_lo = self._region_lower - h
        reach_hi = self._region_upper + h
        im = self._images
        dest_parts, index_parts, shift_parts = [], [], []
        for s_id in range(len(im)):
            y = xc * im.position_sign[s_id] + im.position_shift[s_id]
            moved = im.moved[s_id]
            inside = np.all(~moved | ((y >= box.lower - h) & (y <= box.upper + h)), axis=1)
            sel = np.flatnonzero(inside)
            y = y[sel]
            # only ranks whose reach meets these copies' bounding box can get one: testing
            # every copy against every rank made the build O(copies x ranks) (3D, 64
            # ranks: 1.5 s a step); the hits, and their order, are the same
            ranks = _ranks_meeting(y, reach_lo, reach_hi)
            hit = np.all((y[:, None, :] >= reach_lo[ranks][None])
                         & (y[:, None, :] <= reach_hi[ranks][None]), axis=2)
            if not moved.any():
                hit[:, ranks == me] = False
            rows, column = np.nonzero(hit)
            dest = ranks[column]
            dest_parts.append(dest)
            index_parts.append(candidates[sel[rows]])
            shift_parts.append(np.full(len(rows), s_id))
        dest = np.concatenate(dest_parts)
        index = np.concatenate(index_parts)
        shift_id = np.concatenate(shift_parts)
        order = np.lexsort((shift_id, index, dest))
        send_counts = np.bincount(dest, minlength=self.comm.size)
        kind = shift_id[order]
        shifts = im.position_shift[kind].reshape(-1, box.dim)
        if not (im.position_sign != 1.0).any():
            return Halo(self.comm, index[order], shifts, send_counts)
        return Halo(self.comm, index[order], shifts, send_counts,
                    send_sign=im.position_sign[kind].reshape(-1, box.dim),
                    velocity_sign=im.velocity_sign[kind].reshape(-1, box.dim),
                    velocity_offset=im.velocity_offset[kind].reshape(-1, box.dim))
