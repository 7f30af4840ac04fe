"""Solid walls on the box faces: ghost particles mirrored across them (METHOD.md §5).

Each face of the box is periodic or a straight wall (``[walls]`` in the case).
A fluid particle within the halo width of a wall has a ghost, its mirror image
across the wall (Liu & Liu 2003).  Ghosts are made by the decomposition's halo
machinery as one more kind of image (``images``): a periodic image shifts a
copy by +-L, a wall image maps its position x_a -> 2 x_wall - x_a.  A particle
near a corner of two walls also gets the ghost of its ghost, mirrored across
both.  Ghosts therefore arrive like halo copies, also from neighbouring ranks,
and carry their partner's mass, density, viscosity, pressure and global PETSc
row.  The pressure is Neumann: a ghost's unknown in the PPE *is* its partner's
(same matrix column), so there are no extra unknowns and rows still sum to
zero; the constant null space stays exact.

Velocity of a ghost (Dirichlet), per wall:
* no-slip: v_ghost = 2 u_wall - v_fluid (u_wall: the wall's tangential velocity);
* free-slip: the normal component is mirrored, v_n -> -v_n, tangential kept.
Both are affine and diagonal, v_ghost = S v + c, so a ghost of a ghost is the
composition (S2 S1, S2 c1 + c2).  The signs commute, the offsets do not where a
moving wall meets another (a lid corner: 2 U first, then mirrored, gives -2 U; the
other order +2 U): the ghost of a ghost gets the average over the orders (at a
lid corner, v_ghost = v; at a corner of walls at rest the order does not matter).

Where the no-slip ghost velocity acts (``no_slip_in``, ``[walls] no_slip_in``):
* "all" (METHOD.md §5): in every operator that reads ghost velocities, the viscous
  term (11), div v* (12) and the Taylor correction (17);
* "viscous": in the viscous term only, as Adami, Hu & Adams (2012) use their no-slip
  wall velocity; in div v* and the Taylor correction a ghost's velocity is then its
  partner's reflected (normal reversed, tangential kept) whatever the wall's kind, the
  field's even continuation across the wall.  The no-slip ghost reverses the tangential
  part: its share of the divergence sum is -d(u_t)/dt plus 2 u_t times the ghost
  layer's first moment, which is not zero where particles are disordered, and in the
  Taylor correction it makes grad u_t ~ u_t / y at the first row however unresolved
  the boundary layer is, so each shift away from the wall adds speed along it.  Where
  the flow slips along the first row (the foot of a dam break's front at Re 1000)
  that drives a jet along the wall; where the layer is resolved the odd continuation
  is the smooth one (README, "Walls", measures both).

Shifting (Xu) counts ghosts as neighbours, so it pushes particles away from a
wall like from any crowd; ``clip_shift`` also keeps a shifted particle at least
``clearance`` (a fraction of the lattice spacing) inside every wall.  A
particle that still crosses a wall is an error (``outside_walls``).
"""
from __future__ import annotations

import itertools
from dataclasses import dataclass

import numpy as np

from .domain import Box

PERIODIC = "periodic"
NOSLIP = "noslip"
FREESLIP = "freeslip"
NO_SLIP_EVERYWHERE = "all"
NO_SLIP_VISCOUS = "viscous"
KINDS = (PERIODIC, NOSLIP, FREESLIP)
FACE_NAMES = (("xmin", "xmax"), ("ymin", "ymax"), ("zmin", "zmax"))
"""Face names of ``walls.velocity_<face>``: FACE_NAMES[axis][0 lower, 1 upper]."""


@dataclass(frozen=True)
class Walls:
    """The kind of every face and the velocity of every wall.

    ``kinds[axis][side]`` (side 0 lower, 1 upper) is one of :data:`KINDS`;
    ``velocity[axis, side]`` is that wall's velocity (dim,), tangential;
    ``clearance`` the closest a shift may bring a particle to a wall (a length);
    ``no_slip_in`` which operators see the no-slip ghost velocity (module docstring).
    """

    kinds: tuple[tuple[str, str], ...]
    velocity: np.ndarray
    clearance: float = 0.0
    no_slip_in: str = NO_SLIP_EVERYWHERE

    @classmethod
    def periodic(cls, box: Box) -> "Walls":
        """No walls: every periodic axis periodic, other axes open (no images)."""
        kinds = tuple((PERIODIC, PERIODIC) if p else ("open", "open") for p in box.periodic)
        return cls(kinds, np.zeros((box.dim, 2, box.dim)))

    @classmethod
    def from_case(cls, case) -> "Walls":
        from .case import wall_kind
        dim = case.dimension
        settings = case.walls
        velocity = np.zeros((dim, 2, dim))
        for axis in range(dim):
            for side in range(2):
                given = getattr(settings, f"velocity_{FACE_NAMES[axis][side]}")
                if given is not None:
                    velocity[axis, side] = given
        kinds = tuple((wall_kind(case.sections, a, 0), wall_kind(case.sections, a, 1))
                      for a in range(dim))
        return cls(kinds, velocity, settings.clearance * case.particles.spacing,
                   settings.no_slip_in)

    def is_wall(self, axis: int, side: int) -> bool:
        return self.kinds[axis][side] in (NOSLIP, FREESLIP)

    @property
    def any(self) -> bool:
        return any(self.is_wall(a, s) for a in range(len(self.kinds)) for s in range(2))

    def limits(self, box: Box) -> tuple[np.ndarray, np.ndarray]:
        """Per axis, the wall positions (-inf / +inf where a face is not a wall)."""
        dim = box.dim
        low = np.array([box.lower[a] if self.is_wall(a, 0) else -np.inf for a in range(dim)])
        high = np.array([box.upper[a] if self.is_wall(a, 1) else np.inf for a in range(dim)])
        return low, high


@dataclass(frozen=True)
class Images:
    """The image transforms of the halo; image 0 is the identity.

    A copy of image k has position ``x * position_sign[k] + position_shift[k]``
    and velocity ``v * velocity_sign[k] + velocity_offset[k]``.
    """

    position_sign: np.ndarray     # (k, dim)
    position_shift: np.ndarray    # (k, dim)
    velocity_sign: np.ndarray     # (k, dim)
    velocity_offset: np.ndarray   # (k, dim)
    moved: np.ndarray             # (k, dim) bool: image k maps axis a

    def __len__(self) -> int:
        return len(self.position_sign)


def _axis_choices(box: Box, walls: Walls, axis: int) -> list[tuple]:
    """(position sign, shift, velocity sign (dim,), velocity offset (dim,)) of one axis."""
    dim = box.dim
    identity = np.ones(dim), np.zeros(dim)
    out = [(1.0, 0.0, *identity)]
    if box.periodic[axis]:
        out.append((1.0, -box.length[axis], *identity))
        out.append((1.0, box.length[axis], *identity))
        return out
    for side, plane in ((0, box.lower[axis]), (1, box.upper[axis])):
        kind = walls.kinds[axis][side]
        if kind == NOSLIP:
            sign, offset = -np.ones(dim), 2.0 * walls.velocity[axis, side]
        elif kind == FREESLIP:
            sign, offset = np.ones(dim), np.zeros(dim)
            sign[axis] = -1.0
        else:
            continue
        out.append((-1.0, 2.0 * plane, sign, offset))
    return out


def images(box: Box, walls: Walls | None = None) -> Images:
    """Every combination of one choice per axis (identity first): periodic shifts,
    wall mirrors and, at corners, mirrors across two or three walls at once."""
    walls = walls if walls is not None else Walls.periodic(box)
    dim = box.dim
    combos = list(itertools.product(*[_axis_choices(box, walls, a) for a in range(dim)]))
    k = len(combos)
    pos_sign, pos_shift = np.ones((k, dim)), np.zeros((k, dim))
    vel_sign, vel_offset = np.ones((k, dim)), np.zeros((k, dim))
    for n, combo in enumerate(combos):
        for a, (s, t, vs, vc) in enumerate(combo):
            pos_sign[n, a], pos_shift[n, a] = s, t
            vel_sign[n] = vs * vel_sign[n]
        # compose the velocity maps v -> vs (S v + c) + vc; the signs commute, the offsets
        # do not when a moving wall meets another wall: average over the orders
        orders = list(itertools.permutations(range(dim)))
        for order in orders:
            offset = np.zeros(dim)
            for a in order:
                offset = combo[a][2] * offset + combo[a][3]
            vel_offset[n] += offset / len(orders)
    moved = (pos_sign != 1.0) | (pos_shift != 0.0)
    return Images(pos_sign, pos_shift, vel_sign, vel_offset, moved)


def clip_shift(x: np.ndarray, delta: np.ndarray, low: np.ndarray, high: np.ndarray,
               clearance: float) -> np.ndarray:
    """The shift ``delta`` limited so that x + delta stays ``clearance`` inside the walls.

    ``low``/``high`` are the wall positions per axis (+-inf: no wall).  A particle
    already closer than ``clearance`` is not shifted further towards the wall.
    """
    target = x + delta
    floor = np.minimum(low + clearance, x)
    ceiling = np.maximum(high - clearance, x)
    return np.clip(target, floor, ceiling) - x


def outside_walls(x: np.ndarray, low: np.ndarray, high: np.ndarray) -> np.ndarray:
    """Indices of the positions beyond a wall (pure numpy)."""
    return np.flatnonzero(np.any((x < low) | (x > high), axis=1))
