"""Rayleigh-Taylor instability: the tip positions, the fundamental mode and linear theory.

Pure numpy except the ``probe`` (collective: it reduces over ranks and takes the
communicator first).  The vertical is the last axis, gravity points down it; the
light phase is the one of lower density.
"""
from __future__ import annotations

import math

import numpy as np

from .parallel import global_max, global_sum

PROBE_COLUMNS = ("time", "bubble_tip", "spike_tip", "mode_amplitude")
"""One row per step: the highest light particle, the lowest heavy particle (along the
vertical) and the fundamental mode of the vertical velocity (``mode_amplitude``)."""


def probe(comm, x: np.ndarray, v: np.ndarray, volume: np.ndarray, phase: np.ndarray,
          light: int, lower: np.ndarray, length: np.ndarray, time: float) -> np.ndarray:
    """Collective: a row of :data:`PROBE_COLUMNS`.

    mode_amplitude = 2 sum_i V_i v_i sin(k (x_i - x_0)) / sum_i V_i, k = 2 pi / L_x: the
    sin(k x) Fourier coefficient of the vertical velocity, averaged over the height; in
    the linear regime it grows like the interface amplitude, as sinh(n t) from rest.
    """
    up = x.shape[1] - 1
    is_light = phase == light
    bubble = global_max(comm, np.max(x[is_light, up], initial=-np.inf))
    spike = -global_max(comm, np.max(-x[~is_light, up], initial=-np.inf))
    k = 2.0 * math.pi / length[0]
    weighted, total = global_sum(comm, [np.sum(volume * v[:, up] * np.sin(k * (x[:, 0] - lower[0]))),
                                        np.sum(volume)])
    return np.array([time, bubble, spike, 2.0 * weighted / total])


def linear_growth_rate(atwood: float, gravity: float, wavenumber: float, nu: float,
                       depth: float = math.inf) -> float:
    """Growth rate n of a small Rayleigh-Taylor perturbation of wavenumber k between two
    fluids of the same kinematic viscosity nu:

    n = sqrt(A g k tanh(k d) + nu^2 k^4) - nu k^2,

    the approximation of Duff, Harlow & Hirt (1962, Phys. Fluids 5:417) to the exact
    dispersion relation of Chandrasekhar (1961, Hydrodynamic and Hydromagnetic
    Stability, ch. X, §94), with tanh(k d) for walls at a distance d from the interface
    on both sides (inviscid, equal depths).  A = (rho_h - rho_l) / (rho_h + rho_l).
    """
    kd = math.tanh(wavenumber * depth) if math.isfinite(depth) else 1.0
    return math.sqrt(atwood * gravity * wavenumber * kd + nu ** 2 * wavenumber ** 4) - nu * wavenumber ** 2


def fit_growth_rate(time: np.ndarray, amplitude: np.ndarray) -> float:
    """The n of amplitude(t) = c sinh(n t) (growth from rest) that fits best in the
    least-squares sense of log|amplitude|; a grid search refined around the best n."""
    t = np.asarray(time, dtype=np.float64)
    log_a = np.log(np.abs(np.asarray(amplitude, dtype=np.float64)))
    ok = np.isfinite(log_a) & (t > 0)
    t, log_a = t[ok], log_a[ok]
    if len(t) < 3:
        return float("nan")

    def residual(n: float) -> float:
        model = np.log(np.sinh(n * t))
        c = np.mean(log_a - model)
        return float(np.sum((log_a - model - c) ** 2))

    grid = np.linspace(0.01, 20.0, 2000)
    for _ in range(3):
        best = grid[int(np.argmin([residual(n) for n in grid]))]
        step = grid[1] - grid[0]
        grid = np.linspace(max(best - 2 * step, 1e-6), best + 2 * step, 200)
    return float(best)


def tips_at(history: np.ndarray, times) -> dict[str, float]:
    """The bubble and spike tips at the recorded times closest to each of ``times``."""
    out = {}
    for t in times:
        k = int(np.argmin(np.abs(history[:, 0] - t)))
        if abs(history[k, 0] - t) > 0.05 * max(t, 1.0):
            continue
        label = f"{t:g}".replace(".", "_")
        out[f"bubble_tip_t{label}"] = float(history[k, 1])
        out[f"spike_tip_t{label}"] = float(history[k, 2])
    return out
