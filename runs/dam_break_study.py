"""Dam break against Martin & Moyce (1952): runs runs/dam_break.toml at a/25 and a/50
(the implicit viscous step it ships with), at a/25 with the paper's explicit one, and
with no-slip walls (the paper's Taylor correction at a/25; shifting.bounded_correction at
a/25 and a/50), and prints the README's table; the figure of the a/50 run goes to
docs/figures/dam_break.png.

    .venv/bin/python runs/dam_break_study.py [--ranks N] [--out DIR]   # about 40 min on 1 rank

Each run is ``mpirun -n N python -m mpisph runs/dam_break.toml -o DIR/dam_break/<label>
--set ...`` (``two_phase_study.run``);
its summary.json holds the front at Martin & Moyce's times (analytic.kind = "dam_break")
and ``python -m mpisph.plot`` draws it.
"""
import argparse
import os
import shutil

import numpy as np

from mpisph.case import load_case
from mpisph.dam_break import scaled
from mpisph.metrics import read_columns
from two_phase_study import run   # runs/ is this script's directory

HERE = os.path.dirname(os.path.abspath(__file__))
REPO = os.path.dirname(HERE)
FIGURES = os.path.join(REPO, "docs", "figures")
REFERENCE = os.path.join(HERE, "data", "martin_moyce1952_n2.csv")
_CASE = load_case(os.path.join(HERE, "dam_break.toml"))
GRAVITY = float(np.linalg.norm(_CASE.forces.acceleration))
LOWER = float(_CASE.domain.lower[0])   # the back wall

NO_SLIP = ['walls.lower=["noslip", "noslip"]', 'walls.upper=["noslip", "noslip"]']
VARIANTS = [
    ("a/25", []),
    ("a/50", ["particles.spacing=0.02"]),
    ("a/25, explicit viscous step (the paper's)", ['viscosity.scheme="explicit"']),
    # no-slip walls: with the paper's Taylor correction (17) the toe of the surge runs away
    # along the floor and the run fails (t = 2.31, printed); bounded, it runs (README)
    ("a/25, no-slip walls", NO_SLIP),
    ("a/25, no-slip walls, bounded correction", NO_SLIP + ["shifting.bounded_correction=true"]),
    ("a/50, no-slip walls, bounded correction",
     NO_SLIP + ["shifting.bounded_correction=true", "particles.spacing=0.02"]),
]
FIGURE_OF = "a/50"


def lag(summary: dict, t_ref: float, z_ref: float) -> float:
    """T_ref minus the T at which the run's front reached Z_ref (> 0: the run is ahead)."""
    m = summary["metrics"]
    T, Z = scaled(m["history_time"], m["history_front"], m["column_width"], GRAVITY, LOWER)
    reached = np.maximum.accumulate(Z)             # the front's furthest advance so far
    if z_ref > reached[-1]:
        return float("nan")
    return float(t_ref - np.interp(z_ref, reached, T))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--ranks", type=int, default=1)
    parser.add_argument("--out", default=os.path.join(REPO, "out", "dam_break_study"))
    a = parser.parse_args()
    os.makedirs(FIGURES, exist_ok=True)
    ref = read_columns(REFERENCE)
    runs = [(label, run("dam_break.toml", label, overrides, a.ranks, a.out))
            for label, overrides in VARIANTS]
    done = [(label, s) for label, s in runs if not isinstance(s, str)]
    for label, s in runs:
        if isinstance(s, str):
            print(f"{label}: failed: {s}")
    header = ["T", "Z (Martin & Moyce)"] + [f"Z, {label}" for label, _ in done]
    print("| " + " | ".join(header) + " |")
    print("|" + " --- |" * len(header))
    for t_ref, z_ref in zip(ref["T"], ref["Z"]):
        cells = []
        for label, s in done:
            key = f"{t_ref:g}".replace(".", "_")
            z = s["metrics"].get(f"front_Z_T{key}")
            if z is None:
                break
            cells.append(f"{z:.3f} ({100 * (z - z_ref) / z_ref:+.0f}%, ahead by T {lag(s, t_ref, z_ref):.2f})")
        if len(cells) == len(done):
            print(f"| {t_ref:g} | {z_ref:g} | " + " | ".join(cells) + " |")
    print()
    for label, s in done:
        m = s["metrics"]
        print(f"{label}: {s['particles']} particles, {s['steps']} steps, {s['wall_seconds']:.0f} s "
              f"on {s['ranks']} rank(s); volumes kept to {m['max_volume_deviation']:.1e}; "
              f"largest front error {100 * m['front_error_max']:.0f}%")
        if label == FIGURE_OF:
            shutil.copy(os.path.join(s["outdir"], "figures", "dam_break.png"),
                        os.path.join(FIGURES, "dam_break.png"))


if __name__ == "__main__":
    main()
