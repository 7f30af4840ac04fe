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
    box = load_case(CASE).box
    for other in results[1:]:
        assert np.array_equal(other["id"], reference["id"])
        for k in ("x", "v", "p"):
            scale = np.abs(reference[k]).max()
            difference = other[k] - reference[k]
            if k == "x":   # the box is periodic: x = 0 and x = 1 are one position
                difference = box.minimum_image(difference)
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
        outside, drift = sim.decomposition.farthest_outside(x), sim.decomposition.drift
        v = sim.particles["v"]
        balanced = sim.decomposition.rebalance(sim.particles)
        counts = comm.allgather(len(balanced))
    assert np.array_equal(ids_before, ids_after)
    assert global_count(comm, len(x)) == len(ids_before)
    # every particle is on the rank that owns its (wrapped) position, bar those that a
    # step without a migration left within the drift outside its sub-box (checked at the
    # start of a step: the last step's move, 0.01 * |(1, 0.5)|, may come on top)
    assert drift > 0 and outside <= drift + 0.01 * np.hypot(1.0, 0.5) * (1 + 1e-9)
    assert np.mean(owners == comm.rank) > 0.5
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
    places (the migration waits: ``MIGRATION_DRIFT``, on one rank too since session 31,
    where it keeps the search), so the PPE's rows keep their unknowns and the set-up
    serves as many steps on several ranks as on one, until a particle strays too far
    for the halo.  A migration every step (particles cross the cuts of this case every
    step) gave the rows other unknowns every step."""
    from mpisph.ppe import PC_REUSE_STEPS
    from mpisph.simulation import REORDER_EVERY
    case = load_case(CASE, ["time.max_steps=26", "output.every=0"])
    with Simulation(comm, case, mpi_tmp_path, PETSc, overwrite=True, out=io.StringIO()) as sim:
        assert sim.decomposition.drift > 0
        sim.run()
        setups, steps = sim.solver.setups_made, sim.step
        owned = np.concatenate(comm.allgather(sim.particles["id"]))
    assert PC_REUSE_STEPS == 8 and REORDER_EVERY == 18 and steps == 26
    # a set-up at step 1 serves steps 2-9 at most, the next comes at step 10 at the
    # latest (or earlier where an iteration rise cut the reuse short), the reordering
    # sets up at step 19: 3 at least.  On several ranks as on one: particles of this case
    # move up to 0.125 h a step, eight steps after a set-up at most 1 h
    # (MIGRATION_DRIFT) outside their sub-box.  Measured since session 33's interpolation
    # (ppe.BOOMERAMG_DEFAULTS): 4 on 2 and 3 ranks (steps 1, 7 or 8, 15 or 16, 19), 5 on
    # one, whose last reuse an iteration rise cut at step 25 (1, 8, 16, 19, 26; 4 before).
    # With 0.5 h (until session 31) a migration, and with it a set-up, came every 5-6
    # steps on several ranks: 6 on 2 and on 3; before session 26 every step.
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


# just inside the support: a lattice's pairs at exactly 3h fall either side by round-off
WITHIN_SUPPORT = 1.0 - 1e-9


def _pairs_within_support(nb, x_all, n_owned):
    """Per owned particle: how many of the kept search's pairs lie within the kernel
    support at ``x_all``, and the sum of their distances."""
    from mpisph.kernel import SUPPORT
    rows = np.repeat(np.arange(n_owned), np.diff(nb.pairs.row_start))
    r = np.linalg.norm(x_all[rows] - x_all[nb.pairs.j], axis=1)
    inside = r < WITHIN_SUPPORT * SUPPORT * nb.h
    return (np.bincount(rows[inside], minlength=n_owned),
            np.bincount(rows[inside], weights=r[inside], minlength=n_owned))


def _periodic_pairs_within_support(comm, x_owned, ids, box, h):
    """The same from every rank's positions, by brute force on the minimum image."""
    from mpisph.kernel import SUPPORT
    every = np.concatenate(comm.allgather(x_owned))
    every_id = np.concatenate(comm.allgather(ids))
    d = x_owned[:, None, :] - every[None, :, :]
    d -= box.length * np.rint(d / box.length)
    r = np.linalg.norm(d, axis=2)
    inside = (r < WITHIN_SUPPORT * SUPPORT * h) & (ids[:, None] != every_id[None, :])
    return inside.sum(axis=1), np.where(inside, r, 0.0).sum(axis=1)


@pytest.mark.mpi3
@pytest.mark.parametrize("settings", [
    ["time.max_steps=20"],
    # a uniform drift of 0.28 h a step: more than half the skin, beyond the
    # decomposition's drift within two steps, across the cuts and the periodic faces
    ["time.max_steps=12", "time.dt=0.01", "shifting.enabled=false", "particles.spacing=0.04",
     'initial.velocity=["1.0", "0.5"]', 'initial.pressure="0"', "phases.fluid.viscosity=0.0"],
])
def test_a_kept_search_holds_every_pair_within_the_support(comm, mpi_tmp_path, monkeypatch,
                                                            settings):
    """A step without a migration keeps the last search (``Neighbourhood.refresh``), and
    the search is made again mid-step once the particles have moved half its skin: at
    every position a step uses (x^n, x*, x^{n+1}) the pairs within the kernel's support
    are those of a brute-force search on all particles, on 1, 2 and 3 ranks, where
    particles drift outside their sub-boxes by up to the decomposition's drift and
    beyond it mid-step (``Neighbourhood.valid_skin``)."""
    from mpisph.integrator import Neighbourhood
    checked, outside = [], []
    positions = Neighbourhood.positions

    def checked_positions(nb, x_owned):
        x_all = positions(nb, x_owned)
        n = len(x_owned)
        kept = _pairs_within_support(nb, x_all, n)
        brute = _periodic_pairs_within_support(comm, x_owned, nb.ids, nb.decomposition.box, nb.h)
        checked.append(bool(np.array_equal(kept[0], brute[0])
                            and np.allclose(kept[1], brute[1], rtol=1e-12, atol=0.0)))
        outside.append(nb.decomposition.farthest_outside(x_owned))
        return x_all

    monkeypatch.setattr(Neighbourhood, "positions", checked_positions)
    builds = []
    build = Neighbourhood.build
    monkeypatch.setattr(Neighbourhood, "build",
                        lambda nb, *a, **k: (builds.append(1), build(nb, *a, **k))[1])
    case = load_case(CASE, [*settings, "output.every=0"])
    with Simulation(comm, case, mpi_tmp_path, PETSc, overwrite=True, out=io.StringIO()) as sim:
        sim.run()
        steps, drift = sim.step, sim.decomposition.drift
    # x^n, x* and, with the shift, x^{n+1}
    assert len(checked) == (3 if len(settings) == 1 else 2) * steps
    assert all(comm.allgather(all(checked)))
    if len(settings) == 1:   # 0.125 h a step: a search serves about two steps
        assert len(builds) < 0.7 * steps
    else:   # particles outside their sub-box by more than the drift somewhere
        assert max(outside) > drift


@pytest.mark.mpi3
def test_a_kept_search_has_its_halo_constants_refreshed(comm, mpi_tmp_path, monkeypatch):
    """Masses and densities may change from step to step (two phases: a particle that
    changes phase, the mass redistribution (25)); a step that keeps the last search
    exchanges them again, so the halo's copies are the owners' values at every
    position a step uses.  Here every step scales them (volumes unchanged), in place."""
    from mpisph.integrator import Neighbourhood
    agree, kept = [], []
    positions = Neighbourhood.positions
    rows_stay = Simulation._rows_stay
    state = {}

    def checked_positions(nb, x_owned):
        x_all = positions(nb, x_owned)
        p, n = state["sim"].particles, len(x_owned)
        agree.append(all(np.array_equal(nb.constants[k][:n], p[k])
                         and np.array_equal(nb.constants[k][n:], nb.halo.exchange(p[k]))
                         for k in ("mass", "rho", "mu")))
        return x_all

    def changed_before(sim):
        for name in ("mass", "rho"):
            sim.particles[name] *= 1.01
        return rows_stay(sim)

    refresh = Neighbourhood.refresh
    monkeypatch.setattr(Neighbourhood, "positions", checked_positions)
    monkeypatch.setattr(Simulation, "_rows_stay", changed_before)
    monkeypatch.setattr(Neighbourhood, "refresh",
                        lambda nb, *a: (kept.append(1), refresh(nb, *a))[1])
    case = load_case(CASE, ["time.max_steps=12", "output.every=0"])
    with Simulation(comm, case, mpi_tmp_path, PETSc, overwrite=True, out=io.StringIO()) as sim:
        state["sim"] = sim
        sim.run()
    assert len(agree) == 3 * 12 and all(comm.allgather(all(agree)))
    assert len(kept) > 0
