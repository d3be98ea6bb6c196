"""Discovery benchmark: from a topology change detected on the plant to the first TorqueCommand of the
deployment config_api makes of it (policy auto), on the shipped lockstep stack: paper-5 following its
named trajectory, reconfigured live to paper-2 and back (``mrrctl plant reconfigure``'s request);
the detection time is the Topology's own stamp, the command's the bench's wall clock on arrival (one
machine, one clock). Target: median <= 1 s. The anchor, measured in the same run: a POST of the chain
running (``post_ms``: request -> first command of its deployment), the path a person would take."""
from __future__ import annotations

import argparse
import io
import json
import os
import statistics
import tempfile
import threading
import time
from pathlib import Path

import httpx

from services.bus import close_session, open_session
from services.compose import Stack, free_port, stack_services
from services.config_api.auth import auth_headers
from services.config_api.client import deploy_and_wait
from shared.wire.keys import robot_keys
from shared.wire.messages import ReconfigureRequest, Topology, TorqueCommand, decode, encode

ROOT = Path(__file__).resolve().parents[1]
CHAINS = {name: json.loads((ROOT / "deploy" / "assemblies" / f"{name}.json").read_text())["modules"]
          for name in ("paper-2", "paper-5")}
TIMEOUT_S = 30.0
TARGET_MS = 1000.0  # the median's target
ANCHORS = 2  # POSTs of the running chain, the anchor


def discovery_ms(swaps: int = 4) -> float:
    """The median of ``swaps`` reconfigurations, detection -> first command of the new deployment, ms."""
    return discovery(swaps)["median_ms"]


def discovery(swaps: int = 4) -> dict:
    keys = robot_keys("bench-discovery")
    with tempfile.TemporaryDirectory(prefix="mrrctl-bench-") as tmp:
        api_port, bus_port = free_port(), free_port()
        env = {**os.environ, "MRRCTL_ZENOH_PORT": str(bus_port), "PYTHONUNBUFFERED": "1"}
        session = open_session(port=bus_port)
        stack = Stack(stack_services(keys.robot, "lockstep", api_port, Path(tmp) / "d.sqlite3"), env=env,
                      out=(out := io.StringIO()), colour=False, session=session)
        api, headers = f"http://127.0.0.1:{api_port}", auth_headers()
        topologies: list[Topology] = []
        commands: dict[str, float] = {}  # deployment id -> wall-clock arrival of its first command
        changed = threading.Condition()

        def on_topology(sample) -> None:
            with changed:
                topologies.append(decode(sample.payload.to_bytes(), Topology))
                changed.notify_all()

        def on_command(sample) -> None:
            t = time.time()
            commands.setdefault(decode(sample.payload.to_bytes(), TorqueCommand).deployment_id, t)

        subs = (session.declare_subscriber(keys.topology, on_topology),
                session.declare_subscriber(keys.command, on_command))
        try:
            stack.start()
            body = json.loads((ROOT / "deploy" / "assemblies" / "paper-5.json").read_text())
            data = json.loads((ROOT / "deploy" / "scenarios" / "paper-assemblies.json").read_text())
            deploy_and_wait(api, {**body, "settings": data["control"], "plant": data["plant"]}, 60.0, "bench")
            httpx.put(f"{api}/topology/policy", json={"policy": "auto"}, headers=headers).raise_for_status()
            httpx.post(f"{api}/trajectory", json={"kind": "named", "name": "paper"}, headers=headers).raise_for_status()
            samples = []
            for k in range(swaps):
                modules = CHAINS["paper-2" if k % 2 == 0 else "paper-5"]
                session.put(keys.reconfigure, encode(ReconfigureRequest(modules)))
                with changed:
                    if not changed.wait_for(lambda: topologies and topologies[-1].modules == modules, TIMEOUT_S):
                        raise RuntimeError(f"no topology {modules} within {TIMEOUT_S} s")
                    detected = topologies[-1]
                deadline = time.monotonic() + TIMEOUT_S
                while (row := httpx.get(f"{api}/topology").json()["detected"])["seq"] != detected.seq or \
                        row["deployment_id"] not in commands:
                    if time.monotonic() > deadline:
                        raise RuntimeError(f"topology {detected.seq} not deployed and running: {row}")
                    time.sleep(0.01)
                samples.append((commands[row["deployment_id"]] - detected.time) * 1e3)
            anchors = []
            running = httpx.get(f"{api}/assemblies/{httpx.get(f'{api}/deployment').json()['active']['assembly_id']}"
                                ).json()["body"]  # the chain as the topology deployed it
            for _ in range(ANCHORS):
                sent = time.time()
                record = deploy_and_wait(api, {**running, "settings": data["control"], "plant": data["plant"]},
                                         60.0, "bench")
                while record["id"] not in commands:
                    if time.time() > sent + TIMEOUT_S:
                        raise RuntimeError(f"no command of deployment {record['id']}")
                    time.sleep(0.01)
                anchors.append((commands[record["id"]] - sent) * 1e3)
        except RuntimeError as e:
            raise RuntimeError(f"{e}; the stack's output ends:\n{out.getvalue()[-4000:]}") from None
        finally:
            for sub in subs:
                sub.undeclare()
            stack.stop()
            close_session(session)
    return {"samples_ms": samples, "median_ms": statistics.median(samples),
            "what": "topology detected on the plant -> first TorqueCommand of its deployment (policy auto)",
            "target_ms": TARGET_MS, "target_met": statistics.median(samples) <= TARGET_MS,
            "post_ms": statistics.median(anchors), "ratio_to_post": statistics.median(samples) / statistics.median(anchors),
            "load_average": list(os.getloadavg())}


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--swaps", type=int, default=4, help="reconfigurations measured (default 4)")
    swaps = parser.parse_args().swaps
    if swaps < 1:
        parser.error(f"--swaps must be at least 1, got {swaps}")
    print(json.dumps(discovery(swaps)))
