"""The mission profiles that ship with the project, addressable by name.

``--profile hover`` (or ``px4_sitl/circle_05g``) names a shipped profile; anything that is
a file is read as it is. The shipped ones are ``mission_profiles/`` of the source tree: in
a checkout (or an editable install) read there, from an installed wheel where the wheel
put them (``<prefix>/share/aneso-offboard/mission_profiles``, pyproject's data-files).
"""

from __future__ import annotations

import sys
from pathlib import Path

from offboard.config.schema import ConfigError

SHARE = Path("share") / "aneso-offboard" / "mission_profiles"


def profile_dirs() -> list[Path]:
    """Where shipped profiles are looked for, first match wins: the checkout's
    ``mission_profiles/`` beside the package, then the installed copy."""
    checkout = Path(__file__).resolve().parents[2] / "mission_profiles"
    dirs = [checkout, Path(sys.prefix) / SHARE]
    return [d for d in dirs if d.is_dir()]


def shipped_profiles() -> list[str]:
    """Every shipped profile's name (``hover``, ``px4_sitl/circle_05g``, ...), sorted."""
    names: set[str] = set()
    for d in profile_dirs():
        for f in d.rglob("*.toml"):
            rel = f.relative_to(d).with_suffix("")
            if rel.parts[0] != "campaigns":  # (campaign specs, not mission profiles)
                names.add(rel.as_posix())
    return sorted(names)


def resolve_profile(spec: str | Path) -> Path:
    """The file ``spec`` names: itself if it exists, else the shipped profile of that
    name (with or without ``.toml``). Raises ConfigError listing the shipped names."""
    path = Path(spec)
    if path.exists():
        return path
    name = path.as_posix().removesuffix(".toml").removeprefix("mission_profiles/")
    for d in profile_dirs():
        candidate = d / f"{name}.toml"
        if candidate.is_file():
            return candidate
    raise ConfigError(str(spec), "file not found, and no shipped profile of that name "
                      f"(shipped: {', '.join(shipped_profiles()) or 'none found'})")
