"""Structure-of-arrays state: capacities that grow without losing rows, arrays built from a scene, and
random filaments placed reproducibly inside the shifted boundary."""

import numpy as np
import pytest
import warp as wp

from conftest import make_sim
from warpmedyan import Scene, Simulation
from warpmedyan.state import GROWTH_THRESHOLD, EntityArrays, split_monomers


def test_growth_keeps_every_row(device):
    group = EntityArrays({"x": (wp.vec3d, ()), "pair": (wp.int32, (2,))}, capacity=8, device=device)
    rows_x = np.arange(30, dtype=float).reshape(10, 3)
    rows_p = np.arange(20).reshape(10, 2)
    group.append(x=rows_x[:5], pair=rows_p[:5])
    assert group.capacity == 8
    group.append(x=rows_x[5:], pair=rows_p[5:])  # 10 > 0.9 * 8: grows
    assert group.count == 10 and group.capacity >= 10 / GROWTH_THRESHOLD
    assert group.host("x") == pytest.approx(rows_x)
    assert np.array_equal(group.host("pair"), rows_p)
    capacity = group.capacity
    group.reserve(group.count)  # enough room already: no reallocation
    assert group.capacity == capacity


def test_split_monomers():
    assert split_monomers(100) == [40, 40, 20]
    assert split_monomers(80) == [40, 40]
    assert split_monomers(7) == [7]


def test_arrays_built_from_a_scene(device):
    a = np.array([[100, 100, 100], [208, 100, 100], [262, 100, 100]], float)
    b = np.array([[100, 200, 100], [127, 200, 100]], float)
    link = {"filaments": [0, 1], "positions": [0.75, 0.5]}  # 45 of 60 monomers: cylinder 1 at 5/20
    sim = make_sim([(a, [40, 20]), (b, 10)], device=device, box=500.0, linkers=[link])
    st = sim.state
    assert st.beads.count == 5 and st.cylinders.count == 3 and st.filaments.count == 2
    assert st.cylinders.host("bead0").tolist() == [0, 1, 3]
    assert st.cylinders.host("bead1").tolist() == [1, 2, 4]
    assert st.cylinders.host("next").tolist() == [1, -1, -1]
    assert st.cylinders.host("filament").tolist() == [0, 0, 1]
    assert st.filaments.host("pointed").tolist() == [0, 2] and st.filaments.host("barbed").tolist() == [1, 2]
    assert st.linkers.host("end_cyl").tolist() == [[1, 2]]
    assert st.linkers.host("end_frac") == pytest.approx(np.array([[0.25, 0.5]]))
    p = a[1] + 0.25 * (a[2] - a[1])
    q = b[0] + 0.5 * (b[1] - b[0])
    assert st.linkers.host("rest_length") == pytest.approx([np.linalg.norm(p - q)])  # distance at build


def random_scene(count=40):
    return Scene.from_dict({"boundary": {"shape": "cylinder", "radius": 1000.0, "height": 400.0, "shift": 100.0},
                            "random_filaments": {"count": count, "length": 150.0}})


def test_random_filaments_inside_the_shifted_boundary_and_reproducible():
    scene = random_scene()
    one, two, other = (Simulation(scene, device="cpu", seed=s) for s in (9, 9, 10))
    x = one.bead_positions()
    assert scene.boundary.wall_distance(x).min() >= scene.boundary.shift
    assert np.array_equal(x, two.bead_positions())
    assert not np.array_equal(x, other.bead_positions())
    assert one.state.filaments.count == 40 and one.state.cylinders.count == 80  # 56 monomers: 40 + 16


def test_seed_is_drawn_and_recorded_when_not_given():
    sim = Simulation(random_scene(3), device="cpu")
    again = Simulation(random_scene(3), device="cpu", seed=sim.seed)
    assert np.array_equal(sim.bead_positions(), again.bead_positions())
