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


def test_a_damaged_or_partial_run_is_one_line_not_a_traceback(tmp_path, capsys):
    """A run that stopped before its first step (a header-only diagnostics.csv, no
    snapshots), a summary.json that is not JSON and a file in place of figures/ gave
    tracebacks (KeyError, ValueError, JSONDecodeError, FileExistsError)."""
    from mpisph import plot
    empty = tmp_path / "empty"
    (empty / "snapshots").mkdir(parents=True)
    (empty / "diagnostics.csv").write_text("step,time,dt\n")
    out = tmp_path / "run"
    run_and_plot(out, "taylor_green.toml", "time.end=0.005", "particles.spacing=0.1")
    (out / "summary.json").write_text("{not json")
    blocked = tmp_path / "blocked"
    run_and_plot(blocked, "taylor_green.toml", "time.end=0.005", "particles.spacing=0.1")
    (blocked / "figures" / "particles.png").unlink()
    (blocked / "figures" / "history.png").unlink()
    (blocked / "figures").rmdir()
    (blocked / "figures").write_text("mine\n")
    for outdir, fragment in ((empty, "diagnostics.csv has no rows"),
                             (out, "summary.json: not JSON"),
                             (blocked, "figures")):
        assert plot.main([str(outdir)]) == 4
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith(f"mpisph.plot: error: {outdir}: cannot plot: ")
        assert fragment in err[0], err


def test_the_dam_break_figure_scales_by_the_columns_width(tmp_path, monkeypatch):
    """A run restarted into a new OUTDIR has rows from the checkpoint on: the figure took
    the first row's front (1.4 at step 21) for the column's width a; it takes
    summary.json's metrics.column_width."""
    from mpisph import dam_break, plot
    out = tmp_path / "dam"
    run_and_plot(out, "dam_break.toml", "time.end=0.3", "output.every=5", "particles.spacing=0.1")
    rows = (out / "diagnostics.csv").read_text().splitlines()
    header, body = rows[0], rows[1:]
    (out / "diagnostics.csv").write_text("\n".join([header, *body[len(body) // 2:]]) + "\n")
    widths = []
    real = dam_break.scaled
    monkeypatch.setattr(dam_break, "scaled",
                        lambda time, front, width, *rest: widths.append(width) or real(time, front, width, *rest))
    assert plot.main([str(out)]) == 0
    assert widths == [pytest.approx(1.0)]
