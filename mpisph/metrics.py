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


# -- named benchmarks with walls (issue #5) ------------------------------------------

def poiseuille_velocity(y: np.ndarray, t: float, force: float, nu: float, width: float,
                        terms: int = 200) -> np.ndarray:
    """Start-up plane Poiseuille flow between plates at y = 0 and y = width (Morris,
    Fox & Zhu 1997, eq. 21, with the sign that makes u > 0 along the force):

    u(y, t) = F/(2 nu) y (L - y) - sum_n 4 F L^2 / (nu pi^3 (2n+1)^3)
              sin((2n+1) pi y / L) exp(-(2n+1)^2 pi^2 nu t / L^2).
    """
    y = np.asarray(y, dtype=np.float64)
    L = width
    u = 0.5 * force / nu * y * (L - y)
    for n in range(terms):
        k = 2 * n + 1
        decay = np.exp(-(k * np.pi / L) ** 2 * nu * t)
        if decay < 1e-300:
            break
        u -= 4.0 * force * L * L / (nu * np.pi ** 3 * k ** 3) * np.sin(k * np.pi * y / L) * decay
    return u


def duct_steady_velocity(y: np.ndarray, z: np.ndarray, force: float, nu: float,
                         width: float, height: float, terms: int = 100) -> np.ndarray:
    """Steady Poiseuille flow in a rectangular duct 0 < y < a = ``width``,
    0 < z < b = ``height``, no-slip on its four walls, driven by a body force F along x
    (White, Viscous Fluid Flow, 3rd ed., eq. 3-48):

    u = F/(2 nu) y (a - y) - sum_m 4 F a^2 / (nu pi^3 m^3) sin(m pi y / a)
        cosh(m pi (z - b/2) / a) / cosh(m pi b / (2a)),

    m odd; ``terms`` odd indices (the sum converges as m^-3)."""
    y, z = np.asarray(y, dtype=np.float64), np.asarray(z, dtype=np.float64)
    a, b = width, height
    u = 0.5 * force / nu * y * (a - y)
    for m in 2.0 * np.arange(terms) + 1.0:
        # cosh ratio as exponentials: no overflow where m pi b / a is large
        q = m * np.pi / a
        ratio = ((np.exp(q * (z - b)) + np.exp(-q * z)) / (1.0 + np.exp(-q * b)))
        u -= 4.0 * force * a * a / (nu * np.pi ** 3 * m ** 3) * np.sin(q * y) * ratio
    return u


def duct_start_up_deficit(y: np.ndarray, z: np.ndarray, t: float, force: float, nu: float,
                          width: float, height: float, terms: int = 100) -> np.ndarray:
    """What the duct flow started from rest at t = 0 still lacks of the steady flow
    (``duct_steady_velocity``) at time t, by the same eigenfunctions:

    sum_m sum_n 16 F / (nu pi^4 m n l_mn) sin(m pi y / a) sin(n pi z / b) exp(-nu pi^2 l_mn t),
    l_mn = m^2/a^2 + n^2/b^2,

    m, n odd; ``terms`` odd indices of each (the terms decay as exp(-l_mn t), so a few
    suffice once nu t / a^2 > 0.01; none are left at t = inf)."""
    y, z = np.asarray(y, dtype=np.float64), np.asarray(z, dtype=np.float64)
    a, b = width, height
    k = 2.0 * np.arange(terms) + 1.0
    rate = nu * np.pi ** 2 * ((k[:, None] / a) ** 2 + (k[None, :] / b) ** 2)
    weight = 16.0 * force / (nu * np.pi ** 4 * k[:, None] * k[None, :]
                             * (rate / (nu * np.pi ** 2))) * np.exp(-rate * t)
    keep_m = np.flatnonzero(np.abs(weight).max(axis=1) > 1e-14 * force / nu * a * a)
    keep_n = np.flatnonzero(np.abs(weight).max(axis=0) > 1e-14 * force / nu * a * a)
    if not (len(keep_m) and len(keep_n)):
        return np.zeros(np.broadcast(y, z).shape)
    sin_y = np.sin(np.pi / a * y[:, None] * k[keep_m][None, :])
    sin_z = np.sin(np.pi / b * z[:, None] * k[keep_n][None, :])
    return np.einsum("pm,mn,pn->p", sin_y, weight[np.ix_(keep_m, keep_n)], sin_z)


def duct_velocity(y: np.ndarray, z: np.ndarray, t: float, force: float, nu: float,
                  width: float, height: float, terms: int = 100) -> np.ndarray:
    """Start-up Poiseuille flow in a rectangular duct at time t: the steady flow
    (``duct_steady_velocity``, White eq. 3-48) less the start-up deficit
    (``duct_start_up_deficit``)."""
    return (duct_steady_velocity(y, z, force, nu, width, height, terms)
            - duct_start_up_deficit(y, z, t, force, nu, width, height, terms))


def poiseuille_errors(comm, x: np.ndarray, v: np.ndarray, t: float, force: float, nu: float,
                      lower: np.ndarray, length: np.ndarray, duct: bool = False) -> dict[str, float]:
    """Relative L2 errors of u against the start-up series at time t and against the
    steady flow, and the transverse velocity relative to the steady peak (collective).
    Plates normal to y (``poiseuille_velocity``) or, with ``duct``, a duct with walls
    normal to y and z (``duct_velocity``); ``lower``/``length`` the box's, per axis."""
    y = x[:, 1] - lower[1]
    if duct:
        z = x[:, 2] - lower[2]
        steady = duct_steady_velocity(y, z, force, nu, length[1], length[2])
        exact = steady - duct_start_up_deficit(y, z, t, force, nu, length[1], length[2])
        centre = duct_steady_velocity(np.array([0.5 * length[1]]), np.array([0.5 * length[2]]),
                                      force, nu, length[1], length[2])
        peak = float(centre[0])
    else:
        exact = poiseuille_velocity(y, t, force, nu, length[1])
        steady = 0.5 * force / nu * y * (length[1] - y)
        peak = 0.125 * force * length[1] ** 2 / nu
    sums = global_sum(comm, np.array([np.sum((v[:, 0] - exact) ** 2), np.sum(exact ** 2),
                                      np.sum((v[:, 0] - steady) ** 2), np.sum(steady ** 2)]))
    max_v = global_max(comm, float(np.max(np.abs(v[:, 1:]), initial=0.0)))
    return {
        "poiseuille_l2_error": float(np.sqrt(sums[0] / sums[1])) if sums[1] > 0 else float("nan"),
        "poiseuille_steady_l2_error": float(np.sqrt(sums[2] / sums[3])),
        "poiseuille_max_transverse_velocity": max_v / peak,
    }


def two_layer_poiseuille_velocity(y: np.ndarray, force: float, width: float, interface: float,
                                  mu: tuple[float, float], rho: tuple[float, float]) -> np.ndarray:
    """Steady flow of two layers between no-slip plates at y = 0 and y = width, the
    lower layer (y < interface = a) of viscosity mu[0] and density rho[0], driven by a
    body force F per unit mass along the plates:

    mu_k u_k'' = -rho_k F,  u_1(0) = u_2(L) = 0,  u_1(a) = u_2(a),  mu_1 u_1'(a) = mu_2 u_2'(a),
    u_1 = -rho_1 F y^2 / (2 mu_1) + A_1 y,  u_2 = -rho_2 F (y - L)^2 / (2 mu_2) + A_2 (y - L).
    """
    (mu1, mu2), (rho1, rho2), a, L, F = mu, rho, interface, width, force
    # continuity and the stress balance at y = a, linear in (A_1, A_2)
    matrix = np.array([[a, -(a - L)], [mu1, -mu2]])
    rhs = np.array([rho1 * F * a ** 2 / (2 * mu1) - rho2 * F * (a - L) ** 2 / (2 * mu2),
                    rho1 * F * a - rho2 * F * (a - L)])
    A1, A2 = np.linalg.solve(matrix, rhs)
    y = np.asarray(y, dtype=np.float64)
    lower = -rho1 * F * y ** 2 / (2 * mu1) + A1 * y
    upper = -rho2 * F * (y - L) ** 2 / (2 * mu2) + A2 * (y - L)
    return np.where(y < a, lower, upper)


def profile_errors(comm, x: np.ndarray, v: np.ndarray, exact: np.ndarray, prefix: str) -> dict[str, float]:
    """Relative L2 error of u = v[:, 0] against ``exact`` (per particle) and the largest
    transverse speed over the largest exact speed (collective)."""
    error2, exact2 = global_sum(comm, [np.sum((v[:, 0] - exact) ** 2), np.sum(exact ** 2)])
    peak = global_max(comm, float(np.max(np.abs(exact), initial=0.0)))
    transverse = global_max(comm, float(np.max(np.abs(v[:, 1:]), initial=0.0)))
    return {f"{prefix}_l2_error": float(np.sqrt(error2 / exact2)) if exact2 > 0 else float("nan"),
            f"{prefix}_max_transverse_velocity": transverse / peak if peak > 0 else float("nan")}


def shepard_interpolate(comm, points: np.ndarray, x: np.ndarray, values: np.ndarray,
                        volume: np.ndarray, h: float) -> np.ndarray:
    """SPH Shepard interpolation f(p) = sum_j V_j f_j W(p - x_j) / sum_j V_j W(p - x_j)
    over the owned particles of every rank (collective; brute force over points,
    meant for a few hundred probe points).  NaN where no particle is within 3h."""
    from . import kernel
    points = np.asarray(points, dtype=np.float64)
    dim = points.shape[1]
    values = np.asarray(values, dtype=np.float64).reshape(len(x), -1)
    k = values.shape[1]
    local = np.zeros((len(points), k + 1))
    for n, p in enumerate(points):
        r = np.sqrt(np.sum((x - p) ** 2, axis=1))
        w = volume * kernel.value(r, h, dim)
        local[n, :k] = w @ values
        local[n, k] = w.sum()
    total = global_sum(comm, local.ravel()).reshape(local.shape)
    with np.errstate(invalid="ignore", divide="ignore"):
        return total[:, :k] / total[:, k:]


def read_columns(path: str) -> dict[str, np.ndarray]:
    """A CSV file with '#' comment lines and one header row, as named float columns (an
    empty field is NaN).  OSError if it cannot be read; ValueError naming the line if it
    is not such a table."""
    with open(path) as stream:
        lines = [(number, ln.strip()) for number, ln in enumerate(stream, 1)
                 if ln.strip() and not ln.lstrip().startswith("#")]
    if not lines:
        raise ValueError("no header row")
    names = [c.strip() for c in lines[0][1].split(",")]
    rows = []
    for number, line in lines[1:]:
        fields = line.split(",")
        if len(fields) != len(names):
            raise ValueError(f"line {number} has {len(fields)} fields, the header {len(names)}")
        try:
            rows.append([float(c) if c.strip() else np.nan for c in fields])
        except ValueError:
            raise ValueError(f"line {number} holds a field that is not a number: "
                             f"{line[:60]!r}") from None
    data = np.array(rows, dtype=np.float64).reshape(len(rows), len(names))
    return {name: data[:, i] for i, name in enumerate(names)}


def cavity_errors(comm, x: np.ndarray, v: np.ndarray, volume: np.ndarray, h: float,
                  reference: dict[str, np.ndarray], lower: np.ndarray,
                  length: np.ndarray) -> dict[str, float]:
    """Max deviations from Ghia et al. (1982) on the centrelines of a square cavity
    (collective): u on the vertical centreline x = 1/2 at the tabulated y, v on the
    horizontal one at the tabulated x, Shepard-interpolated over the particles given
    (the caller adds the wall ghosts); the wall points (y or x = 0, 1) are left out."""
    y_ref, u_ref = reference["y"], reference["u"]
    xs_ref, v_ref = reference["x"], reference["v"]
    keep_u = np.isfinite(y_ref) & (y_ref > 0) & (y_ref < 1)
    keep_v = np.isfinite(xs_ref) & (xs_ref > 0) & (xs_ref < 1)
    y_ref, u_ref = y_ref[keep_u], u_ref[keep_u]
    xs_ref, v_ref = xs_ref[keep_v], v_ref[keep_v]
    vertical = lower + length * np.stack([np.full(len(y_ref), 0.5), y_ref], axis=1)
    horizontal = lower + length * np.stack([xs_ref, np.full(len(xs_ref), 0.5)], axis=1)
    both = shepard_interpolate(comm, np.concatenate((vertical, horizontal)), x, v, volume, h)
    u_sim = both[:len(y_ref), 0]
    v_sim = both[len(y_ref):, 1]
    return {
        "cavity_max_u_deviation": float(np.max(np.abs(u_sim - u_ref))),
        "cavity_max_v_deviation": float(np.max(np.abs(v_sim - v_ref))),
        "cavity_centreline_u": [float(a) for a in u_sim],
        "cavity_centreline_v": [float(a) for a in v_sim],
    }


def pressure_errors(comm, p: np.ndarray, exact: np.ndarray, volume: np.ndarray) -> dict[str, float]:
    """Relative L2 and Linf errors of the pressure against ``exact``, each with its
    volume-weighted mean removed (the PPE fixes p only up to a constant with a null
    space).  Collective: sums over the owned particles of every rank."""
    total_volume, p_sum, exact_sum = global_sum(comm, [np.sum(volume), np.sum(volume * p),
                                                       np.sum(volume * exact)])
    ref = exact - exact_sum / total_volume
    dp = (p - p_sum / total_volume) - ref
    error2, ref2 = global_sum(comm, [np.sum(volume * dp * dp), np.sum(volume * ref * ref)])
    peak_error = global_max(comm, np.max(np.abs(dp), initial=0.0))
    peak_ref = global_max(comm, np.max(np.abs(ref), initial=0.0))
    nan = float("nan")
    return {"pressure_l2_relative": float(np.sqrt(error2 / ref2)) if ref2 > 0 else nan,
            "pressure_linf_relative": peak_error / peak_ref if peak_ref > 0 else nan}


# -- the oscillating drop (surface tension) -------------------------------------------

def drop_mode_moment(x: np.ndarray, volume: np.ndarray) -> float:
    """The n = 2 mode's second moment sum V (x^2 - y^2) / sum V of a drop centred at the
    origin (``x``, ``volume``: the drop's particles, 2D): positive while the drop is
    longer along x, zero when it is round, negative when it is longer along y."""
    return float(np.sum(volume * (x[:, 0] ** 2 - x[:, 1] ** 2)) / np.sum(volume))


def zero_crossings(times: np.ndarray, values: np.ndarray) -> np.ndarray:
    """The times where ``values`` changes sign, linearly interpolated between samples."""
    times, values = np.asarray(times, dtype=np.float64), np.asarray(values, dtype=np.float64)
    k = np.nonzero(np.diff(np.sign(values)))[0]
    return times[k] - values[k] * (times[k + 1] - times[k]) / (values[k + 1] - values[k])


def lamb_period(mode: int, sigma: float, rho_inside: float, rho_outside: float,
                radius: float) -> float:
    """The inviscid period of a 2D drop's mode n, 2 pi / omega with omega^2 =
    n (n^2 - 1) sigma / ((rho_in + rho_out) R^3) (Lamb 1932, Hydrodynamics, section 275)."""
    omega2 = mode * (mode * mode - 1) * sigma / ((rho_inside + rho_outside) * radius ** 3)
    return float(2.0 * np.pi / np.sqrt(omega2))
