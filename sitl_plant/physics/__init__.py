"""Pure physics of the bundled plant: vehicle presets, rigid-body dynamics, wind, sensors.

No I/O and no clock: the caller advances time with ``QuadrotorPlant.step()``. Equation
numbers are the paper's (seed/000_4e64cba4216ce55d.txt, section II).
"""

from .dynamics import GROUND_DAMPING_TIME_S, QuadrotorPlant
from .sensors import Measurement, SensorConfig, Sensors
from .vehicle import GRAVITY_M_S2, PRESET_DIR, VehicleConfigError, VehicleParams, load_vehicle
from .wind import GustEvent, WindConfig, WindField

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
