"""Interleaved A/B runs of the benchmark: the same size under several option sets, in turn.

    .venv/bin/python runs/bench_ab.py [--rounds K] [--sizes N ...] [--steps S] [--dim D]
                                      [--ranks R] -- 'OPTIONS A' 'OPTIONS B' ...

Each round runs ``python -m mpisph.bench`` once per option set (an empty string: the
defaults), one after another, so that a slow minute of a shared machine falls on every
configuration alike (this project's virtual machines change speed by up to 1.7x within a
minute: README, Performance), in the given order in odd rounds and reversed in even ones:
in session 30 the second run of a pair ran slower whichever code it was (0.36-0.38 against
0.43-0.52 s a step with the order one way), so a fixed order favours the first set.  The
table keeps each configuration's fastest round, wall seconds a step and the phases in CPU
milliseconds a step.  ``OMP_NUM_THREADS=1`` is set.
"""
from __future__ import annotations

import argparse
import os
import shlex
import subprocess
import sys
import tempfile

from mpisph.bench import PHASE_COLUMNS, read_results
from mpisph.parallel import mpirun_environment

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
PHASES = ("amg_setup", "ksp_solve", "matrix_assembly", "shifting", "operators",
          "neighbour_search")


def bench_once(size: str, steps: int, dim: int, ranks: int, options: str) -> dict:
    """One benchmark run's JSON record (its first size)."""
    with tempfile.TemporaryDirectory(prefix="mpisph-ab-") as tmp:
        out = os.path.join(tmp, "bench.json")
        command = [sys.executable, "-m", "mpisph.bench", "--dim", str(dim), "--sizes", size,
                   "--steps", str(steps), "--json", out] + shlex.split(options)
        if ranks > 1:
            command = ["mpirun", "-n", str(ranks)] + command
        env = dict(mpirun_environment(), OMP_NUM_THREADS="1")
        done = subprocess.run(command, cwd=REPO, env=env, capture_output=True, text=True)
        if done.returncode != 0:
            raise SystemExit(f"bench_ab: {options or 'defaults'}: "
                             f"{(done.stderr.strip().splitlines() or ['failed'])[-1]}")
        return read_results(out)[0]


def line(label: str, r: dict) -> str:
    phases = r["phase_cpu_seconds_per_step"]
    cells = " ".join(f"{PHASE_COLUMNS[name]} {phases[name] * 1e3:7.1f}" for name in PHASES)
    return (f"{label:60s} s/step {r['seconds_per_step']:.4f}  {cells}  "
            f"its {r['ksp_iterations_per_step']:.2f}")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="bench_ab", description=__doc__.splitlines()[0])
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--sizes", nargs="+", default=["1e5"])
    parser.add_argument("--steps", type=int, default=5)
    parser.add_argument("--dim", type=int, default=2)
    parser.add_argument("--ranks", type=int, default=1)
    parser.add_argument("options", nargs="+", help="option sets, each one argument ('' = defaults)")
    a = parser.parse_args(argv)
    for size in a.sizes:
        fastest: dict[str, dict] = {}
        for k in range(a.rounds):
            # reversed every other round: the second of two runs in a row ran slower
            for options in (a.options if k % 2 == 0 else a.options[::-1]):
                r = bench_once(size, a.steps, a.dim, a.ranks, options)
                label = options or "defaults"
                print(f"round {k + 1} " + line(label, r), flush=True)
                if label not in fastest or r["seconds_per_step"] < fastest[label]["seconds_per_step"]:
                    fastest[label] = r
        print(f"N = {size}, {a.ranks} rank(s), the fastest of {a.rounds} rounds:")
        for label, r in fastest.items():
            print("  " + line(label, r))
    return 0


if __name__ == "__main__":
    sys.exit(main())
