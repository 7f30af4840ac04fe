"""CPU time of the halo pattern's build (``Decomposition.build_halo``) against the rank
count: 3D periodic unit box, a lattice of about PER_RANK particles a rank, halo width
3.5 dx (the search radius at h = dx).  Prints one line: ranks, particles, halo copies a
rank and the slowest rank's CPU seconds (best of 3 builds).  Local work only (PETSc is
not loaded), so oversubscribed runs on a small machine still time it:

    mpirun -n 64 --oversubscribe .venv/bin/python runs/bench_halo_build.py [PER_RANK]
"""
import argparse
import time

import numpy as np
from mpi4py import MPI

from mpisph.decomposition import Decomposition
from mpisph.domain import Box
from mpisph.particles import ParticleSet


def main(per_rank: int) -> None:
    comm = MPI.COMM_WORLD
    n_side = int(round((per_rank * comm.size) ** (1 / 3)))
    dx = 1.0 / n_side
    box = Box([0.0] * 3, [1.0] * 3, (True,) * 3)
    axis = np.arange(n_side) * dx
    x = np.stack(np.meshgrid(axis, axis, axis, indexing="ij"), -1).reshape(-1, 3)
    mine = np.array_split(np.arange(len(x)), comm.size)[comm.rank]
    particles = ParticleSet({"x": x[mine], "id": mine.astype(np.int64)})
    decomposition = Decomposition(comm, box, halo_width=3.5 * dx, min_width=dx)
    decomposition.partition(particles["x"])
    particles = decomposition.migrate(particles)
    best = float("inf")
    for _ in range(3):
        comm.Barrier()
        start = time.process_time()
        halo = decomposition.build_halo(particles["x"])
        best = min(best, time.process_time() - start)
    slowest = comm.reduce(best, op=MPI.MAX)
    copies = comm.reduce(halo.n, op=MPI.SUM)
    if comm.rank == 0:
        print(f"ranks {comm.size:4d}  particles {len(x):9d}  halo copies/rank "
              f"{copies / comm.size:8.0f}  build_halo CPU s (slowest rank) {slowest:.4f}")


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("per_rank", nargs="?", type=int, default=20000,
                        help="particles a rank (default 20000)")
    main(parser.parse_args().per_rank)
