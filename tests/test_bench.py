"""The benchmark runs and reports what it promises; the phase timers add up.

Smoke tests on tiny cases: no timing is asserted, only the report's shape
(keys, counts, phase shares summing to 1) and the timers' bookkeeping.
"""
import json
import os
import subprocess

import numpy as np
import pytest

from conftest import COMM, PETSc, PYTHON, REPO
from mpisph import bench
from mpisph.case import load_case
from mpisph.errors import CaseError
from mpisph.timing import OTHER, PHASES, Timers

RESULT_KEYS = {"particles", "ranks", "seconds_per_step", "particle_steps_per_second_per_rank",
               "phase_seconds_per_step", "phase_fractions", "ksp_iterations_per_step",
               "peak_rss_bytes_per_particle"}


@pytest.mark.parametrize("dim, n_target, n_expected", [(2, 400, 400), (3, 512, 512),
                                                      (bench.TWO_PHASE, 800, 800)])
def test_benchmark_reports_every_key_and_phase_shares_sum_to_one(dim, n_target, n_expected):
    report = bench.run_benchmark(COMM, PETSc, {dim: [n_target]}, steps=2, out=None, warmup=2)
    assert report["ranks"] == COMM.size
    assert report["blas_threads"] in (None, 1)   # _deps.one_thread_per_rank
    (result,) = report["results"]
    assert RESULT_KEYS <= set(result)
    assert result["particles"] == n_expected
    assert result["ranks"] == COMM.size
    assert result["steps"] == 2 and result["warmup_steps"] == 2
    # each measured step's time: they add up to the run's (the slowest rank's, each)
    assert len(result["step_seconds"]) == 2 and min(result["step_seconds"]) > 0
    assert 0 <= result["amg_setups"] <= 2
    assert sum(result["step_seconds"]) >= 2 * result["seconds_per_step"] * (1 - 1e-12)
    assert set(result["phase_fractions"]) == set(PHASES) | {OTHER}
    for shares in ("phase_fractions", "phase_cpu_fractions"):
        assert set(result[shares]) == set(PHASES) | {OTHER}
        assert sum(result[shares].values()) == pytest.approx(1.0, abs=1e-9)
        assert all(f >= 0 for f in result[shares].values())
    assert result["seconds_per_step"] > 0
    assert result["ksp_iterations_per_step"] >= 1
    assert result["peak_rss_bytes_per_particle"] > 0
    json.dumps(report)          # the report is what --json writes


def test_overrides_reach_every_run_and_time_the_viscous_solve():
    """``--set`` items go to each run's case: the implicit viscous step's solve then has a
    time of its own (phase viscous_solve), which the explicit run's is not."""
    shares = {}
    for scheme in ("explicit", "implicit"):
        report = bench.run_benchmark(COMM, PETSc, {2: [400]}, steps=1, out=None, warmup=1,
                                     overrides=(f"viscosity.scheme={scheme}",))
        shares[scheme] = report["results"][0]["phase_fractions"]["viscous_solve"]
    assert shares["explicit"] == 0.0 < shares["implicit"]
    args, _ = bench.parse_arguments(["--set", "viscosity.scheme=implicit", "--set", "a.b=1"])
    assert args.set == ["viscosity.scheme=implicit", "a.b=1"]


def test_a_run_is_its_warm_up_and_its_measured_steps():
    """``--warmup K --steps S`` stops the case after K + S steps, and its dt-fixed end
    moves out of the way when K + S steps would pass it."""
    base = load_case(str(bench.CASE_FILES[2]))
    assert f"time.max_steps={bench.WARMUP_STEPS + 5}" in bench.run_overrides(base, 5)
    assert "time.max_steps=5" in bench.run_overrides(base, 2, warmup=3)
    long = bench.run_overrides(base, 10, warmup=bench.WARMUP_STEPS + 400)
    case = load_case(str(bench.CASE_FILES[2]), long)
    assert case.time.end > case.time.dt * (bench.WARMUP_STEPS + 410)
    args, _ = bench.parse_arguments(["--warmup", "7"])
    assert args.warmup == 7 and bench.parse_arguments([])[0].warmup == bench.WARMUP_STEPS
    # the measured window holds whole set-up cycles: a reordering, then its set-ups
    from mpisph.simulation import REORDER_EVERY
    assert bench.parse_arguments([])[0].steps == bench.MEASURED_STEPS
    assert bench.MEASURED_STEPS % REORDER_EVERY == 0


def test_tiled_lattice_keeps_the_spacing_and_tiles_the_box():
    base = load_case(str(bench.CASE_FILES[2]))
    overrides, layout = bench.tiled_lattice(base, 1e5)
    case = load_case(str(bench.CASE_FILES[2]), overrides)
    per_axis = np.rint(case.box.length / case.particles.spacing)
    assert layout["tiles"] == 6                      # 316 particles of ~0.019 per axis
    assert np.all(per_axis == 316)
    assert abs(case.particles.spacing / base.particles.spacing - 1) < 0.1


def test_timers_are_exclusive_and_add_up_to_the_wall_time():
    timers = Timers(COMM)
    timers.track_cpu()
    timers.step_marks = []
    timers.mark_step()
    with timers.phase("operators"):
        with timers.phase("halo_exchange"):
            pass
        sum(range(20000))
    timers.mark_step()
    wall, seconds = timers.window(0, 1)
    assert set(seconds) == set(PHASES) | {OTHER}
    assert seconds["operators"] > 0 and seconds["halo_exchange"] >= 0
    assert sum(seconds.values()) == pytest.approx(wall, rel=1e-9)
    cpu, cpu_seconds = timers.cpu_window(0, 1)
    assert set(cpu_seconds) == set(seconds)
    assert sum(cpu_seconds.values()) == pytest.approx(cpu, rel=1e-9)
    with pytest.raises(RuntimeError, match="inside a timing phase"):
        with timers.phase("shifting"):
            timers.track_faults()


def test_timers_count_the_page_faults_of_the_phase_that_touches_fresh_memory():
    """track_faults: a phase that touches every page of a new mapping counts (about) its
    pages; the phases and ``other`` add up to the window's total."""
    import mmap
    timers = Timers(COMM)
    timers.track_faults()
    timers.step_marks = []
    timers.mark_step()
    pages = 2048
    with timers.phase("shifting"):
        region = mmap.mmap(-1, pages * mmap.PAGESIZE)
        if hasattr(mmap, "MADV_NOHUGEPAGE"):   # where THP is "always": pages of 4 kB
            region.madvise(mmap.MADV_NOHUGEPAGE)
        memory = np.frombuffer(region, dtype=np.uint8)
        memory[::mmap.PAGESIZE] = 1
    with timers.phase("operators"):
        pass
    timers.mark_step()
    total, per_phase = timers.faults_window(0, 1)
    assert set(per_phase) == set(PHASES) | {OTHER}
    assert pages <= per_phase["shifting"] <= pages + 200
    assert per_phase["operators"] < 50
    assert sum(per_phase.values()) == total
    del memory
    region.close()
    with pytest.raises(ValueError, match="unknown timing phase"):
        timers.phase("pressure")


def test_summary_has_the_time_breakdown(mpi_tmp_path):
    from mpisph.simulation import Simulation
    case = load_case(str(bench.CASE_FILES[2]), ["particles.spacing=0.05", "time.max_steps=2"])
    with open(os.devnull, "w") as quiet, \
            Simulation(COMM, case, mpi_tmp_path, PETSc, overwrite=True, out=quiet) as sim:
        summary = sim.run()
    breakdown = summary["time_breakdown"]
    assert set(breakdown) == set(PHASES) | {OTHER}
    assert breakdown["ksp_solve"] > 0 and breakdown["output"] > 0
    # each entry is the maximum over ranks: together at least the wall time
    assert sum(breakdown.values()) >= summary["wall_seconds"] * (1 - 1e-9)


def test_per_rank_sizes_grow_with_the_rank_count():
    """--per-rank: a size is particles a rank, the lattice the nearest square to size x ranks."""
    report = bench.run_benchmark(COMM, PETSc, {2: [200]}, steps=1, out=None, per_rank=True,
                                 warmup=1)
    (result,) = report["results"]
    assert result["particles"] == round((200 * COMM.size) ** 0.5) ** 2
    assert result["particles_per_rank_target"] == 200
    strong = bench.run_benchmark(COMM, PETSc, {2: [200]}, steps=1, out=None,
                                 warmup=1)["results"][0]
    assert strong["particles"] == 196 and strong["particles_per_rank_target"] is None


def _result(ranks, particles, seconds, per_rank=None):
    shares = {k: 0.0 for k in bench.PHASE_COLUMNS}
    shares["halo_exchange"] = 0.1
    return {"case": "taylor_green", "particles": particles, "ranks": ranks,
            "seconds_per_step": seconds, "cpu_seconds_per_step": seconds,
            "particle_steps_per_second_per_rank": particles / seconds / ranks,
            "phase_fractions": shares, "ksp_iterations_per_step": 5.0,
            "particles_per_rank_target": per_rank}


def test_scaling_report_strong_and_weak_efficiencies(tmp_path):
    """Strong: T1 / (R T_R) of one N; weak: the rate a rank over one rank's; the fastest
    of repeated files kept."""
    runs = [_result(1, 1000, 1.0), _result(2, 1000, 0.625), _result(2, 1000, 0.8),
            _result(1, 500, 0.5, per_rank=500), _result(4, 1936, 0.55, per_rank=500)]
    paths = []
    for k, r in enumerate(runs):
        paths.append(str(tmp_path / f"{k}.json"))
        with open(paths[-1], "w") as stream:
            json.dump({"results": [r]}, stream)
    table = bench.scaling_report(paths)
    assert "| taylor_green | 1000 | 2 | 0.625 | 0.625 | 800 | 0.80 | 0.80 | 10.0 % | 5.0 |" in table
    # weak: 1936 / 4 / 0.55 = 880 a rank against 1000: 0.88
    assert "| taylor_green | 1936 (484) | 4 | 0.550 | 0.550 | 880 | 0.88 | 0.88 |" in table
    assert table.index("| 1000 | 2 |") < table.index("weak scaling") < table.index("| 1936 (484) |")


@pytest.mark.serial
def test_slurm_scaling_job_runs_every_rank_count_and_reports(tmp_path):
    """runs/slurm/scaling.sbatch with a stand-in srun (mpirun -n N): strong and weak runs
    on 1 and 2 ranks, then both tables in OUTDIR/scaling.md."""
    from conftest import MPI_ENV
    bin_dir = tmp_path / "bin"
    bin_dir.mkdir()
    srun = bin_dir / "srun"
    srun.write_text('#!/bin/sh\n[ "$1" = -n ] || exit 9\nn=$2; shift 2\nexec mpirun -n "$n" "$@"\n')
    srun.chmod(0o755)
    out = tmp_path / "scaling"
    env = dict(os.environ, **MPI_ENV, PATH=f"{bin_dir}:{os.environ['PATH']}", SLURM_NTASKS="2",
               SLURM_JOB_ID="7", SLURM_SUBMIT_DIR=REPO, MPISPH_PYTHON=PYTHON,
               STRONG_SIZE="900", WEAK_SIZE="400", STEPS="1", REPEAT="1")
    job = subprocess.run(["bash", os.path.join(REPO, "runs", "slurm", "scaling.sbatch"), str(out)],
                         cwd=REPO, capture_output=True, text=True, timeout=300, env=env)
    assert job.returncode == 0, job.stdout + job.stderr
    assert sorted(os.listdir(out)) == ["scaling.md", "strong_np1_round1.json",
                                       "strong_np2_round1.json", "weak_np1_round1.json",
                                       "weak_np2_round1.json"]
    table = (out / "scaling.md").read_text()
    assert "| taylor_green | 900 | 1 |" in table and "| taylor_green | 900 | 2 |" in table
    assert "| taylor_green | 400 (400) | 1 |" in table and "| taylor_green | 784 (392) | 2 |" in table
    # a rank count above the job's tasks is refused before any run
    wrong = subprocess.run(["bash", os.path.join(REPO, "runs", "slurm", "scaling.sbatch"),
                            str(tmp_path / "x")], cwd=REPO, capture_output=True, text=True,
                           timeout=60, env=dict(env, RANKS="1 4"))
    assert wrong.returncode == 2 and "asks for 4 ranks, the job has 2 tasks" in wrong.stderr
    assert not (tmp_path / "x").exists()


@pytest.mark.serial
def test_command_line_writes_json_and_scaling_report(tmp_path):
    out = tmp_path / "bench.json"
    # a set-up in every measured step (none is reused).  Whether a step of 400 particles
    # faults any fresh page is the allocator's accident (the step keeps its arrays
    # mapped; session 30 measured 0 in five runs, the code before it 0-1): the counting
    # itself is test_timers_count_the_page_faults_of_the_phase_that_touches_fresh_memory's
    done = subprocess.run([PYTHON, "-m", "mpisph.bench", "--sizes", "400", "--dim", "2",
                           "--steps", "3", "--json", str(out),
                           "--set", "solver.options.mpisph_pc_reuse=0"],
                          cwd=REPO, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    assert "taylor_green" in done.stdout
    report = json.loads(out.read_text())
    assert report["results"][0]["particles"] == 400
    assert report["results"][0]["warmup_steps"] == bench.WARMUP_STEPS > 1
    # the printed row has the JSON's faults a step, after the memory per particle
    header, row = (line.split() for line in done.stdout.splitlines()
                   if line.startswith(("case", "taylor_green")))
    assert header[header.index("faults/step") - 1] == "B/particle"
    faults = report["results"][0]["minor_faults_per_step"]
    assert faults >= 0 and row[8] == f"{faults:.0f}"
    assert set(report["results"][0]["phase_minor_faults_per_step"]) >= {"amg_setup", "ksp_solve"}
    table = subprocess.run([PYTHON, "-m", "mpisph.bench", "--scaling-report", str(out)],
                           cwd=REPO, capture_output=True, text=True, timeout=60)
    assert table.returncode == 0, table.stderr
    assert "| taylor_green | 400 | 1 |" in table.stdout


@pytest.mark.serial
def test_freed_memory_goes_back_to_the_os(monkeypatch):
    """Loading PETSc (SuperLU_DIST) stops glibc from returning freed memory;
    ``init_petsc`` restores it, unless MPISPH_RELEASE_MEMORY=0."""
    import numpy as np
    from mpisph import _deps

    def resident() -> int:
        with open("/proc/self/statm") as stream:
            return int(stream.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")

    def freed_after(megabytes: int) -> int:
        block = np.ones(megabytes << 17)       # 8-byte ones: megabytes MiB, all touched
        before = resident()
        del block
        return before - resident()

    monkeypatch.setenv(_deps.RELEASE_MEMORY_VARIABLE, "0")
    assert _deps.release_freed_memory() is False
    monkeypatch.delenv(_deps.RELEASE_MEMORY_VARIABLE)
    assert _deps.release_freed_memory() is True
    assert freed_after(200) > 150 << 20


def test_petsc_options_pass_through_including_help():
    """PETSc's single-dash options, -help among them, reach PETSc in their order."""
    args, petsc = bench.parse_arguments(["--sizes", "1e4", "-help", "-pc_type", "hypre",
                                         "-log_view"])
    assert args.sizes == [1e4]
    assert petsc == ["-help", "-pc_type", "hypre", "-log_view"]
    with pytest.raises(CaseError, match="unknown option --no-such-option"):
        bench.parse_arguments(["--no-such-option"])


def _bench(*args, ranks=None):
    from conftest import MPI_ENV
    launch = ["mpirun", "-n", str(ranks)] if ranks else []
    return subprocess.run([*launch, PYTHON, "-m", "mpisph.bench", *args], cwd=REPO,
                          capture_output=True, text=True, timeout=120,
                          env=dict(os.environ, **MPI_ENV))


BAD_BENCH_ARGS = [
    (["--sizes", "10", "--steps", "1"], 2, "--sizes 10: no taylor_green case of 10 particles "
     "(particles.spacing and domain.upper are set from the size): key 'particles.spacing'"),
    (["--sizes", "1e99"], 2, "--sizes 1e+99: no taylor_green case"),
    (["--sizes", "400", "--set", "time.foo=1"], 2, "--set: unknown key 'time.foo'"),
    (["--set", "bad"], 2, "--set 'bad': expected KEY=VALUE"),
    (["--steps", "0"], 2, "--steps, --warmup and --repeat must be at least 1"),
    (["--warmup", "0"], 2, "--steps, --warmup and --repeat must be at least 1"),
    (["--scaling-report", "nope.json"], 4, "nope.json: cannot read benchmark results: No such file"),
    (["--scaling-report", "NORESULTS"], 4, "cannot read benchmark results: no 'results' list"),
    (["--scaling-report", "NOTJSON"], 4, "cannot read benchmark results: not JSON"),
    (["--sizes", "400", "--steps", "1", "--json", "/nonexistent/x.json"], 4,
     "/nonexistent/x.json: cannot write --json results: no directory /nonexistent"),
]


@pytest.mark.serial
@pytest.mark.parametrize("args,code,fragment", BAD_BENCH_ARGS,
                         ids=[" ".join(a[0]) for a in BAD_BENCH_ARGS])
def test_bad_benchmark_arguments_end_with_one_line_before_any_run(tmp_path, args, code, fragment):
    """Bad sizes, keys and files: one line ``mpisph.bench: error:``, mpisph's exit code
    (2 usage/case, 4 files), and before the first run (no table: an unwritable --json
    used to be found after the whole benchmark)."""
    (tmp_path / "NORESULTS").write_text('{"benchmark": "mpisph.bench"}\n')
    (tmp_path / "NOTJSON").write_text("case ranks particles\n")
    args = [str(tmp_path / a) if a in ("NORESULTS", "NOTJSON", "nope.json") else a for a in args]
    result = _bench(*args)
    assert result.returncode == code, result.stderr
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("mpisph.bench: error: "), result.stderr
    assert fragment in lines[0], lines[0]
    assert "ranks" not in result.stdout          # no run started: not even the table header


@pytest.mark.serial
def test_bad_benchmark_size_on_two_ranks_is_one_line_without_mpi_abort():
    result = _bench("--sizes", "10", "--steps", "1", ranks=2)
    assert result.returncode == 2, result.stderr
    errors = [line for line in result.stderr.splitlines() if "error" in line.lower()]
    assert len(errors) == 1 and errors[0].startswith("mpisph.bench: error: --sizes 10:"), \
        result.stderr
    assert "MPI_ABORT" not in result.stderr and "ORTE_ERROR_LOG" not in result.stderr


def test_size_check_takes_the_runs_own_stop():
    """A fixed time.dt that does not divide the case's time.end is valid for the
    benchmark, whose runs stop at time.max_steps (the check loads them as measured);
    an unknown key is still refused before any run."""
    bench.check_sizes({2: [1000]}, steps=2, ranks=1, overrides=("time.dt=0.003",))
    with pytest.raises(CaseError, match="unknown key 'time.foo'"):
        bench.check_sizes({2: [1000]}, steps=2, ranks=1, overrides=("time.foo=1",))


@pytest.mark.serial
def test_bench_ab_runs_option_sets_in_turn_and_names_a_refused_one():
    """runs/bench_ab.py: each round runs every option set once, every other round in
    the reverse order, the table keeps each set's fastest; a set the benchmark refuses
    ends it with one line naming that set."""
    script = os.path.join(REPO, "runs", "bench_ab.py")
    done = subprocess.run([PYTHON, script, "--rounds", "2", "--sizes", "400", "--steps", "1",
                           "--", "", "-pc_hypre_boomeramg_coarsen_type Falgout"],
                          capture_output=True, text=True, cwd=REPO, timeout=300)
    assert done.returncode == 0, done.stderr
    lines = done.stdout.splitlines()
    rounds = [line.split()[1:3] for line in lines if line.startswith("round ")]
    assert rounds == [["1", "defaults"], ["1", "-pc_hypre_boomeramg_coarsen_type"],
                      ["2", "-pc_hypre_boomeramg_coarsen_type"], ["2", "defaults"]]
    summary = lines[lines.index("N = 400, 1 rank(s), the fastest of 2 rounds:") + 1:]
    assert [line.split()[0] for line in summary] == ["defaults", "-pc_hypre_boomeramg_coarsen_type"]
    assert all(" its " in line and " amg " in line for line in summary)
    refused = subprocess.run([PYTHON, script, "--rounds", "1", "--sizes", "400", "--steps", "1",
                              "--", "-ksp_type nosuchtype"],
                             capture_output=True, text=True, cwd=REPO, timeout=300)
    assert refused.returncode != 0
    (line,) = refused.stderr.strip().splitlines()
    assert line.startswith("bench_ab: -ksp_type nosuchtype: mpisph.bench: error:"), line


FAKE_PYSPH = """#!/bin/sh
# a stand-in for PySPH's pysph command: its lines that runs/pysph_comparison.py reads
case "$*" in
  *"--scheme isph"*) echo "Taylor green vortex problem :: nfluid = 10000, dt = 0.00125";
                     echo "Run took: 20.0 secs" ;;
  *"--scheme wcsph"*) echo "Taylor green vortex problem :: nfluid = 10000, dt = 0.000227";
                      echo "Run took: 10.0 secs" ;;
esac
"""


@pytest.mark.serial
def test_pysph_comparison_times_mpisph_past_its_warm_up_and_names_a_failed_pysph(tmp_path):
    """runs/pysph_comparison.py: PySPH's seconds a step from its "Run took" over its
    steps, mpisph's from the benchmark's measured steps (past the warm-up); the table's
    ratios are those of simulated time a second; the explicit step's dt is PySPH ISPH's,
    and the output says where it is not.  A PySPH that fails ends it with one line naming
    the scheme and the size."""
    fake = tmp_path / "pysph"
    fake.write_text(FAKE_PYSPH)
    fake.chmod(0o755)
    script = os.path.join(REPO, "runs", "pysph_comparison.py")
    done = subprocess.run([PYTHON, script, "--pysph", str(fake), "--sizes", "1e4",
                           "--rounds", "1", "--warmup", "2", "--steps", "2"],
                          capture_output=True, text=True, cwd=REPO, timeout=300)
    assert done.returncode == 0, done.stderr
    rows = {line.strip("| ").split(" | ")[1]: line.strip("| ").split(" | ")
            for line in done.stdout.splitlines()
            if line.startswith("| 10,000 |")}
    assert set(rows) == {"PySPH `isph`", "PySPH `wcsph`", "mpisph, explicit (the paper's)",
                         "mpisph, implicit viscosity"}
    isph, wcsph = rows["PySPH `isph`"], rows["PySPH `wcsph`"]
    assert isph[3] == "0.1" and wcsph[3] == "0.02"          # 20 s / 200 steps, 10 s / 500
    assert isph[6] == "1.00" and wcsph[7] == "1.00"
    # simulated time a second: 0.00125 / 0.1 against 0.000227 / 0.02
    assert float(isph[7]) == pytest.approx(0.0125 / 0.01135, abs=0.006)
    explicit = rows["mpisph, explicit (the paper's)"]
    assert explicit[2] == "0.125" and 0.0 < float(explicit[3]) < 10.0
    # the explicit step is PySPH's ISPH one (from the case's nu), said where it is not
    assert "is not mpisph's explicit" not in done.stdout
    other = tmp_path / "other"
    other.write_text(FAKE_PYSPH.replace("dt = 0.00125", "dt = 0.001"))
    other.chmod(0o755)
    differing = subprocess.run([PYTHON, script, "--pysph", str(other), "--sizes", "1e4",
                                "--rounds", "1", "--warmup", "2", "--steps", "2"],
                               capture_output=True, text=True, cwd=REPO, timeout=300)
    assert ("# N = 10000: PySPH's ISPH dt 0.001 is not mpisph's explicit 0.00125"
            in differing.stdout), differing.stdout
    failing = tmp_path / "failing"
    failing.write_text("#!/bin/sh\necho 'ImportError: no compyle' >&2\nexit 1\n")
    failing.chmod(0o755)
    failed = subprocess.run([PYTHON, script, "--pysph", str(failing), "--sizes", "1e4",
                             "--rounds", "1"], capture_output=True, text=True, cwd=REPO,
                            timeout=60)
    assert failed.returncode != 0
    (line,) = failed.stderr.strip().splitlines()
    assert line == ("pysph_comparison: PySPH isph at nx = 100 failed: ImportError: no compyle"), line
