"""The command line: broken case files and arguments end with one line and exit 2;
PETSc options reach the pressure solve; faults on one rank end the whole job."""
import os
import subprocess
import sys
import time

import pytest

from conftest import MPI_ENV, PYTHON, REPO

pytestmark = pytest.mark.serial   # each test launches its own processes
CASE = os.path.join(REPO, "runs", "taylor_green.toml")


def mpisph(*args, cwd=None, timeout=120, env=None):
    full_env = dict(os.environ, **(env or {}))
    return subprocess.run([PYTHON, "-m", "mpisph", *args], capture_output=True, text=True,
                          cwd=cwd or REPO, timeout=timeout, env=full_env)


def mpirun(n, *args, timeout=120, env=None):
    full_env = dict(os.environ, **MPI_ENV, **(env or {}))
    return subprocess.run(["mpirun", "-n", str(n), PYTHON, "-m", "mpisph", *args],
                          capture_output=True, text=True, cwd=REPO, timeout=timeout, env=full_env)


VALID = open(CASE).read()

BROKEN_CASES = [
    ("unknown key", VALID.replace("end = 1.0", "ned = 1.0"), "unknown key 'time.ned' (did you mean 'time.end'?)"),
    ("unknown section", VALID + "\n[outptu]\nevery = 3\n", "unknown section"),
    ("wrong type", VALID.replace("end = 1.0", 'end = "one"'), "key 'time.end' must be a number"),
    ("missing key", VALID.replace("end = 1.0\n", ""), "missing required key 'time.end'"),
    ("nan", VALID.replace("end = 1.0", "end = nan"), "time.end"),
    ("negative spacing", VALID.replace("spacing = 0.02", "spacing = -0.02"), "particles.spacing"),
    ("spacing larger than box", VALID.replace("spacing = 0.02", "spacing = 2.0"), "too large for the box"),
    ("empty domain", VALID.replace("upper = [1.0, 1.0]", "upper = [1.0, 0.0]"), "domain"),
    ("list length", VALID.replace("lower = [0.0, 0.0]", "lower = [0.0, 0.0, 0.0]"), "must have 2 entries"),
    ("unsafe expression", VALID.replace('pressure = "-0.25', 'pressure = "__import__(\'os\') + -0.25'), "initial.pressure"),
    ("attribute access", VALID.replace('pressure = "-0.25*U**2', 'pressure = "x.real*U**2'), "attribute"),
    ("unknown name", VALID.replace('pressure = "-0.25*U**2', 'pressure = "-0.25*W**2'), "name 'W'"),
    ("invalid toml", VALID.replace("[time]", "[time"), "invalid TOML"),
    ("out of range", VALID.replace("coefficient = 0.1", "coefficient = 7.0"), "shifting.coefficient"),
    ("no phases", VALID.replace("[phases.fluid]", "[nophase]"), "unknown section"),
]


@pytest.mark.parametrize("label,text,fragment", BROKEN_CASES, ids=[c[0] for c in BROKEN_CASES])
def test_broken_case_file(tmp_path, label, text, fragment):
    case = tmp_path / "broken.toml"
    case.write_text(text)
    out = tmp_path / "out"
    result = mpisph(str(case), "-o", str(out))
    assert result.returncode == 2, result.stderr
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1, result.stderr
    assert lines[0].startswith("mpisph: error: ")
    assert fragment in lines[0]
    assert "Traceback" not in result.stderr
    assert not out.exists()          # nothing written


BROKEN_COMMAND_LINES = [
    ([], "no case file given"),
    (["missing.toml"], "cannot read case file"),
    (["CASE", "--sett", "time.end=1"], "unknown option --sett (did you mean --set?)"),
    (["CASE", "--set", "time.ned=1"], "unknown key 'time.ned'"),
    (["CASE", "--set", "noequals"], "expected KEY=VALUE"),
    (["CASE", "-o"], "needs a directory"),
    (["CASE", "other.toml"], "one case file only"),
    (["CASE", "--check", "--restart", "latest"], "--restart latest: no checkpoint in"),
    # PETSc's options as in effect: the command line's foo, not the case's cg, and the type
    # options mpisph sets (in 2D, BoomerAMG's coarsening: ppe.boomeramg_defaults)
    (["CASE", "-ksp_type", "foo"], "(error 86, unknown type, while reading them; ksp_type=foo, "
                                   "pc_type=hypre, pc_hypre_boomeramg_coarsen_type=HMIS, "
                                   "pc_hypre_boomeramg_interp_type=ext+e-mm)"),
    (["CASE", "-ksp_rtol", "5"], "relative tolerance in effect, 5 (-ksp_rtol or [solver] rtol)"),
]


@pytest.mark.parametrize("args,fragment", BROKEN_COMMAND_LINES, ids=[f[1] for f in BROKEN_COMMAND_LINES])
def test_broken_command_line(tmp_path, args, fragment):
    args = [CASE if a == "CASE" else a for a in args]
    result = mpisph(*args, "-o", str(tmp_path / "out")) if "-o" not in args else mpisph(*args)
    assert result.returncode == 2, result.stderr
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and fragment in lines[0], result.stderr
    assert not (tmp_path / "out").exists()


def test_command_line_error_under_mpirun_is_printed_once_every_time():
    """Under mpirun each rank finds the argv error before MPI starts; the line must come
    out once, from rank 0, even when rank 0 is the last to get there (it used to be
    killed by mpirun as soon as another rank exited nonzero: no line, 1 run in 10 on 3
    ranks).  A rank 0 started a second late (MPMD: ``sh -c 'sleep 1; exec ...'``) makes
    that certain; a plain run checks the ordinary case."""
    mpisph_argv = [PYTHON, "-m", "mpisph", CASE]
    late_rank_0 = ["sh", "-c", 'sleep 1; exec "$@"', "sh"]
    runs = [(["-n", "1", *late_rank_0, *mpisph_argv, "--ovewrite", ":", "-n", str(n - 1),
              *mpisph_argv, "--ovewrite"], "unknown option --ovewrite") for n in (2, 3)]
    runs.append((["-n", "1", *late_rank_0, *mpisph_argv, "--set", ":", "-n", "2",
                  *mpisph_argv, "--set"], "--set needs KEY=VALUE"))
    # one plain run: the late rank 0 above is what makes the old race certain
    runs.append((["-n", "3", *mpisph_argv, "--ovewrite"], "unknown option --ovewrite"))
    for mpirun_args, fragment in runs:
        result = subprocess.run(["mpirun", *mpirun_args], capture_output=True, text=True,
                                cwd=REPO, timeout=60, env=dict(os.environ, **MPI_ENV))
        assert result.returncode == 2, (mpirun_args, result.stderr)
        errors = [line for line in result.stderr.splitlines() if "mpisph: error:" in line]
        assert len(errors) == 1 and fragment in errors[0], (mpirun_args, result.stderr)


def test_help_documents_options():
    result = mpisph("--help")
    assert result.returncode == 0
    for word in ("--set", "-o, --output", "--overwrite", "--check", "-ksp_monitor", "exit codes"):
        assert word in result.stdout


def test_petsc_options_override_the_case(tmp_path):
    result = mpisph(CASE, "-o", str(tmp_path / "a"), "--set", "time.end=0.0025",
                    "-ksp_monitor", "-ksp_type", "gmres", "-ksp_view")
    assert result.returncode == 0, result.stderr
    assert "KSP Residual norm" in result.stdout          # -ksp_monitor acted
    assert "type: gmres" in result.stdout                # the command line beat the case's cg


def test_existing_output_is_refused_without_overwrite(tmp_path):
    out = str(tmp_path / "run")
    assert mpisph(CASE, "-o", out, "--set", "time.end=0.0025").returncode == 0
    again = mpisph(CASE, "-o", out, "--set", "time.end=0.0025")
    assert again.returncode == 4
    assert "already holds a run" in again.stderr


def test_check_reports_the_run_and_writes_nothing(tmp_path):
    out = tmp_path / "run"
    result = mpirun(2, CASE, "--check", "-o", str(out), "--set", "time.end=0.5")
    assert result.returncode == 0, result.stderr
    text = result.stdout
    assert "the case is valid and starts on 2 rank(s); nothing was written" in text
    assert "particles: 2,500 (1,250-1,250 a rank)" in text       # 50 x 50, split in two
    assert "dt = 0.0025 (fixed): 200 steps" in text               # 0.5 / 0.0025
    assert "5 snapshot(s)" in text                                 # steps 0, 50, ..., 200
    assert result.stderr == ""                                     # dt within its limits
    assert not out.exists()
    # a fixed dt above the limits gets the run's warning
    fast = mpisph(CASE, "--check", "-o", str(out), "--set", "time.dt=0.02")
    assert fast.returncode == 0, fast.stderr
    assert "warning: time.dt = 0.02 exceeds the CFL/viscous/force limit" in fast.stderr
    # the same case with a broken key fails as the run would, before anything else
    bad = mpisph(CASE, "--check", "-o", str(out), "--set", "time.ned=1")
    assert bad.returncode == 2 and "unknown key 'time.ned'" in bad.stderr
    assert not out.exists()


def test_check_takes_the_lid_into_the_cfl_limit(tmp_path):
    """The cavity's fluid is at rest; the moving lid (speed 1) sets the CFL limit C h / 1."""
    cavity = os.path.join(REPO, "runs", "lid_driven_cavity.toml")
    result = mpisph(cavity, "--check", "-o", str(tmp_path / "c"))
    assert result.returncode == 0, result.stderr
    assert "ymax noslip moving at (1, 0)" in result.stdout
    assert "(fastest particle 0, fastest wall 1): CFL 0.005," in result.stdout
    assert "no-slip in the viscous term only" not in result.stdout
    assert not (tmp_path / "c").exists()
    # where the walls' no-slip acts is said when it is not everywhere
    viscous = mpisph(cavity, "--check", "-o", str(tmp_path / "c"),
                     "--set", 'walls.no_slip_in="viscous"')
    assert viscous.returncode == 0, viscous.stderr
    assert "moving at (1, 0) (no-slip in the viscous term only)" in viscous.stdout


def test_check_refuses_an_output_directory_a_run_would_refuse(tmp_path):
    out = str(tmp_path / "run")
    assert mpisph(CASE, "-o", out, "--set", "time.end=0.0025").returncode == 0
    before = sorted(os.listdir(out))
    again = mpisph(CASE, "--check", "-o", out)
    assert again.returncode == 4
    assert again.stderr.strip().splitlines() == [
        f"mpisph: error: {out}: already holds a run; pass --overwrite to replace it "
        "or --restart to continue it"]
    assert "the case is valid" in again.stdout            # the summary comes first
    assert sorted(os.listdir(out)) == before               # the old run is untouched
    assert mpisph(CASE, "--check", "-o", out, "--overwrite").returncode == 0
    assert sorted(os.listdir(out)) == before               # --check removes nothing


def test_check_names_a_file_in_the_way_of_the_snapshots(tmp_path):
    out = tmp_path / "run"
    out.mkdir()
    (out / "snapshots").write_text("mine\n")
    expected = [f"mpisph: error: {out}: cannot use as output directory: {out}/snapshots is a "
                "file, not a directory"]
    for check in (["--check"], []):
        result = mpisph(CASE, "-o", str(out), "--set", "time.max_steps=1", *check)
        assert result.returncode == 4
        assert result.stderr.strip().splitlines() == expected
    assert sorted(os.listdir(out)) == ["snapshots"]


def _files(directory):
    """Every file under ``directory`` with its size and modification time."""
    return sorted((os.path.relpath(os.path.join(root, name), directory),
                   os.stat(os.path.join(root, name)).st_size,
                   os.stat(os.path.join(root, name)).st_mtime_ns)
                  for root, _, names in os.walk(directory) for name in names)


def test_check_of_a_restart_reads_the_checkpoint_and_writes_nothing(tmp_path):
    """--check --restart: the checkpoint's particles dealt to the new ranks, the rest of
    the run, and what the restart would remove from OUTDIR; OUTDIR left as it was."""
    out = str(tmp_path / "run")
    first = mpisph(CASE, "-o", out, "--set", "time.end=0.1", "--set", "checkpoint.every=10",
                   "--set", "output.every=10")
    assert first.returncode == 0, first.stderr
    before = _files(out)
    ckpt = os.path.join(out, "checkpoints", "step_0000030.h5")
    result = mpirun(2, "--check", "--restart", ckpt)      # the case from the checkpoint
    assert result.returncode == 0, result.stderr
    text = result.stdout
    assert (f"restarts from {ckpt} (step 30, t = 0.075, written on 1 rank(s)) on 2 rank(s), "
            "repartitioned; nothing was written") in text
    assert "restarting from" not in text                   # the run's announcement is not made
    assert "particles: 2,500 (1,250-1,250 a rank)" in text
    assert "time: 0.075 to 0.1, dt = 0.0025 (fixed): 10 steps left" in text
    assert "1 snapshot(s)" in text                          # step 40, the last
    # step 40's snapshot and checkpoint, the summary and steps 31-40's diagnostics rows
    assert (f"the restart would remove from {out} what was written after step 30: "
            "1 snapshot(s), 1 checkpoint(s), summary.json, 10 diagnostics row(s)") in text
    assert _files(out) == before
    # from the last checkpoint the case is finished; a case the checkpoint's particles
    # cannot continue under is refused as the restart refuses it
    done = mpisph("--check", "--restart", "latest", "-o", out)
    assert done.returncode == 0, done.stderr
    assert "0 steps left (the case is finished" in done.stdout
    assert f"the restart would remove from {out} what was written after step 40: summary.json" in done.stdout
    other = mpisph(CASE, "--check", "--restart", "latest", "-o", out, "--set", "particles.spacing=0.025")
    assert other.returncode == 2
    assert "the case's [particles] differs from the checkpoint's" in other.stderr
    assert _files(out) == before
    # the restart removes what the check said and continues
    again = mpisph("--restart", ckpt)
    assert again.returncode == 0, again.stderr
    assert [name for name, _, _ in _files(out)] == [name for name, _, _ in before]


def test_check_finds_what_only_the_set_up_finds(tmp_path):
    """A NaN initial field is found when the particles are built: --check builds them."""
    case = tmp_path / "nan.toml"
    case.write_text(VALID.replace('pressure = "-0.25*U**2*(cos(4*pi*x) + cos(4*pi*y))"',
                                  'pressure = "log(x - 2)"'))
    result = mpisph(str(case), "--check", "-o", str(tmp_path / "n"))
    assert result.returncode in (2, 3), result.stderr
    assert "NaN" in result.stderr or "non-finite" in result.stderr
    assert not (tmp_path / "n").exists()


def test_unsupported_preconditioner_on_two_ranks_is_one_usage_error(tmp_path):
    """ICC has no factorisation of a parallel matrix (PETSc error 92 in the first set-up):
    a usage error (exit 2) printed once, not a blow-up (exit 3) printed by every rank
    with MPI_Abort; serially the same options run."""
    result = mpirun(2, CASE, "-o", str(tmp_path / "icc"), "--set", "particles.spacing=0.1",
                    "--set", "time.max_steps=3", "-pc_type", "icc", timeout=60)
    assert result.returncode == 2, result.stderr
    errors = [line for line in result.stderr.splitlines() if "error" in line.lower()]
    assert len(errors) == 1, result.stderr
    assert errors[0].startswith("mpisph: error: the pressure solver's options are not accepted "
                                "by PETSc (error 92"), errors[0]
    assert "KSP cg, PC icc on 2 rank(s); ksp_type=cg, pc_type=icc" in errors[0]
    assert "MPI_ABORT" not in result.stderr and "blown up" not in result.stderr


def test_fault_on_one_rank_ends_the_job(tmp_path):
    started = time.monotonic()
    result = mpirun(2, CASE, "-o", str(tmp_path / "f"), "--set", "time.end=0.05",
                    env={"MPISPH_INJECT_FAULT": "1:3"}, timeout=60)
    assert time.monotonic() - started < 30
    assert result.returncode != 0
    assert "rank 1: internal error: InjectedFault: fault injected at step 3" in result.stderr
    assert "Traceback" not in result.stderr


def test_a_periodic_box_too_small_for_the_halo_is_a_case_error(tmp_path):
    """A periodic box shorter than twice the halo width is the case's fault, not the
    rank count's: one line, exit 2, naming particles.spacing and its largest value (it
    was exit 5 from the decomposition; the rank-count errors, exit 5, are
    tests/test_decomposition.py's)."""
    case = tmp_path / "tiny.toml"
    case.write_text(VALID.replace("spacing = 0.02", "spacing = 0.25"))
    result = mpirun(3, str(case), "-o", str(tmp_path / "t"), "--set", "time.end=0.005",
                    timeout=60)
    assert result.returncode == 2, result.stderr
    lines = [line for line in result.stderr.splitlines() if line.startswith("mpisph:")]
    assert len(lines) == 1 and "particles.spacing" in lines[0], result.stderr
    assert "spacing must be <= 0.142857" in lines[0]
    assert not os.path.exists(tmp_path / "t")


def test_nan_initial_field_is_refused(tmp_path):
    case = tmp_path / "nan.toml"
    case.write_text(VALID.replace('pressure = "-0.25*U**2*(cos(4*pi*x) + cos(4*pi*y))"',
                                  'pressure = "log(x - 2)"'))
    result = mpisph(str(case), "-o", str(tmp_path / "n"), "--set", "time.end=0.005")
    assert result.returncode in (2, 3), result.stderr
    assert "NaN" in result.stderr or "non-finite" in result.stderr
    assert len(result.stderr.strip().splitlines()) == 1


def test_numerical_failure_leaves_a_diagnostic_snapshot(tmp_path):
    out = tmp_path / "blow"
    result = mpisph(CASE, "-o", str(out), "--set", "time.dt=0.5", "--set", "particles.spacing=0.05")
    assert result.returncode == 3, result.stderr
    line = result.stderr.strip().splitlines()[-1]
    assert "step 1:" in line and "state written to" in line
    from mpisph.io import read_snapshot
    snap = read_snapshot(str(out / "snapshots" / "failure_step_0000001.h5"))
    assert snap["attrs"]["step"] == 1 and len(snap["id"]) == 400
    assert (out / "snapshots" / "step_0000000.h5").exists()      # the last good output is kept


def test_progress_eta_is_zero_on_the_last_step_of_max_steps(tmp_path):
    """time.max_steps ends this run 400 x before time.end would: the ETA is of the step
    limit, so the last progress line (printed as the run finishes) shows 0:00:00."""
    result = mpisph(CASE, "-o", str(tmp_path / "eta"), "--set", "particles.spacing=0.1",
                    "--set", "time.max_steps=3", "--set", "output.progress_seconds=1e9")
    assert result.returncode == 0, result.stderr
    progress = [line for line in result.stdout.splitlines() if line.startswith("step ")]
    assert len(progress) == 1 and progress[0].startswith("step       3"), result.stdout
    assert progress[0].endswith("ETA 0:00:00"), progress[0]
