"""The pressure Poisson equation (eq. 12) as one PETSc MPIAIJ matrix, solved by KSP.

Each rank assembles the rows of its owned particles, with global column
numbers (halo copies carry their owner's row), straight from the pair arrays
into CSR, which PETSc takes as it is (``createAIJWithArrays``: on one rank the
arrays become the matrix's storage, no copy; on several they are first split
into PETSc's diagonal and off-diagonal blocks, which PETSc then keeps as they
are).  The KSP (hypre BoomerAMG by default) is created once per run and reused;
a new matrix is made each step because particles move and the sparsity
changes.  The preconditioner (the AMG hierarchy) built for one step's matrix is
reused for up to ``PC_REUSE_STEPS`` more steps while the rows name the same
particles (between reorderings; on several ranks the simulation does not migrate
on such steps, ``simulation.MIGRATION_DRIFT``): the hierarchy of a step ago
still preconditions CG well, as the particles move a fraction of their spacing
per step; CG itself always iterates on the current matrix to the same
tolerance, by default on the true residual (``PressureSolver``).
"""
from __future__ import annotations

import math
import time
from typing import NamedTuple

import numpy as np

from .errors import CaseError, SolverError
from . import _compiled
from .kernel import SUPPORT, normalisation as kernel_normalisation
from .operators import (ETA2_FACTOR, CompactGeometry, PairGeometry, geometry_buffers,
                        support_cutoff)
from .scratch import Scratch, array as scratch_array
from .timing import Timers


class SplitCSR(NamedTuple):
    """CSR rows split into PETSc's MPIAIJ blocks: ``diagonal`` (the columns of this
    rank's rows, numbered from its first row) and ``off_diagonal`` (global columns),
    each (indptr, indices, values)."""

    diagonal: tuple[np.ndarray, np.ndarray, np.ndarray]
    off_diagonal: tuple[np.ndarray, np.ndarray, np.ndarray]


def density_invariance_source(number_density: np.ndarray, reference: float, alpha: float,
                              dt: float) -> np.ndarray:
    """The density-invariance term of the PPE's right-hand side (not in the paper): the
    stabilised PPE of Asai, Aly, Sonoda & Sakai (2012), J. Appl. Math. 2012:139583, in
    the form of (12), div((1/rho) grad p) = (1/dt) div v* + alpha (1 - n_i / n_0) / dt^2, with
    n_i = sum_j W_ij the particle's number density and n_0 the initial lattice's
    (``kernel.lattice_sum``).  The projected velocity then converges, div v = -alpha
    (1 - n_i/n_0)/dt, where particles are sparse and spreads where they crowd: the number
    density relaxes to n_0 over dt / alpha instead of drifting.  Returned as the term of
    b in A p = b (A = -L): alpha (n_i / n_0 - 1) / dt^2."""
    return (alpha / (dt * dt)) * (number_density / reference - 1.0)


def scale_rows(rows, scale: np.ndarray) -> None:
    """Multiply each row i of CSR ``rows`` ((indptr, indices, values) or ``SplitCSR``)
    by ``scale[i]``, in place.

    Two phases: after masses are redistributed (eq. 25) V_j = m_j / rho_j differs
    between the particles, and A_ij = V_j s_ij (s symmetric, eq. 8) is not symmetric;
    its transpose's null vector is then V, not the constant, and a right-hand side with
    its mean removed is not in A's range.  GMRES with BoomerAMG then stops on its
    preconditioned residual with the true one far above the tolerance (9e-6 of b in L2
    at a 1.3% jump in V, 2e-4 at 30%, against 1e-10 asked: tests/test_ppe.py).  Row i
    times V_i makes the matrix symmetric, V_i V_j s_ij, with the constant null space on
    both sides: the same solution, which CG or GMRES reach to the tolerance."""
    blocks = (rows.diagonal, rows.off_diagonal) if isinstance(rows, SplitCSR) else (rows,)
    for indptr, _, values in blocks:
        values *= np.repeat(scale, np.diff(indptr))


def assemble_csr(g: PairGeometry, coefficients: np.ndarray, row_of: np.ndarray,
                 first_row: int, n_owned_columns: int | None = None):
    """CSR rows of A = -L (L the Laplacian of eq. 8) for the owned particles.

    (A p)_i = sum_j c_ij (p_i - p_j): diagonal sum_j c_ij, off-diagonal -c_ij at
    column ``row_of[j]``.  Entries falling on the same column (a periodic image
    of a neighbour, or of i itself in a tiny box) are summed.  Columns are
    sorted within each row, as PETSc's sequential AIJ requires.  Compiled for a
    ``CompactGeometry`` (one pass, an insertion sort per row).  With
    ``n_owned_columns`` (this rank's row count, on several ranks) the rows come
    split (``SplitCSR``), in the same pass for a ``CompactGeometry``.  (The step
    builds its rows with ``assemble_system``, in one pass with the geometry.)
    """
    if isinstance(g, CompactGeometry):
        args = (g.row_start, g.j, np.ascontiguousarray(coefficients),
                np.ascontiguousarray(row_of, dtype=np.int64), int(first_row))
        n, capacity = g.n_owned, len(g.j) + g.n_owned
        if n_owned_columns is None:
            return _compiled.assemble_csr(*args, np.empty(n + 1, np.int32),
                                          np.empty(capacity, np.int32), np.empty(capacity))
        d_ptr, d_col, d_val, o_ptr, o_col, o_val = _compiled.assemble_split_csr(
            *args, int(n_owned_columns), np.empty(n + 1, np.int32),
            np.empty(capacity, np.int32), np.empty(capacity), np.empty(n + 1, np.int32),
            np.empty(capacity, np.int32), np.empty(capacity))
        return SplitCSR((d_ptr, d_col, d_val), (o_ptr, o_col, o_val))
    csr = _numpy_csr(g, coefficients, row_of, first_row)
    return csr if n_owned_columns is None else split(csr, first_row, n_owned_columns)


def split(csr: tuple[np.ndarray, np.ndarray, np.ndarray], first_row: int,
          n_owned_columns: int) -> SplitCSR:
    """Sorted CSR rows split into PETSc's MPIAIJ blocks (one compiled pass)."""
    d_ptr, d_col, d_val, o_ptr, o_col, o_val = _compiled.split_csr(
        *csr, int(first_row), int(n_owned_columns))
    return SplitCSR((d_ptr, d_col, d_val), (o_ptr, o_col, o_val))


def _numpy_csr(g: PairGeometry, coefficients: np.ndarray, row_of: np.ndarray,
               first_row: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``assemble_csr`` in numpy (the reference of the compiled pass)."""
    n = g.n_owned
    owned_rows = np.arange(n, dtype=np.int64)
    rows = np.concatenate((g.i, owned_rows))
    cols = np.concatenate((row_of[g.j], first_row + owned_rows))
    vals = np.concatenate((-coefficients, g.sum_over_j(coefficients)))
    n_global_cols = int(max(cols.max(initial=0), first_row + n)) + 1
    key = rows * n_global_cols + cols
    order = np.argsort(key, kind="stable")
    key = key[order]
    first = np.concatenate(([True], key[1:] != key[:-1]))
    if first.all():
        # no entry to merge (every box wider than twice the support): the
        # sorted entries as they are, without the reduction and key decoding
        values = vals[order]
        row_idx = rows[order]
        indices = cols[order].astype(np.int32)
    else:
        starts = np.flatnonzero(first)
        values = np.add.reduceat(vals[order], starts)
        unique_key = key[starts]
        row_idx = unique_key // n_global_cols
        indices = (unique_key % n_global_cols).astype(np.int32)
    indptr = np.zeros(n + 1, dtype=np.int32)
    np.cumsum(np.bincount(row_idx, minlength=n), out=indptr[1:])
    return indptr, indices, values


def preconditioner_csr(g: PairGeometry, coefficients: np.ndarray, row_of: np.ndarray,
                       first_row: int, cutoff: float, n_owned_columns: int | None = None):
    """CSR rows of the matrix BoomerAMG is set up on: ``assemble_csr`` of the pairs
    closer than ``cutoff`` alone, the Laplacian (8) of a shorter-range stencil
    (rows still sum to zero; symmetric, as r_ij < cutoff is).  A particle with no
    pair that close keeps a diagonal row, of the sum over all its pairs, so the
    matrix stays nonsingular and symmetric.  Split like ``assemble_csr`` with
    ``n_owned_columns``.  See ``PC_SUPPORT``."""
    if isinstance(g, CompactGeometry):
        n, m = g.n_owned, len(g.j)
        row_start, j, c = _compiled.pairs_within(
            g.x, g.row_start, g.j, np.ascontiguousarray(coefficients), float(cutoff),
            np.empty(n + 1, np.int64), np.empty(m, np.int32), np.empty(m))
        near = CompactGeometry(g.x, row_start, j, np.zeros(0), g.h)
        csr = assemble_csr(near, c, row_of, first_row, n_owned_columns)
        lonely = np.flatnonzero(np.diff(row_start) == 0)
    else:
        near = g.r < cutoff
        sub = PairGeometry(g.i[near], g.j[near], g.dx[near], g.r[near], g.grad_w[near],
                           g.n_owned, g.h, g.dim)
        csr = assemble_csr(sub, coefficients[near], row_of, first_row, n_owned_columns)
        lonely = np.flatnonzero(np.bincount(sub.i, minlength=g.n_owned) == 0)
    if len(lonely):
        # their one entry is the diagonal (0, in the diagonal block when split): the
        # sum of all the row's c_ij instead
        indptr, _, values = csr.diagonal if isinstance(csr, SplitCSR) else csr
        values[indptr[lonely]] = g.sum_over_j(coefficients)[lonely]
    return csr


class PressureSystem(NamedTuple):
    """What ``assemble_system`` builds in its one pass."""

    geometry: CompactGeometry       # the pair geometry at the positions given
    coefficients: np.ndarray | None # eq. (8)'s c_ij of its pairs (None: not kept)
    matrix: object                  # A's rows: (indptr, indices, values) or SplitCSR
    preconditioner: object          # the preconditioner's rows, the same way, or None
    divergence: np.ndarray | None   # div v on the geometry (None: no velocity given)


def assemble_system(pairs, x: np.ndarray, h: float, volume: np.ndarray, rho: np.ndarray,
                    row_of: np.ndarray, first_row: int, n_owned_columns: int | None = None,
                    pc_cutoff: float | None = None, scratch: Scratch | None = None,
                    rows_in_scratch: bool = True, keep_coefficients: bool = True,
                    velocity: np.ndarray | None = None) -> PressureSystem:
    """Eq. (12)'s system at positions ``x`` from the search ``pairs``, in one compiled
    pass (``_compiled.ppe_rows``): the geometry, coefficients, A's rows and the
    preconditioner's rows that ``pair_geometry``, ``pressure_laplacian_coefficients``,
    ``assemble_csr`` and ``preconditioner_csr`` give, bit for bit, without their three
    further passes over the pairs, and with ``velocity`` (owned + halo) its divergence
    (``operators.divergence`` on that geometry, uncorrected).

    Rows split (``SplitCSR``) with ``n_owned_columns``; preconditioner rows with
    ``pc_cutoff`` (a distance).  With ``scratch`` the geometry is written into its
    arrays (those of ``pair_geometry``), and with ``rows_in_scratch`` the rows too
    (those of ``assemble_csr``: the matrices made of the last ones must be gone).
    Without ``keep_coefficients`` they are not stored (the step's peak memory is at
    the AMG set-up, after the assembly)."""
    x = np.ascontiguousarray(x, dtype=np.float64)
    n, m = pairs.n_owned, len(pairs.j)
    capacity = m + n
    split = n_owned_columns is not None
    with_pc = pc_cutoff is not None
    rows = scratch if rows_in_scratch else None

    def out(owner, name, length, dtype=np.float64, used=True):
        return scratch_array(owner, name, length if used else 0, dtype)

    matrix = [out(rows, "matrix.d_ptr", n + 1, np.int32),
              out(rows, "matrix.d_col", capacity, np.int32),
              out(rows, "matrix.d_val", capacity), out(rows, "matrix.o_ptr", n + 1, np.int32),
              out(rows, "matrix.o_col", capacity, np.int32, split),
              out(rows, "matrix.o_val", capacity, used=split)]
    pc = [out(rows, "preconditioner.d_ptr", n + 1, np.int32, with_pc),
          out(rows, "preconditioner.d_col", capacity, np.int32, with_pc),
          out(rows, "preconditioner.d_val", capacity, used=with_pc),
          out(rows, "preconditioner.o_ptr", n + 1, np.int32, with_pc),
          out(rows, "preconditioner.o_col", capacity, np.int32, with_pc and split),
          out(rows, "preconditioner.o_val", capacity, used=with_pc and split)]
    v = (np.zeros((0, x.shape[1])) if velocity is None
         else np.ascontiguousarray(velocity, dtype=np.float64))
    result = _compiled.ppe_rows(
        x, pairs.row_start, pairs.j, support_cutoff(h), float(h),
        kernel_normalisation(x.shape[1], h), ETA2_FACTOR * h * h, np.ascontiguousarray(volume, dtype=np.float64),
        np.ascontiguousarray(rho, dtype=np.float64),
        np.ascontiguousarray(row_of, dtype=np.int64), int(first_row),
        -1 if not split else int(n_owned_columns), float(pc_cutoff) if with_pc else 0.0, v,
        *geometry_buffers(pairs, scratch), np.empty(m if keep_coefficients else 0), *matrix, *pc)

    def rows_of(blocks):
        return SplitCSR(blocks[:3], blocks[3:]) if split else blocks[:3]

    return PressureSystem(CompactGeometry(x, *result[:3], h),
                          result[3] if keep_coefficients else None,
                          rows_of(result[4:10]), rows_of(result[10:16]) if with_pc else None,
                          result[16] if velocity is not None else None)


PC_SUPPORT = 1.8
"""BoomerAMG is set up on the Laplacian (8) of the pairs closer than this many h (the
quintic's inner two pieces: a 9-point stencil on a 2D lattice against 29 points, 27
against ~120 in 3D) instead of on A itself; CG still iterates on A, to the same
tolerance, so only the preconditioner changes.  The hierarchy of the sparser matrix
costs a fraction to set up and to apply, and preconditions A nearly as well (README,
performance).  The PETSc option ``-mpisph_pc_support S`` (or ``[solver.options]
mpisph_pc_support = S``) sets it; S >= 3 (the kernel support) sets up on A.  Other
preconditioners than hypre's always get A."""

PC_SUPPORT_OPTION = "mpisph_pc_support"

PC_REUSE_STEPS = 8
"""Steps that may reuse one preconditioner set-up after the step that built it (0: a
fresh set-up every step); the PETSc option ``-mpisph_pc_reuse N`` (or ``[solver.options]
mpisph_pc_reuse = N``) sets it.  A stale set-up is dropped early: after a solve that took
more than ``PC_REUSE_EXTRA_ITERATIONS`` above the one after its set-up, and on several
ranks at the first migration (``simulation.MIGRATION_DRIFT``).  Measured in a run's
steady state (2D Taylor-Green, one rank, AMD kind, session 27, steps 31-66, the best of
two to three rounds in turn; docs/performance-history.md, sixteenth round): with 8
instead of 2, 10^4 0.023 against 0.025 s a step (7.8 / 7.4 CG iterations), 10^5
0.238-0.243 against 0.251-0.258 s (8.8 / 8.3), 10^6 2.97 against 3.18 s (8.8 / 8.7);
5 and 11 measured between.  Together with Hybrid-MIS coarsening (``BOOMERAMG_DEFAULTS``),
whose dearer set-up the reuse spreads over more steps: 10^5 0.237-0.246 against
0.262-0.279 s.  The solve drops its matrices as soon as it is done and keeps only the
set-up (``_keep_only_the_setup``), so a longer reuse costs no memory: 10^6 peak 1,927
against 1,921 B a particle (before session 25 the old matrices stayed too, and the peak
at 10^6 was 2,374 B a particle with 2).  Only the preconditioner changes, the answer is
CG's to its tolerance (fourth round: Taylor-Green to t = 1, L2 0.49% with 5 against
0.46% without)."""

PC_REUSE_EXTRA_ITERATIONS = 1
"""A reused set-up is dropped (the next step sets up afresh) once a solve took more
than this many iterations above the solve that followed the set-up; the PETSc option
``-mpisph_pc_reuse_extra N`` (or ``[solver.options] mpisph_pc_reuse_extra = N``) sets it."""

PC_REUSE_EXTRA_OPTION = "mpisph_pc_reuse_extra"

TRUE_RESIDUAL_EVERY = 100
"""Solves between two checks of the true residual ||b - A p|| / ||b|| (one MatMult; the
first solve is checked).  A Krylov method stops on the residual it tracks, GMRES's by
default the preconditioned one: on the two-phase PPE before its rows were scaled
(``scale_rows``) GMRES + BoomerAMG stopped at rtol 1e-10 with the true residual at 1e-5
(tests/test_ppe.py), and nothing said so."""

TRUE_RESIDUAL_FACTOR = 1e3
"""A true residual above this many times the relative tolerance is reported (a
converged solve's true residual is within one or two orders of it, measured; the
unscaled two-phase PPE's was 10^5 to 10^6 times)."""

PC_REUSE_OPTION = "mpisph_pc_reuse"


BOOMERAMG_DEFAULTS: dict[int, dict[str, object]] = {
    # 2D Taylor-Green, 1 rank (README, performance): a forward l1-Gauss-Seidel sweep
    # down the V-cycle and a backward one up (a symmetric cycle, so CG still applies)
    # instead of PETSc's symmetric sweeps both ways: half the smoothing work, KSP
    # 0.247 -> 0.150 CPU s a step at N = 1e5 (5.0 CG iterations either way), set-up
    # + KSP 4.74 -> 4.23 s at 1e6 (4.3 -> 5.0); hypre's l1 form stays convergent
    # however the rows are split over ranks.  Hybrid-MIS coarsening with extended+i
    # interpolation (at most 4 weights a row) since session 27: its set-up costs more
    # than Ruge-Stueben's (one rank) or Falgout's (several) with classical
    # interpolation, but its sparser hierarchy makes each V-cycle cheaper, which
    # pays once a set-up serves several steps (PC_REUSE_STEPS): in the steady state
    # at 10^5 on one rank 0.237-0.246 against 0.262-0.279 s a step (8.8 / 8.3 CG
    # iterations), and on two ranks at 2.5e5 the solve 0.81-1.0 against 1.28-1.38
    # times the rest of the step (this machine's speed changed 2x between those
    # runs, the ratio within a run did not).  With a set-up every step it was slower
    # (session 25: 0.752 against 0.713 s at 10^5).  Since session 33 the extended+e
    # interpolation built from matrix-matrix products (hypre's type 18, "ext+e-mm")
    # instead of ext+i (type 6): set up faster, in as many CG iterations (8.06 -> 8.03
    # at 10^4, 9.44 -> 9.17 at 10^5, 8.72 -> 8.89 at 10^6).  The AMG set-up over the
    # x* pass of the same run (runs/bench_ab.py, rounds in turn, the machine's speed
    # varying 1.5x): 0.51-0.63 -> 0.36-0.38 at 10^4, 0.72-0.96 -> 0.61-0.73 at 10^5,
    # 0.58 -> 0.47-0.50 at 10^6, on 2 ranks at 2.5e5 0.49 -> 0.43 (KSP 1.83 -> 1.69);
    # the peak at 10^6 1,896 -> 1,970 B a particle.  In 3D (below, aggressive
    # coarsening on the first level) it gained nothing: 0.16 -> 0.18.
    2: {"pc_hypre_boomeramg_relax_type_down": "l1-Gauss-Seidel",
        "pc_hypre_boomeramg_relax_type_up": "backward-l1-Gauss-Seidel",
        "pc_hypre_boomeramg_coarsen_type": "HMIS",
        "pc_hypre_boomeramg_interp_type": "ext+e-mm",
        "pc_hypre_boomeramg_P_max": 4},
    # 3D Taylor-Green, N = 3e4, 1 rank (README, performance): AMG set-up + KSP
    # 1.47 -> 0.41 CPU s a step (4.3 -> 9.0 CG iterations) against PETSc's
    # defaults (Falgout, classical interpolation).
    3: {"pc_hypre_boomeramg_coarsen_type": "HMIS",
        "pc_hypre_boomeramg_interp_type": "ext+i",
        "pc_hypre_boomeramg_P_max": 4,
        "pc_hypre_boomeramg_agg_nl": 1},
}
"""BoomerAMG options by dimension, used where neither the case nor the command line sets
them (``boomeramg_defaults``).  The same on any number of ranks (from session 20 to 26
one rank coarsened 2D by Ruge-Stueben, several by Falgout)."""


GMRES_REFINEMENT = "refine_ifneeded"
"""GMRES's classical Gram-Schmidt with a second pass where the first lost orthogonality
(``-ksp_gmres_cgs_refinement_type``), set unless the case or the command line chooses an
orthogonalisation (``GMRES_ORTHOGONALISATION``).  PETSc's default, no second pass, lost
orthogonality on the singular PPE, whose BoomerAMG maps vectors to large constants:
Rayleigh-Taylor at dx = 1/40, GMRES preconditioned on the right, step 67 stalled at a
true residual of 5e-6 ||b|| and took 67 iterations where CG took 8 (session 35; session
32 met a stall of the same look at step 86, on other round-off, not re-run).  With the
refinement: 8, every step within CG's count, the same tips (tests/test_two_phase.py).  Modified
Gram-Schmidt broke down on that step (DIVERGED_BREAKDOWN at 90 iterations); FGMRES
stalled with or without the refinement.  No measurable cost where nothing stalls: 2D
Taylor-Green at 10^5, right-preconditioned GMRES, KSP 117-120 against 125-138 ms a step
without it, 9.22 iterations either way (runs/bench_ab.py, two rounds in turn, session 35)."""

GMRES_ORTHOGONALISATION = ("ksp_gmres_cgs_refinement_type", "ksp_gmres_modifiedgramschmidt",
                           "ksp_gmres_classicalgramschmidt")
"""The options by which a case or the command line chooses GMRES's orthogonalisation."""


def boomeramg_defaults(dim: int) -> dict[str, object]:
    """The BoomerAMG options mpisph sets unless the case or the command line does, by
    dimension (``BOOMERAMG_DEFAULTS``)."""
    return dict(BOOMERAMG_DEFAULTS[dim])


OPTION_ERRORS = {56: "not supported", 86: "unknown type",
                 92: "no factorisation of this matrix type: MatGetFactor failed"}
"""PETSc error codes (petscerror.h, PETSc 3.18: PETSC_ERR_SUP, PETSC_ERR_ARG_UNKNOWN_TYPE,
PETSC_ERR_MISSING_FACTOR) that, in the first preconditioner set-up, say the options ask
for what PETSc cannot do with this matrix on these ranks (``-pc_type icc`` on several
ranks: 92), not that the particle field blew up: a usage error, exit 2."""

SETUP_AGREEMENT_SECONDS = 10.0
"""How long a rank whose first set-up failed with an ``OPTION_ERRORS`` code waits for the
others to say how theirs went (they arrive as soon as their own set-up ends); past it,
one of them is taken to be stuck inside the set-up and the run is aborted instead."""


def _unsupported(name: str, section: str, ierr: int, stage: str, in_effect: str) -> CaseError:
    """The one-line CaseError of options PETSc refused (``stage``: where), naming the
    options ``in_effect``."""
    meaning = f"{OPTION_ERRORS[ierr]}, " if ierr in OPTION_ERRORS else ""
    return CaseError(f"the {name} solver's options are not accepted by PETSc (error {ierr}, "
                     f"{meaning}{stage}; {in_effect}): check [{section}] and the PETSc options")


class PressureSolver:
    """KSP for eq. (12), created once per run; ``solve`` takes each step's matrix.

    ``options`` are the case file's solver settings as PETSc option names
    (``ksp_type``, ``pc_hypre_boomeramg_strong_threshold``, ...). They enter
    PETSc's options database only where the command line did not set the same
    option: the command line wins, as is the PETSc convention.

    The same class solves the implicit viscous step (``viscous.ImplicitViscosity``):
    ``prefix`` is its PETSc options prefix (``viscous_``: ``-viscous_ksp_type``),
    ``name`` names the solve in messages, ``section`` the case section of its
    options, and ``phases`` the timer phases of its matrix, set-up and solve.
    """

    def __init__(self, comm, PETSc, options: dict[str, object], null_space: bool,
                 timers: Timers | None = None, prefix: str = "", name: str = "pressure",
                 section: str = "solver",
                 phases: tuple[str, str, str] = ("matrix_assembly", "amg_setup", "ksp_solve")):
        self.comm = comm
        self.PETSc = PETSc
        self.timers = timers if timers is not None else Timers(comm, PETSc)
        self.name = name
        self.section = section
        self.assembly_phase, self.setup_phase, self.solve_phase = phases
        db = PETSc.Options()
        inserted = []
        for option, value in options.items():
            if not db.hasName(prefix + option):
                db.setValue(prefix + option, _option_string(value))
                inserted.append(prefix + option)
        try:
            self.reuse_steps = _reuse_steps(PETSc, db, prefix)
            self.reuse_extra_iterations = int(_mpisph_option(
                PETSc, db, prefix + PC_REUSE_EXTRA_OPTION, PC_REUSE_EXTRA_ITERATIONS,
                db.getInt, lambda extra: extra >= 0, "an integer >= 0"))
            reuse_asked = db.hasName(prefix + PC_REUSE_OPTION)
            pc_support = _pc_support(PETSc, db, prefix)
            if (db.getString(prefix + "ksp_type", "gmres") == "gmres"
                    and not any(db.hasName(prefix + name) for name in GMRES_ORTHOGONALISATION)):
                # GMRES_REFINEMENT: classical Gram-Schmidt loses orthogonality on the
                # singular PPE, whose BoomerAMG returns large constants
                db.setValue(prefix + GMRES_ORTHOGONALISATION[0], GMRES_REFINEMENT)
                inserted.append(prefix + GMRES_ORTHOGONALISATION[0])
            self.ksp = PETSc.KSP().create(comm=comm)
            if prefix:
                self.ksp.setOptionsPrefix(prefix)
            self.ksp.setInitialGuessNonzero(True)   # previous pressure as the guess
            # the type options as PETSc reads them (the command line's over the case's)
            self.type_options = _type_options(db, prefix)
            try:
                self.ksp.setFromOptions()
            except PETSc.Error as exc:
                # every rank has the same options, so every rank fails here alike
                self.ksp.destroy()
                raise _unsupported(name, section, exc.ierr, "while reading them",
                                   self.type_options) from None
            if self.ksp.getType() == "cg" and not db.hasName(prefix + "ksp_norm_type"):
                # CG stops on the true residual ||b - A p||, not on ||B (b - A p)||: once
                # round-off leaves a constant in r, BoomerAMG on the singular PPE maps it
                # far from constants and ||B r|| stalls 1e-5 above a true residual that
                # keeps falling (2D Taylor-Green, 2.5e5, step 28: CG ran on into the
                # round-off floor and stopped with DIVERGED_INDEFINITE_PC; now 7 its)
                self.ksp.setNormType(PETSc.KSP.NormType.UNPRECONDITIONED)
            rtol = self.ksp.getTolerances()[0]
            if not 0.0 < rtol < 1.0:
                # the case's rtol is checked in (0, 1); -ksp_rtol overrides it unchecked
                self.ksp.destroy()
                raise CaseError(f"the {name} solver's relative tolerance in effect, {rtol:g} "
                                f"(-{prefix}ksp_rtol or [{section}] rtol), must be in (0, 1)")
        finally:
            # the options database is global: take the case's options out again so
            # that they neither outlive this solver nor pose as command-line options
            for name in inserted:
                db.delValue(name)
        self.pc_type = self.ksp.getPC().getType()
        if self.pc_type != "hypre" and not reuse_asked:
            # the default reuse was measured with hypre's, whose set-up keeps its own copy
            # of its matrix; other preconditioners reuse a set-up only when asked
            self.reuse_steps = 0
        # in units of h; None: the preconditioner is set up on A
        self.pc_support = (pc_support if self.pc_type == "hypre" and pc_support < SUPPORT
                           else None)
        self.use_null_space = null_space
        self.null_space = PETSc.NullSpace().create(constant=True, comm=comm) if null_space else None
        self.matrix = None
        self.preconditioner_matrix = None   # the matrix the PC is set up on, if not A
        self.rhs = None
        self.solution = None
        self.mallocs = 0
        self.setups = 0              # preconditioner set-ups since the last KSP reset
        self.setups_made = 0         # preconditioner set-ups over the run
        self._reusing = False        # this step's solve reuses an earlier set-up
        self._since_setup = 0        # solves since the last set-up
        self._fresh_next = False     # the next step sets up afresh (after a checkpoint)
        self._setup_iterations = 0   # iterations of the solve right after it
        self._last_iterations = 0
        self._setup_ids = None       # the row ids at the last set-up
        self._prepared = False       # prepare() ran for the coming matrix
        self._held_setup = False     # a set-up kept after its matrices were dropped
        self._broken = False         # an error inside PETSc: the KSP is unusable
        self._setup_agreed = False   # the ranks compared their first set-up (_agree)
        self.rtol = rtol
        self.true_residual = math.nan    # ||b - A p|| / ||b|| at the last check
        self.true_residual_max = 0.0     # the largest over the checks so far
        self.true_residual_step = -1     # the step of the last check
        self._solves = 0
        self._residual = None            # r = b - A p, made with b
        self.round_off_stops = 0         # solves that met rtol and stopped on round-off

    def set_matrix(self, csr, n_global: int, row_ids: np.ndarray | None = None,
                   first_row: int | None = None, preconditioner=None) -> None:
        """Replace the operator with the CSR rows of this rank (collective): ``csr`` is
        (indptr, indices, values) of sorted rows, or already a ``SplitCSR``.

        ``preconditioner``: the rows, in either form, of the matrix the
        preconditioner is set up on (``preconditioner_csr``), or None: A itself.

        ``first_row`` is the global number of this rank's first row (found by a
        prefix sum of the row counts when not given).  ``row_ids`` names the
        unknown of each owned row (the particle ids): the preconditioner is
        reused only while every rank's rows name the same unknowns in the same
        order as at its set-up (a hierarchy built for other rows, after a
        migration, preconditions badly); without it, never."""
        with self.timers.phase(self.assembly_phase):
            if not self._prepared:
                self.prepare(row_ids)
            self._prepared = False
            self._set_matrix(csr, n_global, first_row, preconditioner)

    def prepare(self, row_ids: np.ndarray | None = None) -> None:
        """Collective, before the next matrix is assembled (``set_matrix`` calls it
        if not called): decide whether the next solve reuses the preconditioner
        and, when it does not, drop the current operator and preconditioner
        (``KSPReset``) now.  Otherwise the old matrix, hypre's copy of it and the
        new rows live at once, the peak memory of the step (2D, 10^6 particles:
        2.3 kB a particle with the old matrix held, docs/performance-history.md)."""
        same_rows = (row_ids is not None and self._setup_ids is not None
                     and np.array_equal(row_ids, self._setup_ids))
        # the iteration counts are global, the rows are compared on every rank
        self._reusing = (self.may_reuse_next
                         and bool(self.comm.allreduce(same_rows, op=_mpi_land())))
        self._fresh_next = False
        if not self._reusing:
            self._setup_ids = None if row_ids is None else np.array(row_ids, copy=True)
            self.release()
        self._prepared = True

    @property
    def reusing(self) -> bool:
        """Whether the coming solve reuses the current set-up (decided by ``prepare``):
        its matrix for the preconditioner is then not needed (``set_matrix`` may get
        none; a repeat after a failed reuse then sets up on A itself)."""
        return self._reusing

    @property
    def may_reuse_next(self) -> bool:
        """Whether the next solve reuses the current set-up if its rows name the same
        unknowns as the set-up's (``prepare``).  Decided from global figures only (the
        steps since the set-up, the iteration counts), the same on every rank: the
        simulation keeps the rows in place for such a step (``Simulation._rows_stay``)."""
        return (self.reuse_steps > 0 and self.setups > 0 and not self._fresh_next
                and self._since_setup < self.reuse_steps
                and self._last_iterations <= self._setup_iterations
                + self.reuse_extra_iterations)

    def release(self) -> None:
        """Drop the operator, hypre's copy of it and the AMG hierarchy now (collective)."""
        if self.matrix is not None or self._held_setup:
            self.ksp.reset()        # type and options are kept
            self._held_setup = False
        self._drop_matrices()

    def _drop_matrices(self) -> None:
        """Destroy this solver's handles of A and of the preconditioner's matrix."""
        for mat in (self.matrix, self.preconditioner_matrix):
            if mat is not None:
                mat.destroy()
        self.matrix = self.preconditioner_matrix = None

    @property
    def keeps_matrices(self) -> bool:
        """Whether a solve's matrices outlive it (a set-up the next step may reuse, of a
        preconditioner other than hypre's, which may read them when applied): the next
        step's rows must not then be written into the arrays that are their storage."""
        return self.reuse_steps > 0 and self.pc_type != "hypre"

    def _keep_only_the_setup(self) -> None:
        """After a solve whose set-up the next step may reuse: let go of A and of the
        preconditioner's PETSc matrix (the KSP's operators become none), keeping the
        set-up, which holds its own copy of the matrix it was built on (hypre's).  The
        old matrices then no longer live beside the next step's search, pairs and new
        rows: 2D Taylor-Green, 10^6 particles, ``mpisph_pc_reuse = 2``, from step 31 on,
        peak 2,374 B a particle with them held (docs/performance-history.md, fourteenth
        round)."""
        self.ksp.setOperators(None, None)
        self._drop_matrices()
        self._held_setup = True

    def _set_matrix(self, csr, n_global: int, first_row: int | None, preconditioner) -> None:
        PETSc = self.PETSc
        n_local = len((csr.diagonal if isinstance(csr, SplitCSR) else csr)[0]) - 1
        self._drop_matrices()
        if self.comm.size > 1 and first_row is None:
            first_row = int(self.comm.exscan(n_local) or 0)
        A = self._petsc_matrix(csr, n_global, first_row)
        self.mallocs = int(A.getInfo()["mallocs"])
        if self.null_space is not None:
            A.setNullSpace(self.null_space)
        self.matrix = A
        if preconditioner is not None:
            self.preconditioner_matrix = self._petsc_matrix(preconditioner, n_global, first_row)
        resized = self.rhs is None or self.rhs.getLocalSize() != n_local
        if self.comm.allreduce(resized, op=_mpi_lor()):
            # migration changed some rank's row count: PETSc's PC cannot change
            # sizes, so every rank resets the KSP (type and options are kept)
            if self.rhs is not None:
                self.ksp.reset()
            for vec in (self.rhs, self.solution):
                if vec is not None:
                    vec.destroy()
            self.solution, self.rhs = A.createVecs()
            if self._residual is not None:
                self._residual.destroy()
            self._residual = self.rhs.duplicate()
            self.setups = self._since_setup = 0    # the reset dropped the set-up
            self._held_setup = False
        P = self.preconditioner_matrix
        self.ksp.setOperators(A, P if P is not None else A)
        self.ksp.getPC().setReusePreconditioner(self._reusing)

    def _petsc_matrix(self, csr, n_global: int, first_row: int | None):
        """An assembled MPIAIJ matrix on this rank's rows (collective)."""
        PETSc = self.PETSc

        def petsc_arrays(block):
            indptr, indices, values = block
            return (np.ascontiguousarray(indptr, dtype=PETSc.IntType),
                    np.ascontiguousarray(indices, dtype=PETSc.IntType),
                    np.ascontiguousarray(values, dtype=PETSc.ScalarType))

        if self.comm.size > 1 and not isinstance(csr, SplitCSR):
            # PETSc's diagonal and off-diagonal blocks: PETSc keeps them as they are
            # (MatCreateMPIAIJWithSplitArrays), where the unsplit rows go through
            # MatSetValues row by row (2 ranks, 2.5e5 particles: assembly 0.26 s a
            # step, more than on 1 rank); assemble_csr splits in its own pass
            csr = split(csr, first_row, len(csr[0]) - 1)
        if isinstance(csr, SplitCSR):
            if self.comm.size == 1:
                raise ValueError("split rows on one rank: pass the unsplit CSR")
            n_local = len(csr.diagonal[0]) - 1
            csr = (petsc_arrays(csr.diagonal), petsc_arrays(csr.off_diagonal))
        else:
            n_local = len(csr[0]) - 1
            csr = petsc_arrays(csr)
        # sorted, merged int32 CSR (assemble_csr): PETSc keeps these arrays as
        # its storage (the Mat holds the references), 13x faster on one rank
        # than createAIJ's copy through MatSetValues and one copy of the matrix fewer
        # without PETSc's inode scan in the assembly (unless the user asks for it): our
        # rows share no column pattern, and the scan found none but took 2.4 of the
        # 5.6 ms that making A and P cost (10^5 particles; MatMult no slower)
        options = PETSc.Options()
        scoped = not options.hasName("mat_no_inode")
        if scoped:
            options.setValue("mat_no_inode", True)
        try:
            mat = PETSc.Mat().createAIJWithArrays(
                size=((n_local, n_global), (n_local, n_global)), csr=csr, comm=self.comm)
        finally:
            if scoped:
                options.delValue("mat_no_inode")
        mat.assemble()
        return mat

    def set_up_afresh_next(self) -> None:
        """Make the next step build its preconditioner afresh.  Called after every
        checkpoint: a run restarted from it starts with a fresh set-up, and so does the
        uninterrupted run, which keeps restarts bitwise identical with set-up reuse."""
        self._fresh_next = True

    def solve(self, rhs_local: np.ndarray, guess_local: np.ndarray, step: int,
              keep: bool = False) -> tuple[np.ndarray, int]:
        """Solve A p = b; returns (owned p, iterations). Raises SolverError on failure.

        A solve that fails with a reused preconditioner is repeated once after a
        fresh set-up (the iterations of both are reported).  ``keep``: the matrix and
        its set-up stay for another right-hand side (``release`` drops them)."""
        reason, iterations = self._solve(rhs_local, guess_local, step)
        reason, stopped_at = self._round_off_stop(reason)
        on_this_setup = iterations
        if reason < 0 and self._reusing:
            self._reusing = False
            self.ksp.getPC().setReusePreconditioner(False)
            reason, on_this_setup = self._solve(rhs_local, guess_local, step)
            reason, stopped_at = self._round_off_stop(reason)
            iterations += on_this_setup
        if self._reusing:
            self._since_setup += 1
        else:
            self.setups += 1
            self.setups_made += 1
            self._since_setup = 0
            # the fresh set-up's own count: the reuse that failed before it is not its
            self._setup_iterations = on_this_setup
        self._last_iterations = on_this_setup
        if reason < 0:
            hint = ""
            if stopped_at is not None:
                # CG's breakdown short of rtol is most often round-off's floor: test
                # case 2 (densities 1000 / 1) stops at ||b - A p||/||b|| ~ 5e-11
                hint = (f"; ||b - A p||/||b|| = {stopped_at:.1e} against rtol "
                        f"{self.rtol:g}: if that is near round-off, loosen the rtol")
            raise SolverError(
                f"{self.name} solve failed at step {step}: KSP {self.ksp.getType()} "
                f"{_reason_name(self.PETSc, reason)} after {iterations} iterations "
                f"(residual {self.ksp.getResidualNorm():.3e}){hint}")
        if self._solves % TRUE_RESIDUAL_EVERY == 0:
            self.true_residual = self._true_residual()
            self.true_residual_max = max(self.true_residual_max, self.true_residual)
            self.true_residual_step = step
        self._solves += 1
        if not keep and self.reuse_steps == 0:
            # nothing of this solve serves the next: the matrix and hierarchy go
            # now, not while the rest of the step and the next one's search run
            # (2D, 10^6 particles: 0.7 kB a particle)
            self.release()
        elif not keep and not self.keeps_matrices:
            self._keep_only_the_setup()
        return self.solution.array.copy(), iterations

    def _round_off_stop(self, reason: int) -> tuple[int, float | None]:
        """(``reason``, or CONVERGED_RTOL for CG's breakdown whose iterate meets rtol;
        the true residual of a breakdown, None for any other reason).

        Round-off's floor, not a failure: CG stops when (r, B r) turns negative, which
        happens once r is down to round-off, where a constant creeps in that the
        singular PPE's BoomerAMG maps far from constants; the iterate meets the
        tolerance (2D Taylor-Green, 2.5e5, step 28: ||b - A p||/||b|| 3.4e-10).
        Collective (the true residual)."""
        if reason != self.PETSc.KSP.ConvergedReason.DIVERGED_INDEFINITE_PC:
            return reason, None
        residual = self._true_residual()
        if residual <= self.rtol:
            self.round_off_stops += 1
            return self.PETSc.KSP.ConvergedReason.CONVERGED_RTOL, residual
        return reason, residual

    def _solve(self, rhs_local: np.ndarray, guess_local: np.ndarray, step: int) -> tuple[int, int]:
        stage = "preconditioner set-up"
        try:
            try:
                with self.timers.phase(self.setup_phase):
                    # the PC set-up (AMG hierarchy), timed apart from the solve; a no-op
                    # when the preconditioner is reused
                    self.ksp.setUp()
            except self.PETSc.Error as exc:
                if self._setup_agreed or exc.ierr not in OPTION_ERRORS:
                    raise
                self._broken = True
                self._compare_first_setup(exc.ierr)
            if not self._setup_agreed:
                self._compare_first_setup(0)
            stage = "solve"
            with self.timers.phase(self.solve_phase):
                self.rhs.array[:] = rhs_local
                if self.null_space is not None:
                    self.null_space.remove(self.rhs)   # make b consistent with the null space
                self.solution.array[:] = guess_local
                self.ksp.solve(self.rhs, self.solution)
        except self.PETSc.Error as exc:
            # an error inside PETSc or hypre (a blown-up run's matrix made hypre fail:
            # error 76, two-phase own-density case); the KSP is unusable from here on
            self._broken = True
            message = (f"{self.name} solve failed at step {step}: PETSc error {exc.ierr} in the "
                       f"{stage} (KSP {self.ksp.getType()}, PC {self.pc_type}); the particle "
                       f"field has most likely blown up (a smaller time step?)")
            # on several ranks the others may be waiting inside hypre for this one
            # (measured: a two-phase blow-up failed the set-up on one rank of two)
            alone = self.comm.size > 1
            if alone:
                message += ("; no failure snapshot (the other ranks may be inside the "
                            "solve): the run is aborted, what it wrote is kept")
            error = SolverError(message)
            error.collective = not alone
            raise error from None
        return self.ksp.getConvergedReason(), self.ksp.getIterationNumber()

    def _true_residual(self) -> float:
        """||b - A p|| / ||b|| of the solve just made, b as solved (the null space's
        component removed).  Collective: one MatMult and two norms."""
        r = self._residual
        self.matrix.mult(self.solution, r)
        r.aypx(-1.0, self.rhs)                  # r = b - A p
        b = self.rhs.norm()
        return float(r.norm() / b) if b > 0 else 0.0

    def true_residual_warning(self) -> str | None:
        """The one-line report of a true residual far above the tolerance at the last
        check, or None."""
        if not self.true_residual > TRUE_RESIDUAL_FACTOR * self.rtol:
            return None
        return (f"step {self.true_residual_step}: the {self.name} solve's true residual "
                f"||b - A p||/||b|| is {self.true_residual:.2g}, "
                f"{self.true_residual / self.rtol:.2g} times its tolerance {self.rtol:g} "
                f"(KSP {self.ksp.getType()} stops on the residual it tracks, "
                f"{self._norm_name()}): the solution is less accurate than asked")

    def _norm_name(self) -> str:
        norm = self.ksp.getNormType()
        name = _enum_name(self.PETSc.KSP.NormType, norm)
        return f"the {name.removeprefix('NORM_').lower() if name else norm} one"

    def _compare_first_setup(self, ierr: int) -> None:
        """After the run's first preconditioner set-up, ended on this rank with ``ierr``
        (0: done, else an ``OPTION_ERRORS`` code): the ranks compare theirs (collective,
        once) and, if one failed so, all raise the same CaseError (rank 0 prints it, no
        MPI_Abort).  A rank whose set-up failed otherwise (a blow-up's hypre error) does
        not come: it raises its own SolverError and aborts the run."""
        self._setup_agreed = True
        codes = self._agree(ierr)
        failed = [int(c) for c in codes if c] if codes is not None else [ierr]
        if not failed:
            return
        in_effect = (f"KSP {self.ksp.getType()}, PC {self.ksp.getPC().getType()} on "
                     f"{self.comm.size} rank(s); {self.type_options}")
        error = _unsupported(self.name, self.section, failed[0],
                             "in the first preconditioner set-up", in_effect)
        # without the others' word (one is stuck inside the set-up): this rank alone
        error.collective = codes is not None
        raise error

    def _agree(self, ierr: int):
        """Every rank's ``ierr`` (an allgather), or None if this rank, having failed, did
        not hear from every other rank within ``SETUP_AGREEMENT_SECONDS``; a rank whose
        set-up succeeded waits (a failed rank that gives up aborts the run)."""
        if self.comm.size == 1:
            return [ierr]
        codes = np.zeros(self.comm.size, dtype=np.int64)
        request = self.comm.Iallgather(np.array([ierr], dtype=np.int64), codes)
        if ierr == 0:
            request.Wait()
            return codes
        deadline = time.monotonic() + SETUP_AGREEMENT_SECONDS
        while not request.Test():
            if time.monotonic() > deadline:
                self._pending_agreement = (request, codes)   # MPI may still write codes
                return None
            time.sleep(0.01)
        return codes

    def close(self) -> None:
        """Destroy the PETSc objects (collective).  After an error inside PETSc the
        objects may fail to destroy (hypre's, error 12): they are then left to the
        process's end rather than hide the error that stopped the run."""
        for obj in (self.matrix, self.preconditioner_matrix, self.rhs, self.solution,
                    self._residual, self.null_space, self.ksp):
            if obj is not None:
                try:
                    obj.destroy()
                except self.PETSc.Error:
                    if not self._broken:
                        raise
        self.matrix = self.preconditioner_matrix = None
        self.rhs = self.solution = self._residual = self.null_space = self.ksp = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def _reuse_steps(PETSc, db, prefix: str = "") -> int:
    """The ``mpisph_pc_reuse`` option (default ``PC_REUSE_STEPS``); CaseError if not >= 0."""
    return int(_mpisph_option(PETSc, db, prefix + PC_REUSE_OPTION, PC_REUSE_STEPS, db.getInt,
                              lambda steps: steps >= 0, "an integer >= 0"))


def _pc_support(PETSc, db, prefix: str = "") -> float:
    """The ``mpisph_pc_support`` option (default ``PC_SUPPORT``); CaseError if not > 0."""
    return float(_mpisph_option(PETSc, db, prefix + PC_SUPPORT_OPTION, PC_SUPPORT, db.getReal,
                                lambda support: support > 0.0, "a number > 0 (in units of h)"))


def _mpisph_option(PETSc, db, name: str, default, get, valid, requirement: str):
    """One of mpisph's own options from PETSc's database; CaseError naming it if invalid."""
    message = f"the option {name} must be {requirement}"
    try:
        value = get(name, default)
    except PETSc.Error:
        raise CaseError(message) from None
    if not valid(value):
        raise CaseError(f"{message}, got {value}")
    return value


def _type_options(db, prefix: str) -> str:
    """'ksp_type=cg, pc_type=hypre' and any other ``*_type`` option of this solver's
    KSP or PC in PETSc's options database (as the KSP will read them)."""
    names = {name[len(prefix):]: value for name, value in db.getAll().items()
             if name.startswith(prefix) and name[len(prefix):].startswith(("ksp_", "pc_"))
             and name.endswith("_type")}
    first = [k for k in ("ksp_type", "pc_type") if k in names]
    return ", ".join(f"{k}={names[k]}" for k in first + sorted(set(names) - set(first)))


def _mpi_land():
    from mpi4py import MPI
    return MPI.LAND


def _mpi_lor():
    from mpi4py import MPI
    return MPI.LOR


def _option_string(value: object) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    return str(value)


def _enum_name(enum, value: int) -> str | None:
    """The first name (alphabetically) that a petsc4py enum class gives ``value``."""
    for name in dir(enum):
        if not name.startswith("_") and getattr(enum, name) == value:
            return name
    return None


def _reason_name(PETSc, reason: int) -> str:
    name = _enum_name(PETSc.KSP.ConvergedReason, reason)
    return f"{name} ({reason})" if name is not None else f"reason {reason}"
