"""Identification benchmark: ``mrrctl identify``'s numerics on N seconds of synthetic data at the
assembly's control rate (default the Panda, 60 s at 1 kHz): the excitation trajectory's states, the
torque of a parameter draw from the box by Pinocchio's rnea plus the sigmoid friction, q with the
plant's sigma_q noise. Timed: the filter, the fit (identify) and the conformance check, beside an
anchor measured in the same run: Pinocchio's computeJointTorqueRegressor at every sample
(``pinocchio_anchor_s``), with the ratio."""
from __future__ import annotations

import time
import warnings

import numpy as np
import pinocchio as pin

from shared.control import identification as idn
from shared.control.controller import ControlSettings
from shared.model import linear_parameters as lp
from shared.model.assembly import load_assembly
from shared.model.dynamics import pinocchio_model
from shared.model.library import GazSigmoid
from shared.model.robot import build_model, rest_configuration
from shared.runtime.excitation import excitation, excitation_shape


def add_arguments(parser) -> None:
    parser.add_argument("--assembly", default="panda", help="assembly name or path (default panda)")
    parser.add_argument("--seconds", type=float, default=60.0, help="seconds of data (default 60)")
    parser.add_argument("--rate", type=float, default=1000.0, help="sample rate, Hz (default 1000)")
    parser.add_argument("--seed", type=int, default=0)


def synthetic(model, seconds: float, rate: float, seed: int, true: np.ndarray | None = None, sigma_q: float = 4e-4):
    """(t, q measured, tau) along the excitation from the rest configuration: tau = W p (Pinocchio's
    regressor) for the linear parameters ``true`` (default: a uniform draw from the box), plus the
    nominal sigmoid friction; q with ``sigma_q`` noise."""
    rng = np.random.default_rng(seed)
    params = lp.parameters(model)
    if true is None:
        true = params.lo + rng.uniform(0, 1, params.nominal.size) * (params.hi - params.lo)
    r = excitation(model, rest_configuration(model.limits)).sample_many(np.arange(int(seconds * rate)) / rate)
    pm = pinocchio_model(model)
    data = pm.createData()
    tau = np.concatenate([lp.regressor(pm, data, params, r.q[k:k + 4096], r.qd[k:k + 4096], r.qdd[k:k + 4096])
                          .reshape(-1, model.dof, true.size) @ true for k in range(0, r.q.shape[0], 4096)])
    for g in model.friction:
        if g.kind == "sigmoid":
            tau[:, g.joints] += GazSigmoid.evaluate(g.params.nominal, r.qd[:, g.joints])
    return np.arange(r.q.shape[0]) / rate, r.q + sigma_q * rng.standard_normal(r.q.shape), tau


def run(args) -> dict:
    warnings.filterwarnings("ignore", message=".*triangle inequality.*")
    model = build_model(load_assembly(args.assembly))
    excitation_shape(model, 5, 10.0, 0.8, 0)  # the trajectory's optimisation: not what is timed
    t, q, tau = synthetic(model, args.seconds, args.rate, args.seed)
    start = time.perf_counter()
    signals = idn.filtered(t, q, tau, args.rate)
    filtered_s = time.perf_counter() - start
    ident = idn.identify(model, signals)
    identify_s = time.perf_counter() - start - filtered_s
    conf = idn.conformance(model, ControlSettings(rate_hz=args.rate), signals)
    total_s = time.perf_counter() - start
    pm = pinocchio_model(model)
    data = pm.createData()
    anchor = time.perf_counter()
    for k in range(t.size):
        pin.computeJointTorqueRegressor(pm, data, signals.q[min(k, signals.q.shape[0] - 1)],
                                        signals.qd[min(k, signals.q.shape[0] - 1)],
                                        signals.qdd[min(k, signals.q.shape[0] - 1)])
    anchor_s = time.perf_counter() - anchor
    return {"assembly": model.name, "seconds_of_data": args.seconds, "rate_hz": args.rate, "samples": int(t.size),
            "filter_s": round(filtered_s, 3), "identify_s": round(identify_s, 3),
            "conformance_s": round(total_s - filtered_s - identify_s, 3), "total_s": round(total_s, 3),
            "target_s": 10.0, "pinocchio_anchor_s": round(anchor_s, 3),
            "total_over_anchor": round(total_s / anchor_s, 2), "condition_number": round(ident.condition, 2),
            "base_parameters": int(ident.estimate.size), "samples_outside": int(conf.outside.any(axis=1).sum())}
