"""mpisph against PySPH on PySPH's own Taylor-Green example (issue #8's reference), in
the steady state, one core each, runs in turn.

    OMP_NUM_THREADS=1 .venv/bin/python runs/pysph_comparison.py --pysph VENV/bin/pysph \\
        [--sizes 1e4 1e5] [--rounds 2] [--warmup 40] [--steps 180]

PySPH is not a dependency of mpisph: install it in a venv of its own
(``python3 -m venv VENV && VENV/bin/pip install pysph scipy``) and pass its ``pysph``.

Both codes run the unit square (Re = 100, h = dx, the quintic spline) at the same dx:
N = 10^4 is PySPH's ``--nx 100``, 10^5 ``--nx 316``, 10^6 ``--nx 1000``.  PySPH's loop is
timed by PySPH itself ("Run took": its set-up and Cython compilation left out), over
``PYSPH_STEPS`` steps.  mpisph's step is timed in its steady state: the benchmark's
``measure`` (``python -m mpisph.bench``'s, each step timed) on ``runs/taylor_green.toml``'s
own unit box at PySPH's dx, ``--warmup`` steps and then ``--steps`` measured ones (a
whole number of the AMG set-up cycles, 18 steps, as the benchmark's), their mean: the
first steps from the lattice (fewer CG iterations, the first AMG set-ups) are left out.
Not the median: a set-up, a pair search and a reordering come every few steps, and the
median step would leave them out.  mpisph's explicit step takes PySPH's ISPH time step,
min(0.125 dx, 0.125 h^2 / nu) as in both ISPH codes (the viscous limit from 10^5 on; nu,
h and the factor read from runs/taylor_green.toml, ``explicit_dt``); the
opt-in implicit viscous step (not in the paper) takes dt = 0.125 dx.  Prints a markdown
table: seconds a step, particle-steps a second, simulated time a second, and that against
each PySPH scheme's, each over the rounds (min-max).
"""
import argparse
import os
import re
import subprocess
import sys
import tempfile

HERE = os.path.dirname(os.path.abspath(__file__))
REPO = os.path.dirname(HERE)
NX = {10_000: 100, 100_000: 316, 1_000_000: 1000}
PYSPH_STEPS = {  # steps of PySPH's run per size and scheme: about a minute or less each
    (10_000, "isph"): 200, (10_000, "wcsph"): 500,
    (100_000, "isph"): 20, (100_000, "wcsph"): 50,
    (1_000_000, "isph"): 3, (1_000_000, "wcsph"): 20,
}
CASE = os.path.join(HERE, "taylor_green.toml")


def explicit_dt(dx: float) -> float:
    """mpisph's explicit step at spacing ``dx``: PySPH's CFL step 0.125 h / U (U = 1, h =
    dx in both) or the viscous limit time.viscous_factor h^2 / nu of ``CASE`` (METHOD.md
    §4, ``Simulation.dt_limits``), the smaller: PySPH's ISPH takes the same (``main``
    says so where the two differ)."""
    from mpisph.case import load_case
    case = load_case(CASE)
    fluid = case.phases[0]
    h = case.particles.h_over_dx * dx
    return min(0.125 * dx, case.time.viscous_factor * h * h * fluid.density / fluid.viscosity)


def pysph_run(pysph: str, scheme: str, nx: int, steps: int, workdir: str) -> tuple[float, float]:
    """(seconds a step, dt) of PySPH's taylor_green with ``scheme``."""
    done = subprocess.run([pysph, "run", "taylor_green", "--scheme", scheme, "--nx", str(nx),
                           "--max-steps", str(steps), "--disable-output"],
                          capture_output=True, text=True, cwd=workdir,
                          env=dict(os.environ, OMP_NUM_THREADS="1"))
    text = done.stdout + done.stderr
    took = re.search(r"Run took: ([0-9.eE+-]+) secs", text)
    dt = re.search(r"dt = ([0-9.eE+-]+)", text)
    if done.returncode != 0 or not took or not dt:
        sys.exit(f"pysph_comparison: PySPH {scheme} at nx = {nx} failed: "
                 f"{(text.strip().splitlines() or ['no output'])[-1]}")
    return float(took.group(1)) / steps, float(dt.group(1))


def mpisph_step(n: int, dt: float, warmup: int, steps: int, implicit: bool) -> float:
    """Seconds a step of mpisph past ``warmup`` steps (``mpisph.bench.measure``
    on runs/taylor_green.toml's own unit box filled with ``n`` particles, in a process
    of its own, with huge pages as ``python -m mpisph`` has them)."""
    args = [sys.executable, os.path.abspath(__file__), "--mpisph-side", str(n), repr(dt),
            str(warmup), str(steps), str(int(implicit))]
    done = subprocess.run(args, capture_output=True, text=True, cwd=REPO,
                          env=dict(os.environ, OMP_NUM_THREADS="1"))
    if done.returncode != 0:
        sys.exit("pysph_comparison: mpisph failed: "
                 f"{(done.stderr.strip().splitlines() or ['no output'])[-1]}")
    return float(done.stdout.strip().splitlines()[-1])


def mpisph_side(n: int, dt: float, warmup: int, steps: int, implicit: bool) -> None:
    """The child of ``mpisph_step``: prints the measured steps' mean seconds a step."""
    from mpisph._deps import exec_with_huge_pages
    exec_with_huge_pages()
    from pathlib import Path

    from mpisph import bench
    from mpisph._deps import init_petsc, mpi
    PETSc = init_petsc([])
    overrides = [f"time.dt={dt!r}"] + (["viscosity.scheme=implicit"] if implicit else [])
    result = bench.measure(mpi().COMM_WORLD, PETSc, Path(CASE), n, steps,
                           tile=False, overrides=tuple(overrides), warmup=warmup)
    print(float(result["seconds_per_step"]))


def span(values, fmt):
    low, high = min(values), max(values)
    return fmt.format(low) if fmt.format(low) == fmt.format(high) else \
        f"{fmt.format(low)}–{fmt.format(high)}"


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if argv[:1] == ["--mpisph-side"]:
        n, dt, warmup, steps, implicit = argv[1:]
        mpisph_side(int(n), float(dt), int(warmup), int(steps), implicit == "1")
        return 0
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--pysph", required=True, help="the pysph command of PySPH's venv")
    parser.add_argument("--sizes", nargs="+", type=lambda s: int(float(s)),
                        default=[10_000, 100_000])
    parser.add_argument("--rounds", type=int, default=2)
    parser.add_argument("--warmup", type=int, default=40)
    parser.add_argument("--steps", type=int, default=180)   # ten set-up cycles
    args = parser.parse_args(argv)
    for n in args.sizes:
        if n not in NX:
            parser.error(f"--sizes: one of {sorted(NX)}, got {n}")
    rows = []
    with tempfile.TemporaryDirectory(prefix="pysph_comparison_") as workdir:   # PySPH's
        for n in args.sizes:
            nx = NX[n]
            dx = 1.0 / nx
            explicit = explicit_dt(dx)
            results = {}   # code -> list of (seconds a step, dt)
            for r in range(args.rounds):
                for scheme in ("isph", "wcsph"):
                    results.setdefault(f"PySPH `{scheme}`", []).append(
                        pysph_run(args.pysph, scheme, nx, PYSPH_STEPS[(n, scheme)], workdir))
                isph_dt = results["PySPH `isph`"][-1][1]
                if abs(isph_dt - explicit) > 1e-3 * explicit:
                    print(f"# N = {n}: PySPH's ISPH dt {isph_dt:.4g} is not mpisph's explicit "
                          f"{explicit:.4g} (a case or PySPH changed its viscosity)", flush=True)
                for implicit in (False, True):
                    dt = 0.125 * dx if implicit else explicit
                    label = ("mpisph, implicit viscosity" if implicit
                             else "mpisph, explicit (the paper's)")
                    results.setdefault(label, []).append(
                        (mpisph_step(n, dt, args.warmup, args.steps, implicit), dt))
                print(f"# N = {n}, round {r + 1}: " + ", ".join(
                    f"{k} {v[-1][0]:.4g} s a step (dt {v[-1][1]:.4g})" for k, v in results.items()),
                    flush=True)
            rate = {k: [dt / s for s, dt in v] for k, v in results.items()}
            for code, runs in results.items():
                rows.append((n, code, runs[0][1] / dx,
                             span([s for s, _ in runs], "{:.4g}"),
                             span([nx * nx / s for s, _ in runs], "{:.3g}"),
                             span(rate[code], "{:.3g}"),
                             span([a / b for a in rate[code] for b in rate["PySPH `isph`"]], "{:.2f}"),
                             span([a / b for a in rate[code] for b in rate["PySPH `wcsph`"]], "{:.2f}")))
    print("| N | code, scheme | dt / dx | s a step | particle-steps/s | simulated time per second "
          "| against PySPH `isph` | against PySPH `wcsph` |")
    print("| --- | --- | --- | --- | --- | --- | --- | --- |")
    for n, code, dt_dx, step, ps, sim, a_isph, a_wcsph in rows:
        print(f"| {NX[n] ** 2:,} | {code} | {dt_dx:.4g} | {step} | {ps} | {sim} | {a_isph} | {a_wcsph} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
