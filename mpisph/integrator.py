"""Time stepping: the projection method of Cummins & Rudman (1999), eqs. (10)-(14),
followed by the particle shifting (Xu, eqs. 15-17, or Fickian: ``shifting.ShiftRule``).

The step orchestrates pure-numpy operators over owned + halo arrays; the only
communication is the halo refresh (``Neighbourhood``) and the pressure solve.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from . import _compiled as compiled
from . import interface as two_phase
from . import operators as ops
from . import shifting
from . import surface_tension as capillarity
from .errors import SolverError
from .kernel import SUPPORT
from .neighbours import CELLS_PER_RADIUS, find_pairs
from .operators import GEOMETRY_FACTOR
from .parallel import global_count, global_max, global_max_norm
from .ppe import (PC_SUPPORT, PressureSolver, assemble_system, density_invariance_source,
                  scale_rows)
from .scratch import Scratch
from .timing import Timers
from .viscous import coupled_rows, system_rows
from .walls import NO_SLIP_VISCOUS, clip_shift


class Neighbourhood:
    """The halo pattern and pair list of one step, reused by every stage.

    The search radius is the kernel support plus a skin, so one search serves
    the positions x^n, x* and x^{n+1}, and a step without a migration keeps the
    last one (``refresh``); once particles moved so far that a pair could be
    missed, the halo and pairs are rebuilt at the current positions, mid-step.
    """

    def __init__(self, decomposition, h: float, skin: float, timers: Timers | None = None):
        self.decomposition = decomposition
        self.comm = decomposition.comm
        self.h = h
        self.skin = skin
        self.rebuilds = 0
        # the skin the last search holds for: less than ``skin`` where a particle was
        # more than the decomposition's drift outside its sub-box (its halo is short)
        self.valid_skin = skin
        self.step = 0          # the step being taken, for messages
        self.halo = None
        self.ids = None        # owned particles' ids, for failure messages
        self.timers = timers if timers is not None else Timers(self.comm)
        # the step's large arrays, mapped once per run (see scratch.py)
        self.scratch = Scratch()

    @property
    def radius(self) -> float:
        """The search radius: kernel support plus skin."""
        return SUPPORT * self.h + self.skin

    @property
    def cell_size(self) -> float:
        """The side of the search's cells, on the lattice through the box's lower
        corner: ``Decomposition.order_cell`` set to it puts the owned particles in
        the search's cell order."""
        return self.radius / CELLS_PER_RADIUS

    def build(self, x_owned: np.ndarray, constants: dict[str, np.ndarray],
              ids: np.ndarray | None = None) -> None:
        """Collective: halo pattern, halo copies of the step's constant fields, pairs.

        ``ids`` (owned particles' ids, optional) name a particle in failure messages."""
        if ids is not None:
            self.ids = ids
        with self.timers.phase("halo_exchange"):
            self.halo = self.decomposition.build_halo(x_owned)
            # the halo holds every particle within the search radius of an owned one
            # at most the drift outside its sub-box; one e farther out may miss the
            # pairs in the outer e of the radius: they are in the skin, which shrinks
            decomposition = self.decomposition
            excess = decomposition.farthest_outside(x_owned) - decomposition.drift
            self.valid_skin = self.skin - max(excess, 0.0)
            self.constants = {name: np.concatenate((a, self.halo.exchange(a)))
                              for name, a in constants.items()}
            self._search_x = np.concatenate((x_owned, self.halo.exchange_positions(x_owned)))
        with self.timers.phase("neighbour_search"):
            # j in the scratch arrays: the last pairs are replaced by these
            self.pairs = find_pairs(self._search_x, len(x_owned), self.radius,
                                    anchor=self.decomposition.box.lower, scratch=self.scratch)
        self.n_global = global_count(self.comm, len(x_owned))

    def refresh(self, constants: dict[str, np.ndarray]) -> None:
        """Collective: the halo copies of ``constants`` (owned arrays, a subset of
        ``build``'s) exchanged again on the halo pattern in force, for a step that keeps
        the last search (the same owned particles, in the same order)."""
        for name, a in constants.items():
            self.constants[name] = self.with_halo(a)

    def _furthest(self, x_all: np.ndarray, n_owned: int) -> str:
        """Collective: ", particle id N from (...) to (...)" of the owned particle that
        moved furthest since the search, over all ranks ("" without ids)."""
        ids = self.ids
        local = (-1.0, "")
        if ids is not None and len(ids) == n_owned and n_owned:
            moved = np.sum((x_all[:n_owned] - self._search_x[:n_owned]) ** 2, axis=1)
            k = int(np.argmax(moved))
            start = ", ".join(f"{c:.6g}" for c in self._search_x[k])
            end = ", ".join(f"{c:.6g}" for c in x_all[k])
            local = (float(moved[k]), f", particle id {int(ids[k])} from ({start}) to ({end})")
        return max(self.comm.allgather(local), key=lambda item: item[0])[1]

    def with_halo(self, owned: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
        """Owned values followed by their halo copies (collective); into ``out`` if given."""
        with self.timers.phase("halo_exchange"):
            return np.concatenate((owned, self.halo.exchange(owned)), out=out)

    def with_halo_velocity(self, v_owned: np.ndarray, reflected: bool = False,
                           out: np.ndarray | None = None) -> np.ndarray:
        """Owned velocities followed by the halo's: wall ghosts get 2 u_wall - v (no-slip)
        or the mirrored normal component (free-slip), METHOD.md §5, or with
        ``reflected`` the mirrored normal component on either kind (collective); into
        ``out`` if given."""
        with self.timers.phase("halo_exchange"):
            return np.concatenate((v_owned, self.halo.exchange_velocity(v_owned, reflected)),
                                  out=out)

    def with_halo_kinematic_velocity(self, v_owned: np.ndarray,
                                     out: np.ndarray | None = None) -> np.ndarray:
        """Owned velocities followed by the halo's as the divergence (12) and the Taylor
        correction (17) see them: the wall rule of ``with_halo_velocity``, or with
        ``walls.no_slip_in = "viscous"`` a wall ghost's velocity reflected from its
        partner's on either wall kind (walls.py).  Collective; into ``out`` if given."""
        walls = self.decomposition.walls
        return self.with_halo_velocity(
            v_owned, reflected=walls is not None and walls.no_slip_in == NO_SLIP_VISCOUS,
            out=out)

    def velocity_rule(self, n_owned: int) -> tuple[np.ndarray, np.ndarray]:
        """(sign, offset) on owned + halo rows: a copy's velocity is its owner's times
        sign plus offset (owned rows: 1, 0), ``Halo.velocity_rule`` (collective)."""
        with self.timers.phase("halo_exchange"):
            sign, offset = self.halo.velocity_rule()
        dim = sign.shape[1]
        return (np.concatenate((np.ones((n_owned, dim)), sign)),
                np.concatenate((np.zeros((n_owned, dim)), offset)))

    def ghost_pressure_offset(self, x_owned: np.ndarray, force: np.ndarray) -> np.ndarray | float:
        """Owned + halo: 0 for owned and plain halo copies, rho F . (x_ghost - x) for a
        wall ghost, so that p_ghost = p + offset makes dp/dn = rho F . n at a wall, the
        normal momentum balance of a fluid at rest (collective).  The scalar 0.0 when
        there are no wall ghosts or no force (the same on every rank: no message)."""
        if not self.halo.has_wall_images or not np.any(force):
            return 0.0
        rho = self.constants["rho"]
        n = len(x_owned)
        with self.timers.phase("halo_exchange"):
            return np.concatenate((np.zeros(n), self.halo.exchange_pressure_offset(
                x_owned, rho[:n], force)))

    def geometry(self, x_owned: np.ndarray, in_scratch: bool = False) -> ops.PairGeometry:
        """Pair geometry at new owned positions (collective: refreshes halo positions).
        ``in_scratch``: in the reused arrays of ``scratch``, valid until the next
        geometry built so (the caller drops it before)."""
        return self.geometry_at(self.positions(x_owned), in_scratch)

    def geometry_at(self, x_all: np.ndarray, in_scratch: bool = False) -> ops.PairGeometry:
        """Pair geometry at owned + halo positions ``x_all`` (``positions``' result, when
        the caller needs the positions too); ``in_scratch`` as for ``geometry``."""
        with self.timers.phase("operators"):
            return ops.pair_geometry(self.pairs, x_all, self.h,
                                     self.scratch if in_scratch else None)

    def positions(self, x_owned: np.ndarray) -> np.ndarray:
        """Owned + halo positions at new owned positions, the pairs still valid for them
        (collective: refreshes halo positions, rebuilds the halo and pairs if needed)."""
        with self.timers.phase("halo_exchange"):
            x_all = np.concatenate((x_owned, self.halo.exchange_positions(x_owned)))
        with self.timers.phase("neighbour_search"):
            # two particles approach by at most twice the largest displacement
            largest = global_max(self.comm, ops.largest_displacement(x_all, self._search_x))
            rebuild = 2.0 * largest >= self.valid_skin
        if largest > SUPPORT * self.h:
            # within one step no particle moves past its neighbours' support: the step
            # is unstable, and a search at such positions could exhaust memory
            raise SolverError(f"step {self.step}: particles moved {largest / self.h:.3g} h within the step "
                              f"(more than the kernel support 3h{self._furthest(x_all, len(x_owned))}): "
                              f"the time step is too large or the run has blown up")
        if rebuild:
            self.rebuilds += 1
            constants_owned = {k: a[:len(x_owned)] for k, a in self.constants.items()}
            self.build(x_owned, constants_owned)
            x_all = self._search_x
        return x_all


def warm_up_kernels(dim: int, implicit_viscosity: bool = False) -> None:
    """Load (or, the first time, compile) the compiled kernels of a step on a tiny
    lattice, local and without PETSc, so that the first step takes as long as the
    others: the wall-limit margin (twice the longest step) and the progress ETA rest
    on step times, and loading the kernels made the first step 0.45 s against 0.02 s
    for the next ones (Taylor-Green, 100 particles, 3 ranks).  ``implicit_viscosity``:
    the implicit viscous step's kernel too."""
    side = 4
    axes = [np.arange(side, dtype=np.float64)] * dim
    x = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, dim)
    n, h = len(x), 1.0
    ones, v = np.ones(n), np.zeros((n, dim))
    rows = np.arange(n, dtype=np.int64)
    pairs = find_pairs(x, n, SUPPORT * h + 0.5 * h, anchor=np.zeros(dim))
    ops.viscous_acceleration_on_pairs(pairs, x, h, ones, ones, ones, v, rows, closest=True)
    g = ops.pair_geometry(pairs, x, h)
    ops.viscous_acceleration(g, ones, ones, ones, v)
    assemble_system(pairs, x, h, ones, ones, rows, 0, None, PC_SUPPORT * h, velocity=v)
    if implicit_viscosity:   # whole and split rows, and the whole stress's coupled rows
        whole = system_rows(pairs, x, h, ones, ones, ones, ones, ones, v, 0.1, v, rows, 0)[0]
        system_rows(pairs, x, h, ones, ones, ones, ones, ones, v, 0.1, v, rows, 0, n)
        coupled_rows([whole] * dim, v, ops.viscous_transpose_coefficients(g, ones, ones, ones),
                     np.ones((n, dim)), v, rows, 0.1)
    ops.divergence(g, ones, v)
    ops.pressure_acceleration(g, ones, ones, ones)
    ops.gradient(g, ones, np.column_stack((v, ones)))
    ops.kernel_sum(g)   # the PPE's density-invariance term
    for columns in ((v, ones), (v, ones, ones)):   # (v, p) and (v, p, phi)
        jacobian = shifting.xu_sums(pairs, x, h, ones, np.column_stack(columns))[1]
    shifting.taylor_correct(v, jacobian, v, column=0)
    shifting.taylor_correct(ones, jacobian, v, column=dim)
    shifting.neighbour_range(pairs, x, h, v)
    ops.largest_displacement(x, x)
    shifting.xu_displacement(g, 0.1, 1.0, 1.0)
    # the interface's measures (redistance.py), every interface.area_every steps
    compiled.interface_distance(x, x[:3] + 0.5, 1.5, np.full(dim, -1.0))
    ops.rows_meeting_another_value(pairs, ones)   # the viscous stress's band


def _band_gradients(nb: Neighbourhood, x_all: np.ndarray):
    """(corrected gradients, volume) at x^n on the rows that meet another viscosity
    (``ops.rows_meeting_another_value``; the other rows emptied): where the whole
    stress's other term is not zero."""
    volume = nb.constants["mass"] / nb.constants["rho"]
    band = ops.rows_meeting_another_value(nb.pairs, nb.constants["mu"])
    return ops.corrected_gradients(ops.pair_geometry(band, x_all, nb.h), volume), volume


def _viscous_transpose(nb: Neighbourhood, x_all: np.ndarray, v_all: np.ndarray) -> np.ndarray:
    """(1/rho) (grad v)^T grad mu on the owned particles at x^n (owned + halo positions
    ``x_all`` and velocities ``v_all``): the viscous stress's part that eq. (7) leaves
    out, on corrected gradients, computed on the rows that meet another viscosity
    alone (zero elsewhere; Rayleigh-Taylor at 1e5: the step 23-28% longer with the
    term on every row, 8-9% on the band, README)."""
    gc, volume = _band_gradients(nb, x_all)
    return ops.viscous_transpose_acceleration(gc, volume, nb.constants["rho"],
                                              nb.constants["mu"], v_all)


def _viscous_transpose_coefficients(nb: Neighbourhood, x_all: np.ndarray):
    """``_viscous_transpose`` as a linear map of v (``ops.viscous_transpose_coefficients``,
    on the same band rows), for the implicit viscous step."""
    gc, volume = _band_gradients(nb, x_all)
    return ops.viscous_transpose_coefficients(gc, volume, nb.constants["rho"],
                                              nb.constants["mu"])


def _interface_curvature(nb: Neighbourhood, x_all: np.ndarray,
                         phi_owned: np.ndarray) -> np.ndarray:
    """The interface's curvature on the owned particles at x^n (owned + halo positions
    ``x_all``): the level set's normals and their divergence on corrected gradients
    (``surface_tension.py``).  Collective: phi's and the normals' halo; a wall ghost's
    normal is its partner's mirrored, as its phi is its partner's (a contact angle of
    90 degrees)."""
    volume = nb.constants["mass"] / nb.constants["rho"]
    phi_all = nb.with_halo(phi_owned)
    with nb.timers.phase("operators"):
        g = ops.pair_geometry(nb.pairs, x_all, nb.h)
        gc = ops.corrected_gradients(g, volume)
        grad, normal = capillarity.level_set_normals(gc, volume, phi_all)
    normal_all = nb.with_halo_velocity(normal, reflected=True)
    with nb.timers.phase("operators"):
        return capillarity.curvature(gc, volume, normal_all,
                                     capillarity.distance_to_interface(phi_owned, grad))


def _with_halo_predicted(nb: Neighbourhood, v_star: np.ndarray, body_force: np.ndarray,
                         dt: float) -> np.ndarray:
    """v* (11) on owned + halo particles, for div v* (12).  A wall ghost follows the
    kinematic wall rule (``with_halo_kinematic_velocity``) for v^n + dt (viscous term)
    and takes the body-force part dt F unmirrored: the force
    acts on both sides of the wall alike, and the wall's reaction to it is the
    hydrostatic ghost pressure (``ghost_pressure_offset``), so a fluid at rest under
    gravity has div v* = 0 instead of a source layer at the walls."""
    kick = dt * np.asarray(body_force, dtype=np.float64)
    n = len(v_star)
    v_all = nb.with_halo_kinematic_velocity(v_star - kick)
    v_all[:n] = v_star
    v_all[n:] += kick
    return v_all


def _split_force(nb: Neighbourhood, body_force: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The body force's components along the periodic axes (driving) and along the
    wall-bounded ones (the pressure's to balance), for the implicit viscous step."""
    force = np.asarray(body_force, dtype=np.float64)
    periodic = np.asarray(nb.decomposition.box.periodic, dtype=bool)
    return np.where(periodic, force, 0.0), np.where(periodic, 0.0, force)


@dataclass
class StepReport:
    """What one step measured, for diagnostics."""

    ksp_iterations: int
    max_shift: float
    phase_changes: int = 0   # owned particles that changed phase (interface cases)
    # the closest pair at the step's start x^n (this rank's owned i): distance, index, x_i
    min_distance: float = float("inf")
    closest_index: int = -1
    closest_position: np.ndarray | None = None
    viscous_iterations: int = 0   # the implicit viscous step's, all components


def projection_step(state, nb: Neighbourhood, solver: PressureSolver, dt: float,
                    body_force: np.ndarray, step: int,
                    shift_coefficient: shifting.ShiftRule | float | None, interface=None,
                    wall_limits=None, gradient_correction: bool = False,
                    laplacian_correction: bool = False,
                    own_density_gradient: bool = False, viscosity=None,
                    surface_tension: float = 0.0, full_stress: bool = False,
                    density_invariance: tuple[float, float] | None = None) -> StepReport:
    """Advance ``state`` (a ParticleSet of owned particles) by one step of size dt.

    (10) x* = x^n + dt v^n
    (11) v* = v^n + dt [(mu/rho) lap v^n + F]
    (12) div((1/rho) grad p^{n+1}) = (1/dt) div v*      at x*
    (13) v^{n+1} = v* - dt (1/rho) grad p^{n+1}          at x*
    (14) x^{n+1} = x^n + dt/2 (v^{n+1} + v^n)
    then, if ``shift_coefficient`` (a ``shifting.ShiftRule``, or Xu's C) is given, the
    shift (Xu 15-16 or Fickian) and the Taylor correction (17) at x^{n+1}, and with an
    ``interface`` (an ``interface.PhaseModel``) the level-set correction and phase
    switch (19)-(23).  The report carries the closest pair at x^n (clustering).
    Velocities of wall ghosts follow the wall rule (``with_halo_velocity``) in the
    viscous term, and in div v* and the Taylor correction the kinematic one
    (``with_halo_kinematic_velocity``: the same unless walls.no_slip_in = "viscous"); with
    ``wall_limits`` = (low, high, clearance) the shift is clipped inside the walls.
    ``gradient_correction``: the gradients and divergences (6), (12), (13), (17) use
    the Bonet & Lok (1999) corrected kernel gradients (``ops.corrected_gradients``);
    ``laplacian_correction``: the viscous term (11) is renormalised per particle
    (``ops.laplacian_normalisation``).
    (13) takes (1/rho) grad p in the density-averaged form (``ops.pressure_acceleration``),
    or with ``own_density_gradient`` as (6) divided by rho_i.  A wall ghost's pressure is
    its partner's plus rho F . (x_ghost - x) (``Neighbourhood.ghost_pressure_offset``).
    With ``viscosity`` (a ``viscous.ImplicitViscosity``) (11) is taken implicitly:
    w - dt L(w) = v^n + dt F_periodic, v* = w + dt F_walls (``viscous.py``).
    With ``surface_tension`` sigma > 0 (not in the paper), the pressure jumps by
    sigma kappa across the interface: kappa from the level set at x^n, the jump in
    (12)'s right-hand side and the matching force in (13) (``surface_tension.py``).
    With ``full_stress`` (not in the paper; give it only where the viscosity varies)
    (11) takes the divergence of the whole viscous stress mu (grad v + grad v^T): (7)
    plus (1/rho) (grad v)^T grad mu at x^n (``ops.viscous_transpose_acceleration``):
    explicit in the explicit scheme, in the implicit one implicit too, the components
    then coupled in one system (``viscous.coupled_rows``).
    With ``density_invariance`` = (alpha, n_0) (not in the paper) (12)'s source gains
    Asai et al.'s alpha (1 - n_i / n_0) / dt^2 on the number density at x*
    (``ppe.density_invariance_source``).
    """
    x_n = state["x"]
    v_n = state["v"]
    n = len(state)
    unmirrored_force = body_force   # the part of F whose kick wall ghosts do not mirror
    nb.step = step
    timers = nb.timers
    # the last step's matrix and preconditioner go now, unless reused: they would
    # otherwise sit beside this step's pair geometry and matrix rows (peak memory)
    ids = nb.ids if nb.ids is not None and len(nb.ids) == n else None
    with timers.phase("matrix_assembly"):
        solver.prepare(ids)

    # (11): viscous term at x^n, the only operator there: on the search pairs, without a
    # geometry unless the Laplacian correction needs one
    x_all = nb.positions(x_n)
    viscous_iterations = 0
    with timers.phase("operators"):
        mass, rho, mu = (nb.constants[k] for k in ("mass", "rho", "mu"))
        # v^n on owned + halo (an exchange) where an explicit term needs it
        v_all_n = nb.with_halo_velocity(v_n) if viscosity is None else None
        transposed = (_viscous_transpose(nb, x_all, v_all_n)
                      if full_stress and viscosity is None else 0.0)
        # the clustering measure: the closest pair, not counting a particle's own ghost
        if viscosity is not None:
            sign, offset = nb.velocity_rule(n)
            with timers.phase("viscous_solve"):   # all of the implicit step's own work
                if laplacian_correction:
                    g = ops.pair_geometry(nb.pairs, x_all, nb.h)
                    scale = ops.laplacian_normalisation(g, mass / rho)
                    del g
                else:
                    scale = np.ones(n)
                row = nb.constants["row"]
                # the body force along a periodic axis drives a flow the walls' friction
                # balances: it enters the solve (a steady Poiseuille flow is then the
                # explicit step's); along a wall-bounded axis the pressure balances it:
                # its kick comes after, unmirrored, as in the explicit step (a fluid at
                # rest stays at rest).  Both exactly, not to O(dt F).
                driving, kick = _split_force(nb, body_force)
                # the matrix's rows go in the scratch arrays of the PPE's: the matrix is
                # gone before the PPE is assembled (and the last PPE's rows are not in
                # scratch when its matrix is kept for reuse)
                # the whole stress's other term implicitly too, coupling the components
                # (explicit beside the implicit (7) it is unstable at the step (7) allows)
                transpose = (_viscous_transpose_coefficients(nb, x_all) if full_stress
                             else None)
                w = viscosity.predict(nb.pairs, x_all, nb.h, mass, rho, mu, scale,
                                      v_n + dt * driving, sign, offset, dt, row,
                                      int(row[0]) if n else 0, nb.n_global, step, nb.scratch,
                                      guess=v_n, transpose=transpose)
                del transpose
                min_distance, closest = viscosity.closest   # found in the same pass
                del sign, offset
            viscous_iterations = viscosity.iterations
            v_star = w + dt * kick
            unmirrored_force = kick
        elif laplacian_correction:
            min_distance, closest = ops.closest_pair_on_pairs(nb.pairs, x_all, nb.constants["row"])
            g = ops.pair_geometry(nb.pairs, x_all, nb.h)   # x_all is current: no second refresh
            viscous = ops.viscous_acceleration(g, mass, rho, mu, v_all_n)
            viscous *= ops.laplacian_normalisation(g, mass / rho)[:, None]
            del g
        else:   # found in the viscous term's pass
            viscous, (min_distance, closest) = ops.viscous_acceleration_on_pairs(
                nb.pairs, x_all, nb.h, mass, rho, mu, v_all_n,
                nb.constants["row"], closest=True)
        del v_all_n
        if viscosity is None:
            v_star = v_n + dt * (viscous + transposed + body_force)
        del transposed
        # the curvature at x^n; the force acts at x*, with the pressure (below)
        kappa = (_interface_curvature(nb, x_all, state["phi"]) if surface_tension
                 else None)
    closest_position = x_n[closest].copy() if closest >= 0 else None
    del x_all

    # (10), (12): the pressure Poisson equation at x*
    x_star = x_n + dt * v_n
    x_all = nb.positions(x_star)
    # a rebuild of the halo changes the halo part of every array: fetch after positions()
    mass, rho, row = (nb.constants[k] for k in ("mass", "rho", "row"))
    volume = mass / rho
    offset = nb.ghost_pressure_offset(x_star, body_force)
    first_row = int(row[0]) if n else 0
    # on several ranks the rows come split into PETSc's blocks, in the assembly's pass
    split = n if nb.comm.size > 1 else None
    # the near pairs' rows only for a set-up: a reused one has its own copy of them
    pc_cutoff = (None if solver.pc_support is None or solver.reusing
                 else solver.pc_support * nb.h)
    # div v* in the assembly's pass, unless on corrected gradients (after the geometry)
    v_star_all = _with_halo_predicted(nb, v_star, unmirrored_force, dt)
    with timers.phase("matrix_assembly"):
        # one pass: the x* pair geometry (in the scratch arrays: dropped before the x^{n+1}
        # one is built), eq. (8)'s coefficients, the rows of A and of the preconditioner's
        # matrix, in scratch too unless the last step's matrices are still alive (a set-up
        # of hypre's kept for reuse holds its own copy of its matrix: they are not)
        system = assemble_system(
            nb.pairs, x_all, nb.h, volume, rho, row, first_row, split, pc_cutoff, nb.scratch,
            rows_in_scratch=not solver.keeps_matrices,
            keep_coefficients=bool(np.any(offset)) or kappa is not None,
            velocity=None if gradient_correction else v_star_all)
    del x_all
    g = system.geometry
    if interface is not None:
        # two phases: V_j differs once masses are redistributed; rows times V_i make the
        # matrix symmetric again (ppe.scale_rows), the right-hand side below likewise
        with timers.phase("matrix_assembly"):
            for rows in (system.matrix, system.preconditioner):
                if rows is not None:
                    scale_rows(rows, volume[:n])
    # the particle ids name the rows (prepare above): the AMG set-up is reused only
    # for the same rows
    solver.set_matrix(system.matrix, n_global=nb.n_global, row_ids=ids,
                      first_row=first_row,   # no rows, no entries: 0 is as good as any
                      preconditioner=system.preconditioner)
    with timers.phase("operators"):
        # a ghost's pressure is its partner's unknown plus the hydrostatic offset,
        # which moves to the right-hand side: b_i += sum_j c_ij offset_j
        ghost_rhs = (g.sum_over_j(system.coefficients * offset[g.j]) if np.any(offset)
                     else 0.0)
        if gradient_correction:
            gc = ops.corrected_gradients(g, volume)
            div_v_star = ops.divergence(gc, volume, v_star_all)
        else:
            gc = g
            div_v_star = system.divergence
        rhs = -div_v_star / dt + ghost_rhs   # A = -L, so A p = -(1/dt) div v* + ...
        if density_invariance is not None:
            alpha, reference = density_invariance
            rhs = rhs + density_invariance_source(ops.kernel_sum(g), reference, alpha, dt)
        if kappa is not None:
            # the Laplace jump: p's pair differences across the interface are those of
            # p + sigma kappa_ij H (surface_tension.jump_rhs)
            colour = capillarity.indicator(nb.with_halo(state["phi"]))
            kappa_all = nb.with_halo(kappa)
            rhs = rhs + surface_tension * capillarity.jump_rhs(
                g, system.coefficients, colour, kappa_all)
        if interface is not None:
            rhs = rhs * volume[:n]
    del system, v_star_all   # the matrices hold their rows
    p_new, iterations = solver.solve(rhs, state["p"], step)

    with timers.phase("operators"):
        # (13): project the velocity
        p_all = nb.with_halo(p_new) + offset
        if own_density_gradient:
            v_new = v_star - dt * ops.gradient(gc, volume, p_all) / rho[:n, None]
        else:
            v_new = v_star - dt * ops.pressure_acceleration(gc, volume, rho, p_all)
        if kappa is not None:   # the surface force, in the same gradient as the pressure's
            v_new += dt * capillarity.acceleration(gc, volume, rho, colour, kappa_all,
                                                   surface_tension,
                                                   own_density=own_density_gradient)
        # (14)
        x_new = x_n + 0.5 * dt * (v_new + v_n)
    del g, gc   # the x* geometry: not alive while the shifting's is built
    max_shift = 0.0
    phase_changes = 0
    if shift_coefficient is not None:
        rule = shifting.as_rule(shift_coefficient)
        # Xu's shift without corrected gradients: Xu's sum and the Jacobian of (v, p),
        # with phi's gradient (20) when the interface is corrected, in one pass that
        # measures each pair once and keeps no geometry (shifting.xu_sums)
        one_pass = rule.kind == shifting.XU and not gradient_correction
        with_phi = one_pass and interface is not None and interface.correction
        dim = x_new.shape[1]
        x_all = nb.positions(x_new)
        if not one_pass:
            g = nb.geometry_at(x_all, in_scratch=True)   # the x* one is gone (del above)
        with timers.phase("shifting"):
            volume = nb.constants["mass"] / nb.constants["rho"]
            max_speed = global_max_norm(nb.comm, v_new)
            # on owned + halo: columns 0..dim-1 v, dim p (its ghosts' offset added),
            # dim + 1 phi.  In one pass, these and the pass's sums take the memory of the
            # x* geometry's factors, gone by now (and not taken again before the next
            # x*): new arrays faulted ~3,100 pages a step at 10^5 in 2D, and the phase is
            # 6-9 ms faster without them on the AMD kind (docs/performance-history.md)
            n_total, n_fields = len(x_all), dim + 1 + int(with_phi)
            shapes = ((n_total, n_fields), (n, dim), (n, n_fields, dim))
            fields, *sums = (nb.scratch.lend(GEOMETRY_FACTOR, *shapes) if one_pass
                             else [np.empty(shapes[0])])
            v_all = nb.with_halo_kinematic_velocity(v_new, out=fields[:, :dim])
            p_all = nb.with_halo(p_new, out=fields[:, dim])
            np.add(p_all, nb.ghost_pressure_offset(x_new, body_force), out=p_all)
            if with_phi:
                nb.with_halo(state["phi"], out=fields[:, dim + 1])
            # the range the corrected velocity is kept in (shifting.bounded; not in the paper)
            v_range = (shifting.neighbour_range(nb.pairs, x_all, nb.h, v_all)
                       if rule.bounded else None)
            if one_pass:
                x_sum, jacobian = shifting.xu_sums(nb.pairs, x_all, nb.h, volume, fields,
                                                   out=sums)
                del x_all
                delta = shifting.xu_scaled(rule.coefficient, max_speed, dt, x_sum)
            else:
                del x_all
                delta = shifting.displacement(rule, g, volume, max_speed, dt)
                gc = ops.corrected_gradients(g, volume) if gradient_correction else g
                jacobian = ops.gradient(gc, volume, fields)
            delta = shifting.limited(delta, rule.limit)
            if wall_limits is not None:
                delta = clip_shift(x_new, delta, *wall_limits)
            # v_new is this step's own array (13): corrected in place
            v_new = shifting.taylor_correct(v_new, jacobian, delta, column=0, in_place=True)
            if v_range is not None:
                v_new = shifting.bounded(v_new, *v_range)
            p_new = shifting.taylor_correct(p_new, jacobian, delta, column=dim)
            x_new += delta   # this step's own array (14)
            max_shift = global_max_norm(nb.comm, delta)
            if with_phi:
                phase_changes = two_phase.correct_interface(state, jacobian[:, dim + 1, :],
                                                            delta, interface)
            elif not one_pass:
                phase_changes = _correct_interface(state, nb, g, volume, delta, interface)

    state["x"] = x_new
    state["v"] = v_new
    state["p"] = p_new
    return StepReport(iterations, max_shift, phase_changes, min_distance, closest,
                      closest_position, viscous_iterations)


# -- two-phase interface and prescribed flow (issue #4) ---------------------------

def _correct_interface(state, nb: Neighbourhood, g: ops.PairGeometry, volume: np.ndarray,
                       delta: np.ndarray, interface) -> int:
    """The level-set hook after the shift: phi Taylor-corrected at the pairs and volumes
    of the v and p correction, then the phase switch (eqs. 19-23).  Collective (phi's
    halo); returns the owned particles that changed phase (0 without an interface)."""
    if interface is None or not interface.correction:
        return 0
    grad_phi = ops.gradient(g, volume, nb.with_halo(state["phi"]))   # (20)
    return two_phase.correct_interface(state, grad_phi, delta, interface)


def rk4_positions(velocity, x: np.ndarray, t: float, dt: float, sign: float = 1.0) -> np.ndarray:
    """Classical fourth-order Runge-Kutta step of dx/dt = sign * u(x, t).

    ``velocity(x, t)`` returns (n, dim) velocities at positions (n, dim).
    """
    k1 = sign * velocity(x, t)
    k2 = sign * velocity(x + 0.5 * dt * k1, t + 0.5 * dt)
    k3 = sign * velocity(x + 0.5 * dt * k2, t + 0.5 * dt)
    k4 = sign * velocity(x + dt * k3, t + dt)
    return x + (dt / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)


def prescribed_step(state, nb: Neighbourhood, velocity, t: float, dt: float, sign: float,
                    shift_coefficient: shifting.ShiftRule | float | None, interface=None,
                    wall_limits=None) -> StepReport:
    """Advance ``state`` by one step in a prescribed velocity field (paper eq. 21).

    Positions by classical RK4 in u(x, t) (times ``sign``, -1 once the field is
    reversed), no pressure solve; v is set to the field at the new positions.
    Then, exactly as in ``projection_step``, the Xu shift (15)-(16) with
    alpha = v_max dt, and with an ``interface`` the phi correction and phase
    switch; v is then re-evaluated at the shifted positions (it is prescribed).
    """
    x_new = rk4_positions(velocity, state["x"], t, dt, sign)
    v_new = sign * velocity(x_new, t + dt)
    max_shift = 0.0
    phase_changes = 0
    if shift_coefficient is not None:
        g = nb.geometry(x_new)
        volume = nb.constants["mass"] / nb.constants["rho"]
        max_speed = global_max_norm(nb.comm, v_new)
        delta = shifting.limited(shifting.displacement(shift_coefficient, g, volume,
                                                       max_speed, dt),
                                 shifting.as_rule(shift_coefficient).limit)
        if wall_limits is not None:
            delta = clip_shift(x_new, delta, *wall_limits)
        phase_changes = _correct_interface(state, nb, g, volume, delta, interface)
        x_new = x_new + delta
        v_new = sign * velocity(x_new, t + dt)
        max_shift = global_max_norm(nb.comm, delta)
    state["x"] = x_new
    state["v"] = v_new
    return StepReport(0, max_shift, phase_changes)
