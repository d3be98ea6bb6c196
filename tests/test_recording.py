"""MCAP recordings (services/telemetry/recording.py, ``mrrctl record``): read back with the mcap reader, counts
and values per channel, times, the JSON schemas checked with jsonschema_rs, and the live view's
channels (transforms decoded with the protobuf schema in the file)."""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from dataclasses import asdict, replace
from pathlib import Path

import jsonschema_rs
import msgpack
import numpy as np
import pytest
from mcap.reader import make_reader

from services.bus import open_session
from cli import main
from services.telemetry.app_schema import app_schema_problems
from services.telemetry.live_view import TRANSFORMS
from services.telemetry.recording import RUN_GAP_S, Recorder, record_run
from shared.core.errors import InputError
from shared.runtime.deployment import deployment_spec, local_spec
from shared.sim.plant import Plant
from shared.sim.simulation import load_scenario, run_scenario
from shared.wire.keys import robot_keys
from shared.wire.messages import Diagnostics, JointState, Topology, TorqueCommand, decode, encode
from stacks import free_port, scenario_deployment
from test_view import protobuf_class, urdf_tool_pose, world_poses
from waiting import Collector, wait_for

ROOT = Path(__file__).resolve().parents[1]


def _diagnostics(t: float, psd) -> Diagnostics:
    return Diagnostics(time=t, deployment_id="d1", mode="trajectory", kappa_c=40.0 + t, kappa_eff=41.0, rho_norm=0.5,
                       psd_max=psd, error_norm=1e-3 * t, loop_us_p50=80.0, loop_us_p99=150.0, missed_deadlines=0,
                       cycles=int(t * 500), dropped={"dof": 2}, flags=["saturated"], dof=2, q=[0.1, t], q_d=[0.2, t],
                       flag_counts={"saturated": int(t * 100)})


def _read(path: Path) -> dict:
    """topic -> [(schema, channel, message, decoded)] in log-time order: JSON decoded, protobuf by
    the message class of the channel's schema."""
    out, classes = {}, {}
    with open(path, "rb") as f:
        reader = make_reader(f)
        for schema, channel, message in reader.iter_messages():
            if channel.message_encoding == "json":
                decoded = json.loads(message.data)
            else:
                assert channel.message_encoding == schema.encoding == "protobuf", channel.topic
                if schema.name not in classes:
                    classes[schema.name] = protobuf_class(schema.name, schema.data)
                decoded = classes[schema.name].FromString(message.data)
            out.setdefault(channel.topic, []).append((schema, channel, message, decoded))
    return out


def _interrupt(proc: subprocess.Popen) -> None:
    """A `mrrctl record` still running (the test failed before it ended): SIGINT, as Ctrl-C."""
    if proc.poll() is None:
        proc.send_signal(signal.SIGINT)
        proc.wait(timeout=30)


def _bus_counts(records: dict) -> dict:
    return {t: len(v) for t, v in records.items() if t.startswith("mrrctl/")}


def _check_schemas(records: dict) -> None:
    for topic, items in records.items():
        schema, channel = items[0][0], items[0][1]
        if schema.encoding == "protobuf":
            continue  # the transforms, the shapes: decoded by _read with their schema
        assert schema.encoding == "jsonschema" and channel.message_encoding == "json", topic
        document = json.loads(schema.data)
        assert jsonschema_rs.meta.is_valid(document), topic
        assert app_schema_problems(document) == [], topic  # one that Foxglove and Lichtblick parse
        validator = jsonschema_rs.validator_for(document)
        for _, _, _, obj in items:
            validator.validate(obj)
        broken = {**items[0][3], "unexpected": 1}
        assert not validator.is_valid(broken)  # the schemas are closed: they describe every field


def test_recorder_writes_one_channel_per_key_with_the_messages_and_their_times(tmp_path):
    path = tmp_path / "run.mcap"
    states = [JointState(k, 0.002 * k, np.array([0.1 * k, -0.2]), np.array([1.0, 2.0 * k]), "d1") for k in range(1, 6)]
    with Recorder(path, robot="arm1") as rec:
        for k, s in enumerate(states):
            rec.state(s, 100.0 + k)
            rec.command(TorqueCommand(s.seq, np.array([float(k), -1.5]), "d1"), 100.5 + k)
        rec.command(TorqueCommand(999, np.array([0.0, 0.0]), "d1"), 200.0)  # answers no recorded state
        rec.diagnostics(_diagnostics(0.5, None), 101.0)
        rec.diagnostics(_diagnostics(1.0, 0.25), 102.0)
        rec.state(states[0], 5.0, robot="arm2")
    records = _read(path)
    keys, other = robot_keys("arm1"), robot_keys("arm2")
    assert _bus_counts(records) == {keys.state: 5, keys.command: 6, keys.diagnostics: 2, other.state: 1}
    # the live view's channels, without a deployment: no description, no transforms, no joint names
    assert set(records) - set(_bus_counts(records)) == {"/joint_states", "/joint_commands", "/diagnostics"}
    assert all(obj["name"] == [] for *_, obj in records["/joint_states"]) and len(records["/diagnostics"]) == 2
    for k, (_, _, message, obj) in enumerate(records[keys.state]):
        assert obj == {"seq": k + 1, "time": 0.002 * (k + 1), "q": [0.1 * (k + 1), -0.2], "qd": [1.0, 2.0 * (k + 1)],
                       "deployment_id": "d1", "status": "ok"}
        assert message.log_time == round((100.0 + k) * 1e9)
        assert message.publish_time == round(0.002 * (k + 1) * 1e9)
    commands = records[keys.command]
    for k, (_, _, message, obj) in enumerate(commands[:5]):
        assert obj == {"seq": k + 1, "tau": [float(k), -1.5], "deployment_id": "d1"}
        assert message.publish_time == round(0.002 * (k + 1) * 1e9)  # the time of the state it answers
    assert commands[5][2].publish_time == commands[5][2].log_time == round(200.0 * 1e9)
    diagnostics = [obj for _, _, _, obj in records[keys.diagnostics]]
    assert diagnostics[0] == {k: v for k, v in asdict(_diagnostics(0.5, None)).items() if k != "psd_max"}  # none yet
    assert diagnostics[1]["psd_max"] == 0.25 and diagnostics[1]["kappa_c"] == 41.0
    _check_schemas(records)


def test_recorder_refuses_what_json_or_mcap_cannot_hold(tmp_path):
    with Recorder(tmp_path / "bad.mcap") as rec:
        with pytest.raises(InputError, match="not finite"):
            rec.state(JointState(1, 0.0, np.array([np.nan]), np.array([0.0]), ""), 1.0)
        with pytest.raises(InputError, match="time must be"):
            rec.state(JointState(1, -1.0, np.array([0.0]), np.array([0.0]), ""), 1.0)
    with pytest.raises(InputError, match="robot name"):
        Recorder(tmp_path / "bad-name.mcap", robot="no spaces")


def _publishers(session, keys):
    return {name: session.declare_publisher(getattr(keys, name)) for name in ("state", "command", "diagnostics")}


def test_mrrctl_record_writes_what_the_bus_carried(tmp_path):
    port = free_port()
    out = tmp_path / "live.mcap"
    env = {**os.environ, "MRRCTL_ZENOH_PORT": str(port), "PYTHONUNBUFFERED": "1"}
    states, count = 12, 12 + 12 + 3
    # the recorder starts first and holds the bus anchor
    proc = subprocess.Popen([sys.executable, "-c", "import sys; from cli import main; sys.exit(main())",
                             "record", str(out), "--robot", "rec1", "--count", str(count)],
                            cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        assert "mrrctl record:" in proc.stderr.readline()  # subscribed (its session is up)
        session = open_session(port=port)
        keys = robot_keys("rec1")
        pubs = _publishers(session, keys)
        wait_for(lambda: all(p.matching_status.matching for p in pubs.values()), timeout_s=20.0)
        # a controller's view of the states: a second session's subscriber, known to this session once
        # a query reaches the queryable it declared after the subscriber
        observer = open_session(port=port)
        arrived = Collector(observer, keys.state, lambda data: decode(data, JointState))
        probe = observer.declare_queryable(f"{keys.state}/probe", lambda query: query.reply(query.key_expr, b""))
        wait_for(lambda: any(r.ok is not None for r in session.get(f"{keys.state}/probe", timeout=1.0)),
                 "the observer's subscriber known to this session")
        before = time.time()
        pubs["state"].put(msgpack.packb({"v": 1, "type": "joint_state", "seq": 1}))  # invalid: not recorded
        for k in range(1, states + 1):
            pubs["state"].put(encode(JointState(k, 0.002 * k, np.array([0.01 * k, 0.3]), np.array([0.5, 0.0]), "d1")))
        # as a controller does, answer each state after it arrived (keys are not ordered)
        wait_for(lambda: len(arrived.items) >= states, "the states over the bus")
        arrived.close()
        probe.undeclare()
        observer.close()
        for k in range(1, states + 1):
            pubs["command"].put(encode(TorqueCommand(k, np.array([1.0 + k, -2.0]), "d1")))
        for k in range(3):
            pubs["diagnostics"].put(encode(_diagnostics(0.5 * k, None if k == 0 else 0.1 * k)))
        stdout, stderr = proc.communicate(timeout=60)
        after = time.time()
        session.close()
    finally:
        _interrupt(proc)
    assert proc.returncode == 0, stderr
    summary = json.loads(stdout.strip().splitlines()[-1])
    assert summary["rejected"] == {"state": 1, "command": 0, "diagnostics": 0, "deployment": 0, "topology": 0}
    records = _read(out)
    assert _bus_counts(records) == {keys.state: states, keys.command: states, keys.diagnostics: 3}
    assert summary["counts"] == {t: len(v) for t, v in records.items()}
    assert [obj["q"] for *_, obj in records[keys.state]] == [[0.01 * k, 0.3] for k in range(1, states + 1)]
    assert [obj["tau"] for *_, obj in records[keys.command]] == [[1.0 + k, -2.0] for k in range(1, states + 1)]
    assert [obj.get("psd_max") for *_, obj in records[keys.diagnostics]] == [None, 0.1, 0.2]  # the first: left out
    for topic in _bus_counts(records):
        for _, _, message, obj in records[topic]:
            assert before * 1e9 <= message.log_time <= after * 1e9, topic  # receive time
            if topic == keys.command:  # the time of the state it answers
                assert message.publish_time == round(0.002 * obj["seq"] * 1e9)
            else:
                assert message.publish_time == round(obj["time"] * 1e9)
    _check_schemas(records)


def test_mrrctl_record_checks_its_arguments(tmp_path, capsys):
    assert main(["record", str(tmp_path / "x.json")]) == 2
    assert "must end in .mcap" in capsys.readouterr().err
    assert main(["record", str(tmp_path / "x.mcap"), "--duration", "0"]) == 2
    assert "--duration" in capsys.readouterr().err
    assert main(["record", str(tmp_path / "missing" / "x.mcap")]) == 2
    assert "does not exist" in capsys.readouterr().err


def test_mrrctl_sim_record_holds_each_run_as_the_bus_would(tmp_path, capsys):
    out = tmp_path / "sim.mcap"
    assert main(["sim", "paper-payload-disturbance", "--duration", "0.4", "--seed", "3", "--json",
                 "--record", str(out)]) == 0
    assert json.loads(capsys.readouterr().out)["recording"] == str(out)
    scenario = load_scenario("paper-payload-disturbance")
    results = run_scenario(scenario, duration_s=0.4, seed=3)  # the same runs, simulated again here
    records = _read(out)
    steps = 200  # 0.4 s at 500 Hz
    for r in results:
        keys = robot_keys(f"paper-5-{r.controller}")
        assert [len(records[k]) for k in (keys.state, keys.command, keys.diagnostics)] == [steps, steps, steps // 10]
        states = [obj for *_, obj in records[keys.state]]
        commands = [obj for *_, obj in records[keys.command]]
        diagnostics = [obj for *_, obj in records[keys.diagnostics]]
        assert [s["seq"] for s in states] == [c["seq"] for c in commands] == list(range(1, steps + 1))
        np.testing.assert_array_equal([c["tau"] for c in commands], r.tau)
        np.testing.assert_array_equal([s["time"] for s in states], r.t)
        # the states are measurements: the true positions plus the plant's sigma_q = 4e-4 rad noise
        noise = np.array([s["q"] for s in states]) - r.q_true
        assert 0.85 * 4e-4 < noise.std() < 1.15 * 4e-4 and abs(noise.mean()) < 1e-4
        np.testing.assert_allclose([d["error_norm"] for d in diagnostics], np.linalg.norm(r.e[::10], axis=1),
                                   rtol=1e-12)
        np.testing.assert_array_equal([d["kappa_c"] for d in diagnostics], r.kappa_c[::10])
        assert all(d["deployment_id"] == f"paper-5/{r.controller}" for d in diagnostics)
        for flag in ("rate_limited", "saturated"):  # counted over every cycle, not only the recorded ones
            assert [d["flag_counts"].get(flag, 0) for d in diagnostics] == np.cumsum(getattr(r, flag))[::10].tolist()
    # the live view's channels: the runs one after another, each deployed; the transforms at each
    # joint state's time are the URDF's kinematics at its position; the diagnostics carry the run's band
    descriptions = records["/robot_description"]
    assert [m.log_time for _, _, m, _ in descriptions] == [round(k * (0.4 + RUN_GAP_S) * 1e9)
                                                          for k in range(len(results))]
    urdf = descriptions[0][3]["data"]
    states = {m.log_time: obj for _, _, m, obj in records["/joint_states"]}
    transforms = records[TRANSFORMS.topic]
    assert len(transforms) >= len(results) * 0.4 * 50 * 0.9  # thinned to the view's 50 Hz
    for _, _, message, tf in transforms:
        np.testing.assert_allclose(world_poses(tf)["tool"], urdf_tool_pose(urdf, states[message.log_time]["position"]),
                                   atol=1e-9)
    for r in results:
        view = [obj for *_, obj in records["/diagnostics"] if obj["deployment_id"] == f"paper-5/{r.controller}"]
        assert len(view) == steps // 10
        assert [(d.get("psd_band_min"), d.get("psd_band_max")) for d in view] == \
            [r.psd_band or (None, None)] * len(view)
        np.testing.assert_array_equal([d["one_plus_rho_norm"] for d in view], 1.0 + r.rho_norm[::10])
    _check_schemas(records)
    assert main(["sim", "panda", "--duration", "0.1", "--record", str(tmp_path / "x.txt")]) == 2
    assert "--record" in capsys.readouterr().err


def test_offline_recording_refuses_a_plant_that_is_not_the_runs(tmp_path):
    scenario = load_scenario("paper-payload-disturbance")
    result = run_scenario(scenario, duration_s=0.05, seed=3)[0]
    other = Plant(scenario.assemblies[0], replace(scenario.plant, payload_kg=0.0))  # the run had 2 kg
    settings = replace(scenario.control, controller=result.controller)
    spec = local_spec(f"paper-5/{result.controller}", scenario.assemblies[0], settings)
    with Recorder(tmp_path / "x.mcap") as rec:
        with pytest.raises(InputError, match="departs from the run"):
            record_run(rec, result, other, spec)
        with pytest.raises(InputError, match="is not the run's"):
            record_run(rec, result, other, local_spec("another", scenario.assemblies[0], settings))


def test_mrrctl_record_follows_the_deployment_for_the_live_view_channels(tmp_path):
    port = free_port()
    out = tmp_path / "deployed.mcap"
    env = {**os.environ, "MRRCTL_ZENOH_PORT": str(port), "PYTHONUNBUFFERED": "1"}
    proc = subprocess.Popen([sys.executable, "-c", "import sys; from cli import main; sys.exit(main())",
                             "record", str(out), "--robot", "rec2", "--count", "3"],
                            cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    msg = scenario_deployment("dep-r", "paper-5")
    q = np.array([0.3, -0.5, 0.7, 0.2, -0.4, 0.9])
    try:
        assert "mrrctl record:" in proc.stderr.readline()
        session = open_session(port=port)
        keys = robot_keys("rec2")
        deployment, state = session.declare_publisher(keys.deployment), session.declare_publisher(keys.state)
        wait_for(lambda: deployment.matching_status.matching and state.matching_status.matching, timeout_s=20.0)
        deployment.put(encode(msg))
        line = next(line for line in proc.stderr if line.startswith("mrrctl record: deployment"))
        assert line.strip() == "mrrctl record: deployment dep-r"
        chain = session.declare_publisher(keys.topology)
        wait_for(lambda: chain.matching_status.matching, timeout_s=20.0)
        chain.put(b"not a topology")  # counted, not recorded
        reported = Topology(4, time.time(), "improv", list(msg.assembly["modules"]), "plant_sim")
        chain.put(encode(reported))
        line = next(line for line in proc.stderr if line.startswith("mrrctl record: topology"))
        assert line.strip() == "mrrctl record: topology 4"
        for k in range(1, 4):
            state.put(encode(JointState(k, 0.002 * k, q, np.zeros(6), "dep-r")))
        stdout, stderr = proc.communicate(timeout=60)
        session.close()
    finally:
        _interrupt(proc)
    assert proc.returncode == 0, stderr
    records = _read(out)
    assert _bus_counts(records) == {keys.state: 3, keys.deployment: 1}  # the deployment's inputs, for mrrctl identify
    assert records[keys.deployment][0][3]["id"] == "dep-r"
    assert json.loads(stdout.strip().splitlines()[-1])["rejected"]["topology"] == 1
    (topology,) = [obj for *_, obj in records["/topology"]]  # the live view's channel
    assert (topology["seq"], topology["modules"], topology["source"]) == (4, reported.modules, "plant_sim")
    (description,) = [obj["data"] for *_, obj in records["/robot_description"]]
    model = deployment_spec(msg).model
    assert f'name="{model.name}"' in description.split("\n")[1]
    assert records["/joint_states"][0][3]["name"] == list(model.joint_names)
    tf = records[TRANSFORMS.topic][0][3]
    np.testing.assert_allclose(world_poses(tf)["tool"], urdf_tool_pose(description, q), atol=1e-9)
    _check_schemas(records)
