"""Output: directory preparation, parallel HDF5 snapshots, diagnostics CSV, JSON.

Every test runs on any rank count (pytest, mpirun -n 2/3 pytest); failures
must be raised on every rank, which the tests check by reaching the end
(a rank that did not raise would hang its peers in the next collective).
"""
from __future__ import annotations

import csv
import json
import os

import numpy as np
import pytest

from mpisph._deps import h5py as _import_h5py
from mpisph.errors import OutputError
from mpisph.io import (DiagnosticsWriter, prepare_output_dir, read_snapshot,
                       snapshot_path, write_json, write_snapshot)

h5py = _import_h5py()

pytestmark = pytest.mark.mpi3


def _global_fields(counts: list[int], dim: int = 2) -> dict[str, np.ndarray]:
    """Deterministic particle fields for all ranks together, in rank order."""
    n = sum(counts)
    rng = np.random.default_rng(12345)
    return {
        "x": rng.random((n, dim)),
        "v": rng.standard_normal((n, dim)),
        "p": rng.standard_normal(n),
        "rho": np.full(n, 1000.0),
        "mass": rng.random(n),
        "phi": rng.standard_normal(n),
        "id": np.arange(n, dtype=np.int64) * 7 + 3,
        "phase": (np.arange(n) % 2).astype(np.int32),
    }


def _local_slice(comm, fields: dict[str, np.ndarray], counts: list[int]):
    start = sum(counts[:comm.rank])
    stop = start + counts[comm.rank]
    return {name: a[start:stop].copy() for name, a in fields.items()}


def _same_on_all_ranks(comm, value) -> bool:
    return all(v == value for v in comm.allgather(value))


# -- prepare_output_dir --------------------------------------------------------

def test_prepare_creates_directory(comm, mpi_tmp_path):
    outdir = os.path.join(mpi_tmp_path, "run", "nested")
    prepare_output_dir(comm, outdir, overwrite=False)
    assert os.path.isdir(os.path.join(outdir, "snapshots"))
    # An empty output directory holds no run: preparing it again is fine.
    prepare_output_dir(comm, outdir, overwrite=False)
    assert os.listdir(outdir) == ["snapshots"]


@pytest.mark.parametrize("marker", ["diagnostics.csv", "summary.json",
                                    os.path.join("snapshots", "step_0000010.h5")])
def test_prepare_refuses_existing_run(comm, mpi_tmp_path, marker):
    outdir = os.path.join(mpi_tmp_path, "run")
    prepare_output_dir(comm, outdir, overwrite=False)
    if comm.rank == 0:
        with open(os.path.join(outdir, marker), "w") as f:
            f.write("old\n")
    comm.barrier()
    with pytest.raises(OutputError) as info:
        prepare_output_dir(comm, outdir, overwrite=False)
    assert str(info.value) == (f"{outdir}: already holds a run; pass --overwrite to "
                               "replace it or --restart to continue it")
    assert info.value.exit_code == 4
    assert os.path.exists(os.path.join(outdir, marker))  # nothing removed


def test_prepare_for_a_restart_refuses_another_run(comm, mpi_tmp_path):
    """A restart (``restart``: the checkpoint's run directory) continues the run there,
    takes an empty directory, and refuses one that holds another run."""
    own, other = os.path.join(mpi_tmp_path, "own"), os.path.join(mpi_tmp_path, "other")
    if comm.rank == 0:
        for outdir in (own, other):
            os.makedirs(os.path.join(outdir, "checkpoints"))
            with open(os.path.join(outdir, "diagnostics.csv"), "w") as f:
                f.write("step\n1\n")
    comm.barrier()
    prepare_output_dir(comm, own, overwrite=False, restart=own)
    prepare_output_dir(comm, os.path.join(mpi_tmp_path, "new"), overwrite=False, restart=own)
    with pytest.raises(OutputError) as info:
        prepare_output_dir(comm, other, overwrite=False, restart=own)
    assert str(info.value) == (f"{other}: already holds a run other than the checkpoint's "
                               f"({own}); restart into {own} (leave out -o) or into a new or "
                               "empty directory")
    assert info.value.exit_code == 4
    assert open(os.path.join(other, "diagnostics.csv")).read() == "step\n1\n"


def _write_files(comm, outdir: str, folders: list[str], names: list[str]) -> None:
    """Rank 0 makes ``folders`` and writes "x" into each of ``names`` under ``outdir``."""
    if comm.rank == 0:
        for folder in folders:
            os.makedirs(os.path.join(outdir, folder))
        for name in names:
            with open(os.path.join(outdir, name), "w") as f:
                f.write("x\n")
    comm.barrier()


def test_prepare_overwrite_removes_only_run_files(comm, mpi_tmp_path):
    outdir = os.path.join(mpi_tmp_path, "run")
    old = ["diagnostics.csv", "summary.json", "particles.xdmf",
           os.path.join("snapshots", "step_0000000.h5"),
           os.path.join("snapshots", "step_0000100.h5.tmp"),
           os.path.join("checkpoints", "step_0000100.h5")]
    _write_files(comm, outdir, ["snapshots", "checkpoints", "notes"],
                 old + ["case.toml", os.path.join("notes", "todo.txt")])
    prepare_output_dir(comm, outdir, overwrite=True)
    for name in old:
        assert not os.path.exists(os.path.join(outdir, name)), name
    assert sorted(os.listdir(outdir)) == ["case.toml", "notes", "snapshots"]
    assert os.listdir(os.path.join(outdir, "snapshots")) == []
    assert os.path.exists(os.path.join(outdir, "notes", "todo.txt"))


@pytest.mark.parametrize("name", ["snapshots", "checkpoints"])
def test_prepare_names_a_file_in_the_way_of_the_run_directories(comm, mpi_tmp_path, name):
    """A plain file OUTDIR/snapshots gave 'OUTDIR: cannot use as output directory: File
    exists' (and OUTDIR/checkpoints failed only at the first checkpoint); --check, which
    does not create the directories, passed: both now name the file."""
    from mpisph.check import output_refusal
    outdir = os.path.join(mpi_tmp_path, "run")
    blocker = os.path.join(outdir, name)
    if comm.rank == 0:
        os.makedirs(outdir)
        with open(blocker, "w") as f:
            f.write("mine\n")
    comm.barrier()
    expected = f"{outdir}: cannot use as output directory: {blocker} is a file, not a directory"
    for overwrite in (False, True):
        with pytest.raises(OutputError) as info:
            prepare_output_dir(comm, outdir, overwrite=overwrite)
        assert str(info.value) == expected and info.value.exit_code == 4
        assert output_refusal(outdir, overwrite) == expected
    assert open(blocker).read() == "mine\n"


def test_a_refused_overwrite_removes_nothing(comm, mpi_tmp_path):
    """--overwrite onto a run whose snapshots/ is a plain file is refused; it removed the
    old run's diagnostics and checkpoints first, then refused."""
    outdir = os.path.join(mpi_tmp_path, "run")
    kept = ["diagnostics.csv", os.path.join("checkpoints", "step_0000010.h5"), "snapshots"]
    _write_files(comm, outdir, ["checkpoints"], kept)
    with pytest.raises(OutputError, match="snapshots is a file, not a directory"):
        prepare_output_dir(comm, outdir, overwrite=True)
    for name in kept:
        assert open(os.path.join(outdir, name)).read() == "x\n", name


def test_a_users_file_among_the_run_directories_is_not_a_run(comm, mpi_tmp_path):
    """holds_run knows a run's files by the names --overwrite removes: a user's
    checkpoints/step_0000010-before-the-fix.h5, which --overwrite keeps, is not a run."""
    from mpisph.io import holds_run
    outdir = os.path.join(mpi_tmp_path, "run")
    _write_files(comm, outdir, ["checkpoints", "snapshots"],
                 [os.path.join("checkpoints", "step_0000010-before-the-fix.h5"),
                  os.path.join("snapshots", "step_0000010.h5.tmp")])
    assert not holds_run(outdir)
    prepare_output_dir(comm, outdir, overwrite=False)   # a new run there is welcome
    _write_files(comm, outdir, [], [os.path.join("checkpoints", "step_0000020.h5")])
    assert holds_run(outdir)


def test_prepare_overwrite_keeps_the_users_files_in_the_run_directories(comm, mpi_tmp_path):
    """--overwrite removed snapshots/ and checkpoints/ whole, a user's files in them too,
    though the README says it removes only the run's own files."""
    outdir = os.path.join(mpi_tmp_path, "run")
    written = ["diagnostics.csv", "summary.json.tmp", "particles.xdmf.tmp",
               os.path.join("snapshots", "step_0000010.h5"),
               os.path.join("snapshots", "failure_step_0000011.h5"),
               os.path.join("snapshots", "polyvertex_100.h5"),
               os.path.join("snapshots", "polyvertex_100.h5.tmp"),
               os.path.join("checkpoints", "step_0000010.h5"),
               os.path.join("checkpoints", "step_0000020.h5.tmp")]
    mine = [os.path.join("snapshots", "step_0000010.h5.bak"),
            os.path.join("snapshots", "notes.txt"),
            os.path.join("checkpoints", "step_0000010-before-the-fix.h5"),
            os.path.join("checkpoints", "keep", "step_0000030.h5")]
    _write_files(comm, outdir, [os.path.join("checkpoints", "keep"), "snapshots"],
                 written + mine)
    prepare_output_dir(comm, outdir, overwrite=True)
    for name in written:
        assert not os.path.exists(os.path.join(outdir, name)), name
    for name in mine:
        assert open(os.path.join(outdir, name)).read() == "x\n", name
    assert sorted(os.listdir(outdir)) == ["checkpoints", "snapshots"]


def test_prepare_unusable_path_raises_on_every_rank(comm, mpi_tmp_path):
    blocker = os.path.join(mpi_tmp_path, "a-file")
    if comm.rank == 0:
        with open(blocker, "w") as f:
            f.write("x\n")
    comm.barrier()
    outdir = os.path.join(blocker, "run")  # parent is a regular file: fails even for root
    with pytest.raises(OutputError) as info:
        prepare_output_dir(comm, outdir, overwrite=False)
    message = str(info.value)
    assert message.startswith(outdir) and "Not a directory" in message
    assert _same_on_all_ranks(comm, message)


# -- snapshots ---------------------------------------------------------------

def test_snapshot_path_has_seven_digit_step():
    assert snapshot_path("out", 42) == os.path.join("out", "snapshots", "step_0000042.h5")
    assert snapshot_path("out", 0).endswith("step_0000000.h5")


@pytest.mark.parametrize("layout", ["growing", "one-rank-empty", "all-empty"])
def test_snapshot_round_trip(comm, mpi_tmp_path, layout):
    if layout == "growing":
        counts = [5 + 3 * r for r in range(comm.size)]
    elif layout == "one-rank-empty":
        counts = [4 + r for r in range(comm.size)]
        counts[comm.size // 2] = 0
    else:
        counts = [0] * comm.size
    expected = _global_fields(counts)
    attrs = {"time": 0.125 + 1e-17, "step": 40, "dim": 2, "case": "dam-break",
             "solver": {"ksp_type": "cg", "rtol": 1e-10}, "gravity": [0.0, -9.81],
             "cfl": np.float64(0.25), "periodic": True}
    path = snapshot_path(mpi_tmp_path, 40)
    prepare_output_dir(comm, mpi_tmp_path, overwrite=False)
    write_snapshot(comm, path, _local_slice(comm, expected, counts), attrs)

    data = read_snapshot(path)
    assert set(data) == set(expected) | {"attrs"}
    for name, want in expected.items():
        got = data[name]
        assert got.dtype == want.dtype, name
        assert got.shape == want.shape, name
        np.testing.assert_array_equal(got, want, err_msg=name)
    assert data["x"].shape == (sum(counts), 2)
    assert data["attrs"] == {k: (v.item() if isinstance(v, np.generic) else v)
                             for k, v in attrs.items()}
    assert type(data["attrs"]["step"]) is int and type(data["attrs"]["time"]) is float
    assert os.listdir(os.path.dirname(path)) == [os.path.basename(path)]  # no .tmp left


def test_snapshot_replaces_existing_file(comm, mpi_tmp_path):
    counts = [3] * comm.size
    path = os.path.join(mpi_tmp_path, "snap.h5")
    first = _global_fields(counts)
    write_snapshot(comm, path, _local_slice(comm, first, counts), {"step": 1})
    second = {k: a[::-1].copy() for k, a in first.items()}
    write_snapshot(comm, path, _local_slice(comm, second, counts), {"step": 2})
    data = read_snapshot(path)
    assert data["attrs"]["step"] == 2
    np.testing.assert_array_equal(data["id"], second["id"])


def test_snapshot_unwritable_path_raises_on_every_rank(comm, mpi_tmp_path):
    blocker = os.path.join(mpi_tmp_path, "a-file")
    if comm.rank == 0:
        with open(blocker, "w") as f:
            f.write("x\n")
    comm.barrier()
    counts = [2] * comm.size
    path = os.path.join(blocker, "snapshots", "step_0000000.h5")
    with pytest.raises(OutputError) as info:
        write_snapshot(comm, path, _local_slice(comm, _global_fields(counts), counts),
                       {"step": 0})
    message = str(info.value)
    assert message.startswith(path) and "Not a directory" in message
    assert _same_on_all_ranks(comm, message)


def test_snapshot_write_failure_on_one_rank_raises_everywhere(comm, mpi_tmp_path,
                                                              monkeypatch):
    """A disk-full error in one rank's data write reaches every rank, no file left."""
    counts = [3] * comm.size
    path = os.path.join(mpi_tmp_path, "snap.h5")
    if comm.rank == comm.size - 1:
        def disk_full(self, key, value):
            raise OSError(28, "No space left on device")
        monkeypatch.setattr(h5py.Dataset, "__setitem__", disk_full)
    with pytest.raises(OutputError) as info:
        write_snapshot(comm, path, _local_slice(comm, _global_fields(counts), counts),
                       {"step": 0})
    monkeypatch.undo()
    assert "No space left on device" in str(info.value)
    assert str(info.value).startswith(path)
    assert _same_on_all_ranks(comm, str(info.value))
    comm.barrier()
    assert os.listdir(mpi_tmp_path) == []  # neither the snapshot nor its .tmp


def test_snapshot_mismatched_fields_raise_on_every_rank(comm, mpi_tmp_path):
    counts = [3] * comm.size
    local = _local_slice(comm, _global_fields(counts), counts)
    if comm.rank == comm.size - 1:
        local["p"] = local["p"][:-1]  # one field one row short
    with pytest.raises(ValueError, match="differ in length"):
        write_snapshot(comm, os.path.join(mpi_tmp_path, "snap.h5"), local, {})
    comm.barrier()
    assert os.listdir(mpi_tmp_path) == []


def test_read_missing_snapshot_is_output_error(tmp_path):
    with pytest.raises(OutputError, match="cannot read snapshot"):
        read_snapshot(str(tmp_path / "missing.h5"))


# -- diagnostics CSV -----------------------------------------------------------

def test_diagnostics_rows_round_trip(comm, mpi_tmp_path):
    path = os.path.join(mpi_tmp_path, "diagnostics.csv")
    columns = ["step", "time", "dt", "kinetic_energy", "ksp_iterations"]
    rows = [{"step": 0, "time": 0.0, "dt": 1e-3 / 3, "kinetic_energy": np.float64(np.pi),
             "ksp_iterations": np.int64(12)},
            {"step": 1, "time": 0.1 + 0.2, "dt": 2.0 ** -40, "kinetic_energy": 1e300,
             "ksp_iterations": 7}]
    writer = DiagnosticsWriter(comm, path, columns)
    writer.write_row(rows[0])
    if comm.rank == 0:  # flushed: readable before close
        with open(path) as f:
            assert len(f.read().splitlines()) == 2
    writer.write_row(rows[1])
    writer.close()
    comm.barrier()
    with open(path, newline="") as f:
        reader = csv.DictReader(f)
        assert reader.fieldnames == columns
        got = list(reader)
    assert len(got) == 2
    for want, row in zip(rows, got):
        assert int(row["step"]) == want["step"]
        assert int(row["ksp_iterations"]) == want["ksp_iterations"]
        for name in ("time", "dt", "kinetic_energy"):
            assert float(row[name]) == want[name]  # exact, not approximate


def test_diagnostics_append_keeps_old_rows(comm, mpi_tmp_path):
    path = os.path.join(mpi_tmp_path, "diagnostics.csv")
    with DiagnosticsWriter(comm, path, ["step", "time"]) as writer:
        writer.write_row({"step": 0, "time": 0.0})
        writer.write_row({"step": 1, "time": 0.5})
    with DiagnosticsWriter(comm, path, ["step", "time"], append=True) as writer:
        writer.write_row({"step": 2, "time": 1.0})
    comm.barrier()
    with open(path, newline="") as f:
        rows = list(csv.DictReader(f))
    assert [int(r["step"]) for r in rows] == [0, 1, 2]
    assert [float(r["time"]) for r in rows] == [0.0, 0.5, 1.0]
    with open(path) as f:
        assert f.read().count("step,time") == 1  # header written once


def test_diagnostics_append_refuses_other_columns(comm, mpi_tmp_path):
    path = os.path.join(mpi_tmp_path, "diagnostics.csv")
    DiagnosticsWriter(comm, path, ["step", "time"]).close()
    with pytest.raises(OutputError, match="cannot append"):
        DiagnosticsWriter(comm, path, ["step", "energy"], append=True)


def test_diagnostics_unknown_column_raises_on_every_rank(comm, mpi_tmp_path):
    path = os.path.join(mpi_tmp_path, "diagnostics.csv")
    with DiagnosticsWriter(comm, path, ["step"]) as writer:
        with pytest.raises(ValueError, match="energy"):
            writer.write_row({"step": 1, "energy": 2.0})


def test_diagnostics_unwritable_raises_on_every_rank(comm, mpi_tmp_path):
    path = os.path.join(mpi_tmp_path, "a-file", "diagnostics.csv")
    if comm.rank == 0:
        with open(os.path.join(mpi_tmp_path, "a-file"), "w"):
            pass
    with pytest.raises(OutputError) as info:
        DiagnosticsWriter(comm, path, ["step"])
    assert str(info.value).startswith(path)
    assert _same_on_all_ranks(comm, str(info.value))


def fill_the_disk(writer: DiagnosticsWriter) -> None:
    """From here on rank 0's rows go to /dev/full: ENOSPC on the flush, as on a full disk."""
    if writer.comm.rank == 0:
        writer._file.close()
        writer._file = open("/dev/full", "w", newline="")
        writer._writer = csv.writer(writer._file, lineterminator="\n")


def test_diagnostics_full_disk_raises_on_every_rank_and_the_close_does_not_mask_it(
        comm, mpi_tmp_path):
    """The row that met the full disk stays in the file's buffer, and the close's flush
    failed on it again: an OSError out of close() (and of the with block) on rank 0 hid
    the OutputError, which became an internal error and MPI_Abort (exit 1, not 4)."""
    path = os.path.join(mpi_tmp_path, "diagnostics.csv")
    with pytest.raises(OutputError) as info:
        with DiagnosticsWriter(comm, path, ["step"]) as writer:
            writer.write_row({"step": 1})
            fill_the_disk(writer)
            writer.write_row({"step": 2})
    assert str(info.value) == f"{path}: cannot write diagnostics: No space left on device"
    assert info.value.exit_code == 4 and info.value.collective
    writer.close()                     # closed already: nothing to do, nothing raised
    assert open(path).read() == "step\n1\n"


# -- JSON --------------------------------------------------------------------

def test_write_json_numpy_and_atomic(comm, mpi_tmp_path):
    path = os.path.join(mpi_tmp_path, "summary.json")
    obj = {"steps": np.int64(120), "final_time": np.float64(0.1 + 0.2),
           "ranks": comm.size, "mass_error": np.array([1e-16, -2.5e-15]),
           "converged": np.bool_(True), "nested": {"ids": np.arange(3, dtype=np.int32)}}
    write_json(comm, path, {"old": True})
    write_json(comm, path, obj)
    assert sorted(os.listdir(mpi_tmp_path)) == ["summary.json"]  # no .tmp left
    with open(path) as f:
        text = f.read()
    assert text.startswith("{\n  ")  # pretty-printed
    assert json.loads(text) == {"steps": 120, "final_time": 0.1 + 0.2, "ranks": comm.size,
                                "mass_error": [1e-16, -2.5e-15], "converged": True,
                                "nested": {"ids": [0, 1, 2]}}


def test_write_json_failure_keeps_old_file_and_raises_everywhere(comm, mpi_tmp_path):
    path = os.path.join(mpi_tmp_path, "summary.json")
    write_json(comm, path, {"version": 1})
    with pytest.raises(TypeError, match="object is not JSON serialisable"):
        write_json(comm, path, {"version": 2, "bad": object()})
    with open(path) as f:
        assert json.load(f) == {"version": 1}
    assert sorted(os.listdir(mpi_tmp_path)) == ["summary.json"]

    bad = os.path.join(path, "nested.json")  # parent is a regular file
    with pytest.raises(OutputError) as info:
        write_json(comm, bad, {"a": 1})
    assert str(info.value).startswith(bad) and "Not a directory" in str(info.value)
    assert _same_on_all_ranks(comm, str(info.value))


def test_snapshot_unencodable_attribute_raises_on_every_rank(comm, mpi_tmp_path):
    counts = [1] * comm.size
    local = _local_slice(comm, _global_fields(counts), counts)
    with pytest.raises(TypeError, match="snapshot attribute 'bad'"):
        write_snapshot(comm, os.path.join(mpi_tmp_path, "snap.h5"), local,
                       {"bad": object()})
    comm.barrier()
    assert os.listdir(mpi_tmp_path) == []
