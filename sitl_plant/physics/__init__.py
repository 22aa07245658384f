"""Pure physics of the bundled plant: vehicle presets, rigid-body dynamics, wind, sensors.

The wind and sensor descriptions are plain data from ``offboard.config.world``
(re-exported here). No I/O and no clock: the caller advances time with
``QuadrotorPlant.step()``. Equation numbers are the paper's
(seed/000_4e64cba4216ce55d.txt, section II).
"""

from offboard.config.world import GustEvent, SensorConfig, WindConfig

from .dynamics import GROUND_DAMPING_TIME_S, QuadrotorPlant
from .sensors import Measurement, Sensors
from .vehicle import GRAVITY_M_S2, PRESET_DIR, VehicleConfigError, VehicleParams, load_vehicle
from .wind import WindField

__all__ = [
    "GRAVITY_M_S2",
    "GROUND_DAMPING_TIME_S",
    "PRESET_DIR",
    "GustEvent",
    "Measurement",
    "QuadrotorPlant",
    "SensorConfig",
    "Sensors",
    "VehicleConfigError",
    "VehicleParams",
    "WindConfig",
    "WindField",
    "load_vehicle",
]
