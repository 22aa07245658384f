"""ArduPilot Copter's rules: parameters, mode numbers, GUIDED's SET_ATTITUDE_TARGET
(body rates, climb-rate or thrust meaning of the thrust field, GUID_TIMEOUT).

Followed from ArduPilot's code (``ArduCopter/mode.h`` mode numbers,
``ArduCopter/GCS_MAVLink_Copter.cpp`` SET_ATTITUDE_TARGET handling, ``mode_guided.cpp``
timeouts and takeoff), as cited in ``../shared/PROTOCOL_NOTES.md``; the reference it is
checked against is real ArduCopter SITL (``../shared/ardupilot-sitl/``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from offboard.control.pid import px4_attitude_rates
from offboard.control.rotation import q_body_z, q_normalize
from offboard.control.thrust_model import G_M_S2
from offboard.mavlink.dialect import APM_MODES, Flavor, Mode
from offboard.types import ZERO3, Quat, Vec3
from sitl_plant.autopilot.base import (
    NAN4,
    OUTER_EVERY,
    PLANT_DT_S,
    RESULT_DENIED,
    RESULT_UNSUPPORTED,
    AttitudeTargetEcho,
    Autopilot,
    CommandResult,
    ParamSpec,
    yaw_of,
)
from sitl_plant.physics import Measurement, VehicleParams

SPEED_UP_M_S = 2.5  # WPNAV_SPEED_UP default 250 cm/s
SPEED_DN_M_S = 1.5  # WPNAV_SPEED_DN default 150 cm/s
UNIT_Q_TOL = 1e-3
"""``Quaternion::is_unit_length``: ``|q.q - 1| < 1e-3``; GUIDED drops a
SET_ATTITUDE_TARGET whose used quaternion fails it (``GCS_MAVLink_Copter.cpp``)."""

_MODES: dict[Mode, int] = dict(APM_MODES)
_BY_NUMBER = {v: k for k, v in _MODES.items()}


@dataclass(frozen=True, slots=True)
class GuidedSetpoint:
    """ArduPilot GUIDED angle/rate target: body rates and a climb rate [m/s, up] or a
    normalized thrust (GUID_OPTIONS bit 3)."""

    body_rates_rad_s: Vec3
    climb_rate_m_s: float
    thrust_normalized: float | None
    t_s: float
    attitude_q: Quat | None = None  # body FRD -> NED, unit; rates are feed-forward then
    type_mask: int = 128
    thrust_field: float = math.nan  # the message's thrust field as received



class ArduPilotAutopilot(Autopilot):
    """ArduPilot Copter (4.5-4.7 GUIDED); OFFBOARD here is GUIDED."""

    flavor = Flavor.ARDUPILOT
    initial_mode = Mode.MANUAL
    land_disarm_s = 1.0  # the land detector's disarm delay

    @classmethod
    def param_specs(cls, vehicle: VehicleParams) -> dict[str, ParamSpec]:
        # MOT_THST_HOVER defaults to the vehicle's true value, as if MOT_HOVER_LEARN had
        # converged.
        hover = round(vehicle.hover_thrust_normalized, 4)
        return {
            "MOT_THST_HOVER": ParamSpec(hover, 0.2, 0.8, False, "hover thrust, normalized"),
            "MOT_THST_EXPO": ParamSpec(vehicle.thrust_curve_factor, -1.0, 1.0, False,
                                       "thrust curve expo"),
            "GUID_OPTIONS": ParamSpec(0, 0, 1023, True, "guided options bitmask"),
            "GUID_TIMEOUT": ParamSpec(3.0, 0.1, 5.0, False, "guided setpoint timeout in s"),
            "ANGLE_MAX": ParamSpec(3000, 1000, 8000, True, "max lean angle in centidegrees"),
        }

    @property
    def custom_mode(self) -> int:
        mode = Mode.OFFBOARD if self.mode is Mode.TAKEOFF else self.mode
        if mode is Mode.POSCTL:
            mode = Mode.HOLD
        return _MODES[mode]

    def set_custom_mode(self, custom_mode: int) -> CommandResult:
        mode = _BY_NUMBER.get(custom_mode)
        if mode is None:
            return self._refuse(RESULT_UNSUPPORTED, f"mode {custom_mode:#x} not supported")
        return self.set_mode(mode)

    def _custom_mode_of_command(self, params: tuple[float, ...]) -> int:
        return int(params[1])

    def set_attitude_target(self, type_mask: int, rates: Vec3, thrust: float,
                            q: Quat | None = None) -> bool:
        """ArduPilot Copter GUIDED (GCS_MAVLink_Copter.cpp, rates since 4.2, PR 18833).

        Only in GUIDED; the thrust field cannot be ignored (bit 64); body rates are used
        when all three are given, a mix re-initialises guided (position hold); with the
        attitude ignored (bit 128) the rates drive it, with the attitude used ``q`` must
        be unit length (``|q.q - 1| < 1e-3``, else the message is dropped) and the rates
        are its feed-forward (``set_angle``). The thrust field is a climb rate (0.5
        hold, 1 climb at WPNAV_SPEED_UP, 0 descend at WPNAV_SPEED_DN) unless
        GUID_OPTIONS bit 3 (8) makes it thrust.
        """
        use_att = not type_mask & 128
        if self.mode is not Mode.OFFBOARD or type_mask & 64 or (use_att and q is None):
            return False
        if not all(math.isfinite(v) for v in (*rates, thrust, *(q if use_att else ()))):
            return False
        q_d: Quat | None = None
        if use_att:
            if abs(sum(c * c for c in q) - 1.0) >= UNIT_Q_TOL:
                self._note(4, "Guided: attitude quaternion not unit length, ignored")
                return False
            q_d = q_normalize(tuple(float(c) for c in q))
        ignored = type_mask & 0b111
        if ignored and ignored != 0b111:
            self._attitude_sp = None
            self._hold_here()
            return False
        if ignored == 0b111:
            rates = ZERO3
        use_thrust = bool(int(self.params["GUID_OPTIONS"]) & 8)
        if use_thrust:
            climb, u = 0.0, min(1.0, max(0.0, thrust))
        else:
            c = min(1.0, max(0.0, thrust))
            climb = (c - 0.5) * 2.0 * (SPEED_UP_M_S if c > 0.5 else SPEED_DN_M_S)
            u = None
        if not self.airborne and self.armed and (climb > 0.0 or (u is not None and u > 0.0)):
            self._start_flying()  # a positive thrust or climb rate triggers takeoff
            self._climb_int = 0.0
        self._attitude_sp = GuidedSetpoint(rates, climb, u, self.t_s, q_d, type_mask,
                                         float(thrust))
        self._position_sp = None
        self._pos_echo = None
        return True


    def _attitude_control(self, step: int, meas: Measurement) -> None:
        if step % OUTER_EVERY:
            return
        sp = self._attitude_sp
        dt = OUTER_EVERY * PLANT_DT_S
        if self.t_s - sp.t_s > self.params["GUID_TIMEOUT"]:
            # Time-out: roll/pitch level, yaw rate zero, climb rate zero.
            yaw = yaw_of(meas.attitude_q)
            q_level = (math.cos(0.5 * yaw), 0.0, 0.0, math.sin(0.5 * yaw))
            g = self.builtin_cfg.pid
            self._rate_cmd = px4_attitude_rates(meas.attitude_q, q_level, g.att_p_per_s, 0.0,
                                                g.max_rate_rad_s)
            climb, u = 0.0, None
            self._att_echo = AttitudeTargetEcho(self.t_s, q_level, ZERO3, 0.5, 0)
        elif sp.attitude_q is not None:
            # AC_AttitudeControl input_quaternion with the rates as feed-forward; the
            # attitude P law is PX4's here (one attitude loop for both flavours).
            g = self.builtin_cfg.pid
            fb = px4_attitude_rates(meas.attitude_q, sp.attitude_q, g.att_p_per_s, 0.0,
                                    g.max_rate_rad_s)
            ff = sp.body_rates_rad_s
            self._rate_cmd = (fb[0] + ff[0], fb[1] + ff[1], fb[2] + ff[2])
            climb, u = sp.climb_rate_m_s, sp.thrust_normalized
            self._att_echo = AttitudeTargetEcho(sp.t_s, sp.attitude_q, ff, sp.thrust_field,
                                                sp.type_mask)
        else:
            self._rate_cmd = sp.body_rates_rad_s
            climb, u = sp.climb_rate_m_s, sp.thrust_normalized
            self._att_echo = AttitudeTargetEcho(sp.t_s, NAN4, sp.body_rates_rad_s,
                                                sp.thrust_field, sp.type_mask)
        if u is None:
            # Vertical velocity PI (NED, down positive) -> collective thrust.
            g = self.builtin_cfg.pid
            e = -climb - meas.velocity_m_s[2]
            self._climb_int = min(G_M_S2, max(-G_M_S2, self._climb_int
                                               + g.vel_i_per_s2[2] * e * dt))
            a_down = g.vel_p_per_s[2] * e + self._climb_int
            r33 = max(0.3, q_body_z(meas.attitude_q)[2])
            thrust_n = self.vehicle.mass_kg * (G_M_S2 - a_down) / r33
            u = self._pos_ctrl.thrust_model.to_normalized(thrust_n)
        self._thrust_u = u


    def _builtin_thrust_and_tilt(self) -> tuple[float, float, float]:
        p = self.params
        return (p["MOT_THST_HOVER"], min(1.0, max(0.0, p["MOT_THST_EXPO"])),
                math.radians(p["ANGLE_MAX"] / 100.0))

    def _takeoff_denial(self) -> CommandResult | None:
        if self.mode is not Mode.OFFBOARD:
            return self._refuse(RESULT_DENIED, "Takeoff denied: mode is not GUIDED")
        return None

    def _accept_position_target(self) -> bool:
        return self.mode is Mode.OFFBOARD  # GUIDED only

    def _mode_after_disarm(self) -> Mode:
        return Mode.OFFBOARD if self.mode is Mode.TAKEOFF else self.mode  # part of GUIDED

    def _mode_after_takeoff(self) -> Mode:
        return Mode.OFFBOARD  # ArduPilot stays in GUIDED
