"""The robot protocol: packets round-trip (version 2 under a key, version 1 without),
the documented bytes (a pairing with a fixed key and fixed nonces, and version 1) are
what encode() and link_key() produce, and every kind of bad packet is rejected with
its reason."""

from __future__ import annotations

import math
import re
import struct
import zlib
from pathlib import Path

import numpy as np
import pytest

from server.robot import protocol as rp
from server.robot.fake_robot import FaultEvent, parse_fault
from server.robot.network_plant import parse_robot_url

DOC = Path(__file__).resolve().parents[2] / "docs" / "robot-protocol.md"

STATE = rp.State(session=0x1234ABCD, sequence=42, time_us=1_000_000, ack=41,
                 flags=rp.STATE_ENABLED | 1 << (rp.STATE_AT_LIMIT_SHIFT + 2),
                 q_mm=(1.5, 0.0, -2.25, 0.0, 0.5), force_abc_mN=(120.0, -35.5, 10.0))
COMMAND = rp.Command(session=0x0BADF00D, sequence=7, time_us=250_000,
                     flags=rp.COMMAND_ENABLE, qdot_mm_s=(0.1, 0.0, -0.2, 0.0, 0.05), ack=42)
HEARTBEAT = rp.Heartbeat(session=0x0BADF00D, sequence=8, time_us=300_000, period_us=10_000)
# The documented pairing: a fixed pre-shared key and fixed nonces.
KEY = b"rcm-console example key 0123456789"
CONSOLE_NONCE, ROBOT_NONCE = bytes(range(16)), bytes(range(0xA0, 0xB0))
HELLO = rp.Hello(session=0x0BADF00D, sequence=1, console_nonce=CONSOLE_NONCE)
WELCOME = rp.Welcome(session=0x1234ABCD, sequence=40, console_nonce=CONSOLE_NONCE,
                     robot_nonce=ROBOT_NONCE)
LINK = rp.link_key(KEY, CONSOLE_NONCE, ROBOT_NONCE)
KEYS = rp.LinkKeys(KEY, LINK)


def documented_packets() -> list[bytes]:
    """The hex blocks of docs/robot-protocol.md, in order."""
    blocks = re.findall(r"```\n((?:[0-9a-f]{2}[ \n])+)```", DOC.read_text())
    return [bytes.fromhex(block.replace("\n", " ")) for block in blocks]


def with_crc(body: bytes) -> bytes:
    return body + struct.pack("<I", zlib.crc32(body))


@pytest.mark.parametrize("packet", [STATE, COMMAND, HEARTBEAT])
def test_packets_round_trip(packet: rp.Packet) -> None:
    data = rp.encode(packet)
    assert len(data) == rp.INSECURE_PACKET_SIZES[{rp.State: rp.STATE, rp.Command: rp.COMMAND,
                                         rp.Heartbeat: rp.HEARTBEAT}[type(packet)]]
    assert rp.decode(data) == packet


def test_the_documented_bytes_are_what_encode_produces() -> None:
    text = DOC.read_text()
    assert f"pre-shared key `{KEY.decode()}` ({len(KEY)} bytes)" in text
    assert "console\nnonce `00 01 .. 0f` and robot nonce `a0 a1 .. af`" in text
    assert documented_packets() == [
        LINK, rp.encode(HELLO, KEY), rp.encode(WELCOME, KEY), rp.encode(STATE, LINK),
        rp.encode(COMMAND, LINK), rp.encode(HEARTBEAT, LINK),
        rp.encode(STATE), rp.encode(COMMAND), rp.encode(HEARTBEAT)]  # version 1
    assert rp.PACKET_SIZES == {rp.HEARTBEAT: 40, rp.STATE: 108, rp.COMMAND: 84,
                               rp.HELLO: 44, rp.WELCOME: 60}
    assert rp.INSECURE_PACKET_SIZES == {rp.HEARTBEAT: 28, rp.STATE: 96, rp.COMMAND: 72}
    assert rp.MAX_PACKET_SIZE == 108 and "largest packet (108 bytes)" in text
    assert STATE.at_limit.tolist() == [False, False, True, False, False]


@pytest.mark.parametrize("packet", [HELLO, WELCOME, STATE, COMMAND, HEARTBEAT])
def test_version_2_packets_round_trip_under_their_key(packet: rp.Packet) -> None:
    key = KEY if isinstance(packet, rp.Hello | rp.Welcome) else LINK
    assert rp.decode(rp.encode(packet, key), KEYS) == packet


def test_version_2_refuses_no_key_a_wrong_key_another_pairing_and_version_1() -> None:
    other_pairing = rp.link_key(KEY, CONSOLE_NONCE, bytes(16))
    cases = {
        "authentication": [rp.encode(STATE, b"a wrong key, 16+ bytes"),
                           rp.encode(STATE, other_pairing),
                           rp.encode(HELLO, LINK),       # a handshake under the link key
                           rp.encode(COMMAND, KEY)],     # a command under the pairing key
        "version": [rp.encode(STATE), rp.encode(COMMAND)],  # version 1: a valid CRC
        "malformed": [rp.encode(STATE, LINK)[:-1]],
    }
    for reason, packets in cases.items():
        for data in packets:
            with pytest.raises(rp.PacketError) as caught:
                rp.decode(data, KEYS)
            assert caught.value.reason == reason, (reason, data)
    tampered = bytearray(rp.encode(STATE, LINK))
    tampered[30] ^= 1  # one bit of q1
    with pytest.raises(rp.PacketError, match="wrong tag"):
        rp.decode(bytes(tampered), KEYS)
    with pytest.raises(rp.PacketError) as caught:  # before the handshake
        rp.decode(rp.encode(STATE, LINK), rp.LinkKeys(KEY))
    assert caught.value.reason == "unpaired"
    with pytest.raises(rp.PacketError) as caught:  # a version 1 side
        rp.decode(rp.encode(STATE, LINK))
    assert caught.value.reason == "version"
    with pytest.raises(ValueError, match="no handshake"):
        rp.encode(HELLO)
    assert KEY not in repr(KEYS).encode() and LINK.hex() not in repr(KEYS)


def test_sequence_jumps_beyond_the_window_are_refused() -> None:
    tracker = rp.SequenceTracker(window=100)
    assert tracker.check(7, 10) is None
    assert tracker.check(7, 111) == "out-of-window"
    assert tracker.check(7, 110) is None and tracker.missed == 99
    assert tracker.check(7, 110) == "out-of-order"
    tracker.resync(7, 5000)  # a fresh handshake vouches for a new base
    assert tracker.check(7, 5001) is None and tracker.sessions_seen == 1


def test_bad_packets_are_rejected_with_their_reason() -> None:
    good = rp.encode(STATE)
    body = good[:-4]
    nan_state = rp.encode(rp.State(1, 1, 0, 0, 0, (0.0,) * 5, (math.nan, 0.0, 0.0)))
    cases = {
        "malformed": [b"", good[:20], b"XX" + good[2:], good + b"\0",
                      with_crc(body[:3] + bytes([9]) + body[4:])],
        "version": [with_crc(body[:2] + bytes([2]) + body[3:])],
        "checksum": [good[:-1] + bytes([good[-1] ^ 1]), body[:30] + b"\1" + body[31:]
                     + good[-4:]],
        "non-finite": [nan_state,
                       rp.encode(rp.Command(1, 1, 0, 1, (0.0, math.inf, 0.0, 0.0, 0.0)))],
    }
    for reason, packets in cases.items():
        for data in packets:
            with pytest.raises(rp.PacketError) as caught:
                rp.decode(data)
            assert caught.value.reason == reason, (reason, data)


def test_out_of_range_states_are_rejected() -> None:
    lower, upper = np.full(5, -13.0), np.full(5, 13.0)
    rp.check_state_ranges(STATE, lower, upper, 10_000.0)
    far = rp.State(1, 1, 0, 0, 0, (0.0, 0.0, 14.0, 0.0, 0.0), (0.0, 0.0, 0.0))
    strong = rp.State(1, 1, 0, 0, 0, (0.0,) * 5, (0.0, -10_001.0, 0.0))
    for state in (far, strong):
        with pytest.raises(rp.PacketError) as caught:
            rp.check_state_ranges(state, lower, upper, 10_000.0)
        assert caught.value.reason == "out-of-range"


def test_tcp_frames_split_and_join_and_an_out_of_step_stream_is_refused() -> None:
    packets = [rp.encode(STATE), rp.encode(COMMAND), rp.encode(HEARTBEAT)]
    stream = b"".join(rp.frame(p) for p in packets)
    reader = rp.FrameReader()
    got = []
    for i in range(0, len(stream), 7):  # arbitrary chunks, as TCP delivers them
        got.extend(reader.feed(stream[i:i + 7]))
    assert got == packets
    with pytest.raises(rp.PacketError) as caught:
        list(rp.FrameReader().feed(struct.pack("<H", 5000) + b"x" * 10))
    assert caught.value.reason == "malformed"


def test_sequences_in_order_duplicates_late_gaps_wrap_and_restart() -> None:
    tracker = rp.SequenceTracker()
    assert tracker.accept(7, 10, rp.State)
    assert not tracker.accept(7, 10, rp.State)  # duplicate
    assert not tracker.accept(7, 9, rp.State)   # late
    assert tracker.accept(7, 13, rp.State)      # 11 and 12 missed
    assert tracker.missed == 2
    # Each type is in order on its own: a late STATE behind a newer heartbeat is taken.
    assert tracker.accept(7, 16, rp.Heartbeat)
    assert tracker.accept(7, 15, rp.State) and tracker.missed == 3  # 11, 12, 14 missed
    assert not tracker.accept(7, 0xFFFFFFFF, rp.State)  # modulo 2**32: behind 15
    wrapped = rp.SequenceTracker()
    wrapped.accept(1, 0xFFFFFFFF)
    assert wrapped.accept(1, 0) and wrapped.missed == 0  # wraps around
    assert wrapped.accept(2, 5) and wrapped.sessions_seen == 2  # a restart starts over


def test_robot_urls_and_fault_specs_parse_or_say_why_not() -> None:
    address = parse_robot_url("tcp://127.0.0.1:9000")
    assert (address.transport, address.host, address.port) == ("tcp", "127.0.0.1", 9000)
    assert str(parse_robot_url("udp://localhost:1")) == "udp://localhost:1"
    for bad in ("127.0.0.1:9000", "http://h:1", "udp://h", "udp://h:0", "udp://h:70000",
                "udp://h:1/path", "udp://:5"):
        with pytest.raises(ValueError, match="robot address"):
            parse_robot_url(bad)
    assert parse_fault("spike=2000@1+0.2") == FaultEvent("spike", 2000.0, 1.0, 0.2)
    assert parse_fault("silent@2") == FaultEvent("silent", 1.0, 2.0, None)
    assert parse_fault("loss=0.25") == FaultEvent("loss", 0.25, 0.0, None)
    for bad, words in (("bogus", "unknown fault"), ("loss=2", "probability"),
                       ("spike=x", "not a number"), ("delay=-1", ">= 0"),
                       ("spike=5@1+0", "duration")):
        with pytest.raises(ValueError, match=words):
            parse_fault(bad)
