"""What the autopilot does between our setpoint and its motors, read from its parameters.

A body-rate + thrust setpoint is not flown as sent. Both autopilots take the thrust as
linear thrust scaled by their hover thrust (``offboard.control.thrust_model``);
ArduPilot also

- multiplies it by ``1 / cos(tilt)`` when ``ATC_ANGLE_BOOST`` is on
  (``AC_AttitudeControl_Multi::get_throttle_boosted``: ``throttle / clamp(cos_tilt, 0.1,
  1) * clamp(10 cos_tilt, 0, 1)`` with the measured ``cos(roll) cos(pitch)``), and
- shapes body-rate targets before its rate PIDs (``input_rate_bf_roll_pitch_yaw``):
  their angular acceleration is limited to ``ATC_ACCEL_R/P/Y_MAX`` [cdeg/s^2, 0 = no
  limit] and their size to ``ATC_RATE_R/P/Y_MAX`` [deg/s, 0 = no limit].

PX4 passes offboard body rates to its rate controller unclamped (``mavlink_receiver.cpp``
-> ``vehicle_rates_setpoint``, read in PX4's code only: PX4 SITL cannot run here); its
``MC_ROLLRATE_MAX`` / ``MC_PITCHRATE_MAX`` / ``MC_YAWRATE_MAX`` bound its own attitude
controller, and this app keeps its setpoints within them too.

:func:`prepare_inner_loop` reads these, and with ``configure`` sets what gives the paper's
law full performance (ArduPilot: ``GUID_OPTIONS`` bit 3, ``ATC_ANGLE_BOOST 0``,
``ATC_ACCEL_R_MAX 0``, ``ATC_ACCEL_P_MAX 0``; both autopilots: the setpoint timeout
``GUID_TIMEOUT`` / ``COM_OF_LOSS_T`` down to ``SETPOINT_TIMEOUT_S``, which it otherwise
warns about). Without ``configure`` the app adapts
instead: angle boost is divided out of the thrust it sends (:meth:`InnerLoop.thrust_to_send`)
and the attitude feedback is shaped for the acceleration limits
(``offboard.control.cascade.for_inner_loop``), so the slower inner loop is never driven into
a limit cycle; only ``GUID_OPTIONS`` bit 3, without which the thrust field is a climb rate,
is required. Every parameter written is recorded (:class:`ParamChange`) for the summary
and for ``--restore-params``.
"""

from __future__ import annotations

import asyncio
import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Protocol

from offboard.mavlink.dialect import Flavor
from offboard.types import Vec3

GUID_OPTIONS_THRUST = 8  # ArduPilot GUID_OPTIONS bit 3: SET_ATTITUDE_TARGET thrust is thrust
SETPOINT_TIMEOUT_S = 0.3
"""What ``--configure`` sets ArduPilot's GUID_TIMEOUT and PX4's COM_OF_LOSS_T to, and the
most either may be without a warning. Until the timeout the autopilot flies the *last*
body-rate setpoint: measured on ArduCopter SITL with the default GUID_TIMEOUT 3 s, a
companion that died mid-circle (0.7 rad/s roll rate) left the vehicle rolling past 90 deg
into the ground at 11 m/s. 0.3 s is 75 setpoints at 250 Hz, three times the companion's
own stale-telemetry limit."""
INF3: Vec3 = (math.inf, math.inf, math.inf)
BOOST_MIN_COS = 0.1  # get_throttle_boosted: cos_tilt clamped to 0.1 .. 1


class ParamAccess(Protocol):
    async def read_param(self, name: str) -> float: ...
    async def write_param(self, name: str, value: float, integer: bool) -> float: ...


class InnerLoopError(RuntimeError):
    """A parameter that makes offboard flight impossible and that we may not change."""


@dataclass(frozen=True)
class ParamChange:
    name: str
    old: float
    new: float
    integer: bool


@dataclass(frozen=True)
class InnerLoop:
    """The autopilot's thrust and rate path, as its parameters describe it.

    hover_thrust: linear hover thrust (MPC_THR_HOVER / MOT_THST_HOVER), 0..1.
    angle_boost: the autopilot divides the thrust by cos(tilt) (ArduPilot ATC_ANGLE_BOOST).
    max_rate_rad_s: the rate-target limits per axis (inf = none).
    max_accel_rad_s2: the rate-target acceleration limits per axis (inf = none).
    changes: parameters written by :func:`prepare_inner_loop`, in order.
    """

    hover_thrust: float
    angle_boost: bool = False
    max_rate_rad_s: Vec3 = INF3
    max_accel_rad_s2: Vec3 = INF3
    changes: tuple[ParamChange, ...] = field(default=())

    def thrust_to_send(self, thrust: float, cos_tilt: float) -> float:
        """The thrust field that makes the autopilot apply ``thrust``: divided back by the
        angle boost it will multiply in (``cos_tilt`` = the measured ``cos(roll)
        cos(pitch)``, the body z axis' down component). Exact for tilts up to 84 deg."""
        if not self.angle_boost:
            return thrust
        return thrust * max(BOOST_MIN_COS, min(1.0, cos_tilt))

    def describe(self) -> str:
        def axes(v: Vec3, unit: float, name: str) -> str:
            return "/".join("none" if math.isinf(x) else f"{x * unit:.0f}" for x in v) + name

        return (f"hover thrust {self.hover_thrust:.3f}, angle boost "
                f"{'compensated' if self.angle_boost else 'off'}, rate limits "
                f"{axes(self.max_rate_rad_s, 180.0 / math.pi, ' deg/s')}, rate-target "
                f"acceleration limits {axes(self.max_accel_rad_s2, 180.0 / math.pi, ' deg/s^2')}")


def _limit(value: float, unit: float) -> float:
    """An autopilot limit parameter in SI, 0 (or less) meaning none."""
    return value * unit if value > 0.0 else math.inf


async def prepare_inner_loop(session: ParamAccess, flavor: Flavor, configure: bool,
                             log: Callable[[str], None] = print,
                             dry_run: bool = False) -> InnerLoop:
    """Read (and with ``configure`` set) the parameters above; raises InnerLoopError for
    ArduPilot's GUID_OPTIONS without bit 3 and no ``configure``, TimeoutError for a
    parameter that is not answered. ``dry_run``: nothing is written; the result and its
    ``changes`` are what ``configure`` would make them."""
    changes: list[ParamChange] = []

    async def write(name: str, old: float, new: float, integer: bool) -> float:
        if dry_run:
            changes.append(ParamChange(name, old, new, integer))
            log(f"parameter {name} {old:g} -> {new:g} (--configure; dry run: not written)")
            return new
        got = await session.write_param(name, new, integer)
        changes.append(ParamChange(name, old, got, integer))
        log(f"parameter {name} {old:g} -> {got:g} (--configure)")
        return got

    async def setpoint_timeout(name: str) -> None:
        value = await session.read_param(name)
        if value > SETPOINT_TIMEOUT_S:
            if configure:
                await write(name, value, SETPOINT_TIMEOUT_S, False)
            else:
                log(f"WARNING: {name} = {value:g} s: if this companion stops, the autopilot "
                    f"flies its last body-rate setpoint for {value:g} s (it can roll the "
                    f"vehicle over); set {name} <= {SETPOINT_TIMEOUT_S:g} or pass --configure")

    if flavor is Flavor.PX4:
        await setpoint_timeout("COM_OF_LOSS_T")
        hover = await session.read_param("MPC_THR_HOVER")
        deg = math.pi / 180.0
        rates = tuple([_limit(await session.read_param(n), deg) for n in
                       ("MC_ROLLRATE_MAX", "MC_PITCHRATE_MAX", "MC_YAWRATE_MAX")])
        return InnerLoop(hover, False, rates, INF3, tuple(changes))

    hover = await session.read_param("MOT_THST_HOVER")
    opts = int(await session.read_param("GUID_OPTIONS"))
    if not opts & GUID_OPTIONS_THRUST:
        if not configure:
            raise InnerLoopError(
                f"GUID_OPTIONS = {opts}: bit 3 (8) must be set so SET_ATTITUDE_TARGET thrust "
                "is thrust, not climb rate; set it or pass --configure")
        await write("GUID_OPTIONS", opts, opts | GUID_OPTIONS_THRUST, True)
    await setpoint_timeout("GUID_TIMEOUT")
    boost = await session.read_param("ATC_ANGLE_BOOST")
    if boost and configure:
        boost = await write("ATC_ANGLE_BOOST", boost, 0, True)
    accel = []
    for axis in "RPY":
        name = f"ATC_ACCEL_{axis}_MAX"
        value = await session.read_param(name)
        if configure and axis in "RP" and value > 0.0:
            value = await write(name, value, 0.0, False)
        accel.append(_limit(value, math.radians(0.01)))  # centideg/s^2 -> rad/s^2
    rates = [_limit(await session.read_param(f"ATC_RATE_{axis}_MAX"), math.radians(1.0))
             for axis in "RPY"]
    return InnerLoop(hover, bool(boost), tuple(rates), tuple(accel), tuple(changes))


PX4_SAVE_SETTLE_S = 1.5
"""How long after its disarm PX4 is left alone before parameters are written back [s].

At every disarm PX4's commander changes a parameter itself (COM_FLIGHT_UUID + 1,
``Commander.cpp``, with no PARAM_VALUE for it), and 300 ms after any change PX4 saves all
parameters to its file and reads the file back to verify it (``autosave.cpp``,
``param_save_default``). A PARAM_SET landing between that write and that check fails the
check, and PX4 SITL then freezes in the retry's 10 ms sleep: no HEARTBEAT on any link,
"attempt 2" never printed, the process alive (measured: PX4 SITL of ../shared/px4-sitl,
Dec 25; writes at 270-280 ms after a change froze it on the 4th try; stop 24's CI and a
make test-px4 run failed so after tools/px4_anchor.py restored its limits at the
landing). 1.5 s after the disarm that save is over even with PX4's clock at a quarter of
real time; the writes that follow are done within the 300 ms their own save waits."""


async def restore_params(session: ParamAccess, changes: tuple[ParamChange, ...],
                         log: Callable[[str], None] = print,
                         flavor: Flavor | None = None) -> list[str]:
    """Write back the old values of ``changes`` (last first), after the disarm: on PX4
    (``flavor``) :data:`PX4_SAVE_SETTLE_S` later, elsewhere at once; returns the failures."""
    settle_s = PX4_SAVE_SETTLE_S if flavor is Flavor.PX4 else 0.0
    if changes and settle_s > 0.0:
        log(f"restoring parameters in {settle_s:g} s (the autopilot's own save first)")
        await asyncio.sleep(settle_s)
    failed = []
    for c in reversed(changes):
        try:
            got = await session.write_param(c.name, c.old, c.integer)
            log(f"parameter {c.name} restored to {got:g}")
        except (TimeoutError, OSError, RuntimeError) as exc:  # RuntimeError: ParamError
            failed.append(f"{c.name}: {exc}")
    return failed
