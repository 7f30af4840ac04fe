"""Wall-clock time per phase of the step, mirrored as PETSc log events.

``with timers.phase("ksp_solve"):`` adds the block's wall time to that phase
on this rank and, when a PETSc module is given, brackets it with the PETSc
event ``"mpisph: KSP solve"``, so ``-log_view`` lists the mpisph phases next
to PETSc's own events.  Phases nest and the Python accumulator is exclusive:
a phase opened inside another (a halo refresh inside the operators) stops the
outer one's clock, so the phases never count a second twice and, with the
time outside every phase ("other"), add up to the wall time.  PETSc events
are inclusive, as PETSc reports them.

Times are per rank and include waiting in the phase's collectives, so load
imbalance shows up in the phase where ranks wait.  ``max_over_ranks`` is the
collective reduction the summary and the benchmark report.  The cost is two
``perf_counter`` calls and a list operation per phase, a few microseconds a
step against milliseconds of work.  ``track_faults`` adds the minor page faults per
phase (``getrusage``, one call a phase change): where fresh memory is touched.
"""
from __future__ import annotations

import resource
from time import perf_counter, process_time

import numpy as np

PHASES: dict[str, str] = {
    "neighbour_search": "mpisph: neighbour search",
    "halo_exchange": "mpisph: halo exchange + migration",
    "operators": "mpisph: operators",
    "viscous_solve": "mpisph: viscous solve",
    "matrix_assembly": "mpisph: matrix assembly",
    "amg_setup": "mpisph: AMG setup",
    "ksp_solve": "mpisph: KSP solve",
    "shifting": "mpisph: shifting/interface",
    "output": "mpisph: output",
}
"""Phase keys and their PETSc event names, in step order."""

OTHER = "other"
"""Key of the wall time spent outside every phase (reductions, checks, the loop)."""


class _Phase:
    """The context manager of one phase (one per phase, reused: no allocation)."""

    __slots__ = ("timers", "index", "event")

    def __init__(self, timers: "Timers", index: int, event):
        self.timers = timers
        self.index = index
        self.event = event

    def __enter__(self) -> "_Phase":
        self.timers._enter(self.index)
        if self.event is not None:
            self.event.begin()
        return self

    def __exit__(self, *exc) -> None:
        if self.event is not None:
            self.event.end()
        self.timers._exit(self.index)


class Timers:
    """Exclusive wall seconds per phase on this rank, plus optional step marks.

    ``PETSc`` (the petsc4py module) registers one log event per phase; without
    it only the Python accumulator runs.  ``track_cpu()`` adds a CPU-time
    accumulator per phase (``process_time``; the benchmark uses it because
    wall time on cores shared with other jobs depends on when the process was
    descheduled).  ``step_marks``, when set to a list (the benchmark does),
    receives ``(perf_counter(), process_time(), seconds per phase, CPU seconds
    per phase or None, minor page faults, minor faults per phase or None)`` at every
    ``mark_step``, so that a window of steps can be measured apart from set-up and
    warm-up.  ``track_faults()`` adds the per-phase fault counter.
    """

    def __init__(self, comm, PETSc=None):
        self.comm = comm
        self.seconds = [0.0] * len(PHASES)
        self.cpu_seconds: list[float] | None = None
        self.faults: list[int] | None = None
        self.started = perf_counter()
        self.step_marks: list[tuple[float, float, list[float], list[float] | None,
                                    int, list[int] | None]] | None = None
        self._stack: list[int] = []
        self._since = 0.0
        self._cpu_since = 0.0
        self._faults_since = 0
        self._phases = {
            name: _Phase(self, k, PETSc.Log.Event(label) if PETSc is not None else None)
            for k, (name, label) in enumerate(PHASES.items())
        }

    def phase(self, name: str) -> _Phase:
        """The context manager timing phase ``name`` (a key of ``PHASES``)."""
        try:
            return self._phases[name]
        except KeyError:
            raise ValueError(f"unknown timing phase {name!r}; phases are "
                             f"{', '.join(PHASES)}") from None

    def track_cpu(self) -> None:
        """Also accumulate CPU seconds per phase (call outside every phase)."""
        if self._stack:
            raise RuntimeError("track_cpu() inside a timing phase")
        self.cpu_seconds = [0.0] * len(PHASES)

    def track_faults(self) -> None:
        """Also count minor page faults per phase (call outside every phase): a page the
        process touches for the first time since it was mapped, which the kernel must
        find and zero (3.7 us each on the AMD kind's virtual machine)."""
        if self._stack:
            raise RuntimeError("track_faults() inside a timing phase")
        self.faults = [0] * len(PHASES)

    def _enter(self, index: int) -> None:
        now = perf_counter()
        cpu = self.cpu_seconds
        if cpu is not None:
            cpu_now = process_time()
        faults = self.faults
        if faults is not None:
            faults_now = minor_faults()
        if self._stack:
            top = self._stack[-1]
            self.seconds[top] += now - self._since
            if cpu is not None:
                cpu[top] += cpu_now - self._cpu_since
            if faults is not None:
                faults[top] += faults_now - self._faults_since
        self._stack.append(index)
        self._since = now
        if cpu is not None:
            self._cpu_since = cpu_now
        if faults is not None:
            self._faults_since = faults_now

    def _exit(self, index: int) -> None:
        now = perf_counter()
        top = self._stack.pop()
        self.seconds[top] += now - self._since
        self._since = now
        cpu = self.cpu_seconds
        if cpu is not None:
            cpu_now = process_time()
            cpu[top] += cpu_now - self._cpu_since
            self._cpu_since = cpu_now
        faults = self.faults
        if faults is not None:
            faults_now = minor_faults()
            faults[top] += faults_now - self._faults_since
            self._faults_since = faults_now

    def mark_step(self) -> None:
        """Record the end of a step's computation, if ``step_marks`` is a list."""
        if self.step_marks is not None:
            cpu = list(self.cpu_seconds) if self.cpu_seconds is not None else None
            faults = list(self.faults) if self.faults is not None else None
            self.step_marks.append((perf_counter(), process_time(), list(self.seconds), cpu,
                                    minor_faults(), faults))

    def reset(self) -> None:
        """Zero the accumulators and restart the wall clock (local)."""
        self.seconds = [0.0] * len(PHASES)
        if self.cpu_seconds is not None:
            self.cpu_seconds = [0.0] * len(PHASES)
        if self.faults is not None:
            self.faults = [0] * len(PHASES)
        self.started = perf_counter()
        if self.step_marks is not None:
            self.step_marks = []

    def totals(self, wall: float | None = None) -> dict[str, float]:
        """This rank's seconds per phase; with ``wall``, also ``other`` = wall - their sum."""
        return _with_other(self.seconds, wall)

    def _marks(self, first: int, last: int):
        if self.step_marks is None or not (0 <= first <= last < len(self.step_marks)):
            raise ValueError(f"step marks {first} and {last} were not recorded")
        return self.step_marks[first], self.step_marks[last]

    def window(self, first: int, last: int) -> tuple[float, dict[str, float]]:
        """Wall seconds and seconds per phase (with ``other``) between two step marks (local)."""
        (t0, _, s0, *_), (t1, _, s1, *_) = self._marks(first, last)
        return t1 - t0, _with_other([b - a for a, b in zip(s0, s1)], t1 - t0)

    def cpu_window(self, first: int, last: int) -> tuple[float, dict[str, float] | None]:
        """CPU seconds between two step marks and, with ``track_cpu``, CPU seconds per
        phase (with ``other``) (local).  Unlike wall time, barely changed by other
        jobs sharing the cores; MPI's busy waiting counts."""
        (_, c0, _, p0, *_), (_, c1, _, p1, *_) = self._marks(first, last)
        if p0 is None or p1 is None:
            return c1 - c0, None
        return c1 - c0, _with_other([b - a for a, b in zip(p0, p1)], c1 - c0)

    def faults_window(self, first: int, last: int) -> tuple[int, dict[str, int] | None]:
        """Minor page faults between two step marks and, with ``track_faults``, per phase
        (with ``other``) (local)."""
        (*_, f0, p0), (*_, f1, p1) = self._marks(first, last)
        if p0 is None or p1 is None:
            return f1 - f0, None
        return f1 - f0, _with_other([b - a for a, b in zip(p0, p1)], f1 - f0)


def minor_faults() -> int:
    """This process's minor page faults so far (``getrusage``)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_minflt


def _with_other(seconds: list[float], total: float | None) -> dict[str, float]:
    out = dict(zip(PHASES, seconds))
    if total is not None:
        out[OTHER] = max(0.0, total - sum(seconds))
    return out


def max_over_ranks(comm, seconds: dict[str, float]) -> dict[str, float]:
    """The largest value of each entry over the ranks (collective; same keys everywhere)."""
    from mpi4py import MPI
    local = np.array([float(seconds[k]) for k in seconds], dtype=np.float64)
    out = np.empty_like(local)
    comm.Allreduce(local, out, op=MPI.MAX)
    return dict(zip(seconds, (float(v) for v in out)))


def fractions(seconds: dict[str, float]) -> dict[str, float]:
    """Each entry's share of their sum (all zeros if the sum is zero)."""
    total = sum(seconds.values())
    return {k: (v / total if total > 0 else 0.0) for k, v in seconds.items()}
