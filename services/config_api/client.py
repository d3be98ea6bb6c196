"""The config_api's client side of a deployment: POST an assembly and wait until the controller runs it
(used by the CLI, the benchmarks and the tests)."""
from __future__ import annotations

import threading
import time

import httpx

from services.config_api.auth import auth_headers
from shared.core.errors import InputError

FINAL = ("active", "failed", "superseded")
CONNECT_WAIT_S = 10.0  # a refused connection is retried this long (a config_api starting up)


class DeployFailed(RuntimeError):
    """The API answered, but the deployment did not become active."""


def deploy_and_wait(api: str, body: dict, timeout_s: float, requested_by: str,
                    cancel: threading.Event | None = None) -> dict:
    """POST /assemblies with the bearer token (MRRCTL_TOKEN or the token file, if any), then poll the
    deployment until it is active: its record. InputError if the API rejects the body (422),
    DeployFailed if the token is refused (401), the deployment fails, is overtaken, is not active in
    time or ``cancel`` is set."""
    headers = {"X-Requested-By": requested_by, **auth_headers()}
    connect_until = time.monotonic() + min(timeout_s, CONNECT_WAIT_S)
    with httpx.Client(base_url=api, timeout=30.0, headers=headers) as client:
        while True:  # a config_api just started is on the bus before it listens: refused means not sent
            try:
                answer = client.post("/assemblies", json=body)
                break
            except httpx.ConnectError:
                if time.monotonic() > connect_until:
                    raise
                time.sleep(0.1)
        if answer.status_code == 422:
            detail = answer.json()["detail"]
            raise InputError(detail["where"], detail["reason"])
        if answer.status_code == 401:
            raise DeployFailed(f"the config_api refused the request: {answer.json()['detail']['reason']}")
        answer.raise_for_status()
        deployment_id = answer.json()["deployment_id"]
        deadline = time.monotonic() + timeout_s
        while True:
            record = client.get(f"/deployments/{deployment_id}").raise_for_status().json()
            if record["status"] == "active":
                return record
            if record["status"] in FINAL:
                raise DeployFailed(f"deployment {deployment_id} {record['status']}"
                                   + (f": {record['error']}" if record["error"] else ""))
            if cancel is not None and cancel.is_set():
                raise DeployFailed(f"deployment {deployment_id}: stopped waiting (cancelled)")
            if time.monotonic() > deadline:
                raise DeployFailed(f"deployment {deployment_id} still {record['status']} after {timeout_s:g} s "
                                   "(is the controller running?)")
            time.sleep(0.05)
