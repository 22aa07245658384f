"""Autopilot emulation around the bundled plant, in simulated time (pure: no sockets, no
clock). ``base`` holds what both autopilots share; ``px4`` and ``ardupilot`` each
autopilot's own rules, citing the source they follow. :func:`make_autopilot` builds one."""

from __future__ import annotations

from offboard.config.world import SensorConfig, WindConfig
from offboard.control.cascade import ControllerConfig
from offboard.mavlink.dialect import Flavor, Mode
from sitl_plant.autopilot.ardupilot import FAST_STARTUP, ArduPilotAutopilot, Startup
from sitl_plant.autopilot.base import (
    CMD_DO_SET_MODE,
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
from sitl_plant.autopilot.px4 import Px4Autopilot
from sitl_plant.physics import VehicleParams

AUTOPILOTS: dict[Flavor, type[Autopilot]] = {
    Flavor.PX4: Px4Autopilot,
    Flavor.ARDUPILOT: ArduPilotAutopilot,
}


def make_autopilot(flavor: Flavor | str, vehicle: VehicleParams, cfg: ControllerConfig,
                   seed: int = 0, sensors: SensorConfig | None = None,
                   wind: WindConfig | None = None, startup: Startup | None = None
                   ) -> Autopilot:
    """The emulated autopilot of ``flavor`` ("px4" or "ardupilot") flying ``vehicle``;
    ``startup``: ArduPilot's boot/EKF schedule (default ``FAST_STARTUP``)."""
    flavor = Flavor(flavor)
    if flavor is Flavor.ARDUPILOT:
        return ArduPilotAutopilot(vehicle, cfg, seed, sensors, wind,
                                  startup=startup or FAST_STARTUP)
    return Px4Autopilot(vehicle, cfg, seed, sensors, wind)


__all__ = [
    "AUTOPILOTS", "CMD_DO_SET_MODE", "ESTIMATOR_INIT_S", "HOME_ALT_AMSL_M", "PLANT_DT_S",
    "RESULT_ACCEPTED", "RESULT_DENIED", "RESULT_FAILED", "RESULT_TEMPORARILY_REJECTED",
    "RESULT_UNSUPPORTED", "ArduPilotAutopilot", "Autopilot", "CommandResult", "Flavor",
    "Mode", "ParamSpec", "Px4Autopilot", "make_autopilot",
]
