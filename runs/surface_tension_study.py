"""Surface tension (not in the paper): runs the static drop, the oscillating drop and the
rising bubble of Hysing et al. (2009), test cases 1 and 2, at two resolutions, and test
case 1 in 3D (Adelsberger et al. 2014; --only bubble3d, best with --ranks 2), and prints
the README's tables; the rising bubbles' figures go to docs/figures/.

    .venv/bin/python runs/surface_tension_study.py [--ranks N] [--out DIR] [--only NAME ...] [--fine]
    # about 55 min on 1 rank: the rising bubble at dx = 1/80 is 8,450 steps of 12,800
    # particles, test case 2 about 8 min (--fine: the oscillating drop at dx = 1/80 too,
    # 5,000 steps of 25,600, the rising bubble at dx = 1/80 with eq. (7) alone, and test
    # case 2 at 1/80 without the density-invariance term)

Each run is ``mpirun -n N python -m mpisph CASE -o DIR/<label> --set ...``; the figures
come from its summary.json (the rising bubble's benchmark quantities) or its snapshots
(the drops' pressure jump and oscillation).
"""
import argparse
import glob
import json
import math
import os
import shutil
import subprocess
import sys

import numpy as np

from mpisph import metrics
from mpisph.io import read_snapshot
from mpisph.parallel import mpirun_environment, mpisph_command

HERE = os.path.dirname(os.path.abspath(__file__))
REPO = os.path.dirname(HERE)
FIGURES = os.path.join(REPO, "docs", "figures")


def run_dir(out: str, case: str, label: str) -> str:
    """The OUTDIR of a study's run of ``case`` labelled ``label``."""
    return os.path.join(out, case.replace(".toml", ""), label.replace(" ", "_").replace("/", "-"))


def run(case: str, label: str, overrides: list[str], ranks: int, out: str,
        plot: bool = False) -> tuple[str, dict] | str:
    """(OUTDIR, summary) of a run, or the one line of its failure."""
    outdir = run_dir(out, case, label)
    args = mpisph_command(ranks, os.path.join(HERE, case), outdir, overrides)
    done = subprocess.run(args, capture_output=True, text=True, cwd=REPO, env=mpirun_environment())
    if done.returncode != 0:
        lines = done.stderr.strip().splitlines() or ["failed"]
        errors = [line for line in lines if line.startswith("mpisph: error")]
        return (errors or lines)[-1][:110]
    if plot:
        subprocess.run([sys.executable, "-m", "mpisph.plot", outdir], cwd=REPO, capture_output=True)
    return outdir, json.load(open(os.path.join(outdir, "summary.json")))


def snapshots(outdir: str) -> list[dict]:
    return [read_snapshot(p) for p in sorted(glob.glob(os.path.join(outdir, "snapshots", "step_*.h5")))]


def max_speed(outdir: str) -> float:
    from mpisph.metrics import read_columns
    return float(np.nanmax(read_columns(os.path.join(outdir, "diagnostics.csv"))["max_speed"]))


def static_drop(ranks: int, out: str) -> None:
    """The pressure jump (mean p inside R - 3h less outside R + 3h) at t = 0.5 against
    sigma / R, and the largest speed over the run."""
    print("| static drop | particles | steps | p_in - p_out | error vs sigma / R = 98 | largest speed over the run |")
    print("| --- | --- | --- | --- | --- | --- |", flush=True)
    for label, spacing in (("dx = 1/40", 0.025), ("dx = 1/80", 0.0125)):
        result = run("static_drop.toml", label, [f"particles.spacing={spacing}"], ranks, out)
        if isinstance(result, str):
            print(f"| {label} | failed: {result} | | | | |", flush=True)
            continue
        outdir, summary = result
        last = snapshots(outdir)[-1]
        r = np.linalg.norm(last["x"] - 0.5, axis=1)
        h = spacing
        jump = last["p"][r < 0.25 - 3 * h].mean() - last["p"][r > 0.25 + 3 * h].mean()
        print(f"| {label} | {summary['particles']:,} | {summary['steps']:,} | {jump:.3f} | "
              f"{abs(jump / 98.0 - 1):.2%} | {max_speed(outdir):.2g} |", flush=True)
    print()


def oscillation_period(outdir: str) -> tuple[float, float, int]:
    """(period, first quarter period, half periods measured) from the zero crossings of
    the drop's second moment sum V (x^2 - y^2) about the centre (snapshots)."""
    t, moment = [], []
    for snap in snapshots(outdir):
        drop = snap["phase"] == 0   # the drop's centre is the box's, the origin
        t.append(snap["attrs"]["time"])
        moment.append(metrics.drop_mode_moment(snap["x"][drop],
                                               snap["mass"][drop] / snap["rho"][drop]))
    crossings = metrics.zero_crossings(t, moment)
    halves = np.diff(crossings)
    period = 2.0 * float(np.mean(halves)) if len(halves) else math.nan
    return period, float(crossings[0]) if len(crossings) else math.nan, len(halves)


def oscillating_drop(ranks: int, out: str, fine: bool = False) -> None:
    """The n = 2 mode's period against Lamb's 2 pi / sqrt(n (n^2 - 1) sigma / ((rho_in +
    rho_out) R^3)) = 0.4534 (inviscid; the viscous shift of the frequency is 1e-4 here)."""
    theory = metrics.lamb_period(2, 1.0, 1.0, 1.0, 0.25)
    print(f"| oscillating drop, r = R (1 + 0.1 cos 2 theta), box 8R | particles | steps | first quarter period (Lamb: {theory / 4:.4f}) | period (Lamb: {theory:.4f}) | error | half periods averaged |")
    print("| --- | --- | --- | --- | --- | --- | --- |", flush=True)
    resolutions = [("dx = 1/40", 0.025, 5, 1.0)]
    if fine:   # 25,600 particles, 5,000 steps: about 30 min more
        resolutions.append(("dx = 1/80", 0.0125, 10, 0.7))
    for label, spacing, every, end in resolutions:
        result = run("oscillating_drop.toml", label,
                     [f"particles.spacing={spacing}", f"output.every={every}",
                      f"time.end={end}"], ranks, out)
        if isinstance(result, str):
            print(f"| {label} | failed: {result} | | | | | |", flush=True)
            continue
        outdir, summary = result
        period, quarter, halves = oscillation_period(outdir)
        print(f"| {label} | {summary['particles']:,} | {summary['steps']:,} | {quarter:.4f} | "
              f"{period:.4f} | {abs(period / theory - 1):.1%} | {halves} |", flush=True)
    print()


def rising_bubble(ranks: int, out: str, fine: bool = False) -> None:
    """Hysing et al.'s benchmark quantities against runs/data/hysing2009_case1.csv, with
    the case's whole viscous stress and (at dx = 1/40; --fine: 1/80 too) with eq. (7)
    alone, viscosity.stress = "laplacian"."""
    print("| rising bubble (Hysing test case 1) | particles | steps | circularity min (t) | rise velocity max (t) | centroid at t = 3 | circularity at t = 0 |")
    print("| --- | --- | --- | --- | --- | --- | --- |")
    print("| Hysing et al. 2009, TP2D, h = 1/640 | | | 0.9013 (1.9041) | 0.2417 (0.9213) | 1.0813 | 1 |", flush=True)
    runs = [("dx = 1/40, eq. (7) alone", 0.025, "laplacian"), ("dx = 1/40", 0.025, "full"),
            ("dx = 1/80", 0.0125, "full")]
    if fine:   # 8,448 steps of 12,800 particles: about 25 min more
        runs.append(("dx = 1/80, eq. (7) alone", 0.0125, "laplacian"))
    for label, spacing, stress in runs:
        result = run("rising_bubble.toml", label,
                     [f"particles.spacing={spacing}", f"viscosity.stress={stress}"], ranks, out,
                     plot=True)
        if isinstance(result, str):
            print(f"| {label} | failed: {result} | | | | | |", flush=True)
            continue
        outdir, summary = result
        m = summary["metrics"]
        print(f"| {label} | {summary['particles']:,} | {summary['steps']:,} | "
              f"{m['circularity_min']:.4f} ({m['time_circularity_min']:.3f}) | "
              f"{m['rise_velocity_max']:.4f} ({m['time_rise_velocity_max']:.3f}) | "
              f"{m['centroid_t3']:.4f} | {m['circularity_initial']:.4f} |", flush=True)
        if spacing == 0.0125 and stress == "full":
            shutil.copy(os.path.join(outdir, "figures", "rising_bubble.png"),
                        os.path.join(FIGURES, "rising_bubble.png"))
    print()


def rising_bubble_case2(ranks: int, out: str, fine: bool = False) -> None:
    """Hysing et al.'s test case 2 (density 1000 / 1, viscosity 10 / 0.1) against
    runs/data/hysing2009_case2.csv: the implicit viscous step of the coupled whole
    stress and the PPE's density-invariance term, at dx = 1/40 and 1/80, and at 1/40
    (--fine: 1/80 too) without that term; the greatest speed of a particle over the run too.
    A run that broke down gets its figures from its diagnostics.csv up to t = 2.4, when
    the skirts break off (``rising_bubble.SECOND_MAXIMUM_BEFORE``), its least circularity
    there too."""
    from mpisph.rising_bubble import SECOND_MAXIMUM_BEFORE, benchmark_figures, second_maximum
    print("| rising bubble (Hysing test case 2) | particles | steps | rise velocity max (t) | second max (t) | circularity min (t) | centroid at t = 3 | area error at t = 3 | fastest particle |")
    print("| --- | --- | --- | --- | --- | --- | --- | --- | --- |")
    print("| Hysing et al. 2009, TP2D | | | 0.2502 (0.7317) | 0.2393 (2.0600) | 0.5144 (3.0) | 1.1376 | 0 | |", flush=True)
    without = ["solver.density_invariance=0"]
    runs = [("dx = 1/40, without density invariance", 0.025, without),
            ("dx = 1/40", 0.025, []), ("dx = 1/80", 0.0125, [])]
    if fine:
        runs.append(("dx = 1/80, without density invariance", 0.0125, without))
    for label, spacing, overrides in runs:
        result = run("rising_bubble_case2.toml", label,
                     [f"particles.spacing={spacing}", *overrides], ranks, out, plot=True)
        outdir = run_dir(out, "rising_bubble_case2.toml", label)
        columns = metrics.read_columns(os.path.join(outdir, "diagnostics.csv"))
        t, velocity = columns["time"], columns["rise_velocity"]
        if isinstance(result, str):   # its figures from the flow before the skirts break off
            early = t < SECOND_MAXIMUM_BEFORE
            reached = t[-1]
            t, velocity = t[early], velocity[early]
            m = benchmark_figures(np.column_stack((t, columns["centroid"][early], velocity,
                                                   columns["circularity"][early])))
            first = read_snapshot(os.path.join(outdir, "snapshots", "step_0000000.h5"))
            particles = f"{len(first['x']):,}"
            steps = f"broke down at t = {reached:.3f} ({result.split(': ', 2)[-1][:60]})"
        else:
            outdir, summary = result
            m = summary["metrics"]
            particles, steps = f"{summary['particles']:,}", f"{summary['steps']:,}"
        second, when = second_maximum(t, velocity, 2.06)   # the dip before TP2D's second peak
        at_end = ("| | |" if isinstance(result, str)   # t = 3 not reached
                  else f"| {m['centroid_t3']:.4f} | {m['area_error']:.1%} |")
        print(f"| {label} | {particles} | {steps} | "
              f"{m['rise_velocity_max']:.4f} ({m['time_rise_velocity_max']:.3f}) | "
              f"{second:.4f} ({when:.3f}) | "
              f"{m['circularity_min']:.4f} ({m['time_circularity_min']:.3f}) "
              f"{at_end} {max_speed(outdir):.2f} |", flush=True)
        if spacing == 0.0125 and not overrides and not isinstance(result, str):
            shutil.copy(os.path.join(outdir, "figures", "rising_bubble.png"),
                        os.path.join(FIGURES, "rising_bubble_case2.png"))
    print()


def rising_bubble_3d(ranks: int, out: str, fine: bool = False) -> None:
    """Test case 1 in 3D (Adelsberger et al. 2014) against runs/data/adelsberger2014_case1.csv
    (groups DROPS and NaSt3D) at dx = 1/20 and 1/25 (--fine: 1/30 too): the rise velocity's
    first maximum (the greatest before t = 1.5) and when, the rise velocity at t = 1.5
    (after the peak it sinks slowly: DROPS 0.3455, NaSt3D 0.3476, their series), the
    greatest after it, the centroid at t = 3, the fastest particle."""
    print("| rising bubble in 3D (test case 1) | particles | steps | rise velocity max (t) | at t = 1.5 | greatest after t = 1.5 (t) | centroid at t = 3 | fastest particle |")
    print("| --- | --- | --- | --- | --- | --- | --- | --- |")
    print("| Adelsberger et al. 2014, DROPS | | | 0.3570 (0.888) | 0.3455 | 0.3476 (2.863) | 1.4710 | |")
    print("| Adelsberger et al. 2014, NaSt3D | | | 0.3587 (0.885) | 0.3476 | 0.3504 (2.765) | 1.4681 | |", flush=True)
    runs = [("dx = 1/20", 0.05), ("dx = 1/25", 0.04)]
    if fine:   # 54,000 particles, 1,188 steps: 20-25 min on 2 ranks (23 min on the AMD kind)
        runs.append(("dx = 1/30", 1.0 / 30.0))
    for label, spacing in runs:
        result = run("rising_bubble_3d.toml", label, [f"particles.spacing={spacing}"], ranks, out,
                     plot=True)
        if isinstance(result, str):
            print(f"| {label} | failed: {result} | | | | | | |", flush=True)
            continue
        print(rising_bubble_3d_row(label, *result), flush=True)
        if spacing == runs[-1][1]:   # the finest run's figure
            shutil.copy(os.path.join(result[0], "figures", "rising_bubble.png"),
                        os.path.join(FIGURES, "rising_bubble_3d.png"))
    print()


def rising_bubble_3d_row(label: str, outdir: str, summary: dict) -> str:
    """The table row of one 3D run (``rising_bubble_3d``) from its summary and diagnostics."""
    m = summary["metrics"]
    t, v = np.array(m["history_time"]), np.array(m["history_rise_velocity"])
    early = t < 1.5
    first, late = int(np.argmax(np.where(early, v, -np.inf))), int(np.argmax(np.where(early, -np.inf, v)))
    return (f"| {label} | {summary['particles']:,} | {summary['steps']:,} | "
            f"{v[first]:.4f} ({t[first]:.3f}) | {np.interp(1.5, t, v):.4f} | "
            f"{v[late]:.4f} ({t[late]:.3f}) | {m['centroid_t3']:.4f} | {max_speed(outdir):.2f} |")


STUDIES = {"static": static_drop, "oscillating": oscillating_drop, "bubble": rising_bubble,
           "bubble2": rising_bubble_case2, "bubble3d": rising_bubble_3d}
"""--only's names; every study runs by default."""


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--ranks", type=int, default=1)
    parser.add_argument("--out", default=os.path.join(REPO, "out", "surface_tension_study"))
    parser.add_argument("--only", nargs="+", choices=sorted(STUDIES), default=list(STUDIES))
    parser.add_argument("--fine", action="store_true",
                        help="the oscillating drop at dx = 1/80 too (about 30 min more), and "
                             "the rising bubble at 1/80 with eq. (7) alone (about 25 min more), "
                             "test case 2 at 1/80 without the density-invariance term (5 min)")
    a = parser.parse_args()
    for name in a.only:
        if name == "static":
            static_drop(a.ranks, a.out)
        else:
            STUDIES[name](a.ranks, a.out, a.fine)


if __name__ == "__main__":
    main()
