"""Shared fixtures: one suite for every rank count (pytest and mpirun -n N pytest)."""
from __future__ import annotations

import ast
import gc
import inspect
import os
import re
import shutil
import sys
import tempfile

import pytest

from mpisph._deps import init_petsc, mpi
from mpisph.parallel import temporary_directory

# every test under a wall-clock limit that holds inside MPI and PETSc (tests/timelimit.py)
pytest_plugins = ["timelimit"]

PETSc = init_petsc([])
MPI = mpi()
COMM = MPI.COMM_WORLD

# Hypothesis: CI (default) runs fixed, bounded examples; MPISPH_HYPOTHESIS_PROFILE=nightly many more.
from hypothesis import settings  # noqa: E402
settings.register_profile("ci", derandomize=True, deadline=None, database=None, max_examples=100)
settings.register_profile("nightly", deadline=None, max_examples=4000, print_blob=True)
settings.load_profile(os.environ.get("MPISPH_HYPOTHESIS_PROFILE", "ci"))


def pytest_configure(config):
    """Under mpirun every rank is a pytest of its own, and ranks sharing pytest's numbered
    temporary directories race to delete the old ones (a PytestWarning from rm_rf): each
    rank gets a base directory of its own, removed when the run ends (kept if it aborts)."""
    if COMM.size > 1 and config.option.basetemp is None:
        config.option.basetemp = tempfile.mkdtemp(prefix=f"mpisph-pytest-rank{COMM.rank}-")
        config._mpisph_basetemp = config.option.basetemp


def pytest_unconfigure(config):
    path = getattr(config, "_mpisph_basetemp", None)
    if path is not None:
        shutil.rmtree(path, ignore_errors=True)


_LAUNCH_WORDS = re.compile(r"\bmpirun\b|\bmpisph_command\b|\bsbatch\b|\bsrun\b")


def _launching_functions(module) -> set[str]:
    """Names of the module's functions that start MPI jobs of their own: those whose
    source names mpirun (or the helpers and job scripts that call it), and those that
    call one of them."""
    source = inspect.getsource(module)
    tree = ast.parse(source)
    bodies = {node.name: ast.get_source_segment(source, node) for node in tree.body
              if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef))}
    launching = {name for name, body in bodies.items() if _LAUNCH_WORDS.search(body)}
    grown = True
    while grown:
        callers = {name for name, body in bodies.items() if name not in launching
                   and any(re.search(rf"\b{callee}\b", body) for callee in launching)}
        launching |= callers
        grown = bool(callers)
    return launching


@pytest.hookimpl(tryfirst=True)
def pytest_collection_modifyitems(config, items):
    """Under mpirun, skip the tests marked serial.  On one rank, mark ``launches`` the
    tests that start MPI jobs of their own: make test-serial runs them one at a time
    after the others have run on every core, since a 3-rank job sharing 2 cores with
    another test ran 10-20 times slower (every rank waits at each collective for one
    that is descheduled).  A test that starts a single process (python -m mpisph on one
    rank, the plot command) runs with the others."""
    if COMM.size > 1:
        skip = pytest.mark.skip(reason="needs exactly one rank")
        for item in items:
            if "serial" in item.keywords:
                item.add_marker(skip)
        return
    by_module = {}
    for item in items:
        module = getattr(item, "module", None)
        if module is None:
            continue
        if module not in by_module:
            by_module[module] = _launching_functions(module)
        if getattr(item, "originalname", None) in by_module[module]:
            item.add_marker(pytest.mark.launches)


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_makereport(item, call):
    """Under mpirun, a test that fails on some ranks leaves the others waiting in its
    next collective for ever (a local assert before an allreduce: the 3-rank suite hung
    until killed).  A failure therefore prints its report and aborts every rank: the
    run fails at once, naming the test, instead of hanging until CI's time limit."""
    outcome = yield
    report = outcome.get_result()
    if COMM.size > 1 and report.failed:
        sys.stderr.write(f"\nrank {COMM.rank}: {item.nodeid} failed ({report.when}); "
                         f"aborting every rank:\n{report.longreprtext}\n")
        sys.stderr.flush()
        COMM.Abort(1)


@pytest.fixture
def comm():
    return COMM


def _fail_unless_alike(value, what: str) -> None:
    """Fail on every rank, naming each rank's ``value`` ("rank R WHAT VALUE"), unless all
    ranks hold the same: in one 3-rank CI run rank 1 found a run's files in a directory
    whose test wrote none (not reproduced since), as a rank out of step with rank 0's
    collectives would."""
    values = COMM.allgather(value)
    if len(set(values)) > 1:
        pytest.fail("ranks out of step: " + "; ".join(
            f"rank {rank} {what} {v}" for rank, v in enumerate(values)))


@pytest.fixture
def mpi_tmp_path():
    """A temporary directory shared by every rank (made on rank 0, broadcast)."""
    with temporary_directory(COMM) as path:
        _fail_unless_alike(path, "got")   # not another test's directory
        yield path


@pytest.fixture(autouse=True)
def _ranks_in_step(request):
    """Every rank at the same test before it starts (under mpirun)."""
    if COMM.size > 1:
        _fail_unless_alike(request.node.nodeid, "at")


@pytest.fixture(autouse=True)
def _collect_petsc_objects():
    # PETSc objects are collective: destroy leftovers on every rank together.
    yield
    gc.collect()
    COMM.barrier()


# Open MPI refuses root and more ranks than cores unless told (tests that launch mpirun)
from mpisph.parallel import OPEN_MPI_ENV as MPI_ENV  # noqa: E402
REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
PYTHON = sys.executable
