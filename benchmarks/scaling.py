"""Scaling and memory: cost per simulated second against system size, device memory per cylinder and
per ring-scene replica, and N independent simulations stepped in one process.

**Sizes.** The networks are random, at the paper's actin density: 602 full cylinders per µm³, i.e.
40 µM in filaments, as in benchmarks/mechanics.py. Filaments of four full cylinders (432 nm) sit in
a cube (wall shift 50 nm) sized for 1e3, 3e3, 1e4, 3e4 and 1e5 cylinders. Each network has
chemistry: G-actin at 0.2 µM (near its critical 0.17 µM, so the network keeps its size) and 0.2 µM
α-actinin, which crosslinks. A window is then chemistry plus minimization plus the rate updates.
NMII is off by default (``--myosin`` µM adds it): walking motors make the minimizer's work per window
depend on how far they walked more than on the size of the network.

For each size:

- build the simulation (timed);
- relax the random start with one untimed minimization;
- run ``--warmup`` untimed windows;
- run ``--windows`` timed windows of ``sim.step()``: wall per window, split into chemistry and
  minimization, and minimizer iterations per window;
- measure the cost of one minimizer iteration: add 0.5 nm Gaussian noise to the beads, then
  minimize for ``--iterations`` iterations at a tolerance of 1e-9 pN (the scene's method). With
  linkers only the windows barely load the network, and most of their minimizations take a handful
  of iterations, so the windows alone say little about the iteration cost.

The growth exponents are least-squares slopes of log(cost) against log(cylinders), with their
standard errors.

**Memory.** Warp's allocation tracker (``wp.ScopedMemoryTracker``) is on from before the Simulation
is built. It records every Warp allocation, hash grids included. Reported per device: the live bytes
after the timed windows and the peak (which includes the minimizer's temporary buffers and the
doubling of growing arrays). A cross-check: the sum of the capacities of the distinct ``wp.array``
buffers reachable from the Simulation object, per component. On CUDA, the device's memory-pool usage
is reported as well. Bytes per cylinder: live bytes / cylinders, and the slope of a linear fit of
live bytes against cylinders.

**The ring scene** (examples/ring_disk.toml at its steady-state composition:
benchmarks/chemistry.py's ring_scene, 820 filaments of 148 monomers, 4 µM α-actinin, 0.06 µM NMII)
runs 0.3 s of chemistry, so that linkers and motors bind, and then one full window. Its live and peak
bytes are the memory of one ring-scene replica, against the target of ≤ 100 MB. The memory is
recorded after the build and after every 5 chemistry windows, so a run that crashes still reports
the last stage it reached.

**Replicas.** N replicas of one network (the 1e3-cylinder one, or ``--replica-scene``, e.g. the ring
scene) with seeds 1..N, stepped twice: as N separate Simulation objects in one process, one after
another in lockstep (the baseline), and as one ``Batch`` (warpmedyan/batch.py: the chemistry replica by
replica, one minimization for all). Reported: wall per window per replica, its split, minimizer
iterations per window, and live memory per replica (``--replicas 1 4 16``).

Each measurement runs in its own Python process: the tracker starts clean, and a crash loses only
that measurement (it is recorded). The measurements run one after another.

    python benchmarks/scaling.py [--device cpu] [--sizes 1000 3000 10000 30000 100000] [--windows 5]
        [--warmup 2] [--iterations 30] [--replicas 1 4 16] [--quick] [--json out.json] [--label TEXT]
    python benchmarks/scaling.py --table-from results.json   # rewrite the table only

``--quick``: sizes 1e3 to 3e4, 3 timed windows, 20 iterations, replicas 1 and 4 (under a minute
on one CPU core). The defaults take a few minutes on one CPU core or a GPU. Needs only numpy and
warp.
"""

from __future__ import annotations

import argparse
import io
import json
import math
import os
import platform
import re
import signal
import subprocess
import sys
import tempfile
import time
from collections import deque
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(ROOT), str(ROOT / "benchmarks")]

CYLINDERS_PER_UM3 = 602.2  # 40 µM of monomers in 40-monomer cylinders (benchmarks/mechanics.py)
CYLINDERS_PER_FILAMENT = 4
TARGET_MB_PER_RING_REPLICA = 100.0


def network_scene(cylinders: int, actin: float, alpha_actinin: float, myosin: float) -> dict:
    edge = (cylinders / CYLINDERS_PER_UM3) ** (1 / 3) * 1000.0
    chem = {"actin": {"concentration": actin}}
    if alpha_actinin > 0:
        chem["alpha_actinin"] = {"concentration": alpha_actinin}
    if myosin > 0:
        chem["myosin"] = {"concentration": myosin}
    return {
        "boundary": {"shape": "box", "size": [edge] * 3, "shift": 50.0},
        "random_filaments": {"count": cylinders // CYLINDERS_PER_FILAMENT, "monomers": 40 * CYLINDERS_PER_FILAMENT},
        "chemistry": chem,
    }


# ------------------------------------------------------------------------------------------------------
# memory
UNITS = {"B": 1, "KB": 1024, "MB": 1024**2, "GB": 1024**3, "TB": 1024**4}


def tracker_numbers(tracker, device: str) -> dict:
    """Live and peak bytes on ``device`` from the allocation tracker's report (KB = 1024 B)."""
    buf = io.StringIO()
    tracker.report(file=buf, max_items=0)
    text = buf.getvalue()
    out = {"live_bytes": None, "peak_bytes": None, "live_allocations": None}
    section = None
    for line in text.splitlines():
        if line.strip().startswith("Peak usage"):
            section = "peak"
            continue
        if line.strip().startswith("Live allocations:"):
            section = "live"
            continue
        if line.strip().startswith(("Total allocations", "Live ")):
            section = None
            continue
        parts = line.split()
        if section and parts and parts[0] == device:
            if section == "peak":
                m = re.match(r"\s*\S+\s+([\d.]+)\s*(B|KB|MB|GB|TB)", line)
                if m:
                    out["peak_bytes"] = float(m.group(1)) * UNITS[m.group(2)]
            else:
                m = re.match(r"\s*\S+\s+(\d+)\s*\(([\d.]+)\s*(B|KB|MB|GB|TB)\)", line)
                if m:
                    out["live_allocations"] = int(m.group(1))
                    out["live_bytes"] = float(m.group(2)) * UNITS[m.group(3)]
    if out["live_bytes"] is None:  # the report's layout changed: all devices together, from the native counters
        try:
            from warp._src.context import runtime

            out["live_bytes"] = float(runtime.core.wp_alloc_tracker_get_current_bytes())
            out["peak_bytes"] = float(runtime.core.wp_alloc_tracker_get_peak_bytes())
            out["all_devices"] = True
        except Exception:  # noqa: BLE001
            out["report_head"] = text[:1500]
    return out


def reachable_arrays(root, device: str) -> dict[str, int]:
    """Bytes of the distinct Warp buffers (on ``device``) reachable from ``root``'s attributes, by
    component (first one or two attribute names). Views count as their base buffer, once."""
    import warp as wp

    owners: dict[int, tuple[int, str]] = {}
    seen: set[int] = set()

    def ours(obj) -> bool:
        return any(c.__module__.startswith("warpmedyan") for c in type(obj).__mro__)

    # the state's entity arrays first (the engines' structs point at the same buffers), then the rest,
    # each breadth first
    tops = sorted(vars(root).items(), key=lambda kv: kv[0] != "state")
    for name, top in tops:
        queue = deque([(top, name)])
        while queue:
            obj, path = queue.popleft()
            if id(obj) in seen:
                continue
            seen.add(id(obj))
            if isinstance(obj, wp.array):
                base = obj
                while isinstance(getattr(base, "_ref", None), wp.array):
                    base = base._ref
                if str(base.device) == device and base.ptr:
                    owners.setdefault(base.ptr, (int(base.capacity), path))
                continue
            if isinstance(obj, dict):
                queue.extend((v, f"{path}.{k}") for k, v in obj.items())
            elif isinstance(obj, (list, tuple)):
                queue.extend((v, path) for v in obj)
            elif ours(obj) and hasattr(obj, "__dict__"):
                queue.extend((v, f"{path}.{k}") for k, v in vars(obj).items())
    by_part: dict[str, int] = {}
    for size, path in owners.values():
        parts = path.split(".")
        part = ".".join(parts[:2]) if parts[0] in ("state", "engine") else parts[0]
        by_part[part] = by_part.get(part, 0) + size
    return dict(sorted(by_part.items(), key=lambda kv: -kv[1]))


def device_memory(device: str) -> dict:
    import warp as wp

    if not device.startswith("cuda"):
        return {}
    d = wp.get_device(device)
    out = {"device_used_bytes": d.total_memory - d.free_memory}
    if wp.is_mempool_enabled(d):  # the pool's counters exist only where it is in use
        out["mempool_used_bytes"] = wp.get_mempool_used_mem_current(device)
        out["mempool_high_bytes"] = wp.get_mempool_used_mem_high(device)
    return out


# ------------------------------------------------------------------------------------------------------
# measurements (each in its own process)
def emit(task: dict, out: dict, stage: str) -> None:
    """Write what is known so far, so that a crashed measurement still reports it."""
    out["stage"] = stage
    Path(task["progress"]).write_text(json.dumps(out))


def timed_windows(sims: list, windows: int, batch=None) -> dict:
    """Step every simulation ``windows`` times in lockstep (or the ``batch`` that holds them); wall,
    the split of its ``timings`` and minimizer iterations, per window and simulation."""
    import warp as wp

    timings = [batch.timings] if batch is not None else [s.timings for s in sims]
    step = batch.step if batch is not None else lambda: [s.step() for s in sims]
    before = [dict(t) for t in timings]
    iterations = 0
    wp.synchronize_device(sims[0].device)
    start = time.perf_counter()
    for _ in range(windows):
        iterations += sum(r.iterations for r in step() if r is not None)
    wp.synchronize_device(sims[0].device)
    wall = time.perf_counter() - start
    n = windows * len(sims)
    split = {f"{k}_per_window_s": sum(t[k] - b[k] for t, b in zip(timings, before)) / n for k in timings[0]}
    return {"wall_per_window_s": wall / n, **split, "iterations_per_window": iterations / n,
            "window_s": sims[0].chemistry.window}


def iteration_cost(sim, iterations: int) -> dict:
    """Wall time per minimizer iteration from a perturbed start, run for a fixed number of iterations."""
    import dataclasses
    import warnings

    import numpy as np
    import warp as wp

    x = sim.bead_positions()
    sim.set_bead_positions(x + np.random.default_rng(0).normal(scale=0.5, size=x.shape))
    settings = dataclasses.replace(sim.scene.minimizer, force_tolerance=1e-9, max_iterations=iterations)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        sim.forcefield.minimize(settings)  # untimed: first call at this size allocates
        sim.set_bead_positions(x + np.random.default_rng(1).normal(scale=0.5, size=x.shape))
        wp.synchronize_device(sim.device)
        start = time.perf_counter()
        result = sim.forcefield.minimize(settings)
        wp.synchronize_device(sim.device)
        wall = time.perf_counter() - start
    return {"iteration_s": wall / max(1, result.iterations), "iterations_run": result.iterations,
            "method": getattr(settings, "method", "cg")}


def measure_size(task: dict) -> dict:
    import warp as wp

    from warpmedyan import Scene, Simulation

    device = task["device"]
    out = {"cylinders_target": task["cylinders"]}
    with wp.ScopedMemoryTracker("scaling", print=False) as tracker:
        base = device_memory(device)
        start = time.perf_counter()
        sim = Simulation(Scene.from_dict(network_scene(task["cylinders"], task["actin"], task["alpha_actinin"],
                                                       task["myosin"])), device=device, seed=1,
                         nrm_host=task.get("nrm_host"))
        wp.synchronize_device(device)
        out["build_s"] = time.perf_counter() - start
        out["device_name"] = wp.get_device(device).name
        emit(task, out, "built")
        start = time.perf_counter()
        first = sim.minimize()
        out["first_minimization"] = {"s": time.perf_counter() - start, "iterations": first.iterations}
        for _ in range(task["warmup"]):
            sim.step()
        out.update(timed_windows([sim], task["windows"]))
        out.update(cylinders=sim.state.cylinders.count, beads=sim.state.beads.count,
                   filaments=sim.state.filaments.count, linkers=sim.state.linkers.count,
                   motors=sim.state.motors.count, edge_nm=sim.scene.boundary.extent[0],
                   compartments=int(sim.grid.count))
        out["memory"] = {**tracker_numbers(tracker, device), "reachable": reachable_arrays(sim, device)}
        mem = device_memory(device)
        for k, v in mem.items():
            out["memory"][k] = v - base.get(k, 0) if k == "device_used_bytes" else v
        emit(task, out, "timed windows done")
        out.update(iteration_cost(sim, task["iterations"]))
    return out


def measure_ring(task: dict) -> dict:
    import warp as wp

    from chemistry import ring_scene
    from warpmedyan import Simulation

    device = task["device"]
    out = {}

    def record(stage: str) -> None:
        out.update(cylinders=sim.state.cylinders.count, beads=sim.state.beads.count,
                   filaments=sim.state.filaments.count, linkers=sim.state.linkers.count,
                   motors=sim.state.motors.count, channels=sim.network.channels)
        out["memory"] = {**tracker_numbers(tracker, device), "reachable": reachable_arrays(sim, device)}
        for k, v in device_memory(device).items():
            out["memory"][k] = v - base.get(k, 0) if k == "device_used_bytes" else v
        emit(task, out, stage)

    with wp.ScopedMemoryTracker("ring", print=False) as tracker:
        base = device_memory(device)
        sim = Simulation(ring_scene("nrm", task.get("diffusion_step", 0.0)), device=device, seed=1,
                         nrm_host=task.get("nrm_host"))
        out["device_name"] = wp.get_device(device).name
        record("after the build")
        start = time.perf_counter()
        for k in range(task["chemistry_windows"]):
            sim.advance_chemistry(0.01)
            if (k + 1) % 5 == 0:
                out["chemistry_windows_done"] = k + 1
                record(f"after {k + 1} chemistry windows")
        out["chemistry_s"] = time.perf_counter() - start
        start = time.perf_counter()
        sim.step()
        wp.synchronize_device(device)
        out["window_s"] = time.perf_counter() - start
        record("after one full window")
    return out


def measure_replicas(task: dict) -> dict:
    """N replicas of one network, the same seeds twice: as N separate Simulations stepped in lockstep
    (the baseline) and as one Batch (mechanics of all N in one set of launches)."""
    import warp as wp

    from warpmedyan import Scene, Simulation
    from warpmedyan.batch import Batch

    device = task["device"]
    out = {"n": task["n"]}
    if task.get("scene") == "ring":
        from chemistry import ring_scene

        scene = ring_scene("nrm", task.get("diffusion_step", 0.0))
    elif task.get("scene"):
        scene = Scene.from_toml(task["scene"])
    else:
        scene = Scene.from_dict(network_scene(task["cylinders"], task["actin"], task["alpha_actinin"], task["myosin"]))
    out["device_name"] = wp.get_device(device).name
    if not task.get("batch_only"):
        with wp.ScopedMemoryTracker("replicas", print=False) as tracker:
            sims = [Simulation(scene, device=device, seed=1 + r, nrm_host=task.get("nrm_host"))
                    for r in range(task["n"])]
            for s in sims:
                s.minimize()
            for _ in range(task["warmup"]):
                for s in sims:
                    s.step()
            out["separate"] = timed_windows(sims, task["windows"])
            out["memory"] = tracker_numbers(tracker, device)
        del sims
        emit(task, out, "separate runs timed")
    batch = Batch(sims=[Simulation(scene, device=device, seed=1 + r, nrm_host=task.get("nrm_host"))
                        for r in range(task["n"])], together=True)  # one minimization of all, on the CPU too
    out["cylinders"] = sum(s.state.cylinders.count for s in batch.sims) / task["n"]
    out["nrm_host"] = batch.sims[0].engine.host
    for s in batch.sims:
        s.minimize()
    for _ in range(task["warmup"]):
        batch.step()
    emit(task, out, "batch warmed up")
    out["batch"] = timed_windows(batch.sims, task["windows"], batch)
    out["window_s"] = out["batch"]["window_s"]
    return out


WORKERS = {"size": measure_size, "ring": measure_ring, "replicas": measure_replicas}


def worker_main(task_path: str, result_path: str) -> None:
    import faulthandler

    from warpmedyan.device import resolve_device

    faulthandler.enable()  # a segfault then names the Python line that launched the kernel

    task = json.loads(Path(task_path).read_text())
    task["device"] = resolve_device(task["device"])
    Path(result_path).write_text(json.dumps(WORKERS[task["kind"]](task)))


def spawn(task: dict, workdir: Path, timeout: float) -> dict:
    """One measurement in a fresh process; a crash, an exception or a timeout is recorded, with what
    the measurement had reported up to then (its last stage)."""
    tag = f"{task['kind']}_{task.get('cylinders', '')}_{task.get('n', '')}"
    task_path, result_path = workdir / f"{tag}.task.json", workdir / f"{tag}.result.json"
    progress = workdir / f"{tag}.progress.json"
    task = {**task, "progress": str(progress)}
    task_path.write_text(json.dumps(task))
    cmd = [sys.executable, str(Path(__file__).resolve()), "--worker", str(task_path), str(result_path)]
    start = time.perf_counter()

    def partial() -> dict:
        return json.loads(progress.read_text()) if progress.exists() else {}

    try:  # subprocess.run kills (SIGKILL) on timeout
        proc = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout)
    except subprocess.TimeoutExpired:
        return {**partial(), "error": f"timed out after {timeout:g} s"}
    if proc.returncode != 0 or not result_path.exists():
        why = (f"process killed by {signal.Signals(-proc.returncode).name}" if proc.returncode < 0
               else f"process exited with status {proc.returncode}")
        lines = [line for line in proc.stderr.strip().splitlines() if line.strip() and "CUDA driver" not in line]
        where = next((line.strip() for line in lines if "warpmedyan/" in line), "")  # innermost frame
        tail = lines[-1].strip() if lines and proc.returncode > 0 else where
        return {**partial(), "error": f"{why}" + (f" ({tail[:300]})" if tail else "")}
    res = json.loads(result_path.read_text())
    res["process_s"] = time.perf_counter() - start
    return res


# ------------------------------------------------------------------------------------------------------
# fits and output
def loglog(xs: list[float], ys: list[float]) -> dict | None:
    """Slope of log y against log x with its standard error (least squares)."""
    pts = [(math.log(x), math.log(y)) for x, y in zip(xs, ys) if x and y and x > 0 and y > 0]
    n = len(pts)
    if n < 2:
        return None
    mx, my = sum(p[0] for p in pts) / n, sum(p[1] for p in pts) / n
    sxx = sum((p[0] - mx) ** 2 for p in pts)
    slope = sum((p[0] - mx) * (p[1] - my) for p in pts) / sxx
    resid = [p[1] - my - slope * (p[0] - mx) for p in pts]
    se = math.sqrt(sum(r * r for r in resid) / (n - 2) / sxx) if n > 2 else math.nan
    return {"slope": slope, "se": se, "points": n}


def linear(xs: list[float], ys: list[float]) -> dict | None:
    """y = a + b x by least squares."""
    pts = [(x, y) for x, y in zip(xs, ys) if x is not None and y is not None]
    n = len(pts)
    if n < 2:
        return None
    mx, my = sum(p[0] for p in pts) / n, sum(p[1] for p in pts) / n
    b = sum((p[0] - mx) * (p[1] - my) for p in pts) / sum((p[0] - mx) ** 2 for p in pts)
    return {"intercept": my - b * mx, "slope": b}


def fits(results: dict) -> dict:
    ok = [r for r in results["sizes"] if "error" not in r]
    cyl = [r["cylinders"] for r in ok]
    out = {}
    for key in ("wall_per_window_s", "chemistry_per_window_s", "minimization_per_window_s", "iteration_s"):
        out[key] = loglog(cyl, [r.get(key) for r in ok])
    out["live_bytes"] = loglog(cyl, [r["memory"].get("live_bytes") for r in ok])
    out["live_bytes_linear"] = linear(cyl, [r["memory"].get("live_bytes") for r in ok])
    return out


def fmt(x, digits: int = 3) -> str:
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return "–"
    return f"{x:.{digits}g}"


def mb(x) -> str:
    return "–" if x is None else f"{x / 1024**2:.3g}"


def exponent(f: dict | None) -> str:
    if not f:
        return "–"
    return f"{f['slope']:.2f}" + (f" ± {f['se']:.2f}" if math.isfinite(f["se"]) else "")


def table(results: dict) -> list[str]:
    meta = results["meta"]
    label = meta.get("label") or f"{meta['device_name']} ({meta['device']})"
    f = results["fits"]
    la = meta.get("load_average")
    load = (f"; load average {la[0]:.1f} at the start and {la[1]:.1f} at the end on {meta['cpu_count']} cores"
            if la and meta["device"] == "cpu" else "")
    lines = [
        f"### Scaling and memory on {label}",
        f"Measured {meta['date']} with `benchmarks/scaling.py` on {meta['device_name']} ({meta['device']}), one "
        f"process per measurement, warm (kernels compiled and cached; per size one untimed minimization and "
        f"{meta['warmup']} untimed windows first). Networks: random filaments of 4 full cylinders at 602 cylinders "
        f"per µm³ in a cube, {meta['actin']:g} µM G-actin, {meta['alpha_actinin']:g} µM α-actinin"
        + (f", {meta['myosin']:g} µM NMII" if meta["myosin"] else ", no NMII")
        + f"; {meta['windows']} timed windows of 10 ms (`sim.step()`: chemistry, minimization with the "
        f"{meta['method']} minimizer, rate updates){load}. *Iteration*: one minimizer iteration, timed over "
        f"{meta['iterations']} iterations from a start perturbed by 0.5 nm. *Live* / *peak*: Warp's allocation "
        "tracker on this device (every Warp allocation, hash grids included; the peak includes the minimizer's "
        "temporaries).", "",
        "| cylinders | box edge (µm) | compartments | linkers bound | wall per window (ms) | chemistry / minimization "
        "(ms) | iterations per window | wall s per simulated s | one iteration (ms) | live (MB) | bytes per "
        "cylinder | peak (MB) |",
        "|---:|---:|---:|---:|---:|---|---:|---:|---:|---:|---:|---:|",
    ]
    for r in results["sizes"]:
        if "error" in r:
            lines.append(f"| {r['cylinders_target']} | – | – | – | failed: {r['error']} | | | | | | | |")
            continue
        m = r["memory"]
        lines.append(
            f"| {r['cylinders']} | {r['edge_nm'] / 1000:.3g} | {r['compartments']} | {r['linkers']} | "
            f"{1e3 * r['wall_per_window_s']:.3g} | {1e3 * r['chemistry_per_window_s']:.3g} / "
            f"{1e3 * r['minimization_per_window_s']:.3g} | {fmt(r['iterations_per_window'])} | "
            f"{r['wall_per_window_s'] / r['window_s']:.3g} | {1e3 * r['iteration_s']:.3g} | "
            f"{mb(m.get('live_bytes'))} | "
            f"{fmt(m['live_bytes'] / r['cylinders'] if m.get('live_bytes') else None)} | {mb(m.get('peak_bytes'))} |")
    lin = f.get("live_bytes_linear")
    lines += [
        "",
        f"Growth exponents (slope of log cost against log cylinders, ± standard error): wall per window "
        f"{exponent(f.get('wall_per_window_s'))}; chemistry per window {exponent(f.get('chemistry_per_window_s'))}; "
        f"minimization per window {exponent(f.get('minimization_per_window_s'))}; one minimizer iteration "
        f"{exponent(f.get('iteration_s'))}; live memory {exponent(f.get('live_bytes'))}"
        + (f" (linear fit: {lin['intercept'] / 1024**2:.3g} MB + {lin['slope']:.3g} bytes per cylinder)" if lin else "")
        + ".",
    ]
    ring = results.get("ring")
    if ring:
        m = ring.get("memory")
        if m:
            live = m.get("live_bytes")
            met = ("**met**" if live is not None and live <= TARGET_MB_PER_RING_REPLICA * 1024**2 else "**not met**")
            if "error" in ring:
                met += " at that stage (the steady state itself was not reached)"
            parts = ", ".join(f"{k} {v / 1024**2:.3g}" for k, v in list(m["reachable"].items())[:8])
            extra = (f"; device memory in use grew by {m['device_used_bytes'] / 1024**2:.3g} MB and the memory pool "
                     f"holds {mb(m.get('mempool_used_bytes'))} MB (CUDA context excluded)"
                     if "device_used_bytes" in m else "")
            lines += [
                "",
                f"Ring scene, one replica (benchmarks/chemistry.py's steady-state composition: {ring['filaments']} "
                f"filaments, {ring['cylinders']} cylinders, {ring['channels']} channels; measured "
                + (f"{ring.get('stage', '')}, before the crash below, with {ring['linkers']} linkers and "
                   f"{ring['motors']} motors bound" if "error" in ring else
                   f"after {meta['ring_chemistry_windows']} chemistry windows and one full window, with "
                   f"{ring['linkers']} linkers and {ring['motors']} motors bound")
                + f"): live {mb(live)} MB, peak {mb(m.get('peak_bytes'))} MB; target ≤ "
                f"{TARGET_MB_PER_RING_REPLICA:g} MB per replica: {met}. Reachable buffers by component (MB): {parts}; "
                f"the rest of the live bytes, {mb(live - sum(m['reachable'].values()) if live else None)} MB, "
                "are native "
                f"buffers (hash grids){extra}.",
            ]
        if "error" in ring:
            last = f" (last stage reached: {ring['stage']})" if ring.get("stage") else ""
            lines += ["", f"Ring scene: the measurement failed{last}: {ring['error']}."]
    lines += replica_lines(results)
    return lines


def replica_scene_name(meta: dict) -> str:
    """The replicas' scene: a scene file's stem, "ring", or the generated network's size."""
    scene = meta.get("replica_scene")
    name = Path(scene).stem if scene else f"network of {meta['replica_cylinders']} cylinders"
    step = meta.get("diffusion_step", 0.0)
    return f"{name} (diffusion split at {step:g} s)" if scene == "ring" and step else name


def nrm_loop_sentence(reps: list[dict]) -> str:
    """Where the replicas' NRM event loops ran (warpmedyan/host_launch.py)."""
    where = {r["nrm_host"] for r in reps if "nrm_host" in r}
    if not where:
        return ""
    return "The NRM event loop ran " + " and ".join(
        "on the host CPU" if host else "on the device" for host in sorted(where)) + "."


def replica_lines(results: dict) -> list[str]:
    """The replica-scaling table: N separate runs against one batch."""
    meta = results["meta"]
    lines: list[str] = []
    reps = results.get("replicas") or []
    if reps:
        lines += [
            "",
            f"Replicas of {replica_scene_name(meta)}, "
            "the same seeds twice: N separate "
            "`Simulation` objects stepped in lockstep, and one `Batch` (docs/batch.md: every replica's chemistry "
            "launched before any is read back, on its own CUDA stream on a GPU; the mechanics of all N in one set "
            "of launches). Times are per window and replica. " + nrm_loop_sentence(reps), "",
            "| N | separate (ms) | batch (ms) | separate / batch | batch: chemistry, gather, minimization, rates (ms) "
            "| minimizer iterations per window and replica | batch: wall s per simulated s and replica "
            "| live per replica, separate (MB) |",
            "|---:|---:|---:|---:|---|---:|---:|---:|",
        ]
        for r in reps:
            if "error" in r or "batch" not in r:
                lines.append(f"| {r.get('n', '?')} | failed: {r.get('error', r.get('stage'))} | | | | | | |")
                continue
            n, sep, bat = r["n"], r.get("separate"), r["batch"]
            live = r.get("memory", {}).get("live_bytes")
            split = ", ".join(f"{1e3 * bat[f'{k}_per_window_s']:.3g}" for k in ("chemistry", "gather", "minimization",
                                                                                 "rates"))
            sep_ms = f"{1e3 * sep['wall_per_window_s']:.3g}" if sep else "not run"
            ratio = f"{sep['wall_per_window_s'] / bat['wall_per_window_s']:.2f}" if sep else "–"
            lines.append(f"| {n} | {sep_ms} | {1e3 * bat['wall_per_window_s']:.3g} | {ratio} | {split} | "
                         f"{fmt(bat['iterations_per_window'])} | {fmt(bat['wall_per_window_s'] / r['window_s'])} | "
                         f"{mb(live / n if live else None)} |")
        done = [r for r in reps if "batch" in r and "error" not in r]
        total = [r["n"] * r["batch"]["wall_per_window_s"] for r in done]
        lines += ["", "Growth exponent of the batch's wall time per window (all replicas) against N, ± standard "
                  f"error: {exponent(loglog([r['n'] for r in done], total))} (1: no gain from batching)."]
    else:
        lines += ["", "Replica scaling: not measured."]
    return lines


def write_table(results: dict, out: Path) -> None:
    from chemistry import write_block

    meta = results["meta"]
    if results["sizes"]:
        write_block(out, f"scaling:{meta['device']}", table(results))
        return
    # a replicas-only run: its own block per scene and device
    scene = replica_scene_name(meta)
    label = meta.get("label") or f"{meta['device_name']} ({meta['device']})"
    heading = [f"### Batched replicas on {label}: {scene}",
               f"Measured {meta['date']} with `benchmarks/scaling.py`, per measurement {meta['windows']} timed "
               f"windows after a minimization and {meta['warmup']} untimed windows, warm (kernels compiled and "
               "cached)."]
    write_block(out, f"replicas-{scene.replace(' ', '-')}:{meta['device']}", heading + replica_lines(results))


# ------------------------------------------------------------------------------------------------------
def main() -> None:
    from warpmedyan.device import NRM_LOOPS

    if len(sys.argv) == 4 and sys.argv[1] == "--worker":
        worker_main(sys.argv[2], sys.argv[3])
        return
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--sizes", nargs="*", type=int, default=[1000, 3000, 10000, 30000, 100000],
                        help="cylinders per size measurement (none: only the replicas, in a block of their own)")
    parser.add_argument("--windows", type=int, default=5, help="timed windows per size")
    parser.add_argument("--warmup", type=int, default=2, help="untimed windows per size first")
    parser.add_argument("--iterations", type=int, default=30, help="minimizer iterations timed per size")
    parser.add_argument("--actin", type=float, default=0.2, help="G-actin, µM")
    parser.add_argument("--alpha-actinin", type=float, default=0.2, help="µM")
    parser.add_argument("--myosin", type=float, default=0.0, help="NMII, µM (default none)")
    parser.add_argument("--replicas", nargs="*", type=int, default=[1, 4, 16],
                        help="N independent simulations stepped in lockstep (empty: skip)")
    parser.add_argument("--replica-cylinders", type=int, default=1000)
    parser.add_argument("--replica-scene",
                        help="a scene file for the replicas instead of the generated network ('ring': "
                             "benchmarks/chemistry.py's steady-state ring scene)")
    parser.add_argument("--batch-only", action="store_true", help="time only the batch, not N separate runs")
    parser.add_argument("--nrm-loop", choices=tuple(NRM_LOOPS), default="auto",
                        help="where the NRM event loop runs (auto: the host CPU when the device is a GPU)")
    parser.add_argument("--ring-chemistry-windows", type=int, default=30)
    parser.add_argument("--diffusion-step", type=float, default=0.0,
                        help="the ring scene's [chemistry] diffusion_step, s (default 0: exact)")
    parser.add_argument("--no-ring", action="store_true")
    parser.add_argument("--timeout", type=float, default=300.0, help="s per measurement before it is given up")
    parser.add_argument("--quick", action="store_true", help="sizes 1e3–3e4, 3 windows, replicas 1 and 4")
    parser.add_argument("--label", help="heading of the table (default: the device)")
    parser.add_argument("--json", help="write the results here")
    parser.add_argument("--out", default=str(ROOT / "docs" / "performance.md"))
    parser.add_argument("--no-table", action="store_true")
    parser.add_argument("--table-from", help="only rewrite the table from a results JSON")
    args = parser.parse_args()

    if args.table_from:
        write_table(json.loads(Path(args.table_from).read_text()), Path(args.out))
        return
    if args.quick:
        args.sizes, args.windows, args.iterations, args.replicas = [1000, 3000, 10000, 30000], 3, 20, [1, 4]
    device = "cuda:0" if args.device == "cuda" else args.device
    common = {"device": device, "nrm_host": NRM_LOOPS[args.nrm_loop],
              "actin": args.actin, "alpha_actinin": args.alpha_actinin, "myosin": args.myosin,
              "warmup": args.warmup, "windows": args.windows, "diffusion_step": args.diffusion_step}
    results = {"sizes": [], "replicas": []}
    start_all = time.perf_counter()
    load0 = os.getloadavg()[0]
    with tempfile.TemporaryDirectory(prefix="scaling_") as tmp:
        workdir = Path(tmp)
        # compile (or load) every kernel once, untimed
        r = spawn({**common, "kind": "size", "cylinders": 200, "windows": 1, "warmup": 1, "iterations": 2},
                  workdir, args.timeout)
        print("warm-up:", r.get("error") or "ok", flush=True)
        for n in args.sizes:
            r = spawn({**common, "kind": "size", "cylinders": n, "iterations": args.iterations}, workdir, args.timeout)
            print(n, {k: v for k, v in r.items() if k != "memory"}, r.get("memory", {}).get("live_bytes"), flush=True)
            results["sizes"].append({"cylinders_target": n, **r})
        if not args.no_ring:
            results["ring"] = spawn({**common, "kind": "ring", "chemistry_windows": args.ring_chemistry_windows},
                                    workdir, args.timeout)
            print("ring", results["ring"], flush=True)
        for n in args.replicas:
            r = spawn({**common, "kind": "replicas", "n": n, "cylinders": args.replica_cylinders, "warmup": 1,
                       "batch_only": args.batch_only,
                       "scene": args.replica_scene if args.replica_scene in (None, "ring")
                       else str(Path(args.replica_scene).resolve())},
                      workdir, args.timeout)
            print("replicas", n, r, flush=True)
            results["replicas"].append({"n": n, **r})
    names = [r.get("device_name") for r in results["sizes"] + results["replicas"] if r.get("device_name")]
    device_name = names[0] if names else device
    if device_name.lower() == "cpu":
        device_name = f"CPU {platform.machine()} ({os.cpu_count()} cores), one thread"
    methods = {r.get("method") for r in results["sizes"] if r.get("method")}
    results["meta"] = {"device": device, "device_name": device_name, "label": args.label,
                       "date": time.strftime("%Y-%m-%d"), "windows": args.windows, "warmup": args.warmup,
                       "iterations": args.iterations, "actin": args.actin, "alpha_actinin": args.alpha_actinin,
                       "myosin": args.myosin, "replica_cylinders": args.replica_cylinders,
                       "replica_scene": args.replica_scene, "nrm_loop": args.nrm_loop,
                       "ring_chemistry_windows": args.ring_chemistry_windows, "diffusion_step": args.diffusion_step,
                       "method": ", ".join(sorted(methods)) or "default", "elapsed_s": time.perf_counter() - start_all,
                       "load_average": [load0, os.getloadavg()[0]], "cpu_count": os.cpu_count()}
    results["fits"] = fits(results)
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=1))
        print("wrote", args.json)
    if not args.no_table:
        write_table(results, Path(args.out))
    print("\n".join(table(results)))
    print(f"total {results['meta']['elapsed_s']:.0f} s")


if __name__ == "__main__":
    main()
