"""Exports: MEDYAN's snapshot.traj round-trips through a reader written here from MEDYAN's documented
format (not from the writer), the VTK frames and their .pvd collection read back with pyvista, a
failed or forced VTK export leaves no partial or stale frames, the export command's bad inputs exit 2
without creating anything, and ``Trajectory.cells`` (which every export reads) agrees with VTK's own
VTKHDF reader at every time step."""

import re
from pathlib import Path

import numpy as np
import pytest
import pyvista as pv
from network_trajectory import empty_scene, network_scene, run_trajectory

from warpmedyan import export as export_module
from warpmedyan.cli import main
from warpmedyan.export import PVD_NAME, write_snapshot_traj, write_vtk_frames
from warpmedyan.trajectory import Trajectory

PRINTED = 5e-4 + 1e-9  # nm: coordinates are printed with 3 decimals


def read_snapshot_traj(path) -> list[dict]:
    """Parse a MEDYAN ``snapshot.traj`` as the MEDYAN manual documents it (Output files,
    https://medyan.org/docs/site/manual/output-files/): per snapshot a header line
    ``chemstepnumber time numfilaments numlinkers nummotors numbranchers``, then one record line
    (``FILAMENT id type cyllength deltal deltar``, ``LINKER id type``, ``MOTOR id type`` or
    ``BRANCHER id type``) per object, each followed by a line of x y z coordinates; snapshots are
    separated by blank lines. Field 4 of a FILAMENT line is taken, as Simularium's reader does, as
    the number of beads. Checks the counts in the header against the records that follow."""
    blocks = [b for b in re.split(r"\n\s*\n", Path(path).read_text()) if b.strip()]
    snapshots = []
    for block in blocks:
        lines = block.strip().split("\n")
        header = lines[0].split()
        assert len(header) >= 6, header
        snap = {"step": int(header[0]), "time": float(header[1]), "filaments": [], "linkers": [], "motors": [],
                "branchers": []}
        records = lines[1:]
        assert len(records) % 2 == 0, "every record line is followed by one coordinate line"
        for record, coordinates in zip(records[0::2], records[1::2]):
            fields = record.split()
            xyz = np.array([float(v) for v in coordinates.split()]).reshape(-1, 3)
            if fields[0] == "FILAMENT":
                assert len(fields) == 6
                assert int(fields[3]) == len(xyz), "field 4 is the number of beads"
                snap["filaments"].append({"id": int(fields[1]), "type": int(fields[2]), "beads": xyz,
                                          "delta_minus": int(fields[4]), "delta_plus": int(fields[5])})
            else:
                kind = {"LINKER": "linkers", "MOTOR": "motors", "BRANCHER": "branchers"}[fields[0]]
                assert len(fields) == 3 and xyz.shape == (2, 3)
                snap[kind].append({"id": int(fields[1]), "type": int(fields[2]), "ends": xyz})
        counts = [len(snap[k]) for k in ("filaments", "linkers", "motors", "branchers")]
        assert counts == [int(v) for v in header[2:6]], (counts, header)
        snapshots.append(snap)
    return snapshots


@pytest.fixture(scope="module")
def traj_path(tmp_path_factory):
    return run_trajectory(network_scene(), tmp_path_factory.mktemp("export") / "network.vtkhdf")


def test_snapshot_traj_round_trips(traj_path, tmp_path):
    out = tmp_path / "snapshot.traj"
    with Trajectory(traj_path) as traj:
        write_snapshot_traj(traj, out)
        snapshots = read_snapshot_traj(out)
        assert len(snapshots) == traj.steps
        assert max(len(traj.frame("linker_ends", k)) for k in range(traj.steps)) > 0
        assert max(len(traj.frame("motor_ends", k)) for k in range(traj.steps)) > 0
        for k, snap in enumerate(snapshots):
            assert snap["step"] == k
            assert snap["time"] == pytest.approx(float(traj.times[k]), rel=1e-8, abs=1e-12)
            points, cells, kinds, ids = traj.cells(k)
            filament_cells = [c for c, kind in zip(cells, kinds) if kind == 0]
            assert [f["id"] for f in snap["filaments"]] == list(traj.frame("filament_id", k))
            for fil, cell in zip(snap["filaments"], filament_cells):
                np.testing.assert_allclose(fil["beads"], points[cell], rtol=0, atol=PRINTED)
                assert fil["type"] == 0
            # beads = cylinders + 1 per filament
            assert sum(len(f["beads"]) for f in snap["filaments"]) == len(traj.frame("cylinder_monomers", k)) + len(
                snap["filaments"])
            for kind, name in (("linkers", "linker_ends"), ("motors", "motor_ends")):
                expected = np.asarray(traj.frame(name, k)).reshape(-1, 2, 3)
                got = np.array([r["ends"] for r in snap[kind]]).reshape(-1, 2, 3)
                np.testing.assert_allclose(got, expected, rtol=0, atol=PRINTED)
                assert [r["id"] for r in snap[kind]] == list(range(len(expected)))
            assert snap["branchers"] == []


def test_snapshot_traj_of_empty_snapshots(tmp_path):
    path = run_trajectory(empty_scene("disk"), tmp_path / "empty.vtkhdf")
    with Trajectory(path) as traj:
        write_snapshot_traj(traj, tmp_path / "empty.traj")
        snapshots = read_snapshot_traj(tmp_path / "empty.traj")
        assert [s["time"] for s in snapshots] == pytest.approx(list(traj.times))
    assert all(not s["filaments"] and not s["linkers"] and not s["motors"] for s in snapshots)


def test_vtk_frames_and_pvd_read_back(traj_path, tmp_path):
    out = tmp_path / "vtk"
    with Trajectory(traj_path) as traj:
        paths = write_vtk_frames(traj, out)
        assert [p.name for p in paths] == [f"frame_{k:04d}.vtp" for k in range(traj.steps)]
        reader = pv.get_reader(out / PVD_NAME)
        np.testing.assert_allclose(reader.time_values, traj.times)
        for k, path in enumerate(paths):
            mesh = pv.read(path)
            points, cells, kinds, ids = traj.cells(k)
            assert mesh.n_points == len(points) and mesh.n_cells == len(cells)
            np.testing.assert_array_equal(mesh.points, points)
            np.testing.assert_array_equal(mesh.cell_data["kind"], kinds)
            np.testing.assert_array_equal(mesh.cell_data["filament_id"], ids)
            assert mesh.field_data["TimeValue"][0] == traj.times[k]
            # the cells are the trajectory's polylines: filament i runs over its own beads
            first = mesh.get_cell(0).point_ids
            np.testing.assert_array_equal(first, cells[0])
        reader.set_active_time_value(float(traj.times[-1]))
        last = reader.read()[0]
        assert last.n_points == len(traj.cells(-1)[0])


def test_export_command(traj_path, tmp_path, capsys):
    assert main(["export", str(traj_path), "--format", "traj", "--out", str(tmp_path / "s.traj")]) == 0
    assert read_snapshot_traj(tmp_path / "s.traj")
    assert main(["export", str(traj_path), "--format", "vtk", "--out", str(tmp_path / "frames")]) == 0
    assert (tmp_path / "frames" / PVD_NAME).is_file()
    assert capsys.readouterr().out.split() == [str(tmp_path / "s.traj"), str(tmp_path / "frames" / PVD_NAME)]


@pytest.mark.parametrize("case", ["missing", "not_hdf5", "extension", "exists", "vtk_not_empty", "vtk_is_file",
                                  "no_folder"])
def test_export_bad_input_exits_2(case, traj_path, tmp_path, capsys):
    src, fmt, out = str(traj_path), "traj", tmp_path / "out.traj"
    if case == "missing":
        src = str(tmp_path / "absent.vtkhdf")
    elif case == "not_hdf5":
        (tmp_path / "junk.vtkhdf").write_text("not a trajectory")
        src = str(tmp_path / "junk.vtkhdf")
    elif case == "extension":
        out = tmp_path / "out.txt"
    elif case == "exists":
        out.write_text("keep me")
    elif case == "vtk_not_empty":
        fmt, out = "vtk", tmp_path / "frames"
        out.mkdir()
        (out / "other.txt").write_text("keep me")
    elif case == "vtk_is_file":
        fmt, out = "vtk", tmp_path / "frames"
        out.write_text("keep me")
    elif case == "no_folder":
        out = tmp_path / "absent" / "out.traj"
    before = sorted(p.name for p in tmp_path.rglob("*"))
    assert main(["export", src, "--format", fmt, "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("warpmedyan: error: ")
    assert sorted(p.name for p in tmp_path.rglob("*")) == before  # nothing created or removed


def test_trajectory_cells_match_vtks_own_vtkhdf_reader(traj_path):
    """Points, cells (point ids per line), and the cell data kind and filament_id of every snapshot,
    as vtkHDFReader gives them when the pipeline asks for that snapshot's time."""
    import vtk
    from vtk.util.numpy_support import vtk_to_numpy

    reader = vtk.vtkHDFReader()
    reader.SetFileName(str(traj_path))
    reader.UpdateInformation()
    with Trajectory(traj_path) as traj:
        assert reader.GetNumberOfSteps() == traj.steps >= 3
        sizes = set()
        for k in range(traj.steps):
            reader.UpdateTimeStep(float(traj.times[k]))
            out = reader.GetOutput()
            assert reader.GetStep() == k
            assert out.GetInformation().Get(vtk.vtkDataObject.DATA_TIME_STEP()) == traj.times[k]
            points, cells, kinds, ids = traj.cells(k)
            np.testing.assert_array_equal(vtk_to_numpy(out.GetPoints().GetData()), points)
            assert out.GetNumberOfCells() == out.GetLines().GetNumberOfCells() == len(cells)
            offsets = vtk_to_numpy(out.GetLines().GetOffsetsArray())
            connectivity = vtk_to_numpy(out.GetLines().GetConnectivityArray())
            assert [list(connectivity[a:b]) for a, b in zip(offsets[:-1], offsets[1:])] == [list(c) for c in cells]
            np.testing.assert_array_equal(vtk_to_numpy(out.GetCellData().GetArray("kind")), kinds)
            np.testing.assert_array_equal(vtk_to_numpy(out.GetCellData().GetArray("filament_id")), ids)
            sizes.add((len(points), len(cells)))
            assert set(np.unique(kinds)) == {0, 1, 2}, k  # filaments, linkers and motors in every snapshot
    assert len(sizes) == traj.steps  # the geometry changes from step to step, so an offset error would show


def fail_at_frame(monkeypatch, k: int) -> None:
    """Make write_vtk_frames fail (ValueError, which the command reports as exit 2) at snapshot k."""
    real = export_module.frame_polydata

    def frame(traj, step, kind=None):
        if step == k:
            raise ValueError(f"broken snapshot {k}")
        return real(traj, step, kind)

    monkeypatch.setattr(export_module, "frame_polydata", frame)


def contents(folder: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted(folder.iterdir())}


def test_a_failed_vtk_export_leaves_the_folder_as_it_was(traj_path, tmp_path, monkeypatch, capsys):
    out = tmp_path / "frames"
    out.mkdir()  # an existing, empty folder
    with monkeypatch.context() as patch:
        fail_at_frame(patch, 2)
        assert main(["export", str(traj_path), "--format", "vtk", "--out", str(out)]) == 2
    assert "broken snapshot 2" in capsys.readouterr().err
    assert list(tmp_path.iterdir()) == [out] and list(out.iterdir()) == []  # no partial frames, no staging folder
    # with --force over an earlier export: that export is kept whole
    assert main(["export", str(traj_path), "--format", "vtk", "--out", str(out)]) == 0
    before = contents(out)
    assert len(before) == 5
    with monkeypatch.context() as patch:
        fail_at_frame(patch, 3)
        assert main(["export", str(traj_path), "--format", "vtk", "--out", str(out), "--force"]) == 2
    assert list(tmp_path.iterdir()) == [out] and contents(out) == before


def test_force_replaces_a_longer_earlier_vtk_export(traj_path, tmp_path, capsys):
    out = tmp_path / "frames"
    assert main(["export", str(traj_path), "--format", "vtk", "--out", str(out)]) == 0
    (out / "notes.txt").write_text("keep me")
    short = run_trajectory(empty_scene("box"), tmp_path / "short.vtkhdf")
    assert main(["export", str(short), "--format", "vtk", "--out", str(out), "--force"]) == 0
    with Trajectory(short) as traj:
        frames = [f"frame_{k:04d}.vtp" for k in range(traj.steps)]
        assert traj.steps == 3
        assert sorted(p.name for p in out.iterdir()) == sorted([*frames, PVD_NAME, "notes.txt"])
        assert (out / "notes.txt").read_text() == "keep me"
        reader = pv.get_reader(out / PVD_NAME)
        np.testing.assert_allclose(reader.time_values, traj.times)
        assert all(pv.read(out / name).n_points == 0 for name in frames)  # the new, empty frames
    assert sorted(p.name for p in tmp_path.iterdir()) == ["frames", "short.vtkhdf"]
