"""Accuracy figures for summary.json: errors against a case's analytic solution."""
from __future__ import annotations

import numpy as np

from .parallel import global_max, global_sum


def coordinates(x: np.ndarray) -> dict[str, np.ndarray]:
    """Expression variables x, y, z from positions (z = 0 in 2D)."""
    names = ("x", "y", "z")
    out = {names[a]: x[:, a] for a in range(x.shape[1])}
    out.setdefault("z", np.zeros(len(x)))
    return out


def velocity_errors(comm, x: np.ndarray, v: np.ndarray, exact_velocity, t: float) -> dict[str, float]:
    """Relative L2 and L-infinity velocity errors over all particles (collective).

    L2 = sqrt(sum |v - v_exact|^2 / sum |v_exact|^2); Linf = max |v - v_exact| / max |v_exact|.
    """
    c = coordinates(x)
    exact = np.stack([np.broadcast_to(e(c["x"], c["y"], c["z"], t), (len(x),))
                      for e in exact_velocity], axis=1) if len(x) else np.zeros_like(v)
    diff2 = np.sum((v - exact) ** 2, axis=1)
    ref2 = np.sum(exact ** 2, axis=1)
    sums = global_sum(comm, np.array([diff2.sum(), ref2.sum()]))
    max_diff = global_max(comm, np.sqrt(diff2.max(initial=0.0)))
    max_ref = global_max(comm, np.sqrt(ref2.max(initial=0.0)))
    return {
        "velocity_l2_error": float(np.sqrt(sums[0] / sums[1])) if sums[1] > 0 else float("nan"),
        "velocity_linf_error": max_diff / max_ref if max_ref > 0 else float("nan"),
    }


def decay_rate(times: np.ndarray, kinetic_energy: np.ndarray) -> float:
    """Velocity-amplitude decay rate from a least-squares fit of ln KE = c - 2 k t."""
    times = np.asarray(times, dtype=np.float64)
    ke = np.asarray(kinetic_energy, dtype=np.float64)
    keep = ke > 0
    if keep.sum() < 2:
        return float("nan")
    slope = np.polyfit(times[keep], np.log(ke[keep]), 1)[0]
    return float(-0.5 * slope)
