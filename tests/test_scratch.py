"""Scratch arrays (scratch.py): reuse, regrowth, and kernels writing into them."""
import numpy as np

from mpisph import operators as ops
from mpisph.kernel import SUPPORT
from mpisph.neighbours import find_pairs
from mpisph.ppe import SplitCSR, assemble_system
from mpisph.scratch import Scratch


def test_take_reuses_an_array_until_it_is_too_short_or_of_another_type():
    s = Scratch()
    a = s.take("a", 100, np.int32)
    assert len(a) >= 100 and a.dtype == np.int32
    assert s.take("a", 90, np.int32) is a               # shorter: the same array
    b = s.take("a", 10 * len(a), np.int32)                # longer: regrown
    assert b is not a and len(b) >= 10 * len(a)
    assert s.take("a", 10, np.float64).dtype == np.float64
    assert s.take("b", 5) is not s.take("a", 5)
    assert s.nbytes == sum(s.take(k, 1).nbytes for k in ("a", "b"))


def test_lend_lays_arrays_in_the_held_one_or_makes_new_ones():
    """``lend``: float64 arrays of the shapes asked for, one after another inside the array
    held under the name (writing one changes it, and no two overlap), or new arrays
    when that one is too short, of another type or not there."""
    s = Scratch()
    held = s.take("f", 100)
    held[...] = 0.0     # take's memory is uninitialised: a stray 1.0 failed a CI run
    a, b = s.lend("f", (10, 3), (5, 2, 2))
    assert a.shape == (10, 3) and b.shape == (5, 2, 2)
    assert np.shares_memory(a, held) and np.shares_memory(b, held)
    assert not np.shares_memory(a, b)
    a[...], b[...] = 1.0, 2.0
    assert np.count_nonzero(held == 1.0) == 30 and np.count_nonzero(held == 2.0) == 20
    assert s.take("f", 100) is held      # lending neither regrows nor replaces it
    for name, shapes in (("f", ((len(held) + 1,),)), ("missing", ((4,),))):
        new = s.lend(name, *shapes)
        assert [x.shape for x in new] == list(shapes)
        assert not any(np.shares_memory(x, held) for x in new)
    s.take("i", 100, np.int32)
    assert s.lend("i", (4,))[0].dtype == np.float64


def _lattice_cloud(n=20, perturb=0.2, seed=0):
    rng = np.random.default_rng(seed)
    dx = 1.0 / n
    g = np.stack(np.meshgrid(np.arange(n), np.arange(n), indexing="ij"), -1).reshape(-1, 2) * dx
    x = g + rng.uniform(-perturb * dx, perturb * dx, g.shape)
    return x, dx


def test_geometry_and_matrices_in_scratch_equal_fresh_ones_step_after_step():
    """Built twice into the same scratch (the second over the first, as the steps do),
    the geometry and the CSR rows of the step's pass (``assemble_system``), unsplit
    and split, equal freshly allocated ones."""
    scratch = Scratch()
    for seed in (0, 1):       # the second round writes over the first's arrays
        x, h = _lattice_cloud(seed=seed)
        n = len(x) // 2      # half owned: columns beyond them stand for another rank
        pairs = find_pairs(x, n, SUPPORT * h + 0.5 * h)
        fresh = ops.pair_geometry(pairs, x, h)
        reused = ops.pair_geometry(pairs, x, h, scratch)
        for name in ("row_start", "j", "factor"):
            assert np.array_equal(getattr(fresh, name), getattr(reused, name))
        volume, rho = np.full(len(x), h * h), np.ones(len(x))
        rows = np.arange(len(x), dtype=np.int64)
        for split in (None, n):
            def build(*a):
                return assemble_system(pairs, x, h, volume, rho, rows, 0, split, 1.8 * h, *a)
            new, old = build(scratch), build()
            for name in ("row_start", "j", "factor"):
                assert np.array_equal(getattr(new.geometry, name), getattr(old.geometry, name))
            for new_rows, old_rows in ((new.matrix, old.matrix),
                                       (new.preconditioner, old.preconditioner)):
                if split is not None:
                    assert isinstance(new_rows, SplitCSR)
                    new_rows = new_rows.diagonal + new_rows.off_diagonal
                    old_rows = old_rows.diagonal + old_rows.off_diagonal
                for a, b in zip(new_rows, old_rows):
                    assert a.dtype == b.dtype and np.array_equal(a, b)
