"""The maintainers' tools in ``tools/`` that the README's figures come from."""

from __future__ import annotations

import csv
import math

import pytest

from tools.estimator_consistency import fit


def test_estimator_consistency_recovers_a_known_velocity_error(tmp_path):
    # GIVEN a trace of a circle (R 10 m, 7 m/s, ccw from north towards east, 200 Hz)
    #       whose reported velocity is (1 + 0.01) R(-0.004) v + (-0.01, 0.02) m/s, with
    #       the position exact, plus a take-off row that must be ignored
    s, psi, b = 0.01, -0.004, (-0.01, 0.02)
    w = 0.7
    path = tmp_path / "flight.csv"
    with path.open("w", newline="") as f:
        out = csv.writer(f)
        out.writerow(["t_s", "phase", "x_m", "y_m", "vx_m_s", "vy_m_s"])
        out.writerow([0.0, "takeoff", 0.0, 0.0, 9.0, 9.0])
        for k in range(2000):
            t = 1.0 + k / 200.0
            x, y = 10.0 * math.cos(w * t), 10.0 * math.sin(w * t)
            vx, vy = -7.0 * math.sin(w * t), 7.0 * math.cos(w * t)
            c, sn = (1 + s) * math.cos(psi), (1 + s) * math.sin(psi)
            out.writerow([t, "track", x, y, c * vx - sn * vy + b[0], sn * vx + c * vy + b[1]])
    # WHEN fitted
    r = fit(str(path))
    # THEN the model's parameters come back (the central difference over +-50 ms shortens
    #      the chord of the circle by (w 0.05)^2 / 6 = 2e-4 of the speed: within 3e-4)
    assert r["s"] == pytest.approx(s, abs=3e-4)
    assert r["psi_rad"] == pytest.approx(psi, abs=1e-4)
    assert (r["b_north_m_s"], r["b_east_m_s"]) == pytest.approx(b, abs=1e-3)
    assert r["speed_m_s"] == pytest.approx(7.0, rel=1e-3)


# -- the anchors: tools/anchor_common.py, tools/px4_anchor.py, tools/ardupilot_anchor.py ----

def _ignored(mask: int) -> set[str]:
    """The SET_POSITION_TARGET_LOCAL_NED fields ``mask`` tells the autopilot to ignore,
    from pymavlink's own POSITION_TARGET_TYPEMASK constants (common.xml)."""
    from pymavlink.dialects.v20 import common as mav

    names = {"x": "X", "y": "Y", "z": "Z", "vx": "VX", "vy": "VY", "vz": "VZ", "afx": "AX",
             "afy": "AY", "afz": "AZ", "yaw": "YAW", "yaw_rate": "YAW_RATE"}
    bits = {k: getattr(mav, f"POSITION_TARGET_TYPEMASK_{v}_IGNORE") for k, v in names.items()}
    bits["force"] = mav.POSITION_TARGET_TYPEMASK_FORCE_SET
    return {name for name, bit in bits.items() if mask & bit}


def test_position_target_masks_for_each_autopilot():
    from tools.anchor_common import position_target_mask
    from tools.ardupilot_anchor import ARDUPILOT
    from tools.px4_anchor import PX4

    # GIVEN PX4's reading of the mask (mavlink_receiver.cpp: a field whose bit is set
    #       becomes NaN; with yaw NaN PositionControl takes the current heading as its
    #       setpoint, i.e. no heading hold) and ArduPilot's (heading held when ignored)
    # WHEN each anchor's mask is built
    px4 = position_target_mask(True, PX4.yaw)
    apm = position_target_mask(True, ARDUPILOT.yaw)
    # THEN PX4 gets everything, heading included: 0; ArduPilot everything but the heading
    #      and yaw rate: 1024 + 2048 = 0xC00 (what tools/ardupilot_anchor.py always sent)
    assert px4 == 0 and _ignored(px4) == set()
    assert apm == 0xC00 and _ignored(apm) == {"yaw", "yaw_rate"}
    # AND without acceleration targets the three acceleration fields go too:
    #     64 + 128 + 256 = 448 = 0x1C0; the FORCE bit is never set (PX4 refuses it)
    assert position_target_mask(False, True) == 0x1C0
    assert _ignored(position_target_mask(False, False)) == {"afx", "afy", "afz", "yaw",
                                                            "yaw_rate"}
    assert position_target_mask(False, False) == 0xDC0


def test_param_writes_skip_what_is_already_set_and_keep_the_order():
    from tools.anchor_common import ParamTarget, param_writes

    # GIVEN PX4's defaults and targets with the bound first (PX4 clamps MPC_XY_CRUISE to
    #       MPC_XY_VEL_MAX when it reads them), MPC_THR_MAX already at its maximum 1
    targets = (ParamTarget("MPC_XY_VEL_MAX", 20.0), ParamTarget("MPC_XY_CRUISE", 20.0),
               ParamTarget("MPC_THR_MAX", 1.0), ParamTarget("MPC_POS_MODE", 4.0))
    current = {"MPC_XY_VEL_MAX": 12.0, "MPC_XY_CRUISE": 5.0, "MPC_THR_MAX": 1.0,
               "MPC_POS_MODE": 0.0}
    # WHEN planned
    plan = param_writes(targets, current, {"MPC_POS_MODE": True})
    # THEN the three that differ are written in the targets' order, with their old
    #      values and types; MPC_THR_MAX is not written (nothing to restore)
    assert [(c.name, c.old, c.new, c.integer) for c in plan] == [
        ("MPC_XY_VEL_MAX", 12.0, 20.0, False), ("MPC_XY_CRUISE", 5.0, 20.0, False),
        ("MPC_POS_MODE", 0.0, 4.0, True)]
    # AND a name given again later (--param MPC_XY_VEL_MAX=12 over the anchor's 20, to fly
    #     PX4's default) is written once, with the later value: here not at all
    again = param_writes((*targets, ParamTarget("MPC_XY_VEL_MAX", 12.0)), current)
    assert [c.name for c in again] == ["MPC_XY_CRUISE", "MPC_POS_MODE"]


class _FakeParams:
    """A parameter server: answers reads, records writes, refuses one name."""

    def __init__(self, values: dict[str, float], refuse: str = "") -> None:
        self.values = dict(values)
        self.writes: list[tuple[str, float, bool]] = []
        self.refuse = refuse

    async def read_param(self, name: str) -> float:
        return self.values[name]

    async def write_param(self, name: str, value: float, integer: bool) -> float:
        from offboard.companion.vehicle import ParamError

        self.writes.append((name, value, integer))
        if name == self.refuse:
            raise ParamError(f"parameter {name}: kept {self.values[name]:g}")
        self.values[name] = value
        return value


def test_parameters_written_before_a_failure_are_restored_last_first():
    import asyncio

    from offboard.companion.inner_loop import restore_params
    from offboard.companion.vehicle import ParamError
    from tools.anchor_common import Flight
    from tools.px4_anchor import LIMITS

    # GIVEN PX4 at its defaults, which refuses the 3rd limit (MPC_Z_VEL_MAX_DN), and an
    #       integer parameter reported as INT32 (6) in its PARAM_VALUE
    defaults = {"MPC_XY_VEL_MAX": 12.0, "MPC_Z_VEL_MAX_UP": 3.0, "MPC_Z_VEL_MAX_DN": 1.5,
                "MPC_TILTMAX_AIR": 45.0, "MPC_THR_MAX": 1.0}
    server = _FakeParams(defaults, refuse="MPC_Z_VEL_MAX_DN")
    f = Flight(server, asyncio.Event(), log=lambda _: None)
    changes = []

    # WHEN the anchor raises its limits and the flight's clean-up restores what it wrote
    async def scenario():
        try:
            await f.set_params(LIMITS, changes)
        except ParamError:
            pass
        return await restore_params(server, tuple(changes), lambda _: None)

    failed = asyncio.run(scenario())
    # THEN the two written before the refusal were recorded as they were written and
    #      restored in reverse order, and every value is back at its default
    assert [c.name for c in changes] == ["MPC_XY_VEL_MAX", "MPC_Z_VEL_MAX_UP"]
    assert server.writes[-2:] == [("MPC_Z_VEL_MAX_UP", 3.0, False),
                                  ("MPC_XY_VEL_MAX", 12.0, False)]
    assert failed == [] and server.values == defaults


def test_parameters_are_restored_on_px4_after_its_settle_time_and_not_before():
    import asyncio
    import time

    from offboard.companion.inner_loop import PX4_SAVE_SETTLE_S, ParamChange, restore_params
    from offboard.mavlink.dialect import Flavor

    # GIVEN two parameters to write back; PX4's settle time after its disarm must outlast
    #       the 300 ms after which PX4 saves the change its commander makes then
    assert PX4_SAVE_SETTLE_S >= 4 * 0.3
    server = _FakeParams({"A": 2.0, "B": 3.0})
    changes = (ParamChange("A", 1.0, 2.0, False), ParamChange("B", 0.0, 3.0, True))
    stamps: list[float] = []
    write = server.write_param

    async def stamped_write(name, value, integer):
        stamps.append(time.monotonic())
        return await write(name, value, integer)

    server.write_param = stamped_write

    # WHEN they are restored on PX4, and on ArduPilot
    async def scenario(**how):
        stamps.clear()
        start = time.monotonic()
        failed = await restore_params(server, changes, lambda _: None, **how)
        return failed, [t - start for t in stamps]

    failed, px4 = asyncio.run(scenario(flavor=Flavor.PX4))
    _, ardupilot = asyncio.run(scenario(flavor=Flavor.ARDUPILOT))
    # THEN on PX4 no write comes before its settle time is over, then both in reverse
    #      order; on ArduPilot they come at once
    assert failed == [] and min(px4) >= PX4_SAVE_SETTLE_S
    assert server.writes[:2] == [("B", 0.0, True), ("A", 1.0, False)]
    assert max(ardupilot) < 0.2


def test_px4_limits_are_the_documented_maxima():
    from tools.px4_anchor import LIMITS

    # GIVEN the @max of each in mc_pos_control/multicopter_position_control_limits_params.c
    #       (PX4 752ecd3d1b): MPC_XY_VEL_MAX 20, MPC_Z_VEL_MAX_UP 8, MPC_Z_VEL_MAX_DN 4,
    #       MPC_TILTMAX_AIR 89 (also MAX_SAFE_TILT_DEG, above which PX4 clamps it), MPC_THR_MAX 1
    # THEN the anchor raises exactly those, the velocity bound first
    assert [(t.name, t.value) for t in LIMITS] == [
        ("MPC_XY_VEL_MAX", 20.0), ("MPC_Z_VEL_MAX_UP", 8.0), ("MPC_Z_VEL_MAX_DN", 4.0),
        ("MPC_TILTMAX_AIR", 89.0), ("MPC_THR_MAX", 1.0)]


def test_param_overrides_parse():
    from tools.anchor_common import ParamTarget, parse_param_overrides

    assert parse_param_overrides(["mpc_xy_vel_i_acc=2", "MPC_JERK_MAX = 500"]) == (
        ParamTarget("MPC_XY_VEL_I_ACC", 2.0), ParamTarget("MPC_JERK_MAX", 500.0))
    for bad in ("MPC_XY_P", "=3", "MPC_XY_P=fast"):
        with pytest.raises(ValueError, match="NAME=VALUE"):
            parse_param_overrides([bad])


def test_longer_ramp_changes_only_the_ramps(tmp_path):
    from offboard.config.schema import ConfigError
    from tools.anchor_common import load_anchor_profile

    # GIVEN the 0.5 g profile: settle 1 s, ramp 3 s, cruise 9 s, ramp 3 s, settle 1 s = 17 s
    shipped = load_anchor_profile("mission_profiles/px4_sitl/circle_05g.toml")
    # WHEN flown with 8 s ramps
    slow = load_anchor_profile("mission_profiles/px4_sitl/circle_05g.toml", ramp_s=8.0)
    # THEN 1 + 8 + 9 + 8 + 1 = 27 s at the same cruise speed and radius
    assert shipped.duration_s == pytest.approx(17.0)
    assert slow.duration_s == pytest.approx(27.0)
    assert slow.trajectory.ramp_s == 8.0 and slow.trajectory.speed_m_s == 7.0
    assert slow.trajectory.sample(13.5).position_m[2] == pytest.approx(-10.0)
    # AND a trajectory without ramps refuses the option, naming the key
    with pytest.raises(ConfigError, match="ramp_s"):
        load_anchor_profile("mission_profiles/hover.toml", ramp_s=8.0)


def _state(t_s, position_m):
    from offboard.types import VehicleState

    return VehicleState(t_s, position_m, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0),
                        (1.0, 0.0, 0.0, 0.0), (0.0, 0.0, 0.0))


def test_track_rows_take_the_reference_at_the_samples_own_time():
    from offboard.trajectory import Circle
    from tools.anchor_common import track_row

    # GIVEN a circle started at local time 100 s and a sample taken at 102.5 s (mapped
    #       from the autopilot's stamp; it may arrive later)
    traj = Circle((0.0, 0.0, -10.0), 10.0, 7.0, 3.0, 9.0)
    row = track_row(traj, 100.0, _state(102.5, (1.0, 2.0, -10.0)))
    # THEN it is scored against the reference 2.5 s into the circle
    assert row.t_s == pytest.approx(2.5)
    assert row.ref_position_m == pytest.approx(traj.sample(2.5).position_m)
    assert row.ref_velocity_m_s == pytest.approx(traj.sample(2.5).velocity_m_s)


def test_tracking_summary_splits_lag_and_cross_track():
    from offboard.trajectory import Circle
    from tools.anchor_common import TrackRow, track_row, tracking_summary

    # GIVEN a reference flying north at 5 m/s and a vehicle 1 m behind it and 0.5 m east
    #       (to the right of the direction of travel in NED), 101 samples over 2 s
    rows = [TrackRow(k * 0.02, (5 * k * 0.02, 0.0, -10.0), (5.0, 0.0, 0.0),
                     (5 * k * 0.02 - 1.0, 0.5, -10.0)) for k in range(101)]
    s = tracking_summary(rows, 0.1, 1.0)
    # THEN MD = RMSE = (1, 0.5, 0), the largest distance sqrt(1 + 0.25), lag +1, cross +0.5
    assert (s["md_m"]["x"], s["md_m"]["y"], s["md_m"]["z"]) == pytest.approx((1.0, 0.5, 0.0))
    assert (s["rmse_m"]["x"], s["rmse_m"]["y"]) == pytest.approx((1.0, 0.5))
    assert s["max_error_m"] == pytest.approx(math.sqrt(1.25))
    assert (s["lag_m"], s["cross_track_m"]) == pytest.approx((1.0, 0.5))
    assert s["cruise_rmse_m"]["x"] == pytest.approx(1.0) and s["samples"] == 101

    # GIVEN a counter-clockwise circle (seen from above) and a vehicle 0.3 m outside it,
    #       on the reference's azimuth, over the cruise
    traj = Circle((0.0, 0.0, -10.0), 10.0, 7.0, 3.0, 9.0, clockwise=False)
    out = []
    for k in range(200):
        t = 4.0 + 8.0 * k / 200
        p = traj.sample(t).position_m
        out.append(track_row(traj, 0.0, _state(t, (p[0] * 1.03, p[1] * 1.03, p[2]))))
    s = tracking_summary(out, 0.1, 1.0)
    # THEN to the right of the direction of travel is outwards: cross-track +0.3, no lag
    assert s["cross_track_m"] == pytest.approx(0.3, abs=1e-9)
    assert s["lag_m"] == pytest.approx(0.0, abs=1e-9)


def test_px4_limit_summary_counts_saturation_and_the_pids_share():
    from offboard.types import Reference
    from tools.px4_anchor import _tilt_rad, limit_summary

    # GIVEN attitude setpoints rolled 10, 44.6 and 45 deg (q = [cos(a/2), sin(a/2), 0, 0])
    #       at thrust 0.5, 0.996 and 1.0 under MPC_TILTMAX_AIR 45 and MPC_THR_MAX 1
    att = []
    for k, (deg, thr) in enumerate(((10.0, 0.5), (44.6, 0.996), (45.0, 1.0))):
        a = math.radians(deg)
        q = (math.cos(a / 2), math.sin(a / 2), 0.0, 0.0)
        assert _tilt_rad(q) == pytest.approx(a)
        att.append((float(k), _tilt_rad(q), thr))
    # AND a reference flying north at 5 m/s with no acceleration, and PX4's velocity
    #     setpoints (6, 0), (20, 0) (at MPC_XY_VEL_MAX 20), one with NaN (not set), and
    #     acceleration demands (2, 1) beyond the zero feed-forward: the drag of 1/s x 5 m/s
    #     met by 2 along the track, 1 to its right (east)
    def ref_at(t):
        return Reference(t, (5 * t, 0.0, -10.0), (5.0, 0.0, 0.0))

    pos = [(0.0, (6.0, 0.0, 0.0), (2.0, 1.0, 0.0)), (1.0, (20.0, 0.0, 0.0), (2.0, 1.0, 0.0)),
           (2.0, (math.nan, 0.0, 0.0), (9.0, 9.0, 0.0))]
    s = limit_summary(att, pos, ref_at, 45.0, 1.0, 20.0, drag_1_s=1.0)
    # THEN two of three attitude setpoints are at the tilt limit (within 0.5 deg) and at
    #      full thrust (within 0.005), one of the two valid velocity setpoints at its limit
    assert s["tilt_sp_max_deg"] == pytest.approx(45.0)
    assert s["tilt_at_limit_fraction"] == pytest.approx(2 / 3)
    assert s["thrust_at_limit_fraction"] == pytest.approx(2 / 3)
    assert s["vel_sp_xy_max_m_s"] == pytest.approx(20.0)
    assert s["vel_at_limit_fraction"] == pytest.approx(0.5)
    assert s["acc_sp_xy_max_m_s2"] == pytest.approx(math.sqrt(5.0))
    assert s["cruise_pid_acc_along_m_s2"] == pytest.approx(2.0)
    assert s["cruise_pid_acc_across_m_s2"] == pytest.approx(1.0)
    assert s["cruise_drag_m_s2"] == pytest.approx(5.0)


def test_flight_yields_to_a_mode_change_and_stops_on_request():
    import asyncio

    from offboard.companion.vehicle import AutopilotStatus
    from offboard.mavlink.dialect import Mode
    from tools.anchor_common import AnchorError, Flight, Stopped, Yielded

    class Session:
        status = AutopilotStatus(mode=Mode.OFFBOARD, armed=True)

    f = Flight(Session(), asyncio.Event(), log=lambda _: None)
    f.expect_mode, f.airborne = Mode.OFFBOARD, True
    f.check()  # in OFFBOARD, armed: goes on
    Session.status.mode = Mode.POSCTL  # a pilot took over
    with pytest.raises(Yielded, match="posctl"):
        f.check()
    Session.status.mode, Session.status.armed = Mode.OFFBOARD, False
    with pytest.raises(AnchorError, match="disarmed"):
        f.check()
    f.stop.set()
    with pytest.raises(Stopped):
        f.check()


def test_clock_check_flags_a_sitl_that_falls_behind_real_time():
    from tools.anchor_common import clock_check

    # GIVEN the first and last autopilot samples of TRACK as (its stamp, our arrival) [s]
    # WHEN its clock advanced 9.85 s in 10 s (PX4 SITL's usual 1.5 % slow)
    ok = clock_check((100.0, 5000.0), (109.85, 5010.0))
    # THEN the rate is 0.985 and nothing is said
    assert ok == {"autopilot_clock_rate": pytest.approx(0.985)}
    # WHEN it advanced 7.2 s in 10 s (a loaded host: measured 0.65-0.81)
    slow = clock_check((100.0, 5000.0), (107.2, 5010.0))
    # THEN the reference was 1 / 0.72 = 1.39 x as fast for the vehicle: a warning says so
    assert slow["autopilot_clock_rate"] == pytest.approx(0.72)
    assert "0.720 x real time" in slow["warning"] and "1.39 x" in slow["warning"]
    # AND under a second of samples, or none, gives no figure
    assert clock_check((100.0, 5000.0), (100.5, 5000.5)) == {}
    assert clock_check(None, None) == {}
