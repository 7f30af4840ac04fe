"""Checkpoints and restarts (issue #6): exact continuation, stop signals and the wall
limit, and no lost data when a write is killed or the disk is full.

In-process tests (``mpi3``) run on the suite's rank count and restart on the same one;
the subprocess tests (``serial``) restart on other rank counts and send real signals.
Measured with Open MPI 4.1.4: ``mpirun`` forwards SIGUSR1 to the ranks, but turns
SIGTERM into SIGCONT to the ranks, SIGTERM a second later, SIGKILL a second after that,
and then exits 1 whatever the ranks did; runs/slurm/mpirun-graceful exits 0.
"""
from __future__ import annotations

import csv
import io as textio
import json
import os
import re
import shutil
import signal
import subprocess
import time

import numpy as np
import pytest

from mpisph import checkpoint
from mpisph.case import load_case, parse_case
from mpisph.cli import parse_arguments
from mpisph.errors import CaseError, OutputError
from mpisph.io import read_snapshot, snapshot_path
from mpisph.simulation import Simulation

from conftest import MPI_ENV, PETSc, PYTHON, REPO
from test_xdmf import read_series

TAYLOR_GREEN = os.path.join(REPO, "runs", "taylor_green.toml")
REVERSED_VORTEX = os.path.join(REPO, "runs", "reversed_vortex.toml")
GRACEFUL = os.path.join(REPO, "runs", "slurm", "mpirun-graceful")
SBATCH = os.path.join(REPO, "runs", "slurm", "mpisph.sbatch")
# a small Taylor-Green run, solved tightly so that other rank counts agree to ~1e-12
SMALL = ["--set", "particles.spacing=0.05", "--set", "solver.rtol=1e-12",
         "--set", "output.every=10", "--set", "checkpoint.every=10", "--set", "checkpoint.keep=5"]
# a run that never ends by itself (400 000 steps): it is stopped, then finished by a restart
ENDLESS = ["--set", "particles.spacing=0.1", "--set", "time.end=1000"]
STOPPED = re.compile(r"mpisph: stopped by (\S+) at step (\d+): checkpoint (\S+); "
                     r"continue with --restart latest")


# -- helpers -----------------------------------------------------------------------

def command(ranks: int, *args) -> list[str]:
    """python -m mpisph ARGS, under ``mpirun -n RANKS`` if RANKS > 0."""
    launcher = ["mpirun", "-n", str(ranks)] if ranks else []
    return [*launcher, PYTHON, "-m", "mpisph", *args]


def environment(extra=None) -> dict:
    return {**os.environ, **MPI_ENV, **(extra or {})}


def run(ranks: int, *args, env=None, timeout=240) -> subprocess.CompletedProcess:
    return subprocess.run(command(ranks, *args), capture_output=True, text=True, cwd=REPO,
                          timeout=timeout, env=environment(env))


def start(argv: list[str], env=None) -> subprocess.Popen:
    return subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            cwd=REPO, env=environment(env))


def wait_for_rows(process: subprocess.Popen, path: str, rows: int, timeout: float = 120) -> None:
    """Until diagnostics.csv has ``rows`` steps (the signal handlers are installed by then)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        assert process.poll() is None, process.communicate()
        if os.path.exists(path) and len(open(path).read().splitlines()) > rows:
            return
        time.sleep(0.05)
    process.kill()
    raise AssertionError(f"{path}: fewer than {rows} rows after {timeout} s")


def stop_and_read(process: subprocess.Popen, signum: int, timeout: float = 120):
    process.send_signal(signum)
    out, err = process.communicate(timeout=timeout)
    return process.returncode, out, err


def diagnostics_steps(outdir: str) -> list[int]:
    with open(os.path.join(outdir, "diagnostics.csv"), newline="") as stream:
        return [int(row["step"]) for row in csv.DictReader(stream)]


def by_id(snapshot: dict) -> dict:
    order = np.argsort(snapshot["id"])
    return {k: v[order] for k, v in snapshot.items() if k != "attrs"}


def stopped(out: str) -> tuple[str, int, str]:
    match = STOPPED.search(out)
    assert match, out
    return match.group(1), int(match.group(2)), match.group(3)


# -- exact continuation ---------------------------------------------------------------

@pytest.mark.serial
def test_restart_continues_exactly_and_on_other_rank_counts(tmp_path):
    """40 steps on 2 ranks against 20 + restart + 20: bitwise on 2 ranks (snapshot,
    diagnostics.csv, metrics), to 1e-8 on 1 and 3 ranks (measured: 1e-12 in p)."""
    full, half = str(tmp_path / "full"), str(tmp_path / "half")
    assert run(2, TAYLOR_GREEN, "-o", full, *SMALL, "--set", "time.max_steps=40").returncode == 0
    first = run(2, TAYLOR_GREEN, "-o", half, *SMALL, "--set", "time.max_steps=20")
    assert first.returncode == 0, first.stderr
    copies = {}
    for ranks in (1, 3):
        copies[ranks] = str(tmp_path / f"on{ranks}")
        shutil.copytree(half, copies[ranks])
    again = run(2, TAYLOR_GREEN, "-o", half, *SMALL, "--set", "time.max_steps=40",
                "--restart", "latest")
    assert again.returncode == 0, again.stderr
    assert "restarting from" in again.stdout and "each rank reads back its particles" in again.stdout

    reference = by_id(read_snapshot(snapshot_path(full, 40)))
    continued = by_id(read_snapshot(snapshot_path(half, 40)))
    for name, values in reference.items():
        assert np.array_equal(values, continued[name]), name
    assert open(f"{full}/diagnostics.csv").read() == open(f"{half}/diagnostics.csv").read()
    summary = {d: json.load(open(f"{d}/summary.json")) for d in (full, half)}
    assert summary[half]["metrics"] == summary[full]["metrics"]
    assert summary[half]["ksp_iterations_mean"] == summary[full]["ksp_iterations_mean"]
    assert summary[half]["restarts"][0]["step"] == 20
    run_info = summary[half]["run"]
    assert run_info["case_text"] == open(TAYLOR_GREEN).read() and run_info["ranks"] == 2
    assert run_info["petsc_version"].count(".") == 2 and run_info["hypre_version"] != "unknown"
    assert run_info["mpi_library_version"].startswith("Open MPI")
    assert "--restart latest" in run_info["command_line"]
    # the XDMF index lists every snapshot once, the ones before the restart included
    assert [s["time"] for s in read_series(f"{half}/particles.xdmf")] == \
        [read_snapshot(snapshot_path(half, k))["attrs"]["time"] for k in (0, 10, 20, 30, 40)]

    box = load_case(TAYLOR_GREEN).box
    assert all(box.periodic)
    for ranks, outdir in copies.items():
        # --restart FILE without -o: the run continues in the checkpoint's own directory
        # (one rank: plain python, a singleton MPI process)
        result = run(ranks if ranks > 1 else 0, TAYLOR_GREEN, *SMALL, "--set", "time.max_steps=40",
                     "--restart", os.path.join(outdir, "checkpoints", "step_0000020.h5"))
        assert result.returncode == 0, result.stderr
        assert "repartitioned" in result.stdout
        other = by_id(read_snapshot(snapshot_path(outdir, 40)))
        assert np.array_equal(other["id"], reference["id"])
        for name in ("x", "v", "p"):
            difference = other[name] - reference[name]
            if name == "x":
                # across a periodic face: a particle within round-off of it sits at one
                # end of the box in one run and at the other in the other
                difference = box.minimum_image(difference)
            np.testing.assert_allclose(difference, 0.0, rtol=0, atol=1e-8,
                                       err_msg=f"{ranks} ranks: {name}")
        assert diagnostics_steps(outdir) == list(range(1, 41))


def _run_in_process(comm, outdir, case, restart=None, stop=None):
    with Simulation(comm, case, outdir, PETSc, overwrite=restart is None, out=textio.StringIO(),
                    restart=restart, stop=stop) as sim:
        return sim.run(), sim


@pytest.mark.mpi3
@pytest.mark.parametrize("label,path,settings", [
    # with the error history (t = 0.01, 0.02, 0.03) and the closest approach in the metrics
    ("taylor_green", TAYLOR_GREEN, ["particles.spacing=0.1", "solver.rtol=1e-12",
                                    "analytic.history_interval=0.01"]),
    # set-up reuse every 3 steps: the restart at 6 falls inside a reuse cycle, so the
    # checkpoint must make the uninterrupted run set up afresh at 7 too
    ("taylor_green_reuse", TAYLOR_GREEN, ["particles.spacing=0.1", "solver.rtol=1e-12",
                                          "solver.options.mpisph_pc_reuse=3"]),
    # the interface state: M_P, N_P, phase changes, volume and area histories (area_every
    # divides 6, so the interrupted run measures no extra area at its last step)
    ("reversed_vortex", REVERSED_VORTEX, [f"particles.spacing={1 / 30!r}", "time.end=0.03",
                                          "time.dt=0.0025", "flow.reverse_at=6",
                                          "interface.area_every=3"]),
    # the implicit viscous step (its matrix, the walls' rule, the split body force)
    ("poiseuille_implicit", os.path.join(REPO, "runs", "poiseuille.toml"),
     ["viscosity.scheme=implicit", "time.dt=0.002", "time.end=1.0"]),
])
def test_restart_on_the_same_ranks_is_bitwise(comm, mpi_tmp_path, label, path, settings):
    """12 steps against 6 + restart + 6: particles, histories, metrics, diagnostics."""
    common = [*settings, "output.every=6", "checkpoint.every=6"]
    full_dir, half_dir = f"{mpi_tmp_path}/full", f"{mpi_tmp_path}/half"
    full, full_sim = _run_in_process(comm, full_dir, load_case(path, [*common, "time.max_steps=12"]))
    _run_in_process(comm, half_dir, load_case(path, [*common, "time.max_steps=6"]))
    ckpt = checkpoint.Checkpoint.open(comm, checkpoint.checkpoint_path(half_dir, 6))
    assert ckpt.step == 6 and ckpt.ranks == comm.size
    again, sim = _run_in_process(comm, half_dir, load_case(path, [*common, "time.max_steps=12"]),
                                 restart=ckpt)
    assert again["metrics"] == full["metrics"]
    if label == "taylor_green":
        assert [round(e["time"], 9) for e in full["metrics"]["error_history"]] == [0.01, 0.02, 0.03]
        assert full["metrics"]["min_distance_over_dx"] > 0.5
    assert again["steps"] == 12 and again["ksp_iterations_mean"] == full["ksp_iterations_mean"]
    for name, values in full_sim.particles.fields.items():
        assert np.array_equal(values, sim.particles[name]), name
    assert sim.history_ke == full_sim.history_ke
    if comm.rank == 0:
        assert open(f"{full_dir}/diagnostics.csv").read() == open(f"{half_dir}/diagnostics.csv").read()
    comm.barrier()


@pytest.mark.mpi3
def test_checkpoint_holds_every_field_and_refuses_other_particles(comm, mpi_tmp_path):
    case = load_case(REVERSED_VORTEX, [f"particles.spacing={1 / 30!r}", "time.end=0.01",
                                       "time.dt=0.0025", "flow.reverse_at=2",
                                       "checkpoint.every=1"])
    _, sim = _run_in_process(comm, mpi_tmp_path, case)
    # checkpoint.keep = 2: the newest two of steps 1..4
    assert [s for s, _ in checkpoint.list_checkpoints(mpi_tmp_path)] == [3, 4]
    ckpt = checkpoint.Checkpoint.open(comm, checkpoint.checkpoint_path(mpi_tmp_path, 4))
    assert ckpt.attrs["field_order"] == list(sim.particles.fields)
    assert ckpt.attrs["n_global"] == 900 and ckpt.case_text == case.text
    assert ckpt.attrs["metadata"]["ranks"] == comm.size
    np.testing.assert_array_equal(ckpt.data["interface/total_mass"], sim.interface.total_mass)
    np.testing.assert_array_equal(ckpt.data["history/volume"], np.array(sim.history_volume))
    assert ckpt.data["history/ksp_iterations"].tolist() == sim.ksp_iterations
    with pytest.raises(CaseError, match=r"\[particles\] differs"):
        ckpt.check_case(load_case(REVERSED_VORTEX, ["particles.spacing=0.05"]))
    ckpt.check_case(load_case(REVERSED_VORTEX, [f"particles.spacing={1 / 30!r}", "time.end=0.5",
                                                "time.dt=0.0025"]))


# -- stopping: signals and the wall limit ----------------------------------------------

@pytest.mark.mpi3
def test_a_signal_on_one_rank_stops_every_rank_at_the_same_step(comm, mpi_tmp_path):
    case = load_case(TAYLOR_GREEN, ["particles.spacing=0.1", "time.end=1000"])
    stop = checkpoint.StopRequest()
    if comm.rank == 0:
        stop.handle(signal.SIGTERM)        # as the handler would, on rank 0 only
    result, sim = _run_in_process(comm, mpi_tmp_path, case, stop=stop)
    assert isinstance(result, checkpoint.Stopped)
    assert (result.reason, result.step) == ("SIGTERM", 1)
    assert result.checkpoint == checkpoint.checkpoint_path(mpi_tmp_path, 1)
    assert os.path.exists(result.checkpoint)
    assert not os.path.exists(f"{mpi_tmp_path}/summary.json")   # the run is not finished


@pytest.mark.mpi3
def test_wall_limit_stops_before_the_limit_with_a_checkpoint(comm, mpi_tmp_path):
    """With checkpoint.wall_minutes = 0.005 (0.3 s) checkpoints are written on the way.

    The limit is 5 s, not less: the margin is 3 longest steps until a checkpoint has been
    written, and the first step (the compiled kernels' load, the first AMG set-up) takes
    about 1 s on 3 ranks sharing 2 busy cores, so a 2 s limit stopped after step 1 and
    overran by its write.  A one-step run first loads the kernels, so the test does not
    depend on which tests ran before it in the process."""
    _run_in_process(comm, os.path.join(mpi_tmp_path, "warm-up"),
                    load_case(TAYLOR_GREEN, ["particles.spacing=0.1", "time.max_steps=1"]))
    case = load_case(TAYLOR_GREEN, ["particles.spacing=0.1", "time.end=1000",
                                    'run.wall_limit="00:00:05"', "checkpoint.wall_minutes=0.005",
                                    "checkpoint.keep=1000"])
    result, sim = _run_in_process(comm, mpi_tmp_path, case)
    assert isinstance(result, checkpoint.Stopped)
    assert result.reason == "run.wall_limit = 00:00:05" and result.step >= 1
    assert os.path.exists(result.checkpoint)
    # stopped early enough: the margin (2 longest steps + a write) held
    assert sim.checkpoints.wall_seconds() < 5.0
    written = checkpoint.list_checkpoints(mpi_tmp_path)
    assert len(written) >= 2 and written[-1] == (result.step, result.checkpoint)


@pytest.mark.serial
def test_sigterm_to_mpirun_checkpoints_and_a_restart_finishes(tmp_path):
    """mpirun -n 2 gets SIGTERM: the ranks receive it a second later (mpirun's SIGCONT,
    then SIGTERM), finish the step, write a checkpoint and exit 0 before mpirun's
    SIGKILL; mpirun itself exits 1 (Open MPI sets that on SIGTERM, whatever the ranks do)."""
    outdir = str(tmp_path / "run")
    process = start(command(2, TAYLOR_GREEN, "-o", outdir, *ENDLESS))
    wait_for_rows(process, f"{outdir}/diagnostics.csv", 3)
    code, out, err = stop_and_read(process, signal.SIGTERM)
    reason, step, path = stopped(out)
    assert reason == "SIGTERM" and code == 1, (code, err)
    assert path == checkpoint.checkpoint_path(outdir, step) and os.path.exists(path)
    finish = run(2, TAYLOR_GREEN, "-o", outdir, *ENDLESS, "--set", f"time.max_steps={step + 3}",
                 "--restart", "latest")
    assert finish.returncode == 0, finish.stderr
    assert f"done: {step + 3} steps" in finish.stdout
    assert diagnostics_steps(outdir) == list(range(1, step + 4))


@pytest.mark.serial
def test_sigterm_to_the_graceful_mpirun_exits_0_and_a_restart_finishes(tmp_path):
    outdir = str(tmp_path / "run")
    process = start([GRACEFUL, "-n", "2", PYTHON, "-m", "mpisph", TAYLOR_GREEN, "-o", outdir,
                     *ENDLESS])
    wait_for_rows(process, f"{outdir}/diagnostics.csv", 3)
    code, out, err = stop_and_read(process, signal.SIGTERM)
    assert code == 0, err
    reason, step, path = stopped(out)
    assert reason == "SIGUSR1" and os.path.exists(path)       # the wrapper sent SIGUSR1
    # no case file: the checkpoint's case (and its --set items), plus one more --set
    finish = run(2, "--restart", "latest", "-o", outdir, "--set", f"time.max_steps={step + 2}")
    assert finish.returncode == 0, finish.stderr
    assert diagnostics_steps(outdir) == list(range(1, step + 3))
    assert os.path.exists(f"{outdir}/summary.json")


@pytest.mark.serial
def test_sigint_to_a_single_process_exits_0_with_a_loadable_checkpoint(tmp_path, comm):
    outdir = str(tmp_path / "run")
    process = start(command(0, TAYLOR_GREEN, "-o", outdir, *ENDLESS))
    wait_for_rows(process, f"{outdir}/diagnostics.csv", 3)
    code, out, err = stop_and_read(process, signal.SIGINT)
    assert code == 0, err
    reason, step, path = stopped(out)
    assert reason == "SIGINT"
    assert checkpoint.Checkpoint.open(comm, path).step == step


@pytest.mark.serial
def test_sbatch_template_stops_on_usr1_resubmits_and_finishes(tmp_path):
    """The job script with stand-ins for srun (runs the command), sbatch (records its
    arguments) and squeue/scontrol (know nothing): USR1 to the batch shell checkpoints
    and resubmits; the next job restarts from the latest checkpoint and finishes."""
    bin_dir = tmp_path / "bin"
    bin_dir.mkdir()
    (bin_dir / "srun").write_text('#!/bin/sh\nexec "$@"\n')
    (bin_dir / "sbatch").write_text(f'#!/bin/sh\necho "$@" >> {tmp_path}/submitted\n')
    for tool in ("squeue", "scontrol"):
        (bin_dir / tool).write_text("#!/bin/sh\nexit 1\n")
    for tool in bin_dir.iterdir():
        tool.chmod(0o755)
    outdir = str(tmp_path / "run")
    env = {"PATH": f"{bin_dir}:{os.environ['PATH']}", "SLURM_JOB_ID": "101",
           "SLURM_SUBMIT_DIR": REPO, "MPISPH_PYTHON": PYTHON}
    # long enough that USR1 lands mid-run: 60 steps of 100 particles took 0.1 s and once
    # ended before the signal came (session 32); 2,000 take a few seconds
    argv = ["bash", SBATCH, TAYLOR_GREEN, outdir, "--set", "particles.spacing=0.1",
            "--set", "time.max_steps=2000", "--set", "time.end=5",
            "--set", "output.every=0"]
    job = start(argv, env)
    wait_for_rows(job, f"{outdir}/diagnostics.csv", 3)
    code, out, err = stop_and_read(job, signal.SIGUSR1)
    assert code == 0, out + err
    _, step, _ = stopped(out)
    submitted = open(tmp_path / "submitted").read()
    assert "--dependency=afterany:101" in submitted and f"{TAYLOR_GREEN} {outdir}" in submitted
    second = subprocess.run(argv, capture_output=True, text=True, cwd=REPO, timeout=240,
                            env=environment({**env, "MPISPH_JOB_NUMBER": "2"}))
    assert second.returncode == 0, second.stdout + second.stderr
    assert "--restart latest" in second.stdout and "the case is finished" in second.stdout
    assert 3 <= step < 2000                        # stopped mid-run, then finished
    assert diagnostics_steps(outdir) == list(range(1, 2001))
    assert len(open(tmp_path / "submitted").read().splitlines()) == 1   # no resubmission


# -- no lost data ------------------------------------------------------------------

@pytest.mark.serial
def test_kill_9_during_a_checkpoint_write_leaves_the_previous_one(tmp_path, comm):
    outdir = str(tmp_path / "run")
    settings = [*SMALL, "--set", "particles.spacing=0.1", "--set", "time.max_steps=30"]
    killed = run(2, TAYLOR_GREEN, "-o", outdir, *settings,
                 env={checkpoint.INJECT_KILL: "2"})       # during the 2nd write, step 20
    assert killed.returncode != 0
    directory = os.path.join(outdir, "checkpoints")
    assert sorted(os.listdir(directory)) == ["step_0000010.h5", "step_0000020.h5.tmp"]
    previous = checkpoint.Checkpoint.open(comm, os.path.join(directory, "step_0000010.h5"))
    assert previous.step == 10 and previous.attrs["n_global"] == 100
    finish = run(2, TAYLOR_GREEN, "-o", outdir, *settings, "--restart", "latest")
    assert finish.returncode == 0, finish.stderr
    assert "step 10" in finish.stdout
    assert sorted(os.listdir(directory)) == ["step_0000010.h5", "step_0000020.h5",
                                             "step_0000030.h5"]
    assert diagnostics_steps(outdir) == list(range(1, 31))


@pytest.mark.serial
@pytest.mark.parametrize("ranks,obstacle,reason", [
    (2, "full", "No space left on device"),           # the .tmp is a link to /dev/full
    (1, "directory", "Is a directory"),               # the .tmp cannot be created
])
def test_a_full_disk_ends_with_exit_4_and_the_previous_checkpoint_intact(tmp_path, comm, ranks,
                                                                          obstacle, reason):
    outdir = tmp_path / "run"
    directory = outdir / "checkpoints"
    directory.mkdir(parents=True)
    tmp = directory / "step_0000020.h5.tmp"
    if obstacle == "full":
        tmp.symlink_to("/dev/full")
    else:
        tmp.mkdir()
    result = run(ranks, TAYLOR_GREEN, "-o", str(outdir), *SMALL, "--set", "particles.spacing=0.1",
                 "--set", "time.max_steps=30")
    assert result.returncode == 4
    errors = [line for line in result.stderr.splitlines() if line.startswith("mpisph:")]
    assert errors == [f"mpisph: error: {directory}/step_0000020.h5: cannot write checkpoint: "
                      f"{reason}; the previous checkpoint {directory}/step_0000010.h5 is intact"]
    assert checkpoint.Checkpoint.open(comm, str(directory / "step_0000010.h5")).step == 10
    assert not (directory / "step_0000020.h5").exists()


# -- damaged checkpoints -----------------------------------------------------------------

def _delete_attr(name):
    return lambda h5file: h5file.attrs.__delitem__(name)


def _set_row(name, row, column, value):
    def damage(h5file):
        h5file[name][row, column] = value
    return damage


def _cut_rows(name, rows):
    def damage(h5file):
        kept = h5file[name][:rows]
        del h5file[name]
        h5file[name] = kept
    return damage


def _set_attr(name, value):
    return lambda h5file: h5file.attrs.__setitem__(name, value)


# what a bug-bash did to checkpoints with h5py (each was an internal error, exit 1)
DAMAGES = [
    (_delete_attr("case_raw"), r"attribute 'case_raw' is missing"),
    (lambda h5file: h5file.__delitem__("case_text"), r"dataset 'case_text' is missing"),
    (_set_attr("case_raw", "{not json"),
     r"attribute 'case_raw' is not valid JSON \(Expecting property name"),
    (_set_attr("step", "four"), r"attribute 'step' is 'four', not of type int"),
    (_cut_rows("particles/x", 50), r"dataset 'particles/x' has 50 rows, not n_global = 100"),
    (_set_row("particles/x", 7, 0, np.nan),
     r"particles/x holds NaN or inf \(row 7, particle id \d+\)"),
    (_set_row("particles/v", 3, 1, np.inf),
     r"particles/v holds NaN or inf \(row 3, particle id \d+\)"),
]


def _damaged_copy(comm, source: str, directory: str, damage) -> str:
    """A copy of checkpoint ``source`` in ``directory``/checkpoints, damaged (rank 0)."""
    h5py = checkpoint._import_h5py()
    path = os.path.join(directory, "checkpoints", os.path.basename(source))
    if comm.rank == 0:
        os.makedirs(os.path.dirname(path))
        shutil.copy(source, path)
        with h5py.File(path, "a") as h5file:
            damage(h5file)
    comm.barrier()
    return path


@pytest.mark.mpi3
def test_a_damaged_checkpoint_is_refused_on_every_rank_before_the_restart_writes(
        comm, mpi_tmp_path):
    """Missing or malformed attributes and datasets, particle datasets of another length,
    a NaN or inf position or velocity: OutputError (exit 4) naming the file and the
    damage, on every rank, and the run directory left as it was."""
    case = load_case(TAYLOR_GREEN, ["particles.spacing=0.1", "time.max_steps=4",
                                    "checkpoint.every=4"])
    _run_in_process(comm, f"{mpi_tmp_path}/run", case)
    source = checkpoint.checkpoint_path(f"{mpi_tmp_path}/run", 4)
    for k, (damage, reason) in enumerate(DAMAGES):
        directory = f"{mpi_tmp_path}/damaged{k}"
        path = _damaged_copy(comm, source, directory, damage)
        with pytest.raises(OutputError, match=f"^{re.escape(path)}: cannot read checkpoint: "
                                              f"{reason}") as info:
            _run_in_process(comm, directory, case, restart=checkpoint.Checkpoint.open(comm, path))
        assert info.value.exit_code == 4 and info.value.collective
        assert os.listdir(directory) == ["checkpoints"]    # nothing written, nothing trimmed


@pytest.mark.mpi3
def test_a_restart_needing_interface_state_the_checkpoint_lacks_is_refused(comm, mpi_tmp_path):
    """An interface's M_P and N_P(0) (eq. 25) missing from the checkpoint: the damaged
    file is an OutputError, a case adding an [interface] the run had not a CaseError,
    both found by check_case, before the restart touches OUTDIR (restore's KeyError was
    raised after the outputs of later steps were trimmed)."""
    settings = ["particles.spacing=0.1", "time.max_steps=1", "checkpoint.every=1"]
    with_interface = load_case(REVERSED_VORTEX, settings)
    text = re.sub(r"\[interface\].*?\n\n", "", open(REVERSED_VORTEX).read(), flags=re.S)
    without = parse_case(text, REVERSED_VORTEX, settings)
    _run_in_process(comm, f"{mpi_tmp_path}/plain", without)
    plain = checkpoint.Checkpoint.open(comm, checkpoint.checkpoint_path(f"{mpi_tmp_path}/plain", 1))
    with pytest.raises(CaseError, match="the case defines an interface, the checkpoint's run "
                                        "had none"):
        plain.check_case(with_interface)
    _run_in_process(comm, f"{mpi_tmp_path}/run", with_interface)
    path = _damaged_copy(comm, checkpoint.checkpoint_path(f"{mpi_tmp_path}/run", 1),
                         f"{mpi_tmp_path}/damaged",
                         lambda h5file: h5file.__delitem__("interface/total_mass"))
    with pytest.raises(OutputError, match=f"^{re.escape(path)}: cannot read checkpoint: "
                                          "dataset 'interface/total_mass' is missing$"):
        checkpoint.Checkpoint.open(comm, path).check_case(with_interface)


@pytest.mark.serial
def test_a_damaged_checkpoint_ends_the_restart_and_its_check_with_exit_4(tmp_path, comm):
    outdir = str(tmp_path / "run")
    assert run(0, TAYLOR_GREEN, "-o", outdir, "--set", "particles.spacing=0.1",
               "--set", "time.max_steps=4", "--set", "checkpoint.every=4").returncode == 0
    source = checkpoint.checkpoint_path(outdir, 4)
    for k, (damage, reason) in enumerate([DAMAGES[2], DAMAGES[5]]):
        path = _damaged_copy(comm, source, str(tmp_path / f"damaged{k}"), damage)
        for check in ([], ["--check"]):
            result = run(0, "--restart", path, *check)
            assert result.returncode == 4, result.stderr
            errors = [line for line in result.stderr.splitlines() if line.startswith("mpisph:")]
            assert len(errors) == 1 and re.fullmatch(
                f"mpisph: error: {re.escape(path)}: cannot read checkpoint: {reason}.*",
                errors[0]), result.stderr
            assert "Traceback" not in result.stderr


# -- the output directory of a restart ----------------------------------------------------

def _files(directory: str) -> list[tuple[str, int, int]]:
    """Every file under ``directory`` with its size and modification time."""
    return sorted((os.path.relpath(os.path.join(root, name), directory),
                   os.stat(os.path.join(root, name)).st_size,
                   os.stat(os.path.join(root, name)).st_mtime_ns)
                  for root, _, names in os.walk(directory) for name in names)


@pytest.mark.serial
def test_a_restart_into_a_directory_holding_another_run_is_refused(tmp_path):
    """--restart FILE -o OUTDIR where OUTDIR holds another run: refused with exit 4 (by
    --check too) and OUTDIR left as it was, instead of the other run's rows 1-3 followed
    by the restart's 5-8; an empty OUTDIR or the checkpoint's own one takes the restart."""
    source, other, empty = (str(tmp_path / name) for name in ("source", "other", "empty"))
    quick = ["--set", "particles.spacing=0.1"]
    assert run(0, TAYLOR_GREEN, "-o", source, *quick, "--set", "time.max_steps=4",
               "--set", "checkpoint.every=2").returncode == 0
    assert run(0, TAYLOR_GREEN, "-o", other, *quick, "--set", "time.max_steps=3").returncode == 0
    ckpt = checkpoint.checkpoint_path(source, 4)
    before = _files(other)
    for check in ([], ["--check"]):
        refused = run(0, "--restart", ckpt, "-o", other, "--set", "time.max_steps=8", *check)
        assert refused.returncode == 4, refused.stderr
        assert [line for line in refused.stderr.splitlines() if line.startswith("mpisph:")] == [
            f"mpisph: error: {other}: already holds a run other than the checkpoint's "
            f"({source}); restart into {source} (leave out -o) or into a new or empty directory"]
        assert _files(other) == before
    os.mkdir(empty)
    assert run(0, "--restart", ckpt, "-o", empty, "--set", "time.max_steps=8").returncode == 0
    assert diagnostics_steps(empty) == [5, 6, 7, 8]
    # the checkpoint's own run directory, spelt another way
    own = run(0, "--restart", ckpt, "-o", os.path.relpath(source, REPO),
              "--set", "time.max_steps=6")
    assert own.returncode == 0, own.stderr
    assert diagnostics_steps(source) == list(range(1, 7))


# -- the command line ------------------------------------------------------------------

def test_restart_arguments():
    args = parse_arguments(["case.toml", "--restart", "latest", "-o", "out/x"])
    assert (args.case, args.restart, args.output) == ("case.toml", "latest", "out/x")
    assert parse_arguments(["--restart=out/x/checkpoints/step_0000010.h5"]).case is None
    for argv, fragment in [(["case.toml", "--restart", "latest", "--overwrite"], "give one"),
                           (["--restart", "latest"], "needs the case file or -o"),
                           (["case.toml", "--restart"], "needs a checkpoint file")]:
        with pytest.raises(CaseError, match=fragment):
            parse_arguments(argv)


def test_resolve_names_the_newest_checkpoint_or_fails_in_one_line(tmp_path):
    with pytest.raises(CaseError, match="no checkpoint in"):
        checkpoint.resolve("latest", str(tmp_path))
    (tmp_path / "checkpoints").mkdir()
    for name in ("step_0000009.h5", "step_0000010.h5", "step_0000011.h5.tmp"):
        (tmp_path / "checkpoints" / name).write_bytes(b"")
    assert checkpoint.resolve("latest", str(tmp_path)).endswith("step_0000010.h5")
    with pytest.raises(CaseError, match="no such checkpoint file"):
        checkpoint.resolve(str(tmp_path / "missing.h5"), str(tmp_path))


@pytest.mark.serial
def test_a_file_that_is_no_checkpoint_is_refused(tmp_path, comm):
    path = tmp_path / "junk.h5"
    path.write_bytes(b"not hdf5")
    with pytest.raises(OutputError, match="cannot read checkpoint"):
        checkpoint.Checkpoint.open(comm, str(path))


@pytest.mark.mpi3
def test_a_restart_under_another_time_step_is_refused(comm, mpi_tmp_path):
    """A fixed step's time is step x dt and its step count end / dt, from step 0: a
    restart with another time.dt made the time jump (t = 0.075 at step 30, then 0.155)
    or run backwards (adaptive to fixed).  Refused before the restart touches OUTDIR."""
    common = ["particles.spacing=0.1", "checkpoint.every=3", "output.every=3"]
    _run_in_process(comm, mpi_tmp_path, load_case(TAYLOR_GREEN, [*common, "time.max_steps=6"]))
    ckpt = checkpoint.Checkpoint.open(comm, checkpoint.checkpoint_path(mpi_tmp_path, 3))
    ckpt.check_case(load_case(TAYLOR_GREEN, [*common, "time.max_steps=9"]))   # the same step
    doubled = load_case(TAYLOR_GREEN, [*common, "time.dt=0.005", "time.max_steps=9"])
    with pytest.raises(CaseError, match=r"time\.dt \(0\.005\) differs from the checkpoint's "
                                        r"\(0\.0025\)") as info:
        ckpt.check_case(doubled)
    assert info.value.exit_code == 2


@pytest.mark.mpi3
def test_a_restart_writing_other_diagnostics_columns_is_refused_before_the_trim(comm, mpi_tmp_path):
    """The implicit viscous step adds a diagnostics column: a restart under it was refused
    only when the diagnostics were opened, after the trim had removed the finished
    run's summary.json and the later snapshots and checkpoints.  Now it is refused
    first (exit 2), the run as it was."""
    common = ["particles.spacing=0.1", "checkpoint.every=3", "output.every=3",
              "time.max_steps=6"]
    _run_in_process(comm, mpi_tmp_path, load_case(TAYLOR_GREEN, common))
    before = sorted(os.listdir(mpi_tmp_path)), sorted(os.listdir(f"{mpi_tmp_path}/snapshots"))
    ckpt = checkpoint.Checkpoint.open(comm, checkpoint.checkpoint_path(mpi_tmp_path, 3))
    implicit = load_case(TAYLOR_GREEN, [*common, 'viscosity.scheme="implicit"'])
    ckpt.check_case(implicit)   # the particles could continue; the diagnostics could not
    with pytest.raises(CaseError, match="viscous_iterations") as info:
        _run_in_process(comm, mpi_tmp_path, implicit, restart=ckpt)
    assert info.value.exit_code == 2
    comm.barrier()
    assert (sorted(os.listdir(mpi_tmp_path)), sorted(os.listdir(f"{mpi_tmp_path}/snapshots"))) == before
    assert "summary.json" in before[0]
