"""The options beyond the paper (issue #5) on the wall cases and the Rayleigh-Taylor run:
prints the README's table.

    .venv/bin/python runs/options_study.py [--ranks N] [--out DIR]    # about 10 min on 1 rank

Taylor-Green has its own table (runs/taylor_green_study.py --table long).
"""
import argparse
import json
import os
import subprocess

from mpisph.parallel import mpirun_environment, mpisph_command

HERE = os.path.dirname(os.path.abspath(__file__))
REPO = os.path.dirname(HERE)
GRADIENT = "consistency.gradient_correction=true"
FICKIAN = 'shifting.kind="fickian"'

POISEUILLE = ("poiseuille.toml", "poiseuille_steady_l2_error", "steady profile L2 error")
CAVITY = ("lid_driven_cavity.toml", None, "max |u - u_Ghia|, max |v - v_Ghia|")
RT = ("rayleigh_taylor.toml", None, "tips at t = 3 (bubble, spike); area error")
VARIANTS = [
    (POISEUILLE, "shipped (Xu, Laplacian correction)", []),
    (POISEUILLE, "paper's operators (no Laplacian correction)", ["consistency.laplacian_correction=false"]),
    (POISEUILLE, "Laplacian + gradient correction", [GRADIENT]),
    (POISEUILLE, "Fickian shifting", [FICKIAN]),
    (CAVITY, "shipped (Xu)", []),
    (CAVITY, "gradient correction", [GRADIENT]),
    (CAVITY, "Fickian shifting", [FICKIAN]),
    (RT, "shipped (Xu)", ["time.end=3"]),
    (RT, "gradient correction", ["time.end=3", GRADIENT]),
    (RT, "Fickian shifting", ["time.end=3", FICKIAN]),
]


def figure(case, metrics) -> str:
    if case is POISEUILLE:
        return f"{100 * metrics['poiseuille_steady_l2_error']:.2f}%"
    if case is CAVITY:
        return f"{metrics['cavity_max_u_deviation']:.3f}, {metrics['cavity_max_v_deviation']:.3f}"
    return (f"{metrics['bubble_tip_t3']:.3f}, {metrics['spike_tip_t3']:.3f}; "
            f"{100 * metrics['area_error_light']:.2f}%")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--ranks", type=int, default=1)
    parser.add_argument("--out", default=os.path.join(REPO, "out", "options_study"))
    a = parser.parse_args()
    print("| case | variant | figure | min distance / dx | steps |")
    print("| --- | --- | --- | --- | --- |")
    for case, label, overrides in VARIANTS:
        outdir = os.path.join(a.out, case[0].replace(".toml", ""), label.split(" (")[0].replace(" ", "_"))
        args = mpisph_command(a.ranks, os.path.join(HERE, case[0]), outdir,
                              ["output.every=0", *overrides])
        done = subprocess.run(args, capture_output=True, text=True, cwd=REPO, env=mpirun_environment())
        name = f"`{case[0]}`: {case[2]}"
        if done.returncode != 0:
            errors = [line for line in done.stderr.splitlines() if line.startswith("mpisph: error")]
            print(f"| {name} | {label} | failed: {(errors or ['?'])[-1][len('mpisph: error: '):][:120]} | | |",
                  flush=True)
            continue
        summary = json.load(open(os.path.join(outdir, "summary.json")))
        m = summary["metrics"]
        print(f"| {name} | {label} | {figure(case, m)} | {m.get('min_distance_over_dx', float('nan')):.3f} | "
              f"{summary['steps']} |", flush=True)


if __name__ == "__main__":
    main()
