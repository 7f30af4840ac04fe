"""mpisph._deps: the Debian stack imports however the process got its environment."""
import json
import os
import subprocess

import pytest

from conftest import PYTHON, REPO
from mpisph._deps import debian_petsc_dir


@pytest.mark.serial
def test_petsc_imports_when_petsc_dir_is_set_after_python_started():
    """Debian's petsc4py.pth reads PETSC_DIR as Python starts; a process that gets it
    only later (pytest-xdist's workers did) must still import petsc4py."""
    petsc_dir = debian_petsc_dir()
    assert petsc_dir is not None, "Debian's PETSc is not installed"
    env = {k: v for k, v in os.environ.items() if k != "PETSC_DIR"}
    code = (f"import os; os.environ['PETSC_DIR'] = {petsc_dir!r}\n"
            "from mpisph._deps import init_petsc\n"
            "print(init_petsc([]).Sys.getVersion())")
    run = subprocess.run([PYTHON, "-c", code], capture_output=True, text=True, cwd=REPO,
                         env=env, timeout=120)
    assert run.returncode == 0, run.stderr
    assert run.stdout.strip().startswith("(3,")


MADVISE = "always [madvise] never\n"


@pytest.mark.parametrize("environ, libc, thp, expected", [
    ({}, ("glibc", "2.36"), MADVISE, "glibc.malloc.hugetlb=1"),
    # the user's tunables are kept
    ({"GLIBC_TUNABLES": "glibc.malloc.arena_max=2"}, ("glibc", "2.35"), MADVISE,
     "glibc.malloc.arena_max=2:glibc.malloc.hugetlb=1"),
    # the re-executed process (or a user's own setting) is left as it is
    ({"GLIBC_TUNABLES": "glibc.malloc.hugetlb=0"}, ("glibc", "2.36"), MADVISE, None),
    ({"MPISPH_HUGE_PAGES": "0"}, ("glibc", "2.36"), MADVISE, None),
    ({}, ("glibc", "2.34"), MADVISE, None),        # no such tunable before 2.35
    ({}, ("", ""), MADVISE, None),                  # musl, or unknown
    ({}, ("glibc", "2.36"), "[always] madvise never\n", None),   # huge pages anyway
    ({}, ("glibc", "2.36"), "always madvise [never]\n", None),
    ({}, ("glibc", "2.36"), None, None),            # no THP file
])
def test_huge_pages_are_asked_for_only_where_they_change_something(environ, libc, thp,
                                                                   expected):
    from mpisph._deps import huge_page_environment
    env = huge_page_environment(environ, libc, thp)
    if expected is None:
        assert env is None
    else:
        assert env["GLIBC_TUNABLES"] == expected
        assert {k: v for k, v in env.items() if k != "GLIBC_TUNABLES"} == {
            k: v for k, v in environ.items() if k != "GLIBC_TUNABLES"}


@pytest.mark.serial
@pytest.mark.parametrize("opt_out", [False, True])
def test_the_entry_point_reexecutes_itself_with_the_tunable_and_its_command_line(opt_out):
    """exec_with_huge_pages re-executes the same command line (here -c and an argument)
    once, with GLIBC_TUNABLES as huge_page_environment gives it; MPISPH_HUGE_PAGES=0
    (or a machine where it would change nothing) runs on as it is."""
    import platform
    from mpisph._deps import THP_MODE_FILE, huge_page_environment
    env = {k: v for k, v in os.environ.items()
           if k not in ("GLIBC_TUNABLES", "MPISPH_HUGE_PAGES")}
    if opt_out:
        env["MPISPH_HUGE_PAGES"] = "0"
    thp = open(THP_MODE_FILE).read() if os.path.exists(THP_MODE_FILE) else None
    expected = huge_page_environment(env, platform.libc_ver(), thp)
    code = ("import os, sys\n"
            "print('start', flush=True)\n"
            "from mpisph._deps import exec_with_huge_pages\n"
            "exec_with_huge_pages()\n"
            "print(sys.argv[1], os.environ.get('GLIBC_TUNABLES'))")
    run = subprocess.run([PYTHON, "-c", code, "an-argument"], capture_output=True, text=True,
                         cwd=REPO, env=env, timeout=60)
    assert run.returncode == 0, run.stderr
    tunables = None if expected is None else expected["GLIBC_TUNABLES"]
    starts = 1 if expected is None else 2
    assert run.stdout.splitlines() == ["start"] * starts + [f"an-argument {tunables}"]
    assert (expected is None) == opt_out or thp is None or "[madvise]" not in thp


THREAD_PROBE = """
import ctypes, json, os, sys
if sys.argv[1] == "numpy-first":
    import numpy
from mpisph._deps import _loaded_libraries, init_petsc
init_petsc([])
counts = [ctypes.CDLL(p).openblas_get_num_threads() for p in _loaded_libraries()
          if hasattr(ctypes.CDLL(p), "openblas_get_num_threads")]
print(json.dumps([counts, os.environ.get("OMP_NUM_THREADS")]))
"""


@pytest.mark.serial
@pytest.mark.parametrize("order", ["numpy-first", "petsc-first"])
@pytest.mark.parametrize("users", [None, "cores"])
def test_openblas_keeps_to_one_thread_a_rank_unless_the_user_set_it(order, users):
    """Debian's OpenBLAS (pthreads) starts a thread a core, which then spin beside every
    rank: after init_petsc each OpenBLAS loaded runs one thread, whether numpy loaded
    it first or PETSc did, and OMP_NUM_THREADS is 1; a user's OPENBLAS_NUM_THREADS stands."""
    from mpisph._deps import THREAD_VARIABLES
    env = {k: v for k, v in os.environ.items() if k not in THREAD_VARIABLES}
    if users is not None:   # OpenBLAS runs at most a thread a core
        if os.cpu_count() < 2:
            pytest.skip("one core: a user's count cannot differ from mpisph's")
        users = str(os.cpu_count())
        env["OPENBLAS_NUM_THREADS"] = users
    run = subprocess.run([PYTHON, "-c", THREAD_PROBE, order], capture_output=True,
                         text=True, cwd=REPO, env=env, timeout=120)
    assert run.returncode == 0, run.stderr
    counts, omp = json.loads(run.stdout)
    if not counts:
        pytest.skip("no OpenBLAS loaded (another BLAS is Debian's libblas.so.3 here)")
    if users is None:
        assert counts == [1] * len(counts) and omp == "1"
    else:
        assert counts == [int(users)] * len(counts) and omp is None


def test_thread_variables_the_user_set_are_left_alone():
    from mpisph._deps import one_thread_per_rank
    for name in ("OPENBLAS_NUM_THREADS", "GOTO_NUM_THREADS", "OMP_NUM_THREADS"):
        environ = {name: "4"}
        assert one_thread_per_rank(environ) == []
        assert environ == {name: "4"}
    environ = {}
    one_thread_per_rank(environ)
    assert environ == {"OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1"}
