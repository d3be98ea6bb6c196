"""Control benchmark: robust controller step time, rho bound cost / tightness / soundness,
deployment (init) time and the lambda_M Monte Carlo convergence (paper Fig. 3), per assembly.

Every timing has an anchor measured in the same run on the same states: Pinocchio's own rnea +
computeJointTorqueRegressor + crba (``pinocchio_anchor_us_p50``), and the step's ratio to it
(``step_over_anchor``). The anchor and the step are timed in alternating blocks of BLOCK calls, so
that a change of the machine's load during the run reaches both alike (``pinocchio_anchor_halves_us_p50``:
the anchor over the first and the second half of the run).

States are "realistic random-ish": the paper's eq. 32 reference (sin^2 per joint, the frequencies
of Sec. V, amplitudes half of what the limits allow) sampled at the control rate, the measured
state off the reference by a seeded 2 mrad tracking error and sigma_qd velocity noise. Timings run
with the garbage collector disabled, as a real-time loop would.
"""
from __future__ import annotations

import gc
import time

import numpy as np
import pinocchio as pin

from shared.control.bounds import make_bound
from shared.control.controller import ControlSettings, make_controller, make_deployment
from shared.control.gains import inertia_eigenvalue_samples
from shared.model.assembly import load_assembly
from shared.model.dynamics import pinocchio_model
from shared.model.library import ModelErrorSpec, perturbed_library
from shared.model.library_loader import load_library
from shared.model.robot import build_model, friction_torque
from shared.runtime.trajectory import Reference, sin_squared_within
from shared.sim.simulation import load_scenario

ASSEMBLIES = ("paper-1", "paper-2", "paper-3", "paper-4", "paper-5", "paper-6", "panda")
PAPER_OMEGA = (0.22, 0.15, 0.18, 0.2, 0.28, 0.32, 0.3)  # rad/s, Sec. V eq. 32
CURVE_COUNTS = (10, 20, 50, 100, 200, 500, 1000)
CURVE_SEEDS = (0, 1, 2, 3, 4)
WARMUP = 200  # untimed first steps
BLOCK = 50  # calls per block when timings alternate
INIT_REPEATS = 5
TRACKING_ERROR = 0.002  # rad
PARAMETER_DRAWS = 10  # "true" robots per assembly for the containment check


def add_arguments(parser) -> None:
    parser.add_argument("--assemblies", default=",".join(ASSEMBLIES),
                        help="comma-separated assembly names or paths (default: the seven shipped ones)")
    parser.add_argument("--steps", type=int, default=5000, help="timed control steps per assembly")
    parser.add_argument("--states", type=int, default=200,
                        help="states for the bound tightness and the containment check")
    parser.add_argument("--seed", type=int, default=0)


def _us(ns: np.ndarray, q: float) -> float:
    return round(float(np.percentile(ns, q)) / 1e3, 2)


def _states(model, deployment, count: int, rng: np.random.Generator):
    """(q, qd, reference, y) along the eq. 32 reference at the control rate."""
    s, g = deployment.settings, deployment.gains
    traj = sin_squared_within(model, np.resize(PAPER_OMEGA, model.dof), 0.5)
    ref = traj.sample_many(np.arange(count) / s.rate_hz)
    q = ref.q + rng.normal(0.0, TRACKING_ERROR, ref.q.shape)
    qd = ref.qd + rng.normal(0.0, s.sigma_qd, ref.qd.shape)
    y = ref.qdd + g.kd * (ref.qd - qd) + g.kp * (ref.q - q)  # eq. 7 without the integral
    return q, qd, ref, y


def _timed(fn, count: int, *others) -> np.ndarray | list[np.ndarray]:
    """ns per call of fn(k), k < count, the warm-up dropped; with ``others``, a list of such arrays, one
    per function, the functions taking turns in blocks of BLOCK calls (each sees k = 0, 1, ... in order)."""
    fns = (fn, *others)
    outs = [np.empty(count, dtype=np.int64) for _ in fns]
    clock = time.perf_counter_ns
    for start in range(0, count, BLOCK):
        for f, out in zip(fns, outs):
            for k in range(start, min(start + BLOCK, count)):
                t0 = clock()
                f(k)
                out[k] = clock() - t0
    outs = [out[WARMUP:] for out in outs]
    return outs if others else outs[0]


def _true_models(assembly, count: int, seed: int):
    """'True' robots: every body and joint parameter of every module drawn uniformly within the
    library's relative uncertainty bounds (the draw is realisable from the module data, so both
    bound methods must enclose it); the first two at +bound and -bound on every parameter. Module
    overrides and absolute bounds of an uncertainty side file are not reproduced (the shipped
    libraries have none)."""
    library = load_library(assembly.library, assembly.source_dir)
    relative = library.uncertainty.relative
    for k in range(count):
        # the edge draws sit a relative 1e-9 inside the bounds: 1 + e rounded may exceed the box edge
        sign, mode = ((1.0 - 1e-9, "fixed"), (-1.0 + 1e-9, "fixed"))[k] if k < 2 else (1.0, "uniform")
        spec = ModelErrorSpec(**{c: sign * e for c, e in relative.items()}, mode=mode)
        yield build_model(assembly, perturbed_library(library, spec, seed + k))


def _containment(assembly, model, bounds: dict, q, qd, y, seed: int, delta: float = 0.0) -> dict:
    """(true robot, state) pairs where some |w_ID,i| (eq. 10, d = 0) exceeds rho_i (eq. 13). With
    ``delta``: the true velocity drawn uniformly within +-delta of the measured one (half the
    states measured within delta of a reversal), in the friction term (the bound's noise term)."""
    rng = np.random.default_rng(seed + 7)
    if delta:
        qd = qd.copy()
        near = rng.random(qd.shape) < 0.5
        qd[near] = rng.uniform(-delta, delta, int(near.sum()))  # around a reversal
    pm0 = pinocchio_model(model)
    data0 = pm0.createData()
    nominal = np.array([pin.rnea(pm0, data0, q[k], qd[k], y[k]) + friction_torque(model, qd[k])
                        for k in range(len(q))])
    rho = {name: np.array([b.rho(q[k], qd[k], y[k]) for k in range(len(q))]) for name, b in bounds.items()}
    violations = dict.fromkeys(bounds, 0)
    for true in _true_models(assembly, PARAMETER_DRAWS, seed):
        pm = pinocchio_model(true)
        data = pm.createData()
        qd_true = qd + rng.uniform(-delta, delta, qd.shape) if delta else qd
        w = np.abs(np.array([pin.rnea(pm, data, q[k], qd[k], y[k]) + friction_torque(true, qd_true[k])
                             for k in range(len(q))]) - nominal)
        for name in bounds:
            violations[name] += int(np.any(w > rho[name], axis=1).sum())
    return violations


def bench_assembly(name: str, steps: int, states: int, seed: int) -> dict:
    assembly = load_assembly(name)
    model = build_model(assembly)
    # the Panda at its scenario's settings (1 kHz, its torque-noise band): at the defaults it is refused
    settings = load_scenario("panda").control if name == "panda" else ControlSettings()
    init_ns = []
    for _ in range(INIT_REPEATS):
        t0 = time.perf_counter_ns()
        deployment = make_deployment(model, settings, name)
        init_ns.append(time.perf_counter_ns() - t0)
    rng = np.random.default_rng(seed)
    q, qd, ref, y = _states(model, deployment, steps + WARMUP, rng)
    ctl = make_controller(deployment)
    delta = settings.velocity_noise_sigmas * settings.sigma_qd
    bounds = {"exact": deployment.bound, "ianea": make_bound(model, "ianea", deployment.disturbance, delta)}
    exact = bounds["exact"]
    pm = pinocchio_model(model)
    data = pm.createData()

    def anchor(k):
        pin.rnea(pm, data, q[k], qd[k], y[k])
        pin.computeJointTorqueRegressor(pm, data, q[k], qd[k], y[k])
        pin.crba(pm, data, q[k])

    gc.disable()
    try:
        anchor_ns, step_ns = _timed(anchor, steps + WARMUP,
                                    lambda k: ctl.step(q[k], qd[k], Reference(ref.q[k], ref.qd[k], ref.qdd[k])))
        bound_ns = {m: _timed(lambda k, b=b: b.rho(q[k], qd[k], y[k]), steps + WARMUP) for m, b in bounds.items()}
        hot_ns = _timed(lambda k: exact.nominal_and_rho(q[k], qd[k], y[k]), steps + WARMUP)
        regressor_term_ns = _timed(lambda k: exact.regressor_error(qd[k], y[k]), steps + WARMUP)
    finally:
        gc.enable()
    pick = rng.choice(steps + WARMUP, size=min(states, steps + WARMUP), replace=False)
    qs, qds, ys = q[pick], qd[pick], y[pick]
    ratios = []
    for k in range(len(pick)):
        (elo, ehi), (ilo, ihi) = (b.phi(qs[k], qds[k], ys[k]) for b in bounds.values())
        ratios.append(float(np.mean((ihi - ilo) / (ehi - elo))))
    curves = {str(s): np.maximum.accumulate(inertia_eigenvalue_samples(model, max(CURVE_COUNTS), s))
              for s in CURVE_SEEDS}
    g = deployment.gains
    anchor_us, half = _us(anchor_ns, 50), len(anchor_ns) // 2
    return {
        "dof": model.dof,
        "pinocchio_anchor_us_p50": anchor_us,
        "pinocchio_anchor_halves_us_p50": [_us(anchor_ns[:half], 50), _us(anchor_ns[half:], 50)],
        "step_us_p50": _us(step_ns, 50), "step_us_p99": _us(step_ns, 99),
        "step_over_anchor": round(_us(step_ns, 50) / anchor_us, 2),
        "bound_exact_us_p50": _us(bound_ns["exact"], 50), "bound_exact_us_p99": _us(bound_ns["exact"], 99),
        "bound_exact_hot_path_us_p50": _us(hot_ns, 50),
        "regressor_term_us_p50": _us(regressor_term_ns, 50),
        "bound_ianea_us_p50": _us(bound_ns["ianea"], 50),
        "ianea_over_exact_median": round(float(np.median(ratios)), 4),
        "containment_violations": _containment(assembly, model, bounds, qs, qds, ys, seed),
        "containment_violations_velocity_noise": _containment(assembly, model, bounds, qs, qds, ys, seed, delta),
        "samples": len(pick) * PARAMETER_DRAWS,
        "init_ms": round(float(np.median(init_ns)) / 1e6, 2), "init_ms_max": round(max(init_ns) / 1e6, 2),
        "gains": {"kd": round(float(g.kd[0]), 4), "kp": round(float(g.kp[0]), 4), "ki": round(float(g.ki[0]), 4),
                  "omega": round(g.omega, 4), "lambda_m_max": round(g.lambda_m_max, 5),
                  "kappa_init": g.kappa_init, "kappa_max": round(g.kappa_max, 2)},
        "lambda_m_curve": {"counts": list(CURVE_COUNTS),
                           "seeds": {s: [round(float(c[n - 1]), 5) for n in CURVE_COUNTS] for s, c in curves.items()}},
    }


def run(args) -> dict:
    """One JSON-able object: a key per assembly."""
    names = [a.strip() for a in args.assemblies.split(",") if a.strip()]
    return {name: bench_assembly(name, args.steps, args.states, args.seed) for name in names}
