"""Vehicle constants of the plant: the parameters of the paper's eqs (1)-(8), validated.

A preset is a TOML file in ``sitl_plant/vehicles/``; every key carries its unit in its
name. :func:`load_vehicle` checks each key (missing, unknown, wrong type, out of range)
and raises :class:`VehicleConfigError` naming the file, the key and the allowed range.
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass, field, fields, replace
from pathlib import Path
from typing import Any

GRAVITY_M_S2 = 9.80665
"""Standard gravity g of eq (1) [m/s^2]; gravity acts along +e3 (NED down)."""


PRESET_DIR = Path(__file__).resolve().parent.parent / "vehicles"
"""The bundled presets (``sitl_plant/vehicles``, installed as package data)."""


class VehicleConfigError(ValueError):
    """A vehicle preset is malformed; the message names the file, the key and the range."""


# key -> (lower bound, upper bound, unit for messages). Arrays have three elements,
# each checked against the same bounds.
_RANGES: dict[str, tuple[float, float, str]] = {
    "mass_kg": (0.05, 50.0, "kg"),
    "inertia_kg_m2": (1e-6, 10.0, "kg m^2"),
    "arm_length_m": (0.02, 2.0, "m"),
    "thrust_coeff_n_s2_rad2": (1e-9, 1e-2, "N s^2/rad^2"),
    "torque_ratio_m": (1e-4, 0.2, "m"),
    "rotor_inertia_kg_m2": (0.0, 1e-2, "kg m^2"),
    "motor_time_constant_s": (0.002, 0.5, "s"),
    "rotor_speed_min_rad_s": (0.0, 10000.0, "rad/s"),
    "rotor_speed_max_rad_s": (1.0, 20000.0, "rad/s"),
    "drag_coeff_n_s_m": (0.0, 10.0, "N s/m"),
    "drag_lift_coeff_n_s2_m2": (0.0, 1.0, "N s^2/m^2"),
    "angular_damping_n_m_s_rad": (0.0, 1.0, "N m s/rad"),
    "thrust_curve_factor": (0.0, 1.0, ""),
}
_VECTOR_KEYS = frozenset({"inertia_kg_m2", "drag_coeff_n_s_m"})

MOTOR_MODELS = ("rotor_speed", "thrust")
"""``motor_model``: what the first-order motor lag ``motor_time_constant_s`` acts on.
``"rotor_speed"``: the rotor speed, ``r_dot = (r_cmd - r) / tau_m`` with thrust ``c_t r^2``
(a real ESC and motor, the paper's model); ``"thrust"``: the thrust itself, ``T_dot =
(T_cmd - T) / tau_m`` with ``T = c_t r^2`` (PX4 SIH: ``sih.cpp`` ``read_motors`` filters
the actuator output u and makes ``T_MAX u``)."""
GROUND_CONTACTS = ("friction", "sih")
"""``ground_contact``: how the ground plane z = 0 holds the vehicle. ``"friction"``: no
penetration, sliding and yawing stopped with ``GROUND_DAMPING_TIME_S``, held upright;
``"sih"``: PX4 SIH's fake ground (``sih.cpp`` ``equations_of_motion``): at or below the
plane with the net force pointing down, the ground cancels every force, and on first
contact the velocity too (in one step); rotation stays free."""
AUTOPILOT_FLAVOURS = ("px4", "ardupilot")
"""The tables allowed under ``[autopilot_params]``."""
_CHOICES: dict[str, tuple[str, ...]] = {"motor_model": MOTOR_MODELS,
                                        "ground_contact": GROUND_CONTACTS}
"""Optional keys (a preset without one gets the first choice, the paper's model)."""


@dataclass(frozen=True, slots=True)
class VehicleParams:
    """Rigid body, rotor and drag constants (SI units, the unit in each name).

    Rotor numbering is PX4 quad-X: 1 front-right CCW, 2 rear-left CCW, 3 front-left CW,
    4 rear-right CW; index ``i`` of a 4-tuple is motor ``i + 1``.
    """

    mass_kg: float
    inertia_kg_m2: tuple[float, float, float]  # diag(Jxx, Jyy, Jzz) of eq (4)
    arm_length_m: float  # l in (7): centre of mass to rotor axis
    thrust_coeff_n_s2_rad2: float  # c_t in (6): rotor thrust = c_t r^2
    torque_ratio_m: float  # c_r = c_m / c_t in (7)
    rotor_inertia_kg_m2: float  # J_r in (8)
    motor_time_constant_s: float  # tau_m: r_dot = (sat(r_cmd) - r) / tau_m
    rotor_speed_min_rad_s: float
    rotor_speed_max_rad_s: float
    drag_coeff_n_s_m: tuple[float, float, float]  # k_x, k_y, k_z in (5)
    drag_lift_coeff_n_s2_m2: float  # k_h in (5)
    angular_damping_n_m_s_rad: float  # rotational drag torque -k_w * omega
    thrust_curve_factor: float  # true THR_MDL_FAC-style f: T = T_max (f u^2 + (1-f) u)
    motor_model: str = MOTOR_MODELS[0]  # what the motor lag acts on (MOTOR_MODELS)
    ground_contact: str = GROUND_CONTACTS[0]  # the ground plane's model (GROUND_CONTACTS)
    # (flavour, name, value): autopilot parameters this airframe sets, as a PX4 airframe
    # file's `param set-default` (the TOML's [autopilot_params.px4] / .ardupilot tables);
    # the autopilot emulation checks the names and ranges
    autopilot_params: tuple[tuple[str, str, float], ...] = ()
    source: str = field(default="VehicleParams", compare=False)  # named in error messages

    def __post_init__(self) -> None:
        for spec in fields(self):
            if spec.name in _RANGES:
                _check_range(self.source, spec.name, getattr(self, spec.name))
            elif spec.name in _CHOICES and getattr(self, spec.name) not in _CHOICES[spec.name]:
                raise VehicleConfigError(
                    f"{self.source}: {spec.name} = {getattr(self, spec.name)!r} is not one of "
                    + ", ".join(repr(c) for c in _CHOICES[spec.name]))
        for flavour, name, value in self.autopilot_params:
            if flavour not in AUTOPILOT_FLAVOURS or not _is_number(value):
                raise VehicleConfigError(
                    f"{self.source}: autopilot_params.{flavour}.{name} = {value!r}: needs a "
                    f"number under one of {', '.join(AUTOPILOT_FLAVOURS)}")
        jxx, jyy, jzz = self.inertia_kg_m2
        if jxx + jyy < jzz or jyy + jzz < jxx or jzz + jxx < jyy:
            raise VehicleConfigError(
                f"{self.source}: inertia_kg_m2 = {_show(self.inertia_kg_m2)} violates the "
                "triangle inequality of principal moments (each <= sum of the other two)"
            )
        if self.rotor_speed_min_rad_s >= self.rotor_speed_max_rad_s:
            raise VehicleConfigError(
                f"{self.source}: rotor_speed_min_rad_s = {self.rotor_speed_min_rad_s} must be "
                f"below rotor_speed_max_rad_s = {self.rotor_speed_max_rad_s} rad/s"
            )
        if self.thrust_to_weight <= 1.0:
            raise VehicleConfigError(
                f"{self.source}: max thrust {self.max_thrust_n:.3g} N cannot lift the weight "
                f"{self.weight_n:.3g} N (raise thrust_coeff_n_s2_rad2 or rotor_speed_max_rad_s)"
            )
        if self.min_thrust_n >= self.weight_n:
            raise VehicleConfigError(
                f"{self.source}: idle thrust {self.min_thrust_n:.3g} N at rotor_speed_min_rad_s "
                f"lifts the weight {self.weight_n:.3g} N (the vehicle could never descend)"
            )

    @property
    def weight_n(self) -> float:
        """m g [N]."""
        return self.mass_kg * GRAVITY_M_S2

    @property
    def max_thrust_n(self) -> float:
        """Collective thrust with every rotor at ``rotor_speed_max_rad_s``: 4 c_t r_max^2 [N]."""
        return 4.0 * self.thrust_coeff_n_s2_rad2 * self.rotor_speed_max_rad_s**2

    @property
    def min_thrust_n(self) -> float:
        """Collective thrust with every rotor idling at ``rotor_speed_min_rad_s`` [N]."""
        return 4.0 * self.thrust_coeff_n_s2_rad2 * self.rotor_speed_min_rad_s**2

    @property
    def thrust_to_weight(self) -> float:
        """max_thrust_n / (m g) [-]."""
        return self.max_thrust_n / self.weight_n

    @property
    def hover_rotor_speed_rad_s(self) -> float:
        """Rotor speed at which 4 c_t r^2 = m g [rad/s]."""
        return math.sqrt(self.weight_n / (4.0 * self.thrust_coeff_n_s2_rad2))

    @property
    def hover_thrust_linear(self) -> float:
        """Hover thrust as a fraction of the maximum, ``m g / T_max``: the linear units of
        PX4's MPC_THR_HOVER and ArduPilot's MOT_THST_HOVER."""
        return self.weight_n / self.max_thrust_n

    @property
    def arm_moment_m(self) -> float:
        """a = l sqrt(2)/2, the roll and pitch lever arm in G1 (7) [m]."""
        return self.arm_length_m * math.sqrt(0.5)

    @property
    def g1(self) -> tuple[tuple[float, float, float, float], ...]:
        """G1 of eq (7), rows (f, tau_phi, tau_theta, tau_psi) per unit rotor thrust."""
        a = self.arm_moment_m
        c_r = self.torque_ratio_m
        return (
            (1.0, 1.0, 1.0, 1.0),
            (-a, a, a, -a),
            (a, -a, a, -a),
            (c_r, c_r, -c_r, -c_r),
        )

    def thrust_fraction(self, actuator: float) -> float:
        """The motor's true thrust for an actuator command in 0..1, as a fraction of its
        maximum: ``f a^2 + (1 - f) a`` (the ESC and motor; the autopilot inverts its own
        model of this curve before it outputs ``a``)."""
        f = self.thrust_curve_factor
        return f * actuator * actuator + (1.0 - f) * actuator


def _allowed(key: str) -> str:
    low, high, unit = _RANGES[key]
    return f"({low:g} .. {high:g} {unit})" if unit else f"({low:g} .. {high:g})"


def _show(value: float | tuple[float, ...]) -> str:
    if isinstance(value, tuple):
        return "[" + ", ".join(f"{element:g}" for element in value) + "]"
    return f"{value:g}"


def _check_range(source: str, key: str, value: float | tuple[float, ...]) -> None:
    low, high, _ = _RANGES[key]
    elements = value if key in _VECTOR_KEYS else (value,)
    if not all(low <= element <= high for element in elements):
        raise VehicleConfigError(
            f"{source}: {key} = {_show(value)} is out of range {_allowed(key)}"
        )


def _is_number(value: object) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool)


def _parse_value(source: str, key: str, value: object) -> float | tuple[float, float, float]:
    if key in _VECTOR_KEYS:
        if not (isinstance(value, list) and len(value) == 3 and all(map(_is_number, value))):
            raise VehicleConfigError(
                f"{source}: {key} = {value!r} must be a list of 3 numbers {_allowed(key)}"
            )
        return (float(value[0]), float(value[1]), float(value[2]))
    if not _is_number(value):
        raise VehicleConfigError(f"{source}: {key} = {value!r} must be a number {_allowed(key)}")
    return float(value)


def _resolve(name_or_path: str | Path) -> Path:
    path = Path(name_or_path)
    if isinstance(name_or_path, Path) or path.suffix == ".toml" or len(path.parts) > 1:
        return path
    candidate = PRESET_DIR / f"{name_or_path}.toml"
    if not candidate.is_file():
        known = ", ".join(sorted(p.stem for p in PRESET_DIR.glob("*.toml")))
        raise VehicleConfigError(f"unknown vehicle preset {name_or_path!r} (known: {known})")
    return candidate


def with_max_thrust_scale(params: VehicleParams, scale: float) -> VehicleParams:
    """``params`` with its maximum thrust times ``scale`` (the maximum rotor speed times
    sqrt(scale)): a smaller or larger thrust margin over the same hover; validated again
    (VehicleConfigError when it can no longer lift its weight)."""
    if scale == 1.0:
        return params
    return replace(params, rotor_speed_max_rad_s=params.rotor_speed_max_rad_s * math.sqrt(scale),
                   source=f"{params.source} (max thrust x {scale:g})")


def load_vehicle(name_or_path: str | Path) -> VehicleParams:
    """Load and validate a vehicle preset.

    A bare name such as ``"x390"`` is a bundled preset (``sitl_plant/vehicles/x390.toml``);
    anything with a ``.toml`` suffix or a directory part is a file path.
    """
    path = _resolve(name_or_path)
    source = path.name
    try:
        with path.open("rb") as stream:
            table = tomllib.load(stream)
    except OSError as error:
        raise VehicleConfigError(f"{source}: cannot read {path}: {error.strerror}") from error
    except tomllib.TOMLDecodeError as error:
        raise VehicleConfigError(f"{source}: not valid TOML: {error}") from error
    extra = table.pop("autopilot_params", {})
    if not isinstance(extra, dict) or not all(isinstance(v, dict) for v in extra.values()):
        raise VehicleConfigError(f"{source}: autopilot_params must hold tables "
                                 f"({', '.join(AUTOPILOT_FLAVOURS)}) of NAME = number")
    unknown = sorted(set(table) - set(_RANGES) - set(_CHOICES))
    if unknown:
        raise VehicleConfigError(
            f"{source}: unknown key {unknown[0]!r} (allowed: {', '.join([*_RANGES, *_CHOICES])})"
        )
    missing = [key for key in _RANGES if key not in table]
    if missing:
        raise VehicleConfigError(f"{source}: missing key {missing[0]!r}")
    values: dict[str, Any] = {key: _parse_value(source, key, table[key]) for key in _RANGES}
    values.update({key: table[key] for key in _CHOICES if key in table})  # checked there
    values["autopilot_params"] = tuple(
        (flavour, name, value) for flavour, names in extra.items() for name, value in names.items())
    return VehicleParams(**values, source=source)
