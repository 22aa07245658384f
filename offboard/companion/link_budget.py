"""What the companion asks a serial link to carry, against what its baud rate can.

The controller needs LOCAL_POSITION_NED, ATTITUDE_QUATERNION and HIGHRES_IMU at the loop
rate (250 Hz asked; at least ``min_telemetry_hz``), a few health streams, and sends one
SET_ATTITUDE_TARGET per tick. A UART at 8N1 carries ``baud / 10`` bytes per second each
way. Each message is counted at its full MAVLink 2 length (payload as the dialect packs
it, 12 bytes of header and CRC, 13 more when signed; MAVLink 2 trims trailing zeros, so
this is an upper bound). The autopilot's own default streams on that port come on top
(PX4 scales its streams to ``MAV_x_RATE``, ArduPilot to ``SRn_*``), so only ``SHARE`` of
the capacity is given to what the companion asks.

:func:`plan` picks the highest of ``CANDIDATE_HZ`` (not above the rate asked) that fits
both directions, or says why none does: 921600 baud carries 250 Hz (48 % of it down, 59 %
signed), 460800 200 Hz, 230400 100 Hz, 115200 not 100 Hz, 57600 (MAVSDK's and MAVProxy's
default) not even 50 Hz.
"""

from __future__ import annotations

from dataclasses import dataclass

from pymavlink.dialects.v20 import ardupilotmega as mavlink

BITS_PER_BYTE = 10  # 8N1: a start and a stop bit per byte
CRC_B = 2  # MAVLink's X.25 checksum: 2 bytes, typed in (pymavlink names no constant for it)
HEADER_CRC_B = mavlink.HEADER_LEN_V2 + CRC_B  # MAVLink 2: 10 header bytes, 2 CRC
SIGNATURE_B = mavlink.MAVLINK_SIGNATURE_BLOCK_LEN
SHARE = 0.8
"""Of the capacity each way, what the companion's streams may take (the autopilot's own
default streams and retries need the rest)."""
CANDIDATE_HZ = (250.0, 200.0, 125.0, 100.0, 50.0)

CONTROL_STREAMS = ("LOCAL_POSITION_NED", "ATTITUDE_QUATERNION", "HIGHRES_IMU")
"""At the loop rate."""
FIXED_STREAMS_HZ = {"HEARTBEAT": 10.0, "EXTENDED_SYS_STATE": 5.0, "SYS_STATUS": 2.0,
                    "GPS_RAW_INT": 2.0, "ESTIMATOR_STATUS": 2.0, "EKF_STATUS_REPORT": 2.0}
"""Health streams (``offboard.companion.flight``'s CHECKS; both estimators' reports
counted, as the flavour is not known here; HEARTBEAT at ArduPilot's 10 Hz, asked for to
see a mode change sooner)."""
SENT_PER_TICK = ("SET_ATTITUDE_TARGET",)
SENT_FIXED_HZ = {"HEARTBEAT": 1.0}


def frame_bytes(name: str, signed: bool = False) -> int:
    """The longest MAVLink 2 frame of message ``name`` (bytes on the wire)."""
    cls = getattr(mavlink, f"MAVLink_{name.lower()}_message")
    return cls.unpacker.size + HEADER_CRC_B + (SIGNATURE_B if signed else 0)


@dataclass(frozen=True)
class LinkBudget:
    baud: int
    asked_hz: float
    stream_hz: float | None  # the rate chosen; None: nothing fits
    down_b_s: float  # autopilot -> companion at stream_hz (else at the lowest candidate)
    up_b_s: float
    min_hz: float

    @property
    def capacity_b_s(self) -> float:
        return self.baud / BITS_PER_BYTE

    def describe(self) -> str:
        cap = self.capacity_b_s
        use = (f"{self.down_b_s:.0f} B/s down ({self.down_b_s / cap:.0%}), "
               f"{self.up_b_s:.0f} B/s up ({self.up_b_s / cap:.0%}) of {cap:.0f} B/s each way")
        if self.stream_hz is None:
            return (f"serial link at {self.baud} baud cannot carry the telemetry the "
                    f"controller needs: at {self.min_hz:g} Hz it is {use}, above "
                    f"{SHARE:.0%}; set the port to 921600 baud (PX4 SER_TELn_BAUD, "
                    f"ArduPilot SERIALn_BAUD 921) and --connect ...:921600")
        slower = (f" (asked {self.asked_hz:g} Hz: slowed to fit)"
                  if self.stream_hz < self.asked_hz else "")
        return f"serial link at {self.baud} baud: streams at {self.stream_hz:g} Hz{slower}, {use}"


def load_b_s(rate_hz: float, signed: bool = False) -> tuple[float, float]:
    """(down, up) bytes per second with the control streams and the setpoints at
    ``rate_hz``."""
    down = (sum(frame_bytes(n, signed) for n in CONTROL_STREAMS) * rate_hz
            + sum(frame_bytes(n, signed) * hz for n, hz in FIXED_STREAMS_HZ.items()))
    up = (sum(frame_bytes(n, signed) for n in SENT_PER_TICK) * rate_hz
          + sum(frame_bytes(n, signed) * hz for n, hz in SENT_FIXED_HZ.items()))
    return down, up


def plan(baud: int, asked_hz: float, min_hz: float, signed: bool = False) -> LinkBudget:
    """The highest candidate rate (<= ``asked_hz``, >= ``min_hz``) whose load fits
    ``SHARE`` of ``baud`` each way; ``stream_hz`` None when none does."""
    limit = SHARE * baud / BITS_PER_BYTE
    rates = [hz for hz in CANDIDATE_HZ if min_hz <= hz <= asked_hz] or [asked_hz]
    for hz in rates:
        down, up = load_b_s(hz, signed)
        if down <= limit and up <= limit:
            return LinkBudget(baud, asked_hz, hz, down, up, min_hz)
    down, up = load_b_s(rates[-1], signed)
    return LinkBudget(baud, asked_hz, None, down, up, min_hz)
