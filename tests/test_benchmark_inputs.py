"""A benchmark's inputs (analytic.kind's requirements, the analytic.reference file, the
initial phases) are checked before the first step: exit 2 before any output, reported by
--check, not an internal error or a case error after the whole run; summary.json is
strict JSON."""
import json
import os
import shutil
import subprocess

import numpy as np
import pytest

from conftest import MPI_ENV, PETSc, PYTHON, REPO
from mpisph.case import load_case
from mpisph.errors import CaseError
from mpisph.simulation import Simulation, finite_or_null

RUNS = os.path.join(REPO, "runs")
SMALL = ["--set", "particles.spacing=0.1", "--set", "time.max_steps=3"]


def mpisph(*args, cwd, ranks=1):
    """``python -m mpisph ARGS`` run in ``cwd`` (this checkout's package), on ``ranks``."""
    launcher = ["mpirun", "-n", str(ranks)] if ranks > 1 else []
    path = os.pathsep.join(filter(None, [REPO, os.environ.get("PYTHONPATH")]))
    return subprocess.run([*launcher, PYTHON, "-m", "mpisph", *args], capture_output=True,
                          text=True, cwd=cwd, timeout=120,
                          env=dict(os.environ, **MPI_ENV, PYTHONPATH=path))


def copy_runs(tmp_path):
    """runs/*.toml and runs/data/ in tmp_path/runs (the cases name their data relatively)."""
    shutil.copytree(RUNS, tmp_path / "runs", ignore=shutil.ignore_patterns("*.py", "slurm"))
    return tmp_path / "runs"


def strict_json(path):
    """summary.json parsed as JSON proper: NaN and Infinity are not JSON."""
    def refuse(name):
        raise ValueError(f"{path}: {name} is not JSON")
    with open(path) as stream:
        return json.load(stream, parse_constant=refuse)


def assert_refused(result, fragment, outdir):
    assert result.returncode == 2, result.stderr
    errors = [line for line in result.stderr.splitlines() if line.startswith("mpisph: error:")]
    assert len(errors) == 1 and fragment in errors[0], result.stderr
    assert "Traceback" not in result.stderr and "internal error" not in result.stderr
    assert not os.path.exists(outdir)


BAD_REFERENCES = [
    # (id, file name, its text or None: not written, expected message fragment)
    ("missing", "nope.csv", None, "runs/nope.csv: analytic.reference cannot be read: "
                                  "No such file or directory"),
    ("directory", "data", None, "runs/data: analytic.reference cannot be read: Is a directory"),
    ("not a number", "bad.csv", "# a comment\ny,u,x,v\n0.5,abc,0.5,0.1\n",
     "bad.csv: analytic.reference is not a CSV table of numbers: line 3 holds a field that "
     "is not a number: '0.5,abc,0.5,0.1'"),
    ("ragged", "ragged.csv", "y,u,x,v\n0.5,0.1,0.5\n",
     "ragged.csv: analytic.reference is not a CSV table of numbers: line 2 has 3 fields, "
     "the header 4"),
    ("empty", "empty.csv", "# only a comment\n",
     "empty.csv: analytic.reference is not a CSV table of numbers: no header row"),
    ("columns", "columns.csv", "T,Z\n1.0,1.5\n",
     "columns.csv: analytic.reference of analytic.kind = \"lid_driven_cavity\" needs the "
     "columns y, u, x, v; y, u, x, v missing (header: T, Z)"),
    ("no interior row", "walls.csv", "y,u,x,v\n1.0,1.0,1.0,0.0\n0.0,0.0,0.0,0.0\n",
     "walls.csv: analytic.reference has no row with y inside (0, 1) and a number for u"),
]


@pytest.mark.serial
@pytest.mark.parametrize("name,text,fragment", [b[1:] for b in BAD_REFERENCES],
                         ids=[b[0] for b in BAD_REFERENCES])
def test_a_bad_reference_file_is_refused_before_any_output(tmp_path, name, text, fragment):
    runs = copy_runs(tmp_path)
    if text is not None:
        (runs / name).write_text(text)
    outdir = tmp_path / "cavity"
    result = mpisph("runs/lid_driven_cavity.toml", "-o", str(outdir), *SMALL,
                    "--set", f'analytic.reference="{name}"', cwd=tmp_path)
    assert_refused(result, fragment, outdir)


@pytest.mark.serial
def test_check_reports_a_missing_reference(tmp_path):
    copy_runs(tmp_path)
    result = mpisph("runs/lid_driven_cavity.toml", "-o", "cavity", *SMALL, "--check",
                    "--set", 'analytic.reference="nope.csv"', cwd=tmp_path)
    assert_refused(result, "analytic.reference cannot be read", tmp_path / "cavity")


@pytest.mark.serial
@pytest.mark.parametrize("case,settings,fragment", [
    ("taylor_green", ['analytic.kind="hydrostatic"'],
     "--set: key 'analytic.kind' = \"hydrostatic\" needs a body force (forces.acceleration)"),
    ("taylor_green", ['analytic.kind="rayleigh_taylor"', "forces.acceleration=[0.0, -1.0]"],
     "--set: key 'analytic.kind' = \"rayleigh_taylor\" needs two phases and "
     "interface.level_set (or interface.points)"),
    ("taylor_green", ['analytic.kind="dam_break"'],
     "--set: key 'analytic.kind' = \"dam_break\" needs a body force"),
    ("lid_driven_cavity", ["analytic.reference=false"], "key 'analytic.reference' must be a string"),
])
def test_check_reports_a_benchmarks_requirements(tmp_path, case, settings, fragment):
    sets = [word for setting in settings for word in ("--set", setting)]
    result = mpisph(os.path.join(RUNS, f"{case}.toml"), "-o", str(tmp_path / "out"), *SMALL,
                    *sets, "--check", cwd=tmp_path)
    assert_refused(result, fragment, tmp_path / "out")


@pytest.mark.serial
def test_a_cavity_without_its_reference_is_refused(tmp_path):
    runs = copy_runs(tmp_path)
    case = runs / "lid_driven_cavity.toml"
    case.write_text("".join(line for line in case.read_text().splitlines(keepends=True)
                            if not line.startswith("reference =")))
    result = mpisph(str(case), "-o", str(tmp_path / "out"), *SMALL, "--check", cwd=tmp_path)
    assert_refused(result, "lid_driven_cavity.toml: key 'analytic.kind' = \"lid_driven_cavity\" "
                           "needs analytic.reference", tmp_path / "out")


@pytest.mark.serial
@pytest.mark.parametrize("case", ["poiseuille", "taylor_green"])
def test_a_poiseuille_benchmark_without_its_force_is_refused_on_every_rank(tmp_path, case):
    """Was: the run, then a ZeroDivisionError on each rank at the end (exit 1)."""
    outdir = tmp_path / "out"
    sets = ["--set", "time.max_steps=5", "--set", 'analytic.kind="poiseuille"',
            "--set", "forces.acceleration=[0.0, 0.0]"]
    if case == "taylor_green":
        sets += ["--set", "particles.spacing=0.1", "--set", "domain.periodic=[true, false]"]
    result = mpisph(os.path.join(RUNS, f"{case}.toml"), "-o", str(outdir), *sets,
                    cwd=tmp_path, ranks=2)
    assert_refused(result, "--set: key 'analytic.kind' = \"poiseuille\" needs a body force "
                           "along x driving the flow between the plates", outdir)


@pytest.mark.serial
def test_a_restart_from_another_directory_reads_the_cases_reference(tmp_path):
    """The checkpoint stores where the case file was: a restart without CASE.toml from
    another directory resolves analytic.reference against the case file's directory
    and rewrites the summary.json the restart removed; its NaN metric is null."""
    copy_runs(tmp_path)
    first = mpisph("runs/lid_driven_cavity.toml", "-o", "cavity", *SMALL,
                   "--set", "checkpoint.every=1", cwd=tmp_path)
    assert first.returncode == 0, first.stderr
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    again = mpisph("--restart", "../cavity/checkpoints/step_0000002.h5", cwd=elsewhere)
    assert again.returncode == 0, again.stderr
    summary = strict_json(tmp_path / "cavity" / "summary.json")
    assert summary["steps"] == 3 and summary["restarts"]
    assert summary["metrics"]["cavity_max_u_deviation"] > 0
    # no time.steady_tolerance: the relative change is NaN, written as null
    assert summary["metrics"]["steady_relative_change"] is None


@pytest.mark.serial
def test_a_restart_in_a_moved_project_reads_the_cases_reference(tmp_path):
    """Where the case file was is gone once the project has moved: the case path as
    given then, from the restart's directory, finds it (the absolute path alone did
    not: 'analytic.reference cannot be read')."""
    project = tmp_path / "project"
    project.mkdir()
    copy_runs(project)
    first = mpisph("runs/lid_driven_cavity.toml", "-o", "cavity", *SMALL,
                   "--set", "checkpoint.every=1", cwd=project)
    assert first.returncode == 0, first.stderr
    moved = tmp_path / "moved"
    project.rename(moved)
    again = mpisph("--restart", "cavity/checkpoints/step_0000002.h5", cwd=moved)
    assert again.returncode == 0, again.stderr
    assert strict_json(moved / "cavity" / "summary.json")["steps"] == 3


def test_a_level_set_that_leaves_a_phase_empty_is_a_case_error(comm, mpi_tmp_path):
    """Was: NaN volumes (RuntimeWarnings on every rank) and NaN/-Infinity in summary.json."""
    outdir = os.path.join(mpi_tmp_path, "out")
    for level_set, fragment in (("1", "no particle of phase 0 (light, where phi < 0)"),
                                ("-1", "no particle of phase 1 (heavy, where phi >= 0)")):
        case = load_case(os.path.join(RUNS, "rayleigh_taylor.toml"),
                         ["particles.spacing=0.1", "time.max_steps=3",
                          f'interface.level_set="{level_set}"'])
        with pytest.raises(CaseError) as info:
            Simulation(comm, case, outdir, PETSc)
        assert str(info.value) == (f"--set: interface.level_set: {fragment} at t = 0: the "
                                   "initial interface must leave particles in both phases")
        assert not os.path.exists(outdir)


def test_two_layers_upside_down_are_refused_before_any_output(comm, mpi_tmp_path):
    """Was: a case error after the whole run."""
    outdir = os.path.join(mpi_tmp_path, "out")
    case = load_case(os.path.join(RUNS, "two_layer_poiseuille.toml"),
                     ["time.max_steps=3", 'interface.level_set="a - y"'])
    with pytest.raises(CaseError, match=r"^--set: interface.level_set: analytic.kind = "
                                        r"\"two_layer_poiseuille\" needs the first phase below"):
        Simulation(comm, case, outdir, PETSc)
    assert not os.path.exists(outdir)


def test_non_finite_figures_are_written_as_null():
    summary = {"a": float("nan"), "b": [1.0, float("inf"), np.float64(-np.inf)], "c": {"d": 2},
               "e": np.array([0.5, np.nan]), "f": True, "g": "text", "h": np.float32(0.25)}
    assert finite_or_null(summary) == {"a": None, "b": [1.0, None, None], "c": {"d": 2},
                                       "e": [0.5, None], "f": True, "g": "text", "h": 0.25}
    json.dumps(finite_or_null(summary), allow_nan=False)
