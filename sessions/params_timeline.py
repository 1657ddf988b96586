"""The controller parameters in force at each sample of a recorded session (the replay's
beta lines, the comparison page's), from its metadata and its "params" and "strategy"
events."""

from __future__ import annotations

import bisect
from collections.abc import Sequence
from typing import Any


class ParamsTimeline:
    """The controller parameters in force at each recorded sample: the metadata's,
    changed by the "params" and "strategy" events in recorded order (kept as the
    points where they change). event_positions[k]: how many samples were recorded
    before events[k] (it applies from that sample on)."""

    def __init__(self, metadata: dict[str, Any], events: Sequence[dict[str, Any]],
                 event_positions: Sequence[int]) -> None:
        params = dict(metadata.get("params") or {})
        self._starts = [0]
        self._params = [params]
        for event, position in zip(events, event_positions, strict=True):
            data = event.get("data") or {}
            if event.get("kind") == "params":
                if isinstance(data.get("params"), dict):
                    params = dict(data["params"])
                else:
                    changes = data.get("changes") if isinstance(data.get("changes"), dict) \
                        else {k: v for k, v in data.items() if k != "source"}
                    params = {**params, **changes}
            elif event.get("kind") == "strategy" and "strategy" in data:
                params = {**params, "strategy": data["strategy"]}
            else:
                continue
            if self._starts[-1] == position:
                self._params[-1] = params
            else:
                self._starts.append(position)
                self._params.append(params)

    def __getitem__(self, index: int) -> dict[str, Any]:
        return self._params[bisect.bisect_right(self._starts, index) - 1]
