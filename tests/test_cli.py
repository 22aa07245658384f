"""The command line as a new user meets it: help on every option with its default, exit
codes in --help, and a default mission that is not the paper's aggressive circle."""

from __future__ import annotations

import argparse

import pytest

from offboard.cli import build_parser
from offboard.config.profile import load_profile


def _subparsers() -> dict[str, argparse.ArgumentParser]:
    parser = build_parser()
    (sub,) = [a for a in parser._actions if isinstance(a, argparse._SubParsersAction)]
    return dict(sub.choices)


@pytest.mark.parametrize("command", sorted(_subparsers()))
def test_every_option_has_help(command):
    missing = [a.option_strings for a in _subparsers()[command]._actions
               if a.option_strings and not a.help]
    assert missing == [], f"offboard {command}: options without help text: {missing}"


@pytest.mark.parametrize("command", ["fly", "check"])
def test_fly_and_check_default_to_a_hover_and_say_their_exit_codes(command, capsys):
    sp = _subparsers()[command]
    default = sp.get_default("profile")
    # the default resolves to a shipped profile (by name: a wheel install has no checkout)
    profile = load_profile(default)
    assert profile.trajectory_spec["type"] == "hover", profile.path
    with pytest.raises(SystemExit) as stop:
        sp.parse_args(["--help"])
    assert stop.value.code == 0
    out = capsys.readouterr().out
    assert "exit codes: 0 success" in out and "2 bad input" in out


def _unit_exec_start(text: str) -> list[str]:
    import shlex
    joined = text.replace("\\\n", " ")
    (line,) = [x for x in joined.splitlines() if x.startswith("ExecStart=")]
    return shlex.split(line.removeprefix("ExecStart="))


def test_the_example_systemd_unit_is_valid_and_its_command_parses(tmp_path):
    # GIVEN the README's service unit (tools/offboard.service)
    import shutil
    import subprocess
    import sys
    from pathlib import Path

    unit = Path(__file__).resolve().parents[1] / "tools" / "offboard.service"
    text = unit.read_text()
    argv = _unit_exec_start(text)
    # THEN its command line is one that offboard accepts (every option exists, the URL
    #      parses), and it waits for a ground station instead of flying at boot
    assert Path(argv[0]).name == "offboard"
    args = build_parser().parse_args(argv[1:])
    assert args.command == "fly" and args.await_upload and args.connect.startswith("serial://")
    # ... and systemd finds nothing wrong in it (with the binary put where it is here)
    if shutil.which("systemd-analyze") is None:
        pytest.skip("systemd-analyze not installed: unit syntax not checked")
    here = tmp_path / "offboard.service"
    here.write_text(text.replace(argv[0], str(Path(sys.executable).parent / "offboard"))
                    .replace("User=pi", "User=root"))
    done = subprocess.run(["systemd-analyze", "verify", str(here)], capture_output=True,
                          text=True, timeout=60)
    assert done.returncode == 0, done.stderr
