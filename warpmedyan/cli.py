"""Command line: ``warpmedyan check SCENE`` and ``warpmedyan minimize SCENE``.

A scene (or device) the user must fix exits with status 2 and one message, no traceback; a
minimization that fails (NaN) or does not converge exits with status 1.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
import warnings

from .device import PRECISION_NAMES, DeviceError
from .scene import Scene, SceneError

EXIT_BAD_INPUT = 2


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="warpmedyan", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)
    check = sub.add_parser("check", help="validate a scene and summarize what it contains")
    check.add_argument("scene")
    check.add_argument("--json", action="store_true", help="print the summary as JSON")
    mini = sub.add_parser("minimize", help="relax a scene's network and report energies")
    mini.add_argument("scene")
    mini.add_argument("--device", default="auto", help="cpu, cuda, cuda:N or auto (default)")
    mini.add_argument("--precision", default="float64", choices=PRECISION_NAMES)
    mini.add_argument("--seed", type=int, default=None, help="seed for random filaments (default: drawn)")
    mini.add_argument("--json", action="store_true", help="print the result as JSON")
    return parser


def _check(args) -> int:
    scene = Scene.from_toml(args.scene)
    summary = scene.summary()
    if args.json:
        print(json.dumps(summary, indent=2))
    else:
        print(f"{args.scene}: valid scene")
        for key, value in summary.items():
            print(f"  {key:22s} {value}")
    if summary["beads_within_shift"]:
        print(f"warpmedyan: warning: {summary['beads_within_shift']} explicit bead(s) lie closer than the boundary "
              f"shift a0 = {scene.boundary.shift} nm to a wall and start with a large repulsion", file=sys.stderr)
    return 0


def _minimize(args) -> int:
    from .mechanics import ConvergenceWarning
    from .simulation import Simulation

    scene = Scene.from_toml(args.scene)
    sim = Simulation(scene, device=args.device, precision=args.precision, seed=args.seed)
    start = time.perf_counter()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ConvergenceWarning)  # reported in the output below instead
        result = sim.minimize()
    wall = time.perf_counter() - start
    report = {
        "scene": args.scene,
        "device": sim.device,
        "precision": sim.precision,
        "seed": sim.seed,
        "beads": sim.state.beads.count,
        "cylinders": sim.state.cylinders.count,
        "energy_before": result.energy_before,
        "energy_after": result.energy,
        "iterations": result.iterations,
        "converged": result.converged,
        "max_force_pN": result.max_force,
        "reason": result.reason,
        "wall_s": wall,
    }
    if args.json:
        print(json.dumps(report, indent=2))
    else:
        print(f"{args.scene} on {sim.device} ({sim.precision}), seed {sim.seed}")
        print(f"  {'term':18s} {'before (pN nm)':>16s} {'after (pN nm)':>16s}")
        for term in result.energy:
            print(f"  {term:18s} {result.energy_before[term]:16.6g} {result.energy[term]:16.6g}")
        status = "converged" if result.converged else f"NOT converged ({result.reason})"
        print(f"  {status} in {result.iterations} iterations, max force {result.max_force:.4g} pN, {wall:.2f} s")
    return 0 if result.converged else 1


def main(argv: list[str] | None = None) -> int:
    from .mechanics import MinimizationError

    args = _parser().parse_args(argv)
    try:
        return {"check": _check, "minimize": _minimize}[args.command](args)
    except (SceneError, DeviceError) as err:
        print(f"warpmedyan: error: {err}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except MinimizationError as err:
        print(f"warpmedyan: minimization failed: {err}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
