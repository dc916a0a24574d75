"""PNG figures of a trajectory's measurements (matplotlib, no display): time series, the F-actin
concentration map with its clusters outlined (the paper's Fig. SI-2), ρ(r) over time and the
FRAP-like turnover curve."""

from __future__ import annotations

from pathlib import Path

import matplotlib
import numpy as np
from matplotlib.figure import Figure

from .analysis import clusters, concentration_map, disk_axis, radial_profile, snapshot
from .trajectory import Trajectory

__all__ = ["FIGURES", "write_figures"]

FIGURES = ("timeseries.png", "concentration.png", "radial.png", "turnover.png")


def _series(ax, t, values, label=None, **style):
    y = np.array([np.nan if v is None else v for v in values], dtype=float)
    ax.plot(t, y, label=label, **style)


def _time_series(report: dict, path: Path) -> None:
    t = np.asarray(report["time_s"])
    fig = Figure(figsize=(13, 7), layout="constrained")
    axes = fig.subplots(2, 3)
    panels = [("filament_count", "filaments"), ("mean_filament_length_nm", "mean filament length (nm)"),
              ("g_actin_uM", "free G-actin (µM)"), ("r_median_nm", "R_median (nm)")]
    for ax, (key, label) in zip(axes.flat, panels):
        if report[key] is not None:
            _series(ax, t, report[key], color="k")
        ax.set_ylabel(label)
    ax = axes.flat[4]
    _series(ax, t, report["bound_linkers"], "α-actinin", color="tab:green")
    _series(ax, t, report["bound_motors"], "NMII", color="tab:red")
    ax.set_ylabel("bound molecules")
    ax.legend()
    ax = axes.flat[5]
    for term, values in report["energy_pN_nm"].items():
        _series(ax, t, values, term, lw=2 if term == "total" else 1)
    ax.set_ylabel("mechanical energy (pN nm)")
    ax.legend(fontsize=7)
    for ax in axes.flat:
        ax.set_xlabel("time (s)")
    fig.suptitle(f"{Path(report['trajectory']).name}: ⟨r_TM⟩ = "
                 + (f"{report['treadmilling_rate_per_s']:.3g} /s after {report['treadmilling_after_s']:g} s"
                    if report["treadmilling_rate_per_s"] is not None else "n/a"))
    fig.savefig(path, dpi=110)


def _concentration(traj: Trajectory, report: dict, path: Path) -> None:
    scene = traj.scene
    conc, xe, ye = concentration_map(snapshot(traj, traj.steps - 1), scene, report["map_bin_nm"], report["map_depth_nm"])
    labels, n = clusters(conc, report["cluster_threshold_uM"], report["cluster_min_bins"])
    fig = Figure(figsize=(7, 6), layout="constrained")
    ax = fig.subplots()
    image = ax.pcolormesh(xe, ye, conc.T, cmap="magma", shading="flat")
    fig.colorbar(image, ax=ax, label="F-actin (µM)")
    if n:
        centres_x, centres_y = 0.5 * (xe[1:] + xe[:-1]), 0.5 * (ye[1:] + ye[:-1])
        ax.contour(centres_x, centres_y, (labels > 0).T.astype(float), levels=[0.5], colors="cyan", linewidths=1.2)
    if scene.boundary.shape == "cylinder":
        phi = np.linspace(0, 2 * np.pi, 200)
        c, r = disk_axis(scene)
        ax.plot(c[0] + r * np.cos(phi), c[1] + r * np.sin(phi), color="w", lw=0.8)
    local = report["cluster_concentration_uM"][-1]
    ax.set_title(f"t = {report['time_s'][-1]:.4g} s: {n} cluster(s) above {report['cluster_threshold_uM']:g} µM"
                 + (f", mean {local:.0f} µM" if local is not None else ""))
    ax.set_xlabel("x (nm)")
    ax.set_ylabel("y (nm)")
    ax.set_aspect("equal")
    fig.savefig(path, dpi=110)


def _radial(traj: Trajectory, report: dict, path: Path) -> None:
    fig = Figure(figsize=(12, 5), layout="constrained")
    ax, ax2 = fig.subplots(1, 2)
    times = np.asarray(report["time_s"])
    picks = np.unique(np.linspace(0, traj.steps - 1, min(traj.steps, 8)).astype(int))
    colours = matplotlib.colormaps["viridis"](np.linspace(0, 1, len(picks)))
    for k, colour in zip(picks, colours):
        edges, rho, _ = radial_profile(snapshot(traj, int(k)), traj.scene)
        ax.step(edges[:-1], rho, where="post", color=colour, label=f"t = {times[k]:.4g} s")
    ax.set_xlabel("distance from the axis r (nm)")
    ax.set_ylabel("ρ(r): F-actin fraction per nm")
    ax.legend(fontsize=7)
    _series(ax2, times, report["r_median_nm"], color="k")
    ax2.set_xlabel("time (s)")
    ax2.set_ylabel("R_median (nm)")
    fig.savefig(path, dpi=110)


def _turnover(report: dict, path: Path) -> None:
    fig = Figure(figsize=(6, 4.5), layout="constrained")
    ax = fig.subplots()
    if report["turnover_fraction"]:
        _series(ax, report["turnover_time_s"], report["turnover_fraction"], color="k")
    ax.axhline(0.5, color="grey", ls=":")
    half = report["turnover_half_time_s"]
    if half is not None:
        ax.axvline(half, color="tab:red", ls="--", label=f"t½ = {half:.3g} s")
        ax.legend()
    t0 = report["turnover_t0_s"]
    ax.set_xlabel("time after marking (s)" + (f", marked at t0 = {t0:g} s" if t0 is not None else
                                               ": no snapshot at or after t0"))
    ax.set_ylabel("fraction of marked F-actin replaced")
    ax.set_ylim(0, 1)
    fig.savefig(path, dpi=110)


def write_figures(traj: Trajectory, report: dict, out: str | Path) -> list[Path]:
    """Write timeseries.png, concentration.png, radial.png and turnover.png into ``out`` from an
    :func:`~warpmedyan.analysis.analyze` report of ``traj``; returns their paths."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    paths = [out / name for name in FIGURES]
    _time_series(report, paths[0])
    _concentration(traj, report, paths[1])
    _radial(traj, report, paths[2])
    _turnover(report, paths[3])
    return paths
