"""``mrrctl up [--lockstep] [--assembly FILE] [--robot NAME] [--port N] [--secure DIR]``: run the whole
stack of deploy/compose.yaml (plant, controller, config_api), deploy an assembly and start its named
trajectory, each reported once the controller runs it (else its reason, and exit code 1); Ctrl-C stops
it all. From the moment every service is ready (the first deploy included), a service that fails is
restarted as the compose file says (each restart is reported); one failing beyond its restart limit
stops the stack with exit code 1, naming it.

With ``--secure DIR`` the bus is the TLS mesh of deploy/zenoh/secure/ (mutual authentication and the
access-control policy): each service runs with its own identity, ``DIR/<service>.json5``, and the
launcher with ``DIR/client.json5``. A DIR without certificates gets the demo PKI first."""
from __future__ import annotations

import argparse
import dataclasses
import os
import threading
from pathlib import Path

import httpx

from services.bus import CONFIG_ENV, close_session, open_session, stop_on_signals
from services.compose import COMPOSE_FILE, ServiceSpec, Stack, StackError, stack_services
from services.config_api.auth import TOKEN_ENV, ensure_token_file, load_tokens
from services.config_api.client import DeployFailed, deploy_and_wait
from services.security.certs import IDENTITIES, make_demo_pki
from services.view import DEFAULT_PORT as DEFAULT_VIEW_PORT
from services.view import view_services
from shared.core.errors import InputError
from shared.model.assembly import resolve_assembly
from shared.wire.keys import check_robot_name

from .deploy import describe, read_json, scenario_band, start_motion

DEFAULT_ASSEMBLY = "paper-5"


def add_parser(subparsers) -> None:
    p = subparsers.add_parser("up", help="run plant, controller and config_api, and deploy an assembly",
                              description=__doc__,
                              formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--lockstep", action="store_true",
                   help="simulate as fast as the loop goes (plant steps when the command arrives)")
    p.add_argument("--co-located", action="store_true",
                   help="run the control cycle inside the plant process (no controller service, no hop per cycle)")
    p.add_argument("--assembly", default=DEFAULT_ASSEMBLY, metavar="FILE",
                   help=f"assembly to deploy once ready: a JSON file or a shipped name (default {DEFAULT_ASSEMBLY}); "
                        "'none' deploys nothing")
    p.add_argument("--trajectory", default="paper", metavar="NAME",
                   help="named trajectory to follow once deployed (default paper: the paper's reference motion "
                        "for the assembly); 'none' holds the position")
    p.add_argument("--robot", default="mrr", help="robot name: bus keys under mrrctl/NAME/ (default mrr)")
    p.add_argument("--port", type=int, default=8000, help="config_api HTTP port (default 8000)")
    p.add_argument("--db", default="mrrctl.sqlite3", help="config_api SQLite file (default ./mrrctl.sqlite3)")
    p.add_argument("--compose", type=Path, default=COMPOSE_FILE, help="compose file (default deploy/compose.yaml)")
    p.add_argument("--secure", type=Path, metavar="DIR",
                   help="run on the TLS bus with the identities in DIR (made there first if it has none)")
    p.add_argument("--view", action="store_true",
                   help="also serve the live view to Foxglove (mrrctl view) on ws://127.0.0.1:VIEW_PORT")
    p.add_argument("--view-port", type=int, default=DEFAULT_VIEW_PORT, metavar="VIEW_PORT",
                   help=f"the live view's WebSocket port (default {DEFAULT_VIEW_PORT})")


def api_token() -> str:
    """The config_api's token: $MRRCTL_TOKEN, else the token file, created on first use. Where it is."""
    if not os.environ.get(TOKEN_ENV):
        path, created = ensure_token_file()
        load_tokens()  # refuses a file others can read, or one without a token
        return f"API token {'created in' if created else 'read from'} {path} (send 'Authorization: Bearer <token>')"
    load_tokens()
    return f"API token from ${TOKEN_ENV}"


def secure_services(services: tuple[ServiceSpec, ...], certdir: Path) -> tuple[tuple[ServiceSpec, ...], Path, str]:
    """Each service on the TLS bus with the identity of its name; the launcher's own (client) config
    and what was done. A ``certdir`` without certificates gets the demo PKI first."""
    unknown = [spec.name for spec in services if spec.name not in IDENTITIES]
    if unknown:
        raise InputError("--secure", f"service(s) {unknown} have no bus identity; known: {list(IDENTITIES)}")
    certdir = certdir.resolve()
    configs = {identity: certdir / f"{identity}.json5" for identity in IDENTITIES}
    made = not all(path.is_file() for path in configs.values())
    if made:
        configs = make_demo_pki(certdir)
    secured = tuple(dataclasses.replace(spec, environment={**spec.environment, CONFIG_ENV: str(configs[spec.name])})
                    for spec in services)
    return secured, configs["client"], (f"secure bus: identities {'created in' if made else 'read from'} {certdir}; "
                                        f"other bus users: {CONFIG_ENV}={configs['client']}")


def run(args: argparse.Namespace) -> int:
    check_robot_name(args.robot)
    if not 0 < args.port < 65536:
        raise InputError("--port", f"{args.port} is not a TCP port")
    body = None if args.assembly == "none" else read_json(resolve_assembly(args.assembly), "--assembly")
    if body is not None and "settings" not in body and (band := scenario_band(body)):
        body["settings"] = band  # the Panda's own torque-noise band (refused at the defaults' IMPROV band)
    token_note = api_token()
    services = stack_services(args.robot, "lockstep" if args.lockstep else "realtime", args.port, args.db,
                              args.compose, args.co_located)
    own_config, notes = None, [token_note]
    if args.secure is not None:
        services, own_config, secure_note = secure_services(services, args.secure)
        notes.append(secure_note)
    if args.view:
        services += view_services(args.robot, args.view_port, own_config, args.port)
    stop = threading.Event()
    stop_on_signals(stop)
    session = open_session(own_config)
    stack = Stack(services, session=session)
    for note in notes:
        stack.say(note)
    supervisor, code = None, [0]
    try:
        stack.start(stop)
        if stop.is_set():
            return 0
        # supervised from here on, while the first assembly is deployed too: a service that fails
        # then is restarted as at any other time; one failing beyond its limit stops the deploy
        supervisor = threading.Thread(target=lambda: (code.__setitem__(0, stack.supervise(stop)), stop.set()),
                                      name="supervisor", daemon=True)
        supervisor.start()
        if body is not None:
            deploy_first(stack, f"http://127.0.0.1:{args.port}", body, args.trajectory, stop)
        stack.say("running; Ctrl-C stops everything")
        supervisor.join()
        return code[0]
    except (StackError, DeployFailed, httpx.HTTPError) as e:
        if stop.is_set():
            return code[0]
        stack.say(f"error: {e}")
        return 1
    finally:
        stop.set()
        if supervisor is not None:
            supervisor.join()
        stack.stop()
        close_session(session)
        stack.say("stopped")


def deploy_first(stack: Stack, api: str, body: dict, trajectory: str, stop: threading.Event) -> None:
    """Deploy ``body`` through ``api`` and start the named ``trajectory`` ('none': hold), each said once
    the controller runs it; DeployFailed with the reason otherwise."""
    stack.say(f"deploying {body.get('name')} through {api}")
    stack.say(describe(deploy_and_wait(api, body, 60.0, "mrrctl up", cancel=stop)))
    if trajectory != "none":
        started = start_motion(api, {"kind": "named", "name": trajectory}, "mrrctl up")
        stack.say(f"following the named trajectory {trajectory!r} (request {started['id']}, started by the "
                  "controller)")
