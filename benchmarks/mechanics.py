"""Mechanics speed: one force+energy evaluation and one conjugate-gradient iteration for random
networks of 1e3, 1e4 and 1e5 cylinders at the paper's actin density, per device and precision, beside
the NumPy reference of the same terms (tests/reference.py) on the CPU.

Density: 40 µM actin = 24,088 monomers/µm³, i.e. 602 full (108 nm) cylinders per µm³; filaments of
four full cylinders (0.43 µm, the paper's mean length) are placed at random in a cube of that volume.

    python benchmarks/mechanics.py [--devices cpu cuda:0] [--sizes 1000 10000 100000] [--out docs/performance.md]

Writes (replaces) this device's table in the output markdown between markers. Not a pass/fail test.
"""

from __future__ import annotations

import argparse
import platform
import re
import sys
import time
from pathlib import Path

import numpy as np
import warp as wp

ROOT = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(ROOT), str(ROOT / "tests")]

import reference as ref  # noqa: E402

from warpmedyan import Scene, Simulation  # noqa: E402
from warpmedyan.device import resolve_device  # noqa: E402

CYLINDERS_PER_UM3 = 40.0 * 602.2 / 40.0  # 40 µM of monomers in 40-monomer cylinders


def network(cylinders: int, device: str, precision: str, volume_k: float = 1e5 / 108**2) -> Simulation:
    edge = (cylinders / CYLINDERS_PER_UM3) ** (1 / 3) * 1000.0
    scene = Scene.from_dict({
        "boundary": {"shape": "box", "size": [edge] * 3, "shift": 50.0},
        "random_filaments": {"count": cylinders // 4, "monomers": 160},
        "mechanics": {"volume_k": volume_k},
        "minimizer": {"method": "cg"},  # time_cg_iteration times conjugate gradients
    })
    sim = Simulation(scene, device=device, precision=precision, seed=1)
    x = sim.bead_positions()
    sim.set_bead_positions(x + np.random.default_rng(0).normal(scale=0.5, size=x.shape))
    return sim


def best_of(fn, repeats: int) -> float:
    fn()
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return min(times)


def time_evaluation(sim: Simulation, repeats: int) -> tuple[float, float]:
    ff = sim.forcefield
    st = sim.state
    ff.refresh_neighbors(st.beads.x)
    forces = wp.zeros(st.beads.capacity, dtype=st.vec3, device=st.device)

    def evaluate():
        forces.zero_()
        ff.stats.zero_()
        ff.launch(st.beads.x, forces, True)
        wp.synchronize_device(st.device)

    def rebuild():
        ff.refresh_neighbors(st.beads.x)
        wp.synchronize_device(st.device)

    return best_of(evaluate, repeats), best_of(rebuild, max(1, repeats // 2))


def time_cg_iteration(sim: Simulation, iterations: int) -> float:
    settings = sim.scene.minimizer
    object.__setattr__(settings, "force_tolerance", 1e-12)
    object.__setattr__(settings, "max_iterations", iterations)
    x0 = sim.bead_positions()
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        sim.minimize()  # warm-up (compiles, allocates)
        sim.set_bead_positions(x0)
        t = time.perf_counter()
        result = sim.minimize()
        wp.synchronize_device(sim.device)
    return (time.perf_counter() - t) / max(result.iterations, 1)


def time_numpy(sim: Simulation, repeats: int) -> tuple[float, float]:
    """The NumPy reference: backbone + boundary (vectorized), and volume exclusion by 8x8 Gauss quadrature
    per pair (the tests use 96-256 nodes; 8 keeps the timing comparable, at lower accuracy)."""
    st = sim.state
    x = sim.bead_positions()
    b0, b1 = st.cylinders.host("bead0"), st.cylinders.host("bead1")
    mono, nxt = st.cylinders.host("monomers"), st.cylinders.host("next")
    ext = sim.scene.boundary.extent
    sim.forcefield.refresh_neighbors(st.beads.x)
    pairs = sim.forcefield.pairs.pairs.numpy()[: sim.forcefield.pairs.count]
    mech = sim.scene.mechanics

    def backbone():
        ref.stretching(x, b0, b1, mono, mech.stretching_k)
        ref.bending(x, b0, b1, nxt, mono, mech.bending_k)
        ref.boundary(x, "box", ext, 0.0, 100.0, 2.7, 50.0)

    n_pairs = min(len(pairs), 2000)

    def exclusion():
        ref.volume_exclusion(x, b0, b1, pairs[:n_pairs], mech.volume_k, mech.volume_regularization, nodes=8)

    t_backbone = best_of(backbone, repeats)
    t_ve = best_of(exclusion, 1) * len(pairs) / max(n_pairs, 1)
    return t_backbone, t_ve


def device_label(device: str) -> str:
    if device.startswith("cuda"):
        return f"{wp.get_device(device).name} ({device})"
    return f"CPU {platform.processor() or platform.machine()} ({device}, one thread)"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--devices", nargs="+", default=["cpu"])
    parser.add_argument("--sizes", nargs="+", type=int, default=[1000, 10000, 100000])
    parser.add_argument("--precisions", nargs="+", default=["float64", "float32"])
    parser.add_argument("--numpy-max", type=int, default=10000, help="largest size timed with NumPy")
    parser.add_argument("--out", default=str(ROOT / "docs" / "performance.md"))
    args = parser.parse_args()
    for device in args.devices:
        device = resolve_device(device)
        rows = []
        for n in args.sizes:
            for precision in args.precisions:
                sim = network(n, device, precision)
                repeats = 20 if (device != "cpu" or n <= 10000) else 3
                t_eval, t_build = time_evaluation(sim, repeats)
                t_cg = time_cg_iteration(sim, 20 if device != "cpu" or n <= 10000 else 3)
                row = {"cylinders": sim.state.cylinders.count, "pairs": sim.forcefield.pairs.count,
                       "precision": precision, "eval_ms": 1e3 * t_eval, "build_ms": 1e3 * t_build,
                       "cg_ms": 1e3 * t_cg, "numpy_ms": None}
                if device == "cpu" and precision == "float64" and n <= args.numpy_max:
                    t_np_backbone, t_np_ve = time_numpy(sim, 5)
                    row["numpy_ms"] = 1e3 * (t_np_backbone + t_np_ve)
                    row["numpy_backbone_ms"] = 1e3 * t_np_backbone
                    row["backbone_ms"] = 1e3 * time_evaluation(network(n, device, precision, 0.0), repeats)[0]
                rows.append(row)
                print(row, flush=True)
        write_table(Path(args.out), device, rows)


def write_table(path: Path, device: str, rows: list[dict]) -> None:
    label = device_label(device)
    lines = [f"<!-- mechanics:{device} -->",
             f"### Mechanics on {label}",
             f"Measured {time.strftime('%Y-%m-%d')} with `benchmarks/mechanics.py`, warm (kernels compiled and "
             "cached, one untimed call first), best of repeated calls. *eval*: one energy + force evaluation of "
             "every term (stretching, bending, volume exclusion, boundary); *pair list*: the hash-grid Verlet "
             "list rebuild; *CG iter*: one minimizer iteration (line-search evaluations and the host read "
             "included).",
             "",
             "| cylinders | candidate pairs | precision | eval (ms) | pair list (ms) | CG iter (ms) | NumPy eval (ms) | speed-up vs NumPy |",
             "|---:|---:|---|---:|---:|---:|---:|---:|"]
    for r in rows:
        np_ms = f"{r['numpy_ms']:.1f}" if r["numpy_ms"] else "–"
        speed = f"{r['numpy_ms'] / r['eval_ms']:.0f}×" if r["numpy_ms"] else "–"
        lines.append(f"| {r['cylinders']} | {r['pairs']} | {r['precision']} | {r['eval_ms']:.3f} | "
                     f"{r['build_ms']:.3f} | {r['cg_ms']:.3f} | {np_ms} | {speed} |")
    same = [r for r in rows if r.get("numpy_backbone_ms")]
    if same:
        lines += ["", "Same terms without volume exclusion (stretching, bending, boundary), Warp CPU kernel vs "
                  "vectorized NumPy, measured side by side:", "",
                  "| cylinders | Warp (ms) | NumPy (ms) | speed-up |", "|---:|---:|---:|---:|"]
        for r in same:
            lines.append(f"| {r['cylinders']} | {r['backbone_ms']:.3f} | {r['numpy_backbone_ms']:.3f} | "
                         f"{r['numpy_backbone_ms'] / r['backbone_ms']:.1f}× |")
        lines += ["", "The NumPy volume exclusion is 8×8-node Gauss quadrature per pair (no vectorized NumPy closed "
                  "form exists to compare with), so the full-evaluation speed-up overstates the kernel's "
                  "advantage; the table just above is the like-for-like comparison."]
    lines.append(f"<!-- /mechanics:{device} -->")
    block = "\n".join(lines)
    text = path.read_text() if path.exists() else "# Performance\n"
    pattern = re.compile(rf"<!-- mechanics:{re.escape(device)} -->.*?<!-- /mechanics:{re.escape(device)} -->", re.S)
    text = pattern.sub(block, text) if pattern.search(text) else text.rstrip() + "\n\n" + block + "\n"
    path.write_text(text)


if __name__ == "__main__":
    main()
