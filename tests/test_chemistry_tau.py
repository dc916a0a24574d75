"""Tau-leaping against closed forms and against the exact engine's known answers, with stated bounds:
the Poisson sampler in its three regimes, birth–death and A ⇌ B, copy numbers that stay non-negative
at a few molecules per compartment, a compartment of 1e6 copies, the treadmilling steady state, and
the exact windows that replace leaps too short to pay (their estimate, choice and distribution)."""

import math

import numpy as np
import pytest
import warp as wp

from test_filament_chemistry import PAPER, chemistry_sim

from warpmedyan import Scene, Simulation
from warpmedyan.chemistry import CompartmentGrid, ReactionNetwork
from warpmedyan.kernels import tau_leaping as kt
from warpmedyan.tau_leaping import TauLeapEngine


@pytest.mark.parametrize("lam", [0.05, 3.0, 40.0, 5.0e4])
def test_poisson_sampler_mean_and_variance(device, lam):
    # 2e5 draws: the mean has standard error sqrt(λ/n), the variance sqrt(2/n)·λ (plus a λ^-1/2 tail
    # term that is small here); below λ = 10 the draw is exact inversion, so its histogram is checked too
    n = 200_000
    out = wp.zeros(n, dtype=wp.int32, device=device)
    wp.launch(kt.sample_poisson, n, [7, wp.float64(lam)], [out], device=device)
    k = out.numpy()
    assert k.min() >= 0
    assert k.mean() == pytest.approx(lam, abs=5 * math.sqrt(lam / n))
    assert k.var() == pytest.approx(lam, rel=5 * math.sqrt(2 / n) + 1 / math.sqrt(n))
    if lam < 10:
        values = np.arange(int(lam + 6 * math.sqrt(lam) + 3))
        expected = n * np.exp(-lam) * lam**values / np.array([math.factorial(v) for v in values])
        observed = np.bincount(k, minlength=len(values))[: len(values)]
        keep = expected >= 5
        chi2 = float((((observed - expected) ** 2) / expected)[keep].sum())
        assert chi2 < 30.0  # 99.9% quantile of chi-square with <= 10 degrees of freedom is 29.6


def test_birth_death_matches_poisson_within_the_leap_bias(device):
    # 0 -> X at 200 /s, X -> 0 at 1 /s: stationary Poisson(200). Tau-leaping keeps the mean (linear
    # propensities) and inflates the variance by about a τ/2 factor (Rué et al. 2010): with ε = 0.03
    # the leap is ≈ 0.03 s, so the variance may sit up to ~5% high; the bound allows 8%.
    net = ReactionNetwork(["X"], 1)
    net.add_reaction([], ["X"], 200.0, "birth")
    net.add_reaction(["X"], [], 1.0, "death")
    eng = TauLeapEngine(net, np.array([0]), device, seed=5, replicas=2000, epsilon=0.03, exact_below=0.0)
    for _ in range(10):
        eng.advance(1.0)
    x = eng.copy_numbers()[:, 0]
    assert x.mean() == pytest.approx(200.0, abs=5 * math.sqrt(200.0 / 2000) + 1.0)
    assert x.var() / x.mean() == pytest.approx(1.0, abs=0.08)
    assert eng.leaps().min() > 10 * 10  # it leapt rather than stepping event by event (10 s at ≈ 0.03 s)


def test_a_to_b_transient_mean(device):
    # A ⇌ B at 2.5 /s each way from 100 A: E[A](t) = 50 + 50 e^(-5t); at t = 0.48 s, 54.54
    net = ReactionNetwork(["A", "B"], 1)
    net.add_reaction(["A"], ["B"], 2.5, "test")
    net.add_reaction(["B"], ["A"], 2.5, "test")
    eng = TauLeapEngine(net, np.array([100, 0]), device, seed=11, replicas=4000, epsilon=0.03, exact_below=0.0)
    eng.advance(0.24)
    eng.advance(0.24)
    counts = eng.copy_numbers()
    assert (counts.sum(axis=1) == 100).all()
    expected = 50 + 50 * math.exp(-5 * 0.48)
    sd = math.sqrt(100 * 0.5454 * 0.4546)
    assert counts[:, 0].mean() == pytest.approx(expected, abs=5 * sd / math.sqrt(4000) + 0.5)


def test_few_molecules_per_compartment_never_go_negative(device):
    # diffusion on a 2 x 2 x 2 grid with 3 molecules per compartment: every channel is critical, so
    # each leap fires one jump exactly; over more than 1e5 leaps (summed over replicas) no count may go
    # negative and the total must stay 24
    scene = Scene.from_dict({"boundary": {"shape": "box", "size": [1000.0] * 3},
                             "compartments": {"size": [500.0] * 3}})
    grid = CompartmentGrid(scene.boundary, scene.compartment_size)
    net = ReactionNetwork(["G"], grid.count)
    net.add_diffusion("G", 2.0e7, grid)  # 20 µm²/s: 80 jumps/s per face
    eng = TauLeapEngine(net, np.full(grid.count, 3), device, seed=3, replicas=100, epsilon=0.03, exact_below=0.0)
    for _ in range(20):
        eng.advance(0.01)
        counts = eng.copy_numbers()
        assert counts.min() >= 0
        assert (counts.sum(axis=1) == 3 * grid.count).all()
    assert eng.leaps().sum() > 1e5


def test_a_million_copies_in_one_compartment(device):
    # A -> B at 1 /s from 1e6 copies for 0.1 s (exact: E[B] = 1e6 (1 - e^-0.1) = 95163, sd 293). No
    # channel is critical and the Cao bound gives τ = ε/k = 0.03 s, so the window is 3 leaps of 0.03 s
    # and one of 0.01 s, and each leap keeps the mean of an explicit Euler step:
    # E[B] = 1e6 (1 - 0.97³ · 0.99) = 96428, a 1.3% bias (≈ kτ/2) that is the price of ε = 0.03
    net = ReactionNetwork(["A", "B"], 1)
    net.add_reaction(["A"], ["B"], 1.0, "decay")
    eng = TauLeapEngine(net, np.array([1_000_000, 0]), device, seed=2, replicas=16, epsilon=0.03)  # leaps by itself
    eng.advance(0.1)
    counts = eng.copy_numbers()
    assert (counts.sum(axis=1) == 1_000_000).all() and counts.min() >= 0
    leap_mean = 1e6 * (1 - 0.97**3 * 0.99)
    assert counts[:, 1].mean() == pytest.approx(leap_mean, abs=5 * 300 / math.sqrt(16))
    assert counts[:, 1].mean() / (1e6 * (1 - math.exp(-0.1))) - 1 == pytest.approx(0.013, abs=0.003)
    assert (eng.leaps() == 4).all()


def test_treadmilling_steady_state_with_tau_leaping():
    # the closed box of the NRM test (tests/test_filament_chemistry.py): G at c_ss N V = 102.7 copies,
    # elongation 0.578 /s. Allowed error: the NRM test's 4 sigma plus 3% for the leap's bias.
    F, T = 200, 100.0
    scene = chemistry_sim(F, 300, dict(PAPER, concentration=1.0, destruction=0.0), seed=7).scene
    sim = Simulation(scene, device="cpu", seed=7, engine="tau", tau_epsilon=0.03)
    sim.engine.exact_below = 0.0  # leap every window (by default most of these would run exactly)
    total = int(sim.copy_numbers("actin").sum() + sim.filament_lengths().sum())
    for _ in range(10):
        sim.advance_chemistry(0.5)
    plus0 = sim.state.filaments.host("plus").copy()
    g = []
    for _ in range(int(T / 0.1)):
        sim.advance_chemistry(0.1)
        g.append(sim.copy_numbers("actin")[0])
    assert int(sim.copy_numbers("actin").sum() + sim.filament_lengths().sum()) == total
    assert sim.engine.dropped()[0] == 0
    nv = 6.02214076e-7 * 1e9
    c_ss = 2.2 / 12.9
    assert np.mean(g) == pytest.approx(c_ss * nv, abs=4 * math.sqrt(c_ss * nv / 215) + 0.03 * c_ss * nv)
    rate = (sim.state.filaments.host("plus") - plus0).mean() / T
    assert rate == pytest.approx((11.6 * 0.8 - 1.3 * 1.4) / 12.9, abs=4 * 0.018 + 0.03 * 0.578)


def test_short_leaps_give_way_to_exact_windows(device):
    # Birth–death, 0 -> X at 200 /s and X -> 0 at 1 /s, from X = 150 with ε = 0.03: no channel is
    # critical, μ = 200 − 150 = 50 /s and σ² = 200 + 150 = 350 /s on X (first order, g = 1), so Cao's
    # bound is τ' = min(max(εX, 1) / |μ|, max(εX, 1)² / σ²) = min(4.5 / 50, 4.5² / 350) = 0.0579 s and the
    # first leap of a 1 s window would fire a0 τ' = 350 · 0.0579 = 20.25 events. Below exact_below the
    # window runs with the NRM (no leap is taken), whose copy number at t follows the law of the
    # immigration–death process: from X0 = 150, Poisson(200 (1 − e^−t)) plus Binomial(150, e^−t), mean
    # 200 − 50 e^−t, variance 200 (1 − e^−t) + 150 e^−t (1 − e^−t). From X0 = 5 the death channel is
    # critical (5 < 10 copies): a_c = 5, and the birth channel alone bounds τ' = max(εX, 1)/200 =
    # 0.005 s, so the estimate is a0 (1 − e^(−a_c τ')) / a_c with a0 = 205.
    net = ReactionNetwork(["X"], 1)
    net.add_reaction([], ["X"], 200.0, "birth")
    net.add_reaction(["X"], [], 1.0, "death")
    n = 4000
    eng = TauLeapEngine(net, np.array([150]), device, seed=9, replicas=n, epsilon=0.03, exact_below=25.0)
    assert not eng._leaping_pays(wp.float64(1.0))
    allowed = 0.03 * 150
    assert eng.gain.numpy() == pytest.approx(350 * min(allowed / 50, allowed**2 / 350), rel=1e-12)
    eng.advance(0.5)
    assert eng.exact_windows == 1 and eng.leaps().max() == 0
    x = eng.copy_numbers()[:, 0]
    q = math.exp(-0.5)
    mean, var = 200 - 50 * q, 200 * (1 - q) + 150 * q * (1 - q)
    assert x.mean() == pytest.approx(mean, abs=4 * math.sqrt(var / n))
    assert x.var() == pytest.approx(var, rel=4 * math.sqrt(2 / n))  # sd of a sample variance ≈ σ² √(2/n)
    # with a threshold under the estimate the same engine leaps
    eng.exact_below = 10.0
    eng.advance(0.5)
    assert eng.exact_windows == 1 and eng.leaps().min() > 0
    few = TauLeapEngine(net, np.array([5]), device, seed=9, replicas=4, epsilon=0.03)
    assert not few._leaping_pays(wp.float64(1.0))
    assert few.gain.numpy() == pytest.approx(205 * (1 - math.exp(-5 * 0.005)) / 5, rel=1e-12)
