"""Speed–accuracy study: what each speed-up costs in accuracy, against a reference ensemble.

The reference is the exact NRM engine in float64 with 10 ms chemistry windows, the 1 pN minimizer
tolerance and volume exclusion over every pair within the midpoint cutoff (``volume_range`` at the
scene's ``volume_cutoff``). Each variant changes one of these settings:

- tau-leaping at ε = 0.01, 0.03, 0.1 (each window exact where its leaps would fire fewer than
  ``tau_exact_below`` events, the default), and at ε = 0.03 always leaping;
- float32;
- chemistry windows of 0.02 and 0.05 s;
- minimizer tolerances of 0.2 pN (tighter: how far the reference's mechanics is from converged), 2 and
  5 pN;
- L-BFGS without its preconditioner (the default before 2026-12-17), and with the filaments' part alone,
  without volume exclusion's contacts (the default before 2026-12-24); its shift μ at 3 or 10 pN/nm instead of 1;
- a bead's move per line-search step capped at 2 and 4 nm instead of 1 nm (``max_displacement``);
- diffusion split from the reactions every 0.002 and 0.01 s (``diffusion_step``,
  warpmedyan/diffusion_split.py) instead of every jump an event;
- volume exclusion only between cylinders closer than 27 nm (the default ``volume_range``) or 40 nm.

Every variant runs the same R replicas with the same seeds, so replica r starts from the same random
network in every variant.

With ``--branch TRAJECTORY`` the replicas start instead from that trajectory's last checkpoint
(``Simulation.from_trajectory(..., seed=seed + r)``: the same state, their own chemistry from the first
window on), and the reference is the trajectory's own scene as recorded. ``--time`` and ``--after`` then
count from the checkpoint. Only the variants of the minimizer and of volume exclusion's range apply
there (the engine, precision and windows are the checkpoint's). This measures a trade where it costs
most, e.g. in the contracted late state of actomyosin_1um (benchmarks/data/actomyosin_1um_1199s.vtkhdf).

The scene (SCENE below) is a small actomyosin network in a 1 µm box. It starts with 100 random
filaments of 120 monomers (300 cylinders), 3 µM G-actin, 4 µM α-actinin and 0.1 µM NMII. In the first
second the G-actin falls towards its critical concentration while the filaments grow, α-actinin
crosslinks them and the motors bind and walk. So every observable is still moving: the chemistry
(tau-leaping, windows) and the mechanics (precision, tolerance, windows) both show in it.

The observables come from ``warpmedyan.analysis.summarize(trajectory, after=A)``, averaged over the
snapshots at or after A (the rate is pooled over the snapshot intervals after A). They are the mean
filament length, free G-actin, ⟨r_TM⟩, bound linkers, bound motors, R_median and the mechanical energy of
the relaxed network (since 2026-12-24: a minimizer setting can leave soft modes less relaxed at the same
force tolerance, which no other observable would show).

Statistics (benchmarks/comparison.py): for each variant and observable, Δ = variant mean − reference
mean. The 95% confidence interval is Welch's: Δ ± t(0.975, ν)·√(s_v²/n_v + s_r²/n_r), with ν the
Welch–Satterthwaite degrees of freedom. t comes from a hard-coded table (log t linear in 1/ν between
entries), so scipy is not needed; its error is below 0.4% for ν ≥ 1. Δ is significant when the interval
excludes 0. The paired interval (replica r of the variant minus replica r of the reference, Student t
with n − 1 degrees of freedom) and both p-values are in the JSON as well: both members of a pair start
from the same network.

Confirmation: a verdict rests on seven observables, so a variant that differs from the reference in
nothing still shows some significant difference in up to 1 − 0.95⁷ = 30% of studies. A variant that the
rule rejects for an observable (not for a failure) is therefore run on ``--confirm`` more replicas
(default: three times ``--replicas``, seeds continuing), with the reference's replicas of the same
seeds, and its verdict is the rule's on the pooled ensemble. A chance difference of the first replicas
is diluted by the fresh ones, while a real one keeps its sign and its interval narrows. In simulated
studies (tests/test_comparison.py; 7 observables, 8% spread, 8 + 24 replicas) this leaves 4% of
variants that differ in nothing rejected instead of 32%, and rejects a true +8% or +15% in one
observable as often as the first 8 replicas did (57% and 92%). A correction of the seven tests instead
(Holm's) would have let a real effect of +114% pass on 8 replicas for lack of power. The other
variants are compared with the reference's first replicas only, as before the confirmation.

Failures are recorded and the study goes on. A replica can fail in three ways: an exception (NaN
energies: MinimizationError), a crash of the process (a signal), or non-finite observables or
positions. Minimizations that did not converge are counted. Each replica runs in its own Python
process, so a segfault loses only that replica. ``--jobs N`` runs N of them at a time (threads
driving subprocesses; a ProcessPoolExecutor would lose the whole pool to one crashed worker).

Warm: before any timed run, one short run of each engine × precision compiles the kernels into the
cache. Each replica process then runs ``--warmup`` untimed windows of a throwaway simulation (a
different seed) first, which loads the modules and sets up the device. Timed: the wall time of
``sim.run(until=T, out=trajectory)``, which includes writing the snapshots and checkpoints. It is
split with ``sim.timings`` into chemistry, minimization (with the rate updates) and the rest (output).

    python benchmarks/speed_accuracy.py [--device cpu] [--jobs N] [--replicas 8] [--time 1.0]
        [--budget 150] [--confirm 24] [--quick] [--json out.json] [--out docs/performance.md] [--label TEXT]
        [--branch TRAJECTORY --variants reference filament_preconditioner ...]
    python benchmarks/speed_accuracy.py --compile-only --device cuda:0   # fill the kernel cache, nothing timed
    python benchmarks/speed_accuracy.py --table-from results.json   # table only (no matplotlib)
    python benchmarks/speed_accuracy.py --plot-from results.json    # table + docs/performance/speed_accuracy.png

Defaults: 8 replicas of 1 s, observables from 0.5 s. A reference replica of the built-in scene takes
about 3 s on one CPU core (2026-12-24; 20–30 s before the preconditioner), one of the ring scene about
20–45 s, so with ``--jobs 16`` on a 16-core machine the 72 replicas take a few minutes. A replica
past ``--budget`` wall seconds stops after its current window and counts as failed, with the timing
of the part that ran (one still inside a window well past the budget is killed, keeping the timing
of its finished windows). A variant whose minimizations cannot reach the tolerance runs each to
``max_iterations`` (10,000), and the budget is what keeps it from taking hours. With ``--quick``: 3
replicas of 0.3 s, budget 25 s.

The measuring run imports neither scipy nor matplotlib; only ``--plot-from`` imports matplotlib.
"""

from __future__ import annotations

import argparse
import copy
import dataclasses
import itertools
import json
import math
import os
import platform
import signal
import subprocess
import sys
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(ROOT), str(ROOT / "benchmarks")]

from comparison import mean_sd, paired, welch  # noqa: E402

SCENE = {
    "boundary": {"shape": "box", "size": [1000.0, 1000.0, 1000.0]},
    "compartments": {"size": [500.0, 500.0, 500.0]},
    "random_filaments": {"count": 100, "monomers": 120},
    "chemistry": {
        "engine": "nrm",
        "window": 0.01,
        "actin": {"concentration": 3.0},
        "alpha_actinin": {"concentration": 4.0},
        "myosin": {"concentration": 0.1},
    },
    "minimizer": {"force_tolerance": 1.0},
    "run": {"time": 1.0, "snapshot_interval": 0.1},
}
SCENE_TEXT = ("1 µm box, 100 random filaments of 120 monomers (300 cylinders), 3 µM G-actin, 4 µM α-actinin, "
              "0.1 µM NMII, no formin")

# name → (label, knob, overrides of the reference). Knob groups the variants for the recommendation.
VARIANTS = {
    "reference": ("NRM, float64, window 0.01 s, tolerance 1 pN, exclusion to the cutoff (reference)", "reference", {}),
    "tau_0.01": ("tau-leaping ε = 0.01", "engine", {"engine": "tau", "tau_epsilon": 0.01}),
    "tau_0.03": ("tau-leaping ε = 0.03", "engine", {"engine": "tau", "tau_epsilon": 0.03}),
    "tau_0.1": ("tau-leaping ε = 0.1", "engine", {"engine": "tau", "tau_epsilon": 0.1}),
    "tau_0.03_leap": ("tau-leaping ε = 0.03, always leaping", "engine",
                      {"engine": "tau", "tau_epsilon": 0.03, "tau_exact_below": 0.0}),
    "float32": ("float32", "precision", {"precision": "float32"}),
    "window_0.02": ("window 0.02 s", "window", {"window": 0.02}),
    "window_0.05": ("window 0.05 s", "window", {"window": 0.05}),
    "tolerance_0.2": ("tolerance 0.2 pN", "tolerance", {"force_tolerance": 0.2}),
    "tolerance_2": ("tolerance 2 pN", "tolerance", {"force_tolerance": 2.0}),
    "tolerance_5": ("tolerance 5 pN", "tolerance", {"force_tolerance": 5.0}),
    "unpreconditioned": ("L-BFGS without the filament preconditioner", "preconditioner", {"preconditioner": "none"}),
    "filament_preconditioner": ("L-BFGS preconditioned without volume exclusion's contacts", "preconditioner",
                                {"preconditioner": "filament"}),
    "shift_3": ("preconditioner shift μ = 3 pN/nm", "preconditioner", {"preconditioner_shift": 3.0}),
    "shift_10": ("preconditioner shift μ = 10 pN/nm", "preconditioner", {"preconditioner_shift": 10.0}),
    "displacement_2": ("bead move per step ≤ 2 nm", "displacement", {"max_displacement": 2.0}),
    "displacement_4": ("bead move per step ≤ 4 nm", "displacement", {"max_displacement": 4.0}),
    "split_0.002": ("diffusion split every 0.002 s", "diffusion", {"diffusion_step": 0.002}),
    "split_0.01": ("diffusion split every 0.01 s", "diffusion", {"diffusion_step": 0.01}),
    "window_0.05_split_0.01": ("window 0.05 s, diffusion split every 0.01 s", "window",
                               {"window": 0.05, "diffusion_step": 0.01}),
    "range_27": ("exclusion within 27 nm (the default volume_range)", "exclusion", {"volume_range": 27.0}),
    "range_40": ("exclusion within 40 nm", "exclusion", {"volume_range": 40.0, "volume_cutoff": 148.0}),
}

def label_branched_reference(meta: dict) -> None:
    """Name the reference of a ``--branch`` study after the trajectory's own scene (its range included)."""
    if meta.get("branch"):
        VARIANTS["reference"] = ("the trajectory's own scene (reference)", *VARIANTS["reference"][1:])


OBSERVABLES = {  # summarize() key → (table label, unit)
    "mean_filament_length_nm": ("mean length", "nm"),
    "g_actin_uM": ("G-actin", "µM"),
    "treadmilling_rate_per_s": ("⟨r_TM⟩", "/s"),
    "bound_linkers": ("bound linkers", ""),
    "bound_motors": ("bound motors", ""),
    "r_median_nm": ("R_median", "nm"),
    # the relaxed network's: a minimizer setting can leave soft modes less relaxed at the same force tolerance
    "energy_total_pN_nm": ("mechanical energy", "pN·nm"),
}

# ------------------------------------------------------------------------------------------------------
# one replica (runs in its own process)
BRANCH_KEYS = {"force_tolerance", "preconditioner", "preconditioner_shift", "max_displacement", "volume_range",
               "volume_cutoff"}
"""The overrides a variant may have with ``--branch``: the minimizer's and volume exclusion's range."""


def variant_scene(base: dict, overrides: dict, branch: bool = False) -> dict:
    """The scene of a variant: the base with its overrides. The reference's volume exclusion reaches to the
    cutoff, unless the replicas are branched from a trajectory, whose own range is then the reference."""
    scene = copy.deepcopy(base)
    if "window" in overrides:
        scene["chemistry"]["window"] = overrides["window"]
    for key in ("force_tolerance", "preconditioner", "preconditioner_shift", "max_displacement"):
        if key in overrides:
            scene.setdefault("minimizer", {})[key] = overrides[key]
    for key in ("tau_exact_below", "diffusion_step"):
        if key in overrides:
            scene["chemistry"][key] = overrides[key]
    mechanics = scene.setdefault("mechanics", {})  # the reference's range is the whole cutoff
    if "volume_cutoff" in overrides:
        mechanics["volume_cutoff"] = overrides["volume_cutoff"]
    if "volume_range" in overrides or not branch:
        mechanics["volume_range"] = overrides.get("volume_range", mechanics.get("volume_cutoff", 135.0))
    return scene


def scene_of_trajectory(path: str) -> dict:
    """The scene recorded in a trajectory, as the dict of its text (Scene.parse_text)."""
    from warpmedyan import Scene
    from warpmedyan.trajectory import Trajectory

    with Trajectory(path) as source:
        return Scene.parse_text(str(source.meta.attrs["scene"]))


class OverBudget(RuntimeError):
    """A replica ran past its wall-clock budget (raised from sim.run's progress callback)."""


def run_replica(task: dict) -> dict:
    """Run one replica of one variant; every failure is caught and reported in the result. A run past
    ``task["budget"]`` wall seconds stops after its current window; what it did so far is kept."""
    import warnings

    import numpy as np
    import warp as wp

    from warpmedyan import Scene, Simulation
    from warpmedyan.analysis import summarize

    out = {"variant": task["variant"], "replica": task["replica"], "seed": task["seed"], "error": None,
           "warnings": {}, "observables": {}}
    ov = task["overrides"]
    kwargs = {"device": task["device"], "precision": ov.get("precision", "float64"),
              "engine": ov.get("engine", "nrm"), "tau_epsilon": ov.get("tau_epsilon")}
    sim = None
    origin, first_window, first_unconverged = 0.0, 0, 0
    cg = {"iterations": 0, "minimizations": 0}
    start = time.perf_counter()
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        try:
            branch = task.get("branch")
            scene_dict = variant_scene(task["scene"], ov, branch=bool(branch))
            scene = Scene.from_dict(scene_dict)
            out["minimizer"] = dataclasses.asdict(scene.minimizer)

            def branched(seed: int, scene: Scene) -> Simulation:
                sim = Simulation.from_trajectory(branch, device=task["device"], seed=seed)
                sim.scene = scene
                sim.forcefield.set_scene(scene)
                return sim

            if task["warmup"]:  # untimed: module loads, device set-up, first allocations
                if branch:
                    warm = branched(task["seed"] + 7919, scene)
                else:  # short minimizations
                    quick = copy.deepcopy(scene_dict)
                    quick.setdefault("minimizer", {})["max_iterations"] = 20
                    warm = Simulation(Scene.from_dict(quick), seed=task["seed"] + 7919, **kwargs)
                for _ in range(task["warmup"]):
                    warm.step()
                wp.synchronize_device(warm.device)
                del warm
            caught.clear()
            sim = branched(task["seed"], scene) if branch else Simulation(scene, seed=task["seed"], **kwargs)
            # (0, 0, 0) unless branched: a checkpoint restores the clock, the window count and the unconverged count
            origin, first_window, first_unconverged = sim.time, sim.windows_done, sim.unconverged_minimizations
            out["device_name"] = wp.get_device(sim.device).name
            minimize = sim.minimize

            def counted(*args, **kw):
                result = minimize(*args, **kw)
                cg["iterations"] += result.iterations
                cg["minimizations"] += 1
                return result

            def progress(s):
                wall = time.perf_counter() - start
                Path(task["progress"]).write_text(json.dumps({  # read by the parent if it has to kill us
                    "partial_wall_s": wall, "sim_s": s.time - origin, "windows": s.windows_done - first_window,
                    "chemistry_s": s.timings["chemistry"], "minimization_s": s.timings["minimization"],
                    "cg_iterations": cg["iterations"], "minimizations": cg["minimizations"],
                    "unconverged": s.unconverged_minimizations - first_unconverged}))
                if wall > task["budget"]:
                    raise OverBudget(f"over the {task['budget']:g} s wall budget at t = {s.time:.3g} s")

            sim.minimize = counted
            path = Path(task["trajectory"])
            start = time.perf_counter()
            sim.run(until=origin + task["time"], out=path, progress=progress)
            wp.synchronize_device(sim.device)
            out["wall_s"] = time.perf_counter() - start
            finite = bool(np.isfinite(sim.bead_positions()).all())
            summary = summarize(path, after=origin + task["after"])
            out["observables"] = {k: summary.get(k) for k in OBSERVABLES}
            bad = [k for k, v in out["observables"].items() if v is not None and not math.isfinite(v)]
            if not finite or bad:
                out["error"] = "non-finite " + ", ".join((["bead positions"] if not finite else []) + bad)
        except Exception as exc:  # noqa: BLE001 — a failing variant is a result, not a crash
            out["error"] = f"{type(exc).__name__}: {str(exc).splitlines()[0][:300] if str(exc) else ''}"
            if sim is not None and sim.time > 0:  # timings of the part that ran
                out["partial_wall_s"] = time.perf_counter() - start
        finally:
            Path(task["trajectory"]).unlink(missing_ok=True)
    if sim is not None:
        out.update(sim_s=sim.time - origin, windows=sim.windows_done - first_window,
                   chemistry_s=sim.timings["chemistry"],
                   minimization_s=sim.timings["minimization"], cg_iterations=cg["iterations"],
                   minimizations=cg["minimizations"], unconverged=sim.unconverged_minimizations - first_unconverged,
                   cylinders=sim.state.cylinders.count, linkers=sim.state.linkers.count,
                   motors=sim.state.motors.count, exact_windows=getattr(sim.engine, "exact_windows", None))
    for w in caught:
        key = w.category.__name__
        entry = out["warnings"].setdefault(key, {"count": 0, "first": str(w.message)[:200]})
        entry["count"] += 1
    return out


def worker_main(task_path: str, result_path: str) -> None:
    import faulthandler

    from warpmedyan.device import resolve_device

    faulthandler.enable()  # a segfault then names the Python line that launched the kernel

    task = json.loads(Path(task_path).read_text())
    task["device"] = resolve_device(task["device"])
    Path(result_path).write_text(json.dumps(run_replica(task)))


def spawn(task: dict, workdir: Path) -> dict:
    """Run one task in a fresh Python process and read its result. A crash is a result; so is a run
    still going well past its budget (inside one long minimization: 10 s + a quarter of the budget
    more), which is killed and keeps the timings of its finished windows."""
    tag = f"{task['variant']}_{task['replica']}"
    task_path, result_path = workdir / f"{tag}.task.json", workdir / f"{tag}.result.json"
    progress = workdir / f"{tag}.progress.json"
    task = {**task, "trajectory": str(workdir / f"{tag}.vtkhdf"), "progress": str(progress)}
    task_path.write_text(json.dumps(task))
    cmd = [sys.executable, str(Path(__file__).resolve()), "--worker", str(task_path), str(result_path)]
    base = {"variant": task["variant"], "replica": task["replica"], "seed": task["seed"], "warnings": {},
            "observables": {}}
    limit = 1.25 * task["budget"] + 10.0 + 30.0  # 30 s for start-up and the warm-up windows
    try:  # subprocess.run kills (SIGKILL) on timeout; SIGTERM would only end sim.run after its window
        proc = subprocess.run(cmd, capture_output=True, text=True, timeout=limit)
    except subprocess.TimeoutExpired:
        partial = json.loads(progress.read_text()) if progress.exists() else {}
        Path(task["trajectory"]).unlink(missing_ok=True)
        t = partial.get("sim_s", 0.0)
        return {**base, **partial, "error": f"killed {limit:g} s after its start, inside one window, past the "
                f"{task['budget']:g} s budget, at t = {t:.3g} s"}
    if proc.returncode != 0 or not result_path.exists():
        if proc.returncode < 0:
            why = f"process killed by {signal.Signals(-proc.returncode).name}"
        else:
            why = f"process exited with status {proc.returncode}"
        lines = [line for line in proc.stderr.strip().splitlines() if line.strip() and "CUDA driver" not in line]
        where = next((line.strip() for line in lines if "warpmedyan/" in line), "")  # innermost frame
        tail = lines[-1].strip() if lines and proc.returncode > 0 else where
        partial = json.loads(progress.read_text()) if progress.exists() else {}
        return {**base, **partial, "error": why + (f" ({tail[:300]})" if tail else "")}
    return json.loads(result_path.read_text())


# ------------------------------------------------------------------------------------------------------
# summary
def summarize(runs: dict[str, list[dict]], replicas: int) -> dict:
    """Every variant's summary: a confirmed variant (more than ``replicas`` replicas) against every replica
    of the reference, the others against the reference's first ``replicas`` (their own seeds)."""
    reference = runs.get("reference")
    first = [r for r in reference if r["replica"] < replicas] if reference is not None else None
    return {name: summarize_variant(name, rs, reference if len(rs) > replicas or name == "reference" else first)
            for name, rs in runs.items()}


def summarize_variant(name: str, runs: list[dict], reference: list[dict] | None) -> dict:
    ok = [r for r in runs if r.get("error") is None and "wall_s" in r]
    s = {"n": len(runs), "n_ok": len(ok), "failures": [f"replica {r['replica']}: {r['error']}" for r in runs
                                                       if r.get("error")],
         "unconverged": sum(r.get("unconverged", 0) for r in runs),
         "minimizations": sum(r.get("minimizations", 0) for r in runs),
         "warnings": {}}
    for r in runs:
        for k, w in r.get("warnings", {}).items():
            s["warnings"][k] = s["warnings"].get(k, 0) + w["count"]
    if ok:
        per = [r["wall_s"] / r["sim_s"] for r in ok]
        wall = sum(r["wall_s"] for r in ok)
        chem, mini = sum(r["chemistry_s"] for r in ok), sum(r["minimization_s"] for r in ok)
        s.update(wall_per_sim_s=mean_sd(per)[0], wall_per_sim_s_sd=mean_sd(per)[1], wall_per_sim_s_values=per,
                 chemistry_frac=chem / wall,
                 minimization_frac=mini / wall, other_frac=max(0.0, 1.0 - (chem + mini) / wall),
                 cg_per_window=sum(r["cg_iterations"] for r in ok) / max(1, sum(r["windows"] for r in ok)))
    partial = [r for r in runs if r.get("partial_wall_s") and r.get("sim_s")]
    if partial:  # the part of the failed replicas that ran
        per = [r["partial_wall_s"] / r["sim_s"] for r in partial]
        s.update(partial_wall_per_sim_s=mean_sd(per)[0], partial_sim_s=mean_sd([r["sim_s"] for r in partial])[0],
                 partial_cg_per_window=sum(r["cg_iterations"] for r in partial) / max(1, sum(r["windows"]
                                                                                          for r in partial)))
    if reference is not None:  # what the rule compares the unconverged minimizations with
        s["reference_unconverged"] = sum(r.get("unconverged", 0) for r in reference)
    s["observables"] = {}
    ref_ok = [r for r in (reference or []) if r.get("error") is None and "wall_s" in r]
    for key in OBSERVABLES:
        vals = [r["observables"][key] for r in ok if r["observables"].get(key) is not None]
        entry = {"n": len(vals)}
        if vals:
            entry["mean"], entry["sd"] = mean_sd(vals)
        if reference is not None and name != "reference":
            ref_vals = [r["observables"][key] for r in ref_ok if r["observables"].get(key) is not None]
            entry["welch"] = welch(vals, ref_vals)
            by_rep = {r["replica"]: r["observables"][key] for r in ref_ok if r["observables"].get(key) is not None}
            entry["paired"] = paired([(r["observables"][key], by_rep[r["replica"]]) for r in ok
                                      if r["observables"].get(key) is not None and r["replica"] in by_rep])
            if ref_vals and entry["welch"] is not None:
                ref_mean = mean_sd(ref_vals)[0]
                entry["ref_mean"] = ref_mean
                scale = abs(ref_mean) if ref_mean else math.nan
                w = entry["welch"]
                entry["rel"] = {k: 100.0 * w[k] / scale for k in ("diff", "lo", "hi")}
        s["observables"][key] = entry
    return s


def assess(results: dict, threshold: float) -> dict:
    """Acceptability per variant under the stated rule, and the recommendation text."""
    summ = results["summary"]
    ref = summ.get("reference", {})
    verdict = {}
    for name, s in summ.items():
        if name == "reference":
            continue
        reasons = []
        if s["n_ok"] < s["n"]:
            reasons.append(f"{s['n'] - s['n_ok']} of {s['n']} replicas failed")
        ref_unconverged = s.get("reference_unconverged", ref.get("unconverged", 0))
        if s["unconverged"] > ref_unconverged:
            reasons.append(f"{s['unconverged']} unconverged minimizations (reference {ref_unconverged})")
        assessed, compared, off = True, 0, []
        for key, e in s["observables"].items():
            if e.get("n", 0) == 0 and ref.get("observables", {}).get(key, {}).get("n", 0) == 0:
                continue  # measured by neither (e.g. no treadmilling rate within a branch's short window)
            w, rel = e.get("welch"), e.get("rel")
            if w is None or rel is None or not math.isfinite(rel["diff"]):
                assessed = False
                continue
            compared += 1
            if w["significant"] and abs(rel["diff"]) > threshold:
                off.append(f"{OBSERVABLES[key][0]} {rel['diff']:+.1f}%")
        assessed = assessed and compared > 0
        verdict[name] = {"acceptable": assessed and not reasons and not off and "wall_per_sim_s" in s,
                         "assessed": assessed, "reasons": reasons + off, "observables_off": bool(off) and not reasons}
    return verdict


def recommendation(results: dict, threshold: float) -> list[str]:
    summ, meta = results["summary"], results["meta"]
    ref = summ.get("reference", {})
    rule = (f"Rule: a variant is *acceptable* when every replica finished (no exception, crash or non-finite "
            f"value), it had no more unconverged minimizations than the reference, and for every observable "
            f"the difference from the reference is either not significant (the Welch 95% interval contains 0) "
            f"or smaller than {threshold:g}% of the reference mean (an observable that neither side measured is "
            f"left out; at least one must be compared). A variant rejected for an observable is judged again on "
            f"its replicas pooled with more of its own and of the reference's (fresh seeds). A variant "
            f"counts as faster only when its wall "
            "time per simulated second is significantly lower (Welch 95%). The recommended setting of each knob is "
            "the fastest acceptable one that is faster, else the reference's.")
    if meta["replicas"] < 2 or "wall_per_sim_s" not in ref:
        return [rule, "", f"Not assessed here: {meta['replicas']} replica(s) per variant give timings but no "
                "confidence intervals; take the accuracy from an ensemble run."]
    verdict = assess(results, threshold)
    speed = {n: ref["wall_per_sim_s"] / s["wall_per_sim_s"] for n, s in summ.items() if "wall_per_sim_s" in s}

    def faster(n: str) -> bool:
        w = welch(summ[n].get("wall_per_sim_s_values", []), ref.get("wall_per_sim_s_values", []))
        return w is not None and w["significant"] and w["diff"] < 0

    lines = [rule, ""]
    good = [n for n, v in verdict.items() if v["acceptable"] and faster(n)]
    bad = {n: v for n, v in verdict.items() if not v["acceptable"]}
    slow = [n for n, v in verdict.items() if v["acceptable"] and not faster(n)]
    if good:
        best = max(good, key=lambda n: speed[n])
        lines.append(f"**Recommended from these numbers.** The fastest acceptable variant is *{VARIANTS[best][0]}*: "
                     f"{speed[best]:.2g}× the reference's speed.")
    else:
        lines.append("**Recommended from these numbers.** No variant is both acceptable and faster, so keep the "
                     "reference settings.")
    lines.append("")
    knobs = {}
    for name, (label, knob, _) in VARIANTS.items():
        if knob != "reference" and name in summ:
            knobs.setdefault(knob, []).append(name)
    defaults = {"engine": "`engine = \"nrm\"`", "precision": "float64", "window": "`window = 0.01`",
                "tolerance": "`force_tolerance = 1`", "preconditioner": "`preconditioner = \"contacts\"`",
                "diffusion": "`diffusion_step = 0`", "displacement": "`max_displacement = 1`",
                "exclusion": "`volume_range` at `volume_cutoff`"}
    per_knob = []
    for knob, names in knobs.items():
        cands = [n for n in names if n in good]
        if cands:
            n = max(cands, key=lambda n: speed[n])
            per_knob.append(f"{knob}: {VARIANTS[n][0]} ({speed[n]:.2g}×)")
        else:
            per_knob.append(f"{knob}: keep {defaults[knob]}")
    lines.append("- Per knob: " + "; ".join(per_knob) + ".")
    if slow:
        lines.append("- Acceptable but not significantly faster: " + ", ".join(
            f"{VARIANTS[n][0]} ({speed[n]:.2g}×)" for n in slow) + ".")
    if bad:
        lines.append("- Not acceptable: " + "; ".join(
            f"{VARIANTS[n][0]} ({', '.join(v['reasons']) or 'not assessed'})" for n, v in bad.items()) + ".")
    confirmed = meta.get("confirmed") or []
    if confirmed:
        replicas = meta["replicas"]
        first = assess({"summary": summarize({n: [r for r in rs if r["replica"] < replicas]
                                               for n, rs in results["runs"].items()}, replicas)}, threshold)
        lines.append(f"- Rejected by the first {replicas} replicas, then judged on {replicas + meta['confirm']}: "
                     + "; ".join(
            f"{VARIANTS[n][0]} ({', '.join(first[n]['reasons'])}: "
            + ("confirmed" if not verdict[n]["acceptable"] else "not confirmed, acceptable") + ")"
            for n in confirmed) + ".")
    halves = [abs(e["rel"]["hi"] - e["rel"]["diff"]) for n, s in summ.items() if n != "reference"
              for e in s["observables"].values() if e.get("rel") and math.isfinite(e["rel"]["diff"])]
    if halves:
        halves.sort()
        lines.append(f"- Resolution: the median half-width of the intervals is {halves[len(halves) // 2]:.2g}% of the "
                     f"reference mean (largest {halves[-1]:.2g}%). Smaller errors are not excluded by "
                     f"{meta['replicas']} replicas of {meta['time']:g} s. Combinations of settings were not run, and "
                     "their errors may add up.")
    return lines


# ------------------------------------------------------------------------------------------------------
# output
def fmt(x: float | None, digits: int = 3) -> str:
    if x is None or not math.isfinite(x):
        return "–"
    return f"{x:.{digits}g}"


def confirmation(meta: dict) -> str:
    """The sentence on the variants run again on more replicas (empty when none was)."""
    names = meta.get("confirmed") or []
    if not names:
        return ""
    first, last = meta["seed"] + meta["replicas"], meta["seed"] + meta["replicas"] + meta["confirm"] - 1
    return (f"Rejected for an observable by those replicas, and so run on {meta['confirm']} more with the reference "
            f"(seeds {first}…{last}) and judged on all of them: {', '.join(VARIANTS[n][0] for n in names)}. The "
            f"reference's rows are over all its replicas; the other variants are compared with its first "
            f"{meta['replicas']}. ")


def table(results: dict, threshold: float) -> list[str]:
    meta, summ = results["meta"], results["summary"]
    ref = summ.get("reference", {})
    label = meta.get("label") or f"{meta['device_name']} ({meta['device']})"
    jobs = (f"{meta['jobs']} replicas at a time, each in its own process"
            + (" sharing the one GPU (timings include that contention)" if meta["device"].startswith("cuda")
               and meta["jobs"] > 1 else ""))
    mini = meta.get("minimizer") or {}
    la = meta.get("load_average")
    load = (f"; load average {la[0]:.1f} at the start and {la[1]:.1f} at the end on {meta['cpu_count']} cores"
            if la and meta["device"] == "cpu" else "")
    method = f"Minimizer: {mini['method']} (the scene's default). " if mini.get("method") else ""
    lines = [
        f"### Speed–accuracy on {label}",
        f"Measured {meta['date']} with `benchmarks/speed_accuracy.py` on {meta['device_name']} ({meta['device']}). "
        f"Warm: kernels compiled before timing, and each replica ran {meta['warmup']} untimed windows of a throwaway "
        f"simulation first. Scene: {meta['scene_text']}. {meta['replicas']} replicas per variant (seeds "
        f"{meta['seed']}…{meta['seed'] + meta['replicas'] - 1}, the same in every variant), {meta['time']:g} "
        f"simulated s each; observables averaged from {meta['after']:g} s; {jobs}{load}. {confirmation(meta)}{method}"
        "Wall time is that of `sim.run`, snapshots every 0.1 s included. Welch 95% intervals; **bold**: significant.",
        "",
        "| variant | replicas ok | unconverged minimizations | wall s per simulated s | speed-up | "
        "chemistry / minimization / other | minimizer iterations per window |",
        "|---|---:|---:|---:|---:|---|---:|",
    ]
    for name, s in summ.items():
        wall = s.get("wall_per_sim_s")
        speed = ref.get("wall_per_sim_s", math.nan) / wall if wall else None
        split = (f"{s['chemistry_frac']:.0%} / {s['minimization_frac']:.0%} / {s['other_frac']:.0%}"
                 if wall else "–")
        if wall:
            cells = [f"{fmt(wall)} ± {fmt(s.get('wall_per_sim_s_sd'), 2)}", f"{fmt(speed, 2)}×", split,
                     fmt(s.get("cg_per_window"))]
        elif s.get("partial_wall_per_sim_s"):  # no replica finished: the part that ran
            p = s["partial_wall_per_sim_s"]
            cells = [f"{fmt(p)} (first {fmt(s['partial_sim_s'], 2)} s only)", "–", "–",
                     fmt(s.get("partial_cg_per_window"))]
        else:
            cells = ["–", "–", "–", "–"]
        lines.append(f"| {VARIANTS[name][0]} | {s['n_ok']} / {s['n']} | {s['unconverged']} of {s['minimizations']} | "
                     + " | ".join(cells) + " |")
    heads = [f"{lab} ({unit})" if unit else lab for lab, unit in OBSERVABLES.values()]
    lines += ["", "Observables: the reference's mean ± sd, then each variant's Δ = variant − reference with the "
              "95% interval and Δ as a percentage of the reference mean.", "",
              "| variant | " + " | ".join(heads) + " |", "|---|" + "---:|" * len(heads)]
    cells = []
    for key in OBSERVABLES:
        e = ref.get("observables", {}).get(key, {})
        cells.append(f"{fmt(e.get('mean'))} ± {fmt(e.get('sd'), 2)}" if "mean" in e else "–")
    lines.append(f"| {VARIANTS['reference'][0]} | " + " | ".join(cells) + " |")
    for name, s in summ.items():
        if name == "reference":
            continue
        cells = []
        for key in OBSERVABLES:
            e = s["observables"].get(key, {})
            w, rel = e.get("welch"), e.get("rel")
            if not w:
                cells.append("–")
                continue
            text = f"{w['diff']:+.3g} [{w['lo']:+.3g}, {w['hi']:+.3g}]"
            if rel and math.isfinite(rel["diff"]):
                text += f" ({rel['diff']:+.1f}%)"
            cells.append(f"**{text}**" if w["significant"] else text)
        lines.append(f"| {VARIANTS[name][0]} | " + " | ".join(cells) + " |")
    sig = [f"{VARIANTS[n][0]}: {OBSERVABLES[k][0]} {e['paired']['diff']:+.3g} [{e['paired']['lo']:+.3g}, "
           f"{e['paired']['hi']:+.3g}]" for n, s in summ.items() if n != "reference"
           for k, e in s["observables"].items() if e.get("paired") and e["paired"]["significant"]]
    lines += ["", "Paired intervals (replica r of a variant minus replica r of the reference, which starts from the "
              "same network; Student t, in the JSON) are narrower where the starting network dominates the spread. "
              "Significant paired differences: " + ("; ".join(sig) if sig else "none") + "."]
    failures = [f"{VARIANTS[n][0]}: " + "; ".join(s["failures"]) for n, s in summ.items() if s["failures"]]
    warns = [f"{VARIANTS[n][0]}: " + ", ".join(f"{c} {k}" for k, c in s["warnings"].items())
             for n, s in summ.items() if s["warnings"]]
    if failures:
        lines += ["", "Failures: " + " · ".join(failures) + "."]
    if warns:
        lines += ["", "Warnings raised during the timed runs: " + " · ".join(warns) + "."]
    lines += ["", *recommendation(results, threshold)]
    return lines


def write_table(results: dict, out: Path, threshold: float, figure: Path | None = None) -> None:
    from chemistry import write_block

    lines = table(results, threshold)
    if figure is not None:  # drawn from the same results
        rel = os.path.relpath(figure, out.parent)
        lines += ["", f"![Speed-up against the difference from the reference, per observable]({rel})"]
    write_block(out, f"speed_accuracy:{results['meta']['device']}", lines)


def plot(results: dict, path: Path, threshold: float) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.ticker import FuncFormatter

    summ = results["summary"]
    ref = summ["reference"]
    columns = math.ceil(len(OBSERVABLES) / 2)
    fig, axes = plt.subplots(2, columns, figsize=(13 * columns / 3, 7.8), constrained_layout=True)
    for ax in axes.flat[len(OBSERVABLES):]:
        ax.set_visible(False)
    colors = {"engine": "tab:blue", "precision": "tab:purple", "window": "tab:green", "tolerance": "tab:orange",
              "preconditioner": "tab:red", "diffusion": "tab:brown", "displacement": "tab:olive",
              "exclusion": "tab:cyan"}
    # one marker a variant; they repeat (with another knob's colour) only past matplotlib's 25
    markers = dict(zip(VARIANTS, itertools.cycle("o^sDvPXph*d<>H8+x1234|_.,")))
    handles = {}
    for ax, (key, (lab, unit)) in zip(axes.flat, OBSERVABLES.items()):
        ax.axhspan(-threshold, threshold, color="0.92", zorder=0)
        ax.axhline(0.0, color="0.4", lw=0.8)
        for name, s in summ.items():
            e = s["observables"].get(key, {})
            rel = e.get("rel")
            if name == "reference" or not rel or not math.isfinite(rel["diff"]) or "wall_per_sim_s" not in s:
                continue
            x = ref["wall_per_sim_s"] / s["wall_per_sim_s"]
            color = colors[VARIANTS[name][1]]
            sig = e["welch"]["significant"]
            h = ax.errorbar([x], [rel["diff"]], yerr=[[rel["diff"] - rel["lo"]], [rel["hi"] - rel["diff"]]],
                            fmt=markers[name], color=color, mfc=color if sig else "white", ms=7, capsize=3)
            handles.setdefault(name, h)
        ax.set_xscale("log")
        ax.xaxis.set_major_formatter(FuncFormatter(lambda v, _: f"{v:g}"))
        ax.xaxis.set_minor_formatter(FuncFormatter(lambda v, _: f"{v:g}" if f"{v:g}".lstrip("0.")[:1] in "25"
                                                   else ""))
        mean = ref["observables"].get(key, {}).get("mean")
        ax.set_title(f"{lab}" + (f" (reference {mean:.3g} {unit})".replace(" )", ")") if mean is not None else ""),
                     fontsize=10)
        ax.set_xlabel("speed-up vs reference")
        ax.set_ylabel("Δ vs reference (% of its mean)")
    failed = [VARIANTS[n][0] for n, s in summ.items() if n != "reference" and "wall_per_sim_s" not in s]
    fig.legend([handles[n] for n in handles], [VARIANTS[n][0] for n in handles], loc="outside lower center",
               ncol=4, fontsize=9, frameon=False)
    meta = results["meta"]
    fig.suptitle(f"Speed–accuracy, {meta.get('label') or meta['device_name']}: {meta['replicas']} replicas × "
                 f"{meta['time']:g} s; Welch 95% intervals, filled = significant, grey band ±{threshold:g}%"
                 + (f"; no replica finished: {', '.join(failed)}" if failed else ""), fontsize=11)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=130)
    print("wrote", path)


# ------------------------------------------------------------------------------------------------------
def main() -> None:
    if len(sys.argv) == 4 and sys.argv[1] == "--worker":
        worker_main(sys.argv[2], sys.argv[3])
        return
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--device", default="cpu", help="cpu, cuda, cuda:N (default cpu)")
    parser.add_argument("--jobs", type=int, default=1, help="replicas run at a time, each in its own process")
    parser.add_argument("--replicas", type=int, default=8)
    parser.add_argument("--time", type=float, default=1.0, help="simulated s per replica")
    parser.add_argument("--after", type=float, default=None, help="observables averaged from here (default time/2)")
    parser.add_argument("--seed", type=int, default=1000, help="replica r uses seed + r in every variant")
    parser.add_argument("--warmup", type=int, default=2, help="untimed windows of a throwaway run per replica")
    parser.add_argument("--variants", nargs="+", default=list(VARIANTS), choices=list(VARIANTS))
    parser.add_argument("--scene", help="a scene TOML (or JSON) to use instead of the built-in one")
    parser.add_argument("--branch", help="start every replica from this trajectory's last checkpoint")
    parser.add_argument("--budget", type=float, default=150.0,
                        help="wall s per replica; a replica past it stops and counts as failed (default 150)")
    parser.add_argument("--quick", action="store_true", help="3 replicas of 0.3 s, budget 25 s")
    parser.add_argument("--compile-only", action="store_true",
                        help="only compile the kernels of every engine × precision into the cache, then stop")
    parser.add_argument("--threshold", type=float, default=5.0, help="%% of the reference mean in the rule")
    parser.add_argument("--confirm", type=int, default=None,
                        help="replicas added to a variant rejected for an observable, and to the reference, before "
                             "its final verdict (default: 3 × --replicas; 0: no confirmation)")
    parser.add_argument("--label", help="heading of the table (default: the device)")
    parser.add_argument("--json", help="write the results here")
    parser.add_argument("--out", default=str(ROOT / "docs" / "performance.md"), help="markdown to update")
    parser.add_argument("--no-table", action="store_true", help="do not touch the markdown")
    parser.add_argument("--table-from", help="only rewrite the table from a results JSON")
    parser.add_argument("--plot-from", help="rewrite the table and draw docs/performance/speed_accuracy.png")
    parser.add_argument("--figure", default=str(ROOT / "docs" / "performance" / "speed_accuracy.png"))
    args = parser.parse_args()

    if args.table_from or args.plot_from:
        results = json.loads(Path(args.table_from or args.plot_from).read_text())
        runs = results["runs"]  # the summary is recomputed, so that a JSON from an older script version renders
        results["summary"] = summarize(runs, results["meta"]["replicas"])
        label_branched_reference(results["meta"])
        if args.plot_from:
            plot(results, Path(args.figure), args.threshold)
        if not args.no_table:
            write_table(results, Path(args.out), args.threshold, Path(args.figure) if args.plot_from else None)
        return

    if args.quick:
        args.replicas, args.time, args.budget = 3, 0.3, 25.0
    if args.confirm is None:
        args.confirm = 3 * args.replicas
    if args.branch is not None:
        wrong = [v for v in args.variants if set(VARIANTS[v][2]) - BRANCH_KEYS]
        if args.scene is not None or wrong:
            parser.error("--branch takes the trajectory's scene, and only the variants of the minimizer and of "
                         f"volume_range (not --scene{', nor ' + ', '.join(wrong) if wrong else ''})")
        base = scene_of_trajectory(args.branch)
    elif args.scene is not None and args.scene.endswith(".json"):  # e.g. a generated scene's Scene.source
        base = json.loads(Path(args.scene).read_text())
    elif args.scene is not None:
        import tomllib  # Python ≥ 3.11

        base = tomllib.loads(Path(args.scene).read_text())
    else:
        base = SCENE
    base = copy.deepcopy(base)
    base.setdefault("run", {})["snapshot_interval"] = base.get("run", {}).get("snapshot_interval", 0.1)
    if args.branch is not None:  # a long run's interval (10 s) would leave one snapshot to average
        base["run"]["snapshot_interval"] = 0.1
    longest = max([0.01, base.get("chemistry", {}).get("window", 0.01)]
                  + [VARIANTS[v][2].get("window", 0.0) for v in args.variants])
    args.time = math.ceil(args.time / longest - 1e-9) * longest  # every variant ends on its window grid
    after = args.time / 2 if args.after is None else args.after
    variants = ["reference"] + [v for v in args.variants if v != "reference"]

    with tempfile.TemporaryDirectory(prefix="speed_accuracy_") as tmp:
        workdir = Path(tmp)

        def task(name: str, replica: int, t: float, warmup: int) -> dict:
            return {"variant": name, "replica": replica, "seed": args.seed + replica, "device": args.device,
                    "scene": base, "overrides": VARIANTS[name][2], "time": t, "after": after if after < t else t / 2,
                    "warmup": warmup, "budget": args.budget, "branch": args.branch}

        load0 = os.getloadavg()[0]
        # compile every engine × precision once, so that no timed run compiles
        start = time.perf_counter()
        combos = {}
        for name in variants:
            ov = VARIANTS[name][2]
            combos.setdefault((ov.get("engine", "nrm"), ov.get("precision", "float64")), name)
        for name in combos.values():  # each in a process of its own, one after another
            r = spawn({**task(name, -1, 0.02, 0), "seed": args.seed + 100_000,
                       "scene": {**base, "minimizer": {**base.get("minimizer", {}), "max_iterations": 20}}},
                      workdir)
            print(f"compiled/loaded for {name}: {r.get('error') or 'ok'}", flush=True)
        print(f"warm-up {time.perf_counter() - start:.1f} s", flush=True)
        if args.compile_only:
            return

        runs: dict[str, list[dict]] = {name: [] for name in variants}

        def ensemble(names: list[str], replicas: range) -> None:
            tasks = [task(name, r, args.time, args.warmup) for r in replicas for name in names]
            with ThreadPoolExecutor(max_workers=max(1, args.jobs)) as pool:
                for res in pool.map(lambda t: spawn(t, workdir), tasks):
                    runs[res["variant"]].append(res)
                    wall = f"{res['wall_s']:.1f} s" if "wall_s" in res else "–"
                    print(f"{res['variant']:>12} replica {res['replica']}: wall {wall}, error {res.get('error')}, "
                          f"warnings {sum(w['count'] for w in res.get('warnings', {}).values())}", flush=True)

        start = time.perf_counter()
        ensemble(variants, range(args.replicas))
        confirmed = []
        if args.confirm > 0 and args.replicas >= 2:  # rejections for an observable, run again on more replicas
            first = assess({"summary": summarize(runs, args.replicas)}, args.threshold)
            confirmed = [name for name in variants if first.get(name, {}).get("observables_off")]
            if confirmed:
                print("confirming on more replicas: " + ", ".join(confirmed), flush=True)
                ensemble(["reference"] + confirmed, range(args.replicas, args.replicas + args.confirm))
        elapsed = time.perf_counter() - start

    names = [r.get("device_name") for rs in runs.values() for r in rs if r.get("device_name")]
    minimizer = next((r["minimizer"] for r in runs["reference"] if r.get("minimizer")), None)
    device_name = names[0] if names else args.device
    if device_name.lower() == "cpu":
        device_name = f"CPU {platform.machine()} ({os.cpu_count()} cores)"
    results = {
        "meta": {"device": args.device if args.device != "cuda" else "cuda:0", "device_name": device_name,
                 "label": args.label, "date": time.strftime("%Y-%m-%d"), "jobs": args.jobs, "warmup": args.warmup,
                 "replicas": args.replicas, "confirm": args.confirm, "confirmed": confirmed, "time": args.time,
                 "after": after, "seed": args.seed, "budget": args.budget,
                 "scene": base, "branch": args.branch,
                 "scene_text": (f"branched from the last checkpoint of `{args.branch}`, with its own scene as the "
                                "reference" if args.branch else SCENE_TEXT if args.scene is None else args.scene),
                 "elapsed_s": elapsed, "threshold_pct": args.threshold, "minimizer": minimizer,
                 "load_average": [load0, os.getloadavg()[0]], "cpu_count": os.cpu_count(),
                 "statistics": "Welch two-sample t interval (95%), t from a table interpolated in 1/df; "
                               "paired Student interval and p-values also given; variants rejected for an "
                               "observable judged again on the pooled replicas"},
        "runs": runs,
    }
    label_branched_reference(results["meta"])
    if args.json:  # the runs first, so that a failure below loses no measurement (--table-from redoes the rest)
        Path(args.json).write_text(json.dumps(results, indent=1))
    results["summary"] = summarize(runs, args.replicas)
    results["assessment"] = assess(results, args.threshold)
    results["recommendation"] = recommendation(results, args.threshold)
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=1))
        print("wrote", args.json)
    if not args.no_table:
        write_table(results, Path(args.out), args.threshold)
    print("\n".join(table(results, args.threshold)))
    print(f"ensemble wall time {elapsed:.0f} s")


if __name__ == "__main__":
    main()
