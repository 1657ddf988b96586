"""How many websocket clients a kind of connection takes at once.

`ConnectionSlots` counts the connections of one kind (the state stream, the 3D scene)
on the web server's event loop; one over its limit is refused (closed with 1013, "try
again later"), so that a flood of connections cannot make the server fan out to
thousands of clients. The e-stop is an HTTP request and takes no slot.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator


class ConnectionSlots:
    """At most `limit` connections of a kind at a time (one event loop, no lock)."""

    def __init__(self, limit: int, what: str) -> None:
        if limit < 1:
            raise ValueError(f"a connection limit must be at least 1, got {limit}")
        self.limit = limit
        self.what = what
        self.used = 0
        self.refused = 0

    @contextlib.contextmanager
    def held(self) -> Iterator[bool]:
        """Whether a slot was free (then it is held until the block ends)."""
        if self.used >= self.limit:
            self.refused += 1
            yield False
            return
        self.used += 1
        try:
            yield True
        finally:
            self.used -= 1

    def refusal(self) -> str:
        return f"too many {self.what} connections (at most {self.limit}); try again later"
