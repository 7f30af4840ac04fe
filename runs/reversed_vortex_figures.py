"""Figures of the reversed-vortex interface test (paper Figs. 3-5) from four runs.

    python runs/reversed_vortex_figures.py [--dx 0.01] [--ranks 2] [--out out/reversed_vortex_figures]

runs ``runs/reversed_vortex.toml`` in four variants (each with ``mpirun -n RANKS``):

    none      no correction: no shifting, no level-set correction, no redistribution
    xu        Xu shifting only (phases never change)
    xu_ls     Xu shifting + level-set correction (19)-(23)
    xu_ls_mr  Xu shifting + level-set correction + mass redistribution (25)

and writes into OUT:

    fig3_phases.png     particles coloured by phase at steps 0, 200, 400, 600, 800 (one row
                        per variant; the paper's Fig. 3)
    fig4_closeups.png   the final interface close up, with the exact circle (Figs. 2, 4)
    fig5_volume.png     V_n(t) of phase A with and without redistribution (Fig. 5), beside
                        the geometric area of phase A (colour function > 1/2) of every variant
    metrics.md          the summary.json metrics of each variant as a markdown table

``--skip-runs`` redraws from existing run directories.  Needs matplotlib.
"""
from __future__ import annotations

import argparse
import csv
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

CASE = os.path.join(HERE, "reversed_vortex.toml")
VARIANTS = {
    "none": ("no correction", ["shifting.enabled=false", "interface.correction=false",
                               "interface.redistribute_mass=false"]),
    "xu": ("Xu shifting", ["interface.correction=false", "interface.redistribute_mass=false"]),
    "xu_ls": ("Xu + level-set correction", ["interface.redistribute_mass=false"]),
    "xu_ls_mr": ("Xu + level set + mass redistribution", []),
}
PHASE_COLOURS = ("#d62728", "#1f77b4")     # phase A red (as in the paper), B blue
CENTRE, RADIUS = (0.5, 0.5), 0.4


def run_variant(name: str, outdir: str, dx: float, ranks: int) -> float:
    overrides = list(VARIANTS[name][1])
    if dx is not None:
        overrides.append(f"particles.spacing={dx}")
    command = mpisph_command(ranks, CASE, outdir, overrides)
    print("+", " ".join(command), flush=True)
    started = time.perf_counter()
    subprocess.run(command, check=True, cwd=REPO, env=mpirun_environment())
    return time.perf_counter() - started


def read_diagnostics(outdir: str) -> dict[str, np.ndarray]:
    with open(os.path.join(outdir, "diagnostics.csv"), newline="") as stream:
        rows = list(csv.DictReader(stream))
    columns = {}
    for key in rows[0]:
        columns[key] = np.array([float(r[key]) if r[key] != "" else np.nan for r in rows])
    return columns


def read_snapshots(outdir: str) -> dict[int, dict]:
    from mpisph.io import read_snapshot
    snapshots = {}
    for path in sorted(glob.glob(os.path.join(outdir, "snapshots", "step_*.h5"))):
        data = read_snapshot(path)
        snapshots[int(data["attrs"]["step"])] = data
    return snapshots


def wrapped(x: np.ndarray) -> np.ndarray:
    return np.mod(x, 1.0)


def draw_phases(ax, snapshot: dict, size: float, window=None) -> None:
    x = wrapped(snapshot["x"])
    phase = snapshot["phase"]
    for p in (1, 0):
        sel = phase == p
        ax.scatter(x[sel, 0], x[sel, 1], s=size, c=PHASE_COLOURS[p], linewidths=0)
    ax.set_aspect("equal")
    ax.set_xticks([])
    ax.set_yticks([])
    if window is None:
        ax.set_xlim(0, 1)
        ax.set_ylim(0, 1)
    else:
        ax.set_xlim(*window[0])
        ax.set_ylim(*window[1])


def exact_circle(ax) -> None:
    theta = np.linspace(0, 2 * np.pi, 721)
    ax.plot(CENTRE[0] + RADIUS * np.cos(theta), CENTRE[1] + RADIUS * np.sin(theta), "k-", lw=0.8)


def figures(out: str, dx: float) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    runs = {name: os.path.join(out, name) for name in VARIANTS}
    snaps = {name: read_snapshots(d) for name, d in runs.items()}
    diags = {name: read_diagnostics(d) for name, d in runs.items()}
    summaries = {}
    for name, d in runs.items():
        with open(os.path.join(d, "summary.json")) as stream:
            summaries[name] = json.load(stream)
    n_particles = summaries["none"]["particles"]
    size = 0.6 * 10000 / n_particles

    # Fig. 3: phases at steps 0, 200, ..., 800
    steps = sorted(snaps["none"])
    fig, axes = plt.subplots(len(VARIANTS), len(steps), figsize=(2.2 * len(steps), 2.3 * len(VARIANTS)))
    for r, name in enumerate(VARIANTS):
        for c, step in enumerate(steps):
            ax = axes[r, c]
            draw_phases(ax, snaps[name][step], size)
            if r == 0:
                ax.set_title(f"step {step}" + (" (reversal)" if step == 400 else ""), fontsize=9)
            if c == 0:
                ax.set_ylabel(VARIANTS[name][0], fontsize=8)
    fig.suptitle(f"Reversed vortex, dx = {dx:g}: phase A red, phase B blue", fontsize=10)
    fig.tight_layout()
    fig.savefig(os.path.join(out, "fig3_phases.png"), dpi=130)
    plt.close(fig)

    # Fig. 2/4: the final interface, close up, with the exact circle
    window = ((0.05, 0.35), (0.35, 0.65))
    fig, axes = plt.subplots(1, len(VARIANTS), figsize=(3.2 * len(VARIANTS), 3.4))
    last = steps[-1]
    for ax, name in zip(axes, VARIANTS):
        draw_phases(ax, snaps[name][last], 18 * size, window)
        exact_circle(ax)
        mis = summaries[name]["metrics"].get("misclassified_fraction", float("nan"))
        ax.set_title(f"{VARIANTS[name][0]}\nmisclassified {100 * mis:.2f}%", fontsize=8)
    fig.suptitle(f"Final interface (step {last}) near (0.1, 0.5); black: exact circle", fontsize=9)
    fig.tight_layout(rect=(0, 0, 1, 0.9))
    fig.savefig(os.path.join(out, "fig4_closeups.png"), dpi=130)
    plt.close(fig)

    # Fig. 5: V_n(t) with and without redistribution, and the geometric area history
    fig, (left, right) = plt.subplots(1, 2, figsize=(10, 3.8))
    for name, style in (("xu_ls", "k-"), ("xu_ls_mr", "b-")):
        d = diags[name]
        left.plot(d["time"], d["volume_A"] / d["volume_A"][0], style, label=VARIANTS[name][0])
    left.set_xlabel("t")
    left.set_ylabel("V_n = V(t) / V(0), phase A (eq. 24)")
    left.set_title("Volume history (Fig. 5)", fontsize=9)
    left.legend(fontsize=8)
    for name, style in zip(VARIANTS, ("g-", "m-", "k-", "b--")):
        d = diags[name]
        keep = np.isfinite(d["area_A"])
        right.plot(d["time"][keep], d["area_A"][keep] / d["area_A"][keep][0], style,
                   label=VARIANTS[name][0])
    right.set_xlabel("t")
    right.set_ylabel("A(t) / A(0), phase A")
    right.set_title("Geometric area: colour function > 1/2 on a grid dx/4", fontsize=9)
    right.legend(fontsize=7, loc="upper right", framealpha=0.6)
    fig.tight_layout()
    fig.savefig(os.path.join(out, "fig5_volume.png"), dpi=130)
    plt.close(fig)

    # the metrics table
    lines = [
        f"Reversed vortex (runs/reversed_vortex.toml): dx = {dx:g}, {n_particles} particles, "
        f"T = {summaries['none']['time']:g}, {summaries['none']['steps']} steps, "
        f"reversal at step {summaries['none']['case_settings']['flow']['reverse_at']}, "
        f"{summaries['none']['ranks']} rank(s).",
        "",
        "misclassified: fraction of particles whose phase differs from the initial disc at their "
        "final position. area error: |A_end - A_0| / A_0 of phase A's geometric area (colour "
        "function > 1/2 on a grid 4x finer than dx), A_0 the same measure at step 0; vs level "
        "set: against the area of {phi_0 < 0} on that grid (pi 0.4^2 to grid accuracy). "
        "max |V_n - 1|: eq. (24), V = sum m / rho of phase A, over the run.",
        "",
        "| variant | misclassified | area error (vs A_0) | area error (vs level set) | "
        "max \\|V_n - 1\\| | V_n(T) | phase changes | wall (s) |",
        "| --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for name in VARIANTS:
        m = summaries[name]["metrics"]
        lines.append(
            f"| {VARIANTS[name][0]} | {100 * m['misclassified_fraction']:.3f}% | "
            f"{100 * m['area_error']:.3f}% | {100 * m['area_error_level_set']:.3f}% | "
            f"{m['max_volume_deviation']:.2e} | {m['volume_final_A']:.5f} | "
            f"{m['phase_changes_total']} | {summaries[name]['wall_seconds']:.0f} |")
    with open(os.path.join(out, "metrics.md"), "w") as stream:
        stream.write("\n".join(lines) + "\n")
    print("\n".join(lines))


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--dx", type=float, default=0.01, help="particle spacing (default 0.01)")
    parser.add_argument("--ranks", type=int, default=2, help="MPI ranks per run (default 2)")
    parser.add_argument("--out", default=os.path.join(REPO, "out", "reversed_vortex_figures"))
    parser.add_argument("--skip-runs", action="store_true", help="only redraw existing runs")
    args = parser.parse_args(argv)
    os.makedirs(args.out, exist_ok=True)
    if not args.skip_runs:
        for name in VARIANTS:
            wall = run_variant(name, os.path.join(args.out, name), args.dx, args.ranks)
            print(f"{name}: {wall:.0f} s", flush=True)
    figures(args.out, args.dx)
    return 0


if __name__ == "__main__":
    sys.exit(main())
