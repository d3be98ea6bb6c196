"""The live view: a Foxglove WebSocket server (foxglove-sdk) that follows one robot's bus keys and
publishes the channels of services/telemetry/live_view.py; the robot description also as the parameter
``/robot_description``; the topology from the bus and, every TOPOLOGY_REFRESH_S, config_api's GET
/topology (``--api``: the pending one, the policy). ``python -m services.view --robot mrr [--port 8765]
[--api URL]`` (or ``mrrctl view``); it prints ``mrrctl view: serving ws://HOST:PORT`` once it listens."""
from __future__ import annotations

import argparse
import dataclasses
import os
import sys
import threading
import time
from pathlib import Path
from types import SimpleNamespace

import foxglove
import httpx
from foxglove import Channel, Parameter, Schema
from foxglove.websocket import Capability

from services.bus import CONFIG_ENV, Mailbox, close_session, end_process, follow_deployments, follow_latest, \
    open_session, service_main, stop_on_signals
from services.compose import ServiceSpec, load_compose
from services.telemetry.live_view import (CHANNELS, JOINT_COMMANDS, JOINT_STATES, ROBOT_DESCRIPTION, ROBOT_SHAPES,
                                          LiveView, Payload, ViewChannel)
from shared.core.errors import InputError
from shared.runtime.deployment import deployment_spec
from shared.wire.keys import robot_keys
from shared.wire.messages import DeploymentMsg, Diagnostics, JointState, Topology, TorqueCommand, decode

DEFAULT_PORT = 8765
COMPOSE_FILE = Path(__file__).resolve().parents[1] / "deploy" / "foxglove" / "compose.yaml"
DESCRIPTION_PARAMETER = "/robot_description"  # where Foxglove's 3D panel looks for a URDF parameter
DEFAULT_API = "http://127.0.0.1:8000"
TOPOLOGY_REFRESH_S = 1.0  # config_api's GET /topology this often,
TOPOLOGY_TIMEOUT_S = 2.0  # waiting this long for it


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--robot", default="mrr", help="robot name (default mrr)")
    p.add_argument("--host", default="127.0.0.1", help="address to listen on (default 127.0.0.1)")
    p.add_argument("--port", type=int, default=DEFAULT_PORT,
                   help=f"WebSocket port (default {DEFAULT_PORT}; 0 picks a free one)")
    p.add_argument("--zenoh", metavar="CONFIG", help="Zenoh JSON5 config (default: services.bus's)")
    p.add_argument("--api", default=DEFAULT_API,
                   help=f"config_api URL for the topology's pending one and policy (default {DEFAULT_API})")


class ViewServer:
    """The Foxglove server of one robot's live view: bus messages in (Zenoh callbacks), channel
    messages out. A client that subscribes to the description or the shapes gets the current ones again."""

    def __init__(self, robot: str, host: str, port: int, zenoh_config: str | None = None, api: str = DEFAULT_API):
        if not 0 <= port < 65536:
            raise InputError("--port", f"{port} is not a TCP port (0 picks a free one)")
        self.keys = robot_keys(robot)
        self.view = LiveView()
        self.api = api.rstrip("/")
        self.rejected = {"state": 0, "command": 0, "diagnostics": 0, "deployment": 0, "topology": 0,
                         "identification": 0}
        self._lock = threading.Lock()
        self._resend = threading.Event()
        self._deployments = Mailbox()
        self._channels = {c: Channel(c.topic, schema=Schema(name=c.schema_name, encoding=c.schema_encoding,
                                                              data=c.schema), message_encoding=c.message_encoding)
                          for c in CHANNELS}
        try:
            self.server = foxglove.start_server(name=f"mrrctl {robot}", host=host, port=port,
                                                capabilities=[Capability.Parameters], server_listener=self)
        except RuntimeError as e:  # FoxgloveError: e.g. the port is taken
            raise InputError("--port", f"cannot listen on {host}:{port}: {e}") from None
        self.session = open_session(zenoh_config)
        subscribe = lambda key, received: self.session.declare_subscriber(  # noqa: E731
            key, lambda sample: received(sample.payload.to_bytes()))
        self._entities = [
            subscribe(self.keys.state, self._listener("state", JointState, self.view.state, JOINT_STATES)),
            subscribe(self.keys.command, self._listener("command", TorqueCommand, self.view.command, JOINT_COMMANDS)),
            subscribe(self.keys.diagnostics, self._listener("diagnostics", Diagnostics, self.view.diagnostics)),
            subscribe(self.keys.identification, self._identification),
            *follow_deployments(self.session, self.keys, self._deployments),
            # the plant publishes its topology and answers queries for it (late joiners)
            *follow_latest(self.session, self.keys.topology, self.keys.alive("plant"),
                           SimpleNamespace(put=self._listener("topology", Topology, self.view.topology)))]

    # --- the Foxglove server's listener ------------------------------------------------------
    def on_subscribe(self, client, channel) -> None:
        if channel.topic in (ROBOT_DESCRIPTION.topic, ROBOT_SHAPES.topic):
            self._resend.set()  # sent by the loop thread, once this subscription is in place

    def on_get_parameters(self, client, param_names: list[str], request_id: str | None = None) -> list[Parameter]:
        with self._lock:
            active = self.view.active
        if active is None or (param_names and DESCRIPTION_PARAMETER not in param_names):
            return []
        return [Parameter(DESCRIPTION_PARAMETER, value=active.description)]

    # --- bus input ----------------------------------------------------------------------------
    def _listener(self, kind: str, cls, convert, thinned: ViewChannel | None = None):
        """A callback for a payload; a message of a ``thinned`` channel that would not be sent is not decoded."""
        def received(data: bytes) -> None:
            t = time.time()
            if thinned is not None:
                with self._lock:
                    if not self.view.due(thinned, t):
                        return
            try:
                msg = decode(data, cls)
            except InputError:
                with self._lock:
                    self.rejected[kind] += 1
                return
            with self._lock:
                self._log(convert(msg, t))
        return received

    def _identification(self, data: bytes) -> None:
        """mrrctl identify --live's window reports, onto /identification."""
        with self._lock:
            try:
                self._log(self.view.identification(data, time.time()))
            except InputError:
                self.rejected["identification"] += 1

    def _log(self, payloads: list[Payload]) -> None:
        for p in payloads:
            self._channels[p.channel].log(p.data, log_time=int(p.time * 1e9))

    def _deploy(self, data: bytes) -> None:
        try:
            msg = decode(data, DeploymentMsg)
            spec = deployment_spec(msg)  # builds the model: outside the lock
        except InputError as e:
            print(f"mrrctl view: deployment refused: {e}", file=sys.stderr, flush=True)
            with self._lock:
                self.rejected["deployment"] += 1
            return
        with self._lock:
            if self.view.active is not None and self.view.active.id == spec.id:
                return  # the same one again (a query answer after the published message, or vice versa)
            self._log(self.view.deploy(spec, time.time()))
            description = self.view.active.description
        self.server.publish_parameter_values([Parameter(DESCRIPTION_PARAMETER, value=description)])
        print(f"mrrctl view: deployment {spec.id} ({spec.model.name}, {spec.model.dof} joints)", file=sys.stderr,
              flush=True)

    def _poll_topology(self, stop: threading.Event) -> None:
        """(own thread) config_api's view of the topology, every TOPOLOGY_REFRESH_S (None if unreachable)."""
        while not stop.wait(TOPOLOGY_REFRESH_S):
            try:
                answer = httpx.get(f"{self.api}/topology", timeout=TOPOLOGY_TIMEOUT_S).raise_for_status().json()
            except (httpx.HTTPError, ValueError):
                answer = None
            with self._lock:
                try:
                    self._log(self.view.topology_state(answer, time.time()))
                except InputError as e:
                    self.rejected["topology"] += 1
                    print(f"mrrctl view: {e}", file=sys.stderr, flush=True)

    def run(self, stop: threading.Event) -> None:
        """Take deployments and resend the description and shapes on request, until ``stop``."""
        threading.Thread(target=self._poll_topology, args=(stop,), name="view-topology", daemon=True).start()
        while not stop.is_set():
            data = self._deployments.take(0.1)
            if data is not None:
                self._deploy(data)
            if self._resend.is_set():
                self._resend.clear()
                with self._lock:
                    if self.view.active is not None:
                        self._log(self.view.robot(time.time()))

    def close(self) -> None:
        close_session(self.session, *self._entities)
        self.server.stop()
        print(f"mrrctl view: stopped; messages refused: {self.rejected}", file=sys.stderr, flush=True)


def view_services(robot: str, port: int, zenoh_config: Path | None = None,
                  api_port: int = 8000) -> tuple[ServiceSpec, ...]:
    """The live view as a service of ``mrrctl up`` (deploy/foxglove/compose.yaml), on the bus of
    ``zenoh_config`` if given (the launcher's identity on the secure bus), with the stack's config_api
    on ``api_port``."""
    if not 0 < port < 65536:
        raise InputError("--view-port", f"{port} is not a TCP port")
    services = load_compose(COMPOSE_FILE, {**os.environ, "PYTHON": sys.executable, "ROBOT": robot, "VIEW_PORT": port,
                                           "API_PORT": api_port})
    if zenoh_config is None:
        return services
    return tuple(dataclasses.replace(s, environment={**s.environment, CONFIG_ENV: str(zenoh_config)})
                 for s in services)


def run(args: argparse.Namespace) -> int:
    stop = threading.Event()
    stop_on_signals(stop)
    view = ViewServer(args.robot, args.host, args.port, args.zenoh, args.api)
    try:
        print(f"mrrctl view: serving ws://{args.host}:{view.server.port} for {view.keys.root}/*", flush=True)
        view.run(stop)
    finally:
        view.close()
    return 0


def main(argv: list[str] | None = None) -> int:
    return service_main("services.view", __doc__.splitlines()[0], add_arguments, run, argv)


if __name__ == "__main__":
    end_process(main())
