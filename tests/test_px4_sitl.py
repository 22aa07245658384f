"""``offboard fly`` against real PX4 SITL with PX4's SIH physics (``make test-px4``; see
``tests/px4_sitl.py`` for how the binary is found, and the README for the figures).

One PX4 process per module (about 25 s until EKF2 has a position; restarted fresh only
when an earlier test left it armed or changed). Every test flies it from the ground and
lands it again with PX4's LAND; the order below matters (the first test starts the
companion before PX4 boots, at PX4's defaults; the SIH airframe's rate tune is then
applied as a user's tuning would be). PX4 SITL runs in real time.

Thresholds (issue 15): the 0.5 g circle within 0.03 m RMSE per horizontal axis and the
most aggressive circle PX4 SIH's thrust and drag leave room for (1 g: 6.26 m/s on R 4 m,
77 % of the thrust PX4's hover estimate implies) within 0.06 m, with ``--configure``; with PX4's
defaults (its untuned rate loop on SIH's airframe) every controller flies the circle to
the end without hard ground contact.
"""

from __future__ import annotations

import asyncio
import csv
import json
import math
import subprocess
import sys
import time
from pathlib import Path

import pytest

from offboard.companion.app import FlyArgs, fly, free_udp_port
from offboard.companion.flight import unexpected_steps
from offboard.mission.upload import upload_file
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
from tests.px4_sitl import (
    MAV_MODE_FLAG_SAFETY_ARMED,
    MAV_STATE_CRITICAL,
    PX4_HOLD,
    PX4_OFFBOARD,
    PX4_POSCTL,
    PX4_RTL,
    Px4Gcs,
    Px4Sitl,
    sitl_script,
)

pytestmark = pytest.mark.px4_sitl

PROFILES = Path(__file__).resolve().parents[1] / "mission_profiles" / "px4_sitl"
DATA = Path(__file__).resolve().parent / "data"
FLIGHT_TIMEOUT_S = 200.0
REAL_RMSE: dict[str, dict] = {}
"""Horizontal RMSE of each real-SITL flight by profile, for the comparisons below."""

SIH_RATE_TUNE = {
    # The SIH airframe's rate loop, tuned as a PX4 user tunes it (the user's vehicle set-up,
    # not flight behaviour under test; the first test flies PX4's defaults without it).
    # PX4's defaults (MC_ROLLRATE_P 0.15, I 0.2, D 0.003) are scaled for an x500's control
    # authority; SIH's quad has 58 % of it (113 vs 194 rad/s^2 per unit torque setpoint)
    # and 50 ms motors (SIH_T_TAU): body rates follow a setpoint 84 ms late (measured:
    # 64 ms delay + 25 ms lag), 54 ms with these gains.
    "MC_ROLLRATE_P": 0.3, "MC_PITCHRATE_P": 0.3,
    "MC_ROLLRATE_I": 0.3, "MC_PITCHRATE_I": 0.3,
    "MC_ROLLRATE_D": 0.006, "MC_PITCHRATE_D": 0.006,
}
TEST_PARAMS = {
    # Test convenience, not flight behaviour: PX4's LAND from 10 m descends at 3 m/s down to
    # 4 m (MPC_Z_VEL_MAX_DN, default 1.5; MPC_Z_V_AUTO_DN, the other auto modes' descent,
    # raised with it), slows to 1.2 m/s by 1.5 m (MPC_LAND_ALT1/ALT2, defaults 10/5 m;
    # MPC_LAND_SPEED, default 0.7 m/s: FlightTaskAuto::_prepareLandSetpoints), its
    # land detector triggers in 0.3 s stages (LNDMC_TRIG_TIME, default 1 s) and it disarms
    # 1 s after touch-down (default 2 s): LAND to disarmed measured 9.5 s, not 14.4 s
    # (1.2 m/s and 1 s alone), about 20 landings in `make test-px4`.
    "MPC_Z_VEL_MAX_DN": 3.0, "MPC_Z_V_AUTO_DN": 3.0,
    "MPC_LAND_ALT1": 4.0, "MPC_LAND_ALT2": 1.5, "MPC_LAND_SPEED": 1.2,
    "LNDMC_TRIG_TIME": 0.3, "COM_DISARM_LAND": 1.0,
    # ... and Return flies home at the altitude it is at (10 m) and descends there, where
    # PX4's defaults climb to 30 m first (RTL_DESCEND_ALT 30, RTL_RETURN_ALT 60 within
    # RTL_CONE_ANG's cone): 170 s for the Return test, not about 50 s.
    "RTL_RETURN_ALT": 10.0, "RTL_DESCEND_ALT": 10.0,
}
CONFIGURED = {"COM_OF_LOSS_T": 1.0}
"""What --configure changes on PX4 (the summary's params_changed), at PX4's default."""


@pytest.fixture(scope="module")
def px4_process(tmp_path_factory):
    """The module's PX4, not started: the first test starts it after the companion."""
    s = Px4Sitl(tmp_path_factory.mktemp("px4"))
    s.gcs = None
    yield s
    if s.gcs is not None:
        s.gcs.close()
    s.stop()


@pytest.fixture(autouse=True)
def _px4_log_mark(request, px4_process):
    """Where this test's part of PX4's output begins (tests/conftest.py: a test under
    which PX4 SITL broke runs again)."""
    request.node.px4_sitl = px4_process
    request.node.px4_log_mark = px4_process.log_size()


def _gcs(sitl: Px4Sitl) -> Px4Gcs:
    if sitl.gcs is None:
        sitl.gcs = Px4Gcs(sitl)
    return sitl.gcs


@pytest.fixture
def px4(px4_process):
    """The module's PX4, running (started here when the first test did not run), the
    vehicle disarmed on the ground with the SIH rate tune and TEST_PARAMS, the rest at
    PX4's defaults: an earlier test that failed mid-flight (armed, or --configure's
    parameters left set, or its simulated sensors silent) gets a fresh PX4 instead, so no
    test depends on another."""
    s = px4_process
    if s.alive():
        gcs = _gcs(s)
        try:
            clean = s.simulator_fault(s.started_at) is None and not gcs.armed() and all(
                math.isclose(gcs.param(k), v, rel_tol=1e-6) for k, v in CONFIGURED.items())
        except BaseException:  # noqa: B036 - pytest.fail inside: PX4 not answering
            clean = False
        if not clean:
            s.stop()
    if not s.alive():
        s.start()
        _wait_for_params(s)
    gcs = _gcs(s)
    for name, value in {**SIH_RATE_TUNE, **TEST_PARAMS}.items():
        if not math.isclose(gcs.param(name), value, rel_tol=1e-6):
            gcs.set_param(name, value)
    return s


def _wait_for_params(sitl: Px4Sitl, timeout_s: float = 60.0) -> None:
    """Until PX4's GCS link answers a parameter read (its MAVLink is up)."""
    gcs = _gcs(sitl)
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        gcs.send(gcs.mav.param_request_read_encode(sitl.system_id, 1, b"COM_OF_LOSS_T", -1))
        if gcs.recv_match("PARAM_VALUE", 1.0) is not None:
            return
        assert sitl.alive(), f"PX4 SITL exited: {sitl.output()[-2000:]}"
    pytest.fail(f"PX4 SITL's GCS link silent {timeout_s:.0f} s after start")


def _fly(sitl: Px4Sitl, profile: str, tmp_path: Path, log: list[str] | None = None,
         **kw) -> dict:
    args = FlyArgs(sitl.url, str(PROFILES / f"{profile}.toml"), log_dir=str(tmp_path / "logs"),
                   system_id=sitl.system_id, **{"telemetry_timeout_s": SITL_TELEMETRY_TIMEOUT_S,
                                                **kw})
    log = [] if log is None else log
    return _run(fly(args, log=log.append), FLIGHT_TIMEOUT_S)  # (checks transitions)


async def _in_phase(sitl: Px4Sitl, tmp_path: Path, after_s: float,
                    marker: str = "phase track", **kw) -> asyncio.Task:
    """``offboard fly`` of the 0.5 g circle with --configure, ``after_s`` after the log
    line with ``marker`` (default: into TRACK)."""
    log: list[str] = []
    task = asyncio.create_task(fly(FlyArgs(
        sitl.url, str(PROFILES / "circle_05g.toml"), log_dir=str(tmp_path / "logs"),
        configure=True, restore_params=True, system_id=sitl.system_id,
        **{"telemetry_timeout_s": SITL_TELEMETRY_TIMEOUT_S, **kw}), log=log.append))
    while not any(marker in line for line in log):
        assert not task.done(), task.result()
        await asyncio.sleep(0.05)
    await asyncio.sleep(after_s)
    return task


def _report(name: str, s: dict) -> None:
    rmse = s.get("rmse_m", {})
    print(f"\n{name}: result {s.get('result')} rmse x/y/z "
          + "/".join(f"{rmse.get(a, math.nan):.3f}" for a in "xyz")
          + f" max error {s.get('max_error_m', math.nan):.2f} m, setpoints "
          f"{s.get('setpoint_rate_hz', 0):.0f} Hz, params changed "
          f"{[c['name'] for c in s.get('params_changed', [])]}")


def _landed_softly(s: dict) -> None:
    """The vehicle never fell while the companion flew it (LOCAL_POSITION_NED's vz in the
    trace, which ends when PX4's LAND takes over; result "done" says PX4 disarmed it)."""
    with open(s["trace"]) as f:
        rows = list(csv.DictReader(f))
    assert rows, "empty trace"
    assert max(float(r["vz_m_s"]) for r in rows) < 3.0  # m/s down: no fall


def test_started_before_boot_flies_the_half_g_circle_on_px4_defaults(px4_process, tmp_path):
    # GIVEN the companion started before PX4 (nothing on its offboard port yet), and PX4
    #       at its defaults: the SIH airframe's rate loop untuned, COM_OF_LOSS_T 1 s
    log: list[str] = []

    async def scenario():
        task = asyncio.create_task(fly(FlyArgs(
            px4_process.url, str(PROFILES / "circle_05g.toml"),
            log_dir=str(tmp_path / "logs"), system_id=px4_process.system_id,
            telemetry_timeout_s=SITL_TELEMETRY_TIMEOUT_S), log=log.append))
        await asyncio.sleep(2.0)
        px4_process.start()  # WHEN PX4 boots
        return await asyncio.wait_for(task, FLIGHT_TIMEOUT_S)

    s = asyncio.run(scenario())
    _report("0.5 g circle, PX4 defaults", s)
    # THEN the companion waited for the HEARTBEAT, then for PX4's estimator and checks,
    # saying for what, and flew the circle to the end: PX4's CONST_POS_MODE on the ground
    # did not hold it, the 1.5 % slower PX4 clock raised no stale-telemetry failsafe
    assert any("HEARTBEAT" in line for line in log)
    assert_done(s)
    assert s["params_changed"] == []
    # (PX4's default rate tune on SIH rings at 1.5 Hz: RMSE 0.17 m, worst 1.0 m measured)
    assert s["max_error_m"] < 2.0
    _landed_softly(s)


def test_half_g_circle_with_configure_within_3_cm(px4, tmp_path):
    s = _fly(px4, "circle_05g", tmp_path, configure=True, restore_params=True)
    _report("0.5 g circle, --configure", s)
    REAL_RMSE["circle_05g"] = s.get("rmse_m")
    assert_done(s)
    assert {c["name"] for c in s["params_changed"]} == set(CONFIGURED)
    assert s["params_restored"] is True
    assert s["rmse_m"]["x"] <= 0.03 and s["rmse_m"]["y"] <= 0.03
    _landed_softly(s)


def test_one_g_circle_with_configure_within_6_cm(px4, tmp_path):
    s = _fly(px4, "circle_1g", tmp_path, configure=True, restore_params=True)
    _report("1 g circle, --configure", s)
    REAL_RMSE["circle_1g"] = s.get("rmse_m")
    assert_done(s)
    assert s["rmse_m"]["x"] <= 0.06 and s["rmse_m"]["y"] <= 0.06
    _landed_softly(s)


def test_px4s_own_controller_is_40_times_worse(px4, tmp_path):
    # GIVEN PX4's own position controller on the same 0.5 g reference (tools/px4_anchor.py:
    #       OFFBOARD position + velocity + acceleration targets at 50 Hz, its limits raised
    #       to their documented maxima and restored after)
    from tools.px4_anchor import fly_anchor

    ours = REAL_RMSE.get("circle_05g")
    if ours is None:
        ours = _fly(px4, "circle_05g", tmp_path / "ours", configure=True,
                    restore_params=True)["rmse_m"]
    s = asyncio.run(asyncio.wait_for(fly_anchor(
        px4.url, str(PROFILES / "circle_05g.toml"), log_dir=str(tmp_path / "anchor"),
        log=lambda _line: None), FLIGHT_TIMEOUT_S))
    _report("0.5 g circle, PX4's own position controller", s)
    assert_done(s)
    assert s["params_restored"] is True, s["params_changed"]
    ratio = {a: s["rmse_m"][a] / ours[a] for a in "xy"}
    print(f"PX4's own controller / offboard fly: x {ratio['x']:.0f}, y {ratio['y']:.0f}")
    # THEN offboard fly tracks at least 40 x better on each horizontal axis
    assert min(ratio.values()) >= 40.0, ratio
    assert not _gcs(px4).armed()


@pytest.mark.parametrize("controller", ["tc_eso", "pid"])
def test_comparators_fly_the_half_g_circle(px4, tmp_path, controller):
    s = _fly(px4, "circle_05g", tmp_path, controller=controller, configure=True,
             restore_params=True)
    _report(f"0.5 g circle, {controller}, --configure", s)
    REAL_RMSE[f"circle_05g/{controller}"] = s.get("rmse_m")
    assert_done(s)
    assert s["max_error_m"] < 2.0
    _landed_softly(s)


def test_check_reports_without_arming_or_writing(px4, tmp_path):
    # GIVEN PX4 at its defaults (COM_OF_LOSS_T 1 s)
    # WHEN `offboard check --configure` runs against it
    from offboard.cli import main as offboard_main

    out = tmp_path / "check.json"
    code = offboard_main(["check", "--connect", px4.url, "--profile",
                          str(PROFILES / "circle_05g.toml"), "--configure",
                          "--system-id", str(px4.system_id),
                          "--log-dir", str(tmp_path / "logs"), "--json", str(out)])
    s = json.loads(out.read_text())
    # THEN it passes (exit 0) listing what --configure would set, never arms, and the
    # parameters are as they were
    assert code == 0 and s["result"] == "checked", s
    assert {c["name"] for c in s["params_to_change"]} == set(CONFIGURED)
    assert "arm" not in [p for _, p, _ in s["transitions"]]
    gcs = _gcs(px4)
    for name, value in CONFIGURED.items():
        assert gcs.param(name) == value


def test_px4s_own_reason_is_shown_when_its_preflight_checks_fail(px4, tmp_path):
    # GIVEN PX4 told a parachute is fitted that never reports (COM_PARACHUTE 1): commander's
    #       parachuteCheck fails, so pre_flight_checks_pass is false and HEARTBEAT says
    #       UNINIT (STANDBY only when they pass)
    gcs = _gcs(px4)
    gcs.set_param("COM_PARACHUTE", 1)
    try:
        # WHEN `offboard check` waits for the autopilot (10 s)
        log: list[str] = []
        s = _fly(px4, "circle_05g", tmp_path, log, dry_run=True, startup_timeout_s=10.0)
    finally:
        gcs.set_param("COM_PARACHUTE", 0)
    # THEN it says what PX4 says (asked with MAV_CMD_RUN_PREARM_CHECKS: on the companion's
    # onboard link PX4 sends its reasons as EVENTs, STATUSTEXT only where a ground
    # station's HEARTBEAT was seen), not "booting", and ends failed before arming with
    # PX4's reason in the error
    assert "autopilot: Parachute system missing" in log, \
        [line for line in log if "autopilot" in line]
    assert s["result"] == "failed", s
    assert "PX4 pre-flight checks failing" in s["error"], s["error"]
    assert "Parachute system missing" in s["error"], s["error"]
    assert not any("booting" in line for line in log)


def test_companion_lost_px4_leaves_offboard_and_lands_itself(px4, tmp_path):
    # GIVEN a flight in TRACK with --configure (COM_OF_LOSS_T 0.3 s; COM_OBL_RC_ACT 0,
    #       position mode, PX4's default; no RC, as on this SITL)
    async def scenario():
        task = await _in_phase(px4, tmp_path, 2.0)
        # WHEN the companion dies (no hold, no land: its setpoints just stop)
        task.cancel()
        with pytest.raises(asyncio.CancelledError):
            await task
        return time.monotonic()

    t_dead = asyncio.run(scenario())
    gcs = _gcs(px4)
    # THEN PX4 leaves OFFBOARD on its own within a second ("Failsafe activated": POSCTL,
    # HEARTBEAT CRITICAL; measured 0.35-0.6 s after the last setpoint) ...
    hb = gcs.heartbeat_msg()
    while hb is not None and hb.custom_mode == PX4_OFFBOARD and time.monotonic() - t_dead < 3:
        hb = gcs.heartbeat_msg()
    assert hb is not None and hb.custom_mode == PX4_POSCTL, hb
    assert hb.system_status == MAV_STATE_CRITICAL, hb
    left_s = time.monotonic() - t_dead
    # ... and, position mode having no sticks to follow, descends at a walking pace and
    # lands (measured 0.5-0.6 m/s from 10 m, disarmed after 19-21 s; up to 1.2 m/s down
    # for a moment while it brakes out of the circle), never falling
    z = []
    deadline = time.monotonic() + 40.0
    while time.monotonic() < deadline:
        m = gcs.recv_match(("LOCAL_POSITION_NED", "HEARTBEAT"), 2.0)
        if m is None:
            continue
        if m.get_type() == "LOCAL_POSITION_NED":
            z.append(m.vz)
        elif m.get_srcComponent() == 1 and not m.base_mode & MAV_MODE_FLAG_SAFETY_ARMED:
            break
    else:
        pytest.fail("PX4 still armed 40 s after the companion died")
    print(f"\ncompanion lost: PX4 in POSCTL {left_s:.1f} s later, landed and disarmed "
          f"{time.monotonic() - t_dead:.0f} s later, fastest descent {max(z):.2f} m/s")
    assert max(z) < 2.0  # m/s down: a controlled descent


def test_pilot_switches_to_return_companion_yields_px4_returns_and_lands(px4, tmp_path):
    # GIVEN a flight in TRACK
    async def scenario():
        task = await _in_phase(px4, tmp_path, 3.0)
        # WHEN the pilot switches PX4 to Return from the ground station
        await asyncio.to_thread(_gcs(px4).set_mode, PX4_RTL)
        return await asyncio.wait_for(task, 60.0)

    s = asyncio.run(scenario())
    # THEN the companion stops streaming and yields at once, and PX4 flies home and lands
    assert s["result"] == "yielded", (s.get("error"), s["transitions"])
    gcs = _gcs(px4)
    gcs.wait_disarmed(90.0)
    p = gcs.fresh("LOCAL_POSITION_NED")
    print(f"\nPX4 RTL landed at {p.x:.1f} {p.y:.1f} m from the origin")
    assert math.hypot(p.x, p.y) < 3.0  # home is where it took off, by the origin


def _px4_pilot_takes_off(gcs: Px4Gcs, height_m: float) -> None:
    """The pilot, from the ground station: arm in Hold (retried while PX4's pre-flight
    checks fail after the last flight), MAV_CMD_NAV_TAKEOFF to ``height_m`` above home
    (param7 AMSL, as PX4 takes it); PX4 ends its take-off in Hold (AUTO.LOITER)."""
    deadline = time.monotonic() + 30.0
    while (result := gcs.command(400, (1.0,))[0]) != 0:  # arm
        assert time.monotonic() < deadline, f"arm: MAV_RESULT {result}"
        time.sleep(1.0)
    p = gcs.fresh("GLOBAL_POSITION_INT")
    home_amsl_m = (p.alt - p.relative_alt) / 1000.0
    nan = math.nan
    result, texts = gcs.command(22, (nan, 0.0, 0.0, nan, nan, nan, home_amsl_m + height_m))
    assert result == 0, f"NAV_TAKEOFF: MAV_RESULT {result} {texts}"
    deadline = time.monotonic() + 40.0
    while gcs.altitude_m() < height_m - 0.5 or gcs.heartbeat_msg().custom_mode != PX4_HOLD:
        assert time.monotonic() < deadline, "PX4's take-off did not reach its height"


def test_the_pilot_engages_takes_over_and_resumes(px4, tmp_path):
    # GIVEN `offboard fly --pilot-engaged` on the 0.5 g circle, started with the vehicle
    #       on the ground: it waits in ENGAGE (streaming zero thrust: PX4 needs a live
    #       stream to enter OFFBOARD)
    gcs = _gcs(px4)
    log: list[str] = []

    async def scenario():
        task = asyncio.create_task(fly(FlyArgs(
            px4.url, str(PROFILES / "circle_05g.toml"), log_dir=str(tmp_path / "logs"),
            configure=True, restore_params=True, pilot_engaged=True,
            system_id=px4.system_id, telemetry_timeout_s=SITL_TELEMETRY_TIMEOUT_S),
            log=log.append))
        await when_logged(log, "phase engage", 60.0, task)
        # WHEN the pilot takes off with PX4's Takeoff (ending in Hold) from a ground station,
        await asyncio.to_thread(_px4_pilot_takes_off, gcs, 10.0)
        # ... switches to OFFBOARD, in the track switches to Hold for 2 s and back
        await asyncio.to_thread(gcs.set_mode, PX4_OFFBOARD)
        await when_logged(log, "phase track", 60.0, task)
        await asyncio.sleep(3.0)
        await asyncio.to_thread(gcs.set_mode, PX4_HOLD)
        await when_logged(log, "the pilot has it", 5.0, task)
        await asyncio.sleep(2.0)
        await asyncio.to_thread(gcs.set_mode, PX4_OFFBOARD)
        return await asyncio.wait_for(task, FLIGHT_TIMEOUT_S)

    s = _run(scenario(), FLIGHT_TIMEOUT_S + 120.0)
    _report("pilot-engaged 0.5 g circle, taken over and resumed", s)
    print("; ".join(f"{p}: {w}" for _, p, w in s["transitions"]))
    try:
        # THEN the flight went ENGAGE, TRANSFER, TRACK, back to ENGAGE at the switch away,
        #      TRANSFER and TRACK again from where the track was left, the final hover and
        #      DONE in PX4's Hold, tracking as a companion-started flight does (0.03 m)
        check_taken_over_and_resumed(s, 0.03)
        hb = gcs.heartbeat_msg()
        assert hb.custom_mode == PX4_HOLD and hb.base_mode & MAV_MODE_FLAG_SAFETY_ARMED, hb
    finally:  # the pilot lands; --configure's parameters back (refused while armed)
        gcs.land_and_wait(90.0)
        for c in s.get("params_changed", []):
            gcs.set_param(c["name"], c["old"])


@pytest.mark.parametrize(("marker", "after_s"), [("take-off: climb", 1.5),
                                               ("phase track", 2.0),
                                               ("phase hover", 0.5)],
                         ids=["take-off climb", "track", "final hover"])
def test_ctrl_c_brakes_hovers_and_lands(px4, tmp_path, marker, after_s):
    async def scenario():
        task = await _in_phase(px4, tmp_path, after_s, marker)
        # WHEN the operator presses Ctrl-C once
        return await press_ctrl_c(task)

    pressed, s = asyncio.run(asyncio.wait_for(scenario(), FLIGHT_TIMEOUT_S))
    assert not unexpected_steps(s["transitions"]), s["transitions"]
    phases = [p for _, p, _ in s["transitions"]]
    # THEN within 0.5 s the leg ends and the vehicle brakes to rest from where it is,
    # hovers, and PX4 lands it
    assert_done(s)
    assert phases[-3:] == ["hover", "land", "done"]
    stop = next((t, p, w) for t, p, w in s["transitions"] if t >= pressed - ROUNDED_S)
    assert stop[2].startswith("operator stop: braking from"), stop
    assert stop[0] - pressed < 0.5, stop[0] - pressed
    _landed_softly(s)


@pytest.mark.parametrize(("marker", "after_s"), [("phase checks", 0.2),
                                               ("phase prime", 0.3),
                                               ("phase arm", 0.0)],
                         ids=["checks", "prime", "arm"])
def test_ctrl_c_before_lift_off_ends_the_flight_disarmed(px4, tmp_path, marker, after_s):
    # GIVEN `offboard fly --configure` on real PX4, in CHECKS (waiting for PX4's readiness,
    #       reading and writing its parameters), in PRIME (streaming idle setpoints,
    #       disarmed) or just after the ARM command
    async def scenario():
        # WHEN the operator presses Ctrl-C once
        return await press_ctrl_c(await _in_phase(px4, tmp_path, after_s, marker))

    pressed, s = asyncio.run(asyncio.wait_for(scenario(), FLIGHT_TIMEOUT_S))
    # THEN the flight ends ABORTED within 0.5 s (1.5 s after ARM), nothing took off, the
    # autopilot is disarmed and --configure's parameters are back
    check_stopped_before_lift_off(s, pressed, after_arm=marker == "phase arm")
    assert not _gcs(px4).armed()


def test_ground_station_through_px4_pauses_continues_and_lands(px4, tmp_path):
    # GIVEN the 0.5 g circle (7 m/s) on real PX4, in TRACK, and a ground station on PX4's
    #       GCS link (not connected to the companion: PX4 forwards what is addressed to
    #       component 191 to the companion's link, MAV_0_FORWARD / MAV_1_FORWARD on, and
    #       the answers back)
    gcs = _gcs(px4)

    async def scenario():
        task = await _in_phase(px4, tmp_path, 0.0)
        # (waits on PX4's clock: its SITL ran at 0.55-0.95 x real time on a loaded machine)
        t_pause = await _until_px4(gcs, 4.0)  # at 7 m/s (the ramp up takes 3 s)
        pause = await asyncio.to_thread(gcs.command, 193, (0.0,), 191)
        # the stop (35/16 x 7 / 6 = 2.55 s), then held 3 s
        t_continue = await _until_px4(gcs, 2.6 + 3.0, t_pause)
        cont = await asyncio.to_thread(gcs.command, 193, (1.0,), 191)
        await _until_px4(gcs, 3.0, t_continue)
        land = await asyncio.to_thread(gcs.command, 21, (), 191)
        return (pause, cont, land), (t_pause, t_continue), await task

    answers, (t_pause, t_continue), s = asyncio.run(
        asyncio.wait_for(scenario(), FLIGHT_TIMEOUT_S))
    # THEN each is acknowledged ACCEPTED by the companion with a STATUSTEXT
    for result, texts in answers:
        assert result == 0 and texts, answers
    assert_done(s)
    with open(s["trace"]) as f:
        rows = [{k: (v if k == "phase" else float(v)) for k, v in r.items()}
                for r in csv.DictReader(f)]
    # paused: the reference came to rest within the stop's 35/16 x 7 / 6 = 2.55 s from the
    # companion's handling of the command (the reference's speed starting to fall) and
    # stayed there until the continue was sent, and the vehicle came to rest on the
    # circle. All on PX4's clock (its stamps in the trace; the commands sent at the
    # ground station's newest ATTITUDE): PX4 SITL ran at 0.55-0.95 x real time here,
    # changing within seconds, and the commands' way through PX4's forwarding took up to
    # 0.2 s on a loaded machine.
    stop = _first_slowing(r for r in rows if r["autopilot_t_s"] >= t_pause)
    assert stop["autopilot_t_s"] < t_pause + 0.5, (stop, t_pause)
    after = [r for r in rows if r["autopilot_t_s"] > stop["autopilot_t_s"]]
    rest = next(i for i, r in enumerate(after) if _ref_speed(r) < 1e-9)
    resume = next(i for i in range(rest, len(after)) if _ref_speed(after[i]) > 1e-9)
    assert after[rest]["autopilot_t_s"] - stop["autopilot_t_s"] < 2.6, after[rest]
    assert after[resume]["autopilot_t_s"] >= t_continue - 0.05, (after[resume], t_continue)
    held = after[rest:resume]
    # (at rest by its position: EKF2's velocity is off the position's rate by a bias of
    # 0.1-0.3 m/s for seconds after fast flight, and read 0.32 m/s here)
    last_s = [r for r in held if r["autopilot_t_s"] >= held[-1]["autopilot_t_s"] - 1.0]
    assert held[-1]["autopilot_t_s"] - last_s[0]["autopilot_t_s"] > 0.9, len(held)
    moved = math.hypot(last_s[-1]["x_m"] - last_s[0]["x_m"], last_s[-1]["y_m"] - last_s[0]["y_m"])
    assert moved < 0.1, moved  # m in the hold's last second
    # landed: the operator's stop (brake, hover) then PX4's LAND
    assert [p for _, p, _ in s["transitions"]][-3:] == ["hover", "land", "done"]


# px4_desk.plan was planned "at the desk": its home is 84 m north and 70 m east of PX4
# SITL's default location (47.397742 N, 8.545594 E, 490 m), where the vehicle stands and
# EKF2 sets its origin from the first GPS fix. Its waypoints, 10 m above home, 20 m apart,
# as the vehicle must fly them relative to the origin EKF2 chose (GPS_GLOBAL_ORIGIN, from
# the companion's log), by hand: at 47.3977 N the WGS84 meridian radius is 6370064 m and
# the parallel's 4325244 m, so 1e-7 deg is 1.1118 cm north and 0.7549 cm east.
PX4_DESK_WAYPOINTS = [(47.3979219, 8.545594), (47.3979219, 8.5458589), (47.397742, 8.5458589)]
M_PER_DEG_N = 6370064.34 * math.pi / 180.0
M_PER_DEG_E = 4325243.67 * math.pi / 180.0


def _px4_now_s(gcs: Px4Gcs) -> float:
    """PX4's clock now (s since its boot): the next ATTITUDE on the GCS link, the socket's
    backlog dropped first."""
    return gcs.fresh("ATTITUDE").time_boot_ms * 1e-3


async def _until_px4(gcs: Px4Gcs, wait_s: float, since_s: float | None = None) -> float:
    """Until ``wait_s`` of PX4's clock have passed since ``since_s`` (PX4's time; default
    now); returns PX4's time then."""
    t0 = await asyncio.to_thread(_px4_now_s, gcs) if since_s is None else since_s
    while True:
        now = await asyncio.to_thread(_px4_now_s, gcs)
        if now >= t0 + wait_s:
            return now
        await asyncio.sleep(0.05)


def _ref_speed(row: dict) -> float:
    return math.hypot(row["ref_vx_m_s"], row["ref_vy_m_s"])


def _first_slowing(rows) -> dict:
    """The first trace row whose reference speed is below the row before's (the speed
    ramps up, cruises, then a stop ramps it down)."""
    prev = None
    for r in rows:
        speed = _ref_speed(r)
        if prev is not None and speed < prev - 1e-6:
            return r
        prev = speed
    pytest.fail("the reference never slowed down")


def test_uploaded_plan_is_flown_where_it_is_on_the_map(px4, tmp_path):
    # GIVEN the companion on real PX4, waiting for an upload on its ground-station link,
    # and a QGC .plan whose planned home is 109 m from the vehicle
    gcs_port = free_udp_port()
    log: list[str] = []

    async def scenario():
        args = FlyArgs(px4.url, str(PROFILES / "circle_05g.toml"),
                       log_dir=str(tmp_path / "logs"), configure=True, restore_params=True,
                       await_upload=True, start_on_upload=True,
                       telemetry_timeout_s=SITL_TELEMETRY_TIMEOUT_S,
                       gcs_connect=f"udpin://127.0.0.1:{gcs_port}", upload_timeout_s=60.0,
                       system_id=px4.system_id)
        task = asyncio.create_task(fly(args, log=log.append))
        while not any("vehicle origin at " in line for line in log):
            assert not task.done(), task.result()
            await asyncio.sleep(0.1)
        # WHEN a ground station uploads it (accepted) and the companion flies it at once
        result = await upload_file(f"udpout://127.0.0.1:{gcs_port}", DATA / "px4_desk.plan",
                                   target_system=px4.system_id)
        assert result.ok, result
        return await task

    s = asyncio.run(asyncio.wait_for(scenario(), FLIGHT_TIMEOUT_S))
    _report("uploaded .plan", s)
    assert_done(s, log[-5:])
    # THEN the companion used EKF2's own origin (within GPS noise of SIH's home) and the
    # vehicle passed within 0.5 m of every waypoint at its place on the map, 10 m above
    # PX4's home (the plan's relative altitudes): where PX4 armed, the trace's first row,
    # which after earlier flights is up to 0.5 m off EKF2's origin height (measured 0.38 m)
    lat0, lon0 = (float(x) for x in
                  next(line for line in log if "vehicle origin at " in line).split()[3:5])
    assert abs(lat0 - 47.397742) < 1e-5 and abs(lon0 - 8.545594) < 1e-5
    with open(s["trace"]) as f:
        pos = [(float(r["x_m"]), float(r["y_m"]), float(r["z_m"])) for r in csv.DictReader(f)]
    home_z = pos[0][2]
    for lat, lon in PX4_DESK_WAYPOINTS:
        w = ((lat - lat0) * M_PER_DEG_N, (lon - lon0) * M_PER_DEG_E, home_z - 10.0)
        miss = min(math.dist(w, p) for p in pos)
        assert miss < 0.5, (w, miss)


PLANT_PARAMS = {**SIH_RATE_TUNE, **{k: TEST_PARAMS[k] for k in (
    "MPC_Z_VEL_MAX_DN", "MPC_LAND_ALT1", "MPC_LAND_ALT2", "MPC_LAND_SPEED", "COM_DISARM_LAND")}}
PLANT_ARGS = ("--flavor", "px4", "--vehicle", "px4_sih_quadx",
              *(a for k, v in PLANT_PARAMS.items() for a in ("--param", f"{k}={v}")))
"""The plant's model of SIH's quad (``sitl_plant/vehicles/px4_sih_quadx.toml``) with PX4's
rate loop at the same tune as the real one, landing as quickly (the TEST_PARAMS the plant
models)."""


PLANT_AGREEMENT = {"circle_05g": (1 / 1.5, 1.5, 1 / 1.5, 1.5),
                   "circle_1g": (1 / 1.5, 1.5, 0.5, 2.0)}
"""Plant / real RMSE allowed, per profile: (low, high) of the horizontal ratio, then of
each axis's. Dec 25, the plant with EKF2's position wander (seeds 0-4) against PX4 SITL's
flights of Dec 20-25: 0.5 g x 0.013-0.016 against 0.015-0.021 m, y 0.021-0.023 against
0.017-0.022 m (per axis 0.62-1.07 and 0.95-1.35 over those ranges; horizontal 0.94-1.09
against Dec 25's three flights). 1 g x 0.030-0.040 against 0.027-0.044 m, y 0.037-0.043
against 0.024-0.043 m: there PX4 disagrees with itself by 1.6-1.8 x per axis from flight
to flight, more than 1.5 x, so each axis is held to 2 x and the horizontal (both axes,
the same circle a quarter lap apart) to 1.5 x (README, what the plant does differently)."""


@pytest.mark.parametrize("profile", ["circle_05g", "circle_1g"])
def test_bundled_plant_agrees_with_real_px4(px4, tmp_path, profile):
    # GIVEN the same flight on real PX4 SITL (flown above, or now) and on sitl-plant's model
    #       of SIH's quad with PX4's rate loop and mixer (tests run in file order)
    real = REAL_RMSE.get(profile)
    if real is None:
        real = _fly(px4, profile, tmp_path / "real", configure=True,
                    restore_params=True)["rmse_m"]
    port = free_udp_port()
    plant = subprocess.Popen(
        [sys.executable, "-m", "sitl_plant.cli", *PLANT_ARGS, "--status-period", "0",
         "--lockstep", f"{PLANT_LOCKSTEP_S:g}",
         "--profile", str(PROFILES / f"{profile}.toml"),
         "--mavlink", f"udpin://127.0.0.1:{free_udp_port()}",
         "--mavlink", f"udpout://127.0.0.1:{port}"],
        stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    try:
        args = FlyArgs(f"udpin://127.0.0.1:{port}", str(PROFILES / f"{profile}.toml"),
                       log_dir=str(tmp_path / "plant"), configure=True, startup_timeout_s=30.0)
        s = asyncio.run(asyncio.wait_for(fly(args, log=lambda _line: None), FLIGHT_TIMEOUT_S))
    finally:
        plant.terminate()
        plant.wait(10)
    assert_done(s)
    ratios = {a: s["rmse_m"][a] / real[a] for a in "xy"}
    # one flight on each side: the horizontal RMSE carries less of each flight's own
    # spread than either axis alone
    ratio = horizontal_rmse_m(s["rmse_m"]) / horizontal_rmse_m(real)
    print(f"\n{profile}: real PX4 SITL rmse x/y/z {real['x']:.3f}/{real['y']:.3f}/"
          f"{real['z']:.3f}, plant {s['rmse_m']['x']:.3f}/{s['rmse_m']['y']:.3f}/"
          f"{s['rmse_m']['z']:.3f}, ratio x/y {ratios['x']:.2f}/{ratios['y']:.2f}, "
          f"horizontal {ratio:.2f}")
    # THEN the plant's horizontal tracking error, and each axis's, is within
    # PLANT_AGREEMENT of the real autopilot's
    low, high, axis_low, axis_high = PLANT_AGREEMENT[profile]
    assert low <= ratio <= high, (ratio, ratios)
    assert all(axis_low <= r <= axis_high for r in ratios.values()), (ratio, ratios)


def test_mavsdk_backend_flies_real_px4(px4, tmp_path):
    # GIVEN the same flight through MAVSDK (offboard plugin, MAVSDK's home ground)
    s = _fly(px4, "circle_05g", tmp_path, configure=True, restore_params=True,
             backend="mavsdk")
    _report("0.5 g circle, MAVSDK backend", s)
    # THEN it completes, tracking within the 1 g bound (MAVSDK delivers 160-200 Hz here and
    # its positions carry no stamp: receive time)
    assert_done(s)
    assert s["backend"] == "mavsdk"
    assert s["rmse_m"]["x"] <= 0.06 and s["rmse_m"]["y"] <= 0.06
    assert not _gcs(px4).armed()


def test_check_started_while_px4_boots(px4, tmp_path):
    # GIVEN PX4 restarted (a fresh boot: parameters at its defaults) and, 1 s into its boot,
    #       `offboard check`
    px4.start()
    time.sleep(1.0)
    log: list[str] = []
    s = _fly(px4, "circle_05g", tmp_path, log, dry_run=True, startup_timeout_s=90.0)
    # THEN it waits through the boot (PX4's checks failing until EKF2 has a position) and
    # passes, nothing armed
    assert s["result"] == "checked", (s.get("error"), log[-5:])
    assert any("PX4 pre-flight checks failing" in line for line in log), log[:10]
    assert "arm" not in [p for _, p, _ in s["transitions"]]


README_PX4_LINK = {"MAV_1_MODE": (2, "Onboard"), "MAV_1_FORWARD": (1, "Enabled")}
"""The README's PX4 link set-up (On a Raspberry Pi, step 3) that the SITL build carries;
MAV_1_CONFIG and SER_TEL2_BAUD exist only on a board with serial ports."""


def test_the_readmes_px4_link_parameters_are_the_binarys():
    # GIVEN the parameter metadata PX4 SITL was built with (etc/extras/parameters.json.xz)
    import lzma

    path = sitl_script().parent / "etc" / "extras" / "parameters.json.xz"
    with lzma.open(path) as f:
        meta = json.load(f)
    params = {p["name"]: p for p in meta["parameters"]}
    readme = (Path(__file__).resolve().parents[1] / "README.md").read_text()
    # THEN each value the README gives means there what the README says it means
    for name, (value, meaning) in README_PX4_LINK.items():
        values = {v["value"]: v["description"] for v in params[name]["values"]}
        assert values[value] == meaning, (name, values)
        assert f"`{name}` {value} ({meaning}" in readme.replace("\n   ", " "), name
