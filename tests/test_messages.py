"""Bus messages, keys and the Zenoh config loader: round trips and rejection of bad input."""
from __future__ import annotations

import math
from dataclasses import fields
from pathlib import Path

import msgpack
import numpy as np
import pytest
import zenoh
from hypothesis import given, settings
from hypothesis import strategies as st

from services import bus
from shared.core.errors import InputError
from shared.model.assembly import load_assembly
from shared.wire.keys import robot_keys
from shared.wire.messages import (MAX_BYTES, Diagnostics, DeploymentMsg, JointState, ReferenceSetpoint, TorqueCommand,
                                  TrajectoryRequest, decode, encode, flags_raised)

ZENOH_DIR = Path(__file__).resolve().parents[1] / "deploy" / "zenoh"


def _diagnostics(**kw) -> Diagnostics:
    d = dict(time=1.5, deployment_id="d1", mode="trajectory", kappa_c=2.0, kappa_eff=1.5, rho_norm=0.3,
             psd_max=None, error_norm=1e-3, loop_us_p50=80.0, loop_us_p99=200.0, missed_deadlines=0, cycles=10,
             dropped={"dof": 1}, flags=["reference_out_of_limits"], dof=2, q=[0.1, 0.2], q_d=[0.0, 0.3],
             flag_counts={"reference_out_of_limits": 3, "state_timeout": 1})
    d.update(kw)
    return Diagnostics(**d)


def _wire(msg) -> dict:
    """The map on the wire, decoded with plain msgpack (independent of shared.wire.messages.decode)."""
    return msgpack.unpackb(encode(msg), raw=False)


def _bad(raw: dict) -> bytes:
    return msgpack.packb(raw, use_bin_type=True)


SAMPLES = [
    JointState(7, 0.25, np.array([0.1, -0.2, 0.3]), np.array([1.0, 2.0, -3.0]), "dep-1"),
    TorqueCommand(7, np.array([1.5, -2.5, 0.0]), "dep-1"),
    ReferenceSetpoint(3, np.array([0.1, 0.2]), np.array([0.0, 0.1]), np.array([0.5, -0.5])),
    TrajectoryRequest("named", name="paper"),
    TrajectoryRequest("move", target=[0.1, 0.2, 0.3], duration_s=2.0),
    _diagnostics(),
    _diagnostics(psd_max=0.7, mode="fault", flags=[], dropped={}, flag_counts={}),
    _diagnostics(mode="idle", deployment_id="", dof=0, q=[], q_d=[]),  # before any deployment
    DeploymentMsg("dep-2", load_assembly("paper-5").to_dict(), {"rate_hz": 500.0}, {}, 1700000000.0),
]


@pytest.mark.parametrize("msg", SAMPLES, ids=lambda m: type(m).__name__)
def test_round_trip_keeps_every_field(msg):
    wire = _wire(msg)
    assert wire["v"] == 1 and isinstance(wire["type"], str)
    back = decode(encode(msg), type(msg))
    assert type(back) is type(msg)
    for f in fields(msg):
        a, b = getattr(msg, f.name), getattr(back, f.name)
        if isinstance(a, np.ndarray):
            assert isinstance(b, np.ndarray) and b.dtype == float
            np.testing.assert_array_equal(a, b)
            assert wire[f.name] == a.tolist()  # arrays travel as lists of floats
        else:
            assert a == b, f.name


def test_decoded_arrays_are_read_only():
    back = decode(encode(SAMPLES[0]), JointState)
    with pytest.raises(ValueError):
        back.q[0] = 1.0


@settings(max_examples=60, deadline=None)
@given(st.lists(st.floats(allow_nan=False, allow_infinity=False, width=64), min_size=1, max_size=12),
       st.integers(min_value=0, max_value=2 ** 63 - 1))
def test_joint_state_round_trip_is_bit_exact(values, seq):
    q = np.array(values)
    back = decode(encode(JointState(seq, 1.0, q, -q, "")), JointState, dof=q.size)
    assert back.seq == seq
    assert back.q.tobytes() == q.tobytes() and back.qd.tobytes() == (-q).tobytes()


def _state_map(**kw) -> dict:
    d = {"v": 1, "type": "joint_state", "seq": 1, "time": 0.5, "q": [0.0, 1.0], "qd": [0.0, 0.0],
         "deployment_id": "d"}
    d.update(kw)
    return d


@pytest.mark.parametrize("change, field, words", [
    ({"seq": 1.5}, "seq", "integer"),
    ({"seq": True}, "seq", "integer"),
    ({"seq": -1}, "seq", "non-negative"),
    ({"time": "now"}, "time", "number"),
    ({"time": math.inf}, "time", "finite"),
    ({"q": [0.0, math.nan]}, "q[1]", "finite"),
    ({"qd": [math.inf, 0.0]}, "qd[0]", "finite"),
    ({"q": [0.0, "1"]}, "q[1]", "number"),
    ({"q": [0.0, True]}, "q[1]", "number"),
    ({"q": "01"}, "q", "list"),
    ({"q": []}, "q", "non-empty"),
    ({"qd": [0.0]}, "qd", "differs from q"),
    ({"deployment_id": 3}, "deployment_id", "string"),
    ({"deployment_id": "x" * 300}, "deployment_id", "longer"),
    ({"extra": 1}, "extra", "unknown field"),
    ({"v": 2}, "v", "version"),
    ({"v": "1"}, "v", "version"),
    ({"type": "torque_command"}, "type", "expected 'joint_state'"),
])
def test_joint_state_rejects_bad_fields_naming_them(change, field, words):
    with pytest.raises(InputError) as e:
        decode(_bad(_state_map(**change)), JointState)
    assert e.value.where == "message joint_state"
    assert e.value.reason.startswith(f"{field}:"), e.value.reason
    assert words in e.value.reason


def test_missing_field_is_named():
    raw = _state_map()
    del raw["qd"]
    with pytest.raises(InputError, match=r"qd: missing"):
        decode(_bad(raw), JointState)


def test_lengths_must_match_the_robot_dof():
    data = encode(TorqueCommand(1, np.zeros(6), "d"))
    assert decode(data, TorqueCommand, dof=6).tau.shape == (6,)
    with pytest.raises(InputError, match=r"tau: length 6 does not match the robot's 4 joints"):
        decode(data, TorqueCommand, dof=4)


def test_reference_setpoint_lengths_all_equal():
    raw = {"v": 1, "type": "reference_setpoint", "seq": 0, "q": [0.0, 0.0], "qd": [0.0, 0.0], "qdd": [0.0]}
    with pytest.raises(InputError, match=r"qdd: length 1 differs from q \(2\)"):
        decode(_bad(raw), ReferenceSetpoint)


@pytest.mark.parametrize("payload, words", [
    (b"\xc1", "not well-formed msgpack"),  # 0xc1 is never used in msgpack
    (b"\x92\x01", "not well-formed msgpack"),  # truncated array
    (_bad({"v": 1, "type": "joint_state"}) + b"\x00", "not well-formed msgpack"),  # trailing bytes
    (_bad([1, 2]), "must be a msgpack map"),
    (b"\x00" * (MAX_BYTES + 1), "exceeds"),
    ("text", "must be bytes"),
])
def test_malformed_payloads_rejected(payload, words):
    with pytest.raises(InputError) as e:
        decode(payload, JointState)
    assert e.value.where == "message joint_state" and e.value.reason.startswith("payload:")
    assert words in e.value.reason


def test_oversize_message_refused_when_encoding():
    with pytest.raises(InputError, match="exceeds the 65536-byte limit"):
        encode(TorqueCommand(1, np.zeros(10_000), "d"))


def test_deployment_allows_one_mebibyte_and_checks_nested_floats():
    big = DeploymentMsg("d", {"name": "x", "blob": "y" * 200_000}, {}, {}, 0.0)
    assert decode(encode(big), DeploymentMsg).assembly["blob"] == "y" * 200_000
    raw = msgpack.unpackb(encode(SAMPLES[-1]), raw=False)
    raw["assembly"]["base_pose"][1][2] = math.nan
    with pytest.raises(InputError, match=r"assembly\.base_pose\[1\]\[2\]: must be finite"):
        decode(_bad(raw), DeploymentMsg)
    raw = msgpack.unpackb(encode(SAMPLES[-1]), raw=False)
    raw["settings"] = [1]
    with pytest.raises(InputError, match=r"settings: must be a map"):
        decode(_bad(raw), DeploymentMsg)


@pytest.mark.parametrize("kw, words", [
    ({"kind": "dance"}, "kind: 'dance' is not one of"),
    ({"kind": "named"}, "name: required"),
    ({"kind": "move"}, "target: required"),
    ({"kind": "hold", "duration_s": -1.0}, "duration_s: must be positive"),
    ({"kind": "move", "target": [0.0, math.nan]}, "target[1]: must be a finite number"),
])
def test_trajectory_request_checks(kw, words):
    with pytest.raises(InputError) as e:
        decode(encode(TrajectoryRequest(**kw)), TrajectoryRequest)
    assert words in str(e.value)


def test_trajectory_target_length_checked_against_dof():
    data = encode(TrajectoryRequest("move", target=[0.0, 0.1]))
    with pytest.raises(InputError, match="target: length 2"):
        decode(data, TrajectoryRequest, dof=6)


@pytest.mark.parametrize("kw, words", [
    ({"mode": "running"}, "mode: 'running' is not one of"),
    ({"q": [0.0], "q_d": [0.0]}, "q: length 1 does not match dof = 2"),
    ({"q": [], "q_d": [0.0, 1.0]}, "q_d: length 2 differs from q (0)"),
    ({"dropped": {"dof": -1}}, "dropped.dof: must be a non-negative integer"),
    ({"flags": ["ok", 3]}, "flags[1]: must be a string"),
    ({"flag_counts": {"state_timeout": -1}}, "flag_counts.state_timeout: must be a non-negative integer"),
    ({"flag_counts": {"state_timeout": 1.5}}, "flag_counts.state_timeout: must be a non-negative integer"),
    ({"flag_counts": ["state_timeout"]}, "flag_counts: must be a map of name -> count, got list"),
    ({"kappa_c": math.nan}, "kappa_c: must be finite"),
])
def test_diagnostics_checks(kw, words):
    with pytest.raises(InputError) as e:
        decode(encode(_diagnostics(**kw)), Diagnostics)
    assert words in str(e.value)


def test_diagnostics_without_flag_counts_as_an_older_controller_sends_them():
    """flag_counts is optional on the wire (added within version 1): absent -> {}, a fresh map each time."""
    wire = _wire(_diagnostics())
    del wire["flag_counts"]
    a, b = decode(_bad(wire), Diagnostics), decode(_bad(wire), Diagnostics)
    assert a.flag_counts == {} and a.flag_counts is not b.flag_counts and a.flags == ["reference_out_of_limits"]


def test_flags_raised_between_two_samples_from_their_counts():
    before = _diagnostics(flags=[], flag_counts={"state_timeout": 2, "deployment_rejected": 1})
    after = _diagnostics(flags=[], flag_counts={"state_timeout": 4, "deployment_rejected": 1, "trajectory_refused": 1})
    assert flags_raised(before, after) == {"state_timeout": 2, "trajectory_refused": 1}  # flags of neither list them
    assert flags_raised(after, after) == {}
    restarted = _diagnostics(flags=["state_timeout"], flag_counts={"state_timeout": 1})  # counting from 0 again
    assert flags_raised(after, restarted) == {"state_timeout": 1}
    assert flags_raised(None, after) == {} and flags_raised(None, restarted) == {"state_timeout": 1}  # no earlier one


def test_unknown_message_class_refused():
    with pytest.raises(InputError, match="not a message class"):
        decode(b"\x80", dict)


# ---------------------------------------------------------------------------------------------
# keys
# ---------------------------------------------------------------------------------------------
def test_keys_live_under_the_robot_name():
    k = robot_keys("arm_2-b")
    assert (k.state, k.command, k.diagnostics, k.deployment, k.reference, k.trajectory) == (
        "mrrctl/arm_2-b/state", "mrrctl/arm_2-b/command", "mrrctl/arm_2-b/diagnostics",
        "mrrctl/arm_2-b/deployment", "mrrctl/arm_2-b/reference", "mrrctl/arm_2-b/trajectory")
    assert k.alive("controller") == "mrrctl/arm_2-b/alive/controller"
    assert zenoh.KeyExpr(k.alive_any).intersects(zenoh.KeyExpr(k.alive("plant")))
    assert not zenoh.KeyExpr(robot_keys("other").alive_any).intersects(zenoh.KeyExpr(k.alive("plant")))
    with pytest.raises(InputError, match="unknown service"):
        k.alive("db")


@pytest.mark.parametrize("name", ["", "a/b", "a*", "x" * 65, "é", "a b", None, 3])
def test_bad_robot_names(name):
    with pytest.raises(InputError) as e:
        robot_keys(name)
    assert e.value.where == "robot name"


# ---------------------------------------------------------------------------------------------
# Zenoh config loading (sessions themselves are exercised in test_services_loop.py)
# ---------------------------------------------------------------------------------------------
@pytest.mark.parametrize("path", sorted(ZENOH_DIR.glob("*.json5")), ids=lambda p: p.name)
def test_every_shipped_config_is_accepted_by_zenoh(path):
    assert isinstance(bus.zenoh_config(path), zenoh.Config)


def test_port_override_replaces_fixed_ports_only(monkeypatch):
    monkeypatch.delenv(bus.CONFIG_ENV, raising=False)
    monkeypatch.setenv(bus.PORT_ENV, "23456")
    d = bus.load_config()
    assert d["connect"]["endpoints"] == ["tcp/127.0.0.1:23456"]
    assert d["listen"]["endpoints"][0] == "tcp/127.0.0.1:0"
    assert d["listen"]["endpoints"][1].startswith("tcp/127.0.0.1:23456#exit_on_failure=false")
    assert bus.load_config(port=30000)["connect"]["endpoints"] == ["tcp/127.0.0.1:30000"]  # argument wins
    monkeypatch.setenv(bus.PORT_ENV, "70000")
    with pytest.raises(InputError, match="MRRCTL_ZENOH_PORT: '70000' is not a TCP port"):
        bus.load_config()


def test_config_env_and_names(monkeypatch, tmp_path):
    monkeypatch.delenv(bus.PORT_ENV, raising=False)
    monkeypatch.setenv(bus.CONFIG_ENV, "router")
    assert bus.load_config()["mode"] == "router"
    assert bus.load_config("client-of-router")["mode"] == "client"  # the argument wins over the env
    bad = tmp_path / "bad.json5"
    bad.write_text("{mode: ")
    with pytest.raises(InputError, match="not valid JSON5"):
        bus.load_config(bad)
    bad.write_text("{mode: 'sideways'}")
    with pytest.raises(InputError, match="zenoh config bad.json5"):
        bus.zenoh_config(bad)
    with pytest.raises(InputError, match="file not found"):
        bus.load_config(tmp_path / "missing.json5")
