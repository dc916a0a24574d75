"""Exports of a trajectory for the tools people already use: MEDYAN's text ``snapshot.traj`` (which
Simularium's MEDYAN converter reads) and one XML VTK PolyData file per snapshot plus a ``.pvd``
collection that gives ParaView the times.

``snapshot.traj`` follows MEDYAN's documented output format (the MEDYAN manual, "Output files",
https://medyan.org/docs/site/manual/output-files/; cross-checked against the reader of
simulariumio's ``MedyanConverter`` and its test data). One block per snapshot, blocks separated by a
blank line, lengths in nm and times in s::

    chemstepnumber time numfilaments numlinkers nummotors numbranchers
    FILAMENT filamentid filamenttype filamentcyllength deltal deltar
    x1 y1 z1 x2 y2 z2 ...                      (every bead, pointed end to barbed end)
    LINKER linkerid linkertype
    x1 y1 z1 x2 y2 z2                          (the two ends)
    MOTOR motorid motortype
    x1 y1 z1 x2 y2 z2

What warpmedyan writes in each field:

- ``chemstepnumber``: the snapshot index k = 0, 1, ... (as in Simularium's MEDYAN test file);
- ``filamentid``: the persistent filament id; ``filamenttype``, ``linkertype``, ``motortype``: 0;
- ``filamentcyllength``: the number of beads (cylinders + 1), as Simularium's reader takes it;
- ``deltal deltar``: 0 0. MEDYAN counts cylinders created or destroyed at the minus and plus end
  since the previous snapshot; warpmedyan does not track cylinders per end, and the readers ignore
  these fields;
- ``linkerid``, ``motorid``: the row within the snapshot (0, 1, ...): linkers and motors carry no
  persistent id in a trajectory;
- ``numbranchers``: 0 (no branching); coordinates with 3 decimals (1 pm).
"""

from __future__ import annotations

import os
import re
import shutil
import uuid
from pathlib import Path
from xml.sax.saxutils import quoteattr

import numpy as np
import pyvista as pv

from .trajectory import CELL_KINDS, Trajectory

__all__ = ["frame_polydata", "write_snapshot_traj", "write_vtk_frames", "PVD_NAME"]

PVD_NAME = "frames.pvd"
"""The collection file :func:`write_vtk_frames` writes beside the frames."""

FRAME_NAME = re.compile(r"frame_[0-9]{4,}\.vtp")
"""The names of the frames :func:`write_vtk_frames` writes."""

COORDINATE_FORMAT = "{:.3f}"
"""nm with 3 decimals in ``snapshot.traj``."""

MEDYAN_RECORDS = {CELL_KINDS["linker"]: "LINKER", CELL_KINDS["motor"]: "MOTOR"}


def frame_polydata(traj: Trajectory, k: int, kind: int | None = None) -> pv.PolyData:
    """Snapshot k as VTK PolyData: points (nm), one line cell per filament (pointed → barbed end),
    linker and motor, and the cell data ``kind`` (0 filament, 1 linker, 2 motor) and ``filament_id``
    (−1 for linkers and motors). With ``kind`` given, only the cells of that kind, their points
    renumbered in cell order (cell i's points follow cell i − 1's)."""
    points, cells, kinds, ids = traj.cells(k)
    if kind is not None:
        keep = np.flatnonzero(kinds == kind)
        cells = [cells[i] for i in keep]
        kinds, ids = kinds[keep], ids[keep]
        points = points[np.concatenate(cells)] if cells else np.zeros((0, 3))
        sizes = np.array([len(c) for c in cells], dtype=np.int64)
        cells = np.split(np.arange(len(points)), np.cumsum(sizes)[:-1]) if cells else []
    mesh = pv.PolyData()  # not PolyData(points), which would add a vertex cell per point
    mesh.points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    if cells:
        mesh.lines = np.concatenate([np.r_[len(c), c] for c in cells]).astype(np.int64)
    mesh.cell_data["kind"] = np.asarray(kinds, dtype=np.int32)
    mesh.cell_data["filament_id"] = np.asarray(ids, dtype=np.int32)
    return mesh


def write_snapshot_traj(traj: Trajectory, path: str | Path) -> None:
    """Write every snapshot of ``traj`` to ``path`` in MEDYAN's ``snapshot.traj`` text format (the
    layout and the meaning of each field are in this module's docstring)."""
    times = traj.times
    with open(path, "w", encoding="ascii") as out:
        for k in range(traj.steps):
            points, cells, kinds, ids = traj.cells(k)
            counts = [int(np.sum(kinds == CELL_KINDS[name])) for name in ("filament", "linker", "motor")]
            out.write(f"{k} {float(times[k]):.9g} {counts[0]} {counts[1]} {counts[2]} 0\n")
            rows = {kind: 0 for kind in MEDYAN_RECORDS}
            for cell, kind, ident in zip(cells, kinds, ids):
                if kind == CELL_KINDS["filament"]:
                    out.write(f"FILAMENT {int(ident)} 0 {len(cell)} 0 0\n")
                else:
                    out.write(f"{MEDYAN_RECORDS[int(kind)]} {rows[int(kind)]} 0\n")
                    rows[int(kind)] += 1
                out.write(" ".join(COORDINATE_FORMAT.format(x) for x in points[cell].ravel()) + "\n")
            out.write("\n")


def write_vtk_frames(traj: Trajectory, outdir: str | Path) -> list[Path]:
    """Write snapshot k to ``outdir/frame_KKKK.vtp`` (XML PolyData, :func:`frame_polydata`, with the
    time in the field data ``TimeValue``) and a ParaView collection ``outdir/frames.pvd`` that lists
    every frame with its time (s); returns the frame paths.

    Every file is first written into a fresh hidden folder beside ``outdir``, which is removed if
    anything fails, so an export that fails while writing leaves ``outdir`` as it was (absent, empty,
    or an earlier export). At the end that folder becomes ``outdir`` if there was none; into an
    existing ``outdir`` its files are moved, and the frames of an earlier export that this one did not
    replace (a longer trajectory's) are removed. Other files in ``outdir`` are kept."""
    outdir = Path(outdir)
    width = max(4, len(str(traj.steps - 1)))
    times = traj.times
    staging = outdir.parent / f".{outdir.name}.{uuid.uuid4().hex[:12]}.partial"
    staging.mkdir()  # not tempfile.mkdtemp: its mode 0700 would become outdir's
    try:
        names = []
        for k in range(traj.steps):
            mesh = frame_polydata(traj, k)
            mesh.field_data["TimeValue"] = np.array([times[k]], dtype=np.float64)
            names.append(f"frame_{k:0{width}d}.vtp")
            mesh.save(staging / names[-1])
        entries = "\n".join(f'    <DataSet timestep="{float(t)!r}" group="" part="0" file={quoteattr(name)}/>'
                            for t, name in zip(times, names))
        (staging / PVD_NAME).write_text('<?xml version="1.0"?>\n'
                                        '<VTKFile type="Collection" version="0.1" byte_order="LittleEndian">\n'
                                        f"  <Collection>\n{entries}\n  </Collection>\n</VTKFile>\n",
                                        encoding="ascii")
        _swap_in(staging, outdir, names)
    finally:
        shutil.rmtree(staging, ignore_errors=True)  # already gone after a swap
    return [outdir / name for name in names]


def _swap_in(staging: Path, outdir: Path, names: list[str]) -> None:
    """Make ``staging``'s frames and collection the contents of ``outdir`` (see :func:`write_vtk_frames`):
    the new frames, then the collection that lists them, then the old frames it does not list."""
    if not outdir.exists():
        staging.rename(outdir)
        return
    for name in names:
        os.replace(staging / name, outdir / name)
    os.replace(staging / PVD_NAME, outdir / PVD_NAME)
    keep = set(names)
    for old in outdir.iterdir():
        if FRAME_NAME.fullmatch(old.name) and old.name not in keep:
            old.unlink()
