"""Mission profiles: one TOML file describing a test flight, loaded into a ``Profile``.

A profile says what to fly (the trajectory), on which vehicle, at which loop rates, in
which wind, with which sensor errors, and how to score it. The shipped profiles live in
``mission_profiles/``. Units are in the key names; angles are in degrees only where the
key ends in ``_deg``. Vectors are NED ``[north, east, down]`` (altitude 20 m is
``down = -20``). Every table except ``[trajectory]`` is optional.

``[profile]``
    ``name``         str, default: the file name without ``.toml``
    ``description``  str, default ""

``[trajectory]``     ``type`` = "hover" | "circle" | "step" | "figure8" | "helix" |
                     "polyline" | "waypoints" (required), then per type
    hover:  ``position_m``      [m] NED, each component -10000 .. 10000 (required)
            ``duration_s``      [s] 0.1 .. 3600 (required)
            ``yaw_deg``         [deg] -360 .. 360, default 0 (0 = facing north)
    circle: ``center_m``        [m] NED, -10000 .. 10000; its down component is the
                                flight altitude (required)
            ``radius_m``        [m] 0.5 .. 500 (required)
            ``speed_m_s``       [m/s] cruise speed, 0.1 .. 40 (required)
            ``ramp_s``          [s] each speed ramp (order-7 smoothstep), 0.1 .. 120
                                (required)
            ``cruise_s``        [s] time at cruise speed, 0 .. 3600 (required)
            ``start_angle_deg`` [deg] azimuth of the start point from the centre, from
                                north towards east, -360 .. 360, default 0
            ``direction``       "ccw" | "cw" seen from above, default "ccw"
            ``yaw_deg``         [deg] fixed heading, -360 .. 360, default 0
            ``settle_s``        [s] at rest before and after, 0 .. 60, default 1
            ``yaw_mode``, ``yaw_target_m``: see "heading keys" below
    figure8: Gerono lemniscate, starting at its crossing point (``offboard.trajectory.shapes``)
            ``center_m``        [m] NED crossing point, -10000 .. 10000 (required)
            ``half_length_m``   [m] reach of each lobe along the axis, 0.5 .. 500 (required)
            ``half_width_m``    [m] half-width of each lobe, 0.5 .. 500 (required)
            ``speed_m_s``       [m/s] peak speed at cruise (at the crossing), 0.1 .. 40
                                (required)
            ``ramp_s``          [s] each phase-rate ramp, 0.1 .. 120 (required)
            ``cruise_s``        [s] time at the cruise rate, 0 .. 3600 (required)
            ``axis_deg``        [deg] long axis from north towards east, -360 .. 360,
                                default 0
            ``settle_s``        [s] at rest before and after, 0 .. 60, default 1
            ``yaw_deg``, ``yaw_mode``, ``yaw_target_m``: heading keys
    helix:  a circle climbing at a constant rate at cruise
            ``center_m``        [m] NED centre at the start altitude (required)
            ``radius_m``        [m] 0.5 .. 500 (required)
            ``speed_m_s``       [m/s] 3-D speed at cruise, 0.1 .. 40, > |climb_m_s|
                                (required)
            ``climb_m_s``       [m/s] climb rate at cruise, positive up, -20 .. 20
                                (required)
            ``ramp_s``, ``cruise_s``, ``start_angle_deg``, ``direction``, ``settle_s``:
                                as circle
            ``yaw_deg``, ``yaw_mode``, ``yaw_target_m``: heading keys
    polyline: straight legs at constant speed, corners blended without stopping
            ``waypoints_m``     list of >= 2 NED vertices [m], each component
                                -10000 .. 10000 (required)
            ``speed_m_s``       [m/s] speed on the legs, 0.1 .. 40 (required)
            ``ramp_s``          [s] start and stop ramps, 0.1 .. 120 (required)
            ``corner_accel_m_s2`` [m/s^2] peak acceleration in a corner, 0.1 .. 100,
                                default min(limits.max_accel_m_s2, g tan(max_tilt))
            ``settle_s``        [s] at rest before and after, 0 .. 60, default 1
            ``yaw_deg``, ``yaw_mode``, ``yaw_target_m``: heading keys
    waypoints: minimum-snap path from rest to rest through every point, its segment
            times stretched until the ``[limits]`` hold (``offboard.trajectory.polynomial``)
            ``waypoints_m``     list of >= 2 NED points [m], each component
                                -10000 .. 10000, no two consecutive equal (required)
            ``speeds_m_s``      [m/s] mean speed of each segment before the limits
                                stretch it: a number, or a list with one per segment,
                                each 0.1 .. 40 (required)
            ``yaw_deg``, ``yaw_mode``, ``yaw_target_m``: heading keys
    heading keys (circle, figure8, helix, polyline, waypoints):
            ``yaw_mode``        "fixed" | "velocity" | "point", default "fixed": a fixed
                                heading, along the horizontal velocity, or facing a point
            ``yaw_deg``         [deg] the fixed heading; the fallback heading of the other
                                modes while the vehicle stands still, -360 .. 360, default 0
            ``yaw_target_m``    [m] NED point to face, each -10000 .. 10000; required with
                                yaw_mode = "point", refused otherwise
    step:   ``start_m``         [m] NED, -10000 .. 10000 (required)
            ``offset_m``        [m] NED jump at the step, each component -100 .. 100
                                (required)
            ``step_time_s``     [s] 0 .. 3600 and <= duration_s (required)
            ``duration_s``      [s] 0.1 .. 3600 (required)
            ``yaw_deg``         [deg] -360 .. 360, default 0

``[[faults]]``       faults the bundled plant injects (``sitl-plant --profile``;
                     ``offboard.config.faults``): ``kind`` = "telemetry_dropout" | "sensor_spike"
                     | "motor" | "gust", ``start_s``, ``duration_s`` [s], and per kind
                     ``sensor`` + ``size``, ``motor`` + ``efficiency``, ``peak_m_s``
``[geofence]``       optional box or cylinder (``offboard.config.geofence``): ``kind`` = "box" |
                     "cylinder", ``min_m`` / ``max_m`` [m] NED corners (for a cylinder
                     only their down components: the floor and ceiling), ``center_m``,
                     ``radius_m`` [m], ``margin_m`` [m] clearance the whole trajectory
                     must keep before flight (default 1); breached in flight -> hold
``[limits]``         kinematic limits (``offboard.trajectory.Limits``): bound the time
                     allocation of "waypoints" and are what the feasibility check tests
    ``max_speed_m_s``   [m/s] peak speed, 0.1 .. 50, default 15
    ``max_accel_m_s2``  [m/s^2] peak acceleration, 0.1 .. 100, default 20
    ``max_tilt_deg``    [deg] peak tilt of the thrust from vertical, 1 .. 89, default 65

``[vehicle]``        the bundled plant's airframe (the simulated truth)
    ``preset``       str, vehicle preset name, default "x390" (the paper's platform)
    ``max_thrust_scale`` float, the preset's maximum thrust x this (thrust margin; hover
                     thrust unchanged), 0.2 .. 3, default 1

``[airframe]``       what the companion knows of the vehicle (``offboard.config.airframe``):
                     ``mass_kg`` [kg] (required in the table), ``drag_coefficient_n_s2_m2``;
                     ``offboard fly`` needs it here, in ``--airframe FILE`` or ``--mass-kg``

``[rates]``          integer loop rates [Hz]
    ``plant_hz``     plant integration rate, 100 .. 5000, default 1000
    ``inner_hz``     rotational (rate) loop, 10 .. 5000, default 1000; must divide plant_hz
    ``outer_hz``     translational loop / setpoint stream, 10 .. 1000, default 250; must
                     divide plant_hz and be <= inner_hz

``[wind]``
    ``mean_m_s``              [m/s] NED mean wind (air velocity), each -30 .. 30,
                              default [0, 0, 0]
    ``gust_std_m_s``          [m/s] Gauss-Markov turbulence std per axis, 0 .. 20,
                              default 0
    ``gust_time_constant_s``  [s] turbulence correlation time, 0.01 .. 600, default 2
    ``[[wind.gust]]``         scripted 1-cos gusts, any number of them:
        ``start_s``           [s] 0 .. 3600 (required)
        ``duration_s``        [s] 0.01 .. 600 (required)
        ``peak_m_s``          [m/s] NED peak gust velocity, each -30 .. 30 (required)

``[sensors]``        measurement errors (1-sigma), defaults from ``SensorConfig``
    ``position_noise_m``      [m] 0 .. 10
    ``velocity_noise_m_s``    [m/s] 0 .. 10
    ``attitude_noise_rad``    [rad] 0 .. 1
    ``gyro_noise_rad_s``      [rad/s] 0 .. 10
    ``accel_noise_m_s2``      [m/s^2] 0 .. 50
    ``outlier_probability``   [-] per sample per sensor, 0 .. 1
    ``outlier_scale``         [sigma] outlier size in noise std, 1 .. 1000
    ``delay_s``               [s] measurement latency, 0 .. 1
    ``telemetry_delay_s``     [s] further age of what the autopilot reports, 0 .. 1

``[controller]``     free-form; passed through to the controller's own loader, which
                     validates it (default empty)

``[score]``
    ``response_tolerance_m``  [m] error band for the response time (see
                              ``offboard.metrics``), 0.001 .. 10, default 0.1
    ``response_hold_s``       [s] how long the error must stay in the band, 0 .. 60,
                              default 1
    ``response_from_s``       [s] when the timed response begins (a step's time),
                              0 .. 3600, default 0
    ``initial_offset_m``      [m] NED start offset from the reference's first point,
                              each -20 .. 20, default [0, 0, 0]
    ``steady_from_s``         [s] start of the steady-state MD/RMSE (``ss_md_m``,
                              ``ss_rmse_m``), 0 .. 3600, default 3

Errors raise ``offboard.config.schema.ConfigError`` naming the file, the dotted key and what was
allowed, e.g. ``step.toml: rates.inner_hz = 300 must divide rates.plant_hz = 1000``.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from types import MappingProxyType
from typing import Any

from offboard.config.airframe import Airframe, airframe_from_table
from offboard.config.faults import FaultEvent, faults_from_table
from offboard.config.geofence import Geofence, geofence_from_table
from offboard.config.schema import VEC3, ConfigError, Field, dotted, load_toml, read_table
from offboard.config.world import GustEvent, SensorConfig, WindConfig
from offboard.trajectory import (
    BUILDERS,
    DIRECTIONS,
    YAW_MODES,
    Limits,
    Trajectory,
    build_trajectory,
)

POSITION_LIMIT_M = 10_000.0
"""Bound on each NED position component [m]: a local frame, not a continent."""
WIND_LIMIT_M_S = 30.0
"""Bound on each wind component [m/s]: beyond any multirotor's operating envelope."""


@dataclass(frozen=True)
class Rates:
    """Loop rates [Hz]; inner and outer loops run every ``plant_hz // rate`` plant steps."""

    plant_hz: int = 1000
    inner_hz: int = 1000
    outer_hz: int = 250


@dataclass(frozen=True)
class Score:
    """Scoring parameters handed to the evaluator."""

    response_tolerance_m: float = 0.1
    """Position error band [m] the response must enter and stay in (``offboard.metrics``)."""
    response_hold_s: float = 1.0
    """How long [s] the error must stay in the band for the response to count as settled."""
    response_from_s: float = 0.0
    """When [s] the response being timed begins (a step's time; 0 for an offset start)."""
    initial_offset_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    """Where the vehicle starts relative to the reference's first point [m, NED]: the
    offset start whose convergence the response time measures."""
    steady_from_s: float = 3.0
    """Steady-state MD and RMSE (``ss_md_m``, ``ss_rmse_m``) cover ``t >=`` this [s], the
    same window for every controller: after the offset start has been taken up, so MD
    measures the tracking, not the imposed start error."""


@dataclass(frozen=True)
class Profile:
    """A loaded mission profile (see the module docstring for the file layout)."""

    name: str
    path: Path
    description: str
    trajectory: Trajectory
    trajectory_spec: Mapping[str, Any]
    """The validated ``[trajectory]`` table, defaults filled, in the file's units."""
    vehicle: str
    """Vehicle preset name, e.g. "x390"."""
    vehicle_max_thrust_scale: float
    """The preset's maximum thrust times this (``[vehicle] max_thrust_scale``): the thrust
    margin a campaign varies; the simulated vehicle and the controllers' thrust model both
    use it."""
    duration_s: float
    """Trajectory duration [s]."""
    rates: Rates
    wind: WindConfig
    sensors: SensorConfig
    controller: Mapping[str, Any]
    """The raw ``[controller]`` table, validated by the controller's loader."""
    score: Score
    limits: Limits = Limits()
    """Kinematic limits of the ``[limits]`` table."""
    geofence: Geofence | None = None
    """The ``[geofence]`` table (``offboard.config.geofence``), or None without one."""
    faults: tuple[FaultEvent, ...] = ()
    """``[[faults]]`` the bundled plant injects (``sitl-plant --profile``)."""
    airframe: Airframe | None = None
    """The ``[airframe]`` table: the companion's model of the vehicle, or None."""


def _position(key: str, doc: str) -> Field:
    return Field(key, VEC3, min=-POSITION_LIMIT_M, max=POSITION_LIMIT_M, unit="m", doc=doc)


def _yaw() -> Field:
    return Field("yaw_deg", float, 0.0, -360.0, 360.0, "deg", doc="heading, 0 = north")


def _duration() -> Field:
    return Field("duration_s", float, min=0.1, max=3600.0, unit="s", doc="total length")


def _heading_fields() -> tuple[Field, ...]:
    return (
        _yaw(),
        Field("yaw_mode", str, "fixed", choices=YAW_MODES, doc="fixed, velocity or point"),
        Field(
            "yaw_target_m", VEC3, None, -POSITION_LIMIT_M, POSITION_LIMIT_M, "m",
            doc="NED point faced with yaw_mode = 'point'",
        ),
    )


def _ramp() -> Field:
    return Field("ramp_s", float, min=0.1, max=120.0, unit="s", doc="each speed ramp")


def _settle() -> Field:
    return Field("settle_s", float, 1.0, 0.0, 60.0, "s", doc="rest before and after")


def _speed(key: str = "speed_m_s", doc: str = "cruise speed") -> Field:
    return Field(key, float, min=0.1, max=40.0, unit="m/s", doc=doc)


WAYPOINT_ITEM = _position("waypoints_m", "one NED waypoint")
"""Each item of a ``waypoints_m`` list."""
SPEED_ITEM = _speed("speeds_m_s", "mean speed of a segment")
"""``speeds_m_s`` as one number, or each item of its list."""

TRAJECTORY_TYPE = Field("type", str, choices=tuple(BUILDERS), doc="trajectory kind")
TRAJECTORY_FIELDS: Mapping[str, tuple[Field, ...]] = {
    "hover": (_position("position_m", "hover position"), _duration(), _yaw()),
    "circle": (
        _position("center_m", "circle centre; down component = altitude"),
        Field("radius_m", float, min=0.5, max=500.0, unit="m", doc="circle radius"),
        Field("speed_m_s", float, min=0.1, max=40.0, unit="m/s", doc="cruise speed"),
        Field("ramp_s", float, min=0.1, max=120.0, unit="s", doc="each speed ramp"),
        Field("cruise_s", float, min=0.0, max=3600.0, unit="s", doc="time at cruise"),
        Field("start_angle_deg", float, 0.0, -360.0, 360.0, "deg", doc="start azimuth"),
        Field("direction", str, "ccw", choices=DIRECTIONS, doc="seen from above"),
        *_heading_fields(),
        Field("settle_s", float, 1.0, 0.0, 60.0, "s", doc="rest before and after"),
    ),
    "figure8": (
        _position("center_m", "crossing point; down component = altitude"),
        Field("half_length_m", float, min=0.5, max=500.0, unit="m", doc="lobe reach"),
        Field("half_width_m", float, min=0.5, max=500.0, unit="m", doc="lobe half-width"),
        _speed(doc="peak speed at cruise"),
        _ramp(),
        Field("cruise_s", float, min=0.0, max=3600.0, unit="s", doc="time at cruise"),
        Field("axis_deg", float, 0.0, -360.0, 360.0, "deg", doc="long axis from north"),
        _settle(),
        *_heading_fields(),
    ),
    "helix": (
        _position("center_m", "centre at the start altitude"),
        Field("radius_m", float, min=0.5, max=500.0, unit="m", doc="helix radius"),
        _speed(doc="3-D speed at cruise"),
        Field("climb_m_s", float, min=-20.0, max=20.0, unit="m/s", doc="climb rate, up"),
        _ramp(),
        Field("cruise_s", float, min=0.0, max=3600.0, unit="s", doc="time at cruise"),
        Field("start_angle_deg", float, 0.0, -360.0, 360.0, "deg", doc="start azimuth"),
        Field("direction", str, "ccw", choices=DIRECTIONS, doc="seen from above"),
        _settle(),
        *_heading_fields(),
    ),
    "polyline": (
        Field("waypoints_m", list, doc="NED vertices [m]"),
        _speed(doc="speed on the legs"),
        _ramp(),
        Field("corner_accel_m_s2", float, None, 0.1, 100.0, "m/s^2", doc="corner accel"),
        _settle(),
        *_heading_fields(),
    ),
    "waypoints": (
        Field("waypoints_m", list, doc="NED waypoints [m]"),
        Field("speeds_m_s", list, doc="segment speeds: a number or one per segment"),
        *_heading_fields(),
    ),
    "step": (
        _position("start_m", "position before the step"),
        Field("offset_m", VEC3, min=-100.0, max=100.0, unit="m", doc="jump at the step"),
        Field("step_time_s", float, min=0.0, max=3600.0, unit="s", doc="time of the step"),
        _duration(),
        _yaw(),
    ),
}
"""Keys of the ``[trajectory]`` table for each ``type`` (besides ``type`` itself)."""

PROFILE_FIELDS = (
    Field("name", str, "", doc="profile name; default: the file stem"),
    Field("description", str, "", doc="one line for listings and plots"),
)
VEHICLE_FIELDS = (
    Field("preset", str, "x390", doc="vehicle preset name"),
    Field("max_thrust_scale", float, 1.0, 0.2, 3.0,
          doc="the preset's maximum thrust x this (the thrust margin; hover unchanged)"),
)
RATE_FIELDS = (
    Field("plant_hz", int, 1000, 100, 5000, "Hz", doc="plant integration rate"),
    Field("inner_hz", int, 1000, 10, 5000, "Hz", doc="rate loop; divides plant_hz"),
    Field("outer_hz", int, 250, 10, 1000, "Hz", doc="position loop; divides plant_hz"),
)
WIND_FIELDS = (
    Field(
        "mean_m_s",
        VEC3,
        (0.0, 0.0, 0.0),
        -WIND_LIMIT_M_S,
        WIND_LIMIT_M_S,
        "m/s",
        doc="NED mean wind",
    ),
    Field("gust_std_m_s", float, 0.0, 0.0, 20.0, "m/s", doc="turbulence std per axis"),
    Field("gust_time_constant_s", float, 2.0, 0.01, 600.0, "s", doc="turbulence time"),
    Field("gust", list, (), doc="[[wind.gust]] scripted 1-cos gusts"),
)
GUST_FIELDS = (
    Field("start_s", float, min=0.0, max=3600.0, unit="s", doc="gust start"),
    Field("duration_s", float, min=0.01, max=600.0, unit="s", doc="gust length"),
    Field(
        "peak_m_s", VEC3, min=-WIND_LIMIT_M_S, max=WIND_LIMIT_M_S, unit="m/s", doc="NED peak gust"
    ),
)
_SENSOR_DEFAULTS = {f.name: f.default for f in dataclasses.fields(SensorConfig)}
_SENSOR_RANGES = {  # key: (min, max, unit, doc); defaults are SensorConfig's own
    "position_noise_m": (0.0, 10.0, "m", "position noise std per axis"),
    "velocity_noise_m_s": (0.0, 10.0, "m/s", "velocity noise std per axis"),
    "attitude_noise_rad": (0.0, 1.0, "rad", "attitude noise std per axis"),
    "gyro_noise_rad_s": (0.0, 10.0, "rad/s", "gyro noise std per axis"),
    "accel_noise_m_s2": (0.0, 50.0, "m/s^2", "accelerometer noise std per axis"),
    "outlier_probability": (0.0, 1.0, "", "outlier chance per sample per sensor"),
    "outlier_scale": (1.0, 1000.0, "sigma", "outlier size in noise std"),
    "delay_s": (0.0, 1.0, "s", "measurement latency"),
    "telemetry_delay_s": (0.0, 1.0, "s", "further age of the autopilot's reported state"),
}
SENSOR_FIELDS = tuple(
    Field(key, float, _SENSOR_DEFAULTS[key], low, high, unit, doc=doc)
    for key, (low, high, unit, doc) in _SENSOR_RANGES.items()
)
LIMIT_FIELDS = (
    Field("max_speed_m_s", float, 15.0, 0.1, 50.0, "m/s", doc="peak speed"),
    Field("max_accel_m_s2", float, 20.0, 0.1, 100.0, "m/s^2", doc="peak acceleration"),
    Field("max_tilt_deg", float, 65.0, 1.0, 89.0, "deg", doc="peak tilt from vertical"),
)
SCORE_FIELDS = (
    Field("response_tolerance_m", float, 0.1, 0.001, 10.0, "m", doc="response band"),
    Field("response_hold_s", float, 1.0, 0.0, 60.0, "s", doc="time the band must hold"),
    Field("response_from_s", float, 0.0, 0.0, 3600.0, "s", doc="start of the timed response"),
    Field("initial_offset_m", VEC3, (0.0, 0.0, 0.0), -20.0, 20.0, "m",
          doc="start displaced from the reference's first point, NED"),
    Field("steady_from_s", float, 3.0, 0.0, 3600.0, "s",
          doc="start of the steady-state figures (after the response to the start)"),
)
SECTIONS = (
    Field("profile", dict, {}),
    Field("trajectory", dict),
    Field("limits", dict, {}),
    Field("geofence", dict, {}),
    Field("faults", list, []),
    Field("vehicle", dict, {}),
    Field("airframe", dict, {}),
    Field("rates", dict, {}),
    Field("wind", dict, {}),
    Field("sensors", dict, {}),
    Field("controller", dict, {}),
    Field("score", dict, {}),
)
"""The top-level tables of a profile."""


def load_profile(path: str | Path, overrides: Mapping[str, Any] | None = None) -> Profile:
    """Read, validate and build the mission profile at ``path``, with ``overrides``
    (dotted key -> value, e.g. ``{"sensors.position_noise_m": 0.04}``, as a campaign
    sets them) applied to the file's tables before validation.

    Raises ConfigError naming the file and the dotted key on any problem.
    """
    path = Path(path)
    file = str(path)
    raw = load_toml(path)
    for key, value in (overrides or {}).items():
        apply_override(raw, key, value, file)
    doc = read_table(raw, SECTIONS, "", file)
    vehicle = read_table(doc["vehicle"], VEHICLE_FIELDS, "vehicle", file)
    header = read_table(doc["profile"], PROFILE_FIELDS, "profile", file)
    spec = _read_trajectory(doc["trajectory"], file)
    limits = Limits(**read_table(doc["limits"], LIMIT_FIELDS, "limits", file))
    try:
        trajectory = build_trajectory(spec, "trajectory", limits)
    except ValueError as exc:
        raise ConfigError(file, str(exc), "trajectory") from exc
    return Profile(
        name=header["name"] or path.stem,
        path=path,
        description=header["description"],
        trajectory=trajectory,
        trajectory_spec=MappingProxyType(spec),
        vehicle=vehicle["preset"],
        vehicle_max_thrust_scale=vehicle["max_thrust_scale"],
        duration_s=trajectory.duration_s,
        rates=_read_rates(doc["rates"], file),
        wind=_read_wind(doc["wind"], file),
        sensors=SensorConfig(**read_table(doc["sensors"], SENSOR_FIELDS, "sensors", file)),
        controller=MappingProxyType(dict(doc["controller"])),
        score=Score(**read_table(doc["score"], SCORE_FIELDS, "score", file)),
        limits=limits,
        geofence=geofence_from_table(doc["geofence"], file) if doc["geofence"] else None,
        faults=faults_from_table(list(doc["faults"]), file),
        airframe=airframe_from_table(doc["airframe"], file) if doc["airframe"] else None,
    )


def apply_override(doc: dict[str, Any], key: str, value: Any, file: str) -> None:
    """Set the dotted ``key`` of the TOML document ``doc`` to ``value`` (tables created as
    needed); the value is then validated with the rest of the profile."""
    parts = key.split(".")
    if len(parts) < 2 or not all(parts):
        raise ConfigError(file, f"override {key!r}: give a dotted key (table.key), e.g. "
                          "'sensors.position_noise_m'", key)
    table = doc
    for i, part in enumerate(parts[:-1]):
        table = table.setdefault(part, {})
        if not isinstance(table, dict):
            raise ConfigError(file, f"override {key!r}: {'.'.join(parts[:i + 1])} is not a "
                              "table", key)
    table[parts[-1]] = value


def _read_trajectory(table: Mapping[str, Any], file: str) -> dict[str, Any]:
    # The type decides which keys are allowed, so read it on its own first.
    only_type = {key: value for key, value in table.items() if key == "type"}
    kind = read_table(only_type, (TRAJECTORY_TYPE,), "trajectory", file)["type"]
    speeds = table.get("speeds_m_s") if kind == "waypoints" else None
    one_speed = isinstance(speeds, int | float) and not isinstance(speeds, bool)
    if one_speed:  # a number is allowed as well as a list
        table = {**table, "speeds_m_s": [speeds]}
    spec = read_table(table, (TRAJECTORY_TYPE, *TRAJECTORY_FIELDS[kind]), "trajectory", file)
    if "waypoints_m" in spec:
        spec["waypoints_m"] = _read_items(spec["waypoints_m"], WAYPOINT_ITEM, file)
    if "speeds_m_s" in spec:
        if one_speed:
            spec["speeds_m_s"] = read_table(
                {"speeds_m_s": speeds}, (SPEED_ITEM,), "trajectory", file
            )["speeds_m_s"]
        else:
            spec["speeds_m_s"] = _read_items(spec["speeds_m_s"], SPEED_ITEM, file)
    return spec


def _read_items(items: tuple[Any, ...], field: Field, file: str) -> tuple[Any, ...]:
    """Each item of the list ``trajectory.<field.key>`` checked against ``field``,
    reported as ``trajectory.<key>[i]``."""
    out = []
    for i, item in enumerate(items):
        indexed = dataclasses.replace(field, key=f"{field.key}[{i}]")
        out.append(read_table({indexed.key: item}, (indexed,), "trajectory", file)[indexed.key])
    return tuple(out)


def _read_rates(table: Mapping[str, Any], file: str) -> Rates:
    rates = Rates(**read_table(table, RATE_FIELDS, "rates", file))
    for field in RATE_FIELDS[1:]:
        key, rate = field.key, getattr(rates, field.key)
        if rates.plant_hz % rate:
            top = min(rates.plant_hz, int(field.max))
            candidates = range(top, int(field.min) - 1, -1)
            divisors = [d for d in candidates if rates.plant_hz % d == 0]
            raise ConfigError(
                file,
                f"rates.{key} = {rate} must divide rates.plant_hz = {rates.plant_hz} "
                f"(allowed: {', '.join(map(str, divisors))} Hz)",
                f"rates.{key}",
            )
    if rates.outer_hz > rates.inner_hz:
        raise ConfigError(
            file,
            f"rates.outer_hz = {rates.outer_hz} must be <= rates.inner_hz = {rates.inner_hz}",
            "rates.outer_hz",
        )
    return rates


def _read_wind(table: Mapping[str, Any], file: str) -> WindConfig:
    wind = read_table(table, WIND_FIELDS, "wind", file)
    events = tuple(
        GustEvent(**read_table(gust, GUST_FIELDS, dotted("wind", f"gust[{i}]"), file))
        for i, gust in enumerate(wind.pop("gust"))
    )
    return WindConfig(**wind, events=events)
