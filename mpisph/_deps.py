"""Import the Debian-packaged parallel stack (PETSc, MPI, parallel HDF5).

petsc4py, mpi4py and h5py come from Debian's packages, not from PyPI (pip would
build PETSc and a second MPI from source).  Two quirks are handled here so that
users never set variables by hand:

* petsc4py needs ``PETSC_DIR`` when the ``petsc-dev`` link ``/usr/lib/petsc``
  is absent (a no-recommends install);
* Debian's ``h5py`` picks its serial build unless MPI is detected in the
  environment, so ``H5PY_ALWAYS_USE_MPI`` asks for the ``mpio`` build.
"""
from __future__ import annotations

import glob
import os
import sys

_INSTALL_HINT = "install it with 'make setup' (apt package {pkg})"


class MissingDependency(ImportError):
    """A Debian package mpisph needs is not installed."""


def debian_petsc_dir() -> str | None:
    """The newest of Debian's real-valued PETSc installations, or None."""
    found = sorted(glob.glob("/usr/lib/petscdir/petsc*/*-linux-gnu-real"))
    return found[-1] if found else None


def _set_petsc_dir() -> None:
    if os.path.exists("/usr/lib/petsc/lib"):
        return
    petsc_dir = os.environ.get("PETSC_DIR")
    if not petsc_dir:
        petsc_dir = debian_petsc_dir()
        if petsc_dir is None:
            return
        os.environ["PETSC_DIR"] = petsc_dir
    # Debian's petsc4py.pth reads PETSC_DIR when Python starts, before us, and a
    # process can get it only later (pytest-xdist's workers do): add the path it
    # would have added.
    site = os.path.join(petsc_dir, "lib", "python3", "dist-packages")
    if os.path.isdir(site) and site not in sys.path:
        sys.path.append(site)


def _require(module: str, pkg: str):
    try:
        return __import__(module)
    except ImportError as exc:
        raise MissingDependency(
            f"mpisph needs {module} ({exc}); " + _INSTALL_HINT.format(pkg=pkg)) from None


def init_petsc(argv: list[str] | None = None):
    """Initialise petsc4py with ``argv`` (PETSc options) and return ``PETSc``.

    Must run before the first ``from petsc4py import PETSc`` for command-line
    options to reach PETSc's options database.
    """
    _set_petsc_dir()
    # before PETSc loads libgomp and perhaps OpenBLAS, which read their variables then
    one_thread_per_rank()
    petsc4py = _require("petsc4py", "python3-petsc4py")
    if "petsc4py.PETSc" not in sys.modules:
        petsc4py.init([sys.argv[0] if sys.argv else "mpisph"] + list(argv or []))
    from petsc4py import PETSc
    release_freed_memory()
    return PETSc


THREAD_VARIABLES = ("OPENBLAS_NUM_THREADS", "GOTO_NUM_THREADS", "OMP_NUM_THREADS")
"""The variables OpenBLAS and OpenMP read for their thread counts.  If any is set, the
user's choice stands and ``one_thread_per_rank`` changes nothing."""

OPENBLAS_SETTERS = ("openblas_set_num_threads", "openblas_set_num_threads64_",
                    "scipy_openblas_set_num_threads64_")
"""OpenBLAS's thread-count setter: Debian's, and the 64-bit-index builds pip's numpy
bundles."""


def _loaded_libraries() -> list[str]:
    """Paths of the shared libraries mapped into this process (Linux's /proc/self/maps;
    empty elsewhere)."""
    try:
        with open("/proc/self/maps") as f:
            fields = [line.split(None, 5) for line in f]
    except OSError:
        return []
    paths = {f[5].strip() for f in fields if len(f) == 6}
    return sorted(p for p in paths if p.startswith("/") and ".so" in os.path.basename(p))


def _openblas_libraries():
    """(path, ctypes handle, the name of its thread-count setter) of every OpenBLAS
    mapped into this process (dlopen of a loaded library returns it, loads nothing)."""
    import ctypes
    for path in _loaded_libraries():
        if "blas" not in os.path.basename(path):
            continue
        try:
            library = ctypes.CDLL(path)
        except OSError:
            continue
        for name in OPENBLAS_SETTERS:
            if hasattr(library, name):
                yield path, library, name
                break


def blas_threads() -> int | None:
    """The most threads an OpenBLAS loaded in this process runs (None: none loaded or
    not asked; the benchmark records it)."""
    counts = [library.openblas_get_num_threads() for _, library, _ in _openblas_libraries()
              if hasattr(library, "openblas_get_num_threads")]
    return max(counts) if counts else None


def one_thread_per_rank(environ=os.environ) -> list[str]:
    """Keep BLAS and OpenMP to one thread in each process: mpisph runs one MPI rank a core.

    Debian's default BLAS is OpenBLAS's pthreads build (``libblas.so.3``, numpy's and
    PETSc's), which starts a thread for every core the process may run on and splits
    the vector operations of PETSc's Krylov solve between them from about 10^4 entries
    on; its threads spin between calls.  Open MPI binds a rank to one core only up to
    two ranks (from three on to a socket; to nothing with ``--bind-to none``): 3 ranks
    on this 2-core machine had two threads each, 64 on a two-socket node would have 32.
    One process outside mpirun at 10^5 particles used 1.6-1.7 CPU seconds per wall
    second (session 32, the benchmark's ``cpu s`` column).

    Sets ``OMP_NUM_THREADS`` and ``OPENBLAS_NUM_THREADS`` to 1 (for libraries loaded
    later, which read them as they load, and for child processes) and calls OpenBLAS's
    setter in every OpenBLAS already loaded (numpy imported first); returns those
    libraries' paths.  Nothing changes where the user set any of ``THREAD_VARIABLES``.
    Called by ``init_petsc``."""
    if any(name in environ for name in THREAD_VARIABLES):
        return []
    environ["OMP_NUM_THREADS"] = environ["OPENBLAS_NUM_THREADS"] = "1"
    limited = []
    for path, library, setter in _openblas_libraries():
        getattr(library, setter)(1)
        limited.append(path)
    return limited


MMAP_THRESHOLD = 1 << 20
"""Bytes from which glibc's malloc maps a block on its own, returned to the OS when freed
(also the heap's trim threshold).  32 MiB, glibc's largest default, made the step 9-17%
faster (the per-particle temporaries and hypre's allocations reuse the heap's mapped
pages instead of faulting fresh ones), but the peak at 10^6 then grew with the run's
length: 1,820 B a particle after 3 steps, 1,998 after 25, 2,328 after 50, against 1,689,
1,893 and 1,906 at 1 MiB (docs/performance-history.md, eleventh round)."""

RELEASE_MEMORY_VARIABLE = "MPISPH_RELEASE_MEMORY"
"""Set to 0 to keep SuperLU_DIST's malloc settings: faster, more memory (docs/performance-history.md)."""


def release_freed_memory() -> bool:
    """Let glibc's malloc give freed memory back to the OS again (Linux; False elsewhere).

    Loading Debian's PETSc loads SuperLU_DIST, which sets ``mallopt(M_MMAP_MAX, 0)``
    and ``M_TRIM_THRESHOLD = -1`` for its own speed: from then on no freed block
    goes back to the OS and every step's temporaries (pair geometries, matrix
    rows) pile up in a heap that only grows.  Restoring mapped blocks from
    ``MMAP_THRESHOLD`` on and trimming the heap's top cut the 2D benchmark's peak
    memory at 10^6 particles (docs/performance-history.md), at a price: every step's
    large temporaries are fresh pages again (2D, 10^6: 16% slower).
    ``MPISPH_RELEASE_MEMORY=0`` keeps SuperLU_DIST's settings.  Called by ``init_petsc``.
    """
    if os.environ.get(RELEASE_MEMORY_VARIABLE, "1").strip() == "0":
        return False
    import ctypes
    try:
        mallopt = ctypes.CDLL(None).mallopt
    except (OSError, AttributeError):
        return False
    M_TRIM_THRESHOLD, M_MMAP_THRESHOLD, M_MMAP_MAX = -1, -3, -4
    return bool(mallopt(M_MMAP_MAX, 65536) and mallopt(M_MMAP_THRESHOLD, MMAP_THRESHOLD)
                and mallopt(M_TRIM_THRESHOLD, MMAP_THRESHOLD))


HUGE_PAGES_VARIABLE = "MPISPH_HUGE_PAGES"
"""Set to 0 to run without ``HUGE_PAGE_TUNABLE`` (``exec_with_huge_pages``)."""

HUGE_PAGE_TUNABLE = "glibc.malloc.hugetlb=1"
"""glibc's (2.35 on) tunable for malloc to madvise(MADV_HUGEPAGE) its mappings from 2 MiB
on and its heap's growth, for transparent huge pages where the kernel grants them only
on request (``madvise`` mode, Debian's default).  BoomerAMG's set-up allocates its
hierarchy afresh every step: 2D Taylor-Green on 1 rank, 10^6 particles, 179,000 minor
page faults a step fell to 56,000 and the step from 3.56-3.64 to 3.20-3.39 s, the peak
1,686 to 1,691 B a particle (1,904 to 1,906 after 50 steps); 10^5 2-3% faster; 2 ranks
at 2.5x10^5 0.66-0.75 to 0.58-0.61 s (docs/performance-history.md, thirteenth round).
Read by glibc only as the process starts: hence the re-execution."""

THP_MODE_FILE = "/sys/kernel/mm/transparent_hugepage/enabled"


def huge_page_environment(environ, libc: tuple[str, str], thp_mode: str | None) -> dict | None:
    """The environment to re-execute with for ``HUGE_PAGE_TUNABLE`` (``environ`` with it
    added to ``GLIBC_TUNABLES``), or None where it would change nothing or is not
    wanted: not glibc >= 2.35, transparent huge pages not in ``madvise`` mode
    (``thp_mode``: the text of ``THP_MODE_FILE``, the mode in brackets), the tunable
    already set (this process is the re-executed one), or ``MPISPH_HUGE_PAGES=0``."""
    if environ.get(HUGE_PAGES_VARIABLE, "1").strip() == "0":
        return None
    name, version = libc
    try:
        if name != "glibc" or tuple(int(v) for v in version.split(".")[:2]) < (2, 35):
            return None
    except ValueError:
        return None
    if thp_mode is None or "[madvise]" not in thp_mode:
        return None
    tunables = environ.get("GLIBC_TUNABLES", "")
    if "glibc.malloc.hugetlb" in tunables:
        return None
    env = dict(environ)
    env["GLIBC_TUNABLES"] = f"{tunables}:{HUGE_PAGE_TUNABLE}" if tunables else HUGE_PAGE_TUNABLE
    return env


def exec_with_huge_pages() -> None:
    """Re-execute this process (the same command line, ``sys.orig_argv``) with
    ``HUGE_PAGE_TUNABLE`` where ``huge_page_environment`` says so; return where not, or
    if the execution fails.  Call first thing in a command's entry point, before MPI
    starts: the process keeps its id, so mpirun and srun still know the rank."""
    if not sys.platform.startswith("linux") or not getattr(sys, "orig_argv", None):
        return
    import platform
    try:
        with open(THP_MODE_FILE) as f:
            thp_mode = f.read()
    except OSError:
        thp_mode = None
    env = huge_page_environment(os.environ, platform.libc_ver(), thp_mode)
    if env is None or not sys.executable:
        return
    sys.stdout.flush()
    sys.stderr.flush()
    try:
        os.execve(sys.executable, [sys.executable, *sys.orig_argv[1:]], env)
    except OSError:
        return


def mpi():
    """Return mpi4py's ``MPI`` module."""
    _require("mpi4py", "python3-mpi4py")
    from mpi4py import MPI
    return MPI


def h5py():
    """Return the MPI-enabled h5py build (``mpio`` driver)."""
    os.environ.setdefault("H5PY_ALWAYS_USE_MPI", "1")
    mod = _require("h5py", "python3-h5py-mpi")
    return mod


def numba():
    """Return numba, which compiles the pair kernels (``mpisph._compiled``)."""
    return _require("numba", "python3-numba")
