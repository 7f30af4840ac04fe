"""Dynamic two-phase validation (issue #7): runs every case in full and prints the
README's tables; the figures go to docs/figures/.

    .venv/bin/python runs/two_phase_study.py [--ranks N] [--out DIR]    # about 6 min on 1 rank

Each run is ``mpirun -n N python -m mpisph CASE -o DIR/<label> --set ...``; its
summary.json holds the figures and ``python -m mpisph.plot`` draws it.
"""
import argparse
import json
import os
import shutil
import subprocess
import sys

from mpisph.parallel import mpirun_environment, mpisph_command

HERE = os.path.dirname(os.path.abspath(__file__))
REPO = os.path.dirname(HERE)
FIGURES = os.path.join(REPO, "docs", "figures")


def ratio(r):
    return [f"phases.heavy.density={r}", f"parameters.rho_heavy={r}"]


HYDROSTATIC = [
    ("ratio 2", ratio(2)),
    ("ratio 10", ratio(10)),
    ("ratio 100", ratio(100)),
    ("ratio 10, (6)/rho_i in (13)", ratio(10) + ["consistency.pressure_gradient=\"own_density\""]),
    ("ratio 10, no shifting", ratio(10) + ["shifting.enabled=false"]),
]
TWO_LAYER = [
    ("mu_A/mu_B = 4, rho_A = rho_B = 1", []),
    ("mu_A/mu_B = 4, rho_A = 2, rho_B = 1", ["phases.A.density=2"]),
]
LINEAR = [
    ("dx = 1/50", []),
    ("dx = 1/100", ["particles.spacing=0.01", "parameters.dx=0.01"]),
]


def run(case: str, label: str, overrides: list[str], ranks: int, out: str) -> dict | str:
    outdir = os.path.join(out, case.replace(".toml", ""), label.replace(" ", "_").replace("/", "-"))
    args = mpisph_command(ranks, os.path.join(HERE, case), outdir, overrides)
    done = subprocess.run(args, capture_output=True, text=True, cwd=REPO,
                          env=mpirun_environment())
    if done.returncode != 0:
        lines = done.stderr.strip().splitlines() or ["failed"]
        errors = [line for line in lines if line.startswith("mpisph: error")]
        return (errors or lines)[-1][:110]
    subprocess.run([sys.executable, "-m", "mpisph.plot", outdir], cwd=REPO, capture_output=True)
    summary = json.load(open(os.path.join(outdir, "summary.json")))
    summary["outdir"] = outdir
    return summary


def table(case: str, header: list[str], variants, cells, figure=None, ranks=1, out=".") -> None:
    """Print a markdown table: one run of ``case`` per variant, its row ``cells(summary)``
    after the label (or the failure's message).  ``figure`` = (label, png, name): copy
    that variant's figures/png to docs/figures/name."""
    print("| " + " | ".join(header) + " |")
    print("|" + " --- |" * len(header), flush=True)
    for label, overrides in variants:
        s = run(case, label, overrides, ranks, out)
        if isinstance(s, str):
            print(f"| {label} | failed: {s} |" + " |" * (len(header) - 2), flush=True)
            continue
        print(f"| {label} | " + " | ".join(cells(s, s["metrics"])) + " |", flush=True)
        if figure is not None and figure[0] == label:
            shutil.copy(os.path.join(s["outdir"], "figures", figure[1]), os.path.join(FIGURES, figure[2]))
    print()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--ranks", type=int, default=1)
    parser.add_argument("--out", default=os.path.join(REPO, "out", "two_phase_study"))
    a = parser.parse_args()
    os.makedirs(FIGURES, exist_ok=True)
    where = {"ranks": a.ranks, "out": a.out}

    table("two_phase_hydrostatic.toml",
          ["two_phase_hydrostatic.toml, t = 2", "pressure L2", "pressure Linf", "max speed / sqrt(gH)", "steps"],
          HYDROSTATIC, lambda s, m: [f"{100 * m['pressure_l2_relative']:.2f}%",
                                     f"{100 * m['pressure_linf_relative']:.2f}%",
                                     f"{m['max_speed_over_run_relative']:.2e}", f"{s['steps']}"],
          figure=("ratio 10", "pressure.png", "hydrostatic_pressure.png"), **where)
    table("two_layer_poiseuille.toml",
          ["two_layer_poiseuille.toml, from rest to steady", "profile L2 error", "t (steady)", "steps"],
          TWO_LAYER, lambda s, m: [f"{100 * m['two_layer_poiseuille_l2_error']:.2f}%", f"{s['time']:.2f}",
                                   f"{s['steps']}"],
          figure=(TWO_LAYER[1][0], "profile.png", "two_layer_profile.png"), **where)

    s = run("rayleigh_taylor.toml", "full", [], a.ranks, a.out)
    print("| rayleigh_taylor.toml (50 x 100) | t = 1 | t = 2 | t = 3 | t = 4 | t = 5 |")
    print("| --- | --- | --- | --- | --- | --- |")
    if isinstance(s, str):
        print(f"| failed: {s} | | | | | |")
    else:
        m = s["metrics"]
        print("| bubble tip y | " + " | ".join(f"{m[f'bubble_tip_t{t}']:.3f}" for t in range(1, 6)) + " |")
        print("| spike tip y | " + " | ".join(f"{m[f'spike_tip_t{t}']:.3f}" for t in range(1, 6)) + " |")
        print(f"\narea error at t = 5: light {100 * m['area_error_light']:.2f}%, heavy "
              f"{100 * m['area_error_heavy']:.2f}%; V_n - 1: {m['max_volume_deviation']:.1e}; "
              f"{m['phase_changes_total']} phase changes; {s['steps']} steps, "
              f"{s['wall_seconds']:.0f} s on {s['ranks']} rank(s)")
        shutil.copy(os.path.join(s["outdir"], "figures", "rayleigh_taylor.png"),
                    os.path.join(FIGURES, "rayleigh_taylor.png"))
    print()

    table("rayleigh_taylor_linear.toml", ["rayleigh_taylor_linear.toml", "growth rate n", "linear theory", "error"],
          LINEAR, lambda s, m: [f"{m['growth_rate_measured']:.3f}", f"{m['growth_rate_linear_theory']:.3f}",
                                f"{100 * m['growth_rate_relative_error']:.1f}%"], **where)


if __name__ == "__main__":
    main()
