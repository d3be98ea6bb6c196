"""``mrrctl resume [--robot NAME] [--reason TEXT]``: take a plant out of its safe stop (operator resume)."""
from __future__ import annotations

import time

from services.bus import close_session, open_session, wait_alive
from shared.wire.keys import robot_keys
from shared.wire.messages import ResumeRequest, encode

ALIVE_TIMEOUT_S = 5.0
REPEATS = 3  # the request is idempotent: sent a few times in case the first sample races the routing


def add_parser(subparsers) -> None:
    p = subparsers.add_parser("resume", help="take a plant out of its safe stop",
                              description="Publish a ResumeRequest on mrrctl/<robot>/resume: a plant in its safe "
                                          "stop (command watchdog) waits for commands again.")
    p.add_argument("--robot", default="mrr", help="robot name (default mrr)")
    p.add_argument("--reason", default="operator", help="logged by the plant")
    p.add_argument("--zenoh", metavar="CONFIG", help="Zenoh JSON5 config (path or deploy/zenoh name)")


def run(args) -> int:
    keys = robot_keys(args.robot)
    payload = encode(ResumeRequest(args.reason))
    session = open_session(args.zenoh)
    try:
        if not wait_alive(session, keys.alive("plant"), ALIVE_TIMEOUT_S):
            print(f"mrrctl resume: no plant of robot {args.robot!r} on the bus", flush=True)
            return 1
        for _ in range(REPEATS):
            session.put(keys.resume, payload)
            time.sleep(0.05)
    finally:
        close_session(session)
    print(f"resume requested for robot {args.robot!r}", flush=True)
    return 0
