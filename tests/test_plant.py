"""The MuJoCo plant: true parameters, noise, payload, disturbance, zero-order hold, clipping (issue 4)."""
import mujoco
import numpy as np
import pinocchio as pin
import pytest

from shared.core.errors import InputError
from shared.model.assembly import load_assembly
from shared.model.dynamics import TOOL_FRAME, gravity_torque, pinocchio_model
from shared.model.library import GazSigmoid, ModelErrorSpec
from shared.model.plant_spec import PlantSpec
from shared.model.robot import build_model
from shared.sim.plant import Plant, _index

pytestmark = pytest.mark.filterwarnings("ignore:.*triangle inequality")

PANDA_READY = np.array([0.0, -0.785, 0.0, -2.356, 0.0, 1.571, 0.785])
PAPER_ERROR = ModelErrorSpec(mass=0.04, inertia=0.04, com=0.02, friction=0.08, motor_inertia=0.04)


@pytest.fixture(scope="module")
def paper5():
    return load_assembly("paper-5")


@pytest.fixture(scope="module")
def panda():
    return load_assembly("panda")


def _hold_torque(plant: Plant, q: np.ndarray, payload_kg: float) -> np.ndarray:
    """Gravity torque of the plant's true model at q plus the payload's, by Pinocchio:
    tau = g(q) - J_tool(q)^T (m g_vec)."""
    pm = pinocchio_model(plant.true_model)
    data = pm.createData()
    tau = gravity_torque(pm, data, q)
    fid = pm.getFrameId(TOOL_FRAME)
    J = pin.computeFrameJacobian(pm, data, q, fid, pin.ReferenceFrame.LOCAL_WORLD_ALIGNED)[:3]
    return tau - J.T @ (payload_kg * plant.true_model.gravity)


def _velocity_after_one_step(plant: Plant, q: np.ndarray, tau: np.ndarray) -> float:
    plant.reset(q)
    plant.step(tau)
    return float(np.abs(plant.true_state()[1]).max())


def test_same_seed_same_run_and_other_seed_other_noise(paper5):
    spec = PlantSpec(model_error=PAPER_ERROR, seed=7, payload_kg=1.0)
    a, b = Plant(paper5, spec), Plant(paper5, spec)
    c = Plant(paper5, PlantSpec(model_error=PAPER_ERROR, seed=8, payload_kg=1.0))
    rng = np.random.default_rng(0)
    for _ in range(50):
        tau = rng.uniform(-5, 5, a.dof)
        ma, mb, mc = a.measure(), b.measure(), c.measure()
        np.testing.assert_array_equal(ma[0], mb[0])
        np.testing.assert_array_equal(ma[1], mb[1])
        assert not np.array_equal(ma[0], mc[0])
        for p in (a, b, c):
            p.step(tau)
    np.testing.assert_array_equal(a.true_state()[0], b.true_state()[0])
    # reset restarts the noise stream too
    a.reset()
    b.reset()
    np.testing.assert_array_equal(a.measure()[1], b.measure()[1])


def test_a_plant_built_like_another_runs_as_a_new_build_with_a_state_of_its_own(paper5):
    """``like`` (a redeployment of the same robot): the compiled model is shared, the run is the
    same bit for bit as a plant built anew, and the two states stay apart."""
    spec = PlantSpec(model_error=PAPER_ERROR, seed=7, payload_kg=1.0, disturbance_nm=(0.5,) * 6,
                     disturbance_start_s=0.02)
    first = Plant(paper5, spec)
    rng = np.random.default_rng(1)
    for _ in range(20):  # the first one has run before the second is built
        first.step(rng.uniform(-5, 5, first.dof))
    moved = first.true_state(), first.time
    like, anew = Plant(paper5, spec, like=first), Plant(paper5, spec)
    assert like._mj is first._mj and like.true_model is first.true_model and anew._mj is not first._mj
    assert like.time == 0.0 and not np.any(like.true_state()[1])
    for _ in range(50):
        tau = rng.uniform(-5, 5, like.dof)
        for a, b in zip(like.measure(), anew.measure()):
            np.testing.assert_array_equal(a, b)
        like.step(tau)
        anew.step(tau)
    for a, b in zip(like.true_state(), anew.true_state()):
        np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(like.applied_torque, anew.applied_torque)
    assert first.time == moved[1]  # untouched by the other's steps
    for a, b in zip(first.true_state(), moved[0]):
        np.testing.assert_array_equal(a, b)


def test_measurement_noise_statistics(paper5):
    spec = PlantSpec(sigma_q=4e-4, sigma_qd=0.03, seed=3)
    plant = Plant(paper5, spec)
    q_true, qd_true = plant.true_state()
    samples = 20000
    dq = np.empty((samples, plant.dof))
    dqd = np.empty((samples, plant.dof))
    for k in range(samples):
        q, qd = plant.measure()
        dq[k], dqd[k] = q - q_true, qd - qd_true
    # std estimate of N Gaussian samples: relative standard error 1/sqrt(2N) = 0.5 %
    np.testing.assert_allclose(dq.std(axis=0), 4e-4, rtol=0.03)
    np.testing.assert_allclose(dqd.std(axis=0), 0.03, rtol=0.03)
    assert np.all(np.abs(dq.mean(axis=0)) < 4 * 4e-4 / np.sqrt(samples))
    assert np.all(np.abs(dqd.mean(axis=0)) < 4 * 0.03 / np.sqrt(samples))
    # joints are independent
    corr = np.corrcoef(dqd.T)
    assert np.abs(corr - np.eye(plant.dof)).max() < 0.05


def test_true_parameters_are_the_perturbed_ones(paper5):
    nominal = build_model(paper5)
    plant = Plant(paper5, PlantSpec(model_error=PAPER_ERROR))
    np.testing.assert_allclose(plant.true_model.mass.nominal, 1.04 * nominal.mass.nominal, rtol=1e-12)
    np.testing.assert_allclose(plant.true_model.armature.nominal, 1.04 * nominal.armature.nominal, rtol=1e-12)
    mj = mujoco.MjModel.from_xml_string(plant.mjcf)
    np.testing.assert_allclose(mj.dof_damping, 1.08 * nominal.friction[0].params.nominal[:, 0], rtol=1e-12)
    np.testing.assert_allclose(mj.opt.timestep, 1.0 / (500 * 4))


def test_payload_raises_the_gravity_hold_torque_by_its_weight_times_lever(panda):
    """At rest, the torque that holds the arm is g(q) of the true model plus the payload's weight
    through the tool Jacobian (computed with Pinocchio, independently of MuJoCo)."""
    spec = PlantSpec(rate_hz=1000, model_error=ModelErrorSpec(mass=0.05, inertia=0.05, com=0.025, mode="uniform"),
                     payload_kg=1.5, sigma_q=0.0, sigma_qd=0.0, seed=2)
    plant = Plant(panda, spec)
    hold = _hold_torque(plant, PANDA_READY, spec.payload_kg)
    without = _hold_torque(plant, PANDA_READY, 0.0)
    # joint 2 (shoulder pitch): the payload's extra torque is m g times the tool's horizontal lever
    pm = pinocchio_model(plant.true_model)
    data = pm.createData()
    pin.framesForwardKinematics(pm, data, PANDA_READY)
    lever = data.oMf[pm.getFrameId(TOOL_FRAME)].translation[0] - data.oMi[2].translation[0]
    assert lever > 0.3
    g = -plant.true_model.gravity[2]
    assert abs(abs(hold[1] - without[1]) - 1.5 * g * lever) < 1e-9
    # the plant stays at rest under the hold torque and falls without the payload's share
    assert _velocity_after_one_step(plant, PANDA_READY, hold) < 1e-6
    assert _velocity_after_one_step(plant, PANDA_READY, without) > 1e-3


def test_disturbance_is_a_step_of_joint_torques(panda):
    d = np.array([3.0, -2.0, 1.0, 2.0, 0.5, -0.5, 0.3])
    spec = PlantSpec(rate_hz=1000, payload_kg=0.0, sigma_q=0.0, sigma_qd=0.0, disturbance_start_s=0.01,
                     disturbance_nm=tuple(d))
    plant = Plant(panda, spec)
    hold = _hold_torque(plant, PANDA_READY, 0.0)
    np.testing.assert_array_equal(plant.disturbance(0.0), 0.0)
    np.testing.assert_array_equal(plant.disturbance(0.01), d)
    # before the step the gravity torque holds; afterwards gravity minus the disturbance does
    plant.reset(PANDA_READY)
    for _ in range(10):
        plant.step(hold)
    assert np.abs(plant.true_state()[1]).max() < 1e-6
    q_start = plant.true_state()[0]
    plant.step(hold)
    assert np.abs(plant.true_state()[1]).max() > 1e-3
    plant.reset(q_start)
    for _ in range(10):
        plant.step(hold)
    at_step = plant.true_state()[0]
    for _ in range(5):
        plant.step(hold - d)
    np.testing.assert_allclose(plant.true_state()[0], at_step, atol=1e-9)
    assert np.abs(plant.true_state()[1]).max() < 1e-6


def test_zero_order_hold_matches_a_hand_driven_mujoco(paper5):
    """One plant step = `substeps` mj_steps with the same ctrl; a torque changed between substeps
    gives a different state (so the comparison can fail)."""
    spec = PlantSpec(model_error=PAPER_ERROR, substeps=4)
    plant = Plant(paper5, spec)
    q0 = np.array([0.3, -0.4, 0.2, 0.5, -0.3, 0.1])
    plant.reset(q0)
    mj = mujoco.MjModel.from_xml_string(plant.mjcf)
    held, switched = mujoco.MjData(mj), mujoco.MjData(mj)
    for data in (held, switched):
        data.qpos[:] = q0
        mujoco.mj_forward(mj, data)
    rng = np.random.default_rng(5)
    for _ in range(20):
        tau = rng.uniform(-20, 20, plant.dof)
        plant.step(tau)
        for k in range(4):
            held.ctrl[:] = tau
            switched.ctrl[:] = tau if k < 2 else 0.5 * tau
            mujoco.mj_step(mj, held)
            mujoco.mj_step(mj, switched)
    q, qd = plant.true_state()
    np.testing.assert_array_equal(q, held.qpos)
    np.testing.assert_array_equal(qd, held.qvel)
    assert np.abs(qd - switched.qvel).max() > 1e-3
    assert plant.time == pytest.approx(20 * 4 * mj.opt.timestep)


def test_sigmoid_friction_is_applied_exactly_at_every_substep(panda):
    """The Panda's Gaz sigmoid friction, written out here from its formula, applied as a joint torque
    at each physics substep of a hand-driven MuJoCo, gives the plant's trajectory."""
    plant = Plant(panda, PlantSpec(rate_hz=1000, model_error=ModelErrorSpec(friction=0.08), sigma_q=0, sigma_qd=0))
    phi = plant.true_model.friction[0].params.nominal
    p1, p2, p3 = phi[:, 0], phi[:, 1], phi[:, 2]

    def sigmoid(qd):
        return p1 / (1 + np.exp(-p2 * (qd + p3))) - p1 / (1 + np.exp(-p2 * p3))

    plant.reset(PANDA_READY)
    mj = mujoco.MjModel.from_xml_string(plant.mjcf)
    data = mujoco.MjData(mj)
    data.qpos[:] = PANDA_READY
    mujoco.mj_forward(mj, data)
    hold = _hold_torque(plant, PANDA_READY, 0.0)
    for k in range(200):
        tau = hold + 2.0 * np.sin(0.05 * k + np.arange(7))
        plant.step(tau)
        for _ in range(4):
            data.ctrl[:] = tau
            data.qfrc_applied[:] = -sigmoid(data.qvel)
            mujoco.mj_step(mj, data)
    np.testing.assert_allclose(plant.true_state()[1], data.qvel, rtol=0, atol=1e-12)
    assert np.abs(data.qvel).max() > 0.05  # it moved, so friction mattered


def test_the_plants_sigmoid_evaluator_gives_the_formula_bit_for_bit():
    """Gaz et al.'s tau_f = p1 / (1 + exp(-p2 (qd + p3))) - p1 / (1 + exp(-p2 p3)), written out here."""
    rng = np.random.default_rng(5)
    params = np.column_stack([rng.uniform(0.01, 2.0, 9), rng.uniform(1.0, 100.0, 9), rng.uniform(-0.2, 0.2, 9)])
    p1, p2, p3 = params.T
    f, out = GazSigmoid.evaluator(params), np.empty(9)
    for qd in (rng.normal(0.0, 2.0, 9), np.zeros(9), np.full(9, 40.0), np.full(9, -40.0), rng.normal(0.0, 1e-9, 9)):
        f(qd, out)
        formula = p1 / (1.0 + np.exp(-p2 * (qd + p3))) - p1 / (1.0 + np.exp(-p2 * p3))
        assert np.array_equal(out, formula) and np.array_equal(GazSigmoid.evaluate(params, qd), formula)
    assert _index(np.array([2, 3, 4])) == slice(2, 5)  # a view of contiguous joints
    assert np.array_equal(_index(np.array([0, 2])), [0, 2])


@pytest.mark.parametrize("name, rate, q0", [
    ("paper-5", 500.0, [0.3, 0.6, 0.2, 0.8, -0.5, 0.4]),  # IMPROV: armatures up to 1.34 kg m^2
    ("panda", 1000.0, PANDA_READY),  # light wrist, sigmoid friction applied explicitly
])
def test_implicitfast_integration_is_stable_and_converges_with_finer_substeps(name, rate, q0):
    """A computed-torque PD tracking a 0.5 Hz sine for 1 s: the state at 4 and 16 substeps against
    64 substeps per control period. First-order convergence: 4x finer, about 4x closer."""
    q0 = np.asarray(q0)
    finals = {}
    for substeps in (4, 16, 64):
        plant = Plant(load_assembly(name), PlantSpec(rate_hz=rate, substeps=substeps, model_error=PAPER_ERROR,
                                                     sigma_q=0.0, sigma_qd=0.0))
        pm = pinocchio_model(plant.true_model)
        data = pm.createData()
        plant.reset(q0)
        for k in range(int(rate)):
            q, qd = plant.true_state()
            ref = q0 + 0.3 * np.sin(np.pi * k / rate)
            plant.step(gravity_torque(pm, data, q) + np.diag(pin.crba(pm, data, q)) * (100 * (ref - q) - 20 * qd))
        finals[substeps] = plant.true_state()
        assert np.all(np.isfinite(finals[substeps][1]))
    coarse = np.abs(finals[4][0] - finals[64][0]).max()
    fine = np.abs(finals[16][0] - finals[64][0]).max()
    assert coarse < 3e-4
    assert fine < coarse / 2.5


def test_torque_is_clipped_to_the_limits(paper5):
    a, b = Plant(paper5, PlantSpec()), Plant(paper5, PlantSpec())
    limit = a.true_model.limits.torque
    signs = np.array([1, -1, 1, -1, 1, -1])
    a.step(3.0 * signs * limit)
    b.step(signs * limit)
    np.testing.assert_array_equal(a.applied_torque, signs * limit)
    np.testing.assert_array_equal(a.true_state()[1], b.true_state()[1])


def test_reset_defaults_to_rest_and_checks_q0(panda):
    plant = Plant(panda, PlantSpec(rate_hz=1000))
    q, qd = plant.true_state()
    lim = plant.true_model.limits
    assert np.all((q >= lim.position_lower) & (q <= lim.position_upper)) and np.all(qd == 0)
    assert q[3] == pytest.approx(0.5 * (lim.position_lower[3] + lim.position_upper[3]))  # 0 is outside
    assert q[0] == 0.0
    with pytest.raises(InputError, match=r"q0\[3\].*panda_joint4"):
        plant.reset(np.zeros(7))


@pytest.mark.parametrize("field, value, where", [
    ("rate_hz", -500, "plant.rate_hz"), ("substeps", 0, "plant.substeps"), ("substeps", 2.5, "plant.substeps"),
    ("sigma_q", -1e-4, "plant.sigma_q"), ("payload_kg", float("nan"), "plant.payload_kg"),
    ("disturbance_start_s", -1, "plant.disturbance_start_s"), ("disturbance_nm", [1, "x"], "plant.disturbance_nm[1]"),
    ("model_error", {"mass": 0.1, "mode": "gaussian"}, "plant.model_error.mode"), ("seed", -3, "plant.seed"),
    ("colour", "red", "plant"),
])
def test_bad_plant_fields_raise_input_error_naming_them(field, value, where):
    with pytest.raises(InputError) as err:
        PlantSpec.from_dict({field: value})
    assert err.value.where == where


def test_plant_spec_round_trips_through_json_dict():
    spec = PlantSpec(rate_hz=1000, model_error=PAPER_ERROR, payload_kg=2.0, disturbance_start_s=25.0,
                     disturbance_nm=(14, 14, 10, 10, 8, 8))
    assert PlantSpec.from_dict(spec.to_dict()) == spec
    assert PlantSpec.from_dict({"disturbance_start_s": None}).disturbance_start_s == float("inf")


def test_bad_plant_inputs(paper5):
    with pytest.raises(InputError, match="disturbance_nm"):
        Plant(paper5, PlantSpec(disturbance_nm=(1.0, 2.0)))
    plant = Plant(paper5, PlantSpec())
    with pytest.raises(InputError, match="plant.step tau"):
        plant.step(np.full(6, np.nan))
    with pytest.raises(InputError, match=r"shape \(6,\)"):
        plant.step(np.zeros(5))
    assert plant.time == 0.0
