"""Autopilot emulation around the bundled plant, in simulated time (pure: no sockets, no
clock). ``base`` holds what both autopilots share; ``px4`` and ``ardupilot`` each
autopilot's own rules, citing the source they follow. :func:`make_autopilot` builds one."""

from __future__ import annotations

from offboard.config.world import SensorConfig, WindConfig
from offboard.control.cascade import ControllerConfig
from offboard.mavlink.dialect import Flavor, Mode
from sitl_plant.autopilot.ardupilot import FAST_STARTUP, ArduPilotAutopilot, Startup
from sitl_plant.autopilot.base import (
    ESTIMATOR_INIT_S,
    HOME_ALT_AMSL_M,
    PLANT_DT_S,
    RESULT_ACCEPTED,
    RESULT_DENIED,
    RESULT_FAILED,
    RESULT_TEMPORARILY_REJECTED,
    RESULT_UNSUPPORTED,
    Autopilot,
    CommandResult,
    ParamSpec,
)
from sitl_plant.autopilot.px4 import FAST_PX4_STARTUP, Px4Autopilot, Px4Startup
from sitl_plant.physics import VehicleParams

AUTOPILOTS: dict[Flavor, type[Autopilot]] = {
    Flavor.PX4: Px4Autopilot,
    Flavor.ARDUPILOT: ArduPilotAutopilot,
}


def make_autopilot(flavor: Flavor | str, vehicle: VehicleParams, cfg: ControllerConfig,
                   seed: int = 0, sensors: SensorConfig | None = None,
                   wind: WindConfig | None = None, startup: Startup | Px4Startup | None = None
                   ) -> Autopilot:
    """The emulated autopilot of ``flavor`` ("px4" or "ardupilot") flying ``vehicle``;
    ``startup``: the flavour's boot/EKF schedule (ArduPilot ``Startup``, default
    ``FAST_STARTUP``; PX4 ``Px4Startup``, default ``FAST_PX4_STARTUP``)."""
    flavor = Flavor(flavor)
    if flavor is Flavor.ARDUPILOT:
        if startup is not None and not isinstance(startup, Startup):
            raise TypeError(f"ArduPilot's start-up is a Startup, not {startup!r}")
        return ArduPilotAutopilot(vehicle, cfg, seed, sensors, wind,
                                  startup=startup or FAST_STARTUP)
    if startup is not None and not isinstance(startup, Px4Startup):
        raise TypeError(f"PX4's start-up is a Px4Startup, not {startup!r}")
    return Px4Autopilot(vehicle, cfg, seed, sensors, wind, startup=startup or FAST_PX4_STARTUP)


__all__ = [
    "AUTOPILOTS", "ESTIMATOR_INIT_S", "FAST_PX4_STARTUP", "HOME_ALT_AMSL_M", "PLANT_DT_S",
    "Px4Startup",
    "RESULT_ACCEPTED", "RESULT_DENIED", "RESULT_FAILED", "RESULT_TEMPORARILY_REJECTED",
    "RESULT_UNSUPPORTED", "ArduPilotAutopilot", "Autopilot", "CommandResult", "Flavor",
    "Mode", "ParamSpec", "Px4Autopilot", "make_autopilot",
]
