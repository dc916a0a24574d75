"""Reproduce Ni et al. (eLife 2022): the ring scene at treadmilling factors 1, 2 and 3, actin-only and
with NMII + α-actinin (added at 301 s), several replicas each, in resumable pieces.

    python examples/paper/reproduce.py run --out paper_runs --wall 540 [--device cpu] [--parallel 8] [--mps]
    python examples/paper/reproduce.py report --out paper_runs --doc docs/reproduction.md

``run`` starts (or resumes from its checkpoint) every trajectory that has not reached ``--time``, up
to ``--parallel`` at once, each as a ``warpmedyan run`` process, and after ``--wall`` seconds stops
them with SIGTERM: each finishes its chemistry window, writes a snapshot and a checkpoint, and the
next ``run`` continues it. Wall time per trajectory accumulates in ``OUT/progress.json``. ``report``
analyses every trajectory (``warpmedyan.analysis``), averages each condition over its replicas
(mean ± standard error) and writes the table beside the paper's numbers, with figures.

Scenes are written to ``OUT/scenes`` from ``examples/ring_disk.toml``: the treadmilling factor is set,
snapshots are taken every ``--snapshot`` s, and the actin-only scenes drop the α-actinin and NMII and
their events. Replica r of condition (mode, f) runs with the seed that
``numpy.random.SeedSequence(--seed, spawn_key=(mode index, f, r))`` generates (31 bits).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))  # a source checkout works without installing
RING = ROOT / "examples" / "ring_disk.toml"
FACTORS = (1, 2, 3)
MODES = ("actin", "motors")

# The paper's numbers (Ni et al. 2022, its text and supplement): ⟨r_TM⟩ per factor, t½ at the slowest and fastest
# treadmilling, local F-actin of clusters (f = 1 with motors) and rings (f = 3 with motors).
PAPER_RATE = {("actin", 1): 0.57, ("actin", 2): 1.41, ("actin", 3): 2.21, ("motors", 1): 0.56, ("motors", 3): 2.05}
PAPER_HALF_TIME = {1: 168.0, 3: 48.0}
PAPER_LOCAL = {("motors", 1): ("clusters", 234.0), ("motors", 3): ("ring", 263.0)}


def scene_text(mode: str, factor: int, snapshot: float) -> str:
    """The ring scene's TOML for one condition."""
    text = RING.read_text()
    text, n = re.subn(r"(?m)^treadmilling_factor = [0-9.]+", f"treadmilling_factor = {float(factor)}", text)
    assert n == 1
    text, n = re.subn(r"(?m)^snapshot_interval = [0-9.]+", f"snapshot_interval = {float(snapshot)}", text)
    assert n == 1
    if mode == "actin":
        text, n = re.subn(r"(?ms)^\[chemistry\.alpha_actinin\].*?(?=^\[run\])", "", text)
        assert n == 1
    return text


def runs(out: Path, replicas: int, seed: int, snapshot: float, modes=MODES, factors=FACTORS) -> list[dict]:
    """Every (mode, factor, replica) with its scene file, trajectory and seed; writes the scenes."""
    (out / "scenes").mkdir(parents=True, exist_ok=True)
    (out / "runs").mkdir(exist_ok=True)
    table = []
    for mode in modes:
        for factor in factors:
            scene = out / "scenes" / f"{mode}_tf{factor}.toml"
            scene.write_text(scene_text(mode, factor, snapshot))
            for r in range(replicas):
                key = (MODES.index(mode), factor, r)
                table.append({"mode": mode, "factor": factor, "replica": r, "scene": scene,
                              "seed": int(np.random.SeedSequence(seed, spawn_key=key).generate_state(1)[0] >> 1),
                              "traj": out / "runs" / f"{mode}_tf{factor}_r{r}.vtkhdf"})
    return table


def _state(traj: Path) -> tuple[float, bool, bool]:
    """(last snapshot time, finished, resumable) of a trajectory; (0, False, False) if it does not
    exist or cannot be read (it is then started again)."""
    import h5py

    try:
        with h5py.File(traj, "r", locking=False) as f:
            steps = int(f["VTKHDF/Steps"].attrs["NSteps"])
            last = float(f["warpmedyan/snapshots/time"][steps - 1]) if steps else 0.0
            meta = f["warpmedyan"]
            return last, bool(meta.attrs["finished"]), "checkpoint" in meta or "checkpoint_new" in meta
    except (OSError, KeyError):
        return 0.0, False, False


def run(args) -> int:
    """``run``: with ``--mps``, every process is a client of one MPS daemon started for the piece
    (warpmedyan/mps.py), so that the processes sharing a GPU run their kernels side by side."""
    env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    if not args.mps:
        return _run_piece(args, env)
    if not args.device.startswith("cuda"):
        print(f"reproduce.py run: --mps shares a GPU; give --device cuda (got {args.device})", file=sys.stderr)
        return 2
    from warpmedyan import mps
    from warpmedyan.simulation import Interrupted

    try:
        with mps.daemon() as variables:
            return _run_piece(args, dict(env, **variables))
    except mps.MpsError as err:
        print(f"reproduce.py run: {mps.start_refusal(err, 'processes')}", file=sys.stderr)
        return 2
    except Interrupted as err:  # SIGTERM: the running processes were stopped at their checkpoints
        print(f"reproduce.py run: stopped by signal {signal.Signals(err.signum).name}", file=sys.stderr)
        return 128 + err.signum


def _run_piece(args, env: dict[str, str]) -> int:
    """Start or resume every unfinished trajectory, ``--parallel`` at once, each a ``warpmedyan run`` process
    with the environment ``env``, and stop them with SIGTERM after ``--wall`` seconds."""
    out = Path(args.out)
    table = runs(out, args.replicas, args.seed, args.snapshot, args.modes.split(","),
                 [int(f) for f in args.factors.split(",")])
    progress_file = out / "progress.json"
    progress = json.loads(progress_file.read_text()) if progress_file.exists() else {}
    todo = [r for r in table if _state(r["traj"])[0] < args.time - 1e-9]
    deadline = time.monotonic() + args.wall
    running: list[tuple[dict, subprocess.Popen, float]] = []

    def start(r):
        cmd = [sys.executable, "-m", "warpmedyan.cli", "run"]
        if _state(r["traj"])[2]:
            cmd += ["--resume", str(r["traj"]), "--time", str(args.time), "--device", args.device]
        else:
            cmd += [str(r["scene"]), "--out", str(r["traj"]), "--seed", str(r["seed"]), "--time", str(args.time),
                    "--device", args.device, "--force"] + (["--chemistry", args.engine] if args.engine else [])
        with open(out / "runs" / (r["traj"].stem + ".log"), "a") as log:
            running.append((r, subprocess.Popen(cmd, stdout=log, stderr=log, env=env), time.monotonic()))

    def reap(proc_entry, stopped: bool):
        r, proc, began = proc_entry
        code = proc.wait()
        key = r["traj"].name
        entry = progress.setdefault(key, {"wall_s": 0.0, "pieces": 0})
        entry["wall_s"] += time.monotonic() - began
        entry["pieces"] += 1
        entry["simulated_s"], entry["finished"], _ = _state(r["traj"])
        entry["last_exit"] = code
        partial = progress_file.with_suffix(".json.part")
        partial.write_text(json.dumps(progress, indent=1))
        partial.replace(progress_file)
        print(f"{key}: t = {entry['simulated_s']:g} s after {entry['wall_s']:.0f} s wall (exit {code}"
              f"{', stopped for the wall budget' if stopped else ''})", flush=True)

    try:
        while (todo or running) and time.monotonic() < deadline:
            while todo and len(running) < args.parallel:
                start(todo.pop(0))
            time.sleep(1.0)
            for entry in [e for e in running if e[1].poll() is not None]:
                running.remove(entry)
                reap(entry, False)
    finally:  # the wall budget, or a signal to this process (Interrupted under --mps): stop at checkpoints
        for entry in running:
            entry[1].send_signal(signal.SIGTERM)
        for entry in running:
            reap(entry, True)
    left = [r["traj"].name for r in table if _state(r["traj"])[0] < args.time - 1e-9]
    print(f"{len(table) - len(left)} of {len(table)} trajectories reached t = {args.time:g} s")
    return 0


# --- report ---------------------------------------------------------------------------------------

def _mean_sem(values) -> tuple[float | None, float | None, int]:
    values = [v for v in values if v is not None and math.isfinite(v)]
    if not values:
        return None, None, 0
    sem = float(np.std(values, ddof=1) / math.sqrt(len(values))) if len(values) > 1 else None
    return float(np.mean(values)), sem, len(values)


def _late_mean(report: dict, key: str) -> float | None:
    """A time series averaged over the snapshots at or after the report's ``treadmilling_after_s``
    (nulls skipped), as warpmedyan.analysis.summarize does."""
    t = np.asarray(report["time_s"])
    values = [v for v, ti in zip(report[key], t) if ti >= report["treadmilling_after_s"] - 1e-9 and v is not None]
    return float(np.mean(values)) if values else None


def _fmt(mean, sem, digits=3) -> str:
    if mean is None:
        return "–"
    return f"{mean:.{digits}g}" + (f" ± {sem:.2g}" if sem is not None else "")


def report(args) -> int:
    from warpmedyan.analysis import analyze
    from warpmedyan.trajectory import Trajectory

    out = Path(args.out)
    progress = json.loads((out / "progress.json").read_text()) if (out / "progress.json").exists() else {}
    doc = Path(args.doc)
    figures = doc.parent / "reproduction"
    figures.mkdir(parents=True, exist_ok=True)
    rows, series = [], {}
    device = "?"
    for mode in MODES:
        for factor in FACTORS:
            trajs = sorted((out / "runs").glob(f"{mode}_tf{factor}_r*.vtkhdf"))
            if not trajs:
                continue
            reports, walls = [], []
            for path in trajs:
                with Trajectory(path) as traj:
                    if traj.steps < 2:
                        continue
                    device = str(traj.meta.attrs["device"])
                    walls.append(float(traj.meta.attrs.get("wall_s", progress.get(path.name, {}).get("wall_s", math.nan))))
                    t_end = float(traj.times[-1])
                    after = min(1000.0, 0.5 * t_end) if args.after is None else args.after
                    reports.append(analyze(traj, after=after))
            if not reports:
                continue
            key = (mode, factor)
            series[key] = reports
            rate = _mean_sem([r["treadmilling_rate_per_s"] for r in reports])
            half = _mean_sem([r["turnover_half_time_s"] for r in reports])
            local = _mean_sem([_late_mean(r, "cluster_concentration_uM") for r in reports])
            median = _mean_sem([_late_mean(r, "r_median_nm") for r in reports])
            length = _mean_sem([_late_mean(r, "mean_filament_length_nm") for r in reports])
            count = _mean_sem([_late_mean(r, "filament_count") for r in reports])
            g = _mean_sem([_late_mean(r, "g_actin_uM") for r in reports])
            reached = [r["time_s"][-1] for r in reports]
            rows.append({
                "condition": f"{'actin only' if mode == 'actin' else 'NMII + α-actinin'}, f = {factor}",
                "replicas": len(reports), "reached": f"{min(reached):g}–{max(reached):g}",
                "after": f"{reports[0]['treadmilling_after_s']:g}",
                "wall": f"{np.nansum(walls) / 3600:.2f}" if np.isfinite(walls).any() else "–",
                "rate": _fmt(*rate[:2]), "paper_rate": PAPER_RATE.get(key, "–"),
                "half": _fmt(*half[:2]) + ("" if half[2] == len(reports) else f" ({half[2]} of {len(reports)})"),
                "paper_half": PAPER_HALF_TIME.get(factor, "–"),
                "local": _fmt(*local[:2]) + ("" if local[2] == len(reports) else f" ({local[2]} of {len(reports)})"),
                "paper_local": "{} {}".format(*PAPER_LOCAL[key]) if key in PAPER_LOCAL else "–",
                "median": _fmt(*median[:2], digits=4), "length": _fmt(*length[:2]), "count": _fmt(*count[:2]),
                "g": _fmt(*g[:2]),
            })
            _figures(figures, key, trajs, reports)
    _write_doc(doc, rows, device, args, figures)
    print(f"wrote {doc}")
    return 0


def _figures(figures: Path, key, trajs, reports) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    mode, factor = key
    fig, axes = plt.subplots(1, 3, figsize=(13, 3.8), constrained_layout=True)
    for rep in reports:
        t = np.asarray(rep["time_s"])
        axes[0].plot(t, [np.nan if v is None else v for v in rep["r_median_nm"]])
        axes[1].plot(t, rep["mean_filament_length_nm"])
        axes[2].plot(t, rep["g_actin_uM"])
    for ax, label in zip(axes, ("R_median (nm)", "mean filament length (nm)", "free G-actin (µM)")):
        ax.set_xlabel("time (s)")
        ax.set_ylabel(label)
    fig.suptitle(f"{mode}, treadmilling factor {factor}: {len(reports)} replicas")
    fig.savefig(figures / f"{mode}_tf{factor}_series.png", dpi=90)
    plt.close(fig)
    try:
        from warpmedyan.render import render_frame
        from warpmedyan.trajectory import Trajectory
    except ImportError:
        return
    with Trajectory(trajs[0]) as traj:
        render_frame(traj, -1, figures / f"{mode}_tf{factor}_final.png")


def _write_doc(doc: Path, rows, device, args, figures: Path) -> None:
    rel = os.path.relpath(figures, doc.parent)
    lines = [
        "# The paper reproduced: treadmilling versus myosin contractility",
        "",
        "Written by `examples/paper/reproduce.py report` from the trajectories of `reproduce.py run`",
        f"(device: {device}). Each row averages its replicas (mean ± standard error of the mean);",
        "⟨r_TM⟩ is pooled over the snapshot intervals after the time in the column *after*, and t½",
        "marks the F-actin at that same time (docs/analysis.md). The other columns are averaged over the",
        "snapshots after that time: local concentration is the mean over 160 µM clusters of",
        "100 nm × 100 nm bins through the 400 nm height. Wall time is summed over the replicas, in hours.",
        "",
        "| condition | replicas | simulated s | after (s) | wall (h) | ⟨r_TM⟩ /s | paper | t½ (s) | paper | local F-actin (µM) | paper | R_median (nm) | filaments | mean length (nm) | G-actin (µM) |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        lines.append(f"| {r['condition']} | {r['replicas']} | {r['reached']} | {r['after']} | {r['wall']} | {r['rate']} | "
                     f"{r['paper_rate']} | {r['half']} | {r['paper_half']} | {r['local']} | {r['paper_local']} | "
                     f"{r['median']} | {r['count']} | {r['length']} | {r['g']} |")
    lines += ["", "## Figures", ""]
    for png in sorted(figures.glob("*.png")):
        lines.append(f"![{png.stem}]({rel}/{png.name})")
    if args.notes and Path(args.notes).exists():
        lines += ["", Path(args.notes).read_text().rstrip()]
    doc.write_text("\n".join(lines) + "\n")


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)
    r = sub.add_parser("run", help="start or continue the trajectories for a wall-time budget")
    r.add_argument("--out", required=True)
    r.add_argument("--wall", type=float, default=540.0, help="wall seconds for this piece (default 540)")
    r.add_argument("--time", type=float, default=2000.0, help="simulated end time in s (default 2000)")
    r.add_argument("--replicas", type=int, default=5)
    r.add_argument("--parallel", type=int, default=os.cpu_count() or 1, help="processes at once")
    r.add_argument("--device", default="cpu")
    r.add_argument("--engine", choices=("nrm", "tau"), default=None)
    r.add_argument("--seed", type=int, default=2022)
    r.add_argument("--snapshot", type=float, default=2.0, help="snapshot interval in s (default 2)")
    r.add_argument("--modes", default=",".join(MODES))
    r.add_argument("--factors", default=",".join(map(str, FACTORS)))
    r.add_argument("--mps", action="store_true",
                   help="on a GPU: the processes under an MPS daemon of their own, their kernels side by side "
                        "(15 ring processes took 2.4-2.6x less time per replica-window than 3 of 5 without it)")
    p = sub.add_parser("report", help="analyse the trajectories and write the reproduction document")
    p.add_argument("--out", required=True)
    p.add_argument("--doc", default=str(ROOT / "docs" / "reproduction.md"))
    p.add_argument("--after", type=float, default=None, help="s (default: min(1000, half of each run))")
    p.add_argument("--notes", default=None, help="a Markdown file appended to the document")
    args = parser.parse_args(argv)
    return {"run": run, "report": report}[args.command](args)


if __name__ == "__main__":
    sys.exit(main())
