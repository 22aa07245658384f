"""``offboard fly`` against real ArduCopter SITL (``make test-ardupilot``; see
``tests/ardupilot_sitl.py`` for how the binary is found, and the README for the figures).

One SITL process boots per module (about 42 s until its EKF has a position) and every
test flies it from the ground and lands it again; the order below matters (the first
test starts the companion before the autopilot boots). SITL runs in real time.

Thresholds (issue 9): the 0.5 g circle with ``--configure`` within 0.08 m RMSE per
horizontal axis, the 1 g circle within 0.12 m; with ArduPilot's default parameters
(only GUID_OPTIONS = 8 set beforehand) the 0.5 g circle flown without a crash; never a
ground contact faster than 1 m/s before the landing; the 2 g circle refused before arming.
"""

from __future__ import annotations

import asyncio
import csv
import json
import math
import socket
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

import pytest
from pymavlink import mavutil

from offboard.companion.app import FlyArgs, fly, free_tcp_port, free_udp_port
from offboard.companion.flight import unexpected_steps
from offboard.mavlink import open_link
from offboard.mission.upload import upload_file
from tests.ardupilot_sitl import ArduPilotSitl, ground_hits, hit_speed_m_s
from tests.plant_process import (
    PLANT_LOCKSTEP_S,
    ROUNDED_S,
    SITL_TELEMETRY_TIMEOUT_S,
    _run,
    assert_done,
    check_stopped_before_lift_off,
    check_taken_over_and_resumed,
    horizontal_rmse_m,
    press_ctrl_c,
    when_logged,
)
from tests.serial_relay import SerialRelay

pytestmark = pytest.mark.ardupilot_sitl

PROFILES = Path(__file__).resolve().parents[1] / "mission_profiles" / "ardupilot_sitl"
DATA = Path(__file__).resolve().parent / "data"
FLIGHT_TIMEOUT_S = 240.0
REAL_RMSE: dict[tuple[str, bool], dict] = {}
"""Horizontal RMSE of each real-SITL flight by (profile, --configure), for the comparison
with the bundled plant at the end of the module."""
PLANT_ARGS = ("--flavor", "ardupilot", "--vehicle", "arducopter_sitl_quad",
              "--ekf-delay-s", "2", "--param", "GUID_OPTIONS=8",
              # ArduCopter SITL reports MOT_THST_HOVER 0.39 although its quad hovers at
              # 0.3645 (measured; MOT_HOVER_LEARN did not move it in 6 min of flight)
              "--param", "MOT_THST_HOVER=0.39")


@pytest.fixture(scope="module")
def sitl_process(tmp_path_factory):
    """The module's SITL, not started: the first test starts it after the companion."""
    s = ArduPilotSitl(tmp_path_factory.mktemp("arducopter"))
    yield s
    s.stop()


@pytest.fixture
def sitl(sitl_process):
    """The module's SITL, running (started here when the first test did not run), the
    vehicle disarmed on the ground with ArduPilot's defaults (but TEST_PARAMS)."""
    if sitl_process.proc is None:
        sitl_process.start()
    else:
        _on_the_ground_at_defaults(sitl_process)
    return sitl_process


def _fly(sitl: ArduPilotSitl, profile: str, tmp_path: Path, log: list[str], **kw) -> dict:
    args = FlyArgs(sitl.url, str(PROFILES / f"{profile}.toml"), log_dir=str(tmp_path / "logs"),
                   **{"telemetry_timeout_s": SITL_TELEMETRY_TIMEOUT_S, **kw})
    return _run(fly(args, log=log.append), FLIGHT_TIMEOUT_S)  # (checks transitions)


async def _in_track(sitl: ArduPilotSitl, tmp_path: Path, after_s: float | Callable,
                    marker: str = "phase track") -> asyncio.Task:
    """``offboard fly`` of the 0.5 g circle with --configure, ``after_s`` (or
    ``after_s(line)``) after the log line with ``marker`` (default: into TRACK)."""
    log: list[str] = []
    task = asyncio.create_task(fly(FlyArgs(
        sitl.url, str(PROFILES / "circle_05g.toml"), log_dir=str(tmp_path / "logs"),
        configure=True, restore_params=True, telemetry_timeout_s=SITL_TELEMETRY_TIMEOUT_S),
        log=log.append))
    while not (seen := [line for line in log if marker in line]):
        assert not task.done(), task.result()
        await asyncio.sleep(0.05)
    await asyncio.sleep(after_s(seen[0]) if callable(after_s) else after_s)
    return task


def _into_transfer(line: str) -> float:
    """From "take-off: climb C s, transfer T s ...": half a second into the transfer (the
    circle's start is its radius from the take-off: a transfer of a few seconds)."""
    return float(line.split("climb ")[1].split()[0]) + 0.5


def _no_hard_ground_contact(sitl: ArduPilotSitl, summary: dict) -> None:
    hits = [h for h in ground_hits(summary["tlog"], sitl.output()) if hit_speed_m_s(h) > 1.0]
    assert not hits, f"ground contact above 1 m/s: {hits}"


def _report(name: str, summary: dict) -> None:
    rmse = summary.get("rmse_m", {})
    print(f"\n{name}: result {summary.get('result')} rmse x/y/z "
          + "/".join(f"{rmse.get(a, math.nan):.3f}" for a in "xyz")
          + f" setpoint rate {summary.get('setpoint_rate_hz', 0):.0f} Hz, params changed "
          f"{[c['name'] for c in summary.get('params_changed', [])]}")


def test_started_before_boot_flies_the_half_g_circle_on_default_parameters(sitl_process,
                                                                          tmp_path):
    # GIVEN the companion started before the autopilot (its TCP port not yet open), and
    # ArduPilot's defaults but GUID_OPTIONS = 8 (angle boost on, rate shaping on)
    log: list[str] = []

    async def scenario():
        task = asyncio.create_task(fly(FlyArgs(
            sitl_process.url, str(PROFILES / "circle_05g.toml"), log_dir=str(tmp_path / "logs"),
            telemetry_timeout_s=SITL_TELEMETRY_TIMEOUT_S), log=log.append))
        await asyncio.sleep(2.0)
        sitl_process.start()  # WHEN the autopilot boots
        return await asyncio.wait_for(task, FLIGHT_TIMEOUT_S)

    s = asyncio.run(scenario())
    _report("0.5 g circle, default parameters", s)
    REAL_RMSE[("circle_05g", False)] = s.get("rmse_m")
    # THEN the companion waited (for the TCP port, then the estimator), saying for what
    assert any("retrying every 1 s" in line for line in log)
    assert any("waiting for the autopilot:" in line and "LOCAL_POSITION_NED" in line
               for line in log)
    # AND flew the circle stable: completed, nothing changed, no crash
    assert_done(s)
    assert s["params_changed"] == []
    assert s["max_error_m"] < 2.0
    _no_hard_ground_contact(sitl_process, s)


def test_half_g_circle_with_configure_within_8_cm(sitl, tmp_path):
    s = _fly(sitl, "circle_05g", tmp_path, [], configure=True, restore_params=True)
    _report("0.5 g circle, --configure", s)
    REAL_RMSE[("circle_05g", True)] = s.get("rmse_m")
    assert_done(s)
    assert {c["name"] for c in s["params_changed"]} == {
        "GUID_TIMEOUT", "ATC_ANGLE_BOOST", "ATC_ACCEL_R_MAX", "ATC_ACCEL_P_MAX"}
    assert s["params_restored"] is True
    assert s["rmse_m"]["x"] <= 0.08 and s["rmse_m"]["y"] <= 0.08
    _no_hard_ground_contact(sitl, s)


def test_half_g_circle_over_a_serial_line_at_921600_baud(tmp_path):
    # GIVEN ArduCopter SITL's serial 1 (SERIAL1_BAUD 921) on one end of a serial line that
    #       carries 921600 baud (tests/serial_relay.py: two pty pairs and a relay at baud /
    #       10 bytes per second), the companion on the other end as on a Raspberry Pi's
    #       UART (a SITL of its own: the module's has serial 1 on TCP)
    log: list[str] = []
    with SerialRelay(921600) as line:
        sitl = ArduPilotSitl(tmp_path / "sitl", params={"SERIAL1_PROTOCOL": 2,
                                                        "SERIAL1_BAUD": 921},
                             serial1=f"{line.a}:921600")
        try:
            sitl.start()
            # WHEN the companion flies the 0.5 g circle over it with --configure
            s = _run(fly(FlyArgs(
                f"serial://{line.b}:921600", str(PROFILES / "circle_05g.toml"),
                log_dir=str(tmp_path / "logs"), configure=True, restore_params=True,
                telemetry_timeout_s=SITL_TELEMETRY_TIMEOUT_S), log=log.append),
                FLIGHT_TIMEOUT_S)
        finally:
            sitl.stop()
    _report("0.5 g circle over a 921600 baud serial line", s)
    # THEN the link budget fits every stream at 250 Hz, and it flies as over TCP
    assert any("serial link at 921600 baud: streams at 250 Hz" in x for x in log), log
    assert_done(s)
    assert s["rmse_m"]["x"] <= 0.08 and s["rmse_m"]["y"] <= 0.08
    assert s["setpoint_rate_hz"] > 150.0


def test_one_g_circle_with_configure_within_12_cm(sitl, tmp_path):
    s = _fly(sitl, "circle_1g", tmp_path, [], configure=True, restore_params=True)
    _report("1 g circle, --configure", s)
    REAL_RMSE[("circle_1g", True)] = s.get("rmse_m")
    assert_done(s)
    assert s["rmse_m"]["x"] <= 0.12 and s["rmse_m"]["y"] <= 0.12
    _no_hard_ground_contact(sitl, s)


def test_two_g_circle_refused_before_arming(sitl, tmp_path):
    # GIVEN a 2 g circle at 14.3 m/s: with the quad's drag it needs 2.47 g of thrust,
    # more than 0.9 x 1 / MOT_THST_HOVER (0.39) = 2.31 g
    s = _fly(sitl, "circle_2g", tmp_path, [], configure=True, restore_params=True)
    assert s["result"] == "failed"
    assert "thrust-to-weight needed" in s["error"] and "short by" in s["error"]
    assert not any(p == "arm" for _, p, _ in s["transitions"])


def test_two_g_circle_without_a_drag_is_flown_slower_with_the_drag_measured(sitl, tmp_path):
    # GIVEN the 2 g circle (R 10.2 m, 14.3 m/s) with the quad's 3 kg in [airframe] but no
    #       drag, as a user who never measured it would give it (held out: as landed
    #       before the guard and this check, thrust saturated in 72 % of the track and the
    #       vehicle hit the ground at 4.1 m/s)
    text = (PROFILES / "circle_2g.toml").read_text()
    profile = tmp_path / "circle_2g_no_drag.toml"
    profile.write_text("".join(line for line in text.splitlines(keepends=True)
                               if not line.startswith(("linear_drag_n_s_m",
                                                       "drag_coefficient_n_s2_m2"))))
    log: list[str] = []
    args = FlyArgs(sitl.url, str(profile), log_dir=str(tmp_path / "logs"), configure=True,
                   restore_params=True, telemetry_timeout_s=SITL_TELEMETRY_TIMEOUT_S)
    s = _run(fly(args, log=log.append), FLIGHT_TIMEOUT_S)
    _report("2 g circle, no drag given", s)
    print(f"drag {s.get('drag')}, track x {s.get('track_speed_factor')}")
    # THEN CHECKS assumed a conservative drag, the take-off transfer measured SITL's drag
    #      (0.849 v + 0.0768 v^2 N: 5.5 N at 4.6 m/s), the track was flown slower along
    #      the same circle (measured Dec 21: 1.12 x, 12.8 m/s), and it landed softly
    assert any("feasibility: assumed drag" in line for line in log)
    assert_done(s)
    assert "measured drag" in s["drag"], s["drag"]
    detail = s["drag"].split("(")[1]
    drag_n, speed = float(detail.split(" N at ")[0]), float(detail.split(" at ")[1].split()[0])
    assert 0.7 < drag_n / (0.849 * speed + 0.0768 * speed**2) < 1.3, s["drag"]
    assert 1.05 < s["track_speed_factor"] < 1.4, s["track_speed_factor"]
    assert s["rmse_m"]["x"] <= 0.15 and s["rmse_m"]["y"] <= 0.15
    _no_hard_ground_contact(sitl, s)


def test_pilot_mode_change_yields(sitl, tmp_path):
    # GIVEN a flight in TRACK
    async def scenario():
        task = await _in_track(sitl, tmp_path, 3.0)
        # WHEN the pilot switches to BRAKE from a ground station on serial 1 (a mode that
        # holds without sticks: SITL's throttle channel rests low, so LOITER descends)
        await asyncio.to_thread(_gcs_set_mode, sitl.gcs_port, 17)
        return await asyncio.wait_for(task, 60.0)

    s = asyncio.run(scenario())
    # THEN the companion stops streaming and yields; ArduPilot's BRAKE keeps the vehicle in
    # the air (braking from 7 m/s it drifts up to 1.5 m in altitude: measured)
    assert s["result"] == "yielded", s.get("error")
    with _gcs(sitl.gcs_port) as gcs:
        z0 = _altitude(gcs)
        time.sleep(3.0)
        assert abs(_altitude(gcs) - z0) < 3.0 and _altitude(gcs) > 5.0
        _land_and_wait(gcs)
        _restore_defaults(gcs)
    assert s["params_restored"] is False  # still armed (BRAKE) when the companion left
    _no_hard_ground_contact(sitl, s)


def _pilot_takes_off(port: int, height_m: float) -> None:
    """The pilot, from a ground station on serial 1: GUIDED, arm (retried while ArduPilot's
    pre-arm checks still fail after the last flight), take off to ``height_m``, BRAKE."""
    with _gcs(port) as m:
        result, _ = _command(m, 1, 176, (1, 4))  # GUIDED
        assert result == 0, f"GUIDED: MAV_RESULT {result}"
        deadline = time.monotonic() + 30.0
        while (result := _command(m, 1, 400, (1,))[0]) != 0:  # arm
            assert time.monotonic() < deadline, f"arm: MAV_RESULT {result}"
            time.sleep(1.0)
        result, _ = _command(m, 1, 22, (0, 0, 0, 0, 0, 0, height_m))  # NAV_TAKEOFF
        assert result == 0, f"NAV_TAKEOFF: MAV_RESULT {result}"
        deadline = time.monotonic() + 30.0
        while _altitude(m) < height_m - 0.5:
            assert time.monotonic() < deadline, "the pilot's take-off did not climb"
    _gcs_set_mode(port, 17)  # BRAKE: holds without sticks (SITL's throttle rests low)


def test_the_pilot_engages_takes_over_and_resumes(sitl, tmp_path):
    # GIVEN `offboard fly --pilot-engaged` on the 0.5 g circle, started with the vehicle
    #       on the ground: it waits in ENGAGE and streams nothing (ArduPilot)
    log: list[str] = []

    async def scenario():
        task = asyncio.create_task(fly(FlyArgs(
            sitl.url, str(PROFILES / "circle_05g.toml"), log_dir=str(tmp_path / "logs"),
            configure=True, restore_params=True, pilot_engaged=True,
            telemetry_timeout_s=SITL_TELEMETRY_TIMEOUT_S), log=log.append))
        await when_logged(log, "phase engage", 60.0, task)
        # WHEN the pilot takes off in GUIDED from a ground station and holds in BRAKE,
        await asyncio.to_thread(_pilot_takes_off, sitl.gcs_port, 10.0)
        # ... switches to GUIDED, in the track switches to BRAKE for 2 s and back
        await asyncio.to_thread(_gcs_set_mode, sitl.gcs_port, 4)
        await when_logged(log, "phase track", 60.0, task)
        await asyncio.sleep(3.0)
        await asyncio.to_thread(_gcs_set_mode, sitl.gcs_port, 17)
        await when_logged(log, "the pilot has it", 5.0, task)
        await asyncio.sleep(2.0)
        await asyncio.to_thread(_gcs_set_mode, sitl.gcs_port, 4)
        return await asyncio.wait_for(task, FLIGHT_TIMEOUT_S)

    s = _run(scenario(), FLIGHT_TIMEOUT_S + 120.0)
    _report("pilot-engaged 0.5 g circle, taken over and resumed", s)
    print("; ".join(f"{p}: {w}" for _, p, w in s["transitions"]))
    # THEN the flight went ENGAGE, TRANSFER, TRACK, back to ENGAGE at the switch away,
    #      TRANSFER and TRACK again from where the track was left, the final hover and DONE
    #      in ArduPilot's LOITER, tracking as a companion-started flight does (0.08 m)
    check_taken_over_and_resumed(s, 0.08)
    with _gcs(sitl.gcs_port) as m:
        # ... handed back in LOITER (5), which the pilot flies (SITL's throttle, low, sinks
        #     it) and lands
        deadline = time.monotonic() + 5.0
        while (hb := m.recv_match(type="HEARTBEAT", blocking=True, timeout=1)) is None \
                or hb.get_srcComponent() != 1:
            assert time.monotonic() < deadline, "no HEARTBEAT from ArduPilot"
        assert hb.custom_mode == 5, hb
        _land_and_wait(m)
        _restore_defaults(m)
    _no_hard_ground_contact(sitl, s)


@pytest.mark.parametrize(("marker", "after_s"), [("take-off: climb", 1.5),
                                               ("take-off: climb", _into_transfer),
                                               ("phase track", 2.0),
                                               ("phase hover", 0.5)],
                         ids=["take-off climb", "transfer", "track", "final hover"])
def test_ctrl_c_brakes_hovers_and_lands(sitl, tmp_path, marker, after_s):
    # GIVEN the 0.5 g circle on real ArduPilot: climbing (1.5 s into the take-off's 4.3 s
    # climb to 10 m), in its transfer to the circle's start, at 7 m/s on the circle, or in
    # the final hover
    async def scenario():
        task = await _in_track(sitl, tmp_path, after_s, marker)
        # WHEN the operator presses Ctrl-C once
        return await press_ctrl_c(task)

    pressed, s = asyncio.run(asyncio.wait_for(scenario(), FLIGHT_TIMEOUT_S))
    assert not unexpected_steps(s["transitions"]), s["transitions"]
    phases = [p for _, p, _ in s["transitions"]]
    # THEN within 0.5 s the leg ends and the vehicle brakes to rest from where it is,
    # hovers, and ArduPilot lands it: DONE, no hard ground contact
    assert_done(s)
    assert phases[-3:] == ["hover", "land", "done"]
    stop = next((t, p, w) for t, p, w in s["transitions"] if t >= pressed - ROUNDED_S)
    assert stop[2].startswith("operator stop: braking from"), stop
    before = [p for t, p, _ in s["transitions"] if t < pressed][-1]
    assert before == {"phase track": "track", "phase hover": "hover"}.get(marker, "takeoff")
    assert stop[0] - pressed < 0.5, stop[0] - pressed
    _no_hard_ground_contact(sitl, s)  # (landed and disarmed: --restore-params restored)


@pytest.mark.parametrize(("marker", "after_s"), [("phase checks", 0.2),
                                               ("phase prime", 0.3),
                                               ("phase arm", 0.0)],
                         ids=["checks", "prime", "arm"])
def test_ctrl_c_before_lift_off_ends_the_flight_disarmed(sitl, tmp_path, marker, after_s):
    # GIVEN `offboard fly --configure` on real ArduPilot, in CHECKS (its EKF, parameters
    #       read and written), in PRIME (idle setpoints, disarmed) or just after the ARM
    #       command (GUIDED set in PRIME, before arming)
    async def scenario():
        # WHEN the operator presses Ctrl-C once
        return await press_ctrl_c(await _in_track(sitl, tmp_path, after_s, marker))

    pressed, s = asyncio.run(asyncio.wait_for(scenario(), FLIGHT_TIMEOUT_S))
    # THEN the flight ends ABORTED within 0.5 s (1.5 s after ARM), nothing took off, the
    # autopilot is disarmed and --configure's parameters are back
    check_stopped_before_lift_off(s, pressed, after_arm=marker == "phase arm")
    with _gcs(sitl.gcs_port) as m:
        assert not _armed(m)


def test_ground_station_through_ardupilot_pauses_continues_and_returns(sitl, tmp_path):
    # GIVEN the 0.5 g circle (7 m/s) on real ArduPilot, in TRACK, and a ground station on
    #       ArduPilot's serial 1 (not connected to the companion: ArduPilot routes what it
    #       addresses to component 191 to the companion's link, and the answers back)
    async def scenario():
        task = await _in_track(sitl, tmp_path, 3.0)
        t_pause = time.monotonic()
        pause = await asyncio.to_thread(_gcs_command, sitl.gcs_port, 193, 0.0)
        await asyncio.sleep(2.6 + 3.0)  # the stop (35/16 x 7 / 6 = 2.55 s), then held
        t_continue = time.monotonic()
        cont = await asyncio.to_thread(_gcs_command, sitl.gcs_port, 193, 1.0)
        await asyncio.sleep(4.0)
        rtl = await asyncio.to_thread(_gcs_command, sitl.gcs_port, 20, 0.0)
        return (pause, cont, rtl), (t_pause, t_continue), await task

    answers, (t_pause, t_continue), s = asyncio.run(
        asyncio.wait_for(scenario(), FLIGHT_TIMEOUT_S))
    # THEN each is acknowledged ACCEPTED by the companion with a STATUSTEXT
    for result, texts in answers:
        assert result == 0 and texts, answers
    assert_done(s)
    assert any(w.startswith("return to launch") for _, _, w in s["transitions"])
    with open(s["trace"]) as f:
        rows = [{k: (v if k == "phase" else float(v)) for k, v in r.items()}
                for r in csv.DictReader(f)]
    # paused: the reference held still and the vehicle came to rest on the circle
    held = [r for r in rows if t_pause + 2.7 < r["t_s"] < t_continue]
    assert len(held) > 300
    assert max(math.hypot(r["ref_vx_m_s"], r["ref_vy_m_s"]) for r in held) < 1e-6
    assert math.hypot(held[-1]["vx_m_s"], held[-1]["vy_m_s"]) < 0.3, held[-1]
    # returned: the last hover (before ArduPilot's LAND) is over the launch point, where
    # the first take-off row was
    first, last = rows[0], rows[-1]
    assert math.hypot(last["x_m"] - first["x_m"], last["y_m"] - first["y_m"]) < 0.5
    _no_hard_ground_contact(sitl, s)


def test_check_reports_without_arming_or_writing(sitl, tmp_path):
    # GIVEN real ArduPilot with its defaults but GUID_OPTIONS 8 (as the user set it)
    # WHEN `offboard check --configure` runs against it
    from offboard.cli import main as offboard_main

    out = tmp_path / "check.json"
    code = offboard_main(["check", "--connect", sitl.url, "--profile",
                          str(PROFILES / "circle_05g.toml"), "--configure",
                          "--log-dir", str(tmp_path / "logs"), "--json", str(out)])
    s = json.loads(out.read_text())
    # THEN it passes (exit 0) listing what --configure would set, never arms, and the
    # parameters are as they were
    assert code == 0 and s["result"] == "checked", s
    assert {c["name"] for c in s["params_to_change"]} == set(ARDUPILOT_DEFAULTS)
    assert "arm" not in [p for _, p, _ in s["transitions"]]
    with _gcs(sitl.gcs_port) as gcs:
        for name, value in {**ARDUPILOT_DEFAULTS, "GUID_OPTIONS": 8.0}.items():
            gcs.mav.param_request_read_send(1, 1, name.encode(), -1)
            v = gcs.recv_match(type="PARAM_VALUE", blocking=True, timeout=5)
            assert v is not None and v.param_id == name and v.param_value == value, (name, v)


def test_companion_lost_guided_timeout_levels_and_holds(sitl, tmp_path):
    # GIVEN a flight in TRACK with --configure (GUID_TIMEOUT 0.3 s; with the default 3 s
    # ArduPilot flies the last roll-rate setpoint for 3 s: measured, it rolled past 90 deg
    # and hit the ground at 11 m/s; the companion warns about that default)
    async def scenario():
        task = await _in_track(sitl, tmp_path, 2.0)
        # WHEN the companion dies (no hold, no land: its setpoints just stop)
        task.cancel()
        with pytest.raises(asyncio.CancelledError):
            await task

    asyncio.run(scenario())
    # THEN after GUID_TIMEOUT ArduPilot levels, zeroes the rates and holds its altitude on
    # its own (mode_guided.cpp): still GUIDED, airborne, not falling, the parameters left
    # as they are (restoring GUID_TIMEOUT 3 s in flight would be the hazard above)
    with _gcs(sitl.gcs_port) as gcs:
        time.sleep(1.0)
        z0 = _altitude(gcs)
        time.sleep(3.0)
        att = _fresh(gcs, "ATTITUDE")
        assert abs(math.degrees(att.roll)) < 10 and abs(math.degrees(att.pitch)) < 10
        assert abs(_altitude(gcs) - z0) < 1.5 and _altitude(gcs) > 3.0
        _land_and_wait(gcs)
        _restore_defaults(gcs)


# cmac_desk.plan was planned "at the desk": its home is 84 m north and 70 m east of
# ArduCopter SITL's default location (CMAC, -35.363261 149.165230, 584 m AMSL), where the
# vehicle stands and its EKF sets its origin. Its waypoints, 10 m above home, as the
# vehicle must fly them relative to that origin, by hand: at 35.3633 S one degree of
# latitude is 110947.2 m and one of longitude 90882.9 m (WGS84 meridian and parallel radii
# there: 6356809 m, 6385300 m x cos 35.3633); 0.0001803 deg lat = 20.00 m, 0.0002201 deg
# lon = 20.00 m. The take-off item (no position) climbs at ArduPilot's home, which moves
# to wherever the vehicle was last armed (an earlier test's landing spot): not checked.
CMAC = (-35.363261, 149.165230)
CMAC_DESK_NED_M = [(20.00, 0.0, -10.0), (20.00, 20.00, -10.0), (0.0, 20.00, -10.0)]


def test_uploaded_plan_is_flown_where_it_is_on_the_map(sitl, tmp_path):
    # GIVEN the companion on real ArduPilot, waiting for an upload on its ground-station
    # link, and a QGC .plan whose planned home is 108 m from the vehicle
    gcs_port = free_udp_port()
    log: list[str] = []

    async def scenario():
        args = FlyArgs(sitl.url, str(PROFILES / "circle_05g.toml"),
                       log_dir=str(tmp_path / "logs"), configure=True, restore_params=True,
                       await_upload=True, start_on_upload=True,
                       telemetry_timeout_s=SITL_TELEMETRY_TIMEOUT_S,
                       gcs_connect=f"udpin://127.0.0.1:{gcs_port}", upload_timeout_s=60.0)
        task = asyncio.create_task(fly(args, log=log.append))
        while not any("vehicle origin at " in line for line in log):
            assert not task.done(), task.result()
            await asyncio.sleep(0.1)
        # WHEN a ground station uploads it (accepted) and the companion flies it at once
        result = await upload_file(f"udpout://127.0.0.1:{gcs_port}", DATA / "cmac_desk.plan")
        assert result.ok, result
        return await task

    s = asyncio.run(asyncio.wait_for(scenario(), FLIGHT_TIMEOUT_S))
    _report("uploaded .plan", s)
    assert_done(s, log[-5:])
    # THEN the companion used ArduPilot's own origin (CMAC) and the vehicle passed within
    # 0.5 m of every waypoint at its place on the map (the plan's home would put them
    # 64-84 m south-west)
    origin = next(line for line in log if "vehicle origin at " in line).split()[3:5]
    assert [float(x) for x in origin] == pytest.approx(CMAC, abs=1e-6)
    with open(s["trace"]) as f:
        pos = [(float(r["x_m"]), float(r["y_m"]), float(r["z_m"])) for r in csv.DictReader(f)]
    for w in CMAC_DESK_NED_M:
        miss = min(math.dist(w, p) for p in pos)
        assert miss < 0.5, (w, miss)
    _no_hard_ground_contact(sitl, s)


def test_the_mission_uploaded_to_arducopter_is_read_and_flown(sitl, tmp_path):
    # GIVEN the held-out .plan uploaded to ArduCopter itself (component 1) by a ground
    #       station on its serial 1, as Mission Planner or QGroundControl upload
    from offboard.mission.upload import MissionClient

    gcs_url = f"tcp://127.0.0.1:{sitl.gcs_port}"
    log: list[str] = []

    async def scenario():
        deadline = time.monotonic() + 60.0
        while not (result := await upload_file(gcs_url, DATA / "cmac_desk.plan",
                                               target_component=1)).ok:
            # (just booted, ArduPilot answers MAV_MISSION_NO_SPACE until its mission
            # storage is up: a ground station tries again)
            assert time.monotonic() < deadline, result
            await asyncio.sleep(1.0)
        # WHEN the companion starts with --mission-from-autopilot
        s = await fly(FlyArgs(sitl.url, str(PROFILES / "circle_05g.toml"),
                              log_dir=str(tmp_path / "logs"), configure=True,
                              restore_params=True, mission_from_autopilot=True,
                              telemetry_timeout_s=SITL_TELEMETRY_TIMEOUT_S), log=log.append)
        link = await open_link(gcs_url)
        try:
            after = await MissionClient(link, 1, 1).download()
        finally:
            link.close()
        return s, after

    s, after = asyncio.run(asyncio.wait_for(scenario(), FLIGHT_TIMEOUT_S))
    _report("the autopilot's own mission", s)
    # THEN it read the mission over its own link, flew it as one trajectory within 0.5 m
    #      of every waypoint at its place on the map, and ArduCopter's mission is unchanged
    #      (but item 0, the home ArduPilot keeps there)
    assert_done(s, log[-5:])
    assert any("the autopilot's mission:" in line for line in log), log
    with open(s["trace"]) as f:
        pos = [(float(r["x_m"]), float(r["y_m"]), float(r["z_m"])) for r in csv.DictReader(f)]
    for w in CMAC_DESK_NED_M:
        miss = min(math.dist(w, p) for p in pos)
        assert miss < 0.5, (w, miss)
    from offboard.mission.plan_import import load_mission_file
    sent = load_mission_file(DATA / "cmac_desk.plan").items
    assert [(i.command, i.x, i.y, i.z) for i in after[1:]] == [
        (i.command, i.x, i.y, i.z) for i in sent[1:]]
    _no_hard_ground_contact(sitl, s)


# The plant's model of this quad (PLANT_ARGS) with what ArduCopter SITL's estimate
# delivers (the profiles' [sensors]: EKF3's velocity reads 0.8 % above the rate of its
# position, identified by tools/estimator_consistency.py from the velocity/position
# consistency of real flights, not from their RMSE). Measured Dec 15: plant 0.027/0.026
# (0.5 g), 0.038/0.039 m (1 g); real SITL 0.022-0.023/0.030-0.031, 0.041/0.048 m.
@pytest.mark.parametrize(("profile", "configure"), [("circle_05g", False),
                                                   ("circle_05g", True),
                                                   ("circle_1g", True)])
def test_bundled_plant_agrees_with_real_sitl(sitl, tmp_path, profile, configure):
    # GIVEN the same flight on real SITL (flown above, or now) and on sitl-plant's model of
    # that quad with ArduPilot's inner loop (tests run in file order)
    real = REAL_RMSE.get((profile, configure))
    if real is None:
        real = _fly(sitl, profile, tmp_path / "real", [], configure=configure,
                    restore_params=True)["rmse_m"]
    port = free_tcp_port()
    plant = subprocess.Popen(
        [sys.executable, "-m", "sitl_plant.cli", *PLANT_ARGS, "--status-period", "0",
         "--lockstep", f"{PLANT_LOCKSTEP_S:g}",
         "--profile", str(PROFILES / f"{profile}.toml"),
         "--mavlink", f"tcpin://127.0.0.1:{port}"],
        stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    try:
        args = FlyArgs(f"tcp://127.0.0.1:{port}", str(PROFILES / f"{profile}.toml"),
                       log_dir=str(tmp_path / "plant"), configure=configure,
                       startup_timeout_s=30.0)
        s = asyncio.run(asyncio.wait_for(fly(args, log=lambda _line: None), FLIGHT_TIMEOUT_S))
    finally:
        plant.terminate()
        plant.wait(10)
    assert_done(s)
    ratios = {a: s["rmse_m"][a] / real[a] for a in "xy"}
    # one flight on each side: the horizontal RMSE (both axes, the same circle a quarter
    # lap apart) carries less of each flight's own spread than either axis alone
    ratio = horizontal_rmse_m(s["rmse_m"]) / horizontal_rmse_m(real)
    print(f"\n{profile} configure={configure}: real SITL rmse x/y {real['x']:.3f}/"
          f"{real['y']:.3f}, plant {s['rmse_m']['x']:.3f}/{s['rmse_m']['y']:.3f}, ratio x/y "
          f"{ratios['x']:.2f}/{ratios['y']:.2f}, horizontal {ratio:.2f}")
    # THEN the plant's horizontal tracking error is within 1.5 x of the real autopilot's,
    # either way
    assert 1 / 1.5 <= ratio <= 1.5, (ratio, ratios)


# -- the pilot's ground station (serial 1) ------------------------------------------------

class _gcs:
    """A ground station on ArduPilot's serial 1 (system 255, component 190), as the pilot.

    It leaves gracefully: a close with unread data in its receive buffer would send ArduPilot
    a TCP reset, and ArduPilot's SITL UART then drops what it had not yet read of ours (a
    command sent just before the close can be lost that way)."""

    def __init__(self, port: int) -> None:
        self.port = port

    def __enter__(self):
        self.m = mavutil.mavlink_connection(f"tcp:127.0.0.1:{self.port}", source_system=255,
                                            source_component=190)
        assert self.m.wait_heartbeat(timeout=10) is not None
        for msg_id, hz in ((30, 10), (33, 10)):  # ATTITUDE, GLOBAL_POSITION_INT
            self.m.mav.command_long_send(1, 1, 511, 0, msg_id, 1e6 / hz, 0, 0, 0, 0, 0)
        return self.m

    def __exit__(self, *exc) -> None:
        sock = self.m.port
        try:
            sock.shutdown(socket.SHUT_WR)  # our FIN after everything we sent
            sock.settimeout(0.2)
            deadline = time.monotonic() + 2.0
            while time.monotonic() < deadline and sock.recv(65536):
                pass  # read to ArduPilot's end of stream, so nothing is left unread
        except OSError:
            pass
        self.m.close()


def _command(m, component: int, command: int, params: tuple[float, ...], attempts: int = 3,
             wait_s: float = 2.0) -> tuple[int, list[str]]:
    """COMMAND_LONG to 1/``component`` as the MAVLink command protocol sends it (retried
    with the confirmation field counting up while no ACK comes); the COMMAND_ACK result for
    this command and the STATUSTEXTs from that component meanwhile."""
    params = (*params, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)[:7]
    texts: list[str] = []
    for confirmation in range(attempts):
        m.mav.command_long_send(1, component, command, confirmation, *params)
        deadline = time.monotonic() + wait_s
        while time.monotonic() < deadline:
            msg = m.recv_match(type=["COMMAND_ACK", "STATUSTEXT"], blocking=True, timeout=0.5)
            if msg is None or msg.get_srcSystem() != 1 or msg.get_srcComponent() != component:
                continue
            if msg.get_type() == "STATUSTEXT":
                texts.append(msg.text)
            elif msg.command == command:
                return msg.result, texts
    pytest.fail(f"no COMMAND_ACK for command {command} from 1/{component} after {attempts} "
                f"attempts {wait_s:g} s apart")


def _gcs_set_mode(port: int, custom_mode: int) -> None:
    """MAV_CMD_DO_SET_MODE, accepted, and the autopilot's HEARTBEAT showing the mode."""
    with _gcs(port) as m:
        result, _ = _command(m, 1, 176, (1, custom_mode))
        assert result == 0, f"DO_SET_MODE {custom_mode}: MAV_RESULT {result}"
        deadline = time.monotonic() + 5.0
        while time.monotonic() < deadline:
            hb = m.recv_match(type="HEARTBEAT", blocking=True, timeout=1)
            if hb is not None and hb.get_srcComponent() == 1 and hb.custom_mode == custom_mode:
                return
        pytest.fail(f"ArduPilot accepted mode {custom_mode} but its HEARTBEAT does not show it")


def _gcs_command(port: int, command: int, param1: float) -> tuple[int, list[str]]:
    """COMMAND_LONG from the ground station to the companion (1/191), through ArduPilot;
    the companion's COMMAND_ACK result and its STATUSTEXTs."""
    with _gcs(port) as m:
        return _command(m, 191, command, (param1,))


def _armed(m) -> bool:
    while True:
        hb = m.recv_match(type="HEARTBEAT", blocking=True, timeout=5)
        assert hb is not None, "no HEARTBEAT from ArduPilot"
        if hb.get_srcComponent() == 1:
            return bool(hb.base_mode & mavutil.mavlink.MAV_MODE_FLAG_SAFETY_ARMED)


def _on_the_ground_at_defaults(sitl: ArduPilotSitl) -> None:
    """Undo what an earlier test may have left when it failed mid-flight (armed, in the
    air, parameters as --configure set them), so that no test depends on another passing."""
    if sitl.proc.poll() is not None:
        pytest.fail(f"ArduPilot SITL exited (rc {sitl.proc.returncode}): "
                    f"{sitl.output()[-2000:]}")
    with _gcs(sitl.gcs_port) as m:
        if _armed(m):
            _land_and_wait(m)
        _restore_defaults(m)


def _fresh(m, kind: str):
    """The newest ``kind`` message: what the socket buffered is drained first (mavutil
    returns messages oldest first), then the next one is waited for."""
    while m.recv_match(type=kind, blocking=False) is not None:
        pass
    msg = m.recv_match(type=kind, blocking=True, timeout=5)
    assert msg is not None, f"no {kind}"
    return msg


def _altitude(m) -> float:
    return _fresh(m, "GLOBAL_POSITION_INT").relative_alt / 1000.0


ARDUPILOT_DEFAULTS = {"GUID_TIMEOUT": 3.0, "ATC_ANGLE_BOOST": 1.0, "ATC_ACCEL_R_MAX": 110000.0,
                      "ATC_ACCEL_P_MAX": 110000.0}
"""What --configure changes, as ArduCopter SITL has it (the summary's params_changed)."""


def _restore_defaults(m) -> None:
    """After a flight that ended armed (--restore-params then refuses, rightly)."""
    for name, value in ARDUPILOT_DEFAULTS.items():
        for _attempt in range(3):  # PARAM_SET is retried while no PARAM_VALUE answers
            m.mav.param_set_send(1, 1, name.encode(), value,
                                 mavutil.mavlink.MAV_PARAM_TYPE_REAL32)
            deadline = time.monotonic() + 2.0
            while time.monotonic() < deadline:
                v = m.recv_match(type="PARAM_VALUE", blocking=True, timeout=0.5)
                if v is not None and v.param_id == name:
                    assert v.param_value == value
                    break
            else:
                continue
            break
        else:
            pytest.fail(f"no PARAM_VALUE for {name}")


def _land_and_wait(m, timeout_s: float = 60.0) -> None:
    result, _ = _command(m, 1, 176, (1, 9))  # LAND
    assert result == 0, f"LAND: MAV_RESULT {result}"
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        hb = m.recv_match(type="HEARTBEAT", blocking=True, timeout=2)
        if hb is not None and hb.get_srcComponent() == 1 and not (
                hb.base_mode & mavutil.mavlink.MAV_MODE_FLAG_SAFETY_ARMED):
            return
    pytest.fail(f"still armed {timeout_s:.0f} s after LAND")
