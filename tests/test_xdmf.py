"""particles.xdmf, read back with a real XDMF reader (meshio's TimeSeriesReader): the
times, particle counts and every field equal the HDF5 snapshots, on any rank count."""
from __future__ import annotations

import io as textio
import os
import xml.etree.ElementTree as ET

import numpy as np
import pytest

from mpisph import xdmf
from mpisph.case import load_case
from mpisph.io import read_snapshot, snapshot_path, write_snapshot
from mpisph.simulation import Simulation

from conftest import PETSc, REPO

CASE = os.path.join(REPO, "runs", "taylor_green.toml")
FIELDS = ("v", "p", "rho", "mass", "id", "phase", "phi")


def read_series(path: str) -> list[dict]:
    """Every step of an XDMF time series as meshio reads it: time, points, cells, point data."""
    import meshio     # Debian's python3-meshio (Makefile APT_PACKAGES)
    steps = []
    with meshio.xdmf.TimeSeriesReader(path) as reader:
        for k in range(reader.num_steps):
            # meshio assumes one fixed mesh (the first grid); particles move, so point it
            # at step k's own grid to read that step's geometry and topology
            reader.mesh_grid = reader.collection[k]
            points, cells = reader.read_points_cells()
            t, point_data, _ = reader.read_data(k)
            steps.append({"time": t, "points": points, "cells": cells, "data": point_data})
    return steps


def compare_with_snapshots(outdir: str, steps: list[int]) -> list[str]:
    """Differences between particles.xdmf (read by meshio) and the snapshot files."""
    problems = []
    series = read_series(os.path.join(outdir, xdmf.INDEX_NAME))
    if len(series) != len(steps):
        return [f"{len(series)} steps in the index, {len(steps)} snapshots"]
    for entry, step in zip(series, steps):
        snap = read_snapshot(snapshot_path(outdir, step))
        n = len(snap["id"])
        if entry["time"] != snap["attrs"]["time"]:
            problems.append(f"step {step}: time {entry['time']} != {snap['attrs']['time']}")
        if not np.array_equal(entry["points"], snap["x"]):
            problems.append(f"step {step}: points differ from x")
        (block,) = entry["cells"]
        if block.type != "vertex" or not np.array_equal(block.data.ravel(), np.arange(n)):
            problems.append(f"step {step}: topology is not the {n} vertices 0..N-1")
        for name in FIELDS:
            got = entry["data"].get(name)
            if got is None or got.dtype != snap[name].dtype or not np.array_equal(got, snap[name]):
                problems.append(f"step {step}: field {name} differs")
    return problems


@pytest.mark.mpi3
def test_index_of_a_run_reads_back_as_the_snapshots(comm, mpi_tmp_path):
    case = load_case(CASE, ["particles.spacing=0.1", "time.max_steps=6", "output.every=2"])
    with Simulation(comm, case, mpi_tmp_path, PETSc, overwrite=True, out=textio.StringIO()) as sim:
        sim.run()
    problems = None
    if comm.rank == 0:
        problems = compare_with_snapshots(mpi_tmp_path, [0, 2, 4, 6])
        problems += [f"left behind: {name}" for name in os.listdir(mpi_tmp_path)
                     if name.endswith(".tmp")]
        snapshot = read_snapshot(snapshot_path(mpi_tmp_path, 6))
        run = snapshot["attrs"]["run"]
        if run["ranks"] != comm.size or run["case_text"] != case.text:
            problems.append("snapshot metadata: ranks or case text wrong")
    problems = comm.bcast(problems, root=0)
    assert problems == []


@pytest.mark.mpi3
def test_index_grows_one_snapshot_at_a_time_and_resumes(comm, mpi_tmp_path):
    """Appending rewrites the whole file (complete after every call); resume() rebuilds
    the entries from the snapshot files up to a step, whatever became of the file."""
    os.makedirs(os.path.join(mpi_tmp_path, "snapshots"), exist_ok=True)
    comm.barrier()
    rng = np.random.default_rng(comm.rank)
    n_local = 5 + comm.rank
    index = xdmf.XdmfIndex(comm, mpi_tmp_path)
    times = [0.0, 0.1, 0.30000000000000004]
    for step, t in enumerate(times):
        fields = {"x": rng.random((n_local, 3)), "v": rng.random((n_local, 3)),
                  "p": rng.random(n_local), "id": np.arange(n_local, dtype=np.int64),
                  "phase": np.zeros(n_local, dtype=np.int32)}
        write_snapshot(comm, snapshot_path(mpi_tmp_path, step), fields,
                       {"time": t, "step": step})
        index.append(step, t, fields)
        if comm.rank == 0:
            grids = ET.parse(index.path).getroot().findall("./Domain/Grid/Grid")
            assert len(grids) == step + 1
    resumed = xdmf.XdmfIndex.resume(comm, mpi_tmp_path, last_step=1)
    assert [e.step for e in resumed.entries] == [0, 1]
    n_total = sum(5 + r for r in range(comm.size))
    result = None
    if comm.rank == 0:
        series = read_series(resumed.path)
        result = ([s["time"] for s in series], [len(s["points"]) for s in series],
                  series[1]["points"].shape[1])
    times_read, counts, dim = comm.bcast(result, root=0)
    assert times_read == times[:2]
    assert counts == [n_total, n_total]
    assert dim == 3


def test_render_is_polyvertex_point_data_over_the_snapshot_datasets():
    entry = xdmf.Entry("snapshots/step_0000010.h5", 10, 0.025, 400,
                       (("id", "<i8", ()), ("phase", "<i4", ()), ("v", "<f8", (2,)),
                        ("x", "<f8", (2,))))
    root = ET.fromstring(xdmf.render([entry]))
    grid = root.find("./Domain/Grid[@CollectionType='Temporal']/Grid")
    assert grid.find("Time").get("Value") == "0.025"
    topology = grid.find("Topology")
    assert topology.get("TopologyType") == "Polyvertex" and topology.get("NumberOfElements") == "400"
    assert topology.find("DataItem").text == "snapshots/polyvertex_400.h5:/connectivity"
    geometry = grid.find("Geometry")
    assert geometry.get("GeometryType") == "XY"
    assert geometry.find("DataItem").text == "snapshots/step_0000010.h5:/x"
    attributes = {a.get("Name"): a for a in grid.findall("Attribute")}
    assert set(attributes) == {"v", "id", "phase"}
    assert attributes["v"].get("AttributeType") == "Vector"
    item = attributes["phase"].find("DataItem")
    assert (item.get("DataType"), item.get("Precision"), item.get("Dimensions")) == ("Int", "4", "400")
