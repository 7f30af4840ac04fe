"""Two-phase interface: level set, phase switching and mass redistribution (eqs. 18-25).

Every particle carries ``phi``, a signed distance to the interface, negative in
phase 0 ("A", the first ``[phases.<name>]`` table) and positive in phase 1
("B").  phi moves with its particle; only the artificial shift of Xu et al.
needs a correction (Cordeiro et al. 2013):

* (19)/(23)  phi_i' = phi_i + delta x_i . (grad phi)_i, the gradient by (20) = (6);
* a particle whose sign of phi disagrees with its phase changes phase and
  takes the new phase's density, viscosity and particle mass;
* (25)  after a step in which any particle changed phase, anywhere, every
  particle of phase P gets m_i = M_P / N_P: M_P fixed at the start, N_P the
  global count.  With constant densities this makes V(t) = sum m/rho = M_P/rho_P
  exactly (V_n = 1 by construction, METHOD.md §8), so :func:`colour_areas`
  measures the phases' extent independently, on a fine grid.

The physics functions are pure numpy on owned (+ halo) arrays; the few that
communicate say "Collective" and take the communicator first.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from . import _compiled
from . import kernel
from .errors import CaseError
from .kernel import SUPPORT
from .parallel import global_count, global_sum

N_PHASES = 2
"""The level-set interface separates exactly two phases: 0 (phi < 0) and 1 (phi > 0)."""


# -- set-up ---------------------------------------------------------------------

def has_interface(case) -> bool:
    """Whether the case defines an interface (a level set or interface points)."""
    interface = case.interface
    return interface.level_set is not None or interface.points is not None


@dataclass
class PhaseModel:
    """The phases' constant properties and the interface switches of a case.

    ``particle_mass[P]`` = rho_P x lattice cell volume is the mass a particle of
    phase P starts with (and takes on switching when masses are not
    redistributed); ``total_mass[P]`` = M_P is set once by :meth:`start`.
    """

    names: tuple[str, ...]
    density: np.ndarray
    viscosity: np.ndarray
    particle_mass: np.ndarray
    correction: bool = True
    redistribute: bool = True
    total_mass: np.ndarray = field(default_factory=lambda: np.zeros(N_PHASES))
    initial_counts: np.ndarray = field(default_factory=lambda: np.zeros(N_PHASES, np.int64))

    @classmethod
    def from_case(cls, case, cell_volume: float) -> "PhaseModel":
        density = np.array([ph.density for ph in case.phases], dtype=np.float64)
        return cls(names=tuple(ph.name for ph in case.phases),
                   density=density,
                   viscosity=np.array([ph.viscosity for ph in case.phases], dtype=np.float64),
                   particle_mass=density * cell_volume,
                   correction=bool(case.interface.correction),
                   redistribute=bool(case.interface.redistribute_mass))

    def start(self, comm, phase: np.ndarray, mass: np.ndarray) -> None:
        """Collective: fix M_P (eq. 25) and the initial counts N_P(0) from the owned particles."""
        local = np.concatenate((np.bincount(phase, weights=mass, minlength=N_PHASES),
                                phase_counts(phase).astype(np.float64)))
        total = global_sum(comm, local)
        self.total_mass = total[:N_PHASES].copy()
        self.initial_counts = np.rint(total[N_PHASES:]).astype(np.int64)


# -- the initial level set (18), (22) --------------------------------------------

def load_interface_points(path: str, dim: int) -> tuple[np.ndarray, np.ndarray]:
    """Interface points x_b and unit normals n_b from a text file: ``x y [z] nx ny [nz]`` rows.

    Lines starting with '#' are comments.  Normals are normalised here.
    Raises CaseError if the file cannot be read or has the wrong shape.
    """
    try:
        data = np.loadtxt(path, dtype=np.float64, comments="#", ndmin=2)
    except (OSError, ValueError) as exc:
        raise CaseError(f"{path}: cannot read interface points: {exc}") from None
    if data.shape[1] != 2 * dim or len(data) == 0:
        raise CaseError(f"{path}: interface points need {2 * dim} columns (x, normal) per line, "
                        f"got {data.shape[1]} columns in {len(data)} lines")
    points, normals = data[:, :dim], data[:, dim:]
    length = np.linalg.norm(normals, axis=1)
    if not np.all(np.isfinite(data)) or np.any(length == 0):
        raise CaseError(f"{path}: interface points and normals must be finite, normals non-zero")
    return points, normals / length[:, None]


def level_set_from_points(x: np.ndarray, points: np.ndarray, normals: np.ndarray,
                          box) -> np.ndarray:
    """phi_i = (x_i - x_b) . n_b, b the interface point nearest to x_i (eq. 18).

    Separations use the nearest periodic image.  Brute force, in chunks: the
    initial level set is computed once.
    """
    phi = np.empty(len(x))
    chunk = max(1, 2_000_000 // max(1, len(points)))
    for begin in range(0, len(x), chunk):
        d = box.minimum_image(x[begin:begin + chunk, None, :] - points[None, :, :])
        nearest = np.argmin(np.einsum("ibk,ibk->ib", d, d), axis=1)
        rows = np.arange(len(nearest))
        phi[begin:begin + chunk] = np.einsum("ik,ik->i", d[rows, nearest], normals[nearest])
    return phi


def initial_level_set(case, x: np.ndarray) -> np.ndarray:
    """phi at positions ``x``: the case's level-set expression, or eq. (18) from its points file."""
    interface = case.interface
    if interface.level_set is not None:
        columns = [x[:, a] for a in range(x.shape[1])]
        return np.broadcast_to(np.asarray(interface.level_set(*columns), dtype=np.float64),
                               (len(x),)).copy()
    path = case.data_path(interface.points)
    points, normals = load_interface_points(path, x.shape[1])
    return level_set_from_points(x, points, normals, case.box)


def initial_phases(phi: np.ndarray) -> np.ndarray:
    """Phase 0 where phi < 0, phase 1 elsewhere (int32)."""
    return np.where(phi < 0.0, 0, 1).astype(np.int32)


# -- the correction (19), (20), (23) ---------------------------------------------

def level_set_correction(phi: np.ndarray, grad_phi: np.ndarray, delta: np.ndarray) -> np.ndarray:
    """phi_i' = phi_i + delta x_i . (grad phi)_i, eqs. (19)/(23)."""
    return phi + np.einsum("ij,ij->i", grad_phi, delta)


def reassign_phases(phi: np.ndarray, phase: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(new phase, changed mask): phase 0 with phi > 0 goes to 1, phase 1 with phi < 0 to 0.

    phi = 0 keeps its phase.
    """
    changed = ((phase == 0) & (phi > 0.0)) | ((phase == 1) & (phi < 0.0))
    new_phase = np.where(changed, 1 - phase, phase).astype(np.int32)
    return new_phase, changed


def apply_phase_properties(phase: np.ndarray, changed: np.ndarray, rho: np.ndarray,
                           mu: np.ndarray, mass: np.ndarray,
                           model: PhaseModel) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Density, viscosity and mass of the ``changed`` particles set from their (new) phase.

    The mass is the phase's initial particle mass rho_P x cell volume; with
    redistribution on, :func:`redistribute_masses` replaces it at the end of the
    step.  Returns new arrays; unchanged particles keep their values.
    """
    rho = np.where(changed, model.density[phase], rho)
    mu = np.where(changed, model.viscosity[phase], mu)
    mass = np.where(changed, model.particle_mass[phase], mass)
    return rho, mu, mass


def correct_interface(state, grad_phi: np.ndarray, delta: np.ndarray, model: PhaseModel) -> int:
    """After the shift ``delta``: correct phi and switch the particles out of their phase.

    ``grad_phi`` is (20), the gradient (6) of phi on the pairs and volumes the v and p
    Taylor correction used (at the positions before the shift: ``ops.gradient(g,
    volume, phi_all)``, or a column of the step's Jacobian).  Updates ``state``'s phi,
    phase, rho, mu and mass; returns how many owned particles changed phase.
    """
    phi = level_set_correction(state["phi"], grad_phi, delta)         # (19), (23)
    phase, changed = reassign_phases(phi, state["phase"])
    state["phi"] = phi
    if changed.any():
        rho, mu, mass = apply_phase_properties(phase, changed, state["rho"], state["mu"],
                                               state["mass"], model)
        state["phase"] = phase
        state["rho"], state["mu"], state["mass"] = rho, mu, mass
    return int(np.count_nonzero(changed))


# -- mass redistribution (25) ----------------------------------------------------

def phase_counts(phase: np.ndarray) -> np.ndarray:
    """Local number of particles of each phase (int64, length N_PHASES)."""
    return np.bincount(phase, minlength=N_PHASES)[:N_PHASES].astype(np.int64)


def global_phase_counts(comm, phase: np.ndarray, n_changed: int) -> tuple[np.ndarray, int]:
    """Collective: (N_P over all ranks, particles that changed phase over all ranks).

    One ``MPI_Allreduce`` of the local array [n_changed, N_0, N_1].
    """
    from mpi4py import MPI
    local = np.concatenate(([int(n_changed)], phase_counts(phase))).astype(np.int64)
    total = np.empty_like(local)
    comm.Allreduce(local, total, op=MPI.SUM)
    return total[1:], int(total[0])


def redistributed_masses(phase: np.ndarray, total_mass: np.ndarray,
                         counts: np.ndarray) -> np.ndarray:
    """m_i = M_P / N_P for every particle i of phase P, eq. (25); N_P are global counts."""
    per_particle = np.divide(total_mass, counts, out=np.zeros(len(counts)), where=counts > 0)
    return per_particle[phase]


def redistribute_masses(comm, particles, model: PhaseModel, n_changed: int) -> tuple[np.ndarray, int]:
    """Collective: the end-of-step phase bookkeeping.

    Returns (global N_P, global number of phase changes this step).  If any
    particle anywhere changed phase and redistribution is on, every particle's
    mass becomes M_P / N_P (eq. 25).
    """
    counts, changed = global_phase_counts(comm, particles["phase"], n_changed)
    if changed and model.redistribute:
        particles["mass"] = redistributed_masses(particles["phase"], model.total_mass, counts)
    return counts, changed


def phase_volumes(mass: np.ndarray, rho: np.ndarray, phase: np.ndarray) -> np.ndarray:
    """Local V_P = sum over phase P of m_i / rho_i (eq. 24 before normalising)."""
    return np.bincount(phase, weights=mass / rho, minlength=N_PHASES)[:N_PHASES]


# -- the geometric measure: area of {colour > 1/2} on a fine grid -----------------

@dataclass(frozen=True)
class AreaGrid:
    """The part of a uniform grid of cells over the box whose centres lie in [lower, upper).

    ``counts`` cells per axis over the whole box, of size ``cell``; this rank's
    cells have global indices ``first[a] .. first[a] + shape[a] - 1``.
    """

    origin: np.ndarray     # the box's lower corner
    cell: np.ndarray       # cell size per axis
    first: np.ndarray      # first global index per axis
    shape: tuple[int, ...]

    @classmethod
    def covering(cls, box, spacing: float, refinement: int, lower: np.ndarray,
                 upper: np.ndarray) -> "AreaGrid":
        counts = np.maximum(1, np.rint(box.length * refinement / spacing)).astype(np.int64)
        cell = box.length / counts
        first, shape = [], []
        for a in range(box.dim):
            centres = box.lower[a] + (np.arange(counts[a]) + 0.5) * cell[a]
            inside = np.flatnonzero((centres >= lower[a]) & (centres < upper[a]))
            first.append(int(inside[0]) if len(inside) else 0)
            shape.append(len(inside))
        return cls(np.asarray(box.lower, dtype=np.float64), cell, np.array(first, np.int64),
                   tuple(shape))

    @property
    def size(self) -> int:
        return int(np.prod(self.shape))

    @property
    def cell_volume(self) -> float:
        return float(np.prod(self.cell))

    def centres(self) -> np.ndarray:
        """Centres of this rank's cells, (size, dim), C order."""
        axes = [self.origin[a] + (self.first[a] + np.arange(n) + 0.5) * self.cell[a]
                for a, n in enumerate(self.shape)]
        return np.stack([c.ravel() for c in np.meshgrid(*axes, indexing="ij")], axis=1)


def _stencil_reach(grid: AreaGrid, h: float) -> np.ndarray:
    """Cells per axis around a particle's own that its support 3h can reach."""
    return np.ceil(SUPPORT * h / grid.cell).astype(np.int64) + 1


def shepard_colours(grid: AreaGrid, x: np.ndarray, volume: np.ndarray, phase: np.ndarray,
                    h: float) -> np.ndarray:
    """Shepard-interpolated colour of each phase at the grid's cell centres.

    c_P(x) = sum_j V_j c_Pj W(x - x_j) / sum_j V_j W(x - x_j), c_Pj = 1 if j is of
    phase P.  Returns (N_PHASES, grid.size); cells no particle reaches get 0.
    ``x`` must hold every particle within 3h of the grid (owned + halo).
    Particle-centric: each particle scatters into the cells of its support, in one
    compiled pass (``_compiled.shepard_sums``; ``shepard_colours_numpy`` is the
    reference): at 10^5 particles and the default 4x finer grid, 6 s of numpy
    temporaries against ~0.2 s.
    """
    x = np.ascontiguousarray(x, dtype=np.float64)
    if grid.size == 0 or len(x) == 0:
        return np.zeros((N_PHASES, grid.size))
    numerator, denominator = _compiled.shepard_sums(
        x, np.ascontiguousarray(volume, dtype=np.float64),
        np.ascontiguousarray(phase, dtype=np.int64), N_PHASES,
        np.ascontiguousarray(grid.origin, dtype=np.float64),
        np.ascontiguousarray(grid.cell, dtype=np.float64),
        np.asarray(grid.first, dtype=np.int64), np.array(grid.shape, dtype=np.int64),
        _stencil_reach(grid, h), float(h), kernel.normalisation(x.shape[1], h))
    return np.divide(numerator, denominator, out=np.zeros_like(numerator),
                     where=denominator > 0)


def shepard_colours_numpy(grid: AreaGrid, x: np.ndarray, volume: np.ndarray,
                          phase: np.ndarray, h: float) -> np.ndarray:
    """``shepard_colours`` in numpy (the reference of the compiled pass): the stencil
    built axis by axis (the grid is a tensor product), in chunks of particles."""
    n, dim = x.shape
    radius = SUPPORT * h
    shape = np.array(grid.shape, dtype=np.int64)
    numerator = np.zeros((N_PHASES, grid.size))
    denominator = np.zeros(grid.size)
    if grid.size == 0 or n == 0:
        return numerator
    reach = _stencil_reach(grid, h)
    width = 2 * reach + 1
    strides = np.cumprod(np.concatenate(([1], shape[::-1][:-1])))[::-1]   # C order
    chunk = max(1, 1_000_000 // int(np.prod(width)))
    for begin in range(0, n, chunk):
        xc = x[begin:begin + chunk]
        m = len(xc)
        r2 = np.zeros((m,) + (1,) * dim)
        flat = np.zeros((m,) + (1,) * dim, dtype=np.int64)
        valid = np.ones((m,) + (1,) * dim, dtype=bool)
        for a in range(dim):
            # local indices of the cells around each particle along axis a
            base = np.floor((xc[:, a] - grid.origin[a]) / grid.cell[a] - 0.5).astype(np.int64)
            index = base[:, None] + np.arange(-reach[a], reach[a] + 1)[None, :]
            d = grid.origin[a] + (index + 0.5) * grid.cell[a] - xc[:, a, None]
            index -= grid.first[a]
            expand = [slice(None)] + [None] * dim
            expand[1 + a] = slice(None)
            expand = tuple(expand)
            r2 = r2 + (d * d)[expand]
            flat = flat + (index * strides[a])[expand]
            valid = valid & ((index >= 0) & (index < shape[a]))[expand]
        keep = valid & (r2 < radius * radius)
        rows = np.nonzero(keep)[0] + begin
        weight = volume[rows] * kernel.value(np.sqrt(r2[keep]), h, dim)
        cells = flat[keep]
        denominator += np.bincount(cells, weights=weight, minlength=grid.size)
        for p in range(N_PHASES):
            mine = phase[rows] == p
            numerator[p] += np.bincount(cells[mine], weights=weight[mine], minlength=grid.size)
    return np.divide(numerator, denominator, out=np.zeros_like(numerator),
                     where=denominator > 0)


def colour_areas(comm, decomposition, particles, h: float, spacing: float,
                 refinement: int) -> np.ndarray:
    """Collective: the area (volume in 3D) of the cells where each phase's colour exceeds 1/2.

    An independent, geometric measure of each phase's extent (METHOD.md §8),
    on a uniform grid ``refinement`` times finer than the particle spacing.
    Each rank evaluates the cells whose centres lie in its own sub-box
    (``decomposition.lower/upper``) from its owned + halo particles at their
    current positions; the areas are summed over the ranks.
    """
    x = decomposition.box.wrap(particles["x"])
    halo = decomposition.build_halo(x)
    fields = halo.exchange_fields(particles, ["mass", "rho", "phase"])
    x_all = np.concatenate((x, halo.exchange_positions(x)))
    volume = np.concatenate((particles["mass"] / particles["rho"], fields["mass"] / fields["rho"]))
    phase = np.concatenate((particles["phase"], fields["phase"]))
    grid = AreaGrid.covering(decomposition.box, spacing, refinement,
                             decomposition.lower, decomposition.upper)
    colours = shepard_colours(grid, x_all, volume, phase, h)
    local = np.count_nonzero(colours > 0.5, axis=1) * grid.cell_volume
    return global_sum(comm, local)


def level_set_area(comm, decomposition, level_set, spacing: float, refinement: int) -> float:
    """Collective: area of {phi_0 < 0} on the same grid as :func:`colour_areas`.

    ``level_set`` maps centres (n, dim) to phi; the reference the colour area
    is compared with, measured with the same grid resolution.
    """
    grid = AreaGrid.covering(decomposition.box, spacing, refinement,
                             decomposition.lower, decomposition.upper)
    centres = grid.centres()
    inside = np.count_nonzero(level_set(centres) < 0.0) if len(centres) else 0
    return float(global_sum(comm, inside * grid.cell_volume))


# -- accuracy figures --------------------------------------------------------------

def misclassified_fraction(comm, x: np.ndarray, phase: np.ndarray, level_set, box) -> float:
    """Collective: fraction of particles whose phase differs from the initial level set's
    phase at their current position (the exact answer of a reversed flow)."""
    x = box.wrap(x)
    exact = initial_phases(level_set(x)) if len(x) else np.zeros(0, np.int32)
    wrong = global_count(comm, int(np.count_nonzero(exact != phase)))
    total = global_count(comm, len(x))
    return wrong / total if total else float("nan")
