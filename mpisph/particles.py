"""Particle storage: a set of named arrays sharing their first axis.

Every field a particle carries lives in one ``ParticleSet``; migration and
checkpointing iterate over ``fields`` so that a field added later travels with
its particle without touching the exchange code.
"""
from __future__ import annotations

from typing import Iterable

import numpy as np

# dtypes of the fields every run carries; a case may add more.
STANDARD_FIELDS = {
    "x": np.float64,      # position (n, dim)
    "v": np.float64,      # velocity (n, dim)
    "p": np.float64,      # pressure
    "rho": np.float64,    # density (constant per phase in ISPH)
    "mass": np.float64,   # mass m_i
    "mu": np.float64,     # dynamic viscosity
    "phase": np.int32,    # index into the case's phase list
    "phi": np.float64,    # level-set signed distance (eqs. 18-20)
    "id": np.int64,       # unique, constant for a particle's life
}


class ParticleSet:
    """Owned particles of one rank: ``fields[name]`` has shape ``(n, ...)``."""

    def __init__(self, fields: dict[str, np.ndarray]):
        sizes = {len(a) for a in fields.values()}
        if len(sizes) > 1:
            raise ValueError(f"particle fields differ in length: {sizes}")
        self.fields = {k: np.ascontiguousarray(a) for k, a in fields.items()}

    def __len__(self) -> int:
        return len(self.fields["id"])

    def __getitem__(self, name: str) -> np.ndarray:
        return self.fields[name]

    def __setitem__(self, name: str, value: np.ndarray) -> None:
        if len(value) != len(self):
            raise ValueError(f"field {name!r} has {len(value)} rows, not {len(self)}")
        self.fields[name] = value

    def __contains__(self, name: str) -> bool:
        return name in self.fields

    @property
    def dim(self) -> int:
        return self.fields["x"].shape[1]

    def take(self, index: np.ndarray) -> "ParticleSet":
        """The particles at ``index`` (an integer or boolean array), as a new set."""
        return ParticleSet({k: a[index] for k, a in self.fields.items()})

    def empty_like(self) -> "ParticleSet":
        return ParticleSet({k: a[:0] for k, a in self.fields.items()})

    @staticmethod
    def concatenate(parts: Iterable["ParticleSet"]) -> "ParticleSet":
        parts = list(parts)
        names = parts[0].fields.keys()
        return ParticleSet({k: np.concatenate([p.fields[k] for p in parts]) for k in names})
