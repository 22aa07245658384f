"""Mission files from ground stations: QGroundControl ``.plan`` and QGC WPL 110 ``.waypoints``.

Both are read into :class:`Mission`, a tuple of :class:`MissionItem` (the fields of
MAVLink's MISSION_ITEM_INT, so what is read is exactly what goes over the mission
protocol) plus the home position, and from there into a :class:`NedPath`: local NED
waypoints relative to home with the speed of each segment.

Formats (mavlink.io "File Formats"; QGC dev guide "Plan File Format"):

- ``.waypoints``: first line ``QGC WPL 110``, then one item a line, tab separated
  (spaces accepted too): index, current, frame, command, param1..param4, x/lat, y/lon,
  z/alt, autocontinue. Line 0 is home (ArduPilot's convention, what Mission Planner and
  MAVProxy write and upload as seq 0).
- ``.plan``: JSON ``{"fileType": "Plan", "mission": {"items": [...],
  "plannedHomePosition": [lat, lon, alt_amsl]}}``; each ``SimpleItem`` has ``command``,
  ``frame``, ``params`` (7 values: param1..4, lat, lon, alt), ``autoContinue``. Home is
  prepended as seq 0 (a NAV_WAYPOINT in MAV_FRAME_GLOBAL), as QGC does when it uploads
  to ArduPilot, so that both formats carry their origin in the uploaded items.

Encoding in :class:`MissionItem` (mavlink-devguide ``services/mission.md``, "Frames &
Positional Information"): for global frames and commands with a location, ``x``/``y``
are degrees * 1e7 (int32); local frames carry metres * 1e4; anything else (e.g.
MAV_FRAME_MISSION, DO_* commands) is passed as-is, as MAVProxy's ``wp`` module does.

Flat-earth conversion (:func:`geodetic_to_ned`): north = dlat * R_M(lat0), east = dlon *
R_N(lat0) * cos(lat0) with the WGS84 meridian and prime-vertical radii at home. The error
grows as d^2 / R: below 1 cm at 300 m and about 0.3 m at 10 km from home, which is
far below what a multicopter flight of this kind spans. Altitudes: relative frames are
height above home (down = -z); absolute frames (AMSL) are referred to home's AMSL
altitude. Terrain frames are refused (no terrain model here).

Errors are :class:`PlanError` (a :class:`~offboard.config.schema.ConfigError`) naming the file,
the item and the field: ``mission.plan: mission.items[3].params[4]: latitude 123.0 is
out of range (-90 .. 90 deg)``.
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from offboard.config.schema import ConfigError

GLOBAL_FRAMES = frozenset({
    mavlink.MAV_FRAME_GLOBAL, mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT, mavlink.MAV_FRAME_GLOBAL_INT,
    mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, mavlink.MAV_FRAME_GLOBAL_TERRAIN_ALT,
    mavlink.MAV_FRAME_GLOBAL_TERRAIN_ALT_INT})
RELATIVE_ALT_FRAMES = frozenset({mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT,
                                 mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT})
ABSOLUTE_ALT_FRAMES = frozenset({mavlink.MAV_FRAME_GLOBAL, mavlink.MAV_FRAME_GLOBAL_INT})
TERRAIN_FRAMES = frozenset({mavlink.MAV_FRAME_GLOBAL_TERRAIN_ALT,
                            mavlink.MAV_FRAME_GLOBAL_TERRAIN_ALT_INT})
LOCAL_FRAMES = frozenset({
    mavlink.MAV_FRAME_LOCAL_NED, mavlink.MAV_FRAME_LOCAL_ENU, mavlink.MAV_FRAME_LOCAL_OFFSET_NED,
    mavlink.MAV_FRAME_BODY_NED, mavlink.MAV_FRAME_BODY_OFFSET_NED})
KNOWN_FRAMES = GLOBAL_FRAMES | LOCAL_FRAMES | {mavlink.MAV_FRAME_MISSION}
FRAME_NAMES = {f: mavlink.enums["MAV_FRAME"][f].name.removeprefix("MAV_FRAME_")
               for f in sorted(KNOWN_FRAMES | TERRAIN_FRAMES)}

COMMAND_NAMES = {c: mavlink.enums["MAV_CMD"][c].name.removeprefix("MAV_CMD_") for c in (
    mavlink.MAV_CMD_NAV_WAYPOINT, mavlink.MAV_CMD_NAV_LOITER_UNLIM,
    mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH, mavlink.MAV_CMD_NAV_LAND, mavlink.MAV_CMD_NAV_TAKEOFF,
    mavlink.MAV_CMD_DO_CHANGE_SPEED)}
SUPPORTED_COMMANDS = frozenset({
    mavlink.MAV_CMD_NAV_WAYPOINT, mavlink.MAV_CMD_NAV_TAKEOFF, mavlink.MAV_CMD_NAV_LAND,
    mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH, mavlink.MAV_CMD_DO_CHANGE_SPEED})
"""Commands :func:`to_ned` turns into a path; other items are carried but refused there."""

DEG_E7 = 1e7  # global x/y in MISSION_ITEM_INT: degrees * 1e7
LOCAL_E4 = 1e4  # local x/y in MISSION_ITEM_INT: metres * 1e4
WGS84_A_M = 6378137.0  # semi-major axis
WGS84_E2 = 6.69437999014e-3  # first eccentricity squared
WPL_HEADER = "QGC WPL 110"
MAX_ALT_M = 100_000.0  # sanity bound on an altitude in a file, m


class PlanError(ConfigError):
    """A mission file (or an uploaded mission) that cannot be used; names file, item, field."""


@dataclass(frozen=True, slots=True)
class MissionItem:
    """One mission item, field for field MISSION_ITEM_INT (see the module docstring for
    the encoding of ``x``/``y``); ``seq`` is its index in the mission."""

    seq: int
    frame: int
    command: int
    current: int = 0
    autocontinue: int = 1
    param1: float = 0.0
    param2: float = 0.0
    param3: float = 0.0
    param4: float = 0.0
    x: int = 0
    y: int = 0
    z: float = 0.0
    mission_type: int = mavlink.MAV_MISSION_TYPE_MISSION

    @property
    def has_location(self) -> bool:
        return self.command < mavlink.MAV_CMD_NAV_LAST

    @property
    def is_global(self) -> bool:
        return self.frame in GLOBAL_FRAMES and self.has_location

    @property
    def lat_deg(self) -> float:
        return self.x / DEG_E7

    @property
    def lon_deg(self) -> float:
        return self.y / DEG_E7

    @property
    def params(self) -> tuple[float, float, float, float]:
        return self.param1, self.param2, self.param3, self.param4

    def position_values(self) -> tuple[float, float, float]:
        """x, y, z as the file writes them: degrees for global frames, metres for local."""
        return decode_xy(self.frame, self.command, self.x, self.y) + (self.z,)


def encode_xy(frame: int, command: int, x: float, y: float) -> tuple[int, int]:
    """File/MISSION_ITEM values (degrees or metres) into MISSION_ITEM_INT's int32 x, y."""
    if command < mavlink.MAV_CMD_NAV_LAST and frame in GLOBAL_FRAMES:
        return round(x * DEG_E7), round(y * DEG_E7)
    if command < mavlink.MAV_CMD_NAV_LAST and frame in LOCAL_FRAMES:
        return round(x * LOCAL_E4), round(y * LOCAL_E4)
    return int(x), int(y)


def decode_xy(frame: int, command: int, x: int, y: int) -> tuple[float, float]:
    """Inverse of :func:`encode_xy`."""
    if command < mavlink.MAV_CMD_NAV_LAST and frame in GLOBAL_FRAMES:
        return x / DEG_E7, y / DEG_E7
    if command < mavlink.MAV_CMD_NAV_LAST and frame in LOCAL_FRAMES:
        return x / LOCAL_E4, y / LOCAL_E4
    return float(x), float(y)


@dataclass(frozen=True, slots=True)
class GeoPoint:
    lat_deg: float
    lon_deg: float
    alt_amsl_m: float


@dataclass(frozen=True, slots=True)
class LocalFrame:
    """The vehicle's own frame for global coordinates: its LOCAL_POSITION_NED is relative
    to ``origin`` (the estimator's GPS_GLOBAL_ORIGIN, AMSL altitude), and relative
    altitudes (MAV_FRAME_GLOBAL_RELATIVE_ALT) are above ``home``: where the vehicle takes
    off (``offboard.companion.vehicle.vehicle_frame``)."""

    origin: GeoPoint
    home: GeoPoint


@dataclass(frozen=True, slots=True)
class Mission:
    """What a file holds: the items to upload (seq 0 is home) and the home position."""

    items: tuple[MissionItem, ...]
    home: GeoPoint | None
    source: str = ""


@dataclass(frozen=True, slots=True)
class Waypoint:
    """A point of the path in local NED relative to home; ``speed_m_s`` is the speed of
    the segment that ends here (None: the vehicle's default); ``seq`` the item it came from."""

    north_m: float
    east_m: float
    down_m: float
    speed_m_s: float | None
    seq: int
    command: int = mavlink.MAV_CMD_NAV_WAYPOINT


@dataclass(frozen=True, slots=True)
class NedPath:
    origin: GeoPoint
    waypoints: tuple[Waypoint, ...]

    @property
    def segment_speeds_m_s(self) -> tuple[float | None, ...]:
        """Speed of segment i (waypoint i to i + 1)."""
        return tuple(w.speed_m_s for w in self.waypoints[1:])


# -- geometry ------------------------------------------------------------------------------

def _radii_m(origin: GeoPoint) -> tuple[float, float]:
    """WGS84's meridian radius and the parallel's radius (prime vertical x cos) at the
    origin's latitude, m: the flat-earth scale of a degree north and east there."""
    lat0 = math.radians(origin.lat_deg)
    s = math.sin(lat0)
    w = math.sqrt(1.0 - WGS84_E2 * s * s)
    return WGS84_A_M * (1.0 - WGS84_E2) / w**3, WGS84_A_M / w * math.cos(lat0)


def geodetic_to_ned(lat_deg: float, lon_deg: float, alt_amsl_m: float,
                    origin: GeoPoint) -> tuple[float, float, float]:
    """Flat-earth (local tangent plane) NED of a point relative to ``origin``, m."""
    r_meridian, r_parallel = _radii_m(origin)
    dlon = (lon_deg - origin.lon_deg + 180.0) % 360.0 - 180.0  # across the antimeridian
    north = math.radians(lat_deg - origin.lat_deg) * r_meridian
    east = math.radians(dlon) * r_parallel
    return north, east, origin.alt_amsl_m - alt_amsl_m


def ned_to_geodetic(north_m: float, east_m: float, down_m: float,
                    origin: GeoPoint) -> GeoPoint:
    """The point at NED (m) from ``origin``: the exact inverse of :func:`geodetic_to_ned`."""
    r_meridian, r_parallel = _radii_m(origin)
    lat = origin.lat_deg + math.degrees(north_m / r_meridian)
    lon = origin.lon_deg + math.degrees(east_m / r_parallel)
    return GeoPoint(lat, (lon + 180.0) % 360.0 - 180.0, origin.alt_amsl_m - down_m)


def to_ned(items: Sequence[MissionItem], home: GeoPoint | None = None,
           file: str = "mission", frame: LocalFrame | None = None) -> NedPath:
    """The path an uploaded mission describes, relative to ``home`` (default: item 0,
    which both file formats and MAVProxy's upload make the home position).

    With ``frame`` (what a vehicle flies: its estimator's origin and home) item 0 is the
    plan's home and is not used: latitude/longitude and AMSL altitudes are placed
    relative to ``frame.origin``, relative altitudes above ``frame.home``, and the path
    starts (and RETURN_TO_LAUNCH returns) at ``frame.home``. A plan saved at the desk,
    whose planned home is not where the vehicle stands, is then flown where its
    waypoints are on the map.

    NAV_WAYPOINT and NAV_TAKEOFF add a waypoint (a takeoff without lat/lon climbs above
    the previous point); NAV_LAND adds the point at ground level; RETURN_TO_LAUNCH goes
    back above home at the current height; DO_CHANGE_SPEED (param2 m/s; -1 no change,
    -2 back to default) sets the speed of the segments after it. Raises PlanError.
    """
    body = list(items)
    if home is None:
        if not body:
            raise PlanError(file, "the mission is empty (no home item 0)")
        home = _home_from_item(body[0], file)
        body = body[1:]
    if frame is None:
        origin, home_alt, start = home, home.alt_amsl_m, (0.0, 0.0, 0.0)
    else:
        origin, home_alt = frame.origin, frame.home.alt_amsl_m
        start = geodetic_to_ned(frame.home.lat_deg, frame.home.lon_deg, home_alt, origin)
    position = start
    speed: float | None = None
    points = [Waypoint(*start, None, -1, 0)]
    for item in body:
        where = f"item {item.seq}"
        if item.command not in SUPPORTED_COMMANDS:
            name = COMMAND_NAMES.get(item.command, str(item.command))
            raise PlanError(file, f"{where}: command {name} is not supported (supported: "
                            + ", ".join(COMMAND_NAMES[c] for c in sorted(SUPPORTED_COMMANDS))
                            + ")", f"{where}.command")
        if item.command == mavlink.MAV_CMD_DO_CHANGE_SPEED:
            value = item.param2
            if value == -2.0:
                speed = None
            elif value == -1.0:
                pass
            elif not (math.isfinite(value) and 0.0 < value <= 100.0):
                raise PlanError(file, f"{where}: speed {value} is out of range (0 .. 100 m/s, "
                                "-1 no change, -2 default)", f"{where}.param2")
            else:
                speed = value
            continue
        if item.command == mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH:
            position = (start[0], start[1], position[2])
        else:
            position = _item_ned(item, origin, home_alt, position, file)
            if item.command == mavlink.MAV_CMD_NAV_LAND:
                position = (position[0], position[1], start[2])
        points.append(Waypoint(*position, speed, item.seq, item.command))
    return NedPath(home, tuple(points))


def trajectory_spec(path: NedPath, default_speed_m_s: float, yaw_mode: str = "velocity",
                    file: str = "mission") -> dict[str, Any]:
    """A ``[trajectory]`` table of type "waypoints" (``offboard.trajectory.build_trajectory``)
    through the path's airborne points, for the flight manager to fly.

    Home (on the ground) is left out: the flight manager takes off to the first point
    itself, and lands after the last one, so a NAV_LAND becomes the point above its
    spot at the height of the point before it. Consecutive equal points are merged (the
    min-snap builder refuses zero-length segments). Segments without a DO_CHANGE_SPEED
    fly at ``default_speed_m_s``.
    """
    points: list[tuple[float, float, float]] = []
    speeds: list[float] = []
    for w in path.waypoints[1:]:
        p = (w.north_m, w.east_m, w.down_m)
        if w.command == mavlink.MAV_CMD_NAV_LAND and points:
            p = (w.north_m, w.east_m, points[-1][2])
        if points and math.dist(points[-1], p) < 1e-3:
            continue
        if points:
            speeds.append(default_speed_m_s if w.speed_m_s is None else w.speed_m_s)
        points.append(p)
    if len(points) < 2:
        raise PlanError(file, f"the mission has {len(points)} distinct airborne point(s); "
                        "at least 2 are needed to make a trajectory", "items")
    return {"type": "waypoints", "waypoints_m": [list(p) for p in points],
            "speeds_m_s": speeds, "yaw_mode": yaw_mode}


def _home_from_item(item: MissionItem, file: str) -> GeoPoint:
    if not item.is_global or item.frame in TERRAIN_FRAMES:
        raise PlanError(file, f"item {item.seq}: home must be a global position, got frame "
                        f"{FRAME_NAMES.get(item.frame, item.frame)} command {item.command}",
                        f"item {item.seq}.frame")
    return GeoPoint(item.lat_deg, item.lon_deg, item.z)


def _item_ned(item: MissionItem, origin: GeoPoint, home_alt_amsl_m: float,
              previous: tuple[float, float, float], file: str) -> tuple[float, float, float]:
    """NED of ``item`` relative to ``origin``; relative altitudes above ``home_alt_amsl_m``."""
    where = f"item {item.seq}"
    if item.frame in TERRAIN_FRAMES or \
            item.frame not in GLOBAL_FRAMES | {mavlink.MAV_FRAME_LOCAL_NED}:
        raise PlanError(file, f"{where}: frame {FRAME_NAMES.get(item.frame, item.frame)} is not "
                        "supported (global, relative-altitude or LOCAL_NED frames)",
                        f"{where}.frame")
    if item.frame == mavlink.MAV_FRAME_LOCAL_NED:
        x, y = decode_xy(item.frame, item.command, item.x, item.y)
        return x, y, item.z
    if item.x == 0 and item.y == 0:
        if item.command != mavlink.MAV_CMD_NAV_TAKEOFF:
            raise PlanError(file, f"{where}: missing coordinates (latitude and longitude are 0)",
                            f"{where}.x")
        north, east = previous[0], previous[1]  # vertical takeoff from where it is
    else:
        north, east, _ = geodetic_to_ned(item.lat_deg, item.lon_deg, origin.alt_amsl_m, origin)
    amsl = home_alt_amsl_m + item.z if item.frame in RELATIVE_ALT_FRAMES else item.z
    return north, east, origin.alt_amsl_m - amsl


# -- files -----------------------------------------------------------------------------------

def load_mission_file(path: str | Path) -> Mission:
    """A ``.plan`` or ``.waypoints`` file (by suffix, else by content) as a :class:`Mission`."""
    p = Path(path)
    text = _read_text(p)
    suffix = p.suffix.lower()
    if suffix == ".plan" or (suffix not in (".waypoints", ".txt")
                             and text.lstrip().startswith("{")):
        return parse_plan(text, str(p))
    if suffix in (".waypoints", ".txt") or text.startswith("QGC WPL"):
        return parse_waypoints(text, str(p))
    raise PlanError(str(p), f"unknown mission file type {suffix!r} (expected .plan or "
                    ".waypoints)")


def load_plan(path: str | Path) -> Mission:
    return parse_plan(_read_text(Path(path)), str(path))


def load_waypoints(path: str | Path) -> Mission:
    return parse_waypoints(_read_text(Path(path)), str(path))


def _read_text(p: Path) -> str:
    try:
        return p.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise PlanError(str(p), "file not found") from None
    except OSError as exc:
        raise PlanError(str(p), f"cannot read file: {exc.strerror or exc}") from None
    except UnicodeDecodeError as exc:
        raise PlanError(str(p), f"not UTF-8 text: {exc}") from None


def parse_waypoints(text: str, file: str = "<waypoints>") -> Mission:
    """Parse QGC WPL 110 text; line 0 (item 0) is home."""
    lines = text.splitlines()
    if not lines or lines[0].strip() != WPL_HEADER:
        got = lines[0].strip()[:40] if lines else ""
        raise PlanError(file, f"line 1: bad header {got!r}, expected {WPL_HEADER!r}", "header")
    items: list[MissionItem] = []
    names = ("index", "current", "frame", "command", "param1", "param2", "param3", "param4",
             "x/lat", "y/lon", "z/alt", "autocontinue")
    for number, line in enumerate(lines[1:], start=2):
        if not line.strip():
            continue
        fields = line.split("\t") if "\t" in line else line.split()
        fields = [f.strip() for f in fields]
        where = f"line {number} (item {len(items)})"
        if len(fields) != len(names):
            raise PlanError(file, f"{where}: expected {len(names)} tab-separated fields, got "
                            f"{len(fields)}", where)
        values: list[float] = []
        for name, field in zip(names, fields, strict=True):
            try:
                value = float(field)
            except ValueError:
                raise PlanError(file, f"{where}: {name} must be a number, got {field!r}",
                                f"{where}.{name}") from None
            if not math.isfinite(value):
                raise PlanError(file, f"{where}: {name} must be finite, got {field!r}",
                                f"{where}.{name}")
            values.append(value)
        index = _integer(values[0], file, where, "index")
        if index != len(items):
            raise PlanError(file, f"{where}: index {index} out of sequence, expected "
                            f"{len(items)}", f"{where}.index")
        items.append(_make_item(
            file, where, index, frame=_integer(values[2], file, where, "frame"),
            command=_integer(values[3], file, where, "command"),
            params=values[4:8], position=values[8:11],
            current=_integer(values[1], file, where, "current"),
            autocontinue=_integer(values[11], file, where, "autocontinue"),
            names=("x/lat", "y/lon", "z/alt")))
    if not items:
        raise PlanError(file, "no mission items after the header", "items")
    home = _home_from_item(items[0], file) if items[0].is_global else None
    return Mission(tuple(items), home, file)


def parse_plan(text: str, file: str = "<plan>") -> Mission:
    """Parse a QGroundControl ``.plan``; home (plannedHomePosition) becomes item 0."""
    try:
        doc = json.loads(text)
    except json.JSONDecodeError as exc:
        raise PlanError(file, f"JSON syntax error: {exc}") from None
    if not isinstance(doc, dict) or doc.get("fileType") != "Plan":
        raise PlanError(file, "not a QGroundControl plan (fileType must be \"Plan\")", "fileType")
    mission = doc.get("mission")
    if not isinstance(mission, dict):
        raise PlanError(file, "missing table 'mission'", "mission")
    home_raw = mission.get("plannedHomePosition")
    where = "mission.plannedHomePosition"
    if not isinstance(home_raw, list) or len(home_raw) != 3:
        raise PlanError(file, f"{where} must be [lat, lon, alt_amsl], got {home_raw!r}", where)
    lat, lon, alt = (_number(v, file, f"{where}[{i}]") for i, v in enumerate(home_raw))
    _check_position(file, f"{where}", (lat, lon, alt), True, (f"{where}[0]", f"{where}[1]",
                                                               f"{where}[2]"))
    home = GeoPoint(lat, lon, alt)
    home_item = (mavlink.MAV_FRAME_GLOBAL, mavlink.MAV_CMD_NAV_WAYPOINT)
    items = [MissionItem(0, *home_item, 0, 1, 0.0, 0.0, 0.0, 0.0,
                         *encode_xy(*home_item, lat, lon), alt)]
    raw_items = mission.get("items")
    if not isinstance(raw_items, list) or not raw_items:
        raise PlanError(file, "mission.items must be a non-empty list", "mission.items")
    for i, raw in enumerate(raw_items):
        where = f"mission.items[{i}]"
        if not isinstance(raw, dict):
            raise PlanError(file, f"{where} must be a table", where)
        kind = raw.get("type")
        if kind != "SimpleItem":
            raise PlanError(file, f"{where}: item type {kind!r} is not supported (only "
                            "SimpleItem; expand complex items such as surveys in QGC first)",
                            f"{where}.type")
        for key in ("command", "frame", "params"):
            if key not in raw:
                raise PlanError(file, f"{where}: missing key {key!r}", f"{where}.{key}")
        params = raw["params"]
        if not isinstance(params, list) or len(params) != 7:
            raise PlanError(file, f"{where}.params must be a list of 7 values, got {params!r}",
                            f"{where}.params")
        # QGC writes null for NaN ("unused") parameters
        values = [0.0 if v is None else _number(v, file, f"{where}.params[{k}]")
                  for k, v in enumerate(params)]
        auto = raw.get("autoContinue", True)
        if not isinstance(auto, bool):
            raise PlanError(file, f"{where}.autoContinue must be true or false, got {auto!r}",
                            f"{where}.autoContinue")
        items.append(_make_item(
            file, where, len(items), frame=_integer(raw["frame"], file, where, "frame"),
            command=_integer(raw["command"], file, where, "command"), params=values[:4],
            position=values[4:7], current=0, autocontinue=int(auto),
            names=(f"{where}.params[4]", f"{where}.params[5]", f"{where}.params[6]")))
    return Mission(tuple(items), home, file)


def _make_item(file: str, where: str, seq: int, *, frame: int, command: int,
               params: Sequence[float], position: Sequence[float], current: int,
               autocontinue: int, names: Sequence[str]) -> MissionItem:
    if frame not in KNOWN_FRAMES:
        raise PlanError(file, f"{where}: unknown frame {frame} (allowed: "
                        + ", ".join(f"{k} {v}" for k, v in sorted(FRAME_NAMES.items())) + ")",
                        f"{where}.frame")
    if not 0 <= command <= 65535:
        raise PlanError(file, f"{where}: command {command} is out of range (0 .. 65535)",
                        f"{where}.command")
    has_location = command < mavlink.MAV_CMD_NAV_LAST
    if has_location and frame in GLOBAL_FRAMES:
        _check_position(file, where, position, command != mavlink.MAV_CMD_NAV_TAKEOFF, names)
    x, y = encode_xy(frame, command, position[0], position[1])
    if not (-2**31 <= x < 2**31 and -2**31 <= y < 2**31):
        raise PlanError(file, f"{where}: x/y out of the int32 range", names[0])
    return MissionItem(seq, frame, command, int(bool(current)), int(bool(autocontinue)),
                       *(float(p) for p in params), x, y, float(position[2]))


def _check_position(file: str, where: str, position: Sequence[float], need_latlon: bool,
                    names: Sequence[str]) -> None:
    lat, lon, alt = position
    if need_latlon and lat == 0.0 and lon == 0.0:
        raise PlanError(file, f"{where}: missing coordinates (latitude and longitude are 0)",
                        names[0])
    if not -90.0 <= lat <= 90.0:
        raise PlanError(file, f"{names[0]}: latitude {lat} is out of range (-90 .. 90 deg)",
                        names[0])
    if not -180.0 <= lon <= 180.0:
        raise PlanError(file, f"{names[1]}: longitude {lon} is out of range (-180 .. 180 deg)",
                        names[1])
    if not -MAX_ALT_M <= alt <= MAX_ALT_M:
        raise PlanError(file, f"{names[2]}: altitude {alt} is out of range "
                        f"({-MAX_ALT_M:g} .. {MAX_ALT_M:g} m)", names[2])


def _number(value: Any, file: str, where: str) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise PlanError(file, f"{where} must be a number, got {value!r}", where)
    if not math.isfinite(value):
        raise PlanError(file, f"{where} must be finite, got {value!r}", where)
    return float(value)


def _integer(value: Any, file: str, where: str, name: str) -> int:
    key = where if where.endswith(name) else f"{where}.{name}"
    if isinstance(value, bool) or not isinstance(value, int | float) or value != int(value):
        raise PlanError(file, f"{key} must be an integer, got {value!r}", key)
    return int(value)


def format_items(items: Iterable[MissionItem]) -> str:
    """The items as QGC WPL 110 text (degrees for global positions)."""
    rows = [WPL_HEADER]
    for it in items:
        x, y, z = it.position_values()
        rows.append("\t".join([str(it.seq), str(it.current), str(it.frame), str(it.command),
                               *(f"{p:.8f}" for p in it.params), f"{x:.8f}", f"{y:.8f}",
                               f"{z:.6f}", str(it.autocontinue)]))
    return "\n".join(rows) + "\n"
