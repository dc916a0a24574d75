"""Short trajectories for the render and export tests: a 1 µm box network with bound linkers and
motors from the first snapshot on, and empty boundaries of each shape."""

from pathlib import Path

from warpmedyan import Scene, Simulation


def _filament(y: float, z: float = 500.0, cylinders: int = 3) -> dict:
    return {"beads": [[300.0 + 108.0 * i, y, z] for i in range(cylinders + 1)], "monomers": 40}


def network_scene() -> Scene:
    """Four explicit filaments in pairs 40 nm apart (each pair crosslinked, a motor between the
    pairs), 8 random filaments, and chemistry that grows, nucleates and binds more: within 0.3 s,
    about 40 filaments, 5 linkers and 18 motors (seed 2, CPU)."""
    return Scene.from_dict({
        "boundary": {"shape": "box", "size": [1000.0] * 3}, "compartments": {"size": [500.0] * 3},
        "filaments": [_filament(300.0), _filament(340.0), _filament(600.0), _filament(640.0)],
        "linkers": [{"filaments": [0, 1], "positions": [0.3, 0.3]}, {"filaments": [2, 3], "positions": [0.6, 0.6]}],
        "motors": [{"filaments": [1, 2], "positions": [0.5, 0.5]}],
        "random_filaments": {"count": 8, "monomers": 60},
        "chemistry": {"actin": {"concentration": 3.0}, "formin": {"concentration": 0.05, "nucleation": 0.05},
                      "alpha_actinin": {"concentration": 1.0}, "myosin": {"concentration": 0.05}},
        "run": {"time": 0.3, "snapshot_interval": 0.1},
    })


def empty_scene(shape: str = "box") -> Scene:
    """No filaments and nothing to nucleate them: every snapshot is empty."""
    boundary = {"box": {"shape": "box", "size": [1000.0] * 3},
                "sphere": {"shape": "sphere", "radius": 500.0},
                "disk": {"shape": "disk", "radius": 600.0, "height": 250.0, "shift": 20.0}}[shape]
    return Scene.from_dict({"boundary": boundary, "compartments": {"size": [250.0] * 3},
                            "chemistry": {"actin": {"concentration": 1.0}},
                            "run": {"time": 0.02, "snapshot_interval": 0.01}})


def run_trajectory(scene: Scene, path: Path, seed: int = 2) -> Path:
    """Run ``scene`` on the CPU to its run.time and write the trajectory to ``path``."""
    Simulation(scene, device="cpu", seed=seed).run(out=path)
    return path
