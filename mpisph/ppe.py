"""The pressure Poisson equation (eq. 12) as one PETSc MPIAIJ matrix, solved by KSP.

Each rank assembles the rows of its owned particles, with global column
numbers (halo copies carry their owner's row), straight from the pair arrays
into CSR; PETSc preallocates exactly from the CSR.  The KSP (hypre BoomerAMG
by default) is created once per run and reused; a new matrix is made each step
because particles move and the sparsity changes.
"""
from __future__ import annotations

import numpy as np

from .errors import CaseError, SolverError
from . import _compiled
from .operators import CompactGeometry, PairGeometry
from .timing import Timers


def assemble_csr(g: PairGeometry, coefficients: np.ndarray, row_of: np.ndarray,
                 first_row: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """CSR rows of A = -L (L the Laplacian of eq. 8) for the owned particles.

    (A p)_i = sum_j c_ij (p_i - p_j): diagonal sum_j c_ij, off-diagonal -c_ij at
    column ``row_of[j]``.  Entries falling on the same column (a periodic image
    of a neighbour, or of i itself in a tiny box) are summed.  Columns are
    sorted within each row, as PETSc's sequential AIJ requires.  Compiled for a
    ``CompactGeometry`` (one pass, an insertion sort per row).
    """
    if isinstance(g, CompactGeometry):
        return _compiled.assemble_csr(g.row_start, g.j, np.ascontiguousarray(coefficients),
                                      np.ascontiguousarray(row_of, dtype=np.int64), int(first_row))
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


BOOMERAMG_DEFAULTS: dict[int, dict[str, object]] = {
    2: {},
    # 3D Taylor-Green, N = 3e4, 1 rank (README, performance): AMG set-up + KSP
    # 1.47 -> 0.41 CPU s a step (4.3 -> 9.0 CG iterations) against PETSc's
    # defaults (Falgout, classical interpolation); in 2D no set measured better.
    3: {"pc_hypre_boomeramg_coarsen_type": "HMIS",
        "pc_hypre_boomeramg_interp_type": "ext+i",
        "pc_hypre_boomeramg_P_max": 4,
        "pc_hypre_boomeramg_agg_nl": 1},
}
"""BoomerAMG options by dimension, used where neither the case nor the command line sets them."""


class PressureSolver:
    """KSP for eq. (12), created once per run; ``solve`` takes each step's matrix.

    ``options`` are the case file's solver settings as PETSc option names
    (``ksp_type``, ``pc_hypre_boomeramg_strong_threshold``, ...). They enter
    PETSc's options database only where the command line did not set the same
    option: the command line wins, as is the PETSc convention.
    """

    def __init__(self, comm, PETSc, options: dict[str, object], null_space: bool,
                 timers: Timers | None = None):
        self.comm = comm
        self.PETSc = PETSc
        self.timers = timers if timers is not None else Timers(comm, PETSc)
        db = PETSc.Options()
        inserted = []
        for name, value in options.items():
            if not db.hasName(name):
                db.setValue(name, _option_string(value))
                inserted.append(name)
        self.ksp = PETSc.KSP().create(comm=comm)
        self.ksp.setInitialGuessNonzero(True)   # previous pressure as the guess
        try:
            self.ksp.setFromOptions()
        except PETSc.Error as exc:
            # every rank has the same options, so every rank fails here alike
            names = ", ".join(f"{k}={v}" for k, v in options.items() if k.startswith(("ksp_type", "pc_type")))
            raise CaseError(f"the pressure solver's options are not accepted by PETSc "
                            f"(error {exc.ierr}; {names}): check [solver] and the PETSc options") from None
        # the options database is global: take the case's options out again so
        # that they neither outlive this solver nor pose as command-line options
        for name in inserted:
            db.delValue(name)
        self.pc_type = self.ksp.getPC().getType()
        self.use_null_space = null_space
        self.null_space = PETSc.NullSpace().create(constant=True, comm=comm) if null_space else None
        self.matrix = None
        self.rhs = None
        self.solution = None
        self.mallocs = 0

    def set_matrix(self, indptr: np.ndarray, indices: np.ndarray, values: np.ndarray,
                   n_global: int) -> None:
        """Replace the operator with the CSR rows of this rank (collective)."""
        with self.timers.phase("matrix_assembly"):
            self._set_matrix(indptr, indices, values, n_global)

    def _set_matrix(self, indptr: np.ndarray, indices: np.ndarray, values: np.ndarray,
                    n_global: int) -> None:
        PETSc = self.PETSc
        n_local = len(indptr) - 1
        if self.matrix is not None:
            self.matrix.destroy()
        A = PETSc.Mat().createAIJ(size=((n_local, n_global), (n_local, n_global)),
                                  csr=(indptr, indices, values), comm=self.comm)
        A.assemble()
        self.mallocs = int(A.getInfo()["mallocs"])
        if self.null_space is not None:
            A.setNullSpace(self.null_space)
        self.matrix = A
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
        self.ksp.setOperators(A)

    def solve(self, rhs_local: np.ndarray, guess_local: np.ndarray, step: int) -> tuple[np.ndarray, int]:
        """Solve A p = b; returns (owned p, iterations). Raises SolverError on failure."""
        with self.timers.phase("amg_setup"):
            self.ksp.setUp()    # the PC set-up (AMG hierarchy), timed apart from the solve
        with self.timers.phase("ksp_solve"):
            self.rhs.array[:] = rhs_local
            if self.null_space is not None:
                self.null_space.remove(self.rhs)   # make b consistent with the null space
            self.solution.array[:] = guess_local
            self.ksp.solve(self.rhs, self.solution)
        reason = self.ksp.getConvergedReason()
        iterations = self.ksp.getIterationNumber()
        if reason < 0:
            raise SolverError(
                f"pressure solve failed at step {step}: KSP {self.ksp.getType()} "
                f"{_reason_name(self.PETSc, reason)} after {iterations} iterations "
                f"(residual {self.ksp.getResidualNorm():.3e})")
        return self.solution.array.copy(), iterations

    def close(self) -> None:
        """Destroy the PETSc objects (collective)."""
        for obj in (self.matrix, self.rhs, self.solution, self.null_space, self.ksp):
            if obj is not None:
                obj.destroy()
        self.matrix = self.rhs = self.solution = self.null_space = self.ksp = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def _mpi_lor():
    from mpi4py import MPI
    return MPI.LOR


def _option_string(value: object) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    return str(value)


def _reason_name(PETSc, reason: int) -> str:
    for name in dir(PETSc.KSP.ConvergedReason):
        if not name.startswith("_") and getattr(PETSc.KSP.ConvergedReason, name) == reason:
            return f"{name} ({reason})"
    return f"reason {reason}"
