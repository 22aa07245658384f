"""The package layout's one-way dependencies (README "Architecture"), checked by walking
every module's imports with ``ast`` (no import is executed).

Rules: ``offboard.control`` and ``offboard.trajectory`` import nothing else of the
project but ``offboard.types``; ``offboard.companion``, ``offboard.mission``,
``offboard.mavlink`` and ``offboard.config`` never import ``sitl_plant``; only
``offboard.lab`` may import ``sitl_plant`` (the demo wiring in ``offboard.companion.app``
starts the plant as a separate process and imports none of it). ``sitl_plant`` may import
``offboard``, but its autopilots and physics take nothing of the companion's control but
rotation math (and the type of the ``cfg`` callers pass, which decides nothing): what a
setpoint does is the autopilot's code (issue 9, "independent truth").
"""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PURE = ("offboard.control", "offboard.trajectory")
MAY_USE_PLANT = ("offboard.lab",)
PLANT_TRUTH = ("sitl_plant.autopilot", "sitl_plant.physics")
TRUTH_MAY_USE = ("offboard.control.rotation", "offboard.control.cascade")


def _module_name(path: Path) -> str:
    parts = path.relative_to(ROOT).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _imports(path: Path) -> list[tuple[int, str]]:
    """(line, absolute module name) of every import in ``path``, relative ones resolved."""
    tree = ast.parse(path.read_text(), str(path))
    package = _module_name(path).rsplit(".", 1)[0] if path.name != "__init__.py" \
        else _module_name(path)
    out = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out += [(node.lineno, alias.name) for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.rsplit(".", node.level - 1)[0] if node.level > 1 else package
                name = f"{base}.{node.module}" if node.module else base
            else:
                name = node.module or ""
            out.append((node.lineno, name))
    return out


def _modules(package: str) -> list[Path]:
    return sorted((ROOT / package.replace(".", "/")).rglob("*.py"))


def _within(name: str, prefixes: tuple[str, ...]) -> bool:
    return any(name == p or name.startswith(p + ".") for p in prefixes)


def _violations() -> list[str]:
    bad = []
    for path in _modules("offboard"):
        mod = _module_name(path)
        for line, name in _imports(path):
            where = f"{path.relative_to(ROOT)}:{line} imports {name}"
            if _within(mod, PURE) and _within(name, ("offboard", "sitl_plant")) \
                    and not _within(name, (*PURE, "offboard.types")):
                bad.append(f"{where} (control/trajectory import only each other and types)")
            if _within(name, ("sitl_plant",)) and not _within(mod, MAY_USE_PLANT):
                bad.append(f"{where} (only offboard.lab may drive the plant)")
    for package in PLANT_TRUTH:
        for path in _modules(package):
            for line, name in _imports(path):
                if _within(name, ("offboard.control",)) and not _within(name, TRUTH_MAY_USE):
                    bad.append(f"{path.relative_to(ROOT)}:{line} imports {name} (the "
                               "autopilots follow their own code, not the companion's)")
    return bad


def test_the_walker_sees_imports_of_every_form(tmp_path) -> None:
    # GIVEN a module with plain, from-, relative and function-local imports
    pkg = ROOT / "offboard" / "companion"
    src = pkg / "_layout_probe.py"
    src.write_text("import sitl_plant.physics\nfrom . import flight\n"
                   "def f():\n    from sitl_plant.cli import main\n")
    try:
        # THEN each is found, the relative one resolved against its package
        names = [name for _, name in _imports(src)]
        assert names == ["sitl_plant.physics", "offboard.companion", "sitl_plant.cli"]
        # AND a forbidden one is reported
        assert any("_layout_probe.py:1 imports sitl_plant.physics" in v for v in _violations())
    finally:
        src.unlink()


def test_dependencies_point_one_way() -> None:
    assert _violations() == []

