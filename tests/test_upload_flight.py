"""End to end: a ground station uploads a QGC mission to the companion over MAVLink, and
the companion flies it on the bundled plant, passing every waypoint."""

from __future__ import annotations

import asyncio
import csv
import math
from pathlib import Path

from offboard.companion.app import fly, free_udp_port
from offboard.mission.plan_import import load_mission_file, to_ned
from offboard.mission.upload import upload_file
from tests.plant_process import Plant, _run, _when

DATA = Path(__file__).parent / "data"
TOLERANCE_M = 0.5  # stated pass-through tolerance of a waypoint (m)


def test_uploaded_waypoints_are_flown_through(tmp_path):
    # GIVEN the plant, a companion waiting for an upload on its ground-station link, and
    #       QGC WPL 110 file: take off to 10 m, a 20 m x 20 m dog-leg at 6 m/s
    # WHEN `offboard upload` sends it (accepted) and the companion flies it at once
    # THEN the flight completes and the vehicle passes within 0.5 m of every waypoint.
    plant = Plant("px4", tmp_path)
    gcs_port = free_udp_port()
    path = DATA / "triangle.waypoints"

    async def scenario():
        args = plant.args(await_upload=True, start_on_upload=True,
                          gcs_connect=f"udpin://127.0.0.1:{gcs_port}", upload_timeout_s=30.0)
        task = asyncio.create_task(fly(args, log=plant.log))
        await _when(plant, "waiting for a mission upload")
        result = await upload_file(f"udpout://127.0.0.1:{gcs_port}", path)
        assert result.ok, result
        return await task

    try:
        s = _run(scenario(), 120.0)
    finally:
        plant.stop()
    assert s["result"] == "done", s
    wps = to_ned(load_mission_file(path).items).waypoints
    with open(s["trace"]) as f:
        pos = [(float(r["x_m"]), float(r["y_m"]), float(r["z_m"])) for r in csv.DictReader(f)]
    for w in wps:
        if w.down_m > -0.5:  # home, on the ground: the take-off and landing handle it
            continue
        miss = min(math.dist((w.north_m, w.east_m, w.down_m), p) for p in pos)
        assert miss < TOLERANCE_M, (w, miss)
