"""``mrrctl plant --robot NAME``: the simulated plant service (same as ``python -m services.plant_sim``);
``mrrctl plant reconfigure --robot NAME MODULE...``: swap a running simulated plant's chain."""
from __future__ import annotations

import queue
import time

import zenoh

from services.bus import Mailbox, close_session, fetch_into, open_session, wait_alive, wait_matching
from services.plant_sim import loop
from shared.core.errors import InputError
from shared.model.assembly import assembly_from_dict
from shared.model.robot import build_model
from shared.wire.keys import robot_keys
from shared.wire.messages import ReconfigureRequest, Topology, decode, encode

ALIVE_TIMEOUT_S = 5.0


class _RobotOptional:
    """``loop.add_arguments`` on a parser, with its --robot optional there: ``reconfigure`` takes its own."""

    def __init__(self, parser):
        self._parser = parser

    def add_argument(self, *names, **kw):
        if "--robot" in names:
            kw["required"] = False
        return self._parser.add_argument(*names, **kw)


def add_parser(subparsers) -> None:
    p = subparsers.add_parser("plant", help="run the simulated robot on the bus, or reconfigure it",
                              description=loop.__doc__.splitlines()[0])
    loop.add_arguments(_RobotOptional(p))
    actions = p.add_subparsers(dest="plant_action")
    r = actions.add_parser("reconfigure", help="swap the simulated robot's chain (it stops safely first)",
                           description="Publish a ReconfigureRequest on mrrctl/<robot>/reconfigure: the simulated "
                                       "plant stops safely, swaps to the new chain and publishes its topology; it "
                                       "waits in its safe state until a deployment for the chain arrives. The chain "
                                       "is built here first (exit 2 naming the module at fault). Exit 0 once the "
                                       "new topology is on the bus (or the robot runs this chain already), 1 if "
                                       "it is not within --timeout.")
    r.add_argument("--robot", required=True, help="robot name: keys mrrctl/<robot>/...")
    r.add_argument("modules", nargs="+", metavar="MODULE", help="module IDs of the new chain, base first")
    r.add_argument("--library", default="", help="the modules' library (default: the running chain's)")
    r.add_argument("--timeout", type=float, default=10.0, metavar="S",
                   help="wait this long for the new topology (default 10)")
    r.add_argument("--zenoh", metavar="CONFIG", help="Zenoh JSON5 config (path or deploy/zenoh name)")


def run(args) -> int:
    if args.plant_action == "reconfigure":
        return reconfigure(args)
    if args.robot is None:
        raise InputError("--robot", "required: the robot name (keys mrrctl/<robot>/...)")
    return loop.run(args)


def _running_chain(session, keys) -> Topology | None:
    """The topology the plant answers a query with (None: none, or not in time)."""
    box = Mailbox()
    fetch_into(session, keys.topology, box, ALIVE_TIMEOUT_S)
    data = box.take(ALIVE_TIMEOUT_S)
    return None if data is None else decode(data, Topology)


def reconfigure(args) -> int:
    keys = robot_keys(args.robot)
    payload = encode(ReconfigureRequest(list(args.modules), args.library))
    decode(payload, ReconfigureRequest)  # bad input fails here, naming the field, before anything is sent
    session = open_session(args.zenoh)
    topologies: queue.Queue = queue.Queue()
    sub = session.declare_subscriber(keys.topology, lambda sample: topologies.put(sample.payload.to_bytes()))
    pub = session.declare_publisher(keys.reconfigure, reliability=zenoh.Reliability.RELIABLE)
    try:
        # the plant's token, then its subscriber known to this new session: else the request is lost
        if not (wait_alive(session, keys.alive("plant"), ALIVE_TIMEOUT_S) and wait_matching(pub, ALIVE_TIMEOUT_S)):
            print(f"mrrctl plant reconfigure: no simulated plant of robot {args.robot!r} on the bus", flush=True)
            return 1
        running = _running_chain(session, keys)
        if running is not None:  # checked here first, so that the error names the module at fault
            library = args.library or running.library
            if (library, list(args.modules)) == (running.library, running.modules):
                print(f"robot {args.robot!r} runs this chain already: topology {running.seq}", flush=True)
                return 0
            build_model(assembly_from_dict({"name": "reconfigure", "library": library, "modules": list(args.modules)}))
        pub.put(payload)
        deadline = time.monotonic() + args.timeout
        while (left := deadline - time.monotonic()) > 0:
            try:
                topology = decode(topologies.get(timeout=left), Topology)
            except queue.Empty:
                break
            except InputError:
                continue
            if topology.modules == list(args.modules) and args.library in ("", topology.library):
                print(f"robot {args.robot!r} reconfigured: topology {topology.seq} {topology.library} "
                      f"{topology.modules}", flush=True)
                return 0
    finally:
        close_session(session, sub, pub)
    print(f"mrrctl plant reconfigure: no topology {list(args.modules)} from robot {args.robot!r} within "
          f"{args.timeout:g} s: the plant refused it (see its log) or is not a simulated one", flush=True)
    return 1
