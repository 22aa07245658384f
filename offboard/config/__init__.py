"""Configuration: TOML loading and validation (``schema``), its Field tables rendered as
Markdown (``schema_doc``), mission profiles (``profile``), the simulated world they
describe as plain data (``world``, ``faults``), the geofence (``geofence``), controller
gains (``controller``, ``defaults/``) and the companion's own airframe description
(``airframe``). Imports no ``sitl_plant``."""
