"""The pressure Poisson equation (12): assembly into one MPIAIJ matrix, KSP + BoomerAMG."""
import io
import os

import numpy as np
import pytest

from mpisph import operators as ops
from mpisph import ppe
from mpisph.case import load_case
from mpisph.ppe import PressureSolver, assemble_csr, scale_rows
from mpisph.simulation import Simulation
from sph_setup import periodic_cloud, relative_l2

from conftest import PETSc, REPO

TWO_PI = 2.0 * np.pi
SOLVER = {"ksp_type": "cg", "pc_type": "hypre", "ksp_rtol": 1e-10,
          "pc_hypre_boomeramg_relax_type_coarse": "symmetric-SOR/Jacobi"}


def solve_periodic(comm, n, rhs_of, rho_value=1.0, options=None):
    c = periodic_cloud(comm, 2, n)
    rho = np.full(len(c.x), rho_value)
    coefficients = ops.pressure_laplacian_coefficients(c.geometry, c.volume, rho)
    first_row = int(c.rows[0]) if c.n_owned else 0
    indptr, indices, values = assemble_csr(c.geometry, coefficients, c.rows, first_row)
    with PressureSolver(comm, PETSc, {**SOLVER, **(options or {})}, null_space=True) as solver:
        solver.set_matrix((indptr, indices, values), c.n_global)
        mallocs = solver.mallocs
        # A = -L: solve A p = -f for L p = f
        p, iterations = solver.solve(-rhs_of(c, rho), np.zeros(c.n_owned), step=0)
    return c, p, iterations, mallocs


def manufactured(x):
    return np.sin(TWO_PI * x[:, 0]) * np.sin(TWO_PI * x[:, 1])


def rippled_rows(c, amplitude):
    """The PPE rows of cloud ``c`` at density 1 + amplitude sin(2 pi x): a matrix that
    changes with ``amplitude`` on the same rows."""
    rho = 1.0 + amplitude * np.sin(TWO_PI * c.x[:, 0])
    coefficients = ops.pressure_laplacian_coefficients(c.geometry, c.volume, rho)
    return assemble_csr(c.geometry, coefficients, c.rows, int(c.rows[0]))


def centred(comm, a):
    from mpisph.parallel import global_count, global_sum
    return a - global_sum(comm, a.sum()) / global_count(comm, len(a))


@pytest.mark.mpi3
def test_matrix_rows_sum_to_zero_and_no_mallocs(comm):
    c = periodic_cloud(comm, 2, 24, perturb=0.2)
    rho = np.full(len(c.x), 1.0)
    coefficients = ops.pressure_laplacian_coefficients(c.geometry, c.volume, rho)
    indptr, indices, values = assemble_csr(c.geometry, coefficients, c.rows, int(c.rows[0]))
    row_sums = np.add.reduceat(values, indptr[:-1])
    assert np.abs(row_sums).max() < 1e-9 * np.abs(values).max()
    for a, b in zip(indptr[:-1], indptr[1:]):
        assert np.all(np.diff(indices[a:b]) > 0)          # sorted, no duplicates
    with PressureSolver(comm, PETSc, SOLVER, null_space=True) as solver:
        solver.set_matrix((indptr, indices, values), c.n_global)
        assert solver.mallocs == 0
        # the matrix applied to p equals -L p from the operator
        p = manufactured(c.x)
        y = solver.matrix.createVecLeft()
        xv = solver.matrix.createVecRight()
        xv.array[:] = p[:c.n_owned]
        solver.matrix.mult(xv, y)
        lap = ops.pressure_laplacian(c.geometry, c.volume, rho, p)
        assert np.allclose(y.array, -lap, rtol=1e-10, atol=1e-10 * np.abs(lap).max())
        y.destroy()
        xv.destroy()


@pytest.mark.mpi3
def test_recovers_pressure_from_its_discrete_laplacian(comm):
    def rhs(c, rho):
        return ops.pressure_laplacian(c.geometry, c.volume, rho, manufactured(c.x))
    c, p, iterations, mallocs = solve_periodic(comm, 64, rhs)
    exact = manufactured(c.x[:c.n_owned])
    assert mallocs == 0
    assert relative_l2(comm, centred(comm, p) - exact, exact) < 1e-7


@pytest.mark.mpi3
def test_recovers_manufactured_pressure_from_analytic_laplacian(comm):
    """Recovering p from the exact Laplacian -8 pi^2 p measures the discretisation error.

    At dx = 1/64, h = dx, the regularisation eta^2 = 0.01 h^2 of eq. (8) biases the
    Laplacian by 0.6% (tests/test_operators.py), so p comes back 0.8% off; the issue's
    1e-3 needs eta = 0 (0.15%) or a finer lattice.
    """
    def rhs(c, rho):
        return -2 * TWO_PI ** 2 * manufactured(c.x[:c.n_owned])
    c, p, _, _ = solve_periodic(comm, 64, rhs)
    exact = manufactured(c.x[:c.n_owned])
    error = relative_l2(comm, centred(comm, p) - exact, exact)
    assert error < 0.01


@pytest.mark.mpi3
def test_boomeramg_iterations_bounded_under_refinement(comm):
    def rhs(c, rho):
        return -2 * TWO_PI ** 2 * manufactured(c.x[:c.n_owned])
    counts = [solve_periodic(comm, n, rhs)[2] for n in (32, 64, 128)]
    assert counts[-1] < 1.5 * counts[0], counts


@pytest.mark.mpi3
def test_the_default_hierarchy_is_hybrid_mis_on_any_rank_count(comm):
    """BoomerAMG's defaults coarsen by Hybrid-MIS with extended interpolation (+e from
    matrix products in 2D, +i in 3D), on one rank as on several
    (``ppe.BOOMERAMG_DEFAULTS``): the solution is the one of PETSc's own defaults
    (Falgout, classical) to the tolerance, in a few more CG iterations at most, and the
    iterations stay bounded under refinement."""
    for dim, interpolation in ((2, "ext+e-mm"), (3, "ext+i")):
        options = {"coarsen_type": "HMIS", "interp_type": interpolation, "P_max": 4}
        chosen = ppe.boomeramg_defaults(dim)
        for name, value in options.items():
            assert chosen["pc_hypre_boomeramg_" + name] == value

    def rhs(c, rho):
        return -2 * TWO_PI ** 2 * manufactured(c.x[:c.n_owned])
    defaults = ppe.boomeramg_defaults(2)
    counts = []
    for n in (32, 64, 128):
        _, p_hmis, its_hmis, _ = solve_periodic(comm, n, rhs, options=defaults)
        counts.append(its_hmis)
    _, p_falgout, its_falgout, _ = solve_periodic(
        comm, 128, rhs, options={**defaults, "pc_hypre_boomeramg_coarsen_type": "Falgout",
                                 "pc_hypre_boomeramg_interp_type": "classical",
                                 "pc_hypre_boomeramg_P_max": 0})
    assert its_hmis <= its_falgout + 3, (its_hmis, its_falgout)
    assert counts[-1] < 1.5 * counts[0], counts
    # measured: 1, 2, 1 more iterations and 7e-12, 8e-13, 1e-12 apart on 1, 2, 3 ranks
    assert relative_l2(comm, centred(comm, p_hmis) - centred(comm, p_falgout), p_falgout) < 1e-8


@pytest.mark.mpi3
def test_non_convergence_is_an_error(comm):
    from mpisph.errors import SolverError
    c = periodic_cloud(comm, 2, 32)
    rho = np.ones(len(c.x))
    coefficients = ops.pressure_laplacian_coefficients(c.geometry, c.volume, rho)
    indptr, indices, values = assemble_csr(c.geometry, coefficients, c.rows, int(c.rows[0]))
    options = {"ksp_type": "cg", "pc_type": "none", "ksp_rtol": 1e-12, "ksp_max_it": 3}
    with PressureSolver(comm, PETSc, options, null_space=True) as solver:
        solver.set_matrix((indptr, indices, values), c.n_global)
        with pytest.raises(SolverError, match="step 7: KSP cg DIVERGED_MAX_IT .* after 3 iterations"):
            # a rough right-hand side (a single Fourier mode would converge at once)
            rough = np.sin(37.0 * c.x[:c.n_owned, 0] ** 2 + 11.0 * c.x[:c.n_owned, 1])
            solver.solve(rough, np.zeros(c.n_owned), step=7)


@pytest.mark.mpi3
@pytest.mark.parametrize("reuse", [0, 5])
def test_preconditioner_reuse_keeps_the_solution(comm, reuse):
    """A set-up reused for a changed matrix: CG still solves the new matrix to rtol."""
    c = periodic_cloud(comm, 2, 32, perturb=0.1)
    n = c.n_owned
    rhs = -manufactured(c.x[:n])
    rhs = centred(comm, rhs)
    solutions = []
    with PressureSolver(comm, PETSc, {**SOLVER, "mpisph_pc_reuse": reuse},
                        null_space=True) as solver, \
            PressureSolver(comm, PETSc, SOLVER, null_space=True) as checker:
        assert solver.reuse_steps == reuse
        for amplitude in (0.0, 0.05, 0.1):
            csr = rippled_rows(c, amplitude)
            solver.set_matrix(csr, c.n_global, row_ids=c.ids[:n])
            p, _ = solver.solve(rhs, np.zeros(n), step=1)
            # the residual of the current matrix, not of the one the set-up saw (the
            # solver drops its matrix after the solve, keeping a set-up it may reuse:
            # a second one holds it)
            assert solver.matrix is None and solver.preconditioner_matrix is None
            checker.set_matrix(csr, c.n_global)
            r = checker.matrix.createVecLeft()
            checker.matrix.mult(solver.solution, r)
            from mpisph.parallel import global_sum
            residual = np.sqrt(global_sum(comm, np.sum((r.array - rhs) ** 2)))
            r.destroy()
            solutions.append(p)
            assert residual <= 1e-9 * np.sqrt(global_sum(comm, np.sum(rhs ** 2)))
        assert solver.setups == (1 if reuse else 3)
        # other rows (a migration): a fresh set-up whatever the option
        solver.set_matrix(csr, c.n_global, row_ids=c.ids[:n][::-1].copy())
        solver.solve(rhs, np.zeros(n), step=2)
        assert solver.setups == (2 if reuse else 4)


@pytest.mark.parametrize("pc_type, asked", [("hypre", None), ("jacobi", None), ("sor", 3)])
def test_a_set_up_is_reused_by_default_with_hypre_and_when_asked_with_others(comm, pc_type,
                                                                            asked):
    """Without ``mpisph_pc_reuse`` hypre's set-up is reused (``PC_REUSE_STEPS``; the solve
    then keeps only the set-up, which holds hypre's own copy of its matrix) and other
    preconditioners set up every step.  Asked to reuse, another (SOR reads its matrix
    when applied) keeps the solve's matrices, and its reused solves still converge."""
    c = periodic_cloud(comm, 2, 16, perturb=0.1)
    n = c.n_owned
    rhs = centred(comm, -manufactured(c.x[:n]))
    options = {**SOLVER, "ksp_type": "gmres", "pc_type": pc_type}
    if asked is not None:
        options["mpisph_pc_reuse"] = asked
    with PressureSolver(comm, PETSc, options, null_space=True) as solver:
        reuse = ppe.PC_REUSE_STEPS if pc_type == "hypre" else asked or 0
        assert solver.reuse_steps == reuse and ppe.PC_REUSE_STEPS > 0
        assert solver.keeps_matrices == (pc_type != "hypre" and reuse > 0)
        for amplitude in (0.0, 0.05, 0.1):
            csr = rippled_rows(c, amplitude)
            solver.set_matrix(csr, c.n_global, row_ids=c.ids[:n])
            _, iterations = solver.solve(rhs, np.zeros(n), step=1)
            assert 0 < iterations < 1000
            assert (solver.matrix is not None) == solver.keeps_matrices
        assert solver.setups == (1 if reuse else 3)


def test_negative_reuse_is_a_case_error(comm):
    from mpisph.errors import CaseError
    with pytest.raises(CaseError, match="mpisph_pc_reuse"):
        PressureSolver(comm, PETSc, {**SOLVER, "mpisph_pc_reuse": -1}, null_space=True)
    # the case's options left PETSc's database with the error
    assert not PETSc.Options().hasName("mpisph_pc_reuse")


def _csr_entries(indptr, indices, values, first_row):
    """{(global row, column): value} of CSR rows."""
    rows = first_row + np.repeat(np.arange(len(indptr) - 1), np.diff(indptr))
    return dict(zip(zip(rows.tolist(), indices.tolist()), values.tolist()))


@pytest.mark.mpi3
def test_preconditioner_matrix_is_the_laplacian_of_the_near_pairs(comm):
    """P: the entries of A's pairs closer than the cutoff (same values), rows summing
    to zero, symmetric (gathered over ranks), as many rows as A; the compiled pass
    (``CompactGeometry``) equals the numpy reference (``PairGeometry``)."""
    from mpisph.kernel import SUPPORT
    from mpisph.neighbours import find_pairs
    from mpisph.ppe import PC_SUPPORT, preconditioner_csr
    c = periodic_cloud(comm, 2, 24, perturb=0.2)
    rho = 1.0 + 0.5 * np.sin(TWO_PI * c.x[:, 1])   # unequal weights: a real Laplacian
    first_row = int(c.rows[0]) if c.n_owned else 0
    cutoff = PC_SUPPORT * c.h
    compact = ops.pair_geometry(find_pairs(c.x, c.n_owned, SUPPORT * c.h), c.x, c.h)
    built = {}
    for name, g in (("compact", compact), ("reference", c.geometry)):
        coefficients = ops.pressure_laplacian_coefficients(g, c.volume, rho)
        a = assemble_csr(g, coefficients, c.rows, first_row)
        p = preconditioner_csr(g, coefficients, c.rows, first_row, cutoff)
        assert len(p[0]) == len(a[0])
        assert 0.2 * len(a[2]) < len(p[2]) < 0.6 * len(a[2])   # 1.8 h of a 3 h support
        row_sums = np.add.reduceat(p[2], p[0][:-1])
        assert np.abs(row_sums).max() < 1e-9 * np.abs(p[2]).max()
        entries_a = _csr_entries(*a, first_row)
        entries_p = _csr_entries(*p, first_row)
        for (row, col), value in entries_p.items():
            if row != col:
                assert value == entries_a[(row, col)]
        built[name] = entries_p
    assert built["compact"].keys() == built["reference"].keys()
    for key, value in built["compact"].items():
        assert np.isclose(built["reference"][key], value, rtol=1e-12, atol=1e-12)
    gathered = {}
    for part in comm.allgather(built["compact"]):
        gathered.update(part)
    for (row, col), value in gathered.items():
        assert np.isclose(gathered[(col, row)], value, rtol=1e-12)
    assert SUPPORT > PC_SUPPORT


def test_preconditioner_matrix_keeps_a_diagonal_for_a_particle_without_near_pairs(comm):
    """A particle with no pair closer than the cutoff keeps its row, with A's diagonal."""
    from mpisph.neighbours import find_pairs
    from mpisph.ppe import preconditioner_csr
    x = np.array([[0.0, 0.0], [2.5, 0.0], [0.0, 1.0]])   # particle 1 is 2.5 h from both
    pairs = find_pairs(x, 3, 3.0)
    g = ops.pair_geometry(pairs, x, 1.0)
    volume, rho = np.ones(3), np.ones(3)
    coefficients = ops.pressure_laplacian_coefficients(g, volume, rho)
    rows = np.arange(3, dtype=np.int64)
    a = assemble_csr(g, coefficients, rows, 0)
    indptr, indices, values = preconditioner_csr(g, coefficients, rows, 0, 1.8)
    assert indptr[2] - indptr[1] == 1 and indices[indptr[1]] == 1
    assert values[indptr[1]] == pytest.approx(_csr_entries(*a, 0)[(1, 1)]) and values[indptr[1]] > 0
    assert np.abs(np.add.reduceat(values, indptr[:-1])[[0, 2]]).max() < 1e-12


@pytest.mark.mpi3
@pytest.mark.parametrize("support", [1.8, 2.1])
def test_preconditioner_support_keeps_the_solution(comm, support):
    """BoomerAMG set up on the near pairs' Laplacian: CG still solves A to rtol, and the
    answer is the one of the set-up on A itself, to solver tolerance, in nearly as many
    iterations (a 0.2 dx disorder)."""
    from mpisph.ppe import preconditioner_csr
    from mpisph.parallel import global_sum
    c = periodic_cloud(comm, 2, 48, perturb=0.2)
    n = c.n_owned
    rho = np.ones(len(c.x))
    coefficients = ops.pressure_laplacian_coefficients(c.geometry, c.volume, rho)
    first_row = int(c.rows[0]) if n else 0
    csr = assemble_csr(c.geometry, coefficients, c.rows, first_row)
    rhs = centred(comm, -manufactured(c.x[:n]))
    answers, counts = [], []
    for s in (support, 3.0):
        with PressureSolver(comm, PETSc, {**SOLVER, "mpisph_pc_support": s},
                            null_space=True) as solver:
            assert (solver.pc_support is None) == (s >= 3.0)
            p = (None if solver.pc_support is None else
                 preconditioner_csr(c.geometry, coefficients, c.rows, first_row,
                                    solver.pc_support * c.geometry.h))
            solver.set_matrix(csr, c.n_global, first_row=first_row, preconditioner=p)
            assert (solver.preconditioner_matrix is None) == (p is None)
            answer, iterations = solver.solve(rhs, np.zeros(n), step=1)
            assert solver.preconditioner_matrix is None and solver.matrix is None   # released
            answers.append(centred(comm, answer))
            counts.append(iterations)
    assert counts[0] <= counts[1] + 3, counts
    difference = np.sqrt(global_sum(comm, np.sum((answers[0] - answers[1]) ** 2)))
    assert difference <= 1e-7 * np.sqrt(global_sum(comm, np.sum(answers[1] ** 2)))


def test_preconditioner_support_applies_to_hypre_alone_and_must_be_positive(comm):
    from mpisph.errors import CaseError
    from mpisph.ppe import PC_SUPPORT
    with PressureSolver(comm, PETSc, SOLVER, null_space=True) as solver:
        assert solver.pc_support == PC_SUPPORT
    with PressureSolver(comm, PETSc, {**SOLVER, "pc_type": "jacobi"}, null_space=True) as solver:
        assert solver.pc_support is None
    with pytest.raises(CaseError, match="mpisph_pc_support"):
        PressureSolver(comm, PETSc, {**SOLVER, "mpisph_pc_support": 0}, null_space=True)
    assert not PETSc.Options().hasName("mpisph_pc_support")


@pytest.mark.mpi3
def test_an_error_inside_petsc_is_a_solver_error_naming_the_stage(comm):
    """One line naming the step, PETSc's error code and the stage; on several ranks it is
    this rank's own (the others may wait inside hypre): the CLI aborts instead of hanging."""
    from mpisph.errors import SolverError
    from mpisph.simulation import _FailingSetUp   # the fault injection's failing KSP
    c = periodic_cloud(comm, 2, 16)
    coefficients = ops.pressure_laplacian_coefficients(c.geometry, c.volume, np.ones(len(c.x)))
    csr = assemble_csr(c.geometry, coefficients, c.rows, int(c.rows[0]))
    with PressureSolver(comm, PETSc, SOLVER, null_space=True) as solver:
        solver.set_matrix(csr, c.n_global)
        real = solver.ksp
        solver.ksp = _FailingSetUp(real, PETSc)
        try:
            with pytest.raises(SolverError, match=r"pressure solve failed at step 9: PETSc error 76 "
                                                  r"in the preconditioner set-up \(KSP cg, PC hypre\)") as err:
                solver.solve(np.zeros(c.n_owned), np.zeros(c.n_owned), step=9)
        finally:
            solver.ksp = real
        assert err.value.collective == (comm.size == 1)
        assert ("no failure snapshot" in str(err.value)) == (comm.size > 1)


class _SetUpFailsOnRankZero:
    """A KSP whose set-up fails on rank 0 alone with PETSc error ``ierr``; on the other
    ranks it does nothing (no PETSc collective), or ``then`` (e.g. a barrier: a rank
    held inside its set-up)."""

    def __init__(self, ksp, PETSc, comm, ierr, then=None):
        self._ksp, self._PETSc, self._comm, self._ierr, self._then = ksp, PETSc, comm, ierr, then

    def setUp(self):
        if self._comm.rank == 0:
            raise self._PETSc.Error(self._ierr)
        if self._then is not None:
            self._then()

    def __getattr__(self, name):
        return getattr(self._ksp, name)


def _laplacian(comm):
    c = periodic_cloud(comm, 2, 16)
    coefficients = ops.pressure_laplacian_coefficients(c.geometry, c.volume, np.ones(len(c.x)))
    return c, assemble_csr(c.geometry, coefficients, c.rows, int(c.rows[0]))


@pytest.mark.mpi3
def test_options_petsc_cannot_set_up_are_a_collective_case_error(comm):
    """A first set-up that fails for the options (no factorisation: error 92) is a usage
    error raised on every rank alike (rank 0 prints it, no MPI_Abort), naming the
    options in effect, not a blow-up (SolverError, exit 3)."""
    from mpisph.errors import CaseError
    c, csr = _laplacian(comm)
    options = {**SOLVER, "pc_type": "lu", "pc_factor_mat_solver_type": "nosuch"}
    with PressureSolver(comm, PETSc, options, null_space=True) as solver:
        solver.set_matrix(csr, c.n_global)
        with pytest.raises(CaseError, match=r"error 92, no factorisation .* first preconditioner "
                                            r"set-up; KSP cg, PC lu on \d rank\(s\); ksp_type=cg, "
                                            r"pc_type=lu, pc_factor_mat_solver_type=nosuch\)") as err:
            solver.solve(np.zeros(c.n_owned), np.zeros(c.n_owned), step=1)
        assert err.value.collective and err.value.exit_code == 2


@pytest.mark.mpi3
def test_options_failure_on_one_rank_is_learnt_by_every_rank(comm):
    """Rank 0's set-up fails (error 56), the others' succeeds: all raise the same CaseError."""
    from mpisph.errors import CaseError
    c, csr = _laplacian(comm)
    with PressureSolver(comm, PETSc, {**SOLVER, "pc_type": "none"}, null_space=True) as solver:
        solver.set_matrix(csr, c.n_global)
        solver.ksp = _SetUpFailsOnRankZero(solver.ksp, PETSc, comm, 56)
        with pytest.raises(CaseError, match=r"error 56, not supported, in the first "
                                            r"preconditioner set-up; KSP cg, PC none") as err:
            solver.solve(np.zeros(c.n_owned), np.zeros(c.n_owned), step=1)
        solver.ksp = solver.ksp._ksp
        assert err.value.collective


@pytest.mark.mpi3
def test_options_failure_with_a_rank_held_in_its_set_up_aborts(comm, monkeypatch):
    """The others do not come within SETUP_AGREEMENT_SECONDS (held inside their set-up):
    rank 0's error is its own (collective False: the CLI prints it and aborts), no hang.
    Alone, rank 0 has nobody to wait for: its error is the run's (collective)."""
    from mpisph import ppe
    from mpisph.errors import CaseError
    monkeypatch.setattr(ppe, "SETUP_AGREEMENT_SECONDS", 0.5)
    c, csr = _laplacian(comm)
    with PressureSolver(comm, PETSc, {**SOLVER, "pc_type": "none"}, null_space=True) as solver:
        solver.set_matrix(csr, c.n_global)
        solver.ksp = _SetUpFailsOnRankZero(solver.ksp, PETSc, comm, 92, then=comm.barrier)
        with pytest.raises(CaseError, match="error 92") as err:
            solver.solve(np.zeros(c.n_owned), np.zeros(c.n_owned), step=1)
        if comm.rank == 0:
            comm.barrier()    # now let the others out of their set-up
        solver.ksp = solver.ksp._ksp
        # they then hear of rank 0's failure: theirs is the collective error
        assert err.value.collective == (comm.size == 1 or comm.rank != 0)


def test_the_options_in_effect_are_named_and_rtol_checked(comm):
    """Command-line options (here set in the database as ``-ksp_type foo`` would) beat the
    case's: the error names them, and an rtol outside (0, 1) is refused as the case's is."""
    from mpisph.errors import CaseError
    db = PETSc.Options()
    try:
        db.setValue("ksp_type", "foo")
        with pytest.raises(CaseError, match=r"error 86, unknown type, while reading them; "
                                            r"ksp_type=foo, pc_type=hypre\)"):
            PressureSolver(comm, PETSc, SOLVER, null_space=True)
        db.delValue("ksp_type")
        db.setValue("ksp_rtol", "5")
        with pytest.raises(CaseError, match=r"relative tolerance in effect, 5 \(-ksp_rtol or "
                                            r"\[solver\] rtol\), must be in \(0, 1\)"):
            PressureSolver(comm, PETSc, SOLVER, null_space=True)
    finally:
        for name in ("ksp_type", "ksp_rtol"):
            if db.hasName(name):
                db.delValue(name)
    assert not db.hasName("pc_type")   # the case's options left the database again


@pytest.mark.mpi3
@pytest.mark.parametrize("jump", [1.013, 1.3])
def test_rows_scaled_by_the_volumes_are_solved_to_the_tolerance(comm, jump):
    """V_j differing between particles (masses redistributed between two phases) makes
    A = -L of (8) unsymmetric: A_ij = V_j s_ij.  Its rows times V_i (ppe.scale_rows) are
    symmetric and keep the solution; GMRES and CG with BoomerAMG then recover the pressure
    whose Laplacian b was to 1e-9, with the true residual at the tolerance (measured
    2e-11 to 1e-10 in L2).  Unscaled, GMRES stops on its preconditioned residual with
    the true one at 9e-6 of b (a 1.3% jump in V) or 2e-4 (30%), 10^5 to 10^6 times the
    tolerance asked, and the pressure 5e-5 / 1e-3 off.  The solver's check of its
    true residual (``PressureSolver.true_residual``) finds the same figures and reports
    the unscaled solve alone."""
    c = periodic_cloud(comm, 2, 24, perturb=0.1)
    heavy = np.sin(TWO_PI * c.x[:, 0]) > 0
    volume = c.volume * np.where(heavy, jump, 1.0)
    rho = np.where(heavy, 10.0, 1.0)
    g = c.geometry
    coefficients = ops.pressure_laplacian_coefficients(g, volume, rho)
    first_row = int(c.rows[0]) if c.n_owned else 0
    exact = manufactured(c.x)
    lap = ops.pressure_laplacian(g, volume, rho, exact)
    v_owned = volume[:c.n_owned]
    errors, warnings = {}, {}
    for scaled in (False, True):
        for ksp in ("gmres", "cg") if scaled else ("gmres",):
            indptr, indices, values = assemble_csr(g, coefficients, c.rows, first_row)
            rhs = -lap
            if scaled:
                scale_rows((indptr, indices, values), v_owned)
                rhs = rhs * v_owned
            with PressureSolver(comm, PETSc, {**SOLVER, "ksp_type": ksp, "ksp_max_it": 300},
                                null_space=True) as solver:
                solver.set_matrix((indptr, indices, values), c.n_global)
                p, _ = solver.solve(rhs, np.zeros(c.n_owned), step=0, keep=True)
                xv, y = solver.matrix.createVecRight(), solver.matrix.createVecLeft()
                xv.array[:] = p
                solver.matrix.mult(xv, y)
                residual = relative_l2(comm, y.array - rhs, rhs)
                xv.destroy()
                y.destroy()
                # the solver's own check of its first solve (against b less its
                # null-space component), and the report when it is far off
                warnings[scaled, ksp] = (solver.true_residual, solver.true_residual_warning())
            errors[scaled, ksp] = (residual, relative_l2(
                comm, centred(comm, p) - centred(comm, exact[:c.n_owned]), exact[:c.n_owned]))
    for ksp in ("gmres", "cg"):
        residual, error = errors[True, ksp]
        assert residual < 1e-8 and error < 1e-8, ksp
    assert errors[False, "gmres"][0] > 1e-6   # the unscaled solve's true residual
    for ksp in ("gmres", "cg"):
        assert warnings[True, ksp][0] < 1e-8 and warnings[True, ksp][1] is None, ksp
    checked, warning = warnings[False, "gmres"]
    assert checked > 1e-6 and "true residual" in warning and "preconditioned" in warning


def test_scale_rows_scales_split_and_whole_rows():
    """Each row times its factor, in both blocks of a split matrix."""
    from mpisph.ppe import SplitCSR
    indptr = np.array([0, 2, 3])
    rows = (indptr, np.array([0, 1, 1]), np.array([1.0, 2.0, 3.0]))
    scale_rows(rows, np.array([2.0, 10.0]))
    assert rows[2].tolist() == [2.0, 4.0, 30.0]
    split = SplitCSR((indptr, np.array([0, 1, 1]), np.array([1.0, 1.0, 1.0])),
                     (np.array([0, 0, 1]), np.array([5]), np.array([4.0])))
    scale_rows(split, np.array([3.0, 0.5]))
    assert split.diagonal[2].tolist() == [3.0, 3.0, 0.5]
    assert split.off_diagonal[2].tolist() == [2.0]


def test_a_run_reports_a_far_off_true_residual_once(comm, mpi_tmp_path, monkeypatch, capsys):
    """The run checks the pressure solve's true residual every TRUE_RESIDUAL_EVERY solves
    and warns once, from rank 0, when it is TRUE_RESIDUAL_FACTOR times the tolerance;
    summary.json keeps the largest.  With the factor 0 every check is 'far off'."""
    monkeypatch.setattr(ppe, "TRUE_RESIDUAL_EVERY", 3)
    monkeypatch.setattr(ppe, "TRUE_RESIDUAL_FACTOR", 0.0)
    case = load_case(os.path.join(REPO, "runs", "taylor_green.toml"),
                     ["particles.spacing=0.05", "time.max_steps=8", "output.every=0"])
    with Simulation(comm, case, mpi_tmp_path, PETSc, overwrite=True, out=io.StringIO()) as sim:
        summary = sim.run()
    lines = [line for line in capsys.readouterr().err.splitlines() if "true residual" in line]
    assert len(lines) == (1 if comm.rank == 0 else 0), lines
    if lines:
        assert lines[0].startswith("mpisph: warning: step 1: the pressure solve's true residual")
    # a converged CG's true residual is near its tolerance (measured 2e-8 at rtol 1e-8)
    assert 0.0 < summary["ksp_true_residual_max"] < 1e-6


def _number_density_spread(comm, x: np.ndarray, h: float, reference: float) -> float:
    """max_i |n_i / n_0 - 1| of every rank's particles in the periodic unit box, brute
    force (n_i = sum_j W_ij, own W(0) included)."""
    from mpisph import kernel
    x = np.concatenate(comm.allgather(x))
    d = x[:, None, :] - x[None, :, :]
    d -= np.rint(d)                                   # the periodic images
    density = kernel.value(np.sqrt((d ** 2).sum(-1)), h, x.shape[1]).sum(axis=1)
    return float(np.abs(density / reference - 1.0).max())


def test_density_invariance_needs_a_pressure_solve_and_an_alpha_below_one():
    from mpisph.errors import CaseError
    reversed_vortex = os.path.join(REPO, "runs", "reversed_vortex.toml")
    with pytest.raises(CaseError, match="solver.density_invariance.*flow.prescribed"):
        load_case(reversed_vortex, ["solver.density_invariance=0.01"])
    taylor_green = os.path.join(REPO, "runs", "taylor_green.toml")
    for alpha in ("-0.01", "1.0"):
        with pytest.raises(CaseError, match="solver.density_invariance"):
            load_case(taylor_green, [f"solver.density_invariance={alpha}"])
    assert load_case(taylor_green, []).solver.density_invariance == 0.0


def _by_id(comm, particles) -> np.ndarray:
    """Every rank's positions in the order of the particles' ids."""
    ids = np.concatenate(comm.allgather(particles["id"]))
    return np.concatenate(comm.allgather(particles["x"]))[np.argsort(ids)]


def test_density_invariance_source_is_alpha_n_over_n0_less_one_over_dt2():
    n = np.array([0.9, 1.0, 1.2]) * 50.0
    np.testing.assert_allclose(ppe.density_invariance_source(n, 50.0, 0.05, 0.01),
                               0.05 / 1e-4 * np.array([-0.1, 0.0, 0.2]), rtol=1e-14)


@pytest.mark.parametrize("dim", [2, 3])
@pytest.mark.parametrize("alpha", [0.0, 0.05])
def test_density_invariance_relaxes_the_number_density_of_a_fluid_at_rest(comm, mpi_tmp_path,
                                                                          alpha, dim):
    """solver.density_invariance (Asai et al. 2012): a fluid at rest whose particles sit
    off the lattice (+-0.2 dx, no shift, no force; 20^2 or 10^3 particles).  With the
    paper's divergence-free source nothing moves; with alpha = 0.05 the particles move to
    even out their number density, its greatest deviation from the lattice's falling from
    0.16 to 0.049 (2D) and 0.036 (3D) in 40 steps (measured; exp(-40 alpha) = 0.14 of it
    were the projection exact)."""
    from mpisph import kernel
    dx = 0.05 if dim == 2 else 0.1
    case_file = "taylor_green.toml" if dim == 2 else "taylor_green_3d.toml"
    case = load_case(os.path.join(REPO, "runs", case_file),
                     [f"particles.spacing={dx}", "parameters.U=0", "shifting.enabled=false",
                      "time.end=0.2", "time.dt=0.005", "output.every=0",
                      f"solver.density_invariance={alpha}"])
    reference = kernel.lattice_sum(dx, dx, dim)
    with Simulation(comm, case, mpi_tmp_path, PETSc, overwrite=True, out=io.StringIO()) as sim:
        p = sim.particles
        noise = np.random.default_rng(1).uniform(-0.2 * dx, 0.2 * dx,
                                                 size=(round(1 / dx) ** dim, dim))
        p["x"][:] = (p["x"] + noise[p["id"]]) % 1.0   # the same noise per id on any ranks
        x0 = _by_id(comm, p)
        before = _number_density_spread(comm, p["x"], dx, reference)
        summary = sim.run()
        after = _number_density_spread(comm, sim.particles["x"], dx, reference)
        moved = _by_id(comm, sim.particles) - x0
        moved = np.abs(moved - np.rint(moved)).max()   # through the periodic faces too
    assert summary["steps"] == 40
    assert 0.15 < before < 0.17
    if alpha == 0.0:
        assert moved == 0.0 and after == pytest.approx(before, rel=1e-12)
    else:
        assert after < before / 2.5   # measured 0.049 from 0.161 (2D), 0.036 from 0.157
        assert moved < 0.3 * dx   # as far as they were off the lattice: measured 0.16, 0.15 dx


@pytest.mark.mpi3
def test_a_failed_solve_on_a_reused_set_up_is_repeated_on_a_fresh_one(comm):
    """A reused set-up that fails (here: runs out of iterations on a matrix far from
    its own) is dropped and the solve repeated after a set-up on the current matrix,
    which converges.  PCSetUp skips a set-up when the operator's object state is the
    one it last set up on, and two matrices built alike share it: the repeat used to
    reuse the failing set-up (a 2.5e5 Taylor-Green run stopped at step 28)."""
    c = periodic_cloud(comm, 2, 32, perturb=0.1)
    n = c.n_owned
    rhs = centred(comm, -manufactured(c.x[:n]))

    with PressureSolver(comm, PETSc, {**SOLVER, "mpisph_pc_reuse": 0},
                        null_space=True) as fresh:
        fresh.set_matrix(rippled_rows(c, 0.95), c.n_global)
        _, fresh_iterations = fresh.solve(rhs, np.zeros(n), step=1)
    with PressureSolver(comm, PETSc, {**SOLVER, "mpisph_pc_reuse": 2},
                        null_space=True) as solver:
        solver.set_matrix(rippled_rows(c, 0.0), c.n_global, row_ids=c.ids[:n])
        solver.solve(rhs, np.zeros(n), step=1)
        solver.ksp.setTolerances(max_it=fresh_iterations)
        solver.set_matrix(rippled_rows(c, 0.95), c.n_global, row_ids=c.ids[:n])
        # the reused set-up runs out of iterations (all ksp_max_it of them), the fresh
        # one converges as the fresh solver did; both tries are counted
        _, iterations = solver.solve(rhs, np.zeros(n), step=2)
        assert solver.setups == 2
        assert iterations == 2 * fresh_iterations
        # the fresh set-up is judged by its own count, not the pair's: the next step
        # may reuse it (it took as many iterations as it did)
        assert solver._setup_iterations == fresh_iterations
        assert solver.may_reuse_next


def test_a_cg_stop_on_round_off_that_meets_the_tolerance_is_a_converged_solve(comm,
                                                                             monkeypatch):
    """CG's DIVERGED_INDEFINITE_PC once r is down to round-off ((r, B r) < 0): the solve
    stands when the true residual meets rtol, and is a failure when it does not."""
    from mpisph.errors import SolverError
    c = periodic_cloud(comm, 2, 16, perturb=0.1)
    n = c.n_owned
    rhs = centred(comm, -manufactured(c.x[:n]))
    coefficients = ops.pressure_laplacian_coefficients(c.geometry, c.volume,
                                                       np.ones(len(c.x)))
    csr = assemble_csr(c.geometry, coefficients, c.rows, int(c.rows[0]))
    indefinite = int(PETSc.KSP.ConvergedReason.DIVERGED_INDEFINITE_PC)
    with PressureSolver(comm, PETSc, SOLVER, null_space=True) as solver:
        solver.set_matrix(csr, c.n_global)
        p, iterations = solver.solve(rhs, np.zeros(n), step=1)
        assert solver.round_off_stops == 0
        solve = solver._solve

        def stops_on_round_off(*args):
            _, its = solve(*args)     # a real solve to rtol, reported as CG's breakdown
            return indefinite, its

        monkeypatch.setattr(solver, "_solve", stops_on_round_off)
        monkeypatch.setattr(solver, "rtol", 1e-6)     # met: the solve went to 1e-10
        solver.set_matrix(csr, c.n_global)
        again, _ = solver.solve(rhs, np.zeros(n), step=2)
        assert solver.round_off_stops == 1
        np.testing.assert_array_equal(again, p)
        monkeypatch.setattr(solver, "rtol", 1e-30)    # the same iterate misses this one
        solver.set_matrix(csr, c.n_global)
        with pytest.raises(SolverError, match=r"step 3: KSP cg DIVERGED_INDEFINITE_PC .*"
                                              r"against rtol 1e-30: if that is near round-off"):
            solver.solve(rhs, np.zeros(n), step=3)


def test_cg_stops_on_the_true_residual_in_a_simulation(comm, mpi_tmp_path):
    """CG stops on ||b - A p|| (``ksp_norm_type unpreconditioned``), not on ||B (b - A
    p)||, which stalls above it once round-off puts a constant in r; a norm asked for
    (case or command line) stands, and other Krylov methods keep PETSc's default."""
    with PressureSolver(comm, PETSc, {**SOLVER, "ksp_type": "gmres"}, null_space=True) as solver:
        assert solver.ksp.getNormType() == PETSc.KSP.NormType.PRECONDITIONED
    case = load_case(os.path.join(REPO, "runs", "taylor_green.toml"), ["output.every=0"])
    with Simulation(comm, case, mpi_tmp_path, PETSc, overwrite=True, out=io.StringIO()) as sim:
        assert sim.solver.ksp.getNormType() == PETSc.KSP.NormType.UNPRECONDITIONED
    case = load_case(os.path.join(REPO, "runs", "taylor_green.toml"),
                     ["output.every=0", 'solver.options.ksp_norm_type="preconditioned"'])
    with Simulation(comm, case, mpi_tmp_path, PETSc, overwrite=True, out=io.StringIO()) as sim:
        assert sim.solver.ksp.getNormType() == PETSc.KSP.NormType.PRECONDITIONED


def _orthogonalisation(comm, directory, options: dict) -> str:
    """GMRES's orthogonalisation as KSPView names it (lower case), of a pressure solver
    made with ``options``; the options database holds none of it afterwards."""
    path = os.path.join(str(directory), "ksp_view.txt")
    with PressureSolver(comm, PETSc, {**SOLVER, **options}, null_space=True) as solver:
        viewer = PETSc.Viewer().createASCII(path, comm=comm)
        solver.ksp.view(viewer)
        viewer.destroy()
    assert not any(PETSc.Options().hasName(name) for name in ppe.GMRES_ORTHOGONALISATION)
    comm.barrier()
    return next(line for line in open(path) if "Gram-Schmidt" in line).strip().lower()


def test_gmres_refines_its_gram_schmidt_unless_told_otherwise(comm, mpi_tmp_path):
    """GMRES gets classical Gram-Schmidt with a second pass where needed
    (``ppe.GMRES_REFINEMENT``: without it GMRES stalled on a Rayleigh-Taylor step,
    tests/test_two_phase.py); an orthogonalisation the case asks for stands."""
    default = _orthogonalisation(comm, mpi_tmp_path, {"ksp_type": "gmres"})
    assert "classical" in default and "refinement when needed" in default
    assert "no iterative refinement" in _orthogonalisation(
        comm, mpi_tmp_path, {"ksp_type": "gmres", "ksp_gmres_cgs_refinement_type": "refine_never"})
    assert "modified gram-schmidt" in _orthogonalisation(
        comm, mpi_tmp_path, {"ksp_type": "gmres", "ksp_gmres_modifiedgramschmidt": True})


@pytest.mark.parametrize("extra", [0, 3])
def test_a_set_up_is_kept_until_a_solve_takes_more_than_the_allowed_extra_iterations(comm,
                                                                                     extra):
    """``mpisph_pc_reuse_extra`` (default ``PC_REUSE_EXTRA_ITERATIONS``): a reused set-up
    serves the next step while the last solve took at most that many iterations more
    than the one after the set-up, and is dropped after one that took more."""
    c = periodic_cloud(comm, 2, 16, perturb=0.1)
    n = c.n_owned
    rhs = centred(comm, -manufactured(c.x[:n]))
    with PressureSolver(comm, PETSc, SOLVER, null_space=True) as default:
        assert default.reuse_extra_iterations == ppe.PC_REUSE_EXTRA_ITERATIONS
    with PressureSolver(comm, PETSc, {**SOLVER, "mpisph_pc_reuse_extra": extra},
                        null_space=True) as solver:
        assert solver.reuse_extra_iterations == extra
        solver.set_matrix(rippled_rows(c, 0.0), c.n_global, row_ids=c.ids[:n])
        _, fresh = solver.solve(rhs, np.zeros(n), step=1)
        assert solver.may_reuse_next
        solver._last_iterations = fresh + extra      # as a later, harder solve leaves it
        assert solver.may_reuse_next
        solver._last_iterations = fresh + extra + 1
        assert not solver.may_reuse_next
    from mpisph.errors import CaseError
    with pytest.raises(CaseError, match="mpisph_pc_reuse_extra must be an integer >= 0"):
        PressureSolver(comm, PETSc, {**SOLVER, "mpisph_pc_reuse_extra": -1}, null_space=True)
