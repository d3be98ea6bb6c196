"""The config_api's side of the bus: it publishes deployments and trajectory requests, answers
late joiners' queries for the current deployment, follows the controller's diagnostics and the
liveliness of the robot's services."""
from __future__ import annotations

import threading
import time
from dataclasses import asdict
from typing import Callable

import zenoh

from services.bus import close_session, open_session
from shared.core.errors import InputError
from shared.wire.keys import SERVICES, robot_keys
from shared.wire.messages import DeploymentMsg, Diagnostics, TrajectoryRequest, decode, encode


class BusLink:
    """One Zenoh session for the service. ``on_diagnostics(msg)``, if set, is called on a Zenoh thread."""

    def __init__(self, robot: str, zenoh_config=None):
        self.keys = robot_keys(robot)
        self.on_diagnostics: Callable[[Diagnostics], None] | None = None
        self._lock = threading.Lock()
        self._arrived = threading.Condition(self._lock)  # notified on every diagnostics sample
        self._deployment: bytes | None = None  # the encoded DeploymentMsg late joiners get
        self._diagnostics: tuple[Diagnostics, float] | None = None  # (message, monotonic receipt time)
        self._alive: set[str] = set()
        self.rejected_diagnostics = 0
        self.session = open_session(zenoh_config)
        k = self.keys
        self._token = self.session.liveliness().declare_token(k.alive("config_api"))
        # rare control messages: never dropped on a full queue (Zenoh's default for data is to drop)
        control = {"reliability": zenoh.Reliability.RELIABLE, "congestion_control": zenoh.CongestionControl.BLOCK}
        self._deployment_pub = self.session.declare_publisher(k.deployment, **control)
        self._trajectory_pub = self.session.declare_publisher(k.trajectory, **control)
        self._queryable = self.session.declare_queryable(k.deployment, self._answer_deployment)
        self._diag_sub = self.session.declare_subscriber(k.diagnostics, self._diagnostics_arrived)
        self._alive_sub = self.session.liveliness().declare_subscriber(k.alive_any, self._liveliness_changed,
                                                                       history=True)

    def close(self) -> None:
        close_session(self.session, self._alive_sub, self._diag_sub, self._queryable, self._trajectory_pub,
                      self._deployment_pub, self._token)

    # --- outgoing ---------------------------------------------------------------------------
    def publish_deployment(self, msg: DeploymentMsg, put: bool = True) -> None:
        """Answer every later query on the deployment key with it; and put it (``put``)."""
        payload = encode(msg)
        with self._lock:
            self._deployment = payload
        if put:
            self._deployment_pub.put(payload)

    def publish_trajectory(self, request: TrajectoryRequest) -> None:
        self._trajectory_pub.put(encode(request))

    # --- incoming ---------------------------------------------------------------------------
    def _answer_deployment(self, query: zenoh.Query) -> None:
        with self._lock:
            payload = self._deployment
        if payload is not None:
            query.reply(self.keys.deployment, payload)

    def _diagnostics_arrived(self, sample: zenoh.Sample) -> None:
        try:
            msg = decode(sample.payload.to_bytes(), Diagnostics)
        except InputError:
            self.rejected_diagnostics += 1
            return
        with self._arrived:
            self._diagnostics = (msg, time.monotonic())
            self._arrived.notify_all()
        if self.on_diagnostics is not None:
            self.on_diagnostics(msg)

    def _liveliness_changed(self, sample: zenoh.Sample) -> None:
        service = str(sample.key_expr).rsplit("/", 1)[-1]
        with self._lock:
            if sample.kind == zenoh.SampleKind.PUT:
                self._alive.add(service)
            else:
                self._alive.discard(service)

    # --- state ------------------------------------------------------------------------------
    def latest_diagnostics(self) -> tuple[dict, float] | None:
        """The latest diagnostics as a dict and their age in seconds, or None."""
        with self._lock:
            latest = self._diagnostics
        if latest is None:
            return None
        return asdict(latest[0]), time.monotonic() - latest[1]

    def wait_diagnostics(self, answers: Callable[[Diagnostics], object], timeout_s: float) -> object:
        """The first truthy ``answers(msg)`` of the diagnostics arriving (the latest one first) within
        ``timeout_s``, else None."""
        deadline = time.monotonic() + timeout_s
        with self._arrived:
            while True:
                answer = answers(self._diagnostics[0]) if self._diagnostics is not None else None
                remaining = deadline - time.monotonic()
                if answer or remaining <= 0:
                    return answer or None
                self._arrived.wait(remaining)

    def alive(self) -> dict[str, bool]:
        with self._lock:
            return {s: s in self._alive for s in SERVICES}
