"""The live view (services/telemetry/live_view.py, ``mrrctl view``): the payloads against Pinocchio and the URDF,
then the server with a real Foxglove WebSocket client while a plant and a controller run on a
private bus, across a redeploy."""
from __future__ import annotations

import base64
import io
import json
import re
import socket
import struct
import subprocess
import sys

import jsonschema_rs
import numpy as np
import pinocchio as pin
import pytest
from google.protobuf import descriptor_pb2, descriptor_pool, message_factory
from mcap.reader import make_reader
from websockets.sync.client import connect

from services import bus
from cli import main
from services.compose import Stack
from services.layouts import FOXGLOVE_LAYOUT, OLDER_LAYOUT, layout_files
from services.telemetry.app_schema import app_schema_problems
from services.telemetry.live_view import (CHANNELS, DIAGNOSTICS, JOINT_STATES, ROBOT_SHAPES, TOPOLOGY, TRANSFORMS,
                                          LiveView)
from services.telemetry.recording import Recorder
from services.view import view_services
from shared.control.tuner import psd_noise_level
from shared.core.errors import InputError
from shared.model.urdf import TOOL_FRAME, WORLD_LINK, load_urdf
from shared.runtime.deployment import deployment_spec
from shared.wire.keys import robot_keys
from shared.wire.messages import Diagnostics, JointState, Topology, TorqueCommand, encode
from stacks import ROOT, PrivateBus, free_port, scenario_deployment, service_processes, wait_gone
from waiting import TIMEOUT_S, wait_for

SUBPROTOCOL = "foxglove.sdk.v1"  # what foxglove-sdk 0.30 speaks (the successor of foxglove.websocket.v1)
MESSAGE_DATA = 0x01  # binary opcode: subscription id (u32 LE), log time (u64 LE, ns), payload


def protobuf_class(schema_name: str, file_descriptor_set: bytes):
    """The message class a protobuf channel's schema (a FileDescriptorSet) describes."""
    pool = descriptor_pool.DescriptorPool()
    for f in descriptor_pb2.FileDescriptorSet.FromString(file_descriptor_set).file:
        pool.Add(f)
    return message_factory.GetMessageClass(pool.FindMessageTypeByName(schema_name))


def world_poses(transforms) -> dict[str, np.ndarray]:
    """Each child frame's pose in the world frame, composed from (protobuf) FrameTransforms."""
    local = {}
    for tf in transforms.transforms:
        T = np.eye(4)
        r = tf.rotation
        T[:3, :3] = pin.Quaternion(r.w, r.x, r.y, r.z).toRotationMatrix()
        T[:3, 3] = [tf.translation.x, tf.translation.y, tf.translation.z]
        local[tf.child_frame_id] = (tf.parent_frame_id, T)

    def pose(frame: str) -> np.ndarray:
        if frame == WORLD_LINK:
            return np.eye(4)
        parent, T = local[frame]
        return pose(parent) @ T
    return {frame: pose(frame) for frame in local}


def urdf_tool_pose(urdf: str, q: np.ndarray) -> np.ndarray:
    """The tool's world pose at ``q`` by Pinocchio from the URDF alone."""
    pm = load_urdf(urdf)
    data = pm.createData()
    pin.framesForwardKinematics(pm, data, np.asarray(q, dtype=float))
    return data.oMf[pm.getFrameId(TOOL_FRAME)].homogeneous


def _diagnostics(deployment_id: str, q: list, q_d: list, psd=None) -> Diagnostics:
    return Diagnostics(time=1.0, deployment_id=deployment_id, mode="trajectory", kappa_c=40.0, kappa_eff=42.0,
                       rho_norm=0.25, psd_max=psd, error_norm=0.1, loop_us_p50=80.0, loop_us_p99=150.0,
                       missed_deadlines=1, cycles=500, dropped={"late": 2, "dof": 1}, flags=["rate_limited"],
                       dof=len(q), q=q, q_d=q_d, rate_limited=7, flag_counts={"rate_limited": 7})


def test_payloads_follow_the_deployment_and_match_the_urdf_kinematics():
    spec = deployment_spec(scenario_deployment("d1", "paper-5"))
    view = LiveView(rate_hz=50.0)
    assert view.state(JointState(1, 0.0, np.zeros(6), np.zeros(6), "d1"), 10.0)[0].channel is JOINT_STATES
    with pytest.raises(InputError, match="no deployment"):
        view.robot(10.0)
    description, shapes = view.deploy(spec, 10.0)
    urdf = json.loads(description.data)["data"]
    assert urdf.count("<visual>") >= 2 * spec.model.dof  # a primitive per joint axis and per segment
    tf_class = protobuf_class(TRANSFORMS.schema_name, TRANSFORMS.schema)
    q = np.array([0.3, -0.5, 0.7, 0.2, -0.4, 0.9])
    joint_states, transforms = view.state(JointState(2, 0.5, q, np.ones(6), "d1"), 10.02)
    assert json.loads(joint_states.data) == {"seq": 2, "time": 0.5, "deployment_id": "d1", "status": "ok",
                                             "name": list(spec.model.joint_names), "position": q.tolist(),
                                             "velocity": [1.0] * 6}
    poses = world_poses(tf_class.FromString(transforms.data))
    np.testing.assert_allclose(poses[TOOL_FRAME], urdf_tool_pose(urdf, q), atol=1e-12)
    assert view.state(JointState(3, 0.51, q, q, "d1"), 10.021) == []  # thinned to 50 Hz
    # another deployment's state: no names, no transforms
    (other,) = view.state(JointState(4, 0.6, q, q, "d0"), 10.1)
    assert json.loads(other.data)["name"] == []
    (command,) = view.command(TorqueCommand(2, np.arange(6.0), "d1"), 10.1)
    assert json.loads(command.data)["effort"] == list(range(6)) and json.loads(command.data)["name"]
    (diag,) = view.diagnostics(_diagnostics("d1", [0.1, 0.2], [0.15, 0.1], 0.5), 10.2)
    d = json.loads(diag.data)
    np.testing.assert_allclose(d["joint_error"], [0.05, -0.1])
    s = spec.settings
    assert (d["psd_band_min"], d["psd_band_max"]) == (psd_noise_level(s.sigma_u_min, s.rate_hz),
                                                      psd_noise_level(s.sigma_u_max, s.rate_hz))
    assert d["one_plus_rho_norm"] == 1.25 and d["dropped_total"] == 3 and d["rate_limited"] == 7
    assert d["flags"] == ["rate_limited"] and d["flag_counts"] == {"rate_limited": 7}
    assert d["psd_band_min"] < d["psd_band_max"]
    before = json.loads(view.diagnostics(_diagnostics("d0", [], []), 10.3)[0].data)
    assert before["joint_error"] == [] and not {"psd_max", "psd_band_min", "psd_band_max"} & set(before)  # no values
    check_shapes(shapes, urdf, q, tf_class.FromString(transforms.data))


def check_shapes(shapes, urdf: str, q: np.ndarray, transforms) -> None:
    """The capsules of /robot_shapes: one entity per link in its frame, a cylinder between two
    spheres; moved by the transforms at ``q``, the spheres' centres are the joints' origins and the
    tool's by Pinocchio from the URDF."""
    update = protobuf_class(ROBOT_SHAPES.schema_name, ROBOT_SHAPES.schema).FromString(shapes.data)
    assert [d.type for d in update.deletions] == [1]  # ALL: a redeploy's fewer links leave none behind
    poses = world_poses(transforms)
    ends = []
    for entity in update.entities:
        assert entity.frame_locked and entity.frame_id == entity.id and len(entity.cylinders) == 1
        c = entity.cylinders[0]
        assert c.bottom_scale == c.top_scale == 1.0 and c.size.z > 0 and len(entity.spheres) == 2
        for sphere in entity.spheres:
            p = sphere.pose.position
            ends.append((poses[entity.frame_id] @ [p.x, p.y, p.z, 1.0])[:3])
    model = load_urdf(urdf)
    data = model.createData()
    pin.framesForwardKinematics(model, data, q)
    expected = [data.oMi[j].translation for j in range(1, model.njoints)]
    expected.append(data.oMf[model.getFrameId(TOOL_FRAME)].translation)
    for point in expected:
        assert min(np.linalg.norm(point - e) for e in ends) < 1e-9, point


def _row(seq: int, detected: float, modules: list, status: str, reason=None) -> dict:
    """A topology as config_api's GET /topology shows it."""
    return {"id": seq, "seq": seq, "detected": detected, "library": "improv", "modules": modules, "source": "plant_sim",
            "received": detected + 0.01, "status": status, "reason": reason, "deployment_id": None}


def test_topology_payload_shows_the_plants_chain_and_what_config_api_made_of_it():
    view, paper_2, paper_5 = LiveView(), ["1", "21", "4", "22", "5", "23"], ["1", "21", "4", "22", "8", "5", "23", "16"]
    (p,) = view.topology_state(None, 1.0)  # nothing detected, config_api not reachable
    assert p.channel is TOPOLOGY and json.loads(p.data) == {  # no values: fields left out
        "seq": 0, "detected": 0.0, "library": "", "modules": [], "source": "", "pending_modules": []}
    (p,) = view.topology(Topology(2, 100.0, "improv", paper_2, "plant_sim"), 2.0)
    shown = json.loads(p.data)  # config_api has not seen it yet
    assert (shown["seq"], shown["modules"]) == (2, paper_2) and not {"status", "policy"} & set(shown)
    answer = {"robot": "r", "policy": "confirm", "policy_updated": None, "policy_updated_by": None,
              "detected": _row(2, 100.0, paper_2, "pending"), "pending": _row(2, 100.0, paper_2, "pending"),
              "history": [], "dropped": {"invalid": 2, "future": 1}}
    shown = json.loads(view.topology_state(answer, 3.0)[0].data)
    assert shown == {"seq": 2, "detected": 100.0, "library": "improv", "modules": paper_2, "source": "plant_sim",
                     "status": "pending", "pending_seq": 2, "pending_modules": paper_2,
                     "policy": "confirm", "dropped_total": 3}
    # a newer report than config_api's: shown, with no status until config_api has it
    shown = json.loads(view.topology(Topology(3, 101.0, "improv", paper_5, "plant_sim"), 4.0)[0].data)
    assert (shown["seq"], shown["modules"], shown["pending_seq"]) == (3, paper_5, 2) and "status" not in shown
    # config_api's newer one (a report the view missed) wins; a refusal shows its reason
    answer = {**answer, "detected": _row(4, 102.0, ["1", "99"], "refused", "unknown module ID '99'"), "pending": None}
    shown = json.loads(view.topology_state(answer, 5.0)[0].data)
    assert (shown["seq"], shown["modules"], shown["status"], shown["reason"]) == \
        (4, ["1", "99"], "refused", "unknown module ID '99'") and "pending_seq" not in shown
    for bad, where in (({**answer, "policy": 3}, "policy"), ({**answer, "dropped": {"x": "1"}}, "dropped.x"),
                       ({**answer, "detected": {**answer["detected"], "modules": [1]}}, r"detected.modules\[0\]"),
                       ({**answer, "pending": {"seq": 1}}, "pending.detected"), ([], "answer")):
        with pytest.raises(InputError, match=f"GET /topology: {where}"):
            view.topology_state(bad, 6.0)


class FoxgloveClient:
    """A Foxglove WebSocket client: the server's channels, subscriptions, decoded messages."""

    def __init__(self, ws):
        self.ws = ws
        assert ws.subprotocol == SUBPROTOCOL
        self.channels: dict[int, dict] = {}  # id -> advertised channel
        self.parameters: dict[str, object] = {}
        self._topics: dict[int, str] = {}  # subscription id -> topic
        self._classes: dict[str, object] = {}
        info = json.loads(self.ws.recv(timeout=TIMEOUT_S))
        assert info["op"] == "serverInfo" and "parameters" in info["capabilities"], info
        wait_for(lambda: (self._receive(1.0), len(self.channels) >= len(CHANNELS))[1], "the advertised channels")

    def subscribe(self, topics=None) -> None:
        """To every channel, or to those of ``topics``."""
        subs = [{"id": k, "channelId": cid} for k, cid in enumerate(self.channels)
                if topics is None or self.channels[cid]["topic"] in topics]
        self._topics = {s["id"]: self.channels[s["channelId"]]["topic"] for s in subs}
        self.ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))

    def get_parameter(self, name: str) -> None:
        self.ws.send(json.dumps({"op": "getParameters", "parameterNames": [name], "id": "test"}))

    def follow_parameter(self, name: str) -> None:
        self.ws.send(json.dumps({"op": "subscribeParameterUpdates", "parameterNames": [name]}))

    def _decode(self, channel: dict, payload: bytes):
        if channel["encoding"] == "json":
            return json.loads(payload)
        assert channel["encoding"] == "protobuf" and channel["schemaEncoding"] == "protobuf"
        name = channel["schemaName"]
        if name not in self._classes:
            self._classes[name] = protobuf_class(name, base64.b64decode(channel["schema"]))
        return self._classes[name].FromString(payload)

    def _receive(self, timeout_s: float):
        """One frame: a text operation is applied (advertise, parameter values) and None returned;
        message data is returned as (topic, log time ns, decoded message)."""
        try:
            frame = self.ws.recv(timeout=timeout_s)
        except TimeoutError:
            return None
        if isinstance(frame, str):
            op = json.loads(frame)
            if op["op"] == "advertise":
                self.channels.update({c["id"]: c for c in op["channels"]})
            elif op["op"] == "parameterValues":
                self.parameters.update({p["name"]: p["value"] for p in op["parameters"]})
            return None
        assert frame[0] == MESSAGE_DATA, frame[:1]
        sub, ns = struct.unpack_from("<IQ", frame, 1)
        topic = self._topics[sub]
        channel = next(c for c in self.channels.values() if c["topic"] == topic)
        return topic, ns, self._decode(channel, frame[13:])

    def until(self, condition, what: str, timeout_s: float = TIMEOUT_S) -> list:
        """Messages received until ``condition(messages so far)`` holds."""
        seen = []

        def received():
            m = self._receive(0.2)
            if m is not None:
                seen.append(m)
            return condition(seen)
        wait_for(received, what, timeout_s, poll_s=0.0)
        return seen


def _serve(session, keys, msg):
    """What config_api does: answer deployment queries, hold its liveliness token, publish."""
    data = encode(msg)
    queryable = session.declare_queryable(keys.deployment, lambda q: q.reply(keys.deployment, data))
    session.put(keys.deployment, data)
    return queryable


def _by_topic(messages, topic):
    return [(ns, m) for t, ns, m in messages if t == topic]


def test_view_server_streams_a_running_stack_to_a_foxglove_client(tmp_path):
    robot, keys = "view1", robot_keys("view1")
    first, second = scenario_deployment("dep-v1", "paper-5"), scenario_deployment("dep-v2", "panda")
    first_spec, second_spec = deployment_spec(first), deployment_spec(second)
    with service_processes(tmp_path) as stack:
        stack.plant(robot, "lockstep")
        stack.controller(robot, "lockstep")
        token = stack.session.liveliness().declare_token(keys.alive("config_api"))
        for service in ("plant", "controller"):
            assert bus.wait_alive(stack.session, keys.alive(service), TIMEOUT_S), f"{service} never came alive"
        served = _serve(stack.session, keys, first)
        # the view starts after the deployment was published: it asks for the current one
        no_api = f"http://127.0.0.1:{free_port()}"  # no config_api: the topology as the plant reports it
        view = subprocess.Popen([sys.executable, "-m", "services.view", "--robot", robot, "--port", "0",
                                 "--api", no_api], cwd=ROOT,
                                env=stack.env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        stack.procs.setdefault("view", []).append(view)  # stopped and checked with the others
        line = view.stdout.readline()
        assert "mrrctl view: serving ws://127.0.0.1:" in line, line
        url = f"ws://127.0.0.1:{int(line.split(':')[-1].split()[0])}"
        # the client connects after the view deployed: it gets the description on subscribing
        line = next(line for line in view.stdout if line.startswith("mrrctl view: deployment"))
        assert "mrrctl view: deployment dep-v1 (paper-5, 6 joints)" in line, line
        with connect(url, subprotocols=[SUBPROTOCOL], max_size=None, open_timeout=TIMEOUT_S) as ws:
            client = FoxgloveClient(ws)
            assert {c["topic"] for c in client.channels.values()} == {c.topic for c in CHANNELS}
            tf = next(c for c in client.channels.values() if c["topic"] == TRANSFORMS.topic)
            assert tf["schemaName"] == "foxglove.FrameTransforms"
            client.subscribe()

            def seen_all(messages, spec):
                names = list(spec.model.joint_names)
                states = [ns for ns, m in _by_topic(messages, JOINT_STATES.topic) if m["name"] == names]
                return (states and any(ns in states for ns, _ in _by_topic(messages, TRANSFORMS.topic))
                        and any(f'name="{spec.model.name}"' in m["data"].split("\n")[1]
                                for _, m in _by_topic(messages, "/robot_description"))
                        and _by_topic(messages, ROBOT_SHAPES.topic)
                        and any(m["deployment_id"] == spec.id and "psd_band_min" in m
                                for _, m in _by_topic(messages, DIAGNOSTICS.topic)))
            messages = client.until(lambda ms: seen_all(ms, first_spec), "the first deployment's channels")
            check_streams(messages, first_spec)
            chain = list(first_spec.assembly.modules)
            client.until(lambda ms: any(m["modules"] == chain and m["source"] == "plant_sim" and "policy" not in m
                                        for _, m in _by_topic(ms, TOPOLOGY.topic)), "the plant's topology")
            client.get_parameter("/robot_description")
            client.until(lambda _: "/robot_description" in client.parameters, "the description parameter")
            client.follow_parameter("/robot_description")
            assert 'name="paper-5"' in client.parameters["/robot_description"].split("\n")[1]

            # reconfigured: another assembly, another description
            served.undeclare()
            served = _serve(stack.session, keys, second)
            messages = client.until(lambda ms: seen_all(ms, second_spec), "the second deployment's channels",
                                    timeout_s=2 * TIMEOUT_S)
            check_streams(messages, second_spec)
            client.until(lambda _: 'name="panda"' in client.parameters["/robot_description"],
                         "the new description parameter")
        served.undeclare()
        token.undeclare()


def check_streams(messages: list, spec) -> None:
    """The transforms at each joint state's log time are the URDF's kinematics at its position; the
    description is the deployment's; the diagnostics carry the plot fields."""
    descriptions = [m["data"] for _, m in _by_topic(messages, "/robot_description")]
    urdf = descriptions[-1]
    assert f'name="{spec.model.name}"' in urdf.split("\n")[1]
    names = list(spec.model.joint_names)
    transforms = dict(_by_topic(messages, TRANSFORMS.topic))
    paired = [(m, transforms[ns]) for ns, m in _by_topic(messages, JOINT_STATES.topic)
              if m["name"] == names and ns in transforms]
    assert paired
    for state, tf in paired:
        assert len(tf.transforms) == spec.model.dof + 2  # the revolute joints, world -> base, last link -> tool
        np.testing.assert_allclose(world_poses(tf)[TOOL_FRAME], urdf_tool_pose(urdf, np.array(state["position"])),
                                   atol=1e-9)
    diagnostics = [m for _, m in _by_topic(messages, DIAGNOSTICS.topic) if m["deployment_id"] == spec.id]
    d = diagnostics[-1]
    assert len(d["joint_error"]) in (0, spec.model.dof) and d["one_plus_rho_norm"] == 1.0 + d["rho_norm"]
    assert d["mode"] in ("hold", "trajectory", "idle") and d["psd_band_min"] < d["psd_band_max"]
    assert {"kappa_c", "kappa_eff", "loop_us_p99", "dropped_total", "rate_limited"} <= set(d)
    validators = {c.topic: jsonschema_rs.validator_for(json.loads(c.schema)) for c in CHANNELS
                  if c.message_encoding == "json"}
    for topic, _, m in messages:  # every JSON message is one its advertised schema describes
        if topic in validators:
            validators[topic].validate(m)
    frames = {t.child_frame_id for _, message in paired for t in message.transforms}
    shapes = _by_topic(messages, ROBOT_SHAPES.topic)[-1][1]
    assert shapes.entities and {e.frame_id for e in shapes.entities} <= frames  # the links, moved by /tf


def test_mrrctl_view_checks_its_arguments(capsys):
    assert main(["view", "--robot", "no spaces"]) == 2
    assert "robot name" in capsys.readouterr().err
    assert main(["view", "--port", "70000"]) == 2
    assert "--port" in capsys.readouterr().err
    taken = free_port()
    with socket.socket() as s:
        s.bind(("127.0.0.1", taken))
        s.listen()
        assert main(["view", "--port", str(taken)]) == 2
    assert "cannot listen" in capsys.readouterr().err


def test_up_view_service_starts_and_reports_ready(tmp_path):
    (spec,) = view_services("upv", 8766, tmp_path / "client.json5", api_port=8123)
    assert spec.name == "view" and spec.command[-6:] == ("--robot", "upv", "--port", "8766",
                                                         "--api", "http://127.0.0.1:8123")
    assert spec.environment[bus.CONFIG_ENV] == str(tmp_path / "client.json5")  # the launcher's identity
    with pytest.raises(InputError, match="--view-port"):
        view_services("upv", 0)
    private = PrivateBus()
    out = io.StringIO()
    stack = Stack(view_services("upv", free_port()), env=private.env, out=out, colour=False)
    try:
        stack.start()  # waits for its ready line
        assert "mrrctl view: serving ws://127.0.0.1:" in out.getvalue()
    finally:
        stack.stop()
        private.close()
    assert wait_gone(stack.pids), out.getvalue()


def test_every_schema_is_one_the_apps_parse(tmp_path):
    advertised = {c.topic: json.loads(c.schema) for c in CHANNELS if c.schema_encoding == "jsonschema"}
    assert set(advertised) == {"/diagnostics", "/identification", "/joint_commands", "/joint_states",
                               "/robot_description", "/topology"}
    recorded = tmp_path / "run.mcap"
    with Recorder(recorded, robot="arm") as rec:
        rec.deployment(deployment_spec(scenario_deployment("d1", "paper-5")), 1.0)
        rec.state(JointState(1, 0.0, np.zeros(6), np.zeros(6), "d1"), 1.1)
        rec.command(TorqueCommand(1, np.zeros(6), "d1"), 1.1)
        rec.diagnostics(_diagnostics("d1", [0.0] * 6, [0.1] * 6), 1.2)
        rec.topology(Topology(1, 1.0, "improv", ["1", "21"], "plant_sim"), 1.3)
    with open(recorded, "rb") as f:
        summary = make_reader(f).get_summary()
    written = {f"mcap {s.name}": json.loads(s.data) for s in summary.schemas.values() if s.encoding == "jsonschema"}
    assert len(written) == 9  # the view's five (no /identification in a recording), the bus keys' three, the deployment
    for name, schema in {**advertised, **written}.items():
        assert app_schema_problems(schema) == [], name
    # what the apps refuse, each named
    diagnostics = advertised[DIAGNOSTICS.topic]
    for field, wrong, problem in (
            ("psd_max", {"type": ["number", "null"]}, "psd_max: type arrays"),
            ("psd_max", {"type": "null"}, "psd_max: unsupported type 'null'"),
            ("joint_error", {"type": "array", "items": {"type": "array", "items": {"type": "number"}}},
             "joint_error[]: arrays of arrays"),
            ("joint_error", {"type": "array"}, "joint_error: an array needs one items schema"),
            ("mode", {"oneOf": [{"const": "hold"}]}, "mode: oneOf alternatives must all be number constants"),
            ("deployment_id", {"type": "string", "contentEncoding": "hex"}, "deployment_id: contentEncoding 'hex'"),
            ("dropped", {"type": "object", "properties": {"late": {"type": ["integer", "null"]}}},
             "dropped.late: type arrays")):
        broken = {**diagnostics, "properties": {**diagnostics["properties"], field: wrong}}
        (found,) = app_schema_problems(broken)
        assert found.startswith(f"schema.{problem}"), found
    assert app_schema_problems({"type": ["object", "null"]}) != []
    assert app_schema_problems({**diagnostics, "properties": {**diagnostics["properties"], "on": {"type": "boolean"},
                                                              "raw": {"type": "string", "contentEncoding": "base64"},
                                                              "level": {"oneOf": [{"const": 0}, {"const": 1}]}}}) == []


def test_shipped_layouts_are_the_generators_and_plot_the_views_fields():
    files = layout_files()
    assert set(files) == {FOXGLOVE_LAYOUT, OLDER_LAYOUT}
    for path, text in files.items():
        assert path.read_text() == text, f"{path.name}: run python -m services.layouts"
    text = files[FOXGLOVE_LAYOUT]
    plotted = re.findall(r'"value": "/diagnostics\.(\w+)"', text)
    assert len(plotted) >= 10 and set(plotted) <= set(json.loads(DIAGNOSTICS.schema)["properties"])
    older = json.loads(files[OLDER_LAYOUT])
    assert {"configById", "globalVariables", "playbackConfig", "userNodes", "layout"} <= set(older)

    def leaves(node):
        return [node] if isinstance(node, str) else leaves(node["first"]) + leaves(node["second"])
    panels = leaves(older["layout"])
    assert sorted(panels) == sorted(older["configById"]) and len(panels) == text.count('"panelType"')
    titles = [older["configById"][p]["foxglovePanelTitle"] for p in panels]
    assert titles == re.findall(r'"title": "([^"]+)"', text)  # every panel titled, in the same order
    three_d = older["configById"][panels[0]]
    assert panels[0].startswith("3D!") and three_d["topics"][ROBOT_SHAPES.topic]["visible"] is True
    assert {k: three_d["layers"]["robot"][k] for k in ("layerId", "instanceId", "visible", "sourceType", "topic")} == {
        "layerId": "foxglove.Urdf", "instanceId": "robot", "visible": True, "sourceType": "topic",
        "topic": "/robot_description"}
    series = [s for p in panels for s in older["configById"][p].get("paths", [])]  # plots and the mode
    assert all(s["enabled"] and s["timestampMethod"] == "receiveTime" for s in series)
    assert [s["value"] for s in series if "joint_error" in s["value"]] == [
        f"/diagnostics.joint_error[{k}]" for k in range(8)]  # no array expansion in the older format
    assert {s["value"].split(".")[1].split("[")[0] for s in series} == set(plotted)
