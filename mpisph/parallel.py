"""Reductions over the communicator and the collective error discipline.

Every global quantity (dt, max speed, energies, counts) goes through these
helpers; ``any_rank`` lets a check that fails on one rank become an error on
every rank, so that no rank waits forever in a collective.
"""
from __future__ import annotations

import os
import shutil
import sys
import tempfile
from contextlib import contextmanager

import numpy as np

OPEN_MPI_ENV = {"OMPI_ALLOW_RUN_AS_ROOT": "1", "OMPI_ALLOW_RUN_AS_ROOT_CONFIRM": "1",
                "OMPI_MCA_rmaps_base_oversubscribe": "1"}
"""What Open MPI's mpirun needs to run as root and with more ranks than cores (both
refused by default); harmless otherwise.  For scripts and tests that launch mpirun."""


def mpirun_environment() -> dict:
    """os.environ plus :data:`OPEN_MPI_ENV`, for a subprocess that calls mpirun."""
    return dict(os.environ, **OPEN_MPI_ENV)


def mpisph_command(ranks: int, case: str, outdir: str, overrides=(),
                   python: str = sys.executable) -> list[str]:
    """``mpirun -n RANKS PYTHON -m mpisph CASE -o OUTDIR --overwrite --set ...``: a
    script's run of a case (run it with :func:`mpirun_environment`)."""
    args = ["mpirun", "-n", str(ranks), python, "-m", "mpisph", case, "-o", outdir, "--overwrite"]
    for item in overrides:
        args += ["--set", item]
    return args


def global_sum(comm, value):
    """Sum of a scalar or array over all ranks."""
    from mpi4py import MPI
    arr = np.asarray(value, dtype=np.float64)
    out = np.empty_like(arr)
    comm.Allreduce(arr, out, op=MPI.SUM)
    return out if out.ndim else float(out)


@contextmanager
def temporary_directory(comm, prefix: str = "mpisph-"):
    """A directory every rank sees (made by rank 0), removed when the block ends
    (collective: every rank leaves the block, as after a collective error)."""
    path = comm.bcast(tempfile.mkdtemp(prefix=prefix) if comm.rank == 0 else None, root=0)
    try:
        yield path
    finally:
        comm.barrier()
        if comm.rank == 0:
            shutil.rmtree(path, ignore_errors=True)


def global_max(comm, value: float) -> float:
    from mpi4py import MPI
    return float(comm.allreduce(float(value), op=MPI.MAX))


def global_max_norm(comm, vectors: np.ndarray) -> float:
    """The largest Euclidean norm of the rows of ``vectors`` (n, dim) over all ranks
    (0 with no rows anywhere): the fastest particle, the largest shift."""
    vectors = np.asarray(vectors, dtype=np.float64)
    # einsum: no (n, dim) temporary, and 8x faster than a sum over a short axis
    squared = np.einsum("ij,ij->i", vectors, vectors) if vectors.ndim == 2 else vectors * vectors
    return global_max(comm, float(np.sqrt(np.max(squared, initial=0.0))))


def global_min(comm, value: float) -> float:
    from mpi4py import MPI
    return float(comm.allreduce(float(value), op=MPI.MIN))


def global_count(comm, n: int) -> int:
    from mpi4py import MPI
    return int(comm.allreduce(int(n), op=MPI.SUM))


def first_failure(comm, message: str | None) -> str | None:
    """The message of the lowest rank whose local check failed, on every rank.

    Collective: every rank passes its own message (None when its check passed).
    """
    messages = comm.allgather(message)
    for m in messages:
        if m is not None:
            return m
    return None
