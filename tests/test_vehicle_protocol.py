"""The companion's side of the MAVLink command and parameter protocols, against a scripted
autopilot: real pymavlink frames packed and parsed, replies scheduled on the event loop."""

from __future__ import annotations

import asyncio

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from offboard.companion.vehicle import CommandError, ParamError, VehicleSession

MAV_CMD_COMPONENT_ARM_DISARM = 400


class ScriptedAutopilot:
    """Records what the companion sends; ``reply(kind, n)`` returns the frames (and delays)
    to answer the n-th message of that kind with."""

    def __init__(self, script, own_ids: tuple[int, int] | None = None) -> None:
        self.script = script
        self.sent: list = []
        self.sent_at: list[float] = []  # loop time of each sent message
        self.session = VehicleSession(self._receive, own_ids=own_ids)
        self._mav = mavlink.MAVLink(None, 1, 1)  # the autopilot: system 1, component 1
        self._parser = mavlink.MAVLink(None)

    def _receive(self, msg) -> int:
        self.sent.append(msg)
        loop = asyncio.get_running_loop()
        self.sent_at.append(loop.time())
        n = sum(m.get_type() == msg.get_type() for m in self.sent)
        for delay_s, reply in self.script(msg, n):
            # a reply is a message (from system 1, component 1) or (message, (sys, comp))
            reply, src = reply if isinstance(reply, tuple) else (reply, (1, 1))
            frame = reply.pack(mavlink.MAVLink(None, *src))
            (parsed,) = self._parser.parse_buffer(frame)
            loop.call_later(delay_s, self.session.handle, parsed)
        return 0

    def count(self, kind: str) -> int:
        return sum(m.get_type() == kind for m in self.sent)


def _ack(result: int):
    return mavlink.MAVLink_command_ack_message(MAV_CMD_COMPONENT_ARM_DISARM, result)


def test_in_progress_is_waited_for_not_re_sent():
    # GIVEN an autopilot that answers IN_PROGRESS at once and ACCEPTED 1.5 s later (longer
    # than the 1 s ACK timeout after which a command without any ACK is re-sent)
    ap = ScriptedAutopilot(lambda msg, n: [(0.0, _ack(mavlink.MAV_RESULT_IN_PROGRESS)),
                                           (1.5, _ack(mavlink.MAV_RESULT_ACCEPTED))])
    # WHEN the companion arms
    result = asyncio.run(ap.session.command(MAV_CMD_COMPONENT_ARM_DISARM, (1.0,)))
    # THEN it sent the command once and returned the final result
    assert result == mavlink.MAV_RESULT_ACCEPTED
    assert ap.count("COMMAND_LONG") == 1


def test_in_progress_then_denied_raises_with_the_final_result():
    ap = ScriptedAutopilot(lambda msg, n: [(0.0, _ack(mavlink.MAV_RESULT_IN_PROGRESS)),
                                           (0.2, _ack(mavlink.MAV_RESULT_DENIED))])
    with pytest.raises(CommandError) as err:
        asyncio.run(ap.session.command(MAV_CMD_COMPONENT_ARM_DISARM, (1.0,)))
    assert err.value.result == mavlink.MAV_RESULT_DENIED
    assert ap.count("COMMAND_LONG") == 1


def test_lost_command_is_re_sent_with_the_confirmation_counting_up():
    # the first COMMAND_LONG is lost (no ACK), the second answered
    ap = ScriptedAutopilot(lambda msg, n: [] if n == 1 else [(0.0, _ack(0))])
    asyncio.run(ap.session.command(MAV_CMD_COMPONENT_ARM_DISARM, (1.0,), timeout_s=0.2))
    assert [m.confirmation for m in ap.sent] == [0, 1]


def _param_value(name: str, value: float):
    return mavlink.MAVLink_param_value_message(name.encode(), value,
                                               mavlink.MAV_PARAM_TYPE_REAL32, 1, 0)


def test_write_param_is_re_sent_when_the_echo_is_lost():
    ap = ScriptedAutopilot(
        lambda msg, n: [] if n == 1 else [(0.0, _param_value("ATC_ANGLE_BOOST", 0.0))])
    got = asyncio.run(ap.session.write_param("ATC_ANGLE_BOOST", 0.0, False, timeout_s=0.2))
    assert got == 0.0
    assert ap.count("PARAM_SET") == 2


def test_write_param_kept_at_another_value_names_both():
    # GIVEN an autopilot that keeps GUID_TIMEOUT at 3 (say, out of its range)
    ap = ScriptedAutopilot(lambda msg, n: [(0.0, _param_value("GUID_TIMEOUT", 3.0))])
    with pytest.raises(ParamError, match=r"GUID_TIMEOUT: set to 0.3, the autopilot kept 3"):
        asyncio.run(ap.session.write_param("GUID_TIMEOUT", 0.3, False))
    assert ap.count("PARAM_SET") == 1


def test_write_param_never_answered_times_out_after_the_retries():
    ap = ScriptedAutopilot(lambda msg, n: [])
    with pytest.raises(TimeoutError, match="GUID_TIMEOUT: no PARAM_VALUE after 3 PARAM_SETs"):
        asyncio.run(ap.session.write_param("GUID_TIMEOUT", 0.3, False, timeout_s=0.1))
    assert ap.count("PARAM_SET") == 3


MAV_CMD_DO_SET_MODE = 176
OWN_IDS = (1, 191)  # the companion: the autopilot's system, MAV_COMP_ID_ONBOARD_COMPUTER


def _ack_to(command: int, result: int, target: tuple[int, int]):
    return mavlink.MAVLink_command_ack_message(command, result, 0, 0, *target)


def test_an_ack_from_another_system_or_to_another_component_is_not_the_answer():
    # GIVEN, in answer to the companion's ARM, a DENIED from system 2 (another vehicle on a
    #       shared link), a DENIED from the autopilot to component 190 (a ground station's
    #       command), then the autopilot's ACCEPTED to us
    ap = ScriptedAutopilot(lambda msg, n: [
        (0.00, (_ack_to(MAV_CMD_COMPONENT_ARM_DISARM, mavlink.MAV_RESULT_DENIED, OWN_IDS),
                (2, 1))),
        (0.05, _ack_to(MAV_CMD_COMPONENT_ARM_DISARM, mavlink.MAV_RESULT_DENIED, (1, 190))),
        (0.10, _ack_to(MAV_CMD_COMPONENT_ARM_DISARM, mavlink.MAV_RESULT_ACCEPTED, OWN_IDS)),
    ], own_ids=OWN_IDS)
    # WHEN the companion arms
    result = asyncio.run(ap.session.command(MAV_CMD_COMPONENT_ARM_DISARM, (1.0,)))
    # THEN only the last is its answer
    assert result == mavlink.MAV_RESULT_ACCEPTED
    assert ap.count("COMMAND_LONG") == 1


def test_two_commands_of_one_id_are_never_in_flight_at_once():
    # GIVEN an autopilot that answers each DO_SET_MODE 0.2 s after it: the first ACCEPTED,
    #       the second DENIED (an ACK carries only the command id: HOLD and LAND are both
    #       DO_SET_MODE)
    results = {1: mavlink.MAV_RESULT_ACCEPTED, 2: mavlink.MAV_RESULT_DENIED}
    ap = ScriptedAutopilot(lambda msg, n: [(0.2, _ack_to(MAV_CMD_DO_SET_MODE, results[n],
                                                         OWN_IDS))], own_ids=OWN_IDS)

    async def both():
        hold = ap.session.command(MAV_CMD_DO_SET_MODE, (1.0, 4.0, 3.0))
        land = ap.session.command(MAV_CMD_DO_SET_MODE, (1.0, 4.0, 6.0))
        return await asyncio.gather(hold, land, return_exceptions=True)

    # WHEN the companion sends both at once
    hold, land = asyncio.run(both())
    # THEN the second went out only after the first's answer, and each got its own: the
    #      HOLD's ACCEPTED did not "confirm" the LAND
    assert hold == mavlink.MAV_RESULT_ACCEPTED
    assert isinstance(land, CommandError) and land.result == mavlink.MAV_RESULT_DENIED
    assert ap.sent_at[1] - ap.sent_at[0] >= 0.2


def test_armed_is_taken_from_the_arm_ack():
    # GIVEN a disarmed autopilot that accepts ARM (its next HEARTBEAT up to 1 s away)
    ap = ScriptedAutopilot(lambda msg, n: [(0.0, _ack(mavlink.MAV_RESULT_ACCEPTED))])
    assert not ap.session.status.armed
    # WHEN the companion arms
    asyncio.run(ap.session.arm(True))
    # THEN it counts the vehicle armed from that moment (a Ctrl-C just after disarms it)
    assert ap.session.status.armed
    asyncio.run(ap.session.arm(False))
    assert not ap.session.status.armed


def _frame(msg, src: tuple[int, int]):
    (parsed,) = mavlink.MAVLink(None).parse_buffer(msg.pack(mavlink.MAVLink(None, *src)))
    return parsed


def test_messages_from_another_system_are_not_the_vehicles():
    # GIVEN a session that identified PX4 as system 1
    session = VehicleSession(lambda m: 0, clock=lambda: 10.0)
    hb = mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_QUADROTOR,
                                           mavlink.MAV_AUTOPILOT_PX4, 0, 0,
                                           mavlink.MAV_STATE_STANDBY, 3)
    session.handle(_frame(hb, (1, 1)))
    assert session.status.system_id == 1 and not session.status.armed
    # WHEN another system's autopilot, armed, and its position come over the same link
    armed = mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_QUADROTOR,
                                              mavlink.MAV_AUTOPILOT_PX4,
                                              mavlink.MAV_MODE_FLAG_SAFETY_ARMED, 0,
                                              mavlink.MAV_STATE_ACTIVE, 3)
    session.handle(_frame(armed, (2, 1)))
    session.handle(_frame(mavlink.MAVLink_local_position_ned_message(
        1000, 5.0, 5.0, -5.0, 0.0, 0.0, 0.0), (2, 1)))
    # THEN neither is taken as the vehicle's
    assert session.status.system_id == 1 and not session.status.armed
    assert "LOCAL_POSITION_NED" not in session.intake.streams


def test_after_a_terminal_phase_the_sequence_never_arms_or_switches_mode():
    # GIVEN a flight that a stale-telemetry failsafe ended (FAILSAFE, not armed: "nothing
    #       to hold") while its sequence was between GUIDED / OFFBOARD retries
    from offboard.companion.flight import FlightEnded, FlightManager, Phase
    from offboard.trajectory import Hover

    ap = ScriptedAutopilot(lambda msg, n: [(0.0, _ack(mavlink.MAV_RESULT_ACCEPTED))])
    manager = FlightManager(ap.session, Hover((0.0, 0.0, -2.0), 1.0, 0.0),
                            lambda *_: None, 1.0, log=lambda _line: None)

    async def sequence_goes_on():
        manager._enter(Phase.CHECKS)
        manager._enter(Phase.PRIME)
        await manager._failsafe("telemetry stale (150 ms)")
        assert manager.phase is Phase.FAILSAFE
        # WHEN the sequence goes on as it would: the next OFFBOARD try, the ARM phase, the
        #      arm command
        await manager._enter_offboard()
        with pytest.raises(FlightEnded):
            manager._enter(Phase.ARM)
        with pytest.raises(FlightEnded):
            await manager._cmd(Phase.ARM, ap.session.arm(True))

    asyncio.run(sequence_goes_on())
    # THEN nothing was sent to the autopilot (no mode change, no ARM), and the flight's end
    #      is the failsafe's
    assert ap.count("COMMAND_LONG") == 0
    assert manager.phase is Phase.FAILSAFE
    assert [p for _, p, _ in manager.transitions] == [Phase.CHECKS, Phase.PRIME, Phase.FAILSAFE]


def test_a_cancel_in_the_pass_that_brings_the_answer_is_not_lost():
    # GIVEN a wait for a message, and the message arriving in the same loop pass as the
    #       cancellation of the waiting task (the operator's Ctrl-C ending the wait)
    session = VehicleSession(lambda msg: 0)
    heartbeat = mavlink.MAVLink_heartbeat_message(2, 12, 0, 0, 3, 3)

    async def scenario():
        task = asyncio.create_task(session.wait_for(
            lambda m: m.get_type() == "HEARTBEAT", 5.0))
        await asyncio.sleep(0)  # the task waits
        session.handle(heartbeat)  # the answer resolves its future ...
        task.cancel()  # ... and the task is cancelled before it runs again
        try:
            await task
        except asyncio.CancelledError:
            return "cancelled"
        return "answered"

    # THEN the task ends cancelled (Python 3.11's asyncio.wait_for returned the message
    # and dropped the cancellation: a Ctrl-C in CHECKS waited 2.2 s for the checks to end)
    assert asyncio.run(scenario()) == "cancelled"
