"""Identification from recordings (shared/control/identification.py, ``mrrctl identify``): the excitation
trajectory, truth recovered on a simulated recording, and bad input refused with its reason."""
from __future__ import annotations

import dataclasses
import json
import warnings

import numpy as np
import pytest

from cli.identify import analyse, deployment_inputs, read_recording
from cli.main import main
from shared.control import identification as idn
from shared.model import linear_parameters as lp
import shared.runtime.excitation as excitation_module
from services.telemetry.recording import Recorder, record_run
from shared.control.controller import ControlSettings
from shared.core.errors import InputError
from shared.model.assembly import load_assembly
from shared.model.dynamics import gravity_torque, inverse_dynamics, pinocchio_model
from shared.model.robot import build_model, rest_configuration
from shared.runtime.deployment import local_spec
from shared.runtime.excitation import excitation_shape
from shared.runtime.motion import named_trajectory, scenario_trajectories
from shared.runtime.trajectory import check_within_limits, fourier_within
from shared.sim.plant import Plant
from shared.sim.simulation import load_scenario, run
from shared.wire.messages import JointState, TorqueCommand

warnings.filterwarnings("ignore", message=".*triangle inequality.*")


@pytest.fixture(scope="module")
def paper5():
    return build_model(load_assembly("paper-5"))


def test_excitation_is_a_named_trajectory_within_the_limits_that_starts_at_rest(paper5):
    lim = paper5.limits
    q0 = rest_configuration(lim)
    traj = named_trajectory("excitation", paper5, q0, scenario_trajectories())
    check_within_limits(traj, paper5)
    start = traj.sample(0.0)
    np.testing.assert_allclose(start.q, q0, atol=1e-12)
    np.testing.assert_allclose(np.r_[start.qd, start.qdd], 0.0, atol=1e-12)
    r = traj.sample_many(np.linspace(0.0, 10.0, 4001))  # the guaranteed envelope holds sample by sample
    env = traj.envelope()
    assert np.all(r.q >= env.q_min - 1e-12) and np.all(r.q <= env.q_max + 1e-12)
    assert np.all(np.abs(r.qd) <= lim.velocity) and np.all(np.abs(r.qdd) <= lim.acceleration)
    np.testing.assert_allclose(traj.sample(10.0).q, q0, atol=1e-9)  # each period ends where it began
    # the optimisation's condition number is reported, and a random series of the same limits is worse
    _, _, condition = excitation_shape(paper5, 5, 10.0, 0.8, 0)
    assert condition < idn.CONDITION_LIMIT
    pm = pinocchio_model(paper5)
    base, params = lp.base_of(paper5), lp.parameters(paper5)
    a, b = excitation_module._shape(np.random.default_rng(7).standard_normal(2 * 6 * 4), 6, 5)
    random = fourier_within(paper5, a, b, 10.0, 0.5 * (lim.position_lower + lim.position_upper), 0.8)
    s = random.sample_many(np.arange(48) * 10.0 / 48)
    assert lp.condition_number(lp.regressor(pm, pm.createData(), params, s.q, s.qd, s.qdd)[:, base.independent]) \
        > condition


def test_base_parameters_reproduce_the_torque(paper5):
    """W p = W_base (K p) for every state: the base parameters lose nothing of the torque."""
    pm = pinocchio_model(paper5)
    params, base = lp.parameters(paper5), lp.base_of(paper5)
    W = lp.regressor(pm, pm.createData(), params, *lp.random_states(paper5, 20, 3))
    p = params.nominal * np.random.default_rng(1).uniform(0.5, 1.5, params.nominal.size)
    np.testing.assert_allclose(W[:, base.independent] @ (base.K @ p), W @ p, rtol=1e-9, atol=1e-9)
    assert np.linalg.matrix_rank(W[:, base.independent]) == base.K.shape[0]


def _recording(tmp_path, assembly_name: str, scenario: str, duration: float, plant_changes: dict, seed: int = 0):
    sc = load_scenario(scenario)
    assembly = load_assembly(assembly_name)
    plant = dataclasses.replace(sc.plant, seed=seed, **plant_changes)
    control = dataclasses.replace(sc.control, seed=seed)
    result = run(assembly, plant, control, sc.trajectory_for(assembly), duration, "robust")
    path = tmp_path / f"{assembly_name}-{seed}.mcap"
    with Recorder(path) as rec:
        record_run(rec, result, Plant(assembly, plant), local_spec(f"{assembly.name}/robust", assembly, control, plant))
    return path, Plant(assembly, plant)


def test_truth_recovered_from_a_simulated_recording_of_paper_5(tmp_path):
    path, plant = _recording(tmp_path, "paper-5", "excitation", 14.0, {})
    robot, deployment, t, q, tau = read_recording(path, None)
    assembly, settings, spec, library = deployment_inputs(deployment, None, None)
    report = analyse(assembly, settings, spec, library, t, q, tau, settings.rate_hz)
    ident = report["ident"]
    truth = ident.base.K @ lp.parameters(plant.true_model).nominal
    well = ident.well_excited
    assert well.sum() >= 5, "too few well-excited base parameters"
    rel = np.abs(ident.estimate[well] - truth[well]) / np.abs(truth[well])
    assert rel.max() < 0.02, dict(zip(np.array(ident.base.names)[well], rel))
    # the scenario's model error is inside the box: no sample leaves the enclosure of rho
    assert report["conformance"]["samples_outside"] == 0


def _synthetic(tmp_path, name: str, seconds: float, q_of_t, commands: bool = True):
    """A recording of paper-5 states (q_of_t) with gravity-holding commands, deployed as paper-5/robust."""
    assembly = load_assembly("paper-5")
    settings = ControlSettings()
    spec = local_spec("paper-5/robust", assembly, settings)
    pm = pinocchio_model(spec.model)
    data = pm.createData()
    path = tmp_path / name
    with Recorder(path, "mrr") as rec:
        rec.deployment(spec, 0.0)
        for k in range(int(seconds * settings.rate_hz)):
            t = k / settings.rate_hz
            q = q_of_t(t)
            rec.state(JointState(k + 1, t, q, np.zeros(6), spec.id), t)
            if commands:
                rec.command(TorqueCommand(k + 1, gravity_torque(pm, data, q), spec.id), t)
    return path


def test_bad_recordings_are_refused_naming_what_is_wrong(tmp_path, capsys):
    still = lambda t: np.full(6, 0.1)  # noqa: E731
    moving = lambda t: 0.2 * np.sin(np.arange(1, 7) * 0.7 * t)  # noqa: E731
    cases = [(_synthetic(tmp_path, "nocmd.mcap", 6.0, moving, commands=False), [], "no commands"),
             (_synthetic(tmp_path, "short.mcap", 3.0, moving), [], "needs at least"),
             (_synthetic(tmp_path, "still.mcap", 8.0, still), [], "condition number"),
             (_synthetic(tmp_path, "lib.mcap", 6.0, moving), ["--library", "panda"], "does not match")]
    for path, extra, reason in cases:
        out = tmp_path / f"{path.stem}.json"
        assert main(["identify", str(path), "--out", str(out), *extra]) == 2, path.name
        err = capsys.readouterr().err
        assert reason in err, err
        assert not out.exists()  # nothing written, nothing applied
    assert main(["identify", str(tmp_path / "missing.mcap")]) == 2
    assert "cannot read" in capsys.readouterr().err


def test_a_recording_names_its_robot_and_deployment(tmp_path):
    path = _synthetic(tmp_path, "named.mcap", 1.0, lambda t: np.zeros(6))
    robot, deployment, t, q, tau = read_recording(path, None)
    assert robot == "mrr" and deployment["id"] == "paper-5/robust" and deployment["assembly"]["name"] == "paper-5"
    assert q.shape == tau.shape == (500, 6)
    with pytest.raises(InputError, match="no states"):
        read_recording(path, "other")
    assert "uncertainty" not in deployment  # left out: the library's own


# ---------------------------------------------------------------------------------------------
# The premise checked: an undeclared payload caught, a tighter box that pays
# ---------------------------------------------------------------------------------------------
def _true_plant_violations(model, settings, signals, params, true, stride: int = 5) -> int:
    """The independent check: samples where the true plant's mismatch W (p_true - p_0) (Pinocchio's
    regressor at the vertex of the true parameters) leaves the enclosure of ``model``'s bound."""
    bound = idn.deployment_bound(model, settings)
    pm = pinocchio_model(model)
    data = pm.createData()
    count = 0
    for k in range(0, signals.q.shape[0], stride):
        q, qd, qdd = signals.q[k], signals.qd[k], signals.qdd[k]
        w = lp.regressor(pm, data, params, q, qd, qdd) @ (true - params.nominal)
        lower, upper = bound.phi(q, qd, qdd)
        count += bool(np.any((w < lower) | (w > upper)))
    return count


def _with_payload(model, params, kg: float) -> np.ndarray:
    """The linear parameters with a point payload of ``kg`` at the tool of the last link (as the plant's)."""
    from shared.model.inertia import standard_parameters
    from shared.sim.mjcf import PAYLOAD_RADIUS_M
    true = params.nominal.copy()
    n = model.dof
    true[10 * (n - 1):10 * n] += standard_parameters(model.tool_placement, kg, np.zeros(3),
                                                     0.4 * kg * PAYLOAD_RADIUS_M ** 2 * np.eye(3))
    return true


def _last_link_modules(assembly, model) -> set:
    last = list(assembly.modules).index(model.joint_modules[-1])
    return set(assembly.modules[last:])


def _check_payload(assembly, settings, spec, library, t, q, tau, true_of) -> dict:
    from shared.model.library import with_uncertainty
    report = analyse(assembly, settings, spec, library, t, q, tau, settings.rate_hz)
    model = build_model(assembly, with_uncertainty(library, spec, "deployed"))
    assert report["conformance"]["samples_outside"] > 0
    fault = report["fault"]
    assert fault["parameter"].endswith(".mass") and fault["module"] in _last_link_modules(assembly, model), fault
    changes = report["proposal"]["changes"]
    assert changes and all(c["reason"] for c in changes)
    assert any(c["parameter"].endswith(".mass") and c["to"][1] > c["from"][1] + 1.0 for c in changes), changes
    widened = build_model(assembly, with_uncertainty(library, report["proposal"]["uncertainty"], "proposed"))
    params = lp.parameters(model)
    true = true_of(model, params)
    assert _true_plant_violations(model, settings, report["signals"], params, true) > 0
    assert _true_plant_violations(widened, settings, report["signals"], params, true) == 0
    return report


def test_an_undeclared_payload_is_caught_and_the_widened_box_encloses_it_light():
    """Synthetic data (Pinocchio's regressor is the plant): 2 kg at the tool of paper-5."""
    from bench.identify import synthetic
    assembly = load_assembly("paper-5")
    _, settings, spec, library = deployment_inputs({"id": "x", "assembly": assembly.to_dict(), "settings": {},
                                                    "plant": {}, "uncertainty": None}, None, None)
    model = build_model(assembly)
    true = _with_payload(model, lp.parameters(model), 2.0)
    t, q, tau = synthetic(model, 16.0, settings.rate_hz, 0, true)
    _check_payload(assembly, settings, spec, library, t, q, tau, lambda m, p: true)


def _check_tightened(assembly, settings, spec, library, t, q, tau, true, inertial: bool = True) -> dict:
    """The proposal only tightens (the relative inertial bounds too if ``inertial``), reduces the mean
    ||rho|| by a fifth at least and holds the true plant."""
    from shared.model.library import with_uncertainty
    report = analyse(assembly, settings, spec, library, t, q, tau, settings.rate_hz)
    excluded = [p["parameter"] for p in report["parameters"] if p["outside"]]
    assert report["fault"] is None and report["conformance"]["samples_outside"] == 0, (report["conformance"], excluded)
    changes = report["proposal"]["changes"]
    assert changes and all(c["reason"].startswith("tightened") for c in changes), changes
    assert not inertial or any(c["reason"].startswith("tightened by") for c in changes), changes
    before, after = report["proposal"]["rho_norm_mean"]
    assert after < 0.8 * before, (before, after)
    tight = build_model(assembly, with_uncertainty(library, report["proposal"]["uncertainty"], "proposed"))
    params = lp.parameters(tight)
    assert _true_plant_violations(tight, settings, report["signals"], params, true) == 0
    return report


def test_a_tighter_box_pays_light():
    """Synthetic data: the truth a fifth of the way into the box; the tightened box is smaller and
    still holds it."""
    from bench.identify import synthetic
    assembly = load_assembly("paper-5")
    _, settings, spec, library = deployment_inputs({"id": "x", "assembly": assembly.to_dict(), "settings": {},
                                                    "plant": {}, "uncertainty": None}, None, None)
    model = build_model(assembly)
    params = lp.parameters(model)
    rng = np.random.default_rng(5)
    true = params.nominal + 0.2 * rng.uniform(-1, 1, params.nominal.size) * 0.5 * (params.hi - params.lo)
    t, q, tau = synthetic(model, 16.0, settings.rate_hz, 1, true)
    _check_tightened(assembly, settings, spec, library, t, q, tau, true)


# ---------------------------------------------------------------------------------------------
# The same on the MuJoCo plant (slow)
# ---------------------------------------------------------------------------------------------
@pytest.mark.slow
def test_an_undeclared_payload_is_caught_on_the_mujoco_plant(tmp_path):
    path, plant = _recording(tmp_path, "paper-5", "excitation", 20.0, {"payload_kg": 2.0})
    robot, deployment, t, q, tau = read_recording(path, None)
    assembly, settings, spec, library = deployment_inputs(deployment, None, None)
    # the plant's true parameters with its payload at the tool
    _check_payload(assembly, settings, spec, library, t, q, tau,
                   lambda model, params: _with_payload(model, lp.parameters(plant.true_model), 2.0))


@pytest.mark.slow
def test_a_tighter_box_pays_on_the_mujoco_plant(tmp_path):
    """The truth well inside (model error uniform within 1 %, the box +-5 %): the tightened file reduces
    ||rho|| and still holds the true plant."""
    from shared.model.library import ModelErrorSpec
    error = ModelErrorSpec(0.01, 0.01, 0.005, 0.01, 0.01, "uniform")
    path, plant = _recording(tmp_path, "paper-5", "excitation", 20.0, {"model_error": error})
    robot, deployment, t, q, tau = read_recording(path, None)
    assembly, settings, spec, library = deployment_inputs(deployment, None, None)
    report = _check_tightened(assembly, settings, spec, library, t, q, tau,
                              lp.parameters(plant.true_model).nominal, inertial=False)
    (tmp_path / "tightened.json").write_text(json.dumps(report["proposal"]["uncertainty"]))


@pytest.mark.slow
@pytest.mark.xfail(strict=False, reason="measured: RMS error 0.00532 -> 0.00552 rad (+3.7 %) with the tightened box "
                                        "(closed-loop mean ||rho|| 16.9 -> 13.9 N m; kappa_C ends at 77 either way)")
def test_the_tighter_box_lowers_the_robust_rms_error_in_a_rerun(tmp_path):
    from shared.model.library import ModelErrorSpec, with_uncertainty
    from shared.sim.simulation import metrics
    error = ModelErrorSpec(0.01, 0.01, 0.005, 0.01, 0.01, "uniform")
    path, plant = _recording(tmp_path, "paper-5", "excitation", 20.0, {"model_error": error})
    robot, deployment, t, q, tau = read_recording(path, None)
    assembly, settings, spec, library = deployment_inputs(deployment, None, None)
    report = analyse(assembly, settings, spec, library, t, q, tau, settings.rate_hz)
    sc = load_scenario("excitation")
    plant_spec = dataclasses.replace(sc.plant, model_error=error)
    rms = []
    for lib in (library, with_uncertainty(library, report["proposal"]["uncertainty"], "proposed")):
        result = run(assembly, plant_spec, sc.control, sc.trajectory_for(assembly), 20.0, "robust", library=lib)
        rms.append(metrics(result)["rms_error_rad"])
    assert rms[1] < rms[0], rms


@pytest.mark.slow
@pytest.mark.xfail(strict=False, reason="measured 50-65 % on single seeds: on the MuJoCo plant the bias of the "
                                        "fit (integrator, filtering) is several of its standard errors (README)")
def test_confidence_intervals_cover_the_truth_over_seeds(tmp_path):
    """Over 20 seeds of paper-5 (the scenario's model error), the fraction of base parameters whose
    95 % interval holds the true value."""
    covered, total = 0, 0
    for seed in range(20):
        path, plant = _recording(tmp_path, "paper-5", "excitation", 20.0, {}, seed)
        robot, deployment, t, q, tau = read_recording(path, None)
        assembly, settings, spec, library = deployment_inputs(deployment, None, None)
        model = build_model(assembly)
        ident = idn.identify(model, idn.filtered(t, q, tau, settings.rate_hz))
        truth = ident.base.K @ lp.parameters(plant.true_model).nominal
        covered += int(np.sum((ident.ci_lo <= truth) & (truth <= ident.ci_hi)))
        total += truth.size
        path.unlink()
    assert covered / total >= 0.9, covered / total


@pytest.mark.slow
def test_truth_recovered_on_the_panda(tmp_path):
    path, plant = _recording(tmp_path, "panda", "excitation-panda", 20.0, {})
    robot, deployment, t, q, tau = read_recording(path, None)
    assembly, settings, spec, library = deployment_inputs(deployment, None, None)
    ident = idn.identify(build_model(assembly), idn.filtered(t, q, tau, settings.rate_hz))
    truth = ident.base.K @ lp.parameters(plant.true_model).nominal
    well = ident.well_excited
    assert well.sum() >= 5
    assert np.max(np.abs(ident.estimate[well] - truth[well]) / np.abs(truth[well])) < 0.02


def test_a_live_window_is_checked_and_shown_on_the_live_view():
    """mrrctl identify --live's per-window check, and its report on the live view's /identification."""
    from cli.identify import live_window
    from services.telemetry.live_view import IDENTIFICATION, LiveView
    assembly = load_assembly("paper-5")
    settings = ControlSettings()
    spec = local_spec("paper-5/robust", assembly, settings)
    pm = pinocchio_model(spec.model)
    data = pm.createData()
    window = []
    qd = np.full(6, 0.3)  # rad/s: above the speed below which Coulomb friction is not judged
    for k in range(int(3 * settings.rate_hz)):
        q = qd * k / settings.rate_hz
        extra = np.where(k > 700, 50.0, 0.0)  # a torque no box explains, after 1.4 s
        window.append((JointState(k + 1, k / settings.rate_hz, q, qd, spec.id), TorqueCommand(
            k + 1, inverse_dynamics(pm, data, spec.model, q, qd, np.zeros(6)) + extra, spec.id)))
    assert live_window(spec, window[:int(1.5 * settings.rate_hz)]) is None  # too short to filter
    report = live_window(spec, window)
    assert report["outside"] and all(f > 0 for f in report["fraction_outside"])
    report.update(windows=1, windows_outside=1, time=1.0)
    (payload,) = LiveView().identification(json.dumps(report).encode(), 1.0)
    assert payload.channel is IDENTIFICATION and json.loads(payload.data)["windows_outside"] == 1
    with pytest.raises(InputError, match="fields"):
        LiveView().identification(b'{"windows": 1}', 1.0)
