"""The command line, run as a user would: ``python -m warpmedyan.cli`` in a subprocess.

Every scene in tests/data/bad_scenes/ has one defect; its first line is ``# expect: TEXT`` where TEXT (the
offending key) must appear in the one-line error on stderr.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
BAD_SCENES = sorted((ROOT / "tests" / "data" / "bad_scenes").glob("*.toml"))
EXAMPLE = "examples/network_box.toml"

SMALL_SCENE = """
[boundary]
shape = "box"
size = [1000.0, 1000.0, 1000.0]

[[filaments]]
beads = [[300.0, 500.0, 500.0], [408.0, 500.0, 500.0], [516.0, 500.0, 500.0]]
monomers = 40
pinned = [0]

[[filaments.forces]]
bead = 2
force = [0.0, 1.0, 0.0]

[[filaments]]
beads = [[300.0, 540.0, 500.0], [408.0, 540.0, 500.0], [516.0, 540.0, 500.0]]
monomers = [40, 40]

[[linkers]]
filaments = [0, 1]
positions = [0.5, 0.5]
rest_length = 30.0

[[motors]]
filaments = [0, 1]
positions = [0.9, 0.9]
heads = 10
"""


def run_cli(*args: str, timeout: float = 60.0) -> subprocess.CompletedProcess:
    env = dict(os.environ)  # keeps WARP_CACHE_PATH
    return subprocess.run([sys.executable, "-m", "warpmedyan.cli", *map(str, args)], cwd=ROOT, env=env,
                          capture_output=True, text=True, timeout=timeout)


def expected_text(path: Path) -> str:
    first = path.read_text(encoding="utf-8").splitlines()[0]
    assert first.startswith("# expect:"), f"{path.name}: first line must be '# expect: KEY'"
    text = first.removeprefix("# expect:").strip()
    assert text, f"{path.name}: '# expect:' names nothing"
    return text


def error_lines(stderr: str) -> list[str]:
    """stderr lines other than Warp's own notice on machines without a CUDA driver."""
    return [line for line in stderr.splitlines() if line.strip() and not line.startswith("Warp CUDA warning")]


def assert_bad_input(result: subprocess.CompletedProcess, text: str) -> None:
    assert result.returncode == 2, (result.returncode, result.stdout, result.stderr)
    assert "Traceback" not in result.stderr, result.stderr
    lines = error_lines(result.stderr)
    assert len(lines) == 1, result.stderr
    assert lines[0].startswith("warpmedyan: error: "), result.stderr
    assert text in lines[0], result.stderr


def test_bad_scene_corpus_is_large_enough():
    assert len(BAD_SCENES) >= 12


@pytest.mark.parametrize("path", BAD_SCENES, ids=[p.stem for p in BAD_SCENES])
def test_check_rejects_bad_scene(path):
    result = run_cli("check", path)
    assert_bad_input(result, expected_text(path))
    assert result.stdout == ""
    # check never starts Warp, so stderr is exactly the one line.
    assert len(result.stderr.strip().splitlines()) == 1, result.stderr


@pytest.mark.parametrize("name", ["bead_outside_box", "cylinder_41_monomers", "bad_toml_syntax"])
def test_minimize_rejects_bad_scene(name):
    path = ROOT / "tests" / "data" / "bad_scenes" / f"{name}.toml"
    assert_bad_input(run_cli("minimize", path, "--device", "cpu", "--json"), expected_text(path))


@pytest.mark.parametrize("command", ["check", "minimize"])
def test_missing_file(command, tmp_path):
    missing = tmp_path / "no_such_scene.toml"
    assert_bad_input(run_cli(command, missing), str(missing))


def test_unknown_device():
    assert_bad_input(run_cli("minimize", EXAMPLE, "--device", "tpu", "--seed", "3"), "tpu")


def test_usage_errors_exit_2():
    for args in ([], ["check"], ["frobnicate", EXAMPLE], ["minimize", EXAMPLE, "--precision", "float16"]):
        result = run_cli(*args)
        assert result.returncode == 2, (args, result.stderr)
        assert "Traceback" not in result.stderr


def test_check_json_summary():
    result = run_cli("check", EXAMPLE, "--json")
    assert result.returncode == 0, result.stderr
    assert "Traceback" not in result.stderr
    summary = json.loads(result.stdout)
    assert summary["boundary"] == "box"
    assert summary["extent_nm"] == [2000.0, 2000.0, 2000.0]
    assert summary["compartment_size_nm"] == [500.0, 500.0, 500.0]
    assert summary["compartments"] == [4, 4, 4]
    assert summary["random_filaments"] == 100
    assert summary["explicit_filaments"] == 0
    assert summary["linkers"] == 0
    assert summary["motors"] == 0


def test_check_text_summary():
    result = run_cli("check", EXAMPLE)
    assert result.returncode == 0, result.stderr
    assert "valid scene" in result.stdout
    assert "random_filaments" in result.stdout


def test_check_counts_explicit_content(tmp_path):
    path = tmp_path / "small.toml"
    path.write_text(SMALL_SCENE, encoding="utf-8")
    result = run_cli("check", path, "--json")
    assert result.returncode == 0, result.stderr
    summary = json.loads(result.stdout)
    assert summary["explicit_filaments"] == 2
    assert summary["cylinders_explicit"] == 4
    assert summary["linkers"] == 1
    assert summary["motors"] == 1
    assert summary["pinned_beads"] == 1
    assert summary["external_forces"] == 1


def assert_relaxed(report: dict) -> None:
    for key in ("energy_before", "energy_after"):
        assert isinstance(report[key], dict), report
        assert "total" in report[key], report
    assert set(report["energy_before"]) == set(report["energy_after"])
    assert report["energy_before"]["total"] == pytest.approx(
        sum(v for k, v in report["energy_before"].items() if k != "total"))
    assert isinstance(report["iterations"], int) and report["iterations"] >= 1
    assert report["converged"] is True, report
    assert report["max_force_pN"] < 1.0
    assert report["energy_after"]["total"] < report["energy_before"]["total"]


def test_minimize_network_box():
    result = run_cli("minimize", EXAMPLE, "--device", "cpu", "--seed", "3", "--json")
    assert result.returncode == 0, result.stderr
    assert "Traceback" not in result.stderr
    report = json.loads(result.stdout)
    assert_relaxed(report)
    assert report["device"] == "cpu"
    assert report["precision"] == "float64"
    assert report["seed"] == 3
    assert report["beads"] == 600  # 100 filaments x 6 beads
    assert report["cylinders"] == 500


def test_minimize_is_reproducible_from_the_seed():
    reports = [json.loads(run_cli("minimize", EXAMPLE, "--device", "cpu", "--seed", "3", "--json").stdout)
               for _ in range(2)]
    assert reports[0]["energy_before"] == reports[1]["energy_before"]
    assert reports[0]["energy_after"] == reports[1]["energy_after"]
    assert reports[0]["iterations"] == reports[1]["iterations"]


@pytest.mark.parametrize("precision", ["float32", "float64"])
def test_minimize_small_scene(tmp_path, precision):
    path = tmp_path / "small.toml"
    path.write_text(SMALL_SCENE, encoding="utf-8")
    result = run_cli("minimize", path, "--device", "cpu", "--precision", precision, "--seed", "1", "--json")
    assert result.returncode == 0, result.stderr
    report = json.loads(result.stdout)
    assert_relaxed(report)
    assert report["precision"] == precision
    assert report["beads"] == 6
    assert report["cylinders"] == 4
    for term in ("linkers", "motors", "external"):
        assert term in report["energy_after"]


def test_minimize_text_output(tmp_path):
    path = tmp_path / "small.toml"
    path.write_text(SMALL_SCENE, encoding="utf-8")
    result = run_cli("minimize", path, "--device", "cpu", "--seed", "1")
    assert result.returncode == 0, result.stderr
    assert "converged in" in result.stdout
    assert "total" in result.stdout


def test_installed_package_carries_the_kernels(tmp_path):
    """From outside the checkout, an installed warpmedyan finds warpmedyan.kernels inside its own package
    (the wheel's copy of kernels/); skipped where warpmedyan is only available from the source tree."""
    code = ("import importlib.util, sys; spec = importlib.util.find_spec('warpmedyan');"
            "sys.exit(3) if spec is None else None;"
            "import warpmedyan.kernels.filament as f, warpmedyan; print(f.__file__); print(warpmedyan.__file__)")
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    out = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, env=env, capture_output=True, text=True)
    if out.returncode == 3:
        pytest.skip("warpmedyan is not installed in this environment")
    assert out.returncode == 0, out.stderr
    kernel_file, package_file = out.stdout.split()
    package = Path(package_file).parent
    # a wheel: warpmedyan/kernels/; an editable install or source tree: kernels/ beside warpmedyan/
    assert Path(kernel_file).parent in {package / "kernels", package.parent / "kernels"}
