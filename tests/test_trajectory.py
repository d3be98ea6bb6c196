"""Reference trajectories: analytic derivatives, limits, InputError naming the joint (issue 4)."""
import numpy as np
import pytest

from shared.core.errors import InputError
from shared.model.assembly import load_assembly
from shared.model.robot import build_model
from shared.model.robot import rest_configuration
from shared.runtime.trajectory import (Hold, PointToPoint, SinSquared, check_within_limits, sin_squared_within,
                                       trajectory_from_dict)

pytestmark = pytest.mark.filterwarnings("ignore:.*triangle inequality")

PANDA_C = [0.7, 0.7, 0.7, 0.7, 0.8, 0.8, 0.8]
PANDA_OMEGA = [0.22, 0.15, 0.18, 0.2, 0.28, 0.32, 0.3]
PANDA_READY = [0.0, -0.785, 0.0, -2.356, 0.0, 1.571, 0.785]
IMPROV_OMEGA = [0.3, 0.25, 0.35, 0.4, 0.5, 0.45]


@pytest.fixture(scope="module")
def panda():
    return build_model(load_assembly("panda"))


@pytest.fixture(scope="module")
def paper5():
    return build_model(load_assembly("paper-5"))


def _finite_difference_check(traj, ts, h=1e-5, tol=1e-6):
    r = traj.sample_many(ts)
    plus, minus = traj.sample_many(ts + h), traj.sample_many(ts - h)
    np.testing.assert_allclose((plus.q - minus.q) / (2 * h), r.qd, atol=tol)
    np.testing.assert_allclose((plus.qd - minus.qd) / (2 * h), r.qdd, atol=tol)


def _brute_force_within(traj, model, duration, samples=20001):
    r = traj.sample_many(np.linspace(0.0, duration, samples))
    lim = model.limits
    assert np.all(r.q >= lim.position_lower) and np.all(r.q <= lim.position_upper)
    assert np.all(np.abs(r.qd) <= lim.velocity) and np.all(np.abs(r.qdd) <= lim.acceleration)
    return r


def test_panda_eq32_matches_the_formula_and_its_derivatives(panda):
    traj = SinSquared.within(panda, PANDA_C, PANDA_OMEGA, PANDA_READY)
    t = 3.7
    C, w, q0 = np.array(PANDA_C), np.array(PANDA_OMEGA), np.array(PANDA_READY)
    np.testing.assert_allclose(traj.sample(t).q, C * np.sin(w * t) ** 2 + q0, rtol=0, atol=1e-15)
    np.testing.assert_array_equal(traj.sample(0.0).q, q0)  # q(t0)
    np.testing.assert_array_equal(traj.sample(0.0).qd, 0.0)
    _finite_difference_check(traj, np.linspace(0.0, 60.0, 301))
    ts = np.linspace(0.0, 30.0, 7)
    many = traj.sample_many(ts)
    for k, tk in enumerate(ts):
        np.testing.assert_array_equal(many.q[k], traj.sample(tk).q)
        np.testing.assert_array_equal(many.qdd[k], traj.sample(tk).qdd)
    # the whole period of every joint stays inside the Panda's limits
    r = _brute_force_within(traj, panda, 2 * np.pi / min(PANDA_OMEGA))
    np.testing.assert_allclose(r.q.max(axis=0) - q0, C, rtol=1e-6)  # covers q0..q0+C
    np.testing.assert_allclose(np.abs(r.qd).max(axis=0), C * w, rtol=1e-6)
    np.testing.assert_allclose(np.abs(r.qdd).max(axis=0), 2 * C * w ** 2, rtol=1e-6)


@pytest.mark.parametrize("change, message", [
    (dict(C=[0.7, 0.7, 0.7, 0.7, 0.8, 2.5, 0.8]), r"joint 6 \('panda_joint6'\): positions"),  # 1.571+2.5 > 3.75
    (dict(q0=[0.0, -0.785, 0.0, -0.3, 0.0, 1.571, 0.785]), r"joint 4 \('panda_joint4'\): positions"),
    (dict(omega=[0.22, 0.15, 0.18, 0.2, 0.28, 0.32, 3.5]), r"joint 7 \('panda_joint7'\): peak velocity"),
    (dict(omega=[0.22, 2.5, 0.18, 0.2, 0.28, 0.32, 0.3]), r"joint 2 \('panda_joint2'\): peak acceleration"),
])
def test_sin_squared_outside_the_limits_names_the_joint(panda, change, message):
    args = dict(C=PANDA_C, omega=PANDA_OMEGA, q0=PANDA_READY) | change
    with pytest.raises(InputError, match=message):
        SinSquared.within(panda, **args)


def test_improv_sin_squared_is_scaled_to_range_velocity_and_acceleration(paper5):
    traj = sin_squared_within(paper5, IMPROV_OMEGA, 0.35)
    # by hand for IMPROV (range +-2.967 rad, 1.2566 rad/s, 2.618 rad/s^2): the velocity limit binds
    # for omega >= 0.43 rad/s, the range below; acceleration never (a / 2w^2 >= 5.2 rad)
    lim = paper5.limits
    w = np.array(IMPROV_OMEGA)
    expected = 0.35 * np.minimum(lim.position_upper, lim.velocity / w)
    np.testing.assert_allclose(traj.C, expected)
    assert traj.C[4] == pytest.approx(0.35 * 1.2566 / 0.5, rel=1e-3)
    np.testing.assert_array_equal(traj.q0, 0.0)
    _brute_force_within(traj, paper5, 2 * np.pi / w.min())
    _finite_difference_check(traj, np.linspace(0.0, 40.0, 201))
    # a 4-joint assembly takes the first 4 frequencies
    four = sin_squared_within(build_model(load_assembly("paper-1")), IMPROV_OMEGA, 0.35)
    np.testing.assert_array_equal(four.omega, IMPROV_OMEGA[:4])


def test_improv_amplitude_points_to_the_larger_room(panda):
    q0 = np.array(PANDA_READY)
    traj = sin_squared_within(panda, PANDA_OMEGA, 0.5, q0)
    lim = panda.limits
    up, down = lim.position_upper - q0, q0 - lim.position_lower
    assert np.all(np.sign(traj.C) == np.where(up >= down, 1, -1))
    _brute_force_within(traj, panda, 2 * np.pi / min(PANDA_OMEGA))


def test_point_to_point_is_rest_to_rest_and_within_the_limits(panda):
    start = np.array(PANDA_READY)
    goal = start + np.array([1.0, 0.5, -0.8, 0.6, 1.2, -0.9, 0.4])
    move = PointToPoint(start, goal, panda.limits, fraction=0.5)
    T = move.duration
    assert T > 0
    r0, r1 = move.sample(0.0), move.sample(T)
    np.testing.assert_allclose(r0.q, start, atol=1e-15)
    np.testing.assert_allclose(r1.q, goal, atol=1e-12)
    for r in (r0, r1):
        np.testing.assert_allclose(r.qd, 0.0, atol=1e-12)
        np.testing.assert_allclose(r.qdd, 0.0, atol=1e-12)
    np.testing.assert_allclose(move.sample(T + 5.0).q, goal)  # holds the goal afterwards
    ts = np.linspace(0.0, T, 20001)
    r = move.sample_many(ts)
    lo, hi = np.minimum(start, goal), np.maximum(start, goal)
    assert np.all(r.q >= lo - 1e-12) and np.all(r.q <= hi + 1e-12)  # monotone: no overshoot
    peak_v, peak_a = np.abs(r.qd).max(axis=0), np.abs(r.qdd).max(axis=0)
    v_lim, a_lim = 0.5 * panda.limits.velocity, 0.5 * panda.limits.acceleration
    assert np.all(peak_v <= v_lim * (1 + 1e-9)) and np.all(peak_a <= a_lim * (1 + 1e-9))
    # the shortest such duration: some joint reaches its velocity or acceleration limit
    assert max((peak_v / v_lim).max(), (peak_a / a_lim).max()) == pytest.approx(1.0, abs=1e-3)
    _finite_difference_check(move, np.linspace(0.01, T - 0.01, 101), h=1e-6, tol=1e-4)
    check_within_limits(move, panda)


def test_point_to_point_rejects_positions_outside_the_range(panda):
    with pytest.raises(InputError, match=r"q_goal\[5\]"):
        PointToPoint(PANDA_READY, [0.0, -0.785, 0.0, -2.356, 0.0, 4.0, 0.785], panda.limits)


def test_hold_and_rest_configuration(panda):
    rest = rest_configuration(panda.limits)
    assert rest[3] == pytest.approx(0.5 * (panda.limits.position_lower[3] + panda.limits.position_upper[3]))
    np.testing.assert_array_equal(np.delete(rest, 3), 0.0)
    hold = Hold(rest)
    r = hold.sample_many(np.linspace(0, 10, 5))
    np.testing.assert_array_equal(r.q, np.tile(rest, (5, 1)))
    np.testing.assert_array_equal(r.qd, 0.0)
    np.testing.assert_array_equal(hold.sample(3.0).qdd, 0.0)
    check_within_limits(hold, panda)
    with pytest.raises(InputError, match="joint 4"):
        check_within_limits(Hold(np.zeros(7)), panda)


@pytest.mark.parametrize("spec, where", [
    ({"kind": "spiral"}, "trajectory.kind"),
    ({"kind": "hold", "q": [0] * 7, "speed": 1}, "trajectory"),
    ({"kind": "sin_squared", "C": [0.1] * 6, "omega": [0.1] * 7}, "trajectory.omega"),
    ({"kind": "sin_squared_within", "omega": [0.2] * 7, "scale": 1.5}, "trajectory.scale"),
    ({"kind": "sin_squared_within", "omega": [0.2] * 3}, "trajectory.omega"),
    ({"kind": "point_to_point", "q_goal": [0.0, 0.0, 0.0, -1.0, 0.0, 0.0, "x"]}, "trajectory.q_goal"),
])
def test_bad_trajectory_specs_raise_input_error(panda, spec, where):
    with pytest.raises(InputError) as err:
        trajectory_from_dict(spec, panda)
    assert err.value.where == where


def test_trajectory_from_dict_builds_each_kind(panda):
    eq32 = trajectory_from_dict({"kind": "sin_squared", "C": PANDA_C, "omega": PANDA_OMEGA, "q0": PANDA_READY}, panda)
    assert isinstance(eq32, SinSquared)
    ptp = trajectory_from_dict({"kind": "point_to_point", "q_goal": PANDA_READY}, panda)
    np.testing.assert_array_equal(ptp.q_start, rest_configuration(panda.limits))
    assert isinstance(trajectory_from_dict({"kind": "hold"}, panda), Hold)
    with pytest.raises(InputError, match=r"scenario.trajectory joint 6"):
        trajectory_from_dict({"kind": "sin_squared", "C": [0.7] * 5 + [3.0, 0.8], "omega": PANDA_OMEGA,
                              "q0": PANDA_READY}, panda, "scenario.trajectory")
