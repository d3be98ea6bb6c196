"""``mrrctl view --robot NAME [--port 8765]``: the live view in Foxglove (same as ``python -m services.view``):
a Foxglove WebSocket server with the robot's joint states, transforms, robot description,
diagnostics and topology (the pending one and the policy from config_api, --api); open
ws://localhost:8765 in Foxglove with the layout deploy/foxglove/mrrctl.json."""
from __future__ import annotations

import argparse

from services import view


def add_parser(subparsers) -> None:
    p = subparsers.add_parser("view", help="serve a robot's live view to Foxglove (WebSocket)", description=__doc__,
                              formatter_class=argparse.RawDescriptionHelpFormatter)
    view.add_arguments(p)


def run(args) -> int:
    return view.run(args)
