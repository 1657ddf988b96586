"""How many websocket clients a kind of connection takes at once.

`ConnectionSlots` counts the connections of one kind (the state stream, the 3D scene)
on the web server's event loop; one over its limit, or over its client address's
share, is refused (closed with 1013, "try again later"), so that a flood of
connections cannot make the server fan out to thousands of clients, nor one machine
on the network take every slot. The e-stop is an HTTP request and takes no slot.
"""

from __future__ import annotations

import collections
import contextlib
from collections.abc import Iterator

from server.web.auth import LOOPBACK

# One client address may hold this share of a kind's slots (loopback: all of them,
# since every local process has the same address).
PER_ADDRESS_SHARE = 4


class ConnectionSlots:
    """At most `limit` connections of a kind at a time, and `limit // PER_ADDRESS_SHARE`
    (at least 1) from one address other than loopback (one event loop, no lock). An
    address is `server.web.auth.client_address`'s (an IPv6 address by its /64)."""

    def __init__(self, limit: int, what: str) -> None:
        if limit < 1:
            raise ValueError(f"a connection limit must be at least 1, got {limit}")
        self.limit = limit
        self.what = what
        self.used = 0
        self.refused = 0
        self.by_address: collections.Counter[str] = collections.Counter()

    @property
    def per_address(self) -> int:
        return max(1, self.limit // PER_ADDRESS_SHARE)

    def _full(self, address: str | None) -> bool:
        if self.used >= self.limit:
            return True
        return address not in (None, LOOPBACK) and \
            self.by_address[address] >= self.per_address

    @contextlib.contextmanager
    def held(self, address: str | None = None) -> Iterator[bool]:
        """Whether a slot was free for a client at `address` (then it is held until the
        block ends)."""
        if self._full(address):
            self.refused += 1
            yield False
            return
        self.used += 1
        if address is not None:
            self.by_address[address] += 1
        try:
            yield True
        finally:
            self.used -= 1
            if address is not None:
                self.by_address[address] -= 1
                if not self.by_address[address]:
                    del self.by_address[address]

    def refusal(self) -> str:
        return (f"too many {self.what} connections (at most {self.limit}, "
                f"{self.per_address} from one address); try again later")
