"""Scratch arrays reused from step to step.

Every step builds arrays of about the same sizes: two pair geometries (at x* and
x^{n+1}), the PPE matrix and the preconditioner's.  Allocated afresh each step,
each is new memory that the kernel maps and zeroes page by page on first touch
(freed memory goes back to the OS, ``_deps.release_freed_memory``): at 10^6
particles that cost ~1 s of a 7 s step on this machine (docs/performance-history.md).
Kept here they are mapped once.  An array handed out under a name is valid
until the same name is taken again: the caller keeps the lifetimes apart.
"""
from __future__ import annotations

import numpy as np

HEADROOM = 1.05
"""A regrown array is this much longer than asked for: the pair and entry counts
drift from step to step, and each regrowth is a fresh allocation."""


class Scratch:
    """Named arrays of one run, grown on demand, never shrunk."""

    def __init__(self) -> None:
        self._arrays: dict[str, np.ndarray] = {}

    def take(self, name: str, length: int, dtype=np.float64) -> np.ndarray:
        """An array of at least ``length`` entries of ``dtype`` (contents undefined)."""
        array = self._arrays.get(name)
        if array is None or len(array) < length or array.dtype != np.dtype(dtype):
            self._arrays.pop(name, None)      # the old one goes before the new is made
            array = np.empty(int(length * HEADROOM) + 64, dtype=dtype)
            self._arrays[name] = array
        return array

    def held(self, name: str, dtype=np.float64) -> np.ndarray:
        """The array under ``name`` as it is (empty if none, or of another dtype): for
        a kernel that grows its own output and hands the grown array back to ``keep``."""
        array = self._arrays.get(name)
        if array is None or array.dtype != np.dtype(dtype):
            return np.zeros(0, dtype=dtype)
        return array

    def keep(self, name: str, array: np.ndarray) -> None:
        """Hold ``array`` under ``name`` (replacing the one held)."""
        self._arrays[name] = array

    def lend(self, name: str, *shapes: tuple[int, ...]) -> list[np.ndarray]:
        """Float64 arrays of ``shapes``, laid one after another in the float64 array held
        under ``name`` (contents undefined), or new arrays if that one is shorter or
        none is held: for a stage that runs while ``name``'s own contents are dead, so
        that its arrays need no memory of their own.  Valid until ``name`` is taken again."""
        sizes = [int(np.prod(shape)) for shape in shapes]
        array = self._arrays.get(name)
        if array is None or array.dtype != np.float64 or len(array) < sum(sizes):
            return [np.empty(shape) for shape in shapes]
        ends = np.cumsum(sizes)
        return [array[end - size:end].reshape(shape)
                for end, size, shape in zip(ends, sizes, shapes)]

    @property
    def nbytes(self) -> int:
        return sum(a.nbytes for a in self._arrays.values())


def array(scratch: Scratch | None, name: str, length: int, dtype=np.float64) -> np.ndarray:
    """``scratch.take(name, length, dtype)``, or a new array without a scratch."""
    if scratch is None:
        return np.empty(length, dtype=dtype)
    return scratch.take(name, length, dtype)
