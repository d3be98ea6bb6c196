"""``python -m services.config_api --robot NAME [--host 127.0.0.1] [--port 8000] [--db PATH] [--zenoh CONFIG]
[--max-joints N] [--topology-policy auto|confirm|off]``"""
from __future__ import annotations

import argparse
import os

import uvicorn

from services.bus import end_process, service_main
from shared.control.feasibility import MAX_JOINTS
from shared.core.errors import InputError
from shared.model.topology import DEFAULT_POLICY, POLICIES
from shared.wire.keys import check_robot_name

from .app import create_app
from .auth import TOKEN_ENV, check_binding, load_tokens, token_file
from .bus_link import BusLink
from .deployer import Deployer
from .store import Store
from .topology import TopologyFollower

DB_ENV = "MRRCTL_DB"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--robot", required=True, help="robot name: the bus keys live under mrrctl/NAME/")
    parser.add_argument("--host", default="127.0.0.1", help="address to listen on (default 127.0.0.1)")
    parser.add_argument("--port", type=int, default=8000, help="HTTP port (default 8000)")
    parser.add_argument("--db", default=None,
                        help=f"SQLite file (default: env {DB_ENV}, else ./mrrctl.sqlite3)")
    parser.add_argument("--zenoh", default=None, metavar="CONFIG", help="Zenoh JSON5 config (services/bus.py)")
    parser.add_argument("--max-joints", type=int, default=MAX_JOINTS, metavar="N",
                        help=f"refuse assemblies of more joints (default {MAX_JOINTS})")
    parser.add_argument("--topology-policy", choices=POLICIES, default=None,
                        help="what a topology the plant reports does: auto (deploy it), confirm (pending until "
                             "POST /topology/{seq}/accept), off; stored for the robot (default: the stored one, "
                             f"else {DEFAULT_POLICY})")


def serve(args: argparse.Namespace) -> int:
    check_robot_name(args.robot)
    if not 0 < args.port < 65536:
        raise InputError("--port", f"{args.port} is not a TCP port")
    if args.max_joints < 1:
        raise InputError("--max-joints", f"must be at least 1, got {args.max_joints}")
    tokens = load_tokens()
    check_binding(args.host, tokens)
    if tokens.pairs:
        print(f"config_api: changes need a bearer token ({len(tokens.pairs)} from {tokens.source})", flush=True)
    else:
        print(f"config_api: no token ({TOKEN_ENV} unset, no {token_file()}): local processes may change the "
              "deployment; `mrrctl up` creates a token", flush=True)
    store = Store(args.db or os.environ.get(DB_ENV) or "mrrctl.sqlite3")
    link = BusLink(args.robot, args.zenoh)
    try:
        deployer = Deployer(store, link, args.max_joints)
        app = create_app(deployer, tokens, TopologyFollower(deployer, args.topology_policy))
        uvicorn.Server(uvicorn.Config(app, host=args.host, port=args.port, log_level="info")).run()
    except KeyboardInterrupt:  # uvicorn re-raises the SIGINT it shut down on
        pass
    finally:
        link.close()
        store.close()
    return 0


def main(argv: list[str] | None = None) -> int:
    return service_main("services.config_api", __doc__, add_arguments, serve, argv)


if __name__ == "__main__":
    end_process(main())
