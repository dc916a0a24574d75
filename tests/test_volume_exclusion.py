"""Volume exclusion: the closed form against adaptive double quadrature (random and near-degenerate
pairs), additivity when a cylinder is split, gradients, the interaction range (closest approach), the
candidate list and the skip rule."""

import numpy as np
import pytest
import warp as wp

try:  # the adaptive quadrature reference (scipy is a test extra; the CUDA machine may lack it)
    from scipy import integrate
except ImportError:
    integrate = None

import reference as ref
from conftest import TOLERANCE, finite_difference_forces, make_sim, relative_error

from warpmedyan import Scene, Simulation
from warpmedyan.kernels import volume_exclusion as kv

K = 1.0e5 / 108.0**2
DELTA = 0.1  # nm, the default regularization
C = 1000.0
RANGE = 27.0  # nm, the default volume_range
CUTOFF = 135.0  # nm, the default volume_cutoff (of the midpoints)
NO_RANGE = {"volume_range": 135.0}
"""A volume_range at the cutoff: the closest-approach test removes nothing (the closed form's own tests)."""


needs_scipy = pytest.mark.skipif(integrate is None, reason="scipy is not installed")


def quadrature(x1, x2, y1, y2, k=K, delta=DELTA):
    """k |u| |v| ∬ ds dt / (|r|² + δ²)² by scipy's adaptive quadrature (relative error ~1e-11)."""
    x1, x2, y1, y2 = map(np.asarray, (x1, x2, y1, y2))
    u, v, w = x2 - x1, y2 - y1, x1 - y1

    def f(t, s):
        r = w + s * u - t * v
        return 1.0 / (r @ r + delta**2) ** 2

    val, _ = integrate.dblquad(f, 0, 1, 0, 1, epsabs=0, epsrel=1e-12)
    return k * np.linalg.norm(u) * np.linalg.norm(v) * val


def pair_sim(x1, x2, y1, y2, device="cpu", precision="float64", mechanics=NO_RANGE):
    """Two one-cylinder filaments; the cylinders' monomer counts do not matter for this term."""
    a = np.array([x1, x2], float) + C
    b = np.array([y1, y2], float) + C
    return make_sim([(a, 20), (b, 20)], device=device, precision=precision, box=3000.0, mechanics=mechanics)


def kernel_energy(x1, x2, y1, y2, device="cpu", mechanics=NO_RANGE):
    return pair_sim(x1, x2, y1, y2, device, mechanics=mechanics).energy()["volume_exclusion"]


DEGENERATE = {
    # name: (x1, x2, y1, y2, relative tolerance)
    "skew_perpendicular_5nm": ([0, -50, 0], [0, 50, 0], [-50, 0, 5], [50, 0, 5], 1e-9),
    "coplanar_crossing": ([0, -50, 0], [0, 50, 0], [-50, 0, 0], [50, 0, 0], 1e-9),
    "coplanar_far": ([0, 0, 0], [100, 0, 0], [0, 30, 0], [80, 60, 0], 1e-9),
    "coplanar_T_junction": ([0, 0, 0], [100, 0, 0], [50, 3, 0], [50, 80, 0], 1e-9),
    "collinear_gap": ([0, 0, 0], [100, 0, 0], [110, 0, 0], [200, 0, 0], 1e-9),
    "touching_ends": ([0, 0, 0], [100, 0, 0], [100, 0, 0], [100, 100, 0], 1e-9),
    "parallel_offset": ([0, 0, 0], [100, 0, 0], [20, 5, 0], [120, 5, 0], 1e-9),
    "antiparallel_offset": ([0, 0, 0], [100, 0, 0], [120, 5, 0], [20, 5, 0], 1e-9),
    "parallel_unequal": ([0, 0, 0], [108, 0, 0], [30, 0, 4], [57, 0, 4], 1e-9),
    "coincident": ([0, 0, 0], [100, 0, 0], [0, 0, 0], [100, 0, 0], 1e-9),
    "near_parallel_1e-4": ([0, 0, 0], [100, 0, 0], [20, 5, 0.3], [120, 5.01, 0.3], 1e-8),
    "near_parallel_1e-6": ([0, 0, 0], [100, 0, 0], [20, 1, 0.3], [120, 1.0001, 0.3], 2e-6),
    "near_parallel_3e-8": ([0, 0, 0], [100, 0, 0], [20, 1, 0.3], [120, 1 + 3e-6, 0.3], 2e-6),
    "near_parallel_1e-10": ([0, 0, 0], [100, 0, 0], [20, 5, 1], [120, 5 + 1e-8, 1], 2e-6),
    "crossing_at_1nm": ([0, -50, 0], [0, 50, 0], [-30, 0, 1], [70, 20, 1], 1e-9),
    "short_cylinders": ([0, 0, 0], [2.7, 0, 0], [1, 3, 0], [1, 3, 2.7], 1e-9),
}


@wp.kernel
def _arctan2_kernel(y: wp.array(dtype=wp.float64), x: wp.array(dtype=wp.float64), out: wp.array(dtype=wp.float64)):
    i = wp.tid()
    out[i] = kv.arctan2(y[i], x[i])


def test_arctan2_within_two_ulp_of_the_library(device):
    """The closed form's polynomial atan2 against numpy's (the C library's, correctly rounded to within
    an ulp): 200,000 random points with |y| and |x| over 16 decades each in all four quadrants; 200,000 whose
    ratio |y|/|x| lies densely around the reduction's switches at 1/2 and 2 (and π/8, 3π/8); the axes; and
    0, where atan2(0, 0) is 0, and −0 counts as +0."""
    rng = np.random.default_rng(7)
    n = 200_000
    y = rng.standard_normal(n) * 10.0 ** rng.uniform(-8, 8, n)
    x = rng.standard_normal(n) * 10.0 ** rng.uniform(-8, 8, n)
    ratio = np.concatenate([rng.uniform(0.3, 0.7, n // 4), rng.uniform(1.5, 2.6, n // 4),
                            rng.uniform(0.0, 4.0, n // 2)])
    scale = 10.0 ** rng.uniform(-6, 6, n)
    sign_y, sign_x = rng.choice([-1.0, 1.0], n), rng.choice([-1.0, 1.0], n)
    edges = np.array([0.0, 0.5, 2.0, np.tan(np.pi / 8), np.tan(3 * np.pi / 8), 1.0])
    ey = np.concatenate([edges, np.nextafter(edges, 1), np.nextafter(edges, -1)[1:], [1.0, 0.0, -1.0, 3.0, 0.0]])
    ex = np.concatenate([np.ones(17), [0.0, -1.0, 0.0, -1e-300, 0.0]])
    y = np.concatenate([y, sign_y * ratio * scale, ey, -ey, ey, -ey])
    x = np.concatenate([x, sign_x * scale, ex, ex, -ex, -ex])
    out = wp.zeros(len(y), dtype=wp.float64, device=device)
    wp.launch(_arctan2_kernel, len(y), [wp.array(y, dtype=wp.float64, device=device),
                                        wp.array(x, dtype=wp.float64, device=device)], [out], device=device)
    got, want = out.numpy(), np.arctan2(y + 0.0, x)  # y + 0.0: −0 is taken as +0
    both_zero = (y == 0) & (x == 0)
    assert np.all(got[both_zero] == 0.0)
    ulp = np.abs(got - want)[~both_zero] / np.spacing(np.abs(want[~both_zero]))
    assert ulp.max() <= 2.0


@needs_scipy
@pytest.mark.parametrize("name", sorted(DEGENERATE))
def test_near_degenerate_pairs_against_quadrature(name):
    *ends, tol = DEGENERATE[name]
    assert kernel_energy(*ends) == pytest.approx(quadrature(*ends), rel=tol)


@needs_scipy
def test_random_pairs_against_quadrature():
    rng = np.random.default_rng(7)
    worst = 0.0
    for _ in range(25):
        ends = rng.normal(scale=25.0, size=(4, 3))
        worst = max(worst, abs(kernel_energy(*ends) / quadrature(*ends) - 1.0))
    assert worst < 1e-9


def test_additivity_when_a_cylinder_is_split(device):
    x = np.array([[0, 0, 0], [100, 10, 0]], float) + C
    y = np.array([[20, -40, 6], [70, 60, -3]], float) + C
    whole = make_sim([(x, 37), (y, 40)], device=device, box=3000.0, mechanics=NO_RANGE).energy()["volume_exclusion"]
    for frac in (0.5, 0.23):
        mid = y[0] + frac * (y[1] - y[0])
        split = make_sim([(x, 37), (np.array([y[0], mid, y[1]]), [20, 20])], device=device, box=3000.0,
                         mechanics=NO_RANGE)
        assert split.energy()["volume_exclusion"] == pytest.approx(whole, rel=1e-10)


def test_closed_form_continuous_across_the_parallel_switch():
    # sin θ = 1e-7 is the switch (sin²θ = 1e-14): energies just either side agree to 2e-6
    below = kernel_energy([0, 0, 0], [100, 0, 0], [20, 2, 0.5], [120, 2 + 0.9e-5, 0.5])
    above = kernel_energy([0, 0, 0], [100, 0, 0], [20, 2, 0.5], [120, 2 + 1.1e-5, 0.5])
    assert below == pytest.approx(above, rel=2e-6)


def _translation_fd(sim, beads, h=1e-5):
    """−dE/dε for rigid translations of ``beads`` along x, y, z (keeps parallel pairs parallel)."""
    x0 = sim.bead_positions()
    out = np.zeros(3)
    for k in range(3):
        values = []
        for sign in (1, -1):
            x = x0.copy()
            x[beads, k] += sign * h
            sim.set_bead_positions(x)
            values.append(sim.energy()["volume_exclusion"])
        out[k] = -(values[0] - values[1]) / (2 * h)
    sim.set_bead_positions(x0)
    return out


@pytest.mark.parametrize("name", ["parallel_offset", "antiparallel_offset", "coplanar_crossing",
                                  "coincident", "touching_ends"])
def test_gradient_in_degenerate_configurations(name, device):
    *ends, _ = DEGENERATE[name]
    sim = make_sim([(np.array(ends[:2], float) + C, 37), (np.array(ends[2:], float) + C, 37)], device=device,
                   box=3000.0, mechanics={"stretching_k": 1e-12, "bending_k": 1e-12, **NO_RANGE})
    f = sim.forces()
    expected = _translation_fd(sim, [2, 3])
    # finite differences resolve forces to ~1e-16 E / h; allow that on top of the relative error
    noise = 1e-10 * sim.energy()["volume_exclusion"]
    assert f[2] + f[3] == pytest.approx(expected, rel=1e-5, abs=noise + 1e-6 * np.abs(f).max())
    assert np.abs(f.sum(axis=0)).max() < 1e-8 * max(np.abs(f).max(), 1e-12)


# (x1, x2, y1, y2, closest approach in nm, derived by hand), each placed at distances h = 27 ∓ 0.1 nm
RANGE_CASES = {
    # skew cylinders crossing at right angles, h apart along z: their midpoints are the closest points
    "skew_crossing": lambda h: ([0, -50, 0], [0, 50, 0], [-50, 0, h], [50, 0, h]),
    # parallel, side by side, h apart: every point of the overlap is h from the other axis
    "parallel": lambda h: ([0, 0, 0], [100, 0, 0], [20, h, 0], [120, h, 0]),
    # collinear, end to end with a gap h
    "collinear": lambda h: ([0, 0, 0], [100, 0, 0], [100 + h, 0, 0], [200 + h, 0, 0]),
    # T: y's end is h from the middle of x
    "T_junction": lambda h: ([0, 0, 0], [100, 0, 0], [50, h, 0], [50, h + 80, 0]),
    # end to end off axis: x2 = (100, 0, 0) is closest to y1 = (100 + 0.6h, 0.8h, 0), h away
    "ends": lambda h: ([0, 0, 0], [100, 0, 0], [100 + 0.6 * h, 0.8 * h, 0], [150 + 0.6 * h, 80 + 0.8 * h, 0]),
}


SWITCH = 2.0  # nm, kernels/volume_exclusion.py RANGE_SWITCH: the last stretch of the range


@pytest.mark.parametrize("name", sorted(RANGE_CASES))
def test_pairs_are_switched_off_over_the_last_nm_of_the_range(name):
    # with the default volume_range: the closed form's energy up to RANGE − SWITCH, then S(τ) of it with
    # S = 1 − 10τ³ + 15τ⁴ − 6τ⁵ (S(1/4) = 0.896484375, S(1/2) = 1/2, S(3/4) = 0.103515625), none beyond
    def energies(h):
        ends = RANGE_CASES[name](h)
        assert ref.closest_approach(*map(np.array, ends)) == pytest.approx(h, rel=1e-12)
        return kernel_energy(*ends, mechanics={}), kernel_energy(*ends)
    switched, full = energies(RANGE - SWITCH - 0.1)
    assert switched == pytest.approx(full, rel=1e-14) and full > 0.0
    for tau, s in ((0.25, 0.896484375), (0.5, 0.5), (0.75, 0.103515625)):
        switched, full = energies(RANGE - SWITCH + tau * SWITCH)
        assert switched == pytest.approx(s * full, rel=1e-12)
    switched, full = energies(RANGE + 0.1)
    assert switched == 0.0 and full > 0.0


def test_the_energy_goes_to_zero_at_the_range():
    # full cylinders side by side lose the most energy at a sharp range: k ∬ dξ dη / (h² + δ² + (ξ − η)²)²
    # over [0, 108]² (Gauss–Legendre), 0.062 pN·nm at 27 nm. The switch starts from the full value at
    # RANGE − SWITCH and leaves (10 (1e-6/2)³) of it 1e-6 nm inside the range
    g, w = np.polynomial.legendre.leggauss(400)
    xi, wi = 54.0 * (g + 1.0), 54.0 * w

    def side_by_side(h):
        return K * np.einsum("i,j,ij->", wi, wi, 1.0 / (h * h + DELTA**2 + (xi[:, None] - xi[None, :]) ** 2) ** 2)

    def ends(h):
        return ([0, 0, 0], [108, 0, 0], [0, h, 0], [108, h, 0])
    assert 0.05 < side_by_side(RANGE) < 0.07
    start = RANGE - SWITCH
    assert kernel_energy(*ends(start), mechanics={}) == pytest.approx(side_by_side(start), rel=1e-6)
    near = RANGE - 1e-6
    assert 0.0 < kernel_energy(*ends(near), mechanics={}) < 2e-18 * side_by_side(near)


@pytest.mark.parametrize("name", sorted(RANGE_CASES))
def test_forces_are_the_gradient_within_the_switch(name, device):
    # 0.6 nm inside the range, against central differences of the energy: every bead's force where the
    # closest points are unique; for the parallel pair, where they are not (the closest approach has a kink
    # there, so S(d) U is continuous but not differentiable in a tilt), each cylinder's net force
    *ends, = map(np.array, RANGE_CASES[name](RANGE - 0.6))
    sim = make_sim([(np.array(ends[:2], float) + C, 37), (np.array(ends[2:], float) + C, 37)], device=device,
                   box=3000.0, mechanics={"stretching_k": 1e-12, "bending_k": 1e-12})
    f = sim.forces()
    assert np.abs(f).max() > 1e-4
    if name == "parallel":
        for beads in ([0, 1], [2, 3]):
            assert f[beads].sum(axis=0) == pytest.approx(_translation_fd(sim, beads), rel=1e-6, abs=1e-9)
    else:
        assert f == pytest.approx(finite_difference_forces(sim, h=1e-4), rel=1e-6, abs=1e-6 * np.abs(f).max())


def cutoff_pair(m):
    """A skew pair of full-length cylinders whose midpoints are m nm apart, (54, 0, 0) and (54, 0, 0) +
    m (0.6, 0.64, 0.48) (a unit vector), and whose closest approach (about 75 nm at m = 134 nm) is far below the
    cutoff: in the model before the range (volume_range ≥ volume_cutoff) only the midpoints end it."""
    e = np.array([0.6, 0.64, 0.48])
    y_mid = np.array([54.0, 0.0, 0.0]) + m * e
    return [0, 0, 0], [108, 0, 0], (y_mid + [0, -54, 0]).tolist(), (y_mid + [0, 54, 0]).tolist()


def test_the_cutoff_switches_pairs_off_by_their_midpoints():
    # with volume_range at the cutoff: the closed form's energy up to CUTOFF − SWITCH, S(τ) of it in the
    # cutoff's last SWITCH nm of the midpoints' distance m (S(1/2) = 1/2), 0 from the cutoff on; the
    # energy goes to 0 continuously (S ~ 10 (1e-6/2)³ a micron inside), where a sharp cutoff dropped it whole
    def energies(m):
        ends = cutoff_pair(m)
        assert ref.midpoint_distance(*map(np.array, ends)) == pytest.approx(m, rel=1e-12)
        return kernel_energy(*ends), kernel_energy(*ends, mechanics={"volume_range": 1e4, "volume_cutoff": 1e4})
    switched, full = energies(CUTOFF - SWITCH - 0.1)
    assert switched == pytest.approx(full, rel=1e-14) and full > 0.0
    switched, full = energies(CUTOFF - 0.5 * SWITCH)
    assert switched == pytest.approx(0.5 * full, rel=1e-12)
    switched, full = energies(CUTOFF - 1e-6)
    assert 0.0 < switched < 2e-18 * full
    switched, full = energies(CUTOFF + 0.1)
    assert switched == 0.0 and full > 0.0


def test_forces_are_the_gradient_within_the_cutoff_switch(device):
    # 0.6 nm inside the cutoff, against central differences of the energy
    ends = np.array(cutoff_pair(CUTOFF - 0.6), float) + C
    sim = make_sim([(ends[:2], 40), (ends[2:], 40)], device=device, box=3000.0,
                   mechanics={**NO_RANGE, "stretching_k": 1e-12, "bending_k": 1e-12})
    f = sim.forces()
    assert np.abs(f).max() > 1e-9
    assert f == pytest.approx(finite_difference_forces(sim, h=1e-4), rel=1e-6, abs=1e-6 * np.abs(f).max())


def test_a_pair_at_the_edge_of_the_range_does_not_stall_the_minimizer(device):
    # The one free bead is a filament's tip, on a cylinder of 2 monomers compressed by 1e-3 nm (stretching
    # stiffness 100 pN/nm · 108 nm / 5.4 nm = 2,000 pN/nm: 2 pN), pointing at a full cylinder 1e-4 nm beyond
    # the range; relaxing it moves the tip into the range. A sharp range would add the pair's whole energy
    # there (about 3e-3 pN·nm) while the compression holds only ½ k δ² = 1e-3 pN·nm: the line search then
    # finds no lower energy along the force, and the minimization stalls at the edge with 1.8 pN (as it did
    # 400 times in a GPU run of the paper's disk). The switch is smooth, so it converges inside the range.
    tip = 5.4 - 1e-3
    a = np.array([[0, 0, 0], [108, 0, 0], [108 + tip, 0, 0]], float) + C
    b = np.array([[108 + tip + RANGE + 1e-4, -54, 0], [108 + tip + RANGE + 1e-4, 54, 0]], float) + C
    sim = Simulation(Scene.from_dict({
        "boundary": {"shape": "box", "size": [3000.0] * 3, "shift": 10.0},
        "filaments": [{"beads": a.tolist(), "monomers": [40, 2], "pinned": [0, 1]},
                      {"beads": b.tolist(), "monomers": 40, "pinned": [0, 1]}]}), device=device)
    assert np.abs(sim.forces()[2]).max() == pytest.approx(2.0, rel=1e-3)
    result = sim.minimize()
    assert result.converged and result.max_force < sim.scene.minimizer.force_tolerance
    x = sim.bead_positions()
    assert ref.closest_approach(x[1], x[2], x[3], x[4]) < RANGE


def network(device, precision="float64", seed=11, mechanics=None):
    rng = np.random.default_rng(seed)
    fils = []
    for _ in range(25):
        start = rng.uniform(800, 1200, size=3)
        d = rng.normal(size=3)
        fils.append((start + np.arange(5)[:, None] * 54.0 * d / np.linalg.norm(d), 20))
    return make_sim(fils, device=device, precision=precision, box=2000.0, mechanics=mechanics or {})


def reference_pairs(sim, x, cutoff=None, reach=np.inf):
    """The brute-force pair list (tests/reference.py) of ``sim``'s cylinders at positions ``x``: midpoints
    closer than ``cutoff`` (default the scene's), closest approach below ``reach``."""
    cyl = sim.state.cylinders
    cutoff = sim.scene.mechanics.volume_cutoff if cutoff is None else cutoff
    return ref.exclusion_pairs(x, cyl.host("bead0"), cyl.host("bead1"), cyl.host("filament"), cyl.host("position"),
                               cutoff, reach=reach)


def test_candidate_list_matches_brute_force(device):
    sim = network(device)
    sim.energy()
    x = sim.bead_positions()
    got = sim.forcefield.pairs.pairs.numpy()[: sim.forcefield.pairs.count]
    skin = sim.forcefield.pairs.skin
    cutoff, reach = sim.scene.mechanics.volume_cutoff + skin, sim.scene.mechanics.volume_range + skin
    want = reference_pairs(sim, x, cutoff, reach)
    everything = reference_pairs(sim, x, cutoff)
    assert len(want) > 20 and len(everything) > len(want)  # the closest approach leaves some out
    assert sorted(map(tuple, got)) == sorted(map(tuple, want))


def test_candidates_by_closest_approach_change_nothing(device):
    # the list leaves out pairs farther than volume_range + skin apart; those contribute nothing, so
    # energies and forces are those of a list by midpoints alone: bit for bit on the CPU (same pairs,
    # same order), to rounding on a GPU, whose atomics sum in the threads' order
    sim = network(device, seed=13)
    e, f = sim.energy(), sim.forces()
    listed = sim.forcefield.pairs.count
    sim.forcefield.pairs.reach = np.inf
    e_all, f_all = sim.energy(), sim.forces()
    assert sim.forcefield.pairs.count > listed
    if device == "cpu":
        assert e_all == e and np.array_equal(f_all, f)
    else:
        assert e_all == pytest.approx(e, rel=1e-12)
        np.testing.assert_allclose(f_all, f, rtol=0.0, atol=1e-9 * np.abs(f).max())


def _stale_list_energy(sim):
    """The volume-exclusion energy at the current positions from the candidate list as last built."""
    ff = sim.forcefield
    ff.stats.zero_()
    ff.launch(sim.state.beads.x, wp.zeros(sim.state.beads.capacity, dtype=sim.state.vec3, device=sim.device), False)
    ff.fold()
    return ff.energies(ff.read_summary())["volume_exclusion"]


def test_candidate_list_stays_complete_within_half_the_skin(device):
    # every bead moved by just under skin/2 since the build (the minimizer's rebuild rule): pairs have
    # entered the range, and the list as built gives the energy of a fresh one
    sim = network(device, seed=14)
    skin = sim.forcefield.pairs.skin
    x0 = sim.bead_positions()
    e0 = sim.energy()["volume_exclusion"]  # builds the list at x0
    rng = np.random.default_rng(5)
    entered = 0
    for _ in range(5):
        d = rng.normal(size=x0.shape)
        sim.set_bead_positions(x0 + 0.4999 * skin * d / np.linalg.norm(d, axis=1, keepdims=True))
        stale = _stale_list_energy(sim)
        fresh = sim.energy()["volume_exclusion"]  # rebuilds the list
        assert stale == pytest.approx(fresh, rel=1e-12)
        now, before = reference_pairs(sim, sim.bead_positions(), reach=RANGE), reference_pairs(sim, x0, reach=RANGE)
        entered += len(set(map(tuple, now)) - set(map(tuple, before)))
        sim.set_bead_positions(x0)
        assert sim.energy()["volume_exclusion"] == e0  # and the list is built at x0 again
    assert entered > 10


def _pruned_energy(sim):
    """The volume-exclusion energy at the current positions over the active list as last pruned."""
    ff = sim.forcefield
    ff.stats.zero_()
    ff.launch(sim.state.beads.x, wp.zeros(sim.state.beads.capacity, dtype=sim.state.vec3, device=sim.device), False,
              pruned=True)
    ff.fold()
    return ff.energies(ff.read_summary())["volume_exclusion"]


def test_the_active_list_holds_the_pairs_within_reach_and_the_margin(device):
    # pruned at x0 with a margin m, the active list is the brute-force list within cutoff + m and range + m,
    # in the candidate list's order on the CPU; after every bead moved by just under m/2 it still gives
    # the energy of a fresh list (pairs have entered the range), and at x0 that of the full list, bit for bit
    sim = network(device, seed=16)
    ff, margin = sim.forcefield, 8.0
    pairs, mech, x = ff.pairs, sim.scene.mechanics, sim.state.beads.x
    x0 = sim.bead_positions()
    e0 = sim.energy()["volume_exclusion"]  # builds the list at x0
    pairs.forget_active(x)
    pairs.active_due.fill_(1)  # as lbfgs_next flags it before a trial, emptying the list
    pairs.active_counter.zero_()
    ff.prune_pairs(x, margin)
    active = pairs.active.numpy()[: int(pairs.active_counter.numpy()[0])]
    want = reference_pairs(sim, x0, mech.volume_cutoff + margin, RANGE + margin)
    assert len(want) > 10 and pairs.count > len(want)  # the prune leaves candidates out
    assert sorted(map(tuple, active)) == sorted(map(tuple, want))
    if device == "cpu":  # one thread appends in order, so the sums run in the same order as over the full list
        kept = set(map(tuple, want))
        assert [tuple(r) for r in active] == [tuple(r) for r in pairs.pairs.numpy()[: pairs.count] if tuple(r) in kept]
        assert _pruned_energy(sim) == e0
    else:
        assert _pruned_energy(sim) == pytest.approx(e0, rel=1e-12)
    rng = np.random.default_rng(6)
    entered = 0
    for _ in range(5):
        d = rng.normal(size=x0.shape)
        sim.set_bead_positions(x0 + 0.4999 * margin * d / np.linalg.norm(d, axis=1, keepdims=True))
        assert _pruned_energy(sim) == pytest.approx(_stale_list_energy(sim), rel=1e-12)
        now, before = reference_pairs(sim, sim.bead_positions(), reach=RANGE), reference_pairs(sim, x0, reach=RANGE)
        entered += len(set(map(tuple, now)) - set(map(tuple, before)))
    assert entered > 10


def test_verified_list_measures_moves_and_catches_changed_cylinders(device):
    # after chemistry (mark_changed) the list is checked, not rebuilt: it reports the largest move of a
    # bead since the build, and any changed cylinder row, cylinder count or range makes it stale
    sim = network(device, seed=15)
    ff, cyl = sim.forcefield, sim.state.cylinders
    pairs = ff.pairs
    x0 = sim.bead_positions()
    sim.energy()  # builds the list at x0
    half_skin = 0.5 * pairs.skin

    def verified():
        pairs.mark_changed()
        assert pairs.stale_after(0.0)  # unverified
        pairs.verify(sim.state.beads.x, cyl, ff.replica)
        return pairs.moved_since_build

    assert verified() == 0.0
    moved = x0.copy()
    moved[7] += np.array([3.0, -6.0, 2.0])  # |d| = 7 nm
    moved[30] += np.array([0.0, 4.0, 0.0])
    sim.set_bead_positions(moved)
    assert verified() == pytest.approx(7.0, rel=1e-12)
    assert not pairs.stale_after(half_skin - 7.5) and pairs.stale_after(half_skin - 6.5)
    assert _stale_list_energy(sim) == sim.energy()["volume_exclusion"]  # the kept list, then a fresh one
    sim.set_bead_positions(x0)
    sim.energy()  # built at x0 again
    for column in ("bead0", "bead1", "filament", "position"):
        values = cyl.arrays[column].numpy()
        changed = values.copy()
        changed[3] += 1
        cyl.arrays[column].assign(changed)
        assert verified() == np.inf, column
        cyl.arrays[column].assign(values)
        pairs.build(sim.state.beads.x, cyl, ff.replica)
    cyl.count -= 1
    assert verified() == np.inf
    cyl.count += 1
    pairs.build(sim.state.beads.x, cyl, ff.replica)
    assert verified() == 0.0
    pairs.reach += 1.0  # a list built for another range is stale, checked or not
    assert pairs.stale_after(0.0)
    pairs.reach -= 1.0
    assert not pairs.stale_after(0.0)


@pytest.mark.filterwarnings("ignore::warpmedyan.minimizer.ConvergenceWarning")  # one iteration each, on purpose
@pytest.mark.parametrize("method", ["lbfgs", "cg"])
def test_a_minimization_checks_the_list_after_positions_were_written(device, method):
    # positions written past the force field between two minimizations (moves of 60 nm, beyond the
    # skin): the second minimization starts from the energy of a fresh list, not of the first's list
    import dataclasses

    sim = network(device, seed=11)
    sim.scene = dataclasses.replace(sim.scene, minimizer=dataclasses.replace(sim.scene.minimizer, method=method,
                                                                             max_iterations=1))
    sim.minimize()
    x = sim.bead_positions() + np.random.default_rng(1).normal(scale=60.0, size=sim.bead_positions().shape)
    sim.state.set_bead_positions(x)
    before = sim.minimize().energy_before["volume_exclusion"]
    sim.set_bead_positions(x)
    assert before == pytest.approx(sim.energy()["volume_exclusion"], rel=1e-12) and before > 0.0


@pytest.mark.parametrize("reach", [RANGE, 135.0])
def test_network_against_quadrature_reference(device, reach):
    sim = network(device, seed=12, mechanics={"volume_range": reach})
    st = sim.state
    x = sim.bead_positions()
    b0, b1 = st.cylinders.host("bead0"), st.cylinders.host("bead1")
    pairs = reference_pairs(sim, x, reach=reach)
    # the pairs are many, and the range leaves out some of those inside the cutoff
    everything = reference_pairs(sim, x)
    assert len(pairs) > 20 and (reach > 100 or len(everything) > 2 * len(pairs))
    # some pairs lie within the switch of the distance that ends them, and the reference switches them off too
    ends = x[b0[pairs[:, 0]]], x[b1[pairs[:, 0]]], x[b0[pairs[:, 1]]], x[b1[pairs[:, 1]]]
    if reach < 100:
        d, end = ref.closest_approach(*ends), reach
    else:
        d, end = np.linalg.norm(0.5 * (ends[0] + ends[1] - ends[2] - ends[3]), axis=1), CUTOFF
    assert ((d > end - SWITCH) & (d < end)).sum() >= 3
    e_ref, f_ref = ref.volume_exclusion(x, b0, b1, pairs, K, DELTA, nodes=256, reach=reach if reach < 100 else None,
                                        cutoff=CUTOFF)
    e = sim.energy()
    assert e["volume_exclusion"] == pytest.approx(e_ref, rel=1e-7)
    # forces: subtract the backbone terms, computed by the NumPy reference
    _, fs = ref.stretching(x, b0, b1, st.cylinders.host("monomers"), 100.0)
    _, fb = ref.bending(x, b0, b1, st.cylinders.host("next"), st.cylinders.host("monomers"), 672.0)
    assert relative_error(sim.forces() - fs - fb, f_ref) < 1e-6


def test_skip_rule_on_a_folded_filament(device):
    # a filament folded into a tight square spiral: cylinders 0 and 3 interact, 0 and 2 do not
    beads = np.array([[0, 0, 0], [30, 0, 0], [30, 30, 0], [0, 30, 0], [0, 5, 3]], float) + C
    sim = make_sim([(beads, [11, 11, 11, 9])], device=device)
    sim.energy()
    pairs = {tuple(p) for p in sim.forcefield.pairs.pairs.numpy()[: sim.forcefield.pairs.count]}
    assert pairs == {(0, 3)}


def test_float32_against_float64(device):
    e64 = network(device, "float64").energy()["volume_exclusion"]
    e32 = network(device, "float32").energy()["volume_exclusion"]
    assert e32 == pytest.approx(e64, rel=TOLERANCE["float32"])
