"""The plotting command draws a run's figures."""
import os
import subprocess

import pytest

from conftest import PYTHON, REPO

pytestmark = pytest.mark.serial


def test_plot_command_draws_a_run(tmp_path):
    out = tmp_path / "run"
    case = os.path.join(REPO, "runs", "taylor_green.toml")
    run = subprocess.run([PYTHON, "-m", "mpisph", case, "-o", str(out), "--set", "time.end=0.0075",
                          "--set", "output.every=1", "--set", "particles.spacing=0.05"],
                         capture_output=True, text=True, timeout=120, cwd=REPO)
    assert run.returncode == 0, run.stderr
    plot = subprocess.run([PYTHON, "-m", "mpisph.plot", str(out)], capture_output=True, text=True,
                          timeout=120, cwd=REPO)
    assert plot.returncode == 0, plot.stderr
    for name in ("particles.png", "history.png"):
        path = out / "figures" / name
        assert path.exists() and path.stat().st_size > 10_000
    bad = subprocess.run([PYTHON, "-m", "mpisph.plot", str(tmp_path)], capture_output=True, text=True,
                         timeout=60, cwd=REPO)
    assert bad.returncode == 2 and "not an mpisph output directory" in bad.stderr


def test_plot_draws_the_dam_break_against_its_reference(tmp_path):
    out = tmp_path / "dam"
    case = os.path.join(REPO, "runs", "dam_break.toml")
    run = subprocess.run([PYTHON, "-m", "mpisph", case, "-o", str(out), "--set", "time.end=0.3",
                          "--set", "output.every=5", "--set", "particles.spacing=0.1"],
                         capture_output=True, text=True, timeout=120, cwd=REPO)
    assert run.returncode == 0, run.stderr
    plot = subprocess.run([PYTHON, "-m", "mpisph.plot", str(out)], capture_output=True, text=True,
                          timeout=120, cwd=REPO)
    assert plot.returncode == 0, plot.stderr
    path = out / "figures" / "dam_break.png"
    assert "dam_break.png" in plot.stdout and path.exists() and path.stat().st_size > 10_000
