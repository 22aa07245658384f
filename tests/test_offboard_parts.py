"""Companion-side parts of the offboard application: telemetry intake and clock mapping,
geofence, and flight logs readable by pymavlink."""

from __future__ import annotations

import asyncio
import math
import random

import pytest
from pymavlink import mavutil
from pymavlink.dialects.v20 import common as mavlink

from offboard.companion.telemetry import ClockMap, TelemetryIntake
from offboard.companion.trace import TraceWriter
from offboard.config.geofence import Geofence, geofence_from_table
from offboard.config.schema import ConfigError
from offboard.mavlink.tlog import TlogWriter
from offboard.trajectory import Circle, Hover

MAV = mavlink.MAVLink(None, 1, 1)


def test_clock_map_takes_the_least_delayed_sample():
    # GIVEN remote samples at 0.00, 0.01, 0.02 s received 5, 2 and 9 ms late, local = remote
    #       + 100 s + latency
    # WHEN mapped
    # THEN the offset is the minimum (100.002 s): a sample maps to its send time + 2 ms.
    cm = ClockMap()
    for remote, lat in ((0.00, 0.005), (0.01, 0.002), (0.02, 0.009)):
        cm.update(remote, 100.0 + remote + lat)
    assert cm.offset_s == pytest.approx(100.002)
    assert cm.to_local(0.5) == pytest.approx(100.502)


def test_clock_map_resets_on_autopilot_reboot():
    cm = ClockMap()
    cm.update(50.0, 1000.0)
    cm.update(0.1, 1001.0)  # remote clock went back: reboot
    assert cm.offset_s == pytest.approx(1000.9)


def _simulate_clock(skew: float, duration_s: float, rate_hz: float, seed: int = 0):
    """A remote clock running ``1 + skew`` times as fast as ours (remote = (1 + skew)
    local_send, from 42 s), samples sent every 1 / rate_hz s of local time and received
    1 ms + an exponential latency (mean 1.5 ms) later, with a 150 ms stall (everything
    queued, then delivered at once) every 10 s. Yields (remote_s, local_rx_s, local_send_s)."""
    rng = random.Random(seed)
    stall_until = -1.0
    for k in range(int(duration_s * rate_hz)):
        send = 100.0 + k / rate_hz
        if k % int(10 * rate_hz) == int(5 * rate_hz):
            stall_until = send + 0.150
        rx = max(send + 0.001 + rng.expovariate(1 / 0.0015), stall_until)
        yield 42.0 + (send - 100.0) * (1.0 + skew), rx, send


@pytest.mark.parametrize("skew", [-0.05, -0.02, -0.015, 0.0, 0.02, 0.05])
def test_clock_map_follows_a_remote_clock_drifting_by_percent(skew):
    # GIVEN an autopilot clock 2-5 % slower or faster than ours (PX4 SITL: 1.5 % slower,
    #       measured), jittery latency and 150 ms stalls, 250 Hz for 60 s
    # WHEN each sample is mapped as it arrives
    cm = ClockMap()
    worst = 0.0
    for remote, rx, send in _simulate_clock(skew, 60.0, 250.0, seed=1):
        cm.update(remote, rx)
        mapped = cm.to_local(remote)
        # THEN no sample is ever mapped to after its own arrival
        assert mapped <= rx + 1e-9
        # AND after 2 s it maps to its send time plus the least latency (1 ms) within 2 ms
        # (an offset-only map is off by |skew| x its window: 300 ms for 10 s at 3 %)
        if send > 102.0:
            worst = max(worst, abs(mapped - (send + 0.001)))
    assert worst < 0.002, worst
    assert cm.skew == pytest.approx(1 / (1 + skew) - 1, abs=2e-4)


def test_clock_map_follows_a_crystal_50_ppm_off_for_hours():
    # GIVEN a flight controller's crystal 50 ppm fast, for three hours (50 Hz samples)
    cm = ClockMap()
    worst = 0.0
    for remote, rx, send in _simulate_clock(50e-6, 3 * 3600.0, 50.0, seed=2):
        cm.update(remote, rx)
        if send > 102.0:
            worst = max(worst, abs(cm.to_local(remote) - (send + 0.001)))
    # THEN the map never strays by more than 2 ms (the clocks part by 0.54 s in that time)
    assert worst < 0.002, worst


def _pos(t_ms, p=(1.0, 2.0, -3.0), v=(0.5, 0.0, 0.0)):
    return mavlink.MAVLink_local_position_ned_message(t_ms, *p, *v)


def _att(t_ms, q=(1.0, 0.0, 0.0, 0.0), w=(0.0, 0.0, 0.1)):
    return mavlink.MAVLink_attitude_quaternion_message(t_ms, *q, *w, [0.0] * 4)


def _imu(t_us, acc=(0.0, 0.0, -9.80665)):
    return mavlink.MAVLink_highres_imu_message(t_us, *acc, 0.0, 0.0, 0.1, 0, 0, 0, 0, 0, 0,
                                               0, 0, 0)


def test_intake_builds_state_once_position_and_attitude_known():
    # GIVEN position at boot time 1.000 s, then IMU, then attitude at 1.004 s
    # WHEN handled (received 1 ms after each stamp, local clock = boot time + 10 s)
    # THEN no state until attitude arrives; then a state stamped 1.004 + 10.001 = 11.005 s
    #      (mapped: remote time + the least offset seen, which includes the 1 ms latency), with
    #      NED acceleration R f + g e3 = 0 for a level vehicle reading -g on z, and the
    #      position carried 4 ms forward at 0.5 m/s: x = 1.002 m.
    intake = TelemetryIntake()
    assert intake.handle(_pos(1000), 11.001) is None
    assert intake.handle(_imu(1_002_000), 11.003) is None
    st = intake.handle(_att(1004), 11.005)
    assert st is not None
    assert st.t_s == pytest.approx(11.005, abs=1e-9)
    assert st.position_m == pytest.approx((1.002, 2.0, -3.0), abs=1e-12)
    assert st.velocity_m_s == pytest.approx((0.5, 0.0, 0.0), abs=1e-12)
    assert st.acceleration_m_s2 == pytest.approx((0.0, 0.0, 0.0), abs=1e-9)
    assert st.body_rates_rad_s == pytest.approx((0.0, 0.0, 0.1))
    # A new position sample is stored, not a tick: the next attitude sample carries it.
    assert intake.handle(_pos(1008, p=(1.1, 2.0, -3.0)), 11.009) is None
    st2 = intake.handle(_att(1008), 11.009)
    assert st2.t_s == pytest.approx(11.009, abs=1e-9) and st2.position_m[0] == 1.1


def test_intake_carries_the_previous_tick_position_to_the_attitude_time():
    # GIVEN ArduPilot's order within a tick (ATTITUDE_QUATERNION, LOCAL_POSITION_NED,
    #       HIGHRES_IMU, all stamped alike): tick A at 2.000 s, then the attitude of tick
    #       B at 2.005 s, before B's position; at A the vehicle is at x 4 m moving 7 m/s
    #       north and accelerating 2 m/s^2 north (specific force (2, 0, -g), level)
    intake = TelemetryIntake()
    intake.handle(_att(2000), 12.0)
    intake.handle(_pos(2000, p=(4.0, 0.0, -10.0), v=(7.0, 0.0, 0.0)), 12.0)
    intake.handle(_imu(2_000_000, acc=(2.0, 0.0, -9.80665)), 12.0)
    # WHEN B's attitude ticks the loop
    st = intake.handle(_att(2005), 12.005)
    # THEN the state at 2.005 s has A's position carried 5 ms forward: x = 4 + 7 0.005 +
    #      2 0.005^2 / 2 = 4.035025 m, vx = 7 + 2 0.005 = 7.01 m/s (not 4 m: 3.5 cm behind)
    assert st.position_m == pytest.approx((4.035025, 0.0, -10.0), abs=1e-9)
    assert st.velocity_m_s == pytest.approx((7.01, 0.0, 0.0), abs=1e-9)
    # AND a position older than 20 ms is not extrapolated (the watchdog judges it)
    st = intake.handle(_att(2030), 12.030)
    assert st.position_m == pytest.approx((4.0, 0.0, -10.0), abs=1e-12)


def test_intake_rejects_nan_and_non_unit_quaternions():
    intake = TelemetryIntake()
    intake.handle(_pos(1000), 5.0)
    assert intake.handle(_pos(1004, p=(math.nan, 0.0, 0.0)), 5.004) is None
    assert intake.handle(_att(1004, q=(2.0, 0.0, 0.0, 0.0)), 5.004) is None
    assert intake.rejected == 2
    assert intake.state() is None  # attitude never accepted


def test_intake_ignores_odometry():
    # GIVEN PX4's ODOMETRY (30 Hz, stamped timestamp_sample) besides the pose and attitude
    #       streams (stamped with the publication time)
    c = math.cos(math.pi / 4)
    odom = mavlink.MAVLink_odometry_message(
        2_000_000, 1, 12, 9.0, 9.0, -5.0, [c, 0.0, 0.0, c], 2.0, 0.0, 0.0, 0.0, 0.0, 0.0,
        [math.nan] * 21, [math.nan] * 21, 0, 0, 0)
    intake = TelemetryIntake()
    intake.handle(_pos(1996), 3.0)
    intake.handle(_att(1996), 3.0)
    # WHEN it arrives THEN it is no tick and changes nothing of the picture
    assert intake.handle(odom, 3.001) is None
    assert intake.state().position_m == (1.0, 2.0, -3.0)
    assert intake.state().attitude_q == (1.0, 0.0, 0.0, 0.0)


def test_stream_rate_and_age_tracked():
    intake = TelemetryIntake()
    for k in range(50):
        intake.handle(_pos(1000 + 10 * k), 1.0 + 0.01 * k)
        intake.handle(_att(1000 + 10 * k), 1.0 + 0.01 * k)
    assert intake.rate_hz("LOCAL_POSITION_NED") == pytest.approx(100.0, rel=0.01)
    # Last samples at boot 1.49 s -> local 1.49 s; at local 1.6 s they are 0.11 s old.
    assert intake.age_s(1.6) == pytest.approx(0.11, abs=1e-6)


def test_stream_rate_is_per_second_of_the_autopilots_clock():
    # GIVEN positions stamped 8 ms apart (125 Hz) from a SITL running at 0.8 x real time
    #       (they arrive 10 ms apart: 100 Hz of wall time) ...
    slow = TelemetryIntake()
    for k in range(200):
        slow.handle(_pos(1000 + 8 * k), 1.0 + 0.010 * k)
    # ... and from an autopilot in real time over a link that loses every other sample
    lossy = TelemetryIntake()
    for k in range(0, 200, 2):
        lossy.handle(_pos(1000 + 8 * k), 1.0 + 0.008 * k)
    # THEN the first counts 125 Hz (as many samples per second of its physics as ever), the
    #      second 62.5 Hz
    assert slow.rate_hz("LOCAL_POSITION_NED") == pytest.approx(125.0, rel=0.01)
    assert lossy.rate_hz("LOCAL_POSITION_NED") == pytest.approx(62.5, rel=0.01)


def test_geofence_box_and_cylinder():
    box = Geofence("box", (-20.0, -20.0, -30.0), (20.0, 20.0, 0.0), margin_m=1.0)
    assert box.violation((0.0, 0.0, -10.0)) is None
    assert "north" in box.violation((21.0, 0.0, -10.0))
    assert "down" in box.violation((0.0, 0.0, -31.0))
    cyl = Geofence("cylinder", (0.0, 0.0, -30.0), (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), 15.0)
    assert cyl.violation((10.0, 10.0, -5.0)) is None
    assert "radius" in cyl.violation((11.0, 11.0, -5.0))


def test_geofence_checks_the_whole_trajectory_with_margin():
    # GIVEN the 10.2 m aggressive circle around the origin at 20 m
    circle = Circle((0.0, 0.0, -20.0), 10.2, 14.3, 5.0, 12.0)
    # THEN a 12 m cylinder fence with 1 m margin admits it, an 11 m one does not.
    ok = Geofence("cylinder", (0, 0, -40.0), (0, 0, 0.0), (0.0, 0.0, 0.0), 12.0, 1.0)
    assert ok.check_trajectory(circle) is None
    tight = Geofence("cylinder", (0, 0, -40.0), (0, 0, 0.0), (0.0, 0.0, 0.0), 11.0, 1.0)
    breach = tight.check_trajectory(circle)
    assert breach is not None and "radius" in breach.reason
    assert Geofence("box", (-5, -5, -15.0), (5, 5, 0.0)).check_trajectory(
        Hover((0.0, 0.0, -20.0), 1.0)) is not None


def test_geofence_table_errors_name_key():
    with pytest.raises(ConfigError, match=r"p.toml: geofence.min_m\[0\]"):
        geofence_from_table({"kind": "box", "min_m": [5, 0, -5], "max_m": [1, 1, 0]}, "p.toml")
    with pytest.raises(ConfigError, match="geofence.kind"):
        geofence_from_table({"kind": "sphere"}, "p.toml")


def test_tlog_is_readable_by_pymavlink(tmp_path):
    # GIVEN heartbeats and a position written with TlogWriter
    # WHEN pymavlink opens the .tlog
    # THEN it reads the same messages back with their timestamps.
    path = tmp_path / "flight.tlog"
    log = TlogWriter(path)
    hb = mavlink.MAVLink_heartbeat_message(2, 12, 0, 0, 4, 3)
    log.write(hb.pack(MAV), unix_time_s=1_700_000_000.0)
    log.write(_pos(1234).pack(MAV), unix_time_s=1_700_000_000.5)
    log.close()
    log.close()  # idempotent
    conn = mavutil.mavlink_connection(str(path))
    m1 = conn.recv_match(blocking=False)
    m2 = conn.recv_match(blocking=False)
    assert m1.get_type() == "HEARTBEAT" and m2.get_type() == "LOCAL_POSITION_NED"
    assert m2.time_boot_ms == 1234
    assert m2._timestamp == pytest.approx(1_700_000_000.5)


def test_trace_writer_rejects_wrong_width_and_flushes(tmp_path):
    tr = TraceWriter(tmp_path / "t.csv", ["t_s", "x_m"])
    tr.write([0.0, 1.0])
    with pytest.raises(ValueError, match="2 columns"):
        tr.write([0.0])
    tr.close()
    assert (tmp_path / "t.csv").read_text().splitlines() == ["t_s,x_m", "0.0,1.0"]


def test_trace_utc_column_follows_the_system_clock_when_it_is_set(tmp_path, monkeypatch):
    # GIVEN a trace with a UTC column from its monotonic t_s, on a computer whose system
    #       clock reads 1000 s behind (a Pi without a real-time clock, before NTP)
    import offboard.companion.trace as trace_module
    mono = [50.0]
    wall = [1_700_000_000.0 - 1000.0]
    monkeypatch.setattr(trace_module.time, "monotonic", lambda: mono[0])
    monkeypatch.setattr(trace_module.time, "time", lambda: wall[0])
    tr = TraceWriter(tmp_path / "t.csv", ["t_s", "x_m"], utc_of="t_s")
    tr.write((49.9, 1.0))
    tr.drain()
    # WHEN NTP sets the clock (+1000 s) and 1 s of monotonic time passes
    wall[0] += 1000.0 + 1.0
    mono[0] += 1.0
    tr.write((50.9, 2.0))
    tr.close()
    # THEN each row's UTC is its t_s on the system clock as it read at the drain
    lines = (tmp_path / "t.csv").read_text().splitlines()
    assert lines[0] == "t_s,x_m,utc_s"
    utc = [float(line.split(",")[2]) for line in lines[1:]]
    assert utc[0] == pytest.approx(1_700_000_000.0 - 1000.0 - 0.1)
    assert utc[1] == pytest.approx(1_700_000_000.0 + 0.9)


def test_trace_rows_are_written_by_the_drain_task_and_none_lost_at_close(tmp_path):
    # GIVEN a trace whose drain task runs every 10 ms
    path = tmp_path / "t.csv"

    async def scenario():
        tr = TraceWriter(path, ["t_s", "x_m"], flush_s=0.01)
        task = asyncio.create_task(tr.run())
        for i in range(100):  # WHEN rows are written from the (simulated) receive path
            tr.write((i * 0.004, float(i)))
        on_disk_before = len(path.read_text().splitlines())
        await asyncio.sleep(0.05)
        # THEN write() itself wrote nothing (at most the header is on disk), the task wrote
        # them all
        drained = len(path.read_text().splitlines())
        tr.write((0.4, 100.0))  # and a row still pending at close is written by close()
        task.cancel()
        tr.close()
        return on_disk_before, drained

    before, drained = asyncio.run(scenario())
    assert before <= 1 and drained == 101
    lines = path.read_text().splitlines()
    assert len(lines) == 102 and lines[-1] == "0.4,100.0"


def test_states_carry_the_autopilots_clock_for_dt_and_the_reference():
    # GIVEN an autopilot whose clock (its simulated world's) runs at 0.8 x ours, as PX4 SITL's
    #       SIH on a loaded host: a sample every 4 ms of its time, 5 ms of ours, 1 ms late
    intake = TelemetryIntake()
    for k in range(400):
        stamp_ms = 1000 + 4 * k
        local = 50.0 + 0.005 * k + 0.001
        intake.handle(_pos(stamp_ms), local)
        st = intake.handle(_att(stamp_ms), local)
    # THEN each state carries its own stamp: consecutive states are 4 ms apart on the
    # vehicle's clock (dt), though 5 ms apart on ours
    assert st.vehicle_time_s == pytest.approx(1.000 + 4 * 399 / 1000, abs=1e-9)
    assert st.t_s == pytest.approx(50.0 + 0.005 * 399 + 0.001, abs=2e-4)
    # AND the vehicle's clock now is found from ours by the clock map's inverse: half a
    # second of ours later, 0.4 s of the vehicle's have passed
    now = 50.0 + 0.005 * 399 + 0.001
    assert intake.vehicle_now_s(now + 0.5) - intake.vehicle_now_s(now) == pytest.approx(
        0.4, abs=1e-3)
    assert intake.clock.to_local(intake.clock.to_remote(now)) == pytest.approx(now, abs=1e-9)


def test_two_flights_in_one_second_never_share_a_log(tmp_path, monkeypatch):
    # GIVEN a clock stuck on one second (two runs within it, or a Pi without a clock that
    #       restarts at the same time)
    import offboard.companion.app as app

    monkeypatch.setattr(app.time, "strftime", lambda fmt: "20260101-000000")
    # WHEN three flights open their logs
    logs = [app._new_tlog(tmp_path) for _ in range(3)]
    # THEN each has its own new files, numbered, and none was appended to another's
    assert [stamp for _, stamp in logs] == ["20260101-000000", "20260101-000000-2",
                                            "20260101-000000-3"]
    for tlog, _ in logs:
        tlog.close()
    with pytest.raises(FileExistsError):
        TlogWriter(tmp_path / "flight-20260101-000000.tlog", exclusive=True)


def test_a_serial_device_that_appears_later_is_waited_for(tmp_path):
    # GIVEN a flight controller on USB that is not there yet (its device appears 1 s after
    #       the companion starts: a pseudo-terminal, linked where the URL points)
    import asyncio
    import os

    from offboard.companion.app import _open_vehicle_link

    device = tmp_path / "ttyFC"
    lines: list[str] = []

    async def scenario():
        master, slave = os.openpty()
        loop = asyncio.get_running_loop()
        loop.call_later(1.0, os.symlink, os.ttyname(slave), device)
        try:
            # WHEN the companion opens the link
            link = await _open_vehicle_link(f"serial://{device}:921600", 5.0, lines.append)
            link.close()
            return True
        finally:
            os.close(master)
            os.close(slave)

    # THEN it waits, says so, and opens it once there
    assert asyncio.run(asyncio.wait_for(scenario(), 10.0))
    assert any("retrying every 1 s" in line for line in lines), lines
    # ... while a device that exists but cannot be opened is an error at once
    (tmp_path / "not_a_tty").write_text("")
    with pytest.raises(ConnectionError):
        asyncio.run(_open_vehicle_link(f"serial://{tmp_path / 'not_a_tty'}:921600", 5.0,
                                       lines.append))


def test_link_budget_counts_mavlink2_frames_and_fits_the_rate_to_the_baud():
    from offboard.companion import link_budget as lb
    # frame = payload (the message definitions' field sizes) + 12 (MAVLink 2 header, CRC)
    #   LOCAL_POSITION_NED: uint32 + 6 float = 28; ATTITUDE_QUATERNION: uint32 + 7 float
    #   + float[4] repr_offset_q = 48; HIGHRES_IMU: uint64 + 13 float + uint16 + uint8 id
    #   = 63; SET_ATTITUDE_TARGET: uint32 + float[4] + 4 float + 3 uint8 = 39 (+ float[3]
    #   thrust_body where the dialect has it)
    assert lb.frame_bytes("LOCAL_POSITION_NED") == 40
    assert lb.frame_bytes("ATTITUDE_QUATERNION") == 60
    assert lb.frame_bytes("HIGHRES_IMU") == 75
    assert lb.frame_bytes("SET_ATTITUDE_TARGET") in (51, 63)
    assert lb.frame_bytes("HEARTBEAT", signed=True) == 9 + 12 + 13
    # 921600 baud = 92160 B/s each way; 250 Hz of the three control streams is 43750 B/s
    full = lb.plan(921600, 250.0, 100.0)
    assert full.stream_hz == 250.0 and 43_750 < full.down_b_s < 0.8 * 92_160
    # 230400 baud = 23040 B/s: 100 Hz is 17500 B/s of them (+ health), 125 Hz 21875: too much
    assert lb.plan(230400, 250.0, 100.0).stream_hz == 100.0
    assert "slowed to fit" in lb.plan(230400, 250.0, 100.0).describe()
    # 115200 = 11520 B/s < 17500: refused, saying what to set
    refused = lb.plan(115200, 250.0, 100.0)
    assert refused.stream_hz is None and "921600" in refused.describe()
    # signing adds 13 B a frame: 230400 no longer carries 100 Hz (22 kB/s > 80 %)
    assert lb.plan(230400, 250.0, 100.0, signed=True).stream_hz is None
