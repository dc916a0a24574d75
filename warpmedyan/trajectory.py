"""HDF5 trajectories (h5py): a VTKHDF temporal PolyData main group that ParaView and pyvista open
directly, the simulator's own per-snapshot data, and a checkpoint for exact restart. The schema is
documented in docs/trajectory.md.

Writing is incremental: each snapshot appends to resizable datasets, then the step count is bumped
and the file flushed, so a run killed at any point leaves every finished snapshot readable (a reader
uses ``Steps.NSteps`` and ignores rows past it). The checkpoint is written into a fresh group and then
swapped in for the old one, so a kill during a checkpoint leaves the previous one intact.
"""

from __future__ import annotations

import functools
import json
from pathlib import Path

import h5py
import numpy as np

from . import __version__
from .mechanics import TERMS
from .scene import Scene

__all__ = ["TrajectoryWriter", "Trajectory", "polylines"]

TOPOLOGIES = ("Vertices", "Lines", "Polygons", "Strips")
CELL_KINDS = {"filament": 0, "linker": 1, "motor": 2}


def polylines(state) -> tuple[np.ndarray, list[np.ndarray], np.ndarray]:
    """Every live filament from pointed to barbed end: (filament rows, [bead indices], monomers per
    cylinder in that chain order)."""
    cyl = state.cylinders
    n = cyl.count
    if n == 0:
        return np.zeros(0, dtype=int), [], np.zeros(0, dtype=np.int32)
    fil, pos = cyl.host("filament"), cyl.host("position")
    order = np.lexsort((pos, fil))
    fil_sorted = fil[order]
    starts = np.flatnonzero(np.r_[True, fil_sorted[1:] != fil_sorted[:-1]])
    ends = np.r_[starts[1:], n]
    b0, b1 = cyl.host("bead0")[order], cyl.host("bead1")[order]
    lines = [np.r_[b0[s:e], b1[e - 1]] for s, e in zip(starts, ends)]
    return fil_sorted[starts], lines, cyl.host("monomers")[order]


def _ascii(text: str) -> np.bytes_:
    return np.bytes_(text.encode("ascii"))


class TrajectoryWriter:
    """Appends snapshots of a :class:`~warpmedyan.simulation.Simulation` to an HDF5 file.

    ``create`` starts a file (the run's metadata and the scene text); ``open`` re-opens one to append
    after a resume, first dropping rows past its last complete snapshot.
    """

    def __init__(self, handle: h5py.File):
        self.file = handle
        self.vtk = handle["VTKHDF"]
        self.data = handle["warpmedyan"]
        self._groups: dict[str, h5py.Group] = {}
        self._appended: dict[tuple[str, str], _Appended] = {}
        """The datasets appended to, by (group path, name): their lengths and last rows kept on the host."""
        self._kinds = None  # _channel_kinds

    def _group(self, path: str) -> h5py.Group:
        group = self._groups.get(path)
        if group is None:
            group = self._groups[path] = self.file[path]
        return group

    def _dataset(self, path: str, name: str) -> _Appended | None:
        """The dataset ``name`` of the group at ``path`` (None if it does not exist yet), looked up once."""
        key = (path, name)
        entry = self._appended.get(key)
        if entry is None:
            group = self._group(path)
            if name in group:
                entry = self._appended[key] = _Appended(group[name])
        return entry

    def _append(self, path: str, name: str, rows: np.ndarray, dtype=None) -> None:
        """Append rows to a resizable dataset of the group at ``path`` (created on first use)."""
        rows = np.ascontiguousarray(rows, dtype=dtype)
        entry = self._dataset(path, name)
        if entry is None:
            ds = self._group(path).create_dataset(name, data=rows, maxshape=(None, *rows.shape[1:]),
                                                  chunks=(max(1024 if rows.ndim == 1 else 256, 1), *rows.shape[1:]))
            self._appended[path, name] = _Appended(ds)
            return
        entry.append(rows)

    @classmethod
    def create(cls, path: str | Path, sim) -> TrajectoryWriter:
        f = h5py.File(path, "w")
        vtk = f.create_group("VTKHDF")
        vtk.attrs["Version"] = np.array([2, 2], dtype=np.int64)
        vtk.attrs["Type"] = _ascii("PolyData")
        for topology in TOPOLOGIES:
            vtk.create_group(topology)
        steps = vtk.create_group("Steps")
        steps.attrs["NSteps"] = np.int64(0)
        vtk.create_group("CellData")
        steps.create_group("CellDataOffsets")
        meta = f.create_group("warpmedyan")
        meta.attrs.update({
            "version": __version__, "scene": sim.scene.source, "seed": str(sim.seed), "device": sim.device,
            "precision": sim.precision, "engine": getattr(sim, "engine_name", "none"), "finished": False,
            "tau_epsilon": float(getattr(sim.engine, "epsilon", np.nan)) if sim.chemistry else np.nan,
            "tau_exact_below": float(getattr(sim.engine, "exact_below", np.nan)) if sim.chemistry else np.nan,
            "species": json.dumps(list(sim.network.species) if sim.chemistry else []),
            "channel_kinds": json.dumps(sorted(set(sim.network.kind)) if sim.chemistry else []),
            "diffusion_channels": sim.diffusion_channels if sim.chemistry else "",
            "terms": json.dumps(list(TERMS)),
            "compartment_shape": json.dumps(list(sim.grid.shape) if sim.chemistry else []),
        })
        meta.create_group("snapshots")
        f.flush()
        return cls(f)

    @classmethod
    def open(cls, path: str | Path) -> TrajectoryWriter:
        """Re-open a trajectory to continue it from its checkpoint: rows past the snapshot the
        checkpoint was taken at are dropped (a kill between a snapshot and its checkpoint)."""
        f = h5py.File(path, "r+")
        try:
            writer = cls(f)
            meta = writer.data
            if "checkpoint" not in meta and "checkpoint_new" in meta:  # killed between swap steps
                meta.move("checkpoint_new", "checkpoint")
            if "checkpoint" not in meta:
                raise ValueError(f"'{path}' has no checkpoint to resume from")
            writer.truncate(int(meta["checkpoint"].attrs["snapshots"]))
            if "wall_s" not in meta.attrs:  # written before wall times were kept: the total stays unknown
                meta.attrs["wall_s"] = np.nan
        except Exception:
            f.close()
            raise
        return writer

    @property
    def checkpoint_group(self) -> h5py.Group:
        return self.data["checkpoint"]

    @property
    def steps(self) -> int:
        return int(self.vtk["Steps"].attrs["NSteps"])

    def truncate(self, steps: int) -> None:
        """Drop every row written for snapshots at index >= steps (a partial write after a kill)."""
        if steps == 0:
            raise ValueError("the trajectory has no complete snapshot to resume from")
        vtk, snap = self.vtk, self.data["snapshots"]
        st = vtk["Steps"]
        n_points = int(st["PointOffsets"][steps - 1] + vtk["NumberOfPoints"][steps - 1])
        _resize(vtk["Points"], n_points)
        _resize(vtk["NumberOfPoints"], steps)
        total_cells = 0
        for k, topology in enumerate(TOPOLOGIES):
            g = vtk[topology]
            cells = int(st["CellOffsets"][steps - 1, k] + g["NumberOfCells"][steps - 1])
            ids = int(st["ConnectivityIdOffsets"][steps - 1, k] + g["NumberOfConnectivityIds"][steps - 1])
            _resize(g["NumberOfCells"], steps)
            _resize(g["NumberOfConnectivityIds"], steps)
            _resize(g["Connectivity"], ids)
            _resize(g["Offsets"], cells + steps)
            total_cells += cells
        for name in vtk["CellData"]:
            _resize(vtk["CellData"][name], total_cells)
        for name in ("Values", "PartOffsets", "NumberOfParts", "PointOffsets", "CellOffsets", "ConnectivityIdOffsets"):
            _resize(st[name], steps)
        for name in st["CellDataOffsets"]:
            _resize(st["CellDataOffsets"][name], steps)
        for name, ds in snap.items():
            if name.endswith("_offsets"):
                continue
            if name + "_offsets" in snap:  # ragged: rows up to the end of snapshot steps − 1
                offsets = snap[name + "_offsets"]
                _resize(offsets, steps + 1)
                _resize(ds, int(offsets[steps]))
            else:
                _resize(ds, steps)
        st.attrs["NSteps"] = np.int64(steps)
        self._appended.clear()  # their lengths and last rows are read again
        self.file.flush()

    # ----------------------------------------------------------------------------------------------
    def write(self, sim, minimization=None) -> None:
        """Append one snapshot of ``sim`` (after its last step) and flush."""
        st = sim.state
        step = self.steps
        x = st.bead_positions()
        rows, lines, chain_monomers = polylines(st)
        ends = {name: _attachments(st, x, group) for name, group in (("linker", st.linkers), ("motor", st.motors))}
        points = [x[np.concatenate(lines)]] if lines else []
        sizes = [len(line) for line in lines]
        kinds = [CELL_KINDS["filament"]] * len(lines)
        fil = st.filaments
        ident = fil.host("ident")
        ids = list(ident[rows]) if len(rows) else []
        for name, group in (("linker", st.linkers), ("motor", st.motors)):
            if group.count:
                points.append(ends[name].reshape(-1, 3))
                sizes += [2] * group.count
                kinds += [CELL_KINDS[name]] * group.count
                ids += [-1] * group.count
        pts = np.concatenate(points) if points else np.zeros((0, 3))
        n_cells = len(sizes)
        offsets = np.concatenate([[0], np.cumsum(sizes)]).astype(np.int64)
        connectivity = np.arange(len(pts), dtype=np.int64)
        last = lambda path, name: self._dataset(path, name).last  # noqa: E731  (the last snapshot's row)
        point_offset = int(last("VTKHDF/Steps", "PointOffsets") + last("VTKHDF", "NumberOfPoints")) if step else 0
        cell_offsets, id_offsets = [], []
        if step:
            cell_last, id_last = last("VTKHDF/Steps", "CellOffsets"), last("VTKHDF/Steps", "ConnectivityIdOffsets")
        for k, topology in enumerate(TOPOLOGIES):
            g = f"VTKHDF/{topology}"
            cell_offsets.append(int(cell_last[k] + last(g, "NumberOfCells")) if step else 0)
            id_offsets.append(int(id_last[k] + last(g, "NumberOfConnectivityIds")) if step else 0)
            is_lines = topology == "Lines"
            self._append(g, "NumberOfCells", [n_cells if is_lines else 0], np.int64)
            self._append(g, "NumberOfConnectivityIds", [len(connectivity) if is_lines else 0], np.int64)
            self._append(g, "Offsets", offsets if is_lines else [0], np.int64)
            self._append(g, "Connectivity", connectivity if is_lines else np.zeros(0), np.int64)
        self._append("VTKHDF", "Points", pts, np.float64)
        self._append("VTKHDF", "NumberOfPoints", [len(pts)], np.int64)
        for name, values in (("kind", kinds), ("filament_id", ids)):
            cell_data = self._dataset("VTKHDF/CellData", name)
            base = cell_data.length if cell_data is not None else 0
            self._append("VTKHDF/CellData", name, np.asarray(values, dtype=np.int32), np.int32)
            self._append("VTKHDF/Steps/CellDataOffsets", name, [base], np.int64)
        for name, value in (("Values", [sim.time]), ("PartOffsets", [step]), ("NumberOfParts", [1]),
                            ("PointOffsets", [point_offset])):
            self._append("VTKHDF/Steps", name, value, np.float64 if name == "Values" else np.int64)
        self._append("VTKHDF/Steps", "CellOffsets", np.array([cell_offsets]), np.int64)
        self._append("VTKHDF/Steps", "ConnectivityIdOffsets", np.array([id_offsets]), np.int64)
        self._write_simulator_data(sim, rows, chain_monomers, ends, minimization)
        self._group("VTKHDF/Steps").attrs["NSteps"] = np.int64(step + 1)
        self.file.flush()

    def _write_simulator_data(self, sim, rows: np.ndarray, chain_monomers: np.ndarray,
                              ends: dict[str, np.ndarray], minimization) -> None:
        snap = "warpmedyan/snapshots"
        st = sim.state
        fil = st.filaments
        self._append(snap, "time", [sim.time], np.float64)
        ragged = {
            "filament_id": fil.host("ident")[rows], "filament_birth": fil.host("birth")[rows],
            "filament_minus": fil.host("minus")[rows], "filament_plus": fil.host("plus")[rows],
            "filament_formin": fil.host("formin")[rows],
            "cylinder_monomers": chain_monomers,
            "linker_ends": ends["linker"].reshape(-1, 6), "motor_ends": ends["motor"].reshape(-1, 6),
            "motor_heads": st.motors.host("heads"), "motor_bound_heads": st.motors.host("bound_heads"),
        }
        for name, values in ragged.items():
            values = np.asarray(values)
            offsets = self._dataset(snap, name + "_offsets")
            end = int(offsets.last) if offsets is not None else 0
            if offsets is None:
                self._append(snap, name + "_offsets", [0], np.int64)
            self._append(snap, name + "_offsets", [end + len(values)], np.int64)
            self._append(snap, name, values if len(values) else np.zeros((0, *values.shape[1:]), values.dtype))
        if minimization is not None:  # the energy at the relaxed positions, already evaluated
            energy = minimization.energy
        else:
            energy = sim.energy() if st.beads.count else {}
        self._append(snap, "energy", np.array([[energy.get(t, np.nan) for t in TERMS]]), np.float64)
        if minimization is not None:
            stats = [minimization.iterations, minimization.max_force, float(minimization.converged)]
        else:
            stats = [0, np.nan, np.nan]
        self._append(snap, "minimizer", np.array([stats]), np.float64)
        if sim.chemistry is not None:
            counts = sim.engine.copy_numbers()[0].reshape(len(sim.network.species), sim.grid.count)
            self._append(snap, "copy_numbers", counts[None], np.int64)
            kind_of_channel, kinds = self._channel_kinds(sim.network)
            per_kind = np.zeros(kinds, dtype=np.int64)
            np.add.at(per_kind, kind_of_channel, sim.engine.events()[0])
            self._append(snap, "events", per_kind[None], np.int64)

    def _channel_kinds(self, network) -> tuple[np.ndarray, int]:
        """(the index of each channel's kind in ``/warpmedyan@channel_kinds``, how many kinds), made once."""
        if self._kinds is None:
            kinds = json.loads(self.data.attrs["channel_kinds"])
            index = {kind: k for k, kind in enumerate(kinds)}
            self._kinds = np.array([index[kind] for kind in network.kind], dtype=np.intp), len(kinds)
        return self._kinds

    def checkpoint(self, payload: dict[str, np.ndarray], attrs: dict) -> None:
        """Replace the checkpoint with ``payload`` (name → array) and ``attrs``; it records how many
        snapshots the file held when it was taken, which is where a resume continues."""
        meta = self.data
        if "checkpoint_new" in meta:
            del meta["checkpoint_new"]
        g = meta.create_group("checkpoint_new")
        for name, value in payload.items():
            g.create_dataset(name, data=np.asarray(value))
        g.attrs.update(attrs)
        g.attrs["snapshots"] = self.steps
        self.file.flush()
        if "checkpoint" in meta:
            del meta["checkpoint"]
        meta.move("checkpoint_new", "checkpoint")
        self.file.flush()

    def finish(self, finished: bool) -> None:
        self.data.attrs["finished"] = bool(finished)
        self.file.flush()

    def add_wall_time(self, seconds: float) -> None:
        """Add ``seconds`` of wall time to ``/warpmedyan@wall_s``, the wall seconds spent in
        ``Simulation.run`` on this trajectory, summed over the first run and every resume (NaN, and so
        unknown, for a file from before wall times were kept that was then resumed)."""
        self.data.attrs["wall_s"] = float(self.data.attrs.get("wall_s", 0.0)) + float(seconds)
        self.file.flush()

    def close(self) -> None:
        self.file.close()


class _Appended:
    """A resizable dataset that snapshots append to, with its length and last row kept on the host: an
    append is then two low-level HDF5 calls (the new extent, the hyperslab written) and reads nothing.
    h5py's ``ds.resize`` and ``ds[n:] = rows`` cost about 0.3 ms per append (a snapshot makes 54)."""

    def __init__(self, ds: h5py.Dataset):
        self.ds, self.length, self.rest = ds, ds.shape[0], ds.shape[1:]
        self._last = None

    @property
    def last(self) -> np.ndarray:
        """The last row."""
        if self._last is None:
            self._last = self.ds[self.length - 1]
        return self._last

    def append(self, rows: np.ndarray) -> None:
        """Append ``rows`` (C-contiguous, each row of the dataset's shape; HDF5 converts their type)."""
        if len(rows) == 0:
            return
        n = self.length
        self.ds.id.set_extent((n + len(rows), *self.rest))
        space = self.ds.id.get_space()
        space.select_hyperslab((n,) + (0,) * len(self.rest), rows.shape)
        self.ds.id.write(h5py.h5s.create_simple(rows.shape), space, rows)
        self.length, self._last = n + len(rows), rows[-1].copy()


def _resize(ds: h5py.Dataset, n: int) -> None:
    if ds.shape[0] > n:
        ds.resize(n, axis=0)


def _attachments(st, x: np.ndarray, group) -> np.ndarray:
    """(n, 2, 3) positions of the two ends of each linker or motor, nm."""
    if group.count == 0:
        return np.zeros((0, 2, 3))
    b0, b1 = st.cylinders.host("bead0"), st.cylinders.host("bead1")
    cyl, frac = group.host("end_cyl"), group.host("end_frac")
    return (1 - frac[..., None]) * x[b0[cyl]] + frac[..., None] * x[b1[cyl]]


class Trajectory:
    """Read access to a trajectory: ``steps``, ``times``, and per-snapshot arrays by name."""

    def __init__(self, path: str | Path):
        self.path = Path(path)
        try:
            self.file = h5py.File(path, "r")
        except OSError:  # a run still writing it holds the lock: read without one
            self.file = h5py.File(path, "r", locking=False)
        self.meta = self.file["warpmedyan"]
        self.snap = self.meta["snapshots"]
        self.steps = int(self.file["VTKHDF/Steps"].attrs["NSteps"])

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.file.close()

    @property
    def times(self) -> np.ndarray:
        return self.snap["time"][: self.steps]

    @functools.cached_property
    def scene(self) -> Scene:
        """The scene the trajectory was run from (its stored text, validated once, on first use)."""
        return Scene.from_text(self.meta.attrs["scene"])

    def frame(self, name: str, step: int) -> np.ndarray:
        """The rows of a per-snapshot array at ``step`` (ragged arrays sliced by their offsets)."""
        if not -self.steps <= step < self.steps:
            raise IndexError(f"snapshot {step} of {self.steps}")
        step %= self.steps
        if name + "_offsets" in self.snap:
            offsets = self.snap[name + "_offsets"]
            return self.snap[name][int(offsets[step]): int(offsets[step + 1])]
        return self.snap[name][step]

    def series(self, name: str) -> np.ndarray:
        """A fixed-shape per-snapshot array over all finished snapshots."""
        return self.snap[name][: self.steps]

    def cells(self, step: int) -> tuple[np.ndarray, list[np.ndarray], np.ndarray, np.ndarray]:
        """The VTKHDF geometry of snapshot ``step``: (points (n, 3) nm, [point indices of each line
        cell], kind per cell (0 filament, 1 linker, 2 motor), filament id per cell). Filament cells
        come first, pointed end to barbed end, in the row order of the ``filament_*`` arrays."""
        if not -self.steps <= step < self.steps:
            raise IndexError(f"snapshot {step} of {self.steps}")
        step %= self.steps
        vtk = self.file["VTKHDF"]
        st = vtk["Steps"]
        if int(st["NumberOfParts"][step]) != 1:
            raise ValueError(f"snapshot {step} has {int(st['NumberOfParts'][step])} parts; warpmedyan writes one")
        part = int(st["PartOffsets"][step])  # the per-part arrays (NumberOf*) are indexed by part, not step
        first = int(st["PointOffsets"][step])
        points = vtk["Points"][first: first + int(vtk["NumberOfPoints"][part])]
        lines = TOPOLOGIES.index("Lines")
        n_cells = int(vtk["Lines/NumberOfCells"][part])
        cell0 = int(st["CellOffsets"][step, lines])
        id0 = int(st["ConnectivityIdOffsets"][step, lines])
        # each part stores n_cells + 1 offsets, so a part's start in Offsets is CellOffsets + its index
        offsets = vtk["Lines/Offsets"][cell0 + part: cell0 + part + n_cells + 1]
        connectivity = vtk["Lines/Connectivity"][id0: id0 + int(vtk["Lines/NumberOfConnectivityIds"][part])]
        cells = [connectivity[a:b] for a, b in zip(offsets[:-1], offsets[1:])]
        data = {}
        for name in ("kind", "filament_id"):
            start = int(st["CellDataOffsets"][name][step])
            data[name] = vtk["CellData"][name][start: start + n_cells]
        return points, cells, data["kind"], data["filament_id"]
