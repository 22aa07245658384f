"""The mission protocol state machine (``offboard.mission.protocol``) on a fake clock.

Each expectation is a statement of the MAVLink mission protocol (mavlink-devguide
``en/services/mission.md``), quoted in the test, not a reading of the code: the section
"Upload a Mission to the Vehicle", "Download a Mission", "Clear Missions", "Canceling
Operations", "Timeouts and Retries" ("Timeout (mission items): 250 ms", "Retries (max):
5") and "Errors/Completion". No sockets, no event loop: messages are pymavlink's, framed
and parsed as a link would, and time is whatever the test says it is.
"""

from __future__ import annotations

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from offboard.mission.plan_import import MissionItem
from offboard.mission.protocol import (
    MAV_MISSION_TYPE_ALL,
    MAV_MISSION_TYPE_FENCE,
    MAV_MISSION_TYPE_MISSION,
    MAV_MISSION_TYPE_RALLY,
    MissionProtocol,
    MissionResult,
    ProtocolConfig,
)

GCS = (255, 190)
OTHER_GCS = (254, 190)
VEHICLE = (1, 1)
ALL_TYPES = frozenset({MAV_MISSION_TYPE_MISSION, MAV_MISSION_TYPE_FENCE,
                       MAV_MISSION_TYPE_RALLY})


class Clock:
    def __init__(self) -> None:
        self.t_s = 100.0  # not 0: nothing may assume the clock starts at zero

    def __call__(self) -> float:
        return self.t_s


class Harness:
    """A protocol, its clock and everything it sent, as (message, peer)."""

    def __init__(self, **config) -> None:
        self.clock = Clock()
        self.sent: list = []
        self.log: list[str] = []  # hooks and ACKs in the order they happened
        self.proto = MissionProtocol(self._send, self.clock, ProtocolConfig(**config),
                                     on_reject=lambda peer, code, why: self.log.append(
                                         f"reject {MissionResult.name_of(code)}"))

    def _send(self, msg, peer) -> None:
        self.sent.append((msg, peer))
        if msg.get_type() == "MISSION_ACK":
            self.log.append(f"ack {MissionResult.name_of(msg.type)}")

    def take(self) -> list:
        """Messages sent since the last call."""
        out, self.sent = [m for m, _ in self.sent], []
        return out

    def rx(self, msg, sender=GCS, peer="gcs-link") -> list:
        """Deliver ``msg`` from ``sender``; the messages it caused."""
        assert self.proto.handle(framed(msg, sender), peer)
        return self.take()

    def at(self, t_s: float) -> list:
        """Advance the clock to ``t_s`` (relative to the start) and poll."""
        self.clock.t_s = 100.0 + t_s
        self.proto.poll()
        return self.take()


def framed(msg, sender):
    """``msg`` as a link delivers it: packed by ``sender``, parsed on arrival."""
    packer = mavlink.MAVLink(None, *sender)
    return mavlink.MAVLink(None, *VEHICLE).decode(bytearray(msg.pack(packer)))


def item(seq: int, z: float = 10.0, mission_type: int = MAV_MISSION_TYPE_MISSION,
         target=VEHICLE):
    return mavlink.MAVLink_mission_item_int_message(
        *target, seq, mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, 16, 0, 1, 0, 0, 0, 0,
        473977420 + seq, 85455940, z, mission_type)


def count(n: int, mission_type: int = MAV_MISSION_TYPE_MISSION):
    return mavlink.MAVLink_mission_count_message(*VEHICLE, n, mission_type)


def stored(seq: int, z: float = 10.0, mission_type: int = MAV_MISSION_TYPE_MISSION):
    return MissionItem(seq, mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, 16, 0, 1, 0, 0, 0, 0,
                       473977420 + seq, 85455940, z, mission_type)


def only(messages: list, kind: str):
    assert [m.get_type() for m in messages] == [kind], messages
    return messages[0]


# -- upload ----------------------------------------------------------------------------------

def test_upload_requests_each_item_in_turn_then_acks_accepted():
    # "Drone receives [MISSION_COUNT] and responds with MISSION_REQUEST_INT requesting the
    # first mission item (seq==0) ... iterating seq until all items are uploaded ... After
    # receiving the last mission item the drone responds with MISSION_ACK ... ACCEPTED"
    h = Harness()
    req = only(h.rx(count(3)), "MISSION_REQUEST_INT")
    assert (req.seq, req.mission_type, req.target_system, req.target_component) == (0, 0, *GCS)
    assert only(h.rx(item(0)), "MISSION_REQUEST_INT").seq == 1
    assert only(h.rx(item(1)), "MISSION_REQUEST_INT").seq == 2
    ack = only(h.rx(item(2)), "MISSION_ACK")
    assert ack.type == MissionResult.ACCEPTED and ack.mission_type == MAV_MISSION_TYPE_MISSION
    assert (ack.target_system, ack.target_component) == GCS
    # "The drone should set the new mission to be the current mission"
    assert h.proto.mission() == (stored(0), stored(1), stored(2))
    assert not h.proto.uploading and h.proto.next_deadline_s is None


def test_unanswered_request_is_resent_every_250_ms_then_the_upload_is_cancelled():
    # GIVEN the spec's numbers: "Timeout (mission items): 250 ms", "Retries (max): 5"
    h = Harness(item_timeout_s=0.25, max_retries=5)
    h.proto.set_mission([stored(0, z=99.0)])
    h.rx(count(2))
    assert only(h.rx(item(0)), "MISSION_REQUEST_INT").seq == 1  # at t = 0
    # WHEN the ground station goes quiet. THEN nothing before the timeout ...
    assert h.at(0.249) == []
    # ... "If the timeout expires without a response being received then the request
    # must be resent": 5 times, 250 ms apart
    for k in range(1, 6):
        assert only(h.at(0.25 * k), "MISSION_REQUEST_INT").seq == 1
        assert h.at(0.25 * k + 0.1) == []
    # "If no response is received after a number of retries then the client must cancel
    # the operation and return to an idle state": MISSION_ACK OPERATION_CANCELLED
    ack = only(h.at(1.5), "MISSION_ACK")
    assert ack.type == MissionResult.OPERATION_CANCELLED and (ack.target_system,
                                                               ack.target_component) == GCS
    assert not h.proto.uploading and h.at(10.0) == []
    # "the current state of the mission on the vehicle should be unaltered"
    assert h.proto.mission() == (stored(0, z=99.0),)


def test_an_answer_resets_the_retries_of_the_next_item():
    h = Harness(item_timeout_s=0.25, max_retries=1)
    h.rx(count(2))
    assert only(h.at(0.25), "MISSION_REQUEST_INT").seq == 0  # the one retry of item 0
    h.rx(item(0))  # at 0.25: item 1 requested, due again at 0.5
    assert only(h.at(0.5), "MISSION_REQUEST_INT").seq == 1  # item 1 has its own retry
    assert only(h.at(0.75), "MISSION_ACK").type == MissionResult.OPERATION_CANCELLED


def test_out_of_sequence_item_is_dropped_and_the_expected_one_requested_again():
    # "Mission items must be received in order. If an item is received out-of-sequence
    # the expected item should be re-requested by the vehicle (the out-of-sequence item
    # is dropped)." "Out-of-sequence messages ... are recoverable, and are not treated as
    # errors."
    h = Harness()
    h.rx(count(3))
    h.rx(item(0))
    assert only(h.rx(item(2, z=-1.0)), "MISSION_REQUEST_INT").seq == 1  # ahead: dropped
    assert only(h.rx(item(1)), "MISSION_REQUEST_INT").seq == 2
    # a repeat of item 1 (the answer to a request that crossed it) changes nothing
    assert h.rx(item(1)) == [] and h.proto.upload().expected == 2
    assert only(h.rx(item(2)), "MISSION_ACK").type == MissionResult.ACCEPTED
    assert h.proto.mission() == (stored(0), stored(1), stored(2))  # not the dropped z = -1


def test_items_forever_out_of_sequence_end_the_upload_with_invalid_sequence():
    # An endless stream of wrong items is not a recoverable upload: bounded by the retries
    h = Harness(max_retries=2)
    h.rx(count(3))
    assert only(h.rx(item(2)), "MISSION_REQUEST_INT").seq == 0
    assert only(h.rx(item(2)), "MISSION_REQUEST_INT").seq == 0
    assert only(h.rx(item(2)), "MISSION_ACK").type == MissionResult.INVALID_SEQUENCE
    assert h.log == ["reject MAV_MISSION_INVALID_SEQUENCE", "ack MAV_MISSION_INVALID_SEQUENCE"]
    assert h.proto.mission() == () and not h.proto.uploading


def test_too_many_items_is_no_space_and_changes_nothing():
    # "the drone might respond to the MISSION_COUNT request with a MAV_MISSION_NO_SPACE
    # if there isn't enough space to upload the mission"
    h = Harness(max_items=4)
    h.proto.set_mission([stored(0)])
    ack = only(h.rx(count(5)), "MISSION_ACK")
    assert ack.type == MissionResult.NO_SPACE and ack.mission_type == MAV_MISSION_TYPE_MISSION
    assert h.proto.mission() == (stored(0),) and not h.proto.uploading
    assert only(h.rx(count(4)), "MISSION_REQUEST_INT").seq == 0  # 4 fit


def test_empty_upload_clears():
    # "Uploading an empty mission (MISSION_COUNT is 0) has the same effect as clearing"
    h = Harness()
    h.proto.set_mission([stored(0), stored(1)])
    assert only(h.rx(count(0)), "MISSION_ACK").type == MissionResult.ACCEPTED
    assert h.proto.mission() == ()


def test_rejected_upload_keeps_the_previous_mission_and_says_why_before_the_ack():
    # "An error can be signaled in response to any request using a MISSION_ACK message
    # containing an error code. This must cancel the operation and restore the mission to
    # its previous state."
    h = Harness()
    h.proto.validate = lambda items: (MissionResult.INVALID_PARAM7, "too high")
    h.proto.set_mission([stored(0, z=5.0)])
    h.rx(count(1))
    assert only(h.rx(item(0, z=5000.0)), "MISSION_ACK").type == MissionResult.INVALID_PARAM7
    assert h.log == ["reject MAV_MISSION_INVALID_PARAM7", "ack MAV_MISSION_INVALID_PARAM7"]
    assert h.proto.mission() == (stored(0, z=5.0),)
    assert (h.proto.last_result, h.proto.last_reason) == (MissionResult.INVALID_PARAM7,
                                                          "too high")


def test_ground_station_cancels_an_upload_with_mission_ack():
    # "The above mission operations may be canceled by responding to any request (e.g.
    # MISSION_REQUEST_INT) with a MISSION_ACK message containing the
    # MAV_MISSION_OPERATION_CANCELLED error. Both systems should then return themselves
    # to the idle state"
    h = Harness()
    h.rx(count(2))
    assert h.rx(mavlink.MAVLink_mission_ack_message(
        *VEHICLE, MissionResult.OPERATION_CANCELLED, MAV_MISSION_TYPE_MISSION)) == []
    assert not h.proto.uploading and h.at(5.0) == []  # idle: no more requests
    assert h.rx(item(0)) == []  # by default an item outside an upload is ignored ...
    denying = Harness(idle_item_result=MissionResult.DENIED)  # ... or answered, if asked
    ack = only(denying.rx(item(0)), "MISSION_ACK")
    assert ack.type == MissionResult.DENIED and (ack.target_system, ack.target_component) == GCS


def test_a_second_uploader_is_denied_and_the_first_may_restart():
    h = Harness()
    h.rx(count(3))
    h.rx(item(0))
    ack = only(h.rx(count(2), sender=OTHER_GCS), "MISSION_ACK")
    assert ack.type == MissionResult.DENIED and ack.target_system == OTHER_GCS[0]
    assert h.rx(item(1), sender=OTHER_GCS) == []  # not its upload
    # the first one starting again restarts from item 0
    assert only(h.rx(count(2)), "MISSION_REQUEST_INT").seq == 0
    h.rx(item(0))
    assert only(h.rx(item(1)), "MISSION_ACK").type == MissionResult.ACCEPTED
    assert len(h.proto.mission()) == 2


def test_re_requests_go_where_the_uploader_last_spoke_from():
    # the partner is a (system, component); the link it talks on may change (a router)
    h = Harness()
    h.rx(count(2), peer="udp")
    h.rx(item(0), peer="tcp")
    h.clock.t_s += 0.25
    h.proto.poll()
    assert [(m.get_type(), peer) for m, peer in h.sent] == [("MISSION_REQUEST_INT", "tcp")]


def test_legacy_mission_item_is_accepted_like_mission_item_int():
    # "Protocol implementations must also support MISSION_ITEM and MISSION_REQUEST in the
    # same way": float degrees, stored as degE7 like an INT item
    h = Harness()
    h.rx(count(1))
    legacy = mavlink.MAVLink_mission_item_message(
        *VEHICLE, 0, mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT, 16, 0, 1, 0, 0, 0, 0,
        47.3977, 8.5456, 10.0)
    assert only(h.rx(legacy), "MISSION_ACK").type == MissionResult.ACCEPTED
    got = h.proto.mission()[0]
    assert abs(got.x - 473977000) < 30 and abs(got.y - 85456000) < 30


# -- download --------------------------------------------------------------------------------

def test_download_count_then_each_item_then_the_ground_stations_ack():
    # "the client sends MISSION_REQUEST_LIST, which triggers the autopilot to respond with
    # the current count of items (MISSION_COUNT). This starts a cycle where the GCS
    # requests mission items, and the drone supplies them."
    h = Harness()
    mission = (stored(0), stored(1, z=20.0))
    h.proto.set_mission(mission)
    reply = only(h.rx(mavlink.MAVLink_mission_request_list_message(*VEHICLE, 0)),
                 "MISSION_COUNT")
    assert (reply.count, reply.mission_type, reply.target_system) == (2, 0, GCS[0])
    got = only(h.rx(mavlink.MAVLink_mission_request_int_message(*VEHICLE, 1, 0)),
               "MISSION_ITEM_INT")
    assert (got.seq, got.x, got.z, got.target_system) == (1, 473977421, 20.0, GCS[0])
    # "If MISSION_REQUEST is received the system should instead respond with
    # MISSION_ITEM_INT items"
    got = only(h.rx(mavlink.MAVLink_mission_request_message(*VEHICLE, 0, 0)),
               "MISSION_ITEM_INT")
    assert got.seq == 0
    # a seq the mission does not have is an error for that request
    ack = only(h.rx(mavlink.MAVLink_mission_request_int_message(*VEHICLE, 2, 0)), "MISSION_ACK")
    assert ack.type == MissionResult.INVALID_SEQUENCE
    # "GCS->>Drone: MISSION_ACK": the end, nothing answers it
    assert h.rx(mavlink.MAVLink_mission_ack_message(*VEHICLE, 0, 0)) == []


def test_a_download_reads_the_mission_as_it_was_when_it_began():
    h = Harness()
    h.proto.set_mission([stored(0), stored(1)])
    h.rx(mavlink.MAVLink_mission_request_list_message(*VEHICLE, 0))
    h.rx(count(1), sender=OTHER_GCS)  # another station replaces the mission meanwhile
    h.rx(item(0, z=77.0), sender=OTHER_GCS)
    assert h.proto.mission() == (stored(0, z=77.0),)
    got = only(h.rx(mavlink.MAVLink_mission_request_int_message(*VEHICLE, 1, 0)),
               "MISSION_ITEM_INT")
    assert got.seq == 1  # from the mission the count was taken of
    h.rx(mavlink.MAVLink_mission_ack_message(*VEHICLE, 0, 0))
    got = only(h.rx(mavlink.MAVLink_mission_request_int_message(*VEHICLE, 0, 0)),
               "MISSION_ITEM_INT")
    assert got.z == 77.0  # after its ACK, the current mission


# -- clear and mission types -----------------------------------------------------------------

def test_clear_all_of_type_all_clears_every_type_and_one_type_only_itself():
    # "MAVLink 2 supports three types of missions ... The mission types must be stored and
    # handled separately/independently." MAV_MISSION_TYPE_ALL (common.xml): "Only used in
    # MISSION_CLEAR_ALL to clear all mission types."
    h = Harness(mission_types=ALL_TYPES)
    for t in sorted(ALL_TYPES):
        h.proto.set_mission([stored(0, mission_type=t)], t)
    ack = only(h.rx(mavlink.MAVLink_mission_clear_all_message(*VEHICLE, MAV_MISSION_TYPE_FENCE)),
               "MISSION_ACK")
    assert (ack.type, ack.mission_type) == (MissionResult.ACCEPTED, MAV_MISSION_TYPE_FENCE)
    assert [len(h.proto.mission(t)) for t in (0, 1, 2)] == [1, 0, 1]
    ack = only(h.rx(mavlink.MAVLink_mission_clear_all_message(*VEHICLE, MAV_MISSION_TYPE_ALL)),
               "MISSION_ACK")
    assert (ack.type, ack.mission_type) == (MissionResult.ACCEPTED, MAV_MISSION_TYPE_ALL)
    assert [h.proto.mission(t) for t in (0, 1, 2)] == [(), (), ()]


def test_clear_ends_an_upload_of_that_type():
    h = Harness()
    h.rx(count(2))
    assert only(h.rx(mavlink.MAVLink_mission_clear_all_message(*VEHICLE, 0)),
                "MISSION_ACK").type == MissionResult.ACCEPTED
    assert not h.proto.uploading and h.at(1.0) == []


def test_mission_types_upload_independently():
    h = Harness(mission_types=ALL_TYPES)
    h.proto.set_mission([stored(0)])
    assert only(h.rx(count(1, MAV_MISSION_TYPE_FENCE)),
                "MISSION_REQUEST_INT").mission_type == MAV_MISSION_TYPE_FENCE
    # an item of another type is no part of the fence upload
    assert h.rx(item(0, mission_type=MAV_MISSION_TYPE_RALLY)) == []
    ack = only(h.rx(item(0, z=3.0, mission_type=MAV_MISSION_TYPE_FENCE)), "MISSION_ACK")
    assert (ack.type, ack.mission_type) == (MissionResult.ACCEPTED, MAV_MISSION_TYPE_FENCE)
    assert h.proto.mission(MAV_MISSION_TYPE_FENCE) == (
        stored(0, z=3.0, mission_type=MAV_MISSION_TYPE_FENCE),)
    assert h.proto.mission() == (stored(0),)  # the flight plan untouched


@pytest.mark.parametrize("msg", [
    count(1, MAV_MISSION_TYPE_FENCE),
    mavlink.MAVLink_mission_request_list_message(*VEHICLE, MAV_MISSION_TYPE_RALLY),
    mavlink.MAVLink_mission_request_int_message(*VEHICLE, 0, MAV_MISSION_TYPE_FENCE),
    item(0, mission_type=MAV_MISSION_TYPE_FENCE),
    mavlink.MAVLink_mission_clear_all_message(*VEHICLE, MAV_MISSION_TYPE_RALLY),
], ids=lambda m: m.get_type())
def test_a_type_not_served_is_unsupported(msg):
    h = Harness()  # the flight plan only
    ack = only(h.rx(msg), "MISSION_ACK")
    assert ack.type == MissionResult.UNSUPPORTED and ack.mission_type == msg.mission_type


def test_messages_of_other_services_are_not_taken():
    h = Harness()
    other = framed(mavlink.MAVLink_mission_set_current_message(*VEHICLE, 0), GCS)
    assert not h.proto.handle(other, None) and h.take() == []


def test_config_errors_name_the_value_and_range():
    with pytest.raises(ValueError, match=r"item_timeout_s 0.001 out of range \(0.01 .. 60 s\)"):
        ProtocolConfig(item_timeout_s=0.001)
    with pytest.raises(ValueError, match="mission_types"):
        ProtocolConfig(mission_types=frozenset({255}))
