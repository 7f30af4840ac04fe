"""Where the 2-rank step's extra time goes: the same per-rank work three ways.

    python runs/two_rank_overhead.py [--particles N] [--steps S] [--repeat K] [--out DIR]

Runs the benchmark's 2D Taylor-Green (``python -m mpisph.bench``) in turn, K rounds:
(a) one rank with N/2 particles alone, (b) two such one-rank runs at once (the two
cores busy, no communication: what the hardware alone costs), (c) ``mpirun -n 2``
with N particles (N/2 a rank).  Prints, per phase, the fastest round's ms a step of
each, and (c) against (a): the parallel overhead at equal work per rank.  If (b)
matches (a), the cores do not slow each other down (shared memory bandwidth or
caches) and the difference of (c) is the parallel code's: communication, waits at
collectives and the parallel algorithms (hypre's set-up and V-cycle on split rows).
As root, export OMPI_ALLOW_RUN_AS_ROOT=1 OMPI_ALLOW_RUN_AS_ROOT_CONFIRM=1 first.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
PHASES = ["neighbour_search", "halo_exchange", "operators", "matrix_assembly", "amg_setup",
          "ksp_solve", "shifting", "other"]


def bench(n: float, steps: int, json_path: Path, ranks: int = 1) -> list[str]:
    command = [sys.executable, "-m", "mpisph.bench", "--sizes", str(n), "--steps", str(steps),
               "--json", str(json_path)]
    return (["mpirun", "-n", str(ranks)] + command) if ranks > 1 else command


def result(path: Path) -> dict:
    data = json.loads(path.read_text())
    return data["results"][0]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--particles", type=float, default=2.5e5)
    parser.add_argument("--steps", type=int, default=5)
    parser.add_argument("--repeat", type=int, default=2)
    parser.add_argument("--out", default="out/two_rank_overhead")
    args = parser.parse_args()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    env = dict(os.environ, OMP_NUM_THREADS="1")
    half = args.particles / 2
    runs: dict[str, list[dict]] = {"alone": [], "two at once": [], "2 ranks": []}
    for k in range(args.repeat):
        alone = out / f"alone_{k}.json"
        subprocess.run(bench(half, args.steps, alone), cwd=ROOT, env=env, check=True,
                       stdout=subprocess.DEVNULL)
        pair = [out / f"pair{s}_{k}.json" for s in (0, 1)]
        procs = [subprocess.Popen(bench(half, args.steps, p), cwd=ROOT, env=env,
                                  stdout=subprocess.DEVNULL) for p in pair]
        if any(p.wait() for p in procs):
            sys.exit("two_rank_overhead: a concurrent run failed")
        two = out / f"np2_{k}.json"
        subprocess.run(bench(args.particles, args.steps, two, ranks=2), cwd=ROOT, env=env,
                       check=True, stdout=subprocess.DEVNULL)
        runs["alone"].append(result(alone))
        # the slower of the two concurrent runs: the pair finishes with it
        runs["two at once"].append(max((result(p) for p in pair),
                                       key=lambda r: r["seconds_per_step"]))
        runs["2 ranks"].append(result(two))
    best = {name: min(rs, key=lambda r: r["seconds_per_step"]) for name, rs in runs.items()}
    print(f"2D Taylor-Green, {args.particles:.3g} particles on 2 ranks against {half:.3g} on one; "
          f"fastest of {args.repeat} rounds, ms a step (wall; a phase: the slowest rank's)")
    print(f"{'phase':18s} {'alone':>9s} {'two at once':>12s} {'2 ranks':>9s} {'2 ranks - alone':>16s}")
    for phase in PHASES + ["step"]:
        row = [1e3 * (r["seconds_per_step"] if phase == "step" else r["phase_seconds_per_step"][phase])
               for r in best.values()]
        print(f"{phase:18s} {row[0]:9.1f} {row[1]:12.1f} {row[2]:9.1f} {row[2] - row[0]:+16.1f}")
    print("KSP iterations a step: " + ", ".join(f"{n} {r['ksp_iterations_per_step']:.1f}"
                                                for n, r in best.items()))
    t_half, t_two = best["alone"]["seconds_per_step"], best["2 ranks"]["seconds_per_step"]
    print(f"equal-work efficiency T(N/2, 1 rank) / T(N, 2 ranks) = {t_half / t_two:.2f}")


if __name__ == "__main__":
    main()
