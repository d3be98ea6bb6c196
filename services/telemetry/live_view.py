"""The live view's Foxglove channels (``mrrctl view``, and the recordings of services/telemetry/recording.py):
bus messages in, channel payloads out. Pure: no server, no file, time passed in.

Channels (``CHANNELS``): ``/joint_states`` and ``/joint_commands`` (JSON), ``/tf``
(foxglove.FrameTransforms, protobuf: the links' transforms from Pinocchio's forward kinematics, one
per URDF joint, parent link -> child link), ``/robot_description`` (the active deployment's URDF as
``{"data": urdf}``, schema std_msgs/String as the apps' URDF layer reads a topic), ``/robot_shapes``
(foxglove.SceneUpdate: the same robot as capsules between the joint frames, in the links' frames, for
an app without a URDF layer), ``/diagnostics`` (JSON, plot-ready: per-joint tracking error, kappa_C,
kappa_eff, 1 + ||rho||, max PSD_m and its band, loop latency, drops, mode, rate-limited cycles) and
``/topology`` (JSON: the chain the plant detects, what config_api made of it, the one pending
acceptance, the policy and the malformed topologies dropped; config_api's part from its GET
/topology). A JSON field with no value is left out (the apps parse no ``null`` type: services/telemetry/app_schema.py).
The state-rate channels are thinned to ``rate_hz`` (log time); the description and the shapes are
sent on each deployment. ``layout()`` is the layout of these channels (deploy/foxglove/, written by
``python -m services.layouts``).
"""
from __future__ import annotations

import json
import math
import xml.etree.ElementTree as ET
from dataclasses import dataclass

import numpy as np
import foxglove.layouts as fl
import pinocchio as pin
from foxglove.messages import Color, CylinderPrimitive, FrameTransform, FrameTransforms, Pose, Quaternion, \
    SceneEntity, SceneEntityDeletion, SceneEntityDeletionType, SceneUpdate, SpherePrimitive, Timestamp, Vector3

from shared.control.tuner import psd_noise_level
from shared.core.errors import InputError
from shared.model.dynamics import pinocchio_model
from shared.model.robot import RobotModel
from shared.model.urdf import BASE_LINK, WORLD_LINK, urdf_string
from shared.runtime.deployment import DeploymentSpec
from shared.wire.messages import MODES, PLANT_STATUSES, Diagnostics, JointState, Topology, TorqueCommand

VIEW_RATE_HZ = 50.0  # joint states, transforms and commands at most this often (the bus carries 500 Hz)
JOINT_RADIUS_M = 0.04  # the primitive shapes of the description: a cylinder per joint axis,
SEGMENT_RADIUS_M = 0.025  # and one from each link's origin to the next joint (the modules ship no meshes)
CAPSULE_RADIUS_M = 0.05  # /robot_shapes: a capsule around each segment, translucent over the URDF
_JOINT_COLOUR, _SEGMENT_COLOUR = "0.95 0.55 0.1 1", "0.55 0.6 0.7 1"
_CAPSULE_COLOUR = Color(r=0.2, g=0.6, b=0.95, a=0.35)


@dataclass(frozen=True)
class ViewChannel:
    """One Foxglove channel: its topic, message encoding and schema."""

    topic: str
    message_encoding: str  # "json" | "protobuf"
    schema_name: str
    schema_encoding: str  # "jsonschema" | "protobuf"
    schema: bytes


@dataclass(frozen=True)
class Payload:
    """One message for a channel, logged at ``time`` (s)."""

    channel: ViewChannel
    data: bytes
    time: float


_NUMBER, _NUMBERS, _COUNT = {"type": "number"}, {"type": "array", "items": {"type": "number"}}, \
    {"type": "integer", "minimum": 0}
_STRING, _NAMES = {"type": "string"}, {"type": "array", "items": {"type": "string"}}


def _json_channel(topic: str, title: str, description: str, properties: dict, optional: tuple = ()) -> ViewChannel:
    """A JSON channel whose messages hold every field of ``properties`` but those of ``optional``
    (left out when they have no value)."""
    schema = {"title": title, "description": description, "type": "object", "properties": properties,
              "required": [name for name in properties if name not in optional], "additionalProperties": False}
    return ViewChannel(topic, "json", title, "jsonschema", json.dumps(schema).encode())


def _protobuf_channel(topic: str, message) -> ViewChannel:
    schema = message.get_schema()
    return ViewChannel(topic, "protobuf", schema.name, schema.encoding, bytes(schema.data))


JOINT_STATES = _json_channel("/joint_states", "mrrctl.view.JointStates", "measured joint state (rad, rad/s)", {
    "seq": _COUNT, "time": _NUMBER, "deployment_id": _STRING, "status": {"type": "string", "enum": list(PLANT_STATUSES)},
    "name": _NAMES, "position": _NUMBERS, "velocity": _NUMBERS})
JOINT_COMMANDS = _json_channel("/joint_commands", "mrrctl.view.JointCommands", "commanded joint torques (N m)", {
    "seq": _COUNT, "deployment_id": _STRING, "name": _NAMES, "effort": _NUMBERS})
TRANSFORMS = _protobuf_channel("/tf", FrameTransforms)
ROBOT_DESCRIPTION = _json_channel("/robot_description", "std_msgs/String", "the active deployment's URDF",
                                  {"data": _STRING})
ROBOT_SHAPES = _protobuf_channel("/robot_shapes", SceneUpdate)
DIAGNOSTICS = _json_channel("/diagnostics", "mrrctl.view.Diagnostics", "the controller's diagnostics, plot-ready", {
    "time": _NUMBER, "deployment_id": _STRING, "mode": {"type": "string", "enum": list(MODES)},
    "error_norm": _NUMBER, "joint_error": _NUMBERS, "kappa_c": _NUMBER, "kappa_eff": _NUMBER, "rho_norm": _NUMBER,
    "one_plus_rho_norm": _NUMBER, "psd_max": _NUMBER, "psd_band_min": _NUMBER, "psd_band_max": _NUMBER,
    "loop_us_p50": _NUMBER, "loop_us_p99": _NUMBER, "missed_deadlines": _COUNT, "cycles": _COUNT,
    "dropped": {"type": "object", "additionalProperties": _COUNT}, "dropped_total": _COUNT, "rate_limited": _COUNT,
    "flags": _NAMES, "flag_counts": {"type": "object", "additionalProperties": _COUNT}},
    optional=("psd_max", "psd_band_min", "psd_band_max"))  # no PSD yet; no band (not the robust controller)
TOPOLOGY = _json_channel("/topology", "mrrctl.view.Topology", "the chain the plant detects (seq 0: none yet), "
                         "what config_api made of it, the one pending acceptance and the policy (left out: "
                         "config_api has not seen the chain, has none pending, is not reachable)", {
    "seq": _COUNT, "detected": _NUMBER, "library": _STRING, "modules": _NAMES, "source": _STRING,
    "status": _STRING, "reason": _STRING, "pending_seq": _COUNT, "pending_modules": _NAMES, "policy": _STRING,
    "dropped_total": _COUNT}, optional=("status", "reason", "pending_seq", "policy", "dropped_total"))
IDENTIFICATION = _json_channel("/identification", "mrrctl.view.Identification", "mrrctl identify --live: the "
                               "conformance of each window (samples whose torque left the enclosure of rho) and "
                               "the rolling count of windows outside", {
    "deployment_id": _STRING, "samples": _COUNT, "fraction_outside": _NUMBERS, "outside": {"type": "boolean"},
    "rho_norm_mean": _NUMBER, "windows": _COUNT, "windows_outside": _COUNT, "time": _NUMBER})
CHANNELS = (JOINT_STATES, JOINT_COMMANDS, TRANSFORMS, ROBOT_DESCRIPTION, ROBOT_SHAPES, DIAGNOSTICS, TOPOLOGY,
            IDENTIFICATION)


def compact_json(obj: dict, where: str) -> bytes:
    """A message as compact JSON, its fields of no value (None) left out."""
    try:
        return json.dumps({k: v for k, v in obj.items() if v is not None}, allow_nan=False,
                          separators=(",", ":")).encode()
    except ValueError:
        raise InputError(where, "a number is not finite (JSON has no NaN)") from None


# ---------------------------------------------------------------------------------------------
# The robot description: mrrctl's URDF with primitive visuals
# ---------------------------------------------------------------------------------------------
def _visual(link: ET.Element, geometry: str, size: dict, T: np.ndarray, rgba: str) -> None:
    visual = ET.SubElement(link, "visual")
    ET.SubElement(visual, "origin", xyz=" ".join(map(repr, T[:3, 3].tolist())),
                  rpy=" ".join(map(repr, pin.rpy.matrixToRpy(T[:3, :3]).tolist())))
    ET.SubElement(ET.SubElement(visual, "geometry"), geometry, {k: repr(float(v)) for k, v in size.items()})
    ET.SubElement(ET.SubElement(visual, "material", name=f"mrrctl_{geometry}_{rgba.replace(' ', '_')}"),
                  "color", rgba=rgba)


def _segments(model: RobotModel, root: ET.Element) -> list[tuple[str, np.ndarray, float]]:
    """Each link's segment from its origin to the next joint (the tool, for the last link) of the
    URDF ``root``: (link, pose of its centre in the link frame with z along it, length); none of zero length."""
    links = [BASE_LINK] + [j.find("child").get("link") for j in root.iter("joint") if j.get("type") == "revolute"]
    ends = [p[:3, 3] for p in model.placements] + [model.tool_placement[:3, 3]]
    segments = []
    for link, to in zip(links, ends):
        to = np.asarray(to, dtype=float)
        length = float(np.linalg.norm(to))
        if length < 1e-6:
            continue
        z = to / length
        x = np.cross([0.0, 1.0, 0.0] if abs(z[1]) < 0.9 else [1.0, 0.0, 0.0], z)
        x /= np.linalg.norm(x)
        T = np.eye(4)
        T[:3, :3] = np.column_stack([x, np.cross(z, x), z])
        T[:3, 3] = to / 2
        segments.append((link, T, length))
    return segments


def robot_description(model: RobotModel) -> str:
    """The URDF of shared.model.urdf with a primitive visual per link: a cylinder on each joint axis and
    one along each segment (``_segments``)."""
    root = ET.fromstring(urdf_string(model))
    links = {el.get("name"): el for el in root.iter("link")}
    for joint in root.iter("joint"):
        if joint.get("type") == "revolute":
            _visual(links[joint.find("child").get("link")], "cylinder",
                    {"radius": JOINT_RADIUS_M, "length": 2 * JOINT_RADIUS_M}, np.eye(4), _JOINT_COLOUR)
    for link, T, length in _segments(model, root):
        _visual(links[link], "cylinder", {"radius": SEGMENT_RADIUS_M, "length": length}, T, _SEGMENT_COLOUR)
    ET.indent(root)
    return '<?xml version="1.0"?>\n' + ET.tostring(root, encoding="unicode") + "\n"


def _placement(T: np.ndarray) -> tuple[Vector3, Quaternion]:
    """A homogeneous transform as Foxglove's translation and rotation."""
    q = pin.Quaternion(np.ascontiguousarray(T[:3, :3])).coeffs()  # x, y, z, w
    return (Vector3(x=float(T[0, 3]), y=float(T[1, 3]), z=float(T[2, 3])),
            Quaternion(x=float(q[0]), y=float(q[1]), z=float(q[2]), w=float(q[3])))


def _pose(T: np.ndarray) -> Pose:
    position, orientation = _placement(T)
    return Pose(position=position, orientation=orientation)


def robot_shapes(segments: list[tuple[str, np.ndarray, float]], t: float) -> SceneUpdate:
    """The robot as a capsule (a cylinder and two spheres) around each segment, one entity per link
    in its frame (moved by /tf); the shapes sent before are deleted."""
    stamp, d = Timestamp.from_epoch_secs(t), 2 * CAPSULE_RADIUS_M

    def ends(T: np.ndarray, length: float) -> list[SpherePrimitive]:
        return [SpherePrimitive(pose=_pose(T @ pin.SE3(np.eye(3), np.array([0.0, 0.0, z])).homogeneous),
                                size=Vector3(x=d, y=d, z=d), color=_CAPSULE_COLOUR) for z in (-length / 2, length / 2)]
    return SceneUpdate(
        deletions=[SceneEntityDeletion(timestamp=stamp, type=SceneEntityDeletionType.All)],
        entities=[SceneEntity(timestamp=stamp, frame_id=link, id=link, frame_locked=True, cylinders=[
            CylinderPrimitive(pose=_pose(T), size=Vector3(x=d, y=d, z=length), bottom_scale=1.0, top_scale=1.0,
                              color=_CAPSULE_COLOUR)], spheres=ends(T, length))
            for link, T, length in segments])


def _origin(joint: ET.Element) -> np.ndarray:
    origin = joint.find("origin")
    T = np.eye(4)
    T[:3, :3] = pin.rpy.rpyToMatrix(np.array([float(x) for x in origin.get("rpy").split()]))
    T[:3, 3] = [float(x) for x in origin.get("xyz").split()]
    return T


# ---------------------------------------------------------------------------------------------
# The view of one robot
# ---------------------------------------------------------------------------------------------
class _Active:
    """What the view keeps of the active deployment."""

    def __init__(self, spec: DeploymentSpec):
        model = spec.model
        self.id = spec.id
        self.names = list(model.joint_names)
        self.description = robot_description(model)
        self.pm = pinocchio_model(model)
        self.data = self.pm.createData()
        root = ET.fromstring(self.description)
        self.segments = _segments(model, root)
        # every URDF joint: (parent link, child link, Pinocchio joint id or 0 for a fixed joint, its origin)
        self.tree = [(j.find("parent").get("link"), j.find("child").get("link"),
                      self.pm.getJointId(j.get("name")) if j.get("type") == "revolute" else 0, _origin(j))
                     for j in root.iter("joint")]
        s = spec.settings
        self.band = (psd_noise_level(s.sigma_u_min, s.rate_hz), psd_noise_level(s.sigma_u_max, s.rate_hz)) \
            if s.controller == "robust" else (None, None)  # only the robust controller tunes kappa_C to it


def _transform(parent: str, child: str, T, stamp: Timestamp) -> FrameTransform:
    translation, rotation = _placement(T)
    return FrameTransform(timestamp=stamp, parent_frame_id=parent, child_frame_id=child,
                          translation=translation, rotation=rotation)


class LiveView:
    """Bus messages of one robot -> Foxglove payloads. ``deploy`` switches the model (its
    description, joint names, transforms and PSD band); messages of another deployment get no
    names, transforms or band. Not thread-safe: call from one thread (or under a lock)."""

    def __init__(self, rate_hz: float = VIEW_RATE_HZ):
        if not (math.isfinite(rate_hz) and rate_hz > 0):
            raise InputError("live view rate_hz", f"must be a positive number, got {rate_hz!r}")
        self.period_s = 1.0 / rate_hz
        self.active: _Active | None = None
        self._last: dict[str, float] = {}  # topic -> log time of its last state-rate payload
        self._detected: Topology | None = None  # the chain the plant reported last (the bus)
        self._api: dict | None = None  # config_api's GET /topology answer, checked (None: not reachable)

    def deploy(self, spec: DeploymentSpec, t: float) -> list[Payload]:
        self.active = _Active(spec)
        self._last.clear()
        return self.robot(t)

    def robot(self, t: float) -> list[Payload]:
        """The active deployment's robot description and shapes (InputError before any deployment)."""
        if self.active is None:
            raise InputError("live view", "no deployment yet: no robot description")
        return [Payload(ROBOT_DESCRIPTION, compact_json({"data": self.active.description}, ROBOT_DESCRIPTION.topic), t),
                Payload(ROBOT_SHAPES, robot_shapes(self.active.segments, t).encode(), t)]

    def due(self, channel: ViewChannel, t: float) -> bool:
        """Whether a state-rate message at ``t`` would be sent (a receiver may skip decoding it)."""
        last = self._last.get(channel.topic)
        return last is None or not 0.0 <= t - last < self.period_s

    def _due(self, channel: ViewChannel, t: float) -> bool:
        if not self.due(channel, t):
            return False
        self._last[channel.topic] = t
        return True

    def _names(self, deployment_id: str, n: int) -> list[str]:
        a = self.active
        return a.names if a is not None and a.id == deployment_id and len(a.names) == n else []

    def state(self, msg: JointState, t: float) -> list[Payload]:
        if not self._due(JOINT_STATES, t):
            return []
        names = self._names(msg.deployment_id, msg.q.size)
        out = [Payload(JOINT_STATES, compact_json({"seq": msg.seq, "time": msg.time, "deployment_id": msg.deployment_id,
                                            "status": msg.status, "name": names, "position": msg.q.tolist(),
                                            "velocity": msg.qd.tolist()}, JOINT_STATES.topic), t)]
        if names:
            out.append(Payload(TRANSFORMS, self.transforms(msg.q, t).encode(), t))
        return out

    def transforms(self, q: np.ndarray, t: float) -> FrameTransforms:
        """The links' transforms at ``q``: Pinocchio's joint placements (parent -> child) for the
        revolute joints, the URDF origins for the fixed ones, stamped ``t``."""
        a = self.active
        pin.forwardKinematics(a.pm, a.data, np.asarray(q, dtype=float))
        stamp = Timestamp.from_epoch_secs(t)
        return FrameTransforms(transforms=[
            _transform(parent, child, a.data.liMi[jid].homogeneous if jid else T, stamp)
            for parent, child, jid, T in a.tree])

    def command(self, msg: TorqueCommand, t: float) -> list[Payload]:
        if not self._due(JOINT_COMMANDS, t):
            return []
        return [Payload(JOINT_COMMANDS, compact_json({"seq": msg.seq, "deployment_id": msg.deployment_id,
                                               "name": self._names(msg.deployment_id, msg.tau.size),
                                               "effort": msg.tau.tolist()}, JOINT_COMMANDS.topic), t)]

    def diagnostics(self, msg: Diagnostics, t: float) -> list[Payload]:
        a = self.active
        band = a.band if a is not None and a.id == msg.deployment_id else (None, None)
        error = (np.asarray(msg.q_d) - np.asarray(msg.q)).tolist() if msg.q and msg.q_d else []
        return [Payload(DIAGNOSTICS, compact_json({
            "time": msg.time, "deployment_id": msg.deployment_id, "mode": msg.mode, "error_norm": msg.error_norm,
            "joint_error": error, "kappa_c": msg.kappa_c, "kappa_eff": msg.kappa_eff, "rho_norm": msg.rho_norm,
            "one_plus_rho_norm": 1.0 + msg.rho_norm, "psd_max": msg.psd_max, "psd_band_min": band[0],
            "psd_band_max": band[1], "loop_us_p50": msg.loop_us_p50, "loop_us_p99": msg.loop_us_p99,
            "missed_deadlines": msg.missed_deadlines, "cycles": msg.cycles, "dropped": msg.dropped,
            "dropped_total": sum(msg.dropped.values()), "rate_limited": msg.rate_limited, "flags": msg.flags,
            "flag_counts": msg.flag_counts},
            DIAGNOSTICS.topic), t)]


    def identification(self, data: bytes, t: float) -> list[Payload]:
        """One window's report of mrrctl identify --live (JSON), checked against the channel's fields."""
        try:
            obj = json.loads(data)
        except ValueError:
            raise InputError("identification", "not JSON") from None
        fields_ = set(json.loads(IDENTIFICATION.schema)["properties"])
        if not isinstance(obj, dict) or set(obj) != fields_:
            raise InputError("identification", f"needs exactly the fields {sorted(fields_)}")
        return [Payload(IDENTIFICATION, compact_json(obj, IDENTIFICATION.topic), t)]

    def topology(self, msg: Topology, t: float) -> list[Payload]:
        """The chain the plant reports (on the bus)."""
        self._detected = msg
        return [self._topology(t)]

    def topology_state(self, answer: dict | None, t: float) -> list[Payload]:
        """config_api's GET /topology answer (None: not reachable); InputError naming a field it lacks."""
        self._api = None if answer is None else _checked_topology_state(answer)
        return [self._topology(t)]

    def _topology(self, t: float) -> Payload:
        """The newest chain of the plant's report and config_api's; what config_api made of it if it
        has seen it; the pending one, the policy and the drops from config_api."""
        d, api = self._detected, self._api
        row = None if api is None else api["detected"]
        shown = {"seq": 0, "detected": 0.0, "library": "", "modules": [], "source": ""} if d is None else \
            {"seq": d.seq, "detected": d.time, "library": d.library, "modules": list(d.modules), "source": d.source}
        seen = row is not None and row["detected"] >= shown["detected"]  # config_api has it (or a newer one)
        if seen:
            shown = {k: row[k] for k in ("seq", "detected", "library", "modules", "source")}
        pending = None if api is None else api["pending"]
        return Payload(TOPOLOGY, compact_json({
            **shown, "status": row["status"] if seen else None, "reason": row["reason"] if seen else None,
            "pending_seq": None if pending is None else pending["seq"],
            "pending_modules": [] if pending is None else pending["modules"],
            "policy": None if api is None else api["policy"],
            "dropped_total": None if api is None else sum(api["dropped"].values())}, TOPOLOGY.topic), t)


_TOPOLOGY_ROW = (("seq", int), ("detected", (int, float)), ("library", str), ("modules", list), ("source", str),
                 ("status", str), ("reason", (str, type(None))))


def _checked_topology_state(answer) -> dict:
    """The fields of a GET /topology answer the view shows, type-checked."""
    def check(value, types, where):
        if isinstance(value, bool) or not isinstance(value, types):
            raise InputError(f"GET /topology: {where}", f"unexpected value {value!r}")
        return value

    def row(value, where):
        if value is None:
            return None
        check(value, dict, where)
        out = {name: check(value.get(name), types, f"{where}.{name}") for name, types in _TOPOLOGY_ROW}
        for k, m in enumerate(out["modules"]):
            check(m, str, f"{where}.modules[{k}]")
        return out

    check(answer, dict, "answer")
    dropped = check(answer.get("dropped"), dict, "dropped")
    for reason, n in dropped.items():
        check(n, int, f"dropped.{reason}")
    return {"policy": check(answer.get("policy"), str, "policy"), "detected": row(answer.get("detected"), "detected"),
            "pending": row(answer.get("pending"), "pending"), "dropped": dropped}


# ---------------------------------------------------------------------------------------------
# The layout of these channels (deploy/foxglove/, written by services/layouts.py)
# ---------------------------------------------------------------------------------------------
_SERIES = {"enabled": True, "timestamp_method": "receiveTime"}  # what the older format needs of a series


def _plot(title: str, y_label: str, *series: tuple, by_index: bool = False) -> fl.PlotPanel:
    """A time plot of ``series`` = (field of /diagnostics, label[, line style])."""
    return fl.PlotPanel(title=title, config=fl.PlotConfig(
        y_axis_label=y_label, show_legend=True, x_axis_val="timestamp", paths=[
            fl.PlotSeries(value=f"{DIAGNOSTICS.topic}.{name}", label=label, line_style=style[0] if style else None,
                          array_expansion="byIndex" if by_index else None, **_SERIES)
            for name, label, *style in series]))


def _column(*panels) -> fl.SplitContainer:
    return fl.SplitContainer(direction="column", items=[fl.SplitItem(content=p) for p in panels])


def layout() -> fl.Layout:
    """The 3D panel (the URDF of /robot_description and the capsules of /robot_shapes, moved by /tf)
    beside plots like the paper's Figs. 7-9: the tracking error norm, the joint errors, kappa_C
    against 1 + ||rho||, max PSD_m in its band; under them the mode, loop latency, drops and the topology."""
    three_d = fl.ThreeDeePanel(title="robot: URDF and link capsules", config=fl.ThreeDeeConfig(
        follow_tf=WORLD_LINK, scene=fl.BaseRendererSceneSettings(transforms=fl.BaseRendererTransforms(show_label=False)),
        camera_state=fl.ThreeDeeCameraState(distance=3.0, phi=60.0, theta_offset=45.0,
                                                                  target_offset=[0.0, 0.0, 0.4], perspective=True),
        layers={"grid": fl.BaseRendererGridLayerSettings(instance_id="grid", label="grid", visible=True, order=1),
                "robot": fl.BaseRendererUrdfLayerSettings(
                    instance_id="robot", label="robot (URDF)", visible=True, order=2, source_type="topic",
                    topic=ROBOT_DESCRIPTION.topic, frame_prefix="", display_mode="auto", control_mode="transforms")},
        topics={ROBOT_SHAPES.topic: fl.BaseRendererSceneUpdateTopicSettings(visible=True)}))
    figures = _column(
        _plot("tracking error norm (Fig. 7)", "‖e‖ rad", ("error_norm", "‖e‖")),
        _plot("joint tracking errors (Fig. 8)", "e rad", ("joint_error", "e"), by_index=True),
        _plot("κ_C and 1 + ‖ρ‖ (Fig. 9)", "", ("kappa_c", "κ_C"), ("kappa_eff", "κ_eff"),
              ("one_plus_rho_norm", "1 + ‖ρ‖")),
        _plot("max PSD_m and its band (Fig. 9)", "N² m² / Hz", ("psd_max", "max PSD_m"),
              ("psd_band_min", "band min", "dashed"), ("psd_band_max", "band max", "dashed")))
    loop = _column(
        fl.StateTransitionsPanel(title="mode", config=fl.StateTransitionsConfig(paths=[
            fl.StateTransitionsSeries(value=f"{DIAGNOSTICS.topic}.mode", label="mode", **_SERIES)])),
        _plot("loop latency", "µs", ("loop_us_p50", "p50"), ("loop_us_p99", "p99")),
        _plot("drops and limits", "count", ("dropped_total", "dropped"), ("missed_deadlines", "missed deadlines"),
              ("rate_limited", "rate-limited cycles")),
        fl.RawMessagesPanel(title="topology: detected, pending, policy", config=fl.RawMessagesConfig(
            topic_path=TOPOLOGY.topic, expansion="all")))
    return fl.Layout(content=fl.SplitContainer(direction="row", items=[
        fl.SplitItem(proportion=2, content=fl.SplitContainer(direction="column", items=[
            fl.SplitItem(proportion=2, content=three_d), fl.SplitItem(content=loop)])),
        fl.SplitItem(proportion=3, content=figures)]))
