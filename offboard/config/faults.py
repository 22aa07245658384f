"""Fault injection for the emulated autopilot: scheduled events with a start and a duration.

Four kinds, each active over ``start_s <= t < start_s + duration_s`` of simulated time:

- ``telemetry_dropout``: ``Autopilot.telemetry_suppressed`` is True; the link layer stops
  sending telemetry (the vehicle keeps flying on its own estimate).
- ``sensor_spike``: ``vector`` is added to one sensor (``position`` [m], ``velocity``
  [m/s] or ``gyro`` [rad/s], NED or body FRD as that sensor reports it) in the
  measurement the controllers see and telemetry reports; the truth is untouched.
- ``motor``: motor ``motor`` (1..4, PX4 quad-X numbering as the plant's) produces
  ``efficiency`` (0 failed .. 1 nominal) of its thrust and torque
  (``QuadrotorPlant.motor_efficiency``); nominal again at the end.
- ``gust``: a discrete 1-cos gust of peak ``vector`` [m/s, NED] added to the wind
  (``sitl_plant.physics.wind.GustEvent``: zero at both ends, the peak halfway).

Sources: a CLI string (:func:`parse_fault`), e.g. ``motor:2:0.5@10+5`` (motor 2 at
50 % from t = 10 s for 5 s), ``dropout@12+0.5``, ``spike:velocity:1.5@8+0.1`` (1.5 m/s
on each axis; ``spike:velocity:1.5,0,0@8+0.1`` for north only), ``gust:3,0,0@5+2``; or a
profile's ``[[faults]]`` array of tables (:func:`faults_from_table`)::

    [[faults]]
    kind = "motor"
    start_s = 10.0
    duration_s = 5.0
    motor = 2
    efficiency = 0.5

Pure: no clock and no I/O; ``Autopilot.schedule_fault`` applies the events.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from enum import StrEnum
from typing import Any, NamedTuple

from offboard.config.schema import VEC3, ConfigError, Field, dotted, read_table
from offboard.types import ZERO3, Vec3

MAX_FAULT_TIME_S = 1e6
"""Upper bound of start and duration [s] (a finite, far horizon)."""

SPIKE_SENSORS = ("position", "velocity", "gyro")


class FaultKind(StrEnum):
    TELEMETRY_DROPOUT = "telemetry_dropout"
    SENSOR_SPIKE = "sensor_spike"
    MOTOR = "motor"
    GUST = "gust"


@dataclass(frozen=True, slots=True)
class FaultEvent:
    """One scheduled fault (see the module docstring for each kind's fields).

    start_s: simulated time it starts [s], >= 0.
    duration_s: how long it lasts [s], > 0.
    sensor: ``sensor_spike`` only: one of ``SPIKE_SENSORS``.
    vector: ``sensor_spike`` size (sensor units) or ``gust`` peak [m/s, NED].
    motor: ``motor`` only: 1..4.
    efficiency: ``motor`` only: 0 (failed) .. 1 (nominal).
    """

    kind: FaultKind
    start_s: float
    duration_s: float
    sensor: str = ""
    vector: Vec3 = ZERO3
    motor: int = 0
    efficiency: float = 1.0

    def __post_init__(self) -> None:
        object.__setattr__(self, "kind", FaultKind(self.kind))
        if not 0.0 <= self.start_s <= MAX_FAULT_TIME_S:
            raise ValueError(f"start_s = {self.start_s} is out of range (0 .. 1e6 s)")
        if not 0.0 < self.duration_s <= MAX_FAULT_TIME_S:
            raise ValueError(f"duration_s = {self.duration_s} is out of range (> 0 .. 1e6 s)")
        if not (len(self.vector) == 3 and all(math.isfinite(v) for v in self.vector)):
            raise ValueError(f"vector = {self.vector} must be 3 finite numbers")
        object.__setattr__(self, "vector", tuple(float(v) for v in self.vector))
        if self.kind is FaultKind.SENSOR_SPIKE and self.sensor not in SPIKE_SENSORS:
            raise ValueError(f"sensor = {self.sensor!r} is not one of {', '.join(SPIKE_SENSORS)}")
        if self.kind is FaultKind.MOTOR:
            if self.motor not in (1, 2, 3, 4):
                raise ValueError(f"motor = {self.motor} is out of range (1 .. 4)")
            if not 0.0 <= self.efficiency <= 1.0:
                raise ValueError(f"efficiency = {self.efficiency} is out of range (0 .. 1)")

    @property
    def end_s(self) -> float:
        """When it ends [s] (exclusive)."""
        return self.start_s + self.duration_s

    def describe(self) -> str:
        """A short text for STATUSTEXT and logs, e.g. ``motor 2 at 50%``."""
        if self.kind is FaultKind.TELEMETRY_DROPOUT:
            return "telemetry dropout"
        if self.kind is FaultKind.SENSOR_SPIKE:
            return f"{self.sensor} spike {_vec(self.vector)}"
        if self.kind is FaultKind.MOTOR:
            return f"motor {self.motor} at {100.0 * self.efficiency:.0f}%"
        return f"gust {_vec(self.vector)} m/s"


class FaultLogEntry(NamedTuple):
    """One fault transition: ``phase`` is ``"start"`` or ``"end"`` at ``time_s``."""

    time_s: float
    phase: str
    event: FaultEvent
    text: str


def _vec(v: Vec3) -> str:
    return ",".join(f"{c:g}" for c in v)


# -- CLI strings -----------------------------------------------------------------------------

FAULT_SPEC_FORMS = (
    "dropout@START+DURATION, spike:position|velocity|gyro:SIZE[,SIZE,SIZE]@START+DURATION, "
    "motor:1..4:EFFICIENCY@START+DURATION, gust:N,E,D@START+DURATION "
    "(times in s, e.g. motor:2:0.5@10+5)"
)


def parse_fault(spec: str) -> FaultEvent:
    """A :class:`FaultEvent` from a CLI string (forms in ``FAULT_SPEC_FORMS``).

    Raises ValueError naming ``spec`` and the allowed forms.
    """
    try:
        return _parse(spec)
    except ValueError as exc:
        raise ValueError(f"bad fault {spec!r}: {exc}; allowed: {FAULT_SPEC_FORMS}") from None


def _parse(spec: str) -> FaultEvent:
    head, at, timing = spec.strip().partition("@")
    if not at:
        raise ValueError("missing '@START+DURATION'")
    start_text, plus, duration_text = timing.partition("+")
    if not plus:
        raise ValueError("missing '+DURATION'")
    start, duration = _number(start_text, "start"), _number(duration_text, "duration")
    kind, *args = head.split(":")
    kind = kind.strip().lower()
    if kind in ("dropout", FaultKind.TELEMETRY_DROPOUT.value):
        _arity(args, 0, kind)
        return FaultEvent(FaultKind.TELEMETRY_DROPOUT, start, duration)
    if kind in ("spike", FaultKind.SENSOR_SPIKE.value):
        _arity(args, 2, kind)
        sizes = [_number(s, "size") for s in args[1].split(",")]
        if len(sizes) == 1:
            sizes *= 3
        if len(sizes) != 3:
            raise ValueError("size needs 1 or 3 numbers")
        return FaultEvent(FaultKind.SENSOR_SPIKE, start, duration, sensor=args[0].strip(),
                          vector=tuple(sizes))
    if kind == FaultKind.MOTOR.value:
        _arity(args, 2, kind)
        try:
            motor = int(args[0])
        except ValueError:
            raise ValueError(f"motor number {args[0]!r} is not an integer") from None
        return FaultEvent(FaultKind.MOTOR, start, duration, motor=motor,
                          efficiency=_number(args[1], "efficiency"))
    if kind == FaultKind.GUST.value:
        _arity(args, 1, kind)
        peak = [_number(s, "peak") for s in args[0].split(",")]
        if len(peak) != 3:
            raise ValueError("gust peak needs 3 numbers N,E,D in m/s")
        return FaultEvent(FaultKind.GUST, start, duration, vector=tuple(peak))
    raise ValueError(f"unknown kind {kind!r}")


def _number(text: str, what: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise ValueError(f"{what} {text!r} is not a number") from None
    if not math.isfinite(value):
        raise ValueError(f"{what} {text!r} is not finite")
    return value


def _arity(args: Sequence[str], n: int, kind: str) -> None:
    if len(args) != n:
        raise ValueError(f"{kind} takes {n} ':'-separated argument(s), got {len(args)}")


# -- profile tables ---------------------------------------------------------------------------

FAULT_FIELDS = (
    Field("kind", str, choices=tuple(k.value for k in FaultKind), doc="what goes wrong"),
    Field("start_s", float, min=0.0, max=MAX_FAULT_TIME_S, unit="s",
          doc="start, simulated time"),
    Field("duration_s", float, min=1e-3, max=MAX_FAULT_TIME_S, unit="s", doc="how long"),
)
"""Keys every ``[[faults]]`` entry has."""
FAULT_KIND_FIELDS: dict[FaultKind, tuple[Field, ...]] = {
    FaultKind.TELEMETRY_DROPOUT: (),
    FaultKind.SENSOR_SPIKE: (
        Field("sensor", str, choices=SPIKE_SENSORS, doc="which measurement"),
        Field("size", VEC3, min=-1e3, max=1e3, doc="added per axis, in the sensor's unit"),
    ),
    FaultKind.MOTOR: (
        Field("motor", int, min=1, max=4, doc="motor number, PX4 quad-X"),
        Field("efficiency", float, min=0.0, max=1.0, doc="thrust x this: 0 failed .. 1 nominal"),
    ),
    FaultKind.GUST: (
        Field("peak_m_s", VEC3, min=-100.0, max=100.0, unit="m/s", doc="gust peak, NED"),
    ),
}
"""The further keys of each kind."""


def faults_from_table(tables: Any, file: str, where: str = "faults") -> tuple[FaultEvent, ...]:
    """Events from a profile's ``[[faults]]`` array (list of tables), in order.

    Keys: ``kind``, ``start_s``, ``duration_s`` and per kind ``sensor`` + ``size``
    (sensor_spike), ``motor`` + ``efficiency`` (motor), ``peak_m_s`` (gust). Raises
    ConfigError naming ``file``, the key (``faults[1].efficiency``) and the allowed range.
    """
    if not isinstance(tables, Sequence) or isinstance(tables, str | bytes):
        raise ConfigError(file, f"{where} must be an array of tables ([[{where}]])", where)
    events = []
    for i, table in enumerate(tables):
        at = f"{where}[{i}]"
        if not isinstance(table, Mapping):
            raise ConfigError(file, f"{at} must be a table, got {table!r}", at)
        kind = read_table({"kind": table.get("kind")} if "kind" in table else {},
                          FAULT_FIELDS[:1], at, file)["kind"]
        kind = FaultKind(kind)
        v = read_table(table, FAULT_FIELDS + FAULT_KIND_FIELDS[kind], at, file)
        try:
            events.append(FaultEvent(
                kind, v["start_s"], v["duration_s"], sensor=v.get("sensor", ""),
                vector=v.get("size", v.get("peak_m_s", ZERO3)), motor=v.get("motor", 0),
                efficiency=v.get("efficiency", 1.0)))
        except ValueError as exc:  # cross-field checks that read_table does not do
            raise ConfigError(file, f"{at}: {exc}", dotted(at, "kind")) from None
    return tuple(events)
