"""The robot link's pre-shared key: where it comes from and what is refused.

Both sides of the robot link (`serve --robot`, `fake-robot`) authenticate every packet
with this key (docs/robot-protocol.md, version 2). It comes from `--robot-key-file PATH`
or the RCM_ROBOT_KEY environment variable, never from the command line, and it is never
printed: `RobotKey`'s repr hides it.
"""

from __future__ import annotations

import argparse
import os
import stat
import sys
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path

KEY_ENV = "RCM_ROBOT_KEY"
MIN_KEY_BYTES = 16
MAX_KEY_BYTES = 4096


class RobotKeyError(ValueError):
    """An unusable key (the message says why; it never holds the key)."""


@dataclass(frozen=True)
class RobotKey:
    """secret: the key's bytes (surrounding whitespace stripped); source: where it came
    from, for messages."""

    secret: bytes = field(repr=False)
    source: str

    def __post_init__(self) -> None:
        if len(self.secret) < MIN_KEY_BYTES:
            raise RobotKeyError(f"the robot key from {self.source} has {len(self.secret)} "
                                f"bytes; it needs at least {MIN_KEY_BYTES} (e.g. "
                                f"`openssl rand -hex 32`)")
        if len(self.secret) > MAX_KEY_BYTES:
            raise RobotKeyError(f"the robot key from {self.source} is longer than "
                                f"{MAX_KEY_BYTES} bytes: is it the right file?")


def read_key_file(path: Path) -> RobotKey:
    """The key in `path`: a regular file that only its owner may read or write (like an
    SSH private key: whoever reads it can move the robot, whoever writes it can lock the
    console out). RobotKeyError naming the problem."""
    source = f"key file {path}"
    try:
        info = os.stat(path)
    except OSError as exc:
        raise RobotKeyError(f"cannot read the robot {source}: {exc.strerror}") from None
    if not stat.S_ISREG(info.st_mode):
        raise RobotKeyError(f"the robot {source} is not a regular file")
    if info.st_mode & 0o077:
        raise RobotKeyError(f"the robot {source} is accessible to other users (mode "
                            f"{stat.S_IMODE(info.st_mode):04o}); run `chmod 600 {path}`")
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise RobotKeyError(f"cannot read the robot {source}: {exc.strerror}") from None
    return RobotKey(data.strip(), source)


def key_from_options(path: Path | None, environ: Mapping[str, str]) -> RobotKey | None:
    """The key from `--robot-key-file`, else from RCM_ROBOT_KEY; None if neither is set
    (an empty variable counts as not set). RobotKeyError for an unusable key."""
    if path is not None:
        return read_key_file(path)
    text = environ.get(KEY_ENV, "")
    if not text:
        return None
    return RobotKey(text.strip().encode(), f"${KEY_ENV}")


INSECURE_WARNING = ("WARNING: --insecure-robot-link: the robot link (protocol version 1) "
                    "is not authenticated; anyone who can send packets to it can forge "
                    "states or commands. Use it only on a cable you own.")


def add_link_arguments(parser: argparse.ArgumentParser) -> None:
    """--robot-key-file and --insecure-robot-link (`serve` and `fake-robot`)."""
    parser.add_argument("--robot-key-file", type=Path, default=None, metavar="PATH",
                        help=f"the robot link's pre-shared key (at least {MIN_KEY_BYTES} "
                             f"bytes, a file only its owner may read: chmod 600); or set "
                             f"{KEY_ENV}. Both sides need the same key")
    parser.add_argument("--insecure-robot-link", action="store_true",
                        help="speak the unauthenticated protocol version 1 instead (no "
                             "key): anyone on the network can forge packets")


def link_key_from_args(args: argparse.Namespace, environ: Mapping[str, str]) -> bytes | None:
    """The key the robot link runs with (None: --insecure-robot-link, after printing
    the warning on stderr). RobotKeyError with one line to show otherwise."""
    key = key_from_options(args.robot_key_file, environ)
    if key is not None and args.insecure_robot_link:
        raise RobotKeyError("--insecure-robot-link and a robot key exclude each other: "
                            f"drop the flag, or the key ({key.source})")
    if key is not None:
        return key.secret
    if not args.insecure_robot_link:
        raise RobotKeyError(f"the robot link needs a pre-shared key: put at least "
                            f"{MIN_KEY_BYTES} random bytes in a file only you can read "
                            f"(`openssl rand -hex 32 > robot.key && chmod 600 robot.key`) "
                            f"and pass --robot-key-file robot.key (or set {KEY_ENV}) on "
                            f"both sides; --insecure-robot-link runs without one")
    print(INSECURE_WARNING, file=sys.stderr, flush=True)
    return None
