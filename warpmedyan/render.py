"""Offscreen pictures (PNG) and movies (MP4) of a trajectory, drawn with pyvista (VTK); no display
is needed.

A picture shows the following:

- each filament as a tube along its beads, pointed to barbed end, coloured by filament (a fixed
  categorical colour per persistent id, so a filament keeps its colour from frame to frame) or by age,
  t − filament_birth in s (viridis, with an "age (s)" colour bar);
- linkers (black) and motors (red) as thicker tubes between their two attachment points;
- the boundary of the scene (box, sphere or cylinder/disk) as a translucent surface with its edges;
- the time ("t = 12.3 s") and the counts of filaments, linkers and motors.

Tube radii scale with the scene so that a filament stays a few pixels wide at the default size:
r_filament = max(3.5 nm, d / 250), with d the diagonal of the boundary's bounding box in nm (never
thinner than actin's ~3.5 nm radius); linkers and motors get 1.5 r. The camera frames the whole
boundary: an oblique view of a box, sphere or tall cylinder, a view from above tilted by 20° for a
thin disk (height < radius). Movies are encoded with imageio-ffmpeg (H.264, yuv420p).
"""

from __future__ import annotations

import math
import os
import sys
import time
from pathlib import Path

import numpy as np

from .export import frame_polydata
from .trajectory import CELL_KINDS, Trajectory

__all__ = ["render_frame", "render_movie", "filament_colors", "COLOR_BY", "LINKER_RGB", "MOTOR_RGB",
           "BACKGROUND_RGB"]

COLOR_BY = ("filament", "age")
BACKGROUND_RGB = (255, 255, 255)
LINKER_RGB = (20, 20, 20)
MOTOR_RGB = (214, 39, 40)
BOUNDARY_RGB = (120, 150, 190)
BOUNDARY_OPACITY = 0.12
ACTIN_RADIUS_NM = 3.5
BOUND_SCALE = 1.5
"""Tube radius of linkers and motors relative to filaments."""
DEFAULT_SIZE = (1024, 768)
ANTI_ALIASING = "msaa"
MACRO_BLOCK = 16
"""H.264 encodes whole 16-pixel blocks: movie sizes are rounded up to multiples of it."""

# matplotlib's tab20 without its reds (kept for motors) and greys (close to linkers and the boundary)
_PALETTE = np.array([(31, 119, 180), (174, 199, 232), (255, 127, 14), (255, 187, 120), (44, 160, 44),
                     (152, 223, 138), (148, 103, 189), (197, 176, 213), (140, 86, 75), (196, 156, 148),
                     (227, 119, 194), (247, 182, 210), (188, 189, 34), (219, 219, 141), (23, 190, 207),
                     (158, 218, 229)], dtype=np.uint8)


def filament_colors(ids: np.ndarray) -> np.ndarray:
    """The colour of each persistent filament id, (n, 3) uint8 RGB: a 16-colour categorical palette
    indexed by id mod 16."""
    return _PALETTE[np.asarray(ids, dtype=np.int64) % len(_PALETTE)]


def render_frame(traj: Trajectory, k: int, path: str | Path, color_by: str = "filament",
                 size: tuple[int, int] = DEFAULT_SIZE) -> None:
    """Write snapshot k (negative counts from the end) of ``traj`` as a PNG of ``size`` = (width,
    height) pixels."""
    import imageio.v3 as iio

    iio.imwrite(path, _image(traj, k, color_by, size, _age_limit(traj, [k])))


def render_movie(traj: Trajectory, path: str | Path, frames=None, fps: float = 10.0,
                 color_by: str = "filament", size: tuple[int, int] = DEFAULT_SIZE,
                 progress: bool | None = None) -> int:
    """Write the snapshots ``frames`` (indices, negative allowed; default all) of ``traj`` as an MP4 at
    ``fps`` frames per second; returns the number of frames written. ``size`` is rounded up to
    multiples of 16 pixels. A progress bar goes to stderr when ``progress`` is true (default: when
    stderr is a terminal). The age colour scale is fixed over the movie (0 to the oldest age shown)."""
    import imageio.v2 as imageio

    frames = list(range(traj.steps)) if frames is None else [int(k) for k in frames]
    if not frames:
        raise ValueError("no frames to write")
    for k in frames:
        if not -traj.steps <= k < traj.steps:
            raise IndexError(f"snapshot {k} of {traj.steps}")
    size = tuple(MACRO_BLOCK * math.ceil(s / MACRO_BLOCK) for s in size)
    show = sys.stderr.isatty() if progress is None else progress
    age_limit = _age_limit(traj, frames)
    start = time.perf_counter()
    with imageio.get_writer(path, format="FFMPEG", mode="I", fps=fps, codec="libx264",
                            pixelformat="yuv420p", macro_block_size=MACRO_BLOCK) as writer:
        for i, k in enumerate(frames):
            writer.append_data(_image(traj, k, color_by, size, age_limit))
            if show:
                _progress(i + 1, len(frames), time.perf_counter() - start)
    if show:
        print(file=sys.stderr)
    return len(frames)


def _progress(done: int, total: int, wall: float) -> None:
    """One line on stderr, redrawn in place: bar, frames, wall time and ETA (the style of ``run``)."""
    width = 30
    filled = int(width * done / total)
    eta = wall / done * (total - done)
    print(f"\r[{'#' * filled}{'.' * (width - filled)}] frame {done:5d} / {total}  wall {wall:7.1f} s  "
          f"ETA {eta:7.1f} s", end="", file=sys.stderr, flush=True)


def _age_limit(traj: Trajectory, frames) -> float:
    """Upper end of the age colour scale (s): the largest age among the frames, at least 1e-3 s."""
    times, oldest = traj.times, 1e-3
    for k in frames:
        birth = traj.frame("filament_birth", k)
        if len(birth):
            oldest = max(oldest, float(times[k] - birth.min()))
    return oldest


def _time_label(traj: Trajectory, t: float) -> str:
    """"t = 12.3 s", with as many decimals as the snapshot spacing needs (1 to 4)."""
    steps = np.diff(traj.times)
    dt = steps[steps > 0].min() if np.any(steps > 0) else 1.0
    decimals = int(np.clip(math.ceil(-math.log10(dt) - 1e-9), 1, 4))
    return f"t = {t:.{decimals}f} s"


def _offscreen() -> None:
    """Without an X display, ask VTK for its EGL window at once (instead of a warning, then EGL)."""
    if sys.platform.startswith("linux") and not os.environ.get("DISPLAY") and not os.environ.get("WAYLAND_DISPLAY"):
        os.environ.setdefault("VTK_DEFAULT_OPENGL_WINDOW", "vtkEGLRenderWindow")


def _unit(rgb: tuple[int, int, int]) -> list[float]:
    return [c / 255 for c in rgb]


def _boundary_surface(boundary):
    """The boundary as a closed pyvista surface in scene coordinates (nm)."""
    import pyvista as pv

    if boundary.shape == "box":
        lx, ly, lz = boundary.size
        return pv.Box(bounds=(0.0, lx, 0.0, ly, 0.0, lz))
    r = boundary.radius
    if boundary.shape == "sphere":
        return pv.Sphere(radius=r, center=(r, r, r), theta_resolution=64, phi_resolution=32)
    return pv.Cylinder(center=(r, r, boundary.height / 2), direction=(0.0, 0.0, 1.0), radius=r,
                       height=boundary.height, resolution=128, capping=True)


def _image(traj: Trajectory, k: int, color_by: str, size: tuple[int, int], age_limit: float) -> np.ndarray:
    """Snapshot k drawn offscreen: (height, width, 3) uint8 RGB."""
    if color_by not in COLOR_BY:
        raise ValueError(f"color_by must be one of {', '.join(COLOR_BY)} (got {color_by!r})")
    _offscreen()
    import pyvista as pv
    from vtkmodules.util.numpy_support import vtk_to_numpy

    boundary = traj.scene.boundary
    extent = boundary.extent
    radius = max(ACTIN_RADIUS_NM, float(np.linalg.norm(extent)) / 250.0)
    t = float(traj.times[k])
    plotter = pv.Plotter(off_screen=True, window_size=list(size))
    try:
        plotter.set_background(_unit(BACKGROUND_RGB))
        surface = _boundary_surface(boundary)
        plotter.add_mesh(surface, color=_unit(BOUNDARY_RGB), opacity=BOUNDARY_OPACITY, smooth_shading=True)
        edges = surface.extract_feature_edges(feature_angle=30.0, boundary_edges=True, manifold_edges=False,
                                              non_manifold_edges=False)
        if edges.n_cells:
            plotter.add_mesh(edges, color=_unit(BOUNDARY_RGB), line_width=1.5)
        filaments = frame_polydata(traj, k, CELL_KINDS["filament"])
        if filaments.n_cells:
            sizes = np.diff(vtk_to_numpy(filaments.GetLines().GetOffsetsArray()))
            per_point = np.repeat(np.arange(filaments.n_cells), sizes)  # the cell of each point
            if color_by == "filament":
                filaments.point_data["rgb"] = filament_colors(filaments.cell_data["filament_id"])[per_point]
                plotter.add_mesh(filaments.tube(radius=radius, n_sides=12), scalars="rgb", rgb=True,
                                 smooth_shading=True)
            else:
                age = t - np.asarray(traj.frame("filament_birth", k), dtype=np.float64)
                filaments.point_data["age (s)"] = age[per_point]
                plotter.add_mesh(filaments.tube(radius=radius, n_sides=12), scalars="age (s)", cmap="viridis",
                                 clim=(0.0, age_limit), smooth_shading=True,
                                 scalar_bar_args={"title": "age (s)", "color": "black", "vertical": True,
                                                  "position_x": 0.88, "position_y": 0.25, "height": 0.5})
        counts = {}
        for name, rgb in (("linker", LINKER_RGB), ("motor", MOTOR_RGB)):
            mesh = frame_polydata(traj, k, CELL_KINDS[name])
            counts[name] = mesh.n_cells
            if mesh.n_cells:
                plotter.add_mesh(mesh.tube(radius=BOUND_SCALE * radius, n_sides=10), color=_unit(rgb),
                                 smooth_shading=True)
        plotter.add_text(_time_label(traj, t), position="upper_left", font_size=14, color="black")
        plotter.add_text(f"filaments {filaments.n_cells}   linkers {counts['linker']}   motors {counts['motor']}",
                         position="lower_left", font_size=9, color="black")
        # the legend as two lines of coloured text in the upper right corner: a fixed font size, right-aligned,
        # so that it fits at every image size (a legend box scales its text with its own size)
        for line, (label, rgb) in enumerate((("linkers", LINKER_RGB), ("motors", MOTOR_RGB))):
            plotter.add_text("\n" * line + label, position="upper_right", font_size=12, color=_unit(rgb))
        if boundary.shape == "cylinder" and boundary.height < boundary.radius:  # thin disk: from above, tilted
            tilt = math.radians(20.0)
            plotter.view_vector((0.0, -math.sin(tilt), math.cos(tilt)), viewup=(0.0, 1.0, 0.0))
        else:
            plotter.view_vector((1.0, -1.4, 0.8), viewup=(0.0, 0.0, 1.0))
        plotter.reset_camera(bounds=(0.0, extent[0], 0.0, extent[1], 0.0, extent[2]))
        plotter.enable_anti_aliasing(ANTI_ALIASING)
        return plotter.screenshot(return_img=True)
    finally:
        plotter.close()
