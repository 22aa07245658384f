"""Profile sections the application and the plant use: [[faults]], [geofence], [limits]."""

from __future__ import annotations

import subprocess
import sys
import threading

import pytest

from offboard.config.profile import load_profile
from offboard.config.schema import ConfigError

BASE = """
[profile]
name = "p"
[trajectory]
type = "hover"
position_m = [0.0, 0.0, -5.0]
duration_s = 3.0
"""


def test_faults_geofence_limits_load(tmp_path):
    p = tmp_path / "p.toml"
    p.write_text(BASE + """
[[faults]]
kind = "motor"
start_s = 5.0
duration_s = 2.0
motor = 2
efficiency = 0.6
[geofence]
kind = "box"
min_m = [-10.0, -10.0, -20.0]
max_m = [10.0, 10.0, 1.0]
[limits]
max_speed_m_s = 5.0
""")
    prof = load_profile(p)
    assert len(prof.faults) == 1 and prof.faults[0].motor == 2
    assert prof.faults[0].efficiency == pytest.approx(0.6)
    assert prof.geofence.kind == "box" and prof.geofence.check_trajectory(prof.trajectory) is None
    assert prof.limits.max_speed_m_s == 5.0


def test_bad_fault_and_fence_name_the_key(tmp_path):
    p = tmp_path / "bad.toml"
    p.write_text(BASE + "[[faults]]\nkind = \"meteor\"\nstart_s = 1.0\nduration_s = 1.0\n")
    with pytest.raises(ConfigError, match=r"bad.toml: .*faults\[0\]\.kind"):
        load_profile(p)
    p.write_text(BASE + "[geofence]\nkind = \"cylinder\"\nradius_m = 0.5\n")
    with pytest.raises(ConfigError, match=r"geofence.radius_m"):
        load_profile(p)


def test_plant_applies_profile_faults_and_logs_them(tmp_path):
    # GIVEN a profile with a weakened motor from 0.3 s for 0.2 s
    # WHEN sitl-plant runs it for ~1.5 s
    # THEN it prints the scheduled fault and its start and end in simulated time.
    p = tmp_path / "f.toml"
    p.write_text(BASE + "[[faults]]\nkind = \"motor\"\nstart_s = 0.3\nduration_s = 0.2\n"
                 "motor = 1\nefficiency = 0.5\n")
    proc = subprocess.Popen([sys.executable, "-m", "sitl_plant.cli", "--profile", str(p),
                             "--mavlink", "udpin://127.0.0.1:0", "--status-period", "0"],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    lines: list[str] = []
    guard = threading.Timer(60.0, proc.kill)  # only a hung plant meets this bound
    guard.start()
    try:  # bounded by the event (the fault's end), not by a wall-clock window
        for line in proc.stdout:
            lines.append(line)
            if "Fault end" in line or len(lines) > 200:
                break
    finally:
        proc.send_signal(subprocess.signal.SIGINT)
        rest, _ = proc.communicate(timeout=30)
        guard.cancel()
    out = "".join(lines) + rest
    assert "fault scheduled: motor 1 at 50%" in out
    assert "Fault start: motor 1 at 50%" in out and "Fault end" in out
