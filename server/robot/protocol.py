"""The console-robot protocol, versions 1 and 2: packet layout, encoding and decoding.

The reference implementation of docs/robot-protocol.md. Packets (`Heartbeat`, `State`,
`Command`, `Hello`, `Welcome`) are little-endian: a 12-byte header (magic b"RM",
version, type, session, sequence), a payload by type, and a trailer (version 2: a
truncated HMAC-SHA256 `tag` under the pre-shared key or a `link_key`; version 1: CRC-32).
`encode` and `decode` (`PacketError` with one of REJECT_REASONS) convert them;
`check_state_ranges` checks a STATE's values; `frame` and `FrameReader` carry them over
TCP; `SequenceTracker` keeps a peer's packets in order. Why and how: docs/modules.md.
"""

from __future__ import annotations

import hashlib
import hmac
import math
import struct
import zlib
from collections.abc import Iterator
from dataclasses import dataclass, field

import numpy as np

PROTOCOL_VERSION = 2
INSECURE_VERSION = 1
MAGIC = b"RM"

HEARTBEAT = 1
STATE = 2
COMMAND = 3
HELLO = 4
WELCOME = 5
PACKET_TYPES = {HEARTBEAT: "heartbeat", STATE: "state", COMMAND: "command",
                HELLO: "hello", WELCOME: "welcome"}
HANDSHAKE_TYPES = (HELLO, WELCOME)

# STATE flags
STATE_ENABLED = 1 << 0    # the robot executes commands (motion enabled on its side)
STATE_WATCHDOG = 1 << 1   # the robot holds: no fresh enabled command
STATE_FAULT = 1 << 2      # a stop of the robot's own (hardware e-stop, drive fault)
STATE_STOP_LATCHED = 1 << 3  # the robot's stop latch is set (COMMAND_STOP); it holds
STATE_REFUSED = 1 << 4    # the newest command was refused (above the robot's speed limit)
STATE_AT_LIMIT_SHIFT = 8  # bits 8..12: joint q1..q5 stopped at a limit
# COMMAND flags
COMMAND_ENABLE = 1 << 0   # move with qdot_mm_s; without it the robot holds still
COMMAND_STOP = 1 << 1     # set the robot's stop latch (the console's e-stop)
COMMAND_RELEASE = 1 << 2  # clear the robot's stop latch (after the operator's reset)

NONCE_BYTES = 16
TAG_BYTES = 16
_LINK_KEY_LABEL = b"rcm-console robot link v2"

_HEADER = struct.Struct("<2sBBII")
_CRC = struct.Struct("<I")
_PAYLOADS = {
    HEARTBEAT: struct.Struct("<QI"),
    STATE: struct.Struct("<QII5d3d"),
    COMMAND: struct.Struct("<QI5dI"),
    HELLO: struct.Struct(f"<{NONCE_BYTES}s"),
    WELCOME: struct.Struct(f"<{NONCE_BYTES}s{NONCE_BYTES}s"),
}
_TRAILERS = {INSECURE_VERSION: _CRC.size, PROTOCOL_VERSION: TAG_BYTES}
# Packet sizes by type: version 2, and version 1 (which has no handshake).
PACKET_SIZES = {kind: _HEADER.size + payload.size + TAG_BYTES
                for kind, payload in _PAYLOADS.items()}
INSECURE_PACKET_SIZES = {kind: _HEADER.size + _PAYLOADS[kind].size + _CRC.size
                         for kind in (HEARTBEAT, STATE, COMMAND)}
MAX_PACKET_SIZE = max(*PACKET_SIZES.values(), *INSECURE_PACKET_SIZES.values())
_LENGTH = struct.Struct("<H")

# Why a packet was rejected (the counters the console and the driver show).
# authentication: no valid tag (no key, a wrong key, another pairing's link key);
# unpaired: a packet that needs the link key before the handshake gave one;
# out-of-window: a sequence too far ahead to be the peer's next; busy: a HELLO while
# the driver's console is alive; over-speed: a command above the driver's speed limit.
REJECT_REASONS = ("malformed", "version", "checksum", "authentication", "unpaired",
                  "non-finite", "out-of-range", "out-of-order", "out-of-window", "busy",
                  "over-speed")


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
    """A joint velocity command (mm/s); flags: COMMAND_* bits; ack: the sequence of the
    newest STATE the console had received when it computed the command (0: none yet),
    which lets the robot time its states' round trip."""

    session: int
    sequence: int
    time_us: int
    flags: int
    qdot_mm_s: tuple[float, ...]
    ack: int = 0

    @property
    def enabled(self) -> bool:
        return bool(self.flags & COMMAND_ENABLE)


@dataclass(frozen=True)
class Hello:
    """The console asks to pair, with a fresh nonce of its own."""

    session: int
    sequence: int
    console_nonce: bytes


@dataclass(frozen=True)
class Welcome:
    """The robot's answer: the console's nonce back and a fresh one of its own."""

    session: int
    sequence: int
    console_nonce: bytes
    robot_nonce: bytes


Packet = Heartbeat | State | Command | Hello | Welcome


@dataclass(frozen=True)
class LinkKeys:
    """The keys one side checks packets with (version 2): pairing, the pre-shared key
    (HELLO, WELCOME); link, the current pairing's key (everything else), None before
    the handshake. repr hides both."""

    pairing: bytes = field(repr=False)
    link: bytes | None = field(default=None, repr=False)


def link_key(pairing_key: bytes, console_nonce: bytes, robot_nonce: bytes) -> bytes:
    """The key of one pairing: HMAC-SHA256 under the pre-shared key of a label and both
    nonces, so that neither side alone (nor a replay) chooses it."""
    return hmac.new(pairing_key, _LINK_KEY_LABEL + console_nonce + robot_nonce,
                    hashlib.sha256).digest()


def tag(key: bytes, body: bytes) -> bytes:
    """The authentication tag of a version 2 packet's header + payload."""
    return hmac.new(key, body, hashlib.sha256).digest()[:TAG_BYTES]


def at_limit_flags(at_limit: np.ndarray) -> int:
    """STATE flag bits for the joints stopped at a limit."""
    return sum(1 << (STATE_AT_LIMIT_SHIFT + j) for j, v in enumerate(at_limit) if v)


def _kind_and_payload(packet: Packet) -> tuple[int, tuple]:
    if isinstance(packet, Heartbeat):
        return HEARTBEAT, (packet.time_us, packet.period_us)
    if isinstance(packet, State):
        return STATE, (packet.time_us, packet.ack, packet.flags, *packet.q_mm,
                       *packet.force_abc_mN)
    if isinstance(packet, Command):
        return COMMAND, (packet.time_us, packet.flags, *packet.qdot_mm_s, packet.ack)
    if isinstance(packet, Hello):
        return HELLO, (packet.console_nonce,)
    if isinstance(packet, Welcome):
        return WELCOME, (packet.console_nonce, packet.robot_nonce)
    raise TypeError(f"not a packet: {packet!r}")


def encode(packet: Packet, key: bytes | None = None) -> bytes:
    """The bytes of a packet (no TCP length prefix): version 2 with its tag under `key`
    (the pre-shared key for HELLO and WELCOME, the link key for the others), or, with
    no key, version 1 with a CRC."""
    kind, payload = _kind_and_payload(packet)
    version = INSECURE_VERSION if key is None else PROTOCOL_VERSION
    if key is None and kind in HANDSHAKE_TYPES:
        raise ValueError("version 1 has no handshake: a HELLO or WELCOME needs a key")
    body = _HEADER.pack(MAGIC, version, kind, packet.session & 0xFFFFFFFF,
                        packet.sequence & 0xFFFFFFFF) + _PAYLOADS[kind].pack(*payload)
    if key is None:
        return body + _CRC.pack(zlib.crc32(body))
    return body + tag(key, body)


def decode(data: bytes, keys: LinkKeys | None = None) -> Packet:
    """Parse one packet; PacketError (with its reason) if it is not a valid one. With
    keys, only version 2 packets whose tag is right; without, only version 1."""
    if len(data) < _HEADER.size + _CRC.size:
        raise PacketError("malformed", f"{len(data)} bytes is too short for a packet")
    magic, version, kind, session, sequence = _HEADER.unpack_from(data)
    if magic != MAGIC:
        raise PacketError("malformed", f"bad magic {magic!r}")
    expected = INSECURE_VERSION if keys is None else PROTOCOL_VERSION
    if version != expected:
        raise PacketError("version", f"protocol version {version}, this side speaks "
                                     f"{expected}")
    sizes = INSECURE_PACKET_SIZES if keys is None else PACKET_SIZES
    if kind not in sizes:
        raise PacketError("malformed", f"unknown packet type {kind}")
    if len(data) != sizes[kind]:
        raise PacketError("malformed", f"a {PACKET_TYPES[kind]} packet has "
                                       f"{sizes[kind]} bytes, got {len(data)}")
    trailer = _TRAILERS[version]
    body, check = data[:-trailer], data[-trailer:]
    if keys is None:
        if zlib.crc32(body) != _CRC.unpack(check)[0]:
            raise PacketError("checksum", "CRC-32 mismatch")
    else:
        key = keys.pairing if kind in HANDSHAKE_TYPES else keys.link
        if key is None:
            raise PacketError("unpaired", f"a {PACKET_TYPES[kind]} packet before the "
                                          f"handshake")
        if not hmac.compare_digest(tag(key, body), check):
            raise PacketError("authentication", f"{PACKET_TYPES[kind]} packet with a "
                                                f"wrong tag")
    values = _PAYLOADS[kind].unpack_from(data, _HEADER.size)
    if kind == HEARTBEAT:
        return Heartbeat(session, sequence, values[0], values[1])
    if kind == HELLO:
        return Hello(session, sequence, values[0])
    if kind == WELCOME:
        return Welcome(session, sequence, values[0], values[1])
    floats = values[3:] if kind == STATE else values[2:7]
    if not all(math.isfinite(v) for v in floats):
        raise PacketError("non-finite", f"{PACKET_TYPES[kind]} packet holds NaN or "
                                        f"infinity")
    if kind == STATE:
        return State(session, sequence, values[0], values[1], values[2],
                     tuple(values[3:8]), tuple(values[8:11]))
    return Command(session, sequence, values[0], values[1], tuple(values[2:7]), values[7])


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


# How far ahead of the newest packet a sequence may jump (about 4 s of a 1 kHz robot,
# longer than the console waits before it pairs again and starts over).
SEQUENCE_WINDOW = 4096


class SequenceTracker:
    """Keeps the packets of one peer in order. A new session starts over. Each packet
    type is kept in order on its own: a packet at or below the newest of its type is
    out of order (a duplicate or late); a newer heartbeat does not make a late STATE
    obsolete. A packet more than `window` ahead of the newest is out of the window (a
    forgery that would make every real packet look late). Gaps in the shared sequence
    count as missed (until the packet turns up). Sequences are u32 and wrap."""

    def __init__(self, window: int = SEQUENCE_WINDOW) -> None:
        self.window = window
        self.session: int | None = None
        self.newest: int | None = None  # of any type
        self._newest_of: dict[type, int] = {}
        self.missed = 0
        self.sessions_seen = 0

    def accept(self, session: int, sequence: int, kind: type = object) -> bool:
        """True if the packet is the newest of its kind (and record it); False if it is
        out of order or out of the window."""
        return self.check(session, sequence, kind) is None

    def check(self, session: int, sequence: int, kind: type = object) -> str | None:
        """None if the packet is the newest of its kind (and record it), else why not:
        "out-of-order" or "out-of-window". A new session is always accepted."""
        if session != self.session:
            self.resync(session, sequence, kind)
            return None
        assert self.newest is not None
        ahead = _ahead(sequence, self.newest)
        if 0 < ahead < 0x80000000:
            if ahead > self.window:
                return "out-of-window"
            self.missed += ahead - 1
            self.newest = sequence
        elif ahead and self.missed:
            self.missed -= 1  # a late packet: it was not missed after all
        newest_of_kind = self._newest_of.get(kind)
        if newest_of_kind is not None:
            ahead = _ahead(sequence, newest_of_kind)
            if ahead == 0 or ahead >= 0x80000000:
                return "out-of-order"
        self._newest_of[kind] = sequence
        return None

    def resync(self, session: int, sequence: int, kind: type = object) -> None:
        """Take this packet as the newest, whatever came before (a fresh handshake
        vouches for it); a new session counts as one more seen."""
        if session != self.session:
            self.session = session
            self.sessions_seen += 1
        self.newest = sequence
        self._newest_of = {kind: sequence}
