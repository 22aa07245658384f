"""What the companion knows of its own airframe, independent of the bundled plant.

A user flying their own vehicle describes it here (no plant preset needed): a TOML file
with an ``[airframe]`` table (``offboard fly --airframe FILE``), the same table in the
mission profile, or ``--mass-kg`` alone. The plant's truth (``sitl_plant/vehicles/``) is
a different file on purpose: a wrong companion model then shows up as tracking error,
which the observers have to absorb, as on a real aircraft.

``[airframe]``
    ``mass_kg``                   [kg] take-off mass, 0.05 .. 100 (required)
    ``drag_coefficient_n_s2_m2``  [N s^2/m^2] quadratic drag, |F| = c |v|^2, 0 .. 10,
                                  default 0. With neither drag key given the drag is
                                  unknown: the feasibility check assumes a conservative one
                                  and the take-off transfer measures it
                                  (``offboard.companion.drag``); 0 given means none
    ``linear_drag_n_s_m``         [N s/m] linear drag, F = -k v, 0 .. 20, default 0 (PX4's
                                  SIH models its drag so: SIH_KDV, 1 N s/m by default)
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from offboard.config.schema import ConfigError, Field, load_toml, read_table

AIRFRAME_FIELDS = (
    Field("mass_kg", float, min=0.05, max=100.0, unit="kg", doc="take-off mass"),
    Field("drag_coefficient_n_s2_m2", float, 0.0, 0.0, 10.0, "N s^2/m^2",
          doc="quadratic drag coefficient"),
    Field("linear_drag_n_s_m", float, 0.0, 0.0, 20.0, "N s/m",
          doc="linear drag coefficient (PX4 SIH's SIH_KDV)"),
)


@dataclass(frozen=True)
class Airframe:
    """The companion's airframe model."""

    mass_kg: float
    """Take-off mass [kg]."""
    drag_coefficient_n_s2_m2: float = 0.0
    """Quadratic drag [N s^2/m^2]: drag force ``c |v|^2`` at air speed ``|v|``."""
    linear_drag_n_s_m: float = 0.0
    """Linear drag [N s/m]: drag force ``k |v|``, as PX4's SIH models it."""
    source: str = ""
    """Where it came from (a file, ``--mass-kg``), for messages and the summary."""
    drag_given: bool = False
    """Whether either drag key was given (0 given: no drag; absent: unknown)."""


def airframe_from_table(table: Mapping[str, Any], file: str, where: str = "airframe"
                        ) -> Airframe:
    """An :class:`Airframe` from an ``[airframe]`` table; ConfigError naming the key."""
    given = "drag_coefficient_n_s2_m2" in table or "linear_drag_n_s_m" in table
    return Airframe(**read_table(table, AIRFRAME_FIELDS, where, file), source=file,
                    drag_given=given)


def load_airframe(path: str | Path) -> Airframe:
    """Read the ``[airframe]`` table of the TOML file at ``path``."""
    file = str(path)
    doc = load_toml(Path(path))
    if "airframe" not in doc:
        raise ConfigError(file, "no [airframe] table (needs at least mass_kg)", "airframe")
    return airframe_from_table(doc["airframe"], file)
