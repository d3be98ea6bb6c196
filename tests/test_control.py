"""The robust inverse-dynamics PID controller (paper Sec. III, eqs. 6-28) and its baselines.

The plant in the closed-loop tests is the controller's own nominal model (perfect model, no noise):
Pinocchio's ABA with the same friction, integrated by RK4 at a quarter of the control period with
the torque held (zero-order hold). Expected error trajectories are the closed-form solutions of
(s + w)^3 e = 0 and (s + w)^2 e = 0; torques are recomputed with Pinocchio's mass matrix and
non-linear effects rather than the RNEA call the controller uses.
"""
import json
import math

import numpy as np
import pinocchio as pin
import pytest

from cli.main import main
from shared.control.controller import ControlSettings, make_controller, make_deployment
from shared.control.tuner import mean_psd
from shared.core.errors import InputError
from shared.model.assembly import load_assembly
from shared.model.dynamics import pinocchio_model
from shared.model.robot import build_model
from shared.runtime.motion import SCENARIOS_ROOT
from shared.runtime.trajectory import Reference

# the Panda at its scenario's settings (paper Sec. V): at the defaults (500 Hz, the IMPROV noise band) its
# coupled gain cap is below the kappa floor and the design is refused
PANDA = json.loads((SCENARIOS_ROOT / "panda.json").read_text())["control"]
Q_REF = np.array([0.3, 0.5, -0.4, 0.8, 0.2, -0.3])
E0 = np.array([0.02, -0.03, 0.01, 0.02, -0.02, 0.03])


@pytest.fixture(scope="module")
def paper5():
    return build_model(load_assembly("paper-5"))


@pytest.fixture(scope="module")
def panda():
    return build_model(load_assembly("panda"))


def controller(model, **settings):
    return make_controller(make_deployment(model, ControlSettings(**settings)))


def hold(q):
    return Reference(np.asarray(q, float), np.zeros(len(q)), np.zeros(len(q)))


def simulate(ctl, q0, ref, steps, substeps=4):
    """Closed loop on the nominal plant; per control step the measured q, qd and the result."""
    dep = ctl.deployment
    pm = pinocchio_model(dep.model)
    data = pm.createData()
    h = 1.0 / dep.settings.rate_hz / substeps

    def accel(q, v, tau):
        return pin.aba(pm, data, q, v, tau - dep.friction(v)[0])

    q, v = np.array(q0, float), np.zeros(len(q0))
    log = []
    for _ in range(steps):
        result = ctl.step(q, v, ref)
        log.append((q.copy(), v.copy(), ctl.integral, result))
        tau = result.tau
        for _ in range(substeps):
            k1q, k1v = v, accel(q, v, tau)
            k2q, k2v = v + 0.5 * h * k1v, accel(q + 0.5 * h * k1q, v + 0.5 * h * k1v, tau)
            k3q, k3v = v + 0.5 * h * k2v, accel(q + 0.5 * h * k2q, v + 0.5 * h * k2v, tau)
            k4q, k4v = v + h * k3v, accel(q + h * k3q, v + h * k3v, tau)
            q = q + h / 6 * (k1q + 2 * k2q + 2 * k3q + k4q)
            v = v + h / 6 * (k1v + 2 * k2v + 2 * k3v + k4v)
    return log


def lyapunov(ctl, log, q_ref):
    """V = xi^T P xi (eq. 17) with the constant P = P_unit x diag(m), m = gains.q_diag, along the log."""
    dep = ctl.deployment
    P = dep.gains.p_unit
    out = []
    for q, v, integral, _ in log:
        xi = np.stack([integral, q_ref - q, -v]) if dep.gains.integral else np.stack([q_ref - q, -v])
        out.append(float(np.einsum("ij,in,jn,n->", P, xi, xi, dep.gains.q_diag)))
    return np.array(out)


# ---------------------------------------------------------------------------------------------
# Closed loop: designed poles and Lyapunov decrease
# ---------------------------------------------------------------------------------------------
@pytest.mark.parametrize("integral", [True, False])
def test_id_pid_error_decays_at_the_designed_poles(paper5, integral):
    ctl = controller(paper5, controller="id_pid", rate_hz=1000.0, integral=integral)
    log = simulate(ctl, Q_REF - E0, hold(Q_REF), 1500)
    w = ctl.deployment.gains.omega
    t = np.arange(len(log)) / 1000.0
    e = np.array([Q_REF - q for q, *_ in log])
    # closed forms with e(0) = e0, de(0) = 0 (and int e(0) = 0)
    shape = (1 + w * t - (w * t) ** 2) if integral else (1 + w * t)
    expected = np.outer(shape * np.exp(-w * t), E0)
    assert np.abs(e - expected).max() <= 0.02 * np.abs(E0).max()
    assert np.abs(e[-1]).max() < 0.01 * np.abs(E0).max()
    assert all(not r.diagnostics.flags for *_, r in log)


@pytest.mark.parametrize("integral", [True, False])
def test_robust_term_makes_v_decrease_at_least_as_fast(paper5, integral):
    # the tuner pauses (the reference holds still), so kappa_eff = max(kappa_init, 1 + ||rho||)
    logs, V = {}, {}
    for kind in ("id_pid", "robust"):
        ctl = controller(paper5, controller=kind, rate_hz=1000.0, integral=integral)
        logs[kind] = simulate(ctl, Q_REF - E0, hold(Q_REF), 600)
        V[kind] = lyapunov(ctl, logs[kind], Q_REF)
    assert V["robust"][0] == V["id_pid"][0]
    assert np.all(np.diff(V["robust"]) < 0) and np.all(np.diff(V["id_pid"]) < 0)
    assert np.all(V["robust"][1:] <= V["id_pid"][1:])
    assert V["robust"][-1] < 0.9 * V["id_pid"][-1]
    flags = {f for *_, r in logs["robust"] for f in r.diagnostics.flags}
    # at rest |qd| <= 4 sigma_qd: a Coulomb reversal is possible, rho takes 2 |f_c| and the floor wins
    assert flags == {"tuner_paused", "kappa_floor"}


# ---------------------------------------------------------------------------------------------
# One step against an independent recomputation
# ---------------------------------------------------------------------------------------------
def test_step_is_eq6_with_the_robust_term_and_the_kappa_floor(paper5):
    ctl = controller(paper5, disturbance_bound=15.0)  # a large |d| bound: 1 + ||rho|| above kappa_init
    dep, g = ctl.deployment, ctl.deployment.gains
    rng = np.random.default_rng(0)
    q, qd = rng.uniform(-1, 1, 6), rng.uniform(-0.5, 0.5, 6)
    ref = Reference(q + rng.normal(0, 0.01, 6), qd + rng.normal(0, 0.05, 6), rng.normal(0, 1, 6))
    r = ctl.step(q, qd, ref)
    dt = 1.0 / dep.settings.rate_hz
    e, de = ref.q - q, ref.qd - qd
    integral = e * dt
    y = ref.qdd + g.kd * de + g.kp * e + g.ki * integral
    pm = pinocchio_model(paper5)
    data = pm.createData()
    M = np.array(pin.crba(pm, data, q))
    M = np.triu(M) + np.triu(M, 1).T
    friction, residual = dep.friction(qd)
    tau_id = M @ y + pin.nonLinearEffects(pm, data, q, qd) + friction
    rho = dep.bound.rho(q, qd, y) + residual
    kappa = max(dep.gains.kappa_init, 1.0 + np.linalg.norm(rho))
    assert kappa > dep.gains.kappa_init and "kappa_floor" in r.diagnostics.flags
    assert r.diagnostics.kappa_eff == pytest.approx(kappa, rel=1e-12)
    assert r.diagnostics.xi_bound == pytest.approx(dep.ultimate(np.linalg.norm(rho), kappa), rel=1e-12)
    p = g.p_unit[-1]
    z = g.q_diag * (p[0] * integral + p[1] * e + p[2] * de)  # B^T P xi, P = P_unit x diag(m), constant
    np.testing.assert_allclose(r.tau_robust, kappa * z, rtol=1e-10)
    limit = paper5.limits.torque
    np.testing.assert_allclose(r.tau, np.clip(tau_id + kappa * z, -limit, limit), rtol=1e-9, atol=1e-9)
    assert r.diagnostics.rho_norm == pytest.approx(np.linalg.norm(rho))
    assert r.diagnostics.error_norm == pytest.approx(np.linalg.norm(e))
    assert r.diagnostics.bound_method == "exact"


def test_smoothed_coulomb_friction_and_its_residual(paper5):
    ctl = controller(paper5)
    f = ctl.deployment.friction
    qd = np.array([-1.0, -0.05, 0.0, 0.02, 0.3, 2.0])
    viscous = np.array([15.68, 13.91, 17.89, 13.63, 4.45, 4.67])
    coulomb = np.array([7.14, 5.10, 6.84, 6.91, 2.12, 2.33])  # IMPROV modules.json
    tau, residual = f(qd)
    np.testing.assert_allclose(tau, viscous * qd + coulomb * np.tanh(qd / 0.1), rtol=1e-12)
    # an upper bound of |f_c sign(qd) - f_c tanh(qd / 0.1)|, tight to rounding
    exact = [abs(c * (math.copysign(1.0, v) if v else 0.0) - c * math.tanh(v / 0.1)) for c, v in zip(coulomb, qd)]
    assert np.all(residual >= exact) and np.all(residual <= np.array(exact) + 1e-14 * coulomb)
    assert residual[2] < 1e-14 and residual[5] < 1e-6 * coulomb[5]


# ---------------------------------------------------------------------------------------------
# Safety: non-finite input, saturation, anti-windup
# ---------------------------------------------------------------------------------------------
@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
@pytest.mark.parametrize("field", ["q", "qd", "ref.q", "ref.qd", "ref.qdd"])
def test_nonfinite_input_gives_a_safe_finite_command(panda, bad, field):
    ctl = controller(panda, **PANDA)
    n = panda.dof
    q = np.array([0.1, -0.3, 0.2, -1.5, 0.1, 1.2, 0.3])
    qd = np.full(n, 0.05)
    ref = Reference(q + 0.01, np.full(n, 0.1), np.zeros(n))
    for _ in range(5):
        ctl.step(q, qd, ref)
    integral, kappa = ctl.integral, ctl.tuner.kappa
    # the safe command: nominal gravity (recomputed by RNEA at rest) at the last valid q, damped
    # where qd is finite; the rate limit starts from it here, so that only the safe path is seen
    pm = pinocchio_model(panda)
    data = pm.createData()
    gravity = pin.rnea(pm, data, q, np.zeros(n), np.zeros(n))
    damping = ctl.deployment.gains.kd[0] * np.diag(np.array(pin.crba(pm, data, q))) * qd
    expected = np.clip(gravity - (0.0 if field == "qd" else damping), -panda.limits.torque, panda.limits.torque)
    ctl.start_from(expected)
    args = {"q": q.copy(), "qd": qd.copy(), "ref.q": ref.q.copy(), "ref.qd": ref.qd.copy(), "ref.qdd": ref.qdd.copy()}
    args[field][3] = bad
    r = ctl.step(args["q"], args["qd"], Reference(args["ref.q"], args["ref.qd"], args["ref.qdd"]))
    assert np.all(np.isfinite(r.tau)) and np.all(np.abs(r.tau) <= panda.limits.torque)
    assert np.all(np.isfinite(r.tau_robust))
    assert r.diagnostics.flags == ("nonfinite_input",)
    np.testing.assert_array_equal(ctl.integral, integral)
    assert ctl.tuner.kappa == kappa
    np.testing.assert_allclose(r.tau, expected, atol=1e-9)
    # the controller goes on normally once the input is finite again
    r = ctl.step(q, qd, ref)
    assert "nonfinite_input" not in r.diagnostics.flags


@pytest.mark.parametrize("kind", ["robust", "id_pid"])  # (the classical controller cannot be deployed on the Panda)
def test_step_results_kept_across_cycles_do_not_change(panda, kind):
    """A caller may keep a StepResult (the cycle keeps the last one, a TorqueCommand is built from its
    tau): the controller's later cycles, cut or not, never write into it."""
    ctl = controller(panda, **PANDA, controller=kind)
    rng = np.random.default_rng(5)
    q0 = np.array([0.1, -0.3, 0.2, -1.5, 0.1, 1.2, 0.3])
    kept = []
    for k in range(300):
        noise = 0.5 if k % 3 == 0 else 0.001  # every third cycle a velocity spike: the rate limit cuts
        q = q0 + rng.normal(0, 0.001, 7)
        r = ctl.step(q, rng.normal(0, noise, 7), Reference(q0, np.full(7, 0.05), np.zeros(7)))
        kept.append((r, r.tau.copy(), r.tau_robust.copy(), r.diagnostics))
    assert any("rate_limited" in r.diagnostics.flags for r, *_ in kept)  # the cut path ran
    assert any(not r.diagnostics.flags for r, *_ in kept)  # and the uncut one
    for r, tau, tau_robust, diagnostics in kept:
        np.testing.assert_array_equal(r.tau, tau)
        np.testing.assert_array_equal(r.tau_robust, tau_robust)
        assert r.diagnostics is diagnostics and isinstance(r.diagnostics.flags, tuple)
    assert len({id(r.tau) for r, *_ in kept} | {id(r.tau_robust) for r, *_ in kept}) == 2 * len(kept)


def test_nonfinite_input_before_any_valid_state_gives_zero_torque(paper5):
    ctl = controller(paper5)
    r = ctl.step(np.full(6, np.nan), np.zeros(6), hold(Q_REF))
    np.testing.assert_array_equal(r.tau, np.zeros(6))


def test_absurd_finite_input_never_reaches_the_torque(paper5):
    ctl = controller(paper5)
    r = ctl.step(Q_REF, np.full(6, 1e300), Reference(Q_REF, np.zeros(6), np.full(6, 1e300)))
    assert np.all(np.isfinite(r.tau)) and np.all(np.abs(r.tau) <= paper5.limits.torque)
    assert "nonfinite_input" in r.diagnostics.flags


@pytest.mark.parametrize("kind", ["robust", "id_pid", "classical"])
def test_torque_saturates_at_the_limits(paper5, kind):
    ctl = controller(paper5, controller=kind)
    r = ctl.step(Q_REF - 1.0, np.zeros(6), hold(Q_REF))
    limit = paper5.limits.torque
    assert np.all(np.abs(r.tau) <= limit)
    assert np.any(np.abs(r.tau) == limit)
    assert "saturated" in r.diagnostics.flags


def test_integral_is_clamped_and_frozen_while_saturated(paper5):
    ctl = controller(paper5, controller="id_pid", integral_limit=0.05)
    # a constant small error that does not saturate: the integral grows to the clamp and stops
    for _ in range(3000):
        r = ctl.step(Q_REF - 0.01, np.zeros(6), hold(Q_REF))
        assert np.all(np.abs(ctl.integral) <= 0.05)
    assert "saturated" not in r.diagnostics.flags
    np.testing.assert_allclose(ctl.integral, 0.05)
    # a saturating error: the joints at the limit do not integrate at all
    ctl.reset()
    np.testing.assert_array_equal(ctl.integral, np.zeros(6))
    for _ in range(200):
        r = ctl.step(Q_REF - 1.0, np.zeros(6), hold(Q_REF))
    saturated = np.abs(r.tau) == paper5.limits.torque
    assert saturated.any()
    np.testing.assert_array_equal(ctl.integral[saturated], 0.0)


# ---------------------------------------------------------------------------------------------
# Tuner in the loop, and the classical baseline
# ---------------------------------------------------------------------------------------------
def test_tuner_runs_on_a_moving_reference_and_pauses_on_a_still_one(paper5):
    ctl = controller(paper5)
    rng = np.random.default_rng(1)
    window = ctl.deployment.settings.tuner_window
    moving = Reference(Q_REF, np.full(6, 0.2), np.zeros(6))
    for k in range(window):
        r = ctl.step(Q_REF, 0.2 + rng.normal(0, 0.03, 6), moving)
        assert (r.diagnostics.psd_max is None) == (k < window - 1)
    # velocity noise alone gives far less torque noise than sigma_u,min: kappa_C goes up
    assert r.diagnostics.psd_max < 2 * 2.4 ** 2 / 500.0
    assert ctl.tuner.kappa > ctl.deployment.gains.kappa_init
    r = ctl.step(Q_REF, np.zeros(6), hold(Q_REF))
    assert "tuner_paused" in r.diagnostics.flags
    ctl.reset()
    assert ctl.tuner.kappa == ctl.deployment.gains.kappa_init


def test_classical_controller_has_more_high_frequency_torque_under_velocity_noise(paper5):
    rng = np.random.default_rng(2)
    noise = rng.normal(0.0, 0.03, (1024, 6))
    spectra = {}
    for kind in ("robust", "classical"):
        ctl = controller(paper5, controller=kind, tuner_pause_speed=math.inf)
        taus = np.array([ctl.step(Q_REF, v, hold(Q_REF)).tau for v in noise])
        assert np.all(np.isfinite(taus))
        batches = taus.reshape(8, 128, 6)
        spectra[kind] = np.mean([mean_psd(b, 500.0, 50.0) for b in batches], axis=0)
    assert np.all(spectra["classical"] > spectra["robust"])
    c = controller(paper5, controller="classical").deployment.classical
    assert 0.0 < c.alpha < 1.0 and c.perturbation_max > 0.0 and c.inverse_inertia_max > 0.0


# ---------------------------------------------------------------------------------------------
# Settings and input validation
# ---------------------------------------------------------------------------------------------
@pytest.mark.parametrize("data, where", [
    ({"rate_hz": -5}, "control.rate_hz"),
    ({"controller": "pid"}, "control.controller"),
    ({"sigma_u_min": 3.0}, "control.sigma_u_min"),
    ({"bound_method": "taylor"}, "control.bound_method"),
    ({"bound_method": ["exact"]}, "control.bound_method"),
    ({"integral_limit": 0.0}, "control.integral_limit"),
    ({"mc_samples": 0}, "control.mc_samples"),
    ({"q_weight": [1, 1]}, "control.q_weight"),
    ({"disturbance_bound": [1.0, -2.0]}, "control.disturbance_bound[1]"),
    ({"integral": "yes"}, "control.integral"),
    ({"tuner_pause_speed": float("nan")}, "control.tuner_pause_speed"),
    ({"gain": 3}, "control"),
    ({"psd_cutoff_hz": 250.0}, "control.psd_cutoff_hz"),
])
def test_bad_settings_name_the_field(data, where):
    with pytest.raises(InputError) as err:
        ControlSettings.from_dict(data)
    assert err.value.where == where


def test_settings_round_trip_and_defaults():
    s = ControlSettings.from_dict({"rate_hz": 1000, "disturbance_bound": [1, 2, 3]})
    assert s.psd_cutoff_hz == 100.0  # f_s / 10
    assert ControlSettings.from_dict(s.to_dict()) == s


def test_wrong_sizes_are_refused(paper5):
    with pytest.raises(InputError) as err:
        make_deployment(paper5, ControlSettings(disturbance_bound=(1.0, 2.0)))
    assert err.value.where == "control.disturbance_bound"
    ctl = controller(paper5, controller="id_pid")
    with pytest.raises(InputError) as err:
        ctl.step(np.zeros(5), np.zeros(6), hold(Q_REF))
    assert err.value.where == "controller.step"
    with pytest.raises(InputError):
        ctl.step(0.0, np.zeros(6), hold(Q_REF))


def test_bench_control_prints_one_json_object(capsys):
    assert main(["bench", "control", "--json", "--assemblies", "paper-1", "--steps", "300", "--states", "10"]) == 0
    result = json.loads(capsys.readouterr().out)
    assert list(result) == ["paper-1"]
    r = result["paper-1"]
    assert r["dof"] == 4
    for key in ("step_us_p50", "step_us_p99", "bound_exact_us_p50", "bound_ianea_us_p50", "init_ms"):
        assert r[key] > 0
    assert r["containment_violations"] == {"exact": 0, "ianea": 0} and r["samples"] == 100
    assert r["ianea_over_exact_median"] > 0.0
    curve = r["lambda_m_curve"]
    assert curve["counts"] == [10, 20, 50, 100, 200, 500, 1000]
    assert all(np.all(np.diff(v) >= 0) for v in curve["seeds"].values())
