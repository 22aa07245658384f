"""Mission profiles and the config validation they use: the shipped files, every error."""

from __future__ import annotations

import math
from pathlib import Path

import pytest

from offboard.config import profile as profile_module
from offboard.config.profile import Rates, Score, load_profile
from offboard.config.schema import VEC3, ConfigError, Field, read_table
from offboard.config.world import GustEvent, SensorConfig
from offboard.trajectory import Circle, Hover, Step

PROFILES = Path(__file__).resolve().parent.parent / "mission_profiles"
CIRCLE_TEXT = (PROFILES / "aggressive_circle.toml").read_text()
STEP_TEXT = (PROFILES / "step.toml").read_text()


def norm(v) -> float:
    return math.sqrt(sum(x * x for x in v))


# --- the shipped profiles ---------------------------------------------------------------


def test_aggressive_circle_is_the_papers_test():
    # GIVEN the shipped aggressive circle
    # WHEN loaded and its reference sampled at the 250 Hz outer rate
    # THEN it is a 10.2 m circle at 20 m altitude whose peaks reach the paper's
    #      14.2 m/s and 19.8 m/s^2 (design: 14.3 m/s, 14.3^2 / 10.2 = 20.05 m/s^2),
    #      24 s long (settle 1 + ramp 5 + cruise 12 + ramp 5 + settle 1), in wind with
    #      one gust event and outlier-producing sensors.
    profile = load_profile(PROFILES / "aggressive_circle.toml")
    assert profile.name == "aggressive_circle"
    assert isinstance(profile.trajectory, Circle)
    assert profile.trajectory.center_m == (0.0, 0.0, -20.0)
    assert profile.duration_s == pytest.approx(24.0)
    samples = [profile.trajectory.sample(i / 250.0) for i in range(24 * 250 + 1)]
    assert max(norm(s.velocity_m_s) for s in samples) >= 14.0
    assert max(norm(s.acceleration_m_s2) for s in samples) >= 19.0
    assert profile.trajectory.max_speed_m_s >= 14.0
    assert profile.trajectory.max_accel_m_s2 >= 19.0
    assert profile.vehicle == "x390"
    assert profile.rates == Rates(plant_hz=1000, inner_hz=1000, outer_hz=250)
    assert profile.wind.mean_m_s == (3.0, 2.0, 0.0)
    assert profile.wind.events == (GustEvent(11.25, 1.5, (2.0, -2.0, 1.0)),)
    assert profile.sensors.outlier_probability == 0.005
    assert profile.sensors.delay_s == 0.005
    assert profile.controller == {}
    assert profile.score == Score(response_tolerance_m=0.1, response_hold_s=1.0,
                                  initial_offset_m=(0.5, 0.5, 0.0))


def test_hover_profile():
    # GIVEN hover.toml: THEN 10 s at (0, 0, -10) in light wind with no outliers.
    profile = load_profile(PROFILES / "hover.toml")
    assert isinstance(profile.trajectory, Hover)
    assert profile.trajectory.start_position_m == (0.0, 0.0, -10.0)
    assert profile.duration_s == 10.0
    assert profile.sensors.outlier_probability == 0.0
    assert 0.0 < norm(profile.wind.mean_m_s) < 2.0


def test_step_profile():
    # GIVEN step.toml: THEN (1, 1, 0) m at 2 s from (0, 0, -10), 8 s, still air, default
    #      sensors, tolerance 0.1 m.
    profile = load_profile(PROFILES / "step.toml")
    assert isinstance(profile.trajectory, Step)
    assert profile.trajectory.sample(1.9).position_m == (0.0, 0.0, -10.0)
    assert profile.trajectory.sample(2.0).position_m == (1.0, 1.0, -10.0)
    assert profile.duration_s == 8.0
    assert profile.wind.gust_std_m_s == 0.0 and profile.wind.events == ()
    assert profile.sensors == SensorConfig()
    assert profile.score.response_tolerance_m == 0.1


def test_minimal_profile_gets_defaults_and_passes_controller_through(tmp_path):
    # GIVEN only a [trajectory] and a free-form [controller] table
    # THEN the name is the file stem, every other table has its defaults, and the
    #      controller table arrives untouched (read-only).
    path = tmp_path / "mini.toml"
    path.write_text(
        '[trajectory]\ntype = "hover"\nposition_m = [0, 0, -5]\nduration_s = 3\n'
        "[controller]\nk_eta = [1.0, 2.0, 3.0]\n[controller.aneso]\nk3 = 4\n"
    )
    profile = load_profile(path)
    assert profile.name == "mini" and profile.description == ""
    assert profile.rates == Rates()
    assert profile.wind.mean_m_s == (0.0, 0.0, 0.0) and profile.wind.events == ()
    assert profile.sensors == SensorConfig()
    assert profile.controller == {"k_eta": [1.0, 2.0, 3.0], "aneso": {"k3": 4}}
    with pytest.raises(TypeError):
        profile.controller["k_eta"] = 0  # type: ignore[index]


# --- the schema, rendered from the Field tables -----------------------------------------


def _loader_tables():
    """Every Field table the profile loader reads (directly or through its helpers)."""
    from offboard.config.airframe import AIRFRAME_FIELDS
    from offboard.config.faults import FAULT_FIELDS, FAULT_KIND_FIELDS
    from offboard.config.geofence import GEOFENCE_FIELDS

    return [
        profile_module.SECTIONS, profile_module.PROFILE_FIELDS,
        (profile_module.TRAJECTORY_TYPE,), *profile_module.TRAJECTORY_FIELDS.values(),
        profile_module.LIMIT_FIELDS, GEOFENCE_FIELDS, FAULT_FIELDS,
        *(f for f in FAULT_KIND_FIELDS.values() if f), profile_module.VEHICLE_FIELDS,
        AIRFRAME_FIELDS, profile_module.RATE_FIELDS, profile_module.WIND_FIELDS,
        profile_module.GUST_FIELDS, profile_module.SENSOR_FIELDS, profile_module.SCORE_FIELDS,
    ]


def _rows(markdown: str, title: str) -> dict[str, str]:
    """``key -> row`` of the table under ``## title``."""
    section = markdown.split(f"\n## {title}\n", 1)[1].split("\n## ", 1)[0]
    return {line.split("`")[1]: line for line in section.splitlines() if line.startswith("| `")}


def test_every_loader_table_is_in_the_schema_and_every_table_has_a_section():
    # GIVEN the Field tables the loader validates with; THEN the schema renders each of
    # them (the same objects: one source), and every top-level table has a section.
    rendered = {id(field) for table in profile_module.SCHEMA for field in table.fields}
    for fields in _loader_tables():
        for field in fields:
            assert id(field) in rendered, field.key
    titles = " ".join(table.title for table in profile_module.SCHEMA)
    for section in profile_module.SECTIONS:
        assert f"[{section.key}]" in titles, section.key


def test_every_field_has_a_description_and_its_unit_range_and_default_rendered():
    markdown = profile_module.schema_markdown()
    for table in profile_module.SCHEMA:
        rows = _rows(markdown, table.title)
        assert list(rows) == [f.key for f in table.fields], table.title
        for field in table.fields:
            row = rows[field.key]
            assert field.doc, f"{table.title} {field.key} has no description"
            cells = [c.strip() for c in row.strip("|").split(" | ")]
            assert cells[5] == field.doc.replace("|", "\\|")
            bounds = field.item if field.item is not None else field
            assert cells[2] == (bounds.unit or "-"), field.key
            for bound in (bounds.min, bounds.max):
                if bound is not None:
                    assert f"{bound:g}" in cells[3], field.key
            for choice in field.choices or ():
                assert f'"{choice}"' in cells[3], field.key
            if not (field.min is None and field.max is None and field.choices is None
                    and field.item is None):
                assert cells[3] not in ("any", "-"), field.key
            assert cells[4] == _default_cell(field.default), field.key


def _default_cell(default) -> str:
    """What the default column must say, written out here rather than by the renderer."""
    from offboard.config.schema import REQUIRED

    if default is REQUIRED:
        return "required"
    if default is None:
        return "unset"
    if isinstance(default, str):
        return f'"{default}"'
    if isinstance(default, bool):  # as TOML writes it
        return "true" if default else "false"
    if isinstance(default, tuple | list):
        return "[" + ", ".join(f"{v:g}" for v in default) + "]"
    if isinstance(default, dict):
        return "{}"
    return f"{default:g}"


def test_schema_row_of_each_kind():
    from offboard.config.schema_doc import field_row

    # a bounded number, a choice (the bar escaped for Markdown), a vector with a default,
    # a list whose items are vectors, an optional number
    assert field_row(Field("radius_m", float, min=0.5, max=500.0, unit="m", doc="radius")) \
        == "| `radius_m` | number | m | 0.5 .. 500 | required | radius |"
    assert field_row(Field("direction", str, "ccw", choices=("ccw", "cw"), doc="seen from "
                           "above")) == \
        '| `direction` | string | - | "ccw" \\| "cw" | "ccw" | seen from above |'
    assert field_row(Field("mean_m_s", VEC3, (3.0, 2.0, 0.0), -30.0, 30.0, "m/s", doc="wind")) \
        == "| `mean_m_s` | 3-vector | m/s | each -30 .. 30 | [3, 2, 0] | wind |"
    item = Field("p", VEC3, min=-1.0, max=1.0, unit="m")
    assert field_row(Field("points_m", list, doc="points", item=item)) \
        == "| `points_m` | list of 3-vectors | m | each -1 .. 1 | required | points |"
    assert field_row(Field("a_m_s2", float, None, 0.1, None, "m/s^2", doc="|a| peak")) \
        == "| `a_m_s2` | number | m/s^2 | >= 0.1 | unset | \\|a\\| peak |"


def test_checked_in_schema_is_the_rendered_one():
    # mission_profiles/SCHEMA.md is generated; a Field change without regenerating it fails
    checked_in = (PROFILES / "SCHEMA.md").read_text()
    assert checked_in == profile_module.schema_markdown(), (
        "mission_profiles/SCHEMA.md is stale: offboard profile --schema > "
        "mission_profiles/SCHEMA.md")


def test_offboard_profile_schema_prints_it(capsys):
    from offboard.cli import main

    assert main(["profile", "--schema"]) == 0
    assert capsys.readouterr().out == profile_module.schema_markdown()


# --- invalid profiles -------------------------------------------------------------------

# (edit of aggressive_circle.toml: old text -> new text, dotted key, expected message part)
CIRCLE_EDITS = [
    pytest.param(
        "radius_m = 10.2",
        "raduis_m = 10.2",
        "trajectory.raduis_m",
        "unknown key 'trajectory.raduis_m' (did you mean 'radius_m'? allowed: "
        "type, center_m, radius_m,",
        id="unknown-key",
    ),
    pytest.param(
        'type = "circle"',
        "",
        "trajectory.type",
        "missing required key 'trajectory.type'",
        id="missing-type",
    ),
    pytest.param(
        "cruise_s = 12.0",
        "",
        "trajectory.cruise_s",
        "missing required key 'trajectory.cruise_s'",
        id="missing-key",
    ),
    pytest.param(
        "delay_s = 0.005",
        'delay_s = "abc"',
        "sensors.delay_s",
        "sensors.delay_s must be a number, got 'abc'",
        id="wrong-type",
    ),
    pytest.param(
        "gust_std_m_s = 1.5",
        "gust_std_m_s = true",
        "wind.gust_std_m_s",
        "wind.gust_std_m_s must be a number, got True",
        id="bool-is-not-a-number",
    ),
    pytest.param(
        "plant_hz = 1000",
        "plant_hz = 1000.0",
        "rates.plant_hz",
        "rates.plant_hz must be an integer, got 1000.0",
        id="float-for-int",
    ),
    pytest.param(
        "center_m = [0.0, 0.0, -20.0]",
        "center_m = [0.0, -20.0]",
        "trajectory.center_m",
        "trajectory.center_m must be a list of 3 numbers, got [0.0, -20.0]",
        id="short-vector",
    ),
    pytest.param(
        "radius_m = 10.2",
        "radius_m = -3",
        "trajectory.radius_m",
        "trajectory.radius_m = -3 is out of range (0.5 .. 500 m)",
        id="out-of-range",
    ),
    pytest.param(
        "radius_m = 10.2",
        "radius_m = inf",
        "trajectory.radius_m",
        "trajectory.radius_m must be a finite number, got inf",
        id="infinite",
    ),
    pytest.param(
        "mean_m_s = [3.0, 2.0, 0.0]",
        "mean_m_s = [3.0, nan, 0.0]",
        "wind.mean_m_s",
        "wind.mean_m_s must be finite",
        id="nan-in-vector",
    ),
    pytest.param(
        "peak_m_s = [2.0, -2.0, 1.0]",
        "peak_m_s = [2.0, -2.0, 100.0]",
        "wind.gust[0].peak_m_s",
        "wind.gust[0].peak_m_s = [2.0, -2.0, 100.0] has a component out of range (-30 .. 30 m/s)",
        id="vector-component-out-of-range",
    ),
    pytest.param(
        "start_s = 11.25",
        "",
        "wind.gust[0].start_s",
        "missing required key 'wind.gust[0].start_s'",
        id="gust-missing-key",
    ),
    pytest.param(
        'direction = "ccw"',
        'direction = "up"',
        "trajectory.direction",
        "trajectory.direction = 'up' is not one of 'ccw', 'cw'",
        id="bad-choice",
    ),
    pytest.param(
        'type = "circle"',
        'type = "spiral"',
        "trajectory.type",
        "trajectory.type = 'spiral' is not one of 'hover', 'circle', 'step'",
        id="bad-type",
    ),
    pytest.param(
        "inner_hz = 1000",
        "inner_hz = 300",
        "rates.inner_hz",
        "rates.inner_hz = 300 must divide rates.plant_hz = 1000 (allowed: 1000, "
        "500, 250, 200, 125, 100, 50, 40, 25, 20, 10 Hz)",
        id="inner-not-divisor",
    ),
    pytest.param(
        "outer_hz = 250",
        "outer_hz = 300",
        "rates.outer_hz",
        "rates.outer_hz = 300 must divide rates.plant_hz = 1000",
        id="outer-not-divisor",
    ),
    pytest.param(
        "inner_hz = 1000",
        "inner_hz = 200",
        "rates.outer_hz",
        "rates.outer_hz = 250 must be <= rates.inner_hz = 200",
        id="outer-above-inner",
    ),
    pytest.param(
        "[sensors]",
        "[sensors]\nbogus = 1",
        "sensors.bogus",
        "unknown key 'sensors.bogus'",
        id="unknown-sensor-key",
    ),
    pytest.param(
        "[score]",
        "[extra]\n[score]",
        "extra",
        "unknown key 'extra' (allowed: profile, trajectory,",
        id="unknown-table",
    ),
    pytest.param(
        "[vehicle]",
        "[vehicle]\nbogus = 1",
        "vehicle.bogus",
        "unknown key 'vehicle.bogus' (allowed: preset, max_thrust_scale)",
        id="unknown-vehicle-key",
    ),
]


@pytest.mark.parametrize("old, new, key, message", CIRCLE_EDITS)
def test_invalid_profile_names_file_and_key(tmp_path, old, new, key, message):
    # GIVEN the shipped aggressive circle with one line changed
    # WHEN loaded
    # THEN ConfigError "<file>: <message>" with the dotted key.
    assert old in CIRCLE_TEXT
    path = tmp_path / "aggressive_circle.toml"
    path.write_text(CIRCLE_TEXT.replace(old, new, 1))
    with pytest.raises(ConfigError) as caught:
        load_profile(path)
    assert str(caught.value).startswith(f"{path}: ")
    assert message in str(caught.value)
    assert key in str(caught.value)
    assert caught.value.key == key


def test_step_after_the_end_names_the_key(tmp_path):
    # GIVEN step.toml with the step at 9 s of an 8 s trajectory (each value in range)
    # THEN the cross-key check names trajectory.step_time_s.
    path = tmp_path / "step.toml"
    path.write_text(STEP_TEXT.replace("step_time_s = 2.0", "step_time_s = 9.0"))
    with pytest.raises(ConfigError, match="trajectory.step_time_s = 9 s must be <= duration_s"):
        load_profile(path)


def test_non_table_section_is_rejected(tmp_path):
    # GIVEN `controller = 3` at the top level instead of a [controller] table
    path = tmp_path / "bad.toml"
    path.write_text("controller = 3\n" + CIRCLE_TEXT)
    with pytest.raises(ConfigError, match=r"bad.toml: controller must be a table, got 3"):
        load_profile(path)


def test_non_table_gust_is_rejected(tmp_path):
    path = tmp_path / "bad.toml"
    path.write_text(STEP_TEXT.replace("gust_std_m_s = 0.0", "gust_std_m_s = 0.0\ngust = [1]"))
    with pytest.raises(ConfigError, match=r"bad.toml: wind.gust\[0\] must be a table, got 1"):
        load_profile(path)


def test_toml_syntax_error_names_file_and_line(tmp_path):
    # GIVEN a double '=' on line 13 of the circle (the radius_m line)
    # THEN the message names the file, says it is a syntax error and gives the line.
    lines = CIRCLE_TEXT.splitlines()
    index = next(i for i, line in enumerate(lines) if line.startswith("radius_m"))
    lines[index] = "radius_m = = 10.2"
    path = tmp_path / "aggressive_circle.toml"
    path.write_text("\n".join(lines))
    with pytest.raises(ConfigError) as caught:
        load_profile(path)
    assert str(caught.value).startswith(f"{path}: TOML syntax error")
    assert f"line {index + 1}" in str(caught.value)


def test_missing_file_is_named(tmp_path):
    path = tmp_path / "nowhere.toml"
    with pytest.raises(ConfigError, match=r"nowhere.toml: file not found"):
        load_profile(path)


# --- the validation utility on its own ---------------------------------------------------


FIELDS = (
    Field("gain", float, min=0.0, max=10.0, unit="1/s"),
    Field("count", int, 3, min=1),
    Field("enabled", bool, True),
    Field("axis", VEC3, (0.0, 0.0, 1.0)),
    Field("mode", str, "a", choices=("a", "b")),
)


def test_read_table_fills_defaults_and_converts():
    # GIVEN only the required key, given as an int
    # THEN it comes back as a float and the defaults are filled in.
    values = read_table({"gain": 2}, FIELDS, "ctl", "gains.toml")
    assert values == {
        "gain": 2.0,
        "count": 3,
        "enabled": True,
        "axis": (0.0, 0.0, 1.0),
        "mode": "a",
    }
    assert isinstance(values["gain"], float)


@pytest.mark.parametrize(
    "table, message",
    [
        ({"gain": 11}, "gains.toml: ctl.gain = 11 is out of range (0 .. 10 1/s)"),
        ({"gain": 1, "count": 0}, "gains.toml: ctl.count = 0 is out of range (>= 1)"),
        ({"gain": 1, "enabled": 1}, "gains.toml: ctl.enabled must be true or false, got 1"),
        ({"gain": 1, "count": True}, "gains.toml: ctl.count must be an integer, got True"),
        ({"gain": 1, "mode": "c"}, "gains.toml: ctl.mode = 'c' is not one of 'a', 'b'"),
        (
            {"gain": 1, "axis": [1, 2, "z"]},
            "gains.toml: ctl.axis must be a list of 3 numbers, got [1, 2, 'z']",
        ),
        ({}, "gains.toml: missing required key 'ctl.gain'"),
    ],
)
def test_read_table_errors(table, message):
    with pytest.raises(ConfigError) as caught:
        read_table(table, FIELDS, "ctl", "gains.toml")
    assert str(caught.value) == message


def test_top_level_keys_are_not_dotted():
    with pytest.raises(ConfigError, match=r"^f.toml: missing required key 'gain'$"):
        read_table({}, FIELDS, "", "f.toml")


def test_defaults_are_copied_not_shared():
    # GIVEN a mutable default; WHEN one result is mutated; THEN the next is unaffected.
    fields = (Field("table", dict, {}),)
    first = read_table({}, fields, "", "f.toml")
    first["table"]["x"] = 1
    assert read_table({}, fields, "", "f.toml") == {"table": {}}


def test_a_profile_is_found_by_its_shipped_name_and_an_unknown_name_lists_them(tmp_path,
                                                                              monkeypatch):
    # GIVEN a working directory that is not the checkout
    monkeypatch.chdir(tmp_path)
    # WHEN profiles are named as users name them
    # THEN the shipped ones load (a name, a name in a folder, the checkout-relative path)
    assert profile_module.load_profile("hover").name == "hover"
    assert profile_module.load_profile("px4_sitl/circle_05g").name == "px4_sitl_circle_05g"
    assert profile_module.load_profile("mission_profiles/step.toml").name == "step"
    # ... a file in the working directory wins over a shipped one of that name
    (tmp_path / "hover.toml").write_text(
        '[profile]\nname = "mine"\n[trajectory]\ntype = "hover"\n'
        'position_m = [0.0, 0.0, -2.0]\nduration_s = 1.0\n')
    assert profile_module.load_profile("hover.toml").name == "mine"
    # ... and an unknown name is refused, naming it and listing the shipped ones
    with pytest.raises(ConfigError) as info:
        profile_module.load_profile("hoover")
    assert "hoover" in str(info.value) and "hover, " in str(info.value)
    assert "campaigns" not in str(info.value)


def test_fly_with_nobody_answering_or_a_bad_connection_ends_in_one_line(tmp_path, capsys):
    # GIVEN no autopilot on the port (the flight controller not powered, or on another
    #       port: the commonest first-day mistake), or a connection no tool would take
    from offboard.cli import main
    from offboard.companion.app import free_udp_port

    # WHEN `offboard check` runs
    code = main(["check", "--connect", f"udpin:127.0.0.1:{free_udp_port()}", "--profile",
                 "hover", "--startup-timeout-s", "0.5", "--log-dir", str(tmp_path)])
    # THEN it says so in one line and exits 1 (no traceback)
    err = capsys.readouterr().err
    assert code == 1
    assert err.strip().splitlines()[-1] == \
        "offboard: flight ended in failed: connect: no autopilot HEARTBEAT within 0.5 s"
    # ... and a connection that is wrong is refused before anything opens, naming it (2)
    with pytest.raises(SystemExit) as info:
        main(["check", "--connect", "udpout://:14550", "--profile", "hover"])
    assert info.value.code == 2
    assert "argument --connect: 'udpout://:14550': udpout needs the HOST to send to" \
        in capsys.readouterr().err


def test_offboard_version_names_the_package(capsys):
    from offboard.cli import main

    with pytest.raises(SystemExit) as info:
        main(["--version"])
    assert info.value.code == 0
    assert capsys.readouterr().out.startswith("offboard (aneso-offboard) 0.")
