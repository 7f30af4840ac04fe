"""Checkpoints, restarts and stopping a run as a job (issue #6).

A checkpoint, ``OUTDIR/checkpoints/step_NNNNNNN.h5``, holds everything the run
loop carries from one step to the next, so that a restart continues exactly:

* ``particles/<field>``: every field of ``ParticleSet.fields`` (positions,
  velocities, the pressure that is the next solve's initial guess, masses,
  phases, phi, ids, ...), global arrays with the ranks' slices in rank order,
  and ``rank_counts``, how many particles each rank owned;
* ``decomposition/*``: the recursive-bisection tree in force (the cuts are
  those of the last partition, not of the current positions);
* ``history/*``: the step times and kinetic energies (decay-rate metric), the
  KSP iteration counts (summary), the phase volumes and areas (interface
  metrics); ``interface/*``: M_P, N_P(0) and the current N_P (eq. 25);
* attributes: step, time, dt, counters, the case (text, path, ``--set``
  items, validated table), the run metadata (versions, ranks, command line).

On as many ranks as wrote it, every rank reads back its own particles, in the
order it held them, and the tree is restored: the continuation is bitwise the
uninterrupted run.  On any other rank count each rank reads a contiguous
slice, then ``Decomposition.partition`` + ``migrate`` (which sorts by id):
the run continues to solver tolerance.

Files are written collectively to ``step_NNNNNNN.h5.tmp`` and renamed once
complete (io.py's pattern), so a run killed mid-write leaves the previous
checkpoint intact; only the newest ``checkpoint.keep`` are kept.

SIGTERM, SIGINT and SIGUSR1 set a flag (:class:`StopRequest`); at the end of
the step the ranks agree (one allreduce) to write a checkpoint and stop, as
they do before ``run.wall_limit``.  Under ``mpirun`` (Open MPI 4.1) only
SIGUSR1/SIGUSR2 are forwarded to the ranks: SIGTERM or SIGINT make mpirun
send the ranks SIGCONT, then SIGTERM ``odls_base_sigkill_timeout`` (1) second
later, then SIGKILL after as long again, and exit 1 whatever the ranks did;
``runs/slurm/mpirun-graceful`` turns SIGTERM into SIGUSR1 for mpirun.
"""
from __future__ import annotations

import contextlib
import csv
import ctypes
import glob
import json
import os
import re
import signal
import sys
from dataclasses import dataclass
from time import perf_counter
from typing import Any, Mapping

import numpy as np

from . import __version__
from . import io
from ._deps import h5py as _import_h5py
from ._deps import mpi
from .case import parse_wall_limit
from .errors import CaseError, OutputError
from .interface import has_interface
from .particles import ParticleSet

FORMAT = "mpisph-checkpoint-1"
DIRECTORY = "checkpoints"
STOP_SIGNALS = (signal.SIGTERM, signal.SIGINT, signal.SIGUSR1)
INJECT_KILL = "MPISPH_INJECT_CHECKPOINT_KILL"
"""Fault injection: ``=K`` makes rank 0 SIGKILL itself during this process's K-th
checkpoint write (1: the first), after the .tmp file is complete, before the rename."""

# sections whose change makes a checkpoint's particles meaningless for the case
_STATE_SECTIONS = ("domain", "particles", "phases", "walls")
_NAME = re.compile(r"^step_(\d+)\.h5$")
# what a restart reads unconditionally (checked when the file is opened, before the
# restart trims OUTDIR: a damaged checkpoint must not cost the run's later outputs)
_REQUIRED_ATTRS = {"step": int, "time": float, "dt": float, "n_global": int, "ranks": int,
                   "dimension": int, "field_order": list, "phase_changes_total": int,
                   "neighbour_rebuilds": int, "steady": bool, "case_path": str,
                   "case_overrides": list, "case_raw": dict,
                   "decomposition_rebalance_count": int}
_REQUIRED_DATA = ("case_text", "rank_counts", "history/time", "history/kinetic_energy",
                  "history/ksp_iterations", "history/volume", "history/area_step",
                  "history/area", "decomposition/lowers", "decomposition/uppers",
                  "decomposition/region_lower", "decomposition/region_upper",
                  "decomposition/counts")
_INTERFACE_DATA = ("interface/total_mass", "interface/initial_counts", "interface/phase_counts")
_FINITE_FIELDS = ("x", "v", "p")   # those the run checks every step (check_finite)
_SNAPSHOT_ATTR_LIMIT = 48_000   # HDF5 attributes must stay below 64 kB


# -- file names --------------------------------------------------------------

def checkpoint_path(outdir: str, step: int) -> str:
    """``OUTDIR/checkpoints/step_NNNNNNN.h5``."""
    return os.path.join(outdir, DIRECTORY, f"step_{int(step):07d}.h5")


def _numbered(directory: str) -> list[tuple[int, str]]:
    """(step, path) of the complete ``step_*.h5`` files in ``directory``, by step."""
    found = []
    for path in glob.glob(os.path.join(directory, "step_*.h5")):
        match = _NAME.match(os.path.basename(path))
        if match:
            found.append((int(match.group(1)), path))
    return sorted(found)


def list_checkpoints(outdir: str) -> list[tuple[int, str]]:
    """(step, path) of the checkpoints of ``outdir``, oldest first (serial)."""
    return _numbered(os.path.join(outdir, DIRECTORY))


def resolve(spec: str, outdir: str) -> str:
    """The checkpoint ``--restart SPEC`` names: a file, or ``latest`` in ``outdir``.

    Serial.  Raises CaseError (a command-line problem) if there is none.
    """
    if spec == "latest":
        found = list_checkpoints(outdir)
        if not found:
            raise CaseError(f"--restart latest: no checkpoint in {os.path.join(outdir, DIRECTORY)} "
                            "(set checkpoint.every or checkpoint.wall_minutes, or stop the run "
                            "with SIGTERM/SIGUSR1, to write one)")
        return found[-1][1]
    if not os.path.isfile(spec):
        raise CaseError(f"--restart {spec}: no such checkpoint file")
    return spec


def recorded_case_path(record: Mapping[str, Any]) -> str:
    """The case file's path from a checkpoint's attributes or a run's metadata, for its
    data files: where it was (``case_directory``) if it is still there, else the path as
    given then, from this directory (a moved project; records without the directory)."""
    given = record.get("case_path") or "<case>"
    directory = record.get("case_directory")
    if directory:
        where = os.path.join(directory, os.path.basename(given))
        if os.path.exists(where):
            return where
    return given


def run_directory(path: str) -> str:
    """The OUTDIR a checkpoint file belongs to (the parent of ``checkpoints/``)."""
    return os.path.dirname(os.path.dirname(os.path.abspath(path)))


# -- run metadata ------------------------------------------------------------

def _hypre_version() -> str:
    """hypre's version from the library PETSc loaded (``HYPRE_VersionNumber``)."""
    try:
        with open("/proc/self/maps") as maps:
            libraries = sorted({line.split()[-1] for line in maps if "libHYPRE" in line})
    except OSError:
        return "unknown"
    for path in libraries:
        try:
            numbers = [ctypes.c_int() for _ in range(4)]
            ctypes.CDLL(path).HYPRE_VersionNumber(*(ctypes.byref(n) for n in numbers))
            return ".".join(str(n.value) for n in numbers[:3])
        except (OSError, AttributeError):
            continue
    return "unknown"


def run_metadata(comm, PETSc, case, command_line: str) -> dict[str, Any]:
    """What produced a run: versions, ranks, the case text and the command line."""
    MPI = mpi()
    import h5py
    import mpi4py
    import petsc4py
    return {
        "mpisph_version": __version__,
        "petsc_version": ".".join(str(v) for v in PETSc.Sys.getVersion()),
        "petsc4py_version": petsc4py.__version__,
        "hypre_version": _hypre_version(),
        "mpi_version": ".".join(str(v) for v in MPI.Get_version()),
        "mpi_library_version": MPI.Get_library_version().replace("\0", "").splitlines()[0].strip(),
        "mpi4py_version": mpi4py.__version__,
        "hdf5_version": h5py.version.hdf5_version,
        "h5py_version": h5py.__version__,
        "numpy_version": np.__version__,
        "python_version": sys.version.split()[0],
        "ranks": comm.size,
        "command_line": command_line,
        # as given, and where it was: a restart from another directory finds the case's
        # data files (analytic.reference, interface.points, relative to the case file),
        # and so does one in a moved project (recorded_case_path)
        "case_path": case.path,
        "case_directory": os.path.dirname(os.path.abspath(case.path)),
        "case_overrides": list(case.overrides),
        "case_text": case.text,
    }


def snapshot_metadata(metadata: Mapping[str, Any]) -> dict[str, Any]:
    """``metadata`` for a snapshot attribute: a case text too long for HDF5 is left out."""
    if len(json.dumps(dict(metadata))) <= _SNAPSHOT_ATTR_LIMIT:
        return dict(metadata)
    return {**metadata, "case_text": "(too long for an HDF5 attribute: see summary.json "
                                     "or a checkpoint's case_text)"}


# -- stop requests -------------------------------------------------------------

class StopRequest:
    """The flag the stop signals set; the run loop reads it at the end of each step.

    ``with request.catching():`` installs the handlers (and restores the previous
    ones after).  A second SIGINT while a stop is pending raises
    KeyboardInterrupt: an impatient Ctrl-C still ends the run at once.
    """

    def __init__(self):
        self.signal = 0

    def handle(self, signum: int, frame=None) -> None:
        if self.signal and signum == signal.SIGINT:
            raise KeyboardInterrupt
        self.signal = int(signum)

    @contextlib.contextmanager
    def catching(self, signals=STOP_SIGNALS):
        previous = {s: signal.signal(s, self.handle) for s in signals}
        try:
            yield self
        finally:
            for s, handler in previous.items():
                signal.signal(s, handler)


@dataclass(frozen=True)
class Stopped:
    """What ``Simulation.run`` returns when a signal or the wall limit stopped it."""

    reason: str
    step: int
    checkpoint: str

    def message(self) -> str:
        return (f"mpisph: stopped by {self.reason} at step {self.step}: checkpoint "
                f"{self.checkpoint}; continue with --restart latest")


def _signal_name(signum: int) -> str:
    try:
        return signal.Signals(signum).name
    except ValueError:
        return f"signal {signum}"


# -- writing -------------------------------------------------------------------

def _remove_file(path: str) -> None:
    """Remove ``path`` if it is a file or a link (a directory in its way stays)."""
    if os.path.islink(path) or os.path.isfile(path):
        os.remove(path)


def _h5_reason(exc: Exception) -> str:
    """One line: the OS's reason if the error has an errno, else h5py's text."""
    code = getattr(exc, "errno", None)
    if code:
        return os.strerror(code)
    return " ".join(str(exc).split())[:300]


def _injected_kill_at() -> int:
    try:
        return int(os.environ.get(INJECT_KILL, "0") or 0)
    except ValueError:
        return 0


def write_file(comm, path: str, distributed: Mapping[str, np.ndarray],
               replicated: Mapping[str, np.ndarray], attrs: Mapping[str, Any],
               kill_before_rename: bool = False) -> None:
    """Write one checkpoint file.  Collective.

    ``distributed[name]`` holds this rank's rows (dataset of global shape, the
    ranks' slices in rank order, as ``io.write_snapshot``); ``replicated`` arrays
    are the same on every rank and written by rank 0; ``attrs`` are rank 0's
    (dicts and lists JSON-encoded).  Written to ``path + ".tmp"``, renamed once
    closed on every rank.  Raises OutputError on every rank on failure, with
    the partial ``.tmp`` removed.
    """
    h5py = _import_h5py()
    layout, offset, total = io._field_layout(comm, distributed)
    encoded: dict[str, Any] = {}
    shapes: dict[str, tuple[str, tuple[int, ...]]] = {}

    def encode() -> None:
        encoded.update(io._encode_attrs(attrs))
        shapes.update({k: (np.asarray(a).dtype.str, np.shape(a)) for k, a in replicated.items()})
    io._on_root(comm, encode, f"{path}: cannot encode checkpoint attributes")
    encoded, shapes = comm.bcast((encoded, shapes), root=0)
    local_bytes = sum(np.asarray(a).nbytes for a in distributed.values())
    size = (comm.allreduce(local_bytes) + sum(np.asarray(a).nbytes for a in replicated.values())
            + io.HDF5_OVERHEAD + io.HDF5_OVERHEAD_PER_DATASET * (len(distributed) + len(replicated)))
    tmp = path + ".tmp"

    def probe() -> None:
        # a full disk found here, on rank 0, before any collective HDF5 call (io.py)
        io.reserve_space(tmp, size)
    try:
        io._on_root(comm, probe, f"{path}: cannot write checkpoint")
    except OutputError:
        io._on_root(comm, lambda: _remove_file(tmp), f"{tmp}: cannot remove")
        raise

    def cleanup() -> None:
        _remove_file(tmp)

    try:
        h5file = (h5py.File(tmp, "w", driver="mpio", comm=comm) if comm.size > 1
                  else h5py.File(tmp, "w"))
    except (OSError, RuntimeError, ValueError) as exc:
        comm.barrier()
        io._on_root(comm, cleanup, f"{tmp}: cannot remove")
        raise OutputError(f"{path}: cannot write checkpoint: {_h5_reason(exc)}") from None

    failure: str | None = None
    try:
        datasets = {}
        for name, dtype, trailing in layout:
            datasets[name] = h5file.create_dataset(f"particles/{name}", shape=(total, *trailing),
                                                   dtype=np.dtype(dtype))
        rep = {}
        for name, (dtype, shape) in shapes.items():
            rep[name] = h5file.create_dataset(name, shape=shape, dtype=np.dtype(dtype))
        for name, value in encoded.items():
            h5file.attrs[name] = value
    except (OSError, RuntimeError, ValueError) as exc:
        failure = f"{path}: cannot write checkpoint: {_h5_reason(exc)}"
    try:
        io._agree(comm, failure)
        try:
            for name, _, _ in layout:
                local = np.ascontiguousarray(distributed[name])
                if len(local):
                    datasets[name][offset:offset + len(local)] = local
            if comm.rank == 0:
                for name, array in replicated.items():
                    if np.size(array):
                        rep[name][...] = np.asarray(array)
        except (OSError, RuntimeError, ValueError) as exc:
            failure = f"{path}: cannot write checkpoint: {_h5_reason(exc)}"
        io._agree(comm, failure)
    except OutputError:
        with contextlib.suppress(OSError, RuntimeError, ValueError):
            h5file.close()
        comm.barrier()
        io._on_root(comm, cleanup, f"{tmp}: cannot remove")
        raise
    try:
        h5file.close()
    except (OSError, RuntimeError, ValueError) as exc:
        failure = f"{path}: cannot write checkpoint: {_h5_reason(exc)}"
    comm.barrier()
    try:
        io._agree(comm, failure)
    except OutputError:
        io._on_root(comm, cleanup, f"{tmp}: cannot remove")
        raise
    if kill_before_rename and comm.rank == 0:
        os.kill(os.getpid(), signal.SIGKILL)
    io._on_root(comm, lambda: os.replace(tmp, path), f"{path}: cannot write checkpoint")


def _decomposition_arrays(decomposition) -> tuple[dict[str, np.ndarray], dict[str, float]]:
    """The RCB tree in force, as arrays and integers.

    Reads Decomposition's private tree: a checkpoint must reproduce the cuts
    of the last partition, which cannot be recomputed from the current positions.
    """
    arrays, scalars = {}, {}
    for key, value in decomposition._tree.items():
        if isinstance(value, np.ndarray):
            arrays[f"decomposition/tree/{key}"] = value
        else:
            scalars[f"decomposition_tree_{key}"] = int(value)
    for key in ("lowers", "uppers", "_region_lower", "_region_upper", "counts"):
        arrays[f"decomposition/{key.lstrip('_')}"] = np.asarray(getattr(decomposition, key))
    scalars["decomposition_rebalance_count"] = int(decomposition.rebalance_count)
    # its parameters, for the record (a restart takes them from the case)
    for key in ("halo_width", "imbalance", "min_width"):
        scalars[f"decomposition_{key}"] = float(getattr(decomposition, key))
    return arrays, scalars


def _restore_decomposition(decomposition, data: Mapping[str, np.ndarray],
                           attrs: Mapping[str, Any]) -> None:
    prefix = "decomposition/tree/"
    tree = {k[len(prefix):]: np.asarray(v) for k, v in data.items() if k.startswith(prefix)}
    for key, value in attrs.items():
        if key.startswith("decomposition_tree_"):
            tree[key[len("decomposition_tree_"):]] = int(value)
    decomposition._tree = tree
    for key in ("lowers", "uppers", "_region_lower", "_region_upper", "counts"):
        setattr(decomposition, key, np.asarray(data[f"decomposition/{key.lstrip('_')}"]))
    decomposition.rebalance_count = int(attrs["decomposition_rebalance_count"])


def simulation_state(sim, dt: float) -> tuple[dict, dict, dict]:
    """(distributed, replicated, attrs) of a Simulation at the end of a step (collective)."""
    comm = sim.comm
    particles = sim.particles
    distributed = dict(particles.fields)
    replicated: dict[str, np.ndarray] = {
        "rank_counts": np.asarray(comm.allgather(len(particles)), dtype=np.int64),
        "history/time": np.asarray(sim.history_time, dtype=np.float64),
        "history/kinetic_energy": np.asarray(sim.history_ke, dtype=np.float64),
        "history/ksp_iterations": np.asarray(sim.ksp_iterations, dtype=np.int64),
        "case_text": np.frombuffer(sim.case.text.encode(), dtype=np.uint8),
        "history/probe": (np.asarray(sim.history_probe, dtype=np.float64)
                          if getattr(sim, "history_probe", None) else np.zeros((0, 4))),
    }
    volumes = getattr(sim, "history_volume", [])
    areas = getattr(sim, "history_area", [])
    replicated["history/volume"] = (np.asarray(volumes, dtype=np.float64) if volumes
                                    else np.zeros((0, 2)))
    replicated["history/area_step"] = np.asarray([s for s, _ in areas], dtype=np.int64)
    replicated["history/area"] = (np.asarray([a for _, a in areas], dtype=np.float64) if areas
                                  else np.zeros((0, 2)))
    if sim.interface is not None:
        replicated["interface/total_mass"] = np.asarray(sim.interface.total_mass)
        replicated["interface/initial_counts"] = np.asarray(sim.interface.initial_counts)
        replicated["interface/phase_counts"] = np.asarray(sim.phase_counts)
    tree, tree_scalars = _decomposition_arrays(sim.decomposition)
    replicated.update(tree)
    attrs = {
        "format": FORMAT,
        "step": int(sim.step),
        "time": float(sim.time),
        "dt": float(dt),
        "n_global": int(sim.n_global),
        "ranks": int(comm.size),
        "dimension": int(sim.dim),
        "field_order": list(particles.fields),
        "phase_changes_total": int(getattr(sim, "phase_changes_total", 0)),
        "neighbour_rebuilds": int(sim.neighbourhood.rebuilds),
        "peak_speed": float(getattr(sim, "peak_speed", 0.0)),
        "min_distance": float(getattr(sim, "min_distance", float("inf"))),
        "clustering_warned": bool(getattr(sim, "clustering_warned", False)),
        "error_history": list(getattr(sim, "error_history", [])),
        "steady": bool(getattr(sim, "steady", False)),
        "steady_change": getattr(sim, "steady_change", None),
        "wall_seconds": float(sim.checkpoints.wall_seconds()),
        "restarts": list(sim.checkpoints.restarts),
        "case_path": sim.case.path,   # see run_metadata
        "case_directory": os.path.dirname(os.path.abspath(sim.case.path)),
        "case_overrides": list(sim.case.overrides),
        "case_raw": sim.case.raw,
        "metadata": {k: v for k, v in sim.metadata.items() if k != "case_text"},
        **tree_scalars,
    }
    return distributed, replicated, attrs


# -- reading -------------------------------------------------------------------

class Checkpoint:
    """A checkpoint opened for a restart: its attributes and replicated arrays on
    every rank; the particles are read by :meth:`read_particles`."""

    def __init__(self, path: str, attrs: dict[str, Any], data: dict[str, np.ndarray]):
        self.path = path
        self.attrs = attrs
        self.data = data

    @property
    def step(self) -> int:
        return int(self.attrs["step"])

    @property
    def time(self) -> float:
        return float(self.attrs["time"])

    @property
    def ranks(self) -> int:
        return int(self.attrs["ranks"])

    @property
    def case_text(self) -> str:
        return bytes(self.data["case_text"]).decode()

    def reading(self, ranks: int) -> str:
        """How ``read_particles`` deals the particles to ``ranks`` ranks, for messages."""
        return "each rank reads back its particles" if self.ranks == ranks else "repartitioned"

    @classmethod
    def open(cls, comm, path: str) -> "Checkpoint":
        """Read the metadata of checkpoint ``path`` (rank 0 reads, all get it).  Collective."""
        found: dict[str, Any] = {}

        def read() -> None:
            h5py = _import_h5py()
            rows: dict[str, tuple[int, ...]] = {}   # the particle datasets' shapes
            try:
                with h5py.File(path, "r") as h5file:
                    raw = {k: io._decode_attr(v) for k, v in h5file.attrs.items()}
                    data = {}

                    def take(name, obj):
                        if not isinstance(obj, h5py.Dataset):
                            return
                        if name.startswith("particles/"):
                            rows[name[len("particles/"):]] = obj.shape
                        else:
                            data[name] = obj[()]
                    h5file.visititems(take)
            except (OSError, RuntimeError, ValueError) as exc:
                raise OutputError(f"{path}: cannot read checkpoint: {exc}") from None
            if raw.get("format") != FORMAT:
                raise OutputError(f"{path}: not an mpisph checkpoint (format "
                                  f"{raw.get('format')!r}, expected {FORMAT!r})")
            problem = _decode_json_attrs(raw) or _damage(raw, data, rows)
            if problem:
                raise OutputError(f"{path}: cannot read checkpoint: {problem}")
            found.update(attrs=raw, data=data)
        io._on_root(comm, read, f"{path}: cannot read checkpoint")
        found = comm.bcast(found, root=0)
        return cls(path, found["attrs"], found["data"])

    def check_case(self, case) -> None:
        """CaseError if ``case`` describes other particles than the checkpoint holds;
        OutputError if the checkpoint lacks the interface state the case needs."""
        saved = self.attrs["case_raw"]
        for section in _STATE_SECTIONS:
            old = json.dumps(saved.get(section), sort_keys=True)
            new = json.dumps(case.raw.get(section), sort_keys=True)
            if old != new:
                raise CaseError(f"--restart {self.path}: the case's [{section}] differs from the "
                                f"checkpoint's ({new} != {old}); the particles cannot continue "
                                "under it")
        old_dt, new_dt = (saved.get("time") or {}).get("dt"), case.time.dt
        if old_dt != new_dt:
            # a fixed step's time is step x dt and its step count end / dt, both from step 0
            case_dt, checkpoint_dt = ("adaptive" if dt is None else repr(dt)
                                      for dt in (new_dt, old_dt))
            raise CaseError(f"--restart {self.path}: the case's time.dt ({case_dt}) differs "
                            f"from the checkpoint's ({checkpoint_dt}); a restart continues "
                            "with the checkpoint's time step")
        if case.dimension != int(self.attrs["dimension"]):
            raise CaseError(f"--restart {self.path}: the checkpoint is {self.attrs['dimension']}D, "
                            f"the case {case.dimension}D")
        missing = [name for name in _INTERFACE_DATA if name not in self.data]
        if has_interface(case) and missing:
            if not isinstance(saved.get("interface"), dict) or not (
                    {"level_set", "points"} & set(saved["interface"])):
                raise CaseError(f"--restart {self.path}: the case defines an interface, the "
                                "checkpoint's run had none (no M_P, N_P(0) to continue from)")
            raise OutputError(f"{self.path}: cannot read checkpoint: dataset {missing[0]!r} "
                              "is missing")

    def read_particles(self, comm, decomposition) -> ParticleSet:
        """Every rank's particles, with the decomposition in force.  Collective.

        On the writer's rank count each rank gets back its own rows and the tree
        is restored; otherwise contiguous slices are partitioned and migrated.
        """
        n = int(self.attrs["n_global"])
        same = self.ranks == comm.size
        if same:
            counts = np.asarray(self.data["rank_counts"], dtype=np.int64)
        else:
            counts = np.array([n * (r + 1) // comm.size - n * r // comm.size
                               for r in range(comm.size)], dtype=np.int64)
        begin = int(counts[:comm.rank].sum())
        end = begin + int(counts[comm.rank])
        fields, failure = {}, None
        h5py = _import_h5py()
        try:
            h5file = (h5py.File(self.path, "r", driver="mpio", comm=comm) if comm.size > 1
                      else h5py.File(self.path, "r"))
        except (OSError, RuntimeError, ValueError) as exc:
            raise OutputError(f"{self.path}: cannot read checkpoint: {exc}") from None
        try:
            for name in self.attrs["field_order"]:
                fields[name] = np.ascontiguousarray(h5file[f"particles/{name}"][begin:end])
        except (OSError, RuntimeError, ValueError, KeyError) as exc:
            failure = f"{self.path}: cannot read checkpoint: {exc}"
        finally:
            h5file.close()
        if failure is None:
            failure = _non_finite(self.path, fields, begin)
        io._agree(comm, failure)
        particles = ParticleSet(fields)
        if same:
            _restore_decomposition(decomposition, self.data, self.attrs)
            return particles
        decomposition.partition(particles["x"])
        return decomposition.migrate(particles)

    def restore(self, sim) -> None:
        """Set the Simulation's step, time, histories and counters from the checkpoint."""
        a, d = self.attrs, self.data
        sim.step = int(a["step"])
        sim.time = float(a["time"])
        sim.history_time = [float(t) for t in d["history/time"]]
        sim.history_ke = [float(k) for k in d["history/kinetic_energy"]]
        sim.ksp_iterations = [int(k) for k in d["history/ksp_iterations"]]
        sim.history_volume = [np.array(row) for row in d["history/volume"]]
        sim.history_area = [(int(s), np.array(row))
                            for s, row in zip(d["history/area_step"], d["history/area"])]
        sim.phase_changes_total = int(a["phase_changes_total"])
        sim.neighbourhood.rebuilds = int(a["neighbour_rebuilds"])
        sim.peak_speed = float(a.get("peak_speed", 0.0))
        if "history/probe" in d:
            sim.history_probe = [np.array(row) for row in d["history/probe"]]
        sim.min_distance = float(a.get("min_distance", float("inf")))
        sim.clustering_warned = bool(a.get("clustering_warned", False))
        sim.error_history = list(a.get("error_history", []))
        if hasattr(sim, "steady"):
            sim.steady = bool(a["steady"])
        if a.get("steady_change") is not None:
            sim.steady_change = float(a["steady_change"])
        if sim.interface is not None:
            sim.interface.total_mass = np.array(d["interface/total_mass"])
            sim.interface.initial_counts = np.array(d["interface/initial_counts"])
            sim.phase_counts = np.array(d["interface/phase_counts"])


def _decode_json_attrs(raw: dict[str, Any]) -> str | None:
    """Decode the JSON-encoded attributes of ``raw`` in place; what is wrong, or None."""
    try:
        names = json.loads(raw.pop(io._JSON_ATTRS, "[]"))
    except (TypeError, ValueError) as exc:
        return f"attribute {io._JSON_ATTRS!r} is not valid JSON ({exc})"
    for name in names if isinstance(names, list) else []:
        if name not in raw:
            continue   # a missing attribute is named by _damage if the restart needs it
        try:
            raw[name] = json.loads(raw[name])
        except (TypeError, ValueError) as exc:
            return f"attribute {name!r} is not valid JSON ({exc})"
    return None


def _damage(attrs: Mapping[str, Any], data: Mapping[str, np.ndarray],
            rows: Mapping[str, tuple[int, ...]]) -> str | None:
    """What makes a checkpoint's decoded ``attrs``, replicated ``data`` and particle
    dataset shapes ``rows`` unusable for a restart, or None (serial)."""
    for name, kind in _REQUIRED_ATTRS.items():
        if name not in attrs:
            return f"attribute {name!r} is missing"
        value = attrs[name]
        if kind in (int, float):   # a number, not a bool; an int will do for a float
            fits = (isinstance(value, (int, float) if kind is float else int)
                    and not isinstance(value, bool))
        else:
            fits = isinstance(value, kind)
        if not fits:
            return f"attribute {name!r} is {value!r}, not of type {kind.__name__}"
    for name in _REQUIRED_DATA:
        if name not in data:
            return f"dataset {name!r} is missing"
    try:
        bytes(data["case_text"]).decode()
    except (TypeError, ValueError) as exc:
        return f"dataset 'case_text' is not a case file's text ({exc})"
    n = attrs["n_global"]
    order = attrs["field_order"]
    if not all(isinstance(name, str) for name in order) or not {"x", "v", "id"} <= set(order):
        return f"attribute 'field_order' is {order!r}, not a list of the particle fields"
    for name in order:
        if name not in rows:
            return f"dataset 'particles/{name}' is missing"
        if not rows[name] or rows[name][0] != n:
            found = rows[name][0] if rows[name] else "no"
            return f"dataset 'particles/{name}' has {found} rows, not n_global = {n}"
    counts = np.asarray(data["rank_counts"])
    if (counts.ndim != 1 or len(counts) != attrs["ranks"] or counts.dtype.kind not in "iu"
            or np.any(counts < 0) or int(counts.sum()) != n):
        return (f"dataset 'rank_counts' is {counts.tolist()}, not {attrs['ranks']} counts "
                f"adding up to n_global = {n}")
    return None


def _non_finite(path: str, fields: Mapping[str, np.ndarray], begin: int) -> str | None:
    """The message for the first NaN/inf in this rank's ``fields`` (its rows from
    ``begin``) of the fields the run keeps finite, or None."""
    for name in _FINITE_FIELDS:
        if name not in fields:
            continue
        a = fields[name]
        bad = ~np.isfinite(a.reshape(len(a), -1)).all(axis=1)
        if bad.any():
            k = int(np.flatnonzero(bad)[0])
            return (f"{path}: cannot read checkpoint: particles/{name} holds NaN or inf "
                    f"(row {begin + k}, particle id {int(fields['id'][k])})")
    return None


# -- the output directory of a restart -------------------------------------------

def _diagnostics_kept(path: str, step: int) -> tuple[list[list[str]], int]:
    """(the header and the rows of steps <= ``step``, how many rows go) of a
    diagnostics file (serial; none for a missing or empty file)."""
    if not os.path.exists(path):
        return [], 0
    with open(path, newline="") as stream:
        rows = list(csv.reader(stream))
    if not rows:
        return [], 0
    header, kept = rows[0], [rows[0]]
    column = header.index("step") if "step" in header else 0
    for row in rows[1:]:
        try:
            if len(row) == len(header) and int(row[column]) <= step:
                kept.append(row)
        except ValueError:
            continue      # a row cut short by a crash
    return kept, len(rows) - len(kept)


def _truncate_diagnostics(path: str, step: int) -> None:
    """Keep the header and the rows of steps <= ``step`` (rank 0; atomic)."""
    kept, _ = _diagnostics_kept(path, step)
    if not kept:
        return
    # rewritten even with nothing dropped: a last row's line end lost to a crash comes back
    tmp = path + ".tmp"
    with open(tmp, "w", newline="") as stream:
        csv.writer(stream, lineterminator="\n").writerows(kept)
        stream.flush()
        os.fsync(stream.fileno())
    os.replace(tmp, path)


def trim_run(comm, outdir: str, step: int) -> None:
    """Make ``outdir`` what it was at checkpoint step ``step``.  Collective.

    Removes summary.json, the snapshots and checkpoints of later steps and any
    ``.tmp`` left by a killed write, and the diagnostics rows of later steps,
    so that the continued run appends without duplicates.
    """
    def trim() -> None:
        for path in files_after(outdir, step):
            os.remove(path)
        _truncate_diagnostics(os.path.join(outdir, "diagnostics.csv"), step)

    io._on_root(comm, trim, f"{outdir}: cannot prepare the restart")


def files_after(outdir: str, step: int) -> list[str]:
    """The files a restart from checkpoint step ``step`` removes from ``outdir``
    (``trim_run``): summary.json, the snapshots and checkpoints of later steps and
    any ``.tmp`` left by a killed write (serial)."""
    found = [os.path.join(outdir, name) for name in ("summary.json", "summary.json.tmp")
             if os.path.lexists(os.path.join(outdir, name))]
    for directory in ("snapshots", DIRECTORY):
        found += [path for later, path in _numbered(os.path.join(outdir, directory))
                  if later > step]
        found += sorted(glob.glob(os.path.join(outdir, directory, "*.tmp")))
    return found


def diagnostics_rows_after(outdir: str, step: int) -> int:
    """How many rows of ``outdir``'s diagnostics a restart from ``step`` drops (serial)."""
    return _diagnostics_kept(os.path.join(outdir, "diagnostics.csv"), step)[1]


# -- the schedule: when to write, when to stop -------------------------------------

class Schedule:
    """Decides, at the end of every step, whether to write a checkpoint and whether
    to stop (signal, wall limit).  ``after_step`` is collective: one allreduce."""

    def __init__(self, comm, case, outdir: str, stop: StopRequest | None = None,
                 restart: Checkpoint | None = None):
        self.comm = comm
        self.case = case
        self.outdir = outdir
        self.stop = stop if stop is not None else StopRequest()
        self.started = perf_counter()
        self.wall_limit = (parse_wall_limit(case.run.wall_limit)
                           if case.run.wall_limit is not None else None)
        self.longest_step = 0.0
        self.write_seconds: float | None = None   # the longest checkpoint write so far
        self.written = 0
        self._mark = self.started
        self._last_write = self.started
        self._wall_before = float(restart.attrs.get("wall_seconds", 0.0)) if restart else 0.0
        self.restarts = list(restart.attrs.get("restarts", [])) if restart else []
        if restart is not None:
            self.restarts.append({"checkpoint": restart.path, "step": restart.step,
                                  "ranks": comm.size, "written_on_ranks": restart.ranks})

    def wall_seconds(self) -> float:
        """Wall seconds of the run so far, earlier segments (before restarts) included."""
        return self._wall_before + perf_counter() - self.started

    def start(self) -> None:
        """Call as the step loop begins: step times are measured from here."""
        self._mark = perf_counter()

    def _margin(self) -> float:
        write = self.write_seconds if self.write_seconds is not None else self.longest_step
        return 2.0 * self.longest_step + write

    def after_step(self, sim, dt: float) -> Stopped | None:
        """Collective: write a checkpoint if one is due; stop (returns Stopped) if asked."""
        now = perf_counter()
        self.longest_step = max(self.longest_step, now - self._mark)
        elapsed = now - self.started
        settings = self.case.checkpoint
        local = np.array([
            self.stop.signal,
            self.wall_limit is not None and elapsed + self._margin() >= self.wall_limit,
            settings.wall_minutes > 0 and now - self._last_write >= 60.0 * settings.wall_minutes,
        ], dtype=np.int64)
        flags = np.empty_like(local)
        self.comm.Allreduce(local, flags, op=mpi().MAX)
        stop_signal, wall_stop, wall_due = (int(f) for f in flags)
        result = None
        if (stop_signal or wall_stop) and not sim.finished():
            reason = (_signal_name(stop_signal) if stop_signal
                      else f"run.wall_limit = {self.case.run.wall_limit}")
            result = Stopped(reason, sim.step, self.write(sim, dt))
        elif (settings.every and sim.step % settings.every == 0) or wall_due:
            self.write(sim, dt)
        self._mark = perf_counter()
        return result

    def write(self, sim, dt: float) -> str:
        """Write the checkpoint of the current step and prune old ones.  Collective."""
        began = perf_counter()
        path = checkpoint_path(self.outdir, sim.step)
        distributed, replicated, attrs = simulation_state(sim, dt)
        self.written += 1
        kill = _injected_kill_at() == self.written
        previous = self.comm.bcast(list_checkpoints(self.outdir) if self.comm.rank == 0 else None,
                                   root=0)
        try:
            with sim.timers.phase("output"):
                write_file(self.comm, path, distributed, replicated, attrs,
                           kill_before_rename=kill)
        except OutputError as err:
            kept = f"; the previous checkpoint {previous[-1][1]} is intact" if previous else ""
            raise OutputError(f"{err}{kept}") from None
        self._prune()
        sim.solver.set_up_afresh_next()   # the restarted run starts with a fresh set-up too
        self._last_write = perf_counter()
        # the longest write, as the margin takes the longest step: one slow write among
        # fast ones (ranks oversubscribed, a busy file system) must not be forgotten
        self.write_seconds = max(self.write_seconds or 0.0, self._last_write - began)
        return path

    def _prune(self) -> None:
        if self.comm.rank != 0:
            return
        for _, path in list_checkpoints(self.outdir)[:-self.case.checkpoint.keep]:
            try:
                os.remove(path)
            except OSError as exc:
                print(f"mpisph: warning: cannot remove old checkpoint {path}: {io._reason(exc)}",
                      file=sys.stderr, flush=True)
