"""Mission profiles: one TOML file describing a test flight, loaded into a ``Profile``.

A profile says what to fly (the trajectory), on which vehicle, at which loop rates, in
which wind, with which sensor errors, and how to score it. The shipped profiles live in
``mission_profiles/``.

The schema is the Field tables: every key's type, unit, allowed range, default and
meaning is declared once, here (``TRAJECTORY_FIELDS``, ``LIMIT_FIELDS``, ...) or in the
module that builds its table (``offboard.config.faults``, ``geofence``, ``airframe``).
:func:`schema_markdown` renders them with the notes in ``SCHEMA`` (what a table is for,
rules between keys): ``offboard profile --schema``, checked in as
``mission_profiles/SCHEMA.md`` (``tests/test_profile.py`` fails when it is stale).

Not in the tables: the conventions (``CONVENTIONS``: units in key names, NED vectors,
optional tables); ``[controller]`` is free-form, passed to the controller's own loader
(``offboard.config.controller``), which validates it.

Errors raise ``offboard.config.schema.ConfigError`` naming the file, the dotted key and what
was allowed, e.g. ``step.toml: rates.inner_hz = 300 must divide rates.plant_hz = 1000``.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from types import MappingProxyType
from typing import Any

from offboard.config.airframe import AIRFRAME_FIELDS, Airframe, airframe_from_table
from offboard.config.faults import (
    FAULT_FIELDS,
    FAULT_KIND_FIELDS,
    FaultEvent,
    faults_from_table,
)
from offboard.config.geofence import GEOFENCE_FIELDS, Geofence, geofence_from_table
from offboard.config.schema import VEC3, ConfigError, Field, dotted, load_toml, read_table
from offboard.config.schema_doc import Table, render_markdown
from offboard.config.shipped import resolve_profile
from offboard.config.world import GustEvent, SensorConfig, WindConfig
from offboard.control.velocity_blend import DEFAULT_VELOCITY_CROSSOVER_RAD_S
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
class EstimatorModel:
    """What the companion knows of the autopilot's state estimate (``[estimator]``)."""

    velocity_crossover_rad_s: float = DEFAULT_VELOCITY_CROSSOVER_RAD_S
    """The velocity flown is the autopilot's above this and the rate of change of its
    position below (``offboard.control.velocity_blend``); 0: as reported."""


@dataclass(frozen=True, slots=True)
class Envelope:
    """The companion's envelope guard in flight (``[envelope]``): what ends our legs (the
    take-off, the track, the final hover) with a brake and the autopilot's hold, the result
    ``aborted`` with the reason, however well the feasibility check thought of them."""

    enabled: bool = True
    max_tracking_error_m: float = 3.0
    """Distance from the reference (m) that ends the flight at once."""
    saturation_s: float = 3.0
    """Thrust commanded at the vehicle's maximum this long without a break (s). PX4 SITL
    at its default rate tune saturates for up to 1.76 s at a time on the 0.5 g circle's
    take-off and track, and completes it (max error 0.5 m): 3 s is above that."""
    ground_contact_m: float = 0.5
    """Below the reference by this (m), not moving vertically (< 0.2 m/s) for 0.3 s while
    the reference is not descending: the ground (or an obstacle) holds the vehicle."""


ENVELOPE_FIELDS = (
    Field("enabled", bool, True, doc="the guard is on (off only for tests of the "
          "autopilot's own failsafes)"),
    Field("max_tracking_error_m", float, 3.0, 0.05, 100.0, "m",
          doc="distance from the reference that ends the flight"),
    Field("saturation_s", float, 3.0, 0.05, 30.0, "s",
          doc="thrust at the vehicle's maximum this long without a break ends it"),
    Field("ground_contact_m", float, 0.5, 0.05, 10.0, "m",
          doc="below the reference by this, not moving vertically for 0.3 s, the "
          "reference not descending: ground contact ends it"),
)


ESTIMATOR_FIELDS = (
    Field("velocity_crossover_rad_s", float, DEFAULT_VELOCITY_CROSSOVER_RAD_S, 0.0, 100.0,
          "rad/s", doc="below it the velocity flown is the reported position's rate of "
          "change, above it the reported velocity (0: the reported velocity)"),
)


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
    estimator: EstimatorModel = EstimatorModel()
    envelope: Envelope = Envelope()
    """The ``[estimator]`` table: what the companion knows of the autopilot's estimate."""



def _position(key: str, doc: str) -> Field:
    return Field(key, VEC3, min=-POSITION_LIMIT_M, max=POSITION_LIMIT_M, unit="m", doc=doc)


def _yaw() -> Field:
    return Field("yaw_deg", float, 0.0, -360.0, 360.0, "deg",
                 doc="heading, 0 = north, positive towards east")


def _duration() -> Field:
    return Field("duration_s", float, min=0.1, max=3600.0, unit="s", doc="total length")


def _heading_fields() -> tuple[Field, ...]:
    return (
        Field("yaw_deg", float, 0.0, -360.0, 360.0, "deg",
              doc="the fixed heading (0 = north); the other modes' heading while the "
              "vehicle stands still"),
        Field("yaw_mode", str, "fixed", choices=YAW_MODES,
              doc="a fixed heading, along the horizontal velocity, or facing a point"),
        Field(
            "yaw_target_m", VEC3, None, -POSITION_LIMIT_M, POSITION_LIMIT_M, "m",
            doc="NED point faced; required with yaw_mode = \"point\", refused otherwise",
        ),
    )


def _ramp(doc: str = "each speed ramp (order-7 smoothstep)") -> Field:
    return Field("ramp_s", float, min=0.1, max=120.0, unit="s", doc=doc)


def _cruise(doc: str = "time at cruise speed") -> Field:
    return Field("cruise_s", float, min=0.0, max=3600.0, unit="s", doc=doc)


def _settle() -> Field:
    return Field("settle_s", float, 1.0, 0.0, 60.0, "s", doc="at rest before and after")


def _speed(key: str = "speed_m_s", doc: str = "cruise speed") -> Field:
    return Field(key, float, min=0.1, max=40.0, unit="m/s", doc=doc)


def _start_angle() -> Field:
    return Field("start_angle_deg", float, 0.0, -360.0, 360.0, "deg",
                 doc="azimuth of the start point from the centre, from north towards east")


def _direction() -> Field:
    return Field("direction", str, "ccw", choices=DIRECTIONS, doc="seen from above")


WAYPOINT_ITEM = _position("waypoints_m", "one NED waypoint")
"""Each item of a ``waypoints_m`` list."""
SPEED_ITEM = _speed("speeds_m_s", "mean speed of a segment")
"""``speeds_m_s`` as one number, or each item of its list."""

TRAJECTORY_TYPE = Field("type", str, choices=tuple(BUILDERS), doc="the kind of trajectory; "
                        "its keys are listed per type")
TRAJECTORY_FIELDS: Mapping[str, tuple[Field, ...]] = {
    "hover": (_position("position_m", "hover position"), _duration(), _yaw()),
    "circle": (
        _position("center_m", "circle centre; its down component is the flight altitude"),
        Field("radius_m", float, min=0.5, max=500.0, unit="m", doc="circle radius"),
        _speed(),
        _ramp(),
        _cruise(),
        _start_angle(),
        _direction(),
        *_heading_fields(),
        _settle(),
    ),
    "figure8": (
        _position("center_m", "crossing point; its down component is the altitude"),
        Field("half_length_m", float, min=0.5, max=500.0, unit="m",
              doc="reach of each lobe along the axis"),
        Field("half_width_m", float, min=0.5, max=500.0, unit="m",
              doc="half-width of each lobe"),
        _speed(doc="peak speed at cruise (at the crossing)"),
        _ramp("each phase-rate ramp"),
        _cruise("time at the cruise rate"),
        Field("axis_deg", float, 0.0, -360.0, 360.0, "deg",
              doc="long axis, from north towards east"),
        _settle(),
        *_heading_fields(),
    ),
    "helix": (
        _position("center_m", "centre at the start altitude"),
        Field("radius_m", float, min=0.5, max=500.0, unit="m", doc="helix radius"),
        _speed(doc="3-D speed at cruise; must exceed |climb_m_s|"),
        Field("climb_m_s", float, min=-20.0, max=20.0, unit="m/s",
              doc="climb rate at cruise, positive up"),
        _ramp(),
        _cruise(),
        _start_angle(),
        _direction(),
        _settle(),
        *_heading_fields(),
    ),
    "polyline": (
        Field("waypoints_m", list, unit="m", doc="NED vertices, at least 2",
              item=WAYPOINT_ITEM),
        _speed(doc="speed on the legs"),
        _ramp("start and stop ramps"),
        Field("corner_accel_m_s2", float, None, 0.1, 100.0, "m/s^2",
              doc="peak acceleration in a corner; unset: min(limits.max_accel_m_s2, "
              "g tan(limits.max_tilt_deg))"),
        _settle(),
        *_heading_fields(),
    ),
    "waypoints": (
        Field("waypoints_m", list, unit="m", doc="NED points, at least 2, no two "
              "consecutive equal", item=WAYPOINT_ITEM),
        Field("speeds_m_s", list, unit="m/s", doc="mean speed of each segment before the "
              "limits stretch it: one number, or a list with one per segment",
              item=SPEED_ITEM),
        *_heading_fields(),
    ),
    "step": (
        _position("start_m", "position before the step"),
        Field("offset_m", VEC3, min=-100.0, max=100.0, unit="m", doc="NED jump at the step"),
        Field("step_time_s", float, min=0.0, max=3600.0, unit="s",
              doc="time of the step; at most duration_s"),
        _duration(),
        _yaw(),
    ),
}
"""Keys of the ``[trajectory]`` table for each ``type`` (besides ``type`` itself)."""
TRAJECTORY_NOTES: Mapping[str, str] = {
    "hover": "Hold one position.",
    "circle": "A horizontal circle, speed ramped up from rest and back down.",
    "figure8": "A Gerono lemniscate, starting at its crossing point "
               "(`offboard.trajectory.shapes`).",
    "helix": "A circle climbing at a constant rate at cruise.",
    "polyline": "Straight legs at constant speed, corners blended without stopping.",
    "waypoints": "A minimum-snap path from rest to rest through every point, its segment "
                 "times stretched until the `[limits]` hold (`offboard.trajectory.polynomial`).",
    "step": "A position step: the reference jumps by `offset_m` at `step_time_s`.",
}

PROFILE_FIELDS = (
    Field("name", str, "", doc="profile name; empty: the file name without .toml"),
    Field("description", str, "", doc="one line for listings and plots"),
)
VEHICLE_FIELDS = (
    Field("preset", str, "x390", doc="vehicle preset name (x390: the paper's platform)"),
    Field("max_thrust_scale", float, 1.0, 0.2, 3.0,
          doc="the preset's maximum thrust x this (the thrust margin; hover unchanged)"),
)
RATE_FIELDS = (
    Field("plant_hz", int, 1000, 100, 5000, "Hz", doc="plant integration rate"),
    Field("inner_hz", int, 1000, 10, 5000, "Hz",
          doc="rotational (rate) loop; must divide plant_hz"),
    Field("outer_hz", int, 250, 10, 1000, "Hz", doc="translational loop and setpoint "
          "stream; must divide plant_hz and be <= inner_hz"),
)
WIND_FIELDS = (
    Field(
        "mean_m_s",
        VEC3,
        (0.0, 0.0, 0.0),
        -WIND_LIMIT_M_S,
        WIND_LIMIT_M_S,
        "m/s",
        doc="NED mean wind (the air's velocity)",
    ),
    Field("gust_std_m_s", float, 0.0, 0.0, 20.0, "m/s",
          doc="Gauss-Markov turbulence std per axis"),
    Field("gust_time_constant_s", float, 2.0, 0.01, 600.0, "s",
          doc="turbulence correlation time"),
    Field("gust", list, (), doc="[[wind.gust]]: scripted 1-cos gusts, any number"),
)
GUST_FIELDS = (
    Field("start_s", float, min=0.0, max=3600.0, unit="s", doc="gust start"),
    Field("duration_s", float, min=0.01, max=600.0, unit="s", doc="gust length"),
    Field(
        "peak_m_s", VEC3, min=-WIND_LIMIT_M_S, max=WIND_LIMIT_M_S, unit="m/s",
        doc="NED peak gust velocity",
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
SENSOR_FIELDS = (*(
    Field(key, float, _SENSOR_DEFAULTS[key], low, high, unit, doc=doc)
    for key, (low, high, unit, doc) in _SENSOR_RANGES.items()),
    Field("velocity_scale_error", float, 0.0, -0.1, 0.1, "",
          doc="the estimate's horizontal velocity reads (1 + this) x the truth"),
    Field("velocity_rotation_rad", float, 0.0, -0.1, 0.1, "rad",
          doc="... turned by this about NED down (north towards east)"),
    Field("velocity_bias_m_s", VEC3, (0.0, 0.0, 0.0), -1.0, 1.0, "m/s",
          doc="... plus this constant, NED"),
    Field("velocity_bias_walk_m_s", VEC3, (0.0, 0.0, 0.0), 0.0, 2.0, "m/s",
          doc="... plus a wandering bias per axis (first-order Gauss-Markov), these stds "
              "(NED)"),
    Field("velocity_bias_tau_s", VEC3, (2.5, 2.5, 2.5), 0.01, 100.0, "s",
          doc="... with these correlation times (NED)"),
    Field("velocity_bias_full_speed_m_s", float, 0.0, 0.0, 50.0, "m/s",
          doc="... driven in the air by horizontal speed / this up to 1 (0: full at any "
              "speed; never on the ground), decaying over tau when slow"),
    Field("position_wander_m", VEC3, (0.0, 0.0, 0.0), 0.0, 10.0, "m",
          doc="the estimate's position wanders off the truth per axis, its velocity by "
              "the rate of that (critically damped second-order Gauss-Markov, driven off "
              "the ground only), these stds (NED)"),
    Field("position_wander_omega_rad_s", VEC3, (1.0, 1.0, 1.0), 0.01, 100.0, "rad/s",
          doc="... with these natural frequencies (NED; correlation (1 + w t) exp(-w t) "
              "at lag t)"),
)
LIMIT_FIELDS = (
    Field("max_speed_m_s", float, 15.0, 0.1, 50.0, "m/s", doc="peak speed"),
    Field("max_accel_m_s2", float, 20.0, 0.1, 100.0, "m/s^2", doc="peak acceleration"),
    Field("max_tilt_deg", float, 65.0, 1.0, 89.0, "deg",
          doc="peak tilt of the thrust from vertical"),
)
SCORE_FIELDS = (
    Field("response_tolerance_m", float, 0.1, 0.001, 10.0, "m",
          doc="error band for the response time (offboard.metrics)"),
    Field("response_hold_s", float, 1.0, 0.0, 60.0, "s",
          doc="how long the error must stay in the band"),
    Field("response_from_s", float, 0.0, 0.0, 3600.0, "s",
          doc="when the timed response begins (a step's time)"),
    Field("initial_offset_m", VEC3, (0.0, 0.0, 0.0), -20.0, 20.0, "m",
          doc="start displaced from the reference's first point, NED"),
    Field("steady_from_s", float, 3.0, 0.0, 3600.0, "s",
          doc="start of the steady-state MD/RMSE (ss_md_m, ss_rmse_m), after the "
          "response to the start"),
)
SECTIONS = (
    Field("profile", dict, {}, doc="name and description"),
    Field("trajectory", dict, doc="what to fly"),
    Field("limits", dict, {}, doc="kinematic limits the trajectory must keep"),
    Field("geofence", dict, {}, doc="where the vehicle may be"),
    Field("faults", list, [], doc="[[faults]]: faults the bundled plant injects"),
    Field("vehicle", dict, {}, doc="the bundled plant's vehicle (the simulated truth)"),
    Field("airframe", dict, {}, doc="what the companion knows of the vehicle"),
    Field("estimator", dict, {}, doc="what the companion knows of the autopilot's estimate"),
    Field("envelope", dict, {}, doc="what ends a flight that leaves its envelope"),
    Field("rates", dict, {}, doc="loop rates"),
    Field("wind", dict, {}, doc="mean wind, turbulence and scripted gusts"),
    Field("sensors", dict, {}, doc="measurement errors"),
    Field("controller", dict, {}, doc="controller gains over the defaults (free-form)"),
    Field("score", dict, {}, doc="how the flight is scored"),
)
"""The top-level tables of a profile."""

CONVENTIONS = """\
Units are in the key names; angles are in degrees only where the key ends in `_deg`.
Vectors are NED `[north, east, down]` (altitude 20 m is `down = -20`). Every table except
`[trajectory]` is optional. An invalid file is rejected with the file, the dotted key and
what was allowed, e.g. `step.toml: rates.inner_hz = 300 must divide rates.plant_hz = 1000`.
"""
"""What holds for every key, rendered before the tables."""


def _schema() -> tuple[Table, ...]:
    tables = [
        Table("Tables", SECTIONS, "The top level of a profile file."),
        Table("`[profile]`", PROFILE_FIELDS),
        Table("`[trajectory]`", (TRAJECTORY_TYPE,),
              "`type` chooses the trajectory; the other keys of the table depend on it."),
    ]
    tables += [Table(f'`[trajectory]` type = "{kind}"', fields, TRAJECTORY_NOTES[kind])
               for kind, fields in TRAJECTORY_FIELDS.items()]
    tables += [
        Table("`[limits]`", LIMIT_FIELDS,
              "Kinematic limits (`offboard.trajectory.Limits`): they bound the time "
              "allocation of `waypoints` and are what the pre-flight feasibility check "
              "tests, with the vehicle's thrust."),
        Table("`[geofence]`", GEOFENCE_FIELDS,
              "A box or a vertical cylinder (`offboard.config.geofence`); for a cylinder "
              "only the down components of `min_m` / `max_m` count (floor and ceiling). "
              "`min_m` must be below `max_m`; a cylinder's radius must exceed `margin_m`. "
              "The whole trajectory must keep `margin_m` inside before flight; a breach "
              "in flight holds."),
        Table("`[[faults]]`", FAULT_FIELDS,
              "Faults the bundled plant injects (`sitl-plant --profile`, "
              "`offboard.config.faults`), each logged when it starts and ends; any number "
              "of entries. The further keys depend on `kind`:"),
    ]
    tables += [Table(f'`[[faults]]` kind = "{kind.value}"', fields,
                     "" if fields else "No further keys.")
               for kind, fields in FAULT_KIND_FIELDS.items()]
    tables += [
        Table("`[vehicle]`", VEHICLE_FIELDS,
              "The bundled plant's vehicle: the simulated truth, which the companion "
              "does not read."),
        Table("`[airframe]`", AIRFRAME_FIELDS,
              "What the companion knows of the vehicle (`offboard.config.airframe`); "
              "`offboard fly` needs it here, in `--airframe FILE` or as `--mass-kg`."),
        Table("`[estimator]`", ESTIMATOR_FIELDS,
              "What the companion knows of the autopilot's state estimate: how far its "
              "velocity can be trusted against its position (`offboard fly "
              "--velocity-crossover-rad-s` overrides it)."),
        Table("`[envelope]`", ENVELOPE_FIELDS,
              "The companion's guard in flight: any of these ends the take-off, track or "
              "final hover with a brake and the autopilot's hold (ground contact: its "
              "LAND), the result `aborted` with the reason."),
        Table("`[rates]`", RATE_FIELDS, "Integer loop rates."),
        Table("`[wind]`", WIND_FIELDS),
        Table("`[[wind.gust]]`", GUST_FIELDS, "One scripted 1-cos gust per entry."),
        Table("`[sensors]`", SENSOR_FIELDS,
              "Measurement errors (1-sigma); defaults are `SensorConfig`'s."),
        Table("`[controller]`", (),
              "Free-form: controller gains over the defaults, passed to the controller's "
              "own loader (`offboard.config.controller`, "
              "`offboard/config/defaults/controller.toml`), which validates them."),
        Table("`[score]`", SCORE_FIELDS, "How `offboard evaluate` scores a run."),
    ]
    return tuple(tables)


SCHEMA: tuple[Table, ...] = _schema()
"""Every table of a profile with its fields and notes, in file order: the schema."""


def schema_markdown() -> str:
    """The profile schema as Markdown, rendered from the Field tables (``SCHEMA``):
    what ``offboard profile --schema`` prints and ``mission_profiles/SCHEMA.md`` holds."""
    intro = ("Generated from the Field tables by `offboard profile --schema` "
             "(`offboard/config/profile.py`); do not edit.\n\n" + CONVENTIONS)
    return render_markdown(SCHEMA, "Mission profile schema", intro)


def load_profile(path: str | Path, overrides: Mapping[str, Any] | None = None) -> Profile:
    """Read, validate and build the mission profile at ``path``, with ``overrides``
    (dotted key -> value, e.g. ``{"sensors.position_noise_m": 0.04}``, as a campaign
    sets them) applied to the file's tables before validation.

    ``path`` may name a shipped profile instead (``hover``, ``px4_sitl/circle_05g``:
    ``offboard.config.shipped``). Raises ConfigError naming the file and the dotted key on
    any problem.
    """
    path = resolve_profile(path)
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
        estimator=EstimatorModel(**read_table(doc["estimator"], ESTIMATOR_FIELDS,
                                              "estimator", file)),
        envelope=Envelope(**read_table(doc["envelope"], ENVELOPE_FIELDS, "envelope", file)),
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
    fields = {field.key: field for field in TRAJECTORY_FIELDS[kind]}
    if "waypoints_m" in spec:
        spec["waypoints_m"] = _read_items(spec["waypoints_m"], fields["waypoints_m"].item, file)
    if "speeds_m_s" in spec:
        if one_speed:
            spec["speeds_m_s"] = read_table(
                {"speeds_m_s": speeds}, (SPEED_ITEM,), "trajectory", file
            )["speeds_m_s"]
        else:
            spec["speeds_m_s"] = _read_items(spec["speeds_m_s"], fields["speeds_m_s"].item, file)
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
