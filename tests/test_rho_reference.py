"""rho and kappa_eff against an independent reference at the states a simulation run really visited:
true robots drawn from the interval box (vertices and random points of the model's inertial,
armature and friction boxes), their model-mismatch torque w_ID = tau(q, qd, y; Delta) -
tau(q, qd, y; Delta_0) - d by Pinocchio's rnea of each drawn robot minus the nominal, at the (q, qd,
y) the robust controller was called with in the run. The controller's rho must cover |w_ID| per
joint (eq. 13) and its kappa_eff must be at least 1 + max ||w_ID|| and 1 + the norm of the per-joint
worst |w_ID| (eq. 27); and the bounds must be
tight: the largest |w_ID| over the draws reaches a stated share of rho per joint (a bound ten times
too wide fails), for the exact hull and for IANEA (whose own box is the physical one, eq. 5)."""
from __future__ import annotations

from dataclasses import replace

import numpy as np
import pinocchio as pin
import pytest

from shared.control import bounds
from shared.control.controller import _box_vertex
from shared.model.assembly import load_assembly
from shared.model.dynamics import pinocchio_model
from shared.model.robot import build_model, friction_torque, rest_configuration
from shared.runtime.motion import named_trajectory, scenario_trajectories
from shared.sim.simulation import load_scenario, run
from test_bounds import physical_draws

pytestmark = pytest.mark.filterwarnings("ignore:.*triangle inequality")

SECONDS = 2.0
EVERY = 20  # every 20th logged state (50 of the 1000)
DRAWS = 48  # random robots: half at random vertices, half at random points of the box
# the largest |w_ID| of the draws reaches at least this share of rho on every joint. The exact hull
# is attained by the worst vertex (1.0 to rounding) where the friction is viscous-Coulomb (paper-3);
# the Panda's sigmoid friction is bounded by its mean value, reached to 0.84-0.98. IANEA against
# random physical draws (half at vertices) reaches 0.32-0.45 on paper-3 and 0.12-0.73 on the Panda at
# these states; a bound ten times too wide stays below a tenth of that.
EXACT_SHARE = {"paper-3": 0.99, "panda": 0.8}
IANEA_SHARE = {"paper-3": 0.2, "panda": 0.08}


@pytest.fixture(scope="module", params=sorted(EXACT_SHARE))
def logged(request):
    """The model, the settings, the robust controller's (q, qd, y, rho) of every cycle of a run with
    a disturbance bound (paper-3, whose n0 smooths the Coulomb friction, and the Panda, whose rho is
    the bound's own: there the floor of eq. 27 is close to 1 + the reference), and the run's result."""
    scenario = load_scenario("paper-assemblies")
    # kappa_C starts at 1: the floor 1 + ||rho|| of eq. 27 is what kappa_eff is at first
    # the noise-free part of rho (rho_noise off: its tightness is what is measured); the Panda at these 500 Hz
    # settings is beyond the coupled cap and the sampled-loop margin: accepted with both flags
    settings = replace(scenario.control, disturbance_bound=0.2, mc_samples=200, kappa_init=1.0,
                       allow_kappa_over_cap=True, rho_noise=False, allow_sampled_instability=True)
    assembly = load_assembly(request.param)
    model = build_model(assembly)
    calls = {}
    real = bounds.ExactHull.nominal_and_rho

    def logging(self, q, qd, y):
        tau0, rho = real(self, q, qd, y)
        calls.setdefault(id(self), []).append((q.copy(), qd.copy(), y.copy(), rho.copy()))
        return tau0, rho
    mp = pytest.MonkeyPatch()
    mp.setattr(bounds.ExactHull, "nominal_and_rho", logging)
    try:
        trajectory = named_trajectory("paper", model, rest_configuration(model.limits), scenario_trajectories())
        result = run(assembly, scenario.plant, settings, trajectory, SECONDS, "robust")
    finally:
        mp.undo()
    (states,) = [c for c in calls.values() if len(c) >= result.t.size]  # the controller's bound, one call a cycle
    states = states[-result.t.size:]  # (after its warm-up at build time)
    return model, settings, states, result


def _w_id(model, robots, pm0, q, qd, y, d_max, smoothing=None):
    """(draws, n) |w_ID| of the drawn robots (Pinocchio model, friction parameters, the true velocity
    their friction sees), the disturbance at its worst (|d_i| = d_max, against w); against the model's
    nominal, or (``smoothing``, rad/s) against the controller's n0, whose Coulomb term is
    f_c tanh(qd / smoothing) instead of f_c sign(qd)."""
    tau0 = pin.rnea(pm0, pm0.createData(), q, qd, y) + friction_torque(model, qd)
    if smoothing is not None:
        for g in model.friction:
            if g.kind == "viscous_coulomb":
                f_c = g.params.nominal[:, 1]
                tau0[g.joints] += f_c * (np.tanh(qd[g.joints] / smoothing) - np.sign(qd[g.joints]))
    mismatch = np.array([pin.rnea(pm, pm.createData(), q, qd, y) + friction_torque(model, qd_true, f) - tau0
                         for pm, f, qd_true in robots])
    return np.abs(mismatch) + d_max


def _robot(model, p):
    """(Pinocchio model, friction parameters) of the flat parameter vector ``p`` (inertial, armature, friction)."""
    n = model.dof
    friction, at = [], 11 * n
    for g in model.friction:
        size = g.params.nominal.size
        friction.append(p[at:at + size].reshape(g.params.nominal.shape))
        at += size
    return pinocchio_model(model, p[:10 * n].reshape(n, 10), p[10 * n:11 * n]), friction


def _worst_vertices(model, q, qd, y, delta):
    """For each joint and sign, the robot at the box vertex that drives that joint's w_ID furthest,
    its friction at the true velocity qd +- delta (the measurement noise rho allows for), found by rnea
    alone: each parameter moved from its lower to its upper bound (the others nominal) shows which
    end pushes the joint's torque up (tau is linear in every parameter)."""
    boxes = [model.inertial, model.armature, *(g.params for g in model.friction)]
    nominal = np.concatenate([b.nominal.ravel() for b in boxes])
    lo = np.concatenate([b.box.lo.ravel() for b in boxes])
    hi = np.concatenate([b.box.hi.ravel() for b in boxes])
    free = np.flatnonzero(hi - lo > 1e-290)  # (a massless link's exact zeros stay)

    def tau(p, qd_true):
        pm, friction = _robot(model, p)
        return pin.rnea(pm, pm.createData(), q, qd, y) + friction_torque(model, qd_true, friction)
    vertices = []
    for side in (1.0, -1.0):
        qd_true = qd + side * delta
        up = np.zeros((nominal.size, model.dof))
        for j in free:
            a, b = nominal.copy(), nominal.copy()
            a[j], b[j] = lo[j], hi[j]
            up[j] = tau(b, qd_true) - tau(a, qd_true)
        for i in range(model.dof):
            p = nominal.copy()
            p[free] = np.where(side * up[free, i] >= 0, hi[free], lo[free])
            vertices.append((*_robot(model, p), qd_true))
    return vertices


def _box_draws(model, rng, qd, physical=None):
    """Robots drawn from the standard-parameter box, their friction at ``qd`` (``physical``: these
    inertial parameters (DRAWS, n, 10) instead, with the armature and friction drawn)."""
    robots = []
    for k in range(DRAWS):
        if k % 2 == 0:
            inertial, armature = _box_vertex(model, rng)
            friction = [np.where(rng.random(g.params.box.lo.shape) < 0.5, g.params.box.lo, g.params.box.hi)
                        for g in model.friction]
        else:
            box, arm = model.inertial.box, model.armature.box
            exact = box.hi - box.lo < 1e-290  # a massless link's zeros (only outward rounding)
            inertial = np.where(exact, model.inertial.nominal, rng.uniform(box.lo, box.hi))
            armature = rng.uniform(arm.lo, arm.hi)
            friction = [rng.uniform(g.params.box.lo, g.params.box.hi) for g in model.friction]
        if physical is not None:
            inertial = physical[k]
        robots.append((pinocchio_model(model, inertial, armature), friction, qd))
    return robots


def test_rho_and_kappa_eff_cover_w_id_of_drawn_robots_at_the_logged_states(logged):
    model, settings, states, result = logged
    floor = result.kappa_eff > result.kappa_c
    assert floor[::EVERY].sum() >= 5  # the floor binds at states checked (until the tuner raises kappa_C)
    rng, pm0 = np.random.default_rng(18), pinocchio_model(model)
    d_max = np.full(model.dof, settings.disturbance_bound)
    delta = settings.velocity_noise_sigmas * settings.sigma_qd
    share = np.zeros(model.dof)
    for k in range(0, len(states), EVERY):
        q, qd, y, rho = states[k]
        robots = _box_draws(model, rng, qd) + _worst_vertices(model, q, qd, y, delta)
        worst = _w_id(model, robots, pm0, q, qd, y, d_max).max(axis=0)
        assert np.all(worst <= rho * (1 + 1e-9) + 1e-9), (k, worst - rho)  # eq. 13, per joint
        # eq. 27 against the reference, w_ID relative to the controller's own n0: kappa_eff >= 1 + ||w_ID||
        # for every drawn robot, and >= 1 + the norm of the per-joint worst (the smallest rho the draws
        # allow), which a floor below 1 + ||rho|| fails
        w = _w_id(model, robots, pm0, q, qd, y, d_max, settings.friction_smoothing)
        assert result.kappa_eff[k] >= 1.0 + np.linalg.norm(w, axis=1).max(), k
        floor_k = 1.0 + np.linalg.norm(w.max(axis=0))
        assert result.kappa_eff[k] >= floor_k * (1 - 1e-9), (k, result.kappa_eff[k], floor_k)
        share = np.maximum(share, (worst - d_max) / (rho - d_max))
    print(f"exact hull: largest |w_ID| / rho per joint (disturbance off) {np.round(share, 3)}")
    assert np.all(share >= EXACT_SHARE[model.name]), share


def test_ianea_is_tight_against_physical_draws_at_the_logged_states(logged):
    model, settings, states, _ = logged
    ianea = bounds.IANEA(model, settings.disturbance_bound,
                         settings.velocity_noise_sigmas * settings.sigma_qd)
    rng, pm0 = np.random.default_rng(13), pinocchio_model(model)
    d_max = np.full(model.dof, settings.disturbance_bound)
    share = np.zeros(model.dof)
    for k in range(0, len(states), EVERY):
        q, qd, y, _ = states[k]
        rho = ianea.rho(q, qd, y)
        # IANEA's box: link mass, CoM and inertia (eq. 5, half at vertices); armature and friction as above
        robots = _box_draws(model, rng, qd, physical_draws(rng, model, DRAWS))
        worst = _w_id(model, robots, pm0, q, qd, y, d_max).max(axis=0)
        assert np.all(worst <= rho * (1 + 1e-9) + 1e-9), (k, worst - rho)
        share = np.maximum(share, (worst - d_max) / (rho - d_max))
    print(f"IANEA: largest |w_ID| / rho per joint (disturbance off) {np.round(share, 3)}")
    assert np.all(share >= IANEA_SHARE[model.name]), share
