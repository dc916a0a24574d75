"""The paper's measurements, computed from a trajectory (NumPy on the host; docs/analysis.md).

Units: time s, length nm, concentration µM, energy pN·nm. F-actin is counted as monomers placed
evenly along each cylinder: a cylinder from bead a to bead b holding m monomers puts monomer j at
a + (j + ½)/m · (b − a). A concentration of n monomers in a volume V (nm³) is n / (N V) µM with
N = 6.022e-7 copies per µM per nm³.

- ⟨r_TM⟩ (``treadmilling_rate``): monomers added per filament per second at the barbed ends, the
  paper's definition, from the change of each filament's cumulative barbed-end index between
  consecutive snapshots, pooled over every filament present at both:
  r = Σ_k Σ_f Δplus_f / Σ_k n_k Δt_k, over intervals that start at or after ``after``.
- FRAP-like turnover (``turnover``): every F-actin monomer is marked at t0; a marked monomer is lost
  when its end of the filament retreats past it (its index leaves [max minus, min plus] seen so far)
  or its filament is destroyed. f(t) = 1 − marked still in filaments / marked at t0; t½ is where f
  first reaches ½, interpolated linearly between snapshots.
- Concentration map (``concentration_map``): F-actin per 100 nm × 100 nm column through the
  boundary's full height, per the column's volume (so an even spread reads as the scene's input
  concentration). Clusters (``clusters``): 4-connected bins above 160 µM, clusters under 4 bins
  ignored; the local concentration is the mean over the bins of the retained clusters (the paper's
  supplement, section 3).
- ρ(r) (``radial_profile``): the distribution of F-actin over the distance r from the vertical axis
  through the boundary's centre (fraction per nm); R_median is its median.
- Orientation (``orientation``): the in-plane angle between each filament's barbed-end cylinder and
  the boundary tangent at its midpoint, 0° parallel, 90° radial; only filaments longer than 200 nm whose
  barbed-end cylinder lies beyond 0.8 R (the paper's r > 1600 nm of 2000 nm).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass

import numpy as np

from .chemistry import COPIES_PER_UM_NM3, CompartmentGrid
from .scene import MONOMER_LENGTH_NM
from .trajectory import Trajectory

__all__ = [
    "analyze", "summarize", "Snapshot", "snapshot", "disk_axis", "concentration_map", "clusters",
    "cluster_concentration", "radial_profile", "orientation", "treadmilling_rate", "turnover", "g_actin", "SCALARS",
]

CLUSTER_THRESHOLD_UM = 160.0
CLUSTER_MIN_BINS = 4
MAP_BIN_NM = 100.0
RADIAL_BIN_NM = 50.0


def _open(source) -> tuple[Trajectory, bool]:
    if isinstance(source, Trajectory):
        return source, False
    return Trajectory(source), True


# --- per snapshot ---------------------------------------------------------------------------------

@dataclass(frozen=True)
class Snapshot:
    """One snapshot's F-actin geometry, read once: ``lines`` the bead positions (n_f, 3) nm of each
    filament pointed end first, ``monomers`` (monomers, 3) nm the F-actin monomer centres, ``lengths``
    (filaments,) nm."""

    lines: list
    monomers: np.ndarray
    lengths: np.ndarray


def snapshot(traj: Trajectory, k: int) -> Snapshot:
    """The geometry of snapshot k; monomers are spread evenly along each cylinder."""
    points, cells, kind, _ = traj.cells(k)
    lines = [points[c] for c, t in zip(cells, kind) if t == 0]
    lengths = (traj.frame("filament_plus", k) - traj.frame("filament_minus", k)) * MONOMER_LENGTH_NM
    if not lines:
        return Snapshot(lines, np.zeros((0, 3)), lengths)
    a = np.concatenate([line[:-1] for line in lines])
    b = np.concatenate([line[1:] for line in lines])
    m = np.asarray(traj.frame("cylinder_monomers", k), dtype=np.int64)
    cyl = np.repeat(np.arange(len(m)), m)
    j = np.arange(len(cyl)) - np.repeat(np.cumsum(m) - m, m)
    u = (j + 0.5) / m[cyl]
    return Snapshot(lines, a[cyl] + u[:, None] * (b[cyl] - a[cyl]), lengths)


def disk_axis(scene) -> tuple[np.ndarray, float]:
    """The vertical axis through the boundary's centre, (x, y) nm, and the boundary's in-plane radius
    (the disk's or sphere's radius; half the smaller side of a box)."""
    ext = scene.boundary.extent
    radius = scene.boundary.radius if scene.boundary.shape != "box" else 0.5 * float(min(ext[:2]))
    return 0.5 * ext[:2], float(radius)


def concentration_map(snap: Snapshot, scene, bin_nm: float = MAP_BIN_NM,
                      depth_nm: float | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """F-actin concentration (µM) in bin_nm × bin_nm columns through the boundary's whole height,
    covering its bounding box; a column's count is converted with the volume bin_nm² · ``depth_nm``
    (default: the boundary's height). Returns (map (nx, ny), x edges, y edges)."""
    ext = scene.boundary.extent
    depth = float(ext[2]) if depth_nm is None else float(depth_nm)
    edges = [np.arange(0.0, e + bin_nm - 1e-9, bin_nm) for e in ext[:2]]
    x = snap.monomers
    counts, _, _ = np.histogram2d(x[:, 0], x[:, 1], bins=edges)
    return counts / (COPIES_PER_UM_NM3 * bin_nm * bin_nm * depth), edges[0], edges[1]


def clusters(conc: np.ndarray, threshold: float = CLUSTER_THRESHOLD_UM,
             min_bins: int = CLUSTER_MIN_BINS) -> tuple[np.ndarray, int]:
    """Label 4-connected bins above ``threshold`` µM; clusters of fewer than ``min_bins`` bins are
    dropped. Returns (labels (nx, ny), 0 outside clusters and 1..n inside, n)."""
    above = conc > threshold
    labels = np.zeros(conc.shape, dtype=np.int64)
    count = 0
    for start in zip(*np.nonzero(above)):
        if labels[start]:
            continue
        count += 1
        labels[start] = count
        stack, members = [start], [start]
        while stack:
            i, j = stack.pop()
            for ni, nj in ((i + 1, j), (i - 1, j), (i, j + 1), (i, j - 1)):
                if 0 <= ni < conc.shape[0] and 0 <= nj < conc.shape[1] and above[ni, nj] and not labels[ni, nj]:
                    labels[ni, nj] = count
                    stack.append((ni, nj))
                    members.append((ni, nj))
        if len(members) < min_bins:
            labels[tuple(np.array(members).T)] = -1
            count -= 1
    labels[labels < 0] = 0
    return labels, count


def cluster_concentration(conc: np.ndarray, labels: np.ndarray) -> float | None:
    """Mean F-actin concentration (µM) over the bins of the retained clusters; None without any."""
    inside = labels > 0
    return float(conc[inside].mean()) if inside.any() else None


def radial_profile(snap: Snapshot, scene, bin_nm: float = RADIAL_BIN_NM) -> tuple[np.ndarray, np.ndarray, float | None]:
    """ρ(r): the fraction of F-actin per nm of distance r from the vertical axis through the
    boundary's centre, in bins of ``bin_nm`` out to the boundary's radius (or the farthest monomer,
    e.g. in a box's corners), so that Σ ρ Δr = 1: (edges, ρ, R_median)."""
    centre, radius = disk_axis(scene)
    x = snap.monomers
    if len(x) == 0:
        edges = np.arange(0.0, radius + bin_nm - 1e-9, bin_nm)
        return edges, np.zeros(len(edges) - 1), None
    r = np.linalg.norm(x[:, :2] - centre, axis=1)
    edges = np.arange(0.0, max(radius, float(r.max())) + bin_nm - 1e-9, bin_nm)
    if edges[-1] <= r.max():
        edges = np.append(edges, edges[-1] + bin_nm)
    counts, _ = np.histogram(r, bins=edges)
    return edges, counts / (len(r) * bin_nm), float(np.median(r))


def orientation(snap: Snapshot, scene, min_length_nm: float = 200.0, outer_fraction: float = 0.8) -> float | None:
    """Mean angle (degrees, 0 = parallel, 90 = radial) in the disk's plane between barbed-end cylinders
    and the boundary tangent, over filaments longer than ``min_length_nm`` whose barbed-end cylinder
    midpoint lies beyond ``outer_fraction`` of the boundary's radius; cylinders are projected on the
    plane and vertical ones skipped. None when no filament qualifies."""
    centre, radius = disk_axis(scene)
    angles = []
    for line, length in zip(snap.lines, snap.lengths):
        mid = 0.5 * (line[-1] + line[-2])
        r = mid[:2] - centre
        d = (line[-1] - line[-2])[:2]
        if length <= min_length_nm or np.linalg.norm(r) <= outer_fraction * radius or np.linalg.norm(d) < 1e-9:
            continue
        tangent = np.array([-r[1], r[0]]) / np.linalg.norm(r)
        cosine = min(1.0, abs(float(d @ tangent)) / float(np.linalg.norm(d)))
        angles.append(math.degrees(math.acos(cosine)))
    return float(np.mean(angles)) if angles else None


# --- over time ------------------------------------------------------------------------------------

def _ends(traj: Trajectory, k: int) -> dict[int, tuple[int, int]]:
    ids = traj.frame("filament_id", k)
    return dict(zip(ids.tolist(), zip(traj.frame("filament_minus", k).tolist(), traj.frame("filament_plus", k).tolist())))


def treadmilling_rate(traj: Trajectory, after: float) -> tuple[float | None, float | None]:
    """(barbed-end elongation, pointed-end loss) in monomers per filament per second, pooled over the
    snapshot intervals that start at or after ``after`` s: Σ Δ / Σ n Δt over the filaments present at
    both ends of each interval. (None, None) when no such interval has a filament."""
    t = traj.times
    grown = lost = exposure = 0.0
    previous = None
    for k in range(len(t)):
        if t[k] < after - 1e-9:
            continue
        current = _ends(traj, k)
        if previous is not None:
            common = previous[1].keys() & current.keys()
            dt = t[k] - previous[0]
            grown += sum(current[f][1] - previous[1][f][1] for f in common)
            lost += sum(current[f][0] - previous[1][f][0] for f in common)
            exposure += len(common) * dt
        previous = (t[k], current)
    if exposure == 0:
        return None, None
    return grown / exposure, lost / exposure


def turnover(traj: Trajectory, t0: float) -> tuple[np.ndarray, np.ndarray, float | None]:
    """FRAP-like turnover from the first snapshot at or after ``t0``: (times, fraction replaced f(t)
    for each snapshot from there, t½ or None if f never reaches ½). See the module docstring."""
    t = traj.times
    start = int(np.searchsorted(t, t0 - 1e-9))
    if start >= len(t):
        return np.zeros(0), np.zeros(0), None
    marked = {f: [m, p, m, p] for f, (m, p) in _ends(traj, start).items()}  # [m0, p0, max minus, min plus]
    total = sum(p - m for m, p, _, _ in marked.values())
    fractions = []
    for k in range(start, len(t)):
        current = _ends(traj, k)
        kept = 0
        for f, mark in marked.items():
            if f not in current:
                mark[2], mark[3] = mark[1], mark[1]  # destroyed: nothing of it is left
                continue
            mark[2] = max(mark[2], current[f][0])
            mark[3] = min(mark[3], current[f][1])
            kept += max(0, min(mark[3], mark[1]) - max(mark[2], mark[0]))
        fractions.append(1.0 - kept / total if total else math.nan)
    times, fractions = t[start:], np.asarray(fractions)
    half = None
    above = np.flatnonzero(fractions >= 0.5)
    if total and len(above):
        i = int(above[0])
        if i == 0:
            half = 0.0
        else:
            f0, f1 = fractions[i - 1], fractions[i]
            half = float(times[i - 1] + (0.5 - f0) / (f1 - f0) * (times[i] - times[i - 1]) - times[0])
    return times, fractions, half


def g_actin(traj: Trajectory) -> np.ndarray | None:
    """Free G-actin (µM) per snapshot over the whole inside volume; None without chemistry."""
    species = json.loads(traj.meta.attrs["species"])
    if "actin" not in species or "copy_numbers" not in traj.snap:
        return None
    scene = traj.scene
    volume = CompartmentGrid(scene.boundary, scene.compartment_size).volume.sum()
    counts = traj.series("copy_numbers")[:, species.index("actin"), :].sum(axis=1)
    return counts / (COPIES_PER_UM_NM3 * volume)


def _bound(traj: Trajectory, name: str) -> np.ndarray:
    offsets = traj.snap[name + "_offsets"][: traj.steps + 1]
    return np.diff(offsets)


# --- the report -----------------------------------------------------------------------------------

def _none(values):
    """JSON-ready: NaN and missing values become None."""
    if values is None:
        return None
    if isinstance(values, dict):
        return {key: _none(value) for key, value in values.items()}
    if isinstance(values, np.ndarray):
        values = values.tolist()
    if isinstance(values, list):
        return [_none(v) for v in values]
    if isinstance(values, (np.integer, np.floating)):
        values = values.item()
    if isinstance(values, float) and not math.isfinite(values):
        return None
    return values


def analyze(source, after: float | None = None, t0: float | None = None, bin_nm: float = MAP_BIN_NM,
            depth_nm: float | None = None, threshold: float = CLUSTER_THRESHOLD_UM,
            min_bins: int = CLUSTER_MIN_BINS) -> dict:
    """Every measurement of a trajectory (a path or an open :class:`Trajectory`) as a JSON-ready dict
    (keys in docs/analysis.md). ``after``: start of ⟨r_TM⟩ and of the averages (default: half the
    last snapshot's time, the paper's 1000 s of 2000 s); ``t0``: when turnover marks the F-actin
    (default ``after``)."""
    traj, owned = _open(source)
    try:
        t = traj.times
        if len(t) == 0:
            raise ValueError(f"'{traj.path}' holds no snapshot")
        after = 0.5 * float(t[-1]) if after is None else float(after)
        t0 = after if t0 is None else float(t0)
        scene = traj.scene
        depth = float(scene.boundary.extent[2]) if depth_nm is None else float(depth_nm)
        lengths, cluster_conc, cluster_count, r_median, angles = [], [], [], [], []
        for k in range(len(t)):
            snap = snapshot(traj, k)
            lengths.append(snap.lengths)
            conc, _, _ = concentration_map(snap, scene, bin_nm, depth)
            labels, n = clusters(conc, threshold, min_bins)
            cluster_conc.append(cluster_concentration(conc, labels))
            cluster_count.append(n)
            r_median.append(radial_profile(snap, scene)[2])
            angles.append(orientation(snap, scene))
        rate, loss = treadmilling_rate(traj, after)
        turn_t, turn_f, half = turnover(traj, t0)
        energy = traj.series("energy")
        terms = json.loads(traj.meta.attrs["terms"])
        used = [j for j, _ in enumerate(terms) if np.isfinite(energy[:, j]).any()]
        by_term = {terms[j]: energy[:, j] for j in used}
        by_term["total"] = np.nansum(energy[:, used], axis=1) if used else np.zeros(len(t))
        g = g_actin(traj)
        return _none({
            "trajectory": str(traj.path),
            "time_s": t,
            "filament_count": [len(x) for x in lengths],
            "mean_filament_length_nm": [float(x.mean()) if len(x) else math.nan for x in lengths],
            "g_actin_uM": g,
            "treadmilling_after_s": after,
            "treadmilling_rate_per_s": rate,
            "pointed_end_loss_rate_per_s": loss,
            "turnover_t0_s": float(turn_t[0]) if len(turn_t) else None,
            "turnover_time_s": turn_t - turn_t[0] if len(turn_t) else [],
            "turnover_fraction": turn_f,
            "turnover_half_time_s": half,
            "map_bin_nm": bin_nm,
            "map_depth_nm": depth,
            "cluster_threshold_uM": threshold,
            "cluster_min_bins": min_bins,
            "cluster_count": cluster_count,
            "cluster_concentration_uM": cluster_conc,
            "r_median_nm": r_median,
            "orientation_deg": angles,
            "bound_linkers": _bound(traj, "linker_ends"),
            "bound_motors": _bound(traj, "motor_ends"),
            "energy_pN_nm": by_term,
        })
    finally:
        if owned:
            traj.file.close()


SCALARS = ("filament_count", "mean_filament_length_nm", "g_actin_uM", "treadmilling_rate_per_s",
           "pointed_end_loss_rate_per_s", "turnover_half_time_s", "cluster_concentration_uM",
           "r_median_nm", "orientation_deg", "bound_linkers", "bound_motors", "energy_total_pN_nm")
"""Keys of :func:`summarize`, in table order."""


def summarize(source, **options) -> dict[str, float | None]:
    """One number per measurement (keys :data:`SCALARS`): rates and t½ as in :func:`analyze`, every time
    series averaged over the snapshots at or after ``after`` (skipping snapshots where it is null)."""
    report = analyze(source, **options)
    t = np.asarray(report["time_s"])
    late = t >= report["treadmilling_after_s"] - 1e-9
    total = report["energy_pN_nm"]["total"]

    def average(values):
        if values is None:
            return None
        picked = [v for v, keep in zip(values, late) if keep and v is not None]
        return float(np.mean(picked)) if picked else None

    out = {}
    for key in SCALARS:
        if key == "energy_total_pN_nm":
            out[key] = average(total)
        elif isinstance(report[key], list):
            out[key] = average(report[key])
        else:
            out[key] = report[key]
    return out
