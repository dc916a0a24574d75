"""Trajectories built by hand in the schema of docs/trajectory.md, written here from the schema and not
by warpmedyan's writer, so that analysis and export tests have answers known by construction."""

from __future__ import annotations

import json
from dataclasses import dataclass, field

import h5py
import numpy as np

from warpmedyan.mechanics import TERMS

TOPOLOGIES = ("Vertices", "Lines", "Polygons", "Strips")


@dataclass
class Fil:
    """One filament: persistent id, beads (n, 3) nm pointed end first, monomers per cylinder (n − 1),
    cumulative pointed and barbed end indices, nucleation time."""

    ident: int
    beads: np.ndarray
    monomers: list[int]
    minus: int = 0
    plus: int | None = None
    birth: float = 0.0

    def __post_init__(self):
        self.beads = np.asarray(self.beads, dtype=float)
        if self.plus is None:
            self.plus = self.minus + int(sum(self.monomers))


@dataclass
class Frame:
    time: float
    filaments: list[Fil] = field(default_factory=list)
    linkers: np.ndarray = field(default_factory=lambda: np.zeros((0, 6)))
    motors: np.ndarray = field(default_factory=lambda: np.zeros((0, 6)))
    actin_copies: np.ndarray | None = None  # per compartment
    energy: dict = field(default_factory=dict)


def disk_scene(radius=2000.0, height=400.0) -> dict:
    return {"boundary": {"shape": "disk", "radius": radius, "height": height, "shift": 100.0},
            "chemistry": {"actin": {"concentration": 10.0}}}


def box_scene(size=1000.0) -> dict:
    return {"boundary": {"shape": "box", "size": [size] * 3, "shift": 10.0},
            "compartments": {"size": [size] * 3},
            "chemistry": {"actin": {"concentration": 1.0}}}


def write(path, scene: dict, frames: list[Frame]) -> None:
    """Write ``frames`` as a finished trajectory of ``scene`` (a scene dict) at ``path``."""
    with h5py.File(path, "w") as f:
        vtk = f.create_group("VTKHDF")
        vtk.attrs["Version"] = np.array([2, 2])
        vtk.attrs["Type"] = np.bytes_("PolyData")
        points, n_points, point_offsets = [], [], []
        per_topology = {t: {"cells": [], "ids": [], "offsets": [], "conn": []} for t in TOPOLOGIES}
        kinds, ids, cell_offsets, id_offsets, data_offsets = [], [], [], [], []
        for frame in frames:
            pts, cells, kind, fid = [], [], [], []
            for fil in frame.filaments:
                cells.append(len(fil.beads))
                pts.extend(fil.beads)
                kind.append(0)
                fid.append(fil.ident)
            for code, ends in ((1, frame.linkers), (2, frame.motors)):
                for row in np.asarray(ends).reshape(-1, 6):
                    pts.extend(row.reshape(2, 3))
                    cells.append(2)
                    kind.append(code)
                    fid.append(-1)
            point_offsets.append(sum(n_points))
            n_points.append(len(pts))
            points.extend(pts)
            cell_offsets.append([sum(per_topology[t]["cells"]) for t in TOPOLOGIES])
            id_offsets.append([sum(per_topology[t]["ids"]) for t in TOPOLOGIES])
            for t in TOPOLOGIES:
                g = per_topology[t]
                lines = t == "Lines"
                g["cells"].append(len(cells) if lines else 0)
                g["ids"].append(len(pts) if lines else 0)
                g["offsets"].extend(np.concatenate([[0], np.cumsum(cells)]) if lines else [0])
                g["conn"].extend(range(len(pts)) if lines else [])
            data_offsets.append(len(kinds))
            kinds.extend(kind)
            ids.extend(fid)
        vtk["Points"] = np.asarray(points, dtype=float).reshape(-1, 3)
        vtk["NumberOfPoints"] = np.asarray(n_points, dtype=np.int64)
        for t in TOPOLOGIES:
            g, src = vtk.create_group(t), per_topology[t]
            g["NumberOfCells"] = np.asarray(src["cells"], dtype=np.int64)
            g["NumberOfConnectivityIds"] = np.asarray(src["ids"], dtype=np.int64)
            g["Offsets"] = np.asarray(src["offsets"], dtype=np.int64)
            g["Connectivity"] = np.asarray(src["conn"], dtype=np.int64)
        vtk["CellData/kind"] = np.asarray(kinds, dtype=np.int32)
        vtk["CellData/filament_id"] = np.asarray(ids, dtype=np.int32)
        steps = vtk.create_group("Steps")
        steps.attrs["NSteps"] = np.int64(len(frames))
        steps["Values"] = np.array([fr.time for fr in frames])
        steps["PointOffsets"] = np.asarray(point_offsets, dtype=np.int64)
        steps["PartOffsets"] = np.arange(len(frames), dtype=np.int64)
        steps["NumberOfParts"] = np.ones(len(frames), dtype=np.int64)
        steps["CellOffsets"] = np.asarray(cell_offsets, dtype=np.int64)
        steps["ConnectivityIdOffsets"] = np.asarray(id_offsets, dtype=np.int64)
        steps["CellDataOffsets/kind"] = np.asarray(data_offsets, dtype=np.int64)
        steps["CellDataOffsets/filament_id"] = np.asarray(data_offsets, dtype=np.int64)

        meta = f.create_group("warpmedyan")
        meta.attrs.update({"scene": json.dumps(scene), "seed": "0", "device": "cpu", "precision": "float64",
                           "engine": "nrm", "finished": True, "species": json.dumps(["actin"]),
                           "channel_kinds": json.dumps([]), "terms": json.dumps(list(TERMS)),
                           "compartment_shape": json.dumps([])})
        snap = meta.create_group("snapshots")
        snap["time"] = np.array([fr.time for fr in frames])
        ragged = {
            "filament_id": lambda fr: [x.ident for x in fr.filaments],
            "filament_birth": lambda fr: [x.birth for x in fr.filaments],
            "filament_minus": lambda fr: [x.minus for x in fr.filaments],
            "filament_plus": lambda fr: [x.plus for x in fr.filaments],
            "filament_formin": lambda fr: [0 for _ in fr.filaments],
            "cylinder_monomers": lambda fr: [m for x in fr.filaments for m in x.monomers],
            "linker_ends": lambda fr: np.asarray(fr.linkers).reshape(-1, 6),
            "motor_ends": lambda fr: np.asarray(fr.motors).reshape(-1, 6),
        }
        for name, rows in ragged.items():
            parts = [np.asarray(rows(fr)) for fr in frames]
            snap[name + "_offsets"] = np.concatenate([[0], np.cumsum([len(p) for p in parts])]).astype(np.int64)
            width = parts[0].shape[1:] if parts and parts[0].ndim > 1 else ()
            snap[name] = np.concatenate([p.reshape(-1, *width) for p in parts]) if parts else np.zeros(0)
        snap["energy"] = np.array([[fr.energy.get(t, np.nan) for t in TERMS] for fr in frames])
        if frames and frames[0].actin_copies is not None:
            snap["copy_numbers"] = np.stack([np.asarray(fr.actin_copies)[None] for fr in frames]).astype(np.int64)
