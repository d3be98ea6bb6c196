"""Hostile bus input: every decoder of shared.wire.messages either returns a valid message or raises
InputError (never another exception), and running services drop garbage, count it and keep control."""
from __future__ import annotations

import math
import threading
import time

import msgpack
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from services import bus
from shared.core.errors import InputError
from shared.model.assembly import load_assembly
from shared.model.robot import build_model
from shared.wire.keys import robot_keys
from shared.wire.messages import (MAX_BYTES, PLANT_STATUSES, Diagnostics, DeploymentMsg, JointState, ReferenceSetpoint,
                                  ReconfigureRequest, ResumeRequest, Topology, TorqueCommand, TrajectoryRequest, decode,
                                  encode)
from stacks import scenario_deployment, service_processes
from waiting import Recorder, wait_for

CLASSES = (JointState, TorqueCommand, ReferenceSetpoint, TrajectoryRequest, Diagnostics, DeploymentMsg,
           ResumeRequest, Topology, ReconfigureRequest)
TYPE_NAMES = {JointState: "joint_state", TorqueCommand: "torque_command", ReferenceSetpoint: "reference_setpoint",
              TrajectoryRequest: "trajectory_request", Diagnostics: "diagnostics", DeploymentMsg: "deployment",
              ResumeRequest: "resume_request", Topology: "topology", ReconfigureRequest: "reconfigure_request"}
VALID = {  # one valid wire map per class, written out by hand (not produced by encode)
    JointState: {"v": 1, "type": "joint_state", "seq": 3, "time": 0.5, "q": [0.1, 0.2], "qd": [0.0, -1.0],
                 "deployment_id": "d", "status": "ok"},
    TorqueCommand: {"v": 1, "type": "torque_command", "seq": 3, "tau": [1.0, -2.0], "deployment_id": "d"},
    ReferenceSetpoint: {"v": 1, "type": "reference_setpoint", "seq": 1, "q": [0.1, 0.2], "qd": [0.0, 0.0],
                        "qdd": [0.0, 0.0]},
    TrajectoryRequest: {"v": 1, "type": "trajectory_request", "kind": "move", "name": None, "target": [0.1, 0.2],
                        "duration_s": 2.0},
    Diagnostics: {"v": 1, "type": "diagnostics", "time": 1.0, "deployment_id": "d", "mode": "hold",
                  "kappa_c": 1.0, "kappa_eff": 2.0, "rho_norm": 0.5, "psd_max": None, "error_norm": 0.0,
                  "loop_us_p50": 1.0, "loop_us_p99": 2.0, "missed_deadlines": 0, "cycles": 5,
                  "dropped": {"invalid": 2}, "flags": [], "dof": 2, "q": [0.0, 0.1], "q_d": [0.0, 0.1]},
    DeploymentMsg: {"v": 1, "type": "deployment", "id": "d", "assembly": {"name": "x", "modules": [1, 2.5]},
                    "settings": {}, "plant": {}, "created": 0.0},
    ResumeRequest: {"v": 1, "type": "resume_request", "reason": "operator"},
    Topology: {"v": 1, "type": "topology", "seq": 2, "time": 1.7e9, "library": "improv", "modules": ["1", "21"],
               "source": "plant_sim"},
    ReconfigureRequest: {"v": 1, "type": "reconfigure_request", "modules": ["1", "21"], "library": "improv"},
}

# any msgpack value: scalars of every wire type, nested lists and maps
wire_ints = st.integers(-2 ** 63, 2 ** 64 - 1)  # what msgpack can carry
scalars = st.one_of(st.none(), st.booleans(), wire_ints, st.floats(width=64),
                    st.floats(width=32), st.text(max_size=40), st.binary(max_size=40))
trees = st.recursive(scalars, lambda inner: st.one_of(
    st.lists(inner, max_size=6), st.dictionaries(st.one_of(st.text(max_size=12), wire_ints), inner, max_size=6)),
    max_leaves=40)
FUZZ = settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])


def _pack(value) -> bytes:
    return msgpack.packb(value, use_bin_type=True)


def _decode_or_input_error(data: bytes, cls, dof=None):
    """decode's contract: a valid message of ``cls`` or InputError; anything else fails the test."""
    try:
        msg = decode(data, cls, dof)
    except InputError as e:
        assert str(e), "an InputError must say what is wrong"
        return None
    assert type(msg) is cls
    _check_valid(msg, dof)
    return msg


def _check_valid(msg, dof) -> None:
    """What a decoded message guarantees, checked field by field."""
    lengths = set()
    for name, value in vars(msg).items():
        if isinstance(value, np.ndarray):
            assert value.dtype == float and value.ndim == 1 and np.isfinite(value).all(), name
            lengths.add(value.size)
        elif isinstance(value, float):  # Diagnostics.xi_bound: left out on the wire is a void bound, NaN
            assert math.isfinite(value) or (name == "xi_bound" and math.isnan(value)), name
    assert len(lengths) <= 1
    if dof is not None and lengths:
        assert lengths == {dof}
    if isinstance(msg, JointState):
        assert msg.status in PLANT_STATUSES


@pytest.mark.parametrize("cls", CLASSES, ids=lambda c: c.__name__)
def test_hand_written_valid_maps_decode(cls):
    msg = decode(_pack(VALID[cls]), cls)
    for name, value in VALID[cls].items():
        if name not in ("v", "type"):
            got = getattr(msg, name)
            assert (list(got) if isinstance(got, np.ndarray) else got) == value, name


@pytest.mark.parametrize("cls", CLASSES, ids=lambda c: c.__name__)
@FUZZ
@given(data=st.binary(max_size=512))
def test_random_bytes(cls, data):
    _decode_or_input_error(data, cls)


@pytest.mark.parametrize("cls", CLASSES, ids=lambda c: c.__name__)
@FUZZ
@given(tree=trees)
def test_random_msgpack_trees(cls, tree):
    _decode_or_input_error(_pack(tree), cls)
    # the same tree under a correct header, so that the field checks (not just the header) are fuzzed
    if isinstance(tree, dict):
        _decode_or_input_error(_pack({**tree, "v": 1, "type": TYPE_NAMES[cls]}), cls)


@pytest.mark.parametrize("cls", CLASSES, ids=lambda c: c.__name__)
@FUZZ
@given(data=st.data())
def test_mutated_valid_messages(cls, data):
    raw = dict(VALID[cls])
    fields_ = [k for k in raw if k not in ("v", "type")]
    for _ in range(data.draw(st.integers(1, 3))):
        action = data.draw(st.sampled_from(("replace", "delete", "add", "element")))
        if action == "replace" and fields_:
            raw[data.draw(st.sampled_from(fields_))] = data.draw(trees)
        elif action == "delete":
            raw.pop(data.draw(st.sampled_from(sorted(raw))), None)
        elif action == "add":
            raw[data.draw(st.text(max_size=8))] = data.draw(trees)
        else:  # one array element or list entry replaced by anything (NaN, inf, str, huge int, nil...)
            lists = [k for k in fields_ if isinstance(raw.get(k), list) and raw[k]]
            if lists:
                k = data.draw(st.sampled_from(lists))
                raw[k] = list(raw[k])
                raw[k][data.draw(st.integers(0, len(raw[k]) - 1))] = data.draw(scalars)
    dof = data.draw(st.sampled_from((None, 2, 3)))
    _decode_or_input_error(_pack(raw), cls, dof)


@pytest.mark.parametrize("cls", CLASSES, ids=lambda c: c.__name__)
@FUZZ
@given(data=st.data())
def test_truncated_and_flipped_bytes(cls, data):
    payload = bytearray(_pack(VALID[cls]))
    if data.draw(st.booleans()):
        payload = payload[:data.draw(st.integers(0, len(payload)))]
    for _ in range(data.draw(st.integers(0, 4))):
        if payload:
            payload[data.draw(st.integers(0, len(payload) - 1))] = data.draw(st.integers(0, 255))
    _decode_or_input_error(bytes(payload), cls)


@pytest.mark.parametrize("cls", CLASSES, ids=lambda c: c.__name__)
def test_oversized_payloads_refused_before_parsing(cls):
    limit = 1024 * 1024 if cls is DeploymentMsg else MAX_BYTES
    with pytest.raises(InputError, match="exceeds"):
        decode(b"\x90" * (limit + 1), cls)


def test_joint_state_status_is_optional_and_checked():
    old = {k: v for k, v in VALID[JointState].items() if k != "status"}  # a v1 sender before the field
    assert decode(_pack(old), JointState).status == "ok"
    assert decode(_pack({**old, "status": "safe_stop"}), JointState).status == "safe_stop"
    with pytest.raises(InputError, match="status"):
        decode(_pack({**old, "status": "on_fire"}), JointState)
    with pytest.raises(InputError, match="status"):
        decode(_pack({**old, "status": None}), JointState)
    assert decode(encode(ResumeRequest()), ResumeRequest).reason == ""


# ---------------------------------------------------------------------------------------------
# Running services under a flood of garbage
# ---------------------------------------------------------------------------------------------
@pytest.fixture
def stack(tmp_path):
    with service_processes(tmp_path) as s:
        yield s


def _garbage(rng: np.random.Generator, dof: int, deployment_id: str) -> list[bytes]:
    """One round of hostile samples for every kind of input of the services."""
    nan = np.full(dof, np.nan)
    ok = np.zeros(dof)
    return [
        rng.bytes(int(rng.integers(0, 200))),  # random bytes
        b"\xc1",  # a reserved msgpack byte
        _pack([1, 2, 3]),  # well-formed, not a map
        _pack({**VALID[JointState], "q": ["a", "b"]}),  # wrong types
        b"\x90" * (MAX_BYTES + 10),  # oversized
        _pack({"v": 1, "type": "joint_state", "seq": 1, "time": 0.0, "q": [float("nan")] * dof,
               "qd": [0.0] * dof, "deployment_id": deployment_id}),  # NaN (built by hand: encode refuses nothing)
        encode(JointState(10 ** 9, 0.0, ok, ok, "another-deployment")),  # another deployment
        encode(JointState(1, 0.0, np.zeros(dof + 2), np.zeros(dof + 2), deployment_id)),  # wrong length
        encode(JointState(0, 0.0, ok, ok, deployment_id)),  # out of order (seq 0 < the running seq)
        encode(TorqueCommand(10 ** 12, np.full(dof, 1e9), deployment_id)),  # a seq from the future, huge torque
        encode(TorqueCommand(1, ok, "another-deployment")),
        _pack({"v": 1, "type": "torque_command", "seq": 1, "tau": list(nan), "deployment_id": deployment_id}),
        _pack({"v": 2, "type": "resume_request"}),
    ]


def test_services_survive_a_garbage_flood_and_keep_control(stack):
    robot, keys = "hostile", robot_keys("hostile")
    stack.plant(robot, "realtime")
    stack.controller(robot, "realtime")
    session = stack.session
    diags = Recorder(session, keys.diagnostics, Diagnostics)
    commands = Recorder(session, keys.command, TorqueCommand)
    for service in ("plant", "controller"):
        assert bus.wait_alive(session, keys.alive(service), 40.0)
    session.put(keys.deployment, encode(scenario_deployment("dep-h", "paper-1")))
    before = wait_for(lambda: diags.last(lambda d: d.deployment_id == "dep-h" and d.cycles > 200), "control running")
    stop, rounds = threading.Event(), [0]

    def flood():
        rng = np.random.default_rng(0)
        pubs = [session.declare_publisher(k) for k in (keys.state, keys.command, keys.reference, keys.trajectory,
                                                       keys.resume, keys.deployment)]
        while not stop.is_set():
            for payload in _garbage(rng, 4, "dep-h"):
                for pub in pubs:
                    pub.put(payload)
            rounds[0] += 1
            time.sleep(0.002)

    flooder = threading.Thread(target=flood)
    flooder.start()
    try:  # the flood lasts until the controller has run 1000 cycles (2 s) under it
        during = wait_for(lambda: rounds[0] > 50 and diags.last(lambda d: d.cycles > before.cycles + 1000),
                          "control under the flood")
    finally:
        stop.set()
        flooder.join()
    after = wait_for(lambda: diags.last(lambda d: d.cycles > during.cycles + 250), "control after the flood")
    assert rounds[0] > 50
    for name, procs in stack.procs.items():
        assert all(p.poll() is None for p in procs), f"{name} died under the flood"
    assert after.deployment_id == "dep-h" and after.mode == "hold" and after.error_norm < 0.01
    for reason in ("invalid", "deployment", "dof", "out_of_order"):
        assert after.dropped.get(reason, 0) >= rounds[0] // 2, (reason, after.dropped)
    # every command that reached the bus from the controller was finite and within the limits
    limit = build_model(load_assembly("paper-1")).limits.torque
    mine = [c for c in commands.items if c.deployment_id == "dep-h" and c.seq < 10 ** 9]
    assert mine and all(np.isfinite(c.tau).all() and np.all(np.abs(c.tau) <= limit) for c in mine)
    # the plant counted what it refused (logged every second)
    plant_log = wait_for(lambda: (log := stack.log(f"plant-{robot}")) and '"invalid"' in log and log, "plant counts")
    assert '"deployment_id"' in plant_log and "seq_ahead" in plant_log
    assert not [e for e in diags.errors], diags.errors[:3]

