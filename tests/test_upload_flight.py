"""End to end: a ground station uploads a QGC mission to the companion over MAVLink, and
the companion flies it on the bundled plant, passing every waypoint."""

from __future__ import annotations

import asyncio
import csv
import math
from pathlib import Path

import pytest

from offboard.companion.app import fly, free_udp_port
from offboard.mavlink import open_link
from offboard.mission.upload import upload_file
from tests.plant_process import Plant, _run, _when, assert_done

DATA = Path(__file__).parent / "data"
TOLERANCE_M = 0.5  # stated pass-through tolerance of a waypoint (m)


# The plant's estimator origin: PX4 SITL's default location at 0 m AMSL (sitl_plant's
# ORIGIN_LAT_DEG/LON_DEG, HOME_ALT_AMSL_M); its home is there too.
# desk_triangle.waypoints was "planned at the desk": its home (item 0) is 47.398500 N,
# 8.546500 E, 2 m AMSL, 84 m north and 68 m east of where the vehicle stands. Its
# waypoints as the vehicle must fly them, relative to the origin, by hand: at 47.3977 N
# one degree of latitude is 111178.6 m and one of longitude 75489.7 m (WGS84 meridian and
# parallel radii there: 6370064 m, 6389735 m x cos 47.3977). 0.000180 deg lat = 20.01 m,
# 0.000266 deg lon = 20.08 m. Items 3 and 4 are 4 and 5 m above home (relative frame),
# item 5 is 5 m AMSL (home at 0 m AMSL: 5 m up). Take-off (item 1) climbs at home, 4 m.
DESK_TRIANGLE_NED_M = [(0.0, 0.0, -4.0), (20.01, 0.0, -4.0), (20.01, 20.08, -5.0),
                       (0.0, 20.08, -5.0)]


def test_uploaded_waypoints_are_flown_where_they_are_on_the_map(tmp_path):
    # GIVEN the plant, a companion waiting for an upload on its ground-station link, and a
    #       QGC WPL 110 file whose planned home is 108 m from the vehicle: take off to 4 m,
    #       a 20 m x 20 m dog-leg at 6 m/s
    # WHEN `offboard upload` sends it (accepted) and the companion flies it at once
    # THEN the flight completes and the vehicle passes within 0.5 m of every waypoint at
    #      its place relative to the vehicle's own origin (not the plan's home).
    plant = Plant("px4", tmp_path)
    gcs_port = free_udp_port()
    path = DATA / "desk_triangle.waypoints"

    async def scenario():
        args = plant.args(await_upload=True, start_on_upload=True,
                          gcs_connect=f"udpin://127.0.0.1:{gcs_port}", upload_timeout_s=30.0)
        task = asyncio.create_task(fly(args, log=plant.log))
        await _when(plant, "vehicle origin at ")
        result = await upload_file(f"udpout://127.0.0.1:{gcs_port}", path)
        assert result.ok, result
        return await task

    try:
        s = _run(scenario(), 120.0)
    finally:
        plant.stop()
    assert_done(s)
    with open(s["trace"]) as f:
        pos = [(float(r["x_m"]), float(r["y_m"]), float(r["z_m"])) for r in csv.DictReader(f)]
    for w in DESK_TRIANGLE_NED_M:
        miss = min(math.dist(w, p) for p in pos)
        assert miss < TOLERANCE_M, (w, miss)


@pytest.mark.parametrize("flavor", ["ardupilot", "px4"])
def test_the_autopilots_own_mission_is_read_and_flown_unchanged(tmp_path, flavor):
    # GIVEN the same held-out plan uploaded to the autopilot itself (component 1), as
    #       QGroundControl or Mission Planner upload: to ArduPilot with its home as item 0,
    #       to PX4 without one (PX4 keeps no home item; QGC strips it)
    # WHEN the companion starts with --mission-from-autopilot
    # THEN it reads the mission over the vehicle link, flies it as one trajectory passing
    #      within 0.5 m of every waypoint where it is on the map, and the autopilot's
    #      mission is the same afterwards.
    from offboard.mission.plan_import import load_mission_file
    from offboard.mission.upload import MissionClient, upload

    plant = Plant(flavor, tmp_path)
    items = load_mission_file(DATA / "desk_triangle.waypoints").items
    if flavor == "px4":
        items = items[1:]
    plant_url = f"udpout://127.0.0.1:{plant.plant_port}"

    async def scenario():
        result = await upload(plant_url, items, target_component=1)
        assert result.ok, result
        s = await fly(plant.args(mission_from_autopilot=True), log=plant.log)
        link = await open_link(plant_url)
        try:
            after = await MissionClient(link, 1, 1).download()
        finally:
            link.close()
        return s, after

    try:
        s, after = _run(scenario(), 120.0)
    finally:
        plant.stop()
    assert_done(s)
    assert plant.saw(f"the autopilot's mission: {len(items) + (flavor == 'px4')} items read")
    with open(s["trace"]) as f:
        pos = [(float(r["x_m"]), float(r["y_m"]), float(r["z_m"])) for r in csv.DictReader(f)]
    for w in DESK_TRIANGLE_NED_M:
        miss = min(math.dist(w, p) for p in pos)
        assert miss < TOLERANCE_M, (w, miss)
    assert [(i.command, i.x, i.y, i.z) for i in after] == [
        (i.command, i.x, i.y, i.z) for i in items]
