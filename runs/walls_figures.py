"""Wall validation figures (issue #5): Poiseuille start-up and the Re = 100 lid-driven cavity.

    .venv/bin/python runs/walls_figures.py [--ranks 2] [--out out/walls_figures] [--skip-runs]
                                           [--cases poiseuille cavity]

runs (each with ``mpirun -n RANKS .venv/bin/python -m mpisph``)

    poiseuille   runs/poiseuille.toml to t = 0.7 (steady), a snapshot every 144 steps (dt 0.02)
    cavity       runs/lid_driven_cavity.toml (dx = 1/50) to its steady state
    cavity_re1000  runs/lid_driven_cavity_re1000.toml (dx = 1/50, Re = 1000; not by default)

and writes into OUT:

    poiseuille_profiles.png  u(y) at t = 0.02, 0.06, 0.1, 0.2, 0.4, 0.7 against the series
                             solution of Morris, Fox & Zhu (1997)
    cavity_centrelines.png   (cavity_re1000_centrelines.png) u on x = 1/2 and v on y = 1/2 (Shepard-interpolated, as in the
                             summary metrics) against Ghia, Ghia & Shin (1982)
    metrics.md               the Poiseuille L2 error at every snapshot, the cavity deviations
                             and the run times

``--skip-runs`` redraws from existing run directories; ``--cases`` runs and draws only
those (default both).  Needs matplotlib (Debian's, in the venv).
"""
from __future__ import annotations

import argparse
import glob
import json
import os
import subprocess
import sys
import time

import numpy as np

from mpisph.parallel import mpirun_environment, mpisph_command

HERE = os.path.dirname(os.path.abspath(__file__))
REPO = os.path.dirname(HERE)
sys.path.insert(0, REPO)

PYTHON = sys.executable   # the venv's python that runs this script
RUNS = {
    "poiseuille": (os.path.join(HERE, "poiseuille.toml"), ["output.every=144"]),
    "cavity": (os.path.join(HERE, "lid_driven_cavity.toml"), ["output.every=1000"]),
    "cavity_re1000": (os.path.join(HERE, "lid_driven_cavity_re1000.toml"), ["output.every=4000"]),
}
DEFAULT_CASES = ["poiseuille", "cavity"]
PROFILE_TIMES = (0.02, 0.06, 0.1, 0.2, 0.4, 0.7)


def run(name: str, outdir: str, ranks: int) -> float:
    case, overrides = RUNS[name]
    started = time.perf_counter()
    subprocess.run(mpisph_command(ranks, case, outdir, overrides, PYTHON), check=True,
                   env=mpirun_environment(), cwd=REPO)
    return time.perf_counter() - started


def snapshots(outdir: str) -> list[dict]:
    from mpisph.io import read_snapshot
    return [read_snapshot(p) for p in sorted(glob.glob(os.path.join(outdir, "snapshots", "*.h5")))]


def poiseuille(outdir: str, figure: str) -> list[str]:
    import matplotlib
    matplotlib.use("Agg")
    from matplotlib import pyplot as plt
    from mpisph.metrics import poiseuille_velocity
    rows = ["| t | relative L2 error of u(y) vs series |", "| --- | --- |"]
    fig, ax = plt.subplots(figsize=(6, 4.5))
    yy = np.linspace(0, 1, 201)
    for snap in snapshots(outdir)[1:]:
        t = snap["attrs"]["time"]
        y, u = snap["x"][:, 1], snap["v"][:, 0]
        exact = poiseuille_velocity(y, t, 8.0, 1.0, 1.0)
        error = np.sqrt(np.sum((u - exact) ** 2) / np.sum(exact ** 2))
        rows.append(f"| {t:.2f} | {100 * error:.2f}% |")
        if any(abs(t - s) < 1e-9 for s in PROFILE_TIMES):
            line, = ax.plot(yy, poiseuille_velocity(yy, t, 8.0, 1.0, 1.0), lw=1)
            ax.plot(y, u, ".", ms=3, color=line.get_color(), label=f"t = {t:.2f}")
    ax.set_xlabel("y")
    ax.set_ylabel("u")
    ax.set_title("Poiseuille start-up, 30 particles across: SPH (dots), series (lines)")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(figure, dpi=120)
    return rows


def cavity(outdir: str, figure: str) -> list[str]:
    import matplotlib
    matplotlib.use("Agg")
    from matplotlib import pyplot as plt
    from mpisph.metrics import read_columns
    with open(os.path.join(outdir, "summary.json")) as stream:
        summary = json.load(stream)
    m = summary["metrics"]
    reference = summary["case_settings"]["analytic"]["reference"]
    ghia = read_columns(os.path.join(HERE, reference))
    fluid = summary["case_settings"]["phases"]["fluid"]
    re = round(fluid["density"] / fluid["viscosity"])   # U = L = 1
    fig, (left, right) = plt.subplots(1, 2, figsize=(10, 4.5))
    keep = (ghia["y"] > 0) & (ghia["y"] < 1)
    left.plot(ghia["u"], ghia["y"], "ko", mfc="none", label="Ghia et al. 1982")
    left.plot(m["cavity_centreline_u"], ghia["y"][keep], "r.-", label="mpisph")
    left.set_xlabel("u(0.5, y)")
    left.set_ylabel("y")
    keep = (ghia["x"] > 0) & (ghia["x"] < 1)
    right.plot(ghia["x"], ghia["v"], "ko", mfc="none", label="Ghia et al. 1982")
    right.plot(ghia["x"][keep], m["cavity_centreline_v"], "r.-", label="mpisph")
    right.set_xlabel("x")
    right.set_ylabel("v(x, 0.5)")
    for ax in (left, right):
        ax.legend(fontsize=8)
    dx = summary["case_settings"]["particles"]["spacing"]
    fig.suptitle(f"Lid-driven cavity Re = {re}, dx = 1/{round(1 / dx)}, t = {summary['time']:.2f}")
    fig.tight_layout()
    fig.savefig(figure, dpi=120)
    return [f"cavity Re = {re}: t = {summary['time']:.3f} ({summary['steps']} steps, steady = {m['steady']}), "
            f"max |u - u_Ghia| = {m['cavity_max_u_deviation']:.4f}, "
            f"max |v - v_Ghia| = {m['cavity_max_v_deviation']:.4f}, "
            f"{summary['wall_seconds']:.0f} s on {summary['ranks']} rank(s)"]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--ranks", type=int, default=2)
    parser.add_argument("--out", default=os.path.join(REPO, "out", "walls_figures"))
    parser.add_argument("--skip-runs", action="store_true")
    parser.add_argument("--cases", nargs="+", choices=tuple(RUNS), default=DEFAULT_CASES)
    args = parser.parse_args()
    os.makedirs(args.out, exist_ok=True)
    dirs = {name: os.path.join(args.out, name) for name in RUNS}
    times = {}
    if not args.skip_runs:
        for name in args.cases:
            times[name] = run(name, dirs[name], args.ranks)
    lines = []
    if "poiseuille" in args.cases:
        lines += poiseuille(dirs["poiseuille"], os.path.join(args.out, "poiseuille_profiles.png"))
    for name in ("cavity", "cavity_re1000"):
        if name in args.cases:
            lines += ["", *cavity(dirs[name], os.path.join(args.out, f"{name}_centrelines.png"))]
    lines += [f"{name}: {seconds:.0f} s wall" for name, seconds in times.items()]
    with open(os.path.join(args.out, "metrics.md"), "w") as stream:
        stream.write("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
