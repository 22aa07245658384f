"""Global waypoints in the vehicle's own frame (its estimator origin and home), not the
plan's home. Expected positions are computed by hand (see each comment)."""

from __future__ import annotations

import pytest

from offboard.companion.vehicle import AutopilotStatus, vehicle_frame
from offboard.config.geofence import Geofence
from offboard.mission.plan_import import GeoPoint, LocalFrame, MissionItem, to_ned
from offboard.mission.server import FlightCheck, MissionResult
from offboard.trajectory import Limits

# At 47.3977 N: 111178.6 m per degree of latitude, 75489.7 m per degree of longitude
# (WGS84 radii 6370064 m meridian, 6389735 m x cos(47.3977) parallel).
ORIGIN = GeoPoint(47.397742, 8.545594, 488.0)  # the estimator's origin (GPS_GLOBAL_ORIGIN)
HOME = GeoPoint(47.397742, 8.545860, 490.0)  # HOME_POSITION: 20.08 m east, 2 m higher
PLAN_HOME = GeoPoint(47.398500, 8.546500, 510.0)  # where the plan was made: elsewhere


def _item(seq, command, frame, lat, lon, z):
    return MissionItem(seq=seq, frame=frame, command=command, current=int(seq == 0),
                       autocontinue=1, param1=0.0, param2=0.0, param3=0.0, param4=0.0,
                       x=int(round(lat * 1e7)), y=int(round(lon * 1e7)), z=z)


ITEMS = [
    _item(0, 16, 0, PLAN_HOME.lat_deg, PLAN_HOME.lon_deg, PLAN_HOME.alt_amsl_m),
    _item(1, 22, 3, 0.0, 0.0, 10.0),  # take-off to 10 m above home, where it is
    _item(2, 16, 3, 47.397922, 8.545594, 10.0),  # relative: 10 m above home (490 m)
    _item(3, 16, 0, 47.397922, 8.545860, 500.0),  # AMSL 500 m
    _item(4, 20, 3, 0.0, 0.0, 0.0),  # RETURN_TO_LAUNCH
]


def test_waypoints_are_placed_relative_to_the_vehicle_origin_and_home():
    path = to_ned(ITEMS, frame=LocalFrame(ORIGIN, HOME))
    got = [(w.north_m, w.east_m, w.down_m) for w in path.waypoints]
    expected = [
        (0.0, 20.08, -2.0),    # home: 20.08 m east of the origin, 490 - 488 = 2 m above it
        (0.0, 20.08, -12.0),   # take-off at home to 10 m above home: 500 m AMSL
        (20.01, 0.0, -12.0),   # 0.000180 deg north; 10 m above home = 500 m AMSL
        (20.01, 20.08, -12.0),  # AMSL 500 m: 12 m above the origin
        (0.0, 20.08, -12.0),   # RTL: back above home at the current height
    ]
    for g, e in zip(got, expected, strict=True):
        assert g == pytest.approx(e, abs=0.01)


def test_without_a_frame_the_plans_home_is_the_origin():
    path = to_ned(ITEMS)
    # item 2 relative to the plan's home: 0.000578 deg south (64.26 m), 0.000906 deg west
    # (68.39 m); 10 m above it
    w = path.waypoints[2]
    assert (w.north_m, w.east_m, w.down_m) == pytest.approx((-64.26, -68.39, -10.0), abs=0.01)


def test_vehicle_frame_from_the_autopilots_messages():
    st = AutopilotStatus()
    assert vehicle_frame(st) is None  # no GPS_GLOBAL_ORIGIN yet
    st.origin = (ORIGIN.lat_deg, ORIGIN.lon_deg, ORIGIN.alt_amsl_m)
    assert vehicle_frame(st) == LocalFrame(ORIGIN, ORIGIN)  # home = origin until told
    st.home = (HOME.lat_deg, HOME.lon_deg, HOME.alt_amsl_m)
    assert vehicle_frame(st) == LocalFrame(ORIGIN, HOME)


def test_on_the_ground_home_is_where_the_vehicle_takes_off():
    # GIVEN PX4's HOME_POSITION 2 m above and 20 m east of the origin, and the vehicle on the
    # ground, disarmed, 11.12 m north and 7.55 m east of the origin, 0.3 m below it
    st = AutopilotStatus(origin=(ORIGIN.lat_deg, ORIGIN.lon_deg, ORIGIN.alt_amsl_m),
                         home=(HOME.lat_deg, HOME.lon_deg, HOME.alt_amsl_m), landed_state=1)
    # WHEN a plan's relative-altitude waypoint is placed
    frame = vehicle_frame(st, (11.12, 7.55, 0.3))
    path = to_ned(ITEMS, frame=frame)
    # THEN it is 10 m above where the vehicle stands (the autopilot sets home there when it
    # arms), and the path starts there: 0.0001 deg north is 11.12 m, 0.0001 deg east 7.55 m
    assert frame.home.lat_deg == pytest.approx(47.397842, abs=1e-7)
    assert frame.home.lon_deg == pytest.approx(8.545694, abs=1e-7)
    assert frame.home.alt_amsl_m == pytest.approx(487.7, abs=1e-9)
    start = path.waypoints[0]
    assert (start.north_m, start.east_m, start.down_m) == pytest.approx((11.12, 7.55, 0.3),
                                                                        abs=0.01)
    w = path.waypoints[2]
    assert w.down_m == pytest.approx(0.3 - 10.0, abs=1e-6)
    # ... and once armed (or flying) home is HOME_POSITION again
    st.armed = True
    assert vehicle_frame(st, (11.12, 7.55, 0.3)) == LocalFrame(ORIGIN, HOME)


def test_upload_before_the_origin_is_known_is_refused_saying_so():
    limits = Limits(max_speed_m_s=10.0, max_accel_m_s2=5.0, max_tilt_deg=45.0)
    check = FlightCheck(limits, frame=lambda: None)
    code, reason = check(ITEMS)
    assert code == MissionResult.ERROR
    assert "origin is not known yet" in reason and "GPS_GLOBAL_ORIGIN" in reason


def test_geofence_is_checked_in_the_vehicle_frame():
    # a 40 m box around the vehicle's origin: the waypoints fit where the vehicle flies
    # them, not where the plan's home would put them (64 m south-west)
    fence = Geofence("box", (-40.0, -40.0, -50.0), (40.0, 40.0, 1.0))
    limits = Limits(max_speed_m_s=10.0, max_accel_m_s2=5.0, max_tilt_deg=45.0)
    ok = FlightCheck(limits, fence, frame=lambda: LocalFrame(ORIGIN, HOME))
    assert ok(ITEMS)[0] == MissionResult.ACCEPTED, ok(ITEMS)
    shifted = FlightCheck(limits, fence)  # plan home as origin
    assert shifted(ITEMS)[0] == MissionResult.INVALID_PARAM5_X
