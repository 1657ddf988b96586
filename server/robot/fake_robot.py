"""A fake robot: the digital twin served behind the robot protocol, with fault injection.

`FakeRobot` does what a robot driver does, on the twin (docs/robot-protocol.md): steps
it every period with the newest valid command, streams STATEs and heartbeats, and keeps
a watchdog, a stop latch and a joint-speed limit of its own. `Faults` (set any time, or
scheduled with `FaultEvent`s from motion start; `parse_fault`) act on what it sends:
loss, delay, garbage, nan_force, spike_mN (on the force's a axis), silent (a pulled
cable), robot_fault (the FAULT flag); and an eye rotation of the twin behind it.
`tick()` steps it exactly, `run()` / `start()` in real time. Why and how: docs/modules.md.
"""

from __future__ import annotations

import contextlib
import random
import secrets
import select
import socket
import threading
import time
from collections import OrderedDict, deque
from collections.abc import Callable
from dataclasses import dataclass, replace

import numpy as np

from controller.plant import TwinPlant
from controller.scenario import Scenario
from controller.simulation import Simulation
from server.robot import protocol as rp
from server.robot.link_timing import LinkTiming

# The driver's own limit on any joint's commanded speed (mm/s): above the console's
# default clamp (safety.max_joint_speed_mm_s, 20 mm/s), so that only a command the
# console would never send reaches it.
DEFAULT_MAX_JOINT_SPEED_MM_S = 25.0
# Console nonces of the pairings a console confirmed (it used their link key), newest
# last: a HELLO with one of them again is a replay, never a console's (a console draws
# a new nonce for every pairing once welcomed).
USED_NONCE_MEMORY = 4096

FAULT_KINDS = ("loss", "delay", "garbage", "nan-force", "spike", "silent", "robot-fault",
               "eye-rotation")


@dataclass
class Faults:
    """What the fake robot does wrong now (see the module docstring). Units: s, mN."""

    loss: float = 0.0
    delay_s: float = 0.0
    garbage: float = 0.0
    nan_force: bool = False
    spike_mN: float = 0.0
    silent: bool = False
    robot_fault: bool = False

    def clear(self) -> None:
        for name, value in vars(Faults()).items():
            setattr(self, name, value)


@dataclass(frozen=True)
class FaultEvent:
    """One scheduled fault: kind (FAULT_KINDS) with value, from start_s after motion
    start, for duration_s (None: for good). Values: loss/garbage a probability in
    [0, 1]; delay s; spike mN; eye-rotation rad (about the base y axis, ramped over
    duration_s, 0.5 s if none); the others take none."""

    kind: str
    value: float = 1.0
    start_s: float = 0.0
    duration_s: float | None = None

    def __post_init__(self) -> None:
        if self.kind not in FAULT_KINDS:
            raise ValueError(f"unknown fault {self.kind!r}; choose one of "
                             f"{', '.join(FAULT_KINDS)}")
        if not np.isfinite(self.value) or not np.isfinite(self.start_s) or self.start_s < 0:
            raise ValueError("a fault's value and start must be finite, start >= 0")
        if self.duration_s is not None and not self.duration_s > 0:
            raise ValueError(f"a fault's duration must be > 0 s, got {self.duration_s}")
        if self.kind in ("loss", "garbage") and not 0 <= self.value <= 1:
            raise ValueError(f"{self.kind} is a probability in [0, 1], got {self.value}")
        if self.kind == "delay" and self.value < 0:
            raise ValueError(f"delay must be >= 0 s, got {self.value}")


def parse_fault(text: str) -> FaultEvent:
    """'KIND[=VALUE][@START_S][+DURATION_S]', e.g. 'spike=2000@1+0.2', 'silent@2',
    'loss=1@1.5'. ValueError naming the problem."""
    spec, duration = text, None
    if "+" in spec:
        spec, duration_text = spec.rsplit("+", 1)
        duration = _number(duration_text, text)
    start = 0.0
    if "@" in spec:
        spec, start_text = spec.rsplit("@", 1)
        start = _number(start_text, text)
    kind, _, value_text = spec.partition("=")
    value = _number(value_text, text) if value_text else 1.0
    return FaultEvent(kind.strip(), value, start, duration)


def _number(text: str, whole: str) -> float:
    try:
        return float(text)
    except ValueError:
        raise ValueError(f"fault {whole!r}: {text!r} is not a number "
                         f"(KIND[=VALUE][@START_S][+DURATION_S])") from None


class FakeRobot:
    """The twin of `scenario` behind the protocol on HOST:PORT (port 0: a free one, see
    `port`). period_s: the robot's control period. Scripted eye rotations of the
    scenario are left out (inject them as faults); the sensor noise is the scenario's.
    key: the pre-shared key (protocol version 2); None speaks the unauthenticated
    version 1. max_joint_speed_mm_s: a command with any joint faster is refused.
    timing: told of every STATE handed over and every valid console packet taken in
    (the link's round trip, as `rcm-console bench --robot-link` measures it).
    """

    def __init__(self, scenario: Scenario, port: int = 0, *, host: str = "127.0.0.1",
                 transport: str = "udp", period_s: float = 0.01,
                 schedule: tuple[FaultEvent, ...] = (), command_timeout_periods: int = 3,
                 peer_timeout_s: float = 0.5, seed: int = 0, key: bytes | None = None,
                 max_joint_speed_mm_s: float = DEFAULT_MAX_JOINT_SPEED_MM_S,
                 timing: LinkTiming | None = None,
                 clock: Callable[[], float] = time.monotonic) -> None:
        if transport not in ("udp", "tcp"):
            raise ValueError(f"transport must be udp or tcp, got {transport!r}")
        if not 0.001 <= period_s <= 1.0:
            raise ValueError(f"period must be in [0.001, 1] s, got {period_s}")
        if not max_joint_speed_mm_s > 0:
            raise ValueError(f"the joint-speed limit must be > 0 mm/s, got "
                             f"{max_joint_speed_mm_s}")
        self.transport = transport
        self.period_s = float(period_s)
        self.sim = Simulation.from_scenario(replace(scenario, step_s=self.period_s,
                                                    events=()))
        self.twin = TwinPlant(self.sim)
        self.faults = Faults()
        self.schedule = tuple(schedule)
        self.command_timeout_periods = command_timeout_periods
        self.peer_timeout_s = peer_timeout_s
        self.clock = clock
        self.timing = timing
        self.random = random.Random(seed)
        self.session = random.SystemRandom().getrandbits(32)
        self._sequence = 0
        self._start_s = clock()
        self._motion_start_s: float | None = None
        self._applied: set[int] = set()
        self._ended: set[int] = set()
        self._console = rp.SequenceTracker()
        self._keys = None if key is None else rp.LinkKeys(bytes(key))
        self._hello_nonce: bytes | None = None  # the console nonce of the pairing
        self._welcome: bytes = b""  # its WELCOME, sent again to a repeated HELLO
        self._confirmed = False  # the console of the pairing has used its link key
        self._used_nonces: OrderedDict[bytes, None] = OrderedDict()
        self.pairings = 0
        self.max_joint_speed_mm_s = float(max_joint_speed_mm_s)
        self.stop_latched = False
        self._refused = False
        self._command: rp.Command | None = None
        self._command_age_ticks = 0
        self._peer: tuple | None = None
        self._peer_heard_s = -float("inf")
        self._last_heartbeat_s = -float("inf")
        # Held back by the delay fault: (release time, bytes, for a STATE whether it is
        # clean and its sequence; None, 0 for a heartbeat).
        self._delayed: deque[tuple[float, bytes, bool | None, int]] = deque()
        self._at_limit = np.zeros(5, dtype=bool)
        self.ticks = 0
        self.rejected = dict.fromkeys(rp.REJECT_REASONS, 0)
        self.states_sent = 0
        # Sequence of the newest STATE sent as it was sampled (not garbled, no NaN).
        self.last_clean_state: int | None = None
        family = socket.AF_INET6 if ":" in host else socket.AF_INET
        if transport == "udp":
            self.sock = socket.socket(family, socket.SOCK_DGRAM)
        else:
            self.sock = socket.socket(family, socket.SOCK_STREAM)
            self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            self.sock.bind((host, port))
        except OSError:
            self.sock.close()
            raise
        if transport == "tcp":
            self.sock.listen(1)
        self.sock.setblocking(False)
        self.host = host
        self.port = int(self.sock.getsockname()[1])
        self._client: socket.socket | None = None
        self._frames = rp.FrameReader()
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()

    @property
    def url(self) -> str:
        return f"{self.transport}://{self.host}:{self.port}"

    @property
    def moving(self) -> bool:
        """The newest command is fresh and enabled, and the stop latch is clear (the
        joints follow it)."""
        return self._command is not None and self._command.enabled and \
            not self.stop_latched and \
            self._command_age_ticks <= self.command_timeout_periods

    # ---- one robot period --------------------------------------------------------------

    def tick(self) -> None:
        """Take in what arrived, step the twin one period with the newest command, send
        this period's STATE (and a heartbeat when due)."""
        now = self.clock()
        self._apply_schedule(now)
        self._receive(now)
        self._command_age_ticks += 1
        moving = self.moving
        if moving and self._motion_start_s is None:
            self._motion_start_s = now
        reading = self.twin.read()
        force = np.array(reading.tau_abc_mN, dtype=float)
        if self.faults.spike_mN:
            force[0] += self.faults.spike_mN
        if self.faults.nan_force:
            force[:] = np.nan
        flags = rp.at_limit_flags(self._at_limit)
        flags |= rp.STATE_ENABLED if moving else rp.STATE_WATCHDOG
        if self.faults.robot_fault:
            flags |= rp.STATE_FAULT
        if self.stop_latched:
            flags |= rp.STATE_STOP_LATCHED
        if self._refused:
            flags |= rp.STATE_REFUSED
        state = rp.State(self.session, self._next_sequence(), self._time_us(now),
                         0 if self._command is None else self._command.sequence, flags,
                         tuple(float(v) for v in reading.q_mm),
                         tuple(float(v) for v in force))
        if self.timing is not None:  # handed over now (a delay fault holds it after)
            self.timing.state_sent(state.sequence, self.clock())
        self._send_state(self._encode(state), now, clean=not self.faults.nan_force,
                         sequence=state.sequence)
        if now - self._last_heartbeat_s >= 0.1:
            heartbeat = self._encode(rp.Heartbeat(self.session, self._next_sequence(),
                                                  self._time_us(now),
                                                  round(self.period_s * 1e6)))
            if self.faults.delay_s > 0:  # a slow link delays everything
                self._delayed.append((now + self.faults.delay_s, heartbeat, None, 0))
            else:
                self._send(heartbeat)
            self._last_heartbeat_s = now
        self._flush_delayed(now)
        # A TCP send that failed above has dropped the console, and its command with it.
        command = self._command
        hold = not moving or self.faults.robot_fault or command is None
        qdot = np.zeros(5) if hold else np.array(command.qdot_mm_s)  # type: ignore[union-attr]
        self._at_limit = self.twin.command(qdot)
        self.ticks += 1

    def _apply_schedule(self, now: float) -> None:
        if self._motion_start_s is None:
            return
        elapsed = now - self._motion_start_s
        for i, event in enumerate(self.schedule):
            if i not in self._applied and elapsed >= event.start_s:
                self._applied.add(i)
                self.inject(event.kind, event.value, event.duration_s)
            if event.duration_s is not None and i not in self._ended and \
                    elapsed >= event.start_s + event.duration_s:
                self._ended.add(i)
                self.clear(event.kind)

    def inject(self, kind: str, value: float = 1.0, duration_s: float | None = None) -> None:
        """Start one fault now (see FaultEvent for kinds and values)."""
        FaultEvent(kind, value, 0.0, duration_s)  # validates
        faults = self.faults
        if kind == "loss":
            faults.loss = value
        elif kind == "delay":
            faults.delay_s = value
        elif kind == "garbage":
            faults.garbage = value
        elif kind == "nan-force":
            faults.nan_force = True
        elif kind == "spike":
            faults.spike_mN = value
        elif kind == "silent":
            faults.silent = True
            self._drop_client()
        elif kind == "robot-fault":
            faults.robot_fault = True
        elif kind == "eye-rotation":
            self.sim.rotate_eye(value, (0.0, 1.0, 0.0), duration_s or 0.5)

    def clear(self, kind: str) -> None:
        """End one fault (an eye rotation stays where it went)."""
        default = Faults()
        attribute = {"loss": "loss", "delay": "delay_s", "garbage": "garbage",
                     "nan-force": "nan_force", "spike": "spike_mN", "silent": "silent",
                     "robot-fault": "robot_fault"}.get(kind)
        if attribute is not None:
            setattr(self.faults, attribute, getattr(default, attribute))

    # ---- I/O ---------------------------------------------------------------------------

    def _receive(self, now: float) -> None:
        if self.transport == "tcp":
            self._accept(now)
        for data, peer in self._incoming():
            if self.faults.silent:
                continue
            try:
                packet = rp.decode(data, self._keys)
                if isinstance(packet, rp.State | rp.Welcome):
                    raise rp.PacketError("malformed", "a console does not send states "
                                                      "or welcomes")
            except rp.PacketError as exc:
                self.rejected[exc.reason] += 1
                continue
            if isinstance(packet, rp.Hello):
                if self.timing is not None:  # it takes a number of the console's sequence
                    self.timing.received(packet.sequence, None, now)
                self._hello(packet, peer, now)
                continue
            alive = self.console_alive(now)
            if alive and self.transport == "udp" and peer != self._peer:
                self.rejected["busy"] += 1  # not the console this robot serves
                continue
            if self._keys is None and not alive and self._console.session is not None:
                # Version 1 has no handshake: after a silence, the next valid packet
                # starts the count over.
                self._console.resync(packet.session, packet.sequence, type(packet))
                refused = None
            else:
                refused = self._console.check(packet.session, packet.sequence,
                                              type(packet))
            if refused is not None:
                self.rejected[refused] += 1
                continue
            if self._keys is not None and not self._confirmed:
                self._confirmed = True  # the console has the pairing's link key
                self.pairings += 1
                if self._hello_nonce is not None:
                    self._used_nonces[self._hello_nonce] = None
                    if len(self._used_nonces) > USED_NONCE_MEMORY:
                        self._used_nonces.popitem(last=False)
            self._peer, self._peer_heard_s = peer, now
            if self.timing is not None:
                self.timing.received(packet.sequence, packet.ack if isinstance(
                    packet, rp.Command) else None, now)
            if isinstance(packet, rp.Command):
                self._take_command(packet)

    def console_alive(self, now: float) -> bool:
        """A console to serve: paired (version 2) and heard from within peer_timeout_s."""
        peer = self._peer if self.transport == "udp" else self._client
        paired = self._keys is None or self._confirmed
        return peer is not None and paired and now - self._peer_heard_s <= self.peer_timeout_s

    def _hello(self, hello: rp.Hello, peer: tuple | None, now: float) -> None:
        """A console asks to pair: refused while the paired console is alive or the
        robot still moves; else the same HELLO again gets the same WELCOME, and a new
        one a new pairing."""
        assert self._keys is not None
        if self.console_alive(now) or self.moving:
            self.rejected["busy"] += 1
            return
        if self._hello_nonce is not None and hello.console_nonce == self._hello_nonce:
            self._send_to(self._welcome, peer)
            return
        if hello.console_nonce in self._used_nonces:
            # A HELLO of an earlier pairing, replayed: answered, it would unpair the
            # console pairing now, again at every replay, by anyone without the key.
            self.rejected["out-of-order"] += 1
            return
        robot_nonce = secrets.token_bytes(rp.NONCE_BYTES)
        self._keys = rp.LinkKeys(self._keys.pairing,
                                 rp.link_key(self._keys.pairing, hello.console_nonce,
                                             robot_nonce))
        self._hello_nonce, self._confirmed = hello.console_nonce, False
        self._console = rp.SequenceTracker()
        self._command = None
        self._peer = peer
        self._welcome = rp.encode(rp.Welcome(self.session, self._next_sequence(),
                                             hello.console_nonce, robot_nonce),
                                  self._keys.pairing)
        self._send_to(self._welcome, peer)

    def _take_command(self, command: rp.Command) -> None:
        """Apply the stop latch's bits; refuse (hold for) a command above the speed
        limit: it can only come from a faulty console, and moving slower in its
        direction would still be its motion."""
        if command.flags & rp.COMMAND_STOP:
            self.stop_latched = True
        elif command.flags & rp.COMMAND_RELEASE:
            self.stop_latched = False
        self._refused = command.enabled and \
            max(abs(v) for v in command.qdot_mm_s) > self.max_joint_speed_mm_s
        if self._refused:
            self.rejected["over-speed"] += 1
            command = replace(command, flags=command.flags & ~rp.COMMAND_ENABLE,
                              qdot_mm_s=(0.0,) * 5)
        self._command = command
        self._command_age_ticks = 0

    def _incoming(self) -> list[tuple[bytes, tuple | None]]:
        packets: list[tuple[bytes, tuple | None]] = []
        if self.transport == "udp":
            while True:
                try:
                    data, peer = self.sock.recvfrom(rp.MAX_PACKET_SIZE + 64)
                except (BlockingIOError, OSError):
                    return packets
                packets.append((data, peer))
        if self._client is None:
            return packets
        while True:
            try:
                data = self._client.recv(65536)
            except BlockingIOError:
                return packets
            except OSError:
                self._drop_client()
                return packets
            if not data:
                self._drop_client()
                return packets
            try:
                packets.extend((p, None) for p in self._frames.feed(data))
            except rp.PacketError:
                self.rejected["malformed"] += 1
                self._drop_client()
                return packets

    def _accept(self, now: float) -> None:
        try:
            client, _ = self.sock.accept()
        except (BlockingIOError, OSError):
            return
        if self.faults.silent:
            client.close()
            return
        if self.console_alive(now):  # the paired console stays; this one goes
            client.close()
            self.rejected["busy"] += 1
            return
        self._drop_client()  # a new console replaces one that has gone quiet
        client.setblocking(False)
        client.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self._client, self._frames = client, rp.FrameReader()
        self._console = rp.SequenceTracker()
        self._hello_nonce, self._confirmed = None, False

    def _drop_client(self) -> None:
        if self._client is not None:
            with contextlib.suppress(OSError):
                self._client.close()
        self._client = None
        self._command = None

    def _send_state(self, data: bytes, now: float, clean: bool, sequence: int) -> None:
        faults = self.faults
        if faults.loss and self.random.random() < faults.loss:
            return
        if faults.garbage and self.random.random() < faults.garbage:
            data, clean = self.random.randbytes(len(data)), False
        if faults.delay_s > 0:
            self._delayed.append((now + faults.delay_s, data, clean, sequence))
            return
        self._send_counted(data, clean, sequence)

    def _flush_delayed(self, now: float) -> None:
        while self._delayed and self._delayed[0][0] <= now:
            _, data, clean, sequence = self._delayed.popleft()
            if clean is None:
                self._send(data)
            else:
                self._send_counted(data, clean, sequence)

    def _send_counted(self, data: bytes, clean: bool, sequence: int) -> None:
        if not self._send(data):
            return
        self.states_sent += 1
        if clean:
            self.last_clean_state = sequence

    def _encode(self, packet: rp.Packet) -> bytes:
        """Version 2 under the link key (empty before a pairing), or version 1."""
        if self._keys is None:
            return rp.encode(packet)
        return b"" if self._keys.link is None else rp.encode(packet, self._keys.link)

    def _send(self, data: bytes) -> bool:
        """Send to the console, if there is one to send to; True if handed over."""
        if not data or not self.console_alive(self.clock()):
            return False
        return self._send_to(data, self._peer)

    def _send_to(self, data: bytes, peer: tuple | None) -> bool:
        """Send to this UDP peer (over TCP, to the client); True if handed over."""
        if self.faults.silent:
            return False
        if self.transport == "udp":
            if peer is None:
                return False
            try:
                self.sock.sendto(data, peer)
            except OSError:
                return False
            return True
        if self._client is None:
            return False
        try:
            self._client.sendall(rp.frame(data))
        except (BlockingIOError, OSError):
            self._drop_client()
            return False
        return True

    def _next_sequence(self) -> int:
        self._sequence = (self._sequence + 1) & 0xFFFFFFFF
        return self._sequence

    def _time_us(self, now: float) -> int:
        return max(0, round((now - self._start_s) * 1e6))

    def poll(self) -> None:
        """Take in whatever has arrived (tick() starts with this)."""
        self._receive(self.clock())

    @property
    def has_console(self) -> bool:
        """A console to hear from: a UDP peer or a TCP client, paired (version 2), and
        not silent."""
        peer = self._peer if self.transport == "udp" else self._client
        paired = self._keys is None or self._confirmed
        return peer is not None and paired and not self.faults.silent

    @property
    def newest_command_sequence(self) -> int | None:
        return None if self._command is None else self._command.sequence

    def wait_for_data(self, timeout_s: float) -> bool:
        """Block up to timeout_s until a packet (or, over TCP, a connection) is waiting
        (`run` waits so between ticks; tick-by-tick tests too)."""
        sock = self._client if self._client is not None else self.sock
        readable, _, _ = select.select([sock], [], [], timeout_s)
        return bool(readable)

    # ---- real time ---------------------------------------------------------------------

    def run(self, stop: threading.Event | None = None) -> None:
        """Tick every period (absolute deadlines) until `stop` is set; between ticks,
        take packets in as they arrive (as a driver's receiving thread would), so that a
        command counts from its arrival, not from the next tick."""
        stop = self._stop if stop is None else stop
        deadline = time.monotonic()
        while not stop.is_set():
            self.tick()
            deadline += self.period_s
            if deadline <= time.monotonic():
                # late: skip the deadlines already missed rather than burst
                deadline = time.monotonic()
                continue
            while (delay := deadline - time.monotonic()) > 0 and not stop.is_set():
                if self.wait_for_data(delay):
                    self.poll()

    def start(self) -> None:
        """Run on a thread of its own (stop with `close()`)."""
        self._stop.clear()
        self._thread = threading.Thread(target=self.run, name="fake-robot", daemon=True)
        self._thread.start()

    def close(self) -> None:
        """Stop the thread (if any) and close the sockets: the robot is gone."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(2.0)
            self._thread = None
        self._drop_client()
        self.sock.close()
