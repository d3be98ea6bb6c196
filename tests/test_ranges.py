"""Every setting has a range, written once (shared/core/ranges.py): a value outside it is refused naming the
field, the value and the range, in process, at the API (422, nothing stored, nothing on the bus) and
on the bus (a hostile DeploymentMsg is refused by the controller and the plant and counted)."""
from __future__ import annotations

import json
import math
import queue
from dataclasses import fields

import httpx
import msgpack
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from services import bus
from shared.control.controller import ControlSettings
from shared.core.errors import InputError
from shared.core.ranges import CONTROL_RANGES, PLANT_RANGES, TRAJECTORY_RANGES, Range
from shared.model.plant_spec import PlantSpec
from shared.wire.keys import robot_keys
from shared.wire.messages import Diagnostics, JointState, TrajectoryRequest, decode, encode
from stacks import ROOT, PrivateBus, scenario_deployment, service_processes, started_stack, wait_gone
from waiting import Recorder, wait_for

PROPERTIES = settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow,
                                                                               HealthCheck.function_scoped_fixture])
PER_ENTRY = {"q_weight": 3, "disturbance_nm": 2, "target": 2}  # list fields: the bad value in entry 0
NOT_RANGED = {"controller", "integral", "bound_method", "tuner_psd", "allow_kappa_over_cap", "rho_noise",
              "allow_sampled_instability"}  # choices and flags
OPTIONAL = {"integral_limit", "q_scale", "psd_cutoff_hz", "disturbance_start_s", "duration_s"}  # None: a default
INT64_MAX = 2 ** 63 - 1


def outside(name: str, r: Range, wire: bool = False) -> st.SearchStrategy:
    """Values outside ``r``: below, above, non-whole for an integer, NaN / inf, wrong types (``wire``: only
    what JSON and msgpack carry: no NaN / inf, integers of 64 bits)."""
    low, high = r.low, r.high
    wrong = ["1", True, [1.0]] + ([] if name in OPTIONAL else [None])
    out = [st.sampled_from([w for w in wrong if not (name == "disturbance_bound" and w == [1.0])])]
    if r.integer:
        out += [st.integers(max_value=int(low) - 1, min_value=-2 ** 63 if wire else None),
                st.floats(float(low) + 0.1, float(high)).filter(lambda v: not v.is_integer())]
        if not wire or high < INT64_MAX:
            out.append(st.integers(min_value=int(high) + 1, max_value=INT64_MAX if wire else None))
    else:
        out += [st.floats(max_value=low, exclude_max=not r.open_low, allow_nan=False, allow_infinity=False),
                st.floats(min_value=high, exclude_min=True, allow_nan=False, allow_infinity=False)]
    if not wire:
        out.append(st.sampled_from([math.nan, -math.inf] + ([] if r.off == math.inf else [math.inf])))
    return st.one_of(out)


def case(table: dict, wire: bool = False):
    """(field, bad value) over every field of ``table``."""
    return st.sampled_from(sorted(table)).flatmap(lambda name: st.tuples(st.just(name),
                                                                         outside(name, table[name], wire)))


def as_given(name: str, value):
    """The value as a request carries it: in entry 0 of a list field."""
    return [value] + [1.0] * (PER_ENTRY[name] - 1) if name in PER_ENTRY else value


def expected_where(section: str, name: str) -> str:
    return f"{section}.{name}" + ("[0]" if name in PER_ENTRY else "")


def test_every_setting_has_a_range():
    assert {f.name for f in fields(ControlSettings)} - NOT_RANGED == set(CONTROL_RANGES)
    assert {f.name for f in fields(PlantSpec)} == set(PLANT_RANGES)
    assert set(TRAJECTORY_RANGES) == {"target", "duration_s"}


def test_the_message_names_the_field_the_value_and_the_range():
    with pytest.raises(InputError) as e:
        ControlSettings.from_dict({"rate_hz": 1e308}, "settings")
    assert str(e.value) == "settings.rate_hz: must be positive in [1, 10000] Hz, got 1e+308"
    with pytest.raises(InputError) as e:
        ControlSettings(tuner_lambda=1.5)
    assert str(e.value) == "control.tuner_lambda: must be positive in (0, 1], got 1.5"
    with pytest.raises(InputError) as e:
        PlantSpec.from_dict({"watchdog_periods": 1})
    assert str(e.value) == "plant.watchdog_periods: must be an integer in 2..1000000, got 1"
    # the edges themselves are in range; inf turns the tuner off
    ControlSettings(rate_hz=10_000, tuner_lambda=1.0, watchdog_periods=2, tuner_pause_speed=math.inf)
    PlantSpec(rate_hz=1, sigma_q=0.0, watchdog_periods=10 ** 6)


@PROPERTIES
@given(case(CONTROL_RANGES))
def test_control_settings_outside_their_range_are_refused(bad):
    name, value = bad
    with pytest.raises(InputError) as e:
        ControlSettings.from_dict({name: as_given(name, value)}, "settings")
    assert e.value.where == expected_where("settings", name) and repr(value) in e.value.reason
    assert CONTROL_RANGES[name].text() in e.value.reason or type(value) is not float  # a wrong type: no range


@PROPERTIES
@given(case(PLANT_RANGES))
def test_plant_spec_fields_outside_their_range_are_refused(bad):
    name, value = bad
    data = {"model_error": {"mass": value}} if name == "model_error" else {name: as_given(name, value)}
    where = "plant.model_error.mass" if name == "model_error" else expected_where("plant", name)
    with pytest.raises(InputError) as e:
        PlantSpec.from_dict(data)
    assert e.value.where.startswith(where), (e.value.where, where)


@PROPERTIES
@given(case(TRAJECTORY_RANGES))
def test_trajectory_requests_outside_their_range_are_refused_on_the_bus(bad):
    name, value = bad
    request = {"kind": "move", "name": None, "target": [0.0, 0.0], "duration_s": None, name: as_given(name, value)}
    with pytest.raises(InputError) as e:  # built by hand: encode refuses nothing
        decode(_raw("trajectory_request", request), TrajectoryRequest)
    assert expected_where("", name).lstrip(".") in e.value.reason


def _raw(kind: str, body: dict) -> bytes:
    return msgpack.packb({"v": 1, "type": kind, **body}, use_bin_type=True)


# ---------------------------------------------------------------------------------------------
# The API: 422 naming the field; nothing stored, nothing on the bus
# ---------------------------------------------------------------------------------------------
PAPER_2 = json.loads((ROOT / "deploy" / "assemblies" / "paper-2.json").read_text())


@pytest.fixture(scope="module")
def api(tmp_path_factory):
    bus_ = PrivateBus()
    db = tmp_path_factory.mktemp("ranges") / "ranges.sqlite3"
    stack, out, port = started_stack(bus_, "ranges", db, only=("config_api",))
    published: queue.Queue = queue.Queue()
    sub = bus_.session.declare_subscriber(robot_keys("ranges").deployment, lambda s: published.put(s))
    pids = []
    try:
        pids += stack.pids
        yield {"url": f"http://127.0.0.1:{port}", "published": published}
    finally:
        sub.undeclare()
        stack.stop()
        bus_.close()
        assert wait_gone(pids), out.getvalue()


@PROPERTIES
@given(section=st.sampled_from(["settings", "plant"]), data=st.data())
def test_the_api_refuses_every_setting_outside_its_range_and_publishes_nothing(api, section, data):
    table = CONTROL_RANGES if section == "settings" else PLANT_RANGES
    name, value = data.draw(case({k: v for k, v in table.items() if k != "model_error"}, wire=True))
    answer = httpx.post(f"{api['url']}/assemblies", json={**PAPER_2, section: {name: as_given(name, value)}})
    assert answer.status_code == 422, answer.text
    detail = answer.json()["detail"]
    assert detail["where"] == expected_where(section, name), detail
    assert httpx.get(f"{api['url']}/deployments").json()["total"] == 0
    assert api["published"].empty()


@PROPERTIES
@given(case(TRAJECTORY_RANGES, wire=True))
def test_the_api_refuses_trajectories_outside_their_range(api, bad):
    name, value = bad
    body = {"kind": "move", "target": [0.0, 0.0], name: as_given(name, value)}
    answer = httpx.post(f"{api['url']}/trajectory", json=body)
    assert answer.status_code == 422, answer.text
    assert answer.json()["detail"]["where"].startswith(f"body.{name}"), answer.text


# ---------------------------------------------------------------------------------------------
# The bus: a hostile deployment is refused by the controller and the plant, and counted
# ---------------------------------------------------------------------------------------------
def test_a_deployment_with_settings_out_of_range_is_refused_by_controller_and_plant(tmp_path):
    robot, keys = "ranged", robot_keys("ranged")
    with service_processes(tmp_path) as s:
        s.plant(robot, "realtime")
        s.controller(robot, "realtime")
        diags, states = Recorder(s.session, keys.diagnostics, Diagnostics), Recorder(s.session, keys.state, JointState)
        for service in ("plant", "controller"):
            assert bus.wait_alive(s.session, keys.alive(service), 40.0)
        s.session.put(keys.deployment, encode(scenario_deployment("good", "paper-1")))
        wait_for(lambda: diags.last(lambda d: d.deployment_id == "good" and d.cycles > 200), "control running")
        hostile = [scenario_deployment("fast", "paper-1", {"rate_hz": 1e308}),
                   scenario_deployment("deaf", "paper-1", plant={"watchdog_periods": 1})]
        for k, msg in enumerate(hostile, 1):
            s.session.put(keys.deployment, encode(msg))
            wait_for(lambda: diags.last(lambda d: d.dropped.get("deployment_refused", 0) >= k), f"refusal {k}")
        before = diags.items[-1].cycles
        later = wait_for(lambda: diags.last(lambda d: d.cycles > before + 200), "control after the refusals")
        assert later.deployment_id == "good"
        assert later.mode == "hold" and later.dropped["deployment_refused"] == 2
        assert states.last().deployment_id == "good" and states.last().status == "ok"
        log = wait_for(lambda: (text := s.log(f"plant-{robot}")).count("deployment refused") == 2 and text,
                       "the plant's refusals")
        assert "settings.rate_hz: must be positive in [1, 10000] Hz, got 1e+308" in log
        assert "plant.watchdog_periods: must be an integer in 2..1000000, got 1" in log
        assert "settings.rate_hz: must be positive in [1, 10000] Hz" in s.log(f"controller-{robot}")
