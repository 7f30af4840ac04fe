"""The computational box: bounds and per-axis periodicity."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Box:
    """Axis-aligned box ``[lower, upper)``; ``periodic[a]`` wraps axis ``a``."""

    lower: np.ndarray
    upper: np.ndarray
    periodic: tuple[bool, ...]

    def __post_init__(self):
        object.__setattr__(self, "lower", np.asarray(self.lower, dtype=np.float64))
        object.__setattr__(self, "upper", np.asarray(self.upper, dtype=np.float64))
        object.__setattr__(self, "periodic", tuple(bool(p) for p in self.periodic))

    @property
    def dim(self) -> int:
        return len(self.lower)

    @property
    def length(self) -> np.ndarray:
        return self.upper - self.lower

    @property
    def volume(self) -> float:
        return float(np.prod(self.length))

    def wrap(self, x: np.ndarray) -> np.ndarray:
        """Positions mapped back into the box along periodic axes."""
        x = np.array(x, dtype=np.float64, copy=True)
        for a in range(self.dim):
            if self.periodic[a]:
                offset = x[:, a] - self.lower[a]
                # mod only where it changes something (it leaves [0, L) as it is, and
                # is the slow part: 2 ms a call at 10^5); the same bits everywhere
                out = (offset < 0.0) | (offset >= self.length[a])
                if out.any():
                    offset[out] = np.mod(offset[out], self.length[a])
                x[:, a] = self.lower[a] + offset
                # mod can return exactly L for tiny negative inputs
                x[x[:, a] >= self.upper[a], a] = self.lower[a]
        return x

    def minimum_image(self, dx: np.ndarray) -> np.ndarray:
        """Separation vectors wrapped to the nearest periodic image."""
        dx = np.array(dx, dtype=np.float64, copy=True)
        for a in range(self.dim):
            if self.periodic[a]:
                L = self.length[a]
                dx[..., a] -= L * np.round(dx[..., a] / L)
        return dx
