"""``OUTDIR/particles.xdmf``: an XDMF 3 index of the HDF5 snapshots, so that ParaView
(or VisIt, or meshio) opens the whole run as one time series while it grows.

The index is one temporal collection with, per snapshot, a Uniform grid of
point data: Polyvertex topology (every particle a vertex), XY or XYZ geometry
from the snapshot's ``x`` and node attributes ``v, p, rho, mass, id, phase,
phi`` read from the same file.  No data is copied: every DataItem names a
dataset of ``snapshots/step_NNNNNNN.h5``.  The vertex connectivity 0..N-1,
which the XDMF Polyvertex topology needs as a DataItem, is written once per
particle count N to ``snapshots/polyvertex_N.h5`` (collectively).

Rank 0 rewrites the whole index after every snapshot, to ``particles.xdmf.tmp``
then renamed, so a reader sees either the previous index or the new one; a
restart rebuilds the entries from the snapshot files themselves.
"""
from __future__ import annotations

import glob
import os
import re
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from typing import Mapping

import numpy as np

from . import io
from ._deps import h5py as _import_h5py

INDEX_NAME = "particles.xdmf"
GEOMETRY = "x"
ATTRIBUTES = ("v", "p", "rho", "mass", "id", "phase", "phi")
"""Snapshot datasets listed as node attributes, in this order (those present)."""

_SNAPSHOT_NAME = re.compile(r"^step_(\d+)\.h5$")
_XDMF_NUMBER = {"f": "Float", "i": "Int", "u": "UInt"}


@dataclass(frozen=True)
class Entry:
    """One snapshot as the index lists it: file (relative to OUTDIR), step, time, N
    and its datasets as ``(name, dtype string, trailing shape)``."""

    file: str
    step: int
    time: float
    n: int
    datasets: tuple[tuple[str, str, tuple[int, ...]], ...]


def connectivity_file(n: int) -> str:
    """The vertex-connectivity file of N particles, relative to OUTDIR."""
    return f"snapshots/polyvertex_{int(n)}.h5"


def _data_item(parent: ET.Element, file: str, name: str, dtype: str,
               shape: tuple[int, ...]) -> None:
    dt = np.dtype(dtype)
    item = ET.SubElement(parent, "DataItem", DataType=_XDMF_NUMBER[dt.kind],
                         Precision=str(dt.itemsize), Dimensions=" ".join(str(d) for d in shape),
                         Format="HDF")
    item.text = f"{file}:/{name}"


def render(entries: list[Entry]) -> str:
    """The XDMF text of ``entries`` (pure; the caller writes it)."""
    root = ET.Element("Xdmf", Version="3.0")
    domain = ET.SubElement(root, "Domain")
    series = ET.SubElement(domain, "Grid", Name="particles", GridType="Collection",
                           CollectionType="Temporal")
    for entry in entries:
        layout = {name: (dtype, tuple(trailing)) for name, dtype, trailing in entry.datasets}
        grid = ET.SubElement(series, "Grid", Name=f"step_{entry.step:07d}", GridType="Uniform")
        ET.SubElement(grid, "Time", Value=repr(float(entry.time)))
        topology = ET.SubElement(grid, "Topology", TopologyType="Polyvertex",
                                 NumberOfElements=str(entry.n), NodesPerElement="1")
        _data_item(topology, connectivity_file(entry.n), "connectivity", "<i8", (entry.n, 1))
        dtype, trailing = layout[GEOMETRY]
        geometry = ET.SubElement(grid, "Geometry", GeometryType="XY" if trailing == (2,) else "XYZ")
        _data_item(geometry, entry.file, GEOMETRY, dtype, (entry.n, *trailing))
        for name in ATTRIBUTES:
            if name not in layout:
                continue
            dtype, trailing = layout[name]
            kind = "Scalar" if not trailing else "Vector"
            attribute = ET.SubElement(grid, "Attribute", Name=name, AttributeType=kind,
                                      Center="Node")
            _data_item(attribute, entry.file, name, dtype, (entry.n, *trailing))
    ET.indent(root)
    return '<?xml version="1.0"?>\n' + ET.tostring(root, encoding="unicode") + "\n"


def _write_text(path: str, text: str) -> None:
    io.write_text_atomic(path, text)


def snapshot_entry(outdir: str, path: str) -> Entry:
    """The index entry of snapshot file ``path`` read back from its metadata (serial)."""
    h5py = _import_h5py()
    with h5py.File(path, "r") as h5file:
        datasets = tuple(sorted((name, h5file[name].dtype.str, tuple(h5file[name].shape[1:]))
                                for name in h5file.keys() if isinstance(h5file[name], h5py.Dataset)))
        n = int(h5file[GEOMETRY].shape[0])
        step = int(h5file.attrs["step"])
        time = float(h5file.attrs["time"])
    return Entry(os.path.relpath(path, outdir), step, time, n, datasets)


class XdmfIndex:
    """The growing index of one output directory.  ``append`` is collective."""

    def __init__(self, comm, outdir: str, entries: list[Entry] | None = None):
        self.comm = comm
        self.outdir = outdir
        self.path = os.path.join(outdir, INDEX_NAME)
        self.entries: list[Entry] = list(entries or [])
        self._connectivity_written: set[int] = set()

    @classmethod
    def resume(cls, comm, outdir: str, last_step: int) -> "XdmfIndex":
        """The index of the snapshots up to ``last_step`` already in ``outdir`` (collective).

        Entries come from the snapshot files (rank 0 reads their metadata), so
        the index is right even if ``particles.xdmf`` was lost; it is rewritten.
        """
        found: list[Entry] = []

        def scan() -> None:
            for path in sorted(glob.glob(os.path.join(outdir, "snapshots", "step_*.h5"))):
                match = _SNAPSHOT_NAME.match(os.path.basename(path))
                if match and int(match.group(1)) <= last_step:
                    found.append(snapshot_entry(outdir, path))

        io._on_root(comm, scan, f"{outdir}: cannot read the snapshots for {INDEX_NAME}")
        index = cls(comm, outdir, comm.bcast(found, root=0))
        index.write()
        return index

    def append(self, step: int, time: float, fields: Mapping[str, np.ndarray]) -> None:
        """Add the snapshot just written (``fields``: this rank's arrays) and rewrite."""
        layout, _, total = io._field_layout(self.comm, fields)
        self._ensure_connectivity(total)
        entry = Entry(os.path.relpath(io.snapshot_path(self.outdir, step), self.outdir),
                      int(step), float(time), int(total),
                      tuple(sorted((name, dtype, tuple(trailing))
                                   for name, dtype, trailing in layout)))
        self.entries = [e for e in self.entries if e.step != entry.step] + [entry]
        self.write()

    def write(self) -> None:
        """Rewrite particles.xdmf from the entries (collective, rank 0 writes)."""
        text = render(self.entries) if self.comm.rank == 0 else ""
        io._on_root(self.comm, lambda: _write_text(self.path, text),
                    f"{self.path}: cannot write the XDMF index")

    def _ensure_connectivity(self, n: int) -> None:
        if n in self._connectivity_written:
            return
        path = os.path.join(self.outdir, connectivity_file(n))
        exists = self.comm.bcast(os.path.exists(path) if self.comm.rank == 0 else None, root=0)
        if not exists:
            n_local = self._local_count(n)
            offset = self.comm.exscan(n_local)
            offset = 0 if self.comm.rank == 0 or offset is None else offset
            vertices = np.arange(offset, offset + n_local, dtype=np.int64).reshape(-1, 1)
            io.write_snapshot(self.comm, path, {"connectivity": vertices},
                              {"what": "XDMF Polyvertex connectivity 0..N-1"})
        self._connectivity_written.add(n)

    def _local_count(self, n: int) -> int:
        # an even split: the file is one array, its rows need not match particles
        return n * (self.comm.rank + 1) // self.comm.size - n * self.comm.rank // self.comm.size
