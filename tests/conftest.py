"""Shared fixtures: one suite for every rank count (pytest and mpirun -n N pytest)."""
from __future__ import annotations

import gc
import os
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


def pytest_collection_modifyitems(config, items):
    if COMM.size > 1:
        skip = pytest.mark.skip(reason="needs exactly one rank")
        for item in items:
            if "serial" in item.keywords:
                item.add_marker(skip)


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


@pytest.fixture
def mpi_tmp_path():
    """A temporary directory shared by every rank (made on rank 0, broadcast)."""
    with temporary_directory(COMM) as path:
        yield path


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
