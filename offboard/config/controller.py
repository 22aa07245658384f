"""Load and validate controller gains (``offboard/config/defaults/controller.toml``) into
``offboard.control.cascade.ControllerConfig``.

Overrides (a mission profile's ``[controller]`` table, or a user's file) use the same
dotted names, e.g. ``[controller.tracking] k_eta_per_s2 = [...]``; every key is
checked against its declared range, and a bad value raises ``ConfigError`` naming the
file and the dotted key. Angles are degrees in the file (``_deg`` keys) and radians in
the dataclasses.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from offboard.config.schema import VEC3, ConfigError, Field, load_toml, read_table
from offboard.control.aneso import ObserverGains
from offboard.control.attitude import AttitudeGains
from offboard.control.cascade import ControllerConfig
from offboard.control.pid import PidGains
from offboard.control.rate_loop import PidRateGains
from offboard.control.translational import TrackingGains

DEFAULT_PATH = Path(__file__).parent / "defaults" / "controller.toml"

_TRACKING = (
    Field("k_eta_per_s2", VEC3, min=0.0, max=400.0, unit="m/s^2 per m"),
    Field("k_v_per_s", VEC3, min=0.0, max=100.0, unit="m/s^2 per m/s"),
    Field("k_a", VEC3, min=0.0, max=5.0),
    Field("accel_lpf_hz", float, min=0.1, max=500.0, unit="Hz"),
    Field("max_tilt_deg", float, min=5.0, max=85.0, unit="deg"),
    Field("min_thrust_fraction", float, min=0.0, max=1.0),
)
_ATTITUDE = (
    Field("k_w_per_s", VEC3, min=0.1, max=500.0, unit="1/s"),
    Field("k_qt_rad_s2", float, min=0.0, max=1e5, unit="rad/s^2"),
    Field("k_qy_rad_s2", float, min=0.0, max=1e5, unit="rad/s^2"),
    Field("max_rate_deg_s", VEC3, min=1.0, max=3000.0, unit="deg/s"),
)
_OBSERVER = (
    Field("bandwidth_rad_s", float, min=0.1, max=2000.0, unit="rad/s"),
    Field("lambda_s_per_s", float, min=0.0, max=1e4, unit="1/s"),
    Field("theta_s_per_s", float, min=0.0, max=1e5, unit="1/s"),
    Field("lambda_d_per_s", float, min=0.0, max=1e4, unit="1/s"),
    Field("theta_d_per_s", float, min=0.0, max=1e5, unit="1/s"),
    Field("s0", float, min=0.0, max=1e3),
    Field("d0", float, min=0.0, max=1e3),
)
_PID = (
    Field("pos_p_per_s", VEC3, min=0.0, max=50.0, unit="1/s"),
    Field("vel_p_per_s", VEC3, min=0.01, max=100.0, unit="1/s"),
    Field("vel_i_per_s2", VEC3, min=0.0, max=200.0, unit="1/s^2"),
    Field("vel_d", VEC3, min=0.0, max=10.0),
    Field("max_speed_xy_m_s", float, min=0.1, max=100.0, unit="m/s"),
    Field("accel_lpf_hz", float, min=0.1, max=500.0, unit="Hz"),
    Field("max_tilt_deg", float, min=5.0, max=85.0, unit="deg"),
    Field("min_thrust_fraction", float, min=0.0, max=1.0),
    Field("att_p_per_s", VEC3, min=0.01, max=100.0, unit="1/s"),
    Field("max_rate_deg_s", VEC3, min=1.0, max=3000.0, unit="deg/s"),
    Field("rate", dict),
)
_PID_RATE = (
    Field("p_per_s", VEC3, min=0.0, max=1000.0, unit="1/s"),
    Field("i_per_s2", VEC3, min=0.0, max=1e5, unit="1/s^2"),
    Field("d", VEC3, min=0.0, max=10.0),
    Field("ff_per_s", VEC3, min=0.0, max=1000.0, unit="1/s"),
    Field("integral_limit_rad_s2", VEC3, min=0.0, max=1e4, unit="rad/s^2"),
    Field("dgyro_cutoff_hz", float, min=1.0, max=1000.0, unit="Hz"),
)
_SECTIONS = ("tracking", "attitude", "observer", "pid")


def _rad(v: tuple[float, float, float]) -> tuple[float, float, float]:
    return (math.radians(v[0]), math.radians(v[1]), math.radians(v[2]))


def _merge(base: dict[str, Any], over: Mapping[str, Any]) -> dict[str, Any]:
    out = dict(base)
    for key, value in over.items():
        if isinstance(value, Mapping) and isinstance(out.get(key), Mapping):
            out[key] = _merge(dict(out[key]), value)
        else:
            out[key] = value
    return out


def load_controller_config(
    overrides: Mapping[str, Any] | None = None,
    overrides_file: str = "<overrides>",
    path: str | Path = DEFAULT_PATH,
) -> ControllerConfig:
    """Defaults from ``path`` with ``overrides`` (e.g. a profile's [controller]) merged in.

    The merged result is validated as a whole; an error about a key that the overrides
    set names ``overrides_file`` and ``controller.<key>``, any other error names ``path``.
    """
    doc = load_toml(path)
    if overrides:
        if not isinstance(overrides, Mapping):
            raise ConfigError(overrides_file, "controller must be a table", "controller")
        doc = _merge(doc, overrides)
    try:
        _validate(doc, str(path))
        return _build(doc, str(path))
    except ConfigError as exc:
        if overrides and exc.key is not None and _has_key(overrides, exc.key):
            key = f"controller.{exc.key}"
            raise ConfigError(overrides_file, exc.message.replace(exc.key, key), key) from None
        raise


def load_gains(path: str | Path) -> dict[str, Any]:
    """A controller TOML (the tables of the defaults, e.g. ``offboard tune``'s output),
    checked against the defaults; returns its tables."""
    doc = load_toml(path)
    load_controller_config(doc, str(path))
    return doc


def profile_controller_config(profile: Any, gains: str | Path | None = None,
                              extra: Mapping[str, Any] | None = None) -> ControllerConfig:
    """The gains a flight of ``profile`` uses: the defaults, then the gains file
    (``--gains``), then ``extra``, then the profile's own ``[controller]`` table (so a
    campaign's ``controller.*`` overrides, applied to the profile, win)."""
    overrides: dict[str, Any] = {}
    source = str(profile.path)
    if gains is not None:
        overrides = _merge(overrides, load_gains(gains))
        source = f"{gains} (with {profile.path})"
    if extra:
        overrides = _merge(overrides, extra)
    overrides = _merge(overrides, profile.controller)
    return load_controller_config(overrides, source)


def _has_key(doc: Mapping[str, Any], dotted_key: str) -> bool:
    node: Any = doc
    for part in dotted_key.split("."):
        if not isinstance(node, Mapping) or part not in node:
            return False
        node = node[part]
    return True


def _validate(doc: Mapping[str, Any], file: str) -> None:
    """Check the file's structure: its sections and sub-tables (``_build`` checks leaves)."""
    read_table(doc, tuple(Field(k, dict) for k in _SECTIONS), "", file)
    read_table(doc["observer"], (Field("translational", dict), Field("rotational", dict)),
               "observer", file)


def _build(doc: Mapping[str, Any], file: str) -> ControllerConfig:
    t = read_table(doc["tracking"], _TRACKING, "tracking", file)
    a = read_table(doc["attitude"], _ATTITUDE, "attitude", file)
    p = read_table(doc["pid"], _PID, "pid", file)
    r = read_table(doc["pid"]["rate"], _PID_RATE, "pid.rate", file)

    def observer(which: str) -> ObserverGains:
        o = read_table(doc["observer"][which], _OBSERVER, f"observer.{which}", file)
        return ObserverGains(
            o["bandwidth_rad_s"], True, o["lambda_s_per_s"], o["theta_s_per_s"],
            o["lambda_d_per_s"], o["theta_d_per_s"], o["s0"], o["d0"],
        )

    return ControllerConfig(
        tracking=TrackingGains(
            t["k_eta_per_s2"], t["k_v_per_s"], t["k_a"], t["accel_lpf_hz"],
            math.radians(t["max_tilt_deg"]), t["min_thrust_fraction"],
        ),
        attitude=AttitudeGains(
            a["k_qt_rad_s2"], a["k_qy_rad_s2"], a["k_w_per_s"], _rad(a["max_rate_deg_s"]),
        ),
        observer_translational=observer("translational"),
        observer_rotational=observer("rotational"),
        pid=PidGains(
            p["pos_p_per_s"], p["vel_p_per_s"], p["vel_i_per_s2"], p["vel_d"],
            p["max_speed_xy_m_s"], p["accel_lpf_hz"], math.radians(p["max_tilt_deg"]),
            p["min_thrust_fraction"], p["att_p_per_s"], _rad(p["max_rate_deg_s"]),
        ),
        pid_rate=PidRateGains(
            r["p_per_s"], r["i_per_s2"], r["d"], r["ff_per_s"], r["integral_limit_rad_s2"],
            r["dgyro_cutoff_hz"],
        ),
    )
