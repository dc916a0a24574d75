"""The Python API in a few lines: build a scene, step the protocol, read what happened.

    python examples/quickstart.py
"""

from pathlib import Path

from warpmedyan import Scene, Simulation
from warpmedyan.trajectory import Trajectory

scene = Scene.from_toml(Path(__file__).parent / "actin_treadmilling.toml")
sim = Simulation(scene, device="auto", seed=1)          # "cpu", "cuda", "cuda:N" or "auto"
print(f"{len(sim.filament_lengths())} filaments, {sim.copy_numbers('actin').sum()} free G-actin on {sim.device}")

for _ in range(50):                                     # 0.5 s: 50 windows of chemistry + minimization
    result = sim.step()
print(f"t = {sim.time:.2f} s: mean length {2.7 * sim.filament_lengths().mean():.0f} nm, "
      f"{sim.copy_numbers('actin').sum()} free G-actin, energy {result.energy['total']:.3g} pN·nm")

sim.run(until=2.0, out="quickstart.vtkhdf")           # snapshots every run.snapshot_interval (overwrites)
with Trajectory("quickstart.vtkhdf") as traj:
    print(f"{traj.steps} snapshots at t = {traj.times}")
