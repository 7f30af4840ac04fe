"""The plotting command draws a run's figures."""
import os
import subprocess

import pytest

from conftest import PYTHON, REPO

pytestmark = pytest.mark.serial


def run_and_plot(out, case_file, *settings):
    """Run ``runs/case_file`` into ``out`` with ``--set`` settings, then plot it; the
    plot command's output."""
    case = os.path.join(REPO, "runs", case_file)
    args = [a for item in settings for a in ("--set", item)]
    run = subprocess.run([PYTHON, "-m", "mpisph", case, "-o", str(out), *args],
                         capture_output=True, text=True, timeout=120, cwd=REPO)
    assert run.returncode == 0, run.stderr
    plot = subprocess.run([PYTHON, "-m", "mpisph.plot", str(out)], capture_output=True, text=True,
                          timeout=120, cwd=REPO)
    assert plot.returncode == 0, plot.stderr
    return plot.stdout


def test_plot_command_draws_a_run(tmp_path):
    out = tmp_path / "run"
    run_and_plot(out, "taylor_green.toml", "time.end=0.0075", "output.every=1",
                 "particles.spacing=0.05")
    for name in ("particles.png", "history.png"):
        path = out / "figures" / name
        assert path.exists() and path.stat().st_size > 10_000
    bad = subprocess.run([PYTHON, "-m", "mpisph.plot", str(tmp_path)], capture_output=True, text=True,
                         timeout=60, cwd=REPO)
    assert bad.returncode == 2 and "not an mpisph output directory" in bad.stderr


def test_plot_draws_the_dam_break_against_its_reference(tmp_path):
    out = tmp_path / "dam"
    printed = run_and_plot(out, "dam_break.toml", "time.end=0.3", "output.every=5",
                           "particles.spacing=0.1")
    path = out / "figures" / "dam_break.png"
    assert "dam_break.png" in printed and path.exists() and path.stat().st_size > 10_000
