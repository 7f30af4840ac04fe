"""Run output: the output directory, HDF5 snapshots, the diagnostics CSV, JSON.

Layout of an output directory::

    OUTDIR/
      snapshots/step_0000000.h5   one file per snapshot, written by all ranks
      diagnostics.csv             one row per diagnostics step (rank 0)
      summary.json                end-of-run summary (rank 0)
      particles.xdmf, checkpoints/

Every function that takes ``comm`` is collective: every rank must call it,
with the same arguments where they are not rank-local data.  Work done on
rank 0 alone broadcasts its outcome, so an error is raised on every rank and
no rank is left waiting in a later collective.  Files appear under their final
name only once complete (written to ``name + ".tmp"``, then renamed), so a run
killed mid-write never leaves a truncated snapshot or JSON file behind.
"""
from __future__ import annotations

import csv
import errno
import json
import os
import re
from typing import Any, Callable, Mapping

import numpy as np

from mpisph._deps import h5py as _import_h5py
from mpisph.errors import MpisphError, OutputError

# Files and directories a run writes into OUTDIR (and the ``.tmp`` of a write that was
# killed); --overwrite removes these only: a user's file anywhere in OUTDIR stays.
RUN_FILES = ("diagnostics.csv", "summary.json", "particles.xdmf")
RUN_DIRS = ("snapshots", "checkpoints")
RUN_DIR_FILES = {
    "snapshots": re.compile(r"^(step|failure_step|polyvertex)_\d+\.h5(\.tmp)?$"),
    "checkpoints": re.compile(r"^step_\d+\.h5(\.tmp)?$"),
}
"""The names of the files a run writes in each of ``RUN_DIRS``."""

# Attribute listing which snapshot attributes hold JSON-encoded values.
_JSON_ATTRS = "_json_attrs"


def _reason(exc: OSError) -> str:
    """The OS's one-line reason for ``exc`` (``strerror`` when it has one)."""
    return exc.strerror if exc.strerror else str(exc)


def _on_root(comm, action: Callable[[], Any], what: str) -> None:
    """Run ``action`` on rank 0 and raise its error, if any, on every rank.

    An ``OSError`` becomes ``OutputError("WHAT: reason")``; ``MpisphError``,
    ``ValueError`` and ``TypeError`` are re-raised as they are.  Collective.
    """
    error: Exception | None = None
    if comm.rank == 0:
        try:
            action()
        except OSError as exc:
            error = OutputError(f"{what}: {_reason(exc)}")
        except (MpisphError, ValueError, TypeError) as exc:
            error = exc
    error = comm.bcast(error, root=0)
    if error is not None:
        raise error


def _agree(comm, message: str | None) -> None:
    """Raise ``OutputError`` on every rank if any rank's ``message`` is not None.

    The message of the lowest failing rank is the one raised.  Collective.
    """
    messages = comm.allgather(message)
    for msg in messages:
        if msg is not None:
            raise OutputError(msg)


# -- output directory --------------------------------------------------------

def existing_run_message(outdir: str) -> str:
    """The refusal of a new run in an ``outdir`` that holds one."""
    return (f"{outdir}: already holds a run; pass --overwrite to replace it "
            "or --restart to continue it")


def other_run_message(outdir: str, checkpoint_run: str) -> str:
    """The refusal of a restart into an ``outdir`` that holds a run other than the
    checkpoint's (its rows, snapshots and summary would be mixed with the restart's)."""
    return (f"{outdir}: already holds a run other than the checkpoint's ({checkpoint_run}); "
            f"restart into {checkpoint_run} (leave out -o) or into a new or empty directory")


def holds_other_run(outdir: str, checkpoint_run: str) -> bool:
    """Whether ``outdir`` holds a run other than the one in ``checkpoint_run``, the run
    directory of a restart's checkpoint (the parent of its ``checkpoints/``).

    A run is known by its directory: the checkpoint must lie in ``outdir/checkpoints``
    (``--restart latest`` and ``--restart FILE`` without ``-o`` always do).  Serial.
    """
    if not os.path.isdir(outdir) or not holds_run(outdir):
        return False
    try:
        return not os.path.samefile(outdir, checkpoint_run)
    except OSError:   # the checkpoint's directory is gone: not this one
        return True


def holds_run(outdir: str) -> bool:
    """Whether ``outdir`` holds a run's files (a new run there needs --overwrite)."""
    if any(os.path.exists(os.path.join(outdir, name))
           for name in ("diagnostics.csv", "summary.json")):
        return True
    # checkpoints too: a new run among old ones would keep the stale newest (checkpoint.keep);
    # a run's files by the names --overwrite removes (RUN_DIR_FILES), not a user's
    # step_0000010-before-the-fix.h5
    for name in ("snapshots", "checkpoints"):
        directory = os.path.join(outdir, name)
        if os.path.isdir(directory) and any(
                RUN_DIR_FILES[name].match(entry) and not entry.endswith(".tmp")
                for entry in os.listdir(directory)):
            return True
    return False


def blocked_run_dir(outdir: str) -> str | None:
    """Why ``outdir`` cannot hold the run's directories (``RUN_DIRS``): one of them is
    a file or a dangling link, in the way of the run's snapshots or checkpoints; or None.
    Serial."""
    for name in RUN_DIRS:
        path = os.path.join(outdir, name)
        if os.path.lexists(path) and not os.path.isdir(path):
            what = "a file, not a directory" if os.path.isfile(path) else "not a directory"
            return f"{outdir}: cannot use as output directory: {path} is {what}"
    return None


def _remove_run(outdir: str) -> None:
    """Remove the files a run wrote in ``outdir`` (``RUN_FILES`` and their ``.tmp``,
    ``RUN_DIR_FILES``), then ``RUN_DIRS`` if that left them empty (--overwrite)."""
    for name in RUN_FILES:
        for path in (os.path.join(outdir, name), os.path.join(outdir, name + ".tmp")):
            if os.path.lexists(path):
                os.remove(path)
    for name, pattern in RUN_DIR_FILES.items():
        directory = os.path.join(outdir, name)
        if not os.path.isdir(directory):
            continue   # a file in its way is refused by blocked_run_dir, not removed
        for entry in os.listdir(directory):
            path = os.path.join(directory, entry)
            if pattern.match(entry) and not os.path.isdir(path):
                os.remove(path)
        if not os.path.islink(directory) and not os.listdir(directory):
            os.rmdir(directory)   # a link to a directory elsewhere is the user's: kept


def prepare_output_dir(comm, outdir: str, overwrite: bool, restart: str | None = None) -> None:
    """Create ``outdir`` and ``outdir/snapshots`` for a new run.  Collective.

    Raises ``OutputError`` on every rank if ``outdir`` already holds a run
    (a ``diagnostics.csv``, ``summary.json``, ``snapshots/step_*.h5`` or
    ``checkpoints/step_*.h5``) and
    ``overwrite`` is false, or if the directory cannot be created or written.
    With ``overwrite`` the previous run's files (``RUN_FILES``, ``RUN_DIR_FILES``)
    are removed first; any other file in ``outdir`` or its ``RUN_DIRS`` is left alone.  ``restart``
    (``--restart``: the run continues where a checkpoint left it) is the run
    directory of the checkpoint: the run there is kept as it is (checkpoint.py
    trims what came after), a different run in ``outdir`` is refused.
    """
    if overwrite and restart:
        raise ValueError("prepare_output_dir: overwrite and restart exclude each other")

    def prepare() -> None:
        held = os.path.isdir(outdir) and holds_run(outdir)
        if restart:
            if holds_other_run(outdir, restart):
                raise OutputError(other_run_message(outdir, restart))
        elif held and not overwrite:
            raise OutputError(existing_run_message(outdir))
        blocked = blocked_run_dir(outdir)
        if blocked:   # before --overwrite removes anything: a refused run deletes nothing
            raise OutputError(blocked)
        if overwrite and held:
            _remove_run(outdir)
        os.makedirs(os.path.join(outdir, "snapshots"), exist_ok=True)
        # Permission bits say nothing for root or on read-only mounts: try it.
        probe = os.path.join(outdir, f".mpisph-write-test-{os.getpid()}")
        with open(probe, "w"):
            pass
        os.remove(probe)

    _on_root(comm, prepare, f"{outdir}: cannot use as output directory")


# bytes of HDF5 metadata (object headers, attributes) beyond the arrays: a generous guess
HDF5_OVERHEAD, HDF5_OVERHEAD_PER_DATASET = 64 * 1024, 8 * 1024


def reserve_space(path: str, size: int) -> None:
    """Create ``path`` and find a full disk before any collective write (serial).

    Writes and syncs some bytes, then reserves ``size`` bytes where the file system
    supports it (``posix_fallocate``); raises OSError (ENOSPC, EDQUOT, EFBIG, EACCES...)
    if the file cannot be created or the space is not there.
    """
    os.makedirs(os.path.dirname(path) or ".", exist_ok=True)
    with open(path, "wb") as stream:
        stream.write(bytes(4096))
        stream.flush()
        os.fsync(stream.fileno())
        try:
            os.posix_fallocate(stream.fileno(), 0, size)
        except OSError as exc:
            if exc.errno in (errno.ENOSPC, errno.EDQUOT, errno.EFBIG):
                raise


def _remove_file(path: str) -> None:
    """Remove ``path`` if it is a file or a link (a directory in its way stays)."""
    if os.path.islink(path) or os.path.isfile(path):
        os.remove(path)


def snapshot_path(outdir: str, step: int) -> str:
    """``OUTDIR/snapshots/step_NNNNNNN.h5`` for time step ``step``."""
    return os.path.join(outdir, "snapshots", f"step_{int(step):07d}.h5")


# -- HDF5 snapshots ----------------------------------------------------------

def _encode_attrs(attrs: Mapping[str, Any]) -> dict[str, Any]:
    """HDF5-storable attribute values; dicts, lists and None JSON-encoded."""
    encoded: dict[str, Any] = {}
    json_names: list[str] = []
    for name, value in attrs.items():
        if name == _JSON_ATTRS:
            raise ValueError(f"snapshot attribute name {name!r} is reserved")
        if isinstance(value, (bool, np.bool_, int, float, str, np.number)):
            encoded[name] = value
        elif isinstance(value, np.ndarray) and value.dtype.kind in "biuf":
            encoded[name] = value
        else:
            try:
                encoded[name] = json.dumps(value, default=_json_default)
            except TypeError as exc:
                raise TypeError(f"snapshot attribute {name!r}: {exc}") from None
            json_names.append(name)
    if json_names:
        encoded[_JSON_ATTRS] = json.dumps(json_names)
    return encoded


def _decode_attr(value: Any) -> Any:
    if isinstance(value, bytes):
        return value.decode()
    if isinstance(value, np.generic):
        return value.item()
    return value


def _field_layout(comm, fields: Mapping[str, np.ndarray]) -> tuple[list, int, int]:
    """Check that every rank has the same fields; return layout, offset, total.

    The layout is rank 0's list of ``(name, dtype, trailing shape)``.  Raises
    ``ValueError`` on every rank if the ranks disagree or a field is unusable.
    """
    problem = None
    local_n = 0
    layout = [(name, np.asarray(a).dtype.str, np.asarray(a).shape[1:])
              for name, a in fields.items()]
    lengths = {len(np.asarray(a)) if np.ndim(a) else -1 for a in fields.values()}
    if len(lengths) > 1 or -1 in lengths:
        problem = f"rank {comm.rank}: fields differ in length or are scalars: {sorted(lengths)}"
    elif "attrs" in fields:
        problem = "a snapshot field may not be called 'attrs'"
    elif any(np.dtype(dt).kind not in "biuf" for _, dt, _ in layout):
        problem = "snapshot fields must have a numeric or boolean dtype"
    else:
        local_n = lengths.pop() if lengths else 0
    everyone = comm.allgather((problem, sorted(layout)))
    for rank, (prob, lay) in enumerate(everyone):
        if prob is not None:
            raise ValueError(prob)
        if lay != everyone[0][1]:
            raise ValueError(
                f"snapshot fields differ between rank 0 and rank {rank} "
                "(names, dtypes or trailing shapes)")
    layout = comm.bcast(layout, root=0)
    offset = comm.exscan(local_n)
    offset = 0 if comm.rank == 0 or offset is None else offset
    total = comm.allreduce(local_n)
    return layout, offset, total


def write_snapshot(comm, path: str, fields: Mapping[str, np.ndarray],
                   attrs: Mapping[str, Any]) -> None:
    """Write one HDF5 snapshot of the particles of every rank.  Collective.

    ``fields[name]`` holds this rank's particles (shape ``(n_local, ...)``,
    possibly ``n_local == 0``); dataset ``name`` of the file has global shape
    ``(N, ...)`` and the field's dtype, and holds the ranks' slices in rank
    order.  ``attrs`` (rank 0's are used) become file attributes: numbers and
    strings as they are, anything else (dicts, lists) JSON-encoded.

    The file is written to ``path + ".tmp"`` and renamed to ``path`` once
    closed.  Raises ``OutputError`` on every rank if any rank fails to write
    (the partial ``.tmp`` file is removed), ``ValueError`` if the ranks'
    fields disagree in names, dtypes or trailing shapes.
    """
    h5py = _import_h5py()
    layout, offset, total = _field_layout(comm, fields)
    attrs_encoded: dict[str, Any] = {}

    def encode() -> None:
        attrs_encoded.update(_encode_attrs(attrs))
    _on_root(comm, encode, f"{path}: cannot encode snapshot attributes")
    attrs_encoded = comm.bcast(attrs_encoded, root=0)
    tmp = path + ".tmp"
    size = (comm.allreduce(sum(np.asarray(a).nbytes for a in fields.values()))
            + HDF5_OVERHEAD + HDF5_OVERHEAD_PER_DATASET * len(layout))

    # Rank 0 first finds out whether the file can be created and the disk has room
    # (reserve_space), so that the collective open below is only entered when it
    # can be expected to work: a parallel HDF5 file whose write failed on a full
    # disk cannot be closed and crashes the process at exit.
    try:
        _on_root(comm, lambda: reserve_space(tmp, size), f"{path}: cannot write snapshot")
    except OutputError:
        _on_root(comm, lambda: _remove_file(tmp), f"{tmp}: cannot remove")
        raise

    def cleanup() -> None:
        if os.path.exists(tmp):
            os.remove(tmp)

    parallel = comm.size > 1
    try:
        if parallel:
            h5file = h5py.File(tmp, "w", driver="mpio", comm=comm)
        else:
            h5file = h5py.File(tmp, "w")
    except (OSError, RuntimeError, ValueError) as exc:
        # MPI_File_open is collective and fails on every rank alike.
        message = f"{path}: cannot write snapshot: {exc}"
        comm.barrier()
        _on_root(comm, cleanup, f"{tmp}: cannot remove")
        raise OutputError(message) from None

    failure: str | None = None
    try:
        # Metadata (datasets, attributes) is collective: same calls on every rank.
        datasets = {}
        for name, dtype, trailing in layout:
            datasets[name] = h5file.create_dataset(
                name, shape=(total, *trailing), dtype=np.dtype(dtype))
        for name, value in attrs_encoded.items():
            h5file.attrs[name] = value
    except (OSError, RuntimeError, ValueError) as exc:
        failure = f"{path}: cannot write snapshot: {exc}"
    try:
        _agree(comm, failure)
        # Data: each rank writes its own contiguous slice, independently.
        try:
            for name, _, _ in layout:
                local = np.ascontiguousarray(fields[name])
                if len(local):
                    datasets[name][offset:offset + len(local)] = local
        except (OSError, RuntimeError, ValueError) as exc:
            failure = f"{path}: cannot write snapshot: {exc}"
        _agree(comm, failure)
    except OutputError:
        try:
            h5file.close()
        except (OSError, RuntimeError, ValueError):
            pass
        comm.barrier()
        _on_root(comm, cleanup, f"{tmp}: cannot remove")
        raise
    try:
        h5file.close()  # flushes: collective under mpio
    except (OSError, RuntimeError, ValueError) as exc:
        failure = f"{path}: cannot write snapshot: {exc}"
    comm.barrier()  # every rank has closed: the file is complete on disk
    try:
        _agree(comm, failure)
    except OutputError:
        _on_root(comm, cleanup, f"{tmp}: cannot remove")
        raise
    _on_root(comm, lambda: os.replace(tmp, path), f"{path}: cannot write snapshot")


def read_snapshot(path: str) -> dict[str, Any]:
    """All datasets of snapshot ``path`` as arrays, plus its ``attrs`` dict.

    Serial: any one process may call it.  JSON-encoded attributes come back
    decoded.  Raises ``OutputError`` if the file cannot be read.
    """
    h5py = _import_h5py()
    try:
        with h5py.File(path, "r") as h5file:
            data: dict[str, Any] = {name: h5file[name][()] for name in h5file.keys()
                                    if isinstance(h5file[name], h5py.Dataset)}
            raw = {name: _decode_attr(value) for name, value in h5file.attrs.items()}
    except OSError as exc:
        raise OutputError(f"{path}: cannot read snapshot: {exc}") from None
    json_names = json.loads(raw.pop(_JSON_ATTRS, "[]"))
    for name in json_names:
        raw[name] = json.loads(raw[name])
    data["attrs"] = raw
    return data


# -- diagnostics CSV -----------------------------------------------------------

def _format_value(value: Any) -> str:
    if value is None:
        return ""
    if isinstance(value, (bool, np.bool_)):
        return str(bool(value))
    if isinstance(value, (int, np.integer)):
        return str(int(value))
    if isinstance(value, (float, np.floating)):
        return "%.17g" % float(value)
    return str(value)


def diagnostics_refusal(path: str, columns: list[str]) -> str | None:
    """Why a restart could not append rows of ``columns`` to the diagnostics file
    ``path`` (its header names other columns), or None.  Serial: rank 0 calls it before
    the restart trims the run, so a refused restart has removed nothing."""
    if not os.path.isfile(path) or os.path.getsize(path) == 0:
        return None
    try:
        with open(path, newline="") as existing:
            old_header = next(csv.reader(existing), [])
    except (OSError, UnicodeDecodeError):
        return None   # the writer reports an unreadable file as an output error
    if old_header == list(columns):
        return None
    added = [name for name in columns if name not in old_header]
    dropped = [name for name in old_header if name not in columns]
    parts = ([f"adds {', '.join(added)}"] if added else []) + (
        [f"drops {', '.join(dropped)}"] if dropped else [])
    change = "; ".join(parts) or "orders them otherwise"
    return (f"{path}: the restart's case writes other columns than the run's ({change}): "
            "viscosity.scheme, analytic.kind or the interface changed since the checkpoint; "
            "restart under the checkpoint's settings")


class DiagnosticsWriter:
    """One CSV row per diagnostics step, written by rank 0.

    Construction and ``write_row`` are collective (rank 0 writes, the others
    only learn whether it succeeded, so an error is raised on every rank);
    ``close`` is not.  Each row is flushed as it is written, so a crash loses
    no completed row.  Floats are written with 17 significant digits and read
    back exactly.  With ``append`` an existing file keeps its rows and must
    have the same header; a missing file is started afresh.
    """

    def __init__(self, comm, path: str, columns: list[str], append: bool = False):
        self.comm = comm
        self.path = path
        self.columns = list(columns)
        self._file = None
        self._writer = None
        self._failed = False   # a row could not be written (and its error was raised)
        if len(set(self.columns)) != len(self.columns):
            raise ValueError(f"diagnostics columns repeat a name: {self.columns}")

        def open_file() -> None:
            header_needed = True
            if append and os.path.exists(path) and os.path.getsize(path) > 0:
                with open(path, newline="") as existing:
                    old_header = next(csv.reader(existing), [])
                    existing.seek(0, os.SEEK_END)
                    existing.seek(existing.tell() - 1)
                    ends_with_newline = existing.read(1) == "\n"
                if old_header != self.columns:
                    raise OutputError(
                        f"{path}: has columns {old_header}, not {self.columns}; "
                        "cannot append")
                header_needed = False
            self._file = open(path, "a" if append else "w", newline="")
            self._writer = csv.writer(self._file, lineterminator="\n")
            if header_needed:
                self._writer.writerow(self.columns)
            elif not ends_with_newline:
                self._file.write("\n")  # a row cut short by a crash stays on its own line
            self._file.flush()

        _on_root(comm, open_file, f"{path}: cannot write diagnostics")

    def write_row(self, values: Mapping[str, Any]) -> None:
        """Append one row; ``values`` maps column names to numbers.  Collective.

        A column missing from ``values`` is left empty; an unknown name is a
        ``ValueError``.
        """
        def write() -> None:
            unknown = set(values) - set(self.columns)
            if unknown:
                raise ValueError(f"unknown diagnostics columns: {sorted(unknown)}")
            if self._writer is None:
                raise OutputError(f"{self.path}: diagnostics writer is closed")
            try:
                self._writer.writerow([_format_value(values.get(c)) for c in self.columns])
                self._file.flush()
            except OSError:
                self._failed = True
                raise

        _on_root(self.comm, write, f"{self.path}: cannot write diagnostics")

    def close(self) -> None:
        """Close the file (rank 0); later ``write_row`` calls raise.

        Every row was flushed as it was written, so the close has nothing to write
        unless a row failed: the retry of its bytes fails again (a full disk) and is
        not reported twice.  Any other failure (a full disk that a network file
        system reports only at close) raises OutputError on rank 0 alone.
        """
        if self._file is None:
            return
        stream, self._file, self._writer = self._file, None, None
        try:
            stream.close()   # closed even if its flush raises
        except OSError as exc:
            if self._failed:
                return
            error = OutputError(f"{self.path}: cannot write diagnostics: {_reason(exc)}")
            error.collective = False   # the other ranks hold no file: rank 0 alone knows
            raise error from None

    def __enter__(self) -> "DiagnosticsWriter":
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        try:
            self.close()
        except OutputError:
            if exc is None:
                raise   # else the error unwinding is the one to report, not the close's


# -- JSON --------------------------------------------------------------------

def _json_default(obj: Any) -> Any:
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, (set, frozenset)):
        return sorted(obj)
    if isinstance(obj, os.PathLike):
        return os.fspath(obj)
    raise TypeError(f"{type(obj).__name__} is not JSON serialisable")


def write_json(comm, path: str, obj: Any) -> None:
    """Write ``obj`` as pretty-printed JSON to ``path`` on rank 0.  Collective.

    Numpy scalars and arrays are converted to Python numbers and lists.  The
    file is written to ``path + ".tmp"`` and renamed, so ``path`` is always
    either absent, the previous version or complete.  Raises ``OutputError``
    (``TypeError`` for an unserialisable object) on every rank.
    """
    def write() -> None:
        write_text_atomic(path, json.dumps(obj, indent=2, default=_json_default) + "\n")

    _on_root(comm, write, f"{path}: cannot write JSON")


def write_text_atomic(path: str, text: str) -> None:
    """Write ``text`` to ``path + ".tmp"``, fsync, rename: ``path`` is never half-written."""
    tmp = path + ".tmp"
    try:
        with open(tmp, "w") as out:
            out.write(text)
            out.flush()
            os.fsync(out.fileno())
        os.replace(tmp, path)
    except OSError:
        if os.path.exists(tmp):
            os.remove(tmp)
        raise
