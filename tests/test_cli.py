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
