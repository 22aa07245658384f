"""The wheel, as a user on a Pi gets it: built from the project's own files, installed in a
fresh venv (its dependencies from the package registry, as pip resolves them), and flown
from there, outside the checkout, with a shipped profile named as users name it."""

from __future__ import annotations

import json
import subprocess
import sys
import zipfile
from pathlib import Path

from offboard.companion.app import free_udp_port

ROOT = Path(__file__).resolve().parents[1]


def _run(cmd, timeout_s: float, **kw) -> subprocess.CompletedProcess:
    return subprocess.run(cmd, capture_output=True, text=True, timeout=timeout_s, **kw)


def test_the_wheel_installs_lean_and_flies_a_shipped_profile_by_name(tmp_path):
    # GIVEN the wheel built from this checkout (pip wheel: the project's pyproject.toml)
    built = _run([sys.executable, "-m", "pip", "wheel", "-q", "--no-deps",
                  "--disable-pip-version-check", "-w", str(tmp_path / "dist"), str(ROOT)], 300)
    assert built.returncode == 0, built.stderr[-2000:]
    (wheel,) = (tmp_path / "dist").glob("aneso_offboard-*.whl")
    names = zipfile.ZipFile(wheel).namelist()
    # it carries the default gains, the vehicle presets and the shipped profiles
    assert "offboard/config/defaults/controller.toml" in names
    assert "sitl_plant/vehicles/x390.toml" in names
    assert any(n.endswith("share/aneso-offboard/mission_profiles/hover.toml") for n in names)
    # WHEN it is installed in a fresh venv with what it depends on
    venv = tmp_path / "venv"
    made = _run([sys.executable, "-m", "venv", str(venv)], 120)
    assert made.returncode == 0, made.stderr
    bin_dir = venv / "bin"
    installed = _run([str(bin_dir / "pip"), "install", "-q", "--disable-pip-version-check",
                      str(wheel)], 600)
    assert installed.returncode == 0, installed.stderr[-2000:]
    # THEN the companion's install is lean (no plotting library, no test tools) ...
    listed = _run([str(bin_dir / "pip"), "list", "--format", "json"], 60)
    packages = {p["name"].lower() for p in json.loads(listed.stdout)}
    assert "aneso-offboard" in packages
    assert not packages & {"matplotlib", "pytest", "distributed", "scipy", "optuna"}, packages
    version = _run([str(bin_dir / "offboard"), "--version"], 60, cwd=tmp_path)
    assert version.stdout.startswith("offboard (aneso-offboard) 0."), version
    # ... and its `offboard` flies its `sitl-plant` with `--profile hover`, from a directory
    # that is not the checkout
    port = free_udp_port()
    plant = subprocess.Popen(
        [str(bin_dir / "sitl-plant"), "--flavor", "px4", "--status-period", "0",
         "--mavlink", f"udpin://127.0.0.1:{free_udp_port()}",
         "--mavlink", f"udpout://127.0.0.1:{port}",
         "--param", "MPC_LAND_SPEED=1.5", "--param", "COM_DISARM_LAND=1"],
        cwd=tmp_path, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        flown = _run([str(bin_dir / "offboard"), "fly", "--connect", f"udpin://127.0.0.1:{port}",
                      "--profile", "hover", "--configure", "--startup-timeout-s", "30",
                      "--log-dir", str(tmp_path / "logs"), "--json", str(tmp_path / "s.json")],
                     180, cwd=tmp_path)
    finally:
        plant.terminate()
        plant.wait(10)
    assert flown.returncode == 0, (flown.stdout[-2000:], flown.stderr[-2000:])
    summary = json.loads((tmp_path / "s.json").read_text())
    assert summary["result"] == "done" and summary["profile"] == "hover", summary
    assert max(summary["rmse_m"].values()) < 0.2, summary["rmse_m"]
