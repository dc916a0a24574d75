"""Scene validation: defaults, parsing of explicit content, and an error corpus whose messages name the key."""

from __future__ import annotations

import copy
import math
import re

import numpy as np
import pytest

from warpmedyan.scene import (
    MAX_MONOMERS_PER_CYLINDER,
    MONOMER_LENGTH_NM,
    Mechanics,
    MinimizerSettings,
    Scene,
    SceneError,
)

BOX = {"shape": "box", "size": [1000.0, 1000.0, 1000.0]}
SPHERE = {"shape": "sphere", "radius": 500.0}
CYLINDER = {"shape": "cylinder", "radius": 500.0, "height": 300.0}

# Two straight filaments of two full cylinders each, 40 nm apart, well inside BOX.
FIL_A = {"beads": [[300.0, 500.0, 500.0], [408.0, 500.0, 500.0], [516.0, 500.0, 500.0]], "monomers": 40}
FIL_B = {"beads": [[300.0, 540.0, 500.0], [408.0, 540.0, 500.0], [516.0, 540.0, 500.0]], "monomers": [40, 40]}


def scene(**tables) -> dict:
    """A minimal valid scene dict (a box), with top-level tables replaced or added by keyword."""
    data = {"boundary": copy.deepcopy(BOX)}
    data.update(copy.deepcopy(tables))
    return data


# --------------------------------------------------------------------------------------------------
# Defaults
# --------------------------------------------------------------------------------------------------


def test_mechanics_defaults_are_the_papers_values():
    m = Scene.from_dict(scene()).mechanics
    assert m.stretching_k == 100.0
    assert m.bending_k == 672.0
    assert m.volume_k == pytest.approx(1.0e5 / 108.0**2)
    assert m.linker_k == 8.0
    assert m.motor_k_per_head == 2.5
    assert m == Mechanics()


def test_boundary_defaults_are_the_papers_values():
    b = Scene.from_dict(scene()).boundary
    assert b.repulsion == 100.0
    assert b.screening_length == 2.7
    assert b.shift == 100.0


def test_minimizer_defaults():
    assert Scene.from_dict(scene()).minimizer == MinimizerSettings()


def test_empty_scene_has_no_content():
    s = Scene.from_dict(scene())
    assert s.filaments == ()
    assert s.random_filaments is None
    assert s.linkers == ()
    assert s.motors == ()


def test_full_cylinder_is_108_nm():
    assert MAX_MONOMERS_PER_CYLINDER * MONOMER_LENGTH_NM == pytest.approx(108.0)


def test_the_scene_knows_the_kernels_switch_width():
    # the cutoff's check (a full cylinder plus the switch) holds while the two constants agree
    from warpmedyan.kernels.volume_exclusion import RANGE_SWITCH
    from warpmedyan.scene import CUTOFF_SWITCH_NM

    assert float(RANGE_SWITCH) == CUTOFF_SWITCH_NM
    assert Scene.from_dict(scene(mechanics={"volume_cutoff": 110.0, "volume_range": 200})).mechanics.volume_cutoff == 110


def test_mechanics_overrides_are_read():
    s = Scene.from_dict(scene(mechanics={"bending_k": 100, "volume_k": 0.0, "volume_cutoff": 50.0,
                                         "volume_range": 12}))
    assert s.mechanics.volume_range == 12.0
    assert Scene.from_dict(scene()).mechanics.volume_range == 27.0
    # a range beyond cutoff − 108 nm needs a larger cutoff; at or above the cutoff it is no limit
    assert Scene.from_dict(scene(mechanics={"volume_range": 40, "volume_cutoff": 148})).mechanics.volume_range == 40
    assert Scene.from_dict(scene(mechanics={"volume_range": 135})).mechanics.volume_range == 135
    assert s.mechanics.bending_k == 100.0
    assert isinstance(s.mechanics.bending_k, float)
    assert s.mechanics.volume_k == 0.0
    # With volume exclusion off, the cutoff no longer has to exceed a full cylinder.
    assert s.mechanics.volume_cutoff == 50.0


# --------------------------------------------------------------------------------------------------
# Boundaries and compartments
# --------------------------------------------------------------------------------------------------


def test_disk_is_an_alias_of_cylinder():
    disk = Scene.from_dict({"boundary": {**CYLINDER, "shape": "disk"}})
    cyl = Scene.from_dict({"boundary": CYLINDER})
    assert disk.boundary.shape == "cylinder"
    assert disk.boundary == cyl.boundary
    assert disk.boundary.shape_code == 2
    assert disk.compartment_size == cyl.compartment_size


@pytest.mark.parametrize("shape", ["cylinder", "disk"])
def test_cylinder_compartments_default_to_500_500_400(shape):
    s = Scene.from_dict({"boundary": {**CYLINDER, "shape": shape}})
    assert s.compartment_size == (500.0, 500.0, 400.0)


@pytest.mark.parametrize("boundary", [BOX, SPHERE], ids=["box", "sphere"])
def test_other_compartments_default_to_500_cubed(boundary):
    assert Scene.from_dict({"boundary": boundary}).compartment_size == (500.0, 500.0, 500.0)


def test_compartment_size_is_read():
    s = Scene.from_dict(scene(compartments={"size": [250, 250, 100.5]}))
    assert s.compartment_size == (250.0, 250.0, 100.5)


@pytest.mark.parametrize(
    "boundary, extent",
    [(BOX, [1000, 1000, 1000]), (SPHERE, [1000, 1000, 1000]), (CYLINDER, [1000, 1000, 300]),
     ({"shape": "box", "size": [100, 200, 300], "shift": 10}, [100, 200, 300])],
    ids=["box", "sphere", "cylinder", "uneven-box"],
)
def test_boundary_extent(boundary, extent):
    np.testing.assert_allclose(Scene.from_dict({"boundary": boundary}).boundary.extent, extent)


def test_summary_counts():
    s = Scene.from_dict(scene(filaments=[{**FIL_A, "pinned": [0], "forces": [{"bead": 2, "force": [0, 1, 0]}]},
                                         FIL_B],
                              linkers=[{"filaments": [0, 1], "positions": [0.5, 0.5]}],
                              motors=[{"filaments": [1, 0], "positions": [0.9, 0.9]}],
                              random_filaments={"count": 7, "monomers": 20}))
    summary = s.summary()
    assert summary["boundary"] == "box"
    assert summary["compartments"] == [2, 2, 2]
    assert summary["explicit_filaments"] == 2
    assert summary["random_filaments"] == 7
    assert summary["cylinders_explicit"] == 4
    assert summary["linkers"] == 1
    assert summary["motors"] == 1
    assert summary["pinned_beads"] == 1
    assert summary["external_forces"] == 1


# --------------------------------------------------------------------------------------------------
# Explicit filaments, linkers, motors, random filaments
# --------------------------------------------------------------------------------------------------


def test_filament_with_monomer_list():
    f = Scene.from_dict(scene(filaments=[{"beads": FIL_A["beads"], "monomers": [40, 12]}])).filaments[0]
    assert f.beads.shape == (3, 3)
    assert f.beads.dtype == float
    np.testing.assert_array_equal(f.beads, np.array(FIL_A["beads"]))
    np.testing.assert_array_equal(f.monomers, [40, 12])
    assert f.pinned == ()
    assert f.forces == {}


def test_filament_with_single_monomer_count_applies_to_every_cylinder():
    f = Scene.from_dict(scene(filaments=[FIL_A])).filaments[0]
    np.testing.assert_array_equal(f.monomers, [40, 40])
    assert f.monomers.dtype.kind == "i"


def test_filament_monomers_default_from_bead_spacing():
    beads = [[100.0, 100.0, 100.0], [208.0, 100.0, 100.0], [208.0, 127.0, 100.0]]
    f = Scene.from_dict(scene(filaments=[{"beads": beads}])).filaments[0]
    np.testing.assert_array_equal(f.monomers, [40, 10])


def test_pinned_and_forces_are_read():
    fil = {**FIL_A, "pinned": [0, 0],
           "forces": [{"bead": 1, "force": [1, 2, 3]}, {"bead": 2, "force": [0.0, -0.5, 0.0]}]}
    f = Scene.from_dict(scene(filaments=[fil])).filaments[0]
    assert f.pinned == (0,)  # sorted, duplicates removed
    assert f.forces == {1: (1.0, 2.0, 3.0), 2: (0.0, -0.5, 0.0)}


@pytest.mark.parametrize("forces, pinned, key", [
    ([{"bead": 1, "force": [1, 0, 0]}, {"bead": 1, "force": [0, 1, 0]}], [], "filaments[0].forces[1].bead"),
    ([{"bead": 1, "force": [1, 0, 0]}], [1], "filaments[0].forces[0].bead"),
])
def test_force_duplicates_and_forces_on_pinned_beads_are_rejected(forces, pinned, key):
    with pytest.raises(SceneError, match=re.escape(key)):
        Scene.from_dict(scene(filaments=[{**FIL_A, "pinned": pinned, "forces": forces}]))


def test_a_linker_must_join_two_filaments():
    with pytest.raises(SceneError, match=re.escape("linkers[0].filaments")):
        Scene.from_dict(scene(filaments=[FIL_A, FIL_B], linkers=[{"filaments": [1, 1], "positions": [0.1, 0.9]}]))


def test_linker_and_motor_are_read_with_defaults():
    s = Scene.from_dict(scene(filaments=[FIL_A, FIL_B],
                              linkers=[{"filaments": [0, 1], "positions": [0, 1]},
                                       {"filaments": [1, 0], "positions": [0.25, 0.75], "stiffness": 3,
                                        "rest_length": 30}],
                              motors=[{"filaments": [0, 1], "positions": [0.5, 0.5]}]))
    l0, l1 = s.linkers
    assert l0.filaments == (0, 1)
    assert l0.positions == (0.0, 1.0)
    assert l0.stiffness == 8.0
    assert l0.rest_length is None
    assert l1.filaments == (1, 0)
    assert l1.positions == (0.25, 0.75)
    assert l1.stiffness == 3.0
    assert l1.rest_length == 30.0
    (m,) = s.motors
    assert m.filaments == (0, 1)
    assert m.heads == 20
    assert m.stiffness_per_head == 2.5
    assert m.rest_length is None


def test_linker_stiffness_defaults_to_mechanics_linker_k():
    s = Scene.from_dict(scene(mechanics={"linker_k": 4.0, "motor_k_per_head": 1.5}, filaments=[FIL_A, FIL_B],
                              linkers=[{"filaments": [0, 1], "positions": [0.5, 0.5]}],
                              motors=[{"filaments": [0, 1], "positions": [0.5, 0.5]}]))
    assert s.linkers[0].stiffness == 4.0
    assert s.motors[0].stiffness_per_head == 1.5


def test_random_filaments_length_is_rounded_to_monomers():
    rf = Scene.from_dict(scene(random_filaments={"count": 10, "length": 540.0})).random_filaments
    assert rf.count == 10
    assert rf.monomers == 200
    rf = Scene.from_dict(scene(random_filaments={"count": 3, "monomers": 17})).random_filaments
    assert rf.monomers == 17


def test_random_filaments_that_just_fit_are_accepted():
    # Sphere of radius 500, shift 100: 800 nm of room across.
    s = Scene.from_dict({"boundary": {**SPHERE, "shift": 100.0}, "random_filaments": {"count": 1, "monomers": 296}})
    assert s.random_filaments.monomers * MONOMER_LENGTH_NM < 800.0


@pytest.mark.parametrize("boundary, bead", [
    (BOX, [0.0, 0.0, 0.0]),
    (BOX, [1000.0, 500.0, 1000.0]),
    (SPHERE, [500.0, 500.0, 0.0]),
    (CYLINDER, [500.0, 0.0, 150.0]),
    (CYLINDER, [500.0, 500.0, 300.0]),
], ids=["box-corner", "box-far-faces", "sphere-pole", "cylinder-side", "cylinder-top"])
def test_bead_on_the_wall_is_inside(boundary, bead):
    # Beads exactly on the wall are allowed; only beads strictly outside are errors.
    other = [500.0, 500.0, 150.0]
    Scene.from_dict({"boundary": boundary, "filaments": [{"beads": [other, bead], "monomers": 1}]})


def test_from_toml_reads_example(tmp_path):
    path = tmp_path / "scene.toml"
    path.write_text(
        """
[boundary]
shape = "disk"    # thin disk
radius = 1000.0
height = 300.0

[[filaments]]
beads = [[900.0, 1000.0, 150.0], [1008.0, 1000.0, 150.0]]
monomers = 40
pinned = [0]

[[filaments.forces]]
bead = 1
force = [0.0, 2.0, 0.0]

[[filaments]]
beads = [[900.0, 1040.0, 150.0], [1008.0, 1040.0, 150.0]]

[[linkers]]
filaments = [0, 1]
positions = [0.5, 0.5]
""",
        encoding="utf-8",
    )
    s = Scene.from_toml(path)
    assert s.boundary.shape == "cylinder"
    assert s.compartment_size == (500.0, 500.0, 400.0)
    assert len(s.filaments) == 2
    assert s.filaments[0].pinned == (0,)
    assert s.filaments[0].forces == {1: (0.0, 2.0, 0.0)}
    np.testing.assert_array_equal(s.filaments[1].monomers, [40])
    assert len(s.linkers) == 1
    assert s.source == path.read_text(encoding="utf-8")


def test_from_toml_reads_shipped_example():
    from pathlib import Path

    s = Scene.from_toml(Path(__file__).resolve().parents[1] / "examples" / "network_box.toml")
    assert s.boundary.shape == "box"
    assert s.random_filaments.count == 100
    assert s.random_filaments.monomers == 200
    assert s.mechanics.volume_k == 8.57


# --------------------------------------------------------------------------------------------------
# Error corpus: every message names the offending key
# --------------------------------------------------------------------------------------------------

OUTSIDE_BOX = [[500.0, 500.0, 500.0], [500.0, 1000.5, 500.0]]
OUTSIDE_SPHERE = [[500.0, 500.0, 500.0], [500.0, 500.0, 700.0], [900.0, 900.0, 900.0]]  # corner of bbox
OUTSIDE_CYLINDER_RADIALLY = [[100.0, 100.0, 150.0], [200.0, 200.0, 150.0]]  # inside bbox, outside r
OUTSIDE_CYLINDER_TOP = [[500.0, 500.0, 150.0], [500.0, 500.0, 250.0], [500.0, 500.0, 301.0]]

ERRORS = [
    # --- unknown keys
    ("unknown-top-level", scene(solver={"x": 1}), "solver"),
    ("unknown-boundary", {"boundary": {**BOX, "radius": 3.0}}, "boundary.radius"),
    ("unknown-height-on-sphere", {"boundary": {**SPHERE, "height": 3.0}}, "boundary.height"),
    ("unknown-mechanics", scene(mechanics={"bending_stiffness": 3.0}), "mechanics.bending_stiffness"),
    ("unknown-minimizer", scene(minimizer={"tolerance": 3.0}), "minimizer.tolerance"),
    ("unknown-compartments", scene(compartments={"count": 3}), "compartments.count"),
    ("unknown-filament", scene(filaments=[{**FIL_A, "color": "red"}]), "filaments[0].color"),
    ("unknown-second-filament", scene(filaments=[FIL_A, {**FIL_B, "pin": [0]}]), "filaments[1].pin"),
    ("unknown-force", scene(filaments=[{**FIL_A, "forces": [{"bead": 0, "force": [0, 0, 1], "torque": 1}]}]),
     "filaments[0].forces[0].torque"),
    ("unknown-linker", scene(filaments=[FIL_A, FIL_B], linkers=[{"filaments": [0, 1], "positions": [0, 0], "k": 1}]),
     "linkers[0].k"),
    ("unknown-motor", scene(filaments=[FIL_A, FIL_B], motors=[{"filaments": [0, 1], "positions": [0, 0], "nheads": 1}]),
     "motors[0].nheads"),
    ("unknown-random", scene(random_filaments={"count": 1, "monomers": 10, "length": 27.0}), "random_filaments.length"),
    # --- missing keys
    ("missing-boundary", {}, "boundary.shape"),
    ("missing-shape", {"boundary": {"size": [1, 1, 1]}}, "boundary.shape"),
    ("missing-box-size", {"boundary": {"shape": "box"}}, "boundary.size"),
    ("missing-sphere-radius", {"boundary": {"shape": "sphere"}}, "boundary.radius"),
    ("missing-cylinder-height", {"boundary": {"shape": "cylinder", "radius": 500.0}}, "boundary.height"),
    ("missing-beads", scene(filaments=[{"monomers": 3}]), "filaments[0].beads"),
    ("missing-linker-positions", scene(filaments=[FIL_A, FIL_B], linkers=[{"filaments": [0, 1]}]),
     "linkers[0].positions"),
    ("missing-random-count", scene(random_filaments={"monomers": 10}), "random_filaments.count"),
    ("missing-force-vector", scene(filaments=[{**FIL_A, "forces": [{"bead": 0}]}]), "filaments[0].forces[0].force"),
    # --- wrong types
    ("string-for-number", scene(mechanics={"bending_k": "672"}), "mechanics.bending_k"),
    ("string-for-radius", {"boundary": {**SPHERE, "radius": "500"}}, "boundary.radius"),
    ("bool-for-number", scene(mechanics={"stretching_k": True}), "mechanics.stretching_k"),
    ("bool-for-integer", scene(minimizer={"max_iterations": True}), "minimizer.max_iterations"),
    ("float-for-integer", scene(minimizer={"max_iterations": 10.0}), "minimizer.max_iterations"),
    ("bool-for-count", scene(random_filaments={"count": True, "monomers": 10}), "random_filaments.count"),
    ("bool-for-heads", scene(filaments=[FIL_A, FIL_B], motors=[{"filaments": [0, 1], "positions": [0, 0],
                                                                 "heads": False}]), "motors[0].heads"),
    ("bool-for-monomers", scene(filaments=[{**FIL_A, "monomers": True}]), "filaments[0].monomers"),
    ("bool-for-bead-index", scene(filaments=[{**FIL_A, "forces": [{"bead": True, "force": [0, 0, 1]}]}]),
     "filaments[0].forces[0].bead"),
    ("bool-in-pinned", scene(filaments=[{**FIL_A, "pinned": [True]}]), "filaments[0].pinned"),
    ("string-shape", {"boundary": {**BOX, "shape": "cube"}}, "boundary.shape"),
    ("boundary-not-table", {"boundary": "box"}, "boundary"),
    ("mechanics-not-table", scene(mechanics=5), "mechanics"),
    ("filaments-not-array", scene(filaments=FIL_A), "filaments"),
    ("box-size-too-short", {"boundary": {"shape": "box", "size": [1000, 1000]}}, "boundary.size"),
    ("box-size-string", {"boundary": {"shape": "box", "size": "1000"}}, "boundary.size"),
    ("compartment-size-too-long", scene(compartments={"size": [1, 2, 3, 4]}), "compartments.size"),
    ("linker-filaments-one", scene(filaments=[FIL_A, FIL_B], linkers=[{"filaments": [0], "positions": [0, 0]}]),
     "linkers[0].filaments"),
    ("linker-filaments-float", scene(filaments=[FIL_A, FIL_B], linkers=[{"filaments": [0, 1.0], "positions": [0, 0]}]),
     "linkers[0].filaments"),
    ("monomers-list-wrong-length", scene(filaments=[{**FIL_A, "monomers": [40]}]), "filaments[0].monomers"),
    ("one-bead", scene(filaments=[{"beads": [[500.0, 500.0, 500.0]]}]), "filaments[0].beads"),
    # --- non-positive or out-of-range constants
    ("zero-bending-k", scene(mechanics={"bending_k": 0}), "mechanics.bending_k"),
    ("negative-stretching-k", scene(mechanics={"stretching_k": -1.0}), "mechanics.stretching_k"),
    ("zero-linker-k", scene(mechanics={"linker_k": 0.0}), "mechanics.linker_k"),
    ("zero-motor-k", scene(mechanics={"motor_k_per_head": 0.0}), "mechanics.motor_k_per_head"),
    ("negative-volume-k", scene(mechanics={"volume_k": -1.0}), "mechanics.volume_k"),
    ("duty-ratio-above-1", scene(mechanics={"motor_duty_ratio": 1.5}), "mechanics.motor_duty_ratio"),
    ("nan-constant", scene(mechanics={"bending_k": math.nan}), "mechanics.bending_k"),
    ("inf-constant", scene(mechanics={"stretching_k": math.inf}), "mechanics.stretching_k"),
    ("zero-tolerance", scene(minimizer={"force_tolerance": 0.0}), "minimizer.force_tolerance"),
    ("zero-iterations", scene(minimizer={"max_iterations": 0}), "minimizer.max_iterations"),
    ("armijo-1", scene(minimizer={"armijo": 1.0}), "minimizer.armijo"),
    ("zero-repulsion", {"boundary": {**BOX, "repulsion": 0.0}}, "boundary.repulsion"),
    ("zero-screening", {"boundary": {**BOX, "screening_length": 0.0}}, "boundary.screening_length"),
    ("negative-shift", {"boundary": {**BOX, "shift": -1.0}}, "boundary.shift"),
    ("shift-too-large", {"boundary": {**BOX, "shift": 500.0}}, "boundary.shift"),
    ("zero-radius", {"boundary": {**SPHERE, "radius": 0.0}}, "boundary.radius"),
    ("negative-radius-cylinder", {"boundary": {**CYLINDER, "radius": -10.0}}, "boundary.radius"),
    ("zero-height", {"boundary": {**CYLINDER, "height": 0}}, "boundary.height"),
    ("zero-box-edge", {"boundary": {"shape": "box", "size": [1000, 0, 1000]}}, "boundary.size"),
    ("zero-compartment", scene(compartments={"size": [500, 500, 0]}), "compartments.size"),
    ("zero-linker-stiffness", scene(filaments=[FIL_A, FIL_B],
                                    linkers=[{"filaments": [0, 1], "positions": [0, 0], "stiffness": 0}]),
     "linkers[0].stiffness"),
    ("negative-rest-length", scene(filaments=[FIL_A, FIL_B],
                                   linkers=[{"filaments": [0, 1], "positions": [0, 0], "rest_length": -1}]),
     "linkers[0].rest_length"),
    ("zero-heads", scene(filaments=[FIL_A, FIL_B], motors=[{"filaments": [0, 1], "positions": [0, 0], "heads": 0}]),
     "motors[0].heads"),
    ("zero-length-random", scene(random_filaments={"count": 1, "length": 0.0}), "random_filaments.length"),
    ("one-monomer-random", scene(random_filaments={"count": 1, "monomers": 1}), "random_filaments.monomers"),
    ("negative-count-random", scene(random_filaments={"count": -1, "monomers": 10}), "random_filaments.count"),
    # --- volume exclusion cutoff must exceed a full cylinder (108 nm) by the switch below it (2 nm)
    ("volume-cutoff-108", scene(mechanics={"volume_cutoff": 108.0}), "mechanics.volume_cutoff"),
    ("volume-cutoff-109", scene(mechanics={"volume_cutoff": 109.9, "volume_range": 200}), "mechanics.volume_cutoff"),
    ("volume-cutoff-100", scene(mechanics={"volume_cutoff": 100}), "mechanics.volume_cutoff"),
    ("volume-range-0", scene(mechanics={"volume_range": 0}), "mechanics.volume_range"),
    ("volume-range-past-cutoff", scene(mechanics={"volume_range": 40}), "mechanics.volume_range"),
    # --- beads outside the boundary
    ("bead-outside-box", scene(filaments=[{"beads": OUTSIDE_BOX}]), "filaments[0].beads[1]"),
    ("bead-negative-box", scene(filaments=[FIL_A, {"beads": [[500, 500, 500], [500, 500, 450], [-1, 500, 500]],
                                                   "monomers": 1}]), "filaments[1].beads[2]"),
    ("bead-outside-sphere", {"boundary": SPHERE, "filaments": [{"beads": OUTSIDE_SPHERE, "monomers": 40}]},
     "filaments[0].beads[2]"),
    ("bead-outside-cylinder-radially", {"boundary": CYLINDER, "filaments": [{"beads": OUTSIDE_CYLINDER_RADIALLY}]},
     "filaments[0].beads[0]"),
    ("bead-above-cylinder", {"boundary": CYLINDER, "filaments": [{"beads": OUTSIDE_CYLINDER_TOP, "monomers": 37}]},
     "filaments[0].beads[2]"),
    ("bead-outside-disk", {"boundary": {**CYLINDER, "shape": "disk"},
                           "filaments": [{"beads": OUTSIDE_CYLINDER_RADIALLY}]}, "filaments[0].beads[0]"),
    # --- monomers per cylinder must be 1..40
    ("cylinder-0-monomers", scene(filaments=[{**FIL_A, "monomers": [40, 0]}]), "filaments[0].monomers[1]"),
    ("cylinder-41-monomers", scene(filaments=[{**FIL_A, "monomers": [40, 41]}]), "filaments[0].monomers[1]"),
    ("cylinder-41-monomers-single", scene(filaments=[{**FIL_A, "monomers": 41}]), "filaments[0].monomers[0]"),
    ("cylinder-0-monomers-single", scene(filaments=[{**FIL_A, "monomers": 0}]), "filaments[0].monomers[0]"),
    ("cylinder-too-long-from-spacing", scene(filaments=[{"beads": [[100, 100, 100], [100, 100, 230]]}]),
     "filaments[0].monomers[0]"),
    ("cylinder-too-short-from-spacing", scene(filaments=[{"beads": [[100, 100, 100], [100, 100, 101]]}]),
     "filaments[0].monomers[0]"),
    # --- pinned and forces
    ("pinned-out-of-range", scene(filaments=[{**FIL_A, "pinned": [3]}]), "filaments[0].pinned"),
    ("pinned-negative", scene(filaments=[{**FIL_A, "pinned": [-1]}]), "filaments[0].pinned"),
    ("pinned-not-list", scene(filaments=[{**FIL_A, "pinned": 0}]), "filaments[0].pinned"),
    ("force-bead-out-of-range", scene(filaments=[{**FIL_A, "forces": [{"bead": 3, "force": [0, 0, 1]}]}]),
     "filaments[0].forces[0].bead"),
    ("force-wrong-length", scene(filaments=[{**FIL_A, "forces": [{"bead": 0, "force": [0, 1]}]}]),
     "filaments[0].forces[0].force"),
    # --- linkers and motors
    ("linker-nonexistent-filament", scene(filaments=[FIL_A, FIL_B], linkers=[{"filaments": [0, 2],
                                                                              "positions": [0.5, 0.5]}]),
     "linkers[0].filaments"),
    ("linker-negative-filament", scene(filaments=[FIL_A, FIL_B], linkers=[{"filaments": [-1, 0],
                                                                           "positions": [0.5, 0.5]}]),
     "linkers[0].filaments"),
    ("linker-without-filaments", scene(linkers=[{"filaments": [0, 1], "positions": [0.5, 0.5]}]),
     "linkers[0].filaments"),
    ("second-linker-nonexistent", scene(filaments=[FIL_A, FIL_B],
                                        linkers=[{"filaments": [0, 1], "positions": [0.5, 0.5]},
                                                 {"filaments": [1, 5], "positions": [0.5, 0.5]}]),
     "linkers[1].filaments"),
    ("motor-nonexistent-filament", scene(filaments=[FIL_A], motors=[{"filaments": [0, 1], "positions": [0.5, 0.5]}]),
     "motors[0].filaments"),
    ("linker-position-above-1", scene(filaments=[FIL_A, FIL_B], linkers=[{"filaments": [0, 1],
                                                                          "positions": [0.5, 1.01]}]),
     "linkers[0].positions"),
    ("linker-position-negative", scene(filaments=[FIL_A, FIL_B], linkers=[{"filaments": [0, 1],
                                                                           "positions": [-0.1, 0.5]}]),
     "linkers[0].positions"),
    ("motor-position-above-1", scene(filaments=[FIL_A, FIL_B], motors=[{"filaments": [0, 1],
                                                                        "positions": [2, 0.5]}]),
     "motors[0].positions"),
    ("linker-one-position", scene(filaments=[FIL_A, FIL_B], linkers=[{"filaments": [0, 1], "positions": [0.5]}]),
     "linkers[0].positions"),
    # --- random filaments too long for the boundary (room = smallest extent - 2 shift)
    ("random-too-long-box", scene(random_filaments={"count": 5, "length": 810.0}), "random_filaments"),
    ("random-too-long-box-monomers", scene(random_filaments={"count": 5, "monomers": 297}), "random_filaments"),
    ("random-too-long-sphere", {"boundary": SPHERE, "random_filaments": {"count": 5, "length": 801.0}},
     "random_filaments"),
    ("random-too-long-cylinder", {"boundary": CYLINDER, "random_filaments": {"count": 5, "length": 110.0}},
     "random_filaments"),
    ("random-too-long-uneven-box", {"boundary": {"shape": "box", "size": [2000, 2000, 500]},
                                    "random_filaments": {"count": 1, "length": 310.0}}, "random_filaments"),
]


@pytest.mark.parametrize("data, key", [e[1:] for e in ERRORS], ids=[e[0] for e in ERRORS])
def test_error_names_the_key(data, key):
    with pytest.raises(SceneError) as info:
        Scene.from_dict(data)
    message = str(info.value)
    assert f"'{key}" in message, message
    assert "\n" not in message


def test_scene_error_is_a_value_error():
    assert issubclass(SceneError, ValueError)


def test_unknown_key_message_lists_allowed_keys():
    with pytest.raises(SceneError) as info:
        Scene.from_dict(scene(mechanics={"bending": 3.0}))
    assert "'mechanics.bending'" in str(info.value)
    assert "bending_k" in str(info.value)


def test_unknown_top_level_key_is_reported_even_with_valid_content():
    with pytest.raises(SceneError, match="'filament'"):
        Scene.from_dict(scene(filaments=[FIL_A], filament=[FIL_B]))


def test_from_dict_does_not_mutate_its_input():
    data = scene(filaments=[FIL_A, FIL_B], linkers=[{"filaments": [0, 1], "positions": [0.5, 0.5]}])
    before = copy.deepcopy(data)
    Scene.from_dict(data)
    assert data == before


# --- list elements are named by index, like beads[i] and monomers[i] elsewhere in the messages

ELEMENT_ERRORS = [
    ("bead-coordinate-string", scene(filaments=[{"beads": [[500, 500, 500], [500, "x", 600]]}]),
     "filaments[0].beads[1]"),
    ("bead-two-coordinates", scene(filaments=[{"beads": [[500, 500, 500], [500, 600]]}]), "filaments[0].beads[1]"),
    ("bead-not-list", scene(filaments=[{"beads": [[500, 500, 500], [500, 500, 600], 5]}]), "filaments[0].beads[2]"),
    ("monomer-float", scene(filaments=[{**FIL_A, "monomers": [40, 39.5]}]), "filaments[0].monomers[1]"),
    ("monomer-string", scene(filaments=[{**FIL_A, "monomers": ["40", 40]}]), "filaments[0].monomers[0]"),
    ("box-size-string-element", {"boundary": {"shape": "box", "size": [1000, "1000", 1000]}}, "boundary.size[1]"),
]


@pytest.mark.parametrize("data, key", [e[1:] for e in ELEMENT_ERRORS], ids=[e[0] for e in ELEMENT_ERRORS])
def test_element_error_names_the_index(data, key):
    with pytest.raises(SceneError) as info:
        Scene.from_dict(data)
    assert f"'{key}" in str(info.value), str(info.value)


# --- from_dict accepts Python values TOML cannot express; None must not slip past validation

@pytest.mark.parametrize("data, key", [
    (scene(mechanics={"bending_k": None}), "mechanics.bending_k"),
    ({"boundary": {**SPHERE, "radius": None}}, "boundary.radius"),
    (scene(compartments={"size": None}), "compartments.size"),
], ids=["bending_k", "radius", "compartment-size"])
def test_none_is_rejected(data, key):
    with pytest.raises(SceneError) as info:
        Scene.from_dict(data)
    assert f"'{key}" in str(info.value)


# --------------------------------------------------------------------------------------------------
# TOML files
# --------------------------------------------------------------------------------------------------


def test_bad_toml_syntax(tmp_path):
    path = tmp_path / "broken.toml"
    path.write_text('[boundary\nshape = "box"\n', encoding="utf-8")
    with pytest.raises(SceneError) as info:
        Scene.from_toml(path)
    message = str(info.value)
    assert "not valid TOML" in message
    assert str(path) in message
    assert "line 1" in message


def test_bad_toml_value(tmp_path):
    path = tmp_path / "broken.toml"
    path.write_text('[boundary]\nshape = box\n', encoding="utf-8")
    with pytest.raises(SceneError, match="not valid TOML"):
        Scene.from_toml(path)


def test_missing_file(tmp_path):
    path = tmp_path / "nope.toml"
    with pytest.raises(SceneError) as info:
        Scene.from_toml(path)
    assert str(path) in str(info.value)
    assert "cannot read" in str(info.value)


def test_directory_instead_of_file(tmp_path):
    with pytest.raises(SceneError, match="cannot read"):
        Scene.from_toml(tmp_path)


def test_file_that_is_not_utf8(tmp_path):
    path = tmp_path / "binary.toml"
    path.write_bytes(b"\xff\xfe[boundary]\n")
    with pytest.raises(SceneError) as info:
        Scene.from_toml(path)
    assert str(path) in str(info.value)


def test_toml_errors_name_the_key(tmp_path):
    path = tmp_path / "scene.toml"
    path.write_text('[boundary]\nshape = "sphere"\nradius = 500.0\n\n[mechanics]\nbending_k = -3\n', encoding="utf-8")
    with pytest.raises(SceneError, match=r"'mechanics\.bending_k'"):
        Scene.from_toml(path)


def test_from_toml_accepts_str_path(tmp_path):
    path = tmp_path / "scene.toml"
    path.write_text('[boundary]\nshape = "sphere"\nradius = 500.0\n', encoding="utf-8")
    assert Scene.from_toml(str(path)).boundary.radius == 500.0
