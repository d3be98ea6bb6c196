"""``mrrctl record OUT.mcap [--robot NAME] [--duration S | --count N]``: record a robot's state,
command and diagnostics from the bus to MCAP (JSON messages and schemas, one channel per key), for
Foxglove, with the live view's channels (the deployments and the plant's topology followed as
``mrrctl view`` does: the layout deploy/foxglove/mrrctl.json opens the file). Stops after S seconds, after N bus messages
(state, command and diagnostics together), or on Ctrl-C; prints a JSON summary."""
from __future__ import annotations

import argparse
import json
import math
import sys
import threading
import time
from pathlib import Path
from types import SimpleNamespace

from services.bus import Mailbox, close_session, follow_deployments, follow_latest, open_session, stop_on_signals
from services.telemetry.recording import Recorder
from shared.core.errors import InputError
from shared.runtime.deployment import deployment_spec
from shared.wire.keys import robot_keys
from shared.wire.messages import DeploymentMsg, Diagnostics, JointState, Topology, TorqueCommand, decode


def add_parser(subparsers) -> None:
    p = subparsers.add_parser("record", help="record a robot's bus traffic to an MCAP file", description=__doc__)
    p.add_argument("out", type=Path, metavar="OUT.mcap", help="the MCAP file to write")
    p.add_argument("--robot", default="mrr", help="robot name (default mrr)")
    until = p.add_mutually_exclusive_group()
    until.add_argument("--duration", type=float, metavar="S", help="stop after S seconds")
    until.add_argument("--count", type=int, metavar="N", help="stop after N messages")
    p.add_argument("--zenoh", metavar="CONFIG", help="Zenoh JSON5 config (default: services.bus's)")


def check_arguments(args) -> None:
    if args.duration is not None and not (math.isfinite(args.duration) and args.duration > 0):
        raise InputError("--duration", f"must be a positive number of seconds, got {args.duration}")
    if args.count is not None and args.count < 1:
        raise InputError("--count", f"must be at least 1, got {args.count}")
    if args.out.suffix != ".mcap":
        raise InputError("OUT.mcap", f"{str(args.out)!r} must end in .mcap")
    if not args.out.parent.is_dir():
        raise InputError("OUT.mcap", f"directory {str(args.out.parent)!r} does not exist")


def run(args: argparse.Namespace) -> int:
    check_arguments(args)
    keys = robot_keys(args.robot)
    lock = threading.Lock()
    done = threading.Event()
    rejected = {"state": 0, "command": 0, "diagnostics": 0, "deployment": 0, "topology": 0}
    recorder = Recorder(args.out, args.robot)

    def listener(kind: str, cls, add):
        """``put(bytes)``: a message of ``kind`` decoded and recorded with ``add(msg, t)`` (refusals counted)."""
        def received(data: bytes) -> None:
            t = time.time()
            try:
                msg = decode(data, cls)
            except InputError:
                with lock:
                    rejected[kind] += 1
                return
            with lock:
                if done.is_set():
                    return
                add(msg, t)
                if args.count is not None and recorder.bus_messages >= args.count:
                    done.set()
        return received

    def topology(msg: Topology, t: float) -> None:
        if recorder.topology(msg, t):  # a query's answer repeats the publication
            print(f"mrrctl record: topology {msg.seq}", file=sys.stderr, flush=True)

    session = open_session(args.zenoh)

    def subscribe(key: str, kind: str, cls, add):
        put = listener(kind, cls, add)
        return session.declare_subscriber(key, lambda sample: put(sample.payload.to_bytes()))

    subscribers = [subscribe(keys.state, "state", JointState, recorder.state),
                   subscribe(keys.command, "command", TorqueCommand, recorder.command),
                   subscribe(keys.diagnostics, "diagnostics", Diagnostics, recorder.diagnostics)]
    deployments = Mailbox()
    subscribers += follow_deployments(session, keys, deployments)
    subscribers += follow_latest(session, keys.topology, keys.alive("plant"),
                                 SimpleNamespace(put=listener("topology", Topology, topology)))
    stop_on_signals(done)
    print(f"mrrctl record: {keys.root}/{{state,command,diagnostics}} -> {args.out}", file=sys.stderr, flush=True)
    deadline = math.inf if args.duration is None else time.monotonic() + args.duration
    deployed = None
    while not done.is_set() and time.monotonic() < deadline:
        data = deployments.take(min(0.2, max(deadline - time.monotonic(), 0.0)))
        if data is None:
            continue
        t = time.time()
        try:
            spec = deployment_spec(decode(data, DeploymentMsg))  # builds the model: outside the lock
        except InputError as e:
            print(f"mrrctl record: deployment refused: {e}", file=sys.stderr, flush=True)
            with lock:
                rejected["deployment"] += 1
            continue
        if spec.id != deployed:  # the current one comes both published and as a query answer
            with lock:
                recorder.deployment(spec, t)
            deployed = spec.id
            print(f"mrrctl record: deployment {spec.id}", file=sys.stderr, flush=True)
    for s in subscribers:
        s.undeclare()
    with lock:
        done.set()
        recorder.close()
    close_session(session)
    print(json.dumps({"out": str(args.out), "robot": args.robot, "counts": recorder.counts, "rejected": rejected}))
    return 0
