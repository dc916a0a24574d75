"""Minimizers (L-BFGS and conjugate gradient): monotone energy, convergence on a large random network,
the same minimum from both, the L-BFGS direction against the explicit two-loop recursion, Euler
buckling of a clamped chain at the load derived from its discrete energy, and honest failure reports."""

import math
import warnings
from pathlib import Path

import numpy as np
import pytest
import warp as wp

import reference as ref
from conftest import make_sim
from warpmedyan import Scene, Simulation
from warpmedyan.minimizer import MinimizationError, lbfgs_replicas
from warpmedyan.neighbors import CandidatePairs

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"


@wp.kernel
def poison_summary(folds: wp.array(dtype=wp.int32), at: wp.int32, summary: wp.array(dtype=wp.float64)):
    """Count the folds; at fold ``at`` make replica 0's stretching energy NaN."""
    folds[0] = folds[0] + 1
    if folds[0] == at:
        summary[0] = wp.float64(wp.nan)


METHODS = ["lbfgs", "lbfgs-filament", "lbfgs-unpreconditioned", "cg"]


def options(method):
    """The [minimizer] keys of a test's method: L-BFGS with its default preconditioner (filaments and
    volume exclusion's contacts), with the filaments' alone or without one, or conjugate gradients."""
    if method == "lbfgs-filament":
        return {"method": "lbfgs", "preconditioner": "filament"}
    if method == "lbfgs-unpreconditioned":
        return {"method": "lbfgs", "preconditioner": "none"}
    return {"method": method}


def random_network_scene(count, box=2000.0, monomers=100, mechanics=None, **minimizer):
    return Scene.from_dict({
        "boundary": {"shape": "box", "size": [box] * 3, "shift": 100.0},
        "random_filaments": {"count": count, "monomers": monomers},
        "mechanics": mechanics or {},
        "minimizer": minimizer,
    })


def jiggled_network(count, scale, device="cpu", mechanics=None, precision="float64", **minimizer):
    """A random network in an 800 nm box (seed 5), every bead moved by N(0, scale²) nm (seed 0), so that
    every term has something to relax."""
    sim = Simulation(random_network_scene(count, box=800.0, mechanics=mechanics, **minimizer), device=device, seed=5,
                     precision=precision)
    rng = np.random.default_rng(0)
    sim.set_bead_positions(sim.bead_positions() + rng.normal(scale=scale, size=sim.bead_positions().shape))
    return sim


@pytest.mark.parametrize("method", METHODS)
def test_energy_never_increases(device, method):
    sim = jiggled_network(60, 1.5, device, **options(method))
    result = sim.minimize(trace=True)
    assert result.converged
    trace = np.array(result.energy_trace)
    assert len(trace) == result.iterations + 1
    assert np.all(np.diff(trace) <= 1e-12 * np.abs(trace[:-1]))
    assert result.energy["total"] < result.energy_before["total"]


def test_lbfgs_coefficients_equal_the_two_loop_recursion():
    # Nocedal & Wright, Algorithm 7.4, on explicit vectors, against the inner-product form
    rng = np.random.default_rng(4)
    n, m = 30, 6
    A = rng.normal(size=(n, n))
    A = A @ A.T + n * np.eye(n)          # a positive definite Hessian, so every s·y > 0
    s = [rng.normal(size=n) for _ in range(m - 1)]
    y = [A @ v for v in s]
    order = [3, 0, 4, 1, 2]              # slots in ring-buffer order, oldest first; slot 5 unused
    slots = {slot: (s[k], y[k]) for k, slot in enumerate(order)}
    f = rng.normal(size=n)
    q = -f
    alpha = {}
    for slot in reversed(order):
        sj, yj = slots[slot]
        alpha[slot] = sj @ q / (sj @ yj)
        q = q - alpha[slot] * yj
    sn, yn = slots[order[-1]]
    r = (sn @ yn) / (yn @ yn) * q
    for slot in order:
        sj, yj = slots[slot]
        r = r + sj * (alpha[slot] - yj @ r / (sj @ yj))
    expected = -r
    sy, yy, s_f, y_f = np.zeros((m, m)), np.zeros((m, m)), np.zeros(m), np.zeros(m)
    for i, (si, yi) in slots.items():
        s_f[i], y_f[i] = si @ f, yi @ f
        for j, (sj, yj) in slots.items():
            sy[i, j], yy[i, j] = si @ yj, yi @ yj

    def two_loop(orders):  # kernels/minimizer.py lbfgs_two_loop, one replica per history
        from warpmedyan.kernels import minimizer as km

        k = len(orders)
        st = lbfgs_replicas(k, m, "cpu")
        padded = np.zeros((k, m), dtype=np.int32)
        for r, o in enumerate(orders):
            padded[r, : len(o)] = o
        st.order.assign(padded)
        st.count.assign(np.array([len(o) for o in orders], dtype=np.int32))
        for name, value in (("sy", sy), ("yy", yy), ("s_f", s_f), ("y_f", y_f)):
            getattr(st, name).assign(np.repeat(value[None], k, 0))
        st.ff.fill_(f @ f)
        st.step_cap.fill_(0.5)
        st.renew.fill_(1)
        wp.launch(km.lbfgs_two_loop, k, [st], device="cpu")
        return st.coefficients.numpy(), st.fp.numpy(), st.cap.numpy()

    (c,), (fp,), (cap,) = two_loop([order])
    p = c[0] * f + sum(c[1 + 2 * j] * slots[j][0] + c[2 + 2 * j] * slots[j][1] for j in order)
    np.testing.assert_allclose(p, expected, rtol=1e-12, atol=1e-12)
    assert fp == pytest.approx(f @ expected, rel=1e-12)
    assert c[1 + 2 * 5] == c[2 + 2 * 5] == 0.0
    assert cap == 1.0  # the quasi-Newton step
    (c0,), (fp0,), (cap0,) = two_loop([[]])  # no pairs: along the force, from the step cap
    assert c0[0] == 1.0 and not c0[1:].any() and fp0 == f @ f and cap0 == 0.5
    # replicas with histories of every length, in one launch: each gets exactly its own numbers
    orders = [order, [], order[2:], [order[-1]], order[:3]]
    c_all, fp_all, _ = two_loop(orders)
    for r, o in enumerate(orders):
        (c_r,), (fp_r,), _ = two_loop([o])
        assert np.array_equal(c_all[r], c_r) and fp_all[r] == fp_r


@pytest.mark.parametrize("method", METHODS)
def test_both_methods_find_the_straight_clamped_chain(device, method):
    # three chains of 5 cylinders, each clamped by its first two beads, start bent and stretched at
    # random; the only minimum is the straight chain along the clamped cylinder at rest lengths
    rng = np.random.default_rng(1)
    monomers = [20, 30, 40, 25, 35]
    filaments, expected = [], []
    for k in range(3):
        start = np.array([300.0, 300.0 + 200 * k, 500.0])
        axis = np.array([1.0, 0.2 * k, 0.0]) / np.linalg.norm([1.0, 0.2 * k, 0.0])
        rest = start + np.outer(np.concatenate([[0], np.cumsum(monomers)]) * 2.7, axis)
        beads = rest + np.vstack([np.zeros((2, 3)), rng.normal(scale=4.0, size=(4, 3))])
        filaments.append({"beads": beads.tolist(), "monomers": monomers, "pinned": [0, 1]})
        expected.append(rest)
    scene = Scene.from_dict({"boundary": {"shape": "box", "size": [1500.0] * 3, "shift": 10.0},
                             "filaments": filaments,
                             "minimizer": {**options(method), "force_tolerance": 1e-4}})
    sim = Simulation(scene, device=device, seed=0)
    result = sim.minimize()
    assert result.converged, result.reason
    # the softest mode is a chain's tip bending like a cantilever, stiffness ~3 K_b l0 / L³ ≈ 0.01 pN/nm
    # (K_b l0 = 672 · 108 pN nm², L ≈ 400 nm): a residual 1e-4 pN leaves the tip ~1e-2 nm off, against
    # the 4 nm of the start. (Much tighter tolerances end in the energy's rounding before the force gets
    # there, sooner on CUDA, whose float atomics reorder the sums.)
    np.testing.assert_allclose(sim.bead_positions(), np.concatenate(expected), atol=3e-2)


@pytest.mark.parametrize("method", METHODS)
def test_converges_on_500_filament_network(device, method):
    sim = Simulation(random_network_scene(500, **options(method)), device=device, seed=2)
    assert sim.state.cylinders.count == 1500
    # jiggle every bead by ~1 nm so that stretching, bending and exclusion all start far from balance
    x = sim.bead_positions()
    sim.set_bead_positions(x + np.random.default_rng(3).normal(scale=1.0, size=x.shape))
    result = sim.minimize()
    assert result.energy_before["stretching"] > 1e3 * sim.scene.minimizer.force_tolerance
    assert result.converged and result.max_force < sim.scene.minimizer.force_tolerance
    assert math.isfinite(result.energy["total"])
    assert result.energy["volume_exclusion"] <= result.energy_before["volume_exclusion"]


# --- Euler buckling of a discrete clamped–free chain -------------------------------------------------
# A filament of N cylinders of 10 monomers (l0 = 27 nm) has bending K_b = 672 pN nm x 108/27 = 2688 pN nm per
# joint and stretching K_s = 100 x 108/27 = 400 pN/nm. Beads 0 and 1 are pinned (the first cylinder is
# clamped); a force F presses the last bead toward the clamp. With phi_k the angle of free link k (k = 1..M,
# M = N - 1) and phi_0 = 0, the small-angle energy is
#     U = K_b/2 sum_k (phi_k - phi_{k-1})^2  -  F l/2 sum_k phi_k^2,      l = l0 - F/K_s (compressed links),
# so the straight chain is stable while K_b A - F l I is positive definite, A the M x M matrix of the first
# sum (tridiagonal 2, -1; last diagonal entry 1). The critical load is F_c = K_b lambda_min(A) / l.
N_CYL = 7
L0 = 27.0
K_BEND = 672.0 * 108.0 / L0
K_STRETCH = 100.0 * 108.0 / L0


def critical_load(m=N_CYL - 1, compressed=True):
    A = 2.0 * np.eye(m) - np.eye(m, k=1) - np.eye(m, k=-1)
    A[-1, -1] = 1.0
    lam = np.linalg.eigvalsh(A).min()
    f = K_BEND * lam / L0
    for _ in range(20 if compressed else 0):  # fixed point for the compressed link length
        f = K_BEND * lam / (L0 - f / K_STRETCH)
    return f


def buckling_sim(load, device, method="lbfgs"):
    start = np.array([1000.0, 1000.0, 1000.0])
    beads = start + np.arange(N_CYL + 1)[:, None] * np.array([L0, 0.0, 0.0])
    beads[2:, 1] += 0.05 * np.arange(N_CYL - 1) ** 2  # a slight bend (1.25 nm at the tip)
    data = {
        "boundary": {"shape": "box", "size": [2000.0] * 3, "shift": 10.0},
        "mechanics": {"volume_k": 0.0},
        "minimizer": {"force_tolerance": 1e-4, "max_iterations": 20000, **options(method)},
        "filaments": [{"beads": beads.tolist(), "monomers": 10, "pinned": [0, 1],
                       "forces": [{"bead": N_CYL, "force": [-load, 0.0, 0.0]}]}],
    }
    return Simulation(Scene.from_dict(data), device=device, seed=0)


def tip_deflection(sim):
    x = sim.bead_positions()
    return float(np.linalg.norm(x[-1, 1:] - x[0, 1:]))


def test_critical_load_derivation():
    # many links: Euler's clamped-free load pi^2 kappa / (4 L^2), kappa = K_b l0, L = M l0
    m = 400
    continuum = math.pi**2 * K_BEND * L0 / (4.0 * (m * L0) ** 2)
    assert critical_load(m, compressed=False) == pytest.approx(continuum, rel=5e-3)


@pytest.mark.parametrize("method", METHODS)
@pytest.mark.parametrize("ratio", [0.9, 1.1])
def test_clamped_chain_buckles_above_the_critical_load(device, ratio, method):
    fc = critical_load()
    sim = buckling_sim(ratio * fc, device, method)
    result = sim.minimize()
    assert result.converged, result.reason
    if ratio < 1:
        # returned straight: from 1.25 nm to the residual left by the 1e-4 pN force tolerance (the
        # softest mode at 0.9 F_c has a stiffness of a few 1e-3 pN/nm, so a few 1e-2 nm)
        assert tip_deflection(sim) < 0.05
    else:
        assert tip_deflection(sim) > 0.1 * N_CYL * L0  # buckled


@pytest.mark.parametrize("method", METHODS)
def test_non_convergence_is_reported(method):
    sim = Simulation(random_network_scene(30, box=800.0, **options(method)), device="cpu", seed=1)
    sim.set_bead_positions(sim.bead_positions() + np.random.default_rng(1).normal(scale=3.0, size=(
        sim.state.beads.count, 3)))
    object.__setattr__(sim.scene.minimizer, "max_iterations", 2)
    with pytest.warns(RuntimeWarning, match="did not converge"):
        result = sim.minimize()
    assert not result.converged and result.iterations == 2
    assert "max_iterations" in result.reason
    assert sim.unconverged_minimizations == 1


def test_float32_lbfgs_stops_at_its_resolution_instead_of_spinning():
    # float32 cannot resolve this soft mode to 1e-7 pN: the search must end ("no lower energy") early,
    # not run to max_iterations on steps that leave the positions unchanged (it used to run all 20000)
    sim = Simulation(buckling_sim(0.9 * critical_load(), "cpu").scene, device="cpu", precision="float32", seed=0)
    object.__setattr__(sim.scene.minimizer, "force_tolerance", 1e-7)
    with pytest.warns(RuntimeWarning, match="no lower energy"):
        result = sim.minimize()
    assert not result.converged and result.iterations < 2000
    assert result.energy["total"] <= result.energy_before["total"]


def test_unknown_method_is_refused():
    sim = make_sim([(np.array([[1000.0, 1000.0, 1000.0], [1027.0, 1000.0, 1000.0]]), 10)])
    object.__setattr__(sim.scene.minimizer, "method", "LBFGS")
    with pytest.raises(ValueError, match="minimizer method"):
        sim.minimize()


def test_nan_stops_with_a_clear_error():
    beads = np.array([[1000.0, 1000.0, 1000.0], [1027.0, 1000.0, 1000.0]])
    sim = make_sim([(beads, 10)])
    x = sim.bead_positions()
    x[1] = np.nan
    sim.set_bead_positions(x)
    with pytest.raises(MinimizationError, match="NaN or infinite"):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            sim.minimize()


def test_block_folds_sum_and_take_the_max_of_each_block(device):
    """fold_blocks and fold_history_blocks against numpy on random bins of 3 replicas (sums within 1e-13
    relative: only their order may differ; the max block exactly), and lbfgs_fold_direction: max |p| of the
    renewed replicas, their bins zeroed, the other replica's left as they were."""
    from warpmedyan.kernels import minimizer as km
    from warpmedyan.kernels.reduction import HISTORY_BINS, REDUCTION_BINS
    from warpmedyan.launches import block_lanes
    rng, lanes, replicas = np.random.default_rng(4), block_lanes(device), 3
    for kernel, bins, blocks in ((km.fold_blocks, REDUCTION_BINS, 5), (km.fold_history_blocks, HISTORY_BINS, 4)):
        stride = blocks * bins + 7  # a replica's blocks need not fill its stride
        values = rng.uniform(-1.0, 1.0, replicas * stride)
        out = wp.full(replicas * (blocks + 2), -9.0, dtype=wp.float64, device=device)
        wp.launch(kernel, (replicas, blocks, lanes), [wp.array(values, dtype=wp.float64, device=device), stride,
                                                      2, 1, blocks + 2], [out], device=device, block_dim=lanes)
        got = out.numpy().reshape(replicas, blocks + 2)
        per_block = values.reshape(replicas, stride)[:, : blocks * bins].reshape(replicas, blocks, bins)
        expected = per_block.sum(axis=2)
        expected[:, 2] = per_block[:, 2].max(axis=1)
        assert np.allclose(got[:, 1: blocks + 1], expected, rtol=1e-13, atol=1e-13)
        assert np.array_equal(got[:, 3], expected[:, 2])
        assert np.all(got[:, 0] == -9.0) and np.all(got[:, blocks + 1] == -9.0)  # nothing outside its slots
    st = lbfgs_replicas(replicas, 3, device)
    st.renew.assign(np.array([1, 0, 1], dtype=np.int32))
    bins = rng.uniform(0.0, 5.0, replicas * REDUCTION_BINS)
    pstats = wp.array(bins, dtype=wp.float64, device=device)
    wp.launch(km.lbfgs_fold_direction, (replicas, lanes), [st, pstats], device=device, block_dim=lanes)
    per_replica = bins.reshape(replicas, REDUCTION_BINS)
    assert np.array_equal(st.max_p.numpy(), [per_replica[0].max(), 0.0, per_replica[2].max()])
    assert np.array_equal(st.renew.numpy(), [0, 0, 0])
    left = pstats.numpy().reshape(replicas, REDUCTION_BINS)
    assert not left[[0, 2]].any() and np.array_equal(left[1], per_replica[1])


@pytest.mark.parametrize("case", ["go", "not_finite", "moved_too_far", "none_searching"])
def test_lbfgs_next_gives_every_replicas_step_and_whether_to_go_on(device, case):
    """lbfgs_next over 300 replicas (more than one block's threads on a GPU): λ_r = factor_r · min(cap_r,
    max_displacement / max|p|_r) for the searching replicas and 0 for the others, go = 1 only while some
    replica searches, none became NaN or infinite and the list's move stays within its limit, and the
    active list's prune flagged (its count and move reset) once its move passed the prune limit."""
    from warpmedyan.kernels import minimizer as km
    from warpmedyan.launches import block_lanes
    rng, n, max_displacement = np.random.default_rng(8), 300, 1.0
    status = rng.choice([km.LBFGS_SEARCHING, km.LBFGS_CONVERGED, km.LBFGS_NO_DESCENT], n).astype(np.int32)
    if case == "none_searching":
        status[status == km.LBFGS_SEARCHING] = km.LBFGS_CONVERGED
    if case == "not_finite":
        status[297] = km.LBFGS_NOT_FINITE
    factor, cap, max_p = rng.uniform(0.1, 1.0, n), rng.uniform(0.01, 2.0, n), rng.uniform(0.0, 5.0, n)
    max_p[:3] = 0.0  # no direction: the cap alone
    st = lbfgs_replicas(n, 3, device)
    for name, values in (("status", status), ("factor", factor), ("cap", cap), ("max_p", max_p)):
        getattr(st, name).assign(values)
    st.lam.fill_(-1.0)
    moved = wp.array([2.0 if case == "moved_too_far" else 0.5], dtype=wp.float64, device=device)
    active_moved = wp.array([3.0], dtype=wp.float64, device=device)
    go, prune, active_count = (wp.array([v], dtype=wp.int32, device=device) for v in (7, 7, 42))
    lanes = block_lanes(device)
    wp.launch(km.lbfgs_next, (1, lanes), [st, n, wp.float64(max_displacement), wp.float64(1.0), moved,
                                          wp.float64(2.5), active_moved], [go, prune, active_count],
              device=device, block_dim=lanes)
    searching = status == km.LBFGS_SEARCHING
    expected = np.where(searching, factor * np.minimum(cap, max_displacement / np.maximum(max_p, 1e-300)), 0.0)
    assert np.array_equal(st.lam.numpy(), expected)
    assert go.numpy()[0] == int(case == "go")
    assert prune.numpy()[0] == 1 and active_count.numpy()[0] == 0 and active_moved.numpy()[0] == 0.0


def test_a_patched_launch_follows_alternating_arguments(device):
    """The minimizer's launches (PatchedLaunches, warpmedyan/launches.py) alternate between arguments (the
    accepted point, a trial point) and keep their records from one minimization to the next: a changed
    scalar, another array and a return to the first ones each give what a plain launch gives, from one record."""

    from warpmedyan.kernels import reactions as kr
    from warpmedyan.launches import PatchedLaunches

    def reference(seed, window):  # rng[r] = rand_init(seed, window × replicas + r), launched directly
        out = wp.zeros(4, dtype=wp.uint32, device=device)
        wp.launch(kr.reseed, 4, [seed, window, 4], [out], device=device)
        return out.numpy()

    launches = PatchedLaunches(device)
    a, b = (wp.zeros(4, dtype=wp.uint32, device=device) for _ in range(2))
    launches(kr.reseed, 4, [5, 1, 4], [a])
    np.testing.assert_array_equal(a.numpy(), reference(5, 1))
    launches(kr.reseed, 4, [5, 2, 4], [a])
    np.testing.assert_array_equal(a.numpy(), reference(5, 2))
    launches(kr.reseed, 4, [5, 1, 4], [b])
    np.testing.assert_array_equal(b.numpy(), reference(5, 1))
    a.zero_()
    launches(kr.reseed, 4, [5, 1, 4], [a])  # back to the first arguments
    np.testing.assert_array_equal(a.numpy(), reference(5, 1))
    with launches.direct():  # plain wp.launch, as inside a graph capture
        launches(kr.reseed, 4, [5, 3, 4], [b])
    np.testing.assert_array_equal(b.numpy(), reference(5, 3))
    assert len(launches._records) == 1


def test_a_patched_launch_follows_its_arguments(device):
    """PatchedLaunches (warpmedyan/launches.py) keeps one record per kernel and argument types and sets its
    dim and changed arguments before each replay: another scalar, array or dim, a struct's field assigned
    in place, and another struct instance each give what a plain launch gives; an empty dim runs nothing."""
    from warpmedyan.binding import empty_binding_pool
    from warpmedyan.kernels import binding as kb
    from warpmedyan.kernels import reactions as kr
    from warpmedyan.launches import PatchedLaunches

    def reference(seed, window, n):  # rng[r] = rand_init(seed, window × replicas + r), launched directly
        out = wp.zeros(n, dtype=wp.uint32, device=device)
        wp.launch(kr.reseed, n, [seed, window, n], [out], device=device)
        return out.numpy()

    launches = PatchedLaunches(device)
    a, b = wp.zeros(6, dtype=wp.uint32, device=device), wp.zeros(4, dtype=wp.uint32, device=device)
    launches(kr.reseed, 6, [5, 1, 6], [a])
    np.testing.assert_array_equal(a.numpy(), reference(5, 1, 6))
    launches(kr.reseed, 4, [5, 2, 4], [b])  # another dim, scalars and array
    np.testing.assert_array_equal(b.numpy(), reference(5, 2, 4))
    a.zero_()
    launches(kr.reseed, 0, [5, 1, 6], [a])  # empty: nothing runs
    assert not a.numpy().any()
    launches(kr.reseed, np.int64(6), [5, 1, 6], [a])  # a numpy integer dim
    np.testing.assert_array_equal(a.numpy(), reference(5, 1, 6))
    assert len(launches._records) == 1

    # a struct argument: the record holds its C structure, which assigning a field changes in place
    zeros = wp.zeros(3, dtype=wp.float64, device=device)  # heads and forces: the linker's rate is then its k_off
    out = wp.zeros((3, 4), dtype=wp.float64, device=device)
    pool = empty_binding_pool(device)
    for instance, k_off in ((pool, 0.3), (pool, 0.7), (empty_binding_pool(device), 1.1)):
        instance.linker_off = k_off
        launches(kb.rate_laws, 3, [instance, zeros, zeros], [out])
        np.testing.assert_array_equal(out.numpy()[:, 0], np.full(3, k_off))
    assert len(launches._records) == 2


@wp.kernel
def echo_arguments(v: wp.vec3d, m: wp.mat22d, s: wp.float64, out: wp.array(dtype=wp.float64)):
    """out = (v, m₀₀, m₀₁, m₁₀, m₁₁, s): what a launch was given."""
    for k in range(3):
        out[k] = v[k]
    out[3] = m[0, 0]
    out[4] = m[0, 1]
    out[5] = m[1, 0]
    out[6] = m[1, 1]
    out[7] = s


def test_a_patched_launch_follows_vectors_matrices_and_signed_zeros(device):
    """Vectors and matrices are told apart by their bytes and copied into the record, floats by value
    and sign: a vector changed in place after a call is set again at the next call, a record replayed
    later keeps the values it was set to, and −0.0 after 0.0 is set (they compare equal)."""
    from warpmedyan.launches import PatchedLaunches

    launches, out = PatchedLaunches(device), wp.zeros(8, dtype=wp.float64, device=device)
    v, m = wp.vec3d(1.0, 2.0, 3.0), wp.mat22d(4.0, 5.0, 6.0, 7.0)
    launches(echo_arguments, 1, [v, m, wp.float64(0.0)], [out])
    np.testing.assert_array_equal(out.numpy(), [1, 2, 3, 4, 5, 6, 7, 0])
    assert not np.signbit(out.numpy()[7])
    v[0], m[1, 1] = 8.0, 9.0  # in place: the same objects, other bytes
    launches(echo_arguments, 1, [v, m, wp.float64(-0.0)], [out])
    np.testing.assert_array_equal(out.numpy(), [8, 2, 3, 4, 5, 6, 9, 0])
    assert np.signbit(out.numpy()[7])
    record = launches.command(echo_arguments, 1, [v, m, wp.float64(1.5)], [out])
    v[1] = 10.0  # after the call: the record holds its own copy
    record.launch()
    np.testing.assert_array_equal(out.numpy(), [8, 2, 3, 4, 5, 6, 9, 1.5])
    assert len(launches._records) == 1


@pytest.mark.parametrize("method", METHODS)
def test_replayed_launches_minimize_exactly_as_fresh_ones(method):
    """The minimizer with every launch packed anew (plain wp.launch) and with replays: on the CPU the same
    iterations and energies, bit for bit."""

    from warpmedyan.launches import PatchedLaunches

    class Fresh(PatchedLaunches):  # packs every launch anew
        def __call__(self, kernel, dim, inputs, outputs=(), block_dim=None):
            wp.launch(kernel, dim, inputs, outputs, device=self.device, block_dim=block_dim)

    results = []
    for fresh in (False, True):
        sim = jiggled_network(40, 1.5, **options(method))
        if fresh:
            sim.forcefield.launches = Fresh("cpu")
        results.append((sim.minimize(trace=True), sim.bead_positions()))
    (replayed, x_replayed), (fresh, x_fresh) = results
    assert replayed.iterations == fresh.iterations > 10
    assert replayed.energy_trace == fresh.energy_trace
    np.testing.assert_array_equal(x_replayed, x_fresh)


def test_captured_lbfgs_equals_host_launched_trials():
    """The L-BFGS graph (trials looped on the device by wp.capture_while, relaunched after each
    neighbour-list rebuild, captured again only where the list outgrew its arrays) against the same
    kernels launched one by one from the host, which reads the loop's flag after every trial: on the
    CPU the same iterations, energies and positions, bit for bit, through several rebuilds of the list
    and of the preconditioner (in the graph a conditional branch, taken only where a rebuild is due;
    from the host its launches at every iteration, idle for the replicas not due)."""
    from warpmedyan import mechanics, minimizer
    from warpmedyan.minimizer import minimize

    results, launches, captures, grown = [], [0], [0], [0]
    evaluate, capture_trials, build = mechanics.ForceField.launch, minimizer.DeviceLbfgs._capture, CandidatePairs.build

    def counted(self, *args, **kwargs):  # host-launched trials evaluate once each, as does the start
        launches[0] += 1
        return evaluate(self, *args, **kwargs)

    def counted_capture(self, device):
        captures[0] += 1
        return capture_trials(self, device)

    def watched_build(self, *args):
        before = (id(self.pairs), self.count > 0)
        build(self, *args)
        grown[0] += before != (id(self.pairs), self.count > 0)

    for capture in (True, False):
        sim = jiggled_network(60, 6.0)
        launches[0] = captures[0] = grown[0] = 0
        mechanics.ForceField.launch, minimizer.DeviceLbfgs._capture = counted, counted_capture
        CandidatePairs.build = watched_build
        try:
            (result,) = minimize(sim.forcefield, sim.scene.minimizer, trace=True, capture=capture)
        finally:
            mechanics.ForceField.launch, minimizer.DeviceLbfgs._capture = evaluate, capture_trials
            CandidatePairs.build = build
        results.append((result, sim.bead_positions(), captures[0], grown[0]))
    (graph, x_graph, graph_captures, graph_grown), (host, x_host, host_captures, _) = results
    assert graph.converged and graph.neighbor_rebuilds >= 2
    assert graph.iterations > 3 * sim.scene.minimizer.preconditioner_refresh
    # one capture, and one more at most for each rebuild that replaced the list's array: the other
    # rebuilds relaunched the graph
    assert graph_captures <= 1 + graph_grown < 1 + graph.neighbor_rebuilds and host_captures == 0
    assert graph.iterations == host.iterations and graph.neighbor_rebuilds == host.neighbor_rebuilds
    assert graph.energy_trace == host.energy_trace
    np.testing.assert_array_equal(x_graph, x_host)
    assert graph.evaluations == host.evaluations == launches[0] > graph.iterations


@pytest.mark.filterwarnings("ignore::warpmedyan.minimizer.ConvergenceWarning")  # it ends on a failed search
def test_the_rebuild_branch_opens_whenever_a_replica_is_due(monkeypatch):
    """P's rebuild sits in a conditional branch on ``refresh_any``, which the kernels that flag a replica
    for a rebuild set (at the start, every ``preconditioner_refresh`` iterations, after a failed search)
    and the first loop clears. With a refresh every 7 iterations and a tolerance tight enough for
    searches to fail, the branched trials equal, bit for bit on the CPU, trials that launch the rebuild at
    every iteration (``_branches`` False: the rebuild's launches skip the replicas not flagged), and the
    branch opened more often than the periodic refreshes alone would open it (trials launched from the
    host, which on the CPU take the branch as the graph does). The searches fail in float32: below 10⁻⁴ pN
    the steps are lost in the rounding of the positions (a search along the force, too, ends the run)."""
    from warpmedyan import minimizer, preconditioner
    from warpmedyan.minimizer import minimize

    rebuilds, rebuild = [0], preconditioner.FilamentPreconditioner.rebuild

    def counted(self, *args):
        rebuilds[0] += 1
        return rebuild(self, *args)

    monkeypatch.setattr(preconditioner.FilamentPreconditioner, "rebuild", counted)
    results = []
    for branched in (True, False):
        if not branched:
            monkeypatch.setattr(minimizer.DeviceLbfgs, "_branches", lambda self: False)
        sim = jiggled_network(60, 6.0, precision="float32", force_tolerance=1.0e-4, preconditioner_refresh=7)
        rebuilds[0] = 0  # host-launched trials, so that each rebuild taken is a call
        (result,) = minimize(sim.forcefield, sim.scene.minimizer, trace=True, capture=False)
        results.append((result, sim.bead_positions(), rebuilds[0]))
    (branch, x_branch, opened), (every, x_every, launched) = results
    assert branch.iterations > 70 and "no lower energy" in branch.reason
    assert launched >= branch.iterations and opened > 1 + branch.iterations // 7
    assert branch.iterations == every.iterations and branch.energy_trace == every.energy_trace
    np.testing.assert_array_equal(x_branch, x_every)


def test_a_skin_set_on_a_live_list_reaches_the_captured_trials():
    """The trials stop for a rebuild of the candidate list once a bead may have moved skin/2 −
    max_displacement since its build, a limit that the captured graph holds. A minimization after the skin
    of a live list was changed (40 → 6 nm, after a first minimization captured the graph) equals, on the
    CPU bit for bit, the same minimization by a field that had the 6 nm skin from the start: the graph is
    captured again. Relaunched as it was, it let beads move 19 nm before a rebuild, beyond what a 6 nm list
    holds."""
    results = []
    for changed_late in (True, False):
        sim = jiggled_network(60, 6.0)
        start = sim.bead_positions()
        if changed_late:
            sim.minimize()  # captures the graph with the default skin
        else:
            sim.energy()  # builds the list
        sim.forcefield.pairs.skin = 6.0
        sim.set_bead_positions(start)
        rebuilds = sim.forcefield.neighbor_rebuilds
        results.append((sim.minimize(), sim.bead_positions(), sim.forcefield.neighbor_rebuilds - rebuilds))
    (late, x_late, rebuilt_late), (early, x_early, rebuilt_early) = results
    assert early.converged and rebuilt_early > 2
    assert (late.iterations, late.energy, rebuilt_late) == (early.iterations, early.energy, rebuilt_early)
    np.testing.assert_array_equal(x_late, x_early)


@pytest.mark.parametrize("max_displacement", [1.0, 4.0])
def test_the_active_list_changes_no_minimization(max_displacement):
    """The trials' volume exclusion over the pruned active list (warpmedyan/neighbors.py): pruned when its
    beads may have moved half its margin less a step (with max_displacement = 4 nm, at every trial), it
    gives, on the CPU, the iterations, energies and positions of the full candidate list bit for bit (a
    prune margin of 1 km keeps every candidate), through bead moves of more than twice the margin."""
    results = []
    for prune_skin in (CandidatePairs("cpu", 1.0).prune_skin, 1.0e6):
        sim = jiggled_network(60, 6.0, max_displacement=max_displacement)
        x0 = sim.bead_positions()
        sim.energy()  # builds the candidate list
        sim.forcefield.pairs.prune_skin = prune_skin
        results.append((sim.minimize(trace=True), sim.bead_positions()))
    (pruned, x_pruned), (full, x_full) = results
    assert pruned.converged and np.linalg.norm(x_pruned - x0, axis=1).max() > 2 * CandidatePairs("cpu", 1.0).prune_skin
    assert pruned.iterations == full.iterations and pruned.energy_trace == full.energy_trace
    np.testing.assert_array_equal(x_pruned, x_full)


def test_every_pruned_trial_holds_the_pairs_in_reach():
    """At every trial over the active list (trials launched from the host, CPU), every candidate pair within
    the cutoff and volume_range at the trial's positions (tests/reference.py) is in the active list:
    16 filaments packed into a quarter of their spread and jiggled by 12 nm, so that pairs enter the range
    through 1,146 trials and 53 rebuilds of the candidate list."""
    from warpmedyan import mechanics
    from warpmedyan.minimizer import minimize

    scene = Scene.from_dict({"boundary": {"shape": "box", "size": [1000.0] * 3}, "compartments": {"size": [500.0] * 3},
                             "random_filaments": {"count": 16, "monomers": 120},
                             "chemistry": {"actin": {"concentration": 5.0}}})
    sim = Simulation(scene, device="cpu", seed=7)
    x = sim.bead_positions()
    centre = x.mean(axis=0)
    sim.set_bead_positions(centre + 0.25 * (x - centre) + np.random.default_rng(1).normal(scale=12.0, size=x.shape))
    checked, missing, evaluate = [0], [0], mechanics.ForceField.launch

    def checking(self, x, forces, with_forces, terms=None, pruned=False):
        evaluate(self, x, forces, with_forces, terms, pruned)
        if pruned and self.pairs.count:
            pairs, mech, cyl = self.pairs, self.scene.mechanics, self.state.cylinders
            at, b0, b1 = x.numpy().astype(np.float64), cyl.bead0.numpy(), cyl.bead1.numpy()
            rows = pairs.pairs.numpy()[: pairs.count]
            ends = [at[b[rows[:, k]]] for k in (0, 1) for b in (b0, b1)]
            near = np.linalg.norm(0.5 * (ends[0] + ends[1] - ends[2] - ends[3]), axis=1) < mech.volume_cutoff
            near &= ref.closest_approach(*ends) < mech.volume_range
            active = set(map(tuple, pairs.active.numpy()[: int(pairs.active_counter.numpy()[0])]))
            checked[0] += 1
            missing[0] += len(set(map(tuple, rows[near])) - active)

    mechanics.ForceField.launch = checking
    try:
        (result,) = minimize(sim.forcefield, sim.scene.minimizer, capture=False)
    finally:
        mechanics.ForceField.launch = evaluate
    assert result.converged and result.neighbor_rebuilds > 20 and checked[0] > 1000
    assert missing[0] == 0


def test_settings_changed_in_place_are_not_run_with_the_old_graph():
    # the graph bakes the settings in; a frozen MinimizerSettings can still be changed in place
    sim = jiggled_network(30, 3.0)
    assert sim.minimize().converged
    sim.set_bead_positions(sim.bead_positions() + np.random.default_rng(2).normal(scale=3.0, size=(
        sim.state.beads.count, 3)))
    object.__setattr__(sim.scene.minimizer, "max_iterations", 2)
    with pytest.warns(RuntimeWarning, match="did not converge"):
        result = sim.minimize()
    assert result.iterations == 2 and not result.converged


def test_the_graph_is_launched_again_across_windows_bit_for_bit():
    """Windows of chemistry change the row counts; the kernels read them on the device, so the L-BFGS
    graph of one window is launched again in the next. A run that reuses it must equal, bit for bit,
    one that captures afresh for every window (its graph forgotten), and capture far less often."""
    runs = []
    for reuse in (True, False):
        sim = Simulation(Scene.from_toml(EXAMPLES / "actomyosin_1um.toml"), device="cpu", seed=4)
        for _ in range(15):  # past the first windows, in which the motors' and pairs' arrays grow
            sim.step()
        captures, searched = sim.forcefield.graph_captures, 0
        counts = set()
        for _ in range(8):
            sim.step_chemistry()
            counts.add((sim.state.beads.count, sim.state.motors.count))
            if not reuse:
                sim.forcefield.graph = None
            result = sim.minimize()
            assert result.converged
            searched += result.iterations > 0
            sim.update_rates()
        runs.append((sim.bead_positions(), sim.forcefield.graph_captures - captures, len(counts), searched))
    (x_reused, reused_captures, distinct_counts, _), (x_fresh, fresh_captures, _, searched) = runs
    # the counts changed between windows; without reuse every minimization that searched captured once
    assert distinct_counts > 1 and searched >= 4 and fresh_captures >= searched
    assert reused_captures < fresh_captures / 2
    np.testing.assert_array_equal(x_reused, x_fresh)


def test_candidate_list_kept_across_windows_bit_for_bit():
    """After a window of chemistry the candidate list is checked (CandidatePairs.verify) and kept where
    no cylinder changed and no bead moved too far. Windows that keep it must equal, bit for bit, windows
    that rebuild it every time (the kept list holds extra pairs beyond the cutoff, which add exact
    zeros), with fewer rebuilds."""
    verify = CandidatePairs.verify

    def always_rebuild(self, *args):
        verify(self, *args)
        self.moved_since_build = np.inf

    runs = []
    for keep in (True, False):
        sim = Simulation(Scene.from_toml(EXAMPLES / "actomyosin_1um.toml"), device="cpu", seed=4)
        if not keep:
            CandidatePairs.verify = always_rebuild
        try:
            for _ in range(40):
                sim.step()
        finally:
            CandidatePairs.verify = verify
        runs.append((sim.bead_positions(), sim.forcefield.neighbor_rebuilds))
    (x_kept, kept_rebuilds), (x_rebuilt, rebuilds) = runs
    assert rebuilds >= 40 and kept_rebuilds <= rebuilds - 5
    np.testing.assert_array_equal(x_kept, x_rebuilt)


def test_a_force_field_given_another_scene_equals_a_new_one():
    """ForceField.set_scene on a field that has minimized (its graph captured with the old constants,
    its candidate list built for the old range) gives the energies and the minimization, bit for bit,
    of a field made for the new scene: stiffer filaments, another volume_range, a softer boundary."""
    import dataclasses

    from warpmedyan.mechanics import ForceField

    used, fresh = jiggled_network(60, 6.0), jiggled_network(60, 6.0)
    x0 = used.bead_positions()
    assert used.minimize().converged and used.forcefield.graph is not None
    mech, boundary = used.scene.mechanics, used.scene.boundary
    other = dataclasses.replace(used.scene, boundary=dataclasses.replace(boundary, repulsion=0.5 * boundary.repulsion),
                                mechanics=dataclasses.replace(mech, stretching_k=3.0 * mech.stretching_k,
                                                              volume_range=mech.volume_range + 20.0))
    used.set_bead_positions(x0)
    used.scene = fresh.scene = other
    used.forcefield.set_scene(other)
    fresh.forcefield = ForceField(other, fresh.state)
    assert used.energy() == fresh.energy()
    captures = used.forcefield.graph_captures
    used_result, fresh_result = used.minimize(), fresh.minimize()
    assert used.forcefield.graph_captures == captures + 1  # the old graph is not replayed
    assert used_result.iterations == fresh_result.iterations and used_result.energy == fresh_result.energy
    np.testing.assert_array_equal(used.bead_positions(), fresh.bead_positions())
    assert used.forcefield.pairs.count == fresh.forcefield.pairs.count


@pytest.mark.parametrize("capture", [True, False])
def test_nan_during_the_trials_stops_at_once(capture):
    """A NaN that appears in the 12th trial's energies (written into the summary by a kernel, so that
    the captured graph sees it too) stops the L-BFGS loop right after that trial with a clear error,
    and the state keeps its last accepted positions."""
    from warpmedyan import mechanics
    from warpmedyan.minimizer import minimize

    sim = jiggled_network(60, 6.0)
    folds = wp.zeros(1, dtype=wp.int32, device="cpu")
    fold = mechanics.ForceField.fold

    def poisoned(self):
        fold(self)
        wp.launch(poison_summary, 1, [folds, 12, self.summary], device="cpu")

    mechanics.ForceField.fold = poisoned
    try:
        with pytest.raises(MinimizationError, match="stretching became NaN or infinite"):
            minimize(sim.forcefield, sim.scene.minimizer, capture=capture)
    finally:
        mechanics.ForceField.fold = fold
    assert folds.numpy()[0] == 12  # the start's evaluation and 11 trials before it, none after
    assert np.isfinite(sim.bead_positions()).all()


def test_a_failed_capture_falls_back_to_host_launched_trials(monkeypatch):
    """Where a graph cannot be captured (here: capture_while raises while capturing), the minimizer warns
    and launches the trials from the host, with the same result as asking for that."""
    from warpmedyan.minimizer import minimize

    sim = jiggled_network(40, 1.5)
    (host,) = minimize(sim.forcefield, sim.scene.minimizer, trace=True, capture=False)
    loop = wp.capture_while

    def refuse_in_capture(condition, body, **kwargs):
        if wp.get_device("cpu").is_capturing:
            raise RuntimeError("no conditional nodes here")
        return loop(condition, body, **kwargs)

    monkeypatch.setattr(wp, "capture_while", refuse_in_capture)
    sim = jiggled_network(40, 1.5)
    with pytest.warns(RuntimeWarning, match="graph capture failed on cpu .no conditional nodes here"):
        (fallback,) = minimize(sim.forcefield, sim.scene.minimizer, trace=True)
    assert fallback.iterations == host.iterations > 10 and fallback.energy_trace == host.energy_trace
