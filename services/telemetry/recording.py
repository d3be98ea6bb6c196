"""MCAP recordings of a robot's bus traffic, for Foxglove: JSON messages with JSON schemas, one
channel per bus key (``mrrctl/<robot>/state``, ``.../command``, ``.../diagnostics``), and the live
view's channels (services/telemetry/live_view.py: joint states, transforms, robot description, plot-ready
diagnostics, the topology), so that a recording opens with the layout of ``mrrctl view`` (deploy/foxglove/).

``Recorder`` is the writer, used by ``mrrctl record`` (live, from the bus) and ``mrrctl sim
--record`` (offline runs, ``record_scenario``: the runs one after another, each as a deployment).
Log time is when the message was received (or simulated), publish time the message's own time:
JointState.time, Diagnostics.time, and for a TorqueCommand the time of the state whose seq it
echoes. Times are seconds; MCAP stores nanoseconds.
"""
from __future__ import annotations

import json
import math
import re
from collections import OrderedDict
from dataclasses import fields, replace
from pathlib import Path

import numpy as np
from mcap.writer import Writer

from services.telemetry.live_view import LiveView, Payload, ViewChannel, compact_json
from shared.core.errors import InputError
from shared.runtime.deployment import DeploymentSpec, local_spec
from shared.sim.plant import Plant
from shared.sim.simulation import Scenario, SimulationResult
from shared.wire.keys import robot_keys
from shared.wire.messages import (MODES, MOTION_STATUSES, PLANT_STATUSES, Diagnostics, JointState, Topology,
                                  TorqueCommand)

PROFILE = ""  # no ROS profile: plain JSON messages
SCHEMA_DIALECT = "https://json-schema.org/draft/2020-12/schema"
STATE_TIMES_KEPT = 4096  # recent state times per robot, for the publish time of the commands
OFFLINE_DIAGNOSTICS_HZ = 50.0  # as the controller service publishes them
RUN_GAP_S = 1.0  # between two offline runs of one recording
_NUMBER = {"type": "number"}
_NUMBERS = {"type": "array", "items": _NUMBER, "minItems": 1}
_COUNT = {"type": "integer", "minimum": 0}
_STRING = {"type": "string"}


def _schema(title: str, description: str, properties: dict, optional: tuple = ()) -> dict:
    """A closed schema: every field of ``properties`` required but those of ``optional`` (left out with no value)."""
    return {"$schema": SCHEMA_DIALECT, "title": title, "description": description, "type": "object",
            "properties": properties, "required": [name for name in properties if name not in optional],
            "additionalProperties": False}


SCHEMAS = {
    JointState: _schema("mrrctl.JointState", "measured joint state, published by the plant",
                        {"seq": _COUNT, "time": _NUMBER, "q": _NUMBERS, "qd": _NUMBERS, "deployment_id": _STRING,
                         "status": {"type": "string", "enum": list(PLANT_STATUSES)}}),
    TorqueCommand: _schema("mrrctl.TorqueCommand", "joint torques commanded by the controller for state seq",
                           {"seq": _COUNT, "tau": _NUMBERS, "deployment_id": _STRING}),
    Diagnostics: _schema("mrrctl.Diagnostics", "the controller's diagnostics", {
        "time": _NUMBER, "deployment_id": _STRING, "mode": {"type": "string", "enum": list(MODES)},
        "kappa_c": _NUMBER, "kappa_eff": _NUMBER, "rho_norm": _NUMBER, "psd_max": _NUMBER,
        "error_norm": _NUMBER, "loop_us_p50": _NUMBER, "loop_us_p99": _NUMBER, "missed_deadlines": _COUNT,
        "cycles": _COUNT, "dropped": {"type": "object", "additionalProperties": _COUNT},
        "flags": {"type": "array", "items": _STRING}, "dof": {"type": "integer", "minimum": 1},
        "q": _NUMBERS, "q_d": _NUMBERS, "rate_limited": _COUNT,
        "xi_bound": {"type": "number", "description": "left out: void on the last cycle (its premise failed)"},
        "flag_counts": {"type": "object", "additionalProperties": _COUNT},
        "motions": {"type": "array", "items": {"type": "object", "properties": {
            "id": _STRING, "status": {"type": "string", "enum": list(MOTION_STATUSES)}, "reason": _STRING},
            "required": ["id", "status", "reason"], "additionalProperties": False}}},
        optional=("psd_max", "xi_bound")),  # no PSD yet; a void bound
}
_KEY_OF = {JointState: "state", TorqueCommand: "command", Diagnostics: "diagnostics"}
# the deployment each run was made of (its design left out: large, and remade from these inputs), so that
# a recording can be identified against the model it ran (mrrctl identify)
DEPLOYMENT_FIELDS = ("id", "assembly", "settings", "plant", "uncertainty")
DEPLOYMENT_SCHEMA = _schema("mrrctl.Deployment", "the deployment's inputs: assembly, settings, plant spec and "
                            "uncertainty override (left out: the library's own)", {
                                "id": _STRING, "assembly": {"type": "object"}, "settings": {"type": "object"},
                                "plant": {"type": "object"}, "uncertainty": {"type": "object"}},
                            optional=("uncertainty",))


def message_json(msg) -> bytes:
    """A bus message as a compact JSON object (arrays as lists; a field of no value, None or a void NaN
    of an optional field, left out); InputError if a number is not finite."""
    schema = SCHEMAS[type(msg)]
    optional = set(schema["properties"]) - set(schema["required"])
    obj = {}
    for f in fields(msg):
        value = getattr(msg, f.name)
        if f.name in optional and isinstance(value, float) and math.isnan(value):
            value = None  # void (xi_bound)
        obj[f.name] = value.tolist() if isinstance(value, np.ndarray) else value
    return compact_json(obj, f"recording {type(msg).__name__}")


def _ns(t: float, where: str) -> int:
    if isinstance(t, bool) or not isinstance(t, (int, float)) or not math.isfinite(t) or t < 0:
        raise InputError(where, f"time must be a finite number of seconds >= 0, got {t!r}")
    return int(round(t * 1e9))


class Recorder:
    """One MCAP file. ``state``, ``command``, ``diagnostics`` add a message received at ``t`` (s);
    ``robot`` (default: the recorder's) picks the bus-key channels, so one file can hold several
    robots or runs; the live view's channels follow every message, the model of the last
    ``deployment``. Not thread-safe: call from one thread (or under a lock)."""

    def __init__(self, path: str | Path, robot: str = "sim"):
        robot_keys(robot)  # validates the name
        self.path = Path(path)
        self.robot = robot
        self._file = open(self.path, "wb")
        self._writer = Writer(self._file)
        self._writer.start(profile=PROFILE, library="mrrctl")
        self._schema_ids = {cls: self._writer.register_schema(s["title"], "jsonschema", json.dumps(s).encode())
                            for cls, s in SCHEMAS.items()}
        self._channels: dict[tuple[str, type], tuple[int, str]] = {}  # (robot, class) -> (id, topic)
        self._state_times: dict[str, OrderedDict] = {}
        self._view = LiveView()
        self._view_channels: dict[ViewChannel, int] = {}
        self._topology: tuple | None = None  # (seq, time) of the last topology recorded
        self.counts: dict[str, int] = {}  # messages per topic
        self.bus_messages = 0  # on the bus-key channels

    def state(self, msg: JointState, t: float, robot: str | None = None) -> None:
        robot = robot or self.robot
        times = self._state_times.setdefault(robot, OrderedDict())
        times[msg.seq] = msg.time
        if len(times) > STATE_TIMES_KEPT:
            times.popitem(last=False)
        self._add(msg, robot, t, msg.time)
        self._write(self._view.state(msg, t))

    def command(self, msg: TorqueCommand, t: float, robot: str | None = None) -> None:
        robot = robot or self.robot
        self._add(msg, robot, t, self._state_times.get(robot, {}).get(msg.seq, t))
        self._write(self._view.command(msg, t))

    def diagnostics(self, msg: Diagnostics, t: float, robot: str | None = None) -> None:
        self._add(msg, robot or self.robot, t, msg.time)
        self._write(self._view.diagnostics(msg, t))

    def topology(self, msg: Topology, t: float) -> bool:
        """The chain the plant reports, on the live view's /topology; False for one already recorded
        (the same seq and time: a query's answer repeats the publication)."""
        if (msg.seq, msg.time) == self._topology:
            return False
        self._topology = (msg.seq, msg.time)
        self._write(self._view.topology(msg, t))
        return True

    def deployment(self, spec: DeploymentSpec, t: float, robot: str | None = None) -> None:
        """The deployment active from ``t`` on: its inputs on ``mrrctl/<robot>/deployment``, and its robot
        description, joint names, transforms, band on the live view's channels."""
        robot = robot or self.robot
        if (robot, DeploymentSpec) not in self._channels:
            topic = robot_keys(robot).deployment
            schema = self._writer.register_schema(DEPLOYMENT_SCHEMA["title"], "jsonschema",
                                                  json.dumps(DEPLOYMENT_SCHEMA).encode())
            self._channels[(robot, DeploymentSpec)] = (self._writer.register_channel(topic, "json", schema), topic)
        channel, topic = self._channels[(robot, DeploymentSpec)]
        data = compact_json({f: getattr(spec.msg, f) for f in DEPLOYMENT_FIELDS}, "recording deployment")
        count = self.counts.get(topic, 0)
        ns = _ns(t, f"recording {topic}")
        self._writer.add_message(channel, log_time=ns, data=data, publish_time=ns, sequence=count & 0xFFFFFFFF)
        self.counts[topic] = count + 1
        self._write(self._view.deploy(spec, t))

    def close(self) -> None:
        if not self._file.closed:
            self._writer.finish()
            self._file.close()

    def __enter__(self) -> "Recorder":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def _add(self, msg, robot: str, log_time: float, publish_time: float) -> None:
        cls = type(msg)
        if (robot, cls) not in self._channels:
            topic = getattr(robot_keys(robot), _KEY_OF[cls])
            self._channels[(robot, cls)] = (self._writer.register_channel(topic, "json", self._schema_ids[cls]), topic)
        channel, topic = self._channels[(robot, cls)]
        where = f"recording {topic}"
        count = self.counts.get(topic, 0)
        self._writer.add_message(channel, log_time=_ns(log_time, where), data=message_json(msg),
                                 publish_time=_ns(publish_time, where), sequence=count & 0xFFFFFFFF)
        self.counts[topic] = count + 1
        self.bus_messages += 1

    def _write(self, payloads: list[Payload]) -> None:
        for p in payloads:
            c = p.channel
            if c not in self._view_channels:
                schema = self._writer.register_schema(c.schema_name, c.schema_encoding, c.schema)
                self._view_channels[c] = self._writer.register_channel(c.topic, c.message_encoding, schema)
            ns = _ns(p.time, f"recording {c.topic}")
            count = self.counts.get(c.topic, 0)
            self._writer.add_message(self._view_channels[c], log_time=ns, data=p.data, publish_time=ns,
                                     sequence=count & 0xFFFFFFFF)
            self.counts[c.topic] = count + 1


# ---------------------------------------------------------------------------------------------
# Offline runs (mrrctl sim --record)
# ---------------------------------------------------------------------------------------------
def run_robot_name(result: SimulationResult) -> str:
    """The robot name of one offline run's channels: ``<assembly>-<controller>``."""
    return re.sub(r"[^A-Za-z0-9_-]", "_", f"{result.assembly}-{result.controller}")[:64]


def record_run(recorder: Recorder, result: SimulationResult, plant: Plant, spec: DeploymentSpec,
               start: float = 0.0) -> str:
    """Write one offline run as the bus would have carried it, deployed as ``spec`` (the run's
    deployment, id ``<assembly>/<controller>``) and logged from ``start`` (s) on; returns its robot name.

    The run keeps the true positions and the torques but not the measurements, so ``plant`` (a fresh
    Plant of the run's assembly and plant spec) replays the torques: the simulation is
    deterministic, so it reproduces the run bit for bit and ``measure()`` gives the states the
    controller saw. The replay is checked against the stored true positions (the dynamics); the
    noise stream follows from the spec's seed, which that check cannot see. Diagnostics at 50 Hz;
    their loop times are the run's mean step time."""
    robot = run_robot_name(result)
    deployment_id = f"{result.assembly}/{result.controller}"
    if spec.id != deployment_id:
        raise InputError(f"recording run {deployment_id}", f"spec: deployment {spec.id!r} is not the run's")
    recorder.deployment(spec, start, robot)
    steps = result.t.size
    every = max(1, int(round(result.rate_hz / OFFLINE_DIAGNOSTICS_HZ)))
    step_us = 1e6 * result.wall_s / steps if steps else 0.0
    plant.reset(result.q_d[0])
    counts = {"rate_limited": np.cumsum(result.rate_limited), "saturated": np.cumsum(result.saturated)}  # so far
    reported: dict[str, int] = {}  # the counts of the previous diagnostics
    for k in range(steps):
        t = float(result.t[k])
        log_t = start + t
        if not np.array_equal(plant.true_state()[0], result.q_true[k]):
            raise InputError(f"recording run {deployment_id}", f"the replayed plant departs from the run at t = {t} s "
                                                                "(not the run's assembly or plant spec)")
        q, qd = plant.measure()
        recorder.state(JointState(k + 1, t, q, qd, deployment_id), log_t, robot)
        recorder.command(TorqueCommand(k + 1, result.tau[k], deployment_id), log_t, robot)
        if k % every == 0:
            updates = np.flatnonzero(result.tuner_t <= t)
            now = {f: int(c[k]) for f, c in counts.items() if c[k]}
            raised, reported = sorted(f for f, n in now.items() if n != reported.get(f, 0)), now
            recorder.diagnostics(Diagnostics(
                time=t, deployment_id=deployment_id, mode="trajectory", kappa_c=float(result.kappa_c[k]),
                kappa_eff=float(result.kappa_eff[k]), rho_norm=float(result.rho_norm[k]),
                psd_max=float(result.psd_max[updates[-1]]) if updates.size else None,
                error_norm=float(np.linalg.norm(result.e[k])), loop_us_p50=step_us, loop_us_p99=step_us,
                missed_deadlines=0, cycles=k + 1, dropped={}, flags=raised,
                dof=len(result.joint_names), q=q.tolist(), q_d=result.q_d[k].tolist(),
                rate_limited=now.get("rate_limited", 0), flag_counts=now), log_t, robot)
        plant.step(result.tau[k])
    return robot


def record_scenario(path: str | Path, scenario: Scenario, results: list[SimulationResult],
                    seed: int | None = None) -> dict[str, int]:
    """One MCAP file with every run of ``scenario`` (``seed`` as given to run_scenario), each on its
    own bus-key channels, one after another (``RUN_GAP_S`` apart), each a deployment on the live
    view's channels; returns the message counts per topic."""
    plant = scenario.plant if seed is None else replace(scenario.plant, seed=seed)
    assemblies = {a.name: a for a in scenario.assemblies}
    start = 0.0
    with Recorder(path) as recorder:
        for result in results:
            assembly = assemblies[result.assembly]
            spec = local_spec(f"{result.assembly}/{result.controller}", assembly,
                              replace(scenario.control, controller=result.controller), plant)
            record_run(recorder, result, Plant(assembly, plant), spec, start)
            start += result.duration_s + RUN_GAP_S
        return dict(recorder.counts)
