"""A robot over the network as a plant: the console side of docs/robot-protocol.md.

`NetworkPlant` speaks the protocol of server.robot.protocol over UDP or TCP to a robot
driver (or `rcm-console fake-robot`), polling a non-blocking socket in `read()` and
sending one COMMAND per period in `command(qdot)`; `health()` reports the link. A robot
that steps at the loop's period paces the loop (`paces`, `wait_for_reading`).
`RobotLink` builds it in the loop's process (a `controller.plant.PlantFactory`) from a
URL that `parse_robot_url` parses ('udp://HOST:PORT' or 'tcp://HOST:PORT').
Units: mm, mm/s, mN, s; the time base of `t_s` is the loop's (step * period).
Why and how: docs/modules.md.
"""

from __future__ import annotations

import errno
import hmac
import random
import secrets
import select
import socket
import time
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from urllib.parse import urlsplit

import numpy as np

from controller.kinematics import HpsmKinematics
from controller.plant import PlantHealth, PlantReading
from controller.safety import SafetyLimits
from controller.scenario import Scenario
from server.robot import protocol as rp

TRANSPORTS = ("udp", "tcp")
HEARTBEAT_PERIOD_S = 0.1
# Pair again (a new HELLO) after this long without a valid STATE (s); the old pairing
# stays in use until the robot welcomes the new one.
REPAIR_AFTER_S = 0.1
# How many sent commands the plant remembers to turn an ack into an age.
_COMMAND_MEMORY = 256


@dataclass(frozen=True)
class RobotAddress:
    transport: str
    host: str
    port: int

    def __str__(self) -> str:
        host = f"[{self.host}]" if ":" in self.host else self.host
        return f"{self.transport}://{host}:{self.port}"


def parse_robot_url(url: str) -> RobotAddress:
    """'udp://HOST:PORT' or 'tcp://HOST:PORT'; ValueError naming the problem."""
    parts = urlsplit(url)
    if parts.scheme not in TRANSPORTS:
        raise ValueError(f"robot address {url!r} must start with udp:// or tcp://")
    try:
        port = parts.port
    except ValueError as exc:
        raise ValueError(f"robot address {url!r}: {exc}") from exc
    if not parts.hostname or port is None or not 1 <= port <= 65535:
        raise ValueError(f"robot address {url!r} must look like "
                         f"{parts.scheme}://HOST:PORT with a port in 1..65535")
    if parts.path not in ("", "/") or parts.query or parts.fragment:
        raise ValueError(f"robot address {url!r} must be only {parts.scheme}://HOST:PORT")
    return RobotAddress(parts.scheme, parts.hostname, port)


def resolve(address: RobotAddress) -> tuple[int, tuple]:
    """(address family, socket address) of HOST:PORT; ValueError if it does not resolve."""
    kind = socket.SOCK_DGRAM if address.transport == "udp" else socket.SOCK_STREAM
    try:
        infos = socket.getaddrinfo(address.host, address.port, type=kind)
    except socket.gaierror as exc:
        raise ValueError(f"robot address {address}: {exc.strerror}") from exc
    family, _, _, _, sockaddr = infos[0]
    return family, sockaddr


class _UdpLink:
    """A connected, non-blocking UDP socket: one datagram per packet."""

    def __init__(self, family: int, sockaddr: tuple) -> None:
        self.sock = socket.socket(family, socket.SOCK_DGRAM)
        self.sock.setblocking(False)
        self.sock.connect(sockaddr)
        self.send_errors = 0
        self.detail = ""

    @property
    def up(self) -> bool:
        return True  # no connection to lose: the traffic tells

    def poll(self, now_s: float) -> None:
        pass

    def receive(self) -> list[bytes]:
        packets: list[bytes] = []
        while True:
            try:
                packets.append(self.sock.recv(rp.MAX_PACKET_SIZE + 64))
            except BlockingIOError:
                return packets
            except OSError as exc:  # e.g. ECONNREFUSED: nobody listens at the robot's port
                self.detail = exc.strerror or str(exc)
                return packets

    def send(self, data: bytes) -> bool:
        try:
            self.sock.send(data)
        except OSError as exc:
            self.send_errors += 1
            self.detail = exc.strerror or str(exc)
            return False
        return True

    def fileno(self) -> int:
        return self.sock.fileno()

    def close(self) -> None:
        self.sock.close()


class _TcpLink:
    """A non-blocking TCP client that reconnects with a growing back-off."""

    MIN_BACKOFF_S = 0.05
    MAX_BACKOFF_S = 2.0
    MAX_PENDING_BYTES = 64 * 1024

    def __init__(self, family: int, sockaddr: tuple,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.family, self.sockaddr = family, sockaddr
        self.clock = clock  # the plant's: reconnects are scheduled on it
        self.sock: socket.socket | None = None
        self.connecting = False
        self.connected = False
        self.next_attempt_s = 0.0
        self.backoff_s = self.MIN_BACKOFF_S
        self.frames = rp.FrameReader()
        self.pending = bytearray()
        self.connects = 0
        self.send_errors = 0
        self.detail = "not connected yet"
        self.stream_errors = 0

    @property
    def up(self) -> bool:
        return self.connected

    def poll(self, now_s: float) -> None:
        if self.sock is None and now_s >= self.next_attempt_s:
            self._start_connect(now_s)
        if self.connecting and self.sock is not None:
            _, writable, _ = select.select([], [self.sock], [], 0)
            if writable:
                error = self.sock.getsockopt(socket.SOL_SOCKET, socket.SO_ERROR)
                if error:
                    self._drop(now_s, errno.errorcode.get(error, str(error)))
                else:
                    self.connecting, self.connected = False, True
                    self.connects += 1
                    self.backoff_s = self.MIN_BACKOFF_S
                    self.detail = "connected"

    def _start_connect(self, now_s: float) -> None:
        self.sock = socket.socket(self.family, socket.SOCK_STREAM)
        self.sock.setblocking(False)
        self.sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self.frames = rp.FrameReader()
        self.pending.clear()
        result = self.sock.connect_ex(self.sockaddr)
        if result in (0, errno.EINPROGRESS, errno.EWOULDBLOCK):
            self.connecting = True
            self.detail = "connecting"
        else:
            self._drop(now_s, errno.errorcode.get(result, str(result)))

    def _drop(self, now_s: float, why: str) -> None:
        if self.sock is not None:
            self.sock.close()
        self.sock = None
        self.connecting = self.connected = False
        self.detail = f"connection lost ({why}); retrying"
        self.next_attempt_s = now_s + self.backoff_s
        self.backoff_s = min(self.MAX_BACKOFF_S, self.backoff_s * 2)

    def receive(self) -> list[bytes]:
        packets: list[bytes] = []
        if not self.connected or self.sock is None:
            return packets
        while True:
            try:
                data = self.sock.recv(65536)
            except BlockingIOError:
                return packets
            except OSError as exc:
                self._drop(self.clock(), exc.strerror or str(exc))
                return packets
            if not data:
                self._drop(self.clock(), "closed by the robot")
                return packets
            try:
                packets.extend(self.frames.feed(data))
            except rp.PacketError:
                self.stream_errors += 1
                self._drop(self.clock(), "stream out of step")
                return packets

    def send(self, data: bytes) -> bool:
        if not self.connected or self.sock is None:
            return False
        self.pending += rp.frame(data)
        try:
            sent = self.sock.send(self.pending)
            del self.pending[:sent]
        except BlockingIOError:
            pass
        except OSError as exc:
            self.send_errors += 1
            self._drop(self.clock(), exc.strerror or str(exc))
            return False
        if len(self.pending) > self.MAX_PENDING_BYTES:  # the robot does not read
            self._drop(self.clock(), "the robot stopped reading")
            return False
        return True

    def fileno(self) -> int:
        return -1 if self.sock is None else self.sock.fileno()

    def close(self) -> None:
        if self.sock is not None:
            self.sock.close()
        self.sock = None
        self.connected = self.connecting = False


@dataclass(frozen=True)
class RobotLink:
    """The robot at `url` as the console loop's plant (a `PlantFactory`).

    key: the link's pre-shared key (kept out of repr); without one the link is the
    unauthenticated version 1, which `insecure` must ask for.
    """

    url: str
    key: bytes | None = field(default=None, repr=False)
    insecure: bool = False

    def __post_init__(self) -> None:
        parse_robot_url(self.url)
        if self.key is None and not self.insecure:
            raise ValueError("a robot link needs a key (or insecure)")

    @property
    def kind(self) -> str:
        return parse_robot_url(self.url).transport

    def build(self, scenario: Scenario) -> NetworkPlant:
        return NetworkPlant.for_scenario(self.url, scenario.step_s, scenario, key=self.key)


class NetworkPlant:
    """A robot at `url` ('udp://HOST:PORT' or 'tcp://HOST:PORT') stepped every
    period_s seconds. joint_lower_mm, joint_upper_mm: the robot model's range; limits:
    the supervisor's (bounds of a valid reading, the disconnect timeout).
    key: the pre-shared key (protocol version 2); None speaks the unauthenticated
    version 1 (--insecure-robot-link). clock: a monotonic clock in s (tests may pass
    their own). Raises ValueError for an address that does not parse or resolve."""

    def __init__(self, url: str, period_s: float, joint_lower_mm: np.ndarray,
                 joint_upper_mm: np.ndarray, limits: SafetyLimits | None = None, *,
                 key: bytes | None = None,
                 heartbeat_period_s: float = HEARTBEAT_PERIOD_S,
                 clock: Callable[[], float] = time.monotonic) -> None:
        if not period_s > 0:
            raise ValueError(f"period must be > 0 s, got {period_s}")
        self.address = parse_robot_url(url)
        self.kind = self.address.transport
        self.period_s = float(period_s)
        self.limits = SafetyLimits() if limits is None else limits
        self.q_lower_mm, self.q_upper_mm, self.force_range_mN = \
            self.limits.reading_bounds(joint_lower_mm, joint_upper_mm)
        self.heartbeat_period_s = heartbeat_period_s
        self.clock = clock
        family, sockaddr = resolve(self.address)
        self.link: _UdpLink | _TcpLink = _UdpLink(family, sockaddr) \
            if self.kind == "udp" else _TcpLink(family, sockaddr, clock)
        self.session = random.SystemRandom().getrandbits(32)
        self._sequence = 0
        self._start_s = clock()
        self._tick = 0
        self.enabled = False
        self._sent_at: OrderedDict[int, tuple[int, float]] = OrderedDict()  # tick, s
        self._robot = rp.SequenceTracker()
        self._newest: rp.State | None = None
        self._unread = False  # a valid STATE came since the last read()
        self._last_valid_s: float | None = None  # of a valid STATE
        self._last_heartbeat_s = -float("inf")
        self._keys = None if key is None else rp.LinkKeys(bytes(key))
        self._hello_nonce: bytes | None = None  # while pairing
        self._last_hello_s = -float("inf")
        self._paired_s = -float("inf")
        self._link_was_up = False
        self.pairings = 0
        self.stop_requested = False
        self.robot_period_s: float | None = None
        # Sequence of the last COMMAND handed to the socket (for tests and tools).
        self.last_command_sent: int | None = None
        self.received = 0
        self.sent = 0
        self.rejected = dict.fromkeys(rp.REJECT_REASONS, 0)

    @classmethod
    def for_scenario(cls, url: str, period_s: float, scenario: Scenario,
                     limits: SafetyLimits | None = None, *,
                     key: bytes | None = None) -> NetworkPlant:
        """A plant for the robot of `scenario` (its URDF's joint range and, unless
        given, its [safety] limits); key as for the constructor."""
        robot = HpsmKinematics(Path(scenario.urdf) if scenario.urdf else None)
        if limits is None:
            limits = SafetyLimits.from_scenario_raw(scenario.raw)
        return cls(url, period_s, robot.joint_lower_mm, robot.joint_upper_mm, limits,
                   key=key)

    # ---- the Plant interface ----------------------------------------------------------

    @property
    def step_index(self) -> int:
        return self._tick

    @property
    def t_s(self) -> float:
        return self._tick * self.period_s

    @property
    def authenticated(self) -> bool:
        """Speaks version 2 (a key), not the insecure version 1."""
        return self._keys is not None

    def read(self) -> PlantReading | None:
        now = self.poll()
        self._pair_if_needed(now)
        if (self._keys is None or self._keys.link is not None) and \
                now - self._last_heartbeat_s >= self.heartbeat_period_s:
            self._send(rp.Heartbeat(self.session, self._next_sequence(), self._time_us(now),
                                    round(self.period_s * 1e6)))
            self._last_heartbeat_s = now
        state = self._newest
        self._unread = False
        if state is None:
            return None
        age_periods, age_s = self._age(state, now)
        return PlantReading(
            q_mm=np.array(state.q_mm), tau_abc_mN=np.array(state.force_abc_mN),
            t_s=self.t_s, age_periods=age_periods, age_s=age_s, at_limit=state.at_limit,
            robot_fault=bool(state.flags & rp.STATE_FAULT))

    def set_enabled(self, enabled: bool) -> None:
        self.enabled = bool(enabled)

    def set_stop(self, latched: bool) -> None:
        """The console's e-stop: while latched, every command sets the robot's stop
        latch; once released, the next enabled commands clear it."""
        self.stop_requested = bool(latched)

    def command(self, qdot_mm_s: np.ndarray) -> np.ndarray:
        enabled = self.enabled and not self.stop_requested
        qdot = np.asarray(qdot_mm_s, dtype=float) if enabled else np.zeros(5)
        flags = rp.COMMAND_ENABLE if enabled else 0
        if self.stop_requested:
            flags |= rp.COMMAND_STOP
        elif enabled and self.robot_stop_latched:
            flags |= rp.COMMAND_RELEASE
        sequence = self._next_sequence()
        now = self.clock()
        if (self._keys is None or self._keys.link is not None) and \
                self._send(rp.Command(self.session, sequence, self._time_us(now),
                                      flags, tuple(float(v) for v in qdot),
                                      0 if self._newest is None else self._newest.sequence)):
            self.last_command_sent = sequence
        self._sent_at[sequence] = (self._tick, now)
        if len(self._sent_at) > _COMMAND_MEMORY:
            self._sent_at.popitem(last=False)
        self._tick += 1
        return np.zeros(5, dtype=bool) if self._newest is None else self._newest.at_limit

    def health(self) -> PlantHealth:
        connected = self.connected
        state = self._newest
        if connected:
            detail = f"connected to {self.address}"
            if state is not None and not state.flags & rp.STATE_ENABLED:
                detail += " (the robot holds"
                detail += ": watchdog)" if state.flags & rp.STATE_WATCHDOG else ")"
            if state is not None and state.flags & rp.STATE_REFUSED:
                detail += "; the robot refused a command above its joint-speed limit"
            if self.stop_requested:
                detail += "; e-stop acknowledged by the robot's stop latch" \
                    if self.robot_stop_latched else \
                    "; e-stop sent, not yet acknowledged by the robot"
            if self.robot_period_s is not None and not self._same_period:
                detail += (f"; the robot steps every {self.robot_period_s * 1000:g} ms, "
                           f"the loop every {self.period_s * 1000:g} ms")
        elif self._last_valid_s is None:
            detail = f"waiting for the robot at {self.address}"
            if self._keys is not None and self._keys.link is None and self.link.up:
                detail += " (pairing)"
            elif self.link.detail:
                detail += f" ({self.link.detail})"
        else:
            silent = self.clock() - self._last_valid_s
            detail = f"no valid data from {self.address} for {silent:.1f} s"
            if self.link.detail and not self.link.up:
                detail += f"; {self.link.detail}"
        counters = {"received": self.received, "sent": self.sent,
                    "rejected": dict(self.rejected), "missed": self._robot.missed,
                    "send_errors": self.link.send_errors, "pairings": self.pairings}
        if isinstance(self.link, _TcpLink):
            counters["connects"] = self.link.connects
        return PlantHealth(kind=self.kind, address=str(self.address), connected=connected,
                           robot_session=self._robot.session,
                           restarts=max(0, self._robot.sessions_seen - 1),
                           counters=counters, detail=detail,
                           authenticated=self.authenticated,
                           robot_stop_latched=None if state is None
                           else self.robot_stop_latched)

    def close(self) -> None:
        self.link.close()

    # ---- helpers -------------------------------------------------------------------------

    def poll(self) -> float:
        """Take in whatever has arrived (read() starts with this); returns the time."""
        now = self.clock()
        self.link.poll(now)
        if self._keys is not None and self._link_was_up and not self.link.up:
            self._keys = rp.LinkKeys(self._keys.pairing)  # a new connection pairs anew
            self._hello_nonce = None
        self._link_was_up = self.link.up
        for data in self.link.receive():
            self._take(data, now)
        return now

    @property
    def robot_stop_latched(self) -> bool:
        """The newest valid STATE reports the robot's stop latch set."""
        return self._newest is not None and bool(self._newest.flags & rp.STATE_STOP_LATCHED)

    def _pair_if_needed(self, now_s: float) -> None:
        """Version 2: send a HELLO (every heartbeat period, one nonce per attempt) while
        unpaired, or when no valid STATE came for REPAIR_AFTER_S since the pairing."""
        keys = self._keys
        if keys is None or not self.link.up:
            return
        heard_s = max(self._paired_s, self._last_valid_s or -float("inf"))
        if keys.link is not None and now_s - heard_s <= REPAIR_AFTER_S:
            return
        if self._hello_nonce is None:
            self._hello_nonce = secrets.token_bytes(rp.NONCE_BYTES)
        if now_s - self._last_hello_s >= self.heartbeat_period_s:
            self._send(rp.Hello(self.session, self._next_sequence(), self._hello_nonce),
                       keys.pairing)
            self._last_hello_s = now_s

    def _welcome(self, welcome: rp.Welcome, now_s: float) -> None:
        """The robot's answer to our HELLO: the pairing's link key from now on."""
        assert self._keys is not None
        if self._hello_nonce is None or \
                not hmac.compare_digest(welcome.console_nonce, self._hello_nonce):
            self._reject("out-of-order")  # a WELCOME to an earlier HELLO (or replayed)
            return
        self._keys = rp.LinkKeys(self._keys.pairing,
                                 rp.link_key(self._keys.pairing, self._hello_nonce,
                                             welcome.robot_nonce))
        self._hello_nonce = None
        self._robot.resync(welcome.session, welcome.sequence, rp.Welcome)
        self._paired_s = now_s
        self._last_heartbeat_s = -float("inf")
        self.pairings += 1

    @property
    def newest_state_sequence(self) -> int | None:
        """Sequence of the newest valid STATE taken in (for tests and tools)."""
        return None if self._newest is None else self._newest.sequence

    @property
    def connected(self) -> bool:
        """The link is up and something valid arrived within the disconnect timeout."""
        if not self.link.up or self._last_valid_s is None:
            return False
        return self.clock() - self._last_valid_s < self.limits.disconnect_timeout_s

    @property
    def _same_period(self) -> bool:
        """The robot's heartbeat says it steps at the loop's period."""
        return self.robot_period_s is not None and \
            abs(self.robot_period_s - self.period_s) <= 1e-6

    @property
    def paces(self) -> bool:
        """The robot's STATEs pace the loop (`ControlLoop`): the link is up and the
        robot steps at the loop's period. A robot of another period does not: the loop's
        period is the controller's time step."""
        return self.link.up and self._same_period

    def wait_for_reading(self, timeout_s: float) -> bool:
        """Block up to timeout_s (real time) until a valid STATE newer than the last
        `read()`'s is in, taking in whatever arrives meanwhile (as `poll`); True if one
        is. Packets of other kinds, or rejected ones, keep it waiting, never past
        timeout_s."""
        end_s = time.monotonic() + timeout_s
        while not self._unread and self.wait_for_data(max(0.0, end_s - time.monotonic())):
            self.poll()
            if time.monotonic() >= end_s:
                break
        return self._unread

    def wait_for_data(self, timeout_s: float) -> bool:
        """Block up to timeout_s until the socket has data."""
        fd = self.link.fileno()
        if fd < 0:
            return False
        readable, _, _ = select.select([fd], [], [], timeout_s)
        return bool(readable)

    def _next_sequence(self) -> int:
        self._sequence = (self._sequence + 1) & 0xFFFFFFFF
        return self._sequence

    def _time_us(self, now_s: float) -> int:
        return max(0, round((now_s - self._start_s) * 1e6))

    def _send(self, packet: rp.Packet, key: bytes | None = None) -> bool:
        """Send one packet: under `key`, else the link key (version 2), else version 1."""
        if key is None and self._keys is not None:
            key = self._keys.link
            assert key is not None, "no version 2 packet but HELLO before pairing"
        if not self.link.send(rp.encode(packet, key)):
            return False
        self.sent += 1
        return True

    def _reject(self, reason: str) -> None:
        self.rejected[reason] += 1

    def _take(self, data: bytes, now_s: float) -> None:
        """Decode and check one packet; keep it if it is valid and the newest."""
        try:
            packet = rp.decode(data, self._keys)
            if isinstance(packet, rp.Command | rp.Hello):
                raise rp.PacketError("malformed", "a robot does not send commands or "
                                                  "hellos")
            if isinstance(packet, rp.State):
                rp.check_state_ranges(packet, self.q_lower_mm, self.q_upper_mm,
                                      self.force_range_mN)
        except rp.PacketError as exc:
            self._reject(exc.reason)
            return
        if isinstance(packet, rp.Welcome):
            self._welcome(packet, now_s)
            return
        if self._keys is None and not self.connected and self._robot.session is not None:
            # Version 1 has no handshake: after a silence, the robot's next valid
            # packet starts the count over (its sequence moved on meanwhile).
            self._robot.resync(packet.session, packet.sequence, type(packet))
            refused = None
        else:
            refused = self._robot.check(packet.session, packet.sequence, type(packet))
        if refused is not None:
            self._reject(refused)
            return
        self.received += 1
        if isinstance(packet, rp.Heartbeat):
            self.robot_period_s = packet.period_us / 1e6
        else:  # only a valid STATE keeps the link up
            self._newest = packet
            self._last_valid_s = now_s
            self._unread = True

    def _age(self, state: rp.State, now_s: float) -> tuple[int, float]:
        """Periods between the newest command the robot had seen and the one about to
        be sent, and seconds since that command went out; unknown (more than we
        remember, or none yet) counts as very old."""
        sent = self._sent_at.get(state.ack)
        if sent is None:
            return _COMMAND_MEMORY, float("inf")
        return self._tick - 1 - sent[0], now_s - sent[1]
