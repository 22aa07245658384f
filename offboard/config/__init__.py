"""Configuration: TOML loading and validation (``schema``), mission profiles
(``profile``), the simulated world they describe as plain data (``world``, ``faults``),
the geofence (``geofence``), controller gains (``controller``, ``defaults/``) and the
companion's own airframe description (``airframe``). Imports no ``sitl_plant``."""
