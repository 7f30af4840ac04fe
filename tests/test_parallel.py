"""Parallel correctness: the same simulation on 1, 2 and 3 ranks; migration and rebalancing."""
import io
import os
import subprocess

import numpy as np
import pytest

from mpisph.case import load_case
from mpisph.io import read_snapshot, snapshot_path
from mpisph.parallel import global_count
from mpisph.simulation import Simulation

from conftest import MPI_ENV, PETSc, PYTHON, REPO

CASE = os.path.join(REPO, "runs", "taylor_green.toml")


def by_id(snapshot):
    order = np.argsort(snapshot["id"])
    return {k: snapshot[k][order] for k in ("id", "x", "v", "p")}


@pytest.mark.serial
def test_taylor_green_is_rank_invariant(tmp_path):
    """40 steps on 1, 2 and 3 ranks (solver rtol 1e-12): x, v, p agree by id to 1e-8."""
    results = []
    for n in (1, 2, 3):
        out = tmp_path / f"n{n}"
        run = subprocess.run(
            ["mpirun", "-n", str(n), PYTHON, "-m", "mpisph", CASE, "-o", str(out),
             "--set", "time.end=0.1", "--set", "solver.rtol=1e-12", "--set", "output.every=20"],
            capture_output=True, text=True, cwd=REPO, timeout=300, env=dict(os.environ, **MPI_ENV))
        assert run.returncode == 0, run.stderr
        results.append(by_id(read_snapshot(snapshot_path(str(out), 40))))
    reference = results[0]
    for other in results[1:]:
        assert np.array_equal(other["id"], reference["id"])
        for k in ("x", "v", "p"):
            scale = np.abs(reference[k]).max()
            difference = other[k] - reference[k]
            if k == "x":   # the unit box is periodic: x = 0 and x = 1 are one position
                difference -= np.rint(difference)
            assert np.abs(difference).max() < 1e-8 * scale, k


@pytest.mark.mpi3
def test_migration_keeps_particles_and_rebalances(comm, mpi_tmp_path):
    """A uniform drift carries every particle across the rank boundaries; a tight
    imbalance bound makes the lattice-plane granularity trigger rebalancing."""
    case = load_case(CASE, [
        "time.end=0.3", "time.dt=0.01", "shifting.enabled=false", "output.every=0",
        'initial.velocity=["1.0", "0.5"]', 'initial.pressure="0"',
        "phases.fluid.viscosity=0.0", "decomposition.imbalance=0.02", "particles.spacing=0.04"])
    with Simulation(comm, case, mpi_tmp_path, PETSc, overwrite=True, out=io.StringIO()) as sim:
        ids_before = np.sort(np.concatenate(comm.allgather(sim.particles["id"])))
        sim.run()
        ids_after = np.sort(np.concatenate(comm.allgather(sim.particles["id"])))
        rebalances = sim.decomposition.rebalance_count
        x = sim.particles["x"]
        owners = sim.decomposition.owner_of(sim.box.wrap(x))
        v = sim.particles["v"]
        balanced = sim.decomposition.rebalance(sim.particles)
        counts = comm.allgather(len(balanced))
    assert np.array_equal(ids_before, ids_after)
    assert global_count(comm, len(x)) == len(ids_before)
    # every particle is on the rank that owns its (wrapped) position, bar those that
    # moved during the last step (migration happens at the start of a step)
    assert np.mean(owners == comm.rank) > 0.8
    # the drift keeps the velocity exactly uniform: no pressure, no deformation
    assert np.abs(v - np.array([1.0, 0.5])).max() < 1e-9
    if comm.size > 1:
        assert rebalances > 0
        # cuts fall between lattice planes: the bound holds up to one plane (25 particles)
        assert max(counts) / np.mean(counts) - 1 <= 0.02 + 25 / np.mean(counts)


@pytest.mark.mpi3
def test_global_max_norm_is_the_longest_row_over_all_ranks(comm):
    from mpisph.parallel import global_max_norm
    rng = np.random.default_rng(3)
    every = rng.normal(size=(3 * 50, 3))
    every[77] = [3.0, -4.0, 12.0]                       # norm 13, the longest
    mine = every[comm.rank::comm.size]
    assert global_max_norm(comm, mine) == pytest.approx(13.0, rel=1e-15)
    assert global_max_norm(comm, mine[:, :2] * 0.0) == 0.0
    assert global_max_norm(comm, np.zeros((0, 2))) == 0.0   # no rows anywhere


@pytest.mark.mpi3
def test_the_set_up_is_reused_on_several_ranks_as_on_one(comm, mpi_tmp_path):
    """Between two set-ups of BoomerAMG the particles stay on their ranks and in their
    places (the migration waits: ``MIGRATION_DRIFT``), so the PPE's rows keep their
    unknowns and the set-up serves more steps on several ranks, as on one, until a
    particle strays too far for the halo.  A migration every step (particles cross the
    cuts of this case every step) gave the rows other unknowns every step: 12 set-ups in
    12 steps on 2 and 3 ranks."""
    from mpisph.ppe import PC_REUSE_STEPS
    from mpisph.simulation import REORDER_EVERY
    case = load_case(CASE, ["time.max_steps=12", "output.every=0"])
    with Simulation(comm, case, mpi_tmp_path, PETSc, overwrite=True, out=io.StringIO()) as sim:
        assert (sim.decomposition.drift > 0) == (comm.size > 1)
        sim.run()
        setups, steps = sim.solver.setups_made, sim.step
        owned = np.concatenate(comm.allgather(sim.particles["id"]))
    assert PC_REUSE_STEPS == 8 and REORDER_EVERY == 18 and steps == 12
    if comm.size == 1:
        # a set-up at step 1 serves steps 2-9 at most, the next comes at step 10 at the
        # latest, or earlier where an iteration rise cut the reuse short (measured: 2)
        assert 2 <= setups <= 3
    else:
        # particles of this case move up to 0.125 h a step: four steps after a
        # set-up they may be 0.5 h (MIGRATION_DRIFT) outside their sub-box, so a
        # migration, and with it a set-up, comes every 3-5 steps (it was every step;
        # measured: 3 on 2 and on 3 ranks)
        assert 3 <= setups <= 5
    assert np.array_equal(np.sort(owned), np.arange(len(owned)))   # each particle once


@pytest.mark.mpi3
def test_snapshots_hold_positions_in_the_periodic_box(comm, mpi_tmp_path):
    """On a step without a migration a particle that crossed a periodic face stays
    where it is (``Simulation._rows_stay``), outside the box by up to the drift; its
    snapshot still puts it in the box, as one rank's always did."""
    case = load_case(CASE, ["time.max_steps=8", "output.every=1"])
    with Simulation(comm, case, mpi_tmp_path, PETSc, overwrite=True, out=io.StringIO()) as sim:
        sim.run()
        lower, upper = sim.box.lower, sim.box.upper
    for step in range(9):
        x = read_snapshot(snapshot_path(str(mpi_tmp_path), step))["x"]
        assert np.all((x >= lower) & (x < upper)), step
