"""The run loop: a ``Simulation`` owns the particles, the decomposition, the
pressure solver and the writers, and advances to the stop time.

Modelled on Oceananigans' ``Simulation(model; Δt, stop_time, stop_iteration,
wall_time_limit)``: the case is data, this is the code that runs it.
"""
from __future__ import annotations

import functools
import math
import os
import signal
import sys
import time as wallclock

import numpy as np

from . import checkpoint
from . import dam_break
from . import instability
from . import interface as two_phase
from . import io
from . import kernel
from . import metrics
from . import redistance
from . import reference
from . import rising_bubble
from . import surface_tension as capillarity
from .decomposition import Decomposition, global_rows
from .case import DT_FLOOR_FRACTION, SEARCH_SKIN, halo_width
from .errors import CaseError, MpisphError, OutputError, SolverError
from .integrator import Neighbourhood, prescribed_step, projection_step, warm_up_kernels
from .parallel import first_failure, global_count, global_max_norm, global_min, global_sum
from .particles import ParticleSet
from .ppe import PC_REUSE_STEPS, PressureSolver, boomeramg_defaults
from .viscous import ImplicitViscosity
from .resources import check_memory
from .shifting import FICKIAN, XU, ShiftRule
from .timing import Timers, max_over_ranks
from .xdmf import XdmfIndex
from .walls import Walls, outside_walls

STEADY_WINDOW = 1.0   # default of time.steady_window

REORDER_EVERY = 2 * (PC_REUSE_STEPS + 1)
"""Steps between reorderings of the owned particles into cell order (``Decomposition.
migrate``): often enough for memory locality as particles mix, rarely enough for the
AMG set-up reuse (``ppe.PC_REUSE_STEPS``), which needs the rows' unknowns to stay, and a
whole number of its cycles (a set-up, then its reuses): a reordering falls on a step
that sets up anyway.  With 10 (before session 26) every tenth step set up out of turn."""

MIGRATION_DRIFT = 1.0
"""How far, in h, an owned particle may stray outside its rank's sub-box between two
migrations on several ranks; the halo is that much wider than the pair search
(``migration_drift``).  A step that may reuse the PPE's set-up
(``ppe.PressureSolver.may_reuse_next``) keeps every particle on its rank and in its
place (``Simulation._rows_stay``): a migration every step gave the rows other unknowns
every step, and the set-up was never reused on several ranks.  At the default CFL 0.25
a particle moves at most 0.25 h a step, so on several ranks a set-up serves four more
steps there, and at Taylor-Green's 0.125 all eight of ``ppe.PC_REUSE_STEPS``, before a
migration ends its reuse, as on one rank.  With 0.5 (sessions 26-31) half as many: 2D
Taylor-Green on 2 ranks at 2.5e5 set up 5 times in 18 steps against one rank's 3, the
set-up 110-118 against 53-70 ms a step with 1.0 (session 32, README, performance); the
halo is 4.5 h wide instead of 4.  Such a step also keeps the last pair search, until
particles have moved half its skin (``Neighbourhood.refresh``,
``Neighbourhood.positions``): at 0.125 h a step a search serves two steps."""

ONE_RANK_DRIFT = 0.5
"""The drift, in h, on one rank: how far a particle may be outside the periodic box before
the positions are wrapped into it (a wrap moves a particle by L under its pairs, and ends a
kept search).  One rank's migration keeps the order, so its set-up reuse does not wait for
the drift; a wider halo would only add images.  (1 h here too changed one rank's round-off
and made right-preconditioned GMRES stagnate at 3.7e-7 on Rayleigh-Taylor at dx = 1/40,
step 86, where it had converged: tests/test_two_phase.py, session 32.  A stall of the
same look, at step 67 with 0.5 h in session 35, was classical Gram-Schmidt losing
orthogonality, refined since: ppe.GMRES_REFINEMENT.)"""

DIAGNOSTIC_COLUMNS = ["step", "time", "dt", "ksp_iterations", "max_speed",
                      "kinetic_energy", "max_shift", "neighbour_rebuilds"]


def migration_drift(box, h: float, ranks: int) -> float:
    """The decomposition's drift (``MIGRATION_DRIFT`` h on several ranks, ``ONE_RANK_DRIFT``
    h on one), and no more than a periodic box leaves: its length must stay at least twice
    the halo width (case.py checks that for the pair search's width alone)."""
    drift = (MIGRATION_DRIFT if ranks > 1 else ONE_RANK_DRIFT) * h
    for axis in range(box.dim):
        if box.periodic[axis]:
            drift = min(drift, 0.5 * float(box.length[axis]) - halo_width(h))
    return max(drift, 0.0)


def lattice_chunk(comm, box, spacing: float, offset: float = 0.5) -> tuple[np.ndarray, np.ndarray]:
    """This rank's share of the initial lattice: positions and flat lattice ids.

    The lattice has round(L/dx) cells per axis (the spacing is adjusted to tile
    the box exactly) with particles at the cell centres; ranks take contiguous
    chunks of the flat index, then ``migrate`` sends them to their owners.
    """
    counts = np.maximum(1, np.rint(box.length / spacing)).astype(np.int64)
    n_total = int(np.prod(counts))
    begin = n_total * comm.rank // comm.size
    end = n_total * (comm.rank + 1) // comm.size
    ids = np.arange(begin, end, dtype=np.int64)
    index = np.stack(np.unravel_index(ids, tuple(counts)), axis=1)
    x = box.lower + (index + offset) * (box.length / counts)
    return x, ids


def effective_viscosity(phases) -> float:
    """The largest diffusivity of the viscous term (7): (mu_a + mu_b) / (2 rho_a) for a
    particle of phase a with neighbours of phase b (mu / rho = nu in one phase).  A light
    phase beside a much more viscous heavy one diffuses momentum at the pair's mean
    viscosity over its own density, far faster than either nu: the explicit step must
    resolve that (METHOD.md §4's 0.125 h^2 / nu_max with this nu_max)."""
    return max((a.viscosity + b.viscosity) / (2.0 * a.density) for a in phases for b in phases)


def lattice_spacings(case) -> np.ndarray:
    """The initial lattice's spacing along each axis (the box tiled exactly, see
    ``lattice_chunk``)."""
    box = case.box
    return box.length / np.maximum(1, np.rint(box.length / case.particles.spacing))


def lattice_cell_volume(case) -> float:
    """Volume of one cell of the initial lattice."""
    return float(np.prod(lattice_spacings(case)))


def _expression_inputs(x: np.ndarray):
    c = metrics.coordinates(x)
    return c["x"], c["y"], c["z"]


def evaluate(expr, x: np.ndarray, t: float = 0.0) -> np.ndarray:
    """A case expression at positions x (and time t); NaN/inf raise CaseError."""
    xs, ys, zs = _expression_inputs(x)
    value = expr.evaluate_finite(xs, ys, zs, t) if len(x) else np.zeros(0)
    return np.broadcast_to(np.asarray(value, dtype=np.float64), (len(x),)).copy()


def collective_initial_particles(comm, case) -> ParticleSet:
    """``initial_particles`` with a failure on any rank raised on every rank."""
    particles, message = None, None
    try:
        particles = initial_particles(comm, case)
    except CaseError as err:
        message = str(err)
    message = first_failure(comm, message)
    if message:
        raise CaseError(f"{case.path}: {message}")
    return particles


def initial_particles(comm, case) -> ParticleSet:
    """The initial lattice with the case's phases, velocity and pressure (before migration)."""
    x, ids = lattice_chunk(comm, case.box, case.particles.spacing, case.particles.lattice_offset)
    n, dim = x.shape
    phase = np.zeros(n, dtype=np.int32)
    density = np.array([ph.density for ph in case.phases])
    viscosity = np.array([ph.viscosity for ph in case.phases])
    cell_volume = lattice_cell_volume(case)
    v = np.stack([evaluate(e, x) for e in case.initial.velocity], axis=1) if n else np.zeros((0, dim))
    fields = {
        "x": x,
        "v": v,
        "p": evaluate(case.initial.pressure, x),
        "rho": density[phase],
        "mu": viscosity[phase],
        "mass": density[phase] * cell_volume,
        "phase": phase,
        "phi": np.zeros(n),
        "id": ids,
    }
    if two_phase.has_interface(case):
        _initial_interface(case, fields, cell_volume)
    return ParticleSet(fields)


def _initial_interface(case, fields: dict, cell_volume: float) -> None:
    """phi from the case's level set; phase 0 where phi < 0, else 1; rho, mu, mass by phase."""
    model = two_phase.PhaseModel.from_case(case, cell_volume)
    fields["phi"] = two_phase.initial_level_set(case, fields["x"])
    phase = two_phase.initial_phases(fields["phi"])
    fields["phase"] = phase
    fields["rho"] = model.density[phase]
    fields["mu"] = model.viscosity[phase]
    fields["mass"] = model.particle_mass[phase]


INJECT_FAULT = "MPISPH_INJECT_FAULT"
"""Fault injection (tests): ``RANK:STEP`` makes rank RANK raise InjectedFault as step STEP
begins; ``RANK:STEP:kill`` makes it SIGKILL itself there instead; ``RANK:STEP:petsc`` makes
its pressure solve fail inside PETSc (error 76) in that step, on that rank alone, as hypre's
set-up did for a blown-up two-phase run."""


class InjectedFault(RuntimeError):
    """Raised on one rank by MPISPH_INJECT_FAULT=RANK:STEP (fault-injection tests)."""


class _FailingSetUp:
    """The KSP of MPISPH_INJECT_FAULT=RANK:STEP:petsc: its set-up fails inside PETSc."""

    def __init__(self, ksp, PETSc):
        self._ksp = ksp
        self._PETSc = PETSc

    def setUp(self):
        raise self._PETSc.Error(76)

    def __getattr__(self, name):
        return getattr(self._ksp, name)


def _injected_fault() -> tuple[int, int, str] | None:
    spec = os.environ.get(INJECT_FAULT)
    if not spec:
        return None
    rank, _, rest = spec.partition(":")
    step, _, mode = rest.partition(":")
    if mode not in ("", "raise", "kill", "petsc"):
        raise CaseError(f"{INJECT_FAULT}={spec}: the mode must be 'raise', 'kill' or 'petsc'")
    return int(rank), int(step or 1), mode or "raise"


class Simulation:
    """One run of a case on a communicator: set up, step to the end, summarise."""

    def __init__(self, comm, case, outdir: str, PETSc, *, overwrite: bool = False,
                 command_line: str = "", out=sys.stdout,
                 restart: checkpoint.Checkpoint | None = None,
                 stop: checkpoint.StopRequest | None = None):
        self.comm = comm
        self.fault = _injected_fault()   # MPISPH_INJECT_FAULT, checked before any output
        # restart: continue from this checkpoint; stop: the flag the signal handlers set
        self.restart = restart
        self.checkpoints = checkpoint.Schedule(comm, case, outdir, stop, restart)
        self.case = case
        self.outdir = outdir
        self.PETSc = PETSc
        self.command_line = command_line
        self.out = out
        self.h = case.h
        self.dim = case.dimension
        self.body_force = np.asarray(case.forces.acceleration, dtype=np.float64)
        self.box = case.box
        # every non-periodic face is a wall (case.py checks): ghosts across it (walls.py)
        self.walls = Walls.from_case(case)
        self.wall_limits = self.walls.limits(self.box) if self.walls.any else None
        self.time = 0.0
        self.step = 0
        self.steady = False          # time.steady_tolerance reached
        self.steady_change = float("nan")
        self.peak_speed = 0.0        # max over the run of the largest particle speed
        self.history_probe: list[np.ndarray] = []   # rows of instability.PROBE_COLUMNS
        self.history_time: list[float] = []
        self.history_ke: list[float] = []
        self.ksp_iterations: list[int] = []
        self.fresh_setups: list[bool] = []   # each step's: its solve set up the AMG afresh
        self._dt_reference: float | None = None   # the first adaptive step (time.dt_min)
        self._stepping = False       # the step loop has begun: a failure is numerical
        self.min_distance = float("inf")     # the closest pair over the run (clustering)
        self.clustering_warned = False
        self.error_history: list[dict] = []   # analytic.history_interval
        self.timers = Timers(comm, PETSc)   # wall seconds per phase, PETSc log events
        self.metadata = checkpoint.run_metadata(comm, PETSc, case, command_line)

        # as wide as the pair search (case.py refuses a periodic box narrower than twice it)
        # and the drift a particle may stray between migrations
        drift = migration_drift(self.box, self.h, self.comm.size)
        self.decomposition = Decomposition(comm, self.box, halo_width(self.h) + drift,
                                           walls=self.walls, drift=drift,
                                           imbalance=case.decomposition.imbalance,
                                           min_width=case.particles.spacing)
        check_memory(comm, case, self._max_skin())   # refuse before allocating
        # the benchmark's inputs, checked here rather than by its metrics after the run
        self.reference = reference.read_reference(comm, case)
        if restart is None:
            particles = collective_initial_particles(comm, case)
            self.decomposition.partition(particles["x"])
            self.particles = self.decomposition.migrate(particles)
        else:
            self.particles = restart.read_particles(comm, self.decomposition)
        self.interface_height = (two_layer_interface_height(case)
                                 if _benchmark(case) == "two_layer_poiseuille" else None)
        self.n_global = global_count(comm, len(self.particles))
        self.interface = self._start_interface()

        # the solver first: bad solver options are a case error, found before any output
        solver_options = {
            "ksp_type": case.solver.ksp_type,
            "pc_type": case.solver.pc_type,
            "ksp_rtol": case.solver.rtol,
            "ksp_atol": case.solver.atol,
            "ksp_max_it": case.solver.max_it,
            **case.solver.options,
        }
        if case.solver.pc_type == "hypre":
            # the periodic PPE is singular: a direct solve on BoomerAMG's coarsest
            # level makes the preconditioner indefinite at tight tolerances
            # (CG stops with DIVERGED_INDEFINITE_PC); relaxation there does not.
            solver_options.setdefault("pc_hypre_boomeramg_relax_type_coarse", "symmetric-SOR/Jacobi")
            for name, value in boomeramg_defaults(self.dim).items():
                solver_options.setdefault(name, value)
        self.solver = PressureSolver(comm, PETSc, solver_options, null_space=self._null_space(),
                                     timers=self.timers)
        self.viscosity = None   # the implicit viscous step's solver ([viscosity])
        try:
            if self.implicit_viscosity:
                v = case.viscosity
                self.viscosity = ImplicitViscosity(comm, PETSc, {
                    "ksp_type": v.ksp_type, "pc_type": v.pc_type, "ksp_rtol": v.rtol,
                    "ksp_max_it": v.max_it, **v.options}, timers=self.timers)
            io.prepare_output_dir(comm, outdir, overwrite, restart=(
                None if restart is None else checkpoint.run_directory(restart.path)))
            self.diagnostic_columns = (DIAGNOSTIC_COLUMNS + self._viscous_columns()
                                       + self._interface_columns() + self._probe_columns())
            if restart is not None:
                self.check_diagnostics_columns(outdir)   # before the trim: a refusal keeps all
                checkpoint.trim_run(comm, outdir, restart.step)   # drop what came after it
            self.diagnostics = io.DiagnosticsWriter(comm, f"{outdir}/diagnostics.csv",
                                                    self.diagnostic_columns,
                                                    append=restart is not None)
        except BaseException:
            # a refused or unwritable output directory fails on every rank alike: the
            # solver's PETSc objects are collective, destroy them together before leaving
            self.solver.close()
            if self.viscosity is not None:
                self.viscosity.close()
            raise
        self.xdmf = (XdmfIndex(comm, outdir) if restart is None
                     else XdmfIndex.resume(comm, outdir, restart.step))
        self.neighbourhood = Neighbourhood(self.decomposition, self.h, skin=self._max_skin(),
                                           timers=self.timers)
        # every migration from here on keeps the owned particles in the search's
        # cell order (memory locality; PPE rows come out nearly sorted)
        self.decomposition.order_cell = self.neighbourhood.cell_size
        warm_up_kernels(self.dim, self.implicit_viscosity)   # the first step timed like the others
        if restart is not None:
            restart.restore(self)   # step, time, histories, counters

    @property
    def _first_step(self) -> int:
        """The step this process started from (a restart's checkpoint step, else 0)."""
        return self.restart.step if self.restart is not None else 0

    # -- set-up helpers -------------------------------------------------------
    def _null_space(self) -> bool:
        choice = self.case.solver.null_space
        if choice == "auto":
            # periodic axes and Neumann walls (a ghost's unknown is its partner's)
            # both leave rows summing to zero: the constant is always in the null space
            return True
        return choice == "constant"

    def _shift_limits(self):
        """(wall low, wall high, clearance) for clipping the shift, or None without walls."""
        if self.wall_limits is None:
            return None
        return (*self.wall_limits, self.walls.clearance)

    @property
    def _full_stress(self) -> bool:
        """The viscous term takes the whole stress's divergence (viscosity.stress =
        "full"), where it differs from eq. (7): the phases' viscosities differ."""
        return (self.case.viscosity.stress == "full"
                and len({ph.viscosity for ph in self.case.phases}) > 1)

    @functools.cached_property
    def _density_invariance(self) -> tuple[float, float] | None:
        """(alpha, n_0) of the PPE's density-invariance term, or None (solver.
        density_invariance = 0): n_0 the number density of the initial lattice."""
        alpha = self.case.solver.density_invariance
        if not alpha:
            return None
        return alpha, kernel.lattice_sum(lattice_spacings(self.case), self.h, self.dim)

    @property
    def implicit_viscosity(self) -> bool:
        """The viscous term is stepped implicitly (``viscous.py``): no viscous dt limit."""
        return self.case.viscosity.scheme == "implicit" and not self.case.flow.prescribed

    def _max_skin(self) -> float:
        # the halo is as wide as the pair search: support + the largest skin used
        return SEARCH_SKIN * self.h

    # -- time step --------------------------------------------------------------
    def n_fixed_steps(self) -> int | None:
        if self.case.time.dt is None:
            return None
        return max(1, round(self.case.time.end / self.case.time.dt))

    def fastest_wall_speed(self) -> float:
        """The largest speed of a moving wall (0 without one)."""
        return float(np.max(np.linalg.norm(self.walls.velocity, axis=-1), initial=0.0))

    def dt_limits(self, max_speed: float) -> dict[str, float]:
        """The adaptive step's limits by name: C_cfl h / v_max, 0.125 h^2 / nu_max,
        0.25 sqrt(h / |F|), METHOD.md §4, and with surface tension the capillary
        0.25 sqrt(rho_mean h^3 / (2 pi sigma)) (those that apply).

        v_max is at least the fastest wall's speed (a moving lid drives a fluid at rest).
        """
        t = self.case.time
        max_speed = max(max_speed, self.fastest_wall_speed())
        # without an interface every particle is of the first phase
        phases = self.case.phases if two_phase.has_interface(self.case) else self.case.phases[:1]
        nu_max = effective_viscosity(phases)
        limits = {}
        if max_speed > 0:
            limits["CFL"] = t.cfl * self.h / max_speed
        if nu_max > 0 and not self.implicit_viscosity:
            limits["viscous"] = t.viscous_factor * self.h ** 2 / nu_max
        force = float(np.linalg.norm(self.body_force))
        if force > 0:
            limits["body-force"] = t.force_factor * math.sqrt(self.h / force)
        sigma = self.case.surface_tension.coefficient
        if sigma > 0:
            limits["capillary"] = capillarity.capillary_dt(
                np.array([ph.density for ph in phases]), self.h, sigma, t.capillary_factor)
        return limits

    def stable_dt(self, max_speed: float) -> float:
        """The least of ``dt_limits``: C_cfl h / v_max, 0.125 h^2 / nu_max,
        0.25 sqrt(h / |F|) (METHOD.md §4) and the capillary limit."""
        limits = self.dt_limits(max_speed)
        if not limits:
            raise CaseError(f"{self.case.path}: cannot choose a time step (no flow, viscosity or force): set time.dt")
        return min(limits.values())

    def check_dt_floor(self, dt: float, max_speed: float) -> None:
        """Collective: SolverError when the adaptive step is below time.dt_min (default:
        DT_FLOOR_FRACTION times the first adaptive step), naming the step, the limit that
        set it and, for the CFL limit, the fastest particle."""
        floor = self.case.time.dt_min
        if floor is None:
            if self._dt_reference is None:
                self._dt_reference = dt
            floor = DT_FLOOR_FRACTION * self._dt_reference
        if dt >= floor:
            return
        limits = self.dt_limits(max_speed)
        name = min(limits, key=limits.get)
        where = ""
        if name == "CFL":
            speed, ident, pos = self.fastest_particle()
            where = f": particle id {ident} at ({pos}) moves at {speed:.6g}"
        source = "time.dt_min" if self.case.time.dt_min is not None else \
            f"{DT_FLOOR_FRACTION:g} x the first step {self._dt_reference:.4g}"
        raise SolverError(f"step {self.step + 1} (t = {self.time:.6g}): the time step {dt:.4g} "
                          f"is below its floor {floor:.4g} ({source}), set by the {name} "
                          f"limit{where}")

    def fastest_particle(self) -> tuple[float, int, str]:
        """Collective: (speed, id, formatted position) of the fastest particle of all ranks."""
        v = self.particles["v"]
        local = (-1.0, -1, "")
        if len(v):
            speed = np.sqrt(np.sum(v * v, axis=1))
            k = int(np.argmax(speed))
            local = (float(speed[k]), int(self.particles["id"][k]),
                     ", ".join(f"{c:.6g}" for c in self.particles["x"][k]))
        return max(self.comm.allgather(local), key=lambda item: item[0])

    def write_failure_snapshot(self, step: int) -> str:
        """Collective: the state at a numerical failure, for diagnosis; returns a note on it."""
        path = os.path.join(self.outdir, "snapshots", f"failure_step_{step:07d}.h5")
        try:
            io.write_snapshot(self.comm, path, self._snapshot_fields(), {"time": self.time, "step": step,
                                                        "dim": self.dim, "case": self.case.name})
        except Exception as exc:   # the failure report must not be lost to a second one
            return f"no failure snapshot ({type(exc).__name__})"
        return f"state written to {path}"

    def warn_ksp_growth(self, iterations: int, reused: bool = False) -> None:
        """Warn once when BoomerAMG's iteration count has doubled since the first steps.

        A solve on a reused set-up (``reused``) is not judged: its count tells how far
        the matrix moved since the set-up, not how the particles are (test case 2,
        1/40: 18-21 iterations on a hierarchy set up before particles changed phase,
        against 10-11 afresh, and the warning at step 90 said the distribution was
        degrading)."""
        history = self.ksp_iterations
        if (reused or getattr(self, "_ksp_warned", False) or len(history) < 20
                or iterations <= 10):
            return
        early = float(np.median(history[:10]))
        if iterations > 2.0 * max(early, 1.0):
            self._ksp_warned = True
            if self.comm.rank == 0:
                print(f"mpisph: warning: step {self.step}: the pressure solve took {iterations} "
                      f"KSP iterations, against {early:.0f} in the first steps: the particle "
                      f"distribution or the time step may be degrading", file=sys.stderr, flush=True)

    def warn_true_residual(self) -> None:
        """Warn once when a check of a solve's true residual found it far above the
        tolerance (``PressureSolver.true_residual_warning``; every rank has the same
        figure, rank 0 prints)."""
        if getattr(self, "_residual_warned", False):
            return
        solvers = [self.solver] + ([self.viscosity.solver] if self.viscosity is not None else [])
        for solver in solvers:
            message = solver.true_residual_warning()
            if message is not None:
                self._residual_warned = True
                if self.comm.rank == 0:
                    print(f"mpisph: warning: {message}", file=sys.stderr, flush=True)
                return

    def shift_rule(self) -> ShiftRule | None:
        """The case's shift (kind, coefficient, the longest displacement, whether the
        corrected velocity is bounded), None without shifting."""
        shifting = self.case.shifting
        if not shifting.enabled:
            return None
        limit = (shifting.max_displacement * self.case.particles.spacing
                 if shifting.max_displacement > 0 else None)
        if shifting.kind == FICKIAN:
            return ShiftRule(FICKIAN, shifting.fickian_coefficient, limit,
                             shifting.bounded_correction)
        return ShiftRule(XU, shifting.coefficient, limit, shifting.bounded_correction)

    def track_min_distance(self, report, step: int) -> None:
        """Collective: the run's minimum pair distance (from the pairs of the step's
        start, x^n: the previous step's result), and a warning on rank 0, once, when it
        falls below output.min_distance_warning dx (particle clustering, issue #9)."""
        local = report.min_distance   # inf without pairs (and in prescribed-flow steps)
        distance = global_min(self.comm, local)
        if not np.isfinite(distance):
            return
        self.min_distance = min(self.min_distance, distance)
        spacing = self.case.particles.spacing
        fraction = self.case.output.min_distance_warning
        if self.clustering_warned or not fraction or distance >= fraction * spacing:
            return
        self.clustering_warned = True
        mine = local == distance and report.closest_index >= 0
        where = self.comm.allgather((int(self.particles["id"][report.closest_index]),
                                     [float(c) for c in report.closest_position]) if mine else None)
        pid, position = next(w for w in where if w is not None)
        if self.comm.rank == 0:
            pos = ", ".join(f"{c:.6g}" for c in position)
            print(f"mpisph: warning: step {step}: particle clustering: particle id {pid} at "
                  f"({pos}) has a neighbour {distance / spacing:.3g} dx away (below "
                  f"output.min_distance_warning = {fraction:g} dx, at t = "
                  f"{self.history_time[-1]:.6g}); the shifting may be too weak or the time "
                  f"step too large", file=sys.stderr, flush=True)

    def warn_fixed_dt(self) -> None:
        """Warn once, on rank 0, when a fixed dt exceeds the stability limits (collective)."""
        dt = self.case.time.dt
        if dt is None:
            return
        try:
            limit = self.stable_dt(self.max_speed())
        except CaseError:
            return
        if dt > limit * (1 + 1e-9) and self.comm.rank == 0:
            names = "CFL/viscous/force" + ("/capillary" if self.case.surface_tension.coefficient
                                           else "")
            print(f"mpisph: warning: time.dt = {dt:.4g} exceeds the {names} limit "
                  f"{limit:.4g} (METHOD.md §4); the run may be inaccurate or unstable",
                  file=sys.stderr, flush=True)

    def _rows_stay(self) -> bool:
        """Whether this step goes without a migration, and so keeps the last pair
        search (collective; every term is the same on every rank): when the PPE may
        reuse its set-up, no owned particle is more than the drift outside its sub-box
        (``MIGRATION_DRIFT``), and the step is not one that reorders."""
        return (self.decomposition.drift > 0.0 and not self._reorders()
                and self.solver.may_reuse_next
                and self.decomposition.within_drift(self.particles["x"]))

    def _reorders(self) -> bool:
        """Whether this step's migration puts the owned particles in cell order."""
        return self.step % REORDER_EVERY == 0

    def next_dt(self, max_speed: float) -> float:
        if self.case.time.dt is not None:
            return self.case.time.dt
        dt = self.stable_dt(max_speed)
        self.check_dt_floor(dt, max_speed)
        remaining = self.case.time.end - self.time
        if dt >= remaining * (1 - 1e-12):
            return remaining
        if dt > 0.5 * remaining:
            return 0.5 * remaining     # two equal steps, never a sliver at the end
        return dt

    def finished(self) -> bool:
        t = self.case.time
        if t.max_steps and self.step >= t.max_steps:
            return True
        if self.steady:
            return True
        n = self.n_fixed_steps()
        if n is not None:
            return self.step >= n
        return self.time >= t.end * (1 - 1e-12)

    # -- measurements -----------------------------------------------------------
    def max_speed(self) -> float:
        v = self.particles["v"]
        return global_max_norm(self.comm, v)

    def kinetic_energy(self) -> float:
        v, m = self.particles["v"], self.particles["mass"]
        # |v|^2 column by column: np.sum over the short axis, bit for bit, 4x faster
        speed2 = v[:, 0] * v[:, 0]
        for axis in range(1, v.shape[1]):
            speed2 += v[:, axis] * v[:, axis]
        return global_sum(self.comm, 0.5 * np.sum(m * speed2))

    def check_finite(self) -> None:
        """Collective: stop at the first NaN/inf in any field, or particle beyond a wall,
        naming particle, position and step."""
        message = None
        for name in ("x", "v", "p"):
            a = self.particles[name]
            if np.isfinite(np.sum(a)):
                continue   # no nan or inf in it (an overflowing sum only looks closer)
            bad = ~np.isfinite(a.reshape(len(a), -1)).all(axis=1)
            if bad.any():
                k = int(np.flatnonzero(bad)[0])
                pos = ", ".join(f"{c:.6g}" for c in self.particles["x"][k])
                message = (f"non-finite {name} at step {self.step} (t = {self.time:.6g}): "
                           f"particle id {int(self.particles['id'][k])} at ({pos})")
                break
        if message is None and self.wall_limits is not None:
            out = outside_walls(self.particles["x"], *self.wall_limits)
            if len(out):
                k = int(out[0])
                pos = ", ".join(f"{c:.6g}" for c in self.particles["x"][k])
                message = (f"particle id {int(self.particles['id'][k])} left the box through a "
                           f"wall at step {self.step} (t = {self.time:.6g}): at ({pos})")
        message = first_failure(self.comm, message)
        if message:
            raise SolverError(message)

    def _check_steady(self, ke: float, dt: float) -> None:
        """time.steady_tolerance: steady once |KE(t) - KE(t - w)| / (w KE(t)) < tolerance,
        w = time.steady_window (KE(t - w): the last recorded value at or before t - w).
        Called after the step, before KE(t) is appended to the history."""
        tolerance = self.case.time.steady_tolerance
        window = self.case.time.steady_window or STEADY_WINDOW
        if not tolerance or self.time < window * (1 - 1e-12):
            return
        k = int(np.searchsorted(self.history_time, self.time - window, side="right")) - 1
        span = self.time - self.history_time[max(k, 0)]
        self.steady_change = abs(ke - self.history_ke[max(k, 0)]) / (max(ke, 1e-300) * span)
        self.steady = self.steady_change < tolerance

    # -- output -----------------------------------------------------------------
    def _snapshot_fields(self) -> dict[str, np.ndarray]:
        """The particles' fields a snapshot holds, positions in the box: a step without
        a migration leaves a particle that crossed a periodic face where it is
        (``_rows_stay``); the state keeps it so, the halo's images are made from it (a
        checkpoint too: a restart continues bitwise)."""
        fields = {k: self.particles[k] for k in ("x", "v", "p", "rho", "mass", "id", "phase", "phi")}
        fields["x"] = self.box.wrap(fields["x"])
        return fields

    def write_snapshot(self) -> None:
        fields = self._snapshot_fields()
        attrs = {"time": self.time, "step": self.step, "dim": self.dim, "case": self.case.name,
                 "run": checkpoint.snapshot_metadata(self.metadata)}
        with self.timers.phase("output"):
            io.write_snapshot(self.comm, io.snapshot_path(self.outdir, self.step), fields, attrs)
            self.xdmf.append(self.step, self.time, fields)   # rank 0 rewrites particles.xdmf

    def fraction_done(self, step: int, time: float) -> float:
        """The share of the run done at ``step``, ``time``: of whichever limit ends it
        first, the end time (or its fixed step count) or ``time.max_steps``."""
        n = self.n_fixed_steps()
        fraction = step / n if n else time / self.case.time.end
        if self.case.time.max_steps:
            fraction = max(fraction, step / self.case.time.max_steps)
        return fraction

    def progress(self, dt: float, iterations: int, started: float) -> None:
        if self.comm.rank != 0:
            return
        elapsed = wallclock.perf_counter() - started
        fraction = self.fraction_done(self.step, self.time)
        if self.restart is not None:   # this segment's share: it began at the checkpoint
            begun = self.fraction_done(self.restart.step, self.restart.time)
            fraction = (fraction - begun) / (1 - begun) if begun < 1 else 1.0
        eta = elapsed * (1 - fraction) / fraction if fraction > 0 else float("nan")
        print(f"step {self.step:7d}  t = {self.time:.6g}  dt = {dt:.3e}  ksp = {iterations:3d}  "
              f"ETA {_hms(eta)}", file=self.out, flush=True)

    # -- the loop ---------------------------------------------------------------
    def run(self) -> dict | checkpoint.Stopped:
        """Step to the end of the case; returns the summary written to summary.json,
        or ``checkpoint.Stopped`` if a signal or run.wall_limit stopped it first."""
        started = wallclock.perf_counter()
        last_progress = started
        shift = self.shift_rule()
        self.warn_fixed_dt()
        if self.restart is None:   # a restart has step 0's outputs and histories already
            self.write_snapshot()
            self.history_time.append(self.time)
            self.history_ke.append(self.kinetic_energy())
            self.peak_speed = self.max_speed()
            probe_row = self._record_probe()
            if self.interface is not None:
                self.diagnostics.write_row({"step": 0, "time": self.time,
                                            "max_speed": self.peak_speed,
                                            "kinetic_energy": self.history_ke[-1],
                                            **self._interface_diagnostics(0), **probe_row})
        self.checkpoints.start()
        n_fixed = self.n_fixed_steps()
        fault = self.fault
        self._stepping = True
        while not self.finished():
            if fault and fault[:2] == (self.comm.rank, self.step + 1):
                if fault[2] == "kill":      # a rank that dies without a word
                    os.kill(os.getpid(), signal.SIGKILL)
                if fault[2] == "petsc":     # this rank's solve fails inside PETSc
                    self.solver.ksp = _FailingSetUp(self.solver.ksp, self.PETSc)
                else:
                    raise InjectedFault(f"fault injected at step {self.step + 1}")
            failing_step = self.step + 1
            try:
                dt = self.next_dt(self.max_speed())
            except SolverError as err:   # collective: the floor is decided from global figures
                raise SolverError(f"{err}; {self.write_failure_snapshot(failing_step)}") from None
            with self.timers.phase("halo_exchange"):
                rows_stay = self._rows_stay()
                if rows_stay:
                    pass      # no migration: the PPE's rows keep their unknowns
                elif self.decomposition.needs_rebalance(len(self.particles)):
                    self.particles = self.decomposition.rebalance(self.particles)
                else:
                    self.particles = self.decomposition.migrate(
                        self.particles, reorder=self._reorders())
            p = self.particles
            constants = {"mass": p["mass"], "rho": p["rho"], "mu": p["mu"]}
            if rows_stay:
                # the same particles in the same places: the last search and its halo
                # serve on until the particles have moved half the skin since it
                # (Neighbourhood.positions searches again then, mid-step)
                self.neighbourhood.refresh(constants)
            else:
                self.neighbourhood.build(p["x"], {
                    **constants, "row": global_rows(self.comm, len(p))}, ids=p["id"])
            self._redistance_level_set()
            try:
                if self.case.flow.prescribed:
                    report = self._prescribed_step(dt, shift)
                else:
                    report = projection_step(p, self.neighbourhood, self.solver, dt, self.body_force,
                                             self.step + 1, shift, interface=self.interface,
                                             wall_limits=self._shift_limits(),
                                             gradient_correction=self.case.consistency.gradient_correction,
                                             own_density_gradient=self.case.consistency.pressure_gradient == "own_density",
                                             laplacian_correction=self.case.consistency.laplacian_correction,
                                             viscosity=self.viscosity,
                                             surface_tension=self.case.surface_tension.coefficient,
                                             full_stress=self._full_stress,
                                             density_invariance=self._density_invariance)
                self.step += 1
                self.time = self.step * dt if n_fixed is not None else self.time + dt
                self.check_finite()
            except SolverError as err:   # collective: every rank is here
                if not err.collective:   # this rank alone: no collective snapshot
                    raise
                raise SolverError(f"{err}; {self.write_failure_snapshot(failing_step)}") from None
            self.warn_ksp_growth(report.ksp_iterations, reused=self.solver.reusing)
            self.warn_true_residual()
            self.track_min_distance(report, failing_step)
            self.record_error_history(dt)
            interface_row = self._interface_diagnostics(report.phase_changes)
            self.ksp_iterations.append(report.ksp_iterations)
            self.fresh_setups.append(not self.solver.reusing)
            ke = self.kinetic_energy()
            self._check_steady(ke, dt)
            self.history_time.append(self.time)
            self.history_ke.append(ke)
            speed = self.max_speed()
            self.peak_speed = max(self.peak_speed, speed)
            probe_row = self._record_probe()
            with self.timers.phase("output"):
                self.diagnostics.write_row({
                    "step": self.step, "time": self.time, "dt": dt,
                    "ksp_iterations": report.ksp_iterations, "max_speed": speed,
                    "kinetic_energy": ke, "max_shift": report.max_shift,
                    "neighbour_rebuilds": self.neighbourhood.rebuilds,
                    **({"viscous_iterations": report.viscous_iterations}
                       if self.viscosity is not None else {}),
                    **interface_row, **probe_row,
                })
            self.timers.mark_step()   # the step's work is done; its snapshot follows
            every = self.case.output.every
            if (every and self.step % every == 0) or self.finished():
                self.write_snapshot()
            stopped = self.checkpoints.after_step(self, dt)   # collective: checkpoint, stop
            if stopped is not None:
                return stopped
            now = wallclock.perf_counter()
            if now - last_progress >= self.case.output.progress_seconds or self.finished():
                self.progress(dt, report.ksp_iterations, started)
                last_progress = now
        wall = wallclock.perf_counter() - started
        summary = finite_or_null(self.summary(wall))
        io.write_json(self.comm, f"{self.outdir}/summary.json", summary)
        return summary

    def summary(self, wall: float) -> dict:
        its = np.array(self.ksp_iterations or [0])
        return {
            "case": self.case.name,
            "ranks": self.comm.size,
            "particles": self.n_global,
            "steps": self.step,
            "time": self.time,
            "wall_seconds": wall,
            "particle_steps_per_second": (self.n_global * (self.step - self._first_step) / wall
                                          if wall > 0 else 0.0),
            "wall_seconds_all_segments": self.checkpoints.wall_seconds(),
            "restarts": self.checkpoints.restarts,
            "run": self.metadata,
            "ksp_iterations_mean": float(its.mean()),
            "ksp_iterations_max": int(its.max()),
            # ||b - A p|| / ||b|| every ppe.TRUE_RESIDUAL_EVERY solves, the largest
            "ksp_true_residual_max": self.solver.true_residual_max,
            # seconds per phase (timing.PHASES, plus "other"), the maximum over ranks
            "time_breakdown": max_over_ranks(self.comm, self.timers.totals(wall)),
            "metrics": self.metrics(),
            "command_line": self.command_line,
            "case_settings": self.case.raw,
        }

    def time_dependent_errors(self) -> dict:
        """Collective: the errors against a time-dependent exact solution at self.time:
        velocity vs analytic.velocity, and the Poiseuille profile."""
        analytic = self.case.analytic
        out: dict = {}
        if analytic is None:
            return out
        if analytic.kind in TIME_DEPENDENT_BENCHMARKS:
            out.update(BENCHMARKS[analytic.kind](self))
        if analytic.velocity is not None:
            out.update(metrics.velocity_errors(self.comm, self.particles["x"], self.particles["v"],
                                               analytic.velocity, self.time))
        if analytic.pressure is not None:
            p = self.particles
            out.update(metrics.pressure_errors(self.comm, p["p"], evaluate(analytic.pressure, p["x"], self.time),
                                               p["mass"] / p["rho"]))
        return out

    def record_error_history(self, dt: float) -> None:
        """Collective: after a step that took t past a multiple of analytic.history_interval,
        append {time, errors} to the error history (summary.json metrics.error_history)."""
        analytic = self.case.analytic
        interval = analytic.history_interval if analytic is not None else None
        if not interval:
            return
        slack = 1e-9 * interval   # t = k interval reached by round-off from below
        if math.floor((self.time + slack) / interval) > math.floor((self.time - dt + slack) / interval):
            self.error_history.append({"time": self.time, **self.time_dependent_errors()})

    def metrics(self) -> dict:
        analytic = self.case.analytic
        out: dict = {}
        if np.isfinite(self.min_distance):
            # over the start of every step: from the initial state to the one before the last
            out["min_distance_over_dx"] = self.min_distance / self.case.particles.spacing
        if self.interface is not None:
            out.update(self._interface_metrics())
        if analytic is None:
            return out
        if analytic.kind is not None and analytic.kind not in TIME_DEPENDENT_BENCHMARKS:
            out.update(BENCHMARKS[analytic.kind](self))
        out.update(self.time_dependent_errors())
        if analytic.history_interval:
            out["error_history"] = self.error_history
        if analytic.decay_rate is not None:
            exact = float(evaluate(analytic.decay_rate, np.zeros((1, self.dim)))[0])
            measured = metrics.decay_rate(np.array(self.history_time), np.array(self.history_ke))
            out["decay_rate_measured"] = measured
            out["decay_rate_exact"] = exact
            out["decay_rate_relative_error"] = abs(measured - exact) / abs(exact) if exact else float("nan")
        return out

    # -- two-phase interface and prescribed flow (issue #4) ------------------------
    def _start_interface(self) -> two_phase.PhaseModel | None:
        """Collective: the phase model with M_P and N_P(0) fixed; v = the prescribed field."""
        if self.case.flow.prescribed and self.restart is None:
            self.particles["v"] = self._prescribed_velocity(self.particles["x"], self.time)
        self.history_volume: list[np.ndarray] = []
        self.history_area: list[tuple[int, np.ndarray]] = []
        self.phase_changes_total = 0
        if not two_phase.has_interface(self.case):
            return None
        model = two_phase.PhaseModel.from_case(self.case, lattice_cell_volume(self.case))
        model.start(self.comm, self.particles["phase"], self.particles["mass"])
        if self.restart is None:
            self._check_phases_filled(model.initial_counts)
        self.phase_counts = model.initial_counts.copy()
        return model

    def _check_phases_filled(self, counts: np.ndarray) -> None:
        """CaseError (every rank: the counts are global) when the initial interface leaves
        a phase without particles: its volume and mass are zero, and every per-phase
        figure divides by them."""
        where = _interface_source(self.case)
        for k, count in enumerate(counts):
            if count == 0:
                name = self.case.phases[k].name
                side = "phi < 0" if k == 0 else "phi >= 0"
                raise CaseError(f"{where}: no particle of phase {k} ({name}, where {side}) at "
                                f"t = 0: the initial interface must leave particles in both phases")

    def _probe_module(self):
        """The module whose ``probe`` records a row a step (``instability`` for
        Rayleigh-Taylor, ``dam_break``, ``rising_bubble``), or None."""
        return {"rayleigh_taylor": instability, "dam_break": dam_break,
                "rising_bubble": rising_bubble}.get(_benchmark(self.case))

    def _record_probe(self) -> dict:
        """Collective: append this step's probe row (Rayleigh-Taylor, dam-break and
        rising-bubble cases); returns its columns for diagnostics.csv ({} otherwise; a
        quantity not measured this step, NaN in the row, is left empty)."""
        module = self._probe_module()
        if module is None or self.interface is None:
            return {}
        p = self.particles
        if module is dam_break:
            row = dam_break.probe(self.comm, p["x"], p["phase"],
                                  int(np.argmax(self.interface.density)),
                                  self.case.particles.spacing, self.time)
        elif module is rising_bubble:
            row = rising_bubble.probe(self.comm, self.decomposition, p, self.h,
                                      int(np.argmin(self.interface.density)), self.time,
                                      shape=self.area_step())
        else:
            light = int(np.argmin(self.interface.density))
            row = instability.probe(self.comm, p["x"], p["v"], p["mass"] / p["rho"], p["phase"],
                                    light, self.box.lower, self.box.length, self.time)
        self.history_probe.append(row)
        return dict(zip(module.PROBE_COLUMNS[1:],
                        (float(r) if np.isfinite(r) else None for r in row[1:])))

    def _probe_columns(self) -> list[str]:
        """diagnostics.csv columns of ``_record_probe`` (after the interface columns)."""
        module = self._probe_module()
        if module is None or not two_phase.has_interface(self.case):
            return []
        return list(module.PROBE_COLUMNS[1:])

    def check_diagnostics_columns(self, outdir: str) -> None:
        """Collective: CaseError on every rank if ``outdir``'s diagnostics.csv has other
        columns than this case writes (a restart under another viscosity.scheme,
        analytic.kind or interface), found before the restart touches ``outdir``."""
        path = os.path.join(outdir, "diagnostics.csv")
        refusal = self.comm.bcast(io.diagnostics_refusal(path, self.diagnostic_columns)
                                  if self.comm.rank == 0 else None, root=0)
        if refusal is not None:
            raise CaseError(refusal)

    def _viscous_columns(self) -> list[str]:
        """diagnostics.csv's column of the implicit viscous step (after the fixed ones)."""
        return ["viscous_iterations"] if self.implicit_viscosity else []

    def _interface_columns(self) -> list[str]:
        if not two_phase.has_interface(self.case):
            return []
        names = [ph.name for ph in self.case.phases]
        return (["phase_changes"] + [f"count_{n}" for n in names]
                + [f"volume_{n}" for n in names] + [f"area_{n}" for n in names])

    def _prescribed_velocity(self, x: np.ndarray, t: float) -> np.ndarray:
        """Collective: flow.velocity at (x, t).  NaN/inf on any rank stops every rank: a
        CaseError before the run starts, a SolverError naming the step once it runs."""
        v, message = np.zeros((len(x), self.dim)), None
        if len(x):
            try:
                v = np.stack([evaluate(e, x, t) for e in self.case.flow.velocity], axis=1)
            except CaseError as err:
                message = str(err)
        message = first_failure(self.comm, message)
        if message is None:
            return v
        if self._stepping:
            raise SolverError(f"step {self.step + 1}: {message}")
        raise CaseError(message)

    def _prescribed_step(self, dt: float, shift: float | None):
        """One RK4 step in flow.velocity, reversed (u -> -u) after step flow.reverse_at."""
        reverse_at = self.case.flow.reverse_at
        sign = -1.0 if reverse_at and self.step + 1 > reverse_at else 1.0
        self.neighbourhood.step = self.step + 1          # for its failure messages
        return prescribed_step(self.particles, self.neighbourhood, self._prescribed_velocity,
                               self.time, dt, sign, shift, interface=self.interface,
                               wall_limits=self._shift_limits())

    def area_step(self) -> bool:
        """Whether this step measures the phases' geometry (the areas, a bubble's
        circularity): the first and last steps and every interface.area_every."""
        every = self.case.interface.area_every
        return self.step == 0 or self.finished() or bool(every and self.step % every == 0)

    def _redistance_level_set(self) -> None:
        """Collective, at the start of every surface_tension.redistance_every-th step
        (after the neighbour search, at x^n): the level set made a distance to the
        interface beyond surface_tension.redistance_keep h of it
        (``redistance.far_field_redistanced``); the phases stay as they are."""
        settings = self.case.surface_tension
        every = settings.redistance_every
        if not every or (self.step + 1) % every:
            return
        p, nb = self.particles, self.neighbourhood
        x_all = nb.positions(p["x"])   # first: it may search again, with a new halo
        phi_all = nb.with_halo(p["phi"])
        with self.timers.phase("shifting"):
            p["phi"] = redistance.far_field_redistanced(
                self.comm, nb.pairs, x_all, phi_all, len(p), self.h,
                self.decomposition.box, settings.redistance_keep)

    def _interface_diagnostics(self, phase_changes: int) -> dict:
        """Collective: end-of-step phase bookkeeping (eq. 25) and the per-phase columns.

        Called once per step (and at step 0) on every rank; {} without an interface.
        """
        model = self.interface
        if model is None:
            return {}
        p = self.particles
        if self.step > 0:
            self.phase_counts, changed = two_phase.redistribute_masses(self.comm, p, model,
                                                                        phase_changes)
            self.phase_changes_total += changed
        else:
            changed = 0
        volumes = global_sum(self.comm, two_phase.phase_volumes(p["mass"], p["rho"], p["phase"]))
        self.history_volume.append(np.asarray(volumes))
        row = {"phase_changes": changed}
        areas = None
        if self.area_step():
            with self.timers.phase("output"):   # a diagnostic, like the snapshots
                areas = two_phase.colour_areas(self.comm, self.decomposition, p, self.h,
                                               self.case.particles.spacing,
                                               self.case.interface.area_refinement)
            self.history_area.append((self.step, np.asarray(areas)))
        for k, name in enumerate(model.names):
            row[f"count_{name}"] = int(self.phase_counts[k])
            row[f"volume_{name}"] = float(volumes[k])
            row[f"area_{name}"] = float(areas[k]) if areas is not None else None
        return row

    def _interface_metrics(self) -> dict:
        """Collective: the interface figures of summary.json.

        misclassified_fraction (reversed flows run to step 2 flow.reverse_at only:
        the exact final state is the initial one) counts particles whose phase
        differs from the initial level set's at their final position; area_error compares phase 0's geometric
        area at the end with the same measure at step 0 (area_error_level_set:
        with the area of {phi_0 < 0} on the same grid); max_volume_deviation is
        max_t |V_n(t) - 1| of eq. (24), V = sum m/rho.
        """
        model = self.interface
        names = model.names
        out: dict = {}
        level_set = functools.partial(two_phase.initial_level_set, self.case)
        if self.case.flow.reverse_at and self.step == 2 * self.case.flow.reverse_at:
            out["misclassified_fraction"] = two_phase.misclassified_fraction(
                self.comm, self.particles["x"], self.particles["phase"], level_set, self.box)
        volumes = np.array(self.history_volume)
        deviation = np.max(np.abs(volumes / volumes[0] - 1.0), axis=0)
        out["max_volume_deviation"] = float(deviation[0])
        for k, name in enumerate(names):
            out[f"max_volume_deviation_{name}"] = float(deviation[k])
            out[f"volume_final_{name}"] = float(volumes[-1, k] / volumes[0, k])
        if self.history_area:
            first, last = self.history_area[0][1], self.history_area[-1][1]
            reference = two_phase.level_set_area(self.comm, self.decomposition, level_set,
                                                 self.case.particles.spacing,
                                                 self.case.interface.area_refinement)
            out["area_initial"] = float(first[0])
            out["area_final"] = float(last[0])
            out["area_level_set"] = reference
            out["area_error"] = abs(last[0] - first[0]) / first[0] if first[0] else float("nan")
            out["area_error_level_set"] = abs(last[0] - reference) / reference if reference else float("nan")
        out["phase_changes_total"] = int(self.phase_changes_total)
        for k, name in enumerate(names):
            out[f"count_final_{name}"] = int(self.phase_counts[k])
        return out

    def close(self) -> None:
        """Destroy PETSc objects and close writers (collective)."""
        self.solver.close()
        if self.viscosity is not None:
            self.viscosity.close()
        self.diagnostics.close()

    def __enter__(self):
        return self

    def __exit__(self, exc_type, exc, tb):
        try:
            if exc is not None and not (isinstance(exc, MpisphError) and exc.collective):
                # this rank alone failed (the run is about to be aborted): destroying the
                # PETSc objects is collective and could wait for the others for ever
                self.diagnostics.close()
                return
            self.close()
        except OutputError:
            if exc is None:
                raise   # else the error unwinding is the one to report, not the close's


def _poiseuille_metrics(sim: "Simulation") -> dict:
    """Plates normal to y (the wall axis) or, in 3D with walls on the z faces too, a duct;
    force along x: metrics.poiseuille_errors."""
    box, phase = sim.box, sim.case.phases[0]
    duct = box.dim == 3 and not box.periodic[2]
    return metrics.poiseuille_errors(sim.comm, sim.particles["x"], sim.particles["v"], sim.time,
                                     float(sim.body_force[0]), phase.viscosity / phase.density,
                                     np.asarray(box.lower, dtype=float),
                                     np.asarray(box.length, dtype=float), duct=duct)


def _benchmark(case) -> str | None:
    """analytic.kind, or None."""
    return case.analytic.kind if case.analytic is not None else None


def _cavity_metrics(sim: "Simulation") -> dict:
    """Centreline deviations from analytic.reference (Ghia et al. 1982), Shepard-interpolated."""
    x, v, volume = _with_wall_ghosts(sim)
    out = metrics.cavity_errors(sim.comm, x, v, volume, sim.h, sim.reference,
                                sim.box.lower, sim.box.length)
    out["steady_relative_change"] = sim.steady_change
    out["steady"] = bool(sim.steady)
    return out


def _with_wall_ghosts(sim: "Simulation") -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Owned x, v, V plus the wall ghosts whose position this rank owns (collective), so
    that an interpolation near a wall sees the ghosts and counts each one once."""
    p = sim.particles
    volume = p["mass"] / p["rho"]
    halo = sim.decomposition.build_halo(p["x"])
    gx = halo.exchange_positions(p["x"])
    gv = halo.exchange_velocity(p["v"])
    gvol = halo.exchange(volume)
    mine = np.zeros(len(gx), dtype=bool)
    if sim.wall_limits is not None and len(gx):
        mine[outside_walls(gx, *sim.wall_limits)] = True
        mine &= sim.decomposition.owner_of(gx) == sim.comm.rank
    return (np.concatenate((p["x"], gx[mine])), np.concatenate((p["v"], gv[mine])),
            np.concatenate((volume, gvol[mine])))


def _hydrostatic_metrics(sim: "Simulation") -> dict:
    """A fluid at rest under gravity: the largest speed over the run over sqrt(|F| H),
    H the box height along the force (the pressure errors come from analytic.pressure)."""
    force = sim.body_force   # non-zero: case.py checks
    axis = int(np.argmax(np.abs(force)))
    scale = math.sqrt(float(np.linalg.norm(force)) * float(sim.box.length[axis]))
    return {"max_speed_over_run": sim.peak_speed, "max_speed_over_run_relative": sim.peak_speed / scale}


def _interface_source(case) -> str:
    """Where the initial interface comes from, for messages: "FILE: interface.level_set"
    or "--set: interface.level_set" (the expression's own label), or the points key."""
    if case.interface.level_set is not None:
        return case.interface.level_set.where
    return f"{case.path}: interface.points"


def two_layer_interface_height(case) -> float:
    """Where the initial level set crosses zero on the channel's mid-line x = const, above
    the lower plate; CaseError (before the first step) unless the first phase lies below
    one interface (analytic.kind = "two_layer_poiseuille", case.py checks the rest)."""
    box = case.box
    y = np.linspace(box.lower[1], box.upper[1], 100001)
    line = np.zeros((len(y), case.dimension))
    line[:] = box.lower + 0.5 * box.length
    line[:, 1] = y
    phi = two_phase.initial_level_set(case, line)
    crossing = np.flatnonzero(np.diff(phi < 0))
    if len(crossing) != 1 or phi[0] >= 0:
        raise CaseError(f"{_interface_source(case)}: analytic.kind = \"two_layer_poiseuille\" "
                        "needs the first phase below one flat interface (phi < 0 at the lower "
                        "plate)")
    k = int(crossing[0])
    return float(y[k] - phi[k] * (y[k + 1] - y[k]) / (phi[k + 1] - phi[k])) - box.lower[1]


def _two_layer_poiseuille_metrics(sim: "Simulation") -> dict:
    """Two layers between plates normal to y, force along x: the profile error against
    metrics.two_layer_poiseuille_velocity, the interface height where the initial level
    set crosses zero on the channel's mid-line x = const."""
    case, box = sim.case, sim.box
    height = sim.interface_height
    lower, upper = case.phases
    exact = metrics.two_layer_poiseuille_velocity(
        sim.particles["x"][:, 1] - box.lower[1], float(sim.body_force[0]), float(box.length[1]),
        height, (lower.viscosity, upper.viscosity), (lower.density, upper.density))
    out = metrics.profile_errors(sim.comm, sim.particles["x"], sim.particles["v"], exact,
                                 "two_layer_poiseuille")
    out["interface_height"] = height
    out["steady_relative_change"] = sim.steady_change
    out["steady"] = bool(sim.steady)
    return out


def _rayleigh_taylor_metrics(sim: "Simulation") -> dict:
    """Tips at t = 1, 2, ... and at the end, per-phase area errors and, with
    analytic.growth_fit_start/end, the fitted growth rate of the fundamental mode against
    instability.linear_growth_rate (equal kinematic viscosities; A, g, k from the case)."""
    case, box = sim.case, sim.box
    history = np.array(sim.history_probe)   # from step 0: case.py checks the interface
    out = instability.tips_at(history, range(1, int(math.floor(sim.time + 1e-9)) + 1))
    out["bubble_tip_final"], out["spike_tip_final"] = float(history[-1, 1]), float(history[-1, 2])
    out["history_time"] = history[:, 0].tolist()
    out["history_bubble_tip"] = history[:, 1].tolist()
    out["history_spike_tip"] = history[:, 2].tolist()
    if sim.history_area:
        first, last = sim.history_area[0][1], sim.history_area[-1][1]
        for k, name in enumerate(sim.interface.names):
            out[f"area_error_{name}"] = float(abs(last[k] - first[k]) / first[k]) if first[k] else float("nan")
    analytic = case.analytic
    if analytic.growth_fit_start is not None and analytic.growth_fit_end is not None:
        window = (history[:, 0] >= analytic.growth_fit_start) & (history[:, 0] <= analytic.growth_fit_end)
        measured = instability.fit_growth_rate(history[window, 0], history[window, 3])
        density, viscosity = sim.interface.density, sim.interface.viscosity
        heavy, light = float(density.max()), float(density.min())
        nu = viscosity / density
        gravity = float(np.linalg.norm(sim.body_force))
        wavenumber = 2.0 * math.pi / float(box.length[0])
        depth = 0.5 * float(box.length[-1])   # the interface at mid-height
        theory = (instability.linear_growth_rate((heavy - light) / (heavy + light), gravity,
                                                 wavenumber, float(nu.mean()), depth)
                  if np.allclose(nu, nu[0]) else float("nan"))
        out["growth_rate_measured"] = measured
        out["growth_rate_linear_theory"] = theory
        out["growth_rate_relative_error"] = abs(measured - theory) / theory if theory else float("nan")
    return out


def _dam_break_metrics(sim: "Simulation") -> dict:
    """The front over time (``dam_break.probe``) and, against analytic.reference (T, Z
    rows: Martin & Moyce 1952), Z and its relative error at each reference T the run
    covers; a, the column's width, is the front at t = 0, g the body force's size."""
    case = sim.case
    history = np.array(sim.history_probe)   # from step 0: case.py checks the interface
    lower = float(sim.box.lower[0])
    width = float(history[0, 1]) - lower
    gravity = float(np.linalg.norm(sim.body_force))
    out = {"column_width": width, "front_final": float(history[-1, 1]),
           "history_time": history[:, 0].tolist(), "history_front": history[:, 1].tolist()}
    if sim.reference is not None:
        reference = np.column_stack((sim.reference["T"], sim.reference["Z"]))
        out.update(dam_break.front_errors(history, reference, width, gravity, lower,
                                          float(sim.box.upper[0]), case.particles.spacing))
    return out


def _rising_bubble_metrics(sim: "Simulation") -> dict:
    """The benchmark quantities of Hysing et al. (2009) from the probe's history
    (``rising_bubble.benchmark_figures``) with their errors against the first row of
    analytic.reference, and the histories themselves (the circularity where measured)."""
    history = np.array(sim.history_probe)   # from step 0: case.py checks the interface
    out = rising_bubble.benchmark_figures(history)
    if sim.reference is not None:
        if "rise_velocity_max2" in sim.reference:   # test case 2's second peak
            out["rise_velocity_max2"], out["time_rise_velocity_max2"] = (
                rising_bubble.second_maximum(history[:, 0], history[:, 2],
                                             float(sim.reference["time_rise_velocity_max2"][0])))
        out.update(rising_bubble.reference_errors(out, sim.reference))
    measured = np.isfinite(history[:, 3])
    out["history_time"] = history[:, 0].tolist()
    out["history_centroid"] = history[:, 1].tolist()
    out["history_rise_velocity"] = history[:, 2].tolist()
    out["history_circularity_time"] = history[measured, 0].tolist()
    out["history_circularity"] = history[measured, 3].tolist()
    return out


BENCHMARKS = {"poiseuille": _poiseuille_metrics, "lid_driven_cavity": _cavity_metrics,
              "hydrostatic": _hydrostatic_metrics,
              "two_layer_poiseuille": _two_layer_poiseuille_metrics,
              "rayleigh_taylor": _rayleigh_taylor_metrics, "dam_break": _dam_break_metrics,
              "rising_bubble": _rising_bubble_metrics}
"""analytic.kind -> the function of the Simulation giving its summary metrics (collective)."""

TIME_DEPENDENT_BENCHMARKS = {"poiseuille"}
"""Benchmarks with an exact solution at every t: also in metrics.error_history."""


def finite_or_null(value):
    """``value`` with each NaN or infinite float replaced by None: summary.json is strict
    JSON (null), where json.dumps would write NaN or Infinity that JSON readers refuse.
    A non-finite metric has no value (e.g. a relative error against an exact zero)."""
    if isinstance(value, (float, np.floating)):
        return float(value) if math.isfinite(value) else None
    if isinstance(value, dict):
        return {key: finite_or_null(item) for key, item in value.items()}
    if isinstance(value, (list, tuple, np.ndarray)):
        return [finite_or_null(item) for item in value]
    return value


def _hms(seconds: float) -> str:
    if not math.isfinite(seconds):
        return "--:--:--"
    s = int(round(seconds))
    return f"{s // 3600:d}:{s % 3600 // 60:02d}:{s % 60:02d}"
