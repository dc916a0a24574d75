"""Offscreen rendering without a display: a PNG shows the filaments in their colours (pixel
statistics against a render of the same boundary with no filaments), colouring by age, every
boundary shape, an MP4 with one frame per snapshot, and the render command's bad inputs."""

import os
import subprocess
import sys
from pathlib import Path

import imageio.v2 as imageio
import imageio.v3 as iio
import matplotlib.colors as mcolors
import numpy as np
import pytest
from network_trajectory import empty_scene, network_scene, run_trajectory

from warpmedyan.cli import main
from warpmedyan.render import BACKGROUND_RGB, LINKER_RGB, MOTOR_RGB, filament_colors, render_frame, render_movie
from warpmedyan.trajectory import Trajectory

ROOT = Path(__file__).resolve().parents[1]
SIZE = (640, 480)
CHANGED = 40  # a pixel "changed" when a channel differs by more than this from the empty render
HUE_TOLERANCE = 6.0  # degrees: shading and the translucent boundary move a filament's hue by less


@pytest.fixture(scope="module")
def paths(tmp_path_factory):
    folder = tmp_path_factory.mktemp("render")
    return {"network": run_trajectory(network_scene(), folder / "network.vtkhdf"),
            "empty": run_trajectory(empty_scene("box"), folder / "empty.vtkhdf")}


def picture(traj_path, path, k=-1, **kw) -> np.ndarray:
    with Trajectory(traj_path) as traj:
        render_frame(traj, k, path, size=SIZE, **kw)
    return iio.imread(path)[..., :3].astype(int)


def hue_pixels(image: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """Hue (degrees) of the saturated pixels under ``mask``."""
    hsv = mcolors.rgb_to_hsv(image[mask] / 255.0)
    return hsv[hsv[:, 1] > 0.25, 0] * 360.0


def near(hues: np.ndarray, hue: float) -> int:
    return int(np.sum(np.abs((hues - hue + 180.0) % 360.0 - 180.0) < HUE_TOLERANCE))


def test_png_shows_the_filaments_in_their_colours(paths, tmp_path):
    empty = picture(paths["empty"], tmp_path / "empty.png")
    assert empty.shape == (SIZE[1], SIZE[0], 3)
    # the empty render is not blank: the translucent box covers a good part of the picture
    assert np.mean(np.abs(empty - BACKGROUND_RGB).max(-1) > 8) > 0.2
    palette_hues = mcolors.rgb_to_hsv(filament_colors(np.arange(16)) / 255.0)[:, 0] * 360.0
    with Trajectory(paths["network"]) as traj:
        ids = {k: traj.frame("filament_id", k) for k in (0, -1)}
        # a filament of 40 monomers (108 nm) is ~60 pixels long; a just-nucleated one, a few pixels,
        # may hide behind others
        long = {k: ids[k][traj.frame("filament_plus", k) - traj.frame("filament_minus", k) >= 40] for k in (0, -1)}
    for k in (0, -1):
        image = picture(paths["network"], tmp_path / f"frame{k}.png", k)
        changed = np.abs(image - empty).max(-1) > CHANGED
        assert changed.mean() > 0.003  # filaments, linkers and motors cover thousands of pixels
        hues = hue_pixels(image, changed)
        present = filament_colors(np.unique(ids[k]))
        assert len(long[k]) >= 8
        counts = [near(hues, hue) for hue in mcolors.rgb_to_hsv(filament_colors(long[k]) / 255.0)[:, 0] * 360.0]
        # one seen end-on (along the view) covers only a spot, so the typical one must be well covered
        assert min(counts) >= 10, f"a filament hue is missing in frame {k}: {counts}"
        assert np.median(counts) >= 50, counts
        if k == 0:  # 12 filaments: palette hues no filament has are absent
            present_hues = mcolors.rgb_to_hsv(present / 255.0)[:, 0] * 360.0
            for hue in palette_hues:
                if np.all(np.abs((present_hues - hue + 180.0) % 360.0 - 180.0) > 2 * HUE_TOLERANCE):
                    assert near(hues, hue) < 10, f"hue {hue:.0f}° drawn though no filament has it"


@pytest.mark.parametrize("size", [(400, 400), (300, 600), (900, 300)])
def test_the_legend_fits_at_every_image_size(paths, tmp_path, size):
    # "linkers" in their colour (black) and "motors" in theirs (red) at the top right, whole: red text
    # pixels there, and a margin of background between them and the right edge
    with Trajectory(paths["empty"]) as traj:
        render_frame(traj, -1, tmp_path / "legend.png", size=size)
    image = iio.imread(tmp_path / "legend.png")[..., :3].astype(int)
    corner = image[: max(40, size[1] // 8), size[0] // 2:]
    red = (np.abs(corner - MOTOR_RGB).max(-1) < 60)
    black = (np.abs(corner - LINKER_RGB).max(-1) < 60)
    assert red.sum() > 20 and black.sum() > 20
    assert not (red | black)[:, -3:].any()  # nothing cut at the edge


def test_age_colouring_differs_and_shows_the_colour_bar(paths, tmp_path):
    by_filament = picture(paths["network"], tmp_path / "filament.png")
    by_age = picture(paths["network"], tmp_path / "age.png", color_by="age")
    assert np.mean(np.abs(by_filament - by_age).max(-1) > CHANGED) > 0.003
    # the initial filaments are the oldest: the top of viridis (yellow, hue ~54°) appears
    hues = hue_pixels(by_age, np.ones(by_age.shape[:2], dtype=bool))
    assert near(hues, mcolors.rgb_to_hsv(np.array([253, 231, 37]) / 255.0)[0] * 360.0) > 100
    with Trajectory(paths["network"]) as traj, pytest.raises(ValueError, match="color_by"):
        render_frame(traj, -1, tmp_path / "x.png", color_by="speed")
    assert not (tmp_path / "x.png").exists()


@pytest.mark.parametrize("shape", ["sphere", "disk"])
def test_every_boundary_shape_is_drawn(shape, tmp_path):
    path = run_trajectory(empty_scene(shape), tmp_path / f"{shape}.vtkhdf")
    image = picture(path, tmp_path / f"{shape}.png")
    drawn = np.abs(image - BACKGROUND_RGB).max(-1) > 8
    assert 0.1 < drawn.mean() < 0.9  # the whole boundary is framed, with a margin around it


def test_movie_has_one_frame_per_snapshot(paths, tmp_path):
    with Trajectory(paths["network"]) as traj:
        steps = traj.steps
        assert render_movie(traj, tmp_path / "all.mp4", size=SIZE, progress=False) == steps
        assert render_movie(traj, tmp_path / "one.mp4", frames=[-1], size=SIZE, progress=False) == 1
    for name, count in (("all.mp4", steps), ("one.mp4", 1)):
        assert (tmp_path / name).stat().st_size > 1000
        with imageio.get_reader(tmp_path / name) as reader:
            assert reader.count_frames() == count
            assert reader.get_meta_data()["size"] == SIZE


def test_render_command_without_a_display(paths, tmp_path):
    """In a fresh process with no DISPLAY: the default PNG is the last frame."""
    env = {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY")}
    env["PYTHONPATH"] = str(ROOT) + os.pathsep + env.get("PYTHONPATH", "")
    out = tmp_path / "cli.png"
    result = subprocess.run([sys.executable, "-m", "warpmedyan.cli", "render", str(paths["network"]), "--out", str(out),
                             "--size", f"{SIZE[0]}x{SIZE[1]}"], capture_output=True, text=True, env=env, timeout=120)
    assert result.returncode == 0, result.stderr
    assert "Traceback" not in result.stderr and "WARN" not in result.stderr
    last = picture(paths["network"], tmp_path / "last.png", -1)
    first = picture(paths["network"], tmp_path / "first.png", 0)
    image = iio.imread(out)[..., :3].astype(int)
    assert np.abs(image - last).mean() < np.abs(image - first).mean()


@pytest.mark.parametrize("case", ["missing", "not_hdf5", "frame_high", "frame_low", "extension", "exists", "size",
                                  "no_folder"])
def test_render_bad_input_exits_2(case, paths, tmp_path, capsys):
    src, out, extra = str(paths["network"]), tmp_path / "out.png", []
    if case == "missing":
        src = str(tmp_path / "absent.vtkhdf")
    elif case == "not_hdf5":
        (tmp_path / "junk.vtkhdf").write_text("not a trajectory")
        src = str(tmp_path / "junk.vtkhdf")
    elif case == "frame_high":
        extra = ["--frame", "4"]  # 4 snapshots: 0..3
    elif case == "frame_low":
        out, extra = tmp_path / "out.mp4", ["--frame", "-5"]
    elif case == "extension":
        out = tmp_path / "out.gif"
    elif case == "exists":
        out.write_text("keep me")
    elif case == "size":
        extra = ["--size", "640"]
    elif case == "no_folder":
        out = tmp_path / "absent" / "out.png"
    before = sorted(p.name for p in tmp_path.rglob("*"))
    assert main(["render", src, "--out", str(out), *extra]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("warpmedyan: error: ")
    assert sorted(p.name for p in tmp_path.rglob("*")) == before  # nothing created or removed
