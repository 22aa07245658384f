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

    def __init__(self, script) -> None:
        self.script = script
        self.sent: list = []
        self.session = VehicleSession(self._receive)
        self._mav = mavlink.MAVLink(None, 1, 1)  # the autopilot: system 1, component 1
        self._parser = mavlink.MAVLink(None)

    def _receive(self, msg) -> int:
        self.sent.append(msg)
        n = sum(m.get_type() == msg.get_type() for m in self.sent)
        loop = asyncio.get_running_loop()
        for delay_s, reply in self.script(msg, n):
            frame = reply.pack(self._mav)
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
