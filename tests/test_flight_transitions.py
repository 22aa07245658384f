"""The sequence's transition table (offboard.companion.flight.TRANSITIONS) and what
``_enter`` does with a step outside it."""

from __future__ import annotations

from offboard.companion.flight import ENDED, TRANSITIONS, FlightEnded, Phase


def test_every_phase_has_a_row_and_only_terminal_phases_have_no_way_out():
    assert set(TRANSITIONS) == set(Phase)
    for phase, nxt in TRANSITIONS.items():
        assert (not nxt) == (phase in ENDED), phase
        # every phase before LAND can fail safe; nothing goes back before ARM once armed
        if phase not in ENDED:
            assert Phase.FAILSAFE in nxt, phase
    # the nominal flight of each autopilot is in the table
    px4 = [Phase.CONNECT, Phase.CHECKS, Phase.PRIME, Phase.ARM, Phase.OFFBOARD,
           Phase.TAKEOFF, Phase.TRACK, Phase.HOVER, Phase.LAND, Phase.DONE]
    ardupilot = [p for p in px4 if p is not Phase.OFFBOARD]
    # ... and the pilot-engaged one (offboard.companion.engage), with the pilot taking
    #     over in the track and switching back
    pilot = [Phase.CONNECT, Phase.CHECKS, Phase.ENGAGE, Phase.TRANSFER, Phase.TRACK,
             Phase.ENGAGE, Phase.TRANSFER, Phase.TRACK, Phase.HOVER, Phase.DONE]
    for seq in (px4, ardupilot, pilot):
        assert all(b in TRANSITIONS[a] for a, b in zip(seq, seq[1:], strict=False))
    # the pilot-engaged flight never arms, primes or takes off
    assert not {Phase.PRIME, Phase.ARM, Phase.OFFBOARD, Phase.TAKEOFF} & (
        TRANSITIONS[Phase.ENGAGE] | TRANSITIONS[Phase.TRANSFER])
    # and nothing arms again or goes back on the ground once flying
    for flying in (Phase.TAKEOFF, Phase.TRANSFER, Phase.TRACK, Phase.HOVER, Phase.LAND):
        assert not {Phase.PRIME, Phase.ARM, Phase.OFFBOARD, Phase.CHECKS} & TRANSITIONS[flying]


class _Status:
    armed = False


class _Session:
    status = _Status()
    on_state = None

    def drop_setpoint_resend(self) -> None:
        pass


def _manager():
    from offboard.companion.flight import FlightManager

    logs: list[str] = []
    m = FlightManager(_Session(), trajectory=None, make_controller=None, mass_kg=1.0,
                      log=logs.append)
    return m, logs


def test_a_step_forward_outside_the_table_ends_the_flight_failed():
    m, logs = _manager()
    m.phase = Phase.TRACK
    try:
        m._enter(Phase.ARM)
    except FlightEnded:
        pass
    else:
        raise AssertionError("TRACK -> ARM went through")
    assert m.phase is Phase.FAILED
    assert "track -> arm is not a transition" in m.transitions[-1][2]
    assert any("unexpected transition track -> arm" in line for line in logs)


def test_an_exit_outside_the_table_is_taken_and_said():
    m, logs = _manager()
    m.phase = Phase.PRIME
    m._enter(Phase.YIELDED, "someone else's mode")  # not in PRIME's row: an exit all the same
    assert m.phase is Phase.YIELDED
    assert any("unexpected transition prime -> yielded" in line for line in logs)
