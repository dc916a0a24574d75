"""The filament preconditioner of L-BFGS (kernels/preconditioner.py): its blocks against the Hessian of the
energy by finite differences where the Gauss–Newton blocks are exact, against Jᵀ J from finite-difference
Jacobians of the residuals where they are not, its volume-exclusion contacts against the curvature of the
pair energy by quadrature, and its solve against a dense solve of the same matrix."""

import dataclasses

import numpy as np
import pytest
import warp as wp

import reference as ref
from conftest import make_sim
from warpmedyan.preconditioner import CONTACT_FLOOR, FilamentPreconditioner, contact_range

C = 1000.0  # the box centre: walls 1 µm away, where the boundary term is nil


def chains(st):
    """Each live filament's beads, pointed end first, read from the cylinder links."""
    pointed, alive = st.filaments.host("pointed"), st.filaments.host("alive")
    b0, b1, nxt = st.cylinders.host("bead0"), st.cylinders.host("bead1"), st.cylinders.host("next")
    out = []
    for f in np.flatnonzero(alive):
        c, chain = pointed[f], [b0[pointed[f]]]
        while c >= 0:
            chain.append(b1[c])
            c = nxt[c]
        out.append(chain)
    return out


def assembled(sim, device, preconditioner=None):
    """The preconditioner of ``sim`` (its scene's kind, or ``preconditioner``) with its blocks assembled at
    the current positions, and P as a dense (3n, 3n) matrix: the blocks of each filament's chain, nothing
    between filaments."""
    field = sim.forcefield
    field.prepare_neighbors(sim.state.beads.x, 0.0, check=True)
    field.sync_counts()
    settings = sim.scene.minimizer
    if preconditioner is not None:
        settings = dataclasses.replace(settings, preconditioner=preconditioner)
    pre = FilamentPreconditioner(field, settings)
    refresh = wp.ones(1, dtype=wp.int32, device=device)
    pre.assemble(sim.state.beads.x, refresh)
    n = sim.state.beads.count
    diag, lower1, lower2 = (a.numpy()[:n] for a in (pre.diag, pre.lower1, pre.lower2))
    P = np.zeros((3 * n, 3 * n))
    for chain in chains(sim.state):
        for k, b in enumerate(chain):
            P[3 * b: 3 * b + 3, 3 * b: 3 * b + 3] = diag[b]
            for back, lower in ((1, lower1), (2, lower2)):
                if k >= back:
                    a = chain[k - back]
                    P[3 * b: 3 * b + 3, 3 * a: 3 * a + 3] = lower[b]
                    P[3 * a: 3 * a + 3, 3 * b: 3 * b + 3] = lower[b].T
    return pre, refresh, P


def same_filament_mask(st):
    """(3n, 3n) True where both coordinates belong to beads of one filament."""
    owner = np.zeros(st.beads.count, dtype=int)
    for f, chain in enumerate(chains(st)):
        owner[chain] = f
    own = np.repeat(owner, 3)
    return own[:, None] == own[None, :]


def hessian_by_differences(sim, h=1e-4):
    """∂²E/∂x² from central differences of the forces, (3n, 3n) pN/nm."""
    x0 = sim.bead_positions()
    H = np.zeros((x0.size, x0.size))
    for k in range(x0.size):
        for sign in (1.0, -1.0):
            x = x0.copy()
            x.flat[k] += sign * h
            sim.set_bead_positions(x)
            H[:, k] -= sign * sim.forces().ravel() / (2 * h)
    sim.set_bead_positions(x0)
    return 0.5 * (H + H.T)


def line(start, direction, lengths):
    direction = np.asarray(direction, dtype=float) / np.linalg.norm(direction)
    return np.asarray(start, dtype=float) + np.outer(np.concatenate([[0.0], np.cumsum(lengths)]), direction)


def test_blocks_equal_the_hessian_of_stretched_straight_filaments(device):
    # straight filaments with every cylinder and spring stretched: there the Gauss–Newton blocks, tension
    # included, are the exact Hessian of stretching, bending and the spring ends on each filament
    a_monomers, b_monomers = [40, 20, 30], [25, 40]
    a = line((C, C, C), (1, 0, 0), 1.03 * 2.7 * np.array(a_monomers))
    b = line((C, C + 40.0, C + 30.0), (1, 1, 0.2), 1.02 * 2.7 * np.array(b_monomers))
    link = {"filaments": [0, 1], "positions": [0.25, 0.6], "rest_length": 20.0}
    motor = {"filaments": [0, 1], "positions": [0.8, 0.1], "heads": 20, "rest_length": 30.0}
    sim = make_sim([(a, a_monomers), (b, b_monomers)], device=device, linkers=[link], motors=[motor],
                   mechanics={"volume_k": 0.0})
    _, _, P = assembled(sim, device)
    mu = sim.scene.minimizer.preconditioner_shift
    H = np.where(same_filament_mask(sim.state), hessian_by_differences(sim), 0.0)
    scale = np.abs(H).max()
    assert scale > 100.0  # the stretching of the 54 nm cylinder: 200 pN/nm
    np.testing.assert_allclose(P - mu * np.eye(P.shape[0]), H, atol=1e-6 * scale)


WALLS = {  # a boundary, and a straight filament a few nm inside its walls' shift of 10 nm
    "box, near an edge": ({"shape": "box", "size": [2000.0] * 3, "shift": 10.0},
                          (4.0, 900.0, 6.0), (0.02, 1.0, 0.01)),
    "sphere": ({"shape": "sphere", "radius": 1000.0, "shift": 10.0}, (1000.0 - 60.0, 1000.0, 1994.0), (1, 0, 0)),
    "disk, near its rim and top": ({"shape": "cylinder", "radius": 1000.0, "height": 400.0, "shift": 10.0},
                                   (1000.0 - 60.0, 1994.0, 394.0), (1, 0, 0.01)),
}


@pytest.mark.parametrize("walls", list(WALLS))
def test_boundary_blocks_are_the_hessian_of_the_walls(device, walls):
    # a stretched straight filament of three cylinders within the boundary's shift of its walls (its beads
    # 4-7 nm inside a plane wall, 0.3-6 nm inside a curved one): P − μI is the exact Hessian of its stretching,
    # bending and wall energy, the curved walls' curvature term f (Π − r̂r̂ᵀ)/ρ included, against central
    # differences of the forces
    boundary, start, direction = WALLS[walls]
    monomers = [20, 20, 20]
    beads = line(start, direction, 1.03 * 2.7 * np.array(monomers))
    sim = make_sim([(beads, monomers)], device=device, boundary=boundary, mechanics={"volume_k": 0.0})
    assert sim.energy()["boundary"] > 500.0  # pN·nm: the walls' curvature, tens of pN/nm, is most of P
    _, _, P = assembled(sim, device)
    mu = sim.scene.minimizer.preconditioner_shift
    H = hessian_by_differences(sim)
    scale = np.abs(H).max()
    np.testing.assert_allclose(P - mu * np.eye(P.shape[0]), H, atol=1e-6 * scale)


def residual_jacobian(residual, x0, h=1e-5):
    """∂r/∂x of a residual function of the (n, 3) positions by central differences, (len r, 3n)."""
    cols = []
    for k in range(x0.size):
        xp, xm = x0.copy(), x0.copy()
        xp.flat[k] += h
        xm.flat[k] -= h
        cols.append((residual(xp) - residual(xm)) / (2 * h))
    return np.array(cols).T


def test_blocks_are_gauss_newton_for_bent_filaments_and_compressed_springs(device):
    # a bent chain and a straight one, a motor compressed below its rest length: P − μI must be Jᵀ J of
    # the residuals √k_s (l − l0) per cylinder, √k_b (t2 − t1) per joint (1 − cos θ = ½|t2 − t1|²) and
    # √k (|P − Q| − r0) per spring, each on its own filament's beads
    rng = np.random.default_rng(3)
    monomers = [30, 20, 40, 25]
    a = [np.array([C, C, C])]
    for m in monomers:  # random turns of 0.3–0.9 rad at rest lengths
        step = rng.normal(size=3)
        a.append(a[-1] + 2.7 * m * step / np.linalg.norm(step))
    a = np.array(a)
    b_monomers = [40, 40]
    b = line(a[1] + [0.0, 60.0, 0.0], (0, 0, 1), 2.7 * np.array(b_monomers))
    motor = {"filaments": [0, 1], "positions": [0.2, 0.3], "heads": 20, "rest_length": 400.0}
    sim = make_sim([(a, monomers), (b, b_monomers)], device=device, motors=[motor], mechanics={"volume_k": 0.0})
    st, mech = sim.state, sim.scene.mechanics
    _, _, P = assembled(sim, device)
    b0, b1, mono, nxt = (st.cylinders.host(c) for c in ("bead0", "bead1", "monomers", "next"))
    cyl, frac = st.motors.host("end_cyl")[0], st.motors.host("end_frac")[0]
    k_motor, r0 = st.motors.host("stiffness")[0], st.motors.host("rest_length")[0]

    def end(x, e):
        return (1 - frac[e]) * x[b0[cyl[e]]] + frac[e] * x[b1[cyl[e]]]
    assert np.linalg.norm(end(sim.bead_positions(), 0) - end(sim.bead_positions(), 1)) < r0  # compressed

    def residual(flat):
        x = flat.reshape(-1, 3)
        out = []
        for c in range(st.cylinders.count):
            d = x[b1[c]] - x[b0[c]]
            l0 = 2.7 * mono[c]
            out.append([np.sqrt(mech.stretching_k * 108.0 / l0) * (np.linalg.norm(d) - l0)])
            if nxt[c] >= 0:
                e = x[b1[nxt[c]]] - x[b1[c]]
                k_b = mech.bending_k * 108.0 / (2.7 * mono[nxt[c]])
                out.append(np.sqrt(k_b) * (e / np.linalg.norm(e) - d / np.linalg.norm(d)))
        out.append([np.sqrt(k_motor) * (np.linalg.norm(end(x, 0) - end(x, 1)) - r0)])
        return np.concatenate(out)

    J = residual_jacobian(residual, sim.bead_positions().ravel())
    expected = np.where(same_filament_mask(st), J.T @ J, 0.0)
    mu = sim.scene.minimizer.preconditioner_shift
    np.testing.assert_allclose(P - mu * np.eye(P.shape[0]), expected, atol=1e-6 * np.abs(expected).max())


K_EXCLUSION = 8.573388203017833  # pN·nm³, the scene's default volume_k


def exclusion_curvature(x, b0, b1, n, h=0.02):
    """∂²U/∂τ² of the volume exclusion of cylinders 0 and 1 (beads b0, b1), cylinder 1 moved rigidly by τ n:
    a central second difference of the quadrature energy (tests/reference.py), pN/nm."""
    def energy(tau):
        y = x.copy()
        y[[b0[1], b1[1]]] += tau * n
        return ref.volume_exclusion(y, b0, b1, [(0, 1)], K_EXCLUSION, 0.1, nodes=200)[0]
    return (energy(h) - 2.0 * energy(0.0) + energy(-h)) / h**2


def exclusion_hessian_along(x, beads, n, h=0.02):
    """∂²U/∂τ_i∂τ_j of the volume exclusion of cylinders 0 and 1 (``beads`` = their bead0 and bead1 rows,
    in the order A0, A1, B0, B1), bead i moved by τ_i n: central differences of the quadrature energy, (4, 4)."""
    b0, b1 = beads[[0, 2]], beads[[1, 3]]

    def energy(i, ti, j, tj):
        y = x.copy()
        y[beads[i]] += ti * n
        y[beads[j]] += tj * n
        return ref.volume_exclusion(y, b0, b1, [(0, 1)], K_EXCLUSION, 0.1, nodes=200)[0]
    return np.array([[(energy(i, h, j, h) - energy(i, h, j, -h) - energy(i, -h, j, h) + energy(i, -h, j, -h))
                      / (4 * h * h) for j in range(4)] for i in range(4)])


@pytest.mark.parametrize("arrangement", ["crossing", "parallel", "tilted"])
def test_contact_blocks_are_the_pair_curvature_along_the_separation(device, arrangement):
    # two one-cylinder filaments 6 nm apart: crossing at 53° (closest points at s = 0.3 on A and t = 0.6 on
    # B, separated along z), tilted by 20° (crossing above A's middle), or parallel side by side (separated
    # along y, overlapping by 78 nm). The contact adds to P a spring along the separation n of the pair's
    # curvature κ = ∂²U/∂τ²: P_contacts − P_filament is κ n nᵀ spread over the stretch where the cylinders are
    # closest, so that moving B rigidly along n costs κ (against A fixed, 0 on A's side), and moving one or
    # both beads of a cylinder along n costs what it costs the pair energy (its Hessian within each cylinder,
    # by quadrature), which a block at the closest points alone misses by 65% of κ on the parallel pair
    gap, la, lb = 6.0, 2.7 * 40, 2.7 * 30
    a = line((C, C, C), (1, 0, 0), [la])
    if arrangement == "parallel":
        n = np.array([0.0, 1.0, 0.0])
        b = line(a[0] + [30.0, gap, 0.0], (1, 0, 0), [lb])
    else:
        angle, s, t = (np.arctan2(0.8, 0.6), 0.3, 0.6) if arrangement == "crossing" else (np.radians(20.0), 0.5, 0.5)
        n, direction = np.array([0.0, 0.0, 1.0]), np.array([np.cos(angle), np.sin(angle), 0.0])
        b = line(a[0] + s * (a[1] - a[0]) + gap * n - t * lb * direction, direction, [lb])
    sim = make_sim([(a, [40]), (b, [30])], device=device)
    _, _, with_contacts = assembled(sim, device, "contacts")
    _, _, without = assembled(sim, device, "filament")
    D = with_contacts - without
    st = sim.state
    b0, b1 = st.cylinders.host("bead0"), st.cylinders.host("bead1")
    kappa = exclusion_curvature(sim.bead_positions(), b0, b1, n)
    assert kappa > 0.1  # pN/nm: a contact as stiff as a motor's spring, not a negligible one
    move_b = np.zeros((st.beads.count, 3))
    move_b[[b0[1], b1[1]]] = n
    move_a = np.zeros_like(move_b)
    move_a[[b0[0], b1[0]]] = n
    for move in (move_a, move_b):
        assert move.ravel() @ D @ move.ravel() == pytest.approx(kappa, rel=2e-4)
    side = np.zeros_like(move_b)
    side[[b0[1], b1[1]]] = np.cross(n, b[1] - b[0])  # across the separation: no stiffness added
    assert abs(side.ravel() @ D @ side.ravel()) < 1e-12 * kappa * np.sum(side**2)
    beads = np.array([b0[0], b1[0], b0[1], b1[1]])
    hessian = exclusion_hessian_along(sim.bead_positions(), beads, n)
    for i, j in ((0, 0), (1, 1), (1, 0), (2, 2), (3, 3), (3, 2)):  # P couples beads of one cylinder only
        held = n @ D[3 * beads[i]: 3 * beads[i] + 3, 3 * beads[j]: 3 * beads[j] + 3] @ n
        assert held == pytest.approx(hessian[i, j], abs=5e-3 * kappa)


def test_contacts_beyond_the_reach_add_nothing(device):
    # the same crossing 30 nm apart, beyond the 27 nm volume_range: the pair has no energy, P no contact
    a = line((C, C, C), (1, 0, 0), [2.7 * 40])
    b = line((C + 30.0, C - 40.0, C + 30.0), (0, 1, 0), [2.7 * 40])
    sim = make_sim([(a, [40]), (b, [40])], device=device)
    assert sim.energy()["volume_exclusion"] == 0.0
    _, _, with_contacts = assembled(sim, device, "contacts")
    _, _, without = assembled(sim, device, "filament")
    assert np.array_equal(with_contacts, without)


def test_the_contact_range_bounds_the_stiffest_pair(device):
    # two full cylinders side by side, parallel and overlapping entirely, with volume exclusion reaching to the
    # cutoff: at the contact range their curvature is below CONTACT_FLOOR · μ (the bound is within 2× of it),
    # and P holds their contact only inside the range
    mu, reach = 1.0, 135.0
    d_c = contact_range(K_EXCLUSION, mu)
    assert d_c == pytest.approx((6 * np.pi * K_EXCLUSION * 108.0 / (CONTACT_FLOOR * mu)) ** 0.2)
    for gap, inside in ((d_c * 1.001, False), (0.9 * d_c, True)):
        a = line((C, C, C), (1, 0, 0), [108.0])
        b = line((C, C + gap, C), (1, 0, 0), [108.0])
        sim = make_sim([(a, [40]), (b, [40])], device=device, mechanics={"volume_range": reach},
                       minimizer={"preconditioner_shift": mu})
        b0, b1 = sim.state.cylinders.host("bead0"), sim.state.cylinders.host("bead1")
        kappa = exclusion_curvature(sim.bead_positions(), b0, b1, np.array([0.0, 1.0, 0.0]), h=0.5)
        _, _, with_contacts = assembled(sim, device, "contacts")
        _, _, without = assembled(sim, device, "filament")
        if inside:
            assert np.abs(with_contacts - without).max() > 0.0
        else:
            assert 0.5 * CONTACT_FLOOR * mu < kappa <= CONTACT_FLOOR * mu
            assert np.array_equal(with_contacts, without)


def test_solve_inverts_the_assembled_matrix(device):
    # three filaments of 1, 3 and 5 cylinders, bent, with pinned beads at a pointed end and mid-chain:
    # the factorization and the two walks must give P⁻¹q for q = −f − Σ α_j y_j, pinned rows the identity's
    rng = np.random.default_rng(8)
    specs, filaments = [[30], [20, 40, 25], [40, 10, 30, 35, 20]], []
    for k, monomers in enumerate(specs):
        x = [np.array([C, C + 150.0 * k, C])]
        for m in monomers:
            step = np.array([1.0, 0.0, 0.0]) + 0.5 * rng.normal(size=3)
            x.append(x[-1] + 2.7 * m * step / np.linalg.norm(step))
        filaments.append(np.array(x))
    motor = {"filaments": [1, 2], "positions": [0.5, 0.4], "heads": 20, "rest_length": 100.0}
    sim = make_sim(list(zip(filaments, specs)), device=device, motors=[motor], mechanics={"volume_k": 0.0})
    pinned = {0, 2 + 4 + 2}  # the pointed bead of the first filament, the third bead of the last
    free = sim.state.beads.host("free")
    free[list(pinned)] = 0.0
    sim.state.beads.free.assign(free)
    pre, refresh, P = assembled(sim, device)
    n, m = sim.state.beads.count, sim.scene.minimizer.history
    for b in pinned:
        P[3 * b: 3 * b + 3, :] = 0.0
        P[:, 3 * b: 3 * b + 3] = 0.0
        P[3 * b: 3 * b + 3, 3 * b: 3 * b + 3] = np.eye(3)
    pre.factor(refresh)
    f = rng.normal(scale=5.0, size=(n, 3))
    y = rng.normal(size=(m, n, 3))
    f[list(pinned)] = 0.0
    y[:, list(pinned)] = 0.0
    alpha = rng.normal(size=m)
    coefficients = np.zeros((1, 2 * m + 1))
    coefficients[0, 2::2] = alpha
    cap = sim.state.beads.capacity
    pad = lambda a: np.concatenate([a, np.zeros((cap - n, 3))])  # noqa: E731
    vec = sim.state.vec3
    pre.solve(wp.array(pad(f), dtype=vec, device=device),
              wp.array(np.stack([pad(v) for v in y]), dtype=vec, device=device),
              wp.array(coefficients, dtype=wp.float64, device=device),
              wp.ones(1, dtype=wp.int32, device=device))
    q = -f - np.tensordot(alpha, y, axes=1)
    expected = np.linalg.solve(P, q.ravel()).reshape(n, 3)
    solved = pre.solved.numpy()[:n]
    np.testing.assert_allclose(solved, expected, atol=1e-10 * np.abs(expected).max())
    assert np.all(solved[list(pinned)] == 0.0)
    products = pre.products.numpy()
    np.testing.assert_allclose(products[:m], [np.sum(v * expected) for v in y], rtol=1e-9)
    assert products[m] == pytest.approx(np.sum(f * expected), rel=1e-9)
