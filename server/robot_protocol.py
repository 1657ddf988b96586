"""The console-robot protocol, version 1: packet layout, encoding and decoding.

docs/robot-protocol.md is the description for driver authors; this module is the
reference implementation. Every packet is little-endian:

    header   magic b"RM" | version u8 | type u8 | session u32 | sequence u32   12 bytes
    payload  by type (below)
    trailer  CRC-32 (zlib.crc32) of header + payload, u32                     4 bytes

    HEARTBEAT (1) both ways    time_us u64 | period_us u32                    28 bytes
    STATE     (2) robot->cons. time_us u64 | ack u32 | flags u32 |
                               q_mm 5 x f64 | force_abc_mN 3 x f64            96 bytes
    COMMAND   (3) cons.->robot time_us u64 | flags u32 | qdot_mm_s 5 x f64    68 bytes

session: a random number each side draws when it starts (a new one tells the other side
it restarted); sequence: per sender and session, +1 per packet of any type; time_us:
the sender's own monotonic clock; ack: the highest COMMAND sequence the robot had
received when it sampled the STATE. Over UDP each datagram is one packet; over TCP
each packet is preceded by its length (u16).

`decode` raises `PacketError` with a reason (one of REJECT_REASONS) for anything that
is not a valid packet; `check_state_ranges` does the same for a STATE whose values
are out of range. Decoded values are never trusted before both pass.
"""

from __future__ import annotations

import math
import struct
import zlib
from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np

PROTOCOL_VERSION = 1
MAGIC = b"RM"

HEARTBEAT = 1
STATE = 2
COMMAND = 3
PACKET_TYPES = {HEARTBEAT: "heartbeat", STATE: "state", COMMAND: "command"}

# STATE flags
STATE_ENABLED = 1 << 0    # the robot executes commands (motion enabled on its side)
STATE_WATCHDOG = 1 << 1   # the robot holds: no fresh enabled command
STATE_FAULT = 1 << 2      # a stop of the robot's own (hardware e-stop, drive fault)
STATE_AT_LIMIT_SHIFT = 8  # bits 8..12: joint q1..q5 stopped at a limit
# COMMAND flags
COMMAND_ENABLE = 1 << 0   # move with qdot_mm_s; without it the robot holds still

_HEADER = struct.Struct("<2sBBII")
_CRC = struct.Struct("<I")
_PAYLOADS = {
    HEARTBEAT: struct.Struct("<QI"),
    STATE: struct.Struct("<QII5d3d"),
    COMMAND: struct.Struct("<QI5d"),
}
PACKET_SIZES = {kind: _HEADER.size + payload.size + _CRC.size
                for kind, payload in _PAYLOADS.items()}
MAX_PACKET_SIZE = max(PACKET_SIZES.values())
_LENGTH = struct.Struct("<H")

# Why a packet was rejected (the counters the console shows).
REJECT_REASONS = ("malformed", "version", "checksum", "non-finite", "out-of-range",
                  "out-of-order")


class PacketError(ValueError):
    """Not a valid packet. reason: one of REJECT_REASONS."""

    def __init__(self, reason: str, message: str) -> None:
        super().__init__(message)
        self.reason = reason


@dataclass(frozen=True)
class Heartbeat:
    session: int
    sequence: int
    time_us: int
    period_us: int


@dataclass(frozen=True)
class State:
    """A robot state. q_mm: joints (mm); force_abc_mN: the force sensor (mN, sensor
    frame); flags: STATE_*; ack: the newest command sequence the robot had received."""

    session: int
    sequence: int
    time_us: int
    ack: int
    flags: int
    q_mm: tuple[float, ...]
    force_abc_mN: tuple[float, ...]

    @property
    def at_limit(self) -> np.ndarray:
        return np.array([bool(self.flags >> (STATE_AT_LIMIT_SHIFT + j) & 1)
                         for j in range(5)])


@dataclass(frozen=True)
class Command:
    """A joint velocity command (mm/s); flags: COMMAND_ENABLE or 0."""

    session: int
    sequence: int
    time_us: int
    flags: int
    qdot_mm_s: tuple[float, ...]

    @property
    def enabled(self) -> bool:
        return bool(self.flags & COMMAND_ENABLE)


Packet = Heartbeat | State | Command


def at_limit_flags(at_limit: np.ndarray) -> int:
    """STATE flag bits for the joints stopped at a limit."""
    return sum(1 << (STATE_AT_LIMIT_SHIFT + j) for j, v in enumerate(at_limit) if v)


def encode(packet: Packet) -> bytes:
    """The bytes of a packet (no TCP length prefix)."""
    if isinstance(packet, Heartbeat):
        kind, payload = HEARTBEAT, (packet.time_us, packet.period_us)
    elif isinstance(packet, State):
        kind = STATE
        payload = (packet.time_us, packet.ack, packet.flags, *packet.q_mm,
                   *packet.force_abc_mN)
    elif isinstance(packet, Command):
        kind = COMMAND
        payload = (packet.time_us, packet.flags, *packet.qdot_mm_s)
    else:
        raise TypeError(f"not a packet: {packet!r}")
    body = _HEADER.pack(MAGIC, PROTOCOL_VERSION, kind, packet.session & 0xFFFFFFFF,
                        packet.sequence & 0xFFFFFFFF) + _PAYLOADS[kind].pack(*payload)
    return body + _CRC.pack(zlib.crc32(body))


def decode(data: bytes) -> Packet:
    """Parse one packet; PacketError (with its reason) if it is not a valid one."""
    if len(data) < _HEADER.size + _CRC.size:
        raise PacketError("malformed", f"{len(data)} bytes is too short for a packet")
    magic, version, kind, session, sequence = _HEADER.unpack_from(data)
    if magic != MAGIC:
        raise PacketError("malformed", f"bad magic {magic!r}")
    if version != PROTOCOL_VERSION:
        raise PacketError("version", f"protocol version {version}, this side speaks "
                                     f"{PROTOCOL_VERSION}")
    if kind not in _PAYLOADS:
        raise PacketError("malformed", f"unknown packet type {kind}")
    if len(data) != PACKET_SIZES[kind]:
        raise PacketError("malformed", f"a {PACKET_TYPES[kind]} packet has "
                                       f"{PACKET_SIZES[kind]} bytes, got {len(data)}")
    (crc,) = _CRC.unpack_from(data, len(data) - _CRC.size)
    if zlib.crc32(data[:-_CRC.size]) != crc:
        raise PacketError("checksum", "CRC-32 mismatch")
    values = _PAYLOADS[kind].unpack_from(data, _HEADER.size)
    if kind == HEARTBEAT:
        return Heartbeat(session, sequence, values[0], values[1])
    floats = values[3:] if kind == STATE else values[2:]
    if not all(math.isfinite(v) for v in floats):
        raise PacketError("non-finite", f"{PACKET_TYPES[kind]} packet holds NaN or "
                                        f"infinity")
    if kind == STATE:
        return State(session, sequence, values[0], values[1], values[2],
                     tuple(values[3:8]), tuple(values[8:11]))
    return Command(session, sequence, values[0], values[1], tuple(values[2:7]))


def check_state_ranges(state: State, q_lower_mm: np.ndarray, q_upper_mm: np.ndarray,
                       force_range_mN: float) -> None:
    """PacketError("out-of-range") if a joint is outside [q_lower, q_upper] or a force
    component beyond +-force_range_mN."""
    q = np.asarray(state.q_mm)
    if np.any(q < q_lower_mm) or np.any(q > q_upper_mm):
        raise PacketError("out-of-range", f"joints {np.round(q, 3).tolist()} mm outside "
                                          f"the robot's range")
    if max(abs(f) for f in state.force_abc_mN) > force_range_mN:
        raise PacketError("out-of-range", f"force {np.round(state.force_abc_mN, 1)} mN "
                                          f"beyond the sensor's +-{force_range_mN:g} mN")


def frame(data: bytes) -> bytes:
    """A packet with its TCP length prefix."""
    return _LENGTH.pack(len(data)) + data


class FrameReader:
    """Splits a TCP byte stream into packets (u16 length prefixes)."""

    def __init__(self) -> None:
        self._buffer = bytearray()

    def feed(self, data: bytes) -> Iterator[bytes]:
        """Yield the complete packets now buffered. A length prefix beyond any packet's
        size means the stream is out of step: PacketError("malformed"), and the caller
        must drop the connection."""
        self._buffer += data
        while len(self._buffer) >= _LENGTH.size:
            (length,) = _LENGTH.unpack_from(self._buffer)
            if length > MAX_PACKET_SIZE:
                self._buffer.clear()
                raise PacketError("malformed", f"frame length {length} > "
                                               f"{MAX_PACKET_SIZE}: stream out of step")
            if len(self._buffer) < _LENGTH.size + length:
                return
            packet = bytes(self._buffer[_LENGTH.size:_LENGTH.size + length])
            del self._buffer[:_LENGTH.size + length]
            yield packet


def _ahead(sequence: int, than: int) -> int:
    """How far sequence is ahead of `than`, modulo 2**32 (0: the same; >= 2**31: behind)."""
    return (sequence - than) & 0xFFFFFFFF


class SequenceTracker:
    """Keeps the packets of one peer in order. A new session starts over. Each packet
    type is kept in order on its own: a packet at or below the newest of its type is
    out of order (a duplicate or late); a newer heartbeat does not make a late STATE
    obsolete. Gaps in the shared sequence count as missed (until the packet turns up).
    Sequences are u32 and wrap."""

    def __init__(self) -> None:
        self.session: int | None = None
        self.newest: int | None = None  # of any type
        self._newest_of: dict[type, int] = {}
        self.missed = 0
        self.sessions_seen = 0

    def accept(self, session: int, sequence: int, kind: type = object) -> bool:
        """True if the packet is the newest of its kind (and record it); False if it is
        out of order. A new session is always accepted."""
        if session != self.session:
            self.session, self.newest = session, sequence
            self._newest_of = {kind: sequence}
            self.sessions_seen += 1
            return True
        assert self.newest is not None
        ahead = _ahead(sequence, self.newest)
        if 0 < ahead < 0x80000000:
            self.missed += ahead - 1
            self.newest = sequence
        elif ahead and self.missed:
            self.missed -= 1  # a late packet: it was not missed after all
        newest_of_kind = self._newest_of.get(kind)
        if newest_of_kind is not None:
            ahead = _ahead(sequence, newest_of_kind)
            if ahead == 0 or ahead >= 0x80000000:
                return False
        self._newest_of[kind] = sequence
        return True
