"""Each measurement against a hand-built trajectory whose answer is known by construction
(tests/synthetic.py), and `warpmedyan analyze --json` on a short real run."""

import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from warpmedyan import analysis
from warpmedyan.chemistry import COPIES_PER_UM_NM3
from warpmedyan.cli import main
from warpmedyan.trajectory import Trajectory

from synthetic import Fil, Frame, box_scene, disk_scene, write

C = (2000.0, 2000.0)  # the disk's axis
EXAMPLES = Path(__file__).resolve().parent.parent / "examples"


def straight(ident, start, direction, cylinders, monomers=40, minus=0, plus=None):
    """A straight filament of ``cylinders`` cylinders of ``monomers`` monomers, 108 nm each."""
    d = np.asarray(direction, float) / np.linalg.norm(direction)
    beads = [np.asarray(start, float) + i * monomers * 2.7 * d for i in range(cylinders + 1)]
    return Fil(ident, beads, [monomers] * cylinders, minus=minus, plus=plus)


def test_growth_at_a_set_rate_gives_rate_count_and_length(tmp_path):
    # filament i grows at rate[i] monomers/s from the barbed end; filament 9 exists only in frames 2-5
    rate = np.array([1.0, 2.0, 3.0, 6.0])
    frames = []
    for k in range(11):
        fils = [Fil(i, [[500.0 + 50 * i, 2000, 200], [600.0 + 50 * i, 2000, 200]], [int(40 + r * k)],
                    minus=-5, plus=int(35 + r * k)) for i, r in enumerate(rate)]
        if 2 <= k <= 5:
            fils.append(Fil(9, [[2000, 2500, 200], [2100, 2500, 200]], [20], minus=100, plus=120 + 10 * (k - 2)))
        frames.append(Frame(float(k), fils))
    path = tmp_path / "grow.vtkhdf"
    write(path, disk_scene(), frames)
    report = analysis.analyze(path, after=0.0)
    assert report["filament_count"] == [4, 4, 5, 5, 5, 5, 4, 4, 4, 4, 4]
    np.testing.assert_allclose(report["mean_filament_length_nm"][0], 40 * 2.7)
    np.testing.assert_allclose(report["mean_filament_length_nm"][10], (40 + rate.mean() * 10) * 2.7)
    # pooled: Σ growth / Σ filament-seconds; filament 9 adds 3 intervals of 10 monomers
    expected = (rate.sum() * 10 + 30) / (4 * 10 + 3)
    assert report["treadmilling_rate_per_s"] == pytest.approx(expected, rel=1e-12)
    assert report["pointed_end_loss_rate_per_s"] == 0.0
    late = analysis.analyze(path, after=6.0)
    assert late["treadmilling_rate_per_s"] == pytest.approx(rate.mean(), rel=1e-12)
    assert late["treadmilling_after_s"] == 6.0


def test_treadmilling_turnover_half_time_matches_closed_forms(tmp_path):
    # identical lengths L treadmilling at r: f(t) = r t / L, so t½ = L / (2r)
    L, r = 100, 2.0
    frames = [Frame(float(k), [Fil(i, [[1000, 1000 + 20 * i, 200], [1270, 1000 + 20 * i, 200]], [L],
                                   minus=int(r * k), plus=int(r * k) + L) for i in range(5)])
              for k in range(0, 40)]
    path = tmp_path / "tm.vtkhdf"
    write(path, disk_scene(), frames)
    report = analysis.analyze(path, after=0.0)
    assert report["turnover_half_time_s"] == pytest.approx(L / (2 * r), abs=1e-9)
    np.testing.assert_allclose(report["turnover_fraction"][:26], np.minimum(r * np.arange(26) / L, 1.0), atol=1e-12)
    assert report["treadmilling_rate_per_s"] == pytest.approx(r)
    assert report["pointed_end_loss_rate_per_s"] == pytest.approx(r)

    # exponential lengths (mean Lbar, placed at the distribution's quantiles): surviving fraction
    # exp(−r t / Lbar), so t½ = Lbar ln 2 / r (LITERATURE §1.8); 2000 quantile lengths and 2 s snapshots
    # keep the discretization error near 1e-4
    lbar, n = 150.0, 2000
    lengths = np.maximum(np.rint(-lbar * np.log(1 - (np.arange(n) + 0.5) / n)).astype(int), 1)
    frames = []
    for k in range(0, 120, 2):
        fils = []
        for i, length in enumerate(lengths):
            kept = length - int(r * k)
            if kept <= 0:
                continue  # fully depolymerized: gone
            fils.append(Fil(i, [[1000, 1000, 200], [1000 + 2.7 * min(kept, 40), 1000, 200]], [min(kept, 40)],
                            minus=int(r * k), plus=int(r * k) + kept))
        frames.append(Frame(float(k), fils))
    path = tmp_path / "exp.vtkhdf"
    write(path, disk_scene(), frames)
    half = analysis.analyze(path, after=0.0)["turnover_half_time_s"]
    assert half == pytest.approx(lengths.mean() * math.log(2) / r, rel=0.002)


def test_turnover_counts_fluctuations_and_destruction(tmp_path):
    # a barbed end that retreats by 30 and regrows has lost 30 marked monomers; a destroyed filament
    # loses all of its own
    frames = [Frame(0.0, [Fil(1, [[900, 900, 200], [1170, 900, 200]], [100], 0, 100),
                          Fil(2, [[900, 950, 200], [1170, 950, 200]], [100], 0, 100)]),
              Frame(1.0, [Fil(1, [[900, 900, 200], [1089, 900, 200]], [70], 0, 70),
                          Fil(2, [[900, 950, 200], [1170, 950, 200]], [100], 0, 100)]),
              Frame(2.0, [Fil(1, [[900, 900, 200], [1170, 900, 200]], [100], 0, 100)])]
    path = tmp_path / "fluct.vtkhdf"
    write(path, disk_scene(), frames)
    report = analysis.analyze(path, after=0.0)
    np.testing.assert_allclose(report["turnover_fraction"], [0.0, 30 / 200, 130 / 200])
    assert report["turnover_half_time_s"] == pytest.approx(1 + (0.5 - 0.15) / (0.65 - 0.15))


def ring(radius, count=60, cylinders_per_filament=1, tangential=True, ident0=0):
    """Filaments whose beads lie on a circle of ``radius`` around the disk axis (tangential chords),
    or radial spokes ending at ``radius``."""
    fils = []
    for i in range(count):
        phi = 2 * math.pi * i / count
        if tangential:
            dphi = 2 * math.pi / count / (cylinders_per_filament + 1)
            beads = [[C[0] + radius * math.cos(phi + j * dphi), C[1] + radius * math.sin(phi + j * dphi), 200]
                     for j in range(cylinders_per_filament + 1)]
        else:
            beads = [[C[0] + (radius - 216 + 108 * j) * math.cos(phi), C[1] + (radius - 216 + 108 * j) * math.sin(phi), 200]
                     for j in range(3)]
        fils.append(Fil(ident0 + i, beads, [40] * (len(beads) - 1)))
    return fils


def test_a_ring_of_known_radius_gives_r_median_and_parallel_orientation(tmp_path):
    R = 1700.0
    path = tmp_path / "ring.vtkhdf"
    frames = [Frame(0.0, ring(R, count=100, cylinders_per_filament=3)),
              Frame(1.0, ring(1000.0, count=100, cylinders_per_filament=3)),
              Frame(2.0, ring(1800.0, count=100, tangential=False))]
    write(path, disk_scene(), frames)
    report = analysis.analyze(path, after=0.0)
    # monomers sit on chords: their distance from the axis is at most the sagitta below R
    sagitta = R * (1 - math.cos(math.pi / 400))
    assert R - sagitta <= report["r_median_nm"][0] <= R
    assert report["r_median_nm"][1] == pytest.approx(1000.0, abs=1.0)
    # spokes from 1584 to 1800 nm: uniform along r, so the median is the midpoint
    assert report["r_median_nm"][2] == pytest.approx(1692.0, abs=1.5)
    assert report["orientation_deg"][0] < 1.0          # chords are tangent to the circle to ~0.5°
    assert report["orientation_deg"][1] is None        # inside 0.8 R: not counted
    assert report["orientation_deg"][2] == pytest.approx(90.0, abs=1e-6)
    with Trajectory(path) as traj:
        edges, rho, median = analysis.radial_profile(analysis.snapshot(traj, 1), traj.scene)
        assert np.sum(rho * np.diff(edges)) == pytest.approx(1.0)
        assert edges[np.argmax(rho)] == pytest.approx(950.0)  # the 950–1000 nm bin holds the ring


def test_a_block_of_known_concentration_is_one_cluster(tmp_path):
    # a 4 × 4-bin block (400 nm square) where every 100 nm column holds 15 filament rows × 40 monomers,
    # a 1 × 2 dense patch (too small) and a sparse row (below 160 µM)
    fils, ident = [], 0
    for row in range(4 * 15):
        y = 1000 + (row + 0.5) * 400 / 60
        beads = [[1000 + 100 * j, y, 200] for j in range(5)]
        fils.append(Fil(ident, beads, [40] * 4))
        ident += 1
    for row in range(15):
        fils.append(Fil(ident, [[2500, 2500 + (row + 0.5) * 100 / 15, 200], [2600, 2500 + (row + 0.5) * 100 / 15, 200],
                                [2700, 2500 + (row + 0.5) * 100 / 15, 200]], [40, 40]))
        ident += 1
    fils.append(Fil(ident, [[1000, 3000, 200], [1100, 3000, 200], [1200, 3000, 200]], [40, 40]))
    path = tmp_path / "block.vtkhdf"
    write(path, disk_scene(), [Frame(0.0, fils)])
    expected = 15 * 40 / (COPIES_PER_UM_NM3 * 100 * 100 * 400)  # 249.1 µM over the full 400 nm height
    report = analysis.analyze(path)
    assert report["cluster_count"] == [1]
    assert report["cluster_concentration_uM"][0] == pytest.approx(expected, rel=1e-12)
    assert report["map_depth_nm"] == 400.0
    thin = analysis.analyze(path, depth_nm=200.0)  # the effective 200 nm height doubles it
    assert thin["cluster_concentration_uM"][0] == pytest.approx(2 * expected, rel=1e-12)
    with Trajectory(path) as traj:
        conc, xe, ye = analysis.concentration_map(analysis.snapshot(traj, 0), traj.scene)
        assert conc.sum() * COPIES_PER_UM_NM3 * 100 * 100 * 400 == pytest.approx(sum(sum(f.monomers) for f in fils))
        assert conc.shape == (40, 40)
    # nothing above a threshold higher than the block: no cluster, a null
    none = analysis.analyze(path, threshold=300.0)
    assert none["cluster_count"] == [0] and none["cluster_concentration_uM"] == [None]


def test_clusters_are_edge_connected_and_counted_separately():
    conc = np.zeros((12, 12))
    conc[1:3, 1:3] = 200.0            # a 2 × 2 cluster
    conc[3:5, 3:5] = 300.0            # touches the first only at a corner: a separate cluster
    conc[8, 2:9] = 170.0              # a 7-bin line
    conc[10, 10] = conc[11, 11] = 900.0  # diagonal singles: two 1-bin clusters, dropped
    labels, n = analysis.clusters(conc)
    assert n == 3
    assert len({labels[1, 1], labels[3, 3], labels[8, 2]}) == 3 and labels[10, 10] == labels[11, 11] == 0
    assert analysis.cluster_concentration(conc, labels) == pytest.approx((4 * 200 + 4 * 300 + 7 * 170) / 15)
    assert analysis.clusters(conc, min_bins=5)[1] == 1  # only the line has 5 or more bins


def test_orientation_in_the_plane(tmp_path):
    # barbed-end cylinders at 1700 nm from the axis: one at 45° to the tangent, one tilted out of the
    # plane but tangent in projection, one vertical (skipped)
    R, c = 1700.0, np.array(C)
    tangent, radial = np.array([0.0, 1.0, 0.0]), np.array([1.0, 0.0, 0.0])
    mid = np.array([c[0] + R, c[1], 200.0])
    def fil(ident, d):
        d = np.asarray(d, float) / np.linalg.norm(d) * 108
        return Fil(ident, [mid - 2 * d, mid - 0.5 * d, mid + 0.5 * d], [40, 40])
    frames = [Frame(0.0, [fil(0, tangent + radial)]), Frame(1.0, [fil(1, tangent + [0, 0, 0.5])]),
              Frame(2.0, [fil(2, [0, 0, 1.0])])]
    path = tmp_path / "angles.vtkhdf"
    write(path, disk_scene(), frames)
    angles = analysis.analyze(path, after=0.0)["orientation_deg"]
    assert angles[0] == pytest.approx(45.0, abs=1e-9)
    assert angles[1] == pytest.approx(0.0, abs=1e-6)
    assert angles[2] is None


def test_g_actin_in_a_disk_uses_the_inside_volume(tmp_path):
    # 64 compartments of 500 × 500 × 400 nm, many cut by the wall: their inside volumes must add up to
    # π R² h (to the midpoint rule's sampling error, well under 1%)
    copies = np.full(64, 1000)
    frames = [Frame(0.0, [straight(0, [1500, 2000, 200], [1, 0, 0], 1)], actin_copies=copies)]
    path = tmp_path / "disk.vtkhdf"
    write(path, disk_scene(), frames)
    g = analysis.analyze(path)["g_actin_uM"][0]
    assert g == pytest.approx(64000 / (COPIES_PER_UM_NM3 * math.pi * 2000.0**2 * 400.0), rel=0.01)


def test_g_actin_bound_molecules_energy_and_scalars(tmp_path):
    ends = np.array([[100, 100, 100, 150, 100, 100]] * 3, float)
    frames = [Frame(float(k), [straight(0, [200, 500, 500], [1, 0, 0], 2)],
                    linkers=ends[:k], motors=ends[: 3 - k],
                    actin_copies=[602 * (k + 1)], energy={"stretching": 1.0 + k, "linkers": 2.0})
              for k in range(4)]
    path = tmp_path / "box.vtkhdf"
    write(path, box_scene(), frames)
    report = analysis.analyze(path)
    # one 1000 nm box compartment: 1 µM is 602.214 copies
    np.testing.assert_allclose(report["g_actin_uM"], [602 * (k + 1) / 602.214076 for k in range(4)])
    assert report["bound_linkers"] == [0, 1, 2, 3]
    assert report["bound_motors"] == [3, 2, 1, 0]
    assert set(report["energy_pN_nm"]) == {"stretching", "linkers", "total"}
    np.testing.assert_allclose(report["energy_pN_nm"]["total"], [3.0, 4.0, 5.0, 6.0])
    summary = analysis.summarize(path)  # averages from t = 1.5 s (half the last time)
    assert list(summary) == list(analysis.SCALARS)
    assert summary["bound_linkers"] == 2.5
    assert summary["energy_total_pN_nm"] == 5.5
    assert summary["turnover_half_time_s"] is None  # the one filament never turns over
    assert summary["orientation_deg"] is None        # no filament near the wall


@pytest.fixture(scope="module")
def short_run(tmp_path_factory):
    path = tmp_path_factory.mktemp("run") / "tm.vtkhdf"
    assert main(["run", str(EXAMPLES / "actin_treadmilling.toml"), "--out", str(path), "--time", "4",
                 "--device", "cpu", "--seed", "3"]) == 0
    return path


def test_analyze_json_on_a_real_run(short_run, capsys):
    assert main(["analyze", str(short_run), "--json", "--after", "1"]) == 0
    report = json.loads(capsys.readouterr().out, parse_constant=lambda c: pytest.fail(f"{c} in the JSON"))
    for key in ("time_s", "filament_count", "mean_filament_length_nm", "g_actin_uM", "treadmilling_rate_per_s",
                "treadmilling_after_s", "turnover_half_time_s", "cluster_concentration_uM", "r_median_nm",
                "bound_linkers", "bound_motors", "energy_pN_nm", "orientation_deg", "turnover_fraction"):
        assert key in report, key
    n = len(report["time_s"])
    assert n == 5  # snapshots every 1 s from 0 to 4 s
    for key in ("filament_count", "mean_filament_length_nm", "g_actin_uM", "r_median_nm", "cluster_concentration_uM",
                "bound_linkers", "bound_motors"):
        assert len(report[key]) == n, key
    assert all(len(v) == n for v in report["energy_pN_nm"].values())
    # actin is conserved: free G-actin plus F-actin is the same in every snapshot
    with Trajectory(short_run) as traj:
        volume = traj.scene.boundary.volume
    f_actin = np.array(report["filament_count"]) * np.array(report["mean_filament_length_nm"]) / 2.7
    total = np.array(report["g_actin_uM"]) * COPIES_PER_UM_NM3 * volume + f_actin
    np.testing.assert_allclose(total, total[0], rtol=1e-9)
    assert report["treadmilling_after_s"] == 1.0
    assert report["treadmilling_rate_per_s"] is not None


def test_analyze_text_and_bad_input(short_run, tmp_path, capsys):
    assert main(["analyze", str(short_run)]) == 0
    out = capsys.readouterr().out
    assert "treadmilling" in out and "filaments" in out
    assert main(["analyze", str(tmp_path / "missing.vtkhdf")]) == 2
    assert "missing.vtkhdf" in capsys.readouterr().err
    (tmp_path / "junk.vtkhdf").write_text("not hdf5")
    assert main(["analyze", str(tmp_path / "junk.vtkhdf")]) == 2
    assert main(["analyze", str(short_run), "--after", "-1"]) == 2


def test_plot_writes_figures(short_run, tmp_path):
    out = tmp_path / "figs"
    assert main(["plot", str(short_run), "--out", str(out)]) == 0
    names = sorted(p.name for p in out.iterdir())
    assert names == ["concentration.png", "radial.png", "timeseries.png", "turnover.png"]
    for p in out.iterdir():
        assert p.stat().st_size > 10_000
    stamp = (out / "radial.png").stat().st_mtime_ns
    assert main(["plot", str(short_run), "--out", str(out)]) == 2  # figures there: --force needed
    assert (out / "radial.png").stat().st_mtime_ns == stamp
    assert main(["plot", str(short_run), "--out", str(out), "--force"]) == 0
    (tmp_path / "afile").write_text("x")
    assert main(["plot", str(short_run), "--out", str(tmp_path / "afile")]) == 2
    assert main(["plot", str(short_run), "--out", str(tmp_path / "no" / "such")]) == 2
    proc = subprocess.run([sys.executable, "-m", "warpmedyan.cli", "plot", str(tmp_path / "nope.vtkhdf"), "--out",
                           str(tmp_path / "x")], capture_output=True, text=True)
    assert proc.returncode == 2 and "Traceback" not in proc.stderr
    assert not (tmp_path / "x").exists()
