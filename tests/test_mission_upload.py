"""Mission files and the mission protocol: plan_import, MissionServer and the ground-station
client over real UDP sockets on loopback (ephemeral ports), and MAVProxy's ``wp`` module
as a real ground station. Every wait is bounded."""

from __future__ import annotations

import asyncio
import contextlib
import os
import signal
import struct
import sys
import time
from pathlib import Path

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from offboard.mavlink import SigningConfig, open_link
from offboard.mission.plan_import import (
    GeoPoint,
    MissionItem,
    PlanError,
    geodetic_to_ned,
    load_mission_file,
    parse_plan,
    parse_waypoints,
    to_ned,
    trajectory_spec,
)
from offboard.mission.server import (
    FlightCheck,
    MissionRejected,
    MissionResult,
    MissionServerConfig,
    open_mission_server,
    path_validator,
)
from offboard.mission.upload import MissionClient, format_result, upload, upload_file

DATA = Path(__file__).parent / "data"
PLAN = DATA / "square.plan"
WAYPOINTS = DATA / "triangle.waypoints"
KEY = bytes(range(32))
WAIT_S = 3.0
HOME = GeoPoint(47.397742, 8.545594, 488.0)


def run(coro, timeout_s: float = 20.0):
    return asyncio.run(asyncio.wait_for(coro, timeout_s))


async def _server(validate=None, signing=None, **config):
    kwargs = {} if validate is None else {"validate": validate}
    server, link = await open_mission_server(
        "udpin://127.0.0.1:0", MissionServerConfig(**config), signing=signing, **kwargs)
    return server, link, f"udpout://127.0.0.1:{link.local_address[1]}"


async def _expect(link, kind: str, timeout_s: float = WAIT_S, where=None):
    """The next ``kind`` message on ``link`` (others skipped), or None after ``timeout_s``."""
    deadline = time.monotonic() + timeout_s
    while (remaining := deadline - time.monotonic()) > 0:
        try:
            item = await link.recv(timeout_s=remaining)
        except TimeoutError:
            return None
        if item.msg.get_type() == kind and (where is None or where(item.msg)):
            return item.msg
    return None


# -- files ---------------------------------------------------------------------------------

def test_plan_items_and_ned_path():
    # GIVEN the QGC plan: home, takeoff to 10 m, speed 8, two waypoints, speed 4, one more
    m = load_mission_file(PLAN)
    # THEN home is item 0 and the file's 6 items follow
    assert m.home == HOME
    assert [it.command for it in m.items] == [16, 22, 178, 16, 16, 178, 16]
    assert m.items[3].x == 473981920 and m.items[3].frame == 3  # degE7, relative alt
    path = to_ned(m.items)
    n, e, d = (path.waypoints[2].north_m, path.waypoints[2].east_m, path.waypoints[2].down_m)
    # 0.00045 deg of latitude at 47.4 deg: R_M = a(1-e2)/(1-e2 sin^2)^1.5 = 6 367 km
    # -> 0.00045 * pi/180 * 6.3675e6 = 50.03 m north; relative altitude 10 m -> down -10
    assert n == pytest.approx(50.03, abs=0.02) and e == pytest.approx(0.0, abs=1e-6)
    assert d == pytest.approx(-10.0)
    # 0.000665 deg of longitude: R_N cos(lat) = 6.389e6 * 0.6769 -> 50.20 m east
    assert path.waypoints[3].east_m == pytest.approx(50.20, abs=0.02)
    # speeds: none for the takeoff, 8 m/s after the first DO_CHANGE_SPEED, 4 after the second
    assert [w.speed_m_s for w in path.waypoints] == [None, None, 8.0, 8.0, 4.0]
    assert path.segment_speeds_m_s == (None, 8.0, 8.0, 4.0)


def test_waypoints_items_absolute_and_relative_altitude():
    m = load_mission_file(WAYPOINTS)
    assert m.home == HOME and len(m.items) == 6
    path = to_ned(m.items)
    # takeoff without lat/lon climbs on the spot; the last item is AMSL 500 m = 12 m above home
    assert (path.waypoints[1].north_m, path.waypoints[1].down_m) == (0.0, -10.0)
    assert path.waypoints[-1].down_m == pytest.approx(-12.0)
    assert path.waypoints[-1].north_m == pytest.approx(0.0, abs=1e-6)
    assert [w.speed_m_s for w in path.waypoints[2:]] == [6.0, 6.0, 6.0]


def test_flat_earth_matches_small_offsets_and_is_symmetric():
    n, e, d = geodetic_to_ned(HOME.lat_deg, HOME.lon_deg, HOME.alt_amsl_m + 5.0, HOME)
    assert (n, e, d) == (0.0, 0.0, -5.0)
    n1, e1, _ = geodetic_to_ned(HOME.lat_deg + 0.001, HOME.lon_deg - 0.001, 0.0, HOME)
    assert n1 == pytest.approx(111.19, abs=0.05) and e1 == pytest.approx(-75.4, abs=0.1)


@pytest.mark.parametrize(("text", "fragments"), [
    ("QGC WPL 100\n", ["line 1", "bad header", "QGC WPL 110"]),
    ("QGC WPL 110\n0\t1\t0\t16\t0\t0\t0\t0\t47.3\t8.5\t488\t1\n"
     "1\t0\t42\t16\t0\t0\t0\t0\t47.3\t8.5\t10\t1\n", ["line 3 (item 1)", "unknown frame 42"]),
    ("QGC WPL 110\n0\t1\t0\t16\t0\t0\t0\t0\t47.3\t8.5\t488\t1\n"
     "1\t0\t3\t16\t0\t0\t0\t0\tabc\t8.5\t10\t1\n", ["item 1", "x/lat must be a number", "'abc'"]),
    ("QGC WPL 110\n0\t1\t0\t16\t0\t0\t0\t0\t47.3\t8.5\t488\t1\n"
     "1\t0\t3\t16\t0\t0\t0\t0\t0\t0\t10\t1\n", ["item 1", "missing coordinates"]),
    ("QGC WPL 110\n0\t1\t0\t16\t0\t0\t0\t0\t47.3\t8.5\t488\n", ["item 0", "expected 12"]),
    ("QGC WPL 110\n3\t1\t0\t16\t0\t0\t0\t0\t47.3\t8.5\t488\t1\n", ["index 3", "expected 0"]),
])
def test_waypoints_errors_name_file_item_and_field(text, fragments):
    with pytest.raises(PlanError) as info:
        parse_waypoints(text, "bad.waypoints")
    message = str(info.value)
    assert message.startswith("bad.waypoints: ")
    for fragment in fragments:
        assert fragment in message


def _plan(item: dict, home=(47.39, 8.54, 488.0)) -> str:
    import json

    return json.dumps({"fileType": "Plan", "mission": {"items": [item],
                                                      "plannedHomePosition": list(home)}})


@pytest.mark.parametrize(("text", "fragments", "key"), [
    ("{", ["JSON syntax error"], None),
    (_plan({"type": "SimpleItem", "command": 16, "frame": 3,
            "params": [0, 0, 0, 0, 123.0, 8.5, 10]}),
     ["mission.items[0].params[4]", "latitude 123.0", "-90 .. 90"], "mission.items[0].params[4]"),
    (_plan({"type": "SimpleItem", "command": 16, "frame": 99,
            "params": [0, 0, 0, 0, 47.3, 8.5, 10]}),
     ["mission.items[0]", "unknown frame 99"], "mission.items[0].frame"),
    (_plan({"type": "SimpleItem", "command": 16, "frame": 3,
            "params": [0, 0, 0, 0, 47.3, "east", 10]}),
     ["mission.items[0].params[5] must be a number", "'east'"], "mission.items[0].params[5]"),
    (_plan({"type": "ComplexItem", "complexItemType": "survey"}),
     ["mission.items[0]", "'ComplexItem' is not supported"], "mission.items[0].type"),
    (_plan({"type": "SimpleItem", "command": 16, "frame": 3, "params": [0, 0, 0, 0, 47.3, 8.5,
                                                                          10]}, home=(1, 2)),
     ["plannedHomePosition must be [lat, lon, alt_amsl]"], "mission.plannedHomePosition"),
])
def test_plan_errors_name_file_item_and_field(text, fragments, key):
    with pytest.raises(PlanError) as info:
        parse_plan(text, "bad.plan")
    assert str(info.value).startswith("bad.plan: ")
    for fragment in fragments:
        assert fragment in str(info.value)
    assert info.value.key == key


def test_unsupported_command_is_refused_by_to_ned():
    items = load_mission_file(PLAN).items + (MissionItem(7, 2, 183, param1=1),)  # DO_SET_SERVO
    with pytest.raises(PlanError, match="item 7: command 183 is not supported"):
        to_ned(items)


# -- the protocol, client against server --------------------------------------------------

def test_upload_plan_then_download_returns_the_same_items():
    async def main():
        accepted = []
        server, link, url = await _server()
        server.on_accepted = accepted.append
        progress: list[tuple[int, int]] = []
        try:
            result = await upload_file(url, PLAN, progress=lambda k, n: progress.append((k, n)))
            assert result.ok, format_result(result)
            items = load_mission_file(PLAN).items
            assert server.mission == items and accepted == [items]
            assert progress == [(k, 7) for k in range(1, 8)]
            async with _client(url) as client:
                assert await client.download() == items
        finally:
            server.close()
            link.close()

    run(main())


@contextlib.asynccontextmanager
async def _client(url, system_id=255, signing=None):
    link = await open_link(url, system_id=system_id, component_id=190, signing=signing)
    try:
        yield MissionClient(link, 1, 191)
    finally:
        link.close()


def test_upload_waypoints_then_download_and_clear():
    async def main():
        server, link, url = await _server()
        try:
            items = load_mission_file(WAYPOINTS).items
            result = await upload(url, items)
            assert result.result is MissionResult.ACCEPTED and result.items_sent == 6
            async with _client(url) as client:
                assert await client.download() == items
                assert await client.clear() is MissionResult.ACCEPTED
                assert server.mission == () and await client.download() == ()
        finally:
            server.close()
            link.close()

    run(main())


def test_interrupted_upload_keeps_previous_mission_and_server_times_out():
    async def main():
        # GIVEN an accepted mission and a server that re-requests after 0.1 s, twice
        server, link, url = await _server(item_timeout_s=0.1, max_retries=2)
        previous = load_mission_file(PLAN).items
        server.set_mission(previous)
        gcs = await open_link(url, system_id=255, component_id=190)
        try:
            new = load_mission_file(WAYPOINTS).items[:4]
            gcs.send(mavlink.MAVLink_mission_count_message(1, 191, 4))
            # WHEN the ground station answers the first two requests and then goes quiet
            for seq in (0, 1):
                req = await _expect(gcs, "MISSION_REQUEST_INT")
                assert req is not None and req.seq == seq
                it = new[seq]
                gcs.send(mavlink.MAVLink_mission_item_int_message(
                    1, 191, it.seq, it.frame, it.command, it.current, it.autocontinue,
                    *it.params, it.x, it.y, it.z))
            started = time.monotonic()
            requests, ack = [], None
            while ack is None and time.monotonic() - started < WAIT_S:
                item = await gcs.recv(timeout_s=WAIT_S)
                kind = item.msg.get_type()
                if kind == "MISSION_REQUEST_INT":
                    requests.append(item.msg.seq)
                elif kind == "MISSION_ACK":
                    ack = item.msg
            # THEN item 2 was asked for 1 + 2 times, then the upload was cancelled (~0.3 s)
            assert requests == [2, 2, 2]
            assert ack is not None and ack.type == MissionResult.OPERATION_CANCELLED
            assert 0.25 < time.monotonic() - started < 1.0
            assert server.mission == previous and not server.uploading
            assert "timed out waiting for item 2" in server.last_reason
        finally:
            gcs.close()
            server.close()
            link.close()

    run(main())


def test_out_of_sequence_item_is_rerequested_and_legacy_mission_item_accepted():
    async def main():
        server, link, url = await _server(validate=None)
        gcs = await open_link(url, system_id=255, component_id=190)
        try:
            gcs.send(mavlink.MAVLink_mission_count_message(1, 191, 2))
            req = await _expect(gcs, "MISSION_REQUEST_INT")
            assert req.seq == 0

            def legacy(seq):  # MISSION_ITEM: float degrees
                return mavlink.MAVLink_mission_item_message(
                    1, 191, seq, 3, 16, 0, 1, 0, 0, 0, 0, 47.3977, 8.5456, 10.0 + seq)

            gcs.send(legacy(1))  # ahead of the expected item: dropped, 0 asked again
            req = await _expect(gcs, "MISSION_REQUEST_INT")
            assert req.seq == 0
            gcs.send(legacy(0))
            req = await _expect(gcs, "MISSION_REQUEST_INT")
            assert req.seq == 1
            gcs.send(legacy(1))
            ack = await _expect(gcs, "MISSION_ACK")
            assert ack.type == MissionResult.ACCEPTED
            # float32 degrees carry ~7 digits: 47.3977 arrives as 47.3977013 (why
            # MISSION_ITEM_INT exists); encoded as degE7 within 3e-6 deg (0.3 m)
            assert [it.seq for it in server.mission] == [0, 1]
            for it in server.mission:
                assert abs(it.x - 473977000) < 30 and abs(it.y - 85456000) < 30
        finally:
            gcs.close()
            server.close()
            link.close()

    run(main())


def _fence(radius_m: float):
    from offboard.config.geofence import Geofence

    return Geofence("cylinder", (-1e4, -1e4, -100.0), (1e4, 1e4, 0.0), radius_m=radius_m)


def test_mission_outside_the_geofence_is_rejected_with_a_statustext_reason():
    from offboard.trajectory import Limits

    async def main():
        # GIVEN a 40 m fence: the 20 m triangle fits, the 50 m square's item 3 does not
        check = FlightCheck(Limits(), _fence(40.0), default_speed_m_s=5.0)
        server, link, url = await _server(validate=check)
        previous = load_mission_file(WAYPOINTS).items
        try:
            assert (await upload(url, previous)).ok
            accepted_trajectory = check.trajectory
            assert accepted_trajectory is not None
            result = await upload_file(url, PLAN)
            # THEN: MAV_MISSION_INVALID_PARAM5_X (x = latitude of the item), the reason
            # as STATUSTEXT, and the triangle (and its trajectory) still in place
            assert result.result is MissionResult.INVALID_PARAM5_X
            assert "item 3 outside the geofence" in result.reason
            assert "50.03 m from the fence centre, radius 40.00 m" in result.reason
            assert server.mission == previous and check.trajectory is accepted_trajectory
            assert "MAV_MISSION_INVALID_PARAM5_X" in format_result(result)
        finally:
            server.close()
            link.close()

    run(main())


def test_infeasible_mission_is_rejected_as_invalid():
    from offboard.trajectory import Limits

    async def main():
        # GIVEN a vehicle with thrust for hover only (T/W 1.001): any acceleration is too much
        check = FlightCheck(Limits(), None, 5.0, max_thrust_n=1.001 * 9.80665, mass_kg=1.0)
        server, link, url = await _server(validate=check)
        try:
            result = await upload_file(url, WAYPOINTS)
            assert result.result is MissionResult.INVALID
            assert result.reason.startswith("infeasible: ") and "thrust" in result.reason
            assert server.mission == () and check.trajectory is None
        finally:
            server.close()
            link.close()

    run(main())


def test_path_validator_maps_a_rejection_to_its_code():
    def check(path):
        raise MissionRejected(MissionResult.NO_SPACE, f"{len(path.waypoints)} points is too many")

    code, reason = path_validator(check)(load_mission_file(PLAN).items)
    assert (code, reason) == (MissionResult.NO_SPACE, "5 points is too many")


def test_trajectory_spec_from_the_plan():
    from offboard.trajectory import Limits, build_trajectory

    spec = trajectory_spec(to_ned(load_mission_file(PLAN).items), default_speed_m_s=3.0)
    # home left out; takeoff point first; 3 m/s default until the first DO_CHANGE_SPEED
    assert spec["type"] == "waypoints" and len(spec["waypoints_m"]) == 4
    assert spec["waypoints_m"][0] == [0.0, 0.0, -10.0]
    assert spec["speeds_m_s"] == [8.0, 8.0, 4.0]
    trajectory = build_trajectory(spec, "mission", Limits())
    end = trajectory.sample(trajectory.duration_s).position_m
    assert end == pytest.approx(tuple(spec["waypoints_m"][-1]), abs=1e-6)


def test_default_validator_refuses_an_unsupported_command():
    async def main():
        server, link, url = await _server()
        try:
            items = load_mission_file(PLAN).items + (MissionItem(7, 2, 183, param1=1),)
            result = await upload(url, items)
            assert result.result is MissionResult.UNSUPPORTED
            assert "command 183 is not supported" in result.reason
            assert server.mission == ()
        finally:
            server.close()
            link.close()

    run(main())


def test_upload_from_a_system_not_allowed_is_denied():
    async def main():
        server, link, url = await _server(allowed_systems={255})
        try:
            result = await upload(url, load_mission_file(PLAN).items, system_id=42)
            assert result.result is MissionResult.DENIED and result.items_sent == 0
            assert "system 42 is not an allowed ground station" in result.reason
            assert server.mission == ()
        finally:
            server.close()
            link.close()

    run(main())


def test_upload_while_flying_is_denied_unless_allowed():
    async def main():
        server, link, url = await _server()
        items = load_mission_file(PLAN).items
        try:
            server.flying = True
            result = await upload(url, items)
            assert result.result is MissionResult.DENIED and "flying" in result.reason
            async with _client(url) as client:
                assert await client.clear() is MissionResult.DENIED
            server.allow_upload_in_flight = True
            assert (await upload(url, items)).ok and server.mission == items
        finally:
            server.close()
            link.close()

    run(main())


def test_signed_only_when_a_key_is_configured():
    async def main():
        # the codec lets unsigned frames through (e.g. a radio's), the server must not
        signing = SigningConfig(KEY, allow_unsigned=lambda msg_id: True)
        server, link, url = await _server(signing=signing, require_signed=True)
        items = load_mission_file(PLAN).items
        try:
            result = await upload(url, items)
            assert result.result is MissionResult.DENIED and "unsigned" in result.reason
            assert (await upload(url, items, signing=SigningConfig(KEY, link_id=1))).ok
            assert server.mission == items
        finally:
            server.close()
            link.close()

    run(main())


def test_mission_start_is_acked_and_triggers_the_callback():
    async def main():
        server, link, url = await _server()
        starts = []
        server.on_start = lambda first, last: starts.append((first, last))
        try:
            async with _client(url) as client:
                assert await client.start_mission() == 2  # MAV_RESULT_DENIED: no mission
                assert starts == []
                assert (await client.upload(load_mission_file(PLAN).items)).ok
                waiter = asyncio.ensure_future(server.wait_start(WAIT_S))
                await asyncio.sleep(0)
                assert await client.start_mission(1, 6) == 0  # MAV_RESULT_ACCEPTED
                assert await waiter == (1, 6) and starts == [(1, 6)]
                # a start that arrives before anyone waits is not missed with ``since``
                before = server.start_count
                assert await client.start_mission() == 0
                assert await server.wait_start(WAIT_S, since=before) == (0, 0)
                assert starts == [(1, 6), (0, 0)]
        finally:
            server.close()
            link.close()

    run(main())


def test_wait_accepted_resolves_on_upload():
    async def main():
        server, link, url = await _server()
        try:
            waiter = asyncio.ensure_future(server.wait_accepted(WAIT_S))
            await asyncio.sleep(0)
            assert (await upload_file(url, WAYPOINTS)).ok
            assert await waiter == load_mission_file(WAYPOINTS).items
        finally:
            server.close()
            link.close()

    run(main())


def test_upload_to_nobody_times_out_with_a_result():
    async def main():
        quiet = await open_link("udpin://127.0.0.1:0")  # bound, never answers
        try:
            url = f"udpout://127.0.0.1:{quiet.local_address[1]}"
            result = await upload(url, load_mission_file(PLAN).items, timeout_s=0.05, retries=2)
            assert result.timed_out and result.result is MissionResult.OPERATION_CANCELLED
            assert "no answer" in format_result(result)
        finally:
            quiet.close()

    run(main())


@pytest.mark.parametrize("path", [PLAN, WAYPOINTS], ids=["plan", "waypoints"])
def test_offboard_upload_command(path):
    async def main():
        server, link, url = await _server()
        try:
            proc = await asyncio.create_subprocess_exec(
                sys.executable, "-m", "offboard.cli", "upload", "--connect", url, str(path),
                stdout=asyncio.subprocess.PIPE, stderr=asyncio.subprocess.STDOUT)
            out, _ = await asyncio.wait_for(proc.communicate(), 20.0)
            return proc.returncode, out.decode(), server.mission
        finally:
            server.close()
            link.close()

    code, out, mission = run(main(), timeout_s=30.0)
    assert code == 0, out
    assert "MAV_MISSION_ACCEPTED" in out and mission == load_mission_file(path).items


# -- MAVProxy as the ground station ----------------------------------------------------------

MAVPROXY = Path(sys.executable).parent / "mavproxy.py"


@pytest.mark.skipif(not MAVPROXY.exists(), reason="MAVProxy not installed in the venv")
@pytest.mark.parametrize("path", [WAYPOINTS, PLAN], ids=["waypoints", "plan"])
def test_mavproxy_wp_load_uploads_to_the_companion(path, tmp_path):
    if path.suffix == ".plan":
        # MAVProxy's ``wp load`` reads QGC WPL text; give it the plan's items in that form
        from offboard.mission.plan_import import format_items

        wpl = tmp_path / "plan.waypoints"
        wpl.write_text(format_items(load_mission_file(path).items))
        upload_path = wpl
    else:
        upload_path = path
    expected = load_mission_file(path).items

    async def main(out):
        server, link, _ = await _server()
        port = link.local_address[1]
        # the companion announces itself so MAVProxy has a vehicle to talk to
        heartbeat = mavlink.MAVLink_heartbeat_message(18, 8, 0, 0, 4, 3)

        async def beat():
            while True:
                link.send(heartbeat)
                await asyncio.sleep(0.2)

        cmd = [sys.executable, str(MAVPROXY), f"--master=udpout:127.0.0.1:{port}",
               "--target-system=1", "--target-component=191", "--source-system=255",
               "--daemon", "--non-interactive", "--nowait",
               f"--state-basedir={tmp_path}", f"--cmd=wp load {upload_path}"]
        env = dict(os.environ, HOME=str(tmp_path), MAVLINK20="1")
        proc = await asyncio.create_subprocess_exec(
            *cmd, stdin=asyncio.subprocess.DEVNULL, stdout=out,
            stderr=asyncio.subprocess.STDOUT, cwd=tmp_path, env=env, start_new_session=True)
        beater = asyncio.ensure_future(beat())
        try:
            try:
                got = await server.wait_accepted(25.0)
            except TimeoutError:
                got = None
            return got, server.last_result, server.last_reason
        finally:
            beater.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await beater
            server.close()
            link.close()
            await _stop(proc)

    out_path = tmp_path / "mavproxy.out"
    with out_path.open("wb") as out:
        got, result, reason = run(main(out), timeout_s=40.0)
    output = out_path.read_text(errors="replace")
    assert got is not None, f"MAVProxy upload not accepted: {result} {reason}\n{output}"
    assert f"Sent all {len(expected)} waypoints" in output, output
    # MAVProxy encodes degE7 with int() (truncation: 8.546259 -> 85462589), we round:
    # x/y may differ by 1e-7 deg (1 cm); every other field is equal
    assert len(got) == len(expected)
    for a, b in zip(_as_float32(got), _as_float32(expected), strict=True):
        assert a[:8] + a[10:] == b[:8] + b[10:]
        assert abs(a[8] - b[8]) <= 1 and abs(a[9] - b[9]) <= 1


def _as_float32(items):
    """MAVLink carries params and z as float32."""
    def f(v):
        return struct.unpack("<f", struct.pack("<f", v))[0]

    return [(it.seq, it.frame, it.command, it.autocontinue, *(f(p) for p in it.params),
             it.x, it.y, f(it.z)) for it in items]


async def _stop(proc) -> None:
    """SIGTERM MAVProxy's process group (it forks helpers), SIGKILL after 5 s."""
    if proc.returncode is None:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(proc.pid, signal.SIGTERM)
        try:
            await asyncio.wait_for(proc.wait(), 5.0)
        except TimeoutError:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(proc.pid, signal.SIGKILL)
            await asyncio.wait_for(proc.wait(), 5.0)
