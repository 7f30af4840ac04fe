"""The collapse of a liquid column (dam break): the surge front against Martin & Moyce.

Martin & Moyce (1952, Phil. Trans. R. Soc. A 244:312) released a column of water of
width a and height n^2 a on a dry horizontal plane and filmed the front (the toe of the
surge) spreading along it; they give its distance from the back wall, Z = z / a, against
T = t sqrt(2 g / a).  Here the heavy phase is the liquid, gravity points down the last
axis and the front moves along the first one, away from the wall at its lower end.

Pure numpy except the ``probe`` (collective: it reduces over ranks and takes the
communicator first).
"""
from __future__ import annotations

import math

import numpy as np

from .parallel import global_max

PROBE_COLUMNS = ("time", "front")
"""One row per step: the time and the front, the largest first coordinate of the heavy
phase's particles plus half a particle spacing (the edge of the last particle's cell)."""


def probe(comm, x: np.ndarray, phase: np.ndarray, heavy: int, spacing: float,
          time: float) -> np.ndarray:
    """Collective: a row of :data:`PROBE_COLUMNS`."""
    front = global_max(comm, np.max(x[phase == heavy, 0], initial=-np.inf))
    return np.array([time, front + 0.5 * spacing])


def scaled(time, front, width: float, gravity: float,
           lower: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """(T, Z) of fronts at times: T = t sqrt(2 g / a), Z = (front - lower) / a, a the
    column's width and ``lower`` the back wall's first coordinate."""
    time, front = np.asarray(time, dtype=np.float64), np.asarray(front, dtype=np.float64)
    return time * math.sqrt(2.0 * gravity / width), (front - lower) / width


def front_errors(history: np.ndarray, reference: np.ndarray, width: float, gravity: float,
                 lower: float = 0.0, upper: float = math.inf,
                 spacing: float = 0.0) -> dict[str, float]:
    """The front against ``reference`` rows (T, Z) at the reference times the run covers
    (the front interpolated linearly in time between steps): Z at each as
    ``front_Z_T<T>`` with its relative error ``front_error_T<T>``, and the largest
    error, ``front_error_max``.  ``lower``: the back wall's first coordinate; ``upper``:
    the far wall's.  A reference time is left out once the run's front has reached the
    far wall (within ``spacing``) or where the experiment's front lies beyond it: the
    tank ends there, the experiment's plane did not."""
    T, Z = scaled(history[:, 0], history[:, 1], width, gravity, lower)
    reached = np.nonzero(history[:, 1] >= upper - spacing)[0]
    T_end = T[-1]
    if len(reached):   # the time it got there, interpolated between the steps
        k = reached[0]
        T_end = T[k] if k == 0 else float(np.interp(
            upper - spacing, history[k - 1:k + 1, 1], T[k - 1:k + 1]))
    out: dict[str, float] = {}
    worst = 0.0
    for t_ref, z_ref in np.asarray(reference, dtype=np.float64).reshape(-1, 2):
        if not T[0] <= t_ref <= T_end or lower + z_ref * width >= upper:
            continue
        z = float(np.interp(t_ref, T, Z))
        label = f"{t_ref:g}".replace(".", "_")
        out[f"front_Z_T{label}"] = z
        error = abs(z - z_ref) / z_ref
        out[f"front_error_T{label}"] = error
        worst = max(worst, error)
    out["front_error_max"] = worst if out else float("nan")
    return out
