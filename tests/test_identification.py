"""Identification from recordings (shared/identification.py, ``mrrctl identify``): the excitation
trajectory, truth recovered on a simulated recording, and bad input refused with its reason."""
from __future__ import annotations

import dataclasses
import json
import warnings

import numpy as np
import pytest

from services.cli.identify import analyse, deployment_inputs, read_recording
from services.cli.main import main
from shared import identification as idn
from shared.assembly import load_assembly
from shared.control import ControlSettings
from shared.deployment import local_spec
from shared.dynamics import gravity_torque, pinocchio_model
from shared.errors import InputError
from shared.messages import JointState, TorqueCommand
from shared.model import build_model
from shared.motion import named_trajectory, scenario_trajectories
from shared.plant import Plant
from shared.recording import Recorder, record_run
from shared.simulation import load_scenario, run
from shared.trajectory import check_within_limits, rest_configuration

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
    _, _, condition = idn.excitation_shape(paper5, 5, 10.0, 0.8, 0)
    assert condition < idn.CONDITION_LIMIT
    pm = pinocchio_model(paper5)
    base, params = idn.base_of(paper5), idn.parameters(paper5)
    a, b = idn._shape(np.random.default_rng(7).standard_normal(2 * 6 * 4), 6, 5)
    random = idn.fourier_within(paper5, a, b, 10.0, 0.5 * (lim.position_lower + lim.position_upper), 0.8)
    s = random.sample_many(np.arange(48) * 10.0 / 48)
    assert idn.condition_number(idn.regressor(pm, pm.createData(), params, s.q, s.qd, s.qdd)[:, base.independent]) \
        > condition


def test_base_parameters_reproduce_the_torque(paper5):
    """W p = W_base (K p) for every state: the base parameters lose nothing of the torque."""
    pm = pinocchio_model(paper5)
    params, base = idn.parameters(paper5), idn.base_of(paper5)
    W = idn.regressor(pm, pm.createData(), params, *idn.random_states(paper5, 20, 3))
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
    truth = ident.base.K @ idn.parameters(plant.true_model).nominal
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
    assert json.loads(json.dumps(deployment))["uncertainty"] is None
