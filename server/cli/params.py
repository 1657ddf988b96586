"""`rcm-console params`: the tunable controller parameters, as the README lists them."""

from __future__ import annotations

import argparse
import json
from dataclasses import asdict

from controller.params import PARAMS, ControllerParams


def register(subparsers: argparse._SubParsersAction) -> None:
    params = subparsers.add_parser(
        "params", help="list the controller parameters: unit, range, default, meaning")
    params.add_argument("--json", action="store_true", help="print one JSON object")
    params.set_defaults(handler=_params)


def params_table() -> str:
    """PARAMS as a markdown table (the README's, checked by a test)."""
    defaults = ControllerParams()
    rows = ["| parameter | unit | range | default | meaning |",
            "| --- | --- | --- | --- | --- |"]
    for name, bounds in PARAMS.items():
        allowed = (", ".join(f"`{c}`" for c in bounds.choices) if bounds.choices
                   else bounds.range_text())
        meaning = bounds.meaning.replace("|", "\\|")
        rows.append(f"| `{name}` | {bounds.unit} | {allowed} | "
                    f"`{getattr(defaults, name)}` | {meaning} |")
    return "\n".join(rows)


def _params(args: argparse.Namespace) -> int:
    if args.json:
        defaults = ControllerParams().to_dict()
        print(json.dumps({name: {**asdict(bounds), "default": defaults[name]}
                          for name, bounds in PARAMS.items()}, indent=2))
    else:
        print(params_table())
    return 0
